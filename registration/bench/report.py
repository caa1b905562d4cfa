"""Writing a benchmark's result: ``report.md`` (the tables and the goals), ``results.json`` (one
row per pair, method and trial), ``recall.png`` and ``time.png`` (matplotlib charts)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from .goals import (
    END_TO_END_PEERS,
    Goal,
    engine_goals,
    global_ratios,
    kitti_runs,
    registration_goals,
    service_goals,
    service_overhead,
)
from .methods import METHODS
from .results import (
    STAGES,
    BenchResult,
    PairInfo,
    Run,
    SuiteResult,
    median,
    percentile,
    stage_median,
    successes,
)

__all__ = ["BenchOutputs", "write_outputs", "render_markdown", "results_json", "draw_charts"]

REPORT_NAME, RESULTS_NAME, RECALL_NAME, TIME_NAME = "report.md", "results.json", "recall.png", "time.png"
SUITE_TITLES = {
    "real": "Real pairs (`--suite real`)",
    "synthetic": "Simulated LiDAR pairs (`--suite synthetic`)",
    "engine": "The robust-estimation engine (`--suite engine`)",
    "service": "The zenoh service (`--suite service`)",
}


@dataclass(frozen=True)
class BenchOutputs:
    report: Path
    results: Path
    recall_chart: Path | None
    time_chart: Path | None


# Formatting ----------------------------------------------------------------------------------


def fmt_time(s: float) -> str:
    if not math.isfinite(s):
        return "n/a"
    if s < 0:  # a difference of times
        return "-" + fmt_time(-s)
    if s < 1e-3:
        return f"{s * 1e6:.3g} µs"
    if s < 1.0:
        return f"{s * 1e3:.3g} ms"
    return f"{s:.3g} s"


def fmt_ratio(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.1f}×" if x >= 10 else f"{x:.2f}×"


def fmt_num(x: float | None, digits: int = 3) -> str:
    if x is None or math.isnan(x):
        return "n/a"
    if math.isinf(x):
        return "fail"
    return f"{x:.{digits}g}"


def fmt_int(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:,.0f}"


def fmt_recall(runs: Sequence[Run]) -> str:
    k, n = successes(runs), len(runs)
    return f"{k}/{n} ({100 * k / n:.0f} %)" if n else "–"


def cell(text: str, limit: int = 160) -> str:
    """Text safe inside a markdown table cell, cut to ``limit`` characters."""
    one = " ".join(text.split()).replace("|", "\\|")
    return one if len(one) <= limit else one[: limit - 1] + "…"


def table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    return out + ["| " + " | ".join(r) + " |" for r in rows]


def _by(runs: Sequence[Run], method: str) -> list[Run]:
    return [r for r in runs if r.method == method]


def _datasets(runs: Sequence[Run]) -> list[str]:
    return list(dict.fromkeys(r.dataset for r in runs))


def _stages(runs: Sequence[Run]) -> list[str]:
    """The stages the runs timed, in pipeline order, ``total`` last."""
    present = {k for r in runs if r.returned for k in r.timings}
    return [s for s in (*STAGES, "total") if s in present or s == "total"]


# Machine and methods -------------------------------------------------------------------------


def _header(res: BenchResult) -> list[str]:
    m = res.machine
    o = res.options
    v = m.versions
    usable = max(m.usable_cpus, 1)
    share = (
        res.other_cpu_seconds / (res.wall * usable)
        if res.other_cpu_seconds is not None and res.wall > 0
        else None
    )
    lines = [
        "# scanreg benchmarks",
        "",
        "Written by `scanreg bench`: every method runs in one run (KISS-Matcher in a worker process) on "
        "the same pairs with the same random displacements, and every number and verdict below is computed from that run. `make bench` runs "
        "`scanreg bench --suite all --out bench-out` and copies `bench-out/report.md` to `BENCHMARKS.md`; "
        f"`{RESULTS_NAME}` beside the report holds every run (one row per pair, method and trial).",
        "",
        "## Machine and command",
        "",
        f"- Date: {res.started.isoformat(timespec='seconds')}",
        f"- CPU: {m.cpu}; {m.logical_cpus} logical CPUs"
        + (f", {m.physical_cores} physical cores" if m.physical_cores else "")
        + f", {m.usable_cpus} usable",
        f"- Memory: {m.memory_gib:.1f} GiB" if m.memory_gib is not None else "- Memory: unknown",
        "- Load average (1/5/15 min) at start: "
        + " / ".join(f"{x:.2f}" for x in res.load_start)
        + "; at end: "
        + " / ".join(f"{x:.2f}" for x in res.load_end),
        f"- OS: {m.os}",
        f"- Python {m.python}, " + ", ".join(f"{k} {val}" for k, val in v.items()),
        f"- numba threading layer {m.threading_layer}, {m.numba_threads} threads; threading/JIT environment "
        "variables: " + (", ".join(f"{k}={val}" for k, val in m.env.items()) or "none set"),
        f"- scanreg revision: {m.revision}",
        f"- Run: suite {o.suite}, {o.repeats} trial(s) per pair, seed {o.seed}"
        + (f", pairs {', '.join(o.pairs)}" if o.pairs else "")
        + (f"; data from `{res.data_dir}`" if res.data_dir else "; no data folder"),
        f"- Wall time {fmt_time(res.wall)}; the engine's kernels loaded in {fmt_time(res.kernels_warmup)} "
        "first (numba compile or cache load; 0 when already loaded in this process)",
        (
            f"- Other processes used {res.other_cpu_seconds:.1f} CPU-s during the run ({share:.0%} of the "
            f"machine's {usable} CPUs)"
            if share is not None and res.other_cpu_seconds is not None
            else "- CPU use by other processes: unknown"
        ),
    ]
    if share is not None and share > 0.05:
        lines += [
            "",
            f"> **Warning:** other processes used {share:.0%} of the CPUs during this run: the methods "
            "competed with them, so these timings are pessimistic and noisy (multi-threaded stages suffer "
            "most). Rerun on an idle machine before quoting them.",
        ]
    lines += [
        "",
        "Reproduce (from the folder it ran in; `.venv/bin/scanreg` in a checkout):",
        "",
        "```",
        res.command,
        "```",
    ]
    return lines


def _methods_section(res: BenchResult) -> list[str]:
    rows = [
        [
            f"`{n}`",
            METHODS[n].summary if n in METHODS else "",
            ", ".join(METHODS[n].suites) if n in METHODS else "",
        ]
        for n in res.methods
    ]
    lines = ["## Methods", "", *table(["Method", "What runs", "Suites"], rows), ""]
    if res.added_methods:
        lines += [
            f"Added because scanreg and an Open3D method were both selected: "
            f"{', '.join(f'`{m}`' for m in res.added_methods)}.",
            "",
        ]
    if res.skipped_methods:
        lines += [
            "**Not run** (not installed here): "
            + "; ".join(f"`{k}`: {cell(v, 200)}" for k, v in res.skipped_methods.items())
            + ".",
            "",
        ]
    lines += [
        "Success: rotation error and translation error both below the dataset's tolerance, against the "
        "ground truth, in the frame of the source before its displacement (the estimate composed with the "
        "displacement, against the pair's own truth; the displacement moves the source's origin by up to "
        "half its extent, some 100 m on KITTI, where a rotation error of 0.35° alone moves a point by the "
        "0.6 m tolerance). A method that raised or crashed counts as a failure (180°, "
        "infinite translation error) in every statistic. *Recall* is successes over runs; errors are "
        "medians and 90th percentiles over all runs; times are medians over the runs that returned, in "
        "seconds of wall clock from the numpy arrays to the result (reading excluded, features included); "
        "*× scanreg* is the method's median total time over scanreg's (above 1: scanreg is faster; for "
        "`open3d-global`, over `scanreg-global`'s). *Valid* counts the runs a method itself called "
        "trustworthy (scanreg's `success`, KISS-Matcher's `valid`).",
    ]
    return lines


# Tables shared by the suites -----------------------------------------------------------------


def summary_table(runs: Sequence[Run], methods: Sequence[str]) -> list[str]:
    """Per method: runs, recall, error median / p90, median time per stage, ratio to scanreg."""
    stages = [s for s in _stages(runs) if s != "total"]
    base = stage_median(_by(runs, "scanreg"), "total")
    base_global = stage_median(_by(runs, "scanreg-global"), "total")
    rows = []
    for m in methods:
        rs = _by(runs, m)
        if not rs:
            continue
        total = stage_median(rs, "total")
        analysis = m in METHODS and METHODS[m].analysis
        ratio = (
            "–"
            if m in ("scanreg", "scanreg-global")
            else fmt_ratio(total / (base_global if analysis else base))
        )
        flags = [r.valid for r in rs if r.valid is not None]
        rows.append(
            [
                f"`{m}`",
                str(len(rs)),
                fmt_recall(rs),
                f"{fmt_num(median(r.rot for r in rs))} / {fmt_num(percentile((r.rot for r in rs), 90))}",
                f"{fmt_num(median(r.trans for r in rs))} / {fmt_num(percentile((r.trans for r in rs), 90))}",
                *(fmt_time(stage_median(rs, s)) for s in stages),
                fmt_time(total),
                ratio,
                f"{sum(flags)}/{len(flags)}" if flags else "–",
            ]
        )
    return table(
        [
            "Method",
            "Runs",
            "Recall",
            "Rotation error (°) median / p90",
            "Translation error (m) median / p90",
            *stages,
            "total",
            "× scanreg",
            "Valid",
        ],
        rows,
    )


def _per_pair(runs: Sequence[Run], pairs: Sequence[PairInfo], methods: Sequence[str]) -> list[str]:
    rows = []
    for p in pairs:
        mine = [r for r in runs if r.pair == p.name]
        rows.append(
            [
                p.name,
                *(
                    f"{successes(_by(mine, m))}/{len(_by(mine, m))}, "
                    f"{fmt_time(stage_median(_by(mine, m), 'total'))}"
                    if _by(mine, m)
                    else "–"
                    for m in methods
                ),
            ]
        )
    return table(["Pair", *(f"`{m}`" for m in methods)], rows)


def _goal_lines(goal: Goal) -> list[str]:
    status = {"met": "Goal met", "not met": "Goal not met", "not measured": "Goal not measured"}[goal.status]
    return [f"**{status}** ({goal.statement}): {goal.detail}"]


def _warmup(runs: Sequence[Run]) -> list[str]:
    if not runs:
        return []
    rows = [
        [
            f"`{r.method}`",
            r.pair,
            fmt_time(r.timings.get("total", math.nan)),
            "yes" if r.success else "**no**",
            cell(f"raised {r.error}" if r.error else "; ".join(r.notes), 120),
        ]
        for r in runs
    ]
    return [
        "### Warm-up (each method's first call, not in any statistic)",
        "",
        *table(["Method", "On", "Time", "Success", "Note"], rows),
        "",
    ]


def _errors(runs: Sequence[Run]) -> list[str]:
    raised: dict[tuple[str, str], list[str]] = {}
    for r in runs:
        if r.error is not None:
            raised.setdefault((r.method, r.error), []).append(f"{r.pair} #{r.trial}")
    if not raised:
        return ["No method raised or crashed.", ""]
    rows = [
        [f"`{m}`", str(len(where)), cell(", ".join(where), 120), cell(msg, 300)]
        for (m, msg), where in sorted(raised.items())
    ]
    return [
        "### Failures that raised or crashed",
        "",
        *table(["Method", "Runs", "Where", "Message"], rows),
        "",
    ]


def _details(runs: Sequence[Run]) -> list[str]:
    stages = _stages(runs)
    rows = []
    for r in runs:
        rows.append(
            [
                r.pair,
                str(r.trial),
                f"`{r.method}`",
                "yes" if r.success else "**no**",
                fmt_num(r.rotation_error_deg, 4),
                fmt_num(r.translation_error, 4),
                *(fmt_time(r.timings[s]) if s in r.timings and r.returned else "–" for s in stages),
                "–" if r.valid is None else ("yes" if r.valid else "no"),
                cell(f"**raised** {r.error}" if r.error else "; ".join(r.notes)),
            ]
        )
    return [
        "<details><summary>Every run</summary>",
        "",
        *table(
            ["Pair", "#", "Method", "Success", "Rot err (°)", "Trans err (m)", *stages, "Valid", "Note"], rows
        ),
        "",
        "</details>",
        "",
    ]


# The suites ----------------------------------------------------------------------------------


def _pairs_table(pairs: Sequence[PairInfo]) -> list[str]:
    rows = [
        [
            p.name,
            p.dataset,
            f"{p.source_points:,}",
            f"{p.target_points:,}",
            f"{p.rot_tol_deg:g}° / {p.trans_tol:g} m",
            cell(p.description),
        ]
        for p in pairs
    ]
    return table(
        ["Pair", "Dataset", "Source points", "Target points", "Success if rot / trans error <", "Note"], rows
    )


def _registration_setup(suite: SuiteResult, res: BenchResult) -> list[str]:
    o = res.options
    text = [
        f"Each pair's source is moved by {o.repeats} random rigid motion(s) (uniform random rotation, "
        "translation up to half the source's extent: `registration.pairs.displaced` with "
        f"`numpy.random.default_rng([{o.seed}, crc32(pair name)])`); every method gets the same moved source "
        f"and target, and trial *k* runs every method with seed {o.seed} + *k*. The peers run at the voxel "
        "size scanreg chooses (`choose_voxel_size`, outside their clocks), with scanreg's feature radii, "
        "thresholds and iteration limits in voxel units; scanreg's own pipeline matches at 2.5 voxels "
        "first (its coarse scale, which validates most runs) and at the voxel size only when that fails, so "
        "its features are computed on fewer points than the peers'. KISS-Matcher runs in a worker process "
        "(a crash there is a failed run).",
    ]
    if suite.name == "synthetic":
        text += [
            "",
            "The pairs come from `registration.simulator.simulated_pair` in one outdoor scene "
            f"(`outdoor_scene({o.seed})`), every pair placed from the same start pose (seed {o.seed}), so "
            "that they differ by baseline and overlap alone; the overlap asked is reached by cropping the "
            "scans (the reached value, as `overlap_ratio` at 0.5 m, is in the table).",
        ]
    return text


def _registration_suite(suite: SuiteResult, res: BenchResult) -> list[str]:
    runs, methods = suite.runs, suite.methods
    lines = [*_registration_setup(suite, res), "", *_pairs_table(suite.pairs), ""]
    for d in _datasets(runs):
        mine = [r for r in runs if r.dataset == d]
        tol = next(p for p in suite.pairs if p.dataset == d)
        lines += [
            f"### {d} (success: rotation < {tol.rot_tol_deg:g}°, translation < {tol.trans_tol:g} m)",
            "",
            *summary_table(mine, methods),
            "",
        ]
    lines += [
        "*scanreg-global* and *open3d-global* are the global stage alone on scanreg's correspondences: "
        "their errors are those of the unrefined global estimate and their time that of the global call. "
        "Open3D's *global* includes its feature matching (done inside its RANSAC and FGR); KISS-Matcher's "
        "stages are its own clocks and its total the wall clock of its call.",
        "",
    ]
    if suite.name == "synthetic":
        lines += ["### Recall by baseline and overlap", "", *_per_pair(runs, suite.pairs, methods), ""]
    else:
        lines += [
            "### Per pair: successes, median total time",
            "",
            *_per_pair(runs, suite.pairs, methods),
            "",
        ]
        lines += _real_goals(runs)
    return lines


def _real_goals(runs: Sequence[Run]) -> list[str]:
    goals = registration_goals(runs)
    lines = ["### Goals of the pipeline issue (issue 3)", ""]
    # (a) the global stage per pair
    rows = []
    for pair in dict.fromkeys(r.pair for r in runs):
        mine = [r for r in runs if r.pair == pair]
        both = global_ratios(mine)
        if not both:
            continue
        rows.append(
            [
                pair,
                str(len(both)),
                fmt_time(median(s.timings["global"] for s, _ in both)),
                fmt_time(median(o.timings["global"] for _, o in both)),
                fmt_ratio(median(o.timings["global"] / s.timings["global"] for s, o in both)),
                f"{successes(_by(mine, 'scanreg-global'))}/{len(_by(mine, 'scanreg-global'))}",
                f"{successes(_by(mine, 'open3d-global'))}/{len(_by(mine, 'open3d-global'))}",
            ]
        )
    lines += [f"#### {goals[0].title}", ""]
    if rows:
        lines += [
            *table(
                [
                    "Pair",
                    "Runs (both returned)",
                    "scanreg `estimate_global_transform`",
                    "Open3D `registration_ransac_based_on_correspondence`",
                    "Open3D / scanreg (median)",
                    "scanreg within tolerance",
                    "Open3D within tolerance",
                ],
                rows,
            ),
            "",
        ]
    lines += [*_goal_lines(goals[0]), ""]
    # (b) KITTI end to end
    kitti = kitti_runs(runs)
    lines += [f"#### {goals[1].title}", ""]
    base = stage_median(_by(kitti, "scanreg"), "total")
    krows = [
        [
            f"`{m}`",
            f"{successes(_by(kitti, m))}/{len(_by(kitti, m))}",
            fmt_time(stage_median(_by(kitti, m), "total")),
            "–" if m == "scanreg" else fmt_ratio(base / stage_median(_by(kitti, m), "total")),
        ]
        for m in ("scanreg", *END_TO_END_PEERS)
        if _by(kitti, m)
    ]
    if krows:
        lines += [*table(["Method", "Successes", "Median total", "scanreg / method"], krows), ""]
    lines += [*_goal_lines(goals[1]), "", f"#### {goals[2].title}", "", *_goal_lines(goals[2]), ""]
    return lines


def _engine_suite(suite: SuiteResult) -> list[str]:
    cfg = suite.settings.get("config", {})
    runs, methods = suite.runs, suite.methods
    lines = [
        f"Confidence {cfg.get('confidence')}, at most {cfg.get('max_iterations', 0):,} iterations; trial *k* "
        "seeds every method with seed + *k* (Open3D through `o3d.utility.random.seed`). Only the fitting "
        "call is timed: Open3D's point clouds and correspondence vectors are built beforehand. For planes "
        "the *rotation error* is the angle between the fitted and the true normal and the *translation "
        "error* the offset between the planes. scikit-learn regresses the coordinate on which the true "
        "normal is largest, its threshold divided by that normal component so that its inlier band is the "
        "same slab (it is told the orientation the others must find, which flatters it slightly).",
        "",
        *table(
            ["Problem", "Dataset", "Points", "True inliers", "Success if rot / trans error <", "Data"],
            [
                [
                    p.name,
                    p.dataset,
                    f"{p.source_points:,}",
                    f"{p.target_points:,}",
                    f"{p.rot_tol_deg:g}° / {p.trans_tol:g}",
                    cell(p.description, 240),
                ]
                for p in suite.pairs
            ],
        ),
        "",
    ]
    goals = engine_goals(runs)
    for d in _datasets(runs):
        mine = [r for r in runs if r.dataset == d]
        lines += [f"### {d}", "", *summary_table(mine, methods), ""]
        if any(r.pair == "plane" for r in mine):
            rows = [
                [
                    f"`{m}`",
                    fmt_int(median(float(r.extra.get("inliers") or 0) for r in _by(mine, m))),
                    fmt_int(median(float(r.extra.get("recount") or 0) for r in _by(mine, m))),
                    fmt_int(
                        median(
                            float(r.extra["iterations"])
                            for r in _by(mine, m)
                            if r.extra.get("iterations") is not None
                        )
                    ),
                    cell("; ".join(dict.fromkeys(n for r in _by(mine, m) for n in r.notes))),
                ]
                for m in methods
                if _by(mine, m)
            ]
            lines += [
                *table(
                    [
                        "Method",
                        "Inliers (own, median)",
                        "Within the threshold of its fit (median)",
                        "Iterations (median)",
                        "Notes",
                    ],
                    rows,
                ),
                "",
                "*Inliers (own)* is each method's own inlier set (scikit-learn's is a vertical band); "
                "*within the threshold of its fit* recounts, for every method, the points within the "
                "threshold (orthogonal distance) of the plane it returned.",
                "",
                *_goal_lines(goals[0]),
                "",
            ]
        else:
            lines += [*_goal_lines(goals[1]), ""]
    return lines


def _service_suite(suite: SuiteResult) -> list[str]:
    fig = suite.settings.get("figures", {})
    pair = suite.pairs[0] if suite.pairs else None
    dataset = pair.dataset if pair is not None else "?"
    lines = []
    if pair is not None:
        lines += [
            f"Pair `{pair.name}`: {cell(pair.description, 240)}; {pair.source_points:,} source and "
            f"{pair.target_points:,} target points, sent as float64. The services run in the benchmark's "
            "process (their workers are processes of their own) on loopback, scouting off; requests go through "
            "`service.client.RegistrationClient`. Medians over the requests; *trusted*: within the pair's "
            f"tolerances ({pair.rot_tol_deg:g}°, {pair.trans_tol:g}).",
            "",
        ]

    def row(label: str, key: str) -> list[str] | None:
        f = fig.get(key)
        if not f or not f.get("seconds"):
            return None
        xs = f["seconds"]
        svc = f.get("service_s", {})
        own = sum(v for k, v in svc.items() if k in ("queue_wait", "decode", "transfer") and v is not None)
        return [
            label,
            str(len(xs)),
            fmt_time(f["median_s"]),
            f"{fmt_time(min(xs))} – {fmt_time(max(xs))}",
            f"{f['trusted']}/{len(xs)}",
            fmt_time(svc["compute"]) if svc.get("compute") is not None else "–",
            fmt_time(own) if svc else "–",
        ]

    rows = [
        r
        for r in (
            row("in process (`register`)", "in_process"),
            row("through the service, target sent", "service"),
            row("through the service, cached target map", "cached_map"),
        )
        if r is not None
    ]
    if rows:
        lines += [
            "### Round trip",
            "",
            *table(
                ["Where", "Requests", "Median", "Range", "Trusted", "Worker's registration", "Service's own"],
                rows,
            ),
            "",
            "*Worker's registration*: the worker process's time on the request; *service's own*: its queue "
            "wait, decoding and the hand-over to and from the worker process. The rest of a round trip is "
            "the client (encoding) and zenoh (the transfer)."
            + (" The in-process runs alternate with the requests with the target sent, one before each."
               if (fig.get("in_process") or {}).get("interleaved") else ""),
            "",
        ]
    local, remote, over = service_overhead(fig)
    if math.isfinite(over):
        lines += [
            f"Overhead of the service: {fmt_time(remote - local)} per request, **{over:+.1%}** of the "
            f"in-process time.",
            "",
        ]
    cached, sent = fig.get("cached_map"), fig.get("service")
    if cached and sent and cached.get("median_s") and sent.get("median_s"):
        pipe, pipe_map = sent.get("pipeline_s", {}), cached.get("pipeline_s", {})
        lines += [
            "### Cached target map",
            "",
            f"With the target stored as a map (put once: {fmt_time(cached.get('put_map_s') or math.nan)}, "
            f"its preparation {fmt_time(cached.get('map_prepare_s') or math.nan)}; the first request, which "
            f"installs it in the worker, {fmt_time(cached.get('first_request_s') or math.nan)}), a request "
            f"takes {fmt_time(cached['median_s'])} against {fmt_time(sent['median_s'])} with the target sent: "
            f"**{fmt_ratio(sent['median_s'] / cached['median_s'])}** faster. The pipeline's preprocess + "
            "features "
            f"{fmt_time((pipe.get('preprocess') or 0) + (pipe.get('features') or 0))} with the target sent, "
            f"{fmt_time((pipe_map.get('preprocess') or 0) + (pipe_map.get('features') or 0))} with the map "
            f"(target preparation {fmt_time(pipe_map.get('target_prepare') or 0.0)}).",
            "",
        ]
    tp = fig.get("throughput", [])
    if tp:
        base = next((t["requests_per_s"] for t in tp if t["workers"] == 1 and t["instances"] == 1), None)
        trows = [
            [
                t["label"],
                str(t["requests"]),
                str(t["in_flight"]),
                fmt_time(t["wall_s"]),
                fmt_num(t["requests_per_s"]),
                fmt_ratio(t["requests_per_s"] / base) if base and t["requests_per_s"] else "–",
                fmt_time(t["latency_median_s"] or math.nan),
                str(t["failures"]),
                ", ".join(f"{k}: {v}" for k, v in sorted(t.get("served_by", {}).items())),
            ]
            for t in tp
        ]
        lines += [
            "### Requests per second",
            "",
            *table(
                [
                    "Workers",
                    "Requests",
                    "In flight",
                    "Wall",
                    "Requests/s",
                    "× 1 worker",
                    "Latency (median)",
                    "Failed",
                    "Served by",
                ],
                trows,
            ),
            "",
            "Each worker is a process running one registration at a time; on a machine with fewer cores "
            "than workers they share the cores (the machine above), so requests per second stop growing "
            "at the core count.",
            "",
        ]
    for goal in service_goals(fig, dataset):
        lines += [*_goal_lines(goal), ""]
    return lines


def _suite_section(suite: SuiteResult, res: BenchResult) -> list[str]:
    lines = [f"## {SUITE_TITLES[suite.name]}", ""]
    if suite.skipped is not None:
        return [*lines, f"**Skipped:** {suite.skipped}.", *(f"\n{n}" for n in suite.notes), ""]
    if suite.notes:
        lines += ["**Notes:** " + "; ".join(suite.notes) + ".", ""]
    if suite.name == "service":
        return [*lines, *_service_suite(suite)]
    lines += _engine_suite(suite) if suite.name == "engine" else _registration_suite(suite, res)
    lines += [*_warmup(suite.warmup), *_errors(suite.runs), *_details(suite.runs)]
    return lines


def render_markdown(res: BenchResult, chart_note: str | None = None) -> str:
    """The report. ``chart_note`` replaces the charts' links when they could not be drawn."""
    lines = [*_header(res), "", *_methods_section(res), ""]
    if chart_note is None:  # named, not embedded: BENCHMARKS.md is a copy of this file without the charts
        lines += [
            f"Charts: `{RECALL_NAME}` (recall per dataset and method) and `{TIME_NAME}` (median time per "
            f"run) beside `{REPORT_NAME}` in the output folder (`{res.options.out}`).",
            "",
        ]
    else:
        lines += [f"_{chart_note}_", ""]
    for suite in res.suites:
        lines += _suite_section(suite, res)
    return "\n".join(lines).rstrip("\n") + "\n"


