"""The service for real: a RegistrationService with two worker processes on a free loopback
port, reached through the client and through raw zenoh queries."""

from __future__ import annotations

import gc
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import registration
from registration import RegistrationConfig, register
from service.client import RegistrationClient
from registration.errors import InvalidInputError
from service.errors import NoServiceError, ProtocolError, ServiceTimeoutError, UnknownMapError
from service.protocol import decode_error, decode_reply, encode_align_request, encode_map_put

from .conftest import assert_pose_close
from .test_service_protocol import MALFORMED
from .test_service_support import (
    endpoint,
    free_port,
    kitti_frames,
    pointcloud2,
    replies,
    running_service,
    session,
    synthetic_pair,
    wait_for,
)


ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def service() -> Iterator[Any]:
    with running_service(workers=2, queue_size=8, map_cache_size=4, prefix="srvtest") as svc:
        yield svc


@pytest.fixture(scope="module")
def client(service: Any) -> Iterator[RegistrationClient]:
    with RegistrationClient(service.endpoint, "srvtest", timeout=60.0) as c:
        yield c


def test_align_round_trip_matches_local_register(client: RegistrationClient) -> None:
    src, tgt, t_true = synthetic_pair()
    local = register(src, tgt, RegistrationConfig())
    remote = client.register(src, tgt, request_id="round-trip-1")
    assert remote.success and local.success
    np.testing.assert_allclose(remote.transformation, local.transformation, atol=1e-9)
    assert remote.fitness == pytest.approx(local.fitness, abs=1e-9)
    assert (remote.num_inliers, remote.num_correspondences) == (local.num_inliers, local.num_correspondences)
    np.testing.assert_allclose(remote.information, local.information, rtol=1e-9, atol=1e-6)
    assert_pose_close(remote.transformation, t_true, 1.0, 0.1)
    assert set(remote.timings) == set(local.timings)
    service = remote.diagnostics["service"]
    assert service["request_id"] == "round-trip-1" and service["worker"].startswith(client.health()["instance"] + "-")
    for k in ("queue_wait", "decode", "compute", "transfer", "total", "round_trip"):
        assert service[k] >= 0.0
    assert service["round_trip"] >= service["total"] >= service["compute"]
    assert remote.diagnostics["voxel_size"] == pytest.approx(local.diagnostics["voxel_size"])


