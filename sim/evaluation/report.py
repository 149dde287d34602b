"""The Markdown table, the JSON file and the PNG plots of a Monte Carlo evaluation."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

ROWS = [
    # key, label, kind, format. Kinds: "d" per-run figure (mean [95% CI] (median)), "p" pooled
    # over landmarks (the same), "r" ratio of aggregates [CI], "f" pooled fraction [CI].
    ("init_err", "landmark error at initialization (m)", "p", "{:.2f}"),
    ("init_err_pair", "  from the selected pair alone (m)", "p", "{:.2f}"),
    ("landmark_rmse", "final landmark RMSE per run (m), placed landmarks", "d", "{:.2f}"),
    ("landmarks_unplaced", "  landmarks without the parallax to be placed, per run", "d", "{:.1f}"),
    ("pos_rmse", "vehicle position RMSE (m)", "d", "{:.2f}"),
    ("ratio_causal_all", "  ratio to the causal optimum, whole run", "r", "{:.3f}"),
    ("ratio_causal_lap2", "  ratio to the causal optimum, lap 2", "r", "{:.3f}"),
    ("ratio_causal_closure", "  ratio to the causal optimum, after the loop closes", "r", "{:.3f}"),
    ("ratio_smoother", "  ratio to the full smoother", "r", "{:.2f}"),
    ("ratio_landmark_smoother", "landmark RMSE ratio to the full smoother (landmarks both placed)", "r", "{:.2f}"),
    ("heading_rmse_deg", "vehicle heading RMSE (deg)", "d", "{:.2f}"),
    ("final_pos_err", "final position error (m)", "d", "{:.2f}"),
    ("anees_pose.mean", "vehicle pose ANEES (3 dof), time average", "x", "{:.2f}"),
    ("anees_pose.fraction_in_band", "  fraction of time inside the 95% band", "x", "{:.0%}"),
    ("anees_pose.first_above_t", "  first time above the band (s)", "x", "{:.0f}"),
    ("anees_pos.mean", "vehicle position ANEES (2 dof), time average", "x", "{:.2f}"),
    ("landmarks_initialized", "landmarks initialized per run", "d", "{:.1f}"),
    ("conversion", "  of the candidates started (inverse depth: features converted to points)", "f", "{:.0%}"),
    ("landmarks_scored", "landmarks scored per run (inverse depth: every feature)", "d", "{:.1f}"),
    ("time_to_init", "time to initialize (s)", "p", "{:.2f}"),
    ("sightings_to_init", "sightings to initialize", "p", "{:.1f}"),
    ("outlier_fraction", "outliers (NEES > {nees:.2f}) among scored landmarks, nominal {nominal:.2%}", "f", "{:.2%}"),
    ("outlier_fraction.to_nominal", "  as a multiple of the nominal rate", "x", "{:.1f}x"),
    ("outliers_beside_smoother.filter.to_nominal", "  on the landmarks the full smoother scored too: this filter", "x", "{:.1f}x"),
    ("outliers_beside_smoother.smoother.to_nominal", "  the full smoother on the same landmarks", "x", "{:.1f}x"),
    ("rejected", "bearings rejected by the gate per run", "d", "{:.1f}"),
    ("mean_nis", "mean NIS of landmark bearings (expect 1)", "d", "{:.2f}"),
    ("runtime_s", "filter run time per run (s)", "d", "{:.2f}"),
]


def _get(row: dict, key: str):
    v = row
    for part in key.split("."):
        v = None if not isinstance(v, dict) else v.get(part)
    return v


def _num(v, fmt) -> str:
    if v is None:
        return "never"
    if isinstance(v, float) and not math.isfinite(v):
        return "-"
    return fmt.format(v)


def _ci_text(ci, fmt) -> str:
    if ci is None or any(not math.isfinite(c) for c in ci):
        return ""
    return " [" + ", ".join(_num(c, fmt) for c in ci) + "]"


def cell(v, kind: str, fmt: str) -> str:
    """One table cell: a figure with its CI (and median for distributions)."""
    if v is None:
        return "-" if kind != "x" else "never"
    if kind == "x":
        return _num(v, fmt)
    if kind in ("d", "p"):
        if v["n"] == 0:
            return "-"
        return f"{_num(v['mean'], fmt)}{_ci_text(v['ci'], fmt)} ({_num(v['median'], fmt)})"
    return f"{_num(v['value'], fmt)}{_ci_text(v['ci'], fmt)}"


def markdown_table(scenario: str, data: dict, names: list[str], label: str) -> str:
    lines = [f"### {scenario}, {label} ({len(data['seeds'])} runs)", ""]
    lines.append("Cells: mean [95% bootstrap CI] (median); ratios and fractions: of the aggregated figures [CI].")
    lines.append("")
    lines.append("| metric | " + " | ".join(n.split("@")[0] for n in names) + " |")
    lines.append("|---|" + "---|" * len(names))
    for key, text, kind, fmt in ROWS:
        vals = [_get(data["filters"][n], key) for n in names]
        if all(v is None for v in vals) and (key.startswith(("ratio", "conversion", "outliers_beside"))):
            continue
        text = text.format(nees=data.get("outlier_nees", 0.0), nominal=_get(data["filters"][names[0]], "outlier_fraction.nominal") or 0.0)
        lines.append(f"| {text} | " + " | ".join(cell(v, kind, fmt) for v in vals) + " |")
    band = data["filters"][names[0]]["anees_pose"]["band"]
    lines.append("")
    lines.append(f"95% band of the pose ANEES for {len(data['seeds'])} runs: [{band[0]:.3f}, {band[1]:.3f}].")
    return "\n".join(lines) + "\n"


def references_text(scenario: str, data: dict) -> str:
    """What the full smoother and the causal optimum did on the scenario's runs."""
    b = data["batch"]
    if not b:
        return ""
    d = lambda v, f="{:.2f}": cell(v, "d", f)
    lines = [
        f"**References on {scenario}.** Full smoother (every bearing, past and future): "
        f"{b['ok']}/{b['runs']} solves plausible (chi-square inside its 99.9% interval; chi2/dof {d(b['chi2_dof'], '{:.3f}')}); "
        f"position RMSE {d(b['pos_rmse'])} m, heading RMSE {d(b['heading_rmse_deg'])} deg, "
        f"landmark RMSE {d(b['landmark_rmse'])} m over its placed landmarks, "
        f"{d(b['unplaced'], '{:.1f}')} landmarks per run solved without the parallax to be placed; "
        f"{_outliers_text(b.get('outlier_fraction'))}; "
        f"{d(b['runtime_s'], '{:.1f}')} s per run; started from the constrained filter's estimate, "
        f"and in {b['from_causal']} run(s) the causal optimum's solution on the whole run had the lower cost and was kept."
    ]
    if b["failures"]:
        lines.append(f"Failed solves: {'; '.join(sorted(set(b['failures'])))}.")
    c = b.get("causal")
    if c:
        lines.append(
            f"Causal optimum (the batch solution on data up to t, read at t; a prefix every "
            f"{c['spacing_s']:g} s of data, warm-started, with a second start from the constrained "
            f"filter's trajectory when it does better): position RMSE at the prefix ends "
            f"{d(c['pos_rmse']['all'])} m, lap 2 {d(c['pos_rmse']['lap2'])} m, after the loop closes "
            f"{d(c['pos_rmse']['closure'])} m; {c['solves'] - c['failed']}/{c['solves']} prefix solves "
            f"plausible, {c['fallback_kept']} kept from the fallback start; {d(c['runtime_s'], '{:.1f}')} s per run. "
            f"Lap 2 starts at {d(c['lap2_t'], '{:.0f}')} s, the loop closes (a landmark re-seen after "
            f"60 s unseen) at {d(c['closure_t'], '{:.0f}')} s."
        )
        if c["failures"]:
            lines.append(f"Failed prefix solves (left out of every comparison with it): {'; '.join(c['failures'][:5])}.")
    return "\n".join(lines) + "\n"


