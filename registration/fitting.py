"""One-call robust fits: planes, lines, spheres and rigid transforms from correspondences.

Each function validates its input, picks the engine's policies from a few names and returns a
:class:`~registration.robust.RansacResult`.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidInputError
from .robust import (
    Line2D,
    Line3D,
    Model,
    Plane,
    ProsacSampler,
    RansacResult,
    RigidTransform,
    Sphere,
    StoppingCriteria,
    UniformSampler,
    WeightedSampler,
    sequential_ransac,
)
from .robust.estimator import run_prepared
from .robust.models import validate_points

__all__ = ["fit_plane", "fit_planes", "fit_line", "fit_sphere", "estimate_rigid_transform"]

Method = Literal["ransac", "msac", "mlesac", "lmeds"]
SamplerName = Literal["uniform", "prosac", "weighted"]
VerifierName = Literal["auto", "sprt", "tdd", "none"]
Seed = int | np.random.Generator | None

# SPRT pays for itself once a hypothesis would otherwise read this many points.
_SPRT_MIN_POINTS = 1000


def _options(
    n: int,
    *,
    method: str,
    sampler: str,
    verifier: str,
    quality: Any,
    weights: Any,
    confidence: float,
    max_iterations: int,
    min_iterations: int,
    stop_inliers: int | None,
    time_budget: float | None,
    local_optimization: bool,
) -> dict[str, Any]:
    if sampler == "uniform":
        if quality is not None or weights is not None:
            msg = "quality applies to sampler='prosac' and weights to sampler='weighted'"
            raise InvalidInputError(msg)
        smp: Any = UniformSampler()
    elif sampler == "prosac":
        if quality is None:
            msg = "sampler='prosac' needs quality scores (one per point, higher is better)"
            raise InvalidInputError(msg)
        smp = ProsacSampler(quality=quality)
    elif sampler == "weighted":
        if weights is None:
            msg = "sampler='weighted' needs weights (one per point)"
            raise InvalidInputError(msg)
        smp = WeightedSampler(weights=weights)
    else:
        msg = f"unknown sampler {sampler!r}; choose uniform, prosac or weighted"
        raise InvalidInputError(msg)
    if verifier == "auto":
        verifier = "sprt" if method != "lmeds" and n >= _SPRT_MIN_POINTS else "none"
    elif verifier not in ("sprt", "tdd", "none"):
        msg = f"unknown verifier {verifier!r}; choose auto, sprt, tdd or none"
        raise InvalidInputError(msg)
    return {
        "scorer": method,
        "sampler": smp,
        "verifier": None if verifier == "none" else verifier,
        "local_optimizer": local_optimization,
        "stopping": StoppingCriteria(
            confidence=confidence,
            max_iterations=max_iterations,
            min_iterations=min_iterations,
            stop_inliers=stop_inliers,
            time_budget=time_budget,
        ),
    }


def _fit(model: Model, points: Any, threshold: float | None, seed: Seed, **kw: Any) -> RansacResult:
    arr = model.prepare(points)
    return run_prepared(arr, model, threshold, seed=seed, **_options(arr.shape[0], **kw))


def fit_plane(
    points: Any,
    threshold: float | None,
    *,
    method: Method = "msac",
    confidence: float = 0.999,
    max_iterations: int = 100_000,
    min_iterations: int = 0,
    stop_inliers: int | None = None,
    time_budget: float | None = None,
    sampler: SamplerName = "uniform",
    quality: Any = None,
    weights: Any = None,
    verifier: VerifierName = "auto",
    local_optimization: bool = True,
    seed: Seed = None,
) -> RansacResult:
    """Fit a plane to (N, 3) ``points``.

    ``result.model`` is ``(a, b, c, d)`` with a unit normal, ``a x + b y + c z + d = 0``, refit by
    least squares on the inliers; ``result.inliers`` index ``points``. ``threshold`` is the
    largest point-plane distance of an inlier (None only with ``method="lmeds"``).
    ``verifier="auto"`` uses SPRT from 1,000 points on.
    """
    return _fit(Plane(), points, threshold, seed, method=method, confidence=confidence,
                max_iterations=max_iterations, min_iterations=min_iterations, stop_inliers=stop_inliers,
                time_budget=time_budget, sampler=sampler, quality=quality, weights=weights,
                verifier=verifier, local_optimization=local_optimization)


def fit_line(
    points: Any,
    threshold: float | None,
    *,
    method: Method = "msac",
    confidence: float = 0.999,
    max_iterations: int = 100_000,
    min_iterations: int = 0,
    stop_inliers: int | None = None,
    time_budget: float | None = None,
    sampler: SamplerName = "uniform",
    quality: Any = None,
    weights: Any = None,
    verifier: VerifierName = "auto",
    local_optimization: bool = True,
    seed: Seed = None,
) -> RansacResult:
    """Fit a line to (N, 2) or (N, 3) ``points``: ``result.model = (point, unit direction)``."""
    arr = validate_points(points, (2, 3))
    model: Model = Line2D() if arr.shape[1] == 2 else Line3D()
    return _fit(model, arr, threshold, seed, method=method, confidence=confidence,
                max_iterations=max_iterations, min_iterations=min_iterations, stop_inliers=stop_inliers,
                time_budget=time_budget, sampler=sampler, quality=quality, weights=weights,
                verifier=verifier, local_optimization=local_optimization)


def fit_sphere(
    points: Any,
    threshold: float | None,
    *,
    method: Method = "msac",
    confidence: float = 0.999,
    max_iterations: int = 100_000,
    min_iterations: int = 0,
    stop_inliers: int | None = None,
    time_budget: float | None = None,
    sampler: SamplerName = "uniform",
    quality: Any = None,
    weights: Any = None,
    verifier: VerifierName = "auto",
    local_optimization: bool = True,
    seed: Seed = None,
) -> RansacResult:
    """Fit a sphere to (N, 3) ``points``: ``result.model = (cx, cy, cz, radius)``."""
    return _fit(Sphere(), points, threshold, seed, method=method, confidence=confidence,
                max_iterations=max_iterations, min_iterations=min_iterations, stop_inliers=stop_inliers,
                time_budget=time_budget, sampler=sampler, quality=quality, weights=weights,
                verifier=verifier, local_optimization=local_optimization)


def fit_planes(
    points: Any,
    threshold: float,
    *,
    min_support: int,
    max_planes: int = 10,
    method: Method = "msac",
    confidence: float = 0.999,
    max_iterations: int = 100_000,
    seed: Seed = None,
) -> list[RansacResult]:
    """All planes with at least ``min_support`` inliers, largest first (sequential RANSAC)."""
    arr = Plane().prepare(points)
    opts = _options(arr.shape[0], method=method, sampler="uniform", verifier="auto", quality=None,
                    weights=None, confidence=confidence, max_iterations=max_iterations, min_iterations=0,
                    stop_inliers=None, time_budget=None, local_optimization=True)
    return sequential_ransac(arr, Plane(), threshold, min_support=min_support, max_models=max_planes,
                             seed=seed, **opts)


def estimate_rigid_transform(
    source_points: Any,
    target_points: Any,
    threshold: float,
    *,
    method: Method = "msac",
    confidence: float = 0.999,
    max_iterations: int = 100_000,
    min_iterations: int = 0,
    stop_inliers: int | None = None,
    time_budget: float | None = None,
    edge_length_ratio: float = 0.9,
    sampler: SamplerName = "uniform",
    quality: Any = None,
    weights: Any = None,
    verifier: VerifierName = "auto",
    local_optimization: bool = True,
    seed: Seed = None,
) -> RansacResult:
    """Rigid ``T_target_source`` from correspondences: row ``i`` of (N, 3) ``source_points``
    corresponds to row ``i`` of (N, 3) ``target_points``.

    ``result.transformation`` (4x4) maps source points into the target frame; an inlier is a
    correspondence with ``|R s + t - t_target| <= threshold``. ``edge_length_ratio`` (0 to
    disable) rejects samples whose pairwise lengths disagree between the scans before fitting.
    ``quality`` scores correspondences for PROSAC, ``weights`` for guided sampling.
    """
    src = validate_points(source_points, (3,), "source_points")
    tgt = validate_points(target_points, (3,), "target_points")
    if src.shape[0] != tgt.shape[0]:
        msg = f"source_points and target_points must have the same length, got {src.shape[0]} and {tgt.shape[0]}"
        raise InvalidInputError(msg)
    data: NDArray[np.float64] = np.hstack([src, tgt])
    return _fit(RigidTransform(edge_ratio=edge_length_ratio), data, threshold, seed, method=method,
                confidence=confidence, max_iterations=max_iterations, min_iterations=min_iterations,
                stop_inliers=stop_inliers, time_budget=time_budget, sampler=sampler, quality=quality,
                weights=weights, verifier=verifier, local_optimization=local_optimization)