def test_pointcloud2_requests(client: RegistrationClient) -> None:
    src, tgt, t_true = synthetic_pair()
    res = client.register(pointcloud2(src, stamp_ns=5, layout="padded"), pointcloud2(tgt, layout="padded"))
    local = register(src.astype(np.float32).astype(np.float64), tgt.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(res.transformation, local.transformation, atol=1e-9)
    assert res.success
    mixed = client.register(pointcloud2(src, layout="xyz64"), tgt)  # a CDR source, an array target
    assert_pose_close(mixed.transformation, t_true, 1.0, 0.1)


def test_map_put_and_reuse(client: RegistrationClient) -> None:
    src, tgt, t_true = synthetic_pair()
    voxel = 0.6
    stored = client.put_map("site-a", tgt, voxel_size=voxel)
    assert stored["map_id"] == "site-a" and stored["num_points"] == tgt.shape[0]
    assert stored["voxel_size"] == voxel and stored["timings"]["features"] > 0 and stored["prepared_bytes"] > 0
    inline = [client.register(src, tgt, config=RegistrationConfig(voxel_size=voxel)) for _ in range(2)]
    cached = [client.register(src, target_map="site-a") for _ in range(2)]  # two workers: both get it
    for res in cached:
        assert res.success and res.timings["target_prepare"] == 0.0
        assert res.diagnostics["target_map"]["cached"] is True
        assert res.diagnostics["target_map"]["version"] == stored["version"]
        np.testing.assert_allclose(res.transformation, inline[0].transformation, atol=1e-9)
    assert_pose_close(cached[0].transformation, t_true, 1.0, 0.1)

    def target_work(r: Any) -> float:
        return float(r.timings["preprocess"] + r.timings["features"])

    saved = sum(map(target_work, inline)) - sum(map(target_work, cached))
    print(f"map reuse: preprocess+features {sum(map(target_work, inline)) / 2:.3f} s inline, "
          f"{sum(map(target_work, cached)) / 2:.3f} s with the cached map; totals "
          f"{np.mean([r.timings['total'] for r in inline]):.3f} / {np.mean([r.timings['total'] for r in cached]):.3f} s")
    assert saved > 0
    other = client.register(src, target_map="site-a", config=RegistrationConfig(voxel_size=0.8))
    assert other.timings["target_prepare"] > 0 and other.diagnostics["target_map"]["cached"] is False
    assert other.diagnostics["voxel_size"] == 0.8


def test_map_info_delete_and_unknown(client: RegistrationClient) -> None:
    src, tgt, _ = synthetic_pair()
    first = client.put_map("to-delete", tgt[:5000])
    again = client.put_map("to-delete", tgt[:6000])
    assert again["version"] > first["version"]
    info = client.map_info("to-delete")
    assert info["num_points"] == 6000 and info["version"] == again["version"]
    assert client.delete_map("to-delete") is True
    assert client.delete_map("to-delete") is False
    with pytest.raises(UnknownMapError, match="map 'to-delete' is not in the cache") as exc:
        client.register(src, target_map="to-delete")
    assert exc.value.code == "unknown_map"
    with pytest.raises(UnknownMapError):
        client.map_info("never-there")


def test_maps_by_put_and_delete_samples(service: Any, client: RegistrationClient) -> None:
    _, tgt, _ = synthetic_pair()
    key = "srvtest/maps/published"
    client.session.put(key, encode_map_put(tgt[:4000], config={"voxel_size": 1.0}))

    def stored() -> bool:
        try:
            return client.map_info("published")["num_points"] == 4000
        except UnknownMapError:
            return False

    assert wait_for(stored, 20.0)
    client.session.delete(key)
    assert wait_for(lambda: "published" not in service.maps.ids(), 10.0)


def test_health(client: RegistrationClient, service: Any) -> None:
    client.register(*synthetic_pair()[:2])
    # (a slot counts its request in flight until just after the reply is sent)
    assert wait_for(lambda: client.health()["in_flight"] == 0, 5.0)
    h = client.health()
    assert h["version"] == registration.__version__ and h["protocol"] == 1 and h["kind"] == "health"
    assert h["instance"] == service.instance and h["state"] == "serving"
    assert h["workers"] == 2 and h["workers_alive"] == 2 and h["worker_ids"] == service.worker_ids
    assert h["queue_size"] == 8 and h["queue_depth"] == 0 and h["in_flight"] == 0 and h["uptime_s"] > 0
    assert h["requests"]["align"] >= 1 and h["replies"]["ok"] >= 1
    for stage in ("total", "queue_wait", "decode", "compute", "pipeline.features", "pipeline.global"):
        lat = h["latency"][stage]
        assert lat["count"] >= 1 and 0 <= lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
    assert h["keys"]["align"] == "srvtest/align" and h["odometry"] is None
    assert client.health(worker=service.instance)["instance"] == service.instance
    got = replies(client.session, "srvtest/workers/*/health", None, 5.0)  # a wildcard query
    assert len(got) == 1 and got[0][0] and decode_reply(got[0][1], "health")["instance"] == service.instance


def test_liveliness_tokens(client: RegistrationClient, service: Any) -> None:
    # a liveliness query right after a session opens can come back empty: asked until it is not
    assert wait_for(lambda: client.workers() == sorted(service.worker_ids), 5.0), client.workers()
    seen: list[str] = []
    sub = client.session.liveliness().declare_subscriber("srvtest/alive/**", lambda s: seen.append(str(s.key_expr)),
                                                         history=True)
    want = sorted(f"srvtest/alive/{w}" for w in service.worker_ids)
    try:
        # (a token can arrive twice, from the history and live: compared as a set; once, under
        # the full suite's load, the exact count of 2 was not met within 5 s)
        assert wait_for(lambda: sorted(set(seen)) == want, 10.0), seen
    finally:
        sub.undeclare()
    assert sorted(set(seen)) == want


def test_worker_key(client: RegistrationClient, service: Any) -> None:
    src, tgt, t_true = synthetic_pair()
    res = client.register(src, tgt, worker=service.instance)
    assert_pose_close(res.transformation, t_true, 1.0, 0.1)


SERVICE_MALFORMED = [
    ("no payload", None, "bad_request", "needs a payload"),
    ("unknown map", encode_align_request(np.ones((20, 3)), target_map="nowhere"), "unknown_map", "'nowhere'"),
    ("too few points", encode_align_request(np.random.default_rng(0).normal(size=(5, 3)), np.ones((30, 3))),
     "bad_request", "source has 5 usable points, need at least 10"),
]


def test_malformed_requests_over_zenoh_each_answered_once(client: RegistrationClient, service: Any) -> None:
    before = client.health()["errors"]
    cases = [(n, raw, code, pat) for n, raw, code, pat in MALFORMED] + SERVICE_MALFORMED
    for name, raw, code, pattern in cases:
        got = replies(client.session, "srvtest/align", raw, timeout=20.0)
        answers = [r for r in got if r != (False, b"Timeout")]
        assert len(answers) == 1, (name, got)
        ok, payload = answers[0]
        assert not ok, name
        c, message, _ = decode_error(payload)
        assert c == code and pattern in message, (name, c, message)
    after = client.health()["errors"]
    assert after.get("bad_request", 0) - before.get("bad_request", 0) >= len(MALFORMED) - 3
    src, tgt, t_true = synthetic_pair()
    assert_pose_close(client.register(src, tgt).transformation, t_true, 1.0, 0.1)  # still serving


def test_map_key_errors(client: RegistrationClient) -> None:
    for key, code in (("srvtest/maps/a/b", "bad_request"), ("srvtest/maps/x?op=shred", "bad_request"),
                      ("srvtest/maps/absent", "unknown_map")):
        got = [r for r in replies(client.session, key, None, 10.0) if r != (False, b"Timeout")]
        assert len(got) == 1 and not got[0][0], (key, got)
        assert decode_error(got[0][1])[0] == code, key
    got = replies(client.session, "srvtest/maps/bad", b"garbage", 10.0)
    assert decode_error(got[0][1])[0] == "bad_request"


def test_raw_reply_is_json(client: RegistrationClient) -> None:
    src, tgt, _ = synthetic_pair()
    got = replies(client.session, "srvtest/align", encode_align_request(src, tgt, request_id="raw"), 60.0)
    assert len(got) == 1 and got[0][0]
    doc = decode_reply(got[0][1], "align_result")
    assert doc["request_id"] == "raw" and len(doc["transformation"]) == 4 and len(doc["information"]) == 6
    assert {"transformation", "success", "fitness", "inlier_rmse", "num_inliers", "num_correspondences",
            "timings", "service_timings", "diagnostics", "worker"} <= set(doc)


def test_client_errors_without_service(service: Any) -> None:
    with RegistrationClient(service.endpoint, "nobody-here", timeout=5.0) as c:
        t0 = time.monotonic()
        with pytest.raises(NoServiceError, match=f"no scanreg service at {service.endpoint}/nobody-here: "
                                                 f"nothing answers nobody-here/align") as info:
            c.register(np.ones((20, 3)), np.ones((20, 3)))
        assert time.monotonic() - t0 < 2.0 and info.value.code == "no_service"
    dead = endpoint(free_port())
    with pytest.raises(NoServiceError, match=f"no scanreg service at {dead}: cannot connect"):
        RegistrationClient(dead)


def test_client_timeout() -> None:
    port = free_port()
    silent = session(listen=(endpoint(port),))
    held: list[Any] = []
    queryable = silent.declare_queryable("mute/align", held.append)  # answers nothing
    try:
        with RegistrationClient(endpoint(port), "mute") as c:
            t0 = time.monotonic()
            with pytest.raises(ServiceTimeoutError, match="no answer from mute/align at .* within 0.5 s") as info:
                c.register(np.ones((20, 3)), np.ones((20, 3)), timeout=0.5)
            assert 0.45 < time.monotonic() - t0 < 3.0 and info.value.code == "timeout"
    finally:
        for q in held:
            q.drop()
        queryable.undeclare()
        silent.close()


# a client that is never closed: it follows the instances (a liveliness subscriber, a health
# poller) and has asked once; then the process ends. It prints the zenoh shared-memory files it maps.
_UNCLOSED = """
import sys
from service.client import RegistrationClient

client = RegistrationClient(sys.argv[1], sys.argv[2], timeout=20.0)
assert client.wait_for_instances(1, 10.0), "no instance seen"
client.health()
with open("/proc/self/maps") as maps:
    files = {line.split(maxsplit=5)[5].strip() for line in maps if "/dev/shm/" in line and ".zenoh" in line}
print("\\n".join(sorted(files)), flush=True)
"""


def test_a_client_never_closed_lets_its_process_end_and_leaves_no_shared_memory(service: Any) -> None:
    proc = subprocess.Popen([sys.executable, "-c", _UNCLOSED, service.endpoint, "srvtest"], cwd=ROOT,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=30.0)
    except subprocess.TimeoutExpired:  # (it hung at exit: zenoh's callback thread is not a daemon)
        proc.kill()
        out, err = proc.communicate()
    files = [f.strip().removesuffix(" (deleted)") for f in out.splitlines() if f.strip()]
    assert files, f"the client mapped no zenoh shared memory: nothing to check (stderr: {err[-1000:]})"
    left = [f for f in files if Path(f).exists()]
    assert proc.returncode == 0 and not left, (proc.returncode, left, err[-2000:])


def _client_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("scanreg-client")]


