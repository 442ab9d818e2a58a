"""The simulator: sensor statistics, rigid-body conservation laws, scenario geometry, determinism."""
import dataclasses
import math
import time

import numpy as np
import pytest
from scipy import signal
from scipy.spatial.transform import Rotation

from fusion import field, frames
from fusion.errors import ConfigError, FusionError
from fusion.sensors import GYRO_PROFILES, MAG_PROFILES, get_gyro_profile, get_mag_profile
from fusion.simulate import DEFAULT_START_T_NS, SCENARIOS, scenario_metadata, simulate
from fusion.constants import normal_gravity_m_s2
from fusion.simulate import dynamics as dyn
from fusion.simulate import scenarios as scn
from fusion.sensors import HMC5883L, MPU6050
from fusion.types import Measurements, Site
from fusion.units import DEG2RAD, RAD_S_PER_DEG_H

# A white-noise-only MPU6050: the datasheet noise density and the thesis bias, but no low-pass, no
# quantisation, no bias random walk and no run-to-run spread, so (gyro - truth) is bias + white noise.
WHITE_GYRO = dataclasses.replace(MPU6050, name="mpu6050-white", lowpass_hz=None, quantize=False,
                                 bias_rw_rad_s2_sqrt_hz=0.0, turn_on_bias_sigma_rad_s=0.0)


def q_to_rot(q_wxyz):
    return frames.quat_wxyz_to_rotation(q_wxyz)


def rotate_into_body(q_ref_body_wxyz, v_ref):
    return q_to_rot(q_ref_body_wxyz).inv().apply(v_ref)


@pytest.fixture(scope="module")
def orbit_sim() -> Measurements:
    """Ten minutes of the default orbit scenario (MPU6050 + HMC5883L)."""
    return simulate("orbit", duration_s=600.0, seed=1)


@pytest.fixture(scope="module")
def white_gyro_sim() -> Measurements:
    """Two minutes of tumbling with the white-noise gyro and truth at every gyro sample."""
    return simulate("orbit", duration_s=120.0, seed=2, gyro_profile=WHITE_GYRO, truth_rate_hz=100.0)


# ----------------------------------------------------------------------------- gyro

def test_gyro_minus_truth_has_configured_bias_and_noise(white_gyro_sim):
    m = white_gyro_sim
    assert np.array_equal(m.truth.rate_t_ns, m.gyro_t_ns)
    err = m.omega_body_rad_s - m.truth.omega_body_rad_s
    n = len(err)
    sigma = WHITE_GYRO.noise_density_rad_s_sqrt_hz * math.sqrt(100.0)     # 0.05 deg/s per sample
    # mean of N white samples: std sigma / sqrt(N) -> 4 sigma bound (fails 6e-5 of the time per axis)
    np.testing.assert_allclose(err.mean(axis=0), WHITE_GYRO.turn_on_bias_body_rad_s, rtol=0,
                               atol=4 * sigma / math.sqrt(n))
    # sample std of N Gaussian samples has relative std 1/sqrt(2N) = 0.65 % here: 3 % is ~4.6 of those
    np.testing.assert_allclose(err.std(axis=0), sigma, rtol=0.03)
    # the truth bias is the configured constant (no spread, no random walk in this profile)
    np.testing.assert_array_equal(m.truth.gyro_bias_body_rad_s,
                                  np.broadcast_to(WHITE_GYRO.turn_on_bias_body_rad_s, (n, 3)))


