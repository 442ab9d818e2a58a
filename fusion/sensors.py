"""Sensor profiles: what a gyro (with its accelerometer) and a magnetometer are, from their datasheets
(frozen dataclasses, SI units, the source beside each value), the catalog of named profiles, and the
gyro low-pass's group delay.

The simulator (``fusion.simulate.sensor_models``) turns truth into measurements with these profiles;
the estimators (``fusion.estimators``) take their noise model and gyro delay from them. Both import
this module and it imports neither (issue 15: the estimators never import the simulator).

The low-pass delays the rate a gyro reports by the filter's DC group delay (2nd-order Butterworth at
5 Hz: 45 ms; the MPU6050 datasheet quotes 19.0 ms for DLPF_CFG = 6, whose internal design is not
published): ``lowpass_design`` is the one filter the simulator applies and ``lowpass_delay_s`` the delay
the estimators remove from the gyro stamps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Optional

import numpy as np

from fusion.constants import G0_M_S2
from fusion.errors import ConfigError
from fusion.units import DEG2RAD, RAD_S_PER_DEG_H, T_PER_GAUSS


def readonly_array(x, shape, name) -> np.ndarray:
    """``x`` as a read-only float array of ``shape`` with finite values (ConfigError otherwise)."""
    a = np.array(x, dtype=float)
    if a.shape != shape:
        raise ConfigError(f"{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{name}: expected finite values, got {a.tolist()}")
    a.setflags(write=False)
    return a


def _check_nonneg(profile, names):
    for nm in names:
        v = getattr(profile, nm)
        if not (v >= 0.0):      # also rejects NaN
            raise ConfigError(f"{type(profile).__name__} {profile.name!r}: {nm} must be >= 0, got {v!r}")


@dataclass(frozen=True, eq=False)
class GyroProfile:
    """A rate gyro (and the accelerometer on the same chip). All values SI: rad/s, s, Hz, m/s^2."""

    name: str
    noise_density_rad_s_sqrt_hz: float          # white rate noise PSD^(1/2)  (ARW = this, in rad/sqrt(s))
    bias_rw_rad_s2_sqrt_hz: float               # rate random walk density, rad/s/sqrt(s)
    turn_on_bias_body_rad_s: np.ndarray         # (3,) mean turn-on bias
    turn_on_bias_sigma_rad_s: float             # run-to-run spread drawn around the mean (seeded)
    bias_prior_sigma_rad_s: float               # what an estimator should assume it does NOT know
    range_rad_s: float                          # full scale (saturation when not quantising)
    lsb_rad_s: float                            # one count
    bits: int                                   # ADC word length (signed)
    lowpass_hz: Optional[float]                 # digital low-pass cut-off, None = no filter
    quantize: bool
    lowpass_order: int = 2
    accel_noise_density_m_s2_sqrt_hz: float = 0.0   # accelerometer white noise (same chip)
    # the calibration priors an estimator should assume (factors/gyro_calibration.py), 1 sigma; None: the
    # datasheet gives none (the estimator uses its unknown-sensor default)
    scale_error_sigma: Optional[float] = None       # scale-factor error, fraction
    misalignment_sigma_rad: Optional[float] = None  # cross-axis sensitivity / axis misalignment, rad
    # the simulator's truth (not read by the estimators): the sensed rate is sensitivity @ omega_true, a
    # unit with scale-factor errors on the diagonal and cross-axis terms off it (identity: a perfect triad)
    sensitivity: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self):
        object.__setattr__(self, "turn_on_bias_body_rad_s",
                           readonly_array(self.turn_on_bias_body_rad_s, (3,), "turn_on_bias_body_rad_s"))
        object.__setattr__(self, "sensitivity", readonly_array(self.sensitivity, (3, 3), "sensitivity"))
        if abs(np.linalg.det(self.sensitivity)) < 1e-6:
            raise ConfigError(f"gyro profile {self.name!r}: sensitivity must be invertible, got "
                              f"{self.sensitivity.tolist()}")
        for nm in ("scale_error_sigma", "misalignment_sigma_rad"):
            v = getattr(self, nm)
            if v is not None and not (v > 0.0 and math.isfinite(v)):
                raise ConfigError(f"gyro profile {self.name!r}: {nm} must be > 0 or None, got {v!r}")
        _check_nonneg(self, ("noise_density_rad_s_sqrt_hz", "bias_rw_rad_s2_sqrt_hz",
                             "turn_on_bias_sigma_rad_s", "bias_prior_sigma_rad_s",
                             "accel_noise_density_m_s2_sqrt_hz"))
        if not self.range_rad_s > 0.0:
            raise ConfigError(f"gyro profile {self.name!r}: range_rad_s must be > 0, got {self.range_rad_s!r}")
        if self.quantize and not (self.lsb_rad_s > 0.0 and int(self.bits) >= 2):
            raise ConfigError(f"gyro profile {self.name!r}: quantising needs lsb_rad_s > 0 and bits >= 2, "
                              f"got {self.lsb_rad_s!r}, {self.bits!r}")
        if self.lowpass_hz is not None and not self.lowpass_hz > 0.0:
            raise ConfigError(f"gyro profile {self.name!r}: lowpass_hz must be > 0 or None, got {self.lowpass_hz!r}")
        if int(self.lowpass_order) < 1:
            raise ConfigError(f"gyro profile {self.name!r}: lowpass_order must be >= 1, got {self.lowpass_order!r}")

    def white_noise_sigma_rad_s(self, rate_hz: float) -> float:
        """Per-sample std of the white noise before the low-pass: noise_density * sqrt(rate)."""
        return self.noise_density_rad_s_sqrt_hz * math.sqrt(rate_hz)

    def as_record(self) -> dict[str, str]:
        return _record(self)


@dataclass(frozen=True, eq=False)
class MagProfile:
    """A 3-axis magnetometer. All values SI (tesla)."""

    name: str
    noise_sigma_T: float                        # per-sample white noise std
    lsb_T: float                                # one count
    range_T: float                              # full scale (saturation when not quantising)
    bits: int                                   # ADC word length (signed)
    quantize: bool
    hard_iron_T: np.ndarray = field(default_factory=lambda: np.zeros(3))   # (3,) additive offset
    soft_iron: np.ndarray = field(default_factory=lambda: np.eye(3))       # (3, 3) scale/misalignment

    def __post_init__(self):
        object.__setattr__(self, "hard_iron_T", readonly_array(self.hard_iron_T, (3,), "hard_iron_T"))
        object.__setattr__(self, "soft_iron", readonly_array(self.soft_iron, (3, 3), "soft_iron"))
        _check_nonneg(self, ("noise_sigma_T",))
        if not self.range_T > 0.0:
            raise ConfigError(f"mag profile {self.name!r}: range_T must be > 0, got {self.range_T!r}")
        if self.quantize and not (self.lsb_T > 0.0 and int(self.bits) >= 2):
            raise ConfigError(f"mag profile {self.name!r}: quantising needs lsb_T > 0 and bits >= 2, "
                              f"got {self.lsb_T!r}, {self.bits!r}")
        if abs(np.linalg.det(self.soft_iron)) < 1e-6:
            raise ConfigError(f"mag profile {self.name!r}: soft_iron must be invertible, got {self.soft_iron.tolist()}")

    def as_record(self) -> dict[str, str]:
        return _record(self)


def _record(profile) -> dict[str, str]:
    out = {}
    for f in fields(profile):
        v = getattr(profile, f.name)
        if isinstance(v, str):
            out[f.name] = v
        elif isinstance(v, np.ndarray):
            out[f.name] = repr(v.tolist())
        else:
            out[f.name] = repr(v)
    return out


# ----------------------------------------------------------------------------- the registries

MPU6050 = GyroProfile(
    name="mpu6050",
    # InvenSense PS-MPU-6000A rev 3.4, table 6.1: rate noise spectral density 0.005 deg/s/sqrt(Hz)
    # at 10 Hz (= ARW 0.3 deg/sqrt(h); total RMS noise 0.05 deg/s over 100 Hz checks out).
    noise_density_rad_s_sqrt_hz=0.005 * DEG2RAD,
    # Not in the datasheet. Allan-variance reports for MPU6050 units put the bias instability at a few
    # deg/h (e.g. 0.0012 deg/s = 4.3 deg/h); a rate random walk K crossing that floor (Allan minimum
    # ~0.664 B ~ 1.4e-5 rad/s) at tau ~ 300-1000 s gives K = 0.664 B sqrt(3 / tau) ~ 0.8-1.4e-6.
    # 1e-6 rad/s/sqrt(s) (~12 deg/h drift, 1 sigma, over one hour) keeps the bias near the thesis's
    # hour-long static measurement; the 1e-5 of a Kalibr-style tuned value would wander 120 deg/h an
    # hour, four times the measured bias itself.
    bias_rw_rad_s2_sqrt_hz=1.0e-6,
    # The thesis's static drift test (one hour at rest, after the firmware's offset calibration):
    # -33.85, -32.02, +30.74 deg/h on x, y, z.
    turn_on_bias_body_rad_s=np.array([-33.85, -32.02, 30.74]) * RAD_S_PER_DEG_H,
    # Run-to-run repeatability around that mean: a few deg/h (assumed; the datasheet gives none after
    # calibration). Each seed draws a different turn-on bias; truth records it.
    turn_on_bias_sigma_rad_s=3.0 * RAD_S_PER_DEG_H,
    # The estimator's prior on the bias. The datasheet's ZRO tolerance (+-20 deg/s initial, +-20 deg/s
    # over -40..85 C) describes an uncalibrated part; after the offset-register calibration the thesis
    # firmware performs, what remains is the measured ~30 deg/h plus its temperature drift (datasheet
    # ZRO variation +-20 deg/s over 125 C ~ 0.16 deg/s/C; a few C of warm-up gives ~0.1-0.3 deg/s).
    # 0.1 deg/s (360 deg/h) is an honest "calibrated once, then warmed up" ignorance: ten times the
    # measured bias, so it never pulls the estimate.
    bias_prior_sigma_rad_s=0.1 * DEG2RAD,
    # FS_SEL = 0: +-250 deg/s, 131 LSB/(deg/s), 16-bit two's complement (datasheet table 6.1).
    range_rad_s=250.0 * DEG2RAD,
    lsb_rad_s=DEG2RAD / 131.0,
    bits=16,
    # DLPF_CFG = 6 (register 26): gyro bandwidth 5 Hz, delay 19.0 ms, internal rate 1 kHz; the thesis
    # firmware selects it. Modelled as a 2nd-order Butterworth at the output rate (see module doc).
    lowpass_hz=5.0,
    quantize=True,
    lowpass_order=2,
    # Datasheet table 6.2: accelerometer power spectral density 400 ug/sqrt(Hz).
    accel_noise_density_m_s2_sqrt_hz=400e-6 * G0_M_S2,
    # Datasheet table 6.1: sensitivity scale factor tolerance +-3 % at 25 C, cross-axis sensitivity
    # +-2 %; taken as 2-sigma bounds: 1.5 % and 1 % (0.01 rad).
    scale_error_sigma=0.015,
    misalignment_sigma_rad=0.01,
)

IDEAL_GYRO = GyroProfile(
    name="ideal", noise_density_rad_s_sqrt_hz=0.0, bias_rw_rad_s2_sqrt_hz=0.0,
    turn_on_bias_body_rad_s=np.zeros(3), turn_on_bias_sigma_rad_s=0.0,
    bias_prior_sigma_rad_s=0.1 * DEG2RAD, range_rad_s=math.inf, lsb_rad_s=0.0, bits=0,
    lowpass_hz=None, quantize=False, accel_noise_density_m_s2_sqrt_hz=0.0)

HMC5883L = MagProfile(
    name="hmc5883l",
    # Honeywell HMC5883L datasheet (rev E), table "Specifications": noise floor 2 milli-gauss
    # (std of 100 samples, GN = 0, no averaging) = 200 nT.
    noise_sigma_T=2e-3 * T_PER_GAUSS,
    # Configuration register B default 0x20 (GN = 001): 1090 LSB/gauss -> 0.917 mG = 91.7 nT per count,
    # recommended sensor field range +-1.3 Ga.
    lsb_T=T_PER_GAUSS / 1090.0,
    range_T=1.3 * T_PER_GAUSS,
    # 12-bit ADC: data output registers span 0xF800..0x07FF (-2048..2047); on overflow the chip writes
    # -4096, modelled here as clipping to the signed 12-bit range (and counted).
    bits=12,
    quantize=True,
)

IDEAL_MAG = MagProfile(name="ideal", noise_sigma_T=0.0, lsb_T=0.0, range_T=math.inf, bits=0, quantize=False)

# ---- sensors that are not the thesis's (issue #16: logs from sensors the estimator has never seen)

BMI160 = GyroProfile(
    name="bmi160",
    # Phone-grade MEMS IMU. Bosch Sensortec BST-BMI160-DS000-07 (rev 0.8, Feb 2015), table 1
    # "Electrical parameter specification": gyroscope output noise density 0.007 deg/s/sqrt(Hz).
    noise_density_rad_s_sqrt_hz=0.007 * DEG2RAD,
    # Not in the datasheet. Consumer MEMS gyros show Allan bias instabilities of ~10 deg/h
    # (B ~ 4.8e-5 rad/s); a rate random walk crossing that floor at tau ~ 100 s gives
    # K = 0.664 B sqrt(3 / tau) ~ 5.6e-6 rad/s/sqrt(s). Assumed: 5e-6.
    bias_rw_rad_s2_sqrt_hz=5.0e-6,
    # The datasheet's zero-rate offset is +-3 deg/s (TA = 25 C, after fast offset compensation); a
    # phone's OS calibrates further. What is left at turn-on: ~0.5 deg/s per axis (issue #16), drawn
    # per seed around zero.
    turn_on_bias_body_rad_s=np.zeros(3),
    turn_on_bias_sigma_rad_s=0.5 * DEG2RAD,
    # twice the run-to-run spread, so the prior never pulls a 2-sigma turn-on bias
    bias_prior_sigma_rad_s=1.0 * DEG2RAD,
    # Range +-2000 deg/s, sensitivity 16.4 LSB/(deg/s), 16-bit (datasheet table 1): an arm swing
    # (300-500 deg/s) stays far inside it.
    range_rad_s=2000.0 * DEG2RAD,
    lsb_rad_s=DEG2RAD / 16.4,
    bits=16,
    # Datasheet sec. 2.4.2 (gyroscope data processing), normal filter mode: 3 dB cut-off 74.6 Hz at
    # ODR 200 Hz (a 2nd-order Butterworth here: ~3 ms group delay at DC). It needs a sample rate
    # above 166 Hz; at ODR 400 Hz the chip's own cut-off would be 136.6 Hz (not modelled).
    lowpass_hz=74.6,
    quantize=True,
    lowpass_order=2,
    # Datasheet table 1: accelerometer output noise density 180 ug/sqrt(Hz) (normal mode).
    accel_noise_density_m_s2_sqrt_hz=180e-6 * G0_M_S2,
    # Not taken from the datasheet here (assumed, consumer MEMS class): scale 1 %, cross-axis 1 % (0.01 rad).
    scale_error_sigma=0.01,
    misalignment_sigma_rad=0.01,
)

FOG_TACTICAL = GyroProfile(
    name="fog-tactical",
    # A tactical / navigation-grade interferometric fibre-optic gyro with the numbers of issue #16:
    # ARW 0.002 deg/sqrt(h) = 0.002 / 60 deg/s/sqrt(Hz) (for scale: KVH's DSP-1760 datasheet quotes
    # ARW <= 0.012 deg/sqrt(h) and bias instability <= 0.05 deg/h; this one is six times quieter).
    noise_density_rad_s_sqrt_hz=0.002 / 60.0 * DEG2RAD,
    # Bias instability ~0.01-0.05 deg/h (issue #16): B = 0.03 deg/h = 1.45e-7 rad/s reached at
    # tau ~ 1000 s gives K = 0.664 B sqrt(3 / tau) ~ 5e-9 rad/s/sqrt(s).
    bias_rw_rad_s2_sqrt_hz=5.0e-9,
    # Turn-on bias repeatability of a FOG of this class: ~0.5-1 deg/h (assumed: 1 deg/h, around zero).
    turn_on_bias_body_rad_s=np.zeros(3),
    turn_on_bias_sigma_rad_s=1.0 * RAD_S_PER_DEG_H,
    bias_prior_sigma_rad_s=5.0 * RAD_S_PER_DEG_H,
    # +-490 deg/s input range (DSP-1760 class); the digital output's resolution is far below its
    # noise (sub-microradian angle increments), so it is not quantised here.
    range_rad_s=490.0 * DEG2RAD,
    lsb_rad_s=0.0,
    bits=0,
    # the Sagnac phase is demodulated at kHz rates and averaged to the output rate: no low-pass
    # delay worth modelling at <= 1 kHz output
    lowpass_hz=None,
    quantize=False,
    # a bare FOG triad carries no accelerometer: specific force is passed through noise-free
    accel_noise_density_m_s2_sqrt_hz=0.0,
    # assumed for this class: scale factor known to ~100 ppm, axes to ~0.1 mrad after factory calibration
    scale_error_sigma=1e-4,
    misalignment_sigma_rad=1e-4,
)

MEMS_NODLPF = GyroProfile(
    name="mems-nodlpf",
    # An MPU-6000-class MEMS gyro read with its digital low-pass off: InvenSense PS-MPU-6000A rev 3.4,
    # register 26, DLPF_CFG = 0 gives a 256 Hz gyro bandwidth and 0.98 ms delay (below one sample at
    # <= 1 kHz: modelled as no filter, so no low-pass delay to remove). Noise density as the datasheet
    # (table 6.1): 0.005 deg/s/sqrt(Hz); without the DLPF the per-sample noise is the full
    # density * sqrt(rate).
    noise_density_rad_s_sqrt_hz=0.005 * DEG2RAD,
    # as the MPU6050 profile (Allan-variance reports for this die): 1e-6 rad/s/sqrt(s)
    bias_rw_rad_s2_sqrt_hz=1.0e-6,
    # No offset-register calibration after power-up beyond a short still average (assumed): a
    # 0.2 deg/s spread around zero, not the thesis's measured 30 deg/h.
    turn_on_bias_body_rad_s=np.zeros(3),
    turn_on_bias_sigma_rad_s=0.2 * DEG2RAD,
    bias_prior_sigma_rad_s=0.5 * DEG2RAD,
    # FS_SEL = 1: +-500 deg/s, 65.5 LSB/(deg/s), 16-bit (datasheet table 6.1).
    range_rad_s=500.0 * DEG2RAD,
    lsb_rad_s=DEG2RAD / 65.5,
    bits=16,
    lowpass_hz=None,
    quantize=True,
    # Datasheet table 6.2: accelerometer power spectral density 400 ug/sqrt(Hz).
    accel_noise_density_m_s2_sqrt_hz=400e-6 * G0_M_S2,
    # as the MPU6050 (same die, table 6.1): +-3 % scale, +-2 % cross-axis as 2-sigma bounds
    scale_error_sigma=0.015,
    misalignment_sigma_rad=0.01,
)

AK09911 = MagProfile(
    name="ak09911",
    # Phone-grade Hall-effect magnetometer. AKM AK09911 datasheet (MS1526-E-01, 2014/7), sec. 1
    # "Features": 14-bit output, sensitivity 0.6 uT/LSB (typ.); measurement range +-4900 uT (14-bit
    # two's complement -8190..8190 counts x 0.6 uT); continuous measurement modes up to 100 Hz.
    # The feature list gives no noise figure: its LSB dominates. Assumed: 0.4 uT per-sample white
    # noise, plus the LSB's 0.6 / sqrt(12) = 0.17 uT quantisation (what Android phones of this class show
    # at rest after the OS's hard-iron calibration, which is why hard and soft iron are left at identity).
    noise_sigma_T=0.4e-6,
    lsb_T=0.6e-6,
    range_T=4900e-6,
    bits=14,
    quantize=True,
)

GYRO_PROFILES: dict[str, GyroProfile] = {p.name: p for p in (MPU6050, IDEAL_GYRO, BMI160, FOG_TACTICAL,
                                                                MEMS_NODLPF)}
MAG_PROFILES: dict[str, MagProfile] = {p.name: p for p in (HMC5883L, IDEAL_MAG, AK09911)}


def get_gyro_profile(name) -> GyroProfile:
    """The gyro profile called ``name`` (a GyroProfile passes through)."""
    if isinstance(name, GyroProfile):
        return name
    try:
        return GYRO_PROFILES[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown gyro profile {name!r}; choose one of {sorted(GYRO_PROFILES)} "
                          f"or pass a GyroProfile") from None


def get_mag_profile(name) -> MagProfile:
    """The magnetometer profile called ``name`` (a MagProfile passes through)."""
    if isinstance(name, MagProfile):
        return name
    try:
        return MAG_PROFILES[name]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown magnetometer profile {name!r}; choose one of {sorted(MAG_PROFILES)} "
                          f"or pass a MagProfile") from None


# ----------------------------------------------------------------------------- the gyro's low-pass

def lowpass_design(cutoff_hz: float, order: int, rate_hz: float):
    """Butterworth (b, a) of a low-pass at ``cutoff_hz`` (``order``) sampled at ``rate_hz``."""
    from scipy import signal      # here, not at import: `fusion --help` reaches this module and must stay light
    return signal.butter(int(order), cutoff_hz, btype="low", fs=rate_hz)


def dc_group_delay_s(b, a, rate_hz: float) -> float:
    """A digital filter's group delay at DC, in seconds."""
    from scipy import signal
    _, gd_samples = signal.group_delay((b, a), w=[1e-9 * rate_hz], fs=rate_hz)
    return float(gd_samples[0]) / rate_hz


