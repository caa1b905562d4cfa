"""``scanreg batch``: pairs files (CSV, JSON lines), the results file, exit codes, in process
(one and two processes) and through the service."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from registration.cli import main
from registration.cli_batch import BatchPair, read_pairs
from registration.io import write_points
from registration.poses import write_pose

from .conftest import assert_pose_close
from .test_service_support import processes, running_service, synthetic_pair, wait_for, worker_pids

ALIGN_FIELDS = {"transformation", "success", "fitness", "inlier_rmse", "num_inliers", "num_correspondences",
                "timings"}


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """A folder with a source and a target of known ``T_target_source``, a noise cloud, an
    unreadable .ply and an initial guess; the truth."""
    d = tmp_path_factory.mktemp("batch")
    src, tgt, t_true = synthetic_pair(3, 20_000)
    write_points(d / "src.npy", src)
    write_points(d / "tgt.npy", tgt)
    write_points(d / "noise.npy", np.random.default_rng(0).normal(size=(400, 3)))
    (d / "broken.ply").write_text("ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nend_header\n1\n")
    write_pose(d / "guess.txt", t_true)
    return d, t_true


def _partials(folder: Path) -> list[Path]:
    """The results files of runs that did not complete, in ``folder``."""
    return sorted(folder.glob(".*.partial"))


def _records(path: Path) -> dict[str, dict[str, Any]]:
    lines = path.read_text().splitlines()
    docs = [json.loads(line) for line in lines]
    assert len({d["id"] for d in docs}) == len(docs)
    return {d["id"]: d for d in docs}


def test_pairs_files_csv_with_and_without_header_and_json_lines(scans: tuple[Path, np.ndarray]) -> None:
    d, _ = scans
    (d / "h.csv").write_text("# made by hand\nid,target,source\nfirst,tgt.npy,src.npy\n\nsecond,tgt.npy,noise.npy\n")
    (d / "plain.csv").write_text("src.npy,tgt.npy\nsrc.npy,tgt.npy,guess.txt,with-init\n")
    (d / "p.jsonl").write_text('{"source": "src.npy", "target": "tgt.npy", "id": 7}\n\n'
                               '{"source": "src.npy", "target": "tgt.npy", "init": "guess.txt"}\n')
    assert read_pairs(d / "h.csv") == [BatchPair(0, "first", d / "src.npy", d / "tgt.npy"),
                                       BatchPair(1, "second", d / "noise.npy", d / "tgt.npy")]
    assert read_pairs(d / "plain.csv") == [BatchPair(0, "1", d / "src.npy", d / "tgt.npy"),
                                           BatchPair(1, "with-init", d / "src.npy", d / "tgt.npy", d / "guess.txt")]
    assert [(p.id, p.init) for p in read_pairs(d / "p.jsonl")] == [("7", None), ("2", d / "guess.txt")]


@pytest.mark.parametrize(("name", "text", "pattern"), [
    ("p.txt", "src.npy,tgt.npy\n", r"p\.txt: a pairs file must be \.csv or JSON lines"),
    ("p.csv", "", r"p\.csv: no pairs in the file"),
    ("p.csv", "src.npy\n", r"p\.csv:1: 1 columns, expected source,target\[,init\[,id\]\]"),
    ("p.csv", "src.npy,tgt.npy,,a,extra\n", r"p\.csv:1: 5 columns"),
    ("p.csv", "source,target,colour\n", r"p\.csv:1: a header must name source and target"),
    ("p.csv", "src.npy,tgt.npy,,a\nsrc.npy,tgt.npy,,a\n", r"p\.csv:2: id 'a' is used twice \(first at .*p\.csv:1\)"),
    ("p.csv", "src.npy,nothere.npy\n", r"p\.csv:1: target .*nothere\.npy is not a file"),
    ("p.jsonl", '{"source": "src.npy"}\n', r"p\.jsonl:1: no target"),
    ("p.jsonl", '{"source": "src.npy", "target": "tgt.npy", "pose": "x"}\n', r"p\.jsonl:1: unknown field\(s\) pose"),
    ("p.jsonl", '["src.npy", "tgt.npy"]\n', r"p\.jsonl:1: each line must be a JSON object, got list"),
    ("p.jsonl", '{"source": "src.npy", "target": 3}\n', r"p\.jsonl:1: target must be a path \(a string\), got 3"),
    ("p.jsonl", "{oops\n", r"p\.jsonl:1: not a JSON object"),
    ("p.jsonl", "[" * 100_000 + "\n", r"p\.jsonl:1: not a JSON object \(nested too deeply\)"),
    ("p.csv", "src.npy,tgt.npy\nsrc.npy," + "x" * 200_000 + "\n",
     r"p\.csv:2: not a CSV row \(field larger than field limit \(131072\)\)"),
])
def test_bad_pairs_files_exit_2_with_one_line(scans: tuple[Path, np.ndarray], capsys: pytest.CaptureFixture[str],
                                              name: str, text: str, pattern: str) -> None:
    import re

    d, _ = scans
    (d / name).write_text(text)
    out = d / "never.jsonl"
    assert main(["batch", str(d / name), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("scanreg: error: "), err
    assert re.search(pattern, err), err
    assert not out.exists() and not _partials(d)


def test_bad_options_exit_2(scans: tuple[Path, np.ndarray], capsys: pytest.CaptureFixture[str]) -> None:
    d, _ = scans
    (d / "one.csv").write_text("src.npy,tgt.npy\n")
    for args, says in ((["--timeout", "0"], "--timeout must be positive"),
                       (["--timeout", "inf"], "--timeout must be positive and finite, got inf"),
                       (["--timeout", "nan"], "--timeout must be positive and finite, got nan"),
                       (["--workers-local", "0"], "--workers-local must be at least 1"),
                       (["--workers-local", "2", "--connect", "tcp/127.0.0.1:1"], "--workers-local is for")):
        assert main(["batch", str(d / "one.csv"), "--out", str(d / "x.jsonl"), *args]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and says in err, err
    assert main(["batch", str(d / "one.csv"), "--out", str(d)]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_in_process_trusted_untrusted_and_failed(scans: tuple[Path, np.ndarray],
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    d, t_true = scans
    (d / "mixed.csv").write_text("source,target,init,id\nsrc.npy,tgt.npy,guess.txt,good\n"
                                 "noise.npy,tgt.npy,,noise\nbroken.ply,tgt.npy,,broken\n")
    out = d / "mixed.jsonl"
    assert main(["batch", str(d / "mixed.csv"), "--out", str(out)]) == 3
    captured = capsys.readouterr()
    assert "3 pairs: 1 trusted, 1 untrusted, 1 failed; wrote" in captured.out
    rec = _records(out)
    good, noise, broken = rec["good"], rec["noise"], rec["broken"]
    assert good["status"] == "trusted" and ALIGN_FIELDS <= set(good) and good["init"] == str(d / "guess.txt")
    assert_pose_close(np.array(good["transformation"]), t_true, 1.0, 0.1)
    assert (good["index"], good["source"], good["target"]) == (0, str(d / "src.npy"), str(d / "tgt.npy"))
    assert noise["status"] == "untrusted" and noise["success"] is False and noise["failure"]
    assert broken["status"] == "failed" and broken["error"]["code"] == "bad_input"
    assert "broken.ply" in broken["error"]["message"] and "transformation" not in broken
    umask = os.umask(0)
    os.umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask  # as a file opened for writing would have
    assert not _partials(d)


def test_two_local_processes(scans: tuple[Path, np.ndarray], capsys: pytest.CaptureFixture[str]) -> None:
    d, t_true = scans
    (d / "two.jsonl").write_text('{"source": "src.npy", "target": "tgt.npy", "id": "x"}\n'
                                 '{"source": "src.npy", "target": "tgt.npy", "id": "y"}\n')
    out = d / "two-out.jsonl"
    assert main(["batch", str(d / "two.jsonl"), "--out", str(out), "--workers-local", "2"]) == 0
    rec = _records(out)
    assert sorted(r["index"] for r in rec.values()) == [0, 1]
    for r in rec.values():
        assert r["status"] == "trusted"
        assert_pose_close(np.array(r["transformation"]), t_true, 1.0, 0.1)
    assert "2 pairs: 2 trusted, 0 untrusted, 0 failed" in capsys.readouterr().out


@pytest.fixture(scope="module")
def service() -> Iterator[Any]:
    with running_service(workers=1, queue_size=2, prefix="batchtest") as svc:
        yield svc


def test_through_the_service(scans: tuple[Path, np.ndarray], service: Any,
                             capsys: pytest.CaptureFixture[str]) -> None:
    d, t_true = scans
    (d / "svc.csv").write_text("src.npy,tgt.npy,,a\nsrc.npy,tgt.npy,guess.txt,b\nbroken.ply,tgt.npy,,c\n"
                               "src.npy,tgt.npy,,d\n")
    out = d / "svc.jsonl"
    assert main(["batch", str(d / "svc.csv"), "--out", str(out), "--connect", service.endpoint,
                 "--prefix", "batchtest", "--timeout", "60"]) == 3
    rec = _records(out)
    assert sorted(rec) == ["a", "b", "c", "d"]
    for k in "abd":
        assert rec[k]["status"] == "trusted", rec[k]
        assert_pose_close(np.array(rec[k]["transformation"]), t_true, 1.0, 0.1)
        svc = rec[k]["service"]
        assert svc["instance"] == service.instance and svc["request_id"] == f"batch-{rec[k]['index']}"
    assert rec["c"]["status"] == "failed" and rec["c"]["error"]["code"] == "bad_input"
    assert service.health()["busy"] == 0  # two in flight for one worker and a queue of two
    assert "4 pairs: 3 trusted, 0 untrusted, 1 failed" in capsys.readouterr().out


def test_no_service_is_exit_2(scans: tuple[Path, np.ndarray], service: Any, capsys: pytest.CaptureFixture[str]) -> None:
    d, _ = scans
    (d / "one.csv").write_text("src.npy,tgt.npy\n")
    out = d / "none.jsonl"
    assert main(["batch", str(d / "one.csv"), "--out", str(out), "--connect", service.endpoint,
                 "--prefix", "nobody", "--timeout", "5"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "nothing answers nobody/health" in err, err
    assert not out.exists() and not _partials(d)


# ---------------------------------------------------------------------------------------------
# the results file: never one of the inputs, replaced only by a complete run


def test_out_that_is_an_input_is_refused(scans: tuple[Path, np.ndarray], tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    d, _ = scans
    for name in ("src.npy", "tgt.npy", "guess.txt"):
        (tmp_path / name).write_bytes((d / name).read_bytes())
    pairs = tmp_path / "p.csv"
    pairs.write_text("src.npy,tgt.npy,guess.txt,a\n")
    (tmp_path / "link.jsonl").symlink_to(pairs)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    for out, says in ((pairs, "is the pairs file"), (tmp_path / "link.jsonl", "is the pairs file"),
                      (tmp_path / "src.npy", "is the source of pair a"),
                      (tmp_path / "tgt.npy", "is the target of pair a"), (tmp_path / "guess.txt", "is the init of pair a")):
        assert main(["batch", str(pairs), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and says in err and "would destroy it" in err, err
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_an_unwritable_out_names_the_path(scans: tuple[Path, np.ndarray], capsys: pytest.CaptureFixture[str]) -> None:
    d, _ = scans
    if not Path("/proc/version").is_file():
        pytest.skip("no /proc/version")
    (d / "one.csv").write_text("src.npy,tgt.npy\n")
    assert main(["batch", str(d / "one.csv"), "--out", "/proc/version"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--out /proc/version" in err, err


def test_a_failed_replace_keeps_the_results(scans: tuple[Path, np.ndarray], tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    d, _ = scans
    (tmp_path / "one.csv").write_text(f"{d / 'src.npy'},{d / 'tgt.npy'}\n")
    out = tmp_path / "r.jsonl"
    out.write_text("old\n")

    def refuse(src: object, dst: object) -> None:
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "replace", refuse)
    assert main(["batch", str(tmp_path / "one.csv"), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    [partial] = _partials(tmp_path)
    assert err == [f"scanreg: error: --out {out}: cannot replace it (Permission denied); the results are in {partial}"]
    assert out.read_text() == "old\n" and json.loads(partial.read_text())["status"] == "trusted"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_an_interrupted_run_leaves_out_as_it_was(scans: tuple[Path, np.ndarray], tmp_path: Path,
                                                 sig: signal.Signals) -> None:
    """The results so far stay in the partial file, which the one line on stderr names."""
    d, _ = scans
    (tmp_path / "many.csv").write_text(f"{d / 'src.npy'},{d / 'tgt.npy'}\n" * 500)
    out = tmp_path / "r.jsonl"
    out.write_text("old\n")
    # -X faulthandler: SIGABRT prints where every thread is, when the run does not end
    proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-c", "from registration.cli import run; run()",
                             "batch", str(tmp_path / "many.csv"), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL)
    try:
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and proc.poll() is None and out.read_text() == "old\n":
            if any(p.stat().st_size for p in _partials(tmp_path)):  # a pair has finished
                break
            time.sleep(0.05)
        proc.send_signal(sig)
        try:
            stdout, stderr = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            where = proc.communicate(timeout=30)[1]
            pytest.fail(f"the run did not end within 120 s of {sig.name}; where it was:\n{where}")
    finally:
        proc.kill()
    assert out.read_text() == "old\n"
    [partial] = _partials(tmp_path)
    lines = partial.read_text().splitlines()
    assert lines and all(json.loads(line)["status"] == "trusted" for line in lines)
    assert proc.returncode == 128 + sig, stderr
    assert stderr.strip().splitlines() == [
        f"scanreg: interrupted ({sig.name}) after {len(lines)} of 500 pairs: {out} left as it was; "
        f"the results so far are in {partial}"]


def _group(pgid: int) -> list[int]:
    """The processes of process group ``pgid`` (not the zombies)."""
    return [p.pid for p in processes() if p.pgid == pgid]


@pytest.mark.parametrize(("sig", "when"), [(signal.SIGINT, "starting"), (signal.SIGINT, "running"),
                                           (signal.SIGTERM, "running")])
def test_a_signal_to_the_whole_group_with_workers_local(scans: tuple[Path, np.ndarray], tmp_path: Path,
                                                        sig: signal.Signals, when: str) -> None:
    """A Ctrl-C from a terminal reaches the worker processes too (and ``kill -- -PGID`` does):
    the parent ends the run alone, with its one line. Before, workers it reached as they started
    printed KeyboardInterrupt tracebacks (their start-up imports, their warm-up), and the pool
    they broke could print one of its own."""
    d, _ = scans
    (tmp_path / "many.csv").write_text(f"{d / 'src.npy'},{d / 'tgt.npy'}\n" * 200)
    out = tmp_path / "r.jsonl"
    out.write_text("old\n")
    argv = [sys.executable, "-X", "faulthandler", "-c", "from registration.cli import run; run()",
            "batch", str(tmp_path / "many.csv"), "--out", str(out), "--workers-local", "2"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and proc.poll() is None:
            if when == "starting":  # both workers exist: they are importing, or warming up
                if len(worker_pids(_group(proc.pid))) == 2:
                    break
            elif any(p.stat().st_size for p in _partials(tmp_path)):  # a pair has finished
                break
            time.sleep(0.02)
        assert proc.poll() is None, proc.communicate()
        os.killpg(proc.pid, sig)
        try:
            stdout, stderr = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGABRT)
            where = proc.communicate(timeout=30)[1]
            pytest.fail(f"the run did not end within 120 s of {sig.name} to its group; where it was:\n"
                        f"{where}")
        # the workers go with the run (killed: the pairs they were on would not be kept)
        assert wait_for(lambda: not _group(proc.pid), 10.0), _group(proc.pid)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    assert out.read_text() == "old\n"
    partials = _partials(tmp_path)
    records = [json.loads(line) for p in partials for line in p.read_text().splitlines()]
    assert all(r["status"] == "trusted" for r in records) and len(partials) == (1 if records else 0)
    assert when == "running" or not records
    where = f"the results so far are in {partials[0]}" if records else "no pair had finished"
    assert stderr.strip().splitlines() == [
        f"scanreg: interrupted ({sig.name}) after {len(records)} of 200 pairs: {out} left as it was; {where}"]
    assert proc.returncode == 128 + sig


def test_the_workers_local_die_with_a_parent_killed_outright(scans: tuple[Path, np.ndarray],
                                                             tmp_path: Path) -> None:
    """Their SIGINT and SIGTERM blocked, the workers of a parent killed with SIGKILL (or by the
    OOM killer) waited for work forever, and SIGTERM did not end them: they die with it now."""
    d, _ = scans
    (tmp_path / "many.csv").write_text(f"{d / 'src.npy'},{d / 'tgt.npy'}\n" * 200)
    argv = [sys.executable, "-c", "from registration.cli import run; run()", "batch",
            str(tmp_path / "many.csv"), "--out", str(tmp_path / "r.jsonl"), "--workers-local", "2"]
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        assert wait_for(lambda: any(p.stat().st_size for p in _partials(tmp_path)), 120.0)  # at work
        assert len(worker_pids(_group(proc.pid))) == 2, _group(proc.pid)
        proc.kill()
        proc.wait(10.0)
        assert wait_for(lambda: not _group(proc.pid), 10.0), _group(proc.pid)
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)


def test_an_interrupt_turned_into_another_error_still_ends_the_run(scans: tuple[Path, np.ndarray], tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """The handler's exception can come out of compiled code as another error: numba's
    dispatcher raises SystemError ("returned a result with an exception set") with it as the
    cause, which the pair reports as failed. The run went on to the end (a SIGTERM seen lost in
    CI). It ends there now, and that pair's record, made under the interrupt, is not kept."""
    import registration.cli_batch as cb

    d, _ = scans
    (tmp_path / "ten.csv").write_text(f"{d / 'src.npy'},{d / 'tgt.npy'}\n" * 10)
    out = tmp_path / "r.jsonl"
    out.write_text("old\n")
    real, signalled = cb.align_local, []

    def align(pair: BatchPair, config: Any) -> dict[str, Any]:
        if pair.index != 2:
            return real(pair, config)
        try:
            signal.raise_signal(signal.SIGTERM)  # its handler runs before this returns
        except BaseException as exc:  # noqa: BLE001 - what numba's dispatcher does with it
            signalled.append(type(exc).__name__)
            err = SystemError("CPUDispatcher(<function _voxel_accumulate>) returned a result with an exception set")
            err.__cause__ = exc
            return cb._failed(pair, err)
        return real(pair, config)

    monkeypatch.setattr(cb, "align_local", align)
    assert main(["batch", str(tmp_path / "ten.csv"), "--out", str(out)]) == 128 + signal.SIGTERM
    assert signalled == ["_Interrupted"]
    assert out.read_text() == "old\n"
    [partial] = _partials(tmp_path)
    assert [json.loads(line)["status"] for line in partial.read_text().splitlines()] == ["trusted", "trusted"]
    assert capsys.readouterr().err.strip().splitlines() == [
        f"scanreg: interrupted (SIGTERM) after 2 of 10 pairs: {out} left as it was; "
        f"the results so far are in {partial}"]


