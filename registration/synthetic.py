"""Synthetic data with known models and known inlier masks, for tests, benchmarks and the demo.

Every generator is seeded and returns the data with its ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError
from .robust.estimator import as_generator

__all__ = [
    "Synthetic",
    "plane_points",
    "line_points",
    "sphere_points",
    "room_points",
    "correspondences",
    "ground_scene",
    "random_rotation",
]

FloatArray = NDArray[np.float64]
Seed = int | np.random.Generator | None


@dataclass(frozen=True)
class Synthetic:
    """``data`` rows, the true model (model-specific), and which rows are inliers."""

    data: FloatArray
    model: object
    inlier_mask: NDArray[np.bool_]


def _check_ratio(outlier_ratio: float) -> None:
    if not 0.0 <= outlier_ratio < 1.0:
        msg = f"outlier_ratio must be in [0, 1), got {outlier_ratio}"
        raise InvalidInputError(msg)


def _shuffle(rng: np.random.Generator, data: FloatArray, mask: NDArray[np.bool_]) -> tuple[FloatArray, NDArray[np.bool_]]:
    perm = rng.permutation(data.shape[0])
    return np.ascontiguousarray(data[perm]), mask[perm]


def _unit(v: FloatArray) -> FloatArray:
    return v / np.linalg.norm(v)


def random_rotation(rng: np.random.Generator) -> FloatArray:
    """A uniformly random 3x3 rotation (via a random unit quaternion)."""
    q = _unit(rng.normal(size=4))
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def plane_points(n: int, outlier_ratio: float, noise: float, *, extent: float = 10.0,
                 seed: Seed = None) -> Synthetic:
    """Points on a random plane (model ``(a, b, c, d)``) with Gaussian noise along the normal,
    plus uniform outliers in a cube of side ``2 * extent``."""
    _check_ratio(outlier_ratio)
    rng = as_generator(seed)
    normal = _unit(rng.normal(size=3))
    centre = rng.uniform(-0.2, 0.2, size=3) * extent
    u = _unit(np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0]))
    v = np.cross(normal, u)
    k = n - int(round(outlier_ratio * n))
    ab = rng.uniform(-extent, extent, size=(k, 2))
    inl = centre + ab[:, :1] * u + ab[:, 1:] * v + rng.normal(0.0, noise, size=(k, 1)) * normal
    out = rng.uniform(-extent, extent, size=(n - k, 3))
    data = np.vstack([inl, out])
    mask = np.arange(n) < k
    data, mask = _shuffle(rng, data, mask)
    return Synthetic(data, np.array([*normal, -normal @ centre]), mask)


def line_points(n: int, outlier_ratio: float, noise: float, *, dim: int = 3, extent: float = 10.0,
                seed: Seed = None) -> Synthetic:
    """Points on a random 2-D or 3-D line (model ``(point, direction)``) plus uniform outliers."""
    _check_ratio(outlier_ratio)
    if dim not in (2, 3):
        msg = f"dim must be 2 or 3, got {dim}"
        raise InvalidInputError(msg)
    rng = as_generator(seed)
    direction = _unit(rng.normal(size=dim))
    point = rng.uniform(-0.2, 0.2, size=dim) * extent
    k = n - int(round(outlier_ratio * n))
    t = rng.uniform(-extent, extent, size=(k, 1))
    off = rng.normal(0.0, noise, size=(k, dim))
    off -= (off @ direction)[:, None] * direction  # noise perpendicular to the line
    inl = point + t * direction + off
    out = rng.uniform(-extent, extent, size=(n - k, dim))
    data, mask = _shuffle(rng, np.vstack([inl, out]), np.arange(n) < k)
    return Synthetic(data, (point, direction), mask)


def sphere_points(n: int, outlier_ratio: float, noise: float, *, radius: float = 3.0,
                  extent: float = 10.0, seed: Seed = None) -> Synthetic:
    """Points on a sphere (model ``(cx, cy, cz, r)``) with radial noise, plus uniform outliers."""
    _check_ratio(outlier_ratio)
    rng = as_generator(seed)
    centre = rng.uniform(-0.3, 0.3, size=3) * extent
    k = n - int(round(outlier_ratio * n))
    dirs = rng.normal(size=(k, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    inl = centre + dirs * (radius + rng.normal(0.0, noise, size=(k, 1)))
    out = rng.uniform(-extent, extent, size=(n - k, 3))
    data, mask = _shuffle(rng, np.vstack([inl, out]), np.arange(n) < k)
    return Synthetic(data, np.array([*centre, radius]), mask)


def room_points(points_per_wall: int, noise: float, *, size: tuple[float, float, float] = (6.0, 4.0, 3.0),
                outliers: int = 0, seed: Seed = None) -> Synthetic:
    """The six walls of a box room; ``model`` is the (6, 4) array of plane parameters and the
    mask holds the wall index of each point (-1 for outliers)."""
    rng = as_generator(seed)
    sx, sy, sz = size
    planes = np.array([
        [0, 0, 1, 0], [0, 0, 1, -sz], [1, 0, 0, 0], [1, 0, 0, -sx], [0, 1, 0, 0], [0, 1, 0, -sy],
    ], dtype=np.float64)
    rows, labels = [], []
    for w, (a, b, c, d) in enumerate(planes):
        p = rng.uniform(0, 1, size=(points_per_wall, 3)) * [sx, sy, sz]
        axis = int(np.argmax(np.abs([a, b, c])))
        p[:, axis] = -d + rng.normal(0.0, noise, size=points_per_wall)
        rows.append(p)
        labels.append(np.full(points_per_wall, w))
    if outliers:
        rows.append(rng.uniform(0, 1, size=(outliers, 3)) * [sx, sy, sz])
        labels.append(np.full(outliers, -1))
    data = np.vstack(rows)
    lab = np.concatenate(labels)
    perm = rng.permutation(data.shape[0])
    return Synthetic(np.ascontiguousarray(data[perm]), planes, lab[perm])


def correspondences(n: int, outlier_ratio: float, noise: float, *, extent: float = 5.0,
                    seed: Seed = None) -> Synthetic:
    """(N, 6) rows ``(source, target)``: inliers are ``target = T source + noise``; outliers
    pair a source point with a random target point. ``model`` is the 4x4 ``T_target_source``."""
    _check_ratio(outlier_ratio)
    rng = as_generator(seed)
    t = np.eye(4)
    t[:3, :3] = random_rotation(rng)
    t[:3, 3] = rng.uniform(-extent, extent, size=3)
    src = rng.uniform(-extent, extent, size=(n, 3))
    tgt = src @ t[:3, :3].T + t[:3, 3] + rng.normal(0.0, noise, size=(n, 3))
    k = n - int(round(outlier_ratio * n))
    tgt[k:] = rng.uniform(-extent, extent, size=(n - k, 3)) @ t[:3, :3].T + t[:3, 3]
    data, mask = _shuffle(rng, np.hstack([src, tgt]), np.arange(n) < k)
    return Synthetic(data, t, mask)


def ground_scene(n: int = 200_000, *, slope_deg: float = 4.0, seed: Seed = None) -> Synthetic:
    """An outdoor scene: a sloped ground plane, box buildings, poles and scattered clutter.

    ``model`` is the true ground plane ``(a, b, c, d)``; the mask marks ground points.
    """
    rng = as_generator(seed)
    tilt = np.radians(slope_deg)
    normal = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    d = -1.7  # the ground is 1.7 m below the sensor origin
    n_ground = int(0.45 * n)
    xy = rng.uniform(-40, 40, size=(n_ground, 2))
    z = -(normal[0] * xy[:, 0] + d) / normal[2] + rng.normal(0, 0.02, n_ground)
    parts = [np.column_stack([xy, z])]
    left = n - n_ground
    per_building = left // 8
    for _ in range(5):  # buildings: the four walls of a box
        cx, cy = rng.uniform(-35, 35, size=2)
        wx, wy, h = rng.uniform(4, 12), rng.uniform(4, 12), rng.uniform(4, 15)
        u = rng.uniform(0, 1, size=(per_building, 2))
        side = rng.integers(0, 4, size=per_building)
        px = np.where(side < 2, cx - wx / 2 + u[:, 0] * wx, cx - wx / 2 + (side == 3) * wx)
        py = np.where(side < 2, cy - wy / 2 + (side == 1) * wy, cy - wy / 2 + u[:, 0] * wy)
        base = -(normal[0] * px + d) / normal[2]
        parts.append(np.column_stack([px, py, base + 0.2 + u[:, 1] * h]))
    for _ in range(20):  # poles
        m = per_building // 20
        cx, cy = rng.uniform(-38, 38, size=2)
        ang = rng.uniform(0, 2 * np.pi, m)
        hz = rng.uniform(0.2, 6, m)
        px, py = cx + 0.15 * np.cos(ang), cy + 0.15 * np.sin(ang)
        parts.append(np.column_stack([px, py, -(normal[0] * px + d) / normal[2] + hz]))
    used = sum(p.shape[0] for p in parts)
    clutter = rng.uniform([-40, -40, -1], [40, 40, 8], size=(n - used, 3))
    parts.append(clutter)
    data = np.vstack(parts)
    mask = np.arange(data.shape[0]) < n_ground
    data, mask = _shuffle(rng, data, mask)
    return Synthetic(data, np.array([*normal, d]), mask)
