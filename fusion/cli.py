"""The ``fusion`` command: thin argument parsing, progress and printing over the rooms of the package.

Every deliberate failure is a ``FusionError`` printed as one line ``error: ...`` with exit status 2;
an unexpected exception prints one line too (exit 3) unless ``--debug`` asks for the traceback.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
from pathlib import Path

from fusion import timing
from fusion.errors import ConfigError, FusionError


# ----------------------------------------------------------------------------- helpers

def _parse_site(text: str):
    from fusion.types import Site
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"--site: expected LAT,LON,ALT_M (degrees, degrees, metres), got {text!r}") from None
    return Site(lat, lon, alt)


def _parse_date_ns(text: str) -> int:
    try:
        d = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(f"--date: expected an ISO date such as 2026-06-01 or 2026-06-01T12:00:00Z, got {text!r}") from None
    if d.tzinfo is None:
        d = d.replace(tzinfo=dt.timezone.utc)
    return int(round(d.timestamp() * 1e9))


def _is_tty() -> bool:
    return sys.stdout.isatty()


class _Progress:
    """A rich progress bar on a TTY; silent otherwise (CI logs stay clean)."""

    def __init__(self, label: str):
        self.label = label
        self._bar = None
        self._task = None

    def __enter__(self):
        if _is_tty():
            from rich.progress import BarColumn, Progress, TimeRemainingColumn
            self._bar = Progress("[progress.description]{task.description}", BarColumn(),
                                 "{task.completed}/{task.total}", TimeRemainingColumn(), transient=True)
            self._bar.__enter__()
            self._task = self._bar.add_task(self.label, total=None)
        return self

    def __call__(self, done: int, total: int) -> None:
        if self._bar is not None:
            self._bar.update(self._task, completed=done, total=total)

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.__exit__(*exc)
        return False


def _emit_json(obj, path: str | None) -> None:
    text = json.dumps(obj, indent=2, sort_keys=False, allow_nan=True)
    if path in (None, "-"):
        print(text)
        return
    _atomic_write_text(Path(path), text + "\n")


def _atomic_write_text(path: Path, text: str) -> None:
    from fusion.atomic import atomic_write_text
    atomic_write_text(path, text)


def _table(title: str, rows: list[tuple[str, str]]) -> str:
    w = max((len(k) for k, _ in rows), default=0)
    lines = [title, "-" * len(title)]
    lines += [f"  {k:<{w}}  {v}" for k, v in rows]
    return "\n".join(lines)


from fusion.units import fmt3 as _fmt3  # noqa: E402  (math only: --help stays light)


# ----------------------------------------------------------------------------- sub-commands

def cmd_field(args) -> int:
    from fusion.field import field_summary
    t_ns = _parse_date_ns(args.date)
    if not -90 <= args.lat <= 90:
        raise ConfigError(f"--lat: expected degrees in [-90, 90], got {args.lat}")
    s = field_summary(args.lat, args.lon, args.alt_km * 1000.0, t_ns)
    d = s.as_dict()
    if args.json:
        _emit_json(d, None)
        return 0
    print(_table(f"IGRF-14 at lat {args.lat:.4f} deg, lon {args.lon:.4f} deg, alt {args.alt_km:.3f} km, {args.date}", [
        ("north", f"{s.north_nT:12.1f} nT"), ("east", f"{s.east_nT:12.1f} nT"), ("down", f"{s.down_nT:12.1f} nT"),
        ("total", f"{s.total_nT:12.1f} nT"), ("inclination", f"{s.inclination_deg:12.4f} deg"),
        ("declination", f"{s.declination_deg:12.4f} deg")]))
    return 0


def cmd_info(args) -> int:
    from logs.info import format_info, log_info
    info = log_info(args.log)
    if args.json:
        _emit_json(info, None)
    else:
        print(format_info(info))
    return 0


def _load_profiles(gyro: str, mag: str):
    from fusion.sensors import get_gyro_profile, get_mag_profile
    return get_gyro_profile(gyro), get_mag_profile(mag)


def cmd_simulate(args) -> int:
    from fusion.simulate.scenarios import scenario_metadata, simulate
    from logs.writer import write_log
    out = Path(args.output)
    if not out.parent.exists():
        raise ConfigError(f"-o {out}: expected an existing output folder, got none at {out.parent}")
    tle = None
    if args.tle:
        from fusion.types import Orbit
        lines = Path(args.tle).read_text().strip().splitlines() if os.path.exists(args.tle) else args.tle.split("|")
        lines = [ln for ln in lines if ln.startswith(("1 ", "2 "))]
        if len(lines) != 2:
            raise ConfigError(f"--tle: expected a file (or 'LINE1|LINE2') with two TLE lines, got {len(lines)} lines")
        tle = Orbit(lines[0], lines[1])
    from fusion.simulate.scenarios import DEFAULT_PROFILES
    dg, dm = DEFAULT_PROFILES.get(args.scenario, ("mpu6050", "hmc5883l"))
    gp, mp = _load_profiles(args.gyro or dg, args.mag or dm)
    gp, mp, _ = _apply_noise_file(args, gp, mp, {})
    kw = dict(duration_s=args.duration, seed=args.seed, gyro_rate_hz=args.gyro_rate, mag_rate_hz=args.mag_rate,
              gyro_profile=gp, mag_profile=mp)
    if tle is not None:
        kw["tle"] = tle
    if args.site:
        kw["site"] = _parse_site(args.site)
    if args.free_platform:
        kw["free_platform"] = True
    if args.earth_rate:
        kw["earth_rate"] = True
    if args.mag_time_offset is not None:
        kw["mag_time_offset_s"] = args.mag_time_offset
    if args.anonymous:
        kw["anonymous"] = True
    meas = simulate(args.scenario, **kw)
    # site / orbit / sensor_profile records are written from the Measurements themselves
    md = {k: v for k, v in scenario_metadata(args.scenario, **kw).items()
          if k not in ("site", "orbit", "sensor_profile")}
    write_log(str(out), meas, metadata=md)
    n = len(meas.gyro_t_ns)
    span = (meas.gyro_t_ns[-1] - meas.gyro_t_ns[0]) * 1e-9 if n else 0.0
    print(f"wrote {out} ({args.scenario}, {span:.0f} s, {n} gyro and {len(meas.mag_t_ns)} magnetometer samples, "
          f"seed {args.seed})")
    return 0


def run_options(args):
    """The RunOptions of an estimating command's flags (the one place a Namespace becomes options)."""
    from fusion.estimators.setup import RunOptions
    return RunOptions(frame=getattr(args, "frame", None), gyro_profile=getattr(args, "gyro", None),
                      mag_profile=getattr(args, "mag", None), noise_file=getattr(args, "noise", None),
                      noise_from_log=bool(getattr(args, "noise_from_log", False)),
                      keyframe_dt_s=getattr(args, "keyframe_dt", None) or None, lag_s=getattr(args, "lag", None) or None,
                      keyframe_max_angle_deg=getattr(args, "keyframe_max_angle", None),
                      mag_model=getattr(args, "mag_model", None), hard_iron=bool(getattr(args, "hard_iron", False)),
                      declination_deg=getattr(args, "declination", None),
                      gravity=not bool(getattr(args, "no_gravity", False)),
                      field_model=getattr(args, "field_model", None) or "auto")


