"""``bslam dataset mrclam DIR --robot N ...``: arguments (light to import) and the command."""
from __future__ import annotations

import argparse
import json
import sys


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="dataset", required=True)
    m = sub.add_parser("mrclam", help="UTIAS MR.CLAM: odometry and a fixed forward camera (docs/real-data.md)")
    m.add_argument("dir", help="directory with Barcodes.dat, Landmark_Groundtruth.dat, RobotN_*.dat")
    m.add_argument("--robot", type=int, required=True, help="robot number N (RobotN_*.dat)")
    m.add_argument("--initializer", default="constrained",
                   help="constrained, parallax-threshold, first-pair, inverse-depth")
    m.add_argument("--early", choices=("none", "inverse-depth"), default="none",
                   help="a delayed initializer's early features (initializer.early, docs/method.md#inverse-depth-features)")
    m.add_argument("--unpaired", choices=("marginalize", "drop", "inverse-depth", "ray-feature"), default=None,
                   help="a delayed initializer's candidates decided without a pair: marginalized (their rays constrain the poses), dropped, or kept as features (initializer.unpaired; default: its default, ray-feature)")
    m.add_argument("--with-range", action="store_true", help="fuse the ranges too (the yardstick)")
    m.add_argument("--duration", type=float, help="use only this many seconds from the start")
    m.add_argument("--range-for", type=float, metavar="S",
                   help="a diagnostic: fuse the ranges during the first S seconds only, bearings only afterwards")
    m.add_argument("--jacobians", choices=("fej", "standard"), default="fej")
    m.add_argument("--odometry-scale", type=float, nargs=2, metavar=("SPEED", "YAW_RATE"),
                   help="true / commanded motion (default: the calibration of docs/real-data.md)")
    m.add_argument("--estimate-noise", action="store_true",
                   help="estimate the noise (maximum likelihood of the range-bearing filter's innovations) and print it")
    m.add_argument("--out", required=True, metavar="FILE.json", help="the final map and the score")
    m.add_argument("--plot", metavar="PREFIX", help="also write PREFIX_map.png and PREFIX_innovations.png")


def main(args) -> int:
    from . import mrclam

    try:
        ds = mrclam.load(args.dir, args.robot)
    except mrclam.DatasetError as e:
        raise SystemExit(f"bslam: {e}") from None
    for msg in ds.messages:
        print(f"rejected: {msg}", file=sys.stderr)
    if ds.survey_note:
        print(f"note: {ds.survey_note}", file=sys.stderr)
    unpaired = {} if args.unpaired is None else {"unpaired": args.unpaired}
    rc = mrclam.RunConfig(initializer=args.initializer, early=args.early, **unpaired, with_range=args.with_range,
                          duration=args.duration, jacobians=args.jacobians, range_for=args.range_for)
    if args.odometry_scale:
        rc.odometry_scale = tuple(args.odometry_scale)
    if args.estimate_noise:
        best, _ = mrclam.estimate_noise(ds, rc, log=lambda s: print(s, file=sys.stderr))
        rho = mrclam.innovation_correlation(mrclam.run(ds, best).statuses)
        print(json.dumps({"sigma_bearing_ml": best.sigma_bearing, "sigma_range_ml": best.sigma_range,
                          "odometry_density_ml": list(best.odometry_density), "bearing_lag1_correlation": rho,
                          "sigma_bearing_white_equivalent": mrclam.white_equivalent(best.sigma_bearing, rho)}))
    try:
        rr = mrclam.run(ds, rc)
    except ValueError as e:
        raise SystemExit(f"bslam: {e}") from None
    res = mrclam.result_json(ds, rc, rr)
    with open(args.out, "w") as f:
        json.dump(res, f, indent=1)
    if args.plot:
        from . import plots

        plots.map_plot(res, ds.survey, f"{args.plot}_map.png")
        plots.innovation_plot(rr, ds, f"{args.plot}_innovations.png")
    print(mrclam.format_score(res))
    return 0
