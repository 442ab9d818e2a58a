"""Gyro rotations without gtsam: the SO(3) exponential with its right Jacobian, 3x3 products, and the
partial rotations from a keyframe to instants inside its interval (numba kernels, ``fusion.estimators.jit``).

Used by the factors (``factors/gyro.py``'s preintegration, the magnetometer and gravity samples carried to
their keyframe) and by what must run without gtsam: the alignment, the attitude-free bias, the MEKF's
gravity windows. Samples are held over their interval (zero-order hold): sample k covers [t_k, t_{k+1}).
"""
from __future__ import annotations

import math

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


def own_array(x) -> np.ndarray:
    """A writable C-ordered float64 copy: numba compiles one specialisation per array layout and
    writability, and two specialisations can round differently in the last bit (seen here: the same
    samples from a read-only log and from a live stream's writable buffer gave alignments 1e-16 apart,
    which tests/test_live.py's live == run check resolves), so every caller gets the same one."""
    return np.array(x, dtype=np.float64, order="C", copy=True)


def warm_up() -> None:
    """Compile (or load from the disk cache) the partial-rotation kernel now."""
    _partial(np.zeros((2, 3)), np.full(2, 0.01), np.zeros(3), np.zeros(1, np.int64), np.zeros(1))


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
    return _partial(own_array(omega_body_rad_s).reshape(-1, 3), dt_s, own_array(bias_hat_rad_s).reshape(3),
                    idx.astype(np.int64), frac_s)
