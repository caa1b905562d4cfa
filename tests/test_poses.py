"""Pose files: 4x4 text, KITTI, 3DMatch .log, Stanford .conf; round trips, bad files, real ground truth."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from registration import InvalidInputError
from registration.io import read_points
from registration.poses import (
    LOG_ORTHONORMAL_TOLERANCE,
    ORTHONORMAL_TOLERANCE,
    LogEntry,
    read_3dmatch_log,
    read_kitti_poses,
    read_pose,
    read_stanford_conf,
    write_3dmatch_log,
    write_kitti_poses,
    write_pose,
)

from .conftest import rotation_error_deg


def _random_pose(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    t = np.eye(4)
    t[:3, :3] = q
    t[:3, 3] = rng.normal(scale=10.0, size=3)
    return t


def _rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


T1 = _random_pose(1)


# ---------------------------------------------------------------------------------------------
# one 4x4 matrix


def test_pose_round_trip_is_exact(tmp_path: Path) -> None:
    write_pose(tmp_path / "T.txt", T1, comment="T_target_source\nmaps source into target")
    text = (tmp_path / "T.txt").read_text()
    assert text.startswith("# T_target_source\n# maps source into target\n")
    got = read_pose(tmp_path / "T.txt")
    assert got.dtype == np.float64 and got.shape == (4, 4)
    assert got.tobytes() == T1.tobytes()


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_pose_round_trip_property(tmp_path_factory: pytest.TempPathFactory, seed: int) -> None:
    t = _random_pose(seed)
    p = tmp_path_factory.mktemp("pose") / "T.txt"
    write_pose(p, t)
    assert read_pose(p).tobytes() == t.tobytes()


def test_pose_3x4_comments_and_blank_lines(tmp_path: Path) -> None:
    p = tmp_path / "T.txt"
    rows = "\n".join(" ".join(repr(float(v)) for v in row) + "  # row" for row in T1[:3])
    p.write_text(f"# a 3x4 matrix\n\n{rows}\n\n")
    np.testing.assert_array_equal(read_pose(p), T1)
    write_pose(tmp_path / "from34.txt", T1[:3])  # a (3, 4) input gets its last row too
    np.testing.assert_array_equal(read_pose(tmp_path / "from34.txt"), T1)


def _matrix_text(t: np.ndarray) -> str:
    return "\n".join(" ".join(f"{v!r}" for v in row) for row in np.asarray(t, dtype=float).tolist()) + "\n"


_SKEW = np.eye(4)
_SKEW[0, 1] = 0.01
_FLIP = np.diag([1.0, 1.0, -1.0, 1.0])
_BAD_ROW = np.eye(4)
_BAD_ROW[3] = (0.0, 0.0, 0.5, 1.0)
_NAN = np.eye(4)
_NAN[1, 3] = np.nan


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        (None, r"T.txt: no such file"),
        ("", r"T.txt: expected a 4x4 or 3x4 matrix, found 0 rows of 4 numbers"),
        ("1 0 0 0\n0 1 0 0\n0 0 1\n0 0 0 1\n", r"T.txt line 3: expected 4 numbers, got 3"),
        ("1 0 0 0\n0 1 0 0\n0 0 one 0\n0 0 0 1\n", r"T.txt line 3: not a number: 'one'"),
        ("1 0 0 0\n" * 5, r"found 5 rows of 4 numbers"),
        ("1 0 0 0\n0 1 0 0\n", r"found 2 rows"),
        (_matrix_text(_SKEW),
         r"T.txt: rotation is not orthonormal: max \|R\^T R - I\| = 0.01 \(tolerance 0.0001\)"),
        (_matrix_text(_FLIP), r"T.txt: rotation has det -1, expected \+1 \(the matrix is a reflection\)"),
        (_matrix_text(_BAD_ROW), r"T.txt: last row is \[0 0 0.5 1\], expected \[0 0 0 1\]"),
        (_matrix_text(_NAN), r"T.txt: 1 non-finite values \(first nan at row 1, column 3\)"),
    ],
)
def test_read_pose_refuses(tmp_path: Path, content: str | None, pattern: str) -> None:
    p = tmp_path / "T.txt"
    if content is not None:
        p.write_text(content)
    with pytest.raises(InvalidInputError, match=pattern):
        read_pose(p)


def test_read_pose_binary_file_and_directory(tmp_path: Path) -> None:
    (tmp_path / "T.txt").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InvalidInputError, match=r"T.txt: not a text file \(byte 0xff at offset 0\)"):
        read_pose(tmp_path / "T.txt")
    with pytest.raises(InvalidInputError, match=r"not a file"):
        read_pose(tmp_path)


def test_pose_tolerance_is_adjustable(tmp_path: Path) -> None:
    near = np.eye(4)
    near[0, 1] = 5e-4  # |R^T R - I| = 5e-4
    (tmp_path / "T.txt").write_text(_matrix_text(near))
    with pytest.raises(InvalidInputError, match=r"= 0.0005 \(tolerance 0.0001\)"):
        read_pose(tmp_path / "T.txt")
    np.testing.assert_array_equal(read_pose(tmp_path / "T.txt", tol=1e-3), near)
    assert ORTHONORMAL_TOLERANCE == 1e-4


@pytest.mark.parametrize(
    ("pose", "pattern"),
    [
        (np.eye(3), r"T.txt: pose: expected a 4x4 \(or 3x4\) matrix, got shape \(3, 3\)"),
        (_FLIP, r"det -1"),
        (_SKEW, r"not orthonormal"),
        ([["a"] * 4] * 4, r"not a numeric matrix"),
    ],
)
def test_write_pose_refuses(tmp_path: Path, pose: object, pattern: str) -> None:
    with pytest.raises(InvalidInputError, match=pattern):
        write_pose(tmp_path / "T.txt", pose)  # type: ignore[arg-type]
    assert not (tmp_path / "T.txt").exists()


# ---------------------------------------------------------------------------------------------
# KITTI


def test_kitti_round_trip_is_exact(tmp_path: Path) -> None:
    poses = np.stack([_random_pose(k) for k in range(20)])
    write_kitti_poses(tmp_path / "00.txt", poses)
    lines = (tmp_path / "00.txt").read_text().splitlines()
    assert len(lines) == 20 and all(len(line.split()) == 12 for line in lines)
    got = read_kitti_poses(tmp_path / "00.txt")
    assert got.shape == (20, 4, 4) and got.tobytes() == poses.tobytes()
    write_kitti_poses(tmp_path / "34.txt", poses[:, :3])
    np.testing.assert_array_equal(read_kitti_poses(tmp_path / "34.txt"), poses)


def test_kitti_line_format(tmp_path: Path) -> None:
    p = tmp_path / "00.txt"
    p.write_text("1 0 0 1.5 0 1 0 2.5 0 0 1 3.5\n0 -1 0 0 1 0 0 0 0 0 1 0\n\n")  # trailing blank line is fine
    got = read_kitti_poses(p)
    np.testing.assert_array_equal(got[0][:3, 3], [1.5, 2.5, 3.5])
    np.testing.assert_array_equal(got[1][:3, :3], _rot_z(90.0).round())
    np.testing.assert_array_equal(got[:, 3], [[0, 0, 0, 1]] * 2)


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        ("", r"00.txt: the file holds no poses"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", r"00.txt line 2: expected 12 numbers, got 11"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n\n1 0 0 0 0 1 0 0 0 0 1 0\n",
         r"00.txt line 2: blank line inside the file \(each line is one frame"),
        ("1 0 0 0 0 1 0 0 0 0 -1 0\n", r"00.txt line 1: rotation has det -1"),
        ("1 0 0 0 0 1 0 0 0 0 1 x\n", r"00.txt line 1: not a number: 'x'"),
    ],
)
def test_read_kitti_refuses(tmp_path: Path, content: str, pattern: str) -> None:
    (tmp_path / "00.txt").write_text(content)
    with pytest.raises(InvalidInputError, match=pattern):
        read_kitti_poses(tmp_path / "00.txt")


@pytest.mark.parametrize(
    ("poses", "pattern"),
    [
        (np.eye(4), r"poses must have shape \(N, 4, 4\) or \(N, 3, 4\) with N >= 1, got \(4, 4\)"),
        (np.empty((0, 4, 4)), r"got \(0, 4, 4\)"),
        (np.stack([np.eye(4), _FLIP]), r"00.txt: poses\[1\]: rotation has det -1"),
    ],
)
def test_write_kitti_refuses(tmp_path: Path, poses: np.ndarray, pattern: str) -> None:
    with pytest.raises(InvalidInputError, match=pattern):
        write_kitti_poses(tmp_path / "00.txt", poses)


# ---------------------------------------------------------------------------------------------
# 3DMatch .log


def test_log_round_trip_is_exact(tmp_path: Path) -> None:
    entries = [LogEntry(0, k, 60, _random_pose(k)) for k in range(1, 6)] + [LogEntry(3, 4, 60, np.eye(4))]
    write_3dmatch_log(tmp_path / "gt.log", entries)
    got = read_3dmatch_log(tmp_path / "gt.log")
    assert got == entries
    assert [(e.i, e.j, e.n) for e in got] == [(0, k, 60) for k in range(1, 6)] + [(3, 4, 60)]
    assert got[2].transformation.tobytes() == _random_pose(3).tobytes()


def test_log_format_as_published(tmp_path: Path) -> None:
    """The tab-and-space layout of 3DMatch's gt.log, with blank lines between entries."""
    p = tmp_path / "gt.log"
    p.write_text("0\t 1\t 60\t\n 1.00000000e+00\t  0.0\t 0.0\t -1.15576939e-01\t\n 0 1 0 0\n0 0 1 0\n"
                 "0 0 0 1\n\n2 5 60\n0 -1 0 0\n1 0 0 0\n0 0 1 0\n0 0 0 1\n")
    got = read_3dmatch_log(p)
    assert [(e.i, e.j, e.n) for e in got] == [(0, 1, 60), (2, 5, 60)]
    assert got[0].transformation[0, 3] == -1.15576939e-01
    np.testing.assert_array_equal(got[1].transformation[:3, :3], _rot_z(90.0).round())


