"""The simulated wheel odometry and ranges: what they report is the truth plus their noise."""
import dataclasses
import math

import numpy as np

from service.estimator.odometry import propagate
from sim.scenario import OdometrySpec, load_scenario
from sim.simulate import simulate


def run_with(odometry=None, range_sigma=0.0, seconds=60.0, seed=2):
    sc = load_scenario("webmap")
    sc = dataclasses.replace(sc, duration_max=seconds, odometry=odometry or OdometrySpec(),
                             camera=dataclasses.replace(sc.camera, range_sigma=range_sigma))
    return simulate(sc, seed)


def test_integrated_noise_free_odometry_follows_the_truth():
    run = run_with(OdometrySpec(rate_hz=50.0, speed_density=1e-9, yaw_rate_density=1e-9))
    xv = run.truth_at(0.0)
    t = 0.0
    for s in run.odometry:
        xv = propagate(xv, (s.v, s.w, 0.0), s.t - t, jacobians=False)
        t = s.t
    truth = run.truth_at(t)
    assert len(run.odometry) == int(run.duration * 50)
    # Second order in dt over 60 s of driving: centimetres, where the noise would give metres.
    assert math.hypot(*(xv[3:5] - truth[3:5])) < 0.05 and abs(xv[0] - truth[0]) < 1e-3


def test_odometry_noise_has_its_density():
    spec = OdometrySpec(rate_hz=50.0, speed_density=0.02, yaw_rate_density=0.005)
    noisy, clean = run_with(spec), run_with(dataclasses.replace(spec, speed_density=1e-9, yaw_rate_density=1e-9))
    dv = np.array([a.v - b.v for a, b in zip(noisy.odometry, clean.odometry)])
    dw = np.array([a.w - b.w for a, b in zip(noisy.odometry, clean.odometry)])
    n = len(dv)
    for d, density in ((dv, 0.02), (dw, 0.005)):
        expected = density * math.sqrt(spec.rate_hz)
        assert abs(d.std() / expected - 1.0) < 4.0 / math.sqrt(2 * n)  # within 4 sigma of its estimate
        assert abs(d.mean()) < 4.0 * expected / math.sqrt(n)


def test_adding_sensors_leaves_the_imu_and_bearings_as_they_were():
    plain = run_with()
    more = run_with(OdometrySpec(rate_hz=50.0), range_sigma=0.1)
    assert plain.imu == more.imu and [f.obs for f in plain.frames] == [f.obs for f in more.frames]
    assert not plain.odometry and all(not f.ranges for f in plain.frames)


def test_ranges_are_the_true_distances_plus_their_noise():
    run = run_with(range_sigma=0.1, seconds=150.0)
    err = []
    for f, xv in zip(run.frames, run.frame_truth):
        assert [i for i, _ in f.ranges] == [i for i, _ in f.obs]
        err += [r - math.hypot(*(run.landmarks[i] - xv[3:5])) for i, r in f.ranges]
    err = np.array(err)
    assert len(err) > 500 and abs(err.std() / 0.1 - 1.0) < 4.0 / math.sqrt(2 * len(err)) and abs(err.mean()) < 0.02
