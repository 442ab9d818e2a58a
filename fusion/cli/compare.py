"""``fusion compare``: every estimator on one log, one table (and plots)."""
from __future__ import annotations

from pathlib import Path

from fusion.cli.common import Progress
from fusion.cli.options import add_estimation_options, read_for_run, resolve_setup


def cmd_compare(args) -> int:
    from fusion.compare import COMPARE_ESTIMATORS, compare_rows, format_compare, run_estimators
    from fusion.report import emit_json
    meas = read_for_run(args)
    config = resolve_setup(meas, args).config
    names = tuple(n.strip() for n in args.estimators.split(",")) if args.estimators else COMPARE_ESTIMATORS
    with Progress("estimators") as prog:
        results = run_estimators(meas, config, names, progress=prog)
    rows = compare_rows(meas, results, config)
    print(format_compare(rows, meas.truth is not None))
    out = {"source": str(args.log), "frame": config.frame, "rows": rows}
    if args.plots:
        from fusion.report import write_compare_plots
        ests = {r.name: r.estimate for r in results if r.estimate is not None}
        paths = write_compare_plots(meas, ests, Path(args.plots), config.frame, config.mag_sigma_T)
        out["plots"] = [str(p) for p in paths]
        print("plots: " + ", ".join(str(p) for p in paths))
    if args.json:
        emit_json(out, args.json)
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("compare", help="run every estimator on one log and print one table (and plots)")
    s.add_argument("log")
    s.add_argument("--estimators", default=None, help="comma list (default: isam2,fixed-lag,batch,mekf,thesis-kf)")
    s.add_argument("--plots", default=None, metavar="DIR", help="write PNG plots into DIR")
    s.add_argument("--json", default=None, metavar="FILE")
    add_estimation_options(s)
    s.set_defaults(func=cmd_compare)
