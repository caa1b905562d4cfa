"""Running a benchmark: every selected method on every case of every selected suite, in one
process, judged against the ground truth.

Per registration pair: each method not yet called in this process first runs once on the
pair undisplaced (the warm-up: numba's compile or cache load, first-call costs; reported on its
own, never in the statistics); then every method runs on each of the ``repeats`` displaced
copies, in registry order. The engine suite warms its methods up on tiny problems. Reading
and simulating pairs happens before, outside every timing. The service suite
(:mod:`~registration.bench.service`) times scanreg through the zenoh service instead. Progress
goes to the callback; the library prints nothing.
"""

from __future__ import annotations

import datetime as dt
import functools
import gc
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import InvalidInputError, raise_interrupt
from ..pairs import Pair
from .engine import (
    EngineConfig,
    PlaneCase,
    describe_problem,
    engine_problem_names,
    engine_warmup_cases,
    problem_cases,
    problem_info,
)
from .kiss_worker import KissMatcherProcess
from .machine import CpuSnapshot, describe_machine, other_cpu_seconds
from .methods import METHODS, CaseContext, RerunSink, Selection, select_methods
from .options import BenchOptions, check_rerun, default_data_dir
from .results import BenchProgress, BenchResult, Estimate, PairInfo, ProgressCallback, Run, SuiteResult
from .service import SERVICE_PAIR, ServiceBenchConfig, planned_requests, run_service_suite
from .suites import (
    SYNTHETIC_BASELINES,
    SYNTHETIC_OVERLAPS,
    BenchPair,
    Case,
    PairCase,
    SyntheticPairs,
    load_real_pair,
    pair_cases,
    real_pair_names,
    synthetic_pair_names,
    warmup_case,
)

__all__ = ["run_benchmark"]

log = logging.getLogger(__name__)


@dataclass
class _Plan:
    suite: str
    methods: tuple[str, ...]
    pairs: tuple[str, ...]
    skipped: str | None = None
    notes: list[str] = field(default_factory=list)


class _Progress:
    def __init__(self, callback: ProgressCallback | None) -> None:
        self.callback = callback
        self.done = 0
        self.total = 0
        self.suite = ""

    def say(self, message: str) -> None:
        if self.callback is not None:
            self.callback(BenchProgress(self.done, max(self.total, self.done), self.suite, message))

    def advance(self) -> None:
        self.done += 1


def _suite_methods(suite: str, selection: Selection) -> tuple[str, ...]:
    if suite == "service":  # scanreg itself, through the service
        return ("scanreg",) if "scanreg" in selection.methods else ()
    return tuple(m for m in selection.methods if suite in METHODS[m].suites)


def _plan(
    options: BenchOptions, selection: Selection, data: Path | None, engine: EngineConfig
) -> list[_Plan]:
    known = {
        "real": real_pair_names(),
        "synthetic": synthetic_pair_names(),
        "engine": engine_problem_names(engine),
        "service": (SERVICE_PAIR,),
    }
    if options.pairs is not None:
        everywhere = [n for s in options.suites for n in known[s]]
        unknown = [n for n in options.pairs if n not in everywhere]
        if unknown:
            msg = (
                f"unknown pair(s) {', '.join(map(repr, unknown))} for suite {options.suite}; known: "
                f"{', '.join(everywhere)}"
            )
            raise InvalidInputError(msg)
    plans = []
    for suite in options.suites:
        names = tuple(n for n in known[suite] if options.pairs is None or n in options.pairs)
        plan = _Plan(suite, _suite_methods(suite, selection), names)
        if suite == "real" and (data is None or not data.is_dir()):
            where = (
                f"no data folder at {data}"
                if data is not None
                else ("no data folder (no --data, SCANREG_SHARED_DATA unset, no ../shared/data here)")
            )
            plan.skipped = f"{where}: the real suite needs the shared data folder (see --data)"
        elif not names:
            plan.skipped = "no pair of this suite was selected (--pairs)"
        elif not plan.methods:
            plan.skipped = "none of the selected methods runs in this suite"
        plans.append(plan)
    return plans


def _planned_runs(plans: list[_Plan], repeats: int, engine: EngineConfig, service: ServiceBenchConfig) -> int:
    total, warmed = 0, set[str]()
    for p in plans:
        if p.skipped:
            continue
        if p.suite == "service":
            total += planned_requests(service, repeats)
        elif p.suite == "engine":
            plane = [m for m in p.methods if METHODS[m].run_plane is not None]
            rigid = [m for m in p.methods if METHODS[m].run_rigid is not None]
            n_plane = sum(n == "plane" for n in p.pairs)
            n_rigid = len(p.pairs) - n_plane
            total += len(plane) * (min(n_plane, 1) + repeats * n_plane) + len(rigid) * (
                min(n_rigid, 1) + repeats * n_rigid
            )
        else:
            total += len(set(p.methods) - warmed) + repeats * len(p.pairs) * len(p.methods)
            warmed |= set(p.methods)
    return total


