"""``fusion characterize``: Allan deviation of a static log, written as the noise file for ``--noise``."""
from __future__ import annotations

from pathlib import Path


def cmd_characterize(args) -> int:
    from fusion.characterize import characterize, format_characterization
    from logs.noise_yaml import write_noise_file
    from fusion.report import emit_json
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
        emit_json(results if len(results) > 1 else results[0], args.json)
    return 0


def add_parser(sub) -> None:
    s = sub.add_parser("characterize", help="Allan deviation of a static log -> the noise model (Kalibr names)")
    s.add_argument("log")
    s.add_argument("--channel", default="gyro", choices=["gyro", "mag", "both"])
    s.add_argument("--plot", default=None, metavar="FILE.png")
    s.add_argument("--out", default=None, metavar="NOISE.yaml", help="write the noise file for run/simulate --noise")
    s.add_argument("--json", default=None, metavar="FILE")
    s.add_argument("--imu-topic", default=None)
    s.add_argument("--mag-topic", default=None)
    s.set_defaults(func=cmd_characterize)
