"""Malformed input never crashes the service or corrupts the filter: it is rejected and counted."""
import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service import config, protocol
from service.engine import Engine

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**70), 2**70).filter(lambda i: -(2**63) <= i < 2**64),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8), st.binary(max_size=8),
)
values = st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=5), c, max_size=4), max_leaves=12)
fields = st.sampled_from(["t", "wz", "fx", "fy", "pan", "sigma", "obs", "batch"])
messages = st.dictionaries(fields, values, max_size=6)


def fresh_engine():
    eng = Engine(config.load(env={}), log_interval=math.inf)
    for k in range(30):  # a running filter, so rejections could in principle disturb something
        eng.ingest("imu", protocol.encode_imu([protocol.ImuSample(0.01 * (k + 1), 0.0, 0.1, 0.0)]))
    return eng


def snapshot(eng):
    f = eng.fusion
    return (f.latest_imu_t, eng.filt.t, eng.filt.state.x.copy(), eng.filt.state.P.copy(), len(f._imu), f.sequencer.waiting)


def assert_same(a, b):
    assert a[0] == b[0] and a[1] == b[1] and a[4:] == b[4:]
    np.testing.assert_array_equal(a[2], b[2])
    np.testing.assert_array_equal(a[3], b[3])


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(kind=st.sampled_from(["imu", "bearings", "weird"]), payload=st.one_of(st.binary(max_size=64), messages.map(lambda m: msgpack.packb(m, use_bin_type=True))))
def test_any_payload_is_rejected_cleanly_or_accepted(kind, payload):
    eng = fresh_engine()
    before = snapshot(eng)
    n_rejected = sum(eng.rejected.values())
    accepted_before = sum(eng.fusion.accepted.values())
    eng.ingest(kind, payload)  # must not raise
    if sum(eng.fusion.accepted.values()) == accepted_before:
        # Nothing was accepted: then it was counted as rejected, and nothing changed.
        assert sum(eng.rejected.values()) > n_rejected
        assert_same(before, snapshot(eng))


@pytest.mark.parametrize(
    "kind, msg, reason",
    [
        ("imu", b"\x93\x01", "not_msgpack"),
        ("imu", [1, 2, 3], "bad_type"),
        ("imu", {"t": 1.0, "wz": 0.0, "fx": 0.0}, "missing_field"),
        ("imu", {"t": 1.0, "wz": float("nan"), "fx": 0.0, "fy": 0.0}, "non_finite"),
        ("imu", {"t": 1.0, "wz": "x", "fx": 0.0, "fy": 0.0}, "bad_type"),
        ("imu", {"batch": [[1.0, 0, 0, 0]] * 2000}, "too_large"),
        ("imu", {"t": 0.1, "wz": 0.0, "fx": 0.0, "fy": 0.0}, "imu_not_increasing"),
        ("imu", {"t": 1e9, "wz": 0.0, "fx": 0.0, "fy": 0.0}, "imu_time_jump"),
        ("bearings", {"t": 0.3, "pan": 0.0, "obs": [[1, 9.0]]}, "bad_value"),
        ("bearings", {"t": 0.3, "pan": 0.0, "obs": [["a", 0.1]]}, "bad_value"),
        ("bearings", {"t": 0.3, "pan": 0.0, "obs": [[1, 0.1]] * 2000}, "too_large"),
        ("bearings", {"t": -100.0, "pan": 0.0, "obs": [[1, 0.1]]}, "frame_late"),
        ("bearings", {"t": 1e9, "pan": 0.0, "obs": [[1, 0.1]]}, "frame_future"),
        ("bearings", {"t": 0.3, "pan": float("inf"), "obs": []}, "non_finite"),
        ("imu", b"x" * (protocol.MAX_PAYLOAD_BYTES + 1), "too_large"),
    ],
)
def test_each_rejection_has_its_reason(kind, msg, reason):
    eng = fresh_engine()
    before = snapshot(eng)
    payload = msg if isinstance(msg, bytes) else msgpack.packb(msg)
    eng.ingest(kind, payload)
    assert eng.rejected[f"{kind}:{reason}"] == 1, dict(eng.rejected)
    assert_same(before, snapshot(eng))
    diag = eng.diagnostics({}, {})
    assert diag["rejected"][f"{kind}:{reason}"] == 1
