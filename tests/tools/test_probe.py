"""Linear probes of frozen BEV features (pcdet_trail/tools/probe.py): targets of hand-made boxes, read-outs of
crafted features (an informative channel is found, noise is not), and the command on a tiny simulated KITTI set."""
import json
import logging

import numpy as np
import pytest
import torch

from pcdet_trail.datasets.dataset import ROOT_DIR
from pcdet_trail.datasets.kitti.kitti_dataset import create_kitti_infos
from pcdet_trail.datasets.synthetic import kitti_writer, sensor
from pcdet_trail.tools import probe
from pcdet_trail.utils.errors import UsageError


def test_bev_cell_centres_and_occupancy_follow_the_grid():
    cells = probe.bev_cell_centres([0.0, -4.0, -3.0, 8.0, 4.0, 1.0], height=4, width=8)
    assert cells.shape == (32, 2)
    np.testing.assert_allclose(cells[0], [0.5, -3.0])  # row-major: (row 0 = lowest y, column 0 = lowest x)
    np.testing.assert_allclose(cells[9], [1.5, -1.0])
    occupied = probe.occupied_cells(np.array([[0.2, -3.9], [7.9, 3.9], [9.0, 0.0]]),
                                    [0.0, -4.0, -3.0, 8.0, 4.0, 1.0], 4, 8)
    assert occupied.nonzero()[0].tolist() == [0, 31]  # the point outside the range is ignored


