"""The project's exceptions: one root, a few kinds, messages that name the numbers involved."""

from __future__ import annotations

__all__ = [
    "ScanregError",
    "InvalidInputError",
    "DegenerateDataError",
    "NoConsensusError",
    "raise_interrupt",
]


class ScanregError(Exception):
    """Root of every error raised by scanreg."""


class InvalidInputError(ScanregError, ValueError):
    """Input that cannot be used as given: wrong shape, non-finite values, bad parameter."""


class DegenerateDataError(InvalidInputError):
    """Data on which the model is not determined (e.g. collinear points for a plane)."""


class NoConsensusError(ScanregError):
    """The estimator ran but found no model with the required support."""


def raise_interrupt(exc: BaseException) -> None:
    """Raise the :class:`KeyboardInterrupt` that ``exc`` was made from, if it was made from one.

    A signal handler's exception is raised wherever the main thread is, and code that calls
    back into Python from C can turn it into another error: numba's dispatcher raises
    ``SystemError("... returned a result with an exception set")`` with it as the cause. A
    catch-all that reports failures would report a Ctrl-C as one, and carry on.
    """
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            raise e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
