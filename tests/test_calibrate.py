"""Calibration and aiding for real sensors: the magnetometer hard/soft-iron fit, the gravity and
magnetometer-heading factors (zero at truth, analytic = numerical Jacobians: H7), the declination
option, and the gravity aid inside the estimators (used on the ground, never in orbit)."""
from __future__ import annotations

import argparse
import dataclasses
import json
import math

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors import R, gravity, mag_heading
from fusion.estimators import gravity_windows
from fusion.calibrate import (apply_mag_calibration, calibration_from_dict, fit_mag_calibration,
                              load_mag_calibration, real_sensor_noise)
from fusion.errors import ConfigError, EstimationError
from fusion.estimators import EstimatorConfig, get_estimator
from fusion.estimators.problem import build_problem, with_declination
from fusion import api
from fusion.cli import build_parser
from fusion.cli.imports import add_parsers
from fusion.cli.options import run_options
from fusion.simulate import simulate
from fusion.sensors import HMC5883L
from logs.calibration_json import save_mag_calibration
from logs.writer import write_log
from tests.factor_check import analytic_whitened_jacobian, numerical_whitened_jacobian

RNG = np.random.default_rng(20261213)
# a symmetric soft-iron matrix (what an attitude-free fit can recover) and a hard-iron offset of a few uT
SOFT_IRON = np.array([[1.06, 0.03, -0.02], [0.03, 0.95, 0.04], [-0.02, 0.04, 1.02]])
HARD_IRON_T = np.array([4e-6, -3e-6, 6e-6])


@pytest.fixture(scope="module")
def iron_orbit():
    """A tumbling CubeSat (3-5 deg/s, 600 s: every body direction swept) with hard and soft iron."""
    prof = dataclasses.replace(HMC5883L, name="hmc5883l-iron", hard_iron_T=HARD_IRON_T, soft_iron=SOFT_IRON)
    return simulate("orbit", duration_s=600.0, seed=4, mag_profile=prof)


def test_fit_recovers_hard_and_soft_iron(iron_orbit):
    cal = fit_mag_calibration(iron_orbit)
    assert cal.model == "full" and cal.reference == "igrf"
    # 6000 samples of 200 nT noise (+92 nT counts): the offset is fixed to a few nT
    np.testing.assert_allclose(cal.hard_iron_T, HARD_IRON_T, atol=30e-9)            # 30 nT
    np.testing.assert_allclose(cal.soft_iron_inv @ SOFT_IRON, np.eye(3), atol=2e-3)  # 0.2 % of the field
    # before: the iron's few-uT magnitude error; after: the sensor noise (200 nT + 92/sqrt(12) nT counts)
    assert cal.residual_before_T > 2e-6
    assert cal.residual_after_T < 260e-9


def test_apply_and_json_round_trip(iron_orbit, tmp_path):
    cal = fit_mag_calibration(iron_orbit)
    path = tmp_path / "cal.json"
    save_mag_calibration(path, cal)
    back = load_mag_calibration(path)
    np.testing.assert_array_equal(back.soft_iron_inv, cal.soft_iron_inv)
    fixed = apply_mag_calibration(iron_orbit, back)
    # the calibrated field matches the truth field in the body frame to the noise
    R_true = Rotation.from_quat(iron_orbit.truth.q_ref_body_wxyz[:, [1, 2, 3, 0]])
    b_true = R_true.inv().apply(iron_orbit.truth.b_ref_T)
    err = np.linalg.norm(fixed.b_body_T - b_true, axis=1)
    assert np.sqrt(np.mean(err**2)) < 600e-9               # 3-D error: sqrt(3) x 200 nT noise + counts
    assert fixed.notes["mag_calibration"]["model"] == "full"
    # the CLI route: --mag-calibration CAL.json (fusion.api.read_log, as `fusion run` reads its log); the log
    # stores the field as float64 tesla, so the round trip through the file is exact
    log = tmp_path / "iron.mcap"
    write_log(log, iron_orbit)
    np.testing.assert_array_equal(api.read_log(log, mag_calibration=path).b_body_T, fixed.b_body_T)


def test_calibration_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="expected format"):
        calibration_from_dict({"hard_iron_T": [0, 0, 0]})
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match=r"bad\.json: expected JSON"):
        load_mag_calibration(bad)
    with pytest.raises(ConfigError, match="no such file"):
        load_mag_calibration(tmp_path / "absent.json")


def test_fit_refuses_a_static_log():
    meas = simulate("lab-static", duration_s=60.0, seed=1)
    with pytest.raises(ConfigError, match="coverage"):
        fit_mag_calibration(meas)


def test_calibrate_mag_command(iron_orbit, tmp_path, capsys):
    log = tmp_path / "iron.mcap"
    write_log(log, iron_orbit)
    p = argparse.ArgumentParser()
    add_parsers(p.add_subparsers())
    out = tmp_path / "cal.json"
    args = p.parse_args(["calibrate-mag", str(log), "-o", str(out)])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "magnitude error RMS" in text and "after" in text
    d = json.loads(out.read_text())
    np.testing.assert_allclose(d["hard_iron_T"], HARD_IRON_T, atol=30e-9)


