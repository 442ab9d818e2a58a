"""The Kalman filters: exactness against GTSAM on the thesis's linear model, agreement with iSAM2 on a
nonlinear orbit, the MEKF's start without truth and its consistency, honesty where an axis is
unobservable, and the thesis filter on the air-bearing scenarios. Each tolerance says why.

Runs: one simulated hour of orbit (seed 1; iSAM2 + MEKF), one hour of lab-static (seed 1), lab-turn.
"""
from __future__ import annotations

import dataclasses
import math
from functools import partial

import gtsam
import numpy as np
import pytest

from fusion.errors import ConfigError
from fusion.estimators import ESTIMATOR_NAMES, config_from_profiles, get_estimator
from fusion.estimators import mekf as mekf_mod
from fusion.estimators import mekf_kernels
from fusion.estimators import thesis_kf
from fusion.estimators.problem import build_problem
from fusion.estimators.mekf import MEKFConfig, agreement, estimate_mekf, run_mekf
from fusion.estimators.thesis_kf import (ThesisKFConfig, kalman_filter, rts_smoother, thesis_filter,
                                         thesis_transition)
from fusion.frames import quat_wxyz_to_rotation
from fusion.metrics import UNOBSERVABLE_SIGMA_DEG, attitude_error_ref_rad, nees, truth_bias_at
from fusion.sensors import MPU6050, get_gyro_profile, get_mag_profile
from fusion.simulate.scenarios import simulate
from fusion.units import DEG2RAD, DEG_H_PER_RAD_S, RAD2DEG, RAD_S_PER_DEG_H

SEED = 1
ORBIT_S = 3600.0
LAB_S = 3600.0


def _config(meas, frame):
    rate_hz = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
    return config_from_profiles(get_gyro_profile(meas.sensor_profile["gyro"]),
                                get_mag_profile(meas.sensor_profile["mag"]), rate_hz, frame=frame)


def _rms(x, axis=None):
    return float(np.sqrt(np.mean(np.square(x), axis=axis)))


def _t_s(est):
    return (est.t_ns - est.t_ns[0]) * 1e-9


def _settled_after_s(est, sigma_rad=1.0 * DEG2RAD) -> float:
    """Time after which the largest principal attitude sigma stays below sigma_rad."""
    sig = np.sqrt(np.linalg.eigvalsh(est.cov_att_rad2)[:, -1])
    bad = np.nonzero(~(sig < sigma_rad))[0]
    assert len(bad) == 0 or bad[-1] < len(sig) - 1, f"{est.estimator} never settles below {sigma_rad} rad"
    return 0.0 if len(bad) == 0 else float(_t_s(est)[bad[-1] + 1])


# ----------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def orbit():
    """One hour of the default orbit (tumbling 3U CubeSat, mpu6050 + hmc5883l): iSAM2 and the MEKF."""
    meas = simulate("orbit", duration_s=ORBIT_S, seed=SEED)
    cfg = _config(meas, "eci")
    return meas, cfg, get_estimator("isam2")(meas, cfg), get_estimator("mekf")(meas, cfg)


@pytest.fixture(scope="module")
def lab_static():
    return simulate("lab-static", duration_s=LAB_S, seed=SEED)


# ----------------------------------------------------------------------------- 1. exactness on the linear model

@pytest.fixture(scope="module")
def linear_model():
    """The thesis's per-axis model at 100 Hz with jittered steps, the angle measured every 10th step,
    the appendix's tuning in rad (ThesisKFConfig), a turn-on drift of 33 deg/h."""
    rng = np.random.default_rng(1124)
    K = 400
    dt = 0.01 * (1.0 + 0.2 * rng.uniform(-1.0, 1.0, K))
    F, B = thesis_transition(dt)
    tune = ThesisKFConfig()
    q = (tune.state_sigma_deg * DEG2RAD) ** 2
    r = (tune.observation_sigma_deg * DEG2RAD) ** 2
    s0 = tune.initial_sigma_deg * DEG2RAD
    drift = 33.0 * RAD_S_PER_DEG_H
    rate = 0.3 * np.sin(0.02 * np.arange(K))
    angle = 0.2 + np.cumsum(dt * rate)
    omega = rate + drift + rng.normal(0.0, MPU6050.white_noise_sigma_rad_s(100.0), K)
    z = np.full((K, 1), np.nan)
    z[::10, 0] = angle[::10] + rng.normal(0.0, math.sqrt(r), len(angle[::10]))
    model = dict(F=F, Bu=B * omega[:, None], Q=np.repeat((q * np.eye(2))[None], K, axis=0),
                 H=np.array([[1.0, 0.0]]), R=np.array([[r]]), z=z, x0=np.array([z[0, 0], 0.0]),
                 P0=np.eye(2) * s0**2)
    return model, kalman_filter(**model)


