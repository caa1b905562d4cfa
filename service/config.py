"""Configuration of the service: :class:`ServiceConfig` from defaults, a TOML or JSON file,
``SCANREG_*`` environment variables and command-line values (later ones win), and the zenoh
session configuration built from it.

Environment variables name a field in upper case after ``SCANREG_``; a field of a section
after a double underscore: ``SCANREG_WORKERS=2``, ``SCANREG_PREFIX=lab``,
``SCANREG_LISTEN=tcp/127.0.0.1:7450,tcp/127.0.0.1:7451`` (a list: comma-separated or JSON),
``SCANREG_ODOMETRY__KEY=0/robot1/points/**``, ``SCANREG_SCOUTING__MULTICAST=true``. Values are
read as JSON when they parse as JSON (numbers, booleans, lists), else as text. Other
``SCANREG_*`` variables (the test suite's ``SCANREG_SOAK``, ...) are not the service's and are
ignored; one that is a near miss of a field name is logged as a warning.

The zenoh session has multicast and gossip scouting off unless ``scouting`` turns them on, and
listens on loopback only by default: nothing outside the machine can reach it (a non-loopback
listen endpoint without TLS or user/password authentication is logged as a warning). ``tls``
(certificates for ``tls/HOST:PORT`` endpoints, optionally mutual) and ``auth`` (zenoh's
user/password authentication: a dictionary of the users let in, and the service's own
credentials for a router that asks) become zenoh's ``transport/link/tls/*`` and
``transport/auth/usrpwd/*`` entries (:func:`security_entries`). ``zenoh`` takes raw zenoh
configuration entries (``{"adminspace/enabled": true}``) for what this model does not cover;
they are applied last.
"""

from __future__ import annotations

import difflib
import json
import logging
import os
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator

from registration.errors import InvalidInputError
from registration.settings import Settings

from .handover import MIN_SHARED_BYTES
from .protocol import Limits

__all__ = [
    "ENV_PREFIX",
    "AuthConfig",
    "OdometryConfig",
    "ScoutingConfig",
    "ServiceConfig",
    "TlsConfig",
    "check_prefix",
    "load_service_config",
    "open_session",
    "security_entries",
    "zenoh_config",
]

log = logging.getLogger(__name__)

ENV_PREFIX = "SCANREG_"

_KEY_CHUNK = re.compile(r"[^*$?#/\s]+")
_INSTANCE = re.compile(r"[A-Za-z0-9_.\-]{1,32}")
_LOOPBACK = re.compile(r"^[a-z]+/(127\.\d+\.\d+\.\d+|localhost|\[::1\])(:\d+)?$")


def check_prefix(prefix: str, what: str = "prefix") -> str:
    """``prefix`` if it is a zenoh key of non-empty chunks without wildcards, else InvalidInputError."""
    chunks = prefix.split("/")
    if not prefix or any(_KEY_CHUNK.fullmatch(c) is None for c in chunks):
        msg = (f"{what} {prefix!r} is not a zenoh key: non-empty chunks separated by '/', "
               f"without '*', '$', '?', '#' or spaces")
        raise InvalidInputError(msg)
    return prefix


def check_instance(name: Any, what: str = "instance") -> str:
    """``name`` if it can name a service instance (1-32 of A-Z a-z 0-9 _ . -: one key chunk, no
    wildcard), else InvalidInputError: a client sending to instance '*' reached every one."""
    if not isinstance(name, str) or _INSTANCE.fullmatch(name) is None:
        msg = f"{what} {name!r} must be 1-32 characters of A-Z a-z 0-9 _ . -"
        raise InvalidInputError(msg)
    return name


class ScoutingConfig(Settings):
    """zenoh scouting: off unless asked (the service is found by its endpoints)."""

    multicast: bool = False
    gossip: bool = False


