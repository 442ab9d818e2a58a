"""Our estimators against the peer libraries (imufusion, VQF, ahrs): speed, memory, accuracy, scaling.

Prints markdown (``benchmarks/run_all.py`` collects it into ``benchmarks/RESULTS.md``). Sections:

1. Frame conventions: how every third-party call maps (quaternion order, direction, earth frame), each
   mapping checked on BROAD trial 02, and the traps measured (imufusion's ignored keyword, ahrs EKF's
   accelerometer sign).
2. Speed and memory on one simulated orbit hour (100 Hz gyro, 10 Hz magnetometer): seconds per simulated
   hour and gyro samples per second (medians of ``--repeat`` runs), as ratios to imufusion measured in the
   same run; per-update latency p50 / p99 / max of the incremental estimators; peak RSS. Every estimator
   runs in its own child process, which reports its own peak (VmHWM: ``ru_maxrss`` carries the parent's
   high-water mark across fork + exec, and the parent's ``RUSAGE_CHILDREN`` gives only the largest child
   so far; see common.peak_rss_kib). The peers need gravity: for timing they get the orbit's gyro and
   magnetometer with a synthetic 1 g accelerometer (a fixed eci "up"), so each runs its full 9-axis
   update; that input is not scored. ahrs (a Python loop per sample) runs on the first ``--ahrs-slice``
   seconds and is scaled to the hour.
3. In orbit (free fall: the accelerometer reads zero): what each peer does (NaN, exception, a frozen
   output, drift) and what ours do (they use no accelerometer in 'eci').
4. Accuracy on BROAD trials 02 and 05 (``../shared/data/broad``): geodesic RMSE over the ``movement``
   samples, heading included (no offset removed), and gyro-bias error against the rest-phase mean.
   Ours run in frame 'enu' at the BROAD lab (TU Berlin) with ``declination_deg=0`` (BROAD's heading is
   magnetic north) when the installed EstimatorConfig applies it; the table says whether it did.
5. Scaling: iSAM2 and fixed-lag per-update latency against the number of keyframes, plotted to
   ``--plot`` (PNG).

The magnetometer reaches the peers (which take every sensor at one rate) held from its last 10 Hz sample
(zero-order hold to 100 Hz). The peers run with their documented defaults, except: imufusion gets the
settings of its upstream "advanced" example (gain 0.5, 2000 deg/s range, 10 deg rejection, 5 s timeout,
gyroscope ``Bias`` correction); ahrs EKF gets the accelerometer negated, a start from its own
``ecompass`` and the IGRF dip as ``magnetic_ref`` (see ``run_ahrs_ekf``). Ours use
``config_from_profiles`` (mpu6050, hmc5883l) on the simulation and the default ``EstimatorConfig`` on
BROAD, plus an isam2 / mekf run there with ``mag_sigma_T`` = 2 uT (the lab field's mismatch to IGRF).

    .venv/bin/python benchmarks/bench_peers.py [--duration 3600] [--repeat 3] [--ahrs-slice 600]
    .venv/bin/python benchmarks/bench_peers.py --quick      # smoke test: 5 simulated minutes, 15 s of BROAD 05's movement

Needs the ``bench`` extra (imufusion, vqf, ahrs, h5py, psutil); a missing peer is reported, not fatal.
"""
from __future__ import annotations

import argparse
import math
import os
import pickle
import subprocess
import sys
import tempfile
import time
import warnings
from typing import Optional

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

from common import (PEER_DISTS, CORE_DISTS, current_rss_kib, fmt, latency_by_size, load_average,  # noqa: E402
                    machine, md_table, median_time, peak_rss_kib, slice_meas, versions_line)
from peers import G_M_S2, AHRS_PEERS, BASELINE, ImuArrays, PEERS, peer_available  # noqa: E402
from broad_scoring import BROAD_DIR, BROAD_TRIALS, OUR_ESTIMATORS, section_conventions, section_broad, BroadTrial, _rms, load_broad, rmse_after_constant_frame_deg  # noqa: E402

