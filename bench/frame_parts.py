"""Where a frame's time goes, part by part, without a profiler's overhead.

The kernel benchmark's two frames (bench/perf_kernels.py: 10 mapped bearings, and the same
frame plus the bearing that initializes a candidate) on the scene of N landmarks, each call on
the same restored state; the filter's parts are wrapped with a clock (nested parts are counted
in their parent too) and each part's median and minimum per frame are printed, in ms.

    .venv/bin/python bench/frame_parts.py [--landmarks 25] [--reps 300] [--max-sightings 16]

``--max-sightings``: the initializer's buffer (``DelayedParams.max_sightings``), which sets the
candidate's stored sightings when the frame initializes it (the benchmark's: 16, the default).
"""
from __future__ import annotations

import argparse
import collections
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
from service.estimator import filter as filter_mod  # noqa: E402
from service.estimator import state as state_mod  # noqa: E402
from service.estimator.initializers import delayed  # noqa: E402

#: (owner, method, label): the parts timed; indented labels are inside the one above.
PARTS = [
    (filter_mod.EkfSlam, "update", "frame"),
    (filter_mod.EkfSlam, "_save", "rollback point (initializer copy, counters)"),
    (filter_mod.EkfSlam, "bearing_row", "bearing rows"),
    (filter_mod.EkfSlam, "fuse", "fuse"),
    (state_mod.State, "columns", "  P[:, cols]"),
    (state_mod.State, "apply_correction", "  the correction (x; the downdate deferred)"),
    (delayed.DelayedInitializer, "process", "initializer"),
    (delayed.DelayedInitializer, "_pairs", "  pairs scored"),
    (delayed.DelayedInitializer, "_ray_solution", "  the rays' least-squares point"),
    (filter_mod.EkfSlam, "fuse_block", "  the rays' pose rows fused (fuse_block)"),
    (filter_mod.EkfSlam, "bearings_at", "  the rays' linearization (batched)"),
    (filter_mod.EkfSlam, "bearing_rows", "  stored bearing rows (pair fallback, batched)"),
    (state_mod.State, "augment", "  new landmark (augment)"),
    (state_mod.State, "remove_many", "  clones removed (with the deferred downdate)"),
    (state_mod.State, "check_health", "health check"),
    (state_mod.State, "_settle", "  the downdate (deferred, once per frame)"),
]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--landmarks", type=int, default=25)
    ap.add_argument("--reps", type=int, default=300)
    ap.add_argument("--max-sightings", type=int, default=None)
    a = ap.parse_args()
    scene = ps.build(a.landmarks, 0, initializer_params=None if a.max_sightings is None
                     else {"max_sightings": a.max_sightings})
    filt = scene.filt
    snap, init_frame, frame = pk.prepare_initializing_frame(scene)
    spent: collections.Counter = collections.Counter()

    def clocked(fn, label):
        def call(*args, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                spent[label] += time.perf_counter() - t0
        return call

    for owner, name, label in PARTS:
        setattr(owner, name, clocked(getattr(owner, name), label))
    clones = len(filt.initializer.candidates[pk.CANDIDATE_ID].stored)
    print(f"{a.landmarks} landmarks, state {filt.state.n}, the candidate's stored sightings {clones}, "
          f"{a.reps} calls each; ms per frame, median (minimum)")
    for which, fr in (("ordinary frame", frame), ("initializing frame", init_frame)):
        per: dict[str, list[float]] = collections.defaultdict(list)
        for _ in range(a.reps):
            filt.restore(snap)
            spent.clear()
            filt.update(fr)
            for label in (p[2] for p in PARTS):
                per[label].append(spent[label])
        print(which)
        for label in (p[2] for p in PARTS):
            v = np.array(per[label]) * 1e3
            if v.max() > 0:
                print(f"  {label:<46} {np.median(v):7.3f} ({v.min():.3f})")


if __name__ == "__main__":
    main()