class TlsConfig(Settings):
    """zenoh TLS for ``tls/HOST:PORT`` endpoints (PEM files).

    A service listening on a ``tls/`` endpoint needs ``listen_certificate`` and
    ``listen_private_key`` (a certificate naming the host or IP address clients connect to);
    ``root_ca_certificate`` is the CA that vouches for the other side: the router or peers the
    service connects to, and with ``enable_mtls`` the clients, which must then present a
    certificate of that CA (``enable_mtls`` with ``connect_certificate`` / ``connect_private_key``
    on their side, and on this side when the service connects to a router that asks for one).
    ``verify_name_on_connect`` checks that a server's certificate names the host connected to."""

    root_ca_certificate: Path | None = None
    listen_certificate: Path | None = None
    listen_private_key: Path | None = None
    connect_certificate: Path | None = None
    connect_private_key: Path | None = None
    enable_mtls: bool = False
    verify_name_on_connect: bool = True

    @model_validator(mode="after")
    def _pairs(self) -> TlsConfig:
        for side in ("listen", "connect"):
            cert, key = getattr(self, f"{side}_certificate"), getattr(self, f"{side}_private_key")
            if (cert is None) != (key is None):
                msg = f"{side}_certificate and {side}_private_key go together (one of them is missing)"
                raise ValueError(msg)
        if self.enable_mtls and self.root_ca_certificate is None:
            msg = "enable_mtls needs root_ca_certificate (the CA of the clients' certificates)"
            raise ValueError(msg)
        return self


class AuthConfig(Settings):
    """zenoh user/password authentication (``transport/auth/usrpwd``).

    ``dictionary_file`` lists the users let in, one ``user:password`` a line: with it, a
    session that does not authenticate as one of them cannot connect to the service. ``user``
    with ``password`` (or ``password_file``, whose first line is the password) is what the
    service presents when it connects to a router or peer that asks. zenoh proves the password
    by an HMAC of a nonce, so it does not cross the network, but the traffic itself is only
    encrypted on ``tls/`` endpoints."""

    user: str | None = None
    password: SecretStr | None = None
    password_file: Path | None = None
    dictionary_file: Path | None = None

    @model_validator(mode="after")
    def _credentials(self) -> AuthConfig:
        if self.password is not None and self.password_file is not None:
            msg = "give password or password_file, not both"
            raise ValueError(msg)
        has_password = self.password is not None or self.password_file is not None
        if (self.user is None) == has_password:
            msg = "user and password (or password_file) go together (one of them is missing)"
            raise ValueError(msg)
        return self


class OdometryConfig(Settings):
    """``scanreg serve --odometry KEY``: kiss-icp frame-to-map odometry on a scan stream.

    ``key`` is the zenoh key expression of the scans (an rmw_zenoh PointCloud2 topic such as
    ``0/robot1/points/**``, or scans in this service's own format); poses are published on
    ``<prefix>/odometry/<name>/pose`` (JSON) and, with ``publish_ros``, as
    ``geometry_msgs/msg/PoseStamped`` CDR on the rmw_zenoh key of ``ros_topic`` in domain
    ``ros_domain`` (default topic ``/<prefix>/odometry/<name>/pose``). ``voxel_size`` is
    kiss-icp's map voxel (None: ``max_range / 100``), ``downsample`` an optional voxel grid
    applied first, ``deskew`` uses the per-point time field when the scans have one."""

    key: str | None = None
    name: str = "default"
    frame_id: str = "odom"
    publish_ros: bool = True
    ros_domain: int = Field(0, ge=0, le=232)
    ros_topic: str | None = None
    voxel_size: float | None = Field(None, gt=0)
    downsample: float | None = Field(None, gt=0)
    min_range: float = Field(0.0, ge=0)
    max_range: float = Field(100.0, gt=0)
    deskew: bool = True
    max_iterations: int = Field(500, ge=1)
    threads: int = Field(0, ge=0)  # kiss-icp's threads; 0: all cores

    @field_validator("name")
    @classmethod
    def _one_chunk(cls, v: str) -> str:
        if _KEY_CHUNK.fullmatch(v) is None:
            msg = f"odometry name {v!r} must be one zenoh key chunk (no '/', '*', '$', '?', '#', spaces)"
            raise ValueError(msg)
        return v


