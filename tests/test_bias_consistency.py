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
    c = bias_consistency(get_estimator(name)(clean, cfg), cfg)
    s = bias_consistency(get_estimator(name)(stepped, cfg), cfg)
    # the z of the check adds the two sigmas as if independent (conservative): measured 0.6 (batch) and
    # 1.0 (mekf) on the clean orbit; the step is 300 deg/h against a random walk of 2e-5 rad/s^2/sqrt(Hz)
    # (~2 deg/h over 60 s) and sigmas of ~3 deg/h: measured ~20
    assert c["bias_drift_max_sigma"] < 2.0 and c["bias_drift_warning"] is None
    assert s["bias_drift_max_sigma"] > 3 * BIAS_DRIFT_SIGMA_WARN and s["bias_drift_axis"] == "x"
    assert 840.0 <= s["bias_drift_t_s"] <= 960.0          # the window holding the step (60 s windows)
    assert "treat the bias sigma as optimistic" in s["bias_drift_warning"]


def test_summary_carries_the_check(logs_):
    _, stepped, cfg = logs_
    est = get_estimator("batch")(stepped, cfg)
    obs = summary(est, stepped, cfg)["observability"]
    assert obs["bias_drift_warning"] and obs["bias_drift_max_sigma"] > BIAS_DRIFT_SIGMA_WARN
