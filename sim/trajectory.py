"""The true vehicle motion.

The truth obeys the paper's own IMU model (eq. 1) with the true inputs ``u = (wz, fx, fy)`` held
constant over each IMU interval, so the filter's model is right and only its discretization and
the sensor noise separate it from the truth. Each interval is integrated with the exact solution
of ``psi' = wz, v' = R(psi) f, p' = v`` (``flow``), and ``state_at`` uses the same solution
inside an interval, so the truth is exact at any time, not only at IMU samples.

Heading ``psi`` is continuous (never wrapped), so truth headings can be differenced; wrap the
errors when comparing with an estimate.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from service.estimator.angles import wrap
from service.estimator.vehicle import X, Y

from .scenario import VehicleSpec

#: 1/s: longitudinal acceleration per m/s of speed error, before the ``accel`` limit. The speed
#: settles with a 0.5 s time constant once the limit no longer binds.
SPEED_GAIN = 2.0
#: 1/s: rate at which body-lateral velocity (side-slip) is driven back to zero. The centripetal
#: term alone keeps it at zero in continuous time; this removes what the zero-order hold leaves.
LATERAL_GAIN = 1.0
#: Below this |wz * t| the closed forms lose digits to cancellation: use their Taylor series.
_SERIES_BELOW = 1e-2


def _rotation_integrals(w: float, t: float) -> tuple[float, float, float, float]:
    """``(mc, ms, nc, ns)`` with ``M(t) = int_0^t R(w s) ds = [[mc, -ms], [ms, mc]]`` and
    ``N(t) = int_0^t M(s) ds = [[nc, -ns], [ns, nc]]``."""
    th = w * t
    if abs(th) < _SERIES_BELOW:
        th2 = th * th
        mc = t * (1.0 - th2 / 6.0 + th2 * th2 / 120.0)  # sin(th) / w
        ms = t * th * (0.5 - th2 / 24.0 + th2 * th2 / 720.0)  # (1 - cos th) / w
        nc = t * t * (0.5 - th2 / 24.0 + th2 * th2 / 720.0)  # (1 - cos th) / w^2
        ns = t * t * th * (1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0)  # (th - sin th) / w^2
        return mc, ms, nc, ns
    one_minus_cos = 2.0 * math.sin(0.5 * th) ** 2  # no cancellation, unlike 1 - cos(th)
    sin_th = math.sin(th)
    return sin_th / w, one_minus_cos / w, one_minus_cos / (w * w), (th - sin_th) / (w * w)


def flow(xv, u, t: float) -> np.ndarray:
    """Exact state after ``t`` seconds from ``xv = [psi, vx, vy, x, y]`` with constant inputs
    ``u = [wz, fx, fy]``: ``psi + wz t``, ``v + R(psi) M(t) f``, ``p + v t + R(psi) N(t) f``."""
    psi, vx, vy, x, y = (float(a) for a in xv)
    wz, fx, fy = (float(a) for a in u)
    mc, ms, nc, ns = _rotation_integrals(wz, t)
    c, s = math.cos(psi), math.sin(psi)
    mfx, mfy = mc * fx - ms * fy, ms * fx + mc * fy
    nfx, nfy = nc * fx - ns * fy, ns * fx + nc * fy
    return np.array(
        [
            psi + wz * t,
            vx + c * mfx - s * mfy,
            vy + s * mfx + c * mfy,
            x + vx * t + c * nfx - s * nfy,
            y + vy * t + s * nfx + c * nfy,
        ]
    )


@dataclass(frozen=True)
class Trajectory:
    """The truth at IMU sample times: ``x[k]`` at ``t[k]``; ``u[k]`` holds on ``(t[k], t[k+1]]``
    (the interval the IMU sample at ``t[k+1]`` reports)."""

    t: np.ndarray  # (K+1,) s, t[0] = 0
    x: np.ndarray  # (K+1, 5) [psi, vx, vy, x, y]
    u: np.ndarray  # (K, 3) [wz, fx, fy], noiseless true inputs
    completed: bool  # True if the route was finished, False if duration_max stopped it

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def state_at(self, t: float) -> np.ndarray:
        """Exact truth at any ``t`` in ``[0, duration]``."""
        if not 0.0 <= t <= self.t[-1]:
            raise ValueError(f"t = {t} s is outside the run [0, {self.t[-1]}] s")
        k = int(np.searchsorted(self.t, t, side="right")) - 1
        if self.t[k] == t:
            return self.x[k].copy()
        return flow(self.x[k], self.u[k], t - self.t[k])


def control(vehicle: VehicleSpec, xv, target) -> tuple[float, float, float]:
    """Inputs ``(wz, fx, fy)`` that steer toward ``target`` and hold the cruise speed."""
    psi, vx, vy, x, y = xv
    c, s = math.cos(psi), math.sin(psi)
    v_forward = c * vx + s * vy
    v_lateral = -s * vx + c * vy
    heading_error = wrap(math.atan2(target[1] - y, target[0] - x) - psi)
    wz = _clip(vehicle.heading_gain * heading_error, vehicle.max_turn_rate)
    fx = _clip(SPEED_GAIN * (vehicle.speed - v_forward), vehicle.accel)
    # In the body frame v_lateral' = fy - wz v_forward: the centripetal term turns the velocity
    # with the body, the gain term damps any side-slip.
    fy = v_forward * wz - LATERAL_GAIN * v_lateral
    return wz, fx, fy


def drive(
    vehicle: VehicleSpec, route: np.ndarray, rate_hz: float, duration_max: float
) -> Trajectory:
    """Drive from rest at the origin, heading 0, through ``route`` (waypoints in visiting order,
    laps unrolled); stop at the last waypoint or when the next interval would pass
    ``duration_max``. Control is computed at the start of each IMU interval and held over it."""
    xv = np.zeros(5)
    states, inputs = [xv], []
    target, k = 0, 0
    while True:
        while (
            target < len(route) and math.dist(route[target], xv[[X, Y]]) < vehicle.waypoint_radius
        ):
            target += 1
        completed = target == len(route)
        if completed or (k + 1) / rate_hz > duration_max:
            break
        u = control(vehicle, xv, route[target])
        # Times are k / rate, not accumulated sums, so they agree with the IMU sample times.
        xv = flow(xv, u, (k + 1) / rate_hz - k / rate_hz)
        states.append(xv)
        inputs.append(u)
        k += 1
    t = np.arange(k + 1) / rate_hz
    u = np.array(inputs).reshape(-1, 3)
    return Trajectory(_frozen(t), _frozen(np.array(states)), _frozen(u), completed)


def _clip(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a