def _estimator_config(meas, args):
    """(EstimatorConfig, Setup) for the log and the flags (fusion.estimators.setup.resolve); the setup's
    warnings are printed once here."""
    from fusion.estimators.setup import resolve
    setup = resolve(meas, run_options(args))
    for w in setup.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return setup.config, setup


def _read_for_run(args):
    from fusion.importcli import apply_run_options
    from logs.reader import read_log
    site = _parse_site(args.site) if args.site else None
    meas = read_log(args.log, imu_topic=args.imu_topic, mag_topic=args.mag_topic, site=site)
    return apply_run_options(meas, args)


def print_run_summary(s: dict) -> None:
    from fusion.metrics import summary_rows
    print(_table("fusion run summary", summary_rows(s)))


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
    out = Path(args.output) if args.output else src.with_name(src.stem + ".fused.mcap")
    if out.resolve() == src.resolve():
        raise ConfigError(f"-o {out}: expected an output different from the input log, got the input itself")
    if not out.parent.exists():
        raise ConfigError(f"-o {out}: expected an existing output folder, got none at {out.parent}")
    if getattr(args, "stream", False):
        from fusion.replay import run_streamed
        with timing.phase("stream (read, estimate, write)"):
            return run_streamed(args)
    with timing.phase("read"):
        meas = _read_for_run(args)
    from fusion import api
    from fusion.compare import STRICT_SIGMA
    with _Progress(f"{args.estimator}") as prog, _Progress("mekf") as mprog:
        run = api.estimate(meas, args.estimator, run_options(args), check=not args.no_check,
                           output_rate_hz=getattr(args, "output_rate", None), progress=prog, mekf_progress=mprog)
    for w in run.setup.warnings:
        print(f"warning: {w}", file=sys.stderr)
    s = run.summary
    strict_fail = None
    ag = s.get("mekf_agreement")
    if ag and ag["max_sigma"] > STRICT_SIGMA:
        strict_fail = (f"{src}: iSAM2 and the MEKF disagree by up to {ag['max_sigma']:.1f} combined sigma "
                       f"(expected <= {STRICT_SIGMA:g} with --strict)")
    with timing.phase("write"):
        api.write_fused(out, run, copy_from=src)
    s["output"] = str(out)
    if args.json:
        _emit_json(s, args.json)
    print_run_summary(s)
    print(f"output: {out}")
    if getattr(args, "report", False):            # fusion/html_report.py
        from fusion.html_report import write_report
        print(f"report: {write_report(str(out), str(out.with_suffix('.html')), run.setup.config)}")
    if strict_fail and args.strict:
        raise FusionError(strict_fail)
    return 0


