"""Attitude determination from vector observations, in plain numpy (no gtsam): what the MEKF, the thesis
filter and the graph's start-up alignment share.

Every function returns ``R_ref_body`` (maps body coordinates into the reference frame: ``r = R b``) from
reference vectors ``r_ref`` and the same directions measured in the body ``b_body``.

- TRIAD (Black 1964; Shuster & Oh, "Three-axis attitude determination from vector observations", JGCD
  4(1), 1981): primary pair (r1, b1) matched exactly, secondary (r2, b2) fixes the rotation about it;
  t1 = r1, t2 = r1 x r2 / |.|, t3 = t1 x t2 (the same for the body triad); R = T_ref T_body^T.
- Wahba's problem, R minimising sum_i w_i |r_i - R b_i|^2, with the attitude profile matrix
  B = sum_i w_i r_i b_i^T:
  * ``wahba_svd``: Markley, "Attitude determination using vector observations and the singular value
    decomposition", J. Astronaut. Sci. 36(3), 1988: B = U S V^T, R = U diag(1, 1, det U det V) V^T;
  * ``davenport_q``: Davenport's q-method (Keat 1977; Markley & Crassidis 2014, sec. 5.3): the unit
    quaternion of R is the eigenvector of the largest eigenvalue of the symmetric 4x4 K built from B.
  The two solve the same problem (tests/test_attitude.py checks one against the other); SVD is what the
  alignment uses, the q-method gives the quaternion directly.
- ``align_single_vector``: the smallest rotation that maps one body vector onto its reference; the
  rotation about that vector is not determined (the "weak axis", ``weak_axis_covariance``).
- ``tilt_compensated_heading_rad``: the thesis's compass (eq. 4.10-4.12), heading from a body field and
  roll / pitch.

scipy's ``Rotation.align_vectors`` solves Wahba's problem too, but it weights and orders the pairs its own
way (and, for one pair, returns a different member of the family of solutions than the smallest
rotation); these few lines keep the exact conventions the estimators were validated with.
"""
from __future__ import annotations

import math

import numpy as np


def unit(v) -> np.ndarray:
    """``v / |v|`` (ValueError for a zero or non-finite vector)."""
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"expected a non-zero finite vector, got {v}")
    return v / n


def triad(r1_ref, b1_body, r2_ref, b2_body) -> np.ndarray:
    """R_ref_body from two vector pairs; the first pair is matched exactly."""
    def frame(v1, v2):
        t1 = unit(v1)
        t2 = unit(np.cross(v1, v2))
        return np.column_stack([t1, t2, np.cross(t1, t2)])
    return frame(r1_ref, r2_ref) @ frame(b1_body, b2_body).T


def align_single_vector(r_ref, b_body) -> np.ndarray:
    """The smallest rotation R_ref_body with R @ b_body || r_ref (the rotation about r_ref is arbitrary)."""
    a, c = unit(b_body), unit(r_ref)
    v = np.cross(a, c)
    s, cos = np.linalg.norm(v), float(a @ c)
    if s < 1e-12:
        if cos > 0:
            return np.eye(3)
        perp = unit(np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0]))
        return 2.0 * np.outer(perp, perp) - np.eye(3)
    k = v / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = np.arctan2(s, cos)
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def attitude_profile_matrix(r_ref: np.ndarray, b_body: np.ndarray, weights=None) -> np.ndarray:
    """B = sum_i w_i r_i b_i^T over rows (N, 3) of reference and body vectors (weights default 1)."""
    r_ref, b_body = np.asarray(r_ref, float), np.asarray(b_body, float)
    w = np.ones(len(r_ref)) if weights is None else np.asarray(weights, float)
    return (w[:, None, None] * r_ref[:, :, None] * b_body[:, None, :]).sum(axis=0)


def wahba_svd(r_ref: np.ndarray, b_body: np.ndarray, weights=None) -> tuple[np.ndarray, np.ndarray]:
    """Markley's SVD solution of Wahba's problem: R_ref_body minimising sum w |r - R b|^2.

    Returns (R, singular values of the attitude profile matrix): a small second singular value
    relative to the first means the vectors are nearly parallel (one axis weak).
    """
    Bm = attitude_profile_matrix(r_ref, b_body, weights)
    U, S, Vt = np.linalg.svd(Bm)
    d = np.linalg.det(U) * np.linalg.det(Vt)
    return U @ np.diag([1.0, 1.0, d]) @ Vt, S


def davenport_q(r_ref: np.ndarray, b_body: np.ndarray, weights=None) -> np.ndarray:
    """Davenport's q-method: the quaternion ``q_ref_body_wxyz`` (Hamilton, scalar first, w >= 0) solving
    Wahba's problem, the eigenvector of the largest eigenvalue of

        K = [[tr B, z^T], [z, B + B^T - tr(B) I]],   z = [B23 - B32, B31 - B13, B12 - B21]

    with B the attitude profile matrix written for the body-to-reference map (B_b = sum w b r^T).
    """
    Bb = attitude_profile_matrix(r_ref, b_body, weights).T        # sum w b r^T (Markley & Crassidis' B)
    tr = float(np.trace(Bb))
    z = np.array([Bb[1, 2] - Bb[2, 1], Bb[2, 0] - Bb[0, 2], Bb[0, 1] - Bb[1, 0]])
    K = np.empty((4, 4))
    K[0, 0] = tr
    K[0, 1:] = z
    K[1:, 0] = z
    K[1:, 1:] = Bb + Bb.T - tr * np.eye(3)
    _, vecs = np.linalg.eigh(K)
    # the eigenvector is Markley & Crassidis' (q_1:3, q_4) of the reference-to-body matrix A(q), whose
    # "-2 q4 [q x]" form is the passive (frame) rotation: A = R_ref_body^T, so the same four numbers,
    # scalar first, are the Hamilton quaternion of R_ref_body
    q_wxyz = vecs[:, -1]
    return q_wxyz if q_wxyz[0] >= 0.0 else -q_wxyz


def weak_axis_covariance(axis_ref, sigma_weak_rad: float, sigma_strong_rad: float) -> np.ndarray:
    """Covariance about the reference axes: sigma_weak along ``axis_ref``, sigma_strong across it."""
    u = unit(axis_ref)
    P = np.outer(u, u)
    return sigma_weak_rad**2 * P + sigma_strong_rad**2 * (np.eye(3) - P)


def tilt_compensated_heading_rad(m_body, roll_rad: float, pitch_rad: float) -> float:
    """Magnetic heading (rad, east of magnetic north) from a body field and tilt (thesis 4.10-4.12;
    body axes x forward, y right, z down)::

        X_h = m_x cos(theta) + m_y sin(phi) sin(theta) + m_z cos(phi) sin(theta)
        Y_h = m_y cos(phi) - m_z sin(phi)
        psi_mag = atan2(-Y_h, X_h)
    """
    mx, my, mz = (float(v) for v in m_body)
    cphi, sphi, cth, sth = math.cos(roll_rad), math.sin(roll_rad), math.cos(pitch_rad), math.sin(pitch_rad)
    x_h = mx * cth + my * sphi * sth + mz * cphi * sth
    y_h = my * cphi - mz * sphi
    return math.atan2(-y_h, x_h)


def wrap_pi(a: float) -> float:
    """An angle wrapped into [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi
