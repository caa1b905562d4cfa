"""Local optimisation: LO-RANSAC (Chum, Matas and Kittler 2003; LO+ of Lebeda et al. 2012).

Run when a new best model appears: least squares on its inliers, an inner RANSAC drawing
non-minimal samples from the inliers, then iteratively reweighted least squares on the best
inner model with a threshold shrinking from ``threshold_multiplier * t`` down to ``t``.
A candidate replaces the model only if the scorer prefers it on all the data.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from ..settings import Settings
from .sampling import floyd_samples

__all__ = ["LocalOptimizer", "LoRansac", "Evaluation"]

FloatArray = NDArray[np.float64]
# cost (lower is better), inlier count, aux (MLESAC's inlier ratio)
Evaluation = tuple[float, int, float]


class LocalOptimizer(Protocol):
    def run(
        self,
        params: FloatArray,
        current: Evaluation,
        data: FloatArray,
        threshold: float,
        sample_size: int,
        refit: Callable[[FloatArray, FloatArray | None], FloatArray | None],
        evaluate: Callable[[FloatArray], Evaluation],
        residuals: Callable[[FloatArray], FloatArray],
        rng: np.random.Generator,
    ) -> tuple[FloatArray, Evaluation] | None: ...


class LoRansac(Settings):
    inner_iterations: int = Field(10, ge=0)
    sample_multiplier: int = Field(7, ge=1)  # inner samples of min(multiplier * s, |I| / 2) points
    irls_iterations: int = Field(4, ge=0)
    threshold_multiplier: float = Field(3.0, ge=1.0)

    def run(self, params, current, data, threshold, sample_size, refit, evaluate, residuals, rng):  # type: ignore[no-untyped-def]
        best_p, best = params, current
        improved = False

        def consider(p: FloatArray | None) -> None:
            nonlocal best_p, best, improved
            if p is None or not np.isfinite(p).all():
                return
            ev = evaluate(p)
            if ev[0] < best[0]:
                best_p, best, improved = p, ev, True

        inl = np.flatnonzero(residuals(params) <= threshold)
        if inl.size <= sample_size:
            return None
        # np.take and np.compress gather rows 3-4x faster than fancy or boolean indexing
        consider(refit(np.take(data, inl, axis=0), None))
        inner_best_p, inner_best_cost = best_p, best[0]
        size = max(sample_size + 1, min(self.sample_multiplier * sample_size, inl.size // 2))
        for _ in range(self.inner_iterations):
            if size >= inl.size:
                break
            subset = inl[floyd_samples(rng, inl.size, 1, size)[0]]
            p = refit(np.take(data, subset, axis=0), None)
            if p is None or not np.isfinite(p).all():
                continue
            ev = evaluate(p)
            if ev[0] < best[0]:
                best_p, best, improved = p, ev, True
            if ev[0] < inner_best_cost:
                inner_best_p, inner_best_cost = p, ev[0]
        p = inner_best_p
        k = self.irls_iterations
        for j in range(k):
            theta = threshold * (self.threshold_multiplier - (self.threshold_multiplier - 1.0) * j / max(k - 1, 1))
            r = residuals(p)
            sel = r < theta
            if int(sel.sum()) <= sample_size:
                break
            w = (1.0 - (r[sel] / theta) ** 2) ** 2  # Tukey's biweight
            q = refit(np.compress(sel, data, axis=0), w)
            if q is None or not np.isfinite(q).all():
                break
            p = q
            consider(p)
        return (best_p, best) if improved else None
