"""The engine's policies: stopping rule, SPRT, T(d,d), LO, MLESAC, degeneracy, sequential
extraction and reproducibility. Counters are asserted exactly where the algorithm fixes them."""

from __future__ import annotations

import math

import numba
import numpy as np
import pytest

from registration import DegenerateDataError, NoConsensusError, fit_plane, fit_planes, synthetic
from registration.robust import (
    Line3D,
    Plane,
    RigidTransform,
    Sphere,
    StoppingCriteria,
    StopReason,
    Tdd,
    iteration_bound,
    ransac,
)
from registration.robust import _kernels as K

from .conftest import normal_angle_deg


def test_iteration_bound_formula() -> None:
    assert iteration_bound(0.5, 3, 0.99) == pytest.approx(math.log(0.01) / math.log(1 - 0.125))
    assert iteration_bound(0.05, 3, 0.999) == pytest.approx(55_258.9, rel=1e-4)
    assert iteration_bound(0.15, 3, 0.999) == pytest.approx(2043.3, rel=1e-3)
    assert iteration_bound(0.0, 3, 0.99) == math.inf
    assert iteration_bound(1.0, 3, 0.99) == 0.0
    # a verifier that loses good models needs more samples
    assert iteration_bound(0.3, 3, 0.99, 0.1) > iteration_bound(0.3, 3, 0.99)


def test_run_stops_exactly_at_the_adaptive_bound() -> None:
    s = synthetic.plane_points(2000, 0.7, 0.005, seed=21)
    data = Plane().prepare(s.data)
    for seed in range(5):
        r = ransac(data, Plane(), 0.02, scorer="ransac", local_optimizer=False, final_refit=False, seed=seed)
        assert r.stop_reason is StopReason.CONFIDENCE
        bound = math.ceil(iteration_bound(r.num_inliers / 2000, 3, 0.999))
        # it stops at the first iteration past the bound of the best model found so far
        assert r.num_iterations == bound
        assert r.num_hypotheses + r.num_degenerate == r.num_iterations


def test_max_iterations_consensus_and_min_iterations() -> None:
    s = synthetic.plane_points(3000, 0.9, 0.005, seed=22)
    data = Plane().prepare(s.data)
    r = ransac(data, Plane(), 0.02, stopping=StoppingCriteria(max_iterations=37), seed=1, min_inliers=1)
    assert r.stop_reason is StopReason.MAX_ITERATIONS and r.num_iterations == 37
    r = ransac(data, Plane(), 0.02, stopping=StoppingCriteria(stop_inliers=250), seed=1)
    assert r.stop_reason is StopReason.CONSENSUS and r.num_inliers >= 250
    easy = synthetic.plane_points(3000, 0.1, 0.005, seed=23)
    r = ransac(easy.data, Plane(), 0.02, stopping=StoppingCriteria(min_iterations=5000), seed=1)
    assert r.num_iterations == 5000  # the bound is a handful of samples; min_iterations holds it


def test_time_budget_returns_the_best_so_far() -> None:
    s = synthetic.plane_points(200_000, 0.97, 0.005, seed=24)
    r = ransac(s.data, Plane(), 0.02, verifier=None, local_optimizer=False,
               stopping=StoppingCriteria(time_budget=0.05, max_iterations=10_000_000), seed=1, min_inliers=1)
    assert r.stop_reason is StopReason.TIME_BUDGET
    assert r.num_iterations < iteration_bound(0.03, 3, 0.999)
    assert r.elapsed < 2.0


def test_a_time_budget_spent_before_the_first_batch_still_gets_an_answer() -> None:
    """The budget counts from the call, the sampler's set-up included (a compatibility graph
    can take longer than a tight budget): the first batch always runs. It once ran none and
    raised 'all 0 minimal samples ... were degenerate'."""
    s = synthetic.plane_points(2000, 0.5, 0.005, seed=25)  # the bound: about 52 samples
    r = ransac(s.data, Plane(), 0.02, stopping=StoppingCriteria(time_budget=1e-9, max_iterations=10_000),
               seed=1, local_optimizer=False)
    assert r.stop_reason is StopReason.TIME_BUDGET
    assert r.num_iterations == 32 and r.num_inliers >= 900  # the first batch, and a model


def test_sprt_lowers_its_guesses_while_every_hypothesis_is_rejected() -> None:
    """While no hypothesis passes, SPRT's epsilon guess halves and delta stays at most half of
    it, even when the rejected hypotheses' own inliers (good ones among them) put the estimate
    of delta high: epsilon once stopped at twice that estimate, and a 1 % inlier problem had
    every one of 98,845 hypotheses rejected."""
    from registration.robust.verification import Sprt

    state = Sprt().start()
    assert state.epsilon == 0.02
    for _ in range(6):
        state.update(0.0, rejected_inliers=500, rejected_evaluated=50_000, all_rejected=True)  # 1 % of them inliers
        assert state.delta <= 0.5 * state.epsilon
    assert state.epsilon < 0.001
    state.update(0.01, 0, 0)  # a model passed: epsilon follows it again
    assert state.epsilon == 0.01


