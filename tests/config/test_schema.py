"""One schema: every parameter of the estimator is a configuration key, printed with its
default, and a key set on the command line reaches the object that uses it."""
import dataclasses
import math

import pytest

from service import config
from service.estimator.filter import FilterConfig
from service.estimator.initializers.delayed import DelayedParams
from service.estimator.initializers.inverse_depth import InverseDepthParams
from service.fusion import GapModel
from service.samples import Limits

# FilterConfig's names that the configuration spells otherwise (one density per sensor axis).
FILTER_KEYS = {"imu_density": ("gyro_density", "accel_density"), "P0_sigma": ("sigma0",)}


@pytest.mark.parametrize("cls", [DelayedParams, InverseDepthParams])
def test_every_initializer_parameter_is_a_key_with_the_code_default(cls):
    section = config.SCHEMA["initializer"]
    for f in dataclasses.fields(cls):
        assert f.name in section, f"initializer.{f.name} missing from the schema"
        assert section[f.name][0] == getattr(cls(), f.name)
        assert section[f.name][2], f"initializer.{f.name} has no meaning"


def test_every_filter_limit_and_gap_parameter_is_a_key_with_the_code_default():
    for f in dataclasses.fields(FilterConfig):
        for key in FILTER_KEYS.get(f.name, (f.name,)):
            assert key in config.SCHEMA["filter"], f"filter.{key}"
    for f in dataclasses.fields(Limits):
        assert config.SCHEMA["limits"][f.name][0] == getattr(Limits(), f.name)
    gap = config.SCHEMA["health"]
    assert (gap["gap_yaw_rate"][0], gap["gap_accel"][0], gap["gap_max_speed"][0], gap["unknown_gap"][0]) == \
        (GapModel().yaw_rate, GapModel().accel, GapModel().max_speed, GapModel().unknown_gap)


def test_printed_defaults_hold_the_initializer_keys():
    text = config.defaults_toml()
    for name in ("alpha_min", "rel_sigma_max", "hopeless_after", "rho0", "linearity_threshold"):
        assert f"\n{name} = " in text


def test_a_key_reaches_the_initializer_and_the_legacy_table_wins():
    cfg = config.load(env={}, overrides={"initializer": {"alpha_min": "0.2", "kappa": "2.5"}})
    ini = cfg.make_initializer()
    assert ini.params.alpha_min == 0.2 and ini.params.kappa == 2.5
    cfg = config.load(env={}, overrides={"initializer": {"alpha_min": "0.2", "params": '{"alpha_min": 0.3}'}})
    assert cfg.make_initializer().params.alpha_min == 0.3
    cfg = config.load(env={}, overrides={"initializer": {"name": "inverse-depth", "rho0": "0.05"}})
    assert cfg.make_initializer().params.rho0 == 0.05


@pytest.mark.parametrize("key, value", [("alpha_min", "2.0"), ("r_min", "-1"), ("max_sightings", "0"),
                                        ("sigma_rho", "nan")])
def test_a_bad_initializer_key_fails_naming_it(key, value):
    name = "inverse-depth" if key == "sigma_rho" else "constrained"
    with pytest.raises(config.ConfigError, match=key):
        config.load(env={}, overrides={"initializer": {"name": name, key: value}})


def test_environment_sets_an_initializer_key():
    cfg = config.load(env={"BSLAM_INITIALIZER_R_MAX": "40"})
    assert math.isclose(cfg.make_initializer().params.r_max, 40.0)


MARGINALIZE = {"initializer": {"unpaired": "marginalize"}}


@pytest.mark.parametrize("over", [{"filter": {"relinearize_every": "70", "motion": "odometry"}, **MARGINALIZE},
                                  {"filter": {"relinearize_every": "70"}, "initializer": {"name": "inverse-depth"}},
                                  {"filter": {"relinearize_every": "70"}, "initializer": {"unpaired": "inverse-depth"}},
                                  {"filter": {"relinearize_every": "70"}}])  # the default keeps ray features
def test_a_re_solve_the_filter_cannot_do_is_refused_at_load_naming_the_key(over):
    # The IMU and constrained, marginalizing what it does not pair: fine.
    config.load(env={}, overrides={"filter": {"relinearize_every": "70"}, **MARGINALIZE})
    with pytest.raises(config.ConfigError, match="filter.relinearize_every"):
        config.load(env={}, overrides=over)


def test_a_service_with_re_solves_builds_its_engine():
    # The service registers every sensor's update model; only the motion input and the
    # initializer decide whether re-solving can run.
    from service.engine import Engine

    engine = Engine(config.load(env={}, overrides={"filter": {"relinearize_every": "70"}, **MARGINALIZE}))
    assert engine.filt.history is not None
