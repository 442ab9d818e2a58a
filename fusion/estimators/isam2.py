"""Full-history iSAM2: one update per ``keyframes_per_update`` keyframes, the marginal covariance of the
newest state after each update (the filtered, at-the-time estimate), and the final smoothed trajectory
with its marginals. Graph and key scheme: fusion/estimators/graph.py.

Cost: GTSAM 4.3's iSAM2 update cost grows with the number of keyframes (BayesTree destructor,
GTSAM_NOTES); keyframes every second (not every magnetometer epoch) keep one hour at 3,600 keyframes.
Why the solve costs several times the batch's on the same graph (measured on a simulated orbit hour,
issue #17): the ~3,600 incremental updates, not the final smoothing. Each update re-eliminates only the
top clique, but the temporary Bayes tree it builds is destroyed by a breadth-first walk over every clique
below it (PR #1441), i.e. the whole history: the update's CPU grows from ~0.15 ms at the start of the hour
to ~1 ms at its end (O(N) per update, O(N^2) per log; 3-4 s an hour), where one batch LM iteration is one
elimination. Relinearisation (every ``relinearize_skip`` updates) and the newest state's marginals are
~0.4 s each. Fewer updates (``keyframes_per_update`` 5) cut the estimator's CPU 7.8 -> 4.8 s with the
smoothed attitude within 0.002 deg, but the filtered estimate then exists every 5th keyframe only (and
``fusion live`` updates every keyframe), so the default stays 1. The final re-build passes
(``rebuild_about_smoothed_bias``) each re-eliminate the whole chain once.
Single keys are read with ``calculateEstimateRot3`` / ``calculateEstimateVector`` (10-25 us), never the
whole ``calculateEstimate()`` inside the loop.
"""
from __future__ import annotations

import time

import gtsam
import numpy as np

from factors import B, H, R
from factors.gyro_calibration import C
from fusion import timing
from fusion.estimators.base import EstimatorConfig, ProgressFn
from fusion.estimators.bias_point import MAX_BIAS_PASSES
from fusion.estimators.alignment import align
from fusion.estimators.big_stack import run_with_big_stack
from fusion.estimators.graph import (GraphBuilder, base_diagnostics, cov_body_to_ref, hard_iron_diagnostics,
                                     isam2_params, make_estimate, prior_graph)
from fusion.estimators.calib_point import calibration_diagnostics, stale_intervals
from fusion.estimators.problem import build_problem
from fusion.types import Estimate, Measurements


