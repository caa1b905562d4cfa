"""``scanreg serve`` and ``scanreg call``: the zenoh service and its command-line client.

Mounted on the ``scanreg`` application as ``app.command("serve")(serve)`` and
``app.command("call")(call)``; ``python -m service`` runs them on their own (:func:`run`).
``call`` prints what ``scanreg align`` prints and exits as it does: 0 for a trustworthy
alignment, 3 when the registration ran but found none, 2 for bad input, usage or a service
error (one line on stderr).
"""

from __future__ import annotations

import enum
import json
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

__all__ = ["call", "mount", "run", "serve"]

log = logging.getLogger("service")

EXIT_NO_RESULT = 3


class ModeName(str, enum.Enum):
    peer = "peer"
    client = "client"
    router = "router"


class LogLevel(str, enum.Enum):
    debug = "debug"
    info = "info"
    warning = "warning"
    error = "error"


class _StderrHandler(logging.StreamHandler):  # type: ignore[type-arg]
    """Writes to whatever ``sys.stderr`` is when a record comes (not the stream of the moment
    it was made, which a caller such as a test harness may have closed since)."""

    @property
    def stream(self) -> Any:
        return sys.stderr

    @stream.setter
    def stream(self, value: Any) -> None:
        pass


def _logging(level: LogLevel) -> None:
    root = logging.getLogger()
    if not any(getattr(h, "_scanreg", False) for h in root.handlers):
        handler = _StderrHandler()
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        handler._scanreg = True  # type: ignore[attr-defined]
        root.addHandler(handler)
    root.setLevel(logging.WARNING)
    for name in ("service", "registration"):
        logging.getLogger(name).setLevel(level.value.upper())


def serve(
    listen: Annotated[list[str] | None, typer.Option("--listen", help="Endpoint to listen on (repeatable). Default: tcp/127.0.0.1:7447.")] = None,
    connect: Annotated[list[str] | None, typer.Option("--connect", help="Endpoint to connect to, e.g. a zenoh router (repeatable).")] = None,
    mode: Annotated[ModeName | None, typer.Option(help="zenoh session mode. Default: peer.")] = None,
    prefix: Annotated[str | None, typer.Option(help="Key prefix of the service. Default: scanreg.")] = None,
    workers: Annotated[int | None, typer.Option(help="Worker processes. Default: 1.")] = None,
    queue_size: Annotated[int | None, typer.Option("--queue-size", help="Requests that may wait for a worker. Default: 8.")] = None,
    config: Annotated[Path | None, typer.Option("--config", help="Service configuration, .toml or .json.")] = None,
    odometry: Annotated[str | None, typer.Option("--odometry", help="Key expression of a scan stream to run odometry on, e.g. '0/robot1/points/**'.")] = None,
    odometry_name: Annotated[str | None, typer.Option("--odometry-name", help="Name of the odometry in its keys. Default: default.")] = None,
    tls_certificate: Annotated[Path | None, typer.Option("--tls-certificate", help="PEM certificate of the service for its tls/HOST:PORT listen endpoints.")] = None,
    tls_private_key: Annotated[Path | None, typer.Option("--tls-private-key", help="PEM private key of --tls-certificate.")] = None,
    tls_root_ca: Annotated[Path | None, typer.Option("--tls-root-ca", help="PEM certificate of the CA that vouches for the router the service connects to (and, with --tls-mtls, for the clients).")] = None,
    tls_mtls: Annotated[bool, typer.Option("--tls-mtls", help="Mutual TLS: clients must present a certificate of --tls-root-ca.")] = False,
    auth_dictionary: Annotated[Path | None, typer.Option("--auth-dictionary", help="File of user:password lines: only sessions that authenticate as one of them can connect.")] = None,
    auth_user: Annotated[str | None, typer.Option("--auth-user", help="User the service authenticates as to a router that asks (with --auth-password-file).")] = None,
    auth_password_file: Annotated[Path | None, typer.Option("--auth-password-file", help="File whose first line is the password of --auth-user.")] = None,
    log_level: Annotated[LogLevel, typer.Option("--log-level", help="Log level on stderr.")] = LogLevel.info,
) -> None:
    """Serve registration over zenoh until SIGINT or SIGTERM (then drain and exit).

    Settings come from --config FILE, then SCANREG_* environment variables (SCANREG_WORKERS=2,
    SCANREG_ODOMETRY__KEY=..., SCANREG_AUTH__PASSWORD=...), then these options. Multicast and
    gossip scouting stay off; by default the service listens on loopback only, unencrypted
    and open to every local process. To serve beyond the machine, listen on
    tls/HOST:PORT with --tls-certificate and --tls-private-key, and let only known clients
    in with --auth-dictionary (or --tls-mtls); see RELIABILITY.md, section Security.
    """
    from service.config import load_service_config
    from service.server import RegistrationService

    _logging(log_level)
    overrides: dict[str, Any] = {
        "listen": tuple(listen) if listen else None,
        "connect": tuple(connect) if connect else None,
        "mode": mode.value if mode is not None else None,
        "prefix": prefix,
        "workers": workers,
        "queue_size": queue_size,
        "odometry.key": odometry,
        "odometry.name": odometry_name,
        "tls.listen_certificate": tls_certificate,
        "tls.listen_private_key": tls_private_key,
        "tls.root_ca_certificate": tls_root_ca,
        "tls.enable_mtls": True if tls_mtls else None,
        "auth.dictionary_file": auth_dictionary,
        "auth.user": auth_user,
        "auth.password_file": auth_password_file,
    }
    cfg = load_service_config(config, overrides=overrides)
    svc = RegistrationService(cfg)
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        log.info("%s: draining and stopping", signal.Signals(signum).name)
        stop.set()
        svc.request_stop()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        svc.start()
        while not stop.wait(0.5):
            pass
    finally:
        try:
            svc.stop(drain=True, timeout=min(60.0, cfg.max_deadline))
        finally:
            for s, h in previous.items():
                signal.signal(s, h)


