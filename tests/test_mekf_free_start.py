"""The MEKF's start without gravity from the attitude-free bias (fusion.estimators.mekf, "Start without truth"):
a wide turn-on prior let the hypothesis bank settle ~165 deg from truth on simulated orbits."""
from __future__ import annotations

import pytest

from fusion.api import estimate
from fusion.simulate import simulate


@pytest.mark.parametrize("gyro, anonymous", [("mems-nodlpf", False), ("fog-tactical", True), ("mpu6050", True)])
def test_mekf_in_orbit_with_a_wide_bias_prior_finds_the_basin(gyro, anonymous):
    # mems-nodlpf's own prior (0.5 deg/s = 1800 deg/h) and the unknown-sensor prior (3 deg/s) are both wider than
    # 10 sigma of the attitude-free bias (82-86 deg/h on this 10 min window: 2x and 13x): before, the bank chose
    # a start 166 deg off
    meas = simulate("orbit", duration_s=600.0, seed=1, gyro_profile=gyro, anonymous=anonymous)
    run = estimate(meas, "mekf", check=False)
    acc = run.summary["accuracy_per_sample"]
    # 200 nT on a ~25 uT field is 0.5 deg a sample at 10 Hz, averaged with the gyro to ~0.1 deg (measured
    # 0.06-0.11); 0.5 deg is 5x that and 300x below the wrong basin
    assert acc["attitude_rms_deg"] < 0.5, acc
    # consistent to a factor ~2 in variance (3 dof; measured 1.6): not the 1e5-1e6 of the wrong basin above, nor a
    # covariance the 10-sigma start left 3x too wide (below)
    assert 1.0 < acc["nees_mean"] < 6.0, acc
    start = run.estimate.diagnostics["bias_start"]
    assert "attitude-free bias" in start["method"] and "not causal" in start["method"], start


def test_a_named_tight_prior_and_gravity_keep_the_turn_on_prior():
    orbit = estimate(simulate("orbit", duration_s=300.0, seed=2), "mekf", check=False)      # mpu6050: 0.1 deg/s
    assert orbit.estimate.diagnostics["bias_start"]["method"].startswith("the turn-on prior"), \
        orbit.estimate.diagnostics["bias_start"]
    ground = estimate(simulate("handheld", duration_s=30.0, seed=2, anonymous=True), "mekf", check=False, frame="enu")
    assert ground.estimate.diagnostics["alignment"]["method"] == "triad-gravity-mag"
    assert ground.estimate.diagnostics["bias_start"]["method"].startswith("gravity alignment")