def test_sprt_evaluates_far_fewer_points_with_the_same_answer() -> None:
    s = synthetic.plane_points(100_000, 0.8, 0.01, seed=25)
    plain = ransac(s.data, Plane(), 0.03, verifier=None, seed=3)
    sprt = ransac(s.data, Plane(), 0.03, verifier="sprt", seed=3)
    assert plain.num_verify_rejected == 0
    assert plain.num_points_evaluated == plain.num_hypotheses * 100_000
    assert sprt.num_verify_rejected > 0.9 * sprt.num_hypotheses
    per_hyp_plain = plain.num_points_evaluated / plain.num_hypotheses
    per_hyp_sprt = sprt.num_points_evaluated / sprt.num_hypotheses
    assert per_hyp_sprt < per_hyp_plain / 20
    assert normal_angle_deg(sprt.model, s.model) < 0.1
    assert abs(sprt.num_inliers - plain.num_inliers) <= 0.01 * plain.num_inliers


def test_tdd_rejects_most_hypotheses_after_one_point() -> None:
    s = synthetic.plane_points(50_000, 0.8, 0.01, seed=26)
    r = ransac(s.data, Plane(), 0.03, verifier=Tdd(d=1), seed=4)
    assert normal_angle_deg(r.model, s.model) < 0.1
    assert r.num_verify_rejected > 0.5 * r.num_hypotheses
    assert r.num_points_evaluated < 0.2 * r.num_hypotheses * 50_000


def test_local_optimisation_improves_accuracy() -> None:
    errs_lo, errs_plain, inl_lo, inl_plain = [], [], [], []
    for seed in range(8):
        s = synthetic.plane_points(3000, 0.5, 0.03, seed=100 + seed)
        for lo, errs, inl in ((True, errs_lo, inl_lo), (False, errs_plain, inl_plain)):
            r = ransac(s.data, Plane(), 0.08, scorer="msac", local_optimizer=lo, final_refit=False, seed=seed)
            errs.append(normal_angle_deg(r.model, s.model))
            inl.append(r.num_inliers)
    assert np.median(errs_lo) < 0.5 * np.median(errs_plain)
    assert np.mean(inl_lo) >= np.mean(inl_plain)


def test_local_optimisation_counter() -> None:
    s = synthetic.plane_points(3000, 0.5, 0.01, seed=27)
    assert ransac(s.data, Plane(), 0.03, local_optimizer=False, seed=0).num_local_optimizations == 0
    assert ransac(s.data, Plane(), 0.03, seed=0).num_local_optimizations >= 1


@pytest.mark.parametrize("ratio", [0.3, 0.6, 0.85])
def test_mlesac_estimates_the_inlier_ratio(ratio: float) -> None:
    s = synthetic.plane_points(20_000, 1 - ratio, 0.01, seed=28)
    r = fit_plane(s.data, 0.03, method="mlesac", seed=5)
    assert r.inlier_ratio == pytest.approx(ratio, abs=0.03)


def test_degenerate_samples_are_rejected_and_counted() -> None:
    # a third of the points lie on a line off the plane: samples from the line are collinear
    rng = np.random.default_rng(0)
    plane = synthetic.plane_points(1000, 0.0, 0.005, seed=29)
    t = rng.uniform(-10, 10, size=(600, 1))
    line = np.array([30.0, 30.0, 30.0]) + t * np.array([0.0, 0.0, 1.0])
    data = np.vstack([plane.data, line])
    r = ransac(data, Plane(), 0.02, seed=6, stopping=StoppingCriteria(min_iterations=400))
    assert r.num_degenerate > 0
    assert r.num_degenerate + r.num_hypotheses == r.num_iterations
    assert normal_angle_deg(r.model, plane.model) < 0.1
    assert r.num_inliers == pytest.approx(1000, abs=5)


def test_kernel_flags_collinear_and_coplanar_samples() -> None:
    pts = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2], [0, 1, 0], [1, 0, 0]], dtype=float)
    params, status = Plane().fit_minimal(pts, np.array([[0, 1, 2], [0, 3, 4]]))
    assert status.tolist() == [K.STATUS_DEGENERATE, K.STATUS_OK]
    _, status = Sphere().fit_minimal(np.vstack([pts[[0, 3, 4]], [[1, 1, 0]]]), np.array([[0, 1, 2, 3]]))
    assert status.tolist() == [K.STATUS_DEGENERATE]
    _, status = Line3D().fit_minimal(pts[[0, 0]], np.array([[0, 1]]))
    assert status.tolist() == [K.STATUS_DEGENERATE]
    corr = np.hstack([pts, pts + 1.0])
    _, status = RigidTransform().fit_minimal(corr, np.array([[0, 1, 2], [0, 3, 4]]))
    assert status.tolist() == [K.STATUS_DEGENERATE, K.STATUS_OK]


