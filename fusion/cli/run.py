"""``fusion run``: estimate attitude and gyro bias from a log and write the fused MCAP (``fusion.api``);
``--stream`` runs the fixed-lag smoother over a streamed replay instead (``fusion.replay``)."""
from __future__ import annotations

from pathlib import Path

from fusion import timing
from fusion.cli.common import Progress, output_path, print_warnings, table
from fusion.cli.options import add_estimation_options, orbit_arg, read_for_run, run_options, site_of
from fusion.errors import ConfigError, FusionError


def print_run_summary(s: dict) -> None:
    from fusion.metrics import summary_rows
    print(table("fusion run summary", summary_rows(s)))


def cmd_run(args) -> int:
    # FUSION_PROFILE=1: phase timings on stderr (fusion/timing.py); "import" starts at this module's import
    timing.add("import", timing.elapsed_since_origin())
    try:
        return _cmd_run(args)
    finally:
        timing.report("fusion run profile")


def _cmd_run(args) -> int:
    with timing.phase("import"):
        from fusion.estimators import get_estimator
        get_estimator(args.estimator)        # imports the estimator's module (gtsam, numba); unknown names fail here
    src = Path(args.log)
    out = output_path(args.output, src, ".fused.mcap")
    if args.stream:
        with timing.phase("stream (read, estimate, write)"):
            return _cmd_run_streamed(args, out)
    with timing.phase("read"):
        meas = read_for_run(args)
    from fusion import api
    from fusion.compare import STRICT_SIGMA
    with Progress(f"{args.estimator}") as prog, Progress("mekf") as mprog:
        run = api.estimate(meas, args.estimator, run_options(args), check=not args.no_check,
                           output_rate_hz=args.output_rate, progress=prog, mekf_progress=mprog)
    print_warnings(run.setup.warnings)
    s = run.summary
    strict_fail = None
    ag = s.get("mekf_agreement")
    if ag and ag["max_sigma"] > STRICT_SIGMA:
        strict_fail = (f"{src}: iSAM2 and the MEKF disagree by up to {ag['max_sigma']:.1f} combined sigma "
                       f"(expected <= {STRICT_SIGMA:g} with --strict)" + (f"; {ag['note']}" if ag.get("note") else ""))
    with timing.phase("write"):
        api.write_fused(out, run, copy_from=src)
    s["output"] = str(out)
    if args.json:
        from fusion.report import emit_json
        emit_json(s, args.json)
    print_run_summary(s)
    print(f"output: {out}")
    if args.report:            # fusion/html_report.py
        from fusion.html_report import write_report
        print(f"report: {write_report(str(out), str(out.with_suffix('.html')), run.setup.config)}")
    if strict_fail and args.strict:
        raise FusionError(strict_fail)
    return 0


def _cmd_run_streamed(args, out) -> int:
    """``--stream``: prints the live summary (and ``--json`` it)."""
    from fusion.replay import run_streamed
    if args.estimator != "fixed-lag":
        raise ConfigError(f"--stream: expected --estimator fixed-lag (the bounded-memory smoother), got {args.estimator!r}")
    if args.mag_calibration:
        raise ConfigError("--stream: --mag-calibration needs the whole log; run without --stream")
    res = run_streamed(args.log, out, run_options(args), site=site_of(args), imu_topic=args.imu_topic,
                       mag_topic=args.mag_topic, warn=lambda w: print_warnings([w]), orbit=orbit_arg(args))
    print(res.summary.format(), flush=True)
    if args.json:
        from fusion.report import emit_json
        emit_json(res.as_dict(), args.json)
    print(f"output: {res.summary.record or '(nothing written: no estimate)'}")
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("run", help="estimate attitude and gyro bias from a log; write the fused MCAP")
    s.add_argument("log")
    s.add_argument("-o", "--output", default=None, help="default: <stem>.fused.mcap beside the input")
    s.add_argument("--estimator", default="isam2", help="isam2 | fixed-lag | batch | mekf | thesis-kf")
    add_estimation_options(s)
    s.add_argument("--json", default=None, metavar="SUMMARY.json", help="write the summary as JSON ('-' for stdout)")
    s.add_argument("--strict", action="store_true", help="exit non-zero when iSAM2 and the MEKF disagree by > 5 sigma")
    s.add_argument("--no-check", action="store_true", help="skip the MEKF run beside isam2")
    s.add_argument("--output-rate", type=float, default=None, metavar="HZ",
                   help="thin /fusion/imu and /tf to this rate (default: an attitude at every gyro sample)")
    s.add_argument("--stream", action="store_true",
                   help="fixed-lag only: read and write the log part by part in bounded memory (day-long logs); "
                        "the output holds the estimates only, the input is not copied into it")
    s.add_argument("--report", action="store_true", help="also write <output stem>.html (fusion report) beside the output")
    s.set_defaults(func=cmd_run)
