"""Scaling out: several service instances share the work of several clients.

With a real ``zenohd`` router on loopback (skipped without one): two ``scanreg serve``
processes of one worker each, connected to it in client mode, and four client threads (each
its own client and session) sending requests: every request is answered exactly once, both
instances serve, and two instances serve more requests per second than one.

Without a router: the client's spreading against fake instances (a zenoh session that
declares liveliness tokens and answers on instance keys): it goes elsewhere on ``busy`` and
when an instance has gone, falls back to ``<prefix>/align`` when it knows no instance, takes
one answer of several, and refuses a reply to another request.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import shutil
import subprocess
import sys
import threading
import time
import warnings
from collections import Counter, defaultdict
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from registration import RegistrationConfig
from service.client import REFUSED_PAUSE, RegistrationClient, ServiceView
from service.errors import BusyError, ProtocolError, ServiceError, UnknownMapError
from service.protocol import decode_request, encode_error, encode_reply
from service.router import ZenohRouter, find_zenohd

from .conftest import assert_pose_close
from .test_service_support import end_process, endpoint, free_port, session, synthetic_pair, wait_for

ROOT = Path(__file__).resolve().parents[1]
SERVICE = [sys.executable, "-m", "service"]
CLIENTS, REQUESTS = 4, 3  # M client threads, K requests each
QUIET = 0.25  # cores other processes may use while throughput is measured for its ratio to count
CONFIG = RegistrationConfig(voxel_size=1.0)  # about 0.3 s a request on the pair below: CPU-bound, and quick

needs_zenohd = pytest.mark.skipif(
    find_zenohd() is None,
    reason="no zenohd router (not on PATH, not in ~/.cargo/bin): build it with "
           "`cargo install zenohd --version 1.10.2 --locked` (.ci/run does)")


# ---------------------------------------------------------------------------------------------
# real instances behind zenohd


CORES = sorted(os.sched_getaffinity(0))


def _serve(router: ZenohRouter, prefix: str, instance: str, log: Path, core: int) -> subprocess.Popen[bytes]:
    """A one-worker instance held to one core: its worker's thread pools (open3d's search
    among them, which no NUM_THREADS variable restrains) used 1.56 cores unpinned, so one
    instance already took most of a 2-core machine and two measured 1.13x."""
    env = {**os.environ, "SCANREG_INSTANCE": instance, "SCANREG_QUEUE_SIZE": "8",
           "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}  # one core per worker: the scaling is the instances'
    # taskset (util-linux) pins the process before Python starts, so its worker inherits the
    # core; without it the affinity is set right after the start, long before the worker is
    # spawned (a preexec_fn is not safe in this threaded test process)
    pin = ["taskset", "-c", str(core)] if shutil.which("taskset") else []
    proc = subprocess.Popen([*pin, *SERVICE, "serve", "--mode", "client", "--connect", router.endpoint, "--workers",
                             "1", "--prefix", prefix, "--log-level", "warning"],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log.open("wb"), cwd=ROOT,
                            env=env)
    if not pin:
        os.sched_setaffinity(proc.pid, {core})
    return proc



def _busy_seconds() -> float:
    """CPU-seconds the whole machine has been busy (``/proc/stat``)."""
    vals = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:9]]
    return (sum(vals) - vals[3] - vals[4]) / os.sysconf("SC_CLK_TCK")


def _tree_seconds(pids: list[int]) -> float:
    """CPU-seconds used so far by the processes ``pids`` and their living descendants."""
    kids: dict[int, list[int]] = defaultdict(list)
    cpu: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            rest = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        kids[int(rest[1])].append(int(d.name))
        cpu[int(d.name)] = int(rest[11]) + int(rest[12])
    todo, total = list(pids), 0
    while todo:
        pid = todo.pop()
        total += cpu.get(pid, 0)
        todo += kids.get(pid, [])
    return total / os.sysconf("SC_CLK_TCK")


class _OtherLoad:
    """Cores that processes other than this one and ``pids`` (with their children) used
    between :meth:`start` and :meth:`stop`."""

    def __init__(self, pids: list[int]) -> None:
        self.pids = pids

    def _now(self) -> tuple[float, float, float]:
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return time.perf_counter(), _busy_seconds(), ru.ru_utime + ru.ru_stime + _tree_seconds(self.pids)

    def start(self) -> None:
        self.t0 = self._now()

    def stop(self) -> float:
        t1 = self._now()
        wall = t1[0] - self.t0[0]
        return max(0.0, (t1[1] - self.t0[1]) - (t1[2] - self.t0[2])) / wall if wall > 0 else 0.0


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[ZenohRouter, str, list[int]]]:
    """zenohd and two one-worker service instances, ``a`` and ``b``, under one prefix; the
    pids of the router and the instances."""
    tmp = tmp_path_factory.mktemp("scaling")
    prefix = "scaletest"
    with ZenohRouter(log_path=tmp / "zenohd.log") as router:
        procs = [_serve(router, prefix, name, tmp / f"serve-{name}.log", CORES[k % len(CORES)])
                 for k, name in enumerate(("a", "b"))]
        try:
            with RegistrationClient(router.endpoint, prefix) as probe:
                up = probe.wait_for_instances(2, timeout=90.0)
                for proc in procs:
                    assert proc.poll() is None, (tmp / "serve-a.log").read_text() + (tmp / "serve-b.log").read_text()
                assert up == ["a", "b"], f"instances seen: {up}"
            assert router.process is not None
            yield router, prefix, [router.process.pid, *(p.pid for p in procs)]
        finally:
            for proc in procs:
                end_process(proc)


def _load(router: ZenohRouter, prefix: str, worker: str | None,
          other: _OtherLoad) -> tuple[float, float, dict[str, list[Any]], list[str]]:
    """CLIENTS threads, each with its own client, send REQUESTS requests each (to ``worker`` only,
    or spread); the wall time, the cores other processes used meanwhile, what each request id
    got, and the failures."""
    src, tgt, _ = synthetic_pair(3, 20_000)
    clients = [RegistrationClient(router.endpoint, prefix, timeout=45.0, seed=c) for c in range(CLIENTS)]
    answers: dict[str, list[Any]] = {}
    failures: list[str] = []
    lock = threading.Lock()

    def run(c: int) -> None:
        for k in range(REQUESTS):
            rid = f"{worker or 'spread'}-{c}-{k}"
            try:
                got: Any = clients[c].register(src, tgt, config=CONFIG, request_id=rid, worker=worker)
            except ServiceError as exc:  # an explicit error is an answer too
                got = exc
                with lock:
                    failures.append(f"{rid}: {exc}")
            with lock:
                answers.setdefault(rid, []).append(got)

    try:
        for c in clients:
            assert c.wait_for_instances(2, timeout=10.0) == ["a", "b"]
        threads = [threading.Thread(target=run, args=(c,)) for c in range(CLIENTS)]
        other.start()
        t0 = time.perf_counter()
        for th in threads:
            th.start()
        for th in threads:
            th.join(60.0)
        wall = time.perf_counter() - t0
        others = other.stop()
        assert not any(th.is_alive() for th in threads), "a client thread did not finish within 60 s"
    finally:
        for c in clients:
            c.close()
    return wall, others, answers, failures


@needs_zenohd
def test_two_instances_share_the_work_and_answer_each_request_once(
        cluster: tuple[ZenohRouter, str, list[int]], caplog: pytest.LogCaptureFixture,
        record_property: Any) -> None:
    """The throughput ratio is asserted (> 1.2) when the machine was otherwise quiet during
    both measurements (other processes below QUIET cores); on a machine others keep busy it is
    printed, recorded and warned about instead: two instances of one worker on two cores
    shared with other work measure that work, not the spreading."""
    router, prefix, pids = cluster
    src, tgt, t_true = synthetic_pair(3, 20_000)
    with RegistrationClient(router.endpoint, prefix, timeout=45.0) as warm:  # first calls of both workers
        for name in ("a", "b"):
            assert_pose_close(warm.register(src, tgt, config=CONFIG, worker=name).transformation, t_true, 1.0, 0.1)
    caplog.set_level(logging.WARNING, logger="service.client")
    other = _OtherLoad(pids)
    one, busy_one, answers_one, fail_one = _load(router, prefix, "a", other)
    two, busy_two, answers_two, fail_two = _load(router, prefix, None, other)
    n = CLIENTS * REQUESTS
    for answers in (answers_one, answers_two):
        assert len(answers) == n and all(len(a) == 1 for a in answers.values())  # each id answered once
        for rid, (res,) in answers.items():
            if not isinstance(res, ServiceError):
                assert res.diagnostics["service"]["request_id"] == rid
                assert_pose_close(res.transformation, t_true, 1.0, 0.1)
    assert not fail_one and not fail_two, fail_one + fail_two
    assert not [r for r in caplog.records if "beyond the first" in r.getMessage()]  # no second answers
    served = Counter(res.diagnostics["service"]["instance"] for (res,) in answers_two.values())
    assert set(answers_one) and {r.diagnostics["service"]["instance"] for (r,) in answers_one.values()} == {"a"}
    ratio = one / two
    record_property("throughput_ratio_2_over_1", round(ratio, 3))
    line = (f"{n} requests: one instance {one:.2f} s ({n / one:.2f} req/s), two instances {two:.2f} s "
            f"({n / two:.2f} req/s): {ratio:.2f}x; spread {dict(served)}; other processes used "
            f"{busy_one:.2f} and {busy_two:.2f} cores")
    print("\n" + line)
    assert min(served["a"], served["b"]) >= n // 4, served  # both served a fair share
    if max(busy_one, busy_two) < QUIET and len(CORES) >= 2:
        assert ratio > 1.2, line
    else:
        warnings.warn(f"throughput ratio not asserted, the machine was busy: {line}", stacklevel=1)


@needs_zenohd
def test_health_and_maps_of_every_instance_through_the_router(cluster: tuple[ZenohRouter, str, list[int]],
                                                              caplog: pytest.LogCaptureFixture) -> None:
    router, prefix, _ = cluster
    src, tgt, t_true = synthetic_pair(3, 20_000)
    caplog.set_level(logging.WARNING, logger="service.client")
    with RegistrationClient(router.endpoint, prefix, timeout=45.0) as c:
        assert c.wait_for_instances(2, timeout=10.0) == ["a", "b"]
        assert c.refresh_health() == 2
        seen = c.instances()
        assert {n: (i.workers, i.health_at is not None, i.state) for n, i in seen.items()} == {
            "a": ({0}, True, "serving"), "b": ({0}, True, "serving")}
        counts = [c.health(worker=name)["requests"].get("align", 0) for name in ("a", "b")]
        assert all(k >= 1 for k in counts)
        stored = c.put_map("scale-map", tgt, voxel_size=1.0)  # every instance keeps its own copy
        assert sorted(stored["stored_by"]) == ["a-0", "b-0"]
        for name in ("a", "b"):
            res = c.register(src, target_map="scale-map", config=CONFIG, worker=name)
            assert res.diagnostics["target_map"]["cached"] and res.diagnostics["service"]["instance"] == name
            assert_pose_close(res.transformation, t_true, 1.0, 0.1)
        assert c.map_info("scale-map")["num_points"] == tgt.shape[0]
        assert c.delete_map("scale-map") is True and c.delete_map("scale-map") is False
    assert not [r for r in caplog.records if "beyond the first" in r.getMessage()]


# ---------------------------------------------------------------------------------------------
# the client's spreading against fake instances (no router needed)


class _Fake:
    """Queryables on ``<prefix>/workers/<name>/align`` of a zenoh session that answer as told
    (``busy``, ``nomap``, ``ok``, ``twice``, ``other_id``), with the liveliness token of the instance."""

    def __init__(self, sess: Any, prefix: str, name: str, how: str, token: bool = True) -> None:
        self.how = how
        self.calls = 0
        self.key = f"{prefix}/workers/{name}/align"
        self.queryable = sess.declare_queryable(self.key, self._on_query) if how != "gone" else None
        self.token = sess.liveliness().declare_token(f"{prefix}/alive/{name}-0") if token else None

    def _on_query(self, query: Any) -> None:  # small and non-blocking: zenoh's thread is fine here
        self.calls += 1
        req = decode_request(query.payload.to_bytes(), expect="align")
        rid = req.request_id
        body = {"transformation": np.eye(4).tolist(), "success": True, "fitness": 1.0, "inlier_rmse": 0.0,
                "num_inliers": 10, "num_correspondences": 10, "timings": {"total": 0.0}, "worker": "fake-0"}
        if self.how == "busy":
            query.reply_err(encode_error("busy", "the queue is full", rid))
        elif self.how == "nomap":
            query.reply_err(encode_error("unknown_map", "map 'm' is not in the cache", rid))
        elif self.how == "other_id":
            query.reply(self.key, encode_reply("align_result", {"request_id": "someone-else", **body}))
        else:
            query.reply(self.key, encode_reply("align_result", {"request_id": rid, **body}))
            if self.how == "twice":
                query.reply_err(encode_error("internal", "a second answer", rid))
        query.drop()

    def close(self) -> None:
        for ent in (self.queryable, self.token):
            if ent is not None:
                ent.undeclare()


@pytest.fixture
def meeting_point() -> Iterator[tuple[Any, str]]:
    """A peer session on a free loopback port for the fakes; its endpoint for the clients."""
    ep = endpoint(free_port())
    sess = session(listen=(ep,))
    try:
        yield sess, ep
    finally:
        sess.close()


def _cloud() -> np.ndarray:
    return np.random.default_rng(0).normal(size=(50, 3))


def test_busy_instances_are_skipped_within_the_timeout(meeting_point: tuple[Any, str]) -> None:
    sess, ep = meeting_point
    busy, fine = _Fake(sess, "fk1", "busy1", "busy"), _Fake(sess, "fk1", "fine1", "ok")
    try:
        with RegistrationClient(ep, "fk1", timeout=5.0, seed=1) as c:
            assert c.wait_for_instances(2, 5.0) == ["busy1", "fine1"]
            attempts = Counter()
            for k in range(6):
                res = c.register(_cloud(), _cloud(), request_id=f"r{k}")
                svc = res.diagnostics["service"]
                assert svc["instance"] == "fine1" and svc["request_id"] == f"r{k}"
                attempts[svc["attempts"]] += 1
            assert fine.calls == 6 and busy.calls == attempts[2] >= 1  # busy first once at least: then elsewhere
            assert c.instances()["busy1"].in_flight == 0 == c.instances()["fine1"].in_flight
        busy2 = _Fake(sess, "fk2", "busy2", "busy")
        try:
            with RegistrationClient(ep, "fk2", timeout=5.0) as c:
                c.wait_for_instances(1, 5.0)
                t0 = time.monotonic()
                with pytest.raises(BusyError, match="the queue is full"):
                    c.register(_cloud(), _cloud())  # the only instance is busy: said at once
                assert time.monotonic() - t0 < 2.0
        finally:
            busy2.close()
    finally:
        busy.close()
        fine.close()


def test_a_map_missing_on_one_instance_is_looked_for_on_the_next(meeting_point: tuple[Any, str]) -> None:
    sess, ep = meeting_point
    nomap, fine = _Fake(sess, "fk8", "nomap8", "nomap"), _Fake(sess, "fk8", "fine8", "ok")
    try:
        with RegistrationClient(ep, "fk8", timeout=5.0) as c:
            c.wait_for_instances(2, 5.0)
            for _ in range(3):
                assert c.register(_cloud(), target_map="m").diagnostics["service"]["instance"] == "fine8"
            assert nomap.calls >= 1 and fine.calls == 3
        fine.close()
        with RegistrationClient(ep, "fk8", timeout=5.0) as c:
            c.wait_for_instances(1, 5.0)
            with pytest.raises(UnknownMapError, match="map 'm' is not in the cache"):
                c.register(_cloud(), target_map="m")
    finally:
        nomap.close()


def test_a_gone_instance_is_skipped_and_no_instance_means_the_plain_key(meeting_point: tuple[Any, str]) -> None:
    sess, ep = meeting_point
    gone, fine = _Fake(sess, "fk3", "gone3", "gone"), _Fake(sess, "fk3", "fine3", "ok")
    plain_calls: list[str] = []

    def on_plain(query: Any) -> None:
        rid = decode_request(query.payload.to_bytes(), expect="align").request_id
        plain_calls.append(str(rid))
        query.reply("fk4/align", encode_reply("align_result", {
            "request_id": rid, "transformation": np.eye(4).tolist(), "success": True, "fitness": 1.0,
            "inlier_rmse": 0.0, "num_inliers": 10, "num_correspondences": 10, "timings": {}, "worker": "x-0"}))
        query.drop()

    plain = sess.declare_queryable("fk4/align", on_plain)
    try:
        with RegistrationClient(ep, "fk3", timeout=5.0) as c:
            c.wait_for_instances(2, 5.0)
            for k in range(4):
                assert c.register(_cloud(), _cloud()).diagnostics["service"]["instance"] == "fine3"
            assert fine.calls == 4
        with RegistrationClient(ep, "fk4", timeout=5.0) as c:  # no tokens under fk4
            res = c.register(_cloud(), _cloud(), request_id="plain-1")
            assert plain_calls == ["plain-1"] and res.diagnostics["service"]["instance"] == "x"
    finally:
        plain.undeclare()
        gone.close()
        fine.close()


def test_one_answer_per_request_and_only_its_own(meeting_point: tuple[Any, str],
                                                 caplog: pytest.LogCaptureFixture) -> None:
    sess, ep = meeting_point
    twice = _Fake(sess, "fk5", "twice5", "twice")
    other = _Fake(sess, "fk6", "other6", "other_id")
    try:
        with RegistrationClient(ep, "fk5", timeout=5.0) as c:
            c.wait_for_instances(1, 5.0)
            with caplog.at_level(logging.WARNING, logger="service.client"):
                res = c.register(_cloud(), _cloud(), request_id="once")
            assert res.success and res.diagnostics["service"]["request_id"] == "once"  # the first answer
            assert "1 answers beyond the first were dropped" in caplog.text
        with RegistrationClient(ep, "fk6", timeout=5.0) as c:
            c.wait_for_instances(1, 5.0)
            with pytest.raises(ProtocolError, match="is for request 'someone-else', not 'mine'"):
                c.register(_cloud(), _cloud(), request_id="mine")
    finally:
        twice.close()
        other.close()


def test_the_view_follows_tokens_health_and_own_requests(monkeypatch: pytest.MonkeyPatch) -> None:
    import service.client

    clock = [1000.0]  # the view's clock, moved by the test alone (a stall must not end the pause)
    monkeypatch.setattr(service.client, "time", SimpleNamespace(monotonic=lambda: clock[0]))
    view = ServiceView("p", seed=0)
    for key in ("p/alive/a-0", "p/alive/a-1", "p/alive/b-x-0", "p/alive/junk", "q/alive/c-0", "p/alive/d-\u00b2"):
        view.token(key, True)
    assert view.names() == ["a", "b-x"] and view.snapshot()["a"].workers == {0, 1}
    view.health({"instance": "a", "queue_depth": 3, "in_flight": 2, "queue_size": 8, "state": "serving"})
    assert view.pick() == "b-x"  # a: 5 requests on 2 workers; b-x: idle
    view.begin("b-x")
    view.begin("b-x")
    view.begin("b-x")
    assert view.pick() == "a"  # b-x: 3 of ours + 1 on one worker; a: (5 + 1) / 2
    view.refused("a", "busy")
    assert view.pick() == "b-x" and view.pick({"b-x"}) == "a"  # refused just now: last resort
    view.health({"instance": "a", "queue_depth": 0, "in_flight": 0, "queue_size": 8, "state": "serving"})
    clock[0] += REFUSED_PAUSE - 0.01
    assert view.pick() == "b-x"  # a is idle now, but was refused within the pause
    clock[0] += 0.02
    assert view.pick() == "a"  # the pause is over: by load again
    view.refused("a", "busy")  # (full again: the queue_size it gave)
    for _ in range(3):
        view.end("b-x")
    view.token("p/alive/b-x-0", False)
    assert view.names() == ["a"] and view.pick({"a"}) is None
    view.health({"instance": "a", "queue_depth": 0, "in_flight": 0, "state": "draining"})
    assert view.pick() is None
    view.health({"instance": "gone", "queue_depth": 0})  # no token: ignored
    assert view.names() == ["a"]
    assert json.dumps(sorted(view.snapshot()))  # plain names


def test_a_token_the_view_cannot_take_does_not_stop_the_client_following(
        meeting_point: tuple[Any, str], monkeypatch: pytest.MonkeyPatch) -> None:
    """The client reads liveliness samples from a channel in a thread of its own: one sample
    that raises must not end that thread (the channel would fill, and then block zenoh)."""
    sess, ep = meeting_point
    taken = ServiceView.token

    def token(self: ServiceView, key: str, alive: bool) -> None:
        if "odd" in key:
            raise ValueError(f"cannot take {key}")
        taken(self, key, alive)

    monkeypatch.setattr(ServiceView, "token", token)
    odd = sess.liveliness().declare_token("fk8/alive/odd-0")
    try:
        with RegistrationClient(ep, "fk8", timeout=5.0) as c:
            time.sleep(0.5)  # the odd token's sample is read (and refused) first
            fakes = [_Fake(sess, "fk8", f"i{k}", "ok") for k in range(2)]
            try:
                assert c.wait_for_instances(2, 5.0), c.instances()
                assert sorted(c.instances()) == ["i0", "i1"]
                assert any(t.name == "scanreg-client-tokens" for t in threading.enumerate())
            finally:
                for f in fakes:
                    f.close()
    finally:
        odd.undeclare()


def test_a_shared_client_counts_its_requests_in_flight(meeting_point: tuple[Any, str]) -> None:
    sess, ep = meeting_point
    fakes = [_Fake(sess, "fk7", f"i{k}", "ok") for k in range(2)]
    try:
        with RegistrationClient(ep, "fk7", timeout=5.0, seed=3) as c:
            c.wait_for_instances(2, 5.0)
            threads = [threading.Thread(target=lambda: [c.register(_cloud(), _cloud()) for _ in range(5)])
                       for _ in range(4)]
            for th in threads:
                th.start()
            for th in threads:
                th.join(20.0)
            assert sum(f.calls for f in fakes) == 20 and min(f.calls for f in fakes) >= 5
            assert wait_for(lambda: all(i.in_flight == 0 for i in c.instances().values()), 2.0)
    finally:
        for f in fakes:
            f.close()
