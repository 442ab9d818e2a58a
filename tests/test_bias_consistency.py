"""The bias-consistency check of the run summary (fusion.metrics.bias_consistency): the estimated gyro
bias may move only as its random walk and its sigmas allow; a change the model cannot explain (here a
300 deg/h step, like a temperature jump or a scale factor met in a fast rotation) is reported instead of a
confident bias sigma."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fusion.estimators import config_from_profiles, get_estimator
from fusion.metrics import BIAS_DRIFT_SIGMA_WARN, bias_consistency, summary
from fusion.sensors import HMC5883L, MPU6050
from fusion.simulate.scenarios import simulate


@pytest.fixture(scope="module")
def logs_():
    meas = simulate("orbit", duration_s=1800.0, seed=4)
    t = (meas.gyro_t_ns - meas.gyro_t_ns[0]) * 1e-9
    w = meas.omega_body_rad_s.copy()
    w[t >= 900.0] += np.radians([300.0, 0.0, 0.0]) / 3600.0      # a 300 deg/h step on body x at 900 s
    return meas, dataclasses.replace(meas, omega_body_rad_s=w), config_from_profiles(MPU6050, HMC5883L, 100.0, frame="eci")


@pytest.mark.parametrize("name", ["batch", "mekf"])
def test_consistent_bias_is_not_flagged_and_a_step_is(logs_, name):
    clean, stepped, cfg = logs_
    est_c, est_s = get_estimator(name)(clean, cfg), get_estimator(name)(stepped, cfg)
    c, s = bias_consistency(est_c, cfg), bias_consistency(est_s, cfg)
    # the z of the check adds the two sigmas as if independent (conservative: each z is at most N(0, 1) for
    # a consistent estimate); over 3 axes x ~22 windows the largest |N(0, 1)| passes the warning's 4 with
    # p = 66 x 6.3e-5 = 4e-3, so a clean run stays below it
    assert c["bias_drift_max_sigma"] < BIAS_DRIFT_SIGMA_WARN and c["bias_drift_warning"] is None
    # the step: 300 deg/h against the configured random walk (1e-6 rad/s^2/sqrt(Hz): 1.6 deg/h over a 60 s
    # window) and the estimates' own sigmas (2-3 deg/h): the window holding it moves the estimate by a large
    # part of the step, so z is far beyond the warning (3x = 12: a tenth of the step against the sigmas)
    assert s["bias_drift_max_sigma"] > 3 * BIAS_DRIFT_SIGMA_WARN and s["bias_drift_axis"] == "x"
    # and the estimate recovers the step itself: the same log with and without it differ only by the step,
    # so the final x biases differ by 300 deg/h within 4 of their two final sigmas combined, plus what is left
    # of the step's transient after the 900 s since it: the walk lets the estimate move with a time constant
    # tau = (sigma_b / q)^2 (~150 s here), a remainder of 300 deg/h x exp(-900 s / tau)
    step_rad_s = est_s.gyro_bias_body_rad_s[-1, 0] - est_c.gyro_bias_body_rad_s[-1, 0]
    var_s, var_c = est_s.cov_bias_rad2_s2[-1, 0, 0], est_c.cov_bias_rad2_s2[-1, 0, 0]
    tau_s = var_s / cfg.gyro_bias_rw_rad_s2_sqrt_hz**2
    t_since_s = (est_s.t_ns[-1] - clean.gyro_t_ns[0]) * 1e-9 - 900.0
    true_step_rad_s = np.radians(300.0) / 3600.0
    tol = 4.0 * np.sqrt(var_s + var_c) + true_step_rad_s * np.exp(-t_since_s / tau_s)
    assert abs(step_rad_s - true_step_rad_s) < tol, (step_rad_s * 206264.8, tol * 206264.8, tau_s)
    assert 840.0 <= s["bias_drift_t_s"] <= 960.0          # the window holding the step (60 s windows)
    assert "treat the bias sigma as optimistic" in s["bias_drift_warning"]


def test_summary_carries_the_check(logs_):
    _, stepped, cfg = logs_
    est = get_estimator("batch")(stepped, cfg)
    obs = summary(est, stepped, cfg)["observability"]
    assert obs["bias_drift_warning"] and obs["bias_drift_max_sigma"] > BIAS_DRIFT_SIGMA_WARN
