"""Compile (or load from numba's cache) every kernel once, up front."""

from __future__ import annotations

import time

import numpy as np

from .estimator import ransac
from .models import Line2D, Line3D, Plane, RigidTransform, Sphere
from .stopping import StoppingCriteria

__all__ = ["warmup"]

_done = False


def warmup() -> float:
    """Run every kernel on a tiny problem; returns the seconds it took (compile or cache load).

    Later calls return 0 at once. Kernels are cached on disk (numba ``cache=True``), so only
    the first process after an install pays the compile time.
    """
    global _done
    if _done:
        return 0.0
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    pts = rng.random((64, 3))
    pts[:, 2] *= 0.01
    few = StoppingCriteria(max_iterations=64)
    for scorer in ("ransac", "msac", "mlesac", "lmeds"):
        for verifier in ((None,) if scorer == "lmeds" else (None, "sprt", "tdd")):
            ransac(pts, Plane(), None if scorer == "lmeds" else 0.05, scorer=scorer, verifier=verifier,
                   stopping=few, seed=0, min_inliers=1)
    ransac(pts[:, :2], Line2D(), 0.1, stopping=few, seed=0, min_inliers=1)
    ransac(pts, Line3D(), 0.1, stopping=few, seed=0, min_inliers=1)
    ransac(rng.random((64, 3)), Sphere(), 0.1, stopping=few, seed=0, min_inliers=1)
    src = rng.random((64, 3))
    ransac(np.hstack([src, src + 1.0]), RigidTransform(edge_ratio=0.9), 0.1, verifier="sprt",
           stopping=few, seed=0, min_inliers=1)
    from ..global_registration import pose_hypotheses
    from ..matching import Correspondences
    from ..preprocess import voxel_downsample

    voxel_downsample(src, 0.5)
    idx = np.arange(64, dtype=np.int64)
    pose_hypotheses(src, src + 1.0, Correspondences(idx, idx, np.zeros(64), np.zeros(64)), 0.1, separation=0.1,
                    count=2, samples=64, seed=0)
    _done = True
    return time.perf_counter() - t0