def _dynamics_error(F_k, bu_k, this, values, jacobians):
    """x_k - F_k x_{k-1} - B u_k (the model as a factor; linear, so its Jacobians are constant)."""
    k_prev, k_cur = this.keys()
    if jacobians is not None:
        jacobians[0] = -F_k
        jacobians[1] = np.eye(2)
    return values.atVector(k_cur) - F_k @ values.atVector(k_prev) - bu_k


def _measurement_error(H, z_k, this, values, jacobians):
    if jacobians is not None:
        jacobians[0] = H
    return H @ values.atVector(this.keys()[0]) - z_k


@pytest.fixture(scope="module")
def isam2_linear(linear_model):
    """The same model as a factor graph on Vector2 values, solved incrementally by iSAM2 (one update per
    step); per step the newest estimate and marginal, at the end the smoothed trajectory."""
    model, _ = linear_model
    X = partial(gtsam.symbol, "x")
    params = gtsam.ISAM2Params()
    # QR, not Cholesky: Cholesky forms the information matrix, squaring its condition number
    # (dt / sigma_q ~ 6e3 against 1 / sigma_obs ~ 6e2 per row); with it the match is only ~1e-8.
    params.setFactorization("QR")
    isam = gtsam.ISAM2(params)
    x_f, P_f = [], []
    for k in range(len(model["z"])):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            graph.add(gtsam.PriorFactorVector(X(0), model["x0"], gtsam.noiseModel.Gaussian.Covariance(model["P0"])))
            values.insert(X(0), model["x0"])
        else:
            graph.add(gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(model["Q"][k]), [X(k - 1), X(k)],
                                         partial(_dynamics_error, model["F"][k], model["Bu"][k])))
            values.insert(X(k), model["F"][k] @ isam.calculateEstimateVector(X(k - 1)) + model["Bu"][k])
        if np.isfinite(model["z"][k, 0]):
            graph.add(gtsam.CustomFactor(gtsam.noiseModel.Gaussian.Covariance(model["R"]), [X(k)],
                                         partial(_measurement_error, model["H"], model["z"][k])))
        isam.update(graph, values)
        x_f.append(isam.calculateEstimateVector(X(k)))
        P_f.append(isam.marginalCovariance(X(k)))
    best = isam.calculateBestEstimate()
    x_s = [best.atVector(X(k)) for k in range(len(x_f))]
    P_s = [isam.marginalCovariance(X(k)) for k in range(len(x_f))]
    return np.array(x_f), np.array(P_f), np.array(x_s), np.array(P_s)


def _assert_moments_equal(x_a, P_a, x_b, P_b, rtol):
    """States relative to max(|x|, sigma) (a drift near zero has no relative scale of its own),
    covariances relative to sqrt(P_ii P_jj)."""
    sig = np.sqrt(np.einsum("...ii->...i", P_b))
    scale = np.maximum(np.abs(x_b), sig)
    assert np.max(np.abs(x_a - x_b) / scale) <= rtol
    assert np.max(np.abs(P_a - P_b) / (sig[..., :, None] * sig[..., None, :])) <= rtol


def test_kalman_filter_equals_isam2_at_every_step(linear_model, isam2_linear):
    # both are exact solutions of the same linear-Gaussian problem; 1e-9 leaves room for the
    # condition number (~1e3 in square-root form) times double rounding
    _, kf = linear_model
    x_f, P_f, _, _ = isam2_linear
    _assert_moments_equal(x_f, P_f, kf.x_filt, kf.P_filt, rtol=1e-9)
    # and it is a real filter: the drift it learns is the simulated 33 deg/h within 3 of its own sigmas
    assert abs(kf.x_filt[-1, 1] - 33.0 * RAD_S_PER_DEG_H) < 3.0 * math.sqrt(kf.P_filt[-1, 1, 1])


def test_rts_smoother_equals_isam2_smoothed(linear_model, isam2_linear):
    model, kf = linear_model
    x_s, P_s = rts_smoother(model["F"], kf)
    _, _, gx, gP = isam2_linear
    _assert_moments_equal(gx, gP, x_s, P_s, rtol=1e-9)
    # the smoother's last step is the filter's, and earlier steps are never less certain than filtered
    np.testing.assert_array_equal(x_s[-1], kf.x_filt[-1])
    assert np.all(P_s[:, 0, 0] <= kf.P_filt[:, 0, 0] * (1 + 1e-12))


