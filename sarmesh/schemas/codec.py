"""The one msgpack codec: models to bytes and back. Nothing else in sarmesh touches msgpack.

Wire form: a msgpack map of field name → value (tuples as arrays, bytes as bin, enums as their string
value), so any language with msgpack can read and write it without our code.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, TypeVar, cast, overload

import msgpack
from pydantic import BaseModel, TypeAdapter, ValidationError

from sarmesh.errors import DecodeError

M = TypeVar("M", bound=BaseModel)
T = TypeVar("T")

#: Payloads above this are refused before parsing: nothing in the protocol needs more.
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024


def encode(message: BaseModel) -> bytes:
    """Serialize a model to msgpack bytes."""
    return cast(bytes, msgpack.packb(message.model_dump(mode="python"), use_bin_type=True, default=_default))


def _default(obj: object) -> object:
    # StrEnum members are str already; anything else reaching here is a schema bug worth surfacing.
    raise TypeError(f"cannot encode {type(obj).__name__} in a sarmesh message")


def unpack(payload: bytes | bytearray | memoryview, key: str = "?") -> Any:
    """Parse msgpack without validating against a schema (for tools that inspect raw traffic)."""
    data = bytes(payload)
    if len(data) > MAX_PAYLOAD_BYTES:
        raise DecodeError(key, f"payload is {len(data)} bytes, limit {MAX_PAYLOAD_BYTES}")
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise DecodeError(key, f"not msgpack: {type(exc).__name__}: {exc}") from exc


@lru_cache(maxsize=64)
def _adapter(tp: Any) -> TypeAdapter[Any]:
    return TypeAdapter(tp)


@overload
def decode(tp: type[M], payload: bytes | bytearray | memoryview, key: str = "?") -> M: ...
@overload
def decode(tp: Any, payload: bytes | bytearray | memoryview, key: str = "?") -> Any: ...
def decode(tp: Any, payload: bytes | bytearray | memoryview, key: str = "?") -> Any:
    """Parse and validate a payload as ``tp`` (a model class or an annotated union).

    Raises :class:`DecodeError` with the key and a reason that shows the bad input.
    """
    data = unpack(payload, key)
    if not isinstance(data, dict):
        raise DecodeError(key, f"expected a map, got {type(data).__name__}")
    try:
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            return tp.model_validate(data)
        return _adapter(tp).validate_python(data)
    except ValidationError as exc:
        raise DecodeError(key, describe(exc)) from exc


def describe(exc: ValidationError, limit: int = 3) -> str:
    """A one-line summary of a validation error: where, what, and the offending value."""
    parts = []
    for err in exc.errors()[:limit]:
        loc = ".".join(str(p) for p in err["loc"]) or "<root>"
        value = repr(err.get("input"))
        if len(value) > 60:
            value = value[:57] + "..."
        parts.append(f"{loc}: {err['msg']} (got {value})")
    more = exc.error_count() - limit
    if more > 0:
        parts.append(f"and {more} more")
    return "; ".join(parts)
