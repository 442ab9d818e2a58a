"""Gravity-referenced magnetometer heading factor (``mag_model='yaw'``): the magnetometer vector's
horizontal direction in the estimated attitude against the reference field's declination, 1 dof.

With gravity holding roll and pitch (factors/gravity.py), the magnetometer is best used for the heading
alone (as VQF, Madgwick's filter and EKF2's heading fusion do): indoors the field's dip differs from the
IGRF's by a degree or more and changes from place to place, and a 3-D field factor turns every such dip
error into a tilt error.

Model (reference frame 'ned' or 'enu'; m: a magnetometer vector in the body frame)::

    m_ref = R_ref_body m,   psi(m_ref) = atan2(east, north) of its horizontal part
    e = wrap(psi(R m) - psi(b_ref))                      (rad, 1 dof)

Right perturbation R Exp(delta): d m_ref = -R [m x] delta, so de/d delta = g^T (-R [m x]) with
g = d psi / d m_ref = (-E, N, 0) / (N^2 + E^2) in NED components, (N, -E, 0) / (N^2 + E^2) in ENU.
"""
from __future__ import annotations

import math
from functools import partial

import gtsam
import numpy as np


def heading_of_rad(v_ref: np.ndarray, frame: str) -> float:
    """Heading (east of north, rad) of a reference-frame vector's horizontal part."""
    if frame == "ned":
        return math.atan2(float(v_ref[1]), float(v_ref[0]))
    return math.atan2(float(v_ref[0]), float(v_ref[1]))


def heading_gradient(v_ref: np.ndarray, frame: str) -> np.ndarray:
    """d psi / d v_ref (3,), see the model above."""
    if frame == "ned":
        n, e = float(v_ref[0]), float(v_ref[1])
        return np.array([-e, n, 0.0]) / (n * n + e * e)
    e, n = float(v_ref[0]), float(v_ref[1])
    return np.array([n, -e, 0.0]) / (n * n + e * e)


def predict_heading_rad(R_ref_body: gtsam.Rot3, m_body: np.ndarray, frame: str) -> tuple[float, np.ndarray]:
    """Heading of R m and its (1, 3) Jacobian with respect to a right perturbation of R."""
    m = np.asarray(m_body, dtype=float)
    Rm = R_ref_body.matrix()
    v = Rm @ m
    skew_m = np.array([[0.0, -m[2], m[1]], [m[2], 0.0, -m[0]], [-m[1], m[0], 0.0]])
    return heading_of_rad(v, frame), (heading_gradient(v, frame) @ (-Rm @ skew_m))[None, :]


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _mag_heading_error(m_body, psi_ref, frame, this, values, jacobians):
    psi, J = predict_heading_rad(values.atRot3(this.keys()[0]), m_body, frame)
    if jacobians is not None:
        jacobians[0] = J
    return np.array([_wrap_pi(psi - psi_ref)])


def mag_heading_factor(key_R: int, m_body: np.ndarray, b_ref: np.ndarray, frame: str,
                       sigma_rad: float) -> gtsam.CustomFactor:
    """1-dof heading factor: the magnetometer vector's horizontal direction in the estimated attitude
    against the reference field's declination (a Python callback: one per keyframe)."""
    if frame not in ("ned", "enu"):
        raise ValueError(f"magnetometer heading factor: expected frame 'ned' or 'enu', got {frame!r}")
    if not sigma_rad > 0.0:
        raise ValueError(f"magnetometer heading factor: expected sigma > 0 rad, got {sigma_rad!r}")
    psi_ref = heading_of_rad(np.asarray(b_ref, dtype=float), frame)
    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, float(sigma_rad)), [key_R],
                              partial(_mag_heading_error, np.asarray(m_body, dtype=float), psi_ref, frame))


def keyframe_yaw_factor(key_R: int, moved_T: np.ndarray, sig_T: np.ndarray, b_ref_T: np.ndarray, frame: str):
    """``mag_model='yaw'``: one heading factor per keyframe from the mean of its samples (already in the
    keyframe's body frame), projected with the ESTIMATED attitude; the tilt is left to the gravity factors."""
    b_ref = np.asarray(b_ref_T, dtype=float).mean(axis=0)
    b_h = math.hypot(b_ref[0], b_ref[1])
    sigma_rad = float(np.sqrt(np.mean(np.asarray(sig_T) ** 2) / len(moved_T))) / b_h
    return mag_heading_factor(key_R, np.asarray(moved_T).mean(axis=0), b_ref, frame, sigma_rad)
