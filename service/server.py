"""The registration service: zenoh queryables in front of a bounded pool of worker processes.

Keys (``<prefix>`` is :attr:`ServiceConfig.prefix`, ``<instance>`` this service's id)::

    <prefix>/align                         align request -> align_result | error
    <prefix>/workers/<instance>/align      the same, for this service only
    <prefix>/health                        (no payload) -> health
    <prefix>/workers/<instance>/health     the same, for this service only
    <prefix>/maps/<id>                     put_map request -> map_stored; no payload -> map_info;
                                           parameter op=delete -> map_deleted
                                           (also a subscriber: put = store, delete = drop)
    <prefix>/alive/<instance>-<k>          liveliness token of worker k while it is up
    <prefix>/odometry/<name>/pose          odometry poses (with --odometry, see service.odometry)

Threads of the service's own (never zenoh's callback thread) receive queries from channel
handlers, decode and check them, and answer malformed or oversized ones at once. A valid
request joins a queue of at most ``queue_size`` waiting requests (``busy`` when full). One
manager thread per worker takes requests from the queue, answers ``deadline_exceeded`` for
those whose deadline passed while they waited, hands the others to its worker process with a
time budget derived from the deadline, and replies with the worker's answer, or with
``deadline_exceeded`` when the deadline passes first (a worker that is still busy
``kill_after`` seconds later is restarted; one that dies is restarted, its request answered
``internal``). Every query is answered exactly once (:class:`_Reply`).

Target maps are stored in the service (:class:`MapStore`, least recently used dropped first)
with their prepared target (downsampled clouds, normals, features, computed once by the
worker that took the put); a worker gets a map installed the first time it needs it.

:meth:`RegistrationService.stop` drains: new requests are answered ``shutting_down``, the
queued and running ones are finished, then workers, tokens and the session are closed.
"""

from __future__ import annotations

import functools
import itertools
import logging
import multiprocessing as mp
import secrets
import struct
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any, Self

import numpy as np
from numpy.typing import NDArray

from registration.pipeline import RegistrationConfig

from .config import ServiceConfig, open_session, security_entries, zenoh_config
from .errors import ProtocolError, ServiceError
from .handover import Block
from .prepared import PreparedTarget
from .protocol import (
    AlignRequest,
    MapPutRequest,
    check_map_id,
    decode_request,
    encode_error,
    encode_reply,
    peek_request_id,
)
from .stats import ServiceStats

__all__ = ["GLOBAL_SHARE", "MIN_RUN", "REPLY_MARGIN", "SESSION_DEFAULTS", "MapEntry", "MapStore",
           "RegistrationService"]

log = logging.getLogger(__name__)

REPLY_MARGIN = 0.05
"""Seconds of a request's deadline kept for sending the answer."""
GLOBAL_SHARE = 0.5
"""Share of the time left at dispatch that the global stage (RANSAC) may use, split over the
configuration's scales; the rest is for features, matching and ICP."""
RECOVERY_SHARE = 0.8
"""Share of the time left at dispatch after which the recovery search of a registration that
validated nowhere (``RecoveryConfig.deadline``) refines no more poses; the rest is for the
refinement under way and the answer."""
MIN_RUN = 0.05
"""A request with less time left than this when a worker takes it is answered ``deadline_exceeded``."""

_JSON = "application/json"

SESSION_DEFAULTS: dict[str, Any] = {"transport/shared_memory/enabled": False}
"""zenoh entries the service's session gets before its configured ones. Shared memory is off:
with it, zenoh 1.10 moves every large query of a client on this machine through a 16 MiB pool
of that client's, which the service maps and never unmaps, even after the client has gone
(eclipse-zenoh/zenoh#2787, #1700): 16 MiB and a file descriptor per client session. Loopback
TCP costs a few milliseconds per megabyte instead."""


def _payload_head(payload: Any, size: int) -> bytes | None:
    """The first ``size`` bytes of a zenoh payload (``ZBytes``) without a copy of the rest, or
    None when it is shorter (or zenoh refuses). ``ZBytes`` has no slicing in Python; zenoh's
    own deserializer reads it in place, and its fixed-width unsigned integers are their
    little-endian bytes and nothing more (the zenoh serialization format), so reading
    ``size // 8`` UInt64 and ``size % 8`` UInt8 values reads exactly those bytes."""
    try:
        from zenoh import ext
    except ImportError:  # a zenoh built without its ext module
        return None
    words, rest = divmod(size, 8)
    fields: Any = tuple[(ext.UInt64,) * words + (ext.UInt8,) * rest]  # type: ignore[misc]
    try:
        values: tuple[int, ...] = ext.z_deserialize(fields, payload)
    except Exception as exc:  # ZDeserializeError: fewer bytes than that
        log.debug("the first %d bytes of a payload of %d could not be read: %s", size, len(payload), exc)
        return None
    return struct.pack(f"<{words}Q{rest}B", *values)


