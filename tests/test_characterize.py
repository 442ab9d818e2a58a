"""Static-log characterisation (Allan deviation, drift) and the noise file, on simulated static logs
whose noise parameters are known. Each tolerance states its physical or statistical reason."""
import dataclasses
import json
import math
import time

import numpy as np
import pytest

from fusion.allan import BI_FACTOR
from fusion.characterize import characterize, characterize_cli_rows, format_characterization
from fusion.errors import ConfigError
from fusion.estimators.base import EstimatorConfig
from fusion.noise_file import NoiseModel, read_noise_file
from fusion.simulate import simulate
from fusion.sensors import HMC5883L, MPU6050
from fusion.types import Measurements
from fusion.units import DEG_H_PER_RAD_S, RAD_S_PER_DEG_H
from logs.noise_yaml import write_noise_file, write_noise_model

RATE_HZ = 100.0
N_MPU = MPU6050.noise_density_rad_s_sqrt_hz          # 8.7e-5 rad/s/sqrt(Hz) = 0.3 deg/sqrt(h)

# The MPU6050 with its 5 Hz DLPF (the fit region must avoid its bend) but no quantisation, no
# run-to-run spread, and a rate random walk of 1e-5 rad/s^2/sqrt(Hz) (a Kalibr-style value): the
# white and walk lines cross at sqrt(3) N / K = 15 s, so a 4 h record shows 2.4 decades of each.
RW_GYRO = dataclasses.replace(MPU6050, name="mpu6050-rw", quantize=False, turn_on_bias_sigma_rad_s=0.0,
                              bias_rw_rad_s2_sqrt_hz=1e-5)
RW_HOURS = 4.0
# White noise only: no low-pass, no quantisation, no walk.
WHITE_GYRO = dataclasses.replace(MPU6050, name="mpu6050-white", quantize=False, lowpass_hz=None,
                                 turn_on_bias_sigma_rad_s=0.0, bias_rw_rad_s2_sqrt_hz=0.0)
# The thesis's drift test: the stock MPU6050 (DLPF, 16-bit quantisation, K = 1e-6) with the thesis
# bias exactly (no run-to-run draw), one hour at rest at 100 Hz; HMC5883L at 10 Hz.
THESIS_GYRO = dataclasses.replace(MPU6050, name="mpu6050-thesis", turn_on_bias_sigma_rad_s=0.0)
THESIS_S = 3600.0


@pytest.fixture(scope="module")
def rw_result():
    m = simulate("lab-static", duration_s=RW_HOURS * 3600.0, seed=11, gyro_rate_hz=RATE_HZ, gyro_profile=RW_GYRO)
    return characterize(m)


@pytest.fixture(scope="module")
def white_result():
    m = simulate("lab-static", duration_s=3600.0, seed=12, gyro_rate_hz=RATE_HZ, gyro_profile=WHITE_GYRO)
    return characterize(m)


@pytest.fixture(scope="module")
def thesis_sim() -> Measurements:
    return simulate("lab-static", duration_s=THESIS_S, seed=13, gyro_rate_hz=RATE_HZ, gyro_profile=THESIS_GYRO)


@pytest.fixture(scope="module")
def thesis_gyro(thesis_sim):
    t0 = time.perf_counter()
    res = characterize(thesis_sim)
    return res, time.perf_counter() - t0


@pytest.fixture(scope="module")
def thesis_mag(thesis_sim):
    return characterize(thesis_sim, channel="mag")


# ----------------------------------------------------------------------------- gyro: Allan read-offs

def test_angle_random_walk_recovered_within_10_percent(rw_result):
    n = np.array(rw_result["noise_density_rad_s_sqrt_hz"])
    # Statistically the fit's best points (~0.8 s) have edf ~ 3e4 (0.4 %); the DLPF bend left in the fit
    # region biases N low by at most the slope tolerance (2.5 %; over seeds 0-11: -0.7 % mean, 2.3 % worst).
    np.testing.assert_allclose(n, N_MPU, rtol=0.10)
    assert rw_result["white_status"] == ["fit"] * 3
    # the region starts where the 5 Hz DLPF no longer bends the curve (its -1/2 slope is reached
    # near 10 / (2 pi 5 Hz) ~ 0.3-1 s) and ends before the walk takes over (crossing at 15 s)
    lo, hi = np.array(rw_result["white_fit_tau_s"]).T
    assert np.all(lo >= 0.3) and np.all(hi <= 20.0), rw_result["white_fit_tau_s"]


