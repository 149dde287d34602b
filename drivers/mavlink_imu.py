"""IMU from an autopilot over MAVLink (any pymavlink connection string, or a .tlog replay).

It waits for the vehicle's heartbeat, asks for HIGHRES_IMU at the configured rate with
MAV_CMD_SET_MESSAGE_INTERVAL (checking COMMAND_ACK, asking again periodically because ground
stations reset rates), falls back to SCALED_IMU, then RAW_IMU, when HIGHRES_IMU does not come,
sends its own heartbeat, converts units and frames, maps autopilot time onto the host clock and
reports link health. Optionally it sends the estimate back as ODOMETRY.

Frames: MAVLink body axes are FRD (x forward, y right, z down); the estimator's are x forward,
y left, z up, so ``fy = -yacc`` and ``wz = -zgyro``.
"""
from __future__ import annotations

import math
import os
import threading
import time
from collections import Counter

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink is imported: ODOMETRY is MAVLink 2
from pymavlink import mavutil  # noqa: E402

from service.protocol import encode_imu  # noqa: E402
from service.samples import ImuSample  # noqa: E402

from .mavlink_time import ClockMapper  # noqa: E402
from .pan_track import PanTrack  # noqa: E402

M = mavutil.mavlink
G = 9.80665
#: Readings beyond these are not from a working IMU (rejected, counted).
MAX_ACCEL = 16 * G
MAX_RATE = 35.0  # rad/s, ~2000 deg/s
IMU_MESSAGES = ("HIGHRES_IMU", "SCALED_IMU", "RAW_IMU")
MESSAGE_IDS = {"HIGHRES_IMU": M.MAVLINK_MSG_ID_HIGHRES_IMU, "SCALED_IMU": M.MAVLINK_MSG_ID_SCALED_IMU,
               "RAW_IMU": M.MAVLINK_MSG_ID_RAW_IMU}
#: HIGHRES_IMU fields_updated bits for xacc, yacc and zgyro.
HIGHRES_NEEDED = (1 << 0) | (1 << 1) | (1 << 5)


