"""Global estimation: the rigid transform from putative correspondences, from any starting pose.

Correspondence RANSAC on the engine's :class:`~registration.robust.RigidTransform` model, with
what rigid motion allows:

* the pairwise edge-length test on every sample before a model is fitted (a rigid motion
  keeps distances), and
* :class:`CompatibilitySampler`, which samples from the compatibility graph of the
  correspondences (two correspondences are compatible when the distance between their
  source points matches the distance between their target points, in the spirit of SC2-PCR
  and max-clique methods). All three correspondences of a sample are pairwise compatible and
  the first is drawn with probability growing with its degree, so inlier ratios of 1 % and
  below stay solvable where uniform sampling would need millions of samples. Its nodes
  (:func:`graph_candidates`) are chosen by their compatibility with a random probe of the
  correspondences as well as by feature quality.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
from numba import njit, prange
from numpy.typing import NDArray
from pydantic import Field

from .errors import InvalidInputError, NoConsensusError
from .robust import RansacResult, RigidTransform, StoppingCriteria, StopReason, UniformSampler, as_generator
from .robust.estimator import run_prepared
from .robust.models import validate_points
from .robust.sampling import ProsacSampler
from .settings import Settings
from .matching import Correspondences

__all__ = ["CompatibilitySampler", "compatibility_graph", "estimate_global_transform", "graph_candidates",
           "pose_hypotheses"]

log = logging.getLogger(__name__)

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]


@njit(cache=True, fastmath=True, inline="always")
def _keeps_length(u0, u1, u2, v0, v1, v2, tol2, tol4):  # pragma: no cover - compiled
    """Whether source offset ``u`` and target offset ``v`` of two correspondences keep their
    length, ``| |u| - |v| | <= tol``, without a square root, so that loops over it vectorise.
    With ``A = |u|^2`` and ``B = |v|^2`` the test is ``A + B - tol^2 <= 2 sqrt(AB)``: true when
    the left side is at most 0, else equivalent to its square, ``(A - B)^2 + tol^4 <= 2 tol^2 (A + B)``."""
    a = u0 * u0 + u1 * u1 + u2 * u2
    b = v0 * v0 + v1 * v1 + v2 * v2
    s = a + b
    d = a - b
    return (s <= tol2) | (d * d + tol4 <= 2.0 * tol2 * s)


@njit(cache=True, fastmath=True)
def _compatible_row(sx, sy, sz, tx, ty, tz, i, tol2, tol4, row):  # pragma: no cover - compiled
    """``row[j]``: whether correspondences i and j keep their length (:func:`_keeps_length`)."""
    a0, a1, a2, b0, b1, b2 = sx[i], sy[i], sz[i], tx[i], ty[i], tz[i]
    for j in range(sx.shape[0]):
        row[j] = _keeps_length(sx[j] - a0, sy[j] - a1, sz[j] - a2, tx[j] - b0, ty[j] - b1, tz[j] - b2, tol2, tol4)
    row[i] = False


@njit(cache=True, parallel=True)
def _compatibility(src, tgt, tol):  # pragma: no cover - compiled
    """The symmetric (M, M) boolean compatibility matrix and its CSR form (indptr, int32
    indices): full rows (twice the pair tests of a triangle, but each row vectorises), one
    thread per row, then the neighbour lists by branch-free compaction into an array of the
    exact size, again one thread per row. The result does not depend on the threads."""
    m = src.shape[0]
    dense = np.empty((m, m), dtype=np.bool_)
    sx, sy, sz = src[:, 0].copy(), src[:, 1].copy(), src[:, 2].copy()
    tx, ty, tz = tgt[:, 0].copy(), tgt[:, 1].copy(), tgt[:, 2].copy()
    tol2 = tol * tol
    tol4 = tol2 * tol2
    degree = np.empty(m, dtype=np.int64)
    for i in prange(m):
        row = dense[i]
        _compatible_row(sx, sy, sz, tx, ty, tz, i, tol2, tol4, row)
        degree[i] = np.count_nonzero(row)
    indptr = np.zeros(m + 1, dtype=np.int64)
    for i in range(m):
        indptr[i + 1] = indptr[i] + degree[i]
    indices = np.empty(indptr[m], dtype=np.int32)
    for i in prange(m):
        row = dense[i]
        pos = indptr[i]
        end = indptr[i + 1]
        for j in range(m):
            if pos == end:  # past its last neighbour a write would land in the next row's slots
                break
            indices[pos] = j
            pos += row[j]
    return dense, indptr, indices


def _end_points(src: FloatArray, tgt: FloatArray,
                correspondences: Correspondences) -> tuple[FloatArray, FloatArray]:
    """The (M, 3) source and target points of the correspondences (at least one), which must
    index the clouds."""
    if correspondences.source_idx.max() >= src.shape[0] or correspondences.target_idx.max() >= tgt.shape[0]:
        msg = f"correspondences index past the clouds ({src.shape[0]} source, {tgt.shape[0]} target points)"
        raise InvalidInputError(msg)
    return (np.take(src, correspondences.source_idx, axis=0),  # 3x faster than fancy indexing
            np.take(tgt, correspondences.target_idx, axis=0))


def compatibility_graph(source_points: Any, target_points: Any, tolerance: float) -> tuple[IntArray, IntArray]:
    """The compatibility graph of correspondences ``source_points[i] <-> target_points[i]``.

    ``i`` and ``j`` are compatible when ``| |s_i - s_j| - |t_i - t_j| | <= tolerance``. Returns
    the graph in CSR form: ``indptr`` (M + 1,) and ``indices`` (neighbours of ``i`` are
    ``indices[indptr[i]:indptr[i + 1]]``, ascending). Costs O(M^2) time and memory (M^2 bytes while it is built).
    """
    src = validate_points(source_points, (3,), "source_points")
    tgt = validate_points(target_points, (3,), "target_points")
    if src.shape[0] != tgt.shape[0]:
        msg = f"source_points and target_points differ in length: {src.shape[0]} and {tgt.shape[0]}"
        raise InvalidInputError(msg)
    if not math.isfinite(tolerance) or tolerance <= 0:
        msg = f"tolerance must be positive and finite, got {tolerance}"
        raise InvalidInputError(msg)
    # a dense matrix first (M^2 bytes: 2 MB for the default 1,500)
    _, indptr, indices = _graph(src, tgt, float(tolerance))
    return indptr, indices.astype(np.int64)


@njit(cache=True, fastmath=True, parallel=True)
def _compatible_counts(src, tgt, probe, tol):  # pragma: no cover - compiled
    """For each of the (M, 3) correspondences, how many of the ``probe`` correspondences
    (indices) it is compatible with (itself included when probed); one thread per row."""
    k = probe.shape[0]
    px, py, pz = src[probe, 0].copy(), src[probe, 1].copy(), src[probe, 2].copy()
    qx, qy, qz = tgt[probe, 0].copy(), tgt[probe, 1].copy(), tgt[probe, 2].copy()
    out = np.zeros(src.shape[0], dtype=np.int64)
    tol2 = tol * tol
    tol4 = tol2 * tol2
    for i in prange(src.shape[0]):
        a0, a1, a2, b0, b1, b2 = src[i, 0], src[i, 1], src[i, 2], tgt[i, 0], tgt[i, 1], tgt[i, 2]
        count = 0
        for j in range(k):
            if _keeps_length(px[j] - a0, py[j] - a1, pz[j] - a2, qx[j] - b0, qy[j] - b1, qz[j] - b2, tol2, tol4):
                count += 1
        out[i] = count
    return out


def graph_candidates(source_points: FloatArray, target_points: FloatArray, quality: Any, tolerance: float,
                     size: int, rng: np.random.Generator, probes: int = 500,
                     by_quality_share: float = 0.5) -> IntArray:
    """The ``size`` correspondences (sorted indices) that form the compatibility graph: the
    most compatible with ``probes`` correspondences drawn at random (an estimate of each one's
    degree in the full graph, at ``probes / M`` of its cost; ties broken by ``quality``), and,
    for ``by_quality_share`` of them, the best by ``quality`` among the rest.

    Inliers are compatible with every inlier drawn and outliers only by chance, so the degree
    estimate ranks inliers first where feature quality cannot: on the 3DMatch pairs and their
    crops the 1,500 most compatible held 2-10x the inliers of the 1,500 best by FPFH quality
    (192 of 212 against 21 on one), on a 30 % KITTI crop all of them. On simulated streets,
    whose ground-plane matches are compatible with many others, the degree alone (1,000 nodes)
    gave 40 of 60 trusted right poses where quality alone had given 42; half of each (1,500
    nodes) gave 41, and all three 50 % 3DMatch crops where quality alone gave one."""
    src = validate_points(source_points, (3,), "source_points")
    tgt = validate_points(target_points, (3,), "target_points")
    m = src.shape[0]
    q = np.asarray(quality, dtype=np.float64)
    if tgt.shape[0] != m or q.shape != (m,):
        msg = f"graph_candidates needs {m} target points and qualities, got {tgt.shape[0]} and {q.shape}"
        raise InvalidInputError(msg)
    if not np.isfinite(q).all():
        msg = f"graph_candidates needs finite qualities, got {int((~np.isfinite(q)).sum())} NaN or inf of {m}"
        raise InvalidInputError(msg)
    if not (math.isfinite(tolerance) and tolerance > 0) or size < 1 or probes < 1 or not 0.0 <= by_quality_share <= 1.0:
        msg = (f"graph_candidates needs tolerance > 0, size >= 1, probes >= 1 and by_quality_share in "
               f"[0, 1], got {tolerance}, {size}, {probes} and {by_quality_share}")
        raise InvalidInputError(msg)
    if m <= size:
        return np.arange(m, dtype=np.int64)
    probe = np.sort(rng.choice(m, size=min(probes, m), replace=False)).astype(np.int64)
    counts = _compatible_counts(src, tgt, probe, float(tolerance))
    keep = np.zeros(m, dtype=bool)
    by_degree = size if by_quality_share <= 0.0 else size - int(round(by_quality_share * size))
    keep[_best(np.arange(m), (counts, q), by_degree)] = True
    rest = np.flatnonzero(~keep)
    keep[_best(rest, (q[rest],), size - int(keep.sum()))] = True
    return np.flatnonzero(keep).astype(np.int64)


def _best(rows: IntArray, keys: tuple[NDArray[Any], ...], k: int) -> IntArray:
    """The ``k`` of ``rows`` first in the order of ``keys`` (each aligned with ``rows``, larger
    first, the first key deciding), ties after the last key in the order of ``rows``: the
    first ``k`` of a stable lexicographic sort, without the sort (the k-th value of each key
    by partition; 1.5 ms less than ``np.lexsort`` on 8,000 rows)."""
    chosen = []
    level = 0
    while 0 < k < rows.size and level < len(keys):
        key = keys[level]
        kth = np.partition(key, key.size - k)[key.size - k]
        above = key > kth
        chosen.append(rows[above])
        k -= int(above.sum())
        tied = key == kth
        rows = rows[tied]
        keys = tuple(x[tied] for x in keys)
        level += 1
    chosen.append(rows[: max(k, 0)])
    return np.concatenate(chosen)


def _graph(src: FloatArray, tgt: FloatArray, tolerance: float) -> tuple[NDArray[np.bool_], IntArray, NDArray[np.int32]]:
    """The dense compatibility matrix and its CSR form, int32 indices (validated input)."""
    out: tuple[NDArray[np.bool_], IntArray, NDArray[np.int32]] = _compatibility(
        np.ascontiguousarray(src), np.ascontiguousarray(tgt), float(tolerance))
    return out


@njit(cache=True)
def _draw_compatible(cdf, indptr, indices, adjacent, seed, tries, out):  # pragma: no cover - compiled
    """Samples (seed, two of its neighbours compatible with each other), from numba's generator
    seeded with ``seed`` (one serial stream: the same draws for the same seed).

    ``adjacent`` is the dense (M, M) compatibility matrix (one lookup per try). A row that finds
    no compatible triple in ``tries`` attempts keeps its last attempt (which the edge-length test
    then rejects cheaply).
    """
    np.random.seed(seed)
    b = out.shape[0]
    m = cdf.shape[0]
    for h in range(b):
        for _ in range(tries):
            i = np.searchsorted(cdf, np.random.random(), side="right")
            if i >= m:
                i = m - 1
            d = indptr[i + 1] - indptr[i]
            if d < 2:
                continue
            p = min(np.int64(np.random.random() * d), d - 1)
            q = min(np.int64(np.random.random() * (d - 1)), d - 2)
            if q >= p:
                q += 1
            j = indices[indptr[i] + p]
            k = indices[indptr[i] + q]
            out[h, 0] = i
            out[h, 1] = j
            out[h, 2] = k
            if adjacent[j, k]:
                break


@njit(cache=True, parallel=True)
def _all_inlier_probability(prob, indptr, indices, inlier):  # pragma: no cover - compiled
    """P(a drawn sample is all inliers) ~ sum over inlier seeds of P(seed) * P(2 inlier neighbours).

    The terms are computed one seed per thread and summed in seed order, so the result does not
    depend on the threads."""
    m = prob.shape[0]
    term = np.zeros(m)
    for i in prange(m):
        if not inlier[i] or prob[i] == 0.0:
            continue
        d = indptr[i + 1] - indptr[i]
        if d < 2:
            continue
        a = 0
        for e in range(indptr[i], indptr[i + 1]):
            a += inlier[indices[e]]
        term[i] = prob[i] * (a / d) * ((a - 1) / (d - 1))
    total = 0.0
    for i in range(m):
        total += term[i]
    return total


_MIN_SEEN = 8  # all-inlier draws seen before their share is trusted over the analytic estimate


class _CompatibilityRun:
    """The graph sampler's state in one run. Its odds of an all-inlier sample (for the stopping
    bound) are the larger of two estimates, each with respect to the best model's inliers:

    * analytic: sum over inlier seeds of P(seed) * P(two inlier neighbours), which ignores that
      a draw retries until its two neighbours are compatible with each other, and so
      underestimates the odds (2-3x on a 3DMatch crop, once thousands of draws were seen);
    * empirical: the share of the draws so far that were all inliers, lowered by 1.65 of its
      standard deviations (about a one-sided 95 % bound), once ``_MIN_SEEN`` such draws exist.
    """

    has_own_bound = True
    bound_each_batch = True  # the empirical share changes with every batch, not only with the best

    def __init__(self, prob: FloatArray, adjacent: NDArray[np.bool_], indptr: IntArray, indices: NDArray[np.int32],
                 rng: np.random.Generator, tries: int, members: IntArray) -> None:
        self.prob, self.indptr, self.indices, self.rng, self.tries = prob, indptr, indices, rng, tries
        self.adjacent = adjacent
        self.members = members  # graph node -> row of the data
        self.cdf = np.cumsum(prob)
        self.cdf[-1] = 1.0
        self.drawn: list[IntArray] = []  # every draw so far, as rows of the data

    def draw(self, count: int) -> IntArray:
        out = np.zeros((count, 3), dtype=np.int64)  # a row left unset is degenerate, never garbage
        _draw_compatible(self.cdf, self.indptr, self.indices, self.adjacent, int(self.rng.integers(2**31)),
                         self.tries, out)
        rows = self.members[out]
        self.drawn.append(rows)
        return rows

    def stopping_bound(self, inlier_mask: NDArray[np.bool_], confidence: float) -> float | None:
        from .robust import iteration_bound

        p = _all_inlier_probability(self.prob, self.indptr, self.indices, inlier_mask[self.members])
        if self.drawn:
            rows = np.concatenate(self.drawn) if len(self.drawn) > 1 else self.drawn[0]
            self.drawn = [rows]
            seen = int(inlier_mask[rows].all(axis=1).sum())
            if seen >= _MIN_SEEN:
                p = max(p, (seen - 1.65 * math.sqrt(seen)) / rows.shape[0])
        return iteration_bound(min(p, 1.0) ** (1.0 / 3.0), 3, confidence)


class CompatibilitySampler(Settings):
    """Samples triples of pairwise-compatible correspondences, seeds weighted by degree.

    ``source_points`` and ``target_points`` (M, 3) are the correspondences' end points;
    ``tolerance`` the length difference two compatible pairs may have (about twice the inlier
    threshold, as the noise of both ends adds up). Seeds are drawn with probability
    proportional to ``degree ** degree_power``. ``candidates`` (indices into the M rows)
    restricts the graph, which costs O(len(candidates)^2), to those rows (e.g. those of
    :func:`graph_candidates`); hypotheses are still scored on all M. Its stopping bound uses the
    probability that its own draws are all inliers, estimated on the best model's inliers.
    """

    source_points: Any = Field(repr=False)
    target_points: Any = Field(repr=False)
    tolerance: float = Field(gt=0)
    degree_power: float = Field(2.0, ge=0)
    tries: int = Field(8, ge=1)
    candidates: Any = Field(None, repr=False)

    def start(self, n: int, sample_size: int, rng: np.random.Generator) -> _CompatibilityRun:
        if sample_size != 3:
            msg = f"CompatibilitySampler draws 3 correspondences, the model needs {sample_size}"
            raise InvalidInputError(msg)
        src = validate_points(self.source_points, (3,), "source_points")
        tgt = validate_points(self.target_points, (3,), "target_points")
        if src.shape[0] != n:
            msg = f"CompatibilitySampler holds {src.shape[0]} correspondences, the data {n}"
            raise InvalidInputError(msg)
        members = np.arange(n, dtype=np.int64) if self.candidates is None else np.asarray(self.candidates, np.int64)
        if members.ndim != 1 or members.size < 3 or members.min() < 0 or members.max() >= n:
            msg = f"candidates must be at least 3 indices in [0, {n}), got {members.size}"
            raise InvalidInputError(msg)
        if not math.isfinite(self.tolerance):
            msg = f"tolerance must be positive and finite, got {self.tolerance}"
            raise InvalidInputError(msg)
        adjacent, indptr, indices = _graph(np.take(src, members, axis=0), np.take(tgt, members, axis=0),
                                          float(self.tolerance))
        deg = np.diff(indptr).astype(np.float64)
        w = np.where(deg >= 2, deg, 0.0) ** self.degree_power
        if w.sum() <= 0:
            msg = f"no correspondence is compatible with two others (tolerance {self.tolerance}): no rigid sample exists"
            raise InvalidInputError(msg)
        log.debug("compatibility graph: %d nodes, %d edges, max degree %d", members.size, indices.size, deg.max())
        return _CompatibilityRun(w / w.sum(), adjacent, indptr, indices, rng, self.tries, members)


def estimate_global_transform(
    source_points: Any,
    target_points: Any,
    correspondences: Correspondences,
    threshold: float,
    *,
    sampler: str = "auto",
    edge_length_ratio: float = 0.9,
    confidence: float = 0.999,
    max_iterations: int = 100_000,
    time_budget: float | None = None,
    graph_size: int = 2500,
    uniform_iterations: int = 20_000,
    seed: int | np.random.Generator | None = None,
) -> RansacResult:
    """Rigid ``T_target_source`` from feature correspondences by correspondence RANSAC.

    ``source_points`` (N, 3) and ``target_points`` (M, 3) are the clouds the correspondences
    index; an inlier is a correspondence with ``|R s + t - t_target| <= threshold``. ``sampler``:

    * ``"auto"`` (default): uniform sampling with the edge-length test and SPRT for at most
      ``uniform_iterations`` samples; if that does not reach the confidence bound (a low
      inlier ratio), the compatibility-guided sampler takes over;
    * ``"compatibility"``: sampling from the compatibility graph of ``graph_size``
      correspondences (:func:`graph_candidates`: the most compatible with a random probe of
      them, and the best by quality);
    * ``"prosac"`` (ordered by quality) or ``"uniform"``.

    The result's ``inliers`` index ``correspondences``.
    """
    src = validate_points(source_points, (3,), "source_points")
    tgt = validate_points(target_points, (3,), "target_points")
    m = len(correspondences)
    if m < 3:
        msg = f"global registration needs at least 3 correspondences, got {m}"
        raise InvalidInputError(msg)
    cs, ct = _end_points(src, tgt, correspondences)
    if sampler not in ("auto", "compatibility", "prosac", "uniform"):
        msg = f"unknown sampler {sampler!r}; choose auto, compatibility, prosac or uniform"
        raise InvalidInputError(msg)
    rng = as_generator(seed)
    model = RigidTransform(edge_ratio=edge_length_ratio)
    arr = model.prepare(np.hstack([cs, ct]))

    def run(smp: Any, iterations: int) -> RansacResult:
        stopping = StoppingCriteria(confidence=confidence, max_iterations=iterations, time_budget=time_budget)
        return run_prepared(arr, model, threshold, scorer="msac", sampler=smp, verifier="sprt",
                            stopping=stopping, seed=rng)

    first: RansacResult | None = None
    if sampler == "uniform":
        return run(UniformSampler(), max_iterations)
    if sampler == "auto":
        try:
            first = run(UniformSampler(), min(uniform_iterations, max_iterations))
        except NoConsensusError:  # nothing found yet: the graph sampler's turn
            first = None
        if first is not None and first.stop_reason is StopReason.CONFIDENCE:
            return first
    if sampler == "prosac":
        return run(ProsacSampler(quality=correspondences.quality), max_iterations)
    best = graph_candidates(cs, ct, correspondences.quality, 2.0 * threshold, graph_size, rng)
    graph = CompatibilitySampler(source_points=cs, target_points=ct, tolerance=2.0 * threshold, candidates=best)
    try:
        second = run(graph, max_iterations)
    except (InvalidInputError, NoConsensusError):  # no compatible triple / no consensus in the graph
        if first is not None:
            return first
        raise
    if first is not None and first.score < second.score:
        return first
    return second


_CHUNK = 50_000  # samples fitted at once by pose_hypotheses


@njit(cache=True, fastmath=True, parallel=True)
def _inlier_counts(rot, trans, src, tgt, thr2):  # pragma: no cover - compiled
    """For each of the (B, 3, 3) rotations and (B, 3) translations, how many correspondences
    ``src[k] <-> tgt[k]`` it maps within ``sqrt(thr2)``; one thread per pose."""
    b = rot.shape[0]
    out = np.zeros(b, dtype=np.int64)
    for h in prange(b):
        r = rot[h]
        t0, t1, t2 = trans[h, 0], trans[h, 1], trans[h, 2]
        count = 0
        for k in range(src.shape[0]):
            x, y, z = src[k, 0], src[k, 1], src[k, 2]
            d0 = r[0, 0] * x + r[0, 1] * y + r[0, 2] * z + t0 - tgt[k, 0]
            d1 = r[1, 0] * x + r[1, 1] * y + r[1, 2] * z + t1 - tgt[k, 1]
            d2 = r[2, 0] * x + r[2, 1] * y + r[2, 2] * z + t2 - tgt[k, 2]
            if d0 * d0 + d1 * d1 + d2 * d2 <= thr2:
                count += 1
        out[h] = count
    return out


def _kabsch(src: FloatArray, tgt: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Least-squares rotations (B, 3, 3) and translations (B, 3) mapping each (B, K, 3) ``src``
    onto ``tgt`` (Kabsch, reflections excluded)."""
    cs, ct = src.mean(axis=1, keepdims=True), tgt.mean(axis=1, keepdims=True)
    h = np.einsum("bki,bkj->bij", src - cs, tgt - ct)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.einsum("bij,bjk->bik", u, vt)))
    d[d == 0] = 1.0
    vt[:, 2, :] *= d[:, None]
    rot = np.einsum("bji,bkj->bik", vt, u)  # V diag(1, 1, d) U^T
    trans = ct[:, 0] - np.einsum("bij,bj->bi", rot, cs[:, 0])
    return rot, trans