def cmd_compare(args) -> int:
    from fusion.compare import COMPARE_ESTIMATORS, compare_rows, format_compare, run_estimators
    meas = _read_for_run(args)
    config, _ = _estimator_config(meas, args)
    names = tuple(n.strip() for n in args.estimators.split(",")) if args.estimators else COMPARE_ESTIMATORS
    with _Progress("estimators") as prog:
        results = run_estimators(meas, config, names, progress=prog)
    rows = compare_rows(meas, results, config)
    print(format_compare(rows, meas.truth is not None))
    out = {"source": str(args.log), "frame": config.frame, "rows": rows}
    if args.plots:
        from fusion.report import write_compare_plots
        plot_dir = Path(args.plots)
        ests = {r.name: r.estimate for r in results if r.estimate is not None}
        paths = write_compare_plots(meas, ests, plot_dir, config.frame, config.mag_sigma_T)
        out["plots"] = [str(p) for p in paths]
        print("plots: " + ", ".join(str(p) for p in paths))
    if args.json:
        _emit_json(out, args.json)
    return 0


def _print_aggregate(agg: dict) -> None:
    rows = [("runs", f"{agg['ok']} ok of {agg['runs']}" + (f"; failed: {', '.join(f['run_id'] for f in agg['failed'])}"
                                                           if agg["failed"] else ""))]
    if "crlb" in agg:
        c = agg["crlb"]
        rows.append(("CRLB attitude RMS", f"{c['att_bound_rms_deg']:.4f} deg smoothed, {c['filtered_att_bound_rms_deg']:.4f} "
                                          f"deg filtered (per-sample posterior bound at truth)"))
        rows.append(("CRLB final bias", _fmt3(c["bias_bound_final_deg_h"], "{:.2f}") + " deg/h"))
    g = agg.get("graph_at_truth")
    if g:
        rows.append(("graph at truth", f"{g['att_bound_rms_deg']:.4f} deg, final bias "
                                       + _fmt3(g["bias_bound_final_deg_h"], "{:.2f}") + " deg/h (consistency reference)"))
    for name, d in agg.get("estimators", {}).items():
        ratios = (f"{d['attitude_to_bound']:.2f} x bound ({d['attitude_to_filtered_bound']:.2f} x filter bound), "
                  if "attitude_to_bound" in d else "")
        rows.append((f"{name} attitude RMS", f"{d['attitude_rms_deg']:.4f} deg (95 % CI {d['attitude_rms_ci95_deg'][0]:.4f}"
                                             f"-{d['attitude_rms_ci95_deg'][1]:.4f}), {ratios}"
                                             f"{d['attitude_consistency_ratio']:.2f} consistency"))
        if "bias_rms_final_deg_h" in d:
            rows.append((f"{name} bias RMS", _fmt3(d["bias_rms_final_deg_h"], "{:.2f}") + " deg/h, "
                         + (_fmt3(d["bias_to_bound"], "{:.2f}") + " x bound, " if "bias_to_bound" in d else "")
                         + _fmt3(d["bias_consistency_ratio"], "{:.2f}") + " consistency"))
        rows.append((f"{name} NEES mean", f"{d['nees_mean']:.2f} over {d['nees_samples']} samples, 95 % band "
                     f"[{d['nees_band95'][0]:.2f}, {d['nees_band95'][1]:.2f}] "
                     f"({'inside' if d['nees_inside_band'] else 'OUTSIDE'})"))
    print(_table("campaign aggregate", rows))


