"""The processes that fuzz: ``python -m fuzz.worker --many ROOT TARGET [TARGET ...]``.

Started by ``python -m fuzz``. The worker imports scanreg once (three seconds of numba, scipy
and pydantic) and then forks one child per target, in turn: ``atheris.Fuzz`` takes its process
over and ends it with the fuzzer's exit status, so each target gets a process of its own. The
child reads its libFuzzer arguments from ``ROOT/TARGET/args.json``, writes its log to
``ROOT/TARGET/fuzzer.log``, instruments the target's modules for coverage, writes the seed
corpus to ``ROOT/TARGET/seeds`` and the format's dictionary, caps its address space
(``SCANREG_FUZZ_MAX_ALLOC_MB`` beyond what it holds after the imports, so that one allocation
larger than that is a ``MemoryError``) and fuzzes; each input is written to
``ROOT/TARGET/scratch`` for the readers that take a path. The worker prints
``TARGET STATUS SECONDS`` as each child ends. ``--list`` prints the targets.
"""

from __future__ import annotations

import importlib
import json
import os
import resource
import sys
import time
import traceback
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import atheris


def instrument(module: types.ModuleType) -> int:
    """Add atheris' coverage instrumentation to the functions and methods defined in ``module``
    (its numba kernels, if any, live in other modules and stay as they are). Returns how many."""
    count = 0

    def patch(obj: Any) -> None:
        nonlocal count
        obj = getattr(obj, "wrapped", obj)  # pydantic's validator proxies
        if isinstance(obj, (staticmethod, classmethod)):
            obj = obj.__func__
        if isinstance(obj, property):
            for f in (obj.fget, obj.fset):
                patch(f)
            return
        if isinstance(obj, types.FunctionType) and obj.__module__ == module.__name__:
            atheris.instrument_func(obj)
            count += 1

    for value in list(vars(module).values()):
        if isinstance(value, type) and value.__module__ == module.__name__:
            for attr in list(vars(value).values()):
                patch(attr)
        else:
            patch(value)
    return count


def _cap_address_space(extra_mb: int) -> None:
    """Let the process map at most ``extra_mb`` MiB more than it has now."""
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[0])
    now = pages * os.sysconf("SC_PAGE_SIZE")
    _, hard = resource.getrlimit(resource.RLIMIT_AS)
    limit = now + extra_mb * 2**20
    if hard != resource.RLIM_INFINITY:
        limit = min(limit, hard)
    resource.setrlimit(resource.RLIMIT_AS, (limit, hard))


def _escape(word: bytes) -> str:
    """A token in libFuzzer's dictionary syntax (printable ASCII as is, the rest as \\xNN)."""
    return "".join(chr(b) if 32 <= b < 127 and b not in (34, 92) else f"\\x{b:02x}" for b in word)


def prepare(name: str, workdir: Path, fuzzer_args: list[str]) -> tuple[list[str], Callable[[bytes], None]]:
    """Set up target ``name`` in ``workdir``: atheris' arguments and the function it calls."""
    from .targets import TARGETS, available, run_one

    if name not in TARGETS:
        sys.exit(f"unknown target {name!r}; targets: {', '.join(TARGETS)}")
    target = TARGETS[name]
    why = available(target)
    if why is not None:
        sys.exit(f"target {name}: {why}")
    atheris.enabled_hooks.add("str")  # after the imports: the hooks patch str methods process-wide
    modules = [*target.modules, *(importlib.import_module(m) for m in target.extra_modules)]
    for m in modules:
        instrument(m)
    scratch = workdir / "scratch"
    scratch.mkdir(parents=True, exist_ok=True)
    seeds = workdir / "seeds"
    if not seeds.is_dir():
        seeds.mkdir()
        for seed_name, data in target.seeds(scratch).items():
            if run_one(target, data, scratch) is None:  # a seed must itself be valid input
                sys.exit(f"target {name}: its seed {seed_name} is refused by the decoder")
            (seeds / seed_name).write_bytes(data)
    if target.dictionary and not any(a.startswith("-dict=") for a in fuzzer_args):
        words = workdir / "dictionary"
        words.write_text("".join(f'"{_escape(w)}"\n' for w in target.dictionary))
        fuzzer_args = [f"-dict={words}", *fuzzer_args]
    cap = int(os.environ.get("SCANREG_FUZZ_MAX_ALLOC_MB", "0"))
    if cap > 0:
        _cap_address_space(cap)

    def one_input(data: bytes) -> None:
        run_one(target, data, scratch)

    return [sys.argv[0], *fuzzer_args], one_input


def _child(name: str, workdir: Path) -> None:
    """In the forked child: the log as stdout and stderr, the target set up, then atheris, which
    ends the process (a finding raises SystemExit through here: the interpreter's exit then runs
    libFuzzer's exit handler, which saves the input)."""
    try:
        log = os.open(workdir / "fuzzer.log", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(log, 1)
        os.dup2(log, 2)
        argv, one_input = prepare(name, workdir, json.loads((workdir / "args.json").read_text()))
    except BaseException as exc:  # noqa: BLE001  a refused seed, a missing target: report, never return
        if isinstance(exc, SystemExit) and not isinstance(exc.code, int):
            print(exc.code, file=sys.stderr)
        elif not isinstance(exc, SystemExit):
            traceback.print_exc()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(exc.code if isinstance(exc, SystemExit) and isinstance(exc.code, int) else 2)
    atheris.Setup(argv, one_input)
    atheris.Fuzz()


def main(argv: list[str]) -> None:
    if argv[:1] == ["--list"]:
        from .targets import TARGETS, available

        for t in TARGETS.values():
            if t.listed:
                print(f"{t.name}\t{available(t) or 'ok'}\t{t.description}")
        return
    if len(argv) < 3 or argv[0] != "--many":
        sys.exit("usage: python -m fuzz.worker --many ROOT TARGET [TARGET ...] | --list")
    root, names = Path(argv[1]), argv[2:]
    from registration.cli_batch import die_with

    if os.environ.get("SCANREG_FUZZ_PARENT", "").isdigit():  # the runner, killed outright: this too
        die_with(int(os.environ["SCANREG_FUZZ_PARENT"]))
    from . import targets  # noqa: F401  (imported once, before the forks)

    me = os.getpid()
    for name in names:
        start = time.perf_counter()
        pid = os.fork()
        if pid == 0:
            die_with(me)  # (a forked child does not inherit it)
            _child(name, root / name)
        _, status = os.waitpid(pid, 0)
        code = os.waitstatus_to_exitcode(status)
        print(f"{name} {code} {time.perf_counter() - start:.2f}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
