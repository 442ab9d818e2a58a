"""Resident memory of ``fusion live`` on a long simulated stream at ``--speed max``.

Runs the simulated orbit stream (``fusion.live.OrbitStream``) through ``fusion.live.LiveSession``
exactly as ``fusion live --speed max --duration <hours * 3600>`` does (without the dashboard), and
prints the process RSS (psutil) at every simulated hour, with the update latency so far, then the
ratio of the last sample to the first. In fixed-lag mode the ratio should stay near 1: the stream's
problem forgets old rows, the smoother marginalises old keys and the statistics are fixed-size.

    .venv/bin/python benchmarks/bench_live_memory.py                 # six hours, fixed-lag (a few minutes)
    .venv/bin/python benchmarks/bench_live_memory.py --hours 1 --estimator isam2

Not part of the tests.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import psutil  # noqa: E402

from fusion import live  # noqa: E402
from fusion.estimators import config_from_profiles  # noqa: E402
from fusion.sensors import get_gyro_profile, get_mag_profile  # noqa: E402

MIB = 1024.0 * 1024.0


class RssSampler:
    """A LiveSession sink: one RSS sample each time the stream passes a whole simulated hour."""

    def __init__(self, every_s: float = 3600.0):
        self.proc = psutil.Process()
        self.every_s = every_s
        self.next_s = every_s
        self.samples: list[tuple[float, float, int, float, float, float]] = []
        self.wall0 = time.perf_counter()

    def on_update(self, upd, session) -> None:
        pass

    def on_tick(self, session) -> None:
        if session.stream_s < self.next_s:
            return
        self.next_s += self.every_s
        rss = self.proc.memory_info().rss / MIB
        lat = session.latency
        self.samples.append((session.stream_s / 3600.0, rss, session.updates, time.perf_counter() - self.wall0,
                             lat.percentile_s(50) * 1e3, lat.percentile_s(99) * 1e3))
        h, rss, n, wall, p50, p99 = self.samples[-1]
        print(f"{h:6.2f} h  RSS {rss:8.1f} MiB  updates {n:7d}  wall {wall:7.1f} s  "
              f"latency p50 {p50:5.2f} ms  p99 {p99:6.2f} ms", flush=True)

    def close(self) -> None:
        pass


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", type=float, default=6.0, help="simulated hours (default 6)")
    ap.add_argument("--estimator", default="fixed-lag", choices=list(live.LIVE_ESTIMATORS))
    ap.add_argument("--lag", type=float, default=30.0, help="fixed-lag window, s (default 30)")
    ap.add_argument("--keyframe-dt", type=float, default=1.0, help="keyframe spacing, s (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    source = live.OrbitStream(seed=args.seed)
    config = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), 100.0, frame="eci",
                                  lag_s=args.lag, keyframe_dt_s=args.keyframe_dt)
    sampler = RssSampler()
    print(f"bench_live_memory: {source.description}, {args.estimator}, lag {args.lag:g} s, keyframes every "
          f"{args.keyframe_dt:g} s, {args.hours:g} simulated hours at --speed max", flush=True)
    print(f"  0.00 h  RSS {psutil.Process().memory_info().rss / MIB:8.1f} MiB  (before the stream)", flush=True)
    session = live.LiveSession(source, config, live.LiveOptions(speed=None, duration_s=args.hours * 3600.0,
                                                                estimator=args.estimator), sinks=[sampler])
    summary = session.run()
    print(summary.format())
    if len(sampler.samples) >= 2:
        first, last = sampler.samples[0][1], sampler.samples[-1][1]
        print(f"RSS last / first (hour {sampler.samples[-1][0]:.0f} / hour {sampler.samples[0][0]:.0f}): "
              f"{last:.1f} / {first:.1f} MiB = {last / first:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
