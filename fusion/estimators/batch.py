"""Batch Levenberg-Marquardt over the whole log (the smoothed optimum) with marginals.

The initial values are the gyro dead-reckoning from the alignment, replaced by the MEKF's attitude and bias
from the filter's converge time on (``initial_guide``: over hours the dead-reckoning drifts too far for
Levenberg-Marquardt to find the optimum); the graph is then re-built about the
solved gyro bias and solved again until that bias point settles (fusion/estimators/bias_point.py).
Long graphs recurse deeply in GTSAM's elimination: two orbits at 10 Hz keyframes segfaulted with the default 8 MB stack
(GTSAM_NOTES), so the solve runs in a thread created with a 512 MB stack.
"""
from __future__ import annotations

import math
import time

import gtsam
import numpy as np

from factors import B, R
from factors.gyro_calibration import C
from fusion import timing
from fusion.errors import EstimationError, FusionError
from fusion.estimators.base import EstimatorConfig, ProgressFn
from fusion.estimators.bias_point import MAX_BIAS_PASSES
from fusion.estimators.alignment import align
from fusion.estimators.big_stack import run_with_big_stack
from fusion.estimators.graph import (GraphBuilder, base_diagnostics, cov_body_to_ref, hard_iron_diagnostics,
                                     make_estimate, prior_graph)
from fusion.estimators.calib_point import calibration_diagnostics, stale_intervals
from fusion.estimators.problem import build_problem
from fusion.types import Estimate, Measurements

GUIDE_AFTER_RAD = math.radians(10.0)   # the filter's attitude replaces the dead-reckoning once they differ by more
                                       # (well inside Levenberg-Marquardt's basin; a log the dead-reckoning holds
                                       # that well starts exactly as before)


def guide_at_keyframes(prob, guide: Estimate | None):
    """The guide's (a filter's) attitude matrices and bias at each keyframe from its converge time on (its
    epoch at or before the keyframe), as (first keyframe guided, R (K, 3, 3), b (K, 3)); None without a
    converged guide."""
    if guide is None or len(guide.t_ns) == 0 or guide.diagnostics.get("converge_time_s") is None:
        return None
    t_conv = int(guide.t_ns[0]) + int(round(float(guide.diagnostics["converge_time_s"]) * 1e9))
    j = np.searchsorted(guide.t_ns, prob.kf_t_ns, side="right") - 1
    ok = (j >= 0) & (prob.kf_t_ns >= t_conv)
    if not ok.any():
        return None
    j = np.maximum(j, 0)
    from fusion import frames
    R = frames.quat_wxyz_to_rotation(guide.q_ref_body_wxyz[j]).as_matrix()
    return int(np.argmax(ok)), R, np.asarray(guide.gyro_bias_body_rad_s, dtype=float)[j]


def build_graph(prob, config: EstimatorConfig, al, bias_hat: np.ndarray | None, init: gtsam.Values | None,
                progress: ProgressFn = None, calib_hat: np.ndarray | None = None, guide=None):
    """The whole-log graph, every interval preintegrated (and its magnetometer samples moved into the
    keyframe's frame) about ``bias_hat[k]`` (None: zero), and initial values (``init``, else the gyro
    dead-reckoning from the alignment, replaced by ``guide`` (``guide_at_keyframes``) from the first keyframe
    where the guide has converged and the dead-reckoning is more than ``GUIDE_AFTER_RAD`` from it)."""
    builder = GraphBuilder(prob, config)
    if calib_hat is not None:           # the calibration point of the previous pass (graph.py: C(0))
        builder.calib_hat = np.asarray(calib_hat, dtype=float)
    graph = prior_graph(prob, builder, al)
    values = builder.start_values(al) if init is None else gtsam.Values(init)
    if init is None and bias_hat is not None:
        values.update(B(0), np.asarray(bias_hat[0], dtype=float))
    Rk = gtsam.Rot3(al.R_ref_body0)
    K = prob.n_keyframes
    guided = False
    for k in range(K - 1):
        g, dR = builder.interval(k, np.zeros(3) if bias_hat is None else bias_hat[k])
        graph.push_back(g)
        if init is None:
            reset = builder.reset_rotation(k)
            Rk = reset if reset is not None else Rk.compose(dR)
            if (guide is not None and not guided and k + 1 >= guide[0] and reset is None
                    and np.linalg.norm(Rk.localCoordinates(gtsam.Rot3(guide[1][k + 1]))) > GUIDE_AFTER_RAD):
                guided = True                  # the dead-reckoning has drifted from the filter: from here on
            if guided and reset is None:
                values.insert(R(k + 1), gtsam.Rot3(guide[1][k + 1]))
                values.insert(B(k + 1), guide[2][k + 1])
            else:
                values.insert(R(k + 1), Rk)
                values.insert(B(k + 1), np.zeros(3) if bias_hat is None else bias_hat[k + 1])
            for key, v in builder.new_values(k + 1):
                values.insert(key, v)
        if progress is not None and k % 200 == 0:
            progress(k + 1, 2 * K)
    return graph, values


