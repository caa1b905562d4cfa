"""A Python client of the scanreg service.

>>> with RegistrationClient("tcp/127.0.0.1:7447") as client:      # doctest: +SKIP
...     result = client.register(source, target, timeout=10.0)
...     result.transformation                                      # 4x4 T_target_source

The client opens its own zenoh session (``client`` mode by default: it connects to the given
endpoints and nowhere else; scouting off) and sends requests in the protocol of
``service/PROTOCOL.md``. Error replies raise :class:`~service.errors.RemoteError` (or its
subclasses :class:`~service.errors.BusyError`, :class:`~service.errors.DeadlineExceededError`,
:class:`~service.errors.UnknownMapError`, :class:`~service.errors.ShuttingDownError`); no
answer within the timeout raises :class:`~service.errors.ServiceTimeoutError`; nothing
answering at all (no queryable on the key, or a dead endpoint) raises
:class:`~service.errors.NoServiceError`. All are :class:`registration.ScanregError`.

**Spreading the work.** Several service instances may serve one prefix (through a zenoh
router, see ``service/DEPLOYMENT.md``); a plain query on ``<prefix>/align`` goes to one of them,
whatever their load. So the client keeps a :class:`ServiceView` of the live instances: their
worker processes from the liveliness tokens ``<prefix>/alive/<instance>-<k>`` (a subscriber with
history), their load from ``health`` replies (polled every ``health_interval`` seconds on
``<prefix>/workers/*/health``) and its own requests in flight to each. :meth:`register` sends to
``<prefix>/workers/<instance>/align`` of the least loaded instance, tries the next one when an
instance answers ``busy`` or ``shutting_down`` (or has gone), within the caller's timeout, and
uses ``<prefix>/align`` while it knows no instance. A request keeps its id over its attempts and
is answered to the caller once: the answer of the attempt that was not refused.
"""

from __future__ import annotations

import logging
import random
import threading
import time
import uuid
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal, Self

import numpy as np

from registration.checks import positive_number
from registration.errors import InvalidInputError
from registration.pipeline import RegistrationConfig, RegistrationResult

from .config import check_instance, check_prefix, open_session, zenoh_config
from .errors import (
    BusyError,
    NoServiceError,
    ProtocolError,
    ServiceError,
    ServiceTimeoutError,
    ShuttingDownError,
    UnknownMapError,
    remote_error,
)
from .protocol import (
    check_map_id,
    decode_error,
    decode_reply,
    encode_align_request,
    encode_map_put,
)

__all__ = ["DEFAULT_ENDPOINT", "InstanceLoad", "RegistrationClient", "ServiceView", "result_from_reply"]

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"

_TIMEOUT_PAYLOAD = b"Timeout"

REFUSED_PAUSE = 0.5
"""Seconds an instance that answered ``busy`` or ``shutting_down`` (or did not answer at all on
its own key) comes after the others in :meth:`ServiceView.pick`."""
MIN_ATTEMPT = 0.05
"""No further attempt is made with less than this many seconds of the caller's timeout left."""


def _deadline_ms(timeout: float) -> float:
    """The deadline to ask for: the timeout less a margin for the answer's way back (10 %,
    at most 0.25 s), so that a ``deadline_exceeded`` answer arrives before zenoh gives up."""
    return max(1.0, (timeout - min(0.25, 0.1 * timeout)) * 1000.0)


def _cloud(points: Any, what: str) -> Any:
    if isinstance(points, (bytes, bytearray, memoryview)):
        return bytes(points)  # a PointCloud2 in CDR, sent as it is
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        msg = f"{what} must be an (N, 3) array or PointCloud2 CDR bytes, got {type(points).__name__}"
        raise InvalidInputError(msg) from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        msg = f"{what} must have shape (N, 3), got {arr.shape}"
        raise InvalidInputError(msg)
    if not np.isfinite(arr).all():  # (the whole array first: 0.1 ms, against 3 ms row by row)
        # register() drops them too; the wire format refuses them
        finite = np.isfinite(arr).all(axis=1)
        log.debug("%s: dropping %d non-finite rows before sending", what, int((~finite).sum()))
        arr = arr[finite]
    if arr.shape[0] == 0:
        msg = f"{what} has no finite points"
        raise InvalidInputError(msg)
    return arr


