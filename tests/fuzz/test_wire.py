"""The wire decoders on any bytes and any msgpack-structured value: valid samples or
ProtocolError, never anything else (bench/fuzz.py runs the same at 1e6 cases)."""
import math
from unittest import mock

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service import protocol
from service.samples import MAX_BEARINGS_PER_FRAME, BearingFrame, ImuSample, Limits

from .strategies import bearing_objects, bearing_payloads, imu_objects, imu_payloads, values

FAST = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def valid_imu(out):
    assert isinstance(out, list) and 1 <= len(out) <= protocol.MAX_IMU_BATCH
    for s in out:
        assert isinstance(s, ImuSample)
        assert all(type(v) is float and math.isfinite(v) for v in (s.t, s.wz, s.fx, s.fy))
        Limits().check(s)
    assert protocol.decode_imu(protocol.encode_imu(out)) == out


def valid_frame(f):
    assert isinstance(f, BearingFrame)
    assert math.isfinite(f.t) and math.isfinite(f.pan)
    assert f.sigma is None or (math.isfinite(f.sigma) and f.sigma > 0)
    assert len(f.obs) <= MAX_BEARINGS_PER_FRAME
    ids = [i for i, _ in f.obs]
    assert len(set(ids)) == len(ids)
    for i, z in f.obs:
        assert type(i) is int and 0 <= i < 2**63
        assert type(z) is float and math.isfinite(z) and abs(z) <= math.pi + 1e-9
    Limits().check(f)
    assert protocol.decode_bearings(protocol.encode_bearings(f)) == f


def imu_or_protocol_error(payload):
    try:
        out = protocol.decode_imu(payload)
    except protocol.ProtocolError as e:
        assert e.reason
        return
    valid_imu(out)


def bearings_or_protocol_error(payload):
    try:
        out = protocol.decode_bearings(payload)
    except protocol.ProtocolError as e:
        assert e.reason
        return
    valid_frame(out)


@FAST
@given(st.binary(max_size=200))
def test_any_bytes(payload):
    imu_or_protocol_error(payload)
    bearings_or_protocol_error(payload)


@FAST
@given(imu_payloads)
def test_imu_structured(payload):
    imu_or_protocol_error(payload)


@FAST
@given(bearing_payloads)
def test_bearings_structured(payload):
    bearings_or_protocol_error(payload)


@FAST
@given(st.one_of(imu_objects, bearing_objects, values), st.booleans())
def test_float32_and_raw_string_encodings(obj, single):
    try:
        payload = msgpack.packb(obj, use_bin_type=False, use_single_float=single)
    except OverflowError:  # a double beyond float32's range cannot be packed as one
        return
    imu_or_protocol_error(payload)
    bearings_or_protocol_error(payload)


@FAST
@given(bearing_payloads, st.sampled_from([None, 0.0, -0.0, 0.5, math.nan, math.inf, 1.7e308, -7.0]))
def test_fill_pan_then_decode(payload, pan):
    filled = protocol.fill_pan(payload, lambda t: pan)  # never raises
    bearings_or_protocol_error(filled)


@pytest.mark.parametrize("payload", [
    b"\xdd\x7f\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\x91" * 100_000 + b"\xc0", b"\xc1", b"\xa2\xff\xfe",
    b"\x81\x01\x02", b"\xd6\xff\x00\x00\x00\x00", b"\xc4" + b"\x00" * (protocol.MAX_PAYLOAD_BYTES + 1),
    b"\x82\xa1t\x01\xa1t\xcb\x7f\xf0\x00\x00\x00\x00\x00\x00",
])
def test_crafted_headers(payload):
    imu_or_protocol_error(payload)
    bearings_or_protocol_error(payload)


# Integers beyond 2**64 cannot be packed by msgpack, so they never reach the decoders from the
# wire; the validation below msgpack is checked on them directly (protocol.unpack replaced).
BIG = [2**64, 2**100, -(2**80), 2**1023, 2**1024, 10**400]


@pytest.mark.parametrize("big", [b for b in BIG if abs(b) < 2**1024])
def test_big_ints_below_float_range_validate(big):
    with mock.patch.object(protocol, "unpack", lambda p: {"t": big, "wz": 0, "fx": 0, "fy": 0}):
        imu_or_protocol_error(b"")
    with mock.patch.object(protocol, "unpack", lambda p: {"t": 1.0, "pan": 0.0, "obs": [[big, 0.1], [1, big]]}):
        bearings_or_protocol_error(b"")