def initial_guide(prob, meas: Measurements, config: EstimatorConfig):
    """The MEKF (fusion.estimators.mekf) on the same problem, at each keyframe (``guide_at_keyframes``), as
    the first pass's initial values: the gyro dead-reckoning alone drifts with the uncorrected turn-on bias
    (~85 deg/h on the simulated orbit), and over six hours Levenberg-Marquardt started from it stopped in a
    wrong minimum (37.7 deg RMS, where iSAM2 is 0.08 deg). The filter costs ~0.1-0.8 s per hour of log.
    None (the dead-reckoning alone) where the filter does not apply or does not converge."""
    if config.mag_model != "field" or config.hard_iron:
        return None
    from fusion.estimators.mekf import run_mekf
    try:
        est = run_mekf(prob, meas, config)
    except FusionError:
        return None
    return guide_at_keyframes(prob, est)


def estimate_batch(meas: Measurements, config: EstimatorConfig, progress: ProgressFn = None) -> Estimate:
    t_start = time.perf_counter()
    prob = build_problem(meas, config)
    al = align(prob, meas, config)
    K = prob.n_keyframes
    counts0 = dict(prob.counts)      # the builder counts what it adds: every pass starts from the same counts
    with timing.phase("build"):
        guide = initial_guide(prob, meas, config)
    prob.counts = dict(counts0)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(50)
    params.setRelativeErrorTol(1e-9)
    params.setAbsoluteErrorTol(1e-9)
    params.setLinearSolverType("MULTIFRONTAL_QR")

    def solve():
        # every interval re-built about the solved bias until that point stops moving (bias_point.py;
        # built once about zero, a 0.25 deg/s turn-on bias left the batch 0.22 deg RMS off iSAM2)
        bias_hat, init, iters, calib_hat = None, None, 0, None
        if config.align_bias_rad_s is not None:
            # a second start (fusion.second_start): the first pass dead-reckons with the attitude-free bias
            bias_hat = np.tile(np.asarray(config.align_bias_rad_s, dtype=float), (K, 1))
        graph = values = opt = None
        # the intervals' gyro for the calibration point's test (calib_point_error_rad), one builder for every pass
        intervals = GraphBuilder(prob, config) if config.gyro_calibration else None
        for passes in range(1, MAX_BIAS_PASSES + 1):
            prob.counts = dict(counts0)
            # the previous pass's graph, initial values and optimizer freed before the next graph is built
            # (issue #17: else two whole-log graphs are alive at once, the peak of a multi-hour batch)
            graph = values = opt = None
            with timing.phase("build"):
                graph, values = build_graph(prob, config, al, bias_hat, init, progress if passes == 1 else None,
                                            calib_hat, guide=guide)
            with timing.phase("solve"):
                opt = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
                result = opt.optimize()
            iters += opt.iterations()
            b_new = np.array([result.atVector(B(k)) for k in range(K)])
            ks = np.arange(K - 1)
            c_new = c_old = None
            if config.gyro_calibration:      # and the calibration point C(0) (calib_point.calib_point_error_rad)
                c_new = np.asarray(result.atVector(C(0)))
                c_old = np.tile(np.zeros_like(c_new) if calib_hat is None else calib_hat, (len(ks), 1))
            stale = bool(np.any(stale_intervals(prob.kf_t_ns, ks, b_new[:-1],
                                                np.zeros_like(b_new[:-1]) if bias_hat is None else bias_hat[:-1],
                                                config, intervals, c_new, c_old)))
            bias_hat, init = b_new, result
            calib_hat = c_new if config.gyro_calibration else calib_hat
            if not stale:
                break
        values = opt = None           # the optimizer's copy of the values and its linear system, before the marginals
        with timing.phase("marginals"):
            marg = gtsam.Marginals(graph, result)
            Rs, bs, Ps, Pbs = [], [], [], []
            for k in range(K):
                Rm = result.atRot3(R(k)).matrix()
                Rs.append(Rm)
                bs.append(np.asarray(result.atVector(B(k))))
                Ps.append(cov_body_to_ref(Rm, np.asarray(marg.marginalCovariance(R(k)))))
                Pbs.append(np.asarray(marg.marginalCovariance(B(k))))
            extra = hard_iron_diagnostics(result.atVector, marg.marginalCovariance) if config.hard_iron else {}
            if config.gyro_calibration:
                extra.update(calibration_diagnostics(result.atVector, marg.marginalCovariance, config))
        return Rs, bs, Ps, Pbs, iters, graph.error(result), {"bias_passes": passes, **extra}

    try:
        Rs, bs, Ps, Pbs, iters, err, extra = run_with_big_stack(solve, "fusion-batch-solve", profiled=True)
    except RuntimeError as exc:
        # GTSAM's message runs over a dozen lines: its first sentence, and what it means here
        text = " ".join(str(exc).split())
        first = text.split(". ")[0].rstrip(".")
        hint = ""
        if "Indeterminate linear system" in text:
            hint = ("; the log leaves the attitude (nearly) unobservable for a whole-log solve, e.g. one field "
                    "direction that hardly sweeps and no gravity: --estimator isam2 or mekf report it with their sigmas")
        raise EstimationError(f"batch solve failed on {meas.source or 'measurements'}: {first}{hint}") from None
    if progress is not None:
        progress(2 * K, 2 * K)
    diag = base_diagnostics(prob, al, config)
    diag.update({"iterations": int(iters), "final_error": float(err),
                 "wall_time_s": time.perf_counter() - t_start, **extra})
    return make_estimate("batch", prob, config, np.arange(K), Rs, bs, Ps, Pbs, diag)
