"""Putative correspondences from features: nearest neighbours in feature space, filtered.

:func:`match_features` pairs each source feature with its nearest target feature(s), then keeps
the pairs that pass the mutual (cross-check) filter and Lowe's ratio test. The result feeds
correspondence RANSAC: :attr:`Correspondences.quality` orders the pairs for PROSAC.

Search: exact k-nearest neighbours. Problems of up to 40 million (query, reference) pairs
(the coarse scale: about 3,700 x 3,400 rows on a KITTI pair) are searched by brute force:
float32 distance blocks by matrix product, and the references they cannot rule out (the
expansion's rounding is bounded) measured again in float64: the matching stage of that pair
took 79 ms against 117 ms with the k-d tree (median of 5 registrations, idle machine). Larger
ones use open3d's ``core.nns.NearestNeighborSearch``
(``knn_index``, a nanoflann k-d tree) on float32 features. Timings on the FPFH of KITTI 00
frames 0 and 1 at 0.3 m voxels (20,397 x 20,241 rows of 33 floats), 2 cores, build + query,
nearest two neighbours of every source row:

- scipy ``cKDTree(target).query(source, k=2, workers=-1)``: 2.3-2.9 s (float64 or float32 in);
- open3d ``NearestNeighborSearch.knn_search(source, 2)``: 1.1-1.3 s in float32, 1.6-2.0 s in
  float64;
- numpy brute force in blocks of 2,048 rows (matmul, then argpartition): 3.7 s in float32,
  5.6 s in float64, and not exact (the ``|a|^2 + |b|^2 - 2ab`` expansion rounds);
- a numba brute-force kernel giving both directions in one pass: 1.7 s.

open3d is the fastest single search, and a k-d tree scales better than brute force as clouds
grow. The mutual filter's reverse search runs only for the targets some source chose (9,325 of
20,241 here: about 0.5 s). A whole :func:`match_features` call on this pair takes 1.2-1.6 s
without and 1.6-2.4 s with the mutual filter (the machine was shared while measuring).

Ties: FPFH has many exact ties (here 590 of the 20,241 target rows repeat an earlier row, the
all-zero rows among them), and a k-d tree returns tied neighbours in no defined order. Here
identical rows are merged before the search, equal distances are resolved towards the lower
index, and a query whose k-th distance ties with the next row found is searched again wider.
So the result is a function of the input alone (open3d's threads search independent queries
and do not change it).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .errors import InvalidInputError

__all__ = ["Correspondences", "match_features"]

log = logging.getLogger(__name__)

IntArray = NDArray[np.int64]
FloatArray = NDArray[np.float64]


def _readonly(a: Any, dtype: Any) -> NDArray[Any]:
    arr = np.array(a, dtype=dtype, copy=True).reshape(-1)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, slots=True)
class Correspondences:
    """Putative matches between a source and a target feature set, one row each.

    Row ``r`` pairs source point ``source_idx[r]`` with target point ``target_idx[r]``.
    ``distance`` is the Euclidean feature distance (float64 from the brute-force search of small
    problems, float32 from the k-d tree of large ones).
    ``quality`` is higher for more distinctive matches, for PROSAC ordering: ``1 - d / d_next``
    where ``d_next`` is the distance to the first target not returned for this source (Lowe's
    ratio margin when ``top_k == 1``), in [0, 1]; or ``-d`` for every row when the target set
    has no further feature. Rows are sorted by source index, then by candidate rank. The arrays
    are read-only.
    """

    source_idx: IntArray
    target_idx: IntArray
    distance: FloatArray
    quality: FloatArray

    def __post_init__(self) -> None:
        fields = {
            "source_idx": _readonly(self.source_idx, np.int64),
            "target_idx": _readonly(self.target_idx, np.int64),
            "distance": _readonly(self.distance, np.float64),
            "quality": _readonly(self.quality, np.float64),
        }
        sizes = {name: arr.shape[0] for name, arr in fields.items()}
        if len(set(sizes.values())) != 1:
            msg = f"Correspondences arrays must have one length, got {sizes}"
            raise InvalidInputError(msg)
        for name, arr in fields.items():
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.source_idx.shape[0])

    def subset(self, rows: Any) -> Correspondences:
        """The correspondences at ``rows`` (indices or a boolean mask over these rows)."""
        return Correspondences(self.source_idx[rows], self.target_idx[rows], self.distance[rows], self.quality[rows])

    @property
    def correspondence_set(self) -> IntArray:
        """(M, 2) int64 rows ``(source_idx, target_idx)``, as open3d's ``correspondence_set``."""
        return np.column_stack([self.source_idx, self.target_idx])


