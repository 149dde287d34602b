"""What the fuzzing found (docs/fuzz-results.md), one minimal reproducer each. Each failed
before its fix (they were strict xfails) and now guards against the bug coming back."""
import math
from unittest import mock

import msgpack
import pytest

from service import config, protocol, recording
from service.tools import replay

from . import honest


def test_config_file_not_utf8_is_a_config_error(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_bytes(b"[loop]\nrate_hz = 100.0 # \xef\n")
    with pytest.raises(config.ConfigError):
        config.load(str(path), env={})


def test_replay_of_a_record_whose_kind_is_not_text(tmp_path):
    path = tmp_path / "r.bslam"
    path.write_bytes(msgpack.packb({"format": recording.FORMAT, "version": 1})
                     + msgpack.packb([{}, b"\x80"], use_bin_type=True))
    try:
        replay(str(path), config.load(env={}), None)
    except ValueError:
        pass  # a malformed recording may be refused; anything else escaped


checkpoint = pytest.importorskip("service.checkpoint")


def test_checkpoint_with_a_huge_sighting_sigma(tmp_path):
    eng = honest.engine()
    recs = honest.records()
    for k, p, t in recs[:700]:
        eng.ingest(k, p, t)
    body = msgpack.unpackb(checkpoint.encode_body(eng, eng.cfg.raw), raw=False)
    cand = next(c for c in body["initializer"]["candidates"] if len(c["stored"]) >= 2)
    cand["stored"][0][3] = 1e200  # [t, z, pan, sigma, clone]
    path = tmp_path / "huge-sigma.ckpt"
    path.write_bytes(checkpoint.frame(msgpack.packb(body, use_bin_type=True)))
    try:
        ck = checkpoint.read(str(path))
    except checkpoint.CheckpointError:
        return  # refusing it is a fix
    resumed = honest.engine()
    resumed.restore(ck)
    for k, p, t in recs[700:800]:
        resumed.ingest(k, p, t)
    resumed.state_message()
    resumed.map_message()


@pytest.mark.parametrize("obj, decode", [
    ({"t": 2**1024, "wz": 0, "fx": 0, "fy": 0}, protocol.decode_imu),
    ({"t": 1.0, "pan": 0.0, "obs": [[1, 2**1024]]}, protocol.decode_bearings),
])
def test_decoders_on_ints_beyond_float_range(obj, decode):
    with mock.patch.object(protocol, "unpack", lambda p: obj):
        with pytest.raises(protocol.ProtocolError):
            decode(b"")


DATA = __import__("pathlib").Path(__file__).parent / "data"


def test_map_message_after_the_fuzzed_session():
    _, records = recording.read(DATA / "map-message-sqrt-domain.bslam")  # 196 records, minimized
    eng = honest.engine()
    for kind, payload in records:
        eng.ingest(kind, payload)
        eng.map_message()


def test_config_max_future_zero(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[loop]\nmax_future = -0\n")
    try:
        cfg = config.load(str(path), env={})
    except config.ConfigError:
        return
    from service.engine import Engine

    Engine(cfg, log_interval=math.inf)


def test_config_tiny_max_dt(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[filter]\nmax_dt = 5e-324\n")
    try:
        cfg = config.load(str(path), env={})
    except config.ConfigError:
        return
    from service.engine import Engine
    from service.samples import ImuSample

    eng = Engine(cfg, log_interval=math.inf)
    for j in range(5):
        eng.ingest("imu", protocol.encode_imu([ImuSample(0.01 * (j + 1), 0.0, 0.1, 0.0)]))
    eng.state_message()