_IDENT = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        ("", r"gt.log: the file holds no entries"),
        ("0 1 60\n" + _IDENT + "0 2 60\n1 0 0 0\n0 1 0\n", r"gt.log line 8: expected 4 numbers, got 3"),
        ("0 1\n" + _IDENT, r"gt.log line 1: expected an entry header of 3 integers 'i j n', got '0 1'"),
        ("0 1.5 60\n" + _IDENT, r"line 1: expected an entry header of 3 integers"),
        (_IDENT, r"gt.log line 1: expected an entry header of 3 integers 'i j n', got '1 0 0 0'"),
        ("0 1 60\n" + _IDENT + "0 2 60\n1 0 0 0\n0 1 0 0\n",
         r"gt.log: entry '0 2 60' at line 6 has 2 of 4 matrix rows \(the file ends\)"),
        ("0 1 60\n1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n",
         r"gt.log line 2 \(matrix of entry '0 1 60'\): rotation has det -1"),
        ("0 1 60\n1 0.01 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", r"max \|R\^T R - I\| = 0.01 \(tolerance 0.001\)"),
    ],
)
def test_read_log_refuses(tmp_path: Path, content: str, pattern: str) -> None:
    (tmp_path / "gt.log").write_text(content)
    with pytest.raises(InvalidInputError, match=pattern):
        read_3dmatch_log(tmp_path / "gt.log")