def test_edge_length_pretest() -> None:
    src = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    stretched = np.hstack([src, src * 1.5])
    same = np.hstack([src, src + 2.0])
    for data, want in ((stretched, K.STATUS_PRETEST), (same, K.STATUS_OK)):
        _, status = RigidTransform(edge_ratio=0.9).fit_minimal(data, np.array([[0, 1, 2]]))
        assert status.tolist() == [want]
    _, status = RigidTransform(edge_ratio=0.0).fit_minimal(stretched, np.array([[0, 1, 2]]))
    assert status.tolist() == [K.STATUS_OK]


def test_all_collinear_data_is_refused_for_a_plane() -> None:
    t = np.linspace(0, 1, 100)[:, None]
    with pytest.raises(DegenerateDataError, match=r"all 100 points are collinear"):
        fit_plane(t * np.array([1.0, 2.0, 3.0]), 0.01)


def test_spread_from_the_gram_matrix_equals_the_svd_and_falls_back_near_degeneracy() -> None:
    from registration.robust.models import _spread

    rng = np.random.default_rng(3)
    cases = [
        rng.uniform(-50, 50, size=(8000, 6)) + 1000.0,  # far from the origin: the mean is removed first
        rng.normal(size=(300, 6)) * np.array([100.0, 1.0, 1e-3, 1.0, 1.0, 1.0]),  # 1e-5 of the largest
        np.c_[rng.uniform(size=(50, 2)), np.zeros(50), rng.uniform(size=(50, 3))],  # coplanar source
        np.c_[np.outer(np.linspace(0, 1, 40), [1.0, 2.0, 3.0]), rng.uniform(size=(40, 3))],  # collinear
    ]
    for data in cases:
        for off in (0, 3):
            block = data[:, off : off + 3]
            want = np.linalg.svd(block - block.mean(axis=0), compute_uv=False)
            sv, top = _spread(data, off, 3)
            assert top == sv[0]
            # relative to the largest: the degeneracy tests compare sv[1] and sv[2] to 1e-9 of it
            np.testing.assert_allclose(sv, want, rtol=1e-7, atol=1e-12 * want[0])
    flat = rng.normal(size=(100, 2)) * np.array([3.0, 0.5])  # the generic (not 3-column) path
    np.testing.assert_allclose(_spread(flat)[0], np.linalg.svd(flat - flat.mean(axis=0), compute_uv=False),
                               rtol=1e-10)
    with pytest.raises(DegenerateDataError, match=r"all 40 source points are collinear"):
        RigidTransform().prepare(cases[3])


def test_rigid_column_kernels_give_the_row_kernels_numbers() -> None:
    """The by-column rigid evaluation the estimator uses below the parallel size must give
    exactly the row kernels' count, MSAC sum and residuals (the same chunks, the same order)."""
    rng = np.random.default_rng(8)
    for n in (1, 5, 63, 64, 65, 1000, 8191):
        data = rng.normal(size=(n, 6)) * rng.uniform(0.01, 100.0)
        p = rng.normal(size=12)
        cols = np.ascontiguousarray(data.T)
        for thr_sq in (0.0, 1e-4, 1.0, np.inf):
            got = K.rigid_truncated_eval_cols(p, cols, thr_sq, np.empty(n))
            assert got == K.truncated_eval_serial(K.RIGID, p, data, thr_sq)
            assert got == K.truncated_eval(K.RIGID, p, data, thr_sq)
        want, out = np.empty(n), np.empty(n)
        K.residuals_sq_all_serial(K.RIGID, p, data, want)
        K.rigid_residuals_sq_cols(p, cols, out)
        np.testing.assert_array_equal(out, want)


class _FixedBoundSampler:
    """Uniform draws whose own stopping bound, asked every batch, is always ``bound``."""

    has_own_bound = True
    bound_each_batch = True

    def __init__(self, bound: float) -> None:
        self.bound = bound

    def start(self, n: int, s: int, rng: np.random.Generator) -> _FixedBoundSampler:
        self.n, self.s, self.rng = n, s, rng
        return self

    def draw(self, count: int) -> np.ndarray:
        return np.stack([self.rng.choice(self.n, self.s, replace=False) for _ in range(count)])

    def stopping_bound(self, inlier_mask: np.ndarray, confidence: float) -> float:
        return self.bound


