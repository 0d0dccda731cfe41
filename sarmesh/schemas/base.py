"""Base model and shared field types for every sarmesh message."""

from __future__ import annotations

import re
from typing import Annotated, Final, Literal

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

SCHEMA_VERSION: Final = 1

#: Ids that appear inside key expressions. Kept in one place: middleware.keys validates with the same rule.
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$"
ID_RE = re.compile(ID_PATTERN)

Id = Annotated[str, StringConstraints(pattern=ID_PATTERN)]
Frac = Annotated[float, Field(ge=0.0, le=1.0)]
NonNegInt = Annotated[int, Field(ge=0)]
#: Finite floats for config sections (messages are finite through Message's config; sections say it per field).
PosFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
StampMs = Annotated[int, Field(ge=0, description="milliseconds since the Unix epoch")]
Text = Annotated[str, StringConstraints(max_length=512)]


class Message(BaseModel):
    """Frozen, closed, finite: unknown fields, NaN and infinity are rejected at the boundary."""

    model_config = ConfigDict(
        frozen=True,
        extra="forbid",
        allow_inf_nan=False,
        strict=False,
        ser_json_bytes="base64",
        val_json_bytes="base64",
    )

    schema_version: Literal[1] = SCHEMA_VERSION


class Value(BaseModel):
    """A nested value (no schema_version of its own; it travels inside a Message)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False, strict=False)