def test_kalman_filter_batches_independent_axes(linear_model):
    # three copies with different measurements, filtered together, equal three separate runs
    model, _ = linear_model
    z3 = model["z"][:, None, :] + np.array([0.0, 0.1, -0.2])[None, :, None]
    batch = dict(model, F=np.repeat(model["F"][:, None], 3, 1), Bu=np.repeat(model["Bu"][:, None], 3, 1),
                 Q=np.repeat(model["Q"][:, None], 3, 1), z=z3, x0=np.repeat(model["x0"][None], 3, 0))
    together = kalman_filter(**batch)
    for a in range(3):
        alone = kalman_filter(**dict(model, z=z3[:, a], x0=batch["x0"][a]))
        np.testing.assert_allclose(together.x_filt[:, a], alone.x_filt, rtol=1e-12, atol=1e-15)


# ----------------------------------------------------------------------------- thesis-kf internals

def test_thesis_recursion_equals_kalman_filter_over_every_gyro_sample():
    # the estimator composes the gyro steps between magnetometer epochs in closed form and runs a
    # written-out 2x2 recursion; run the generic filter over every (split) gyro hold instead: the two
    # must agree to rounding (relative 1e-9: ~2000 composed steps of double arithmetic)
    meas = simulate("lab-turn", duration_s=20.0, seed=SEED)
    cfg = _config(meas, "ned")
    prob = build_problem(meas, cfg)
    gyro_t, omega, mag_t = prob.gyro_t_ns, prob.omega, prob.mag_t_ns
    period_s = float(np.median(np.diff(gyro_t))) * 1e-9
    tune = ThesisKFConfig()
    q = (tune.state_sigma_deg * DEG2RAD) ** 2
    r = (tune.observation_sigma_deg * DEG2RAD) ** 2
    P0 = np.eye(2) * (tune.initial_sigma_deg * DEG2RAD) ** 2
    rng = np.random.default_rng(7)
    z = np.cumsum(rng.normal(0.0, 0.01, (len(mag_t), 3)), axis=0)       # any angles will do here
    x0 = np.stack([z[0], np.zeros(3)], axis=-1)
    T, U, Qc = thesis_kf.compose_between_epochs(gyro_t, omega, mag_t, period_s, q)
    fast = thesis_filter(T, U, Qc, z, x0, P0, r)
    # per-hold model: the same edges the estimator uses
    inside = (gyro_t > mag_t[0]) & (gyro_t < mag_t[-1])
    edges = np.union1d(gyro_t[inside], mag_t)
    dt = np.diff(edges) * 1e-9
    held = np.searchsorted(gyro_t, edges[:-1], side="right") - 1
    F, B = thesis_transition(np.concatenate([[0.0], dt]))
    Bu = np.zeros((len(edges), 3, 2))
    Bu[1:, :, 0] = dt[:, None] * omega[held]
    Q = np.zeros((len(edges), 3, 2, 2))
    Q[1:] = (q * dt / period_s)[:, None, None, None] * np.eye(2)
    zz = np.full((len(edges), 3, 1), np.nan)
    at_epoch = np.searchsorted(edges, mag_t)
    zz[at_epoch, :, 0] = z
    slow = kalman_filter(np.repeat(F[:, None], 3, 1), Bu, Q, [[1.0, 0.0]], [[r]], zz, x0, P0)
    _assert_moments_equal(fast.x_filt, fast.P_filt, slow.x_filt[at_epoch], slow.P_filt[at_epoch], rtol=1e-9)


def test_thesis_config_rejects_nonpositive_sigma():
    with pytest.raises(ConfigError, match="observation_sigma_deg: expected a finite value > 0, got 0"):
        ThesisKFConfig(observation_sigma_deg=0.0)


# ----------------------------------------------------------------------------- thesis-kf on the lab scenarios

