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


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--robots", default="1,2")
    ap.add_argument("--json", required=True)
    ap.add_argument("--figures", help="directory for mrclam_*.png")
    args = ap.parse_args()
    rows = []
    for robot in [int(r) for r in args.robots.split(",")]:
        ds = mrclam.load(args.dir, robot)
        # With range every new landmark is placed from its first range and bearing: the
        # initializer never acts, so one range-bearing run per robot is the yardstick.
        for init, with_range in [*((n, False) for n in NAMES), ("constrained", True)]:
            rc = mrclam.RunConfig(initializer=init, with_range=with_range)
            t = time.perf_counter()
            rr = mrclam.run(ds, rc)
            res = mrclam.result_json(ds, rc, rr)
            res.pop("trajectory")
            res["seconds"] = round(time.perf_counter() - t, 1)
            rows.append(res)
            print(mrclam.format_score(res), flush=True)
            if args.figures and (init == "inverse-depth" or with_range):
                stem = f"{args.figures}/mrclam_r{robot}_{'range' if with_range else init}"
                full = mrclam.result_json(ds, rc, rr)
                plots.map_plot(full, ds.survey, f"{stem}_map.png")
                plots.innovation_plot(rr, ds, f"{stem}_innovations.png")
    bo = [r["score"].get("rmse", float("inf")) for r in rows if not r["with_range"]]
    summary = {"bearings_only_median_rmse": statistics.median(bo), "bearings_only_max_rmse": max(bo),
               "all_15_mapped": all(r["score"]["mapped"] == 15 for r in rows if not r["with_range"])}
    print(json.dumps(summary))
    Path(args.json).write_text(json.dumps({"command": " ".join(sys.argv), "runs": rows, "summary": summary}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
