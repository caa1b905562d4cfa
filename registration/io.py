"""Reading point files: .npy, .ply, .pcd, KITTI .bin, .xyz/.txt/.pts. Bad files raise, never return empty.

Open3D returns an empty cloud for a file it cannot read; this module checks for that and
raises :class:`InvalidInputError` instead.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError

__all__ = ["read_points", "POINT_SUFFIXES"]

log = logging.getLogger(__name__)

POINT_SUFFIXES = (".npy", ".ply", ".pcd", ".bin", ".xyz", ".txt", ".pts")


def _read_text(path: Path) -> NDArray[np.float64]:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": handled below
            arr = np.loadtxt(path, dtype=np.float64, ndmin=2, comments=("#", "//"))
    except ValueError as exc:
        msg = f"{path}: not a whitespace-separated table of numbers ({exc})"
        raise InvalidInputError(msg) from None
    if arr.size and arr.shape[1] < 3:
        msg = f"{path}: rows have {arr.shape[1]} columns, need at least 3 (x y z)"
        raise InvalidInputError(msg)
    return arr[:, :3] if arr.size else arr.reshape(0, 3)


def _read_npy(path: Path) -> NDArray[np.float64]:
    try:
        arr = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        msg = f"{path}: not a readable .npy array ({exc})"
        raise InvalidInputError(msg) from None
    if arr.ndim != 2 or arr.shape[1] < 3:
        msg = f"{path}: array has shape {arr.shape}, need (N, 3) or more columns"
        raise InvalidInputError(msg)
    if not np.issubdtype(arr.dtype, np.number):
        msg = f"{path}: array dtype {arr.dtype} is not numeric"
        raise InvalidInputError(msg)
    return np.asarray(arr[:, :3], dtype=np.float64)


def _read_kitti_bin(path: Path) -> NDArray[np.float64]:
    """KITTI velodyne scan: little-endian float32 rows (x, y, z, reflectance)."""
    size = path.stat().st_size
    if size % 16:
        msg = f"{path}: {size} bytes is not a whole number of KITTI points (16 bytes each: x, y, z, r)"
        raise InvalidInputError(msg)
    raw = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    return raw[:, :3].astype(np.float64)


def _read_open3d(path: Path) -> NDArray[np.float64]:
    import open3d as o3d

    with path.open("rb") as fh:
        head = fh.read(64)
    if path.suffix.lower() == ".ply":
        magic_ok = head.startswith(b"ply")
    else:
        magic_ok = head.lstrip().startswith((b"#", b"VERSION", b"FIELDS"))
    if not magic_ok:
        msg = f"{path}: not a {path.suffix.lower()[1:].upper()} file (header starts {head[:16]!r})"
        raise InvalidInputError(msg)
    cloud = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(cloud.points, dtype=np.float64)
    if pts.shape[0] == 0:
        msg = f"{path}: no points could be read (empty, truncated or not a point cloud)"
        raise InvalidInputError(msg)
    return pts


def read_points(path: str | Path) -> NDArray[np.float64]:
    """The (N, 3) float64 points of a file; raises :class:`InvalidInputError` for a missing,
    unreadable, empty or unsupported file."""
    p = Path(path)
    if not p.exists():
        msg = f"{p}: no such file"
        raise InvalidInputError(msg)
    if not p.is_file():
        msg = f"{p}: not a file"
        raise InvalidInputError(msg)
    suffix = p.suffix.lower()
    if suffix == ".npy":
        pts = _read_npy(p)
    elif suffix == ".bin":
        pts = _read_kitti_bin(p)
    elif suffix in (".ply", ".pcd"):
        pts = _read_open3d(p)
    elif suffix in (".xyz", ".txt", ".pts"):
        pts = _read_text(p)
    else:
        msg = f"{p}: unsupported file type {suffix or '(none)'}; use one of {', '.join(POINT_SUFFIXES)}"
        raise InvalidInputError(msg)
    if pts.shape[0] == 0:
        msg = f"{p}: the file holds no points"
        raise InvalidInputError(msg)
    log.debug("read %d points from %s", pts.shape[0], p)
    return np.ascontiguousarray(pts)
