"""``scanreg batch PAIRS_FILE --out RESULTS``: align many pairs, in process or on the service.

Mounted in :mod:`registration.cli` as ``app.command("batch")(batch)``.

The pairs file is CSV (``.csv``) or JSON lines (``.jsonl``, ``.ndjson``, ``.json``), one pair
a row: ``source``, ``target``, optionally ``init`` (a 4x4 text matrix guessing
``T_target_source``) and ``id`` (default: the pair's row number, from 1). A CSV file may start
with a header naming these columns (in any order); without one the columns are
``source,target[,init[,id]]``; blank lines and lines starting with ``#`` are skipped. Relative
paths are read from the pairs file's folder. Every row is checked (fields, duplicate ids,
files that do not exist) before the first pair runs.

The results file gets one JSON line per pair, in the order the pairs finish (``index`` is the
pair's place in the pairs file, from 0): ``id``, ``source``, ``target``, ``init``, ``status``
(``trusted``, ``untrusted`` or ``failed``), and either the fields of ``scanreg align --json``
(plus ``service``: the service's timings and the instance that answered) or ``error``:
``{"code", "message"}`` (the service's error codes, ``bad_input``, ``no_consensus``, ``timeout``
or ``internal``). A rich progress bar runs on stderr.

The lines go first to a hidden ``.<name>.<random>.partial`` file beside the results file, which
replaces it (``os.replace``) once every pair has run: until then the results file keeps what it
held. An interrupted run (SIGINT, SIGTERM) leaves it so and keeps the partial file, named in
the one line on stderr (exit code 130 or 143). A results file that is the pairs file or one of
the files it lists is refused.

With ``--connect`` the pairs go to the service through :class:`service.client.RegistrationClient`,
spread over its live instances, with two requests per live worker in flight (a pair answered
``busy`` is sent again until its ``--timeout`` runs out). Without, they are registered here, in
``--workers-local`` processes.

Exit code 0: every pair trusted; 3: some pair untrusted or failed; 2: bad input or usage (one
line on stderr).
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import csv
import json
import logging
import os
import signal
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Annotated, Any

import typer

from .checks import output_file, positive_number
from .errors import InvalidInputError, NoConsensusError, ScanregError

__all__ = ["BatchPair", "batch", "read_pairs"]

log = logging.getLogger(__name__)

EXIT_NO_RESULT = 3
FIELDS = ("source", "target", "init", "id")
JSON_SUFFIXES = (".jsonl", ".ndjson", ".json")
REQUESTS_PER_WORKER = 2
MAX_IN_FLIGHT = 64
_BUSY_PAUSE = (0.1, 1.0)  # first and longest pause before a pair refused busy is sent again


@dataclass(frozen=True)
class BatchPair:
    """One row of a pairs file: ``index`` its place (from 0), ``id``, the scans and the
    optional initial guess of ``T_target_source``, paths resolved."""

    index: int
    id: str
    source: Path
    target: Path
    init: Path | None = None

    def paths(self) -> dict[str, str | None]:
        return {"source": str(self.source), "target": str(self.target),
                "init": str(self.init) if self.init is not None else None}


# ---------------------------------------------------------------------------------------------
# the pairs file


def _csv_records(path: Path, text: str) -> Iterator[tuple[int, list[str]]]:
    """The line number and the cells of each CSV record; :class:`InvalidInputError` for a line
    the csv module refuses (e.g. a field over its size limit)."""
    reader = csv.reader(text.splitlines())
    try:
        for cells in reader:
            yield reader.line_num, cells
    except csv.Error as exc:
        msg = f"{path}:{reader.line_num}: not a CSV row ({exc})"
        raise InvalidInputError(msg) from None


def _csv_rows(path: Path, text: str) -> Iterator[tuple[str, dict[str, str]]]:
    header: tuple[str, ...] | None = None
    first = True
    for lineno, cells in _csv_records(path, text):
        cells = [c.strip() for c in cells]
        if not any(cells) or cells[0].startswith("#"):
            continue
        where = f"{path}:{lineno}"
        if first:
            first = False
            if cells and cells[0].lower() in FIELDS:
                names = tuple(c.lower() for c in cells)
                unknown = [n for n in names if n not in FIELDS]
                if unknown or len(set(names)) != len(names) or not {"source", "target"} <= set(names):
                    msg = (f"{where}: a header must name source and target, and may name init and id, "
                           f"each once; got {', '.join(cells)}")
                    raise InvalidInputError(msg)
                header = names
                continue
        cols = header or FIELDS
        if len(cells) > len(cols) or len(cells) < (len(cols) if header else 2):
            msg = f"{where}: {len(cells)} columns, expected {'/'.join(cols) if header else 'source,target[,init[,id]]'}"
            raise InvalidInputError(msg)
        yield where, {k: v for k, v in zip(cols, cells, strict=False) if v}


def _json_rows(path: Path, text: str) -> Iterator[tuple[str, dict[str, str]]]:
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}:{lineno}"
        try:
            doc = json.loads(line)
        except ValueError as exc:
            msg = f"{where}: not a JSON object ({exc})"
            raise InvalidInputError(msg) from None
        except RecursionError:
            msg = f"{where}: not a JSON object (nested too deeply)"
            raise InvalidInputError(msg) from None
        if not isinstance(doc, dict):
            msg = f"{where}: each line must be a JSON object, got {type(doc).__name__}"
            raise InvalidInputError(msg)
        unknown = sorted(set(doc) - set(FIELDS))
        if unknown:
            msg = f"{where}: unknown field(s) {', '.join(unknown)} (known: {', '.join(FIELDS)})"
            raise InvalidInputError(msg)
        row = {}
        for k, v in doc.items():
            if v is None:
                continue
            if not isinstance(v, (str, int)) or isinstance(v, bool) or (k != "id" and not isinstance(v, str)):
                msg = f"{where}: {k} must be a {'string or integer' if k == 'id' else 'path (a string)'}, got {v!r}"
                raise InvalidInputError(msg)
            row[k] = str(v)
        yield where, row


def read_pairs(path: Path) -> list[BatchPair]:
    """The pairs of a pairs file (see the module docstring); :class:`InvalidInputError` with the
    file and line for an unreadable file, a malformed row, a duplicate id or a missing scan."""
    suffix = path.suffix.lower()
    if suffix != ".csv" and suffix not in JSON_SUFFIXES:
        msg = f"{path}: a pairs file must be .csv or JSON lines (.jsonl, .ndjson, .json)"
        raise InvalidInputError(msg)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        msg = f"{path}: cannot read the pairs file ({getattr(exc, 'strerror', None) or exc})"
        raise InvalidInputError(msg) from None
    rows = _csv_rows(path, text) if suffix == ".csv" else _json_rows(path, text)
    base = path.parent
    pairs: list[BatchPair] = []
    seen: dict[str, str] = {}
    for where, row in rows:
        for need in ("source", "target"):
            if need not in row:
                msg = f"{where}: no {need}"
                raise InvalidInputError(msg)
        files = {k: (base / row[k]) if k in row else None for k in ("source", "target", "init")}
        for k, p in files.items():
            if p is not None and not p.is_file():
                msg = f"{where}: {k} {p} is not a file"
                raise InvalidInputError(msg)
        pid = row.get("id", str(len(pairs) + 1))
        if pid in seen:
            msg = f"{where}: id {pid!r} is used twice (first at {seen[pid]})"
            raise InvalidInputError(msg)
        seen[pid] = where
        src, tgt = files["source"], files["target"]
        assert src is not None and tgt is not None
        pairs.append(BatchPair(len(pairs), pid, src, tgt, files["init"]))
    if not pairs:
        msg = f"{path}: no pairs in the file"
        raise InvalidInputError(msg)
    return pairs


# ---------------------------------------------------------------------------------------------
# one pair


def _error_code(exc: BaseException) -> str:
    from service.errors import ServiceError

    if isinstance(exc, ServiceError):
        return exc.code
    if isinstance(exc, NoConsensusError):
        return "no_consensus"
    if isinstance(exc, (InvalidInputError, OSError)):
        return "bad_input"
    return "internal"


def _failed(pair: BatchPair, exc: BaseException) -> dict[str, Any]:
    message = " ".join(str(exc).split()) or type(exc).__name__
    return {"index": pair.index, "id": pair.id, **pair.paths(), "status": "failed",
            "error": {"code": _error_code(exc), "message": message}}


def _done(pair: BatchPair, res: Any) -> dict[str, Any]:
    doc = {"index": pair.index, "id": pair.id, **pair.paths(),
           "status": "trusted" if res.success else "untrusted", **res.to_json()}
    if "service" in res.diagnostics:
        doc["service"] = res.diagnostics["service"]
    if not res.success and res.diagnostics.get("failure"):
        doc["failure"] = str(res.diagnostics["failure"])
    return doc


def _read(pair: BatchPair) -> tuple[Any, Any, Any]:
    from .io import read_points
    from .poses import read_pose

    return (read_points(pair.source), read_points(pair.target),
            read_pose(pair.init) if pair.init is not None else None)


def align_local(pair: BatchPair, config: Any) -> dict[str, Any]:
    """Register ``pair`` in this process: its record for the results file (never raises but
    for a bug of its own)."""
    from .pipeline import register

    try:
        src, tgt, init = _read(pair)
        return _done(pair, register(src, tgt, config, init=init))
    except Exception as exc:  # noqa: BLE001 - every failure of a pair is a result to report
        log.debug("pair %s failed", pair.id, exc_info=True)
        return _failed(pair, exc)


def _warm_worker(parent: int | None = None) -> None:
    """Load the engine's kernels; in a process of ``--workers-local``, also end with its
    ``parent`` (see :func:`die_with`)."""
    from .robust import warmup

    if parent is not None:
        die_with(parent)
    warmup()


def die_with(parent: int) -> None:
    """This process killed when its ``parent`` (a pid) ends. A worker's SIGINT and SIGTERM are
    blocked (see :func:`_deaf_children`), so a parent killed outright (SIGKILL, the OOM killer)
    left it waiting for work forever, and ``kill PID`` did not end it; the fuzz runner's worker
    would go on fuzzing. Linux's ``PR_SET_PDEATHSIG`` sends it SIGKILL then (when the parent's
    thread that started it ends, strictly); elsewhere a thread looks for the parent every
    second (a thread does not survive a fork: a forked child calls this again). A parent
    already gone ends this process at once."""
    import ctypes

    try:
        arg = ctypes.c_ulong  # (prctl takes unsigned longs after its option)
        # 1: PR_SET_PDEATHSIG
        watched = ctypes.CDLL(None).prctl(1, arg(signal.SIGKILL), arg(0), arg(0), arg(0)) == 0
    except (OSError, AttributeError):
        watched = False
    if not watched:
        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(1.0)
            os._exit(1)

        threading.Thread(target=watch, name="scanreg-parent", daemon=True).start()
    if os.getppid() != parent:  # it ended before the watch began
        os._exit(1)


def align_remote(client: Any, pair: BatchPair, config: Any, timeout: float,
                 stop: threading.Event | None = None) -> dict[str, Any]:
    """Register ``pair`` on the service through ``client`` within ``timeout`` seconds, sending
    it again after a pause while every instance answers ``busy`` (not once ``stop`` is set:
    an interrupted batch waits for the requests in flight only)."""
    from service.errors import BusyError

    t_end = time.monotonic() + timeout
    pause = _BUSY_PAUSE[0]
    stop = stop if stop is not None else threading.Event()
    try:
        src, tgt, init = _read(pair)
        while True:
            try:
                # (reading may have spent the timeout: the request then times out at once)
                res = client.register(src, tgt, config=config, init=init,
                                      timeout=max(t_end - time.monotonic(), 1e-3), request_id=f"batch-{pair.index}")
                return _done(pair, res)
            except BusyError:
                if t_end - time.monotonic() < pause + 0.5 or stop.wait(pause):
                    raise
                pause = min(2 * pause, _BUSY_PAUSE[1])
    except Exception as exc:  # noqa: BLE001
        log.debug("pair %s failed", pair.id, exc_info=True)
        return _failed(pair, exc)


# ---------------------------------------------------------------------------------------------
# the command


class _Tally:
    def __init__(self) -> None:
        self.counts = {"trusted": 0, "untrusted": 0, "failed": 0}

    def add(self, record: dict[str, Any]) -> None:
        self.counts[record["status"]] += 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def line(self) -> str:
        c = self.counts
        return f"{c['trusted']} trusted, {c['untrusted']} untrusted, {c['failed']} failed"


def _run_all(pairs: list[BatchPair], submit: Callable[[BatchPair], cf.Future[dict[str, Any]]],
             emit: Callable[[dict[str, Any]], None],
             starting: contextlib.AbstractContextManager[Any] | None = None,
             abandon: Callable[[list[cf.Future[dict[str, Any]]]], None] | None = None) -> None:
    """Submit every pair (inside ``starting``) and emit the records as they come; on any
    exception, ``abandon`` the futures (by default, cancel those not started) and raise it."""
    futures: list[cf.Future[dict[str, Any]]] = []
    try:
        with starting if starting is not None else contextlib.nullcontext():
            futures.extend(submit(p) for p in pairs)
        for fut in cf.as_completed(futures):
            emit(fut.result())
    except BaseException:
        if abandon is not None:
            abandon(futures)
        else:
            for f in futures:
                f.cancel()
        raise


def batch(
    pairs_file: Annotated[Path, typer.Argument(help="Pairs: CSV or JSON lines of source, target[, init, id].")],
    out: Annotated[Path, typer.Option("--out", help="Results, one JSON line per pair (replaced when every pair "
                                                    "has run; an interrupted run leaves it as it was).")],
    connect: Annotated[list[str] | None, typer.Option("--connect", help="Use the service at this endpoint (repeatable), e.g. a zenoh router.")] = None,
    prefix: Annotated[str, typer.Option(help="Key prefix of the service.")] = "scanreg",
    workers_local: Annotated[int, typer.Option("--workers-local", help="Without --connect: processes registering here.")] = 1,
    timeout: Annotated[float, typer.Option(help="Seconds per pair (with --connect: to wait for its answer; here: "
                                                "half of it is the global stage's time budget).")] = 120.0,
    voxel_size: Annotated[float | None, typer.Option(help="Voxel size in scan units (default: chosen per pair).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed (reproducible runs).")] = 0,
) -> None:
    """Align every pair of PAIRS_FILE and write one JSON line per pair to --out.

    With --connect the pairs go to the scanreg service (spread over its live instances);
    without, they are registered here. Exit code 0: every pair trusted; 3: some pair untrusted
    or failed; 2: bad input or usage.
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    from .pipeline import RegistrationConfig

    positive_number(timeout, "--timeout")
    if workers_local < 1:
        raise typer.BadParameter(f"--workers-local must be at least 1, got {workers_local}")
    if connect and workers_local != 1:
        raise typer.BadParameter("--workers-local is for registering here; with --connect the service's workers run")
    pairs = read_pairs(pairs_file)
    _check_out(out, pairs_file, pairs)
    config = RegistrationConfig(voxel_size=voxel_size, seed=seed)
    console = Console(stderr=True)
    bar = Progress(TextColumn("[bold]batch"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   TimeRemainingColumn(), TextColumn("{task.description}"), console=console)
    tally = _Tally()
    lock = threading.Lock()
    dest = Path(os.path.realpath(out))  # through a symbolic link: replace what it points to
    partial, sink = _open_partial(out, dest)
    interrupt = _Interrupt()
    try:
        with _signals_interrupt(interrupt):
            client = _client(tuple(connect), prefix, timeout) if connect else None
            bar.start()
            task = bar.add_task("starting", total=len(pairs))

            def emit(record: dict[str, Any]) -> None:
                with lock:
                    interrupt.check()  # the record may be the error an interrupt was turned into
                    with interrupt.held():  # written and counted, or neither
                        sink.write(json.dumps(record, allow_nan=False, default=_plain) + "\n")
                        sink.flush()
                        tally.add(record)
                        bar.update(task, advance=1, description=tally.line())
                    interrupt.check()

            if client is not None:
                with client:
                    _through_service(pairs, client, config, timeout, emit, bar, task)
            else:
                _in_process(pairs, config.model_copy(update={"global_": config.global_.model_copy(
                    update={"time_budget": 0.5 * timeout})}), workers_local, emit, bar, task, interrupt)
            interrupt.check()  # one turned into an error after the last record (a pool's or client's close)
            sink.close()
    except BaseException as exc:
        # an interrupt, or an error one was turned into (in the kernels' warm-up, say)
        signum = exc.signum if isinstance(exc, _Interrupted) else interrupt.signum
        kept = _abandon(bar, sink, partial, tally.total)
        if signum is not None:
            name = signal.Signals(signum).name
            where = f"the results so far are in {partial}" if kept else "no pair had finished"
            typer.echo(f"scanreg: interrupted ({name}) after {tally.total} of {len(pairs)} pairs: "
                       f"{out} left as it was; {where}", err=True)
            raise typer.Exit(128 + signum) from None
        if not kept or not isinstance(exc, (OSError, ScanregError)):
            raise
        msg = f"{' '.join(str(exc).split())}; {out} left as it was, the results so far are in {partial}"
        raise (OSError(msg) if isinstance(exc, OSError) else ScanregError(msg)) from None
    try:
        os.replace(partial, dest)
    except OSError as exc:
        _wipe(bar)
        msg = f"--out {out}: cannot replace it ({exc.strerror or exc}); the results are in {partial}"
        raise InvalidInputError(msg) from None
    bar.stop()
    typer.echo(f"{len(pairs)} pairs: {tally.line()}; wrote {out}")
    if tally.counts["trusted"] != len(pairs):
        raise typer.Exit(EXIT_NO_RESULT)


def _check_out(out: Path, pairs_file: Path, pairs: list[BatchPair]) -> None:
    """Refuse a results file that is a folder, that cannot be written, or that is the pairs file
    or one of the files it lists (the run would replace it)."""
    inputs: dict[Path, str] = {pairs_file: "the pairs file"}
    for pair in pairs:
        for kind, path in (("source", pair.source), ("target", pair.target), ("init", pair.init)):
            if path is not None:
                inputs.setdefault(path, f"the {kind} of pair {pair.id}")
    output_file(out, inputs, "the results")


def _open_partial(out: Path, dest: Path) -> tuple[Path, IO[str]]:
    """A new hidden file beside ``dest`` for the results as they come, with the permissions
    ``dest`` has (or a new file would get)."""
    try:
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".partial")
    except OSError as exc:
        msg = f"--out {out}: cannot write the results there ({exc.strerror or exc})"
        raise InvalidInputError(msg) from None
    try:
        try:
            mode = dest.stat().st_mode & 0o7777
        except OSError:
            mode = 0o666 & ~_umask()
        os.fchmod(fd, mode)
        return Path(name), os.fdopen(fd, "w", encoding="utf-8")
    except BaseException:
        os.close(fd)
        Path(name).unlink(missing_ok=True)
        raise


