"""Global estimation on correspondences: the compatibility graph and sampler, and correspondence
RANSAC at inlier ratios where uniform sampling is hopeless."""

from __future__ import annotations

import numpy as np
import pytest

from registration import InvalidInputError, NoConsensusError, synthetic
from registration.global_registration import (
    CompatibilitySampler,
    compatibility_graph,
    estimate_global_transform,
    pose_hypotheses,
)
from registration.matching import Correspondences

from .conftest import assert_pose_close, rotation_error_deg


def _corr(n: int) -> Correspondences:
    idx = np.arange(n, dtype=np.int64)
    return Correspondences(idx, idx, np.zeros(n), np.zeros(n))


def test_compatibility_graph_matches_brute_force() -> None:
    s = synthetic.correspondences(300, 0.7, 0.01, seed=1)
    src, tgt = s.data[:, :3], s.data[:, 3:]
    indptr, indices = compatibility_graph(src, tgt, 0.05)
    ds = np.linalg.norm(src[:, None] - src[None], axis=2)
    dt = np.linalg.norm(tgt[:, None] - tgt[None], axis=2)
    want = (np.abs(ds - dt) <= 0.05) & ~np.eye(300, dtype=bool)
    for i in range(300):
        np.testing.assert_array_equal(indices[indptr[i]:indptr[i + 1]], np.flatnonzero(want[i]))
    # inliers are compatible with (nearly) all other inliers
    inl = np.flatnonzero(s.inlier_mask)
    deg_in = want[np.ix_(inl, inl)].sum(axis=1)
    assert np.median(deg_in) >= len(inl) - 2


def test_compatibility_graph_is_exact_near_the_tolerance_at_street_scale() -> None:
    """The square-root-free test agrees with ``| |s_i - s_j| - |t_i - t_j| | <= tol`` on 100 m
    scenes whose length differences crowd about the tolerance (pairs within 1e-9 m of it, where
    either rounding may fall, are left out)."""
    rng = np.random.default_rng(4)
    src = rng.uniform(-50.0, 50.0, (400, 3))
    tgt = src + rng.normal(0.0, 0.2, (400, 3))  # length differences of about the tolerance
    tol = 0.3
    indptr, indices = compatibility_graph(src, tgt, tol)
    gap = np.abs(np.linalg.norm(src[:, None] - src[None], axis=2) - np.linalg.norm(tgt[:, None] - tgt[None], axis=2))
    want = (gap <= tol) & ~np.eye(400, dtype=bool)
    got = np.zeros_like(want)
    got[np.repeat(np.arange(400), np.diff(indptr)), indices] = True
    clear = np.abs(gap - tol) > 1e-9
    assert 0.2 < want.mean() < 0.8  # many pairs on both sides of the tolerance
    np.testing.assert_array_equal(got[clear], want[clear])
    np.testing.assert_array_equal(got, got.T)


def test_compatibility_sampler_draws_compatible_triples() -> None:
    s = synthetic.correspondences(2000, 0.95, 0.01, seed=2)
    smp = CompatibilitySampler(source_points=s.data[:, :3], target_points=s.data[:, 3:], tolerance=0.05)
    run = smp.start(2000, 3, np.random.default_rng(0))
    rows = run.draw(5000)
    indptr, indices = compatibility_graph(s.data[:, :3], s.data[:, 3:], 0.05)
    adj = {i: set(indices[indptr[i]:indptr[i + 1]].tolist()) for i in range(2000)}
    ok = [r[1] in adj[r[0]] and r[2] in adj[r[0]] and r[2] in adj[r[1]] for r in rows.tolist()]
    assert np.mean(ok) > 0.95
    all_in = s.inlier_mask[rows].all(axis=1).mean()
    assert all_in > 100 * 0.05**3  # far above uniform sampling's odds
    # its stopping bound uses its own odds: far fewer draws than uniform sampling needs
    bound = run.stopping_bound(s.inlier_mask, 0.999)
    assert bound is not None and bound < 2000


