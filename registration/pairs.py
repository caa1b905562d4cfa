"""Registration pairs with ground truth: the real scans of a shared data folder, and random
displacements that make a pair start from any pose.

The folder's layout is that of the project's ``shared/data`` (see its README): KITTI frames
with SemanticKITTI relative poses, a second LiDAR pair, 3DMatch fragments and Stanford bunny
range scans. The dataset catalogue and loaders of the datasets issue build on this.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InvalidInputError
from .io import read_points
from .poses import read_pose

__all__ = ["Pair", "SHARED_PAIRS", "load_shared_pair", "random_motion", "displaced", "pose_errors"]


@dataclass(frozen=True)
class Pair:
    """``source`` and ``target`` (N, 3) scans, ``T_target_source`` the ground truth, and the
    dataset's success tolerances (rotation in degrees, translation in scan units)."""

    name: str
    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    rot_tol_deg: float
    trans_tol: float


def _kitti_pose(root: Path, i: int, j: int) -> np.ndarray:
    for line in (root / "derived_gt_T_i_from_j_lidar_semantickitti.txt").read_text().splitlines():
        v = line.split()
        if line.startswith("#") or len(v) != 14:
            continue
        if int(v[0]) == i and int(v[1]) == j:
            t = np.eye(4)
            t[:3, :] = np.array(v[2:], dtype=float).reshape(3, 4)
            return t
    msg = f"no relative pose {i} {j} in {root}"
    raise InvalidInputError(msg)


def load_shared_pair(data: Path, name: str) -> Pair:
    """Pair ``name`` (one of :data:`SHARED_PAIRS`) from the shared data folder ``data``."""
    if name.startswith("kitti"):
        i, j = (int(x) for x in name.split("_")[1:3])
        root = data / "kitti00_patchworkpp"
        return Pair(name, read_points(root / f"{j:06d}.bin"), read_points(root / f"{i:06d}.bin"),
                    _kitti_pose(root, i, j), 5.0, 0.6)
    if name == "hdl":
        root = data / "hdl_lidar_small_gicp"
        return Pair(name, read_points(root / "source.ply"), read_points(root / "target.ply"),
                    read_pose(root / "T_target_source.txt"), 5.0, 0.6)
    if name == "3dmatch_4_0":
        root = data / "3dmatch_redkitchen_teaser"
        return Pair(name, read_points(root / "cloud_bin_4.ply"), read_points(root / "cloud_bin_0.ply"),
                    read_pose(root / "derived_gt_T_0_from_4.txt"), 15.0, 0.3)
    if name == "3dmatch_6_0":
        root = data / "3dmatch_redkitchen_geotransformer_demo"
        return Pair(name, read_points(root / "src.npy"), read_points(root / "ref.npy"),
                    np.load(root / "gt.npy"), 15.0, 0.3)
    if name.startswith("bunny"):
        k = name.split("_")[1]
        root = data / "stanford_bunny_range_scans"
        return Pair(name, read_points(root / f"bun{k}.ply"), read_points(root / "bun000.ply"),
                    read_pose(root / f"derived_gt_T_bun000_from_bun{k}.txt"), 5.0, 0.01)
    msg = f"unknown pair {name!r}; known: {', '.join(SHARED_PAIRS)}"
    raise InvalidInputError(msg)


SHARED_PAIRS = ["kitti_0_1", "kitti_0_5", "hdl", "3dmatch_4_0", "3dmatch_6_0", "bunny_045", "bunny_315"]


def random_motion(rng: np.random.Generator, max_translation: float) -> np.ndarray:
    """A rigid motion with a uniformly random rotation (any angle) and a bounded translation."""
    from .synthetic import random_rotation

    t = np.eye(4)
    t[:3, :3] = random_rotation(rng)
    t[:3, 3] = rng.uniform(-max_translation, max_translation, size=3)
    return t


def displaced(pair: Pair, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The source moved by a random motion D (any rotation, translation up to half the
    source's extent), and the truth for the moved source: ``T_target_source @ inv(D)``."""
    extent = float(np.linalg.norm(pair.source.max(0) - pair.source.min(0)))
    d = random_motion(rng, 0.5 * extent)
    moved = pair.source @ d[:3, :3].T + d[:3, 3]
    return moved, pair.T_target_source @ np.linalg.inv(d)


def pose_errors(t_est: np.ndarray, t_true: np.ndarray,
                original: np.ndarray | None = None) -> tuple[float, float]:
    """Rotation error (degrees) and translation error (scan units) of a 4x4 estimate; a
    non-finite or malformed estimate counts as 180 degrees and an infinite error.

    With ``original``, the truth of the pair before :func:`registration.pairs.displaced` moved
    its source by ``D`` (``t_true = original @ inv(D)``), the estimate is judged in the
    source's own frame, as ``t_est @ D`` against ``original``: the error of the registration,
    not of where ``D`` put the source's origin (by up to half the scan's extent, some 100 m on
    KITTI, where a rotation error of 0.35 deg alone moves a point by the 0.6 m tolerance). The
    rotation error is the same either way.
    """
    t_est = np.asarray(t_est, dtype=np.float64)
    if t_est.shape != (4, 4) or not np.isfinite(t_est).all():
        return 180.0, math.inf
    if original is not None:
        d = np.linalg.solve(np.asarray(t_true, dtype=np.float64), np.asarray(original, dtype=np.float64))
        t_est, t_true = t_est @ d, original
    r = t_est[:3, :3] @ np.asarray(t_true)[:3, :3].T
    c = (float(np.trace(r)) - 1.0) / 2.0
    rot = math.degrees(math.acos(max(-1.0, min(1.0, c))))
    return rot, float(np.linalg.norm(t_est[:3, 3] - np.asarray(t_true)[:3, 3]))
