"""``python -m fuzz``: run fuzz targets, each in its own process, and report what they found.

    python -m fuzz list
    python -m fuzz TARGET [TARGET ...] --runs N [--seconds S] [--corpus DIR] [--seed K]
    python -m fuzz all --runs 20000
    python -m fuzz TARGET --reproduce FILE [FILE ...]

Each target runs in a process of its own: one worker (``python -m fuzz.worker``) imports scanreg
once and forks a child per target, in turn, because atheris takes its process over and exits
when the fuzzer stops. The fuzzer stops after ``--runs`` inputs (the seeds count),
after ``--seconds``, or at the first finding. Limits: ``--timeout`` seconds per input,
``--rss-limit-mb`` of resident memory, ``--max-alloc-mb`` of address space beyond what the
process holds after its imports (so a header that claims 10^12 points is a ``MemoryError``,
not a swapping machine).

``--corpus DIR`` keeps the inputs the fuzzer found interesting in ``DIR/TARGET`` and starts
from them next time (default: a temporary folder, deleted). Findings are saved to
``--artifacts DIR/TARGET/`` (default ``fuzz-findings/``) as ``crash-*``, ``timeout-*`` or
``oom-*`` files; ``--reproduce`` replays such files. Exit status: 0 when no target found
anything, 1 when one did, 2 for a bad command line or a target that could not start. Cut short
by SIGINT or SIGTERM (``timeout``), the run stops its worker, removes its scratch folder and
exits 130 or 143; killed outright, its worker and target die with it.

This runner imports nothing of scanreg (only the worker does), so it starts at once.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Generator, Iterator
from dataclasses import dataclass
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]

_DONE = re.compile(r"^Done (\d+) runs in (\d+) second", re.MULTILINE)
_EXECUTED = re.compile(r"^stat::number_of_executed_units: (\d+)", re.MULTILINE)
_COVERAGE = re.compile(r"cov: (\d+) ft: (\d+) corp: (\d+)/")
_ARTIFACT = re.compile(r"Test unit written to (\S+)")
_KINDS = (("Uncaught Python exception", "exception"), ("ERROR: libFuzzer: timeout", "timeout"),
          ("ERROR: libFuzzer: out-of-memory", "out of memory"), ("ERROR: libFuzzer: deadly signal", "signal"))


@dataclass
class Outcome:
    target: str
    returncode: int
    runs: int | None
    seconds: float
    coverage: int | None
    corpus: int | None
    finding: str | None  # kind of finding, None if none
    artifact: Path | None
    log: str


def _environment(max_alloc_mb: int) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPOSITORY), *filter(None, [env.get("PYTHONPATH")])])
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS",
                "RAYON_NUM_THREADS"):
        env.setdefault(var, "1")  # the decoders are single-threaded; the machine may be shared
    env["SCANREG_FUZZ_MAX_ALLOC_MB"] = str(max_alloc_mb)
    return env


def _scratch_root() -> str | None:
    shm = Path("/dev/shm")
    return str(shm) if shm.is_dir() and os.access(shm, os.W_OK) else None


def list_targets() -> list[tuple[str, str, str]]:
    """(name, "ok" or why it cannot run, description) of every target, asked of a worker."""
    out = subprocess.run([sys.executable, "-m", "fuzz.worker", "--list"], capture_output=True, text=True,
                         env=_environment(0), cwd=REPOSITORY, check=True)
    return [tuple(line.split("\t", 2)) for line in out.stdout.splitlines() if line]  # type: ignore[misc]


def _summarise(target: str, rc: int, log: str, seconds: float) -> Outcome:
    done = _DONE.findall(log) or _EXECUTED.findall(log)
    cov = _COVERAGE.findall(log)
    artifact = _ARTIFACT.findall(log)
    kind = next((k for marker, k in _KINDS if marker in log), None)
    if kind is None and rc != 0:
        kind = f"exit status {rc}"
    runs = int(done[-1] if isinstance(done[-1], str) else done[-1][0]) if done else None
    edges, corpus = (int(cov[-1][0]), int(cov[-1][2])) if cov else (None, None)
    saved = Path(artifact[-1]) if artifact else None
    return Outcome(target, rc, runs, seconds, edges, corpus, kind, saved, log)


def _fuzzer_args(target: str, root: Path, args: argparse.Namespace) -> list[str]:
    """libFuzzer's arguments for one target (its folder ``root/target`` exists)."""
    workdir = root / target
    artifacts = Path(args.artifacts).resolve() / target
    artifacts.mkdir(parents=True, exist_ok=True)
    flags = [f"-timeout={args.timeout}", f"-rss_limit_mb={args.rss_limit_mb}",
             f"-artifact_prefix={artifacts}/", "-print_final_stats=1"]
    if args.reproduce:
        return flags + [str(Path(f).resolve()) for f in args.reproduce]
    flags.append(f"-runs={args.runs if args.runs is not None else -1}")
    if args.seconds is not None:
        flags.append(f"-max_total_time={args.seconds}")
    if args.seed is not None:
        flags.append(f"-seed={args.seed}")
    if args.max_len is not None:
        flags.append(f"-max_len={args.max_len}")
    if args.corpus:
        corpus = Path(args.corpus).resolve() / target
        corpus.mkdir(parents=True, exist_ok=True)
    else:
        corpus = workdir / "corpus"
        corpus.mkdir()
    return flags + [str(corpus), str(workdir / "seeds")]  # new inputs go to the first folder