def test_log_tolerance_is_looser_by_default(tmp_path: Path) -> None:
    """3DMatch's own gt.log rotations are orthonormal only to about 5e-4."""
    assert LOG_ORTHONORMAL_TOLERANCE == 1e-3
    (tmp_path / "gt.log").write_text("0 1 60\n1 5e-4 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    assert read_3dmatch_log(tmp_path / "gt.log")[0].transformation[0, 1] == 5e-4
    with pytest.raises(InvalidInputError, match=r"tolerance 0.0001"):
        read_3dmatch_log(tmp_path / "gt.log", tol=1e-4)


def test_log_entry_is_immutable_and_checked() -> None:
    source = np.eye(4)
    e = LogEntry(0, 4, 60, source)
    source[0, 3] = 5.0  # the entry holds its own copy
    assert e.transformation[0, 3] == 0.0
    with pytest.raises(ValueError, match="read-only"):
        e.transformation[0, 0] = 2.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        e.i = 1  # type: ignore[misc]
    assert e == LogEntry(0, 4, 60, np.eye(4)) and e != LogEntry(0, 4, 61, np.eye(4))
    assert e != LogEntry(0, 4, 60, T1)
    with pytest.raises(TypeError):
        hash(e)
    with pytest.raises(InvalidInputError,
                       match=r"LogEntry\(0, 4, 60\): transformation must be 4x4, got shape \(3, 3\)"):
        LogEntry(0, 4, 60, np.eye(3))
    with pytest.raises(InvalidInputError, match=r"LogEntry.j must be an integer, got 4.0"):
        LogEntry(0, 4.0, 60, np.eye(4))  # type: ignore[arg-type]


def test_write_log_refuses(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match=r"gt.log: no entries to write"):
        write_3dmatch_log(tmp_path / "gt.log", [])
    with pytest.raises(InvalidInputError, match=r"gt.log: entries\[1\] is a tuple, expected a LogEntry"):
        mixed = [LogEntry(0, 1, 2, np.eye(4)), (0, 2, 2, np.eye(4))]
        write_3dmatch_log(tmp_path / "gt.log", mixed)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match=r"gt.log: entries\[0\] \('0 1 2'\): rotation has det -1"):
        write_3dmatch_log(tmp_path / "gt.log", [LogEntry(0, 1, 2, _FLIP)])
    assert not (tmp_path / "gt.log").exists()