class IncrementalGraph:
    """The shared incremental loop: add interval k, update the solver every few keyframes, read the
    newest state. ``solver`` is an ISAM2 or an IncrementalFixedLagSmoother (``timestamps`` given).
    ``record``: keep each interval's bias point and factor indices, and the gate's decisions, for
    ``rebuild_about_smoothed_bias`` (full-history ISAM2 only: a few hundred bytes a keyframe)."""

    def __init__(self, prob, builder, al, solver, config: EstimatorConfig, fixed_lag: bool, record: bool = False):
        self.prob, self.builder, self.config = prob, builder, config
        self.solver, self.fixed_lag = solver, fixed_lag
        self.graph = prior_graph(prob, builder, al)
        self.values = builder.start_values(al)
        self.stamps = {key: prob.t_s(0) for key in self.values.keys()}
        self.R_cur = gtsam.Rot3(al.R_ref_body0)
        self.b_hat = np.zeros(3)
        self.latency_s: list[float] = []
        self.P_cur = None            # newest attitude covariance (reference axes), for the innovation gate
        self.P_pred = None           # P_cur grown by the ARW over the intervals added since the last update
        self.filt_k: list[int] = []
        self.filt_R: list[np.ndarray] = []
        self.filt_b: list[np.ndarray] = []
        self.filt_P: list[np.ndarray] = []
        self.filt_Pb: list[np.ndarray] = []
        self.built: dict | None = {} if record and not fixed_lag else None   # k -> (bias point, factor indices)
        self.built_calib: dict = {}       # k -> the calibration point C(0) interval k was built about
        self._pending: list = []          # (k, bias point, first, end) positions in self.graph
        if self.built is not None:
            builder.mag_keep = {}
        self._flush(0)

    def _flush(self, k: int) -> None:
        t = time.perf_counter()
        if self.fixed_lag:
            ts = gtsam.FixedLagSmootherKeyTimestampMap()
            for key, v in self.stamps.items():
                ts.insert((key, v))
            self.solver.update(self.graph, self.values, ts)
        else:
            res = self.solver.update(self.graph, self.values)
            if self.built is not None:
                idx = res.getNewFactorsIndices()
                for kk, b, i0, i1 in self._pending:
                    self.built[kk] = (b, [int(i) for i in idx[i0:i1]])
        self._pending = []
        t_solved = time.perf_counter()
        self.R_cur = self.solver.calculateEstimateRot3(R(k))
        self.b_hat = np.asarray(self.solver.calculateEstimateVector(B(k)))
        if self.config.gyro_calibration:          # the next intervals preintegrated about the newest C
            self.builder.calib_hat = np.asarray(self.solver.calculateEstimateVector(C(0)))
            if self.config.innovation_gate:
                self.builder.calib_cov = np.asarray(self.solver.marginalCovariance(C(0)))
        P = self.solver.marginalCovariance(R(k))
        Pb = self.solver.marginalCovariance(B(k))
        t_end = time.perf_counter()
        self.latency_s.append(t_end - t)
        timing.add("solve", t_solved - t)                  # FUSION_PROFILE phases (fusion/timing.py)
        timing.add("marginals", t_end - t_solved)
        self.graph = gtsam.NonlinearFactorGraph()
        self.values.clear()
        self.stamps = {}
        Rm = self.R_cur.matrix()
        self.filt_k.append(k)
        self.filt_R.append(Rm)
        self.filt_b.append(self.b_hat)
        self.P_cur = cov_body_to_ref(Rm, np.asarray(P))
        self.P_pred = self.P_cur          # the gate's prediction grows from here (``step``)
        self.filt_P.append(self.P_cur)
        self.filt_Pb.append(np.asarray(Pb))

    def step(self, k: int) -> bool:
        """Add interval k -> k+1; returns True when an update ran (a new filtered estimate)."""
        if self.config.innovation_gate and self.P_cur is not None:
            # the prediction of R(k+1) (gyro from the current estimate) and its covariance, grown by the
            # ARW over the interval, for the magnetometer's innovation gate
            # (grown from the last update over every interval since: keyframes_per_update > 1 predicts several)
            dt = self.prob.t_s(k + 1) - self.prob.t_s(k)
            self.P_pred = self.P_pred + np.eye(3) * self.config.gyro_noise_density_rad_s_sqrt_hz ** 2 * dt
            self.builder.predicted = (self.R_cur.matrix(), self.P_pred)   # the builder composes the interval's gyro
        g, dR = self.builder.interval(k, self.b_hat)
        if self.built is not None and self.config.gyro_calibration:
            self.built_calib[k] = self.builder.calib_hat.copy()
        if self.built is not None:
            self._pending.append((k, self.b_hat, int(self.graph.size()), int(self.graph.size() + g.size())))
        self.graph.push_back(g)
        reset = self.builder.reset_rotation(k)
        R_pred = reset if reset is not None else self.R_cur.compose(dR)
        self.values.insert(R(k + 1), R_pred)
        self.values.insert(B(k + 1), self.b_hat)
        t = self.prob.t_s(k + 1)
        self.stamps[R(k + 1)] = t
        self.stamps[B(k + 1)] = t
        for key, v in self.builder.new_values(k + 1):
            self.values.insert(key, v)
            self.stamps[key] = t
        if self.config.hard_iron:
            self.stamps[H(0)] = t       # re-stamped so the fixed-lag smoother keeps the constant state
        if self.config.gyro_calibration:
            self.stamps[C(0)] = t       # likewise the calibration state
        last = k + 1 == self.prob.n_keyframes - 1
        if (k + 1) % self.config.keyframes_per_update == 0 or last:
            self._flush(k + 1)
            return True
        self.R_cur = R_pred
        return False

    def run(self, progress: ProgressFn = None) -> None:
        """Every interval in order, with progress every 50 keyframes."""
        K = self.prob.n_keyframes
        for k in range(K - 1):
            self.step(k)
            if progress is not None and (k % 50 == 0 or k == K - 2):
                progress(k + 2, K)

    def rebuild_about_smoothed_bias(self) -> int:
        """Re-build every interval whose smoothed bias has left the (filtered) bias point it was built
        about (fusion/estimators/bias_point.py), swapping its factors in the solver, until none has: the
        smoothed estimate is then the optimum of the graph the batch converges to, with the same gated
        samples. Returns the passes (1: nothing to re-build)."""
        p, counts = self.prob, dict(self.prob.counts)     # the builder counts what it adds: not twice
        for passes in range(1, MAX_BIAS_PASSES + 1):
            ks = np.array(sorted(k for k in self.built if k not in p.gap_intervals), dtype=np.int64)
            b_hat = np.array([self.built[k][0] for k in ks]).reshape(-1, 3)
            best = self.solver.calculateBestEstimate()     # full back-substitution (not the wildfire's)
            b_s = np.array([best.atVector(B(int(k))) for k in ks]).reshape(-1, 3)
            c_s = c_built = None
            if self.config.gyro_calibration:      # and those whose calibration point C(0) has moved on
                c_s = np.asarray(best.atVector(C(0)))
                self.builder.calib_hat = c_s
                c_built = [self.built_calib[int(k)] for k in ks]
            stale = np.nonzero(stale_intervals(p.kf_t_ns, ks, b_s, b_hat, self.config, self.builder, c_s, c_built))[0]
            if len(stale) == 0:
                break
            graph, remove, pending = gtsam.NonlinearFactorGraph(), [], []
            with timing.phase("build"):       # the factors (Python, ~0.2 ms an interval), not the solver's time
                for i in stale:
                    k = int(ks[i])
                    g, _ = self.builder.rebuild_interval(k, b_s[i])
                    if self.config.gyro_calibration:
                        self.built_calib[k] = self.builder.calib_hat.copy()
                    pending.append((k, b_s[i], int(graph.size()), int(graph.size() + g.size())))
                    graph.push_back(g)
                    remove += self.built[k][1]
            # one update swaps the stale intervals and relinearises what the previous solve moved (the delta
            # ``best`` was read from): both re-eliminate the whole chain (removed factors lie all along it),
            # so doing them in one update instead of two saves a full elimination per pass (~0.3 s an hour)
            idx = self.solver.update(graph, gtsam.Values(), remove, force_relinearize=True).getNewFactorsIndices()
            for k, b, i0, i1 in pending:
                self.built[k] = (b, [int(i) for i in idx[i0:i1]])
        # what the last swap moved, relinearised (nothing re-eliminated when no variable passed its threshold)
        self.solver.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True)
        p.counts.clear()
        p.counts.update(counts)
        return passes

    def filtered_estimate(self, name: str, diagnostics: dict) -> Estimate:
        return make_estimate(name, self.prob, self.config, np.asarray(self.filt_k), self.filt_R, self.filt_b,
                             self.filt_P, self.filt_Pb, diagnostics)

    def latency_stats(self) -> dict:
        lat = np.asarray(self.latency_s[1:] or self.latency_s) * 1e3
        return {"updates": int(len(self.latency_s)), "p50_ms": float(np.percentile(lat, 50)),
                "p99_ms": float(np.percentile(lat, 99)), "max_ms": float(lat.max())}


