"""``fusion thesis``: the thesis's experiments rerun on simulated data with its sensors (MPU6050 gyro,
HMC5883L magnetometer) and its 50 ms sampling (gyro and magnetometer at 20 Hz), each number set
beside the physical bound for those sensors.

Experiments (``run_thesis``), all on the simulator's ``lab-static`` / ``lab-turn`` scenarios, frame
'ned', noise model from ``config_from_profiles`` (the tool's defaults; on the 20 s turn a keyframe at
every gyro sample so the heading error has one point per 50 ms):

1. **90 s static record** (thesis figures 5.29-5.31): the first 90 s of the static record, the three
   gyro axes in deg/s against time; per-axis mean and std.
2. **One-hour static drift** per axis, the accumulated angle at rest divided by the hours
   (``fusion.characterize``'s ``drift_deg_h``). The thesis measured -33.8510, -32.0197, +30.7415 deg/h.
   CIRCULAR: the simulator's mpu6050 profile takes exactly these numbers as its mean turn-on bias
   (plus a seeded 3 deg/h spread and a rate random walk), so matching them is a configuration, not an
   independent reproduction; the table says so.
3. **Drift after Kalman compensation** (the thesis claims within +-0.01 deg/h). OUR INTERPRETATION:
   the drift a gyro compensated with the estimated bias would still show at rest, i.e. the error of
   the estimated bias averaged over the record::

       residual_drift = mean_t (b_true(t) - b_hat(t))      (= E[mean(gyro - b_hat)] at rest)

   for thesis-kf, mekf and isam2 on the static record (with its accelerometer): for the filters the
   mean of their at-the-time estimates (what compensating online gives), for isam2 of the smoothed
   ones. Its reported sigma is sqrt of the record-mean bias variance (>= the sigma of the record-mean
   error, by Cauchy-Schwarz). The in-sample mean of
   (gyro - b_hat) over the SAME record the bias was fitted to differs from it by the record's mean
   noise (N / sqrt(T)) and is not bounded by the CRLB below (an estimator can fit the record's own
   noise); it is in the JSON as ``in_sample_mean_gyro_minus_bias_deg_h``.
4. **The ~60 deg turn, three standard deviations** (thesis: gyro alone 4.1379, Kalman 1.0326, sensor
   fusion 0.0115 deg). OUR INTERPRETATION: the standard deviation (and, in the JSON, the RMS) of the
   heading (yaw) error against truth over the whole 20 s ``lab-turn`` record (rest, turn, rest); the
   yaw error is the component about NED down of the rotation vector of R_est R_true^T. "Gyro alone":
   the raw gyro (bias included) integrated from the TRUE initial attitude, trapezoidal rule on the
   stamps moved back by the low-pass delay (the best a gyro alone can do with its samples; a naive
   zero-order hold on the raw stamps is in the JSON). "Kalman": thesis-kf. "Sensor fusion": isam2
   (smoothed) and mekf, plus isam2 with ``mag_model='heading'`` (the thesis's tilt-compensated compass,
   the closest to the thesis's fusion).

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

A finding the turn made visible: holding each gyro sample over the interval that FOLLOWS its stamp
lags the sampled rate by half a period (25 ms at 20 Hz); at the turn's 24 deg/s that is a ~0.6 deg
transient that dominated every estimator's heading error. ``config_from_profiles`` now holds each sample
around its stamp (``gyro_delay_s`` includes half a period); the turn rows give each estimator with that
default and, for comparison, with the start-of-interval hold ("start-hold").

``--quick`` shortens the one-hour static record to ``QUICK_DRIFT_S`` (the bounds then follow that T).
"""
from __future__ import annotations

import math
import sys
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Optional

import numpy as np

if TYPE_CHECKING:   # scipy (and numba below) are imported where used: `fusion --help` registers this module
    from scipy.spatial.transform import Rotation

from fusion.errors import ConfigError, FusionError
from fusion.units import DEG2RAD, DEG_H_PER_RAD_S, RAD2DEG, S_PER_H

# ----------------------------------------------------------------------------- the thesis's setup

GYRO_RATE_HZ = 20.0                       # 50 ms sampling (the mpu6050's 5 Hz low-pass needs > 11.1 Hz)
MAG_RATE_HZ = 20.0
STATIC_RECORD_S = 90.0                    # figures 5.29-5.31
DRIFT_S = 3600.0                          # the one-hour static drift test
QUICK_DRIFT_S = 600.0                     # --quick
DEFAULT_SEED = 0
GYRO_PROFILE = "mpu6050"
MAG_PROFILE = "hmc5883l"
STATIC_ESTIMATORS = ("thesis-kf", "mekf", "isam2")
TURN_METHODS = ("thesis-kf", "mekf", "isam2", "isam2-heading")   # isam2-heading: mag_model='heading'

THESIS_DRIFT_DEG_H = (-33.8510, -32.0197, 30.7415)
THESIS_COMPENSATED_DRIFT_DEG_H = 0.01     # "within +-0.01 deg/h" after Kalman compensation
THESIS_TURN_STD_DEG = {"gyro alone": 4.1379, "kalman": 1.0326, "fusion": 0.0115}

MC_DRAWS = 100_000                        # Monte Carlo draws for p_efficient of a record std
MC_EIGENVALUES = 48                       # leading eigenvalues kept (the rest enter as their mean)