def _attempt(method: str, case: Case, fn: Callable[[], Estimate]) -> Run:
    """Run ``fn`` and judge its estimate; anything it raises is a failed run with the message."""
    gc.collect()
    t0 = time.perf_counter()
    try:
        est = fn()
    except Exception as exc:  # noqa: BLE001 - every failure of a method is a result to report
        raise_interrupt(exc)  # but a Ctrl-C that compiled code turned into an error ends the run
        wall = time.perf_counter() - t0
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())
        log.warning("%s %s #%d: %s raised %s", case.suite, case.pair, case.trial, method, msg)
        return Run(
            case.suite,
            case.dataset,
            case.pair,
            case.trial,
            method,
            case.seed,
            False,
            None,
            None,
            None,
            {"total": wall},
            (),
            msg,
            {},
        )
    wall = time.perf_counter() - t0
    timings = dict(est.timings)
    timings.setdefault("total", wall)
    rot, trans = (float(e) for e in case.errors(est.model))
    ok = bool(rot < case.rot_tol_deg and trans < case.trans_tol)
    valid = None if est.valid is None else bool(est.valid)
    log.info(
        "%s %s #%d: %s %s (%.3g deg, %.3g), %.3g s",
        case.suite,
        case.pair,
        case.trial,
        method,
        "ok" if ok else "failed",
        rot,
        trans,
        timings["total"],
    )
    return Run(
        case.suite,
        case.dataset,
        case.pair,
        case.trial,
        method,
        case.seed,
        ok,
        valid,
        rot,
        trans,
        timings,
        est.notes,
        None,
        dict(est.extra),
    )


def _pair_runner(method: str, case: PairCase, ctx: CaseContext) -> Callable[[], Estimate]:
    fn = METHODS[method].run_pair
    assert fn is not None
    return lambda: fn(case, ctx)


def _run_pair_suite(
    plan: _Plan,
    options: BenchOptions,
    data: Path | None,
    kiss: KissMatcherProcess | None,
    progress: _Progress,
    warmed: set[str],
) -> SuiteResult:
    loader: Callable[[str], BenchPair]
    settings: dict[str, object]
    if plan.suite == "real":
        assert data is not None
        cache: dict[str, Pair] = {}  # base pairs, for their variants
        loader = functools.partial(load_real_pair, data, cache=cache)
        verb, settings = "loading", {"data": str(data)}
    else:
        sim = SyntheticPairs(options.seed)
        loader, verb = sim.load, "simulating"
        settings = {
            "baselines_m": list(SYNTHETIC_BASELINES),
            "overlaps": list(SYNTHETIC_OVERLAPS),
            "scene_seed": options.seed,
        }
    infos: list[PairInfo] = []
    runs: list[Run] = []
    warm: list[Run] = []
    per_pair = options.repeats * len(plan.methods)
    rerun = None
    if options.rerun is not None or options.rerun_connect is not None:
        rerun = RerunSink(options.rerun, options.rerun_connect, options.rerun_failures)
    for name in plan.pairs:
        progress.say(f"{verb} {name}")
        try:
            bp = loader(name)
        except Exception as exc:  # noqa: BLE001 - a pair that cannot be read is a note, not the end
            raise_interrupt(exc)
            plan.notes.append(f"pair `{name}` not loaded: {type(exc).__name__}: {exc}")
            log.warning("pair %s not loaded: %s", name, exc)
            progress.total -= per_pair
            continue
        p = bp.pair
        infos.append(
            PairInfo(
                plan.suite,
                bp.dataset,
                p.name,
                int(p.source.shape[0]),
                int(p.target.shape[0]),
                p.rot_tol_deg,
                p.trans_tol,
                bp.description,
            )
        )
        pending = [m for m in plan.methods if m not in warmed]
        if pending:
            case = warmup_case(bp, options.seed)
            ctx = CaseContext(case, kiss)
            for m in pending:
                progress.say(f"{name} warm-up: {m}")
                warm.append(_attempt(m, case, _pair_runner(m, case, ctx)))
                warmed.add(m)
                progress.advance()
        for case in pair_cases(bp, options.repeats, options.seed):
            ctx = CaseContext(case, kiss, rerun)
            for m in plan.methods:
                progress.say(f"{name} #{case.trial + 1}/{options.repeats}: {m}")
                runs.append(_attempt(m, case, _pair_runner(m, case, ctx)))
                progress.advance()
    return SuiteResult(
        plan.suite, plan.methods, tuple(infos), tuple(runs), tuple(warm), tuple(plan.notes), None, settings
    )