# ---------------------------------------------------------------------------------------------
# maps


@dataclass(eq=False)
class MapEntry:
    """A stored map: (M, 3) ``points`` in the map frame, the ``voxel_size`` requests use by
    default, the configuration it was prepared with and its prepared target."""

    map_id: str
    version: int
    points: NDArray[np.float64]
    voxel_size: float
    config: RegistrationConfig
    prepared: PreparedTarget | None
    stored_at: float = field(default_factory=time.time)

    def info(self) -> dict[str, Any]:
        return {"map_id": self.map_id, "version": self.version, "num_points": int(self.points.shape[0]),
                "voxel_size": self.voxel_size, "stored_at": self.stored_at,
                "prepared_bytes": self.prepared.nbytes if self.prepared is not None else 0}


class MapStore:
    """Thread-safe least-recently-used store of at most ``capacity`` maps by id."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._lock = threading.Lock()
        self._maps: OrderedDict[str, MapEntry] = OrderedDict()

    def get(self, map_id: str) -> MapEntry | None:
        """The entry (marked as just used) or None."""
        with self._lock:
            e = self._maps.get(map_id)
            if e is not None:
                self._maps.move_to_end(map_id)
            return e

    def peek(self, map_id: str) -> MapEntry | None:
        with self._lock:
            return self._maps.get(map_id)

    def put(self, entry: MapEntry) -> list[str]:
        """Store ``entry`` unless a newer version of its id is there; the ids evicted."""
        with self._lock:
            old = self._maps.get(entry.map_id)
            if old is not None and old.version > entry.version:
                return []
            self._maps[entry.map_id] = entry
            self._maps.move_to_end(entry.map_id)
            evicted = []
            while len(self._maps) > self.capacity:
                mid, _ = self._maps.popitem(last=False)
                evicted.append(mid)
            return evicted

    def delete(self, map_id: str) -> bool:
        with self._lock:
            return self._maps.pop(map_id, None) is not None

    def keys(self) -> set[tuple[str, int]]:
        """(id, version) of every stored map."""
        with self._lock:
            return {(e.map_id, e.version) for e in self._maps.values()}

    def ids(self) -> list[str]:
        with self._lock:
            return list(self._maps)


# ---------------------------------------------------------------------------------------------
# replies and jobs


class _Reply:
    """The one answer a query gets: :meth:`ok` or :meth:`error`, whichever comes first; later
    calls are ignored (and logged). Without a query (a map put by a subscriber) it only logs."""

    def __init__(self, query: Any, key: str, what: str, stats: ServiceStats, received: float) -> None:
        self.query = query
        self.key = key
        self.what = what
        self.stats = stats
        self.received = received
        self.request_id: str | None = None
        self._lock = threading.Lock()
        self.done = False

    def _claim(self) -> bool:
        with self._lock:
            if self.done:
                return False
            self.done = True
            return True

    def ok(self, kind: str, body: dict[str, Any], summary: str = "") -> bool:
        if not self._claim():
            log.debug("%s %s: a second answer (%s) was dropped", self.what, self.request_id, kind)
            return False
        self.stats.count("replies.ok")
        elapsed = time.monotonic() - self.received
        if self.what != "health":
            log.info("%s id=%s ok %s(%.3f s)", self.what, self.request_id, summary + " " if summary else "", elapsed)
        self._send(encode_reply(kind, {"request_id": self.request_id, **body}), error=False)
        return True

    def error(self, code: str, message: str) -> bool:
        if not self._claim():
            log.debug("%s %s: a second answer (error %s) was dropped", self.what, self.request_id, code)
            return False
        self.stats.count(f"errors.{code}")
        log.info("%s id=%s error %s: %s (%.3f s)", self.what, self.request_id, code, message,
                 time.monotonic() - self.received)
        self._send(encode_error(code, message, self.request_id), error=True)
        return True

    def _send(self, payload: bytes, *, error: bool) -> None:
        if self.query is None:
            return
        try:
            if error:
                self.query.reply_err(payload, encoding=_JSON)
            else:
                self.query.reply(self.key, payload, encoding=_JSON)
        except Exception as exc:  # the session closing under us, a reply key the query refuses
            log.warning("%s id=%s: could not send the reply: %s", self.what, self.request_id, exc)
        finally:
            try:
                self.query.drop()
            except Exception as exc:  # already finalised
                log.debug("%s id=%s: drop: %s", self.what, self.request_id, exc)


@dataclass(eq=False)
class _Job:
    op: str  # "align" | "prepare_map"
    request: AlignRequest | MapPutRequest
    reply: _Reply
    received: float
    deadline: float
    decode_seconds: float
    admitted: float = field(default_factory=time.monotonic)
    map_key: tuple[str, int] | None = None


# ---------------------------------------------------------------------------------------------
# workers


class _WorkerSlot:
    """One worker process, its pipe, its liveliness token and what the service knows of it."""

    def __init__(self, service: RegistrationService, index: int) -> None:
        self.service = service
        self.id = f"{service.instance}-{index}"
        self.process: Any = None
        self.conn: Any = None
        self.token: Any = None
        self.maps: set[tuple[str, int]] = set()
        self.job: _Job | None = None
        self.ready = False
        self.restarts = 0
        self.pid: int | None = None
        self.block = Block(service.config.shared_memory_min_bytes)  # its requests' scans (service.handover)

    def spawn(self) -> None:
        from .worker import worker_main

        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)
        cfg = self.service.config
        self.process = ctx.Process(target=worker_main, name=f"scanreg-worker-{self.id}", daemon=True,
                                   args=(child, self.id, cfg.map_cache_size, logging.getLogger("service").getEffectiveLevel()))
        self.process.start()
        child.close()
        self.conn = parent
        self.maps = set()
        self.ready = False

    def wait_ready(self, timeout: float) -> None:
        if not self.conn.poll(timeout):
            msg = f"worker {self.id} did not start within {timeout:g} s"
            raise ServiceError(msg)
        try:
            hello = self.conn.recv()
        except (EOFError, OSError):
            self.process.join(2.0)
            msg = f"worker {self.id} exited during start-up (exit code {self.process.exitcode})"
            raise ServiceError(msg) from None
        if not hello.get("ready"):
            msg = f"worker {self.id} failed to start: {hello.get('message')}"
            raise ServiceError(msg)
        self.ready = True
        self.pid = hello.get("pid")
        log.info("worker %s ready (pid %s, warm-up %.1f s)", self.id, self.pid, hello.get("warmup_seconds", 0.0))

    def alive(self) -> bool:
        return self.process is not None and self.process.is_alive()

    def stop(self, timeout: float = 5.0) -> None:
        if self.process is None:
            return
        try:
            self.conn.send({"op": "stop"})
        except (BrokenPipeError, OSError):
            pass
        self.process.join(timeout)
        if self.process.is_alive():
            log.warning("worker %s did not stop within %.0f s: terminating it", self.id, timeout)
            self.process.terminate()
            self.process.join(2.0)
            if self.process.is_alive():
                self.process.kill()
                self.process.join(2.0)
        self.conn.close()
        self.ready = False

    def kill(self) -> None:
        if self.process is not None and self.process.is_alive():
            self.process.kill()
            self.process.join(5.0)
        if self.conn is not None:
            self.conn.close()
        self.ready = False


# ---------------------------------------------------------------------------------------------
# the service


class RegistrationService:
    """The zenoh registration service (see the module docstring for keys and behaviour).

    ``config`` as loaded by :func:`service.config.load_service_config`; ``session`` an open zenoh
    session to serve on instead of one opened from the configuration (it is not closed by
    :meth:`stop`). Use as a context manager, or :meth:`start` and :meth:`stop`.
    """

    def __init__(self, config: ServiceConfig | None = None, *, session: Any = None) -> None:
        self.config = config if config is not None else ServiceConfig()
        self.instance = self.config.instance or secrets.token_hex(4)
        self.prefix = self.config.prefix
        self.stats = ServiceStats()
        self.maps = MapStore(self.config.map_cache_size)
        self._session = session
        self._own_session = session is None
        self._cond = threading.Condition()
        self._pending: deque[_Job] = deque()
        self._idle = 0
        self._draining = False
        self._stopping = False
        self._started_at: float | None = None
        self._slots = [_WorkerSlot(self, k) for k in range(self.config.workers)]
        self._entities: list[Any] = []
        self._threads: list[threading.Thread] = []
        self._versions = itertools.count(1)
        self._jobs = itertools.count(1)
        self._stop_requested = threading.Event()
        self._reaper_wake = threading.Event()
        self.odometry: Any = None
        self.keys = {
            "align": f"{self.prefix}/align",
            "health": f"{self.prefix}/health",
            "maps": f"{self.prefix}/maps/**",
            "worker_align": f"{self.prefix}/workers/{self.instance}/align",
            "worker_health": f"{self.prefix}/workers/{self.instance}/health",
            "alive": f"{self.prefix}/alive/{self.instance}-$*",
        }

    # -- life cycle -----------------------------------------------------------------------

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def session(self) -> Any:
        return self._session

    @property
    def worker_ids(self) -> list[str]:
        return [s.id for s in self._slots]

    def start(self) -> None:
        """Start the workers, open the session, declare the keys; returns once every worker
        is ready. Raises :class:`ServiceError` (e.g. a listen port that is taken)."""
        cfg = self.config
        t0 = time.monotonic()
        if self._session is None:  # bad TLS or authentication files fail before any worker starts
            listen = cfg.listen if cfg.mode != "client" else ()
            secure = security_entries(cfg.tls, cfg.auth, listen=listen, connect=cfg.connect)
            extra = {**SESSION_DEFAULTS, **secure, **cfg.zenoh}
        for slot in self._slots:
            slot.spawn()
        try:
            if self._session is None:
                # clients are authenticated by a user/password dictionary or by mutual TLS
                secured = cfg.auth.dictionary_file is not None or cfg.tls.enable_mtls
                doc = zenoh_config(cfg.mode, cfg.listen, cfg.connect, multicast=cfg.scouting.multicast,
                                   gossip=cfg.scouting.gossip, secured=secured)
                self._session = open_session(doc, extra)
            for slot in self._slots:
                slot.wait_ready(max(1.0, cfg.worker_start_timeout - (time.monotonic() - t0)))
            self._declare()
            if cfg.odometry.key is not None:
                from .odometry import OdometryRunner

                self.odometry = OdometryRunner(self._session, cfg.odometry, self.prefix, cfg.limits)
                self.odometry.start()
        except BaseException:
            self._teardown()
            raise
        self._started_at = time.monotonic()
        log.info("scanreg service %s serving on %s (mode %s, prefix %s) with %d worker(s), queue %d",
                 self.instance, ", ".join(cfg.listen) if cfg.mode != "client" else ", ".join(cfg.connect),
                 cfg.mode, self.prefix, cfg.workers, cfg.queue_size)

    def _declare(self) -> None:
        s = self._session
        for slot in self._slots:
            slot.token = s.liveliness().declare_token(f"{self.prefix}/alive/{slot.id}")
        for slot in self._slots:
            self._thread(f"manager-{slot.id}", self._manage, slot)
        self._thread("reaper", self._reap)
        for key, fn in ((self.keys["align"], self._on_align), (self.keys["worker_align"], self._on_align),
                        (self.keys["health"], self._on_health), (self.keys["worker_health"], self._on_health),
                        (self.keys["maps"], self._on_map)):
            q = s.declare_queryable(key, complete=key != self.keys["maps"])
            self._entities.append(q)
            self._thread(f"recv-{key}", self._receive, q, fn)
        sub = s.declare_subscriber(self.keys["maps"])
        self._entities.append(sub)
        self._thread("recv-map-samples", self._receive_samples, sub)

    def _thread(self, name: str, fn: Any, *args: Any) -> None:
        th = threading.Thread(target=fn, args=args, name=f"scanreg-{name}", daemon=True)
        th.start()
        self._threads.append(th)

    def request_stop(self) -> None:
        """Ask :meth:`wait` to return (safe from a signal handler)."""
        self._stop_requested.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until :meth:`request_stop`; True if it was requested."""
        return self._stop_requested.wait(timeout)

    def stop(self, *, drain: bool = True, timeout: float = 30.0) -> None:
        """Stop serving. With ``drain``, new requests are answered ``shutting_down`` while the
        queued and running ones finish (for at most ``timeout`` seconds); without, queued
        requests are answered ``shutting_down`` and the workers stopped at once."""
        if self._stopping:
            return
        self._draining = True
        if drain:
            with self._cond:
                self._cond.wait_for(lambda: not self._pending and all(s.job is None for s in self._slots), timeout)
        with self._cond:
            leftover = list(self._pending)
            self._pending.clear()
            self._stopping = True
            self._cond.notify_all()
        for job in leftover:
            job.reply.error("shutting_down", "the service is stopping")
        self._teardown()
        if self._started_at is not None:  # not after a start that failed
            log.info("scanreg service %s stopped", self.instance)

    def _teardown(self) -> None:
        self._stopping = True
        with self._cond:
            self._cond.notify_all()
        self._reaper_wake.set()
        if self.odometry is not None:
            self.odometry.stop()
        for ent in self._entities:
            try:
                ent.undeclare()
            except Exception as exc:
                log.debug("undeclare: %s", exc)
        self._entities.clear()
        for slot in self._slots:
            slot.stop()
        for slot in self._slots:
            if slot.token is not None:
                try:
                    slot.token.undeclare()
                except Exception as exc:
                    log.debug("token undeclare: %s", exc)
                slot.token = None
        for th in self._threads:
            th.join(5.0)
        stuck = any(th.is_alive() for th in self._threads)
        self._threads.clear()
        if not stuck:  # (a manager still writing a block must not have it unmapped: the resource
            for slot in self._slots:  # tracker unlinks what is left when the process ends)
                slot.block.drop()
        if self._own_session and self._session is not None:
            try:
                self._session.close()
            except Exception as exc:
                log.debug("session close: %s", exc)
            self._session = None

    # -- receiving ------------------------------------------------------------------------

    def _receive(self, queryable: Any, fn: Any) -> None:
        import zenoh

        handler = queryable.handler
        while True:
            try:
                query = handler.recv()
            except zenoh.ZError:  # undeclared: the channel is closed
                return
            reply = None
            try:
                reply = fn(query, str(queryable.key_expr))
            except Exception as exc:  # keep serving; the query still gets its one answer
                log.exception("unexpected failure handling a query on %s", queryable.key_expr)
                if reply is None:
                    reply = _Reply(query, str(queryable.key_expr), "query", self.stats, time.monotonic())
                reply.error("internal", f"{type(exc).__name__}: {exc}")

    def _receive_samples(self, subscriber: Any) -> None:
        import zenoh

        handler = subscriber.handler
        while True:
            try:
                sample = handler.recv()
            except zenoh.ZError:
                return
            try:
                self._on_map_sample(sample)
            except Exception:
                log.exception("unexpected failure handling a map sample on %s", sample.key_expr)

    def _new_reply(self, query: Any, key: str, what: str) -> _Reply:
        return _Reply(query, key, what, self.stats, time.monotonic())

    def _deadline_seconds(self, req: AlignRequest) -> float:
        cfg = self.config
        asked = req.deadline_ms / 1000.0 if req.deadline_ms is not None else cfg.default_deadline
        return min(asked, cfg.max_deadline)

    def _on_align(self, query: Any, key: str) -> _Reply:
        # replies go out on the queryable's own key, which intersects whatever the query asked
        t0 = time.monotonic()
        reply = self._new_reply(query, key, "align")
        self.stats.count("requests.align")
        payload = query.payload
        if self._draining:
            self._refuse(reply, payload, "shutting_down", "the service is stopping and takes no new requests")
            return reply
        if payload is None:
            reply.error("bad_request", "an align request needs a payload (see service/PROTOCOL.md)")
            return reply
        if len(payload) > self.config.max_payload_bytes:
            self._refuse(reply, payload, "too_large", f"payload of {len(payload)} bytes exceeds the limit of "
                                                      f"{self.config.max_payload_bytes} bytes")
            return reply
        try:
            req = decode_request(payload.to_bytes(), self.config.limits, expect="align")
        except ProtocolError as exc:
            reply.request_id = exc.request_id
            reply.error(exc.code, str(exc))
            return reply
        assert isinstance(req, AlignRequest)
        reply.request_id = req.request_id
        decode_s = time.monotonic() - t0
        self.stats.observe("decode", decode_s)
        if req.target_map is not None and self.maps.peek(req.target_map) is None:
            known = ", ".join(self.maps.ids()) or "none"
            reply.error("unknown_map", f"map {req.target_map!r} is not in the cache (maps: {known}); put it on "
                                       f"{self.prefix}/maps/{req.target_map} first")
            return reply
        job = _Job("align", req, reply, t0, t0 + self._deadline_seconds(req), decode_s)
        self._admit(job)
        return reply

    def _refuse(self, reply: _Reply, payload: Any, code: str, message: str) -> None:
        """Answer ``code`` to a request before decoding it (the service stopping, a payload over
        the size limit), with its request_id when its header and metadata give it: read from
        them alone (at most :data:`~service.protocol.PEEK_METADATA_BYTES` of metadata, never
        the scans; see :func:`~service.protocol.peek_request_id`), else none."""
        if payload is not None:
            reply.request_id = peek_request_id(functools.partial(_payload_head, payload), len(payload),
                                               self.config.limits)
        reply.error(code, message)

    def _admit(self, job: _Job) -> bool:
        with self._cond:
            waiting = len(self._pending)
            full = waiting >= self.config.queue_size + self._idle
            if not full:
                self._pending.append(job)
                self._cond.notify()
        if not full:
            self._reaper_wake.set()
        if full:
            self.stats.count("busy")
            job.reply.error("busy", f"the queue is full: {waiting} request(s) wait for {len(self._slots)} busy "
                                    f"worker(s) (queue_size {self.config.queue_size})")
            return False
        return True

    def _on_health(self, query: Any, key: str) -> _Reply:
        reply = self._new_reply(query, key, "health")
        self.stats.count("requests.health")
        reply.ok("health", self.health())
        return reply

    def _map_id(self, key: str) -> str:
        base = f"{self.prefix}/maps/"
        mid = key[len(base):] if key.startswith(base) else ""
        try:
            return check_map_id(mid)
        except ProtocolError:
            msg = f"key {key!r} must name one map: {base}<id>, the id 1-64 characters of A-Z a-z 0-9 _ . -"
            raise ProtocolError(msg) from None

    def _on_map(self, query: Any, _queryable_key: str) -> _Reply:
        t0 = time.monotonic()
        key = str(query.key_expr)
        reply = self._new_reply(query, key, "map")
        try:
            map_id = self._map_id(key)
        except ProtocolError as exc:
            self.stats.count("requests.map")
            reply.error(exc.code, str(exc))
            return reply
        op = query.parameters.get("op")
        payload = query.payload
        if op == "delete":
            self.stats.count("requests.delete_map")
            existed = self.maps.delete(map_id)
            reply.ok("map_deleted", {"map_id": map_id, "existed": existed}, f"deleted {map_id}")
            return reply
        if op not in (None, "put", "info"):
            self.stats.count("requests.map")
            reply.error("bad_request", f"unknown map operation op={op!r} (put, info, delete)")
            return reply
        if payload is None or op == "info":
            self.stats.count("requests.map_info")
            entry = self.maps.peek(map_id)
            if entry is None:
                reply.error("unknown_map", f"map {map_id!r} is not in the cache (maps: {', '.join(self.maps.ids()) or 'none'})")
            else:
                reply.ok("map_info", entry.info())
            return reply
        self.stats.count("requests.put_map")
        self._put_map(map_id, payload, reply, t0)
        return reply

    def _put_map(self, map_id: str, payload: Any, reply: _Reply, t0: float) -> None:
        if self._draining:
            self._refuse(reply, payload, "shutting_down", "the service is stopping and takes no new requests")
            return
        if self.config.map_cache_size == 0:
            self._refuse(reply, payload, "bad_request", "the map cache is disabled (map_cache_size 0)")
            return
        if len(payload) > self.config.max_payload_bytes:
            self._refuse(reply, payload, "too_large", f"payload of {len(payload)} bytes exceeds the limit of "
                                                      f"{self.config.max_payload_bytes} bytes")
            return
        try:
            req = decode_request(payload.to_bytes(), self.config.limits, expect="put_map")
        except ProtocolError as exc:
            reply.request_id = exc.request_id
            reply.error(exc.code, str(exc))
            return
        assert isinstance(req, MapPutRequest)
        reply.request_id = req.request_id
        if req.map_id is not None and req.map_id != map_id:
            reply.error("bad_request", f"the message names map {req.map_id!r} but was sent to the key of {map_id!r}")
            return
        decode_s = time.monotonic() - t0
        job = _Job("prepare_map", req, reply, t0, t0 + self.config.max_deadline, decode_s,
                   map_key=(map_id, next(self._versions)))
        self._admit(job)

    def _on_map_sample(self, sample: Any) -> None:
        import zenoh

        key = str(sample.key_expr)
        reply = self._new_reply(None, key, "map sample")
        try:
            map_id = self._map_id(key)
        except ProtocolError as exc:
            reply.error(exc.code, str(exc))
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            self.stats.count("requests.delete_map")
            existed = self.maps.delete(map_id)
            reply.ok("map_deleted", {"map_id": map_id, "existed": existed}, f"deleted {map_id}")
            return
        self.stats.count("requests.put_map")
        self._put_map(map_id, sample.payload, reply, time.monotonic())

    # -- working --------------------------------------------------------------------------

    def _reap(self) -> None:
        """Answer ``deadline_exceeded`` for queued requests at their deadline (not only when a
        worker gets to them), so that the answer comes while the client still waits."""
        while not self._stopping:
            now = time.monotonic()
            with self._cond:
                expired = [j for j in self._pending if j.deadline - now < MIN_RUN]
                for j in expired:
                    self._pending.remove(j)
                nxt = min((j.deadline - MIN_RUN for j in self._pending), default=None)
                if expired:
                    self._cond.notify_all()
            for j in expired:
                self.stats.count("deadline_exceeded")
                j.reply.error("deadline_exceeded", f"the deadline of {j.deadline - j.received:.3f} s passed while "
                                                   f"the request waited {now - j.admitted:.3f} s in the queue")
            if expired:
                continue
            self._reaper_wake.wait(None if nxt is None else max(0.001, nxt - now))
            self._reaper_wake.clear()

    def _manage(self, slot: _WorkerSlot) -> None:
        while True:
            with self._cond:
                self._idle += 1
                try:
                    while not self._pending and not self._stopping:
                        self._cond.wait(1.0)
                        if not self._pending and not self._stopping and not slot.alive():
                            break
                finally:
                    self._idle -= 1
                if self._stopping and not self._pending:
                    return
                job = self._pending.popleft() if self._pending and slot.alive() else None
                if job is not None:
                    slot.job = job
            if job is None:
                self._restart(slot, "it exited")
                continue
            try:
                self._run(slot, job)
            except Exception as exc:
                log.exception("manager of %s failed on a %s request", slot.id, job.op)
                job.reply.error("internal", f"{type(exc).__name__}: {exc}")
            finally:
                with self._cond:
                    slot.job = None
                    self._cond.notify_all()

    def _restart(self, slot: _WorkerSlot, why: str) -> None:
        if self._stopping:
            return
        log.warning("worker %s: %s; restarting it", slot.id, why)
        if slot.token is not None:
            try:
                slot.token.undeclare()
            except Exception as exc:
                log.debug("token undeclare: %s", exc)
            slot.token = None
        slot.kill()
        slot.restarts += 1
        self.stats.count("worker_restarts")
        try:
            slot.spawn()
            slot.wait_ready(self.config.worker_start_timeout)
        except ServiceError as exc:
            log.error("worker %s could not be restarted: %s", slot.id, exc)
            time.sleep(min(30.0, 2.0 ** min(slot.restarts, 5)))
            return
        if self._session is not None and not self._stopping:
            slot.token = self._session.liveliness().declare_token(f"{self.prefix}/alive/{slot.id}")

    def _message(self, slot: _WorkerSlot, job: _Job, remaining: float) -> dict[str, Any] | str:
        stored = self.maps.keys()
        forget = [list(k) for k in slot.maps - stored]
        msg: dict[str, Any] = {"job": next(self._jobs), "forget": forget}
        if job.op == "prepare_map":
            req = job.request
            assert isinstance(req, MapPutRequest) and job.map_key is not None
            msg.update(op="prepare_map", map=list(job.map_key), points=req.points, config=req.config)
            return msg
        req = job.request
        assert isinstance(req, AlignRequest)
        cfg = req.config
        left = remaining - REPLY_MARGIN
        budget = max(0.01, left * GLOBAL_SHARE / len(set(cfg.scales)))
        msg.update(op="align", source=req.source, target=req.target, config=cfg, init=req.init,
                   time_budget=budget, recovery_deadline=max(0.01, left * RECOVERY_SHARE),
                   map=None, install=None)
        if req.target_map is not None:
            entry = self.maps.get(req.target_map)
            if entry is None:
                return f"map {req.target_map!r} was deleted or evicted while the request waited"
            key = (entry.map_id, entry.version)
            msg["map"] = list(key)
            if key not in slot.maps:
                msg["install"] = {"map": list(key), "points": entry.points, "voxel_size": entry.voxel_size,
                                  "prepared": entry.prepared}
        return msg

    def _run(self, slot: _WorkerSlot, job: _Job) -> None:
        now = time.monotonic()
        wait = now - job.admitted
        self.stats.observe("queue_wait", wait)
        remaining = job.deadline - now
        if remaining < MIN_RUN:
            self.stats.count("deadline_exceeded")
            job.reply.error("deadline_exceeded", f"the deadline of {job.deadline - job.received:.3f} s passed while "
                                                 f"the request waited {wait:.3f} s in the queue")
            return
        msg = self._message(slot, job, remaining)
        if isinstance(msg, str):
            job.reply.error("unknown_map", msg)
            return
        t_sent = time.monotonic()
        # the scans go in the slot's shared block (6 MB of KITTI: 6-10 ms less than through the
        # pipe); it is written again only for the slot's next request
        scans = {"source": msg.get("source"), "target": msg.get("target")}
        ref = slot.block.put(scans) if job.op == "align" else None
        if ref is not None:
            msg.update(source=None, target=None, shared=ref)
        out = self._exchange(slot, job, msg)
        if out is not None and out.get("shared_gone"):  # removed under the service: a new block next time
            log.warning("worker %s: shared block %s is gone; this request's scans go through the pipe",
                        slot.id, ref["name"] if ref is not None else None)
            slot.block.drop()
            msg.update(scans, shared=None)
            out = self._exchange(slot, job, msg)
        if out is None:
            return
        if out.get("shared_kept"):  # the worker still maps the block: it is its own from now on
            slot.block.drop()
        slot.maps = {tuple(k) for k in out.get("maps", ())}
        if job.reply.done:  # answered deadline_exceeded already; the late result is dropped
            log.info("%s id=%s: result came %.3f s after the deadline and was dropped", job.op,
                     job.reply.request_id, time.monotonic() - job.deadline)
            return
        if not out.get("ok"):
            job.reply.error(out.get("code", "internal"), out.get("message", "the worker failed"))
            return
        worker_s = float(out.get("worker_seconds", 0.0))
        service = {"queue_wait": wait, "decode": job.decode_seconds, "compute": worker_s,
                   "transfer": max(0.0, time.monotonic() - t_sent - worker_s)}
        if job.op == "prepare_map":
            self._stored(slot, job, out, service)
            return
        body = dict(out["result"])
        service["total"] = time.monotonic() - job.received
        body["service_timings"] = service
        body["worker"] = slot.id
        self.stats.observe_all({k: v for k, v in service.items() if k not in ("queue_wait", "decode")})
        self.stats.observe_all(body.get("timings", {}), "pipeline.")
        job.reply.ok("align_result", body, f"success={body.get('success')} fitness={body.get('fitness', 0.0):.3f}")

    def _exchange(self, slot: _WorkerSlot, job: _Job, msg: dict[str, Any]) -> dict[str, Any] | None:
        """Send ``msg`` to the slot's worker and wait for its answer (see :meth:`_await`); None
        when there is none (its pipe broken, or it died or was killed: the reply is sent and the
        worker restarted)."""
        try:
            slot.conn.send(msg)
        except (BrokenPipeError, OSError, ValueError) as exc:
            job.reply.error("internal", f"worker {slot.id} is gone ({exc})")
            self._restart(slot, "its pipe is broken")
            return None
        return self._await(slot, job)

    def _stored(self, slot: _WorkerSlot, job: _Job, out: dict[str, Any], service: dict[str, float]) -> None:
        req = job.request
        assert isinstance(req, MapPutRequest) and job.map_key is not None
        entry = MapEntry(job.map_key[0], job.map_key[1], req.points, float(out["voxel_size"]), req.config,
                         out.get("prepared"))
        evicted = self.maps.put(entry)
        service["total"] = time.monotonic() - job.received
        body = {**entry.info(), "timings": out.get("timings", {}), "service_timings": service, "evicted": evicted,
                "worker": slot.id}
        self.stats.observe_all({k: v for k, v in service.items() if k not in ("queue_wait", "decode")}, "map.")
        job.reply.ok("map_stored", body, f"{entry.map_id} v{entry.version}, {entry.points.shape[0]} points")

    def _await(self, slot: _WorkerSlot, job: _Job) -> dict[str, Any] | None:
        """The worker's answer, or None when it died or had to be killed (the reply sent)."""
        limit = job.deadline
        while True:
            left = limit - time.monotonic()
            if left <= 0:
                if not job.reply.done:
                    self.stats.count("deadline_exceeded")
                    job.reply.error("deadline_exceeded",
                                    f"no result within the deadline of {job.deadline - job.received:.3f} s "
                                    f"(the worker has been at it {time.monotonic() - job.admitted:.3f} s)")
                    limit = job.deadline + self.config.kill_after
                    continue
                self._restart(slot, f"still busy {self.config.kill_after:g} s after a request's deadline")
                return None
            try:
                if slot.conn.poll(min(left, 0.5)):
                    return dict(slot.conn.recv())
            except (EOFError, OSError):
                pass
            else:
                if slot.alive():
                    continue
            if slot.process is not None:
                slot.process.join(1.0)  # reap it, for its exit code
            code = slot.process.exitcode if slot.process is not None else None
            job.reply.error("shutting_down" if self._stopping else "internal",
                            f"worker {slot.id} died (exit code {code}) while working on the request")
            self._restart(slot, f"it died (exit code {code})")
            return None

    # -- health ---------------------------------------------------------------------------

    def health(self) -> dict[str, Any]:
        """The body of the ``health`` reply (see ``service/PROTOCOL.md``)."""
        from registration import __version__

        counters = self.stats.snapshot()

        def group(prefix: str) -> dict[str, int]:
            return {k[len(prefix):]: v for k, v in sorted(counters.items()) if k.startswith(prefix)}

        with self._cond:
            depth = len(self._pending)
            in_flight = sum(1 for s in self._slots if s.job is not None)
        cfg = self.config
        return {
            "version": __version__,
            "instance": self.instance,
            "state": "draining" if self._draining else "serving",
            "uptime_s": time.monotonic() - self._started_at if self._started_at is not None else 0.0,
            "workers": len(self._slots),
            "workers_alive": sum(1 for s in self._slots if s.alive() and s.ready),
            "worker_ids": self.worker_ids,
            "queue_depth": depth,
            "queue_size": cfg.queue_size,
            "in_flight": in_flight,
            "requests": group("requests."),
            "replies": {"ok": counters.get("replies.ok", 0), "error": sum(group("errors.").values())},
            "errors": group("errors."),
            "busy": counters.get("busy", 0),
            "deadline_exceeded": counters.get("deadline_exceeded", 0),
            "worker_restarts": counters.get("worker_restarts", 0),
            "latency": self.stats.percentiles(),
            "maps": {"count": len(self.maps.ids()), "capacity": cfg.map_cache_size, "ids": self.maps.ids()},
            "limits": {"max_payload_bytes": cfg.max_payload_bytes, "max_points": cfg.max_points,
                       "max_map_points": cfg.max_map_points, "default_deadline_s": cfg.default_deadline,
                       "max_deadline_s": cfg.max_deadline},
            "keys": dict(self.keys),
            "odometry": self.odometry.status() if self.odometry is not None else None,
        }
