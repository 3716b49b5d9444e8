"""The allow-list unpickler of info / db-info / result pickles: a planted `__reduce__` payload never runs."""
import collections
import os
import pickle

import numpy as np
import pytest

from pcdet_trail.utils.errors import DatasetError, PcdetTrailError, UnsafePickleError
from pcdet_trail.utils.pickle_io import TRUST_ENV, load_pickle


class WritesAFile:
    """Unpickling this runs `exec(...)`, which creates `marker` (the classic planted-pickle attack)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('pwned')",)


class CallsOsSystem:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


def _plant(path, payload_cls, marker, protocol):
    infos = [{"point_cloud": {"lidar_idx": "000001"}, "annos": payload_cls(marker)}]
    path.write_bytes(pickle.dumps(infos, protocol=protocol))
    return path


@pytest.mark.parametrize("payload_cls, global_name", [(WritesAFile, "builtins.exec"), (CallsOsSystem, os.system.__module__ + ".system")])
@pytest.mark.parametrize("protocol", [2, 4])
def test_a_malicious_info_pickle_is_refused_and_never_runs(tmp_path, monkeypatch, payload_cls, global_name, protocol):
    monkeypatch.delenv(TRUST_ENV, raising=False)
    marker = tmp_path / "pwned.txt"
    path = _plant(tmp_path / "kitti_infos_val.pkl", payload_cls, marker, protocol)
    with pytest.raises(UnsafePickleError) as err:
        load_pickle(path, list)
    message = str(err.value)
    assert not marker.exists()
    assert "\n" not in message and str(path) in message and global_name in message and TRUST_ENV in message
    assert isinstance(err.value, PcdetTrailError)  # the CLI prints it as one line


def test_trusted_opt_out_loads_with_plain_pickle(tmp_path, monkeypatch):
    """The opt-out really is a plain pickle.load: the same payload runs (which proves the payload is real)."""
    monkeypatch.delenv(TRUST_ENV, raising=False)
    marker = tmp_path / "pwned.txt"
    path = _plant(tmp_path / "trusted.pkl", WritesAFile, marker, 4)
    assert load_pickle(path, list, trusted=True)[0]["point_cloud"]["lidar_idx"] == "000001"
    assert marker.read_text() == "pwned"
    marker.unlink()
    monkeypatch.setenv(TRUST_ENV, "1")
    load_pickle(path, list)
    assert marker.exists()


@pytest.mark.parametrize("protocol", [2, 3, 4, 5])
def test_info_contents_round_trip(tmp_path, protocol):
    infos = [{
        "image": {"image_idx": "000001", "image_shape": np.array([375, 1242], dtype=np.int32)},
        "calib": {"P2": np.eye(4, dtype=np.float32)},
        "annos": {"name": np.array(["Car", "Pedestrian"]), "score": np.float32(0.5), "difficulty": np.int64(1),
                  "mixed": np.array([1, "a"], dtype=object), "flags": np.array([True, False])},
        "extra": (1, 2.5, None, b"raw", 3 + 4j, {1, 2}, frozenset([3]), bytearray(b"x")),
        "ordered": collections.OrderedDict(a=1),
        "record": np.zeros(2, dtype=[("a", "i4"), ("b", "f8")]),
    }]
    path = tmp_path / "infos.pkl"
    path.write_bytes(pickle.dumps(infos, protocol=protocol))
    loaded = load_pickle(path, list)
    annos = loaded[0]["annos"]
    assert annos["name"].tolist() == ["Car", "Pedestrian"] and annos["score"].dtype == np.float32
    assert np.array_equal(loaded[0]["calib"]["P2"], np.eye(4)) and loaded[0]["extra"] == infos[0]["extra"]
    assert loaded[0]["record"].dtype == infos[0]["record"].dtype


def test_numpy_1x_module_names_load(tmp_path):
    """Pickles written by numpy 1.x name `numpy.core.multiarray` (numpy 2 renamed it `numpy._core`)."""
    data = pickle.dumps({"a": np.arange(3.0), "s": np.float64(2.0)}, protocol=2)
    data = data.replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    path = tmp_path / "old.pkl"
    path.write_bytes(data)
    loaded = load_pickle(path, dict)
    assert loaded["a"].tolist() == [0.0, 1.0, 2.0] and loaded["s"] == 2.0


def test_truncated_wrong_type_and_missing_files_are_one_line(tmp_path):
    path = tmp_path / "cut.pkl"
    path.write_bytes(pickle.dumps([{"a": np.zeros(100)}])[:-20])
    with pytest.raises(DatasetError, match=r"cut.pkl is not a readable pickle"):
        load_pickle(path, list)
    path.write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(DatasetError, match=r"cut.pkl holds a dict, expected a list"):
        load_pickle(path, list)
    with pytest.raises(FileNotFoundError, match=r"--result_pkl .*none.pkl: no such file"):
        load_pickle(tmp_path / "none.pkl", what="--result_pkl")