JIT_ESTIMATORS = ("mekf", "thesis-kf")          # numba: one untimed warm-up call on a short slice
DEG_H_PER_RAD_S = 180.0 / math.pi * 3600.0
SIM_EKF_DIP_DEG = 60.0                           # ahrs EKF magnetic_ref on the (unscored) orbit timing input


def sim_imu_arrays(meas, accel: str) -> ImuArrays:
    """The simulated log at the gyro rate for the peers: the magnetometer held from its last sample
    (T -> uT); the accelerometer zero ('zero': free fall, what an orbiting IMU reads) or a synthetic
    1 g reaction to a fixed eci 'up' from the true attitude ('synthetic': timing input only)."""
    from fusion.metrics import truth_attitude_at
    j = np.searchsorted(meas.mag_t_ns, meas.gyro_t_ns, side="right") - 1
    mag_uT = meas.b_body_T[np.clip(j, 0, len(meas.mag_t_ns) - 1)] * 1e6
    n = len(meas.gyro_t_ns)
    if accel == "zero":
        acc = np.zeros((n, 3))
    else:
        R, _ = truth_attitude_at(meas.truth, meas.gyro_t_ns)
        acc = R.inv().apply(np.array([0.0, 0.0, G_M_S2]))
    dt = float(np.median(np.diff(meas.gyro_t_ns))) * 1e-9
    return ImuArrays(meas.omega_body_rad_s, acc, mag_uT, dt, SIM_EKF_DIP_DEG)


# ----------------------------------------------------------------------------- child processes

