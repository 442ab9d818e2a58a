"""Accuracy of the graph estimators against simulated truth (seeded), each bound with its reason.

The orbit runs use the thesis's sensors (mpu6050 gyro: 0.005 deg/s/sqrt(Hz), ~32 deg/h turn-on bias,
5 Hz low-pass; hmc5883l magnetometer: 200 nT noise, 92 nT counts) over one 500 km orbit (5677 s).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion import frames
from fusion.estimators import config_from_profiles, get_estimator
from fusion.field import default_frame
from fusion.metrics import accuracy, attitude_error_ref_rad, chi2_band_of_mean, nees, summary
from fusion.sensors import get_gyro_profile, get_mag_profile
from fusion.simulate.scenarios import simulate
from fusion.units import DEG2RAD, DEG_H_PER_RAD_S, RAD2DEG

ORBIT_S = 5677.0          # one revolution at 500 km (Kepler period of a = 6878 km)


def _config(meas, **over):
    rate = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
    return config_from_profiles(get_gyro_profile(meas.sensor_profile["gyro"]),
                                get_mag_profile(meas.sensor_profile["mag"]), rate,
                                frame=over.pop("frame", default_frame(meas)), **over)


def derived_attitude_bound_deg(meas, cfg) -> float:
    """An upper bound on the smoothed attitude RMS derived from the sensor noise alone.

    Across the field: a direction measured at f_mag with sigma_theta = sigma_mag / |B|_min is averaged
    while the gyro's angle random walk stays below it; the two balance after the coherence time
    tau = sigma_theta / (ARW sqrt(f_mag)), leaving sigma_strong = ARW sqrt(tau) (the steady-state
    random-walk-plus-white-noise filter, sqrt(q r) with q = ARW^2, r = sigma_theta^2 / f).
    About the field: only the REFERENCE field direction's turning makes it observable; within one
    coherence time the direction turns by alpha = omega_f tau, so the weak axis is worse by 1/sin(alpha).
    This ignores the smoother's use of the whole orbit, so it over-bounds.
    """
    b_ref = np.linalg.norm(meas.truth.b_ref_T, axis=1)
    f_mag = 1e9 / float(np.median(np.diff(meas.mag_t_ns)))
    sigma_theta = cfg.mag_sigma_T / b_ref.min()
    arw = cfg.gyro_noise_density_rad_s_sqrt_hz
    tau = sigma_theta / (arw * math.sqrt(f_mag))
    sigma_strong = arw * math.sqrt(tau)
    u = meas.truth.b_ref_T / b_ref[:, None]
    dt_s = np.diff(meas.truth.field_t_ns) * 1e-9
    omega_f = np.median(np.arccos(np.clip(np.sum(u[1:] * u[:-1], axis=1), -1, 1)) / dt_s)
    alpha = min(omega_f * tau, math.pi / 2)
    sigma_weak = sigma_strong / math.sin(alpha)
    return math.degrees(math.sqrt(2 * sigma_strong**2 + sigma_weak**2))


def gyro_only_error_deg(meas, t_ns) -> np.ndarray:
    """Dead reckoning from the TRUE initial attitude with the raw gyro: the no-magnetometer baseline."""
    t = meas.gyro_t_ns
    dt = np.diff(np.append(t, t[-1])) * 1e-9
    steps = Rotation.from_rotvec(meas.omega_body_rad_s * dt[:, None]).as_matrix()
    R = frames.quat_wxyz_to_rotation(meas.truth.q_ref_body_wxyz[0]).as_matrix()
    idx = np.searchsorted(t, t_ns)
    out, k_done = [], 0
    for k_target in idx:
        for k in range(k_done, k_target):
            R = R @ steps[k]
        k_done = k_target
        out.append(R.copy())
    from fusion.metrics import truth_attitude_at
    R_true, _ = truth_attitude_at(meas.truth, t_ns)
    return np.degrees((Rotation.from_matrix(np.array(out)) * R_true.inv()).magnitude())


@pytest.fixture(scope="module")
def orbit_run():
    meas = simulate("orbit", duration_s=ORBIT_S, seed=11)
    cfg = _config(meas)
    est = get_estimator("isam2")(meas, cfg)
    return meas, cfg, est


def test_isam2_orbit_accuracy_beats_derived_bound_and_gyro_only(orbit_run):
    meas, cfg, est = orbit_run
    acc = accuracy(est, meas)
    bound = derived_attitude_bound_deg(meas, cfg)
    assert acc["attitude_rms_deg"] < bound, (acc, bound)
    # the design target: a reference batch smoother reached 0.14-0.15 deg on a comparable CubeSat
    # simulation (0.01 deg/s/sqrt(Hz) gyro, 100 nT magnetometer: about the same combined information)
    assert acc["attitude_rms_deg"] < 0.15, acc
    # the filtered (at-the-time) estimate is worse than the smoothed one but still inside the bound
    acc_f = accuracy(est.filtered, meas)
    assert acc_f["attitude_rms_deg"] < bound, acc_f
    assert acc["attitude_rms_deg"] <= acc_f["attitude_rms_deg"] * 1.05   # smoothing never hurts (5 %: noise)
    # fusing the magnetometer must beat gyro-only dead reckoning from the true start by a wide margin:
    # a ~32 deg/h bias alone drifts ~10-50 deg over the scored part of the orbit
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    settled = t_s >= acc["settle_after_s"]
    gyro_rms = float(np.sqrt(np.mean(gyro_only_error_deg(meas, est.t_ns[settled]) ** 2)))
    assert acc["attitude_rms_deg"] * 20 < gyro_rms, (acc["attitude_rms_deg"], gyro_rms)


def test_isam2_orbit_bias_within_3_sigma(orbit_run):
    meas, cfg, est = orbit_run
    acc = accuracy(est, meas)
    err = np.abs(acc["bias_error_final_deg_h"])
    sig = np.asarray(acc["bias_sigma_final_deg_h"])
    assert np.all(err < 3 * sig), (err, sig)
    # honest sigma: never below the ARW floor ARW / sqrt(T) (a bias cannot be known better)
    floor = cfg.gyro_noise_density_rad_s_sqrt_hz / math.sqrt(ORBIT_S) * DEG_H_PER_RAD_S
    assert np.all(sig > floor), (sig, floor)
    # and the bias is actually learned: the 0.1 deg/s (360 deg/h) prior shrinks below 10 deg/h
    assert np.all(sig < 10.0)


def test_summary_reports_observability_and_accuracy(orbit_run):
    meas, cfg, est = orbit_run
    s = summary(est, meas, cfg)
    assert not s["observability"]["weak_axis_unobservable"]
    assert s["observability"]["body_field_sweep_deg"] > 90     # a tumbling body sweeps the field widely
    assert "accuracy" in s and "accuracy_filtered" in s
    assert len(s["gyro_bias_final_deg_h"]) == 3


@pytest.mark.parametrize("name", ["batch", "fixed-lag"])
def test_other_graph_estimators_orbit(orbit_run, name):
    meas, cfg, est_isam = orbit_run
    est = get_estimator(name)(meas, cfg)
    acc = accuracy(est, meas)
    bound = derived_attitude_bound_deg(meas, cfg)
    assert acc["attitude_rms_deg"] < bound, acc
    if name == "batch":
        # batch LM and full iSAM2 solve the same graph: the optima agree far inside the attitude sigma
        err, _ = attitude_error_ref_rad(est, meas.truth)
        err_i, _ = attitude_error_ref_rad(est_isam, meas.truth)
        d = np.degrees(np.linalg.norm(err - err_i, axis=1))
        assert np.sqrt(np.mean(d**2)) < 0.2 * acc["attitude_rms_deg"], np.sqrt(np.mean(d**2))


def _nees_samples(seed: int) -> np.ndarray:
    meas = simulate("orbit", duration_s=ORBIT_S, seed=seed)
    cfg = _config(meas)
    est = get_estimator("batch")(meas, cfg)
    err, _ = attitude_error_ref_rad(est, meas.truth)
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    # four epochs 1000 s apart after the first quarter-orbit: far beyond the ~40 s error correlation
    # time, so they are close to independent
    idx = [int(np.argmin(np.abs(t_s - t))) for t in (1500.0, 2500.0, 3500.0, 4500.0)]
    return nees(err[idx], est.cov_att_rad2[idx])


def test_nees_inside_chi_square_band_over_seeds():
    seeds = (21, 22, 23)
    vals = np.concatenate([_nees_samples(s) for s in seeds])
    lo, hi = chi2_band_of_mean(3, len(vals), 0.95)
    assert lo < vals.mean() < hi, (vals.mean(), lo, hi, vals)


@pytest.mark.slow
def test_nees_inside_chi_square_band_over_many_seeds():
    vals = np.concatenate([_nees_samples(s) for s in range(100, 112)])
    lo, hi = chi2_band_of_mean(3, len(vals), 0.95)
    assert lo < vals.mean() < hi, (vals.mean(), lo, hi)


def test_lab_static_mag_only_reports_rotation_about_field_unobservable():
    meas = simulate("lab-static", duration_s=600.0, seed=5)
    meas = dataclasses.replace(meas, accel_body_m_s2=None)      # magnetometer only
    cfg = _config(meas, frame="ned")
    est = get_estimator("isam2")(meas, cfg)
    s = summary(est, meas, cfg)
    obs = s["observability"]
    assert obs["weak_axis_unobservable"], obs
    b_ned = meas.truth.b_ref_T[0] / np.linalg.norm(meas.truth.b_ref_T[0])
    # the weak axis is the field axis (within 5 deg: the prior and the two strong axes are isotropic)
    assert abs(np.dot(obs["weakest_axis_ref"], b_ned)) > math.cos(math.radians(5.0)), obs
    P = est.cov_att_rad2[-1]
    sigma_about_field_deg = math.degrees(math.sqrt(b_ned @ P @ b_ned))
    assert sigma_about_field_deg > 30.0          # the prior (180 deg) barely shrinks: nothing observes it
    err, _ = attitude_error_ref_rad(est, meas.truth)
    # the two axes across the field are measured: their error is small and honestly bounded
    across = err[-1] - (err[-1] @ b_ned) * b_ned
    P_across = P - np.outer(P @ b_ned, b_ned) - np.outer(b_ned, b_ned @ P) + (b_ned @ P @ b_ned) * np.outer(b_ned, b_ned)
    assert math.degrees(np.linalg.norm(across)) < 3 * math.degrees(math.sqrt(np.trace(P_across))) + 1e-3
    # static body: the bias along the field is unobservable too; its sigma stays near the prior
    R_last = frames.quat_wxyz_to_rotation(est.q_ref_body_wxyz[-1]).as_matrix()
    b_body = R_last.T @ b_ned
    sig_b_along = math.sqrt(b_body @ est.cov_bias_rad2_s2[-1] @ b_body)
    assert sig_b_along > 0.5 * cfg.gyro_bias_prior_sigma_rad_s


def test_hard_iron_state_recovers_offset_and_attitude():
    from fusion.sensors import get_mag_profile as gm
    h_true_T = np.array([2e-6, -1e-6, 1.5e-6])          # a few uT: a small satellite's own field
    mp = dataclasses.replace(gm("hmc5883l"), hard_iron_T=h_true_T)
    meas = simulate("orbit", duration_s=600.0, seed=4, mag_profile=mp)
    plain = get_estimator("batch")(meas, _config(meas))
    est = get_estimator("batch")(meas, _config(meas, hard_iron=True))
    h = np.asarray(est.diagnostics["hard_iron_T"])
    h_sig = np.asarray(est.diagnostics["hard_iron_sigma_T"])
    assert np.all(np.abs(h - h_true_T) < 3 * h_sig + 1e-12), (h, h_sig)
    # 2 uT unmodelled on a ~35 uT field biases the direction by ~3 deg; modelled, it vanishes
    assert accuracy(plain, meas)["attitude_rms_deg"] > 1.0
    assert accuracy(est, meas)["attitude_rms_deg"] < 0.2


def test_heading_model_tracks_lab_turn():
    meas = simulate("lab-turn", seed=3)
    cfg = _config(meas, frame="ned", mag_model="heading")
    est = get_estimator("isam2")(meas, cfg)
    acc = accuracy(est, meas)
    # roll/pitch come only from the initial TRIAD prior (2x2 deg) and the gyro: a few degrees at most,
    # and the NEES says the reported sigma covers it
    assert acc["attitude_max_deg"] < 6.0, acc
    assert acc["nees_mean"] < 3 * 3.0, acc
    # the ~60 deg turn is followed: the yaw change of the estimate matches the truth within 2 deg
    from fusion.frames import quat_wxyz_to_rotation
    yaw = quat_wxyz_to_rotation(est.q_ref_body_wxyz).as_euler("ZYX")[:, 0]
    from fusion.metrics import truth_attitude_at
    yaw_t = truth_attitude_at(meas.truth, est.t_ns)[0].as_euler("ZYX")[:, 0]
    d_est = np.degrees(np.angle(np.exp(1j * (yaw[-1] - yaw[0]))))
    d_true = np.degrees(np.angle(np.exp(1j * (yaw_t[-1] - yaw_t[0]))))
    assert abs(d_true) > 50 and abs(d_est - d_true) < 2.0, (d_est, d_true)
