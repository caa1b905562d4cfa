"""LiDAR odometry on a zenoh scan stream: kiss-icp frame to map, poses published on zenoh.

Input: the samples of one key expression (e.g. ``0/robot1/points/**``, an rmw_zenoh
PointCloud2 topic), each either the CDR of a ROS 2 ``sensor_msgs/msg/PointCloud2`` (as
rmw_zenoh publishes it: plain CDR with its 4-byte encapsulation header) or a ``scan`` message
of this service's protocol. Any PointCloud2 layout with x, y, z works; a per-point time field
(``t``, ``time``, ``timestamp``), when present and ``deskew`` is on, is scaled to [0, 1] over
the sweep and used by kiss-icp to deskew.

Output, per processed scan (``T_odom_sensor`` is the scan's pose in the frame of the first
scan, ``odom``):

- ``<prefix>/odometry/<name>/pose``: a JSON ``odometry_pose`` object (see PROTOCOL.md);
- with ``publish_ros``: a ``geometry_msgs/msg/PoseStamped`` in CDR on the rmw_zenoh key of
  ``ros_topic`` (:func:`ros_key`), with the attachment rmw_zenoh subscribers expect
  (:func:`rmw_attachment`); ``header.stamp`` is the scan's stamp, ``header.frame_id`` the
  odometry frame.

Keeping up: the zenoh callback only stores the newest sample in a one-slot buffer (a sample
that replaces one not yet taken is counted as dropped); a forwarding thread hands the newest
sample to the odometry process (its own process, so that kiss-icp competes neither with the
service's threads for the GIL nor with zenoh's threads) and publishes its pose. Frames that
arrive while one is being processed are never queued beyond that one slot.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import threading
import time
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .config import OdometryConfig
from .protocol import Limits, decode_scan, encode_reply

__all__ = [
    "POSE_STAMPED",
    "OdometryEngine",
    "OdometryRunner",
    "pose_key",
    "pose_stamped_cdr",
    "quaternion_xyzw",
    "rmw_attachment",
    "ros_key",
    "ros_topic",
]

log = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]

POSE_STAMPED = "geometry_msgs/msg/PoseStamped"


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def pose_key(prefix: str, name: str) -> str:
    """The key of the JSON poses: ``<prefix>/odometry/<name>/pose``."""
    return f"{prefix}/odometry/{name}/pose"


def ros_topic(prefix: str, cfg: OdometryConfig) -> str:
    """The ROS 2 topic of the PoseStamped poses (``cfg.ros_topic`` or ``/<prefix>/odometry/<name>/pose``)."""
    return cfg.ros_topic if cfg.ros_topic is not None else f"/{prefix}/odometry/{cfg.name}/pose"


def ros_key(domain: int, topic: str, msgtype: str = POSE_STAMPED, typestore: Any = None) -> str:
    """The rmw_zenoh key of a topic: ``<domain>/<topic>/<pkg>::msg::dds_::<Type>_/<RIHS01 hash>``,
    e.g. ``0/scanreg/odometry/default/pose/geometry_msgs::msg::dds_::PoseStamped_/RIHS01_10f3...``."""
    ts = typestore if typestore is not None else _typestore()
    pkg, kind, name = msgtype.split("/")
    return f"{domain}/{topic.strip('/')}/{pkg}::{kind}::dds_::{name}_/{ts.hash_rihs01(msgtype)}"


def rmw_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment rmw_zenoh puts on (and expects of) every sample, in zenoh's serialization:
    the strings ``sequence_number``, ``source_timestamp`` (each followed by an int64
    little-endian) and ``source_gid`` (followed by a 16-byte buffer); strings and buffers are
    prefixed with their length as a LEB128 varint."""
    from zenoh.ext import Int64, z_serialize

    if len(gid) != 16:
        msg = f"gid must be 16 bytes, got {len(gid)}"
        raise ValueError(msg)
    fields = ("sequence_number", Int64(sequence_number), "source_timestamp", Int64(source_timestamp_ns),
              "source_gid", bytes(gid))
    return bytes(z_serialize(fields).to_bytes())


