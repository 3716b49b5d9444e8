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
import ast
import os
import pickle
import shutil
import subprocess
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
PROTOS = ["dataset.proto", "label.proto", "protos/map.proto", "protos/vector.proto", "protos/keypoint.proto"]
UTILS = ["frame_utils.py", "range_image_utils.py", "transform_utils.py"]
DRIVER = """
import sys
from pathlib import Path
sys.path.insert(0, sys.argv[1])
from pcdet.datasets.waymo import waymo_utils
for f in sorted(Path(sys.argv[2]).glob("*.tfrecord")):
    waymo_utils.process_single_sequence(f, Path(sys.argv[3]), sampled_interval=1, has_label=True)
"""


def _drop_info_with_name_source() -> str:
    source = (Path(OPENPCDET_ROOT) / "pcdet/utils/common_utils.py").read_text()
    node = next(n for n in ast.parse(source).body if getattr(n, "name", "") == "drop_info_with_name")
    return "import numpy as np\n\n" + ast.get_source_segment(source, node) + "\n"


def _openpcdet_tree(root: Path) -> Path:
    """A sys.path folder with waymo_open_dataset (protoc-built) and OpenPCDet's waymo_utils."""
    src, pkg = root / "src", root / "pkg"
    waymo_src = Path(WAYMO_OD_ROOT) / "src" / "waymo_open_dataset"
    for name in PROTOS:
        (src / "waymo_open_dataset" / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(waymo_src / name, src / "waymo_open_dataset" / name)
    pkg.mkdir()
    subprocess.run([TF_PYTHON, "-m", "grpc_tools.protoc", "-I", str(src), "--python_out", str(pkg)]
                   + [str(src / "waymo_open_dataset" / n) for n in PROTOS], check=True)
    for folder in ("waymo_open_dataset", "waymo_open_dataset/protos", "waymo_open_dataset/utils", "pcdet",
                   "pcdet/utils", "pcdet/datasets", "pcdet/datasets/waymo"):
        (pkg / folder).mkdir(parents=True, exist_ok=True)
        (pkg / folder / "__init__.py").touch()
    for name in UTILS:
        shutil.copy(waymo_src / "utils" / name, pkg / "waymo_open_dataset" / "utils" / name)
    shutil.copy(Path(OPENPCDET_ROOT) / "pcdet/datasets/waymo/waymo_utils.py", pkg / "pcdet/datasets/waymo")
    (pkg / "pcdet/utils/common_utils.py").write_text(_drop_info_with_name_source())
    return pkg


def test_raw_conversion_equals_openpcdet_under_tensorflow(tmp_path):
    waymo_raw_writer.write_dataset(tmp_path / "data", 4, seed=11, frames_per_sequence=2, azimuth_steps=512,
                                   log=lambda *_: None)
    raw = tmp_path / "data" / "raw_data"
    ours, theirs = tmp_path / "ours", tmp_path / "theirs"
    convert.convert_raw_data(raw, ours, [p.stem for p in raw.glob("*.tfrecord")], progress=False)
    env = dict(os.environ, CUDA_VISIBLE_DEVICES="-1", TF_CPP_MIN_LOG_LEVEL="2", OMP_NUM_THREADS="1")
    subprocess.run([TF_PYTHON, "-c", DRIVER, str(_openpcdet_tree(tmp_path / "oracle")), str(raw), str(theirs)],
                   check=True, env=env, stdout=subprocess.DEVNULL)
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
