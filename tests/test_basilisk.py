"""Logs from ANOTHER simulator (Basilisk, ``benchmarks/basilisk_log.py``): the truth conventions checked
physically on a short log read back through our reader, so that a frame, sign or order error in the
conversion (sigma_BN, [BN] vs [NB], J2000 vs true-of-date, body vs reference rate) cannot pass.

Skipped with a reason when bsk (``pip install -e '.[basilisk]'``) or its support files in
``../shared/data/basilisk`` are absent. One 600 s Basilisk run (~1 s) shared by the module.
"""
from __future__ import annotations

import importlib.util
import math
import os
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion import field
from fusion.frames import quat_wxyz_to_rotation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SUPPORT = os.path.join(ROOT, "..", "shared", "data", "basilisk")

if importlib.util.find_spec("Basilisk") is None:
    pytest.skip("bsk (Basilisk) is not installed: pip install -e '.[basilisk]' (make basilisk-logs)",
                allow_module_level=True)
if not all(os.path.isfile(os.path.join(SUPPORT, f)) for f in ("WMM2025.COF", "GGM03S-J2-only.txt")):
    pytest.skip(f"Basilisk support files (WMM2025.COF, GGM03S-J2-only.txt) absent from {SUPPORT}",
                allow_module_level=True)


def _script():
    spec = importlib.util.spec_from_file_location("basilisk_log", os.path.join(ROOT, "benchmarks", "basilisk_log.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules["basilisk_log"] = mod            # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


BL = _script()
DURATION_S = 600.0
SEED = 5


@pytest.fixture(scope="module")
def bsk_log(tmp_path_factory):
    from logs.reader import read_log
    out = tmp_path_factory.mktemp("basilisk")
    run = BL.simulate_basilisk(DURATION_S, SEED, support_dir=SUPPORT)
    path = out / "bsk.mcap"
    BL.write_basilisk_log(path, run, out / "bsk.noise.yaml")
    return run, read_log(path), path


def test_log_names_no_sensor_and_says_which_simulator_and_field_model(bsk_log):
    from fusion.noise_file import read_noise_file
    from logs.info import log_info
    run, meas, path = bsk_log
    assert meas.sensor_profile == {}                # the estimator must not be told the sensor
    md = log_info(path)["metadata"]
    assert "sensor_profile" not in md
    assert md["simulator"]["name"] == "Basilisk"
    assert md["simulator"]["magnetic_field_model"].startswith("WMM2025")
    assert meas.truth.frame == "eci"
    nm = read_noise_file(path.with_name("bsk.noise.yaml"))
    assert nm.gyro_noise_density_rad_s_sqrt_hz == BL.GYRO_NOISE_DENSITY_RAD_S_SQRT_HZ
    assert nm.mag_noise_sigma_T == BL.MAG_NOISE_SIGMA_T


def test_basilisk_inertial_frame_is_our_eci(bsk_log):
    # [PN] from planetEphemeris (lst0 + rate t) against our Rz(GMST)^T at every magnetometer tick: the
    # two differ only by float rounding of angles ~1e6 deg in GMST's seconds formula (~1e-11 rad); a J2000
    # frame would differ by the 0.37 deg of precession (6e-3).
    run, _, _ = bsk_log
    assert run.diagnostics["frame_deviation_max"] < 1e-9


def test_gyro_minus_truth_is_white_noise_about_the_truth_bias(bsk_log):
    # At the gyro samples on truth ticks: gyro - /truth/angular_velocity - /truth/gyro_bias is the white
    # noise alone, per-sample std N sqrt(f); its std is estimated from ~6000 samples per axis to ~1 %,
    # so 8 % is a wide margin; the mean to sigma / sqrt(n) (5 of those).
    _, meas, _ = bsk_log
    tr = meas.truth
    idx = np.searchsorted(meas.gyro_t_ns, tr.rate_t_ns)
    ok = (idx < len(meas.gyro_t_ns)) & (meas.gyro_t_ns[np.minimum(idx, len(meas.gyro_t_ns) - 1)] == tr.rate_t_ns)
    n = meas.omega_body_rad_s[idx[ok]] - tr.omega_body_rad_s[ok] - tr.gyro_bias_body_rad_s[ok]
    rate_hz = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
    sigma = BL.GYRO_NOISE_DENSITY_RAD_S_SQRT_HZ * math.sqrt(rate_hz)
    assert ok.sum() > 0.99 * DURATION_S * 10
    np.testing.assert_allclose(n.std(axis=0), sigma, rtol=0.08)
    assert np.all(np.abs(n.mean(axis=0)) < 5 * sigma / math.sqrt(ok.sum()))
    # the bias is the sensor's turn-on bias plus a walk that stays small over 10 min (K sqrt(T) ~ 1e-4 rad/s)
    walk = tr.gyro_bias_body_rad_s - BL.GYRO_TURN_ON_BIAS_RAD_S
    assert np.abs(walk).max() < 5 * BL.GYRO_RANDOM_WALK_RAD_S2_SQRT_HZ * math.sqrt(DURATION_S)
    # and it IS a walk of that density: increments over 1 s have variance K^2 x 1 s (1800 of them over the
    # three axes: the variance to ~3.3 %, so 15 % is > 4 sigma). bsk's default A = 0 made it white noise of
    # 4e-7 rad/s a sample, whose 1 s increments are 50x smaller in variance: this failed then
    lag = int(round(1.0e9 / float(np.median(np.diff(tr.bias_t_ns)))))
    inc = walk[lag::lag] - walk[:-lag:lag]
    np.testing.assert_allclose(np.mean(inc ** 2) / 1.0, BL.GYRO_RANDOM_WALK_RAD_S2_SQRT_HZ ** 2, rtol=0.15)


def test_gyro_integrated_over_each_truth_interval_gives_the_truth_rotation(bsk_log):
    # Between truth ticks 0.1 s apart, the body-frame gyro (bias removed) composed to the right of
    # R_ref_body(t_k) must give R_ref_body(t_k+1). Basilisk samples the rate instantaneously, so the
    # trapezoid rule over the 10 steps is exact up to the white noise: per axis sqrt(9.5) dt sigma_d =
    # N sqrt(0.095 s) ~ 5.4e-5 rad. A rate in the reference frame (left composition) or a sign error
    # leaves ~|omega| 0.1 s ~ 5e-3 rad; a wrong truth bias sign 2 |b| 0.1 s ~ 2.4e-4 rad.
    _, meas, _ = bsk_log
    tr = meas.truth
    t_g = meas.gyro_t_ns
    bias_g = np.stack([np.interp(t_g, tr.bias_t_ns, tr.gyro_bias_body_rad_s[:, i]) for i in range(3)], axis=-1)
    w = meas.omega_body_rad_s - bias_g
    rot_truth = quat_wxyz_to_rotation(tr.q_ref_body_wxyz)
    errs = []
    for k in range(1, len(tr.attitude_t_ns) - 1):
        a, b = np.searchsorted(t_g, tr.attitude_t_ns[k]), np.searchsorted(t_g, tr.attitude_t_ns[k + 1])
        assert t_g[a] == tr.attitude_t_ns[k] and t_g[b] == tr.attitude_t_ns[k + 1]
        dt_s = np.diff(t_g[a:b + 1]) * 1e-9
        steps = Rotation.from_rotvec(0.5 * (w[a:b] + w[a + 1:b + 1]) * dt_s[:, None])
        integrated = Rotation.identity()
        for s in steps:
            integrated = integrated * s
        errs.append(((rot_truth[k].inv() * rot_truth[k + 1]).inv() * integrated).as_rotvec())
    errs = np.array(errs)
    expected = BL.GYRO_NOISE_DENSITY_RAD_S_SQRT_HZ * math.sqrt(9.5 * 0.01)
    rms = np.sqrt(np.mean(errs**2, axis=0))
    np.testing.assert_allclose(rms, expected, rtol=0.10)   # ~6000 intervals: the RMS to ~1 %
    assert np.all(np.abs(errs.mean(axis=0)) < 5 * expected / math.sqrt(len(errs)))


def test_magnetometer_rotated_by_truth_matches_the_reference_field_within_its_noise(bsk_log):
    # b_body = R_ref_body^T b_ref + noise (120 nT per axis): the residual's std to ~1 % over 6000
    # samples (8 % margin), its mean within 5 sigma / sqrt(n). Writing [BN] where [NB] belongs leaves
    # tens of microtesla.
    _, meas, _ = bsk_log
    tr = meas.truth
    assert np.array_equal(meas.mag_t_ns, tr.attitude_t_ns) and np.array_equal(meas.mag_t_ns, tr.field_t_ns)
    b_pred = quat_wxyz_to_rotation(tr.q_ref_body_wxyz).inv().apply(tr.b_ref_T)
    res = meas.b_body_T - b_pred
    np.testing.assert_allclose(res.std(axis=0), BL.MAG_NOISE_SIGMA_T, rtol=0.08)
    assert np.all(np.abs(res.mean(axis=0)) < 5 * BL.MAG_NOISE_SIGMA_T / math.sqrt(len(res)))


def test_our_igrf_at_the_recorded_position_is_basilisk_wmm_within_model_differences(bsk_log):
    # The estimator's own reference (IGRF-14 at the /gnss track, interpolated in ECEF, rotated into eci)
    # against the WMM2025 field Basilisk's magnetometer sensed (its N frame). Both models are fits to the
    # same 2025 data and differ by tens of nT at most in LEO (measured: 16 nT max, 0.011 deg, over a
    # 45 min log). A frame error makes far more: J2000 instead of true-of-date tilts the 30-50 uT field
    # by 0.37 deg (190-320 nT); a position in the wrong frame is kilometres off. Bounds: 60 nT, 0.05 deg.
    _, meas, _ = bsk_log
    tr = meas.truth
    b_igrf = field.reference_field_T(meas, "eci", tr.field_t_ns)
    diff_nT = np.linalg.norm(b_igrf - tr.b_ref_T, axis=1) * 1e9
    cosang = np.sum(b_igrf * tr.b_ref_T, axis=1) / np.linalg.norm(b_igrf, axis=1) / np.linalg.norm(tr.b_ref_T, axis=1)
    angle_deg = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
    assert diff_nT.max() < 60.0
    assert angle_deg.max() < 0.05
    assert diff_nT.mean() > 1.0          # and it is another model, not our IGRF recomputed
