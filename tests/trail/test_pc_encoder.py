"""ProposalContrast's proposal encoder (vector attention + relative-position MLP, pcdet_trail/trail/pc_encoder.py)."""
import pytest
import torch

from pcdet_trail.trail.pc_encoder import ProposalContrastEncoder


def _inputs(n=5, k=6, c=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(n, c, generator=g), torch.randn(n, k, c, generator=g), torch.randn(n, k, 3, generator=g)


def test_shapes_widths_and_residual():
    enc = ProposalContrastEncoder(32)
    x_c, x_n, rel = _inputs()
    y = enc(x_c, x_n, rel)
    assert y.shape == (5, 32) and enc.query.out_features == 8 and enc.query.bias is None
    assert enc.attn_mlp[0].out_features == 32 and enc.pos_mlp[0].out_features == 64
    torch.nn.init.zeros_(enc.out_proj.weight)
    torch.testing.assert_close(enc(x_c, x_n, rel), x_c)  # y = x_c + W_o (...)
    assert ProposalContrastEncoder(32, attn_channels=12).value.out_features == 12


def test_neighbour_order_and_padding_do_not_matter():
    torch.manual_seed(0)
    enc = ProposalContrastEncoder(32)
    x_c, x_n, rel = _inputs()
    perm = torch.randperm(6)
    torch.testing.assert_close(enc(x_c, x_n, rel), enc(x_c, x_n[:, perm], rel[:, perm]))
    mask = torch.ones(5, 6, dtype=torch.bool)
    mask[:, 4:] = False
    padded_n, padded_rel = x_n.clone(), rel.clone()
    padded_n[:, 4:] = float("nan")  # padding never enters the arithmetic
    padded_rel[:, 4:] = 1e6
    torch.testing.assert_close(enc(x_c, padded_n, padded_rel, mask), enc(x_c, x_n[:, :4], rel[:, :4]))
    empty = torch.zeros(5, 6, dtype=torch.bool)
    torch.testing.assert_close(enc(x_c, x_n, rel, empty), x_c)  # no valid neighbour: y = x_c


def test_relative_positions_change_the_encoding():
    torch.manual_seed(0)
    enc = ProposalContrastEncoder(32)
    x_c, x_n, rel = _inputs()
    assert not torch.allclose(enc(x_c, x_n, rel), enc(x_c, x_n, 2.0 * rel))
    with pytest.raises(ValueError, match="rel_pos: expected shape"):
        enc(x_c, x_n, rel[:, :, :2])
    with pytest.raises(ValueError, match="channels: expected a positive int"):
        ProposalContrastEncoder(0)
