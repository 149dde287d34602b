"""The Markdown table, the JSON file and the PNG plots of a Monte Carlo evaluation."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

ROWS = [
    # key, label, format
    ("init_err_median", "landmark error at initialization, median (m)", "{:.2f}"),
    ("init_err_mean", "landmark error at initialization, mean (m)", "{:.2f}"),
    ("init_err_pair_median", "  from the selected pair alone, median (m)", "{:.2f}"),
    ("landmark_rmse", "final landmark RMSE (m)", "{:.2f}"),
    ("pos_rmse", "vehicle position RMSE (m)", "{:.2f}"),
    ("ratio_pos_rmse", "  ratio to the batch optimum", "{:.2f}"),
    ("ratio_landmark_rmse", "landmark RMSE ratio to the batch optimum", "{:.2f}"),
    ("heading_rmse_deg", "vehicle heading RMSE (deg)", "{:.2f}"),
    ("final_pos_err", "final position error (m)", "{:.2f}"),
    ("anees_pose.mean", "vehicle pose ANEES (3 dof), time average", "{:.2f}"),
    ("anees_pose.fraction_in_band", "  fraction of time inside the 95% band", "{:.0%}"),
    ("anees_pose.first_above_t", "  first time above the band (s)", "{:.0f}"),
    ("anees_pos.mean", "vehicle position ANEES (2 dof), time average", "{:.2f}"),
    ("landmarks_initialized", "landmarks initialized per run", "{:.1f}"),
    ("time_to_init", "mean time to initialize (s)", "{:.2f}"),
    ("sightings_to_init", "mean sightings to initialize", "{:.1f}"),
    ("outliers", "outliers per run (final error > 3 sigma)", "{:.2f}"),
    ("outlier_fraction", "  as a fraction of initialized", "{:.1%}"),
    ("rejected", "bearings rejected by the gate per run", "{:.1f}"),
    ("mean_nis", "mean NIS of landmark bearings (expect 1)", "{:.2f}"),
    ("runtime_s", "filter run time per run (s)", "{:.2f}"),
]


def _get(row: dict, key: str):
    v = row
    for part in key.split("."):
        v = None if v is None else v.get(part)
    return v


def _fmt(v, fmt) -> str:
    if v is None:
        return "never"
    if isinstance(v, float) and not math.isfinite(v):
        return "-"
    return fmt.format(v)


def markdown_table(scenario: str, data: dict, names: list[str], label: str) -> str:
    lines = [f"### {scenario}, {label} ({len(data['seeds'])} runs)", ""]
    lines.append("| metric | " + " | ".join(n.split("@")[0] for n in names) + " |")
    lines.append("|---|" + "---|" * len(names))
    for key, label, fmt in ROWS:
        vals = [_get(data["filters"][n], key) for n in names]
        if all(v is None for v in vals) and key.startswith("ratio"):
            continue
        lines.append(f"| {label} | " + " | ".join(_fmt(v, fmt) for v in vals) + " |")
    band = data["filters"][names[0]]["anees_pose"]["band"]
    lines.append("")
    lines.append(f"95% band of the pose ANEES for {len(data['seeds'])} runs: [{band[0]:.3f}, {band[1]:.3f}].")
    b = data["batch"]
    if b:
        lines.append(
            f"Batch optimum on the same runs: position RMSE {b['pos_rmse']:.2f} m, heading RMSE "
            f"{b['heading_rmse_deg']:.2f} deg, landmark error median {b['landmark_median']:.2f} m, RMSE "
            f"{b['landmark_rmse']:.2f} m over every landmark it could place (a few seen at tiny "
            f"parallax are poor; the ratios above use the landmarks both estimated) "
            f"({b['converged']}/{len(data['seeds'])} converged, {b['runtime_s']:.1f} s per run)."
        )
    return "\n".join(lines) + "\n"


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items() if k not in ("t", "series", "runs")}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(report: dict, path: Path, meta: dict) -> None:
    path.write_text(json.dumps({"meta": meta, "scenarios": _jsonable(report)}, indent=1) + "\n")


# --- plots -------------------------------------------------------------------------------------


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _ellipse(ax, mean, cov, k=3.0, **kw):
    w, V = np.linalg.eigh(np.asarray(cov))
    a = np.linspace(0, 2 * math.pi, 40)
    pts = (V @ (k * np.sqrt(np.maximum(w, 0))[:, None] * np.vstack([np.cos(a), np.sin(a)]))).T + mean
    ax.plot(pts[:, 0], pts[:, 1], **kw)


def plot_scenario(scenario: str, data: dict, run_truth, out_dir: Path) -> list[Path]:
    """Trajectory and map, errors with 3-sigma bounds (first seed), ANEES, error vs parallax."""
    plt = _plt()
    variants = list(data["filters"])
    names = [n for n in variants if "@" not in n] or variants  # the maps and errors of the FEJ filters
    runs = data["runs"]
    files = []

    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4.4), squeeze=False)
    for ax, name in zip(axes[0], names):
        m = runs[name][0]
        ax.plot(run_truth.frame_truth[:, 3], run_truth.frame_truth[:, 4], "k-", lw=0.8, label="truth")
        lm = np.array(list(run_truth.landmarks.values()))
        ax.plot(lm[:, 0], lm[:, 1], "k+", ms=5, label="true landmarks")
        est = m.est_xy if hasattr(m, "est_xy") else None
        if est is not None:
            ax.plot(est[:, 0], est[:, 1], "b-", lw=0.8, label="estimate")
        for lid, (mean, cov) in m.landmarks.items():
            ax.plot(mean[0], mean[1], "r.", ms=3)
            _ellipse(ax, np.array(mean), np.array(cov), color="r", lw=0.5)
        ax.set_title(f"{name} (seed {data['seeds'][0]})")
        ax.set_aspect("equal")
        # Diverged landmarks far away would shrink the map to a dot: frame the truth.
        xy = np.vstack([run_truth.frame_truth[:, 3:5], lm])
        lo, hi = xy.min(axis=0) - 20, xy.max(axis=0) + 20
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_xlabel("x (m)")
    axes[0][0].set_ylabel("y (m)")
    axes[0][0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    files.append(out_dir / f"{scenario}_map.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(3, len(names), figsize=(4.2 * len(names), 7), sharex=True, squeeze=False)
    for j, name in enumerate(names):
        m = runs[name][0]
        errs = [(m.err[:, 3], m.sigma[:, 1], "x error (m)"), (m.err[:, 4], m.sigma[:, 2], "y error (m)"),
                (np.degrees(m.err[:, 0]), np.degrees(m.sigma[:, 0]), "heading error (deg)")]
        for i, (e, s, label) in enumerate(errs):
            ax = axes[i][j]
            ax.plot(m.t, e, "b-", lw=0.7)
            ax.plot(m.t, 3 * s, "r--", lw=0.7)
            ax.plot(m.t, -3 * s, "r--", lw=0.7)
            if j == 0:
                ax.set_ylabel(label)
        axes[0][j].set_title(name)
        axes[-1][j].set_xlabel("t (s)")
    fig.tight_layout()
    files.append(out_dir / f"{scenario}_errors.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name in variants:
        c = data["filters"][name]["anees_pose"]
        base = name.split("@")[0]
        color = f"C{names.index(base)}" if base in names else None
        ax.semilogy(c["t"], c["series"], "--" if "@" in name else "-", color=color, lw=0.9, label=name)
    lo, hi = data["filters"][names[0]]["anees_pose"]["band"]
    ax.axhspan(lo, hi, color="g", alpha=0.2, label="95% band")
    ax.axhline(3.0, color="g", lw=0.6)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("pose ANEES (3 dof)")
    ax.set_title(f"{scenario}: consistency over {len(data['seeds'])} runs")
    ax.legend(fontsize=8)
    fig.tight_layout()
    files.append(out_dir / f"{scenario}_anees.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in names:
        par = np.concatenate([r.init_parallax for r in runs[name]])
        err = np.concatenate([r.init_err_pair for r in runs[name]])
        ok = np.isfinite(par)
        if ok.any():
            ax.loglog(np.degrees(par[ok]), err[ok], ".", ms=3, alpha=0.5, label=name)
    ax.set_xlabel("parallax of the pair used (deg)")
    ax.set_ylabel("landmark error from the pair (m)")
    ax.set_title(f"{scenario}: error at initialization vs parallax")
    ax.legend(fontsize=8)
    fig.tight_layout()
    files.append(out_dir / f"{scenario}_init_parallax.png")
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files