ProgressFn = Optional[Callable[[str], None]]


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


# ----------------------------------------------------------------------------- helpers

def _gyro_noise_density_eff(profile, rate_hz: float) -> float:
    """Gyro white-noise density including quantisation (LSB^2 / 12 per sample at ``rate_hz``)."""
    q = profile.lsb_rad_s**2 / 12.0 / rate_hz if profile.quantize else 0.0
    return math.sqrt(profile.noise_density_rad_s_sqrt_hz**2 + q)


def _yaw_error_rad(R_est: Rotation, R_true: Rotation) -> np.ndarray:
    """Heading error: the NED-down component of the rotation vector of R_est R_true^T."""
    return (R_est * R_true.inv()).as_rotvec()[:, 2]


def _stats_deg(e_rad: np.ndarray) -> dict:
    e = np.asarray(e_rad) * RAD2DEG
    return {"std_deg": float(np.std(e)), "rms_deg": float(np.sqrt(np.mean(e**2))),
            "max_abs_deg": float(np.max(np.abs(e))), "n": int(len(e))}


def uses_gravity(est) -> bool:
    """Whether an estimate measured gravity (tilt) beyond the initial alignment: thesis-kf's roll and
    pitch from the accelerometer, or the graph's / MEKF's gravity factor when present and used."""
    diag = est.diagnostics
    if diag.get("angle_source", {}).get("roll_pitch") == "accelerometer":
        return True
    return int(diag.get("counts", {}).get("gravity_used", 0)) > 0


def gyro_only_attitude(meas, delay_s: float, query_t_ns: np.ndarray, R0: Rotation,
                       trapezoid: bool = True) -> Rotation:
    """The raw gyro (bias included) integrated from R0 at the first gyro stamp, evaluated at query times.

    Sample k is the rate at ``t_k - delay_s``; trapezoid: the rate is linear between samples (the last
    held); otherwise each sample is held until the next (zero-order hold).
    """
    from scipy.spatial.transform import Rotation
    t0 = int(meas.gyro_t_ns[0])
    s = (meas.gyro_t_ns - t0) * 1e-9 - delay_s
    w = meas.omega_body_rad_s
    dt = np.diff(s)
    inc = 0.5 * (w[:-1] + w[1:]) if trapezoid else w[:-1]
    steps = Rotation.from_rotvec(inc * dt[:, None]).as_matrix()
    cum = np.empty((len(s), 3, 3))
    cum[0] = R0.as_matrix()
    for k in range(len(steps)):
        cum[k + 1] = cum[k] @ steps[k]
    tq = (np.asarray(query_t_ns) - t0) * 1e-9
    j = np.clip(np.searchsorted(s, tq, side="right") - 1, 0, len(s) - 1)
    h = tq - s[j]
    jn = np.minimum(j + 1, len(s) - 1)
    if trapezoid:
        part = w[j] * h[:, None] + (w[jn] - w[j]) * (h**2 / (2.0 * np.append(dt, dt[-1])[j]))[:, None]
        part[j == len(s) - 1] = (w[j] * h[:, None])[j == len(s) - 1]
    else:
        part = w[j] * h[:, None]
    return Rotation.from_matrix(cum[j]) * Rotation.from_rotvec(part)


# ----------------------------------------------------------------------------- the experiments

@dataclass(frozen=True)
class ThesisResult:
    """``numbers``: JSON-ready; ``series``: arrays for the figures (not in the JSON)."""

    numbers: dict
    series: dict = field(default_factory=dict)


def _static_drift(meas) -> tuple[list, str, Optional[str]]:
    """Accumulated drift per axis (deg/h) from fusion.characterize, or our own integral if unavailable."""
    try:
        from fusion.characterize import characterize
        res = characterize(meas, channel="gyro")
        return [float(x) for x in res["drift_deg_h"]], "fusion.characterize (drift_deg_h)", None
    except (ImportError, FusionError, KeyError) as exc:
        t_s = (meas.gyro_t_ns - meas.gyro_t_ns[0]) * 1e-9
        angle_rad = np.trapezoid(meas.omega_body_rad_s, t_s, axis=0)
        drift = angle_rad * RAD2DEG / (t_s[-1] / S_PER_H)
        return [float(x) for x in drift], "fusion.thesis (own integral)", f"{type(exc).__name__}: {exc}"


