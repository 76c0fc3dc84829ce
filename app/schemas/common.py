"""Shared field types and the timestamp parser of the API."""

from __future__ import annotations

import math
from datetime import UTC, datetime
from typing import Annotated, Any

from pydantic import BeforeValidator, ConfigDict, Field


def _finite(value: Any) -> Any:
    if isinstance(value, float | int) and not isinstance(value, bool) and not math.isfinite(value):
        raise ValueError("must be a finite number")
    if isinstance(value, str) and value.strip().lower() in {
        "nan",
        "inf",
        "-inf",
        "+inf",
        "infinity",
    }:
        raise ValueError("must be a finite number")
    return value


Finite = Annotated[float, BeforeValidator(_finite), Field(allow_inf_nan=False)]
INPUT = ConfigDict(extra="forbid", str_strip_whitespace=True)


def parse_timestamp(value: Any) -> datetime:
    """UTC ISO 8601 string or unix seconds -> aware UTC datetime."""
    if isinstance(value, datetime):
        return value if value.tzinfo else value.replace(tzinfo=UTC)
    if isinstance(value, bool):
        raise ValueError("timestamp must be unix seconds or ISO 8601")
    if isinstance(value, int | float):
        if not math.isfinite(value) or not 0 <= value < 1e11:
            raise ValueError("unix timestamp out of range")
        return datetime.fromtimestamp(float(value), UTC)
    if isinstance(value, str):
        try:
            return parse_timestamp(float(value))  # unix seconds sent as text (query strings)
        except ValueError:
            pass
        try:
            dt = datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError as exc:
            raise ValueError("timestamp must be unix seconds or ISO 8601") from exc
        return dt if dt.tzinfo else dt.replace(tzinfo=UTC)
    raise ValueError("timestamp must be unix seconds or ISO 8601")


Timestamp = Annotated[datetime, BeforeValidator(parse_timestamp)]