def _umask() -> int:
    """The process's umask, from /proc where Linux (4.7 on) shows it: reading it with
    ``os.umask`` sets it for a moment, for every thread of the process."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    umask = os.umask(0o077)  # (the moment's umask the strictest: a file made meanwhile is private)
    os.umask(umask)
    return umask


def _wipe(bar: Any) -> None:
    """Stop the progress bar and clear it (off a terminal: never print it), so that the error
    line stands alone."""
    bar.live.transient = True
    bar.live.stop()  # not bar.stop(), which ends with a blank line off a terminal


def _abandon(bar: Any, sink: IO[str], partial: Path, records: int) -> bool:
    """End a run that did not complete: the bar wiped, the partial file closed, and kept only if
    it holds a result. Whether it was kept."""
    _wipe(bar)
    with contextlib.suppress(OSError):
        sink.close()
    if records:
        return True
    partial.unlink(missing_ok=True)
    return False


class _Interrupted(BaseException):
    """SIGINT or SIGTERM while the pairs run."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class _Interrupt:
    """SIGINT or SIGTERM while the pairs run: its handler (:meth:`on_signal`) raises
    :class:`_Interrupted`, and keeps the signal.

    The handler runs in the main thread wherever it is, and code that calls back into Python
    from C can turn its exception into another: numba's dispatcher raises ``SystemError("...
    returned a result with an exception set")`` with it as the cause, which a pair's ``except
    Exception`` reported as a failed pair, and the run went on to the end. So every record is
    checked against the signal kept before it is written: an interrupt ends the run at the
    latest when the pair it landed in ends, and that pair's record (made under the interrupt)
    is not kept. While :meth:`held`, the handler only keeps the signal: a record is written and
    counted, or neither. (Blocking the signals in the main thread would not do: delivered to
    another thread, the handler still runs in the main one at its next instruction.)
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self._held = 0

    def on_signal(self, signum: int, _frame: Any) -> None:
        self.signum = signum
        if not self._held:
            raise _Interrupted(signum)

    @contextlib.contextmanager
    def held(self) -> Iterator[None]:
        """No :class:`_Interrupted` raised inside (:meth:`check` after it raises it)."""
        self._held += 1
        try:
            yield
        finally:
            self._held -= 1

    def check(self) -> None:
        """Raise :class:`_Interrupted` if a signal has come."""
        if self.signum is not None:
            raise _Interrupted(self.signum)


@contextlib.contextmanager
def _signals_interrupt(interrupt: _Interrupt) -> Iterator[None]:
    """SIGINT and SIGTERM handled by ``interrupt`` in the main thread (elsewhere signals cannot
    be handled: nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, interrupt.on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


@contextlib.contextmanager
def _deaf_children(interrupt: _Interrupt) -> Iterator[None]:
    """SIGINT and SIGTERM blocked in this thread while worker processes start inside: they start
    with them blocked (the mask goes through fork and exec) and never get them. A Ctrl-C from a
    terminal reaches every process of the group, and the run is the parent's to end: a worker it
    reached printed tracebacks (in its start-up imports, its warm-up, or waiting for work), and
    a worker it killed broke the pool. The parent kills its workers when the run ends early, and
    they die with it (:func:`die_with`). The parent's own signal is not lost: another thread
    takes it, or it waits here until the mask is restored. Meanwhile the handler only keeps it
    (a signal just after the block would otherwise skip the restore), and it is raised after."""
    blocked = {signal.SIGINT, signal.SIGTERM}
    with interrupt.held():
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, blocked)
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)
    interrupt.check()