def test_a_client_dropped_without_close_closes_its_session(service: Any) -> None:
    before = _client_threads()
    client = RegistrationClient(service.endpoint, "srvtest", timeout=10.0)
    assert client.wait_for_instances(1, 5.0) == [service.instance]
    sess = client.session
    ref = weakref.ref(client)
    del client
    gc.collect()
    assert ref() is None, gc.get_referrers(ref())  # nothing of its own (threads, callbacks) keeps it alive
    assert sess.is_closed()
    assert wait_for(lambda: _client_threads() == before, 5.0), _client_threads()


def test_close_is_idempotent_and_a_closed_client_refuses(service: Any) -> None:
    client = RegistrationClient(service.endpoint, "srvtest", timeout=10.0)
    sess = client.session
    client.close()
    client.close()
    assert sess.is_closed() and client.session is None
    with pytest.raises(NoServiceError, match="the client is closed"):
        client.health()
    ref = weakref.ref(client)
    del client
    gc.collect()  # its finalizer has run already: nothing is closed twice
    assert ref() is None
    borrowed = session(connect=(service.endpoint,), mode="client")
    try:
        with RegistrationClient(service.endpoint, "srvtest", session=borrowed) as c:
            assert c.health()["instance"] == service.instance
        assert not borrowed.is_closed()  # a session it was given is not its to close
    finally:
        borrowed.close()


