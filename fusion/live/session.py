"""The live session: the real-time loop of a source through the estimator into the sinks."""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Iterator, Optional

import numpy as np

from fusion.estimators.setup import RunOptions, resolve
from fusion.live.estimator import LiveEstimator, Update
from fusion.live.recorder import Recorder
from fusion.live.serial import open_serial_source
from fusion.live.propagate import SampleRows
from fusion.live.sources import (_END, NOT_YET, Block, OrbitStream, StreamReplay, _Inline, _Prefetch, _TruthWindow,
                                 _with_reference, open_stream)
from fusion.live.status import LatencyHistogram, LiveOptions, LiveStatus, LiveSummary
from fusion.units import DEG_H_PER_RAD_S, RAD2DEG

LATE_MESSAGE_S = 0.1             # a message delivered later than this after its due time is late
BEHIND_WARN_S = 0.5              # say "behind" when the stream is this far behind its schedule
BEHIND_CLEAR_S = 0.1
MAX_STEP_NS = 1_000_000_000      # --speed max: stream delivered per loop iteration
MAX_SLEEP_S = 0.05               # the loop wakes at least this often (signals, dashboard)


class StopRequest:
    """Set by a signal handler or another thread; a second request asks to skip the final flush."""

    def __init__(self):
        self.event = threading.Event()
        self.reason: Optional[str] = None
        self.count = 0

    def request(self, reason: str = "stop requested") -> None:
        self.count += 1
        if self.reason is None:
            self.reason = reason
        self.event.set()

    def is_set(self) -> bool:
        return self.event.is_set()


class _Polled:
    """A live source's blocks taken in the session's thread (``source.next_block(timeout)``): a board's lines
    reach the estimator with one thread hop (its reader's queue), not two; ``_Prefetch``'s interface."""

    def __init__(self, source):
        self.source = source

    def get(self, give_up, timeout: Optional[float] = None):
        t_end = None if timeout is None else time.perf_counter() + timeout
        while True:
            left = 0.1 if t_end is None else min(0.1, max(t_end - time.perf_counter(), 0.0))
            blk = self.source.next_block(timeout=left)
            if blk is not NOT_YET:
                return blk
            if give_up():
                return _END
            if t_end is not None and time.perf_counter() >= t_end:
                return NOT_YET

    def close(self) -> None:
        self.source.close()


