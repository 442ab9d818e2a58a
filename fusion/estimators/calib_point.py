"""The gyro calibration state C(0) around the graph (factors/gyro_calibration.py: the factor itself): its prior
sigmas from the configuration, its summary rows with observability, and when its linearisation point is stale
(as fusion/estimators/bias_point.py is for the bias)."""
from __future__ import annotations

import numpy as np

from factors import gyro_calibration as gc
from factors.gyro_calibration import C
from fusion.estimators.base import EstimatorConfig
from fusion.estimators.bias_point import BIAS_POINT_TOL_RAD, bias_point_error_rad


def calibration_prior_sigmas(config: EstimatorConfig) -> np.ndarray:
    """The prior sigmas of C(0) (10,), in C's order (factors/gyro_calibration.CALIB_NAMES)."""
    return gc.prior_sigmas(config.calib_scale_prior_sigma, config.calib_misalign_prior_sigma_rad,
                           config.calib_time_offset_prior_sigma_s)


def calibration_diagnostics(value_fn, marginal_fn, config: EstimatorConfig) -> dict:
    """C(0) with 1-sigma from the marginals, each component flagged unobservable when its posterior sigma is
    not below ``gc.OBSERVABLE_SHRINK`` x its prior sigma (the motion did not excite it), for the summary."""
    c = np.asarray(value_fn(C(0)), dtype=float)
    cov = np.asarray(marginal_fn(C(0)), dtype=float)
    comps = gc.observability(c, cov, calibration_prior_sigmas(config))
    rows = []
    for i, comp in enumerate(comps):
        estimated = i != gc.I_TIME_OFFSET or config.gyro_time_offset
        rows.append({"name": comp.name, "value": comp.value, "sigma": comp.sigma, "prior_sigma": comp.prior_sigma,
                     "estimated": estimated, "observable": bool(comp.observable and estimated)})
    return {"gyro_calibration": {"components": rows, "shrink_threshold": gc.OBSERVABLE_SHRINK,
                                 "correction_matrix": gc.correction_matrix(c).tolist(),
                                 "time_offset_estimated": bool(config.gyro_time_offset)}}


CALIB_POINT_TOL_RAD = 1e-5      # as bias_point.BIAS_POINT_TOL_RAD: a re-build when C's point turns an interval more


def calib_point_error_rad(builder, intervals, c_solved: np.ndarray, c_hat) -> np.ndarray:
    """Per interval k: the rotation (rad) the scale / cross-axis linearisation point's error makes over the
    interval, max |dm| x the angle turned, and the time offset's, |d dt| x the interval's largest rate."""
    c_solved = np.asarray(c_solved, dtype=float)
    out = np.zeros(len(intervals))
    for i, k in enumerate(intervals):
        d = np.abs(c_solved - np.asarray(c_hat[i], dtype=float))
        _, w, _ = builder._interval_gyro(int(k))
        rate = float(np.linalg.norm(w, axis=1).max()) if len(w) else 0.0
        out[i] = float(d[:9].max()) * builder.interval_turn_rad(int(k)) + float(d[gc.I_TIME_OFFSET]) * rate
    return out


def stale_intervals(kf_t_ns: np.ndarray, intervals, b_solved_rad_s, b_hat_rad_s, config: EstimatorConfig,
                    builder=None, c_solved=None, c_hat=None) -> np.ndarray:
    """Per interval (``intervals``, rows of the arrays alike): True when it must be re-built about the solved
    point: its bias point is off by more than ``BIAS_POINT_TOL_RAD`` of rotation over it, or, with the
    calibration state, its calibration point by more than ``CALIB_POINT_TOL_RAD`` (``builder`` gives the
    intervals' gyro). The one test of isam2's re-build passes and batch's pass loop."""
    stale = bias_point_error_rad(kf_t_ns, intervals, b_solved_rad_s, b_hat_rad_s) > BIAS_POINT_TOL_RAD
    if config.gyro_calibration:
        stale |= calib_point_error_rad(builder, intervals, c_solved, c_hat) > CALIB_POINT_TOL_RAD
    return stale