def test_compatibility_bound_trusts_the_share_of_all_inlier_draws_once_enough_are_seen() -> None:
    """The analytic odds ignore that a draw retries until its two neighbours are compatible; the
    share of all-inlier draws seen so far (less 1.65 of its standard deviations) is the larger
    estimate here, and it is only used once 8 all-inlier draws exist."""
    from registration.global_registration import _all_inlier_probability
    from registration.robust import iteration_bound

    s = synthetic.correspondences(3000, 0.98, 0.01, extent=20.0, seed=9)
    smp = CompatibilitySampler(source_points=s.data[:, :3], target_points=s.data[:, 3:], tolerance=0.05)
    run = smp.start(3000, 3, np.random.default_rng(0))
    mask = s.inlier_mask
    analytic = iteration_bound(_all_inlier_probability(run.prob, run.indptr, run.indices, mask) ** (1 / 3), 3, 0.999)
    assert run.stopping_bound(mask, 0.999) == analytic  # nothing drawn yet
    rows = np.concatenate([run.draw(4000), run.draw(4000)])
    seen = int(mask[rows].all(axis=1).sum())
    assert seen >= 8, seen
    empirical = iteration_bound(((seen - 1.65 * seen**0.5) / rows.shape[0]) ** (1 / 3), 3, 0.999)
    assert empirical < analytic  # the retries make all-inlier draws likelier than the analytic odds
    assert run.stopping_bound(mask, 0.999) == pytest.approx(empirical)
    good = mask[rows].all(axis=1)
    run.drawn = [np.concatenate([rows[good][:7], rows[~good]])]  # 7 all-inlier draws: not enough
    assert run.stopping_bound(mask, 0.999) == analytic


@pytest.mark.parametrize("ratio", [0.05, 0.01])
def test_global_estimate_at_low_inlier_ratios(ratio: float) -> None:
    n = 4000
    s = synthetic.correspondences(n, 1.0 - ratio, 0.01, extent=20.0, seed=3)
    r = estimate_global_transform(s.data[:, :3], s.data[:, 3:], _corr(n), 0.04, seed=4, sampler="compatibility",
                                  graph_size=n)
    assert_pose_close(r.transformation, s.model, rot_deg=0.5, trans=0.03)
    assert r.num_inliers >= 0.9 * s.inlier_mask.sum()
    if ratio == 0.01:
        # 20,000 uniform samples rarely hold three of the 40 inliers: the graph makes the difference
        assert r.num_iterations < 20_000
        try:
            uniform = estimate_global_transform(s.data[:, :3], s.data[:, 3:], _corr(n), 0.04, seed=4,
                                                sampler="uniform", max_iterations=20_000)
        except NoConsensusError:
            return
        assert uniform.num_inliers < 0.5 * r.num_inliers


def test_an_infinite_graph_bound_runs_on_to_the_iteration_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    """The graph's odds of an all-inlier draw can be 0 (its bound infinite): the batch size was
    then ceil(inf), an OverflowError out of register() (a simulated street at 6 cm voxels). The
    run goes on to its limit instead and returns its best model."""
    from registration import global_registration

    monkeypatch.setattr(global_registration._CompatibilityRun, "stopping_bound", lambda self, mask, conf: float("inf"))
    n = 2000
    s = synthetic.correspondences(n, 0.95, 0.01, extent=20.0, seed=3)
    r = estimate_global_transform(s.data[:, :3], s.data[:, 3:], _corr(n), 0.04, seed=4, sampler="compatibility",
                                  graph_size=n, max_iterations=600)
    assert r.stop_reason.value == "max_iterations" and r.num_iterations >= 600
    assert_pose_close(r.transformation, s.model, rot_deg=0.5, trans=0.03)


def test_auto_sampler_falls_back_to_the_graph_when_uniform_sampling_cannot_finish() -> None:
    n = 3000
    easy = synthetic.correspondences(n, 0.7, 0.01, seed=6)
    r = estimate_global_transform(easy.data[:, :3], easy.data[:, 3:], _corr(n), 0.04, seed=1)
    assert r.sampler == "UniformSampler" and r.stop_reason.value == "confidence"
    hard = synthetic.correspondences(n, 0.99, 0.01, extent=20.0, seed=7)
    r = estimate_global_transform(hard.data[:, :3], hard.data[:, 3:], _corr(n), 0.04, seed=1, graph_size=n)
    assert r.sampler == "CompatibilitySampler"
    assert_pose_close(r.transformation, hard.model, rot_deg=0.5, trans=0.03)


