"""MCAP recordings: what the live service writes, read back with the reference reader (mcap's
own ``make_reader``); replays of MCAP and of the old format; conversion; the recorded
configuration and its overrides; a recording cut short; hostile files."""
import asyncio
import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service import buildinfo, config, protocol, recording
from service.loop import Service
from service.session import client_config, open_session
from service.tools import replay
from sim.publishers import SimPublisher
from sim.scenario import load_scenario
from sim.simulate import simulate
from tests.fuzz import honest

mcap_reader = pytest.importorskip("mcap.reader")
ROOT = Path(__file__).resolve().parents[2]


def bslam(*args, **kw):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    env = {k: v for k, v in env.items() if not k.startswith("BSLAM_")}
    return subprocess.run([sys.executable, "-m", "service", *args], capture_output=True, text=True, timeout=120,
                          env=env, cwd=ROOT, **kw)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """A live service with the inverse-depth initializer recording a short simulated run."""
    from tests.service.conftest import free_port

    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    endpoint = f"tcp/127.0.0.1:{free_port()}"

    async def go():
        cfg = config.load(env={}, overrides={"zenoh": {"listen": endpoint}, "loop": {"latency": "1.0"},
                                             "initializer": {"name": "inverse-depth"}})
        svc = Service(cfg, record_path=str(path))
        stop = asyncio.Event()
        task = asyncio.create_task(svc.run(stop))
        await asyncio.wait_for(svc.started.wait(), 10)
        session = open_session(client_config([endpoint]))
        run = simulate(dataclasses.replace(load_scenario("densemap"), duration_max=12.0), 5)
        pub = SimPublisher(session, cfg.keys, run, speed=10.0)
        await asyncio.sleep(0.3)
        try:
            await pub.run_realtime()
            session.put(cfg.keys.imu, b"\xc1")  # a rejected input is recorded too
            await asyncio.sleep(0.3)
        finally:
            stop.set()
            await asyncio.wait_for(task, 10)
            pub.close()
            session.close()
        return svc

    return asyncio.run(go()), path


def test_the_reference_reader_sees_a_channel_per_key_with_schemas_counts_and_metadata(live):
    svc, path = live
    keys, eng = svc.cfg.keys, svc.engine
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f)
        assert reader.get_header().library.startswith("bearing-slam ")
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        messages = list(reader.iter_messages(log_time_order=False))
    channels = {c.topic: c for c in summary.channels.values()}
    assert set(channels) == {keys.imu, keys.bearings, keys.state, keys.map, keys.status, keys.diagnostics}
    counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
    for topic, ch in channels.items():
        schema = summary.schemas[ch.schema_id]
        assert ch.message_encoding == "msgpack" and schema.encoding == "jsonschema"
        assert json.loads(schema.data)["title"] == "bslam." + topic.rsplit("/", 1)[1]
        assert ch.metadata["role"] == ("input" if topic in (keys.imu, keys.bearings) else "output")
    # Every record the engine received, every state and map it published (its own counters).
    assert counts[keys.imu] == eng.received["imu"] > 50 and counts[keys.bearings] == eng.received["bearings"] > 50
    assert counts[keys.state] == eng.state_seq and counts[keys.map] == eng.map_seq
    assert summary.statistics.message_count == len(messages) == sum(counts.values())
    # Arrival order: log times strictly increasing in the file, the sequence counting the records.
    log_times = [m.log_time for _, _, m in messages]
    assert all(b > a for a, b in zip(log_times, log_times[1:]))
    assert [m.sequence for _, _, m in messages] == list(range(len(messages)))
    assert b"\xc1" in [bytes(m.data) for _, c, m in messages if c.topic == keys.imu]  # as received
    last_state = protocol.unpack([m.data for _, c, m in messages if c.topic == keys.state][-1])
    assert last_state["seq"] == eng.state_seq
    # The configuration, the version, the revision.
    info = metadata["bslam"]
    assert {s: json.loads(v) for s, v in metadata["config"].items()} == svc.cfg.raw
    assert info["package_version"] == buildinfo.package_version() and info["source"] == "service"
    git = shutil.which("git") and subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True)
    if git and git.returncode == 0:
        assert info["git_revision"].split("+")[0] == git.stdout.strip()
    else:
        assert info["git_revision"] == "unknown"