def quaternion_xyzw(rotation: Any) -> FloatArray:
    """The unit quaternion (x, y, z, w) of a 3x3 rotation matrix, w >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(rotation, dtype=np.float64)).as_quat()
    return np.asarray(-q if q[3] < 0 else q, dtype=np.float64)


def pose_stamped_cdr(T: Any, stamp_ns: int, frame_id: str, typestore: Any = None) -> bytes:
    """A ``geometry_msgs/msg/PoseStamped`` of the 4x4 pose ``T`` in CDR (little-endian, with
    the encapsulation header), as rmw_zenoh sends it."""
    ts = typestore if typestore is not None else _typestore()
    t = np.asarray(T, dtype=np.float64)
    q = quaternion_xyzw(t[:3, :3])
    ty = ts.types
    msg = ty[POSE_STAMPED](
        header=ty["std_msgs/msg/Header"](stamp=ty["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 10**9),
                                                                               nanosec=int(stamp_ns % 10**9)),
                                         frame_id=frame_id),
        pose=ty["geometry_msgs/msg/Pose"](position=ty["geometry_msgs/msg/Point"](x=float(t[0, 3]), y=float(t[1, 3]),
                                                                                 z=float(t[2, 3])),
                                          orientation=ty["geometry_msgs/msg/Quaternion"](
                                              x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))))
    return bytes(ts.serialize_cdr(msg, POSE_STAMPED))


class OdometryEngine:
    """kiss-icp frame-to-map odometry of one scan stream, in the calling process.

    :meth:`process` takes the payload of one sample and returns the pose of that scan,
    ``T_odom_sensor`` (4x4: the scan's frame in the frame of the first scan)."""

    def __init__(self, config: OdometryConfig | None = None, limits: Limits | None = None) -> None:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP
        from kiss_icp.preprocess import Preprocessor

        self.config = cfg = config if config is not None else OdometryConfig()
        self.limits = limits if limits is not None else Limits()
        kc = load_config(None)  # not a bare KISSConfig(): that leaves mapping.voxel_size unset
        kc.data.max_range = cfg.max_range
        kc.data.min_range = cfg.min_range
        kc.data.deskew = cfg.deskew
        kc.mapping.voxel_size = cfg.voxel_size if cfg.voxel_size is not None else cfg.max_range / 100.0
        kc.registration.max_num_iterations = cfg.max_iterations
        kc.registration.max_num_threads = cfg.threads
        self.kiss = KissICP(kc)
        # scans without per-point times are not deskewed (kiss-icp would move them by half
        # the last motion); one preprocessor of each kind, chosen per scan
        self._deskew = self.kiss.preprocessor
        self._plain = Preprocessor(cfg.max_range, cfg.min_range, False, cfg.threads)
        self.frames = 0

    def process(self, payload: bytes | bytearray | memoryview) -> dict[str, Any]:
        """Decode one scan (PointCloud2 CDR or a ``scan`` message) and register it; returns
        ``{"stamp_ns", "frame_id", "transformation" (4x4 list), "points", "points_used",
        "deskewed", "seconds"}``. Raises :class:`~service.errors.ProtocolError` for a bad scan."""
        from kiss_icp.voxelization import voxel_down_sample

        t0 = time.perf_counter()
        scan = decode_scan(payload, self.limits)
        pts = np.ascontiguousarray(scan.points, dtype=np.float64)
        times = scan.times
        n_in = int(pts.shape[0])
        if self.config.downsample is not None:
            pts = voxel_down_sample(pts, self.config.downsample)
            times = None  # a voxel's centroid has no single firing time
        deskew = False
        stamps = np.zeros(pts.shape[0])
        if self.config.deskew and times is not None and times.shape[0] == pts.shape[0]:
            lo, hi = float(times.min()), float(times.max())
            if hi > lo:
                stamps = (times - lo) / (hi - lo)
                deskew = True
        self.kiss.preprocessor = self._deskew if deskew else self._plain
        self.kiss.register_frame(pts, stamps)
        self.frames += 1
        pose = np.array(self.kiss.last_pose, dtype=np.float64)
        return {"stamp_ns": scan.stamp_ns, "frame_id": scan.frame_id, "transformation": pose.tolist(),
                "points": n_in, "points_used": int(pts.shape[0]), "deskewed": deskew,
                "seconds": time.perf_counter() - t0}


def odometry_main(conn: Connection, config: dict[str, Any], limits: Limits, log_level: int) -> None:
    """The odometry process: answer each payload with :meth:`OdometryEngine.process`'s dict
    (or ``{"error": message}``) until the pipe closes or ``None`` arrives."""
    import signal

    from .errors import ProtocolError

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    logging.basicConfig(level=log_level, format="%(asctime)s odometry %(levelname)s %(name)s: %(message)s")
    engine = OdometryEngine(OdometryConfig(**config), limits)
    conn.send({"ready": True, "pid": os.getpid()})
    while True:
        try:
            payload = conn.recv_bytes()
        except (EOFError, OSError):
            return
        if not payload:
            return
        try:
            out: dict[str, Any] = engine.process(payload)
        except ProtocolError as exc:
            out = {"error": str(exc)}
        except Exception as exc:  # kiss-icp's own failures: count, log and go on
            log.exception("odometry: a scan failed")
            out = {"error": f"{type(exc).__name__}: {exc}"}
        try:
            conn.send(out)
        except (BrokenPipeError, OSError):
            return


class OdometryRunner:
    """Odometry inside the service: the subscriber, the one-slot buffer, the odometry process
    and the publishers (see the module docstring)."""

    def __init__(self, session: Any, config: OdometryConfig, prefix: str, limits: Limits | None = None) -> None:
        if config.key is None:
            msg = "odometry needs the key of a scan stream (OdometryConfig.key)"
            raise ValueError(msg)
        self.session = session
        self.config = config
        self.prefix = prefix
        self.limits = limits if limits is not None else Limits()
        self.pose_key = pose_key(prefix, config.name)
        self.typestore = _typestore()
        self.ros_key = ros_key(config.ros_domain, ros_topic(prefix, config), POSE_STAMPED, self.typestore)
        self._gid = os.urandom(16)
        self._lock = threading.Condition()
        self._slot: tuple[bytes, float] | None = None
        self._stop = False
        self.counts = {"received": 0, "processed": 0, "dropped": 0, "errors": 0}
        self._seconds: list[float] = []
        self._started = 0.0
        self._process: Any = None
        self._conn: Any = None
        self._thread: threading.Thread | None = None
        self._entities: list[Any] = []

    def _spawn(self) -> None:
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)
        self._process = ctx.Process(target=odometry_main, name="scanreg-odometry", daemon=True,
                                    args=(child, self.config.model_dump(), self.limits,
                                          logging.getLogger("service").getEffectiveLevel()))
        self._process.start()
        child.close()
        self._conn = parent
        if not parent.poll(120.0):
            msg = "the odometry process did not start within 120 s"
            raise RuntimeError(msg)
        parent.recv()

    def start(self) -> None:
        """Start the odometry process, declare the publishers and the subscriber."""
        self._spawn()
        self._started = time.monotonic()
        self._pub = self.session.declare_publisher(self.pose_key, encoding="application/json")
        self._entities.append(self._pub)
        if self.config.publish_ros:
            self._ros_pub = self.session.declare_publisher(self.ros_key, encoding="application/cdr")
            self._entities.append(self._ros_pub)
        self._thread = threading.Thread(target=self._forward, name="scanreg-odometry", daemon=True)
        self._thread.start()
        self._entities.append(self.session.declare_subscriber(self.config.key, self._on_sample))
        log.info("odometry %r: scans from %s, poses on %s%s", self.config.name, self.config.key, self.pose_key,
                 f" and {self.ros_key}" if self.config.publish_ros else "")

    def _on_sample(self, sample: Any) -> None:
        # zenoh's callback thread: copy the payload into the slot, nothing more
        payload = sample.payload.to_bytes()
        with self._lock:
            self.counts["received"] += 1
            if self._slot is not None:
                self.counts["dropped"] += 1
            self._slot = (payload, time.monotonic())
            self._lock.notify()

    def _forward(self) -> None:
        seq = 0
        while True:
            with self._lock:
                while self._slot is None and not self._stop:
                    self._lock.wait()
                if self._stop:
                    return
                payload, received = self._slot  # type: ignore[misc]
                self._slot = None
            if not payload:  # the odometry process takes b"" for its stop: refused here, as any bad scan
                with self._lock:
                    self.counts["errors"] += 1
                log.warning("odometry %r: scan refused: an empty sample (0 bytes)", self.config.name)
                continue
            try:
                self._conn.send_bytes(payload)
                out = self._conn.recv() if self._conn.poll(60.0) else {"error": "no answer within 60 s"}
            except (EOFError, OSError, BrokenPipeError) as exc:
                if self._stop:
                    return
                log.error("odometry process failed (%s); restarting it (the map starts anew)", exc)
                with self._lock:
                    self.counts["errors"] += 1
                self._restart()
                continue
            if "error" in out:
                with self._lock:
                    self.counts["errors"] += 1
                log.warning("odometry %r: scan refused: %s", self.config.name, out["error"])
                continue
            seq += 1
            with self._lock:
                self.counts["processed"] += 1
                self._seconds.append(float(out["seconds"]))
                del self._seconds[:-500]
                counts = dict(self.counts)
            self._publish(seq, out, received, counts)

    def _restart(self) -> None:
        try:
            if self._process is not None:
                self._process.kill()
                self._process.join(5.0)
            self._spawn()
        except Exception as exc:
            log.error("odometry process could not be restarted: %s", exc)
            time.sleep(5.0)

    def _publish(self, seq: int, out: dict[str, Any], received: float, counts: dict[str, int]) -> None:
        t = np.asarray(out["transformation"], dtype=np.float64)
        q = quaternion_xyzw(t[:3, :3])
        body = {"name": self.config.name, "seq": seq, "stamp_ns": out["stamp_ns"], "frame_id": self.config.frame_id,
                "child_frame_id": out["frame_id"], "transformation": t, "position": t[:3, 3], "orientation": q,
                "points": out["points"], "points_used": out["points_used"], "deskewed": out["deskewed"],
                "processing_s": out["seconds"], "latency_s": time.monotonic() - received, **counts}
        try:
            self._pub.put(encode_reply("odometry_pose", body))
            if self.config.publish_ros:
                cdr = pose_stamped_cdr(t, int(out["stamp_ns"]), self.config.frame_id, self.typestore)
                self._ros_pub.put(cdr, attachment=rmw_attachment(seq, time.time_ns(), self._gid))
        except Exception as exc:  # a closing session
            log.warning("odometry %r: could not publish pose %d: %s", self.config.name, seq, exc)

    def status(self) -> dict[str, Any]:
        """Counters, the processing time per scan (mean and p90 over the last 500) and the keys."""
        with self._lock:
            counts = dict(self.counts)
            secs = np.asarray(self._seconds)
        return {"name": self.config.name, "input": self.config.key, "pose_key": self.pose_key,
                "ros_key": self.ros_key if self.config.publish_ros else None, **counts,
                "processing_mean_s": float(secs.mean()) if secs.size else None,
                "processing_p90_s": float(np.percentile(secs, 90)) if secs.size else None,
                "uptime_s": time.monotonic() - self._started}

    def stop(self) -> None:
        """Undeclare, let the scan in progress finish (the forwarding thread ends after it),
        then end the odometry process."""
        with self._lock:
            self._stop = True
            self._lock.notify_all()
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception as exc:
                log.debug("odometry undeclare: %s", exc)
        self._entities.clear()
        if self._thread is not None:
            self._thread.join(70.0)
        if self._conn is not None:
            try:
                self._conn.send_bytes(b"")  # the forwarding thread is done: the pipe is ours
            except (BrokenPipeError, OSError):
                pass
        if self._process is not None:
            self._process.join(5.0)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(2.0)
