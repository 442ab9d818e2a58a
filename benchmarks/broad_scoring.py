"""BROAD trials for the benchmarks: loading (``load_broad``: ``logs.importers.broad`` or h5py) and scoring against
the optical truth (``truth_at_times`` slerps it to each estimate's own stamp; ``_score_rows``: RMSE, tilt, bias
error against the rest-phase mean). Used by ``bench_peers.py``; tested by tests/test_bench_scoring.py.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Optional

import numpy as np

import time

from common import fmt, md_table, slice_meas
from peers import (PEERS, Q_ENU_NWU_WXYZ, ImuArrays, _quat_mult_wxyz, peer_available, run_ahrs_ekf, run_ahrs_madgwick,
                   run_ahrs_mahony, run_imufusion, run_vqf_batch, run_vqf_offline)

DEG_H_PER_RAD_S = 180.0 / math.pi * 3600.0
OUR_ESTIMATORS = ("isam2", "fixed-lag", "batch", "mekf", "thesis-kf")
HERE = os.path.dirname(os.path.abspath(__file__))
BROAD_DIR = os.path.join(os.path.dirname(HERE), "..", "shared", "data", "broad")
BROAD_TRIALS = ("02_undisturbed_slow_rotation_B", "05_undisturbed_slow_rotation_with_breaks_B")
# Without logs.importers.broad: its site and start (the BROAD lab at TU Berlin, documented, not measured:
# a kilometre moves the IGRF field direction by < 0.05 deg; the files carry no date).
BROAD_SITE_LAT_DEG, BROAD_SITE_LON_DEG, BROAD_SITE_ALT_M = 52.5167, 13.3233, 80.0
BROAD_START_T_NS = 1_577_836_800_000_000_000     # 2020-01-01T00:00Z


# ----------------------------------------------------------------------------- rotations and scoring

def _rot(q_wxyz: np.ndarray):
    from scipy.spatial.transform import Rotation
    return Rotation.from_quat(np.asarray(q_wxyz)[..., [1, 2, 3, 0]])


def _rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")


def angle_errors_deg(q_est_wxyz: np.ndarray, q_true_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic angle between estimate and truth, and the tilt error (angle between the two "up"
    directions seen in the body), degrees, row-wise. Rows with NaN give NaN."""
    bad = ~(np.all(np.isfinite(q_est_wxyz), 1) & np.all(np.isfinite(q_true_wxyz), 1))
    qe = np.where(bad[:, None], [1.0, 0, 0, 0], q_est_wxyz)
    qt = np.where(bad[:, None], [1.0, 0, 0, 0], q_true_wxyz)
    Re, Rt = _rot(qe), _rot(qt)
    ang = np.degrees((Re * Rt.inv()).magnitude())
    up_e, up_t = Re.inv().apply([0.0, 0.0, 1.0]), Rt.inv().apply([0.0, 0.0, 1.0])
    tilt = np.degrees(np.arccos(np.clip(np.sum(up_e * up_t, axis=1), -1.0, 1.0)))
    ang[bad], tilt[bad] = np.nan, np.nan
    return ang, tilt


def rmse_after_constant_frame_deg(q_est_wxyz: np.ndarray, q_true_wxyz: np.ndarray) -> float:
    """RMSE after the best constant rotation of the estimate's reference frame (a generous score for a
    peer whose earth frame is not ours: in orbit the peers' frame is defined by what they take for
    gravity and the field)."""
    ok = np.all(np.isfinite(q_est_wxyz), 1)
    if ok.sum() < 2:
        return float("nan")
    Re, Rt = _rot(q_est_wxyz[ok]), _rot(q_true_wxyz[ok])
    C = (Rt * Re.inv()).mean()
    return _rms(np.degrees(((C * Re) * Rt.inv()).magnitude()))


# ----------------------------------------------------------------------------- data

