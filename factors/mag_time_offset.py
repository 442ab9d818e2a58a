"""Magnetometer field factor with the gyro calibration (C, factors/gyro_calibration.py) in the carried
samples: the gyro-magnetometer time offset dt = C[9], and the bias and scale / cross-axis terms of the
partial rotation that carries each sample to its keyframe.

Keyframe attitudes live on the gyro's clock (the keyframes are gyro sample times). With the gyro's stamps
lagging the magnetometer's by dt (positive: a gyro low-pass delay not yet removed by ``gyro_delay_s``), the
magnetometer sample stamped t_m saw the attitude at gyro stamp q = t_m + dt. It is carried into keyframe
j's body frame by the gyro's partial rotation (the convention of ``fusion.estimators.rotations.partial_rotations``)::

    moved = P(q)^T b_meas,    P(q) = R(q)^T R_j = Exp(omega_c,a (t_a+1 - q)) prod_{k>a} Exp(theta_k)

with sample a holding q. To first order in the states about their linearisation point (b_hat, C_hat)::

    moved(b, C) = moved_hat + P^T (omega_c(q) x b_meas) (dt - dt_hat)      d P/dq: the notes' "R skew(omega)"
                            + skew(moved_hat) D(q) [b - b_hat; m - m_hat]

where D(q) is the rate-weighted recursion of factors/gyro_calibration.py over [q, t_j] (run backwards:
D_k = D_k+1 + Q_k+1^T Jr(theta_k) dt_k G_k, Q_k = Exp(theta_k) Q_k+1, G = d omega_c / d[b, m]).
Residual per sample (nT, MagFactor1's convention: predicted - measured)::

    r = R_j^T b_ref - moved(b, C),   dr/dR_j = skew(R_j^T b_ref),   dr/db, dr/dC = -(the terms above)

Why dt is here and not in the gyro factor: the gyro factor integrates gyro samples between gyro-stamped
keyframes, and a common shift of all gyro stamps leaves it unchanged; only where the two clocks meet (a
magnetometer sample carried along the gyro's rotation) does dt enter. Putting dt in the gyro factor would
move the keyframes onto the magnetometer's clock instead, and every partial rotation would need it as well.
One CustomFactor per keyframe holds all of its samples (3M rows): one callback per keyframe, not per sample.
"""
from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from fusion.estimators.rotations import exp_jr
from factors.gyro_calibration import I_TIME_OFFSET, calib_vector, correction_matrix, rate_map
from fusion.estimators.jit import maybe_njit

NT_PER_T = 1e9


@maybe_njit
def _carry(w_c, w_meas, edges_s, q_s, idx, b_meas):
    """moved (M, 3), d moved/d dt (M, 3) and d moved/d[b, m] (M, 3, 12); explicit loops (see _accumulate)."""
    n, m = w_c.shape[0], q_s.shape[0]
    Qs = np.zeros((n + 1, 3, 3))
    Ds = np.zeros((n + 1, 3, 12))
    Qs[n] = np.eye(3)
    inc, Jr, G, theta = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 12)), np.zeros(3)
    QJ, P, D, wxb = np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 12)), np.zeros(3)
    for k in range(n - 1, -1, -1):
        h = edges_s[k + 1] - edges_s[k]
        for r in range(3):
            theta[r] = w_c[k, r] * h
        exp_jr(theta, inc, Jr)
        rate_map(w_meas[k], G)
        Q = Qs[k + 1]
        for r in range(3):
            for c in range(3):
                QJ[r, c] = h * (Q[0, r] * Jr[0, c] + Q[1, r] * Jr[1, c] + Q[2, r] * Jr[2, c])
                Qs[k, r, c] = inc[r, 0] * Q[0, c] + inc[r, 1] * Q[1, c] + inc[r, 2] * Q[2, c]
        for r in range(3):
            for c in range(12):
                Ds[k, r, c] = Ds[k + 1, r, c] + QJ[r, 0] * G[0, c] + QJ[r, 1] * G[1, c] + QJ[r, 2] * G[2, c]
    moved, d_dt, d_bm = np.zeros((m, 3)), np.zeros((m, 3)), np.zeros((m, 3, 12))
    for i in range(m):
        a = idx[i]
        h = edges_s[a + 1] - q_s[i]
        for r in range(3):
            theta[r] = w_c[a, r] * h
        exp_jr(theta, inc, Jr)
        rate_map(w_meas[a], G)
        Q = Qs[a + 1]
        b = b_meas[i]
        for r in range(3):
            for c in range(3):
                P[r, c] = inc[r, 0] * Q[0, c] + inc[r, 1] * Q[1, c] + inc[r, 2] * Q[2, c]
                QJ[r, c] = h * (Q[0, r] * Jr[0, c] + Q[1, r] * Jr[1, c] + Q[2, r] * Jr[2, c])
        wxb[0] = w_c[a, 1] * b[2] - w_c[a, 2] * b[1]
        wxb[1] = w_c[a, 2] * b[0] - w_c[a, 0] * b[2]
        wxb[2] = w_c[a, 0] * b[1] - w_c[a, 1] * b[0]
        for r in range(3):                          # moved = P^T b, d moved / d dt = P^T (omega x b)
            moved[i, r] = P[0, r] * b[0] + P[1, r] * b[1] + P[2, r] * b[2]
            d_dt[i, r] = P[0, r] * wxb[0] + P[1, r] * wxb[1] + P[2, r] * wxb[2]
        for r in range(3):                          # D = D_a+1 + Q^T Jr h G
            for c in range(12):
                D[r, c] = Ds[a + 1, r, c] + QJ[r, 0] * G[0, c] + QJ[r, 1] * G[1, c] + QJ[r, 2] * G[2, c]
        x, y, z = moved[i, 0], moved[i, 1], moved[i, 2]
        for c in range(12):                         # d moved / d[b, m] = skew(moved) D
            d_bm[i, 0, c] = -z * D[1, c] + y * D[2, c]
            d_bm[i, 1, c] = z * D[0, c] - x * D[2, c]
            d_bm[i, 2, c] = -y * D[0, c] + x * D[1, c]
    return moved, d_dt, d_bm