def _residual_drift(est, meas, u_body: np.ndarray) -> dict:
    """Residual drift (b_true - b_hat, record mean), its reported sigma, and the across-field part."""
    from fusion.metrics import truth_bias_at
    tt = meas.truth.bias_t_ns
    inside = (est.t_ns >= tt[0]) & (est.t_ns <= tt[-1])
    b_hat = est.gyro_bias_body_rad_s[inside]
    b_true = truth_bias_at(meas.truth, est.t_ns[inside])
    r = (b_true - b_hat).mean(axis=0)                                 # rad/s
    P_mean = est.cov_bias_rad2_s2[inside].mean(axis=0)                # >= Var of the mean error
    sig = np.sqrt(np.diag(P_mean))
    Pp = np.eye(3) - np.outer(u_body, u_body)
    r_perp = Pp @ r
    sig_perp = math.sqrt(max(float(np.trace(Pp @ P_mean @ Pp)) / 2.0, 0.0))
    # in-sample: mean over the gyro samples of (gyro - b_hat interpolated)
    tg = meas.gyro_t_ns
    bh_g = np.stack([np.interp((tg - tg[0]).astype(float), (est.t_ns - tg[0]).astype(float),
                               est.gyro_bias_body_rad_s[:, i]) for i in range(3)], axis=-1)
    in_sample = (meas.omega_body_rad_s - bh_g).mean(axis=0)
    return {
        "residual_drift_deg_h": (r * DEG_H_PER_RAD_S).tolist(),
        "reported_sigma_deg_h": (sig * DEG_H_PER_RAD_S).tolist(),
        "along_field_deg_h": float(r @ u_body * DEG_H_PER_RAD_S),
        "along_field_reported_sigma_deg_h": float(math.sqrt(max(u_body @ P_mean @ u_body, 0.0)) * DEG_H_PER_RAD_S),
        "across_field_deg_h": (r_perp * DEG_H_PER_RAD_S).tolist(),
        "across_field_norm_deg_h": float(np.linalg.norm(r_perp) * DEG_H_PER_RAD_S),
        "across_field_reported_sigma_deg_h": float(sig_perp * DEG_H_PER_RAD_S),
        "in_sample_mean_gyro_minus_bias_deg_h": (in_sample * DEG_H_PER_RAD_S).tolist(),
        "wall_time_s": est.diagnostics.get("wall_time_s"),
    }


