"""float32 GEMMs of tall, skinny row matrices through oneDNN's linear, behind torch.mm's / F.linear's values.

The CPU wheels of torch multiply float32 matrices with MKL's sgemm. For the shapes of this project's hot loops
((rows, 32..128) @ (32..128, 32..128): sparse-conv offsets, PointNet++'s shared MLPs) oneDNN's linear
(`torch.ops.mkldnn._linear_pointwise`, the primitive torch's own mkldnn fusions run) measured 2-4x faster on an AMD
EPYC at one thread, with the same bits: each output is the same K-ordered dot product (the tests compare them bit
for bit). Where this torch has no such op, or for anything but 2-D float32 CPU tensors, torch's own ops run.
"""
from __future__ import annotations

from typing import Callable, Optional

import torch
import torch.nn.functional as F

ENABLED = True  # False: torch.mm / F.linear everywhere (an A/B switch)


def _probe() -> Optional[Callable]:
    try:
        op = torch.ops.mkldnn._linear_pointwise
        if not torch.equal(op(torch.ones(2, 3), torch.ones(4, 3), None, "none", [], ""), torch.full((2, 4), 3.0)):
            return None
        return op
    except (AttributeError, RuntimeError):
        return None


LINEAR = _probe()


def available(*tensors: torch.Tensor) -> bool:
    """Whether oneDNN's linear takes these (2-D float32 CPU tensors, the op present and enabled)."""
    return ENABLED and LINEAR is not None and all(
        t.device.type == "cpu" and t.dtype == torch.float32 and t.dim() == 2 for t in tensors)


def rows_times(a: torch.Tensor, w_t: torch.Tensor) -> torch.Tensor:
    """a (n, Ci) @ w_t.T, w_t (Co, Ci) contiguous (no autograd)."""
    return LINEAR(a, w_t, None, "none", [], "")


class _Linear(torch.autograd.Function):
    """F.linear's forward and backward, with the two row-sized GEMMs through oneDNN; the weight gradient is
    autograd's own (x^T g)^T and the bias gradient its sum over rows, so every result keeps F.linear's bits."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor]) -> torch.Tensor:
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        out = rows_times(x.contiguous(), weight.contiguous())  # (M, Co)
        return out.add_(bias) if bias is not None else out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        g = grad.contiguous()
        grad_x = rows_times(g, weight.t().contiguous()) if ctx.needs_input_grad[0] else None
        grad_w = torch.mm(x.t(), g).t() if ctx.needs_input_grad[1] else None
        grad_b = g.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        return grad_x, grad_w, grad_b


def linear(x: torch.Tensor, weight: torch.Tensor, bias: Optional[torch.Tensor] = None) -> torch.Tensor:
    """F.linear(x, weight, bias); rows x (M, Ci) in float32 on the CPU go through oneDNN (same values, faster)."""
    tensors = (x, weight) if bias is None else (x, weight, bias.view(1, -1))
    if torch.is_autocast_enabled("cpu") or not available(*tensors):
        return F.linear(x, weight, bias)
    return _Linear.apply(x, weight, bias)
