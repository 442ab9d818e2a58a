"""The MEKF's start without truth: the hypothesis bank about the field (or one TRIAD start with gravity),
its pruning and merging by likelihood, the restart after a gyro gap and the relinearised replay once
one hypothesis is left (the model: ``fusion.estimators.mekf``'s module docstring, "Start without truth").
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from fusion import frames
from fusion.attitude import align_single_vector
from fusion.estimators.base import EstimatorConfig
from fusion.estimators.alignment import align
from fusion.estimators.mekf_config import MEKFConfig
from fusion.estimators.mekf_kernels import integrate_attitude
from fusion.estimators.mekf_numpy import quat_mult
from fusion.types import Measurements

# Hypotheses whose accumulated negative log-likelihoods differ by less than this are tied (a likelihood
# ratio of 1 + 1e-6: no evidence either way); the tie goes to the lowest hypothesis number (0 = the
# alignment itself). At the first epochs the bank's starts are rotations about the reference field, which
# one field sample cannot tell apart: their J differ only by rounding (~1e-14), and a plain argmin then
# picked whichever start the machine's rounding favoured (numba against numpy, one CPU against another;
# issue #14). Rounding in J stays below ~1e-10 over any bank phase, far under the tie width.
TIE_DELTA_NLL = 1e-6


@dataclass
class Bank:
    q: np.ndarray        # (H, 4) wxyz
    b: np.ndarray        # (H, 3)
    P: np.ndarray        # (H, 6, 6) attitude about reference axes, bias about body axes
    J: np.ndarray        # (H,)
    ids: np.ndarray      # (H,) original hypothesis numbers
    method: str
    events: list


def initial_bank(prob, meas: Measurements, config: EstimatorConfig, options: MEKFConfig, m_start: int = 0,
                  start_kf: int = 0, b0=None, Pb=None) -> Bank:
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
            return Bank(q, b0[None].copy(), P, np.zeros(1), np.zeros(1, dtype=int), al.method, [])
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
    return Bank(np.array(qs), np.tile(b0, (n, 1)), np.array(Ps), np.zeros(n), np.arange(n), method, [])


def gap_restart_epochs(prob, mag_t: np.ndarray) -> np.ndarray:
    """Magnetometer epochs at which the filter restarts: the first epoch after each gyro gap
    (``prob.gap_gyro_idx``, ``graph.gyro_gap_threshold_s``) that the filter would otherwise cross, i.e.
    after its first epoch and before the end. Samples inside a gap were dropped by build_problem."""
    gaps = np.asarray(getattr(prob, "gap_gyro_idx", ()), dtype=np.int64)
    if len(gaps) == 0:
        return np.zeros(0, dtype=np.int64)
    t_after = np.asarray(prob.gyro_t_ns)[gaps + 1]
    m = np.searchsorted(mag_t, t_after, side="left")
    return np.unique(m[(t_after > mag_t[0]) & (m > 0) & (m < len(mag_t))])


def restart_after_gap(bank: Bank, prob, meas, config: EstimatorConfig, options: MEKFConfig, mag_t, m: int,
                       rw2: float) -> Bank:
    """A gyro gap ends before epoch m: nothing measured the rotation across it, so the attitude is not
    propagated with the held rate; a new start-up alignment at epoch m replaces it (the bank about the
    field, or TRIAD with gravity). The best hypothesis's gyro bias is kept, its covariance grown by the
    random walk over the time since the last update (rw2 * dt, the gap and the bit either side); the
    attitude-bias cross-covariance restarts at zero (the new attitude comes from new measurements)."""
    best = best_hypothesis(bank.J)
    dt_s = (int(mag_t[m]) - int(mag_t[m - 1])) * 1e-9
    Pb = bank.P[best, 3:, 3:] + rw2 * dt_s * np.eye(3)
    # the keyframe at or before epoch m: the one on the first gyro sample after the gap (build_problem puts
    # keyframes on both sides of a gap), where alignment.align's TRIAD reads the accelerometer
    start_kf = max(int(np.searchsorted(prob.kf_t_ns, mag_t[m], side="right")) - 1, 0)
    new = initial_bank(prob, meas, config, options, m_start=m, start_kf=start_kf, b0=bank.b[best],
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


def hypothesis_spread(out_q, out_b, out_J, best):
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


def decide_bank(bank: Bank, t_s: float, options: MEKFConfig) -> None:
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


def replay(bank: Bank, config: EstimatorConfig, options: MEKFConfig, gyro_t, omega, mag_t, b_meas, b_ref,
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
    integrate_attitude(gyro_t, omega, i0, int(mag_t[m_start]), t_cur, dq, b_sel)
    dq_inv = dq * np.array([1.0, -1.0, -1.0, -1.0])
    q0 = quat_mult(q_back, dq_inv)
    q0 /= np.linalg.norm(q0)
    P0 = np.zeros((1, 6, 6))
    P0[0, :3, :3] = np.eye(3) * options.replay_sigma_rad**2
    P0[0, 3:, 3:] = np.eye(3) * config.gyro_bias_prior_sigma_rad_s**2 if Pb0 is None else Pb0
    bank.q, bank.b, bank.P, bank.J = q0[None].copy(), b_sel[None].copy(), P0, np.zeros(1)
    n = m_end - m_start
    scratch = (np.empty((n, 1, 4)), np.empty((n, 1, 3)), np.empty((n, 1, 6, 6)), np.empty((n, 1)),
               np.empty((n, 1)), np.empty((n, 1)))
    i_r, t_r = run(gyro_t, omega, mag_t, b_meas, b_ref, m_start, m_end, i0, int(mag_t[m_start]), bank.q, bank.b,
                   bank.P, bank.J, *noise, np.full(1, -1, dtype=np.int64), *scratch)
    bank.events.append({"t_s": (int(mag_t[m_end - 1]) - int(mag_t[0])) * 1e-9, "hypothesis": int(bank.ids[0]),
                        "action": "replayed", "epochs": int(n)})
    return int(i_r), int(t_r)
