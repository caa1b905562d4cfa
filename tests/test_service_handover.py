"""The scans of a request reach the worker in shared memory (service.handover): the block's
round trip, its reuse and growth, a view that outlives its request, a block that is gone, the
worker's answer from a block equal to its answer from the pipe, and a real service using it."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from registration import RegistrationConfig, register
from service.client import RegistrationClient
from service.handover import Block, attached
from service.worker import WorkerMaps, handle

from .conftest import assert_pose_close
from .test_service_support import running_service, synthetic_pair

SHM = Path("/dev/shm")


@pytest.fixture
def block() -> Iterator[Block]:
    b = Block(min_bytes=0)
    yield b
    b.drop()


def _exists(name: str | None) -> bool:
    return name is not None and (SHM / name.lstrip("/")).exists()


def test_block_round_trip_reuse_and_growth(block: Block) -> None:
    rng = np.random.default_rng(0)
    src, tgt = rng.normal(size=(1000, 3)), rng.normal(size=(777, 3)).astype(np.float32)
    ref = block.put({"source": src, "target": tgt, "none": None})
    assert ref is not None and set(ref["arrays"]) == {"source", "target"}
    with attached(ref) as lease:
        assert np.array_equal(lease.arrays["source"], src) and lease.arrays["source"].dtype == np.float64
        assert np.array_equal(lease.arrays["target"], tgt) and lease.arrays["target"].dtype == np.float32
        assert not lease.arrays["source"].flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            lease.arrays["source"][0, 0] = 1.0
    assert not lease.kept and lease.arrays == {}
    first = block.name
    assert _exists(first)
    ref = block.put({"source": src[:10]})  # smaller: the same block, written again
    assert block.name == first
    with attached(ref) as lease:
        assert np.array_equal(lease.arrays["source"], src[:10])
    big = rng.normal(size=(50_000, 3))
    ref = block.put({"source": big})  # larger: a new block, the old one unlinked
    assert block.name != first and not _exists(first) and _exists(block.name)
    with attached(ref) as lease:
        assert np.array_equal(lease.arrays["source"], big)
    name = block.name
    block.drop()
    assert block.name is None and not _exists(name)
    block.drop()  # twice: nothing left to free


def test_small_scans_and_a_disabled_block_use_the_pipe() -> None:
    pts = np.zeros((100, 3))
    small = Block()  # the default threshold: 1 MiB
    assert small.put({"source": pts, "target": pts}) is None and small.name is None
    never = Block(min_bytes=None)
    assert never.put({"source": np.zeros((200_000, 3))}) is None and never.name is None
    ref = small.put({"source": np.zeros((50_000, 3))})  # 1.2 MB
    try:
        assert ref is not None and _exists(small.name)
    finally:
        small.drop()


def test_a_view_that_outlives_its_request_is_reported_and_its_block_given_up(block: Block) -> None:
    pts = np.arange(30.0).reshape(10, 3)
    ref = block.put({"source": pts})
    assert ref is not None
    with attached(ref) as lease:
        kept = lease.arrays["source"][2:]  # a view of a view, still referenced after the with block
    assert lease.kept
    name = block.name
    block.drop()  # what the service does when the worker answers shared_kept
    assert not _exists(name)
    ref = block.put({"source": pts + 100.0})  # the next request: a new block
    assert ref is not None and block.name != name
    np.testing.assert_array_equal(kept, pts[2:])  # the kept view still reads its own request's scan


def test_the_worker_answers_the_same_from_a_block_and_from_the_pipe(block: Block) -> None:
    src, tgt, _ = synthetic_pair(n=8000)
    cfg = RegistrationConfig()
    base = {"op": "align", "config": cfg, "init": None, "time_budget": None, "map": None, "install": None,
            "forget": []}
    piped = handle(WorkerMaps(2), {**base, "source": src, "target": tgt})
    ref = block.put({"source": src, "target": tgt})
    assert ref is not None
    shared = handle(WorkerMaps(2), {**base, "source": None, "target": None, "shared": ref})
    assert piped["ok"] and shared["ok"] and "shared_kept" not in shared
    # The same scans, so the same inliers and the same decision. The pose is the same to 1e-9,
    # not bit for bit: CI once saw the two differ by 1-2 units in the last place (8.9e-16 in a
    # translation of 1.9 m, 1.1e-16 in one rotation entry), as threaded sums in the refinement
    # can from one run to the next (test_pipeline says the same of the recovery search).
    for key in ("num_inliers", "num_correspondences", "success"):
        assert shared["result"][key] == piped["result"][key], key
    np.testing.assert_allclose(shared["result"]["transformation"], piped["result"]["transformation"],
                               rtol=0.0, atol=1e-9)
    block.drop()
    gone = handle(WorkerMaps(2), {**base, "source": None, "target": None, "shared": ref})
    assert not gone["ok"] and gone["code"] == "internal" and "shared block is gone" in gone["message"]


@pytest.mark.skipif(not SHM.is_dir(), reason="no /dev/shm on this machine")
def test_a_service_hands_the_scans_over_in_shared_memory_and_unlinks_them_at_stop() -> None:
    src, tgt, _ = synthetic_pair()
    local = register(src, tgt, RegistrationConfig())
    before = set(os.listdir(SHM))
    with running_service(workers=1, prefix="shmtest", shared_memory_min_bytes=0) as svc:
        with RegistrationClient(svc.endpoint, "shmtest", timeout=60.0) as client:
            remote = client.register(src, tgt)
            again = client.register(src, tgt)
        names: list[Any] = [s.block.name for s in svc._slots]
        assert names[0] is not None and _exists(names[0])
    assert remote.success and local.success
    np.testing.assert_allclose(remote.transformation, local.transformation, atol=1e-9)
    np.testing.assert_allclose(again.transformation, local.transformation, atol=1e-9)
    assert (remote.num_inliers, remote.num_correspondences) == (local.num_inliers, local.num_correspondences)
    assert not _exists(names[0])
    assert set(os.listdir(SHM)) - before == set()


def test_without_room_in_shared_memory_the_scans_use_the_pipe_and_it_is_said_once(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    import service.handover as handover

    monkeypatch.setattr(handover, "_room", lambda nbytes: False)
    b = Block(min_bytes=0)
    pts = np.zeros((1000, 3))
    with caplog.at_level("WARNING", logger="service.handover"):
        assert b.put({"source": pts}) is None and b.put({"source": pts}) is None
    assert b.name is None
    said = [r.getMessage() for r in caplog.records if r.name == "service.handover"]
    assert len(said) == 1 and "scans go through the pipe" in said[0] and "/dev/shm" in said[0]


def test_a_view_in_a_reference_cycle_is_garbage_not_kept(block: Block) -> None:
    ref = block.put({"source": np.arange(30.0).reshape(10, 3)})
    assert ref is not None
    with attached(ref) as lease:
        cycle: list[Any] = [lease.arrays["source"][1:]]
        cycle.append(cycle)
        del cycle  # unreachable, but freed only by the garbage collector
    assert not lease.kept


def test_a_block_that_cannot_be_backed_is_not_left_behind(monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    def full(fd: int, offset: int, size: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    before = set(os.listdir(SHM))
    b = Block(min_bytes=0)
    assert b.put({"source": np.zeros((1000, 3))}) is None and b.name is None
    assert set(os.listdir(SHM)) - before == set()


@pytest.mark.skipif(not SHM.is_dir(), reason="no /dev/shm on this machine")
def test_a_block_removed_under_the_service_is_replaced_and_the_request_answered() -> None:
    src, tgt, t_true = synthetic_pair()
    with running_service(workers=1, prefix="shmgone", shared_memory_min_bytes=0) as svc, \
            RegistrationClient(svc.endpoint, "shmgone", timeout=60.0) as client:
        first = client.register(src, tgt)
        name = svc._slots[0].block.name
        assert _exists(name)
        os.unlink(SHM / name.lstrip("/"))  # a cleaner of /dev/shm, systemd's RemoveIPC
        second = client.register(src, tgt)  # the worker cannot map it: the scans go through the pipe
        assert svc._slots[0].block.name is None
        third = client.register(src, tgt)  # and the next request has a new block
        assert svc._slots[0].block.name not in (None, name) and _exists(svc._slots[0].block.name)
    for res in (first, second, third):
        assert res.success
        np.testing.assert_allclose(res.transformation, first.transformation, atol=1e-9)
    assert_pose_close(first.transformation, t_true, 1.0, 0.1)
