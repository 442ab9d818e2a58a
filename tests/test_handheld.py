"""The handheld scenario (a phone carried indoors) and the sensor profiles that are not the thesis's:
motion physics, the building's field, the phone's clock, profile noise, anonymous logs, the CLI."""
import dataclasses
import json
import math

import numpy as np
import pytest
from scipy import signal, stats
from scipy.spatial.transform import Rotation

from fusion import field, frames
from fusion.cli import main
from fusion.errors import ConfigError
from fusion.simulate import scenario_metadata, simulate
from fusion.simulate import building
from fusion.simulate import handheld as hh
from fusion.sensors import AK09911, BMI160, FOG_TACTICAL, GYRO_PROFILES, MAG_PROFILES, MEMS_NODLPF
from fusion.simulate.sensor_models import gyro_measure, mag_measure
from fusion.units import DEG2RAD
from logs import log_info, read_log

# chi-square acceptance: two-sided, 1e-6 each side (a correct simulator fails once in 500,000 runs)
CHI2_TAIL = 1e-6


def chi2_bounds(dof: int) -> tuple:
    return stats.chi2.ppf(CHI2_TAIL, dof), stats.chi2.ppf(1.0 - CHI2_TAIL, dof)


def q_to_rot(q_wxyz):
    return frames.quat_wxyz_to_rotation(q_wxyz)


@pytest.fixture(scope="module")
def walk():
    """A minute of the default handheld scenario (BMI160 + AK09911, 200 / 50 Hz)."""
    return simulate("handheld", duration_s=60.0, seed=5)


@pytest.fixture(scope="module")
def traj():
    return hh.HandheldTrajectory((("rest", 5.0), ("texting", 20.0), ("swinging", 15.0), ("pocket", 15.0)),
                                 110.0, 0.7, np.random.default_rng(2).uniform(0.0, 2.0 * np.pi, 10))


# ----------------------------------------------------------------------------- motion

def test_truth_rate_is_the_derivative_of_truth_attitude(traj):
    t = np.linspace(0.05, 109.9, 4001)
    h = 1e-5
    qm, qp = traj.q_ref_body_wxyz(t - h), traj.q_ref_body_wxyz(t + h)
    omega_num = (q_to_rot(qm).inv() * q_to_rot(qp)).as_rotvec() / (2.0 * h)
    # central difference: truncation h^2/6 |omega''| ~ 1e-10 * 2e3 rad/s^3; round-off 1e-16 / 1e-5
    np.testing.assert_allclose(omega_num, traj.omega_body_rad_s(t), rtol=0.0, atol=1e-6)


def test_acceleration_is_the_second_derivative_of_position(traj):
    t = np.linspace(0.05, 109.9, 4001)
    h = 4e-3
    st = traj.state(t)
    a_num = (traj.state(t + h).p_enu_m - 2.0 * st.p_enu_m + traj.state(t - h).p_enu_m) / h ** 2
    # second difference: truncation h^2/12 |a''''| with |a''''| <= 48 deg-swing 0.62 m (4 pi f)^4 ~ 3e4 m/s^6
    # -> 0.04 m/s^2 (the walker's 2 ms position grid adds < 1e-3)
    np.testing.assert_allclose(a_num, st.a_enu_m_s2, rtol=0.0, atol=0.05)


