"""The sensor models that turn truth into measurements (the GTSAM ``ScenarioRunner`` half of H8), with
the profiles of ``fusion.sensors`` (datasheet values, SI units).

Gyro model, at the gyro sample times t_k (constant rate f = 1 / dt):

    bias_k      = bias_0 + sum_{j <= k} sigma_rw sqrt(dt_j) n_j        (rate random walk)
    raw_k       = S omega_true_k + bias_k + noise_density sqrt(f) m_k   (white rate noise; S the profile's
                                                                         ``sensitivity``: scale / cross-axis)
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


def _check_lowpass(cutoff_hz: float, rate_hz: float, who: str) -> None:
    if not cutoff_hz < 0.45 * rate_hz:
        raise ConfigError(f"{who}: low-pass at {cutoff_hz} Hz needs a sample rate above "
                          f"{cutoff_hz / 0.45:.3g} Hz, got {rate_hz:.6g} Hz; raise the rate or use a profile "
                          f"with lowpass_hz=None")


def _lowpass(x: np.ndarray, cutoff_hz: Optional[float], order: int, rate_hz: float, who: str):
    """Butterworth low-pass along axis 0, started in steady state at x[0]; returns (y, delay_s)."""
    if cutoff_hz is None:
        return x, 0.0
    _check_lowpass(cutoff_hz, rate_hz, who)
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


class GyroModel:
    """The gyro model of the module docstring as a process: the bias random walk, the Butterworth
    low-pass (started at rest on the first raw sample) and the quantiser carry their state from one
    call of ``measure`` to the next, so a run measured in consecutive pieces gives bit for bit what
    one call on the whole run gives (``gyro_measure`` is that one call; the simulated orbit stream,
    ``fusion.simulate.orbit.orbit_blocks``, makes one call per block).

    Random draws, in order, from two children of ``rng`` (bias, then noise) so that a longer run keeps
    the same turn-on bias. ``rate_hz`` sets the per-sample white noise and the low-pass (the chip's
    own clock); the bias random walk uses the actual stamp intervals.
    """

    def __init__(self, profile: GyroProfile, rate_hz: float, rng: np.random.Generator):
        self.profile = profile
        self.rate_hz = float(rate_hz)
        self._rng_bias, self._rng_noise = rng.spawn(2)
        self.bias0_body_rad_s = (profile.turn_on_bias_body_rad_s
                                 + profile.turn_on_bias_sigma_rad_s * self._rng_bias.standard_normal(3))
        self._sigma_white_rad_s = profile.white_noise_sigma_rad_s(self.rate_hz)
        self._ba = None
        self.lowpass_delay_s = 0.0
        if profile.lowpass_hz is not None:
            _check_lowpass(profile.lowpass_hz, self.rate_hz, f"gyro profile {profile.name!r}")
            self._ba = lowpass_design(profile.lowpass_hz, profile.lowpass_order, self.rate_hz)
            self.lowpass_delay_s = dc_group_delay_s(*self._ba, self.rate_hz)
        self._zi = None
        # the bias walk: bias_k = bias_0 + S_k, S_k the running sum of the steps (kept as a sum, so
        # pieces add up in the same order as one cumulative sum over the whole run)
        self._last_t_ns: Optional[int] = None
        self._steps_sum = np.zeros(3)
        self._lookahead = None              # (t_ns, bias) of a sample drawn ahead by bias_at

    def bias_at(self, t_ns: np.ndarray) -> np.ndarray:
        """The true bias (N, 3) at strictly increasing stamps after the last one drawn (the first may
        repeat it: that sample's bias is returned again, not redrawn). ``measure`` calls it; a caller
        may also draw one sample ahead (truth interpolation across a block's end) and then measure
        from that sample on."""
        t_ns = np.asarray(t_ns, dtype=np.int64)
        out = np.empty((len(t_ns), 3))
        if not len(t_ns):
            return out
        k = 0
        if self._last_t_ns is not None and int(t_ns[0]) == self._last_t_ns:
            out[0] = self.bias0_body_rad_s + self._steps_sum
            k = 1
        elif self._last_t_ns is None:
            out[0] = self.bias0_body_rad_s
            k = 1
            self._last_t_ns = int(t_ns[0])
        if k < len(t_ns):
            prev = np.concatenate([[self._last_t_ns], t_ns[k:-1]])
            dt_s = (t_ns[k:] - prev) * 1e-9
            if np.any(dt_s <= 0):
                raise ConfigError("gyro model: expected stamps increasing past the last one measured")
            steps = self._rng_bias.standard_normal((len(dt_s), 3)) * (
                self.profile.bias_rw_rad_s2_sqrt_hz * np.sqrt(dt_s))[:, None]
            sums = np.cumsum(np.vstack([self._steps_sum, steps]), axis=0)[1:]
            out[k:] = self.bias0_body_rad_s + sums
            self._steps_sum = sums[-1].copy()
        self._last_t_ns = int(t_ns[-1])
        return out

    def measure(self, t_ns: np.ndarray, omega_true_body_rad_s: np.ndarray) -> GyroOutput:
        """Corrupt a true body rate (N, 3) at ``t_ns`` (int64, continuing the previous call's stamps)."""
        p = self.profile
        bias = self.bias_at(t_ns)
        sensed = np.asarray(omega_true_body_rad_s, dtype=float)
        if not np.array_equal(p.sensitivity, np.eye(3)):      # scale-factor and cross-axis errors
            sensed = sensed @ p.sensitivity.T
        raw = sensed + bias + self._rng_noise.standard_normal((len(bias), 3)) * self._sigma_white_rad_s
        if self._ba is not None and len(raw):
            b, a = self._ba
            if self._zi is None:
                self._zi = signal.lfilter_zi(b, a)[:, None] * raw[0][None, :]
            raw, self._zi = signal.lfilter(b, a, raw, axis=0, zi=self._zi)
        meas, n_sat = _digitise(raw, p.quantize, p.lsb_rad_s, p.bits, p.range_rad_s)
        return GyroOutput(meas, bias, n_sat, self.lowpass_delay_s)


def gyro_measure(profile: GyroProfile, t_ns: np.ndarray, omega_true_body_rad_s: np.ndarray,
                 rng: np.random.Generator) -> GyroOutput:
    """Corrupt a true body rate (N, 3) sampled at ``t_ns`` (int64) with ``profile``: one call of a fresh
    ``GyroModel``.

    Irregular stamps (the handheld scenario's phone clock): the per-sample white noise and the low-pass
    use the median rate (the chip samples on its own clock; the filter is applied to the sequence as
    sampled), the bias random walk uses the actual intervals.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    return GyroModel(profile, _rate_hz(t_ns, "gyro_t_ns"), rng).measure(t_ns, omega_true_body_rad_s)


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


# ----------------------------------------------------------------------------- random streams

@dataclass(frozen=True, eq=False)
class RandomStreams:
    init: np.random.Generator           # initial conditions (attitude, tumble, heading, gait, clocks)
    gyro: np.random.Generator
    mag: np.random.Generator
    accel: np.random.Generator


def random_streams(seed: int) -> RandomStreams:
    """One ``numpy.random.SeedSequence(seed)`` split into the simulator's four independent streams."""
    return RandomStreams(*(np.random.default_rng(c) for c in np.random.SeedSequence(seed).spawn(4)))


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
