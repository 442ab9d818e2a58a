"""``fusion thesis`` (the command): the thesis's experiments rerun on simulated data with its sensors (MPU6050 gyro,
HMC5883L magnetometer) and its 50 ms sampling, each number set beside the physical bound for those
sensors. The command only: the experiments are in ``fusion.thesis_experiments``, the bounds in
``fusion.thesis_bounds``, the table and figures in ``fusion.thesis_report``.

``--quick`` shortens the one-hour static record to ``QUICK_DRIFT_S`` (the bounds then follow that T).
"""
from __future__ import annotations

import sys
from pathlib import Path

from fusion.errors import ConfigError
from fusion.defaults import THESIS_DEFAULT_SEED as DEFAULT_SEED, THESIS_QUICK_DRIFT_S as QUICK_DRIFT_S


def cmd_thesis(args) -> int:
    from fusion.report import emit_json
    from fusion.thesis_experiments import run_thesis
    from fusion.thesis_report import format_table, write_figures
    if args.json not in (None, "-") and not Path(args.json).parent.exists():
        raise ConfigError(f"--json {args.json}: expected an existing folder, got none at {Path(args.json).parent}")

    def say(msg: str) -> None:
        print(f"fusion thesis: {msg}", file=sys.stderr, flush=True)

    if args.quick:
        say(f"QUICK RUN: the one-hour static record is shortened to {QUICK_DRIFT_S:.0f} s")
    res = run_thesis(seed=args.seed, quick=args.quick, progress=say)
    paths = write_figures(res, args.out)
    res.numbers["figures"] = [str(p) for p in paths]
    print(format_table(res.numbers))
    print("figures: " + ", ".join(str(p) for p in paths))
    if args.json:
        emit_json(res.numbers, args.json)
    return 0


def add_parser(subparsers) -> None:
    """Register ``fusion thesis`` on an argparse sub-parsers object."""
    s = subparsers.add_parser("thesis", help="the thesis's experiments on simulated mpu6050 + hmc5883l data, "
                              "each number beside its Cramer-Rao bound")
    s.add_argument("--out", default="thesis_out", metavar="DIR", help="folder for the figures (default thesis_out/)")
    s.add_argument("--json", default=None, metavar="FILE", help="write all numbers as JSON ('-' for stdout)")
    s.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"simulation seed (default {DEFAULT_SEED})")
    s.add_argument("--quick", action="store_true",
                   help=f"shorten the one-hour static record to {QUICK_DRIFT_S:.0f} s (tests)")
    s.set_defaults(func=cmd_thesis)
