"""Handheld phone trials of the Inria smartphone attitude benchmark: ours (defaults) against VQF, offlineVQF and
imufusion, scored the benchmark's way. Issue #16's "done when": RMSE at or below the best of the three peers
on both trials, and no more than 10 % of the magnetometer samples gated on the undisturbed trial.

Data: ``../shared/data/smartphones/<trial>/`` (see shared/data/README.md), two Nexus 5 trials of a walking
person: ``Guillaume_Nexus5_NoDist_Phoning`` (undisturbed) and ``Guillaume_Nexus5_Dist_FrontPocket`` (indoor
magnetic perturbations).

What runs, per trial:

- ``fusion import android DIR -o LOG.mcap`` (the defaults: the uncalibrated gyro, the OS's hard-iron-calibrated
  magnetometer; see logs/importers/android.py), then ``fusion run LOG.mcap --frame enu`` with no tuning flag,
  and the same with ``--estimator batch`` and ``--estimator mekf``. Our attitude is read at every gyro sample
  from the fused output's ``/fusion/imu`` (``logs.reader.read_fused``); the magnetometer samples gated are the
  summary JSON's ``diagnostics.counts`` ``mag_gated`` (magnitude gate) + ``mag_innovation_gated``, over the
  log's magnetometer samples.
- The same with ``fusion import android --gyro-file calibrated`` (the OS's bias estimate removed): isam2 and
  the peers again. The peers' bias estimators are made for that input (VQF clips its bias estimate at
  2 deg/s; this phone's turn-on bias is ~4 deg/s about z), so the verdict compares ours on the default log
  against the best peer over both inputs.
- The peers (the ``bench`` extra; runners and frame mappings from ``bench_peers.py``): VQF ``updateBatch``
  (online), ``offlineVQF`` and imufusion's Ahrs (+Bias), each on the same log's arrays at the gyro stamps with
  ``Ts`` = the mean gyro interval: gyro as logged, the accelerometer as the importer interpolated it onto the
  gyro stamps, the magnetometer held from its last sample (the benchmark's own resampling is a zero-order
  hold too). Their heading is MAGNETIC north: rotated by the IGRF-14 declination at the site and date before
  scoring (q_true = Rz(-D) q_mag, D east-positive), as the benchmark does with its magnetic-north filters.
  Ours reference heading to true north through IGRF's declination: the table header prints the declination
  of our reference field (summary JSON, model row ``reference_field``) beside IGRF's.

Scoring (the benchmark's ``getAttitudeErrors.m``): at each estimate stamp with Qualisys time (phone time +
``timeAlignment.txt``) in [0, 120] s, the geodesic angle (heading included, no offset removed) to the Qualisys
attitude slerped between the two frames around it; samples next to a frame with NaN, or inside the intervals
the benchmark marks bad by hand (``qualisysErrors`` in its AttitudeBenchmarks.m: FrontPocket 21.2-21.6 s), are
left out. RMSE and mean over the scored samples; tilt = angle between the estimated and true vertical. Bias:
final estimate against the phone OS's own estimate (``/android/gyro_bias``; another estimate, not truth).

    .venv/bin/python benchmarks/bench_phones.py              # both trials, ~1 min
    .venv/bin/python benchmarks/bench_phones.py --quick      # undisturbed trial, first 40 s, isam2 + peers
"""
from __future__ import annotations

import argparse
import dataclasses as dc
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)
sys.path.insert(0, REPO)
sys.path.insert(0, HERE)

from common import fmt, load_average, machine, md_table, versions_line  # noqa: E402

DATA_DIR = os.path.normpath(os.path.join(REPO, "..", "shared", "data", "smartphones"))
TRIALS = ("Guillaume_Nexus5_NoDist_Phoning", "Guillaume_Nexus5_Dist_FrontPocket")
UNDISTURBED = TRIALS[0]
SCORE_WINDOW_S = (0.0, 120.0)           # Qualisys time (getAttitudeErrors.m: "[0 120]")
# the benchmark's hand-marked bad Qualisys intervals (AttitudeBenchmarks.m, loadTest's qualisysErrors), s
BENCHMARK_BAD_S = {"Guillaume_Nexus5_Dist_FrontPocket": ((21.2, 21.6),)}
OUR_RUNS = (("isam2", []), ("batch", ["--estimator", "batch"]), ("mekf", ["--estimator", "mekf"]))
PEER_KEYS = ("vqf-batch", "vqf-offline", "imufusion")
GATE_LIMIT = 0.10                        # issue #16: at most 10 % gated on the undisturbed trial
DEG_H_PER_RAD_S = 180.0 / math.pi * 3600.0


