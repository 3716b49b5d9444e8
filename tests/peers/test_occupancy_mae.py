"""Occupancy-MAE (pcdet_trail/peers/occupancy_mae.py, OccupancyMAEPretrain): range-aware masking keeps exact
shares per bucket without repeats, the masked voxels leave the encoder's input and are among the predicted
targets, the loss is lowest for the true occupancy, and a few steps train a backbone that loads into SECOND."""
import copy

import numpy as np
import pytest
import torch
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.datasets.dataset import ROOT_DIR
from pcdet_trail.models import build_network, load_data_to_device
from pcdet_trail.peers import occupancy_mae as occ
from pcdet_trail.utils.errors import ConfigError
from peer_helpers import make_dataset, train_steps, transfer_report_into_second, unlabelled_kitti  # noqa: F401

CFG = ROOT_DIR / "cfgs" / "peer_models" / "second_tiny_occupancy_mae_kitti.yaml"


def test_range_aware_keep_takes_exact_shares_per_frame_and_bucket():
    cfg = occ.MaskConfig(ratio=0.6, bands=(10.0, 20.0), offsets=(0.0, -0.2, -0.4))
    distances = torch.cat([torch.full((50,), 5.0), torch.full((30,), 15.0), torch.full((20,), 25.0)] * 2)
    batch_idx = torch.cat([torch.zeros(100), torch.ones(100)]).long()
    keep = occ.range_aware_keep(distances.double(), batch_idx, cfg, torch.Generator().manual_seed(0))
    for b in (0, 1):
        frame = keep[batch_idx == b]
        assert frame[:50].sum() == 20 and frame[50:80].sum() == 18 and frame[80:].sum() == 16  # keep 0.4 / 0.6 / 0.8
    again = occ.range_aware_keep(distances.double(), batch_idx, cfg, torch.Generator().manual_seed(0))
    other = occ.range_aware_keep(distances.double(), batch_idx, cfg, torch.Generator().manual_seed(1))
    assert torch.equal(keep, again) and not torch.equal(keep, other)


def test_voxel_distances_in_metres_and_in_the_release_index_units():
    coords = torch.tensor([[0, 0, 256, 256], [0, 3, 256, 356]])  # [b, z, y, x] on a ±25.6 m, 0.1 m grid
    metres = occ.voxel_distances(coords, [0.1, 0.1, 0.1], [-25.6, -25.6, -3, 25.6, 25.6, 1], "metres")
    assert torch.allclose(metres, torch.tensor([0.05 * 2 ** 0.5, ((10.05) ** 2 + 0.05 ** 2) ** 0.5],
                                               dtype=torch.float64), atol=1e-9)
    index = occ.voxel_distances(coords, [0.1, 0.1, 0.1], [-25.6, -25.6, -3, 25.6, 25.6, 1], "voxel_index")
    assert torch.allclose(index, torch.tensor([256 * 2 ** 0.5, (256 ** 2 + 356 ** 2) ** 0.5], dtype=torch.float64))


def test_decoder_reaches_the_grid_and_z_strides_cover_it():
    assert occ.z_strides(2, 41, 3) == [4, 3, 2]  # KITTI's 41 (the release: 2, 4, 3)
    decoder = occ.OccupancyDecoder(16, 2, (40, 64, 48), channels=(8, 4))
    assert decoder(torch.randn(1, 16, 2, 8, 6)).shape == (1, 40, 64, 48)
    coarse = occ.OccupancyDecoder(16, 2, (20, 32, 24), channels=(8, 4), target_stride=2)
    assert coarse(torch.randn(1, 16, 2, 8, 6)).shape == (1, 20, 32, 24)
    with pytest.raises(ConfigError, match="TARGET_STRIDE: expected one of"):
        occ.OccupancyDecoder(16, 2, (20, 32, 24), target_stride=3)


