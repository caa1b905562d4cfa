"""Base of every configuration object: pydantic, frozen, unknown keys refused, project errors."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import InvalidInputError

__all__ = ["Settings", "format_validation_error"]


def format_validation_error(exc: ValidationError, prefix: str = "") -> str:
    """One line naming each bad field, the rule it broke and the value given."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ())) or "value"
        msg = err.get("msg", "invalid")
        if err.get("type") == "extra_forbidden":
            parts.append(f"{prefix}{loc}: unknown option")
        elif err.get("type") == "value_error" and isinstance(err.get("ctx", {}).get("error"), InvalidInputError):
            parts.append(f"{prefix}{loc}: {err['ctx']['error']}")  # a nested section's own message
        elif "input" in err:
            parts.append(f"{prefix}{loc}: {msg[0].lower() + msg[1:]}, got {err['input']!r}")
        else:
            parts.append(f"{prefix}{loc}: {msg}")
    return "; ".join(parts)


class Settings(BaseModel):
    """A frozen pydantic model whose validation errors are :class:`InvalidInputError`."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            msg = f"invalid {type(self).__name__}: {format_validation_error(exc)}"
            raise InvalidInputError(msg) from None
