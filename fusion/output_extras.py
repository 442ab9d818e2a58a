"""The diagnostic rows written beside an estimate (``fusion.types.FusedExtras``): the magnetometer residual,
the true attitude and the attitude error, for ``fusion run``'s output and for the live stream and its
recording alike (the same topics and fields: ``logs.writer.write_fused`` / ``fused_messages``), so one
Foxglove layout (``fusion.foxglove_layout``) opens all three.

Magnetometer residual at magnetometer epoch m (body axes, tesla):

    r_m = b_meas_m - (R_ref_body(t_m)^T b_ref_m + h)

with b_ref_m the reference field the estimator used (``fusion.estimators.problem.build_problem``: IGRF in
the run's frame, or the configured local field and declination; the samples the estimator dropped, NaN
or gated by the magnitude gate, are left out), R_ref_body(t_m) the estimate slerped to the stamp (from the
attitude at every gyro sample when given, else from the estimator's epochs) and h the estimated
hard-iron offset when the run estimated one. Normalised by the magnetometer sigma of the configuration:
|r| / sigma is about sqrt(3) when the field model and the sigma hold.

Attitude error (logs with truth): Log(R_est R_true^T) about the reference axes at the estimator's epochs
(``fusion.metrics.attitude_error_ref_rad``), its norm the geodesic angle.

The live stream computes the same quantities from each update (``update_extras``): the residual of the
update's latest magnetometer epoch against the gyro-propagated prediction of the filter (the live
estimator's own), and the error against the truth interpolated at the keyframe.
"""
from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.spatial.transform import Rotation

from fusion import frames
from fusion.metrics import attitude_error_ref_rad, slerp_wxyz_at
from fusion.types import Estimate, FusedExtras, Measurements


def mag_residuals_T(att: Estimate, meas: Measurements, config, hard_iron_T=None) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns (M,), r_body_T (M, 3)) at the magnetometer epochs the estimator used that lie inside the
    attitude's span (module docstring)."""
    from fusion.estimators.problem import build_problem
    # the samples the estimator used, by the estimator's own selection (one code path); the reference
    # field along them comes from fusion.field's grid / site cache (the estimator asked for it first), so
    # this costs ~0.1 s per simulated hour, not a second IGRF evaluation. The rest-interval search adds
    # nothing to the field and the samples used: skipped
    prob = build_problem(meas, config.replace(rest_detection=False) if getattr(config, "rest_detection", False)
                         else config)
    t = prob.mag_t_ns
    inside = (t >= att.t_ns[0]) & (t <= att.t_ns[-1])
    t, b_meas, b_ref = t[inside], prob.b_body_T[inside], prob.b_ref_T[inside]
    if len(t) == 0:
        return t, np.zeros((0, 3))
    if len(att.t_ns) > 1:
        R_m = slerp_wxyz_at(att.t_ns, att.q_ref_body_wxyz, t)     # Slerp's numbers, set up where t falls
    else:
        R_m = Rotation.from_quat(np.repeat(frames.quat_wxyz_to_rotation(att.q_ref_body_wxyz).as_quat(), len(t), axis=0))
    pred = R_m.inv().apply(b_ref)
    if hard_iron_T is not None:
        pred = pred + np.asarray(hard_iron_T, dtype=float)
    return t, b_meas - pred


def run_extras(est: Estimate, meas: Measurements, config, dense: Optional[Estimate] = None) -> FusedExtras:
    """The extras of a whole run (``fusion run``): residuals at every magnetometer epoch used, and with
    truth the error at the estimator's epochs and the true attitude at the truth's own stamps."""
    t_m, r = mag_residuals_T(dense if dense is not None else est, meas, config, est.diagnostics.get("hard_iron_T"))
    kw: dict = {}
    tr = meas.truth
    if tr is not None and tr.frame == est.frame and len(tr.attitude_t_ns):
        err, inside = attitude_error_ref_rad(est, tr)
        kw = dict(truth_t_ns=tr.attitude_t_ns, truth_q_ref_body_wxyz=tr.q_ref_body_wxyz,
                  error_t_ns=est.t_ns[inside], error_rotvec_ref_rad=err[inside])
    return FusedExtras(mag_t_ns=t_m, mag_residual_body_T=r, mag_sigma_T=float(config.mag_sigma_T), **kw)


def update_extras(upd, mag_sigma_T: float, R_true: Optional[np.ndarray] = None,
                  b_true: Optional[np.ndarray] = None) -> FusedExtras:
    """The extras of one live update (``fusion.live.Update``) at its keyframe time: the residual of its
    latest magnetometer epoch, and with truth the true attitude, the error and the true bias."""
    kw: dict = {}
    if upd.b_meas_body_T is not None:
        kw.update(mag_t_ns=np.array([upd.mag_t_ns], dtype=np.int64),
                  mag_residual_body_T=np.asarray(upd.b_meas_body_T - upd.b_pred_body_T, dtype=float)[None])
    t = np.array([upd.t_ns], dtype=np.int64)
    if R_true is not None:
        R_t = Rotation.from_matrix(R_true)
        kw.update(truth_t_ns=t, truth_q_ref_body_wxyz=frames.rotation_to_quat_wxyz(Rotation.from_matrix(R_true[None])),
                  error_t_ns=t, error_rotvec_ref_rad=(Rotation.from_matrix(upd.R_ref_body) * R_t.inv()).as_rotvec()[None])
    if b_true is not None:
        kw.update(truth_bias_t_ns=t, truth_gyro_bias_body_rad_s=np.asarray(b_true, dtype=float)[None])
    return FusedExtras(mag_sigma_T=float(mag_sigma_T), **kw)
