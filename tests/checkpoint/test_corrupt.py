"""Every damaged or inconsistent checkpoint is refused with CheckpointError, never anything else,
and a refused read leaves nothing half-restored."""
import math
import random

import msgpack
import numpy as np
import pytest

from service import checkpoint
from service.checkpoint import CheckpointError
from service.engine import Engine

from .conftest import make_cfg


def refused(data: bytes) -> str:
    try:
        checkpoint.loads(data)
    except CheckpointError as e:
        return str(e)
    except BaseException as e:  # noqa: B036 - the point: nothing else may come out
        pytest.fail(f"{type(e).__name__} instead of CheckpointError: {e}")
    pytest.fail("a damaged checkpoint was accepted")


def test_the_small_checkpoint_is_valid(small_checkpoint):
    ck = checkpoint.loads(small_checkpoint)
    assert len(ck.landmark_ids) == 2 and ck.make_filter().initializer.candidate_count() == 4
    assert len(small_checkpoint) < 10_000


def test_truncated_at_every_byte_is_refused(small_checkpoint):
    for i in range(len(small_checkpoint)):
        refused(small_checkpoint[:i])


def test_bit_flips_are_refused(small_checkpoint):
    data = small_checkpoint
    rng = random.Random(0)
    positions = [(i, b) for i in range(64) for b in range(8)]  # every bit of the header
    positions += [(i, rng.randrange(8)) for i in range(64, len(data))]  # a bit of every other byte
    reasons = set()
    for i, b in positions:
        d = bytearray(data)
        d[i] ^= 1 << b
        reasons.add(refused(bytes(d)).split(":")[0])
    assert "checksum mismatch" in reasons


def test_garbage_and_extra_bytes_are_refused(small_checkpoint):
    rng = np.random.default_rng(0)
    for n in (1, 2, 16, 1000):
        refused(rng.bytes(n))
    refused(small_checkpoint + b"\x00")
    assert "empty" in refused(b"")
    assert "not a bslam-checkpoint" in refused(msgpack.packb([1, 2, 3]))
    assert "not a bslam-checkpoint" in refused(msgpack.packb({"format": "other", "version": 1}))
    assert "extension" in refused(msgpack.packb(msgpack.ExtType(1, b"x")))


def test_wrong_version_is_refused(small_checkpoint):
    head = msgpack.unpackb(small_checkpoint)
    for v in (0, 2, "1", None):
        head["version"] = v
        assert "is not supported" in refused(msgpack.packb(head, use_bin_type=True))


def test_missing_files_are_refused(tmp_path):
    with pytest.raises(CheckpointError, match="cannot read"):
        checkpoint.read(str(tmp_path / "nope.ckpt"))
    with pytest.raises(CheckpointError, match="cannot read"):
        checkpoint.read(str(tmp_path))


# --- a valid checksum over an inconsistent body: the checks behind the checksum ------------
def tampered(small_checkpoint, change) -> str:
    body = msgpack.unpackb(msgpack.unpackb(small_checkpoint)["body"])
    change(body)
    return refused(checkpoint.frame(msgpack.packb(body, use_bin_type=True)))


def _arr(a):
    return {"shape": list(np.shape(a)), "data": np.asarray(a, dtype="<f8").tobytes()}


def _P(body):
    s = body["state"]
    n = s["n"]
    return np.frombuffer(s["P"]["data"], dtype="<f8").reshape(n, n).copy()


def _set_P(body, P):
    body["state"]["P"] = _arr(P)


def _P_with(body, fn):
    P = _P(body)
    fn(P)
    _set_P(body, P)