class LiveSession:
    """The real-time loop: deliver messages on schedule, run every update, feed the sinks.

    ``sinks``: objects with ``on_update(update, session)``, ``on_tick(session)`` (called every loop
    iteration; the sink decides when to draw), ``note(text)`` (optional) and ``close()``.
    """

    def __init__(self, source, config, options: LiveOptions = LiveOptions(), sinks=(),
                 stop: Optional[StopRequest] = None, reader_dropped: Optional[dict] = None):
        self.source = source
        self.options = options
        self.estimator = LiveEstimator(config, options.estimator, source.position)
        if hasattr(source, "arrival_s"):    # a board: nothing loads while its lines arrive (a replay just waits)
            self.estimator.warm_up()
        self.config = self.estimator.config
        self.sinks = list(sinks)
        self.stop = stop or StopRequest()
        self.reader_dropped = dict(reader_dropped or {})
        self.latency = LatencyHistogram()            # the update's work: factors + solver + estimate + marginals
        self.solver_latency = LatencyHistogram()     # its solver + marginals part
        self.sample_latency = LatencyHistogram()     # arrival of a gyro sample -> its per-sample estimate
        self.solution_latency = LatencyHistogram()   # arrival of a keyframe's last sample -> its solution
        self.last_sample: Optional[SampleRows] = None
        self.samples = 0
        self.catch_up_samples = 0
        self.closing_updates = 0
        self._deliveries: deque = deque(maxlen=4096)  # (newest stamp, wall time) of each delivery, at --speed max
        self._starved = False                        # the current block is used up, the next one not here yet
        self.truth = _TruthWindow()
        self.last: Optional[Update] = None
        self.updates = 0
        self.catch_up_updates = 0
        self.late_updates = 0
        self.late_messages = 0
        self.late_messages_catch_up = 0
        self.messages = 0
        self.behind_s = 0.0
        self.max_behind_s = 0.0
        self.behind_episodes = 0
        self.align_ms: Optional[float] = None
        self.att_err_deg: Optional[float] = None
        self.bias_err_deg_h: Optional[np.ndarray] = None
        self._err = {"n": 0, "sum2": 0.0, "max": 0.0}
        self._behind = False
        self._catching_up = False
        self._rate = deque()
        self._block: Optional[Block] = None
        self._ig = self._im = 0
        self._exhausted = False
        self._t_first_ns: Optional[int] = None
        self._horizon_ns: Optional[int] = None
        self._last_stamp_ns: Optional[int] = None
        self._wall0 = time.perf_counter()
        self._phase = "aligning"
        self._pf: Optional[_Prefetch] = None
        self._warned = 0
        self._extras_for: Optional[Update] = None        # extras_of: the update the cached rows belong to
        self._extras = None
        self.summary: Optional[LiveSummary] = None       # set when the loop ends

    # -- time ------------------------------------------------------------------------------------
    def _stream_at(self, wall_s: float) -> int:
        if self._realtime:                  # a board: its lines are stamped on arrival with the host clock
            return self.source.stamp_ns_at(wall_s)
        return self._t_first_ns + int((wall_s - self._wall0) * self.options.speed * 1e9)

    def _due(self, t_ns: int) -> float:
        if self._realtime:
            return self.source.arrival_s(t_ns)
        return self._wall0 + (t_ns - self._t_first_ns) * 1e-9 / self.options.speed

    @property
    def _realtime(self) -> bool:
        return hasattr(self.source, "arrival_s")

    def arrival_s(self, t_ns: int, now: float) -> float:
        """Wall time (``time.perf_counter``) at which the message stamped ``t_ns`` reached the session: a board's
        line when it arrived (the host clock's stamp), a paced replay's message when it was due, at --speed max
        when it was delivered (``now`` if not found)."""
        if self.options.speed is not None:
            return self._due(t_ns)
        d = self._deliveries
        while len(d) > 1 and d[0][0] < t_ns:
            d.popleft()
        return d[0][1] if d and d[0][0] >= t_ns else now

    @property
    def stream_s(self) -> float:
        """Stream time of the newest delivered message, s since the first."""
        if self._t_first_ns is None or self._last_stamp_ns is None:
            return 0.0
        return (self._last_stamp_ns - self._t_first_ns) * 1e-9

    # -- blocks ----------------------------------------------------------------------------------
    def _load_next_block(self, timeout: Optional[float] = None) -> bool:
        """The next block from the source (``timeout`` s at most: False when it is not there yet)."""
        item = self._pf.get(give_up=self.stop.is_set, timeout=timeout)
        if item is NOT_YET:
            self._starved = True
            return False
        self._starved = False
        if item is _END:                    # stop requested while waiting
            self._block = None
            return True
        self._block, self._ig, self._im = item, 0, 0
        if item is None:
            self._exhausted = True
        else:
            self.truth.push(item)
        return True

    def _next_stamp(self) -> Optional[int]:
        blk = self._block
        if blk is None:
            return None
        cand = [int(a[i]) for a, i in ((blk.gyro_t_ns, self._ig), (blk.mag_t_ns, self._im)) if i < len(a)]
        return min(cand) if cand else blk.t_end_ns

    def _deliver(self, target_ns: int, now: float) -> bool:
        """Hand every message stamped <= target_ns to the estimator, loading blocks the source has ready;
        False when a block is used up and the next one is not there yet (the loop waits for it after the
        per-sample estimates and the updates of what was delivered). At --speed max a delivery ends at the
        gyro sample that closes the next keyframe (``self._reached_ns``): the samples after it are taken once
        its update is done, as a paced stream would have them."""
        self._reached_ns = target_ns
        n_left = self.estimator.gyro_rows_to_next_keyframe() if self.options.speed is None else None
        while self._block is not None:
            blk = self._block
            g1 = int(np.searchsorted(blk.gyro_t_ns, target_ns, side="right"))
            g0, m0 = self._ig, self._im
            if n_left is not None and g1 - g0 >= n_left > 0:
                g1 = g0 + n_left
                target_ns = self._reached_ns = int(blk.gyro_t_ns[g1 - 1])
            m1 = int(np.searchsorted(blk.mag_t_ns, target_ns, side="right"))
            if n_left is not None:
                n_left -= g1 - g0
            if g1 > g0 or m1 > m0:
                acc = None if blk.accel_body_m_s2 is None else blk.accel_body_m_s2[g0:g1]
                self._last_stamp_ns = max(int(blk.gyro_t_ns[g1 - 1]) if g1 > g0 else -1,
                                          int(blk.mag_t_ns[m1 - 1]) if m1 > m0 else -1, self._last_stamp_ns or -1)
                if self.options.speed is None:
                    self._deliveries.append((self._last_stamp_ns, now))
                # the per-sample estimates go out as soon as the gyro rows are in (on_gyro)
                self.estimator.add(blk.gyro_t_ns[g0:g1], blk.omega_body_rad_s[g0:g1], acc,
                                   blk.mag_t_ns[m0:m1], blk.b_body_T[m0:m1], blk.b_ref_T[m0:m1],
                                   on_gyro=self._emit_samples)
                n = (g1 - g0) + (m1 - m0)
                self.messages += n
                self._rate.append((now, n))
                while self._rate[0][0] < now - 2.0:        # bounded: the last two seconds only
                    self._rate.popleft()
                if self.options.speed is not None:
                    t_late = self._stream_at(now - LATE_MESSAGE_S)
                    late = int(np.searchsorted(blk.gyro_t_ns[g0:g1], t_late, side="left")
                               + np.searchsorted(blk.mag_t_ns[m0:m1], t_late, side="left"))
                    if self._catching_up:
                        self.late_messages_catch_up += late
                    else:
                        self.late_messages += late
            self._ig, self._im = g1, m1
            if g1 == len(blk.gyro_t_ns) and m1 == len(blk.mag_t_ns) and target_ns >= blk.t_end_ns - 1:
                if not self._load_next_block(timeout=0.0):
                    return False
                if self.options.speed is None:      # the next block's rows are handed over from now on
                    now = time.perf_counter()
                continue
            return True
        return True

    # -- the per-sample estimate -------------------------------------------------------------------
    def _emit_samples(self) -> None:
        """The per-sample estimates of the gyro samples received since the last call (``LiveEstimator.samples``),
        their latency from arrival, to the sinks that take them (``on_samples``)."""
        rows = self.estimator.samples()
        if rows is None:
            return
        self.samples += len(rows)
        self.last_sample = rows
        for s in self.sinks:
            f = getattr(s, "on_samples", None)
            if f is not None:
                f(rows, self)
        now = time.perf_counter()           # handed to the dashboard, the Foxglove stream and the recorder
        if self._catching_up:               # their data waited for the alignment: counted apart
            self.catch_up_samples += len(rows)
        else:
            self.sample_latency.add_many([max(now - self.arrival_s(t, now), 0.0) for t in rows.data_t_ns.tolist()])

    # -- updates ---------------------------------------------------------------------------------
    def _handle(self, updates) -> Iterator[Update]:
        """Each update scored and handed to the sinks, then yielded."""
        for upd in updates:
            now = time.perf_counter()
            self.updates += 1
            if upd.k == 0:
                self.align_ms = upd.latency_s * 1e3
                self._phase = "estimating"
                for w in self.estimator.warnings[self._warned:]:       # a restart after a gyro gap
                    self._note(f"{w}")
                self._warned = len(self.estimator.warnings)
                for w in getattr(self.estimator.prob, "warnings", None) or []:   # build_problem's, on the buffer
                    self._note(f"live: warning: {w}")
                self._catching_up = True        # until a loop iteration finds no backlog
            else:
                self.latency.add(upd.latency_s)
                self.solver_latency.add(upd.solver_latency_s)
                if upd.closing:                 # closed by a gap / the end: waited for it, counted apart
                    self.closing_updates += 1
                elif not self._catching_up:
                    self.solution_latency.add(max(now - self.arrival_s(upd.data_t_ns, now), 0.0))
                if self._catching_up:
                    self.catch_up_updates += 1
                elif self.options.speed is not None and \
                        now - self._due(upd.data_t_ns) > self.config.keyframe_dt_s / self.options.speed:
                    self.late_updates += 1
            self._score(upd)
            self.last = upd
            for s in self.sinks:
                s.on_update(upd, self)
            self._emit_samples()                # the samples after it, carried from this solution
            yield upd

    def _score(self, upd: Update) -> None:
        R_true, b_true = self.truth.at(upd.t_ns)
        if R_true is not None:
            from scipy.spatial.transform import Rotation
            e = Rotation.from_matrix(upd.R_ref_body @ R_true.T).magnitude() * RAD2DEG
            self.att_err_deg = float(e)
            self._err["n"] += 1
            self._err["sum2"] += e * e
            self._err["max"] = max(self._err["max"], e)
        if b_true is not None:
            self.bias_err_deg_h = (upd.gyro_bias_body_rad_s - b_true) * DEG_H_PER_RAD_S

    def truth_at(self, t_ns: int):
        return self.truth.at(t_ns)

    def extras_of(self, upd: Update):
        """The update's diagnostic rows (``fusion.output_extras.update_extras``), computed once for all sinks."""
        if self._extras_for is not upd:
            from fusion.output_extras import update_extras
            R_true, b_true = self.truth_at(upd.t_ns)
            self._extras = update_extras(upd, self.config.mag_sigma_T, R_true, b_true)
            self._extras_for = upd
        return self._extras

    def _note(self, text: str) -> None:
        for s in self.sinks:
            note = getattr(s, "note", None)
            if note is not None:
                note(text)
                return
        print(text, flush=True)

    def _tick(self, now: float) -> None:
        if self.options.speed is not None:
            nxt = self._next_stamp()
            self.behind_s = max(now - self._due(nxt), 0.0) if nxt is not None else 0.0
            self.max_behind_s = max(self.max_behind_s, self.behind_s)
            if self.behind_s > BEHIND_WARN_S and not self._behind:
                self._behind = True
                self.behind_episodes += 1
                self._note(f"live: {self.behind_s:.1f} s behind the requested {self.options.speed:g}x at stream "
                           f"time {self.stream_s:.1f} s: processing is slower than real time; nothing is skipped, "
                           f"late updates are counted")
            elif self._behind and self.behind_s < BEHIND_CLEAR_S:
                self._behind = False
                self._note(f"live: back on schedule at stream time {self.stream_s:.1f} s")
        for s in self.sinks:
            s.on_tick(self)

    def msgs_per_s(self, now: Optional[float] = None) -> float:
        """Messages delivered over the last two seconds of wall time, per second."""
        now = time.perf_counter() if now is None else now
        while self._rate and self._rate[0][0] < now - 2.0:
            self._rate.popleft()
        return sum(n for _, n in self._rate) / min(max(now - self._wall0, 1e-3), 2.0)

    def dropped(self) -> dict:
        c = self.estimator.counts
        out = {"out_of_order": c["gyro_out_of_order"] + c["mag_out_of_order"], "gyro_nan": c["gyro_nan_dropped"],
               "mag_nan": c["mag_nan_skipped"],
               "mag_outside_gyro_span": c["mag_outside_gyro_span"]}
        out.update(self.reader_dropped)
        if hasattr(self.source, "reader_dropped"):         # a streamed log counts as it reads
            out.update(self.source.reader_dropped())
        return out

    def gated(self) -> dict:
        """Magnetometer samples the disturbance gates kept out (received, not dropped)."""
        c = self.estimator.counts
        return {"gyro_gap_restarts": int(c.get("gyro_gap_restarts", 0)), "mag_in_gyro_gap": int(c.get("mag_in_gyro_gap", 0)),
                "mag_gated": int(c.get("mag_gated", 0)),
                "mag_innovation_gated": int(c.get("mag_innovation_gated", 0)),
                "mag_magnitude_gate_reopened": int(c.get("mag_magnitude_gate_reopened", 0)),
                "mag_gate_reopened": int(c.get("mag_gate_reopened", 0))}

    def status(self) -> LiveStatus:
        est = self.estimator
        return LiveStatus(
            source=self.source.description, estimator=self.options.estimator, frame=self.config.frame,
            speed=self.options.speed, stream_s=self.stream_s, phase=self._phase,
            align_sweep_deg=est.align_sweep_deg, align_target_deg=self.config.align_min_sweep_deg,
            align_window_s=est.align_window_s, last=self.last,
            latency_p50_ms=self.latency.percentile_s(50) * 1e3, latency_p99_ms=self.latency.percentile_s(99) * 1e3,
            updates=self.updates, msgs_per_s=self.msgs_per_s(), behind_s=self.behind_s,
            late_updates=self.late_updates, late_messages=self.late_messages,
            dropped=sum(self.dropped().values()), att_err_deg=self.att_err_deg, bias_err_deg_h=self.bias_err_deg_h,
            last_sample=self.last_sample, sample_latency_p50_ms=self.sample_latency.percentile_s(50) * 1e3,
            sample_latency_p99_ms=self.sample_latency.percentile_s(99) * 1e3,
            solution_latency_p99_ms=self.solution_latency.percentile_s(99) * 1e3,
            source_status=self.source.status_text() if hasattr(self.source, "status_text") else "")

    # -- the loop --------------------------------------------------------------------------------
    def run(self) -> LiveSummary:
        """Run until the source ends, ``duration_s`` of stream passed, or a stop request."""
        for _ in self.iter_updates():
            pass
        return self.summary

    def iter_updates(self) -> Iterator[Update]:
        """The loop of ``run`` as an iterator: each ``Update`` as the sinks get it; ``summary`` is set when
        it ends. Leaving the loop early stops the source (no final summary, no flush of the smoother)."""
        opt = self.options
        self._wall0 = time.perf_counter()
        if hasattr(self.source, "next_block"):     # a board: polled from this thread, no prefetch hop
            self._pf = _Polled(self.source)
        else:
            blocks = _with_reference(self.source.blocks(), self.source.position, self.config)
            # --speed max never idles: blocks made between deliveries, not in a thread beside the updates
            self._pf = _Inline(blocks) if opt.speed is None else _Prefetch(blocks)
        reason = None
        try:
            self._load_next_block()
            if self._block is None:
                reason = self.stop.reason or "end of the source"
            else:
                blk = self._block
                stamps = [int(a[0]) for a in (blk.gyro_t_ns, blk.mag_t_ns) if len(a)]
                self._t_first_ns = min(stamps) if stamps else blk.t_start_ns
                self._horizon_ns = self._t_first_ns - 1
                t_stop = None if opt.duration_s is None else self._t_first_ns + int(round(opt.duration_s * 1e9))
                self._wall0 = time.perf_counter()
                while True:
                    if self.stop.is_set():
                        reason = self.stop.reason
                        break
                    now = time.perf_counter()
                    target = (self._horizon_ns + MAX_STEP_NS if opt.speed is None else self._stream_at(now))
                    if t_stop is not None:
                        target = min(target, t_stop)
                    complete = not self._starved
                    if target > self._horizon_ns:
                        complete = self._deliver(target, now)
                        self._horizon_ns = self._reached_ns
                    self._emit_samples()
                    n_updates = 0
                    for upd in self._handle(self.estimator.updates(stop=self.stop.is_set)):
                        n_updates += 1
                        yield upd
                    if n_updates == 0 or opt.speed is None:     # the backlog after the alignment is gone
                        self._catching_up = False
                    fill = getattr(self._pf, "fill", None)     # _Inline: the next block, between deliveries
                    if fill is not None:
                        fill()
                    now = time.perf_counter()
                    self._tick(now)
                    if self._exhausted:
                        reason = "end of the log" if getattr(self.source, "is_log", False) else "end of the source"
                        break
                    if t_stop is not None and self._horizon_ns >= t_stop and complete:
                        reason = f"--duration {opt.duration_s:g} s"
                        break
                    if self._starved:               # wait for the source's next block (a board: its next line)
                        self._load_next_block(timeout=MAX_SLEEP_S)
                        continue
                    if opt.speed is not None:
                        nxt = self._next_stamp()
                        wait = MAX_SLEEP_S if nxt is None else min(max(self._due(nxt) - now, 0.0), MAX_SLEEP_S)
                        if wait > 0:
                            self.stop.event.wait(wait)
                if self._t_first_ns is not None:
                    self._phase = "stopping"
                    if self.stop.count < 2:
                        yield from self._handle(self.estimator.finish(stop=lambda: self.stop.count >= 2))
                    self._tick(time.perf_counter())
        finally:
            self._pf.close()
        self.summary = self._summary(reason or "stop requested")

    def _summary(self, reason: str) -> LiveSummary:
        al = self.estimator.alignment
        truth = None
        if self._err["n"]:
            truth = {"n": self._err["n"], "att_last_deg": self.att_err_deg,
                     "att_rms_deg": math.sqrt(self._err["sum2"] / self._err["n"]), "att_max_deg": self._err["max"],
                     "bias_last_deg_h": None if self.bias_err_deg_h is None else [float(x) for x in self.bias_err_deg_h]}
        return LiveSummary(
            source=self.source.description, estimator=self.options.estimator, frame=self.config.frame,
            speed=self.options.speed, stop_reason=reason, stream_s=self.stream_s,
            wall_s=time.perf_counter() - self._wall0, keyframe_dt_s=self.config.keyframe_dt_s,
            lag_s=self.config.lag_s if self.options.estimator == "fixed-lag" else None,
            updates=self.updates, catch_up_updates=self.catch_up_updates, late_updates=self.late_updates,
            late_messages=self.late_messages, late_messages_catch_up=self.late_messages_catch_up,
            behind_episodes=self.behind_episodes, max_behind_s=self.max_behind_s, messages=self.messages,
            dropped=self.dropped(), latency=self.latency.summary_ms(), solver_latency=self.solver_latency.summary_ms(),
            sample_latency=self.sample_latency.summary_ms(), solution_latency=self.solution_latency.summary_ms(),
            samples=self.samples, catch_up_samples=self.catch_up_samples, closing_updates=self.closing_updates,
            align_ms=self.align_ms, alignment_method=None if al is None else al.method, final=self.last, truth=truth,
            gated=self.gated())