@pytest.mark.parametrize("with_accel", [True, False], ids=["accelerometer", "level"])
def test_thesis_kf_drift_converges_to_turn_on_bias(lab_static, with_accel):
    meas = lab_static if with_accel else dataclasses.replace(lab_static, accel_body_m_s2=None)
    est = get_estimator("thesis-kf")(meas, _config(meas, "ned"))
    assert est.diagnostics["angle_source"]["roll_pitch"] == ("accelerometer" if with_accel else "level (zero)")
    b_true = truth_bias_at(meas.truth, est.t_ns)
    last = _t_s(est) >= _t_s(est)[-1] - 600.0
    err_deg_h = (est.gyro_bias_body_rad_s[last] - b_true[last]).mean(axis=0) * DEG_H_PER_RAD_S
    start_deg_h = np.abs(b_true[0]) * DEG_H_PER_RAD_S            # the drift starts at 0: 30-40 deg/h off
    # every axis has a measured angle here (heading from the compass; roll and pitch from gravity, or
    # level, which a level table is). The drift state is noisy (the thesis's 0.1 deg observation sigma is
    # 4x under the compass's 0.43 deg, its yaw NIS ~19), so judge its mean over the last 10 minutes:
    # within 10 deg/h of truth, a third of the 30-40 deg/h it had to learn.
    assert np.all(np.abs(err_deg_h) < 10.0), f"drift error {err_deg_h} deg/h (started {start_deg_h} off)"
    assert np.all(np.abs(err_deg_h) < start_deg_h / 3)


def test_thesis_kf_tracks_the_lab_turn():
    meas = simulate("lab-turn", duration_s=20.0, seed=SEED)
    est = get_estimator("thesis-kf")(meas, _config(meas, "ned"))
    yaw = np.unwrap(quat_wxyz_to_rotation(est.q_ref_body_wxyz).as_euler("ZYX")[:, 0])
    t = _t_s(est)
    turn_deg = math.degrees(np.mean(yaw[t > 12.0]) - np.mean(yaw[t < 4.0]))
    # the scenario turns 60 deg; the compass heading is good to ~0.43 deg per sample and the averages
    # take ~40 samples each side, so 1 deg is several sigma
    assert abs(turn_deg - 60.0) < 1.0, f"turned {turn_deg:.2f} deg"
    err, _ = attitude_error_ref_rad(est, meas.truth)
    # during the turn (peak 24 deg/s) the filter follows the gyro; its error stays at the compass level
    assert np.degrees(np.linalg.norm(err, axis=1)).max() < 1.5


def test_thesis_kf_runs_on_an_orbit_log():
    # the per-axis model cannot represent a tumble (module docstring): it must run and say so, nothing more
    meas = simulate("orbit", duration_s=60.0, seed=SEED)
    est = get_estimator("thesis-kf")(meas, _config(meas, "eci"))
    assert np.all(np.isfinite(est.q_ref_body_wxyz))
    np.testing.assert_allclose(np.linalg.norm(est.q_ref_body_wxyz, axis=1), 1.0, atol=1e-12)
    assert "not an estimate" in est.diagnostics["model_note"]


def test_thesis_transition_keeps_the_drift_constant():
    # eq. 4.39 corrected (the thesis prints [[1, -dt], [1, 1]], which adds the angle to the drift): with no
    # rate input the drift stays what it was and the angle integrates minus it, exactly (float products)
    F, B = thesis_transition(np.full(100, 0.05))
    x = np.array([0.0, 0.02])                      # angle 0 deg, drift 0.02 deg/s
    for Fk in F:
        x = Fk @ x
    np.testing.assert_allclose(x, [-0.02 * 0.05 * 100, 0.02], rtol=1e-12)
    np.testing.assert_array_equal(B, np.tile([0.05, 0.0], (100, 1)))   # the rate enters the angle only


def test_thesis_filter_reaches_the_riccati_steady_state_gain():
    # the per-axis KF with the thesis's tuning (Q = 1e-4^2 I, R = 0.1^2 per 50 ms step) must converge to
    # the gain of the discrete algebraic Riccati equation, solved independently by scipy:
    # K = P- H^T (H P- H^T + R)^-1 with P- the DARE solution, and the filtered P_f = (I - K H) P-; the
    # filter's own gain is P_f H^T / R. The transient decays as the closed loop's slowest eigenvalue
    # (|1 - K_angle| ~ 0.99 per step): 1e-9 relative after ~2000 steps, so 6000 steps and rtol 1e-8
    import scipy.linalg
    c = ThesisKFConfig()
    dt, m_steps = 0.05, 6000
    q, r = c.state_sigma_deg**2, c.observation_sigma_deg**2
    F, _ = thesis_transition(np.full(m_steps, dt))
    Q = np.broadcast_to(np.eye(2) * q, (m_steps, 2, 2)).copy()
    z = np.random.default_rng(SEED).standard_normal((m_steps, 1)) * c.observation_sigma_deg
    res = thesis_filter(np.full(m_steps, dt), np.zeros((m_steps, 1)), Q, z, np.zeros((1, 2)),
                        np.eye(2) * c.initial_sigma_deg**2, r)
    H = np.array([[1.0, 0.0]])
    P_minus = scipy.linalg.solve_discrete_are(F[0].T, H.T, np.eye(2) * q, np.array([[r]]))
    K_dare = (P_minus @ H.T / (H @ P_minus @ H.T + r)).ravel()
    K_filter = res.P_filt[-1, 0] @ H.T.ravel() / r
    np.testing.assert_allclose(K_filter, K_dare, rtol=1e-8)
    np.testing.assert_allclose(res.P_filt[-1, 0], (np.eye(2) - np.outer(K_dare, H)) @ P_minus, rtol=1e-8)