class ServiceConfig(Settings):
    """Everything ``scanreg serve`` can be told (see the module docstring for the sources).

    ``listen``/``connect`` are zenoh endpoints, ``mode`` the session's role; the service's
    keys start with ``prefix``; ``instance`` names this service in its worker ids (random when
    None). ``workers`` processes run registrations; at most ``queue_size`` requests wait for
    one (more are answered ``busy``). Requests larger than ``max_payload_bytes``, scans of more
    than ``max_points`` (maps: ``max_map_points``) are refused. A request's deadline is its own
    ``deadline_ms`` or ``default_deadline`` seconds, at most ``max_deadline``; a worker still
    busy ``kill_after`` seconds past a deadline is restarted. ``map_cache_size`` maps are kept
    (least recently used dropped first). Scans of ``shared_memory_min_bytes`` and more reach
    the workers in shared memory (None: never). ``tls`` and ``auth`` secure the zenoh links (see
    :class:`TlsConfig`, :class:`AuthConfig`); ``zenoh`` holds raw zenoh entries, applied last."""

    listen: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    connect: tuple[str, ...] = ()
    mode: Literal["peer", "client", "router"] = "peer"
    prefix: str = "scanreg"
    instance: str | None = None
    workers: int = Field(1, ge=1, le=64)
    queue_size: int = Field(8, ge=0, le=10_000)
    max_payload_bytes: int = Field(64 * 2**20, ge=4096)
    max_metadata_bytes: int = Field(2**20, ge=1024)
    max_points: int = Field(1_000_000, ge=10)
    max_map_points: int = Field(4_000_000, ge=10)
    default_deadline: float = Field(30.0, gt=0)
    max_deadline: float = Field(300.0, gt=0)
    map_cache_size: int = Field(8, ge=0, le=1000)
    # a request's scans of at least this many bytes together reach its worker in shared memory
    # (service.handover; 6 MB: 6-10 ms less than through the pipe); None: always the pipe
    shared_memory_min_bytes: int | None = Field(MIN_SHARED_BYTES, ge=0)
    worker_start_timeout: float = Field(180.0, gt=0)
    kill_after: float = Field(30.0, gt=0)
    scouting: ScoutingConfig = ScoutingConfig()
    odometry: OdometryConfig = OdometryConfig()
    tls: TlsConfig = TlsConfig()
    auth: AuthConfig = AuthConfig()
    zenoh: dict[str, Any] = Field(default_factory=dict)

    @field_validator("prefix")
    @classmethod
    def _prefix(cls, v: str) -> str:
        try:
            return check_prefix(v)
        except InvalidInputError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("instance")
    @classmethod
    def _instance(cls, v: str | None) -> str | None:
        if v is not None:
            try:
                check_instance(v)
            except InvalidInputError as exc:
                raise ValueError(str(exc)) from None
        return v

    @property
    def limits(self) -> Limits:
        """The decoders' size limits."""
        return Limits(self.max_payload_bytes, self.max_metadata_bytes, self.max_points, self.max_map_points)


# ---------------------------------------------------------------------------------------------
# loading


_LIST_FIELDS = {"listen", "connect"}
_SECTIONS: dict[str, type[Settings]] = {"scouting": ScoutingConfig, "odometry": OdometryConfig,
                                        "tls": TlsConfig, "auth": AuthConfig}
_TEXT_SECTIONS = {"tls", "auth"}
# the command-line option of a section's field, where it is not --<section>-<field>
_OPTIONS = {("odometry", "key"): "--odometry", ("tls", "root_ca_certificate"): "--tls-root-ca",
            ("tls", "listen_certificate"): "--tls-certificate",
            ("tls", "listen_private_key"): "--tls-private-key", ("tls", "enable_mtls"): "--tls-mtls"}


def _env_value(name: str, text: str, field: str) -> Any:
    try:
        value = json.loads(text)
    except ValueError:
        value = text
    if field in _LIST_FIELDS and isinstance(value, str):
        value = [v.strip() for v in value.split(",") if v.strip()]
    if isinstance(value, (dict, list)) and field not in _LIST_FIELDS and field != "zenoh":
        msg = f"{name}={text!r}: {field} takes a single value"
        raise InvalidInputError(msg)
    return value


