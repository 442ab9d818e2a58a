"""The MEKF's loop in numpy: the fallback without numba and the benchmark's baseline. The same equations
as ``fusion.estimators.mekf_kernels`` (agreement to 1e-9 relative, tests/test_kalman.py), with the holds
between two magnetometer epochs propagated together.
"""
from __future__ import annotations

import math

import numpy as np

from fusion.estimators.jit import HAVE_NUMBA
from fusion.estimators.mekf_kernels import SERIES_BELOW_RAD, dip_gate, so3_coefficients

_EYE3 = np.eye(3)


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def quat_mult(q, r):
    w0, x0, y0, z0 = q
    w1, x1, y1, z1 = r
    return np.array([w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1, w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
                     w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1, w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1])


def _quat_to_matrix(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _so3_coefficients_py(th2):
    return so3_coefficients.py_func(th2) if HAVE_NUMBA else so3_coefficients(th2)


def _so3_coefficients_vec(th2: np.ndarray):
    """``so3_coefficients`` over arrays (the same series below SERIES_BELOW_RAD)."""
    th4 = th2 * th2
    small = th2 < SERIES_BELOW_RAD * SERIES_BELOW_RAD
    th = np.sqrt(np.where(small, 1.0, th2))
    sn, cs = np.sin(th), np.cos(th)
    c = np.where(small, 0.5 - th2 / 24.0 + th4 / 720.0, (1.0 - cs) / np.where(small, 1.0, th2))
    d = np.where(small, 1.0 / 6.0 - th2 / 120.0 + th4 / 5040.0, (th - sn) / (th * th * th))
    hs = np.where(small, 0.5 - th2 / 48.0 + th4 / 3840.0, np.sin(0.5 * th) / th)
    hc = np.where(small, 1.0 - th2 / 8.0 + th4 / 384.0, np.cos(0.5 * th))
    return c, d, hs, hc


def _propagate_interval_np(q, b, P, omega_k, dt_k, nd2, rw2, clip_steps=None, clip_var=None):
    """All holds between two magnetometer epochs at once (the numpy path; module docstring).

    With the reference-frame error every step's Phi_k = [[I, B_k], [0, I]], so the interval's product is
    [[I, sum B_k], [0, I]] and its noise sum_k Phi_(k+1..n) Q_k Phi_(k+1..n)^T with
    Phi_(k+1..n) = [[I, S_k], [0, I]], S_k = sum_(j > k) B_j: the same P as the per-step recursion.
    """
    phi = (omega_k - b) * dt_k[:, None]                              # (n, 3)
    th2 = np.einsum("ni,ni->n", phi, phi)
    c, d, hs, hc = _so3_coefficients_vec(th2)
    n = len(dt_k)
    q_steps = np.empty((n, 4))                                       # attitude at the start of each step
    w, x, y, z = (float(v) for v in q)
    for k in range(n):
        q_steps[k] = (w, x, y, z)
        aw, ax, ay, az = float(hc[k]), float(hs[k] * phi[k, 0]), float(hs[k] * phi[k, 1]), float(hs[k] * phi[k, 2])
        w, x, y, z = (w * aw - x * ax - y * ay - z * az, w * ax + x * aw + y * az - z * ay,
                      w * ay - x * az + y * aw + z * ax, w * az + x * ay - y * ax + z * aw)
        nrm = math.sqrt(w * w + x * x + y * y + z * z)
        w, x, y, z = w / nrm, x / nrm, y / nrm, z / nrm
    q[:] = (w, x, y, z)
    Rk = _quat_to_matrix_vec(q_steps)                                # (n, 3, 3)
    Kx = np.zeros((n, 3, 3))
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -phi[:, 2], phi[:, 1], -phi[:, 0]
    Kx[:, 1, 0], Kx[:, 2, 0], Kx[:, 2, 1] = phi[:, 2], -phi[:, 1], phi[:, 0]
    Jl = (c[:, None, None] * Kx + d[:, None, None] * np.einsum("ni,nj->nij", phi, phi)
          + (1.0 - d * th2)[:, None, None] * _EYE3)
    Bk = -dt_k[:, None, None] * np.einsum("nij,njk->nik", Rk, Jl)
    S = np.cumsum(Bk[::-1], axis=0)[::-1]                            # S[k] = sum_(j >= k) B_j
    S_after = np.concatenate([S[1:], np.zeros((1, 3, 3))])           # sum_(j > k) B_j
    q11 = nd2 * dt_k + rw2 * dt_k**3 / 3.0
    q12 = -0.5 * rw2 * dt_k**2
    q22 = rw2 * dt_k
    SRt = np.einsum("nij,nkj->nik", S_after, Rk)
    Q11 = (q11.sum() * _EYE3 + np.einsum("n,nij->ij", q12, SRt + np.swapaxes(SRt, 1, 2))
           + np.einsum("n,nij,nkj->ik", q22, S_after, S_after))
    Q12 = np.einsum("n,nij->ij", q12, Rk) + np.einsum("n,nij->ij", q22, S_after)
    Bs = S[0]
    V = P[:3, 3:] + Bs @ P[3:, 3:]
    P11 = P[:3, :3] + Bs @ P[3:, :3] + V @ Bs.T + Q11
    P[:3, :3] = 0.5 * (P11 + P11.T)
    P[:3, 3:] = V + Q12
    P[3:, :3] = (V + Q12).T
    P[3:, 3:] += q22.sum() * _EYE3
    if clip_steps is not None and len(clip_steps):
        # clipped runs ending at these steps (fusion.saturation): R diag(v) R^T with R the attitude after the
        # step; the attitude-only noise passes the later steps' Phi = [[I, S], [0, I]] unchanged
        R_after = np.concatenate([Rk[1:], _quat_to_matrix_vec(q[None])])[clip_steps]
        P[:3, :3] += np.einsum("nij,nj,nkj->ik", R_after, clip_var, R_after)


def _quat_to_matrix_vec(q):
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
                     np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
                     np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def _update_np(q, b, P, bm, br, r_var):
    y = _quat_to_matrix(q) @ bm - br
    H = np.zeros((3, 6))
    H[:, :3] = _skew(br)
    S = H @ P @ H.T + r_var * np.eye(3)
    S = 0.5 * (S + S.T)
    Si = np.linalg.inv(S)
    K = P @ H.T @ Si
    dx = K @ y
    IKH = np.eye(6) - K @ H
    Pn = IKH @ P @ IKH.T + r_var * K @ K.T
    P[:] = 0.5 * (Pn + Pn.T)
    th2 = float(dx[:3] @ dx[:3])
    s, c, d, hs, hc = _so3_coefficients_py(th2)
    qn = quat_mult(np.array([hc, hs * dx[0], hs * dx[1], hs * dx[2]]), q)
    q[:] = qn / np.linalg.norm(qn)
    b += dx[3:]
    return float(y @ Si @ y), float(np.log(np.linalg.det(S)))


def _update_heading_np(q, b, P, bm, br, r_var, enu):
    v = _quat_to_matrix(q) @ bm
    i_n, i_e = (1, 0) if enu else (0, 1)
    n, e = v[i_n], v[i_e]
    y = math.atan2(e, n) - math.atan2(br[i_e], br[i_n])
    y = (y + math.pi) % (2.0 * math.pi) - math.pi
    g = np.zeros(3)
    g[i_n], g[i_e] = -e / (n * n + e * e), n / (n * n + e * e)
    H = np.zeros(6)
    H[:3] = g @ _skew(v)
    S = float(H @ P @ H) + r_var
    K = P @ H / S
    IKH = np.eye(6) - np.outer(K, H)
    Pn = IKH @ P @ IKH.T + r_var * np.outer(K, K)
    P[:] = 0.5 * (Pn + Pn.T)
    dx = K * y
    s, c, d, hs, hc = _so3_coefficients_py(float(dx[:3] @ dx[:3]))
    qn = quat_mult(np.array([hc, hs * dx[0], hs * dx[1], hs * dx[2]]), q)
    q[:] = qn / np.linalg.norm(qn)
    b += dx[3:]
    return y * y / S, math.log(S)


def run_numpy(gyro_t, omega, mag_t, b_meas, b_ref, m0, m1, i, t_cur, q, b, P, J, nd2, rw2, r_var,
               yaw_mode, g_meas, g_use, g_ref, g_var, dip_gate_rad, dip_ref, reopen_ns, clip_rows, clip_var,
               dip_since, out_q, out_b, out_P, out_nis, out_J, out_gated):
    """The same filter as ``run_compiled`` in numpy (the fallback and the benchmark baseline): the holds
    between two epochs are propagated together (``_propagate_interval_np``), the update is the same."""
    Rk = np.empty((3, 3))                    # dip_gate's scratch
    for m in range(m0, m1):
        tm = int(mag_t[m])
        i_end = int(np.searchsorted(gyro_t, tm, side="right") - 1)
        starts = np.concatenate([[t_cur], gyro_t[i + 1:i_end + 1]])
        ends = np.concatenate([gyro_t[i + 1:i_end + 1], [tm]])
        dt_k = (ends - starts) * 1e-9
        held = np.arange(i, i_end + 1)
        keep = dt_k > 0.0
        dt_k, held = dt_k[keep], held[keep]
        c0, c1 = np.searchsorted(clip_rows, [i, i_end])      # runs whose last hold completes in this epoch
        steps = np.searchsorted(held, clip_rows[c0:c1])
        for h in range(q.shape[0]):
            if len(dt_k):
                _propagate_interval_np(q[h], b[h], P[h], omega[held], dt_k, nd2, rw2, steps, clip_var[c0:c1])
        i, t_cur = i_end, tm
        for h in range(q.shape[0]):
            gated = dip_gate_rad > 0.0 and dip_gate(q[h], P[h], b_meas[m], g_ref, dip_ref[m], dip_gate_rad,
                                                    reopen_ns, dip_since, h, tm, Rk)
            if gated:
                nis, logdet = 0.0, 0.0
            elif yaw_mode > 0:
                nis, logdet = _update_heading_np(q[h], b[h], P[h], b_meas[m], b_ref[m], r_var, yaw_mode == 2)
            else:
                nis, logdet = _update_np(q[h], b[h], P[h], b_meas[m], b_ref[m], r_var)
            out_gated[m - m0, h] = 1.0 if gated else 0.0
            J[h] += nis + logdet
            if g_use[m]:
                g_nis, g_logdet = _update_np(q[h], b[h], P[h], g_meas[m], g_ref, g_var[m])
                J[h] += g_nis + g_logdet
            k = m - m0
            out_q[k, h], out_b[k, h], out_P[k, h] = q[h], b[h], P[h]
            out_nis[k, h], out_J[k, h] = nis, J[h]
    return i, t_cur
