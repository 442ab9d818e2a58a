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

The windows, the gate and the rest test are ``fusion.estimators.gravity_windows`` (numpy only: the MEKF
uses them without gtsam); this module is the factor.
"""
from __future__ import annotations

import math

import gtsam
import numpy as np

from fusion.constants import G0_M_S2   # standard gravity, when the site is not known

DEFAULT_GATE_M_S2 = 0.3
DEFAULT_LEVER_M = 0.1               # sensor offset from the rotation centre assumed by the rate gate
DEFAULT_MAX_RATE_RAD_S = math.sqrt(DEFAULT_GATE_M_S2 / DEFAULT_LEVER_M)
DEFAULT_SIGMA_RAD = DEFAULT_GATE_M_S2 / G0_M_S2
DEFAULT_REST_SIGMA_RAD = 0.05 / G0_M_S2                 # a MEMS accelerometer's residual bias, 0.05 m/s^2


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