@dataclass
class Score:
    rmse_deg: float
    mean_deg: float
    tilt_rmse_deg: float
    max_deg: float
    n: int


@dataclass
class Reference:
    """The Qualisys frames on the phone clock (every frame, NaN kept) and the scoring window."""

    t_ns: np.ndarray          # (K,) phone-clock ns
    R_enu_body: np.ndarray    # (K, 3, 3)
    good: np.ndarray          # (K,) finite and outside the hand-marked bad intervals
    t0_ns: int                # phone-clock ns of Qualisys time 0
    window_s: tuple


def reference_of(trial, name: str) -> Reference:
    t_q_ns, R = trial.qualisys_t_ns, trial.qualisys_R_enu_body
    good = np.all(np.isfinite(R.reshape(len(R), 9)), axis=1)
    t0_ns = int(t_q_ns[0])
    tq_s = (t_q_ns - t0_ns) * 1e-9
    for a, b in BENCHMARK_BAD_S.get(name, ()):
        good &= ~((tq_s >= a) & (tq_s <= b))
    return Reference(t_q_ns, R, good, t0_ns, SCORE_WINDOW_S)


def score(ref: Reference, t_ns: np.ndarray, q_enu_body_wxyz: np.ndarray) -> Score:
    """Geodesic and tilt errors against the Qualisys attitude slerped onto ``t_ns`` (module docstring)."""
    from scipy.spatial.transform import Rotation
    tq_s = (t_ns - ref.t0_ns) * 1e-9
    j = np.searchsorted(ref.t_ns, t_ns, side="right") - 1          # frame at or before each stamp
    inside = (tq_s >= ref.window_s[0]) & (tq_s <= ref.window_s[1]) & (j >= 0) & (j < len(ref.t_ns) - 1)
    j = np.clip(j, 0, len(ref.t_ns) - 2)
    ok = inside & ref.good[j] & ref.good[j + 1] & np.all(np.isfinite(q_enu_body_wxyz), axis=1)
    if not ok.any():
        return Score(float("nan"), float("nan"), float("nan"), float("nan"), 0)
    j, t = j[ok], t_ns[ok]
    Ra, Rb = Rotation.from_matrix(ref.R_enu_body[j]), Rotation.from_matrix(ref.R_enu_body[j + 1])
    frac = (t - ref.t_ns[j]) / (ref.t_ns[j + 1] - ref.t_ns[j])
    R_true = Ra * Rotation.from_rotvec((Ra.inv() * Rb).as_rotvec() * frac[:, None])        # slerp
    R_est = Rotation.from_quat(q_enu_body_wxyz[ok][:, [1, 2, 3, 0]])
    ang = np.degrees((R_est * R_true.inv()).magnitude())
    up_e, up_t = R_est.inv().apply([0.0, 0.0, 1.0]), R_true.inv().apply([0.0, 0.0, 1.0])
    tilt = np.degrees(np.arccos(np.clip(np.sum(up_e * up_t, axis=1), -1.0, 1.0)))
    return Score(float(np.sqrt(np.mean(ang ** 2))), float(np.mean(ang)), float(np.sqrt(np.mean(tilt ** 2))),
                 float(ang.max()), int(ok.sum()))


def declination_deg(meas) -> float:
    from fusion import field
    s = meas.site
    return field.field_summary(s.lat_deg, s.lon_deg, s.alt_m, int(meas.gyro_t_ns[0])).declination_deg


def magnetic_to_true_wxyz(q_wxyz: np.ndarray, decl_deg: float) -> np.ndarray:
    """q_enu(true north) <- sensor from a magnetic-north ENU one: Rz(-D) (x) q (magnetic north is D east of true
    north, so a magnetic frame's y axis is (sin D, cos D, 0) in the true frame)."""
    from scipy.spatial.transform import Rotation
    R = Rotation.from_euler("z", -decl_deg, degrees=True) * Rotation.from_quat(q_wxyz[:, [1, 2, 3, 0]])
    return R.as_quat()[:, [3, 0, 1, 2]]


