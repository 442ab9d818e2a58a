"""The sensor models that turn truth into measurements (the GTSAM ``ScenarioRunner`` half of H8), with
the profiles of ``fusion.sensors`` (datasheet values, SI units).

Gyro model, at the gyro sample times t_k (constant rate f = 1 / dt):

    bias_k      = bias_0 + sum_{j <= k} sigma_rw sqrt(dt_j) n_j        (rate random walk)
    raw_k       = omega_true_k + bias_k + noise_density sqrt(f) m_k     (white rate noise)
    filtered    = lowpass(raw)       Butterworth, order ``lowpass_order`` at ``lowpass_hz``, started at
                                     rest on raw_0 (no start-up transient)
    omega_meas  = lsb round(filtered / lsb), clipped to the signed ``bits`` range  (if ``quantize``)
                  otherwise clipped to +-``range_rad_s``

bias_0 = turn_on_bias_body_rad_s + turn_on_bias_sigma_rad_s * N(0, I3). n, m ~ N(0, I3), independent.

The low-pass acts on the true rate too: it delays it by the filter's group delay (2nd-order
Butterworth at 5 Hz: 45 ms at DC; the MPU6050 datasheet quotes 19.0 ms for DLPF_CFG = 6, whose internal
design is not published). The delay is returned, and ``simulate`` records it in
``Measurements.notes['gyro_lowpass_delay_s']``. The filter has unit DC gain, so the angle random walk
(the low-frequency noise density) and the bias are unchanged; only the per-sample noise std falls (to
noise_density * sqrt(equivalent noise bandwidth), ~0.012 deg/s for the 5 Hz filter).

Magnetometer model (HMC5883L-like), at the magnetometer times:

    b_meas = soft_iron @ b_true_body + hard_iron + noise_sigma * N(0, I3),  b_true_body = R_ref_body^T b_ref
    then lsb round(b_meas / lsb) clipped to the signed ``bits`` range (if ``quantize``), else +-range_T.

A phone's clock (``irregular_times_ns``): sample k at round(start + k / rate + jitter_k), jitter ~
N(0, (f / rate)^2) clipped to +-0.4 / rate, each sample dropped with a small probability: the stamps are the
true sampling instants (strictly increasing), irregular, with occasional gaps.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy import signal

from fusion.errors import ConfigError
from fusion.sensors import GyroProfile, MagProfile, dc_group_delay_s, lowpass_design


# ----------------------------------------------------------------------------- sensor models

@dataclass(frozen=True, eq=False)
class GyroOutput:
    omega_body_rad_s: np.ndarray          # (N, 3) measured
    bias_body_rad_s: np.ndarray           # (N, 3) true bias at the gyro times (before the low-pass)
    n_saturated: int                      # clipped sample-axis values
    lowpass_delay_s: float                # DC group delay of the low-pass (0 without one)


def _rate_hz(t_ns: np.ndarray, what: str) -> float:
    if len(t_ns) < 2:
        raise ConfigError(f"{what}: expected at least 2 samples, got {len(t_ns)}")
    dt_ns = np.diff(t_ns)
    if np.any(dt_ns <= 0):
        raise ConfigError(f"{what}: expected strictly increasing times")
    return 1e9 / float(np.median(dt_ns))


def _lowpass(x: np.ndarray, cutoff_hz: Optional[float], order: int, rate_hz: float, who: str):
    """Butterworth low-pass along axis 0, started in steady state at x[0]; returns (y, delay_s)."""
    if cutoff_hz is None:
        return x, 0.0
    if not cutoff_hz < 0.45 * rate_hz:
        raise ConfigError(f"{who}: low-pass at {cutoff_hz} Hz needs a sample rate above "
                          f"{cutoff_hz / 0.45:.3g} Hz, got {rate_hz:.6g} Hz; raise the rate or use a profile "
                          f"with lowpass_hz=None")
    b, a = lowpass_design(cutoff_hz, order, rate_hz)
    zi = signal.lfilter_zi(b, a)[:, None] * x[0][None, :]
    y, _ = signal.lfilter(b, a, x, axis=0, zi=zi)
    return y, dc_group_delay_s(b, a, rate_hz)


def _digitise(x: np.ndarray, quantize: bool, lsb: float, bits: int, full_scale: float):
    """Quantise to counts of ``lsb`` and clip to the signed ``bits`` range, or clip to +-full_scale."""
    if quantize:
        lo, hi = -(2 ** (int(bits) - 1)), 2 ** (int(bits) - 1) - 1
        counts = np.rint(x / lsb)
        n_sat = int(np.count_nonzero((counts < lo) | (counts > hi)))
        return np.clip(counts, lo, hi) * lsb, n_sat
    n_sat = int(np.count_nonzero(np.abs(x) > full_scale))
    return np.clip(x, -full_scale, full_scale), n_sat


def gyro_measure(profile: GyroProfile, t_ns: np.ndarray, omega_true_body_rad_s: np.ndarray,
                 rng: np.random.Generator) -> GyroOutput:
    """Corrupt a true body rate (N, 3) sampled at ``t_ns`` (int64) with ``profile``.

    Irregular stamps (the handheld scenario's phone clock): the per-sample white noise and the low-pass
    use the median rate (the chip samples on its own clock; the filter is applied to the sequence as
    sampled), the bias random walk uses the actual intervals.

    Random draws, in order, from two children of ``rng`` (bias, then noise) so that a longer run keeps
    the same turn-on bias.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    rate_hz = _rate_hz(t_ns, "gyro_t_ns")
    n = len(t_ns)
    rng_bias, rng_noise = rng.spawn(2)
    bias0 = profile.turn_on_bias_body_rad_s + profile.turn_on_bias_sigma_rad_s * rng_bias.standard_normal(3)
    dt_s = np.diff(t_ns) * 1e-9
    steps = rng_bias.standard_normal((n - 1, 3)) * (profile.bias_rw_rad_s2_sqrt_hz * np.sqrt(dt_s))[:, None]
    bias = np.vstack([bias0, bias0 + np.cumsum(steps, axis=0)])
    noise = rng_noise.standard_normal((n, 3)) * profile.white_noise_sigma_rad_s(rate_hz)
    raw = omega_true_body_rad_s + bias + noise
    filtered, delay_s = _lowpass(raw, profile.lowpass_hz, profile.lowpass_order, rate_hz,
                                 f"gyro profile {profile.name!r}")
    meas, n_sat = _digitise(filtered, profile.quantize, profile.lsb_rad_s, profile.bits, profile.range_rad_s)
    return GyroOutput(meas, bias, n_sat, delay_s)


def accel_measure(profile: GyroProfile, t_ns: np.ndarray, specific_force_body_m_s2: np.ndarray,
                  rng: np.random.Generator) -> np.ndarray:
    """Accelerometer: specific force + white noise (``accel_noise_density`` sqrt(rate)) through the
    same low-pass as the gyro (the MPU6050's DLPF filters both). No bias, no quantisation."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    rate_hz = _rate_hz(t_ns, "accel t_ns")
    noise = rng.standard_normal(specific_force_body_m_s2.shape) * (
        profile.accel_noise_density_m_s2_sqrt_hz * math.sqrt(rate_hz))
    y, _ = _lowpass(specific_force_body_m_s2 + noise, profile.lowpass_hz, profile.lowpass_order, rate_hz,
                    f"gyro profile {profile.name!r} (accelerometer)")
    return y


def mag_measure(profile: MagProfile, b_true_body_T: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Magnetometer: soft_iron @ b_true_body + hard_iron + noise, then quantise and saturate.

    Returns (b_meas_body_T (M, 3), number of clipped sample-axis values).
    """
    b = np.asarray(b_true_body_T, dtype=float) @ profile.soft_iron.T + profile.hard_iron_T
    b = b + profile.noise_sigma_T * rng.standard_normal(b.shape)
    return _digitise(b, profile.quantize, profile.lsb_T, profile.bits, profile.range_T)


# ----------------------------------------------------------------------------- a phone's clock

def irregular_times_ns(start_t_ns: int, duration_s: float, rate_hz: float, rng: np.random.Generator, *,
                       jitter_fraction: float = 0.1, drop_probability: float = 0.002) -> np.ndarray:
    """Sampling instants (int64 ns) at a nominal rate with Gaussian jitter (std ``jitter_fraction`` of a
    period, clipped to +-0.4 period, so the order is kept) and samples dropped with ``drop_probability``
    (the first is always kept)."""
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    period_s = 1.0 / rate_hz
    jitter = np.clip(rng.standard_normal(n) * jitter_fraction * period_s, -0.4 * period_s, 0.4 * period_s)
    keep = rng.random(n) >= drop_probability
    keep[0] = True
    t_s = np.arange(n) * period_s + jitter
    t_s[0] = max(t_s[0], 0.0)
    t_s = np.minimum(t_s, duration_s)
    t_ns = np.int64(start_t_ns) + np.rint(t_s[keep] * 1e9).astype(np.int64)
    if np.any(np.diff(t_ns) <= 0):          # cannot happen with the clip; checked, not assumed
        raise ConfigError(f"irregular clock at {rate_hz} Hz: stamps not strictly increasing")
    return t_ns
