"""Wheel odometry and ranges through the filter on simulated runs: each sensor earns its place
against the same run without it (same seed, same noise)."""
import dataclasses

import numpy as np
import pytest

from sim.evaluation.runner import metrics, run_filter, sightings_by_landmark
from sim.scenario import load_scenario
from sim.simulate import simulate


def short(name, seconds=90.0, seed=3, **changes):
    sc = dataclasses.replace(load_scenario(name), duration_max=seconds, **changes)
    return simulate(sc, seed)


def score(run, initializer="constrained"):
    return metrics(run, run_filter(run, initializer), sightings_by_landmark(run))


def test_wheel_odometry_beside_the_imu_lowers_the_position_error():
    with_wheels = short("webmap_imu_wheels")
    without = dataclasses.replace(with_wheels, odometry=[])  # the same IMU, frames and truth
    a, b = score(with_wheels), score(without)
    assert a.pos_rmse < 0.8 * b.pos_rmse, (a.pos_rmse, b.pos_rmse)


def test_a_wheeled_robot_without_imu_maps_and_the_camera_bounds_its_drift():
    run = short("webmap_wheels", seconds=150.0)
    assert not any(e.__class__.__name__ == "ImuSample" for e in run.events())
    slam = score(run)
    # Odometry alone (frames that see nothing, so the trace keeps its times): dead reckoning.
    blind = score(dataclasses.replace(run, frames=[dataclasses.replace(f, obs=()) for f in run.frames]))
    assert slam.landmarks_initialized >= 10
    assert np.isfinite(slam.pos_rmse) and slam.pos_rmse < blind.pos_rmse, (slam.pos_rmse, blind.pos_rmse)


@pytest.mark.parametrize("initializer", ["constrained", "inverse-depth"])
def test_ranges_place_landmarks_at_once_and_better(initializer):
    ranged = short("webmap_range")
    bearings_only = dataclasses.replace(ranged, frames=[dataclasses.replace(f, ranges=()) for f in ranged.frames])
    a, b = score(ranged, initializer), score(bearings_only, initializer)
    assert a.landmark_rmse < b.landmark_rmse and a.pos_rmse < b.pos_rmse, (a.landmark_rmse, b.landmark_rmse)
