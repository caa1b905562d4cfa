"""``scanreg bench``: small real runs through the command line, the files they write, the
numbers in them, skipped and failing methods, and errors."""

from __future__ import annotations

import json
import re
import struct
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from registration.bench import METHODS, Method
from registration.bench.kiss_worker import KissMatcherProcess, MethodCrashed
from registration.bench.suites import BenchPair, pair_cases
from registration.cli import main
from registration.pairs import Pair, load_shared_pair
from registration.pipeline import choose_voxel_size

ROW_KEYS = {
    "suite",
    "dataset",
    "pair",
    "trial",
    "method",
    "seed",
    "success",
    "valid",
    "rotation_error_deg",
    "translation_error",
    "timings",
    "notes",
    "error",
    "extra",
}
REAL_PAIRS = ("hdl", "bunny_045")  # two quick real pairs of two datasets (70k and 40k points)
REAL_METHODS = ("scanreg", "open3d-ransac", "scanreg-global", "open3d-global")  # the global pair is added


def load(out: Path) -> tuple[dict[str, Any], str]:
    return json.loads((out / "results.json").read_text()), (out / "report.md").read_text()


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert len(data) > 0 and data[:8] == b"\x89PNG\r\n\x1a\n", path
    assert data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    assert width > 100 and height > 100


def section(report: str, heading: str) -> str:
    """The text under a ``### heading`` line, up to the next heading of level 2 or 3."""
    start = report.index(f"### {heading}")
    rest = report[start + 4 :]
    end = re.search(r"^#{2,3} ", rest, flags=re.MULTILINE)
    return rest[: end.start()] if end else rest


def assert_recall_tables(doc: dict[str, Any], report: str) -> None:
    """Each dataset's summary table holds, per method, the runs and successes of results.json."""
    for dataset in {r["dataset"] for r in doc["rows"]}:
        text = section(report, dataset)
        for method in {r["method"] for r in doc["rows"] if r["dataset"] == dataset}:
            rows = [r for r in doc["rows"] if r["dataset"] == dataset and r["method"] == method]
            k, n = sum(r["success"] for r in rows), len(rows)
            assert f"| `{method}` | {n} | {k}/{n} ({100 * k / n:.0f} %) |" in text, (dataset, method)


