"""Magnetometer calibration from the log itself: hard-iron offset and soft-iron matrix, attitude-independent.

Model (the simulator's, fusion.simulate.sensor_models, profiles in fusion.sensors)::

    b_meas = S b_true + h + noise          S: soft iron (3x3), h: hard iron (T)
    b_cal  = A (b_meas - h),   A = S^-1    (what ``apply_mag_calibration`` computes)

Only |b_true| is known without the attitude (it is |B_ref(t)|, the IGRF magnitude at the log's position
and time), so the fit minimises the magnitude residual (TWOSTEP's criterion: Alonso & Shuster,
"TWOSTEP: a fast robust algorithm for attitude-independent magnetometer-bias determination", J. Astron.
Sci. 50(4), 2002; and "Complete linear attitude-independent magnetometer calibration", same issue)::

    r_i = |A (b_i - h)| - |B_ref(t_i)|

over h (3) and a SYMMETRIC A (6): a rotation Q in A = Q A_sym is invisible to |.| (any attitude-free
calibration leaves the magnetometer-to-body misalignment to the attitude estimate), so A is reported as
the symmetric factor; when the true S is symmetric, A = S^-1 exactly. The start is an algebraic
least-squares ellipsoid fit (x^T M x + 2 n^T x = 1 on the samples: centre c = -M^-1 n, shape M / (1 +
c^T M c); Li & Griffiths, "Least squares ellipsoid specific fitting", GMP 2004) scaled to the median
|B_ref|, refined by scipy ``least_squares`` (soft L1 loss with a scale of 3 noise sigmas, so a few
disturbed samples do not pull the fit).

Observability: the fit needs the body to have pointed the field in many directions. ``coverage`` is the
smallest eigenvalue of the mean outer product of the unit field directions (1/3 for a full sphere, 0 for
a rotation about one axis). Below ``MIN_COVERAGE_FULL`` the soft-iron matrix is not fitted (``model
'hard-iron'``: h and a single scale), below ``MIN_COVERAGE_HARD`` nothing is fitted (ConfigError).

Residuals: ``residual_before_T`` = RMS(|b_meas| - |B_ref|), ``residual_after_T`` = RMS(|b_cal| - |B_ref|).

The reference magnitude: the IGRF magnitude along the log (site, GNSS track or orbit). Without a position,
the median measured magnitude (``reference`` = 'median'): shape and offset are still fitted, only the scale
is arbitrary. Indoors (a building's field differs from the IGRF by several uT) the fitted scale absorbs the
difference; directions, which the attitude needs, are unaffected.

The calibration file (JSON: ``fusion calibrate-mag -o``, ``--mag-calibration``) is ``logs.calibration_json``.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from fusion.constants import REST_RATE_RAD_S, REST_SPREAD_M_S2
from fusion.errors import ConfigError
from fusion.types import Measurements
from logs.calibration_json import calibration_fields, read_calibration_fields

MIN_COVERAGE_FULL = 0.05        # ~ the field swept over +-25 deg about every axis
MIN_COVERAGE_HARD = 0.005
MODELS = ("auto", "full", "hard-iron")


def _coverage(b: np.ndarray) -> float:
    u = b / np.linalg.norm(b, axis=1, keepdims=True)
    u = u - u.mean(axis=0)
    return float(np.linalg.eigvalsh(u.T @ u / len(u))[0])


def _sym(p6: np.ndarray) -> np.ndarray:
    a, b, c, d, e, f = p6
    return np.array([[a, d, e], [d, b, f], [e, f, c]])


def _sym_params(A: np.ndarray) -> np.ndarray:
    return np.array([A[0, 0], A[1, 1], A[2, 2], A[0, 1], A[0, 2], A[1, 2]])


def ellipsoid_fit(b: np.ndarray, radius: float):
    """Algebraic ellipsoid fit: (centre, symmetric A) with |A (b - c)| ~ radius; None if not an ellipsoid."""
    x, y, z = b[:, 0], b[:, 1], b[:, 2]
    s = float(np.median(np.linalg.norm(b, axis=1)))          # conditioning: fit in units of the data's size
    D = np.column_stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x * s, 2 * y * s, 2 * z * s]) / s**2
    v, *_ = np.linalg.lstsq(D, np.ones(len(b)), rcond=None)
    M = _sym(v[:6])                                       # quadric in u = b / s: u^T M u + 2 n^T u = 1
    n = v[6:9]
    try:
        c_u = -np.linalg.solve(M, n)
    except np.linalg.LinAlgError:
        return None
    k = 1.0 + float(c_u @ M @ c_u)                        # (u - c_u)^T (M / k) (u - c_u) = 1
    w, V = np.linalg.eigh(0.5 * (M + M.T) / k)
    if not (k > 0 and np.all(w > 0)):
        return None
    A = (V * np.sqrt(w)) @ V.T * (radius / s)             # |A (b - c)| = radius
    return c_u * s, A


@dataclasses.dataclass(frozen=True)
class MagCalibration:
    hard_iron_T: np.ndarray          # (3,) h
    soft_iron_inv: np.ndarray        # (3, 3) A, symmetric: b_cal = A (b_meas - h)
    model: str                       # 'full' | 'hard-iron'
    reference: str                   # 'igrf' | 'median'
    residual_before_T: float
    residual_after_T: float
    coverage: float
    samples: int
    source: str = ""


def reference_magnitude_T(meas: Measurements, t_ns: np.ndarray) -> tuple[np.ndarray, str]:
    """|B_ref| at t_ns from the log's position (IGRF), else the median measured magnitude."""
    from fusion import field
    if meas.has_position:
        b = field.reference_field_T(meas, "eci" if field.position_source(meas) == "orbit" else "ned", t_ns)
        return np.linalg.norm(b, axis=1), "igrf"
    ok = np.all(np.isfinite(meas.b_body_T), axis=1)
    return np.full(len(t_ns), float(np.median(np.linalg.norm(meas.b_body_T[ok], axis=1)))), "median"