def test_rate_random_walk_recovered_within_30_percent(rw_result):
    k = np.array(rw_result["rate_random_walk_rad_s2_sqrt_hz"])
    assert rw_result["rw_status"] == ["fit"] * 3
    # On 4 h the +1/2 region 15-600 s has a best point with edf ~ 900 (~200 after removing the white
    # line at the crossing); over seeds 0-11 the error was 3.7 % rms, 12 % at worst; 30 % is required.
    np.testing.assert_allclose(k, RW_GYRO.bias_rw_rad_s2_sqrt_hz, rtol=0.30)


def test_bias_instability_is_the_minimum_over_0_664(rw_result):
    # No flicker in the simulator: the minimum is where the lines cross, sigma_min^2 = 2 N K / sqrt(3).
    n, k = N_MPU, RW_GYRO.bias_rw_rad_s2_sqrt_hz
    b_expected = math.sqrt(2.0 * n * k / math.sqrt(3.0)) / BI_FACTOR
    # the minimum at ~15 s has edf ~ 1e3 (sigma to ~2 %); seeds 0-11: 1.6 % rms, 3.4 % worst -> 15 %
    np.testing.assert_allclose(rw_result["bias_instability_rad_s"], b_expected, rtol=0.15)
    np.testing.assert_allclose(rw_result["bias_instability_tau_s"], math.sqrt(3.0) * n / k, rtol=0.5)
    assert rw_result["bi_status"] == ["minimum"] * 3


def test_intervals_bracket_the_estimates(rw_result):
    for key in ("noise_density", "rate_random_walk", "bias_instability"):
        unit = {"noise_density": "rad_s_sqrt_hz", "rate_random_walk": "rad_s2_sqrt_hz",
                "bias_instability": "rad_s"}[key]
        vals = rw_result[f"{key}_{unit}"]
        for v, (lo, hi) in zip(vals, rw_result[f"{key}_ci_{unit}"]):
            assert 0 < lo < v < hi, (key, lo, v, hi)


def test_white_noise_only_shows_the_minus_half_slope(white_result):
    # the free-slope fit over the selected region of a pure white-noise log: -1/2 within 0.05
    # (its statistical std over ~5 decades at edf >= 100 is < 0.005)
    np.testing.assert_allclose(white_result["white_fit_slope"], -0.5, atol=0.05)
    np.testing.assert_allclose(white_result["noise_density_rad_s_sqrt_hz"], N_MPU, rtol=0.10)
    # no walk in the data: no +1/2 region may be "found", the walk is only bounded from above
    assert white_result["rw_status"] == ["upper-bound"] * 3
    assert white_result["bi_status"] == ["upper-bound"] * 3


# ----------------------------------------------------------------------------- gyro: the thesis's drift

def test_drift_over_the_record_matches_the_configured_bias(thesis_gyro, thesis_sim):
    res, _ = thesis_gyro
    drift_deg_h = np.array(res["drift_deg_h"])
    # one hour: the accumulated angle per hour is the accumulated angle itself
    np.testing.assert_allclose(drift_deg_h, res["drift_angle_deg"], rtol=1e-12)
    # the record's mean rate departs from the turn-on bias by the mean of the white noise (N/sqrt(T))
    # and of the random walk started at zero (K sqrt(T/3)); 3 sigma of both
    n, k, t = THESIS_GYRO.noise_density_rad_s_sqrt_hz, THESIS_GYRO.bias_rw_rad_s2_sqrt_hz, THESIS_S
    bound_deg_h = 3.0 * math.sqrt(n**2 / t + k**2 * t / 3.0) * DEG_H_PER_RAD_S        # 21 deg/h
    configured_deg_h = THESIS_GYRO.turn_on_bias_body_rad_s * DEG_H_PER_RAD_S           # -33.85, -32.02, +30.74
    np.testing.assert_allclose(drift_deg_h, configured_deg_h, rtol=0, atol=bound_deg_h)
    # against the bias the record actually had (truth), only the white noise is left: 3 N / sqrt(T)
    # (0.9 deg/h; the quantisation's LSB/sqrt(12 f) adds 0.1 % in quadrature)
    true_mean_deg_h = thesis_sim.truth.gyro_bias_body_rad_s.mean(axis=0) * DEG_H_PER_RAD_S
    np.testing.assert_allclose(drift_deg_h, true_mean_deg_h, rtol=0,
                               atol=3.0 * n / math.sqrt(t) * DEG_H_PER_RAD_S)
    # the drift figure and the mean bias differ only by the trapezoid's half end weights
    np.testing.assert_allclose(drift_deg_h, res["bias_deg_h"], rtol=0, atol=1e-3)
    np.testing.assert_allclose(np.array(res["bias_rad_s"]) / RAD_S_PER_DEG_H, res["bias_deg_h"], rtol=1e-12)