# ----------------------------------------------------------------------------- 2. MEKF against iSAM2

def _both_settled_after_s(orbit) -> float:
    _, _, iz, mk = orbit
    return max(mk.diagnostics["converge_time_s"], _settled_after_s(iz.filtered))


def test_mekf_agrees_with_isam2_filtered(orbit):
    _, _, iz, mk = orbit
    after = _both_settled_after_s(orbit)
    res = agreement(iz.filtered, mk, after_s=after)
    assert res["n"] >= 0.9 * (ORBIT_S - after)                   # one comparison per 1 s keyframe
    # the same data and the same model: the two differ by far less than either's sigma
    assert res["fraction_within_3sigma"] >= 0.99, res
    assert res["bias_fraction_within_3sigma"] >= 0.99, res


def test_isam2_smoothed_beats_the_mekf_against_truth(orbit):
    meas, _, iz, mk = orbit
    after = _both_settled_after_s(orbit)

    def scores(est):
        err, _ = attitude_error_ref_rad(est, meas.truth)
        keep = _t_s(est) >= after
        db = est.gyro_bias_body_rad_s - truth_bias_at(meas.truth, est.t_ns)
        return _rms(np.linalg.norm(err[keep], axis=1)), _rms(np.linalg.norm(db[keep], axis=1))

    att_s, bias_s = scores(iz)
    att_m, bias_m = scores(mk)
    # a smoother uses the future as well as the past: never worse than a filter on the same model
    assert att_s <= att_m, f"smoothed {att_s * RAD2DEG:.4f} deg vs MEKF {att_m * RAD2DEG:.4f} deg"
    assert bias_s <= bias_m, f"smoothed {bias_s * DEG_H_PER_RAD_S:.2f} vs MEKF {bias_m * DEG_H_PER_RAD_S:.2f} deg/h"


def test_agreement_of_an_estimate_with_itself_and_frame_check(orbit):
    _, _, iz, mk = orbit
    same = agreement(mk, mk, after_s=100.0)
    assert same["fraction_within_3sigma"] == 1.0 and same["max_deg"] < 1e-9
    with pytest.raises(ConfigError, match="expected estimates in one reference frame, got 'eci' and 'ned'"):
        agreement(mk, dataclasses.replace(iz, frame="ned"))


# ----------------------------------------------------------------------------- 3. MEKF alone

def test_mekf_converges_from_no_truth_on_an_orbit(orbit):
    meas, _, _, mk = orbit
    d = mk.diagnostics
    assert d["alignment"]["method"] == "bank-4-about-field" and d["hypotheses_alive_final"] == 1
    # GTSAM_NOTES: four starts 90 deg apart converged within 140 s every time (measured here: 48-92 s
    # over seeds 1-20)
    assert d["converge_time_s"] is not None and d["converge_time_s"] <= 140.0, d["bank_events"]
    err, _ = attitude_error_ref_rad(mk, meas.truth)
    after = _t_s(mk) >= d["converge_time_s"]
    # a wrong hypothesis would be >= 45 deg off; after convergence the error is at the 1-deg sigma level
    assert np.degrees(np.linalg.norm(err[after], axis=1)).max() < 3.0


def test_mekf_is_consistent_after_convergence(orbit):
    meas, _, _, mk = orbit
    after = _t_s(mk) >= mk.diagnostics["converge_time_s"]
    err, _ = attitude_error_ref_rad(mk, meas.truth)
    e = nees(err[after], mk.cov_att_rad2[after])
    # 3 dof: a consistent filter averages 3. The errors are correlated over minutes, so an hour holds only
    # tens of independent samples, and the model treats the gyro's 5 Hz low-pass as a pure delay (iSAM2 on
    # the same model shows the same ~3.5 on such runs). A sigma wrong by sqrt(2) would give 6 or 1.5.
    assert 1.5 < e.mean() < 6.0, f"mean NEES {e.mean():.2f}"
    # the innovations: ~35,000 3-dof samples, mean 3 to within a few percent if the magnetometer sigma
    # (noise plus quantisation) is right
    assert 2.85 < mk.diagnostics["nis_mean_converged"] < 3.15


