"""The fuzz targets in CI: every decoder of outside bytes fed a bounded number of inputs by atheris
(``python -m fuzz``, one process per target), with zero findings; and the harness's own test,
that it does report an exception, a hang and a huge allocation.

``SCANREG_SOAK=1`` adds the long run: 1,000,000 inputs per target (hours on two cores).
"""

from __future__ import annotations

import base64
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest

from fuzz.targets import TARGETS, available

from .test_service_support import processes

REPOSITORY = Path(__file__).resolve().parents[1]

CI_RUNS = {name: 20_000 for name, t in TARGETS.items() if t.listed}
# fewer for the slow ones, to keep this file under 3 minutes on two shared cores: LAZ decoding
# (laspy + lazrs) runs 600-1,600 inputs a second, manifests (tomllib + pydantic) 300-700, the
# others 5,000-15,000
CI_RUNS |= {"points_laz": 10_000, "manifest_toml": 10_000}
SOAK_RUNS = 1_000_000
# the fuzzer's random seed. A run is not repeated exactly (three of points_laz at seed 1 kept
# corpora of 23, 25 and 26 inputs; with PYTHONHASHSEED fixed, 24, 25 and 24): the CI run can draw
# an input no run before it did (finding 26 of RELIABILITY.md was one)
SEED = 1

RUNNABLE = [name for name in CI_RUNS if available(TARGETS[name]) is None]
SKIPPED = {name: available(TARGETS[name]) for name in CI_RUNS if name not in RUNNABLE}

CiRun = tuple[dict[int, "subprocess.CompletedProcess[str]"], Path]  # the runs by count, the findings' folder


def _fuzz(names: list[str], *args: str, artifacts: Path, timeout: float) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "fuzz", *names, *args, "--artifacts", str(artifacts)]
    return subprocess.run(cmd, cwd=REPOSITORY, capture_output=True, text=True, timeout=timeout, check=False)


def _findings(artifacts: Path, name: str) -> str:
    """The saved inputs of a target's findings, base64, for the failure message."""
    folder = artifacts / name
    files = sorted(folder.iterdir()) if folder.is_dir() else []
    return "\n".join(f"{f.name}: {base64.b64encode(f.read_bytes()[:4096]).decode()}" for f in files)


@pytest.fixture(scope="module")
def ci_run(tmp_path_factory: pytest.TempPathFactory) -> CiRun:
    """One ``python -m fuzz`` per run count (the worker imports scanreg once per call)."""
    artifacts = tmp_path_factory.mktemp("findings")
    groups: dict[int, list[str]] = defaultdict(list)
    for name in RUNNABLE:
        groups[CI_RUNS[name]].append(name)
    done = {runs: _fuzz(names, "--runs", str(runs), "--seed", str(SEED), artifacts=artifacts, timeout=1800)
            for runs, names in groups.items()}
    return done, artifacts


@pytest.mark.parametrize("name", RUNNABLE)
def test_fuzz_target_finds_nothing(ci_run: CiRun, name: str) -> None:
    done, artifacts = ci_run
    proc = done[CI_RUNS[name]]
    line = next((x for x in proc.stdout.splitlines() if x.startswith(f"{name}: ")), None)
    report = "\n".join(x for x in proc.stdout.splitlines() if x.startswith((f"{name}: ", "    ")))
    assert line is not None, f"no report for {name}:\n{proc.stdout}\n{proc.stderr}"
    found = re.match(rf"{name}: (\d+) runs in [\d.]+ s.*, no findings$", line)
    assert found, f"{report}\nsaved inputs:\n{_findings(artifacts, name)}"
    assert int(found.group(1)) == CI_RUNS[name]


def test_fuzz_runs_exit_zero(ci_run: CiRun) -> None:
    done, _ = ci_run
    for runs, proc in done.items():
        assert proc.returncode == 0, f"--runs {runs}: exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"


def test_every_decoder_has_a_target() -> None:
    """Only targets whose optional package is missing are left out, and they say why."""
    assert set(CI_RUNS) == {
        "points_ply", "points_pcd", "points_npy", "points_kitti_bin", "points_xyz", "points_las",
        "points_laz", "pose_matrix", "pose_kitti", "pose_3dmatch_log", "pose_stanford_conf", "poses_tum",
        "poses_eth", "points_eth", "kitti_calib", "kitti_times", "overlaps_3dmatch", "pointcloud2_cdr",
        "config_json", "manifest_toml", "service_request", "service_reply", "service_scan"}
    assert all(why.startswith("needs ") for why in SKIPPED.values() if why)


@pytest.mark.parametrize(("content", "kind", "message"), [
    (b"BUG", "exception", "IndexError"),
    (b"OOM", "exception", "MemoryError"),  # 64 GiB, beyond the 1024 MiB the worker may add
    (b"HANG", "timeout", "Timeout"),
])
def test_the_harness_reports_exceptions_allocations_and_hangs(tmp_path: Path, content: bytes, kind: str,
                                                              message: str) -> None:
    """The planted bugs of the ``selftest`` target: exit status 1 and the finding named."""
    path = tmp_path / "input"
    path.write_bytes(content)
    proc = _fuzz(["selftest"], "--reproduce", str(path), "--timeout", "2", artifacts=tmp_path / "a",
                 timeout=120)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert proc.stdout.startswith(f"selftest: FINDING ({kind})"), proc.stdout
    assert message in proc.stdout


