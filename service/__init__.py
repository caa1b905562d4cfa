"""scanreg's zenoh service and client (built in a later issue)."""

from __future__ import annotations

__all__: list[str] = []