def _plain(value: Any) -> Any:
    """JSON for the numpy scalars and arrays a diagnostics dict may hold."""
    import numpy as np

    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _in_process(pairs: list[BatchPair], config: Any, workers: int, emit: Callable[[dict[str, Any]], None],
                bar: Any, task: Any, interrupt: _Interrupt) -> None:
    if workers == 1:
        bar.update(task, description="loading the engine's kernels")
        _warm_worker()
        for p in pairs:
            emit(align_local(p, config))
        return
    import multiprocessing as mp

    bar.update(task, description=f"starting {workers} processes")
    # (the workers start in the thread that submits, and die when it ends (die_with): this one,
    # which outlives the pool; none is started later, as max_tasks_per_child is not set)
    with cf.ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_warm_worker,
                                initargs=(os.getpid(),)) as pool:

        def kill_workers(_futures: list[cf.Future[dict[str, Any]]]) -> None:
            # the run ends here, and the pairs the workers are on would not be kept: they go at
            # once, not when those pairs (and the ones queued for them) end (a second signal
            # meanwhile does not stop that: their signals are blocked, and the pool would run
            # every pair left). The futures are not cancelled: Python 3.11's pool, when its
            # workers die, sets an exception on each one pending and fails on a cancelled one
            # (InvalidStateError, a traceback printed)
            with interrupt.held():
                for proc in list((getattr(pool, "_processes", None) or {}).values()):  # (the pool's own)
                    proc.kill()

        # the processes start in the first submits
        _run_all(pairs, lambda p: pool.submit(align_local, p, config), emit, _deaf_children(interrupt),
                 kill_workers)