def test_mekf_final_bias_within_3_sigma_of_truth(orbit):
    meas, _, _, mk = orbit
    db = mk.gyro_bias_body_rad_s[-1] - truth_bias_at(meas.truth, mk.t_ns[-1:])[0]
    sig = np.sqrt(np.diag(mk.cov_bias_rad2_s2[-1]))
    assert np.all(np.abs(db) < 3.0 * sig), f"bias error {db * DEG_H_PER_RAD_S} deg/h, sigma {sig * DEG_H_PER_RAD_S}"
    # and the tumble made it observable: sigma far below the 0.1 deg/s (360 deg/h) prior
    assert np.all(sig * DEG_H_PER_RAD_S < 10.0)


def test_mekf_magnetometer_only_lab_reports_the_field_axis_as_unknown(lab_static):
    meas = dataclasses.replace(lab_static, accel_body_m_s2=None)
    cfg = _config(meas, "ned")
    mk = get_estimator("mekf")(meas, cfg)
    u = meas.truth.b_ref_T[0] / np.linalg.norm(meas.truth.b_ref_T[0])          # the field axis (ned)
    sig_about = np.sqrt(np.einsum("i,nij,j->n", u, mk.cov_att_rad2, u))
    # one fixed field vector: the rotation about it is unobservable; the filter must say so at every
    # epoch (metrics' threshold for 'not observable': 10 deg)
    assert sig_about.min() * RAD2DEG > UNOBSERVABLE_SIGMA_DEG
    assert mk.diagnostics["converge_time_s"] is None
    err, _ = attitude_error_ref_rad(mk, meas.truth)
    # ... while across the field it is well determined (sigma ~0.02 deg) and right
    perp = err - np.outer(err @ u, u)
    P = mk.cov_att_rad2[-1]
    proj = np.eye(3) - np.outer(u, u)
    assert math.sqrt(np.trace(proj @ P @ proj) / 2) * RAD2DEG < 0.1
    assert np.degrees(np.linalg.norm(perp[-1])) < 0.5
    # and the bias along the body field axis keeps (most of) its prior sigma (0.1 deg/s)
    p_body = meas.b_body_T[-1] / np.linalg.norm(meas.b_body_T[-1])
    sig_b_along = math.sqrt(p_body @ mk.cov_bias_rad2_s2[-1] @ p_body)
    assert sig_b_along > 0.5 * cfg.gyro_bias_prior_sigma_rad_s


def test_mekf_with_gravity_starts_from_triad_and_stays_honest(lab_static):
    cfg = _config(lab_static, "ned")
    mk = get_estimator("mekf")(lab_static, cfg)
    assert mk.diagnostics["alignment"]["method"] == "triad-gravity-mag"
    err, _ = attitude_error_ref_rad(mk, lab_static.truth)
    # TRIAD from a level accelerometer and the compass: within the graph's 4 deg alignment sigma
    assert np.degrees(np.linalg.norm(err[0])) < 4.0
    # no gravity updates after the start: the rotation about the field drifts with the unobservable bias
    # along it; the filter's sigma must cover the error (3 sigma) at every epoch, which the body-frame
    # error MEKF failed (bias 700 deg/h off, claimed 8 deg/h: module docstring)
    u = lab_static.truth.b_ref_T[0] / np.linalg.norm(lab_static.truth.b_ref_T[0])
    sig_about = np.sqrt(np.einsum("i,nij,j->n", u, mk.cov_att_rad2, u))
    assert np.all(np.abs(err @ u) < 3.0 * sig_about + 1e-3)
    db = mk.gyro_bias_body_rad_s - truth_bias_at(lab_static.truth, mk.t_ns)
    sig_b = np.sqrt(np.einsum("nii->ni", mk.cov_bias_rad2_s2))
    assert np.all(np.abs(db[-1]) < 3.0 * sig_b[-1])


