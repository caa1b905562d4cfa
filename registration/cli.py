"""The ``scanreg`` command line. The only place (with the service) that prints or exits.

Bad input or usage: one line on stderr, exit code 2, no traceback.
"""

from __future__ import annotations

import contextlib
import enum
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from .errors import InvalidInputError, NoConsensusError, ScanregError, raise_interrupt

app = typer.Typer(
    name="scanreg",
    help="Point-cloud registration and robust model fitting.",
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)

EXIT_NO_RESULT = 3

RerunFile = Annotated[Path | None, typer.Option("--rerun", help="Write a rerun recording (.rrd) of every stage here.")]
RerunUrl = Annotated[str | None, typer.Option(
    "--rerun-connect", help="Stream every stage to a rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy.")]


def _check_rerun(save: Path | None, connect: str | None) -> None:
    """Refuse, before any work, a rerun sink that cannot be used: both options given, a folder or
    a missing folder for ``--rerun``, a malformed or unreachable ``--rerun-connect`` URL."""
    if save is not None and connect is not None:
        raise typer.BadParameter("give one of --rerun FILE and --rerun-connect URL")
    if save is not None:
        if save.is_dir():
            msg = f"--rerun {save} is a folder; give a file for the recording (.rrd)"
            raise InvalidInputError(msg)
        if not save.parent.is_dir():
            msg = f"--rerun {save}: folder {save.parent} does not exist"
            raise InvalidInputError(msg)
        if not os.access(save if save.exists() else save.parent, os.W_OK):
            msg = f"--rerun {save}: permission denied"
            raise InvalidInputError(msg)
    if connect is not None:
        from .visualize import check_viewer_url

        check_viewer_url(connect, "--rerun-connect")


@contextlib.contextmanager
def _recording(save: Path | None, connect: str | None, layout: str = "registration") -> Iterator[Any]:
    """The rerun visualiser the options ask for (None without either), closed on leaving; rerun's
    own failures (a file it cannot create, a viewer it cannot reach) become
    :class:`InvalidInputError` naming the file or the URL. Call :func:`_check_rerun` first."""
    if save is None and connect is None:
        yield None
        return
    # rerun's Rust logger would print lines of its own beside the one error line (RUST_LOG=warn
    # shows them); the caller's setting is kept, and restored after
    previous = os.environ.get("RUST_LOG")
    os.environ.setdefault("RUST_LOG", "off")
    try:
        from .visualize import rerun_visualizer

        sink = f"--rerun {save}" if save is not None else f"--rerun-connect {connect}"
        try:
            vis = rerun_visualizer(save=save, connect=connect, layout=layout, check=False)  # _check_rerun did
        except RuntimeError as exc:
            msg = f"{sink}: {_line(exc)}"
            raise InvalidInputError(msg) from None
        try:
            yield vis
        except BaseException:
            with contextlib.suppress(RuntimeError):  # the error in flight is the one to report
                vis.close()
            raise
        try:
            vis.close()
        except RuntimeError as exc:
            msg = f"{sink}: the recording failed ({_line(exc)})"
            raise InvalidInputError(msg) from None
    finally:
        if previous is None:
            os.environ.pop("RUST_LOG", None)
        else:
            os.environ["RUST_LOG"] = previous


class ModelName(str, enum.Enum):
    plane = "plane"
    line = "line"
    sphere = "sphere"


class MethodName(str, enum.Enum):
    ransac = "ransac"
    msac = "msac"
    mlesac = "mlesac"
    lmeds = "lmeds"


def _jsonable(model: Any) -> Any:
    if isinstance(model, tuple):
        return [_jsonable(m) for m in model]
    return np.asarray(model).tolist()


def _describe(kind: str, model: Any) -> str:
    if kind == "plane":
        a, b, c, d = model
        return f"{a:+.6f} x {b:+.6f} y {c:+.6f} z {d:+.6f} = 0"
    if kind == "line":
        point, direction = model
        return f"point {np.array2string(point, precision=6)}  direction {np.array2string(direction, precision=6)}"
    cx, cy, cz, r = model
    return f"centre ({cx:.6f}, {cy:.6f}, {cz:.6f})  radius {r:.6f}"


