"""One contract over every name in the estimator registry (STYLE H12: the same test against every
implementation): the same short simulated orbit through each, and the same checks on what comes back.

Run: 120 s of the simulator's orbit (seed 5, 100 Hz gyro, frame 'eci'); about 6 s for all five.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from fusion.estimators import ESTIMATOR_NAMES, config_from_profiles, get_estimator
from fusion.metrics import summary
from fusion.sensors import get_gyro_profile, get_mag_profile
from fusion.simulate.scenarios import simulate
from fusion.types import Estimate

# the keys README's "Run summary" documents for every run (a log with truth adds "accuracy")
SUMMARY_KEYS = {"estimator", "frame", "source", "epochs", "duration_s", "gyro_bias_final_deg_h",
                "gyro_bias_sigma_final_deg_h", "attitude_sigma_final_deg", "observability", "diagnostics",
                "accuracy"}


@pytest.fixture(scope="module")
def orbit():
    meas = simulate("orbit", duration_s=120.0, seed=5)
    rate_hz = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
    cfg = config_from_profiles(get_gyro_profile(meas.sensor_profile["gyro"]),
                               get_mag_profile(meas.sensor_profile["mag"]), rate_hz, frame=meas.truth.frame)
    return meas, cfg


def _check_estimate(est: Estimate, meas, cfg, name: str) -> None:
    k = len(est.t_ns)
    assert est.estimator == name and est.frame == cfg.frame == meas.truth.frame
    # shapes (Estimate's own constructor checks them too; asserted here so a bypass fails)
    assert k >= 2 and est.t_ns.dtype == np.int64
    assert est.q_ref_body_wxyz.shape == (k, 4) and est.gyro_bias_body_rad_s.shape == (k, 3)
    assert est.cov_att_rad2.shape == (k, 3, 3) and est.cov_bias_rad2_s2.shape == (k, 3, 3)
    # time: strictly increasing, inside the log's span (an estimate never extrapolates past its data); the
    # gyro's stamps are moved back by its low-pass delay (sample k is the rate at t_k - gyro_delay_s), so the
    # span starts that much earlier; 1 us of slack for the delay's rounding to integer ns
    assert np.all(np.diff(est.t_ns) > 0)
    delay_ns = int(round(cfg.gyro_delay_s * 1e9))
    assert meas.gyro_t_ns[0] - delay_ns - 1000 <= est.t_ns[0], (est.t_ns[0] - meas.gyro_t_ns[0], delay_ns)
    assert est.t_ns[-1] <= meas.gyro_t_ns[-1], (est.t_ns[-1] - meas.gyro_t_ns[-1])
    # unit quaternions: 1e-9 is float rounding after ~1e4 normalised products, far below a 1e-6 rad error
    np.testing.assert_allclose(np.linalg.norm(est.q_ref_body_wxyz, axis=1), 1.0, atol=1e-9)
    assert np.all(np.isfinite(est.gyro_bias_body_rad_s))
    for nm in ("cov_att_rad2", "cov_bias_rad2_s2"):
        P = getattr(est, nm)
        assert np.all(np.isfinite(P)), nm
        # symmetric to rounding (1e-12 of the largest entry), positive definite at every epoch
        np.testing.assert_allclose(P, np.swapaxes(P, 1, 2), atol=1e-12 * float(np.max(np.abs(P))), err_msg=nm)
        assert np.all(np.linalg.eigvalsh(P)[:, 0] > 0.0), nm
    # a bias sigma above the gyro's white-noise floor over the whole record (N / sqrt(T), the CRLB with the
    # attitude known): no estimator may claim to know the bias better than the data can tell it
    T_s = (int(est.t_ns[-1]) - int(meas.gyro_t_ns[0])) * 1e-9
    floor_rad_s = cfg.gyro_noise_density_rad_s_sqrt_hz / np.sqrt(T_s)
    bias_sig_final = np.sqrt(np.diag(est.cov_bias_rad2_s2[-1]))
    assert np.all(bias_sig_final >= 0.99 * floor_rad_s), (bias_sig_final, floor_rad_s)   # 1 %: T to a sample


@pytest.mark.parametrize("name", ESTIMATOR_NAMES)
def test_every_registered_estimator_meets_the_contract(orbit, name):
    meas, cfg = orbit
    est = get_estimator(name)(meas, cfg)
    _check_estimate(est, meas, cfg, name)
    if est.filtered is not None:                  # a smoother's at-the-time estimates meet it as well
        _check_estimate(est.filtered, meas, cfg, name)
    s = summary(est, meas, cfg)
    assert SUMMARY_KEYS <= set(s), SUMMARY_KEYS - set(s)
    assert s["estimator"] == name and s["frame"] == cfg.frame and s["epochs"] == len(est.t_ns)
    for key in ("gyro_bias_final_deg_h", "gyro_bias_sigma_final_deg_h", "attitude_sigma_final_deg"):
        assert len(s[key]) == 3 and all(np.isfinite(s[key])), key
    # the summary is standard JSON as written to --json (no NaN / Infinity tokens in the contract keys)
    json.dumps({k: s[k] for k in SUMMARY_KEYS - {"diagnostics", "observability"}}, allow_nan=False)


def test_registry_rejects_an_unknown_name_in_one_line():
    from fusion.errors import ConfigError
    with pytest.raises(ConfigError, match=r"estimator: expected one of .*isam2.*got 'kalman'"):
        get_estimator("kalman")
