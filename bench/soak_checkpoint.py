"""Soak of the checkpoints: many SIGKILLs of a real ``bslam run`` at random moments, most of
them inside a write (the interval is tiny), each followed by ``bslam run --resume``.

    .venv/bin/python bench/soak_checkpoint.py --cycles 100
    .venv/bin/python bench/soak_checkpoint.py --cost     # size and time of a checkpoint vs the map

Prints the figures (cycles, corrupt files found: must be 0, checkpoints that failed to restore
their map: must be 0, data lost per kill) and exits non-zero if any check fails. Not collected by
pytest (it is outside tests/); the short CI version is tests/checkpoint/test_processes.py.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from tests.checkpoint.harness import Rig, kill_cycles  # noqa: E402


def cost() -> int:
    """Size and time of one checkpoint as the map grows (densemap, default configuration)."""
    import dataclasses

    import numpy as np

    from service import checkpoint, config
    from service.estimator.filter import EkfSlam
    from service.estimator.sequencer import Sequencer
    from service.samples import ImuSample
    from sim.scenario import load_scenario
    from sim.simulate import simulate

    run = simulate(dataclasses.replace(load_scenario("densemap"), duration_max=700.0), 3)
    cfg = config.load(env={})
    filt = EkfSlam(cfg.filter, cfg.make_initializer())
    seq = Sequencer(filt)
    marks = [25, 50, 75, 100, 120]
    with tempfile.TemporaryDirectory(prefix="bslam-cost-") as d:
        path = os.path.join(d, "c.ckpt")
        for e in run.events():
            seq.add_motion(e) if isinstance(e, ImuSample) else seq.add_measurement(e)
            if not marks or len(filt.landmarks) < marks[0]:
                continue
            marks.pop(0)
            enc, wr, rd = [], [], []
            for _ in range(5):
                t0 = time.perf_counter()
                body = checkpoint.encode_body(filt, cfg.raw)
                t1 = time.perf_counter()
                size = checkpoint.write_bytes(path, checkpoint.frame(body))
                t2 = time.perf_counter()
                checkpoint.read(path)
                enc.append(t1 - t0), wr.append(t2 - t1), rd.append(time.perf_counter() - t2)
            print(f"landmarks {len(filt.landmarks):4d}  n {filt.state.n:4d}  {size / 1000:7.0f} kB  "
                  f"encode {1e3 * np.median(enc):5.2f} ms  frame+write+fsync {1e3 * np.median(wr):5.2f} ms  "
                  f"read+validate {1e3 * np.median(rd):5.1f} ms", flush=True)
            if not marks:
                break
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=100)
    ap.add_argument("--interval", type=float, default=0.05, help="checkpoint.interval (s)")
    ap.add_argument("--speed", type=float, default=5.0, help="simulated seconds per wall second")
    ap.add_argument("--max-wait", type=float, default=0.6, help="kill within this many s of fusing (uniform)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the figures here too")
    ap.add_argument("--cost", action="store_true", help="measure a checkpoint's size and time instead")
    args = ap.parse_args()
    if args.cost:
        return cost()
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bslam-soak-") as tmp:
        rig = Rig(tmp, interval=args.interval, speed=args.speed, duration=max(600.0, 6.0 * args.cycles * args.speed))

        def log(i, c):
            print(f"cycle {i + 1:4d}: ckpt t={c.checkpoint_t} landmarks={c.landmarks} age={c.checkpoint_age_s:.3f}s "
                  f"data lost={c.data_lost_s:.3f}s{' (mid-write)' if c.mid_write else ''}", flush=True)

        try:
            kill_cycles(rig, args.cycles, random.Random(args.seed), max_wait=args.max_wait, log=log)
            rig.wait_for(rig.fusing_states, 60, "fused states")
            rc, last = rig.terminate()
        finally:
            rig.close()
        size = os.path.getsize(rig.path) if os.path.exists(rig.path) else 0
    killed = rig.cycles[:-1]
    figures = {
        "cycles": len(killed),
        "corrupt_files": len(rig.corrupt),
        "restore_failures": sum(1 for c in killed if not c.restored_ok),
        "killed_mid_write": sum(1 for c in killed if c.mid_write),
        "max_checkpoint_age_s": round(max(c.checkpoint_age_s for c in killed), 3),
        "max_data_lost_s": round(max(c.data_lost_s for c in killed), 3),
        "mean_data_lost_s": round(sum(c.data_lost_s for c in killed) / len(killed), 3),
        "data_lost_bound_s": round(rig.latency + rig.speed * (args.interval + 0.5), 3),
        "landmarks_first_last": [killed[0].landmarks, last.landmarks],
        "final_checkpoint_bytes": size,
        "clean_stop_rc": rc,
        "clean_stop_lost_s": None if last.last_state_t is None or last.checkpoint_t is None
        else round(max(0.0, last.last_state_t - last.checkpoint_t), 6),
        "interval_s": args.interval, "speed": args.speed, "wall_s": round(time.monotonic() - t0, 1),
    }
    print(json.dumps(figures, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(figures, fh, indent=2)
    ok = (figures["corrupt_files"] == 0 and figures["restore_failures"] == 0 and rc == 0
          and figures["max_data_lost_s"] <= figures["data_lost_bound_s"])
    if rig.corrupt:
        print("corrupt:", rig.corrupt[:5], file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
