"""What ``scanreg bench`` can be told, checked in one place, and the command that repeats it."""

from __future__ import annotations

import os
import shlex
from pathlib import Path

from pydantic import Field, field_validator

from ..errors import InvalidInputError
from ..settings import Settings
from .machine import RELEVANT_ENV

__all__ = ["SUITES", "BenchOptions", "default_data_dir"]

SUITES = ("real", "synthetic", "engine", "service")
DATA_ENV = "SCANREG_SHARED_DATA"


def default_data_dir() -> Path | None:
    """The shared data folder: ``$SCANREG_SHARED_DATA``, else ``../shared/data`` from the current
    directory when it exists, else None."""
    env = os.environ.get(DATA_ENV)
    if env:
        return Path(env)
    guess = Path.cwd().parent / "shared" / "data"
    return guess if guess.is_dir() else None


def _names(value: object, what: str) -> tuple[str, ...] | None:
    if value is None:
        return None
    items = value.split(",") if isinstance(value, str) else value
    if not isinstance(items, (list, tuple)):
        msg = f"{what} must be a list of names, got {type(value).__name__}"
        raise InvalidInputError(msg)
    names = tuple(dict.fromkeys(str(n).strip() for n in items if str(n).strip()))
    if not names:
        msg = f"no {what} given"
        raise InvalidInputError(msg)
    return names


class BenchOptions(Settings):
    """``suite``: real, synthetic, engine, service or all; ``methods``: names of
    :data:`registration.bench.methods.METHODS` (None: every installed one); ``repeats``: trials
    per pair (random displacements for the registration suites, seeded repeats for the
    engine's); ``seed``: seeds the displacements, the simulated scenes, the engine's data and
    every method; ``out``: the folder the report goes to; ``data``: the shared data folder
    (None: :func:`default_data_dir`); ``pairs``: only these pairs (names of any suite)."""

    suite: str = "all"
    methods: tuple[str, ...] | None = None
    repeats: int = Field(3, ge=1)
    seed: int = Field(0, ge=0)
    out: Path = Path("bench-out")
    data: Path | None = None
    pairs: tuple[str, ...] | None = None
    # rerun: one recording per scanreg run in this folder (only the runs outside the pair's
    # tolerance with rerun_failures), or every run streamed to the viewer at rerun_connect
    rerun: Path | None = None
    rerun_connect: str | None = None
    rerun_failures: bool = False

    @field_validator("suite", mode="before")
    @classmethod
    def _known_suite(cls, value: object) -> str:
        if value not in (*SUITES, "all"):
            msg = f"unknown suite {value!r}; known: {', '.join(SUITES)}, all"
            raise InvalidInputError(msg)
        return str(value)

    @field_validator("methods", mode="before")
    @classmethod
    def _known_methods(cls, value: object) -> tuple[str, ...] | None:
        from .methods import METHODS

        names = _names(value, "methods")
        unknown = [n for n in names or () if n not in METHODS]
        if unknown:
            msg = f"unknown method(s) {', '.join(map(repr, unknown))}; known: {', '.join(METHODS)}"
            raise InvalidInputError(msg)
        return names

    @field_validator("pairs", mode="before")
    @classmethod
    def _pair_names(cls, value: object) -> tuple[str, ...] | None:
        return _names(value, "pairs")  # checked against the suites' pairs when the run starts

    @property
    def suites(self) -> tuple[str, ...]:
        return SUITES if self.suite == "all" else (self.suite,)

    def command(self) -> str:
        """The command line that repeats this run (with the environment variables that change
        how the engines run, when they are set)."""
        args = ["scanreg", "bench", "--suite", self.suite]
        if self.methods is not None:
            args += ["--methods", ",".join(self.methods)]
        args += ["--repeats", str(self.repeats), "--seed", str(self.seed)]
        if self.pairs is not None:
            args += ["--pairs", ",".join(self.pairs)]
        if self.data is not None:
            args += ["--data", str(self.data)]
        args += ["--out", str(self.out)]
        env = [f"{k}={shlex.quote(os.environ[k])}" for k in RELEVANT_ENV if k in os.environ]
        return " ".join([*env, shlex.join(args)])


def check_rerun(options: BenchOptions) -> None:
    """Raise :class:`InvalidInputError` for a contradictory choice of rerun sinks."""
    if options.rerun_failures and options.rerun is None:
        msg = "--rerun-failures keeps the recordings of failed runs: it needs --rerun DIR"
        raise InvalidInputError(msg)
    if options.rerun is not None and options.rerun_connect is not None:
        msg = "give one rerun sink: --rerun DIR or --rerun-connect URL"
        raise InvalidInputError(msg)
    if options.rerun is not None and options.rerun.exists() and not options.rerun.is_dir():
        msg = f"--rerun {options.rerun} is a file; it must be a folder for one recording per run"
        raise InvalidInputError(msg)
    if options.rerun_connect is not None:  # checked once, not found out by a 7 s failure per run
        from ..visualize import check_viewer_url

        check_viewer_url(options.rerun_connect, "--rerun-connect")