@pytest.fixture(scope="module")
def real_run(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("bench") / "real"
    rc = main(
        [
            "bench",
            "--suite",
            "real",
            "--methods",
            "scanreg,open3d-ransac",
            "--repeats",
            "1",
            "--pairs",
            ",".join(REAL_PAIRS),
            "--data",
            str(shared_data),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    return out


def test_real_run_writes_every_file(real_run: Path) -> None:
    for name in ("report.md", "results.json"):
        assert (real_run / name).stat().st_size > 0
    assert_png(real_run / "recall.png")
    assert_png(real_run / "time.png")


def test_real_run_has_one_row_per_pair_method_and_trial(real_run: Path, shared_data: Path) -> None:
    doc, _ = load(real_run)
    rows = doc["rows"]
    assert all(set(r) == ROW_KEYS for r in rows)
    assert len(rows) == len(REAL_PAIRS) * len(REAL_METHODS) * 1
    assert Counter((r["pair"], r["method"], r["trial"]) for r in rows) == Counter(
        (p, m, 0) for p in REAL_PAIRS for m in REAL_METHODS
    )
    assert doc["methods"] == list(REAL_METHODS) and doc["added_methods"] == [
        "scanreg-global",
        "open3d-global",
    ]
    assert {r["suite"] for r in rows} == {"real"} and {r["seed"] for r in rows} == {0}
    for r in rows:
        pair = load_shared_pair(shared_data, r["pair"])
        assert r["error"] is None, r
        assert r["timings"]["total"] > 0
        # success is the tolerance test on the errors reported beside it
        assert r["success"] == (
            r["rotation_error_deg"] < pair.rot_tol_deg and r["translation_error"] < pair.trans_tol
        )
    scanreg = [r for r in rows if r["method"] == "scanreg"]
    assert all(
        r["valid"] is not None and {"features", "matching", "global", "refine"} <= set(r["timings"])
        for r in scanreg
    )
    assert all(set(r["timings"]) == {"global", "total"} for r in rows if r["method"].endswith("-global"))
    # both global stages ran on the same correspondences
    for p in REAL_PAIRS:
        n = {
            r["extra"]["num_correspondences"]
            for r in rows
            if r["pair"] == p and r["method"].endswith("-global")
        }
        assert len(n) == 1
    assert len(doc["warmup"]) == len(REAL_METHODS) and {r["trial"] for r in doc["warmup"]} == {-1}


def test_real_report_has_recall_tables_goals_machine_and_command(real_run: Path) -> None:
    doc, report = load(real_run)
    assert_recall_tables(doc, report)
    assert "## Machine and command" in report and "- CPU: " in report
    assert (
        f"scanreg bench --suite real --methods scanreg,open3d-ransac --repeats 1 --seed 0 --pairs "
        f"{','.join(REAL_PAIRS)}"
    ) in report
    assert doc["command"] in report
    for title in ("(a) Global stage alone", "(b) End to end on the KITTI pairs", "(c) Does scanreg solve"):
        assert title in report
    assert (
        "**Goal not measured** (scanreg's median end-to-end time" in report
    )  # no KITTI pair, no KISS-Matcher
    assert re.search(r"\*\*Goal (met|not met)\*\* \(scanreg's global stage", report)


def _raises(case: object, ctx: object) -> Any:
    raise RuntimeError("boom: this method always fails")


@pytest.fixture(scope="module")
def synthetic_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """One simulated pair, two trials: scanreg, a method that raises, and one that is not
    installed (its module does not exist)."""
    out = tmp_path_factory.mktemp("bench") / "synthetic"

    def never(case: object, ctx: object) -> Any:
        raise AssertionError("a method that is not installed must not run")

    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(
            METHODS,
            "not-installed",
            Method("not-installed", "a peer missing here", ("scanreg_no_such_module",), never),
        )
        mp.setitem(METHODS, "always-fails", Method("always-fails", "a peer that raises", (), _raises))
        rc = main(
            [
                "bench",
                "--suite",
                "synthetic",
                "--methods",
                "scanreg,not-installed,always-fails",
                "--repeats",
                "2",
                "--pairs",
                "sim_b5m_o70",
                "--out",
                str(out),
            ]
        )
    assert rc == 0
    yield out


def test_synthetic_run_counts_skips_and_failures(synthetic_run: Path) -> None:
    doc, report = load(synthetic_run)
    rows = doc["rows"]
    assert all(set(r) == ROW_KEYS for r in rows)
    assert Counter((r["pair"], r["method"], r["trial"]) for r in rows) == Counter(
        ("sim_b5m_o70", m, t) for m in ("scanreg", "always-fails") for t in (0, 1)
    )
    assert {r["seed"] for r in rows} == {0, 1}
    assert doc["methods"] == ["scanreg", "always-fails"]
    assert "scanreg_no_such_module" in doc["skipped_methods"]["not-installed"]
    assert (
        "**Not run** (not installed here): `not-installed`: `import scanreg_no_such_module` failed" in report
    )
    for r in rows:
        if r["method"] == "always-fails":
            assert r["success"] is False and r["error"] == "RuntimeError: boom: this method always fails"
            assert r["rotation_error_deg"] is None and r["translation_error"] is None
        else:
            assert r["error"] is None and r["rotation_error_deg"] is not None
    assert "### Failures that raised or crashed" in report and "boom: this method always fails" in report
    assert_recall_tables(doc, report)
    pair = doc["suites"][0]["pairs"][0]
    assert pair["name"] == "sim_b5m_o70" and "baseline 5 m, overlap 70% asked" in pair["description"]
    assert_png(synthetic_run / "recall.png")
    assert_png(synthetic_run / "time.png")


def test_displacements_depend_only_on_the_seed_and_the_pair() -> None:
    rng = np.random.default_rng(3)
    pair = Pair("p", rng.random((50, 3)), rng.random((60, 3)), np.eye(4), 5.0, 0.1)
    other = Pair("q", rng.random((50, 3)), rng.random((60, 3)), np.eye(4), 5.0, 0.1)
    a = pair_cases(BenchPair("real", "d", pair), 3, seed=4)
    pair_cases(BenchPair("real", "d", other), 3, seed=4)  # another pair drawn in between changes nothing
    b = pair_cases(BenchPair("real", "d", pair), 2, seed=4)
    assert [c.seed for c in a] == [4, 5, 6]
    for x, y in zip(a, b, strict=False):
        assert np.array_equal(x.truth, y.truth) and np.array_equal(x.source, y.source)
    assert not np.array_equal(a[0].truth, a[1].truth)
    assert not np.array_equal(a[0].truth, pair_cases(BenchPair("real", "d", pair), 1, seed=5)[0].truth)


def test_charts_of_runs_that_all_raised(tmp_path: Path) -> None:
    """A time chart without a time to show (every run raised) once failed on its log scale
    ("Data cannot be log-scaled because all values are <= 0")."""
    from types import SimpleNamespace

    from registration.bench.report import draw_charts
    from registration.bench.results import Run

    runs = [Run(suite="real", dataset="KITTI", pair="kitti_0_1", trial=k, method="scanreg", seed=k, success=False,
                valid=None, rotation_error_deg=None, translation_error=None, timings={}, error="RuntimeError: x")
            for k in range(2)]
    (tmp_path / "charts").mkdir()
    for path in draw_charts(SimpleNamespace(runs=runs, methods=("scanreg",)), tmp_path / "charts"):  # type: ignore[arg-type]
        assert_png(path)


def test_missing_data_folder_skips_the_real_suite(tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert (
        main(
            [
                "bench",
                "--suite",
                "real",
                "--methods",
                "scanreg",
                "--data",
                str(tmp_path / "absent"),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    doc, report = load(out)
    assert doc["rows"] == [] and doc["suites"][0]["skipped"].startswith(
        f"no data folder at {tmp_path / 'absent'}"
    )
    assert "**Skipped:** no data folder at" in report
    assert_png(out / "recall.png")


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (
            ["--methods", "scanreg,nope"],
            r"unknown method\(s\) 'nope'; known: scanreg, scanreg\+rerun, open3d-ransac, open3d-fgr",
        ),
        (["--suite", "everything"], r"unknown suite 'everything'; known: real, synthetic, engine, service, all"),
        (
            ["--suite", "synthetic", "--pairs", "kitti_0_1"],
            r"unknown pair\(s\) 'kitti_0_1' for suite synthetic",
        ),
        (["--repeats", "0"], r"repeats: input should be greater than or equal to 1"),
        # once a 7 s wait and a failed run per scanreg run, then the charts' traceback
        (["--rerun-connect", "rerun+http://127.0.0.1:9/proxy"],
         r"--rerun-connect rerun\+http://127.0.0.1:9/proxy: no rerun viewer answers there"),
    ],
)
def test_bad_options_exit_2_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], pattern: str
) -> None:
    assert main(["bench", *args, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("scanreg: error: ")
    assert re.search(pattern, err), err
    assert not (tmp_path / "out").exists()


def test_kiss_matcher_crash_is_a_failed_run_not_the_end(shared_data: Path) -> None:
    """KISS-Matcher 1.0.2 segfaults on this sparse 3DMatch fragment: the worker process turns a
    crash into an exception and serves the next call from a new process."""
    pytest.importorskip("kiss_matcher")
    pair = load_shared_pair(shared_data, "3dmatch_6_0")
    sparse_src, sparse_tgt = pair.source[::8], pair.target[::8]
    with KissMatcherProcess(timeout=120) as kiss:
        try:
            kiss.estimate(sparse_src, sparse_tgt, choose_voxel_size(sparse_src, sparse_tgt))
        except MethodCrashed as exc:
            assert "crashed its process (SIGSEGV)" in str(exc)
        out = kiss.estimate(pair.source, pair.target, choose_voxel_size(pair.source, pair.target))
    assert out.transformation.shape == (4, 4) and out.timings["total"] > 0
    assert out.voxel >= kiss.min_voxel()


@pytest.mark.parametrize("failures_only", [False, True])
def test_rerun_recordings_per_run(tmp_path: Path, failures_only: bool) -> None:
    """--rerun DIR: one recording per scanreg run; with --rerun-failures only the runs outside
    the pair's tolerance keep theirs."""
    rec = tmp_path / "rrd"
    args = ["bench", "--suite", "synthetic", "--methods", "scanreg", "--repeats", "2", "--pairs", "sim_b5m_o70",
            "--out", str(tmp_path / "out"), "--rerun", str(rec)]
    assert main([*args, "--rerun-failures"] if failures_only else args) == 0
    doc, _ = load(tmp_path / "out")
    rows = [r for r in doc["rows"] if r["method"] == "scanreg"]
    assert len(rows) == 2
    files = sorted(p.name for p in rec.glob("*.rrd")) if rec.exists() else []
    expected = sorted(f"synthetic_sim_b5m_o70_trial{r['trial']}.rrd" for r in rows
                      if not failures_only or not r["success"])
    assert files == expected
    for name in files:
        assert (rec / name).stat().st_size > 10_000


def test_pose_errors_are_judged_in_the_undisplaced_sources_frame() -> None:
    """The displacement moves the source's origin far away (up to half its extent): judged in the
    displaced frame, the rotation error of an estimate moved its translation error by the lever
    of that origin. Judged in the source's own frame, an estimate 0.5 deg off about the sensor
    is 0.5 deg and 0 m off, wherever the displacement put the source."""
    from registration.bench.suites import pose_errors
    from registration.pairs import random_motion

    rng = np.random.default_rng(3)
    truth = random_motion(rng, 2.0)  # the pair's own T_target_source
    d = random_motion(rng, 100.0)
    d[:3, 3] = [100.0, -80.0, 20.0]
    moved_truth = truth @ np.linalg.inv(d)  # what `displaced` gives for the moved source
    c, s = np.cos(np.radians(0.5)), np.sin(np.radians(0.5))
    tilt = np.eye(4)
    tilt[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    estimate = truth @ tilt @ np.linalg.inv(d)  # 0.5 deg off about the source's own origin
    rot, trans = pose_errors(estimate, moved_truth, truth)
    assert rot == pytest.approx(0.5, abs=1e-9) and trans == pytest.approx(0.0, abs=1e-9)
    rot_d, trans_d = pose_errors(estimate, moved_truth)  # in the displaced frame: the lever
    assert rot_d == pytest.approx(0.5, abs=1e-9) and trans_d > 1.0
    # the cases of a suite carry the pair's truth and judge with it
    pair = Pair("p", rng.random((50, 3)) * 200.0, rng.random((50, 3)), truth, 5.0, 0.6)
    (case,) = pair_cases(BenchPair("real", "test", pair), 1, 0)
    np.testing.assert_array_equal(case.original, truth)
    d_case = np.linalg.solve(case.truth, truth)  # the case's displacement: truth = original @ inv(D)
    assert np.linalg.norm(d_case[:3, 3]) > 10.0
    assert case.errors(truth @ tilt @ np.linalg.inv(d_case)) == pytest.approx((0.5, 0.0), abs=1e-6)


def test_a_negative_time_difference_is_formatted_in_its_unit() -> None:
    """The service's overhead can be negative (a noisy machine): it read '-6.32e+03 µs'."""
    from registration.bench.report import fmt_time

    assert (fmt_time(-6.32e-3), fmt_time(-2e-6), fmt_time(0.5), fmt_time(1.5)) == ("-6.32 ms", "-2 µs", "500 ms", "1.5 s")


def test_a_ctrl_c_turned_into_an_error_ends_the_bench_not_one_run() -> None:
    """A method's error is its failed run; a Ctrl-C that numba's dispatcher turned into
    SystemError is not an error of the method, and ends the bench."""
    from types import SimpleNamespace

    from registration.bench.runner import _attempt

    case: Any = SimpleNamespace(suite="s", dataset="d", pair="p", trial=0, seed=0)

    def failing() -> Any:
        raise ValueError("the method's own error")

    def interrupted() -> Any:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("CPUDispatcher(<function f>) returned a result with an exception set") from exc

    run = _attempt("m", case, failing)
    assert run.success is False and run.error == "ValueError: the method's own error"
    with pytest.raises(KeyboardInterrupt):
        _attempt("m", case, interrupted)
    # the correspondences the methods share, whose error each method that needs them raises again
    from registration.bench.methods import CaseContext

    ctx = CaseContext.__new__(CaseContext)
    try:
        interrupted()
    except SystemError as exc:
        ctx._shared = exc
    with pytest.raises(KeyboardInterrupt):
        _attempt("m", case, ctx.correspondences)