def test_motion_rates_are_a_walking_phones(traj):
    t = np.arange(0.0, 110.0, 0.002)
    st = traj.state(t)
    rate_deg_s = np.degrees(np.linalg.norm(st.omega_body_rad_s, axis=1))
    kind = traj.motion_at(t)
    # the table: nothing moves until the blend into texting starts at 5 - 1 s
    still = t < 3.99
    assert np.all(st.omega_body_rad_s[still] == 0.0) and np.all(st.a_enu_m_s2[still] == 0.0)
    assert np.ptp(st.p_enu_m[still], axis=0).max() == 0.0
    # the arm swing: 48 deg at 1 Hz (301 deg/s) + 6 deg at 2 Hz (75 deg/s) + wrist: 300-500 deg/s
    assert 300.0 < rate_deg_s[kind == "swinging"].max() < 500.0
    # the thigh: 24 deg at 1 Hz + 4 deg at 2 Hz (151 + 50 deg/s), the blends excluded
    core = lambda name, lo, hi: (kind == name) & (t > lo) & (t < hi)
    assert 120.0 < rate_deg_s[core("pocket", 41.5, 53.5)].max() < 260.0
    # texting: a slow wobble and the gait's 1-2 deg bounce (~25 deg/s) on top of the corner turns
    # (90 deg in 2.5 s, peak 72 deg/s); on the straight legs the wobble alone
    texting = core("texting", 6.5, 23.5)
    assert 72.0 < rate_deg_s[texting].max() < 110.0
    walking_t = t - 5.0                                    # the walk (and its clock) starts after the rest
    straight = texting & (walking_t > 1.5) & (walking_t < 10.5)       # the first leg: 11 s of walking
    assert rate_deg_s[straight].max() < 40.0
    # walking pace 1.3 m/s along the corridor loop
    speed = np.linalg.norm(np.diff(st.p_enu_m[:, :2], axis=0), axis=1) / 0.002
    assert 1.1 < np.median(speed[t[1:] > 10.0]) < 1.5


# ----------------------------------------------------------------------------- sensors in the walk

def test_gyro_integrates_to_the_truth_attitude_change():
    """Without the low-pass and the quantiser, gyro - bias integrated between two truth epochs equals the
    truth rotation to within the angle random walk (density sqrt(T) per axis)."""
    gyro = dataclasses.replace(BMI160, name="bmi160-white", lowpass_hz=None, quantize=False)
    m = simulate("handheld", duration_s=40.0, seed=6, gyro_profile=gyro, gyro_rate_hz=1000.0)
    tg = (m.gyro_t_ns - m.gyro_t_ns[0]) * 1e-9
    ta = (m.truth.attitude_t_ns - m.gyro_t_ns[0]) * 1e-9
    bias = np.stack([np.interp(tg, ta, m.truth.gyro_bias_body_rad_s[:, i]) for i in range(3)], axis=-1)
    w = m.omega_body_rad_s - bias
    R_truth = q_to_rot(m.truth.q_ref_body_wxyz)
    # 0.6 s windows (not a multiple of the 1 s swing, which would bring the phone back), disjoint:
    # independent noise
    window_s, errs, turned_deg = 0.6, [], []
    for k0 in range(0, len(ta) - 40, 35):
        k1 = int(np.searchsorted(ta, ta[k0] + window_s))
        inside = (tg > ta[k0]) & (tg < ta[k1])
        tt = np.concatenate([[ta[k0]], tg[inside], [ta[k1]]])
        ww = np.vstack([[np.interp(ta[k0], tg, w[:, i]) for i in range(3)], w[inside],
                        [np.interp(ta[k1], tg, w[:, i]) for i in range(3)]])
        R = Rotation.identity()
        for j in range(len(tt) - 1):                            # trapezoid on the rate
            R = R * Rotation.from_rotvec(0.5 * (ww[j] + ww[j + 1]) * (tt[j + 1] - tt[j]))
        dR_truth = R_truth[k0].inv() * R_truth[k1]
        errs.append((dR_truth.inv() * R).as_rotvec())
        turned_deg.append(np.degrees(dR_truth.magnitude()))
    errs = np.array(errs)
    sigma = gyro.noise_density_rad_s_sqrt_hz * math.sqrt(window_s)    # ARW: 0.0054 deg per axis over 0.6 s
    lo, hi = chi2_bounds(errs.size)
    # trapezoid + end interpolation at 1 kHz: < 1e-3 deg against 7e-3; jitter widens the weights 2 %
    assert lo < np.sum((errs / sigma) ** 2) < hi * 1.05, f"rms {np.degrees(errs.std()):.4g} deg"
    # and the rotations integrated are large (the swing turns the phone ~100 deg in a second): the
    # check is not of a phone at rest
    assert len(errs) >= 50 and np.median(turned_deg) > 10.0 and np.max(turned_deg) > 60.0


