"""The thesis's Kalman filter, as written there: three independent per-axis filters on [angle, drift]
(its eq. 4.39-4.45 and the appendix code), with the angles measured from the magnetometer (heading)
and a second vector (roll, pitch), plus the textbook linear Kalman filter and Rauch-Tung-Striebel
smoother it is built on (``kalman_filter``, ``rts_smoother``; filterpy's names ``x P F Q H R``).

Model, per body axis a in (x, y, z) -> (roll, pitch, yaw), with gyro sample omega_a(k) held over dt::

    x(k+1) = F x(k) + B omega_a(k),   F = [[1, -dt], [0, 1]],   B = [dt, 0]^T
    z(k)   = H x(k) + v,              H = [1, 0]
    x = [angle_a, drift_a]: angle(k+1) = angle(k) + dt (omega_a(k) - drift(k)); the drift is the gyro bias.

Note on eq. 4.39: the thesis prints the transition matrix as ``[[1, -dt], [1, 1]]``. That is a typo:
its lower-left 1 would add the angle to the drift at every step, which is dimensionally wrong (rad into
rad/s) and makes the drift grow without bound. The thesis's appendix code uses ``[[1, -dt], [0, 1]]``
(a constant drift), and so do we.

Kalman equations (the thesis's eq. 4.39-4.45 as a whole; Joseph form for the covariance, which is
algebraically the same)::

    predict  x- = F x + B u,  P- = F P F^T + Q
    update   K = P- H^T (H P- H^T + R)^-1,  x = x- + K (z - H x-),  P = (I - K H) P- (I - K H)^T + K R K^T

Defaults (``ThesisKFConfig``) are the appendix's: initial sigma 0.1, observation sigma 0.1, state sigma
0.0001. The appendix gives bare numbers, with one value for both state components. OUR READING (not
confirmed against the thesis text): standard deviations in the units such firmware works in, the
sensors' native output (the MPU6050's deg/s, a compass heading in degrees), so degrees for the angle
components and deg/s for the drift components: ``P0 = diag(s0^2, s0^2)``, ``R = s_obs^2``, and
``Q = diag(s_q^2, s_q^2)`` per filter step, that is per gyro sample period (the code's loop). Inside,
everything is converted to rad and rad/s (multiplied by pi/180). A step shorter than the gyro period
(where a magnetometer epoch splits a sample hold) gets Q scaled by its fraction of the period, so the
noise added per gyro period stays the thesis's. If the thesis meant variances, pass their square
roots; if radians, multiply by 180/pi. What the reading implies on the simulated sensors: the compass
heading's real noise is ~0.43 deg (HMC5883L 200 nT over ~27 uT horizontal), four times the 0.1 deg
assumed, so the yaw NIS is ~19 and the drift estimate is noisier than its sigma says; the gyro's angle
random walk per 10 ms step (5e-4 deg) is five times the 1e-4 deg of ``state_sigma``.

Measured angles at each magnetometer epoch (the thesis's construction):

- heading: the tilt-compensated compass of eq. 4.10-4.12 (``fusion.attitude.tilt_compensated_heading_rad``)
  plus the declination of the reference field, ``atan2(B_east, B_north)`` from IGRF (for 'eci' the field's
  azimuth in the eci x-y plane); unwrapped over time so the angle state stays continuous;
- roll, pitch: from the accelerometer (the reaction to gravity, FRD body axes):
  ``roll = atan2(-f_y, -f_z)``, ``pitch = atan2(f_x, sqrt(f_y^2 + f_z^2))``, when the log has one and the
  frame is 'ned' or 'enu'; otherwise zero (the level air-bearing table the filter was written for).

Frames: the filter works in NED (body x forward, y right, z down); an 'enu' estimate is that rotated
by R_ENU_NED. On an 'eci' (orbit) log the eci axes play NED's part. It runs, but the per-axis
small-angle model cannot represent a tumbling attitude: body rates are not Euler-angle rates once the
attitude leaves the level, and the level assumption makes the "heading" meaningless. The output on
an orbit is what the model gives, not an attitude estimate.

Estimate: the attitude is ``Rz(yaw) Ry(pitch) Rx(roll)`` (ZYX Euler angles into a quaternion); the bias is
the drift states (body axes); ``cov_att_rad2`` is the per-axis angle variances mapped to the reference
axes, ``M diag(P_roll, P_pitch, P_yaw) M^T`` with ``M = [Rz Ry e_x, Rz e_y, e_z]`` (the rotation vector
of a small change of each Euler angle); ``cov_bias_rad2_s2 = diag(P_drift)``.

Between two magnetometer epochs the gyro-sample predictions are composed in closed form (no measurement
in between, so the composition is exact): over steps j with durations dt_j and T'_j the time left after
step j, ``F = [[1, -sum dt_j], [0, 1]]``, ``B u = [sum dt_j omega_j, 0]`` and
``Q = sum_j q_j [[1 + T'_j^2, -T'_j], [-T'_j, 1]]``; the per-axis recursion over epochs is
``kalman_filter`` written out for 2x2 (compiled with numba when it is installed). ``tests/test_kalman.py``
checks both against ``kalman_filter`` run over every gyro sample.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fusion import frames
from fusion.attitude import tilt_compensated_heading_rad
from fusion.errors import ConfigError, EstimationError
from fusion.estimators.base import EstimatorConfig, ProgressFn
from fusion.estimators.problem import build_problem
from fusion.estimators.jit import maybe_njit
from fusion.types import Estimate, Measurements
from fusion.units import DEG2RAD


@dataclass(frozen=True)
class ThesisKFConfig:
    """The thesis appendix's tuning, as standard deviations in deg (angles) and deg/s (drifts)."""

    initial_sigma_deg: float = 0.1        # P0 = sigma^2 I (angle deg, drift deg/s)
    observation_sigma_deg: float = 0.1    # R = sigma^2 (each measured angle)
    state_sigma_deg: float = 0.0001       # Q = sigma^2 I per gyro sample period (angle deg, drift deg/s)

    def __post_init__(self):
        for name in ("initial_sigma_deg", "observation_sigma_deg", "state_sigma_deg"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and v > 0 and math.isfinite(v)):
                raise ConfigError(f"{name}: expected a finite value > 0, got {v!r}")


