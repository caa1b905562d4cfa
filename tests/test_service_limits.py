"""Limits of a one-worker service with a queue of one: busy answers, deadlines in the queue
and during the work (with the stuck worker restarted), size limits, and draining on stop."""

from __future__ import annotations

import functools
import struct
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from registration import RegistrationConfig, synthetic
from service.client import RegistrationClient
from service.errors import DeadlineExceededError, NoServiceError, ShuttingDownError
from service.protocol import HEADER_SIZE, Limits, decode_error, encode_align_request, encode_map_put

from .conftest import assert_pose_close
from .test_service_support import (pending_replies, reads, replies, running_service, stopped, synthetic_pair,
                                    wait_for, wait_idle, wait_working)

PREFIX = "limtest"


@pytest.fixture(scope="module")
def service() -> Iterator[Any]:
    with running_service(workers=1, queue_size=1, kill_after=1.5, prefix=PREFIX, max_payload_bytes=8 * 2**20,
                         max_points=250_000) as svc:
        yield svc


@pytest.fixture(scope="module")
def client(service: Any) -> Iterator[RegistrationClient]:
    with RegistrationClient(service.endpoint, PREFIX, timeout=60.0) as c:
        yield c



def test_busy_when_the_queue_is_full(client: RegistrationClient) -> None:
    src, tgt, _ = synthetic_pair()
    payloads = [encode_align_request(src, tgt, request_id=f"c{k}") for k in range(5)]
    t0 = time.monotonic()
    handlers = [client.session.get(f"{PREFIX}/align", payload=p, timeout=30.0) for p in payloads]
    answers = [pending_replies(h) for h in handlers]
    assert all(len(a) == 1 for a in answers), answers  # every request answered exactly once
    oks = [a[0] for a in answers if a[0][0]]
    busy = [decode_error(a[0][1]) for a in answers if not a[0][0]]
    assert len(oks) == 2 and len(busy) == 3, (len(oks), busy)  # one running, one queued, three refused
    assert all(code == "busy" and "queue is full" in msg for code, msg, _ in busy)
    assert time.monotonic() - t0 < 30.0
    assert client.health()["busy"] >= 3


def test_deadline_passes_in_the_queue(client: RegistrationClient, service: Any) -> None:
    src, tgt, _ = synthetic_pair()
    # the last test's request must be gone first, or it passes for the slow one below (a CI run's
    # did: the next request, sent on the instance's key, reached the worker before the slow one)
    assert wait_idle(service.health)
    # the worker held, the first request stays in flight while the second waits (it was to keep
    # the worker busy by taking long: 0.45 s by default on CI, and 0.47 s at 20 cm voxels here,
    # which a faster machine can finish first)
    with stopped(service._slots[0].pid):
        slow = client.session.get(f"{PREFIX}/align", timeout=30.0, payload=encode_align_request(src, tgt))
        assert wait_for(lambda: service.health()["in_flight"] == 1, 5.0)
        t0 = time.monotonic()
        # deadline 0.9 s; the answer comes at 0.85 s (MIN_RUN before it), before zenoh gives up at
        # 1 s (a timeout of 0.5 s left 50 ms for the answer's way back)
        with pytest.raises(DeadlineExceededError, match=r"deadline of 0\.9\d+ s passed while the request "
                                                         r"waited") as info:
            client.register(src, tgt, timeout=1.0)
        waited = time.monotonic() - t0
    assert info.value.code == "deadline_exceeded" and 0.75 < waited < 1.0  # before the client gave up
    first = pending_replies(slow)
    assert len(first) == 1 and first[0][0]  # the running request is not disturbed


def test_deadline_passes_during_the_work_and_the_stuck_worker_is_restarted(client: RegistrationClient,
                                                                           service: Any) -> None:
    scene = synthetic.ground_scene(150_000, seed=5).data
    restarts = client.health()["worker_restarts"]
    t0 = time.monotonic()
    with pytest.raises(DeadlineExceededError, match=r"no result within the deadline of 1\.3\d+ s"):
        # 5 cm voxels on an 80 m scene: features for ~150k points take seconds (13 s here); the
        # answer at the deadline, 1.35 s, comes before zenoh gives up at 1.5 s (a timeout of 0.75 s
        # left 75 ms for it, and the 7 MB request's way there)
        client.register(scene, scene + [1.0, 0.0, 0.0], config=RegistrationConfig(voxel_size=0.05),
                        timeout=1.5)
    assert time.monotonic() - t0 < 3.0  # at the deadline, not when the work ends (13 s)
    assert wait_for(lambda: client.health()["worker_restarts"] == restarts + 1, 10.0)
    assert wait_for(lambda: client.health()["workers_alive"] == 1, 30.0)
    src, tgt, t_true = synthetic_pair()
    assert_pose_close(client.register(src, tgt).transformation, t_true, 1.0, 0.1)
    # the token is back: declared before the worker served that request, seen by the client's
    # liveliness query once it has travelled (it once failed, read at once, in a fresh clone's run)
    assert wait_for(lambda: client.workers() == sorted(service.worker_ids), 10.0), client.workers()


