"""PointContrast (pcdet_trail/peers/point_contrast.py, PointContrastPretrain): matched rows pair the same sweep point,
the hardest-contrastive loss is zero for a perfect match and not for a shuffled one, an anchor's own match is never
its negative, and a few steps on paired views train a backbone that loads into SECOND."""
import copy

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from easydict import EasyDict

from pcdet_trail.config import cfg_from_yaml_file
from pcdet_trail.datasets.dataset import ROOT_DIR
from pcdet_trail.models import build_network
from pcdet_trail.peers import point_contrast as pc
from pcdet_trail.utils.errors import ConfigError
from peer_helpers import make_dataset, train_steps, transfer_report_into_second, unlabelled_kitti  # noqa: F401

CFG = ROOT_DIR / "cfgs" / "peer_models" / "second_tiny_pointcontrast_kitti.yaml"


def test_matched_rows_pair_the_same_sweep_point():
    index0 = torch.tensor([7, 3, 9, 12, 5])
    index1 = torch.tensor([5, 8, 7, 12])
    rows0, rows1 = pc.matched_rows(index0, index1)
    assert torch.equal(index0[rows0], index1[rows1]) and sorted(index0[rows0].tolist()) == [5, 7, 12]


def _spread(n: int, dim: int = 8, seed: int = 0) -> torch.Tensor:
    """n unit vectors far from each other (one-hot directions)."""
    return F.normalize(torch.eye(dim)[:n] + 0.01 * torch.randn(n, dim, generator=torch.Generator().manual_seed(seed)),
                       dim=1)


def test_loss_is_zero_for_a_perfect_match_and_not_for_a_shuffled_one():
    feats = _spread(6)
    ids = torch.arange(6)
    cand_ids = torch.arange(6)
    pos, neg, scalars = pc.hardest_contrastive_loss(feats, feats.clone(), feats, feats.clone(), ids, cand_ids,
                                                    cand_ids, 0.1, 1.4)
    assert float(pos) == 0.0 and float(neg) == 0.0 and scalars["pc_match_acc"] == 100.0  # √2 > 1.4 between points
    shuffled = feats[torch.tensor([1, 2, 3, 4, 5, 0])]
    pos_s, neg_s, scalars_s = pc.hardest_contrastive_loss(feats, shuffled, feats, shuffled, ids, cand_ids,
                                                          torch.tensor([1, 2, 3, 4, 5, 0]), 0.1, 1.4)
    # view 1 holds each anchor's feature under its true id: only the 1 -> 0 direction keeps negatives, (1.4 - 0)² / 2
    assert float(pos_s) > 1.0 and float(neg_s) == pytest.approx(1.4 ** 2 / 2, abs=1e-2)
    assert scalars_s["pc_match_acc"] == 0.0


def test_an_anchor_match_is_never_its_negative():
    """The only candidate near the anchor is its own match: it is dropped, and no negative term is left for it."""
    anchor = F.normalize(torch.tensor([[1.0, 0.0]]), dim=1)
    cand = F.normalize(torch.tensor([[1.0, 0.0], [-1.0, 0.0]]), dim=1)  # candidate 0 is the match itself
    pos, neg, _ = pc.hardest_contrastive_loss(anchor, anchor, cand, cand, torch.tensor([4]), torch.tensor([4, 9]),
                                              torch.tensor([4, 9]), 0.1, 1.4)
    assert float(neg) == 0.0
    pos, neg_other, _ = pc.hardest_contrastive_loss(anchor, anchor, cand, cand, torch.tensor([4]),
                                                    torch.tensor([5, 9]), torch.tensor([5, 9]), 0.1, 1.4)
    assert float(neg_other) == pytest.approx(1.4 ** 2, abs=1e-3)  # another point at distance 0: the full margin


def test_sample_rows_draws_without_replacement():
    index0, index1 = torch.arange(100), torch.arange(50, 150)
    draw = pc.sample_rows(index0, index1, 30, 20, torch.Generator().manual_seed(0))
    assert torch.equal(index0[draw["anchor0"]], index1[draw["anchor1"]]) and len(set(draw["anchor0"].tolist())) == 30
    assert len(set(draw["cand0"].tolist())) == 20 and len(set(draw["cand1"].tolist())) == 20
    with pytest.raises(ValueError, match="share no point"):
        pc.sample_rows(torch.arange(5), torch.arange(5, 10), 3, 3, torch.Generator())


def test_pretraining_steps_lower_the_loss_and_the_backbone_loads_into_second(unlabelled_kitti):
    cfg = cfg_from_yaml_file(CFG, EasyDict())
    cfg.MODEL.POINT_CONTRAST.NUM_POS = 256
    dataset, loader = make_dataset(cfg, unlabelled_kitti, batch_size=1)
    torch.manual_seed(0)
    np.random.seed(0)
    model = build_network(cfg.MODEL, len(cfg.CLASS_NAMES), dataset)
    losses, tb_dict = train_steps(model, next(iter(loader)), 4, 1e-3)
    assert losses[-1] < losses[0] and {"pc_match_acc", "health_emb_std", "health_rank"} <= set(tb_dict)
    report = transfer_report_into_second(model, dataset, ("backbone_3d", "backbone_2d"))
    assert {k.split(".")[0] for k in report["not_in_model"]} == {"point_contrast_head"}


def test_without_paired_views_and_bad_keys_are_one_line_errors(unlabelled_kitti):
    cfg = cfg_from_yaml_file(CFG, EasyDict())
    dataset, _ = make_dataset(cfg, unlabelled_kitti, batch_size=1)
    model_cfg = copy.deepcopy(cfg.MODEL)
    model_cfg.POINT_CONTRAST.NUM_POSITIVES = 3
    with pytest.raises(ConfigError, match="unknown key"):
        build_network(model_cfg, 3, dataset)
    model = build_network(cfg.MODEL, 3, dataset)
    with pytest.raises(ValueError, match="no 'trail_point_index'; set DATA_CONFIG.TRAIL_VIEWS"):
        model({"batch_size": 2, "points": torch.zeros(4, 5)})
