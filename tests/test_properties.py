"""Property tests (hypothesis): exact recovery on noise-free data, valid samples, sane residuals."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from registration import synthetic
from registration.robust import Plane, RigidTransform, Sphere
from registration.robust.sampling import floyd_samples

seeds = st.integers(min_value=0, max_value=2**32 - 1)


@settings(max_examples=50, deadline=None)
@given(seed=seeds, n=st.integers(min_value=3, max_value=60))
def test_kabsch_recovers_any_rigid_motion(seed: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(n, 3)) * rng.uniform(0.1, 100)
    if np.linalg.svd(src - src.mean(0), compute_uv=False)[1] < 1e-6 * np.abs(src).max():
        return  # collinear draws do not determine a rotation
    t = np.eye(4)
    t[:3, :3] = synthetic.random_rotation(rng)
    t[:3, 3] = rng.normal(size=3) * 50
    tgt = src @ t[:3, :3].T + t[:3, 3]
    model = RigidTransform()
    p = model.refit(np.hstack([src, tgt]))
    assert p is not None
    est = model.decode(p)
    np.testing.assert_allclose(est, t, atol=1e-6 * max(1.0, np.abs(t).max()))
    assert np.linalg.det(est[:3, :3]) > 0


@settings(max_examples=50, deadline=None)
@given(seed=seeds)
def test_minimal_plane_and_sphere_fits_pass_through_their_sample(seed: int) -> None:
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(4, 3))
    params, status = Plane().fit_minimal(pts, np.array([[0, 1, 2]]))
    if status[0] == 0:
        np.testing.assert_allclose(pts[:3] @ params[0, :3] + params[0, 3], 0.0, atol=1e-9)
        assert abs(np.linalg.norm(params[0, :3]) - 1) < 1e-12
    params, status = Sphere().fit_minimal(pts, np.array([[0, 1, 2, 3]]))
    if status[0] == 0:
        r = np.linalg.norm(pts - params[0, :3], axis=1)
        np.testing.assert_allclose(r, params[0, 3], rtol=1e-6, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(seed=seeds, n=st.integers(min_value=4, max_value=50), s=st.integers(min_value=1, max_value=4))
def test_floyd_samples_are_distinct_and_in_range(seed: int, n: int, s: int) -> None:
    rows = floyd_samples(np.random.default_rng(seed), n, 200, s)
    assert rows.min() >= 0 and rows.max() < n
    srt = np.sort(rows, axis=1)
    assert (srt[:, 1:] != srt[:, :-1]).all()


def test_floyd_samples_are_uniform() -> None:
    rows = floyd_samples(np.random.default_rng(0), 10, 100_000, 3)
    counts = np.bincount(rows.ravel(), minlength=10)
    assert np.abs(counts / counts.sum() - 0.1).max() < 0.003
    # Floyd's algorithm draws uniform *sets* (positions within a row are not exchangeable):
    # every one of the C(10, 3) = 120 sets is equally likely
    srt = np.sort(rows, axis=1)
    sets = np.unique(srt[:, 0] * 100 + srt[:, 1] * 10 + srt[:, 2], return_counts=True)[1]
    assert sets.size == 120
    assert np.abs(sets / sets.sum() - 1 / 120).max() < 0.0015


@settings(max_examples=30, deadline=None)
@given(seed=seeds)
def test_residuals_are_distances(seed: int) -> None:
    s = synthetic.plane_points(100, 0.5, 0.0, seed=seed)
    model = Plane()
    res = model.residuals(np.asarray(s.model, dtype=float), model.prepare(s.data))
    assert (res >= 0).all()
    np.testing.assert_allclose(res[s.inlier_mask], 0.0, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(seed=seeds, noise=st.sampled_from([0.0, 0.01, 0.3]), mirrored=st.booleans())
def test_closed_form_three_point_kabsch_equals_the_svd_solution(seed: int, noise: float, mirrored: bool) -> None:
    from registration.robust import _kernels as K

    rng = np.random.default_rng(seed)
    src = rng.normal(size=(3, 3))
    tgt = src @ synthetic.random_rotation(rng).T + rng.normal(size=3) + rng.normal(0, noise, (3, 3))
    if mirrored:
        tgt = tgt * np.array([1.0, 1.0, -1.0])
    closed, svd = np.empty(12), np.empty(12)
    assert K._kabsch3(np.hstack([src, tgt]), np.arange(3), closed)
    assert K.kabsch(src, np.ascontiguousarray(tgt), np.ones(3), svd)
    np.testing.assert_allclose(closed, svd, atol=1e-9)
