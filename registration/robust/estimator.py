"""The hypothesis loop: one loop combining a model, sampler, scorer, verifier, local optimiser
and stopping rule.

Hypotheses are drawn, fitted, verified and scored in batches by compiled kernels (no Python
work per hypothesis). Stopping is decided with sequential semantics inside each batch: the
running best is followed hypothesis by hypothesis (vectorised), and the batch is cut where the
adaptive bound is met, so ``num_iterations`` is exact. Adaptive state (SPRT's estimates) and
local optimisation are updated between batches. Batch sizes depend only on the data size, so
a seed reproduces the result whatever the number of threads.
"""

from __future__ import annotations

import logging
import math
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..checks import positive_number
from ..errors import InvalidInputError, NoConsensusError
from . import _kernels as K
from .local_optimization import Evaluation, LocalOptimizer, LoRansac
from .models import Model
from .result import RansacResult, readonly
from .sampling import Sampler, UniformSampler
from .scoring import SCORERS, Lmeds, Mlesac, Scorer
from .stopping import StoppingCriteria, StopReason, iteration_bound
from .verification import VERIFIERS, Sprt, SprtState, Tdd, Verifier

__all__ = ["ransac", "run_prepared", "as_generator"]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
_FIRST_BATCH = 32
_POINT_BUDGET = 1 << 23  # residuals per batch that size the largest batch
_MAX_BATCH = 16384
_OWN_BOUND_BATCH = 4096  # the cap for samplers whose bound is asked every batch
_MIN_BATCH = 8


def as_generator(seed: int | np.random.Generator | None) -> np.random.Generator:
    """A numpy Generator from an int seed, a Generator (used as is) or None (fresh entropy)."""
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or (isinstance(seed, (int, np.integer)) and not isinstance(seed, bool)):
        if seed is not None and seed < 0:
            msg = f"seed must be a non-negative integer, got {seed}"
            raise InvalidInputError(msg)
        return np.random.default_rng(seed)
    msg = f"seed must be an int, a numpy Generator or None, got {type(seed).__name__}"
    raise InvalidInputError(msg)


def _resolve(value: Any, table: dict[str, type[Any]], what: str) -> Any:
    if isinstance(value, str):
        try:
            return table[value]()
        except KeyError:
            msg = f"unknown {what} {value!r}; choose one of {', '.join(sorted(table))}"
            raise InvalidInputError(msg) from None
    return value


def _max_batch(n: int) -> int:
    b = _POINT_BUDGET // max(n, 1)
    return int(min(_MAX_BATCH, max(_MIN_BATCH, 1 << max(b.bit_length() - 1, 0))))


def _check_threshold(threshold: float | None, scorer: Scorer) -> float:
    if threshold is None:
        if scorer.needs_threshold:
            msg = f"{type(scorer).__name__} needs a threshold; only LMedS runs without one"
            raise InvalidInputError(msg)
        return math.inf
    return positive_number(threshold, "threshold")