CASES = {
    "n larger than the blocks": (lambda b: b["state"].update(n=b["state"]["n"] + 2), "state.x: shape"),
    "P of the wrong shape": (lambda b: b["state"].update(P=_arr(np.eye(3))), "state.P: shape"),
    "P data short": (lambda b: b["state"]["P"].update(data=b["state"]["P"]["data"][:-8]), "bytes of data"),
    "non-finite P": (lambda b: _P_with(b, lambda P: P.__setitem__((6, 7), math.nan)), "non-finite"),
    "non-finite x": (lambda b: b["state"].update(x=_arr(np.full(b["state"]["n"], math.inf))), "non-finite"),
    "negative variance": (lambda b: _P_with(b, lambda P: P.__setitem__((8, 8), -1.0)), "non-positive variance"),
    "asymmetric P": (lambda b: _P_with(b, lambda P: P.__setitem__((5, 9), P[5, 9] + 1.0)), "not symmetric"),
    "indefinite vehicle block": (lambda b: _P_with(b, lambda P: (P.__setitem__((0, 1), 10.0), P.__setitem__((1, 0), 10.0))),
                                 "not positive definite"),
    "non-finite phi": (lambda b: b["state"].update(phi=_arr(np.full((5, 5), math.nan))), "state.phi: non-finite"),
    "overlapping blocks": (lambda b: b["state"]["blocks"][1].__setitem__(1, b["state"]["blocks"][1][1] - 1), "tile the state"),
    "block of the wrong size": (lambda b: b["state"]["blocks"][0].__setitem__(2, 7), "has size"),
    "unknown block kind": (lambda b: b["state"]["blocks"][0].__setitem__(0, ["idf", 3]), "not a block key"),
    "duplicate block": (lambda b: b["state"]["blocks"].__setitem__(1, b["state"]["blocks"][0]), "expected"),
    "landmark without a block": (lambda b: b["filter"]["landmarks"].append([999, ["lm", 999]]), "no landmark block"),
    "landmark block without a landmark": (lambda b: b["filter"]["landmarks"].pop(), "disagree"),
    "sighting of a missing clone": (lambda b: b["initializer"]["candidates"][0]["stored"][0].__setitem__(4, ["clone", 999]),
                                    "not a clone block"),
    "clone counter behind": (lambda b: b["initializer"].update(next_clone=0), "next_clone"),
    "n_clones off": (lambda b: b["initializer"].update(n_clones=b["initializer"]["n_clones"] + 1), "n_clones"),
    "other initializer": (lambda b: b["config"]["initializer"].update(name="inverse-depth"), "initializer"),
    "unknown filter key": (lambda b: b["config"]["filter"].update(nosuch=1), "config: filter.nosuch"),
    "no filter section": (lambda b: b["config"].pop("filter"), "config: missing section filter"),
    "bad config value": (lambda b: b["config"]["filter"].update(max_dt=-1.0), "config: filter"),
    "state beyond max_dim": (lambda b: b["config"]["filter"].update(max_landmarks=1, max_clones=1), "max_dim"),
    "a number as text": (lambda b: b["filter"].update(t="12.5"), "filter.t: expected a number"),
    "non-finite time": (lambda b: b["filter"].update(t=math.inf), "filter.t: must be finite"),
    "missing section": (lambda b: b.pop("initializer"), "body: missing initializer"),
    "missing field": (lambda b: b["state"].pop("phi"), "state: missing phi"),
    "init record broken": (lambda b: b["filter"]["init_log"].append({"source_id": 1}), "init_log[2]: missing"),
    "counters not a list": (lambda b: b["filter"].update(counters={"frames": 1}), "filter.counters: expected a list"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_an_inconsistent_body_is_refused_with_a_reason(small_checkpoint, case):
    change, reason = CASES[case]
    msg = tampered(small_checkpoint, change)
    assert reason in msg, msg


def test_a_refused_checkpoint_leaves_the_engine_untouched(small_checkpoint):
    cfg = make_cfg(filter={"max_clones": "4"})
    eng = Engine(cfg)
    filt, fusion_filt = eng.filt, eng.fusion.filt
    ck = checkpoint.loads(small_checkpoint)
    ck.body["state"]["blocks"].pop()  # damaged after the read: make_filter checks again
    with pytest.raises(CheckpointError):
        eng.restore(ck)
    assert eng.filt is filt and eng.fusion.filt is fusion_filt and eng.filt.t is None and eng.filt.state.n == 5


def test_other_sections_of_the_stored_configuration_do_not_matter(small_checkpoint):
    """zenoh, loop, health... come from the running configuration: a key an upgrade removed
    from them does not make the checkpoint unreadable."""
    body = msgpack.unpackb(msgpack.unpackb(small_checkpoint)["body"])
    body["config"]["health"]["removed_in_an_upgrade"] = 1.0
    body["config"]["nosuch_section"] = {"x": 1}
    ck = checkpoint.loads(checkpoint.frame(msgpack.packb(body, use_bin_type=True)))
    assert len(ck.landmark_ids) == 2 and ck.config_raw["nosuch_section"] == {"x": 1}


def test_an_orphan_clone_is_marginalized_not_refused(small_checkpoint):
    """A clone no sighting refers to (an initializer leak) can never be read again: the restore
    drops it (exact marginalization) and counts it, rather than refusing the whole map."""
    body = msgpack.unpackb(msgpack.unpackb(small_checkpoint)["body"])
    gone = body["initializer"]["candidates"].pop()
    ck = checkpoint.loads(checkpoint.frame(msgpack.packb(body, use_bin_type=True)))
    full = checkpoint.loads(small_checkpoint).make_filter()
    filt = ck.make_filter()
    assert filt.counters["checkpoint_orphan_clones_dropped"] == len(gone["stored"])
    assert filt.state.n == full.state.n - 3 * len(gone["stored"])
    assert filt.initializer._n_clones == full.initializer._n_clones - len(gone["stored"])
    for lid, key in filt.landmarks.items():  # the rest is the same Gaussian
        assert np.array_equal(filt.state.mean(key), full.state.mean(key))
        assert np.array_equal(filt.state.cov(key), full.state.cov(key))