def test_mekf_skips_nan_magnetometer_rows():
    meas = simulate("orbit", duration_s=60.0, seed=SEED)
    b = meas.b_body_T.copy()
    b[5:50:3] = np.nan
    b[60, 1] = np.nan
    bad = dataclasses.replace(meas, b_body_T=b)
    mk = get_estimator("mekf")(bad, _config(bad, "eci"))
    n_nan = int(np.any(np.isnan(b), axis=1).sum())
    assert mk.diagnostics["counts"]["mag_nan_skipped"] == n_nan
    # (the last sample falls after the last gyro stamp once the stamps are moved back by the delay)
    assert len(mk.t_ns) == len(meas.mag_t_ns) - n_nan - mk.diagnostics["counts"]["mag_outside_gyro_span"]
    assert np.all(np.isfinite(mk.q_ref_body_wxyz)) and np.all(np.isfinite(mk.cov_att_rad2))


@pytest.mark.skipif(not mekf_mod.HAVE_NUMBA, reason="numba not installed: only the numpy loop exists")
def test_mekf_numba_and_numpy_loops_agree():
    # the same equations twice (H12): compiled scalar loops and numpy matrices, over a bank of 4 and
    # its selection and replay; agreement to 1e-9 relative (rounding order differs, nothing else)
    meas = simulate("orbit", duration_s=90.0, seed=SEED)
    cfg = _config(meas, "eci")
    prob = build_problem(meas, cfg)
    fast = run_mekf(prob, meas, cfg, options=MEKFConfig())
    slow = run_mekf(prob, meas, cfg, options=MEKFConfig(use_numba=False))
    assert fast.diagnostics["implementation"] == "numba" and slow.diagnostics["implementation"] == "numpy"
    ev_f, ev_s = fast.diagnostics["bank_events"], slow.diagnostics["bank_events"]
    assert [(e["t_s"], e["hypothesis"], e["action"]) for e in ev_f] == [
        (e["t_s"], e["hypothesis"], e["action"]) for e in ev_s]
    assert ev_f[-1]["action"] == "replayed"                # the bank was resolved inside the 90 s
    for a, b in zip(ev_f, ev_s):
        assert a.get("delta_nll", 0.0) == pytest.approx(b.get("delta_nll", 0.0), rel=1e-9)
    ang = (quat_wxyz_to_rotation(fast.q_ref_body_wxyz) * quat_wxyz_to_rotation(slow.q_ref_body_wxyz).inv()).magnitude()
    assert ang.max() < 1e-9
    for name in ("cov_att_rad2", "cov_bias_rad2_s2"):
        A, B = getattr(fast, name), getattr(slow, name)
        sig = np.sqrt(np.einsum("nii->ni", B))
        assert np.max(np.abs(A - B) / (sig[:, :, None] * sig[:, None, :])) < 1e-9, name
    sig_b = np.sqrt(np.einsum("nii->ni", slow.cov_bias_rad2_s2))
    assert np.max(np.abs(fast.gyro_bias_body_rad_s - slow.gyro_bias_body_rad_s) / sig_b) < 1e-9


def test_estimators_are_registered():
    assert {"mekf", "thesis-kf"} <= set(ESTIMATOR_NAMES)
    assert get_estimator("mekf") is estimate_mekf
    assert get_estimator("thesis-kf") is thesis_kf.estimate_thesis_kf
    with pytest.raises(ConfigError, match="n_hypotheses: expected >= 1, got 0"):
        MEKFConfig(n_hypotheses=0)


def test_thesis_kf_skips_nan_accelerometer_rows():
    meas = simulate("lab-turn", duration_s=20.0, seed=SEED)
    acc = meas.accel_body_m_s2.copy()
    acc[:30] = np.nan                        # the first epochs have no tilt, hence no angles
    acc[900:950] = np.nan
    est = get_estimator("thesis-kf")(dataclasses.replace(meas, accel_body_m_s2=acc), _config(meas, "ned"))
    assert np.all(np.isfinite(est.q_ref_body_wxyz)) and np.all(np.isfinite(est.cov_att_rad2))
    err, _ = attitude_error_ref_rad(est, meas.truth)
    assert np.degrees(np.linalg.norm(err[-50:], axis=1)).max() < 1.5     # as in the clean lab-turn run


# ----------------------------------------------------------------------------- issue #14: the first estimate

def test_bank_ties_go_to_the_alignment_whatever_the_rounding():
    # four starts 90 deg apart about the field are indistinguishable to one field sample: their J differ by
    # rounding only (~1e-14 measured). Whatever that rounding is on a machine, the choice must be the same
    # (hypothesis 0, the alignment); a real difference (0.1 nat, far above rounding) must still win.
    rng = np.random.default_rng(SEED)
    for _ in range(200):
        J = 12.345 + rng.normal(0.0, 1e-13, size=4)
        assert mekf_mod.best_hypothesis(J) == 0
    J = np.array([5.0, 4.9, 5.0, 5.0])
    assert mekf_mod.best_hypothesis(J) == 1
    rows = np.array([[1.0, 1.0 - 4e-14, 1.0 + 4e-14, 1.0], [3.0, 2.0, 2.0 + 1e-12, 9.0]])
    assert list(mekf_mod.best_hypothesis(rows)) == [0, 1]


