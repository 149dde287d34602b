"""A simulated vehicle that speaks MAVLink on the wire as ArduPilot SITL does.

It serves ``tcpin`` (ArduPilot SITL's 5760) and can also send to a UDP address (14550), sends a
heartbeat and SYSTEM_TIME at 1 Hz, streams HIGHRES_IMU, SCALED_IMU, RAW_IMU and ATTITUDE at the
rates asked with MAV_CMD_SET_MESSAGE_INTERVAL (answering COMMAND_ACK), and answers TIMESYNC. Its
IMU is the simulator's (the same truth the camera publisher uses), in FRD: ``yacc = -fy``,
``zgyro = -wz``, ``zacc = -g``. Like a SITL vehicle on the ground before it is armed, it sits at
rest at the scenario's start pose until an estimator asks for an IMU stream, then ``hold``
seconds more (so the estimator starts at rest, as its default initial state says), then drives:
simulated time 0 is that moment, ``t0_host`` its Unix time. Boot time counts from construction.

As ArduPilot, it casts SCALED_IMU / RAW_IMU values to int16 (truncation toward zero: ``to_mg``,
``to_mrad``). Faults it can show, as real autopilots do: a stream's outage (``outage``), older
firmware's 32-bit RAW_IMU ``time_usec`` (``raw_time_us32``), an autopilot without HIGHRES_IMU or
SCALED_IMU (``highres``, ``scaled``), and SITL's ``--speedup`` (``speedup``: its whole clock runs
that much faster than real time). Restarting the autopilot is closing it and making a new one.
"""
from __future__ import annotations

import math
import os
import time

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
G = 9.80665


def to_mg(a: float) -> int:
    """m/s^2 to ArduPilot's int16 milli-g: a C cast, truncating toward zero."""
    return int(max(-32767.0, min(32767.0, a / G * 1000)))


def to_mrad(w: float) -> int:
    """rad/s to ArduPilot's int16 milli-rad/s: a C cast, truncating toward zero."""
    return int(max(-32767.0, min(32767.0, w * 1000)))


DEFAULT_INTERVALS_US = {  # what streams before anyone asks (ArduPilot sends RAW_IMU by default)
    M.MAVLINK_MSG_ID_RAW_IMU: 100_000,
    M.MAVLINK_MSG_ID_ATTITUDE: 100_000,
}


