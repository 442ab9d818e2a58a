"""``fusion info`` (a log's topics, rates, gaps and units) and ``fusion field`` (IGRF-14 at a point)."""
from __future__ import annotations

from fusion.cli.common import parse_date_ns, print_json, table
from fusion.errors import ConfigError


def cmd_info(args) -> int:
    from logs.info import format_info, log_info
    info = log_info(args.log)
    if args.json:
        print_json(info)
    else:
        print(format_info(info))
    return 0


def cmd_field(args) -> int:
    from fusion.field import field_summary
    t_ns = parse_date_ns(args.date)
    if not -90 <= args.lat <= 90:
        raise ConfigError(f"--lat: expected degrees in [-90, 90], got {args.lat}")
    s = field_summary(args.lat, args.lon, args.alt_km * 1000.0, t_ns)
    if args.json:
        print_json(s.as_dict())
        return 0
    print(table(f"IGRF-14 at lat {args.lat:.4f} deg, lon {args.lon:.4f} deg, alt {args.alt_km:.3f} km, {args.date}", [
        ("north", f"{s.north_nT:12.1f} nT"), ("east", f"{s.east_nT:12.1f} nT"), ("down", f"{s.down_nT:12.1f} nT"),
        ("total", f"{s.total_nT:12.1f} nT"), ("inclination", f"{s.inclination_deg:12.4f} deg"),
        ("declination", f"{s.declination_deg:12.4f} deg")]))
    return 0


def add_parsers(sub) -> None:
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
