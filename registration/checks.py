"""Argument checks shared by the stages, raising :class:`InvalidInputError` with the value given."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .errors import InvalidInputError

__all__ = ["positive_number", "integer_at_least", "existing_file"]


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