def test_one_hour_at_100_hz_is_fast(thesis_gyro):
    _, elapsed_s = thesis_gyro
    # the thesis command characterises a 1 h, 100 Hz, 3-axis log; measured ~0.6 s on 2 cores
    assert elapsed_s < 10.0, f"characterize took {elapsed_s:.1f} s"


def test_quantised_dlpf_gyro_still_gives_the_datasheet_density(thesis_gyro):
    res, _ = thesis_gyro
    # 16-bit quantisation (LSB 1/131 deg/s) and the DLPF leave the low-frequency density unchanged
    np.testing.assert_allclose(res["noise_density_rad_s_sqrt_hz"], N_MPU, rtol=0.10)


def test_result_is_json_and_prints(thesis_gyro, thesis_mag):
    res, _ = thesis_gyro
    back = json.loads(json.dumps(res))
    assert len(back["allan_tau_s"]) >= 30 and len(back["allan_adev_rad_s"]) == 3
    assert all(len(a) == len(back["allan_tau_s"]) for a in back["allan_adev_rad_s"])
    text = format_characterization(res)
    assert "angle random walk" in text and "drift over record [deg/h]" in text
    rows = characterize_cli_rows(thesis_mag)
    assert all(isinstance(a, str) and isinstance(b, str) for a, b in rows)
    assert any(a.startswith("per-sample sigma") for a, _ in rows)


def test_plot_is_written(thesis_sim, tmp_path):
    path = tmp_path / "allan_gyro.png"
    res = characterize(thesis_sim, plot_path=path)
    assert res["plot_path"] == str(path)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(data) > 20_000, len(data)           # an 880 x 660 plot with curves, not an empty canvas


# ----------------------------------------------------------------------------- magnetometer

def test_magnetometer_recovers_the_per_sample_sigma(thesis_mag):
    # HMC5883L: 200 nT white noise, rounded to 91.7 nT counts: the samples' sigma is
    # sqrt(200^2 + LSB^2 / 12) = 201.7 nT (what config_from_profiles gives the estimator)
    sigma_T = math.sqrt(HMC5883L.noise_sigma_T**2 + HMC5883L.lsb_T**2 / 12.0)
    # 36 000 samples: the std's relative std is 1/sqrt(2 n) = 0.4 %; 10 % is the requirement
    np.testing.assert_allclose(thesis_mag["noise_sigma_T"], sigma_T, rtol=0.10)
    # white noise: density = sigma / sqrt(rate) (the Kalibr convention, sigma_d = sigma_c sqrt(f))
    np.testing.assert_allclose(thesis_mag["noise_density_T_sqrt_hz"], sigma_T / math.sqrt(10.0), rtol=0.10)
    assert thesis_mag["channel"] == "mag" and "drift_deg_h" not in thesis_mag


# ----------------------------------------------------------------------------- the noise file

def test_noise_file_round_trip_and_use(thesis_gyro, thesis_mag, tmp_path):
    gyro, _ = thesis_gyro
    path = tmp_path / "mpu6050.noise.yaml"
    write_noise_file(path, [gyro, thesis_mag])
    assert not [p for p in tmp_path.iterdir() if p.name != path.name]     # no temporary left behind
    model = read_noise_file(path)
    # floats are written as repr: the round trip is exact
    assert model.gyro_noise_density_per_axis_rad_s_sqrt_hz == tuple(gyro["noise_density_rad_s_sqrt_hz"])
    assert model.gyro_noise_density_rad_s_sqrt_hz == pytest.approx(np.mean(gyro["noise_density_rad_s_sqrt_hz"]),
                                                                    rel=1e-15)
    assert model.gyro_random_walk_per_axis_rad_s2_sqrt_hz == tuple(gyro["rate_random_walk_rad_s2_sqrt_hz"])
    assert model.gyro_random_walk_status == tuple(gyro["rw_status"])
    assert model.gyro_bias_rad_s == tuple(gyro["bias_rad_s"])
    assert model.gyro_drift_deg_h == tuple(gyro["drift_deg_h"])
    assert model.gyro_rate_hz == gyro["rate_hz"]
    assert model.mag_noise_sigma_per_axis_T == tuple(thesis_mag["noise_sigma_T"])
    assert model.mag_noise_sigma_T == pytest.approx(np.mean(thesis_mag["noise_sigma_T"]), rel=1e-15)

    over = model.to_config_overrides()
    assert set(over) == {"gyro_noise_density_rad_s_sqrt_hz", "gyro_bias_rw_rad_s2_sqrt_hz", "mag_sigma_T"}
    cfg = EstimatorConfig(frame="ned").replace(**over)
    assert cfg.gyro_noise_density_rad_s_sqrt_hz == model.gyro_noise_density_rad_s_sqrt_hz
    assert cfg.mag_sigma_T == model.mag_noise_sigma_T

    gyro_p = model.apply_to_gyro_profile(MPU6050)
    assert gyro_p.name == "mpu6050+mpu6050.noise"
    assert gyro_p.noise_density_rad_s_sqrt_hz == model.gyro_noise_density_rad_s_sqrt_hz
    assert gyro_p.bias_rw_rad_s2_sqrt_hz == model.gyro_random_walk_rad_s2_sqrt_hz
    np.testing.assert_array_equal(gyro_p.turn_on_bias_body_rad_s, model.gyro_bias_rad_s)
    assert gyro_p.lowpass_hz == MPU6050.lowpass_hz and gyro_p.quantize     # the part's filter and ADC stay
    mag_p = model.apply_to_mag_profile(HMC5883L)
    # the simulator adds LSB^2/12 back: the simulated samples' sigma is the measured one
    assert math.sqrt(mag_p.noise_sigma_T**2 + HMC5883L.lsb_T**2 / 12.0) == pytest.approx(model.mag_noise_sigma_T,
                                                                                         rel=1e-12)


