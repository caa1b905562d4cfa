"""Base of every configuration object: pydantic, frozen, unknown keys refused, project errors."""

from __future__ import annotations

from typing import Any, Self

from pydantic import BaseModel, ConfigDict, ValidationError

from .errors import InvalidInputError

__all__ = ["Settings", "format_validation_error"]


def _shown(value: Any) -> str:
    """``repr(value)``, a huge integer as its size, anything else cut at 80 characters."""
    if isinstance(value, int) and not isinstance(value, bool) and abs(value) >= 10**30:
        return f"an integer of {len(str(abs(value)))} digits"
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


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
            parts.append(f"{prefix}{loc}: {msg[0].lower() + msg[1:]}, got {_shown(err['input'])}")
        else:
            parts.append(f"{prefix}{loc}: {msg}")
    return "; ".join(parts)


class Settings(BaseModel):
    """A frozen pydantic model whose validation errors are :class:`InvalidInputError`."""

    # (no inf or NaN in any float field: a voxel size or a deadline of inf is a mistake, not a setting)
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, allow_inf_nan=False)

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            msg = f"invalid {type(self).__name__}: {format_validation_error(exc)}"
            raise InvalidInputError(msg) from None

    # pydantic's other constructors raise the same error (validating a dict calls __init__, whose
    # error pydantic wraps: that one is raised as it is)

    @classmethod
    def model_validate(cls, obj: Any, **kwargs: Any) -> Self:
        try:
            return super().model_validate(obj, **kwargs)
        except ValidationError as exc:
            raise _invalid(cls, exc) from None

    @classmethod
    def model_validate_json(cls, json_data: str | bytes | bytearray, **kwargs: Any) -> Self:
        try:
            return super().model_validate_json(json_data, **kwargs)
        except ValidationError as exc:
            raise _invalid(cls, exc) from None

    @classmethod
    def model_validate_strings(cls, obj: Any, **kwargs: Any) -> Self:
        try:
            return super().model_validate_strings(obj, **kwargs)
        except ValidationError as exc:
            raise _invalid(cls, exc) from None


def _invalid(cls: type[BaseModel], exc: ValidationError) -> InvalidInputError:
    """The InvalidInputError for a failed validation of ``cls``: the one its ``__init__`` raised,
    if that is what pydantic reports, else one naming every bad field."""
    errors = exc.errors()
    inner = errors[0].get("ctx", {}).get("error") if len(errors) == 1 and not errors[0].get("loc") else None
    if isinstance(inner, InvalidInputError):
        return inner
    return InvalidInputError(f"invalid {cls.__name__}: {format_validation_error(exc)}")