def pose_hypotheses(source_points: Any, target_points: Any, correspondences: Correspondences,
                    threshold: float, *, separation: float, count: int = 32, samples: int = 20_000,
                    graph_size: int = 1500, min_rotation_deg: float = 10.0,
                    seed: int | np.random.Generator | None = None) -> list[tuple[FloatArray, int]]:
    """Up to ``count`` distinct poses the correspondences support, most inliers first: the
    local maxima of the inlier count, where :func:`estimate_global_transform` returns only the
    highest. For scenes whose right pose is not the best supported one (a 30 % crop of an indoor
    fragment: the floor on the floor, turned, gathers more matches than the right pose).

    ``samples`` triples are drawn from the compatibility graph of ``graph_size``
    correspondences as :class:`CompatibilitySampler` draws them and fitted; by their inlier count
    (within ``threshold``), each is refitted twice to its inliers unless a pose already kept is
    within ``min_rotation_deg`` and ``separation`` (scan units) of it, and kept when it still
    differs from all of them (at most ``8 * count`` refits). Returns ``(4x4 T_target_source,
    inliers)`` pairs; fewer than 3 correspondences, or no compatible triple among them, give an
    empty list. Memory: about 130 bytes per sample beyond the graph's, the fits in chunks."""
    src = validate_points(source_points, (3,), "source_points")
    tgt = validate_points(target_points, (3,), "target_points")
    m = len(correspondences)
    if not (math.isfinite(threshold) and threshold > 0 and math.isfinite(separation) and separation > 0):
        msg = f"pose_hypotheses needs threshold and separation > 0, got {threshold} and {separation}"
        raise InvalidInputError(msg)
    whole = all(isinstance(v, (int, np.integer)) for v in (count, samples, graph_size))
    if not whole or count < 1 or samples < 1 or graph_size < 3:
        msg = (f"pose_hypotheses needs integers count >= 1, samples >= 1 and graph_size >= 3, got {count}, "
               f"{samples} and {graph_size}")
        raise InvalidInputError(msg)
    if not (math.isfinite(min_rotation_deg) and 0.0 <= min_rotation_deg <= 180.0):
        msg = f"pose_hypotheses needs min_rotation_deg in [0, 180], got {min_rotation_deg}"
        raise InvalidInputError(msg)
    if m < 3:
        return []
    cs, ct = _end_points(src, tgt, correspondences)
    rng = as_generator(seed)
    tol = 2.0 * threshold
    members = graph_candidates(cs, ct, correspondences.quality, tol, graph_size, rng)
    try:  # the draws of the graph sampler, without a RANSAC around them
        graph = CompatibilitySampler(source_points=cs, target_points=ct, tolerance=tol,
                                     candidates=members).start(m, 3, rng)
    except InvalidInputError:  # no correspondence is compatible with two others
        return []
    thr2 = float(threshold) ** 2
    rot = np.empty((samples, 3, 3))
    trans = np.empty((samples, 3))
    counts = np.empty(samples, dtype=np.int64)
    for a in range(0, samples, _CHUNK):  # the (chunk, 3, 3) temporaries of the fits: 40 MB a chunk
        rows = graph.draw(min(_CHUNK, samples - a))
        r, t = _kabsch(cs[rows], ct[rows])
        rot[a:a + len(rows)], trans[a:a + len(rows)] = r, t
        counts[a:a + len(rows)] = _inlier_counts(r, t, cs, ct, thr2)
    cos_min = math.cos(math.radians(min_rotation_deg))
    kept_r: list[FloatArray] = []
    kept_t: list[FloatArray] = []
    out: list[tuple[FloatArray, int]] = []

    def known(r: FloatArray, t: FloatArray) -> bool:
        if not kept_r:
            return False
        cos = (np.einsum("kij,ij->k", np.asarray(kept_r), r) - 1.0) / 2.0  # cos of the angle between
        near = (cos >= cos_min) & (np.linalg.norm(np.asarray(kept_t) - t, axis=1) <= separation)
        return bool(near.any())

    refits = 0
    for k in np.argsort(-counts, kind="stable"):
        if counts[k] < 3 or len(out) >= count or refits >= 8 * count:
            break
        r, t = rot[k], trans[k]
        if known(r, t):
            continue
        refits += 1
        for _ in range(2):
            inl = np.einsum("ij,kj->ki", r, cs) + t - ct
            inl = np.einsum("ki,ki->k", inl, inl) <= thr2
            if inl.sum() < 3:
                break
            rr, tt = _kabsch(cs[inl][None], ct[inl][None])
            r, t = rr[0], tt[0]
        if known(r, t):
            continue
        moved = np.einsum("ij,kj->ki", r, cs) + t - ct
        n_inl = int((np.einsum("ki,ki->k", moved, moved) <= thr2).sum())
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = r, t
        kept_r.append(r)
        kept_t.append(t)
        out.append((pose, n_inl))
    out.sort(key=lambda found: -found[1])  # by the refitted poses' counts (stable: ties in draw order)
    return out
