"""Preparing a scan for registration: drop bad points, crop by range, voxelize, normals, ground.

Every function takes (N, 3) float64 points in the sensor frame (the sensor at the origin, z up
for LiDAR) and returns points in the same frame. Outputs are deterministic for the same input.

Timings that chose the implementations (KITTI seq 00 frame 0, 124,668 points, 2 cores shared
with other work, open3d 0.20, numpy 2.4; whole call including input checks):

- :func:`voxel_downsample` at 0.5 m (10,850 voxels): 11-12 ms with the compiled hash-table pass
  of this module (6 ms of it the pass itself, the rest input checks and the final sort), against
  24 ms for the sort-based numpy version it replaced and 8-11 ms for open3d's legacy filter at
  0.3 m. Open3D anchors its grid at the cloud's bounding box (two scans of one place then get
  different grids) and returns voxels in hash-map order; this module anchors the grid at the
  origin and returns voxels sorted by key.
- :func:`estimate_normals` uses open3d's tensor API: 35 ms against 45-50 ms for the legacy call
  on 20,397 points (0.3 m voxels) (radius 0.9 m, max_nn 30); both give the same normals up to sign.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

from .checks import integer_at_least, positive_number
from .errors import InvalidInputError
from .fitting import fit_plane
from .robust.models import as_float_array, validate_points

__all__ = [
    "drop_nonfinite",
    "crop_range",
    "voxel_downsample",
    "count_voxels",
    "estimate_normals",
    "remove_ground",
]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
Seed = int | np.random.Generator | None

# Voxel keys are computed in float64 and cast to int64; beyond 2**52 voxels from the origin
# floor() no longer separates neighbouring voxels.
_MAX_VOXEL_KEY = 2.0**52


def _nonempty(points: Any, what: str = "points", *, bounded: bool = True) -> FloatArray:
    """``points`` validated as finite (N, 3) float64 with N >= 1 (and within the coordinate
    limit when ``bounded``)."""
    arr = validate_points(points, (3,), what, bounded=bounded)
    if arr.shape[0] == 0:
        msg = f"{what} is empty (0 rows); need at least 1 point"
        raise InvalidInputError(msg)
    return arr


def _at_least(arr: FloatArray, n: int, stage: str, what: str = "points") -> None:
    if arr.shape[0] < n:
        msg = f"{stage} needs at least {n} {what}, got {arr.shape[0]}"
        raise InvalidInputError(msg)


def drop_nonfinite(points: Any) -> tuple[FloatArray, BoolArray]:
    """Remove rows of (N, 3) ``points`` holding NaN or inf.

    Returns ``(kept_points, kept_mask)``: (K, 3) float64 points in the input frame and order, and
    the (N,) mask of kept rows. All rows may be dropped (then a warning is logged). Raises
    :class:`InvalidInputError` for a wrong shape or an empty input.
    """
    arr = as_float_array(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        msg = f"points must have shape (N, 3), got {arr.shape}"
        raise InvalidInputError(msg)
    if arr.shape[0] == 0:
        msg = "points is empty (0 rows); need at least 1 point"
        raise InvalidInputError(msg)
    if np.isfinite(arr).all():  # the common case: 0.2 ms for 124,000 points, row-wise 2.7 ms
        return arr.copy(), np.ones(arr.shape[0], dtype=bool)  # a new array, as arr[mask] is
    mask: NDArray[np.bool_] = np.asarray(np.isfinite(arr).all(axis=1))
    kept = int(mask.sum())
    if kept == 0:
        log.warning("drop_nonfinite: all %d points have NaN or inf coordinates", arr.shape[0])
    elif kept < arr.shape[0]:
        log.debug("drop_nonfinite: dropped %d of %d points", arr.shape[0] - kept, arr.shape[0])
    return np.ascontiguousarray(arr[mask]), mask


def crop_range(
    points: Any, min_range: float | None = None, max_range: float | None = None
) -> tuple[FloatArray, BoolArray]:
    """Keep the points of (N, 3) ``points`` whose distance from the sensor origin ``(0, 0, 0)``
    lies in ``[min_range, max_range]`` (either bound may be None: unbounded).

    Returns ``(kept_points, kept_mask)`` in the input frame and order. ``min_range`` removes the
    returns from the vehicle itself, ``max_range`` the sparse far field. Raises
    :class:`InvalidInputError` for an empty or non-finite input, a negative or non-finite bound,
    or ``min_range >= max_range``.
    """
    arr = _nonempty(points, bounded=False)  # far sentinels (3.4e38: no return) are what a crop removes
    lo = None if min_range is None else float(min_range)
    hi = None if max_range is None else float(max_range)
    if lo is not None and (not math.isfinite(lo) or lo < 0.0):
        msg = f"min_range must be finite and >= 0, got {lo}"
        raise InvalidInputError(msg)
    if hi is not None and (not math.isfinite(hi) or hi <= 0.0):
        msg = f"max_range must be positive and finite, got {hi}"
        raise InvalidInputError(msg)
    if lo is not None and hi is not None and lo >= hi:
        msg = f"min_range ({lo}) must be less than max_range ({hi})"
        raise InvalidInputError(msg)
    r = np.linalg.norm(arr, axis=1)
    mask = np.ones(arr.shape[0], dtype=bool)
    if lo is not None:
        mask &= r >= lo
    if hi is not None:
        mask &= r <= hi
    if not mask.any():
        log.warning("crop_range: no point of %d lies in [%s, %s] m", arr.shape[0], lo, hi)
    return np.ascontiguousarray(arr[mask]), mask


def _checked_size(arr: FloatArray, voxel_size: float) -> float:
    size = positive_number(voxel_size, "voxel_size")
    reach = float(np.abs(arr).max()) / size
    if not reach < _MAX_VOXEL_KEY:
        msg = (f"voxel_size {size} is too small for points reaching {float(np.abs(arr).max())}: "
               f"voxel keys up to {reach:.3g} exceed {_MAX_VOXEL_KEY:.3g}")
        raise InvalidInputError(msg)
    return size


@numba.njit(cache=True, nogil=True)
def _voxel_accumulate(points: FloatArray, size: float) -> tuple[Any, FloatArray, Any]:
    """Voxel keys (V, 3) int64 in first-seen order, the sum (V, 3) and count (V,) of each
    voxel's points, in one pass through an open-addressing hash table."""
    n = points.shape[0]
    cap = 1
    while cap < 2 * n:
        cap *= 2
    mask = cap - 1
    table = np.full(cap, -1, np.int64)
    keys = np.empty((n, 3), np.int64)
    sums = np.zeros((n, 3))
    counts = np.zeros(n, np.int64)
    nv = 0
    for i in range(n):
        kx = np.int64(math.floor(points[i, 0] / size))
        ky = np.int64(math.floor(points[i, 1] / size))
        kz = np.int64(math.floor(points[i, 2] / size))
        h = (kx * np.int64(73856093)) ^ (ky * np.int64(19349669)) ^ (kz * np.int64(83492791))
        slot = h & mask
        while True:
            v = table[slot]
            if v < 0:
                v = nv
                table[slot] = v
                keys[v, 0] = kx
                keys[v, 1] = ky
                keys[v, 2] = kz
                nv += 1
                break
            if keys[v, 0] == kx and keys[v, 1] == ky and keys[v, 2] == kz:
                break
            slot = (slot + 1) & mask
        sums[v, 0] += points[i, 0]
        sums[v, 1] += points[i, 1]
        sums[v, 2] += points[i, 2]
        counts[v] += 1
    return keys[:nv], sums[:nv], counts[:nv]


