"""The estimator interface: a time-ordered sample buffer with a delayed fusion horizon.

As PX4's EKF2 does, the filter runs ``latency`` seconds behind the newest IMU sample, so a camera
frame that arrives late (after newer IMU samples) is still fused at its own time; frames older
than the horizon are rejected and counted. An output predictor carries the vehicle estimate from
the horizon to the newest IMU sample for publishing. Fusion depends only on the order in which
samples are added, never on a clock, so replaying a recorded input stream is bit-identical.
"""
from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from .estimator import vehicle
from .estimator.filter import EkfSlam, FrameResult, TimeError
from .estimator.sequencer import Sequencer
from .estimator.state import StateError
from .health import Flag, Health
from .samples import BearingFrame, ImuSample


@dataclass(frozen=True)
class GapModel:
    """How much an outage of ``gap`` seconds grows the vehicle's uncertainty: during it the
    inputs are unknown, so the yaw rate and acceleration may differ from the held ones by up to
    these (one sigma). Conservative by design: a re-anchored filter that is too uncertain is
    re-localized by the map; one that is too confident is wrong and says it is tracking."""

    yaw_rate: float = 0.1  # rad/s
    accel: float = 0.5  # m/s^2
    max_speed: float = 10.0  # m/s: caps the velocity sigma
    unknown_gap: float = 10.0  # s: the outage assumed when a clock jump hides its length

    def sigmas(self, gap: float, speed_sigma: float = 0.0) -> np.ndarray:
        gap = max(0.0, float(gap))
        s_psi = min(self.yaw_rate * gap, math.pi)
        s_v = min(self.accel * gap, self.max_speed)
        s_p = min((speed_sigma + 0.5 * self.accel * gap) * gap, self.max_speed * gap)
        return np.array([s_psi, s_v, s_v, s_p, s_p])