# ---------------------------------------------------------------------------------------------
# Stanford .conf


def test_stanford_conf_convention(tmp_path: Path) -> None:
    """q = (qi qj qk qr) as written is the inverse rotation: T = [R(q)^T | t]."""
    half = math.sqrt(0.5)
    p = tmp_path / "x.conf"
    p.write_text("camera 0.1 0.2 0.3 0 0 0 1\n\n"
                 "bmesh a.ply 0 0 0 0 0 0 1\n"
                 f"bmesh b.ply 1 2 3 0 0 {half} {half}\n"  # R(q) = +90 deg about z, so R(q)^T = -90 deg
                 "bmesh c.ply 0 0 0 0 0 0 -1.0002  # comment\n")
    poses = read_stanford_conf(p)
    assert list(poses) == ["a.ply", "b.ply", "c.ply"]
    np.testing.assert_array_equal(poses["a.ply"], np.eye(4))
    np.testing.assert_allclose(poses["b.ply"][:3, :3], _rot_z(-90.0), atol=1e-15)
    np.testing.assert_array_equal(poses["b.ply"][:3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(poses["c.ply"], np.eye(4))  # -q is q; the norm 1.0002 is normalised away
    # p_world = R(q)^T p + t: the scan's x axis points along world -y
    np.testing.assert_allclose(poses["b.ply"] @ [1.0, 0.0, 0.0, 1.0], [1.0, 1.0, 3.0, 1.0], atol=1e-15)


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        ("", r"x.conf: the file holds no 'bmesh' lines"),
        ("camera 0 0 0 0 0 0 1\n", r"no 'bmesh' lines"),
        ("bmesh a.ply 0 0 0 0 0 1\n", r"x.conf line 1 \('bmesh a.ply'\): expected 7 numbers, got 6"),
        ("bmesh a.ply 0 0 0 0 0 0 1\nmesh b.ply 0 0 0 0 0 0 1\n",
         r"x.conf line 2: expected 'bmesh <file> tx ty tz qi qj qk qr' or 'camera ...', got 'mesh'"),
        ("bmesh\n", r"x.conf line 1: 'bmesh' without a file name"),
        ("bmesh a.ply 0 0 0 0 0 0 0.5\n",
         r"x.conf line 1: quaternion \(qi qj qk qr\) = \(0 0 0 0.5\) has norm 0.5"),
        ("bmesh a.ply 0 0 0 0 0 0 nan\n", r"has norm nan"),
        ("bmesh a.ply 0 0 x 0 0 0 1\n", r"not a number: 'x'"),
        ("bmesh a.ply 0 0 0 0 0 0 1\nbmesh a.ply 1 0 0 0 0 0 1\n", r"x.conf line 2: a.ply appears twice"),
        ("bmesh a.ply 0 inf 0 0 0 0 1\n", r"x.conf line 1: 1 non-finite values"),
    ],
)
def test_read_stanford_conf_refuses(tmp_path: Path, content: str, pattern: str) -> None:
    (tmp_path / "x.conf").write_text(content)
    with pytest.raises(InvalidInputError, match=pattern):
        read_stanford_conf(tmp_path / "x.conf")


