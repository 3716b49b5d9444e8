"""Reading the project's pickles (info files, db infos, result.pkl) without running code from them.

OpenPCDet reads them with a bare `pickle.load`, so a planted `kitti_infos_val.pkl` whose object has a
`__reduce__` runs a command as soon as it is opened. These files hold only dicts, lists, strings, numbers and
numpy arrays, so `load_pickle` uses an allow-list unpickler: builtin containers and scalars, numpy arrays,
dtypes and scalars (`numpy.ndarray`, `numpy.dtype` and the functions numpy's own pickles call to rebuild them).
Any other global is refused with a one-line `UnsafePickleError` naming the file and the class, before it is
imported or called.

Opt-out for files you trust (e.g. a pickle holding other classes): `load_pickle(path, trusted=True)`, or the
environment variable `PCDET_TRAIL_TRUST_PICKLES=1` for every load (a plain `pickle.load`, as OpenPCDet).
"""
from __future__ import annotations

import _compat_pickle
import collections
import codecs
import importlib
import io
import os
import pickle
from pathlib import Path
from typing import Any, Callable, Dict, Tuple, Union

import numpy as np

from pcdet_trail.utils.errors import DatasetError, MissingFileError, UnsafePickleError

TRUST_ENV = "PCDET_TRAIL_TRUST_PICKLES"
_BUILTIN_TYPES = ("dict", "list", "tuple", "set", "frozenset", "str", "bytes", "bytearray", "int", "float",
                  "complex", "bool")
_NUMPY_CORE = "numpy._core" if hasattr(np, "_core") else "numpy.core"  # numpy >= 2 renamed numpy.core


def _attr(module: str, name: str) -> Callable[[], Any]:
    return lambda: getattr(importlib.import_module(module), name)


def _allowed_globals() -> Dict[Tuple[str, str], Callable[[], Any]]:
    """(module, name) as written in a pickle -> a resolver of the object it may refer to."""
    table: Dict[Tuple[str, str], Callable[[], Any]] = {}
    for name in _BUILTIN_TYPES:
        table[("builtins", name)] = table[("__builtin__", name)] = _attr("builtins", name)
    table[("collections", "OrderedDict")] = lambda: collections.OrderedDict
    table[("_codecs", "encode")] = lambda: codecs.encode  # protocol-2 pickles spell bytes as encode(str, 'latin1')
    table[("numpy", "ndarray")] = lambda: np.ndarray
    table[("numpy", "dtype")] = lambda: np.dtype
    for core in ("numpy.core", "numpy._core"):  # written by numpy 1.x or 2.x; resolved in the installed one
        table[(f"{core}.multiarray", "_reconstruct")] = _attr(f"{_NUMPY_CORE}.multiarray", "_reconstruct")
        table[(f"{core}.multiarray", "scalar")] = _attr(f"{_NUMPY_CORE}.multiarray", "scalar")
        table[(f"{core}.numeric", "_frombuffer")] = _attr(f"{_NUMPY_CORE}.numeric", "_frombuffer")
    for dtype_class in {type(np.dtype(code)).__name__ for code in "?bhilqBHILQefdgFDGSUVOMm"}:
        table[("numpy.dtypes", dtype_class)] = _attr("numpy.dtypes", dtype_class)
    return table


_ALLOWED = _allowed_globals()


def numpy_scalar_globals() -> list:
    """The numpy objects a pickled numpy scalar or dtype refers to (`scalar`, `numpy.dtype`, the dtype classes):
    what `torch.load(weights_only=True)` must also allow for an OpenPCDet optimizer state."""
    names = {(f"{_NUMPY_CORE}.multiarray", "scalar"), ("numpy", "dtype")}
    return [resolve() for key, resolve in _ALLOWED.items() if key in names or key[0] == "numpy.dtypes"]


class _AllowListUnpickler(pickle.Unpickler):
    """`pickle.Unpickler` whose `find_class` resolves only the allow-listed globals."""

    def find_class(self, module: str, name: str) -> Any:
        resolver = _ALLOWED.get((module, name))
        if resolver is None:  # name it as python 3 does (protocol-2 pickles write `__builtin__`)
            module, name = _compat_pickle.NAME_MAPPING.get((module, name), (module, name))
            raise UnsafePickleError(f"{_compat_pickle.IMPORT_MAPPING.get(module, module)}.{name}")
        return resolver()


def _trusted_by_env() -> bool:
    return os.environ.get(TRUST_ENV, "") not in ("", "0")


def loads_restricted(data: bytes) -> Any:
    """Unpickle `data` with the allow-list (raises `UnsafePickleError('<module>.<name>')` on anything else)."""
    return _AllowListUnpickler(io.BytesIO(data)).load()


def load_pickle(path: Union[str, Path], expected_type: type = object, what: str = "info file",
                trusted: bool = False) -> Any:
    """Load an info / db-info / result pickle with the allow-list unpickler (`trusted=True` or
    PCDET_TRAIL_TRUST_PICKLES=1: a plain `pickle.load`); one-line errors naming the file."""
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"{what} {path}: no such file")
    data = path.read_bytes()
    try:
        obj = pickle.loads(data) if trusted or _trusted_by_env() else loads_restricted(data)
    except UnsafePickleError as err:
        raise UnsafePickleError(
            f"{what} {path} refers to {err}, which an info or result pickle never needs (allowed: builtin "
            f"containers and scalars, numpy arrays, dtypes and scalars); not loaded. If you trust the file, set "
            f"{TRUST_ENV}=1") from None
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, IndexError, AttributeError, ImportError) as err:
        raise DatasetError(f"{what} {path} is not a readable pickle ({type(err).__name__}: {err}); "
                           f"re-create it with create_kitti_infos / create_waymo_infos") from None
    if not isinstance(obj, expected_type):
        raise DatasetError(f"{what} {path} holds a {type(obj).__name__}, expected a {expected_type.__name__}")
    return obj


__all__ = ["TRUST_ENV", "load_pickle", "loads_restricted"]
