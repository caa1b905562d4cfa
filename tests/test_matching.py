"""Feature matching: known permutations, the mutual filter, the ratio test, top-k, ties."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from registration.errors import InvalidInputError
from registration.features import compute_fpfh
from registration.io import read_points
from registration.matching import Correspondences, match_features
from registration.preprocess import estimate_normals, voxel_downsample


def _reference(src: np.ndarray, tgt: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Brute force: the k nearest target rows of each source row by (distance, index)."""
    d2 = ((src[:, None, :].astype(np.float64) - tgt[None, :, :].astype(np.float64)) ** 2).sum(-1)
    order = np.argsort(d2, axis=1, kind="stable")[:, :k]
    return order, np.sqrt(np.take_along_axis(d2, order, axis=1))


def _reference_mutual(src: np.ndarray, tgt: np.ndarray) -> np.ndarray:
    d2 = ((src[:, None, :].astype(np.float64) - tgt[None, :, :].astype(np.float64)) ** 2).sum(-1)
    fwd = np.argmin(d2, axis=1)  # argmin: the first (lowest) index among ties
    back = np.argmin(d2, axis=0)
    return back[fwd] == np.arange(src.shape[0])


def test_permuted_noisy_copy_is_recovered() -> None:
    rng = np.random.default_rng(0)
    src = rng.uniform(0, 50, size=(2000, 33)).astype(np.float32)
    perm = rng.permutation(2000)
    tgt = src[perm] + rng.normal(0, 0.05, size=(2000, 33)).astype(np.float32)
    corr = match_features(src, tgt)
    inverse = np.argsort(perm)  # tgt[j] = src[perm[j]], so source i sits at target inverse[i]
    assert len(corr) == 2000
    np.testing.assert_array_equal(corr.source_idx, np.arange(2000))
    np.testing.assert_array_equal(corr.target_idx, inverse[np.arange(2000)])
    assert ((corr.quality > 0.5) & (corr.quality <= 1.0)).all()
    np.testing.assert_allclose(corr.distance, np.linalg.norm(src - tgt[inverse], axis=1), rtol=1e-5)


def test_mutual_filter_removes_a_one_sided_match() -> None:
    src = np.array([[0.0], [10.0], [30.0]])
    tgt = np.array([[1.0], [100.0], [31.0]])
    # source 1 (10) is nearest to target 0 (1), whose nearest source is 0: one-sided
    one_way = match_features(src, tgt, mutual=False)
    assert one_way.correspondence_set.tolist() == [[0, 0], [1, 0], [2, 2]]
    both = match_features(src, tgt, mutual=True)
    assert both.correspondence_set.tolist() == [[0, 0], [2, 2]]


def test_ratio_test_drops_an_ambiguous_match() -> None:
    src = np.array([[0.0, 0.0], [50.0, 0.0]])
    tgt = np.array([[1.0, 0.0], [-1.05, 0.0], [51.0, 0.0]])
    # source 0: d1 = 1 (target 0), d2 = 1.05 (target 1): ratio 0.952; source 1: 1 / 49
    kept = match_features(src, tgt, mutual=False, ratio=0.9)
    assert kept.correspondence_set.tolist() == [[1, 2]]
    assert match_features(src, tgt, mutual=False, ratio=0.96).correspondence_set.tolist() == [[0, 0], [1, 2]]
    everything = match_features(src, tgt, mutual=False)
    np.testing.assert_allclose(everything.quality, [1 - 1 / 1.05, 1 - 1 / 49], atol=1e-6)  # float32


def test_ratio_one_drops_exact_ties_only() -> None:
    src = np.array([[0.0], [5.0]])
    tgt = np.array([[1.0], [-1.0], [5.5]])
    corr = match_features(src, tgt, mutual=False, ratio=1.0)
    assert corr.correspondence_set.tolist() == [[1, 2]]


