"""Report helpers shared by the benchmark scripts: formatting, the machine description, the
CPU other processes took during a run, the command that reproduces it, and pose errors."""

from __future__ import annotations

import math
import os
import platform
import resource
import shlex
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
REPO_ROOT = Path(__file__).resolve().parent.parent
# Environment variables that change how the engines run; shown in the report when set.
RELEVANT_ENV = (
    "OMP_NUM_THREADS",
    "OMP_WAIT_POLICY",
    "NUMBA_NUM_THREADS",
    "NUMBA_THREADING_LAYER",
    "NUMBA_CACHE_DIR",
    "NUMBA_DISABLE_JIT",
)


def median(xs: Sequence[float]) -> float:
    return float(statistics.median(xs)) if xs else math.nan


def fmt_time(s: float) -> str:
    if not math.isfinite(s):
        return "n/a"
    if s < 1e-3:
        return f"{s * 1e6:.3g} µs"
    if s < 1.0:
        return f"{s * 1e3:.3g} ms"
    return f"{s:.3g} s"


def fmt_ratio(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.1f}×" if x >= 10 else f"{x:.2f}×"


def fmt_num(x: float, digits: int = 3) -> str:
    if math.isnan(x):
        return "n/a"
    if math.isinf(x):
        return "fail"
    return f"{x:.{digits}g}"


def table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _physical_cores() -> int | None:
    try:
        pairs: set[tuple[str, str]] = set()
        phys = ""
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("physical id"):
                phys = line.split(":", 1)[1].strip()
            elif line.startswith("core id"):
                pairs.add((phys, line.split(":", 1)[1].strip()))
        return len(pairs) or None
    except OSError:
        return None


def _memory_gib() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) / (1 << 20)
    except (OSError, ValueError, IndexError):
        pass
    return None


def _git_revision() -> str:
    try:
        rev = subprocess.run(
            ["git", "-C", str(REPO_ROOT), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO_ROOT), "status", "--porcelain"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return f"{rev} (working tree has uncommitted changes)" if dirty else rev


def reproduce_command() -> str:
    def rel(p: str) -> str:
        path = Path(p).absolute()
        try:
            return str(path.relative_to(REPO_ROOT))
        except ValueError:
            return str(path)

    env = [f"{k}={shlex.quote(os.environ[k])}" for k in RELEVANT_ENV if k in os.environ]
    return " ".join([*env, shlex.join([rel(sys.executable), rel(sys.argv[0]), *sys.argv[1:]])])


@dataclass(frozen=True)
class CpuSnapshot:
    """Machine-wide busy CPU time and this process's own CPU time, in seconds."""

    wall: float
    machine_busy: float | None
    own: float
    load: tuple[float, float, float]

    @staticmethod
    def take() -> CpuSnapshot:
        busy: float | None = None
        try:
            fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
            vals = [int(v) for v in fields[:8]]  # user nice system idle iowait irq softirq steal
            busy = (sum(vals) - vals[3] - vals[4]) / os.sysconf("SC_CLK_TCK")
        except (OSError, ValueError, IndexError):
            pass
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return CpuSnapshot(time.perf_counter(), busy, ru.ru_utime + ru.ru_stime, os.getloadavg())


def interference(start: CpuSnapshot, end: CpuSnapshot) -> float | None:
    """CPU-seconds other processes used between the snapshots, or None if unknown."""
    if start.machine_busy is None or end.machine_busy is None:
        return None
    return max(0.0, (end.machine_busy - start.machine_busy) - (end.own - start.own))


def pose_errors(t_est: FloatArray, t_true: FloatArray) -> tuple[float, float]:
    """Rotation error (degrees) and translation error (scan units)."""
    t_est = np.asarray(t_est, dtype=np.float64)
    if t_est.shape != (4, 4) or not np.isfinite(t_est).all():
        return 180.0, math.inf
    r = t_est[:3, :3] @ t_true[:3, :3].T
    c = (float(np.trace(r)) - 1.0) / 2.0
    rot = math.degrees(math.acos(max(-1.0, min(1.0, c))))
    return rot, float(np.linalg.norm(t_est[:3, 3] - t_true[:3, 3]))
