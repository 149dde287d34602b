"""Real ``bslam run`` processes: SIGKILL at random moments (often in a write), then --resume."""
import os
import random
import subprocess
import sys

import msgpack
import pytest

from .harness import ROOT, Rig, kill_cycles

INTERVAL = 0.05  # s: a write is nearly always in progress


def test_kill_9_at_random_moments_then_resume(tmp_path):
    rig = Rig(str(tmp_path), interval=INTERVAL)
    try:
        kill_cycles(rig, 4, random.Random(1), warmup_landmarks=10)
        rig.wait_for(rig.fusing_states, 60, "fused states")
        rc, last = rig.terminate()
    finally:
        rig.close()
    assert rig.corrupt == []  # the file was always whole and valid
    killed = rig.cycles[:-1]
    assert len(killed) == 4 and all(c.restored_ok and c.reset_flagged for c in killed), rig.cycles
    assert all(c.landmarks >= 10 for c in rig.cycles)
    # How much was lost per kill is a wall-clock figure: printed here, measured over 100
    # kills by bench/soak_checkpoint.py (`make soak`) against the one-interval bound.
    print(f"\ncheckpoint age at the kill (max) {max(c.checkpoint_age_s for c in killed):.3f} s; "
          f"data lost (max) {max(c.data_lost_s for c in killed):.3f} s; interval {INTERVAL} s")
    # The map only grows across restarts: nothing checkpointed was lost.
    counts = [c.landmarks for c in rig.cycles]
    assert counts == sorted(counts), counts
    # A clean stop writes a last checkpoint after the final fuse: nothing lost at all.
    assert rc == 0, rig.log_tail()
    assert last.checkpoint_t is not None and last.last_state_t is not None
    assert last.checkpoint_t >= last.last_state_t - 1e-9, last
    assert not [f for f in os.listdir(tmp_path) if f.endswith(".tmp") and f != ".bslam.ckpt.tmp"]


def _run(args, timeout=60):
    env = {k: v for k, v in os.environ.items() if not k.startswith("BSLAM_")}
    return subprocess.run([sys.executable, "-m", "service", "run", *args], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("damage", ["garbage", "truncated", "bitflip", "version"])
def test_resume_refuses_a_bad_checkpoint_with_a_clear_message(tmp_path, damage, small_checkpoint):
    path = tmp_path / "bad.ckpt"
    data = bytearray(small_checkpoint)
    if damage == "garbage":
        data = bytearray(b"not a checkpoint at all")
    elif damage == "truncated":
        data = data[: len(data) // 2]
    elif damage == "bitflip":
        data[len(data) // 2] ^= 0x10
    else:
        head = msgpack.unpackb(bytes(data))
        head["version"] = 2
        data = bytearray(msgpack.packb(head))
    path.write_bytes(bytes(data))
    proc = _run(["--checkpoint", str(path), "--resume", "--listen", "tcp/127.0.0.1:1"])
    assert proc.returncode != 0
    assert "cannot resume" in proc.stderr and str(path) in proc.stderr
    expected = {"garbage": "not valid msgpack", "truncated": "not valid msgpack", "bitflip": "checksum",
                "version": "version 2 is not supported"}[damage]
    assert expected in proc.stderr, proc.stderr
    assert path.read_bytes() == bytes(data)  # refused, not overwritten


def test_resume_needs_a_path():
    proc = _run(["--resume"])
    assert proc.returncode != 0 and "--resume needs a checkpoint file" in proc.stderr
