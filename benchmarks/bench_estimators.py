"""Speed of the graph estimators on one simulated hour (100 Hz gyro, 10 Hz magnetometer), as ratios
against a naive baseline measured in the same run on the same data, and per-update latency against the
number of keyframes. Prints markdown tables (the README quotes them).

Baseline ("naive"): one keyframe per magnetometer epoch, iSAM2 with default parameters, one update per
keyframe (AHRSFactor + BetweenFactorVector + MagFactor1). It grows superlinearly, so it is run on the
first ``--naive-minutes`` of the log and compared with ours on the same slice.

    .venv/bin/python benchmarks/bench_estimators.py [--duration 3600] [--repeat 3]
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import gtsam
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from factors import B, R  # noqa: E402
from fusion.estimators import config_from_profiles, get_estimator  # noqa: E402
from fusion.estimators.alignment import align  # noqa: E402
from fusion.estimators.graph import GraphBuilder, prior_graph  # noqa: E402
from fusion.estimators.problem import build_problem  # noqa: E402
from fusion.estimators.fixed_lag import make_fixed_lag_loop  # noqa: E402
from fusion.estimators.isam2 import IncrementalGraph  # noqa: E402
from fusion.estimators.graph import isam2_params  # noqa: E402
from fusion.sensors import get_gyro_profile, get_mag_profile  # noqa: E402
from fusion.simulate.scenarios import simulate  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import latency_by_size, machine, slice_meas  # noqa: E402  (shared with bench_peers.py)


def run_naive(meas, cfg) -> tuple[float, list[float]]:
    """One keyframe per magnetometer epoch, default ISAM2Params, one update each."""
    cfg = cfg.replace(keyframe_dt_s=float(np.median(np.diff(meas.mag_t_ns))) * 1e-9)   # the mag period
    t0 = time.perf_counter()
    prob = build_problem(meas, cfg)
    builder = GraphBuilder(prob, cfg)
    al = align(prob, meas, cfg)
    params = gtsam.ISAM2Params()
    params.setFactorization("QR")        # CHOLESKY raises IndeterminateSystem on this graph
    isam = gtsam.ISAM2(params)
    g = prior_graph(prob, builder, al)
    v = gtsam.Values()
    v.insert(R(0), gtsam.Rot3(al.R_ref_body0))
    v.insert(B(0), np.zeros(3))
    isam.update(g, v)
    Rk = gtsam.Rot3(al.R_ref_body0)
    lat = []
    for k in range(prob.n_keyframes - 1):
        gk, dR = builder.interval(k, np.zeros(3))
        vk = gtsam.Values()
        Rk = Rk.compose(dR)
        vk.insert(R(k + 1), Rk)
        vk.insert(B(k + 1), np.zeros(3))
        ts = time.perf_counter()
        isam.update(gk, vk)
        Rk = isam.calculateEstimateRot3(R(k + 1))
        lat.append(time.perf_counter() - ts)
    return time.perf_counter() - t0, lat


def main(argv=None) -> int:
    sys.stdout.reconfigure(line_buffering=True)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--naive-minutes", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-scaling", action="store_true",
                    help="skip the latency-by-keyframes table (run_all.py: bench_peers.py's scaling section "
                         "measures the same, with the plot)")
    args = ap.parse_args(argv)

    meas = simulate("orbit", duration_s=args.duration, seed=args.seed)
    rate = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
    cfg = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), rate, frame="eci")
    print(f"# Graph estimator speed\n\nMachine: {machine()}\n")
    print(f"Log: simulated orbit, {args.duration:.0f} s, {len(meas.gyro_t_ns)} gyro and {len(meas.mag_t_ns)} "
          f"magnetometer samples; medians of {args.repeat} runs.\n")

    # the naive baseline and ours on the same slice
    short = slice_meas(meas, args.naive_minutes * 60.0)
    naive_s, naive_lat = run_naive(short, cfg)
    ours_short = []
    for _ in range(args.repeat):
        t = time.perf_counter()
        get_estimator("isam2")(short, cfg)
        ours_short.append(time.perf_counter() - t)
    print(f"| on the first {args.naive_minutes:.0f} min | seconds | ratio to naive |\n|---|---:|---:|")
    print(f"| naive iSAM2 (keyframe per mag epoch, default thresholds, QR) | {naive_s:.2f} | 1.00 |")
    print(f"| isam2 (ours) | {np.median(ours_short):.2f} | {np.median(ours_short) / naive_s:.3f} |\n")

    rows, lat_store = [], {}
    for name in ("isam2", "fixed-lag", "batch"):
        times = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            est = get_estimator(name)(meas, cfg)
            times.append(time.perf_counter() - t)
        lat = est.diagnostics.get("latency")
        rows.append((name, float(np.median(times)), lat))
    base = rows[0][1]
    per_hour = 3600.0 / args.duration
    print("| estimator | s per simulated hour | gyro samples/s | ratio to isam2 | update p50 ms | update p99 ms |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, t, lat in rows:
        p50 = f"{lat['p50_ms']:.2f}" if lat else "-"
        p99 = f"{lat['p99_ms']:.2f}" if lat else "-"
        print(f"| {name} | {t * per_hour:.2f} | {len(meas.gyro_t_ns) / t:,.0f} | {t / base:.2f} | {p50} | {p99} |")

    print(f"\nNaive baseline latency (keyframe per mag epoch) over its {len(naive_lat)} updates:")
    for n, a50, a99 in latency_by_size(naive_lat, max(100, len(naive_lat) // 4)):
        print(f"- after {n} keyframes: p50 {a50:.2f} ms, p99 {a99:.2f} ms")
    if args.no_scaling:
        return 0
    # latency against the number of keyframes, from dedicated runs that keep every update's latency
    print("\n## Per-update latency against the number of keyframes\n")
    prob = build_problem(meas, cfg)
    al = align(prob, meas, cfg)
    loop_i = IncrementalGraph(prob, GraphBuilder(prob, cfg), al, gtsam.ISAM2(isam2_params(cfg)), cfg, fixed_lag=False)
    for k in range(prob.n_keyframes - 1):
        loop_i.step(k)
    _, _, loop_f = make_fixed_lag_loop(meas, cfg)
    for k in range(prob.n_keyframes - 1):
        loop_f.step(k)
    bin_size = max(100, prob.n_keyframes // 6)
    print("| keyframes so far | isam2 p50 ms | isam2 p99 ms | fixed-lag p50 ms | fixed-lag p99 ms |")
    print("|---:|---:|---:|---:|---:|")
    for (n, a50, a99), (_, b50, b99) in zip(latency_by_size(loop_i.latency_s, bin_size),
                                             latency_by_size(loop_f.latency_s, bin_size)):
        print(f"| {n} | {a50:.2f} | {a99:.2f} | {b50:.2f} | {b99:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
