"""Every model recovered under every scorer and sampler, on synthetic data with known inliers."""

from __future__ import annotations

import numpy as np
import pytest

from registration import estimate_rigid_transform, fit_line, fit_plane, fit_sphere, synthetic
from registration.robust import (
    Line2D,
    Plane,
    ProsacSampler,
    RigidTransform,
    StoppingCriteria,
    WeightedSampler,
    ransac,
)

from .conftest import assert_pose_close, normal_angle_deg

METHODS = ["ransac", "msac", "mlesac", "lmeds"]


def _outliers_for(method: str, wanted: float) -> float:
    return min(wanted, 0.4) if method == "lmeds" else wanted  # LMedS breaks down at 50 %


def _threshold(method: str, t: float) -> float | None:
    return None if method == "lmeds" else t


def _mask_agreement(found: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    tp = float((found & truth).sum())
    return tp / truth.sum(), tp / max(found.sum(), 1)


@pytest.mark.parametrize("method", METHODS)
def test_plane_recovered(method: str) -> None:
    s = synthetic.plane_points(4000, _outliers_for(method, 0.6), 0.01, seed=1)
    r = fit_plane(s.data, _threshold(method, 0.04), method=method, seed=2)
    assert normal_angle_deg(r.model, s.model) < 0.2
    a, b, c, d = r.model
    assert abs(np.linalg.norm([a, b, c]) - 1) < 1e-12
    # the same plane, whatever the sign: the offset matches for the matching normal orientation
    sign = np.sign(np.dot(r.model[:3], s.model[:3]))
    assert abs(sign * d - s.model[3]) < 0.02
    recall, precision = _mask_agreement(r.inlier_mask, s.inlier_mask)
    assert recall > 0.95 and precision > 0.95
    np.testing.assert_array_equal(np.flatnonzero(r.inlier_mask), r.inliers)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("dim", [2, 3])
def test_line_recovered(method: str, dim: int) -> None:
    s = synthetic.line_points(3000, _outliers_for(method, 0.6), 0.01, dim=dim, seed=3)
    r = fit_line(s.data, _threshold(method, 0.04), method=method, seed=4)
    point, direction = r.model
    true_point, true_dir = s.model
    assert point.shape == (dim,) and direction.shape == (dim,)
    assert abs(np.linalg.norm(direction) - 1) < 1e-12
    assert np.degrees(np.arccos(min(1.0, abs(direction @ true_dir)))) < 0.2
    # the true line's point lies on the estimated line
    v = true_point - point
    assert np.linalg.norm(v - (v @ direction) * direction) < 0.02
    recall, precision = _mask_agreement(r.inlier_mask, s.inlier_mask)
    assert recall > 0.95 and precision > 0.9


@pytest.mark.parametrize("method", METHODS)
def test_sphere_recovered(method: str) -> None:
    s = synthetic.sphere_points(3000, _outliers_for(method, 0.6), 0.01, seed=5)
    r = fit_sphere(s.data, _threshold(method, 0.04), method=method, seed=6)
    np.testing.assert_allclose(r.model, s.model, atol=0.02)
    recall, precision = _mask_agreement(r.inlier_mask, s.inlier_mask)
    assert recall > 0.95 and precision > 0.95


@pytest.mark.parametrize("method", METHODS)
def test_rigid_transform_recovered(method: str) -> None:
    s = synthetic.correspondences(2000, _outliers_for(method, 0.8), 0.01, seed=7)
    thr = _threshold(method, 0.05)
    r = estimate_rigid_transform(s.data[:, :3], s.data[:, 3:], thr, method=method, seed=8)  # type: ignore[arg-type]
    assert r.transformation.shape == (4, 4)
    np.testing.assert_allclose(r.transformation[3], [0, 0, 0, 1])
    assert_pose_close(r.transformation, s.model, rot_deg=0.2, trans=0.01)
    recall, precision = _mask_agreement(r.inlier_mask, s.inlier_mask)
    assert recall > 0.95 and precision > 0.95


def test_rigid_with_95_percent_outliers_and_edge_test() -> None:
    s = synthetic.correspondences(5000, 0.95, 0.01, seed=9)
    r = estimate_rigid_transform(s.data[:, :3], s.data[:, 3:], 0.04, seed=10)
    assert_pose_close(r.transformation, s.model, rot_deg=0.3, trans=0.01)
    assert r.num_pretest_rejected > r.num_hypotheses  # most outlier samples never reach a fit


def test_rigid_is_a_rotation_not_a_reflection() -> None:
    # A mirrored target: the best rigid motion must still be a proper rotation.
    rng = np.random.default_rng(0)
    src = rng.normal(size=(200, 3))
    tgt = src * np.array([1.0, 1.0, -1.0])
    res = estimate_rigid_transform(src, tgt, 10.0, seed=1, edge_length_ratio=0.0)
    assert np.linalg.det(res.transformation[:3, :3]) == pytest.approx(1.0)


def test_weighted_refit_of_rigid_transform() -> None:
    s = synthetic.correspondences(300, 0.0, 0.0, seed=11)
    model = RigidTransform()
    data = s.data.copy()
    data[:100, 3:] += 5.0  # corrupt a third, then give it zero weight
    w = np.ones(300)
    w[:100] = 0.0
    p = model.refit(data, w)
    assert p is not None
    np.testing.assert_allclose(model.decode(p), s.model, atol=1e-9)


@pytest.mark.parametrize("sampler", ["prosac", "weighted"])
def test_guided_samplers_recover_the_transform(sampler: str) -> None:
    s = synthetic.correspondences(3000, 0.9, 0.01, seed=12)
    rng = np.random.default_rng(13)
    # quality that is informative but noisy: inliers score higher on average
    quality = rng.normal(size=3000) + 2.0 * s.inlier_mask
    kw = {"quality": quality} if sampler == "prosac" else {"weights": np.exp(quality)}
    r = estimate_rigid_transform(s.data[:, :3], s.data[:, 3:], 0.04, sampler=sampler, seed=14, **kw)
    assert_pose_close(r.transformation, s.model, rot_deg=0.3, trans=0.01)
    uniform = estimate_rigid_transform(s.data[:, :3], s.data[:, 3:], 0.04, seed=14)
    # informed sampling needs far fewer hypotheses than uniform sampling
    assert r.num_iterations < uniform.num_iterations / 3


def test_prosac_with_ideal_ordering_stops_early() -> None:
    s = synthetic.plane_points(5000, 0.8, 0.005, seed=15)
    data = Plane().prepare(s.data)
    quality = s.inlier_mask.astype(float)
    r = ransac(data, Plane(), 0.02, sampler=ProsacSampler(quality=quality), seed=16)
    u = ransac(data, Plane(), 0.02, seed=16)
    assert normal_angle_deg(r.model, s.model) < 0.2
    assert r.num_iterations * 10 < u.num_iterations


def test_prosac_draws_from_the_best_points_first() -> None:
    run = ProsacSampler(quality=np.arange(1000.0)).start(1000, 3, np.random.default_rng(0))
    first = run.draw(20)
    # the first sample is the three best points; each early stage adds the next best point,
    # and every sample of a stage contains that stage's newest point
    assert set(first[0].tolist()) == {997, 998, 999}
    newest = first.min(axis=1)
    assert (np.diff(newest) <= 0).all()
    assert first.min() >= 1000 - 3 - 20
    assert all(len(set(row)) == 3 for row in first.tolist())
    later = run.draw(100_000)
    assert later.min() < 500  # the sampling set widens to the whole data


def test_weighted_sampler_respects_zero_weights() -> None:
    w = np.zeros(100)
    w[[3, 17, 42, 77]] = 1.0
    run = WeightedSampler(weights=w).start(100, 3, np.random.default_rng(0))
    rows = run.draw(500)
    assert set(np.unique(rows)) <= {3, 17, 42, 77}
    assert (np.sort(rows, axis=1)[:, 1:] != np.sort(rows, axis=1)[:, :-1]).all()


def test_user_defined_model_without_kernel() -> None:
    """A model written in numpy only (no compiled kernel) runs through the same loop."""

    class Offset1D:
        name = "offset"
        sample_size = 1
        num_params = 1
        residual_dof = 1
        kind = None

        def prepare(self, data):  # type: ignore[no-untyped-def]
            return np.ascontiguousarray(np.asarray(data, dtype=float).reshape(-1, 1))

        def fit_minimal(self, data, samples):  # type: ignore[no-untyped-def]
            return data[samples[:, 0]].copy(), np.zeros(samples.shape[0], dtype=np.int8)

        def residuals(self, params, data):  # type: ignore[no-untyped-def]
            return np.abs(data[:, 0] - params[0])

        def refit(self, data, weights=None):  # type: ignore[no-untyped-def]
            return np.array([np.average(data[:, 0], weights=weights)])

        def decode(self, params):  # type: ignore[no-untyped-def]
            return float(params[0])

    rng = np.random.default_rng(0)
    x = np.concatenate([3.0 + rng.normal(0, 0.01, 300), rng.uniform(-100, 100, 700)])
    for verifier in (None, "sprt", "tdd"):
        r = ransac(x, Offset1D(), 0.05, verifier=verifier, seed=1,
                   stopping=StoppingCriteria(max_iterations=2000))
        assert abs(r.model - 3.0) < 0.005
        assert 290 <= r.num_inliers <= 310


def test_line2d_kernel_and_numpy_residuals_agree() -> None:
    s = synthetic.line_points(500, 0.3, 0.01, dim=2, seed=17)
    r = fit_line(s.data, 0.04, seed=18)
    res = Line2D().residuals(np.asarray(r.params), Line2D().prepare(s.data))
    point, direction = r.model
    v = s.data - point
    expected = np.abs(v[:, 0] * direction[1] - v[:, 1] * direction[0])
    np.testing.assert_allclose(res, expected, atol=1e-12)