class FusionBuffer:
    def __init__(self, filt: EkfSlam, latency: float = 0.15, max_future: float = 2.0,
                 gap_model: GapModel | None = None, rejoin_after: int = 10,
                 min_frame_interval: float = 0.01, health: Health | None = None):
        if not (latency >= 0.0 and max_future > 0.0 and rejoin_after >= 1 and min_frame_interval >= 0.0):
            raise ValueError("latency must be >= 0, max_future > 0, rejoin_after >= 1, min_frame_interval >= 0")
        self.filt = filt
        self.latency = float(latency)
        self.max_future = float(max_future)
        self.gap_model = gap_model or GapModel()
        self.rejoin_after = int(rejoin_after)
        self.min_frame_interval = float(min_frame_interval)
        self.health = health or Health()
        self.sequencer = Sequencer(filt)
        self._imu: deque[ImuSample] = deque()  # accepted, not yet fused (newer than the horizon)
        self._other_timeline: list[ImuSample] = []  # consistent samples off the current clock
        self._frame_times: deque[float] = deque(maxlen=64)  # recently accepted frames
        self.latest_imu_t: float | None = None
        self.rejected: Counter[str] = Counter()
        self.accepted: Counter[str] = Counter()
        self.results: deque[FrameResult] = deque(maxlen=256)  # fused frames not yet published
        self.last_error: str | None = None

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
        latest = self.latest_imu_t
        if latest is None or latest < s.t <= latest + self.max_future:
            self._other_timeline.clear()
            self._accept_imu(s)
            return None
        # Off the current clock: one such sample is an outlier (counted, ignored); a run of
        # consistent ones with nothing on the current clock between them is a new clock
        # (an outage longer than max_future, a reboot, a wrap, a restarted publisher).
        other = self._other_timeline
        if other and 0.0 < s.t - other[-1].t <= self.filt.config.max_dt:
            other.append(s)
        else:
            other[:] = [s]
        if len(other) >= self.rejoin_after:
            self._reanchor(list(other))
            other.clear()
            return None
        return "imu_not_increasing" if s.t <= latest else "imu_time_jump"

    def _accept_imu(self, s: ImuSample) -> None:
        self.latest_imu_t = s.t
        self._imu.append(s)
        self._fuse_to(s.t - self.latency)

    def _add_frame(self, f: BearingFrame) -> str | None:
        filt_t = self.filt.t
        if filt_t is not None and f.t < filt_t:
            return "frame_late"
        if self.latest_imu_t is None:
            return "frame_before_imu"
        if f.t > self.latest_imu_t + self.max_future:
            return "frame_future"
        # A camera gives one frame per exposure: a frame at (nearly) the time of one already
        # taken is a duplicate or a flood, and fusing it again would count its bearings twice.
        if any(abs(f.t - t) < self.min_frame_interval for t in self._frame_times):
            return "frame_duplicate"
        self._frame_times.append(f.t)
        self.sequencer.add_frame(f)
        return None

    # --- clocks ------------------------------------------------------------------------------
    def _reanchor(self, samples: list[ImuSample]) -> None:
        """Leave the old clock for the new one that ``samples`` run on; the map is kept."""
        old = self.latest_imu_t
        self.flush()  # what the old clock still had behind the horizon
        self.rejected["frame_dropped_reanchor"] += self.sequencer.clear()
        self._frame_times.clear()
        t0 = samples[0].t
        gap = t0 - old if old is not None and t0 > old else self.gap_model.unknown_gap
        self._reanchor_filter(t0, gap)
        self.rejected["imu_reanchored"] += 1
        self.health.event(Flag.CLOCK_JUMP, t0)
        self.latest_imu_t = None
        for s in samples:
            self._accept_imu(s)

    def _reanchor_filter(self, t: float, gap: float) -> None:
        filt = self.filt
        speed_sigma = math.sqrt(max(filt.state.P_vehicle[1, 1], filt.state.P_vehicle[2, 2], 0.0))
        filt.reanchor(t, self.gap_model.sigmas(gap, speed_sigma))
        self.health.event(Flag.FILTER_RESET, t)

    # --- fusion ------------------------------------------------------------------------------
    def _fuse_to(self, horizon: float) -> None:
        while self._imu and self._imu[0].t <= horizon:
            s = self._imu.popleft()
            try:
                self._advance(s)
            except TimeError as e:
                # The filter cannot integrate to this sample (should not happen after the
                # checks above): re-anchor there rather than reject every later sample.
                self.rejected["filter_TimeError"] += 1
                self.last_error = str(e)
                if self.filt.t is None or s.t > self.filt.t:
                    self._reanchor_filter(s.t, s.t - (self.filt.t or s.t))
            except StateError as e:
                # Rolled back by the filter: the state is the one before the sample or frame.
                self.rejected["filter_StateError"] += 1
                self.last_error = str(e)
                self.health.event(Flag.NUMERICAL_FAULT, self.filt.t)

    def _advance(self, s: ImuSample) -> None:
        filt = self.filt
        gap = None if filt.t is None else s.t - filt.t
        max_dt = filt.config.max_dt
        if gap is not None and gap > max_dt:
            # An IMU outage: carry the mean with the new sample's inputs, in equal steps the
            # filter accepts (frames inside the gap are fused on the way), and grow the
            # covariance for the inputs nobody measured.
            self.rejected["imu_gap"] += 1
            self.health.event(Flag.IMU_GAP_BRIDGED, s.t)
            t0 = filt.t
            steps = math.ceil(gap / max_dt)
            for i in range(1, steps):
                bridge = ImuSample(t0 + gap * i / steps, s.wz, s.fx, s.fy)
                self.results.extend(self.sequencer.add_imu(bridge))
            speed_sigma = math.sqrt(max(filt.state.P_vehicle[1, 1], filt.state.P_vehicle[2, 2], 0.0))
            filt.state.inflate_vehicle(self.gap_model.sigmas(gap, speed_sigma))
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
            try:
                xv_next, F_x, F_u = vehicle.propagate(xv, (s.wz, s.fx, s.fy), dt)
                P_next = F_x @ P @ F_x.T + F_u @ vehicle.input_noise(density, dt) @ F_u.T
            except (ArithmeticError, ValueError):
                break
            if not (np.all(np.isfinite(xv_next)) and np.all(np.isfinite(P_next))):
                break  # publish the last finite prediction; the fused path rolls back too
            xv, P, t = xv_next, P_next, s.t
        return t, xv, P

    @property
    def buffered(self) -> dict:
        return {"imu": len(self._imu), "frames": self.sequencer.waiting}