def test_top_k_returns_k_candidates_sorted_by_distance() -> None:
    rng = np.random.default_rng(1)
    src = rng.normal(size=(300, 8)).astype(np.float32)
    tgt = rng.normal(size=(400, 8)).astype(np.float32)
    corr = match_features(src, tgt, mutual=False, top_k=5)
    assert len(corr) == 1500
    np.testing.assert_array_equal(corr.source_idx, np.repeat(np.arange(300), 5))
    ref_idx, ref_d = _reference(src, tgt, 6)
    np.testing.assert_array_equal(corr.target_idx.reshape(300, 5), ref_idx[:, :5])
    d = corr.distance.reshape(300, 5)
    assert (np.diff(d, axis=1) >= 0).all()
    np.testing.assert_allclose(d, ref_d[:, :5], rtol=1e-5)
    np.testing.assert_allclose(corr.quality.reshape(300, 5), 1 - ref_d[:, :5] / ref_d[:, 5:6], atol=1e-5)


def test_top_k_with_mutual_filters_by_the_first_candidate() -> None:
    src = np.array([[0.0], [10.0], [30.0]])
    tgt = np.array([[1.0], [100.0], [31.0], [2.0]])
    corr = match_features(src, tgt, mutual=True, top_k=2)
    # source 1's best (target 0) prefers source 0: source 1 is dropped with both its candidates
    assert corr.correspondence_set.tolist() == [[0, 0], [0, 3], [2, 2], [2, 3]]


def test_quality_without_a_further_neighbour_is_minus_distance() -> None:
    src = np.array([[0.0], [3.0]])
    tgt = np.array([[1.0], [5.0]])
    corr = match_features(src, tgt, mutual=False, top_k=2)
    np.testing.assert_allclose(corr.quality, -corr.distance)
    np.testing.assert_allclose(corr.distance, [1.0, 5.0, 2.0, 2.0])
    single = match_features(np.array([[0.0]]), np.array([[2.0]]))
    assert single.correspondence_set.tolist() == [[0, 0]] and single.quality.tolist() == [-2.0]


def test_ties_go_to_the_lower_index() -> None:
    tgt = np.array([[5.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]])
    src = np.array([[0.0, 0.0], [0.0, 0.0]])
    corr = match_features(src, tgt, mutual=False, top_k=4)
    # four targets at distance 1: rows 1, 2, 3, 4 (row 3 duplicates row 1), then row 5
    assert corr.target_idx.tolist() == [1, 2, 3, 4, 1, 2, 3, 4]
    assert np.all(corr.quality == 0.0)  # d_next (row 5) is also 1: no margin at all
    # of two identical sources only the first can be mutual
    assert match_features(src, tgt, mutual=True).correspondence_set.tolist() == [[0, 1]]


def test_all_zero_rows_tie_deterministically() -> None:
    rng = np.random.default_rng(2)
    tgt = rng.uniform(1, 10, size=(500, 33)).astype(np.float32)
    tgt[rng.choice(500, 40, replace=False)] = 0.0  # isolated points' FPFH
    src = np.zeros((5, 33), dtype=np.float32)
    corr = match_features(src, tgt, mutual=False, top_k=3)
    zeros = np.flatnonzero(~tgt.any(axis=1))
    assert corr.target_idx.tolist() == zeros[:3].tolist() * 5
    assert np.all(corr.distance == 0.0)


