"""Raw Waymo segments (`raw_data/*.tfrecord`) to OpenPCDet's processed layout, without TensorFlow.

Per segment, as OpenPCDet's `pcdet/datasets/waymo/waymo_utils.py::process_single_sequence` (called by
`waymo_dataset.py::get_infos` for the sequences of ImageSets/{train,val}.txt): every `sampled_interval`-th
record becomes `<tag>/<segment>/%04d.npy` (float32 (N, 6) x, y, z, intensity, elongation, NLZ flag; first
and second return) and an entry of `<tag>/<segment>/<segment>.pkl`. The pkl is written last, so it marks a
finished segment: a finished segment is skipped, an unfinished one is converted again from its first record
(every file is written to a temporary name and renamed, and temporaries of a killed run are removed).
Segments run in parallel processes (`workers`), each with its own progress bar (on a terminal).
"""
from __future__ import annotations

import logging
import multiprocessing
import os
import time
from functools import partial
from pathlib import Path
from typing import Iterable, List, Optional, Tuple

from google.protobuf.message import DecodeError
from tqdm import tqdm

from pcdet_trail.utils.errors import DatasetError
from pcdet_trail.utils.pickle_io import load_pickle
from ....utils import common_utils
from .. import waymo_utils
from . import protos
from .frame_info import frame_info
from .range_image import BadRecord, frame_points
from .tfrecord import count_records, read_records, record_error

RAW_SUFFIX = ".tfrecord"
_SLOT = 0  # this worker's progress-bar row


def find_sequence_file(raw_data_path: Path, sequence_name: str) -> Path:
    """`raw_data/<name>.tfrecord`, or OpenPCDet's variants (`check_sequence_name_with_all_version`): a
    training_/validation_/testing_ prefix, then without `_with_camera_labels`. The plain path when none exists."""
    plain = raw_data_path / (sequence_name + RAW_SUFFIX)
    candidates = [plain] + [Path(str(plain).replace("segment", prefix + "_segment"))
                            for prefix in ("training", "validation", "testing")]
    candidates.append(Path(str(plain).replace("_with_camera_labels", "")))
    return next((c for c in candidates if c.exists()), plain)


def remove_temporaries(sequence_dir: Path) -> None:
    """Files a killed run left half-written (`common_utils.atomic_write_bytes` names them `.<name>.tmp<pid>`)."""
    for leftover in sequence_dir.glob(".*.tmp*"):
        leftover.unlink()


def convert_record(payload: bytes, index: int, sequence_file: Path, sequence_dir: Path, has_label: bool,
                   use_two_returns: bool, old_info: Optional[dict]) -> dict:
    """One frame: its points file (unless `old_info` gives the point counts) and its info."""
    sequence_name = sequence_dir.name
    try:
        frame = protos.Frame.FromString(payload)
        points = None
        if old_info is None:
            points, num_points_of_each_lidar = frame_points(frame, use_two_returns=use_two_returns)
        else:
            num_points_of_each_lidar = old_info["num_points_of_each_lidar"]
        info = frame_info(frame, sequence_name, index, num_points_of_each_lidar, has_label=has_label)
    except DecodeError as err:
        raise record_error(sequence_file, index, f"not a Waymo Frame message ({err})") from None
    except BadRecord as err:
        raise record_error(sequence_file, index, str(err)) from None
    if old_info is not None and old_info["frame_id"] != info["frame_id"]:
        raise record_error(sequence_file, index, f"the existing info is for {old_info['frame_id']}")
    if points is not None:
        waymo_utils.save_points_npy(points, sequence_dir / ("%04d.npy" % index))
    return info


