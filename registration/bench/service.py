"""The ``service`` suite of ``scanreg bench``: what going through the zenoh service costs and gives.

Side by side in one run, on the KITTI pair ``kitti_0_1`` of the shared data folder (a simulated
outdoor pair without it), every figure a median over ``repeats`` requests (at least
``min_round_trips``) unless said otherwise:

* **round trip**: the same registration in this process and through a one-worker service on a
  loopback port (client, zenoh, the service, its worker process, and back); the overhead is
  their difference, the issue's goal under 10 % of the in-process time;
* **cached target map**: the same requests naming a map put beforehand (prepared once: its
  downsampled cloud, normals and features) against sending the target each time;
* **requests per second** with 1, 2 and 4 worker processes in one service, two requests per
  worker in flight, and with several one-worker instances behind a ``zenohd`` router, the
  client spreading the requests (when ``zenohd`` is found).

The services run in this process (their workers are processes of their own), on loopback with
scouting off; the suite is skipped with a note when zenoh cannot open a session. Nothing
printed: progress goes to the runner's callback.
"""

from __future__ import annotations

import concurrent.futures as cf
import logging
import math
import secrets
import statistics
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from ..settings import Settings
from .results import PairInfo, SuiteResult
from .suites import pose_errors

__all__ = ["SERVICE_PAIR", "ServiceBenchConfig", "planned_requests", "run_service_suite"]

log = logging.getLogger(__name__)

SERVICE_PAIR = "kitti_0_1"
IN_FLIGHT_PER_WORKER = 2


class ServiceBenchConfig(Settings):
    """Sizes of the service suite (the command line uses the defaults): ``workers``, the worker
    counts whose requests per second are measured; ``requests_per_worker`` requests per worker
    for each of them; ``instances`` one-worker instances behind ``zenohd`` (0 or 1: not
    measured); ``max_points``, when set, keeps every k-th point of each scan so that at most
    that many remain (tiny runs); ``timeout`` seconds per request; ``min_round_trips`` the
    fewest round trips (and in-process runs) measured whatever ``repeats`` says: the overhead
    is a difference of two medians of a few percent, and three requests left it 5 points apart
    from one run to the next."""

    workers: tuple[int, ...] = (1, 2, 4)
    min_round_trips: int = Field(7, ge=1)
    requests_per_worker: int = Field(4, ge=1)
    instances: int = Field(2, ge=0, le=8)
    max_points: int | None = Field(None, ge=100)
    timeout: float = Field(120.0, gt=0)


def planned_requests(cfg: ServiceBenchConfig, repeats: int) -> int:
    """Timed requests of the suite (for the progress bar): in process, through the service,
    against the cached map, and the throughput runs."""
    runs = 3 * max(repeats, cfg.min_round_trips) + sum(cfg.requests_per_worker * n for n in cfg.workers)
    return runs + (cfg.requests_per_worker * cfg.instances if cfg.instances >= 2 else 0)


def _median(xs: list[float]) -> float | None:
    return float(statistics.median(xs)) if xs else None


def _zenoh_unusable() -> str | None:
    """Why zenoh cannot serve here, or None."""
    try:
        from service.config import open_session, zenoh_config
        from service.router import free_loopback_port

        s = open_session(zenoh_config("peer", (f"tcp/127.0.0.1:{free_loopback_port()}",)))
        s.close()
    except Exception as exc:  # noqa: BLE001 - any reason is the note of the skipped suite
        return f"zenoh cannot open a session here ({type(exc).__name__}: {' '.join(str(exc).split())})"
    return None


def _load_pair(data: Path | None, seed: int, max_points: int | None) -> tuple[Any, str, str]:
    from ..pairs import load_shared_pair

    if data is not None and (data / "kitti00_patchworkpp" / "000001.bin").is_file():
        pair = load_shared_pair(data, SERVICE_PAIR)
        dataset, what = "KITTI", f"KITTI seq. 00 frames 1 -> 0 from {data}"
    else:
        from ..simulator import simulated_pair

        pair = simulated_pair(seed, baseline=5.0)
        dataset = "Simulated outdoor LiDAR"
        what = "a simulated outdoor pair 5 m apart (no KITTI frames in the data folder)"
    if max_points is not None:
        from ..pairs import Pair

        def thin(a: np.ndarray) -> np.ndarray:
            return np.ascontiguousarray(a[:: max(1, math.ceil(a.shape[0] / max_points))])

        pair = Pair(pair.name, thin(pair.source), thin(pair.target), pair.T_target_source, pair.rot_tol_deg,
                    pair.trans_tol)
        what += f", every k-th point kept (at most {max_points:,})"
    return pair, dataset, what


