"""Configuration, recordings, MAVLink and checkpoints on random input: each raises only its
documented error (ConfigError, ValueError, nothing, CheckpointError)."""
import math
import os

import msgpack
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from drivers.base import Inbox  # noqa: E402
from drivers.mavlink_imu import MavlinkImuDriver  # noqa: E402
from service import config, protocol, recording  # noqa: E402

from .strategies import values  # noqa: E402

M = mavutil.mavlink
FAST = settings(max_examples=300, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

# --- configuration ------------------------------------------------------------------------------
TOML_VALUES = ["1e999", "-inf", "nan", "0", "-0.0", "1.7e308", "9223372036854775807", "true", '""', '"x"', "[]",
               "[1]", '["a"]', "[nan, 0, 0, 0, 0]", "{}", "{ a = 1 }", "1979-05-27T07:32:00Z", "-1", "1e-300",
               '"fej"', "[[1]]", "0x10"]
lines = st.one_of(
    st.builds(lambda s, k, v: f"[{s}]\n{k} = {v}", st.sampled_from(list(config.SCHEMA) + ["nope"]),
              st.sampled_from(sorted({k for keys in config.SCHEMA.values() for k in keys}) + ["zz"]),
              st.sampled_from(TOML_VALUES)),
    st.text(alphabet="[]=\"'{}.,#\n \tabcxyz019-+e_", max_size=40))


@FAST
@given(st.lists(lines, max_size=6).map("\n".join))
def test_config_text_raises_only_config_error(tmp_path, text):
    path = tmp_path / "c.toml"
    path.write_text(text)
    try:
        config.load(str(path), env={})
    except config.ConfigError:
        pass


# --- recordings ---------------------------------------------------------------------------------
def a_recording(items):
    head = msgpack.packb({"format": recording.FORMAT, "version": 1})
    return head + b"".join(msgpack.packb(i, use_bin_type=True) for i in items)


record_items = st.one_of(st.tuples(st.sampled_from(["imu", "bearings"]), st.binary(max_size=20)).map(list),
                         st.tuples(st.sampled_from(["imu", "bearings", "x"]), values).map(list), values)


@FAST
@given(st.one_of(st.binary(max_size=120),
                 st.lists(record_items, max_size=5).map(a_recording),
                 st.tuples(st.lists(record_items, min_size=1, max_size=5).map(a_recording), st.integers(0, 200))
                 .map(lambda bt: bt[0][: bt[1]])))
def test_recording_read_raises_only_value_error(tmp_path, data):
    path = tmp_path / "r.bslam"
    path.write_bytes(data)
    try:
        _, records = recording.read(path)
        for kind, payload in records:
            assert isinstance(payload, bytes)
    except ValueError:
        pass


# --- MAVLink ------------------------------------------------------------------------------------
_RANGES = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
           "int32_t": (-(2**31), 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-(2**63), 2**63 - 1),
           "uint64_t": (0, 2**64 - 1)}
F32 = st.one_of(st.floats(width=32, allow_nan=True, allow_infinity=True), st.floats(-200, 200, width=32),
                st.sampled_from([0.0, -0.0, 9.80665, 156.9, 157.0, 35.0, 35.1]))
FOCUS = ["HEARTBEAT", "COMMAND_ACK", "TIMESYNC", "GIMBAL_DEVICE_ATTITUDE_STATUS", "HIGHRES_IMU", "SCALED_IMU",
         "RAW_IMU"]


def field_strategy(ftype, n):
    if ftype == "char":
        return st.binary(max_size=max(n, 1))
    if ftype in _RANGES:
        lo, hi = _RANGES[ftype]
        one = st.one_of(st.integers(lo, hi), st.sampled_from([lo, hi, 0]),
                        st.integers(max(lo, -20000), min(hi, 20000)))
    else:
        one = F32
    return st.lists(one, min_size=n, max_size=n) if n else one


@st.composite
def mavlink_messages(draw):
    name = draw(st.sampled_from(FOCUS))
    cls = M.mavlink_map[getattr(M, f"MAVLINK_MSG_ID_{name}")]
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
    args = [draw(field_strategy(t, lengths.get(f, 0))) for f, t in zip(cls.fieldnames, cls.fieldtypes)]
    msg = cls(*args)
    if name == "COMMAND_ACK" and draw(st.booleans()):
        msg.command = M.MAV_CMD_SET_MESSAGE_INTERVAL
    if name == "HIGHRES_IMU" and draw(st.booleans()):
        msg.fields_updated = draw(st.sampled_from([0, 0xFFFF, 0b100011]))
    return msg