def cmd_characterize(args) -> int:
    from fusion.characterize import characterize, format_characterization
    from fusion.noise_file import write_noise_file
    from logs.reader import read_log
    meas = read_log(args.log, imu_topic=args.imu_topic, mag_topic=args.mag_topic)
    channels = ("gyro", "mag") if args.channel == "both" else (args.channel,)
    results = []
    for ch in channels:
        plot = args.plot
        if plot and len(channels) > 1:
            plot = str(Path(plot).with_name(f"{Path(plot).stem}_{ch}{Path(plot).suffix or '.png'}"))
        results.append(characterize(meas, channel=ch, plot_path=plot))
        print(format_characterization(results[-1]))
    if args.out:
        write_noise_file(args.out, results if len(results) > 1 else results[0])
        print(f"noise file: {args.out}")
    if args.json:
        _emit_json(results if len(results) > 1 else results[0], args.json)
    return 0


def _apply_noise_file(args, gp, mp, over: dict):
    """--noise NOISE.yaml: the characterised numbers replace the profile's (run and simulate agree)."""
    if not getattr(args, "noise", None):
        return gp, mp, over
    from fusion.noise_file import read_noise_file
    nm = read_noise_file(args.noise)
    return nm.apply_to_gyro_profile(gp), nm.apply_to_mag_profile(mp), {**nm.to_config_overrides(), **over}


def cmd_campaign(args) -> int:
    from fusion.campaign import aggregate, campaign, plot_campaign, write_table
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ests = tuple(x.strip() for x in args.estimators.split(","))
    for e in ests:
        from fusion.estimators import get_estimator
        get_estimator(e)          # unknown names fail before any work starts
    with _Progress("runs") as prog:
        rows = campaign(args.scenario, args.runs, out, duration_s=args.duration, estimators=ests,
                        first_seed=args.first_seed, scheduler=args.scheduler, workers=args.workers, progress=prog)
    agg = aggregate(rows)
    table = write_table(rows, out / "runs_table")
    plot = plot_campaign(rows, agg, out / "campaign.png")
    _atomic_write_text(out / "aggregate.json", json.dumps(agg, indent=2) + "\n")
    _print_aggregate(agg)
    print(f"table: {table}" + (f"; plot: {plot}" if plot else "") + f"; aggregate: {out / 'aggregate.json'}")
    return 0


def cmd_batch(args) -> int:
    from fusion.campaign import fleet, write_table
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with _Progress("logs") as prog:
        rows = fleet(args.logs, out, estimator=args.estimator, scheduler=args.scheduler, workers=args.workers,
                     progress=prog)
    table = write_table(rows, out / "batch_table")
    lines = []
    for r in rows:
        if r.get("status") == "ok":
            s = r["summary"]
            acc = s.get("accuracy")
            lines.append((r["run_id"], f"ok  bias {_fmt3(s['gyro_bias_final_deg_h'], '{:+.1f}')} deg/h, weakest sigma "
                          f"{s['observability']['attitude_sigma_principal_deg'][-1]:.3f} deg"
                          + (f", attitude RMS {acc['attitude_rms_deg']:.3f} deg" if acc else "")))
        else:
            lines.append((r["run_id"], f"FAILED  {r.get('error')}"))
    print(_table(f"fusion batch: {sum(r.get('status') == 'ok' for r in rows)} of {len(rows)} logs ok", lines))
    print(f"table: {table}")
    return 0