class _Problem:
    """Data and policies of one run, with the full-data evaluation used by LO and the refit."""

    def __init__(self, model: Model, data: FloatArray, threshold: float, scorer: Scorer) -> None:
        self.model, self.data, self.scorer = model, data, scorer
        self.threshold = threshold
        self.thr_sq = threshold * threshold
        self.parallel = data.shape[0] >= K.PARALLEL_MIN_WORK // 8
        self.dof = model.residual_dof
        self.sigma_sq = 1.0
        self.nu = 1.0
        if isinstance(scorer, Mlesac):
            self.sigma_sq = scorer.sigma(threshold, self.dof) ** 2
            pts = data[:, 3:6] if data.shape[1] == 6 else data
            extent = float(np.linalg.norm(pts.max(axis=0) - pts.min(axis=0))) or 1.0
            self.nu = max(extent, 2.0 * threshold) ** self.dof
        # rigid data by column for the serial evaluations (LO evaluates a dozen models per
        # run): the same numbers as the row kernels at half their time
        self.cols: FloatArray | None = None
        if model.kind == K.RIGID and not self.parallel:
            self.cols = np.ascontiguousarray(data.T)
            self.buf = np.empty(data.shape[0])

    def r2(self, params: FloatArray) -> FloatArray:
        if self.cols is not None:
            out = np.empty(self.data.shape[0])
            K.rigid_residuals_sq_cols(np.ascontiguousarray(params, dtype=np.float64), self.cols, out)
            return out
        if self.model.kind is not None:
            out = np.empty(self.data.shape[0])
            fn = K.residuals_sq_all if self.parallel else K.residuals_sq_all_serial
            fn(self.model.kind, np.ascontiguousarray(params, dtype=np.float64), self.data, out)
            return out
        r = np.asarray(self.model.residuals(params, self.data), dtype=np.float64)
        return r * r

    def residuals(self, params: FloatArray) -> FloatArray:
        return np.sqrt(self.r2(params))

    def cost_of(self, r2: FloatArray) -> Evaluation:
        """(cost, inlier count, aux) of squared residuals under the scorer."""
        sid = self.scorer.kernel_id
        if sid == K.SCORE_LMEDS:
            med, cnt = K.lmeds_cost(r2, self.model.sample_size)
            return float(med), int(cnt), 0.0
        cnt = int(np.count_nonzero(r2 <= self.thr_sq))
        msac = float(np.minimum(r2, self.thr_sq).sum())  # numpy's pairwise sum: thread-independent
        if sid == K.SCORE_RANSAC:
            return -float(cnt), int(cnt), 0.0
        if sid == K.SCORE_MSAC:
            return float(msac), int(cnt), 0.0
        nll, gamma = K.mixture_nll(r2, self.sigma_sq, self.dof, self.nu)
        return float(nll), int(cnt), float(gamma)

    def evaluate(self, params: FloatArray) -> Evaluation:
        sid = self.scorer.kernel_id
        if self.model.kind is not None and sid in (K.SCORE_RANSAC, K.SCORE_MSAC):
            p = np.ascontiguousarray(params, dtype=np.float64)
            if self.cols is not None:
                cnt, msac = K.rigid_truncated_eval_cols(p, self.cols, self.thr_sq, self.buf)
            else:
                fn = K.truncated_eval if self.parallel else K.truncated_eval_serial
                cnt, msac = fn(self.model.kind, p, self.data, self.thr_sq)
            return (-float(cnt) if sid == K.SCORE_RANSAC else float(msac)), int(cnt), 0.0
        return self.cost_of(self.r2(params))

    def lmeds_cut(self, median_r2: float) -> float:
        """LMedS's inlier bound: 2.5 robust standard deviations from the median residual."""
        n = self.data.shape[0]
        sigma = 1.4826 * (1.0 + 5.0 / max(n - self.model.sample_size, 1)) * math.sqrt(max(median_r2, 0.0))
        return float(max(2.5 * sigma, 1e-300))

    def inlier_bound(self, ev: Evaluation) -> float:
        """The residual bound of an inlier for a model evaluated as ``ev``."""
        return self.lmeds_cut(ev[0]) if self.scorer.kernel_id == K.SCORE_LMEDS else self.threshold

    def inlier_mask(self, params: FloatArray, bound: float) -> NDArray[np.bool_]:
        return self.r2(params) <= bound * bound

    def refit(self, rows: FloatArray, weights: FloatArray | None) -> FloatArray | None:
        return self.model.refit(np.ascontiguousarray(rows), weights)


def _score_numpy(problem: _Problem, data_eval: FloatArray, params: FloatArray, status: NDArray[np.int8],
                 verifier: int, sprt: SprtState | None, tdd_idx: NDArray[np.int64],
                 ) -> tuple[FloatArray, NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_], FloatArray]:
    """The batch scorer for models without a compiled kernel (same semantics, numpy speed)."""
    b = params.shape[0]
    n = data_eval.shape[0]
    cost = np.full(b, np.inf)
    inl = np.zeros(b, dtype=np.int64)
    evaluated = np.zeros(b, dtype=np.int64)
    rejected = np.zeros(b, dtype=np.bool_)
    aux = np.zeros(b)
    for h in np.flatnonzero(status == K.STATUS_OK):
        r = np.asarray(problem.model.residuals(params[h], data_eval), dtype=np.float64)
        r2 = r * r
        is_in = r2 <= problem.thr_sq
        if verifier == K.VERIFY_TDD and not is_in[tdd_idx[h]].all():
            evaluated[h], rejected[h] = tdd_idx.shape[1], True
            continue
        if verifier == K.VERIFY_SPRT and sprt is not None:
            lam = np.cumsum(np.where(is_in, sprt.log_in, sprt.log_out))
            over = np.flatnonzero(lam > sprt.log_a)
            if over.size:
                j = int(over[0])
                evaluated[h], rejected[h], inl[h] = j + 1, True, int(is_in[: j + 1].sum())
                continue
        c, i, a = problem.cost_of(r2)
        cost[h], inl[h], evaluated[h], aux[h] = c, i, n, a
    return cost, inl, evaluated, rejected, aux