def moved_samples(omega_meas_body_rad_s: np.ndarray, sample_t_ns: np.ndarray, end_t_ns: int,
                  mag_t_ns: np.ndarray, b_meas_body_T: np.ndarray, bias_hat_rad_s: np.ndarray,
                  calib_hat=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One interval's magnetometer samples (M, 3) carried into the END keyframe's body frame about
    (bias_hat, calib_hat), with d moved / d dt (M, 3, T/s) and d moved / d[b, m] (M, 3, 12).

    The gyro interval is samples ``sample_t_ns`` (n,) held until the next, the last until ``end_t_ns``
    (as GraphBuilder._interval_gyro gives it); a shifted stamp outside it is extrapolated with the
    nearest sample's rate (as ``partial_rotations``)."""
    c = calib_vector(calib_hat)
    w_meas = np.ascontiguousarray(omega_meas_body_rad_s, dtype=float)
    t = np.asarray(sample_t_ns, np.int64)
    w_c = w_meas @ correction_matrix(c).T - np.asarray(bias_hat_rad_s, float).reshape(3)
    q_ns = np.asarray(mag_t_ns, np.int64) + np.int64(round(c[I_TIME_OFFSET] * 1e9))
    edges_s = (np.append(t, np.int64(end_t_ns)) - t[0]) * 1e-9
    idx = np.clip(np.searchsorted(t, q_ns, side="right") - 1, 0, len(t) - 1).astype(np.int64)
    return _carry(np.ascontiguousarray(w_c), w_meas, edges_s, (q_ns - t[0]) * 1e-9, idx,
                  np.ascontiguousarray(b_meas_body_T, dtype=float).reshape(-1, 3))


def _error(lin, b_ref_nT, this, values, jacobians):
    moved, d_dt, d_bm, b_hat, m_hat, dt_hat = lin
    k_r, k_b, k_c = this.keys()
    R = values.atRot3(k_r)
    c = values.atVector(k_c)
    delta = np.concatenate([values.atVector(k_b) - b_hat, c[:9] - m_hat])
    pred = b_ref_nT @ R.matrix()                                # R^T b_ref, row by row
    r = pred - (moved + d_dt * (c[I_TIME_OFFSET] - dt_hat) + d_bm @ delta)
    if jacobians is not None:
        n = len(r)
        x, y, z = pred.T
        H_R = np.zeros((n, 3, 3))                               # skew(pred_i), stacked
        H_R[:, 0, 1], H_R[:, 0, 2], H_R[:, 1, 2] = -z, y, -x
        H_R[:, 1, 0], H_R[:, 2, 0], H_R[:, 2, 1] = z, -y, x
        H_bm = -d_bm.reshape(3 * n, 12)
        jacobians[0] = H_R.reshape(3 * n, 3)
        jacobians[1] = np.ascontiguousarray(H_bm[:, :3])
        jacobians[2] = np.hstack([H_bm[:, 3:], -d_dt.reshape(3 * n, 1)])
    return r.reshape(-1)


def time_offset_field_factor(key_R: int, key_B: int, key_C: int, carried, b_ref_T: np.ndarray,
                             sigma_T: np.ndarray, bias_hat_rad_s, calib_hat, huber_k: float = 0.0) -> gtsam.CustomFactor:
    """One factor on (R_j, B_i, C) for all M samples of keyframe j (replaces their M MagFactor1s).

    ``carried`` = ``moved_samples(...)`` at the same (bias_hat, calib_hat); ``key_B`` the bias of the
    interval that carried them (i = j - 1); ``sigma_T`` (M,) per sample (magnetometer.effective_sigma_T);
    ``huber_k`` > 0 makes the noise model robust (Huber), but on the keyframe's whole stacked residual
    (one weight for its M samples), not per sample as M robust MagFactor1s: one disturbed sample
    down-weights its keyframe's others. Gate single samples out before (GraphBuilder's gates do).
    """
    moved, d_dt, d_bm = (np.asarray(x, float) for x in carried)
    n = len(moved)
    c = calib_vector(calib_hat)
    b_ref = np.asarray(b_ref_T, float).reshape(-1, 3)
    sig = np.broadcast_to(np.asarray(sigma_T, float), (n,))
    if n == 0 or b_ref.shape != (n, 3) or not np.all(sig > 0.0) or not np.all(np.isfinite(moved)):
        raise ValueError(f"time-offset field factor: expected >= 1 finite sample, b_ref (M, 3) and sigma > 0, "
                         f"got {n} samples, b_ref {b_ref.shape}, sigma {sig}")
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.repeat(sig * NT_PER_T, 3))
    if huber_k > 0.0:
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k), noise)
    lin = (moved * NT_PER_T, d_dt * NT_PER_T, d_bm * NT_PER_T, np.asarray(bias_hat_rad_s, float).reshape(3),
           c[:9].copy(), float(c[I_TIME_OFFSET]))
    return gtsam.CustomFactor(noise, [key_R, key_B, key_C], partial(_error, lin, b_ref * NT_PER_T))
