"""ops.onednn: float32 row GEMMs through oneDNN's linear with F.linear's / torch.mm's bits, forward and backward;
torch's own ops wherever oneDNN does not apply (autocast, other dtypes, more than 2-D)."""
import pytest
import torch
import torch.nn.functional as F

from pcdet_trail.ops import onednn

needs_onednn = pytest.mark.skipif(onednn.LINEAR is None,
                                  reason="this torch build has no torch.ops.mkldnn._linear_pointwise")


@needs_onednn
@pytest.mark.parametrize("rows, c_in, c_out, bias", [(4096, 64, 64, True), (777, 67, 48, True), (300, 16, 128, False)])
def test_linear_keeps_f_linears_bits_forward_and_backward(rows, c_in, c_out, bias):
    torch.manual_seed(rows)
    x = torch.randn(rows, c_in, requires_grad=True)
    weight = torch.randn(c_out, c_in, requires_grad=True)
    b = torch.randn(c_out, requires_grad=True) if bias else None
    g = torch.randn(rows, c_out)
    params = [x, weight] + ([b] if bias else [])
    ours = onednn.linear(x, weight, b)
    theirs = F.linear(x, weight, b)
    assert ours.grad_fn is not None and type(ours.grad_fn).__name__ == "_LinearBackward"
    assert torch.equal(ours, theirs)
    for a, c in zip(torch.autograd.grad(ours, params, g), torch.autograd.grad(theirs, params, g)):
        assert torch.equal(a, c)


@needs_onednn
def test_a_weight_slice_gets_its_gradient():
    """projected_table's case: the weight is a column slice of a conv's (out, in) view."""
    full = torch.randn(32, 3 + 20, requires_grad=True)
    x = torch.randn(500, 20)
    (grad,) = torch.autograd.grad(onednn.linear(x, full[:, 3:]).sum(), full)
    (ref,) = torch.autograd.grad(F.linear(x, full[:, 3:]).sum(), full)
    assert torch.equal(grad, ref) and torch.equal(grad[:, :3], torch.zeros(32, 3))


def test_falls_back_to_torch_where_onednn_does_not_apply(monkeypatch):
    x, w = torch.randn(10, 4), torch.randn(3, 4)
    for args in ((x.double(), w.double()), (x.view(2, 5, 4), w)):
        out = onednn.linear(*args)
        assert out.grad_fn is None and torch.equal(out, F.linear(*args))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert onednn.linear(x, w).dtype == torch.bfloat16  # autocast's F.linear
    monkeypatch.setattr(onednn, "ENABLED", False)
    assert not onednn.available(x, w)