def ransac(
    data: Any,
    model: Model,
    threshold: float | None,
    *,
    scorer: str | Scorer = "msac",
    sampler: Sampler | None = None,
    verifier: str | Verifier | None = None,
    local_optimizer: LocalOptimizer | bool = True,
    stopping: StoppingCriteria | None = None,
    final_refit: bool = True,
    min_inliers: int | None = None,
    seed: int | np.random.Generator | None = None,
) -> RansacResult:
    """Robustly estimate ``model`` from ``data`` (rows are data points).

    ``threshold`` is the inlier residual bound (a distance in the data's units; None only for
    LMedS). ``scorer`` is ``"ransac" | "msac" | "mlesac" | "lmeds"`` or a :class:`Scorer`;
    ``sampler`` a :class:`Sampler` (uniform by default); ``verifier`` ``"sprt" | "tdd"``, a
    :class:`Verifier`, or None for none; ``local_optimizer`` True for :class:`LoRansac` with its
    defaults, False for none, or an optimiser; ``final_refit`` refits the winner by least squares
    on its inliers (kept only if the scorer prefers it). Raises :class:`NoConsensusError` if no
    hypothesis reaches ``min_inliers`` (default: sample size + 1) inliers.
    """
    return run_prepared(model.prepare(data), model, threshold, scorer=scorer, sampler=sampler, verifier=verifier,
                        local_optimizer=local_optimizer, stopping=stopping, final_refit=final_refit,
                        min_inliers=min_inliers, seed=seed)