def _child_main(spec_path: str) -> int:
    """Run one estimator ``repeat`` times in this (fresh) process; write times, RSS and the last result."""
    with open(spec_path, "rb") as fh:
        spec = pickle.load(fh)
    res: dict = {"error": None}
    try:
        with open(spec["input"], "rb") as fh:
            data = pickle.load(fh)
        if spec["kind"] == "peer":
            fn = PEERS[spec["name"]][1]
            x = data if spec.get("n") is None else data.head(spec["n"])
            res["rss_before_kib"] = current_rss_kib()
            med, times, out = median_time(lambda: fn(x), spec["repeat"])
        else:
            from fusion.estimators import get_estimator
            meas, config = data
            fn = get_estimator(spec["name"])
            if spec["name"] in JIT_ESTIMATORS:
                fn(slice_meas(meas, 60.0), config)            # numba cache load / compile, untimed
            res["rss_before_kib"] = current_rss_kib()
            med, times, out = median_time(lambda: fn(meas, config), spec["repeat"])
        res.update(times=times, median_s=med, peak_kib=peak_rss_kib(), out=out)
    except Exception as exc:  # reported in the table, not fatal
        res["error"] = f"{type(exc).__name__}: {exc}"
    with open(spec["output"], "wb") as fh:
        pickle.dump(res, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return 0


def run_in_child(tmp: str, kind: str, name: str, input_path: str, repeat: int, n: Optional[int] = None,
                 timeout_s: float = 3600.0) -> dict:
    tag = f"{kind}-{name}"
    spec_path, out_path = os.path.join(tmp, tag + ".spec"), os.path.join(tmp, tag + ".out")
    with open(spec_path, "wb") as fh:
        pickle.dump({"kind": kind, "name": name, "input": input_path, "output": out_path, "repeat": repeat,
                     "n": n}, fh)
    try:
        p = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", spec_path],
                           capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    if not os.path.exists(out_path):
        return {"error": f"child exited {p.returncode}: {(p.stderr or '').strip().splitlines()[-1:]}"}
    with open(out_path, "rb") as fh:
        return pickle.load(fh)


# ----------------------------------------------------------------------------- sections

def section_speed(meas, config, args, tmp: str, hours: float) -> tuple[str, dict]:
    """Speed and peak RSS; returns the markdown and our estimates (for the orbit accuracy section)."""
    n_gyro = len(meas.gyro_t_ns)
    x = sim_imu_arrays(meas, "synthetic")
    ours_in = os.path.join(tmp, "ours.pkl")
    peers_in = os.path.join(tmp, "peers.pkl")
    with open(ours_in, "wb") as fh:
        pickle.dump((meas, config), fh, protocol=pickle.HIGHEST_PROTOCOL)
    with open(peers_in, "wb") as fh:
        pickle.dump(x, fh, protocol=pickle.HIGHEST_PROTOCOL)
    n_ahrs = min(n_gyro, int(round(args.ahrs_slice * 1.0 / x.dt_s)) + 1)
    results: dict[str, dict] = {}
    ests: dict = {}
    for name in OUR_ESTIMATORS:
        r = run_in_child(tmp, "ours", name, ours_in, args.repeat)
        r.update(label=f"{name} (ours)", n=n_gyro, scale=1.0 / hours)
        results[name] = r
        if r.get("out") is not None:
            ests[name] = r["out"]
    for key, (label, _, _) in PEERS.items():
        if not peer_available(key):
            results[key] = {"error": "not installed", "label": label}
            continue
        n = n_ahrs if key in AHRS_PEERS else n_gyro
        r = run_in_child(tmp, "peer", key, peers_in, args.repeat, n=n if n < n_gyro else None)
        sim_s = (n - 1) * x.dt_s
        r.update(label=label + (f" ({_dur(sim_s)} slice, scaled)" if n < n_gyro else ""), n=n,
                 scale=3600.0 / sim_s)
        results[key] = r
    base = results.get(BASELINE, {})
    base_h = base["median_s"] * base["scale"] if base.get("median_s") else None
    rows = []
    for key, r in results.items():
        if r.get("error"):
            rows.append((r["label"], f"failed: {r['error'][:80]}", "", "", "", "", "", "", "", ""))
            continue
        s_h = r["median_s"] * r["scale"]
        lat = getattr(r.get("out"), "diagnostics", {}).get("latency") if key in OUR_ESTIMATORS else None
        rows.append((r["label"], fmt(s_h, ".2f"), f"{r['n'] / r['median_s']:,.0f}",
                     fmt(s_h / base_h, ".2f") if base_h else "-",
                     fmt(lat["p50_ms"], ".2f") if lat else "-", fmt(lat["p99_ms"], ".2f") if lat else "-",
                     fmt(lat.get("max_ms"), ".1f") if lat else "-",
                     fmt(r["peak_kib"] / 1024.0, ".0f"), fmt((r["peak_kib"] - r["rss_before_kib"]) / 1024.0, ".0f"),
                     " / ".join(f"{t * r['scale']:.2f}" for t in r["times"])))
    md = [f"## Speed and memory: one simulated orbit hour\n",
          f"Log: simulated orbit (seed {args.seed}), {meas.gyro_t_ns.size - 1} gyro intervals at 100 Hz, "
          f"{meas.mag_t_ns.size} magnetometer samples at 10 Hz, {args.duration:.0f} s "
          f"({'scaled to one hour' if hours != 1.0 else 'one hour'}). Medians of {args.repeat} runs, each "
          f"estimator in its own process. `ratio` = seconds per hour / imufusion's in this run (> 1: slower). "
          f"Ours include the IGRF reference field along the orbit (`build_problem`); mekf and thesis-kf get "
          f"one untimed numba warm-up call first. Peers: gyro and held magnetometer plus a synthetic 1 g "
          f"accelerometer (timing input only). Latency: per solver update (isam2 / fixed-lag). Peak RSS: the "
          f"child's VmHWM (its own peak; `ru_maxrss` would carry the parent's over fork + exec); Δ: over its "
          f"RSS after imports and loading the log (and the warm-up).\n",
          md_table(["estimator", "s per sim. hour", "gyro samples/s", "ratio to imufusion", "update p50 ms",
                    "update p99 ms", "update max ms", "peak RSS MiB", "Δ RSS MiB", "runs (s per hour)"], rows,
                   "lrrrrrrrrl")]
    return "\n".join(md) + "\n", ests


def _orbit_row(lab: str, q: np.ndarray, b: Optional[np.ndarray], meas, dt_s: float, gyro_ref_deg) -> tuple:
    """Outcome, NaN share, RMSE after a constant frame fit (truth epochs in the span, after the first
    quarter) and bias errors of one peer output on the orbit log."""
    n = len(q)
    t_truth = meas.truth.attitude_t_ns
    nan = ~np.all(np.isfinite(q), axis=1)
    t_g = meas.gyro_t_ns[:n]
    sel = (t_truth >= t_g[0]) & (t_truth <= t_g[-1])
    idx = np.searchsorted(t_g, t_truth[sel])
    t_rel = (t_truth[sel] - t_truth[0]) * 1e-9
    settled = t_rel >= 0.25 * t_rel[-1]
    q_at = q[idx][settled]
    qt = meas.truth.q_ref_body_wxyz[sel][settled]
    with np.errstate(invalid="ignore"):
        step = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), 0, 1)))
    ref = fmt(gyro_ref_deg.get(n) if gyro_ref_deg else None, "", missing="")
    if nan.all():
        outcome, e = "NaN from the first sample", None
    elif nan.any():
        outcome = f"NaN from t = {np.argmax(nan) * dt_s:.1f} s"
        e = rmse_after_constant_frame_deg(q_at, qt)
    elif np.nanmax(step) == 0.0:
        outcome, e = "output frozen at its initial attitude (its update returns the prior)", None
    else:
        e = rmse_after_constant_frame_deg(q_at, qt)
        g = float(ref) if ref not in ("", "-") else None
        if g is not None and abs(e - g) < 0.25 * g:
            outcome = f"drifts like gyro integration alone ({g:.1f} deg): no correction without gravity"
        elif e > 20.0:
            outcome = "does not track"
        elif g is not None and e > 1.5 * g:
            outcome = f"runs; worse than gyro integration alone ({g:.1f} deg)"
        else:
            outcome = "tracks (after a constant frame fit)"
    b_true = _truth_bias(meas, t_g)
    if b is None or b_true is None or nan.all():      # no attitude at all: its bias value means nothing
        b_fin, b_rms = None, None
    elif b.ndim == 1:
        b_fin, b_rms = float(np.linalg.norm(b - b_true[-1])) * DEG_H_PER_RAD_S, None
    else:
        keep = np.arange(n) >= n // 4
        b_fin = float(np.linalg.norm(b[-1] - b_true[-1])) * DEG_H_PER_RAD_S
        b_rms = _rms(np.linalg.norm(b[keep] - b_true[keep], axis=1)) * DEG_H_PER_RAD_S
    return (lab, outcome, f"{100.0 * nan.mean():.0f}", fmt(e, ".1f"), fmt(b_fin, ".1f"), fmt(b_rms, ".1f"))


