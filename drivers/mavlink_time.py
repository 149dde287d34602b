"""Autopilot time onto the estimator clock (the service host's Unix time, in seconds).

Two estimates of ``offset = host - autopilot``: TIMESYNC round trips (the offset at the middle of
the round trip, best of the recent ones by round-trip time), and, until TIMESYNC answers, the
smallest ``arrival - stamp`` over a window (a message is never early, so the smallest is the
least delayed). The autopilot's time going backwards (a reboot) or jumping resets both.

Two more things it watches: older firmware's 32-bit microsecond RAW_IMU counter wrapping after
4294.967296 s (unwrapped, not taken for a reboot), and the autopilot's clock running at another
rate than the host's (SITL ``--speedup``), measured from the drift of the least delayed
``arrival - stamp`` and reported, since no offset can map such a clock.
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
#: A 32-bit microsecond counter (RAW_IMU.time_usec on older firmware) wraps at this (us).
US32 = 2**32
#: A backwards jump is that counter wrapping if the last value was within this of 2**32 and the
#: jump is within this of 2**32 (us): a margin for the link having been quiet around the wrap.
US32_WRAP_MARGIN = 60_000_000
#: Clock rate: the least delayed ``arrival - stamp`` of each segment of this length (host s) ...
RATE_SEGMENT = 0.5
#: ... over at least this span (host s) gives the autopilot clock's rate against the host's.
RATE_SPAN = 2.5
#: A rate this far from 1 (fraction) is a clock the mapping cannot follow (e.g. SITL --speedup).
RATE_TOLERANCE = 0.05


class ClockMapper:
    def __init__(self):
        self.counters: Counter[str] = Counter()
        self._arrival_offsets: deque[float] = deque(maxlen=WINDOW)
        self._sync: deque[tuple[float, float]] = deque(maxlen=10)  # (round trip, offset)
        self._last_stamp: float | None = None
        self._ms_wraps = 0
        self._us_last: int | None = None  # the last raw 32-bit microsecond stamp
        self._us_wraps = 0
        self._segment: tuple[float, float, float] | None = None  # (start, arrival, least delay)
        self._segments: deque[tuple[float, float]] = deque()  # (arrival, least delay) per segment
        #: The autopilot clock's rate against the host's (None until measured), and whether it is
        #: too far from 1 for the mapping (SITL --speedup).
        self.rate: float | None = None
        self.rate_mismatch = False

    def reset(self, why: str) -> None:
        self.counters[why] += 1
        self._arrival_offsets.clear()
        self._sync.clear()
        self._last_stamp = None
        self._segment = None
        self._segments.clear()

    def unwrap_ms(self, time_boot_ms: int) -> float:
        """``time_boot_ms`` is a uint32 that wraps after 49.7 days: unwrap it to seconds."""
        t = (time_boot_ms + self._ms_wraps * 2**32) / 1000.0
        if self._last_stamp is not None and self._last_stamp - t > 2**31 / 1000.0:
            self._ms_wraps += 1
            self.counters["ms_wrap"] += 1
            t += 2**32 / 1000.0
        return t

    def unwrap_us32(self, time_usec: int) -> float:
        """RAW_IMU ``time_usec`` (s). Older firmware fills it from a 32-bit microsecond counter
        that wraps after 4294.967296 s: a backwards jump of about 2**32 us from a value near 2**32
        is that wrap, unwrapped; any other backwards jump is left for ``map`` (a reboot)."""
        if time_usec >= US32:  # a 64-bit counter (or Unix time): nothing to unwrap
            if self._us_wraps:
                self.counters["us_wrap_abandoned"] += 1
            self._us_last, self._us_wraps = None, 0
            return time_usec / 1e6
        last = self._us_last
        wraps = self._us_wraps
        if last is not None:
            if time_usec < last:
                back = last - time_usec
                if last > US32 - US32_WRAP_MARGIN and abs(back - US32) < US32_WRAP_MARGIN:
                    wraps = self._us_wraps = wraps + 1
                    self.counters["us_wrap"] += 1
                elif back > REBOOT_BACKSTEP * 1e6:
                    wraps = self._us_wraps = 0  # a reboot: the counter starts again
                else:
                    return (time_usec + wraps * US32) / 1e6  # a late message: keep the last
            elif wraps and time_usec - last > US32 - 2 * US32_WRAP_MARGIN:
                return (time_usec + (wraps - 1) * US32) / 1e6  # a late one from before the wrap
        self._us_last = time_usec
        return (time_usec + wraps * US32) / 1e6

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
        self._measure_rate(arrival, arrival - stamp)
        return stamp + self.offset()

    def _measure_rate(self, arrival: float, delay: float) -> None:
        """If the autopilot's clock runs at ``rate`` times the host's, ``arrival - stamp`` drifts
        by ``1 - rate`` per host second. The least delay of each RATE_SEGMENT sheds the link's
        delays; the least of the older and of the newer half of the last RATE_SPAN s (so one late
        burst does not count) give the drift."""
        seg = self._segment
        if seg is not None and arrival - seg[0] < RATE_SEGMENT:
            if delay < seg[2]:
                self._segment = (seg[0], arrival, delay)
            return
        self._segment = (arrival, arrival, delay)
        if seg is None:
            return
        segs = self._segments
        segs.append((seg[1], seg[2]))
        while len(segs) > 4 and segs[-1][0] - segs[1][0] >= RATE_SPAN:
            segs.popleft()
        if segs[-1][0] - segs[0][0] < RATE_SPAN:
            return
        # A steady drift puts each half's least delay at the same end of it: the halves' middles
        # are as far apart as their least delays (and a clock without drift gives no small span).
        items = list(segs)[len(segs) % 2:]  # two halves of as many segments
        older, newer = items[: len(items) // 2], items[len(items) // 2:]
        a0, a1 = ((h[0][0] + h[-1][0]) / 2 for h in (older, newer))
        d0, d1 = (min(d for _, d in h) for h in (older, newer))
        self.rate = 1.0 - (d1 - d0) / (a1 - a0)
        mismatch = abs(self.rate - 1.0) > RATE_TOLERANCE
        if mismatch and not self.rate_mismatch:
            self.counters["rate_mismatch"] += 1
        self.rate_mismatch = mismatch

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