@pytest.mark.realdata
def test_kitti_round_trip_against_local(client: RegistrationClient) -> None:
    frames = kitti_frames(2)
    if frames is None:
        pytest.skip("KITTI frames not available in ../shared/data")
    src, tgt = frames[1], frames[0]
    register(src, tgt)  # warm this process as the workers are
    local_t, remote_t = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        local = register(src, tgt)
        local_t.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        remote = client.register(src, tgt)
        remote_t.append(time.perf_counter() - t0)
    np.testing.assert_allclose(remote.transformation, local.transformation, atol=1e-9)
    stored = client.put_map("kitti0", tgt)
    cached = []
    for _ in range(3):
        t0 = time.perf_counter()
        client.register(src, target_map="kitti0")
        cached.append(time.perf_counter() - t0)
    print(f"KITTI pair ({src.shape[0]} / {tgt.shape[0]} points): local register {np.median(local_t):.3f} s, "
          f"service round trip {np.median(remote_t):.3f} s (overhead "
          f"{100 * (np.median(remote_t) / np.median(local_t) - 1):+.0f} %), against the cached map "
          f"{np.median(cached):.3f} s (map prepared in {stored['timings']['total']:.3f} s)")
    assert remote.success
    assert np.median(remote_t) < 2.0 * np.median(local_t) + 0.3


