"""The physical bounds ``fusion thesis`` sets beside each number (pure math: numpy, scipy; numba for
one loop). The experiments are in ``fusion.thesis_experiments``.

Bounds (all from the profile numbers, nothing hard-coded):

- **Bias (drift) from T seconds.** A constant b seen in white rate noise of density N
  (rad/s/sqrt(Hz), the angle random walk) for T seconds has the Cramer-Rao bound
  ``sigma_b >= N / sqrt(T)`` (``bias_bound_rad_s``): 0.005 deg/s/sqrt(Hz) / sqrt(3600 s) = 0.30 deg/h for
  one hour, scaling as 1/sqrt(T). The exact posterior bound of the record-mean bias
  (``bias_mean_bound_rad_s``) adds what the formula leaves out: the bias random walk K, the angle
  measurement noise sigma_theta (the attitude at the ends is known only that well), the gyro's
  quantisation (LSB^2 / 12 of white noise) and the bias prior. It is the final variance of the
  integral state of a Kalman filter on [theta, b, S = int b dt] (theta measured at every epoch), divided
  by T^2: for a linear Gaussian model the filter's final covariance is the posterior (smoothed) one.
  Observability: with the magnetometer alone the rotation about the (fixed, in a lab) field direction
  is never observed, so the bias component along the field has an INFINITE bound, and so has every
  body axis that is not perpendicular to the field; with gravity also measured both vectors fix all
  axes and the bound is ~N / sqrt(T) per axis. Per axis e the angle information per sample is
  ``|e x b_body|^2 / sigma_mag^2 + |e x f_body|^2 / sigma_acc^2`` (field and gravity terms,
  sigma_acc = accelerometer density sqrt(rate)). The table's bound is this one, the sensors' (the log
  has both vectors), for every estimator. thesis-kf measures roll and pitch from the accelerometer and
  heading from the compass; mekf and isam2 measure gravity when their configuration has the gravity
  factor and uses it (``uses_gravity``: ``diagnostics['counts']['gravity_used'] > 0``); without it they
  use gravity only for the initial alignment, their along-field bias is unobservable and the table
  adds their two across-field components against N / sqrt(T) each (``exact_field_only_across_field``).
  The thesis's +-0.01 deg/h lies 30 times below the one-hour bound:
  an efficient estimator lands that close on all three axes in (erf(0.01 / (sqrt(2) 0.3)))^3 ~ 2e-5 of
  records (``p_efficient``).
- **Heading over the turn record.** Per-sample heading noise ``sigma_h = sigma_mag / |B_horizontal|``
  (tilt known), n samples at 20 Hz, linked by the gyro's random walk (N^2 dt per step) and an unknown
  constant bias with the estimators' prior: the exact posterior CRLB of that linear Gaussian
  trajectory (``heading_bound``; dense information matrix over the n headings and the bias, inverted).
  With C its covariance, the expected mean square error over the record is >= tr(C) / n and the
  expected variance about the record mean (the "standard deviation" above) is
  >= tr(C) / n - 1^T C 1 / n^2 (both are e^T A e with A >= 0, and E[e^T A e] >= tr(A C) for any
  unbiased estimator). The bias rate random walk over 20 s is negligible and left out. A second
  version with the bias known exactly is the absolute floor. ``p_efficient`` for the thesis's 0.0115 deg
  is the probability that an efficient estimator's record std is that small (the weighted chi-square
  of e^T A e, e ~ N(0, C), by a seeded Monte Carlo). The simple bound sigma_h / sqrt(n_eff) with
  n_eff limited by the gyro coherence time tau = sigma_h / (N sqrt(rate)) is in the JSON for comparison.
  An estimator that measures no tilt after its alignment (mekf / isam2 without the gravity factor) is
  not bounded by this tilt-known bound: its heading rests on the alignment's tilt and on a rotation
  about the field it never observes.
- **Gyro alone from the true start.** Heading error e(t) = b_z t + N W(t), so over a record of T
  seconds ``E[std^2] = E[b_z^2] T^2 / 12 + N^2 T / 6`` and ``E[rms^2] = E[b_z^2] T^2 / 3 + N^2 T / 2``
  with E[b_z^2] = mean turn-on bias^2 + spread^2 (``gyro_only_expected_heading``); an expectation, not
  a bound.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from fusion.errors import ConfigError

MC_DRAWS = 100_000                        # Monte Carlo draws for p_efficient of a record std
MC_EIGENVALUES = 48                       # leading eigenvalues kept (the rest enter as their mean)


# ----------------------------------------------------------------------------- bounds

def bias_bound_rad_s(noise_density_rad_s_sqrt_hz: float, duration_s: float) -> float:
    """CRLB of a constant rate bias seen for ``duration_s`` in white noise: N / sqrt(T) (rad/s)."""
    if not (noise_density_rad_s_sqrt_hz > 0 and duration_s > 0):
        raise ConfigError(f"bias_bound_rad_s: expected N > 0 and T > 0, got {noise_density_rad_s_sqrt_hz!r}, "
                          f"{duration_s!r}")
    return noise_density_rad_s_sqrt_hz / math.sqrt(duration_s)


def _bias_mean_var_loop(n_steps, dt, q_theta, q_rw, r_theta, p_theta0, p_b0):
    """Final P[S, S] of the KF on x = [theta, b, S] (module docstring), theta measured every step."""
    P = np.zeros((3, 3))
    P[0, 0] = p_theta0
    P[1, 1] = p_b0
    Q = np.array([[q_theta + q_rw * dt**3 / 3.0, -q_rw * dt**2 / 2.0, -q_rw * dt**3 / 3.0],
                  [-q_rw * dt**2 / 2.0, q_rw * dt, q_rw * dt**2 / 2.0],
                  [-q_rw * dt**3 / 3.0, q_rw * dt**2 / 2.0, q_rw * dt**3 / 3.0]])
    F = np.array([[1.0, -dt, 0.0], [0.0, 1.0, 0.0], [0.0, dt, 1.0]])
    for k in range(n_steps):
        if k > 0:
            P = F @ P @ F.T + Q
        s = P[0, 0] + r_theta
        g = P[:, 0].copy()
        for i in range(3):
            for j in range(3):
                P[i, j] -= g[i] * g[j] / s
    return P[2, 2]


_BIAS_MEAN_VAR = []     # the compiled loop, made on first use (numba is not imported with the CLI parser)


def _bias_mean_var(*args) -> float:
    if not _BIAS_MEAN_VAR:
        try:
            from fusion.estimators.jit import maybe_njit as _maybe_njit
            _BIAS_MEAN_VAR.append(_maybe_njit(_bias_mean_var_loop))
        except ImportError:  # pragma: no cover - the estimators package is always present in this repo
            _BIAS_MEAN_VAR.append(_bias_mean_var_loop)
    return _BIAS_MEAN_VAR[0](*args)


def bias_mean_bound_rad_s(noise_density_rad_s_sqrt_hz: float, duration_s: float, rate_hz: float, *,
                          angle_sigma_rad: float, bias_rw_rad_s2_sqrt_hz: float = 0.0,
                          bias_prior_sigma_rad_s: float = 1.0) -> float:
    """Exact posterior bound (rad/s) on the error of the record-mean bias (1/T) int b dt, one axis.

    ``angle_sigma_rad`` is the per-sample noise of the angle measured about that axis at ``rate_hz``
    (``math.inf``: not measured, bound infinite). With K = 0, sigma_theta -> 0 and a wide prior it tends
    to N / sqrt(T).
    """
    if not math.isfinite(angle_sigma_rad):
        return math.inf
    dt = 1.0 / rate_hz
    n = int(round(duration_s * rate_hz)) + 1
    var_S = _bias_mean_var(n, dt, noise_density_rad_s_sqrt_hz**2 * dt, bias_rw_rad_s2_sqrt_hz**2,
                           angle_sigma_rad**2, math.pi**2, bias_prior_sigma_rad_s**2)
    return math.sqrt(max(var_S, 0.0)) / duration_s


@dataclass(frozen=True)
class HeadingBound:
    """Posterior CRLB of the heading trajectory at n epochs (rad)."""

    sigma_t_rad: np.ndarray        # (n,) per-epoch bound
    rms_rad: float                 # sqrt(tr C / n): bound on the record RMS
    std_rad: float                 # sqrt(tr C / n - 1^T C 1 / n^2): bound on the record std
    cov_rad2: np.ndarray           # (n, n)


def heading_bound(noise_density_rad_s_sqrt_hz: float, heading_sigma_rad: float, rate_hz: float,
                  n_samples: int, bias_prior_sigma_rad_s: Optional[float] = None) -> HeadingBound:
    """CRLB of headings theta_0..theta_{n-1} measured with white noise ``heading_sigma_rad`` at
    ``rate_hz`` and linked by a gyro with angle random walk N; with ``bias_prior_sigma_rad_s`` an
    unknown constant bias (that prior) enters every step, ``None`` = bias known.

    Information matrix J: sum_k (e_k e_k^T) / sigma_h^2 + sum_k a_k a_k^T / (N^2 dt), with
    a_k = e_{k+1} - e_k + dt e_b (residual theta_{k+1} - theta_k - (omega_k - b) dt), + 1 / sigma_b0^2 on b;
    no prior on the headings. C = (J^-1) restricted to the headings.
    """
    n = int(n_samples)
    if n < 2:
        raise ConfigError(f"heading_bound: expected at least 2 samples, got {n}")
    dt = 1.0 / rate_hz
    nb = 0 if bias_prior_sigma_rad_s is None else 1
    w = 1.0 / (noise_density_rad_s_sqrt_hz**2 * dt)
    J = np.zeros((n + nb, n + nb))
    i = np.arange(n)
    J[i, i] += 1.0 / heading_sigma_rad**2
    k = np.arange(n - 1)
    J[k, k] += w
    J[k + 1, k + 1] += w
    J[k, k + 1] -= w
    J[k + 1, k] -= w
    if nb:
        J[k + 1, n] += dt * w
        J[k, n] -= dt * w
        J[n, k + 1] += dt * w
        J[n, k] -= dt * w
        J[n, n] += (n - 1) * dt**2 * w + 1.0 / bias_prior_sigma_rad_s**2
    C = np.linalg.inv(J)[:n, :n]
    C = 0.5 * (C + C.T)
    mean_sq = float(np.trace(C)) / n
    var_about_mean = mean_sq - float(C.sum()) / n**2
    return HeadingBound(np.sqrt(np.diag(C)), math.sqrt(mean_sq), math.sqrt(max(var_about_mean, 0.0)), C)


def prob_record_std_at_most(cov_rad2: np.ndarray, x_rad: float, *, n_draws: int = MC_DRAWS,
                            seed: int = 0) -> float:
    """P(std about the mean of e <= x) for e ~ N(0, C): a weighted chi-square (seeded Monte Carlo)."""
    n = len(cov_rad2)
    Pm = np.eye(n) - 1.0 / n
    lam = np.clip(np.linalg.eigvalsh(Pm @ cov_rad2 @ Pm / n), 0.0, None)[::-1]
    top, rest = lam[:MC_EIGENVALUES], float(lam[MC_EIGENVALUES:].sum())
    rng = np.random.default_rng(seed)
    s2 = rng.chisquare(1.0, (n_draws, len(top))) @ top + rest
    return float(np.mean(s2 <= x_rad**2))


def gyro_only_expected_heading(bias_z_mean_rad_s: float, bias_z_spread_rad_s: float,
                               noise_density_rad_s_sqrt_hz: float, duration_s: float) -> dict:
    """Expected std and RMS (rad) over [0, T] of e(t) = b t + N W(t) (module docstring)."""
    b2 = bias_z_mean_rad_s**2 + bias_z_spread_rad_s**2
    T, N = duration_s, noise_density_rad_s_sqrt_hz
    return {"std_rad": math.sqrt(b2 * T**2 / 12.0 + N**2 * T / 6.0),
            "rms_rad": math.sqrt(b2 * T**2 / 3.0 + N**2 * T / 2.0)}


def p_efficient_bias(bound_rad_s: float, x_rad_s: float) -> float:
    """P(|error| <= x) for a Gaussian error of std ``bound_rad_s`` (an efficient estimator, one axis)."""
    if not math.isfinite(bound_rad_s):
        return 0.0
    from scipy.special import erf
    return float(erf(x_rad_s / (math.sqrt(2.0) * bound_rad_s)))