def _swallowed_signal() -> None:
    """A SIGTERM whose exception is lost, as numba's dispatcher loses it (SystemError)."""
    try:
        signal.raise_signal(signal.SIGTERM)
    except BaseException as exc:  # noqa: BLE001 - what numba's dispatcher does with it
        raise SystemError("CPUDispatcher(<function f>) returned a result with an exception set") from exc


@pytest.mark.parametrize("where", ["warm-up", "after the last record", "between the write and the count"])
def test_an_interrupt_anywhere_ends_the_run_with_its_line(scans: tuple[Path, np.ndarray], tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture[str], where: str) -> None:
    """An interrupt turned into an error in the kernels' warm-up (a traceback before), one lost
    after the last record (the run completed), and one that comes while a record is written and
    counted (it was raised there: the record written, not counted, and the partial file, which
    held it, deleted as empty): each ends the run with the one line, and what is written is
    what is counted."""
    import registration.cli_batch as cb

    d, _ = scans
    (tmp_path / "four.csv").write_text(f"{d / 'src.npy'},{d / 'tgt.npy'}\n" * 4)
    out = tmp_path / "r.jsonl"
    if where == "warm-up":
        monkeypatch.setattr(cb, "_warm_worker", _swallowed_signal)
        done = 0
    elif where == "after the last record":
        real_in_process = cb._in_process

        def in_process(*args: Any) -> None:
            real_in_process(*args)
            with contextlib.suppress(SystemError):
                _swallowed_signal()

        monkeypatch.setattr(cb, "_in_process", in_process)
        done = 4
    else:
        real_add = cb._Tally.add

        def add(self: Any, record: dict[str, Any]) -> None:
            if self.total == 1:
                os.kill(os.getpid(), signal.SIGTERM)  # to the process: any thread may take it
                time.sleep(0.3)
            real_add(self, record)

        monkeypatch.setattr(cb._Tally, "add", add)
        done = 2
    assert main(["batch", str(tmp_path / "four.csv"), "--out", str(out)]) == 128 + signal.SIGTERM
    assert not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    if done == 0:
        assert not _partials(tmp_path)
        assert err == [f"scanreg: interrupted (SIGTERM) after 0 of 4 pairs: {out} left as it was; no pair had finished"]
        return
    [partial] = _partials(tmp_path)
    assert len(partial.read_text().splitlines()) == done
    assert err == [f"scanreg: interrupted (SIGTERM) after {done} of 4 pairs: {out} left as it was; "
                   f"the results so far are in {partial}"]


