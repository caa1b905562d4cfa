"""Dataset loaders: KITTI, 3DMatch/3DLoMatch, Stanford, ETH, scan folders, ROS bags and the
PointCloud2 decoder; synthetic layouts in tmp_path with known poses, and the shared real data."""

from __future__ import annotations

import contextlib
import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.spatial import cKDTree

from registration import InvalidInputError
from registration.data.loaders import (
    KITTI_00_TR_VELO_CAM0,
    LOADERS,
    ScanSequence,
    eth_sequence,
    folder_sequence,
    kitti_sequence,
    load_pair,
    pairs_at_distance,
    pairs_from_sequence,
    read_eth_points,
    read_eth_poses,
    shared_pairs,
    stanford_pairs,
    threedlomatch_pairs,
    threedmatch_pairs,
)
from registration.data.rosbag import decode_pointcloud2_cdr, read_pointcloud2, rosbag_scans
from registration.io import read_points, write_points
from registration.pairs import SHARED_PAIRS, load_shared_pair
from registration.poses import LogEntry, read_pose, write_3dmatch_log, write_kitti_poses

from .conftest import rotation_error_deg


def _pose(seed: int, scale: float = 2.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    t = np.eye(4)
    t[:3, :3] = q
    t[:3, 3] = rng.uniform(-scale, scale, 3)
    return t


def _cloud(seed: int, n: int = 50) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-5, 5, size=(n, 3))


