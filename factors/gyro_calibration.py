"""Gyro calibration states (scale factor, misalignment) on top of the preintegrated rotation.

Model (rad/s, body frame b; ``C`` a 10-vector calibration key, ``b`` the gyro bias key)::

    omega_c = (I + M) omega_meas - b                       the calibrated rate (the gyro measures M too)
    M = [[s_x,  m_xy, m_xz],                               C = [s_x, s_y, s_z,                (scale corrections)
         [m_yx, s_y,  m_yz],                                    m_xy, m_xz, m_yx, m_yz, m_zx, m_zy,   (cross-axis)
         [m_zx, m_zy, s_z ]]                                    dt]                        (time offset, s)

A gyro that reads 0.8 % high has ``s = -0.008`` (the correction). The six off-diagonal terms hold both the
non-orthogonality of the triad and a small rotation of the gyro axes against the body (magnetometer) axes.
``dt`` (gyro stamps lag the magnetometer's by dt) does not enter this factor: see factors/mag_time_offset.py.

Preintegration over one keyframe interval about the linearisation point (b_hat, M_hat), samples held
(zero-order hold) for dt_k, theta_k = omega_c_hat_k dt_k::

    DeltaR = prod_k Exp(theta_k)
    D_b <- Exp(theta_k)^T D_b - Jr(theta_k) dt_k            GTSAM's delRdelBiasOmega recursion
    D_m <- Exp(theta_k)^T D_m + Jr(theta_k) dt_k W(omega_meas_k)   same recursion, weighted by the rate:
                                                            dM omega_meas = W(omega_meas) dm (3x9)
    Sigma <- Exp(theta_k)^T Sigma Exp(theta_k) + Q dt_k     as PreintegratedAhrsMeasurements (Q = nd^2 I)

and to first order ``DeltaR(b, C) = DeltaR Exp(phi)``, ``phi = D_b (b - b_hat) + D_m (m - m_hat)``.
Residual (GTSAM 4.3.0 AHRSFactor's convention, checked in tests/test_gyro_calibration.py)::

    e = R_j.localCoordinates(R_i DeltaR(b, C)) = Log(E),   E = R_j^T R_i DeltaR(b, C)

Jacobians (right perturbations R Exp(xi); Jr, Jr^-1 = GTSAM's Rot3.ExpmapDerivative / LogmapDerivative)::

    de/dR_i = Jr^-1(e) DeltaR(b, C)^T      de/dR_j = -Jr^-1(e) E^T
    de/db   = Jr^-1(e) Jr(phi) D_b         de/dC   = [Jr^-1(e) Jr(phi) D_m, 0]

A CustomFactor because no factor in the GTSAM 4.3 wheel takes gyro scale or misalignment (GTSAM_NOTES);
it costs one Python callback per keyframe interval at each linearisation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import gtsam
import numpy as np

from factors.gyro import propagate_cov
from fusion.estimators.rotations import exp_jr, mul3
from fusion.estimators.jit import maybe_njit

CALIB_DIM = 10
CALIB_NAMES = ("scale_x", "scale_y", "scale_z", "misalign_xy", "misalign_xz", "misalign_yx", "misalign_yz",
               "misalign_zx", "misalign_zy", "time_offset_s")
I_SCALE, I_MISALIGN, I_TIME_OFFSET = slice(0, 3), slice(3, 9), 9
# (row, column) of M for C[0..8]
_M_ENTRIES = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))


def C(k: int = 0) -> int:
    """The calibration key (10-vector, see the module docstring); one per log, or one per segment."""
    return gtsam.symbol("c", k)


def correction_matrix(calib: np.ndarray) -> np.ndarray:
    """I + M from a calibration vector C (10,)."""
    calib = calib_vector(calib)
    A = np.eye(3)
    for i, (r, c) in enumerate(_M_ENTRIES):
        A[r, c] += calib[i]
    return A


def calibrated_rate(omega_meas_rad_s: np.ndarray, bias_rad_s: np.ndarray, calib: np.ndarray) -> np.ndarray:
    """omega_c = (I + M) omega_meas - b, row by row for (n, 3)."""
    return np.asarray(omega_meas_rad_s, float) @ correction_matrix(calib).T - np.asarray(bias_rad_s, float)


def calib_vector(calib) -> np.ndarray:
    """C as a float (10,) array (None: the nominal sensor, zeros); any other shape is an error."""
    c = np.zeros(CALIB_DIM) if calib is None else np.asarray(calib, dtype=float).reshape(-1)
    if c.shape != (CALIB_DIM,):
        raise ValueError(f"calibration vector: expected {CALIB_DIM} values {CALIB_NAMES}, got shape {c.shape}")
    return c


# ----------------------------------------------------------------------------- accumulation

@maybe_njit
def rate_map(w, G):
    """G (3, 12) = d omega_c / d[b, m]  = [-I | W(w)], W(w) dm = dM w in the order of _M_ENTRIES."""
    G[:, :] = 0.0
    G[0, 0] = G[1, 1] = G[2, 2] = -1.0
    G[0, 3], G[1, 4], G[2, 5] = w[0], w[1], w[2]
    G[0, 6], G[0, 7], G[1, 8], G[1, 9], G[2, 10], G[2, 11] = w[1], w[2], w[0], w[2], w[0], w[1]


@maybe_njit
def _accumulate(omega, dt, bias_hat, A_hat, q_psd):
    """DeltaR, D_b (3x3), D_m (3x9) and Sigma over one interval (the module docstring's recursions).

    Written with explicit 3x3 loops: numba's ``@`` calls BLAS per product, 20x slower at this size."""
    dR = np.eye(3)
    D = np.zeros((3, 12))                   # [D_b | D_m], one recursion: D <- inc^T D + Jr dt [-I | W]
    cov = np.zeros((3, 3))
    G = np.zeros((3, 12))
    T = np.zeros((3, 12))
    T3 = np.zeros((3, 3))
    theta = np.zeros(3)
    inc = np.zeros((3, 3))
    Jr = np.zeros((3, 3))
    for k in range(omega.shape[0]):
        w = omega[k]
        h = dt[k]
        for r in range(3):
            theta[r] = (A_hat[r, 0] * w[0] + A_hat[r, 1] * w[1] + A_hat[r, 2] * w[2] - bias_hat[r]) * h
        exp_jr(theta, inc, Jr)
        rate_map(w, G)
        for r in range(3):
            for c in range(12):
                T[r, c] = (inc[0, r] * D[0, c] + inc[1, r] * D[1, c] + inc[2, r] * D[2, c]
                           + h * (Jr[r, 0] * G[0, c] + Jr[r, 1] * G[1, c] + Jr[r, 2] * G[2, c]))
        D[:, :] = T
        propagate_cov(inc, cov, q_psd, h, T3)
        mul3(dR, inc, T3)                    # dR = dR inc
        dR[:, :] = T3
    return dR, D[:, :3].copy(), D[:, 3:].copy(), cov


@dataclass(frozen=True)
class CalibratedPreintegration:
    """One keyframe interval's preintegrated rotation and its first-order Jacobians (plain numpy)."""

    delta_R: np.ndarray         # (3, 3) DeltaR at the linearisation point
    d_bias: np.ndarray          # (3, 3) dphi/db (GTSAM's delRdelBiasOmega)
    d_misc: np.ndarray          # (3, 9) dphi/dC[0:9] (scale and cross-axis terms)
    cov_rad2: np.ndarray        # (3, 3) preintegrated covariance (GTSAM's preintMeasCov)
    bias_hat_rad_s: np.ndarray  # (3,) linearisation point of the bias
    calib_hat: np.ndarray       # (10,) linearisation point of C
    dt_total_s: float


def preintegrate(omega_meas_body_rad_s: np.ndarray, dt_s: np.ndarray, bias_hat_rad_s: np.ndarray,
                 noise_density_rad_s_sqrt_hz: float, calib_hat=None) -> CalibratedPreintegration:
    """Preintegrate gyro samples (n, 3), each held for dt_s (n,), about (bias_hat, calib_hat)."""
    w = np.ascontiguousarray(omega_meas_body_rad_s, dtype=float)
    dt = np.ascontiguousarray(dt_s, dtype=float).reshape(-1)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) != len(dt) or len(w) == 0:
        raise ValueError(f"gyro calibration preintegration: expected omega (n, 3) and dt (n,) with n >= 1, "
                         f"got {w.shape} and {dt.shape}")
    if not np.all(np.isfinite(w)) or not np.all(dt > 0.0):
        raise ValueError("gyro calibration preintegration: expected finite rates and every dt > 0 s")
    if not noise_density_rad_s_sqrt_hz > 0.0:
        raise ValueError(f"gyro noise density must be > 0 rad/s/sqrt(Hz), got {noise_density_rad_s_sqrt_hz!r}")
    b = np.asarray(bias_hat_rad_s, dtype=float).reshape(3)
    c = calib_vector(calib_hat)
    q = noise_density_rad_s_sqrt_hz**2 * np.eye(3)
    dR, D_b, D_m, cov = _accumulate(w, dt, b, correction_matrix(c), q)
    return CalibratedPreintegration(dR, D_b, D_m, 0.5 * (cov + cov.T), b.copy(), c, float(dt.sum()))


