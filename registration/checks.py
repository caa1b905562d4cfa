"""Argument checks shared by the stages, raising :class:`InvalidInputError` with the value given."""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InvalidInputError

__all__ = ["positive_number", "integer_at_least", "existing_file", "output_file"]


def positive_number(value: Any, name: str) -> float:
    """``value`` as a positive finite float."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        msg = f"{name} must be a number, got {type(value).__name__}"
        raise InvalidInputError(msg) from None
    except OverflowError:  # an integer past float64
        msg = f"{name} must be positive and finite, got an integer of {len(str(abs(value)))} digits"
        raise InvalidInputError(msg) from None
    if not math.isfinite(v) or v <= 0.0:
        msg = f"{name} must be positive and finite, got {v}"
        raise InvalidInputError(msg)
    return v


def integer_at_least(value: Any, name: str, minimum: int = 1) -> int:
    """``value`` as an int of at least ``minimum`` (bools refused)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        msg = f"{name} must be an integer >= {minimum}, got {value!r}"
        raise InvalidInputError(msg)
    return int(value)


def existing_file(path: str | Path) -> Path:
    """``path`` as a Path to an existing regular file."""
    p = Path(path)
    if not p.exists():
        msg = f"{p}: no such file"
        raise InvalidInputError(msg)
    if not p.is_file():
        msg = f"{p}: not a file"
        raise InvalidInputError(msg)
    return p


def output_file(out: Path, inputs: Mapping[Path, str], what: str) -> None:
    """Refuse an ``--out`` that is a folder, that exists and cannot be written, or that is one
    of ``inputs`` (each path with how to name it; a link to it counts): writing ``what`` there
    would destroy it. Checked before any work, so that a run does not end in a lost result."""
    if out.is_dir():
        msg = f"--out {out} is a folder; give a file for {what}"
        raise InvalidInputError(msg)
    try:
        st = out.stat()
    except OSError:  # nothing there yet: its folder must take it
        folder = out.parent
        if not folder.is_dir():
            msg = f"--out {out}: folder {folder} does not exist"
            raise InvalidInputError(msg) from None
        if not os.access(folder, os.W_OK | os.X_OK):
            msg = f"--out {out}: folder {folder} is not writable"
            raise InvalidInputError(msg) from None
        return
    if not os.access(out, os.W_OK):
        msg = f"--out {out} is not writable"
        raise InvalidInputError(msg)
    for path, name in inputs.items():
        try:
            other = path.stat()
        except OSError:
            continue
        if (other.st_dev, other.st_ino) == (st.st_dev, st.st_ino):
            msg = f"--out {out} is {name} ({path}): writing {what} would destroy it"
            raise InvalidInputError(msg)