@pytest.fixture(params=["brute-force", "k-d tree"])
def search(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Each of the two searches of the matcher: small problems go to the brute-force one."""
    import registration.matching as matching

    if request.param == "k-d tree":
        monkeypatch.setattr(matching, "_BRUTE_FORCE_PAIRS", -1)
    return str(request.param)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    src=arrays(np.int8, st.tuples(st.integers(1, 25), st.just(3)), elements=st.integers(-2, 2)),
    tgt=arrays(np.int8, st.tuples(st.integers(1, 25), st.just(3)), elements=st.integers(-2, 2)),
    top_k=st.integers(1, 4),
)
def test_matches_brute_force_with_many_ties(search: str, src: np.ndarray, tgt: np.ndarray, top_k: int) -> None:
    """Small integer features: distances are exact in float32 and ties are everywhere."""
    top_k = min(top_k, tgt.shape[0])
    corr = match_features(src, tgt, mutual=False, top_k=top_k)
    ref_idx, ref_d = _reference(src, tgt, top_k)
    np.testing.assert_array_equal(corr.target_idx.reshape(-1, top_k), ref_idx)
    np.testing.assert_allclose(corr.distance.reshape(-1, top_k), ref_d, rtol=1e-6)
    mutual = match_features(src, tgt, mutual=True)
    np.testing.assert_array_equal(mutual.source_idx, np.flatnonzero(_reference_mutual(src, tgt)))


@pytest.mark.parametrize(("block", "entries"), [(7, 4_000_000), (1024, 4_000_000), (1024, 3_000)])
def test_brute_force_search_is_exact_on_fpfh_like_features(block: int, entries: int,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """Histogram-like float features (large norms, small differences: where the float32
    expansion |q|^2 + |r|^2 - 2 q.r rounds most) with near-duplicates: the brute-force search
    returns the float64 nearest neighbours, in blocks of any size (rows, or entries)."""
    import registration.matching as matching

    monkeypatch.setattr(matching, "_BRUTE_FORCE_BLOCK", block)
    monkeypatch.setattr(matching, "_BLOCK_ENTRIES", entries)  # 3,000: blocks of 5 rows of 600
    rng = np.random.default_rng(11)
    tgt = (rng.dirichlet(np.ones(33), size=600) * 300.0).astype(np.float32)
    tgt[300:400] = tgt[200:300] + rng.normal(0.0, 1e-3, size=(100, 33)).astype(np.float32)
    tgt[400:] = 400.0 + rng.random((200, 33)).astype(np.float32)  # norms of 2,300 apart by about 1
    src = (tgt[rng.integers(0, 600, 200)] + rng.normal(0.0, 0.01, size=(200, 33))).astype(np.float32)
    corr = match_features(src, tgt, mutual=False, top_k=4)
    ref_idx, ref_d = _reference(src, tgt, 4)
    np.testing.assert_array_equal(corr.target_idx.reshape(-1, 4), ref_idx)
    np.testing.assert_allclose(corr.distance.reshape(-1, 4), ref_d, rtol=1e-9)


def test_result_is_deterministic_and_immutable() -> None:
    rng = np.random.default_rng(3)
    src = rng.integers(0, 4, size=(3000, 33)).astype(np.float32)
    tgt = rng.integers(0, 4, size=(2500, 33)).astype(np.float32)
    a = match_features(src, tgt, ratio=0.99)
    b = match_features(src, tgt, ratio=0.99)
    for field in ("source_idx", "target_idx", "distance", "quality"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert a.source_idx.dtype == np.int64 and a.distance.dtype == np.float64
    with pytest.raises(ValueError, match="read-only"):
        a.distance[0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.quality = np.zeros(len(a))  # type: ignore[misc]
    assert a.correspondence_set.shape == (len(a), 2)


def test_correspondences_checks_lengths() -> None:
    with pytest.raises(InvalidInputError, match="must have one length"):
        Correspondences(np.arange(3), np.arange(2), np.zeros(3), np.zeros(3))
    empty = Correspondences(np.arange(0), np.arange(0), np.zeros(0), np.zeros(0))
    assert len(empty) == 0


def test_filters_may_leave_nothing() -> None:
    src = np.array([[0.0], [0.0]])
    tgt = np.array([[1.0], [-1.0]])
    corr = match_features(src, tgt, mutual=True, ratio=0.9)
    assert len(corr) == 0 and corr.correspondence_set.shape == (0, 2)


@pytest.mark.parametrize(("src", "tgt", "kwargs", "match"), [
    (np.zeros((3, 33)), np.zeros((3, 32)), {}, r"same dimension, got 33 and 32"),
    (np.zeros((0, 33)), np.zeros((3, 33)), {}, r"source_features is empty: shape \(0, 33\)"),
    (np.zeros((3, 33)), np.zeros((0, 33)), {}, r"target_features is empty: shape \(0, 33\)"),
    (np.zeros((3, 0)), np.zeros((3, 0)), {}, r"source_features is empty: shape \(3, 0\)"),
    (np.zeros(33), np.zeros((3, 33)), {}, r"source_features must have shape \(N, D\), got \(33,\)"),
    ([["a"]], np.zeros((3, 1)), {}, r"source_features must be a numeric array"),
    (np.array([[0.0], [np.nan]]), np.zeros((3, 1)), {},
     r"1 rows with NaN or inf values in float32 \(first at row 1\)"),
    (np.zeros((2, 1)), np.array([[1e39]]), {}, r"target_features contain 1 rows with NaN or inf"),
    (np.zeros((3, 4)), np.zeros((3, 4)), {"ratio": 0.0}, r"ratio must be in \(0, 1\], got 0.0"),
    (np.zeros((3, 4)), np.zeros((3, 4)), {"ratio": 1.5}, r"ratio must be in \(0, 1\], got 1.5"),
    (np.zeros((3, 4)), np.zeros((3, 4)), {"ratio": math.nan}, r"ratio must be in \(0, 1\], got nan"),
    (np.zeros((3, 4)), np.zeros((3, 4)), {"top_k": 0}, r"top_k must be an integer >= 1, got 0"),
    (np.zeros((3, 4)), np.zeros((3, 4)), {"top_k": 2.0}, r"top_k must be an integer >= 1, got 2.0"),
    (np.zeros((3, 4)), np.zeros((3, 4)), {"top_k": True}, r"top_k must be an integer >= 1, got True"),
    (np.zeros((3, 4)), np.zeros((3, 4)), {"top_k": 4},
     r"top_k \(4\) exceeds the number of target features \(3\)"),
    (np.zeros((3, 4)), np.zeros((1, 4)), {"ratio": 0.9},
     r"ratio test needs at least 2 target features, got 1"),
])
def test_bad_input_is_rejected(src: object, tgt: object, kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(InvalidInputError, match=match):
        match_features(src, tgt, **kwargs)  # type: ignore[arg-type]


# --- real data ------------------------------------------------------------------------------

VOXEL = 0.3


def _kitti_pose(folder: Path, i: int, j: int) -> np.ndarray:
    rows = np.loadtxt(folder / "derived_gt_T_i_from_j_lidar_semantickitti.txt")
    row = rows[(rows[:, 0] == i) & (rows[:, 1] == j)][0]
    t = np.eye(4)
    t[:3] = row[2:].reshape(3, 4)
    return t


@pytest.fixture(scope="module")
def kitti(shared_data: Path) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Frames 0, 1 and 5: (points at 0.3 m voxels, FPFH with radius 5 voxels)."""
    out = {}
    for frame in (0, 1, 5):
        pts = voxel_downsample(read_points(shared_data / "kitti00_patchworkpp" / f"{frame:06d}.bin"), VOXEL)
        feats = compute_fpfh(pts, estimate_normals(pts, radius=3 * VOXEL), radius=5 * VOXEL)
        out[frame] = (pts, feats)
    return out


@pytest.mark.realdata
@pytest.mark.parametrize(("frame", "mutual", "ratio", "floor"), [
    # measured inlier ratios (within 1 m of the true position): 0<-1: 24.7 %, 38.3 %, 39.8 %;
    # 0<-5: 15.5 %, 23.1 %, 22.5 %; chance is about 0.14 %
    (1, False, None, 0.15),
    (1, True, None, 0.25),
    (1, True, 0.9, 0.25),
    (5, False, None, 0.10),
    (5, True, None, 0.15),
    (5, True, 0.9, 0.15),
])
def test_kitti_fpfh_matches_are_far_above_chance(
    kitti: dict[int, tuple[np.ndarray, np.ndarray]], shared_data: Path,
    frame: int, mutual: bool, ratio: float | None, floor: float,
) -> None:
    target_pts, target_feats = kitti[0]
    source_pts, source_feats = kitti[frame]
    t = _kitti_pose(shared_data / "kitti00_patchworkpp", 0, frame)  # T_0_frame
    corr = match_features(source_feats, target_feats, mutual=mutual, ratio=ratio)
    moved = source_pts[corr.source_idx] @ t[:3, :3].T + t[:3, 3]
    inlier = np.linalg.norm(moved - target_pts[corr.target_idx], axis=1) < 1.0
    rng = np.random.default_rng(0)
    si = rng.integers(0, source_pts.shape[0], 100_000)
    ti = rng.integers(0, target_pts.shape[0], 100_000)
    chance = np.mean(np.linalg.norm(source_pts[si] @ t[:3, :3].T + t[:3, 3] - target_pts[ti], axis=1) < 1.0)
    assert len(corr) > 1000
    assert inlier.mean() > floor, inlier.mean()
    assert inlier.mean() > 50 * chance
    if frame == 5:  # 3.55 m apart: matching the same place in the sensor frame would not do
        same_place = np.linalg.norm(source_pts[corr.source_idx] - target_pts[corr.target_idx], axis=1) < 1.0
        assert same_place.mean() < 0.1 * inlier.mean()


def test_correspondences_subset_by_indices_or_mask() -> None:
    c = Correspondences(np.array([4, 5, 6]), np.array([7, 8, 9]), np.array([0.1, 0.2, 0.3]), np.array([0.9, 0.8, 0.7]))
    for rows in (np.array([2, 0]), np.array([True, False, True])):
        s = c.subset(rows)
        np.testing.assert_array_equal(s.source_idx, c.source_idx[rows])
        np.testing.assert_array_equal(s.target_idx, c.target_idx[rows])
        np.testing.assert_array_equal(s.distance, c.distance[rows])
        np.testing.assert_array_equal(s.quality, c.quality[rows])
        assert not s.quality.flags.writeable  # read-only, as every Correspondences


def test_match_scan_features_the_pipelines_matching_stage() -> None:
    """register()'s matching stage as one public call: all-zero (no-neighbour) features take no
    part, too few mutual matches fall back to one-way ones, and the cap keeps the best by quality
    in their order."""
    from registration.pipeline import MatchingConfig, match_scan_features

    rng = np.random.default_rng(4)
    src = rng.uniform(0, 50, size=(300, 33))
    tgt = np.vstack([src[rng.permutation(300)] + rng.normal(0, 0.05, size=(300, 33)), np.zeros((20, 33))])
    src[:10] = 0.0  # no neighbours: never matched
    one_way = match_scan_features(src, tgt, MatchingConfig(mutual=False, top_k=2))
    assert one_way.valid_features == (290, 300) and one_way.mutual_matches is None
    c = one_way.correspondences
    assert c is not None and len(c) == 2 * 290
    assert c.source_idx.min() >= 10 and c.target_idx.max() < 300
    mutual = match_scan_features(src, tgt, MatchingConfig(mutual=True, top_k=1, min_correspondences=10))
    assert mutual.mutual_matches is None and mutual.correspondences is not None
    n_mutual = len(mutual.correspondences)
    assert 250 <= n_mutual <= 290
    np.testing.assert_array_equal(mutual.correspondences.source_idx, np.unique(mutual.correspondences.source_idx))
    fallback = match_scan_features(src, tgt, MatchingConfig(mutual=True, top_k=1, min_correspondences=n_mutual + 1))
    assert fallback.mutual_matches == n_mutual
    assert fallback.correspondences is not None and len(fallback.correspondences) == 290
    capped = match_scan_features(src, tgt, MatchingConfig(top_k=2), max_correspondences=100)
    assert capped.correspondences is not None and len(capped.correspondences) == 100
    best = np.sort(c.quality)[::-1][:100]
    np.testing.assert_array_equal(np.sort(capped.correspondences.quality)[::-1], best)
    assert np.all(np.diff(capped.correspondences.source_idx) >= 0)  # in their order
    two = np.zeros((5, 33))
    two[:2, 0] = 1.0
    few = match_scan_features(two, tgt)
    assert few.correspondences is None and few.valid_features == (2, 300)
