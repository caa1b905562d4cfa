"""Odometry on a scan stream: KITTI frames (or simulated scans without ../shared/data)
published as rmw_zenoh PointCloud2 samples; poses checked against the ground truth, the
ROS 2 PoseStamped output decoded with rosbags, and frames dropped (and counted) when they come
faster than kiss-icp runs."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from service.odometry import (
    POSE_STAMPED,
    OdometryEngine,
    pose_stamped_cdr,
    quaternion_xyzw,
    rmw_attachment,
    ros_key,
)
from service.protocol import encode_scan

from .conftest import rotation_error_deg
from .test_service_support import (
    kitti_frames,
    kitti_lidar_poses,
    pointcloud2,
    running_service,
    session,
    wait_for,
)

PREFIX = "odomtest"
CLOUD_TYPE = "sensor_msgs::msg::dds_::PointCloud2_/RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5"
SCAN_KEY = f"0/robot1/points/{CLOUD_TYPE}"


def _stream() -> tuple[list[np.ndarray], np.ndarray, str]:
    """Scans, their true poses relative to the first (K, 4, 4), and where they come from."""
    frames = kitti_frames(6)
    if frames is not None:
        return frames, kitti_lidar_poses(6), "kitti"
    from registration import simulator as sim

    scene = sim.outdoor_scene(3)
    poses = sim.trajectory(scene, 8, spacing=0.7)
    scans = sim.simulate_sequence(scene, sim.LidarConfig(range_noise=0.02, deskew=True), poses, seed=1)
    return [np.array(s.points) for s in scans], np.linalg.inv(poses[0]) @ poses, "simulator"


@pytest.fixture(scope="module")
def stream() -> tuple[list[bytes], np.ndarray, str]:
    scans, truth, source = _stream()
    stamps = [1_700_000_000_000_000_000 + k * 100_000_000 for k in range(len(scans))]
    msgs = [pointcloud2(s, stamp_ns=t, frame_id="velodyne", layout="padded", times=np.zeros(len(s)))
            for s, t in zip(scans, stamps)]
    return msgs, truth, source


@pytest.fixture(scope="module")
def service() -> Iterator[Any]:
    from service.config import OdometryConfig

    with running_service(workers=1, prefix=PREFIX, odometry=OdometryConfig(key="0/robot1/points/**",
                                                                           name="robot1")) as svc:
        yield svc


def test_pose_encodings() -> None:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    t = np.eye(4)
    c, s = np.cos(0.3), np.sin(0.3)
    t[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    t[:3, 3] = [1.0, -2.0, 0.5]
    raw = pose_stamped_cdr(t, 1_700_000_000_123_456_789, "odom", ts)
    assert raw[:4] == b"\x00\x01\x00\x00"  # little-endian CDR with its encapsulation header
    msg = ts.deserialize_cdr(raw, POSE_STAMPED)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id) == (1_700_000_000, 123_456_789, "odom")
    assert (msg.pose.position.x, msg.pose.position.y, msg.pose.position.z) == (1.0, -2.0, 0.5)
    q = [msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w]
    np.testing.assert_allclose(q, [0, 0, np.sin(0.15), np.cos(0.15)], atol=1e-12)
    np.testing.assert_allclose(quaternion_xyzw(np.eye(3)), [0, 0, 0, 1])
    key = ros_key(0, "/scanreg/odometry/robot1/pose", POSE_STAMPED, ts)
    assert key == ("0/scanreg/odometry/robot1/pose/geometry_msgs::msg::dds_::PoseStamped_/"
                   "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8")
    att = rmw_attachment(5, 7, bytes(range(16)))
    assert att == (b"\x0fsequence_number" + (5).to_bytes(8, "little") + b"\x10source_timestamp"
                   + (7).to_bytes(8, "little") + b"\x0asource_gid\x10" + bytes(range(16)))


def test_engine_on_own_format_and_bad_scans() -> None:
    from service.config import OdometryConfig
    from service.errors import ProtocolError

    scans, truth, source = _stream()
    engine = OdometryEngine(OdometryConfig(downsample=0.2))
    outs = [engine.process(encode_scan(s, stamp_ns=k, frame_id="lidar")) for k, s in enumerate(scans[:3])]
    assert [o["stamp_ns"] for o in outs] == [0, 1, 2] and outs[0]["points_used"] < outs[0]["points"]
    err = np.linalg.norm(np.array(outs[2]["transformation"])[:3, 3] - truth[2][:3, 3])
    assert err < (0.3 if source == "kitti" else 1.0), err
    with pytest.raises(ProtocolError, match="bad PointCloud2 CDR"):
        engine.process(b"\x00\x01\x00\x00garbage")


def _collect(sess: Any, key: str) -> tuple[list[Any], Any]:
    got: list[Any] = []
    lock = threading.Lock()

    def on(sample: Any) -> None:
        with lock:
            got.append((sample.payload.to_bytes(), sample.attachment.to_bytes() if sample.attachment else None))

    return got, sess.declare_subscriber(key, on)


def test_odometry_keeps_up_at_10_hz_and_matches_ground_truth(service: Any,
                                                             stream: tuple[list[bytes], np.ndarray, str]) -> None:
    msgs, truth, source = stream
    runner = service.odometry
    pub_session = session(connect=(service.endpoint,), mode="client")
    try:
        poses, sub = _collect(pub_session, f"{PREFIX}/odometry/robot1/pose")
        ros, ros_sub = _collect(pub_session, runner.ros_key)
        pub = pub_session.declare_publisher(SCAN_KEY)
        # the subscriptions have reached the service, and the service's subscriber this publisher
        # (a fixed pause of 0.3 s stood for this)
        assert wait_for(lambda: all(p.matching_status.matching for p in (runner._pub, runner._ros_pub, pub)),
                        10.0)
        before = dict(runner.counts)
        t0 = time.monotonic()
        for k, m in enumerate(msgs):  # the sensor rate: one scan every 100 ms
            while time.monotonic() < t0 + 0.1 * k:
                time.sleep(0.002)
            pub.put(m, attachment=rmw_attachment(k, time.time_ns(), bytes(16)))
        n = len(msgs)
        assert wait_for(lambda: runner.counts["received"] - before["received"] == n, 10.0)
        assert wait_for(lambda: (runner.counts["processed"] + runner.counts["dropped"] + runner.counts["errors"]
                                 - before["processed"] - before["dropped"] - before["errors"]) == n, 20.0)
        # the ROS pose of a scan goes out after its JSON one: both in
        assert wait_for(lambda: len(poses) == len(ros) == runner.counts["processed"] - before["processed"],
                        5.0)
        sub.undeclare()
        ros_sub.undeclare()
        pub.undeclare()
    finally:
        pub_session.close()
    docs = [json.loads(p) for p, _ in poses]
    dropped = runner.counts["dropped"] - before["dropped"]
    rate = [d["processing_s"] for d in docs]
    print(f"odometry on {n} {source} scans at 10 Hz: {len(docs)} processed, {dropped} dropped; processing "
          f"{1e3 * np.mean(rate):.0f} ms mean, {1e3 * np.max(rate):.0f} ms max, latency "
          f"{1e3 * np.mean([d['latency_s'] for d in docs]):.0f} ms mean")
    assert runner.counts["errors"] == before["errors"]
    assert len(docs) >= n // 2 and docs[-1]["stamp_ns"] == 1_700_000_000_000_000_000 + (n - 1) * 100_000_000
    first_stamp = 1_700_000_000_000_000_000
    # KITTI: kiss-icp is within a few cm of the SemanticKITTI poses over these 3.6 m; on the
    # simulated street it drifts sideways, 0.46 m after 5 m (measured), hence the looser bound
    tol_t, tol_r = (0.3, 1.0) if source == "kitti" else (1.0, 2.0)
    for d in docs:
        k = (d["stamp_ns"] - first_stamp) // 100_000_000
        t = np.array(d["transformation"])
        assert d["frame_id"] == "odom" and d["child_frame_id"] == "velodyne" and d["kind"] == "odometry_pose"
        assert np.linalg.norm(t[:3, 3] - truth[k][:3, 3]) < tol_t, (k, t[:3, 3], truth[k][:3, 3])
        assert rotation_error_deg(t[:3, :3], truth[k][:3, :3]) < tol_r
        np.testing.assert_allclose(d["position"], t[:3, 3])
    assert len(ros) == len(docs)
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    last = ts.deserialize_cdr(ros[-1][0], POSE_STAMPED)
    assert last.header.frame_id == "odom" and last.pose.position.x == pytest.approx(docs[-1]["position"][0])
    assert ros[-1][1] is not None and ros[-1][1].startswith(b"\x0fsequence_number")
    health = service.health()["odometry"]
    assert health["processed"] >= len(docs) and health["input"] == "0/robot1/points/**"


def test_frames_faster_than_processing_are_dropped_and_counted(service: Any,
                                                               stream: tuple[list[bytes], np.ndarray, str]) -> None:
    msgs, _, _ = stream
    runner = service.odometry
    pub_session = session(connect=(service.endpoint,), mode="client")
    try:
        import zenoh

        # none lost on the way
        pub = pub_session.declare_publisher(SCAN_KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_for(lambda: pub.matching_status.matching, 10.0)
        before = dict(runner.counts)
        burst = [msgs[-1]] * 12  # the same scan again and again: the map stays consistent
        n = len(burst)
        pid = runner._process.pid
        # the odometry process is held while the first is taken for it and the other 11 come, as
        # a scan that takes longer than they do would (sent 5 ms apart, a quiet machine processed
        # 8 of 12, and back to back 2 to 5: the count was the machines' race)
        os.kill(pid, signal.SIGSTOP)
        try:
            pub.put(burst[0])
            got = runner.counts
            assert wait_for(lambda: got["received"] - before["received"] == 1 and runner._slot is None, 10.0)
            for m in burst[1:]:
                pub.put(m)
            assert wait_for(lambda: runner.counts["received"] - before["received"] == n, 10.0)
        finally:
            os.kill(pid, signal.SIGCONT)
        assert wait_for(lambda: (runner.counts["processed"] + runner.counts["dropped"]
                                 - before["processed"] - before["dropped"]) == n, 20.0)
        pub.undeclare()
    finally:
        pub_session.close()
    dropped = runner.counts["dropped"] - before["dropped"]
    processed = runner.counts["processed"] - before["processed"]
    # the first, and the newest of those that came while it was processed; each newer one
    # replaced the one before it in the slot
    assert (dropped, processed) == (n - 2, 2)
    assert runner._process.pid == pid and runner.counts["errors"] == before["errors"]


def test_an_empty_sample_is_a_refused_scan_not_the_odometry_processs_stop(
        service: Any, stream: tuple[list[bytes], np.ndarray, str]) -> None:
    """0 bytes is the odometry process's stop signal on its pipe: an empty sample once ended
    the process, and the map started anew. It is counted as a refused scan; the process and
    its map stay."""
    msgs, _, _ = stream
    runner = service.odometry
    pid = runner._process.pid
    pub_session = session(connect=(service.endpoint,), mode="client")
    try:
        pub = pub_session.declare_publisher(SCAN_KEY)
        time.sleep(0.3)
        before = dict(runner.counts)
        pub.put(b"")
        assert wait_for(lambda: runner.counts["errors"] - before["errors"] == 1, 10.0), runner.counts
        pub.put(msgs[-1])
        assert wait_for(lambda: runner.counts["processed"] - before["processed"] == 1, 20.0), runner.counts
        pub.undeclare()
    finally:
        pub_session.close()
    assert runner._process.pid == pid and runner._process.is_alive()
    assert runner.counts["errors"] - before["errors"] == 1