def section_orbit(meas, ests: dict, args) -> str:
    """No gravity: what every estimator does with a zero accelerometer."""
    from fusion.metrics import accuracy
    rows = []
    for name in OUR_ESTIMATORS:
        est = ests.get(name)
        if est is None:
            rows.append((f"{name} (ours)", "failed (see the speed table)", "", "", "", ""))
            continue
        acc = accuracy(est, meas) or {}
        fin = acc.get("bias_error_final_deg_h")
        rms_b = acc.get("bias_rms_deg_h")
        outcome = "tracks (no accelerometer used in 'eci')"
        if name == "thesis-kf":
            outcome = "runs; its level, per-axis model is not an attitude estimate on a tumble (by design)"
        rows.append((f"{name} (ours)", outcome, "0", fmt(acc.get("attitude_rms_deg"), ".2f"),
                     fmt(float(np.linalg.norm(fin)) if fin else None, ".1f"),
                     fmt(float(np.linalg.norm(rms_b)) if rms_b else None, ".1f")))
    x = sim_imu_arrays(meas, "zero")
    n_ahrs = min(len(x), int(round(args.ahrs_slice / x.dt_s)) + 1)
    q_gyro = gyro_only_wxyz(meas)
    ref_row = _orbit_row("reference: gyro integration only, from the true start", q_gyro, None, meas, x.dt_s, None)
    gyro_ref_deg = {n: _orbit_row("", q_gyro[:n], None, meas, x.dt_s, None)[3] for n in {n_ahrs, len(x)}}
    rows.append(ref_row)
    for key, (label, fn, _) in PEERS.items():
        if not peer_available(key):
            rows.append((label, "not installed", "", "", "", ""))
            continue
        n = n_ahrs if key in AHRS_PEERS else len(x)
        xs = x.head(n)
        lab = label + (f" (first {_dur((n - 1) * x.dt_s)})" if n < len(x) else "")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out = fn(xs)
        except Exception as exc:
            rows.append((lab, f"exception: `{type(exc).__name__}: {str(exc)[:70]}`", "-", "-", "-", "-"))
            continue
        rows.append(_orbit_row(lab, out.q_enu_sensor_wxyz, out.bias_rad_s, meas, x.dt_s, gyro_ref_deg))
    md = ["## In orbit: no gravity (the accelerometer reads zero)\n",
          f"The simulated orbit log above; the peers get a zero accelerometer (free fall) and the held "
          f"magnetometer; ahrs runs the first {_dur(args.ahrs_slice)}. Ours: RMSE against the eci truth "
          f"after the first quarter (`fusion.metrics.accuracy`). Peers have no eci frame: their RMSE is after "
          f"the best constant rotation of their output frame (a generous score), same window. Bias errors: "
          f"|b_est - b_true|, deg/h (final; RMS over the last three quarters).\n",
          md_table(["estimator", "what happens", "NaN rows %", "attitude RMSE deg", "bias err final deg/h",
                    "bias err RMS deg/h"], rows, "llrrrr")]
    return "\n".join(md) + "\n"