def _from_env(env: Mapping[str, str]) -> tuple[dict[str, Any], dict[tuple[str, ...], str]]:
    data: dict[str, Any] = {}
    origin: dict[tuple[str, ...], str] = {}
    top = set(ServiceConfig.model_fields)
    known = {f.upper() for f in top} | {f"{s.upper()}__{k.upper()}" for s, m in _SECTIONS.items()
                                           for k in m.model_fields}
    for name, text in env.items():
        if not name.startswith(ENV_PREFIX):
            continue
        rest = name[len(ENV_PREFIX):]
        parts = rest.lower().split("__")
        if len(parts) == 1 and parts[0] in top and parts[0] not in _SECTIONS:
            data[parts[0]] = _env_value(name, text, parts[0])
            origin[(parts[0],)] = name
        elif len(parts) == 2 and parts[0] in _SECTIONS and parts[1] in _SECTIONS[parts[0]].model_fields:
            # file names, user names and passwords are text even when they parse as JSON
            value = text if parts[0] in _TEXT_SECTIONS else _env_value(name, text, parts[1])
            data.setdefault(parts[0], {})[parts[1]] = value
            origin[(parts[0], parts[1])] = name
        else:
            near = difflib.get_close_matches(rest.upper(), known, n=1, cutoff=0.8)
            if near:
                log.warning("environment variable %s is not a service setting; did you mean %s%s?",
                            name, ENV_PREFIX, near[0])
    return data, origin


def _from_file(path: Path) -> dict[str, Any]:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        msg = f"{path}: cannot read the service configuration ({exc.strerror or exc})"
        raise InvalidInputError(msg) from None
    try:
        if path.suffix.lower() == ".toml":
            doc: Any = tomllib.loads(raw.decode("utf-8"))
        elif path.suffix.lower() == ".json":
            doc = json.loads(raw.decode("utf-8"))
        else:
            msg = f"{path}: the service configuration must be a .toml or .json file"
            raise InvalidInputError(msg)
    except (UnicodeDecodeError, ValueError, tomllib.TOMLDecodeError) as exc:
        msg = f"{path}: not valid {path.suffix.lower()[1:].upper()} ({exc})"
        raise InvalidInputError(msg) from None
    if not isinstance(doc, dict):
        msg = f"{path}: the service configuration must be a table/object, got {type(doc).__name__}"
        raise InvalidInputError(msg)
    return doc


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        if k in _SECTIONS and isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = {**out[k], **v}
        else:
            out[k] = v
    return out


def _origin_of(loc: tuple[Any, ...], origins: list[dict[tuple[str, ...], str]]) -> str | None:
    for table in reversed(origins):  # the last source that set the field is the one in force
        for n in range(len(loc), 0, -1):
            key = tuple(str(p) for p in loc[:n])
            if key in table:
                return table[key]
    return None


def load_service_config(path: str | Path | None = None, *, env: Mapping[str, str] | None = None,
                        overrides: Mapping[str, Any] | None = None) -> ServiceConfig:
    """The service configuration: defaults, then the TOML/JSON file at ``path``, then the
    ``SCANREG_*`` variables of ``env`` (default ``os.environ``), then ``overrides`` (the command
    line's values; None values are skipped). Raises :class:`InvalidInputError` naming the file,
    variable or option that holds a bad value."""
    env = os.environ if env is None else env
    origins: list[dict[tuple[str, ...], str]] = []
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        doc = _from_file(p)
        data = _merge(data, doc)
        origins.append({(k,): str(p) for k in doc} | {(k, s): str(p) for k, v in doc.items()
                                                       if isinstance(v, dict) for s in v})
    env_data, env_origin = _from_env(env)
    data = _merge(data, env_data)
    origins.append(env_origin)
    if overrides:
        given = {k: v for k, v in overrides.items() if v is not None}
        cli: dict[str, Any] = {}
        cli_origin: dict[tuple[str, ...], str] = {}
        for k, v in given.items():
            if "." in k:  # "odometry.key"
                sec, sub = k.split(".", 1)
                cli.setdefault(sec, {})[sub] = v
                cli_origin[(sec, sub)] = _OPTIONS.get((sec, sub), f"--{sec}-{sub.replace('_', '-')}")
            else:
                cli[k] = v
                cli_origin[(k,)] = "--" + k.replace("_", "-")
        data = _merge(data, cli)
        origins.append(cli_origin)
    errors = _errors(ServiceConfig, data, ())
    for sec, model in _SECTIONS.items():
        if isinstance(data.get(sec), Mapping):
            errors += _errors(model, dict(data[sec]), (sec,))
    if errors:
        parts = []
        for err in errors:
            loc = tuple(err.get("loc", ()))
            where = ".".join(str(p) for p in loc) or "value"
            src = _origin_of(loc, origins)
            text = err.get("msg", "invalid")
            if err.get("type") == "extra_forbidden":
                text = "unknown option"
            elif "password" in where:  # never echo a secret
                text = text[0].lower() + text[1:]
            elif "input" in err and err.get("type") != "missing":
                text = f"{text[0].lower() + text[1:]}, got {err['input']!r}"
            parts.append(f"{src + ': ' if src else ''}{where}: {text}")
        msg = "invalid service configuration: " + "; ".join(parts)
        raise InvalidInputError(msg)
    return ServiceConfig(**data)