def test_gyro_bias_random_walk_statistics():
    prof = dataclasses.replace(WHITE_GYRO, name="rw", bias_rw_rad_s2_sqrt_hz=2e-5,
                               turn_on_bias_sigma_rad_s=5 * RAD_S_PER_DEG_H)
    m = simulate("lab-static", duration_s=300.0, seed=3, gyro_profile=prof, truth_rate_hz=100.0)
    bias = m.truth.gyro_bias_body_rad_s
    steps = np.diff(bias, axis=0)
    # increments are N(0, rw^2 dt): std within 3 % (N = 30000 per axis -> 0.4 % sampling std)
    np.testing.assert_allclose(steps.std(axis=0), 2e-5 * math.sqrt(0.01), rtol=0.03)
    # turn-on bias drawn around the thesis mean: 5 sigma of the 5 deg/h spread
    assert np.all(np.abs(bias[0] - MPU6050.turn_on_bias_body_rad_s) < 5 * 5 * RAD_S_PER_DEG_H)
    # gyro - truth rate - truth bias is the white noise alone: zero mean (4 sigma / sqrt(N)), datasheet std
    resid = m.omega_body_rad_s - m.truth.omega_body_rad_s - bias
    sigma = prof.white_noise_sigma_rad_s(100.0)
    assert np.all(np.abs(resid.mean(axis=0)) < 4 * sigma / math.sqrt(len(resid)))
    np.testing.assert_allclose(resid.std(axis=0), sigma, rtol=0.03)


def test_mpu6050_lowpass_noise_bandwidth_and_delay():
    prof = dataclasses.replace(MPU6050, name="lp", quantize=False, bias_rw_rad_s2_sqrt_hz=0.0)
    m = simulate("lab-static", duration_s=600.0, seed=4, gyro_profile=prof, truth_rate_hz=100.0)
    # white noise through the Butterworth: std = sigma_in * sqrt(sum h_k^2) (the impulse response's energy)
    b, a = signal.butter(2, 5.0, fs=100.0)
    h = signal.lfilter(b, a, np.r_[1.0, np.zeros(2000)])
    expected = prof.white_noise_sigma_rad_s(100.0) * math.sqrt(np.sum(h**2))
    resid = m.omega_body_rad_s - m.truth.gyro_bias_body_rad_s
    # filtered noise is correlated over ~10 samples: effective N ~ 6000, std error ~1 %; 5 % bound
    np.testing.assert_allclose(resid.std(axis=0), expected, rtol=0.05)
    # the 2nd-order Butterworth at 5 Hz delays by sqrt(2) / (2 pi 5 Hz) = 45 ms at DC (bilinear: ~44.6)
    assert m.notes["gyro_lowpass_delay_s"] == pytest.approx(math.sqrt(2) / (2 * math.pi * 5.0), rel=0.02)

    # on the turn, a noise-free filtered gyro matches the truth delayed by that lag far better than undelayed
    quiet = dataclasses.replace(prof, noise_density_rad_s_sqrt_hz=0.0, turn_on_bias_body_rad_s=np.zeros(3),
                                turn_on_bias_sigma_rad_s=0.0)
    t = simulate("lab-turn", seed=4, gyro_profile=quiet, truth_rate_hz=100.0)
    t_s = (t.gyro_t_ns - t.gyro_t_ns[0]) * 1e-9
    wz, tz = t.omega_body_rad_s[:, 2], t.truth.omega_body_rad_s[:, 2]
    tz_delayed = np.interp(t_s - t.notes["gyro_lowpass_delay_s"], t_s, tz)
    err_raw = np.abs(wz - tz).max()                      # ~0.7 deg/s: 45 ms x 15 deg/s^2
    err_delayed = np.abs(wz - tz_delayed).max()          # what is left: the filter's 2nd-order distortion
    assert err_delayed < 0.05 * err_raw, (err_delayed, err_raw)


def test_gyro_quantisation_and_saturation_counted():
    prof = dataclasses.replace(MPU6050, name="8bit", bits=8)          # +-127 counts = +-0.97 deg/s
    m = simulate("lab-turn", seed=5, gyro_profile=prof)               # peak 24 deg/s about z
    assert m.notes["gyro_saturated"] > 0
    counts = m.omega_body_rad_s / prof.lsb_rad_s
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-9)    # whole counts (float round-off)
    assert counts.max() == pytest.approx(127) and counts.min() >= -128
    assert simulate("lab-turn", seed=5).notes["gyro_saturated"] == 0  # 24 deg/s << 250 deg/s