def corrected_delta_R(pim: CalibratedPreintegration, bias_rad_s, calib):
    """DeltaR(b, C) = DeltaR Exp(phi) to first order, and phi (3,)."""
    phi = pim.d_bias @ (np.asarray(bias_rad_s, float) - pim.bias_hat_rad_s) \
        + pim.d_misc @ (np.asarray(calib, float)[:9] - pim.calib_hat[:9])
    return pim.delta_R @ gtsam.Rot3.Expmap(phi).matrix(), phi


# ----------------------------------------------------------------------------- the factor

def _error(pim: CalibratedPreintegration, this, values, jacobians):
    k_ri, k_rj, k_b, k_c = this.keys()
    Ri = values.atRot3(k_ri).matrix()
    Rj = values.atRot3(k_rj).matrix()
    dRc, phi = corrected_delta_R(pim, values.atVector(k_b), values.atVector(k_c))
    E = Rj.T @ Ri @ dRc
    e = gtsam.Rot3.Logmap(gtsam.Rot3(E))
    if jacobians is not None:
        Jinv = gtsam.Rot3.LogmapDerivative(e)
        JJ = Jinv @ gtsam.Rot3.ExpmapDerivative(phi)
        jacobians[0] = Jinv @ dRc.T
        jacobians[1] = -Jinv @ E.T
        jacobians[2] = JJ @ pim.d_bias
        jacobians[3] = np.hstack([JJ @ pim.d_misc, np.zeros((3, 1))])
    return e