def estimate_isam2(meas: Measurements, config: EstimatorConfig, progress: ProgressFn = None) -> Estimate:
    """Full-history iSAM2: the filtered estimate of each update and the smoothed trajectory at the end. On a
    large-stack thread (fusion/estimators/big_stack.py): the re-build pass and the final back-substitution
    recurse as deep as the chain of keyframes is long (a 24 h log overflowed the default 8 MB stack)."""
    return run_with_big_stack(lambda: _estimate_isam2(meas, config, progress), "fusion-isam2-solve",
                              profiled=True)


def _estimate_isam2(meas: Measurements, config: EstimatorConfig, progress: ProgressFn = None) -> Estimate:
    t_start = time.perf_counter()
    with timing.phase("build"):        # the factors; the solver updates inside are charged to solve / marginals
        prob = build_problem(meas, config)
        builder = GraphBuilder(prob, config)
        al = align(prob, meas, config)
        isam = gtsam.ISAM2(isam2_params(config))
        loop = IncrementalGraph(prob, builder, al, isam, config, fixed_lag=False, record=True)
        loop.run(progress)
    K = prob.n_keyframes
    diag = base_diagnostics(prob, al, config)
    diag["latency"] = loop.latency_stats()
    filtered = loop.filtered_estimate("isam2", dict(diag))
    # final smoothed trajectory: relinearise what moved, then a full back-substitution (the incremental
    # estimate only propagates changes above the wildfire threshold), and the marginals
    with timing.phase("solve"):
        isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), force_relinearize=True)
        diag["bias_passes"] = loop.rebuild_about_smoothed_bias()
        best = isam.calculateBestEstimate()
    Rs, bs, Ps, Pbs = [], [], [], []
    for k in range(K):
        Rm = best.atRot3(R(k)).matrix()
        Rs.append(Rm)
        bs.append(np.asarray(best.atVector(B(k))))
        if config.smoothed_covariance:
            Ps.append(cov_body_to_ref(Rm, np.asarray(isam.marginalCovariance(R(k)))))
            Pbs.append(np.asarray(isam.marginalCovariance(B(k))))
    if config.hard_iron:
        diag.update(hard_iron_diagnostics(best.atVector, isam.marginalCovariance))
    if config.gyro_calibration:
        diag.update(calibration_diagnostics(best.atVector, isam.marginalCovariance, config))
    if not config.smoothed_covariance:
        Ps, Pbs = filtered.cov_att_rad2, filtered.cov_bias_rad2_s2
    diag["wall_time_s"] = time.perf_counter() - t_start
    return make_estimate("isam2", prob, config, np.arange(K), Rs, bs, Ps, Pbs, diag, filtered=filtered)