def test_graph_on_the_best_candidates_scores_all_correspondences() -> None:
    n = 3000
    s = synthetic.correspondences(n, 0.98, 0.01, extent=20.0, seed=8)
    quality = np.where(s.inlier_mask, 1.0, 0.0) + np.random.default_rng(0).random(n)  # inliers rank high
    corr = Correspondences(np.arange(n), np.arange(n), np.zeros(n), quality)
    r = estimate_global_transform(s.data[:, :3], s.data[:, 3:], corr, 0.04, seed=2, sampler="compatibility",
                                  graph_size=500)
    assert_pose_close(r.transformation, s.model, rot_deg=0.5, trans=0.03)
    assert r.num_inliers >= 0.95 * s.inlier_mask.sum()  # inliers outside the graph are counted too


def test_graph_candidates_rank_inliers_first_whatever_the_feature_quality() -> None:
    """The graph's candidates are the correspondences most compatible with a random probe of
    them (inliers agree with every inlier probed), not the best by feature quality: with a
    quality that favours the outliers the 1 % of inliers still make the graph, and the estimate
    finds the pose through it."""
    from registration.global_registration import graph_candidates

    n = 6000
    s = synthetic.correspondences(n, 0.99, 0.01, extent=20.0, seed=11)
    quality = np.where(s.inlier_mask, 0.0, 1.0)  # every outlier looks better than every inlier
    src, tgt = s.data[:, :3], s.data[:, 3:]
    picked = graph_candidates(src, tgt, quality, 0.08, 600, np.random.default_rng(0))
    assert picked.shape == (600,) and np.all(np.diff(picked) > 0)
    inl = s.inlier_mask.sum()
    assert s.inlier_mask[picked].sum() >= 0.9 * inl, (s.inlier_mask[picked].sum(), inl)
    assert not s.inlier_mask[np.argsort(-quality, kind="stable")[:600]].any()
    again = graph_candidates(src, tgt, quality, 0.08, 600, np.random.default_rng(0))
    np.testing.assert_array_equal(picked, again)  # seeded: the same probe, the same candidates
    np.testing.assert_array_equal(graph_candidates(src[:500], tgt[:500], quality[:500], 0.08, 600,
                                                   np.random.default_rng(0)), np.arange(500))
    with pytest.raises(InvalidInputError, match="by_quality_share"):
        graph_candidates(src, tgt, quality, 0.08, 600, np.random.default_rng(0), by_quality_share=1.5)
    with pytest.raises(InvalidInputError, match="qualities"):
        graph_candidates(src, tgt, quality[:10], 0.08, 600, np.random.default_rng(0))
    with pytest.raises(InvalidInputError, match="finite qualities, got 1 NaN"):
        graph_candidates(src, tgt, np.where(np.arange(n) == 7, np.nan, quality), 0.08, 600, np.random.default_rng(0))
    corr = Correspondences(np.arange(n), np.arange(n), np.zeros(n), quality)
    for seed in range(8):  # (seed 2 once met SPRT's deadlock: see test_engine)
        r = estimate_global_transform(src, tgt, corr, 0.04, seed=seed, sampler="compatibility", graph_size=600)
        assert_pose_close(r.transformation, s.model, rot_deg=0.5, trans=0.03)


