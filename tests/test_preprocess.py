"""Preprocessing: non-finite rows, range crop, voxel grid, normals, ground removal."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from registration.errors import InvalidInputError
from registration.io import read_points
from registration.preprocess import (
    crop_range,
    drop_nonfinite,
    estimate_normals,
    remove_ground,
    voxel_downsample,
)
from registration.synthetic import ground_scene

from .conftest import normal_angle_deg


def _voxel_reference(points: np.ndarray, size: float) -> np.ndarray:
    """Centroids per voxel by a dictionary, sorted by voxel key tuple."""
    groups: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for p in points:
        key = tuple(int(k) for k in np.floor(p / size))
        groups.setdefault(key, []).append(p)  # type: ignore[arg-type]
    return np.array([np.mean(groups[k], axis=0) for k in sorted(groups)])


def _grid_plane(z: float, n_side: int = 40, spacing: float = 0.1, noise: float = 0.0,
                seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = (np.arange(n_side) - n_side / 2) * spacing
    x, y = np.meshgrid(u + 3.0, u - 1.0)
    pts = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])
    pts[:, 2] += rng.normal(0.0, noise, size=x.size)
    return pts


# --- drop_nonfinite -------------------------------------------------------------------------


def test_drop_nonfinite_keeps_finite_rows_in_order() -> None:
    pts = np.array([[0, 0, 0], [np.nan, 1, 1], [1, 2, 3], [4, np.inf, 0], [5, 5, -np.inf], [6, 6, 6]],
                   dtype=float)
    kept, mask = drop_nonfinite(pts)
    assert mask.tolist() == [True, False, True, False, False, True]
    np.testing.assert_array_equal(kept, pts[[0, 2, 5]])
    assert kept.dtype == np.float64 and kept.flags.c_contiguous


def test_drop_nonfinite_all_bad_is_empty_with_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="registration.preprocess"):
        kept, mask = drop_nonfinite(np.full((4, 3), np.nan))
    assert kept.shape == (0, 3) and not mask.any()
    assert "all 4 points" in caplog.text


@pytest.mark.parametrize(("bad", "match"), [
    (np.zeros((0, 3)), r"empty \(0 rows\)"),
    (np.zeros((5, 2)), r"shape \(N, 3\), got \(5, 2\)"),
    (np.zeros(6), r"shape \(N, 3\), got \(6,\)"),
    ([["a", "b", "c"]], "numeric array"),
])
def test_drop_nonfinite_rejects_bad_input(bad: object, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        drop_nonfinite(bad)


# --- crop_range -----------------------------------------------------------------------------


def test_crop_range_removes_far_sentinels_the_coordinate_limit_refuses() -> None:
    """A driver's 'no return' rows at 3.4e38 are what max_range removes; the limit of 1e15 on
    coordinates applies to what is left, not before the crop."""
    pts = np.random.default_rng(0).random((100, 3))
    pts[5] = 3.4e38
    kept, mask = crop_range(pts, max_range=50.0)
    assert kept.shape == (99, 3) and not mask[5]


def test_crop_range_keeps_the_closed_interval() -> None:
    pts = np.array([[1, 0, 0], [0, 2, 0], [0, 0, 3], [3, 4, 0], [0.5, 0, 0]], dtype=float)
    kept, mask = crop_range(pts, min_range=1.0, max_range=3.0)
    assert mask.tolist() == [True, True, True, False, False]
    np.testing.assert_array_equal(kept, pts[:3])
    assert crop_range(pts, max_range=2.0)[1].tolist() == [True, True, False, False, True]
    assert crop_range(pts, min_range=2.5)[1].tolist() == [False, False, True, True, False]
    assert crop_range(pts)[1].all()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"min_range": -1.0}, r"min_range must be finite and >= 0, got -1.0"),
    ({"min_range": math.nan}, r"min_range must be finite and >= 0, got nan"),
    ({"max_range": 0.0}, r"max_range must be positive and finite, got 0.0"),
    ({"max_range": math.inf}, r"max_range must be positive and finite, got inf"),
    ({"min_range": 5.0, "max_range": 5.0}, r"min_range \(5.0\) must be less than max_range \(5.0\)"),
])
def test_crop_range_rejects_bad_bounds(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        crop_range(np.ones((3, 3)), **kwargs)


def test_crop_range_rejects_empty_and_nonfinite_points() -> None:
    with pytest.raises(InvalidInputError, match=r"empty \(0 rows\)"):
        crop_range(np.zeros((0, 3)), max_range=1.0)
    with pytest.raises(InvalidInputError, match=r"1 rows with NaN or inf values \(first at row 1\)"):
        crop_range(np.array([[0, 0, 0], [np.nan, 0, 0]]), max_range=1.0)


# --- voxel_downsample -----------------------------------------------------------------------


@pytest.mark.parametrize("size", [0.05, 0.3, 1.0, 7.0])
def test_voxel_downsample_matches_brute_force(size: float) -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-5, 5, size=(3000, 3))
    pts[:100] = np.round(pts[:100] / size) * size  # points exactly on voxel faces
    got = voxel_downsample(pts, size)
    ref = _voxel_reference(pts, size)
    assert got.shape == ref.shape
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(
    pts=arrays(np.float64, st.tuples(st.integers(1, 60), st.just(3)),
               elements=st.floats(-50, 50, allow_nan=False, width=32)),
    size=st.sampled_from([0.1, 0.5, 2.0, 25.0]),
)
def test_voxel_downsample_property(pts: np.ndarray, size: float) -> None:
    got = voxel_downsample(pts, size)
    np.testing.assert_allclose(got, _voxel_reference(pts, size), rtol=0, atol=1e-9)


def test_voxel_downsample_is_sorted_idempotent_and_order_free() -> None:
    rng = np.random.default_rng(4)
    pts = rng.normal(0, 3, size=(5000, 3))
    out = voxel_downsample(pts, 0.5)
    keys = np.floor(out / 0.5).astype(np.int64)
    assert len({tuple(k) for k in keys}) == out.shape[0]  # one point per voxel
    assert (np.lexsort((keys[:, 2], keys[:, 1], keys[:, 0])) == np.arange(out.shape[0])).all()
    np.testing.assert_allclose(voxel_downsample(out, 0.5), out, rtol=0, atol=0)
    shuffled = voxel_downsample(pts[rng.permutation(pts.shape[0])], 0.5)
    np.testing.assert_allclose(shuffled, out, rtol=0, atol=1e-12)


def test_voxel_downsample_huge_sparse_grid() -> None:
    pts = np.array([[1e6, -1e6, 5e5], [-1e6, 1e6, -5e5], [1e6, -1e6, 5e5], [0.0, 0.0, 0.0]])
    pts[2, 0] += 1e-7  # same 1e-6 voxel as row 0
    got = voxel_downsample(pts, 1e-6)  # 2e12 voxels a side: no single int64 key
    np.testing.assert_allclose(got, _voxel_reference(pts, 1e-6), rtol=0, atol=1e-9)
    assert got.shape == (3, 3)


@pytest.mark.parametrize(("size", "match"), [
    (0.0, r"voxel_size must be positive and finite, got 0.0"),
    (-0.3, r"voxel_size must be positive and finite, got -0.3"),
    (math.nan, r"voxel_size must be positive and finite, got nan"),
    (math.inf, r"voxel_size must be positive and finite, got inf"),
    ("big", r"voxel_size must be a number, got str"),
    (1e-300, r"voxel_size 1e-300 is too small for points reaching 2.0"),
])
def test_voxel_downsample_rejects_bad_size(size: float, match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        voxel_downsample(np.array([[0.0, 1.0, 2.0]]), size)


def test_voxel_downsample_rejects_empty() -> None:
    with pytest.raises(InvalidInputError, match=r"empty \(0 rows\)"):
        voxel_downsample(np.zeros((0, 3)), 0.1)


# --- estimate_normals -----------------------------------------------------------------------


@pytest.mark.parametrize(("z", "expected"), [(-1.7, 1.0), (2.5, -1.0)])
def test_normals_of_a_plane_point_towards_the_sensor(z: float, expected: float) -> None:
    pts = _grid_plane(z, noise=0.002)
    normals = estimate_normals(pts, radius=0.35)
    assert normals.shape == pts.shape and normals.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-9)
    assert (np.sign(normals[:, 2]) == expected).all()
    assert max(normal_angle_deg(n, np.array([0, 0, 1.0])) for n in normals) < 5.0


def test_normals_orient_towards_a_given_point_or_not_at_all() -> None:
    pts = _grid_plane(-1.7)
    below = estimate_normals(pts, radius=0.35, orient_towards=np.array([0.0, 0.0, -10.0]))
    assert (below[:, 2] < -0.999).all()
    raw = estimate_normals(pts, radius=0.35, orient_towards=None)
    np.testing.assert_allclose(np.abs(raw[:, 2]), 1.0, atol=1e-9)


def test_normals_of_a_tilted_plane_and_determinism() -> None:
    rng = np.random.default_rng(5)
    normal = np.array([0.3, -0.2, 0.9])
    normal /= np.linalg.norm(normal)
    u = np.cross(normal, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    ab = rng.uniform(-2, 2, size=(2000, 2))
    pts = np.array([5.0, 5.0, 5.0]) + ab[:, :1] * u + ab[:, 1:] * v
    n1 = estimate_normals(pts, radius=0.4)
    n2 = estimate_normals(pts, radius=0.4)
    np.testing.assert_array_equal(n1, n2)
    assert max(normal_angle_deg(n, normal) for n in n1) < 1e-3
    assert (np.einsum("ij,ij->i", n1, -pts) >= 0).all()  # towards the origin


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"radius": 0.0}, r"radius must be positive and finite, got 0.0"),
    ({"radius": math.nan}, r"radius must be positive and finite, got nan"),
    ({"radius": 0.5, "max_nn": 2}, r"max_nn must be an integer >= 3, got 2"),
    ({"radius": 0.5, "orient_towards": [0, 0]}, r"orient_towards must be a finite \(3,\) point or None"),
    ({"radius": 0.5, "orient_towards": [0, 0, math.nan]}, r"orient_towards must be a finite"),
])
def test_normals_reject_bad_parameters(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        estimate_normals(_grid_plane(0.0, n_side=5), **kwargs)  # type: ignore[arg-type]


def test_normals_need_three_points() -> None:
    with pytest.raises(InvalidInputError, match=r"estimate_normals needs at least 3 points, got 2"):
        estimate_normals(np.zeros((2, 3)), radius=1.0)


# --- remove_ground --------------------------------------------------------------------------


def test_remove_ground_on_synthetic_scene() -> None:
    scene = ground_scene(100_000, slope_deg=4.0, seed=11)
    kept, ground, plane = remove_ground(scene.data, 0.1, seed=0)
    truth = scene.inlier_mask
    assert plane is not None
    assert ground[truth].mean() > 0.95, ground[truth].mean()
    assert ground[~truth].mean() < 0.05, ground[~truth].mean()
    assert plane[2] > 0 and abs(np.linalg.norm(plane[:3]) - 1.0) < 1e-12
    assert normal_angle_deg(plane, scene.model) < 0.5  # type: ignore[arg-type]
    assert abs(plane[3] - scene.model[3]) < 0.05  # type: ignore[index]
    np.testing.assert_array_equal(kept, scene.data[~ground])


def test_remove_ground_is_repeatable_with_a_seed() -> None:
    data = ground_scene(20_000, seed=2).data
    a = remove_ground(data, 0.1, seed=7)
    b = remove_ground(data, 0.1, seed=7)
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])  # type: ignore[arg-type]


def test_remove_ground_refuses_a_tilted_dominant_plane(caplog: pytest.LogCaptureFixture) -> None:
    rng = np.random.default_rng(8)
    wall = np.column_stack([np.full(5000, 6.0), rng.uniform(-10, 10, 5000), rng.uniform(-1.5, 8, 5000)])
    floor = np.column_stack([rng.uniform(-3, 5, (800, 2)), np.full(800, -1.7)])
    pts = np.vstack([wall, floor])
    with caplog.at_level(logging.INFO, logger="registration.preprocess"):
        kept, ground, plane = remove_ground(pts, 0.05, seed=1)
    assert plane is None and not ground.any()
    np.testing.assert_array_equal(kept, pts)
    assert "tilted 90.0 deg (> 20.0): no ground removed" in caplog.text
    # a generous tilt limit accepts the wall as 'ground'
    _, ground90, plane90 = remove_ground(pts, 0.05, max_tilt_deg=90.0, seed=1)
    assert plane90 is not None and ground90[:5000].all()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"threshold": 0.0}, r"threshold must be positive and finite, got 0.0"),
    ({"threshold": -0.1}, r"threshold must be positive and finite, got -0.1"),
    ({"threshold": math.inf}, r"threshold must be positive and finite, got inf"),
    ({"threshold": 0.1, "max_tilt_deg": 95.0}, r"max_tilt_deg must be in \[0, 90\], got 95.0"),
    ({"threshold": 0.1, "max_tilt_deg": -1.0}, r"max_tilt_deg must be in \[0, 90\], got -1.0"),
])
def test_remove_ground_rejects_bad_parameters(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        remove_ground(_grid_plane(-1.7, n_side=5), **kwargs)


def test_remove_ground_needs_three_points() -> None:
    with pytest.raises(InvalidInputError, match=r"remove_ground needs at least 3 points, got 2"):
        remove_ground(np.zeros((2, 3)), 0.1)


# --- real data ------------------------------------------------------------------------------


@pytest.mark.realdata
def test_kitti_voxel_normals_and_ground(shared_data: Path) -> None:
    raw = read_points(shared_data / "kitti00_patchworkpp" / "000000.bin")
    pts, _ = drop_nonfinite(raw)
    pts, _ = crop_range(pts, min_range=2.0, max_range=120.0)
    down = voxel_downsample(pts, 0.3)
    assert 15_000 <= down.shape[0] <= 40_000, down.shape
    normals = estimate_normals(down, radius=0.9)
    assert (np.einsum("ij,ij->i", normals, -down) >= 0).all()
    kept, ground, plane = remove_ground(down, 0.2, seed=0)
    assert plane is not None
    assert normal_angle_deg(plane, np.array([0, 0, 1.0])) < 5.0
    assert 1.5 < plane[3] < 2.0  # the HDL-64E sits about 1.73 m above the road
    assert 0.2 < ground.mean() < 0.7
    # ground normals point up
    assert np.median(normals[ground][:, 2]) > 0.95
    assert kept.shape[0] == int((~ground).sum())
