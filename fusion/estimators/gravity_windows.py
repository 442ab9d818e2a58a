"""The accelerometer's windows without gtsam: the specific force of a keyframe interval carried into one
body frame with the gyro, its low-dynamics gate and the rest test (the model is factors/gravity.py's
docstring). The graph's gravity factors and the MEKF's gravity updates both read them.
"""
from __future__ import annotations

import math

import numpy as np

from fusion.estimators.rotations import partial_rotations


def up_ref(frame: str) -> np.ndarray:
    """The unit 'up' vector in a local reference frame ('ned': -z, 'enu': +z)."""
    if frame == "ned":
        return np.array([0.0, 0.0, -1.0])
    if frame == "enu":
        return np.array([0.0, 0.0, 1.0])
    raise ValueError(f"gravity direction: expected frame 'ned' or 'enu', got {frame!r}")


def moved_specific_force(omega_body_rad_s: np.ndarray, accel_body_m_s2: np.ndarray, sample_t_ns: np.ndarray,
                         end_t_ns: int, bias_hat_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Held samples [t_0, end) moved into the body frame at ``end_t_ns`` with the gyro's partial rotations.

    Returns (moved (M, 3) m/s^2 of the finite rows, mask (N,) of those rows)."""
    t = np.asarray(sample_t_ns, dtype=np.int64)
    q = np.append(t, np.int64(end_t_ns))
    dR = partial_rotations(omega_body_rad_s, t, int(end_t_ns), q, bias_hat_rad_s)
    to_end = np.einsum("ji,njk->nik", dR[-1], dR[:-1])            # DeltaR(t_i -> t_end) = dR_full^T dR_i
    ok = np.all(np.isfinite(accel_body_m_s2), axis=1)
    return np.einsum("nij,nj->ni", to_end[ok], accel_body_m_s2[ok]), ok


def window_specific_force(omega_body_rad_s: np.ndarray, accel_body_m_s2: np.ndarray, sample_t_ns: np.ndarray,
                          end_t_ns: int, bias_hat_rad_s: np.ndarray) -> tuple[np.ndarray, float, int, float]:
    """Mean specific force of held samples [t_0, end) moved into the body frame at ``end_t_ns``.

    Returns (f_mean_body_m_s2 (3,), mean |omega - bias| rad/s, number of finite samples, spread m/s^2:
    the RMS distance of the moved samples from their mean). Rows with a NaN component are left out;
    with none left the mean is NaN.
    """
    rate = float(np.mean(np.linalg.norm(omega_body_rad_s - bias_hat_rad_s, axis=1)))
    if not np.all(np.isfinite(accel_body_m_s2), axis=1).any():
        return np.full(3, np.nan), rate, 0, math.nan
    moved, ok = moved_specific_force(omega_body_rad_s, accel_body_m_s2, sample_t_ns, end_t_ns, bias_hat_rad_s)
    f = moved.mean(axis=0)
    return f, rate, int(ok.sum()), float(np.sqrt(np.mean(np.sum((moved - f) ** 2, axis=1))))


def is_rest(spread_m_s2: float, rate_rad_s: float, rest_spread_m_s2: float, rest_rate_rad_s: float) -> bool:
    """A window at rest: specific-force spread and rate below VQF's rest thresholds (module docstring)."""
    return bool(spread_m_s2 < rest_spread_m_s2 and rate_rad_s < rest_rate_rad_s)


def passes_gate(f_mean_m_s2: np.ndarray, rate_rad_s: float, g_m_s2: float, gate_m_s2: float,
                max_rate_rad_s: float) -> bool:
    """Low dynamics: | |f| - g | < gate and the mean rate below max_rate (module docstring)."""
    n = float(np.linalg.norm(f_mean_m_s2))
    return bool(math.isfinite(n) and abs(n - g_m_s2) < gate_m_s2 and rate_rad_s < max_rate_rad_s)
