"""The gyro bias before the attitude is known: the angle between the field at two times is the same in
every frame (attitude-independent bias estimation).

Why: the alignment carries the body-frame field samples of its window to the first keyframe with the
gyro. With the bias taken as zero, a turn-on bias of a few tenths of a deg/s smears a 100 s orbit window
by tens of degrees; a tumbling unfiltered MEMS gyro in orbit (0.27 deg/s on its spin axis) was aligned
157 deg wrong that way, and every estimator converged from there to a solution 173 deg off. Nothing in
gtsam or the peers estimates this (VQF's bias estimation needs the attitude; its rest bias needs rest),
so it is written here, in numpy (no gtsam: the MEKF's alignment uses it too).

For magnetometer samples i < j, with Q(t) the gyro-integrated rotation (body at t -> body at the first
sample) for a bias b, u = Q(t) b_body is the field in one body frame, and

    e_ij(b) = u_i . u_j - b_ref_i . b_ref_j = 0

for the true bias whatever the attitude (R(t_j) = R(t_0) Q(t_j) for every t). Gauss-Newton on b over pairs
at lags of 1, 3, 10 and 30 s (short lags first: there the cost is convex for a bias of a few deg/s; the
long ones give the precision), Huber-weighted, with the turn-on prior N(0, sigma_prior^2) so that a motion
that does not excite the bias leaves it at zero. d e_ij / d b = (u_i x u_j) . (S_j - S_i), S(t) = int Q dt.
"""
from __future__ import annotations

import numpy as np

from fusion.estimators.rotations import partial_rotations

LAGS_S = (1.0, 3.0, 10.0, 30.0)
ITERATIONS_PER_LAG = 3
HUBER_K = 3.0                  # residuals beyond 3 robust sigmas are down-weighted (disturbances, gaps)


def attitude_free_bias(gyro_t_ns: np.ndarray, omega_body_rad_s: np.ndarray, end_t_ns: int, mag_t_ns: np.ndarray,
                       b_body_T: np.ndarray, b_ref_T: np.ndarray, prior_sigma_rad_s: float,
                       mag_sigma_T: float) -> tuple[np.ndarray, np.ndarray]:
    """Bias (rad/s, body) and its covariance from the window's gyro and magnetometer samples.

    ``mag_t_ns`` must lie inside [gyro_t_ns[0], end_t_ns]. Returns (0, prior) when fewer than two
    magnetometer samples or no lag fits the window.
    """
    bias = np.zeros(3)
    prior_info = np.eye(3) / prior_sigma_rad_s**2
    cov = np.linalg.inv(prior_info)
    m = len(mag_t_ns)
    if m < 2:
        return bias, cov
    t_s = (mag_t_ns - mag_t_ns[0]) * 1e-9
    dt = np.diff(t_s)
    period_s = float(np.median(dt))
    if not period_s > 0:
        return bias, cov
    b_mag = float(np.median(np.linalg.norm(b_body_T, axis=1)))
    sigma_e = np.sqrt(2.0) * b_mag * mag_sigma_T        # one dot product's noise (two samples' noise)
    ref_dot: dict = {}     # lag -> b_ref_i . b_ref_j (the frame-invariant target; no bias in it)
    for lag_s in LAGS_S:
        lag = int(round(lag_s / period_s))
        if lag < 1 or lag >= m:
            break
        for _ in range(ITERATIONS_PER_LAG):
            Q = partial_rotations(omega_body_rad_s, gyro_t_ns, end_t_ns, mag_t_ns, bias)
            u = np.einsum("nij,nj->ni", Q, b_body_T)
            S = np.concatenate([np.zeros((1, 3, 3)), np.cumsum(0.5 * (Q[1:] + Q[:-1]) * dt[:, None, None], axis=0)])
            rows, res = [], []
            for L in sorted({max(1, int(round(l / period_s))) for l in LAGS_S if l <= lag_s}):
                i = np.arange(m - L)
                j = i + L
                if L not in ref_dot:
                    ref_dot[L] = np.einsum("ij,ij->i", b_ref_T[i], b_ref_T[j])
                res.append(np.einsum("ij,ij->i", u[i], u[j]) - ref_dot[L])
                rows.append(np.einsum("ij,ijk->ik", np.cross(u[i], u[j]), S[j] - S[i]))
            J = np.concatenate(rows) / sigma_e
            e = np.concatenate(res) / sigma_e
            scale = max(1.0, 1.4826 * float(np.median(np.abs(e))))   # model error beyond the noise
            w = 1.0 / np.maximum(1.0, np.abs(e) / (HUBER_K * scale)) / scale**2
            A = (J * w[:, None]).T @ J + prior_info
            g = (J * w[:, None]).T @ e + prior_info @ bias
            step = np.linalg.solve(A, g)
            bias = bias - step
            cov = np.linalg.inv(A)
            if np.linalg.norm(step) < 1e-3 * np.sqrt(np.trace(cov)):
                break
    return bias, cov


WINDOW_S = 1800.0        # the attitude-free bias over at most the log's first half hour (a third of an orbit)