# results.json --------------------------------------------------------------------------------


def results_json(res: BenchResult) -> dict[str, Any]:
    o = res.options
    return {
        "format": "scanreg-bench/1",
        "command": res.command,
        "started": res.started.isoformat(timespec="seconds"),
        "wall_seconds": res.wall,
        "kernels_warmup_seconds": res.kernels_warmup,
        "other_cpu_seconds": res.other_cpu_seconds,
        "load_average": {"start": list(res.load_start), "end": list(res.load_end)},
        "machine": res.machine.to_json(),
        "options": {
            "suite": o.suite,
            "methods": list(o.methods) if o.methods is not None else None,
            "repeats": o.repeats,
            "seed": o.seed,
            "out": str(o.out),
            "data": res.data_dir,
            "pairs": list(o.pairs) if o.pairs is not None else None,
        },
        "methods": list(res.methods),
        "added_methods": list(res.added_methods),
        "skipped_methods": dict(res.skipped_methods),
        "suites": [
            {
                "name": s.name,
                "methods": list(s.methods),
                "skipped": s.skipped,
                "notes": list(s.notes),
                "settings": s.settings,
                "pairs": [asdict(p) for p in s.pairs],
            }
            for s in res.suites
        ],
        "rows": [r.to_json() for s in res.suites for r in s.runs],
        "warmup": [r.to_json() for s in res.suites for r in s.warmup],
    }