def test_accelerometer_at_rest_reads_g_and_walking_adds_motion():
    m = simulate("handheld", duration_s=20.0, seed=7, phases=(("rest", 10.0), ("swinging", 10.0)))
    t = (m.gyro_t_ns - m.gyro_t_ns[0]) * 1e-9
    g = m.notes["gravity_m_s2"]
    rest = t < 8.9                                            # the blend into swinging starts at 9 s
    f = m.accel_body_m_s2[rest]
    # white noise 180 ug/sqrt(Hz) * sqrt(200 Hz) = 0.025 m/s^2, through the chip's 74.6 Hz low-pass
    # (variance times sum h^2 of its impulse response)
    b, a = signal.butter(2, 74.6, fs=200.0)
    h = signal.lfilter(b, a, np.r_[1.0, np.zeros(200)])
    sigma = BMI160.accel_noise_density_m_s2_sqrt_hz * math.sqrt(200.0) * math.sqrt(np.sum(h ** 2))
    # flat on a table, screen up: body z up, the reaction to gravity is +g on z
    mean_tol = 5.0 * sigma / math.sqrt(len(f))                # 5 standard errors of the mean
    np.testing.assert_allclose(f.mean(axis=0), [0.0, 0.0, g], rtol=0.0, atol=mean_tol)
    # filtered samples are correlated over ~2 samples: the variance estimate spreads ~3 %; 12 % margin
    assert np.mean((f - [0.0, 0.0, g]) ** 2) == pytest.approx(sigma ** 2, rel=0.12)
    # the swinging arm: centripetal omega^2 L, (5.3-6.6 rad/s)^2 0.62 m = 17-27 m/s^2, on top of gravity
    # at the bottom of the swing (2-4 g: what a phone swung in the hand reads)
    swinging = np.linalg.norm(m.accel_body_m_s2[t > 11.0], axis=1)
    assert g + 10.0 < swinging.max() < 5.0 * g and swinging.min() < g + 1.0


def test_magnetometer_reads_the_local_field_at_its_sampling_instants(walk):
    # truth is sampled at the magnetometer's instants: its stamps minus the offset, exactly
    offset_ns = round(walk.notes["mag_time_offset_s"] * 1e9)
    assert offset_ns == 30_000_000
    np.testing.assert_array_equal(walk.mag_t_ns - walk.truth.attitude_t_ns, offset_ns)
    b_pred = q_to_rot(walk.truth.q_ref_body_wxyz).inv().apply(walk.truth.b_ref_T)
    res = walk.b_body_T - b_pred
    sigma = math.sqrt(AK09911.noise_sigma_T ** 2 + AK09911.lsb_T ** 2 / 12.0)   # noise + LSB (Sheppard)
    lo, hi = chi2_bounds(res.size)
    assert lo < np.sum((res / sigma) ** 2) < hi


def test_time_offset_moves_only_the_magnetometer_stamps():
    kw = dict(duration_s=20.0, seed=8)
    a = simulate("handheld", **kw)
    b = simulate("handheld", mag_time_offset_s=-0.0125, **kw)
    np.testing.assert_array_equal(a.mag_t_ns - b.mag_t_ns, 30_000_000 + 12_500_000)
    assert a.b_body_T.tobytes() == b.b_body_T.tobytes()
    assert a.omega_body_rad_s.tobytes() == b.omega_body_rad_s.tobytes()
    assert a.truth.attitude_t_ns.tobytes() == b.truth.attitude_t_ns.tobytes()
    md = scenario_metadata("handheld", mag_time_offset_s=-0.0125, **kw)
    assert float(md["truth"]["mag_time_offset_s"]) == -0.0125
    # the delay the estimator also has to find: BMI160's 74.6 Hz 2nd-order low-pass at 200 Hz
    assert 1e-3 < float(md["truth"]["gyro_lowpass_delay_s"]) < 4e-3


