"""MEKF speed: one simulated hour of orbit (100 Hz gyro, 10 Hz magnetometer), seconds per simulated hour.

Target (issue): the filter on one hour in <= 0.45 s. Every row is measured in this run and compared with
the numpy loop measured in the same run (the baseline; ``ratio`` = baseline time / row time).

Rows:
- numpy loop: ``MEKFConfig(use_numba=False)``, the fallback when numba is absent;
- numba, first call: includes loading the compiled kernels from numba's cache (or compiling them,
  ~5-10 s, the first time after an edit);
- numba, warm: best of ``--repeats`` calls; the number the target is about;
- numba, one start: ``n_hypotheses=1`` (no bank), the bare per-sample cost;
- end to end: ``estimate_mekf`` including ``build_problem`` (the IGRF reference field at every
  magnetometer epoch, which every estimator pays).

Usage: ``python benchmarks/bench_mekf.py [--duration 3600] [--seed 1] [--repeats 3] [--skip-numpy]``
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from fusion.estimators import config_from_profiles  # noqa: E402
from fusion.estimators import mekf  # noqa: E402
from fusion.estimators.problem import build_problem  # noqa: E402
from fusion.sensors import get_gyro_profile, get_mag_profile  # noqa: E402
from fusion.simulate.scenarios import simulate  # noqa: E402

TARGET_S_PER_H = 0.45


def _timed(fn, repeats: int = 1):
    best, out = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return best, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="simulated seconds (default 3600)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3, help="best of N for the warm numba rows")
    ap.add_argument("--skip-numpy", action="store_true", help="no numpy baseline (ratios then vs numba warm)")
    args = ap.parse_args(argv)

    meas = simulate("orbit", duration_s=args.duration, seed=args.seed)
    rate_hz = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
    cfg = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), rate_hz, frame="eci")
    t_prob, prob = _timed(lambda: build_problem(meas, cfg))
    hours = args.duration / 3600.0
    print(f"orbit seed {args.seed}: {args.duration:.0f} s, {len(prob.gyro_t_ns)} gyro samples ({rate_hz:.0f} Hz), "
          f"{len(prob.mag_t_ns)} magnetometer updates; numba {'yes' if mekf.HAVE_NUMBA else 'NOT installed'}")

    rows = []
    if not args.skip_numpy:
        t, est = _timed(lambda: mekf.run_mekf(prob, meas, cfg, options=mekf.MEKFConfig(use_numba=False)))
        rows.append(("numpy loop (baseline)", t, est))
    if mekf.HAVE_NUMBA:
        t, est = _timed(lambda: mekf.run_mekf(prob, meas, cfg))
        rows.append(("numba, first call (cache load)", t, est))
        t, est = _timed(lambda: mekf.run_mekf(prob, meas, cfg), args.repeats)
        rows.append(("numba, warm (best of %d)" % args.repeats, t, est))
        t, est = _timed(lambda: mekf.run_mekf(prob, meas, cfg, options=mekf.MEKFConfig(n_hypotheses=1)),
                        args.repeats)
        rows.append(("numba, one start (no bank)", t, est))
        t, est = _timed(lambda: mekf.estimate_mekf(meas, cfg), 1)
        rows.append(("end to end (+ IGRF reference field)", t, est))
    base = rows[0][1] if rows else float("nan")
    print(f"{'implementation':40s} {'time_s':>9s} {'s_per_sim_h':>12s} {'ratio':>8s} {'converge_s':>11s}")
    for name, t, est in rows:
        conv = est.diagnostics.get("converge_time_s")
        conv_s = f"{conv:.1f}" if conv is not None else "none"
        print(f"{name:40s} {t:9.3f} {t / hours:12.3f} {base / t:8.1f} {conv_s:>11s}")
    print(f"{'(build_problem alone: IGRF + cutting)':40s} {t_prob:9.3f} {t_prob / hours:12.3f}")
    warm = [t for name, t, _ in rows if name.startswith("numba, warm")]
    if warm:
        ok = warm[0] / hours <= TARGET_S_PER_H
        print(f"target <= {TARGET_S_PER_H} s per simulated hour (filter, warm): "
              f"{warm[0] / hours:.3f} s -> {'met' if ok else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