def peer_arrays(meas):
    """The log's arrays at the gyro stamps for the peers (module docstring)."""
    from peers import ImuArrays
    j = np.clip(np.searchsorted(meas.mag_t_ns, meas.gyro_t_ns, side="right") - 1, 0, len(meas.mag_t_ns) - 1)
    dt_s = float(np.mean(np.diff(meas.gyro_t_ns))) * 1e-9
    from fusion import field
    s = meas.site
    dip = field.field_summary(s.lat_deg, s.lon_deg, s.alt_m, int(meas.gyro_t_ns[0])).inclination_deg
    return ImuArrays(meas.omega_body_rad_s, meas.accel_body_m_s2, meas.b_body_T[j] * 1e6, dt_s, dip)


def crop_trial(trial, max_s: float):
    """The trial's Measurements up to Qualisys time ``max_s`` (quick runs)."""
    m = trial.meas
    t_end = int(trial.qualisys_t_ns[0]) + int(max_s * 1e9)
    g, b = m.gyro_t_ns <= t_end, m.mag_t_ns <= t_end
    tr = m.truth
    a = tr.attitude_t_ns <= t_end
    truth = dc.replace(tr, attitude_t_ns=tr.attitude_t_ns[a], q_ref_body_wxyz=tr.q_ref_body_wxyz[a])
    meas = dc.replace(m, gyro_t_ns=m.gyro_t_ns[g], omega_body_rad_s=m.omega_body_rad_s[g],
                      accel_body_m_s2=m.accel_body_m_s2[g], mag_t_ns=m.mag_t_ns[b], b_body_T=m.b_body_T[b], truth=truth)
    extra = [dc.replace(x, t_ns=x.t_ns[g], fields={k: v[g] for k, v in x.fields.items()})
             for x in trial.imported.extra_topics]
    return dc.replace(trial, imported=dc.replace(trial.imported, meas=meas, extra_topics=extra))


def fusion_cmd() -> list[str]:
    return [sys.executable, "-m", "fusion"]


def import_log(folder: str, out: str, max_s: Optional[float], gyro_file: str = "uncalibrated"):
    """``fusion import android`` (the command a user runs); quick runs crop in Python. Returns the AndroidTrial."""
    from logs.importers import write_imported
    from logs.importers.android import read_android
    trial = read_android(folder, gyro_file=gyro_file)
    if max_s:
        trial = crop_trial(trial, max_s)
        write_imported(out, trial.imported, source_path=folder)
    else:
        p = subprocess.run(fusion_cmd() + ["import", "android", folder, "-o", out, "--gyro-file", gyro_file], cwd=REPO,
                           capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"fusion import android failed ({p.returncode}): {p.stderr.strip()[-300:]}")
    return trial


