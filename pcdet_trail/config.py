"""OpenPCDet's config system: a global `cfg`, YAML files with `_BASE_CONFIG_`, and `--set` overrides.

Differences from OpenPCDet, all supersets of its behaviour:
* `_BASE_CONFIG_` paths resolve against the working directory, then the including file's folder, then the
  repository root and its `cfgs/` folder, so `cfgs/dataset_configs/...` works from any directory;
* a base file may itself have a `_BASE_CONFIG_` (resolved recursively, with cycle detection);
* errors are one line (`ConfigError`) naming the file or key.
"""
from __future__ import annotations

import ast
import logging
from pathlib import Path
from typing import Any, List, Optional, Sequence, Tuple, Union

import yaml
from easydict import EasyDict

from pcdet_trail.utils.errors import ConfigError

BASE_KEY = "_BASE_CONFIG_"
ROOT_DIR = (Path(__file__).resolve().parent / "..").resolve()


# Keys of this project that OpenPCDet's cfg files lack; `--set` may add them (value type from the template).
OPTIONAL_KEYS = {
    "DATA_CONFIG.LABEL_RATIO": 1.0,
    "DATA_CONFIG.LABEL_RATIO_SEED": 0,
    "DATA_CONFIG.UNLABELED": False,
    "DATA_CONFIG.SHIFT_COOR": [0.0, 0.0, 0.0],  # ST3D's convention: --set DATA_CONFIG.SHIFT_COOR 0,0,1.6
    "DATA_CONFIG.TRAIL_VIEWS.ENABLED": True,
    "DATA_CONFIG.TRAIL_VIEWS.PRESET": "",  # a name of pcdet_trail/trail/views.py::VIEW_PRESETS, e.g. mild
    "OPTIMIZATION.SKIP_NONFINITE_LOSS": False,
    "OPTIMIZATION.FIND_UNUSED_PARAMETERS": False,
    "OPTIMIZATION.EMA_DECAY": 0.0,  # a weight average saved beside each checkpoint (engine/ema.py); 0: off
    "OPTIMIZATION.LR_SCALE": {},
    "OPTIMIZATION.USE_AMP": False,  # as --use_amp (engine/amp.py): bf16 autocast on CPUs with AVX512-BF16 / AMX
    "OPTIMIZATION.AMP_MODULES": [],  # the detector's modules autocast under --use_amp; []: backbone_3d, backbone_2d
    "MODEL.BACKBONE_2D.CHANNELS_LAST": False,  # True: channels_last BEV convs in float32 too (base_bev_backbone.py)  # --set OPTIMIZATION.LR_SCALE backbone_3d:0.1,backbone_2d:0.1
    "MODEL.MAP_TO_BEV.CHANNELS_LAST": False,  # True: HeightCompression's map scattered channels_last (set with the above)
    "MODEL.TRAIL.ENCODER": "mae",  # TraIL-Det cfgs older than the key: --set MODEL.TRAIL.ENCODER proposalcontrast
    "MODEL.TRAIL.DESCRIPTOR.POINTS": "cloud",  # what the TraIL is computed over (trail_pretrain.py)
    "MODEL.TRAIL.DESCRIPTOR.ROWS": "rank",  # how the TraIL meets the neighbour tokens (trail/rows.py)
    "MODEL.TRAIL.DESCRIPTOR.NSAMPLE": 256,
    "MODEL.TRAIL.DESCRIPTOR.BALL_SCALE": "view",  # or scene: the TraIL ball in the un-scaled scene's metres
    "MODEL.TRAIL.DESCRIPTOR.POINT_SET": "view",  # or shared: the TraIL over the points both views hold
    "MODEL.TRAIL.DESCRIPTOR.EMBED": "none",  # or bn / mlp: how the TraIL enters P* (trail/embed.py)
    "MODEL.TRAIL.DESCRIPTOR.EMBED_CHANNELS": 32,
    "MODEL.TRAIL.HEALTH.INTERVAL": 50,  # steps between two shortcut measures (trail/health.py)
    "MODEL.TRAIL.HEALTH.WARMUP": 100,
}


def cfg_path_candidates(cfg_file: Union[str, Path], including_file: Optional[Path] = None) -> List[Path]:
    """Where a cfg path may be, in order: as given (cwd), the including file's folder, the repository root and
    its `cfgs/` (so `cfgs/...` and OpenPCDet's `tools/`-relative paths work from any directory)."""
    path = Path(cfg_file).expanduser()
    if path.is_absolute():
        return [path]
    candidates = [Path.cwd() / path]
    if including_file is not None:
        candidates.append(including_file.parent / path)
    return candidates + [ROOT_DIR / path, ROOT_DIR / "cfgs" / path]