# ----------------------------------------------------------------------------- magnetometer

def test_magnetometer_is_reference_field_in_body_plus_noise(orbit_sim):
    m = orbit_sim
    assert np.array_equal(m.truth.field_t_ns, m.mag_t_ns) and np.array_equal(m.truth.attitude_t_ns, m.mag_t_ns)
    resid = m.b_body_T - rotate_into_body(m.truth.q_ref_body_wxyz, m.truth.b_ref_T)
    # noise 200 nT plus rounding to 91.7 nT counts: uniform rounding error adds lsb^2 / 12 in variance
    sigma = math.sqrt(HMC5883L.noise_sigma_T**2 + HMC5883L.lsb_T**2 / 12.0)
    n = len(resid)
    assert np.all(np.abs(resid.mean(axis=0)) < 4 * sigma / math.sqrt(n))
    # N = 6001: sampling std of the std 0.9 %; 4 % allows for the rounding not being exactly uniform
    np.testing.assert_allclose(resid.std(axis=0), sigma, rtol=0.04)
    # the truth field is the IGRF along the sgp4 orbit (same functions the estimators use)
    r_eci_m, _ = field.orbit_eci(m.orbit, m.mag_t_ns[::100])
    np.testing.assert_allclose(m.truth.b_ref_T[::100], field.field_eci_T(m.mag_t_ns[::100], r_eci_m),
                               rtol=0, atol=1e-15)                     # 1e-6 nT: identical computation


def test_magnetometer_hard_and_soft_iron():
    soft = np.array([[1.05, 0.02, 0.0], [0.02, 0.97, -0.01], [0.0, -0.01, 1.01]])
    prof = dataclasses.replace(get_mag_profile("ideal"), name="iron", hard_iron_T=[3e-6, -2e-6, 1e-6],
                               soft_iron=soft)
    m = simulate("lab-turn", seed=6, mag_profile=prof)
    b_body = rotate_into_body(m.truth.q_ref_body_wxyz, m.truth.b_ref_T)
    # noise-free: exact up to float round-off on ~5e-5 T values
    np.testing.assert_allclose(m.b_body_T, b_body @ soft.T + prof.hard_iron_T, rtol=0, atol=1e-18)


# ----------------------------------------------------------------------------- dynamics

def test_torque_free_body_conserves_momentum_and_energy():
    m = simulate("orbit", duration_s=600.0, seed=7, gravity_gradient=False, mag_rate_hz=1.0,
                 gyro_rate_hz=10.0, gyro_profile="ideal")
    q, w = m.truth.q_ref_body_wxyz, m.truth.omega_body_rad_s
    assert np.rad2deg(np.linalg.norm(w[0])) == pytest.approx(4.0, abs=1.0)   # 3-5 deg/s tumble
    h = scn.CUBESAT_3U.angular_momentum_ref(q, w)
    e = scn.CUBESAT_3U.kinetic_energy_J(w)
    # DOP853 at rtol 1e-12 over ~200 steps: drift ~1e-11 relative; 1e-9 is the physical bar
    assert np.abs(h - h[0]).max() / np.linalg.norm(h[0]) < 1e-9
    assert np.abs(e - e[0]).max() / e[0] < 1e-9
    # and the body really tumbles (momentum is not trivially conserved by a rate-free body)
    assert np.abs(w - w[0]).max() > 0.1 * np.linalg.norm(w[0])


def test_truth_rate_is_the_derivative_of_truth_attitude(white_gyro_sim):
    m = white_gyro_sim
    R = q_to_rot(m.truth.q_ref_body_wxyz)
    dt = 0.01
    omega_fd = (R[:-1].inv() * R[1:]).as_rotvec() / dt            # body-frame rate over each step
    omega_mid = 0.5 * (m.truth.omega_body_rad_s[:-1] + m.truth.omega_body_rad_s[1:])
    # midpoint rule error ~ dt^2 |d2omega/dt2| / 12 + coning ~ 1e-9 rad/s at 4 deg/s; 1e-7 bound
    assert np.abs(omega_fd - omega_mid).max() < 1e-7


