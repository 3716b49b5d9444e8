"""Checkpoints in OpenPCDet's format, `{epoch, it, model_state, optimizer_state, version}`: the one module that
reads, converts, checks and writes them.

Reading: `weights_only=True` always. OpenPCDet's own training checkpoints hold numpy scalars in the optimizer
state (its OneCycle scheduler writes `np.float64` learning rates), which the safe loader refuses. Pass
`allow_numpy_scalars=True` (CLI: `--allow_numpy_scalars`) to allow exactly the numpy scalar and dtype types —
still a `weights_only` load, never an arbitrary unpickle.

Converting: sparse-conv weights of spconv 1.x / 2.0 / 2.1 are permuted to the >= 2.2 layout the model holds
(OpenPCDet's rule in `pcdet/models/detectors/detector3d_template.py`), and transfer rules registered with
`register_transfer_rule` (key prefixes, shapes of a pre-training checkpoint) run before keys are matched.

Checking: `check_checkpoint_matches` / `check_pretrained_overlap` give one-line errors before any weight is
loaded (`load_params_from_file` is non-strict by design, so a checkpoint of another cfg would otherwise run
half-initialised).

Writing: always atomic (temporary file, fsync, rename), legacy (non-zip) torch pickle like OpenPCDet, and only
plain python/tensor values inside so that `torch.load(weights_only=True)` reads it. Rotation of epoch
checkpoints and the auto-resume candidates live here too; the distributed resume loop is in
`pcdet_trail.engine.train_utils`.
"""
from __future__ import annotations

import io
import logging
import lzma
import numbers
import pickle
import re
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from pcdet_trail.ops.spconv import SparseConvolution
from pcdet_trail.utils.common_utils import atomic_write_bytes
from pcdet_trail.utils.errors import CheckpointError
from pcdet_trail.utils.pickle_io import numpy_scalar_globals
from pcdet_trail.version import VERSION_TAG

PathLike = Union[str, Path]
StateDict = Dict[str, torch.Tensor]
EPOCH_CKPT_GLOB = "checkpoint_epoch_*.pth"
LATEST_CKPT_NAME = "latest_model"
XZ_SUFFIX = ".pth.xz"  # an xz-compressed checkpoint (the model zoo's entries)
# LZMA2 tuned for float32 tensors (literal context on the byte's place in a 4-byte word): 8 % smaller than
# `xz -9e` on a SECOND-tiny backbone; any xz / lzma reader decodes it
XZ_FILTERS = [{"id": lzma.FILTER_LZMA2, "preset": 9 | lzma.PRESET_EXTREME, "lc": 1, "lp": 2, "pb": 2}]


def _plain(value: Any) -> Any:
    """Numpy scalars/arrays -> python numbers/tensors, recursively (so weights_only loading works)."""
    if isinstance(value, torch.Tensor):
        return value
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value.copy())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        items = [(key, _plain(val)) for key, val in value.items()]
        return OrderedDict(items) if isinstance(value, OrderedDict) else dict(items)
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    if isinstance(value, numbers.Number) or value is None or isinstance(value, (str, bytes)):
        return value
    raise CheckpointError(f"cannot store a {type(value).__name__} in a checkpoint (only tensors and plain values)")


def model_state_to_cpu(model_state: "OrderedDict[str, torch.Tensor]") -> "OrderedDict[str, torch.Tensor]":
    return OrderedDict((key, val.cpu()) for key, val in model_state.items())


def checkpoint_state(model: Optional[torch.nn.Module] = None, optimizer: Optional[torch.optim.Optimizer] = None,
                     epoch: Optional[int] = None, it: Optional[int] = None) -> dict:
    """OpenPCDet's checkpoint dict; a DDP wrapper is unwrapped (no `module.` prefix ever)."""
    optim_state = _plain(optimizer.state_dict()) if optimizer is not None else None
    if model is not None:
        if isinstance(model, torch.nn.parallel.DistributedDataParallel):
            model = model.module
        model_state = model_state_to_cpu(model.state_dict())
    else:
        model_state = None
    return {"epoch": epoch, "it": it, "model_state": model_state, "optimizer_state": optim_state,
            "version": VERSION_TAG}


def save_checkpoint(state: dict, filename: Union[str, Path] = "checkpoint") -> Path:
    """Write `<filename>.pth` atomically; returns the path written."""
    path = Path(f"{filename}.pth")
    atomic_write_bytes(path, _serialized(state))
    return path


def _serialized(state: dict) -> bytes:
    """`state` as OpenPCDet writes it: legacy (non-zip) torch pickle of plain values and tensors."""
    buffer = io.BytesIO()
    torch.save(_plain(state), buffer, _use_new_zipfile_serialization=False)
    return buffer.getvalue()


