"""Gravity (accelerometer) direction factor for ground logs: the specific force at low dynamics points
up, which fixes roll and pitch (two degrees of freedom).

Model (body frame b, reference frame 'ned' or 'enu', specific force f in m/s^2)::

    f_body = R_ref_body^T (a_ref - g_ref) + noise,       g_ref = gravity, pointing DOWN
    at low dynamics (a_ref ~ 0):  f_body / |f_body| = R_ref_body^T up_ref

so the measured body direction of "up" is ``f / |f|`` (an accelerometer at rest reads +g along the
body axis that points up: BROAD's level IMU reads [0, 0, +9.82] with z up; PX4's FRD reads
[0, 0, -9.8] with z down: the same physics). The factor is GTSAM's
``AttitudeFactorRot3(key, nRef=Unit3(up_ref), model2, bMeasured=Unit3(f/|f|))``, whose error is zero
when ``R_ref_body * bMeasured == nRef`` (GTSAM_NOTES) and which carries 2 degrees of freedom (the
rotation about the vertical is not observed).

One factor per keyframe: the specific force of every gyro sample of the interval is moved into the END
keyframe's body frame with the gyro's partial rotation (as the magnetometer samples are,
factors/magnetometer.py) and averaged. Averaging in one frame is averaging in the (fixed) reference
frame, so a linear acceleration contributes only its mean over the interval, Delta v / T, and those
means telescope over consecutive intervals (their sum is v_end - v_start): the smoother, which links
the keyframes with the gyro, averages them away over many keyframes.

Gate (low dynamics): the interval is used when ``| |f_mean| - g | < gate_m_s2`` and the mean
bias-corrected rate is below ``max_rate_rad_s``. A horizontal acceleration of the gate's size tilts the
measured direction by up to gate / g, the default sigma (1.75 deg for a 0.3 m/s^2 gate). The rate gate
follows from the centripetal acceleration omega^2 r of a sensor r = 0.1 m from the rotation centre (a
hand-held or table-top IMU): it reaches the gate at omega = sqrt(gate / r) = 1.7 rad/s. In free fall
(an orbit: f ~ 0) the magnitude gate always rejects, so the factor is never used there.

At rest the specific force is gravity up to the accelerometer's own errors, and the gate-derived sigma
would throw that away (and with it the gyro bias that a still tilt reveals). A window counts as at rest
when the moved samples' spread about their mean is below 0.5 m/s^2 and the mean rate below 2 deg/s (the
rest thresholds of VQF: Laidig & Seel, "VQF: highly accurate IMU orientation estimation with bias
estimation and magnetic disturbance rejection", Information Fusion 91, 2023); it gets
``rest_sigma_rad``, by default 0.05 m/s^2 / g = 0.29 deg, a calibrated MEMS accelerometer's residual bias.
"""
from __future__ import annotations

import math

import gtsam
import numpy as np

from factors import gyro
from fusion.constants import G0_M_S2   # standard gravity, when the site is not known
# fusion/estimators/graph.py (rewritten on another branch this round) reads these as gravity.REST_*: the
# merge points it at fusion.constants and deletes this line
from fusion.constants import REST_RATE_RAD_S, REST_SPREAD_M_S2  # noqa: F401

DEFAULT_GATE_M_S2 = 0.3
DEFAULT_LEVER_M = 0.1               # sensor offset from the rotation centre assumed by the rate gate
DEFAULT_MAX_RATE_RAD_S = math.sqrt(DEFAULT_GATE_M_S2 / DEFAULT_LEVER_M)
DEFAULT_SIGMA_RAD = DEFAULT_GATE_M_S2 / G0_M_S2
DEFAULT_REST_SIGMA_RAD = 0.05 / G0_M_S2                 # a MEMS accelerometer's residual bias, 0.05 m/s^2


def up_ref(frame: str) -> np.ndarray:
    """The unit 'up' vector in a local reference frame ('ned': -z, 'enu': +z)."""
    if frame == "ned":
        return np.array([0.0, 0.0, -1.0])
    if frame == "enu":
        return np.array([0.0, 0.0, 1.0])
    raise ValueError(f"gravity direction: expected frame 'ned' or 'enu', got {frame!r}")


def predict_up_body(R_ref_body: gtsam.Rot3, up_ref_unit: np.ndarray) -> np.ndarray:
    """Predicted body-frame direction of 'up' (what f / |f| measures at rest): R^T up_ref."""
    return R_ref_body.unrotate(np.asarray(up_ref_unit, dtype=float))


def gravity_factor(key_R: int, f_body_m_s2: np.ndarray, up_ref_unit: np.ndarray,
                   sigma_rad: float) -> gtsam.AttitudeFactorRot3:
    """AttitudeFactorRot3 on ``key_R`` from a (low-dynamics) specific force in the body frame."""
    f = np.asarray(f_body_m_s2, dtype=float)
    n = float(np.linalg.norm(f))
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError(f"gravity factor: expected a finite non-zero specific force, got {f.tolist()}")
    if not sigma_rad > 0.0:
        raise ValueError(f"gravity factor: expected sigma > 0 rad, got {sigma_rad!r}")
    return gtsam.AttitudeFactorRot3(key_R, gtsam.Unit3(np.asarray(up_ref_unit, dtype=float)),
                                    gtsam.noiseModel.Isotropic.Sigma(2, float(sigma_rad)),
                                    gtsam.Unit3(f / n))


def moved_specific_force(omega_body_rad_s: np.ndarray, accel_body_m_s2: np.ndarray, sample_t_ns: np.ndarray,
                         end_t_ns: int, bias_hat_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Held samples [t_0, end) moved into the body frame at ``end_t_ns`` with the gyro's partial rotations.

    Returns (moved (M, 3) m/s^2 of the finite rows, mask (N,) of those rows)."""
    t = np.asarray(sample_t_ns, dtype=np.int64)
    q = np.append(t, np.int64(end_t_ns))
    dR = gyro.partial_rotations(omega_body_rad_s, t, int(end_t_ns), q, bias_hat_rad_s)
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