# ---------------------------------------------------------------------------------------------
# the real ground truth in ../shared/data


def _inlier_fraction(target: np.ndarray, source: np.ndarray, t: np.ndarray, radius: float) -> float:
    moved = source @ t[:3, :3].T + t[:3, 3]
    dist, _ = cKDTree(target).query(moved, k=1, distance_upper_bound=radius)
    return float(np.mean(dist < radius))


@pytest.mark.realdata
@pytest.mark.parametrize("scan", ["045", "090", "315"])
def test_real_stanford_conf_matches_derived_ground_truth(shared_data: Path, scan: str) -> None:
    root = shared_data / "stanford_bunny_range_scans"
    poses = read_stanford_conf(root / "bun.conf")
    assert len(poses) == 10 and "camera" not in poses
    np.testing.assert_array_equal(poses["bun000.ply"], np.eye(4))
    rel = np.linalg.inv(poses["bun000.ply"]) @ poses[f"bun{scan}.ply"]
    derived = read_pose(root / f"derived_gt_T_bun000_from_bun{scan}.txt")
    np.testing.assert_allclose(rel, derived, rtol=0, atol=1e-6)


@pytest.mark.realdata
def test_real_stanford_convention_aligns_the_scans(shared_data: Path) -> None:
    """Independent of the derived files: the convention's pose overlays bun045 on bun000, the
    non-conjugated quaternion (R instead of R^T) and the inverse pose do not."""
    root = shared_data / "stanford_bunny_range_scans"
    t = read_stanford_conf(root / "bun.conf")["bun045.ply"]
    target, source = read_points(root / "bun000.ply"), read_points(root / "bun045.ply")[::4]
    plain = t.copy()
    plain[:3, :3] = t[:3, :3].T
    fits = {name: _inlier_fraction(target, source, m, 1e-3)
            for name, m in [("conf", t), ("plain", plain), ("inverse", np.linalg.inv(t)),
                            ("identity", np.eye(4))]}
    assert fits["conf"] > 0.85, fits
    assert max(fits["plain"], fits["inverse"], fits["identity"]) < 0.1, fits
    pcl = read_pose(shared_data / "pcl_bunny_tiny" / "derived_gt_T_bun0_from_bun4.txt")
    np.testing.assert_array_equal(pcl, read_pose(root / "derived_gt_T_bun000_from_bun045.txt"))