def run_ours(log: str, tmp: str, tag: str, extra: list[str]) -> dict:
    from logs.reader import read_fused
    out, js = os.path.join(tmp, tag + ".fused.mcap"), os.path.join(tmp, tag + ".json")
    t = time.perf_counter()
    p = subprocess.run(fusion_cmd() + ["run", log, "--frame", "enu", "-o", out, "--json", js] + extra, cwd=REPO,
                       capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0 or not os.path.exists(out):
        tail = (p.stderr or p.stdout).strip().splitlines()[-1:] or [""]
        return {"error": f"exit {p.returncode}: {tail[0][:120]}", "wall": wall}
    with open(js) as fh:
        summary = json.load(fh)
    return {"est": read_fused(out), "summary": summary, "wall": wall,
            "warnings": [ln for ln in p.stderr.splitlines() if ln.startswith("warning:")]}


def _field_declination(summary: dict) -> Optional[float]:
    for row in summary.get("model", []):
        if row.get("name") == "reference_field" and isinstance(row.get("value"), list):
            e, n = row["value"][0], row["value"][1]
            return math.degrees(math.atan2(e, n))
    return None


# the two gyro inputs: the importer's default (the estimator must find the bias) and the phone OS's calibrated
# gyro (its bias estimate removed: what the peers' bias estimators are designed for; VQF clips its bias
# estimate at 2 deg/s, and this phone's turn-on bias is ~4 deg/s about z)
INPUTS = (("uncalibrated", "default log (uncalibrated gyro)"), ("calibrated", "`--gyro-file calibrated` log (OS-calibrated gyro)"))


def _bias_err_deg_h(b_final_rad_s, ref_rad_s) -> float:
    if b_final_rad_s is None or ref_rad_s is None:
        return float("nan")
    return float(np.linalg.norm(np.asarray(b_final_rad_s, dtype=float) - ref_rad_s) * DEG_H_PER_RAD_S)


def bench_trial(name: str, args, tmp: str) -> tuple[str, dict]:
    from peers import PEERS, peer_available
    folder = os.path.join(DATA_DIR, name)
    rows, results = [], {}
    ours_decl, os_bias, head_info = None, None, None
    for gyro_file, input_label in INPUTS:
        log = os.path.join(tmp, f"{name}.{gyro_file}.mcap")
        trial = import_log(folder, log, args.max_s, gyro_file)
        meas = trial.meas
        ref = reference_of(trial, name)
        decl = declination_deg(meas)
        if gyro_file == "uncalibrated":
            os_bias = np.median(trial.imported.extra_topics[0].fields["vector"], axis=0)
            bias_ref = os_bias
        else:
            bias_ref = np.zeros(3)         # the OS's estimate already removed
        n_mag = len(meas.mag_t_ns)
        x = peer_arrays(meas)
        if head_info is None:
            head_info = (trial, meas, x, decl)
        runs = OUR_RUNS if gyro_file == "uncalibrated" else OUR_RUNS[:1]
        for tag, extra in (runs[:1] if args.quick else runs):
            r = run_ours(log, tmp, f"{gyro_file}-{tag}", extra)
            label = f"ours: `fusion run --frame enu{' ' + ' '.join(extra) if extra else ''}` ({tag}), {input_label}"
            if "error" in r:
                rows.append((label, f"failed: `{r['error']}`", "", "", "", "", "", "", fmt(r["wall"], ".0f")))
                continue
            e, summ = r["est"], r["summary"]
            sc = score(ref, e.t_ns, e.q_ref_body_wxyz)
            c = summ.get("diagnostics", {}).get("counts", {}) or {}
            gated = int(c.get("mag_gated", 0)) + int(c.get("mag_innovation_gated", 0))
            b_fin = summ.get("gyro_bias_final_deg_h")
            bias_err = _bias_err_deg_h(None if b_fin is None else np.asarray(b_fin) / DEG_H_PER_RAD_S, bias_ref)
            ours_decl = ours_decl if ours_decl is not None else _field_declination(summ)
            results[(gyro_file, tag)] = {"rmse": sc.rmse_deg, "gated_frac": gated / n_mag}
            rows.append((label, fmt(sc.rmse_deg), fmt(sc.mean_deg), fmt(sc.tilt_rmse_deg), fmt(sc.max_deg, ".1f"),
                         str(sc.n), f"{gated} / {n_mag} ({100.0 * gated / n_mag:.1f} %)", fmt(bias_err, ".0f"),
                         fmt(r["wall"], ".0f")))
        for key in PEER_KEYS:
            label = f"{PEERS[key][0]}, {input_label}"
            if not peer_available(key):
                rows.append((label, "not installed", "", "", "", "", "", "", ""))
                continue
            t = time.perf_counter()
            out = PEERS[key][1](x)
            wall = time.perf_counter() - t
            sc = score(ref, meas.gyro_t_ns, magnetic_to_true_wxyz(out.q_enu_sensor_wxyz, decl))
            b = out.bias_rad_s
            bias_err = _bias_err_deg_h(b[-1] if b is not None and np.ndim(b) == 2 else b, bias_ref)
            results[(gyro_file, key)] = {"rmse": sc.rmse_deg}
            rows.append((label, fmt(sc.rmse_deg), fmt(sc.mean_deg), fmt(sc.tilt_rmse_deg), fmt(sc.max_deg, ".1f"),
                         str(sc.n), "-", fmt(bias_err, ".0f"), fmt(wall, ".2f")))
    trial, meas, x, decl = head_info
    span_s = (int(meas.gyro_t_ns[-1]) - int(meas.gyro_t_ns[0])) * 1e-9
    head = (f"### {name} ({span_s:.0f} s; {len(meas.gyro_t_ns)} gyro samples at {1.0 / x.dt_s:.1f} Hz, "
            f"{len(meas.mag_t_ns)} magnetometer samples; time offset to Qualisys {trial.time_offset_s:+.2f} s"
            f"{'; QUICK: first %.0f s' % args.max_s if args.max_s else ''})\n")
    info = (f"IGRF-14 declination at the site and date: {decl:+.2f} deg (the peers are rotated by it); our "
            f"reference field's declination: " + (f"{ours_decl:+.2f} deg" if ours_decl is not None else
                                                  "not in the summary")
            + f". Phone OS gyro-bias estimate: {np.round(os_bias * DEG_H_PER_RAD_S).tolist()} deg/h (bias column: "
              f"|final estimate - OS estimate|, against 0 on the OS-calibrated gyro; peers without a bias "
              f"output: -).\n")
    table = md_table(["estimator, input", "RMSE deg", "mean deg", "tilt RMSE deg", "max deg", "scored samples",
                      "mag gated", "bias err deg/h", "wall s"], rows, "lrrrrrrrr")
    return head + "\n" + info + "\n" + table + "\n", results


def verdict(all_results: dict) -> str:
    lines = ["### Issue #16 criteria (phones)\n",
             "Ours = isam2 with defaults on the default log; the best peer = the lowest RMSE of VQF, offlineVQF and "
             "imufusion over both inputs (each peer given the OS-calibrated gyro as well, which suits them).\n"]
    for name, res in all_results.items():
        peers = [(v["rmse"], f"{k[1]} on the {k[0]} gyro") for k, v in res.items()
                 if k[1] in PEER_KEYS and np.isfinite(v["rmse"])]
        best = min(peers) if peers else (float("nan"), "-")
        ours = res.get(("uncalibrated", "isam2"), {}).get("rmse", float("nan"))
        ok = bool(np.isfinite(ours) and ours <= best[0])
        lines.append(f"- {name}: ours RMSE {fmt(ours)} deg against the best peer's {fmt(best[0])} deg ({best[1]}): "
                     f"{'MET' if ok else 'NOT MET'}")
    und = all_results.get(UNDISTURBED, {}).get(("uncalibrated", "isam2"), {})
    if "gated_frac" in und:
        g = und["gated_frac"]
        lines.append(f"- {UNDISTURBED}: {100 * g:.1f} % of the magnetometer samples gated (limit "
                     f"{100 * GATE_LIMIT:.0f} %): {'MET' if g <= GATE_LIMIT else 'NOT MET'}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    sys.stdout.reconfigure(line_buffering=True)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="undisturbed trial only, first 40 s, isam2 + peers")
    ap.add_argument("--max-s", type=float, default=None, help="crop each trial to this Qualisys time (s)")
    ap.add_argument("--trials", default=",".join(TRIALS), help="comma list of trial folders")
    args = ap.parse_args(argv)
    trials = [t.strip() for t in args.trials.split(",") if t.strip()]
    if args.quick:
        trials, args.max_s = [UNDISTURBED], args.max_s or 40.0
    t_start = time.perf_counter()
    print("# Handheld phone trials (Inria smartphone benchmark): ours against VQF, offlineVQF, imufusion\n")
    print(f"Machine: {machine()}  ")
    print(f"Versions: {versions_line(('gtsam', 'numpy', 'scipy', 'vqf', 'imufusion'))}  ")
    print(f"Load average at start: {load_average()}\n")
    print("Every row of ours is `fusion run LOG --frame enu` with no tuning flag on the log of `fusion import "
          "android DIR` (defaults: uncalibrated gyro, the OS's hard-iron-calibrated magnetometer), read at every "
          "gyro sample from `/fusion/imu`. Scored the benchmark's way: geodesic angle (heading included) to the "
          "Qualisys attitude slerped onto the estimate's stamps over Qualisys time 0-120 s; see the script's "
          "docstring for the peers' inputs and the declination.\n")
    missing = [t for t in trials if not os.path.isdir(os.path.join(DATA_DIR, t))]
    if missing:
        print(f"Smartphone trials not found in {DATA_DIR}: {', '.join(missing)}; nothing measured.\n")
        return 0
    all_results = {}
    with tempfile.TemporaryDirectory(prefix="bench_phones_") as tmp:
        for name in trials:
            md, res = bench_trial(name, args, tmp)
            all_results[name] = res
            print(md)
    print(verdict(all_results))
    print(f"_bench_phones.py wall time {time.perf_counter() - t_start:.0f} s; load average at the end: "
          f"{load_average()}._")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
