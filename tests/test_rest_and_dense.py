"""Rest detection (zero-rotation factors, factors/rest.py) and the attitude at every gyro sample
(fusion/estimators/dense.py), issue #16 items 4 and 6. Each tolerance says why."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from factors import rest
from fusion.estimators import stillness
from fusion.estimators import get_estimator
from fusion.estimators.dense import dense_estimate
from fusion.estimators.setup import RunOptions, resolve
from fusion.metrics import attitude_error_ref_rad, nees
from fusion.simulate.scenarios import simulate

SEED = 7
ND = math.radians(0.005)            # rad/s/sqrt(Hz)
RATE_HZ = 200.0


def _still(rng, n=200, turn_rad_s=np.zeros(3), spin_noise=0.0):
    """n samples at RATE_HZ of a sensor turning at turn_rad_s (0: still), z up, field north and down."""
    dt = 1.0 / RATE_HZ
    t = np.arange(n) * dt
    omega = turn_rad_s + rng.normal(0.0, ND / math.sqrt(dt), (n, 3)) + spin_noise * np.sin(2 * math.pi * 3 * t)[:, None]
    ang = np.linalg.norm(turn_rad_s) * t
    axis = turn_rad_s / np.linalg.norm(turn_rad_s) if np.linalg.norm(turn_rad_s) > 0 else np.array([0, 0, 1.0])
    from scipy.spatial.transform import Rotation
    R = Rotation.from_rotvec(ang[:, None] * axis)                       # R_ref_body(t)
    acc = R.inv().apply([0.0, 0.0, 9.81]) + rng.normal(0, 0.02, (n, 3))
    mag = R.inv().apply([20e-6, 0.0, -40e-6]) + rng.normal(0, 100e-9, (n, 3))
    return omega + [0.003, -0.002, 0.001], acc, mag[::4]


def _runs(rng, n_intervals, **kw):
    om, acc, mag = _still(rng, n=200 * n_intervals, **kw)
    test = dict(noise_density_rad_s_sqrt_hz=ND, dt_sample_s=1 / RATE_HZ, g_m_s2=9.81, gate_m_s2=0.3)
    cand = []
    for k in range(n_intervals):
        d = stillness.still_interval(om[200 * k:200 * (k + 1)], acc[200 * k:200 * (k + 1)], mag[50 * k:50 * (k + 1)], **test)
        if d is not None:
            cand.append((k, d))
    return stillness.still_runs(cand), len(cand)


def test_rest_test_accepts_still_and_rejects_slow_turns_and_motion():
    # 10 s still: every 1 s interval is at rest. A steady 1.5 deg/s turn about the vertical (under the
    # 10 deg/s mean-rate threshold, no rate spread, gravity fixed) passes each interval on its own (its
    # halves' field differs by 0.75 deg x 20/45 uT horizontal share = 0.33 deg, under the 0.5 deg floor)
    # but drifts 0.67 deg per interval: no run of 3 intervals stays within the floor, nothing is at rest.
    # (Slower steady turns, below ~0.5 deg/s, can pass in runs of 3-4: the floor's price.) A 3 Hz wobble
    # of 0.05 rad/s (rate spread 10x the noise) fails every interval.
    rng = np.random.default_rng(SEED)
    assert _runs(rng, 10)[0] == list(range(10))
    runs, n_cand = _runs(rng, 10, turn_rad_s=np.array([0.0, 0.0, math.radians(1.5)]))
    assert n_cand >= 8 and runs == []
    assert _runs(rng, 10, spin_noise=0.05) == ([], 0)


def test_rest_factors_pin_the_bias_to_the_gyro_noise():
    # a still lab log naming no sensor: (nearly) every interval is at rest; each measures the bias as the
    # mean rate with sigma_m = sqrt(nd^2 + sigma_r^2) per sqrt(Hz) (gyro noise over the interval and the
    # rest factor's 0.01 deg/s). A constant bias would be known to sigma_m / sqrt(T); the bias random walk
    # q caps what is known of the FINAL bias at the steady state sqrt(q sigma_m). Expected: the larger of
    # the two; the sigma must not go below ARW / sqrt(T) (the floor) and stay within 1.5x the expected;
    # the bias error lies inside 4 sigma (a 1e-4 tail per axis)
    meas = dataclasses.replace(simulate("lab-static", duration_s=120.0, seed=SEED), sensor_profile={})
    st = resolve(meas, RunOptions(frame="ned"))
    est = get_estimator("batch")(meas, st.config)
    T = (meas.gyro_t_ns[-1] - meas.gyro_t_ns[0]) * 1e-9
    counts = est.diagnostics["counts"]
    assert counts["rest_intervals"] >= counts["keyframes"] - 3
    nd = st.config.gyro_noise_density_rad_s_sqrt_hz
    sig = np.sqrt(np.diag(est.cov_bias_rad2_s2[-1]))
    sigma_m = math.sqrt(nd**2 + rest.REST_RATE_SIGMA_RAD_S**2)
    expected = max(sigma_m / math.sqrt(T), math.sqrt(st.config.gyro_bias_rw_rad_s2_sqrt_hz * sigma_m))
    assert np.all(sig >= 0.9 * nd / math.sqrt(T)) and np.all(sig <= 1.5 * expected), (sig, expected)
    from fusion.metrics import truth_bias_at
    err = est.gyro_bias_body_rad_s[-1] - truth_bias_at(meas.truth, est.t_ns[-1:])[0]
    assert np.all(np.abs(err) < 4 * sig), (err, sig)
    # without the rest test the same graph knows the bias worse (measured 1.5x here, where the simulated
    # field and gravity are clean and already hold the attitude to ~0.03 deg per keyframe; on BROAD's
    # disturbed lab field the rest factors take the final bias error from 76 to 10 deg/h)
    off = get_estimator("batch")(meas, st.config.replace(rest_detection=False))
    assert np.max(np.sqrt(np.diag(off.cov_bias_rad2_s2[-1]))) > 1.25 * np.max(sig)


@pytest.mark.parametrize("name", ["isam2", "mekf"])
def test_dense_rows_at_epochs_are_the_epochs_and_between_them_stay_consistent(name):
    # at an epoch's stamp the dense row IS the epoch's estimate (bit for bit); between epochs the error
    # against truth at every sample scores like the epochs (RMS within 5 %: the gyro carries the attitude
    # with errors of nd sqrt(dt) ~ 0.005 deg over a 1 s keyframe, against a ~0.05 deg epoch error) and the
    # NEES mean stays within 15 % of the epochs' (the bridge covariance adds what the gyro adds)
    meas = simulate("orbit", duration_s=600.0, seed=SEED)
    st = resolve(meas, RunOptions())
    est = get_estimator(name)(meas, st.config)
    d = dense_estimate(est, meas, st.config)
    at = np.isin(d.t_ns, est.t_ns)
    if name == "isam2":                               # keyframes sit on (delay-shifted) gyro stamps
        assert at.sum() == len(est.t_ns)
        k = np.searchsorted(est.t_ns, d.t_ns[at])
        np.testing.assert_array_equal(d.q_ref_body_wxyz[at], est.q_ref_body_wxyz[k])
        np.testing.assert_array_equal(d.cov_att_rad2[at], est.cov_att_rad2[k])
    assert len(d.t_ns) > 9 * len(est.t_ns) and np.all(np.diff(d.t_ns) > 0)
    q = slice(len(est.t_ns) // 4, None)
    qd = d.t_ns >= est.t_ns[len(est.t_ns) // 4]
    e_ep, _ = attitude_error_ref_rad(est, meas.truth)
    e_d, _ = attitude_error_ref_rad(d, meas.truth)
    rms = lambda e: float(np.sqrt(np.mean(np.sum(e**2, axis=1))))   # noqa: E731
    assert abs(rms(e_d[qd]) / rms(e_ep[q]) - 1.0) < 0.05
    n_ep = float(np.mean(nees(e_ep[q], est.cov_att_rad2[q])))
    n_d = float(np.mean(nees(e_d[qd], d.cov_att_rad2[qd])))
    assert abs(n_d / n_ep - 1.0) < 0.15, (n_d, n_ep)


def test_output_rate_thins_and_keeps_the_epochs():
    # --output-rate 10: one row per 100 ms slot of the 100 Hz gyro (10x fewer), the keyframes always kept
    meas = simulate("orbit", duration_s=60.0, seed=SEED)
    st = resolve(meas, RunOptions())
    est = get_estimator("batch")(meas, st.config)
    full = dense_estimate(est, meas, st.config)
    thin = dense_estimate(est, meas, st.config, output_rate_hz=10.0)
    assert 0.09 < len(thin.t_ns) / len(full.t_ns) < 0.12
    assert np.all(np.isin(est.t_ns, thin.t_ns))


def test_keyframes_by_motion_cap_the_rotation_per_interval():
    # a 100 Hz gyro turning at 90 deg/s for 2 s, then still for 3 s: with a 20 deg bound the turn gets a
    # keyframe every 20 deg (0.22 s, 22 samples: 9 intervals over 180 deg) and the still part one per
    # second (the time cap, 100 samples); no interval turns more than the bound plus one sample's 0.9 deg
    from fusion.estimators.problem import keyframe_indices
    t = (np.arange(500) * 1e7).astype(np.int64)
    w = np.zeros((500, 3))
    w[:200, 2] = math.radians(90.0)
    idx = keyframe_indices(t, w, step=100, max_angle_rad=math.radians(20.0))
    turned = np.degrees(np.add.reduceat(np.abs(w[:, 2]) * 0.01, idx[:-1]))
    assert turned.max() <= 20.0 + 0.9
    assert 9 <= int(np.sum(idx < 200)) <= 11
    assert np.all(np.diff(idx[idx >= 200]) <= 100) and idx[-1] == 499
    np.testing.assert_array_equal(keyframe_indices(t, w, 100, 0.0), [0, 100, 200, 300, 400, 499])
