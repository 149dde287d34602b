"""The simulated pan-tilt camera: when frames are taken, where the camera points, what it sees.

A landmark is seen when its range is in ``[min_range, max_range]`` and its bearing in the camera
frame, ``bearing.predict`` with the frame's pan, is within ``+-fov / 2``. The reported bearing is
that plus Gaussian noise, wrapped; the pan is reported exactly.
"""
from __future__ import annotations

import math

import numpy as np

from service.estimator.angles import wrap
from service.estimator.bearing import predict
from service.estimator.vehicle import POSE, X, Y
from service.samples import BearingFrame

from .scenario import CameraSpec


def frame_times(spec: CameraSpec, t_end: float) -> np.ndarray:
    """``time_offset + j / rate_hz`` for every ``j >= 0`` with ``0 < t <= t_end``."""
    j_last = math.floor((t_end - spec.time_offset) * spec.rate_hz)
    t = spec.time_offset + np.arange(j_last + 1) / spec.rate_hz
    return t[(t > 0.0) & (t <= t_end)]


def pan_angles(spec: CameraSpec, times: np.ndarray, states: np.ndarray, landmarks: np.ndarray):
    """The pan at each frame time, given the true vehicle states at those times."""
    if spec.pan_policy == "fixed":
        return np.full(len(times), spec.pan)
    if spec.pan_policy == "sweep":
        phase = 2.0 * math.pi * times / spec.pan_period
        return spec.pan_center + spec.pan_amplitude * np.sin(phase)
    # "track": slew from the home position (pan 0 at t = 0) toward the landmark's body bearing at
    # no more than pan_rate_max. The target is in (-pi, pi] and the pan is not wrapped, so when
    # the landmark passes behind, the camera turns the long way round instead of through the stop.
    target_xy = landmarks[spec.track_id]
    pans = np.empty(len(times))
    pan, t_prev = 0.0, 0.0
    for j, (t, xv) in enumerate(zip(times, states)):
        target = predict(xv[list(POSE)], target_xy, 0.0, jacobians=False)
        step = spec.pan_rate_max * (t - t_prev)
        pan += min(max(target - pan, -step), step)
        pans[j], t_prev = pan, t
    return pans


def visible_bearings(spec: CameraSpec, xv, pan: float, landmarks: np.ndarray) -> dict[int, float]:
    """Noiseless camera-frame bearings ``{id: z}`` of the landmarks the camera sees."""
    ranges = np.hypot(landmarks[:, 0] - xv[X], landmarks[:, 1] - xv[Y])
    in_range = np.flatnonzero((ranges >= spec.min_range) & (ranges <= spec.max_range))
    pose = xv[list(POSE)]
    seen = {}
    for i in in_range.tolist():
        z = predict(pose, landmarks[i], pan, jacobians=False)
        if abs(z) <= 0.5 * spec.fov:
            seen[i] = z
    return seen


def bearing_frames(
    spec: CameraSpec,
    times: np.ndarray,
    states: np.ndarray,
    landmarks: np.ndarray,
    rng: np.random.Generator,
    range_rng: np.random.Generator | None = None,
) -> list[BearingFrame]:
    """A frame at each time, from the true states there; bearings sorted by landmark id."""
    pans = pan_angles(spec, times, states, landmarks)
    # One draw per landmark per frame, seen or not: a landmark's noise in a frame then does not
    # depend on which others are visible, so two camera set-ups compared on one seed share it.
    noise = spec.sigma * rng.standard_normal((len(times), len(landmarks)))
    # Range noise from a stream of its own: scenarios without ranges keep their bearings.
    range_noise = None
    if spec.range_sigma > 0:
        if range_rng is None:
            raise ValueError("camera.range_sigma > 0 needs range_rng, the ranges' noise stream")
        range_noise = spec.range_sigma * range_rng.standard_normal((len(times), len(landmarks)))
    frames = []
    for j, (t, xv, pan) in enumerate(zip(times.tolist(), states, pans.tolist())):
        seen = visible_bearings(spec, xv, pan, landmarks)
        obs = tuple((i, wrap(z + noise[j, i])) for i, z in sorted(seen.items()))
        ranges: tuple = ()
        if range_noise is not None:
            ranges = tuple((i, max(1e-3, math.hypot(*(landmarks[i] - xv[[X, Y]])) + range_noise[j, i]))
                           for i, _ in obs)
        frames.append(BearingFrame(t, pan, obs, spec.sigma, ranges))
    return frames