def _dur(seconds: float) -> str:
    return f"{seconds / 60:.0f} min" if seconds >= 120 else f"{seconds:.0f} s"


def gyro_only_wxyz(meas) -> np.ndarray:
    """Gyro integration from the true initial attitude (no bias removed): the reference for "the peer
    ignores its magnetometer". R_k = R_0 Exp(w_0 dt_0) ... Exp(w_k-1 dt_k-1), as a prefix product by
    doubling (log2 N vectorised passes)."""
    from scipy.spatial.transform import Rotation
    dt = np.diff(meas.gyro_t_ns) * 1e-9
    steps = Rotation.from_rotvec(meas.omega_body_rad_s[:-1] * dt[:, None])
    q = np.concatenate([meas.truth.q_ref_body_wxyz[:1][:, [1, 2, 3, 0]], steps.as_quat()])
    acc = Rotation.from_quat(q)
    shift = 1
    while shift < len(q):
        prev = acc[:-shift]
        acc = Rotation.concatenate([acc[:shift], prev * acc[shift:]])
        shift *= 2
    return acc.as_quat()[:, [3, 0, 1, 2]]


def _truth_bias(meas, t_ns):
    from fusion.metrics import truth_bias_at
    return truth_bias_at(meas.truth, t_ns) if meas.truth is not None else None