def test_indoor_field_deviates_from_igrf_by_at_most_the_peak(walk):
    b_igrf = field.reference_field_T(walk, "enu", walk.truth.field_t_ns)       # the estimator's IGRF
    dev = np.linalg.norm(walk.truth.b_ref_T - b_igrf, axis=1)
    # the disturbance is scaled so its maximum over the sampled path is 15 uT; IGRF on a 60 s grid
    # against the per-sample IGRF differs by < 1 nT
    assert dev.max() == pytest.approx(15e-6, abs=1e-9)
    assert dev.max() <= 20e-6
    # and it varies along the path: a building's field, not a constant offset
    assert dev.min() < 0.6 * dev.max() and np.std(dev) > 0.5e-6
    # the field sampled along a path changes smoothly: a walking phone moves < 2 cm between samples
    step_T = np.linalg.norm(np.diff(walk.truth.b_ref_T, axis=0), axis=1)
    assert step_T.max() < 2e-6


def test_indoor_field_dipoles_stay_off_the_path():
    rng = np.random.default_rng(3)
    path = np.column_stack([np.linspace(0.0, 20.0, 500), np.zeros(500), np.ones(500)])
    f = building.indoor_field(rng, path, np.array([0.0, 25e-6, -30e-6]), 10e-6)
    d = np.linalg.norm(path[:, None, :] - f.dipole_p_enu_m[None, :, :], axis=2)
    assert d.min() >= 1.0
    assert np.linalg.norm(f.disturbance_T(path), axis=1).max() == pytest.approx(10e-6, rel=1e-9)
    assert np.array_equal(building.indoor_field(rng, path, np.zeros(3), 0.0).disturbance_T(path), np.zeros((500, 3)))


def test_stamps_are_irregular_with_occasional_drops(walk):
    for t_ns, rate_hz, name in ((walk.gyro_t_ns, 200.0, "gyro"), (walk.mag_t_ns, 50.0, "mag")):
        dt = np.diff(t_ns) * 1e-9
        period = 1.0 / rate_hz
        assert np.median(dt) == pytest.approx(period, rel=0.02)
        # jitter std 10 % of a period on each stamp -> interval std ~ 14 %
        assert 0.10 < np.std(dt[dt < 1.5 * period]) / period < 0.18
        assert dt.min() > 0.2 * period
        n_nominal = int(60.0 * rate_hz) + 1
        dropped = walk.notes[f"{name}_dropped"]
        assert dropped == n_nominal - len(t_ns) and dropped > 0
        assert np.count_nonzero(dt > 1.5 * period) >= 0.8 * dropped       # gaps where samples went missing


def test_same_seed_bit_identical_handheld_log(tmp_path, capsys):
    paths = [tmp_path / f"h{i}.mcap" for i in range(3)]
    for p, seed in zip(paths, (4, 4, 5)):
        assert main(["simulate", "--scenario", "handheld", "--duration", "10", "--seed", str(seed), "-o", str(p)]) == 0
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert paths[0].read_bytes() != paths[2].read_bytes()


# ----------------------------------------------------------------------------- profiles

@pytest.mark.parametrize("profile", [BMI160, FOG_TACTICAL, MEMS_NODLPF], ids=lambda p: p.name)
def test_gyro_profile_white_noise_is_density_times_sqrt_rate(profile):
    rate_hz = 200.0
    raw = dataclasses.replace(profile, lowpass_hz=None, quantize=False)
    t_ns = np.arange(20_000, dtype=np.int64) * 5_000_000
    out = gyro_measure(raw, t_ns, np.zeros((len(t_ns), 3)), np.random.default_rng(11))
    noise = out.omega_body_rad_s - out.bias_body_rad_s
    sigma = profile.noise_density_rad_s_sqrt_hz * math.sqrt(rate_hz)
    lo, hi = chi2_bounds(noise.size)
    assert lo < np.sum((noise / sigma) ** 2) < hi