def process_single_sequence(sequence_file: Path, save_path: Path, sampled_interval: int = 1, has_label: bool = True,
                            use_two_returns: bool = True, update_info_only: bool = False,
                            progress: bool = True) -> List[dict]:
    """Convert one segment (or load it when its pkl exists); returns its infos."""
    sequence_name = os.path.splitext(os.path.basename(sequence_file))[0]
    if not sequence_file.exists():
        return []
    sequence_dir = save_path / sequence_name
    pkl_file = sequence_dir / ("%s.pkl" % sequence_name)
    old_infos = None
    if pkl_file.exists():
        if not update_info_only:
            return load_pickle(pkl_file, list)
        old_infos = {info["point_cloud"]["sample_idx"]: info for info in load_pickle(pkl_file, list)}
    sequence_dir.mkdir(parents=True, exist_ok=True)
    remove_temporaries(sequence_dir)
    infos = []
    bar = tqdm(total=count_records(sequence_file), desc=sequence_name[:40], unit="frame", position=_SLOT,
               leave=False, disable=None if progress else True, dynamic_ncols=True)  # None: on a terminal
    with bar:
        for index, payload in read_records(sequence_file):
            bar.update()
            if index % sampled_interval != 0:
                continue
            old_info = None
            if old_infos is not None:
                if index not in old_infos:
                    raise record_error(sequence_file, index, f"{pkl_file} has no info of this frame to update")
                old_info = old_infos[index]
            infos.append(convert_record(payload, index, sequence_file, sequence_dir, has_label, use_two_returns,
                                        old_info))
    common_utils.atomic_pickle_dump(infos, pkl_file)
    return infos


def _timed(sequence_file: Path, **kwargs) -> Tuple[str, int, float]:
    start = time.time()
    infos = process_single_sequence(sequence_file, **kwargs)
    return sequence_file.name, len(infos), time.time() - start


def _init_worker(counter, bar_lock) -> None:
    global _SLOT
    tqdm.set_lock(bar_lock)  # the bars of all workers share one lock (tqdm's multiprocessing recipe)
    with counter.get_lock():
        _SLOT, counter.value = counter.value, counter.value + 1


def _run(files: List[Path], workers: int, kwargs: dict) -> Iterable[Tuple[str, int, float]]:
    job = partial(_timed, **kwargs)
    if workers <= 1 or len(files) <= 1:
        yield from map(job, files)
        return
    counter = multiprocessing.Value("i", 0)
    with multiprocessing.Pool(min(workers, len(files)), initializer=_init_worker,
                              initargs=(counter, tqdm.get_lock())) as pool:
        yield from pool.imap_unordered(job, files)  # leaving the block (an error) terminates the workers


def pending_sequences(raw_data_path: Path, save_path: Path, sequence_names: Iterable[str],
                      update_info_only: bool = False) -> Tuple[List[Path], List[str]]:
    """(raw files to convert, names with neither a raw file nor a processed pkl)."""
    todo, missing = [], []
    for name in dict.fromkeys(sequence_names):
        sequence_file = find_sequence_file(raw_data_path, name)
        done = waymo_utils.sequence_info_path(save_path, name).exists()
        if sequence_file.exists() and (update_info_only or not done):
            todo.append(sequence_file)
        elif not sequence_file.exists() and not done:
            missing.append(name)
    return todo, missing


def convert_raw_data(raw_data_path: Path, save_path: Path, sequence_names: Iterable[str], workers: int = 1,
                     sampled_interval: int = 1, use_two_returns: bool = True, update_info_only: bool = False,
                     logger=None, progress: bool = True) -> int:
    """Convert the segments of `sequence_names` that have a raw file and no finished pkl under `save_path`;
    returns how many were converted."""
    if sampled_interval < 1:
        raise DatasetError(f"sampled_interval must be >= 1, got {sampled_interval}")
    logger = logger or logging.getLogger("pcdet_trail")
    todo, missing = pending_sequences(raw_data_path, save_path, sequence_names, update_info_only)
    if missing:
        logger.warning("Waymo: %d sequences of ImageSets have neither %s/<sequence>.tfrecord nor a processed pkl"
                       % (len(missing), raw_data_path))
    if not todo:
        return 0
    logger.info("Waymo: converting %d raw segments from %s with %d workers" % (len(todo), raw_data_path, workers))
    kwargs = dict(save_path=save_path, sampled_interval=sampled_interval, has_label=True,
                  use_two_returns=use_two_returns, update_info_only=update_info_only, progress=progress)
    for k, (name, num_frames, seconds) in enumerate(_run(todo, workers, kwargs)):
        logger.info("Waymo: segment %d/%d done: %s (%d frames, %.1f s)" % (k + 1, len(todo), name, num_frames, seconds))
    return len(todo)