def test_a_worker_that_dies_is_answered_internal_and_restarted(client: RegistrationClient, service: Any) -> None:
    import os
    import signal

    src, tgt, t_true = synthetic_pair()
    restarts = client.health()["worker_restarts"]
    assert wait_idle(service.health)  # the last test's request does not pass for this one
    # killed once it has begun to read the request (wait_working), 5-10 ms into a registration of
    # 0.47 s here (20 cm voxels); a kill 0.2 s after the request was taken came after the answer
    # once, at the default settings
    pid = service._slots[0].pid
    since = reads(pid)
    pending = client.session.get(f"{PREFIX}/align", timeout=30.0,
                                 payload=encode_align_request(src, tgt, config=RegistrationConfig(voxel_size=0.2)))
    assert wait_for(lambda: service.health()["in_flight"] == 1, 5.0)
    assert wait_working(pid, since)
    os.kill(pid, signal.SIGKILL)
    answers = pending_replies(pending)
    assert len(answers) == 1 and not answers[0][0]
    code, msg, _ = decode_error(answers[0][1])
    assert code == "internal" and "died (exit code -9) while working on the request" in msg
    assert wait_for(lambda: client.health()["worker_restarts"] == restarts + 1, 10.0)
    assert wait_for(lambda: client.health()["workers_alive"] == 1, 30.0)
    assert_pose_close(client.register(src, tgt).transformation, t_true, 1.0, 0.1)


def test_size_limits(client: RegistrationClient) -> None:
    rng = np.random.default_rng(1)
    many = rng.normal(size=(300_000, 3))
    got = replies(client.session, f"{PREFIX}/align", encode_align_request(many, target_map="x", dtype="<f4"))
    code, msg, _ = decode_error(got[0][1])
    assert code == "too_large" and "300000 points exceed the limit of 250000 points" in msg
    huge = encode_align_request(rng.normal(size=(240_000, 3)), rng.normal(size=(240_000, 3)),
                                request_id="huge-1")  # 11.5 MB
    got = replies(client.session, f"{PREFIX}/align", huge)
    code, msg, rid = decode_error(got[0][1])
    assert code == "too_large" and f"payload of {len(huge)} bytes exceeds the limit of 8388608 bytes" in msg
    assert rid == "huge-1"  # read from the header and metadata, the scans left unread
    big_map = encode_map_put(rng.normal(size=(400_000, 3)), map_id="big", request_id="put-1")  # 9.6 MB
    got = replies(client.session, f"{PREFIX}/maps/big", big_map)
    assert [decode_error(raw)[::2] for ok, raw in got if not ok] == [("too_large", "put-1")], got
    garbage = b"\xff" * (9 * 2**20)  # no header to read an id from: refused all the same, without one
    got = replies(client.session, f"{PREFIX}/align", garbage)
    code, msg, rid = decode_error(got[0][1])
    assert code == "too_large" and f"payload of {len(garbage)} bytes exceeds" in msg and rid is None


def test_the_request_id_of_a_refused_payload_is_read_from_its_head_alone() -> None:
    import tracemalloc

    import zenoh

    from service.protocol import peek_request_id
    from service.server import _payload_head

    raw = encode_align_request(np.ones((1_000_000, 3)), target_map="m", request_id="head-1")  # 24 MB
    payload = zenoh.ZBytes(raw)
    end = HEADER_SIZE + struct.unpack_from("<I", raw, 8)[0]
    tracemalloc.start()
    try:
        head = _payload_head(payload, end)
        rid = peek_request_id(functools.partial(_payload_head, payload), len(payload),
                              Limits(max_payload_bytes=2**20))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert head == raw[:end] and rid == "head-1"
    assert peak < 2**20, f"{peak} bytes allocated to read a {end}-byte head of a {len(raw)}-byte payload"
    assert _payload_head(payload, len(raw) + 1) is None  # past its end: nothing, not an error


def test_stop_drains_in_flight_and_refuses_new_requests() -> None:
    src, tgt, t_true = synthetic_pair()
    with running_service(workers=1, queue_size=2, prefix="draintest") as svc, \
            RegistrationClient(svc.endpoint, "draintest", timeout=30.0) as c:
        c.register(src[:2000], tgt[:2000])  # warm
        # (the slot counts a request in flight until just after its reply is sent: without this
        # wait the warm-up's could pass for the next one, and the drain end before it came)
        assert wait_for(lambda: svc.health()["in_flight"] == 0, 5.0)
        results: dict[str, Any] = {}

        def in_flight() -> None:
            results["first"] = c.register(src, tgt)

        th = threading.Thread(target=in_flight)
        stopper = threading.Thread(target=svc.stop, kwargs={"drain": True, "timeout": 20.0})
        with stopped(svc._slots[0].pid):  # the first request stays in flight while the drain goes on
            th.start()
            assert wait_for(lambda: svc.health()["in_flight"] == 1, 5.0)
            stopper.start()
            assert wait_for(lambda: svc.health()["state"] == "draining", 5.0)
            with pytest.raises(ShuttingDownError, match="the service is stopping") as info:
                c.register(src, tgt, request_id="late-1")
            assert info.value.request_id == "late-1"
            got = replies(c.session, "draintest/maps/late", encode_map_put(tgt[:100], request_id="late-map"),
                          10.0)
            refused = [decode_error(raw)[::2] for ok, raw in got if not ok]
            assert refused == [("shutting_down", "late-map")], got
        th.join(30.0)
        stopper.join(30.0)
        assert_pose_close(results["first"].transformation, t_true, 1.0, 0.1)  # answered, not dropped
        with pytest.raises(NoServiceError):
            c.register(src, tgt, timeout=2.0)
