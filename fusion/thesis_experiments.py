"""The experiments of ``fusion thesis`` (``run_thesis``): the thesis's setup, the simulated records, the
estimators on them and the numbers beside their bounds (``fusion.thesis_bounds``); the table and the
figures are in ``fusion.thesis_report``.

The thesis's experiments rerun on simulated data with its sensors (MPU6050 gyro, HMC5883L
magnetometer) and its 50 ms sampling (gyro and magnetometer at 20 Hz), each number set
beside the physical bound for those sensors.

Experiments (``run_thesis``), all on the simulator's ``lab-static`` / ``lab-turn`` scenarios, frame
'ned', noise model from ``fusion.estimators.setup.resolve`` (what ``fusion run`` gives a log naming these
sensors; on the 20 s turn a keyframe at every gyro sample so the heading error has one point per 50 ms):

1. **90 s static record** (thesis figures 5.29-5.31): the first 90 s of the static record, the three
   gyro axes in deg/s against time; per-axis mean and std.
2. **One-hour static drift** per axis, the accumulated angle at rest divided by the hours
   (``fusion.characterize``'s ``drift_deg_h``). The thesis measured -33.8510, -32.0197, +30.7415 deg/h.
   CIRCULAR: the simulator's mpu6050 profile takes exactly these numbers as its mean turn-on bias
   (plus a seeded 3 deg/h spread and a rate random walk), so matching them is a configuration, not an
   independent reproduction; the table says so.
3. **Drift after Kalman compensation** (the thesis claims within +-0.01 deg/h). OUR INTERPRETATION:
   the drift a gyro compensated with the estimated bias would still show at rest, i.e. the error of
   the estimated bias averaged over the record::

       residual_drift = mean_t (b_true(t) - b_hat(t))      (= E[mean(gyro - b_hat)] at rest)

   for thesis-kf, mekf and isam2 on the static record (with its accelerometer): for the filters the
   mean of their at-the-time estimates (what compensating online gives), for isam2 of the smoothed
   ones. Its reported sigma is sqrt of the record-mean bias variance (>= the sigma of the record-mean
   error, by Cauchy-Schwarz). The in-sample mean of
   (gyro - b_hat) over the SAME record the bias was fitted to differs from it by the record's mean
   noise (N / sqrt(T)) and is not bounded by the CRLB below (an estimator can fit the record's own
   noise); it is in the JSON as ``in_sample_mean_gyro_minus_bias_deg_h``.
4. **The ~60 deg turn, three standard deviations** (thesis: gyro alone 4.1379, Kalman 1.0326, sensor
   fusion 0.0115 deg). OUR INTERPRETATION: the standard deviation (and, in the JSON, the RMS) of the
   heading (yaw) error against truth over the whole 20 s ``lab-turn`` record (rest, turn, rest); the
   yaw error is the component about NED down of the rotation vector of R_est R_true^T. "Gyro alone":
   the raw gyro (bias included) integrated from the TRUE initial attitude, trapezoidal rule on the
   stamps moved back by the low-pass delay (the best a gyro alone can do with its samples; a naive
   zero-order hold on the raw stamps is in the JSON). "Kalman": thesis-kf. "Sensor fusion": isam2
   (smoothed) and mekf, plus isam2 with ``mag_model='heading'`` (the thesis's tilt-compensated compass,
   the closest to the thesis's fusion).

A finding the turn made visible: holding each gyro sample over the interval that FOLLOWS its stamp
lags the sampled rate by half a period (25 ms at 20 Hz); at the turn's 24 deg/s that is a ~0.6 deg
transient that dominated every estimator's heading error. ``config_from_profiles`` now holds each sample
around its stamp (``gyro_delay_s`` includes half a period); the turn rows give each estimator with that
default and, for comparison, with the start-of-interval hold ("start-hold").

``--quick`` shortens the one-hour static record to ``QUICK_DRIFT_S`` (the bounds then follow that T).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np

if TYPE_CHECKING:   # scipy is imported where used: `fusion --help` registers the thesis command
    from scipy.spatial.transform import Rotation

from fusion.defaults import THESIS_DEFAULT_SEED as DEFAULT_SEED, THESIS_QUICK_DRIFT_S as QUICK_DRIFT_S
from fusion.errors import ConfigError, FusionError
from fusion.thesis_bounds import (bias_bound_rad_s, bias_mean_bound_rad_s, gyro_only_expected_heading,
                                  heading_bound, p_efficient_bias, prob_record_std_at_most)
from fusion.units import DEG2RAD, DEG_H_PER_RAD_S, RAD2DEG, S_PER_H

# ----------------------------------------------------------------------------- the thesis's setup

GYRO_RATE_HZ = 20.0                       # 50 ms sampling (the mpu6050's 5 Hz low-pass needs > 11.1 Hz)
MAG_RATE_HZ = 20.0
STATIC_RECORD_S = 90.0                    # figures 5.29-5.31
DRIFT_S = 3600.0                          # the one-hour static drift test
GYRO_PROFILE = "mpu6050"
MAG_PROFILE = "hmc5883l"
STATIC_ESTIMATORS = ("thesis-kf", "mekf", "isam2")
TURN_METHODS = ("thesis-kf", "mekf", "isam2", "isam2-heading")   # isam2-heading: mag_model='heading'

THESIS_DRIFT_DEG_H = (-33.8510, -32.0197, 30.7415)
THESIS_COMPENSATED_DRIFT_DEG_H = 0.01     # "within +-0.01 deg/h" after Kalman compensation
THESIS_TURN_STD_DEG = {"gyro alone": 4.1379, "kalman": 1.0326, "fusion": 0.0115}

ProgressFn = Optional[Callable[[str], None]]


# ----------------------------------------------------------------------------- helpers

def _gyro_noise_density_eff(profile, rate_hz: float) -> float:
    """Gyro white-noise density including quantisation (LSB^2 / 12 per sample at ``rate_hz``)."""
    q = profile.lsb_rad_s**2 / 12.0 / rate_hz if profile.quantize else 0.0
    return math.sqrt(profile.noise_density_rad_s_sqrt_hz**2 + q)


def _yaw_error_rad(R_est: Rotation, R_true: Rotation) -> np.ndarray:
    """Heading error: the NED-down component of the rotation vector of R_est R_true^T."""
    return (R_est * R_true.inv()).as_rotvec()[:, 2]


def _stats_deg(e_rad: np.ndarray) -> dict:
    e = np.asarray(e_rad) * RAD2DEG
    return {"std_deg": float(np.std(e)), "rms_deg": float(np.sqrt(np.mean(e**2))),
            "max_abs_deg": float(np.max(np.abs(e))), "n": int(len(e))}


def uses_gravity(est) -> bool:
    """Whether an estimate measured gravity (tilt) beyond the initial alignment: thesis-kf's roll and
    pitch from the accelerometer, or the graph's / MEKF's gravity factor when present and used."""
    diag = est.diagnostics
    if diag.get("angle_source", {}).get("roll_pitch") == "accelerometer":
        return True
    return int(diag.get("counts", {}).get("gravity_used", 0)) > 0


def gyro_only_attitude(meas, delay_s: float, query_t_ns: np.ndarray, R0: Rotation,
                       trapezoid: bool = True) -> Rotation:
    """The raw gyro (bias included) integrated from R0 at the first gyro stamp, evaluated at query times.

    Sample k is the rate at ``t_k - delay_s``; trapezoid: the rate is linear between samples (the last
    held); otherwise each sample is held until the next (zero-order hold).
    """
    from scipy.spatial.transform import Rotation
    t0 = int(meas.gyro_t_ns[0])
    s = (meas.gyro_t_ns - t0) * 1e-9 - delay_s
    w = meas.omega_body_rad_s
    dt = np.diff(s)
    inc = 0.5 * (w[:-1] + w[1:]) if trapezoid else w[:-1]
    steps = Rotation.from_rotvec(inc * dt[:, None]).as_matrix()
    cum = np.empty((len(s), 3, 3))
    cum[0] = R0.as_matrix()
    for k in range(len(steps)):
        cum[k + 1] = cum[k] @ steps[k]
    tq = (np.asarray(query_t_ns) - t0) * 1e-9
    j = np.clip(np.searchsorted(s, tq, side="right") - 1, 0, len(s) - 1)
    h = tq - s[j]
    jn = np.minimum(j + 1, len(s) - 1)
    if trapezoid:
        part = w[j] * h[:, None] + (w[jn] - w[j]) * (h**2 / (2.0 * np.append(dt, dt[-1])[j]))[:, None]
        part[j == len(s) - 1] = (w[j] * h[:, None])[j == len(s) - 1]
    else:
        part = w[j] * h[:, None]
    return Rotation.from_matrix(cum[j]) * Rotation.from_rotvec(part)


# ----------------------------------------------------------------------------- the experiments

@dataclass(frozen=True)
class ThesisResult:
    """``numbers``: JSON-ready; ``series``: arrays for the figures (not in the JSON)."""

    numbers: dict
    series: dict = field(default_factory=dict)


def _static_drift(meas) -> tuple[list, str, Optional[str]]:
    """Accumulated drift per axis (deg/h) from fusion.characterize, or our own integral if unavailable."""
    try:
        from fusion.characterize import characterize
        res = characterize(meas, channel="gyro")
        return [float(x) for x in res["drift_deg_h"]], "fusion.characterize (drift_deg_h)", None
    except (ImportError, FusionError, KeyError) as exc:
        t_s = (meas.gyro_t_ns - meas.gyro_t_ns[0]) * 1e-9
        angle_rad = np.trapezoid(meas.omega_body_rad_s, t_s, axis=0)
        drift = angle_rad * RAD2DEG / (t_s[-1] / S_PER_H)
        return [float(x) for x in drift], "fusion.thesis (own integral)", f"{type(exc).__name__}: {exc}"


def _residual_drift(est, meas, u_body: np.ndarray) -> dict:
    """Residual drift (b_true - b_hat, record mean), its reported sigma, and the across-field part."""
    from fusion.metrics import truth_bias_at
    tt = meas.truth.bias_t_ns
    inside = (est.t_ns >= tt[0]) & (est.t_ns <= tt[-1])
    b_hat = est.gyro_bias_body_rad_s[inside]
    b_true = truth_bias_at(meas.truth, est.t_ns[inside])
    r = (b_true - b_hat).mean(axis=0)                                 # rad/s
    P_mean = est.cov_bias_rad2_s2[inside].mean(axis=0)                # >= Var of the mean error
    sig = np.sqrt(np.diag(P_mean))
    Pp = np.eye(3) - np.outer(u_body, u_body)
    r_perp = Pp @ r
    sig_perp = math.sqrt(max(float(np.trace(Pp @ P_mean @ Pp)) / 2.0, 0.0))
    # in-sample: mean over the gyro samples of (gyro - b_hat interpolated)
    tg = meas.gyro_t_ns
    bh_g = np.stack([np.interp((tg - tg[0]).astype(float), (est.t_ns - tg[0]).astype(float),
                               est.gyro_bias_body_rad_s[:, i]) for i in range(3)], axis=-1)
    in_sample = (meas.omega_body_rad_s - bh_g).mean(axis=0)
    return {
        "residual_drift_deg_h": (r * DEG_H_PER_RAD_S).tolist(),
        "reported_sigma_deg_h": (sig * DEG_H_PER_RAD_S).tolist(),
        "along_field_deg_h": float(r @ u_body * DEG_H_PER_RAD_S),
        "along_field_reported_sigma_deg_h": float(math.sqrt(max(u_body @ P_mean @ u_body, 0.0)) * DEG_H_PER_RAD_S),
        "across_field_deg_h": (r_perp * DEG_H_PER_RAD_S).tolist(),
        "across_field_norm_deg_h": float(np.linalg.norm(r_perp) * DEG_H_PER_RAD_S),
        "across_field_reported_sigma_deg_h": float(sig_perp * DEG_H_PER_RAD_S),
        "in_sample_mean_gyro_minus_bias_deg_h": (in_sample * DEG_H_PER_RAD_S).tolist(),
        "wall_time_s": est.diagnostics.get("wall_time_s"),
    }


def _static_experiments(seed: int, drift_s: float, progress) -> tuple[dict, dict]:
    from fusion.estimators.setup import RunOptions, resolve
    from fusion.estimators.registry import get_estimator
    from fusion.field import reference_field_T
    from fusion.sensors import get_gyro_profile, get_mag_profile
    from fusion.simulate.scenarios import simulate

    gp, mp = get_gyro_profile(GYRO_PROFILE), get_mag_profile(MAG_PROFILE)
    progress(f"simulating lab-static, {drift_s:.0f} s at {GYRO_RATE_HZ:g} Hz (seed {seed})")
    meas = simulate("lab-static", duration_s=drift_s, seed=seed, gyro_rate_hz=GYRO_RATE_HZ,
                    mag_rate_hz=MAG_RATE_HZ, gyro_profile=gp, mag_profile=mp)
    t_s = (meas.gyro_t_ns - meas.gyro_t_ns[0]) * 1e-9
    T_s = float(t_s[-1])

    # 1. the 90 s record
    first = t_s <= STATIC_RECORD_S
    w90_deg_s = meas.omega_body_rad_s[first] * RAD2DEG
    rec90 = {"duration_s": float(t_s[first][-1]), "mean_deg_s": w90_deg_s.mean(axis=0).tolist(),
             "std_deg_s": w90_deg_s.std(axis=0, ddof=1).tolist(), "n_samples": int(first.sum())}

    # 2. the static drift
    drift, drift_src, drift_fallback = _static_drift(meas)
    N = gp.noise_density_rad_s_sqrt_hz
    simple = bias_bound_rad_s(N, T_s)
    b0 = gp.turn_on_bias_body_rad_s * DEG_H_PER_RAD_S
    drift_out = {
        "duration_s": T_s, "drift_deg_h": drift, "source": drift_src, "fallback_reason": drift_fallback,
        "thesis_deg_h": list(THESIS_DRIFT_DEG_H),
        "profile_mean_turn_on_bias_deg_h": b0.tolist(),
        "profile_turn_on_spread_deg_h": gp.turn_on_bias_sigma_rad_s * DEG_H_PER_RAD_S,
        "true_bias_record_mean_deg_h": (meas.truth.gyro_bias_body_rad_s.mean(axis=0) * DEG_H_PER_RAD_S).tolist(),
        "measurement_precision_deg_h": simple * DEG_H_PER_RAD_S,
        "circular": True,
        "note": "configured from the thesis, not an independent reproduction: the mpu6050 profile's mean "
                "turn-on bias is the thesis's measured drift",
    }

    # 3. the drift after compensation
    cfg = resolve(meas, RunOptions(frame="ned")).config     # what `fusion run --frame ned` gives this log
    b_body = np.nanmean(meas.b_body_T, axis=0)
    u_body = b_body / np.linalg.norm(b_body)
    f_body = np.nanmean(meas.accel_body_m_s2, axis=0)
    b_ref = reference_field_T(meas, "ned", meas.mag_t_ns[:1])[0]
    N_eff = _gyro_noise_density_eff(gp, GYRO_RATE_HZ)
    sig_mag = cfg.mag_sigma_T
    sig_acc = gp.accel_noise_density_m_s2_sqrt_hz * math.sqrt(GYRO_RATE_HZ)

    def exact(angle_sigma):
        return bias_mean_bound_rad_s(N_eff, T_s, MAG_RATE_HZ, angle_sigma_rad=angle_sigma,
                                     bias_rw_rad_s2_sqrt_hz=gp.bias_rw_rad_s2_sqrt_hz,
                                     bias_prior_sigma_rad_s=cfg.gyro_bias_prior_sigma_rad_s)

    per_axis_both = []
    for e in np.eye(3):
        info = (np.linalg.norm(np.cross(e, b_body)) / sig_mag) ** 2
        if sig_acc > 0:
            info += (np.linalg.norm(np.cross(e, f_body)) / sig_acc) ** 2
        per_axis_both.append(exact(1.0 / math.sqrt(info)) if info > 0 else math.inf)
    across = exact(sig_mag / np.linalg.norm(b_body))
    bounds = {
        "formula": "N / sqrt(T)",
        "noise_density_deg_s_sqrt_hz": N * RAD2DEG,
        "T_s": T_s,
        "simple_deg_h": simple * DEG_H_PER_RAD_S,
        "simple_1h_deg_h": bias_bound_rad_s(N, 3600.0) * DEG_H_PER_RAD_S,
        "exact_gravity_and_field_per_axis_deg_h": [x * DEG_H_PER_RAD_S for x in per_axis_both],
        "exact_field_only_across_field_deg_h": across * DEG_H_PER_RAD_S,
        "field_only_per_axis": "unobservable (infinite): every body axis has a component along the field "
                               f"(u_body = {np.round(u_body, 3).tolist()})",
        "field_direction_body": u_body.tolist(),
        "field_ned_T": b_ref.tolist(),
        "bias_rw_rad_s2_sqrt_hz": gp.bias_rw_rad_s2_sqrt_hz,
        "gyro_noise_density_with_quantisation_deg_s_sqrt_hz": N_eff * RAD2DEG,
    }
    per_est = {}
    series_est = {}
    from scipy.stats import chi2
    for name in STATIC_ESTIMATORS:
        progress(f"estimating the static record with {name}")
        t0 = time.perf_counter()
        est = get_estimator(name)(meas, cfg)
        d = _residual_drift(est, meas, u_body)
        d["wall_time_s"] = time.perf_counter() - t0
        d["uses_gravity"] = uses_gravity(est)
        # the sensors' bound (gravity + field) applies to every estimator; one that measures no gravity
        # cannot reach it along the field (its own bound there is infinite)
        d["bound_deg_h"] = [x * DEG_H_PER_RAD_S for x in per_axis_both]
        z = np.asarray(d["residual_drift_deg_h"]) / np.asarray(d["bound_deg_h"])
        d["chi2_3dof"] = float(np.sum(z**2))
        d["p_below"] = float(chi2.cdf(d["chi2_3dof"], 3))           # P(an efficient estimator is this close)
        z2 = (d["across_field_norm_deg_h"] / bounds["exact_field_only_across_field_deg_h"]) ** 2
        d["across_field_chi2_2dof"] = float(z2)
        d["across_field_p_below"] = float(chi2.cdf(z2, 2))
        per_est[name] = d
        series_est[name] = (est.t_ns, est.gyro_bias_body_rad_s)
    # the thesis's +-0.01 deg/h against the bound (gravity + field, all axes)
    x = THESIS_COMPENSATED_DRIFT_DEG_H / DEG_H_PER_RAD_S
    p_axes = [p_efficient_bias(b, x) for b in per_axis_both]
    p_simple = p_efficient_bias(simple, x)
    claim = {
        "thesis_deg_h": THESIS_COMPENSATED_DRIFT_DEG_H,
        "bound_deg_h": simple * DEG_H_PER_RAD_S,
        "ratio_bound_to_claim": simple * DEG_H_PER_RAD_S / THESIS_COMPENSATED_DRIFT_DEG_H,
        "below_bound": bool(THESIS_COMPENSATED_DRIFT_DEG_H < simple * DEG_H_PER_RAD_S),
        "p_efficient_per_axis_simple": p_simple,
        "p_efficient_all_axes_simple": p_simple**3,
        "p_efficient_all_axes_exact": float(np.prod(p_axes)),
        "bound_1h_deg_h": bounds["simple_1h_deg_h"],
        "below_1h_bound": bool(THESIS_COMPENSATED_DRIFT_DEG_H < bounds["simple_1h_deg_h"]),
    }
    numbers = {"static_90s": rec90, "static_drift": drift_out, "bias_bound": bounds,
               "compensated_drift": per_est, "compensated_drift_claim": claim}
    series = {"static_t_s": t_s[first], "static_w_deg_s": w90_deg_s,
              "static_truth_bias": (meas.truth.bias_t_ns, meas.truth.gyro_bias_body_rad_s),
              "static_t0_ns": int(meas.gyro_t_ns[0]), "static_bias_estimates": series_est}
    return numbers, series


def _turn_experiments(seed: int, progress) -> tuple[dict, dict]:
    from fusion.estimators.setup import RunOptions, resolve
    from fusion.estimators.registry import get_estimator
    from fusion.field import reference_field_T
    from fusion.frames import quat_wxyz_to_rotation
    from fusion.metrics import attitude_error_ref_rad, truth_attitude_at
    from fusion.sensors import get_gyro_profile, get_mag_profile
    from fusion.simulate.scenarios import simulate

    gp, mp = get_gyro_profile(GYRO_PROFILE), get_mag_profile(MAG_PROFILE)
    progress(f"simulating lab-turn at {GYRO_RATE_HZ:g} Hz (seed {seed})")
    meas = simulate("lab-turn", seed=seed, gyro_rate_hz=GYRO_RATE_HZ, mag_rate_hz=MAG_RATE_HZ,
                    gyro_profile=gp, mag_profile=mp)
    truth = meas.truth
    t0 = int(meas.gyro_t_ns[0])
    T_s = (int(truth.attitude_t_ns[-1]) - int(truth.attitude_t_ns[0])) * 1e-9
    period_s = 1.0 / GYRO_RATE_HZ
    cfg = resolve(meas, RunOptions(frame="ned", keyframe_dt_s=period_s)).config
    variants = {"start_hold": cfg.replace(gyro_delay_s=cfg.gyro_delay_s - 0.5 * period_s), "default": cfg}
    R_true = quat_wxyz_to_rotation(truth.q_ref_body_wxyz)

    methods: dict = {}
    series: dict = {"turn_t0_ns": t0}
    # gyro alone, from the true initial attitude
    R0, _ = truth_attitude_at(truth, meas.gyro_t_ns[:1])
    # the trapezoid rule is already centred: remove the low-pass delay only (not the half-sample hold)
    R_g = gyro_only_attitude(meas, cfg.gyro_delay_s - 0.5 * period_s, truth.attitude_t_ns, R0[0], trapezoid=True)
    e_g = _yaw_error_rad(R_g, R_true)
    R_zoh = gyro_only_attitude(meas, 0.0, truth.attitude_t_ns, R0[0], trapezoid=False)
    e_zoh = _yaw_error_rad(R_zoh, R_true)
    methods["gyro-alone"] = {"trapezoid_delay_removed": _stats_deg(e_g), "zoh_raw_stamps": _stats_deg(e_zoh)}
    series["gyro-alone"] = (truth.attitude_t_ns, e_g)
    for vname, c in variants.items():
        for name in TURN_METHODS:
            progress(f"estimating the turn with {name} ({vname.replace('_', '-')})")
            est_name, cc = (("isam2", c.replace(mag_model="heading")) if name == "isam2-heading" else (name, c))
            t_start = time.perf_counter()
            est = get_estimator(est_name)(meas, cc)
            err, inside = attitude_error_ref_rad(est, truth)
            st = _stats_deg(err[inside, 2])
            st["wall_time_s"] = time.perf_counter() - t_start
            st["uses_gravity"] = uses_gravity(est)
            methods.setdefault(name, {})[vname] = st
            series[f"{name}/{vname}"] = (est.t_ns[inside], err[inside, 2])

    # bounds
    b_ned = reference_field_T(meas, "ned", truth.attitude_t_ns[:1])[0]
    b_h_T = float(math.hypot(b_ned[0], b_ned[1]))
    sigma_h = cfg.mag_sigma_T / b_h_T
    N_eff = _gyro_noise_density_eff(gp, GYRO_RATE_HZ)
    n = len(meas.mag_t_ns)
    hb = heading_bound(N_eff, sigma_h, MAG_RATE_HZ, n, cfg.gyro_bias_prior_sigma_rad_s)
    hb0 = heading_bound(N_eff, sigma_h, MAG_RATE_HZ, n, None)
    tau_s = sigma_h / (N_eff * math.sqrt(MAG_RATE_HZ))
    n_eff = min(n, max(1.0, tau_s * MAG_RATE_HZ))
    x_f = THESIS_TURN_STD_DEG["fusion"] * DEG2RAD
    exp_g = gyro_only_expected_heading(gp.turn_on_bias_body_rad_s[2], gp.turn_on_bias_sigma_rad_s, N_eff, T_s)
    bound = {
        "heading_sigma_per_sample_deg": sigma_h * RAD2DEG,
        "b_horizontal_T": b_h_T,
        "mag_sigma_T": cfg.mag_sigma_T,
        "n_samples": n, "rate_hz": MAG_RATE_HZ, "record_s": T_s,
        "bias_prior_sigma_deg_s": cfg.gyro_bias_prior_sigma_rad_s * RAD2DEG,
        "std_bound_deg": hb.std_rad * RAD2DEG,
        "rms_bound_deg": hb.rms_rad * RAD2DEG,
        "std_bound_bias_known_deg": hb0.std_rad * RAD2DEG,
        "rms_bound_bias_known_deg": hb0.rms_rad * RAD2DEG,
        "simple_coherence_s": tau_s,
        "simple_bound_deg": sigma_h / math.sqrt(n_eff) * RAD2DEG,
        "thesis_fusion_std_deg": THESIS_TURN_STD_DEG["fusion"],
        "thesis_fusion_below_std_bound": bool(x_f < hb.std_rad),
        "thesis_fusion_below_std_bound_bias_known": bool(x_f < hb0.std_rad),
        "p_efficient_thesis_fusion": prob_record_std_at_most(hb.cov_rad2, x_f),
        "p_efficient_thesis_fusion_bias_known": prob_record_std_at_most(hb0.cov_rad2, x_f),
        "gyro_alone_expected_std_deg": exp_g["std_rad"] * RAD2DEG,
        "gyro_alone_expected_rms_deg": exp_g["rms_rad"] * RAD2DEG,
    }
    series["bound_t_ns"] = meas.mag_t_ns
    series["bound_sigma_rad"] = hb.sigma_t_rad
    numbers = {"turn": {"record_s": T_s, "gyro_delay_s": cfg.gyro_delay_s, "start_hold_offset_s": -0.5 * period_s,
                        "keyframe_dt_s": period_s, "methods": methods, "bound": bound,
                        "thesis_std_deg": dict(THESIS_TURN_STD_DEG)}}
    return numbers, series


def run_thesis(seed: int = DEFAULT_SEED, quick: bool = False, progress: ProgressFn = None) -> ThesisResult:
    """All the experiments (module docstring); ``quick`` shortens the static drift record."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: expected a non-negative integer, got {seed!r}")
    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    drift_s = QUICK_DRIFT_S if quick else DRIFT_S
    static_n, static_s = _static_experiments(int(seed), drift_s, say)
    turn_n, turn_s = _turn_experiments(int(seed), say)
    numbers = {"seed": int(seed), "quick": bool(quick), "static_record_s": drift_s,
               "gyro_rate_hz": GYRO_RATE_HZ, "mag_rate_hz": MAG_RATE_HZ,
               "sensors": {"gyro": GYRO_PROFILE, "mag": MAG_PROFILE},
               "interpretation": {
                   "compensated_drift": "record mean of (true bias - estimated bias): the drift a gyro "
                                        "compensated with the estimate shows at rest",
                   "turn_std": "std (and rms) of the heading error about NED down over the whole turn record"},
               **static_n, **turn_n}
    numbers["wall_time_s"] = time.perf_counter() - t_start
    return ThesisResult(numbers, {**static_s, **turn_s})
