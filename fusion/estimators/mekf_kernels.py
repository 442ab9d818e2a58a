"""The MEKF's per-sample loop compiled with numba (``fusion.estimators.jit``: a disk cache keyed by this
file's source text), scalar code over preallocated scratch arrays. The equations are the module
docstring's of ``fusion.estimators.mekf`` (propagation over each held gyro sample, the field update, the
heading update, Joseph form); ``fusion.estimators.mekf_numpy`` is the same filter in numpy.
"""
from __future__ import annotations

import math

import numpy as np

from fusion.estimators.jit import maybe_njit

SERIES_BELOW_RAD = 1e-2     # below this angle the SO(3) coefficients use their 4th-order series

@maybe_njit
def so3_coefficients(th2):
    """sin(t)/t, (1 - cos t)/t^2, (t - sin t)/t^3, sin(t/2)/t, cos(t/2) for t^2 = th2."""
    if th2 < SERIES_BELOW_RAD * SERIES_BELOW_RAD:
        th4 = th2 * th2
        s = 1.0 - th2 / 6.0 + th4 / 120.0
        c = 0.5 - th2 / 24.0 + th4 / 720.0
        d = 1.0 / 6.0 - th2 / 120.0 + th4 / 5040.0
        hs = 0.5 - th2 / 48.0 + th4 / 3840.0
        hc = 1.0 - th2 / 8.0 + th4 / 384.0
    else:
        th = math.sqrt(th2)
        sn, cs = math.sin(th), math.cos(th)
        s = sn / th
        c = (1.0 - cs) / th2
        d = (th - sn) / (th2 * th)
        hs = math.sin(0.5 * th) / th
        hc = math.cos(0.5 * th)
    return s, c, d, hs, hc


@maybe_njit
def quat_multiply(q, aw, ax, ay, az, left):
    """q <- [aw, a] (x) q (left) or q (x) [aw, a] (right); Hamilton, scalar first; renormalised."""
    if left:
        w0, x0, y0, z0, w1, x1, y1, z1 = aw, ax, ay, az, q[0], q[1], q[2], q[3]
    else:
        w0, x0, y0, z0, w1, x1, y1, z1 = q[0], q[1], q[2], q[3], aw, ax, ay, az
    nw = w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1
    nx = w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1
    ny = w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1
    nz = w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1
    n = math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    q[0], q[1], q[2], q[3] = nw / n, nx / n, ny / n, nz / n


