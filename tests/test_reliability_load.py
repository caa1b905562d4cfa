"""Load on a ``scanreg serve`` process (its own process, with its worker processes): M clients
times K requests of KITTI-sized pairs against 1 and 2 workers, every query answered exactly
once, latency percentiles; ``busy`` answers and a bounded queue when overloaded; resident memory,
threads and open files of the service and its workers flat after warm-up.

CI runs a bounded version (4 clients x 4 requests per worker count, 50 small requests for the
memory); ``SCANREG_SOAK=1`` runs the long one (8 clients x 25 requests = 200 per worker count,
1,000 small requests), marked ``slow``. The figures are printed (see ``RELIABILITY.md``).

The helpers at the top (a served process, its children, their memory and sockets read from
``/proc``) serve ``test_reliability_faults`` and ``test_security`` too.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from registration.pairs import Pair
from service.client import RegistrationClient
from service.errors import ServiceError
from service.protocol import decode_error, encode_align_request

from .conftest import SHARED_DATA, rotation_error_deg
from .test_service_support import endpoint, free_port, session, stopped, wait_for, worker_pids

ROOT = Path(__file__).resolve().parents[1]
SOAK = os.environ.get("SCANREG_SOAK") == "1"

CI_CLIENTS, CI_REQUESTS = 4, 4
SOAK_CLIENTS, SOAK_REQUESTS = 8, 25
QUEUE_SIZE = 8  # >= the clients of either run: no busy answers in the load runs
RSS_WARMUP = 10
CI_RSS_REQUESTS, CI_RSS_LIMIT_MB = 50, 30.0
SOAK_RSS_REQUESTS, SOAK_RSS_LIMIT_MB = 1000, 40.0
TIMEOUT = 90.0  # per query; the deadline asked for is a second less


# ---------------------------------------------------------------------------------------------
# helpers: a served process and what /proc says of it


def children(pid: int) -> list[int]:
    """Every descendant of process ``pid`` (from ``/proc/*/stat``)."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        parents[int(d.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        kids = [c for c, pp in parents.items() if pp == p]
        out += kids
        todo += kids
    return sorted(out)


def proc_status(pid: int) -> dict[str, int]:
    """``VmRSS`` (kB) and ``Threads`` of ``/proc/<pid>/status``, and the open file descriptors."""
    out = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "Threads"):
            out[key] = int(value.split()[0])
    out["fds"] = len(os.listdir(f"/proc/{pid}/fd"))
    return out


def _hex_ip(text: str) -> str:
    raw = bytes.fromhex(text)
    if len(raw) == 4:
        return ".".join(str(b) for b in raw[::-1])
    words = [raw[i:i + 4][::-1] for i in range(0, 16, 4)]  # four little-endian 32-bit words
    b = b"".join(words)
    if b[:12] == b"\0" * 10 + b"\xff\xff":
        return ".".join(str(x) for x in b[12:])  # IPv4-mapped
    return ":".join(b[i:i + 2].hex() for i in range(0, 16, 2))


def inet_sockets(pid: int) -> list[dict[str, Any]]:
    """The TCP and UDP sockets process ``pid`` holds: ``proto``, ``local`` (ip, port),
    ``remote`` (ip, port) and ``state`` (``LISTEN``, ``ESTABLISHED``, ``UDP`` ...), from
    ``/proc/<pid>/fd`` and ``/proc/<pid>/net/{tcp,tcp6,udp,udp6}``."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        with contextlib.suppress(OSError):
            target = os.readlink(fd)
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    states = {"01": "ESTABLISHED", "02": "SYN_SENT", "06": "TIME_WAIT", "07": "CLOSE", "08": "CLOSE_WAIT",
              "0A": "LISTEN"}
    out = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        with contextlib.suppress(OSError):
            for line in Path(f"/proc/{pid}/net/{proto}").read_text().splitlines()[1:]:
                f = line.split()
                if f[9] not in inodes:
                    continue
                (lip, lport), (rip, rport) = (a.split(":") for a in (f[1], f[2]))
                state = "UDP" if proto.startswith("udp") else states.get(f[3], f[3])
                out.append({"proto": proto, "local": (_hex_ip(lip), int(lport, 16)),
                            "remote": (_hex_ip(rip), int(rport, 16)), "state": state})
    return out


@dataclass
class Served:
    """A ``python -m service serve`` process: its endpoint, prefix, stderr log."""

    proc: subprocess.Popen[bytes]
    endpoint: str
    prefix: str
    log: Path
    client_zenoh: Mapping[str, Any] | None = None
    workers: list[int] = field(default_factory=list)

    def client(self, timeout: float = 30.0) -> RegistrationClient:
        return RegistrationClient(self.endpoint, self.prefix, timeout=timeout, zenoh=self.client_zenoh)

    def tree(self) -> list[int]:
        return [self.proc.pid, *children(self.proc.pid)]

    def status(self) -> dict[int, dict[str, int]]:
        out = {}
        for pid in self.tree():
            with contextlib.suppress(OSError):
                out[pid] = proc_status(pid)
        return out


def start_serve(tmp: Path, prefix: str, *args: str, listen: str | None = None, env: Mapping[str, str] | None = None,
                client_zenoh: Mapping[str, Any] | None = None) -> Served:
    """Start ``python -m service serve --listen ... --prefix prefix *args`` (not yet ready)."""
    ep = listen or endpoint(free_port())
    log = tmp / f"serve-{prefix}.log"
    cmd = [sys.executable, "-m", "service", "serve", "--listen", ep, "--prefix", prefix, *args]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=log.open("wb"),
                            cwd=ROOT, env={**os.environ, "NUMBA_NUM_THREADS": "1", **(env or {})})
    return Served(proc, ep, prefix, log, client_zenoh)


def wait_ready(served: Served, timeout: float = 150.0) -> None:
    """Wait until ``served`` answers ``health`` with every worker alive."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if served.proc.poll() is not None:
            raise AssertionError(f"serve exited with {served.proc.returncode}: {served.log.read_text()[-3000:]}")
        try:
            with served.client(timeout=3.0) as c:
                h = c.health(timeout=2.0)
                if h["workers_alive"] == h["workers"]:
                    served.workers = children(served.proc.pid)
                    return
        except ServiceError:
            pass
        time.sleep(0.3)
    raise AssertionError(f"no healthy service at {served.endpoint} after {timeout:g} s: "
                         f"{served.log.read_text()[-3000:]}")


def end_serve(served: Served, timeout: float = 30.0) -> int | None:
    """SIGTERM, then SIGKILL after ``timeout``; the workers it leaves behind are killed too."""
    kids = children(served.proc.pid)
    if served.proc.poll() is None:
        served.proc.send_signal(signal.SIGTERM)
        try:
            served.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            served.proc.kill()
            served.proc.wait(10.0)
    for pid in kids:
        with contextlib.suppress(OSError):
            os.kill(pid, signal.SIGKILL)
    return served.proc.returncode


@contextlib.contextmanager
def serving(tmp: Path, prefix: str, *args: str, **kw: Any) -> Iterator[Served]:
    served = start_serve(tmp, prefix, *args, **kw)
    try:
        wait_ready(served)
        yield served
    finally:
        end_serve(served)


def report(capsys: pytest.CaptureFixture[str], text: str) -> None:
    """Print ``text`` on the terminal even when pytest captures the output."""
    with capsys.disabled():
        sys.stdout.write(f"\n{text}\n")


# ---------------------------------------------------------------------------------------------
# the load


def load_pair() -> Pair:
    """KITTI 00 frames 0 -> 1 (about 124k points each), or a simulated street pair without
    ``../shared/data``."""
    from registration.pairs import load_shared_pair
    from registration.simulator import simulated_pair

    if (SHARED_DATA / "kitti00_patchworkpp" / "000001.bin").is_file():
        return load_shared_pair(SHARED_DATA, "kitti_0_1")
    return simulated_pair(0)


@dataclass
class Answer:
    client: int
    index: int
    attempt: int
    request_id: str
    answers: list[tuple[bool, bytes]]
    timeouts: int
    seconds: float

    @property
    def code(self) -> str:
        """``ok`` or the error code of the one answer."""
        ok, raw = self.answers[0]
        return "ok" if ok else decode_error(raw)[0]


def ask(sess: Any, key: str, payload: bytes, timeout: float) -> tuple[list[tuple[bool, bytes]], int, float]:
    """Every answer of one query (zenoh's own ``Timeout`` replies counted apart) and its seconds."""
    t0 = time.monotonic()
    answers, timeouts = [], 0
    for r in sess.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            answers.append((True, r.ok.payload.to_bytes()))
        elif r.err.payload.to_bytes() == b"Timeout":
            timeouts += 1
        else:
            answers.append((False, r.err.payload.to_bytes()))
    return answers, timeouts, time.monotonic() - t0


def run_clients(ep: str, prefix: str, source: np.ndarray, target: np.ndarray, clients: int, requests: int, *,
                config: Mapping[str, Any] | None = None, timeout: float = TIMEOUT,
                retry_busy: int = 50) -> list[Answer]:
    """``clients`` threads, each with its own zenoh client session, sending ``requests`` align
    queries one after another (a ``busy`` answer is retried after 0.2 s, as a new query)."""
    out: list[Answer] = []
    lock = threading.Lock()
    failures: list[BaseException] = []

    def one(i: int) -> None:
        try:
            sess = session(connect=(ep,), mode="client")
            try:
                for k in range(requests):
                    for a in range(retry_busy + 1):
                        rid = f"c{i}-r{k}-a{a}"
                        payload = encode_align_request(source, target, request_id=rid, config=config,
                                                       deadline_ms=(timeout - 1.0) * 1000.0, dtype="<f4")
                        answers, timeouts, secs = ask(sess, f"{prefix}/align", payload, timeout)
                        ans = Answer(i, k, a, rid, answers, timeouts, secs)
                        with lock:
                            out.append(ans)
                        if len(answers) != 1 or ans.code != "busy":
                            break
                        time.sleep(0.2)
            finally:
                sess.close()
        except BaseException as exc:  # noqa: BLE001 - reported by the main thread
            failures.append(exc)

    threads = [threading.Thread(target=one, args=(i,), name=f"load-client-{i}") for i in range(clients)]
    for th in threads:
        th.start()
    for th in threads:
        th.join(timeout * (requests + 2))
    assert not failures, failures
    assert not any(th.is_alive() for th in threads), "a client thread did not finish"
    return out


def percentiles(values: Sequence[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"n": int(a.size), "p50": float(p50), "p90": float(p90), "p99": float(p99), "max": float(a.max())}


def _fmt(p: Mapping[str, float]) -> str:
    return (f"n={p['n']} p50={p['p50']:.2f}s p90={p['p90']:.2f}s p99={p['p99']:.2f}s "
            f"max={p['max']:.2f}s")


def check_load(answers: list[Answer], pair: Pair, clients: int, requests: int) -> dict[str, Any]:
    """Assert every query got exactly one answer, every request a result (busy ones retried),
    every result the right pose with ``success``; return the figures."""
    assert all(len(a.answers) == 1 for a in answers), [(a.request_id, a.answers) for a in answers
                                                       if len(a.answers) != 1]
    assert not [a.request_id for a in answers if a.timeouts], "a query ran into zenoh's timeout"
    codes = [a.code for a in answers]
    assert set(codes) <= {"ok", "busy"}, [(a.request_id, a.answers[0]) for a in answers if a.code not in ("ok", "busy")]
    results = [a for a in answers if a.code == "ok"]
    assert sorted((a.client, a.index) for a in results) == [(i, k) for i in range(clients) for k in range(requests)]
    service_total, queue_wait = [], []
    for a in results:
        doc = json.loads(a.answers[0][1])
        assert doc["request_id"] == a.request_id
        t = np.array(doc["transformation"], dtype=np.float64)
        assert doc["success"] is True and np.isfinite(t).all()
        assert rotation_error_deg(t[:3, :3], pair.T_target_source[:3, :3]) <= pair.rot_tol_deg
        assert np.linalg.norm(t[:3, 3] - pair.T_target_source[:3, 3]) <= pair.trans_tol
        service_total.append(doc["service_timings"]["total"])
        queue_wait.append(doc["service_timings"]["queue_wait"])
    return {"round_trip": percentiles([a.seconds for a in results]), "service_total": percentiles(service_total),
            "queue_wait": percentiles(queue_wait), "queries": len(answers), "busy": codes.count("busy")}


@pytest.fixture(scope="module")
def pair() -> Pair:
    return load_pair()


@pytest.fixture(scope="module")
def services(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[int, Served]]:
    """Services of 1 and 2 workers (queue of 8), started side by side."""
    tmp = tmp_path_factory.mktemp("load")
    started = {w: start_serve(tmp, f"load{w}", "--workers", str(w), "--queue-size", str(QUEUE_SIZE))
               for w in (1, 2)}
    try:
        for s in started.values():
            wait_ready(s)
        yield started
    finally:
        for s in started.values():
            end_serve(s)


def _load(services: dict[int, Served], pair: Pair, workers: int, clients: int, requests: int,
          capsys: pytest.CaptureFixture[str]) -> None:
    served = services[workers]
    with served.client() as c:
        before = c.health()
    t0 = time.monotonic()
    answers = run_clients(served.endpoint, served.prefix, pair.source, pair.target, clients, requests)
    wall = time.monotonic() - t0
    figures = check_load(answers, pair, clients, requests)
    with served.client() as c:
        # (a slot counts its request in flight until just after the reply is sent)
        assert wait_for(lambda: c.health()["in_flight"] == 0, 5.0)
        after = c.health()
    sent = after["requests"].get("align", 0) - before["requests"].get("align", 0)
    answered = (after["replies"]["ok"] + after["replies"]["error"]) - (before["replies"]["ok"] + before["replies"]["error"])
    assert sent == figures["queries"] and answered >= sent  # (+ the health query itself)
    assert after["queue_depth"] == 0 and after["in_flight"] == 0
    rss = {pid: s["VmRSS"] // 1024 for pid, s in served.status().items()}
    report(capsys, f"load {pair.name} ({pair.source.shape[0]} + {pair.target.shape[0]} points), {workers} worker(s), "
                   f"{clients} clients x {requests} requests: {figures['queries']} queries, {figures['busy']} busy, "
                   f"wall {wall:.1f} s ({len(answers) / wall:.2f} req/s)\n"
                   f"  round trip    {_fmt(figures['round_trip'])}\n"
                   f"  service total {_fmt(figures['service_total'])}\n"
                   f"  queue wait    {_fmt(figures['queue_wait'])}\n"
                   f"  RSS MB (service, workers...): {rss}")


@pytest.mark.parametrize("workers", [1, 2])
def test_load_every_request_answered_once(services: dict[int, Served], pair: Pair, workers: int,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    _load(services, pair, workers, CI_CLIENTS, CI_REQUESTS, capsys)


@pytest.mark.slow
@pytest.mark.skipif(not SOAK, reason="the soak run: set SCANREG_SOAK=1")
@pytest.mark.parametrize("workers", [1, 2])
def test_load_soak(services: dict[int, Served], pair: Pair, workers: int, capsys: pytest.CaptureFixture[str]) -> None:
    _load(services, pair, workers, SOAK_CLIENTS, SOAK_REQUESTS, capsys)


def test_overload_is_answered_busy_and_the_queue_stays_bounded(services: dict[int, Served], pair: Pair,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    """16 queries at once on 2 workers and a queue of 8: the first 2 run (long deadlines; the
    workers held until the others are answered), the next 8 wait (a deadline of 1.5 s, which
    passes in the queue: ``deadline_exceeded``), the last 6 find the queue full and are answered
    ``busy`` at once. Every query is answered once."""
    served = services[2]
    running, capacity = 2, 2 + QUEUE_SIZE
    flood = capacity + 6
    sess = session(connect=(served.endpoint,), mode="client")
    depth: list[int] = []
    got: dict[int, tuple[list[str], float]] = {}
    stop = threading.Event()

    def watch() -> None:
        with served.client() as c:
            while not stop.is_set():
                with contextlib.suppress(ServiceError):
                    depth.append(c.health(timeout=2.0)["queue_depth"])
                time.sleep(0.05)

    def collect(k: int, handler: Any, sent_at: float) -> None:
        answers, first = [], 0.0
        for r in handler:
            if r.ok is None and r.err.payload.to_bytes() == b"Timeout":
                continue
            answers.append("ok" if r.ok is not None else decode_error(r.err.payload.to_bytes())[0])
            first = first or time.monotonic() - sent_at
        got[k] = (answers, first)

    # the workers held while the others are answered: the first two keep them busy on a machine
    # of any speed (they were to take long: 10 cm voxels, 1 s here, and a fresh clone's run once
    # had a worker take a queued request before the last six arrived, at the default settings)
    payloads = [encode_align_request(pair.source, pair.target, request_id=f"flood-{k}", dtype="<f4",
                                     deadline_ms=60_000 if k < running else 1_500) for k in range(flood)]
    watcher = threading.Thread(target=watch)
    collectors = []
    try:
        watcher.start()
        t0 = time.monotonic()
        with stopped(*worker_pids(served.workers)):
            for k, p in enumerate(payloads):
                th = threading.Thread(target=collect, args=(k, sess.get(f"{served.prefix}/align", payload=p,
                                                                        timeout=90.0), time.monotonic()))
                th.start()
                collectors.append(th)
            assert wait_for(lambda: all(k in got for k in range(running, flood)), 30.0), sorted(got)
        for th in collectors:
            th.join(120.0)
        total = time.monotonic() - t0
    finally:
        stop.set()
        watcher.join(10.0)
        sess.close()
    assert sorted(got) == list(range(flood)) and all(len(a) == 1 for a, _ in got.values()), got  # exactly once
    codes = [got[k][0][0] for k in range(flood)]
    assert codes[:running] == ["ok"] * running, codes
    assert codes[running:capacity] == ["deadline_exceeded"] * (capacity - running), codes
    assert codes[capacity:] == ["busy"] * (flood - capacity), codes
    busy_latency = [got[k][1] for k in range(capacity, flood)]
    expired_latency = [got[k][1] for k in range(running, capacity) if codes[k] == "deadline_exceeded"]
    # at once (0.53 s here, behind the other requests' decoding), not when the queue drains:
    # before the queued ones' deadline of 1.5 s passes
    assert max(busy_latency) < 1.5, busy_latency
    assert all(1.3 < s < 3.0 for s in expired_latency), expired_latency  # at the deadline, while the client waits
    assert depth and max(depth) <= QUEUE_SIZE
    report(capsys, f"overload: {flood} concurrent KITTI queries on 2 workers + queue {QUEUE_SIZE}: "
                   f"{codes.count('ok')} results, {codes.count('deadline_exceeded')} deadline_exceeded in the queue "
                   f"(answered {min(expired_latency, default=0):.2f}-{max(expired_latency, default=0):.2f} s after "
                   f"asking, deadline 1.5 s), "
                   f"{codes.count('busy')} busy (within {max(busy_latency):.3f} s); all done in {total:.1f} s; "
                   f"queue depth seen: max {max(depth)} in {len(depth)} health polls")


def small_pair(pair: Pair) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """An eighth of the pair's points, registered at 1 m voxels: a request of about 0.3 s."""
    return pair.source[::8], pair.target[::8], {"voxel_size": 1.0}


def _memory(services: dict[int, Served], pair: Pair, requests: int, limit_mb: float,
            capsys: pytest.CaptureFixture[str]) -> None:
    served = services[2]
    src, tgt, cfg = small_pair(pair)
    run_clients(served.endpoint, served.prefix, src, tgt, 2, RSS_WARMUP // 2, config=cfg)
    before = served.status()
    samples = [sum(s["VmRSS"] for s in before.values()) / 1024]
    done = 0
    step = max(10, requests // 10)
    while done < requests:
        n = min(step, requests - done)
        answers = run_clients(served.endpoint, served.prefix, src, tgt, 2, n // 2 + n % 2, config=cfg)
        assert all(len(a.answers) == 1 and a.code == "ok" for a in answers)
        done += len(answers)
        samples.append(sum(s["VmRSS"] for s in served.status().values()) / 1024)
    after = served.status()
    assert set(after) == set(before), "a process of the service came or went"
    growth = {pid: (after[pid]["VmRSS"] - before[pid]["VmRSS"]) / 1024 for pid in before}
    report(capsys, f"memory over {done} small requests after warm-up (2 workers): RSS MB per process before "
                   f"{ {p: round(s['VmRSS'] / 1024, 1) for p, s in before.items()} }, growth "
                   f"{ {p: round(g, 1) for p, g in growth.items()} }, total samples "
                   f"{[round(x, 1) for x in samples]}; threads {before[served.proc.pid]['Threads']} -> "
                   f"{after[served.proc.pid]['Threads']}, fds {before[served.proc.pid]['fds']} -> "
                   f"{after[served.proc.pid]['fds']}")
    assert sum(growth.values()) < limit_mb, growth
    for pid in before:  # no thread or descriptor left behind per request
        assert after[pid]["Threads"] <= before[pid]["Threads"] + 2, (pid, before[pid], after[pid])
        assert after[pid]["fds"] <= before[pid]["fds"] + 4, (pid, before[pid], after[pid])


def test_memory_is_flat_after_warm_up(services: dict[int, Served], pair: Pair,
                                      capsys: pytest.CaptureFixture[str]) -> None:
    _memory(services, pair, CI_RSS_REQUESTS, CI_RSS_LIMIT_MB, capsys)


@pytest.mark.slow
@pytest.mark.skipif(not SOAK, reason="the soak run: set SCANREG_SOAK=1")
def test_memory_soak(services: dict[int, Served], pair: Pair, capsys: pytest.CaptureFixture[str]) -> None:
    _memory(services, pair, SOAK_RSS_REQUESTS, SOAK_RSS_LIMIT_MB, capsys)
