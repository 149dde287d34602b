"""The simulated IMU and camera: noise as specified, visibility by field of view and range, and
each pan policy."""
import dataclasses
import math

import numpy as np
import pytest

from service.estimator.angles import wrap
from sim.camera import bearing_frames, frame_times, pan_angles, visible_bearings
from sim.imu import imu_samples
from sim.scenario import CameraSpec, ImuSpec, VehicleSpec
from sim.trajectory import drive
from sim.world import load_world


@pytest.fixture(scope="module")
def truth():
    return drive(VehicleSpec(), load_world("webmap").waypoints, 200.0, 30.0)


def test_noiseless_imu_reports_the_true_inputs(truth):
    spec = ImuSpec(rate_hz=200, gyro_density=0.0, accel_density=0.0)
    samples = imu_samples(spec, truth, np.random.default_rng(1))
    assert [s.t for s in samples] == truth.t[1:].tolist()
    assert np.array_equal([[s.wz, s.fx, s.fy] for s in samples], truth.u)


def test_imu_noise_has_the_specified_density_and_bias(truth):
    spec = ImuSpec(rate_hz=200, gyro_density=0.003, accel_density=0.02, gyro_bias=0.01,
                   accel_bias=(-0.05, 0.1))
    samples = imu_samples(spec, truth, np.random.default_rng(2))
    error = np.array([[s.wz, s.fx, s.fy] for s in samples]) - truth.u
    n = len(error)
    std = np.array([0.003, 0.02, 0.02]) * math.sqrt(200.0)
    bias = np.array([0.01, -0.05, 0.1])
    # Bounds of about 5 standard errors: a wrong scaling (e.g. density * rate) fails by far.
    assert np.all(np.abs(error.mean(axis=0) - bias) < 5 * std / math.sqrt(n))
    assert np.all(np.abs(error.std(axis=0) / std - 1) < 5 / math.sqrt(2 * n))


def test_frame_times_are_phased_between_imu_samples():
    spec = CameraSpec(rate_hz=5)
    t = frame_times(spec, 10.0)
    assert t[0] == pytest.approx(0.0037) and t[-1] <= 10.0 and len(t) == 50
    np.testing.assert_allclose(np.diff(t), 0.2)
    distance_to_imu_grid = np.abs(t * 100 - np.round(t * 100)) / 100
    assert distance_to_imu_grid.min() > 0.003
    # With no offset the frame at t = 0 is left out: frames are strictly after the start.
    t0 = frame_times(CameraSpec(rate_hz=10, time_offset=0.0), 1.0)
    assert t0[0] == pytest.approx(0.1) and t0[-1] == pytest.approx(1.0) and len(t0) == 10


def test_visibility_edges():
    spec = CameraSpec(fov=math.radians(60), min_range=5.0, max_range=20.0)
    xv = np.array([math.pi / 2, 0, 0, 10.0, 10.0])  # at (10, 10), looking north
    pan = -math.pi / 2  # the camera looks east
    half = math.radians(30)
    eps = 1e-6
    candidates = {
        "inside": (10.0, 0.0),
        "too_near": (4.9, 0.0),
        "too_far": (20.1, 0.0),
        "near_edge": (5.1, 0.0),
        "far_edge": (19.9, 0.0),
        "left_edge_in": (15.0, half - eps),
        "left_edge_out": (15.0, half + eps),
        "right_edge_in": (15.0, -half + eps),
        "right_edge_out": (15.0, -half - eps),
        "behind": (10.0, math.pi),
    }
    names = list(candidates)
    landmarks = np.array(
        [[10.0 + r * math.cos(a), 10.0 + r * math.sin(a)] for r, a in candidates.values()]
    )
    seen = visible_bearings(spec, xv, pan, landmarks)
    assert {names[i] for i in seen} == {
        "inside", "near_edge", "far_edge", "left_edge_in", "right_edge_in"
    }
    for i, z in seen.items():
        assert z == pytest.approx(candidates[names[i]][1], abs=1e-12)


def _frames(spec, truth, world="webmap", seed=3):
    landmarks = load_world(world).landmarks
    times = frame_times(spec, truth.duration)
    states = np.array([truth.state_at(t) for t in times])
    return bearing_frames(spec, times, states, landmarks, np.random.default_rng(seed)), states


def test_frames_report_what_the_camera_sees_with_the_specified_noise(truth):
    spec = CameraSpec(fov=math.radians(90), min_range=3.0, max_range=25.0, pan=0.4)
    frames, states = _frames(spec, truth, world="densemap")
    landmarks = load_world("densemap").landmarks
    residuals = []
    for frame, xv in zip(frames, states):
        dx, dy = (landmarks - xv[3:5]).T
        ranges = np.hypot(dx, dy)
        z_true = wrap(np.arctan2(dy, dx) - xv[0] - frame.pan)
        expected = np.flatnonzero((ranges >= 3) & (ranges <= 25) & (np.abs(z_true) <= math.pi / 4))
        ids = [i for i, _ in frame.obs]
        assert ids == expected.tolist()  # sorted by id, and exactly the visible ones
        assert frame.pan == 0.4 and frame.sigma == spec.sigma
        residuals += [wrap(z - z_true[i]) for i, z in frame.obs]
    residuals = np.array(residuals)
    assert len(residuals) > 100
    assert abs(residuals.std() / spec.sigma - 1) < 0.15
    assert np.abs(residuals).max() < 6 * spec.sigma


