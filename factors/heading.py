"""Heading (yaw) factor for ground tests: the thesis's tilt-compensated compass heading against the
IGRF declination at the site.

Compass (thesis eq. 4.10-4.12; body axes x forward, y right, z down; roll phi, pitch theta)::

    X_h = m_x cos(theta) + m_y sin(phi) sin(theta) + m_z cos(phi) sin(theta)
    Y_h = m_y cos(phi) - m_z sin(phi)
    psi_mag = atan2(-Y_h, X_h)                    (magnetic heading)
    psi     = psi_mag + declination               (geographic heading in NED)

Factor on R_ned_body (ZYX yaw = atan2(R[1,0], R[0,0]))::

    e = wrap(yaw(R) - psi)                        (rad, 1-dof)

Right-perturbation Jacobian: with R -> R Exp(delta),
d r00 = R01 dz - R02 dy, d r10 = R11 dz - R12 dy, d yaw = (r00 d r10 - r10 d r00) / (r00^2 + r10^2).
A CustomFactor (a Python callback, ~5 us per linearisation) is acceptable here: ground tests carry at
most one heading factor per keyframe and GTSAM has no wrapped Rot3 yaw factor.
"""
from __future__ import annotations

import math
from functools import partial

import gtsam
import numpy as np

from fusion.attitude import tilt_compensated_heading_rad, wrap_pi


def yaw_and_jacobian(R_ned_body: gtsam.Rot3) -> tuple[float, np.ndarray]:
    m = R_ned_body.matrix()
    r00, r10 = m[0, 0], m[1, 0]
    den = r00 * r00 + r10 * r10
    jac = np.array([[0.0, -(r00 * m[1, 2] - r10 * m[0, 2]) / den, (r00 * m[1, 1] - r10 * m[0, 1]) / den]])
    return math.atan2(r10, r00), jac


def _heading_error(psi_rad, this, values, jacobians):
    yaw, jac = yaw_and_jacobian(values.atRot3(this.keys()[0]))
    if jacobians is not None:
        jacobians[0] = jac
    return np.array([wrap_pi(yaw - psi_rad)])


def heading_factor(key_R: int, m_body_T, roll_rad: float, pitch_rad: float, declination_rad: float,
                   sigma_rad: float) -> gtsam.CustomFactor:
    """Yaw factor from one magnetometer sample, its tilt, and the site's IGRF declination."""
    psi = tilt_compensated_heading_rad(m_body_T, roll_rad, pitch_rad) + declination_rad
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma_rad), [key_R],
                              partial(_heading_error, psi))


def keyframe_heading_factor(key_R: int, moved_T: np.ndarray, sig_T: np.ndarray, b_ref_T: np.ndarray,
                            f_body_m_s2: np.ndarray):
    """One thesis compass heading per keyframe (``mag_model='heading'``): the mean of its magnetometer samples
    (already in the keyframe's body frame), tilt from the specific force ``f_body_m_s2`` around it, declination
    from the reference field (ned); None without a finite specific force."""
    f = np.asarray(f_body_m_s2, dtype=float)
    if not np.all(np.isfinite(f)):
        return None
    roll = math.atan2(-f[1], -f[2])
    pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
    b_ned = np.asarray(b_ref_T, dtype=float).mean(axis=0)
    decl = math.atan2(b_ned[1], b_ned[0])
    b_h = math.hypot(b_ned[0], b_ned[1])
    # per-sample direction noise across the horizontal field, averaged over the n samples
    sigma_rad = float(np.sqrt(np.mean(np.asarray(sig_T) ** 2) / len(moved_T))) / b_h
    return heading_factor(key_R, np.asarray(moved_T).mean(axis=0), roll, pitch, decl, sigma_rad)