def resolve_cfg_path(cfg_file: Union[str, Path], including_file: Optional[Path] = None) -> Optional[Path]:
    """The first existing candidate of `cfg_path_candidates` (resolved), or None."""
    for candidate in cfg_path_candidates(cfg_file, including_file):
        if candidate.is_file():
            return candidate.resolve()
    return None


def _resolve_base_path(base: str, including_file: Optional[Path]) -> Path:
    found = resolve_cfg_path(base, including_file)
    if found is not None:
        return found
    candidates = cfg_path_candidates(base, including_file)
    where = f" (included from {including_file})" if including_file else ""
    tried = ", ".join(str(c) for c in candidates)
    raise ConfigError(f"{BASE_KEY} file '{base}'{where} not found; tried: {tried}")


def _load_yaml(path: Path) -> dict:
    try:
        with open(path, "r") as f:
            content = yaml.safe_load(f)
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"config file {path} is not valid YAML: {str(err).splitlines()[0]}") from None
    if content is None:
        return {}
    if not isinstance(content, dict):
        raise ConfigError(f"config file {path} must hold a mapping at the top level, got {type(content).__name__}")
    return content


def merge_new_config(config: EasyDict, new_config: dict, including_file: Optional[Path] = None,
                     _stack: Sequence[Path] = ()) -> EasyDict:
    """Merge `new_config` into `config` as OpenPCDet does: base first (shallow), then keys in order,
    dicts merged recursively, everything else (lists included) replaced."""
    if BASE_KEY in new_config:
        base_path = _resolve_base_path(str(new_config[BASE_KEY]), including_file)
        if base_path in _stack:
            raise ConfigError(f"{BASE_KEY} cycle: {' -> '.join(str(p) for p in (*_stack, base_path))}")
        base_config = merge_new_config(EasyDict(), _load_yaml(base_path), base_path, (*_stack, base_path))
        config.update(base_config)
    for key, val in new_config.items():
        if not isinstance(val, dict):
            config[key] = val
            continue
        if key not in config or not isinstance(config[key], dict):
            config[key] = EasyDict()
        merge_new_config(config[key], val, including_file, _stack)
    return config


def cfg_from_yaml_file(cfg_file: Union[str, Path], config: EasyDict) -> EasyDict:
    """Load `cfg_file` (resolved like a `_BASE_CONFIG_` path) and merge it into `config`."""
    path = resolve_cfg_path(cfg_file)
    if path is None:
        raise ConfigError(f"config file not found: {cfg_file}")
    merge_new_config(config, _load_yaml(path), path, (path,))
    return config


