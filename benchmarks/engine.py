"""Side-by-side benchmark of scanreg's RANSAC engine against Open3D and scikit-learn.

Run from the repository root (one heavy benchmark process at a time, on an idle machine)::

    .venv/bin/python benchmarks/engine.py --out BENCHMARKS.md   # full size, a few minutes
    .venv/bin/python benchmarks/engine.py --quick                # reduced sizes, markdown on stdout

Everything runs in one process and every peer sees the same data:

1. Plane fitting (default 1.2 M points, 85 % outliers, 1 cm noise, threshold 3 cm): scanreg
   ``fit_plane`` vs Open3D ``PointCloud.segment_plane`` vs scikit-learn ``RANSACRegressor``.
   scikit-learn regresses one coordinate on the other two and measures residuals along that
   axis; to make its inlier band the same slab as the others' it regresses the coordinate on
   which the *true* normal is largest and divides the threshold by that normal component (an
   advantage the other methods do not get: they are not told the plane's orientation).
2. Rigid transform from correspondences (5,000, 95 % outliers, 1 cm noise) over ``--seeds``
   seeds: scanreg ``estimate_rigid_transform`` vs Open3D
   ``registration_ransac_based_on_correspondence`` with the same edge-length pre-test.
3. Scaling tables for scanreg alone (plane time vs size and vs outlier ratio; rigid time vs
   outlier ratio).
4. How many iterations the peers actually run, estimated from timings with capped iteration
   counts (neither peer reports it).

``warmup()`` is called first and its time (numba compile or cache load) reported on its own;
each peer also gets one warm-up call on a tiny problem (reported, never in the tables). Timings
are wall-clock
``time.perf_counter()`` around the fitting call only: building Open3D point clouds and
correspondence vectors from the numpy arrays happens outside the timed region. No result is
hard-coded; every number in the report comes from the run. The header records the machine,
the library versions, how much CPU other processes took during the run (with a warning when
they competed for it) and the exact command.

Options: ``--out FILE`` (markdown; stdout by default), ``--repeats K`` (plane repeats, 3),
``--seeds S`` (rigid seeds, 10), ``--quick``, ``--skip-sklearn``, ``--sklearn-max-trials``
(10,000), ``--sklearn-repeats`` (1 at full size), ``--plane-points N`` (override the headline
size, e.g. for a tiny smoke test of the full-size code path), ``--plane-threshold``,
``--rigid-threshold``; see ``--help``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import gc
import math
import os
import platform
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numba
import numpy as np
import open3d as o3d
import scipy
import sklearn
from numpy.typing import NDArray
from sklearn.linear_model import LinearRegression, RANSACRegressor

import registration
from registration import estimate_rigid_transform, fit_plane, synthetic
from registration.errors import ScanregError

from registration.robust import warmup
from bench_common import (  # the scripts' shared report helpers (this folder is on sys.path)
    RELEVANT_ENV,
    CpuSnapshot,
    _cpu_model,
    _git_revision,
    _memory_gib,
    _physical_cores,
    fmt_num,
    fmt_ratio,
    fmt_time,
    interference,
    median,
    pose_errors,
    reproduce_command,
    table,
)

FloatArray = NDArray[np.float64]
T = TypeVar("T")
O3DReg = o3d.pipelines.registration

# Goals the report checks against.
PLANE_SPEEDUP_GOAL = 10.0
RIGID_SPEEDUP_GOAL = 10.0
# "Equal accuracy" for planes: scanreg's median normal error may exceed Open3D's by at most
# this many degrees, and its inlier recount must reach this fraction of Open3D's.
ANGLE_TOLERANCE_DEG = 0.01
RECOUNT_FRACTION = 0.995
# Rigid success: both errors below these bounds against the true transform.
SUCCESS_ROT_DEG = 2.0
SUCCESS_TRANS_M = 0.05


# --------------------------------------------------------------------------------------------
# Configuration


@dataclass(frozen=True)
class Config:
    """Every knob of one benchmark run (sizes depend on ``--quick``)."""

    quick: bool
    repeats: int
    seeds: int
    plane_points: int
    plane_threshold: float
    rigid_threshold: float
    sklearn: bool
    sklearn_max_trials: int
    sklearn_repeats: int
    scaling_sizes: tuple[int, ...]
    scaling_ratio_points: int
    plane_outliers: float = 0.85
    plane_noise: float = 0.01
    plane_extent: float = 10.0
    plane_data_seed: int = 0
    rigid_points: int = 5000
    rigid_outliers: float = 0.95
    rigid_noise: float = 0.01
    edge_ratio: float = 0.9
    confidence: float = 0.999
    max_iterations: int = 100_000
    scaling_ratios: tuple[float, ...] = (0.5, 0.8, 0.9, 0.95)
    rigid_ratios: tuple[float, ...] = (0.8, 0.9, 0.95, 0.98)
    # Capped runs used to estimate the peers' per-iteration cost.
    o3d_plane_caps: tuple[int, int] = (100, 400)
    o3d_rigid_caps: tuple[int, int] = (10_000, 40_000)


def parse_args(argv: Sequence[str] | None = None) -> tuple[argparse.Namespace, Config]:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=None, help="write the markdown report here (default: stdout)")
    p.add_argument("--repeats", type=int, default=3,
                   help="repeats per plane configuration, median reported (default 3)")
    p.add_argument("--seeds", type=int, default=10,
                   help="seeds for the rigid-transform benchmarks (default 10)")
    p.add_argument("--quick", action="store_true",
                   help="reduced sizes for a fast check (200k-point headline plane, scaling up to 200k)")
    p.add_argument("--skip-sklearn", action="store_true",
                   help="leave scikit-learn out of the plane benchmark")
    p.add_argument("--sklearn-max-trials", type=int, default=10_000,
                   help="scikit-learn max_trials (default 10,000; its stop_probability usually stops it "
                        "far earlier)")
    p.add_argument("--sklearn-repeats", type=int, default=None,
                   help="scikit-learn repeats (default: 1 at full size, where one run takes about a minute; "
                        "--repeats with --quick)")
    p.add_argument("--plane-points", type=int, default=None,
                   help="override the headline plane size (default 1,200,000; 200,000 with --quick)")
    p.add_argument("--plane-threshold", type=float, default=0.03,
                   help="plane inlier distance in m (default 0.03)")
    p.add_argument("--rigid-threshold", type=float, default=0.04,
                   help="rigid inlier distance in m (default 0.04)")
    a = p.parse_args(argv)
    for name in ("repeats", "seeds", "sklearn_max_trials"):
        if getattr(a, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1")
    if a.plane_points is not None and a.plane_points < 100:
        p.error("--plane-points must be at least 100")
    sk_repeats = a.sklearn_repeats if a.sklearn_repeats is not None else (a.repeats if a.quick else 1)
    cfg = Config(
        quick=a.quick,
        repeats=a.repeats,
        seeds=a.seeds,
        plane_points=a.plane_points or (200_000 if a.quick else 1_200_000),
        plane_threshold=a.plane_threshold,
        rigid_threshold=a.rigid_threshold,
        sklearn=not a.skip_sklearn,
        sklearn_max_trials=a.sklearn_max_trials,
        sklearn_repeats=max(1, sk_repeats),
        scaling_sizes=(10_000, 100_000, 200_000) if a.quick else (10_000, 100_000, 1_000_000),
        scaling_ratio_points=100_000,
    )
    return a, cfg


# --------------------------------------------------------------------------------------------
# Small helpers


def log(msg: str) -> None:
    print(f"[engine-bench] {msg}", file=sys.stderr, flush=True)


def timed(fn: Callable[[], T]) -> tuple[T, float]:
    gc.collect()
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def timed_or_error(fn: Callable[[], T], errors: tuple[type[Exception], ...]) -> tuple[T | Exception, float]:
    """Like :func:`timed`, but an expected failure is returned (and timed) instead of raised."""
    gc.collect()
    t0 = time.perf_counter()
    try:
        out: T | Exception = fn()
    except errors as e:
        out = e
    return out, time.perf_counter() - t0


def fmt_int(x: float | None) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{round(x):,}"


def unit_plane(plane: Sequence[float]) -> FloatArray:
    p = np.asarray(plane, dtype=np.float64)
    norm = float(np.linalg.norm(p[:3]))
    return p / norm if norm > 0 and np.isfinite(p).all() else np.full(4, np.nan)


def normal_error_deg(plane: FloatArray, truth: FloatArray) -> float:
    """Angle between the fitted and the true normal, ignoring sign (90 for no plane)."""
    if not np.isfinite(plane).all():
        return 90.0
    c = abs(float(plane[:3] @ truth[:3]))
    return math.degrees(math.acos(min(1.0, c)))


def recount(points: FloatArray, plane: FloatArray, threshold: float) -> int:
    """Points within ``threshold`` (orthogonal distance) of ``plane``: the same yardstick for all."""
    if not np.isfinite(plane).all():
        return 0
    return int(np.count_nonzero(np.abs(points @ plane[:3] + plane[3]) <= threshold))


def ransac_bound(inlier_ratio: float, sample_size: int, confidence: float) -> float:
    """Iterations the textbook adaptive bound asks for at this inlier ratio."""
    w = inlier_ratio**sample_size
    if w <= 0:
        return math.inf
    if w >= 1:
        return 0.0
    return math.log(1.0 - confidence) / math.log1p(-w)


# --------------------------------------------------------------------------------------------
# Machine description


def machine_header(cfg: Config, started: dt.datetime, start: CpuSnapshot, end: CpuSnapshot) -> list[str]:
    mem = _memory_gib()
    phys = _physical_cores()
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count() or 0
    try:
        layer = numba.threading_layer()
    except ValueError:
        layer = "not initialised"
    env = ", ".join(f"{k}={os.environ[k]}" for k in RELEVANT_ENV if k in os.environ) or "none set"
    load_start, load_end = start.load, end.load
    other = interference(start, end)
    wall = end.wall - start.wall
    share = other / (wall * max(usable, 1)) if other is not None and wall > 0 else None
    lines = [
        "# scanreg RANSAC engine vs peers",
        "",
        f"- Date: {started.isoformat(timespec='seconds')}",
        f"- CPU: {_cpu_model()}; {os.cpu_count()} logical CPUs"
        + (f", {phys} physical cores" if phys else "") + f", {usable} usable by this process",
        f"- Memory: {mem:.1f} GiB" if mem is not None else "- Memory: unknown",
        "- Load average (1/5/15 min) at start: " + " / ".join(f"{x:.2f}" for x in load_start)
        + "; at end: " + " / ".join(f"{x:.2f}" for x in load_end),
        f"- OS: {platform.platform()}",
        f"- Python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"numba {numba.__version__} (threading layer {layer}, {numba.get_num_threads()} threads), "
        f"open3d {o3d.__version__}, scikit-learn {sklearn.__version__}, scanreg {registration.__version__}",
        f"- Threading/JIT environment variables: {env}",
        f"- scanreg revision: {_git_revision()}",
        f"- Mode: {'quick (reduced sizes)' if cfg.quick else 'full size'}",
        (f"- Other processes used {other:.1f} CPU-s during the {wall:.0f} s run "
         f"({share:.0%} of the machine's {usable} CPUs)" if other is not None and share is not None
         else "- CPU use by other processes: unknown"),
    ]
    if share is not None and share > 0.05:
        lines += [
            "",
            f"> **Warning:** other processes used {share:.0%} of the CPUs during this run, so the engines "
            "competed with them and these timings are pessimistic and noisy (multi-threaded kernels "
            "suffer most). Rerun on an idle machine before quoting them.",
        ]
    lines += [
        "",
        "Reproduce (from the repository root):",
        "",
        "```",
        reproduce_command(),
        "```",
        "",
        "Times are wall-clock medians of the fitting call alone (converting numpy arrays to Open3D "
        "types is done beforehand, outside the timed region), measured after every engine was warmed "
        "up on a tiny problem. Ratios are a peer's median time divided by scanreg's (higher means "
        "scanreg is faster).",
    ]
    return lines


# --------------------------------------------------------------------------------------------
# 0. Warm-up


@dataclass(frozen=True)
class Warmup:
    scanreg: float
    open3d_plane: float
    open3d_rigid: float
    sklearn: float | None


def run_warmup(cfg: Config) -> Warmup:
    log("warming up scanreg kernels")
    scan = warmup()
    tiny = synthetic.plane_points(2000, 0.5, 0.01, seed=1)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tiny.data))
    o3d.utility.random.seed(0)
    _, t_plane = timed(lambda: pcd.segment_plane(0.03, 3, 100, 0.999))
    c = synthetic.correspondences(200, 0.5, 0.01, seed=1)
    src, tgt, corr = _o3d_correspondence_inputs(c.data)
    _, t_rigid = timed(lambda: _o3d_rigid_call(src, tgt, corr, 0.04, cfg.edge_ratio, 1000, cfg.confidence))
    t_sk: float | None = None
    if cfg.sklearn:
        reg = RANSACRegressor(LinearRegression(), residual_threshold=0.03, max_trials=50, random_state=0)
        _, t_sk = timed(lambda: reg.fit(tiny.data[:, :2], tiny.data[:, 2]))
    return Warmup(scan, t_plane, t_rigid, t_sk)


def render_warmup(w: Warmup) -> list[str]:
    rows = [
        ["scanreg `warmup()` (numba compile, or load from numba's on-disk cache)", fmt_time(w.scanreg)],
        ["Open3D `segment_plane`, first call on 2,000 points", fmt_time(w.open3d_plane)],
        ["Open3D `registration_ransac_based_on_correspondence`, first call on 200 pairs",
         fmt_time(w.open3d_rigid)],
    ]
    if w.sklearn is not None:
        rows.append(["scikit-learn `RANSACRegressor`, first call on 2,000 points", fmt_time(w.sklearn)])
    return [
        "## First call (compile / load)",
        "",
        *table(["What", "Time"], rows),
        "",
        "Not a goal; scanreg pays this once per process (an empty numba cache means compiling, a warm "
        "cache means loading). None of the timings below include it.",
    ]


# --------------------------------------------------------------------------------------------
# 1. Plane fitting


@dataclass(frozen=True)
class PlaneFit:
    seconds: float
    plane: FloatArray  # (a, b, c, d) with a unit normal; NaN when the method failed
    reported_inliers: int
    iterations: int | None
    capped: bool = False  # stopped at its iteration cap
    failed: bool = False  # raised instead of returning a plane (its time is still counted)


@dataclass(frozen=True)
class PlaneRow:
    method: str
    runs: int
    seconds: float
    angle_deg: float
    reported_inliers: float
    recount: float
    iterations: float | None
    note: str


def scanreg_plane(points: FloatArray, thr: float, cfg: Config, seed: int) -> PlaneFit:
    r, s = timed_or_error(lambda: fit_plane(points, thr, method="msac", confidence=cfg.confidence,
                                            max_iterations=cfg.max_iterations, seed=seed), (ScanregError,))
    if isinstance(r, Exception):
        return PlaneFit(s, np.full(4, np.nan), 0, None, failed=True)
    return PlaneFit(s, unit_plane(r.model), r.num_inliers, r.num_iterations,
                    r.stop_reason.value == "max_iterations")


def open3d_plane(pcd: o3d.geometry.PointCloud, thr: float, cfg: Config, seed: int,
                 num_iterations: int | None = None) -> PlaneFit:
    o3d.utility.random.seed(seed)
    its = cfg.max_iterations if num_iterations is None else num_iterations
    (model, inliers), s = timed(lambda: pcd.segment_plane(distance_threshold=thr, ransac_n=3,
                                                          num_iterations=its, probability=cfg.confidence))
    return PlaneFit(s, unit_plane(model), len(inliers), None)


def sklearn_plane(points: FloatArray, axis: int, thr: float, cfg: Config, seed: int) -> PlaneFit:
    """Regress coordinate ``axis`` on the other two; ``thr`` is along ``axis``."""
    others = [i for i in range(3) if i != axis]
    x, y = points[:, others], points[:, axis]
    reg = RANSACRegressor(LinearRegression(), min_samples=3, residual_threshold=thr,
                          stop_probability=cfg.confidence, max_trials=cfg.sklearn_max_trials,
                          random_state=seed)
    out, s = timed_or_error(lambda: reg.fit(x, y), (ValueError,))  # ValueError: no consensus set
    if isinstance(out, Exception):
        return PlaneFit(s, np.full(4, np.nan), 0, None, failed=True)
    coef = reg.estimator_.coef_
    plane = np.zeros(4)
    plane[axis] = 1.0
    plane[others] = -coef
    plane[3] = -float(reg.estimator_.intercept_)
    trials = int(reg.n_trials_)
    return PlaneFit(s, unit_plane(plane), int(np.count_nonzero(reg.inlier_mask_)), trials,
                    trials >= cfg.sklearn_max_trials)


def summarise_plane(method: str, fits: Sequence[PlaneFit], points: FloatArray, truth: FloatArray,
                    thr: float, note: str) -> PlaneRow:
    ok = [f for f in fits if not f.failed]
    its = [f.iterations for f in ok if f.iterations is not None]
    failed = len(fits) - len(ok)
    capped = sum(f.capped for f in ok)
    extra = [note] if note else []
    if failed:
        extra.append(f"{failed} of {len(fits)} runs failed")
    if capped:
        extra.append(f"{capped} of {len(ok)} runs hit the iteration cap")
    return PlaneRow(
        method=method,
        runs=len(fits),
        seconds=median([f.seconds for f in fits]),
        angle_deg=median([normal_error_deg(f.plane, truth) for f in fits]),
        reported_inliers=median([float(f.reported_inliers) for f in fits]),
        recount=median([float(recount(points, f.plane, thr)) for f in fits]),
        iterations=median([float(i) for i in its]) if its else None,
        note="; ".join(extra),
    )


@dataclass(frozen=True)
class PlaneBench:
    n: int
    true_inliers: int
    truth: FloatArray
    threshold: float
    rows: list[PlaneRow]
    sklearn_axis: int | None
    sklearn_threshold: float | None
    o3d_per_iteration: float
    o3d_intercept: float


def bench_plane(cfg: Config) -> PlaneBench:
    thr = cfg.plane_threshold
    log(f"plane: generating {cfg.plane_points:,} points")
    syn = synthetic.plane_points(cfg.plane_points, cfg.plane_outliers, cfg.plane_noise,
                                 extent=cfg.plane_extent, seed=cfg.plane_data_seed)
    pts = syn.data
    truth = unit_plane(np.asarray(syn.model))
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))

    scan: list[PlaneFit] = []
    o3d_fits: list[PlaneFit] = []
    for r in range(cfg.repeats):
        log(f"plane: repeat {r + 1}/{cfg.repeats}: scanreg")
        scan.append(scanreg_plane(pts, thr, cfg, seed=r))
        log(f"plane: repeat {r + 1}/{cfg.repeats}: Open3D segment_plane")
        o3d_fits.append(open3d_plane(pcd, thr, cfg, seed=r))

    rows = [
        summarise_plane("scanreg `fit_plane` (MSAC + SPRT + LO)", scan, pts, truth, thr, ""),
        summarise_plane("Open3D `segment_plane`", o3d_fits, pts, truth, thr,
                        "iterations not reported, see the iteration table"),
    ]
    sk_axis: int | None = None
    sk_thr: float | None = None
    if cfg.sklearn:
        sk_axis = int(np.argmax(np.abs(truth[:3])))
        sk_thr = thr / abs(float(truth[sk_axis]))
        sk: list[PlaneFit] = []
        for r in range(cfg.sklearn_repeats):
            log(f"plane: repeat {r + 1}/{cfg.sklearn_repeats}: scikit-learn RANSACRegressor")
            sk.append(sklearn_plane(pts, sk_axis, sk_thr, cfg, seed=r))
        rows.append(summarise_plane("scikit-learn `RANSACRegressor`", sk, pts, truth, thr,
                                    f"max_trials={cfg.sklearn_max_trials:,}"))

    log("plane: Open3D capped runs (per-iteration cost)")
    lo, hi = cfg.o3d_plane_caps
    t_lo = open3d_plane(pcd, thr, cfg, seed=0, num_iterations=lo).seconds
    t_hi = open3d_plane(pcd, thr, cfg, seed=0, num_iterations=hi).seconds
    per_it = max((t_hi - t_lo) / (hi - lo), 1e-12)
    intercept = t_lo - lo * per_it
    return PlaneBench(cfg.plane_points, int(np.count_nonzero(syn.inlier_mask)), truth, thr, rows,
                      sk_axis, sk_thr, per_it, intercept)


def render_plane(cfg: Config, b: PlaneBench) -> list[str]:
    base = b.rows[0]
    rows = []
    for r in b.rows:
        rows.append([
            r.method, str(r.runs), fmt_time(r.seconds), fmt_ratio(r.seconds / base.seconds),
            fmt_num(r.angle_deg), fmt_int(r.reported_inliers), fmt_int(r.recount),
            fmt_int(r.iterations), r.note or "",
        ])
    lines = [
        f"## Plane fitting: {b.n:,} points, {cfg.plane_outliers:.0%} outliers",
        "",
        f"Synthetic plane (`synthetic.plane_points({b.n}, {cfg.plane_outliers}, {cfg.plane_noise}, "
        f"extent={cfg.plane_extent:g}, seed={cfg.plane_data_seed})`): {b.true_inliers:,} points on a "
        f"random plane with normal ({b.truth[0]:.3f}, {b.truth[1]:.3f}, {b.truth[2]:.3f}) and "
        f"{cfg.plane_noise * 100:g} cm Gaussian noise along it, the rest uniform in a "
        f"{2 * cfg.plane_extent:g} m cube. Threshold {b.threshold * 100:g} cm, confidence "
        f"{cfg.confidence}, at most {cfg.max_iterations:,} iterations; repeat *k* uses seed *k* "
        "(Open3D via `o3d.utility.random.seed`).",
        "",
    ]
    if b.sklearn_axis is not None and b.sklearn_threshold is not None:
        ax = "xyz"[b.sklearn_axis]
        others = "".join(c for c in "xyz" if c != ax)
        lines += [
            f"scikit-learn regresses {ax} on {others[0]}, {others[1]} (`LinearRegression`, `min_samples=3`, "
            f"`stop_probability={cfg.confidence}`, `max_trials={cfg.sklearn_max_trials:,}`), i.e. on "
            f"the axis where the true normal is largest (|n_{ax}| = {abs(b.truth[b.sklearn_axis]):.3f}). "
            f"Its residual is measured along {ax}, so its threshold is {b.threshold * 100:g} cm / "
            f"|n_{ax}| = {b.sklearn_threshold * 100:.2f} cm, which makes its inlier band the same "
            f"{b.threshold * 100:g} cm slab around the true plane. This uses the true orientation, "
            "which the other methods are not given, so it flatters scikit-learn's accuracy slightly. "
            f"It ran {cfg.sklearn_repeats} time(s).",
            "",
        ]
    lines += table(
        ["Method", "Runs", "Median time", "× scanreg", "Normal error (°)", "Inliers (own)",
         f"Within {b.threshold * 100:g} cm of fit", "Iterations", "Notes"],
        rows,
    )
    lines += [
        "",
        f"*Inliers (own)* is each method's own inlier set (scikit-learn's is a vertical band); "
        f"*within {b.threshold * 100:g} cm of fit* recounts, for every method, the points within the "
        f"threshold (orthogonal distance) of the plane it returned. The data hold {b.true_inliers:,} "
        "true inliers (plus the outliers that happen to fall inside the slab).",
        "",
        plane_verdict(b),
    ]
    return lines


def plane_verdict(b: PlaneBench) -> str:
    scan, o3d_row = b.rows[0], b.rows[1]
    ratio = o3d_row.seconds / scan.seconds
    acc = (scan.angle_deg <= o3d_row.angle_deg + ANGLE_TOLERANCE_DEG
           and scan.recount >= RECOUNT_FRACTION * o3d_row.recount)
    met = ratio >= PLANE_SPEEDUP_GOAL and acc
    acc_txt = (f"normal error {fmt_num(scan.angle_deg)}° vs {fmt_num(o3d_row.angle_deg)}°, "
               f"{fmt_int(scan.recount)} vs {fmt_int(o3d_row.recount)} points within the threshold")
    s = (f"**Goal {'met' if met else 'not met'}** (≥{PLANE_SPEEDUP_GOAL:g}× faster than Open3D at equal "
         f"accuracy, i.e. normal error at most {ANGLE_TOLERANCE_DEG}° worse and "
         f"≥{RECOUNT_FRACTION:.1%} of its recount): scanreg is {fmt_ratio(ratio)} faster, {acc_txt}"
         f"{'' if acc else ' (accuracy criterion not met)'}.")
    if len(b.rows) > 2:
        sk = b.rows[2]
        s += f" scikit-learn took {fmt_ratio(sk.seconds / scan.seconds)} scanreg's time."
    return s


# --------------------------------------------------------------------------------------------
# 2. Rigid transform from correspondences


@dataclass(frozen=True)
class RigidFit:
    seconds: float
    rot_deg: float
    trans_m: float
    inliers: int
    iterations: int | None
    stop_reason: str

    @property
    def success(self) -> bool:
        return self.rot_deg < SUCCESS_ROT_DEG and self.trans_m < SUCCESS_TRANS_M


def _o3d_correspondence_inputs(
    data: FloatArray,
) -> tuple[o3d.geometry.PointCloud, o3d.geometry.PointCloud, o3d.utility.Vector2iVector]:
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(data[:, :3])))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(data[:, 3:6])))
    idx = np.arange(data.shape[0], dtype=np.int32)
    corr = o3d.utility.Vector2iVector(np.ascontiguousarray(np.stack([idx, idx], axis=1)))
    return src, tgt, corr


def _o3d_rigid_call(src: o3d.geometry.PointCloud, tgt: o3d.geometry.PointCloud,
                    corr: o3d.utility.Vector2iVector, thr: float, edge_ratio: float,
                    max_iteration: int, confidence: float) -> O3DReg.RegistrationResult:
    return O3DReg.registration_ransac_based_on_correspondence(
        src, tgt, corr, max_correspondence_distance=thr,
        estimation_method=O3DReg.TransformationEstimationPointToPoint(False), ransac_n=3,
        checkers=[O3DReg.CorrespondenceCheckerBasedOnEdgeLength(edge_ratio),
                  O3DReg.CorrespondenceCheckerBasedOnDistance(thr)],
        criteria=O3DReg.RANSACConvergenceCriteria(max_iteration, confidence),
    )


def scanreg_rigid(syn: synthetic.Synthetic, cfg: Config, seed: int) -> RigidFit:
    src, tgt = syn.data[:, :3], syn.data[:, 3:6]
    r, s = timed_or_error(
        lambda: estimate_rigid_transform(src, tgt, cfg.rigid_threshold, confidence=cfg.confidence,
                                         max_iterations=cfg.max_iterations,
                                         edge_length_ratio=cfg.edge_ratio, seed=seed),
        (ScanregError,),
    )
    if isinstance(r, Exception):
        return RigidFit(s, 180.0, math.inf, 0, None, f"raised {type(r).__name__}")
    rot, trans = pose_errors(np.asarray(r.transformation), np.asarray(syn.model))
    return RigidFit(s, rot, trans, r.num_inliers, r.num_iterations, r.stop_reason.value)


def open3d_rigid(syn: synthetic.Synthetic, cfg: Config, seed: int,
                 max_iteration: int | None = None) -> RigidFit:
    src, tgt, corr = _o3d_correspondence_inputs(syn.data)
    o3d.utility.random.seed(seed)
    its = cfg.max_iterations if max_iteration is None else max_iteration
    res, s = timed(lambda: _o3d_rigid_call(src, tgt, corr, cfg.rigid_threshold, cfg.edge_ratio, its,
                                           cfg.confidence))
    rot, trans = pose_errors(np.asarray(res.transformation), np.asarray(syn.model))
    return RigidFit(s, rot, trans, len(res.correspondence_set), None, "")


@dataclass(frozen=True)
class RigidBench:
    seeds: list[int]
    scanreg: list[RigidFit]
    open3d: list[RigidFit]
    true_inliers: list[int]
    o3d_per_iteration: float
    o3d_intercept: float


def bench_rigid(cfg: Config) -> RigidBench:
    seeds = list(range(cfg.seeds))
    scan: list[RigidFit] = []
    o3d_fits: list[RigidFit] = []
    truths: list[int] = []
    datasets: list[synthetic.Synthetic] = []
    for s in seeds:
        syn = synthetic.correspondences(cfg.rigid_points, cfg.rigid_outliers, cfg.rigid_noise, seed=s)
        datasets.append(syn)
        truths.append(int(np.count_nonzero(syn.inlier_mask)))
        log(f"rigid: seed {s}: scanreg, Open3D")
        scan.append(scanreg_rigid(syn, cfg, seed=s))
        o3d_fits.append(open3d_rigid(syn, cfg, seed=s))
    log("rigid: Open3D capped runs (per-iteration cost)")
    lo, hi = cfg.o3d_rigid_caps
    probe = datasets[0]
    t_lo = median([open3d_rigid(probe, cfg, seed=k, max_iteration=lo).seconds for k in range(3)])
    t_hi = median([open3d_rigid(probe, cfg, seed=k, max_iteration=hi).seconds for k in range(3)])
    per_it = max((t_hi - t_lo) / (hi - lo), 1e-12)
    return RigidBench(seeds, scan, o3d_fits, truths, per_it, t_lo - lo * per_it)


def _rigid_stats(fits: Sequence[RigidFit]) -> tuple[int, float, float, float, float | None]:
    its = [float(f.iterations) for f in fits if f.iterations is not None]
    return (sum(f.success for f in fits), median([f.seconds for f in fits]),
            median([f.rot_deg for f in fits]),
            median([f.trans_m for f in fits]), median(its) if its else None)


def render_rigid(cfg: Config, b: RigidBench) -> list[str]:
    n = len(b.seeds)
    s_succ, s_t, s_rot, s_tr, s_it = _rigid_stats(b.scanreg)
    o_succ, o_t, o_rot, o_tr, _ = _rigid_stats(b.open3d)
    rows = [
        ["scanreg `estimate_rigid_transform`", f"{s_succ}/{n}", fmt_time(s_t), "1.00×",
         fmt_num(s_rot), fmt_num(s_tr * 100), fmt_int(s_it)],
        ["Open3D `registration_ransac_based_on_correspondence`", f"{o_succ}/{n}", fmt_time(o_t),
         fmt_ratio(o_t / s_t), fmt_num(o_rot), fmt_num(o_tr * 100),
         f"≈{fmt_int(max(0.0, (o_t - b.o3d_intercept) / b.o3d_per_iteration))} (estimated)"],
    ]
    per_seed = []
    for seed, k, sf, of in zip(b.seeds, b.true_inliers, b.scanreg, b.open3d, strict=True):
        per_seed.append([
            str(seed), str(k),
            fmt_time(sf.seconds), fmt_num(sf.rot_deg), fmt_num(sf.trans_m * 100), str(sf.inliers),
            fmt_int(sf.iterations), "yes" if sf.success else "**no**",
            fmt_time(of.seconds), fmt_num(of.rot_deg), fmt_num(of.trans_m * 100), str(of.inliers),
            "yes" if of.success else "**no**",
        ])
    ratio = o_t / s_t
    met = s_succ >= o_succ and ratio >= RIGID_SPEEDUP_GOAL
    verdict = (f"**Goal {'met' if met else 'not met'}** (at least as many successes as Open3D and "
               f"≥{RIGID_SPEEDUP_GOAL:g}× faster): scanreg succeeded on {s_succ}/{n} seeds vs Open3D's "
               f"{o_succ}/{n} and was {fmt_ratio(ratio)} faster.")
    return [
        f"## Rigid transform: {cfg.rigid_points:,} correspondences, {cfg.rigid_outliers:.0%} outliers",
        "",
        f"`synthetic.correspondences({cfg.rigid_points}, {cfg.rigid_outliers}, {cfg.rigid_noise}, seed=s)` "
        f"for s = 0..{n - 1} (random rotation and translation, {cfg.rigid_noise * 100:g} cm noise, outliers "
        f"paired with random targets). Threshold {cfg.rigid_threshold * 100:g} cm, edge-length ratio "
        f"{cfg.edge_ratio}, confidence {cfg.confidence}, at most {cfg.max_iterations:,} iterations; both "
        f"seeded with s. Open3D gets `CorrespondenceCheckerBasedOnEdgeLength({cfg.edge_ratio})` and "
        f"`CorrespondenceCheckerBasedOnDistance({cfg.rigid_threshold})`, point-to-point estimation without "
        f"scale. Success: rotation error < {SUCCESS_ROT_DEG:g}° and translation error < "
        f"{SUCCESS_TRANS_M * 100:g} cm against the true transform. Error medians are over all seeds, "
        "failures included.",
        "",
        *table(["Method", "Successes", "Median time", "× scanreg", "Median rotation error (°)",
                "Median translation error (cm)", "Median iterations"], rows),
        "",
        verdict,
        "",
        "<details><summary>Per seed</summary>",
        "",
        *table(["Seed", "True inliers", "scanreg time", "rot (°)", "trans (cm)", "inliers", "iterations",
                "ok",
                "Open3D time", "rot (°)", "trans (cm)", "inliers", "ok"], per_seed),
        "",
        "</details>",
    ]


# --------------------------------------------------------------------------------------------
# 3. Scaling (scanreg alone)


@dataclass(frozen=True)
class ScalingRow:
    runs: int
    seconds: float
    iterations: float
    angle_or_successes: str
    stop_reasons: str
    num_points_per_hypothesis: float


def _stop_summary(reasons: Sequence[str]) -> str:
    return ", ".join(f"{k} ×{v}" for k, v in Counter(reasons).most_common())


def scaling_plane_case(cfg: Config, n: int, outliers: float) -> ScalingRow:
    secs: list[float] = []
    its: list[float] = []
    errs: list[float] = []
    reasons: list[str] = []
    pts_per_hyp: list[float] = []
    for r in range(cfg.repeats):
        syn = synthetic.plane_points(n, outliers, cfg.plane_noise, extent=cfg.plane_extent, seed=100 + r)
        truth = unit_plane(np.asarray(syn.model))
        res, s = timed_or_error(lambda: fit_plane(syn.data, cfg.plane_threshold, confidence=cfg.confidence,
                                                  max_iterations=cfg.max_iterations, seed=r), (ScanregError,))
        secs.append(s)
        if isinstance(res, Exception):
            reasons.append(f"raised {type(res).__name__}")
            errs.append(90.0)
            continue
        its.append(float(res.num_iterations))
        errs.append(normal_error_deg(unit_plane(res.model), truth))
        reasons.append(res.stop_reason.value)
        pts_per_hyp.append(res.num_points_evaluated / max(res.num_hypotheses, 1))
    return ScalingRow(cfg.repeats, median(secs), median(its), fmt_num(median(errs)),
                      _stop_summary(reasons), median(pts_per_hyp))


def scaling_rigid_case(cfg: Config, outliers: float) -> ScalingRow:
    fits = []
    for s in range(cfg.seeds):
        syn = synthetic.correspondences(cfg.rigid_points, outliers, cfg.rigid_noise, seed=s)
        fits.append(scanreg_rigid(syn, cfg, seed=s))
    its = [float(f.iterations) for f in fits if f.iterations is not None]
    return ScalingRow(len(fits), median([f.seconds for f in fits]), median(its),
                      f"{sum(f.success for f in fits)}/{len(fits)}",
                      _stop_summary([f.stop_reason for f in fits]),
                      math.nan)


@dataclass(frozen=True)
class ScalingBench:
    by_size: list[tuple[int, ScalingRow]]
    by_ratio: list[tuple[float, ScalingRow]]
    rigid_by_ratio: list[tuple[float, ScalingRow]]


def bench_scaling(cfg: Config) -> ScalingBench:
    by_size = []
    for n in cfg.scaling_sizes:
        log(f"scaling: plane, {n:,} points")
        by_size.append((n, scaling_plane_case(cfg, n, cfg.plane_outliers)))
    by_ratio = []
    for w in cfg.scaling_ratios:
        log(f"scaling: plane, {w:.0%} outliers")
        by_ratio.append((w, scaling_plane_case(cfg, cfg.scaling_ratio_points, w)))
    rigid = []
    for w in cfg.rigid_ratios:
        log(f"scaling: rigid, {w:.0%} outliers")
        rigid.append((w, scaling_rigid_case(cfg, w)))
    return ScalingBench(by_size, by_ratio, rigid)


def _bound_note(bound: float, cap: int) -> str:
    return f"{fmt_int(bound)}" if bound <= cap else f"{fmt_int(bound)} (> cap {cap:,})"


def _scaling_sentence(rows: Sequence[ScalingRow], what: str) -> str:
    troubled = sum("max_iterations" in r.stop_reasons or "raised" in r.stop_reasons for r in rows)
    first, last = rows[0].seconds, rows[-1].seconds
    s = (f"No goal is set for this table; scanreg's median time goes from {fmt_time(first)} to "
         f"{fmt_time(last)} ({fmt_ratio(last / first)}) across {what}")
    if troubled:
        s += f", and {troubled} of {len(rows)} rows include runs that hit the iteration cap or raised."
    else:
        s += ", and every run stopped on the confidence bound."
    return s


def render_scaling(cfg: Config, b: ScalingBench) -> list[str]:
    s = 3
    size_rows = [
        [f"{n:,}", str(r.runs), fmt_time(r.seconds), fmt_int(r.iterations),
         _bound_note(ransac_bound(1 - cfg.plane_outliers, s, cfg.confidence), cfg.max_iterations),
         f"{r.num_points_per_hypothesis:.1f}", r.angle_or_successes, r.stop_reasons]
        for n, r in b.by_size
    ]
    ratio_rows = [
        [f"{w:.0%}", str(r.runs), fmt_time(r.seconds), fmt_int(r.iterations),
         _bound_note(ransac_bound(1 - w, s, cfg.confidence), cfg.max_iterations),
         f"{r.num_points_per_hypothesis:.1f}", r.angle_or_successes, r.stop_reasons]
        for w, r in b.by_ratio
    ]
    rigid_rows = [
        [f"{w:.0%}", str(r.runs), fmt_time(r.seconds), fmt_int(r.iterations),
         _bound_note(ransac_bound(1 - w, s, cfg.confidence), cfg.max_iterations), r.angle_or_successes,
         r.stop_reasons]
        for w, r in b.rigid_by_ratio
    ]
    plane_hdr = ["Median time", "Median iterations", "Bound at true inlier ratio",
                 "Points read per hypothesis",
                 "Median normal error (°)", "Stop reasons"]
    return [
        "## Scaling (scanreg alone)",
        "",
        f"Plane data as above (seed 100 + *k* for repeat *k*, {cfg.repeats} repeats), threshold "
        f"{cfg.plane_threshold * 100:g} cm. *Bound at true inlier ratio* is log(1 − p) / log(1 − w³) "
        "for the generated inlier ratio w, for reference. *Points read per hypothesis* shows how much "
        "SPRT saves (a plain RANSAC reads all N).",
        "",
        f"### Plane fitting vs number of points ({cfg.plane_outliers:.0%} outliers)",
        "",
        *table(["Points", "Runs", *plane_hdr], size_rows),
        "",
        _scaling_sentence([r for _, r in b.by_size], "a "
                          f"{b.by_size[-1][0] // b.by_size[0][0]}× range of sizes"),
        "",
        f"### Plane fitting vs outlier ratio ({cfg.scaling_ratio_points:,} points)",
        "",
        *table(["Outliers", "Runs", *plane_hdr], ratio_rows),
        "",
        _scaling_sentence([r for _, r in b.by_ratio],
                          f"{b.by_ratio[0][0]:.0%} to {b.by_ratio[-1][0]:.0%} outliers"),
        "",
        f"### Rigid transform vs outlier ratio ({cfg.rigid_points:,} correspondences, {cfg.seeds} seeds)",
        "",
        *table(["Outliers", "Runs", "Median time", "Median iterations", "Bound at true inlier ratio",
                "Successes", "Stop reasons"], rigid_rows),
        "",
        _scaling_sentence([r for _, r in b.rigid_by_ratio],
                          f"{b.rigid_by_ratio[0][0]:.0%} to {b.rigid_by_ratio[-1][0]:.0%} outliers")
        + " Iteration counts include samples rejected by the edge-length pre-test.",
    ]


# --------------------------------------------------------------------------------------------
# 4. Peers' iteration behaviour


def render_iterations(cfg: Config, plane: PlaneBench, rigid: RigidBench) -> list[str]:
    o3d_plane_row = plane.rows[1]
    scan_plane_row = plane.rows[0]
    plane_est = max(0.0, (o3d_plane_row.seconds - plane.o3d_intercept) / plane.o3d_per_iteration)
    plane_w = o3d_plane_row.reported_inliers / plane.n
    _, o_t, _, _, _ = _rigid_stats(rigid.open3d)
    _, _, _, _, s_it = _rigid_stats(rigid.scanreg)
    rigid_est = max(0.0, (o_t - rigid.o3d_intercept) / rigid.o3d_per_iteration)
    rigid_w = median([f.inliers / cfg.rigid_points for f in rigid.open3d])
    lo_p, hi_p = cfg.o3d_plane_caps
    lo_r, hi_r = cfg.o3d_rigid_caps
    rows = [
        ["Open3D `segment_plane`", f"{lo_p:,} / {hi_p:,}", fmt_time(plane.o3d_per_iteration),
         fmt_time(o3d_plane_row.seconds), f"≈{fmt_int(plane_est)}",
         fmt_int(ransac_bound(plane_w, 3, cfg.confidence)), fmt_int(scan_plane_row.iterations)],
        ["Open3D correspondence RANSAC", f"{lo_r:,} / {hi_r:,}", fmt_time(rigid.o3d_per_iteration),
         fmt_time(o_t), f"≈{fmt_int(rigid_est)}", fmt_int(ransac_bound(rigid_w, 3, cfg.confidence)),
         fmt_int(s_it)],
    ]
    if len(plane.rows) > 2:
        sk = plane.rows[2]
        sk_bound = ransac_bound(sk.reported_inliers / plane.n, 3, cfg.confidence)
        rows.append(["scikit-learn `RANSACRegressor` (reported `n_trials_`)", "–", "–",
                     fmt_time(sk.seconds), fmt_int(sk.iterations), fmt_int(sk_bound),
                     fmt_int(scan_plane_row.iterations)])
    return [
        "## How many iterations the peers run",
        "",
        "Open3D does not report its iteration count. It is estimated here from the slope of its run time "
        "between two capped runs (capped below its adaptive bound, so they run to the cap): "
        "≈ (median time − intercept) / per-iteration time. This is an estimate, not a count. *Adaptive "
        "bound* is log(1 − p) / log(1 − w³) at the inlier ratio w the method itself found.",
        "",
        *table(["Peer", "Capped runs (iterations)", "Per-iteration time", "Median time",
                "Estimated iterations", "Adaptive bound at its inlier ratio", "scanreg iterations"], rows),
        "",
        "No goal is attached to this table; it explains where the time ratios above come from "
        "(iterations run × cost per iteration).",
    ]


# --------------------------------------------------------------------------------------------


def main(argv: Sequence[str] | None = None) -> int:
    args, cfg = parse_args(argv)
    started = dt.datetime.now(dt.timezone.utc)
    start = CpuSnapshot.take()
    w = run_warmup(cfg)
    plane = bench_plane(cfg)
    rigid = bench_rigid(cfg)
    scaling = bench_scaling(cfg)
    end = CpuSnapshot.take()
    lines = [
        *machine_header(cfg, started, start, end),
        "",
        *render_warmup(w),
        "",
        *render_plane(cfg, plane),
        "",
        *render_rigid(cfg, rigid),
        "",
        *render_scaling(cfg, scaling),
        "",
        *render_iterations(cfg, plane, rigid),
        "",
        f"_Benchmark wall time: {fmt_time(end.wall - start.wall)}._",
        "",
    ]
    text = "\n".join(lines)
    if args.out is None:
        sys.stdout.write(text)
    else:
        args.out.write_text(text, encoding="utf-8")
        log(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
