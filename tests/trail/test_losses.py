"""D&S module: IPD (code and paper forms), Sinkhorn, ICS, the projection head and the total loss."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from pcdet_trail.trail.heads import DSHead
from pcdet_trail.trail.losses import DSLoss, ics_loss, ipd_loss, ipd_loss_paper, sinkhorn


def unit_rows(num, dim, seed):
    return F.normalize(torch.randn(num, dim, generator=torch.Generator().manual_seed(seed)), dim=1)


# ----------------------------------------------------------------------------------------------- IPD
@pytest.mark.parametrize("num", [1, 4, 16])
def test_ipd_orthonormal_identical_views(num):
    z = torch.eye(32)[:num]  # orthonormal rows, both views identical
    loss, accuracy = ipd_loss(z, z.clone(), temperature=0.1, return_accuracy=True)
    expected = math.log(1 + (2 * num - 2) * math.exp(-10))
    assert abs(loss.item() - expected) < 1e-6
    assert accuracy.item() == 100.0
    paper = ipd_loss_paper(z, z.clone(), temperature=0.1)
    assert abs(paper.item() - 2 * math.log(1 + (num - 1) * math.exp(-10))) < 1e-6


def test_ipd_equals_cross_entropy_over_positive_and_negatives():
    z1, z2 = unit_rows(6, 8, 1), unit_rows(6, 8, 2)
    tau = 0.2
    rows = torch.cat([z1, z2]).double()
    total = 0.0
    for i in range(12):  # the code form written out row by row
        pos = (i + 6) % 12
        negatives = [j for j in range(12) if j not in (i, pos)]
        logits = torch.stack([rows[i] @ rows[pos]] + [rows[i] @ rows[j] for j in negatives]) / tau
        total += -torch.log_softmax(logits, 0)[0].item()
    assert abs(ipd_loss(z1, z2, tau).item() - total / 12) < 1e-5
    # paper form: other-view denominator only, both directions summed
    sim = (z1 @ z2.t()).double() / tau
    paper = -(torch.log_softmax(sim, 1).diagonal().mean() + torch.log_softmax(sim, 0).diagonal().mean())
    assert abs(ipd_loss_paper(z1, z2, tau).item() - paper.item()) < 1e-5


def test_ipd_accuracy_counts_rows_whose_positive_wins():
    z1 = torch.eye(4)
    z2 = torch.eye(4)[[0, 1, 3, 2]]  # proposals 2 and 3 swapped in view 2
    _, accuracy = ipd_loss(z1, z2, return_accuracy=True)
    assert accuracy.item() == 50.0


# ----------------------------------------------------------------------------------------------- Sinkhorn / ICS
def numpy_sinkhorn(scores: np.ndarray, eps: float, iterations: int) -> np.ndarray:
    q = np.exp(scores / eps).T
    q /= q.sum()
    clusters, rows = q.shape
    for _ in range(iterations):
        q /= q.sum(axis=1, keepdims=True)
        q /= clusters
        q /= q.sum(axis=0, keepdims=True)
        q /= rows
    return (q * rows).T


def test_sinkhorn_rows_columns_dtype_and_no_grad():
    scores = (unit_rows(256, 16, 3) @ unit_rows(32, 16, 4).t()).double().requires_grad_(True)  # cosines
    codes = sinkhorn(scores, epsilon=0.03, iterations=3)
    assert codes.dtype == torch.float32 and not codes.requires_grad
    assert torch.allclose(codes.sum(1), torch.ones(256), atol=1e-5)
    # equipartition: each prototype gets about B / K = 8 rows; 3 iterations halve the imbalance of a
    # plain softmax(s / eps) on this input, and more iterations converge to exactly 8
    spread = (codes.sum(0) - 8.0).abs().max()
    plain = (torch.softmax(scores.detach().float() / 0.03, dim=1).sum(0) - 8.0).abs().max()
    assert abs(codes.sum().item() - 256.0) < 1e-3 and spread < 0.7 * plain
    converged = sinkhorn(scores, epsilon=0.03, iterations=100).sum(0)
    assert torch.allclose(converged, torch.full((32,), 8.0), atol=1e-3)
    ref = numpy_sinkhorn(scores.detach().numpy(), 0.03, 3)
    assert np.allclose(codes.numpy(), ref, atol=1e-5)


def test_ics_crafted_case_by_hand():
    s1 = torch.tensor([[0.9, -0.2], [0.1, 0.4]])
    s2 = torch.tensor([[0.5, 0.3], [-0.6, 0.8]])
    eps, tau = 0.5, 0.1

    def codes(s):  # Sinkhorn by hand for B = K = 2, one iteration
        q = [[math.exp(s[b][c] / eps) for b in range(2)] for c in range(2)]  # (K, B)
        total = sum(map(sum, q))
        q = [[v / total for v in row] for row in q]
        q = [[v / sum(row) / 2 for v in row] for row in q]
        cols = [q[0][b] + q[1][b] for b in range(2)]
        q = [[q[c][b] / cols[b] / 2 for b in range(2)] for c in range(2)]
        return [[2 * q[c][b] for c in range(2)] for b in range(2)]  # (B, K)

    def cross(q, s):
        total = 0.0
        for b in range(2):
            norm = math.log(sum(math.exp(v / tau) for v in s[b]))
            total += -sum(q[b][c] * (s[b][c] / tau - norm) for c in range(2))
        return total / 2

    expected = cross(codes(s1.tolist()), s2.tolist()) + cross(codes(s2.tolist()), s1.tolist())
    got = ics_loss(s1, s2, temperature=tau, epsilon=eps, iterations=1)
    assert abs(got.item() - expected) < 1e-5


def test_sinkhorn_stays_finite_when_a_prototype_underflows():
    """Scores spread far beyond [-1, 1]: exp((s - max) / eps) of a whole prototype row is 0 in float32."""
    scores = torch.tensor([[10.0, 0.0, -10.0], [9.0, 1.0, -10.0]])
    q = sinkhorn(scores, epsilon=0.03, iterations=3)
    assert torch.isfinite(q).all()
    torch.testing.assert_close(q.sum(dim=1), torch.ones(2))
    assert (q[:, 2] == 0).all()  # the underflowed prototype keeps no mass


def test_ics_gradient_only_through_predictions():
    torch.manual_seed(0)
    s1 = torch.randn(8, 4, requires_grad=True)
    s2 = torch.randn(8, 4, requires_grad=True)
    ics_loss(s1, s2).backward()
    assert torch.isfinite(s1.grad).all() and s1.grad.abs().sum() > 0
    assert torch.isfinite(s2.grad).all() and s2.grad.abs().sum() > 0


# ----------------------------------------------------------------------------------------------- head + total
def test_ds_head_shapes_norms_and_prototypes():
    torch.manual_seed(5)
    head = DSHead(20, hidden=16, embed=8, num_prototypes=6)
    with torch.no_grad():
        head.prototypes.weight.mul_(3.0)
    y1, y2 = torch.randn(10, 20), torch.randn(10, 20)
    z1, z2, s1, s2 = head.forward_views(y1, y2)
    assert z1.shape == (10, 8) and s2.shape == (10, 6)
    assert torch.allclose(head.prototypes.weight.norm(dim=1), torch.ones(6), atol=1e-6)
    assert torch.allclose(z1.norm(dim=1), torch.ones(10), atol=1e-5)
    assert s1.abs().max() <= 1 + 1e-5
    bn = head.shared[1]
    assert bn.eps == 1e-3 and bn.momentum == 0.01 and head.shared[0].bias is None
    assert head.prototypes.bias is None and head.cluster.bias is None and head.instance[0].bias is None
    z, s = head(torch.cat([y1, y2]))
    assert torch.allclose(z[:10], z1, atol=1e-6)  # forward_views = one pass over both views


def test_ds_loss_total_and_tb_dict():
    torch.manual_seed(6)
    head = DSHead(12, hidden=16, embed=8, num_prototypes=5)
    z1, z2, s1, s2 = head.forward_views(torch.randn(7, 12), torch.randn(7, 12))
    criterion = DSLoss(alpha=0.7, beta=0.2, temperature=0.1, epsilon=0.05, iterations=3)
    loss, tb = criterion(z1, z2, s1, s2)
    expected = 0.7 * ipd_loss(z1, z2, 0.1) + 0.2 * ics_loss(s1, s2, 0.1, 0.05, 3)
    assert abs(loss.item() - expected.item()) < 1e-5
    assert set(tb) == {"loss_ipd", "loss_ics", "ipd_acc", "loss_ds"}
    assert 0.0 <= tb["ipd_acc"] <= 100.0
    loss.backward()
    assert head.shared[0].weight.grad.abs().sum() > 0 and head.prototypes.weight.grad is not None
    paper, _ = DSLoss(ipd_form="paper")(z1.detach(), z2.detach(), s1.detach(), s2.detach())
    assert abs(paper.item() - (ipd_loss_paper(z1, z2).item() + 0.005 * ics_loss(s1, s2).item())) < 1e-5
    with pytest.raises(ValueError, match="temperature"):
        DSLoss(temperature=0.0)
    with pytest.raises(ValueError, match="z1, z2"):
        ipd_loss(z1, z2[:3])
