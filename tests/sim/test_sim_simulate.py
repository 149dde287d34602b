"""A whole run: determinism from the seed, independent noise streams, the merged event stream."""
import dataclasses
import math

import numpy as np
import pytest

from service.samples import BearingFrame, ImuSample
from sim.scenario import load_scenario
from sim.simulate import simulate
from sim.world import load_world


def _short(name="webmap", **changes):
    return dataclasses.replace(load_scenario(name), duration_max=40.0, **changes)


@pytest.fixture(scope="module")
def run():
    return simulate(_short(), seed=11)


def test_same_seed_gives_the_same_run(run):
    again = simulate(_short(), seed=11)
    assert again.imu == run.imu and again.frames == run.frames
    assert np.array_equal(again.truth_x, run.truth_x)
    assert np.array_equal(again.frame_truth, run.frame_truth)


def test_another_seed_changes_the_noise_not_the_truth(run):
    other = simulate(_short(), seed=12)
    assert np.array_equal(other.truth_x, run.truth_x)
    assert all(a.t == b.t and a.wz != b.wz for a, b in zip(other.imu, run.imu))
    bearings = [z for f in run.frames for _, z in f.obs]
    other_bearings = [z for f in other.frames for _, z in f.obs]
    assert len(bearings) > 0 and bearings != other_bearings


def test_camera_and_imu_noise_are_independent_streams(run):
    scenario = _short()
    new_camera = dataclasses.replace(scenario.camera, rate_hz=10, sigma=0.05, fov=math.radians(90))
    assert simulate(dataclasses.replace(scenario, camera=new_camera), seed=11).imu == run.imu
    new_imu = dataclasses.replace(scenario.imu, gyro_density=0.01, accel_bias=(0.1, 0.0))
    assert simulate(dataclasses.replace(scenario, imu=new_imu), seed=11).frames == run.frames


def test_a_shorter_run_is_a_prefix_of_a_longer_one(run):
    # Holds only if each sensor draws from its own stream, in time order.
    shorter = simulate(dataclasses.replace(_short(), duration_max=25.0), seed=11)
    assert shorter.imu == run.imu[: len(shorter.imu)]
    assert shorter.frames == run.frames[: len(shorter.frames)]
    assert 0 < len(shorter.frames) < len(run.frames)


def test_truth_arrays_line_up_with_the_samples(run):
    assert run.truth_t[0] == 0.0 and np.array_equal(run.truth_x[0], np.zeros(5))
    assert len(run.truth_t) == len(run.imu) + 1 == len(run.truth_x) == len(run.truth_u) + 1
    assert [s.t for s in run.imu] == run.truth_t[1:].tolist()
    assert len(run.frame_truth) == len(run.frames)
    for j in (0, 57, len(run.frames) - 1):
        assert np.array_equal(run.truth_at(run.frames[j].t), run.frame_truth[j])
    assert np.array_equal(run.truth_at(run.imu[99].t), run.truth_x[100])


def test_landmarks_are_the_world_map(run):
    world = load_world("webmap").landmarks
    assert sorted(run.landmarks) == list(range(len(world)))
    assert all(np.array_equal(run.landmarks[i], world[i]) for i in run.landmarks)


def test_events_merge_in_time_order_imu_first_at_ties():
    tied = _short()
    tied = dataclasses.replace(tied, camera=dataclasses.replace(tied.camera, time_offset=0.0))
    r = simulate(tied, seed=0)
    events = r.events()
    assert len(events) == len(r.imu) + len(r.frames)
    times = [e.t for e in events]
    assert times == sorted(times)
    for i, e in enumerate(events):
        if isinstance(e, BearingFrame):
            # Frames at multiples of 0.2 s fall exactly on IMU samples: the sample comes first.
            assert isinstance(events[i - 1], ImuSample) and events[i - 1].t == e.t


def test_laps_drive_the_route_again():
    scenario = dataclasses.replace(load_scenario("webmap"), waypoints_limit=4, laps=2)
    r = simulate(scenario, seed=0)
    first = load_world("webmap").waypoints[0]
    near_first = np.hypot(*(r.truth_x[:, 3:5] - first).T) < scenario.vehicle.waypoint_radius
    arrivals = np.count_nonzero(np.diff(near_first.astype(int)) == 1)
    assert r.completed and arrivals == 2


def test_corridor_is_a_short_open_loop_run():
    r = simulate("corridor", seed=0)
    x, y = r.truth_x[:, 3], r.truth_x[:, 4]
    assert 300 < x[-1] < 500 and np.abs(y).max() < 3
    assert np.all(np.diff(x) >= 0)  # straight on: nothing is ever revisited
    assert r.summary()["frames"] == len(r.frames) > 0