def test_gravity_gradient_torque_restores_minimum_axis_to_radial():
    body = dyn.RigidBody(np.diag([1.0, 1.0, 0.1]))
    r = np.array([7.0e6, 0.0, 0.0])
    torque = dyn.GravityGradientTorque(body, lambda t_s: r)
    theta = 0.1
    # body z (minimum inertia) tilted by theta from the radial direction (ref x) about ref y
    R_ref_body = Rotation.from_rotvec([0.0, math.pi / 2 - theta, 0.0]).as_matrix()
    tau = torque(0.0, R_ref_body, np.zeros(3))
    expected = 3 * dyn.MU_EARTH_M3_S2 / np.linalg.norm(r) ** 3 * 0.9 * math.sin(theta) * math.cos(theta)
    # the torque turns body z back toward r (+y in body); closed form 3 mu/r^3 (Iy-Iz) sin cos
    np.testing.assert_allclose(tau, [0.0, expected, 0.0], rtol=1e-12, atol=1e-12 * expected)


def test_gravity_gradient_changes_the_tumble(orbit_sim):
    h = scn.CUBESAT_3U.angular_momentum_ref(orbit_sim.truth.q_ref_body_wxyz, orbit_sim.truth.omega_body_rad_s)
    # ~1e-7 N m of torque for 600 s on |h| ~ 2e-3 kg m^2/s: a relative change ~1e-3, far above 1e-9
    assert np.abs(h - h[0]).max() / np.linalg.norm(h[0]) > 1e-6


@pytest.mark.parametrize("scenario", [s for s in SCENARIOS if s != "handheld"])   # handheld: test_handheld.py
def test_unit_quaternions_and_time_bases(scenario):
    m = simulate(scenario, duration_s=30.0, seed=8)
    assert abs(np.linalg.norm(m.truth.q_ref_body_wxyz, axis=1) - 1.0).max() < 1e-12
    # H3: integer-ns times, sample k at start + round(k * 1e9 / rate), both series start together
    np.testing.assert_array_equal(m.gyro_t_ns, DEFAULT_START_T_NS + np.arange(3001) * 10_000_000)
    np.testing.assert_array_equal(m.mag_t_ns, DEFAULT_START_T_NS + np.arange(301) * 100_000_000)
    np.testing.assert_array_equal(m.truth.attitude_t_ns, m.mag_t_ns)          # truth at mag epochs
    assert m.truth.frame == ("eci" if scenario == "orbit" else "ned")
    assert m.sensor_profile == {"gyro": "mpu6050", "mag": "hmc5883l"}


def test_same_seed_bit_identical_and_different_seed_differs():
    a = simulate("orbit", duration_s=60.0, seed=11)
    b = simulate("orbit", duration_s=60.0, seed=11)
    c = simulate("orbit", duration_s=60.0, seed=12)
    arrays = lambda m: [m.omega_body_rad_s, m.b_body_T, m.truth.q_ref_body_wxyz, m.truth.omega_body_rad_s,
                        m.truth.gyro_bias_body_rad_s, m.truth.b_ref_T, m.gnss.lat_deg]
    for x, y in zip(arrays(a), arrays(b)):
        assert x.tobytes() == y.tobytes()
    for x, y in zip(arrays(a)[:5], arrays(c)[:5]):                 # the orbit (field, gnss) is seed-free
        assert not np.array_equal(x, y)
    # a longer run keeps the initial conditions and turn-on bias (independent random streams)
    d = simulate("orbit", duration_s=90.0, seed=11)
    assert d.truth.q_ref_body_wxyz[0].tobytes() == a.truth.q_ref_body_wxyz[0].tobytes()
    assert d.truth.gyro_bias_body_rad_s[0].tobytes() == a.truth.gyro_bias_body_rad_s[0].tobytes()