def fit_mag_calibration(meas: Measurements, model: str = "auto", max_samples: int = 20000) -> MagCalibration:
    """Fit hard and soft iron to the log's magnetometer (module docstring)."""
    from scipy.optimize import least_squares
    if model not in MODELS:
        raise ConfigError(f"calibration model: expected one of {MODELS}, got {model!r}")
    ok = np.all(np.isfinite(meas.b_body_T), axis=1)
    b_all, t_all = meas.b_body_T[ok], meas.mag_t_ns[ok]
    if len(b_all) < 20:
        raise ConfigError(f"{meas.source or 'log'}: magnetometer calibration: expected at least 20 finite samples, "
                          f"got {len(b_all)}")
    step = max(1, int(math.ceil(len(b_all) / max_samples)))   # thin long logs evenly (the fit needs shape)
    b, t = b_all[::step], t_all[::step]
    ref, reference = reference_magnitude_T(meas, t)
    cov = _coverage(b)
    if model == "auto":
        model = "full" if cov >= MIN_COVERAGE_FULL else "hard-iron"
    if cov < MIN_COVERAGE_HARD:
        raise ConfigError(f"{meas.source or 'log'}: magnetometer calibration: expected the field to sweep many body "
                          f"directions (coverage >= {MIN_COVERAGE_HARD}; 1/3 = a full sphere), got {cov:.4f}: "
                          f"rotate the sensor through all orientations")
    if model == "full" and cov < MIN_COVERAGE_FULL:
        raise ConfigError(f"{meas.source or 'log'}: magnetometer calibration 'full': expected coverage >= "
                          f"{MIN_COVERAGE_FULL} to fit a soft-iron matrix, got {cov:.4f}; use model 'hard-iron'")
    r_med = float(np.median(ref))
    start = ellipsoid_fit(b, r_med) if model == "full" else None
    if start is None:
        c0 = b.mean(axis=0)
        A0 = np.eye(3) * r_med / float(np.median(np.linalg.norm(b - c0, axis=1)))
    else:
        c0, A0 = start
    scale = r_med          # parameters in units of the field: h / r, A as is
    # soft-L1 scale: ~3 noise sigmas, from the sample-to-sample spread of the magnitude
    mag = np.linalg.norm(b_all, axis=1)
    noise = float(np.median(np.abs(np.diff(mag)))) / 0.6745 / math.sqrt(2.0) if len(mag) > 2 else 0.0
    f_scale = max(3.0 * noise, 1e-3 * r_med) / r_med

    if model == "full":
        def unpack(p):
            return p[:3] * scale, _sym(p[3:9])
        p0 = np.concatenate([c0 / scale, _sym_params(A0)])
    else:
        def unpack(p):
            return p[:3] * scale, np.eye(3) * p[3]
        p0 = np.concatenate([c0 / scale, [A0[0, 0]]])

    def resid(p):
        h, A = unpack(p)
        return (np.linalg.norm((b - h) @ A.T, axis=1) - ref) / r_med

    sol = least_squares(resid, p0, loss="soft_l1", f_scale=f_scale, x_scale="jac", max_nfev=200)
    h, A = unpack(sol.x)
    if np.linalg.det(A) < 0:
        A = -A
    ref_all, _ = reference_magnitude_T(meas, t_all) if step > 1 else (ref, reference)
    before = float(np.sqrt(np.mean((np.linalg.norm(b_all, axis=1) - ref_all) ** 2)))
    after = float(np.sqrt(np.mean((np.linalg.norm((b_all - h) @ A.T, axis=1) - ref_all) ** 2)))
    return MagCalibration(hard_iron_T=h, soft_iron_inv=A, model=model, reference=reference, residual_before_T=before,
                          residual_after_T=after, coverage=cov, samples=int(len(b_all)), source=meas.source)


