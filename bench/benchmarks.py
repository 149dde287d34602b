"""The benchmark suite: kernels against filterpy and the floors, the service through zenoh, its
latency and memory, and accuracy per unit of compute. ``make bench`` runs it and writes
docs/benchmarks.md, docs/benchmarks.json and docs/figures/bench_*.png.

    .venv/bin/python bench/benchmarks.py [--long-seconds 600] [--quick]

Every comparison is a ratio of figures measured in the same run; each figure is the median
(and the minimum) over repeated calls. One core, BLAS pinned to one thread.
"""
from __future__ import annotations

import argparse
import cProfile
import io
import json
import math
import os
import platform
import pstats
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import numpy as np  # noqa: E402

import perf_kernels as pk  # noqa: E402
import perf_service as sv  # noqa: E402

SIZES = (25, 50, 100, 200, 500, 1000)
SERVICE_SIZES = (100, 200, 500, 1000)


def progress_bar(total: int, desc: str, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, leave=False, file=sys.stderr)


#: The parts of a results file, by the --skip name that leaves them out.
PARTS = {"kernels": ("kernels", "profile"), "service": ("service", "latency"), "long": ("long_run",),
         "accuracy": ("accuracy_seeds", "accuracy", "accuracy_summary")}


def revision() -> str:
    from service.buildinfo import git_revision

    return git_revision()


def machine() -> dict:
    import scipy

    try:
        model = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        model = platform.processor()
    return {"cpu": model, "cores": os.cpu_count(), "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
            "loadavg_start": [round(v, 2) for v in os.getloadavg()]}