def _static_experiments(seed: int, drift_s: float, progress) -> tuple[dict, dict]:
    from fusion.estimators.base import config_from_profiles
    from fusion.estimators.registry import get_estimator
    from fusion.field import reference_field_T
    from fusion.sensors import get_gyro_profile, get_mag_profile
    from fusion.simulate.scenarios import simulate

    gp, mp = get_gyro_profile(GYRO_PROFILE), get_mag_profile(MAG_PROFILE)
    progress(f"simulating lab-static, {drift_s:.0f} s at {GYRO_RATE_HZ:g} Hz (seed {seed})")
    meas = simulate("lab-static", duration_s=drift_s, seed=seed, gyro_rate_hz=GYRO_RATE_HZ,
                    mag_rate_hz=MAG_RATE_HZ, gyro_profile=gp, mag_profile=mp)
    t_s = (meas.gyro_t_ns - meas.gyro_t_ns[0]) * 1e-9
    T_s = float(t_s[-1])

    # 1. the 90 s record
    first = t_s <= STATIC_RECORD_S
    w90_deg_s = meas.omega_body_rad_s[first] * RAD2DEG
    rec90 = {"duration_s": float(t_s[first][-1]), "mean_deg_s": w90_deg_s.mean(axis=0).tolist(),
             "std_deg_s": w90_deg_s.std(axis=0, ddof=1).tolist(), "n_samples": int(first.sum())}

    # 2. the static drift
    drift, drift_src, drift_fallback = _static_drift(meas)
    N = gp.noise_density_rad_s_sqrt_hz
    simple = bias_bound_rad_s(N, T_s)
    b0 = gp.turn_on_bias_body_rad_s * DEG_H_PER_RAD_S
    drift_out = {
        "duration_s": T_s, "drift_deg_h": drift, "source": drift_src, "fallback_reason": drift_fallback,
        "thesis_deg_h": list(THESIS_DRIFT_DEG_H),
        "profile_mean_turn_on_bias_deg_h": b0.tolist(),
        "profile_turn_on_spread_deg_h": gp.turn_on_bias_sigma_rad_s * DEG_H_PER_RAD_S,
        "true_bias_record_mean_deg_h": (meas.truth.gyro_bias_body_rad_s.mean(axis=0) * DEG_H_PER_RAD_S).tolist(),
        "measurement_precision_deg_h": simple * DEG_H_PER_RAD_S,
        "circular": True,
        "note": "configured from the thesis, not an independent reproduction: the mpu6050 profile's mean "
                "turn-on bias is the thesis's measured drift",
    }

    # 3. the drift after compensation
    cfg = config_from_profiles(gp, mp, GYRO_RATE_HZ, frame="ned")
    b_body = np.nanmean(meas.b_body_T, axis=0)
    u_body = b_body / np.linalg.norm(b_body)
    f_body = np.nanmean(meas.accel_body_m_s2, axis=0)
    b_ref = reference_field_T(meas, "ned", meas.mag_t_ns[:1])[0]
    N_eff = _gyro_noise_density_eff(gp, GYRO_RATE_HZ)
    sig_mag = cfg.mag_sigma_T
    sig_acc = gp.accel_noise_density_m_s2_sqrt_hz * math.sqrt(GYRO_RATE_HZ)

    def exact(angle_sigma):
        return bias_mean_bound_rad_s(N_eff, T_s, MAG_RATE_HZ, angle_sigma_rad=angle_sigma,
                                     bias_rw_rad_s2_sqrt_hz=gp.bias_rw_rad_s2_sqrt_hz,
                                     bias_prior_sigma_rad_s=cfg.gyro_bias_prior_sigma_rad_s)

    per_axis_both = []
    for e in np.eye(3):
        info = (np.linalg.norm(np.cross(e, b_body)) / sig_mag) ** 2
        if sig_acc > 0:
            info += (np.linalg.norm(np.cross(e, f_body)) / sig_acc) ** 2
        per_axis_both.append(exact(1.0 / math.sqrt(info)) if info > 0 else math.inf)
    across = exact(sig_mag / np.linalg.norm(b_body))
    bounds = {
        "formula": "N / sqrt(T)",
        "noise_density_deg_s_sqrt_hz": N * RAD2DEG,
        "T_s": T_s,
        "simple_deg_h": simple * DEG_H_PER_RAD_S,
        "simple_1h_deg_h": bias_bound_rad_s(N, 3600.0) * DEG_H_PER_RAD_S,
        "exact_gravity_and_field_per_axis_deg_h": [x * DEG_H_PER_RAD_S for x in per_axis_both],
        "exact_field_only_across_field_deg_h": across * DEG_H_PER_RAD_S,
        "field_only_per_axis": "unobservable (infinite): every body axis has a component along the field "
                               f"(u_body = {np.round(u_body, 3).tolist()})",
        "field_direction_body": u_body.tolist(),
        "field_ned_T": b_ref.tolist(),
        "bias_rw_rad_s2_sqrt_hz": gp.bias_rw_rad_s2_sqrt_hz,
        "gyro_noise_density_with_quantisation_deg_s_sqrt_hz": N_eff * RAD2DEG,
    }
    per_est = {}
    series_est = {}
    from scipy.stats import chi2
    for name in STATIC_ESTIMATORS:
        progress(f"estimating the static record with {name}")
        t0 = time.perf_counter()
        est = get_estimator(name)(meas, cfg)
        d = _residual_drift(est, meas, u_body)
        d["wall_time_s"] = time.perf_counter() - t0
        d["uses_gravity"] = uses_gravity(est)
        # the sensors' bound (gravity + field) applies to every estimator; one that measures no gravity
        # cannot reach it along the field (its own bound there is infinite)
        d["bound_deg_h"] = [x * DEG_H_PER_RAD_S for x in per_axis_both]
        z = np.asarray(d["residual_drift_deg_h"]) / np.asarray(d["bound_deg_h"])
        d["chi2_3dof"] = float(np.sum(z**2))
        d["p_below"] = float(chi2.cdf(d["chi2_3dof"], 3))           # P(an efficient estimator is this close)
        z2 = (d["across_field_norm_deg_h"] / bounds["exact_field_only_across_field_deg_h"]) ** 2
        d["across_field_chi2_2dof"] = float(z2)
        d["across_field_p_below"] = float(chi2.cdf(z2, 2))
        per_est[name] = d
        series_est[name] = (est.t_ns, est.gyro_bias_body_rad_s)
    # the thesis's +-0.01 deg/h against the bound (gravity + field, all axes)
    x = THESIS_COMPENSATED_DRIFT_DEG_H / DEG_H_PER_RAD_S
    p_axes = [p_efficient_bias(b, x) for b in per_axis_both]
    p_simple = p_efficient_bias(simple, x)
    claim = {
        "thesis_deg_h": THESIS_COMPENSATED_DRIFT_DEG_H,
        "bound_deg_h": simple * DEG_H_PER_RAD_S,
        "ratio_bound_to_claim": simple * DEG_H_PER_RAD_S / THESIS_COMPENSATED_DRIFT_DEG_H,
        "below_bound": bool(THESIS_COMPENSATED_DRIFT_DEG_H < simple * DEG_H_PER_RAD_S),
        "p_efficient_per_axis_simple": p_simple,
        "p_efficient_all_axes_simple": p_simple**3,
        "p_efficient_all_axes_exact": float(np.prod(p_axes)),
        "bound_1h_deg_h": bounds["simple_1h_deg_h"],
        "below_1h_bound": bool(THESIS_COMPENSATED_DRIFT_DEG_H < bounds["simple_1h_deg_h"]),
    }
    numbers = {"static_90s": rec90, "static_drift": drift_out, "bias_bound": bounds,
               "compensated_drift": per_est, "compensated_drift_claim": claim}
    series = {"static_t_s": t_s[first], "static_w_deg_s": w90_deg_s,
              "static_truth_bias": (meas.truth.bias_t_ns, meas.truth.gyro_bias_body_rad_s),
              "static_t0_ns": int(meas.gyro_t_ns[0]), "static_bias_estimates": series_est}
    return numbers, series