def _apply(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ t[:3, :3].T + t[:3, 3]


# ---------------------------------------------------------------------------------------------
# KITTI


def _kitti_line(t: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in t[:3].ravel())


def _write_kitti(root: Path, n: int = 5, *, semantic: bool = False, official: bool = True) -> dict[str, Any]:
    """A KITTI dataset root with sequence 00: n scans, calib.txt, times.txt and camera poses made
    from known LiDAR poses (P_k = Tr @ L_k @ inv(Tr))."""
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    tr = KITTI_00_TR_VELO_CAM0
    lidar = [np.eye(4)] + [_pose(100 + k) for k in range(1, n)]
    camera = np.array([tr @ lk @ np.linalg.inv(tr) for lk in lidar])
    scans = []
    for k in range(n):
        pts = np.random.default_rng(k).uniform(-20, 20, size=(40, 4)).astype("<f4")
        pts.tofile(seq / "velodyne" / f"{k:06d}.bin")
        scans.append(pts[:, :3].astype(np.float64))
    p0 = " ".join(["7.1e+02"] + ["0"] * 11)
    (seq / "calib.txt").write_text(f"P0: {p0}\nP1: {p0}\nTr: {_kitti_line(tr)}\n")
    times = 0.1 * np.arange(n) + 0.05
    (seq / "times.txt").write_text("".join(f"{v:e}\n" for v in times))
    if official:
        (root / "poses").mkdir()
        write_kitti_poses(root / "poses" / "00.txt", camera)
    if semantic:  # SemanticKITTI: same frame; here shifted by 1 m so a test sees which file was read
        shifted = camera.copy()
        shifted[:, 0, 3] += 1.0
        write_kitti_poses(seq / "poses.txt", shifted)
    return {"lidar": np.array(lidar), "camera": camera, "scans": scans, "times": times, "seq": seq}


def test_kitti_upstream_layout_gives_lidar_poses_times_and_points(tmp_path: Path) -> None:
    made = _write_kitti(tmp_path)
    seq = kitti_sequence(tmp_path, "00")
    assert len(seq) == 5 and seq.name == "kitti00" and seq.indices == (0, 1, 2, 3, 4)
    assert seq.poses is not None and seq.timestamps is not None
    np.testing.assert_allclose(seq.poses, made["lidar"], atol=1e-12)
    np.testing.assert_allclose(seq.timestamps, made["times"], rtol=1e-6)
    scan = seq[3]
    assert scan.index == 3 and scan.name == "000003"
    np.testing.assert_array_equal(scan.points, made["scans"][3])
    assert scan.timestamp == pytest.approx(0.35)
    assert seq[-1].index == 4 and len(seq[1:3]) == 2 and seq[1:3].indices == (1, 2)
    with pytest.raises(IndexError):
        seq[5]
    # consecutive pairs by default: scan k+1 onto scan k, T = inv(L_k) @ L_k+1
    pairs = list(pairs_from_sequence(seq))
    assert [p.name for p in pairs] == ["kitti00_1_0", "kitti00_2_1", "kitti00_3_2", "kitti00_4_3"]
    lid = made["lidar"]
    for k, p in enumerate(pairs):
        np.testing.assert_allclose(p.T_target_source, np.linalg.inv(lid[k]) @ lid[k + 1], atol=1e-12)
        np.testing.assert_array_equal(p.source, made["scans"][k + 1])
        np.testing.assert_array_equal(p.target, made["scans"][k])
        assert (p.rot_tol_deg, p.trans_tol) == (5.0, 0.6)
    # a world point seen from both scans lands on itself
    p = next(pairs_from_sequence(seq, [(4, 1)], rot_tol_deg=2.0, trans_tol=0.5, prefix="x"))
    assert p.name == "x_4_1" and (p.rot_tol_deg, p.trans_tol) == (2.0, 0.5)
    w = _cloud(7)
    np.testing.assert_allclose(_apply(p.T_target_source, _apply(np.linalg.inv(lid[4]), w)),
                               _apply(np.linalg.inv(lid[1]), w), atol=1e-9)


def test_kitti_prefers_semantickitti_poses_and_reads_a_sequence_folder(tmp_path: Path) -> None:
    made = _write_kitti(tmp_path, semantic=True)
    seq = kitti_sequence(tmp_path, 0)  # int sequence numbers are zero-padded
    assert seq.poses is not None
    shift = np.linalg.inv(KITTI_00_TR_VELO_CAM0)[:3, :3] @ np.array([1.0, 0, 0])
    np.testing.assert_allclose(seq.poses[2][:3, 3], made["lidar"][2][:3, 3] + shift, atol=1e-9)
    # official poses when asked; a sequence folder finds ../../poses/00.txt without poses.txt
    official = kitti_sequence(tmp_path, poses=tmp_path / "poses" / "00.txt")
    assert official.poses is not None
    np.testing.assert_allclose(official.poses, made["lidar"], atol=1e-12)
    (made["seq"] / "poses.txt").unlink()
    from_seq_dir = kitti_sequence(made["seq"])
    assert from_seq_dir.poses is not None
    np.testing.assert_allclose(from_seq_dir.poses, made["lidar"], atol=1e-12)


def test_kitti_without_poses_and_with_a_subset_of_frames(tmp_path: Path) -> None:
    made = _write_kitti(tmp_path, official=False)
    seq = kitti_sequence(tmp_path)
    assert seq.poses is None and seq[0].T_world_scan is None
    with pytest.raises(InvalidInputError, match="has no poses"):
        pairs_from_sequence(seq)
    # frames 0, 2, 4 only: poses are picked by frame number
    for k in (1, 3):
        (made["seq"] / "velodyne" / f"{k:06d}.bin").unlink()
    write_kitti_poses(tmp_path / "p.txt", made["camera"])
    sub = kitti_sequence(tmp_path, poses=tmp_path / "p.txt")
    assert sub.indices == (0, 2, 4) and sub.poses is not None
    np.testing.assert_allclose(sub.poses[1], made["lidar"][2], atol=1e-12)
    p = next(pairs_from_sequence(sub, [(4, 2)]))
    lid = made["lidar"]
    np.testing.assert_allclose(p.T_target_source, np.linalg.inv(lid[2]) @ lid[4], atol=1e-12)
    with pytest.raises(InvalidInputError, match=r"has no scan 3 \(3 scans, indices 0..4\)"):
        pairs_from_sequence(sub, [(3, 2)])


def test_kitti_errors_name_paths_and_counts(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="no such folder"):
        kitti_sequence(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InvalidInputError, match="not a KITTI odometry folder"):
        kitti_sequence(tmp_path / "empty")
    made = _write_kitti(tmp_path / "k", n=5)
    write_kitti_poses(tmp_path / "four.txt", made["camera"][:4])
    four = r"four.txt: 4 poses \(frames 0-3\).* 5 scans up to frame 4; 1 scans have no pose line"
    with pytest.raises(InvalidInputError, match=four):
        kitti_sequence(tmp_path / "k", poses=tmp_path / "four.txt")
    (tmp_path / "bad.txt").write_text("1 0 0 0 0 1 0 0 0 0 1\n")
    with pytest.raises(InvalidInputError, match=r"bad.txt line 1: expected 12 numbers, got 11"):
        kitti_sequence(tmp_path / "k", poses=tmp_path / "bad.txt")
    (made["seq"] / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(InvalidInputError, match=r"times.txt: 2 times .* 5 scans"):
        kitti_sequence(tmp_path / "k")
    (made["seq"] / "times.txt").unlink()
    (made["seq"] / "calib.txt").unlink()
    with pytest.raises(InvalidInputError, match=r"calib.txt: no such file.*pass calib="):
        kitti_sequence(tmp_path / "k")
    (made["seq"] / "calib.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(InvalidInputError, match="no 'Tr:' line"):
        kitti_sequence(tmp_path / "k")
    (made["seq"] / "velodyne" / "scan_a.bin").write_bytes(b"")
    with pytest.raises(InvalidInputError, match="must be its frame number"):
        kitti_sequence(tmp_path / "k", calib=KITTI_00_TR_VELO_CAM0)


def test_pairs_at_distance_chain_along_a_straight_drive() -> None:
    k = 12
    poses = np.repeat(np.eye(4)[None], k, axis=0)
    poses[:, 0, 3] = np.arange(k) * 1.0  # 1 m per frame
    poses[5, 0, 3] += 0.5  # frame 5 at 5.5 m
    seq = ScanSequence("line", tuple(Path(f"{i}.npy") for i in range(k)), tuple(range(100, 100 + k)),
                       None, poses, 5.0, 0.6)
    assert pairs_at_distance(seq, 3.0, 0.2) == [(103, 100), (106, 103), (109, 106)]
    # from frame 1: 4.5 (frame 5) is in 4.5 +- 0.1, then 5.5 -> 10 is 4.5 again
    assert pairs_at_distance(seq[1:], 4.5, 0.1) == [(105, 101), (110, 105)]
    assert pairs_at_distance(seq, 50.0, 1.0) == []
    with pytest.raises(InvalidInputError, match="distance must be positive"):
        pairs_at_distance(seq, -1.0, 0.1)


# ---------------------------------------------------------------------------------------------
# 3DMatch / 3DLoMatch


def _write_3dmatch(scene: Path, gt: Path, n: int = 3) -> dict[str, Any]:
    """Fragments in their own frames and gt.log entries i<j with T_i_j, p_i = T p_j."""
    scene.mkdir(parents=True, exist_ok=True)
    gt.mkdir(parents=True, exist_ok=True)
    world = _cloud(1, 80)
    t_world_frag = [_pose(10 + k) for k in range(n)]
    frags = []
    for k in range(n):
        frag = _apply(np.linalg.inv(t_world_frag[k]), world)
        write_points(scene / f"cloud_bin_{k}.ply", frag)
        frags.append(frag)
    entries = [LogEntry(i, j, n, np.linalg.inv(t_world_frag[i]) @ t_world_frag[j])
               for i in range(n) for j in range(i + 1, n)]
    write_3dmatch_log(gt / "gt.log", entries)
    (gt / "gt_overlap.log").write_text("".join(f"{e.i},{e.j},{0.1 + 0.2 * (e.i + e.j) / n:.4f}\n"
                                               for e in entries))
    return {"frags": frags, "entries": entries}


def test_3dmatch_pairs_follow_the_log_convention(tmp_path: Path) -> None:
    made = _write_3dmatch(tmp_path / "scene", tmp_path / "scene")
    pairs = list(threedmatch_pairs(tmp_path / "scene"))
    assert [p.name for p in pairs] == ["scene_1_0", "scene_2_0", "scene_2_1"]
    for p, e in zip(pairs, made["entries"], strict=True):  # source = fragment j, target = fragment i
        np.testing.assert_array_equal(p.source, made["frags"][e.j])
        np.testing.assert_array_equal(p.target, made["frags"][e.i])
        np.testing.assert_allclose(_apply(p.T_target_source, p.source), p.target, atol=1e-9)
        assert (p.rot_tol_deg, p.trans_tol) == (15.0, 0.3)
    sel = list(threedmatch_pairs(tmp_path / "scene", select=[(2, 1), (1, 0)], prefix="r"))
    assert [p.name for p in sel] == ["r_2_1", "r_1_0"]
    # overlaps: 0-1 0.1667, 0-2 0.2333, 1-2 0.3
    mid = list(threedmatch_pairs(tmp_path / "scene", min_overlap=0.2, max_overlap=0.25))
    assert [p.name for p in mid] == ["scene_2_0"]
    with pytest.raises(InvalidInputError, match=r"no entry for \(source, target\) \(0, 1\)"):
        threedmatch_pairs(tmp_path / "scene", select=[(0, 1)])


def test_3dmatch_official_evaluation_folder_and_3dlomatch_gt(tmp_path: Path) -> None:
    _write_3dmatch(tmp_path / "7-scenes-x", tmp_path / "7-scenes-x-evaluation")
    assert len(list(threedmatch_pairs(tmp_path / "7-scenes-x"))) == 3
    lo = tmp_path / "benchmarks" / "3DLoMatch" / "7-scenes-x"
    lo.mkdir(parents=True)
    log = (tmp_path / "7-scenes-x-evaluation" / "gt.log").read_text().splitlines()
    (lo / "gt.log").write_text("\n".join(log[5:10]) + "\n")  # only the entry 0 2
    pairs = list(threedlomatch_pairs(tmp_path / "7-scenes-x", lo))
    assert [p.name for p in pairs] == ["3dlomatch_7-scenes-x_2_0"]
    assert LOADERS["3dlomatch"] is threedlomatch_pairs


def test_3dmatch_errors(tmp_path: Path) -> None:
    (tmp_path / "s").mkdir()
    with pytest.raises(InvalidInputError, match=r"no gt.log in the scene folder or in s-evaluation/"):
        threedmatch_pairs(tmp_path / "s")
    _write_3dmatch(tmp_path / "t", tmp_path / "t")
    (tmp_path / "t" / "cloud_bin_2.ply").unlink()
    with pytest.raises(InvalidInputError, match=r"cloud_bin_2.ply: no such fragment \(1 of 3 fragments"):
        threedmatch_pairs(tmp_path / "t")
    assert [p.name for p in threedmatch_pairs(tmp_path / "t", missing="skip")] == ["t_1_0"]
    (tmp_path / "t" / "gt_overlap.log").unlink()
    with pytest.raises(InvalidInputError, match=r"gt_overlap.log: no such file"):
        threedmatch_pairs(tmp_path / "t", min_overlap=0.1)
    (tmp_path / "t" / "gt.log").write_text("0 1 3\n1 0 0 0\n")
    with pytest.raises(InvalidInputError, match=r"gt.log: entry '0 1 3' at line 1 has 1 of 4 matrix rows"):
        threedmatch_pairs(tmp_path / "t")


# ---------------------------------------------------------------------------------------------
# Stanford


def test_stanford_pairs_onto_the_reference(tmp_path: Path) -> None:
    world = _cloud(3, 60)
    poses = {"a.ply": np.eye(4), "b.ply": _pose(21, 0.05), "c.ply": _pose(22, 0.05)}
    lines = ["camera 0 0 1 0 0 0 1"]
    from scipy.spatial.transform import Rotation

    for name, t in poses.items():
        write_points(tmp_path / name, _apply(np.linalg.inv(t), world))
        qx, qy, qz, qw = Rotation.from_matrix(t[:3, :3].T).as_quat()  # the conf stores the conjugate
        vals = [*t[:3, 3], qx, qy, qz, qw]
        lines.append(f"bmesh {name} {' '.join(repr(float(v)) for v in vals)}")
    (tmp_path / "obj.conf").write_text("\n".join(lines) + "\n")
    pairs = list(stanford_pairs(tmp_path))
    assert [p.name for p in pairs] == ["obj_b_a", "obj_c_a"]
    for p in pairs:
        np.testing.assert_allclose(_apply(p.T_target_source, p.source), p.target, atol=1e-9)
        assert (p.rot_tol_deg, p.trans_tol) == (5.0, 0.01)
    onto_c = list(stanford_pairs(tmp_path, reference="c.ply", select=["a.ply"]))
    assert [p.name for p in onto_c] == ["obj_a_c"]
    a_onto_c = onto_c[0]
    np.testing.assert_allclose(_apply(a_onto_c.T_target_source, a_onto_c.source), a_onto_c.target, atol=1e-9)
    (tmp_path / "b.ply").unlink()
    with pytest.raises(InvalidInputError, match=r"b.ply: no such file \(1 of 2 scans listed in obj.conf"):
        stanford_pairs(tmp_path)
    assert [p.name for p in stanford_pairs(tmp_path, missing="skip")] == ["obj_c_a"]
    with pytest.raises(InvalidInputError, match=r"no scan 'z\.ply'"):
        stanford_pairs(tmp_path, reference="z.ply")
    (tmp_path / "other.conf").write_text("bmesh a.ply 0 0 0 0 0 0 1\n")
    with pytest.raises(InvalidInputError, match=r"2 .conf files \(obj.conf, other.conf\); pass conf="):
        stanford_pairs(tmp_path)


# ---------------------------------------------------------------------------------------------
# ETH


_ETH_HEADER = "poseId, timestamp, " + ", ".join(f"T{r}{c}" for r in range(4) for c in range(4))


def _write_eth(root: Path, ids: list[int]) -> dict[int, Any]:
    """ASL layout: local_frame/Hokuyo_<k>.csv (scanner frame), global_frame/PointCloud<k>.csv
    (= T @ local) and global_frame/pose_scanner_leica.csv."""
    (root / "local_frame").mkdir(parents=True)
    (root / "global_frame").mkdir()
    made = {}
    rows = [_ETH_HEADER]
    for k in ids:
        t = _pose(200 + k, 5.0)
        local = _cloud(300 + k, 30)
        glob = _apply(t, local)
        for path, pts in ((root / "local_frame" / f"Hokuyo_{k}.csv", local),
                          (root / "global_frame" / f"PointCloud{k}.csv", glob)):
            body = "".join(f"{1e9 + i}, {float(x)!r}, {float(y)!r}, {float(z)!r}, 1200, 7\n"
                           for i, (x, y, z) in enumerate(pts))
            path.write_text("timestamp, x, y, z, intensities, returns\n" + body)
        rows.append(f"{k}, {1.3e9 + k:.6f}, " + ", ".join(repr(float(v)) for v in t.ravel()))
        made[k] = {"T": t, "local": local, "global": glob}
    (root / "global_frame" / "pose_scanner_leica.csv").write_text("\n".join(rows) + "\n")
    return made


def test_eth_local_and_global_frames(tmp_path: Path) -> None:
    made = _write_eth(tmp_path / "apartment", [0, 1, 2, 10])
    seq = eth_sequence(tmp_path / "apartment")
    assert seq.indices == (0, 1, 2, 10) and seq.name == "eth_apartment"  # 10 after 2
    assert seq.poses is not None and seq.timestamps is not None
    s = seq[3]
    assert s.name == "Hokuyo_10" and s.timestamp == pytest.approx(1.3e9 + 10)
    np.testing.assert_allclose(s.points, made[10]["local"], atol=1e-12)
    np.testing.assert_allclose(_apply(s.T_world_scan, s.points), made[10]["global"], atol=1e-9)
    for p in pairs_from_sequence(seq):
        src, tgt = (int(x) for x in p.name.split("_")[-2:])
        np.testing.assert_allclose(_apply(p.T_target_source, p.source),
                                   _apply(np.linalg.inv(made[tgt]["T"]), made[src]["global"]), atol=1e-9)
        assert (p.rot_tol_deg, p.trans_tol) == (5.0, 0.3)
    g = eth_sequence(tmp_path / "apartment", frame="global")
    assert g.poses is not None and np.array_equal(g.poses[2], np.eye(4))
    np.testing.assert_allclose(g[2].points, made[2]["global"], atol=1e-12)


def test_eth_errors(tmp_path: Path) -> None:
    _write_eth(tmp_path / "e", [0, 1])
    (tmp_path / "e" / "local_frame" / "Hokuyo_5.csv").write_text("x,y,z\n1,2,3\n")
    with pytest.raises(InvalidInputError, match=r"2 poses \(ids 0-1\).* 3 scans and 1 of them have no pose "
                                                 r"\(first: Hokuyo_5.csv\)"):
        eth_sequence(tmp_path / "e")
    (tmp_path / "Hokuyo_9.csv").write_text("a, b, c\n1,2,3\n")
    with pytest.raises(InvalidInputError, match=r"Hokuyo_9.csv: the header has no 'x' column"):
        read_eth_points(tmp_path / "Hokuyo_9.csv")
    (tmp_path / "Hokuyo_7.csv").write_text("x, y, z\n")  # numpy warned before the error (make test showed it)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InvalidInputError, match=r"Hokuyo_7.csv: the file holds no points"):
            read_eth_points(tmp_path / "Hokuyo_7.csv")
    (tmp_path / "Hokuyo_8.csv").write_text("x, y, z\n1,2,oops\n")
    with pytest.raises(InvalidInputError, match=r"Hokuyo_8.csv: not a CSV table of numbers"):
        read_eth_points(tmp_path / "Hokuyo_8.csv")
    (tmp_path / "p.csv").write_text(_ETH_HEADER + "\n0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0\n")
    with pytest.raises(InvalidInputError, match=r"p.csv line 2: last row is \[0 0 0 0\]"):
        read_eth_poses(tmp_path / "p.csv")
    (tmp_path / "q.csv").write_text("id, t, a\n")
    with pytest.raises(InvalidInputError, match=r"q.csv: expected a header 'poseId, timestamp, T00"):
        read_eth_poses(tmp_path / "q.csv")
    (tmp_path / "none").mkdir()
    with pytest.raises(InvalidInputError, match=r"no Hokuyo_<k>.csv scans"):
        eth_sequence(tmp_path / "none")


# ---------------------------------------------------------------------------------------------
# a folder of scans


def test_folder_with_kitti_style_and_tum_poses(tmp_path: Path) -> None:
    world = _cloud(5, 40)
    poses = [_pose(400 + k) for k in range(11)]
    for k, t in enumerate(poses):
        write_points(tmp_path / f"scan_{k}.pcd", _apply(np.linalg.inv(t), world))
    write_kitti_poses(tmp_path / "poses.txt", np.array(poses))
    seq = folder_sequence(tmp_path, tmp_path / "poses.txt")
    assert [Path(p).name for p in seq.paths][:3] == ["scan_0.pcd", "scan_1.pcd", "scan_2.pcd"]
    assert seq.paths[-1].name == "scan_10.pcd" and seq.timestamps is None
    for p in pairs_from_sequence(seq, [(10, 3), (1, 0)]):
        np.testing.assert_allclose(_apply(p.T_target_source, p.source), p.target, atol=1e-9)
    from scipy.spatial.transform import Rotation

    tum = "# timestamp tx ty tz qx qy qz qw\n" + "".join(
        f"{100 + 0.5 * k} {' '.join(repr(float(v)) for v in t[:3, 3])} "
        f"{' '.join(repr(float(v)) for v in Rotation.from_matrix(t[:3, :3]).as_quat())}\n"
        for k, t in enumerate(poses))
    (tmp_path / "traj.tum").write_text(tum)
    with pytest.raises(InvalidInputError, match=r"scans of 2 kinds \(.pcd, .txt\); pass pattern="):
        folder_sequence(tmp_path, tmp_path / "traj.tum")  # poses.txt is not this pose file
    seq2 = folder_sequence(tmp_path, tmp_path / "traj.tum", pattern="*.pcd", name="f")
    assert seq2.timestamps is not None and seq2[4].timestamp == pytest.approx(102.0)
    assert seq2.poses is not None
    np.testing.assert_allclose(seq2.poses, np.array(poses), atol=1e-12)


def test_folder_errors_name_the_counts(tmp_path: Path) -> None:
    for k in range(10):
        write_points(tmp_path / f"{k:03d}.npy", _cloud(k, 5))
    write_kitti_poses(tmp_path / "poses.txt", np.repeat(np.eye(4)[None], 9, axis=0))
    with pytest.raises(InvalidInputError, match=r"poses.txt: 9 poses, but .* has 10 scans"):
        folder_sequence(tmp_path, tmp_path / "poses.txt")
    other = tmp_path.parent / f"{tmp_path.name}_poses"
    other.mkdir()
    (other / "p7.txt").write_text("1 2 3 4 5 6 7\n")
    with pytest.raises(InvalidInputError, match=r"p7.txt line 1: 7 numbers; a pose file has 12 .* or 8"):
        folder_sequence(tmp_path, other / "p7.txt", pattern="*.npy")
    (other / "bad.tum").write_text("0 0 0 0 0 0 0 2\n")
    with pytest.raises(InvalidInputError, match=r"bad.tum line 1: quaternion .* has norm 2"):
        folder_sequence(tmp_path, other / "bad.tum", pattern="*.npy")
    write_points(tmp_path / "extra.ply", _cloud(99, 5))
    with pytest.raises(InvalidInputError, match=r"scans of 3 kinds \(.npy, .ply, .txt\); pass pattern="):
        folder_sequence(tmp_path)
    assert len(folder_sequence(tmp_path, pattern="*.npy")) == 10
    (tmp_path / "extra.ply").unlink()
    write_kitti_poses(tmp_path / "poses.txt", np.repeat(np.eye(4)[None], 10, axis=0))
    assert len(folder_sequence(tmp_path, tmp_path / "poses.txt", pattern="*")) == 10  # not poses.txt
    with pytest.raises(InvalidInputError, match=r"no scan files matching '\*\.las'"):
        folder_sequence(tmp_path, pattern="*.las")
    with pytest.raises(InvalidInputError, match=r"p.txt: no such file"):
        folder_sequence(tmp_path, tmp_path / "p.txt", pattern="*.npy")


def test_load_pair_and_registry(tmp_path: Path) -> None:
    t = _pose(9)
    src = _cloud(1, 20)
    write_points(tmp_path / "s.ply", src)
    write_points(tmp_path / "t.ply", _apply(t, src))
    np.save(tmp_path / "gt.npy", t)
    p = load_pair("p", tmp_path / "s.ply", tmp_path / "t.ply", tmp_path / "gt.npy",
                  rot_tol_deg=3, trans_tol=0.1)
    np.testing.assert_allclose(_apply(p.T_target_source, p.source), p.target, atol=1e-9)
    q = load_pair("q", tmp_path / "s.ply", tmp_path / "t.ply", t, rot_tol_deg=3, trans_tol=0.1)
    np.testing.assert_array_equal(q.T_target_source, t)
    with pytest.raises(InvalidInputError, match="trans_tol must be a positive number"):
        load_pair("q", tmp_path / "s.ply", tmp_path / "t.ply", t, rot_tol_deg=3, trans_tol=0)
    assert set(LOADERS) == {"kitti", "3dmatch", "3dlomatch", "stanford", "eth", "folder", "rosbag"}
    assert LOADERS["kitti"] is kitti_sequence and LOADERS["rosbag"] is rosbag_scans
    with pytest.raises(InvalidInputError, match="unknown shared pair 'nope'"):
        shared_pairs(tmp_path, ["nope"])


# ---------------------------------------------------------------------------------------------
# PointCloud2


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


_DT = {"f4": 7, "f8": 8, "u1": 2, "u2": 4, "u4": 6, "i1": 1}


def _cloud_msg(ts: Any, pts: np.ndarray, *, layout: str, stamp_ns: int = 1_500_000_000,
               frame: str = "lidar") -> tuple[Any, np.ndarray, np.ndarray | None]:
    """A PointCloud2 of ``pts`` in one of several layouts; returns (msg, finite points expected,
    the per-point times expected or None)."""
    n = len(pts)
    big = layout == "bigendian"
    e = ">" if big else "<"
    height, width = (4, n // 4) if layout == "organised" else (1, n)
    if layout in ("packed", "bigendian"):
        spec = [("x", "f4", 0), ("y", "f4", 4), ("z", "f4", 8)]
        step = 12
    elif layout == "padded":  # x y z, pad, intensity, ring, pad, t (Ouster-like, 32 bytes)
        spec = [("x", "f4", 0), ("y", "f4", 4), ("z", "f4", 8), ("intensity", "f4", 16), ("ring", "u2", 20),
                ("t", "u4", 24)]
        step = 32
    elif layout == "float64":
        spec = [("intensity", "u1", 0), ("x", "f8", 8), ("y", "f8", 16), ("z", "f8", 24), ("time", "f8", 32)]
        step = 40
    elif layout == "organised":
        spec = [("x", "f4", 0), ("y", "f4", 4), ("z", "f4", 8), ("timestamp", "f8", 16)]
        step = 24
    else:
        raise AssertionError(layout)
    dtype = np.dtype({"names": [s[0] for s in spec], "formats": [e + s[1] for s in spec],
                      "offsets": [s[2] for s in spec], "itemsize": step})
    rec = np.zeros(n, dtype=dtype)
    for k, c in enumerate("xyz"):
        rec[c] = pts[:, k]
    tname = next((s[0] for s in spec if s[0] in ("t", "time", "timestamp")), None)
    times = None
    if tname is not None:
        times = np.arange(n, dtype=np.float64) * 1000.0
        rec[tname] = times
    if "intensity" in rec.dtype.names:
        rec["intensity"] = 7
    row_step = width * step
    data = rec.tobytes()
    if layout == "organised":  # 8 bytes of padding after each row
        row_step += 8
        rows = [data[r * width * step:(r + 1) * width * step] + b"\xee" * 8 for r in range(height)]
        data = b"".join(rows)
    m = ts.types
    header = m["std_msgs/msg/Header"](stamp=m["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                                                nanosec=stamp_ns % 10**9),
                                      frame_id=frame)
    pf = m["sensor_msgs/msg/PointField"]
    fields = [pf(name=s[0], offset=s[2], datatype=_DT[s[1]], count=1) for s in spec]
    msg = m["sensor_msgs/msg/PointCloud2"](header=header, height=height, width=width, fields=fields,
                                           is_bigendian=big, point_step=step, row_step=row_step,
                                           data=np.frombuffer(data, dtype=np.uint8), is_dense=False)
    stored = rec[["x", "y", "z"]]
    expect = np.stack([stored["x"], stored["y"], stored["z"]], axis=1).astype(np.float64)
    keep = np.isfinite(expect).all(axis=1)
    return msg, expect[keep], None if times is None else times[keep]


LAYOUTS = ["packed", "padded", "float64", "bigendian", "organised"]


def _points(seed: int, n: int = 24, nans: bool = False) -> np.ndarray:
    pts = np.random.default_rng(seed).uniform(-30, 30, size=(n, 3))
    if nans:
        pts[[1, 6, 7, 20]] = np.nan
        pts[11, 2] = np.nan
    return pts


@pytest.mark.parametrize("layout", LAYOUTS)
def test_pointcloud2_layouts_decode_from_messages_and_cdr(layout: str) -> None:
    ts = _typestore()
    msg, expect, times = _cloud_msg(ts, _points(1, nans=layout == "organised"), layout=layout)
    if layout == "organised":
        assert len(expect) == 24 - 5
    pts = read_pointcloud2(msg)
    assert pts.dtype == np.float64 and pts.shape == expect.shape
    np.testing.assert_array_equal(pts, expect)
    got, got_t = read_pointcloud2(msg, return_times=True)
    np.testing.assert_array_equal(got, expect)
    assert (got_t is None) == (times is None)
    if times is not None:
        np.testing.assert_array_equal(got_t, times)
    for little in (True, False):
        raw = bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2", little_endian=little))
        dec = decode_pointcloud2_cdr(raw, return_times=True)
        assert dec.frame_id == "lidar" and dec.stamp_ns == 1_500_000_000 and dec.timestamp == 1.5
        np.testing.assert_array_equal(dec.points, expect)
        if times is not None:
            np.testing.assert_array_equal(dec.times, times)
        assert decode_pointcloud2_cdr(raw).times is None


def _with(msg: Any, **changes: Any) -> Any:
    import dataclasses

    return dataclasses.replace(msg, **changes)


def test_pointcloud2_malformed_layouts_raise_with_the_numbers() -> None:
    ts = _typestore()
    msg, _, _ = _cloud_msg(ts, _points(2), layout="padded")
    pf = ts.types["sensor_msgs/msg/PointField"]
    with pytest.raises(InvalidInputError, match=r"field 'z' at offset 8 with 1 x 4 bytes ends at byte 12, "
                                                r"but point_step is 10"):
        read_pointcloud2(_with(msg, point_step=10))
    with pytest.raises(InvalidInputError, match=r"data holds 700 bytes, but height 1 x width 24 points at "
                                                r"point_step 32 need 768"):
        read_pointcloud2(_with(msg, data=msg.data[:700]))
    with pytest.raises(InvalidInputError, match=r"no 'z' field \(fields: x@0, y@4, intensity@16"):
        read_pointcloud2(_with(msg, fields=[f for f in msg.fields if f.name != "z"]))
    bad_type = [pf(name=f.name, offset=f.offset, datatype=3 if f.name == "x" else f.datatype, count=1)
                for f in msg.fields]
    with pytest.raises(InvalidInputError,
                       match=r"field 'x' has datatype 3 \(INT16\); x, y and z must be FLOAT32"):
        read_pointcloud2(_with(msg, fields=bad_type))
    bad_time = [pf(name=f.name, offset=f.offset, datatype=9 if f.name == "t" else f.datatype, count=1)
                for f in msg.fields]
    read_pointcloud2(_with(msg, fields=bad_time))  # the time field is only read on request
    with pytest.raises(InvalidInputError,
                       match=r"field 't' has datatype 9, which is not a PointField datatype"):
        read_pointcloud2(_with(msg, fields=bad_time), return_times=True)
    with pytest.raises(InvalidInputError, match=r"field 'x' appears 2 times"):
        read_pointcloud2(_with(msg, fields=[*msg.fields, pf(name="x", offset=28, datatype=7, count=1)]))
    with pytest.raises(InvalidInputError,
                       match=r"row_step 100 is shorter than a row of width 6 x point_step 32"):
        read_pointcloud2(_with(msg, height=4, width=6, row_step=100))
    with pytest.raises(InvalidInputError, match=r"height 4 x width 6 points at point_step 32 at row_step 200 "
                                                r"need 792"):
        read_pointcloud2(_with(msg, height=4, width=6, row_step=200))
    with pytest.raises(InvalidInputError, match="not a PointCloud2 message: str has no attribute 'fields'"):
        read_pointcloud2("cloud")
    empty = read_pointcloud2(_with(msg, width=0, data=np.zeros(0, np.uint8)))
    assert empty.shape == (0, 3)


def test_pointcloud2_cdr_garbage_raises_invalid_input_only() -> None:
    ts = _typestore()
    msg, expect, _ = _cloud_msg(ts, _points(3), layout="padded")
    raw = bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
    np.testing.assert_array_equal(decode_pointcloud2_cdr(raw).points, expect)
    with pytest.raises(InvalidInputError, match=r"CDR message of 3 bytes is shorter than its 4-byte"):
        decode_pointcloud2_cdr(raw[:3])
    with pytest.raises(InvalidInputError, match=r"CDR encapsulation 0x0007 is not supported"):
        decode_pointcloud2_cdr(b"\x00\x07\x00\x00" + raw[4:])
    with pytest.raises(InvalidInputError, match=rf"ends at byte {len(raw) - 700} inside data \(768 bytes\)"):
        decode_pointcloud2_cdr(raw[:len(raw) - 700])
    cuts = sorted({*range(4, 140), *range(140, len(raw) - 1, 37)})
    for cut in cuts:  # every truncation is refused with our error, never struct.error/IndexError
        with pytest.raises(InvalidInputError):
            decode_pointcloud2_cdr(raw[:cut])
    rng = np.random.default_rng(0)
    for _ in range(300):  # flipped bytes: decodes to something or raises InvalidInputError
        b = bytearray(raw)
        for pos in rng.integers(0, 140, size=3):
            b[pos] = int(rng.integers(0, 256))
        with contextlib.suppress(InvalidInputError):
            decode_pointcloud2_cdr(bytes(b), return_times=bool(rng.integers(0, 2)))
    for _ in range(200):
        body = rng.integers(0, 256, size=int(rng.integers(0, 200))).astype(np.uint8).tobytes()
        with contextlib.suppress(InvalidInputError):
            decode_pointcloud2_cdr(b"\x00\x01\x00\x00" + body)


# ---------------------------------------------------------------------------------------------
# bags


def _yaw_pose_msg(ts: Any, kind: str, stamp_ns: int, yaw: float, xyz: tuple[float, float, float]) -> Any:
    m = ts.types
    header = m["std_msgs/msg/Header"](stamp=m["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                                                nanosec=stamp_ns % 10**9),
                                      frame_id="odom")
    zero = m["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
    pose = m["geometry_msgs/msg/Pose"](
        position=m["geometry_msgs/msg/Point"](x=xyz[0], y=xyz[1], z=xyz[2]),
        orientation=m["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
    if kind == "odometry":
        cov = np.zeros(36)
        return m["nav_msgs/msg/Odometry"](
            header=header, child_frame_id="base_link",
            pose=m["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
            twist=m["geometry_msgs/msg/TwistWithCovariance"](
                twist=m["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                covariance=cov))
    return m["geometry_msgs/msg/PoseStamped"](header=header, pose=pose)


def _write_bag(path: Path, storage: str, *, pose_kind: str = "odometry", extra_cloud_topic: bool = False
               ) -> list[tuple[np.ndarray, np.ndarray | None]]:
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = _typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    expected = []
    with Writer(path, version=9, storage_plugin=plugin) as w:
        clouds = w.add_connection("/lidar/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        poses = w.add_connection("/odom", "nav_msgs/msg/Odometry" if pose_kind == "odometry"
                                 else "geometry_msgs/msg/PoseStamped", typestore=ts)
        if extra_cloud_topic:
            w.add_connection("/other", "sensor_msgs/msg/PointCloud2", typestore=ts)
        base = 1_700_000_000 * 10**9
        trajectory = [(0, 0.0, (0.0, 0.0, 0.0)), (10**9, math.pi / 2, (1.0, 2.0, 0.0)),
                      (2 * 10**9, math.pi / 2, (1.0, 2.0, 3.0))]
        for stamp, yaw, xyz in trajectory:
            raw = ts.serialize_cdr(_yaw_pose_msg(ts, pose_kind, base + stamp, yaw, xyz),
                                   poses.msgtype)
            w.write(poses, base + stamp + 1000, raw)
        for k, layout in enumerate(LAYOUTS):
            stamp = base + k * 500_000_000  # 0, 0.5, 1.0, 1.5, 2.0 s
            msg, expect, times = _cloud_msg(ts, _points(10 + k, nans=layout == "organised"), layout=layout,
                                            stamp_ns=stamp)
            w.write(clouds, stamp + 5_000_000, ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))
            expected.append((expect, times))
    return expected


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_rosbag_scans_read_back_the_clouds_and_interpolate_poses(tmp_path: Path, storage: str) -> None:
    bag = tmp_path / f"bag_{storage}"
    expected = _write_bag(bag, storage)
    suffix = ".mcap" if storage == "mcap" else ".db3"
    assert len(list(bag.glob(f"*{suffix}"))) == 1
    scans = list(rosbag_scans(bag))
    assert [s.index for s in scans] == [0, 1, 2, 3, 4]
    assert scans[1].name == "/lidar/points:1"
    for s, (expect, _) in zip(scans, expected, strict=True):
        np.testing.assert_array_equal(s.points, expect)
        assert s.T_world_scan is None and s.point_times is None
    assert [s.timestamp for s in scans] == pytest.approx([1.7e9 + 0.5 * k for k in range(5)], abs=1e-6)
    posed = list(rosbag_scans(next(bag.glob(f"*{suffix}")), "/lidar/points", pose_topic="/odom",
                              return_times=True))
    for s, (_, times) in zip(posed, expected, strict=True):
        assert (s.point_times is None) == (times is None)
        if times is not None:
            np.testing.assert_array_equal(s.point_times, times)
    t_half = posed[1].T_world_scan  # halfway between yaw 0 at (0,0,0) and yaw 90 at (1,2,0)
    assert t_half is not None
    np.testing.assert_allclose(t_half[:3, 3], [0.5, 1.0, 0.0], atol=1e-12)
    assert rotation_error_deg(t_half[:3, :3], np.eye(3)) == pytest.approx(45.0, abs=1e-9)
    assert posed[1].T_world_scan[1, 0] > 0  # a positive yaw
    np.testing.assert_allclose(posed[4].T_world_scan[:3, 3], [1.0, 2.0, 3.0], atol=1e-12)  # the last pose
    ext = np.eye(4)
    ext[:3, 3] = [0.0, 0.0, 1.5]
    lifted = list(rosbag_scans(bag, pose_topic="/odom", T_body_sensor=ext))
    np.testing.assert_allclose(lifted[0].T_world_scan[:3, 3], [0.0, 0.0, 1.5], atol=1e-12)
    short_gap = list(rosbag_scans(bag, pose_topic="/odom", max_pose_gap=0.5))
    assert short_gap[1].T_world_scan is None and short_gap[2].T_world_scan is not None


def test_rosbag_pose_stamped_and_errors(tmp_path: Path) -> None:
    bag = tmp_path / "b"
    _write_bag(bag, "sqlite3", pose_kind="pose", extra_cloud_topic=True)
    with pytest.raises(InvalidInputError,
                       match=r"the bag has 2 PointCloud2 topics; pass topic= \(topics: /lidar"):
        rosbag_scans(bag)
    scans = list(rosbag_scans(bag, "/lidar/points", pose_topic="/odom"))
    assert scans[3].T_world_scan is not None
    np.testing.assert_allclose(scans[3].T_world_scan[:3, 3], [1.0, 2.0, 1.5], atol=1e-12)
    with pytest.raises(InvalidInputError, match=r"no topic /nope in the bag"):
        rosbag_scans(bag, "/nope")
    with pytest.raises(InvalidInputError,
                       match=r"topic /odom is geometry_msgs/msg/PoseStamped, expected one of sensor_msgs"):
        rosbag_scans(bag, "/odom")
    with pytest.raises(InvalidInputError,
                       match=r"topic /lidar/points is sensor_msgs/msg/PointCloud2, expected"):
        rosbag_scans(bag, "/lidar/points", pose_topic="/lidar/points")
    with pytest.raises(InvalidInputError, match="no such bag"):
        rosbag_scans(tmp_path / "absent")
    (tmp_path / "notabag").mkdir()
    with pytest.raises(InvalidInputError, match=r"not a rosbag2 folder \(no metadata.yaml\)"):
        rosbag_scans(tmp_path / "notabag")


def test_rosbag_malformed_message_names_topic_and_index(tmp_path: Path) -> None:
    from rosbags.rosbag2 import Writer

    ts = _typestore()
    msg, _, _ = _cloud_msg(ts, _points(4), layout="packed")
    with Writer(tmp_path / "bad", version=9) as w:
        c = w.add_connection("/points", "sensor_msgs/msg/PointCloud2", typestore=ts)
        w.write(c, 1, bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2")))
        w.write(c, 2, bytes(ts.serialize_cdr(_with(msg, point_step=8, row_step=8 * 24),
                                             "sensor_msgs/msg/PointCloud2")))
    it = rosbag_scans(tmp_path / "bad")
    assert len(next(it).points) == 24
    with pytest.raises(InvalidInputError,
                       match=r"/points message 1 \(record time 2 ns\): PointCloud2 field 'z'"):
        next(it)


def test_rosbag1_bag(tmp_path: Path) -> None:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts1 = get_typestore(Stores.ROS1_NOETIC)
    m = ts1.types
    pts = _points(5, n=10).astype(np.float32).astype(np.float64)
    rec = pts.astype("<f4")
    pf = m["sensor_msgs/msg/PointField"]
    fields = [pf(name=c, offset=4 * k, datatype=7, count=1) for k, c in enumerate("xyz")]
    stamp = m["builtin_interfaces/msg/Time"](sec=12, nanosec=5)
    header = m["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="v")
    msg = m["sensor_msgs/msg/PointCloud2"](header=header, height=1, width=10, fields=fields,
                                           is_bigendian=False, point_step=12, row_step=120,
                                           data=np.frombuffer(rec.tobytes(), np.uint8), is_dense=True)
    with Writer(tmp_path / "x.bag") as w:
        c = w.add_connection("/velodyne_points", "sensor_msgs/msg/PointCloud2", typestore=ts1)
        w.write(c, 10**9, ts1.serialize_ros1(msg, "sensor_msgs/msg/PointCloud2"))
    (scan,) = rosbag_scans(tmp_path / "x.bag")
    np.testing.assert_array_equal(scan.points, pts)
    assert scan.timestamp == pytest.approx(12.000000005)


# ---------------------------------------------------------------------------------------------
# the shared real data


def test_shared_pairs_agree_with_load_shared_pair(shared_data: Path) -> None:
    got = list(shared_pairs(shared_data))
    assert [p.name for p in got] == SHARED_PAIRS
    # the derived files print 9 decimals; bun.conf gives 6 digits
    tight = {"kitti_0_1": 2e-9, "kitti_0_5": 2e-9, "hdl": 0.0, "3dmatch_4_0": 1e-9, "3dmatch_6_0": 0.0,
             "bunny_045": 1e-6, "bunny_315": 1e-6}
    for p in got:
        ref = load_shared_pair(shared_data, p.name)
        np.testing.assert_array_equal(p.source, ref.source)
        np.testing.assert_array_equal(p.target, ref.target)
        assert np.abs(p.T_target_source - ref.T_target_source).max() <= tight[p.name], p.name
        assert (p.rot_tol_deg, p.trans_tol) == (ref.rot_tol_deg, ref.trans_tol)


def _derived_kitti(path: Path) -> dict[tuple[int, int], np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        v = line.split()
        if line.startswith("#") or len(v) != 14:
            continue
        t = np.eye(4)
        t[:3, :] = np.array(v[2:], dtype=float).reshape(3, 4)
        out[(int(v[0]), int(v[1]))] = t
    return out


def test_kitti_flat_shared_folder_matches_both_derived_files(shared_data: Path) -> None:
    root = shared_data / "kitti00_patchworkpp"
    variants = (("semantic_kitti_poses_00.txt", "derived_gt_T_i_from_j_lidar_semantickitti.txt"),
                ("kitti_odometry_gt_poses_00.txt", "derived_gt_T_i_from_j_lidar_kitti_official.txt"))
    for poses, derived in variants:
        seq = kitti_sequence(root, poses=root / poses, calib=KITTI_00_TR_VELO_CAM0)
        assert seq.indices == (0, 1, 2, 3, 4, 5) and seq.timestamps is None
        truth = _derived_kitti(root / derived)
        assert len(truth) == 15
        # pose arithmetic only: a ScanSequence whose reader skips the files
        light = ScanSequence(seq.name, seq.paths, seq.indices, None, seq.poses, 5.0, 0.6,
                             reader=lambda p: np.zeros((1, 3)))
        for p in pairs_from_sequence(light, [(j, i) for i, j in truth]):
            _, j, i = p.name.rsplit("_", 2)
            err = np.abs(p.T_target_source - truth[(int(i), int(j))]).max()
            assert err < 2e-9, (p.name, err)
    # the official GPS/INS poses disagree with SemanticKITTI by 0.7 m over frames 0 -> 5 (SOURCES.md)
    sem = kitti_sequence(root, poses=root / "semantic_kitti_poses_00.txt", calib=KITTI_00_TR_VELO_CAM0)
    off = kitti_sequence(root, poses=root / "kitti_odometry_gt_poses_00.txt", calib=KITTI_00_TR_VELO_CAM0)
    assert sem.poses is not None and off.poses is not None
    gap = np.linalg.norm(sem.poses[5][:3, 3] - off.poses[5][:3, 3])
    assert 0.6 < gap < 0.9
    assert pairs_at_distance(sem, 1.4, 0.1) == [(2, 0), (4, 2)]


def _inlier_share(source: np.ndarray, target: np.ndarray, t: np.ndarray, radius: float,
                  n: int = 20000) -> float:
    """Share of (up to n sampled) source points within ``radius`` of the target after ``t``."""
    rng = np.random.default_rng(0)
    pick = source[rng.choice(len(source), size=min(n, len(source)), replace=False)]
    d, _ = cKDTree(target).query(_apply(t, pick), distance_upper_bound=radius)
    return float(np.isfinite(d).mean())


def test_3dmatch_shared_scene_log_convention(shared_data: Path) -> None:
    scene = shared_data / "3dmatch_redkitchen_teaser"
    with pytest.raises(InvalidInputError, match=r"cloud_bin_1.ply: no such fragment \(58 of 60 fragments"):
        threedmatch_pairs(scene)
    (pair,) = list(threedmatch_pairs(scene, missing="skip"))  # the only entry with both fragments present
    assert pair.name == "3dmatch_redkitchen_teaser_4_0"
    np.testing.assert_array_equal(pair.source, read_points(scene / "cloud_bin_4.ply"))
    derived = read_pose(scene / "derived_gt_T_0_from_4.txt")
    np.testing.assert_allclose(pair.T_target_source, derived, atol=1e-9)
    # entry "0 4" maps fragment 4 into fragment 0: the reverse reading does not fit the scans
    right = _inlier_share(pair.source, pair.target, pair.T_target_source, 0.05)
    wrong = _inlier_share(pair.source, pair.target, np.linalg.inv(pair.T_target_source), 0.05)
    assert right > 0.45 and wrong < 0.2, (right, wrong)


def test_stanford_shared_bunny_scans(shared_data: Path) -> None:
    folder = shared_data / "stanford_bunny_range_scans"
    with pytest.raises(InvalidInputError,
                       match=r"bun180.ply: no such file \(6 of 9 scans listed in bun.conf"):
        stanford_pairs(folder)
    pairs = list(stanford_pairs(folder, missing="skip"))
    assert [p.name for p in pairs] == ["bun_bun045_bun000", "bun_bun090_bun000", "bun_bun315_bun000"]
    for p in pairs:
        k = p.name.split("_")[1]
        truth = read_pose(folder / f"derived_gt_T_bun000_from_{k}.txt")
        assert np.abs(p.T_target_source - truth).max() < 1e-6  # bun.conf has 6 digits
    share = _inlier_share(pairs[0].source, pairs[0].target, pairs[0].T_target_source, 0.001)
    assert share > 0.85