# ----------------------------------------------------------------------------- factors

def _values(Rm):
    v = gtsam.Values()
    v.insert(R(0), gtsam.Rot3(Rm))
    return v


@pytest.mark.parametrize("frame", ["ned", "enu"])
def test_gravity_factor_zero_at_truth_and_jacobian(frame):
    Rm = Rotation.from_rotvec([0.3, -0.5, 1.2]).as_matrix()
    up = gravity_windows.up_ref(frame)
    f_body = Rm.T @ up * 9.81                   # at rest: f = R^T (-g_ref), g_ref points down
    fac = gravity.gravity_factor(R(0), f_body, up, math.radians(1.0))
    vals = _values(Rm)
    assert np.max(np.abs(fac.unwhitenedError(vals))) < 1e-12
    vals_off = _values(Rm @ Rotation.from_rotvec([0.01, 0.02, -0.03]).as_matrix())
    np.testing.assert_allclose(analytic_whitened_jacobian(fac, vals_off), numerical_whitened_jacobian(fac, vals_off),
                               atol=1e-5 * 57.3)
    # the rotation about the vertical is not observed: the error does not change
    spin = _values(Rotation.from_rotvec(up * 0.7).as_matrix() @ Rm)
    assert np.max(np.abs(fac.unwhitenedError(spin))) < 1e-12


@pytest.mark.parametrize("frame", ["ned", "enu"])
def test_mag_heading_factor_zero_at_truth_and_jacobian(frame):
    b_ned = np.array([18.6e-6, 1.4e-6, 46.1e-6])
    b_ref = b_ned if frame == "ned" else np.array([b_ned[1], b_ned[0], -b_ned[2]])
    Rm = Rotation.from_rotvec([0.2, -0.4, 2.0]).as_matrix()
    m_body = Rm.T @ b_ref
    fac = mag_heading.mag_heading_factor(R(0), m_body, b_ref, frame, math.radians(2.0))
    assert abs(fac.unwhitenedError(_values(Rm))[0]) < 1e-12
    vals = _values(Rm @ Rotation.from_rotvec([0.05, -0.02, 0.04]).as_matrix())
    np.testing.assert_allclose(analytic_whitened_jacobian(fac, vals), numerical_whitened_jacobian(fac, vals),
                               atol=1e-4)
    # a heading offset of 3 deg about the vertical shows up as -3 deg... of error sign convention: yaw - psi_ref
    up = gravity_windows.up_ref(frame)
    turned = _values(Rotation.from_rotvec(-up * math.radians(3.0) if frame == "ned" else up * math.radians(3.0)).as_matrix() @ Rm)
    e = fac.unwhitenedError(turned)[0]
    assert abs(abs(math.degrees(e)) - 3.0) < 1e-6


def test_gravity_gate():
    g = 9.81
    assert gravity_windows.passes_gate(np.array([0.0, 0.0, g + 0.1]), 0.1, g, 0.3, 1.7)
    assert not gravity_windows.passes_gate(np.array([0.0, 0.0, g + 0.5]), 0.1, g, 0.3, 1.7)
    assert not gravity_windows.passes_gate(np.zeros(3), 0.1, g, 0.3, 1.7)           # free fall
    assert not gravity_windows.passes_gate(np.array([0.0, 0.0, g]), 2.0, g, 0.3, 1.7)  # spinning


# ----------------------------------------------------------------------------- declination and the estimators

def test_with_declination_sets_the_declination_and_keeps_the_rest():
    b_ned = np.array([[18.6e-6, 1.4e-6, 46.1e-6]])
    for frame, b in (("ned", b_ned), ("enu", b_ned[:, [1, 0, 2]] * [1, 1, -1])):
        out = with_declination(b, frame, 12.0)
        n, e = (out[0, 0], out[0, 1]) if frame == "ned" else (out[0, 1], out[0, 0])
        assert math.degrees(math.atan2(e, n)) == pytest.approx(12.0, abs=1e-9)
        assert np.linalg.norm(out) == pytest.approx(np.linalg.norm(b), rel=1e-12)
        np.testing.assert_allclose(out[0, 2], b[0, 2])


def test_declination_config_rules():
    with pytest.raises(ConfigError, match="declination_deg"):
        EstimatorConfig(frame="eci", declination_deg=0.0)
    with pytest.raises(ConfigError, match="mag_model 'yaw'"):
        EstimatorConfig(frame="eci", mag_model="yaw")
    opts = run_options(build_parser().parse_args(["run", "x.mcap", "--declination", "0", "--no-gravity"]))
    assert (opts.declination_deg, opts.gravity, opts.noise_from_log) == (0.0, False, False)


@pytest.fixture(scope="module")
def lab_turn():
    return simulate("lab-turn", duration_s=20.0, seed=5)


