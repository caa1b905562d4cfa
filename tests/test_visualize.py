"""The rerun visualiser: recordings read back, a live viewer process, and the do-nothing default."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from registration import InvalidInputError, RegistrationConfig, register, synthetic
from registration.visualize import RerunVisualizer, Visualizer, check_viewer_url, rerun_visualizer

RERUN = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))


def _pair(seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    scene = synthetic.ground_scene(40_000, seed=seed).data
    rng = np.random.default_rng(seed)
    src = scene[rng.random(len(scene)) < 0.5]
    tgt = scene[rng.random(len(scene)) < 0.5]
    d = np.eye(4)
    d[:3, :3] = synthetic.random_rotation(rng)
    d[:3, 3] = [5.0, -3.0, 1.0]
    return src @ d[:3, :3].T + d[:3, 3], tgt


def read_recording(path: Path) -> dict[str, list[dict[str, Any]]]:
    """entity path -> one dict per chunk: its columns, rows, timelines and first-row sizes."""
    import rerun.chunk as rc

    out: dict[str, list[dict[str, Any]]] = defaultdict(list)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a streamed file has no footer: "legacy format" warning
        reader = rc.RrdReader(str(path))
        for chunk in reader.stream():
            batch = chunk.to_record_batch()
            cols = {n: batch.column(n) for n in batch.schema.names if not n.startswith("rerun.controls")}
            sizes = {}
            for name in ("Points3D:positions", "LineStrips3D:strips"):
                if name in cols:
                    sizes[name] = len(cols[name][0])
            out[chunk.entity_path].append({"columns": set(cols), "rows": batch.num_rows,
                                           "timelines": set(chunk.timeline_names), "sizes": sizes,
                                           "data": cols})
    return out


def _column(rec: dict[str, list[dict[str, Any]]], entity: str, column: str) -> list[Any]:
    values: list[Any] = []
    for chunk in rec[entity]:
        if column in chunk["data"]:
            values.extend(chunk["data"][column].to_pylist())
    return values


def test_recording_holds_every_stage(tmp_path: Path) -> None:
    src, tgt = _pair()
    path = tmp_path / "run.rrd"
    vis = rerun_visualizer(save=path, max_points=5_000, max_lines=300)
    res = register(src, tgt, RegistrationConfig(voxel_size=0.5), visualizer=vis)
    vis.close()
    assert res.success
    rec = read_recording(path)

    for entity in ("/world/target/raw", "/world/source/raw", "/world/target/down", "/world/source/down",
                   "/world/source/global", "/world/source/final", "/world/keypoints/source",
                   "/world/keypoints/target"):
        assert entity in rec, entity
        assert any("Points3D:positions" in c["columns"] for c in rec[entity]), entity
    # the raw scans are capped at max_points; the downsampled ones are smaller than the cap here
    assert rec["/world/target/raw"][0]["sizes"]["Points3D:positions"] == 5_000
    assert rec["/world/source/raw"][0]["sizes"]["Points3D:positions"] == 5_000
    attempt = res.diagnostics["attempts"][-1]
    assert rec["/world/source/down"][-1]["sizes"]["Points3D:positions"] == min(attempt["points"]["source"], 5_000)
    # correspondences: inliers and outliers together are all of them, each capped at max_lines
    n_in = rec["/world/correspondences/inliers"][-1]["sizes"]["LineStrips3D:strips"]
    n_out = rec["/world/correspondences/outliers"][-1]["sizes"]["LineStrips3D:strips"]
    assert 0 < n_in <= 300 and n_out <= 300
    assert n_in + n_out <= res.num_correspondences
    if n_in < 300 and n_out < 300:
        assert n_in + n_out == res.num_correspondences
    for entity in ("/world/transforms/global", "/world/transforms/final"):
        cols = set().union(*(c["columns"] for c in rec[entity]))
        assert {"Transform3D:mat3x3", "Transform3D:translation", "TransformAxes3D:axis_length"} <= cols
    final = np.asarray(_column(rec, "/world/transforms/final", "Transform3D:translation")[-1]).ravel()
    np.testing.assert_allclose(final, np.asarray(res.transformation)[:3, 3], rtol=0, atol=1e-5)

    # scalars on their timelines: ICP per iteration, RANSAC per new best, time per stage
    fitness = _column(rec, "/metrics/icp/fitness", "Scalars:scalars")
    assert len(fitness) == sum(res.diagnostics["icp"]["iterations"]) >= 2
    assert all("icp_iteration" in c["timelines"] for c in rec["/metrics/icp/fitness"])
    assert all("ransac_iteration" in c["timelines"] for c in rec["/metrics/ransac/inliers"])
    assert len(_column(rec, "/metrics/ransac/inliers", "Scalars:scalars")) >= 1
    for stage in res.timings:
        assert f"/metrics/time/{stage}" in rec, stage
    assert all("stage" in c["timelines"] for c in rec["/world/source/final"])
    # the result and the configuration as text, and as values
    text = _column(rec, "/result", "TextDocument:text")[-1][0]
    assert "trusted" in text and f"{res.fitness}" in text
    assert _column(rec, "/result", "success")[-1] == [True]
    config = _column(rec, "/config", "TextDocument:text")[-1][0]
    assert '"voxel_size": 0.5' in config


def test_visualised_run_gives_the_same_result() -> None:
    """The do-nothing default changes nothing; the rerun visualiser steps ICP one iteration at
    a time, which takes the same steps."""
    src, tgt = _pair(2)
    cfg = RegistrationConfig(voxel_size=0.5)
    plain = register(src, tgt, cfg)
    quiet = register(src, tgt, cfg, visualizer=Visualizer())
    # (open3d's multi-threaded ICP sums in varying order: equal to rounding)
    np.testing.assert_allclose(plain.transformation, quiet.transformation, rtol=0, atol=1e-9)

    class Recorder(Visualizer):
        def __init__(self) -> None:
            self.steps: list[tuple[int, float, float]] = []

        def refinement(self):  # type: ignore[no-untyped-def]
            return lambda i, t, fit, rmse: self.steps.append((i, fit, rmse))

    rec = Recorder()
    stepped = register(src, tgt, cfg, visualizer=rec)
    np.testing.assert_allclose(stepped.transformation, plain.transformation, rtol=0, atol=1e-6)
    assert len(rec.steps) == sum(stepped.diagnostics["icp"]["iterations"])
    assert rec.steps[-1][1] > 0.5


def test_sink_arguments_are_checked(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="exactly one rerun sink"):
        rerun_visualizer()
    with pytest.raises(InvalidInputError, match="exactly one rerun sink"):
        rerun_visualizer(save=tmp_path / "a.rrd", connect="rerun+http://127.0.0.1:1/proxy")
    with pytest.raises(InvalidInputError, match="folder .*missing.* does not exist"):
        rerun_visualizer(save=tmp_path / "missing" / "a.rrd")
    with pytest.raises(InvalidInputError, match="rerun URL must look like"):
        rerun_visualizer(connect="http://example.com:9876")
    port = _free_port()  # nothing listens there: refused once 5 s of retries end, not into the recording
    with pytest.raises(InvalidInputError, match=f"rerun URL rerun\\+http://127.0.0.1:{port}/proxy: no rerun viewer"):
        rerun_visualizer(connect=f"rerun+http://127.0.0.1:{port}/proxy")
    import rerun as rr

    with pytest.raises(InvalidInputError, match="max_points and max_lines must be >= 1, got 0 and 5"):
        RerunVisualizer(rr.RecordingStream("t"), max_points=0, max_lines=5)


def _free_port() -> int:
    from .test_service_support import free_port  # (below the ephemeral range: see there)

    return free_port()


@pytest.mark.skipif(not Path(RERUN).exists(), reason="the rerun binary is not installed")
def test_a_viewer_still_starting_is_waited_for(tmp_path: Path) -> None:
    """Checked the moment a real viewer is launched (as a script that starts one, then logs,
    does): the refused connections are tried again until it answers."""
    port = _free_port()
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    with pytest.raises(InvalidInputError, match="no rerun viewer answers there"):
        check_viewer_url(url)  # nothing there yet, and no wait asked
    server = subprocess.Popen([RERUN, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)
    try:
        check_viewer_url(url, wait=30.0)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=30)


@pytest.mark.skipif(not Path(RERUN).exists(), reason="the rerun binary is not installed")
def test_streams_to_a_live_viewer_server(tmp_path: Path) -> None:
    """A real ``rerun --serve-grpc`` on loopback receives the recording; ``rerun download``
    fetches what it holds back into a file."""
    port = _free_port()
    server_log = (tmp_path / "server.log").open("wb")
    # a process group of its own: the venv's `rerun` is a Python wrapper that runs the real
    # binary as its child, which outlived a SIGTERM to the wrapper alone
    server = subprocess.Popen([RERUN, "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port)],
                              stdin=subprocess.DEVNULL, stdout=server_log, stderr=subprocess.STDOUT,
                              start_new_session=True)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.1)
        else:
            pytest.fail(f"rerun did not listen on 127.0.0.1:{port}")
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        check_viewer_url(url)  # a real viewer passes the check the CLI makes before any work
        # the logging side in its own process, as a robot or `scanreg align` would be: the
        # server ends the stream it hands to `rerun download` once its logger has gone
        src, tgt = _pair(3)
        np.save(tmp_path / "s.npy", src)
        np.save(tmp_path / "t.npy", tgt)
        script = (
            "import sys, json, numpy as np\n"
            "from registration import register, RegistrationConfig\n"
            "from registration.visualize import rerun_visualizer\n"
            "vis = rerun_visualizer(connect=sys.argv[1], max_points=2000)\n"
            "res = register(np.load(sys.argv[2]), np.load(sys.argv[3]), RegistrationConfig(voxel_size=0.5),"
            " visualizer=vis)\n"
            "vis.close()\n"
            "print(json.dumps(res.success))\n"
        )
        logger = subprocess.run([sys.executable, "-c", script, url, str(tmp_path / "s.npy"), str(tmp_path / "t.npy")],
                                stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=120)
        assert logger.returncode == 0, logger.stderr
        success = logger.stdout.strip() == "true"
        # `rerun download` from a proxy streams until stopped: stop it once the file stops growing
        dest = tmp_path / "downloaded"
        dest.mkdir()
        down = subprocess.Popen([RERUN, "download", url, "-o", str(dest)], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        try:
            size, stable_since, deadline = -1, time.monotonic(), time.monotonic() + 60
            while time.monotonic() < deadline:
                files = list(dest.glob("*.rrd"))
                now = files[0].stat().st_size if files else -1
                if now != size:
                    size, stable_since = now, time.monotonic()
                elif size > 0 and time.monotonic() - stable_since > 2.0:
                    break
                time.sleep(0.2)
        finally:
            _end_group(down)
        files = list(dest.glob("*.rrd"))
        assert len(files) == 1 and files[0].stat().st_size > 0
        rec = read_recording(files[0])
        assert rec["/world/target/raw"][0]["sizes"]["Points3D:positions"] == 2_000
        assert "/world/transforms/final" in rec and "/result" in rec
        assert _column(rec, "/result", "success")[-1] == [success]
    finally:
        _end_group(server)
        server_log.close()
    assert not _alive_with(f"--port {port}"), "the rerun server outlived the test"


@pytest.mark.parametrize("answer", [None, b"", b"HTTP/1.0 400 Bad request\r\n\r\n"], ids=["silent", "closes", "http1"])
def test_a_listener_that_is_not_a_viewer_is_refused(answer: bytes | None) -> None:
    """A port that accepts and stays silent, or answers as an HTTP/1 server, is not a viewer:
    rerun's disconnect waited on such a one for ever. The check names what it answered."""
    import threading

    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        port = srv.getsockname()[1]
        done = threading.Event()

        def serve() -> None:
            conn, _ = srv.accept()
            with conn:
                conn.recv(64)
                if answer == b"":
                    return  # closed at once
                if answer is not None:
                    conn.sendall(answer)
                done.wait(5)

        th = threading.Thread(target=serve, daemon=True)
        th.start()
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        said = {None: "nothing", b"": "nothing, then closed the connection"}.get(answer) or re.escape(repr(answer[:9]))
        try:
            with pytest.raises(InvalidInputError, match=rf"not a rerun viewer \(it answered an HTTP/2 greeting with "
                                                        rf"{said} within 0.5 s\)$"):
                check_viewer_url(url, timeout=0.5)
            # a TLS URL: the handshake first, which a listener that only accepts never answers
            refused = r"not a rerun viewer \(no TLS handshake within 0.5 s: no answer\)$"
            with pytest.raises(InvalidInputError, match=refused):
                check_viewer_url(f"rerun+https://127.0.0.1:{port}/proxy", timeout=0.5)
        finally:
            done.set()
            th.join(5)
        assert not th.is_alive()