def thesis_transition(dt_s) -> tuple[np.ndarray, np.ndarray]:
    """F (K, 2, 2) and B (K, 2) of the per-axis model for step lengths dt_s (K,) (eq. 4.39-4.40, corrected)."""
    dt = np.atleast_1d(np.asarray(dt_s, dtype=float))
    F = np.zeros(dt.shape + (2, 2))
    F[..., 0, 0] = 1.0
    F[..., 0, 1] = -dt
    F[..., 1, 1] = 1.0
    B = np.zeros(dt.shape + (2,))
    B[..., 0] = dt
    return F, B


# ----------------------------------------------------------------------------- linear KF and RTS

@dataclass(frozen=True)
class KalmanResult:
    """Filtered and predicted moments at each step (x_pred[0], P_pred[0] are the prior)."""

    x_filt: np.ndarray     # (K, ..., n)
    P_filt: np.ndarray     # (K, ..., n, n)
    x_pred: np.ndarray     # (K, ..., n)
    P_pred: np.ndarray     # (K, ..., n, n)
    nis: np.ndarray        # (K, ...) normalised innovation squared, NaN where no measurement


def kalman_filter(F, Bu, Q, H, R, z, x0, P0) -> KalmanResult:
    """Linear Kalman filter over K steps, optionally over a batch of independent filters.

    Step 0 updates the prior (x0, P0) with z[0]; step k >= 1 predicts with F[k], Bu[k], Q[k] (the
    transition from k-1 to k) and then updates with z[k]. A row of z that contains NaN is not a
    measurement (prediction only). Shapes: F, Q (K, ..., n, n); Bu (K, ..., n); z (K, ..., m);
    H (m, n); R (m, m); x0 (..., n); P0 (..., n, n). The batch dimensions ``...`` broadcast.
    """
    F, Bu, Q, z = (np.asarray(a, dtype=float) for a in (F, Bu, Q, z))
    H, R = np.atleast_2d(np.asarray(H, float)), np.atleast_2d(np.asarray(R, float))
    K_steps = len(z)
    if not (len(F) == len(Bu) == len(Q) == K_steps):
        raise ConfigError(f"kalman_filter: expected F, Bu, Q, z with one row per step, got lengths "
                          f"{len(F)}, {len(Bu)}, {len(Q)}, {K_steps}")
    x = np.array(x0, dtype=float)
    P = np.array(P0, dtype=float)
    n = x.shape[-1]
    eye = np.eye(n)
    shape = np.broadcast_shapes(x.shape[:-1], z.shape[1:-1])
    x = np.broadcast_to(x, shape + (n,)).copy()
    P = np.broadcast_to(P, shape + (n, n)).copy()
    xs_f = np.empty((K_steps,) + shape + (n,))
    Ps_f = np.empty((K_steps,) + shape + (n, n))
    xs_p = np.empty_like(xs_f)
    Ps_p = np.empty_like(Ps_f)
    nis = np.full((K_steps,) + shape, np.nan)
    Ht = H.T
    for k in range(K_steps):
        if k > 0:
            x = np.einsum("...ij,...j->...i", F[k], x) + Bu[k]
            P = F[k] @ P @ np.swapaxes(F[k], -1, -2) + Q[k]
        xs_p[k], Ps_p[k] = x, P
        zk = np.broadcast_to(z[k], shape + (H.shape[0],))
        have = np.all(np.isfinite(zk), axis=-1)
        if have.any():
            y = np.where(have[..., None], zk, 0.0) - x @ Ht
            S = H @ P @ Ht + R
            Si = np.linalg.inv(S)
            Kg = P @ Ht @ Si
            IKH = eye - Kg @ H
            x_u = x + np.einsum("...ij,...j->...i", Kg, y)
            P_u = IKH @ P @ np.swapaxes(IKH, -1, -2) + Kg @ R @ np.swapaxes(Kg, -1, -2)
            P_u = 0.5 * (P_u + np.swapaxes(P_u, -1, -2))
            x = np.where(have[..., None], x_u, x)
            P = np.where(have[..., None, None], P_u, P)
            nis[k] = np.where(have, np.einsum("...i,...ij,...j->...", y, Si, y), np.nan)
        xs_f[k], Ps_f[k] = x, P
    return KalmanResult(xs_f, Ps_f, xs_p, Ps_p, nis)


