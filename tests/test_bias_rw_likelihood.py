"""The bias random walk of an unnamed gyro without gravity, by the MEKF's innovation likelihood
(fusion.estimators.bias_rw): a tactical-grade gyro no longer gets a consumer MEMS gyro's 2e-5."""
from __future__ import annotations

import pytest

from fusion.api import estimate
from fusion.estimators.setup import RunOptions, resolve
from fusion.simulate import simulate


def _rw_row(run):
    return next(m for m in run.setup.model if m.name == "gyro_bias_random_walk")


# fog-tactical: 10 min cannot tell its 5e-9 walk from none (the likelihood's interval reaches the grid's 1e-9
# floor), so only the upper end tests it: within the half decade above its hour's choice (1e-8), 600x below
# the 2e-5 default; mpu6050: a decade either side of its 1e-6
@pytest.mark.parametrize("gyro, rw_true, lo, hi", [("fog-tactical", 5e-9, 1e-9, 3.2e-8), ("mpu6050", 1e-6, 1e-7, 1e-5)])
def test_an_unnamed_gyro_in_orbit_gets_its_random_walk_from_the_data(gyro, rw_true, lo, hi):
    named = estimate(simulate("orbit", duration_s=600.0, seed=1, gyro_profile=gyro), "isam2", check=False)
    anon = estimate(simulate("orbit", duration_s=600.0, seed=1, gyro_profile=gyro, anonymous=True), "isam2", check=False)
    row = _rw_row(anon)
    assert row.source.startswith("estimated from this log: the MEKF's innovation likelihood"), row
    assert lo <= row.value <= hi, (row.value, rw_true)
    # the goal: within 1.2x of the same log run with the true model (measured 1.09 / 1.12 here)
    a, n = anon.summary["accuracy_per_sample"], named.summary["accuracy_per_sample"]
    assert a["attitude_rms_deg"] <= 1.2 * n["attitude_rms_deg"], (a["attitude_rms_deg"], n["attitude_rms_deg"])


def test_a_ground_log_with_gravity_keeps_the_default_random_walk():
    run = estimate(simulate("handheld", duration_s=20.0, seed=4, anonymous=True), "isam2", check=False, frame="enu")
    assert _rw_row(run).source.startswith("default"), _rw_row(run)


def test_fixed_lag_on_an_unnamed_tactical_gyro_resolves_its_prior_before_marginalising():
    # 900 s, seed 3: with the 10 s lag the first linearisations about a bias from a 3 deg/s prior were
    # marginalised and frozen, and the small random walk the likelihood finds could not undo them:
    # 0.26 deg RMS with NEES 156 (a confident wrong answer). The default for such a log is 30 s
    meas = simulate("orbit", duration_s=900.0, seed=3, gyro_profile="fog-tactical", anonymous=True)
    run = estimate(meas, "fixed-lag", check=False)
    row = next(m for m in run.summary["model"] if m["name"] == "fixed_lag_window")
    assert row["value"] == 30.0 and row["source"].startswith("default for a gyro the log does not name"), row
    acc = run.summary["accuracy_per_sample"]
    # named (true profile, 10 s lag): 0.041 deg; measured here 0.026; 0.08 is 2x the named and 3x below the lock
    assert acc["attitude_rms_deg"] < 0.08, acc
    assert acc["nees_mean"] < 10.0, acc            # 3 dof: measured 4.6; the frozen lock was 156
    given = estimate(meas, "fixed-lag", check=False, lag_s=10.0)      # --lag is the user's: kept
    assert not any(m["name"] == "fixed_lag_window" for m in given.summary["model"])


def test_a_long_log_is_scored_over_its_first_hours(monkeypatch):
    # the candidates' filter runs are capped (bias_rw.MAX_SPAN_S: a day-long log would spend a minute); the cap
    # is lowered here so that a 10 min log crosses it, and the source says what was used
    from fusion.estimators import bias_rw
    monkeypatch.setattr(bias_rw, "MAX_SPAN_S", 300.0)
    meas = simulate("orbit", duration_s=600.0, seed=1, gyro_profile="fog-tactical", anonymous=True)
    row = _rw_row(estimate(meas, "isam2", check=False))
    assert "over the log's first 300 s" in row.source, row
    value, note = bias_rw.likelihood_bias_rw(meas, resolve(meas, RunOptions()).config)
    assert note["span_s"] == 300.0 and note["candidates"] >= 8, note
    assert value == row.value                      # the setup's row is the likelihood's choice
