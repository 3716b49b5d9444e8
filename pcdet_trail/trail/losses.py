"""D&S losses of ProposalContrast, used unchanged by TraIL-Det: inter-proposal discrimination (IPD) and
inter-cluster separation (ICS).

Code forms, as in yinjunbo/ProposalContrast (`det3d/models/detectors/single_stage.py::forward_ssl`,
`det3d/models/bbox_heads/center_head.py::SSLHead`):

* `ipd_loss`: NT-Xent over the 2N rows of both views: for each row the positive is the same proposal in
  the other view and the negatives are the other 2N - 2 rows (both views); logits / tau, cross-entropy,
  mean over the 2N rows. `ipd_loss_paper` is the paper's form (other-view denominator only, the two
  directions summed).
* `sinkhorn`: Sinkhorn-Knopp equipartition of the prototype scores (no grad, float32).
* `ics_loss`: SwAV swapped prediction: each view's Sinkhorn codes are the targets of the other view's
  softmax(s / tau); the two terms are summed.
* `DSLoss`: alpha * IPD + beta * ICS (ProposalContrast: alpha 1, beta 0.005, tau 0.1, eps 0.03, 3 iterations).
"""
from __future__ import annotations

from typing import Dict, Optional, Tuple, Union

import torch
import torch.distributed as dist
import torch.nn as nn
import torch.nn.functional as F


def _check_pair(a: torch.Tensor, b: torch.Tensor, names: str) -> None:
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f"{names}: expected two tensors of the same shape (N, D), got {tuple(a.shape)} "
                         f"and {tuple(b.shape)}")


def _check_positive(name: str, value: float) -> None:
    if not float(value) > 0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")


# ----------------------------------------------------------------------------------------------- IPD
def ipd_loss(z1: torch.Tensor, z2: torch.Tensor, temperature: float = 0.1,
             return_accuracy: bool = False) -> Union[torch.Tensor, Tuple[torch.Tensor, torch.Tensor]]:
    """NT-Xent over both views: z1, z2 (N, D) embeddings of the same N proposals (row n of z1 pairs with row n of z2).

    Returns the mean loss over the 2N rows; with `return_accuracy` also the % of rows whose positive
    logit beats every negative (ProposalContrast's logged "accuracy").
    """
    _check_pair(z1, z2, "z1, z2")
    _check_positive("temperature", temperature)
    num = z1.shape[0]
    z = torch.cat([z1, z2], dim=0).float()  # (2N, D)
    logits = (z @ z.t()).div_(temperature)  # (2N, 2N); in place: 2N can be 16k rows
    logits.fill_diagonal_(float("-inf"))  # a row is never its own negative
    positive = torch.arange(2 * num, device=z.device).add_(num).remainder_(2 * num)  # (2N,)
    loss = F.cross_entropy(logits, positive)
    if not return_accuracy:
        return loss
    with torch.no_grad():  # the positive beats every negative: it is the row maximum and the runner-up is lower
        pos_logit = logits.gather(1, positive[:, None])[:, 0]
        top = logits.topk(min(2, 2 * num), dim=1).values  # (2N, 2)
        runner_up = top[:, 1] if top.shape[1] > 1 else torch.full_like(pos_logit, float("-inf"))
        accuracy = ((pos_logit == top[:, 0]) & (runner_up < pos_logit)).float().mean() * 100.0
    return loss, accuracy


def ipd_loss_paper(z1: torch.Tensor, z2: torch.Tensor, temperature: float = 0.1) -> torch.Tensor:
    """Paper form: mean_n -log softmax_m(z1_n . z2_m / tau)[n] + the same with the views swapped (summed)."""
    _check_pair(z1, z2, "z1, z2")
    _check_positive("temperature", temperature)
    logits = z1.float() @ z2.float().t() / temperature  # (N, N): rows view 1, columns view 2
    target = torch.arange(z1.shape[0], device=z1.device)
    return F.cross_entropy(logits, target) + F.cross_entropy(logits.t(), target)


# ----------------------------------------------------------------------------------------------- ICS
def _all_reduce_sum(tensor: torch.Tensor) -> torch.Tensor:
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        dist.all_reduce(tensor)
    return tensor


def _all_reduce_max(tensor: torch.Tensor) -> torch.Tensor:
    if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
        dist.all_reduce(tensor, op=dist.ReduceOp.MAX)
    return tensor


