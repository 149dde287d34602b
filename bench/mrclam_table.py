"""The MR.CLAM table and figures of docs/real-data.md: every initializer on robots 1 and 2,
bearings only and with range, then the plots of the chosen runs.

    .venv/bin/python bench/mrclam_table.py ../shared/data/mrclam/dataset1 --robots 1,2 \\
        --json docs/mrclam-results.json --figures docs/figures
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from service.estimator.initializers import NAMES  # noqa: E402
from sim.datasets import mrclam, plots  # noqa: E402


def markdown(rows: list[dict]) -> str:
    """The table of docs/real-data.md."""
    def f(x, fmt="{:.3f}"):
        return "-" if x is None else fmt.format(x)

    out = ["| robot | run | mapped of 15 | map RMSE (m) | median (m) | max (m) | map NEES | NIS mean | NIS within 95% | gated | with the features left at the end: mapped, RMSE, median (m) |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s, nis = r["score"], r["score"]["nis"]
        run = "range + bearing (yardstick)" if r["with_range"] else r["initializer"] + (
            ", standard Jacobians" if r.get("jacobians") == "standard" else "") + (
            ", the mean calibration" if r.get("pooled_scale") else "")
        end = s.get("with_features_at_end")
        out.append(" | ".join([
            f"| {r['robot']}", run, str(s["mapped"]), f(s.get("rmse")), f(s.get("median")), f(s.get("max")),
            f(s.get("map_nees"), "{:.2f}"), f(nis.get("mean"), "{:.2f}"), f(nis.get("within_95"), "{:.2f}"),
            f(nis.get("gated"), "{:.3f}"),
            "-" if not end else f"{end['mapped']}, {end['rmse']:.3f}, {end['median']:.3f} |"]) + ("" if end else " |"))
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--robots", default="1,2")
    ap.add_argument("--only", help="comma-separated runs to make (e.g. constrained,constrained+early,inverse-depth): a quick look, no figures")
    ap.add_argument("--json", required=True)
    ap.add_argument("--figures", help="directory for mrclam_*.png")
    ap.add_argument("--markdown", action="store_true", help="only print the table of an existing --json")
    ap.add_argument("--sensitivity", action="store_true",
                    help="also inverse-depth with the bearing sigma and the yaw-rate density x0.7 and x1.4")
    args = ap.parse_args()
    if args.markdown:
        print(markdown(json.loads(Path(args.json).read_text())["runs"]))
        return 0
    rows = []
    for robot in [int(r) for r in args.robots.split(",")]:
        ds = mrclam.load(args.dir, robot)
        # With range every new landmark is placed from its first range and bearing: the
        # initializer never acts, so one range-bearing run per robot is the yardstick.
        runs = [*((n, False, "fej", None) for n in NAMES), ("constrained+early", False, "fej", None),
                ("constrained", False, "standard", None), ("inverse-depth", False, "standard", None),
                ("inverse-depth", False, "fej", mrclam.ODOMETRY_SCALE_MEAN), ("constrained", True, "fej", None)]
        if args.only:
            runs = [r for r in runs if r[0] in args.only.split(",") and not r[1] and r[2] == "fej" and r[3] is None]
        for init, with_range, jacobians, scale in runs:
            # "+early": the hybrid, early features kept when no pair comes (docs/method.md#inverse-depth-features)
            features = "inverse-depth" if init.endswith("+early") else None
            # Plain runs keep the initializer's default for unpaired candidates (RunConfig's).
            extra = {"early": features, "unpaired": features} if features else {}
            rc = mrclam.RunConfig(initializer=init.removesuffix("+early"), with_range=with_range,
                                  jacobians=jacobians, odometry_scale=scale, **extra)
            t = time.perf_counter()
            rr = mrclam.run(ds, rc)
            res = mrclam.result_json(ds, rc, rr)
            res.pop("trajectory")
            res["seconds"] = round(time.perf_counter() - t, 1)
            res["jacobians"] = jacobians
            res["pooled_scale"] = scale is not None
            rows.append(res)
            print(mrclam.format_score(res), flush=True)
            if args.figures and jacobians == "fej" and scale is None and (init == "inverse-depth" or with_range):
                stem = f"{args.figures}/mrclam_r{robot}_{'range' if with_range else init}"
                full = mrclam.result_json(ds, rc, rr)
                plots.map_plot(full, ds.survey, f"{stem}_map.png")
                plots.innovation_plot(rr, ds, f"{stem}_innovations.png")
    sens = []
    if args.sensitivity:
        for robot in [int(r) for r in args.robots.split(",")]:
            ds = mrclam.load(args.dir, robot)
            for key, f in (("sigma_bearing", 0.7), ("sigma_bearing", 1.4), ("density_w", 0.7), ("density_w", 1.4)):
                rc = mrclam.RunConfig(initializer="inverse-depth")
                if key == "sigma_bearing":
                    rc.sigma_bearing *= f
                else:
                    d = list(rc.odometry_density)
                    d[1] *= f
                    rc.odometry_density = tuple(d)
                res = mrclam.result_json(ds, rc, mrclam.run(ds, rc))
                s = res["score"]
                sens.append({"robot": robot, "change": f"{key} x{f}", "mapped": s["mapped"], "rmse": s.get("rmse"),
                             "with_features_at_end": s.get("with_features_at_end")})
                print(sens[-1], flush=True)
    bo = [r["score"].get("rmse", float("inf")) for r in rows if not r["with_range"] and r["jacobians"] == "fej" and not r["pooled_scale"]]
    summary = {"bearings_only_median_rmse": statistics.median(bo), "bearings_only_max_rmse": max(bo),
               "all_15_mapped": all(r["score"]["mapped"] == 15 for r in rows if not r["with_range"] and r["jacobians"] == "fej" and not r["pooled_scale"])}
    print(json.dumps(summary))
    print(markdown(rows))
    Path(args.json).write_text(json.dumps({"command": " ".join(sys.argv), "runs": rows, "summary": summary,
                                           "sensitivity": sens}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
