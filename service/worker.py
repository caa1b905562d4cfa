"""A registration worker: one process that runs :func:`registration.register` (or
:func:`~service.prepared.register_prepared` against a cached map) for the service.

The service starts each worker with the ``spawn`` start method and talks to it over a pipe,
one request and one answer at a time. A worker keeps its own least-recently-used cache of
maps (:class:`WorkerMaps`): the service installs a map in a worker the first time that worker
needs it (with the target already prepared when the service has it), and tells it which maps
to forget; each answer reports the maps the worker holds, so the service's picture of every
worker's cache is exact. Messages are plain dicts (``op`` names the request):

- ``{"op": "align", "source", "target" | None, "map": (id, version) | None, "install",
  "forget", "config", "init", "time_budget", "recovery_deadline"}`` -> ``{"ok": True, "result": {...}}``; with
  ``"shared"`` (a :mod:`service.handover` block), ``source`` and ``target`` are None in the
  message and read from the block (the answer says ``shared_kept`` when a view of it outlived
  the request, ``shared_gone`` when it could not be mapped)
- ``{"op": "prepare_map", "map": (id, version), "points", "config"}`` -> ``{"ok": True,
  "prepared": PreparedTarget, "voxel_size", "num_points"}``
- ``{"op": "stop"}`` ends the worker.

Failures come back as ``{"ok": False, "code", "message"}`` (``bad_request`` for unusable input,
``internal`` otherwise, logged with the traceback); the worker keeps serving. A result with a
non-finite transformation, fitness, RMSE or information matrix is never sent: it is answered
``internal``. A cached preparation of a map that no longer holds finite, consistent arrays
(a corrupt cache entry) is dropped and the map prepared again from its points.
"""

from __future__ import annotations

import logging
import os
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .handover import attached

__all__ = ["WorkerMap", "WorkerMaps", "check_prepared", "handle", "worker_main"]

log = logging.getLogger(__name__)

MapKey = tuple[str, int]

_PREPARATIONS_PER_MAP = 4


@dataclass
class WorkerMap:
    """A map in a worker: its (M, 3) ``points`` (map frame), the default voxel size, and its
    preparations by :func:`~service.prepared.preparation_key` (the last few used)."""

    points: NDArray[np.float64]
    voxel_size: float
    preparations: OrderedDict[tuple[Any, ...], Any] = field(default_factory=OrderedDict)


