"""TraIL MAE: shapes, masking and order invariance, empty proposals, gradients, the single-head ablation."""
import pytest
import torch

from pcdet_trail.trail.mae import TrailMAE, masked_attention


def inputs(num=5, nsample=6, channels=12, seed=0):
    gen = torch.Generator().manual_seed(seed)
    x_c = torch.randn(num, channels, generator=gen)
    x_n = torch.randn(num, nsample, channels, generator=gen)
    mask = torch.rand(num, nsample, generator=gen) > 0.3
    mask[:, 0] = True
    return x_c, x_n, mask


@pytest.mark.parametrize("num_heads", [1, 4])
def test_shape_padding_and_neighbour_order(num_heads):
    torch.manual_seed(0)
    mae = TrailMAE(12, num_layers=3, num_heads=num_heads).eval()
    x_c, x_n, mask = inputs()
    out = mae(x_c, x_n, mask)
    assert out.shape == (5, 12)
    # extra padded neighbours (garbage, even NaN) do not change the output
    pad = torch.full((5, 3, 12), float("nan"))
    padded = mae(x_c, torch.cat([x_n, pad], 1), torch.cat([mask, torch.zeros(5, 3, dtype=torch.bool)], 1))
    assert torch.allclose(padded, out, atol=1e-6)
    # masked slots may hold anything
    junk = torch.where(mask[..., None], x_n, torch.randn_like(x_n) * 100)
    assert torch.allclose(mae(x_c, junk, mask), out, atol=1e-6)
    # neighbour permutation
    perm = torch.randperm(6)
    assert torch.allclose(mae(x_c, x_n[:, perm], mask[:, perm]), out, atol=1e-5)


def test_all_masked_proposal_is_finite_and_keeps_the_residual_path():
    torch.manual_seed(1)
    mae = TrailMAE(12, num_layers=2, num_heads=3).eval()
    x_c, x_n, mask = inputs()
    mask[2] = False
    out = mae(x_c, x_n, mask)
    assert torch.isfinite(out).all()
    # with no neighbour the attention output is zero: equals a run on a neighbour-free copy
    alone = mae(x_c[2:3], torch.zeros(1, 1, 12), torch.zeros(1, 1, dtype=torch.bool))
    assert torch.allclose(out[2:3], alone, atol=1e-6)
    # a proposal set without neighbour slots behaves like all-masked neighbours
    empty = mae(x_c, torch.zeros(5, 0, 12))
    assert torch.allclose(empty, mae(x_c, x_n, torch.zeros_like(mask)), atol=1e-6)
    # without a mask every neighbour counts
    full = mae(x_c, x_n, None)
    assert torch.allclose(full, mae(x_c, x_n, torch.ones_like(mask)), atol=1e-6)


def test_masked_attention_weights():
    q = torch.tensor([[[1.0, 0.0]]])  # (N=1, H=1, D'=2)
    k = torch.tensor([[[[1.0, 0.0], [0.0, 1.0], [5.0, 5.0]]]])  # (1, 1, K=3, 2)
    v = torch.tensor([[[[1.0, 0.0], [0.0, 1.0], [9.0, 9.0]]]])
    mask = torch.tensor([[True, True, False]])
    out = masked_attention(q, k, v, mask, torch.nn.Identity())
    w = torch.softmax(torch.tensor([1.0, 0.0]) / 2 ** 0.5, dim=0)
    assert torch.allclose(out[0, 0], w)


def test_gradients_flow_and_options():
    torch.manual_seed(2)
    mae = TrailMAE(10, num_layers=3, num_heads=4, ffn_channels=16, dropout=0.1)  # 10 -> attention width 12
    x_c, x_n, mask = inputs(channels=10)
    x_c.requires_grad_(True)
    x_n.requires_grad_(True)
    mae(x_c, x_n, mask).pow(2).sum().backward()
    assert torch.isfinite(x_c.grad).all() and x_c.grad.abs().sum() > 0
    assert torch.isfinite(x_n.grad).all()
    assert torch.all(x_n.grad[~mask] == 0) and x_n.grad[mask].abs().sum() > 0
    for name, param in mae.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
    layered = TrailMAE(10, num_layers=2, num_heads=1, relative_to="layer").eval()
    assert layered(x_c.detach(), x_n.detach(), mask).shape == (5, 10)
    with pytest.raises(ValueError, match="attn_channels"):
        TrailMAE(10, num_heads=4, attn_channels=10)
    with pytest.raises(ValueError, match="relative_to"):
        TrailMAE(10, relative_to="centre")
    with pytest.raises(ValueError, match="x_n"):
        mae(x_c, x_n[..., :5], mask)