def result_from_reply(doc: Mapping[str, Any], round_trip: float | None = None,
                      extra: Mapping[str, Any] | None = None) -> RegistrationResult:
    """The :class:`RegistrationResult` of an ``align_result`` reply. The pipeline's timings
    are ``timings``; the service's (queue wait, decode, worker, transfer, total, and the
    client's ``round_trip``) are ``diagnostics["service"]``, with ``extra`` entries. Raises
    :class:`ProtocolError` for a reply that lacks a field or has one of the wrong shape."""
    try:
        t = np.array(doc["transformation"], dtype=np.float64)
        info = np.array(doc.get("information", np.zeros((6, 6))), dtype=np.float64)
        if t.shape != (4, 4) or info.shape != (6, 6):
            raise ValueError(f"transformation {t.shape}, information {info.shape}")
        timings = {str(k): float(v) for k, v in dict(doc.get("timings", {})).items()}
        diag = dict(doc.get("diagnostics") or {})
        service = {str(k): float(v) for k, v in dict(doc.get("service_timings", {})).items()}
        if round_trip is not None:
            service["round_trip"] = round_trip
        diag["service"] = {**service, "worker": doc.get("worker"), "request_id": doc.get("request_id"),
                           **(extra or {})}
        t.flags.writeable = False
        info.flags.writeable = False
        return RegistrationResult(t, float(doc["fitness"]), float(doc["inlier_rmse"]),
                                  int(doc["num_correspondences"]), int(doc["num_inliers"]), bool(doc["success"]),
                                  info, timings, diag)
    except (KeyError, TypeError, ValueError) as exc:
        msg = f"malformed align_result reply: {type(exc).__name__}: {exc}"
        raise ProtocolError(msg) from None


@dataclass
class InstanceLoad:
    """What a client knows of one service instance: the worker processes whose tokens are up,
    the load its last ``health`` reply showed (``queued`` + ``running``; ``own_then`` of them
    were this client's), its ``state``, and this client's requests ``in_flight`` and ``sent``."""

    name: str
    workers: set[int]
    queued: int = 0
    running: int = 0
    queue_size: int | None = None
    own_then: int = 0
    state: str = "serving"
    health_at: float | None = None
    in_flight: int = 0
    sent: int = 0
    refused_at: float | None = None

    def load(self) -> float:
        """Expected requests per worker if one more is sent: those of other clients (as the
        last health reply showed them) plus this client's in flight now, plus one."""
        others = max(0, self.queued + self.running - self.own_then)
        return (others + self.in_flight + 1) / max(1, len(self.workers))


