"""Fixed-lag smoothing for real time: gtsam ``IncrementalFixedLagSmoother`` with a configurable lag.

Bounded memory and a per-update cost flat in log length. Every key carries its keyframe time; keys
older than ``lag_s`` are marginalised. The estimate returned is the filtered one (newest keyframe at
each update) with its marginal covariance. Graph and key scheme: fusion/estimators/graph.py.
"""
from __future__ import annotations

import time

import gtsam

from fusion import timing
from fusion.estimators.base import EstimatorConfig, ProgressFn
from fusion.estimators.alignment import align
from fusion.estimators.graph import GraphBuilder, base_diagnostics, isam2_params
from fusion.estimators.calib_point import calibration_diagnostics
from fusion.estimators.problem import build_problem
from fusion.estimators.isam2 import IncrementalGraph
from fusion.types import Estimate, Measurements


def make_fixed_lag_loop(meas: Measurements, config: EstimatorConfig):
    prob = build_problem(meas, config)
    builder = GraphBuilder(prob, config)
    al = align(prob, meas, config)
    smoother = gtsam.IncrementalFixedLagSmoother(config.lag_s, isam2_params(config))
    return prob, al, IncrementalGraph(prob, builder, al, smoother, config, fixed_lag=True)


def estimate_fixed_lag(meas: Measurements, config: EstimatorConfig, progress: ProgressFn = None) -> Estimate:
    t_start = time.perf_counter()
    with timing.phase("build"):        # the solver updates inside are charged to solve / marginals
        prob, al, loop = make_fixed_lag_loop(meas, config)
        loop.run(progress)
    diag = base_diagnostics(prob, al, config)
    diag["latency"] = loop.latency_stats()
    diag["lag_s"] = config.lag_s
    if config.gyro_calibration:        # C(0) at the end of the log (re-stamped: never marginalised out)
        diag.update(calibration_diagnostics(loop.solver.calculateEstimateVector, loop.solver.marginalCovariance, config))
        diag["gyro_calibration"]["note"] = (
            "fixed-lag: a filter's calibration, biased and overconfident (the magnetometer samples stay carried by "
            "the calibration point of their time; no re-build pass): use isam2 or batch for the numbers")
    diag["wall_time_s"] = time.perf_counter() - t_start
    return loop.filtered_estimate("fixed-lag", diag)