class MavlinkImuDriver:
    name = "imu:mavlink"

    def __init__(self, inbox, url: str, rate_hz: float = 100.0, fallback_after: float = 3.0,
                 request_every: float = 5.0, odometry_rate_hz: float = 0.0, system_id: int = 1,
                 source_system: int = 254, clock=time.time, start: bool = True):
        self.inbox = inbox
        self.url = url
        self.rate_hz = float(rate_hz)
        self.fallback_after = fallback_after
        self.request_every = request_every
        self.odometry_rate_hz = float(odometry_rate_hz)
        self.system_id = system_id  # the autopilot whose IMU we use; others are counted, ignored
        self.clock = clock
        self.counters: Counter[str] = Counter()
        self.time = ClockMapper()
        self.pan = PanTrack()  # the gimbal's pan, when the autopilot reports one
        self.replay = url.endswith((".tlog", ".mavlink", ".bin")) or os.path.isfile(url)
        self.conn = mavutil.mavlink_connection(url, source_system=source_system,
                                               source_component=M.MAV_COMP_ID_ONBOARD_COMPUTER,
                                               robust_parsing=True)
        self.active = "HIGHRES_IMU"  # the message we use; the others are ignored while it flows
        self.acks: dict[int, int] = {}
        self.last_heartbeat: float | None = None
        self.last_sample: float | None = None
        self.samples = 0
        self.max_gap = 0.0
        self._last_stamp: float | None = None
        self._requested_at: float | None = None
        self._first_request: float | None = None
        self._next_heartbeat = 0.0
        self._next_timesync = 0.0
        self._timesync_sent: dict[int, float] = {}
        self._estimate = None
        self._refused = False
        self._next_odometry = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavlink-imu", daemon=True)
        if start:
            self._thread.start()

    # --- the loop's side -----------------------------------------------------------------------
    def pump(self) -> None:
        pass  # the reader thread puts samples into the inbox itself

    def set_estimate(self, t, xv, P) -> None:
        """The latest estimate, for ODOMETRY (called by the service loop each tick)."""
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
            **self.counters,
            **{f"time_{k}": v for k, v in self.time.counters.items()},
        }

    @property
    def finished(self) -> bool:
        return not self._thread.is_alive()

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout=2.0)
        try:
            self.conn.close()
        except Exception:
            pass

    # --- the reader thread ---------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                # A log answers at once (None at its end; blocking would wait there forever).
                msg = self.conn.recv_match(blocking=not self.replay, timeout=0.05)
            except Exception as e:  # a broken link must not end the driver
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
                self._periodic(self.clock())

    def handle(self, msg, arrival: float) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.counters["bad_data"] += 1
            return
        if msg.get_srcSystem() != self.system_id:
            self.counters["other_system"] += 1
            return
        if mtype == "HEARTBEAT":
            if msg.autopilot != M.MAV_AUTOPILOT_INVALID:
                self.last_heartbeat = arrival
            return
        if mtype == "COMMAND_ACK":
            if msg.command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.acks[len(self.acks)] = msg.result
                if msg.result != M.MAV_RESULT_ACCEPTED:
                    self.counters["interval_refused"] += 1
                    self._refused = True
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
                if self.active == "HIGHRES_IMU" or mtype == "HIGHRES_IMU":
                    self.counters[f"ignored_{mtype.lower()}"] += 1
                    return
            self._imu(msg, mtype, arrival)

    def _imu(self, msg, mtype: str, arrival: float) -> None:
        if mtype == "HIGHRES_IMU":
            if msg.fields_updated & HIGHRES_NEEDED != HIGHRES_NEEDED and msg.fields_updated != 0:
                self.counters["highres_missing_fields"] += 1
                return
            stamp = msg.time_usec / 1e6
            ax, ay, gz = msg.xacc, msg.yacc, msg.zgyro
        else:
            # int16 milli-g and milli-rad/s (ArduPilot's RAW_IMU uses the same scaling).
            stamp = msg.time_usec / 1e6 if mtype == "RAW_IMU" else self.time.unwrap_ms(msg.time_boot_ms)
            ax, ay, gz = msg.xacc * G / 1000.0, msg.yacc * G / 1000.0, msg.zgyro / 1000.0
        values = (ax, ay, gz)
        if not all(math.isfinite(v) for v in values):
            self.counters["rejected_non_finite"] += 1
            return
        if abs(ax) > MAX_ACCEL or abs(ay) > MAX_ACCEL or abs(gz) > MAX_RATE:
            self.counters["rejected_absurd"] += 1
            return
        t = self.time.map(stamp, arrival)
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
        if now >= self._next_heartbeat:
            mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
            self._next_heartbeat = now + 1.0
        if self.last_heartbeat is None:
            return  # wait for the vehicle before asking it for anything
        if self._requested_at is None or now - self._requested_at >= self.request_every:
            self._request(self.active)
            self._requested_at = now
            if self._first_request is None:
                self._first_request = now
        silent = (self._first_request is not None and now - self._first_request > self.fallback_after
                  and (self.last_sample is None or now - self.last_sample > self.fallback_after))
        if self.active != "RAW_IMU" and (self._refused or silent):
            self._refused = False
            self.active = "SCALED_IMU" if self.active == "HIGHRES_IMU" else "RAW_IMU"
            self.counters[f"fallback_to_{self.active.lower()}"] += 1
            self._first_request = now
            self._requested_at = None
        if now >= self._next_timesync:
            ts1 = int(now * 1e9)
            self._timesync_sent = {k: v for k, v in self._timesync_sent.items() if now - v < 2.0}
            self._timesync_sent[ts1] = now
            mav.timesync_send(0, ts1)
            self._next_timesync = now + 1.0
        if self.odometry_rate_hz > 0 and self._estimate is not None and now >= self._next_odometry:
            self._send_odometry(*self._estimate)
            self._next_odometry = now + 1.0 / self.odometry_rate_hz

    def _request(self, message: str) -> None:
        interval_us = int(1e6 / self.rate_hz)
        self.conn.mav.command_long_send(self.system_id, 0, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                        MESSAGE_IDS[message], interval_us, 0, 0, 0, 0, 0)
        self.counters["interval_requests"] += 1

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