@pytest.fixture(scope="module")
def driver():
    d = MavlinkImuDriver(Inbox(), "udpin:127.0.0.1:0", start=False)
    d.link = "connecting"
    yield d
    d.close()


@FAST
@given(st.lists(st.tuples(mavlink_messages(), st.sampled_from([1, 1, 1, 2]),
                          st.floats(0, 1e6), st.integers(0, 3)), min_size=1, max_size=8))
def test_mavlink_handle_never_raises(driver, msgs):
    enc = M.MAVLink(None, srcSystem=1, srcComponent=1)
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    for msg, system, arrival, flip in msgs:
        enc.srcSystem = system
        raw = bytearray(msg.pack(enc))
        if flip:
            raw[flip * 7 % len(raw)] ^= 0x10
        for m in parser.parse_buffer(bytes(raw)) or []:
            driver.handle(m, arrival)  # must not raise
    for kind, payload in driver.inbox.drain():
        for s in protocol.decode_imu(payload):
            assert all(math.isfinite(v) for v in (s.t, s.wz, s.fx, s.fy))


@FAST
@given(st.binary(min_size=1, max_size=300))
def test_mavlink_random_bytes_through_the_parser(driver, data):
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    for m in parser.parse_buffer(b"\xfd" + data) or []:
        driver.handle(m, 1.0)


# --- checkpoints --------------------------------------------------------------------------------
checkpoint = pytest.importorskip("service.checkpoint")


@pytest.fixture(scope="module")
def valid_checkpoint(tmp_path_factory):
    from . import honest

    eng = honest.engine()
    for k, p, t in honest.records()[:700]:
        eng.ingest(k, p, t)
    path = tmp_path_factory.mktemp("ck") / "valid.ckpt"
    checkpoint.write(str(path), eng, eng.cfg.raw)
    return path.read_bytes()


def read_only_checkpoint_error(path, data):
    path.write_bytes(data)
    try:
        checkpoint.read(str(path))
    except checkpoint.CheckpointError:
        pass


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.one_of(st.binary(max_size=200),
                 st.tuples(st.integers(0, 10**9), st.integers(0, 7)).map(lambda t: ("flip",) + t),
                 st.integers(0, 10**9).map(lambda n: ("cut", n)),
                 values.map(lambda v: ("body", v))))
def test_checkpoint_read_raises_only_checkpoint_error(tmp_path, valid_checkpoint, case):
    data = valid_checkpoint
    if isinstance(case, bytes):
        data = case
    elif case[0] == "flip":
        b = bytearray(data)
        b[case[1] % len(b)] ^= 1 << case[2]
        data = bytes(b)
    elif case[0] == "cut":
        data = data[: case[1] % len(data)]
    else:  # any body, with a valid checksum
        try:
            data = checkpoint.frame(msgpack.packb(case[1], use_bin_type=True))
        except OverflowError:
            assume(False)
    read_only_checkpoint_error(tmp_path / "x.ckpt", data)


@settings(max_examples=150, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(st.data())
def test_checkpoint_body_with_one_value_changed(tmp_path, valid_checkpoint, data):
    """A body changed in one place, re-framed with a valid checksum: CheckpointError or a
    checkpoint that reads."""
    body = msgpack.unpackb(msgpack.unpackb(valid_checkpoint, raw=False)["body"], raw=False)
    node, path = body, []
    while isinstance(node, (dict, list)) and node and data.draw(st.integers(0, 3)) > 0:
        key = data.draw(st.sampled_from(list(node)) if isinstance(node, dict) else st.integers(0, len(node) - 1))
        path.append((node, key))
        node = node[key]
    if path:
        parent, key = path[-1]
        parent[key] = data.draw(values)
    try:
        framed = checkpoint.frame(msgpack.packb(body, use_bin_type=True))
    except OverflowError:
        assume(False)
    read_only_checkpoint_error(tmp_path / "x.ckpt", framed)
