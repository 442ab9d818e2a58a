"""Gyro preintegration between keyframes: GTSAM's ``PreintegratedAhrsMeasurements`` / ``AHRSFactor``.

Model (rad, rad/s; body frame b, reference frame n)::

    omega_meas(t) = omega_true(t) + b_gyro + w(t),   E[w w^T] = nd^2 * I * delta(t)   (nd: rad/s/sqrt(Hz))
    R_n_b(j) = R_n_b(i) * DeltaR_ij(b_gyro),  DeltaR_ij = prod_k Exp((omega_meas_k - b_hat) dt_k)

and to first order in the bias change ``DeltaR_ij(b) = DeltaR_ij(b_hat) Exp(J_b (b - b_hat))``.
GTSAM 4.3.0's error is ``e = R_j.localCoordinates(R_i * DeltaR_ij(b))`` (3-vector, rad), whitened by the
preintegrated covariance ``preintMeasCov`` (= nd^2 * Delta t_ij for small rotations).
The bias key holds a plain ``numpy`` 3-vector, not ``imuBias.ConstantBias`` (GTSAM_NOTES).

Samples are held over their interval (zero-order hold): sample k covers [t_k, t_{k+1}).
``partial_rotations`` gives the rotation from a keyframe to any instant inside its interval with the
same hold convention, so magnetometer samples between keyframes can be moved into the keyframe's body
frame instead of being dropped (see factors/magnetometer.py).

Speed: both loops over the samples are numba kernels (``fusion.estimators.jit``). GTSAM's own
``integrateMeasurement`` costs ~1.3 us a call from Python plus the loop (GTSAM_NOTES), about 0.15 ms per
keyframe at 100 Hz, on the live update's critical path; so ``preintegrate`` runs GTSAM's recursion
(``PreintegratedRotation::integrateGyroMeasurement`` and ``PreintegratedAhrsMeasurements``' covariance
propagation, without a body-sensor pose) in one compiled call and hands the result to GTSAM's member-wise
``PreintegratedAhrsMeasurements`` constructor, so the factor is GTSAM's ``AHRSFactor`` unchanged; it equals
GTSAM's loop to rounding (tests/test_factors.py).
"""
from __future__ import annotations

import math

import gtsam
import numpy as np

from fusion.estimators.jit import maybe_njit


@maybe_njit
def exp_jr(v, R, Jr):
    """Rodrigues: Exp(v) into R and the right Jacobian Jr(v) into Jr (Taylor series below 1e-4 rad)."""
    x, y, z = v[0], v[1], v[2]
    th2 = x * x + y * y + z * z
    if th2 < 1e-8:
        a, b, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = math.sqrt(th2)
        a, b, c = math.sin(th) / th, (1.0 - math.cos(th)) / th2, (th - math.sin(th)) / (th2 * th)
    # K = skew(v), K^2 = v v^T - th2 I
    kxy, kxz, kyz = x * y, x * z, y * z
    R[0, 0] = 1.0 + b * (x * x - th2)
    R[1, 1] = 1.0 + b * (y * y - th2)
    R[2, 2] = 1.0 + b * (z * z - th2)
    Jr[0, 0] = 1.0 + c * (x * x - th2)
    Jr[1, 1] = 1.0 + c * (y * y - th2)
    Jr[2, 2] = 1.0 + c * (z * z - th2)
    R[0, 1], R[1, 0] = b * kxy - a * z, b * kxy + a * z
    R[0, 2], R[2, 0] = b * kxz + a * y, b * kxz - a * y
    R[1, 2], R[2, 1] = b * kyz - a * x, b * kyz + a * x
    Jr[0, 1], Jr[1, 0] = c * kxy + b * z, c * kxy - b * z
    Jr[0, 2], Jr[2, 0] = c * kxz - b * y, c * kxz + b * y
    Jr[1, 2], Jr[2, 1] = c * kyz + b * x, c * kyz - b * x



@maybe_njit
def mul3(A, B, out):
    """out = A B for 3x3 (explicit loops: numba's ``@`` calls BLAS per product, 20x slower at this size)."""
    for r in range(3):
        for c in range(3):
            out[r, c] = A[r, 0] * B[0, c] + A[r, 1] * B[1, c] + A[r, 2] * B[2, c]


@maybe_njit
def propagate_cov(inc, cov, q_psd, h, T):
    """One sample of GTSAM's preintegrated rotation covariance: cov <- inc^T cov inc + Q h (T: 3x3 scratch)."""
    for r in range(3):                    # T = inc^T cov
        for c in range(3):
            T[r, c] = inc[0, r] * cov[0, c] + inc[1, r] * cov[1, c] + inc[2, r] * cov[2, c]
    for r in range(3):                    # cov = T inc + Q h
        for c in range(3):
            cov[r, c] = T[r, 0] * inc[0, c] + T[r, 1] * inc[1, c] + T[r, 2] * inc[2, c] + q_psd[r, c] * h


@maybe_njit
def _preintegrate(omega, dt, bias_hat, q_psd):
    """GTSAM's recursion, sample k: inc = Exp((w_k - b) dt_k), DeltaR <- DeltaR inc,
    D <- inc^T D - Jr dt_k, Sigma <- inc^T Sigma inc + Q dt_k. Returns (DeltaR, D, Sigma, sum dt)."""
    dR = np.eye(3)
    D = np.zeros((3, 3))
    cov = np.zeros((3, 3))
    T = np.zeros((3, 3))
    theta = np.zeros(3)
    inc = np.zeros((3, 3))
    Jr = np.zeros((3, 3))
    t_sum = 0.0
    for k in range(omega.shape[0]):
        h = dt[k]
        for r in range(3):
            theta[r] = (omega[k, r] - bias_hat[r]) * h
        exp_jr(theta, inc, Jr)
        for r in range(3):                    # D = inc^T D - Jr h
            for c in range(3):
                T[r, c] = inc[0, r] * D[0, c] + inc[1, r] * D[1, c] + inc[2, r] * D[2, c] - Jr[r, c] * h
        D[:, :] = T
        propagate_cov(inc, cov, q_psd, h, T)
        mul3(dR, inc, T)
        dR[:, :] = T
        t_sum += h
    return dR, D, cov, t_sum