class ServiceView:
    """The live instances of one prefix as a client sees them (thread-safe, no zenoh in here).

    :meth:`token` follows the liveliness tokens ``<prefix>/alive/<instance>-<k>`` (an instance
    is live while one of its tokens is), :meth:`health` takes an instance's ``health`` reply,
    :meth:`begin` / :meth:`end` count this client's requests, :meth:`refused` notes a ``busy``
    or ``shutting_down`` answer. :meth:`pick` chooses where the next request goes: among the
    live instances not ``exclude``d and not draining, those not refused within
    :data:`REFUSED_PAUSE` seconds first, then the lowest :meth:`InstanceLoad.load`, then the one
    this client sent fewest requests, then at random (``seed``)."""

    def __init__(self, prefix: str, *, seed: int | random.Random | None = None) -> None:
        self.prefix = prefix
        self._base = f"{prefix}/alive/"
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._instances: dict[str, InstanceLoad] = {}
        self._rng = seed if isinstance(seed, random.Random) else random.Random(seed)

    def token(self, key: str, alive: bool) -> None:
        """A liveliness token ``key`` appeared (``alive``) or went."""
        if not key.startswith(self._base):
            return
        name, sep, k = key[len(self._base):].rpartition("-")
        if not sep or not name or not k.isascii() or not k.isdigit():  # ("²".isdigit(); int("²") raises)
            log.debug("liveliness token %s is not <prefix>/alive/<instance>-<k>: ignored", key)
            return
        with self._changed:
            inst = self._instances.get(name)
            if alive:
                if inst is None:
                    inst = self._instances[name] = InstanceLoad(name, set())
                    log.debug("service instance %s is up", name)
                inst.workers.add(int(k))
            elif inst is not None:
                inst.workers.discard(int(k))
                if not inst.workers:
                    del self._instances[name]
                    log.debug("service instance %s is gone", name)
            self._changed.notify_all()

    def health(self, doc: Mapping[str, Any], now: float | None = None) -> None:
        """Take an instance's ``health`` reply (ignored for an instance without live tokens)."""
        with self._lock:
            inst = self._instances.get(str(doc.get("instance")))
            if inst is None:
                return
            inst.queued = int(doc.get("queue_depth") or 0)
            inst.running = int(doc.get("in_flight") or 0)
            inst.queue_size = int(doc["queue_size"]) if doc.get("queue_size") is not None else None
            inst.state = str(doc.get("state") or "serving")
            inst.own_then = inst.in_flight
            inst.health_at = time.monotonic() if now is None else now

    def begin(self, name: str) -> None:
        with self._lock:
            inst = self._instances.get(name)
            if inst is not None:
                inst.in_flight += 1
                inst.sent += 1

    def end(self, name: str) -> None:
        with self._lock:
            inst = self._instances.get(name)
            if inst is not None and inst.in_flight > 0:
                inst.in_flight -= 1

    def refused(self, name: str, code: str) -> None:
        """``name`` answered ``code`` (``busy``, ``shutting_down``) or, ``no_service``, nothing."""
        with self._lock:
            inst = self._instances.get(name)
            if inst is None:
                return
            inst.refused_at = time.monotonic()
            if code == "busy" and inst.queue_size is not None:
                inst.queued = max(inst.queued, inst.queue_size)
            elif code == "shutting_down":
                inst.state = "draining"

    def pick(self, exclude: set[str] | frozenset[str] = frozenset()) -> str | None:
        """The instance the next request goes to, or None when no live one is left."""
        now = time.monotonic()
        with self._lock:
            cands = [i for i in self._instances.values() if i.name not in exclude and i.state != "draining"]
            if not cands:
                return None

            def rank(i: InstanceLoad) -> tuple[bool, float, int]:
                recent = i.refused_at is not None and now - i.refused_at < REFUSED_PAUSE
                return recent, i.load(), i.sent

            best = min(rank(i) for i in cands)
            return self._rng.choice([i.name for i in cands if rank(i) == best])

    def names(self) -> list[str]:
        with self._lock:
            return sorted(self._instances)

    def snapshot(self) -> dict[str, InstanceLoad]:
        """A copy of what is known of each live instance, by name."""
        with self._lock:
            return {n: InstanceLoad(**{**vars(i), "workers": set(i.workers)}) for n, i in self._instances.items()}

    def wait(self, count: int, timeout: float) -> bool:
        """Wait until ``count`` instances are live; whether they are."""
        with self._changed:
            return self._changed.wait_for(lambda: len(self._instances) >= count, timeout)


class _Held:
    """What a client holds open: its zenoh ``session`` (closed by :func:`_release` only when
    it is the client's ``own``; the session is what owns the client's zenoh shared-memory file
    in /dev/shm), the liveliness subscriber ``tokens`` and the ``threads`` that follow the
    instances. Kept apart from the client, and the threads given only this and the view, so
    that nothing but the caller keeps a client alive and its finalizer can run."""

    def __init__(self, session: Any, own: bool) -> None:
        self.session = session
        self.own = own
        self.stop = threading.Event()
        self.tokens: Any = None
        self.threads: list[threading.Thread] = []