@app.command()
def fit(
    model: Annotated[ModelName, typer.Argument(help="Model to fit.")],
    file: Annotated[Path, typer.Argument(help="Points: .npy, .ply, .pcd, KITTI .bin, .las/.laz, .xyz/.txt/.pts.")],
    threshold: Annotated[float | None, typer.Option(help="Inlier distance (not needed for lmeds).")] = None,
    method: Annotated[MethodName, typer.Option(help="Scoring.")] = MethodName.msac,
    confidence: Annotated[float, typer.Option(help="Probability of finding the model.")] = 0.999,
    max_iterations: Annotated[int, typer.Option(help="Hypotheses at most.")] = 100_000,
    seed: Annotated[int | None, typer.Option(help="Random seed (reproducible runs).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    rerun: RerunFile = None,
    rerun_connect: RerunUrl = None,
) -> None:
    """Fit a plane, line or sphere robustly to the points of FILE."""
    from . import fitting
    from .io import read_points
    from .robust import warmup

    if threshold is None and method is not MethodName.lmeds:
        raise typer.BadParameter(f"--threshold is required with --method {method.value}")
    _check_rerun(rerun, rerun_connect)
    pts = read_points(file)
    warmup()  # load the compiled kernels first, so that the time reported is the fit's
    fn = {"plane": fitting.fit_plane, "line": fitting.fit_line, "sphere": fitting.fit_sphere}[model.value]
    with _recording(rerun, rerun_connect, layout="fit") as vis:
        res = fn(pts, threshold, method=method.value, confidence=confidence, max_iterations=max_iterations,
                 seed=seed)
        if vis is not None:
            vis.model_fit(model.value, pts, res)
    if as_json:
        out = {"model_type": model.value, "model": _jsonable(res.model), "num_points": int(pts.shape[0])}
        out.update(res.summary())
        typer.echo(json.dumps(out))
        return
    console = Console()
    table = Table(title=f"{model.value} fit of {file.name} ({pts.shape[0]:,} points)", show_header=False)
    table.add_row("model", _describe(model.value, res.model))
    table.add_row("inliers", f"{res.num_inliers:,} ({100 * res.num_inliers / pts.shape[0]:.1f} %)")
    table.add_row("iterations", f"{res.num_iterations:,} (stopped: {res.stop_reason.value})")
    table.add_row("rejected early", f"{res.num_verify_rejected:,} by {res.verifier}")
    table.add_row("time", f"{res.elapsed * 1e3:.1f} ms")
    console.print(table)


@app.command()
def align(
    source: Annotated[Path, typer.Argument(help="Source scan (moved into the target frame).")],
    target: Annotated[Path, typer.Argument(help="Target scan.")],
    voxel_size: Annotated[float | None, typer.Option(help="Voxel size in scan units (default: chosen from the scans).")] = None,
    seed: Annotated[int, typer.Option(help="Random seed (reproducible runs).")] = 0,
    init: Annotated[Path | None, typer.Option(help="Initial guess of T_target_source, a 4x4 text matrix.")] = None,
    out: Annotated[Path | None, typer.Option(
        help="Write the 4x4 result here, only when it is trusted (exit code 0); otherwise the file is left as it was.",
    )] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    rerun: RerunFile = None,
    rerun_connect: RerunUrl = None,
) -> None:
    """Find the rigid transform that maps SOURCE into the frame of TARGET.

    Exit code 0: a trustworthy alignment; 3: the registration ran but found none (--out is then
    not written; --json still prints the untrusted result); 2: bad input.
    """
    from .checks import output_file
    from .io import read_points
    from .pipeline import RegistrationConfig, register
    from .poses import read_pose, write_pose
    from .robust import warmup

    cfg = RegistrationConfig(voxel_size=voxel_size, seed=seed)
    _check_rerun(rerun, rerun_connect)
    if out is not None:
        output_file(out, {source: "the source scan", target: "the target scan"}, "the 4x4 result")
    t_init = read_pose(init) if init is not None else None
    src = read_points(source)
    tgt = read_points(target)
    warmup()
    with _recording(rerun, rerun_connect) as vis:
        res = register(src, tgt, cfg, init=t_init, visualizer=vis)
    if out is not None and res.success:  # an untrusted matrix never replaces what the file held
        write_pose(out, res.transformation)
    if as_json:
        typer.echo(json.dumps(res.to_json()))
    else:
        console = Console()
        table = Table(title=f"{source.name} -> {target.name}", show_header=False)
        table.add_row("success", "yes" if res.success else f"no ({res.diagnostics.get('failure', '')})")
        table.add_row("transformation", np.array2string(np.asarray(res.transformation), precision=5, suppress_small=True))
        table.add_row("fitness / rmse", f"{res.fitness:.3f} / {res.inlier_rmse:.4f}")
        table.add_row("inliers", f"{res.num_inliers} of {res.num_correspondences} correspondences")
        table.add_row("voxel size", f"{res.diagnostics.get('voxel_size', float('nan')):.4g}")
        table.add_row("time", ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in res.timings.items()))
        console.print(table)
    if not res.success:
        raise typer.Exit(EXIT_NO_RESULT)


@app.command()
def demo(
    seed: Annotated[int, typer.Option(help="Seed of the simulated scenes and displacements.")] = 7,
    rerun: RerunFile = None,
    rerun_connect: RerunUrl = None,
) -> None:
    """Register simulated LiDAR scans (the embedded default: no download).

    A spinning 64-beam sensor drives through a procedural street (ground with slope, buildings,
    walls, poles, cars, trees); two of its scans, 10 m apart and the source moved by a random
    rigid motion (any rotation), are registered, and so are two scans of a furnished room. Each
    result is printed next to the truth. ``--rerun`` records the street registration."""
    from . import fitting
    from .pairs import displaced, pose_errors
    from .pipeline import RegistrationConfig, register
    from .robust import warmup
    from .simulator import simulated_pair

    _check_rerun(rerun, rerun_connect)
    console = Console()
    t0 = time.perf_counter()
    compile_s = warmup()
    console.print(f"[dim]engine ready in {compile_s:.2f} s (numba compile or cache load)[/dim]")
    table = Table(title="registration of simulated scans, source moved by a random rigid motion")
    for col in ("scene", "points", "start rot.", "trusted", "rot. error", "trans. error", "fitness", "time"):
        table.add_column(col)
    simulated: list[str] = []
    with _recording(rerun, rerun_connect) as vis:
        scenes: tuple[tuple[str, Literal["outdoor", "indoor"], float, float], ...] = (
            ("street, 10 m apart", "outdoor", 10.0, 0.02), ("room, 1 m apart", "indoor", 1.0, 0.005))
        for i, (label, env, baseline, noise) in enumerate(scenes):
            t_sim = time.perf_counter()
            pair = simulated_pair(seed + i, environment=env, baseline=baseline, noise=noise)
            t_sim = time.perf_counter() - t_sim
            moved, t_true = displaced(pair, np.random.default_rng(seed + i))
            reg = register(moved, pair.target, RegistrationConfig(seed=seed), visualizer=vis if i == 0 else None)
            # judged in the scan's own frame: the displacement moved its origin far off
            r_err, t_err = pose_errors(np.asarray(reg.transformation), t_true, pair.T_target_source)
            start = _angle_deg((t_true @ np.linalg.inv(pair.T_target_source))[:3, :3])
            unit = "m" if env == "outdoor" else "cm"
            t_err *= 1.0 if env == "outdoor" else 100.0
            table.add_row(label, f"{moved.shape[0] // 1000}k / {pair.target.shape[0] // 1000}k", f"{start:.0f} deg",
                          "yes" if reg.success else "[red]no[/red]", f"{r_err:.3f} deg", f"{t_err:.3f} {unit}",
                          f"{reg.fitness:.2f}", f"{reg.timings['total'] * 1e3:.0f} ms")
            simulated.append(f"{label}: {t_sim:.1f} s")
            if i == 0:
                street = pair
    console.print(table)
    console.print(f"[dim]scans simulated (Open3D ray casting): {'; '.join(simulated)}[/dim]")
    ground = fitting.fit_plane(street.target, 0.1, seed=seed)
    console.print(f"ground plane of the street's target scan: normal {np.array2string(ground.model[:3], precision=3)}, "
                  f"{ground.num_inliers:,} of {street.target.shape[0]:,} points, {ground.elapsed * 1e3:.0f} ms")
    console.print(f"[dim]demo done in {time.perf_counter() - t0:.1f} s[/dim]")


def _angle_deg(r: Any) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))))