# Charts --------------------------------------------------------------------------------------


def draw_charts(res: BenchResult, out: Path) -> tuple[Path, Path]:
    """``recall.png`` (recall per dataset and method) and ``time.png`` (median total time, log
    scale) in ``out``. Raises ImportError without matplotlib."""
    import textwrap

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    runs = res.runs
    groups = list(dict.fromkeys((r.suite, r.dataset) for r in runs))
    methods = [m for m in res.methods if any(r.method == m for r in runs)]
    paths = (out / RECALL_NAME, out / TIME_NAME)
    for path, what in zip(paths, ("recall", "time"), strict=True):
        fig = Figure(figsize=(max(7.0, 1.3 * len(groups) + 4.0), 4.8), dpi=110, layout="constrained")
        FigureCanvasAgg(fig)
        ax = fig.add_subplot()
        if not groups:
            ax.text(0.5, 0.5, "no runs", ha="center", va="center", transform=ax.transAxes)
            ax.set_axis_off()
            fig.savefig(path, format="png")
            continue
        width = 0.8 / max(len(methods), 1)
        plotted = 0
        for i, m in enumerate(methods):
            xs, ys = [], []
            for g, (suite, dataset) in enumerate(groups):
                rs = [r for r in runs if r.method == m and r.suite == suite and r.dataset == dataset]
                y = (
                    (100.0 * successes(rs) / len(rs) if what == "recall" else stage_median(rs, "total"))
                    if rs
                    else math.nan
                )
                if math.isfinite(y) and (what == "recall" or y > 0):  # no time of runs that all raised
                    xs.append(g - 0.4 + (i + 0.5) * width)
                    ys.append(y)
                    plotted += what != "recall"
            bars = ax.bar(xs, ys, width=width, label=m)
            if what == "recall":
                ax.bar_label(bars, fmt="%.0f", fontsize=6, padding=1)
        ax.set_xticks(range(len(groups)), [textwrap.fill(d, 16) for _, d in groups], fontsize=8)
        if what == "recall":
            ax.set_ylim(0, 110)
            ax.set_ylabel("recall (% of runs within the dataset's tolerance)")
            ax.set_title("Recall per dataset")
        elif plotted:  # a log scale of no positive value fails ("all values are <= 0")
            ax.set_yscale("log")
            ax.set_ylabel("median total time per run (s, log scale)")
            ax.set_title("Time per dataset")
        else:
            ax.set_ylabel("median total time per run (s)")
            ax.set_title("Time per dataset")
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        fig.savefig(path, format="png")
    return paths


def write_outputs(res: BenchResult) -> BenchOutputs:
    """Write the report, the results and the charts into ``res.options.out`` (created)."""
    out = res.options.out
    out.mkdir(parents=True, exist_ok=True)
    note: str | None = None
    charts: tuple[Path, Path] | None = None
    try:
        charts = draw_charts(res, out)
    except ImportError as exc:
        note = f"Charts not drawn: matplotlib is not installed ({exc}); install the `bench` extra."
        for stale in (out / RECALL_NAME, out / TIME_NAME):
            stale.unlink(missing_ok=True)
    results = out / RESULTS_NAME
    results.write_text(json.dumps(results_json(res), indent=1, allow_nan=False) + "\n", encoding="utf-8")
    report = out / REPORT_NAME
    report.write_text(render_markdown(res, note), encoding="utf-8")
    return BenchOutputs(report, results, charts[0] if charts else None, charts[1] if charts else None)
