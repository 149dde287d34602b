"""The truth: exact constant-input flow, agreement with the filter's model, and the driver."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from service.estimator.vehicle import propagate
from sim.scenario import VehicleSpec
from sim.trajectory import _SERIES_BELOW, drive, flow
from sim.world import load_world


def _rhs(_t, xv, u):
    psi, vx, vy = xv[0], xv[1], xv[2]
    wz, fx, fy = u
    c, s = math.cos(psi), math.sin(psi)
    return [wz, c * fx - s * fy, s * fx + c * fy, vx, vy]


def _numerical_flow(xv, u, t):
    sol = solve_ivp(_rhs, (0.0, t), xv, args=(u,), method="DOP853", rtol=1e-12, atol=1e-12)
    return sol.y[:, -1]


finite = st.floats(-3.0, 3.0)
turn_rates = st.one_of(st.just(0.0), st.floats(-1e-3, 1e-3), st.floats(-2.0, 2.0))


@settings(max_examples=40, deadline=None)
@given(
    xv=st.lists(finite, min_size=5, max_size=5),
    wz=turn_rates,
    f=st.lists(finite, min_size=2, max_size=2),
    t=st.floats(0.0, 4.0),
)
def test_flow_solves_the_model_for_constant_inputs(xv, wz, f, t):
    u = (wz, *f)
    np.testing.assert_allclose(flow(xv, u, t), _numerical_flow(xv, u, t), rtol=0, atol=1e-9)


@settings(max_examples=40, deadline=None)
@given(
    xv=st.lists(finite, min_size=5, max_size=5),
    wz=turn_rates,
    f=st.lists(finite, min_size=2, max_size=2),
    a=st.floats(0.0, 2.0),
    b=st.floats(0.0, 2.0),
)
def test_flow_composes_exactly(xv, wz, f, a, b):
    u = (wz, *f)
    np.testing.assert_allclose(flow(flow(xv, u, a), u, b), flow(xv, u, a + b), atol=1e-11)


def test_series_and_closed_form_agree_at_the_switch():
    xv, t = [0.3, 1.0, -2.0, 5.0, 7.0], 0.5
    w = _SERIES_BELOW / t
    below = flow(xv, (w * (1 - 1e-12), 1.5, -0.7), t)
    above = flow(xv, (w * (1 + 1e-12), 1.5, -0.7), t)
    np.testing.assert_allclose(below, above, rtol=0, atol=1e-13)


@pytest.fixture(scope="module")
def webmap_truth():
    world = load_world("webmap")
    return drive(VehicleSpec(), world.waypoints, 100.0, 1800.0), world


@pytest.fixture(scope="module")
def short_truth():
    return drive(VehicleSpec(), load_world("webmap").waypoints, 100.0, 60.0)


def test_filter_model_with_true_inputs_reproduces_the_truth(short_truth):
    truth = short_truth
    xv = truth.x[0]
    errors = []
    for k, u in enumerate(truth.u):
        xv = propagate(xv, u, truth.t[k + 1] - truth.t[k], jacobians=False)
        errors.append(math.dist(xv[3:5], truth.x[k + 1, 3:5]))
    max_error = max(errors)
    print(f"\nmax position error of vehicle.propagate over {truth.duration:.0f} s: {max_error:.2e} m")
    assert truth.duration == pytest.approx(60.0)
    assert max_error < 1e-3
    assert abs(xv[0] - truth.x[-1, 0]) < 1e-9


def test_state_at_is_the_truth_at_samples_and_splits_intervals_exactly(short_truth):
    truth = short_truth
    for k in (0, 1, 777, len(truth.u) - 1):
        assert np.array_equal(truth.state_at(truth.t[k]), truth.x[k])
        t_mid = truth.t[k] + 0.37 * (truth.t[k + 1] - truth.t[k])
        mid = truth.state_at(t_mid)
        expected = _numerical_flow(truth.x[k], truth.u[k], t_mid - truth.t[k])
        np.testing.assert_allclose(mid, expected, rtol=0, atol=1e-10)
        # Going on from the mid-point with the same inputs lands on the next sample.
        rest = flow(mid, truth.u[k], truth.t[k + 1] - t_mid)
        np.testing.assert_allclose(rest, truth.x[k + 1], rtol=0, atol=1e-10)
    assert np.array_equal(truth.state_at(truth.duration), truth.x[-1])
    for t in (-1e-9, truth.duration + 1e-6):
        with pytest.raises(ValueError):
            truth.state_at(t)


def test_vehicle_starts_at_rest_and_respects_its_limits(webmap_truth):
    truth, _ = webmap_truth
    spec = VehicleSpec()
    assert np.array_equal(truth.x[0], np.zeros(5))
    wz, fx, _ = truth.u.T
    assert np.all(np.abs(wz) <= spec.max_turn_rate)
    assert np.all(np.abs(fx) <= spec.accel)
    psi, vx, vy = truth.x[:, 0], truth.x[:, 1], truth.x[:, 2]
    forward = np.cos(psi) * vx + np.sin(psi) * vy
    lateral = -np.sin(psi) * vx + np.cos(psi) * vy
    assert forward.max() <= spec.speed + 1e-6
    assert forward.max() > spec.speed - 1e-3  # it does reach cruise speed
    assert np.abs(lateral).max() < 0.01  # no side-slip: it drives like a vehicle


def test_route_is_driven_to_the_end(webmap_truth):
    truth, world = webmap_truth
    assert truth.completed
    positions = truth.x[:, 3:5]
    closest = [np.hypot(*(positions - wp).T).min() for wp in world.waypoints]
    assert max(closest) < VehicleSpec().waypoint_radius
    assert math.dist(positions[-1], world.waypoints[-1]) < VehicleSpec().waypoint_radius


def test_duration_max_cuts_the_run_short(short_truth):
    assert not short_truth.completed
    assert short_truth.t[-1] <= 60.0
    assert np.array_equal(short_truth.t, np.arange(len(short_truth.t)) / 100.0)