def test_every_valid_message_matches_its_channel_schema(live):
    fastjsonschema = pytest.importorskip("fastjsonschema")
    svc, path = live
    checked = {}
    with open(path, "rb") as f:
        for schema, channel, message in mcap_reader.make_reader(f).iter_messages():
            try:
                obj = protocol.unpack(message.data)
            except protocol.ProtocolError:
                assert channel.metadata["role"] == "input"  # the garbage put on the wire
                continue
            if channel.topic not in checked:
                checked[channel.topic] = fastjsonschema.compile(json.loads(schema.data))
            checked[channel.topic](obj)  # raises JsonSchemaValueException on a mismatch
    assert len(checked) == 6
    # And the schemas are not vacuous: a frame without its bearings, a state without cov fail.
    with pytest.raises(fastjsonschema.JsonSchemaValueException):
        checked[svc.cfg.keys.bearings]({"t": 1.0, "pan": 0.0})
    with pytest.raises(fastjsonschema.JsonSchemaValueException):
        checked[svc.cfg.keys.imu]({"batch": [[1.0, 0.0, 0.0]]})
    with pytest.raises(fastjsonschema.JsonSchemaValueException):
        checked[svc.cfg.keys.bearings]({"t": 1.0, "obs": [["a", 0.1]]})


def test_replay_uses_the_recorded_configuration_and_equals_the_live_run(live, tmp_path):
    svc, path = live
    result = replay(str(path))  # no configuration given: the recorded one
    assert result["initializer"] == "inverse-depth"
    assert result["map"]["landmarks"] == svc.engine.map_message()["landmarks"]
    assert result["matches_recorded_map"] is True  # the live run's own last map, in the file
    assert result["inputs"] == svc.recorder.count
    proc = bslam("replay", str(path), "--out", str(tmp_path / "a.out"))
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["initializer"] == "inverse-depth" and "overridden" not in proc.stderr
    again = bslam("replay", str(path), "--out", str(tmp_path / "b.out"))
    assert again.returncode == 0, again.stderr
    assert (tmp_path / "a.out").read_bytes() == (tmp_path / "b.out").read_bytes()


def test_each_override_of_the_recorded_configuration_is_warned_by_name(live, tmp_path):
    _, path = live
    (tmp_path / "c.toml").write_text("[health]\nhold = 7.0\n")
    proc = bslam("replay", str(path), "--config", str(tmp_path / "c.toml"), "--initializer", "constrained",
                 "--set", "filter.gate=9.0")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["initializer"] == "constrained"
    assert json.loads(proc.stdout)["matches_recorded_map"] is False
    warned = [line for line in proc.stderr.splitlines() if "overridden" in line]
    assert len(warned) == 3, warned
    for key in ("initializer.name", "filter.gate", "health.hold"):
        assert any(key in line for line in warned), (key, warned)


