"""The estimator's health word: fault flags, as PX4's estimator status carries them, and the
rule that turns them into the published ``status``. Pure logic, no I/O, no clock of its own.

Event flags (a bridged gap, a clock jump, a rollback, a reset, rejected or dropped inputs) stay
raised for ``hold`` seconds of data time after the event, so a subscriber polling at any rate
sees them. Staleness is measured on the wall clock the service passes in (a replay passes none,
so its numbers and its flags never depend on when it runs). See docs/reliability.md.
"""
from __future__ import annotations

import enum
import threading
from collections import deque


class Flag(enum.IntFlag):
    IMU_STALE = 1 << 0  # no IMU sample accepted for imu_timeout (wall clock)
    CAMERA_STALE = 1 << 1  # frames came once but none accepted for camera_timeout (wall clock)
    IMU_GAP_BRIDGED = 1 << 2  # an IMU outage was bridged, covariance grown by the gap
    CLOCK_JUMP = 1 << 3  # the IMU clock jumped (reboot, wrap, restart): re-anchored
    NUMERICAL_FAULT = 1 << 4  # a prediction or frame was rolled back, or the state was repaired
    INNOVATION_FAILURES = 1 << 5  # most recent mapped bearings fail the innovation gate
    FILTER_RESET = 1 << 6  # a recovery changed the estimate (divergence, repair, re-anchor)
    RELOCALIZING = 1 << 7  # vehicle position sigma above relocalized_sigma after a reset
    INPUT_REJECTED = 1 << 8  # inputs were rejected recently (see diagnostics.rejected)
    OVERLOAD = 1 << 9  # input records dropped for the inbox's bounds
    # 1 << 10: unused (kept free so that the bits of the flags below stay as published)
    TICK_FAULT = 1 << 11  # an unexpected exception in the loop was caught and counted
    IMU_CLOCK_RATE = 1 << 12  # the IMU source's clock runs at another rate (SITL --speedup): unsupported
    IMU_LINK_DOWN = 1 << 13  # the IMU driver's link is down and reconnecting
    FUSION_BEHIND = 1 << 14  # the fused estimate lags the newest IMU sample: the state is dead reckoning from it


#: Flags that describe an event rather than a condition: held for ``hold`` seconds.
EVENTS = (Flag.IMU_GAP_BRIDGED | Flag.CLOCK_JUMP | Flag.NUMERICAL_FAULT | Flag.FILTER_RESET
          | Flag.INPUT_REJECTED | Flag.OVERLOAD | Flag.TICK_FAULT)


def names(word: int) -> list[str]:
    return [str(f.name).lower() for f in Flag if word & f]


class Health:
    def __init__(self, hold: float = 5.0, imu_timeout: float = 0.5, camera_timeout: float = 2.0):
        self.hold = float(hold)
        self.imu_timeout = float(imu_timeout)
        self.camera_timeout = float(camera_timeout)
        self._events: dict[Flag, float | None] = {}  # flag -> data time of the last event
        self._conditions = Flag(0)
        self.counts: dict[str, int] = {}
        # The fusion worker raises events while the loop reads the word (service/worker.py).
        self._lock = threading.Lock()
        self.last_imu_wall: float | None = None
        self.last_frame_wall: float | None = None
        self.frame_ever = False

    # --- events and conditions ---------------------------------------------------------------
    def event(self, flag: Flag, t: float | None) -> None:
        name = str(flag.name).lower()
        with self._lock:
            self._events[flag] = None if t is None else float(t)
            self.counts[name] = self.counts.get(name, 0) + 1

    def set(self, flag: Flag, on: bool) -> None:
        with self._lock:
            self._conditions = (self._conditions | flag) if on else (self._conditions & ~flag)

    def imu_arrived(self, wall: float | None) -> None:
        if wall is not None:
            self.last_imu_wall = wall

    def frame_arrived(self, wall: float | None) -> None:
        self.frame_ever = True
        if wall is not None:
            self.last_frame_wall = wall

    # --- the word ----------------------------------------------------------------------------
    def word(self, t: float | None, wall: float | None) -> int:
        with self._lock:
            w = self._conditions
            for flag, t_event in list(self._events.items()):
                if t_event is None and t is not None:
                    self._events[flag] = t_event = t  # raised before the filter had a time
                if t_event is None or t is None or t - t_event < self.hold or t < t_event:
                    w |= flag
        if wall is not None:
            if self.last_imu_wall is not None and wall - self.last_imu_wall > self.imu_timeout:
                w |= Flag.IMU_STALE
            if self.frame_ever and (self.last_frame_wall is None or wall - self.last_frame_wall > self.camera_timeout):
                w |= Flag.CAMERA_STALE
        return int(w)

    def age(self, wall: float | None) -> float | None:
        """Seconds since the last accepted IMU sample (wall clock), if known."""
        if wall is None or self.last_imu_wall is None:
            return None
        return max(0.0, wall - self.last_imu_wall)



def status(word: int, started: bool, healthy: bool, mapped: bool) -> str:
    """``tracking`` only for an estimate that is current, numerically sound, relocalized and
    consistent with its measurements."""
    if not started:
        return "waiting_for_imu"
    if not healthy:
        return "fault"
    if word & Flag.IMU_STALE:
        return "stale"
    if word & Flag.RELOCALIZING:
        return "relocalizing"
    if not mapped:
        return "dead_reckoning"
    if word & (Flag.INNOVATION_FAILURES | Flag.CAMERA_STALE | Flag.CLOCK_JUMP
               | Flag.NUMERICAL_FAULT | Flag.FILTER_RESET | Flag.IMU_CLOCK_RATE | Flag.IMU_LINK_DOWN
               | Flag.FUSION_BEHIND):
        return "degraded"
    return "tracking"


class InnovationMonitor:
    """Windowed innovation test of the mapped bearings: the filter has diverged when most of the
    recent bearings to landmarks it already trusts fail the gate, over enough of them."""

    def __init__(self, window: int = 40, min_count: int = 20, max_rejected: float = 0.5,
                 patience: int = 3):
        self.window: deque[bool] = deque(maxlen=window)
        self.min_count = min_count
        self.max_rejected = max_rejected
        self.patience = patience  # consecutive failing frames before a recovery
        self.failing_frames = 0
        self.coherent_frames = 0

    def add_frame(self, gated: list[bool], coherent: bool | None = None) -> tuple[bool, bool]:
        """``gated``: per mapped bearing of one frame, True if the gate rejected it;
        ``coherent``: whether one vehicle-pose error explains the frame's innovations (None:
        too few bearings to tell). Returns (failing now, recovery due). A recovery is due only
        for a lost vehicle (failing frames whose innovations are coherent), never for bearings
        that disagree among themselves (wrong associations, hostile frames): growing the
        covariance would let those through the gate."""
        if not gated:
            return self.failing, False
        self.window.extend(gated)
        failing = self.failing
        if failing:
            self.failing_frames += 1
            self.coherent_frames += coherent is True
        else:
            self.failing_frames = self.coherent_frames = 0
        due = self.failing_frames >= self.patience and self.coherent_frames * 2 > self.failing_frames
        if due:
            self.window.clear()
            self.failing_frames = self.coherent_frames = 0
        return failing, due

    @property
    def failing(self) -> bool:
        n = len(self.window)
        return n >= self.min_count and sum(self.window) > self.max_rejected * n
