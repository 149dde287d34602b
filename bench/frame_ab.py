"""The kernel benchmark's two frames (10 mapped bearings; the same plus a landmark's
initialization) with the default filter against the same filter with overrides, round robin on
the same restored state, so a load on the machine falls on both alike.

    .venv/bin/python bench/frame_ab.py --sizes 25,200,1000 --reps 200 --filter second_order_bearings=False

Prints per size the medians (minima) in ms and the median of the per-round ratios A / B, where A
is the default and B the override.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import numpy as np  # noqa: E402

import perf_kernels as pk  # noqa: E402
import perf_scene as ps  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="25,200,1000")
    ap.add_argument("--reps", type=int, default=200)
    ap.add_argument("--filter", action="append", default=[], required=True, help="filter key=value (B)")
    args = ap.parse_args()
    over = {}
    for item in args.filter:
        k, _, v = item.partition("=")
        over[k] = ast.literal_eval(v)
    for n in (int(s) for s in args.sizes.split(",")):
        scene = ps.build(n, 0)
        filt = scene.filt
        snap, init_frame, frame = pk.prepare_initializing_frame(scene)
        a, b = filt.config, dataclasses.replace(filt.config, **over)
        t: dict[str, list[float]] = {k: [] for k in ("frame A", "frame B", "initializing A", "initializing B")}
        for _ in range(args.reps):
            for name, cfg, fr in (("frame A", a, frame), ("frame B", b, frame),
                                  ("initializing A", a, init_frame), ("initializing B", b, init_frame)):
                filt.restore(snap)
                filt.config = cfg
                t0 = time.perf_counter()
                filt.update(fr)
                t[name].append(time.perf_counter() - t0)
        filt.config = a
        v = {k: np.array(x) * 1e3 for k, x in t.items()}
        cells = ", ".join(f"{k} {np.median(x):.3f} ({x.min():.3f})" for k, x in v.items())
        print(f"{n} landmarks: {cells} ms; frame A / B {np.median(v['frame A'] / v['frame B']):.3f}, "
              f"initializing A / B {np.median(v['initializing A'] / v['initializing B']):.3f}; "
              f"initializing / frame (minima) A {v['initializing A'].min() / v['frame A'].min():.2f}, "
              f"B {v['initializing B'].min() / v['frame B'].min():.2f}")


if __name__ == "__main__":
    main()
