"""Simulated wheel odometry: the true forward speed and yaw rate over each interval, plus noise.

Sample ``k`` at ``t_k`` reports the interval ``(t_{k-1}, t_k]`` as the estimator expects (its
values hold over the interval that ends at its time): the yaw rate is the heading change over
the interval divided by its length (exact), the forward speed the body-x speed at its middle
(second order). The noise is white with the given densities: its standard deviation over an
interval ``dt`` is ``density / sqrt(dt)``, as the filter's odometry model assumes.
"""
from __future__ import annotations

import math

import numpy as np

from service.estimator.angles import wrap
from service.estimator.vehicle import PSI, VX, VY
from service.samples import OdometrySample

from .scenario import OdometrySpec
from .trajectory import Trajectory


def odometry_samples(spec: OdometrySpec, truth: Trajectory, rng: np.random.Generator) -> list[OdometrySample]:
    if not spec.rate_hz > 0:
        return []
    dt = 1.0 / spec.rate_hz
    times = np.arange(1, int(truth.duration * spec.rate_hz) + 1) * dt
    noise = rng.standard_normal((len(times), 2)) * np.array([spec.speed_density, spec.yaw_rate_density]) / math.sqrt(dt)
    out = []
    prev = truth.state_at(0.0)
    for k, t in enumerate(times.tolist()):
        now = truth.state_at(t)
        mid = truth.state_at(t - 0.5 * dt)
        c, s = math.cos(mid[PSI]), math.sin(mid[PSI])
        forward = c * mid[VX] + s * mid[VY]
        yaw_rate = wrap(now[PSI] - prev[PSI]) / dt
        out.append(OdometrySample(t, forward + noise[k, 0], yaw_rate + noise[k, 1]))
        prev = now
    return out