_STOPPING = {signal.SIGINT, signal.SIGTERM}


@contextlib.contextmanager
def _held() -> Iterator[None]:
    """SIGINT and SIGTERM held back while the block runs (delivered as it ends), so that a
    second signal cannot cut a clean-up short (the runner has no other thread to take them)."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOPPING)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def run_targets(names: list[str], args: argparse.Namespace) -> Generator[Outcome, None, None]:
    """Fuzz (or, with ``args.reproduce``, replay files on) each target in a process of its own,
    forked in turn by one worker that imported scanreg once; outcomes as the targets end."""
    root: Path | None = None
    try:
        with _held():  # (a signal now finds the folder made and its removal armed)
            root = Path(tempfile.mkdtemp(prefix="scanreg-fuzz-", dir=_scratch_root()))
        for name in names:
            (root / name).mkdir()
            (root / name / "args.json").write_text(json.dumps(_fuzzer_args(name, root, args)))
        cmd = [sys.executable, "-m", "fuzz.worker", "--many", str(root), *names]
        env = _environment(args.max_alloc_mb) | {"SCANREG_FUZZ_PARENT": str(os.getpid())}
        # the worker and its targets in a process group of their own, which the runner ends
        # when it ends early (a signal, an error); they die with the runner killed outright
        with subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env, cwd=REPOSITORY,
                              start_new_session=True) as worker:
            assert worker.stdout is not None
            try:
                for line in worker.stdout:
                    name, code, seconds = line.split()
                    log_path = root / name / "fuzzer.log"
                    log = log_path.read_text(errors="replace") if log_path.exists() else ""
                    outcome = _summarise(name, int(code), log, float(seconds))
                    if args.reproduce and outcome.finding is None:
                        outcome.runs = len(args.reproduce)
                    yield outcome
            except BaseException:  # a signal, the caller done early (GeneratorExit): the worker too
                with _held(), contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(worker.pid, signal.SIGKILL)
                raise
        if worker.returncode != 0:
            raise SystemExit(f"the fuzz worker failed (exit status {worker.returncode}); see above")
    finally:
        with _held():
            _clean_up(root, names, Path(args.artifacts).resolve())


def _clean_up(root: Path | None, names: list[str], artifacts: Path) -> None:
    """The scratch folder removed, and the findings' folders that stayed empty."""
    if root is not None:
        shutil.rmtree(root, ignore_errors=True)
    for name in names:
        if (artifacts / name).is_dir() and not any((artifacts / name).iterdir()):
            (artifacts / name).rmdir()
    if artifacts.is_dir() and not any(artifacts.iterdir()):
        artifacts.rmdir()