def first_window(prob, window_s: float = WINDOW_S) -> tuple[np.ndarray, np.ndarray]:
    """(gyro, magnetometer) sample indices of the attitude-free bias's window: the first ``window_s`` of the
    problem, up to its first gyro gap (the second start's ``WINDOW_S``; ``free_bias_start``'s
    ``START_WINDOW_S``)."""
    t0 = int(prob.kf_t_ns[0])
    gaps = sorted(getattr(prob, "gap_intervals", ()) or ())
    t_stop = int(prob.kf_t_ns[gaps[0]]) if gaps else int(prob.kf_t_ns[-1])
    t_end = min(t0 + int(window_s * 1e9), t_stop)
    ig = np.nonzero(prob.gyro_t_ns <= t_end)[0]
    im = np.nonzero((prob.mag_t_ns >= t0) & (prob.mag_t_ns <= t_end))[0]
    return ig, im


FREE_START_SIGMAS = 10.0    # the attitude-free bias's sigma widened this much is the start's bias prior
# the start's window: 10 min (a ninth of an orbit) resolves a wide prior's bias to ~80 deg/h (orbit, 100 Hz
# MEMS), far inside a 0.5-3 deg/s prior, at a third of the half hour's cost (and of its look-ahead); a named
# MEMS's 0.1 deg/s prior stays (10 sigma of 80 deg/h is wider)
START_WINDOW_S = 600.0


def window_bias(prob, config, window_s: float = WINDOW_S):
    """(bias, covariance, window s) of ``attitude_free_bias`` over ``first_window``, or None when the window
    holds fewer than three gyro or magnetometer samples (the second start's and ``free_bias_start``'s)."""
    ig, im = first_window(prob, window_s)
    if len(ig) < 3 or len(im) < 3:
        return None
    b, cov = attitude_free_bias(prob.gyro_t_ns[ig], prob.omega[ig], int(prob.gyro_t_ns[ig[-1]]), prob.mag_t_ns[im],
                                prob.b_body_T[im], prob.b_ref_T[im], config.gyro_bias_prior_sigma_rad_s,
                                config.mag_sigma_T)
    return b, cov, (int(prob.gyro_t_ns[ig[-1]]) - int(prob.kf_t_ns[0])) * 1e-9


def free_bias_start(prob, config):
    """(b0, Pb0, note): the bias prior of the MEKF's start without gravity (its bank).

    A turn-on prior as wide as an unknown gyro's (3 deg/s) lets the bank settle where a rotation about the
    field is traded for a wrong bias (measured on simulated orbits: ~165 deg off). When that prior is wider
    than ``FREE_START_SIGMAS`` sigma of the attitude-free bias of the first window (``window_bias``; no
    attitude in it), the start takes that bias with its covariance widened to ``FREE_START_SIGMAS`` sigma.
    The window (``START_WINDOW_S``) reaches 10 min past the start, so the first filtered estimates are not
    causal (``note`` says so). A second start's bias (``config.align_bias_rad_s``, the graph's estimate of the same window) is
    the mean whenever it is set, with the turn-on prior when that is the narrower. Else (None, None, note):
    zero and the turn-on prior.

    Not used for the graph's B(0): tried (2026-12-18) with the alignment's own window (causal, so that a live
    stream equals the log), it fixed fixed-lag on an unfiltered MEMS orbit (131 -> 0.08 deg) but its short
    window's bias put a 300 s mpu6050 orbit 95 deg off (tests/test_second_start.py); with the 30 min window a
    live stream could not equal the log (the 30 s fixed-lag window of an unnamed gyro, fusion.estimators.setup,
    fixed that case instead)."""
    given = None if config.align_bias_rad_s is None else np.asarray(config.align_bias_rad_s, dtype=float)
    wb = window_bias(prob, config, START_WINDOW_S)
    if wb is None:
        return given, None, {"method": ("the second start's bias, the turn-on prior" if given is not None else
                                        "the turn-on prior (too short for an attitude-free bias)")}
    b, cov, window_s = wb
    if given is not None:
        b = given
    sig_max = float(np.sqrt(max(np.linalg.eigvalsh(cov)[-1], 0.0)))
    note = {("second_start_bias_deg_h" if given is not None else "attitude_free_bias_deg_h"):
            [float(x) for x in np.degrees(b) * 3600.0],
            "attitude_free_sigma_max_deg_h": float(np.degrees(sig_max)) * 3600.0, "window_s": window_s,
            "t0_ns": int(prob.kf_t_ns[0])}
    what = "the second start's bias" if given is not None else f"the attitude-free bias of the first {window_s:.0f} s"
    if not FREE_START_SIGMAS * sig_max < config.gyro_bias_prior_sigma_rad_s:
        note["method"] = (f"{what}, the turn-on prior (narrower than {FREE_START_SIGMAS:g} sigma)" if given is not None
                          else "the turn-on prior (no wider than the attitude-free bias's sigma)")
        return given, None, note
    note["method"] = f"{what}, {FREE_START_SIGMAS:g} sigma as the prior (those first estimates are not causal)"
    return b, FREE_START_SIGMAS ** 2 * cov, note