@pytest.mark.realdata
def test_real_3dmatch_log(shared_data: Path) -> None:
    entries = read_3dmatch_log(shared_data / "3dmatch_redkitchen_teaser" / "gt.log")
    assert len(entries) == 506 and all(e.n == 60 and 0 <= e.i < e.j < 60 for e in entries)
    by_pair = {(e.i, e.j): e.transformation for e in entries}
    derived = read_pose(shared_data / "3dmatch_redkitchen_teaser" / "derived_gt_T_0_from_4.txt")
    np.testing.assert_allclose(by_pair[0, 4], derived, rtol=0, atol=1e-9)
    # GeoTransformer's gt.npy (maps src = fragment 6 into ref = fragment 0) is entry "0 6" exactly
    demo = shared_data / "3dmatch_redkitchen_geotransformer_demo"
    np.testing.assert_array_equal(by_pair[0, 6], np.load(demo / "gt.npy"))
    derived_demo = read_pose(demo / "derived_gt_T_ref_from_src.txt")
    np.testing.assert_allclose(derived_demo, np.load(demo / "gt.npy"), rtol=0, atol=1e-9)


@pytest.mark.realdata
def test_real_3dmatch_log_direction(shared_data: Path) -> None:
    """Entry (0, 6) maps fragment 6 (src.npy) into fragment 0 (ref.npy), not the other way round."""
    demo = shared_data / "3dmatch_redkitchen_geotransformer_demo"
    entries = read_3dmatch_log(shared_data / "3dmatch_redkitchen_teaser" / "gt.log")
    t = {(e.i, e.j): e.transformation for e in entries}[0, 6]
    ref, src = read_points(demo / "ref.npy"), read_points(demo / "src.npy")
    forward = _inlier_fraction(ref, src, t, 0.05)
    backward = _inlier_fraction(ref, src, np.linalg.inv(t), 0.05)
    assert forward > 0.4 and forward > 2 * max(backward, _inlier_fraction(ref, src, np.eye(4), 0.05))


@pytest.mark.realdata
def test_real_log_round_trip(shared_data: Path, tmp_path: Path) -> None:
    entries = read_3dmatch_log(shared_data / "3dmatch_redkitchen_teaser" / "gt.log")
    write_3dmatch_log(tmp_path / "gt.log", entries)
    assert read_3dmatch_log(tmp_path / "gt.log") == entries


_TR_VELO_TO_CAM0 = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0.0, 0.0, 0.0, 1.0],
])  # KITTI seq 00 calib.txt, quoted in kitti00_patchworkpp/SOURCES.md


@pytest.mark.realdata
@pytest.mark.parametrize(("poses", "derived"), [
    ("semantic_kitti_poses_00.txt", "derived_gt_T_i_from_j_lidar_semantickitti.txt"),
    ("kitti_odometry_gt_poses_00.txt", "derived_gt_T_i_from_j_lidar_kitti_official.txt"),
])
def test_real_kitti_poses(shared_data: Path, tmp_path: Path, poses: str, derived: str) -> None:
    root = shared_data / "kitti00_patchworkpp"
    cam = read_kitti_poses(root / poses)
    assert cam.shape == (4541, 4, 4)
    np.testing.assert_allclose(cam[0], np.eye(4), atol=1e-8)
    tr_inv = np.linalg.inv(_TR_VELO_TO_CAM0)
    rows = np.loadtxt(root / derived, comments="#")
    assert rows.shape == (15, 14)
    for row in rows:
        i, j = int(row[0]), int(row[1])
        expected = np.vstack([row[2:].reshape(3, 4), [0.0, 0.0, 0.0, 1.0]])
        got = tr_inv @ np.linalg.inv(cam[i]) @ cam[j] @ _TR_VELO_TO_CAM0  # T_velo_i_velo_j
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-8)
    write_kitti_poses(tmp_path / "00.txt", cam)
    assert read_kitti_poses(tmp_path / "00.txt").tobytes() == cam.tobytes()


@pytest.mark.realdata
def test_real_hdl_reference_pose(shared_data: Path) -> None:
    root = shared_data / "hdl_lidar_small_gicp"
    t = read_pose(root / "T_target_source.txt")
    assert abs(np.linalg.norm(t[:3, 3]) - 0.50) < 0.01
    assert abs(rotation_error_deg(t[:3, :3], np.eye(3)) - 0.7) < 0.05
    older = read_pose(root / "fast_gicp_relative.txt")
    assert np.linalg.norm(older[:3, 3] - t[:3, 3]) == pytest.approx(0.019, abs=0.001)