def test_declination_zero_gives_a_magnetic_north_frame(lab_turn):
    cfg = EstimatorConfig(frame="ned", keyframe_dt_s=1.0, declination_deg=0.0)
    prob = build_problem(lab_turn, cfg)
    assert np.allclose(prob.b_ref_T[:, 1], 0.0) and np.all(prob.b_ref_T[:, 0] > 0)
    # the estimate's heading differs from the geographic (truth) one by the IGRF declination
    from fusion.field import declination_rad
    decl_deg = math.degrees(declination_rad(lab_turn.site, int(lab_turn.gyro_t_ns[0])))
    est = get_estimator("batch")(lab_turn, cfg)
    yaw_est = Rotation.from_quat(est.q_ref_body_wxyz[-1, [1, 2, 3, 0]]).as_euler("ZYX", degrees=True)[0]
    yaw_true = Rotation.from_quat(lab_turn.truth.q_ref_body_wxyz[-1, [1, 2, 3, 0]]).as_euler("ZYX", degrees=True)[0]
    diff = (yaw_est - yaw_true + decl_deg + 180.0) % 360.0 - 180.0
    assert abs(diff) < 1.0, f"heading {yaw_est:.2f} vs truth {yaw_true:.2f}, declination {decl_deg:.2f}"


@pytest.mark.parametrize("name", ["batch", "mekf"])
def test_gravity_used_on_the_ground_and_counted(lab_turn, name):
    on = get_estimator(name)(lab_turn, EstimatorConfig(frame="ned", keyframe_dt_s=1.0))
    c = on.diagnostics["counts"]
    assert c["gravity_used"] >= 15 and c["gravity_used"] + c["gravity_gated"] >= 19
    off = get_estimator(name)(lab_turn, EstimatorConfig(frame="ned", keyframe_dt_s=1.0, gravity=False))
    assert "gravity_used" not in off.diagnostics["counts"]


def test_gravity_never_used_in_orbit():
    meas = simulate("orbit", duration_s=60.0, seed=2)
    assert meas.accel_body_m_s2 is None
    fake = dataclasses.replace(meas, accel_body_m_s2=np.zeros((len(meas.gyro_t_ns), 3)))   # free fall
    est = get_estimator("mekf")(fake, EstimatorConfig(frame="eci"))
    assert "gravity_used" not in est.diagnostics["counts"]


def test_yaw_model_mekf_numba_matches_numpy(lab_turn):
    from fusion.estimators.mekf import MEKFConfig, run_mekf
    cfg = EstimatorConfig(frame="enu", keyframe_dt_s=1.0, mag_model="yaw")
    prob = build_problem(lab_turn, cfg)
    fast = run_mekf(prob, lab_turn, cfg, options=MEKFConfig())
    prob = build_problem(lab_turn, cfg)
    slow = run_mekf(prob, lab_turn, cfg, options=MEKFConfig(use_numba=False))
    np.testing.assert_allclose(fast.q_ref_body_wxyz, slow.q_ref_body_wxyz, atol=1e-9)
    np.testing.assert_allclose(fast.cov_att_rad2, slow.cov_att_rad2, rtol=1e-6, atol=1e-15)


def test_yaw_model_tracks_truth(lab_turn):
    from fusion.metrics import accuracy
    for name in ("batch", "mekf"):
        est = get_estimator(name)(lab_turn, EstimatorConfig(frame="ned", keyframe_dt_s=1.0, mag_model="yaw"))
        acc = accuracy(est, lab_turn)
        assert acc["attitude_rms_deg"] < 1.5, (name, acc)


def test_nan_gyro_rows_are_dropped_never_integrated(lab_turn):
    omega = lab_turn.omega_body_rad_s.copy()
    omega[100:110, 2] = np.nan
    meas = dataclasses.replace(lab_turn, omega_body_rad_s=omega)
    prob = build_problem(meas, EstimatorConfig(frame="ned"))
    assert prob.counts["gyro_nan_dropped"] == 10 and np.all(np.isfinite(prob.omega))
    assert any("NaN component" in w for w in prob.warnings)
    omega[:, 2] = np.nan
    with pytest.raises(EstimationError, match=r"axis z never measured.*gyro-z-fill"):
        build_problem(dataclasses.replace(lab_turn, omega_body_rad_s=omega), EstimatorConfig(frame="ned"))


def test_real_sensor_noise_on_a_static_log():
    meas = simulate("lab-static", duration_s=60.0, seed=3)
    rn = real_sensor_noise(meas, keyframe_dt_s=1.0)
    # the MPU6050 profile's white noise (0.005 deg/s/sqrt(Hz)) through its 5 Hz low-pass reads lower; within 2x
    assert 0.3 < rn.gyro_noise_density_rad_s_sqrt_hz / math.radians(0.005) < 1.5
    assert rn.rest_windows == rn.windows
    np.testing.assert_allclose(rn.gyro_bias_rest_rad_s, meas.truth.gyro_bias_body_rad_s.mean(axis=0), atol=2e-4)