def _features(features: Any, what: str) -> NDArray[np.float32]:
    """(N, D) features as C-contiguous float32 with N, D >= 1, finite, and -0.0 made +0.0."""
    try:
        arr = np.asarray(features)
        if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
            raise TypeError(f"dtype {arr.dtype} is not numeric")
        with np.errstate(over="ignore"):  # values beyond float32 become inf: reported below
            arr32 = np.ascontiguousarray(arr, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        msg = f"{what} must be a numeric array, got {type(features).__name__}: {exc}"
        raise InvalidInputError(msg) from None
    if arr32.ndim != 2:
        msg = f"{what} must have shape (N, D), got {arr32.shape}"
        raise InvalidInputError(msg)
    if arr32.shape[0] == 0 or arr32.shape[1] == 0:
        msg = f"{what} is empty: shape {arr32.shape}; need at least one row and one column"
        raise InvalidInputError(msg)
    bad = ~np.isfinite(arr32).all(axis=1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        msg = (f"{what} contain {int(bad.sum())} rows with NaN or inf values in float32 "
               f"(first at row {first})")
        raise InvalidInputError(msg)
    return arr32 + np.float32(0.0)  # -0.0 + 0.0 == +0.0: equal rows get equal bytes


# Brute force below this many (query, unique reference) pairs, a k-d tree above
_BRUTE_FORCE_PAIRS = 40_000_000
_BRUTE_FORCE_BLOCK = 1024  # query rows per block of the distance matrix, at most
_BLOCK_ENTRIES = 4_000_000  # and at most this many entries in a block (16 MB of float32)
_UNIT = 2.0**-24  # float32 unit roundoff


@njit(cache=True)
def _rerank_block(dots, queries, reference, qnorm, rnorm, kq, c, out_idx, out_d2):  # pragma: no cover
    """For each row ``i`` of ``dots`` (B, U), the float32 products ``q_i . r_j``: the ``kq``
    references nearest ``q_i`` in exact (float64) squared distance, ascending. The expansion
    ``|q|^2 + |r|^2 - 2 q.r`` is off by at most ``e = c (|q|^2 + max |r|^2)``, so every one of
    the true ``kq`` nearest has an expansion at most the ``kq``-th smallest expansion plus
    ``2 e``; only those are measured exactly. One pass over the row keeps the ``kq`` smallest
    expansions so far and every reference within ``2 e`` of the ``kq``-th of them (the running
    ``kq``-th only falls, so that list holds all the final candidates; about 40 per row for
    KITTI features): 4.8 ms for 1,024 KITTI rows, against 7.5 ms for two passes."""
    b, u = dots.shape
    dim = queries.shape[1]
    rmax = rnorm.max()
    buf = np.empty(kq, dtype=np.float64)
    cand = np.empty(u, dtype=np.int64)
    cval = np.empty(u, dtype=np.float64)
    for i in range(b):
        buf[:] = np.inf
        qn = qnorm[i]
        slack = 2.0 * c * (qn + rmax)
        nc = 0
        for j in range(u):
            v = qn + rnorm[j] - 2.0 * dots[i, j]
            if v <= buf[kq - 1] + slack:
                cand[nc] = j
                cval[nc] = v
                nc += 1
                if v < buf[kq - 1]:  # the kq smallest expansions, sorted
                    p = kq - 1
                    while p > 0 and buf[p - 1] > v:
                        buf[p] = buf[p - 1]
                        p -= 1
                    buf[p] = v
        limit = buf[kq - 1] + slack
        for p in range(kq):
            out_d2[i, p] = np.inf
            out_idx[i, p] = -1
        for e in range(nc):
            if cval[e] > limit:
                continue
            j = cand[e]
            d = 0.0
            for t in range(dim):
                x = np.float64(queries[i, t]) - np.float64(reference[j, t])
                d += x * x
            if d < out_d2[i, kq - 1] or (d == out_d2[i, kq - 1] and j < out_idx[i, kq - 1]):
                p = kq - 1
                while p > 0 and (out_d2[i, p - 1] > d or (out_d2[i, p - 1] == d and out_idx[i, p - 1] > j)):
                    out_d2[i, p] = out_d2[i, p - 1]
                    out_idx[i, p] = out_idx[i, p - 1]
                    p -= 1
                out_d2[i, p] = d
                out_idx[i, p] = j


class _Index:
    """An exact k-NN index over the rows of ``reference`` that returns, for each query, the k
    rows smallest in (squared distance, row index) order. Small problems are searched by brute
    force: float32 distance blocks by matrix product (BLAS), the few candidates they cannot
    rule out measured again exactly in float64; large ones by open3d's k-d tree (float32)."""

    def __init__(self, reference: NDArray[np.float32], queries_hint: int) -> None:
        """``queries_hint``: how many queries will be asked (it chooses the search)."""
        import open3d as o3d

        n, dim = reference.shape
        rows = reference.view(np.dtype((np.void, reference.itemsize * dim))).ravel()
        _, first, inverse, counts = np.unique(rows, return_index=True, return_inverse=True,
                                              return_counts=True)
        self.size = n
        self.unique = np.ascontiguousarray(reference[first])
        # members[g] lists the rows equal to unique row g in ascending order, from 'starts[g]'
        self._members = np.argsort(inverse.reshape(-1), kind="stable").astype(np.int64)
        self._starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self._counts = counts.astype(np.int64)
        self._nns: Any = None
        self._queries_hint = queries_hint
        if queries_hint * self.unique.shape[0] <= _BRUTE_FORCE_PAIRS:
            self._rnorm = np.einsum("ij,ij->i", self.unique, self.unique, dtype=np.float64)
        else:
            self._nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(self.unique))  # type: ignore[call-overload]
            self._nns.knn_index()

    def _search(self, queries: NDArray[np.float32], k: int) -> tuple[IntArray, NDArray[np.float64]]:
        """(Q, k) unique rows nearest each query, ascending by squared distance (ties in any
        order), with those distances."""
        if self._nns is None:
            return self._brute_force(queries, k)
        import open3d as o3d

        idx, d2 = self._nns.knn_search(o3d.core.Tensor(np.ascontiguousarray(queries)), k)  # type: ignore[call-overload]
        return idx.numpy().astype(np.int64), d2.numpy().astype(np.float64)

    def _brute_force(self, queries: NDArray[np.float32], k: int) -> tuple[IntArray, NDArray[np.float64]]:
        ref = self.unique
        c = 4.0 * (ref.shape[1] + 4) * _UNIT  # twice the rounding bound of the float32 products
        qnorm = np.einsum("ij,ij->i", queries, queries, dtype=np.float64)
        out_idx = np.empty((queries.shape[0], k), dtype=np.int64)
        out_d2 = np.empty((queries.shape[0], k), dtype=np.float64)
        rows = max(1, min(_BRUTE_FORCE_BLOCK, _BLOCK_ENTRIES // ref.shape[0]))
        for lo in range(0, queries.shape[0], rows):
            q = np.ascontiguousarray(queries[lo:lo + rows])
            _rerank_block(q @ ref.T, q, ref, qnorm[lo:lo + q.shape[0]], self._rnorm, k, c,
                          out_idx[lo:lo + q.shape[0]], out_d2[lo:lo + q.shape[0]])
        return out_idx, out_d2

    def _first_members(self, k: int) -> IntArray:
        """(U, k) the first k rows of each unique row's group, -1 where the group is smaller."""
        offs = np.arange(k, dtype=np.int64)
        pos = self._starts[:, None] + offs
        ok = offs < self._counts[:, None]
        out = np.full(pos.shape, -1, dtype=np.int64)
        out[ok] = self._members[pos[ok]]
        return out

    def query(self, queries: NDArray[np.float32], k: int) -> tuple[IntArray, FloatArray]:
        """(Q, k) row indices and squared distances, sorted by (distance, index)."""
        nq = queries.shape[0]
        out_idx = np.empty((nq, k), dtype=np.int64)
        out_d2 = np.empty((nq, k), dtype=np.float64)
        if nq == 0:
            return out_idx, out_d2
        members = self._first_members(k)
        n_unique = self.unique.shape[0]
        pending = np.arange(nq)
        kq = min(k + 1, n_unique)  # one unique neighbour more than needed, to detect ties
        while pending.size:
            gidx, gd2 = self._search(queries[pending], kq)
            cand = members[gidx].reshape(pending.size, -1)  # (q, kq * k) original rows
            dist = np.repeat(gd2, k, axis=1).astype(np.float64)
            dist[cand < 0] = np.inf
            key_idx = np.where(cand < 0, self.size, cand)
            width = cand.shape[1]
            row = np.repeat(np.arange(pending.size), width)
            flat = np.lexsort((key_idx.ravel(), dist.ravel(), row)).reshape(pending.size, width)
            order = flat[:, :k] - (np.arange(pending.size) * width)[:, None]
            best_idx = np.take_along_axis(cand, order, axis=1)
            best_d2 = np.take_along_axis(dist, order, axis=1)
            # complete when no unseen row can tie the k-th: every unseen row is at least as far
            # as the last one returned, so that one must be strictly farther than the k-th
            done = (gd2[:, -1] > best_d2[:, -1]) if kq < n_unique else np.ones(pending.size, bool)
            out_idx[pending[done]] = best_idx[done]
            out_d2[pending[done]] = best_d2[done]
            pending = pending[~done]
            kq = min(2 * kq, n_unique)
        return out_idx, out_d2


def match_features(
    source_features: Any,
    target_features: Any,
    *,
    mutual: bool = True,
    ratio: float | None = None,
    top_k: int = 1,
) -> Correspondences:
    """Match (N, D) ``source_features`` to (M, D) ``target_features`` (e.g. FPFH, D = 33) by
    Euclidean nearest neighbours in feature space.

    Each source feature ``i`` gets its ``top_k`` nearest target features (ties go to the lower
    target index). Then the filters decide, from each source's *best* candidate only, which
    sources are kept:

    - ``mutual``: keep ``i`` if its nearest target ``j`` has ``i`` as its own nearest source
      (ties again to the lower index, so of several identical source rows only the first can
      be mutual);
    - ``ratio`` (Lowe's test, e.g. 0.9): keep ``i`` if ``d1 < ratio * d2``, ``d1`` and ``d2``
      the distances to its nearest and second-nearest target features (an exact tie fails);

    and every kept source contributes all its ``top_k`` candidates, nearest first (with
    ``top_k > 1`` the candidates after the first are not filtered). Rows come sorted by source
    index, then rank. See :class:`Correspondences` for ``distance`` and ``quality``.

    The search runs in float32 (features are converted); it is deterministic. Raises
    :class:`InvalidInputError` for empty, non-finite or non-2-D features, differing feature
    dimensions, ``ratio`` outside (0, 1], ``top_k < 1`` or more than M, or a ratio test with
    fewer than 2 target features.
    """
    src = _features(source_features, "source_features")
    tgt = _features(target_features, "target_features")
    n, m = src.shape[0], tgt.shape[0]
    if src.shape[1] != tgt.shape[1]:
        msg = (f"source_features and target_features must have the same dimension, got "
               f"{src.shape[1]} and {tgt.shape[1]}")
        raise InvalidInputError(msg)
    if isinstance(top_k, bool) or not isinstance(top_k, (int, np.integer)) or top_k < 1:
        msg = f"top_k must be an integer >= 1, got {top_k!r}"
        raise InvalidInputError(msg)
    top_k = int(top_k)
    if top_k > m:
        msg = f"top_k ({top_k}) exceeds the number of target features ({m})"
        raise InvalidInputError(msg)
    if ratio is not None:
        r = float(ratio)
        if not (math.isfinite(r) and 0.0 < r <= 1.0):
            msg = f"ratio must be in (0, 1], got {r}"
            raise InvalidInputError(msg)
        if m < 2:
            msg = f"the ratio test needs at least 2 target features, got {m}"
            raise InvalidInputError(msg)

    k = min(top_k + 1, m)  # one more than returned: the second neighbour and d_next
    cand, d2 = _Index(tgt, n).query(src, k)
    dist = np.sqrt(d2)
    keep = np.ones(n, dtype=bool)
    if ratio is not None:
        keep &= dist[:, 0] < float(ratio) * dist[:, 1]
    if mutual:
        chosen = np.unique(cand[keep, 0])
        back, _ = _Index(src, chosen.size).query(tgt[chosen], 1)
        nearest_source = np.full(m, -1, dtype=np.int64)
        nearest_source[chosen] = back[:, 0]
        keep &= nearest_source[cand[:, 0]] == np.arange(n)

    rows = np.flatnonzero(keep)
    d_kept = dist[rows, :top_k]
    if m > top_k:
        d_next = dist[rows, top_k][:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            quality = np.where(d_next > 0.0, 1.0 - d_kept / d_next, 0.0)
    else:
        quality = -d_kept
    log.debug("match_features: %d x %d features, top_k=%d, mutual=%s, ratio=%s -> %d of %d sources",
              n, m, top_k, mutual, ratio, rows.size, n)
    return Correspondences(
        source_idx=np.repeat(rows, top_k),
        target_idx=cand[rows, :top_k],
        distance=d_kept,
        quality=quality,
    )
