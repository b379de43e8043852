"""HTTP schemas shared by every service: the uniform error body and the health response.

Every 4xx/5xx response of a dreamctl service has the body :class:`ErrorBody`::

    {"error": {"status": 422, "code": "validation_error", "field": "body.constraints.0.frame",
               "message": "body.constraints.0.frame: Input should be a valid integer", "details": [...]}}

Clients branch on ``code`` (stable, snake_case) and show ``message``; ``field`` names the input
at fault (dotted location, or the field an :class:`~protos.errors.InvalidInput` named).

Numbers in requests are finite and bounded: every float field of a request schema is a
:data:`FiniteFloat` (or sits in a model whose config sets ``allow_inf_nan=False``) with bounds, so
``1e999`` (which Python's ``json`` reads as ``inf``), ``Infinity`` and ``NaN`` get a 422 naming the
field. Free-form JSON objects that are validated later (format options, filter parameters) are
:data:`FiniteJsonObject`: a non-finite number anywhere inside is refused up front, naming its key.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

__all__ = [
    "DEVICE_PATTERN",
    "ErrorBody",
    "ErrorInfo",
    "FiniteFloat",
    "FiniteJsonObject",
    "Health",
    "non_finite_key",
]

DEVICE_PATTERN = r"^(cpu|cuda(:(0|[1-9][0-9]?))?)$"
"""A torch device every service takes (settings, CLI options, request fields): ``cpu``, ``cuda``,
``cuda:N`` (``services.common.devices.torch_device`` checks the machine has it)."""

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
"""A float that must be finite: ``inf``, ``-inf`` and ``NaN`` fail validation (422 naming the field)."""


def non_finite_key(value: Any, where: str = "") -> str | None:
    """Dotted key of the first non-finite float inside a JSON value, or None when all are finite.

    Args:
        value: A decoded JSON value (dicts, lists, numbers, strings, ...).
        where: Prefix of the returned key.

    Returns:
        ``where`` extended by the keys / indices leading to the first ``inf`` or ``NaN``.
    """
    if isinstance(value, float):
        return None if math.isfinite(value) else where
    if isinstance(value, Mapping):
        items: Sequence[tuple[Any, Any]] = list(value.items())
    elif isinstance(value, list | tuple):
        items = list(enumerate(value))
    else:
        return None
    for key, item in items:
        found = non_finite_key(item, f"{where}.{key}" if where else str(key))
        if found is not None:
            return found
    return None


def _all_finite(value: dict[str, Any]) -> dict[str, Any]:
    key = non_finite_key(value)
    if key is not None:
        raise ValueError(f"{key} must be a finite number")
    return value


FiniteJsonObject = Annotated[dict[str, Any], AfterValidator(_all_finite)]
"""A free-form JSON object without ``inf`` or ``NaN`` anywhere inside (validated further later)."""


class ErrorInfo(BaseModel):
    """What went wrong with one request."""

    model_config = ConfigDict(extra="forbid")

    status: int = Field(ge=400, le=599)
    """The HTTP status code, repeated for clients that only keep the body."""
    code: str
    """Stable machine-readable reason, e.g. ``validation_error``, ``unauthorized``, ``not_found``."""
    message: str
    """Human-readable explanation: which input and why."""
    field: str | None = None
    """Dotted location of the offending input (``body.constraints.0.frame``), if one is at fault."""
    details: list[dict[str, Any]] = Field(default_factory=list)
    """Further items, e.g. every validation error as ``{"field", "message", "type"}``."""


class ErrorBody(BaseModel):
    """The body of every error response."""

    model_config = ConfigDict(extra="forbid")

    error: ErrorInfo
    """The error."""


class Health(BaseModel):
    """Body of ``GET /healthz``."""

    status: Literal["ok", "unavailable"]
    """``ok`` (HTTP 200) when the service and its readiness check pass, else ``unavailable`` (503)."""
    service: str
    """The service's name."""
