"""Raw Waymo segments (simulated `raw_data/*.tfrecord`) through `create_waymo_infos`: decoded points, the
processed layout read by WaymoDataset, parallel workers, resuming, update_info_only and bad files."""
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("google.protobuf", reason="the raw Waymo converter needs protobuf (pip install protobuf)")

from pcdet_trail.datasets import WaymoDataset  # noqa: E402
from pcdet_trail.datasets.synthetic import waymo_raw_lidar, waymo_raw_writer, waymo_writer  # noqa: E402
from pcdet_trail.datasets.waymo import waymo_dataset  # noqa: E402
from pcdet_trail.datasets.waymo.raw import convert, protos, range_image, tfrecord  # noqa: E402

TAG = "waymo_processed_data_v0_5_0"
CLASSES = ["Vehicle", "Pedestrian", "Cyclist"]
AZIMUTH_STEPS = 256
LOGGER = logging.getLogger("tests.datasets")


def _quiet(*_args) -> None:
    return None


@pytest.fixture(scope="module")
def raw_root(tmp_path_factory):
    """3 segments of 2 frames (2 train, 1 val) as raw TFRecords."""
    root = tmp_path_factory.mktemp("waymo_raw")
    waymo_raw_writer.write_dataset(root, 6, seed=2, frames_per_sequence=2, azimuth_steps=AZIMUTH_STEPS, log=_quiet)
    return root


@pytest.fixture(scope="module")
def converted_root(raw_root, tmp_path_factory):
    """raw_root after the command line `create_waymo_infos ... --workers 1`."""
    root = tmp_path_factory.mktemp("waymo_converted") / "waymo"
    shutil.copytree(raw_root, root)
    waymo_dataset.main(["create_waymo_infos", "cfgs/dataset_configs/waymo_dataset.yaml", "--data_path", str(root),
                        "--workers", "1"])
    return root


def _segments(root):
    return sorted((root / "raw_data").glob("*.tfrecord"))


def _processed_files(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted((root / TAG).rglob("*")) if p.is_file()}


def _convert(root, workers=1, **kwargs):
    names = [p.stem for p in _segments(root)]
    return convert.convert_raw_data(root / "raw_data", root / TAG, names, workers=workers, logger=LOGGER,
                                    progress=False, **kwargs)


def test_decoded_points_equal_the_simulated_ones():
    rng = np.random.default_rng(7)
    lasers = waymo_raw_lidar.waymo_lasers(AZIMUTH_STEPS)
    world, speed = waymo_writer.world_scene(rng, 2, 1.0)
    street, nlz = waymo_raw_writer.segment_pose(rng), waymo_raw_writer.nlz_rectangle(rng, world)
    frame, expected = waymo_raw_writer.simulate_frame(world, street, nlz, speed, 1, lasers, "segment-t", rng)
    frame = protos.Frame.FromString(frame.SerializeToString())
    points, counts = range_image.frame_points(frame)
    assert points.dtype == np.float32 and points.shape == expected.shape and len(counts) == 5
    # float32 decoding (as TensorFlow's) of a global frame ~500 m away: well below a millimetre
    np.testing.assert_allclose(points[:, 0:3], expected[:, 0:3], atol=2e-4, rtol=0)
    np.testing.assert_array_equal(points[:, 3:6], expected[:, 3:6].astype(np.float32))
    assert set(np.unique(points[:, 5])) == {-1.0, 1.0}  # outside / inside the no-label zone
    first, first_counts = range_image.frame_points(frame, use_two_returns=False)
    starts = np.cumsum([0] + counts[:-1])
    np.testing.assert_array_equal(first, np.concatenate([points[s:s + n] for s, n in zip(starts, first_counts)]))
    assert all(n1 < n for n1, n in zip(first_counts, counts))  # every LiDAR has second returns


def test_create_waymo_infos_converts_raw_data(converted_root):
    segments = _segments(converted_root)
    for segment in segments:
        name = segment.stem
        infos = waymo_dataset.load_pickle(converted_root / TAG / name / (name + ".pkl"), list)
        assert [info["frame_id"] for info in infos] == [name + "_000", name + "_001"]
        for (index, payload), info in zip(tfrecord.read_records(segment), infos):
            points, counts = range_image.frame_points(protos.Frame.FromString(payload))
            np.testing.assert_array_equal(np.load(converted_root / TAG / name / ("%04d.npy" % index)), points)
            assert info["num_points_of_each_lidar"] == counts and info["metadata"]["context_name"] in name
    cfg = waymo_dataset.load_dataset_cfg("cfgs/dataset_configs/waymo_dataset.yaml")
    cfg.SAMPLED_INTERVAL = {"train": 1, "test": 1}
    train = WaymoDataset(cfg, CLASSES, training=True, root_path=converted_root)
    val = WaymoDataset(cfg, CLASSES, training=False, root_path=converted_root)
    assert len(train.infos) == 4 and len(val.infos) == 2
    sample = train[0]
    assert sample["points"].shape[1] == 5 and sample["gt_boxes"].shape[1] == 8  # x y z intensity elongation
    combined = waymo_dataset.load_pickle(converted_root / ("%s_infos_train.pkl" % TAG), list)
    assert [i["frame_id"] for i in combined] == [i["frame_id"] for i in train.infos]
    db = waymo_dataset.load_pickle(converted_root / ("%s_waymo_dbinfos_train_sampled_1.pkl" % TAG), dict)
    assert "Vehicle" in db and (converted_root / ("%s_gt_database_train_sampled_1_global.npy" % TAG)).exists()


