"""The fusion buffer: time order, the latency horizon, rejections, the output predictor."""
import dataclasses

import numpy as np
import pytest

from service.estimator.filter import EkfSlam
from service.estimator.initializers import make_initializer
from service.fusion import FusionBuffer
from service.samples import BearingFrame, ImuSample
from sim.evaluation.runner import filter_config_for
from sim.scenario import load_scenario
from sim.simulate import simulate


@pytest.fixture(scope="module")
def run():
    return simulate(dataclasses.replace(load_scenario("densemap"), duration_max=40.0), 3)


def fused(run, order, latency=0.15):
    filt = EkfSlam(filter_config_for(run), make_initializer("constrained"))
    buf = FusionBuffer(filt, latency=latency)
    for s in order:
        buf.add(s)
    buf.flush()
    return filt, buf


def arrival_with_delays(run, delay):
    """Each frame arrives ``delay(i)`` seconds after its time, among the IMU samples."""
    keyed = [(s.t, 0, s) for s in run.imu] + [(f.t + delay(i), 1, f) for i, f in enumerate(run.frames)]
    return [s for *_, s in sorted(keyed, key=lambda k: (k[0], k[1]))]


def test_late_and_out_of_order_frames_give_the_in_order_result(run):
    in_order, _ = fused(run, run.events())
    rng = np.random.default_rng(0)
    delays = rng.uniform(0.0, 0.12, len(run.frames))  # under the 0.15 s latency, shuffles frames
    late, buf = fused(run, arrival_with_delays(run, lambda i: delays[i]))
    assert run.frames[0].t < run.imu[0].t and buf.rejected == {"frame_before_imu": 1}  # nothing else
    assert len(in_order.landmarks) > 5
    np.testing.assert_array_equal(late.state.x, in_order.state.x)
    np.testing.assert_array_equal(late.state.P, in_order.state.P)


def test_frames_later_than_the_latency_are_rejected_and_counted(run):
    _, buf = fused(run, arrival_with_delays(run, lambda i: 0.5 if i % 10 == 0 else 0.0))
    expected = len(range(0, len(run.frames), 10))
    assert buf.rejected["frame_late"] == expected
    assert buf.accepted["frame"] == len(run.frames) - expected


def test_bad_imu_times_are_rejected_without_touching_the_filter(run):
    filt = EkfSlam(filter_config_for(run), make_initializer("constrained"))
    buf = FusionBuffer(filt, latency=0.0)
    for s in run.imu[:50]:
        assert buf.add(s) is None
    x, P, t = filt.state.x.copy(), filt.state.P.copy(), filt.t
    last = run.imu[49]
    assert buf.add(ImuSample(last.t, 0, 0, 0)) == "imu_not_increasing"
    assert buf.add(ImuSample(last.t - 1.0, 0, 0, 0)) == "imu_not_increasing"
    assert buf.add(ImuSample(last.t + 1e6, 0, 0, 0)) == "imu_time_jump"
    assert buf.add(BearingFrame(last.t + 1e6, 0.0, ((1, 0.1),))) == "frame_future"
    assert buf.add(BearingFrame(last.t - 5.0, 0.0, ((1, 0.1),))) == "frame_late"
    assert filt.t == t
    np.testing.assert_array_equal(filt.state.x, x)
    np.testing.assert_array_equal(filt.state.P, P)


def test_an_imu_outage_is_bridged_and_reported(run):
    filt = EkfSlam(filter_config_for(run), make_initializer("constrained"))
    buf = FusionBuffer(filt, latency=0.0)
    samples = run.imu[:100] + run.imu[250:300]  # 1.5 s missing
    for s in samples:
        buf.add(s)
    assert buf.rejected["imu_gap"] == 1
    assert filt.t == pytest.approx(samples[-1].t)


def test_output_predictor_carries_the_estimate_to_the_newest_sample(run):
    filt, _ = fused(run, run.events()[:2000])
    buf = FusionBuffer(EkfSlam(filter_config_for(run), make_initializer("constrained")), latency=0.15)
    for s in run.events()[:2000]:
        buf.add(s)
    t, xv, P = buf.output()
    # The predictor ends where a filter that fused everything ends, up to the frames it has not
    # fused yet: same time, and the vehicle covariance no smaller than the horizon's.
    assert t == pytest.approx(max(s.t for s in run.events()[:2000] if isinstance(s, ImuSample)))
    assert t > buf.filt.t
    assert np.all(np.diag(P) >= np.diag(buf.filt.state.P_vehicle) - 1e-12)
    assert np.linalg.norm(xv[3:] - filt.vehicle[3:]) < 0.5