def test_the_harness_finds_a_planted_bug_by_fuzzing(tmp_path: Path) -> None:
    """From an empty corpus the fuzzer reaches the planted bugs and saves the input."""
    proc = _fuzz(["selftest"], "--runs", "200000", "--seed", str(SEED), "--timeout", "2",
                 artifacts=tmp_path / "a", timeout=300)
    assert proc.returncode == 1 and "selftest: FINDING" in proc.stdout, proc.stdout + proc.stderr
    saved = list((tmp_path / "a" / "selftest").iterdir())
    assert len(saved) == 1 and saved[0].read_bytes().startswith((b"BUG", b"OOM", b"HANG"))


def _holding(root: Path) -> list[int]:
    """The processes whose command line names ``root``: the fuzz worker and its forked target."""
    return [p.pid for p in processes() if str(root) in p.argv]


def _worker_root(runner: int) -> Path | None:
    """The scratch folder of the fuzz worker that ``runner`` started, from its command line."""
    for p in processes():
        if p.ppid == runner and "fuzz.worker" in p.argv and "--many" in p.argv:
            return Path(p.argv[p.argv.index("--many") + 1])
    return None


@pytest.mark.parametrize("sigs", [[signal.SIGTERM], [signal.SIGINT], [signal.SIGKILL],
                                  [signal.SIGTERM, signal.SIGTERM, signal.SIGINT]],
                         ids=["SIGTERM", "SIGINT", "SIGKILL", "burst"])
def test_a_runner_ended_by_a_signal_takes_its_worker_and_scratch_folder(tmp_path: Path,
                                                                        sigs: list[signal.Signals]) -> None:
    """A fuzz run cut short (``timeout`` sends SIGTERM, Ctrl-C SIGINT) stops its worker and the
    target it forked, removes its scratch folder, and says so in one line (exit 128 + signal);
    killed outright (SIGKILL), its worker and target die with it (the folder is left). Signals
    in a burst: the first one Python handles stops the run, and the others are ignored (one of
    them, handled in the handling of the first, once skipped the worker's kill: the run went
    on for its whole minute)."""
    cmd = [sys.executable, "-m", "fuzz", "pose_matrix", "--seconds", "120", "--seed", str(SEED),
           "--artifacts", str(tmp_path / "a")]
    root: Path | None = None
    try:
        with subprocess.Popen(cmd, cwd=REPOSITORY, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) as run:
            held: list[int] = []
            t_end = time.monotonic() + 60.0
            try:
                while time.monotonic() < t_end and run.poll() is None:  # until the target fuzzes
                    root = root or _worker_root(run.pid)
                    if root is not None:
                        log = root / "pose_matrix" / "fuzzer.log"
                        held = _holding(root)
                        fuzzing = log.exists() and "INFO: Seed:" in log.read_text(errors="replace")
                        if len(held) == 2 and fuzzing:
                            break
                    time.sleep(0.1)
                assert root is not None and len(held) == 2, (root, held)
                for sig in sigs:
                    run.send_signal(sig)
                out, err = run.communicate(timeout=30.0)
            finally:
                if run.poll() is None:
                    run.kill()
        gone_by = time.monotonic() + 10.0
        while _holding(root) and time.monotonic() < gone_by:
            time.sleep(0.1)
        assert _holding(root) == [], f"left running: {_holding(root)}"
        if sigs == [signal.SIGKILL]:
            assert run.returncode == -signal.SIGKILL
            return
        sig = signal.Signals(run.returncode - 128) if run.returncode > 128 else None
        assert sig in sigs, (run.returncode, out, err)  # (in a burst: whichever Python handled first)
        name = {signal.SIGTERM: "terminated (SIGTERM)", signal.SIGINT: "interrupted (SIGINT)"}[sig]
        assert err.splitlines() == [f"python -m fuzz: {name}, 0 of 1 targets reported"], err
        assert not root.exists() and "Traceback" not in out + err
    finally:  # what a failed run, or SIGKILL, left
        if root is not None:
            for pid in _holding(root):
                os.kill(pid, signal.SIGKILL)
            shutil.rmtree(root, ignore_errors=True)


@pytest.mark.slow
@pytest.mark.skipif(os.environ.get("SCANREG_SOAK") != "1", reason="the long fuzz run: set SCANREG_SOAK=1")
@pytest.mark.parametrize("name", RUNNABLE)
def test_fuzz_soak(tmp_path: Path, name: str) -> None:
    """1,000,000 inputs per target, a random seed each time (so that soaks explore)."""
    proc = _fuzz([name], "--runs", str(SOAK_RUNS), artifacts=tmp_path, timeout=24 * 3600)
    assert proc.returncode == 0 and f"{name}: {SOAK_RUNS} runs in" in proc.stdout, (
        f"{proc.stdout}\nsaved inputs:\n{_findings(tmp_path, name)}")
