"""The ``fusion`` command: argument parsing, progress and printing over the rooms of the package, one
module per command (``info`` and ``field``, ``simulate``, ``run``, ``compare``, ``characterize``, ``live``,
``report`` and ``layout``, ``import`` and ``calibrate-mag``, ``campaign`` and ``batch``). argparse lives
only here; the flags become ``RunOptions`` in one place (``fusion.cli.options.run_options``).

Every deliberate failure is a ``FusionError`` printed as one line ``error: ...`` with exit status 2;
an unexpected exception prints one line too (exit 3) unless ``--debug`` asks for the traceback.
Building the parser imports no numerical library (``fusion --help`` stays fast).
"""
from __future__ import annotations

import argparse
import sys

from fusion.errors import FusionError


def build_parser() -> argparse.ArgumentParser:
    from fusion.cli import campaign, characterize, compare, imports, info, live, report, run, simulate, thesis
    p = argparse.ArgumentParser(prog="fusion", description="Gyro + magnetometer attitude and gyro-drift estimation "
                                "in a GTSAM factor graph against IGRF-14.")
    p.add_argument("--debug", action="store_true", help="show a traceback on errors")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    info.add_parsers(sub)
    simulate.add_parser(sub)
    run.add_parser(sub)
    compare.add_parser(sub)
    characterize.add_parser(sub)
    thesis.add_parser(sub)
    live.add_parser(sub)
    report.add_parsers(sub)
    imports.add_parsers(sub)
    campaign.add_parsers(sub)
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