def test_cell_targets_of_a_rotated_box():
    box = np.array([[5.0, 0.0, -1.0, 4.0, 2.0, 1.5, np.pi / 2]])  # 4 m along y after the rotation
    cells = np.array([[5.0, 1.8], [5.0, -1.8], [6.5, 0.0], [5.9, 0.0], [0.0, 0.0]])
    t = probe.cell_targets(cells, box, np.array([2]), num_classes=3)
    assert t["label"].tolist() == [2, 2, 0, 2, 0]
    assert t["fg"][:, 1].tolist() == [True, True, False, True, False] and not t["fg"][:, [0, 2]].any()
    np.testing.assert_allclose(t["heading"][0], [1.0, 0.0], atol=1e-12)  # sin, cos of pi/2
    np.testing.assert_allclose(t["axis"][0], [0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(t["size"][0], np.log([4.0, 2.0, 1.5]))
    np.testing.assert_allclose(t["offset"][0], [0.0, -1.8])
    assert not t["size"][2].any() and not t["offset"][4].any()  # background cells carry zeros


def _crafted(rng, n: int, informative: bool) -> probe.ProbeSet:
    """n cells, 10 % Car; 16 noise channels, plus (if informative) the label and sin/cos heading as channels."""
    label = (rng.random(n) < 0.1).astype(np.int64)
    heading = rng.uniform(-np.pi, np.pi, n) * label
    feats = rng.normal(size=(n, 16))
    if informative:
        feats[:, 0] += 5.0 * label
        feats[:, 1] = np.sin(heading) + 0.1 * feats[:, 1]
        feats[:, 2] = np.cos(heading) + 0.1 * feats[:, 2]
    targets = {"fg": np.stack([label == 1, np.zeros(n, bool), np.zeros(n, bool)], axis=1), "label": label,
               "heading": np.stack([np.sin(heading), np.cos(heading)], 1),
               "axis": np.stack([np.sin(2 * heading), np.cos(2 * heading)], 1),
               "size": rng.normal(size=(n, 3)) * label[:, None], "offset": rng.normal(size=(n, 2)) * label[:, None]}
    return probe.ProbeSet(feats, targets)


def test_read_outs_find_what_the_features_hold_and_nothing_else():
    rng = np.random.default_rng(0)
    names = ["Car", "Pedestrian", "Cyclist"]
    good = probe.probe_scores(_crafted(rng, 3000, True), _crafted(rng, 3000, True), names)
    rng = np.random.default_rng(0)
    noise = probe.probe_scores(_crafted(rng, 3000, False), _crafted(rng, 3000, False), names)
    assert good["Car_ap"] > 0.95 and noise["Car_ap"] < 2.0 * noise["Car_base"] < 0.3
    assert good["heading_r2"] > 0.9 and noise["heading_r2"] < 0.05
    assert good["size_r2"] < 0.05  # size is noise in both: no channel holds it
    assert np.isnan(good["Pedestrian_ap"])  # no positive cell: no score rather than a made-up one


def test_table_lists_every_initialisation():
    results = {"pre": {"Car_ap": 0.5, "Car_base": 0.04}, "random init, seed 0": {"Car_ap": 0.2, "Car_base": 0.04}}
    table = probe.format_table(results, ["Car"], "Car")
    assert "| pre | 0.500 |" in table and "| random init, seed 0 | 0.200 |" in table and "0.040" in table


@pytest.fixture(scope="module")
def tiny_kitti(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe_kitti")
    kitti_writer.write_dataset(root, 4, 0, seed=2, lidar=sensor.hdl64e(512), log=lambda *a: None, car_density=3.0)
    from easydict import EasyDict
    from pcdet_trail.config import cfg_from_yaml_file
    create_kitti_infos(cfg_from_yaml_file(ROOT_DIR / "cfgs" / "dataset_configs" / "kitti_dataset.yaml", EasyDict()),
                       ["Car", "Pedestrian", "Cyclist"], root, root, workers=1, logger=logging.getLogger("tests"))
    return root


def test_probe_command_scores_a_checkpoint_against_random_inits(tiny_kitti, tmp_path, monkeypatch):
    from easydict import EasyDict
    from pcdet_trail.config import cfg_from_yaml_file
    from pcdet_trail.datasets import build_dataloader
    from pcdet_trail.models import build_network

    cfg_file = ROOT_DIR / "cfgs" / "kitti_models" / "second_tiny.yaml"
    cfg = cfg_from_yaml_file(cfg_file, EasyDict())
    cfg.DATA_CONFIG.DATA_PATH = str(tiny_kitti)
    dataset, _, _ = build_dataloader(cfg.DATA_CONFIG, cfg.CLASS_NAMES, 1, False, workers=0, training=False)
    torch.manual_seed(7)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    ckpt = tmp_path / "seed7.pth"
    torch.save({"model_state": model.state_dict()}, ckpt)
    out = tmp_path / "probe"
    monkeypatch.chdir(tiny_kitti.parent)  # --data_path is relative to where the command runs (not to scripts/)
    results = probe.run(probe.parse_args(["--cfg_file", str(cfg_file), "--ckpt", str(ckpt), "--names", "seed 7",
                                          "--random_inits", "1", "--data_path", tiny_kitti.name,
                                          "--score_split", "train", "--out", str(out)]))
    assert list(results) == ["seed 7", "random init, seed 0"]
    ours, random_init = results["seed 7"]["Car_ap"], results["random init, seed 0"]["Car_ap"]
    assert 0.0 < ours <= 1.0 and ours != random_init  # the checkpoint was loaded (not a second seed-0 init)
    saved = json.loads((out / "probe.json").read_text())
    assert saved["results"]["seed 7"]["Car_ap"] == pytest.approx(results["seed 7"]["Car_ap"])
    assert (out / "probe.png").stat().st_size > 1000 and "| seed 7 |" in (out / "probe.md").read_text()
    for scores in results.values():  # both BEV maps' effective ranks, between 1 and their channels
        assert 1.0 <= scores["erank"] <= cfg.MODEL.BACKBONE_2D.NUM_UPSAMPLE_FILTERS[0] * 2 + 1e-6
        assert 1.0 <= scores["erank_3d"] <= cfg.MODEL.MAP_TO_BEV.NUM_BEV_FEATURES + 1e-6


def test_probe_command_names_a_missing_checkpoint(tiny_kitti, tmp_path, capsys):
    code = probe.main(["--cfg_file", str(ROOT_DIR / "cfgs" / "kitti_models" / "second_tiny.yaml"),
                       "--ckpt", str(tmp_path / "nope.pth"), "--data_path", str(tiny_kitti)])
    assert code == 1 and "nope.pth" in capsys.readouterr().err
    with pytest.raises(UsageError, match="--reg_class"):
        probe.run(probe.parse_args(["--cfg_file", str(ROOT_DIR / "cfgs" / "kitti_models" / "second_tiny.yaml"),
                                    "--reg_class", "Truck", "--data_path", str(tiny_kitti)]))


def test_effective_rank_counts_the_directions_the_features_use():
    rng = np.random.default_rng(0)
    assert probe.effective_rank(rng.normal(size=(20000, 8))) == pytest.approx(8.0, rel=0.02)
    line = np.outer(rng.normal(size=5000), rng.normal(size=16))  # every cell on one direction
    assert probe.effective_rank(line) == pytest.approx(1.0, abs=1e-3)
    two = np.concatenate([rng.normal(size=(5000, 2)), np.zeros((5000, 14))], axis=1)
    assert probe.effective_rank(two) == pytest.approx(2.0, rel=0.02)
    assert np.isnan(probe.effective_rank(np.ones((10, 3))))  # no spread: no rank rather than a made-up one
    table = probe.format_table({"pre": {"Car_ap": 0.5, "Car_base": 0.04, "erank": 5.7}}, ["Car"], "Car")
    assert "| effective rank |" in table.splitlines()[0] and table.splitlines()[2].endswith("| 5.700 |")