class MavlinkVehicle:
    def __init__(self, run, listen: str = "tcpin:127.0.0.1:5760", udp_out: str | None = None,
                 system_id: int = 1, boot_offset: float = 12.0, hold: float = 3.0,
                 highres: bool = True, gimbal_hz: float = 10.0, clock=time.monotonic,
                 scaled: bool = True, raw_time_us32: bool = False, speedup: float = 1.0):
        if speedup != 1.0:  # SITL --speedup: the autopilot's whole clock runs faster
            base, c0 = clock, clock()
            clock = lambda: c0 + (base() - c0) * speedup  # noqa: E731
        self.run, self.boot_offset = run, float(boot_offset)  # real time, as SITL
        self.hold = float(hold)
        self.gimbal_hz = float(gimbal_hz)  # GIMBAL_DEVICE_ATTITUDE_STATUS rate (0: no gimbal)
        self._frame_t = [f.t for f in run.frames]
        self._frame_pan = [f.pan for f in run.frames]
        self._next_gimbal = 0.0
        self._rest_k = 0
        self.system_id = system_id
        self.highres = highres  # False: an autopilot without HIGHRES_IMU (refuses the request)
        self.scaled = scaled  # False: nor SCALED_IMU
        self.raw_time_us32 = raw_time_us32  # RAW_IMU time_usec from a 32-bit counter (older firmware)
        self._out: set[int] = set()  # streams in an outage
        self.commands: list[tuple[int, int]] = []  # SET_MESSAGE_INTERVAL asked: (message id, interval)
        self.clock = clock
        self.links = [mavutil.mavlink_connection(listen, source_system=system_id, source_component=1)]
        if udp_out:
            self.links.append(mavutil.mavlink_connection(udp_out, source_system=system_id, source_component=1))
        self.intervals = dict(DEFAULT_INTERVALS_US)
        self._next_send: dict[int, float] = {}
        self._created = clock()
        self._go: float | None = None  # monotonic time of simulated time 0
        self.t0_host: float | None = None  # Unix time of simulated time 0
        self._i = 0
        self._next_1hz = 0.0
        self.sent: dict[str, int] = {}

    def outage(self, msg_id: int, on: bool = True) -> None:
        """A stream's outage (a sensor fault, a ground station resetting rates): it stops and
        requests for it are refused; after it the stream comes back only when asked for again."""
        if on:
            self._out.add(msg_id)
            self.intervals[msg_id] = -1
        else:
            self._out.discard(msg_id)

    def boot_time(self, sim_t: float) -> float:
        """Boot time (s) at a simulated time, once the drive is scheduled."""
        return (self._go - self._created) + sim_t + self.boot_offset

    def boot_now(self) -> float:
        return self.clock() - self._created + self.boot_offset

    def sim_time(self) -> float:
        """Simulated time now; negative while the vehicle waits at rest."""
        now = self.clock()
        return -self.hold - 1e-3 if self._go is None else now - self._go

    def _trigger(self) -> None:
        if self._go is None:
            self._go = self.clock() + self.hold
            self.t0_host = time.time() + self.hold

    def step(self) -> bool:
        """Send what is due and answer requests; False once the run is over."""
        sim_t = self.sim_time()
        now = self.clock()  # the 1 Hz messages and the gimbal go by wall time, waiting or not
        for link in self.links:
            while True:
                try:
                    msg = link.recv_match(blocking=False)
                except Exception:
                    break
                if msg is None:
                    break
                self._answer(link, msg, sim_t)
        if now >= self._next_1hz:
            self._each("heartbeat_send", M.MAV_TYPE_GROUND_ROVER, M.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, M.MAV_STATE_ACTIVE)
            self._each("system_time_send", int(time.time() * 1e6), int(self.boot_now() * 1000))
            self._next_1hz = now + 1.0
        if self.gimbal_hz > 0 and now >= self._next_gimbal and self._frame_t:
            self._gimbal(sim_t)
            self._next_gimbal = now + 1.0 / self.gimbal_hz
        rate = self.run.scenario.imu.rate_hz
        # At rest before the start, on the IMU's grid of boot time.
        boot_now = self.boot_now() if self._go is None else min(self.boot_now(), self.boot_time(0.0))
        while (boot := self.boot_offset + self._rest_k / rate) <= boot_now - 0.5 / rate:
            self._imu_at_boot(boot, 0.0, 0.0, 0.0, self.run.truth_x[0])
            self._rest_k += 1
        imu = self.run.imu
        while self._go is not None and self._i < len(imu) and imu[self._i].t <= sim_t:
            s = imu[self._i]
            self._imu(s.t, s.wz, s.fx, s.fy, self.run.truth_x[self._i + 1])
            self._i += 1
        return self._i < len(imu)

    def _imu(self, t, wz, fx, fy, xv) -> None:
        self._imu_at_boot(self.boot_time(t), wz, fx, fy, xv)

    def _imu_at_boot(self, boot, wz, fx, fy, xv) -> None:
        """One IMU sample (and the true state then) on every stream whose interval has come."""
        for msg_id, interval in list(self.intervals.items()):
            if interval <= 0 or boot < self._next_send.get(msg_id, 0.0):
                continue
            self._next_send[msg_id] = boot + interval / 1e6 - 1e-6
            if msg_id == M.MAVLINK_MSG_ID_HIGHRES_IMU:
                self._each("highres_imu_send", int(boot * 1e6), fx, -fy, -G, 0.0, 0.0, -wz,
                           0.2, 0.0, -0.4, 1013.0, 0.0, 10.0, 25.0, 0b1_1111_1111_1111)
            elif msg_id in (M.MAVLINK_MSG_ID_SCALED_IMU, M.MAVLINK_MSG_ID_RAW_IMU):
                args = (to_mg(fx), to_mg(-fy), to_mg(-G), 0, 0, to_mrad(-wz), 0, 0, 0)
                if msg_id == M.MAVLINK_MSG_ID_SCALED_IMU:
                    self._each("scaled_imu_send", int(boot * 1000) % 2**32, *args)
                else:
                    t_us = int(boot * 1e6)
                    self._each("raw_imu_send", t_us % 2**32 if self.raw_time_us32 else t_us, *args)
            elif msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
                self._each("attitude_send", int(boot * 1000) % 2**32, 0.0, 0.0,
                           math.remainder(-xv[0], 2 * math.pi), 0.0, 0.0, -wz)

    def _gimbal(self, sim_t: float) -> None:
        """The pan-tilt head's attitude: yaw in the vehicle frame (FRD, so yaw = -pan)."""
        import numpy as np

        pan = float(np.interp(max(sim_t, 0.0), self._frame_t, self._frame_pan))
        q = [math.cos(-pan / 2), 0.0, 0.0, math.sin(-pan / 2)]
        self._each("gimbal_device_attitude_status_send", 0, 0, int(self.boot_now() * 1000) % 2**32,
                   M.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME, q, 0.0, 0.0, 0.0, 0)

    def _answer(self, link, msg, sim_t: float) -> None:
        mtype = msg.get_type()
        if mtype == "COMMAND_LONG" and msg.command == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval = int(msg.param1), int(msg.param2)
            self.commands.append((msg_id, interval))
            ok = msg_id in (M.MAVLINK_MSG_ID_RAW_IMU, M.MAVLINK_MSG_ID_ATTITUDE) or (
                msg_id == M.MAVLINK_MSG_ID_HIGHRES_IMU and self.highres) or (
                msg_id == M.MAVLINK_MSG_ID_SCALED_IMU and self.scaled)
            ok = ok and (msg_id not in self._out or interval < 0)
            if ok:
                self.intervals[msg_id] = DEFAULT_INTERVALS_US.get(msg_id, 0) if interval == 0 else interval
                if msg_id != M.MAVLINK_MSG_ID_ATTITUDE and interval >= 0:
                    self._trigger()  # an estimator is listening: start the drive after the hold
            result = M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_UNSUPPORTED
            link.mav.command_ack_send(M.MAV_CMD_SET_MESSAGE_INTERVAL, result)
        elif mtype == "TIMESYNC" and msg.tc1 == 0:
            link.mav.timesync_send(int(self.boot_now() * 1e9), msg.ts1)

    def _each(self, method: str, *args) -> None:
        for link in self.links:
            try:
                getattr(link.mav, method)(*args)
            except OSError:
                pass  # no client on the TCP port yet, or it went away: as SITL, keep going
        self.sent[method] = self.sent.get(method, 0) + 1

    def close(self) -> None:
        for link in self.links:
            try:
                link.close()
            except Exception:
                pass


async def run_with_camera(vehicle: MavlinkVehicle, camera_publisher, stop=None) -> None:
    """A SITL-like session in one loop: the MAVLink vehicle and the zenoh camera publisher on one
    simulated clock; the camera stamps on the host clock (its epoch is the vehicle's t0_host)."""
    import asyncio

    while not (stop and stop.is_set()):
        more = vehicle.step()
        if vehicle.t0_host is not None:
            camera_publisher.epoch = vehicle.t0_host
            camera_publisher.step(vehicle.sim_time())
        if not more and camera_publisher.finished:
            break
        await asyncio.sleep(0.002)