def test_best_rows_are_the_head_of_a_stable_lexicographic_sort() -> None:
    """graph_candidates picks its nodes by partition, not by sorting: the same rows as the first
    k of ``np.lexsort`` (larger keys first, ties in row order), on keys full of ties."""
    from registration.global_registration import _best

    rng = np.random.default_rng(5)
    for trial in range(400):
        m = int(rng.integers(1, 300))
        k = int(rng.integers(0, m + 2))
        counts = rng.integers(0, int(rng.integers(1, 12)), m)
        quality = rng.integers(0, 4, m).astype(float) if trial % 2 else rng.random(m)
        quality[rng.random(m) < 0.2] = -0.0 if trial % 3 else 0.0  # signed zeros tie
        rows = np.sort(rng.choice(1000, m, replace=False))
        want = rows[np.lexsort((-quality, -counts))[:k]]
        got = _best(rows, (counts, quality), k)
        np.testing.assert_array_equal(np.sort(got), np.sort(want))
        assert got.size == min(k, m)
        want1 = rows[np.argsort(-quality, kind="stable")[:k]]
        np.testing.assert_array_equal(np.sort(_best(rows, (quality,), k)), np.sort(want1))


def test_global_estimate_errors() -> None:
    s = synthetic.correspondences(100, 0.5, 0.01, seed=5)
    with pytest.raises(InvalidInputError, match=r"at least 3 correspondences, got 2"):
        estimate_global_transform(s.data[:, :3], s.data[:, 3:], _corr(2), 0.04)
    with pytest.raises(InvalidInputError, match=r"index past the clouds"):
        estimate_global_transform(s.data[:50, :3], s.data[:, 3:], _corr(100), 0.04)
    with pytest.raises(InvalidInputError, match=r"unknown sampler 'magic'"):
        estimate_global_transform(s.data[:, :3], s.data[:, 3:], _corr(100), 0.04, sampler="magic")
    with pytest.raises(InvalidInputError, match=r"tolerance must be positive"):
        compatibility_graph(s.data[:, :3], s.data[:, 3:], 0.0)