def section_scaling(meas, config, plot_path: str) -> str:
    """iSAM2 / fixed-lag per-update latency against keyframes, from loops that keep every update."""
    import gtsam
    from fusion.estimators.fixed_lag import make_fixed_lag_loop
    from fusion.estimators.alignment import align
    from fusion.estimators.graph import GraphBuilder, isam2_params
    from fusion.estimators.problem import build_problem
    from fusion.estimators.isam2 import IncrementalGraph
    prob = build_problem(meas, config)
    al = align(prob, meas, config)
    loops = {"isam2": IncrementalGraph(prob, GraphBuilder(prob, config), al, gtsam.ISAM2(isam2_params(config)),
                                       config, fixed_lag=False)}
    _, _, loops["fixed-lag"] = make_fixed_lag_loop(meas, config)
    for loop in loops.values():
        for k in range(prob.n_keyframes - 1):
            loop.step(k)
    bin_size = max(50, prob.n_keyframes // 12)
    series = {}
    for name, loop in loops.items():
        k = np.asarray(loop.filt_k[1:])
        lat_ms = np.asarray(loop.latency_s[1:]) * 1e3
        series[name] = (k, lat_ms, latency_by_size(loop.latency_s[1:], bin_size))
    rows = []
    for (n, a50, a99), (_, b50, b99) in zip(series["isam2"][2], series["fixed-lag"][2]):
        rows.append((n * config.keyframes_per_update, f"{a50:.2f}", f"{a99:.2f}", f"{b50:.2f}", f"{b99:.2f}"))
    _plot_scaling(series, config, plot_path, len(meas.gyro_t_ns))
    md = ["## Scaling: per-update cost against the number of keyframes\n",
          f"Keyframes every {config.keyframe_dt_s:g} s, {config.keyframes_per_update} per update, fixed-lag "
          f"window {config.lag_s:g} s; one run each on the simulated log above (per-update latency = "
          f"`solver.update` + reading the newest state and its marginals). Bins of {bin_size} updates. "
          f"Plot: `{os.path.relpath(plot_path, os.path.dirname(HERE))}`.\n",
          md_table(["keyframes so far", "isam2 p50 ms", "isam2 p99 ms", "fixed-lag p50 ms", "fixed-lag p99 ms"],
                   rows, "rrrrr"),
          f"\n![per-update latency against keyframes]({os.path.basename(plot_path)})"]
    return "\n".join(md) + "\n"


def _plot_scaling(series: dict, config, path: str, n_gyro: int) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4.8), dpi=110)
    colours = {"isam2": "tab:blue", "fixed-lag": "tab:orange"}
    for name, (k, lat_ms, binned) in series.items():
        c = colours.get(name)
        ax.scatter(k, lat_ms, s=3, alpha=0.3, color=c, label=f"{name}: each update")
        if binned:
            n, p50, p99 = zip(*binned)
            n = np.asarray(n) * config.keyframes_per_update
            ax.plot(n, p50, "-o", color=c, ms=3, label=f"{name}: p50 per bin")
            ax.plot(n, p99, "--", color=c, label=f"{name}: p99 per bin")
    ax.set_yscale("log")
    ax.set_xlabel("keyframes in the graph (1 keyframe = %g s)" % config.keyframe_dt_s)
    ax.set_ylabel("per-update latency [ms]")
    ax.set_title(f"Per-update latency vs. keyframes: full-history iSAM2 and fixed-lag ({config.lag_s:g} s lag)\n"
                 f"(simulated orbit, {n_gyro} gyro samples; GTSAM {_v('gtsam')})", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", markerscale=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _v(dist: str) -> str:
    from common import dist_version
    return dist_version(dist)


# ----------------------------------------------------------------------------- main

def main(argv=None) -> int:
    sys.stdout.reconfigure(line_buffering=True)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="simulated seconds (default 3600)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per estimator (median; default 3)")
    ap.add_argument("--ahrs-slice", type=float, default=600.0,
                    help="seconds of the simulated log given to ahrs (a Python loop; default 600), scaled")
    ap.add_argument("--broad-max-s", type=float, default=None, help="crop each BROAD trial to this many seconds")
    ap.add_argument("--check-s", type=float, default=60.0, help="seconds of BROAD 02 for the conventions table")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--plot", default=None, help="PNG path (default benchmarks/scaling_keyframes.png)")
    ap.add_argument("--skip", default="", help="comma list of sections to skip: conventions,speed,orbit,broad,scaling")
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: --duration 300 --repeat 1 --ahrs-slice 30 --broad-max-s 15 --check-s 10, "
                         "BROAD trial 05 only")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child_main(args.child)
    if args.quick:
        args.duration, args.repeat, args.ahrs_slice = min(args.duration, 300.0), 1, min(args.ahrs_slice, 30.0)
        args.broad_max_s = args.broad_max_s or 15.0
        args.check_s = min(args.check_s, 10.0)
    plot = args.plot or os.path.join(HERE, "scaling_keyframes-quick.png" if args.quick else "scaling_keyframes.png")
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    args.ahrs_slice = min(args.ahrs_slice, args.duration)

    from fusion.estimators import config_from_profiles
    from fusion.sensors import get_gyro_profile, get_mag_profile
    from fusion.simulate.scenarios import simulate

    t_start = time.perf_counter()
    print("# Our estimators against imufusion, VQF and ahrs\n")
    print(f"Machine: {machine()}  ")
    print(f"Versions: {versions_line(CORE_DISTS)}, "
          f"{versions_line(PEER_DISTS)}, {versions_line(('h5py', 'psutil'))}  ")
    print(f"Load average at start: {load_average()}{'  (QUICK smoke run: short logs, 1 repeat)' if args.quick else ''}\n")

    meas = simulate("orbit", duration_s=args.duration, seed=args.seed)
    rate_hz = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
    config = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), rate_hz, frame="eci")
    hours = args.duration / 3600.0

    trials: list[BroadTrial] = []
    if {"conventions", "broad"} - skip:
        if all(os.path.exists(os.path.join(BROAD_DIR, t + ".hdf5")) for t in BROAD_TRIALS):
            names = BROAD_TRIALS[1:] if args.quick else BROAD_TRIALS      # quick: trial 05 only
            trials = [load_broad(t, args.broad_max_s) for t in names]
        else:
            print(f"BROAD not found in {os.path.normpath(BROAD_DIR)}: the BROAD sections are skipped.\n")

    timings: list[str] = []

    def timed_section(name: str, fn):
        t = time.perf_counter()
        md = fn()
        timings.append(f"{name} {time.perf_counter() - t:.0f} s")
        print(f"bench_peers: section {name}: {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
        print(md)

    if "conventions" not in skip:
        full02 = trials[0] if trials else None        # trial 02 (05 in --quick)
        if full02 is not None and args.broad_max_s and args.check_s > args.broad_max_s:
            args.check_s = args.broad_max_s
        timed_section("conventions", lambda: section_conventions(full02, args.check_s))
    ests: dict = {}
    if "speed" not in skip:
        def speed():
            with tempfile.TemporaryDirectory(prefix="bench_peers_") as tmp:
                md, got = section_speed(meas, config, args, tmp, hours)
            ests.update(got)
            return md
        timed_section("speed", speed)
    if "orbit" not in skip:
        if not ests:
            from fusion.estimators import get_estimator
            ests = {n: get_estimator(n)(meas, config) for n in OUR_ESTIMATORS}
        timed_section("orbit", lambda: section_orbit(meas, ests, args))
    if "broad" not in skip and trials:
        timed_section("broad", lambda: section_broad(trials, args))
    if "scaling" not in skip:
        timed_section("scaling", lambda: section_scaling(meas, config, plot))
    print(f"_bench_peers.py wall time {time.perf_counter() - t_start:.0f} s ({', '.join(timings)}); load average "
          f"at the end: {load_average()}._")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
