"""``scanreg datasets``: list the dataset catalogue, show one manifest, download a dataset.

Mounted in :mod:`registration.cli` as ``app.add_typer(datasets_app, name="datasets")``. Bad input
and failed downloads raise :class:`~registration.errors.ScanregError` subclasses, which
``registration.cli.main`` turns into one line on stderr and exit code 2.
"""

from __future__ import annotations

import json
import os
import urllib.parse
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    DownloadColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeRemainingColumn,
    TransferSpeedColumn,
)
from rich.table import Table

from .checks import positive_number
from .data.catalogue import DatasetManifest, FileEntry, get_dataset, list_datasets
from .errors import InvalidInputError

__all__ = ["datasets_app"]

datasets_app = typer.Typer(
    no_args_is_help=True,
    add_completion=False,
    help="The catalogue of public registration datasets: list them, show one, download one.",
)


def _size(manifest: DatasetManifest) -> str:
    total = manifest.total_size
    if total is not None:
        return f"{total / 1e9:.2f} GB" if total >= 1e8 else f"{total / 1e6:.1f} MB"
    if manifest.manual_download:
        return "manual download"
    return manifest.approx_size or "unknown"


def _summary(manifest: DatasetManifest) -> dict[str, Any]:
    return manifest.model_dump(mode="json", by_alias=True) | {"total_size": manifest.total_size}


@datasets_app.command("list")
def list_command(
    as_json: Annotated[bool, typer.Option("--json", help="Print the manifests as one JSON array.")] = False,
) -> None:
    """List the datasets of the catalogue."""
    manifests = list_datasets()
    if as_json:
        typer.echo(json.dumps([_summary(m) for m in manifests], indent=2))
        return
    table = Table(title="scanreg dataset catalogue")
    for col in ("name", "title", "size", "license", "loader"):
        table.add_column(col, overflow="fold")
    for m in manifests:
        table.add_row(m.name, m.title, _size(m), m.license, m.loader)
    Console().print(table)


@datasets_app.command("info")
def info_command(
    name: Annotated[str, typer.Argument(help="Dataset name (see `scanreg datasets list`).")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the manifest as JSON.")] = False,
) -> None:
    """Show one dataset's manifest: files, layout, ground truth, tolerances, citation."""
    m = get_dataset(name)
    if as_json:
        typer.echo(json.dumps(_summary(m), indent=2))
        return
    console = Console()
    table = Table(title=m.title, show_header=False)
    table.add_row("name", m.name)
    table.add_row("homepage", m.homepage)
    table.add_row("loader", m.loader)
    table.add_row("size", _size(m))
    table.add_row("license", f"{m.license}: {m.license_note}" if m.license_note else m.license)
    table.add_row("tolerances", f"{m.tolerances.rotation_deg:g} deg / {m.tolerances.translation_m:g} m"
                  + (f" (or RMSE < {m.tolerances.rmse_m:g} m)" if m.tolerances.rmse_m else "")
                  + f"; {m.tolerances.source}")
    table.add_row("ground truth", " ".join(f"{m.ground_truth.format} {m.ground_truth.convention}".split()))
    table.add_row("layout", m.layout.tree.strip())
    table.add_row("files", "\n".join(f.url for f in m.files) or "(manual download)")
    table.add_row("verified", "yes" if m.verified else f"no: {' '.join(m.verification.split())}")
    console.print(table)
    console.print(m.citation, markup=False, highlight=False)


@datasets_app.command("fetch")
def fetch_command(
    name: Annotated[str, typer.Argument(help="Dataset name (see `scanreg datasets list`).")],
    root: Annotated[Path | None, typer.Option(
        help="Cache folder (default: $SCANREG_DATA, else $XDG_CACHE_HOME/scanreg, else ~/.cache/scanreg).",
    )] = None,
    mirror: Annotated[str | None, typer.Option(
        help="Mirror base URL: files are fetched from <mirror>/<name>/<path> (default: $SCANREG_MIRROR).",
    )] = None,
    only: Annotated[list[str] | None, typer.Option(help="Fetch only the files whose path matches this "
                                                        "glob pattern (repeatable).")] = None,
    timeout: Annotated[float, typer.Option(help="Seconds a connection may stall.")] = 30.0,
    retries: Annotated[int, typer.Option(help="Resumptions of an interrupted transfer.")] = 3,
    keep_archives: Annotated[bool, typer.Option(help="Keep archives after unpacking them.")] = False,
) -> None:
    """Download dataset NAME into the cache (resuming partial downloads) and print its folder."""
    from .data.fetch import MIRROR_ENV, fetch

    positive_number(timeout, "--timeout")
    if mirror is not None:
        _check_mirror(mirror, "--mirror")
    elif os.environ.get(MIRROR_ENV):
        _check_mirror(os.environ[MIRROR_ENV], f"${MIRROR_ENV}")
    manifest = get_dataset(name)
    stderr = Console(stderr=True)
    columns = (TextColumn("{task.description}"), BarColumn(), DownloadColumn(), TransferSpeedColumn(),
               TimeRemainingColumn())
    bar = Progress(*columns, console=stderr, transient=False)
    task: list[TaskID] = []

    def on_file(entry: FileEntry, index: int, count: int) -> None:
        if not bar.live.is_started:  # drawn from the first file on: bad options print their error alone
            bar.start()
        task.append(bar.add_task(escape(f"[{index + 1}/{count}] {entry.path}"), total=entry.size))

    def progress(done: int, total: int | None) -> None:
        if task:
            bar.update(task[-1], completed=done, total=total)

    try:
        folder = fetch(manifest, root, progress=progress, on_file=on_file, timeout=timeout, retries=retries,
                       mirror=mirror, only=only or None, keep_archives=keep_archives)
    except BaseException:
        bar.live.transient = True  # wiped (and never printed off a terminal): the error line stands alone
        bar.live.stop()  # not bar.stop(), which ends with a blank line off a terminal
        raise
    if bar.live.is_started:
        bar.stop()
    typer.echo(str(folder))


def _check_mirror(url: str, option: str) -> None:
    """Refuse a mirror base URL that fetching cannot use: unparsable, not http, https or file."""
    if not url:
        return  # empty: the upstream addresses
    try:
        parts = urllib.parse.urlsplit(url)
        parts.port  # noqa: B018 - parses the port: ValueError for a bad one
    except ValueError as exc:
        msg = f"{option} {url!r} is not a URL ({exc})"
        raise InvalidInputError(msg) from None
    scheme = parts.scheme.lower()
    if scheme not in ("http", "https", "file"):
        msg = f"{option} {url!r} must be an http://, https:// or file:// URL"
        raise InvalidInputError(msg)
    if scheme != "file" and not parts.hostname:
        msg = f"{option} {url!r} names no host"
        raise InvalidInputError(msg)