def _errors(model: type[Settings], data: dict[str, Any], loc: tuple[str, ...]) -> list[dict[str, Any]]:
    """The structured validation errors of ``model(**data)``, their locations under ``loc``;
    the nested sections' own errors are left to their own call (Settings.__init__ would turn
    every error into one message, so pydantic's own __init__ runs on a bare instance)."""
    from pydantic import BaseModel

    obj = model.__new__(model)
    try:
        BaseModel.__init__(obj, **data)
    except ValidationError as exc:
        return [{**e, "loc": (*loc, *e.get("loc", ()))} for e in exc.errors()
                if not (len(e.get("loc", ())) == 1 and e["loc"][0] in _SECTIONS and not loc
                        and e.get("type") == "value_error")]
    return []


# ---------------------------------------------------------------------------------------------
# zenoh


def zenoh_config(mode: str = "peer", listen: tuple[str, ...] | list[str] = (),
                 connect: tuple[str, ...] | list[str] = (), *, multicast: bool = False,
                 gossip: bool = False, secured: bool = False) -> dict[str, Any]:
    """The zenoh configuration (as a JSON-able dict) of a session: ``mode``, the endpoints,
    scouting off unless asked; ``extra`` entries (``"a/b/c": value``) are set on top by
    :func:`open_session`. A client session listens nowhere. ``secured``: TLS or user/password
    authentication is configured (else a listen endpoint beyond loopback is warned about)."""
    doc: dict[str, Any] = {
        "mode": mode,
        "scouting": {"multicast": {"enabled": bool(multicast)}, "gossip": {"enabled": bool(gossip)}},
    }
    if listen and mode != "client":
        doc["listen"] = {"endpoints": list(listen)}
    if connect:
        doc["connect"] = {"endpoints": list(connect)}
    for ep in listen:
        if _LOOPBACK.match(ep) is None and not secured:
            log.warning("listening on %s: reachable beyond this machine without TLS or user/password "
                        "authentication (see --tls-certificate, --auth-dictionary)", ep)
    return doc


def _readable(path: Path, what: str) -> str:
    """``path`` made absolute if it names a readable file (zenoh reads it), else InvalidInputError."""
    p = path.expanduser().resolve()
    try:
        with p.open("rb"):
            pass
    except OSError as exc:
        msg = f"{what} {path}: cannot read it ({exc.strerror or exc})"
        raise InvalidInputError(msg) from None
    return str(p)


def _check_dictionary(path: Path) -> str:
    """The absolute path of a readable ``user:password`` file with at least one entry (zenoh's
    own check of its format names no line)."""
    src = _readable(path, "auth.dictionary_file")
    try:
        lines = Path(src).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        msg = f"auth.dictionary_file {path}: not a UTF-8 text file ({exc})"
        raise InvalidInputError(msg) from None
    entries = 0
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        user, sep, password = line.partition(":")
        if not sep or not user.strip() or not password.strip():
            msg = f"auth.dictionary_file {path}, line {number}: expected user:password (both non-empty)"
            raise InvalidInputError(msg)
        entries += 1
    if entries == 0:
        msg = f"auth.dictionary_file {path}: no user:password line (it would let everyone in)"
        raise InvalidInputError(msg)
    return src


