"""The MAVLink IMU driver against faults injected for real: the simulated autopilot of
sim/mavlink_vehicle.py on 127.0.0.1 (TCP as ArduPilot SITL's 5760, or UDP), restarted, with a
stream outage, ArduPilot's int16 truncation, a wrapping 32-bit clock, SITL's --speedup.

No timing is asserted: each test waits (with a generous deadline) for a state the driver reports."""
import dataclasses
import logging
import re
import threading
import time

import numpy as np
import pytest

from drivers.base import Inbox
from drivers.mavlink_imu import MavlinkImuDriver
from service import protocol
from sim.mavlink_vehicle import G, M, MavlinkVehicle, to_mg, to_mrad
from sim.scenario import load_scenario
from sim.simulate import simulate
from tests.drivers.test_mavlink import udp_free_port
from tests.service.conftest import free_port

HIGHRES, SCALED, RAW = M.MAVLINK_MSG_ID_HIGHRES_IMU, M.MAVLINK_MSG_ID_SCALED_IMU, M.MAVLINK_MSG_ID_RAW_IMU


@pytest.fixture(scope="module")
def run():
    return simulate(dataclasses.replace(load_scenario("densemap"), duration_max=2.0), 2)


class Stepping:
    """A vehicle stepped in a thread, as an autopilot runs beside the driver."""

    def __init__(self, vehicle):
        self.vehicle = vehicle
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._thread.start()

    def _loop(self):
        while not self._stop.is_set():
            self.vehicle.step()
            time.sleep(0.002)

    def stop(self):  # the autopilot stops (its sockets stay open until close)
        self._stop.set()
        self._thread.join(timeout=5)

    def close(self):
        self.stop()
        self.vehicle.close()


def vehicle(run, **kw):
    kw.setdefault("hold", 1e6)  # stay at rest: the IMU streams, the drive never starts
    kw.setdefault("gimbal_hz", 0.0)
    return MavlinkVehicle(run, **kw)


def wait_for(cond, what, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.02)


def imu_samples(d):
    return [s for _, p in d.inbox.drain() for s in protocol.decode_imu(p)]


def mavlink_warnings(caplog):
    return [r for r in caplog.records if r.name == "bslam.mavlink" and r.levelno >= logging.WARNING]


def test_tcp_autopilot_restart_reconnects_with_backoff_and_no_eof_spam(run, capfd, caplog):
    caplog.set_level(logging.WARNING, logger="bslam.mavlink")
    port = free_port()
    v1 = Stepping(vehicle(run, listen=f"tcpin:127.0.0.1:{port}"))
    d = MavlinkImuDriver(Inbox(), f"tcp:127.0.0.1:{port}")
    v2 = None
    try:
        wait_for(lambda: d.link == "up" and d.samples > 20, "HIGHRES_IMU over TCP")
        assert d.stats()["link"] == "up" and d.stats()["reconnects"] == 0
        v1.close()  # the autopilot goes away: EOF on the driver's socket, then refused connects
        wait_for(lambda: d.counters["connect_failed"] >= 2, "two refused reconnect attempts")
        st = d.stats()
        assert st["link"] == "down" and st["link_lost"] == 1 and st["link_error"].startswith("connect failed")
        assert st["reconnect_in_s"] is not None
        assert any("EOF on TCP socket" in r.getMessage() for r in mavlink_warnings(caplog))  # why it went down
        # The back-off keeps attempts (and log lines, one per step) few.
        attempts = d.counters["reconnect_attempts"]
        assert attempts <= 4 and len(mavlink_warnings(caplog)) <= attempts + 1
        samples_before = d.samples
        v2 = Stepping(vehicle(run, listen=f"tcpin:127.0.0.1:{port}", boot_offset=1.0))  # restarted
        wait_for(lambda: d.link == "up" and d.samples > samples_before + 20, "the stream after the restart")
        st = d.stats()
        assert st["reconnects"] == 1 and st["message"] == "HIGHRES_IMU" and st["link_error"] is None
        assert st["time_autopilot_reboot"] == 1  # boot time started again: the mapping restarted
        t = [s.t for s in imu_samples(d)][-10:]
        assert abs(t[-1] - time.time()) < 1.0  # mapped onto the host clock again
    finally:
        d.close()
        v1.close()
        if v2:
            v2.close()
    out = capfd.readouterr()
    assert "EOF on TCP socket" not in out.out + out.err  # pymavlink's print, once per read, is gone


