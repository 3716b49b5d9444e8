"""Optimizers and LR schedules with OpenPCDet's names and numbers (`tools/train_utils/optimization`).

* `adam_onecycle`: Adam over two parameter groups (non-BN leaves, BN leaves) inside `OptimWrapper`, which
  applies decoupled weight decay (`p *= 1 - wd * lr`) before each step, driven by `OneCycle`.
* `adam` / `sgd`: one plain torch optimizer driven by `LambdaStepLR` (DECAY_STEP_LIST, LR_DECAY, LR_CLIP),
  optionally preceded by `CosineWarmupLR` for the first WARMUP_EPOCH epochs (LR_WARMUP).

`OPTIMIZATION.LR_SCALE` (ours, not OpenPCDet's): `{module prefix: factor}` multiplies the LR of the parameters
under that prefix of `model.named_parameters()` (the longest matching prefix wins; 0 freezes them), e.g. a lower
LR for a pre-trained backbone than for the fresh head. Absent, the param groups are exactly OpenPCDet's.

Every scheduler is stepped with the global iteration (`scheduler.step(accumulated_iter)`) and writes plain
Python floats into the optimizer, so optimizer state dicts load with `torch.load(weights_only=True)`.
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import torch
import torch.nn as nn
from pcdet_trail.utils.errors import ConfigError

BN_TYPES = (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d, nn.SyncBatchNorm)
OPTIMIZERS = ("adam", "sgd", "adam_onecycle")


def _cfg_get(optim_cfg: Any, key: str, default: Any = None, required: bool = False) -> Any:
    """Read OPTIMIZATION.<key>, with a one-line error naming the key when it is required and missing."""
    if key in optim_cfg:
        return optim_cfg[key]
    if required:
        raise ConfigError(f"OPTIMIZATION.{key} is required for OPTIMIZATION.OPTIMIZER "
                          f"'{optim_cfg.get('OPTIMIZER')}' but is missing from the cfg")
    return default


# ----------------------------------------------------------------------------------------------------------
# parameter groups (fastai's flatten_model + split_bn_bias)
# ----------------------------------------------------------------------------------------------------------
def flatten_leaf_modules(model: nn.Module) -> List[nn.Module]:
    """Leaf modules (no children) in depth-first registration order."""
    children = list(model.children())
    if not children:
        return [model]
    leaves: List[nn.Module] = []
    for child in children:
        leaves += flatten_leaf_modules(child)
    return leaves


def _trainable(modules: Sequence[nn.Module]) -> List[nn.Parameter]:
    """requires_grad parameters of `modules` in order, each once (a shared module counts once)."""
    seen, params = set(), []
    for module in modules:
        for p in module.parameters(recurse=False):
            if p.requires_grad and id(p) not in seen:
                seen.add(id(p))
                params.append(p)
    return params


def _orphan_parameters(model: nn.Module, leaves: Sequence[nn.Module]) -> List[nn.Parameter]:
    """Parameters registered directly on non-leaf modules (OpenPCDet's flattening would skip them)."""
    in_leaves = {id(p) for m in leaves for p in m.parameters(recurse=False)}
    return [p for p in model.parameters() if p.requires_grad and id(p) not in in_leaves]


def split_bn_param_groups(model: nn.Module) -> Tuple[List[nn.Parameter], List[nn.Parameter]]:
    """(non-BN params, BN params) as OpenPCDet's adam_onecycle groups 0 and 1.

    Parameters held directly by a module that also has children are appended to group 0, so they are
    trained too (OpenPCDet would silently leave them out; none of its models has any).
    """
    leaves = flatten_leaf_modules(model)
    non_bn = _trainable([m for m in leaves if not isinstance(m, BN_TYPES)])
    bn = _trainable([m for m in leaves if isinstance(m, BN_TYPES)])
    return non_bn + _orphan_parameters(model, leaves), bn


# ----------------------------------------------------------------------------------------------------------
# OPTIMIZATION.LR_SCALE: per-module LR factors
# ----------------------------------------------------------------------------------------------------------
def read_lr_scales(model: nn.Module, optim_cfg: Any) -> Dict[str, float]:
    """OPTIMIZATION.LR_SCALE checked against the model: {prefix: factor >= 0}, {} when absent."""
    raw = _cfg_get(optim_cfg, "LR_SCALE", None)
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ConfigError(f"OPTIMIZATION.LR_SCALE must map module prefixes to factors "
                          f"(e.g. {{backbone_3d: 0.1}}), got {raw!r}")
    names = [name for name, p in model.named_parameters() if p.requires_grad]
    scales: Dict[str, float] = {}
    for prefix, factor in raw.items():
        if isinstance(factor, bool) or not isinstance(factor, (int, float)) or not factor >= 0:
            raise ConfigError(f"OPTIMIZATION.LR_SCALE.{prefix} must be a number >= 0, got {factor!r}")
        if not any(_under(name, str(prefix)) for name in names):
            tops = sorted({name.split(".")[0] for name in names})
            raise ConfigError(f"OPTIMIZATION.LR_SCALE.{prefix} matches no trainable parameter of the model "
                              f"(its top-level modules: {', '.join(tops)})")
        scales[str(prefix)] = float(factor)
    return scales


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def lr_scale_of(name: str, scales: Dict[str, float]) -> float:
    """The factor of a module / parameter name: its longest matching prefix in `scales`, else 1."""
    matches = [prefix for prefix in scales if _under(name, prefix)]
    return scales[max(matches, key=len)] if matches else 1.0


def _scale_groups(params: Sequence[Tuple[str, nn.Parameter]], scales: Dict[str, float]
                  ) -> Dict[float, List[nn.Parameter]]:
    """Parameters split by factor, factor 1 first, the others in order of first appearance."""
    groups: Dict[float, List[nn.Parameter]] = {1.0: []}
    for name, p in params:
        groups.setdefault(lr_scale_of(name, scales), []).append(p)
    return groups


def lr_scaled_param_groups(model: nn.Module, scales: Dict[str, float]) -> List[Dict[str, Any]]:
    """adam_onecycle's groups with LR factors: (factor 1: non-BN, BN), then (non-BN, BN) per other factor.

    Without factors these are exactly `split_bn_param_groups`' two groups (no `lr_scale` key, OpenPCDet's layout).
    """
    non_bn, bn = split_bn_param_groups(model)
    names = {id(p): name for name, p in model.named_parameters()}
    by_scale_non_bn = _scale_groups([(names[id(p)], p) for p in non_bn], scales)
    by_scale_bn = _scale_groups([(names[id(p)], p) for p in bn], scales)
    groups: List[Dict[str, Any]] = []
    for factor in dict.fromkeys([*by_scale_non_bn, *by_scale_bn]):
        for params in (by_scale_non_bn.get(factor, []), by_scale_bn.get(factor, [])):
            if factor == 1.0:
                groups.append({"params": params, "lr": 0.0})  # groups 0 and 1 always exist, as OpenPCDet's
            elif params:
                groups.append({"params": params, "lr": 0.0, "lr_scale": factor})
    return groups


def _plain_param_groups(model: nn.Module, lr: float, scales: Dict[str, float]) -> List[Dict[str, Any]]:
    """adam / sgd groups: one per factor, with the factor folded into lr and initial_lr."""
    trainable = [(name, p) for name, p in model.named_parameters() if p.requires_grad]
    groups = []
    for factor, params in _scale_groups(trainable, scales).items():
        if params:
            groups.append({"params": params, "lr": lr * factor, "initial_lr": lr * factor, "lr_scale": factor})
    return groups


# ----------------------------------------------------------------------------------------------------------
# OptimWrapper: decoupled ("true") weight decay, lr / mom properties shared by the groups
# ----------------------------------------------------------------------------------------------------------
class OptimWrapper:
    """fastai's OptimWrapper as OpenPCDet uses it (one layer group split into non-BN / BN param groups).

    `lr`, `mom` and `wd` are set on both groups. With `true_wd` the decay is `p *= 1 - wd * lr` applied to
    every trainable parameter (BN too when `bn_wd`) right before the inner step, and the inner optimizer's
    own `weight_decay` is kept at 0. `state_dict()` is the inner optimizer's, so checkpoints look like
    OpenPCDet's.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, wd: float, true_wd: bool = True, bn_wd: bool = True):
        self.opt = optimizer
        self.true_wd, self.bn_wd = true_wd, bn_wd
        self.wd = float(wd)
        self._lr_scales = [g.get("lr_scale") for g in optimizer.param_groups]  # the cfg's, kept over a resume
        if true_wd:
            self._set_all("weight_decay", 0.0)

    @classmethod
    def create(cls, opt_func: Callable[..., torch.optim.Optimizer], lr: float, model: nn.Module,
               wd: float, true_wd: bool = True, bn_wd: bool = True,
               lr_scales: Optional[Dict[str, float]] = None) -> "OptimWrapper":
        inner = opt_func(lr_scaled_param_groups(model, lr_scales or {}))
        wrapper = cls(inner, wd=wd, true_wd=true_wd, bn_wd=bn_wd)
        wrapper.lr = lr
        return wrapper

    # the inner optimizer's surface (GradScaler, clip and checkpoint code use these)
    @property
    def param_groups(self) -> List[Dict[str, Any]]:
        return self.opt.param_groups

    @property
    def state(self) -> Dict[Any, Any]:
        return self.opt.state

    @property
    def defaults(self) -> Dict[str, Any]:
        return self.opt.defaults

    def state_dict(self) -> Dict[str, Any]:
        return self.opt.state_dict()

    def load_state_dict(self, state_dict: Dict[str, Any]) -> None:
        self.opt.load_state_dict(state_dict)
        for group, factor in zip(self.opt.param_groups, self._lr_scales):
            group.pop("lr_scale", None)
            if factor is not None:
                group["lr_scale"] = factor
        if self.true_wd:
            self._set_all("weight_decay", 0.0)

    def zero_grad(self, set_to_none: bool = True) -> None:
        self.opt.zero_grad(set_to_none=set_to_none)

    def step(self, closure: Optional[Callable] = None) -> Any:
        if self.true_wd:
            self._decay_weights()
        return self.opt.step(closure)

    def _decay_weights(self) -> None:
        groups = self.opt.param_groups if self.bn_wd else self.opt.param_groups[:1]
        with torch.no_grad():
            for group in groups:
                factor = 1.0 - self.wd * group["lr"]
                for p in group["params"]:
                    if p.requires_grad:
                        p.mul_(factor)

    def _set_all(self, key: str, value: Any) -> None:
        for group in self.opt.param_groups:
            group[key] = value

    @property
    def lr(self) -> float:
        """The schedule's LR: group 0's (factor 1 under OPTIMIZATION.LR_SCALE)."""
        return self.opt.param_groups[0]["lr"]

    @lr.setter
    def lr(self, value: float) -> None:
        for group in self.opt.param_groups:
            group["lr"] = float(value) * group.get("lr_scale", 1.0)

    @property
    def mom(self) -> float:
        group = self.opt.param_groups[0]
        return group["betas"][0] if "betas" in group else group["momentum"]

    @mom.setter
    def mom(self, value: float) -> None:
        for group in self.opt.param_groups:
            if "betas" in group:
                group["betas"] = (float(value), float(group["betas"][1]))
            elif "momentum" in group:
                group["momentum"] = float(value)

    def __repr__(self) -> str:
        return f"OptimWrapper(wd={self.wd}, true_wd={self.true_wd}, bn_wd={self.bn_wd}, opt={self.opt!r})"


Optimizer = Union[torch.optim.Optimizer, OptimWrapper]


def build_optimizer(model: nn.Module, optim_cfg: Any) -> Optimizer:
    """OpenPCDet's build_optimizer: `adam`, `sgd` or `adam_onecycle` (cfg OPTIMIZATION.OPTIMIZER)."""
    name = _cfg_get(optim_cfg, "OPTIMIZER", required=True)
    lr = float(_cfg_get(optim_cfg, "LR", required=True))
    wd = float(_cfg_get(optim_cfg, "WEIGHT_DECAY", 0.0))
    if name not in OPTIMIZERS:
        raise ConfigError(f"OPTIMIZATION.OPTIMIZER '{name}' is not supported; expected one of {', '.join(OPTIMIZERS)}")
    scales = read_lr_scales(model, optim_cfg)
    if name in ("adam", "sgd"):
        params = _plain_param_groups(model, lr, scales) if scales else model.parameters()
        if name == "adam":
            return torch.optim.Adam(params, lr=lr, weight_decay=wd)
        momentum = float(_cfg_get(optim_cfg, "MOMENTUM", required=True))
        return torch.optim.SGD(params, lr=lr, weight_decay=wd, momentum=momentum)
    betas = tuple(float(b) for b in _cfg_get(optim_cfg, "BETAS", (0.9, 0.99)))  # adam_onecycle
    if len(betas) != 2:
        raise ConfigError(f"OPTIMIZATION.BETAS must hold 2 numbers, got {list(betas)}")

    def adam(groups: List[Dict[str, Any]]) -> torch.optim.Optimizer:
        return torch.optim.Adam(groups, betas=betas)

    return OptimWrapper.create(adam, 3e-3, model, wd=wd, true_wd=True, bn_wd=True, lr_scales=scales)


# ----------------------------------------------------------------------------------------------------------
# schedules: all stepped with the global iteration
# ----------------------------------------------------------------------------------------------------------
def annealing_cos(start: float, end: float, pct: float) -> float:
    """Cosine anneal from `start` (pct 0) to `end` (pct 1)."""
    return end + (start - end) / 2.0 * (math.cos(math.pi * pct) + 1.0)


class OneCycle:
    """OpenPCDet's OneCycle (second.pytorch / fastai): two cosine phases split at `int(pct_start * T)`.

    lr: LR/DIV -> LR, then LR -> LR/DIV/1e4; momentum (Adam beta1): MOMS[0] -> MOMS[1], then back.
    """

    def __init__(self, optimizer: OptimWrapper, total_step: int, lr_max: float, moms: Sequence[float],
                 div_factor: float, pct_start: float):
        if total_step <= 0:
            raise ConfigError(f"OneCycle needs total_step > 0 (iterations per epoch x epochs), got {total_step}")
        if not 0.0 < pct_start < 1.0:
            raise ConfigError(f"OPTIMIZATION.PCT_START must be in (0, 1), got {pct_start}")
        self.optimizer = optimizer
        self.total_step = int(total_step)
        self.lr_max, self.div_factor, self.pct_start = float(lr_max), float(div_factor), float(pct_start)
        self.moms = (float(moms[0]), float(moms[1]))
        low_lr = self.lr_max / self.div_factor
        split = int(pct_start * self.total_step)
        # (start, end, function of pct) for each phase, as LRSchedulerStep builds them
        self.lr_phases = [(0, split, lambda p: annealing_cos(low_lr, self.lr_max, p)),
                          (split, self.total_step, lambda p: annealing_cos(self.lr_max, low_lr / 1e4, p))]
        self.mom_phases = [(0, split, lambda p: annealing_cos(self.moms[0], self.moms[1], p)),
                           (split, self.total_step, lambda p: annealing_cos(self.moms[1], self.moms[0], p))]
        optimizer.lr, optimizer.mom = low_lr, self.moms[0]

    @staticmethod
    def _value(phases: Sequence[Tuple[int, int, Callable[[float], float]]], step: int) -> Optional[float]:
        value = None
        for start, end, func in phases:
            if step >= start:
                value = func((step - start) / max(end - start, 1))
        return value

    def step(self, step: int) -> None:
        self.optimizer.lr = self._value(self.lr_phases, step)
        self.optimizer.mom = self._value(self.mom_phases, step)


class _IterationScheduler(ABC):
    """Base for schedules that set `lr = f(base_lr, it)` on every param group of a torch optimizer."""

    def __init__(self, optimizer: torch.optim.Optimizer, base_lr: float):
        self.optimizer = optimizer
        for group in optimizer.param_groups:
            group.setdefault("initial_lr", float(base_lr))
        self.base_lrs = [float(g["initial_lr"]) for g in optimizer.param_groups]
        self.last_iter = -1

    @abstractmethod
    def lr_at(self, base_lr: float, it: int) -> float:
        """The lr of a group whose base lr is `base_lr`, at global iteration `it`."""

    def step(self, it: int) -> None:
        self.last_iter = int(it)
        for group, base_lr in zip(self.optimizer.param_groups, self.base_lrs):
            group["lr"] = float(self.lr_at(base_lr, self.last_iter))

    def get_last_lr(self) -> List[float]:
        return [g["lr"] for g in self.optimizer.param_groups]


class LambdaStepLR(_IterationScheduler):
    """OpenPCDet's LambdaLR path: lr = LR * max(LR_DECAY ** (#decay steps passed), LR_CLIP / LR).

    Decay steps are DECAY_STEP_LIST epochs converted to iterations.
    """

    def __init__(self, optimizer: torch.optim.Optimizer, base_lr: float, decay_steps: Sequence[int],
                 lr_decay: float, lr_clip: float):
        super().__init__(optimizer, base_lr)
        self.decay_steps = [int(s) for s in decay_steps]
        self.lr_decay, self.min_factor = float(lr_decay), float(lr_clip) / float(base_lr)
        self.step(0)

    def factor(self, it: int) -> float:
        decay = 1.0
        for decay_step in self.decay_steps:
            if it >= decay_step:
                decay *= self.lr_decay
        return max(decay, self.min_factor)

    def lr_at(self, base_lr: float, it: int) -> float:
        return base_lr * self.factor(it)


class CosineWarmupLR(_IterationScheduler):
    """lr = eta_min + (LR - eta_min) * (1 - cos(pi * it / T_max)) / 2 (OpenPCDet's warm-up, LR/DIV -> LR)."""

    def __init__(self, optimizer: torch.optim.Optimizer, base_lr: float, t_max: int, eta_min: float = 0.0):
        super().__init__(optimizer, base_lr)
        self.t_max, self.eta_min = max(int(t_max), 1), float(eta_min)
        self.ref_lr = float(base_lr)

    def lr_at(self, base_lr: float, it: int) -> float:
        # a group scaled by OPTIMIZATION.LR_SCALE warms up from its own share of eta_min
        eta_min = self.eta_min if base_lr == self.ref_lr else self.eta_min * base_lr / self.ref_lr
        return eta_min + (base_lr - eta_min) * (1.0 - math.cos(math.pi * it / self.t_max)) / 2.0


Scheduler = Union[OneCycle, LambdaStepLR, CosineWarmupLR]


def build_scheduler(optimizer: Optimizer, total_iters_each_epoch: int, total_epochs: int, last_epoch: int,
                    optim_cfg: Any) -> Tuple[Scheduler, Optional[CosineWarmupLR]]:
    """(lr_scheduler, lr_warmup_scheduler or None), OpenPCDet's build_scheduler.

    `last_epoch` is accepted for signature compatibility; the schedules are stateless functions of the
    iteration, so a resumed run gets its lr back from the first `step(accumulated_iter)`.
    """
    name = _cfg_get(optim_cfg, "OPTIMIZER", required=True)
    lr = float(_cfg_get(optim_cfg, "LR", required=True))
    total_steps = int(total_iters_each_epoch) * int(total_epochs)
    if name == "adam_onecycle":
        if not isinstance(optimizer, OptimWrapper):
            raise ValueError("OPTIMIZATION.OPTIMIZER 'adam_onecycle' needs the OptimWrapper from build_optimizer")
        moms = list(_cfg_get(optim_cfg, "MOMS", required=True))
        scheduler = OneCycle(optimizer, total_steps, lr, moms, float(_cfg_get(optim_cfg, "DIV_FACTOR", required=True)),
                             float(_cfg_get(optim_cfg, "PCT_START", required=True)))
        return scheduler, None
    decay_steps = [int(e * total_iters_each_epoch) for e in _cfg_get(optim_cfg, "DECAY_STEP_LIST", [])]
    scheduler = LambdaStepLR(optimizer, lr, decay_steps, float(_cfg_get(optim_cfg, "LR_DECAY", 1.0)),
                             float(_cfg_get(optim_cfg, "LR_CLIP", 0.0)))
    warmup = None
    if _cfg_get(optim_cfg, "LR_WARMUP", False):
        warmup_iters = int(_cfg_get(optim_cfg, "WARMUP_EPOCH", 1)) * int(total_iters_each_epoch)
        eta_min = lr / float(_cfg_get(optim_cfg, "DIV_FACTOR", required=True))
        warmup = CosineWarmupLR(optimizer, lr, warmup_iters, eta_min)
    return scheduler, warmup


def freeze_zero_scaled(optimizer: Optimizer) -> int:
    """Parameters at LR factor 0 stop requiring gradients; returns how many tensors.

    At LR 0 they never move (the decoupled decay is `1 - wd * 0`), so the trajectory is the same, but backward no
    longer runs through a frozen backbone: a frozen-backbone fine-tuning costs a forward pass there, not a backward.
    BatchNorm layers in them still run on batch statistics in train mode (their running statistics update).
    """
    frozen = 0
    for group in optimizer.param_groups:
        if group.get("lr_scale", 1.0) == 0.0:
            for p in group["params"]:
                if p.requires_grad:
                    p.requires_grad_(False)
                    frozen += 1
    if frozen and not any(p.requires_grad for g in optimizer.param_groups for p in g["params"]):
        raise ConfigError("OPTIMIZATION.LR_SCALE sets every parameter's factor to 0: nothing would train "
                          "(keep at least the head above 0, e.g. backbone_3d:0,backbone_2d:0)")
    return frozen


def describe_lr_scales(optimizer: Optimizer) -> str:
    """One log line: parameter tensors per LR factor (OPTIMIZATION.LR_SCALE)."""
    counts: Dict[float, int] = {}
    for group in optimizer.param_groups:
        factor = group.get("lr_scale", 1.0)
        counts[factor] = counts.get(factor, 0) + len(group["params"])
    return "OPTIMIZATION.LR_SCALE: " + ", ".join(f"{n} parameter tensors at {f:g} x LR" for f, n in counts.items())


def current_lr(optimizer: Optimizer) -> float:
    """The learning rate of the first param group (what OpenPCDet logs as meta_data/learning_rate)."""
    return float(optimizer.param_groups[0]["lr"])