def open_source(log=None, options=None, *, serial=None, seed: int = 0, site=None, warn=None, orbit=None):
    """(source, Setup, recorder class, extra sinks) of a live session: a board on a serial port
    (``serial``, a ``fusion.live.serial.SerialOptions``), a log streamed from disk (``log``), else the
    simulated orbit stream (``seed``); the configuration is ``options`` (``RunOptions``) resolved against
    the source's first data (``fusion.estimators.setup.resolve``); ``warn`` gets each setup warning;
    ``orbit`` replaces or supplies a log's orbit (``--tle``)."""
    options = options or RunOptions()
    if serial is not None:              # fusion/live/serial.py
        return open_serial_source(serial, options, site=site, warn=warn)
    if log:
        # streamed from disk in bounded memory (StreamReplay): a day-long log replays like a short one
        stream, first, parts, probe = open_stream(log, site=site, orbit=orbit)
        setup = resolve(probe, options)
        source = StreamReplay(stream, setup.config.frame, first_part=first, parts=parts)
    else:
        source = OrbitStream(seed=seed, gyro_profile=options.gyro_profile or "mpu6050",
                             mag_profile=options.mag_profile or "hmc5883l")
        setup = resolve(source.position, options)
    for w in setup.warnings if warn is not None else ():
        warn(w)
    return source, setup, Recorder, []