def _table(res: Any, source: Path, target_name: str) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{source.name} -> {target_name}", show_header=False)
    table.add_row("success", "yes" if res.success else f"no ({res.diagnostics.get('failure', '')})")
    table.add_row("transformation", np.array2string(np.asarray(res.transformation), precision=5, suppress_small=True))
    table.add_row("fitness / rmse", f"{res.fitness:.3f} / {res.inlier_rmse:.4f}")
    table.add_row("inliers", f"{res.num_inliers} of {res.num_correspondences} correspondences")
    table.add_row("voxel size", f"{res.diagnostics.get('voxel_size', float('nan')):.4g}")
    table.add_row("time", ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in res.timings.items()))
    svc = res.diagnostics.get("service", {})
    table.add_row("service", ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in svc.items() if isinstance(v, float))
                  + (f" (worker {svc['worker']})" if svc.get("worker") else ""))
    Console().print(table)


def call(
    source: Annotated[Path, typer.Argument(help="Source scan (moved into the target frame).")],
    target: Annotated[Path | None, typer.Argument(help="Target scan (or --target-map).")] = None,
    connect: Annotated[list[str] | None, typer.Option("--connect", help="Service endpoint (repeatable). Default: tcp/127.0.0.1:7447.")] = None,
    prefix: Annotated[str, typer.Option(help="Key prefix of the service.")] = "scanreg",
    target_map: Annotated[str | None, typer.Option("--target-map", help="Id of a map stored in the service, instead of TARGET.")] = None,
    voxel_size: Annotated[float | None, typer.Option(help="Voxel size in scan units (default: chosen from the scans).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed (reproducible runs).")] = 0,
    init: Annotated[Path | None, typer.Option(help="Initial guess of T_target_source, a 4x4 text matrix.")] = None,
    out: Annotated[Path | None, typer.Option(
        help="Write the 4x4 result here, only when it is trusted (exit code 0); otherwise the file is left as it was.",
    )] = None,
    timeout: Annotated[float, typer.Option(help="Seconds to wait for the answer.")] = 60.0,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    tls_root_ca: Annotated[Path | None, typer.Option("--tls-root-ca", help="PEM certificate of the CA that vouches for the service (for tls/HOST:PORT endpoints).")] = None,
    tls_certificate: Annotated[Path | None, typer.Option("--tls-certificate", help="PEM certificate this client presents to a service that asks (mutual TLS).")] = None,
    tls_private_key: Annotated[Path | None, typer.Option("--tls-private-key", help="PEM private key of --tls-certificate.")] = None,
    auth_user: Annotated[str | None, typer.Option("--auth-user", help="User to authenticate as (with --auth-password-file).")] = None,
    auth_password_file: Annotated[Path | None, typer.Option("--auth-password-file", help="File whose first line is the password of --auth-user.")] = None,
) -> None:
    """Align SOURCE to TARGET on a running scanreg service (the output of ``scanreg align``).

    A service on tls/HOST:PORT needs --tls-root-ca (and, with mutual TLS, --tls-certificate and
    --tls-private-key); one that lets in only known users needs --auth-user and
    --auth-password-file. Exit code 0: a trustworthy alignment; 3: the registration ran but
    found none; 2: bad input, or no service, a busy one, a timeout or an error reply.
    """
    from pydantic import ValidationError

    from service.client import DEFAULT_ENDPOINT, RegistrationClient
    from service.config import AuthConfig, TlsConfig, security_entries

    # the client's progress notes (retries elsewhere) are not for the one-line output of `call`
    for name in ("service", "registration"):
        logging.getLogger(name).setLevel(logging.WARNING)

    from .checks import positive_number
    from .io import read_points
    from .pipeline import RegistrationConfig
    from .poses import read_pose, write_pose

    if (target is None) == (target_map is None):
        raise typer.BadParameter("give TARGET or --target-map (one of them)")
    positive_number(timeout, "--timeout")
    if out is not None:
        from .checks import output_file

        scans = {source: "the source scan"} | ({target: "the target scan"} if target is not None else {})
        output_file(out, scans, "the 4x4 result")
    endpoints = tuple(connect) if connect else (DEFAULT_ENDPOINT,)
    try:
        tls = TlsConfig(root_ca_certificate=tls_root_ca, connect_certificate=tls_certificate,
                        connect_private_key=tls_private_key, enable_mtls=tls_certificate is not None)
        auth = AuthConfig(user=auth_user, password_file=auth_password_file)
    except ValidationError as exc:
        raise typer.BadParameter("; ".join(e["msg"].removeprefix("Value error, ") for e in exc.errors())) from None
    entries = security_entries(tls, auth, connect=endpoints)
    cfg = RegistrationConfig(voxel_size=voxel_size, seed=seed)
    t_init = read_pose(init) if init is not None else None
    src = read_points(source)
    tgt = read_points(target) if target is not None else None
    with RegistrationClient(endpoints, prefix, timeout=timeout, zenoh=entries) as client:
        res = client.register(src, tgt, target_map=target_map, config=cfg, init=t_init)
    if out is not None and res.success:  # as align: an untrusted matrix never replaces what the file held
        write_pose(out, res.transformation)
    if as_json:
        doc = res.to_json()
        doc["service"] = res.diagnostics.get("service", {})
        typer.echo(json.dumps(doc))
    else:
        _table(res, source, target.name if target is not None else f"map {target_map}")
    if not res.success:
        raise typer.Exit(EXIT_NO_RESULT)


def mount(app: typer.Typer) -> None:
    """Add ``serve`` and ``call`` to ``app`` unless they are there already."""
    have = {c.callback for c in app.registered_commands}
    if serve not in have:
        app.command("serve")(serve)
    if call not in have:
        app.command("call")(call)


def run() -> None:  # pragma: no cover - ``python -m service``
    """Run the ``scanreg`` command line with ``serve`` and ``call`` mounted."""
    from . import cli

    mount(cli.app)
    sys.exit(cli.main())
