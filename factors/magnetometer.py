"""Magnetometer field factor: the measured body field against the IGRF reference field rotated into
the body frame (GTSAM ``MagFactor1``), with an optional hard-iron offset state (a ``CustomFactor``).

Model (nT inside the factor, for conditioning; tesla at the API boundary; the field factors are
pre-whitened, see ``field_factors``)::

    b_meas_body(t) = R_ref_body(t)^T b_ref(t) + h_body + v,     v ~ N(0, sigma^2 I)

A sample at time t inside keyframe interval [t_k, t_k+1) is moved into keyframe k's body frame with the
gyro's partial rotation DeltaR = R_ref_body(t_k)^T R_ref_body(t) (``fusion.estimators.rotations.partial_rotations``):

    DeltaR b_meas_body(t) = R_ref_body(t_k)^T b_ref(t) + DeltaR h_body + DeltaR v

so it becomes a factor on the keyframe attitude alone and no sample is dropped. The partial rotation's
own uncertainty (gyro ARW over at most one keyframe interval) is added to sigma:
``sigma_eff^2 = sigma^2 + |b_ref|^2 * nd^2 * (t - t_k)``.

Jacobian (right perturbation R Exp(delta)): d(R^T b_ref)/d delta = skew(R^T b_ref); d/dh = DeltaR.
``MagFactor1(key, measured, scale, direction, bias, model)`` computes ``scale * nRb^T direction + bias``
on ``nRb`` = R_ref_body (its docstring says bRn; the code uses nRb: GTSAM_NOTES).
"""
from __future__ import annotations

from functools import partial

import gtsam
import numpy as np

from fusion.frames import skew

NT_PER_T = 1e9


def predict_body_T(R_ref_body: gtsam.Rot3, b_ref_T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted body-frame field and its Jacobian with respect to a right perturbation of R."""
    b_pred = R_ref_body.unrotate(np.asarray(b_ref_T, dtype=float))
    return b_pred, skew(b_pred)


def noise_model(sigma_T: float, huber_k: float = 0.0):
    """Isotropic noise in nT; with ``huber_k`` > 0 a Huber M-estimator (quadratic inside k sigma, linear
    outside) so that a magnetic disturbance that slips through the magnitude gate is down-weighted."""
    base = gtsam.noiseModel.Isotropic.Sigma(3, sigma_T * NT_PER_T)
    if huber_k > 0.0:
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k), base)
    return base


_UNIT_MODELS: dict = {}


def _unit_model(huber_k: float):
    """The one unit-sigma model (Huber with ``huber_k`` > 0) every pre-whitened field factor shares."""
    m = _UNIT_MODELS.get(huber_k)
    if m is None:
        m = _UNIT_MODELS[huber_k] = noise_model(1.0 / NT_PER_T, huber_k)
    return m


def field_factors(key_R: int, b_meas_kf_body_T: np.ndarray, b_ref_T: np.ndarray, sigma_T,
                  huber_k: float = 0.0) -> list:
    """Built-in (fast, no Python callback) field factors on keyframe attitude ``key_R``, one per row.

    ``b_meas_kf_body_T`` (n, 3) are the samples already moved into the keyframe's body frame, ``b_ref_T``
    (n, 3) their reference field, ``sigma_T`` (n,) or a scalar their noise; ``huber_k`` > 0 makes the
    noise robust (see ``noise_model``). Each factor is pre-whitened: measurement and field scale divided
    by its sigma and one shared unit-sigma model, so its whitened error (what the solvers use, Huber's
    weight included) is that of ``MagFactor1(measured, scale, direction, 0, Isotropic(sigma))`` to
    rounding, without a noise model built per sample; its unwhitened error is in sigmas, not nT.
    """
    b_ref_nT = np.asarray(b_ref_T, dtype=float).reshape(-1, 3) * NT_PER_T
    scale_nT = np.sqrt(np.einsum("ni,ni->n", b_ref_nT, b_ref_nT))
    sig_nT = np.broadcast_to(np.asarray(sigma_T, dtype=float) * NT_PER_T, scale_nT.shape)
    if not (np.all(scale_nT > 0.0) and np.all(sig_nT > 0.0)):
        raise ValueError(f"field factor: expected |b_ref| > 0 and sigma > 0, got {scale_nT.min()} nT, "
                         f"{sig_nT.min() / NT_PER_T} T")
    meas_w = (np.asarray(b_meas_kf_body_T, dtype=float).reshape(-1, 3) * (NT_PER_T / sig_nT)[:, None]).tolist()
    scale_w = (scale_nT / sig_nT).tolist()
    model, zero = _unit_model(float(huber_k)), np.zeros(3)
    if len(b_ref_nT) > 1 and np.all(b_ref_nT == b_ref_nT[0]):     # a fixed site: one direction for all
        u = gtsam.Unit3(b_ref_nT[0] / scale_nT[0])
        return [gtsam.MagFactor1(key_R, m, s, u, zero, model) for m, s in zip(meas_w, scale_w)]
    dirs = (b_ref_nT / scale_nT[:, None]).tolist()
    return [gtsam.MagFactor1(key_R, m, s, gtsam.Unit3(np.array(d)), zero, model)
            for m, s, d in zip(meas_w, scale_w, dirs)]


def field_factor(key_R: int, b_meas_kf_body_T: np.ndarray, b_ref_T: np.ndarray,
                 sigma_T: float, huber_k: float = 0.0) -> gtsam.MagFactor1:
    """One sample's field factor (``field_factors`` for a single row)."""
    return field_factors(key_R, b_meas_kf_body_T, b_ref_T, sigma_T, huber_k)[0]


def _hard_iron_error(b_meas_kf_nT, b_ref_nT, dR, this, values, jacobians):
    # Written as a CustomFactor because MagFactor2/3 (field bias states) are not wrapped in the
    # Python wheel (GTSAM_NOTES); the cost is ~5 us per linearisation, so use only when asked.
    R = values.atRot3(this.keys()[0])
    h = values.atVector(this.keys()[1])
    b_pred, H_R = predict_body_T(R, b_ref_nT)
    if jacobians is not None:
        jacobians[0] = H_R
        jacobians[1] = dR
    return b_pred + dR @ h - b_meas_kf_nT


def hard_iron_field_factor(key_R: int, key_h: int, b_meas_kf_body_T, b_ref_T, delta_R: np.ndarray,
                           sigma_T: float) -> gtsam.CustomFactor:
    """Field factor with a hard-iron offset state ``key_h`` (3-vector, in nT inside the graph)."""
    noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma_T * NT_PER_T)
    return gtsam.CustomFactor(noise, [key_R, key_h],
                              partial(_hard_iron_error, np.asarray(b_meas_kf_body_T, float) * NT_PER_T,
                                      np.asarray(b_ref_T, float) * NT_PER_T, np.asarray(delta_R, float)))


def effective_sigma_T(sigma_T: float, b_ref_T: np.ndarray, gyro_nd_rad_s_sqrt_hz: float,
                      dt_from_keyframe_s: np.ndarray) -> np.ndarray:
    """Magnetometer sigma inflated by the partial rotation's ARW (see module docstring)."""
    b = np.linalg.norm(np.atleast_2d(b_ref_T), axis=-1)
    return np.sqrt(sigma_T**2 + (b * gyro_nd_rad_s_sqrt_hz) ** 2 * np.asarray(dt_from_keyframe_s))