def test_characterised_sensor_simulates_back_to_the_same_numbers(thesis_gyro, thesis_mag, tmp_path):
    gyro, _ = thesis_gyro
    path = tmp_path / "unit7.yaml"
    write_noise_file(path, [gyro, thesis_mag])
    model = read_noise_file(path)
    m2 = simulate("lab-static", duration_s=1800.0, seed=21, gyro_profile=model.apply_to_gyro_profile(THESIS_GYRO),
                  mag_profile=model.apply_to_mag_profile(HMC5883L))
    g2, mag2 = characterize(m2), characterize(m2, channel="mag")
    # same sensor model, new noise draw: the density again to ~1 % (DLPF bias) and sigma to 0.5 % (1/sqrt(2n))
    np.testing.assert_allclose(np.mean(g2["noise_density_rad_s_sqrt_hz"]), model.gyro_noise_density_rad_s_sqrt_hz,
                               rtol=0.05)
    np.testing.assert_allclose(np.mean(mag2["noise_sigma_T"]), model.mag_noise_sigma_T, rtol=0.03)


def test_kalibr_imu_yaml_reads_as_a_noise_file(tmp_path):
    # the format of Kalibr's imu.yaml (wiki "YAML formats"), comments and all
    path = tmp_path / "imu.yaml"
    path.write_text("#Accelerometers\n"
                    "accelerometer_noise_density: 1.86e-03   #Noise density (continuous-time)\n"
                    "accelerometer_random_walk:   4.33e-04   #Bias random walk\n"
                    "#Gyroscopes\n"
                    "gyroscope_noise_density:     1.87e-04   #Noise density (continuous-time)\n"
                    "gyroscope_random_walk:       2.66e-05   #Bias random walk\n"
                    "rostopic:                    /imu0      #the IMU ROS topic\n"
                    "update_rate:                 200.0      #Hz (for discretization of the values above)\n")
    model = read_noise_file(path)
    assert model.gyro_noise_density_rad_s_sqrt_hz == 1.87e-4
    assert model.gyro_random_walk_rad_s2_sqrt_hz == 2.66e-5
    assert model.accel_noise_density_m_s2_sqrt_hz == 1.86e-3
    assert model.gyro_rate_hz == 200.0 and model.mag_noise_sigma_T is None
    assert model.to_config_overrides() == {"gyro_noise_density_rad_s_sqrt_hz": 1.87e-4,
                                           "gyro_bias_rw_rad_s2_sqrt_hz": 2.66e-5}
    assert model.apply_to_gyro_profile(MPU6050).accel_noise_density_m_s2_sqrt_hz == 1.86e-3
    with pytest.raises(ConfigError, match=r"imu\.yaml.*magnetometer_noise_sigma_T"):
        model.apply_to_mag_profile(HMC5883L)


