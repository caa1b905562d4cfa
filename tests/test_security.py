"""Security: the defaults expose nothing beyond loopback (the sockets of a running service and
its workers, read from ``/proc``; no scouting); zenoh TLS and user/password authentication set
up through ``scanreg serve`` with certificates made here by ``openssl``, and clients without the
credentials get nothing; the service declares nothing outside its prefix (zenoh's admin space
and liveliness); sizes bounded before allocation; no pickle, eval or file path taken from a
request; rerun nowhere in the service.

The size limits of the decoders themselves are tested in ``test_service_protocol``
(``test_limits_are_checked_before_decoding``) and against a running service in
``test_service_limits`` (``test_size_limits``).
"""

from __future__ import annotations

import ast
import json
import logging
import re
import secrets
import shutil
import struct
import subprocess
import sys
import time
import tracemalloc
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from registration import RegistrationConfig
from registration.errors import InvalidInputError
from service.client import RegistrationClient
from service.config import (
    AuthConfig,
    TlsConfig,
    load_service_config,
    open_session,
    security_entries,
    zenoh_config,
)
from service.errors import NoServiceError, ProtocolError
from service.protocol import Limits, decode_request, encode_align_request, encode_map_put, encode_reply
from service.server import SESSION_DEFAULTS
from service.worker import WorkerMaps, handle

from .test_reliability_load import Served, children, end_serve, inet_sockets, load_pair, report, start_serve, wait_ready
from .test_service_support import free_port, session, wait_for

ROOT = Path(__file__).resolve().parents[1]
SERVICE_DIR = ROOT / "service"
PREFIX = "sectest"
USER = "robot1"
SMALL = {"voxel_size": 1.0}


# ---------------------------------------------------------------------------------------------
# certificates and credentials, made here


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def _ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2", "-subj", f"/CN=scanreg test {name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)


def _leaf(d: Path, name: str, ca: str) -> None:
    (d / f"{name}.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
                                   "keyUsage=digitalSignature\nextendedKeyUsage=serverAuth,clientAuth\n")
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout",
             f"{name}.key", "-out", f"{name}.csr", "-subj", "/CN=localhost", cwd=d)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.cnf", cwd=d)