def _turn_experiments(seed: int, progress) -> tuple[dict, dict]:
    from fusion.estimators.base import config_from_profiles
    from fusion.estimators.registry import get_estimator
    from fusion.field import reference_field_T
    from fusion.frames import quat_wxyz_to_rotation
    from fusion.metrics import attitude_error_ref_rad, truth_attitude_at
    from fusion.sensors import get_gyro_profile, get_mag_profile
    from fusion.simulate.scenarios import simulate

    gp, mp = get_gyro_profile(GYRO_PROFILE), get_mag_profile(MAG_PROFILE)
    progress(f"simulating lab-turn at {GYRO_RATE_HZ:g} Hz (seed {seed})")
    meas = simulate("lab-turn", seed=seed, gyro_rate_hz=GYRO_RATE_HZ, mag_rate_hz=MAG_RATE_HZ,
                    gyro_profile=gp, mag_profile=mp)
    truth = meas.truth
    t0 = int(meas.gyro_t_ns[0])
    T_s = (int(truth.attitude_t_ns[-1]) - int(truth.attitude_t_ns[0])) * 1e-9
    period_s = 1.0 / GYRO_RATE_HZ
    cfg = config_from_profiles(gp, mp, GYRO_RATE_HZ, frame="ned", keyframe_dt_s=period_s)
    variants = {"start_hold": cfg.replace(gyro_delay_s=cfg.gyro_delay_s - 0.5 * period_s), "default": cfg}
    R_true = quat_wxyz_to_rotation(truth.q_ref_body_wxyz)

    methods: dict = {}
    series: dict = {"turn_t0_ns": t0}
    # gyro alone, from the true initial attitude
    R0, _ = truth_attitude_at(truth, meas.gyro_t_ns[:1])
    # the trapezoid rule is already centred: remove the low-pass delay only (not the half-sample hold)
    R_g = gyro_only_attitude(meas, cfg.gyro_delay_s - 0.5 * period_s, truth.attitude_t_ns, R0[0], trapezoid=True)
    e_g = _yaw_error_rad(R_g, R_true)
    R_zoh = gyro_only_attitude(meas, 0.0, truth.attitude_t_ns, R0[0], trapezoid=False)
    e_zoh = _yaw_error_rad(R_zoh, R_true)
    methods["gyro-alone"] = {"trapezoid_delay_removed": _stats_deg(e_g), "zoh_raw_stamps": _stats_deg(e_zoh)}
    series["gyro-alone"] = (truth.attitude_t_ns, e_g)
    for vname, c in variants.items():
        for name in TURN_METHODS:
            progress(f"estimating the turn with {name} ({vname.replace('_', '-')})")
            est_name, cc = (("isam2", c.replace(mag_model="heading")) if name == "isam2-heading" else (name, c))
            t_start = time.perf_counter()
            est = get_estimator(est_name)(meas, cc)
            err, inside = attitude_error_ref_rad(est, truth)
            st = _stats_deg(err[inside, 2])
            st["wall_time_s"] = time.perf_counter() - t_start
            st["uses_gravity"] = uses_gravity(est)
            methods.setdefault(name, {})[vname] = st
            series[f"{name}/{vname}"] = (est.t_ns[inside], err[inside, 2])

    # bounds
    b_ned = reference_field_T(meas, "ned", truth.attitude_t_ns[:1])[0]
    b_h_T = float(math.hypot(b_ned[0], b_ned[1]))
    sigma_h = cfg.mag_sigma_T / b_h_T
    N_eff = _gyro_noise_density_eff(gp, GYRO_RATE_HZ)
    n = len(meas.mag_t_ns)
    hb = heading_bound(N_eff, sigma_h, MAG_RATE_HZ, n, cfg.gyro_bias_prior_sigma_rad_s)
    hb0 = heading_bound(N_eff, sigma_h, MAG_RATE_HZ, n, None)
    tau_s = sigma_h / (N_eff * math.sqrt(MAG_RATE_HZ))
    n_eff = min(n, max(1.0, tau_s * MAG_RATE_HZ))
    x_f = THESIS_TURN_STD_DEG["fusion"] * DEG2RAD
    exp_g = gyro_only_expected_heading(gp.turn_on_bias_body_rad_s[2], gp.turn_on_bias_sigma_rad_s, N_eff, T_s)
    bound = {
        "heading_sigma_per_sample_deg": sigma_h * RAD2DEG,
        "b_horizontal_T": b_h_T,
        "mag_sigma_T": cfg.mag_sigma_T,
        "n_samples": n, "rate_hz": MAG_RATE_HZ, "record_s": T_s,
        "bias_prior_sigma_deg_s": cfg.gyro_bias_prior_sigma_rad_s * RAD2DEG,
        "std_bound_deg": hb.std_rad * RAD2DEG,
        "rms_bound_deg": hb.rms_rad * RAD2DEG,
        "std_bound_bias_known_deg": hb0.std_rad * RAD2DEG,
        "rms_bound_bias_known_deg": hb0.rms_rad * RAD2DEG,
        "simple_coherence_s": tau_s,
        "simple_bound_deg": sigma_h / math.sqrt(n_eff) * RAD2DEG,
        "thesis_fusion_std_deg": THESIS_TURN_STD_DEG["fusion"],
        "thesis_fusion_below_std_bound": bool(x_f < hb.std_rad),
        "thesis_fusion_below_std_bound_bias_known": bool(x_f < hb0.std_rad),
        "p_efficient_thesis_fusion": prob_record_std_at_most(hb.cov_rad2, x_f),
        "p_efficient_thesis_fusion_bias_known": prob_record_std_at_most(hb0.cov_rad2, x_f),
        "gyro_alone_expected_std_deg": exp_g["std_rad"] * RAD2DEG,
        "gyro_alone_expected_rms_deg": exp_g["rms_rad"] * RAD2DEG,
    }
    series["bound_t_ns"] = meas.mag_t_ns
    series["bound_sigma_rad"] = hb.sigma_t_rad
    numbers = {"turn": {"record_s": T_s, "gyro_delay_s": cfg.gyro_delay_s, "start_hold_offset_s": -0.5 * period_s,
                        "keyframe_dt_s": period_s, "methods": methods, "bound": bound,
                        "thesis_std_deg": dict(THESIS_TURN_STD_DEG)}}
    return numbers, series