def rts_smoother(F, result: KalmanResult) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoother: (x_smooth, P_smooth) of the same shapes as the filter's.

    C_k = P_f[k] F[k+1]^T P_p[k+1]^-1;  x_s[k] = x_f[k] + C_k (x_s[k+1] - x_p[k+1]);
    P_s[k] = P_f[k] + C_k (P_s[k+1] - P_p[k+1]) C_k^T.
    """
    F = np.asarray(F, dtype=float)
    xs = result.x_filt.copy()
    Ps = result.P_filt.copy()
    for k in range(len(xs) - 2, -1, -1):
        C = result.P_filt[k] @ np.swapaxes(F[k + 1], -1, -2) @ np.linalg.inv(result.P_pred[k + 1])
        xs[k] = result.x_filt[k] + np.einsum("...ij,...j->...i", C, xs[k + 1] - result.x_pred[k + 1])
        Ps[k] = result.P_filt[k] + C @ (Ps[k + 1] - result.P_pred[k + 1]) @ np.swapaxes(C, -1, -2)
    return xs, Ps


@maybe_njit
def _per_axis_filter(T, U, Q, z, x0, P0, r_var, x_out, P_out, nis_out):
    """``kalman_filter`` specialised to the thesis model (H = [1, 0], scalar R), axes independent.

    T (M,), U (M, A), Q (M, 2, 2), z (M, A), x0 (A, 2), P0 (2, 2); outputs (M, A, 2), (M, A, 2, 2), (M, A).
    The same equations as ``kalman_filter`` written out for 2x2 (tests check the two agree).
    """
    M, A = z.shape
    for a in range(A):
        ang, dr = x0[a, 0], x0[a, 1]
        p11, p12, p22 = P0[0, 0], P0[0, 1], P0[1, 1]
        for k in range(M):
            if k > 0:
                t = T[k]
                ang = ang - t * dr + U[k, a]
                p11 = p11 - 2.0 * t * p12 + t * t * p22 + Q[k, 0, 0]
                p12 = p12 - t * p22 + Q[k, 0, 1]
                p22 = p22 + Q[k, 1, 1]
            zk = z[k, a]
            if zk == zk:                         # not NaN: a measurement
                S = p11 + r_var
                k1 = p11 / S
                k2 = p12 / S
                y = zk - ang
                ang += k1 * y
                dr += k2 * y
                n11 = (1.0 - k1) ** 2 * p11 + k1 * k1 * r_var
                n12 = (1.0 - k1) * (p12 - k2 * p11) + k1 * k2 * r_var
                n22 = k2 * k2 * p11 - 2.0 * k2 * p12 + p22 + k2 * k2 * r_var
                p11, p12, p22 = n11, n12, n22
                nis_out[k, a] = y * y / S
            else:
                nis_out[k, a] = np.nan
            x_out[k, a, 0] = ang
            x_out[k, a, 1] = dr
            P_out[k, a, 0, 0] = p11
            P_out[k, a, 0, 1] = p12
            P_out[k, a, 1, 0] = p12
            P_out[k, a, 1, 1] = p22


def thesis_filter(T, U, Q, z, x0, P0, r_var) -> KalmanResult:
    """The per-axis recursion over epochs (transitions composed by ``compose_between_epochs``).

    Returns a KalmanResult with only the filtered moments filled (x_pred / P_pred are None-like zeros).
    """
    M, A = z.shape
    # NaN until written, then checked: an epoch the compiled loop skipped can never pass for an estimate
    x_out = np.full((M, A, 2), np.nan)
    P_out = np.full((M, A, 2, 2), np.nan)
    nis = np.full((M, A), np.nan)
    _per_axis_filter(np.ascontiguousarray(T, float), np.ascontiguousarray(U, float),
                     np.ascontiguousarray(Q, float), np.ascontiguousarray(z, float),
                     np.ascontiguousarray(x0, float), np.ascontiguousarray(P0, float), float(r_var),
                     x_out, P_out, nis)
    missing = ~(np.isfinite(x_out).all(axis=(1, 2)) & np.isfinite(P_out).all(axis=(1, 2, 3)))
    if missing.any():
        raise EstimationError(f"thesis-kf: expected a finite state at every epoch, got NaN at epoch "
                              f"{int(np.nonzero(missing)[0][0])} of {M}")
    return KalmanResult(x_out, P_out, np.zeros_like(x_out), np.zeros_like(P_out), nis)


# ----------------------------------------------------------------------------- the estimator

def measured_angles_rad(b_body_T: np.ndarray, b_ref_ned_T: np.ndarray, accel_body_m_s2) -> np.ndarray:
    """(roll, pitch, heading) (M, 3) from the magnetometer and (optionally) the accelerometer.

    ``b_ref_ned_T`` is the reference field in the NED-like frame the filter works in (for the
    declination). ``accel_body_m_s2`` (M, 3) or None (level: roll = pitch = 0).
    """
    M = len(b_body_T)
    roll = np.zeros(M)
    pitch = np.zeros(M)
    if accel_body_m_s2 is not None:
        f = np.asarray(accel_body_m_s2, dtype=float)
        roll = np.arctan2(-f[:, 1], -f[:, 2])
        pitch = np.arctan2(f[:, 0], np.hypot(f[:, 1], f[:, 2]))
    decl = np.arctan2(b_ref_ned_T[:, 1], b_ref_ned_T[:, 0])
    heading = np.array([tilt_compensated_heading_rad(m, r, p) for m, r, p in zip(b_body_T, roll, pitch)]) + decl
    ok = np.isfinite(heading)            # a NaN accelerometer row: no heading there (and no NaN carried on)
    heading[ok] = np.unwrap(heading[ok])
    return np.stack([roll, pitch, heading], axis=-1)


def compose_between_epochs(gyro_t, omega, mag_t, period_s: float, q_step: float):
    """Closed-form composition of the held gyro steps between consecutive epochs (module docstring).

    Returns (T (M,), U (M, 3) = sum dt omega, Q (M, 2, 2) per unit q) for the transition into each epoch
    (row 0 is unused: the prior sits at epoch 0).
    """
    inside = (gyro_t > mag_t[0]) & (gyro_t < mag_t[-1])
    edges = np.union1d(gyro_t[inside], mag_t)
    e0, e1 = edges[:-1], edges[1:]
    held = np.searchsorted(gyro_t, e0, side="right") - 1
    dt = (e1 - e0) * 1e-9
    ep = np.searchsorted(mag_t, e1, side="left")           # the epoch each step leads into
    t_left = (mag_t[ep] - e1) * 1e-9
    q = q_step * dt / period_s
    M = len(mag_t)
    T = np.bincount(ep, weights=dt, minlength=M)
    U = np.stack([np.bincount(ep, weights=dt * omega[held, a], minlength=M) for a in range(3)], axis=-1)
    Q = np.zeros((M, 2, 2))
    Q[:, 0, 0] = np.bincount(ep, weights=q * (1.0 + t_left**2), minlength=M)
    Q[:, 0, 1] = Q[:, 1, 0] = -np.bincount(ep, weights=q * t_left, minlength=M)
    Q[:, 1, 1] = np.bincount(ep, weights=q, minlength=M)
    return T, U, Q


def _euler_zyx_matrix(angles: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) for rows (roll, pitch, yaw)."""
    return Rotation.from_euler("ZYX", angles[:, ::-1]).as_matrix()


