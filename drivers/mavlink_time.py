"""Autopilot time onto the estimator clock (the service host's Unix time, in seconds).

Two estimates of ``offset = host - autopilot``: TIMESYNC round trips (the offset at the middle of
the round trip, best of the recent ones by round-trip time), and, until TIMESYNC answers, the
smallest ``arrival - stamp`` over a window (a message is never early, so the smallest is the
least delayed). The autopilot's time going backwards (a reboot) or jumping resets both.
"""
from __future__ import annotations

from collections import Counter, deque

#: The autopilot's clock going back by more than this is a reboot (s).
REBOOT_BACKSTEP = 0.5
#: A forward jump larger than this is not a gap in the data but a clock change (s).
MAX_FORWARD_JUMP = 30.0
#: Stamps above this are Unix time (s), below it boot time (as receivers of MAVLink tell them apart).
UNIX_THRESHOLD = 1e9
WINDOW = 200


class ClockMapper:
    def __init__(self):
        self.counters: Counter[str] = Counter()
        self._arrival_offsets: deque[float] = deque(maxlen=WINDOW)
        self._sync: deque[tuple[float, float]] = deque(maxlen=10)  # (round trip, offset)
        self._last_stamp: float | None = None
        self._ms_wraps = 0

    def reset(self, why: str) -> None:
        self.counters[why] += 1
        self._arrival_offsets.clear()
        self._sync.clear()
        self._last_stamp = None

    def unwrap_ms(self, time_boot_ms: int) -> float:
        """``time_boot_ms`` is a uint32 that wraps after 49.7 days: unwrap it to seconds."""
        t = (time_boot_ms + self._ms_wraps * 2**32) / 1000.0
        if self._last_stamp is not None and self._last_stamp - t > 2**31 / 1000.0:
            self._ms_wraps += 1
            self.counters["ms_wrap"] += 1
            t += 2**32 / 1000.0
        return t

    def unwrap_gimbal_ms(self, time_boot_ms: int) -> float:
        """A second stream's uint32 milliseconds: unwrapped with the wraps the IMU stream saw."""
        return (time_boot_ms + self._ms_wraps * 2**32) / 1000.0

    def timesync(self, sent_host: float, received_host: float, autopilot_s: float) -> None:
        rtt = received_host - sent_host
        if rtt < 0 or rtt > 1.0:
            self.counters["timesync_discarded"] += 1
            return
        self._sync.append((rtt, sent_host + rtt / 2 - autopilot_s))

    def map(self, stamp: float, arrival: float) -> float:
        """The host time of an autopilot stamp (s)."""
        if stamp > UNIX_THRESHOLD:
            return stamp  # already Unix time, as some autopilots send when synced to GPS
        last = self._last_stamp
        if last is not None:
            if stamp < last - REBOOT_BACKSTEP:
                self.reset("autopilot_reboot")
            elif stamp > last + MAX_FORWARD_JUMP:
                self.reset("autopilot_time_jump")
        self._last_stamp = stamp
        self._arrival_offsets.append(arrival - stamp)
        return stamp + self.offset()

    def to_host(self, stamp: float) -> float | None:
        """Map a stamp of another stream of the same autopilot without updating the estimate."""
        if stamp > UNIX_THRESHOLD:
            return stamp
        if not (self._sync or self._arrival_offsets):
            return None
        return stamp + self.offset()

    def offset(self) -> float:
        if self._sync:
            return min(self._sync)[1]  # the shortest round trip is the most accurate
        return min(self._arrival_offsets)

    @property
    def source(self) -> str:
        return "timesync" if self._sync else "arrival"