def test_orbit_is_one_generator_whatever_the_block_length():
    # simulate('orbit') joins the 60 s blocks of fusion.simulate.orbit.orbit_blocks; cut at 7.3 s instead
    # (an odd length: integrator steps, gyro low-pass, bias walk and knots all straddle the cuts) the
    # measurements, the truth attitude and the truth bias are the same bits: every state is carried.
    # The truth field is compared to 1e-15 relative: IGRF (ppigrf) evaluated on a different number of
    # epochs at once rounds its matrix products differently (seen: 1e-20 T in 5e-5 T); it enters the
    # magnetometer before quantisation to 0.92 uT counts, so b_body_T still matches bit for bit here.
    from fusion.simulate.orbit import orbit_blocks
    ref = simulate("orbit", duration_s=100.0, seed=3)
    blocks = list(orbit_blocks(scn.scenario_config("orbit", duration_s=100.0, seed=3), 7.3))
    cat = lambda name: np.concatenate([getattr(b, name) for b in blocks])
    for got, want in (("gyro_t_ns", ref.gyro_t_ns), ("omega_body_rad_s", ref.omega_body_rad_s),
                      ("mag_t_ns", ref.mag_t_ns), ("b_body_T", ref.b_body_T),
                      ("truth_q_ref_body_wxyz", ref.truth.q_ref_body_wxyz),
                      ("truth_omega_body_rad_s", ref.truth.omega_body_rad_s),
                      ("truth_bias_body_rad_s", ref.truth.gyro_bias_body_rad_s), ("gnss_alt_m", ref.gnss.alt_m)):
        np.testing.assert_array_equal(cat(got), want, err_msg=got)
    np.testing.assert_allclose(cat("truth_b_ref_T"), ref.truth.b_ref_T, rtol=0.0, atol=1e-15 * 6e-5)
    assert ref.notes["integrator_steps"] == blocks[-1].integrator_steps


def test_gyro_model_in_pieces_is_gyro_measure_at_once():
    # the stateful model behind gyro_measure: bias walk, low-pass state and random draws carry over,
    # so pieces of any length give the one-shot numbers bit for bit (the live stream relies on it)
    from fusion.simulate.sensor_models import GyroModel, gyro_measure
    t_ns = DEFAULT_START_T_NS + np.arange(1000, dtype=np.int64) * 10_000_000
    omega = np.random.default_rng(0).standard_normal((1000, 3)) * 0.05
    once = gyro_measure(MPU6050, t_ns, omega, np.random.default_rng(9))
    model = GyroModel(MPU6050, 100.0, np.random.default_rng(9))
    cuts = [0, 1, 2, 333, 334, 999, 1000]
    parts = [model.measure(t_ns[a:b], omega[a:b]) for a, b in zip(cuts[:-1], cuts[1:])]
    np.testing.assert_array_equal(np.vstack([p.omega_body_rad_s for p in parts]), once.omega_body_rad_s)
    np.testing.assert_array_equal(np.vstack([p.bias_body_rad_s for p in parts]), once.bias_body_rad_s)
    with pytest.raises(ConfigError, match="increasing"):
        model.measure(t_ns[:2], omega[:2])            # stamps before the last one measured