class WorkerMaps:
    """A least-recently-used cache of at most ``capacity`` maps, keyed by (id, version)."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._maps: OrderedDict[MapKey, WorkerMap] = OrderedDict()

    def keys(self) -> list[MapKey]:
        return list(self._maps)

    def get(self, key: MapKey) -> WorkerMap | None:
        m = self._maps.get(key)
        if m is not None:
            self._maps.move_to_end(key)
        return m

    def put(self, key: MapKey, value: WorkerMap) -> None:
        self._maps[key] = value
        self._maps.move_to_end(key)
        while len(self._maps) > self.capacity:
            old, _ = self._maps.popitem(last=False)
            log.debug("worker map cache: dropped %s v%d (capacity %d)", old[0], old[1], self.capacity)

    def forget(self, key: MapKey) -> None:
        self._maps.pop(key, None)


def _with_limits(cfg: Any, budget: float | None, recovery_deadline: float | None) -> Any:
    """``cfg`` with each run of the global stage limited to ``budget`` seconds and the recovery
    search stopped ``recovery_deadline`` seconds after the registration starts (a smaller limit
    of its own stays; None: its own)."""
    update: dict[str, Any] = {}
    for name, key, limit in (("global_", "time_budget", budget), ("recovery", "deadline", recovery_deadline)):
        if limit is None:
            continue
        section = getattr(cfg, name)
        own = getattr(section, key)
        update[name] = section.model_copy(update={key: limit if own is None else min(own, limit)})
    return cfg.model_copy(update=update) if update else cfg


def _non_finite(res: Any) -> str | None:
    """What of a result is not finite (None when all is), so that no NaN reaches a client."""
    parts = {"transformation": res.transformation, "information": res.information,
             "fitness": res.fitness, "inlier_rmse": res.inlier_rmse}
    bad = [k for k, v in parts.items() if not np.isfinite(np.asarray(v, dtype=np.float64)).all()]
    return ", ".join(bad) if bad else None


def check_prepared(prep: Any) -> str | None:
    """Why the prepared target ``prep`` cannot be used (None when it can): levels whose points,
    normals and features are not finite arrays of matching lengths, a non-finite centroid."""
    from .prepared import PreparedTarget

    if not isinstance(prep, PreparedTarget):
        return f"not a prepared target but a {type(prep).__name__}"
    centroid = np.asarray(prep.centroid)
    if centroid.shape != (3,) or not np.isfinite(centroid).all():
        return f"centroid {centroid.tolist()} is not 3 finite numbers"
    if not prep.levels or 1.0 not in prep.levels:
        return f"levels {sorted(prep.levels)} lack scale 1.0"
    for scale, lv in prep.levels.items():
        n = len(lv.points)
        shapes = (np.shape(lv.points), np.shape(lv.normals), np.shape(lv.features))
        if n == 0 or shapes[0] != (n, 3) or shapes[1] != (n, 3) or len(shapes[2]) != 2 or shapes[2][0] != n:
            return f"scale {scale}: points, normals and features of shapes {shapes} do not match"
        for name in ("points", "normals", "features"):
            if not np.isfinite(getattr(lv, name)).all():
                return f"scale {scale}: {name} hold NaN or inf"
    return None


def _result_body(res: Any) -> dict[str, Any]:
    from .protocol import jsonable

    body: dict[str, Any] = res.to_json()
    body["information"] = np.asarray(res.information).tolist()
    body["diagnostics"] = jsonable(res.diagnostics)
    return body


def _install(maps: WorkerMaps, msg: dict[str, Any]) -> None:
    for key in msg.get("forget") or ():
        maps.forget(tuple(key))
    inst = msg.get("install")
    if inst is not None:
        wm = WorkerMap(inst["points"], float(inst["voxel_size"]))
        prepared = inst.get("prepared")
        problem = check_prepared(prepared) if prepared is not None else None
        if problem is not None:  # the map is prepared again from its points when used
            log.warning("map %s v%s: the preparation installed is corrupt (%s); dropped", inst["map"][0],
                        inst["map"][1], problem)
        elif prepared is not None:
            wm.preparations[prepared.key] = prepared
        maps.put(tuple(inst["map"]), wm)


def _align(maps: WorkerMaps, msg: dict[str, Any]) -> dict[str, Any]:
    from registration.pipeline import register

    from .prepared import preparation_key, prepare_target, register_prepared

    cfg = _with_limits(msg["config"], msg.get("time_budget"), msg.get("recovery_deadline"))
    if msg.get("map") is None:
        res = register(msg["source"], msg["target"], cfg, init=msg.get("init"))
        return _answer(res)
    key = tuple(msg["map"])
    wm = maps.get(key)
    if wm is None:
        return {"ok": False, "code": "internal", "message": f"map {key[0]} v{key[1]} is not installed in this worker"}
    voxel = float(cfg.voxel_size) if cfg.voxel_size is not None else wm.voxel_size
    pkey = preparation_key(cfg, voxel)
    prep = wm.preparations.get(pkey)
    problem = check_prepared(prep) if prep is not None else None
    if problem is not None:
        log.warning("map %s v%d: the cached preparation is corrupt (%s); preparing it again", key[0], key[1],
                    problem)
        del wm.preparations[pkey]
        prep = None
    t_prep = 0.0
    if prep is None:
        t0 = time.perf_counter()
        prep = prepare_target(wm.points, cfg, voxel_size=voxel)
        t_prep = time.perf_counter() - t0
        wm.preparations[pkey] = prep
        while len(wm.preparations) > _PREPARATIONS_PER_MAP:
            wm.preparations.popitem(last=False)
    else:
        wm.preparations.move_to_end(pkey)
    res = register_prepared(msg["source"], prep, cfg, init=msg.get("init"))
    res.timings["target_prepare"] = t_prep
    res.diagnostics["target_map"] = {"id": key[0], "version": key[1], "cached": t_prep == 0.0,
                                     "voxel_size": voxel, "points": prep.num_points}
    if problem is not None:
        res.diagnostics["target_map"]["repaired"] = problem
    return _answer(res)


def _answer(res: Any) -> dict[str, Any]:
    bad = _non_finite(res)
    if bad is not None:
        log.error("worker: the registration produced a non-finite %s; not sent", bad)
        return {"ok": False, "code": "internal", "message": f"the registration produced a non-finite {bad}"}
    return {"ok": True, "result": _result_body(res)}


def _prepare_map(maps: WorkerMaps, msg: dict[str, Any]) -> dict[str, Any]:
    from .prepared import map_voxel_size, prepare_target

    cfg = msg["config"]
    t0 = time.perf_counter()
    voxel = map_voxel_size(msg["points"], cfg)
    prep = prepare_target(msg["points"], cfg, voxel_size=voxel)
    total = time.perf_counter() - t0
    wm = WorkerMap(msg["points"], voxel)
    wm.preparations[prep.key] = prep
    maps.put(tuple(msg["map"]), wm)
    return {"ok": True, "prepared": prep, "voxel_size": voxel, "num_points": prep.num_points,
            "timings": {**prep.timings, "total": total}}


def handle(maps: WorkerMaps, msg: dict[str, Any]) -> dict[str, Any]:
    """Answer one request (see the module docstring); never raises."""
    t0 = time.perf_counter()
    ref = msg.get("shared")
    if ref is None:
        out = _dispatch(maps, msg)
    else:  # the scans came in the slot's shared block (service.handover)
        try:
            with attached(ref) as lease:
                out = _dispatch(maps, {**msg, **lease.arrays})
        except (OSError, ValueError) as exc:  # (the block's own errors: _dispatch raises none)
            out = {"ok": False, "code": "internal", "message": f"the request's shared block is gone ({exc})",
                   "shared_gone": True}  # the service makes a new block and sends the scans through the pipe
        else:
            if lease.kept:
                out["shared_kept"] = True
    out["maps"] = maps.keys()
    out["worker_seconds"] = time.perf_counter() - t0
    return out


def _dispatch(maps: WorkerMaps, msg: dict[str, Any]) -> dict[str, Any]:
    from registration.errors import InvalidInputError

    try:
        _install(maps, msg)
        if msg["op"] == "align":
            out = _align(maps, msg)
        elif msg["op"] == "prepare_map":
            out = _prepare_map(maps, msg)
        else:
            out = {"ok": False, "code": "internal", "message": f"unknown worker op {msg['op']!r}"}
    except InvalidInputError as exc:
        out = {"ok": False, "code": "bad_request", "message": " ".join(str(exc).split())}
    except Exception as exc:  # a worker answers every request; the traceback goes to the log
        log.exception("worker: %s request failed", msg.get("op"))
        out = {"ok": False, "code": "internal", "message": f"{type(exc).__name__}: {exc}"}
    return out


def warm_up() -> float:
    """Load the compiled kernels and open3d's code paths with one small registration, so that
    the first real request is not slowed by them; returns the seconds it took."""
    from registration import synthetic
    from registration.pipeline import RegistrationConfig, register
    from registration.robust import warmup

    t0 = time.perf_counter()
    warmup()
    scene = synthetic.ground_scene(4000, seed=0).data
    moved = scene + np.array([0.5, -0.3, 0.0])
    register(moved, scene, RegistrationConfig(voxel_size=1.0, seed=0))
    return time.perf_counter() - t0


def worker_main(conn: Connection, worker_id: str, map_cache_size: int, log_level: int) -> None:
    """The worker process: warm up, say ``ready``, then answer requests until ``stop`` or
    until the pipe closes (the service went away)."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole group: the service decides
    logging.basicConfig(level=log_level, format=f"%(asctime)s {worker_id} %(levelname)s %(name)s: %(message)s")
    try:
        seconds = warm_up()
    except Exception as exc:  # reported to the service, which gives up on this worker
        conn.send({"ready": False, "message": f"{type(exc).__name__}: {exc}"})
        return
    conn.send({"ready": True, "pid": os.getpid(), "warmup_seconds": seconds})
    maps = WorkerMaps(map_cache_size)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg.get("op") == "stop":
            return
        reply = handle(maps, msg)
        reply["job"] = msg.get("job")
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            return