@pytest.fixture(scope="module")
def self_signed(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(certificate, key) of a self-signed certificate made by ``openssl``."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed: no certificate to test TLS with")
    d = tmp_path_factory.mktemp("tls")
    subprocess.run(["openssl", "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-keyout", str(d / "key.pem"), "-out", str(d / "cert.pem"), "-days", "2",
                    "-subj", "/CN=viewer"], check=True, capture_output=True, timeout=30)
    return d / "cert.pem", d / "key.pem"


# a SETTINGS frame, empty: what a viewer's gRPC server answers the greeting with
_SETTINGS = b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


@pytest.mark.parametrize("server", ["viewer over TLS", "silent over TLS", "viewer without TLS"])
def test_a_tls_url_is_asked_for_the_greeting_after_the_handshake(self_signed: tuple[Path, Path],
                                                                 server: str) -> None:
    """``rerun+https://`` and ``rerun://``: a TLS handshake (any certificate: rerun checks it
    itself), then the HTTP/2 greeting as over plain TCP. A server that shakes hands and answers
    the greeting passes; one that shakes hands and says nothing, or does not speak TLS, is
    refused, with why."""
    import ssl
    import threading

    from registration.visualize import _H2_PREFACE

    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(*self_signed)
    ctx.set_alpn_protocols(["h2"])
    greeted: list[bytes] = []
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        port = srv.getsockname()[1]

        def serve() -> None:
            for _ in range(2):  # the two URL forms
                raw, _ = srv.accept()
                raw.settimeout(5.0)
                plain = server == "viewer without TLS"
                with raw if plain else ctx.wrap_socket(raw, server_side=True) as conn:
                    got = b""
                    with contextlib.suppress(OSError):
                        while len(got) < len(_H2_PREFACE) and (more := conn.recv(128)):
                            got += more
                    greeted.append(got)
                    with contextlib.suppress(OSError):
                        if server != "silent over TLS":
                            conn.sendall(_SETTINGS)
                        while conn.recv(128):  # until the check closes its end
                            pass

        th = threading.Thread(target=serve, daemon=True)
        th.start()
        try:
            for url in (f"rerun+https://127.0.0.1:{port}/proxy", f"rerun://127.0.0.1:{port}/proxy"):
                if server == "viewer over TLS":
                    check_viewer_url(url, timeout=1.0)
                    continue
                why = ("it answered an HTTP/2 greeting with nothing within 1 s" if server == "silent over TLS"
                       else "no TLS handshake within 1 s: [A-Z_]+")  # (OpenSSL's: WRONG_VERSION_NUMBER)
                refused = (rf"^connect {re.escape(url)}: something listens there but is not a rerun viewer "
                           rf"\({why}\)$")
                with pytest.raises(InvalidInputError, match=refused):
                    check_viewer_url(url, timeout=1.0)
        finally:
            th.join(10)
    assert not th.is_alive()
    if server != "viewer without TLS":  # the greeting came through the handshake, whole
        assert greeted == [_H2_PREFACE] * 2, greeted


