"""LiDAR simulator command line: writes a KITTI, Waymo (OpenPCDet processed, or raw TFRecords) or custom-layout
dataset.

    python -m pcdet_trail.datasets.synthetic --out data/kitti --format kitti --frames 100 --seed 0 --create_infos

then train as on real data (`--create_infos` runs create_kitti_infos / create_waymo_infos on the output;
without it, run that command yourself with `--data_path DIR`). The same seed gives the same bytes.
`--format waymo_raw` writes `raw_data/<segment>.tfrecord` (Waymo Frame messages) and ImageSets/; create_waymo_infos
converts them to the processed layout.

Defaults (KITTI): 64 beams (+2 .. -24.8 deg) at 1.73 m, 2048 azimuth steps, ~120k points per frame (~20k in
the camera FOV), about 6 labelled cars (~4 KITTI-moderate), 1.5 pedestrians and 0.4 cyclists per frame.
`--car_density 3` packs the lanes and parking strips: about 12 labelled cars per frame (~6 moderate, ~11 hard),
so 4 frames hold ~50 cars, above the ~41 ground-truth boxes under which the KITTI metric's 40 recall points
cap the AP of even perfect detections (use ~8 frames for the moderate difficulty).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import List, Optional

from ...utils import common_utils
from ...utils.errors import PcdetTrailError
from . import custom_writer, kitti_writer, sensor, waymo_writer

DATASET_CFGS = {"kitti": "cfgs/dataset_configs/kitti_dataset.yaml", "waymo": "cfgs/dataset_configs/waymo_dataset.yaml",
                "waymo_raw": "cfgs/dataset_configs/waymo_dataset.yaml",
                "custom": "cfgs/dataset_configs/custom_dataset.yaml"}


def parse_args(argv: Optional[List[str]]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m pcdet_trail.datasets.synthetic", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="output dataset root (e.g. data/kitti)")
    parser.add_argument("--format", choices=["kitti", "waymo", "waymo_raw", "custom"], default="kitti",
                        help="custom: OpenPCDet's CustomDataset layout (points/*.npy, labels/*.txt, ImageSets/); "
                             "waymo_raw: Waymo's raw segment files (raw_data/*.tfrecord, needs protobuf)")
    parser.add_argument("--no_labels", action="store_true",
                        help="custom: write points/ only (unlabelled scans for UNLABELED: True pre-training)")
    parser.add_argument("--frames", type=int, default=100, help="labelled frames (KITTI: training/, split train/val)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--test_frames", type=int, default=None,
                        help="KITTI unlabelled testing/ frames (default: frames // 10, at least 1)")
    parser.add_argument("--frames_per_sequence", type=int, default=10, help="Waymo frames per sequence")
    parser.add_argument("--workers", type=int, default=2,
                        help="with --create_infos: its workers (waymo_raw: raw segments converted in parallel)")
    parser.add_argument("--azimuth_steps", type=int, default=2048, help="LiDAR azimuth steps per revolution")
    parser.add_argument("--car_density", type=float, default=1.0,
                        help="traffic density: 1 = default streets (KITTI: about 6 labelled cars per frame); "
                             "3 = packed lanes and parking strips (about 12 per frame), e.g. for overfit checks "
                             "on few frames")
    parser.add_argument("--no_dontcare", action="store_true",
                        help="KITTI: leave far / tiny objects out instead of writing DontCare rows")
    parser.add_argument("--create_infos", action="store_true",
                        help="also create the info files and GT database (create_kitti_infos / create_waymo_infos)")
    args = parser.parse_args(argv)
    if args.frames < 1 or args.frames_per_sequence < 1 or args.azimuth_steps < 64:
        parser.error("--frames and --frames_per_sequence must be >= 1, --azimuth_steps >= 64")
    if args.workers < 1:
        parser.error("--workers must be >= 1")
    if args.car_density <= 0:
        parser.error("--car_density must be > 0")
    if args.test_frames is not None and args.test_frames < 0:
        parser.error("--test_frames must be >= 0")
    if args.no_labels and (args.format != "custom" or args.create_infos):
        parser.error("--no_labels goes with --format custom and without --create_infos (unlabelled scans need none)")
    return args


def create_infos(fmt: str, out: Path, workers: int = 2) -> None:
    from ..dataset import ROOT_DIR, load_dataset_cfg

    dataset_cfg = load_dataset_cfg(ROOT_DIR / DATASET_CFGS[fmt])
    logger = common_utils.create_logger()
    if fmt == "kitti":
        from ..kitti.kitti_dataset import create_kitti_infos

        create_kitti_infos(dataset_cfg, ["Car", "Pedestrian", "Cyclist"], out, out, workers=workers, logger=logger)
    elif fmt == "custom":
        from ..custom.custom_dataset import create_custom_infos

        create_custom_infos(dataset_cfg, ["Vehicle", "Pedestrian", "Cyclist"], out, out, workers=workers,
                            logger=logger)
    else:
        from ..waymo.waymo_dataset import create_waymo_infos

        create_waymo_infos(dataset_cfg, ["Vehicle", "Pedestrian", "Cyclist"], out, out,
                           processed_data_tag=waymo_writer.PROCESSED_DATA_TAG, logger=logger, workers=workers)


def main(argv: Optional[List[str]] = None) -> None:
    args = parse_args(argv)
    out = Path(args.out).expanduser().resolve()
    start = time.time()
    if args.format == "kitti":
        test_frames = args.test_frames if args.test_frames is not None else max(1, args.frames // 10)
        kitti_writer.write_dataset(out, args.frames, test_frames, args.seed, sensor.hdl64e(args.azimuth_steps),
                                   dontcare=not args.no_dontcare, car_density=args.car_density)
    elif args.format == "custom":
        custom_writer.write_dataset(out, args.frames, args.seed, sensor.waymo_top(args.azimuth_steps),
                                    with_labels=not args.no_labels, car_density=args.car_density)
    elif args.format == "waymo_raw":
        from . import waymo_raw_writer  # needs protobuf

        waymo_raw_writer.write_dataset(out, args.frames, args.seed, args.frames_per_sequence, args.azimuth_steps,
                                       car_density=args.car_density)
    else:
        waymo_writer.write_dataset(out, args.frames, args.seed, args.frames_per_sequence,
                                   sensor.waymo_top(args.azimuth_steps), car_density=args.car_density)
    print("simulated in %.1f s" % (time.time() - start))
    if args.create_infos:
        try:
            create_infos(args.format, out, args.workers)
        except PcdetTrailError as err:
            sys.exit(f"error: {err}")


if __name__ == "__main__":
    main()
