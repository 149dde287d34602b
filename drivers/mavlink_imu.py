"""IMU from an autopilot over MAVLink (any pymavlink connection string, or a .tlog replay).

It waits for the vehicle's heartbeat, asks for HIGHRES_IMU at the configured rate with
MAV_CMD_SET_MESSAGE_INTERVAL (checking COMMAND_ACK, asking again periodically because ground
stations reset rates), falls back to SCALED_IMU, then RAW_IMU, when HIGHRES_IMU does not come,
sends its own heartbeat, converts units and frames, maps autopilot time onto the host clock and
reports link health. Optionally it sends the estimate back as ODOMETRY.

A dead link (TCP EOF or reset, a socket error, or no message from the vehicle for
``link_timeout`` s) is closed and opened again with exponential back-off (BACKOFF_FIRST doubling
to BACKOFF_MAX), on TCP, UDP and serial alike; after it comes back the streams are asked for
again, preferred message first. On a fallback stream the preferred HIGHRES_IMU is asked for again
every ``retry_preferred_every`` s; when it comes the fallback streams are cancelled (interval -1).

Frames: MAVLink body axes are FRD (x forward, y right, z down); the estimator's are x forward,
y left, z up, so ``fy = -yacc`` and ``wz = -zgyro``.
"""
from __future__ import annotations

import logging
import math
import os
import socket
import threading
import time
from typing import Any
from collections import Counter, deque

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: ODOMETRY is MAVLink 2
from pymavlink import mavutil  # noqa: E402

from service.protocol import encode_imu  # noqa: E402
from service.samples import ImuSample  # noqa: E402

from .base import ESTIMATE_SINK, LINK_HEALTH, PAN_SOURCE  # noqa: E402
from .mavlink_time import RATE_SPAN, ClockMapper  # noqa: E402
from .pan_track import PanTrack  # noqa: E402

log = logging.getLogger("bslam.mavlink")
M = mavutil.mavlink
G = 9.80665
#: Reconnect back-off (s): the first wait, doubled after each failure up to the cap.
BACKOFF_FIRST = 0.5
BACKOFF_MAX = 5.0
#: At the cap, one log line per this many failed attempts (about a minute).
LOG_EVERY_AT_CAP = 12
#: One TCP connect attempt waits at most this (s).
CONNECT_TIMEOUT = 2.0
#: An interval request whose COMMAND_ACK has not come after this (s) is taken as unanswered.
ACK_TIMEOUT = 3.0
#: Readings beyond these are not from a working IMU (rejected, counted).
MAX_ACCEL = 16 * G
MAX_RATE = 35.0  # rad/s, ~2000 deg/s
IMU_MESSAGES = ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU")
PREFERRED = IMU_MESSAGES[0]
MESSAGE_IDS = {"HIGHRES_IMU": M.MAVLINK_MSG_ID_HIGHRES_IMU, "SCALED_IMU": M.MAVLINK_MSG_ID_SCALED_IMU,
               "RAW_IMU": M.MAVLINK_MSG_ID_RAW_IMU}
#: HIGHRES_IMU fields_updated bits for xacc, yacc and zgyro.
HIGHRES_NEEDED = (1 << 0) | (1 << 1) | (1 << 5)


class LinkDown(OSError):
    """The connection ended (EOF, reset by the peer): close it and connect again."""


class _TcpLink(mavutil.mavtcp):
    """pymavlink's TCP client without its own reconnect logic and prints. On EOF pymavlink's
    ``mavtcp`` prints "EOF on TCP socket" and returns nothing at once, so a reader loops on it
    (millions of lines, a core burnt) while ``autoreconnect`` would block in ``do_connect`` with
    more prints. Here an ended connection raises LinkDown and connecting is one attempt with a
    timeout: the driver closes the connection and its back-off decides when to open a new one."""

    def do_connect(self):
        self.port = socket.create_connection(self.destination_addr, timeout=CONNECT_TIMEOUT)
        self.port.setblocking(False)
        mavutil.set_close_on_exec(self.port.fileno())
        self.port.setsockopt(socket.SOL_TCP, socket.TCP_NODELAY, 1)

    def handle_eof(self):
        raise LinkDown("EOF on TCP socket")

    def handle_disconnect(self):
        raise LinkDown("TCP connection reset by peer")

    def reconnect(self):
        raise LinkDown("TCP socket closed")