def test_rigid_body_stepper_matches_solve_ivp_and_forgets_passed_steps():
    # the stepper takes solve_ivp's DOP853 steps without an end time: inside the run the same numbers
    # bit for bit; only solve_ivp's last step, shortened to land on t_end, differs (within rtol 1e-12)
    w0 = np.array([0.03, -0.05, 0.04])
    q0 = np.array([0.9, 0.1, -0.3, 0.2])
    once = dyn.propagate_rigid_body(scn.CUBESAT_3U, q0, w0, 200.0)
    stepper = dyn.RigidBodyStepper(scn.CUBESAT_3U, q0, w0)
    t = np.linspace(0.0, 150.0, 301)
    np.testing.assert_array_equal(stepper.q_ref_body_wxyz(t[:100]), once.q_ref_body_wxyz(t[:100]))
    stepper.forget_before(t[100])
    np.testing.assert_array_equal(stepper.omega_body_rad_s(t[100:]), once.omega_body_rad_s(t[100:]))
    near_end = np.linspace(190.0, 200.0, 11)
    assert np.abs(stepper.q_ref_body_wxyz(near_end) - once.q_ref_body_wxyz(near_end)).max() < 1e-11
    with pytest.raises(FusionError, match="before the steps it kept"):
        stepper.q_ref_body_wxyz([1.0])


# ----------------------------------------------------------------------------- lab scenarios

def test_lab_static_at_rest_in_the_site_field():
    m = simulate("lab-static", duration_s=120.0, seed=9)
    assert m.site == scn.MEXICO_CITY and m.orbit is None
    np.testing.assert_array_equal(m.truth.omega_body_rad_s, 0.0)
    q = m.truth.q_ref_body_wxyz
    assert np.array_equal(q, np.broadcast_to(q[0], q.shape))
    s = m.site
    b_igrf_T = field.field_ned_nT(s.lat_deg, s.lon_deg, s.alt_m, m.truth.field_t_ns[[0, -1]]) * 1e-9
    # linear interpolation of a field that only changes by secular variation: 1e-3 nT bound
    np.testing.assert_allclose(m.truth.b_ref_T[[0, -1]], b_igrf_T, rtol=0, atol=1e-12)
    # level: accelerometer averages to the reaction to gravity [0, 0, -g] (noise 0.039 m/s^2/sqrt(Hz)
    # through the 5 Hz filter: mean of 12000 samples std < 1e-3 m/s^2; 5e-3 bound)
    g = normal_gravity_m_s2(s.lat_deg, s.alt_m)
    assert g == pytest.approx(9.7791, abs=2e-4)                    # Mexico City normal gravity
    np.testing.assert_allclose(m.accel_body_m_s2.mean(axis=0), [0.0, 0.0, -g], atol=5e-3)
    # the gyro averages to the truth bias: noise 0.012 deg/s per (filtered) sample, mean of 12000 with
    # ~10-sample correlation -> std ~4e-4 deg/s ~ 7e-6 rad/s; 4e-5 rad/s bound
    np.testing.assert_allclose(m.omega_body_rad_s.mean(axis=0), m.truth.gyro_bias_body_rad_s.mean(axis=0),
                               rtol=0, atol=4e-5)


def test_lab_static_earth_rate_option():
    m = simulate("lab-static", duration_s=10.0, seed=9, earth_rate=True, gyro_profile="ideal")
    w = m.truth.omega_body_rad_s
    # Earth's rotation, 15.04 deg/h, resolved in the body: norm exact to float round-off
    np.testing.assert_allclose(np.linalg.norm(w, axis=1), dyn.OMEGA_EARTH_RAD_S, rtol=1e-12)
    # level body: the vertical component is -Omega sin(lat) (NED down), independent of heading
    np.testing.assert_allclose(w[:, 2], -dyn.OMEGA_EARTH_RAD_S * math.sin(math.radians(19.43)), rtol=1e-12)
    np.testing.assert_allclose(m.omega_body_rad_s, np.broadcast_to(w[0], m.omega_body_rad_s.shape), rtol=0,
                               atol=1e-18)   # ideal gyro senses it
    assert m.notes["earth_rate_sensed"] is True


def _yaw_change_deg(m: Measurements, i0=0, i1=-1) -> float:
    q = m.truth.q_ref_body_wxyz
    rel = q_to_rot(q[i1]) * q_to_rot(q[i0]).inv()                   # rotation in the ned frame
    return float(np.rad2deg(rel.as_rotvec()[2]))