def apply_mag_calibration(meas: Measurements, cal) -> Measurements:
    """Measurements with ``b_cal = A (b_meas - h)`` (NaN rows stay NaN). ``cal``: MagCalibration or its dict."""
    if isinstance(cal, dict):
        cal = calibration_from_dict(cal)
    b = (meas.b_body_T - cal.hard_iron_T) @ np.asarray(cal.soft_iron_inv).T
    notes = dict(meas.notes)
    notes["mag_calibration"] = {"model": cal.model, "hard_iron_T": [float(v) for v in cal.hard_iron_T],
                                "source": cal.source}
    return dataclasses.replace(meas, b_body_T=np.ascontiguousarray(b), notes=notes)


def calibration_from_dict(d: dict, path: str = "calibration") -> MagCalibration:
    """A calibration file's JSON object (validated by ``logs.calibration_json``) as a ``MagCalibration``."""
    return MagCalibration(**calibration_fields(d, path))


def load_mag_calibration(path) -> MagCalibration:
    """The calibration file at ``path`` (``logs.calibration_json``: format and checks) as a ``MagCalibration``."""
    return MagCalibration(**read_calibration_fields(path))


# ----------------------------------------------------------------------------- noise from the log itself

REST_WINDOW_S = 0.5


@dataclasses.dataclass(frozen=True)
class RealSensorNoise:
    """Noise settings derived from a real log (``real_sensor_noise``); ``overrides()`` feeds EstimatorConfig."""

    gyro_noise_density_rad_s_sqrt_hz: float
    mag_sigma_T: float                    # per sample, inflated for the disturbance's correlation
    mag_disturbance_T: float              # spread of |B| over the log
    mag_noise_T: float                    # per-sample white noise at rest
    gyro_bias_rest_rad_s: np.ndarray      # mean gyro over the rest windows
    rest_windows: int
    windows: int

    def overrides(self) -> dict:
        return {"gyro_noise_density_rad_s_sqrt_hz": self.gyro_noise_density_rad_s_sqrt_hz,
                "mag_sigma_T": self.mag_sigma_T}