@pytest.mark.parametrize("text, match", [
    ("- 1\n- 2\n", r"expected a mapping of keys to values, got list"),
    ("gyroscope_noise_density: [1, 2\n", r"expected YAML, got a syntax error at line 2"),
    ("gyroscope_noise_densty: 1.0e-4\n", r"unknown key 'gyroscope_noise_densty' \(did you mean "
                                         r"'gyroscope_noise_density'\?\)"),
    ("gyroscope_noise_density: -1.0e-4\n", r"key 'gyroscope_noise_density': expected a finite number > 0 "
                                           r"\[rad/s/sqrt\(Hz\)\], got -0.0001"),
    ("gyroscope_noise_density: fast\n", r"key 'gyroscope_noise_density': expected a finite number > 0.*got 'fast'"),
    ("gyroscope_noise_density: true\n", r"key 'gyroscope_noise_density': expected a finite number > 0.*got True"),
    ("gyroscope_noise_density: 1.0e-4\ngyroscope_bias_rad_s: [1.0, 2.0]\n",
     r"key 'gyroscope_bias_rad_s': expected a list of 3 finite numbers \[rad/s\] \(x, y, z\), got \[1.0, 2.0\]"),
    ("gyroscope_noise_density: 1.0e-4\ngyroscope_random_walk_status: [fit, fit, maybe]\n",
     r"key 'gyroscope_random_walk_status': expected 3 of \['fit', 'upper-bound'\]"),
    ("update_rate: 100.0\n", r"expected at least one noise value"),
    ("format: other/2\ngyroscope_noise_density: 1.0e-4\n", r"key 'format': expected 'fusion-noise/1', got 'other/2'"),
])
def test_malformed_noise_file_names_file_key_expected_and_got(tmp_path, text, match):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=r"noise file .*bad\.yaml: " + match):
        read_noise_file(path)


def test_missing_noise_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match=r"noise file .*absent\.yaml: expected a readable UTF-8 YAML file, "
                                          r"got FileNotFoundError"):
        read_noise_file(tmp_path / "absent.yaml")


def test_writer_refuses_what_is_not_a_result(tmp_path):
    with pytest.raises(ConfigError, match=r"expected characterize results with channel 'gyro' or 'mag'"):
        write_noise_file(tmp_path / "n.yaml", {"channel": "accel"})
    with pytest.raises(ConfigError, match=r"expected an existing output folder"):
        write_noise_file(tmp_path / "nope" / "n.yaml", {"channel": "mag", "rate_hz": 10.0,
                                                         "noise_density_T_sqrt_hz": [1e-8] * 3,
                                                         "noise_sigma_T": [2e-7] * 3})


def test_characterize_rejects_bad_input(thesis_sim):
    with pytest.raises(ConfigError, match=r"channel: expected one of \('gyro', 'mag'\), got 'accel'"):
        characterize(thesis_sim, channel="accel")
    short = dataclasses.replace(thesis_sim, gyro_t_ns=thesis_sim.gyro_t_ns[:50],
                                omega_body_rad_s=thesis_sim.omega_body_rad_s[:50],
                                accel_body_m_s2=None)
    with pytest.raises(ConfigError, match=r"expected a static log of at least 100 finite samples, got 50"):
        characterize(short)


def test_a_specified_noise_model_round_trips_through_its_file(tmp_path):
    # a simulator's true sensor (benchmarks/basilisk_log.py) written as a noise file reads back exactly
    # (floats as repr), with only the values it has; a model without one noise value is refused
    nm = NoiseModel(source="spec", gyro_sensor="unfiltered MEMS", gyro_rate_hz=100.0,
                    gyro_noise_density_rad_s_sqrt_hz=1.7453292519943296e-4, gyro_random_walk_rad_s2_sqrt_hz=4e-6,
                    gyro_bias_rad_s=(8.7e-4, -1.2e-3, 5.2e-4), mag_rate_hz=10.0, mag_noise_sigma_T=1.2e-7)
    write_noise_model(tmp_path / "spec.yaml", nm)
    back = read_noise_file(tmp_path / "spec.yaml")
    assert dataclasses.replace(back, path="") == nm
    assert "not measured here" in (tmp_path / "spec.yaml").read_text()
    with pytest.raises(ConfigError, match=r"expected a NoiseModel with at least one noise value, got none"):
        write_noise_model(tmp_path / "empty.yaml", NoiseModel(source="nothing", gyro_sensor="x"))


def test_noise_model_is_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        NoiseModel().gyro_rate_hz = 1.0


def test_magnetometer_rows_with_nan_are_dropped_and_counted(thesis_sim):
    b = thesis_sim.b_body_T.copy()
    b[100:110, 1] = np.nan                  # "not measured" components (the log contract)
    res = characterize(dataclasses.replace(thesis_sim, b_body_T=b), channel="mag")
    assert res["n_dropped"] == 10 and res["n_samples"] == len(b) - 10
    assert np.all(np.isfinite(res["noise_sigma_T"]))