def test_loss_is_lowest_for_the_true_occupancy():
    coords = torch.tensor([[0, 1, 2, 3], [0, 0, 0, 0], [1, 2, 3, 1]])
    target = occ.occupancy_target(coords, 2, (3, 4, 4))
    assert target.sum() == 3 and target[1, 2, 3, 1] == 1
    perfect = (target * 2 - 1) * 12.0
    shuffled = perfect.flatten()[torch.randperm(perfect.numel(), generator=torch.Generator().manual_seed(0))]
    loss_true, scalars = occ.occupancy_loss(perfect, target, coords[:1])
    loss_shuffled, _ = occ.occupancy_loss(shuffled.reshape(perfect.shape), target, coords[:1])
    assert float(loss_true) < 1e-4 < float(loss_shuffled)
    assert scalars["occ_recall_masked"] == 100.0 and scalars["occ_empty_acc"] == 100.0
    assert torch.equal(occ.cells(torch.tensor([[1, 5, 2, 7]]), 2), torch.tensor([[1, 2, 1, 3]]))


def test_masked_voxels_leave_the_input_and_are_predicted(unlabelled_kitti):
    cfg = cfg_from_yaml_file(CFG, EasyDict())
    dataset, loader = make_dataset(cfg, unlabelled_kitti)
    torch.manual_seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    batch = load_data_to_device(next(iter(loader)), "cpu")
    all_coords = torch.as_tensor(batch["voxel_coords"]).clone()
    masked = model.mask_voxels(model.vfe(batch))
    kept, dropped = masked["voxel_coords"], masked["occupancy_masked_coords"]
    assert kept.shape[0] + dropped.shape[0] == all_coords.shape[0] and masked["voxel_features"].shape[0] == len(kept)
    as_set = lambda c: {tuple(r) for r in c.long().tolist()}  # noqa: E731
    assert as_set(kept) | as_set(dropped) == as_set(all_coords) and not (as_set(kept) & as_set(dropped))
    share = dropped.shape[0] / all_coords.shape[0]
    assert 0.45 < share < 0.55  # every voxel of the ±25.6 m range lies within 30 m: RATIO 0.5
    target = occ.occupancy_target(masked["occupancy_voxel_coords"], 2, model.grid_dhw)
    c = dropped.long()
    assert bool((target[c[:, 0], c[:, 1], c[:, 2], c[:, 3]] == 1).all())  # the masked voxels are targets


def test_pretraining_steps_lower_the_loss_and_the_backbone_loads_into_second(unlabelled_kitti, tmp_path):
    cfg = cfg_from_yaml_file(CFG, EasyDict())
    cfg.MODEL.OCCUPANCY_MAE.TARGET_STRIDE = 2
    dataset, loader = make_dataset(cfg, unlabelled_kitti)
    torch.manual_seed(0)
    np.random.seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    losses, tb_dict = train_steps(model, next(iter(loader)), 4, 3e-3)
    assert losses[-1] < losses[0] and {"occ_recall_masked", "occ_empty_acc"} <= set(tb_dict)
    report = transfer_report_into_second(model, dataset, ("backbone_3d",))
    assert all(k.startswith("occupancy_decoder.") for k in report["not_in_model"])


def test_bad_occupancy_cfg_is_a_one_line_error(unlabelled_kitti):
    cfg = cfg_from_yaml_file(CFG, EasyDict())
    dataset, _ = make_dataset(cfg, unlabelled_kitti)
    for block, message in (({"MASKED": 0.5}, "unknown key"), ({"MASK": {"RATIO": 0.9, "RATIO_OFFSETS": [0, 0.2, 0]}},
                                                              "must lie in \\[0, 1\\)"),
                           ({"MASK": {"DISTANCE": "miles"}}, "DISTANCE: expected one of")):
        model_cfg = copy.deepcopy(cfg.MODEL)
        model_cfg.OCCUPANCY_MAE = EasyDict(block)
        with pytest.raises(ConfigError, match=message):
            build_network(model_cfg, 3, dataset)
