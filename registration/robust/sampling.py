"""Samplers: which minimal samples the engine draws, in batches, from a seeded generator.

* :class:`UniformSampler` - uniform without replacement (Floyd's algorithm, vectorised).
* :class:`ProsacSampler` - PROSAC (Chum and Matas 2005): progressive sampling from data ordered
  by a quality score, with its own stopping rule (non-randomness and maximality).
* :class:`WeightedSampler` - guided sampling, point ``i`` drawn with probability ~ ``weights[i]``.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from ..errors import InvalidInputError
from ..settings import Settings
from . import _kernels as K
from .stopping import iteration_bound

__all__ = ["Sampler", "SamplerRun", "UniformSampler", "ProsacSampler", "WeightedSampler", "floyd_samples"]

IntArray = NDArray[np.int64]


class SamplerRun(Protocol):
    """The per-run state of a sampler."""

    def draw(self, count: int) -> IntArray:
        """The next ``count`` samples, (count, sample_size) row indices."""
        ...

    def stopping_bound(self, inlier_mask: NDArray[np.bool_], confidence: float) -> float | None:
        """An iteration bound of the sampler's own (PROSAC), or None."""
        ...


class Sampler(Protocol):
    def start(self, n: int, sample_size: int, rng: np.random.Generator) -> SamplerRun: ...


def floyd_samples(rng: np.random.Generator, upper: IntArray | int, count: int, size: int) -> IntArray:
    """``count`` rows of ``size`` distinct integers in ``[0, upper)`` (``upper`` per row or shared).

    Floyd's algorithm, vectorised over rows: exact sampling without replacement.
    """
    if np.ndim(upper) == 0:  # the common case; broadcast_to costs more than the draw itself
        up = np.full(count, upper, dtype=np.int64)
    else:
        up = np.ascontiguousarray(np.broadcast_to(np.asarray(upper, dtype=np.int64), (count,)))
    out = np.empty((count, size), dtype=np.int64)
    K.floyd_from_uniform(rng.random((count, size)), up, out)
    return out


class _UniformRun:
    def __init__(self, n: int, s: int, rng: np.random.Generator) -> None:
        self.n, self.s, self.rng = n, s, rng

    def draw(self, count: int) -> IntArray:
        return floyd_samples(self.rng, self.n, count, self.s)

    def stopping_bound(self, inlier_mask: NDArray[np.bool_], confidence: float) -> float | None:
        return None


class UniformSampler(Settings):
    """Uniform sampling without replacement."""

    def start(self, n: int, sample_size: int, rng: np.random.Generator) -> SamplerRun:
        return _UniformRun(n, sample_size, rng)


class _WeightedRun:
    has_own_bound = True

    def __init__(self, weights: NDArray[np.float64], s: int, rng: np.random.Generator) -> None:
        self.prob = weights / weights.sum()
        self.cdf = np.cumsum(self.prob)
        self.cdf[-1] = 1.0
        self.s, self.rng = s, rng

    def draw(self, count: int) -> IntArray:
        out = np.searchsorted(self.cdf, self.rng.random((count, self.s)), side="right").astype(np.int64)
        while True:  # redraw rows with a repeated index until every row is distinct
            srt = np.sort(out, axis=1)
            dup = (srt[:, 1:] == srt[:, :-1]).any(axis=1)
            if not dup.any():
                return out
            k = int(dup.sum())
            out[dup] = np.searchsorted(self.cdf, self.rng.random((k, self.s)), side="right")

    def stopping_bound(self, inlier_mask: NDArray[np.bool_], confidence: float) -> float | None:
        """The adaptive bound with the probability mass of the inliers under these weights."""
        return iteration_bound(float(self.prob[inlier_mask].sum()), self.s, confidence)


class WeightedSampler(Settings):
    """Guided sampling: each point is drawn with probability proportional to ``weights``.

    Rows within a sample stay distinct. At least ``sample_size`` weights must be positive.
    """

    weights: Any = Field(repr=False)

    def start(self, n: int, sample_size: int, rng: np.random.Generator) -> SamplerRun:
        w = np.asarray(self.weights, dtype=np.float64)
        if w.shape != (n,):
            msg = f"sampler weights must have shape ({n},), got {w.shape}"
            raise InvalidInputError(msg)
        if not np.isfinite(w).all() or (w < 0).any():
            msg = "sampler weights must be finite and non-negative"
            raise InvalidInputError(msg)
        positive = int((w > 0).sum())
        if positive < sample_size:
            msg = f"sampler weights: {positive} positive weights, need at least {sample_size}"
            raise InvalidInputError(msg)
        return _WeightedRun(w, sample_size, rng)