# --- 1, 2: kernels and floors --------------------------------------------------------------
def reps_for(n: int, base: int) -> int:
    return max(3, base if n <= 200 else base // 2 if n <= 500 else base // 3)


def run_kernels(sizes, base_reps: int, fp_reps: int, show: bool) -> tuple[list, dict]:
    rows = []
    profile = {}
    bar = progress_bar(len(sizes), "kernels", show)
    for n in sizes:
        reps = reps_for(n, base_reps)
        r = pk.filter_kernels(n, reps)
        fp = pk.filterpy_kernels(r, max(2, fp_reps if n <= 200 else max(2, fp_reps // 2)))
        if n == sizes[-1]:
            profile = profile_frames(r)
        for k in ("scene", "snap", "frame_obj", "init_frame_obj"):
            r.pop(k)
        r["filterpy_step"] = fp["step"]
        # filterpy takes seconds a call at large sizes: its ratio is of medians, not per round.
        r["ratios"]["filterpy_over_step"] = fp["step"]["median_ms"] / r["step"]["median_ms"]
        rows.append(r)
        if bar:
            bar.update()
    if bar:
        bar.close()
    return rows, profile


def profile_frames(r: dict, top: int = 10, calls: int = 5) -> dict:
    """Where a frame's time goes at the largest size (cProfile over ``calls`` calls on the same
    restored state, own time per function and call)."""
    scene, snap = r["scene"], r["snap"]
    filt = scene.filt
    out = {}
    for name, fr in (("frame", r["frame_obj"]), ("frame_initializing", r["init_frame_obj"])):
        prof = cProfile.Profile()
        for _ in range(calls):
            filt.restore(snap)
            prof.enable()
            filt.update(fr)
            prof.disable()
        s = io.StringIO()
        st = pstats.Stats(prof, stream=s)
        total = sum(v[2] for v in st.stats.values()) / calls
        rows = sorted(((v[2], v[3], k) for k, v in st.stats.items()), reverse=True)[:top]
        out[name] = {"total_ms": total * 1e3, "calls": calls, "top": [
            {"function": f"{Path(k[0]).name}:{k[1]}({k[2]})", "own_ms": round(t * 1e3 / calls, 3),
             "cum_ms": round(c * 1e3 / calls, 3)} for t, c, k in rows]}
    filt.restore(snap)
    return out


# --- 6: accuracy per unit of compute -----------------------------------------------------------
def run_accuracy(scenarios, seeds, show: bool, names=None) -> list:
    from service.estimator.initializers import NAMES
    from sim.evaluation.runner import metrics, run_filter
    from sim.simulate import simulate

    names = names or NAMES
    rows = []
    bar = progress_bar(len(scenarios) * len(seeds) * len(names), "accuracy", show)
    for sc in scenarios:
        for seed in seeds:
            run = simulate(sc, seed)
            for name in names:
                c0 = time.process_time()
                tr = run_filter(run, name)
                cpu = time.process_time() - c0
                m = metrics(run, tr)
                rows.append({"scenario": sc, "seed": seed, "initializer": name, "cpu_s": cpu,
                             "sim_s": run.duration, "pos_rmse_m": m.pos_rmse, "landmark_rmse_m": m.landmark_rmse,
                             "landmarks": m.landmarks_initialized})
                if bar:
                    bar.update()
    if bar:
        bar.close()
    return rows


def summarize_accuracy(rows) -> list:
    out = []
    for sc in sorted({r["scenario"] for r in rows}):
        for name in dict.fromkeys(r["initializer"] for r in rows):
            sel = [r for r in rows if r["scenario"] == sc and r["initializer"] == name]
            out.append({"scenario": sc, "initializer": name, "runs": len(sel),
                        "cpu_s": float(np.median([r["cpu_s"] for r in sel])),
                        "cpu_per_sim_s": float(np.median([r["cpu_s"] / r["sim_s"] for r in sel])),
                        "pos_rmse_m": float(np.median([r["pos_rmse_m"] for r in sel])),
                        "landmark_rmse_m": float(np.median([r["landmark_rmse_m"] for r in sel]))})
    return out


# --- report -------------------------------------------------------------------------------------
def fmt(v, digits=3):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def figures(res: dict, out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    made = []
    k = res.get("kernels") or []
    if k:
        n = [r["landmarks"] for r in k]
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for key, label in (("frame", "frame of 10 bearings"), ("frame_initializing", "frame that initializes"),
                           ("copy", "floor: one copy of P"), ("rank10", "floor: rank-10 numpy update"),
                           ("filterpy_step", "filterpy EKF predict + update"), ("predict", "IMU predict")):
            ax.loglog(n, [r[key]["median_ms"] for r in k], "o-", label=label)
        ax.set_xlabel("landmarks")
        ax.set_ylabel("ms (median)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title("Kernels, one core")
        p = out / "bench_kernels.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(p.name)
    s = res.get("service") or []
    if s:
        fig, axes = plt.subplots(1, 3, figsize=(12, 3.8))
        n = [r["landmarks"] for r in s]
        axes[0].plot(n, [100 * r["cpu_share"] for r in s], "o-")
        axes[0].set_ylabel("service CPU share (% of one core)")
        axes[1].semilogy(n, [max(100 * (r["miss_rate"] or 0), 1e-3) for r in s], "o-")
        axes[1].axhline(0.1, color="r", ls="--", label="0.1% target")
        axes[1].set_ylabel("deadline misses (% of ticks)")
        axes[1].legend(fontsize=8)
        axes[2].plot(n, [r["rss_mb"]["max"] for r in s], "o-")
        axes[2].axhline(200, color="r", ls="--", label="200 MB target")
        axes[2].set_ylabel("resident memory (MB)")
        axes[2].legend(fontsize=8)
        for a in axes:
            a.set_xlabel("landmarks")
            a.grid(True, alpha=0.3)
        fig.tight_layout()
        p = out / "bench_service.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(p.name)
    lr = res.get("long_run")
    if lr:
        fig, ax = plt.subplots(figsize=(7, 3.5))
        t, v = zip(*lr["rss_series"])
        ax.plot(np.array(t) / 60.0, v)
        ax.set_xlabel("minutes")
        ax.set_ylabel("resident memory (MB)")
        ax.set_title(f"Service at {lr['landmarks']} landmarks, {lr['window_s'] / 60:.1f} min")
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        p = out / "bench_rss_long.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(p.name)
    acc = res.get("accuracy_summary") or []
    if acc:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for ax, key, label in ((axes[0], "pos_rmse_m", "vehicle position RMSE (m)"),
                               (axes[1], "landmark_rmse_m", "final landmark RMSE (m)")):
            for sc, marker in zip(sorted({r["scenario"] for r in acc}), "os^v"):
                for r in (r for r in acc if r["scenario"] == sc):
                    ax.loglog(r["cpu_per_sim_s"], r[key], marker, label=f"{sc}: {r['initializer']}")
            ax.set_xlabel("CPU s per simulated s")
            ax.set_ylabel(label)
            ax.grid(True, which="both", alpha=0.3)
        axes[1].legend(fontsize=7)
        fig.tight_layout()
        p = out / "bench_accuracy.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(p.name)
    return made


def targets(res: dict) -> list[tuple[str, str, bool | None]]:
    """Each target of issue 9, the figure that decides it, and whether it is met."""
    out = []
    k = {r["landmarks"]: r for r in res.get("kernels") or []}
    for n in (500, 1000):
        if n in k:
            v, vm = k[n]["ratios"]["frame_over_rank10"], k[n]["ratios"].get("frame_over_rank10_min")
            out.append((f"frame of 10 bearings within 1.5x the rank-10 floor at {n}",
                        f"{v:.2f}x (minima: {fmt(vm)}x)", v <= 1.5))
    if k:
        worst = max(k.values(), key=lambda r: r["ratios"]["initializing_over_frame"])
        v = worst["ratios"]["initializing_over_frame"]
        per = ", ".join(f"{r['landmarks']}: {r['ratios']['initializing_over_frame']:.2f}" for r in k.values())
        out.append(("initializing frame within 2x an ordinary frame at every size",
                    f"worst {v:.2f}x at {worst['landmarks']} ({per})", v <= 2.0))
    for n, want in ((500, 50), (1000, 100)):
        if n in k:
            v = k[n]["ratios"]["filterpy_over_step"]
            out.append((f"at least {want}x filterpy per frame at {n}", f"{v:.0f}x", v >= want))
    s = {r["landmarks"]: r for r in res.get("service") or []}
    lr = res.get("long_run")
    if lr:
        out.append((f"zero deadline misses at {lr['landmarks']} landmarks over the long run ({lr['window_s'] / 60:.1f} min)",
                    f"{lr['deadline_misses']} of {lr['ticks']} ({causes(lr)}; an empty loop beside it: {null_loop(lr)})",
                    lr["deadline_misses"] == 0))
        if "host" in (lr.get("miss_causes") or {}):  # attributed runs only
            own = lr["deadline_misses"] - lr["miss_causes"]["host"]
            out.append(("the same, but for the misses of the host (a virtual CPU away: nothing a program can remove)",
                        f"{own} of {lr['ticks']}", own == 0))
    if 1000 in s:
        v = s[1000]["miss_rate"]
        out.append(("under 0.1% deadline misses at 1000", "-" if v is None else f"{100 * v:.3f}%", v is not None and v < 1e-3))
    lat = res.get("latency")
    if lat:
        v = lat["latency_ms"]["p99"]
        out.append((f"latency p99 under 5 ms at {lat['landmarks']} landmarks", f"{fmt(v)} ms", v is not None and v < 5.0))
    if s:
        worst = max(s.values(), key=lambda r: r["state_interval_ms"]["over_20ms"])
        v = worst["state_interval_ms"]
        out.append(("no state publication delayed past two loop periods (an interval > 20 ms between received states)",
                    f"worst: {v['over_20ms']} of {v['count']} intervals at {worst['landmarks']} (max {fmt(v['max'])} ms)",
                    v["over_20ms"] == 0))
    if 1000 in s:
        v = s[1000]["rss_mb"]["max"]
        out.append(("resident memory under 200 MB at 1000", f"{v:.0f} MB", v < 200))
    return out


def causes(r: dict, key: str = "miss_causes") -> str:
    c = {k: v for k, v in (r.get(key) or {}).items() if v}
    text = ", ".join(f"{k} {v}" for k, v in c.items()) or "-"
    if c and r.get("vcpu_away_in_misses_ms") is not None:
        text += f"; a virtual CPU away {fmt(r['vcpu_away_in_misses_ms'])} ms of them"
    return text


def null_loop(r: dict) -> str:
    z = r.get("null_loop") or {}
    if "deadline_misses" not in z:
        return "-"
    text = f"{z['deadline_misses']} misses of {z['ticks']} ticks, {fmt(z['max_late_ms'])} ms late at most"
    if z.get("by_cause"):  # runs before the empty loop attributed its misses have none
        text += f" ({causes(z, 'by_cause')})"
    return text


def markdown(res: dict, made: list[str], cmd: str) -> str:
    m = res["machine"]
    L = ["# Benchmarks", "",
         f"Generated by `{cmd}` (`make bench`); raw figures in [benchmarks.json](benchmarks.json). "
         f"Machine: {m['cpu']}, {m['cores']} cores shared with other jobs (load average {m['loadavg_start']} at the "
         f"start, {m.get('loadavg_end')} at the end), Python {m['python']}, numpy {m['numpy']}, scipy {m['scipy']}, "
         f"OPENBLAS_NUM_THREADS={m['OPENBLAS_NUM_THREADS']}. Each figure is the median (and minimum) over repeated calls on "
         "the same restored state; the kernels and the floors are timed round-robin (one call of each per round) and "
         "each ratio is the median of the per-round ratios, so a load on the shared machine falls on both sides alike.", ""]
    prov = res.get("provenance") or {}
    if len({(v["command"], v["revision"]) for v in prov.values()}) > 1:  # parts from different runs
        L += ["Parts measured by different runs (`--merge`):", ""]
        L += [f"- {part}: `{v['command']}` at {v['revision'][:12]}, load average {v['loadavg'][0]} -> {v['loadavg'][1]}"
              for part, v in prov.items()]
        L.append("")
    L += ["## Targets (issue 9)", "", "| target | measured | met |", "|---|---|---|"]
    for name, v, ok in targets(res):
        L.append(f"| {name} | {v} | {'yes' if ok else 'no' if ok is not None else '-'} |")
    L.append("")
    k = res.get("kernels") or []
    if k:
        L += ["## 1-2. Kernels, filterpy and the floors", "",
              "The scene (bench/perf_scene.py): a vehicle on a circle, landmarks appended through the filter's own "
              "exact `State.augment` from the current pose while its covariance is grown by a drift, 10 mapped "
              "bearings fused per frame: a dense, consistent covariance built by running the filter. Storage is "
              f"reserved for {pk.ps.MAX_LANDMARKS} landmarks at every size. *frame*: `EkfSlam.update` of 10 mapped "
              "bearings (including the transaction that makes it all-or-nothing); *initializing*: the same frame plus "
              "the bearing that initializes a candidate holding the given number of pose clones; *step*: one IMU "
              "predict then the frame, as filterpy is timed; filterpy's `ExtendedKalmanFilter` gets the same vehicle and "
              "bearing models written as its user writes them (dense F, Q, H). Medians in ms (minimum in brackets).", "",
              "| landmarks | state | IMU predict | frame of 10 | initializing (clones; max) | copy of P | rank-10 numpy | "
              "frame / rank-10 (minima) | frame / copy | init / frame (minima) | filterpy step | filterpy / step |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in k:
            q = r["ratios"]
            L.append(
                f"| {r['landmarks']} | {r['state_dim']} | {fmt(r['predict']['median_ms'] * 1e3)} us | "
                f"{fmt(r['frame']['median_ms'])} ({fmt(r['frame']['min_ms'])}) | "
                f"{fmt(r['frame_initializing']['median_ms'])} ({r['clones_of_candidate']}; {fmt(r['frame_initializing']['max_ms'])}) | "
                f"{fmt(r['copy']['median_ms'])} | {fmt(r['rank10']['median_ms'])} | {q['frame_over_rank10']:.2f} "
                f"({q['frame_over_rank10_min']:.2f}) | {q['frame_over_copy']:.2f} | {q['initializing_over_frame']:.2f} "
                f"({q['initializing_over_frame_min']:.2f}) | {fmt(r['filterpy_step']['median_ms'])} | "
                f"{q['filterpy_over_step']:.0f}x |")
        eq = res.get("equivalence")
        if eq:
            L += ["", f"Same posterior as filterpy (textbook Jacobians, every bearing fused, {eq['landmarks']} landmarks, "
                  f"{eq['steps']} IMU samples and {eq['steps'] // 2} frames from the same state): largest difference "
                  f"{eq['max_abs_dx']:.1e} in the mean and {eq['max_abs_dP']:.1e} in the covariance (whose largest entry is "
                  f"{eq['max_abs_P']:.3g} and which moved by up to {eq['max_abs_P_change']:.3g}); "
                  "tests/bench/test_bench_smoke.py checks it."]
        if "bench_kernels.png" in made:
            L += ["", "![kernels](figures/bench_kernels.png)"]
        L.append("")
    prof = res.get("profile")
    if prof:
        L += [f"### Where a frame's time goes at {k[-1]['landmarks']} landmarks (cProfile, own time)", ""]
        for name, p in prof.items():
            L += [f"{name}: {p['total_ms']:.1f} ms a call under the profiler (mean of {p['calls']} calls)", "",
                  "| function | own ms | cumulative ms |", "|---|---|---|"]
            L += [f"| `{t['function']}` | {t['own_ms']} | {t['cum_ms']} |" for t in p["top"]]
            L.append("")
    s = res.get("service") or []
    if s:
        L += ["## 3-5. The service through zenoh", "",
              "`bslam run` resumed from a checkpoint of the scene, fed from this process at 200 Hz IMU and 20 Hz frames of "
              f"10 mapped bearings, in real time; {s[0]['window_s']:.0f} s measured after a warm-up. Deadline misses are the "
              "loop's own count (a tick started more than one period late); the state interval is the time between "
              "states as received by the subscriber (tick jitter plus transport).", "",
              "| landmarks | ticks | deadline misses | by cause | an empty loop beside it | max tick ms | CPU share | RSS MB (max) | tick jitter: state interval p50 / p99 / max ms | intervals > 20 ms |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for r in s:
            si = r["state_interval_ms"]
            L.append(f"| {r['landmarks']} | {r['ticks']} | {r['deadline_misses']} ({fmt(100 * (r['miss_rate'] or 0))}%) | "
                     f"{causes(r)} | {null_loop(r)} | "
                     f"{fmt(r['max_tick_ms'])} | {100 * r['cpu_share']:.1f}% | {r['rss_mb']['max']:.0f} | "
                     f"{fmt(si['median'])} / {fmt(si['p99'])} / {fmt(si['max'])} | {si['over_20ms']} of {si['count']} |")
        L += ["", "By cause (service/misses.py): `host` a virtual CPU was away for half the delay, over the "
              "previous step and the wait (the guest's CPU accounting covers less than the wall time: the host ran "
              "something else or paused the machine; the total is given beside), `step` the loop's own step ran "
              "past the tick, `gc` a garbage collection, `other_threads` the process's other threads ran while the "
              "loop waited (the fusion worker holding the GIL, or the loop's core taken), `scheduler` the process "
              "hardly ran and the guest's CPUs went to other processes. "
              "Runs measured before the `host` cause existed count those as "
              "`scheduler`. The empty loop "
              "(bench/null_loop.py) ticks at 100 Hz beside the service over the same window, doing nothing, and "
              "counts its misses by the same rule: what this computer alone costs any loop. Service runs with "
              f"`loop.realtime_priority={res.get('realtime_priority', 0)}` (the empty loop with the same priority)."]
        ok = [r["landmarks"] for r in s if r["miss_rate"] is not None and r["miss_rate"] < 1e-3]
        L += ["", f"Largest map tested at which the loop kept 100 Hz with under 0.1% deadline misses: "
              f"{max(ok) if ok else 'none of those tested'} (sizes tested: {', '.join(str(r['landmarks']) for r in s)})."]
        if "bench_service.png" in made:
            L += ["", "![service](figures/bench_service.png)"]
        L.append("")
    lat = res.get("latency")
    if lat:
        q = lat["latency_ms"]
        L += [f"### Latency at {lat['landmarks']} landmarks, 1x real time", "",
              f"From an IMU sample's publication to the first state received (in this process) whose time includes it, "
              f"{q['count']} samples: p50 {fmt(q['p50'])} ms, p99 {fmt(q['p99'])} ms, p99.9 {fmt(q['p99.9'])} ms, max {fmt(q['max'])} ms. "
              "The loop wakes on each input and publishes a state for every IMU sample as it arrives "
              "(`loop.state_on_motion`), predicted from the last fused anchor (fusion runs on its own thread, "
              "`loop.fusion_thread`); the latency is the wake-up, the output prediction and the transport. "
              "Bearing frames are fused at the delayed horizon "
              "(`loop.latency`, 0.15 s by default) by design, so that late frames can still be fused at their own time.", ""]
    lr = res.get("long_run")
    if lr:
        rs = lr["rss_mb"]
        L += [f"### Memory over a long run ({lr['window_s'] / 60:.1f} min at {lr['landmarks']} landmarks)", "",
              f"RSS {rs['first']:.1f} MB at the start of the window, {rs['last']:.1f} MB at its end, {rs['max']:.1f} MB at most; "
              f"{lr['ticks']} ticks, {lr['deadline_misses']} deadline misses ({causes(lr)}; an empty loop beside it: "
              f"{null_loop(lr)}), max tick {fmt(lr['max_tick_ms'])} ms, CPU share "
              f"{100 * lr['cpu_share']:.1f}%. `--long-seconds` sets its length (the issue's figure is 10 minutes: "
              "`bench/benchmarks.py --long-seconds 600`).", ""]
        if "bench_rss_long.png" in made:
            L += ["![rss](figures/bench_rss_long.png)", ""]
    acc = res.get("accuracy_summary") or []
    if acc:
        L += ["## 6. Accuracy per unit of compute", "",
              f"Each initializer on the same simulated runs (seeds {res['accuracy_seeds']}), medians; CPU time of the whole "
              "filter run (process time), per simulated second. A small run count: docs/results.md has the Monte Carlo evaluation.", "",
              "| scenario | initializer | runs | CPU s per sim s | vehicle position RMSE m | landmark RMSE m |", "|---|---|---|---|---|---|"]
        for r in acc:
            L.append(f"| {r['scenario']} | {r['initializer']} | {r['runs']} | {r['cpu_per_sim_s']:.4f} | "
                     f"{fmt(r['pos_rmse_m'])} | {fmt(r['landmark_rmse_m'])} |")
        if "bench_accuracy.png" in made:
            L += ["", "![accuracy](figures/bench_accuracy.png)"]
        L.append("")
    if res.get("notes"):
        L += ["## Notes", "", res["notes"], ""]
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default=",".join(map(str, SIZES)))
    ap.add_argument("--reps", type=int, default=30, help="calls per kernel at small sizes (fewer at large ones)")
    ap.add_argument("--filterpy-reps", type=int, default=5)
    ap.add_argument("--service-sizes", default=",".join(map(str, SERVICE_SIZES)))
    ap.add_argument("--service-seconds", type=float, default=30.0, help="measured window per service run")
    ap.add_argument("--latency-landmarks", type=int, default=100)
    ap.add_argument("--long-landmarks", type=int, default=200)
    ap.add_argument("--long-seconds", type=float, default=120.0, help="the long run (0: skip); the issue asks 600")
    ap.add_argument("--accuracy-seeds", default="0,1,2")
    ap.add_argument("--accuracy-scenarios", default="webmap,densemap")
    ap.add_argument("--accuracy-initializers", default="", help="comma-separated (default: every one)")
    ap.add_argument("--realtime-priority", type=int, default=0,
                    help="loop.realtime_priority of the service runs (SCHED_FIFO; 0: the normal scheduler)")
    ap.add_argument("--skip", default="", help="parts to skip: kernels,service,long,accuracy")
    ap.add_argument("--md", default=str(ROOT / "docs" / "benchmarks.md"))
    ap.add_argument("--json", default=str(ROOT / "docs" / "benchmarks.json"))
    ap.add_argument("--figures", help="directory of the PNG plots (default: figures/ beside --md, as the report links them)")
    ap.add_argument("--notes", default=str(ROOT / "bench" / "benchmarks-notes.md"),
                    help="hand-written analysis appended to the report (if the file exists)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--render", metavar="JSON", help="only render the report (markdown, figures) from a results file")
    ap.add_argument("--quick", action="store_true", help="smoke sizes (the test suite's run)")
    ap.add_argument("--merge", metavar="JSON", help="keep the parts of this results file that this run skips "
                    "(each part records the command, revision and load it was measured with)")
    args = ap.parse_args(argv)
    if args.figures is None:
        args.figures = str(Path(args.md).parent / "figures")
    if args.quick:
        args.sizes, args.reps, args.filterpy_reps = "10,20", 3, 2
        args.service_sizes, args.service_seconds, args.latency_landmarks = "20", 2.0, 20
        args.long_seconds, args.accuracy_seeds, args.accuracy_scenarios = 0.0, "0", "webmap"
        args.accuracy_initializers = args.accuracy_initializers or "constrained"
    if args.render:
        res = json.loads(Path(args.render).read_text())
        notes = Path(args.notes)
        if notes.exists():
            res["notes"] = notes.read_text().strip()
        made = figures(res, Path(args.figures))
        Path(args.md).write_text(markdown(res, made, res["command"]) + "\n")
        print(f"rendered {args.md} from {args.render}")
        return 0
    show = not args.no_progress
    skip = set(filter(None, args.skip.split(",")))
    if args.long_seconds <= 0:
        skip.add("long")
    sizes = [int(v) for v in args.sizes.split(",")]
    command = " ".join(["bench/benchmarks.py", *(argv if argv is not None else sys.argv[1:])])
    res: dict = {"machine": machine(), "command": command, "realtime_priority": args.realtime_priority}
    measured_at = revision()  # at the start: the code measured, whatever is checked out meanwhile
    if args.merge:
        old = json.loads(Path(args.merge).read_text())
        for part, keys in PARTS.items():
            if part in skip:
                for k in keys:
                    if k in old:
                        res[k] = old[k]
                if part in old.get("provenance", {}):
                    res.setdefault("provenance", {})[part] = old["provenance"][part]
    t_start = time.perf_counter()
    settings = (f"loop.realtime_priority={args.realtime_priority}",)
    res["equivalence"] = pk.equivalence()
    if "kernels" not in skip:
        res["kernels"], res["profile"] = run_kernels(sizes, args.reps, args.filterpy_reps, show)
    if "service" not in skip:
        ssz = [int(v) for v in args.service_sizes.split(",")]
        bar = progress_bar(len(ssz), "service", show)
        res["service"] = []
        for n in ssz:
            r = sv.run_service(n, args.service_seconds, settings=settings)
            r.pop("rss_series")
            res["service"].append(r)
            if bar:
                bar.update()
        if bar:
            bar.close()
        lat = next((r for r in res["service"] if r["landmarks"] == args.latency_landmarks), None)
        if lat is None:
            lat = sv.run_service(args.latency_landmarks, args.service_seconds, settings=settings)
            lat.pop("rss_series")
        res["latency"] = {"landmarks": lat["landmarks"], "latency_ms": lat["latency_ms"]}
    if "long" not in skip:
        bar = progress_bar(int(args.long_seconds), "long run", show)
        res["long_run"] = sv.run_service(args.long_landmarks, args.long_seconds, rss_every=1.0,
                                         progress=(bar.update if bar else None), settings=settings)
        if bar:
            bar.close()
    if "accuracy" not in skip:
        seeds = [int(v) for v in args.accuracy_seeds.split(",")]
        res["accuracy_seeds"] = seeds
        names = tuple(filter(None, args.accuracy_initializers.split(","))) or None
        res["accuracy"] = run_accuracy(args.accuracy_scenarios.split(","), seeds, show, names)
        res["accuracy_summary"] = summarize_accuracy(res["accuracy"])
    res["machine"]["loadavg_end"] = [round(v, 2) for v in os.getloadavg()]
    res["wall_s"] = round(time.perf_counter() - t_start, 1)
    for part in PARTS:
        if part not in skip:
            res.setdefault("provenance", {})[part] = {
                "command": command, "revision": measured_at, "loadavg": [res["machine"]["loadavg_start"],
                                                                        res["machine"]["loadavg_end"]]}
    notes = Path(args.notes)
    if notes.exists():
        res["notes"] = notes.read_text().strip()
    made = figures(res, Path(args.figures))
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(res, indent=1, default=float) + "\n")
    Path(args.md).write_text(markdown(res, made, res["command"]) + "\n")
    print(f"wrote {args.md}, {args.json} and {len(made)} figures in {res['wall_s']} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
