"""Planted info, db-info and result pickles are refused by the dataset code and the evaluators; the payload
never runs."""
import pickle
import shutil

import pytest

from pcdet_trail.datasets import KittiDataset
from pcdet_trail.datasets.waymo import waymo_eval
from pcdet_trail.utils.errors import UnsafePickleError
from pcdet_trail.utils.pickle_io import TRUST_ENV

CLASSES = ["Car", "Pedestrian", "Cyclist"]


class Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('pwned')",)


@pytest.fixture
def planted_kitti(kitti_root, tmp_path, monkeypatch):
    monkeypatch.delenv(TRUST_ENV, raising=False)
    root = tmp_path / "kitti"
    shutil.copytree(kitti_root, root)
    return root, tmp_path / "pwned.txt"


def test_planted_kitti_infos_are_refused(planted_kitti, kitti_cfg):
    root, marker = planted_kitti
    (root / "kitti_infos_val.pkl").write_bytes(pickle.dumps([{"point_cloud": Payload(marker)}]))
    with pytest.raises(UnsafePickleError, match=r"kitti_infos_val.pkl refers to builtins.exec"):
        KittiDataset(kitti_cfg, CLASSES, training=False, root_path=root)
    assert not marker.exists()


def test_planted_dbinfos_are_refused(planted_kitti, kitti_cfg):
    root, marker = planted_kitti
    (root / "kitti_dbinfos_train.pkl").write_bytes(pickle.dumps({"Car": [Payload(marker)]}))
    with pytest.raises(UnsafePickleError, match=r"kitti_dbinfos_train.pkl refers to builtins.exec"):
        KittiDataset(kitti_cfg, CLASSES, training=True, root_path=root)
    assert not marker.exists()


def test_planted_result_pickle_is_refused_by_the_waymo_evaluator(tmp_path, monkeypatch):
    monkeypatch.delenv(TRUST_ENV, raising=False)
    marker = tmp_path / "pwned.txt"
    result = tmp_path / "result.pkl"
    result.write_bytes(pickle.dumps([{"name": Payload(marker)}]))
    with pytest.raises(UnsafePickleError, match=r"--pred_infos .*result.pkl refers to builtins.exec"):
        waymo_eval.main(["--pred_infos", str(result), "--gt_infos", str(result)])
    assert not marker.exists()
