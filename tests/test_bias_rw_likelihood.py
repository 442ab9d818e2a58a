"""The bias random walk of an unnamed gyro without gravity, by the MEKF's innovation likelihood
(fusion.estimators.bias_rw): a tactical-grade gyro no longer gets a consumer MEMS gyro's 2e-5."""
from __future__ import annotations

import pytest

from fusion.api import estimate
from fusion.simulate import simulate


def _rw_row(run):
    return next(m for m in run.setup.model if m.name == "gyro_bias_random_walk")


@pytest.mark.parametrize("gyro, rw_true, lo, hi", [("fog-tactical", 5e-9, 1e-9, 1e-7), ("mpu6050", 1e-6, 1e-7, 1e-5)])
def test_an_unnamed_gyro_in_orbit_gets_its_random_walk_from_the_data(gyro, rw_true, lo, hi):
    named = estimate(simulate("orbit", duration_s=600.0, seed=1, gyro_profile=gyro), "isam2", check=False)
    anon = estimate(simulate("orbit", duration_s=600.0, seed=1, gyro_profile=gyro, anonymous=True), "isam2", check=False)
    row = _rw_row(anon)
    assert row.source.startswith("estimated from this log: the MEKF's innovation likelihood"), row
    # within a decade of the truth either way (the grid's half decades; 10 min cannot resolve a FOG's walk
    # below ~1e-8, so its band reaches the floor), and never the 2e-5 default
    assert lo <= row.value <= hi, (row.value, rw_true)
    # the goal: within 1.2x of the same log run with the true model (measured 1.09 / 1.12 here)
    a, n = anon.summary["accuracy_per_sample"], named.summary["accuracy_per_sample"]
    assert a["attitude_rms_deg"] <= 1.2 * n["attitude_rms_deg"], (a["attitude_rms_deg"], n["attitude_rms_deg"])


def test_a_ground_log_with_gravity_keeps_the_default_random_walk():
    run = estimate(simulate("handheld", duration_s=20.0, seed=4, anonymous=True), "isam2", check=False, frame="enu")
    assert _rw_row(run).source.startswith("default"), _rw_row(run)