@maybe_njit
def _partial(omega, dt, bias_hat, idx, frac_s):
    """cum_k = prod_{i<k} Exp((w_i - b) dt_i) (the edges), then cum_idx[q] Exp((w_idx[q] - b) frac_s[q])."""
    n = omega.shape[0]
    cum = np.empty((n + 1, 3, 3))
    cum[0] = np.eye(3)
    theta = np.zeros(3)
    inc = np.zeros((3, 3))
    Jr = np.zeros((3, 3))
    top = 0
    for q in range(idx.shape[0]):             # only as far as the last query needs
        top = max(top, idx[q])
    for k in range(top):
        for r in range(3):
            theta[r] = (omega[k, r] - bias_hat[r]) * dt[k]
        exp_jr(theta, inc, Jr)
        mul3(cum[k], inc, cum[k + 1])
    out = np.empty((idx.shape[0], 3, 3))
    for q in range(idx.shape[0]):
        i = idx[q]
        for r in range(3):
            theta[r] = (omega[i, r] - bias_hat[r]) * frac_s[q]
        exp_jr(theta, inc, Jr)
        mul3(cum[i], inc, out[q])
    return out


def _own(x) -> np.ndarray:
    """A writable C-ordered float64 copy: numba compiles one specialisation per array layout and
    writability, and two specialisations can round differently in the last bit (seen here: the same
    samples from a read-only log and from a live stream's writable buffer gave alignments 1e-16 apart,
    which tests/test_live.py's live == run check resolves), so every caller gets the same one."""
    return np.array(x, dtype=np.float64, order="C", copy=True)


def warm_up() -> None:
    """Compile (or load from the disk cache) the kernels now, not inside the first keyframe update."""
    w = np.zeros((2, 3))
    _preintegrate(w, np.full(2, 0.01), np.zeros(3), np.eye(3))
    _partial(w, np.full(2, 0.01), np.zeros(3), np.zeros(1, np.int64), np.zeros(1))


def rotation_params(noise_density_rad_s_sqrt_hz: float) -> gtsam.PreintegratedRotationParams:
    """Preintegration parameters with the gyro's white-noise PSD (GTSAM's default is 1 (rad/s)^2/Hz)."""
    if not noise_density_rad_s_sqrt_hz > 0.0:
        raise ValueError(f"gyro noise density must be > 0 rad/s/sqrt(Hz), got {noise_density_rad_s_sqrt_hz!r}")
    params = gtsam.PreintegratedRotationParams()
    params.setGyroscopeCovariance(noise_density_rad_s_sqrt_hz**2 * np.eye(3))
    return params


def preintegrate(params: gtsam.PreintegratedRotationParams, omega_body_rad_s: np.ndarray,
                 dt_s: np.ndarray, bias_hat_rad_s: np.ndarray) -> gtsam.PreintegratedAhrsMeasurements:
    """Preintegrate gyro samples (n, 3) held for dt_s (n,) about the bias linearisation point (GTSAM's
    ``integrateMeasurement`` recursion in one compiled call: module docstring)."""
    b = _own(bias_hat_rad_s).reshape(3)
    dR, D, cov, t_sum = _preintegrate(_own(omega_body_rad_s).reshape(-1, 3), _own(dt_s).reshape(-1), b,
                                      _own(params.getGyroscopeCovariance()))
    return gtsam.PreintegratedAhrsMeasurements(params, b, t_sum, gtsam.Rot3(dR), D, cov)


def gyro_factor(key_R_i: int, key_R_j: int, key_B_i: int,
                pim: gtsam.PreintegratedAhrsMeasurements) -> gtsam.AHRSFactor:
    """The preintegrated rotation factor between keyframes i and j with the bias of interval i."""
    return gtsam.AHRSFactor(key_R_i, key_R_j, key_B_i, pim)


def partial_rotations(omega_body_rad_s: np.ndarray, sample_t_ns: np.ndarray, end_t_ns: int,
                      query_t_ns: np.ndarray, bias_hat_rad_s: np.ndarray) -> np.ndarray:
    """Rotation matrices DeltaR(t_0 -> t_q), (Q, 3, 3), for query times inside [t_0, end_t_ns].

    ``sample_t_ns[0]`` is the keyframe time t_0; sample k is held until sample k+1 (the last until
    ``end_t_ns``). Bias-corrected with ``bias_hat_rad_s``.
    """
    n = len(sample_t_ns)
    edges_ns = np.append(sample_t_ns, end_t_ns)
    dt_s = np.diff(edges_ns) * 1e-9
    query_t_ns = np.asarray(query_t_ns, dtype=np.int64)
    idx = np.clip(np.searchsorted(edges_ns, query_t_ns, side="right") - 1, 0, n - 1)
    frac_s = (query_t_ns - edges_ns[idx]) * 1e-9
    return _partial(_own(omega_body_rad_s).reshape(-1, 3), dt_s, _own(bias_hat_rad_s).reshape(3),
                    idx.astype(np.int64), frac_s)