class _Bench:
    """One run of the suite: its pair, figures, notes and progress."""

    def __init__(self, cfg: ServiceBenchConfig, repeats: int, seed: int, say: Callable[[str], None],
                 advance: Callable[[], None]) -> None:
        self.cfg = cfg
        self.repeats = max(repeats, cfg.min_round_trips)
        self.seed = seed
        self.say = say
        self.advance = advance
        self.prefix = f"scanreg-bench-{secrets.token_hex(3)}"
        self.figures: dict[str, Any] = {}
        self.notes: list[str] = []
        self.pair: Any = None

    def trusted(self, t: Any) -> bool:
        rot, trans = pose_errors(np.asarray(t), self.pair.T_target_source)
        return bool(rot < self.pair.rot_tol_deg and trans < self.pair.trans_tol)

    # -- services --------------------------------------------------------------------------

    @contextmanager
    def service(self, workers: int, **over: Any) -> Iterator[Any]:
        from service.config import ServiceConfig
        from service.router import free_loopback_port
        from service.server import RegistrationService

        over.setdefault("listen", (f"tcp/127.0.0.1:{free_loopback_port()}",))
        over.setdefault("instance", f"{workers}w")
        cfg = ServiceConfig(workers=workers, prefix=self.prefix, queue_size=max(8, 2 * workers),
                            max_deadline=max(300.0, self.cfg.timeout), **over)
        svc = RegistrationService(cfg)
        svc.start()
        try:
            yield svc
        finally:
            svc.stop(drain=False, timeout=5.0)

    def client(self, endpoint: str) -> Any:
        from service.client import RegistrationClient

        return RegistrationClient(endpoint, self.prefix, timeout=self.cfg.timeout)

    # -- the measurements ------------------------------------------------------------------

    def in_process(self) -> float:
        from ..pipeline import register

        p = self.pair
        self.say("in process: warm-up")
        res = register(p.source, p.target)
        times, ok = [], 0
        for k in range(self.repeats):
            self.say(f"in process #{k + 1}/{self.repeats}")
            t0 = time.perf_counter()
            res = register(p.source, p.target)
            times.append(time.perf_counter() - t0)
            ok += self.trusted(res.transformation)
            self.advance()
        self.figures["in_process"] = {"seconds": times, "median_s": _median(times), "trusted": ok,
                                      "voxel_size": res.diagnostics.get("voxel_size")}
        return float(res.diagnostics.get("voxel_size") or 0.0)

    def round_trips(self, client: Any, label: str, *, interleave: bool = False, **kw: Any) -> None:
        """``repeats`` requests through ``client``; with ``interleave``, each after the same
        registration in process, whose times replace ``figures["in_process"]``: both then see the
        same machine (a drift of its load between two blocks of runs moved their ratio by 10
        points on this shared machine)."""
        from ..pipeline import register

        p = self.pair
        times, ok = [], 0
        local: list[float] = []
        local_ok = 0
        service: dict[str, list[float]] = {}
        pipeline: dict[str, list[float]] = {}
        for k in range(self.repeats):
            if interleave:
                self.say(f"in process #{k + 1}/{self.repeats}")
                t0 = time.perf_counter()
                mine = register(p.source, p.target)
                local.append(time.perf_counter() - t0)
                local_ok += self.trusted(mine.transformation)
            self.say(f"{label} #{k + 1}/{self.repeats}")
            t0 = time.perf_counter()
            res = client.register(p.source, **kw)
            times.append(time.perf_counter() - t0)
            ok += self.trusted(res.transformation)
            for name, v in res.diagnostics["service"].items():
                if isinstance(v, float):
                    service.setdefault(name, []).append(v)
            for name, v in res.timings.items():
                pipeline.setdefault(name, []).append(float(v))
            self.advance()
        self.figures[label] = {"seconds": times, "median_s": _median(times), "trusted": ok,
                               "service_s": {k: _median(v) for k, v in service.items()},
                               "pipeline_s": {k: _median(v) for k, v in pipeline.items()}}
        if interleave:
            self.figures["in_process"].update(seconds=local, median_s=_median(local), trusted=local_ok,
                                              interleaved=True)

    def through_service(self, voxel: float) -> None:
        p = self.pair
        with self.service(1) as svc, self.client(svc.config.listen[0]) as client:
            client.wait_for_instances(1, 5.0)
            self.say("service: warm-up")
            client.register(p.source, p.target)
            self.round_trips(client, "service", interleave=True, target=p.target)
            self.say("service: putting the target map")
            t0 = time.perf_counter()
            stored = client.put_map("bench-target", p.target, voxel_size=voxel)
            put_s = time.perf_counter() - t0
            first = client.register(p.source, target_map="bench-target")  # the map installed in the worker
            self.round_trips(client, "cached_map", target_map="bench-target")
            self.figures["cached_map"].update(
                put_map_s=put_s, map_prepare_s=stored.get("timings", {}).get("total"),
                first_request_s=first.diagnostics["service"].get("round_trip"), voxel_size=voxel)
            self.throughput(client, "1 worker", workers=1, instances=1)

    def throughput(self, client: Any, label: str, *, workers: int, instances: int, warm: bool = False) -> None:
        p = self.pair
        n = self.cfg.requests_per_worker * workers
        in_flight = min(n, IN_FLIGHT_PER_WORKER * workers)
        if warm:  # every worker's first registration (first calls of its kernels and libraries)
            self.say(f"{label}: warm-up")
            names = client.wait_for_instances(instances, 10.0)
            with cf.ThreadPoolExecutor(workers) as pool:
                targets = [{"worker": names[k % len(names)]} if instances > 1 else {} for k in range(workers)]
                list(pool.map(lambda kw: client.register(p.source, p.target, **kw), targets))
        lat: list[float] = []
        failures: list[str] = []
        served: dict[str, int] = {}

        def one(k: int) -> None:
            t0 = time.perf_counter()
            try:
                res = client.register(p.source, p.target, request_id=f"tp-{workers}-{instances}-{k}")
            except Exception as exc:  # noqa: BLE001 - a failed request is counted, not the end
                failures.append(f"{type(exc).__name__}: {exc}")
            else:
                lat.append(time.perf_counter() - t0)
                inst = str(res.diagnostics["service"].get("instance"))
                served[inst] = served.get(inst, 0) + 1
            self.advance()

        self.say(f"{label}: {n} requests, {in_flight} in flight")
        t0 = time.perf_counter()
        with cf.ThreadPoolExecutor(in_flight) as pool:
            list(pool.map(one, range(n)))
        wall = time.perf_counter() - t0
        self.figures.setdefault("throughput", []).append({
            "label": label, "workers": workers, "instances": instances, "requests": n, "in_flight": in_flight,
            "wall_s": wall, "requests_per_s": len(lat) / wall if wall > 0 else None,
            "latency_median_s": _median(lat), "failures": len(failures), "served_by": served})
        if failures:
            self.notes.append(f"{label}: {len(failures)} of {n} requests failed (first: {failures[0]})")

    def more_workers(self) -> None:
        for workers in self.cfg.workers:
            if workers == 1:
                continue
            self.say(f"starting a service with {workers} workers")
            with self.service(workers) as svc, self.client(svc.config.listen[0]) as client:
                self.throughput(client, f"{workers} workers", workers=workers, instances=1, warm=True)

    def behind_a_router(self) -> None:
        from service.router import ZenohRouter, find_zenohd

        k = self.cfg.instances
        if k < 2:
            return
        if find_zenohd() is None:
            self.notes.append(f"{k} instances behind a router not measured: no zenohd on PATH or in ~/.cargo/bin")
            return
        self.say(f"starting zenohd and {k} one-worker instances")
        with ZenohRouter() as router, ExitStack() as stack:
            for i in range(k):
                stack.enter_context(self.service(1, mode="client", listen=(), connect=(router.endpoint,),
                                                 instance=f"i{i}"))
            client = stack.enter_context(self.client(router.endpoint))
            self.throughput(client, f"{k} instances × 1 worker, zenohd", workers=k, instances=k, warm=True)


