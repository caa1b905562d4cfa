"""The engine on real scans from ../shared/data (skipped where the folder is absent)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from registration import estimate_rigid_transform, fit_plane
from registration.io import read_points

from .conftest import assert_pose_close, normal_angle_deg


def _kitti_pose(root: Path, i: int, j: int) -> np.ndarray:
    for line in (root / "derived_gt_T_i_from_j_lidar_semantickitti.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        v = line.split()
        if int(v[0]) == i and int(v[1]) == j:
            t = np.eye(4)
            t[:3, :] = np.array(v[2:], dtype=float).reshape(3, 4)
            return t
    raise AssertionError(f"no pose {i} {j}")


def test_kitti_ground_plane_matches_open3d(shared_data: Path) -> None:
    pts = read_points(shared_data / "kitti00_patchworkpp" / "000000.bin")
    assert pts.shape[0] > 100_000
    ours = fit_plane(pts, 0.1, seed=0)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    o3d.utility.random.seed(0)
    plane, inl = cloud.segment_plane(distance_threshold=0.1, ransac_n=3, num_iterations=2000, probability=0.999)
    # the ground of a car-mounted LiDAR: near-horizontal, about 1.7 m below the sensor
    assert normal_angle_deg(ours.model, np.array([0.0, 0.0, 1.0])) < 3.0
    assert abs(abs(ours.model[3]) - 1.73) < 0.15
    assert normal_angle_deg(ours.model, np.asarray(plane)) < 1.0
    assert ours.num_inliers >= 0.97 * len(inl)


def test_kitti_rigid_transform_from_ground_truth_correspondences(shared_data: Path) -> None:
    """Pair each point of scan 1 with its nearest neighbour in scan 0 under the true pose, then
    replace 90 % of the pairs by random ones: the engine must recover the true pose."""
    root = shared_data / "kitti00_patchworkpp"
    t_true = _kitti_pose(root, 0, 1)
    src = read_points(root / "000001.bin")[::20]
    tgt = read_points(root / "000000.bin")
    moved = src @ t_true[:3, :3].T + t_true[:3, 3]
    dist, nn = cKDTree(tgt).query(moved)
    keep = dist < 0.1
    src, tgt_matched = src[keep], tgt[nn[keep]]
    rng = np.random.default_rng(0)
    n = src.shape[0]
    bad = rng.random(n) < 0.9
    tgt_matched = tgt_matched.copy()
    tgt_matched[bad] = tgt[rng.integers(0, tgt.shape[0], int(bad.sum()))]
    r = estimate_rigid_transform(src, tgt_matched, 0.15, seed=1)
    assert_pose_close(r.transformation, t_true, rot_deg=0.2, trans=0.05)
    assert r.num_inliers >= 0.9 * int((~bad).sum())


def test_bunny_scan_plane_inliers_are_exact(shared_data: Path) -> None:
    """A real object scan with no dominant plane: the plane found has a finite model and its
    inliers are exactly the scan's points within the threshold."""
    pts = read_points(shared_data / "stanford_bunny_range_scans" / "bun000.ply")
    r = fit_plane(pts, 0.002, seed=0)
    assert np.isfinite(r.model).all()
    d = np.abs(pts[r.inliers] @ r.model[:3] + r.model[3])
    assert d.max() <= 0.002 + 1e-12
    assert r.num_inliers == int((np.abs(pts @ r.model[:3] + r.model[3]) <= 0.002).sum())