def test_sweep_pan_follows_the_sine(truth):
    spec = CameraSpec(pan_policy="sweep", pan_center=1.5, pan_amplitude=1.0, pan_period=8.0)
    frames, _ = _frames(spec, truth)
    t = np.array([f.t for f in frames])
    pan = np.array([f.pan for f in frames])
    np.testing.assert_allclose(pan, 1.5 + np.sin(2 * math.pi * t / 8.0), rtol=0, atol=1e-12)
    assert pan.max() == pytest.approx(2.5, abs=0.01) and pan.min() == pytest.approx(0.5, abs=0.01)


def _standing_still(headings):
    """States of a vehicle at the origin turning through ``headings``."""
    states = np.zeros((len(headings), 5))
    states[:, 0] = headings
    return states


def test_track_pan_slews_at_the_rate_limit_then_holds_on_the_landmark():
    spec = CameraSpec(rate_hz=5, time_offset=0.0, pan_policy="track", track_id=0, pan_rate_max=0.5)
    landmarks = np.array([[0.0, 10.0]])  # due north: body bearing pi/2 at heading 0
    times = np.arange(1, 31) / 5.0
    pans = pan_angles(spec, times, _standing_still(np.zeros(30)), landmarks)
    slewing = pans < math.pi / 2
    np.testing.assert_allclose(pans[slewing], 0.1 * np.arange(1, slewing.sum() + 1))
    assert np.all(pans[~slewing] == math.pi / 2) and slewing.sum() == 15


def test_track_pan_goes_the_long_way_round_the_stop():
    spec = CameraSpec(rate_hz=5, time_offset=0.0, pan_policy="track", track_id=0, pan_rate_max=10)
    landmarks = np.array([[-10.0, 0.0]])  # due west: body bearing wrap(pi - heading)
    headings = np.concatenate([np.full(5, 0.2), np.full(5, -0.2)])  # behind: 2.94, then -2.94
    pans = pan_angles(spec, np.arange(1, 11) / 5.0, _standing_still(headings), landmarks)
    assert pans[4] == pytest.approx(math.pi - 0.2)
    assert pans[-1] == pytest.approx(-math.pi + 0.2)
    assert np.all(np.abs(pans) <= math.pi)
    assert np.all(np.abs(np.diff(pans)) <= 10 * 0.2 + 1e-12)  # it never jumps through the stop


def test_track_keeps_the_landmark_in_view_once_locked(truth):
    spec = CameraSpec(pan_policy="track", track_id=0, pan_rate_max=1.0)
    frames, states = _frames(spec, truth)
    t = np.array([f.t for f in frames])
    pans = np.array([f.pan for f in frames])
    assert np.all(np.abs(np.diff(pans)) <= 1.0 * np.diff(t) + 1e-12)
    landmark = load_world("webmap").landmarks[0]
    dx, dy = (landmark - states[:, 3:5]).T
    axis_error = wrap(np.arctan2(dy, dx) - states[:, 0] - pans)
    lock = np.flatnonzero(np.abs(axis_error) < 1e-9)[0]
    assert lock < 10  # the slew from pan 0 takes under 2 s
    # It holds the lock until the landmark passes behind, where the stop forces the long way.
    body_bearing = wrap(np.arctan2(dy, dx) - states[:, 0])
    crossing = lock + 1 + np.flatnonzero(np.abs(np.diff(body_bearing[lock:])) > math.pi)[0]
    assert crossing - lock > 50
    assert np.all(np.abs(axis_error[lock:crossing]) < 1e-9)
    in_range = np.hypot(dx, dy) <= spec.max_range
    assert all(0 in dict(f.obs) for f, ok in zip(frames[lock:crossing], in_range[lock:]) if ok)
    # There the lock is lost and the pan turns against the (wrapped) motion of the landmark.
    assert np.abs(axis_error[crossing]) > 0.1
    landmark_turn = wrap(body_bearing[crossing] - body_bearing[crossing - 1])
    assert np.sign(pans[crossing] - pans[crossing - 1]) == -np.sign(landmark_turn)


def test_fixed_pan_is_reported_exactly(truth):
    spec = dataclasses.replace(CameraSpec(), pan=-1.25)
    frames, _ = _frames(spec, truth)
    assert {f.pan for f in frames} == {-1.25}
