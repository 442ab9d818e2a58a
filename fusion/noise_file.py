"""The noise model a noise file holds (``NoiseModel``), so that ``fusion run --noise`` (the estimator) and
``fusion simulate --noise`` (the simulator) use the same numbers: its overrides of the estimator
configuration and of the simulator's sensor profiles.

The file format (keys, units, Kalibr's names and conventions, strict reading, atomic writing) is
``logs.noise_yaml``; ``read_noise_file`` gives its fields as a ``NoiseModel``.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from fusion.errors import ConfigError
from logs.noise_yaml import read_noise_fields

Vec3 = tuple[float, float, float]



@dataclass(frozen=True)
class NoiseModel:
    """A noise file's content, SI units in the names; absent values are None."""

    path: str = ""
    source: str = ""
    gyro_sensor: str = ""
    gyro_rate_hz: Optional[float] = None
    gyro_noise_density_rad_s_sqrt_hz: Optional[float] = None
    gyro_random_walk_rad_s2_sqrt_hz: Optional[float] = None
    gyro_noise_density_per_axis_rad_s_sqrt_hz: Optional[Vec3] = None
    gyro_random_walk_per_axis_rad_s2_sqrt_hz: Optional[Vec3] = None
    gyro_random_walk_status: Optional[tuple[str, str, str]] = None
    gyro_bias_instability_rad_s: Optional[float] = None
    gyro_bias_instability_per_axis_rad_s: Optional[Vec3] = None
    gyro_bias_rad_s: Optional[Vec3] = None
    gyro_drift_deg_h: Optional[Vec3] = None
    accel_noise_density_m_s2_sqrt_hz: Optional[float] = None
    accel_random_walk_m_s3_sqrt_hz: Optional[float] = None
    mag_sensor: str = ""
    mag_rate_hz: Optional[float] = None
    mag_noise_density_T_sqrt_hz: Optional[float] = None
    mag_noise_density_per_axis_T_sqrt_hz: Optional[Vec3] = None
    mag_noise_sigma_T: Optional[float] = None
    mag_noise_sigma_per_axis_T: Optional[Vec3] = None

    @property
    def label(self) -> str:
        """A short name for profile names and messages: the file's stem, else 'noise'."""
        return Path(self.path).stem if self.path else "noise"

    def to_config_overrides(self) -> dict:
        """``EstimatorConfig`` field overrides for the values present: gyro noise density, gyro bias
        random walk, magnetometer per-sample sigma (the measured std, quantisation included: what the
        magnetometer factor sees)."""
        out = {}
        if self.gyro_noise_density_rad_s_sqrt_hz is not None:
            out["gyro_noise_density_rad_s_sqrt_hz"] = self.gyro_noise_density_rad_s_sqrt_hz
        if self.gyro_random_walk_rad_s2_sqrt_hz is not None:
            out["gyro_bias_rw_rad_s2_sqrt_hz"] = self.gyro_random_walk_rad_s2_sqrt_hz
        if self.mag_noise_sigma_T is not None:
            out["mag_sigma_T"] = self.mag_noise_sigma_T
        return out

    def apply_to_gyro_profile(self, profile):
        """A ``GyroProfile`` with this file's gyro noise density, rate random walk and mean bias (the
        turn-on bias; its run-to-run spread, the low-pass and the quantisation stay the profile's), and
        the accelerometer density when the file has one. Named ``<profile>+<file stem>``.

        The measured density includes the quantisation noise, which the profile adds again; for the
        MPU6050 at 100 Hz that is LSB / sqrt(12 f) = 3.8e-6 vs 8.7e-5 rad/s/sqrt(Hz), +0.1 % in
        quadrature, so it is not removed."""
        kw = {}
        if self.gyro_noise_density_rad_s_sqrt_hz is not None:
            kw["noise_density_rad_s_sqrt_hz"] = self.gyro_noise_density_rad_s_sqrt_hz
        if self.gyro_random_walk_rad_s2_sqrt_hz is not None:
            kw["bias_rw_rad_s2_sqrt_hz"] = self.gyro_random_walk_rad_s2_sqrt_hz
        if self.gyro_bias_rad_s is not None:
            kw["turn_on_bias_body_rad_s"] = list(self.gyro_bias_rad_s)
        if self.accel_noise_density_m_s2_sqrt_hz is not None:
            kw["accel_noise_density_m_s2_sqrt_hz"] = self.accel_noise_density_m_s2_sqrt_hz
        if not kw:
            raise ConfigError(f"noise file {self.path or '(model)'}: expected gyroscope values to apply to "
                              f"gyro profile {profile.name!r}, got none")
        return dataclasses.replace(profile, name=f"{profile.name}+{self.label}", **kw)

    def apply_to_mag_profile(self, profile):
        """A ``MagProfile`` whose per-sample noise reproduces this file's measured sigma: with a
        quantising profile the rounding's LSB^2 / 12 is taken out first, since the simulator adds it
        back (so characterise -> simulate -> characterise returns the same sigma)."""
        if self.mag_noise_sigma_T is None:
            raise ConfigError(f"noise file {self.path or '(model)'}: expected magnetometer_noise_sigma_T to "
                              f"apply to magnetometer profile {profile.name!r}, got none")
        var_T2 = self.mag_noise_sigma_T ** 2
        if profile.quantize:
            var_T2 = max(var_T2 - profile.lsb_T ** 2 / 12.0, 0.0)
        return dataclasses.replace(profile, name=f"{profile.name}+{self.label}", noise_sigma_T=math.sqrt(var_T2))



def read_noise_file(path) -> NoiseModel:
    """The noise file at ``path`` (ours or a Kalibr ``imu.yaml``; read and validated by
    ``logs.noise_yaml``) as a ``NoiseModel``."""
    return NoiseModel(**read_noise_fields(path))