def _engine_runner(method: str, case: Case) -> Callable[[], Estimate] | None:
    m = METHODS[method]
    if isinstance(case, PlaneCase):
        plane = m.run_plane
        return None if plane is None else (lambda: plane(case))
    rigid = m.run_rigid
    return None if rigid is None else (lambda: rigid(case))  # type: ignore[arg-type]


def _run_engine_suite(
    plan: _Plan, options: BenchOptions, cfg: EngineConfig, progress: _Progress
) -> SuiteResult:
    warm: list[Run] = []
    kinds = {n.split("_")[0] for n in plan.pairs}  # "plane", "rigid"
    for case in engine_warmup_cases(cfg):
        if case.pair not in kinds:
            continue
        for m in plan.methods:
            fn = _engine_runner(m, case)
            if fn is not None:
                progress.say(f"warm-up on a tiny {case.pair} problem: {m}")
                warm.append(_attempt(m, case, fn))
                progress.advance()
    infos: list[PairInfo] = []
    runs: list[Run] = []
    for name in plan.pairs:
        progress.say(f"generating {name}")
        cases = problem_cases(cfg, name, options.repeats, options.seed)
        n, inliers, line = problem_info(cases[0])
        infos.append(
            PairInfo(
                "engine",
                cases[0].dataset,
                name,
                n,
                inliers,
                cases[0].rot_tol_deg,
                cases[0].trans_tol,
                f"{describe_problem(cfg, name)}; {line}",
            )
        )
        for case in cases:
            for m in plan.methods:
                fn = _engine_runner(m, case)
                if fn is not None:
                    progress.say(f"{name} #{case.trial + 1}/{options.repeats}: {m}")
                    runs.append(_attempt(m, case, fn))
                    progress.advance()
    return SuiteResult(
        "engine",
        plan.methods,
        tuple(infos),
        tuple(runs),
        tuple(warm),
        tuple(plan.notes),
        None,
        {"config": cfg.model_dump()},
    )


def run_benchmark(
    options: BenchOptions,
    progress: ProgressCallback | None = None,
    *,
    engine: EngineConfig | None = None,
    service: ServiceBenchConfig | None = None,
) -> BenchResult:
    """Run the benchmark ``options`` describe; ``progress`` is called before each run (and
    each pair's loading) with the runs done so far. ``engine`` and ``service`` override the
    engine and service suites' sizes (the command line uses the defaults). Raises
    :class:`InvalidInputError` for unknown
    pair names (suite and method names are checked by :class:`BenchOptions`); a failing
    method, pair or missing data folder is recorded in the result instead."""
    from ..robust import warmup

    check_rerun(options)
    engine = engine or EngineConfig()
    service = service or ServiceBenchConfig()
    selection = select_methods(options.methods)
    data = options.data if options.data is not None else default_data_dir()
    plans = _plan(options, selection, data, engine)
    prog = _Progress(progress)
    prog.total = _planned_runs(plans, options.repeats, engine, service)
    prog.say("loading the engine's kernels")
    started = dt.datetime.now(dt.UTC)
    start = CpuSnapshot.take()
    kernels = warmup()
    needs_kiss = any(m.startswith("kiss-matcher") for m in selection.methods)
    kiss = KissMatcherProcess() if needs_kiss else None
    results: list[SuiteResult] = []
    warmed: set[str] = set()
    try:
        for plan in plans:
            prog.suite = plan.suite
            if plan.skipped is not None:
                log.warning("suite %s skipped: %s", plan.suite, plan.skipped)
                results.append(
                    SuiteResult(plan.suite, plan.methods, (), (), (), tuple(plan.notes), plan.skipped)
                )
            elif plan.suite == "engine":
                results.append(_run_engine_suite(plan, options, engine, prog))
            elif plan.suite == "service":
                results.append(
                    run_service_suite(
                        plan.suite, data, options.repeats, options.seed, service, prog.say, prog.advance
                    )
                )
            else:
                results.append(_run_pair_suite(plan, options, data, kiss, prog, warmed))
    finally:
        if kiss is not None:
            kiss.close()
    end = CpuSnapshot.take()
    machine = describe_machine()  # at the end: numba's threading layer is known once a parallel kernel ran
    prog.total = prog.done
    prog.say("done")
    return BenchResult(
        options=options,
        command=options.command(),
        machine=machine,
        methods=tuple(m for m in selection.methods if any(m in p.methods for p in plans)),
        skipped_methods=dict(selection.skipped),
        added_methods=selection.added,
        suites=tuple(results),
        kernels_warmup=kernels,
        started=started,
        wall=end.wall - start.wall,
        other_cpu_seconds=other_cpu_seconds(start, end),
        load_start=start.load,
        load_end=end.load,
        data_dir=str(data) if data is not None else None,
    )