def _load_h5(path: str):
    import h5py
    with h5py.File(path, "r") as f:
        return {k: np.asarray(f[k]) for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement")}, \
            float(f.attrs["sampling_rate"])


@dataclass
class BroadTrial:
    name: str
    rate_hz: float
    imu: ImuArrays
    q_true_wxyz: np.ndarray      # (N, 4) sensor -> ENU (magnetic north), NaN where the optical track was lost
    movement: np.ndarray         # (N,) bool
    bias_rest_rad_s: np.ndarray  # mean gyro over the rest (movement == False) samples
    n_rest: int
    meas: object                 # fusion.types.Measurements (frame 'enu' truth, BROAD site)
    reader: str = "h5py"         # 'logs.importers.broad' or 'h5py'


def load_broad(trial: str, max_s: Optional[float]) -> BroadTrial:
    """A BROAD trial: arrays for the peers, Measurements for ours. Read with the project's importer
    (``logs.importers.broad.read_broad``: site, start date, units) when it is there, else with h5py
    here (the layout of shared/data/README.md; the same conversion: uT -> T, truth frame 'enu')."""
    import dataclasses as dc
    path = os.path.join(BROAD_DIR, trial + ".hdf5")
    try:
        from logs.importers.broad import read_broad
    except ImportError:
        read_broad = None
    if read_broad is not None:
        bt = read_broad(path)
        meas = bt.meas
        rate = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
        gyr, acc, mag = meas.omega_body_rad_s, meas.accel_body_m_s2, meas.b_body_T * 1e6
        q_all, mov_all = bt.q_truth_wxyz, bt.movement.astype(bool)
        reader = "logs.importers.broad"
    else:
        from fusion.types import Measurements, Site, Truth
        d, rate = _load_h5(path)
        gyr, acc, mag = d["imu_gyr"], d["imu_acc"], d["imu_mag"]
        q_all, mov_all = d["opt_quat"], d["movement"].astype(bool)
        t_ns = BROAD_START_T_NS + np.rint(np.arange(len(gyr)) * (1e9 / rate)).astype(np.int64)
        ok = np.all(np.isfinite(q_all), axis=1)
        truth = Truth(frame="enu", attitude_t_ns=t_ns[ok], q_ref_body_wxyz=q_all[ok])
        meas = Measurements(gyro_t_ns=t_ns, omega_body_rad_s=gyr, mag_t_ns=t_ns.copy(), b_body_T=mag * 1e-6,
                            accel_body_m_s2=acc, site=Site(BROAD_SITE_LAT_DEG, BROAD_SITE_LON_DEG, BROAD_SITE_ALT_M),
                            truth=truth, source=f"broad:{trial}")
        reader = "h5py"
    bias_rest = gyr[~mov_all].mean(axis=0)          # the rest mean from the whole trial
    # cropped: keep the rest at the start (the alignment needs it) and max_s seconds of movement after it
    first_move = int(np.argmax(mov_all))
    n = len(gyr) if max_s is None else min(len(gyr), first_move + int(round(max_s * rate)))
    if n < len(gyr):
        meas = dc.replace(meas, gyro_t_ns=meas.gyro_t_ns[:n], omega_body_rad_s=meas.omega_body_rad_s[:n],
                          mag_t_ns=meas.mag_t_ns[:n], b_body_T=meas.b_body_T[:n],
                          accel_body_m_s2=meas.accel_body_m_s2[:n])
    from fusion import field
    dip_deg = field.field_summary(meas.site.lat_deg, meas.site.lon_deg, meas.site.alt_m,
                                  int(meas.gyro_t_ns[0])).inclination_deg     # ahrs EKF's magnetic_ref
    imu = ImuArrays(gyr[:n], acc[:n], mag[:n], 1.0 / rate, dip_deg)
    return BroadTrial(trial, rate, imu, q_all[:n], mov_all[:n], bias_rest, int((~mov_all).sum()), meas, reader)


def truth_at_times(trial: BroadTrial, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The optical truth at arbitrary stamps ``t_ns`` (int64 ns on the log's clock), slerped between the two
    IMU samples around each stamp (BROAD's truth is synchronised with the IMU samples), and the mask of
    stamps that count: both neighbours tracked (finite) and both in ``movement``. An estimate whose stamp
    is not a sample stamp (ours: the gyro stamps less the modelled gyro delay, fusion.estimators.setup) is
    compared with the truth at ITS time: rounding such a stamp to a sample index is off by half a sample or
    more (a whole one where round-half-to-even alternates between the neighbours), 0.2-0.4 deg at BROAD's
    2 rad/s (tests/test_bench_scoring.py). The peers' stamps are the sample stamps: their truth is exact."""
    from scipy.spatial.transform import Rotation
    t_s = np.asarray(trial.meas.gyro_t_ns[:len(trial.imu)], dtype=np.int64)
    t = np.asarray(t_ns, dtype=np.int64)
    i = np.clip(np.searchsorted(t_s, t, side="right") - 1, 0, len(t_s) - 2)
    a = (t - t_s[i]).astype(float) / (t_s[i + 1] - t_s[i]).astype(float)
    inside = (a >= 0.0) & (a <= 1.0)
    q0, q1 = trial.q_true_wxyz[i], trial.q_true_wxyz[i + 1]
    ok = inside & np.all(np.isfinite(q0), 1) & np.all(np.isfinite(q1), 1)
    ok &= trial.movement[i] & trial.movement[i + 1]
    q = np.full((len(t), 4), np.nan)
    if ok.any():
        R0, R1 = _rot(q0[ok]), _rot(q1[ok])
        Ri = R0 * Rotation.from_rotvec((R0.inv() * R1).as_rotvec() * np.clip(a[ok], 0.0, 1.0)[:, None])
        q[ok] = Ri.as_quat()[:, [3, 0, 1, 2]]
    return q, ok


def _score_rows(trial: BroadTrial, t_ns: np.ndarray, q: np.ndarray, b: Optional[np.ndarray]):
    """RMSE total / tilt at stamps ``t_ns`` against the truth at those stamps (``truth_at_times``; movement
    & tracked ones), bias errors vs rest mean."""
    q_true, ok = truth_at_times(trial, t_ns)
    ang, tilt = angle_errors_deg(q[ok], q_true[ok])
    nan_pct = 100.0 * float(np.mean(~np.isfinite(ang))) if ang.size else float("nan")
    b_fin = b_rms = None
    if b is not None:
        if b.ndim == 1:
            b_fin = float(np.linalg.norm(b - trial.bias_rest_rad_s)) * DEG_H_PER_RAD_S
        else:
            b_fin = float(np.linalg.norm(b[-1] - trial.bias_rest_rad_s)) * DEG_H_PER_RAD_S
            b_rms = _rms(np.linalg.norm(b[ok] - trial.bias_rest_rad_s, axis=1)) * DEG_H_PER_RAD_S
    return (_rms(ang[np.isfinite(ang)]), _rms(tilt[np.isfinite(tilt)]), float(np.nanmax(ang)) if np.isfinite(ang).any()
            else float("nan"), int(ok.sum()), nan_pct, b_fin, b_rms)


# ----------------------------------------------------------------------------- the BROAD section

def broad_config(meas=None):
    """Our config on BROAD: what `fusion run LOG --frame enu --declination 0` resolves (BROAD's north is
    magnetic; fusion.estimators.setup: the log names no sensor we have, so its numbers come from the
    data). Returns (config, note)."""
    from fusion.estimators import EstimatorConfig
    if meas is None:
        return EstimatorConfig(frame="enu", declination_deg=0.0), "declination_deg=0"
    from fusion.estimators.setup import RunOptions, resolve
    return resolve(meas, RunOptions(frame="enu", declination_deg=0.0)).config, "fusion run defaults, declination 0"


def real_sensor_config(meas, config):
    """The settings `fusion run` offers for real sensors without a profile (the same as
    tests/test_real_data.py): noise from the log's rest phases and field spread
    (``--noise-from-log``), the magnetometer for heading only with tilt from gravity
    (``--mag-model yaw``), keyframes every 0.5 s."""
    from fusion.calibrate import real_sensor_noise
    kf = 0.5
    return config.replace(keyframe_dt_s=kf, mag_model="yaw", **real_sensor_noise(meas, kf).overrides())


def declination_check(meas, config) -> tuple[bool, float]:
    """Does ``declination_deg=0`` change our reference field (is the option wired in)? And the IGRF
    declination at the site (deg): the heading offset ours carry when it is not."""
    from fusion import field
    from fusion.estimators.problem import build_problem
    short = slice_meas(meas, 1.0)
    decl = field.field_summary(meas.site.lat_deg, meas.site.lon_deg, meas.site.alt_m,
                               int(meas.gyro_t_ns[0])).declination_deg
    if getattr(config, "declination_deg", None) is None:
        return False, decl
    # against the same log resolved without the option (on the ground a sensor we do not know gets a local
    # field whose declination is set when it is resolved: replacing the config's field afterwards changes nothing)
    from fusion.estimators.setup import RunOptions, resolve
    b0 = build_problem(short, config).b_ref_T
    b1 = build_problem(short, resolve(short, RunOptions(frame=config.frame)).config).b_ref_T
    applied_deg = math.degrees(math.atan2(b1[0, 0], b1[0, 1]) - math.atan2(b0[0, 0], b0[0, 1]))
    return abs(applied_deg) > 0.5 * abs(decl) > 0.0, decl


BROAD_LAB_MAG_SIGMA_T = 2e-6      # second run of ours: the lab field differs from IGRF by ~6 uT and ~2 deg
BROAD_LAB_ESTIMATORS = ("isam2", "mekf")
THESIS_KF_NOTE = ("per-axis Euler model for a near-level FRD body; BROAD's IMU sits z-up (roll 180 deg in NED), "
                  "where body rates are not Euler rates")


def lab_field(trial: BroadTrial) -> dict:
    """The lab field seen through the optical truth: mean of R_enu_sensor b_sensor (uT), its dip and its
    declination from BROAD's (magnetic) north."""
    ok = np.all(np.isfinite(trial.q_true_wxyz), 1)
    b_enu = _rot(trial.q_true_wxyz[ok]).apply(trial.imu.mag_uT[ok]).mean(axis=0)
    return {"total_uT": float(np.linalg.norm(b_enu)),
            "dip_deg": math.degrees(math.atan2(-b_enu[2], math.hypot(b_enu[0], b_enu[1]))),
            "decl_deg": math.degrees(math.atan2(b_enu[0], b_enu[1]))}


def _our_rows(trial: BroadTrial, name: str, config, suffix: str) -> list[tuple]:
    from fusion.estimators import get_estimator
    n = len(trial.imu)
    t0 = time.perf_counter()
    try:
        est = get_estimator(name)(trial.meas, config)
    except Exception as exc:
        return [(f"{name}{suffix} (ours)", f"failed: `{type(exc).__name__}: {str(exc)[:60]}`", "", "", "", "", "", "",
                 "")]
    wall = time.perf_counter() - t0
    rows = []
    from fusion.estimators.dense import dense_estimate
    every = dense_estimate(est, trial.meas, config)        # what /fusion/imu holds: every gyro sample
    for e, lab in ((every, f"{name}{suffix} (ours, every sample)"), (est, f"{name}{suffix} (ours, epochs)"),
                   (est.filtered, f"{name}{suffix}, filtered (ours)")):
        if e is None:
            continue
        r = _score_rows(trial, e.t_ns, e.q_ref_body_wxyz, e.gyro_bias_body_rad_s)
        counts = e.diagnostics.get("counts", {}) or {}
        note = f"gravity factors {counts['gravity_used']}" if counts.get("gravity_used") else ""
        if name == "thesis-kf":
            note = THESIS_KF_NOTE
        rows.append((lab,) + _fmt_score(r) + (fmt(wall, ".1f") if e is est else "", note))
    return rows


def section_broad(trials: list[BroadTrial], args) -> str:
    config, cfg_note = broad_config(trials[0].meas)
    lab_cfg = config.replace(mag_sigma_T=BROAD_LAB_MAG_SIGMA_T)
    md = ["## Accuracy on BROAD (real data, optical truth)\n"]
    applied, decl = declination_check(trials[0].meas, config)
    lf = lab_field(trials[0])
    s = trials[0].meas.site
    site = (f"the BROAD lab (TU Berlin, {s.lat_deg} N {s.lon_deg} E, {s.alt_m:g} m; trials read with "
            f"`{trials[0].reader}`)")
    if applied:
        md.append(f"Ours: frame 'enu' at {site}, IGRF-14 field with `declination_deg=0` (magnetic north, as "
                  f"BROAD's truth).")
    else:
        md.append(f"Ours: frame 'enu' at {site}, IGRF-14 field. **NOTE: this build does not apply a zero "
                  f"declination ({cfg_note}: the option is absent or not wired into the reference field), so our "
                  f"heading is referenced to geographic north and every row of ours carries the IGRF "
                  f"declination there, {decl:+.1f} deg, as heading error.** BROAD's truth is magnetic north.")
    md.append(f"The lab field seen through the optical truth (trial {trials[0].name[:2]}): {lf['total_uT']:.1f} uT, "
              f"dip {lf['dip_deg']:.1f} deg, {lf['decl_deg']:+.1f} deg from BROAD's north; IGRF there: "
              f"{_igrf_total_uT(trials[0].meas):.1f} uT, dip {trials[0].imu.mag_dip_deg:.1f} deg. Ours fit the "
              f"full 3-D IGRF field, so a dip mismatch pulls their tilt; the peers take only heading from the "
              f"magnetometer. Rows `(ours, every sample)` / `(ours, epochs)`: what `fusion run LOG --frame enu "
              f"--declination 0` does (the log names no sensor we have: noise, field and priors from the data, "
              f"`mag_sigma_T` {config.mag_sigma_T * 1e9:.0f} nT on trial {trials[0].name[:2]}; BROAD's IMU is a "
              f"myon aktos-t), scored at every gyro sample (/fusion/imu) and at the estimator's epochs; rows "
              f"`lab sigma`: `mag_sigma_T` = {BROAD_LAB_MAG_SIGMA_T * 1e6:.0f} uT, the size of that mismatch; rows "
              f"`real-sensor settings`: what `fusion run --noise-from-log --mag-model yaw --keyframe-dt 0.5` "
              f"does (noise from the log's rest phases, magnetometer for heading only, tilt from gravity). "
              f"The peers are scored at every sample, all "
              f"over the `movement` samples with optical truth. Tilt = angle between the estimated and true "
              f"vertical. Bias error: |b_est - b_rest| (deg/h; final, and RMS over the scored samples) against "
              f"the mean gyro over the trial's rest samples (movement == False; BROAD documents it as the bias "
              f"for trial 05). ahrs EKF: `magnetic_ref` = IGRF dip at the lab.\n")
    for trial in trials:
        rows = []
        n = len(trial.imu)
        config, _ = broad_config(trial.meas)
        for name in OUR_ESTIMATORS:
            rows += _our_rows(trial, name, config, "")
        for name in BROAD_LAB_ESTIMATORS:
            rows += [r for r in _our_rows(trial, name, lab_cfg, ", lab sigma") if "filtered" not in r[0]]
        rs_cfg = real_sensor_config(trial.meas, config)
        for name in ("isam2", "batch", "mekf"):
            rows += _our_rows(trial, name, rs_cfg, ", real-sensor settings")
        for key, (label, fn, _) in PEERS.items():
            if not peer_available(key):
                rows.append((label, "not installed", "", "", "", "", "", "", ""))
                continue
            t0 = time.perf_counter()
            try:
                out = fn(trial.imu)
            except Exception as exc:
                rows.append((label, f"failed: `{type(exc).__name__}: {str(exc)[:60]}`", "", "", "", "", "", "", ""))
                continue
            wall = time.perf_counter() - t0
            r = _score_rows(trial, trial.meas.gyro_t_ns[:n], out.q_enu_sensor_wxyz, out.bias_rad_s)
            note = "bias: final integral term" if key == "ahrs-mahony" else ""
            rows.append((label,) + _fmt_score(r) + (fmt(wall, ".1f"), note))
        crop = f", cropped to {args.broad_max_s:.0f} s of movement" if args.broad_max_s else ""
        md.append(f"### BROAD {trial.name} ({n / trial.rate_hz:.0f} s at {trial.rate_hz:.3f} Hz{crop}; rest-mean "
                  f"bias {np.round(trial.bias_rest_rad_s, 4).tolist()} rad/s from {trial.n_rest} samples)\n")
        md.append(md_table(["estimator", "RMSE deg", "tilt RMSE deg", "max deg", "scored samples",
                            "bias err final deg/h", "bias err RMS deg/h", "wall s", "note"], rows, "lrrrrrrrl"))
        md.append("")
    return "\n".join(md) + "\n"


def _fmt_score(r) -> tuple:
    rmse, tilt, mx, n_ok, nan_pct, b_fin, b_rms = r
    rm = fmt(rmse, ".2f") + (f" ({nan_pct:.0f} % NaN)" if nan_pct and nan_pct > 0 else "")
    return (rm, fmt(tilt, ".2f"), fmt(mx, ".1f"), str(n_ok), fmt(b_fin, ".0f"), fmt(b_rms, ".0f"))


def _igrf_total_uT(meas) -> float:
    from fusion import field
    s = meas.site
    return field.field_summary(s.lat_deg, s.lon_deg, s.alt_m, int(meas.gyro_t_ns[0])).total_nT * 1e-3


def section_conventions(trial: Optional[BroadTrial], seconds: float) -> str:
    """Each mapping checked on BROAD, with the trap (unmapped / documented call) beside it."""
    out = ["## Peer frame conventions, checked on BROAD\n"]
    rows_doc = [
        ("imufusion 1.3.3", "`Ahrs.update(gyr_deg_s, acc_g, mag)`; `get_quaternion()`",
         "w,x,y,z; sensor -> earth of `settings.convention` (set as attribute: ENU)", "none (q_enu_sensor)"),
        ("vqf 2.1.2", "`VQF(Ts).updateBatch(gyr, acc, mag)['quat9D']`, `offlineVQF(...)['quat9D']`",
         "w,x,y,z; sensor -> ENU", "none"),
        ("ahrs 0.4 Madgwick", "`Madgwick(gyr, acc, mag, frequency).Q`", "w,x,y,z; sensor -> NWU",
         "q_enu_nwu (x) q (+90 deg about up)"),
        ("ahrs 0.4 Mahony", "`Mahony(gyr, acc, mag, frequency).Q`", "w,x,y,z; sensor -> ENU", "none"),
        ("ahrs 0.4 EKF", "`EKF(gyr, -acc, mag, frequency, frame='ENU', magnetic_ref=dip, q0=ecompass(+acc))`",
         "w,x,y,z; sensor -> ENU", "accelerometer negated in, q0 given"),
    ]
    out.append(md_table(["library", "call", "output (order; direction; earth frame)", "mapping applied here"],
                        rows_doc, "llll"))
    if trial is None:
        out.append("\nBROAD data not found: mappings not checked in this run.\n")
        return "\n".join(out)
    n = min(len(trial.imu), int(np.argmax(trial.movement)) + int(round(seconds * trial.rate_hz)))
    x = trial.imu.head(n)
    ok = trial.movement[:n] & np.all(np.isfinite(trial.q_true_wxyz[:n]), 1)
    qt = trial.q_true_wxyz[:n]

    def score(q):
        return _rms(angle_errors_deg(q, qt)[0][ok])

    rows = []
    checks = [
        ("imufusion", "convention set as attribute", lambda: run_imufusion(x).q_enu_sensor_wxyz,
         "`AhrsSettings(convention=CONVENTION_ENU)` keyword (ignored: NWU)",
         lambda: run_imufusion(x, convention_keyword=True).q_enu_sensor_wxyz),
        ("vqf-batch", "quat9D as is", lambda: run_vqf_batch(x).q_enu_sensor_wxyz, "-", None),
        ("vqf-offline", "quat9D as is", lambda: run_vqf_offline(x).q_enu_sensor_wxyz, "-", None),
        ("ahrs-madgwick", "NWU -> ENU applied", lambda: run_ahrs_madgwick(x).q_enu_sensor_wxyz,
         "`.Q` read as sensor -> ENU", "madgwick-raw"),
        ("ahrs-mahony", "`.Q` as is", lambda: run_ahrs_mahony(x).q_enu_sensor_wxyz,
         "`.Q` read as NWU and mapped", "mahony-nwu"),
        ("ahrs-ekf", "-acc and q0 = ecompass(+acc)", lambda: run_ahrs_ekf(x).q_enu_sensor_wxyz,
         "documented `EKF(frame='ENU')`, real acc", lambda: run_ahrs_ekf(x, documented_enu=True).q_enu_sensor_wxyz),
    ]
    q_inv_map = np.array([Q_ENU_NWU_WXYZ[0], 0.0, 0.0, -Q_ENU_NWU_WXYZ[3]])
    for key, used, fn, alt_name, alt in checks:
        if not peer_available(key):
            rows.append((PEERS[key][0], used, "not installed", alt_name, "-"))
            continue
        try:
            q = fn()
            e_used = score(q)
            if alt == "madgwick-raw":       # undo our mapping: the library's own output read as ENU
                e_alt = score(_quat_mult_wxyz(q_inv_map, q))
            elif alt == "mahony-nwu":
                e_alt = score(_quat_mult_wxyz(Q_ENU_NWU_WXYZ, q))
            elif alt is not None:
                e_alt = score(alt())
            else:
                e_alt = None
            rows.append((PEERS[key][0], used, fmt(e_used, ".1f"), alt_name, fmt(e_alt, ".1f")))
        except Exception as exc:
            rows.append((PEERS[key][0], used, f"{type(exc).__name__}", alt_name, "-"))
    out.append(f"\nRMSE (deg) over the movement samples of the first {n / trial.rate_hz:.0f} s of BROAD "
               f"{trial.name[:2]} (the rest before the movement and its first {seconds:.0f} s), heading included:\n")
    out.append(md_table(["peer", "as run here", "RMSE deg", "the trap / other reading", "RMSE deg"], rows,
                        "llrlr"))
    return "\n".join(out) + "\n"