def _client(connect: tuple[str, ...], prefix: str, timeout: float) -> Any:
    """A client of the service at ``connect``: :class:`NoServiceError` (exit code 2) when
    nothing serves ``prefix`` there."""
    from service.client import RegistrationClient

    client = RegistrationClient(connect, prefix, timeout=timeout)
    try:
        if not client.wait_for_instances(1, timeout=min(3.0, timeout)):
            client.health(timeout=min(3.0, timeout))  # raises NoServiceError when nothing answers
        client.refresh_health()
    except BaseException:
        client.close()
        raise
    return client


def _through_service(pairs: list[BatchPair], client: Any, config: Any, timeout: float,
                     emit: Callable[[dict[str, Any]], None], bar: Any, task: Any) -> None:
    workers = sum(len(i.workers) for i in client.instances().values())
    in_flight = max(REQUESTS_PER_WORKER, min(MAX_IN_FLIGHT, REQUESTS_PER_WORKER * workers))
    log.info("batch: %d pairs, %d live worker(s), %d request(s) in flight", len(pairs), workers, in_flight)
    bar.update(task, description=f"{workers} worker(s) live, {in_flight} requests in flight")
    stop = threading.Event()
    with cf.ThreadPoolExecutor(in_flight, thread_name_prefix="scanreg-batch") as pool:
        try:
            _run_all(pairs, lambda p: pool.submit(align_remote, client, p, config, timeout, stop), emit)
        except BaseException:
            stop.set()  # no more retries of busy pairs: the pool's exit waits for the requests in flight
            raise