def count_voxels(points: Any, voxel_size: float) -> int:
    """How many voxels of side ``voxel_size`` (the grid of :func:`voxel_downsample`) the
    (N, 3) ``points`` occupy."""
    arr = _nonempty(points)
    size = _checked_size(arr, voxel_size)
    return int(_voxel_accumulate(arr, size)[2].shape[0])


def voxel_downsample(points: Any, voxel_size: float) -> FloatArray:
    """One point per occupied voxel of a grid of cubes of side ``voxel_size`` anchored at the
    origin: the centroid of the voxel's points.

    ``points`` is (N, 3); the voxel of a point ``p`` is ``floor(p / voxel_size)``. Returns (V, 3)
    float64 centroids in the input frame, sorted by voxel key (x key, then y, then z), so the
    output depends only on the set of input points and their order within each voxel.
    Raises :class:`InvalidInputError` for an empty or non-finite input, or a non-positive or
    non-finite ``voxel_size`` (or one so small that voxel keys overflow).
    """
    arr = _nonempty(points)
    return _downsample(arr, _checked_size(arr, voxel_size))


def _downsample(arr: FloatArray, size: float) -> FloatArray:
    """:func:`voxel_downsample` of points already checked (finite (N, 3) float64, N >= 1)."""
    keys, sums, counts = _voxel_accumulate(arr, size)
    order = np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0]))
    out = sums[order] / counts[order, None]
    log.debug("voxel_downsample: %d points -> %d voxels of %g", arr.shape[0], out.shape[0], size)
    return np.ascontiguousarray(out)


