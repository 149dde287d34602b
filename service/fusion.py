"""The estimator interface: a time-ordered sample buffer with a delayed fusion horizon.

As PX4's EKF2 does, the filter runs ``latency`` seconds behind the newest IMU sample, so a camera
frame that arrives late (after newer IMU samples) is still fused at its own time; frames older
than the horizon are rejected and counted. An output predictor carries the vehicle estimate from
the horizon to the newest IMU sample for publishing. Fusion depends only on the order in which
samples are added, never on a clock, so replaying a recorded input stream is bit-identical.

The buffer has a front and a back. The front (``add``) decides, from the input order alone,
what is accepted and when the horizon moves; the back (the sequencer and the filter) does the
fusion. The front hands the back its work through ``executor`` (inline by default; the service's
fusion worker, service/worker.py, runs it off the loop thread), so both give the same numbers.
The output predictor starts from the *anchor*: the vehicle estimate after the last motion sample
the back has fused, published after each of its jobs.
"""
from __future__ import annotations

import dataclasses
import math
from collections import Counter, defaultdict, deque
from dataclasses import dataclass

import numpy as np

from .estimator import vehicle
from .estimator.filter import EkfSlam, FrameResult, TimeError
from .estimator.sequencer import Sequencer
from .estimator.state import StateError
from .health import Flag, Health
from .sensors import SENSORS, Registry, Sensor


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

    #: s: a forward outage up to this long is bridged (the mean carried on the held inputs);
    #: a longer one, or a clock that went backwards, only re-anchors.
    max_bridge: float = 60.0

    def sigmas(self, gap: float, speed_sigma: float = 0.0, speed: float = 0.0) -> np.ndarray:
        """``speed``: the part of the motion the mean could not follow (0 when it was carried
        through the gap, the vehicle's speed when the gap's length is unknown)."""
        gap = max(0.0, float(gap))
        s_psi = min(self.yaw_rate * gap, math.pi)
        s_v = min(self.accel * gap, self.max_speed)
        s_p = min((speed + speed_sigma + 0.5 * self.accel * gap) * gap, self.max_speed * gap)
        return np.array([s_psi, s_v, s_v, s_p, s_p])

    def for_vehicle(self, gap: float, xv, Pvv, mean_followed: bool = True) -> np.ndarray:
        """The growth for this vehicle estimate; ``mean_followed``: the mean was carried
        through the gap (else it stayed put while the vehicle moved at its speed)."""
        speed = 0.0 if mean_followed else math.hypot(xv[vehicle.VX], xv[vehicle.VY])
        return self.sigmas(gap, vehicle.speed_sigma(Pvv), speed if math.isfinite(speed) else 0.0)


