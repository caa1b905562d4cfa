"""Faults: a worker killed in the middle of a request (and one killed while idle), a client that
disappears mid-request, corrupt maps (garbage that decodes, a corrupted cache entry in the
service and in a worker, a non-finite result), the zenoh router restarted while clients send
(a router-mode zenoh session and, when it is installed, ``zenohd``), SIGTERM with requests
running and queued, and the service killed outright (its workers must not linger).

Each test is bounded in time; every process started here is stopped in a ``finally``. The
figures are printed (see ``RELIABILITY.md``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from registration import RegistrationConfig
from registration.pairs import Pair
from service.client import RegistrationClient
from service.errors import ServiceError, ShuttingDownError
from service.protocol import decode_error, encode_align_request, encode_map_put
from service.worker import WorkerMaps, handle

from .conftest import rotation_error_deg
from .test_reliability_load import Served, end_serve, load_pair, report, start_serve, wait_ready
from .test_service_support import (endpoint, free_port, pending_replies, reads, running_service, session,
                                    stopped, wait_for, wait_idle, wait_working, worker_pids)

PREFIX = "faulttest"
SMALL = {"voxel_size": 1.0}  # with a pair's eighth: about 0.3 s a request
SLOW = RegistrationConfig(voxel_size=0.2)
"""A KITTI pair in 0.4 s here, against 0.15-0.45 s at the default settings: for a worker killed
5-10 ms after it has begun to read its request (``wait_working``). A request that must stay in
flight while a test takes steps holds its worker (``stopped``)."""


@pytest.fixture(scope="module")
def pair() -> Pair:
    return load_pair()


@pytest.fixture(scope="module")
def small(pair: Pair) -> tuple[np.ndarray, np.ndarray]:
    return np.ascontiguousarray(pair.source[::8]), np.ascontiguousarray(pair.target[::8])


@pytest.fixture(scope="module")
def service() -> Iterator[Any]:
    """A service of 2 workers in this process (its internals can be looked at)."""
    with running_service(workers=2, queue_size=4, prefix=PREFIX, kill_after=2.0) as svc:
        yield svc


@pytest.fixture(scope="module")
def client(service: Any) -> Iterator[RegistrationClient]:
    with RegistrationClient(service.endpoint, PREFIX, timeout=60.0) as c:
        yield c


def assert_pose(doc_or_t: Any, pair: Pair) -> None:
    t = np.asarray(doc_or_t["transformation"] if isinstance(doc_or_t, dict) else doc_or_t, dtype=np.float64)
    assert np.isfinite(t).all()
    assert rotation_error_deg(t[:3, :3], pair.T_target_source[:3, :3]) <= pair.rot_tol_deg
    assert np.linalg.norm(t[:3, 3] - pair.T_target_source[:3, 3]) <= pair.trans_tol



# ---------------------------------------------------------------------------------------------
# workers


def test_worker_killed_mid_request_the_other_goes_on(service: Any, client: RegistrationClient, pair: Pair,
                                                     small: tuple[np.ndarray, np.ndarray],
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    restarts = service.health()["worker_restarts"]
    deadline = 20.0
    # killed once it has begun to read its request (wait_working), 5-10 ms into a registration of
    # 0.4 s (SLOW); the kill 0.3 s after they were handed out, at the default settings (0.45 s for
    # both here), came 0.05-0.1 s before the answer
    payloads = {rid: encode_align_request(pair.source, pair.target, request_id=rid, deadline_ms=deadline * 1000,
                                          dtype="<f4", config=SLOW) for rid in ("kill-a", "kill-b")}
    assert wait_idle(service.health)  # the last test's requests do not pass for these two
    since = {s.pid: reads(s.pid) for s in service._slots}
    t0 = time.monotonic()
    pending = {rid: client.session.get(f"{PREFIX}/align", payload=p, timeout=deadline + 5) for rid, p in payloads.items()}
    assert wait_for(lambda: service.health()["in_flight"] == 2, 10.0)
    victim = next(s for s in service._slots if s.job is not None and s.job.request.request_id == "kill-a")
    other = next(s for s in service._slots if s is not victim)
    assert wait_working(victim.pid, since[victim.pid]) and wait_working(other.pid, since[other.pid])
    os.kill(victim.pid, signal.SIGKILL)
    answers = {rid: pending_replies(h) for rid, h in pending.items()}
    answered_in = time.monotonic() - t0
    assert len(answers["kill-a"]) == 1 and not answers["kill-a"][0][0]
    code, msg, rid = decode_error(answers["kill-a"][0][1])
    assert code == "internal" and rid == "kill-a" and "died (exit code -9) while working on the request" in msg
    assert len(answers["kill-b"]) == 1 and answers["kill-b"][0][0]
    assert_pose(json.loads(answers["kill-b"][0][1]), pair)
    assert answered_in < deadline
    # while the killed one restarts, the other serves
    t_kill = time.monotonic()
    served_by = []
    for _ in range(2):
        res = client.register(*small, config=SMALL, timeout=20.0)
        served_by.append(res.diagnostics["service"]["worker"])
    during = service.health()["workers_alive"]
    assert wait_for(lambda: service.health()["workers_alive"] == 2, 90.0)
    restart_s = time.monotonic() - t_kill
    assert service.health()["worker_restarts"] == restarts + 1
    assert during == 1 and served_by == [other.id, other.id]
    # the liveliness token is back (a liveliness get just after a token is declared may come back empty)
    assert wait_for(lambda: sorted(client.workers()) == sorted(service.worker_ids), 10.0)
    report(capsys, f"worker killed mid-request: its client answered 'internal' {answered_in:.2f} s after asking "
                   f"(deadline {deadline:g} s), the other request's result came; 2 requests served by {other.id} "
                   f"meanwhile; the killed worker was back in {restart_s:.1f} s")


# ---------------------------------------------------------------------------------------------
# clients


def test_client_that_disappears_mid_request_leaves_nothing_behind(service: Any, client: RegistrationClient,
                                                                  pair: Pair, caplog: pytest.LogCaptureFixture,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    before = service.stats.snapshot()
    threads = threading.active_count()
    gone = 6
    base = before.get("requests.align", 0)
    with caplog.at_level(logging.INFO, logger="service"):
        for k in range(gone // 2):
            sess = session(connect=(service.endpoint,), mode="client")
            for j in range(2):  # one running, one queued behind it (or both running)
                sess.get(f"{PREFIX}/align", timeout=30.0, payload=encode_align_request(
                    pair.source, pair.target, request_id=f"gone-{k}-{j}", dtype="<f4", deadline_ms=25_000))
            # both received (closed once the first was in flight, a fresh clone's session dropped
            # the second on the way: 5 of 6 arrived)
            assert wait_for(lambda: service.stats.snapshot().get("requests.align", 0) - base >= 2 * (k + 1)
                            and service.health()["in_flight"] >= 1, 10.0)
            sess.close()  # the client goes away before its answers
        assert wait_for(lambda: service.health()["in_flight"] == 0 and service.health()["queue_depth"] == 0, 60.0)
    after = service.stats.snapshot()
    assert after.get("requests.align", 0) - before.get("requests.align", 0) == gone

    def replied() -> tuple[int, dict[str, int]]:
        after = service.stats.snapshot()
        delta = {k: after[k] - before.get(k, 0) for k in after}
        # the client fixture polls health meanwhile (each poll one request and one ok reply,
        # counted one after the other: a snapshot between the two is off by one, so it is read
        # again until they agree)
        return delta.get("replies.ok", 0) - delta.get("requests.health", 0) + sum(
            v for k, v in delta.items() if k.startswith("errors.")), delta

    assert wait_for(lambda: replied()[0] == gone, 5.0), replied()  # each answered once, into the void
    assert not service._pending and all(s.job is None for s in service._slots)
    assert threading.active_count() == threads
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR], caplog.text
    res = client.register(pair.source[::8], pair.target[::8], config=SMALL, timeout=20.0)
    assert res.success
    sent = [r.getMessage() for r in caplog.records if "could not send the reply" in r.getMessage()]
    report(capsys, f"client gone mid-request: {gone} requests of vanished clients were worked and answered into "
                   f"the void ({len(sent)} replies zenoh refused, logged as warnings); queue and workers free, "
                   f"{threading.active_count()} threads as before")


# ---------------------------------------------------------------------------------------------
# corrupt maps


def test_map_puts_of_garbage_are_refused_and_the_service_goes_on(service: Any, client: RegistrationClient,
                                                                 small: tuple[np.ndarray, np.ndarray]) -> None:
    rng = np.random.default_rng(4)
    garbage = {
        "identical": (np.ones((5000, 3)), "the scans have no extent"),
        "huge": (rng.uniform(-1e300, 1e300, (5000, 3)), "beyond the 1e+15 supported"),
        "far": (np.r_[small[1], rng.uniform(-1e300, 1e300, (10, 3))], "beyond the 1e+15 supported"),
        "spread": (np.r_[small[1], rng.uniform(-1e14, 1e14, (10, 3))], "too small for points reaching"),
        "few": (rng.normal(size=(5, 3)), "usable points, need at least 10"),
    }
    for name, (points, pattern) in garbage.items():
        config = {"voxel_size": 0.01} if name == "spread" else None  # 1e14 / 0.01: keys past 4.5e15
        got = pending_replies(client.session.get(f"{PREFIX}/maps/{name}", payload=encode_map_put(points, config=config),
                                                 timeout=30.0))
        assert len(got) == 1 and not got[0][0], (name, got)
        code, msg, _ = decode_error(got[0][1])
        assert code == "bad_request" and pattern in msg, (name, msg)
    assert service.maps.ids() == []
    # noise that prepares: stored, and a scan against it never succeeds
    noise = rng.uniform(-40, 40, (20_000, 3))
    client.put_map("noise", noise, voxel_size=1.0)
    res = client.register(small[0], target_map="noise", config=SMALL, timeout=30.0)
    assert not res.success and np.isfinite(res.transformation).all()
    assert client.delete_map("noise")
    assert client.register(*small, config=SMALL, timeout=30.0).success


def _corrupt(prep: Any, how: str) -> Any:
    levels = {}
    for scale, lv in prep.levels.items():
        if how == "nan_features":
            f = np.array(lv.features)
            f[::3] = np.nan
            lv = dataclasses.replace(lv, features=f)
        elif how == "truncated":
            lv = dataclasses.replace(lv, features=lv.features[:10])
        levels[scale] = lv
    if how == "nan_centroid":  # unchecked, this one made success: true with a NaN transformation
        return dataclasses.replace(prep, centroid=np.array([np.nan, 0.0, 0.0]))
    return dataclasses.replace(prep, levels=levels)


@pytest.mark.parametrize("how", ["nan_features", "truncated", "nan_centroid"])
def test_corrupt_cached_map_in_the_service_is_repaired(service: Any, client: RegistrationClient, pair: Pair,
                                                       small: tuple[np.ndarray, np.ndarray], how: str,
                                                       caplog: pytest.LogCaptureFixture) -> None:
    stored = client.put_map("street", small[1], voxel_size=1.0)
    entry = service.maps.peek("street")
    assert entry is not None and entry.version == stored["version"] and entry.prepared is not None
    # a newer version of the entry whose preparation is corrupt: the next worker to use it installs it
    service.maps.put(dataclasses.replace(entry, version=entry.version + 1000, prepared=_corrupt(entry.prepared, how)))
    res = client.register(small[0], target_map="street", config=SMALL, timeout=30.0)
    assert res.success and res.diagnostics["target_map"]["cached"] is False  # prepared again from the points
    assert_pose(res.transformation, pair)
    assert client.delete_map("street")


def test_corrupt_map_points_are_answered_an_error(service: Any, client: RegistrationClient,
                                                  small: tuple[np.ndarray, np.ndarray]) -> None:
    client.put_map("broken", small[1], voxel_size=1.0)
    entry = service.maps.peek("broken")
    assert entry is not None
    nan = np.full_like(entry.points, np.nan)
    service.maps.put(dataclasses.replace(entry, version=entry.version + 1000, points=nan,
                                         prepared=_corrupt(entry.prepared, "nan_centroid")))
    t0 = time.monotonic()
    with pytest.raises(ServiceError, match="bad_request") as info:
        client.register(small[0], target_map="broken", config=SMALL, timeout=30.0)
    assert time.monotonic() - t0 < 30.0 and "target has 0 usable points" in str(info.value)
    assert client.delete_map("broken")
    assert client.register(*small, config=SMALL, timeout=30.0).success  # and it goes on
    assert service.health()["workers_alive"] == 2


def test_corrupt_cache_entry_in_a_worker_is_prepared_again(pair: Pair,
                                                           small: tuple[np.ndarray, np.ndarray]) -> None:
    maps = WorkerMaps(2)
    cfg = RegistrationConfig(**SMALL)
    out = handle(maps, {"op": "prepare_map", "map": ["m", 1], "points": small[1], "config": cfg, "forget": []})
    assert out["ok"]
    wm = maps.get(("m", 1))
    assert wm is not None
    key = next(iter(wm.preparations))
    wm.preparations[key] = _corrupt(wm.preparations[key], "nan_features")  # bit rot in the worker's cache
    msg = {"op": "align", "map": ["m", 1], "source": small[0], "target": None, "config": cfg, "init": None,
           "time_budget": 10.0, "install": None, "forget": []}
    out = handle(maps, msg)
    assert out["ok"], out
    assert "features hold NaN" in out["result"]["diagnostics"]["target_map"]["repaired"]
    assert_pose(out["result"], pair)
    out = handle(maps, msg)  # the repaired preparation is the cached one now
    assert out["ok"] and out["result"]["diagnostics"]["target_map"]["cached"] is True


def test_a_non_finite_result_is_never_sent(monkeypatch: pytest.MonkeyPatch,
                                           small: tuple[np.ndarray, np.ndarray]) -> None:
    import registration.pipeline as pipeline

    real = pipeline.register

    def poisoned(*args: Any, **kw: Any) -> Any:
        res = real(*args, **kw)
        t = np.array(res.transformation)
        t[0, 3] = np.nan
        return dataclasses.replace(res, transformation=t, success=True)

    monkeypatch.setattr(pipeline, "register", poisoned)
    out = handle(WorkerMaps(1), {"op": "align", "map": None, "source": small[0], "target": small[1],
                                 "config": RegistrationConfig(**SMALL), "init": None, "time_budget": 5.0,
                                 "install": None, "forget": []})
    assert not out["ok"] and out["code"] == "internal"
    assert out["message"] == "the registration produced a non-finite transformation"


def test_idle_worker_killed_is_restarted(service: Any, client: RegistrationClient,
                                         small: tuple[np.ndarray, np.ndarray]) -> None:
    restarts = service.health()["worker_restarts"]
    slot = service._slots[1]
    os.kill(slot.pid, signal.SIGKILL)
    assert wait_for(lambda: service.health()["worker_restarts"] == restarts + 1, 10.0)  # noticed while idle
    res = client.register(*small, config=SMALL, timeout=30.0)  # the other one serves
    assert res.success and res.diagnostics["service"]["worker"] == service._slots[0].id


# ---------------------------------------------------------------------------------------------
# the router


_ROUTER = """
import json, sys, time
import zenoh
conf = {"mode": "router", "listen": {"endpoints": [sys.argv[1]]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"shared_memory": {"enabled": False}}}
s = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
print("ready", flush=True)
time.sleep(3600)
"""


def zenohd_path() -> str | None:
    found = shutil.which("zenohd")
    if found:
        return found
    cargo = Path.home() / ".cargo" / "bin" / "zenohd"
    return str(cargo) if cargo.is_file() else None


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def start_router(kind: str, ep: str, log: Path) -> subprocess.Popen[bytes]:
    """A zenoh router on ``ep`` (loopback, scouting off): ``zenohd`` or a router-mode session."""
    if kind == "zenohd":
        exe = zenohd_path()
        assert exe is not None
        cmd = [exe, "-l", ep, "--no-multicast-scouting", "--cfg", "scouting/gossip/enabled:false",
               "--cfg", "transport/shared_memory/enabled:false"]
    else:
        cmd = [sys.executable, "-c", _ROUTER, ep]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log.open("ab"))
    port = int(ep.rsplit(":", 1)[1])
    end = time.monotonic() + 30.0
    while not _port_open(port):
        if proc.poll() is not None or time.monotonic() > end:
            proc.kill()
            raise AssertionError(f"router {kind} did not start on {ep}: {log.read_text()[-2000:]}")
        time.sleep(0.05)
    return proc


def _stop(proc: subprocess.Popen[bytes] | None) -> None:
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait(10.0)


@pytest.fixture(scope="module", autouse=True)
def spare(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """``scanreg serve`` processes for the tests at the end of the module, started at its
    beginning so that their workers warm up meanwhile: ``routed`` (1 worker, peer mode,
    connected to a router endpoint where routers come and go, listening on its own endpoint
    too) and ``killed`` (1 worker)."""
    tmp = tmp_path_factory.mktemp("spare")
    router_ep = endpoint(free_port())
    started = {"router_ep": router_ep,
               "routed": start_serve(tmp, "routed", "--workers", "1", "--connect", router_ep, "--queue-size", "4"),
               "killed": start_serve(tmp, "killed", "--workers", "1")}
    try:
        yield started
    finally:
        end_serve(started["routed"])
        end_serve(started["killed"])


@pytest.fixture(scope="module")
def routed(spare: dict[str, Any]) -> tuple[Served, str]:
    wait_ready(spare["routed"])
    return spare["routed"], spare["router_ep"]


@pytest.mark.parametrize("kind", ["session", "zenohd"])
def test_router_restart_while_clients_send(routed: tuple[Served, str], kind: str, pair: Pair,
                                           small: tuple[np.ndarray, np.ndarray], tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    if kind == "zenohd" and zenohd_path() is None:
        pytest.skip("zenohd is not installed (cargo install zenohd --version 1.10.2 --locked)")
    served, router_ep = routed
    log = tmp_path / f"router-{kind}.log"
    router = start_router(kind, router_ep, log)
    outcomes: list[list[tuple[float, str]]] = [[], []]
    unexpected: list[BaseException] = []
    stop = threading.Event()

    def send(i: int) -> None:
        try:
            with RegistrationClient(router_ep, served.prefix, timeout=4.0) as c:
                while not stop.is_set():
                    try:
                        res = c.register(*small, config=SMALL, timeout=4.0)
                        outcomes[i].append((time.monotonic(), "ok" if res.success else "no_result"))
                    except ServiceError as exc:
                        outcomes[i].append((time.monotonic(), type(exc).__name__))
                        time.sleep(0.1)
        except BaseException as exc:  # noqa: BLE001 - anything but ServiceError is a crash
            unexpected.append(exc)

    threads = []
    try:
        assert wait_for(lambda: _routed_ok(router_ep, served.prefix), 30.0), "the service never came up via the router"
        threads = [threading.Thread(target=send, args=(i,)) for i in range(2)]
        for th in threads:
            th.start()
        assert wait_for(lambda: all(sum(o == "ok" for _, o in oc) >= 2 for oc in outcomes), 30.0), outcomes
        router.kill()
        router.wait(10.0)
        t_down = time.monotonic()
        time.sleep(2.0)
        router = start_router(kind, router_ep, log)
        t_up = time.monotonic()

        def back() -> bool:
            return all(sum(o == "ok" and t > t_up for t, o in oc) >= 3 for oc in outcomes)

        assert wait_for(back, 45.0), [oc[-5:] for oc in outcomes]
    finally:
        stop.set()
        for th in threads:
            th.join(15.0)
        _stop(router)
    assert not unexpected, unexpected
    assert served.proc.poll() is None, served.log.read_text()[-2000:]
    with served.client() as c:  # directly, not through the router
        h = c.health()
    assert h["workers_alive"] == 1 and h["worker_restarts"] == 0
    reconnect = [min(t for t, o in oc if o == "ok" and t > t_up) - t_up for oc in outcomes]
    during = sorted({o for oc in outcomes for t, o in oc if t_down <= t <= t_up})
    report(capsys, f"router restart ({kind}): down {t_up - t_down:.1f} s; both clients had results again "
                   f"{', '.join(f'{r:.1f}' for r in reconnect)} s after the router was back; errors while it was "
                   f"down: {during}; nothing crashed, the service kept its worker")


def _routed_ok(ep: str, prefix: str) -> bool:
    try:
        with RegistrationClient(ep, prefix, timeout=2.0) as c:
            c.health(timeout=1.5)
        return True
    except ServiceError:
        return False


# ---------------------------------------------------------------------------------------------
# stopping


def test_sigterm_answers_running_and_queued_refuses_new_then_exits(routed: tuple[Served, str], pair: Pair,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    served, _ = routed
    workers = list(served.workers)
    assert workers
    sess = session(connect=(served.endpoint,), mode="client")
    try:
        payloads = [encode_align_request(pair.source, pair.target, request_id=f"term-{k}", dtype="<f4",
                                         deadline_ms=40_000) for k in range(2)]
        with served.client() as c:
            assert wait_idle(c.health)  # an earlier test's request does not pass for this one
            # the worker held: one request runs and one waits while the test goes on (each was to
            # take long enough, but KITTI at the default settings takes 0.15-0.45 s)
            with stopped(*worker_pids(workers)):
                running = sess.get(f"{served.prefix}/align", payload=payloads[0], timeout=45.0)
                assert wait_for(lambda: c.health()["in_flight"] == 1, 10.0)
                queued = sess.get(f"{served.prefix}/align", payload=payloads[1], timeout=45.0)
                assert wait_for(lambda: c.health()["queue_depth"] == 1, 10.0)
                t0 = time.monotonic()
                served.proc.send_signal(signal.SIGTERM)
                assert wait_for(lambda: c.health()["state"] == "draining", 10.0)
                with pytest.raises(ShuttingDownError, match="the service is stopping"):
                    c.register(pair.source[::8], pair.target[::8], config=SMALL, timeout=10.0)
        first, second = pending_replies(running), pending_replies(queued)
        assert len(first) == 1 and first[0][0] and len(second) == 1 and second[0][0]
        assert_pose(json.loads(first[0][1]), pair)
        assert_pose(json.loads(second[0][1]), pair)
        code = served.proc.wait(30.0)
        stopped_in = time.monotonic() - t0
    finally:
        sess.close()
    assert code == 0
    assert wait_for(lambda: not any(Path(f"/proc/{p}").exists() for p in workers), 10.0), "a worker lingers"
    text = served.log.read_text()
    assert "SIGTERM: draining and stopping" in text and "stopped" in text and "Traceback" not in text
    report(capsys, f"SIGTERM with one request running and one queued: both answered with results, a new one "
                   f"answered shutting_down, exit code 0 after {stopped_in:.1f} s, workers gone")


def test_service_killed_outright_leaves_no_worker_behind(spare: dict[str, Any], pair: Pair,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    served = spare["killed"]
    try:
        wait_ready(served)
        workers = list(served.workers)
        with served.client() as c:
            # the worker held until its service is gone: the request is in flight when it goes
            with stopped(*worker_pids(workers)):
                pending = c.session.get(f"{served.prefix}/align", timeout=5.0, payload=encode_align_request(
                    pair.source, pair.target, dtype="<f4", deadline_ms=15_000))
                assert wait_for(lambda: c.health()["in_flight"] == 1, 10.0)
                t0 = time.monotonic()
                served.proc.kill()  # SIGKILL: no drain, no clean-up of its own
                served.proc.wait(10.0)
            assert wait_for(lambda: not any(Path(f"/proc/{p}").exists() and _alive(p) for p in workers), 30.0), \
                "a worker outlived its service"
            gone_in = time.monotonic() - t0
            answers = pending_replies(pending)
        assert answers == []  # nobody left to answer; the client's own timeout ends the wait
    finally:
        end_serve(served)
    report(capsys, f"service SIGKILLed mid-request: its worker ({len(workers)} process(es) with the resource "
                   f"tracker) gone {gone_in:.1f} s later; the client's query ended at its timeout")


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie waiting for its parent does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"