def test_two_workers_write_the_same_bytes(raw_root, converted_root, tmp_path):
    root = tmp_path / "waymo"
    shutil.copytree(raw_root, root)
    assert _convert(root, workers=2) == 3
    assert _processed_files(root) == _processed_files(converted_root)


def test_resume_skips_finished_segments_and_ignores_temporaries(converted_root, tmp_path):
    root = tmp_path / "waymo"
    shutil.copytree(converted_root, root)
    done, redo = (p.stem for p in _segments(root)[0:2])
    before = _processed_files(root)
    done_stats = {p: p.stat().st_mtime_ns for p in (root / TAG / done).iterdir()}
    (root / TAG / redo / (redo + ".pkl")).unlink()
    (root / TAG / redo / (".%s.pkl.tmp4242" % redo)).write_bytes(b"half a pickle")  # a killed run's leftovers
    (root / TAG / redo / ".0001.npy.tmp4242").write_bytes(b"half a frame")
    assert _convert(root) == 1
    assert {p: p.stat().st_mtime_ns for p in (root / TAG / done).iterdir()} == done_stats
    assert _processed_files(root) == before  # redone identically, temporaries removed
    assert _convert(root) == 0


def test_update_info_only_rewrites_the_pkls_and_keeps_the_frames(converted_root, tmp_path):
    root = tmp_path / "waymo"
    shutil.copytree(converted_root, root)
    before = _processed_files(root)
    npy_stats = {p: p.stat().st_mtime_ns for p in (root / TAG).rglob("*.npy")}
    db_global = root / ("%s_gt_database_train_sampled_1_global.npy" % TAG)
    db_global.unlink()
    waymo_dataset.main(["create_waymo_infos", "cfgs/dataset_configs/waymo_dataset.yaml", "--data_path", str(root),
                        "--workers", "1", "--update_info_only"])
    assert {p: p.stat().st_mtime_ns for p in (root / TAG).rglob("*.npy")} == npy_stats
    assert _processed_files(root) == before and not db_global.exists()  # no GT database, as OpenPCDet


def _run_cli_error(root, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        waymo_dataset.main(["create_waymo_infos", "cfgs/dataset_configs/waymo_dataset.yaml", "--data_path", str(root),
                            "--workers", "1"])
    message = str(exit_info.value.code)
    assert message.startswith("error: Waymo TFRecord ") and "\n" not in message
    return message


def test_bad_raw_files_stop_with_one_line_naming_file_and_record(raw_root, tmp_path, capsys):
    root = tmp_path / "waymo"
    shutil.copytree(raw_root, root)
    first = _segments(root)[0]
    data = first.read_bytes()
    first.write_bytes(data[:-100])
    message = _run_cli_error(root, capsys)
    assert f"{first}: record 1: file ends inside the payload" in message
    assert not (root / TAG / first.stem / (first.stem + ".pkl")).exists()
    assert not list((root / TAG / first.stem).glob(".*"))  # no half-written file
    payload = next(tfrecord.read_records(_segments(raw_root)[0]))[1]
    first.write_bytes(tfrecord.encode_records([payload, b"\x0a\xff\xff\xff"]))
    assert f"{first}: record 1: not a Waymo Frame message" in _run_cli_error(root, capsys)
    corrupt = bytearray(tfrecord.encode_records([payload]))
    corrupt[len(corrupt) // 2] ^= 0xFF
    first.write_bytes(bytes(corrupt))
    assert f"{first}: record 0: payload CRC mismatch" in _run_cli_error(root, capsys)


def test_conversion_benchmark_times_ours_and_says_why_openpcdet_is_missing(tmp_path, monkeypatch, capsys):
    """benchmarks/bench_waymo_convert.py on one tiny segment: our row is filled, the OpenPCDet row names the three
    variables it needs when they are unset, and the JSON holds our frame count."""
    import importlib.util
    import json

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_waymo_convert.py"
    spec = importlib.util.spec_from_file_location("bench_waymo_convert", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    for key in bench.ORACLE_ENV:
        monkeypatch.delenv(key, raising=False)
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    out = tmp_path / "figures.json"
    assert bench.main(["--segments", "1", "--frames", "2", "--azimuth_steps", "128", "--out", str(tmp_path / "w"),
                       "--json", str(out)]) == 0
    text = capsys.readouterr().out
    ours_row = next(line for line in text.splitlines() if line.startswith("| ours"))
    assert ours_row.split("|")[2].strip() == "2" and float(ours_row.split("|")[3]) > 0
    assert "not run: set WAYMO_TF_PYTHON, OPENPCDET_ROOT, WAYMO_OD_ROOT" in text
    figures = json.loads(out.read_text())
    assert figures["ours"]["frames"] == 2 and figures["openpcdet"] is None