def _release(held: _Held) -> None:
    """Stop following the instances and close the session if it is the client's own: run once,
    by :meth:`RegistrationClient.close`, when the client is garbage-collected or at interpreter
    exit, whichever comes first (``weakref.finalize``)."""
    held.stop.set()
    tokens, held.tokens = held.tokens, None
    if tokens is not None:
        try:
            tokens.undeclare()  # (its channel closes: the token thread's recv() ends)
        except Exception as exc:  # the session closed under us
            log.debug("liveliness subscriber undeclare: %s", exc)
    for th in held.threads:
        if th is not threading.current_thread():  # (a garbage collection may run this in one of them)
            th.join(5.0)
    held.threads.clear()
    session, held.session = held.session, None
    if held.own and session is not None:
        try:
            session.close()
        except Exception as exc:  # zenoh's own error; nothing is left to do about it
            log.warning("closing the client's zenoh session failed: %s", exc)


def _follow_tokens(handler: Any, view: ServiceView) -> None:
    """Feed the liveliness samples of ``handler`` (a channel) to ``view`` until it is closed."""
    import zenoh

    while True:
        try:
            sample = handler.recv()
        except zenoh.ZError:  # undeclared: the channel is closed
            return
        try:  # one sample that is not understood must not end the reading (the channel would fill)
            view.token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
        except Exception as exc:
            log.warning("liveliness sample %s not understood: %s", sample.key_expr, exc)


def _poll_health(held: _Held, prefix: str, view: ServiceView, interval: float) -> None:
    while not held.stop.wait(interval):
        if view.names():
            _ask_health(held.session, prefix, view, 1.0)