def _outliers_text(f) -> str:
    """The full smoother's landmark outliers, by the filters' test on its own covariances."""
    if not f or not math.isfinite(f["value"]):
        return "no landmark covariances"
    return (f"landmark outliers {f['value']:.2%}{_ci_text(f['ci'], '{:.2%}')} of {f['n']} solved "
            f"({f['to_nominal']:.1f}x the nominal rate; NEES under its marginal covariance at the solution)")


def _p(v) -> str:
    return "-" if v is None or not math.isfinite(v) else (f"{v:.3f}" if v >= 0.001 else f"{v:.1e}")


def paired_table(scenario: str, data: dict) -> str:
    """Constrained against each other initializer on the same runs."""
    rows = data.get("paired") or {}
    if not rows:
        return ""
    lines = [
        f"**Paired on {scenario}: constrained against each other initializer, run by run** "
        "(difference = other - constrained, so positive favours constrained; Wilcoxon signed-rank p).",
        "",
        "| other variant | figure | runs won: constrained / other | median difference [95% CI] | p two-sided | p (constrained worse) |",
        "|---|---|---|---|---|---|",
    ]
    for variant, figs in rows.items():
        name, _, mode = variant.partition("@")
        label = f"{name} ({mode or 'fej'})"
        for fig, v in figs.items():
            if v["n"] == 0:  # e.g. lap 2 on a one-lap scenario
                continue
            ci = v["median_diff_ci"]
            lines.append(
                f"| {label} | {fig} | {v['wins_a']} / {v['wins_b']} of {v['n']} | "
                f"{v['median_diff']:.3f} [{ci[0]:.3f}, {ci[1]:.3f}] | {_p(v['p_two_sided'])} | {_p(v['p_a_worse'])} |"
            )
    return "\n".join(lines) + "\n"