def butterworth_dc_delay_s(cutoff_hz: float, order: int, rate_hz: float) -> float:
    """DC group delay (s) of ``lowpass_design``'s filter, in closed form (the same number as
    ``dc_group_delay_s(*lowpass_design(...))`` to float64 round-off, tests/test_sensors.py).

    Why not scipy.signal here: importing it (it imports scipy.stats) costs ~0.45 s of CPU, a tenth of a
    whole `fusion run --estimator mekf` on an hour, for one number. The filter is scipy's ``butter``: the
    analog prototype's poles p_k = W exp(j theta_k), theta_k = pi (2k + n - 1) / (2n), k = 1..n, at the
    pre-warped cutoff W = 2 f_s tan(pi f_c / f_s), mapped by the bilinear transform z = (2 f_s + p) /
    (2 f_s - p), with n zeros at z = -1. At DC each pole adds Re(1 / (1 - z_k)) samples of group delay and
    each zero -1/2, and 1 / (1 - z_k) = 1/2 - f_s / p_k with Re(1 / p_k) = cos(theta_k) / W, so

        tau(0) = -f_s sum_k Re(1 / p_k) samples = sum_k sin((2k - 1) pi / (2n)) / (2 f_s tan(pi f_c / f_s)) s.

    (scipy's numerical group delay of (b, a) agrees to ~1e-15 relative at order 2 and loses digits at high
    order and low cutoff, e.g. 2.5e-6 relative at order 6, f_c / f_s = 0.005: this is the exact value.)
    """
    n = int(order)
    poles_sum = math.fsum(math.sin((2 * k - 1) * math.pi / (2 * n)) for k in range(1, n + 1))
    return poles_sum / (2.0 * rate_hz * math.tan(math.pi * cutoff_hz / rate_hz))


def lowpass_delay_s(profile: "GyroProfile", rate_hz: float) -> float:
    """DC group delay (s) of a gyro profile's low-pass at a sample rate (0 without one): what an
    estimator subtracts from the gyro stamps so that the integrated rate lines up with the magnetometer
    (``butterworth_dc_delay_s``: no scipy.signal import on the estimators' path)."""
    if profile.lowpass_hz is None or not profile.lowpass_hz < 0.45 * rate_hz:
        return 0.0
    return butterworth_dc_delay_s(profile.lowpass_hz, profile.lowpass_order, rate_hz)