from .cli_batch import batch as _batch  # noqa: E402
from .cli_bench import bench as _bench  # noqa: E402
from .cli_service import call as _call  # noqa: E402
from .cli_service import serve as _serve  # noqa: E402

app.command("batch")(_batch)
app.command("bench")(_bench)
app.command("serve")(_serve)
app.command("call")(_call)


def _line(msg: object) -> str:
    return " ".join(str(msg).split())


from .cli_datasets import datasets_app as _datasets_app  # noqa: E402

app.add_typer(_datasets_app, name="datasets")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the console script: run a command, map errors to exit codes."""
    prog = "scanreg"
    try:
        rv = app(args=argv, prog_name=prog, standalone_mode=False)
    except typer.Exit as exc:
        return int(exc.exit_code)
    except typer.Abort:
        print(f"{prog}: aborted", file=sys.stderr)
        return 130
    except typer.TyperException as exc:  # usage errors: bad option, bad value, unknown command
        text = exc.format_message() if hasattr(exc, "format_message") else str(exc)
        # click's "no arguments: show the help" is a usage error with no message
        print(f"{prog}: error: {_line(text) or 'missing command (the help above lists them)'}", file=sys.stderr)
        return 2
    except NoConsensusError as exc:
        print(f"{prog}: no result: {_line(exc)}", file=sys.stderr)
        return EXIT_NO_RESULT
    except ScanregError as exc:
        print(f"{prog}: error: {_line(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"{prog}: error: {_line(exc)}", file=sys.stderr)
        return 2
    except SystemError as exc:  # a Ctrl-C that compiled code turned into another error
        try:
            raise_interrupt(exc)
        except KeyboardInterrupt:
            print(f"{prog}: aborted", file=sys.stderr)
            return 130
        raise
    return int(rv) if isinstance(rv, int) else 0


def run() -> None:  # pragma: no cover - console script
    sys.exit(main())
