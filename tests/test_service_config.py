"""Service configuration: defaults, files, SCANREG_* variables, errors that name their source,
and the zenoh configuration it makes (scouting off, loopback)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from registration.errors import InvalidInputError
from service.config import ServiceConfig, load_service_config, open_session, zenoh_config
from service.errors import NoServiceError, ServiceError

from .test_service_support import endpoint, free_port


def test_defaults() -> None:
    cfg = load_service_config(env={})
    assert cfg.listen == ("tcp/127.0.0.1:7447",) and cfg.connect == () and cfg.mode == "peer"
    assert cfg.prefix == "scanreg" and cfg.workers == 1 and cfg.queue_size == 8
    assert not cfg.scouting.multicast and not cfg.scouting.gossip
    assert cfg.odometry.key is None and cfg.limits.max_points == 1_000_000
    assert cfg.shared_memory_min_bytes == 2**20
    assert load_service_config(env={"SCANREG_SHARED_MEMORY_MIN_BYTES": "null"}).shared_memory_min_bytes is None


def test_file_then_environment_then_options(tmp_path: Path) -> None:
    toml = tmp_path / "service.toml"
    toml.write_text('workers = 2\nprefix = "lab"\nqueue_size = 3\n[odometry]\nkey = "0/r1/points/**"\nname = "r1"\n')
    env = {"SCANREG_WORKERS": "4", "SCANREG_LISTEN": "tcp/127.0.0.1:7450, tcp/127.0.0.1:7451",
           "SCANREG_ODOMETRY__NAME": "r2", "SCANREG_SCOUTING__GOSSIP": "true", "SCANREG_SOAK": "1",
           "HOME": "/root"}
    cfg = load_service_config(toml, env=env, overrides={"queue_size": 5, "mode": None, "odometry.key": None})
    assert cfg.workers == 4 and cfg.prefix == "lab" and cfg.queue_size == 5 and cfg.mode == "peer"
    assert cfg.listen == ("tcp/127.0.0.1:7450", "tcp/127.0.0.1:7451")
    assert cfg.odometry.key == "0/r1/points/**" and cfg.odometry.name == "r2" and cfg.scouting.gossip
    js = tmp_path / "service.json"
    js.write_text(json.dumps({"connect": ["tcp/10.0.0.1:7447"], "mode": "client", "map_cache_size": 2}))
    cfg = load_service_config(js, env={"SCANREG_LISTEN": '["tcp/127.0.0.1:9000"]'})
    assert cfg.connect == ("tcp/10.0.0.1:7447",) and cfg.mode == "client" and cfg.listen == ("tcp/127.0.0.1:9000",)


@pytest.mark.parametrize(
    ("env", "overrides", "pattern"),
    [
        ({"SCANREG_WORKERS": "two"}, {}, "SCANREG_WORKERS: workers: input should be a valid integer, unable to parse string as an integer, got 'two'"),
        ({"SCANREG_WORKERS": "0"}, {}, "SCANREG_WORKERS: workers: input should be greater than or equal to 1"),
        ({"SCANREG_MODE": "broker"}, {}, "SCANREG_MODE: mode: input should be 'peer', 'client' or 'router'"),
        ({"SCANREG_PREFIX": "a/*/b"}, {}, "SCANREG_PREFIX: prefix: value error, prefix 'a/*/b' is not a zenoh key"),
        ({"SCANREG_ODOMETRY__NAME": "a/b"}, {}, "SCANREG_ODOMETRY__NAME: odometry.name: value error"),
        ({"SCANREG_WORKERS": "[1, 2]"}, {}, "SCANREG_WORKERS='[1, 2]': workers takes a single value"),
        ({"SCANREG_WORKERS": "3"}, {"workers": -1}, "--workers: workers: input should be greater than or equal to 1"),
        ({}, {"odometry.name": "x y"}, "--odometry-name: odometry.name"),
    ],
)
def test_bad_values_name_their_source(env: dict[str, str], overrides: dict[str, object], pattern: str) -> None:
    with pytest.raises(InvalidInputError, match="invalid service configuration|takes a single value") as info:
        load_service_config(env=env, overrides=overrides)
    assert pattern in str(info.value)


def test_bad_files(tmp_path: Path) -> None:
    bad = tmp_path / "s.toml"
    bad.write_text("workers = \n")
    with pytest.raises(InvalidInputError, match=r"s\.toml: not valid TOML"):
        load_service_config(bad, env={})
    unknown = tmp_path / "u.toml"
    unknown.write_text("wrokers = 2\n")
    with pytest.raises(InvalidInputError, match=r"u\.toml: wrokers: unknown option"):
        load_service_config(unknown, env={})
    (tmp_path / "s.yaml").write_text("workers: 2\n")
    with pytest.raises(InvalidInputError, match="must be a .toml or .json file"):
        load_service_config(tmp_path / "s.yaml", env={})
    with pytest.raises(InvalidInputError, match="cannot read the service configuration"):
        load_service_config(tmp_path / "missing.toml", env={})


def test_near_miss_variable_is_warned(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="service.config"):
        cfg = load_service_config(env={"SCANREG_WORKER": "2"})
    assert cfg.workers == 1
    assert "SCANREG_WORKER is not a service setting; did you mean SCANREG_WORKERS?" in caplog.text


def test_zenoh_config_is_loopback_without_scouting(caplog: pytest.LogCaptureFixture) -> None:
    cfg = ServiceConfig()
    doc = zenoh_config(cfg.mode, cfg.listen, cfg.connect)
    assert doc == {"mode": "peer", "listen": {"endpoints": ["tcp/127.0.0.1:7447"]},
                   "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    assert "listen" not in zenoh_config("client", ("tcp/127.0.0.1:1",), ("tcp/127.0.0.1:2",))
    with caplog.at_level(logging.WARNING, logger="service.config"):
        zenoh_config("peer", ("tcp/0.0.0.0:7447",))
    assert "reachable beyond this machine" in caplog.text


def test_sessions_refuse_taken_ports_and_dead_endpoints() -> None:
    port = free_port()
    first = open_session(zenoh_config("peer", (endpoint(port),)))
    try:
        with pytest.raises(ServiceError, match=f"cannot open a zenoh peer session on tcp/127.0.0.1:{port}"):
            open_session(zenoh_config("peer", (endpoint(port),)))
    finally:
        first.close()
    dead = endpoint(free_port())
    with pytest.raises(NoServiceError, match=f"no scanreg service at {dead}: cannot connect"):
        open_session(zenoh_config("client", (), (dead,)))
    with pytest.raises(ServiceError, match="invalid zenoh configuration"):
        open_session(zenoh_config("peer", ()), {"transport/unicast/bogus": 1})