def test_bmi160_as_sampled_low_pass_and_lsb():
    """The full profile: noise through the 74.6 Hz Butterworth (variance * sum h^2) plus the LSB."""
    t_ns = np.arange(40_000, dtype=np.int64) * 5_000_000
    out = gyro_measure(BMI160, t_ns, np.zeros((len(t_ns), 3)), np.random.default_rng(12))
    b, a = signal.butter(2, 74.6, fs=200.0)
    h = signal.lfilter(b, a, np.r_[1.0, np.zeros(200)])
    var = (BMI160.noise_density_rad_s_sqrt_hz ** 2 * 200.0 * np.sum(h ** 2) + BMI160.lsb_rad_s ** 2 / 12.0)
    # counts on a moving bias: the bias random walk moves 5e-6 sqrt(200 s) = 7e-5 rad/s << noise 1.7e-3
    noise = out.omega_body_rad_s - out.bias_body_rad_s
    # filtered samples are correlated over ~2 samples: the variance estimate's spread is ~1 %; 5 % margin
    assert noise.var() == pytest.approx(var, rel=0.05)
    assert out.lowpass_delay_s == pytest.approx(1.49e-3, rel=0.02)      # ~sqrt(2)/(2 pi fc) pre-warped


def test_ak09911_noise_and_lsb():
    b_true = np.tile([20e-6, -5e-6, 40e-6], (30_000, 1))
    b, _ = mag_measure(AK09911, b_true, np.random.default_rng(13))
    assert np.allclose(np.round(b / 0.6e-6) * 0.6e-6, b, rtol=0.0, atol=1e-15)   # 0.6 uT counts
    sigma = math.sqrt(AK09911.noise_sigma_T ** 2 + AK09911.lsb_T ** 2 / 12.0)
    res = b - b_true
    # Sheppard's correction holds to exp(-2 pi^2 sigma^2 / lsb^2) ~ 2e-4 at sigma = 0.67 lsb
    lo, hi = chi2_bounds(res.size)
    assert lo < np.sum((res / sigma) ** 2) < hi


def test_profile_numbers_and_registry():
    assert {"mpu6050", "ideal", "bmi160", "fog-tactical", "mems-nodlpf"} == set(GYRO_PROFILES)
    assert {"hmc5883l", "ideal", "ak09911"} == set(MAG_PROFILES)
    assert BMI160.noise_density_rad_s_sqrt_hz == pytest.approx(0.007 * DEG2RAD)
    assert BMI160.turn_on_bias_sigma_rad_s == pytest.approx(0.5 * DEG2RAD)
    # 0.002 deg/sqrt(h) = 0.002 / 60 deg/sqrt(s)
    assert FOG_TACTICAL.noise_density_rad_s_sqrt_hz * math.sqrt(3600.0) == pytest.approx(0.002 * DEG2RAD)
    assert MEMS_NODLPF.lowpass_hz is None and FOG_TACTICAL.lowpass_hz is None
    m = simulate("orbit", duration_s=20.0, seed=1, gyro_profile="mems-nodlpf")
    assert m.notes["gyro_lowpass_delay_s"] == 0.0


# ----------------------------------------------------------------------------- anonymous logs and the CLI

