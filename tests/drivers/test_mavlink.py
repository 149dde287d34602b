"""The MAVLink IMU driver: units and frames, time mapping, and hostile input on a real socket."""
import math
import os
import random
import socket
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from drivers.base import Inbox  # noqa: E402
from drivers.mavlink_imu import MavlinkImuDriver, odometry_fields  # noqa: E402
from drivers.mavlink_time import ClockMapper  # noqa: E402
from service import protocol  # noqa: E402

M = mavutil.mavlink
G = 9.80665


def udp_free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def encoder(system=1):
    return M.MAVLink(None, srcSystem=system, srcComponent=1)


def decoded(msg_bytes):
    return M.MAVLink(None).decode(bytearray(msg_bytes))


def highres(enc, t_us, fx, fy, wz, fields=0b111111111111):
    return enc.highres_imu_encode(t_us, fx, -fy, -G, 0.0, 0.0, -wz, 0, 0, 0, 0, 0, 0, 0, fields).pack(enc)


@pytest.fixture
def driver():
    d = MavlinkImuDriver(Inbox(), f"udpin:127.0.0.1:{udp_free_port()}", start=False)
    yield d
    d.close()


def samples(d):
    return [s for _, p in d.inbox.drain() for s in protocol.decode_imu(p)]


@pytest.mark.parametrize("turn", [+1, -1])
def test_turning_left_and_right_gives_the_right_signs(driver, turn):
    # A vehicle turning left (counter-clockwise seen from above) at 0.3 rad/s and 3 m/s feels a
    # centripetal force to the left; FRD reports both with the opposite sign.
    enc = encoder()
    driver.handle(decoded(highres(enc, 1_000_000, 0.5, turn * 0.9, turn * 0.3)), 100.0)
    (s,) = samples(driver)
    assert s.wz == pytest.approx(turn * 0.3) and s.fy == pytest.approx(turn * 0.9) and s.fx == pytest.approx(0.5)


def test_scaled_imu_units_are_converted(driver):
    driver.active = "SCALED_IMU"
    enc = encoder()
    msg = enc.scaled_imu_encode(2500, 102, -204, -1000, 0, 0, -300, 0, 0, 0).pack(enc)
    driver.handle(decoded(msg), 50.0)
    (s,) = samples(driver)
    # Each int16 is ArduPilot's truncation toward zero: decoded to the middle of its unit.
    assert s.fx == pytest.approx(0.1025 * G) and s.fy == pytest.approx(0.2045 * G) and s.wz == pytest.approx(0.3005)


def test_bad_values_and_other_vehicles_never_reach_the_filter(driver):
    enc, other = encoder(1), encoder(2)
    driver.handle(decoded(highres(enc, 1_000_000, float("nan"), 0, 0)), 1.0)
    driver.handle(decoded(highres(enc, 1_010_000, 500.0, 0, 0)), 1.0)
    driver.handle(decoded(highres(other, 1_020_000, 0.1, 0, 0)), 1.0)
    driver.handle(decoded(highres(enc, 1_030_000, 0.1, 0, 0, fields=0)), 1.0)  # 0: all valid (old firmware)
    driver.handle(decoded(highres(enc, 1_040_000, 0.1, 0, 0, fields=0b1)), 1.0)  # yacc, zgyro not updated
    assert len(samples(driver)) == 1
    c = driver.counters
    assert (c["rejected_non_finite"], c["rejected_absurd"], c["other_system"], c["highres_missing_fields"]) == (1, 1, 1, 1)


