"""OpenPCDet-style registries: a module-level `__all__` dict of cfg `NAME` -> class, plus a `register`
decorator so a plugin can add a class without editing the package."""
from __future__ import annotations

from typing import Any, Callable, Dict, Optional, Type

from pcdet_trail.utils.errors import ConfigError, UnknownNameError


def make_register(table: Dict[str, type], kind: str) -> Callable:
    """Return `register` for `table`: `@register` (class name) or `@register('Name')`."""

    def add(cls: type, name: Optional[str]) -> type:
        key = name or cls.__name__
        existing = table.get(key)
        if existing is not None and existing is not cls:
            raise ConfigError(f"{kind} registry already has '{key}' ({existing.__module__}.{existing.__qualname__})")
        table[key] = cls
        return cls

    def register(cls_or_name: Any = None, name: Optional[str] = None) -> Any:
        if isinstance(cls_or_name, type):
            return add(cls_or_name, name)
        return lambda cls: add(cls, cls_or_name if isinstance(cls_or_name, str) else name)

    return register


def lookup(table: Dict[str, type], name: str, kind: str) -> Type:
    """`table[name]`, or an `UnknownNameError` naming the cfg key and the known names."""
    if name not in table:
        known = ", ".join(sorted(table)) or "none registered"
        raise UnknownNameError(f"unknown {kind}.NAME '{name}'; known: {known}")
    return table[name]
