"""Estimator behaviour under bad data: gyro gaps, magnetic disturbances (issue: hardening)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fusion.estimators import config_from_profiles, get_estimator
from fusion.estimators import mekf as mekf_mod
from fusion.metrics import attitude_error_ref_rad
from fusion.sensors import get_gyro_profile, get_mag_profile
from fusion.simulate.scenarios import simulate


def _cfg(**over):
    return config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), 100.0, frame="eci", **over)


@pytest.fixture(scope="module")
def gap_log():
    meas = simulate("orbit", duration_s=900.0, seed=6)
    t = (meas.gyro_t_ns - meas.gyro_t_ns[0]) * 1e-9
    keep = (t < 400.0) | (t >= 430.0)                  # 30 s without gyro; the magnetometer goes on
    return dataclasses.replace(meas, gyro_t_ns=meas.gyro_t_ns[keep], omega_body_rad_s=meas.omega_body_rad_s[keep])


@pytest.mark.parametrize("name", ["isam2", "batch"])
def test_gyro_gap_restarts_instead_of_integrating(gap_log, name):
    est = get_estimator(name)(gap_log, _cfg())
    c = est.diagnostics["counts"]
    assert c["gyro_gaps"] == 1 and abs(c["gyro_gap_total_s"] - 30.0) < 0.1
    assert c["mag_in_gyro_gap"] > 250            # ~300 samples at 10 Hz could not be carried by the gyro
    assert any("gyro gap" in w for w in est.diagnostics["warnings"])
    err, _ = attitude_error_ref_rad(est, gap_log.truth)
    ang = np.degrees(np.linalg.norm(err, axis=1))
    t = (est.t_ns - est.t_ns[0]) * 1e-9
    # a 4 deg/s tumble for 30 s is ~120 deg of unmeasured motion: holding the last rate across it would
    # leave degrees of error; the restart re-acquires within the alignment window (~100 s)
    late = t > 600.0
    assert np.sqrt(np.mean(ang[late] ** 2)) < 0.5, ang[late].max()
    # honest covariance: right after the gap the attitude sigma is far larger than just before it
    sig = np.sqrt(np.trace(est.cov_att_rad2, axis1=1, axis2=2))
    i_before = np.searchsorted(t, 399.0)
    i_after = np.searchsorted(t, 430.0)
    if name == "isam2":                          # filtered: at the time, nothing after the gap is known yet
        f = est.filtered
        sf = np.sqrt(np.trace(f.cov_att_rad2, axis1=1, axis2=2))
        tf = (f.t_ns - f.t_ns[0]) * 1e-9
        assert sf[np.searchsorted(tf, 430.5)] > 10 * sf[np.searchsorted(tf, 399.0)]
    assert sig[i_after] > sig[i_before]


def _disturbed(seed=3):
    meas = simulate("orbit", duration_s=1200.0, seed=seed)
    t = (meas.mag_t_ns - meas.mag_t_ns[0]) * 1e-9
    window = (t > 500.0) & (t < 700.0)
    b = meas.b_body_T.copy()
    b[window] += np.array([15e-6, -10e-6, 8e-6])       # a body-fixed 20 uT disturbance (magnetorquer) for 200 s
    return dataclasses.replace(meas, b_body_T=b)


def test_magnetic_disturbance_bounded_with_gating_and_grows_without():
    meas = _disturbed()
    out = {}
    for label, cfg in (("protected", _cfg()),
                       ("unprotected", _cfg(mag_gate_fraction=0.0, mag_huber_k=0.0, innovation_gate=False))):
        est = get_estimator("isam2")(meas, cfg)
        err, _ = attitude_error_ref_rad(est, meas.truth)
        t = (est.t_ns - est.t_ns[0]) * 1e-9
        ang = np.degrees(np.linalg.norm(err, axis=1))
        out[label] = (ang[(t > 500) & (t < 800)].max(), est.diagnostics["counts"])
    # with the magnitude gate, the innovation gate and the Huber loss the 200 s disturbance is ignored:
    # the gyro carries the attitude (bias ~few deg/h over 200 s: < 0.5 deg)
    assert out["protected"][0] < 1.0, out
    # taken at face value, 20 uT on a ~35 uT field bends the attitude by many degrees
    assert out["unprotected"][0] > 5.0, out
    c = out["protected"][1]
    assert c["mag_gated"] + c.get("mag_innovation_gated", 0) > 1000   # most of the 2000 window samples
    assert out["unprotected"][1]["mag_gated"] == 0


def test_gates_do_not_reject_clean_data():
    meas = simulate("orbit", duration_s=600.0, seed=8)
    est = get_estimator("isam2")(meas, _cfg())
    c = est.diagnostics["counts"]
    # chi-square(3) at 1e-4 and a 25 % magnitude gate on 200 nT noise: essentially nothing is gated
    assert c["mag_gated"] == 0
    assert c.get("mag_innovation_gated", 0) < 0.01 * c["mag_used"]


def _mekf_gap_numbers(est, meas):
    err, _ = attitude_error_ref_rad(est, meas.truth)
    t = (est.t_ns - est.t_ns[0]) * 1e-9
    nees = np.einsum("ni,ni->n", err, np.linalg.solve(est.cov_att_rad2, err[..., None])[..., 0])
    return t, np.degrees(np.linalg.norm(err, axis=1)), nees


def test_mekf_gyro_gap_restarts_instead_of_integrating(gap_log, monkeypatch):
    est = get_estimator("mekf")(gap_log, _cfg())
    c = est.diagnostics["counts"]
    assert c["gyro_gaps"] == 1 and c["gyro_gap_restarts"] == 1        # build_problem's gap, the graph's threshold
    assert any(w.startswith("mekf: restarted 1 time(s) after a gyro gap") for w in est.diagnostics["warnings"])
    t, ang, nees = _mekf_gap_numbers(est, gap_log)
    i_start, i_before, i_after = 0, np.searchsorted(t, 399.9), np.searchsorted(t, 430.0)   # gap: 400-430 s
    tr = np.trace(est.cov_att_rad2, axis1=1, axis2=2)
    # the restart is the start-up alignment (the bank about the field): its covariance is the start-up one
    # (measured 4.318 rad^2 both), not the 3.6e-6 rad^2 of just before the gap
    assert tr[i_after] >= 0.95 * tr[i_start] and tr[i_after] > 1e5 * tr[i_before]
    # the bias is kept: its sigma grew by the random walk over 30 s (2.3 -> 2.6 deg/h, measured), it is not
    # reset to the 360 deg/h turn-on prior
    sb = np.sqrt(np.einsum("nii->ni", est.cov_bias_rad2_s2))
    assert np.all(sb[i_after] > sb[i_before]) and np.all(sb[i_after] < 2.0 * sb[i_before])
    # honest right after the gap: the first 10 s (the bank still tens of degrees off, measured up to 155 deg)
    # have a NEES of mean ~2.7 and max ~9, inside the chi-square(3) 1e-3 tail (16.3)
    w = (t >= 430.0) & (t < 440.0)
    assert nees[w].mean() < 6.0 and nees[w].max() < 16.3, (nees[w].mean(), nees[w].max())
    # re-acquired as at start-up (there: bank selected after 20 s, largest sigma below 1 deg after ~60 s):
    # from 60 s after the gap every error stays below 1 deg (measured max 0.48, RMS 0.27 deg), the RMS below
    # the graph estimators' 0.5 deg
    late = t > 490.0
    assert ang[late].max() < 1.0 and np.sqrt(np.mean(ang[late] ** 2)) < 0.5, (ang[late].max(),)
    assert 2.0 < nees[late].mean() < 4.5                           # consistent again (3 dof; measured 3.07)

    # without the restart (the held rate integrated across the 30 s): ~5 deg off while claiming ~0.1 deg
    monkeypatch.setattr(mekf_mod, "gap_restart_epochs", lambda prob, mag_t: np.zeros(0, dtype=np.int64))
    held = get_estimator("mekf")(gap_log, _cfg())
    t_h, ang_h, nees_h = _mekf_gap_numbers(held, gap_log)
    w_h = (t_h >= 430.0) & (t_h < 440.0)
    assert ang_h[w_h].min() > 2.0 and nees_h[w_h].mean() > 100.0, (ang_h[w_h].min(), nees_h[w_h].mean())


@pytest.mark.skipif(not mekf_mod.HAVE_NUMBA, reason="numba not installed: only the numpy loop exists")
def test_mekf_gap_restart_is_the_same_in_numba_and_numpy():
    from fusion.estimators.problem import build_problem
    from fusion.frames import quat_wxyz_to_rotation
    meas = simulate("orbit", duration_s=150.0, seed=6)
    t = (meas.gyro_t_ns - meas.gyro_t_ns[0]) * 1e-9
    keep = (t < 60.0) | (t >= 75.0)                    # 15 s without gyro
    gap = dataclasses.replace(meas, gyro_t_ns=meas.gyro_t_ns[keep], omega_body_rad_s=meas.omega_body_rad_s[keep])
    cfg = _cfg()
    prob = build_problem(gap, cfg)
    fast = mekf_mod.run_mekf(prob, gap, cfg)
    slow = mekf_mod.run_mekf(prob, gap, cfg, options=mekf_mod.MEKFConfig(use_numba=False))
    ev = [(e["t_s"], e["hypothesis"], e["action"]) for e in fast.diagnostics["bank_events"]]
    assert ev == [(e["t_s"], e["hypothesis"], e["action"]) for e in slow.diagnostics["bank_events"]]
    assert "restarted after gyro gap" in [e[2] for e in ev] and ev[-1][2] == "replayed"   # resolved again
    ang = (quat_wxyz_to_rotation(fast.q_ref_body_wxyz) * quat_wxyz_to_rotation(slow.q_ref_body_wxyz).inv()).magnitude()
    assert ang.max() < 1e-9
    sig = np.sqrt(np.einsum("nii->ni", slow.cov_att_rad2))
    assert np.max(np.abs(fast.cov_att_rad2 - slow.cov_att_rad2) / (sig[:, :, None] * sig[:, None, :])) < 1e-9