def _euler_rates_to_ref(angles: np.ndarray) -> np.ndarray:
    """M (N, 3, 3): the reference-axes rotation vector of small changes (d roll, d pitch, d yaw)."""
    pitch, yaw = angles[:, 1], angles[:, 2]           # a roll change is about Rz Ry e_x for any roll
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    M = np.zeros((len(angles), 3, 3))
    M[:, :, 0] = np.stack([cy * cp, sy * cp, -sp], axis=-1)     # Rz Ry e_x
    M[:, :, 1] = np.stack([-sy, cy, np.zeros_like(cy)], axis=-1)  # Rz e_y
    M[:, 2, 2] = 1.0                                             # e_z
    return M


def estimate_thesis_kf(meas: Measurements, config: EstimatorConfig, progress: ProgressFn = None,
                       options: ThesisKFConfig = ThesisKFConfig()) -> Estimate:
    """The thesis's per-axis filter over the log; one Estimate row per used magnetometer epoch."""
    t_start = time.perf_counter()
    prob = build_problem(meas, config)          # gyro stamps shifted, NaN rows dropped, IGRF reference
    gyro_t, omega, mag_t = prob.gyro_t_ns, prob.omega, prob.mag_t_ns
    M = len(mag_t)
    R_ned_ref = np.eye(3) if config.frame in ("ned", "eci") else frames.R_ned_ref(config.frame)
    b_ref_ned = prob.b_ref_T @ R_ned_ref.T
    gi = np.clip(np.searchsorted(gyro_t, mag_t, side="right") - 1, 0, len(gyro_t) - 1)
    use_accel = meas.accel_body_m_s2 is not None and config.frame in ("ned", "enu")
    accel = meas.accel_body_m_s2[gi] if use_accel else None
    z = measured_angles_rad(prob.b_body_T, b_ref_ned, accel)             # (M, 3)

    period_s = float(np.median(np.diff(gyro_t))) * 1e-9
    s0 = options.initial_sigma_deg * DEG2RAD
    s_obs = options.observation_sigma_deg * DEG2RAD
    s_q = options.state_sigma_deg * DEG2RAD
    T, U, Qu = compose_between_epochs(gyro_t, omega, mag_t, period_s, s_q**2)
    first = np.argmax(np.isfinite(z), axis=0)                            # first measured angle per axis
    x0 = np.stack([np.nan_to_num(z[first, np.arange(3)]), np.zeros(3)], axis=-1)
    P0 = np.eye(2) * s0**2
    res = thesis_filter(T, U, Qu, z, x0, P0, s_obs**2)
    if progress is not None:
        progress(M, M)

    angles = res.x_filt[:, :, 0]                                         # (M, 3) roll, pitch, yaw
    drift = res.x_filt[:, :, 1]
    R_ned_body = _euler_zyx_matrix(angles)
    Mj = _euler_rates_to_ref(angles)
    cov_ned = np.einsum("nij,nj,nkj->nik", Mj, res.P_filt[:, :, 0, 0], Mj)
    R_ref_ned = R_ned_ref.T
    R_ref_body = np.einsum("ij,njk->nik", R_ref_ned, R_ned_body)
    cov_att = np.einsum("ij,njk,lk->nil", R_ref_ned, cov_ned, R_ref_ned)
    cov_b = np.zeros((M, 3, 3))
    idx = np.arange(3)
    cov_b[:, idx, idx] = res.P_filt[:, :, 1, 1]
    diag = {
        "counts": dict(prob.counts),
        "angle_source": {"heading": "magnetometer (thesis eq. 4.10-4.12) + IGRF declination",
                         "roll_pitch": "accelerometer" if use_accel else "level (zero)"},
        "tuning": {"initial_sigma_deg": options.initial_sigma_deg,
                   "observation_sigma_deg": options.observation_sigma_deg,
                   "state_sigma_deg_per_step": options.state_sigma_deg, "step_s": period_s},
        "nis_mean": [float(x) for x in np.nanmean(res.nis, axis=0)],
        "model_note": ("per-axis small-angle filter: on a tumbling (orbit) log its attitude is not an "
                       "estimate" if config.frame == "eci" else "per-axis small-angle filter (level table)"),
        "wall_time_s": time.perf_counter() - t_start,
    }
    return Estimate(estimator="thesis-kf", frame=config.frame, t_ns=mag_t.astype(np.int64),
                    q_ref_body_wxyz=frames.rotation_to_quat_wxyz(Rotation.from_matrix(R_ref_body)),
                    gyro_bias_body_rad_s=drift, cov_att_rad2=cov_att, cov_bias_rad2_s2=cov_b,
                    omega_body_rad_s=omega[gi] - drift, diagnostics=diag)