def _prosac_growth(n: int, m: int, t_n: float) -> NDArray[np.float64]:
    """T'_k for k = m..n (index k - m): when the sampling set grows to the first k points."""
    ks = np.arange(m, n + 1, dtype=np.float64)
    # T_k = T_N * C(k, m) / C(N, m), through logs to stay finite.
    log_c = np.array([math.lgamma(k + 1) - math.lgamma(k - m + 1) for k in ks])
    log_cn = math.lgamma(n + 1) - math.lgamma(n - m + 1)
    t = t_n * np.exp(log_c - log_cn)
    growth = np.empty_like(t)
    growth[0] = 1.0
    growth[1:] = 1.0 + np.cumsum(np.ceil(np.maximum(np.diff(t), 0.0)).clip(min=1.0))
    return growth


class _ProsacRun:
    has_own_bound = True

    def __init__(self, n: int, s: int, rng: np.random.Generator, order: IntArray, cfg: ProsacSampler) -> None:
        self.n, self.s, self.rng, self.order, self.cfg = n, s, rng, order, cfg
        self.growth = _prosac_growth(n, s, float(cfg.max_prosac_samples))
        self.t = 0
        self.n_star = n

    def draw(self, count: int) -> IntArray:
        ts = np.arange(self.t + 1, self.t + count + 1, dtype=np.float64)
        self.t += count
        # n_t: the smallest k with T'_k >= t, capped at n*; samples of stage k contain u_k.
        k = np.searchsorted(self.growth, ts, side="left") + self.s
        capped = k > self.n_star
        k = np.minimum(k, self.n_star)
        rows = np.empty((count, self.s), dtype=np.int64)
        head = floyd_samples(self.rng, k - 1, count, self.s - 1)
        rows[:, : self.s - 1] = head
        rows[:, self.s - 1] = k - 1
        if capped.any():  # past the schedule: uniform from the first n* points
            rows[capped] = floyd_samples(self.rng, self.n_star, int(capped.sum()), self.s)
        return self.order[rows]

    def stopping_bound(self, inlier_mask: NDArray[np.bool_], confidence: float) -> float | None:
        """PROSAC's rule: the smallest maximality bound over the non-random prefixes."""
        from scipy.stats import binom

        m = self.s
        sorted_inl = inlier_mask[self.order].astype(np.int64)
        i_n = np.cumsum(sorted_inl)[m - 1 :]
        ns = np.arange(m, self.n + 1)
        # Non-randomness: I_n above the (1 - psi) quantile of Binomial(n - m, beta) + m.
        i_min = binom.ppf(1.0 - self.cfg.psi, ns - m, self.cfg.beta) + m
        ok = i_n >= i_min
        if not ok.any():
            return None
        eps = np.clip(i_n[ok] / ns[ok], 1e-12, 1.0)
        with np.errstate(divide="ignore"):
            p_good = eps**m
            bounds = np.where(
                p_good >= 1.0, 0.0, math.log(1.0 - confidence) / np.log1p(-np.minimum(p_good, 1 - 1e-16))
            )
        best = int(np.argmin(bounds))
        self.n_star = int(ns[ok][best])
        return float(bounds[best])


class ProsacSampler(Settings):
    """PROSAC: samples drawn first from the best-scored points, widening progressively.

    ``quality`` (N,) scores each point (higher is better); the sampler sorts by it. After
    ``max_prosac_samples`` draws it is plain uniform sampling. ``beta`` is the probability that
    a point is an inlier of a wrong model and ``psi`` the non-randomness level.
    """

    quality: Any = Field(repr=False)
    max_prosac_samples: int = Field(200_000, ge=1)
    beta: float = Field(0.05, gt=0, lt=1)
    psi: float = Field(0.05, gt=0, lt=1)

    def start(self, n: int, sample_size: int, rng: np.random.Generator) -> SamplerRun:
        q = np.asarray(self.quality, dtype=np.float64)
        if q.shape != (n,):
            msg = f"PROSAC quality must have shape ({n},), got {q.shape}"
            raise InvalidInputError(msg)
        if not np.isfinite(q).all():
            msg = "PROSAC quality scores must be finite"
            raise InvalidInputError(msg)
        order = np.argsort(-q, kind="stable").astype(np.int64)
        return _ProsacRun(n, sample_size, rng, order, self)