def test_anonymous_log_names_no_sensor_and_keeps_the_data(tmp_path, capsys):
    named, anon = tmp_path / "named.mcap", tmp_path / "anon.mcap"
    args = ["simulate", "--scenario", "handheld", "--duration", "8", "--seed", "2"]
    assert main(args + ["-o", str(named)]) == 0
    assert main(args + ["--anonymous", "-o", str(anon)]) == 0
    mn, ma = read_log(str(named)), read_log(str(anon))
    assert mn.sensor_profile == {"gyro": "bmi160", "mag": "ak09911"}
    assert ma.sensor_profile == {}
    for x, y in ((mn.omega_body_rad_s, ma.omega_body_rad_s), (mn.b_body_T, ma.b_body_T),
                 (mn.mag_t_ns, ma.mag_t_ns), (mn.truth.q_ref_body_wxyz, ma.truth.q_ref_body_wxyz)):
        assert x.tobytes() == y.tobytes()
    meta = log_info(str(anon))["metadata"]
    assert not {"sensor_profile", "gyro_profile", "mag_profile"} & set(meta)
    assert "bmi160" not in json.dumps(meta) and "ak09911" not in json.dumps(meta)
    assert meta["truth"]["mag_time_offset_s"] == "0.03"          # truth stays, outside Measurements
    assert "truth" not in ma.notes and "mag_time_offset_s" not in json.dumps(ma.notes, default=str)
    # the in-memory form says the same
    assert simulate("orbit", duration_s=10.0, anonymous=True).sensor_profile == {}
    assert "sensor_profile" not in scenario_metadata("orbit", duration_s=10.0, anonymous=True)


def test_cli_selects_the_new_profiles(tmp_path, capsys):
    p = tmp_path / "fog.mcap"
    assert main(["simulate", "--scenario", "orbit", "--duration", "10", "--gyro", "fog-tactical",
                 "--mag", "ak09911", "-o", str(p)]) == 0
    assert read_log(str(p)).sensor_profile == {"gyro": "fog-tactical", "mag": "ak09911"}
    assert main(["simulate", "--scenario", "handheld", "--duration", "5", "--gyro", "mems-nodlpf",
                 "--gyro-rate", "400", "-o", str(p)]) == 0
    m = read_log(str(p))
    assert m.sensor_profile == {"gyro": "mems-nodlpf", "mag": "ak09911"}
    assert np.median(np.diff(m.gyro_t_ns)) == pytest.approx(2.5e6, rel=0.02)


def test_fusion_run_on_a_short_handheld_log_does_not_crash(tmp_path, capsys):
    log = tmp_path / "walk.mcap"
    assert main(["simulate", "--scenario", "handheld", "--duration", "20", "--seed", "1", "-o", str(log)]) == 0
    assert main(["run", str(log), "-o", str(tmp_path / "a.fused.mcap"), "--no-check"]) == 0
    js = tmp_path / "s.json"
    assert main(["run", str(log), "--frame", "enu", "-o", str(tmp_path / "b.fused.mcap"), "--no-check",
                 "--json", str(js)]) == 0
    acc = json.loads(js.read_text())["accuracy"]
    assert math.isfinite(acc["attitude_rms_deg"])        # scored against truth; its size is not tested here


def test_handheld_configuration_errors():
    with pytest.raises(ConfigError, match=r"phases: expected motions from .*got 'jogging'"):
        simulate("handheld", duration_s=5.0, phases=(("jogging", 10.0),))
    with pytest.raises(ConfigError, match=r"each duration must be >= the 2.0 s blend"):
        simulate("handheld", duration_s=5.0, phases=(("texting", 1.0),))
    with pytest.raises(ConfigError, match=r"mag_time_offset_s=0.01 does not apply to scenario 'orbit'"):
        simulate("orbit", mag_time_offset_s=0.01)
    with pytest.raises(ConfigError, match=r"mag_time_offset_s: expected a finite offset below 1 s"):
        simulate("handheld", mag_time_offset_s=2.0)
    with pytest.raises(ConfigError, match=r"indoor_field_peak_T: expected tesla in \[0, 1e-3\)"):
        simulate("handheld", indoor_field_peak_T=-1e-6)
    with pytest.raises(ConfigError, match=r"low-pass at 74.6 Hz needs a sample rate above"):
        simulate("handheld", duration_s=5.0, gyro_rate_hz=100.0)
