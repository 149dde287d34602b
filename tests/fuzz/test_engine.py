"""Engine.ingest on mixed honest and adversarial records: never raises; the published state is
finite or the status is 'fault'; and 5 s of honest input afterwards brings it back."""
import math

import msgpack
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


from . import honest
from .strategies import bearing_payloads, floats, imu_payloads

PI = math.pi
PREFIX = 400  # honest records before the attack (about 3.8 s: a few landmarks mapped)


def _imu(t, wz, fx, fy):
    return ("imu", msgpack.packb({"t": t, "wz": wz, "fx": fx, "fy": fy}))


in_range = st.tuples(st.one_of(st.floats(-35, 35), st.sampled_from([35.0, -35.0])),
                     st.one_of(st.floats(-160, 160), st.sampled_from([160.0, -160.0])),
                     st.one_of(st.floats(-160, 160), st.sampled_from([160.0, -160.0])))
dts = st.one_of(st.sampled_from([0.0, 1e-12, 1e-9, 0.01, 0.5, 0.5 + 1e-9, 1.999, 2.0, 2.0 + 1e-9, -0.01, -1e3]),
                st.floats(-5, 5))


@st.composite
def attacks(draw):
    """A relative time and one or more records (built once the engine's latest time is known)."""
    kind = draw(st.sampled_from(["imu", "clock", "frame", "wire_imu", "wire_frame", "kind"]))
    if kind == "imu":
        dt, (wz, fx, fy) = draw(dts), draw(in_range)
        return lambda t: [_imu(t + dt, wz, fx, fy)]
    if kind == "clock":  # a run of consistent samples on another clock: re-anchors
        t0 = draw(st.one_of(st.floats(-1e10, 1e10), st.sampled_from([0.0, 1e10 - 1, -1e10])))
        n = draw(st.sampled_from([9, 10, 12]))
        (wz, fx, fy) = draw(in_range)
        return lambda t: [_imu(t0 + 0.01 * i, wz, fx, fy) for i in range(n)]
    if kind == "frame":
        dt = draw(st.one_of(dts, st.floats(-0.2, 2.1)))
        obs = draw(st.lists(st.tuples(st.one_of(st.integers(0, 60), st.sampled_from([2**63 - 1])),
                                      st.one_of(st.floats(-PI, PI), st.sampled_from([PI, -PI]))),
                            max_size=12, unique_by=lambda p: p[0]))
        pan = draw(st.one_of(st.floats(-2 * PI, 2 * PI), st.sampled_from([2 * PI, -2 * PI])))
        sigma = draw(st.one_of(st.none(), st.sampled_from([1.7e-5, 0.52]), st.floats(1.7e-5, 0.52)))
        d = {"t": 0.0, "pan": pan, "obs": [list(p) for p in obs]}
        if sigma is not None:
            d["sigma"] = sigma

        def frame(t):
            d["t"] = t + dt
            return [("bearings", msgpack.packb(d))]
        return frame
    if kind == "wire_imu":
        p = draw(imu_payloads)
        return lambda t: [("imu", p)]
    if kind == "wire_frame":
        p = draw(bearing_payloads)
        return lambda t: [("bearings", p)]
    p = draw(st.binary(max_size=16))
    k = draw(st.sampled_from(["", "weird", "IMU"]))
    return lambda t: [(k, p)]


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(st.lists(st.tuples(st.booleans(), attacks()), min_size=1, max_size=60), st.integers(0, PREFIX))
def test_mixed_records_never_raise_never_poison_never_stall(steps, prefix):
    recs = honest.records()
    eng = honest.engine()
    latest, wall, i = 0.0, 0.0, 0
    for k, p, t in recs[:prefix]:
        eng.ingest(k, p, t)
        latest = wall = t
    i = prefix
    for honest_step, attack in steps:
        if honest_step and i < len(recs) - 600:
            k, p, t = recs[i]
            i += 1
            latest, wall = max(latest, t), max(wall, t)
            eng.ingest(k, p, wall)
        else:
            for k, p in attack(latest):
                eng.ingest(k, p, wall)  # must not raise
        honest.published_ok(eng, wall)
    # 5 s of honest IMU and frames, on their own clock
    accepted = eng.fusion.accepted["imu"]
    t_first = recs[i][2]
    last_imu = None
    for k, p, t in recs[i:]:
        if t > t_first + 5.0:
            break
        eng.ingest(k, p, wall + 0.01 + (t - t_first))
        if k == "imu":
            last_imu = t
    msg = honest.published_ok(eng, wall + 0.01 + 5.0)
    assert eng.fusion.accepted["imu"] > accepted
    assert eng.fusion.latest_imu_t == last_imu
    assert eng.filt.t >= last_imu - eng.fusion.latency - eng.filt.config.max_dt
    assert honest.finite(msg) and msg["status"] != "fault", msg


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["imu", "bearings"]), st.one_of(imu_payloads, bearing_payloads), floats)
def test_one_hostile_record_on_a_running_filter(kind, payload, wall):
    eng = honest.engine()
    for k, p, t in honest.records()[:150]:
        eng.ingest(k, p, t)
    eng.ingest(kind, payload, wall if math.isfinite(wall) else None)
    honest.published_ok(eng)