def security_entries(tls: TlsConfig, auth: AuthConfig, *, listen: tuple[str, ...] | list[str] = (),
                     connect: tuple[str, ...] | list[str] = ()) -> dict[str, Any]:
    """The zenoh entries (``{"transport/link/tls/...": value}``, for :func:`open_session`'s
    ``extra``) of ``tls`` and ``auth``, the files checked to be readable. ``listen`` and
    ``connect`` are checked against them: a ``tls/`` listen endpoint needs a certificate and
    key, a ``tls/`` connect endpoint a root CA. Raises :class:`InvalidInputError`.

    A client (``RegistrationClient(..., zenoh=security_entries(TlsConfig(root_ca_certificate=ca),
    AuthConfig(user=u, password=p)))``) uses the same entries."""
    out: dict[str, Any] = {}
    base = "transport/link/tls/"
    for name in ("root_ca_certificate", "listen_certificate", "listen_private_key", "connect_certificate",
                 "connect_private_key"):
        path = getattr(tls, name)
        if path is not None:
            out[base + name] = _readable(path, f"tls.{name}")
    if tls.enable_mtls:
        out[base + "enable_mtls"] = True
    if not tls.verify_name_on_connect:
        out[base + "verify_name_on_connect"] = False
    tls_listen = [ep for ep in listen if ep.startswith(("tls/", "quic/"))]
    if tls_listen and tls.listen_certificate is None:
        msg = (f"listening on {tls_listen[0]} needs tls.listen_certificate and tls.listen_private_key "
               f"(--tls-certificate, --tls-private-key)")
        raise InvalidInputError(msg)
    if tls.listen_certificate is not None and listen and not tls_listen:
        log.warning("a TLS certificate is configured but no listen endpoint is tls/ (%s): the links stay "
                    "unencrypted", ", ".join(listen))
    tls_connect = [ep for ep in connect if ep.startswith(("tls/", "quic/"))]
    if tls_connect and tls.root_ca_certificate is None:
        msg = f"connecting to {tls_connect[0]} needs tls.root_ca_certificate (the CA of the other side)"
        raise InvalidInputError(msg)
    plain = [ep for ep in listen if not ep.startswith(("tls/", "quic/"))]
    if tls_listen and plain:
        log.warning("listening on %s beside TLS: links there are not encrypted", ", ".join(plain))
    base = "transport/auth/usrpwd/"
    if auth.dictionary_file is not None:
        out[base + "dictionary_file"] = _check_dictionary(auth.dictionary_file)
    if auth.user is not None:
        if auth.password_file is not None:
            src = _readable(auth.password_file, "auth.password_file")
            try:
                lines = Path(src).read_text(encoding="utf-8").splitlines()
            except (OSError, UnicodeDecodeError) as exc:
                msg = f"auth.password_file {auth.password_file}: not a UTF-8 text file ({exc})"
                raise InvalidInputError(msg) from None
            password = lines[0].strip() if lines else ""
        else:
            assert auth.password is not None
            password = auth.password.get_secret_value()
        if not password:
            msg = "auth: the password is empty"
            raise InvalidInputError(msg)
        out[base + "user"] = auth.user
        out[base + "password"] = password
    return out


def open_session(doc: Mapping[str, Any], extra: Mapping[str, Any] | None = None) -> Any:
    """Open a zenoh session of configuration ``doc`` (see :func:`zenoh_config`) plus ``extra``.
    Raises :class:`~service.errors.ServiceError` when zenoh refuses (a taken port, a client
    whose endpoints are all dead)."""
    import zenoh

    from .errors import NoServiceError, ServiceError

    try:
        conf = zenoh.Config.from_json5(json.dumps(doc))
        for key, value in (extra or {}).items():
            conf.insert_json5(key, json.dumps(value))
    except (zenoh.ZError, ValueError, TypeError) as exc:
        msg = f"invalid zenoh configuration: {' '.join(str(exc).split())}"
        raise ServiceError(msg, code="bad_request") from None
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        text = " ".join(str(exc).split()).split(" at /")[0]
        where = ", ".join([*doc.get("listen", {}).get("endpoints", []), *doc.get("connect", {}).get("endpoints", [])])
        if doc.get("mode") == "client":
            msg = f"no scanreg service at {where}: cannot connect ({text})"
            raise NoServiceError(msg) from None
        msg = f"cannot open a zenoh {doc.get('mode')} session on {where or 'no endpoint'}: {text}"
        raise ServiceError(msg) from None