def _two_motions(seed: int, n_a: int, n_b: int, n_out: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Correspondences of which ``n_a`` follow one rigid motion, ``n_b`` another and ``n_out``
    none; (source, target, motion a, motion b)."""
    rng = np.random.default_rng(seed)
    motions = []
    for _ in range(2):
        t = np.eye(4)
        t[:3, :3] = synthetic.random_rotation(rng)
        t[:3, 3] = rng.uniform(-2.0, 2.0, 3)
        motions.append(t)
    src = rng.uniform(-5.0, 5.0, (n_a + n_b + n_out, 3))
    tgt = rng.uniform(-5.0, 5.0, src.shape)
    for t, rows in ((motions[0], slice(0, n_a)), (motions[1], slice(n_a, n_a + n_b))):
        tgt[rows] = src[rows] @ t[:3, :3].T + t[:3, 3] + rng.normal(0.0, 0.01, (rows.stop - rows.start, 3))
    return src, tgt, motions[0], motions[1]


def test_pose_hypotheses_return_each_supported_motion_best_first() -> None:
    """Two motions planted among 90 % outliers: the best supported first, the second as a
    distinct pose of its own (correspondence RANSAC returns only the first)."""
    src, tgt, t_a, t_b = _two_motions(5, 60, 40, 900)
    found = pose_hypotheses(src, tgt, _corr(len(src)), 0.05, count=8, samples=20_000, separation=0.3, seed=0)
    assert 2 <= len(found) <= 8
    (pose_a, n_a), (pose_b, n_b) = found[0], found[1]
    # refitted to all their inliers: far closer than a fit to three noisy points comes
    assert_pose_close(pose_a, t_a, rot_deg=0.05, trans=0.005)
    assert_pose_close(pose_b, t_b, rot_deg=0.05, trans=0.005)
    assert 55 <= n_a <= 62 and 36 <= n_b <= 42
    counts = [n for _, n in found]
    assert counts == sorted(counts, reverse=True)
    for pose, n in found:  # each count is the returned pose's own
        moved = src @ pose[:3, :3].T + pose[:3, 3]
        assert n == int((np.linalg.norm(moved - tgt, axis=1) <= 0.05).sum())
    again = pose_hypotheses(src, tgt, _corr(len(src)), 0.05, count=8, samples=20_000, separation=0.3, seed=0)
    assert all(np.array_equal(p, q) and m == n for (p, m), (q, n) in zip(found, again, strict=True))
    assert len(pose_hypotheses(src, tgt, _corr(len(src)), 0.05, count=1, separation=0.3, seed=0)) == 1


def test_pose_hypotheses_keep_poses_apart() -> None:
    """Every pair of poses returned differs by the rotation or the separation asked."""
    src, tgt, _, _ = _two_motions(6, 50, 30, 500)
    found = pose_hypotheses(src, tgt, _corr(len(src)), 0.05, count=20, samples=5000, separation=0.5,
                            min_rotation_deg=10.0, seed=1)
    for i, (p, _) in enumerate(found):
        for q, _ in found[:i]:
            assert rotation_error_deg(p[:3, :3], q[:3, :3]) > 10.0 or np.linalg.norm(p[:3, 3] - q[:3, 3]) > 0.5


def test_pose_hypotheses_on_too_few_correspondences_and_bad_arguments() -> None:
    src = np.zeros((2, 3))
    assert pose_hypotheses(src, src, _corr(2), 0.05, separation=0.3) == []
    s = synthetic.correspondences(50, 0.5, 0.01, seed=3)
    a, b = s.data[:, :3], s.data[:, 3:]
    with pytest.raises(InvalidInputError, match=r"threshold and separation > 0, got -1\.0 and 0\.3"):
        pose_hypotheses(a, b, _corr(50), -1.0, separation=0.3)
    with pytest.raises(InvalidInputError, match=r"count >= 1, samples >= 1 and graph_size >= 3, got 0, 10 and 1500"):
        pose_hypotheses(a, b, _corr(50), 0.05, count=0, samples=10, separation=0.3)
    with pytest.raises(InvalidInputError, match=r"integers count >= 1.*got 2\.5, 20000 and 1500"):
        pose_hypotheses(a, b, _corr(50), 0.05, count=2.5, separation=0.3)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match=r"min_rotation_deg in \[0, 180\], got nan"):
        pose_hypotheses(a, b, _corr(50), 0.05, separation=0.3, min_rotation_deg=float("nan"))
    with pytest.raises(InvalidInputError, match=r"index past the clouds \(40 source, 50 target points\)"):
        pose_hypotheses(a[:40], b, _corr(50), 0.05, separation=0.3)


def test_pose_hypotheses_without_a_compatible_triple_is_empty() -> None:
    """Correspondences whose lengths agree nowhere (a tolerance far below their spread) leave
    the graph without a seed of degree 2: no pose, no error."""
    rng = np.random.default_rng(9)
    src, tgt = rng.uniform(-5, 5, (40, 3)), rng.uniform(-5, 5, (40, 3))
    assert pose_hypotheses(src, tgt, _corr(40), 1e-6, separation=0.3, seed=0) == []


def test_kabsch_is_the_least_squares_rotation_and_never_a_reflection() -> None:
    """Batched fits against an SVD by hand and scipy, on noisy, planar and mirrored sets."""
    from scipy.spatial.transform import Rotation

    from registration.global_registration import _kabsch

    rng = np.random.default_rng(10)
    src = rng.normal(size=(200, 5, 3))
    src[:50, :, 2] = 0.0  # planar sets: the smallest singular value is 0, a reflection fits as well
    tgt = np.empty_like(src)
    want = Rotation.random(200, random_state=11).as_matrix()
    for b in range(200):
        tgt[b] = src[b] @ want[b].T + rng.normal(0, 0.01, (5, 3)) + rng.normal(size=3)
    tgt[150:, :, 0] *= -1.0  # mirrored targets: the best proper rotation is still wanted
    rot, trans = _kabsch(src, tgt)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.einsum("bji,bjk->bik", rot, rot), np.broadcast_to(np.eye(3), rot.shape),
                               atol=1e-12)
    for b in range(200):
        cs, ct = src[b].mean(axis=0), tgt[b].mean(axis=0)
        ref, _ = Rotation.align_vectors(tgt[b] - ct, src[b] - cs)
        np.testing.assert_allclose(rot[b], ref.as_matrix(), atol=1e-9)
        np.testing.assert_allclose(trans[b], ct - rot[b] @ cs, atol=1e-9)
    assert rotation_error_deg(rot[10], want[10]) < 1.0  # and right where the data is a rotation