def estimate_normals(
    points: Any,
    radius: float,
    max_nn: int = 30,
    orient_towards: Any = (0.0, 0.0, 0.0),
) -> FloatArray:
    """Unit normals of (N, 3) ``points`` from the covariance of their neighbourhoods.

    Neighbours are found by open3d's hybrid search: at most ``max_nn`` nearest points within
    ``radius`` (point included). ``orient_towards`` is a (3,) viewpoint in the points' frame,
    by default the sensor origin: each normal is flipped to point towards it (``n . (o - p) >=
    0``), which makes the normals of a LiDAR scan consistent. With ``orient_towards=None`` the
    sign is whatever the eigen-solver gives. Returns (N, 3) float64 unit normals in the
    points' frame. A point with fewer than 3 neighbours has no defined normal; open3d gives it
    ``(0, 0, 1)`` (then oriented).

    Deterministic: each normal depends only on its own neighbourhood, so open3d's threads do
    not change the result. Raises :class:`InvalidInputError` for fewer than 3 points, a
    non-positive or non-finite ``radius``, ``max_nn < 3`` or a bad ``orient_towards``.
    """
    import open3d as o3d

    arr = _nonempty(points)
    _at_least(arr, 3, "estimate_normals")
    rad = positive_number(radius, "radius")
    nn = integer_at_least(max_nn, "max_nn", minimum=3)
    view = None
    if orient_towards is not None:
        view = np.asarray(orient_towards, dtype=np.float64)
        if view.shape != (3,) or not np.isfinite(view).all():
            msg = f"orient_towards must be a finite (3,) point or None, got shape {view.shape}"
            raise InvalidInputError(msg)
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(arr))  # type: ignore[call-overload]  # open3d's stubs
    cloud.estimate_normals(max_nn=nn, radius=rad)
    normals = np.array(cloud.point.normals.numpy(), dtype=np.float64)
    if view is not None:
        flip = np.einsum("ij,ij->i", normals, view - arr) < 0.0
        normals[flip] *= -1.0
    return np.ascontiguousarray(normals)


def remove_ground(
    points: Any,
    threshold: float,
    *,
    max_tilt_deg: float = 20.0,
    seed: Seed = None,
) -> tuple[FloatArray, BoolArray, FloatArray | None]:
    """Remove the ground: the dominant plane of (N, 3) ``points``, if it is near-horizontal.

    The dominant plane is found by :func:`registration.fit_plane` (MSAC, ``threshold`` as the
    inlier distance, randomness from ``seed``). It is accepted as ground if its normal is within
    ``max_tilt_deg`` of the z axis (z up, as in a LiDAR frame). Ground points are those within
    ``threshold`` of the accepted plane.

    Returns ``(kept_points, ground_mask, plane)``: the (K, 3) non-ground points in the input
    frame and order, the (N,) mask of ground points, and the plane ``(a, b, c, d)`` with unit
    normal pointing up (``c > 0``), ``a x + b y + c z + d = 0``. When the dominant plane is
    tilted more (a wall larger than the visible ground, a scan not in a z-up frame), nothing is
    removed: ``kept_points`` is all the points, the mask is all False and ``plane`` is None
    (logged at INFO). Crop the scan first if walls may dominate it.

    Raises :class:`InvalidInputError` for fewer than 3 points, a non-positive or non-finite
    ``threshold`` or ``max_tilt_deg`` outside [0, 90]; the fit's own errors (e.g.
    :class:`~registration.DegenerateDataError` for collinear points) pass through.
    """
    arr = _nonempty(points)
    _at_least(arr, 3, "remove_ground")
    thr = positive_number(threshold, "threshold")
    tilt_max = float(max_tilt_deg)
    if not 0.0 <= tilt_max <= 90.0:
        msg = f"max_tilt_deg must be in [0, 90], got {tilt_max}"
        raise InvalidInputError(msg)
    result = fit_plane(arr, thr, seed=seed)
    plane = np.array(result.model, dtype=np.float64)
    plane /= np.linalg.norm(plane[:3])
    if plane[2] < 0.0:
        plane = -plane
    tilt = math.degrees(math.acos(min(1.0, float(plane[2]))))
    if tilt > tilt_max:
        log.info("remove_ground: dominant plane %s is tilted %.1f deg (> %.1f): no ground removed",
                 np.round(plane, 4).tolist(), tilt, tilt_max)
        return arr.copy(), np.zeros(arr.shape[0], dtype=bool), None
    ground = np.abs(arr @ plane[:3] + plane[3]) <= thr
    log.debug("remove_ground: plane tilted %.2f deg, %d of %d points are ground",
              tilt, int(ground.sum()), arr.shape[0])
    return np.ascontiguousarray(arr[~ground]), ground, plane