def _end_group(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM to ``proc``'s process group (it leads one), SIGKILL after 10 s."""
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=wait)
            break
        except subprocess.TimeoutExpired:
            continue
    deadline = time.monotonic() + 5.0  # the group's other members (the wrapper's child) end too
    while time.monotonic() < deadline:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)


def _alive_with(fragment: str) -> list[int]:
    """Pids of living processes whose command line contains ``fragment``."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if fragment in cmd and "pytest" not in cmd:
                found.append(int(d.name))
    return found


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", "from registration.cli import run; run()", *args],
                          capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)


def test_align_and_fit_commands_record(tmp_path: Path) -> None:
    src, tgt = _pair(4)
    np.save(tmp_path / "s.npy", src)
    np.save(tmp_path / "t.npy", tgt)
    out = _cli("align", str(tmp_path / "s.npy"), str(tmp_path / "t.npy"), "--voxel-size", "0.5",
               "--rerun", str(tmp_path / "align.rrd"))
    assert out.returncode == 0, out.stderr
    rec = read_recording(tmp_path / "align.rrd")
    assert {"/world/source/final", "/world/correspondences/inliers", "/metrics/icp/fitness", "/result"} <= set(rec)

    out = _cli("fit", "plane", str(tmp_path / "t.npy"), "--threshold", "0.1", "--seed", "0",
               "--rerun", str(tmp_path / "fit.rrd"))
    assert out.returncode == 0, out.stderr
    rec = read_recording(tmp_path / "fit.rrd")
    n_in = rec["/world/fit/inliers"][0]["sizes"]["Points3D:positions"]
    n_out = rec["/world/fit/outliers"][0]["sizes"]["Points3D:positions"]
    assert n_in + n_out == tgt.shape[0]
    again = _cli("fit", "plane", str(tmp_path / "t.npy"), "--threshold", "0.1", "--seed", "0", "--json")
    assert n_in == json.loads(again.stdout)["num_inliers"]  # the same seeded fit
    assert "/world/fit/model" in rec and "/world/fit/normal" in rec
    assert "plane fit" in _column(rec, "/result", "TextDocument:text")[-1][0]


def test_rerun_options_are_checked_on_the_command_line(tmp_path: Path) -> None:
    np.save(tmp_path / "s.npy", np.random.default_rng(0).random((200, 3)))
    out = _cli("align", str(tmp_path / "s.npy"), str(tmp_path / "s.npy"), "--rerun", str(tmp_path / "a.rrd"),
               "--rerun-connect", "rerun+http://127.0.0.1:9/proxy")
    assert out.returncode == 2 and "give one of --rerun FILE and --rerun-connect URL" in out.stderr
    out = _cli("align", str(tmp_path / "s.npy"), str(tmp_path / "s.npy"), "--rerun",
               str(tmp_path / "missing" / "a.rrd"))
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "does not exist" in out.stderr
