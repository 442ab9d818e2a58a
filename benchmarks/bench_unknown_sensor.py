"""Logs that name no sensor against the same logs with the true profile (issue #16's "simulated logs that name
no profile" row): for each gyro profile that is not the thesis's, in orbit and in the handheld scenario.

    .venv/bin/python benchmarks/bench_unknown_sensor.py            # orbit hour, handheld 300 s, seed 1
    .venv/bin/python benchmarks/bench_unknown_sensor.py --quick    # orbit 600 s, handheld 60 s

Each log is simulated twice with the same seed (``simulate(..., anonymous=True)`` drops only the
``sensor_profile`` metadata: the samples are identical, tests/test_handheld.py) and run through
``fusion.api.estimate`` (what ``fusion run`` does) with defaults: isam2, frame ``eci`` in orbit, ``enu`` on the
ground (the handheld truth's frame). Attitude RMS at every gyro sample after the first quarter
(``accuracy_per_sample``), its per-axis split (the handheld's third axis is heading, which a building's field
holds to its heading reference sigma in both runs), the NEES, and the model numbers the unnamed run used for
the bias random walk (with its source); then the filters on the same logs (fixed-lag, the MEKF: RMS named /
unnamed and the unnamed run's NEES). ``bmi160`` runs at 200 Hz in orbit (its 74.6 Hz low-pass needs it).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
sys.path.insert(0, os.path.dirname(HERE))

import numpy as np  # noqa: E402

from common import fmt, load_average, machine, md_table  # noqa: E402

PROFILES = ("bmi160", "fog-tactical", "mems-nodlpf")


def _run(scenario: str, gyro: str, duration_s: float, seed: int, anonymous: bool) -> dict:
    from fusion.api import estimate
    from fusion.simulate import simulate
    kw = {"gyro_rate_hz": 200.0} if (gyro == "bmi160" and scenario == "orbit") else {}
    meas = simulate(scenario, duration_s=duration_s, seed=seed, gyro_profile=gyro, anonymous=anonymous, **kw)
    frame = {} if scenario == "orbit" else {"frame": "enu"}
    t0 = time.perf_counter()
    run = estimate(meas, "isam2", check=False, **frame)
    wall = time.perf_counter() - t0
    acc = run.summary["accuracy_per_sample"]
    rw = next(m for m in run.setup.model if m.name == "gyro_bias_random_walk")
    out = {"rms": acc["attitude_rms_deg"], "axes": acc["attitude_rms_per_axis_deg"], "nees": acc["nees_mean"],
           "band": acc.get("nees_band95"),
           "rw": float(rw.value), "rw_src": rw.source.split(":")[0], "wall": wall}
    for name in ("fixed-lag", "mekf"):     # the filters: where a wide prior or a small walk went wrong before
        a = estimate(meas, name, check=False, **frame).summary["accuracy_per_sample"]
        out[name] = (a["attitude_rms_deg"], a["nees_mean"])
    return out


def _band(r: dict) -> str:
    """The unnamed run's NEES band (fusion.metrics: the chi-square band of its effective sample count), and
    whether its NEES is inside: the issue's 'NEES inside its 95 % band'."""
    b = r.get("band")
    if not b:
        return "-"
    where = "inside" if b[0] <= r["nees"] <= b[1] else ("OUTSIDE (too small a covariance)" if r["nees"] > b[1]
                                                         else "OUTSIDE (too large)")
    return f"{b[0]:.2f}-{b[1]:.2f}: {where}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--orbit-s", type=float, default=3600.0)
    ap.add_argument("--handheld-s", type=float, default=300.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="orbit 600 s, handheld 60 s")
    args = ap.parse_args(argv)
    if args.quick:
        args.orbit_s, args.handheld_s = 600.0, 60.0
    print("## Logs that name no sensor against the true profile\n")
    print(f"Machine: {machine()}. Load average at the start: {load_average()}.\n")
    print(f"Orbit {args.orbit_s:.0f} s (100 Hz gyro, bmi160 200 Hz; 10 Hz magnetometer), handheld walk "
          f"{args.handheld_s:.0f} s (200 / 50 Hz), seed {args.seed}; isam2 with defaults (`fusion.api.estimate`). "
          "`ratio` = unnamed RMS / named RMS (the issue's goal: <= 1.2). Axes: reference-frame RMS per axis "
          "(eci x/y/z in orbit; e/n/u on the ground, where u is heading).\n")
    rows = []
    for scenario, dur in (("orbit", args.orbit_s), ("handheld", args.handheld_s)):
        for gyro in PROFILES:
            named = _run(scenario, gyro, dur, args.seed, False)
            anon = _run(scenario, gyro, dur, args.seed, True)
            rows.append((scenario, f"`{gyro}`", fmt(named["rms"], ".4f"), fmt(anon["rms"], ".4f"),
                         fmt(anon["rms"] / named["rms"], ".2f"),
                         " / ".join(fmt(x, ".3f") for x in named["axes"]), " / ".join(fmt(x, ".3f") for x in anon["axes"]),
                         f"{fmt(named['nees'], '.2f')} / {fmt(anon['nees'], '.2f')}",
                         _band(anon),
                         f"{named['rw']:.1e} / {anon['rw']:.1e} ({anon['rw_src']})",
                         f"{fmt(named['wall'], '.1f')} / {fmt(anon['wall'], '.1f')}")
                        + tuple(f"{fmt(named[e][0], '.4f')} / {fmt(anon[e][0], '.4f')} ({fmt(anon[e][1], '.1f')})"
                                for e in ("fixed-lag", "mekf")))
            print(f"  {scenario} {gyro}: named {named['rms']:.4f}, unnamed {anon['rms']:.4f} deg", file=sys.stderr)
    print(md_table(["scenario", "gyro", "named RMS deg", "unnamed RMS deg", "ratio", "named axes deg",
                    "unnamed axes deg", "NEES named / unnamed", "unnamed NEES 95 % band for the run",
                    "bias RW named / unnamed (source)",
                    "isam2 wall s named / unnamed", "fixed-lag RMS deg named / unnamed (NEES)",
                    "mekf RMS deg named / unnamed (NEES)"], rows, "llrrrllrlllll"))
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