def test_udp_link_silence_is_a_dead_link_and_it_comes_back(run, caplog):
    caplog.set_level(logging.WARNING, logger="bslam.mavlink")
    port = udp_free_port()
    d = MavlinkImuDriver(Inbox(), f"udpin:127.0.0.1:{port}", link_timeout=1.0)
    v1 = Stepping(vehicle(run, listen=f"tcpin:127.0.0.1:{free_port()}", udp_out=f"udpout:127.0.0.1:{port}"))
    v2 = None
    try:
        wait_for(lambda: d.link == "up" and d.samples > 20, "HIGHRES_IMU over UDP")
        v1.close()  # UDP says nothing when the peer goes: only the silence tells
        wait_for(lambda: d.counters["link_lost"] >= 1, "the silence taken as a dead link")
        assert any("no message from system 1" in r.getMessage() for r in mavlink_warnings(caplog))
        n = d.samples
        v2 = Stepping(vehicle(run, listen=f"tcpin:127.0.0.1:{free_port()}", udp_out=f"udpout:127.0.0.1:{port}",
                              boot_offset=1.0))
        wait_for(lambda: d.link == "up" and d.samples > n + 20, "the stream after the restart")
        assert d.stats()["reconnects"] >= 1 and d.active == "HIGHRES_IMU"
        assert len(mavlink_warnings(caplog)) <= d.counters["reconnect_attempts"] + d.stats()["reconnects"] + 1
    finally:
        d.close()
        v1.close()
        if v2:
            v2.close()


def test_highres_outage_falls_back_then_switches_back_and_cancels_the_fallback(run):
    port = free_port()
    veh = vehicle(run, listen=f"tcpin:127.0.0.1:{port}")
    v = Stepping(veh)
    d = MavlinkImuDriver(Inbox(), f"tcp:127.0.0.1:{port}", fallback_after=0.5, retry_preferred_every=0.5)
    try:
        wait_for(lambda: d.active == "HIGHRES_IMU" and d.samples > 20, "HIGHRES_IMU")
        veh.outage(HIGHRES)  # stops, and is refused until the outage ends
        wait_for(lambda: d.active == "SCALED_IMU", "the fallback to SCALED_IMU")
        n = d.samples
        wait_for(lambda: d.samples > n + 20, "SCALED_IMU samples")
        veh.outage(HIGHRES, on=False)  # over, but it streams only when asked for again
        wait_for(lambda: d.active == "HIGHRES_IMU", "the switch back to HIGHRES_IMU")
        wait_for(lambda: (SCALED, -1) in veh.commands, "the SCALED_IMU stream cancelled")
        assert d.counters["recovered_to_highres_imu"] == 1 and d.counters["preferred_retries"] >= 1
        assert d.counters["fallback_to_scaled_imu"] == 1 and "fallback_to_raw_imu" not in d.counters
        wait_for(lambda: veh.intervals.get(SCALED) == -1, "the vehicle to stop SCALED_IMU")
        sent = veh.sent.get("scaled_imu_send", 0)
        n = d.samples
        wait_for(lambda: d.samples > n + 20, "HIGHRES_IMU samples after the switch back")
        assert veh.sent.get("scaled_imu_send", 0) == sent and d.stats()["message"] == "HIGHRES_IMU"
    finally:
        d.close()
        v.close()