def test_a_sampler_bound_asked_between_batches_ends_the_run_near_it() -> None:
    s = synthetic.plane_points(2000, 0.5, 0.005, seed=24)
    for bound in (1000, 1500, 3000):
        r = ransac(s.data, Plane(), 0.02, sampler=_FixedBoundSampler(bound), local_optimizer=False, seed=0)
        assert r.stop_reason is StopReason.CONFIDENCE
        # batches double (32, 64, ...) while the bound is far; the last one is cut to end at
        # the bound (at least 32 samples), not a doubled batch past it (1,000 ran 2,016 before)
        assert bound <= r.num_iterations < bound + 32


def test_no_consensus_is_an_error() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(NoConsensusError, match=r"need 500"):
        ransac(rng.uniform(size=(600, 3)), Plane(), 0.001, min_inliers=500, seed=0,
               stopping=StoppingCriteria(max_iterations=200))


def test_sequential_extraction_finds_every_wall_of_a_room() -> None:
    room = synthetic.room_points(3000, 0.005, outliers=2000, seed=30)
    planes = fit_planes(room.data, 0.02, min_support=1000, max_planes=10, seed=7)
    assert len(planes) == 6
    truth = np.asarray(room.model)
    matched = set()
    for p in planes:
        errs = [normal_angle_deg(p.model, t) + 10 * abs(abs(p.model[3]) - abs(t[3])) for t in truth]
        best = int(np.argmin(errs))
        assert errs[best] < 0.5
        matched.add(best)
        labels = np.asarray(room.inlier_mask)[p.inliers]
        assert (labels == best).mean() > 0.97  # its inliers are that wall's points
    assert matched == set(range(6))
    sizes = [p.num_inliers for p in planes]
    all_idx = np.concatenate([p.inliers for p in planes])
    assert len(np.unique(all_idx)) == len(all_idx)  # no point belongs to two planes
    assert sizes[0] >= 2900


def _signature(r) -> tuple:  # type: ignore[no-untyped-def]
    return (r.params.tobytes(), r.inliers.tobytes(), r.sample.tobytes(), r.num_iterations,
            r.num_verify_rejected, r.num_points_evaluated, r.score)


@pytest.mark.parametrize("verifier", [None, "sprt", "tdd"])
def test_same_seed_same_result_whatever_the_threads(verifier: str | None) -> None:
    s = synthetic.correspondences(3000, 0.9, 0.01, seed=31)
    model = RigidTransform(edge_ratio=0.9)
    runs = []
    before = numba.get_num_threads()
    try:
        for threads in (1, numba.config.NUMBA_NUM_THREADS, 1):
            numba.set_num_threads(threads)
            runs.append(_signature(ransac(s.data, model, 0.04, verifier=verifier, seed=42)))
    finally:
        numba.set_num_threads(before)
    assert runs[0] == runs[1] == runs[2]
    other = _signature(ransac(s.data, model, 0.04, verifier=verifier, seed=43))
    assert other[2] != runs[0][2]  # another seed draws other samples


@pytest.mark.parametrize("rigid", [False, True])
@pytest.mark.parametrize("verifier", [None, "sprt"])
def test_parallel_and_serial_kernels_agree(verifier: str | None, rigid: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The engine picks serial or parallel kernels by the amount of work; the numbers match
    (for rigid models the serial evaluations also read the data by column)."""
    if rigid:
        s = synthetic.correspondences(20_000, 0.8, 0.01, seed=34)
        model, thr = RigidTransform(edge_ratio=0.9), 0.04
    else:
        s = synthetic.plane_points(20_000, 0.8, 0.01, seed=34)
        model, thr = Plane(), 0.03
    runs = []
    for min_work in (0, 1 << 62):  # everything parallel, then everything serial
        monkeypatch.setattr(K, "PARALLEL_MIN_WORK", min_work)
        monkeypatch.setattr(K, "PARALLEL_MIN_BATCH_WORK", min_work)
        runs.append(_signature(ransac(s.data, model, thr, verifier=verifier, seed=5)))
    assert runs[0] == runs[1]


def test_generator_seed_is_used_as_given() -> None:
    s = synthetic.plane_points(2000, 0.5, 0.01, seed=32)
    a = fit_plane(s.data, 0.03, seed=np.random.default_rng(9))
    b = fit_plane(s.data, 0.03, seed=np.random.default_rng(9))
    assert _signature(a) == _signature(b)


def test_result_is_immutable() -> None:
    s = synthetic.plane_points(500, 0.2, 0.01, seed=33)
    r = fit_plane(s.data, 0.03, seed=0)
    with pytest.raises(AttributeError):
        r.score = 0.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        r.inliers[0] = 5
    with pytest.raises(ValueError):
        r.model[0] = 1.0
    with pytest.raises(AttributeError, match="rigid"):
        _ = r.transformation
    assert r.summary()["stop_reason"] == r.stop_reason.value