@maybe_njit
def _quat_to_matrix_into(q, R):
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[0, 1] = 2.0 * (x * y - w * z)
    R[0, 2] = 2.0 * (x * z + w * y)
    R[1, 0] = 2.0 * (x * y + w * z)
    R[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[1, 2] = 2.0 * (y * z - w * x)
    R[2, 0] = 2.0 * (x * z - w * y)
    R[2, 1] = 2.0 * (y * z + w * x)
    R[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@maybe_njit
def _propagate(q, b, P, w_meas, dt, nd2, rw2, Rk, Bm, V):
    """One held gyro sample of length dt (s): nominal state and covariance (module docstring)."""
    px = (w_meas[0] - b[0]) * dt
    py = (w_meas[1] - b[1]) * dt
    pz = (w_meas[2] - b[2]) * dt
    th2 = px * px + py * py + pz * pz
    s, c, d, hs, hc = so3_coefficients(th2)
    _quat_to_matrix_into(q, Rk)
    quat_multiply(q, hc, hs * px, hs * py, hs * pz, False)
    # Bm = -dt R_k J_l(phi),  J_l = I + c [phi x] + d [phi x]^2,  [phi x]^2 = phi phi^T - th2 I
    kx = ((0.0, -pz, py), (pz, 0.0, -px), (-py, px, 0.0))
    ph = (px, py, pz)
    for r in range(3):
        for col in range(3):
            acc = 0.0
            for k in range(3):
                eye = 1.0 if k == col else 0.0
                jl = eye + c * kx[k][col] + d * (ph[k] * ph[col] - th2 * eye)
                acc += Rk[r, k] * jl
            Bm[r, col] = -dt * acc
    # Phi = [[I, Bm], [0, I]]:  V = P12 + Bm P22;  P11 <- P11 + Bm P21 + V Bm^T;  P12 <- V
    for r in range(3):
        for col in range(3):
            v = P[r, 3 + col]
            for k in range(3):
                v += Bm[r, k] * P[3 + k, 3 + col]
            V[r, col] = v
    q11 = nd2 * dt + rw2 * dt * dt * dt / 3.0
    q12 = -0.5 * rw2 * dt * dt
    q22 = rw2 * dt
    for r in range(3):
        for col in range(r, 3):
            acc = P[r, col]
            for k in range(3):
                acc += Bm[r, k] * P[3 + k, col] + V[r, k] * Bm[col, k]
            if r == col:
                acc += q11
            P[r, col] = acc
    for r in range(3):                            # only the upper triangle was computed: mirror it
        for col in range(r + 1, 3):
            P[col, r] = P[r, col]
    for r in range(3):
        for col in range(3):
            val = V[r, col] + q12 * Rk[r, col]
            P[r, 3 + col] = val
            P[3 + col, r] = val
        P[3 + r, 3 + r] += q22


@maybe_njit
def _joseph_core(P, IKH, T):
    """P <- (I - K H) P (I - K H)^T in place (symmetric; T is scratch). The caller adds r K K^T:
    the shared part of the Joseph-form update of the vector and the heading measurements."""
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for k in range(6):
                acc += IKH[i, k] * P[k, j]
            T[i, j] = acc
    for i in range(6):
        for j in range(i, 6):
            acc = 0.0
            for k in range(6):
                acc += T[i, k] * IKH[j, k]
            P[i, j] = acc
            P[j, i] = acc


@maybe_njit
def _update(q, b, P, bm, br, r_var, Rk, Hs, PHt, S, Si, K, IKH, T):
    """Magnetometer update (nT) in the reference frame; returns (NIS, log det S)."""
    _quat_to_matrix_into(q, Rk)
    # y_ref = R_hat b_meas - b_ref = [b_ref x] eps + R_hat v   (R_hat v ~ N(0, r I): isotropic)
    y0 = Rk[0, 0] * bm[0] + Rk[0, 1] * bm[1] + Rk[0, 2] * bm[2] - br[0]
    y1 = Rk[1, 0] * bm[0] + Rk[1, 1] * bm[1] + Rk[1, 2] * bm[2] - br[1]
    y2 = Rk[2, 0] * bm[0] + Rk[2, 1] * bm[1] + Rk[2, 2] * bm[2] - br[2]
    Hs[0, 0], Hs[0, 1], Hs[0, 2] = 0.0, -br[2], br[1]
    Hs[1, 0], Hs[1, 1], Hs[1, 2] = br[2], 0.0, -br[0]
    Hs[2, 0], Hs[2, 1], Hs[2, 2] = -br[1], br[0], 0.0
    for i in range(6):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += P[i, k] * Hs[j, k]
            PHt[i, j] = acc
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += Hs[i, k] * PHt[k, j]
            S[i, j] = acc + (r_var if i == j else 0.0)
    for i in range(3):
        for j in range(i + 1, 3):
            m = 0.5 * (S[i, j] + S[j, i])
            S[i, j] = m
            S[j, i] = m
    det = (S[0, 0] * (S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1])
           - S[0, 1] * (S[1, 0] * S[2, 2] - S[1, 2] * S[2, 0])
           + S[0, 2] * (S[1, 0] * S[2, 1] - S[1, 1] * S[2, 0]))
    Si[0, 0] = (S[1, 1] * S[2, 2] - S[1, 2] * S[2, 1]) / det
    Si[0, 1] = (S[0, 2] * S[2, 1] - S[0, 1] * S[2, 2]) / det
    Si[0, 2] = (S[0, 1] * S[1, 2] - S[0, 2] * S[1, 1]) / det
    Si[1, 0] = Si[0, 1]
    Si[1, 1] = (S[0, 0] * S[2, 2] - S[0, 2] * S[2, 0]) / det
    Si[1, 2] = (S[0, 2] * S[1, 0] - S[0, 0] * S[1, 2]) / det
    Si[2, 0] = Si[0, 2]
    Si[2, 1] = Si[1, 2]
    Si[2, 2] = (S[0, 0] * S[1, 1] - S[0, 1] * S[1, 0]) / det
    yv = (y0, y1, y2)
    nis = 0.0
    for i in range(3):
        for j in range(3):
            nis += yv[i] * Si[i, j] * yv[j]
    for i in range(6):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += PHt[i, k] * Si[k, j]
            K[i, j] = acc
    dx = np.zeros(6)
    for i in range(6):
        dx[i] = K[i, 0] * y0 + K[i, 1] * y1 + K[i, 2] * y2
    # Joseph form: IKH = I - K [Hs 0];  P <- IKH P IKH^T + r K K^T
    for i in range(6):
        for j in range(6):
            v = 1.0 if i == j else 0.0
            if j < 3:
                for k in range(3):
                    v -= K[i, k] * Hs[k, j]
            IKH[i, j] = v
    _joseph_core(P, IKH, T)
    for i in range(6):
        for j in range(i, 6):
            acc = P[i, j] + r_var * (K[i, 0] * K[j, 0] + K[i, 1] * K[j, 1] + K[i, 2] * K[j, 2])
            P[i, j] = acc
            P[j, i] = acc
    # reset: R_hat <- Exp(eps) R_hat, b_hat <- b_hat + beta
    th2 = dx[0] * dx[0] + dx[1] * dx[1] + dx[2] * dx[2]
    s, c, d, hs, hc = so3_coefficients(th2)
    quat_multiply(q, hc, hs * dx[0], hs * dx[1], hs * dx[2], True)
    b[0] += dx[3]
    b[1] += dx[4]
    b[2] += dx[5]
    return nis, math.log(det)


@maybe_njit
def _update_heading(q, b, P, bm, br, r_var, enu, Rk, Hh, PHh, Kh, IKH, T):
    """Scalar magnetometer-heading update (``mag_model='yaw'``, module docstring); returns (NIS, log S)."""
    _quat_to_matrix_into(q, Rk)
    v0 = Rk[0, 0] * bm[0] + Rk[0, 1] * bm[1] + Rk[0, 2] * bm[2]
    v1 = Rk[1, 0] * bm[0] + Rk[1, 1] * bm[1] + Rk[1, 2] * bm[2]
    v2 = Rk[2, 0] * bm[0] + Rk[2, 1] * bm[1] + Rk[2, 2] * bm[2]
    if enu:
        e, n, er, nr = v0, v1, br[0], br[1]
    else:
        n, e, nr, er = v0, v1, br[0], br[1]
    h2 = n * n + e * e
    y = math.atan2(e, n) - math.atan2(er, nr)
    y = (y + math.pi) % (2.0 * math.pi) - math.pi
    if enu:
        g0, g1 = n / h2, -e / h2
    else:
        g0, g1 = -e / h2, n / h2
    # H = g^T [v x]:  [v x] = [[0, -v2, v1], [v2, 0, -v0], [-v1, v0, 0]]
    Hh[0] = g1 * v2
    Hh[1] = -g0 * v2
    Hh[2] = g0 * v1 - g1 * v0
    Sv = r_var
    for i in range(6):
        acc = 0.0
        for k in range(3):
            acc += P[i, k] * Hh[k]
        PHh[i] = acc
    for k in range(3):
        Sv += Hh[k] * PHh[k]
    for i in range(6):
        Kh[i] = PHh[i] / Sv
    for i in range(6):
        for j in range(6):
            val = 1.0 if i == j else 0.0
            if j < 3:
                val -= Kh[i] * Hh[j]
            IKH[i, j] = val
    _joseph_core(P, IKH, T)
    for i in range(6):
        for j in range(i, 6):
            acc = P[i, j] + r_var * Kh[i] * Kh[j]
            P[i, j] = acc
            P[j, i] = acc
    d0, d1, d2 = Kh[0] * y, Kh[1] * y, Kh[2] * y
    s, c, d, hs, hc = so3_coefficients(d0 * d0 + d1 * d1 + d2 * d2)
    quat_multiply(q, hc, hs * d0, hs * d1, hs * d2, True)
    b[0] += Kh[3] * y
    b[1] += Kh[4] * y
    b[2] += Kh[5] * y
    return y * y / Sv, math.log(Sv)


@maybe_njit
def dip_off_rad(q, bm, up_ref, dip_ref_rad, Rk):
    """|dip of the measured field below the horizontal of the predicted vertical - the reference field's dip|
    (rad): the graph's dip test (``GraphBuilder._dip_gate``, ``gates.dip_deg``) on the filter's prediction."""
    _quat_to_matrix_into(q, Rk)
    s_up = 0.0
    n_b = 0.0
    for r in range(3):
        up_r = Rk[0, r] * up_ref[0] + Rk[1, r] * up_ref[1] + Rk[2, r] * up_ref[2]      # R^T up_ref
        s_up += bm[r] * up_r
        n_b += bm[r] * bm[r]
    s = -s_up / math.sqrt(n_b) if n_b > 0.0 else 0.0
    s = min(1.0, max(-1.0, s))
    return abs(math.asin(s) - dip_ref_rad)


@maybe_njit
def dip_gate(q, P, bm, g_ref, dip_ref_rad, gate_rad, reopen_ns, since, h, tm, Rk):
    """True: the sample's dip is off by more than ``gate_rad`` plus 3 sigma of the predicted vertical (P's
    attitude block about the two horizontal reference axes: a filter's prediction is less sure than the
    graph's), a magnetic disturbance: the update is skipped.
    ``since[h]``: when hypothesis h's current run of rejections began (-1: none); a run longer than
    ``reopen_ns`` (> 0) is a new field level and the samples are used again (the graph's mag_max_rejection_s)."""
    tilt_var = P[0, 0] + P[1, 1]             # ned / enu (the gate's only frames): x, y are the horizontal axes
    if dip_off_rad(q, bm, g_ref, dip_ref_rad, Rk) <= gate_rad + 3.0 * math.sqrt(max(tilt_var, 0.0)):
        since[h] = -1
        return False
    if since[h] < 0:
        since[h] = tm
    if reopen_ns > 0 and tm - since[h] > reopen_ns:
        since[h] = -1
        return False
    return True

@maybe_njit
def add_clip_noise(q, P, var_body, Rk):
    """A clipped gyro run's missing rotation (fusion.saturation), variances ``var_body`` (3,) rad^2 about the
    body axes, added to the attitude error's covariance about the reference axes: P11 += R diag(v) R^T."""
    _quat_to_matrix_into(q, Rk)
    for r in range(3):
        for col in range(3):
            P[r, col] += Rk[r, 0] * var_body[0] * Rk[col, 0] + Rk[r, 1] * var_body[1] * Rk[col, 1] \
                + Rk[r, 2] * var_body[2] * Rk[col, 2]


@maybe_njit
def run_compiled(gyro_t, omega, mag_t, b_meas, b_ref, m0, m1, i, t_cur, q, b, P, J, nd2, rw2, r_var,
                  yaw_mode, g_meas, g_use, g_ref, g_var, dip_gate_rad, dip_ref, reopen_ns, clip_rows, clip_var,
                  dip_since, out_q, out_b, out_P, out_nis, out_J, out_gated):
    """Epochs [m0, m1) for every hypothesis in (q, b, P, J); outputs at [m - m0]. Returns (i, t_cur).
    ``dip_gate_rad`` > 0 (ground, with gravity): a sample whose dip against the predicted vertical is off the
    reference's (``dip_ref``, rad) by more than it is not used (``out_gated`` 1), per hypothesis.
    ``clip_rows`` (sorted gyro sample indices) / ``clip_var`` (rad^2 per body axis): clipped runs that end at
    those samples; their variance is added once the sample's hold is complete (``add_clip_noise``)."""
    n_hyp = q.shape[0]
    n_gyro = gyro_t.shape[0]
    Rk = np.empty((3, 3))
    Bm = np.empty((3, 3))
    V = np.empty((3, 3))
    Hs = np.empty((3, 3))
    PHt = np.empty((6, 3))
    S = np.empty((3, 3))
    Si = np.empty((3, 3))
    K = np.empty((6, 3))
    IKH = np.empty((6, 6))
    T = np.empty((6, 6))
    Hh = np.empty(3)
    PHh = np.empty(6)
    Kh = np.empty(6)
    n_clip = clip_rows.shape[0]
    for m in range(m0, m1):
        tm = mag_t[m]
        i_end = i
        c0 = np.searchsorted(clip_rows, i) if n_clip > 0 else 0
        for h in range(n_hyp):
            ii = i
            tc = t_cur
            ci = c0
            while ii + 1 < n_gyro and gyro_t[ii + 1] <= tm:
                dt = (gyro_t[ii + 1] - tc) * 1e-9
                if dt > 0.0:
                    _propagate(q[h], b[h], P[h], omega[ii], dt, nd2, rw2, Rk, Bm, V)
                if ci < n_clip and clip_rows[ci] == ii:
                    add_clip_noise(q[h], P[h], clip_var[ci], Rk)
                    ci += 1
                tc = gyro_t[ii + 1]
                ii += 1
            if tm > tc:
                _propagate(q[h], b[h], P[h], omega[ii], (tm - tc) * 1e-9, nd2, rw2, Rk, Bm, V)
            i_end = ii
        i = i_end
        t_cur = tm
        for h in range(n_hyp):
            gated = dip_gate_rad > 0.0 and dip_gate(q[h], P[h], b_meas[m], g_ref, dip_ref[m], dip_gate_rad,
                                                    reopen_ns, dip_since, h, tm, Rk)
            if gated:
                nis, logdet = 0.0, 0.0
            elif yaw_mode > 0:
                nis, logdet = _update_heading(q[h], b[h], P[h], b_meas[m], b_ref[m], r_var, yaw_mode == 2, Rk, Hh,
                                              PHh, Kh, IKH, T)
            else:
                nis, logdet = _update(q[h], b[h], P[h], b_meas[m], b_ref[m], r_var, Rk, Hs, PHt, S, Si, K, IKH, T)
            out_gated[m - m0, h] = 1.0 if gated else 0.0
            J[h] += nis + logdet
            if g_use[m]:
                g_nis, g_logdet = _update(q[h], b[h], P[h], g_meas[m], g_ref, g_var[m], Rk, Hs, PHt, S, Si, K, IKH, T)
                J[h] += g_nis + g_logdet
            k = m - m0
            for j in range(4):
                out_q[k, h, j] = q[h, j]
            for j in range(3):
                out_b[k, h, j] = b[h, j]
            for r in range(6):
                for col in range(6):
                    out_P[k, h, r, col] = P[h, r, col]
            out_nis[k, h] = nis
            out_J[k, h] = J[h]
    return i, t_cur


@maybe_njit
def integrate_attitude(gyro_t, omega, i, t_from, t_to, q, b):
    """q <- q (x) prod Exp((omega_k - b) dt_k) from t_from to t_to (ns), holds as in the filter; i is the
    gyro sample held at t_from."""
    n_gyro = gyro_t.shape[0]
    tc = t_from
    while tc < t_to:
        t_next = t_to
        if i + 1 < n_gyro and gyro_t[i + 1] < t_to:
            t_next = gyro_t[i + 1]
        dt = (t_next - tc) * 1e-9
        px = (omega[i, 0] - b[0]) * dt
        py = (omega[i, 1] - b[1]) * dt
        pz = (omega[i, 2] - b[2]) * dt
        s, c, d, hs, hc = so3_coefficients(px * px + py * py + pz * pz)
        quat_multiply(q, hc, hs * px, hs * py, hs * pz, False)
        tc = t_next
        if i + 1 < n_gyro and gyro_t[i + 1] <= tc:
            i += 1