def calibration_factor(pim: CalibratedPreintegration, key_R_i: int, key_R_j: int, key_B_i: int,
                       key_C: int) -> gtsam.CustomFactor:
    """The interval's rotation factor on (R_i, R_j, B_i, C); replaces its AHRSFactor (do not add both)."""
    noise = gtsam.noiseModel.Gaussian.Covariance(pim.cov_rad2)
    return gtsam.CustomFactor(noise, [key_R_i, key_R_j, key_B_i, key_C], partial(_error, pim))


# ----------------------------------------------------------------------------- prior and observability

SCALE_PRIOR_SIGMA = 0.02                        # 2 %: MEMS datasheets give 1-3 % scale error
MISALIGN_PRIOR_SIGMA_RAD = math.radians(1.0)    # 1 deg cross-axis / mounting
TIME_OFFSET_PRIOR_SIGMA_S = 0.05                # 50 ms: covers a DLPF delay and USB / serial latency


def prior_sigmas(scale: float = SCALE_PRIOR_SIGMA, misalign_rad: float = MISALIGN_PRIOR_SIGMA_RAD,
                 time_offset_s: float = TIME_OFFSET_PRIOR_SIGMA_S) -> np.ndarray:
    """The prior sigmas of C (10,), in C's order."""
    for name, v in (("scale", scale), ("misalign_rad", misalign_rad), ("time_offset_s", time_offset_s)):
        if not v > 0.0:
            raise ValueError(f"calibration prior: expected {name} sigma > 0, got {v!r}")
    return np.array([scale] * 3 + [misalign_rad] * 6 + [time_offset_s])


def calibration_prior_factor(key_C: int, sigmas: np.ndarray | None = None, mean=None) -> gtsam.PriorFactorVector:
    """Prior N(mean, diag(sigmas^2)) on C; mean 0 (nominal sensor) unless a profile gives one."""
    s = prior_sigmas() if sigmas is None else calib_vector(sigmas)
    if not np.all(s > 0.0):
        raise ValueError(f"calibration prior: expected every sigma > 0, got {s}")
    return gtsam.PriorFactorVector(key_C, calib_vector(mean), gtsam.noiseModel.Diagonal.Sigmas(s))


OBSERVABLE_SHRINK = 0.5     # observable only if the data shrank the sigma below half its prior


@dataclass(frozen=True)
class CalibrationComponent:
    name: str
    value: float
    sigma: float
    prior_sigma: float
    observable: bool

    @property
    def shrink(self) -> float:
        return self.sigma / self.prior_sigma


def observability(calib: np.ndarray, cov: np.ndarray, sigmas_prior: np.ndarray,
                  shrink: float = OBSERVABLE_SHRINK) -> list[CalibrationComponent]:
    """Each component of C with its marginal sigma, flagged observable only if sigma < shrink * prior sigma.

    Judge by the marginal covariance, not the estimate: along an unexcited direction the estimate stays
    at its prior mean and the sigma at its prior (GTSAM_NOTES, "Observability, measured").
    """
    c, p = calib_vector(calib), calib_vector(sigmas_prior)
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (CALIB_DIM, CALIB_DIM):
        raise ValueError(f"calibration observability: expected a {CALIB_DIM}x{CALIB_DIM} covariance, got {cov.shape}")
    if not 0.0 < shrink < 1.0:
        raise ValueError(f"calibration observability: expected 0 < shrink < 1, got {shrink!r}")
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return [CalibrationComponent(n, float(c[i]), float(sig[i]), float(p[i]), bool(sig[i] < shrink * p[i]))
            for i, n in enumerate(CALIB_NAMES)]
