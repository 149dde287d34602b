"""Hypothesis strategies of adversarial msgpack-structured values and payloads."""
import math

import msgpack
from hypothesis import strategies as st

SPECIAL_FLOATS = [0.0, -0.0, 1.7e308, -1.7e308, 1.7976931348623157e308, 5e-324, math.nan, math.inf, -math.inf,
                  1e10, -1e10, 1e10 * (1 + 1e-15), 35.0, 35.0000001, 160.0, 160.00001, math.pi, math.pi + 1e-9,
                  math.pi + 2e-9, 2 * math.pi, 2 * math.pi + 1e-12, 1.7e-5, 1.69e-5, 0.52, 0.5200001, 1e-300]
#: msgpack carries integers in [-2**63, 2**64); larger ones cannot be on the wire.
WIRE_INTS = st.one_of(st.sampled_from([0, -1, 1, 2**31, 2**32, 2**53 + 1, 2**63 - 1, 2**63, 2**64 - 1, -(2**63),
                                       1023, 1024, 1025]),
                      st.integers(-(2**63), 2**64 - 1))
floats = st.one_of(st.sampled_from(SPECIAL_FLOATS), st.floats(allow_nan=True, allow_infinity=True),
                   st.floats(-200, 200))
scalars = st.one_of(floats, WIRE_INTS, st.booleans(), st.none(), st.text(max_size=6), st.binary(max_size=6))
values = st.recursive(scalars, lambda c: st.lists(c, max_size=4) | st.dictionaries(
    st.sampled_from(["t", "wz", "fx", "fy", "pan", "sigma", "obs", "batch", "x"]), c, max_size=4), max_leaves=10)


def near(limit):
    return st.one_of(st.floats(-limit, limit), st.sampled_from([limit, -limit, 0.0, -0.0]), floats)


imu_single = st.fixed_dictionaries({"t": st.one_of(st.floats(0, 100), floats), "wz": near(35.0),
                                    "fx": near(160.0), "fy": near(160.0)})
imu_row = st.one_of(st.tuples(floats, floats, floats, floats).map(list), st.lists(scalars, max_size=5), values)
imu_batch = st.fixed_dictionaries({"batch": st.one_of(st.lists(imu_row, max_size=6), values)})
obs_pair = st.one_of(st.tuples(st.one_of(st.integers(0, 50), WIRE_INTS, st.booleans(), floats),
                               st.one_of(st.floats(-math.pi, math.pi), floats, WIRE_INTS)).map(list), values)
bearings_dict = st.fixed_dictionaries(
    {"t": st.one_of(st.floats(0, 100), floats), "pan": near(2 * math.pi), "obs": st.one_of(st.lists(obs_pair, max_size=6), values)},
    optional={"sigma": st.one_of(st.floats(1e-5, 0.6), floats, values)})
imu_objects = st.one_of(imu_single, imu_batch, st.dictionaries(st.sampled_from(["t", "wz", "fx", "fy", "batch"]), values))
bearing_objects = st.one_of(bearings_dict, st.dictionaries(st.sampled_from(["t", "pan", "obs", "sigma"]), values))


def packed(strategy):
    return strategy.map(lambda o: msgpack.packb(o, use_bin_type=True))


imu_payloads = st.one_of(st.binary(max_size=80), packed(imu_objects), packed(values))
bearing_payloads = st.one_of(st.binary(max_size=80), packed(bearing_objects), packed(values))
