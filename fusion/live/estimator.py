"""The live estimator: ``StreamProblem`` into ``fusion.estimators.isam2.IncrementalGraph``, one ``Update``
per keyframe."""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np

from fusion.defaults import LIVE_ESTIMATORS
from fusion.errors import ConfigError
from fusion.live.problem import StreamProblem
from fusion.live.propagate import Propagator, SampleRows


@dataclass(frozen=True)
class Update:
    """One estimator update: the newest keyframe's filtered state and how long the update took."""

    k: int                                  # keyframe index (0 = the alignment prior)
    t_ns: int                               # keyframe time (gyro stamp moved back by gyro_delay_s)
    data_t_ns: int                          # stamp of the message that completed the keyframe's data
    R_ref_body: np.ndarray                  # (3, 3)
    q_ref_body_wxyz: np.ndarray             # (4,)
    gyro_bias_body_rad_s: np.ndarray        # (3,)
    cov_att_ref_rad2: np.ndarray            # (3, 3) about the reference axes
    cov_bias_rad2_s2: np.ndarray            # (3, 3)
    omega_body_rad_s: np.ndarray            # (3,) bias-corrected rate at the keyframe's first gyro sample
    latency_s: float                        # factors + solver + estimate + marginals
    solver_latency_s: float                 # the solver part (IncrementalGraph's own timing)
    n_mag: int                              # magnetometer epochs in this update
    mag_t_ns: Optional[int] = None          # latest magnetometer epoch of the update
    b_meas_body_T: Optional[np.ndarray] = None
    b_pred_body_T: Optional[np.ndarray] = None
    closing: bool = False                   # the segment's last keyframe, closed by a gyro gap or the end of the
                                            # stream (known only then: its solution waited for it)