class FusionBuffer:
    def __init__(self, filt: EkfSlam, latency: float = 0.15, max_future: float = 2.0,
                 gap_model: GapModel | None = None, rejoin_after: int = 10,
                 min_frame_interval: float = 0.02, health: Health | None = None,
                 registry: Registry | None = None, executor=None):
        """``executor``: runs the back's jobs (``submit(fn, *args)``), e.g. a FusionWorker;
        None runs them at once."""
        if not (latency >= 0.0 and max_future > 0.0 and rejoin_after >= 1 and min_frame_interval >= 0.0):
            raise ValueError("latency must be >= 0, max_future > 0, rejoin_after >= 1, min_frame_interval >= 0")
        self.filt = filt
        self.latency = float(latency)
        self.max_future = float(max_future)
        self.gap_model = gap_model or GapModel()
        self.rejoin_after = int(rejoin_after)
        self.min_frame_interval = float(min_frame_interval)
        self.health = health or Health()
        self.registry = registry or SENSORS
        self.executor = executor
        self.run = executor.submit if executor is not None else _call  # run(fn, *args): a job of the back
        # The motion input ("imu": the IMU, or whatever the filter propagates with).
        self._imu: deque = deque()  # accepted, newer than the horizon (not yet handed to the back)
        # Accepted motion samples the output predictor may still need: (index, sample), until
        # the anchor says the back has fused them.
        self._recent: deque = deque()
        self._index = 0  # of the last accepted motion sample
        self._steps: dict = {}  # the output predictor's mean steps per sample (see _mean_steps)
        #: The filter's time once the back has done the work handed to it: the front's
        #: decisions use this, never the filter's own clock, so they depend on input order only.
        self.t_fused: float | None = filt.t
        self._other_timeline: list = []  # consistent samples off the current clock
        # Recently accepted measurement times, per kind (duplicates).
        self._times: defaultdict[str, deque[float]] = defaultdict(lambda: deque(maxlen=64))
        self.latest_imu_t: float | None = None
        self._on_clock = 0  # samples accepted on the current clock
        self.rejected: Counter[str] = Counter()
        self.sequencer = Sequencer(filt, self.rejected)
        self.accepted: Counter[str] = Counter()
        self.results: deque[FrameResult] = deque(maxlen=256)  # fused frames not yet published
        self.last_error: str | None = None
        self._resume: tuple | None = None  # (checkpoint time, callback): see resume()
        # The back's side.
        self._fused_index = 0  # of the last motion sample the back has fused
        self._anchor = self._current_anchor()

    # --- input -------------------------------------------------------------------------------
    def add(self, sample) -> str | None:
        """Take one sample of any registered kind; returns the rejection reason, or None if it
        was accepted. The filter's motion input drives the clock, every other kind waits for it."""
        sensor = self.registry.of(sample)
        motion = isinstance(sample, self.filt.motion.sample_type)
        if motion:
            reason = self._add_imu(sample)
        elif not self.uses(sample):
            reason = f"{sensor.label}_unused"
        else:
            reason = self._add_measurement(sensor, sample)
        if reason:
            self.rejected[reason] += 1
        else:
            self.accepted[sensor.label] += 1
        return reason

    def uses(self, sample) -> bool:
        """Has the filter a model for this sample? (The IMU of a robot that runs on odometry
        has none: it is counted as unused, which is not bad input.)"""
        return isinstance(sample, self.filt.motion.sample_type) or type(sample) in self.filt.updates

    def _add_imu(self, s) -> str | None:
        if self._resume is not None and self.latest_imu_t is None:
            self._resume_reanchor(s)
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

    def _accept_imu(self, s) -> None:
        last = self.latest_imu_t if self.latest_imu_t is not None else self.t_fused
        if last is not None and s.t - last > self.filt.config.max_dt:
            # Flagged on arrival, not when the gap reaches the fusion horizon: the output
            # predictor publishes across it at once.
            self.health.event(Flag.IMU_GAP_BRIDGED, s.t)
            if s.t - last > 1.0:
                self.health.event(Flag.FILTER_RESET, s.t)
        self.latest_imu_t = s.t
        self._on_clock += 1
        self._index += 1
        self._imu.append((self._index, s))
        self._recent.append((self._index, s))
        self._fuse_to(s.t - self.latency)

    def _add_measurement(self, sensor: Sensor, m) -> str | None:
        filt_t = self.t_fused
        if filt_t is not None and m.t < filt_t:
            return f"{sensor.label}_late"
        # Before the first motion sample of a clock nothing can be fused: its interval is unknown.
        if self.latest_imu_t is None or (filt_t is None and m.t < self._imu[0][1].t):
            return f"{sensor.label}_before_imu"
        if m.t > self.latest_imu_t + self.max_future:
            return f"{sensor.label}_future"
        if sensor.dedupe:
            # A camera gives one frame per exposure: a frame at (nearly) the time of one already
            # taken is a duplicate or a flood, and fusing it again would count its bearings twice.
            times = self._times[sensor.kind]
            if any(abs(m.t - t) < self.min_frame_interval for t in times):
                return f"{sensor.label}_duplicate"
            times.append(m.t)
        self.run(self.sequencer.add_measurement, m)
        return None

    # --- clocks ------------------------------------------------------------------------------
    def _reanchor(self, samples: list) -> None:
        """Leave the old clock for the new one that ``samples`` run on; the map is kept."""
        old = self.latest_imu_t
        self.flush()  # what the old clock still had behind the horizon
        self.run(self._drop_waiting)
        self._times.clear()
        t0 = samples[0].t
        if self._on_clock < self.rejoin_after:
            # The old clock had fewer samples than the new one needs to be believed: it was
            # the outlier (a stray sample before the stream began). Nothing was integrated on
            # it, so the filter only takes the new time.
            if self.t_fused is not None:
                self.run(self.filt_reanchor, t0, np.zeros(vehicle.N_VEHICLE))
                self.t_fused = t0
            self.rejected["imu_clock_outlier"] += 1
        elif old is not None and self.t_fused is not None and 0.0 < t0 - self.t_fused <= self.gap_model.max_bridge:
            # The same clock after a long outage: the bridge in _advance carries the mean on
            # the first new sample's inputs and grows the covariance by the gap.
            self.rejected["imu_outage_rejoined"] += 1
        else:
            self._reanchor_filter(t0, self.gap_model.unknown_gap if old is None or t0 <= old else t0 - old,
                                  speed_unknown=True)
            self.rejected["imu_reanchored"] += 1
            self.health.event(Flag.CLOCK_JUMP, t0)
        self.latest_imu_t = None
        # The samples held off the old clock were counted as rejected when they came: they
        # are fused after all, and counted again as re-admitted (the last one is this call's).
        self.accepted["imu_readmitted"] += len(samples) - 1
        self._on_clock = 0
        for s in samples:
            self._accept_imu(s)

    def _reanchor_filter(self, t: float, gap: float, speed_unknown: bool = False) -> None:
        self.run(self._reanchor_now, t, gap, speed_unknown)
        self.t_fused = t

    # The back's jobs (run by the executor, in order).
    def _reanchor_now(self, t: float, gap: float, speed_unknown: bool = False) -> None:
        filt = self.filt
        filt.reanchor(t, self.gap_model.for_vehicle(gap, filt.state.x, filt.state.P_vehicle,
                                                    mean_followed=not speed_unknown))
        self.health.event(Flag.FILTER_RESET, t)

    def filt_reanchor(self, t: float, sigmas) -> None:
        self.filt.reanchor(t, sigmas)

    def _drop_waiting(self) -> None:
        self.rejected["frame_dropped_reanchor"] += self.sequencer.clear()

    # --- resume from a checkpoint (service/checkpoint.py) ------------------------------------
    def resume(self, t: float | None, on_reanchor=None) -> None:
        """The filter was restored from a checkpoint taken at data time ``t``: the first IMU
        sample re-anchors it there (never bridged on held inputs: the outage may be long and the
        vehicle moved), the vehicle covariance grown by the outage; ``on_reanchor(sigma)`` is
        then called with the position sigma from before."""
        self._resume = None if t is None else (float(t), on_reanchor)
        self.t_fused = self.filt.t
        self.publish_anchor()

    def _resume_reanchor(self, s) -> None:
        assert self._resume is not None
        (t_ck, callback), self._resume = self._resume, None
        gap = s.t - t_ck if s.t > t_ck else self.gap_model.unknown_gap
        self.run(self._resume_now, s.t, gap, callback)
        self.t_fused = s.t
        self.rejected["imu_resumed"] += 1

    def _resume_now(self, t: float, gap: float, callback) -> None:
        before = vehicle.position_sigma(self.filt.state.P_vehicle)
        # The mean stayed put while the vehicle moved on.
        self._reanchor_now(t, gap, speed_unknown=True)
        if callback is not None:
            callback(before)

    # --- fusion ------------------------------------------------------------------------------
    def _fuse_to(self, horizon: float) -> None:
        """Hand the back the motion samples the horizon has passed."""
        while self._imu and self._imu[0][1].t <= horizon:
            index, s = self._imu.popleft()
            self.t_fused = s.t
            self.run(self._fuse, index, s)
        fused = self._fused_index if self.executor is None else self._anchor[0]
        while self._recent and self._recent[0][0] <= fused:
            self._recent.popleft()

    def _fuse(self, index: int, s) -> None:
        self._fused_index = index
        try:
            self._advance(s)
        except TimeError as e:
            # The filter cannot integrate to this sample (should not happen after the
            # checks above): re-anchor there rather than reject every later sample.
            self.rejected["filter_TimeError"] += 1
            self.last_error = str(e)
            if self.filt.t is None or s.t > self.filt.t:
                self._reanchor_now(s.t, 0.0 if self.filt.t is None else s.t - self.filt.t)
        except StateError as e:
            # Rolled back by the filter: the state is the one before the sample or frame.
            self.rejected["filter_StateError"] += 1
            self.last_error = str(e)
            self.health.event(Flag.NUMERICAL_FAULT, self.filt.t)

    def _advance(self, s) -> None:
        filt = self.filt
        gap = None if filt.t is None else s.t - filt.t
        max_dt = filt.config.max_dt
        if gap is not None and gap > max_dt:
            # An IMU outage: carry the mean with the new sample's inputs, in equal steps the
            # filter accepts (frames inside the gap are fused on the way), and grow the
            # covariance for the inputs nobody measured.
            self.rejected["imu_gap"] += 1
            t0 = filt.t
            steps = math.ceil(gap / max_dt)
            speed_sigma = vehicle.speed_sigma(filt.state.P_vehicle)
            grown = np.zeros(vehicle.N_VEHICLE)
            for i in range(1, steps + 1):
                # Grow step by step, so frames inside the gap see the uncertainty of their time.
                target = np.square(self.gap_model.sigmas(gap * i / steps, speed_sigma))
                filt.state.inflate_vehicle(np.sqrt(np.maximum(target - grown, 0.0)))
                grown = target
                if i < steps:
                    bridge = dataclasses.replace(s, t=t0 + gap * i / steps)
                    self.results.extend(self.sequencer.add_motion(bridge))
        self.results.extend(self.sequencer.add_motion(s))

    def flush(self) -> None:
        """Fuse everything buffered (end of input)."""
        self._fuse_to(float("inf"))

    # --- output ------------------------------------------------------------------------------
    def _current_anchor(self) -> tuple:
        st = self.filt.state
        return (self._fused_index, self.filt.t, st.x[: vehicle.N_VEHICLE].copy(), st.P_vehicle.copy())

    def publish_anchor(self) -> None:
        """The back, after each of its jobs: what the output predictor starts from (one
        reference swap, so the loop reads it whole while the next job runs)."""
        self._anchor = self._current_anchor()

    @property
    def anchor_t(self) -> float | None:
        return self.filt.t if self.executor is None else self._anchor[1]

    @property
    def anchor(self) -> tuple:
        """(index of the last fused motion sample, its time, vehicle mean, vehicle covariance).
        Run inline, the filter as it stands; behind an executor, the last one published."""
        return self._current_anchor() if self.executor is None else self._anchor

    def output(self) -> tuple[float | None, np.ndarray, np.ndarray]:
        """The vehicle estimate and covariance predicted to the newest IMU sample."""
        fused, t, xv, P = self.anchor
        while self._recent and self._recent[0][0] <= fused:
            self._recent.popleft()
        pending = list(self._recent)  # the anchor's arrays are never written: no copy
        cache = self._steps
        for i in [i for i in cache if i <= fused]:
            del cache[i]
        filt = self.filt
        if t is None:
            if not pending:
                return None, xv, P
            t = pending.pop(0)[1].t  # the first sample starts the clock, as it will in the filter
        max_dt = filt.config.max_dt
        longest = self.gap_model.max_bridge + self.max_future + self.latency
        for index, s in pending:
            dt = s.t - t
            if dt <= 0.0:
                continue
            if dt > longest:
                # Samples of a new clock while the fusion worker has not re-anchored yet: the
                # prediction stops on the old one (the next anchor starts on the new clock).
                break
            try:
                steps = self._mean_steps(cache, index, s, t, xv, dt)
                P_next = P
                for X_x, Q in steps[1]:
                    P_next = X_x @ P_next @ X_x.T + Q
                if dt > max_dt:
                    P_next = P_next + np.diag(np.square(self.gap_model.sigmas(dt, vehicle.speed_sigma(P))))
            except (ArithmeticError, ValueError):
                break
            xv_next = steps[0]
            if not (np.isfinite(xv_next).all() and np.isfinite(P_next).all()):
                break  # publish the last finite prediction; the fused path rolls back too
            xv, P, t = xv_next, P_next, s.t
        return t, xv, P

    def _mean_steps(self, cache: dict, index: int, s, t: float, xv: np.ndarray, dt: float) -> tuple:
        """The mean after sample ``s`` from ``(t, xv)``, and the (X_x, Q) of each step: as the
        fused path does, a gap is crossed in equal steps on the sample's inputs. They depend on
        the mean only, which is the same from one state message to the next until an update
        moves the anchor: kept per sample for that start (compared bit for bit), so a message
        costs a covariance product per pending sample, and the result is the same as without."""
        hit = cache.get(index)
        if hit is not None and hit[0] == t and (hit[1] is xv or np.array_equal(hit[1], xv)):
            return hit[2]
        n = max(1, math.ceil(dt / self.filt.config.max_dt))
        xv_next, products = xv, []
        for _ in range(n):
            xv_next, X_x, Q = self.filt.motion.propagate(xv_next, s, dt / n)
            products.append((X_x, Q))
        result = (xv_next, products)
        cache[index] = (t, xv, result)
        return result

    @property
    def buffered(self) -> dict:
        return {"imu": len(self._imu), "frames": self.sequencer.waiting}


def _call(fn, *args) -> None:
    fn(*args)
