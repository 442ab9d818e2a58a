"""``fusion import px4|rosbag|serial|csv|broad|android`` and ``fusion calibrate-mag``: thin commands over
``logs.importers`` and ``fusion.calibrate``."""
from __future__ import annotations

import os
from pathlib import Path

from fusion.errors import ConfigError


def _output(args, src: str) -> str:
    out = Path(args.output)
    if not out.parent.exists():
        raise ConfigError(f"-o {out}: expected an existing output folder, got none at {out.parent}")
    if os.path.exists(src) and out.exists() and os.path.samefile(src, out):
        raise ConfigError(f"-o {out}: expected an output different from the input, got the input itself")
    if out.resolve() == Path(src).resolve():
        raise ConfigError(f"-o {out}: expected an output different from the input, got the input itself")
    return str(out)


def _site(args):
    from logs.importers import parse_site
    return parse_site(args.site) if args.site else None


def _finish(imported, out: str, src: str) -> int:
    from logs.importers import summary_lines, write_imported
    write_imported(out, imported, source_path=src)
    print("\n".join(summary_lines(imported, out)))
    return 0


def cmd_import_px4(args) -> int:
    from logs.importers.px4 import read_px4
    out = _output(args, args.log)
    return _finish(read_px4(args.log, start_utc=args.start_utc, site=_site(args)), out, args.log)


def cmd_import_rosbag(args) -> int:
    from logs.importers.rosbag import read_rosbag
    out = _output(args, args.bag)
    return _finish(read_rosbag(args.bag, imu_topic=args.imu_topic, mag_topic=args.mag_topic,
                               gnss_topic=args.gnss_topic, site=_site(args)), out, args.bag)


def cmd_import_serial(args) -> int:
    from logs.importers.serial import DEFAULT_SITE, read_serial
    out = _output(args, args.text)
    site = _site(args) or DEFAULT_SITE
    imp = read_serial(args.text, period_s=args.period, start_utc=args.start_utc, site=site,
                      mag_units=args.mag_units, gyro_z_fill_deg_s=args.gyro_z_fill)
    if not args.site:
        imp.record["site_source"] = "default: Mexico City 19.43, -99.13, 2240 m"
    return _finish(imp, out, args.text)


def cmd_import_csv(args) -> int:
    from logs.importers.csv import read_csv
    out = _output(args, args.file)
    return _finish(read_csv(args.file, args.columns, start_utc=args.start_utc, site=_site(args),
                            delimiter=args.delimiter), out, args.file)


def cmd_import_broad(args) -> int:
    from logs.importers.broad import BROAD_SITE, DEFAULT_START_UTC, read_broad
    out = _output(args, args.hdf5)
    trial = read_broad(args.hdf5, start_utc=args.start_utc or DEFAULT_START_UTC, site=_site(args) or BROAD_SITE)
    return _finish(trial.imported, out, args.hdf5)


def cmd_import_android(args) -> int:
    from logs.importers.android import INRIA_SITE, read_android
    out = _output(args, args.folder)
    trial = read_android(args.folder, gyro_file=args.gyro_file, mag_file=args.mag_file, site=_site(args) or INRIA_SITE,
                         truth=not args.no_truth)
    return _finish(trial.imported, out, args.folder)


def cmd_calibrate_mag(args) -> int:
    from fusion.calibrate import fit_mag_calibration
    from logs.calibration_json import save_mag_calibration
    from logs.reader import read_log
    meas = read_log(args.log, imu_topic=args.imu_topic, mag_topic=args.mag_topic, site=_site(args))
    cal = fit_mag_calibration(meas, model=args.model)
    src = Path(args.log)
    out = Path(args.output) if args.output else src.with_name(src.stem + ".magcal.json")
    save_mag_calibration(out, cal)
    ref = {"igrf": "|B_IGRF| along the log", "median": "the median |B| (no position in the log: scale arbitrary)"}
    print(f"magnetometer calibration of {src} ({cal.samples} samples, model {cal.model}, coverage {cal.coverage:.3f} "
          f"of 0.333)")
    print(f"  reference magnitude: {ref.get(cal.reference, cal.reference)}")
    print("  hard iron [uT]: [" + ", ".join(f"{v * 1e6:+.3f}" for v in cal.hard_iron_T) + "]")
    print("  soft iron inverse: " + "; ".join("[" + ", ".join(f"{v:+.4f}" for v in row) + "]" for row in cal.soft_iron_inv))
    print(f"  magnitude error RMS: {cal.residual_before_T * 1e9:.1f} nT before, {cal.residual_after_T * 1e9:.1f} nT after")
    print(f"output: {out}  (apply with: fusion run {src} --mag-calibration {out})")
    return 0