def real_sensor_noise(meas: Measurements, keyframe_dt_s: float) -> RealSensorNoise:
    """Gyro white noise and a magnetometer sigma from the log, for sensors without a profile.

    - rest windows (``REST_WINDOW_S`` long): mean rate below 2 deg/s and, with an accelerometer, its spread
      below 0.5 m/s^2 (VQF's rest thresholds). Gyro noise density from the Allan deviation at tau = T, the
      window length, over consecutive rest windows: sigma_A(T)^2 = <(mean_k+1 - mean_k)^2> / 2 = nd^2 / T
      (median over the axes; a sensor's own low-pass does not lower it, unlike a per-sample std). Without
      rest windows: ConfigError.
    - magnetometer: a building's (or vehicle's) field disturbance is not white: it changes with position
      and orientation, slowly against the sample rate, so the samples of one keyframe share it. Its size is
      the spread (std) of |B| over the log; the per-sample sigma is that spread times sqrt(samples per
      keyframe), so that a keyframe's samples together count as ONE measurement of the disturbed field
      (never below the white noise measured at rest).
    """
    t, w = meas.gyro_t_ns, meas.omega_body_rad_s
    dt_s = float(np.median(np.diff(t))) * 1e-9
    n_win = max(2, int(round(REST_WINDOW_S / dt_s)))
    k = len(t) // n_win
    if k < 1:
        raise ConfigError(f"{meas.source or 'log'}: expected at least {REST_WINDOW_S} s of gyro data, got {len(t)} samples")
    W = w[:k * n_win].reshape(k, n_win, 3)
    finite = np.all(np.isfinite(W), axis=(1, 2))
    rate = np.linalg.norm(np.where(np.isfinite(W), W, 0.0), axis=2).mean(axis=1)
    rest = finite & (rate < REST_RATE_RAD_S)
    if meas.accel_body_m_s2 is not None:
        A = meas.accel_body_m_s2[:k * n_win].reshape(k, n_win, 3)
        spread = np.sqrt(np.mean(np.sum((A - A.mean(axis=1, keepdims=True)) ** 2, axis=2), axis=1))
        rest &= np.isfinite(spread) & (spread < REST_SPREAD_M_S2)
    if not rest.any():
        raise ConfigError(f"{meas.source or 'log'}: expected rest phases (mean rate < 2 deg/s over {REST_WINDOW_S} s) "
                          f"to measure the gyro noise, got none")
    # white noise from the Allan deviation at tau = the window: sigma_A(T) = nd / sqrt(T) (unlike the
    # per-sample std, this is not lowered by a sensor's own low-pass filter); consecutive rest windows
    means = W.mean(axis=1)
    pair = rest[1:] & rest[:-1]
    T_s = n_win * dt_s
    if pair.sum() >= 3:
        d = means[1:][pair] - means[:-1][pair]
        nd = float(np.median(np.sqrt(np.mean(d**2, axis=0) / 2.0))) * math.sqrt(T_s)
    else:
        nd = float(np.median(W[rest].std(axis=1))) * math.sqrt(dt_s)
    bias = W[rest].reshape(-1, 3).mean(axis=0)
    ok = np.all(np.isfinite(meas.b_body_T), axis=1)
    b = meas.b_body_T[ok]
    mag = np.linalg.norm(b, axis=1)
    disturbance = float(np.std(mag))
    # white noise: sample-to-sample differences (robust), per axis, over the whole log
    noise = float(np.median(np.abs(np.diff(b, axis=0)))) / 0.6745 / math.sqrt(2.0) if len(b) > 2 else disturbance
    f_mag = 1e9 / float(np.median(np.diff(meas.mag_t_ns[ok]))) if ok.sum() > 2 else 1.0
    per_kf = max(1.0, f_mag * keyframe_dt_s)
    sigma = max(noise, disturbance * math.sqrt(per_kf))
    return RealSensorNoise(gyro_noise_density_rad_s_sqrt_hz=nd, mag_sigma_T=sigma, mag_disturbance_T=disturbance,
                           mag_noise_T=noise, gyro_bias_rest_rad_s=bias, rest_windows=int(rest.sum()), windows=int(k))
