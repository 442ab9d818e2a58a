"""The attitude at every gyro sample (issue #16, item 6), from an estimate's epochs and the gyro.

The graph estimators solve for keyframes (1 s by default) and the filters for magnetometer epochs; a
flight log of a 100-1000 Hz IMU wants an attitude per sample. Between two epochs the bias-corrected gyro
carries the attitude (the same zero-order hold as the estimators, rate i held over [t_i, t_i+1)):

- smoothers (isam2, fixed-lag, batch): integrated forward from the epoch before and backward from the epoch
  after, and blended by the time fraction a, R = R_f Exp(a Log(R_f^T R_b)), so the closure error between
  the two (gyro noise) is spread over the interval instead of jumping at the next epoch. Covariance about
  the reference axes: (1 - a) P_k + a P_k+1 + a (1 - a) dt nd^2 I (the gyro's random walk pinned at both
  ends: a Brownian bridge);
- filters (mekf, thesis-kf): forward only (causal), P_k + (t - t_k) nd^2 I + (t - t_k)^2 sigma_b^2 I.

Times are the estimator's (the gyro stamps less ``config.gyro_delay_s``). Written by hand because it is a
loop over samples with a branch per epoch: numba (``fusion.estimators.jit``) compiles it.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from fusion import frames
from fusion.estimators.base import EstimatorConfig
from fusion.estimators.jit import maybe_njit
from fusion.estimators.mekf_kernels import quat_multiply, so3_coefficients
from fusion.types import Estimate, Measurements

SMOOTHERS = ("isam2", "fixed-lag", "batch")


@maybe_njit
def gyro_step(q, wx, wy, wz, dt):
    """q <- q Exp((wx, wy, wz) dt) in place: one held gyro rate (also fusion.live.propagate_kernel's step)."""
    px, py, pz = wx * dt, wy * dt, wz * dt
    s, c, d, hs, hc = so3_coefficients(px * px + py * py + pz * pz)
    quat_multiply(q, hc, hs * px, hs * py, hs * pz, False)


@maybe_njit
def _forward(gyro_t, omega, ep_t, ep_q, ep_b, out_q, out_e):
    """out_q[j]: the attitude at gyro_t[j] carried forward from the last epoch at or before it (out_e[j])."""
    n, n_ep = gyro_t.shape[0], ep_t.shape[0]
    e = 0
    q = ep_q[0].copy()
    t_cur = ep_t[0]
    i = 0
    while i + 1 < n and gyro_t[i + 1] <= t_cur:
        i += 1
    for j in range(n):
        tau = gyro_t[j]
        if tau < ep_t[0] or tau > ep_t[n_ep - 1]:
            out_e[j] = -1
            continue
        while e + 1 < n_ep and ep_t[e + 1] <= tau:
            e += 1
            q[:] = ep_q[e]
            t_cur = ep_t[e]
            while i + 1 < n and gyro_t[i + 1] <= t_cur:
                i += 1
        b = ep_b[e]
        while t_cur < tau:
            t_next = tau
            if i + 1 < n and gyro_t[i + 1] < tau:
                t_next = gyro_t[i + 1]
            gyro_step(q, omega[i, 0] - b[0], omega[i, 1] - b[1], omega[i, 2] - b[2], (t_next - t_cur) * 1e-9)
            t_cur = t_next
            if i + 1 < n and gyro_t[i + 1] <= t_cur:
                i += 1
        out_q[j] = q
        out_e[j] = e


@maybe_njit
def _backward(gyro_t, omega, ep_t, ep_q, ep_b, out_q, out_e):
    """out_q[j]: the attitude at gyro_t[j] carried back from the first epoch at or after it (out_e[j]),
    with the bias of the interval that ends there."""
    n, n_ep = gyro_t.shape[0], ep_t.shape[0]
    e = n_ep - 1
    q = ep_q[e].copy()
    t_cur = ep_t[e]
    i = n - 1
    while i > 0 and gyro_t[i] >= t_cur:
        i -= 1
    for j in range(n - 1, -1, -1):
        tau = gyro_t[j]
        if tau < ep_t[0] or tau > ep_t[n_ep - 1]:
            out_e[j] = -1
            continue
        while e - 1 >= 0 and ep_t[e - 1] >= tau:
            e -= 1
            q[:] = ep_q[e]
            t_cur = ep_t[e]
            while i > 0 and gyro_t[i] >= t_cur:
                i -= 1
        b = ep_b[e - 1] if e > 0 else ep_b[0]
        while t_cur > tau:
            t_prev = gyro_t[i] if gyro_t[i] > tau else tau
            gyro_step(q, b[0] - omega[i, 0], b[1] - omega[i, 1], b[2] - omega[i, 2], (t_cur - t_prev) * 1e-9)
            t_cur = t_prev
            if i > 0 and gyro_t[i] >= t_cur:
                i -= 1
        out_q[j] = q
        out_e[j] = e


DENSE_BLOCK_ROWS = 1 << 12      # 4,096 rows (41 s of 100 Hz gyro): ~1 MiB of the blend's temporaries. Measured on an
# hour of 100 Hz (mekf): peak 148 / 120 / 110 MiB above the start with 65,536 / 16,384 / 4,096 rows, the
# output itself 80, the same 0.2 s; the rows are the same bits whatever the block (tests/test_memory.py)


def _blend_block(idx, gyro_t, omega, ep_t, ep_q, ep_b, P, Pb, q_f, e_f, q_b, e_b, nd2,
                 q_out, b_out, cov_out, cov_b_out, omega_out) -> None:
    """The output rows of the gyro samples ``idx`` written into the ``*_out`` views (module docstring):
    the smoothers' forward-backward blend when ``q_b`` is given, else the filters' forward propagation."""
    t = gyro_t[idx]
    ef = e_f[idx]
    # the blend in numpy quaternions (scipy's Rotation product costs ~1 us a row: 0.37 s of an hour's 0.73 s)
    qf = frames.quat_unit_wxyz(q_f[idx])
    if q_b is not None:
        eb = e_b[idx]
        span = (ep_t[eb] - ep_t[ef]) * 1e-9
        a = np.where(span > 0, (t - ep_t[ef]) * 1e-9 / np.where(span > 0, span, 1.0), 0.0)
        qb = frames.quat_unit_wxyz(q_b[idx])
        rel = frames.quat_log_wxyz(frames.quat_multiply_wxyz(frames.quat_conj_wxyz(qf), qb))   # Log(R_f^-1 R_b)
        qf = frames.quat_multiply_wxyz(qf, frames.quat_exp_wxyz(a[:, None] * rel))  # R_f Exp(a Log(R_f^-1 R_b))
        cov = ((1 - a)[:, None, None] * P[ef] + a[:, None, None] * P[eb]
               + (a * (1 - a) * span * nd2)[:, None, None] * np.eye(3))
        b = (1 - a)[:, None] * ep_b[ef] + a[:, None] * ep_b[np.maximum(eb - 1, 0)]
        cov_b = (1 - a)[:, None, None] * Pb[ef] + a[:, None, None] * Pb[eb]
    else:
        dt = (t - ep_t[ef]) * 1e-9
        sb2 = np.trace(Pb[ef], axis1=1, axis2=2) / 3.0
        cov = P[ef] + (dt * nd2 + dt**2 * sb2)[:, None, None] * np.eye(3)
        b = ep_b[ef].copy()
        cov_b = Pb[ef].copy()
    # at an epoch's own stamp the row IS the epoch's estimate (bit for bit, not a quaternion round trip)
    at = t == ep_t[ef]
    q = np.where(qf[:, :1] < 0.0, -qf, qf)                     # the canonical sign, w >= 0
    q[at] = ep_q[ef[at]]
    cov[at], b[at], cov_b[at] = P[ef[at]], ep_b[ef[at]], Pb[ef[at]]
    q_out[:] = q
    b_out[:] = b
    cov_out[:] = cov
    cov_b_out[:] = cov_b
    omega_out[:] = omega[idx] - b


def dense_estimate(est: Estimate, meas: Measurements, config: EstimatorConfig, *, output_rate_hz: float | None = None
                   ) -> Estimate:
    """``est`` at every gyro sample inside its span (module docstring), thinned to ``output_rate_hz``."""
    ok = np.all(np.isfinite(meas.omega_body_rad_s), axis=1)
    gyro_t = np.ascontiguousarray(meas.gyro_t_ns[ok] - np.int64(round(config.gyro_delay_s * 1e9)))
    omega = np.ascontiguousarray(meas.omega_body_rad_s[ok], dtype=float)
    cal = (est.diagnostics or {}).get("gyro_calibration")
    if cal is not None:              # the estimated scale / cross-axis correction (calib_point.calibration_diagnostics)
        omega = np.ascontiguousarray(omega @ np.asarray(cal["correction_matrix"], dtype=float).T)
    ep_t = np.ascontiguousarray(est.t_ns)
    ep_q = np.ascontiguousarray(est.q_ref_body_wxyz, dtype=float)
    ep_b = np.ascontiguousarray(est.gyro_bias_body_rad_s, dtype=float)
    n = len(gyro_t)
    q_f = np.full((n, 4), np.nan)
    e_f = np.full(n, -1, dtype=np.int64)
    _forward(gyro_t, omega, ep_t, ep_q, ep_b, q_f, e_f)
    keep = e_f >= 0
    nd2 = config.gyro_noise_density_rad_s_sqrt_hz ** 2
    if output_rate_hz:
        step_ns = int(round(1e9 / output_rate_hz))
        slot = (gyro_t - gyro_t[0]) // step_ns
        first = np.r_[True, slot[1:] != slot[:-1]]
        keep &= first | np.isin(gyro_t, ep_t)          # the epochs themselves are always kept
    rows = np.flatnonzero(keep)            # the output rows, as indices into the gyro samples
    m = len(rows)
    smoother = est.estimator in SMOOTHERS and len(ep_t) > 1
    if smoother:
        q_b = np.full((n, 4), np.nan)
        e_b = np.full(n, -1, dtype=np.int64)
        _backward(gyro_t, omega, ep_t, ep_q, ep_b, q_b, e_b)
    # the output, filled block by block: the blend's temporaries (scipy Rotations, 3x3 products: ~10x the
    # output's 232 bytes a row) live for one block, not the whole log (issue #17: the dense output's peak was
    # ~190 MiB per hour of 100 Hz log above the output itself). Every operation is row by row, so the rows
    # are the same bit for bit as when computed in one piece.
    t_out = gyro_t[rows]
    q_out = np.empty((m, 4))
    b_out = np.empty((m, 3))
    cov_out = np.empty((m, 3, 3))
    cov_b_out = np.empty((m, 3, 3))
    omega_out = np.empty((m, 3))
    for lo in range(0, m, DENSE_BLOCK_ROWS):
        sl = slice(lo, min(lo + DENSE_BLOCK_ROWS, m))
        _blend_block(rows[sl], gyro_t, omega, ep_t, ep_q, ep_b, est.cov_att_rad2, est.cov_bias_rad2_s2,
                     q_f, e_f, q_b if smoother else None, e_b if smoother else None, nd2,
                     q_out[sl], b_out[sl], cov_out[sl], cov_b_out[sl], omega_out[sl])
    return dataclasses.replace(est, t_ns=t_out.astype(np.int64, copy=False), q_ref_body_wxyz=q_out,
                               gyro_bias_body_rad_s=b_out, cov_att_rad2=cov_out, cov_bias_rad2_s2=cov_b_out,
                               omega_body_rad_s=omega_out, filtered=None,
                               diagnostics={"dense_from": est.estimator, "epochs": int(len(ep_t)),
                                            "samples": int(m), "output_rate_hz": output_rate_hz})