def test_bslam_record_takes_inputs_and_outputs_off_the_wire_with_its_configuration(endpoint, tmp_path):
    path = tmp_path / "wire.mcap"
    cfg = config.load(env={}, overrides={"zenoh": {"listen": endpoint, "vehicle": "rover2"}, "loop": {"latency": "1.0"}})

    async def go():
        svc = Service(cfg)
        stop = asyncio.Event()
        task = asyncio.create_task(svc.run(stop))
        await asyncio.wait_for(svc.started.wait(), 10)
        env = {k: v for k, v in os.environ.items() if not k.startswith("BSLAM_")}
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "service", "record", str(path), "--connect", endpoint, "--vehicle", "rover2",
            "--initializer", "inverse-depth", cwd=ROOT, env=env, stderr=asyncio.subprocess.PIPE)
        session = open_session(client_config([endpoint]))
        pub = SimPublisher(session, cfg.keys, simulate(dataclasses.replace(load_scenario("densemap"), duration_max=6.0), 2), speed=10.0)
        try:
            line = await asyncio.wait_for(proc.stderr.readline(), 30)  # subscribed
            assert b"recording bslam/rover2/*" in line, line
            await pub.run_realtime()
            await asyncio.sleep(0.5)
        finally:
            proc.send_signal(2)  # SIGINT: the recorder closes the file
            err = (await asyncio.wait_for(proc.stderr.read(), 30)).decode()
            await proc.wait()
            stop.set()
            await asyncio.wait_for(task, 10)
            pub.close()
            session.close()
        assert proc.returncode == 0, err
        return svc, pub

    svc, pub = asyncio.run(go())
    with open(path, "rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    counts = {c.topic: summary.statistics.channel_message_counts[i] for i, c in summary.channels.items()}
    keys = cfg.keys
    assert counts[keys.bearings] == pub.sent["frames"] and counts[keys.imu] > 0
    assert counts[keys.state] > 10 and counts[keys.map] > 0  # the service's outputs, as published
    stored = {s: json.loads(v) for s, v in metadata["config"].items()}
    assert stored["initializer"]["name"] == "inverse-depth" and stored["zenoh"]["vehicle"] == "rover2"
    assert metadata["bslam"]["source"] == "wire"
    result = replay(str(path))
    assert result["initializer"] == "inverse-depth" and result["inputs"] == counts[keys.imu] + counts[keys.bearings]


def old_format(path: Path, records) -> None:
    """The version-1 format, as the recorder wrote it before MCAP (docs/recording.md)."""
    with open(path, "wb") as f:
        f.write(msgpack.packb({"format": recording.FORMAT, "version": 1, "keys": ["bslam", "v1"]}))
        for kind, payload in records:
            f.write(msgpack.packb([kind, payload], use_bin_type=True))


def test_an_old_recording_and_its_mcap_conversion_replay_bit_identically(tmp_path):
    old, new = tmp_path / "run.bslam", tmp_path / "run.mcap"
    recs = [(k, p) for k, p, _ in honest.records()[:900]]
    recs.insert(500, ("imu", b"\x93\x01\x02"))  # rejected, and kept in its place
    old_format(old, recs)
    proc = bslam("convert", str(old), str(new))
    assert proc.returncode == 0, proc.stderr
    cfg = config.load(env={})
    a = replay(str(old), cfg, str(tmp_path / "old.out"))
    b = replay(str(new), cfg, str(tmp_path / "new.out"))
    assert a["inputs"] == b["inputs"] == len(recs)
    assert (tmp_path / "old.out").read_bytes() == (tmp_path / "new.out").read_bytes()
    assert recording.read(new)[0]["converted_from"] == "run.bslam"
    # Converted with the configuration it was made with: the replay takes that one.
    proc = bslam("convert", str(old), str(tmp_path / "idp.mcap"), "--initializer", "inverse-depth")
    assert proc.returncode == 0, proc.stderr
    c = replay(str(tmp_path / "idp.mcap"), None, str(tmp_path / "idp.out"))
    d = replay(str(old), config.load(env={}, overrides={"initializer": {"name": "inverse-depth"}}), str(tmp_path / "old-idp.out"))
    assert c["initializer"] == "inverse-depth" and c["map"] == d["map"]
    assert (tmp_path / "idp.out").read_bytes() == (tmp_path / "old-idp.out").read_bytes() != (tmp_path / "old.out").read_bytes()


def test_the_committed_fuzz_recording_converts_and_replays_the_same(tmp_path):
    old = ROOT / "tests/fuzz/data/map-message-sqrt-domain.bslam"
    recording.convert(old, tmp_path / "f.mcap")
    cfg = config.load(env={})
    a = replay(str(old), cfg, str(tmp_path / "a"))
    b = replay(str(tmp_path / "f.mcap"), cfg, str(tmp_path / "b"))
    assert a["inputs"] == b["inputs"] > 100 and (tmp_path / "a").read_bytes() == (tmp_path / "b").read_bytes()


def write(path, records, cfg=None, flush_every=None, monkeypatch=None):
    if flush_every is not None:
        monkeypatch.setattr(recording, "FLUSH_INTERVAL", flush_every)
    rec = recording.Recorder(path, protocol.Keys(), (cfg or config.load(env={})).raw, "test")
    for k, p in records:
        rec.write(k, p)
    return rec


def test_a_recording_cut_short_replays_what_it_holds(tmp_path, monkeypatch, caplog):
    recs = [(k, p) for k, p, _ in honest.records()[:600]]
    rec = write(tmp_path / "full.mcap", recs, flush_every=0.0, monkeypatch=monkeypatch)  # a chunk per message
    data = (tmp_path / "full.mcap").read_bytes()  # as a kill -9 leaves it: never closed, no summary
    rec.close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = replay(str(cut), config.load(env={}), str(tmp_path / "cut.out"))
    assert result["truncated"] and 0 < result["inputs"] < len(recs)
    assert "without its summary" in caplog.text
    head = tmp_path / "head.mcap"
    write(head, recs[: result["inputs"]]).close()
    ref = replay(str(head), config.load(env={}), str(tmp_path / "head.out"))
    assert (tmp_path / "cut.out").read_bytes()[:1000] == (tmp_path / "head.out").read_bytes()[:1000]
    assert ref["state"]["x"] == result["state"]["x"]


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full")
def test_a_full_disk_stops_the_recording_and_never_the_caller(caplog, monkeypatch):
    recs = [(k, p) for k, p, _ in honest.records()[:600]]
    rec = write("/dev/full", recs, flush_every=0.0, monkeypatch=monkeypatch)  # every flush: ENOSPC
    rec.write_output("state", b"\x80")
    rec.close()
    assert rec.failed and "No space left" in rec.failed and rec.count < 600
    assert "recording stopped" in caplog.text


def test_an_mcap_file_that_is_not_a_bslam_recording_is_refused_by_name(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(ValueError, match="not a bslam recording"):
        recording.open_recording(path)
    proc = bslam("replay", str(path))
    assert proc.returncode != 0 and "not a bslam recording" in proc.stderr


_GOOD = None


def good_bytes() -> bytes:
    global _GOOD
    if _GOOD is None:
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            write(Path(d) / "g.mcap", [(k, p) for k, p, _ in honest.records()[:120]]).close()
            _GOOD = (Path(d) / "g.mcap").read_bytes()
    return _GOOD


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.data())
def test_a_damaged_mcap_recording_raises_only_value_error(tmp_path, data):
    good = good_bytes()
    how = data.draw(st.sampled_from(["cut", "flip", "magic+junk"]))
    if how == "cut":
        b = good[: data.draw(st.integers(0, len(good)))]
    elif how == "flip":
        b = bytearray(good)
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(b) - 1))
            b[i] ^= 1 << data.draw(st.integers(0, 7))
        b = bytes(b)
    else:
        b = recording.MCAP_MAGIC + data.draw(st.binary(max_size=200))
    path = tmp_path / "d.mcap"
    path.write_bytes(b)
    try:
        for kind, payload in recording.open_recording(path).inputs():
            assert isinstance(kind, str) and isinstance(payload, bytes)
    except ValueError:
        pass


