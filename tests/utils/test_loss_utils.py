"""Losses of pcdet_trail.utils.loss_utils against independent formulas and torch's own losses."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pcdet_trail.utils import loss_utils


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def test_sigmoid_focal_matches_closed_form():
    g = _gen()
    logits = torch.randn(2, 5, 3, generator=g)
    target = torch.zeros(2, 5, 3)
    target[0, 1, 2] = 1
    target[1, 4, 0] = 1
    weights = torch.rand(2, 5, generator=g)
    loss = loss_utils.SigmoidFocalClassificationLoss(gamma=2.0, alpha=0.25)(logits, target, weights)

    p = torch.sigmoid(logits)
    pos = -0.25 * (1 - p) ** 2 * torch.log(p)
    neg = -0.75 * p ** 2 * torch.log(1 - p)
    expected = torch.where(target == 1, pos, neg) * weights[..., None]
    assert loss.shape == (2, 5, 3)
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-7)


def test_sigmoid_focal_stable_for_large_logits():
    logits = torch.tensor([[[80.0, -80.0]]])
    target = torch.tensor([[[1.0, 0.0]]])
    loss = loss_utils.SigmoidFocalClassificationLoss()(logits, target, torch.ones(1, 1))
    assert torch.isfinite(loss).all() and float(loss.max()) < 1e-20


def test_sigmoid_focal_rejects_bad_weights():
    with pytest.raises(ValueError, match="weights"):
        loss_utils.SigmoidFocalClassificationLoss()(torch.zeros(2, 3, 4), torch.zeros(2, 3, 4), torch.ones(2, 3, 4, 1))


@pytest.mark.parametrize("beta", [1.0 / 9.0, 1.0, 0.0])
def test_weighted_smooth_l1_equals_torch_smooth_l1(beta):
    g = _gen(1)
    pred, target = torch.randn(2, 6, 7, generator=g), torch.randn(2, 6, 7, generator=g)
    loss = loss_utils.WeightedSmoothL1Loss(beta=beta)(pred, target)
    expected = F.l1_loss(pred, target, reduction="none") if beta == 0 else \
        F.smooth_l1_loss(pred, target, reduction="none", beta=beta)
    torch.testing.assert_close(loss, expected)


def test_weighted_smooth_l1_code_and_anchor_weights_and_nan():
    pred = torch.tensor([[[1.0, 2.0, 0.05]]])
    target = torch.tensor([[[0.0, float("nan"), 0.0]]])
    loss_fn = loss_utils.WeightedSmoothL1Loss(beta=1.0 / 9.0, code_weights=[2.0, 1.0, 1.0])
    loss = loss_fn(pred, target, weights=torch.tensor([[0.5]]))
    beta = 1.0 / 9.0
    expected = torch.tensor([[[(2.0 - 0.5 * beta) * 0.5, 0.0, 0.5 * 0.05 ** 2 / beta * 0.5]]])
    torch.testing.assert_close(loss, expected)
    assert "code_weights" not in dict(loss_fn.state_dict())


def test_weighted_l1():
    pred = torch.tensor([[[1.0, -2.0], [0.5, 0.5]]])
    target = torch.tensor([[[0.0, 0.0], [float("nan"), 1.0]]])
    loss = loss_utils.WeightedL1Loss(code_weights=[1.0, 3.0])(pred, target, weights=torch.tensor([[1.0, 2.0]]))
    torch.testing.assert_close(loss, torch.tensor([[[1.0, 6.0], [0.0, 3.0]]]))


def test_weighted_cross_entropy_equals_torch():
    g = _gen(2)
    logits = torch.randn(2, 4, 3, generator=g)
    labels = torch.randint(0, 3, (2, 4), generator=g)
    one_hot = F.one_hot(labels, 3).float()
    weights = torch.rand(2, 4, generator=g)
    loss = loss_utils.WeightedCrossEntropyLoss()(logits, one_hot, weights)
    expected = F.cross_entropy(logits.reshape(-1, 3), labels.reshape(-1), reduction="none").view(2, 4) * weights
    torch.testing.assert_close(loss, expected)


def test_focal_loss_centernet_hand_case():
    gt = torch.zeros(1, 1, 2, 2)
    gt[0, 0, 0, 0] = 1.0
    gt[0, 0, 0, 1] = 0.5
    pred = torch.tensor([[[[0.8, 0.3], [0.1, 0.2]]]])
    loss = loss_utils.FocalLossCenterNet()(pred, gt)
    pos = math.log(0.8) * 0.2 ** 2
    neg = (math.log(0.7) * 0.3 ** 2 * 0.5 ** 4 + math.log(0.9) * 0.1 ** 2 + math.log(0.8) * 0.2 ** 2)
    assert float(loss) == pytest.approx(-(pos + neg), rel=1e-5)

    no_peak = loss_utils.FocalLossCenterNet()(pred, torch.zeros_like(gt))
    expected_neg = sum(math.log(1 - p) * p ** 2 for p in (0.8, 0.3, 0.1, 0.2))
    assert float(no_peak) == pytest.approx(-expected_neg, rel=1e-5)


def test_reg_loss_centernet_gathers_at_indices():
    output = torch.zeros(1, 2, 3, 4)  # (B, D, H, W)
    output[0, :, 1, 2] = torch.tensor([1.0, -1.0])  # flat index 1 * 4 + 2 = 6
    output[0, :, 2, 3] = torch.tensor([5.0, 5.0])  # flat index 11, masked out below
    ind = torch.tensor([[6, 11, 0]])
    mask = torch.tensor([[1, 0, 0]])
    target = torch.tensor([[[0.5, 0.0], [0.0, 0.0], [9.0, 9.0]]])
    loss = loss_utils.RegLossCenterNet()(output, mask, ind, target)
    torch.testing.assert_close(loss, torch.tensor([0.5, 1.0]))

    empty = loss_utils.RegLossCenterNet()(output, torch.zeros_like(mask), ind, target)
    torch.testing.assert_close(empty, torch.zeros(2))


def test_corner_loss_zero_for_same_and_flipped_box():
    box = torch.tensor([[1.0, 2.0, -1.0, 3.9, 1.6, 1.5, 0.3]])
    flipped = box.clone()
    flipped[0, 6] += np.pi
    assert float(loss_utils.get_corner_loss_lidar(box, box)) == pytest.approx(0.0, abs=1e-6)
    assert float(loss_utils.get_corner_loss_lidar(flipped, box)) == pytest.approx(0.0, abs=1e-5)
    shifted = box.clone()
    shifted[0, 0] += 2.0  # every corner moves 2 m: smooth-L1(2, beta 1) = 1.5
    assert float(loss_utils.get_corner_loss_lidar(shifted, box)) == pytest.approx(1.5, rel=1e-5)