def _xz_payload(path: Path) -> io.BytesIO:
    """The checkpoint inside an xz-compressed file (`*.pth.xz`, how the model zoo stores its entries)."""
    try:
        return io.BytesIO(lzma.decompress(path.read_bytes()))
    except lzma.LZMAError as err:
        raise CheckpointError(f"{path} is not a valid xz file, or is truncated ({err}); expected an "
                              f"xz-compressed torch checkpoint (*{XZ_SUFFIX})") from None


def save_compressed_checkpoint(state: dict, path: PathLike) -> Path:
    """Write `state` as an xz-compressed checkpoint (`*.pth.xz`) atomically; `load_checkpoint` and every
    `--pretrained_model` / `--ckpt` read it as they read a `.pth`."""
    path = Path(path)
    if not path.name.endswith(XZ_SUFFIX):
        raise CheckpointError(f"{path}: a compressed checkpoint's name ends with {XZ_SUFFIX}")
    atomic_write_bytes(path, lzma.compress(_serialized(state), format=lzma.FORMAT_XZ, filters=XZ_FILTERS))
    return path


def load_checkpoint(filename: Union[str, Path], map_location: Any = "cpu", allow_numpy_scalars: bool = False) -> dict:
    """`torch.load(weights_only=True)` with one-line errors for a missing, truncated or unsafe file; a name
    ending in `.pth.xz` is decompressed first."""
    path = Path(filename)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    if path.stat().st_size == 0:
        raise CheckpointError(f"checkpoint {path} is empty (0 bytes)")
    source = _xz_payload(path) if path.name.endswith(XZ_SUFFIX) else path
    try:
        if allow_numpy_scalars:
            with torch.serialization.safe_globals(numpy_scalar_globals()):
                checkpoint = torch.load(source, map_location=map_location, weights_only=True)
        else:
            checkpoint = torch.load(source, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        message = str(err)
        unsupported = re.search(r"Unsupported global: GLOBAL (\S+)", message)
        if unsupported and "numpy" in unsupported.group(1) and not allow_numpy_scalars:
            raise CheckpointError(
                f"checkpoint {path} holds numpy scalars (an OpenPCDet training checkpoint); if you trust it, load "
                f"it with allow_numpy_scalars=True (CLI: --allow_numpy_scalars)"
            ) from None
        if unsupported:
            raise CheckpointError(f"checkpoint {path} cannot be loaded safely: it pickles {unsupported.group(1)}, "
                                  f"which is not a tensor or plain value") from None
        raise CheckpointError(f"{path} is not a torch checkpoint (or is corrupt)") from None
    except Exception as err:  # the unpickler raises many types on junk bytes; one line for all of them
        detail = str(err).splitlines()[0][:160] if str(err) else "no detail"
        raise CheckpointError(f"{path} is not a torch checkpoint, or is corrupt or truncated "
                              f"({type(err).__name__}: {detail})") from None
    if not isinstance(checkpoint, dict):
        raise CheckpointError(f"checkpoint {path} holds a {type(checkpoint).__name__}, expected a dict")
    return checkpoint


def model_state_of(checkpoint: dict, filename: PathLike) -> StateDict:
    """`checkpoint['model_state']`, or the dict itself when it is a bare state_dict of tensors."""
    if "model_state" in checkpoint:
        return checkpoint["model_state"]
    if checkpoint and all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        return checkpoint
    raise CheckpointError(
        f"checkpoint {filename} has no 'model_state' and is not a bare state_dict "
        f"(keys: {', '.join(list(checkpoint)[:8])})"
    )


# ----------------------------------------------------------------------------------------------------------
# converting: transfer rules, spconv weight layouts, matching against the model
# ----------------------------------------------------------------------------------------------------------
TransferRule = Callable[[StateDict, StateDict], StateDict]
_TRANSFER_RULES: List[TransferRule] = []


def register_transfer_rule(rule: TransferRule) -> TransferRule:
    """Add `rule(disk_state, model_state) -> disk_state`, applied (in registration order) to a checkpoint state
    before its keys are matched against a model in the non-strict loads of pre-trained weights
    (`load_params_from_file`, `check_pretrained_overlap`): renaming key prefixes or reshaping tensors of a
    pre-training checkpoint. Strict loads (resume, `check_checkpoint_matches`) never apply them. A rule returns
    the disk state unchanged when it does not apply. Usable as a decorator; registering a rule twice has no
    effect."""
    if rule not in _TRANSFER_RULES:
        _TRANSFER_RULES.append(rule)
    return rule


def apply_transfer_rules(disk_state: StateDict, model_state: StateDict) -> StateDict:
    for rule in _TRANSFER_RULES:
        disk_state = rule(disk_state, model_state)
    return disk_state


def find_sparse_conv_weight_keys(model: torch.nn.Module) -> set:
    """`<prefix>.weight` of every sparse convolution (their layout changed across spconv versions)."""
    return {f"{name}.weight" for name, module in model.named_modules() if isinstance(module, SparseConvolution)}


def convert_spconv_weight(value: torch.Tensor, target_shape: torch.Size) -> torch.Tensor:
    """spconv 1.x `[kD,kH,kW,in,out]` or 2.0/2.1 `[kD,kH,kW,out,in]` -> `[out,kD,kH,kW,in]`
    (the rule of OpenPCDet's `pcdet/models/detectors/detector3d_template.py`)."""
    if value.dim() == 5 and value.shape != target_shape:
        swapped = value.transpose(-1, -2)  # 1.x -> 2.0/2.1 layout
        if swapped.shape == target_shape:
            return swapped.contiguous()
        permuted = value.permute(4, 0, 1, 2, 3)  # 1.x -> >= 2.2 layout
        if permuted.shape == target_shape:
            return permuted.contiguous()
        native = value.permute(3, 0, 1, 2, 4)  # 2.0/2.1 native -> >= 2.2 layout
        if native.shape == target_shape:
            return native.contiguous()
    return value


def match_model_state(model: torch.nn.Module, disk_state: StateDict,
                      transfer: bool = False) -> Tuple[StateDict, StateDict]:
    """(the model's state_dict, the disk tensors that fit it by key and shape after spconv layout conversion
    and, with `transfer`, the registered transfer rules)."""
    state_dict = model.state_dict()
    if transfer:
        disk_state = apply_transfer_rules(dict(disk_state), state_dict)
    spconv_keys = find_sparse_conv_weight_keys(model)
    update_model_state = {}
    for key, val in disk_state.items():
        if key in spconv_keys and key in state_dict and state_dict[key].shape != val.shape:
            val = convert_spconv_weight(val, state_dict[key].shape)
        if key in state_dict and state_dict[key].shape == val.shape:
            update_model_state[key] = val
    return state_dict, update_model_state


def load_model_state(model: torch.nn.Module, disk_state: StateDict, *,
                     strict: bool = True) -> Tuple[StateDict, StateDict]:
    """Load the fitting tensors of `disk_state` into `model`; strict: every model key must fit (else torch's
    RuntimeError); non-strict: transfer rules apply and the rest keeps its values. Returns (the model's
    state_dict before loading, the tensors loaded)."""
    state_dict, update_model_state = match_model_state(model, disk_state, transfer=not strict)
    if strict:
        model.load_state_dict(update_model_state)
    else:
        merged = dict(state_dict)
        merged.update(update_model_state)
        model.load_state_dict(merged)
    return state_dict, update_model_state


# ----------------------------------------------------------------------------------------------------------
# loading into a detector (Detector3DTemplate.load_params_from_file / load_params_with_optimizer)
# ----------------------------------------------------------------------------------------------------------
def _map_location(to_cpu: bool) -> Optional[str]:
    return "cpu" if to_cpu or not torch.cuda.is_available() else None


def _log_loading(logger: logging.Logger, filename: PathLike, device: Optional[str], what: str = "parameters") -> None:
    logger.info(f"==> Loading {what} from checkpoint {filename} to {'CPU' if device == 'cpu' else 'GPU'}")


def load_params_from_file(model: torch.nn.Module, filename: PathLike, logger: Optional[logging.Logger] = None,
                          to_cpu: bool = False, pre_trained_path: Optional[PathLike] = None,
                          allow_numpy_scalars: bool = False) -> Tuple[StateDict, StateDict]:
    """Non-strict load of `model_state` (or a bare state_dict), `pre_trained_path` overriding; logs every model
    key not updated with OpenPCDet's log lines. Returns (model state before, tensors loaded)."""
    logger = logger or logging.getLogger("pcdet_trail")
    device = _map_location(to_cpu)
    _log_loading(logger, filename, device)
    checkpoint = load_checkpoint(filename, map_location=device, allow_numpy_scalars=allow_numpy_scalars)
    model_state_disk = model_state_of(checkpoint, filename)
    if pre_trained_path is not None:
        pretrained = load_checkpoint(pre_trained_path, map_location=device, allow_numpy_scalars=allow_numpy_scalars)
        model_state_disk = {**model_state_disk, **model_state_of(pretrained, pre_trained_path)}
    version = checkpoint.get("version", None) if "model_state" in checkpoint else None
    if version is not None:
        logger.info(f"==> Checkpoint trained from version: {version}")
    state_dict, update_model_state = load_model_state(model, model_state_disk, strict=False)
    for key in state_dict:
        if key not in update_model_state:
            logger.info(f"Not updated weight {key}: {tuple(state_dict[key].shape)}")
    logger.info(f"==> Done (loaded {len(update_model_state)}/{len(state_dict)})")
    for line in load_summary(state_dict, update_model_state):
        logger.info(line)
    return state_dict, update_model_state


def load_summary(state_dict: StateDict, loaded: StateDict) -> List[str]:
    """What a partial load did, per top-level module: 'backbone_3d 60/84, backbone_2d 40/40, dense_head 0/6', and
    for a module loaded in part, its sub-modules that are new (kept at their initialisation), e.g. the decoder of
    Part-A2's UNetV2 after a SECOND backbone. Empty when everything loaded."""
    if len(loaded) == len(state_dict):
        return []
    modules: Dict[str, List[str]] = {}
    for key in state_dict:
        if key != "global_step":
            modules.setdefault(key.split(".")[0], []).append(key)
    counts = ", ".join(f"{m} {sum(k in loaded for k in keys)}/{len(keys)}" for m, keys in modules.items())
    lines = [f"==> Loaded per module: {counts}"]
    for module, keys in modules.items():
        new = [k for k in keys if k not in loaded]
        if new and len(new) < len(keys):
            parts = list(dict.fromkeys(k.split(".")[1] if k.count(".") > 1 else k for k in new))
            lines.append(f"==> New in {module} (kept at their initialisation): {', '.join(parts)}")
    return lines


def _first_line(err: BaseException) -> str:
    return str(err).splitlines()[0] if str(err) else type(err).__name__


def load_params_with_optimizer(model: torch.nn.Module, filename: PathLike, to_cpu: bool = False, optimizer: Any = None,
                               logger: Optional[logging.Logger] = None,
                               allow_numpy_scalars: bool = False) -> Tuple[int, int]:
    """Strict load of model and optimizer (resume); returns `(it, epoch)`. Every failure is a one-line
    `CheckpointError` naming the file: unreadable, a model of another cfg, an optimizer of another OPTIMIZATION."""
    logger = logger or logging.getLogger("pcdet_trail")
    device = _map_location(to_cpu)
    _log_loading(logger, filename, device)
    checkpoint = load_checkpoint(filename, map_location=device, allow_numpy_scalars=allow_numpy_scalars)
    epoch = checkpoint.get("epoch", -1)
    it = checkpoint.get("it", 0.0)
    try:
        load_model_state(model, model_state_of(checkpoint, filename), strict=True)
    except RuntimeError as err:  # torch's strict load_state_dict: missing / unexpected / mis-sized keys
        raise CheckpointError(f"checkpoint {filename} does not match the model built from the cfg: "
                              f"{_first_line(err)}") from None
    if optimizer is not None and checkpoint.get("optimizer_state") is not None:
        _log_loading(logger, filename, device, what="optimizer parameters")
        try:
            optimizer.load_state_dict(checkpoint["optimizer_state"])
        except (ValueError, KeyError) as err:  # torch's checks of param groups / sizes
            raise CheckpointError(f"checkpoint {filename}: optimizer state does not fit OPTIMIZATION of the cfg "
                                  f"({_first_line(err)})") from None
    if "version" in checkpoint:
        logger.info(f"==> Checkpoint trained from version: {checkpoint['version']}")
    logger.info("==> Done")
    return it, epoch


# ----------------------------------------------------------------------------------------------------------
# checking a checkpoint against the model of the cfg (before any weight is loaded)
# ----------------------------------------------------------------------------------------------------------
def _disk_state(paths: Sequence[PathLike], allow_numpy_scalars: bool = False) -> StateDict:
    state: StateDict = {}
    for path in paths:
        checkpoint = load_checkpoint(path, map_location="cpu", allow_numpy_scalars=allow_numpy_scalars)
        state.update(model_state_of(checkpoint, path))
    return state


def compare_state(model: torch.nn.Module, disk: StateDict,
                  transfer: bool = False) -> Tuple[List[str], List[str], int]:
    """(model keys missing on disk, keys whose element count differs, number of keys that fit), after the
    transfer rules with `transfer`; element counts, so a spconv 1.x/2.1 weight (same count, other layout) fits."""
    model_state = model.state_dict()
    if transfer:
        disk = apply_transfer_rules(dict(disk), model_state)
    missing, wrong = [], []
    for key, val in model_state.items():
        if key not in disk:
            missing.append(key)
        elif disk[key].numel() != val.numel():
            wrong.append(f"{key}: checkpoint {tuple(disk[key].shape)} vs model {tuple(val.shape)}")
    fitting = len(model_state) - len(missing) - len(wrong)
    return missing, wrong, fitting


def _examples(items: List[str], limit: int = 3) -> str:
    return ", ".join(items[:limit]) + (", ..." if len(items) > limit else "")


def check_checkpoint_matches(model: torch.nn.Module, path: Optional[PathLike], what: str = "checkpoint",
                             extra_paths: Sequence[Optional[PathLike]] = (), allow_numpy_scalars: bool = False) -> None:
    """Raise CheckpointError unless every model tensor is in the file(s) with the right size."""
    if path is None:
        raise CheckpointError(f"{what}: no checkpoint given (pass --ckpt FILE)")
    disk = _disk_state([path, *[p for p in extra_paths if p is not None]], allow_numpy_scalars)
    missing, wrong, _ = compare_state(model, disk)
    if not missing and not wrong:
        return
    total = len(model.state_dict())
    parts = []
    if missing:
        parts.append(f"{len(missing)}/{total} model tensors missing (e.g. {_examples(missing)})")
    if wrong:
        parts.append(f"{len(wrong)} of a different size (e.g. {_examples(wrong, 2)})")
    raise CheckpointError(f"{what} {path} does not match the model of the cfg: {'; '.join(parts)}; "
                          f"was it trained with another cfg (CLASS_NAMES, MODEL)?")


def check_pretrained_overlap(model: torch.nn.Module, path: PathLike, allow_numpy_scalars: bool = False) -> None:
    """Raise CheckpointError when a --pretrained_model file shares no tensor with the model."""
    disk = _disk_state([path], allow_numpy_scalars)
    _, _, fitting = compare_state(model, disk, transfer=True)
    if fitting == 0:
        raise CheckpointError(f"--pretrained_model {path} shares no tensor with the model of the cfg "
                              f"(0/{len(model.state_dict())} keys fit); wrong file or wrong --cfg_file?")


# ----------------------------------------------------------------------------------------------------------
# checkpoint files of a run: epoch checkpoints, rotation, temporary files, resume candidates
# ----------------------------------------------------------------------------------------------------------
def _by_mtime(paths: Iterable[PathLike]) -> List[Path]:
    """Oldest first (mtime in ns, then name, so ties are stable)."""
    return sorted((Path(p) for p in paths), key=lambda p: (p.stat().st_mtime_ns, p.name))


def rotate_checkpoints(ckpt_dir: PathLike, max_ckpt_save_num: int) -> List[Path]:
    """Delete the oldest epoch checkpoints beyond the newest `max_ckpt_save_num`; returns the deleted paths."""
    ckpt_list = _by_mtime(Path(ckpt_dir).glob(EPOCH_CKPT_GLOB))
    removed = ckpt_list[:max(len(ckpt_list) - max(int(max_ckpt_save_num), 1), 0)]
    for path in removed:
        path.unlink(missing_ok=True)
    return removed


def save_epoch_checkpoint(model: torch.nn.Module, optimizer: Any, ckpt_dir: PathLike, trained_epoch: int,
                          accumulated_iter: int, max_ckpt_save_num: int) -> Path:
    """Write `checkpoint_epoch_<trained_epoch>.pth` (atomic), then drop the oldest beyond `max_ckpt_save_num`.

    OpenPCDet deletes before writing; writing first means a failed save never costs an old checkpoint.
    """
    state = checkpoint_state(model, optimizer, trained_epoch, accumulated_iter)
    path = save_checkpoint(state, filename=Path(ckpt_dir) / f"checkpoint_epoch_{trained_epoch}")
    rotate_checkpoints(ckpt_dir, max_ckpt_save_num)
    return path


def remove_stale_temp_files(ckpt_dir: PathLike) -> List[Path]:
    """Delete temporary files left by a run killed while saving (`.<name>.pth.tmp<pid>`); never a .pth."""
    ckpt_dir = Path(ckpt_dir)
    stale = [p for p in ckpt_dir.glob(".*.pth.tmp*") if p.is_file()] if ckpt_dir.is_dir() else []
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


def resume_candidates(ckpt_dir: PathLike) -> List[Path]:
    """Every `*.pth` in `ckpt_dir`, newest first (OpenPCDet's auto-resume order)."""
    ckpt_dir = Path(ckpt_dir)
    return list(reversed(_by_mtime(ckpt_dir.glob("*.pth")))) if ckpt_dir.is_dir() else []