def test_lab_turn_turns_60_deg_about_the_vertical():
    m = simulate("lab-turn", seed=10)
    assert m.gyro_t_ns[-1] - m.gyro_t_ns[0] == 20 * 10**9
    assert _yaw_change_deg(m) == pytest.approx(60.0, abs=1e-9)     # commanded exactly
    t_s = (m.truth.rate_t_ns - m.truth.rate_t_ns[0]) * 1e-9
    rest = (t_s < 5.0) | (t_s > 10.0)
    np.testing.assert_allclose(m.truth.omega_body_rad_s[rest], 0.0, atol=1e-15)
    # the turn is about the vertical only, peak 2 * 60 deg / 5 s = 24 deg/s
    np.testing.assert_allclose(m.truth.omega_body_rad_s[:, :2], 0.0, atol=1e-15)
    assert np.rad2deg(m.truth.omega_body_rad_s[:, 2].max()) == pytest.approx(24.0, rel=1e-3)
    # gyro integrated over the run (minus the bias) gives the 60 deg (noise: 0.3 deg/sqrt(h) * sqrt(20 s)
    # ~ 0.02 deg; bias 30 deg/h * 20 s ~ 0.2 deg before it is removed; quantisation is unbiased): 0.1 deg
    gz = m.omega_body_rad_s[:, 2] - m.truth.gyro_bias_body_rad_s.mean(axis=0)[2]
    assert np.rad2deg(np.sum(gz[:-1]) * 0.01) == pytest.approx(60.0, abs=0.1)


def test_lab_turn_free_platform_conserves_vertical_momentum_and_energy():
    m = simulate("lab-turn", seed=10, free_platform=True, truth_rate_hz=100.0)
    q, w = m.truth.q_ref_body_wxyz, m.truth.omega_body_rad_s
    t_s = (m.truth.rate_t_ns - m.truth.rate_t_ns[0]) * 1e-9
    free = t_s >= 5.0
    body = scn.AIR_BEARING_TABLE
    g_ned = np.array([0.0, 0.0, m.notes["gravity_m_s2"]])
    pend = dyn.PendulumTorque(body.mass_kg, scn.AIR_BEARING_R_CM_BODY_M, g_ned)
    h_down = body.angular_momentum_ref(q[free], w[free])[:, 2]
    energy = body.kinetic_energy_J(w[free]) + pend.potential_energy_J(q[free])
    # gravity's torque is horizontal: the vertical momentum is conserved; with the pendulum's potential
    # the energy too (integrator at rtol 1e-12: 1e-9 relative)
    assert np.abs(h_down - h_down[0]).max() / abs(h_down[0]) < 1e-9
    assert np.abs(energy - energy[0]).max() / body.kinetic_energy_J(w[free][:1])[0] < 1e-9
    # released at 12 deg/s: ~60 deg in the 5 s after release (the rocking, up to ~6 deg, perturbs it a little)
    i5, i10 = np.searchsorted(t_s, 5.0), np.searchsorted(t_s, 10.0)
    assert _yaw_change_deg(m, i5, i10) == pytest.approx(60.0, abs=3.0)
    tilt_deg = np.rad2deg(np.arccos(np.clip(q_to_rot(q).apply([0.0, 0.0, 1.0])[:, 2], -1, 1)))
    assert 0.5 < tilt_deg.max() < 10.0                              # it rocks, a few degrees


# ----------------------------------------------------------------------------- orbit geometry