def goals_table(report: dict, variant: str = "constrained", rival: str = "inverse-depth") -> str:
    """The issue's goals for the default filter, scenario by scenario, as measured."""
    lines = [
        f"| scenario (runs) | position RMSE / causal optimum: run, lap 2, after closure (goal <= 1.05) | "
        f"pose ANEES, time average [95% band] (goal: inside) | outliers / nominal (goal <= 2x) | "
        f"{variant} vs {rival}, position RMSE: won, p (constrained worse) (goal: not worse, >= 30 runs) |",
        "|---|---|---|---|---|",
    ]
    for scenario, data in report.items():
        row = data["filters"].get(variant)
        if row is None:
            continue
        def r(key):
            v = row.get(key)
            return "-" if not v or not math.isfinite(v["value"]) else f"{v['value']:.3f}"
        a = row["anees_pose"]
        pr = (data.get("paired") or {}).get(rival, {}).get("pos_rmse")
        vs = "-" if pr is None else f"{pr['wins_a']}/{pr['n']}, p = {_p(pr['p_a_worse'])}"
        beside = row.get("outliers_beside_smoother")
        sm = "" if not beside else (
            f"; same landmarks as the full smoother: {_num(beside['filter']['to_nominal'], '{:.1f}x')} "
            f"against its {_num(beside['smoother']['to_nominal'], '{:.1f}x')}")
        lines.append(
            f"| {scenario} ({len(data['seeds'])}) | {r('ratio_causal_all')}, {r('ratio_causal_lap2')}, {r('ratio_causal_closure')} | "
            f"{a['mean']:.2f} [{a['band'][0]:.2f}, {a['band'][1]:.2f}] | "
            f"{row['outlier_fraction']['to_nominal']:.1f}x ({row['outlier_fraction']['value']:.2%}){sm} | {vs} |"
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
