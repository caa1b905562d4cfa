"""Helpers of the service tests (no tests here): free loopback ports, zenoh sessions with
scouting off, a synthetic registration pair, PointCloud2 messages built with rosbags, and a
service started in this process."""

from __future__ import annotations

import contextlib
import functools
import os
import random
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from registration import synthetic

KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti00_patchworkpp"

# KITTI seq 00 velodyne -> cam0 (calib.txt), to turn the SemanticKITTI camera poses into LiDAR poses
KITTI_TR = np.array([
    [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
    [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
    [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
    [0.0, 0.0, 0.0, 1.0],
])


def _ephemeral_low() -> int:
    try:
        return int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return 0


_EPHEMERAL_LOW = _ephemeral_low()
_HANDED: set[int] = set()
_PORTS = random.Random(os.getpid())


def free_port() -> int:
    """A loopback TCP port nothing listens on, below the kernel's ephemeral range where there is
    room: a port the kernel gave (bind to 0) and the test then freed can be taken, before the
    service listens on it, as the source port of any outgoing connection; one below the range
    cannot. A port is handed out once per process."""
    lo, hi = 10_000, min(_EPHEMERAL_LOW, 30_000)
    for _ in range(200 if hi - lo >= 1000 else 0):
        port = _PORTS.randrange(lo, hi)
        if port in _HANDED:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
        _HANDED.add(port)
        return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:  # no room below the range
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def session(*, listen: tuple[str, ...] = (), connect: tuple[str, ...] = (), mode: str = "peer") -> Any:
    """A zenoh session on loopback with multicast and gossip scouting off."""
    from service.config import open_session, zenoh_config

    return open_session(zenoh_config(mode, listen, connect))


@functools.lru_cache(maxsize=4)
def synthetic_pair(seed: int = 3, n: int = 40_000) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(source (N, 3), target (M, 3), T_target_source): two samplings of a generated outdoor
    scene, the source moved by a random rotation and a few metres."""
    rng = np.random.default_rng(seed)
    scene = synthetic.ground_scene(n, seed=seed).data
    src = scene[rng.random(len(scene)) < 0.5]
    tgt = scene[rng.random(len(scene)) < 0.5]
    t_move = np.eye(4)
    t_move[:3, :3] = synthetic.random_rotation(rng)
    t_move[:3, 3] = [3.0, -2.0, 0.5]
    moved = src @ t_move[:3, :3].T + t_move[:3, 3]
    return np.ascontiguousarray(moved), np.ascontiguousarray(tgt), np.linalg.inv(t_move)


def kitti_frames(count: int = 6) -> list[np.ndarray] | None:
    """KITTI seq 00 frames 0..count-1 as (N, 3) float64, or None without ../shared/data."""
    from registration.io import read_points

    paths = [KITTI / f"{i:06d}.bin" for i in range(count)]
    if not all(p.is_file() for p in paths):
        return None
    return [read_points(p) for p in paths]


def kitti_lidar_poses(count: int = 6) -> np.ndarray:
    """(count, 4, 4) SemanticKITTI poses of the LiDAR, relative to frame 0."""
    rows = np.loadtxt(KITTI / "semantic_kitti_poses_00.txt", max_rows=count)
    cam = np.tile(np.eye(4), (count, 1, 1))
    cam[:, :3, :4] = rows.reshape(count, 3, 4)
    lidar = np.linalg.inv(KITTI_TR) @ cam @ KITTI_TR
    return np.asarray(np.linalg.inv(lidar[0]) @ lidar)


def pointcloud2(points: np.ndarray, *, stamp_ns: int = 0, frame_id: str = "velodyne", layout: str = "padded",
                times: np.ndarray | None = None) -> bytes:
    """The CDR bytes (with encapsulation header) of a ``sensor_msgs/msg/PointCloud2`` of
    ``points``, built with rosbags. ``layout`` "padded": x y z float32, 4 bytes padding,
    intensity float32, ring uint16, 2 bytes padding, time float32 (Ouster/Velodyne-like,
    point_step 28); "xyz64": x y z float64 packed."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    ty = ts.types
    n = points.shape[0]
    field = ty["sensor_msgs/msg/PointField"]
    if layout == "padded":
        dtype = np.dtype({"names": ["x", "y", "z", "intensity", "ring", "t"],
                          "formats": ["<f4", "<f4", "<f4", "<f4", "<u2", "<f4"],
                          "offsets": [0, 4, 8, 16, 20, 24], "itemsize": 28})
        rec = np.zeros(n, dtype=dtype)
        rec["x"], rec["y"], rec["z"] = points[:, 0], points[:, 1], points[:, 2]
        rec["intensity"] = np.arange(n) % 100
        rec["ring"] = np.arange(n) % 64
        rec["t"] = times if times is not None else np.linspace(0.0, 0.1, n)
        fields = [field(name="x", offset=0, datatype=7, count=1), field(name="y", offset=4, datatype=7, count=1),
                  field(name="z", offset=8, datatype=7, count=1),
                  field(name="intensity", offset=16, datatype=7, count=1),
                  field(name="ring", offset=20, datatype=4, count=1), field(name="t", offset=24, datatype=7, count=1)]
        step = 28
    else:
        rec = np.ascontiguousarray(points, dtype="<f8")
        fields = [field(name=c, offset=8 * k, datatype=8, count=1) for k, c in enumerate("xyz")]
        step = 24
    data = np.frombuffer(rec.tobytes(), dtype=np.uint8)
    header = ty["std_msgs/msg/Header"](stamp=ty["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9,
                                                                               nanosec=stamp_ns % 10**9),
                                       frame_id=frame_id)
    msg = ty["sensor_msgs/msg/PointCloud2"](header=header, height=1, width=n, fields=fields, is_bigendian=False,
                                            point_step=step, row_step=step * n, data=data, is_dense=True)
    return bytes(ts.serialize_cdr(msg, "sensor_msgs/msg/PointCloud2"))


def replies(sess: Any, key: str, payload: bytes | None = None, timeout: float = 20.0) -> list[tuple[bool, bytes]]:
    """Every reply of one raw query: (ok, payload) pairs, zenoh's own Timeout included."""
    out = []
    for r in sess.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            out.append((True, r.ok.payload.to_bytes()))
        else:
            out.append((False, r.err.payload.to_bytes()))
    return out


def pending_replies(handler: Any) -> list[tuple[bool, bytes]]:
    """The replies of a pending query (``session.get(...)``): (ok, payload) pairs, without
    zenoh's own Timeout."""
    out = []
    for r in handler:
        if r.ok is not None:
            out.append((True, r.ok.payload.to_bytes()))
        elif r.err.payload.to_bytes() != b"Timeout":
            out.append((False, r.err.payload.to_bytes()))
    return out


def end_process(proc: subprocess.Popen[Any]) -> None:
    """SIGTERM to a process this test started, SIGKILL if it has not ended 20 s later."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(20.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)


@contextlib.contextmanager
def running_service(**overrides: Any) -> Iterator[Any]:
    """A :class:`RegistrationService` started in this process on a free loopback port (its
    workers are processes), stopped on exit."""
    from service.config import ServiceConfig
    from service.server import RegistrationService

    port = free_port()
    cfg = ServiceConfig(**{"listen": (endpoint(port),), "workers": 1, **overrides})
    svc = RegistrationService(cfg)
    svc.start()
    svc.endpoint = endpoint(port)
    try:
        yield svc
    finally:
        svc.stop(drain=False, timeout=5.0)


def wait_for(pred: Any, timeout: float, interval: float = 0.05) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(interval)
    return bool(pred())


@contextlib.contextmanager
def stopped(*pids: int) -> Iterator[None]:
    """The processes held (SIGSTOP) inside, and let go on (SIGCONT) after. A worker held while it
    has a request is a request in flight for as long as a test needs, on a machine of any speed:
    requests meant to take long enough took 0.4-0.5 s here (20 cm voxels), and one that ended
    first was a race lost (a CI run's)."""
    assert pids, "no process to hold"
    held: list[int] = []
    try:
        for pid in pids:
            os.kill(pid, signal.SIGSTOP)
            held.append(pid)
        yield
    finally:
        for pid in held:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)


@dataclass(frozen=True)
class Process:
    """A live process as ``/proc`` shows it."""

    pid: int
    ppid: int
    pgid: int
    argv: list[str]


def processes() -> list[Process]:
    """Every live process (zombies left out: they wait only for their parent), from ``/proc``."""
    found = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                state, ppid, pgid = (proc / "stat").read_text().rpartition(")")[2].split()[:3]
                argv = (proc / "cmdline").read_bytes().decode(errors="replace").split("\0")
            except (OSError, ValueError):
                continue
            if state != "Z":
                found.append(Process(int(proc.name), int(ppid), int(pgid), argv))
    return found


def worker_pids(pids: list[int]) -> list[int]:
    """Those of ``pids`` that are multiprocessing's spawned workers (not its resource tracker)."""
    found = []
    for p in pids:
        with contextlib.suppress(OSError):
            if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes():
                found.append(p)
    return found


def reads(pid: int) -> int:
    """How many read system calls process ``pid`` has made (none while a worker waits for work)."""
    for line in Path(f"/proc/{pid}/io").read_text().splitlines():
        if line.startswith("syscr:"):
            return int(line.split()[1])
    raise AssertionError(f"no syscr in /proc/{pid}/io")


def wait_working(pid: int, since: int, timeout: float = 10.0) -> bool:
    """Wait until worker ``pid`` has read since it had made ``since`` read calls (taken while it
    waited for work, :func:`reads`): it has begun to read the request. (``in_flight`` counts a
    request from when a slot takes it from the queue, before the slot sends it, so a kill a fixed
    pause after that could come before the send; and an idle worker's CPU time grows too, its
    threads' spinning.)"""

    def read() -> bool:
        try:
            return reads(pid) > since
        except OSError:  # gone
            return False

    return wait_for(read, timeout, interval=0.005)


def wait_idle(health: Any, timeout: float = 10.0) -> bool:
    """Wait until ``health()`` shows no request queued or in flight. A slot counts a request in
    flight until just after its reply is sent, so a test that waits for ``in_flight == 1`` after
    sending its own must first wait for this: else the last test's request can pass for it (a CI
    run's did, and the request sent next went to the worker before it)."""
    return wait_for(lambda: (h := health())["in_flight"] == 0 and h["queue_depth"] == 0, timeout)