def test_the_git_revision_without_git_comes_from_the_install_time_file_or_is_unknown(tmp_path, monkeypatch):
    buildinfo.git_revision.cache_clear()
    monkeypatch.setenv("PATH", str(tmp_path))  # no git here
    monkeypatch.setattr(buildinfo, "REVISION_FILE", tmp_path / "REVISION")
    try:
        assert buildinfo.git_revision() == "unknown"
        buildinfo.git_revision.cache_clear()
        (tmp_path / "REVISION").write_text("0123abcd\n")
        assert buildinfo.git_revision() == "0123abcd"
    finally:
        buildinfo.git_revision.cache_clear()


def test_a_recorded_configuration_from_another_version_is_adopted_key_by_key():
    recorded = config.defaults()
    recorded["filter"]["gate"] = 9.0
    recorded["filter"]["retired_key"] = 1
    recorded["retired_section"] = {"a": 1}
    del recorded["loop"]["latency"]
    cfg, notes = config.adopt(recorded)
    assert cfg["filter"]["gate"] == 9.0 and cfg["loop"]["latency"] == config.defaults()["loop"]["latency"]
    assert "filter.retired_key" not in json.dumps(cfg) and "retired_section" not in cfg
    assert sorted(n.split(":")[0] for n in notes) == ["filter.retired_key", "loop.latency", "retired_section"]


def test_the_progress_bar_counts_the_inputs(live):
    pytest.importorskip("tqdm")
    _, path = live
    proc = bslam("replay", str(path), "--progress")
    assert proc.returncode == 0, proc.stderr
    n = json.loads(proc.stdout)["inputs"]
    assert f"{n}/{n}" in proc.stderr