def run_thesis(seed: int = DEFAULT_SEED, quick: bool = False, progress: ProgressFn = None) -> ThesisResult:
    """All the experiments (module docstring); ``quick`` shortens the static drift record."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: expected a non-negative integer, got {seed!r}")
    say = progress or (lambda msg: None)
    t_start = time.perf_counter()
    drift_s = QUICK_DRIFT_S if quick else DRIFT_S
    static_n, static_s = _static_experiments(int(seed), drift_s, say)
    turn_n, turn_s = _turn_experiments(int(seed), say)
    numbers = {"seed": int(seed), "quick": bool(quick), "static_record_s": drift_s,
               "gyro_rate_hz": GYRO_RATE_HZ, "mag_rate_hz": MAG_RATE_HZ,
               "sensors": {"gyro": GYRO_PROFILE, "mag": MAG_PROFILE},
               "interpretation": {
                   "compensated_drift": "record mean of (true bias - estimated bias): the drift a gyro "
                                        "compensated with the estimate shows at rest",
                   "turn_std": "std (and rms) of the heading error about NED down over the whole turn record"},
               **static_n, **turn_n}
    numbers["wall_time_s"] = time.perf_counter() - t_start
    return ThesisResult(numbers, {**static_s, **turn_s})


# ----------------------------------------------------------------------------- the table

def _f3(v, fmt="{:+.4f}") -> str:
    return "[" + ", ".join("inf" if x is None or not math.isfinite(x) else fmt.format(x) for x in v) + "]"


def _p_text(p: float) -> str:
    return f"p = {p:.2g}" if p >= 1e-3 else f"p = {p:.1e}"


def _chance_text(p: float) -> str:
    """How an efficient estimator's chance of doing this well reads."""
    return "chance does not explain it" if p < 0.01 else "within chance of an efficient estimator"


def thesis_rows(num: dict) -> list[tuple[str, str, str, str, str, str]]:
    """(quantity, thesis, this tool, bound, flag, note) rows of the one table."""
    rows = []
    r90 = num["static_90s"]
    rows.append(("90 s static: mean x,y,z [deg/s]", "figs 5.29-5.31", _f3(r90["mean_deg_s"]), "-", "",
                 "simulated mpu6050 gyro, the first 90 s of the static record"))
    rows.append(("90 s static: std x,y,z [deg/s]", "figs 5.29-5.31", _f3(r90["std_deg_s"], "{:.4f}"), "-", "",
                 "per sample, after the 5 Hz low-pass and the 1/131 deg/s quantisation"))
    sd = num["static_drift"]
    rows.append((f"static drift over {sd['duration_s'] / S_PER_H:.2g} h x,y,z [deg/h]", _f3(sd["thesis_deg_h"]),
                 _f3(sd["drift_deg_h"]), f"+-{sd['measurement_precision_deg_h']:.2f}", "CIRCULAR",
                 "configured from the thesis, not an independent reproduction: the mpu6050 profile's mean "
                 "turn-on bias IS the thesis's measured drift (+ a seeded 3 deg/h spread); the bound is the "
                 "precision N/sqrt(T) of a drift measured over the record, so the thesis's 4th decimal is noise"))
    bb = num["bias_bound"]
    claim = num["compensated_drift_claim"]
    for name in STATIC_ESTIMATORS:
        d = num["compensated_drift"][name]
        val = _f3(d["residual_drift_deg_h"], "{:+.3f}") + " sig " + _f3(d["reported_sigma_deg_h"], "{:.2f}")
        first = name == STATIC_ESTIMATORS[0]
        flag, note = "", ""
        if first:
            p = claim["p_efficient_all_axes_simple"]
            if claim["below_bound"]:
                flag = f"THESIS BELOW BOUND ({claim['ratio_bound_to_claim']:.0f}x)"
            note = (f"residual drift = record mean of (true - estimated bias); bound = the sensors' CRLB "
                    f"(gravity + field), N/sqrt(T) = {claim['bound_deg_h']:.2f} deg/h for {bb['T_s']:.0f} s "
                    f"({claim['bound_1h_deg_h']:.2f} for 1 h). The thesis's +-{claim['thesis_deg_h']:g} deg/h is "
                    f"{claim['ratio_bound_to_claim']:.0f}x below it: an efficient estimator comes that close on "
                    f"all 3 axes with {_p_text(p)}; {_chance_text(p)}. ")
        note += (f"{name}: gravity + field measured, all axes observable" if d["uses_gravity"] else
                 f"{name} measures no gravity: its bias along the field is unobservable (own sigma there "
                 f"{d['along_field_reported_sigma_deg_h']:.0f} deg/h)")
        rows.append((f"drift after compensation, {name} [deg/h]",
                     f"+-{claim['thesis_deg_h']:g}" if first else '"', val,
                     _f3(d["bound_deg_h"], "{:.2f}"), flag, note))
    for name in STATIC_ESTIMATORS:
        d = num["compensated_drift"][name]
        if d["uses_gravity"]:
            continue
        rows.append((f"  {name}: across the field, |2 comps| [deg/h]", "-",
                     f"{d['across_field_norm_deg_h']:.3f} sig {d['across_field_reported_sigma_deg_h']:.2f}",
                     f"{bb['exact_field_only_across_field_deg_h']:.2f}/comp", "",
                     f"the part a field-only estimator observes; chi2(2) = {d['across_field_chi2_2dof']:.2f}"))
    tr = num["turn"]
    b = tr["bound"]
    g = tr["methods"]["gyro-alone"]["trapezoid_delay_removed"]
    ratio = THESIS_TURN_STD_DEG["gyro alone"] / b["gyro_alone_expected_std_deg"]
    rows.append(("turn heading-error std: gyro alone [deg]", f"{THESIS_TURN_STD_DEG['gyro alone']:.4f}",
                 f"{g['std_deg']:.4f} (rms {g['rms_deg']:.4f})",
                 f"exp. {b['gyro_alone_expected_std_deg']:.4f}", f"thesis {ratio:.0f}x expected",
                 "raw gyro (bias included) integrated from the true start; 'exp.' is the expected std for this "
                 "sensor's bias and noise over the record (not a bound); the thesis's gyro-alone error is far "
                 "beyond what they explain; even a naive zero-order hold on the raw stamps (the low-pass lag "
                 f"left in) gives only {tr['methods']['gyro-alone']['zoh_raw_stamps']['std_deg']:.4f} deg"))
    for name in TURN_METHODS:
        m = tr["methods"][name]
        val = f"{m['default']['std_deg']:.4f} (start-hold {m['start_hold']['std_deg']:.4f})"
        kalman = name == "thesis-kf"
        th = THESIS_TURN_STD_DEG["kalman" if kalman else "fusion"]
        flag, note = "", ""
        if name == "isam2":
            p = b["p_efficient_thesis_fusion"]
            if b["thesis_fusion_below_std_bound"]:
                flag = (f"THESIS BELOW BOUND ({_p_text(p)})" if p < 0.01 else
                        f"thesis below bound, within chance ({_p_text(p)})")
            note = (f"bound = CRLB of the record std of the heading (tilt known, {b['heading_sigma_per_sample_deg']:.2f} "
                    f"deg per compass sample, gyro random walk, unknown bias): {b['std_bound_deg']:.4f} deg "
                    f"(rms {b['rms_bound_deg']:.4f}; with the bias known {b['std_bound_bias_known_deg']:.4f}). The "
                    f"thesis's {th:g} deg is {'below' if b['thesis_fusion_below_std_bound'] else 'above'} it; an "
                    f"efficient estimator's record std is that small with {_p_text(p)}: {_chance_text(p)}. ")
        if name == "isam2-heading":
            note += "isam2 with the thesis's tilt-compensated compass (mag_model='heading')"
        elif kalman:
            note += "the thesis's per-axis KF; its thesis number is the 'Kalman' one"
        elif m["default"]["uses_gravity"]:
            note += f"{name}: 3-D field + gravity factor"
        else:
            note += f"{name}: no tilt measurement after alignment, so the tilt-known bound is not its own"
        rows.append((f"turn heading-error std: {'Kalman' if kalman else 'fusion'}, {name} [deg]", f"{th:.4f}", val,
                     f"{b['std_bound_deg']:.4f}", flag, note))
    return rows


