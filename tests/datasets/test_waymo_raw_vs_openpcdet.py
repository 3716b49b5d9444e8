"""The raw converter against OpenPCDet's own `process_single_sequence` run with real TensorFlow.

Skipped unless three things are given (none is a dependency of this project):
* `WAYMO_TF_PYTHON`: a Python with `tensorflow` and `grpcio-tools` (for protoc), e.g. a venv with
  `pip install tensorflow-cpu grpcio-tools`;
* `OPENPCDET_ROOT`: an OpenPCDet checkout (its `pcdet/datasets/waymo/waymo_utils.py` is run unchanged);
* `WAYMO_OD_ROOT`: a waymo-open-dataset checkout (its `src/waymo_open_dataset/*.proto` are compiled with protoc,
  its `utils/{frame,range_image,transform}_utils.py` are imported unchanged).
OpenPCDet's `common_utils` is replaced by its `drop_info_with_name` alone (the rest pulls in torch and CUDA ops).

The per-segment pkls must be byte-identical; the frames must have the same shape, order and the intensity,
elongation and NLZ columns bit for bit; x, y, z agree to float32 rounding (TensorFlow's sin / cos and 4x4 inverse
round differently from numpy's in the last bit).
"""
import importlib.util
import os
import pickle
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("google.protobuf", reason="the raw Waymo converter needs protobuf (pip install protobuf)")

from pcdet_trail.datasets.synthetic import waymo_raw_writer  # noqa: E402
from pcdet_trail.datasets.waymo.raw import convert  # noqa: E402

TF_PYTHON, OPENPCDET_ROOT, WAYMO_OD_ROOT = (os.environ.get(k, "") for k in ("WAYMO_TF_PYTHON", "OPENPCDET_ROOT",
                                                                             "WAYMO_OD_ROOT"))
pytestmark = pytest.mark.skipif(not (TF_PYTHON and OPENPCDET_ROOT and WAYMO_OD_ROOT),
                                reason="set WAYMO_TF_PYTHON, OPENPCDET_ROOT and WAYMO_OD_ROOT to compare with "
                                       "OpenPCDet's converter under TensorFlow")
def _bench():
    """benchmarks/bench_waymo_convert.py, which builds the oracle tree (protoc'd waymo_open_dataset + waymo_utils)."""
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_waymo_convert.py"
    spec = importlib.util.spec_from_file_location("bench_waymo_convert", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_raw_conversion_equals_openpcdet_under_tensorflow(tmp_path):
    waymo_raw_writer.write_dataset(tmp_path / "data", 4, seed=11, frames_per_sequence=2, azimuth_steps=512,
                                   log=lambda *_: None)
    raw = tmp_path / "data" / "raw_data"
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    convert.convert_raw_data(raw, ours, [p.stem for p in raw.glob("*.tfrecord")], progress=False)
    paths = {"WAYMO_TF_PYTHON": TF_PYTHON, "OPENPCDET_ROOT": OPENPCDET_ROOT, "WAYMO_OD_ROOT": WAYMO_OD_ROOT}
    assert _bench().run_openpcdet(raw, theirs, tmp_path / "oracle", paths)["frames"] == 4
    sequences = sorted(p.name for p in theirs.iterdir())
    assert sequences == sorted(p.name for p in ours.iterdir()) and len(sequences) == 2
    for seq in sequences:
        ours_pkl, theirs_pkl = ours / seq / (seq + ".pkl"), theirs / seq / (seq + ".pkl")
        assert ours_pkl.read_bytes() == theirs_pkl.read_bytes()
        for info in pickle.loads(theirs_pkl.read_bytes()):
            name = "%04d.npy" % info["point_cloud"]["sample_idx"]
            mine, upstream = np.load(ours / seq / name), np.load(theirs / seq / name)
            assert mine.dtype == upstream.dtype == np.float32 and mine.shape == upstream.shape
            np.testing.assert_array_equal(mine[:, 3:6], upstream[:, 3:6])
            np.testing.assert_allclose(mine[:, 0:3], upstream[:, 0:3], atol=2e-4, rtol=0)