def _ask_health(session: Any, prefix: str, view: ServiceView, timeout: float) -> int:
    """One query on ``<prefix>/workers/*/health``, its answers taken into ``view``; how many answered."""
    import zenoh

    if session is None:
        return 0
    count = 0
    try:
        for reply in session.get(f"{prefix}/workers/*/health", target=zenoh.QueryTarget.ALL,
                                 consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                view.health(decode_reply(reply.ok.payload.to_bytes(), "health"))
                count += 1
            except ProtocolError as exc:
                log.debug("a health reply was not understood: %s", exc)
    except Exception as exc:  # the session closing under the poller
        log.debug("health poll failed: %s", exc)
    return count


class RegistrationClient:
    """Talks to a scanreg service at ``connect`` (one endpoint or several) under ``prefix``.

    ``mode`` is the zenoh session's (``client``: connect to the endpoints only; ``peer``: also
    accept peers, which helps when the service is reached through a router); ``timeout`` the
    default seconds per request; ``dtype`` how points are sent (``"<f8"``: exactly the values
    given; ``"<f4"``: half the bytes). ``session`` serves instead of opening one (it is not
    closed by :meth:`close`). Raises :class:`NoServiceError` when a client session cannot
    reach any endpoint.

    With ``spread`` (the default) :meth:`register` spreads requests over the live instances
    (see the module docstring): ``health_interval`` seconds between two polls of their health,
    ``seed`` for the choice between equally loaded ones. The client is thread-safe: threads may
    share it (each request still goes to the least loaded instance).

    Use it as a context manager or call :meth:`close`; a client that is never closed is closed
    when it is garbage-collected or at interpreter exit (its session, and with it zenoh's
    shared-memory file in /dev/shm, released).
    """

    def __init__(self, connect: str | Sequence[str] = DEFAULT_ENDPOINT, prefix: str = "scanreg", *,
                 mode: Literal["client", "peer"] = "client", timeout: float = 30.0,
                 dtype: Literal["<f4", "<f8"] = "<f8", session: Any = None,
                 zenoh: Mapping[str, Any] | None = None, spread: bool = True,
                 health_interval: float = 0.5, seed: int | None = None) -> None:
        self.endpoints = (connect,) if isinstance(connect, str) else tuple(connect)
        self.prefix = check_prefix(prefix)
        self.timeout = positive_number(timeout, "timeout")
        self.dtype = dtype
        self.spread = spread
        self.health_interval = float(health_interval)
        self.view = ServiceView(self.prefix, seed=seed)
        self.session = session if session is not None else open_session(
            zenoh_config(mode, (), self.endpoints), zenoh)
        self._held = _Held(self.session, own=session is None)
        # (not __del__: a finalizer also runs at interpreter exit, and holds no reference to the client)
        self._finalizer = weakref.finalize(self, _release, self._held)
        if spread:
            try:
                self._follow_instances()
            except BaseException:
                self._finalizer()
                raise

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop following the instances and close the session (unless it was given). Calling it
        again does nothing; a client that is never closed is closed when it is garbage-collected
        or at interpreter exit."""
        self._finalizer()
        self.session = None

    # -- the live instances -----------------------------------------------------------------

    def _follow_instances(self) -> None:
        held = self._held
        # a channel read by a daemon thread of ours, not a callback: zenoh runs callbacks on a
        # thread that is no daemon, so the interpreter waited for it at exit (forever, as long
        # as the subscriber was declared) and the finalizer never ran
        held.tokens = self.session.liveliness().declare_subscriber(f"{self.prefix}/alive/**", history=True)
        for name, target, args in (
                ("scanreg-client-tokens", _follow_tokens, (held.tokens.handler, self.view)),
                ("scanreg-client-health", _poll_health, (held, self.prefix, self.view, self.health_interval))):
            th = threading.Thread(target=target, args=args, name=name, daemon=True)
            th.start()
            held.threads.append(th)

    def refresh_health(self, timeout: float = 1.0) -> int:
        """Ask every live instance for its health (one query on ``<prefix>/workers/*/health``)
        and take the answers into :attr:`view`; how many answered."""
        return _ask_health(self.session, self.prefix, self.view, timeout)

    def instances(self) -> dict[str, InstanceLoad]:
        """What the client knows of each live instance, by name (a copy)."""
        return self.view.snapshot()

    def wait_for_instances(self, count: int = 1, timeout: float = 5.0) -> list[str]:
        """Wait until ``count`` instances are live (their tokens seen); the names known then."""
        self.view.wait(count, timeout)
        return self.view.names()

    def _where(self) -> str:
        return f"{', '.join(self.endpoints)}/{self.prefix}"

    def _answers(self, key: str, payload: bytes | None, wait: float) -> list[tuple[bool, bytes]]:
        """The answers to one query on ``key`` as they arrive, (ok, payload) each, zenoh's own
        ``Timeout`` replies left out; raises when there is none."""
        import zenoh

        if self.session is None:
            msg = "the client is closed"
            raise NoServiceError(msg)
        answers: list[tuple[bool, bytes]] = []
        timeouts = 0
        for reply in self.session.get(key, payload=payload, timeout=wait,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                answers.append((True, reply.ok.payload.to_bytes()))
                continue
            raw = reply.err.payload.to_bytes()
            if raw == _TIMEOUT_PAYLOAD:
                timeouts += 1
            else:
                answers.append((False, raw))
        if not answers:
            if timeouts:
                msg = f"no answer from {key} at {', '.join(self.endpoints)} within {wait:g} s"
                raise ServiceTimeoutError(msg)
            msg = f"no scanreg service at {self._where()}: nothing answers {key}"
            raise NoServiceError(msg)
        return answers

    def query(self, key: str, payload: bytes | None = None, *, timeout: float | None = None,
              kind: str | None = None) -> dict[str, Any]:
        """Send one query on ``key`` and return the JSON of its answer (``kind`` checked).

        The first real answer counts, in the order the answers arrive (no consolidation: zenoh
        would hold ok replies back until the query ends, so that a later error reply came
        first); a second one would be a service bug: it is logged and dropped. zenoh's own
        ``Timeout`` error replies, which may come more than once, are not answers. Raises the
        :class:`RemoteError` of an error reply, :class:`ServiceTimeoutError` without answer
        within ``timeout``, :class:`NoServiceError` when nothing serves ``key``."""
        wait = self.timeout if timeout is None else positive_number(timeout, "timeout")
        t0 = time.monotonic()
        answers = self._answers(key, payload, wait)
        if len(answers) > 1:
            log.warning("%s: %d answers beyond the first were dropped", key, len(answers) - 1)
        ok, raw = answers[0]
        if not ok:
            code, message, rid = decode_error(raw)
            raise remote_error(code, message, rid)
        doc = decode_reply(raw, kind)
        doc["_round_trip"] = time.monotonic() - t0
        return doc

    def query_all(self, key: str, payload: bytes | None = None, *, timeout: float | None = None,
                  kind: str | None = None) -> tuple[list[dict[str, Any]], list[ServiceError]]:
        """Send one query that every instance answers (the map keys: each instance keeps its
        own copy of the maps) and return the JSON of the ok answers and the errors of the
        error replies. Raises :class:`ServiceTimeoutError` or :class:`NoServiceError` when
        no answer comes."""
        wait = self.timeout if timeout is None else positive_number(timeout, "timeout")
        docs: list[dict[str, Any]] = []
        errors: list[ServiceError] = []
        for ok, raw in self._answers(key, payload, wait):
            if ok:
                docs.append(decode_reply(raw, kind))
            else:
                code, message, rid = decode_error(raw)
                errors.append(remote_error(code, message, rid))
        return docs, errors

    def register(self, source: Any, target: Any = None, *, target_map: str | None = None,
                 config: RegistrationConfig | Mapping[str, Any] | None = None, init: Any = None,
                 timeout: float | None = None, request_id: str | None = None,
                 worker: str | None = None) -> RegistrationResult:
        """Register ``source`` to ``target`` on the service: ``T_target_source`` from any pose.

        ``source`` (N, 3) and ``target`` (M, 3) are arrays in their own frames (non-finite rows
        are dropped, as :func:`registration.register` does) or PointCloud2 CDR bytes;
        ``target_map`` names a map put with :meth:`put_map` instead of ``target``. ``config``
        overrides the service's registration defaults, ``init`` (4x4) guesses
        ``T_target_source``. The service gets the time left of ``timeout`` (default: the
        client's) less a small margin as its deadline. ``worker`` sends to that service
        instance only (``<prefix>/workers/<instance>/align``); otherwise the request goes to the
        least loaded live instance, and on to the next when one answers ``busy`` or
        ``shutting_down`` (or ``unknown_map``: an instance started after the map was put); the
        last refusal is raised when every live instance refused. Returns
        the library's :class:`RegistrationResult`; see :func:`result_from_reply` (its
        ``diagnostics["service"]`` also has ``attempts`` and the ``instance`` that answered)."""
        if (target is None) == (target_map is None):
            msg = "give exactly one of target and target_map"
            raise InvalidInputError(msg)
        if target_map is not None:
            check_map_id(target_map)
        if worker is not None:
            check_instance(worker, "worker")
        wait = self.timeout if timeout is None else positive_number(timeout, "timeout")
        t_end = time.monotonic() + wait
        rid = request_id if request_id is not None else uuid.uuid4().hex[:16]
        src = _cloud(source, "source")
        tgt = None if target is None else _cloud(target, "target")

        def attempt(key: str, left: float) -> dict[str, Any]:
            payload = encode_align_request(src, tgt, target_map=target_map, init=init, config=config,
                                           deadline_ms=_deadline_ms(left), request_id=rid, dtype=self.dtype)
            doc = self.query(key, payload, timeout=left, kind="align_result")
            if doc.get("request_id") != rid:  # a reply to another request: never hand it to this caller
                msg = f"the answer on {key} is for request {doc.get('request_id')!r}, not {rid!r}"
                raise ProtocolError(msg, request_id=rid)
            return doc

        if worker is not None or not self.spread:
            key = f"{self.prefix}/workers/{worker}/align" if worker is not None else f"{self.prefix}/align"
            doc = attempt(key, wait)
            return self._result(doc, 1, worker)
        tried: set[str] = set()
        refusal: ServiceError | None = None
        while True:
            left = wait if not tried else t_end - time.monotonic()
            name = self.view.pick(tried)
            if name is None and isinstance(refusal, (BusyError, ShuttingDownError, UnknownMapError)):
                raise refusal  # every live instance refused; the plain key would reach one of them
            if tried and left < MIN_ATTEMPT:
                assert refusal is not None
                raise refusal
            key = f"{self.prefix}/workers/{name}/align" if name is not None else f"{self.prefix}/align"
            if name is not None:
                self.view.begin(name)
            try:
                doc = attempt(key, left)
            except (BusyError, ShuttingDownError, NoServiceError, UnknownMapError) as exc:
                if name is None:
                    raise
                if not isinstance(exc, UnknownMapError):  # a map put before the instance started
                    self.view.refused(name, exc.code)
                tried.add(name)
                refusal = exc
                log.info("request %s: %s answered %s; trying elsewhere (%.2f s left)", rid, name, exc.code,
                         t_end - time.monotonic())
                continue
            finally:
                if name is not None:
                    self.view.end(name)
            return self._result(doc, len(tried) + 1, name)

    @staticmethod
    def _result(doc: dict[str, Any], attempts: int, instance: str | None) -> RegistrationResult:
        if instance is None:  # sent on <prefix>/align: the worker id names the instance
            instance = str(doc.get("worker") or "").rpartition("-")[0] or None
        return result_from_reply(doc, doc.pop("_round_trip"), {"attempts": attempts, "instance": instance})

    def put_map(self, map_id: str, points: Any, *, config: RegistrationConfig | Mapping[str, Any] | None = None,
                voxel_size: float | None = None, timeout: float | None = None) -> dict[str, Any]:
        """Store the (M, 3) ``points`` as map ``map_id`` (replacing one of that id) and have it
        prepared at ``voxel_size`` (else ``config``'s, else chosen from the map), on every
        instance of the prefix. Returns the first ``map_stored`` reply (``version``,
        ``num_points``, ``voxel_size``, ``timings`` ...) with ``stored_by``, the worker of each
        instance that stored it; raises the first error reply of an instance that did not."""
        check_map_id(map_id)
        overrides: dict[str, Any] = dict(config.model_dump(mode="json", by_alias=True, exclude_defaults=True)
                                         if isinstance(config, RegistrationConfig) else (config or {}))
        if voxel_size is not None:
            overrides["voxel_size"] = float(voxel_size)
        payload = encode_map_put(_cloud(points, "points"), map_id=map_id, config=overrides, dtype=self.dtype)
        docs, errors = self.query_all(f"{self.prefix}/maps/{map_id}", payload, timeout=timeout, kind="map_stored")
        if errors:
            raise errors[0]
        return {**docs[0], "stored_by": [d.get("worker") for d in docs]}

    def map_info(self, map_id: str, *, timeout: float | None = None) -> dict[str, Any]:
        """The ``map_info`` reply of a stored map (:class:`UnknownMapError` if no instance has it)."""
        check_map_id(map_id)
        docs, errors = self.query_all(f"{self.prefix}/maps/{map_id}", timeout=timeout, kind="map_info")
        if not docs:
            raise errors[0]
        return docs[0]

    def delete_map(self, map_id: str, *, timeout: float | None = None) -> bool:
        """Drop map ``map_id`` from every instance; whether one of them had it."""
        check_map_id(map_id)
        docs, errors = self.query_all(f"{self.prefix}/maps/{map_id}?op=delete", timeout=timeout,
                                      kind="map_deleted")
        if not docs:
            raise errors[0]
        return any(bool(d.get("existed")) for d in docs)

    def health(self, *, timeout: float = 5.0, worker: str | None = None) -> dict[str, Any]:
        """The service's ``health`` reply (version, uptime, queue depth, workers, latencies ...)."""
        if worker is not None:
            check_instance(worker, "worker")
        key = f"{self.prefix}/workers/{worker}/health" if worker is not None else f"{self.prefix}/health"
        doc = self.query(key, timeout=timeout, kind="health")
        doc.pop("_round_trip", None)
        return doc

    def workers(self, *, timeout: float = 2.0) -> list[str]:
        """The ids of the workers whose liveliness tokens (``<prefix>/alive/<id>``) are up."""
        if self.session is None:
            msg = "the client is closed"
            raise NoServiceError(msg)
        base = f"{self.prefix}/alive/"
        out = []
        for reply in self.session.liveliness().get(f"{base}*", timeout=timeout):
            if reply.ok is not None:
                out.append(str(reply.ok.key_expr)[len(base):])
        return sorted(out)