def run_service_suite(name: str, data: Path | None, repeats: int, seed: int, cfg: ServiceBenchConfig,
                      say: Callable[[str], None], advance: Callable[[], None]) -> SuiteResult:
    """Run the suite (see the module docstring); a phase that fails is a note, the others run."""
    settings: dict[str, Any] = {"config": cfg.model_dump(mode="json")}
    why = _zenoh_unusable()
    if why is not None:
        return SuiteResult(name, ("scanreg",), (), (), (), (), why, settings)
    bench = _Bench(cfg, repeats, seed, say, advance)
    say(f"loading {SERVICE_PAIR}")
    pair, dataset, what = _load_pair(data, seed, cfg.max_points)
    bench.pair = pair
    info = PairInfo(name, dataset, SERVICE_PAIR, int(pair.source.shape[0]), int(pair.target.shape[0]),
                    pair.rot_tol_deg, pair.trans_tol, what)
    voxel = bench.in_process()
    phases: tuple[Callable[[], object], ...] = (lambda: bench.through_service(voxel), bench.more_workers,
                                                bench.behind_a_router)
    for phase in phases:
        try:
            phase()
        except Exception as exc:  # noqa: BLE001 - a phase that fails is reported, the others still run
            log.warning("service suite: %s", exc, exc_info=True)
            bench.notes.append(f"a phase failed: {type(exc).__name__}: {' '.join(str(exc).split())}")
    settings["figures"] = bench.figures
    return SuiteResult(name, ("scanreg",), (info,), (), (), tuple(bench.notes), None, settings)