def untruncate(q: int) -> float:
    """An int16 reading from ArduPilot (milli-g, milli-rad/s) back to the middle of what it stands
    for. ArduPilot casts the float to int16, truncating toward zero, so a nonzero ``q`` stands for
    a true value in [q, q+1) units away from zero, whose middle is ``q + 0.5 * sign(q)``; ``q == 0``
    stands for (-1, 1), whose middle is 0. The naive ``q`` is biased half a unit toward zero."""
    return q + 0.5 if q > 0 else q - 0.5 if q < 0 else 0.0


class MavlinkImuDriver:
    name = "imu:mavlink"

    def __init__(self, inbox, url: str, rate_hz: float = 100.0, fallback_after: float = 3.0,
                 request_every: float = 5.0, odometry_rate_hz: float = 0.0, system_id: int = 1,
                 source_system: int = 254, clock=time.time, start: bool = True,
                 link_timeout: float = 5.0, retry_preferred_every: float = 10.0, gimbal_pan: bool = False):
        self.inbox = inbox
        self.url = url
        self.rate_hz = float(rate_hz)
        self.fallback_after = fallback_after
        self.request_every = request_every
        self.odometry_rate_hz = float(odometry_rate_hz)
        self.system_id = system_id  # the autopilot whose IMU we use; others are counted, ignored
        self.source_system = source_system
        self.link_timeout = float(link_timeout)  # no message from the vehicle this long: link dead
        self.retry_preferred_every = float(retry_preferred_every)
        self.clock = clock
        self.counters: Counter[str] = Counter()
        self.time = ClockMapper()
        self.pan = PanTrack()  # the gimbal's pan, when the autopilot reports one
        # What the loop may use (drivers/base.py): declared, never probed.
        self.capabilities = frozenset(
            {LINK_HEALTH} | ({PAN_SOURCE} if gimbal_pan else set()) | ({ESTIMATE_SINK} if odometry_rate_hz > 0 else set()))
        self.replay = url.endswith((".tlog", ".mavlink", ".bin")) or os.path.isfile(url)
        self.active = PREFERRED  # the message we use; the others are ignored while it flows
        self.acks: dict[int, int] = {}
        self.last_heartbeat: float | None = None
        self.last_sample: float | None = None
        self.last_rx: float | None = None  # the last message of any kind from the vehicle
        self.last_error: str | None = None
        self.samples = 0
        self.max_gap = 0.0
        #: "connecting" (open, no heartbeat yet), "up", "down" (closed, waiting to reconnect), "replay".
        self.link = "replay" if self.replay else "down"
        self.link_error: str | None = None  # why the link last went down
        self.reconnects = 0  # times the link came up again after going down
        self._ever_up = False
        self._backoff = BACKOFF_FIRST
        self._reconnect_at = 0.0
        self._connected_at = 0.0
        self._failures_at_cap = 0
        self._last_stamp: float | None = None
        self._requested_at: float | None = None
        self._first_request: float | None = None
        self._preferred_at = 0.0  # when HIGHRES_IMU was last asked for while on a fallback
        self._pending: deque[tuple[str, int, float]] = deque(maxlen=32)  # (message, interval, sent)
        self._fallbacks: set[str] = set()  # fallback streams we asked for (cancelled on recovery)
        self._to_cancel: list[str] = []
        self._next_heartbeat = 0.0
        self._next_timesync = 0.0
        self._timesync_sent: dict[int, float] = {}
        self._estimate: tuple | None = None
        self._refused = False
        self._rate_logged = False
        self._next_odometry = 0.0
        self.conn: Any = None  # a pymavlink connection, None while the link is down
        if self.replay:
            self.conn = self._open()
        else:
            self._connect(self.clock())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-imu", daemon=True)
        if start:
            self._thread.start()

    # --- the loop's side -----------------------------------------------------------------------
    def pump(self) -> None:
        pass  # the reader thread puts samples into the inbox itself

    def set_estimate(self, t, xv, P) -> None:
        """The latest estimate, for ODOMETRY (called at each state publication; sent at its own rate)."""
        self._estimate = (t, xv.copy(), P.copy())

    def stats(self) -> dict:
        now = self.clock()
        return {
            "url": self.url,
            "message": self.active,
            "samples": self.samples,
            "heartbeat_age_s": None if self.last_heartbeat is None else round(now - self.last_heartbeat, 3),
            "sample_age_s": None if self.last_sample is None else round(now - self.last_sample, 3),
            "max_gap_s": round(self.max_gap, 4),
            "time_source": self.time.source,
            "acks": {str(k): v for k, v in self.acks.items()},
            "link": self.link,
            "link_error": self.link_error,
            "reconnects": self.reconnects,
            "reconnect_in_s": (round(max(0.0, self._reconnect_at - now), 3) if self.link == "down" else None),
            "clock_rate": None if self.time.rate is None else round(self.time.rate, 4),
            "clock_rate_mismatch": self.time.rate_mismatch,
            **self.counters,
            **{f"time_{k}": v for k, v in self.time.counters.items()},
        }

    @property
    def finished(self) -> bool:
        return not self._thread.is_alive()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0 + CONNECT_TIMEOUT)
        self._close_conn()

    # --- the connection ------------------------------------------------------------------------
    def _open(self):
        kw = {"source_system": self.source_system, "source_component": M.MAV_COMP_ID_ONBOARD_COMPUTER}
        if self.url.startswith("tcp:"):
            return _TcpLink(self.url[4:], **kw)
        return mavutil.mavlink_connection(self.url, robust_parsing=True, **kw)

    def _close_conn(self) -> None:
        conn, self.conn = self.conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:
                pass

    def _connect(self, now: float) -> None:
        """One attempt to open the link; a failure waits out the back-off."""
        try:
            self.conn = self._open()
        except OSError as e:
            self.counters["connect_failed"] += 1
            self._down(now, f"connect failed: {e}")
            return
        self.link = "connecting"
        self._connected_at = now

    def _lost(self, now: float, reason: str) -> None:
        self.counters["link_lost"] += 1
        self._down(now, reason)

    def _down(self, now: float, reason: str) -> None:
        """Close the link, forget what was asked of the vehicle on it, and wait before the next
        attempt: BACKOFF_FIRST, doubling to BACKOFF_MAX; one log line per step (at the cap, one
        per LOG_EVERY_AT_CAP attempts)."""
        self._close_conn()
        self.link, self.link_error = "down", reason
        delay = self._backoff
        self._reconnect_at = now + delay
        self._backoff = min(2 * self._backoff, BACKOFF_MAX)
        if delay < BACKOFF_MAX or self._failures_at_cap % LOG_EVERY_AT_CAP == 0:
            more = f" ({self._failures_at_cap} attempts at the cap so far)" if self._failures_at_cap else ""
            log.warning("MAVLink %s down: %s; reconnecting in %.1f s%s", self.url, reason, delay, more)
        if delay >= BACKOFF_MAX:
            self._failures_at_cap += 1
        self.active = PREFERRED  # a new link (maybe a restarted autopilot): ask afresh
        self._requested_at = self._first_request = None
        self._refused = False
        self._pending.clear()
        self._fallbacks.clear()
        self._to_cancel.clear()
        self._timesync_sent.clear()
        self._next_heartbeat = self._next_timesync = 0.0

    def _up(self, now: float) -> None:
        if self._ever_up:
            self.reconnects += 1
            log.warning("MAVLink %s up again (reconnect %d)", self.url, self.reconnects)
        self._ever_up = True
        self.link, self.link_error = "up", None
        self._backoff = BACKOFF_FIRST
        self._failures_at_cap = 0

    # --- the reader thread ---------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            if self.conn is None:  # down: wait out the back-off, then one attempt
                now = self.clock()
                if now < self._reconnect_at:
                    self._stop.wait(min(0.05, self._reconnect_at - now))
                    continue
                self.counters["reconnect_attempts"] += 1
                self._connect(now)
                continue
            try:
                # A log answers at once (None at its end; blocking would wait there forever).
                msg = self.conn.recv_match(blocking=not self.replay, timeout=0.05)
            except OSError as e:  # EOF, reset, a socket error: the link is dead
                if self.replay:  # a log that cannot be read further: its end
                    self.counters["link_error"] += 1
                    self.last_error = repr(e)
                    break
                self._lost(self.clock(), str(e) or repr(e))
                continue
            except Exception as e:  # anything else must not end the driver
                self.counters["link_error"] += 1
                self.last_error = repr(e)
                time.sleep(0.1)
                msg = None
            if msg is None and self.replay:
                break  # end of the log
            if msg is not None:
                # A log carries each message's arrival time: map as the live link did.
                arrival = getattr(msg, "_timestamp", None) if self.replay else None
                self.handle(msg, arrival if arrival else self.clock())
            if not self.replay:
                now = self.clock()
                try:
                    self._periodic(now)
                except OSError as e:  # a write on a dead link
                    self._lost(now, str(e) or repr(e))

    def handle(self, msg, arrival: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["bad_data"] += 1
            return
        if msg.get_srcSystem() != self.system_id:
            self.counters["other_system"] += 1
            return
        self.last_rx = arrival
        if mtype == "HEARTBEAT":
            if msg.autopilot != M.MAV_AUTOPILOT_INVALID:
                self.last_heartbeat = arrival
                if self.link == "connecting":
                    self._up(arrival)
            return
        if mtype == "COMMAND_ACK":
            if msg.command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
                self._ack(msg.result, arrival)
            return
        if mtype == "TIMESYNC":
            sent = self._timesync_sent.pop(msg.ts1, None)
            if msg.tc1 != 0 and sent is not None:
                self.time.timesync(sent, arrival, msg.tc1 / 1e9)
            return
        if mtype == "GIMBAL_DEVICE_ATTITUDE_STATUS":
            self._gimbal(msg)
            return
        if mtype in IMU_MESSAGES:
            if mtype != self.active:
                if mtype == PREFERRED:  # back after a fallback: use it, cancel the fallbacks
                    self._recover(arrival)
                else:  # only the stream in use counts (two would interleave duplicates)
                    self.counters[f"ignored_{mtype.lower()}"] += 1
                    return
            self._imu(msg, mtype, arrival)

    def _ack(self, result: int, arrival: float) -> None:
        """A SET_MESSAGE_INTERVAL ACK: ACKs carry no message id, so they are matched to our
        requests in order (those unanswered for ACK_TIMEOUT dropped)."""
        self.acks[len(self.acks)] = result
        while self._pending and arrival - self._pending[0][2] > ACK_TIMEOUT:
            self._pending.popleft()
            self.counters["ack_missing"] += 1
        message, interval, _ = self._pending.popleft() if self._pending else (self.active, 1, arrival)
        if result != M.MAV_RESULT_ACCEPTED:
            self.counters["interval_refused"] += 1
            if message == self.active and interval > 0:
                self._refused = True

    def _recover(self, now: float) -> None:
        old = self.active
        self.active = PREFERRED
        self._to_cancel.extend(sorted(self._fallbacks))
        self._fallbacks.clear()
        self._refused = False
        self._first_request = now
        self.counters[f"recovered_to_{PREFERRED.lower()}"] += 1
        log.warning("MAVLink %s: %s is back; leaving %s (its stream cancelled)", self.url, PREFERRED, old)

    def _imu(self, msg, mtype: str, arrival: float) -> None:
        if mtype == "HIGHRES_IMU":
            if msg.fields_updated & HIGHRES_NEEDED != HIGHRES_NEEDED and msg.fields_updated != 0:
                self.counters["highres_missing_fields"] += 1
                return
            stamp = msg.time_usec / 1e6
            ax, ay, gz = msg.xacc, msg.yacc, msg.zgyro
        else:
            # int16 milli-g and milli-rad/s (ArduPilot's RAW_IMU uses the same scaling), truncated
            # toward zero by ArduPilot: see untruncate. RAW_IMU's time_usec may be a 32-bit counter.
            if mtype == "RAW_IMU":
                stamp = self.time.unwrap_us32(msg.time_usec)
            else:
                stamp = self.time.unwrap_ms(msg.time_boot_ms)
            ax = untruncate(msg.xacc) * G / 1000.0
            ay = untruncate(msg.yacc) * G / 1000.0
            gz = untruncate(msg.zgyro) / 1000.0
        values = (ax, ay, gz)
        if not all(math.isfinite(v) for v in values):
            self.counters["rejected_non_finite"] += 1
            return
        if abs(ax) > MAX_ACCEL or abs(ay) > MAX_ACCEL or abs(gz) > MAX_RATE:
            self.counters["rejected_absurd"] += 1
            return
        t = self.time.map(stamp, arrival)
        if self.time.rate_mismatch != self._rate_logged:
            self._rate_logged = self.time.rate_mismatch
            if self._rate_logged:
                log.error("MAVLink %s: the autopilot's clock runs at %.2f x the host's (measured over "
                          "%.1f s or more): SITL --speedup is not supported; its time cannot be mapped onto the "
                          "host clock (diagnostics: clock_rate_mismatch)", self.url, self.time.rate,
                          RATE_SPAN)
            else:
                log.warning("MAVLink %s: the autopilot's clock runs at the host's rate again (%.3f)",
                            self.url, self.time.rate)
        if self._last_stamp is not None and t > self._last_stamp:
            self.max_gap = max(self.max_gap, t - self._last_stamp)
        self._last_stamp = t
        self.samples += 1
        self.last_sample = arrival
        self.inbox.put(("imu", encode_imu([ImuSample(t, -gz, ax, -ay)])))

    def _gimbal(self, msg) -> None:
        flags = msg.flags
        if flags & M.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME and not flags & M.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME:
            self.counters["gimbal_earth_frame_unsupported"] += 1
            return
        w, x, y, z = msg.q
        if not all(math.isfinite(v) for v in (w, x, y, z)):
            self.counters["gimbal_rejected_non_finite"] += 1
            return
        yaw_frd = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        t = self.time.to_host(self.time.unwrap_gimbal_ms(msg.time_boot_ms))
        if t is None:
            self.counters["gimbal_before_clock"] += 1
            return
        self.pan.add(t, -yaw_frd)  # FRD yaw (clockwise) to the camera pan (counter-clockwise)
        self.counters["gimbal_reports"] += 1

    # --- what we send --------------------------------------------------------------------------
    def _periodic(self, now: float) -> None:
        mav = self.conn.mav
        if self.link == "up" and now - max(self.last_rx or 0.0, self._connected_at) > self.link_timeout:
            self._lost(now, f"no message from system {self.system_id} for {self.link_timeout:g} s")
            return
        if self.link == "connecting" and now - self._connected_at > self.link_timeout:
            self._lost(now, f"no heartbeat from system {self.system_id} in {self.link_timeout:g} s")
            return
        if now >= self._next_heartbeat:
            mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
            self._next_heartbeat = now + 1.0
        if self.link != "up":
            return  # wait for the vehicle before asking it for anything
        while self._to_cancel:
            self._request(self._to_cancel.pop(0), cancel=True)
        if self._requested_at is None or now - self._requested_at >= self.request_every:
            self._request(self.active)
            self._requested_at = now
            if self._first_request is None:
                self._first_request = now
        silent = (self._first_request is not None and now - self._first_request > self.fallback_after
                  and (self.last_sample is None or now - self.last_sample > self.fallback_after))
        if self.active != IMU_MESSAGES[-1] and (self._refused or silent):
            old = self.active
            why = "refused" if self._refused else f"silent for {self.fallback_after:g} s"
            self._refused = False
            self.active = IMU_MESSAGES[IMU_MESSAGES.index(old) + 1]
            self.counters[f"fallback_to_{self.active.lower()}"] += 1
            log.warning("MAVLink %s: %s %s; falling back to %s", self.url, old, why, self.active)
            if old != PREFERRED:  # a fallback that did not work either: stop it
                self._fallbacks.discard(old)
                self._request(old, cancel=True)
            self._fallbacks.add(self.active)
            self._first_request = now
            self._requested_at = None
            self._preferred_at = now
        if self.active != PREFERRED and now - self._preferred_at >= self.retry_preferred_every:
            self._request(PREFERRED)  # the outage may be over: when it comes, handle() switches back
            self._preferred_at = now
            self.counters["preferred_retries"] += 1
        if now >= self._next_timesync:
            ts1 = int(now * 1e9)
            self._timesync_sent = {k: v for k, v in self._timesync_sent.items() if now - v < 2.0}
            self._timesync_sent[ts1] = now
            mav.timesync_send(0, ts1)
            self._next_timesync = now + 1.0
        if self.odometry_rate_hz > 0 and self._estimate is not None and now >= self._next_odometry:
            self._send_odometry(*self._estimate)
            self._next_odometry = now + 1.0 / self.odometry_rate_hz

    def _request(self, message: str, cancel: bool = False) -> None:
        """SET_MESSAGE_INTERVAL for ``message`` at ``rate_hz``, or (``cancel``) -1: stop it."""
        interval_us = -1 if cancel else int(1e6 / self.rate_hz)
        self.conn.mav.command_long_send(self.system_id, 0, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                        MESSAGE_IDS[message], interval_us, 0, 0, 0, 0, 0)
        self._pending.append((message, interval_us, self.clock()))
        self.counters["interval_cancels" if cancel else "interval_requests"] += 1

    def _send_odometry(self, t, xv, P) -> None:
        self.conn.mav.odometry_send(*odometry_fields(t, xv, P))
        self.counters["odometry_sent"] += 1


def odometry_fields(t, xv, P) -> tuple:
    """ODOMETRY in MAV_FRAME_LOCAL_FRD (origin and x axis where the estimator started, y right,
    z down) with the velocity in MAV_FRAME_BODY_FRD: our y (left) and heading (counter-clockwise)
    change sign. Unknown z, roll and pitch get a large variance."""
    psi, vx, vy, x, y = (float(v) for v in xv)
    yaw = -psi
    q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    c, s = math.cos(psi), math.sin(psi)
    v_fwd, v_left = c * vx + s * vy, -s * vx + c * vy
    # Pose covariance: upper triangle of [x, y, z, roll, pitch, yaw] in FRD.
    S = [[P[3, 3], -P[3, 4], 0, 0, 0, -P[3, 0]],
         [-P[3, 4], P[4, 4], 0, 0, 0, P[4, 0]],
         [0, 0, 1e6, 0, 0, 0], [0, 0, 0, 1e6, 0, 0], [0, 0, 0, 0, 1e6, 0],
         [-P[3, 0], P[4, 0], 0, 0, 0, P[0, 0]]]
    pose_cov = [float(S[i][j]) for i in range(6) for j in range(i, 6)]
    # Velocity covariance in the body frame, rotated from nav: J = [[c, s], [s, -c]] for (fwd, right).
    J = [[c, s], [s, -c]]
    Pv = [[P[1, 1], P[1, 2]], [P[2, 1], P[2, 2]]]
    Vb = [[sum(J[i][a] * Pv[a][b] * J[k][b] for a in range(2) for b in range(2)) for k in range(2)] for i in range(2)]
    V = [[Vb[0][0], Vb[0][1], 0, 0, 0, 0], [Vb[1][0], Vb[1][1], 0, 0, 0, 0], [0, 0, 1e6, 0, 0, 0],
         [0, 0, 0, 1e6, 0, 0], [0, 0, 0, 0, 1e6, 0], [0, 0, 0, 0, 0, 1e6]]
    vel_cov = [float(V[i][j]) for i in range(6) for j in range(i, 6)]
    return (int(t * 1e6), M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD, x, -y, 0.0, q,
            v_fwd, -v_left, 0.0, float("nan"), float("nan"), float("nan"), pose_cov, vel_cov, 0,
            M.MAV_ESTIMATOR_TYPE_VISION, 100)