def format_table(num: dict) -> str:
    """The one table, its flags, and the notes numbered below it."""
    rows = thesis_rows(num)
    head = ("quantity", "thesis", "this tool", "bound", "flag")
    notes = []
    body = []
    for r in rows:
        ref = ""
        if r[5]:
            notes.append(r[5])
            ref = f"[{len(notes)}]"
        body.append((r[0], r[1], r[2], r[3], (r[4] + " " + ref).strip()))
    w = [max(len(r[i]) for r in body + [head]) for i in range(4)]
    title = (f"fusion thesis: the thesis's experiments on simulated {GYRO_PROFILE} + {MAG_PROFILE} at "
             f"{GYRO_RATE_HZ:g} Hz (seed {num['seed']})")
    lines = [title, "-" * len(title)]
    if num["quick"]:
        lines.append(f"QUICK RUN: the one-hour static record is shortened to {num['static_record_s']:.0f} s; "
                     f"its bounds are for that length (1 h: {num['bias_bound']['simple_1h_deg_h']:.2f} deg/h)")
    fmt = "  ".join(f"{{:<{x}}}" for x in w) + "  {}"
    lines.append(fmt.format(*head))
    lines += [fmt.format(*r) for r in body]
    lines.append("")
    for i, n in enumerate(notes, 1):
        lines += textwrap.wrap(f"[{i}] {n}", width=110, subsequent_indent="    ")
    lines.append("start-hold: the estimators rerun holding each gyro sample over the interval after its stamp "
                 "(lags the sampled rate by 25 ms at 20 Hz); the tool's default holds it around its stamp")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- figures

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def write_figures(res: ThesisResult, out_dir) -> list[Path]:
    """static_90s.png, drift_per_axis.png, turn_heading_error.png into ``out_dir`` (created)."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    num, s = res.numbers, res.series
    paths = []

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 7))
    r90 = num["static_90s"]
    for i, ax in enumerate(axes):
        ax.plot(s["static_t_s"], s["static_w_deg_s"][:, i], lw=0.6, label=f"gyro {'xyz'[i]}")
        ax.axhline(r90["mean_deg_s"][i], color="k", lw=1.0,
                   label=f"mean {r90['mean_deg_s'][i]:+.4f} deg/s, std {r90['std_deg_s'][i]:.4f}")
        ax.set_ylabel(f"rate {'xyz'[i]} [deg/s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time since start [s]")
    fig.suptitle(f"Static record, {r90['duration_s']:.0f} s: simulated {GYRO_PROFILE} at {GYRO_RATE_HZ:g} Hz "
                 "(thesis figs 5.29-5.31)")
    fig.tight_layout()
    p = out / "static_90s.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 5))
    x = np.arange(3)
    sd = num["static_drift"]
    a1.bar(x - 0.2, sd["thesis_deg_h"], 0.4, label="thesis (measured)")
    a1.bar(x + 0.2, sd["drift_deg_h"], 0.4, yerr=sd["measurement_precision_deg_h"],
           label="this tool (simulated; profile configured from the thesis)")
    a1.set_xticks(x, ["x", "y", "z"])
    a1.set_xlabel("gyro axis")
    a1.set_ylabel("accumulated drift [deg/h]")
    a1.set_title(f"Static drift over {sd['duration_s'] / S_PER_H:.2g} h")
    a1.grid(alpha=0.3, axis="y")
    a1.legend(fontsize=7)
    width = 0.8 / len(STATIC_ESTIMATORS)
    for j, name in enumerate(STATIC_ESTIMATORS):
        d = num["compensated_drift"][name]
        a2.bar(x - 0.4 + width * (j + 0.5), d["residual_drift_deg_h"], width,
               yerr=d["reported_sigma_deg_h"], capsize=2, label=f"{name} (±own σ)")
    bnd = num["bias_bound"]["simple_deg_h"]
    a2.axhspan(-bnd, bnd, color="grey", alpha=0.25, zorder=0, label=f"CRLB ±N/√T = {bnd:.2f} deg/h")
    c = THESIS_COMPENSATED_DRIFT_DEG_H
    a2.axhspan(-c, c, color="red", alpha=0.35, zorder=0, label=f"thesis claim ±{c:g} deg/h")
    a2.set_yscale("symlog", linthresh=0.01)
    a2.set_xticks(x, ["x", "y", "z"])
    a2.set_xlabel("gyro axis")
    a2.set_ylabel("residual drift, true - estimated bias [deg/h]")
    a2.set_title("Drift after compensation (record mean)")
    a2.grid(alpha=0.3, axis="y")
    a2.legend(fontsize=7)
    fig.tight_layout()
    p = out / "drift_per_axis.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(10, 8))
    t0 = s["turn_t0_ns"]
    tb = (s["bound_t_ns"] - t0) * 1e-9
    sig = s["bound_sigma_rad"] * RAD2DEG
    for ax, vname in zip(axes, ("start_hold", "default")):
        tg, eg = s["gyro-alone"]
        ax.plot((tg - t0) * 1e-9, eg * RAD2DEG, "k", lw=1.0, label="gyro alone (true start)")
        for name in TURN_METHODS:
            te, ee = s[f"{name}/{vname}"]
            ax.plot((te - t0) * 1e-9, ee * RAD2DEG, lw=0.9, label=name)
        ax.fill_between(tb, -sig, sig, color="grey", alpha=0.3, label="CRLB ±1σ (tilt known, bias unknown)")
        ax.set_ylabel("heading error [deg]")
        ax.set_title(f"estimators with {'the tool defaults (midpoint hold)' if vname == 'default' else 'a start-of-interval hold (25 ms late)'}",
                     fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3, loc="upper left")
    axes[-1].set_xlabel("time since start [s]")
    fig.suptitle("Heading error over the ~60 deg turn (lab-turn, 20 Hz)")
    fig.tight_layout()
    p = out / "turn_heading_error.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths


# ----------------------------------------------------------------------------- the command

def cmd_thesis(args) -> int:
    from fusion.report import emit_json
    if args.json not in (None, "-") and not Path(args.json).parent.exists():
        raise ConfigError(f"--json {args.json}: expected an existing folder, got none at {Path(args.json).parent}")

    def say(msg: str) -> None:
        print(f"fusion thesis: {msg}", file=sys.stderr, flush=True)

    if args.quick:
        say(f"QUICK RUN: the one-hour static record is shortened to {QUICK_DRIFT_S:.0f} s")
    res = run_thesis(seed=args.seed, quick=args.quick, progress=say)
    paths = write_figures(res, args.out)
    res.numbers["figures"] = [str(p) for p in paths]
    print(format_table(res.numbers))
    print("figures: " + ", ".join(str(p) for p in paths))
    if args.json:
        emit_json(res.numbers, args.json)
    return 0


def add_parser(subparsers) -> None:
    """Register ``fusion thesis`` on an argparse sub-parsers object."""
    s = subparsers.add_parser("thesis", help="the thesis's experiments on simulated mpu6050 + hmc5883l data, "
                              "each number beside its Cramer-Rao bound")
    s.add_argument("--out", default="thesis_out", metavar="DIR", help="folder for the figures (default thesis_out/)")
    s.add_argument("--json", default=None, metavar="FILE", help="write all numbers as JSON ('-' for stdout)")
    s.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"simulation seed (default {DEFAULT_SEED})")
    s.add_argument("--quick", action="store_true",
                   help=f"shorten the one-hour static record to {QUICK_DRIFT_S:.0f} s (tests)")
    s.set_defaults(func=cmd_thesis)
