"""Multiplicative extended Kalman filter (MEKF): attitude error and gyro bias, six states
(Lefferts, Markley & Shuster, "Kalman filtering for spacecraft attitude estimation", JGCD 5(5), 1982;
Markley & Crassidis, "Fundamentals of Spacecraft Attitude Determination and Control", 2014, sec. 6.2).

No well-kept library provides this filter with a gyro-bias state: filterpy has generic linear / extended
Kalman filters but no multiplicative attitude error; GTSAM 4.3's Rot3 filters (ExtendedKalmanFilterRot3,
ManifoldEKFRot3, InvariantEKFRot3) carry no bias state (GTSAM_NOTES); ahrs 0.4's EKF is an additive
quaternion filter without a bias state. So it is written here, in numpy, with the per-sample loop
compiled by numba when numba is installed (``fusion.estimators.jit``: a content-keyed disk cache) and a plain numpy loop otherwise
(the same equations, ~20x slower; ``benchmarks/bench_mekf.py`` measures both).

State and error. The attitude error is taken about the REFERENCE axes (left multiplicative; the
"right-invariant" error of Barrau & Bonnabel, "The invariant extended Kalman filter as a stable
observer", IEEE TAC 62(4), 2017). LMS 1982 take it in the body frame; the two are the same filter to first
order, but with the body-frame error the magnetometer Jacobian ``[(R_hat^T b_ref) x]`` moves with every
correction, and on a fixed field (a lab without gravity, or a static body) each update then leaks false
information into the unobservable rotation about the field and the bias along it: measured here, the
body-frame form reached a bias error of ~700 deg/h on lab-static while claiming 8 deg/h (the
GTSAM_NOTES symptom "covariance claimed ~28 deg/h along the field"). With the reference-frame error
the Jacobian ``[b_ref x]`` does not depend on the estimate and the attitude block of Phi is the
identity, so an unobservable direction stays unobservable in the filter::

    nominal   q_ref_body (Hamilton, scalar first), gyro bias b_body (rad/s)
    truth     R_ref_body = Exp(eps_ref) R_hat,   b = b_hat + beta
    x = [eps_ref, beta] (6),  P (6x6: attitude about the reference axes, bias about the body axes)
    reported  cov_att_rad2 = P_ee directly; cov_bias_rad2_s2 = P_bb

Gyro model (the graph's; fusion.estimators.graph / factors.gyro)::

    omega_meas = omega + b + eta_v,   db/dt = eta_u,
    E[eta_v eta_v^T] = sigma_v^2 I delta(t)   sigma_v = config.gyro_noise_density_rad_s_sqrt_hz
    E[eta_u eta_u^T] = sigma_u^2 I delta(t)   sigma_u = config.gyro_bias_rw_rad_s2_sqrt_hz
    d eps/dt = -R_hat (beta + eta_v),  d beta/dt = eta_u

Propagation over each held gyro sample (zero-order hold: sample k covers [t_k, t_k+1), stamps moved back
by ``config.gyro_delay_s`` as the graph does; a hold is split where a magnetometer epoch falls inside it)::

    w = omega_meas_k - b_hat,  phi = w dt
    q_hat <- q_hat (x) q(Exp(phi))                          exact for the held rate
    Phi = [[I, -dt R_hat_k J_l(phi)], [0, I]]               J_l: left Jacobian of SO(3);
                                                            dt R_k J_l(phi) = int R_hat(tau) dtau exactly
    Q   = [[(sigma_v^2 dt + sigma_u^2 dt^3 / 3) I, -(sigma_u^2 dt^2 / 2) R_hat_k],
           [-(sigma_u^2 dt^2 / 2) R_hat_k^T,        (sigma_u^2 dt) I          ]]   (Farrenkopf 1978;
                                                            isotropic noise is unchanged by R_hat)
    P <- Phi P Phi^T + Q

Magnetometer update: the full 3-vector field residual, the graph's MagFactor1 model
(``b_meas = R_ref_body^T b_ref + v``, ``v ~ N(0, config.mag_sigma_T^2 I)``; nT inside for conditioning),
with the residual rotated into the reference frame (R_hat v has the same isotropic covariance)::

    y = R_hat b_meas - b_ref = [b_ref x] eps + R_hat v,   H = [[b_ref x], 0_3]
    S = H P H^T + sigma^2 I,  K = P H^T S^-1,  [eps, beta] = K y
    q_hat <- q(Exp(eps)) (x) q_hat,  b_hat <- b_hat + beta
    P <- (I - K H) P (I - K H)^T + sigma^2 K K^T           (Joseph form)

Gravity update (ground logs with an accelerometer, frame 'ned' / 'enu', ``config.gravity``): every
``keyframe_dt_s`` the mean specific force since the previous such epoch, moved into the body frame at a
magnetometer epoch with the gyro (factors/gravity.py ``window_specific_force``), is gated as in the
graph (``| |f| - g | < gravity_gate_m_s2`` and mean rate below ``gravity_max_rate_rad_s``) and, when it
passes, applied after that epoch's magnetometer update as the same vector update with unit vectors::

    y = R_hat f/|f| - up_ref = [up_ref x] eps + v,   v ~ N(0, gravity_sigma_rad^2 I)

(the component along up_ref carries no information; it is second order). Used / gated windows are
counted in ``diagnostics['counts']`` (``gravity_used``, ``gravity_gated``). In orbit (frame 'eci') or
without an accelerometer it is never applied.

With ``mag_model='yaw'`` (ground logs whose tilt the gravity update holds) the magnetometer update is
the scalar heading of the measured field in the estimated attitude against the reference declination
(the graph's factors/gravity.py ``mag_heading_factor``)::

    y = wrap(psi(R_hat b_meas) - psi(b_ref)) = g^T [v x] eps + w,   v = R_hat b_meas,
    g = d psi / d v,   w ~ N(0, (mag_sigma_T / |b_ref horizontal|)^2)

Gyro gaps (``graph.gyro_gap_threshold_s``: stamps further apart than ``config.gap_s`` and 10 periods,
the graph estimators' definition; magnetometer samples inside a gap are dropped by ``build_problem``):
the held rate is NOT propagated across. At the first magnetometer epoch after the gap the filter
restarts from the start-up alignment (the bank about the field, or TRIAD with gravity) with the gyro
bias kept and its covariance grown by the random walk over the time since the last update,
``P_bb + sigma_u^2 dt I``, and a zero attitude-bias cross-covariance; the bank is pruned, selected and
replayed as at start-up (the replay back to the restart epoch, with that bias prior). Counted in
``diagnostics['counts']['gyro_gap_restarts']`` and said in ``diagnostics['warnings']``. The compiled
chunks end before such an epoch, so the per-sample loop has no gap check.

NaN magnetometer rows and samples outside the gyro span are skipped (``diagnostics['counts']``). The
graph's ``mag_model='heading'`` and ``hard_iron`` options are not modelled here (six states, 3-D field);
``diagnostics['not_modelled']`` lists them when the config asks for them.

Start without truth:

- gravity present (accelerometer, 'ned'/'enu', at rest): TRIAD on gravity and the field, the graph's
  alignment (``fusion.estimators.graph.align``), one filter;
- otherwise one field vector fixes two axes only: the rotation about the field is unknown. A bank of
  ``n_hypotheses`` filters starts from the smallest rotation aligning the first field sample, turned
  by 0, 90, 180, 270 deg about the reference field (each with ``weak_axis_sigma_rad`` about the field and
  ``cross_axis_sigma_rad`` across it). Each accumulates its negative log-likelihood
  ``J = sum(y^T S^-1 y + log det S)``; a hypothesis is dropped when its J exceeds the best by
  ``prune_delta_nll`` (a likelihood ratio of exp(-prune_delta_nll / 2)), or when it has converged to
  within ``merge_angle_rad`` of a better one. Until one is left, the output is the best hypothesis, its
  covariance widened by the weighted spread of the others (weights exp(-(J - J_best) / 2)): with an
  unresolved bank (a fixed site without gravity) the reported sigma about the field stays large.
  Decisions are taken every ``bank_decision_epochs`` magnetometer epochs (30 times less often once a
  bank has stayed unresolved for 10 minutes). Once one hypothesis is left at t_sel, its state is carried
  back to the first epoch with the gyro and one filter is restarted there (``replay_sigma_rad`` prior)
  over the buffered epochs: the bank's early updates were linearised about starts up to 45 deg off, and
  measured over 20 simulated orbits the replay cut the worst error after convergence from 5.7 to 2.2 deg.
  Outputs up to t_sel stay as the bank emitted them, so every output uses only data up to its time.

``diagnostics['converge_time_s']``: the time from the first magnetometer epoch after which the bank has
one hypothesis left AND the largest principal attitude sigma stays below ``converge_sigma_rad`` to the
end of the log; None when that never happens (the weak axis stays unobservable).

Output: one Estimate row at every used magnetometer epoch, after its update.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fusion import frames
from fusion.errors import ConfigError, EstimationError
from fusion.estimators.base import EstimatorConfig, ProgressFn
from fusion.estimators.alignment import align
from fusion.estimators.problem import build_problem
from fusion.types import Estimate, Measurements
from fusion.units import DEG2RAD

from fusion.estimators.jit import HAVE_NUMBA, maybe_njit
NT_PER_T = 1e9
SERIES_BELOW_RAD = 1e-2     # below this angle the SO(3) coefficients use their 4th-order series
CHUNK_EPOCHS = 6000         # magnetometer epochs per compiled call once the bank is resolved (progress)
BANK_SLOW_AFTER_S = 600.0   # a bank still unresolved after this long (the weak axis is unobservable) ...
BANK_SLOW_FACTOR = 30       # ... is decided on this many times less often (30 s): the per-round cost is Python
# Hypotheses whose accumulated negative log-likelihoods differ by less than this are tied (a likelihood
# ratio of 1 + 1e-6: no evidence either way); the tie goes to the lowest hypothesis number (0 = the
# alignment itself). At the first epochs the bank's starts are rotations about the reference field, which
# one field sample cannot tell apart: their J differ only by rounding (~1e-14), and a plain argmin then
# picked whichever start the machine's rounding favoured (numba against numpy, one CPU against another;
# issue #14). Rounding in J stays below ~1e-10 over any bank phase, far under the tie width.
TIE_DELTA_NLL = 1e-6


@dataclass(frozen=True)
class MEKFConfig:
    """Start-up and bookkeeping settings of the MEKF (its noise model is the EstimatorConfig's)."""

    n_hypotheses: int = 4                          # starts spread evenly about the field (no gravity)
    weak_axis_sigma_rad: float = 45.0 * DEG2RAD    # per hypothesis, about the reference field
    cross_axis_sigma_rad: float = 5.0 * DEG2RAD    # across the field (one sample fixes it to ~0.5 deg)
    prune_delta_nll: float = 30.0                  # drop when J - J_best exceeds this (ratio e^-15)
    merge_angle_rad: float = 1.0 * DEG2RAD         # drop a hypothesis this close to a better one
    bank_decision_epochs: int = 10                 # prune / merge every this many magnetometer epochs
    converge_sigma_rad: float = 1.0 * DEG2RAD      # largest principal sigma that counts as converged
    replay_on_selection: bool = True               # relinearised replay of the start once one is left
    replay_sigma_rad: float = 10.0 * DEG2RAD       # attitude prior sigma of the replayed start
    use_numba: bool = True                         # False: the numpy loop (the benchmark's baseline)

    def __post_init__(self):
        if int(self.n_hypotheses) < 1:
            raise ConfigError(f"n_hypotheses: expected >= 1, got {self.n_hypotheses!r}")
        for name in ("weak_axis_sigma_rad", "cross_axis_sigma_rad", "prune_delta_nll", "merge_angle_rad",
                     "converge_sigma_rad", "replay_sigma_rad"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ConfigError(f"{name}: expected a finite value > 0, got {v!r}")
        if int(self.bank_decision_epochs) < 1:
            raise ConfigError(f"bank_decision_epochs: expected >= 1, got {self.bank_decision_epochs!r}")


# ----------------------------------------------------------------------------- compiled kernel

@maybe_njit
def _so3_coefficients(th2):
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
def _quat_multiply(q, aw, ax, ay, az, left):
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
    s, c, d, hs, hc = _so3_coefficients(th2)
    _quat_to_matrix_into(q, Rk)
    _quat_multiply(q, hc, hs * px, hs * py, hs * pz, False)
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
    s, c, d, hs, hc = _so3_coefficients(th2)
    _quat_multiply(q, hc, hs * dx[0], hs * dx[1], hs * dx[2], True)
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
    s, c, d, hs, hc = _so3_coefficients(d0 * d0 + d1 * d1 + d2 * d2)
    _quat_multiply(q, hc, hs * d0, hs * d1, hs * d2, True)
    b[0] += Kh[3] * y
    b[1] += Kh[4] * y
    b[2] += Kh[5] * y
    return y * y / Sv, math.log(Sv)


@maybe_njit
def _run_compiled(gyro_t, omega, mag_t, b_meas, b_ref, m0, m1, i, t_cur, q, b, P, J, nd2, rw2, r_var,
                  yaw_mode, g_meas, g_use, g_ref, g_var, out_q, out_b, out_P, out_nis, out_J):
    """Epochs [m0, m1) for every hypothesis in (q, b, P, J); outputs at [m - m0]. Returns (i, t_cur)."""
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
    for m in range(m0, m1):
        tm = mag_t[m]
        i_end = i
        for h in range(n_hyp):
            ii = i
            tc = t_cur
            while ii + 1 < n_gyro and gyro_t[ii + 1] <= tm:
                dt = (gyro_t[ii + 1] - tc) * 1e-9
                if dt > 0.0:
                    _propagate(q[h], b[h], P[h], omega[ii], dt, nd2, rw2, Rk, Bm, V)
                tc = gyro_t[ii + 1]
                ii += 1
            if tm > tc:
                _propagate(q[h], b[h], P[h], omega[ii], (tm - tc) * 1e-9, nd2, rw2, Rk, Bm, V)
            i_end = ii
        i = i_end
        t_cur = tm
        for h in range(n_hyp):
            if yaw_mode > 0:
                nis, logdet = _update_heading(q[h], b[h], P[h], b_meas[m], b_ref[m], r_var, yaw_mode == 2, Rk, Hh,
                                              PHh, Kh, IKH, T)
            else:
                nis, logdet = _update(q[h], b[h], P[h], b_meas[m], b_ref[m], r_var, Rk, Hs, PHt, S, Si, K, IKH, T)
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
def _integrate_attitude(gyro_t, omega, i, t_from, t_to, q, b):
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
        s, c, d, hs, hc = _so3_coefficients(px * px + py * py + pz * pz)
        _quat_multiply(q, hc, hs * px, hs * py, hs * pz, False)
        tc = t_next
        if i + 1 < n_gyro and gyro_t[i + 1] <= tc:
            i += 1


# ----------------------------------------------------------------------------- numpy loop (fallback)

_EYE3 = np.eye(3)


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _quat_mult(q, r):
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
    return _so3_coefficients.py_func(th2) if HAVE_NUMBA else _so3_coefficients(th2)


def _so3_coefficients_vec(th2: np.ndarray):
    """``_so3_coefficients`` over arrays (the same series below SERIES_BELOW_RAD)."""
    th4 = th2 * th2
    small = th2 < SERIES_BELOW_RAD * SERIES_BELOW_RAD
    th = np.sqrt(np.where(small, 1.0, th2))
    sn, cs = np.sin(th), np.cos(th)
    c = np.where(small, 0.5 - th2 / 24.0 + th4 / 720.0, (1.0 - cs) / np.where(small, 1.0, th2))
    d = np.where(small, 1.0 / 6.0 - th2 / 120.0 + th4 / 5040.0, (th - sn) / (th * th * th))
    hs = np.where(small, 0.5 - th2 / 48.0 + th4 / 3840.0, np.sin(0.5 * th) / th)
    hc = np.where(small, 1.0 - th2 / 8.0 + th4 / 384.0, np.cos(0.5 * th))
    return c, d, hs, hc


def _propagate_interval_np(q, b, P, omega_k, dt_k, nd2, rw2):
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
    qn = _quat_mult(np.array([hc, hs * dx[0], hs * dx[1], hs * dx[2]]), q)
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
    qn = _quat_mult(np.array([hc, hs * dx[0], hs * dx[1], hs * dx[2]]), q)
    q[:] = qn / np.linalg.norm(qn)
    b += dx[3:]
    return y * y / S, math.log(S)


def _run_numpy(gyro_t, omega, mag_t, b_meas, b_ref, m0, m1, i, t_cur, q, b, P, J, nd2, rw2, r_var,
               yaw_mode, g_meas, g_use, g_ref, g_var, out_q, out_b, out_P, out_nis, out_J):
    """The same filter as ``_run_compiled`` in numpy (the fallback and the benchmark baseline): the holds
    between two epochs are propagated together (``_propagate_interval_np``), the update is the same."""
    for m in range(m0, m1):
        tm = int(mag_t[m])
        i_end = int(np.searchsorted(gyro_t, tm, side="right") - 1)
        starts = np.concatenate([[t_cur], gyro_t[i + 1:i_end + 1]])
        ends = np.concatenate([gyro_t[i + 1:i_end + 1], [tm]])
        dt_k = (ends - starts) * 1e-9
        held = np.arange(i, i_end + 1)
        keep = dt_k > 0.0
        dt_k, held = dt_k[keep], held[keep]
        for h in range(q.shape[0]):
            if len(dt_k):
                _propagate_interval_np(q[h], b[h], P[h], omega[held], dt_k, nd2, rw2)
        i, t_cur = i_end, tm
        for h in range(q.shape[0]):
            if yaw_mode > 0:
                nis, logdet = _update_heading_np(q[h], b[h], P[h], b_meas[m], b_ref[m], r_var, yaw_mode == 2)
            else:
                nis, logdet = _update_np(q[h], b[h], P[h], b_meas[m], b_ref[m], r_var)
            J[h] += nis + logdet
            if g_use[m]:
                g_nis, g_logdet = _update_np(q[h], b[h], P[h], g_meas[m], g_ref, g_var[m])
                J[h] += g_nis + g_logdet
            k = m - m0
            out_q[k, h], out_b[k, h], out_P[k, h] = q[h], b[h], P[h]
            out_nis[k, h], out_J[k, h] = nis, J[h]
    return i, t_cur


# ----------------------------------------------------------------------------- start-up

@dataclass
class _Bank:
    q: np.ndarray        # (H, 4) wxyz
    b: np.ndarray        # (H, 3)
    P: np.ndarray        # (H, 6, 6) attitude about reference axes, bias about body axes
    J: np.ndarray        # (H,)
    ids: np.ndarray      # (H,) original hypothesis numbers
    method: str
    events: list


def _initial_bank(prob, meas: Measurements, config: EstimatorConfig, options: MEKFConfig, m_start: int = 0,
                  start_kf: int = 0, b0=None, Pb=None) -> _Bank:
    """The start-up alignment at magnetometer epoch ``m_start`` (keyframe ``start_kf`` for the gravity
    TRIAD): the log's start, or the first epoch after a gyro gap, where the bias is carried over
    (``b0``, ``Pb``) instead of starting from zero with the turn-on prior."""
    if Pb is None:
        Pb = np.eye(3) * config.gyro_bias_prior_sigma_rad_s**2
    b0 = np.zeros(3) if b0 is None else np.asarray(b0, dtype=float)
    if meas.accel_body_m_s2 is not None and config.frame in ("ned", "enu"):
        al = align(prob, meas, config, start_kf=start_kf)
        if al.method == "triad-gravity-mag":
            R0 = al.R_ref_body0
            P = np.zeros((1, 6, 6))
            P[0, :3, :3] = al.cov_ref_rad2
            P[0, 3:, 3:] = Pb
            q = frames.rotation_to_quat_wxyz(Rotation.from_matrix(R0))[None]
            return _Bank(q, b0[None].copy(), P, np.zeros(1), np.zeros(1, dtype=int), al.method, [])
    from factors.priors import align_single_vector
    b_ref0, b_body0 = prob.b_ref_T[m_start], prob.b_body_T[m_start]
    u = b_ref0 / np.linalg.norm(b_ref0)
    R0 = align_single_vector(b_ref0, b_body0)
    n = int(options.n_hypotheses)
    P_ref = options.weak_axis_sigma_rad**2 * np.outer(u, u) + options.cross_axis_sigma_rad**2 * (
        np.eye(3) - np.outer(u, u))
    qs, Ps = [], []
    for h in range(n):
        Rh = Rotation.from_rotvec(u * (2.0 * math.pi * h / n)).as_matrix() @ R0
        qs.append(frames.rotation_to_quat_wxyz(Rotation.from_matrix(Rh)))
        P = np.zeros((6, 6))
        P[:3, :3] = P_ref
        P[3:, 3:] = Pb
        Ps.append(P)
    method = "single-vector" if n == 1 else f"bank-{n}-about-field"
    return _Bank(np.array(qs), np.tile(b0, (n, 1)), np.array(Ps), np.zeros(n), np.arange(n), method, [])


def _gap_restart_epochs(prob, mag_t: np.ndarray) -> np.ndarray:
    """Magnetometer epochs at which the filter restarts: the first epoch after each gyro gap
    (``prob.gap_gyro_idx``, ``graph.gyro_gap_threshold_s``) that the filter would otherwise cross, i.e.
    after its first epoch and before the end. Samples inside a gap were dropped by build_problem."""
    gaps = np.asarray(getattr(prob, "gap_gyro_idx", ()), dtype=np.int64)
    if len(gaps) == 0:
        return np.zeros(0, dtype=np.int64)
    t_after = np.asarray(prob.gyro_t_ns)[gaps + 1]
    m = np.searchsorted(mag_t, t_after, side="left")
    return np.unique(m[(t_after > mag_t[0]) & (m > 0) & (m < len(mag_t))])


def _restart_after_gap(bank: _Bank, prob, meas, config: EstimatorConfig, options: MEKFConfig, mag_t, m: int,
                       rw2: float) -> _Bank:
    """A gyro gap ends before epoch m: nothing measured the rotation across it, so the attitude is not
    propagated with the held rate; a new start-up alignment at epoch m replaces it (the bank about the
    field, or TRIAD with gravity). The best hypothesis's gyro bias is kept, its covariance grown by the
    random walk over the time since the last update (rw2 * dt, the gap and the bit either side); the
    attitude-bias cross-covariance restarts at zero (the new attitude comes from new measurements)."""
    best = best_hypothesis(bank.J)
    dt_s = (int(mag_t[m]) - int(mag_t[m - 1])) * 1e-9
    Pb = bank.P[best, 3:, 3:] + rw2 * dt_s * np.eye(3)
    # the keyframe at or before epoch m: the one on the first gyro sample after the gap (build_problem puts
    # keyframes on both sides of a gap), where graph.align's TRIAD reads the accelerometer
    start_kf = max(int(np.searchsorted(prob.kf_t_ns, mag_t[m], side="right")) - 1, 0)
    new = _initial_bank(prob, meas, config, options, m_start=m, start_kf=start_kf, b0=bank.b[best],
                        Pb=0.5 * (Pb + Pb.T))
    new.events = bank.events
    new.events.append({"t_s": (int(mag_t[m]) - int(mag_t[0])) * 1e-9, "hypothesis": int(bank.ids[best]),
                       "action": "restarted after gyro gap", "dt_s": dt_s})
    return new


def _quat_rel_rotvec(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    """Rotation vectors Log(R_b R_a^T) (about the reference axes), row-wise, from wxyz quaternions
    (..., 4) (plain numpy: the bank bookkeeping runs every second while hypotheses are alive)."""
    wa, va = qb[..., :1], qb[..., 1:]                  # q_b (x) conj(q_a)
    wb, vb = qa[..., :1], -qa[..., 1:]
    w = wa * wb - np.sum(va * vb, axis=-1, keepdims=True)
    cx = va[..., 1] * vb[..., 2] - va[..., 2] * vb[..., 1]     # np.cross is slow on tiny arrays
    cy = va[..., 2] * vb[..., 0] - va[..., 0] * vb[..., 2]
    cz = va[..., 0] * vb[..., 1] - va[..., 1] * vb[..., 0]
    v = wa * vb + wb * va + np.stack([cx, cy, cz], axis=-1)
    v = np.where(w < 0.0, -v, v)
    w = np.abs(w)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    ang = 2.0 * np.arctan2(n, w)
    scale = np.where(n > 1e-12, ang / np.maximum(n, 1e-300), 2.0 / np.maximum(w, 1e-300))
    return v * scale


def _spread(out_q, out_b, out_J, best):
    """Per epoch: the weighted spread of the hypotheses about the best (reference axes), 6x6."""
    n_ep, n_h = out_J.shape
    rows = np.arange(n_ep)
    w = np.exp(-0.5 * (out_J - out_J[rows, best][:, None]))
    w /= w.sum(axis=1, keepdims=True)
    d = np.concatenate([_quat_rel_rotvec(out_q[rows, best][:, None, :], out_q),
                        out_b - out_b[rows, best][:, None, :]], axis=2)          # (n, H, 6)
    return np.einsum("nh,nhi,nhj->nij", w, d, d)


def best_hypothesis(J: np.ndarray) -> np.ndarray | int:
    """Index of the most likely hypothesis along the last axis of J, ties (``TIE_DELTA_NLL``) to the lowest."""
    J = np.asarray(J, dtype=float)
    best = np.argmax(J <= np.min(J, axis=-1, keepdims=True) + TIE_DELTA_NLL, axis=-1)
    return int(best) if J.ndim == 1 else best


def _bank_decide(bank: _Bank, t_s: float, options: MEKFConfig) -> None:
    """Prune by likelihood ratio, then merge hypotheses that converged onto a better one."""
    keep = np.ones(len(bank.J), dtype=bool)
    best = best_hypothesis(bank.J)
    for h in range(len(bank.J)):
        if h != best and bank.J[h] - bank.J[best] > options.prune_delta_nll:
            keep[h] = False
            bank.events.append({"t_s": t_s, "hypothesis": int(bank.ids[h]), "action": "pruned",
                                "delta_nll": float(bank.J[h] - bank.J[best])})
    order = np.argsort(bank.J)
    for a_i, a in enumerate(order):
        if not keep[a]:
            continue
        for b in order[a_i + 1:]:
            if keep[b] and np.linalg.norm(_quat_rel_rotvec(bank.q[a], bank.q[b])) < options.merge_angle_rad:
                keep[b] = False
                bank.events.append({"t_s": t_s, "hypothesis": int(bank.ids[b]), "action": "merged",
                                    "into": int(bank.ids[a])})
    if not keep.all():
        bank.q, bank.b, bank.P = bank.q[keep].copy(), bank.b[keep].copy(), bank.P[keep].copy()
        bank.J, bank.ids = bank.J[keep].copy(), bank.ids[keep].copy()


def _replay(bank: _Bank, config: EstimatorConfig, options: MEKFConfig, gyro_t, omega, mag_t, b_meas, b_ref,
            m_end: int, run, noise, i0: int, t_cur: int, m_start: int = 0, Pb0=None):
    """Relinearised restart once the bank has one hypothesis left at epoch m_end - 1 (the bank started at
    epoch ``m_start`` with gyro sample ``i0`` held: the log's start, or the restart after a gyro gap,
    whose carried-over bias covariance ``Pb0`` is the replay's bias prior).

    The winner's attitude is carried back to the first epoch with its bias (the gyro, inverted), and one
    filter is started there with a moderate prior (``replay_sigma_rad`` about every axis, the bias prior's
    sigma about the winner's bias) and run again over the buffered epochs [0, m_end). The filter bank's
    early updates were linearised about starts up to 45 deg off; the replay linearises them about the
    winner's trajectory. Only data up to epoch m_end - 1 is used, so the estimates stay causal (a live
    filter needs a buffer of t_sel seconds). The live outputs up to then are kept as emitted.
    """
    q_back = bank.q[0].copy()
    b_sel = bank.b[0].copy()
    # R(t0) = R(t_sel) DeltaR(t0 -> t_sel)^T: integrate forward from t0 with the same holds, then undo
    dq = np.array([1.0, 0.0, 0.0, 0.0])
    _integrate_attitude(gyro_t, omega, i0, int(mag_t[m_start]), t_cur, dq, b_sel)
    dq_inv = dq * np.array([1.0, -1.0, -1.0, -1.0])
    q0 = _quat_mult(q_back, dq_inv)
    q0 /= np.linalg.norm(q0)
    P0 = np.zeros((1, 6, 6))
    P0[0, :3, :3] = np.eye(3) * options.replay_sigma_rad**2
    P0[0, 3:, 3:] = np.eye(3) * config.gyro_bias_prior_sigma_rad_s**2 if Pb0 is None else Pb0
    bank.q, bank.b, bank.P, bank.J = q0[None].copy(), b_sel[None].copy(), P0, np.zeros(1)
    n = m_end - m_start
    scratch = (np.empty((n, 1, 4)), np.empty((n, 1, 3)), np.empty((n, 1, 6, 6)), np.empty((n, 1)),
               np.empty((n, 1)))
    i_r, t_r = run(gyro_t, omega, mag_t, b_meas, b_ref, m_start, m_end, i0, int(mag_t[m_start]), bank.q, bank.b,
                   bank.P, bank.J, *noise, *scratch)
    bank.events.append({"t_s": (int(mag_t[m_end - 1]) - int(mag_t[0])) * 1e-9, "hypothesis": int(bank.ids[0]),
                        "action": "replayed", "epochs": int(n)})
    return int(i_r), int(t_r)


def gravity_epochs(prob, config: EstimatorConfig):
    """Per magnetometer epoch: the gated mean specific force direction (unit, body) and a use flag,
    one window every ``keyframe_dt_s`` (module docstring); counts go into ``prob.counts``."""
    from factors import gravity
    M = len(prob.mag_t_ns)
    g_meas = np.zeros((M, 3))
    g_use = np.zeros(M, dtype=np.bool_)
    g_var = np.zeros(M)
    if "gravity_used" not in prob.counts:            # no accelerometer, frame eci, or config.gravity False
        return g_meas, g_use, np.array([0.0, 0.0, 1.0]), g_var
    g_ref = gravity.up_ref(config.frame)
    counts = {"gravity_used": 0, "gravity_rest": 0, "gravity_gated": 0, "gravity_no_accel": 0}
    step_ns = int(round(config.keyframe_dt_s * 1e9))
    gyro_t, mag_t = prob.gyro_t_ns, prob.mag_t_ns
    t_last = int(mag_t[0])
    for m in range(M):
        tm = int(mag_t[m])
        if tm - t_last < step_ns:
            continue
        i0 = int(np.searchsorted(gyro_t, t_last, side="left"))
        i1 = int(np.searchsorted(gyro_t, tm, side="left"))
        t_last = tm
        if i1 - i0 < 1:
            continue
        f, rate, n, spread = gravity.window_specific_force(prob.omega[i0:i1], prob.accel[i0:i1], gyro_t[i0:i1], tm,
                                                           np.zeros(3))
        if n == 0:
            counts["gravity_no_accel"] += 1
        elif gravity.passes_gate(f, rate, prob.gravity_m_s2, config.gravity_gate_m_s2, config.gravity_max_rate_rad_s):
            rest = gravity.is_rest(spread, rate, gravity.REST_SPREAD_M_S2, gravity.REST_RATE_RAD_S)
            g_meas[m] = f / np.linalg.norm(f)
            g_use[m] = True
            g_var[m] = (config.gravity_rest_sigma_rad if rest else config.gravity_sigma_rad) ** 2
            counts["gravity_used"] += 1
            counts["gravity_rest"] += int(rest)
        else:
            counts["gravity_gated"] += 1
    prob.counts.update(counts)
    return g_meas, g_use, g_ref, g_var


def _check_written(oq, ob, oP, oJ, m0: int, t_s: float) -> None:
    """Every output of a kernel call is finite: a NaN left means an epoch was not written (or diverged)."""
    for name, a in (("attitude", oq), ("bias", ob), ("covariance", oP), ("likelihood", oJ)):
        bad = ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
        if bad.any():
            k = int(np.nonzero(bad)[0][0])
            raise EstimationError(f"mekf: expected a finite {name} at every epoch, got NaN at epoch {m0 + k} "
                                  f"(t = {t_s:.3f} s + the chunk's {k}th epoch)")


def _not_modelled(config: EstimatorConfig) -> list[str]:
    """Graph options this six-state filter does not have (it always uses the 3-D field model)."""
    out = []
    if getattr(config, "mag_model", "field") not in ("field", "yaw"):
        out.append(f"mag_model={config.mag_model!r}: the MEKF uses the 3-D field model")
    if getattr(config, "hard_iron", False):
        out.append("hard_iron=True: the MEKF has no hard-iron state")
    return out


# ----------------------------------------------------------------------------- the estimator

def estimate_mekf(meas: Measurements, config: EstimatorConfig, progress: ProgressFn = None,
                  options: MEKFConfig = MEKFConfig()) -> Estimate:
    """MEKF over the whole log; one Estimate row per used magnetometer epoch (module docstring)."""
    t_start = time.perf_counter()
    prob = build_problem(meas, config)      # gyro stamps shifted, NaN rows dropped, IGRF reference field
    est = run_mekf(prob, meas, config, progress, options)
    est.diagnostics["wall_time_s"] = time.perf_counter() - t_start
    return est


def run_mekf(prob, meas: Measurements, config: EstimatorConfig, progress: ProgressFn = None,
             options: MEKFConfig = MEKFConfig()) -> Estimate:
    """The filter on a prepared ``fusion.estimators.graph.Problem`` (what the benchmark times)."""
    t_start = time.perf_counter()
    bank = _initial_bank(prob, meas, config, options)
    run = _run_compiled if (HAVE_NUMBA and options.use_numba) else _run_numpy
    gyro_t = np.ascontiguousarray(prob.gyro_t_ns)
    omega = np.ascontiguousarray(prob.omega, dtype=float)
    mag_t = np.ascontiguousarray(prob.mag_t_ns)
    b_meas = np.ascontiguousarray(prob.b_body_T * NT_PER_T)
    b_ref = np.ascontiguousarray(prob.b_ref_T * NT_PER_T)
    nd2 = config.gyro_noise_density_rad_s_sqrt_hz**2
    rw2 = config.gyro_bias_rw_rad_s2_sqrt_hz**2
    r_var = (config.mag_sigma_T * NT_PER_T) ** 2
    yaw_mode = 0
    if getattr(config, "mag_model", "field") == "yaw":
        yaw_mode = 2 if config.frame == "enu" else 1
        b_h = float(np.median(np.hypot(b_ref[:, 0], b_ref[:, 1])))
        r_var = (config.mag_sigma_T * NT_PER_T / b_h) ** 2       # rad^2: per-sample heading variance
    M = len(mag_t)
    g_meas, g_use, g_ref, g_var = gravity_epochs(prob, config)
    noise = (nd2, rw2, r_var, yaw_mode, g_meas, g_use, g_ref, g_var)
    # outputs start as NaN and every kernel output is checked: an epoch the kernel did not write can never
    # pass for an estimate (issue #14)
    q_out = np.full((M, 4), np.nan)
    b_out = np.full((M, 3), np.nan)
    P_out = np.full((M, 6, 6), np.nan)
    nis_out = np.full(M, np.nan)
    n_alive = np.empty(M, dtype=np.int64)
    best_id = np.empty(M, dtype=np.int64)
    i0 = int(np.searchsorted(gyro_t, mag_t[0], side="right") - 1)
    i, t_cur = i0, int(mag_t[0])
    t_sel = None
    m = 0
    # gyro gaps: the compiled chunks stop before the first epoch after a gap, where the filter restarts
    # (so the per-sample loop never sees a gap and needs no check); seg_* = where the current bank started
    restart_at = [int(r) for r in _gap_restart_epochs(prob, mag_t)]
    n_restarts = len(restart_at)
    seg_m0, seg_i0, seg_Pb = 0, i0, None
    first_method = bank.method
    while m < M:
        if restart_at and m == restart_at[0]:
            restart_at.pop(0)
            bank = _restart_after_gap(bank, prob, meas, config, options, mag_t, m, rw2)
            i, t_cur = int(np.searchsorted(gyro_t, mag_t[m], side="right") - 1), int(mag_t[m])
            seg_m0, seg_i0, seg_Pb = m, i, bank.P[0, 3:, 3:].copy()
        H = len(bank.J)
        if H == 1:
            step = CHUNK_EPOCHS
        elif (int(mag_t[m]) - int(mag_t[seg_m0])) * 1e-9 < BANK_SLOW_AFTER_S:
            step = int(options.bank_decision_epochs)
        else:
            step = int(options.bank_decision_epochs) * BANK_SLOW_FACTOR
        m1 = min(M, m + step, restart_at[0] if restart_at else M)
        n = m1 - m
        oq, ob = np.full((n, H, 4), np.nan), np.full((n, H, 3), np.nan)
        oP, onis, oJ = np.full((n, H, 6, 6), np.nan), np.full((n, H), np.nan), np.full((n, H), np.nan)
        i, t_cur = run(gyro_t, omega, mag_t, b_meas, b_ref, m, m1, i, t_cur, bank.q, bank.b, bank.P, bank.J,
                       *noise, oq, ob, oP, onis, oJ)
        i, t_cur = int(i), int(t_cur)
        _check_written(oq, ob, oP, oJ, m, (int(mag_t[m]) - int(mag_t[0])) * 1e-9)
        best = best_hypothesis(oJ)
        rows = np.arange(n)
        q_out[m:m1] = oq[rows, best]
        b_out[m:m1] = ob[rows, best]
        P_out[m:m1] = oP[rows, best]
        if H > 1:
            P_out[m:m1] += _spread(oq, ob, oJ, best)
        nis_out[m:m1] = onis[rows, best]
        n_alive[m:m1] = H
        best_id[m:m1] = bank.ids[best]
        if H > 1:
            _bank_decide(bank, (int(mag_t[m1 - 1]) - int(mag_t[0])) * 1e-9, options)
            if len(bank.J) == 1:
                t_sel = (int(mag_t[m1 - 1]) - int(mag_t[0])) * 1e-9
                if options.replay_on_selection:
                    i, t_cur = _replay(bank, config, options, gyro_t, omega, mag_t, b_meas, b_ref, m1, run,
                                       noise, seg_i0, t_cur, m_start=seg_m0, Pb0=seg_Pb)
        m = m1
        if progress is not None:
            progress(m, M)

    _check_written(q_out[:, None], b_out[:, None], P_out[:, None], nis_out[:, None], 0, 0.0)
    R_out = frames.quat_wxyz_to_rotation(q_out)
    cov_att = np.ascontiguousarray(P_out[:, :3, :3])          # already about the reference axes
    cov_b = P_out[:, 3:, 3:]
    gi = np.clip(np.searchsorted(gyro_t, mag_t, side="right") - 1, 0, len(gyro_t) - 1)
    omega_out = omega[gi] - b_out
    t_rel_s = (mag_t - mag_t[0]) * 1e-9
    sig_max = np.sqrt(np.maximum(np.linalg.eigvalsh(cov_att)[:, -1], 0.0))
    bad = (n_alive > 1) | ~(sig_max < options.converge_sigma_rad)
    if not bad.any():
        conv = 0.0
    elif bad[-1]:
        conv = None
    else:
        conv = float(t_rel_s[np.nonzero(bad)[0][-1] + 1])
    settled = t_rel_s >= conv if conv is not None else np.zeros(M, dtype=bool)
    counts = dict(prob.counts)
    counts["gyro_gap_restarts"] = n_restarts
    warn = list(getattr(prob, "warnings", []))
    if n_restarts:
        warn.append(f"mekf: restarted {n_restarts} time(s) after a gyro gap: the attitude from a new alignment "
                    f"(as at start-up), not the held rate integrated across; the gyro bias kept, its sigma grown by "
                    f"the random walk over the gap")
    diag = {
        "counts": counts,
        "warnings": warn,
        "alignment": {"method": first_method, "n_hypotheses": int(n_alive[0])},
        "converge_time_s": conv,
        "selection_final_s": t_sel if t_sel is not None else (0.0 if n_alive[0] == 1 else None),
        "selected_hypothesis": int(best_id[-1]),
        "hypotheses_alive_final": int(n_alive[-1]),
        "bank_events": bank.events,
        "nis_mean_converged": float(np.mean(nis_out[settled])) if settled.any() else None,
        "implementation": "numba" if run is _run_compiled else "numpy",
        "not_modelled": _not_modelled(config),
        "ref_field_sweep_deg": frames.cone_angle_deg(prob.b_ref_T),
        "filter_time_s": time.perf_counter() - t_start,
    }
    return Estimate(estimator="mekf", frame=config.frame, t_ns=mag_t.astype(np.int64),
                    q_ref_body_wxyz=frames.rotation_to_quat_wxyz(R_out), gyro_bias_body_rad_s=b_out,
                    cov_att_rad2=cov_att, cov_bias_rad2_s2=np.ascontiguousarray(cov_b), omega_body_rad_s=omega_out,
                    diagnostics=diag)


# ----------------------------------------------------------------------------- comparing two estimates

def agreement(est_a: Estimate, est_b: Estimate, after_s: float = 0.0, *, max_gap_s: float = 1.0) -> dict:
    """How well two estimates of the same log agree, against their combined covariance.

    Compared at ``est_a``'s epochs (e.g. iSAM2 keyframes) from ``after_s`` seconds after the earlier of the
    two first epochs. ``est_b`` is taken at its nearest epoch not after each of them (at most
    ``max_gap_s`` before) and carried to the epoch with its own bias-corrected rate,
    ``R_b(t) = R_b(t_b) Exp(omega_b (t - t_b))`` (when ``est_b.omega_body_rad_s`` is given; over 0.1 s at
    5 deg/s that is exact to ~1e-3 deg, far below the sigmas compared).

    The attitude difference is the rotation vector ``e = Log(R_a R_b^T)`` about the reference axes, scored
    by its Mahalanobis length ``m = sqrt(e^T (P_a + P_b)^-1 e)``; "within 3 sigma" means m <= 3. The bias
    difference is scored the same way against ``Pb_a + Pb_b``.

    Returns ``n``, ``fraction_within_3sigma``, ``rms_sigma`` (sqrt of the mean m^2; 3 dof, so sqrt(3)
    if the two estimates were independent and consistent, less when they share data), ``max_sigma``,
    ``rms_deg``, ``max_deg``, and the same for the bias (``bias_*``).
    """
    from fusion.errors import FusionError
    if est_a.frame != est_b.frame:
        raise ConfigError(f"agreement: expected estimates in one reference frame, got {est_a.frame!r} and "
                          f"{est_b.frame!r}")
    t0 = min(int(est_a.t_ns[0]), int(est_b.t_ns[0]))
    sel = np.nonzero(est_a.t_ns >= t0 + int(round(after_s * 1e9)))[0]
    j = np.searchsorted(est_b.t_ns, est_a.t_ns[sel], side="right") - 1
    ok = j >= 0
    sel, j = sel[ok], j[ok]
    gap_s = (est_a.t_ns[sel] - est_b.t_ns[j]) * 1e-9
    ok = gap_s <= max_gap_s
    sel, j, gap_s = sel[ok], j[ok], gap_s[ok]
    if len(sel) == 0:
        raise FusionError(f"agreement: no common epochs after {after_s} s (estimates {est_a.estimator!r} "
                          f"{len(est_a.t_ns)} rows, {est_b.estimator!r} {len(est_b.t_ns)} rows)")
    Ra = frames.quat_wxyz_to_rotation(est_a.q_ref_body_wxyz[sel])
    Rb = frames.quat_wxyz_to_rotation(est_b.q_ref_body_wxyz[j])
    if est_b.omega_body_rad_s is not None:
        Rb = Rb * Rotation.from_rotvec(est_b.omega_body_rad_s[j] * gap_s[:, None])
    e = (Ra * Rb.inv()).as_rotvec()
    C = est_a.cov_att_rad2[sel] + est_b.cov_att_rad2[j]
    m2 = np.einsum("ni,ni->n", e, np.linalg.solve(C, e[..., None])[..., 0])
    m = np.sqrt(np.maximum(m2, 0.0))
    eb = est_a.gyro_bias_body_rad_s[sel] - est_b.gyro_bias_body_rad_s[j]
    Cb = est_a.cov_bias_rad2_s2[sel] + est_b.cov_bias_rad2_s2[j]
    mb = np.sqrt(np.maximum(np.einsum("ni,ni->n", eb, np.linalg.solve(Cb, eb[..., None])[..., 0]), 0.0))
    ang_deg = np.degrees(np.linalg.norm(e, axis=1))
    return {
        "n": int(len(sel)),
        "after_s": float(after_s),
        "fraction_within_3sigma": float(np.mean(m <= 3.0)),
        "rms_sigma": float(np.sqrt(np.mean(m2))),
        "max_sigma": float(m.max()),
        "rms_deg": float(np.sqrt(np.mean(ang_deg**2))),
        "max_deg": float(ang_deg.max()),
        "bias_fraction_within_3sigma": float(np.mean(mb <= 3.0)),
        "bias_rms_sigma": float(np.sqrt(np.mean(mb**2))),
        "bias_max_sigma": float(mb.max()),
        "max_gap_s": float(gap_s.max()),
    }