def test_clock_mapping_follows_timesync_and_survives_a_reboot():
    ck = ClockMapper()
    # Arrival-based until TIMESYNC: the least delayed message sets the offset.
    assert ck.map(10.0, 1000.020) == pytest.approx(1000.020)
    assert ck.map(10.01, 1000.011) == pytest.approx(1000.011)
    ck.timesync(sent_host=1000.100, received_host=1000.104, autopilot_s=10.097)
    assert ck.source == "timesync" and ck.map(10.2, 1000.3) == pytest.approx(10.2 + 1000.102 - 10.097)
    # Reboot: boot time starts again; the mapping restarts from arrivals and keeps increasing.
    t_before = ck.map(10.3, 1000.35)
    t_after = ck.map(0.5, 1001.0)
    assert ck.counters["autopilot_reboot"] == 1 and t_after > t_before
    # A uint32 millisecond counter wrapping is unwrapped.
    ck2 = ClockMapper()
    ck2.map(ck2.unwrap_ms(2**32 - 10), 5.0)
    assert ck2.unwrap_ms(5) == pytest.approx((2**32 + 5) / 1000.0) and ck2.counters["ms_wrap"] == 1


def test_odometry_is_in_frd_with_signs_flipped():
    xv = np.array([0.3, 1.0, 2.0, 4.0, 5.0])
    P = np.diag([0.01, 0.1, 0.2, 1.0, 2.0])
    f = odometry_fields(12.5, xv, P)
    (t_us, frame, child, x, y, z, q, vfwd, vright) = f[:9]
    assert (t_us, frame, child) == (12_500_000, M.MAV_FRAME_LOCAL_FRD, M.MAV_FRAME_BODY_FRD)
    assert (x, y) == (4.0, -5.0)
    assert 2 * math.atan2(q[3], q[0]) == pytest.approx(-0.3)
    c, s = math.cos(0.3), math.sin(0.3)
    assert vfwd == pytest.approx(c * 1.0 + s * 2.0) and vright == pytest.approx(-(-s * 1.0 + c * 2.0))
    pose_cov = f[13]
    assert pose_cov[0] == 1.0 and pose_cov[6] == 2.0 and pose_cov[20] == pytest.approx(0.01)


def test_hostile_bytes_on_the_wire_are_counted_and_do_not_crash():
    port = udp_free_port()
    d = MavlinkImuDriver(Inbox(), f"udpin:127.0.0.1:{port}")
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc, intruder = encoder(1), encoder(7)
    rng = random.Random(3)
    try:
        good = [highres(enc, 1_000_000 + 10_000 * k, 0.1, 0.0, 0.0) for k in range(50)]
        for k, frame in enumerate(good):
            tx.sendto(frame, ("127.0.0.1", port))
            bad = bytearray(frame)
            bad[-1] ^= 0xFF  # broken CRC
            tx.sendto(bytes(bad), ("127.0.0.1", port))
            tx.sendto(frame[: len(frame) // 2], ("127.0.0.1", port))  # truncated
            tx.sendto(bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))), ("127.0.0.1", port))
            tx.sendto(highres(intruder, 1_000_000 + 10_000 * k, 9.0, 9.0, 9.0), ("127.0.0.1", port))
        flood = highres(intruder, 5, 0, 0, 0)
        for _ in range(20_000):  # a flood from the second vehicle: bounded in time, dropped
            tx.sendto(flood, ("127.0.0.1", port))
        deadline = time.monotonic() + 10
        while d.counters["other_system"] < 100 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        got = samples(d)
        assert d._thread.is_alive()
        assert 0 < len(got) <= 50 and all(s.fx == pytest.approx(0.1) for s in got)
        assert d.counters["bad_data"] > 0 and d.counters["other_system"] >= 50
    finally:
        tx.close()
        d.close()


def test_pan_track_interpolates_the_short_way_and_knows_its_limits():
    from drivers.pan_track import MAX_HOLD, PanTrack

    track = PanTrack()
    track.add(1.0, math.pi - 0.1)
    track.add(2.0, -math.pi + 0.1)  # crossed the +-pi seam going counter-clockwise
    assert math.remainder(track.at(1.5) - math.pi, 2 * math.pi) == pytest.approx(0.0, abs=1e-12)
    assert track.at(0.5) is None and track.at(2.0 + 2 * MAX_HOLD) is None
    assert track.at(2.0 + MAX_HOLD / 2) == pytest.approx(-math.pi + 0.1)