def run_prepared(
    arr: FloatArray,
    model: Model,
    threshold: float | None,
    *,
    scorer: str | Scorer = "msac",
    sampler: Sampler | None = None,
    verifier: str | Verifier | None = None,
    local_optimizer: LocalOptimizer | bool = True,
    stopping: StoppingCriteria | None = None,
    final_refit: bool = True,
    min_inliers: int | None = None,
    seed: int | np.random.Generator | None = None,
) -> RansacResult:
    """:func:`ransac` on data already validated by ``model.prepare`` (no second copy or check)."""
    t_start = time.perf_counter()
    rng = as_generator(seed)
    scorer_obj: Scorer = _resolve(scorer, SCORERS, "scorer")
    verifier_obj: Verifier | None = _resolve(verifier, VERIFIERS, "verifier") if verifier != "none" else None
    if not isinstance(scorer_obj, Scorer):
        msg = f"scorer must be a name or a Scorer, got {type(scorer).__name__}"
        raise InvalidInputError(msg)
    thr = _check_threshold(threshold, scorer_obj)
    if isinstance(scorer_obj, Lmeds) and verifier_obj is not None:
        msg = "LMedS has no threshold, so it cannot be combined with a verifier (SPRT or T(d,d))"
        raise InvalidInputError(msg)
    stop = stopping if stopping is not None else StoppingCriteria()
    if local_optimizer is True:
        lo: LocalOptimizer | None = LoRansac()
    elif local_optimizer is False or local_optimizer is None:
        lo = None
    else:
        lo = local_optimizer

    n = arr.shape[0]
    s = model.sample_size
    need = s + 1 if min_inliers is None else int(min_inliers)
    if need > n:
        msg = f"min_inliers is {need} but there are only {n} data points"
        raise InvalidInputError(msg)
    problem = _Problem(model, arr, thr, scorer_obj)
    sampler_obj = sampler if sampler is not None else UniformSampler()
    run = sampler_obj.start(n, s, rng)

    vkind = K.VERIFY_NONE
    sprt: SprtState | None = None
    tdd_d = 0
    if isinstance(verifier_obj, Sprt):
        vkind, sprt = K.VERIFY_SPRT, verifier_obj.start()
    elif isinstance(verifier_obj, Tdd):
        vkind, tdd_d = K.VERIFY_TDD, verifier_obj.d
    elif verifier_obj is not None:
        msg = f"verifier must be 'sprt', 'tdd', a Verifier or None, got {verifier!r}"
        raise InvalidInputError(msg)
    if vkind != K.VERIFY_NONE:  # verifiers need the points in random order
        data_eval = np.take(arr, rng.permutation(n), axis=0)  # take: 3x numpy's fancy indexing
    else:
        data_eval = arr

    best_cost = math.inf
    best_params: FloatArray | None = None
    best_inl = 0
    best_aux = 0.0
    best_sample = np.empty(0, dtype=np.int64)
    progress: list[tuple[int, int]] = []  # (iteration, inliers of the best so far) at each new best
    counts = {"hyp": 0, "deg": 0, "pre": 0, "rej": 0, "pts": 0, "lo": 0}
    t = 0
    batch = _FIRST_BATCH
    # Verified hypotheses cost a few residuals each: batch by count, not by data size.
    cap = _MAX_BATCH if vkind != K.VERIFY_NONE else _max_batch(n)
    reason = StopReason.MAX_ITERATIONS
    deadline = None if stop.time_budget is None else t_start + stop.time_budget
    log_a = log_in = log_out = 0.0
    sampler_bound: float | None = None
    own_bound = bool(getattr(run, "has_own_bound", False))
    # a sampler whose odds it estimates from its own draws so far: asked again every batch
    bound_each_batch = own_bound and bool(getattr(run, "bound_each_batch", False))
    if bound_each_batch:  # its bound can end the run only between batches: keep them short
        cap = min(cap, _OWN_BOUND_BATCH)
    best_mask: NDArray[np.bool_] | None = None
    # LMedS counts as inliers everything within 2.5 robust sigmas, which for a wrong model is
    # nearly everything: its stopping rule assumes at most 50 % outliers, as LMedS itself does.
    w_cap = 0.5 if isinstance(scorer_obj, Lmeds) else 1.0
    log_failure = math.log(1.0 - stop.confidence)
    stop_inliers = -1 if stop.stop_inliers is None else stop.stop_inliers
    per_sample = float(n)  # residuals read per drawn sample, as last seen

    while t < stop.max_iterations:
        # the first batch always runs: a budget spent by the sampler's set-up (a compatibility
        # graph) still gets an answer
        if deadline is not None and t > 0 and time.perf_counter() >= deadline:
            reason = StopReason.TIME_BUDGET
            break
        b = min(batch, stop.max_iterations - t)
        batch = min(batch * 2, cap)
        samples = run.draw(b)
        params, status = model.fit_minimal(arr, samples)
        tdd_idx = rng.integers(0, n, size=(b, tdd_d)) if tdd_d else np.zeros((b, 0), dtype=np.int64)
        if sprt is not None:
            log_a, log_in, log_out = sprt.log_a, sprt.log_in, sprt.log_out
        if model.kind is not None:
            cost = np.empty(b)
            inl = np.empty(b, dtype=np.int64)
            evaluated = np.empty(b, dtype=np.int64)
            rejected = np.empty(b, dtype=np.bool_)
            aux = np.empty(b)
            # parallel only for a batch expected to read 131,072 residuals or more (the last batch's
            # reads per drawn sample predict this one's; the choice never changes the numbers)
            K.score_batch(model.kind, params, status, data_eval, problem.thr_sq,  # type: ignore[no-untyped-call]
                          scorer_obj.kernel_id, s,
                          problem.sigma_sq, float(problem.dof), problem.nu, vkind, log_a, log_in, log_out,
                          tdd_idx, cost, inl, evaluated, rejected, aux,
                          parallel=b * per_sample >= K.PARALLEL_MIN_BATCH_WORK)
        else:
            cost, inl, evaluated, rejected, aux = _score_numpy(problem, data_eval, params, status, vkind, sprt, tdd_idx)

        # Sequential semantics inside the batch: follow the running best and cut the batch
        # where a stopping rule fires (compiled: one pass, no per-hypothesis Python).
        alpha = sprt.false_rejection if sprt is not None else 0.0
        b, code, h, n_deg, n_pre, n_ok, n_rej, n_ev = K.scan_batch(
            cost, inl, status, rejected, evaluated, best_cost, best_inl, n, s, log_failure, alpha, w_cap, t,
            stop.min_iterations, need, stop_inliers, not own_bound)
        stop_now = code != 0
        if stop_now:
            reason = StopReason.CONFIDENCE if code == 1 else StopReason.CONSENSUS
        counts["deg"] += n_deg
        counts["pre"] += n_pre
        counts["hyp"] += n_ok
        counts["rej"] += n_rej
        counts["pts"] += n_ev
        per_sample = n_ev / max(b, 1)
        t += b

        new_best = h >= 0
        t_found = t - b + h + 1  # the iteration (1-based) whose hypothesis became the best
        if new_best:
            best_cost, best_inl, best_aux = float(cost[h]), int(inl[h]), float(aux[h])
            best_params = params[h].copy()
            best_sample = samples[h].copy()
        if sprt is not None:
            rj = rejected[:b]
            sprt.update(best_inl / n, int(inl[:b][rj].sum()), int(evaluated[:b][rj].sum()),
                        all_rejected=best_params is None and counts["hyp"] > 0)
        if new_best and lo is not None and best_params is not None:
            ev = problem.evaluate(best_params)
            counts["lo"] += 1
            out = lo.run(best_params, ev, arr, problem.inlier_bound(ev), s, problem.refit, problem.evaluate,
                         problem.residuals, rng)
            if out is not None and out[1][0] < best_cost:
                best_params, (best_cost, best_inl, best_aux) = out[0], out[1]
        if new_best:
            progress.append((t_found, best_inl))
        if new_best and own_bound and best_params is not None:
            ev = problem.evaluate(best_params)
            best_mask = problem.inlier_mask(best_params, problem.inlier_bound(ev))
            sampler_bound = run.stopping_bound(best_mask, stop.confidence)
        elif bound_each_batch and best_mask is not None:
            sampler_bound = run.stopping_bound(best_mask, stop.confidence)
        if stop_now:
            break
        if stop.stop_inliers is not None and best_inl >= stop.stop_inliers and t >= stop.min_iterations:
            reason = StopReason.CONSENSUS
            break
        if sampler_bound is not None:  # the sampler knows its own odds of an all-inlier sample
            bound = sampler_bound
        else:
            bound = iteration_bound(min(best_inl / n, w_cap), s, stop.confidence, alpha)
        if best_inl >= need and t >= max(bound, stop.min_iterations):
            reason = StopReason.CONFIDENCE
            break
        if bound_each_batch and sampler_bound is not None and best_inl >= need and math.isfinite(bound):
            # (an infinite bound, odds of 0 that a draw is all inliers, leaves the batch as it is:
            # ceil(inf) raised OverflowError out of register() on a simulated street at 6 cm)
            # its bound is asked only between batches: the next one ends near it, not up to
            # twice past it (the graph sampler ran 8,160 samples on a bound of 5,993)
            batch = min(batch, max(_FIRST_BATCH, math.ceil(max(bound, stop.min_iterations) - t)))

    if best_params is None:
        total = counts["deg"] + counts["pre"]
        msg = (
            f"no model: all {t} minimal samples of {s} points were degenerate "
            f"({counts['deg']}) or rejected by a pre-test ({counts['pre']})"
            if total == t
            else f"no model: every one of {counts['hyp']} hypotheses was rejected by the verifier"
        )
        raise NoConsensusError(msg)
    ev = problem.evaluate(best_params)
    best_cost, best_inl, best_aux = ev
    bound = problem.inlier_bound(ev)
    best_mask = problem.inlier_mask(best_params, bound)
    if final_refit and best_inl > s:
        p = problem.refit(np.compress(best_mask, arr, axis=0), None)
        if p is not None and np.isfinite(p).all():
            if isinstance(scorer_obj, Lmeds):
                # Rousseeuw's reweighted least squares: the LMedS fit fixes the robust scale,
                # least squares on the points within 2.5 sigma gives the model.
                r2 = problem.r2(p)
                best_params, best_mask = p, r2 <= bound * bound
                best_cost, best_inl = float(np.median(r2)), int(best_mask.sum())
            else:
                ev2 = problem.evaluate(p)
                if ev2[0] <= best_cost:
                    best_params, (best_cost, best_inl, best_aux) = p, ev2
                    best_mask = problem.inlier_mask(p, bound)
    if best_inl < need:
        msg = f"no consensus: the best of {counts['hyp']} hypotheses has {best_inl} inliers, need {need}"
        raise NoConsensusError(msg)
    ratio = best_aux if isinstance(scorer_obj, Mlesac) else best_inl / n
    return RansacResult(
        model=model.decode(best_params),
        params=readonly(best_params),
        inliers=readonly(np.flatnonzero(best_mask).astype(np.int64)),
        inlier_mask=readonly(best_mask),
        sample=readonly(best_sample),
        score=float(best_cost),
        inlier_ratio=float(ratio),
        num_iterations=t,
        num_hypotheses=counts["hyp"],
        num_degenerate=counts["deg"],
        num_pretest_rejected=counts["pre"],
        num_verify_rejected=counts["rej"],
        num_points_evaluated=counts["pts"],
        num_local_optimizations=counts["lo"],
        stop_reason=reason,
        elapsed=time.perf_counter() - t_start,
        scorer=type(scorer_obj).__name__.lower(),
        sampler=type(sampler_obj).__name__,
        verifier="none" if verifier_obj is None else type(verifier_obj).__name__.lower(),
        progress=tuple(progress),
    )
