"""``fusion live``: the incremental estimators on a log replay, a simulated orbit stream or a board on a
serial port, with a dashboard and an optional Foxglove stream (the engine: ``fusion.live``)."""
from __future__ import annotations

import math
import os
import signal
import sys
import threading
from typing import Optional

from fusion.cli.common import print_warnings
from fusion.cli.options import orbit_arg, run_options, site_of
from fusion.errors import ConfigError

def parse_speed(text: str) -> Optional[float]:
    """``--speed``: a factor > 0, or None for 'max'."""
    if str(text).lower() == "max":
        return None
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(f"--speed: expected a factor > 0 (e.g. 1, 10) or 'max', got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise ConfigError(f"--speed: expected a factor > 0 (e.g. 1, 10) or 'max', got {text!r}")
    return v


def install_signal_handlers(stop) -> dict:
    """SIGINT / SIGTERM request a clean stop (main thread only); returns the previous handlers."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {}

    def handler(signum, _frame):
        if stop.count >= 2:                 # a third request: give up at once
            raise KeyboardInterrupt
        stop.request(signal.Signals(signum).name)

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    return previous


def _serial_options(args):
    """``--serial`` and its options (None without ``--serial``); the flags that contradict a port fail here."""
    if not args.serial:
        return None
    from fusion.live.serial import SerialOptions
    if args.log:
        raise ConfigError(f"--serial {args.serial}: expected either a log to replay or a serial port, got both "
                          f"({args.log})")
    if str(args.speed) not in ("1", "1.0"):
        raise ConfigError(f"--speed: a serial port runs in real time, expected 1 (the default), got {args.speed!r}")
    return SerialOptions(port=args.serial, baud=args.baud, line_format=args.line_format, period_s=args.period,
                         gyro_z_fill_deg_s=args.gyro_z_fill, mag_units=args.mag_units)


def cmd_live(args) -> int:
    """``fusion live``: see ``fusion.live``'s docstring."""
    from fusion.live import (BODY_FRAME, TRUTH_BODY_FRAME, FoxglovePublisher, LiveOptions, LiveSession,
                             PlainDashboard, RichDashboard, StopRequest, open_source)
    stop = StopRequest()
    previous = install_signal_handlers(stop)
    sinks = []                               # dashboards and the server, closed on every path
    try:
        options = LiveOptions(speed=parse_speed(args.speed), duration_s=args.duration, estimator=args.estimator)
        if args.record and args.log and os.path.exists(args.record) and os.path.samefile(args.record, args.log):
            raise ConfigError(f"--record {args.record}: expected an output other than the input log, got the input itself")
        source, setup, recorder_class, source_sinks = open_source(
            args.log, run_options(args), serial=_serial_options(args), seed=args.seed, site=site_of(args),
            warn=lambda w: print_warnings([w]), orbit=orbit_arg(args))
        config = setup.config
        recorder = recorder_class(args.record, f"{options.estimator} (live)", config.frame) if args.record else None
        dash = RichDashboard() if sys.stdout.isatty() else PlainDashboard()
        sinks.append(dash)
        speed = "max" if options.speed is None else f"{options.speed:g}x"
        dash.note(f"fusion live: {source.description} at {speed}, {options.estimator}, frame {config.frame}, "
                  f"keyframes every {config.keyframe_dt_s:g} s"
                  + (f", lag {config.lag_s:g} s" if options.estimator == "fixed-lag" else "")
                  + ("" if options.duration_s is None else f", for {options.duration_s:g} s")
                  + "; Ctrl-C stops")
        if args.foxglove:
            fox = FoxglovePublisher(args.host, args.port, config.frame, truth=source.has_truth)
            sinks.append(fox)
            dash.note(f"Foxglove: {fox.url} (Foxglove app -> Open connection -> Foxglove WebSocket; 3D panel, "
                      f"display frame {config.frame}, frames {BODY_FRAME!r}"
                      + (f" and {TRUTH_BODY_FRAME!r}" if source.has_truth else "") + ")")
        session = LiveSession(source, config, options, sinks + source_sinks + ([recorder] if recorder is not None else []),
                              stop=stop, reader_dropped={})
        summary = session.run()
        for s in sinks:
            s.close()
        sinks = []
        if recorder is not None:
            summary.record = recorder.close()
            summary.record_epochs = recorder.epochs if summary.record else 0
            if summary.record is None:
                print(f"--record {args.record}: nothing written, no estimate yet (stopped before the first keyframe)",
                      flush=True)
        print(summary.format(), flush=True)
        for line in source.summary_lines() if hasattr(source, "summary_lines") else []:
            print(line, flush=True)
        return 0
    finally:
        for s in sinks:                      # an error path: release the server and the terminal (no record)
            try:
                s.close()
            except Exception:
                pass
        for sig, h in previous.items():
            signal.signal(sig, h)


def add_parser(sub) -> None:
    from fusion.defaults import DEFAULT_BAUD, DEFAULT_HOST, DEFAULT_PERIOD_S, DEFAULT_PORT, LIVE_ESTIMATORS
    s = sub.add_parser(
        "live", help="real-time estimation of a log replay or a simulated orbit stream, with a dashboard "
                     "and an optional Foxglove stream",
        description="Replays LOG (or, without one, streams the simulator's orbit scenario until stopped) "
                    "and runs the fixed-lag or iSAM2 estimator incrementally. Magnetometer epochs are "
                    "batched per keyframe (--keyframe-dt, default 1 s; 0.1 s updates on every 10 Hz "
                    "epoch where the machine keeps up). Ctrl-C stops cleanly.")
    s.add_argument("log", nargs="?", default=None, help="MCAP log to replay (default: simulated orbit stream)")
    s.add_argument("--speed", default="1", help="replay speed, x real time, or 'max' (default 1)")
    s.add_argument("--estimator", default="fixed-lag", choices=list(LIVE_ESTIMATORS),
                   help="fixed-lag (bounded memory, default) | isam2 (full history: grows)")
    s.add_argument("--lag", type=float, default=None, help="fixed-lag window, s (default 10; 30 for a gyro the log does not name, without gravity)")
    s.add_argument("--keyframe-dt", type=float, default=None,
                   help="keyframe spacing, s (default 1; the magnetometer period gives an update per epoch)")
    s.add_argument("--duration", type=float, default=None, help="stop after S seconds of stream")
    s.add_argument("--record", default=None, metavar="OUT.mcap",
                   help="write the estimates (the fused topics, atomically) when the stream ends or is stopped")
    s.add_argument("--foxglove", action="store_true", help="serve a Foxglove WebSocket stream")
    s.add_argument("--host", default=DEFAULT_HOST, help=f"Foxglove server address (default {DEFAULT_HOST})")
    s.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"Foxglove server port (default {DEFAULT_PORT})")
    s.add_argument("--seed", type=int, default=0, help="simulated stream: scenario seed (default 0)")
    s.add_argument("--site", default=None, help="LAT,LON,ALT_M for the reference field of a ground log without one")
    s.add_argument("--tle", default=None, metavar="TLE",
                   help="the orbit of a log that carries none (a file with its two TLE lines, or 'LINE1|LINE2')")
    s.add_argument("--frame", default=None, choices=["eci", "ned", "enu"], help="reference frame (default from the log)")
    s.add_argument("--gyro", default=None, help="gyro profile (default: the log's, else mpu6050)")
    s.add_argument("--mag", default=None, help="magnetometer profile (default: the log's, else hmc5883l)")
    # a board on a serial port (fusion/live/serial.py)
    s.add_argument("--serial", default=None, metavar="PORT",
                   help="read a board's lines from a serial port (e.g. /dev/ttyACM0) instead of a log; needs --site")
    s.add_argument("--baud", type=int, default=DEFAULT_BAUD, help=f"serial baud rate (default {DEFAULT_BAUD}, the thesis firmware's)")
    s.add_argument("--format", default="thesis", choices=["thesis", "csv"], dest="line_format",
                   help="line format: thesis (the firmware's printf) | csv (a header naming columns and units)")
    s.add_argument("--period", type=float, default=DEFAULT_PERIOD_S,
                   help=f"the firmware's line period, s, checked against the arrivals (default {DEFAULT_PERIOD_S:g})")
    s.add_argument("--gyro-z-fill", type=float, default=None, metavar="DEG_S",
                   help="thesis lines: the z rate to write for the firmware's 'Z: f' (e.g. 0: no rotation about z)")
    s.add_argument("--mag-units", default="counts", choices=["counts", "mG"],
                   help="thesis lines: the magnetometer values are HMC5883L counts (default) or mG as labelled")
    s.set_defaults(func=cmd_live)
