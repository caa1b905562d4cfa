"""The project's exceptions: one root, a few kinds, messages that name the numbers involved."""

from __future__ import annotations

__all__ = [
    "ScanregError",
    "InvalidInputError",
    "DegenerateDataError",
    "NoConsensusError",
]


class ScanregError(Exception):
    """Root of every error raised by scanreg."""


class InvalidInputError(ScanregError, ValueError):
    """Input that cannot be used as given: wrong shape, non-finite values, bad parameter."""


class DegenerateDataError(InvalidInputError):
    """Data on which the model is not determined (e.g. collinear points for a plane)."""


class NoConsensusError(ScanregError):
    """The estimator ran but found no model with the required support."""