class LiveEstimator:
    """The incremental estimator fed one message batch at a time: alignment buffer, then one
    ``IncrementalGraph.step`` per keyframe (``keyframes_per_update`` is forced to 1)."""

    def __init__(self, config, estimator: str = "fixed-lag", position=None):
        if estimator not in LIVE_ESTIMATORS:
            raise ConfigError(f"--estimator: expected one of {', '.join(LIVE_ESTIMATORS)} for live use, got {estimator!r}")
        if getattr(config, "mag_reference", "igrf") != "igrf":
            raise ConfigError(f"mag_reference {config.mag_reference!r}: measures the field's dip over the whole log, "
                              f"which a live stream does not have; live use needs 'igrf'")
        self.config = config if config.keyframes_per_update == 1 else config.replace(keyframes_per_update=1)
        from fusion.estimators.base import reference_field_cov_rad2
        self._ref_cov = reference_field_cov_rad2(self.config)
        self.estimator = estimator
        self.prob = StreamProblem(self.config)
        self.prop = self._propagator()
        self.position = position            # Measurements with the site / orbit / GNSS track
        self.loop = None
        self.alignment = None
        self.align_sweep_deg = 0.0          # reference field sweep seen so far (alignment progress)
        self.align_window_s = 0.0
        self._next_k = 0
        self._checked_at = (-1, -1)
        # gyro gaps (graph.gyro_gap_threshold_s, the batch estimators' definition): the stream is split
        # there; the segment before is finished, the one after starts from a new alignment with the bias
        # (and its covariance grown by the random walk over the gap) carried over. Never integrated across.
        self.gap_restarts = 0
        self.warnings: list = []
        self._last_gyro_raw_ns: Optional[int] = None
        self._gyro_period_ns: Optional[float] = None
        self._pending: Optional[list] = None       # deliveries after a gap, for the next segment
        self._limbo: list = []                     # magnetometer rows after the last gyro, maybe in a gap
        self._carry = None                         # (bias, cov, t_ns) of the last update, for a restart
        self._rest: Optional[_RestRuns] = None     # live rest detection (ground, with an accelerometer)
        self._counts_before: dict = {}             # counters of the finished segments

    @property
    def aligned(self) -> bool:
        return self.loop is not None

    @property
    def counts(self) -> dict:
        """Counters of every segment so far (a restart after a gyro gap starts a new StreamProblem)."""
        out = dict(self._counts_before)
        for k, v in self.prob.counts.items():
            out[k] = out.get(k, 0) + v if isinstance(v, (int, np.integer)) and not isinstance(v, bool) else v
        out["gyro_gap_restarts"] = self.gap_restarts
        return out

    def add(self, gyro_t_ns, omega_body_rad_s, accel_body_m_s2, mag_t_ns, b_body_T, b_ref_T, on_gyro=None) -> None:
        """The messages of one delivery (every message stamped up to some time): gyro rows first (the first
        sets t_0), then the magnetometer rows, then the keyframes they complete. ``on_gyro()`` is called
        once the gyro rows are in, before the magnetometer's (the session's per-sample estimates: a line's
        estimate does not wait for the magnetometer bookkeeping)."""
        if self._pending is not None:
            self._pending.append((gyro_t_ns, omega_body_rad_s, accel_body_m_s2, mag_t_ns, b_body_T, b_ref_T))
            return
        mag_t_ns = np.asarray(mag_t_ns, dtype=np.int64)
        if self._limbo:
            # magnetometer rows held while no gyro came: now the gyro says whether they were in a gap
            mag_t_ns = np.concatenate([x[0] for x in self._limbo] + [mag_t_ns])
            b_body_T = np.concatenate([x[1] for x in self._limbo] + [np.asarray(b_body_T).reshape(-1, 3)])
            b_ref_T = np.concatenate([x[2] for x in self._limbo] + [np.asarray(b_ref_T).reshape(-1, 3)])
            self._limbo = []
        if len(gyro_t_ns) == 0 and self._last_gyro_raw_ns is not None and self._gyro_period_ns is not None \
                and len(mag_t_ns):
            # no gyro in this delivery: rows later than a gap's length after the last gyro sample may lie in
            # a gap (known when the gyro resumes): held back, never attached across it
            from fusion.estimators.problem import gyro_gap_threshold_s
            thr_ns = gyro_gap_threshold_s(self.config, self._gyro_period_ns * 1e-9) * 1e9
            late = mag_t_ns > self._last_gyro_raw_ns + thr_ns
            if late.any():
                self._limbo.append((mag_t_ns[late], np.asarray(b_body_T)[late], np.asarray(b_ref_T)[late]))
                mag_t_ns, b_body_T, b_ref_T = mag_t_ns[~late], np.asarray(b_body_T)[~late], np.asarray(b_ref_T)[~late]
        i = self._gap_index(np.asarray(gyro_t_ns, dtype=np.int64))
        if i is not None:
            g = np.asarray(gyro_t_ns, dtype=np.int64)
            m = np.asarray(mag_t_ns, dtype=np.int64)
            t_before = self._last_gyro_raw_ns if i == 0 else int(g[i - 1])
            t_after = int(g[i])
            mb, ma = m <= t_before, m >= t_after
            self.prob.counts["mag_in_gyro_gap"] = self.prob.counts.get("mag_in_gyro_gap", 0) + int((~mb & ~ma).sum())
            sl = lambda x, sel: None if x is None else np.asarray(x)[sel]
            self._add_now(g[:i], sl(omega_body_rad_s, slice(0, i)), sl(accel_body_m_s2, slice(0, i)),
                          m[mb], sl(b_body_T, mb), sl(b_ref_T, mb), on_gyro)
            self._pending = [(g[i:], sl(omega_body_rad_s, slice(i, None)), sl(accel_body_m_s2, slice(i, None)),
                              m[ma], sl(b_body_T, ma), sl(b_ref_T, ma))]
            self._gap_s = (t_after - t_before) * 1e-9
            self._gap_at_ns = t_before
            return
        self._add_now(gyro_t_ns, omega_body_rad_s, accel_body_m_s2, mag_t_ns, b_body_T, b_ref_T, on_gyro)

    def _add_now(self, gyro_t_ns, omega_body_rad_s, accel_body_m_s2, mag_t_ns, b_body_T, b_ref_T,
                 on_gyro=None) -> None:
        if len(gyro_t_ns):
            newest = int(np.asarray(gyro_t_ns).max())
            self._last_gyro_raw_ns = newest if self._last_gyro_raw_ns is None else max(self._last_gyro_raw_ns, newest)
        self.prob.add_gyro(gyro_t_ns, omega_body_rad_s, accel_body_m_s2)
        if on_gyro is not None and len(gyro_t_ns):
            on_gyro()
        self.prob.add_mag(mag_t_ns, b_body_T, b_ref_T)
        self.prob.cut_keyframes()

    def _gap_index(self, g: np.ndarray) -> Optional[int]:
        """Index of the first gyro stamp of the delivery that follows a gap (None without one)."""
        from fusion.estimators.problem import gyro_gap_threshold_s
        if not len(g):
            return None
        if self._gyro_period_ns is None:
            t = self.prob.gyro_t_ns.array() if self.prob.gyro_t_ns.end else np.zeros(0, np.int64)
            both = np.concatenate([t, g]) if len(t) else g
            if len(both) < 20:
                return None
            self._gyro_period_ns = float(np.median(np.diff(both[:1000])))
        thr_ns = gyro_gap_threshold_s(self.config, self._gyro_period_ns * 1e-9) * 1e9
        if self._last_gyro_raw_ns is None:
            steps = np.diff(g)
            idx = np.nonzero(steps > thr_ns)[0]
            return int(idx[0]) + 1 if len(idx) else None
        if int(g[0]) - self._last_gyro_raw_ns > thr_ns:          # a gap before the delivery
            return 0
        if len(g) < 2:
            return None
        steps = g[1:] - g[:-1]
        if steps.max() <= thr_ns:                               # no gap (every delivery but a gap's)
            return None
        return int(np.argmax(steps > thr_ns)) + 1

    def _restart(self) -> None:
        """A new segment after a gyro gap: new StreamProblem and alignment, the bias carried over."""
        self._counts_before = self.counts            # the totals so far; the new segment counts from zero
        self.gap_restarts += 1
        self.warnings.append(f"live: gyro gap of {self._gap_s:.1f} s at stream time "
                             f"{(self._gap_at_ns - (self.prob.t0_ns or self._gap_at_ns)) * 1e-9:.1f} s of the "
                             f"segment: the attitude restarts from a new alignment, the bias is kept")
        self.prob = StreamProblem(self.config)
        self.prop = self._propagator()
        self._rest = None
        self.loop = None
        self.alignment = None
        self._next_k = 0
        self._checked_at = (-1, -1)
        self._gyro_period_ns = None
        self._last_gyro_raw_ns = None              # the gap is behind: the new segment starts after it
        pending, self._pending = self._pending, None
        for item in pending:
            self.add(*item)

    def warm_up(self) -> None:
        warm_up()

    def _propagator(self) -> Propagator:
        return Propagator(self.config.gyro_noise_density_rad_s_sqrt_hz, self.prob.delay_ns)

    def gyro_rows_to_next_keyframe(self) -> Optional[int]:
        """Gyro rows still to come up to and including the one that closes the next keyframe to solve (None
        before the alignment, after the end or across a gap)."""
        p = self.prob
        if self.loop is None or self.prop.k is None or p.closed or self._pending is not None:
            return None
        return max((self.prop.k + 1) * p.step - (p.gyro_t_ns.end - 1), 1)

    def samples(self) -> Optional[SampleRows]:
        """The per-sample estimate (``fusion.live.propagate``) of every gyro sample received since the last
        call, up to and including the one that closes the next keyframe to solve (its solution then replaces
        it); None before the alignment or when nothing new arrived."""
        prop, p = self.prop, self.prob
        if self.loop is None or prop.k is None:
            return None
        j = prop.k + 1
        if not p.closed:                    # keyframe j is gyro sample j * step (known before it is cut)
            i_kf = j * p.step
            return prop.carry(p, i_kf + 1, i_kf) if i_kf < p.gyro_t_ns.end else prop.carry(p, p.gyro_t_ns.end, None)
        if j < p.n_keyframes:
            i_kf = int(p.kf_gyro_idx[j])
            return prop.carry(p, i_kf + 1, i_kf)
        return prop.carry(p, p.gyro_t_ns.end, None)

    def updates(self, stop=None) -> Iterator[Update]:
        """Every update the data received so far allows (``stop()`` True: return early); across a gyro gap
        the segment before is finished and the next one started (``_restart``)."""
        yield from self._segment_updates(stop)
        while self._pending is not None:
            if stop is not None and stop():
                return
            yield from self._finish_segment(stop)
            self._restart()
            yield from self._segment_updates(stop)

    def _finish_segment(self, stop=None) -> Iterator[Update]:
        if self.loop is None:
            if self.prob.gyro_t_ns.end < 2 or self.prob.n_mag_inside() == 0:
                self.prob.closed = True
                return
            yield self._start()
        self.prob.close_last_keyframe()
        yield from self._segment_updates(stop)

    def _segment_updates(self, stop=None) -> Iterator[Update]:
        if self.loop is None:
            if not self._alignment_ready():
                return
            yield self._start()
        while self._next_k + 1 <= self.prob.n_keyframes - 1:
            if stop is not None and stop():
                return
            yield self._step()

    def finish(self, stop=None) -> Iterator[Update]:
        """End of stream: align on what arrived if still waiting (as the batch estimators would on a log
        ending here), close the last keyframe, and run the remaining updates."""
        if self._limbo:                            # after the last gyro sample by more than a gap: no gyro span
            self.prob.counts["mag_outside_gyro_span"] += sum(len(x[0]) for x in self._limbo)
            self._limbo = []
        yield from self.updates(stop)
        yield from self._finish_segment(stop)

    # -- internals -------------------------------------------------------------------------------
    def _alignment_ready(self) -> bool:
        """True once the buffer holds everything ``alignment.align`` reads from the full log (its selection
        logic, replayed on the buffer)."""
        p, cfg = self.prob, self.config
        n_g = p.gyro_t_ns.end
        n_m = p.n_mag_inside()
        if n_g < 3 or n_m == 0 or (n_g, n_m) == self._checked_at:
            return False
        self._checked_at = (n_g, n_m)
        g_t = p.gyro_t_ns.array()
        if p.accel is not None and cfg.frame in ("ned", "enu"):
            from fusion.estimators.alignment import align_accel_end, align_specific_force
            i1 = align_accel_end(g_t, 0, complete=False)
            if i1 is None:
                return False
            with warnings.catch_warnings():     # an all-NaN column: align sees NaN too
                warnings.simplefilter("ignore", RuntimeWarning)
                g = float(np.linalg.norm(align_specific_force(g_t, p.omega.array(), p.accel.array(), 0, i1)))
            if np.isfinite(g) and abs(g - 9.8) < 0.5:
                return n_m >= 10                # TRIAD from gravity and the first 10 samples
        mag_t = p.mag_t_ns.array()[:n_m]
        ref = p.b_ref_T.array()[:n_m]
        t_end = int(mag_t[0]) + int(cfg.align_window_s * 1e9)
        n_sel = int(np.searchsorted(mag_t, t_end, side="right"))
        ref_u = ref[:n_sel] / np.linalg.norm(ref[:n_sel], axis=1, keepdims=True)
        ang = np.degrees(np.arccos(np.clip(ref_u @ ref_u[0], -1, 1)))
        self.align_sweep_deg = float(ang.max())
        self.align_window_s = (int(mag_t[n_sel - 1]) - int(mag_t[0])) * 1e-9
        hit = np.nonzero(ang >= cfg.align_min_sweep_deg)[0]
        if len(hit):
            last = int(hit[0])
        elif n_sel < n_m:                       # a later sample arrived: the window is complete
            last = n_sel - 1
        else:
            return False
        i_end = max(int(np.searchsorted(g_t, mag_t[last], side="right")), 2)
        return i_end <= n_g - 1                 # align reads gyro sample i_end

    def _start(self) -> Update:
        import gtsam

        from fusion.estimators.alignment import align
        from fusion.estimators.graph import GraphBuilder, isam2_params
        from fusion.estimators.isam2 import IncrementalGraph
        t_start = time.perf_counter()
        cfg = self.config
        prob_snap, meas_snap = self.prob.snapshot(self.position)
        self.alignment = align(prob_snap, meas_snap, cfg)
        if self._carry is not None:                 # a restart after a gyro gap: the bias is kept
            import dataclasses
            b, Pb, t_ns = self._carry
            dt_s = max((int(prob_snap.gyro_t_ns[0]) - t_ns) * 1e-9, 0.0)
            self.alignment = dataclasses.replace(
                self.alignment, bias0_rad_s=b, bias0_cov_rad2_s2=Pb + cfg.gyro_bias_rw_rad_s2_sqrt_hz ** 2 * dt_s * np.eye(3))
        period_s = float(np.median(np.diff(prob_snap.gyro_t_ns))) * 1e-9
        self.prob.start_keyframes(max(1, int(round(cfg.keyframe_dt_s / period_s))))
        self.prob.adopt(prob_snap)
        builder = GraphBuilder(self.prob, cfg)
        if self.estimator == "fixed-lag":
            solver = gtsam.IncrementalFixedLagSmoother(cfg.lag_s, isam2_params(cfg))
        else:
            solver = gtsam.ISAM2(isam2_params(cfg))
        self.loop = IncrementalGraph(self.prob, builder, self.alignment, solver, cfg,
                                     fixed_lag=self.estimator == "fixed-lag")
        self._rest = _RestRuns(self.prob, cfg, period_s) if (
            cfg.rest_detection and self.prob.accel is not None and cfg.frame in ("ned", "enu")) else None
        return self._collect(0, t_start)

    def _step(self) -> Update:
        t_start = time.perf_counter()
        k = self._next_k
        if self._rest is not None:             # before interval k is built: its zero-rotation factor
            for kk, dt_s in self._rest.test(k):      # the first intervals of a run, found now: added late
                if self.estimator != "fixed-lag" or (k - kk) * self.config.keyframe_dt_s < self.config.lag_s:
                    from factors import R, rest
                    self.loop.graph.add(rest.rest_factor(R(kk), R(kk + 1), dt_s))
        self.loop.step(k)                      # always an update: keyframes_per_update == 1
        self._next_k = k + 1
        return self._collect(k + 1, t_start)

    def _collect(self, j: int, t_start: float) -> Update:
        L = self.loop
        R, b, P, Pb, solver_s = L.filt_R[-1], L.filt_b[-1], L.filt_P[-1], L.filt_Pb[-1], L.latency_s[-1]
        P = P + self._ref_cov              # the local field's heading / dip reference errors, as fusion run's
        for lst in (L.filt_k, L.filt_R, L.filt_b, L.filt_P, L.filt_Pb, L.latency_s):
            lst.clear()                         # bounded memory: the session keeps what it needs
        latency_s = time.perf_counter() - t_start
        # bookkeeping below is outside the measured latency
        p = self.prob
        q = L.R_cur.toQuaternion().coeffs()[[3, 0, 1, 2]]       # Eigen's x, y, z, w -> w, x, y, z
        if q[0] < 0.0:                      # the canonical sign (frames.rotation_to_quat_wxyz's)
            q = -q
        omega = p.omega[p.kf_gyro_idx[j]] - b
        s0, s1 = int(p.mag_slices[j]), int(p.mag_slices[j + 1])
        mag = self._mag_prediction(j, s1 - 1, np.asarray(R), b) if s1 > s0 else (None, None, None)
        self._carry = (np.asarray(b, float).copy(), np.asarray(Pb, float).copy(), int(p.kf_t_ns[j]))
        self.prop.reset(j, int(p.kf_gyro_idx[j]), int(p.kf_t_ns[j]), q, b, P, Pb)
        upd = Update(k=j, t_ns=int(p.kf_t_ns[j]), data_t_ns=int(p.kf_t_ns[j]) + p.delay_ns,
                     R_ref_body=np.asarray(R), q_ref_body_wxyz=q, gyro_bias_body_rad_s=np.asarray(b),
                     cov_att_ref_rad2=np.asarray(P), cov_bias_rad2_s2=np.asarray(Pb), omega_body_rad_s=omega,
                     latency_s=latency_s, solver_latency_s=float(solver_s), n_mag=s1 - s0,
                     mag_t_ns=mag[0], b_meas_body_T=mag[1], b_pred_body_T=mag[2],
                     closing=bool(p.closed and j == p.n_keyframes - 1))
        if j >= 1:
            p.forget_before(j)
        return upd

    def _mag_prediction(self, j: int, m: int, R_ref_body: np.ndarray, bias: np.ndarray):
        """Measured and predicted body field at magnetometer sample m (attached to keyframe j):
        b_pred(t_m) = DeltaR(t_m -> t_j) R_ref_body(t_j)^T b_ref(t_m), the gyro's partial rotation as
        in GraphBuilder.add_mag_factors (to_end maps body(t_m) vectors into body(t_j)): the builder's own,
        about the bias the interval was built with, when it carried that sample (it did, unless the time
        offset state is on); else carried here about ``bias``."""
        from fusion.estimators import rotations
        p = self.prob
        t_m, t_j = int(p.mag_t_ns[m]), int(p.kf_t_ns[j])
        b_meas = np.array(p.b_body_T[m])
        b_pred_kf = R_ref_body.T @ p.b_ref_T[m]
        if j == 0 or t_m >= t_j:
            return t_m, b_meas, b_pred_kf
        built = self.loop.builder.last_to_end
        if built is not None and built[0] == j and built[1] == m:
            return t_m, b_meas, built[2].T @ b_pred_kf
        i0, i1 = int(p.kf_gyro_idx[j - 1]), int(p.kf_gyro_idx[j])
        a = max(i0, i0 + int(np.searchsorted(p.gyro_t_ns[i0:i1], t_m, side="right")) - 1)
        dR = rotations.partial_rotations(p.omega[a:i1], p.gyro_t_ns[a:i1], t_j, np.array([t_m, t_j], dtype=np.int64), bias)
        to_end = dR[1].T @ dR[0]
        return t_m, b_meas, to_end.T @ b_pred_kf


