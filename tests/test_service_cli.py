"""``scanreg serve`` and ``scanreg call`` (run as ``python -m service``): a real service
process, the output and exit codes of ``scanreg align``, one-line errors, and SIGTERM."""

from __future__ import annotations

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

from registration import cli
from registration.cli_service import call, mount, serve
from service.client import RegistrationClient
from service.errors import ServiceError

from .conftest import assert_pose_close
from .test_service_support import end_process, endpoint, free_port, synthetic_pair

SERVICE = [sys.executable, "-m", "service"]
ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*SERVICE, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                          stdin=subprocess.DEVNULL, check=False)


def _wait_healthy(ep: str, prefix: str, proc: subprocess.Popen[str], timeout: float = 90.0) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"serve exited with {proc.returncode}: {proc.stderr.read() if proc.stderr else ''}")
        try:
            with RegistrationClient(ep, prefix, timeout=2.0) as c:
                c.health(timeout=1.0)
                return
        except ServiceError:
            time.sleep(0.3)
    raise AssertionError(f"no healthy service at {ep} after {timeout} s")


def _serve(tmp: Path, prefix: str, *extra: str) -> tuple[subprocess.Popen[str], str, Path]:
    port = free_port()
    ep = endpoint(port)
    log = tmp / f"serve-{prefix}.log"
    proc = subprocess.Popen([*SERVICE, "serve", "--listen", ep, "--workers", "1", "--prefix", prefix, *extra],
                            stdout=subprocess.DEVNULL, stderr=log.open("w"), text=True, cwd=ROOT,
                            stdin=subprocess.DEVNULL, env={**os.environ, "SCANREG_QUEUE_SIZE": "4"})
    return proc, ep, log



@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, Path]]:
    tmp = tmp_path_factory.mktemp("serve")
    proc, ep, log = _serve(tmp, "clitest")
    try:
        _wait_healthy(ep, "clitest", proc)
        yield ep, log
    finally:
        end_process(proc)


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("pair")
    src, tgt, _ = synthetic_pair()
    rng = np.random.default_rng(2)
    files = {"source": tmp / "source.npy", "target": tmp / "target.npy", "noise_a": tmp / "noise_a.npy",
             "noise_b": tmp / "noise_b.npy"}
    np.save(files["source"], src)
    np.save(files["target"], tgt)
    # a 10 m and a 100 m box of random points: nothing to align. (Two samples of one box are the
    # same cube: registered, up to its symmetries, once their voxel size stopped collapsing.)
    np.save(files["noise_a"], rng.uniform(0, 10, (3000, 3)))
    np.save(files["noise_b"], rng.uniform(100, 200, (3000, 3)))
    return files


@pytest.fixture(scope="module")
def scanreg_main() -> Any:
    """registration.cli.main with serve and call mounted (unless the app has them already)."""
    mount(cli.app)
    assert {c.callback for c in cli.app.registered_commands} >= {serve, call}
    return cli.main


def test_call_json_exit_0_is_align_output(server: tuple[str, Path], pair_files: dict[str, Path],
                                          scanreg_main: Any, capsys: pytest.CaptureFixture[str]) -> None:
    ep, log = server
    out = _run("call", str(pair_files["source"]), str(pair_files["target"]), "--connect", ep, "--prefix", "clitest",
               "--json", "--timeout", "60")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert scanreg_main(["align", str(pair_files["source"]), str(pair_files["target"]), "--json"]) == 0
    local = json.loads(capsys.readouterr().out)
    assert set(local) <= set(doc) and set(doc) - set(local) == {"service"}
    np.testing.assert_allclose(doc["transformation"], local["transformation"], atol=1e-9)
    assert doc["success"] is True and doc["fitness"] == pytest.approx(local["fitness"], abs=1e-9)
    assert set(doc["timings"]) == set(local["timings"]) and doc["service"]["round_trip"] > 0
    assert "align id=" in log.read_text()  # one line per request on the server's stderr


