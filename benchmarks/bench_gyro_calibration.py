"""Cost of the gyro calibration factors per keyframe (factors/gyro_calibration.py, factors/mag_time_offset.py).

Rows (best of ``--repeats`` of ``--n`` calls, microseconds per call, in this run):
- preintegrate: the numba accumulation of one interval (``--gyro-hz`` samples), and GTSAM's
  PreintegratedAhrsMeasurements from a Python loop on the same samples (what GraphBuilder does today);
- linearize: ``factor.linearize(values)`` of the CustomFactor against AHRSFactor;
- magnetometer: ``moved_samples`` + one time_offset_field_factor linearisation for ``--mag-hz`` samples,
  against that many MagFactor1 linearisations.

With ``--orbit S``: the whole estimator on the simulated orbit (``fusion simulate --scenario orbit --duration S
--seed 1``, the thesis's sensors) with the calibration state off and on (``--gyro-calibration``), wall time and
attitude RMS of each (isam2 by default, ``--estimator``); ``--inject`` gives the simulated gyro +0.8 % scale on x,
-0.5 % on z and 0.3 % cross-axis terms. 3600 s is the issue-17 hour (minutes with the state on).

Usage: ``python benchmarks/bench_gyro_calibration.py [--gyro-hz 100] [--mag-hz 10] [--n 200] [--repeats 5]
[--orbit 3600 [--estimator isam2] [--inject]]``
"""
from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import gtsam  # noqa: E402
import numpy as np  # noqa: E402

from factors import B, R, gyro, magnetometer  # noqa: E402
from factors import gyro_calibration as gc  # noqa: E402
from factors import mag_time_offset as mto  # noqa: E402


def best_us(fn, n, repeats):
    fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        out.append((time.perf_counter() - t) / n * 1e6)
    return min(out)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gyro-hz", type=int, default=100)
    ap.add_argument("--mag-hz", type=int, default=10)
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--orbit", type=float, default=None, metavar="S", help="whole-estimator run on an S-second orbit")
    ap.add_argument("--estimator", default="isam2")
    ap.add_argument("--inject", action="store_true", help="gyro scale / cross-axis errors in the simulated orbit")
    a = ap.parse_args(argv)
    if a.orbit:
        return orbit_run(a.orbit, a.estimator, a.inject)
    rng = np.random.default_rng(1)
    nd, dt = 1e-4, 1.0 / a.gyro_hz
    w = rng.normal(0, 1, (a.gyro_hz, 3))
    dts = np.full(a.gyro_hz, dt)
    b_hat, c_hat = np.zeros(3), np.zeros(gc.CALIB_DIM)
    params = gyro.rotation_params(nd)
    rows = [("preintegrate, numba (calibration Jacobians)", best_us(lambda: gc.preintegrate(w, dts, b_hat, nd), a.n, a.repeats)),
            ("preintegrate, GTSAM AHRS Python loop", best_us(lambda: gyro.preintegrate(params, w, dts, b_hat), a.n, a.repeats))]
    pim = gc.preintegrate(w, dts, b_hat, nd)
    v = gtsam.Values()
    v.insert(R(0), gtsam.Rot3())
    v.insert(R(1), gtsam.Rot3(pim.delta_R))
    v.insert(B(0), b_hat)
    v.insert(gc.C(), c_hat)
    f = gc.calibration_factor(pim, R(0), R(1), B(0), gc.C())
    ahrs = gyro.gyro_factor(R(0), R(1), B(0), gyro.preintegrate(params, w, dts, b_hat))
    rows += [("linearize calibration_factor (CustomFactor)", best_us(lambda: f.linearize(v), a.n, a.repeats)),
             ("linearize AHRSFactor", best_us(lambda: ahrs.linearize(v), a.n, a.repeats))]
    t_ns = np.arange(a.gyro_hz, dtype=np.int64) * int(round(dt * 1e9))
    end = int(t_ns[-1] + round(dt * 1e9))
    mag_t = np.linspace(1, end, a.mag_hz).astype(np.int64)
    b_meas = rng.normal(0, 3e-5, (a.mag_hz, 3))
    b_ref = rng.normal(0, 3e-5, (a.mag_hz, 3))
    sig = np.full(a.mag_hz, 100e-9)
    carried = mto.moved_samples(w, t_ns, end, mag_t, b_meas, b_hat, c_hat)
    fm = mto.time_offset_field_factor(R(1), B(0), gc.C(), carried, b_ref, sig, b_hat, c_hat)
    mags = [magnetometer.field_factor(R(1), m, r, 100e-9) for m, r in zip(b_meas, b_ref)]
    rows += [(f"moved_samples ({a.mag_hz} samples)",
              best_us(lambda: mto.moved_samples(w, t_ns, end, mag_t, b_meas, b_hat, c_hat), a.n, a.repeats)),
             (f"linearize time_offset_field_factor ({a.mag_hz} samples)", best_us(lambda: fm.linearize(v), a.n, a.repeats)),
             (f"linearize {a.mag_hz} x MagFactor1", best_us(lambda: [m.linearize(v) for m in mags], a.n, a.repeats))]
    print(f"per keyframe of 1 s: {a.gyro_hz} Hz gyro, {a.mag_hz} Hz magnetometer (us, best of {a.repeats})")
    for name, us in rows:
        print(f"  {name:<58s} {us:9.1f}")


INJECTED_SENSITIVITY = np.eye(3) + np.array([[0.008, 0.003, 0.0], [0.0, 0.0, 0.003], [-0.003, 0.0, -0.005]])


def orbit_run(duration_s: float, estimator: str, inject: bool) -> None:
    """Wall time and accuracy of ``estimator`` on the simulated orbit with the calibration state off and on."""
    import dataclasses
    from fusion import api
    from fusion.sensors import MPU6050
    from fusion.simulate import simulate
    gp = dataclasses.replace(MPU6050, sensitivity=INJECTED_SENSITIVITY) if inject else MPU6050
    meas = simulate("orbit", duration_s=duration_s, seed=1, gyro_profile=gp)
    print(f"orbit {duration_s:.0f} s, seed 1, {estimator}{', injected scale / cross-axis' if inject else ''}")
    for mode in ("off", "on"):
        t = time.perf_counter()
        run = api.estimate(meas, estimator, check=False, gyro_calibration=mode)
        wall = time.perf_counter() - t
        acc = run.summary["accuracy"]
        print(f"  calibration {mode}: {wall:7.1f} s wall, attitude RMS {acc['attitude_rms_deg']:.4f} deg, NEES "
              f"{acc['nees_mean']:.2f}, final bias error " + ", ".join(f"{x:+.1f}" for x in acc["bias_error_final_deg_h"])
              + " deg/h")
        for c in (run.summary.get("gyro_calibration") or {}).get("components", []):
            print(f"      {c['name']:13s} {c['value']:+.3f} +- {c['sigma']:.3f} {c['unit']} ({c['status']})")


if __name__ == "__main__":
    main()
