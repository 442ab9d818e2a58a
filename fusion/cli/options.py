"""The estimating commands' flags and the one place they become ``RunOptions`` (``run_options``)."""
from __future__ import annotations

import argparse
import os
from pathlib import Path

from fusion.cli.common import print_warnings


def add_estimation_options(s) -> None:
    """Options shared by the commands that estimate (run, compare)."""
    s.add_argument("--site", default=None, help="LAT,LON,ALT_M for the reference field (ground tests)")
    s.add_argument("--tle", default=None, metavar="TLE",
                   help="the orbit (a file with its two TLE lines, or 'LINE1|LINE2') for the reference field along it: "
                        "a log that carries no orbit (another simulator's), or to replace the log's own")
    s.add_argument("--frame", default=None, choices=["eci", "ned", "enu"], help="reference frame (default from the log)")
    s.add_argument("--imu-topic", default=None)
    s.add_argument("--mag-topic", default=None)
    s.add_argument("--gyro", default=None, help="gyro profile for the noise model (default: the log's, else mpu6050)")
    s.add_argument("--mag", default=None, help="magnetometer profile (default: the log's, else hmc5883l)")
    s.add_argument("--keyframe-dt", type=float, default=None, help="keyframe spacing, s (default 1)")
    s.add_argument("--lag", type=float, default=None, help="fixed-lag window, s (default 10; 30 for a gyro the log does not name, without gravity)")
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
    s.add_argument("--gyro-calibration", default=None, choices=["auto", "on", "off"],
                   help="gyro scale-factor / cross-axis state in the graph (a Python factor per keyframe): auto "
                        "(default: on when the motion leaves more attitude error a keyframe than the aiding corrects), on, off (README 'Gyro calibration')")
    s.add_argument("--gyro-time-offset", default=None, action=argparse.BooleanOptionalAction,
                   help="with the calibration state, also estimate the gyro-magnetometer time offset (default: "
                        "for a gyro the log names no profile for)")
    s.add_argument("--mag-calibration", default=None, metavar="CAL.json",
                   help="apply a hard/soft-iron calibration (from `fusion calibrate-mag`) to the magnetometer")
    s.add_argument("--declination", type=float, default=None, metavar="DEG",
                   help="ned/enu: rotate the IGRF field to this declination (0: a magnetic-north frame)")
    s.add_argument("--no-gravity", action="store_true",
                   help="do not use the accelerometer's gravity direction (ground logs use it by default)")
    s.add_argument("--noise-from-log", action="store_true",
                   help="gyro white noise from the log's rest phases and a magnetometer sigma from its field "
                        "disturbance (fusion.calibrate.real_sensor_noise), instead of the sensor profiles")


def run_options(args):
    """The RunOptions of a command's flags: the one place a Namespace becomes options (a command without
    a flag leaves its field unsaid)."""
    from fusion.estimators.setup import RunOptions
    return RunOptions(frame=getattr(args, "frame", None), gyro_profile=getattr(args, "gyro", None),
                      mag_profile=getattr(args, "mag", None), noise_file=getattr(args, "noise", None),
                      noise_from_log=bool(getattr(args, "noise_from_log", False)),
                      keyframe_dt_s=getattr(args, "keyframe_dt", None) or None, lag_s=getattr(args, "lag", None) or None,
                      keyframe_max_angle_deg=getattr(args, "keyframe_max_angle", None),
                      mag_model=getattr(args, "mag_model", None), hard_iron=bool(getattr(args, "hard_iron", False)),
                      declination_deg=getattr(args, "declination", None),
                      gravity=not bool(getattr(args, "no_gravity", False)),
                      field_model=getattr(args, "field_model", None) or "auto",
                      gyro_calibration=getattr(args, "gyro_calibration", None) or "auto",
                      gyro_time_offset=getattr(args, "gyro_time_offset", None))


def orbit_of(tle: str):
    """``--tle`` (a file with two TLE lines, or 'LINE1|LINE2') as an Orbit."""
    from fusion.errors import ConfigError
    from fusion.types import Orbit
    lines = Path(tle).read_text().strip().splitlines() if os.path.exists(tle) else tle.split("|")
    lines = [ln.rstrip() for ln in lines if ln.startswith(("1 ", "2 "))]
    if len(lines) != 2:
        raise ConfigError(f"--tle: expected a file (or 'LINE1|LINE2') with two TLE lines, got {len(lines)} lines")
    return Orbit(lines[0], lines[1])


def orbit_arg(args):
    """``--tle`` as an Orbit (None when not given)."""
    return orbit_of(args.tle) if getattr(args, "tle", None) else None


def site_of(args):
    """``--site`` as a Site (None when not given)."""
    from fusion.frames import parse_site
    return parse_site(args.site) if getattr(args, "site", None) else None


def read_for_run(args):
    """The log of ``run`` / ``compare`` (with ``--mag-calibration`` applied)."""
    from fusion import api
    return api.read_log(args.log, site=site_of(args), orbit=orbit_arg(args), imu_topic=args.imu_topic,
                        mag_topic=args.mag_topic, mag_calibration=getattr(args, "mag_calibration", None))


def resolve_setup(meas, args):
    """``fusion.estimators.setup.resolve`` of the log and the flags; its warnings printed once here."""
    from fusion.estimators.setup import resolve
    setup = resolve(meas, run_options(args))
    print_warnings(setup.warnings)
    return setup