def _cast_like(raw: str, template: Any, key: str) -> Any:
    """Parse `raw` and check it has the type of `template` (bool/int/float/str), as OpenPCDet's --set."""
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    if template is None or value is None or type(value) == type(template):
        return value
    if isinstance(template, str):
        return raw  # e.g. a path or tag that happens to parse as a number
    if isinstance(template, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(template, (list, tuple)) and isinstance(value, (list, tuple)):
        return type(template)(value)
    raise ConfigError(
        f"--set {key}: value {raw!r} has type {type(value).__name__}, expected {type(template).__name__} "
        f"(current value {template!r})"
    )


def _literal_or_none(raw: str, kind: type) -> Any:
    """`ast.literal_eval(raw)` when it gives a `kind`, else None."""
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        return None
    return value if isinstance(value, kind) else None


def _dict_items(raw: str, key: str) -> List[Tuple[str, str]]:
    """`k1:v1,k2:v2` as [(k1, v1), (k2, v2)], the values still strings."""
    items = []
    for item in raw.split(","):
        if ":" not in item:
            raise ConfigError(f"--set {key}: expected 'subkey:value[,subkey:value]' for a dict, got {raw!r}")
        sub_key, sub_val = item.split(":", 1)
        items.append((sub_key, sub_val))
    return items


def _set_dict_from_string(target: EasyDict, raw: str, key: str) -> None:
    """`k1:v1,k2:v2` updates existing sub-keys of a dict (OpenPCDet's EasyDict branch)."""
    for sub_key, sub_val in _dict_items(raw, key):
        if sub_key not in target:
            raise ConfigError(f"--set {key}: unknown sub-key '{sub_key}' (known: {', '.join(map(str, target))})")
        target[sub_key] = _cast_like(sub_val, target[sub_key], f"{key}.{sub_key}")


def _new_dict_from_string(raw: str, key: str) -> EasyDict:
    """A dict for an optional key that the cfg lacks: a Python literal or `k1:v1,k2:v2` (any sub-keys)."""
    literal = _literal_or_none(raw, dict)
    if literal is not None:
        return EasyDict(literal)
    return EasyDict({sub_key: _cast_like(sub_val, None, f"{key}.{sub_key}")
                     for sub_key, sub_val in _dict_items(raw, key)})


def _set_list_from_string(raw: str, template: list, key: str) -> list:
    """`a,b,c` for a list; elements cast to the type of the current first element."""
    value = _literal_or_none(raw, (list, tuple))
    if value is not None and (not template or all(type(v) == type(template[0]) for v in value)):
        return list(value)
    parts = [p for p in raw.split(",") if p != ""]
    if not template:
        return [_cast_like(p, None, key) for p in parts]
    return [_cast_like(p, template[0], f"{key}[{i}]") for i, p in enumerate(parts)]


def cfg_from_list(cfg_list: Sequence[str], config: EasyDict) -> EasyDict:
    """Apply `KEY.SUB VALUE` pairs (OpenPCDet's `--set`): keys must exist (or be in OPTIONAL_KEYS) and
    types must match."""
    if len(cfg_list) % 2 != 0:
        raise ConfigError(f"--set expects KEY VALUE pairs, got an odd number of items: {list(cfg_list)}")
    for key, raw in zip(cfg_list[0::2], cfg_list[1::2]):
        parts = key.split(".")
        node = config
        for depth, part in enumerate(parts[:-1]):
            if isinstance(node, dict) and part not in node and key in OPTIONAL_KEYS:
                node[part] = EasyDict()  # an optional key's block (e.g. MODEL.TRAIL.HEALTH) made on the way
            if not isinstance(node, dict) or part not in node:
                raise ConfigError(f"--set {key}: unknown key '{'.'.join(parts[:depth + 1])}'")
            node = node[part]
        leaf = parts[-1]
        if isinstance(node, dict) and leaf not in node and key in OPTIONAL_KEYS:
            default = OPTIONAL_KEYS[key]
            node[leaf] = (_new_dict_from_string(raw, key) if isinstance(default, dict)
                          else _set_list_from_string(raw, default, key) if isinstance(default, list)
                          else _cast_like(raw, default, key))
            continue
        if not isinstance(node, dict) or leaf not in node:
            known = ", ".join(map(str, node)) if isinstance(node, dict) else "none"
            raise ConfigError(f"--set {key}: unknown key '{key}' (known at that level: {known})")
        current = node[leaf]
        if isinstance(current, dict) and _literal_or_none(raw, dict) is not None:
            node[leaf] = EasyDict(_literal_or_none(raw, dict))
        elif isinstance(current, dict):
            _set_dict_from_string(current, raw, key)
        elif isinstance(current, list):
            node[leaf] = _set_list_from_string(raw, current, key)
        else:
            node[leaf] = _cast_like(raw, current, key)
    return config


def log_config_to_file(cfg: dict, pre: str = "cfg", logger: Optional[logging.Logger] = None) -> None:
    """Log every key as `pre.KEY: value`, with a `----------- KEY -----------` line per sub-dict."""
    logger = logger or logging.getLogger("pcdet_trail")
    for key, val in cfg.items():
        if isinstance(val, dict):
            logger.info(f"----------- {key} -----------")
            log_config_to_file(val, pre=f"{pre}.{key}", logger=logger)
            continue
        logger.info(f"{pre}.{key}: {val}")


def set_runtime_keys(cfg_file: Union[str, Path], config: EasyDict) -> EasyDict:
    """`TAG` = file stem, `EXP_GROUP_PATH` = the folders between `cfgs/` and the file (OpenPCDet's rule)."""
    cfg_file = str(cfg_file)
    config.TAG = Path(cfg_file).stem
    parts = Path(cfg_file).parts
    if "cfgs" in parts:
        idx = len(parts) - 1 - parts[::-1].index("cfgs")
        config.EXP_GROUP_PATH = "/".join(parts[idx + 1:-1])
    else:
        config.EXP_GROUP_PATH = "/".join(cfg_file.split("/")[1:-1])
    return config


def flatten_config(config: dict, pre: str = "cfg") -> List[str]:
    """`pre.KEY: value` lines, lists of dicts as `KEY[i]` (the format of OpenPCDet's cfg dumps)."""
    lines = []
    for key, val in config.items():
        name = f"{pre}.{key}"
        if isinstance(val, dict):
            lines += flatten_config(val, name)
        elif isinstance(val, list) and val and all(isinstance(v, dict) for v in val):
            for i, item in enumerate(val):
                lines += flatten_config(item, f"{name}[{i}]")
        else:
            lines.append(f"{name}: {val}")
    return lines


cfg = EasyDict()
cfg.ROOT_DIR = ROOT_DIR
cfg.LOCAL_RANK = 0