def test_call_human_output_init_and_out(server: tuple[str, Path], pair_files: dict[str, Path], scanreg_main: Any,
                                        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    ep, _ = server
    _, _, t_true = synthetic_pair()
    init = tmp_path / "init.txt"
    np.savetxt(init, t_true)
    out = tmp_path / "T.txt"
    rc = scanreg_main(["call", str(pair_files["source"]), str(pair_files["target"]), "--connect", ep, "--prefix",
                       "clitest", "--init", str(init), "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0 and "success" in text and "yes" in text and "round_trip" in text
    assert_pose_close(np.loadtxt(out), t_true, 1.0, 0.1)


def test_call_untrusted_exit_3(server: tuple[str, Path], pair_files: dict[str, Path], scanreg_main: Any,
                               capsys: pytest.CaptureFixture[str]) -> None:
    ep, _ = server
    rc = scanreg_main(["call", str(pair_files["noise_a"]), str(pair_files["noise_b"]), "--connect", ep,
                       "--prefix", "clitest", "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert rc == 3 and doc["success"] is False


def test_call_out_is_written_only_for_a_trusted_result(server: tuple[str, Path], pair_files: dict[str, Path],
                                                       scanreg_main: Any, tmp_path: Path) -> None:
    """As align: an untrusted matrix once replaced what --out held."""
    ep, _ = server
    keep = tmp_path / "keep.txt"
    keep.write_text("PRECIOUS\n")
    rc = scanreg_main(["call", str(pair_files["noise_a"]), str(pair_files["noise_b"]), "--connect", ep,
                       "--prefix", "clitest", "--out", str(keep)])
    assert rc == 3 and keep.read_text() == "PRECIOUS\n"


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (["SOURCE", "TARGET", "--connect", "DEAD"], "no scanreg service at tcp/127.0.0.1:"),
        (["SOURCE", "TARGET", "--prefix", "elsewhere"], "nothing answers elsewhere/align"),
        (["SOURCE", "TARGET", "--target-map", "m"], "give TARGET or --target-map"),
        (["SOURCE", "--target-map", "absent"], "service error unknown_map: map 'absent' is not in the cache"),
        (["/nonexistent.npy", "TARGET"], "no such file"),
        (["SOURCE", "TARGET", "--timeout", "0"], "--timeout must be positive"),
        (["SOURCE", "TARGET", "--voxel-size", "-1"], "voxel_size: input should be greater than 0"),
    ],
)
def test_call_errors_exit_2_in_one_line(server: tuple[str, Path], pair_files: dict[str, Path], scanreg_main: Any,
                                        capsys: pytest.CaptureFixture[str], args: list[str], pattern: str) -> None:
    ep, _ = server
    names = {"SOURCE": str(pair_files["source"]), "TARGET": str(pair_files["target"]),
             "DEAD": endpoint(free_port())}
    argv = ["call", *[names.get(a, a) for a in args]]
    if "--connect" not in argv:
        argv += ["--connect", ep]
    if "--prefix" not in argv:
        argv += ["--prefix", "clitest"]
    rc = scanreg_main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("scanreg: ") and pattern in err[0], err[0]


def test_call_no_service_subprocess_exit_2(pair_files: dict[str, Path]) -> None:
    out = _run("call", str(pair_files["source"]), str(pair_files["target"]), "--connect", endpoint(free_port()))
    lines = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(lines) == 1 and "Traceback" not in out.stderr
    assert lines[0].startswith("scanreg: error: no scanreg service at tcp/127.0.0.1:")


def test_serve_bad_configuration_exit_2(tmp_path: Path) -> None:
    out = _run("serve", "--workers", "0", "--listen", endpoint(free_port()))
    assert out.returncode == 2 and "workers: input should be greater than or equal to 1" in out.stderr
    assert "Traceback" not in out.stderr


def test_sigterm_answers_in_flight_then_exits_0(tmp_path: Path, pair_files: dict[str, Path]) -> None:
    src, tgt, t_true = synthetic_pair()
    proc, ep, log = _serve(tmp_path, "sigterm")
    try:
        _wait_healthy(ep, "sigterm", proc)
        with RegistrationClient(ep, "sigterm", timeout=30.0) as c:
            pending = c.session.get("sigterm/align", payload=_payload(src, tgt), timeout=30.0)
            deadline = time.monotonic() + 10.0
            while c.health()["in_flight"] == 0 and time.monotonic() < deadline:
                time.sleep(0.02)
            proc.send_signal(signal.SIGTERM)
            answers = [r for r in pending if r.ok is not None or r.err.payload.to_bytes() != b"Timeout"]
        assert len(answers) == 1 and answers[0].ok is not None
        doc = json.loads(answers[0].ok.payload.to_bytes())
        assert_pose_close(np.array(doc["transformation"]), t_true, 1.0, 0.1)
        assert proc.wait(30.0) == 0
        text = log.read_text()
        assert "SIGTERM: draining and stopping" in text and "stopped" in text
    finally:
        end_process(proc)


def _payload(src: np.ndarray, tgt: np.ndarray) -> bytes:
    from service.protocol import encode_align_request

    return encode_align_request(src, tgt, request_id="sigterm-1", deadline_ms=25_000)
