"""Where the service's memory goes: resident memory at each step of a resumed run, in process.

The parent builds the benchmark scene (bench/perf_scene.py) of N landmarks and writes its
checkpoint; a fresh child process then takes the path ``bslam run --resume`` takes (the imports,
``cli._resume`` reading the checkpoint, the engine restored from it), ingests IMU samples and
frames of 10 mapped bearings through ``Engine.ingest`` as the loop does (no zenoh: the
transport's own memory is the 100-landmark run of bench/perf_service.py), writes checkpoints
with the service's writer, and prints its RSS (and the high-water mark) after each step, from
/proc/self/status and /proc/self/smaps_rollup.

    .venv/bin/python bench/mem_probe.py [--landmarks 1000] [--seconds 12] [--checkpoint-every 5]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))


def status_mb() -> dict:
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM", "RssAnon"):
                out[k] = int(v.split()[0]) / 1024.0
    return out


def malloc_mb() -> str:
    """glibc's view: bytes in the heap (arena) free but kept, and in mmapped chunks."""
    try:
        import ctypes

        class Info(ctypes.Structure):
            _fields_ = [(k, ctypes.c_size_t) for k in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                        "fsmblks", "uordblks", "fordblks", "keepcost")]

        libc = ctypes.CDLL("libc.so.6")
        libc.mallinfo2.restype = Info
        m = libc.mallinfo2()
    except (OSError, AttributeError):
        return ""
    return f"  heap {m.arena / 2**20:6.1f} (free {m.fordblks / 2**20:6.1f})  mmapped {m.hblkhd / 2**20:6.1f}"


def report(step: str) -> None:
    s = status_mb()
    print(f"{step:<42} RSS {s['VmRSS']:6.1f} MB  anon {s['RssAnon']:6.1f}  peak {s['VmHWM']:6.1f}{malloc_mb()}",
          flush=True)


def child(path: str, seconds: float, checkpoint_every: float, n: int) -> None:
    report("start")
    import numpy as np  # noqa: F401

    from service import cli, config, protocol
    from service.checkpoint import Writer
    from service.engine import Engine
    import service.loop  # noqa: F401  (what bslam run imports: zenoh and the rest)

    import perf_scene as ps

    report("imports")
    cfg = config.load(env={})
    cfg = config.ServiceConfig.from_dict({**cfg.raw, "checkpoint": {**cfg.raw["checkpoint"], "path": path}})
    cfg, ck = cli._resume(cfg, True)
    report("checkpoint read")
    engine = Engine(cfg)
    engine.restore(ck)
    del ck
    report("engine restored (checkpoint dropped)")
    filt = engine.filt
    landmarks = {lid: filt.state.mean(key).copy() for lid, key in filt.landmarks.items()}
    scene = ps.Scene(filt, landmarks)  # the scene's means are its truth
    t0 = filt.t
    k0 = round(t0 * ps.IMU_HZ)
    writer = Writer(path + ".out", checkpoint_every, cfg.raw) if checkpoint_every > 0 else None
    ratio = int(ps.IMU_HZ / ps.FRAME_HZ)
    total = int(seconds * ps.IMU_HZ)
    marks = {int(ps.IMU_HZ * s) for s in (0.5, 1, 2, 4, 8)} | {total - 1}
    for i in range(total):
        t = t0 + (i + 1) / ps.IMU_HZ
        tt = (k0 + i + 1) / ps.IMU_HZ
        s = scene.circle.imu(tt)
        engine.ingest("imu", protocol.pack({"t": t, "wz": s.wz, "fx": s.fx, "fy": s.fy}))
        if (i + 1) % ratio == 0:
            ids = scene.next_ids()
            obs = [[lid, scene.bearing(lid, tt)] for lid in ids]
            engine.ingest("bearings", protocol.pack({"t": t, "pan": 0.0, "obs": obs}))
        if writer is not None and writer.maybe_write(t - t0, engine):
            writer._thread.join()
            report(f"checkpoint at {t - t0:5.2f} s (encode {writer.encode_ms:.0f} ms)")
        if i in marks:
            report(f"{(i + 1) / ps.IMU_HZ:5.2f} s of data, {engine.filt.counters['frames']} frames")
    print(f"landmarks {len(engine.filt.landmarks)}, state {engine.filt.state.n}, "
          f"frames {engine.filt.counters['frames']}, rolled back {engine.filt.counters['frames_rolled_back']}")
    with open("/proc/self/smaps_rollup") as f:
        print("smaps_rollup:", " ".join(line.split()[0] + line.split()[1] for line in f
                                          if line.split()[0] in ("Rss:", "Anonymous:", "AnonHugePages:")))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--landmarks", type=int, default=1000)
    ap.add_argument("--seconds", type=float, default=12.0, help="data seconds fed (as fast as it fuses)")
    ap.add_argument("--checkpoint-every", type=float, default=5.0, help="data seconds between checkpoints (0: none)")
    ap.add_argument("--child", metavar="CKPT", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        child(a.child, a.seconds, a.checkpoint_every, a.landmarks)
        return
    from service import checkpoint, config

    import perf_scene as ps

    cfg = config.load(env={})
    scene = ps.build(a.landmarks, 0, config=cfg.filter)
    with tempfile.TemporaryDirectory(prefix="bslam-mem-") as tmp:
        ck = os.path.join(tmp, "map.ckpt")
        checkpoint.write(ck, scene.filt, cfg.raw, {"bench": a.landmarks})
        del scene
        subprocess.run([sys.executable, __file__, "--child", ck, "--seconds", str(a.seconds),
                        "--checkpoint-every", str(a.checkpoint_every), "--landmarks", str(a.landmarks)],
                       check=True, cwd=ROOT)


if __name__ == "__main__":
    main()
