"""What a benchmark produces: a method's estimate, one judged run (a row of ``results.json``),
the progress events, the result of a suite and of the whole benchmark, and the statistics the
report takes over runs."""

from __future__ import annotations

import datetime as dt
import math
import statistics
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from .machine import Machine
    from .options import BenchOptions

__all__ = [
    "STAGES",
    "Estimate",
    "Run",
    "PairInfo",
    "SuiteResult",
    "BenchResult",
    "BenchProgress",
    "ProgressCallback",
    "median",
    "percentile",
    "stage_median",
    "successes",
]

FloatArray = NDArray[np.float64]

# Stages a method may time, in pipeline order (besides "total", the whole call).
STAGES = ("preprocess", "features", "matching", "global", "refine", "validate")


@dataclass(frozen=True, eq=False)
class Estimate:
    """What a method returned.

    ``model`` is a 4x4 ``T_target_source`` (registration, rigid transforms) or a plane
    ``(a, b, c, d)`` with a unit normal; ``timings`` seconds per stage (the harness adds
    ``total``, the wall clock of the call, when the method does not give it); ``valid`` the
    method's own verdict on its result, None where it has none; ``notes`` short remarks for the
    report; ``extra`` numbers the report or a goal uses (iterations, inliers, voxel size).
    """

    model: FloatArray
    timings: dict[str, float]
    valid: bool | None = None
    notes: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Run:
    """One method on one case (a pair and a trial): a row of ``results.json``.

    ``trial`` is -1 for the warm-up run. ``rotation_error_deg`` and ``translation_error`` (scan
    units) are None when the method raised or crashed (``error`` then holds the message); a
    non-finite estimate counts as 180 degrees and an infinite translation error (null in
    JSON). ``success``: both errors below the case's tolerances.
    """

    suite: str
    dataset: str
    pair: str
    trial: int
    method: str
    seed: int
    success: bool
    valid: bool | None
    rotation_error_deg: float | None
    translation_error: float | None
    timings: dict[str, float]
    notes: tuple[str, ...] = ()
    error: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def returned(self) -> bool:
        """The method returned an estimate (its times are then those of a complete run)."""
        return self.error is None

    @property
    def rot(self) -> float:
        """Rotation error for statistics: a run that raised counts as 180 degrees."""
        return 180.0 if self.rotation_error_deg is None else self.rotation_error_deg

    @property
    def trans(self) -> float:
        """Translation error for statistics: a run that raised counts as infinite."""
        return math.inf if self.translation_error is None else self.translation_error

    def to_json(self) -> dict[str, Any]:
        def num(x: float | None) -> float | None:
            return x if x is not None and math.isfinite(x) else None

        return {
            "suite": self.suite,
            "dataset": self.dataset,
            "pair": self.pair,
            "trial": self.trial,
            "method": self.method,
            "seed": self.seed,
            "success": self.success,
            "valid": self.valid,
            "rotation_error_deg": num(self.rotation_error_deg),
            "translation_error": num(self.translation_error),
            "timings": dict(self.timings),
            "notes": list(self.notes),
            "error": self.error,
            "extra": _jsonable(self.extra),
        }


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


@dataclass(frozen=True)
class PairInfo:
    """A pair as the report describes it; for an engine problem ``source_points`` is the
    number of points (or correspondences) and ``target_points`` that of true inliers."""

    suite: str
    dataset: str
    name: str
    source_points: int
    target_points: int
    rot_tol_deg: float
    trans_tol: float
    description: str = ""


@dataclass(frozen=True)
class SuiteResult:
    """One suite's runs. ``skipped`` says why the suite did not run at all (e.g. no data folder);
    ``notes`` what else the reader must know (pairs that could not be loaded, ...)."""

    name: str
    methods: tuple[str, ...]
    pairs: tuple[PairInfo, ...]
    runs: tuple[Run, ...]
    warmup: tuple[Run, ...] = ()
    notes: tuple[str, ...] = ()
    skipped: str | None = None
    settings: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class BenchResult:
    """Everything one ``scanreg bench`` run measured, with the machine it ran on."""

    options: BenchOptions
    command: str
    machine: Machine
    methods: tuple[str, ...]  # that ran in at least one of the selected suites
    skipped_methods: dict[str, str]
    added_methods: tuple[str, ...]
    suites: tuple[SuiteResult, ...]
    kernels_warmup: float
    started: dt.datetime
    wall: float
    other_cpu_seconds: float | None
    load_start: tuple[float, float, float]
    load_end: tuple[float, float, float]
    data_dir: str | None

    @property
    def runs(self) -> tuple[Run, ...]:
        return tuple(r for s in self.suites for r in s.runs)


@dataclass(frozen=True)
class BenchProgress:
    """``done`` of ``total`` runs finished; ``message`` says what runs (or loads) now."""

    done: int
    total: int
    suite: str
    message: str


ProgressCallback = Callable[[BenchProgress], None]


# Statistics over runs ----------------------------------------------------------------------


def median(xs: Iterable[float]) -> float:
    """Median, NaN for no values; infinite values count (as the largest)."""
    v = list(xs)
    return float(statistics.median(v)) if v else math.nan


def percentile(xs: Iterable[float], q: float) -> float:
    """``q``-th percentile (linear interpolation), NaN for no values; infinite values count."""
    v = sorted(xs)
    if not v:
        return math.nan
    pos = (len(v) - 1) * q / 100.0
    lo, hi = math.floor(pos), math.ceil(pos)
    if lo == hi or v[lo] == v[hi]:
        return float(v[lo])
    if math.isinf(v[hi]):
        return math.inf
    return float(v[lo] + (v[hi] - v[lo]) * (pos - lo))


def stage_median(runs: Sequence[Run], stage: str) -> float:
    """Median time of ``stage`` over the runs that returned and timed it."""
    return median(r.timings[stage] for r in runs if r.returned and stage in r.timings)


def successes(runs: Sequence[Run]) -> int:
    return sum(r.success for r in runs)