def test_orbit_geometry_and_field(orbit_sim):
    m = orbit_sim
    assert m.truth.frame == "eci" and m.site is None
    r_eci_m, _ = field.orbit_eci(m.orbit, m.mag_t_ns)
    r_km = np.linalg.norm(r_eci_m, axis=1) / 1e3
    # 6378 + 500 km; sgp4's J2 short-period terms move a "circular" orbit's radius by ~+-10 km
    np.testing.assert_allclose(r_km, 6878.1, atol=20.0)
    # geodetic altitude over the flattened Earth: 500 km at the equator to ~520 km at the poles
    g = m.gnss
    assert np.all((g.alt_m > 480e3) & (g.alt_m < 540e3))
    np.testing.assert_array_equal(np.diff(g.t_ns), 10**9)                          # 1 Hz
    assert g.lat_deg.max() > 30.0 or g.lat_deg.min() < -30.0                         # it moves (97 deg orbit)
    b_uT = np.linalg.norm(m.truth.b_ref_T, axis=1) * 1e6
    assert np.all((b_uT > 15.0) & (b_uT < 60.0))                                     # LEO at 500 km


def test_one_hour_orbit_timing(capsys):
    t0 = time.perf_counter()
    m = simulate("orbit", seed=0)
    elapsed = time.perf_counter() - t0
    assert len(m.gyro_t_ns) == 360_001
    with capsys.disabled():
        print(f"\n[timing] one-hour orbit at 100 Hz gyro / 10 Hz mag: {elapsed:.2f} s "
              f"({m.notes['integrator_steps']} DOP853 steps)")


# ----------------------------------------------------------------------------- configuration

def test_unknown_names_raise_config_error_listing_choices():
    with pytest.raises(ConfigError, match=r"unknown scenario 'mars'.*orbit.*lab-static.*lab-turn"):
        simulate("mars")
    with pytest.raises(ConfigError, match=r"unknown gyro profile 'bmi088'.*ideal.*mpu6050"):
        simulate("lab-static", gyro_profile="bmi088")
    with pytest.raises(ConfigError, match=r"unknown magnetometer profile 'x'.*hmc5883l.*ideal"):
        get_mag_profile("x")
    with pytest.raises(ConfigError, match=r"free_platform=True does not apply to scenario 'orbit'"):
        simulate("orbit", free_platform=True)
    with pytest.raises(ConfigError, match=r"site=.*does not apply"):
        simulate("orbit", site=Site(0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match=r"low-pass at 5.0 Hz needs a sample rate above"):
        simulate("lab-turn", gyro_rate_hz=10.0)
    with pytest.raises(ConfigError, match=r"duration_s: expected a positive"):
        simulate("lab-turn", duration_s=-1.0)


def test_profiles_registry_and_metadata():
    assert {"mpu6050", "ideal"} <= set(GYRO_PROFILES) and {"hmc5883l", "ideal"} <= set(MAG_PROFILES)
    assert get_gyro_profile("mpu6050") is MPU6050 and get_gyro_profile(MPU6050) is MPU6050
    # the thesis's measured biases (deg/h) and the datasheet conversions
    np.testing.assert_allclose(MPU6050.turn_on_bias_body_rad_s / RAD_S_PER_DEG_H, [-33.85, -32.02, 30.74])
    assert MPU6050.lsb_rad_s * 131.0 == pytest.approx(DEG2RAD)
    assert HMC5883L.lsb_T == pytest.approx(91.74e-9, rel=1e-3)
    with pytest.raises(ValueError):                       # read-only arrays in frozen profiles
        MPU6050.turn_on_bias_body_rad_s[0] = 0.0
    md = scenario_metadata("orbit", seed=3, duration_s=60.0)
    assert md["sensor_profile"] == {"gyro": "mpu6050", "mag": "hmc5883l"}
    assert md["scenario"]["name"] == "orbit" and md["scenario"]["seed"] == "3"
    assert md["scenario"]["start_utc"] == "2026-06-01T00:00:00Z"
    assert md["scenario"]["tle_line1"].startswith("1 ")
    assert all(isinstance(v, str) for rec in md.values() for v in rec.values())
    md_lab = scenario_metadata("lab-turn", free_platform=True)
    assert md_lab["scenario"]["free_platform"] == "True" and md_lab["scenario"]["site_lat_deg"] == "19.43"