def test_mekf_kernel_leaves_no_epoch_unwritten(monkeypatch):
    # the outputs start as NaN: a kernel that skips an epoch must raise, never hand back memory as an estimate
    meas = simulate("orbit", duration_s=30.0, seed=SEED)
    cfg = _config(meas, "eci")
    prob = build_problem(meas, cfg)
    real = mekf_mod.run_numpy

    def skips_first(*args):
        out = real(*args)
        args[-6][0] = np.nan                 # out_q of the chunk's first epoch, as if never written
        return out

    monkeypatch.setattr(mekf_mod, "run_numpy", skips_first)
    from fusion.errors import EstimationError
    with pytest.raises(EstimationError, match="expected a finite attitude at every epoch, got NaN at epoch 0"):
        run_mekf(prob, meas, cfg, options=MEKFConfig(use_numba=False))


@pytest.mark.parametrize("scenario,frame", [("orbit", "eci"), ("lab-turn", "ned")])
@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_every_estimators_first_estimate_is_a_real_estimate(name, scenario, frame):
    # the first row is an estimate, not a placeholder: finite, a unit quaternion, a positive-definite
    # covariance, and the error against truth inside it (NEES of 3 dof below 16.3, the 99.9 % chi-square
    # point; the MEKF's bank covariance carries its hypotheses' spread about the field). The graph's first
    # keyframe sits the removed gyro delay (~50 ms) before the truth starts: the first row INSIDE the truth
    # span is scored (the clamped truth would add the motion over those 50 ms).
    if name == "thesis-kf" and frame == "eci":
        pytest.skip("the thesis's per-axis filter works in a local level frame (ned), not in orbit")
    meas = simulate(scenario, duration_s=60.0, seed=SEED)
    cfg = _config(meas, frame)
    est = get_estimator(name)(meas, cfg)
    q0, P0 = est.q_ref_body_wxyz[0], est.cov_att_rad2[0]
    assert np.all(np.isfinite(q0)) and abs(np.linalg.norm(q0) - 1.0) < 1e-9
    assert np.all(np.linalg.eigvalsh(P0) > 0.0)
    err, inside = attitude_error_ref_rad(est, meas.truth)
    k = int(np.argmax(inside))
    assert (est.t_ns[k] - est.t_ns[0]) * 1e-9 < 1.5          # the first or second keyframe
    if name == "thesis-kf":
        # its covariance is the thesis's per-axis model (not a consistent one): bound the angle instead, by
        # 3 sigma of one magnetometer heading (sigma / horizontal field) plus 3 sigma of a tilt at rest
        b_h = float(np.median(np.hypot(meas.truth.b_ref_T[:, 0], meas.truth.b_ref_T[:, 1])))  # N, E
        tol = 3.0 * math.hypot(cfg.mag_sigma_T / b_h, cfg.gravity_rest_sigma_rad)
        assert np.linalg.norm(err[k]) < tol
    else:
        assert float(nees(err[k:k + 1], est.cov_att_rad2[k:k + 1])[0]) < 16.3


def test_numba_cache_is_keyed_by_source_content_and_kept_out_of_the_tree(tmp_path):
    # a stale kernel from other source can never load: the folder name is the source's SHA-256, so one
    # changed byte gives another folder; and it lives under the interpreter's prefix, not in the checkout
    from fusion.estimators import jit
    src = tmp_path / "kernel.py"
    src.write_text("def f(x):\n    return x + 1\n")
    a = jit.cache_dir_for(src)
    src.write_text("def f(x):\n    return x + 2\n")
    b = jit.cache_dir_for(src)
    if a is None:
        pytest.skip("the interpreter's prefix is not writable here: kernels compile in memory (no cache)")
    assert a != b and a.parent == b.parent == jit.CACHE_ROOT
    import sys
    from pathlib import Path
    assert Path(sys.prefix) in a.parents
    if mekf_mod.HAVE_NUMBA:
        src_dir = Path(mekf_kernels.__file__).parent / "__pycache__"
        assert not list(src_dir.glob("mekf_kernels.*.nbi")), "numba wrote its index into the source tree"