# ----------------------------------------------------------------------------- parser

def _add_estimation_options(s) -> None:
    """Options shared by the commands that estimate (run, compare)."""
    s.add_argument("--site", default=None, help="LAT,LON,ALT_M for the reference field (ground tests)")
    s.add_argument("--frame", default=None, choices=["eci", "ned", "enu"], help="reference frame (default from the log)")
    s.add_argument("--imu-topic", default=None)
    s.add_argument("--mag-topic", default=None)
    s.add_argument("--gyro", default=None, help="gyro profile for the noise model (default: the log's, else mpu6050)")
    s.add_argument("--mag", default=None, help="magnetometer profile (default: the log's, else hmc5883l)")
    s.add_argument("--keyframe-dt", type=float, default=None, help="keyframe spacing, s (default 1)")
    s.add_argument("--lag", type=float, default=None, help="fixed-lag window, s (default 10)")
    s.add_argument("--keyframe-max-angle", type=float, default=None, metavar="DEG",
                   help="also place a keyframe when the gyro turned this far since the last (graph estimators "
                        "in memory; default: by time only)")
    s.add_argument("--mag-model", default=None, choices=["field", "heading", "yaw"],
                   help="field: 3-D field factors (default); heading: the thesis's tilt-compensated compass (ned, needs "
                        "an accelerometer); yaw: magnetometer for heading only, tilt from gravity (ned/enu)")
    s.add_argument("--hard-iron", action="store_true", help="estimate a constant hard-iron offset (slower: a Python factor)")
    s.add_argument("--noise", default=None, metavar="NOISE.yaml", help="noise model from `fusion characterize --out`")
    s.add_argument("--field-model", default=None, choices=["auto", "igrf", "local"],
                   help="reference field: local = a constant field measured in the log (ground), igrf = IGRF-14; "
                        "auto (default): local on the ground for a sensor the log does not name, else IGRF-14")
    from fusion.importcli import add_run_options
    add_run_options(s)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fusion", description="Gyro + magnetometer attitude and gyro-drift estimation "
                                "in a GTSAM factor graph against IGRF-14.")
    p.add_argument("--debug", action="store_true", help="show a traceback on errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("info", help="topics, rates, gaps, NaN counts and a units check of an MCAP log")
    s.add_argument("log")
    s.add_argument("--json", action="store_true", help="print JSON instead of a table")
    s.set_defaults(func=cmd_info)

    s = sub.add_parser("field", help="IGRF-14 field at a geodetic point and date")
    s.add_argument("--lat", type=float, required=True, help="geodetic latitude, deg")
    s.add_argument("--lon", type=float, required=True, help="longitude east, deg")
    s.add_argument("--alt-km", type=float, required=True, help="height above the WGS-84 ellipsoid, km")
    s.add_argument("--date", required=True, help="ISO date, e.g. 2026-06-01")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_field)

    s = sub.add_parser("simulate", help="write a simulated log with truth")
    s.add_argument("--scenario", required=True, help="orbit | lab-static | lab-turn | handheld")
    s.add_argument("--duration", type=float, default=None, help="seconds (default per scenario)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--gyro-rate", type=float, default=None, help="Hz (default 100; handheld 200)")
    s.add_argument("--mag-rate", type=float, default=None, help="Hz (default 10; handheld 50)")
    s.add_argument("--gyro", default=None,
                   help="gyro profile: mpu6050 | bmi160 | fog-tactical | mems-nodlpf | ideal (default mpu6050; handheld bmi160)")
    s.add_argument("--mag", default=None,
                   help="magnetometer profile: hmc5883l | ak09911 | ideal (default hmc5883l; handheld ak09911)")
    s.add_argument("--tle", default=None, help="orbit: a file with two TLE lines (default: circular 500 km, 97.4 deg)")
    s.add_argument("--site", default=None, help="lab scenarios: LAT,LON,ALT_M")
    s.add_argument("--free-platform", action="store_true",
                   help="lab-turn: the air-bearing platform moves freely (rigid body with a centre-of-mass offset)")
    s.add_argument("--earth-rate", action="store_true", help="lab and handheld scenarios: the gyro senses Earth's rotation")
    s.add_argument("--mag-time-offset", type=float, default=None, metavar="SECONDS",
                   help="handheld: magnetometer stamps minus its sampling instants (default 0.030)")
    s.add_argument("--anonymous", action="store_true",
                   help="write no sensor_profile / gyro_profile / mag_profile metadata: the log names no sensor")
    s.add_argument("--noise", default=None, metavar="NOISE.yaml", help="sensor noise from `fusion characterize`")
    s.add_argument("-o", "--output", required=True)
    s.set_defaults(func=cmd_simulate)

    s = sub.add_parser("run", help="estimate attitude and gyro bias from a log; write the fused MCAP")
    s.add_argument("log")
    s.add_argument("-o", "--output", default=None, help="default: <stem>.fused.mcap beside the input")
    s.add_argument("--estimator", default="isam2", help="isam2 | fixed-lag | batch | mekf | thesis-kf")
    _add_estimation_options(s)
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

    s = sub.add_parser("compare", help="run every estimator on one log and print one table (and plots)")
    s.add_argument("log")
    s.add_argument("--estimators", default=None, help="comma list (default: isam2,fixed-lag,batch,mekf,thesis-kf)")
    s.add_argument("--plots", default=None, metavar="DIR", help="write PNG plots into DIR")
    s.add_argument("--json", default=None, metavar="FILE")
    _add_estimation_options(s)
    s.set_defaults(func=cmd_compare)

    s = sub.add_parser("characterize", help="Allan deviation of a static log -> the noise model (Kalibr names)")
    s.add_argument("log")
    s.add_argument("--channel", default="gyro", choices=["gyro", "mag", "both"])
    s.add_argument("--plot", default=None, metavar="FILE.png")
    s.add_argument("--out", default=None, metavar="NOISE.yaml", help="write the noise file for run/simulate --noise")
    s.add_argument("--json", default=None, metavar="FILE")
    s.add_argument("--imu-topic", default=None)
    s.add_argument("--mag-topic", default=None)
    s.set_defaults(func=cmd_characterize)

    from fusion.thesis import add_parser as add_thesis_parser
    add_thesis_parser(sub)
    from fusion.live import add_parser as add_live_parser
    add_live_parser(sub)
    from fusion.html_report import add_parser as add_report_parser
    add_report_parser(sub)
    from fusion.foxglove_layout import add_parser as add_layout_parser
    add_layout_parser(sub)
    from fusion.importcli import add_parsers as add_import_parsers
    add_import_parsers(sub)

    s = sub.add_parser("campaign", help="Monte Carlo: N seeded simulations estimated and scored on Dask, with the CRLB")
    s.add_argument("--scenario", default="orbit")
    s.add_argument("--runs", type=int, required=True)
    s.add_argument("--duration", type=float, default=None, help="seconds per run (default per scenario)")
    s.add_argument("--estimators", default="isam2,mekf")
    s.add_argument("--first-seed", type=int, default=1)
    s.add_argument("--scheduler", default=None, help="an existing Dask scheduler, e.g. tcp://host:8786")
    s.add_argument("--workers", type=int, default=2, help="LocalCluster worker processes (default 2)")
    s.add_argument("--out", default="campaign_out")
    s.set_defaults(func=cmd_campaign)

    s = sub.add_parser("batch", help="fusion run over many logs on Dask, one summary table")
    s.add_argument("logs", help="a folder of .mcap logs or a glob")
    s.add_argument("--estimator", default="isam2")
    s.add_argument("--scheduler", default=None)
    s.add_argument("--workers", type=int, default=2)
    s.add_argument("--out", default="batch_out")
    s.set_defaults(func=cmd_batch)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except FusionError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as exc:  # last line of defence: one line, never a traceback without --debug
        if args.debug:
            raise
        msg = str(exc).splitlines()[0] if str(exc) else ""
        print(f"error: internal error {type(exc).__name__}: {msg} (rerun with --debug for a traceback)",
              file=sys.stderr)
        return 3