@torch.no_grad()
def sinkhorn(scores: torch.Tensor, epsilon: float = 0.03, iterations: int = 3) -> torch.Tensor:
    """Sinkhorn-Knopp codes of prototype scores (B, K) -> (B, K), float32, rows summing to 1, no grad.

    Q = exp(scores / eps)^T (K x B) normalised to total 1; `iterations` times: rows divided by their
    sums and by K, columns by their sums and by B; finally multiplied by B and transposed. B counts the
    rows of every process (sums are all-reduced when torch.distributed is initialised). The global
    maximum is subtracted before exp (a constant factor that the first normalisation removes). A prototype
    (row) or sample (column) whose exp all underflow to 0 (scores spread by more than ~100 * eps, which
    cosine scores in [-1, 1] at eps 0.03 never are) keeps 0 instead of dividing 0 by 0.
    """
    if scores.ndim != 2:
        raise ValueError(f"scores: expected a tensor of shape (B, K), got {tuple(scores.shape)}")
    _check_positive("epsilon", epsilon)
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise ValueError(f"iterations: expected a non-negative int, got {iterations!r}")
    logits = scores.detach().float() / epsilon  # (B, K)
    if logits.numel() == 0:
        return logits.clone()
    peak = _all_reduce_max(logits.max())
    q = torch.exp(logits - peak).t()  # (K, B)
    num_clusters = q.shape[0]
    total_rows = _all_reduce_sum(torch.tensor(float(q.shape[1]), device=q.device))
    q /= _all_reduce_sum(q.sum())
    tiny = torch.finfo(q.dtype).tiny
    for _ in range(iterations):
        q /= _all_reduce_sum(q.sum(dim=1, keepdim=True)).clamp_min(tiny)
        q /= num_clusters
        q /= q.sum(dim=0, keepdim=True).clamp_min(tiny)
        q /= total_rows
    return (q * total_rows).t()


def ics_loss(s1: torch.Tensor, s2: torch.Tensor, temperature: float = 0.1, epsilon: float = 0.03,
             iterations: int = 3) -> torch.Tensor:
    """Swapped prediction: -mean_n sum_k q1 log softmax(s2 / tau) - mean_n sum_k q2 log softmax(s1 / tau).

    s1, s2 (B, K) prototype scores of the two views; q_v = sinkhorn(s_v) (targets, no grad).
    """
    _check_pair(s1, s2, "s1, s2")
    _check_positive("temperature", temperature)
    q1 = sinkhorn(s1, epsilon, iterations)
    q2 = sinkhorn(s2, epsilon, iterations)
    term1 = -(q1 * F.log_softmax(s2.float() / temperature, dim=1)).sum(dim=1).mean()
    term2 = -(q2 * F.log_softmax(s1.float() / temperature, dim=1)).sum(dim=1).mean()
    return term1 + term2


# ----------------------------------------------------------------------------------------------- total
class DSLoss(nn.Module):
    """alpha * ipd_loss(z1, z2) + beta * ics_loss(s1, s2).

    forward(z1, z2, s1, s2) -> (loss, tb_dict{'loss_ipd', 'loss_ics', 'ipd_acc', 'loss_ds'}) with
    z_v (N, D) instance embeddings and s_v (N, P) prototype scores of view v (`DSHead`).
    `ipd_form='code'` (default, NT-Xent over both views) or 'paper' (other view only).
    """

    def __init__(self, alpha: float = 1.0, beta: float = 0.005, temperature: float = 0.1, epsilon: float = 0.03,
                 iterations: int = 3, ics_temperature: Optional[float] = None, ipd_form: str = "code"):
        super().__init__()
        _check_positive("temperature", temperature)
        _check_positive("epsilon", epsilon)
        if ipd_form not in ("code", "paper"):
            raise ValueError(f"ipd_form: expected 'code' or 'paper', got {ipd_form!r}")
        self.alpha = float(alpha)
        self.beta = float(beta)
        self.temperature = float(temperature)
        self.ics_temperature = float(temperature if ics_temperature is None else ics_temperature)
        self.epsilon = float(epsilon)
        self.iterations = int(iterations)
        self.ipd_form = ipd_form

    def forward(self, z1: torch.Tensor, z2: torch.Tensor, s1: torch.Tensor,
                s2: torch.Tensor) -> Tuple[torch.Tensor, Dict[str, float]]:
        if self.ipd_form == "code":
            ipd, accuracy = ipd_loss(z1, z2, self.temperature, return_accuracy=True)
        else:
            ipd = ipd_loss_paper(z1, z2, self.temperature)
            _, accuracy = ipd_loss(z1.detach(), z2.detach(), self.temperature, return_accuracy=True)
        ics = ics_loss(s1, s2, self.ics_temperature, self.epsilon, self.iterations)
        loss = self.alpha * ipd + self.beta * ics
        tb_dict = {"loss_ipd": ipd.item(), "loss_ics": ics.item(), "ipd_acc": accuracy.item(),
                   "loss_ds": loss.item()}
        return loss, tb_dict