@pytest.mark.parametrize(("call", "error", "pattern"), [
    # these raised json's, numpy's or zenoh's ValueError (or TypeError) before
    (lambda c, s: c.register(s, s, init=np.where(np.eye(4) == 1, np.nan, 0.0)), InvalidInputError,
     r"init: 4 non-finite values"),
    (lambda c, s: c.register(s, s, init=[[1, 0], [0, 1, 0]]), ProtocolError, r"init must be a 4x4 matrix of numbers"),
    (lambda c, s: c.register(s, s, init="abc"), ProtocolError, r"init must be a 4x4 matrix of numbers"),
    (lambda c, s: c.register(s, s, init=[[10**400, 0, 0, 0]] * 4), ProtocolError, r"init must be a 4x4 matrix of numbers"),
    (lambda c, s: c.register(s, s, init=[np.eye(4)[0], np.ones(2)]), ProtocolError,
     r"init must be a 4x4 matrix of numbers, got \[array"),
    (lambda c, s: c.register(s, s, timeout=10**400), InvalidInputError,
     r"timeout must be positive and finite, got an integer of 401 digits"),
    (lambda c, s: c.register(s, s, config={"voxel_size": float("nan")}), InvalidInputError,
     r"voxel_size: input should be a finite number"),
    (lambda c, s: c.register(s, s, config={"voxel_size": object()}), InvalidInputError, r"voxel_size: input should be"),
    (lambda c, s: c.register(s, s, config="voxel_size=1"), InvalidInputError,
     r"config must be a RegistrationConfig or a mapping of its fields, got str"),
    (lambda c, s: c.put_map("m1", s, voxel_size=float("inf")), InvalidInputError,
     r"voxel_size: input should be a finite number"),
    (lambda c, s: c.register(s, s, timeout=-1), InvalidInputError,
     r"timeout must be positive and finite, got -1.0"),
    (lambda c, s: c.register(s, s, timeout=float("nan")), InvalidInputError, r"timeout must be positive and finite, got nan"),
    (lambda c, s: c.register(s, s, timeout=float("inf")), InvalidInputError, r"timeout must be positive and finite, got inf"),
    (lambda c, s: c.health(timeout=-1), InvalidInputError, r"timeout must be positive and finite, got -1.0"),
    # '*' reached every instance, each computing the request
    (lambda c, s: c.register(s, s, worker="*"), InvalidInputError, r"worker '\*' must be 1-32 characters"),
    (lambda c, s: c.health(worker="a/b"), InvalidInputError, r"worker 'a/b' must be 1-32 characters"),
])
def test_client_refuses_bad_arguments_with_the_projects_errors(client: RegistrationClient, call: Any,
                                                               error: type[Exception], pattern: str) -> None:
    with pytest.raises(error, match=pattern):
        call(client, np.random.default_rng(0).random((50, 3)))
    assert client.health()["workers_alive"] == 2  # and the service still answers
