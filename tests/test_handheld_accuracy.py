"""The simulated handheld walk run with defaults (issue #16 items 5 and 9): the log names the phone's
sensors (bmi160 + ak09911), the building's field departs from IGRF by up to 15 uT. A profile describes
the sensor, not the building: the estimate must use the local field, estimate the field model's error
from the log, and say in its covariance how far north may be off. Each tolerance says why."""
from __future__ import annotations

import math

import numpy as np
import pytest

from fusion.api import estimate
from fusion.estimators.setup import RunOptions, resolve
from fusion.metrics import attitude_error_ref_rad
from fusion.simulate import simulate

# a consistent estimator's heading error (a constant offset: the building turns north by one draw) is one
# Gaussian draw against its sigma: |z| > 3.3 once in 1000 runs
Z_ONE_DRAW = 3.3


def _run(duration_s: float, seed: int):
    meas = simulate("handheld", duration_s=duration_s, seed=seed)
    run = estimate(meas, "isam2", frame="enu", check=False)
    est = run.estimate
    err, inside = attitude_error_ref_rad(est, meas.truth)
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    settled = inside & (t_s >= 0.25 * t_s[-1])           # the summary's own settling (metrics.SETTLE_FRACTION)
    return meas, run, err[settled], est.cov_att_rad2[settled]


def test_profile_magnetometer_in_a_building_gets_the_local_field_and_its_error():
    # setup only (no estimation): the named ak09911 keeps its white noise (0.4 uT + LSB), the field's
    # departure from IGRF is the log's (a 15 uT building: several uT of spread, far above 0.44 uT)
    meas = simulate("handheld", duration_s=30.0, seed=2)
    assert (meas.sensor_profile or {}).get("mag") == "ak09911"
    st = resolve(meas, RunOptions(frame="enu"))
    rows = {m.name: m for m in st.model}
    assert st.config.ref_field_T is not None
    assert rows["mag_white_noise"].source == "profile ak09911"
    assert rows["mag_field_model_error"].value > 1000.0                  # nT: > 2x the white noise
    assert st.config.mag_sigma_T > 5.0 * rows["mag_white_noise"].value * 1e-9
    assert any("departs from IGRF-14 beyond the ak09911 profile's noise" in w for w in st.warnings)
    # the heading reference: a few degrees (a 15 uT building on a 26 uT horizontal field), not zero
    assert math.radians(1.0) < st.config.heading_reference_sigma_rad < math.radians(30.0)
    # --field-model igrf is still obeyed
    assert resolve(meas, RunOptions(frame="enu", field_model="igrf")).config.ref_field_T is None


def test_thesis_sensor_in_an_igrf_field_keeps_igrf():
    # lab-static: MPU6050 + HMC5883L named, the simulated field IS IGRF's: nothing departs, so the
    # configuration is the profiles' (IGRF reference, the profile's sigma) exactly as before
    meas = simulate("lab-static", duration_s=120.0, seed=5)
    st = resolve(meas, RunOptions())
    rows = {m.name: m for m in st.model}
    assert st.config.ref_field_T is None
    assert rows["reference_field"].value == "IGRF-14"
    assert rows["mag_sigma"].source == "profile hmc5883l"
    assert st.config.heading_reference_sigma_rad == 0.0


def _check_consistency(err, cov, what):
    sig = np.sqrt(np.einsum("nii->ni", cov))
    # heading (about the ENU vertical): its error is a near-constant offset, one draw per run
    z_heading = float(np.mean(err[:, 2]) / np.median(sig[:, 2]))
    assert abs(z_heading) < Z_ONE_DRAW, f"{what}: heading {math.degrees(np.mean(err[:, 2])):.2f} deg against " \
                                        f"sigma {math.degrees(np.median(sig[:, 2])):.2f}"
    # tilt: gravity observes it at every keyframe; per dof its NEES of a consistent estimate is ~1. The
    # upper bound 3 is the task's consistency goal (an overconfident estimate was 600 per dof)
    tilt_nees = float(np.mean(np.einsum("ni,nij,nj->n", err[:, :2], np.linalg.inv(cov[:, :2, :2]), err[:, :2]))) / 2
    assert tilt_nees < 3.0, f"{what}: tilt NEES per dof {tilt_nees:.2f}"
    return z_heading, tilt_nees


def test_handheld_walk_with_defaults_is_consistent():
    # 60 s, one seed (~15 s on one core). Before: 6.7 deg RMS with NEES 1856 (the IGRF reference and the
    # profile's 0.44 uT against a 15 uT building); now 5.3 deg with NEES 0.8: the same heading offset the
    # building causes, with a covariance that says so
    meas, run, err, cov = _run(60.0, 3)
    z, tilt = _check_consistency(err, cov, "seed 3, 60 s")
    nees = float(np.mean(np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err)))
    # per dof within [0.1, 3]: below 0.1 the covariance would be so wide it says nothing (the measured
    # tilt sigma is ~2x its error here: a walk's gravity sigma is at or above the default, setup._gravity_sigma)
    assert 0.1 < nees / 3.0 < 3.0
    # the tilt is what gravity gives (test_gravity_velocity: ~0.3 deg on a walk): < 1 deg
    assert math.degrees(float(np.sqrt(np.mean(np.sum(err[:, :2] ** 2, axis=1))))) < 1.0
    # the turn-on bias (0.5 deg/s = 1800 deg/h per axis) is found: each axis within 3.3 of its sigma
    acc = run.summary["accuracy"]
    db, sb = np.array(acc["bias_error_final_deg_h"]), np.array(acc["bias_sigma_final_deg_h"])
    assert np.all(np.abs(db) < Z_ONE_DRAW * sb), (db, sb)


@pytest.mark.slow
@pytest.mark.parametrize("duration_s,seeds", [(60.0, (1, 2, 4, 5)), (120.0, (1, 2)), (300.0, (1,))])
def test_handheld_walk_consistent_over_seeds_and_durations(duration_s, seeds):
    # pooled over seeds: the mean NEES per dof inside [0.3, 3] (the task's goal; a 3-dof mean over
    # several runs whose heading draws are independent), and each run's heading and tilt as above
    per_dof = []
    for seed in seeds:
        _, run, err, cov = _run(duration_s, seed)
        _check_consistency(err, cov, f"seed {seed}, {duration_s:g} s")
        per_dof.append(float(np.mean(np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err))) / 3.0)
    assert 0.3 < np.mean(per_dof) < 3.0, per_dof
