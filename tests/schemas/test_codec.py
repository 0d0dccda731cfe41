"""The codec round-trips every sample and refuses garbage with a typed error that names the key."""

from __future__ import annotations

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sarmesh.errors import DecodeError
from sarmesh.schemas import Detection3D, TaskCommand, TaskRequest, Telemetry, decode, encode
from sarmesh.schemas.samples import samples

SAMPLES = samples()


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_every_sample_round_trips_through_msgpack(name: str) -> None:
    msg = SAMPLES[name]
    assert decode(type(msg), encode(msg), "k") == msg


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_every_sample_round_trips_through_json(name: str) -> None:
    msg = SAMPLES[name]
    assert type(msg).model_validate_json(msg.model_dump_json()) == msg


def test_task_command_union_is_tagged_by_op() -> None:
    req = SAMPLES["TaskRequestGoto"]
    cancel = SAMPLES["TaskCancel"]
    assert isinstance(decode(TaskCommand, encode(req), "k"), TaskRequest)
    assert decode(TaskCommand, encode(cancel), "k") == cancel


def test_wire_form_is_a_plain_map_a_third_party_can_read() -> None:
    raw = msgpack.unpackb(encode(SAMPLES["Telemetry"]), raw=False)
    assert raw["robot_id"] == "segway-1"
    assert raw["pose"]["x_m"] == 3.5
    assert raw["mode"] == "executing"
    assert raw["schema_version"] == 1


@pytest.mark.parametrize(
    "payload",
    [b"", b"\xc1", b"\x93\x01\x02\x03", msgpack.packb("hello"), msgpack.packb({"robot_id": 5}), b"\xff" * 40],
)
def test_garbage_raises_decode_error_with_key(payload: bytes) -> None:
    with pytest.raises(DecodeError) as info:
        decode(Telemetry, payload, "sarmesh/m/robots/r1/telemetry")
    assert info.value.key == "sarmesh/m/robots/r1/telemetry"
    assert info.value.reason


def test_validation_error_shows_the_bad_field_and_value() -> None:
    raw = SAMPLES["Telemetry"].model_dump()
    raw["battery_frac"] = 7.5
    with pytest.raises(DecodeError, match=r"battery_frac.*7\.5"):
        decode(Telemetry, msgpack.packb(raw), "k")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_numbers_are_refused(bad: float) -> None:
    raw = SAMPLES["Telemetry"].model_dump()
    raw["pose"]["x_m"] = bad
    with pytest.raises(DecodeError, match="pose.x_m"):
        decode(Telemetry, msgpack.packb(raw), "k")


def test_unknown_fields_and_future_versions_are_refused() -> None:
    raw = SAMPLES["Detection3D"].model_dump()
    with pytest.raises(DecodeError, match="colour: Extra inputs"):
        decode(Detection3D, msgpack.packb({**raw, "colour": "red"}), "k")
    with pytest.raises(DecodeError, match="schema_version"):
        decode(Detection3D, msgpack.packb({**raw, "schema_version": 2}), "k")


def test_oversized_payload_is_refused_before_parsing() -> None:
    with pytest.raises(DecodeError, match="limit"):
        decode(Telemetry, b"\x00" * (16 * 1024 * 1024 + 1), "k")


def test_models_are_frozen() -> None:
    t = SAMPLES["Telemetry"]
    assert isinstance(t, Telemetry)
    with pytest.raises(Exception, match="frozen"):
        t.battery_frac = 0.1  # type: ignore[misc]


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_escape_as_anything_but_decode_error(data: bytes) -> None:
    try:
        decode(TaskCommand, data, "k")
    except DecodeError:
        pass