def _report(o: Outcome, verbose: bool) -> None:
    if verbose:
        print(o.log)
    if o.finding is None and o.returncode == 0:
        cov = f", coverage {o.coverage} edges, corpus {o.corpus} inputs" if o.coverage is not None else ""
        print(f"{o.target}: {o.runs} runs in {o.seconds:.1f} s{cov}, no findings", flush=True)
        return
    print(f"{o.target}: FINDING ({o.finding}) after {o.runs if o.runs is not None else '?'} runs "
          f"in {o.seconds:.1f} s", flush=True)
    lines = o.log.splitlines()
    start = next((k for k, line in enumerate(lines)
                  if line.lstrip().startswith(("=== Uncaught", "=== Timeout", "==", "ALARM"))), None)
    tail = lines[start:start + 60] if start is not None else lines[-40:]
    print("\n".join("    " + line for line in tail))
    if o.artifact is not None:
        size = o.artifact.stat().st_size if o.artifact.exists() else "?"
        print(f"    input ({size} bytes) saved to {o.artifact}\n"
              f"    reproduce: python -m fuzz {o.target} --reproduce {o.artifact}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fuzz", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("targets", nargs="+", help="target names, 'all', or 'list'")
    parser.add_argument("--runs", type=int, help="inputs per target, the seeds included")
    parser.add_argument("--seconds", type=int, help="stop each target after this many seconds")
    parser.add_argument("--corpus", help="keep each target's corpus in DIR/TARGET across runs")
    parser.add_argument("--artifacts", default="fuzz-findings", help="save findings in DIR/TARGET/")
    parser.add_argument("--seed", type=int, help="the fuzzer's random seed (default: random)")
    parser.add_argument("--max-len", type=int, help="longest input (default: the largest seed, >= 4096)")
    parser.add_argument("--timeout", type=int, default=10, help="seconds one input may take (default 10)")
    parser.add_argument("--rss-limit-mb", type=int, default=2048, help="resident memory limit (default 2048)")
    parser.add_argument("--max-alloc-mb", type=int, default=1024,
                        help="address space a worker may add after its imports (default 1024; 0: no cap)")
    parser.add_argument("--reproduce", nargs="+", metavar="FILE", help="replay these inputs, once each")
    parser.add_argument("-v", "--verbose", action="store_true", help="print the fuzzer's whole log")
    args = parser.parse_args(argv)
    # SIGTERM (timeout, kill) ends the run as Ctrl-C does: the worker stopped, the scratch
    # folder in /dev/shm removed, one line, exit status 128 + the signal's number. SIGINT too
    # when the runner started with it ignored (a background job of a script)
    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    names: list[str] = []
    reported = 0
    try:
        if args.targets == ["list"]:
            for name, why, description in list_targets():
                print(f"{name:20} {description}" + ("" if why == "ok" else f"  [{why}]"))
            return 0
        if args.runs is None and args.seconds is None and not args.reproduce:
            parser.error("give --runs, --seconds or --reproduce")
        if args.reproduce and len(args.targets) != 1:
            parser.error("--reproduce takes one target")
        names = args.targets
        if names == ["all"]:
            listed = list_targets()
            for name, why, _ in listed:
                if why != "ok":
                    print(f"{name}: skipped, {why}", flush=True)
            names = [name for name, why, _ in listed if why == "ok"]
        status = 0
        with contextlib.closing(run_targets(names, args)) as outcomes:  # (closed early: cleaned up at once)
            for outcome in outcomes:
                _report(outcome, args.verbose)
                reported += 1
                if outcome.finding in {kind for _, kind in _KINDS}:
                    status = max(status, 1)
                elif outcome.finding is not None or outcome.returncode != 0:
                    status = 2  # the target could not start (a refused seed, a missing package, ...)
    except KeyboardInterrupt:
        return _cut_short("interrupted (SIGINT)", signal.SIGINT, reported, len(names))
    except _Terminated:
        return _cut_short("terminated (SIGTERM)", signal.SIGTERM, reported, len(names))
    return status


def _cut_short(what: str, sig: int, reported: int, total: int) -> int:
    print(f"python -m fuzz: {what}, {reported} of {total} targets reported", file=sys.stderr)
    return 128 + sig


class _Terminated(Exception):
    """SIGTERM, raised in the main thread."""


_STOPPED: list[int] = []  # the signal that stopped the run


def _stop(signum: int, frame: object) -> None:
    # one stop is enough: the signals after it are held back for good and, if already caught
    # (Python runs the handler of each signal caught so far, one after another), ignored, so
    # that none lands in the handling of the first (before the worker is killed, say)
    signal.pthread_sigmask(signal.SIG_BLOCK, _STOPPING)
    if _STOPPED:
        return
    _STOPPED.append(signum)
    raise KeyboardInterrupt if signum == signal.SIGINT else _Terminated


if __name__ == "__main__":
    sys.exit(main())
