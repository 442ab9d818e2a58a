"""The run's configuration from the log itself (issue #16, items 1, 2, 5): noise identified in motion,
the local field on the ground, and a source printed for every model number. Each tolerance says why."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fusion.errors import ConfigError
from fusion.estimators import EstimatorConfig, config_from_profiles, noise_id
from fusion.estimators.setup import RunOptions, resolve
from fusion.sensors import get_gyro_profile, get_mag_profile
from fusion.simulate.scenarios import simulate

SEED = 5


def _moving_noise(rate_hz: float, nd: float, duration_s: float, rng, tau_lp_s: float = 0.0):
    """3-axis gyro: white noise of density nd, optionally through a unity-gain first-order low-pass,
    on a motion that is still for the first third and swings (1.5 Hz, 3 rad/s) after."""
    n = int(duration_s * rate_hz)
    t_ns = (np.arange(n) * (1e9 / rate_hz)).astype(np.int64)
    dt = 1.0 / rate_hz
    w = rng.normal(0.0, nd / math.sqrt(dt), size=(n, 3))
    if tau_lp_s > 0:
        a = math.exp(-dt / tau_lp_s)
        y = np.zeros_like(w)
        for k in range(1, n):
            y[k] = a * y[k - 1] + (1 - a) * w[k]
        w = y
    ts = t_ns * 1e-9
    swing = np.where(ts[:, None] > duration_s / 3, 3.0 * np.sin(2 * math.pi * 1.5 * ts)[:, None] * [1, 0.5, 0.2], 0.0)
    return t_ns, w + swing + [0.01, -0.02, 0.005]


@pytest.mark.parametrize("tau_lp_s", [0.0, 0.03])
def test_gyro_density_in_motion_with_and_without_a_low_pass(tau_lp_s):
    # 300 s at 200 Hz, two thirds of it swinging at 3 rad/s. The pooled quiet blocks (~100) give the
    # density to a few % (1/sqrt(100 blocks x 24 dof) ~ 2 %); the pool's cut at 2x the lower quartile is
    # corrected for (noise_id.quiet_consistency); the motion raises the quartile, so the correction can
    # over-shoot by up to its 5.6 %: tolerance 15 %. With a 30 ms low-pass
    # (the MPU6050's DLPF is ~45 ms) the per-sample std is 3.9x too low, the Hadamard density is not.
    rng = np.random.default_rng(SEED)
    nd = math.radians(0.007)                          # phone-grade, deg/s/sqrt(Hz)
    t_ns, w = _moving_noise(200.0, nd, 300.0, rng, tau_lp_s)
    est = noise_id.white_noise(t_ns, w, correlated=True)
    assert est is not None and abs(est.value / nd - 1.0) < 0.15, (est, nd)
    assert est.sigma < 0.05 * nd                       # its own sigma: the scatter over ~100 blocks
    if tau_lp_s:
        per_sample = noise_id.white_noise(t_ns, w, correlated=False).value * math.sqrt(1 / 200.0)
        assert per_sample < 0.5 * nd                   # what a per-sample std would have claimed


def test_a_slow_magnetometers_noise_is_read_with_the_gyros_turn_taken_out():
    # at 1 Hz the 8-sample window lasts 8 s and the tumble (a few deg/s) turns the body-frame field by tens of
    # degrees inside it; against the previous sample carried by the gyro only the noise is left (the unknown
    # bias turns it by < 0.1 deg a step: ~60 nT on 40 uT, in quadrature). Measured: 352 nT plain, 203.6 carried,
    # for the sensor's 201.7 (200 nT white and the 0.092 uT LSB's quantisation); 5 % bounds the estimator's own
    # scatter at 1,800 samples (the white-noise test's 1.5 % at 100,000) and the bias's quadrature share
    m = simulate("orbit", duration_s=1800.0, seed=2, gyro_profile="mems-nodlpf", mag_rate_hz=1.0, anonymous=True)
    mp = get_mag_profile("hmc5883l")
    true = math.sqrt(mp.noise_sigma_T**2 + mp.lsb_T**2 / 12.0)
    ok = np.all(np.isfinite(m.b_body_T), axis=1)
    carry = noise_id.carried_steps(m.gyro_t_ns, m.omega_body_rad_s, m.mag_t_ns[ok])
    carried = noise_id.white_noise(m.mag_t_ns[ok], m.b_body_T[ok], correlated=False, carry=carry).value
    plain = noise_id.white_noise(m.mag_t_ns[ok], m.b_body_T[ok], correlated=False).value
    assert carried == pytest.approx(true, rel=0.05)
    assert plain > 1.4 * true                       # the control: the turn read as noise
    row = next(r for r in resolve(m, RunOptions()).model if r.name == "mag_white_noise")
    assert row.value == pytest.approx(carried * 1e9, rel=1e-9)


def test_noise_estimates_are_unbiased_on_white_noise():
    # Pure white noise, long enough that the estimators' own scatter is ~0.3 % (a gyro: 3000 s at 100 Hz,
    # ~3700 blocks; a magnetometer: 2000 s at 10 Hz, its 8-sample windows): within 1.5 %. The quiet pool
    # alone (without its consistency factor) reads 5.6 % low for the gyro density and 4.4 % low for the
    # magnetometer (measured; a Basilisk log's gyro came out at 0.0094 for 0.0100 deg/s/sqrt(Hz)).
    rng = np.random.default_rng(SEED)
    nd = math.radians(0.01)
    n = 300_000
    t_ns = (np.arange(n) * 1e7).astype(np.int64)
    w = rng.normal(0.0, nd / math.sqrt(0.01), size=(n, 3)) + [0.003, -0.002, 0.001]
    g = noise_id.white_noise(t_ns, w, correlated=True)
    assert abs(g.value / nd - 1.0) < 0.015, (g, nd)
    m = 20_000
    b = rng.normal(0.0, 120e-9, size=(m, 3)) + [20e-6, -5e-6, 40e-6]
    mag = noise_id.white_noise((np.arange(m) * 1e8).astype(np.int64), b, correlated=False)
    assert abs(mag.value / 120e-9 - 1.0) < 0.015, mag
    # the factors themselves: below one (the pool's truncated mean), deterministic (a fixed draw)
    assert 0.85 < noise_id.quiet_consistency("hadamard") < 0.93
    assert 0.88 < noise_id.quiet_consistency("windows", 8) < 0.95
    assert noise_id.quiet_consistency("windows", 8) == noise_id.quiet_consistency.__wrapped__("windows", 8)


def test_magnetometer_white_noise_and_model_error():
    # 200 nT white noise: the quiet windows' first differences give it within 5 % (thousands of samples);
    # a disturbance that moves |B| by a 2 uT sinusoid is a model error whose robust spread (MAD x 1.4826)
    # is 1.4826 sin(pi/4) x 2 uT = 2.10 uT: found within 10 % (the white noise removed from it is 10x smaller)
    rng = np.random.default_rng(SEED)
    n = 20000
    t_ns = (np.arange(n) * 2e7).astype(np.int64)                # 50 Hz
    ph = np.arange(n) * 0.02 * 0.3                                # a smooth turn at 0.3 rad/s
    direction = np.stack([np.cos(ph), np.sin(ph), 0.5 * np.sin(0.3 * ph)], axis=1)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    b_ref = np.tile([20e-6, 0.0, 40e-6], (n, 1))
    clean = direction * np.linalg.norm(b_ref, axis=1, keepdims=True)
    b = clean + rng.normal(0.0, 200e-9, size=(n, 3))
    w = noise_id.white_noise(t_ns, b, correlated=False)
    assert abs(w.value / 200e-9 - 1.0) < 0.05
    assert noise_id.field_model_error_T(b, b_ref, w.value) == 0.0
    dist = 2e-6 * np.sin(np.arange(n) * 2 * math.pi / 3000.0)
    b2 = b + direction * dist[:, None]
    err = noise_id.field_model_error_T(b2, b_ref, w.value)
    assert abs(err / (1.4826 * math.sin(math.pi / 4) * 2e-6) - 1.0) < 0.1


def test_a_named_profile_keeps_its_numbers():
    # the thesis's own simulated logs: the configuration is exactly the profiles' (no regression)
    meas = simulate("orbit", duration_s=120.0, seed=SEED)
    st = resolve(meas, RunOptions())
    rate = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
    ref = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), rate, frame="eci")
    assert st.config == ref
    assert st.profiles == ("mpu6050", "hmc5883l")
    assert {m.source for m in st.model} >= {"profile mpu6050", "profile hmc5883l"}


def test_a_log_that_names_no_sensor_gets_its_numbers_from_the_data():
    # the same orbit without a sensor_profile: no low-pass delay (half a sample only, the midpoint hold),
    # a wide bias prior, the MPU6050's density from the data (0.005 deg/s/sqrt(Hz): within 20 %, the
    # Hadamard pool's truncation and the DLPF's residual correlation at tau = 0.25 s), the HMC5883L's
    # ~200 nT per-sample noise (within 10 %), IGRF in orbit, and each number's source named
    meas = dataclasses.replace(simulate("orbit", duration_s=600.0, seed=SEED), sensor_profile={})
    st = resolve(meas, RunOptions())
    c = st.config
    assert c.gyro_delay_s == pytest.approx(0.5 / 100.0)
    assert c.gyro_bias_prior_sigma_rad_s == pytest.approx(math.radians(3.0))
    assert abs(math.degrees(c.gyro_noise_density_rad_s_sqrt_hz) / 0.005 - 1.0) < 0.2
    hmc = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), 100.0).mag_sigma_T
    assert abs(c.mag_sigma_T / hmc - 1.0) < 0.1
    assert c.ref_field_T is None
    rows = {m.name: m for m in st.model}
    assert rows["gyro_noise_density"].source.startswith("estimated from this log")
    assert rows["gyro_delay"].source.startswith("default")
    assert any("names no sensor profile" in w for w in st.warnings)


def test_the_local_field_on_the_ground():
    # lab-static with an accelerometer, no sensor named: the field is measured in the log. The simulator's
    # field IS IGRF's, so the estimated magnitude must agree with IGRF's to 1 % (HMC5883L scale) and the dip
    # measured against gravity to 0.5 deg (accelerometer tilt noise over thousands of samples), and the
    # declination is IGRF's (horizontal direction of the constant field against the model's, 0.1 deg)
    meas = dataclasses.replace(simulate("lab-static", duration_s=300.0, seed=SEED), sensor_profile={})
    st = resolve(meas, RunOptions(frame="ned"))
    from fusion import field
    igrf = field.reference_field_T(meas, "ned", meas.mag_t_ns[:1])[0]
    b = np.asarray(st.config.ref_field_T)
    assert abs(np.linalg.norm(b) / np.linalg.norm(igrf) - 1.0) < 0.01
    dip = lambda v: math.degrees(math.atan2(v[2], math.hypot(v[0], v[1])))  # noqa: E731
    assert abs(dip(b) - dip(igrf)) < 0.5
    assert abs(math.degrees(math.atan2(b[1], b[0]) - math.atan2(igrf[1], igrf[0]))) < 0.1
    rows = {m.name: m for m in st.model}
    assert rows["field_dip"].source.startswith("estimated from this log against gravity")
    # IGRF asked for explicitly, or a named profile: no local field
    assert resolve(meas, RunOptions(frame="ned", field_model="igrf")).config.ref_field_T is None
    with pytest.raises(ConfigError, match="field_model 'local'.*got frame 'eci'"):
        resolve(dataclasses.replace(simulate("orbit", duration_s=30.0, seed=SEED), sensor_profile={}),
                RunOptions(field_model="local"))


def test_the_heading_reference_uncertainty_is_in_the_covariance():
    # a building's field (the handheld sim, up to 15 uT off IGRF) turns the local magnetic north by an
    # amount no sensor here can measure: the estimate's heading is off by a constant of a few degrees.
    # The setup puts |dB| / sqrt(2) / B_h into the covariance about the vertical, so the smoothed NEES
    # stays near its chi-square range (mean < 16, the 99.9 % point of 3 dof) where without it it was ~40;
    # with a declination given, the frame is the user's and nothing is added
    from fusion.estimators import get_estimator
    from fusion.metrics import accuracy
    meas = simulate("handheld", duration_s=60.0, seed=3, anonymous=True)
    st = resolve(meas, RunOptions(frame="enu"))
    rows = {m.name: m for m in st.model}
    assert st.config.heading_reference_sigma_rad > math.radians(0.5)
    assert rows["heading_reference_sigma"].source.startswith("estimated from this log")
    from fusion.estimators.base import with_heading_reference_sigma
    est = with_heading_reference_sigma(get_estimator("batch")(meas, st.config), st.config)
    assert accuracy(est, meas)["nees_mean"] < 16.0
    assert resolve(meas, RunOptions(frame="enu", declination_deg=0.0)).config.heading_reference_sigma_rad == 0.0


def test_a_dip_far_from_igrf_is_a_mount_error_not_a_building():
    # magnetometer axes rotated 80 deg from the accelerometer's (a mis-mounted external magnetometer): the
    # dip measured against gravity is tens of degrees from IGRF's, which no building does (BROAD +1.3,
    # a phone indoors -3 deg). The local field keeps IGRF's dip and the run warns, naming the mount.
    from scipy.spatial.transform import Rotation
    meas = dataclasses.replace(simulate("lab-static", duration_s=120.0, seed=SEED), sensor_profile={})
    rot = Rotation.from_rotvec([math.radians(80.0), 0.0, 0.0])
    meas = dataclasses.replace(meas, b_body_T=rot.apply(meas.b_body_T))
    st = resolve(meas, RunOptions(frame="ned"))
    rows = {m.name: m for m in st.model}
    assert "not adopted" in rows["field_dip"].source
    assert any("magnetometer axes not aligned" in w for w in st.warnings)
    from fusion import field
    igrf = field.reference_field_T(meas, "ned", meas.mag_t_ns[:1])[0]
    b = np.asarray(st.config.ref_field_T)
    dip = lambda v: math.degrees(math.atan2(v[2], math.hypot(v[0], v[1])))  # noqa: E731
    assert abs(dip(b) - dip(igrf)) < 0.01


def _rotating_imu(sigma_v_m_s: float, seed: int, duration_s: float = 200.0, rate_hz: float = 200.0):
    """A sensor turning at 0.5 rad/s (never at rest) under gravity, plus a horizontal linear acceleration
    whose velocity takes independent N(0, sigma_v^2) values per axis every 0.5 s and is linear between:
    the half-window model of noise_id.gravity_direction_sigma, exactly."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz)
    t_ns = np.arange(n, dtype=np.int64) * int(1e9 / rate_hz)
    t_s = t_ns * 1e-9
    omega = np.array([0.2, -0.3, 0.35])                        # |omega| 0.5 rad/s: above VQF's rest rate
    R_enu_body = Rotation.from_rotvec(t_s[:, None] * omega)    # constant body rate: R(t) = Exp(t omega)
    knots_v = np.zeros((int(duration_s / 0.5) + 2, 3))
    knots_v[:, :2] = rng.normal(0.0, sigma_v_m_s, (len(knots_v), 2))
    a_enu = np.diff(knots_v, axis=0)[(t_s // 0.5).astype(int)] / 0.5     # dv/dt of the piecewise-linear v
    g = 9.8
    f_enu = a_enu + np.array([0.0, 0.0, g])                    # specific force: reads +g up at rest
    accel = R_enu_body.inv().apply(f_enu) + rng.normal(0.0, 0.01, (n, 3))   # 0.01 m/s^2 white noise
    return t_ns, np.tile(omega, (n, 1)), accel, g


def test_gravity_direction_sigma_from_half_windows():
    # the window mean's tilt error is (v_end - v_start)_perp / (T g): sqrt(2) sigma_v / (T g) per axis
    sigma_v = 0.05
    t_ns, w, a, g = _rotating_imu(sigma_v, seed=3)
    est = noise_id.gravity_direction_sigma(t_ns, w, a, 1.0, g, 1.7, 0.5, math.radians(2.0))
    expected = math.sqrt(2.0) * sigma_v / g
    assert est is not None and est.windows >= 190
    # 199 windows: the estimate's own sigma is ~3.5 %; 15 % is > 4 of them
    assert abs(est.value / expected - 1.0) < 0.15, (math.degrees(est.value), math.degrees(expected))
    assert abs(est.sigma / est.value - 1.0 / (2.0 * math.sqrt(est.windows))) < 1e-12
    # no linear acceleration: only the white noise is left, 0.01 m/s^2 over 100-sample halves (~0.008 deg)
    t_ns, w, a, g = _rotating_imu(0.0, seed=4)
    quiet = noise_id.gravity_direction_sigma(t_ns, w, a, 1.0, g, 1.7, 0.5, math.radians(2.0))
    assert math.degrees(quiet.value) < 0.02
    # a still sensor: every window at rest, nothing to estimate
    still = noise_id.gravity_direction_sigma(t_ns, np.zeros_like(w), np.tile([0.0, 0.0, g], (len(t_ns), 1)), 1.0,
                                             g, 1.7, 0.5, math.radians(2.0))
    assert still is None


def test_the_gravity_sigma_row_of_an_unknown_sensor():
    # the handheld walk (bmi160, no profile named): the row names its source and the config carries it
    meas = dataclasses.replace(simulate("handheld", duration_s=40.0, seed=SEED), sensor_profile={})
    st = resolve(meas, RunOptions(frame="enu"))
    rows = {m.name: m for m in st.model}
    assert "estimated from this log" in rows["gravity_sigma"].source
    assert st.config.gravity_sigma_rad == pytest.approx(math.radians(rows["gravity_sigma"].value))
    assert st.config.gravity_sigma_rad >= EstimatorConfig().gravity_sigma_rad      # a walk's: above the default
    # the same log with its profile named keeps the default, said to be one
    named = resolve(simulate("handheld", duration_s=40.0, seed=SEED), RunOptions(frame="enu"))
    assert {m.name: m for m in named.model}["gravity_sigma"].source.startswith("default")



def test_a_quiet_logs_gravity_sigma_tightens_to_the_accelerometers_floor():
    # a hand rotation about the sensor itself (tests/test_fast_rotation.py: no linear acceleration, a 0.05 m/s^2
    # accelerometer bias) at a 60 deg/s peak: the attitude-free estimate reads 0.06 deg; times its low reading
    # (1.65) it is still below an accelerometer's residual bias over g, 0.05 / 9.81 = 0.29 deg, which it gets:
    # tighter than the gate-derived 1.75 deg default, never tighter than what the accelerometer itself allows
    from fusion.estimators import problem
    from fusion.estimators.setup import GRAVITY_SIGMA_LOW_READING
    from tests.test_fast_rotation import fast_rotation_log
    meas = fast_rotation_log(peak_deg_s=60.0, duration_s=40.0)
    st = resolve(meas, RunOptions(frame="ned"))
    row = {m.name: m for m in st.model}["gravity_sigma"]
    assert row.source.startswith("estimated from this log") and f"x {GRAVITY_SIGMA_LOW_READING:g}" in row.source
    floor = 0.05 / problem.local_gravity_m_s2(meas)
    assert st.config.gravity_sigma_rad == pytest.approx(floor, rel=1e-9)
    assert st.config.gravity_sigma_rad < EstimatorConfig().gravity_sigma_rad