def add_parsers(sub) -> None:
    """``import`` (with px4, rosbag, serial, csv, broad, android) and ``calibrate-mag`` on the ``fusion`` parser."""
    imp = sub.add_parser("import", help="convert a PX4 ULog, ROS bag, serial text, CSV, BROAD trial or Android "
                         "recording to the log contract")
    isub = imp.add_subparsers(dest="source", metavar="SOURCE")
    imp.set_defaults(func=lambda args: (imp.print_help(), 0)[1])

    s = isub.add_parser("px4", help="PX4 ULog (sensor_combined, vehicle_magnetometer, GPS; EKF2 as /px4/* topics)")
    s.add_argument("log", help="the .ulg file")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--start-utc", default=None, help="UTC of the first sample (default: GPS time, else a UTC header)")
    s.add_argument("--site", default=None, help="LAT,LON,ALT_M when the log has no GPS fix")
    s.set_defaults(func=cmd_import_px4)

    s = isub.add_parser("rosbag", help="ROS 1 .bag or ROS 2 bag: Imu, MagneticField (and NavSatFix) by message type")
    s.add_argument("bag", help="a .bag file, a rosbag2 folder, or a ROS 2 .mcap / .db3")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--imu-topic", default=None)
    s.add_argument("--mag-topic", default=None)
    s.add_argument("--gnss-topic", default=None)
    s.add_argument("--site", default=None, help="LAT,LON,ALT_M written as the log's site (no NavSatFix)")
    s.set_defaults(func=cmd_import_rosbag)

    s = isub.add_parser("serial", help="the thesis firmware's serial text (mbed, HMC5883L counts, deg/s)")
    s.add_argument("text")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--period", type=float, default=0.05, help="seconds between lines (default 0.05)")
    s.add_argument("--start-utc", default=None, help="UTC of the first line (default 2026-06-01T00:00:00Z, recorded)")
    s.add_argument("--site", default=None, help="LAT,LON,ALT_M (default Mexico City 19.43,-99.13,2240, recorded)")
    s.add_argument("--mag-units", default="counts", choices=["counts", "mG"],
                   help="counts: HMC5883L raw counts at 1090 LSB/gauss (the firmware's values); mG: as labelled")
    s.add_argument("--gyro-z-fill", type=float, default=None, metavar="DEG_S",
                   help="value for the z rate the firmware prints as 'f' (default: NaN, which the estimators refuse)")
    s.set_defaults(func=cmd_import_serial)

    s = isub.add_parser("csv", help="delimited text with explicit units per column")
    s.add_argument("file")
    s.add_argument("--columns", required=True,
                   help="NAME:UNIT per column in order, e.g. t:s,gx:rad/s,gy:rad/s,gz:rad/s,mx:uT,my:uT,mz:uT "
                        "(optional ax,ay,az; '-' skips a column)")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--start-utc", default=None, help="UTC of t = 0 for relative times (default 2026-06-01T00:00:00Z)")
    s.add_argument("--site", default=None, help="LAT,LON,ALT_M")
    s.add_argument("--delimiter", default=None, help="default: detected (',', ';', tab or whitespace)")
    s.set_defaults(func=cmd_import_csv)

    s = isub.add_parser("broad", help="a BROAD benchmark trial (HDF5) with its optical truth")
    s.add_argument("hdf5")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--start-utc", default=None, help="default 2020-01-01T00:00:00Z (the files carry no date)")
    s.add_argument("--site", default=None, help="default: the BROAD lab, TU Berlin 52.5167,13.3233,80")
    s.set_defaults(func=cmd_import_broad)

    s = isub.add_parser("android", help="an Android phone recording (Inria smartphone-benchmark folder), with its "
                                        "Qualisys truth when qualisys.mat is there")
    s.add_argument("folder", help="the trial folder (gyroscope.txt, accelerometer.txt, magnetometer*.txt, "
                                  "record.properties, timeAlignment.txt[, qualisys.mat])")
    s.add_argument("-o", "--output", required=True)
    s.add_argument("--gyro-file", default="uncalibrated", choices=["uncalibrated", "calibrated"],
                   help="uncalibrated (default): gyroscope.txt, the estimator finds the bias (the OS's estimate is "
                        "kept as /android/gyro_bias); calibrated: gyroscope-calibrated.txt, the OS's bias removed")
    s.add_argument("--mag-file", default="calibrated", choices=["calibrated", "uncalibrated"],
                   help="calibrated (default): magnetometer-calibrated.txt, the phone's hard iron (~400 uT) removed "
                        "by the OS; uncalibrated: magnetometer.txt as the sensor gave it")
    s.add_argument("--site", default=None, help="default: Inria Grenoble 45.187778,5.726945,200")
    s.add_argument("--no-truth", action="store_true", help="do not read qualisys.mat")
    s.set_defaults(func=cmd_import_android)

    s = sub.add_parser("calibrate-mag", help="hard- and soft-iron magnetometer calibration from a log (attitude-free)")
    s.add_argument("log")
    s.add_argument("-o", "--output", default=None, help="CAL.json (default: <stem>.magcal.json beside the log)")
    s.add_argument("--model", default="auto", choices=["auto", "full", "hard-iron"],
                   help="full: offset + symmetric soft-iron matrix; hard-iron: offset + one scale (auto: by coverage)")
    s.add_argument("--site", default=None, help="LAT,LON,ALT_M for |B_IGRF| when the log has no position")
    s.add_argument("--imu-topic", default=None)
    s.add_argument("--mag-topic", default=None)
    s.set_defaults(func=cmd_calibrate_mag)
