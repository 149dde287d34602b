"""Scenarios: the shipped files load, and every mistake in a file is named by its key."""
import dataclasses
import math

import pytest

from sim.scenario import (
    CameraSpec,
    Scenario,
    ScenarioError,
    list_scenarios,
    load_scenario,
    scenario_from_dict,
)


def test_shipped_scenarios_load():
    names = list_scenarios()
    assert {"webmap", "densemap", "corridor", "webmap_track"} <= set(names)
    for name in names:
        assert load_scenario(name).name == name


def test_webmap_and_densemap_differ_only_in_the_map():
    # The evaluation compares the two as "the same drive, sparse and dense map".
    web, dense = load_scenario("webmap"), load_scenario("densemap")
    assert (web.world, dense.world) == ("webmap", "densemap")
    assert web.vehicle == dense.vehicle and web.imu == dense.imu and web.camera == dense.camera
    assert web.laps == dense.laps >= 2  # the second lap closes the loop


def test_track_scenario_tracks_a_landmark():
    s = load_scenario("webmap_track")
    assert s.camera.pan_policy == "track"


def test_defaults_are_the_documented_ones():
    s = Scenario()
    assert s.vehicle.speed == 3.0 and s.vehicle.max_turn_rate == pytest.approx(0.349, abs=1e-3)
    assert s.imu.rate_hz == 100.0 and s.imu.accel_bias == (0.0, 0.0)
    assert s.camera.time_offset == 0.0037 and s.camera.fov == pytest.approx(math.radians(120))


@pytest.mark.parametrize(
    "data, key",
    [
        ({"camera": {"rate_hz": 0}}, "camera.rate_hz"),
        ({"camera": {"rate_hz": 25}}, "camera.rate_hz"),
        ({"imu": {"rate_hz": 50}}, "imu.rate_hz"),
        ({"imu": {"accel_bias": [0.1]}}, "imu.accel_bias"),
        ({"imu": {"accel_bias": [0.1, "x"]}}, "imu.accel_bias[1]"),
        ({"imu": {"gyro_density": -0.1}}, "imu.gyro_density"),
        ({"vehicle": {"speed": 0}}, "vehicle.speed"),
        ({"vehicle": {"speed": "fast"}}, "vehicle.speed"),
        ({"vehicle": {"speed": True}}, "vehicle.speed"),
        ({"vehicle": {"waypoint_radius": math.nan}}, "vehicle.waypoint_radius"),
        ({"camera": {"fov": 0}}, "camera.fov"),
        ({"camera": {"min_range": 40}}, "camera.min_range"),
        ({"camera": {"time_offset": 0.2}}, "camera.time_offset"),
        ({"camera": {"time_offset": -0.001}}, "camera.time_offset"),
        ({"camera": {"sigma": 0}}, "camera.sigma"),
        ({"camera": {"pan_policy": "spin"}}, "camera.pan_policy"),
        ({"camera": {"pan": 4.0}}, "camera.pan"),
        ({"camera": {"pan_policy": "sweep", "pan_center": 2.0, "pan_amplitude": 1.5}},
         "camera.pan_amplitude"),
        ({"camera": {"pan_policy": "track", "track_id": 35}}, "camera.track_id"),
        ({"camera": {"pan_policy": "track", "track_id": 1.0}}, "camera.track_id"),
        ({"laps": 0}, "laps"),
        ({"laps": 1.5}, "laps"),
        ({"world": "moon"}, "world"),
        ({"waypoints_limit": 18}, "waypoints_limit"),
        ({"duration_max": math.inf}, "duration_max"),
        ({"vehicle": 3}, "vehicle"),
    ],
)
def test_bad_values_name_their_key(data, key):
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(data)
    assert str(err.value).startswith(key + ":"), str(err.value)


@pytest.mark.parametrize(
    "data, key",
    [
        ({"lap": 2}, "lap"),
        ({"lidar": {}}, "lidar"),
        ({"camera": {"fps": 5}}, "camera.fps"),
        # A policy's parameter under another policy would be silently ignored.
        ({"camera": {"pan_policy": "sweep", "pan": 1.0}}, "camera.pan"),
        ({"camera": {"pan_amplitude": 1.0}}, "camera.pan_amplitude"),
    ],
)
def test_unknown_or_misplaced_keys_name_their_key(data, key):
    with pytest.raises(ScenarioError) as err:
        scenario_from_dict(data)
    assert str(err.value).startswith(key + ":"), str(err.value)


def test_the_example_message():
    with pytest.raises(ScenarioError, match=r"^camera\.rate_hz: must be in \[5, 20\], got 0$"):
        scenario_from_dict({"camera": {"rate_hz": 0}})


def test_replace_validates_too():
    with pytest.raises(ScenarioError, match="^camera.rate_hz"):
        dataclasses.replace(CameraSpec(), rate_hz=0)


def test_integers_become_floats():
    s = scenario_from_dict({"vehicle": {"speed": 4}, "imu": {"accel_bias": [0, 1]}})
    assert type(s.vehicle.speed) is float and s.imu.accel_bias == (0.0, 1.0)


def test_load_from_a_path(tmp_path):
    good = tmp_path / "short.toml"
    good.write_text('world = "linemap"\nwaypoints_limit = 2\n[camera]\npan = 1.0\n')
    s = load_scenario(good)
    assert (s.name, s.world, s.waypoints_limit, s.camera.pan) == ("short", "linemap", 2, 1.0)
    assert load_scenario(str(good)) == s

    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nrate_hz = 0\n")
    with pytest.raises(ScenarioError, match=r"bad\.toml: camera\.rate_hz: must be in"):
        load_scenario(bad)

    broken = tmp_path / "broken.toml"
    broken.write_text("[camera\n")
    with pytest.raises(ScenarioError, match="broken.toml: invalid TOML"):
        load_scenario(broken)

    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")


def test_unknown_bare_name_lists_the_available_ones():
    with pytest.raises(ScenarioError, match="available: .*webmap"):
        load_scenario("no_such_scenario")