@pytest.fixture(scope="module")
def creds(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A CA, a server and a client certificate it signed (EC P-256, for 127.0.0.1 and
    localhost), a rogue CA with a server certificate of its own, and a user/password file."""
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command is not installed: no certificates to test TLS with")
    d = tmp_path_factory.mktemp("pki")
    _ca(d, "ca")
    _leaf(d, "server", "ca")
    _leaf(d, "client", "ca")
    _ca(d, "rogue")
    _leaf(d, "impostor", "rogue")
    password = secrets.token_urlsafe(16)
    (d / "users.txt").write_text(f"{USER}:{password}\nother:{secrets.token_urlsafe(16)}\n")
    (d / "password.txt").write_text(password + "\n")
    return {"dir": d, "password": password, **{k: d / f"{k}.pem" for k in ("ca", "server", "client", "rogue",
                                                                              "impostor")},
            **{f"{k}_key": d / f"{k}.key" for k in ("server", "client", "impostor")}}


def client_entries(creds: dict[str, Any], *, ca: str | None = "ca", user: str | None = USER,
                   password: str | None = None) -> dict[str, Any]:
    tls = TlsConfig(root_ca_certificate=creds[ca]) if ca else TlsConfig()
    auth = AuthConfig(user=user, password=password or creds["password"]) if user else AuthConfig()
    return security_entries(tls, auth)


# ---------------------------------------------------------------------------------------------
# the services


@pytest.fixture(scope="module")
def services(tmp_path_factory: pytest.TempPathFactory, creds: dict[str, Any]) -> Iterator[dict[str, Served]]:
    """``plain``: ``scanreg serve`` with its defaults but for the port and prefix (and zenoh's
    admin space on, to read its declarations); ``secure``: TLS on ``tls/127.0.0.1:PORT`` and a
    user/password dictionary. Started side by side."""
    tmp = tmp_path_factory.mktemp("security")
    plain = start_serve(tmp, PREFIX, env={"SCANREG_ZENOH": json.dumps({"adminspace/enabled": True})})
    tls_ep = f"tls/127.0.0.1:{free_port()}"
    secure = start_serve(tmp, "secure", "--tls-certificate", str(creds["server"]), "--tls-private-key",
                         str(creds["server_key"]), "--auth-dictionary", str(creds["dir"] / "users.txt"),
                         listen=tls_ep, client_zenoh=client_entries(creds))
    try:
        wait_ready(plain)
        wait_ready(secure)
        yield {"plain": plain, "secure": secure}
    finally:
        end_serve(plain)
        end_serve(secure)


def _assert_loopback_only(served: Served) -> list[dict[str, Any]]:
    found = []
    for pid in served.tree():
        for sock in inet_sockets(pid):
            found.append({**sock, "pid": pid})
    listening = [s for s in found if s["state"] == "LISTEN"]
    assert listening and all(s["pid"] == served.proc.pid for s in listening), found  # workers listen nowhere
    port = int(served.endpoint.rsplit(":", 1)[1])
    assert {s["local"] for s in listening} == {("127.0.0.1", port)}, listening
    assert not [s for s in found if s["state"] == "UDP"], found  # no scouting socket
    for s in found:  # connections only to and from this machine
        assert s["local"][0] == "127.0.0.1" and s["remote"][0] in ("127.0.0.1", "0.0.0.0"), s
    for pid in children(served.proc.pid):
        assert not inet_sockets(pid), (pid, inet_sockets(pid))
    return found


def test_defaults_expose_nothing_beyond_loopback(services: dict[str, Served],
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    cfg = load_service_config(env={})
    assert all(re.fullmatch(r"tcp/127\.0\.0\.1:\d+", ep) for ep in cfg.listen) and cfg.connect == ()
    doc = zenoh_config(cfg.mode, cfg.listen, cfg.connect, multicast=cfg.scouting.multicast,
                       gossip=cfg.scouting.gossip)
    assert doc["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    assert SESSION_DEFAULTS["transport/shared_memory/enabled"] is False
    assert security_entries(cfg.tls, cfg.auth, listen=cfg.listen) == {}
    with services["plain"].client() as c:  # some traffic, so that connections exist
        c.health()
        found = _assert_loopback_only(services["plain"])
    secure = _assert_loopback_only(services["secure"])
    report(capsys, f"sockets of the default service and its workers: "
                   f"{sorted({(s['state'], s['local']) for s in found if s['state'] == 'LISTEN'})} listening, "
                   f"{len(found)} in all, none on another address, no UDP; TLS service: "
                   f"{sorted({s['local'] for s in secure if s['state'] == 'LISTEN'})}")


def test_listening_beyond_loopback_without_client_authentication_is_warned(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="service.config"):
        zenoh_config("peer", ("tcp/127.0.0.1:7447",))
        assert not caplog.records
        zenoh_config("peer", ("tls/192.0.2.1:7447",), secured=True)
        assert not caplog.records
        zenoh_config("peer", ("tcp/0.0.0.0:7447",))
    assert "reachable beyond this machine without TLS or user/password authentication" in caplog.text


_ADMIN_KEY = r"@/[0-9a-f]+/(?:peer|router)/(subscriber|queryable|publisher|token|querier)/(.+)"


def _admin_declarations(served: Served) -> dict[str, list[str]]:
    """The keys the service's zenoh runtime declares, by kind, from its admin space."""
    out: dict[str, list[str]] = {}
    sess = session(connect=(served.endpoint,), mode="client")
    try:
        # asked again until it has answered with the service's queryables and token: a query
        # just after the session opens can come back empty or short (a fixed 0.3 s pause stood
        # for this)
        t_end = time.monotonic() + 10.0
        while not (out.get("queryable") and out.get("token")) and time.monotonic() < t_end:
            out = {}
            for r in sess.get("@/**", timeout=5.0):
                if r.ok is None:
                    continue
                m = re.fullmatch(_ADMIN_KEY, str(r.ok.key_expr))
                if m:
                    out.setdefault(m.group(1), []).append(m.group(2))
            time.sleep(0.05)
    finally:
        sess.close()
    return out


def test_the_service_declares_nothing_outside_its_prefix(services: dict[str, Served],
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    served = services["plain"]
    declared = _admin_declarations(served)
    assert declared.get("queryable") and declared.get("token"), declared  # the admin space answered
    keys = [k for ks in declared.values() for k in ks]
    assert all(k.startswith(f"{PREFIX}/") for k in keys), declared
    assert set(declared) <= {"queryable", "subscriber", "token"}, declared  # no publisher without --odometry
    sess = session(connect=(served.endpoint,), mode="client")
    tokens: list[str] = []
    try:
        def alive() -> bool:  # (just after the session opens, the answer can be empty)
            answers = sess.liveliness().get("**", timeout=3.0)
            tokens[:] = [str(r.ok.key_expr) for r in answers if r.ok is not None]
            return bool(tokens)

        wait_for(alive, 10.0)
    finally:
        sess.close()
    assert tokens and all(re.fullmatch(rf"{PREFIX}/alive/[0-9a-f]+-\d+", t) for t in tokens), tokens
    report(capsys, f"declarations of the service (admin space): {json.dumps(declared, sort_keys=True)}; "
                   f"liveliness tokens {tokens}")


# ---------------------------------------------------------------------------------------------
# TLS and user/password


def test_a_client_with_the_credentials_gets_a_result(services: dict[str, Served]) -> None:
    pair = load_pair()
    with services["secure"].client(timeout=30.0) as c:
        res = c.register(pair.source[::8], pair.target[::8], config=SMALL)
    assert res.success


@pytest.mark.parametrize(
    ("what", "endpoint_kind", "ca", "user", "password"),
    [
        ("no CA certificate", "tls", None, USER, None),
        ("a rogue CA", "tls", "rogue", USER, None),
        ("no user/password", "tls", "ca", None, None),
        ("a wrong password", "tls", "ca", USER, "not-the-password"),
        ("an unknown user", "tls", "ca", "intruder", None),
        ("plain TCP to the TLS port", "tcp", None, USER, None),
    ],
)
def test_a_client_without_the_credentials_gets_nothing(services: dict[str, Served], creds: dict[str, Any],
                                                       what: str, endpoint_kind: str, ca: str | None,
                                                       user: str | None, password: str | None) -> None:
    ep = services["secure"].endpoint.replace("tls/", f"{endpoint_kind}/")
    with pytest.raises(NoServiceError, match="cannot connect"):
        RegistrationClient(ep, "secure", zenoh=client_entries(creds, ca=ca, user=user, password=password))


def test_scanreg_call_takes_the_credentials(services: dict[str, Served], creds: dict[str, Any],
                                           tmp_path: Path) -> None:
    """``scanreg call`` against the TLS + password service: with the CA, user and password file
    it gets the registration (one JSON object); without the password, or without the CA, it
    exits 2 with one line on stderr."""
    from registration.io import write_points

    pair = load_pair()
    write_points(tmp_path / "s.npy", pair.source[::8])
    write_points(tmp_path / "t.npy", pair.target[::8])
    ep = services["secure"].endpoint
    base = [sys.executable, "-m", "service", "call", str(tmp_path / "s.npy"), str(tmp_path / "t.npy"),
            "--connect", ep, "--prefix", "secure", "--voxel-size", "1.0", "--timeout", "60", "--json"]
    good = [*base, "--tls-root-ca", str(creds["ca"]), "--auth-user", USER,
            "--auth-password-file", str(creds["dir"] / "password.txt")]

    def run(args: list[str]) -> subprocess.CompletedProcess[str]:
        return subprocess.run(args, capture_output=True, text=True, timeout=180, cwd=ROOT, stdin=subprocess.DEVNULL)

    out = run(good)
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["success"] is True and len(doc["transformation"]) == 4
    assert creds["password"] not in out.stdout + out.stderr
    for args, pattern in (([*base, "--tls-root-ca", str(creds["ca"])], "cannot connect"),  # no user/password
                          ([*base, "--auth-user", USER, "--auth-password-file", str(creds["dir"] / "password.txt")],
                           "needs tls.root_ca_certificate"),  # tls/ endpoint, no CA
                          ([*base, "--tls-root-ca", str(creds["ca"]), "--auth-user", USER],
                           "user and password")):  # a user without a password
        bad = run(args)
        lines = bad.stderr.strip().splitlines()
        assert bad.returncode == 2 and len(lines) == 1 and "Traceback" not in bad.stderr, bad.stderr
        assert pattern in lines[0], lines[0]


def test_a_peer_without_the_credentials_hears_nothing(services: dict[str, Served], creds: dict[str, Any]) -> None:
    """A peer session opens even when it cannot connect (it retries): it gets no answer."""
    pair = load_pair()
    sess = open_session(zenoh_config("peer", (), (services["secure"].endpoint,)), client_entries(creds, user=None))
    try:
        time.sleep(1.0)
        payload = encode_align_request(pair.source[::8], pair.target[::8], config=SMALL)
        assert list(sess.get("secure/align", payload=payload, timeout=2.0)) == []
        assert list(sess.get("**", timeout=2.0)) == []
        assert list(sess.liveliness().get("**", timeout=2.0)) == []
    finally:
        sess.close()


def test_mutual_tls_lets_in_only_clients_with_a_certificate_of_the_ca(creds: dict[str, Any]) -> None:
    ep = f"tls/127.0.0.1:{free_port()}"
    server_tls = TlsConfig(listen_certificate=creds["server"], listen_private_key=creds["server_key"],
                           root_ca_certificate=creds["ca"], enable_mtls=True)
    srv = open_session(zenoh_config("peer", (ep,)), security_entries(server_tls, AuthConfig(), listen=(ep,)))
    try:
        q = srv.declare_queryable("m/q", lambda query: query.reply("m/q", b"hello"))

        def ask(tls: TlsConfig) -> list[bytes]:
            c = open_session(zenoh_config("client", (), (ep,)), security_entries(tls, AuthConfig(), connect=(ep,)))
            try:
                return [r.ok.payload.to_bytes() for r in c.get("m/q", timeout=3.0) if r.ok is not None]
            finally:
                c.close()

        ok = TlsConfig(root_ca_certificate=creds["ca"], connect_certificate=creds["client"],
                       connect_private_key=creds["client_key"], enable_mtls=True)
        assert ask(ok) == [b"hello"]
        for bad in (TlsConfig(root_ca_certificate=creds["ca"]),  # no certificate of its own
                    TlsConfig(root_ca_certificate=creds["ca"], connect_certificate=creds["impostor"],
                              connect_private_key=creds["impostor_key"], enable_mtls=True)):  # the rogue CA's
            with pytest.raises(NoServiceError, match="cannot connect"):
                ask(bad)
        q.undeclare()
    finally:
        srv.close()


def test_security_settings_from_file_environment_and_options(tmp_path: Path, creds: dict[str, Any]) -> None:
    toml = tmp_path / "service.toml"
    toml.write_text(f'listen = ["tls/127.0.0.1:7450"]\n[tls]\nlisten_certificate = "{creds["server"]}"\n'
                    f'listen_private_key = "{creds["server_key"]}"\n[auth]\n'
                    f'dictionary_file = "{creds["dir"] / "users.txt"}"\n')
    cfg = load_service_config(toml, env={"SCANREG_AUTH__USER": "007", "SCANREG_AUTH__PASSWORD": "9e7-h4Xq"},
                              overrides={"tls.root_ca_certificate": creds["ca"]})
    assert cfg.auth.user == "007" and cfg.auth.password is not None and "9e7-h4Xq" not in repr(cfg)
    entries = security_entries(cfg.tls, cfg.auth, listen=cfg.listen)
    assert entries == {
        "transport/link/tls/root_ca_certificate": str(creds["ca"].resolve()),
        "transport/link/tls/listen_certificate": str(creds["server"].resolve()),
        "transport/link/tls/listen_private_key": str(creds["server_key"].resolve()),
        "transport/auth/usrpwd/dictionary_file": str((creds["dir"] / "users.txt").resolve()),
        "transport/auth/usrpwd/user": "007",
        "transport/auth/usrpwd/password": "9e7-h4Xq",
    }
    by_file = AuthConfig(user=USER, password_file=creds["dir"] / "password.txt")
    assert security_entries(TlsConfig(), by_file)["transport/auth/usrpwd/password"] == creds["password"]


@pytest.mark.parametrize(
    ("data", "pattern"),
    [
        ({"tls.listen_certificate": "cert.pem"}, "listen_certificate and listen_private_key go together"),
        ({"tls.enable_mtls": True}, "enable_mtls needs root_ca_certificate"),
        ({"auth.user": "u"}, "user and password .or password_file. go together"),
        ({"auth.password_file": "p.txt"}, "user and password .or password_file. go together"),
    ],
)
def test_incomplete_security_settings_are_refused(data: dict[str, Any], pattern: str) -> None:
    with pytest.raises(InvalidInputError, match=pattern):
        load_service_config(env={}, overrides=data)


def test_bad_security_files_are_refused_before_serving(tmp_path: Path, creds: dict[str, Any]) -> None:
    with pytest.raises(InvalidInputError, match=r"tls.root_ca_certificate .*missing.pem: cannot read it"):
        security_entries(TlsConfig(root_ca_certificate=tmp_path / "missing.pem"), AuthConfig())
    bad = tmp_path / "users.txt"
    bad.write_text("robot1:pw\nno-colon-here\n")
    with pytest.raises(InvalidInputError, match=r"users.txt, line 2: expected user:password"):
        security_entries(TlsConfig(), AuthConfig(dictionary_file=bad))
    bad.write_text("\n\n")
    with pytest.raises(InvalidInputError, match="no user:password line"):
        security_entries(TlsConfig(), AuthConfig(dictionary_file=bad))
    with pytest.raises(InvalidInputError, match="listening on tls/127.0.0.1:1 needs tls.listen_certificate"):
        security_entries(TlsConfig(), AuthConfig(), listen=("tls/127.0.0.1:1",))
    with pytest.raises(InvalidInputError, match="connecting to tls/127.0.0.1:1 needs tls.root_ca_certificate"):
        security_entries(TlsConfig(), AuthConfig(), connect=("tls/127.0.0.1:1",))
    with pytest.raises(InvalidInputError) as info:  # a secret given the wrong way is not echoed
        load_service_config(env={}, overrides={"auth.user": "u", "auth.password": ["s3cr3t-value"]})
    assert "s3cr3t-value" not in str(info.value)


def test_serve_takes_the_security_options(tmp_path: Path, creds: dict[str, Any],
                                          capsys: pytest.CaptureFixture[str]) -> None:
    from registration import cli
    from registration.cli_service import mount

    mount(cli.app)
    assert cli.main(["serve", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for option in ("--tls-certificate", "--tls-private-key", "--tls-root-ca", "--tls-mtls", "--auth-dictionary",
                   "--auth-user", "--auth-password-file"):
        assert option in text
    rc = cli.main(["serve", "--listen", f"tls/127.0.0.1:{free_port()}", "--tls-certificate",
                   str(tmp_path / "none.pem"), "--tls-private-key", str(creds["server_key"])])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "tls.listen_certificate" in err[0] and "cannot read it" in err[0], err


# ---------------------------------------------------------------------------------------------
# what a request can reach


_REQUEST_MODULES = ("protocol.py", "server.py", "worker.py", "prepared.py", "odometry.py", "stats.py", "errors.py")
_UNSAFE_MODULES = {"pickle", "cPickle", "marshal", "shelve", "dill", "cloudpickle", "yaml", "jsonpickle"}


def _calls(tree: ast.AST) -> list[tuple[str, str, int]]:
    """(the name a call's target is looked up on, or "", the called name, line) of every call."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name):
                out.append(("", f.id, node.lineno))
            elif isinstance(f, ast.Attribute):
                base = f.value.id if isinstance(f.value, ast.Name) else ast.unparse(f.value)
                out.append((base, f.attr, node.lineno))
    return out


def _unsafe(base: str, name: str) -> bool:
    if not base:
        return name in ("eval", "exec", "compile", "__import__")
    return (base in _UNSAFE_MODULES or (base, name) in {("importlib", "import_module"), ("os", "system"),
                                                       ("os", "popen"), ("builtins", "eval"), ("builtins", "exec")}
            or (name == "loads" and base not in ("json", "tomllib")))


def _touches_files(base: str, name: str) -> bool:
    if not base:
        return name in ("open", "Path", "read_points", "read_pose", "write_pose")
    return (name in ("read_text", "read_bytes", "write_text", "write_bytes", "tofile", "unlink", "rmtree",
                     "iterdir", "glob", "rglob", "open")
            or (base in ("np", "numpy") and name in ("load", "save", "savez", "fromfile", "loadtxt", "savetxt"))
            or (base == "os" and name in ("remove", "unlink", "listdir", "scandir", "makedirs", "mkdir", "rename"))
            or base == "shutil")


def test_no_pickle_eval_or_exec_in_the_service() -> None:
    """No module of ``service/`` imports a deserialiser that runs code or calls eval, exec,
    compile or ``__import__`` (the only ``loads`` are JSON and TOML). The pipes to the workers
    pickle what the service itself built (arrays, configurations), never a request's bytes."""
    offences = []
    for path in sorted(SERVICE_DIR.glob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                offences += [(path.name, node.lineno, a.name) for a in node.names
                             if a.name.split(".")[0] in _UNSAFE_MODULES]
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in _UNSAFE_MODULES:
                offences.append((path.name, node.lineno, node.module))
        offences += [(path.name, line, f"{base}.{name}") for base, name, line in _calls(tree) if _unsafe(base, name)]
    assert not offences, offences


def test_the_request_path_touches_no_file() -> None:
    """The modules a request goes through call nothing that opens, reads, writes or lists files
    (the configuration's files are read by ``service.config`` from the operator's settings)."""
    offences = []
    for name in _REQUEST_MODULES:
        tree = ast.parse((SERVICE_DIR / name).read_text(), name)
        offences += [(name, line, f"{base}.{call}") for base, call, line in _calls(tree) if _touches_files(base, call)]
    assert not offences, offences


def _string_types(tp: Any) -> bool:
    """Whether the annotation ``tp`` admits str, bytes or a Path (a Literal of fixed words does not)."""
    if tp in (str, bytes, Path) or (isinstance(tp, type) and issubclass(tp, (str, bytes, Path))):
        return True
    if typing.get_origin(tp) is typing.Literal:
        return False
    return any(_string_types(a) for a in typing.get_args(tp))


def test_a_request_config_has_no_field_that_names_a_file_or_sink() -> None:
    from pydantic import BaseModel

    found = []

    def walk(model: type[BaseModel], where: str) -> None:
        for name, f in model.model_fields.items():
            ann = f.annotation
            sub = [a for a in (ann, *typing.get_args(ann)) if isinstance(a, type) and issubclass(a, BaseModel)]
            if sub:
                walk(sub[0], f"{where}{name}.")
            elif _string_types(ann):
                found.append(f"{where}{name}: {ann}")

    walk(RegistrationConfig, "")
    assert not found, found  # nothing in a request's config can be a path, a URL or code


def test_no_request_field_becomes_a_path_or_code(monkeypatch: pytest.MonkeyPatch) -> None:
    """A request full of path-like and code-like text, decoded and worked on in this process
    (the worker's own ``handle``), under an audit hook: no file is opened, no code compiled,
    no process started with that text."""
    marker = "zz9marker"
    seen: list[tuple[str, str]] = []
    watched = ("open", "os.", "shutil.", "subprocess.", "compile", "exec", "import", "pickle.", "marshal.")
    active = {"on": False}

    def hook(event: str, args: tuple[Any, ...]) -> None:
        if active["on"] and event.startswith(watched) and marker in repr(args):
            seen.append((event, repr(args)[:200]))

    sys.addaudithook(hook)  # stays installed; only records while "on"
    pair = load_pair()
    src, tgt = pair.source[::16], pair.target[::16]
    evil_id = f"../../tmp/{marker}/__import__('os').system('touch {marker}')"
    active["on"] = True
    try:
        req = decode_request(encode_align_request(src, tgt, request_id=evil_id, config=SMALL))
        out = handle(WorkerMaps(1), {"op": "align", "map": None, "source": req.source, "target": req.target,
                                     "config": req.config, "init": None, "time_budget": 5.0, "install": None,
                                     "forget": []})
        encode_reply("align_result", {"request_id": req.request_id, **out.get("result", {})})
        put = decode_request(encode_map_put(tgt, map_id=f"{marker}.pkl", request_id=evil_id), expect="put_map")
        handle(WorkerMaps(1), {"op": "prepare_map", "map": [put.map_id, 1], "points": put.points,
                               "config": put.config, "forget": []})
        with pytest.raises(InvalidInputError):
            decode_request(encode_align_request(src, target_map=f"../{marker}"))
        with pytest.raises(InvalidInputError, match="unknown option"):
            decode_request(encode_align_request(src, tgt, config={"rerun": f"/tmp/{marker}.rrd"}))
    finally:
        active["on"] = False
    assert out["ok"], out
    assert not seen, seen
    assert not list(Path.cwd().glob(f"*{marker}*")) and not Path(f"/tmp/{marker}").exists()


def test_sizes_are_checked_before_anything_is_allocated() -> None:
    """Headers that claim huge sizes cost nothing: refused with a few kB allocated."""
    small = encode_align_request(np.zeros((10, 3)) + np.arange(10)[:, None], target_map="m")
    meta_len = struct.unpack_from("<I", small, 8)[0]
    meta = json.loads(small[12:12 + meta_len])
    claims = []
    huge_meta = bytearray(small)
    struct.pack_into("<I", huge_meta, 8, 2**32 - 1)  # metadata of 4 GiB
    claims.append(bytes(huge_meta))
    for n in (10**9, 2**40):  # a buffer of a billion and of a trillion points, backed by 240 bytes
        m = json.loads(json.dumps(meta))
        m["buffers"][0].update(shape=[n, 3], nbytes=n * 24)
        body = json.dumps(m).encode()
        claims.append(small[:8] + struct.pack("<I", len(body)) + body + small[12 + meta_len:])
    tracemalloc.start()
    try:
        for raw in claims:
            with pytest.raises(ProtocolError):
                decode_request(raw, Limits())
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 256 * 1024, peak


def test_rerun_only_where_the_operator_said() -> None:
    """The service never imports rerun or the visualiser, never hands register() a visualizer,
    and ``scanreg serve`` has no option that would open a sink."""
    from registration.cli_service import serve

    for path in sorted(SERVICE_DIR.glob("*.py")):
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                names = [a.name for a in node.names] + ([node.module] if isinstance(node, ast.ImportFrom)
                                                        and node.module else [])
                assert not [n for n in names if n and ("rerun" in n or "visualize" in n)], (path.name, names)
            if isinstance(node, ast.Call):
                assert not [k.arg for k in node.keywords if k.arg == "visualizer"], (path.name, node.lineno)
    import inspect

    assert not [p for p in inspect.signature(serve).parameters if "rerun" in p]


def test_the_password_never_reaches_the_log(services: dict[str, Served], creds: dict[str, Any]) -> None:
    text = services["secure"].log.read_text()
    assert "serving on tls/127.0.0.1:" in text and creds["password"] not in text
