"""FPFH descriptors: shape, invariance to rigid motion, isolated points, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from registration.errors import InvalidInputError
from registration.features import FPFH_DIM, compute_fpfh, valid_feature_mask
from registration.io import read_points
from registration.matching import match_features
from registration.preprocess import estimate_normals, voxel_downsample
from registration.synthetic import random_rotation, room_points


def _scene(seed: int = 0) -> np.ndarray:
    """A box room with a ball and a box in it, a little noise: varied local shape for FPFH."""
    rng = np.random.default_rng(seed)
    room = room_points(1500, 0.0, seed=seed).data
    ball = rng.normal(size=(1500, 3))
    ball = np.array([2.0, 1.5, 1.0]) + 0.6 * ball / np.linalg.norm(ball, axis=1, keepdims=True)
    size = np.array([1.0, 0.8, 0.6])
    box = rng.uniform(0, 1, size=(1500, 3)) * size  # the surface of a box: snap one coordinate
    axis = rng.integers(0, 3, size=1500)
    box[np.arange(1500), axis] = rng.integers(0, 2, size=1500) * size[axis]
    pts = np.vstack([room, ball, box + [4.0, 2.5, 0.0]])
    # noise: on exactly flat faces FPFH's choice of the pair's source point is a tie that
    # rounding decides, and the rounding differs once the cloud is moved
    return pts + rng.normal(0.0, 0.005, size=pts.shape)


def _rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.eye(4)
    t[:3, :3] = random_rotation(rng)
    t[:3, 3] = rng.uniform(-50, 50, size=3)
    return t


def test_fpfh_shape_dtype_and_normalisation() -> None:
    pts = _scene()
    normals = estimate_normals(pts, radius=0.25, orient_towards=np.array([3.0, 2.0, 1.5]))
    feats = compute_fpfh(pts, normals, radius=0.5)
    assert feats.shape == (pts.shape[0], FPFH_DIM) and feats.dtype == np.float32
    assert feats.flags.c_contiguous and np.isfinite(feats).all() and (feats >= 0).all()
    valid = valid_feature_mask(feats)
    assert valid.all()
    # open3d's normalisation: each of the three 11-bin histograms sums to 200
    np.testing.assert_allclose(feats.reshape(-1, 3, 11).sum(axis=2), 200.0, rtol=1e-4)
    np.testing.assert_array_equal(compute_fpfh(pts, normals, radius=0.5), feats)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fpfh_is_invariant_to_rigid_motion(seed: int) -> None:
    """The FPFH of a moved cloud (normals moved with it) equals the original's, up to FPFH's
    sign tie (see the module docstring of registration.features): every moved row is nearest
    to its own original row, apart from a few tenths of a percent."""
    pts = _scene(seed)
    normals = estimate_normals(pts, radius=0.25, orient_towards=np.array([3.0, 2.0, 1.5]))
    t = _rigid(seed)
    moved = pts @ t[:3, :3].T + t[:3, 3]
    feats = compute_fpfh(pts, normals, radius=0.5, max_nn=1000)
    moved_feats = compute_fpfh(moved, normals @ t[:3, :3].T, radius=0.5, max_nn=1000)
    diff = np.abs(moved_feats - feats)
    assert (diff.max(axis=1) < 2e-3).mean() > 0.75  # most rows: equal to float32 rounding
    assert np.linalg.norm(moved_feats - feats, axis=1).max() < 6.0  # the rest: a few pair flips
    corr = match_features(moved_feats, feats, mutual=False)
    assert (corr.target_idx == corr.source_idx).mean() > 0.99


def test_fpfh_invariance_through_the_pipeline() -> None:
    """Normals estimated on the moved cloud and oriented towards the moved viewpoint give
    features that still match the original's; oriented towards the unmoved viewpoint (a sign
    flip for many points) they do not."""
    pts = _scene(4)
    view = np.array([3.0, 2.0, 1.5])
    t = _rigid(4)
    moved = pts @ t[:3, :3].T + t[:3, 3]
    feats = compute_fpfh(pts, estimate_normals(pts, 0.25, orient_towards=view), radius=0.5)
    good = compute_fpfh(moved, estimate_normals(moved, 0.25, orient_towards=t[:3, :3] @ view + t[:3, 3]),
                        radius=0.5)
    recovered = match_features(good, feats, mutual=False).target_idx == np.arange(pts.shape[0])
    bad = compute_fpfh(moved, estimate_normals(moved, 0.25, orient_towards=view), radius=0.5)
    lost = match_features(bad, feats, mutual=False).target_idx == np.arange(pts.shape[0])
    assert recovered.mean() > 0.98  # measured 0.993
    assert lost.mean() < 0.6  # measured 0.42: the walls whose normals flipped no longer match


def test_isolated_points_get_zero_rows() -> None:
    rng = np.random.default_rng(6)
    cluster = rng.normal(0, 0.1, size=(200, 3))
    loners = np.array([[10.0, 0, 0], [0, 10.0, 0], [0, 0, -10.0]])
    pts = np.vstack([cluster, loners])
    normals = estimate_normals(pts, radius=0.2)
    feats = compute_fpfh(pts, normals, radius=0.3)
    valid = valid_feature_mask(feats)
    assert valid[:200].all() and not valid[200:].any()
    assert not feats[200:].any()


@pytest.mark.parametrize(("normals", "match"), [
    (np.tile([0.0, 0.0, 1.0], (4, 1)),
     r"normals must match points: got normals \(4, 3\) for points \(5, 3\)"),
    (np.tile([0.0, 0.0, 2.0], (5, 1)), r"must be unit vectors: 5 rows are not \(first at row 0, length 2\)"),
    (np.zeros((5, 3)), r"must be unit vectors: 5 rows are not \(first at row 0, length 0\)"),
    (np.tile([0.0, 0.0, math.nan], (5, 1)), r"normals contain 5 rows with NaN or inf"),
    (np.ones((5, 2)), r"normals must have shape \(N, 3\), got \(5, 2\)"),
])
def test_fpfh_rejects_bad_normals(normals: np.ndarray, match: str) -> None:
    pts = np.random.default_rng(0).normal(size=(5, 3))
    with pytest.raises(InvalidInputError, match=match):
        compute_fpfh(pts, normals, radius=1.0)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"radius": 0.0}, r"radius must be positive and finite, got 0.0"),
    ({"radius": -1.0}, r"radius must be positive and finite, got -1.0"),
    ({"radius": math.nan}, r"radius must be positive and finite, got nan"),
    ({"radius": "big"}, r"radius must be a number, got str"),
    ({"radius": 1.0, "max_nn": 0}, r"max_nn must be an integer >= 1, got 0"),
    ({"radius": 1.0, "max_nn": 2.5}, r"max_nn must be an integer >= 1, got 2.5"),
])
def test_fpfh_rejects_bad_parameters(kwargs: dict[str, object], match: str) -> None:
    pts = np.random.default_rng(0).normal(size=(5, 3))
    normals = np.tile([0.0, 0.0, 1.0], (5, 1))
    with pytest.raises(InvalidInputError, match=match):
        compute_fpfh(pts, normals, **kwargs)  # type: ignore[arg-type]


def test_fpfh_rejects_empty_and_nonfinite_points() -> None:
    with pytest.raises(InvalidInputError, match=r"points is empty \(0 rows\)"):
        compute_fpfh(np.zeros((0, 3)), np.zeros((0, 3)), radius=1.0)
    pts = np.array([[0.0, 0.0, 0.0], [np.inf, 0.0, 0.0]])
    with pytest.raises(InvalidInputError, match=r"points contain 1 rows with NaN or inf values"):
        compute_fpfh(pts, np.tile([0.0, 0.0, 1.0], (2, 1)), radius=1.0)


def test_valid_feature_mask_rejects_1d() -> None:
    with pytest.raises(InvalidInputError, match=r"features must have shape \(N, D\), got \(33,\)"):
        valid_feature_mask(np.zeros(33))


@pytest.mark.realdata
def test_kitti_fpfh(shared_data: Path) -> None:
    pts = voxel_downsample(read_points(shared_data / "kitti00_patchworkpp" / "000000.bin"), 0.3)
    feats = compute_fpfh(pts, estimate_normals(pts, radius=0.9), radius=1.5)
    assert feats.shape == (pts.shape[0], 33)
    valid = valid_feature_mask(feats)
    assert valid.mean() > 0.99  # a few isolated far returns only
    np.testing.assert_allclose(feats[valid].reshape(-1, 3, 11).sum(axis=2), 200.0, rtol=1e-4)
