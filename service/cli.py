"""The ``bslam`` command."""
from __future__ import annotations

import argparse
import os
import sys


def main(argv: list[str] | None = None) -> int:
    # One BLAS thread: the second core belongs to the event loop and the other processes.
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    argv = sys.argv[1:] if argv is None else argv
    parser = argparse.ArgumentParser(prog="bslam", description="bearing-only EKF-SLAM service and tools")
    sub = parser.add_subparsers(dest="command", required=True)
    from sim.evaluation import cli as eval_cli

    p_eval = sub.add_parser("eval", help="Monte Carlo evaluation of the initializers")
    eval_cli.add_arguments(p_eval)
    args = parser.parse_args(argv)
    if args.command == "eval":
        return eval_cli.main(args, "bslam " + " ".join(argv))
    return 2


if __name__ == "__main__":
    sys.exit(main())
