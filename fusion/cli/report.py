"""``fusion report`` (one self-contained HTML page of a fused MCAP) and ``fusion layout`` (the Foxglove
layout for fused files and the live stream)."""
from __future__ import annotations

from pathlib import Path

from fusion.cli.options import resolve_setup, site_of
from fusion.errors import ConfigError


def cmd_report(args) -> int:
    from fusion.html_report import write_report
    from logs.mcap_walk import scan_mcap
    from logs.reader import read_log
    src = Path(args.log)
    out = Path(args.output) if args.output else src.with_suffix(".html")
    if out.resolve() == src.resolve():
        raise ConfigError(f"-o {out}: expected an output other than the input, got the input itself")
    if not out.parent.exists():
        raise ConfigError(f"-o {out}: expected an existing output folder, got none at {out.parent}")
    scan = scan_mcap(str(src))                     # walked once: the estimate, the input copy, the metadata
    meas = read_log(str(src), scan=scan, site=site_of(args))     # --site: for an input that carries none
    config = resolve_setup(meas, args).config
    print(f"report: {write_report(str(src), str(out), config, scan=scan, meas=meas)}")
    return 0


def cmd_layout(args) -> int:
    import json

    from fusion.atomic import atomic_write_text
    from fusion.foxglove_layout import layout
    atomic_write_text(args.output, json.dumps(layout(args.frame), indent=2) + "\n")
    print(f"layout: {args.output}")
    return 0


def add_parsers(sub) -> None:
    s = sub.add_parser("report", help="one self-contained HTML page of a fused MCAP (summary, plots, provenance)")
    s.add_argument("log", metavar="FUSED.mcap")
    s.add_argument("-o", "--output", default=None, help="default: <stem>.html beside the input")
    s.add_argument("--site", default=None, help="LAT,LON,ALT_M when the input carries none")
    s.add_argument("--gyro", default=None)
    s.add_argument("--mag", default=None)
    s.add_argument("--frame", default=None, choices=["eci", "ned", "enu"])
    s.set_defaults(func=cmd_report)

    s = sub.add_parser("layout", help="write a Foxglove layout (3D panel + bias, sigma, residual, error plots) for fused MCAPs and the live stream")
    s.add_argument("-o", "--output", default="satfusion-layout.json")
    s.add_argument("--frame", default="eci", choices=["eci", "ned", "enu"], help="the reference frame the 3D panel follows")
    s.set_defaults(func=cmd_layout)
