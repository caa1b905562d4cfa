"""The command line as users run it: a real subprocess, exit codes, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from registration import synthetic

SCANREG = [sys.executable, "-c", "from registration.cli import run; run()"]


def scanreg(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*SCANREG, *args], capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def plane_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, synthetic.Synthetic]:
    s = synthetic.plane_points(5000, 0.6, 0.01, seed=40)
    p = tmp_path_factory.mktemp("cli") / "plane.npy"
    np.save(p, s.data)
    return p, s


def test_fit_plane_json(plane_file: tuple[Path, synthetic.Synthetic]) -> None:
    path, s = plane_file
    out = scanreg("fit", "plane", str(path), "--threshold", "0.04", "--json", "--seed", "1")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    n = np.asarray(doc["model"][:3])
    assert abs(abs(n @ s.model[:3]) - 1) < 1e-4
    assert doc["num_inliers"] == pytest.approx(2000, abs=40)
    assert doc["num_points"] == 5000 and doc["stop_reason"] == "confidence"


def test_fit_line_and_sphere_human_output(tmp_path: Path) -> None:
    s = synthetic.sphere_points(2000, 0.3, 0.01, seed=41)
    np.savetxt(tmp_path / "ball.xyz", s.data)
    out = scanreg("fit", "sphere", str(tmp_path / "ball.xyz"), "--threshold", "0.04")
    assert out.returncode == 0, out.stderr
    radius = float(out.stdout.split("radius ")[1].split()[0])
    assert radius == pytest.approx(3.0, abs=0.01)
    line = synthetic.line_points(1000, 0.3, 0.01, seed=42)
    np.save(tmp_path / "line.npy", line.data)
    out = scanreg("fit", "line", str(tmp_path / "line.npy"), "--method", "lmeds", "--json")
    assert out.returncode == 0, out.stderr
    direction = np.asarray(json.loads(out.stdout)["model"][1])
    assert abs(abs(direction @ line.model[1]) - 1) < 1e-4


@pytest.mark.parametrize(
    ("args", "pattern"),
    [
        (["fit", "plane", "/nonexistent/x.ply", "--threshold", "0.1"], "no such file"),
        (["fit", "plane", "PLANE", "--threshold", "-1"], "threshold must be positive and finite, got -1.0"),
        (["fit", "plane", "PLANE"], "--threshold is required"),
        (["fit", "cube", "PLANE", "--threshold", "0.1"], "cube"),
        (["fit", "plane", "PLANE", "--threshold", "abc"], "'--threshold'"),
        (["fit", "plane", "PLANE", "--threshold", "0.1", "--confidence", "2"], "confidence"),
        (["fit", "plane", "PLANE", "--threshold", "0.1", "--bogus"], "bogus"),
        (["frobnicate"], "frobnicate"),
    ],
)
def test_bad_usage_is_one_line_exit_2(plane_file: tuple[Path, synthetic.Synthetic], args: list[str], pattern: str) -> None:
    args = [str(plane_file[0]) if a == "PLANE" else a for a in args]
    out = scanreg(*args)
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert pattern in lines[0] and lines[0].startswith("scanreg: ")
    assert "Traceback" not in out.stderr


def test_bad_file_content(tmp_path: Path) -> None:
    (tmp_path / "x.pcd").write_bytes(b"\x00garbage")
    out = scanreg("fit", "plane", str(tmp_path / "x.pcd"), "--threshold", "0.1")
    assert out.returncode == 2 and "not a PCD file" in out.stderr and "Traceback" not in out.stderr


def test_degenerate_file(tmp_path: Path) -> None:
    np.save(tmp_path / "line.npy", np.linspace(0, 1, 30)[:, None] * np.ones(3))
    out = scanreg("fit", "plane", str(tmp_path / "line.npy"), "--threshold", "0.1")
    assert out.returncode == 2 and "collinear" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_help_lists_commands() -> None:
    out = scanreg("--help")
    assert out.returncode == 0 and "fit" in out.stdout and "demo" in out.stdout


def test_demo_runs(tmp_path: Path) -> None:
    """The embedded default: two simulated registrations, both trusted, and a recording."""
    out = scanreg("demo", "--rerun", str(tmp_path / "demo.rrd"))
    assert out.returncode == 0, out.stderr
    assert "street" in out.stdout and "room" in out.stdout and "ground plane" in out.stdout
    rows = [line for line in out.stdout.splitlines()
            if line.startswith("\u2502") and ("street" in line or "room," in line)]
    assert len(rows) == 2 and all(" yes " in line for line in rows), out.stdout
    assert (tmp_path / "demo.rrd").stat().st_size > 100_000


# ---------------------------------------------------------------------------------------------
# align: --out only for a trusted result; rerun sinks that cannot be used


@pytest.fixture(scope="module")
def align_scans(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """A source and a target of known ``T_target_source`` and a noise cloud; the truth."""
    from .test_service_support import synthetic_pair

    d = tmp_path_factory.mktemp("align")
    src, tgt, t_true = synthetic_pair(3, 20_000)
    np.save(d / "src.npy", src)
    np.save(d / "tgt.npy", tgt)
    np.save(d / "noise.npy", np.random.default_rng(0).normal(size=(400, 3)))
    return d, t_true


def _one_error_line(out: subprocess.CompletedProcess[str], says: str) -> None:
    assert out.returncode == 2, (out.stdout, out.stderr)
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("scanreg: error: ") and says in lines[0], out.stderr
    assert "Traceback" not in out.stderr


def test_align_out_is_written_only_for_a_trusted_result(align_scans: tuple[Path, np.ndarray],
                                                        tmp_path: Path) -> None:
    from .conftest import assert_pose_close

    d, t_true = align_scans
    keep = tmp_path / "keep.txt"
    keep.write_text("what the user had\n")
    out = scanreg("align", str(d / "noise.npy"), str(d / "tgt.npy"), "--out", str(keep), "--json")
    assert out.returncode == 3, out.stderr
    doc = json.loads(out.stdout)
    assert doc["success"] is False and np.asarray(doc["transformation"]).shape == (4, 4)  # --json still has it
    assert keep.read_text() == "what the user had\n"
    new = tmp_path / "new.txt"
    assert scanreg("align", str(d / "noise.npy"), str(d / "tgt.npy"), "--out", str(new)).returncode == 3
    assert not new.exists()
    out = scanreg("align", str(d / "src.npy"), str(d / "tgt.npy"), "--out", str(keep))
    assert out.returncode == 0, out.stderr
    assert_pose_close(np.loadtxt(keep), t_true, 1.0, 0.1)


def test_align_out_refuses_a_folder_and_the_scans(align_scans: tuple[Path, np.ndarray], tmp_path: Path) -> None:
    d, _ = align_scans
    _one_error_line(scanreg("align", str(d / "src.npy"), str(d / "tgt.npy"), "--out", str(tmp_path)),
                    f"--out {tmp_path} is a folder")
    before = (d / "tgt.npy").read_bytes()
    _one_error_line(scanreg("align", str(d / "src.npy"), str(d / "tgt.npy"), "--out", str(d / "tgt.npy")),
                    f"--out {d / 'tgt.npy'} is the target scan ({d / 'tgt.npy'}): writing the 4x4 result would destroy it")
    assert (d / "tgt.npy").read_bytes() == before
    missing = tmp_path / "nowhere" / "t.txt"  # refused before the registration, not after it
    _one_error_line(scanreg("align", str(d / "src.npy"), str(d / "tgt.npy"), "--out", str(missing)),
                    f"--out {missing}: folder {missing.parent} does not exist")


def _closed_port() -> int:
    from .test_service_support import free_port  # (below the ephemeral range: see there)

    return free_port()


def test_align_rerun_sinks_that_cannot_be_used_are_one_line(align_scans: tuple[Path, np.ndarray],
                                                             tmp_path: Path) -> None:
    d, _ = align_scans
    pair = (str(d / "src.npy"), str(d / "tgt.npy"))
    _one_error_line(scanreg("align", *pair, "--rerun", str(tmp_path)), f"--rerun {tmp_path} is a folder")
    _one_error_line(scanreg("align", *pair, "--rerun", str(tmp_path / "no" / "x.rrd")), "does not exist")
    url = f"rerun+http://127.0.0.1:{_closed_port()}/proxy"
    _one_error_line(scanreg("align", *pair, "--rerun-connect", url), f"--rerun-connect {url}: no rerun viewer")
    _one_error_line(scanreg("align", *pair, "--rerun-connect", "rerun+http://[::1/proxy"), "not a URL")
    import socket

    with socket.socket() as silent:  # accepts (the backlog does) and says nothing: rerun hung on it
        silent.bind(("127.0.0.1", 0))
        silent.listen()
        url = f"rerun+http://127.0.0.1:{silent.getsockname()[1]}/proxy"
        _one_error_line(scanreg("align", *pair, "--rerun-connect", url),
                        f"--rerun-connect {url}: something listens there but is not a rerun viewer")


class _FailingRecording:
    """Stands in for rerun's visualiser: its creation or its close fails as rerun's do."""

    def __init__(self, fail_on: str) -> None:
        if fail_on == "create":
            raise RuntimeError("Failed to create file: Is a directory (os error 21), path: x.rrd")

    def model_fit(self, *args: object) -> None:
        pass

    def close(self) -> None:
        raise RuntimeError("gRPC has been unable to connect for 7s, uri: rerun+http://127.0.0.1:1/proxy")


@pytest.mark.parametrize("fail_on", ["create", "close"])
def test_rerun_failures_of_its_own_are_one_line(plane_file: tuple[Path, synthetic.Synthetic], tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
                                                fail_on: str) -> None:
    """What the checks up front cannot see (a viewer that goes away, a file rerun cannot make)."""
    import socket

    from registration import visualize
    from registration.cli import main

    monkeypatch.setattr(visualize, "rerun_visualizer", lambda **_: _FailingRecording(fail_on))
    args = ["fit", "plane", str(plane_file[0]), "--threshold", "0.04"]
    if fail_on == "create":
        args += ["--rerun", str(tmp_path / "x.rrd")]
        assert main(args) == 2
    else:
        import threading

        with socket.socket() as viewer:  # answers as a gRPC server does: the check up front passes
            viewer.bind(("127.0.0.1", 0))
            viewer.listen()
            url = f"rerun+http://127.0.0.1:{viewer.getsockname()[1]}/proxy"

            def settings() -> None:
                conn, _ = viewer.accept()
                with conn:
                    conn.recv(64)
                    conn.sendall(b"\x00\x00\x00\x04\x00\x00\x00\x00\x00")  # an empty SETTINGS frame

            th = threading.Thread(target=settings, daemon=True)
            th.start()
            assert main([*args, "--rerun-connect", url]) == 2
            th.join(5)
    err = capsys.readouterr().err.strip().splitlines()
    sink = f"--rerun {tmp_path / 'x.rrd'}" if fail_on == "create" else f"--rerun-connect {url}"
    assert len(err) == 1 and err[0].startswith(f"scanreg: error: {sink}: "), err
    assert ("Failed to create file" if fail_on == "create" else "unable to connect") in err[0]


# ---------------------------------------------------------------------------------------------
# datasets fetch: options checked before any download, the error line alone


@pytest.mark.parametrize(("args", "says"), [
    (["--timeout", "nan"], "--timeout must be positive and finite, got nan"),
    (["--timeout", "inf"], "--timeout must be positive and finite, got inf"),
    (["--mirror", "notaurl"], "--mirror 'notaurl' must be an http://, https:// or file:// URL"),
    (["--mirror", "http://[::1"], "--mirror 'http://[::1' is not a URL (Invalid IPv6 URL)"),
    (["--mirror", "http://host:port/m"], "is not a URL"),
])
def test_fetch_bad_options_are_one_line(tmp_path: Path, args: list[str], says: str) -> None:
    mirror = ["--mirror", f"http://127.0.0.1:{_closed_port()}/m"] if "--mirror" not in args else []
    _one_error_line(scanreg("datasets", "fetch", "stanford", "--root", str(tmp_path), *mirror, *args), says)
    assert not any(tmp_path.iterdir())


def test_fetch_bad_mirror_from_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SCANREG_MIRROR", "notaurl")
    _one_error_line(scanreg("datasets", "fetch", "stanford", "--root", str(tmp_path)), "$SCANREG_MIRROR 'notaurl'")


def test_fetch_failure_prints_the_error_line_alone(tmp_path: Path) -> None:
    """The progress bar is running when the download fails: it goes, and the error line stays."""
    url = f"http://127.0.0.1:{_closed_port()}/m"
    out = scanreg("datasets", "fetch", "stanford", "--root", str(tmp_path), "--mirror", url, "--retries", "0")
    _one_error_line(out, f"{url}/stanford/")


def test_a_ctrl_c_that_compiled_code_turned_into_an_error_is_aborted(align_scans: tuple[Path, np.ndarray],
                                                                     monkeypatch: pytest.MonkeyPatch,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """numba's dispatcher turns a KeyboardInterrupt raised in it into SystemError ("returned a
    result with an exception set"): still "aborted" (130), one line, no traceback. Any other
    SystemError is a bug and is raised as one."""
    from registration import pipeline
    from registration.cli import main

    d, _ = align_scans

    def interrupted(*_: object, **__: object) -> None:
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("CPUDispatcher(<function f>) returned a result with an exception set") from exc

    monkeypatch.setattr(pipeline, "register", interrupted)
    assert main(["align", str(d / "src.npy"), str(d / "tgt.npy")]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["scanreg: aborted"]

    def bug(*_: object, **__: object) -> None:
        raise SystemError("a bug")

    monkeypatch.setattr(pipeline, "register", bug)
    with pytest.raises(SystemError, match="a bug"):
        main(["align", str(d / "src.npy"), str(d / "tgt.npy")])
