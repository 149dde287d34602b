"""The estimator interface: a time-ordered sample buffer with a delayed fusion horizon.

As PX4's EKF2 does, the filter runs ``latency`` seconds behind the newest IMU sample, so a camera
frame that arrives late (after newer IMU samples) is still fused at its own time; frames older
than the horizon are rejected and counted. An output predictor carries the vehicle estimate from
the horizon to the newest IMU sample for publishing. Fusion depends only on the order in which
samples are added, never on a clock, so replaying a recorded input stream is bit-identical.
"""
from __future__ import annotations

from collections import Counter, deque

import numpy as np

from .estimator import vehicle
from .estimator.filter import EkfSlam, FrameResult, TimeError
from .estimator.sequencer import Sequencer
from .estimator.state import StateError
from .samples import BearingFrame, ImuSample


class FusionBuffer:
    def __init__(self, filt: EkfSlam, latency: float = 0.15, max_future: float = 2.0):
        if not (latency >= 0.0 and max_future > 0.0):
            raise ValueError("latency must be >= 0 and max_future > 0")
        self.filt = filt
        self.latency = float(latency)
        self.max_future = float(max_future)
        self.sequencer = Sequencer(filt)
        self._imu: deque[ImuSample] = deque()  # accepted, not yet fused (newer than the horizon)
        self.latest_imu_t: float | None = None
        self.rejected: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self.results: deque[FrameResult] = deque(maxlen=256)  # fused frames not yet published

    # --- input -------------------------------------------------------------------------------
    def add(self, sample: ImuSample | BearingFrame) -> str | None:
        """Take one sample; returns the rejection reason, or None if it was accepted."""
        reason = self._add_imu(sample) if isinstance(sample, ImuSample) else self._add_frame(sample)
        if reason:
            self.rejected[reason] += 1
        else:
            self.accepted["imu" if isinstance(sample, ImuSample) else "frame"] += 1
        return reason

    def _add_imu(self, s: ImuSample) -> str | None:
        if self.latest_imu_t is not None:
            if s.t <= self.latest_imu_t:
                return "imu_not_increasing"
            if s.t > self.latest_imu_t + self.max_future:
                return "imu_time_jump"
        self.latest_imu_t = s.t
        self._imu.append(s)
        self._fuse_to(s.t - self.latency)
        return None

    def _add_frame(self, f: BearingFrame) -> str | None:
        filt_t = self.filt.t
        if filt_t is not None and f.t < filt_t:
            return "frame_late"
        if self.latest_imu_t is None:
            return "frame_before_imu"
        if f.t > self.latest_imu_t + self.max_future:
            return "frame_future"
        self.sequencer.add_frame(f)
        return None

    # --- fusion ------------------------------------------------------------------------------
    def _fuse_to(self, horizon: float) -> None:
        while self._imu and self._imu[0].t <= horizon:
            s = self._imu.popleft()
            try:
                self._advance(s)
            except (TimeError, StateError) as e:
                self.rejected[f"filter_{type(e).__name__}"] += 1
                self.last_error = str(e)

    def _advance(self, s: ImuSample) -> None:
        filt = self.filt
        gap = None if filt.t is None else s.t - filt.t
        if gap is not None and gap > filt.config.max_dt:
            # An IMU outage: bridge it with the new sample's inputs, in steps the filter accepts,
            # and say so. Frames inside the gap are fused on the way.
            self.rejected["imu_gap"] += 1
            step = filt.config.max_dt
            t = filt.t
            while s.t - t > step:
                t += step
                bridge = ImuSample(t, s.wz, s.fx, s.fy)
                self.results.extend(self.sequencer.add_imu(bridge))
        self.results.extend(self.sequencer.add_imu(s))

    def flush(self) -> None:
        """Fuse everything buffered (end of input)."""
        self._fuse_to(float("inf"))

    # --- output ------------------------------------------------------------------------------
    def output(self) -> tuple[float | None, np.ndarray, np.ndarray]:
        """The vehicle estimate and covariance predicted to the newest IMU sample."""
        filt = self.filt
        xv = filt.state.x[: vehicle.N_VEHICLE].copy()
        P = filt.state.P_vehicle.copy()
        t = filt.t
        pending = list(self._imu)
        if t is None:
            if not pending:
                return None, xv, P
            t = pending.pop(0).t  # the first sample starts the clock, as it will in the filter
        density = filt.propagator.imu_density
        for s in pending:
            dt = s.t - t
            if dt <= 0.0 or dt > filt.config.max_dt:
                continue
            xv, F_x, F_u = vehicle.propagate(xv, (s.wz, s.fx, s.fy), dt)
            P = F_x @ P @ F_x.T + F_u @ vehicle.input_noise(density, dt) @ F_u.T
            t = s.t
        return t, xv, P

    @property
    def buffered(self) -> dict:
        return {"imu": len(self._imu), "frames": self.sequencer.waiting}