def test_scaled_imu_truncation_bias_is_undone(run):
    # An autopilot without HIGHRES_IMU: the driver falls back to SCALED_IMU, whose int16 values
    # the vehicle truncates toward zero as ArduPilot does.
    port = free_port()
    veh = vehicle(run, listen=f"tcpin:127.0.0.1:{port}", highres=False)
    v = Stepping(veh)
    d = MavlinkImuDriver(Inbox(), f"tcp:127.0.0.1:{port}")
    try:
        wait_for(lambda: d.active == "SCALED_IMU" and d.samples > 5, "the fallback to SCALED_IMU")
        v.stop()  # no more rest samples (zeros); the socket stays open
        rng = np.random.default_rng(7)
        n = 600
        # Values at least 2 units from zero (the zero unit has no bias to undo).
        fx = rng.uniform(0.02, 3.0, n) * rng.choice([-1, 1], n)
        fy = rng.uniform(0.02, 3.0, n) * rng.choice([-1, 1], n)
        wz = rng.uniform(0.002, 1.0, n) * rng.choice([-1, 1], n)
        boot0 = veh.boot_now() + 1.0
        for k in range(n):
            veh._imu_at_boot(boot0 + 0.01 * k, wz[k], fx[k], fy[k], run.truth_x[0])
        got = []
        wait_for(lambda: len(got.extend(s for s in imu_samples(d) if s.fx or s.fy or s.wz) or got) >= n,
                 "the samples sent")
        dec = np.array([(s.fx, s.fy, s.wz) for s in got[:n]])
        true = np.column_stack([fx, fy, wz])
        lsb = np.array([G / 1000, G / 1000, 1e-3])
        naive = np.column_stack([[to_mg(a) for a in fx], [-to_mg(-a) for a in fy], [-to_mrad(-w) for w in wz]]) * lsb
        err, err_naive = (dec - true) / lsb, (naive - true) / lsb  # in units of the int16
        toward_zero, toward_zero_naive = -np.mean(err * np.sign(true)), -np.mean(err_naive * np.sign(true))
        assert toward_zero_naive == pytest.approx(0.5, abs=0.05)  # the naive decode: half a unit low
        assert abs(toward_zero) < 0.05  # undone
        assert np.mean(np.abs(err)) < 0.3 < 0.45 < np.mean(np.abs(err_naive))
        assert np.max(np.abs(err)) <= 0.5 + 1e-6
    finally:
        d.close()
        v.close()


def test_raw_imu_32bit_microsecond_wrap_is_not_a_reboot(run):
    # Older firmware: RAW_IMU time_usec from a 32-bit counter, 2.5 s before it wraps; no HIGHRES_IMU
    # nor SCALED_IMU, so the driver ends on RAW_IMU, whose stamps cross the wrap.
    port = free_port()
    wrap = 2**32 / 1e6
    veh = vehicle(run, listen=f"tcpin:127.0.0.1:{port}", highres=False, scaled=False, raw_time_us32=True,
                  boot_offset=wrap - 2.5)
    v = Stepping(veh)
    d = MavlinkImuDriver(Inbox(), f"tcp:127.0.0.1:{port}")
    try:
        wait_for(lambda: d.active == "RAW_IMU" and d.samples > 5, "the fallback to RAW_IMU")
        got = imu_samples(d)
        wait_for(lambda: (got.extend(imu_samples(d)) or veh.boot_now() > wrap + 1.0), "the counter to wrap", 15)
        wait_for(lambda: (got.extend(imu_samples(d)) or len(got)) and abs(got[-1].t - time.time()) < 0.5,
                 "samples after the wrap")
        t = np.array([s.t for s in got])
        st = d.stats()
        assert st["time_us_wrap"] == 1 and "time_autopilot_reboot" not in st
        assert np.all(np.diff(t) > 0) and np.max(np.diff(t)) < 0.5  # no jump of 4295 s back
        assert abs(t[-1] - time.time()) < 1.0  # after the wrap still on the host clock
    finally:
        d.close()
        v.close()


def test_sitl_speedup_is_detected_and_reported(run, caplog):
    caplog.set_level(logging.WARNING, logger="bslam.mavlink")
    port = free_port()
    v = Stepping(vehicle(run, listen=f"tcpin:127.0.0.1:{port}", speedup=2.0))
    d = MavlinkImuDriver(Inbox(), f"tcp:127.0.0.1:{port}")
    try:
        wait_for(lambda: d.stats()["clock_rate"] is not None, "a clock rate measurement", 15)
        st = d.stats()
        assert st["clock_rate_mismatch"] is True and st["clock_rate"] == pytest.approx(2.0, rel=0.05)
        lines = [r.getMessage() for r in mavlink_warnings(caplog) if "speedup" in r.getMessage()]
        assert len(lines) == 1 and "not supported" in lines[0]
        ratio = float(re.search(r"runs at ([0-9.]+) x", lines[0]).group(1))
        assert ratio == pytest.approx(2.0, rel=0.05)  # the ratio measured, in the line
    finally:
        d.close()
        v.close()


def test_a_real_time_clock_is_no_mismatch(run):
    port = free_port()
    v = Stepping(vehicle(run, listen=f"tcpin:127.0.0.1:{port}"))
    d = MavlinkImuDriver(Inbox(), f"tcp:127.0.0.1:{port}")
    try:
        wait_for(lambda: d.stats()["clock_rate"] is not None, "a clock rate measurement", 15)
        st = d.stats()
        assert st["clock_rate_mismatch"] is False and st["clock_rate"] == pytest.approx(1.0, abs=0.02)
    finally:
        d.close()
        v.close()