def test_an_interrupted_batch_stops_retrying_busy_pairs(tmp_path: Path) -> None:
    """A pair refused busy is sent again after a pause until its timeout (120 s by default);
    once the batch is interrupted the retries stop, so the interrupt is not held up by them."""
    import threading
    import time

    from registration.cli_batch import BatchPair, align_remote
    from registration.io import write_points
    from service.errors import BusyError

    class Busy:
        calls = 0

        def register(self, *args: Any, **kwargs: Any) -> Any:
            Busy.calls += 1
            raise BusyError("every worker is busy")

    pts = np.random.default_rng(0).random((50, 3))
    write_points(tmp_path / "s.npy", pts)
    pair = BatchPair(0, "p", tmp_path / "s.npy", tmp_path / "s.npy", None)
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    t0 = time.monotonic()
    record = align_remote(Busy(), pair, None, 120.0, stop)
    assert time.monotonic() - t0 < 5.0 and record["status"] == "failed" and Busy.calls >= 1, record


def test_the_umask_is_read_without_being_changed(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A new results file gets the mode a file opened for writing would (0o666 less the umask),
    and the umask is read from /proc/self/status: setting it to read it changes it, for a
    moment, for every thread of the process."""
    import registration.cli_batch as cb

    if not Path("/proc/self/status").is_file():
        pytest.skip("no /proc/self/status here: the umask is read by setting it")
    old = os.umask(0o027)
    try:
        def refused(_: int) -> int:
            raise AssertionError("os.umask called")

        monkeypatch.setattr(cb.os, "umask", refused)
        assert cb._umask() == 0o027
        partial, sink = cb._open_partial(tmp_path / "r.jsonl", tmp_path / "r.jsonl")
        sink.close()
        assert partial.stat().st_mode & 0o777 == 0o640
    finally:
        monkeypatch.undo()
        os.umask(old)
