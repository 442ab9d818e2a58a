"""``fusion simulate``: a simulated log with truth (``fusion.simulate``)."""
from __future__ import annotations

from pathlib import Path

from fusion.cli.options import orbit_arg
from fusion.errors import ConfigError


def cmd_simulate(args) -> int:
    from fusion.sensors import get_gyro_profile, get_mag_profile
    from fusion.simulate.scenarios import DEFAULT_PROFILES, scenario_metadata, simulate
    from logs.writer import write_log
    out = Path(args.output)
    if not out.parent.exists():
        raise ConfigError(f"-o {out}: expected an existing output folder, got none at {out.parent}")
    tle = orbit_arg(args)
    dg, dm = DEFAULT_PROFILES.get(args.scenario, ("mpu6050", "hmc5883l"))
    gp, mp = get_gyro_profile(args.gyro or dg), get_mag_profile(args.mag or dm)
    if args.noise:                 # --noise NOISE.yaml: the characterised numbers replace the profile's
        from fusion.noise_file import read_noise_file
        nm = read_noise_file(args.noise)
        gp, mp = nm.apply_to_gyro_profile(gp), nm.apply_to_mag_profile(mp)
    kw = dict(duration_s=args.duration, seed=args.seed, gyro_rate_hz=args.gyro_rate, mag_rate_hz=args.mag_rate,
              gyro_profile=gp, mag_profile=mp)
    if tle is not None:
        kw["tle"] = tle
    if args.site:
        from fusion.frames import parse_site
        kw["site"] = parse_site(args.site)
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


def add_parser(sub) -> None:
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