UNOBSERVABLE_SIGMA_DEG = 10.0    # same threshold as fusion.metrics


class _RestRuns:
    """Rest detection on the stream (issue #16 item 4): the batch's test (``problem.rest_intervals``: each
    interval through ``stillness.still_interval``, runs of at least ``stillness.MIN_RUN_INTERVALS`` grouped as
    ``stillness.still_runs`` does) decided causally, interval k when its update runs. The intervals are the
    batch's own set; a run's first intervals are known only when the run is long enough, so their
    zero-rotation factors join a later update (``test`` returns them) instead of their own, so the filtered
    estimate at them differs from the batch's filtered one (the smoothed graph is the same).
    ``prob.rest_intervals`` (what ``GraphBuilder.interval`` reads) holds the current run's intervals only."""

    def __init__(self, prob, config, period_s: float):
        self.prob, self.config, self.period_s = prob, config, float(period_s)
        self.run: list = []
        self.ref = None
        self.found = 0
        prob.rest_intervals = set()                 # replaces the buffer's batch decision: one causal rule
        prob.counts["rest_intervals"] = 0

    def test(self, k: int) -> list:
        """Decide interval k -> k+1 (its data is in: keyframe k+1 is cut); returns the earlier intervals of
        a run that has just become long enough, as (k, interval s): their factors are late."""
        from fusion.estimators import stillness
        p, cfg = self.prob, self.config
        i0, i1 = int(p.kf_gyro_idx[k]), int(p.kf_gyro_idx[k + 1])
        m0, m1 = int(p.mag_slices[k + 1]), int(p.mag_slices[k + 2])
        dirs = stillness.still_interval(p.omega[i0:i1], p.accel[i0:i1], p.b_body_T[m0:m1],
                                        cfg.gyro_noise_density_rad_s_sqrt_hz, self.period_s, p.gravity_m_s2,
                                        cfg.gravity_gate_m_s2)
        p.rest_intervals.discard(k - 1 - stillness.MIN_RUN_INTERVALS)     # built long ago: bounded memory
        if dirs is None:
            self.run = []
            return []
        if self.run and k == self.run[-1][0] + 1 and _angle(dirs[0], self.ref[0]) <= stillness.GRAVITY_FLOOR_RAD \
                and _angle(dirs[1], self.ref[1]) <= stillness.FIELD_FLOOR_RAD:
            self.run.append((k, p.t_s(k + 1) - p.t_s(k)))
        else:
            self.run, self.ref = [(k, p.t_s(k + 1) - p.t_s(k))], dirs
        n = len(self.run)
        if n < stillness.MIN_RUN_INTERVALS:
            return []
        p.rest_intervals.add(k)
        self.found += 1 if n > stillness.MIN_RUN_INTERVALS else n
        p.counts["rest_intervals"] = self.found
        return self.run[:-1] if n == stillness.MIN_RUN_INTERVALS else []


def _angle(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.arccos(np.clip(float(u @ v), -1.0, 1.0)))


def warm_up() -> None:
    """Load now what the alignment and the first updates would (gtsam, the graph modules, the compiled
    kernels from numba's disk cache: ~0.5 s holding the interpreter lock), so that they do not stall a
    stream that is already running: a board's lines are stamped on arrival by a reader thread that needs
    the lock, and a port left unread fills the pty / USB buffer (the board then sends a burst)."""
    import gtsam  # noqa: F401

    from factors import gyro
    from fusion.estimators import alignment, graph, isam2, problem  # noqa: F401
    gyro.warm_up()
    Propagator.warm_up()
