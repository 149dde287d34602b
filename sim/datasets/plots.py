"""Figures of a MR.CLAM run (matplotlib, the ``eval`` extra): the aligned map with 3-sigma
ellipses over the surveyed positions, and the innovations over time."""
from __future__ import annotations

import math

import numpy as np

from .mrclam import align_rigid


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _ellipse(mean, cov, k=3.0, n=64):
    w, V = np.linalg.eigh(cov)
    a = np.linspace(0, 2 * math.pi, n)
    pts = V @ (k * np.sqrt(np.maximum(w, 0))[:, None] * np.vstack([np.cos(a), np.sin(a)]))
    return pts + np.asarray(mean)[:, None]


def map_plot(res: dict, survey: dict | None, path: str) -> None:
    """The final map after the best rigid alignment onto the survey (or in the robot's starting
    frame when there is no survey), with 3-sigma ellipses and the aligned trajectory."""
    plt = _plt()
    lms = {int(r[0]): (np.array(r[1:3]), np.array([[r[3], r[4]], [r[4], r[5]]])) for r in res["landmarks"]}
    R, t = np.eye(2), np.zeros(2)
    common = sorted(s for s in lms if survey and s in survey)
    if len(common) >= 2:
        R, t = align_rigid(np.array([lms[s][0] for s in common]), np.array([survey[s] for s in common]))
    fig, ax = plt.subplots(figsize=(6.5, 7.5))
    traj = np.array(res["trajectory"])
    if len(traj):
        p = traj[:, 1:3] @ R.T + t
        ax.plot(p[:, 0], p[:, 1], "-", color="0.75", lw=0.6, label="trajectory (aligned)")
    if survey:
        sv = np.array([survey[s] for s in sorted(survey) if 6 <= s <= 20])
        ax.plot(sv[:, 0], sv[:, 1], "k+", ms=10, mew=1.5, label="surveyed")
    for s, (m, P) in lms.items():
        ma, Pa = R @ m + t, R @ P @ R.T
        e = _ellipse(ma, Pa)
        ax.plot(e[0], e[1], "-", color="tab:blue", lw=0.8)
        ax.plot(*ma, "o", color="tab:blue", ms=3)
        ax.annotate(str(s), ma, fontsize=7, xytext=(4, 4), textcoords="offset points",
                    bbox=dict(fc="white", ec="none", alpha=0.8, pad=0.3))
    sc = res.get("score", {})
    title = f"MR.CLAM robot {res['robot']}, {res['initializer']}{' + range' if res['with_range'] else ', bearings only'}"
    if "rmse" in sc:
        title += f"\nmapped {sc['mapped']}/15, RMSE {sc['rmse']:.3f} m, median {sc['median']:.3f} m"
    ax.set_title(title, fontsize=9)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m] (survey frame)")
    ax.set_ylabel("y [m]")
    ax.plot([], [], "-", color="tab:blue", label="estimate, 3 sigma")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def innovation_plot(rr, ds, path: str) -> None:
    """Bearing innovations of mapped landmarks and features over time with their +-3 sigma (and
    ranges'). A run whose map is all features has only the features' row."""
    plt = _plt()
    t0 = ds.odometry[0, 0]
    labels = {"landmark": "landmark bearing", "inverse-depth": "feature bearing", "range": "range"}
    kinds = [k for k in labels if any(s.kind == k for s in rr.statuses)]
    if not kinds:
        raise ValueError("no fused measurement of a mapped landmark or feature to plot")
    fig, axes = plt.subplots(len(kinds), 1, figsize=(9, 2.8 * len(kinds)), squeeze=False, sharex=True)
    for ax, kind in zip(axes[:, 0], kinds):
        st = [s for s in rr.statuses if s.kind == kind]
        t = np.array([s.t - t0 for s in st])
        nu = np.array([s.innovation for s in st])
        sd = np.sqrt([s.innovation_variance for s in st])
        fused = np.array([s.fused for s in st])
        scale, unit = (1.0, "m") if kind == "range" else (180 / math.pi, "deg")
        ax.plot(t[fused], nu[fused] * scale, ".", ms=1.5, color="tab:blue", label="fused")
        ax.plot(t[~fused], nu[~fused] * scale, ".", ms=1.5, color="tab:red", label="gated out")
        order = np.argsort(t)
        ts, band = t[order], 3 * sd[order] * scale
        gap = np.flatnonzero(np.diff(ts) > 2.0) + 1  # no line across a stretch with no sighting
        ts, band = np.insert(ts, gap, np.nan), np.insert(band, gap, np.nan)
        ax.plot(ts, band, "-", color="0.4", lw=0.5, label="+-3 sigma")
        ax.plot(ts, -band, "-", color="0.4", lw=0.5)
        lim = 6 * np.median(sd) * scale * 3
        ax.set_ylim(-lim, lim)
        ax.set_ylabel(f"{labels[kind]} innovation [{unit}]")
        ax.legend(fontsize=7, loc="upper right", markerscale=5)
    axes[-1, 0].set_xlabel("time since start [s]")
    axes[0, 0].set_title(f"MR.CLAM robot {ds.robot}: innovations of mapped landmarks and features", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
