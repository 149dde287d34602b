"""The status rule: ``tracking`` only when no flag says the estimate is stale, broken,
relocalizing or inconsistent; each such flag alone takes it away."""
import pytest

from service.health import Flag, Health, status

BLOCKING = {
    Flag.IMU_STALE: "stale", Flag.RELOCALIZING: "relocalizing", Flag.INNOVATION_FAILURES: "degraded",
    Flag.CAMERA_STALE: "degraded", Flag.CLOCK_JUMP: "degraded", Flag.NUMERICAL_FAULT: "degraded",
    Flag.FILTER_RESET: "degraded", Flag.IMU_CLOCK_RATE: "degraded", Flag.IMU_LINK_DOWN: "degraded",
}


@pytest.mark.parametrize("flag,expected", BLOCKING.items(), ids=[f.name for f in BLOCKING])
def test_each_blocking_flag_alone_takes_tracking_away(flag, expected):
    assert status(0, True, True, True) == "tracking"
    assert status(int(flag), True, True, True) == expected


def test_informational_flags_leave_tracking():
    for flag in (Flag.IMU_GAP_BRIDGED, Flag.INPUT_REJECTED, Flag.OVERLOAD, Flag.TICK_FAULT):
        assert status(int(flag), True, True, True) == "tracking"


def test_an_unhealthy_state_is_a_fault_whatever_the_flags():
    assert status(0, True, False, True) == "fault"
    assert status(int(Flag.IMU_STALE), True, False, True) == "fault"
    assert status(0, False, False, False) == "waiting_for_imu"


def test_event_flags_are_held_then_drop_and_staleness_follows_the_wall_clock():
    h = Health(hold=5.0, imu_timeout=0.5)
    h.event(Flag.CLOCK_JUMP, 10.0)
    assert h.word(12.0, None) & Flag.CLOCK_JUMP and not h.word(15.5, None) & Flag.CLOCK_JUMP
    h.imu_arrived(100.0)
    assert not h.word(15.5, 100.4) & Flag.IMU_STALE and h.word(15.5, 100.6) & Flag.IMU_STALE
    assert h.word(15.5, None) == 0  # a replay has no wall clock: no staleness
