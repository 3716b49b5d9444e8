"""Point cloud readers for users' own scans: `.npy`, `.bin`, `.pcd`, `.las` / `.laz` -> float32 (N, C).

The columns are the dataset's `POINT_FEATURE_ENCODING.src_feature_list` (e.g. x, y, z, intensity):

* `.npy`  a 2-D array with exactly C columns (OpenPCDet's `points/*.npy` of `CustomDataset`);
* `.bin`  raw float32, C values per point (KITTI's velodyne format);
* `.pcd`  PCL point cloud (ascii / binary / binary_compressed) read with `pypcd4` (`pip install
          pcdet-trail[pcd]`); columns by field name, `x`, `y`, `z` and e.g. `intensity`;
* `.las` / `.laz` ASPRS LAS read with `laspy` (`pip install pcdet-trail[las]`; `.laz` also needs a laz
          backend such as `lazrs`); x, y, z scaled to metres, `intensity` divided by 65535 (LAS stores it
          normalised to the 16-bit range), any other name an extra dimension of that name.

Every reader checks that all values are finite; a bad file is a one-line `DatasetError` naming it.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, List, Sequence, Union

import numpy as np

from ...utils.errors import DatasetError, MissingFileError
from ..dataset import check_finite_points

POINT_SUFFIXES = (".npy", ".bin", ".pcd", ".las", ".laz")
LAS_INTENSITY_SCALE = 65535.0


def _first_line(err: BaseException) -> str:
    """A library's error as one line (pydantic and others write several)."""
    lines = str(err).strip().splitlines()
    return "%s: %s" % (type(err).__name__, lines[0] if lines else "")


def _columns(path: Path, feature_names: Sequence[str], available: Sequence[str],
             column: Callable[[str], np.ndarray]) -> np.ndarray:
    """Stack the named fields (N,) of a structured file into (N, C) float32."""
    missing = [name for name in feature_names if name not in available]
    if missing:
        raise DatasetError(f"point file {path}: no field(s) {missing} (it has {list(available)}; expected the "
                           f"POINT_FEATURE_ENCODING.src_feature_list {list(feature_names)})")
    return np.stack([np.asarray(column(name), dtype=np.float64) for name in feature_names], axis=1).astype(np.float32)


def read_npy(path: Path, feature_names: Sequence[str]) -> np.ndarray:
    try:
        points = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise DatasetError(f"point file {path}: not a readable .npy array ({_first_line(err)})") from None
    if points.ndim != 2 or points.shape[1] != len(feature_names):
        raise DatasetError(f"point file {path}: shape {points.shape}, expected (N, {len(feature_names)}) columns "
                           f"{list(feature_names)} (POINT_FEATURE_ENCODING.src_feature_list)")
    if not np.issubdtype(points.dtype, np.number):
        raise DatasetError(f"point file {path}: dtype {points.dtype}, expected numbers (float32)")
    return points.astype(np.float32, copy=False)


def read_bin(path: Path, feature_names: Sequence[str]) -> np.ndarray:
    size, point_bytes = path.stat().st_size, 4 * len(feature_names)
    if size % point_bytes != 0:
        raise DatasetError(f"point file {path}: {size} bytes is not a multiple of {point_bytes} (expected float32 "
                           f"x {len(feature_names)} columns {list(feature_names)} per point)")
    return np.fromfile(str(path), dtype=np.float32).reshape(-1, len(feature_names))


def read_pcd(path: Path, feature_names: Sequence[str]) -> np.ndarray:
    try:
        from pypcd4 import PointCloud
    except ImportError:
        raise DatasetError(f"point file {path}: reading .pcd needs pypcd4 (pip install 'pcdet-trail[pcd]' "
                           f"or pip install pypcd4)") from None
    try:
        cloud = PointCloud.from_path(path)
        fields = list(cloud.fields)
        data = cloud.numpy(fields)  # (N, F)
    except Exception as err:  # pypcd4 raises many kinds on a malformed header or body
        raise DatasetError(f"point file {path}: not a readable PCD file ({_first_line(err)})") from None
    data = np.asarray(data).reshape(-1, len(fields))
    return _columns(path, feature_names, fields, lambda name: data[:, fields.index(name)])


def read_las(path: Path, feature_names: Sequence[str]) -> np.ndarray:
    try:
        import laspy
    except ImportError:
        raise DatasetError(f"point file {path}: reading .las needs laspy (pip install 'pcdet-trail[las]' "
                           f"or pip install laspy)") from None
    try:
        las = laspy.read(path)
    except Exception as err:  # laspy's own errors and OSError on a truncated file
        raise DatasetError(f"point file {path}: not a readable LAS file ({_first_line(err)})") from None
    available = ["x", "y", "z", "intensity"] + [name for name in las.point_format.extra_dimension_names]

    def column(name: str) -> np.ndarray:
        if name == "intensity":
            return np.asarray(las.intensity, dtype=np.float64) / LAS_INTENSITY_SCALE
        return np.asarray(getattr(las, name))  # x, y, z are scaled to metres by laspy

    return _columns(path, feature_names, available, column)


READERS: Dict[str, Callable[[Path, Sequence[str]], np.ndarray]] = {
    ".npy": read_npy, ".bin": read_bin, ".pcd": read_pcd, ".las": read_las, ".laz": read_las}


def read_points(path: Union[str, Path], feature_names: Sequence[str]) -> np.ndarray:
    """(N, len(feature_names)) float32 points of a `.npy` / `.bin` / `.pcd` / `.las` / `.laz` file."""
    path = Path(path)
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        raise DatasetError(f"point file {path}: unknown suffix '{path.suffix}' (expected one of "
                           f"{', '.join(POINT_SUFFIXES)})")
    if not path.is_file():
        raise MissingFileError(f"point file not found: {path}")
    return check_finite_points(reader(path, feature_names), path)


def find_point_file(folder: Path, idx: str) -> Path:
    """`folder/<idx>` with the first suffix of POINT_SUFFIXES that exists (`.npy` first, as OpenPCDet)."""
    for suffix in POINT_SUFFIXES:
        candidate = folder / (idx + suffix)
        if candidate.is_file():
            return candidate
    raise MissingFileError(f"point file not found: {folder / idx}{{{','.join(POINT_SUFFIXES)}}}")


def list_point_files(folder: Path) -> List[Path]:
    """All point files directly in `folder`, sorted by name."""
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in POINT_SUFFIXES)
