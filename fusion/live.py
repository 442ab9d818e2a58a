"""``fusion live``: the incremental estimators (fixed-lag, iSAM2) run on a stream in real time, with a
terminal dashboard and an optional Foxglove WebSocket stream.

    fusion live [LOG.mcap] [--speed X|max] [--estimator fixed-lag|isam2] [--foxglove] [--host H]
                [--port P] [--record OUT.mcap] [--duration S] [--lag S] [--keyframe-dt S] [--seed N]

Sources
-------
- With a log: its messages are replayed in stamp order at ``--speed`` times real time (default 1;
  ``max`` = as fast as the estimator goes). The log is streamed from disk part by part
  (``logs.reader.LogStream`` through ``fusion.replay.StreamReplay``: bounded memory whatever its
  length); the estimator sees it one message at a time.
- Without one: the simulator's ``orbit`` scenario (``--seed``) runs as a live sensor stream until
  stopped, produced in blocks of ``BLOCK_S`` = 60 s with the rigid-body state, the gyro bias random
  walk and the gyro low-pass filter carried from block to block (``OrbitStream``). Memory stays
  bounded, so it can run for ever; ``--duration S`` stops after S simulated seconds.

A source produces blocks one or two ahead of the stream in a background thread; the IGRF reference
at the block's magnetometer epochs is evaluated there too (ppigrf costs ~25 ms a call whatever the
number of points; the position source, an orbit TLE, a site or a GNSS track, is known ahead), so
neither is inside the update latency.

Estimator updates
-----------------
The graph is the one of ``fusion.estimators.graph`` (keyframes every ``--keyframe-dt`` on gyro
sample times; magnetometer samples attach to the END keyframe of their interval) and the loop is
``fusion.estimators.isam2.IncrementalGraph`` fed by ``StreamProblem``, a ``graph.Problem`` that grows
at the front and forgets rows no future interval needs. The update for keyframe k+1 runs as soon as
the gyro sample that closes interval k arrives, i.e. with every magnetometer epoch of (t_k, t_k+1]
already in. Initial alignment: the stream is buffered until ``graph.align`` has all it would read
from the full log (the reference field swept ``align_min_sweep_deg`` or ``align_window_s`` passed;
~100 s on the default orbit); then ``graph.build_problem`` runs on the buffer (so the alignment, the
gravity gate's |g|, the counters and any other Problem field are the batch code's own), the buffered
keyframes are processed at once ("catch-up") and the estimator runs live. So a ``--speed max`` replay gives the same estimates as
``fusion run --estimator fixed-lag`` on the same log with the same settings (tests/test_live.py).

Keyframes per magnetometer epoch or per second (decided by measurement). Per-update cost on the
2-core development machine, 10-minute orbit replay (10 Hz magnetometer), thread CPU time so that the load of
the shared machine is left out (wall-clock percentiles there were 1.5-3x higher):

    keyframe_dt  lag    solver + both marginals p50 / p99    whole update p50 / p99
    1 s          30 s   0.75 / 1.7 ms                        1.9 / 3.3 ms
    0.1 s        30 s   1.6 / 14 ms                          2.8 / 15.5 ms
    0.1 s        5 s    0.83 / 2.4 ms                        1.5 / 3.7 ms

One update per magnetometer epoch misses the fixed-lag targets (p50 <= 0.5 ms, p99 <= 2 ms) by far
with a 30 s lag (the window then holds 300 keyframes) and still misses them with a 5 s lag, so
the default stays ``keyframe_dt_s`` = 1 s: the magnetometer epochs of each second (10 at 10 Hz) are
batched into one incremental update. Every epoch is used; an epoch enters the estimate with the
update that closes its keyframe, at most one keyframe interval later. ``--keyframe-dt 0.1`` (with a
short ``--lag``) gives an update per epoch on a machine that keeps up. The latency of every update
is measured and reported: "update latency" = factors + solver + reading the estimate and both
marginals, wall clock, from the moment the keyframe's data is complete ("solver alone" is the
IncrementalGraph's own timing of the solver part; the IGRF reference is computed ahead, see above).

Real-time discipline
--------------------
Message i is due at wall time ``start + (t_i - t_first) / speed``. Nothing is skipped and the
schedule is never re-anchored: when processing falls behind, the dashboard says by how much, a line
"behind the requested speed" is printed, and late work is counted:

- a late message is delivered more than ``LATE_MESSAGE_S`` = 0.1 s after it was due;
- a late update finishes more than one keyframe interval (``keyframe_dt_s / speed``) after its data
  was due (the estimator then cannot keep up);
- the updates (and messages) of the post-alignment catch-up, until the backlog is gone, are counted
  apart: their data waited for the alignment.

Dropped messages are those the estimator cannot use, as ``graph.build_problem`` drops them (gyro or
magnetometer rows with NaN, magnetometer samples outside the gyro span) plus out-of-order or repeated
stamps and the reader's duplicates.

Magnetic-disturbance gates, counted apart in the summary's ``gated``: the magnitude gate of
``build_problem`` compares each sample's |B| / |B_ref| with the WHOLE log's median, which a stream does
not have; here the causal twin (``fusion.estimators.gates.CausalMagnitudeGate``: the running median of
the last 300 s of accepted samples, a 50-sample warm-up without gating, a fresh start when a new level
has lasted as long as that window) gates samples as they arrive (``mag_gated``, the same key); the
innovation gate and the Huber loss are the graph builder's own (``mag_innovation_gated``). On data
that neither gate touches (clean logs), and when both gate the same samples (a disturbance much
shorter than the log), a ``--speed max`` replay still equals ``fusion run``.

Bounded memory in fixed-lag mode: ``StreamProblem`` forgets rows behind the newest interval, the
``IncrementalGraph`` result lists are drained after every update, latency percentiles come from a
fixed histogram, and truth is kept for two blocks. ``--estimator isam2`` keeps the full history
(GTSAM_NOTES: its cost and memory grow with the keyframe count); ``--record`` keeps the recorded
estimate (~0.25 kB per keyframe, ~20 MB a day at 1 s keyframes). ``benchmarks/bench_live_memory.py``
measures RSS over six simulated hours.

Stopping
--------
Ctrl-C (SIGINT) or SIGTERM stops cleanly: the data that arrived is processed (if the alignment was
still waiting, it aligns on what it has, as the batch estimators would on a log ending there; a
second Ctrl-C skips this), the ``--record`` file is written (``logs.writer.write_fused``: atomic,
complete and readable by ``logs.reader.read_fused``), the final summary prints (latency p50 / p95 /
p99 / max, updates, late and dropped messages) and the exit status is 0.

Dashboard: a rich ``Live`` table when stdout is a TTY (4 refreshes a second), otherwise one plain
line every ``PLAIN_EVERY_S`` = 10 s of stream time (at most one a second of wall time): attitude
(quaternion, yaw / pitch / roll), gyro bias per axis in deg/h with 1 sigma, attitude sigma, update
latency p50 / p99, messages per second, the magnetometer residual (measured minus predicted body
field, nT, latest epoch), observability (weakest-axis sigma; "UNOBSERVABLE" above 10 deg) and the
error against truth when the stream has truth.

How to open it in Foxglove
--------------------------
Start ``fusion live --foxglove`` (the server binds to 127.0.0.1:8765; ``--host`` / ``--port`` change
it). In the Foxglove app: "Open connection" -> "Foxglove WebSocket" -> ``ws://127.0.0.1:8765`` ->
Open, then "Layouts -> Import from file" with ``fusion layout``'s file (``examples/satfusion-layout.json``):
the same layout opens a fused file and a ``--record`` file, because the stream publishes the fused file's
topics with the same names, ROS 2 types and bytes (``logs.writer.fused_messages``). The 3D panel follows
the reference frame (``eci`` for an orbit, ``ned`` or ``enu`` on the ground): ``body`` is the estimate
and ``body_truth`` the truth (when the stream has it), both on ``/tf``.

Topics (log time = the stream's stamp, ns since the epoch), one message each per update:

- ``/tf`` tf2_msgs/TFMessage ``<frame>`` -> ``body`` (q_ref_body) and, with truth, ``<frame>`` -> ``body_truth``;
- ``/fusion/imu``, ``/fusion/gyro_bias``, ``/fusion/gyro_bias_sigma`` (rad/s, body),
  ``/fusion/attitude_sigma_ref`` (rad, reference axes): as in a fused file (README, the log contract);
- ``/fusion/mag_residual`` satfusion_msgs/MagResidual: residual_tesla, norm_tesla, normalized (the update's
  latest magnetometer epoch: measured minus the filter's gyro-propagated prediction, body axes);
- with truth: ``/fusion/attitude_error`` satfusion_msgs/AttitudeError (rotation_vector_rad about the
  reference axes, angle_rad, angle_deg) and ``/truth/gyro_bias`` Vector3Stamped (rad/s, body);
- the stream's own, JSON: ``/fusion/attitude_sigma`` {x,y,z}_deg (about the reference axes), weakest_deg,
  unobservable; ``/fusion/latency`` update_ms, p50_ms, p99_ms, behind_s.
"""
from __future__ import annotations

import argparse
import math
import os
import queue
import signal
import sys
import threading
import time
import warnings
from collections import deque
from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np

from fusion.errors import ConfigError, EstimationError
from fusion.units import DEG2RAD, DEG_H_PER_RAD_S, NT_PER_T, RAD2DEG

LIVE_ESTIMATORS = ("fixed-lag", "isam2")
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
BLOCK_S = 60.0                   # source block length (stream seconds)
PLAIN_EVERY_S = 10.0             # plain status line every 10 s of stream time ...
PLAIN_MIN_WALL_S = 1.0           # ... but at most one a second of wall time
TTY_REFRESH_S = 0.25             # rich dashboard refresh
LATE_MESSAGE_S = 0.1             # a message delivered later than this after its due time is late
BEHIND_WARN_S = 0.5              # say "behind" when the stream is this far behind its schedule
BEHIND_CLEAR_S = 0.1
MAX_STEP_NS = 1_000_000_000      # --speed max: stream delivered per loop iteration
MAX_SLEEP_S = 0.05               # the loop wakes at least this often (signals, dashboard)
UNOBSERVABLE_SIGMA_DEG = 10.0    # same threshold as fusion.metrics
TOPIC_TF = "/tf"
BODY_FRAME = "body"
TRUTH_BODY_FRAME = "body_truth"
# the fused file's topics (logs.writer.FUSED_SCHEMAS: same names, types and bytes) and two of the stream's own
FOXGLOVE_TOPICS = (TOPIC_TF, "/fusion/imu", "/fusion/gyro_bias", "/fusion/gyro_bias_sigma", "/fusion/attitude_sigma_ref",
                   "/fusion/mag_residual", "/fusion/attitude_sigma", "/fusion/latency")
FOXGLOVE_TRUTH_TOPICS = ("/fusion/attitude_error", "/truth/gyro_bias")


# ----------------------------------------------------------------------------- a windowed array

class _Tail:
    """An append-only array addressed by GLOBAL row index that forgets its oldest rows on request.

    ``t[i]`` and ``t[i:j]`` take global indices (what the graph builder computes from keyframe
    numbers); asking for a forgotten or a future row raises IndexError instead of returning a wrong
    one. Rows live in a buffer that is compacted when it fills, so memory stays ~2x the rows kept.
    Slices are views; kept rows are never overwritten.
    """

    def __init__(self, row_shape=(), dtype=np.float64):
        self._row_shape = tuple(row_shape)
        self._buf = np.empty((256,) + self._row_shape, dtype=dtype)
        self._lo = 0            # buffer position of global row ``base``
        self._n = 0             # rows kept
        self.base = 0           # global index of the oldest kept row

    @property
    def end(self) -> int:
        """One past the newest global row."""
        return self.base + self._n

    def append(self, rows) -> None:
        rows = np.asarray(rows, dtype=self._buf.dtype).reshape((-1,) + self._row_shape)
        m = len(rows)
        if m == 0:
            return
        if self._lo + self._n + m > len(self._buf):
            new = np.empty((max(256, 2 * (self._n + m)),) + self._row_shape, dtype=self._buf.dtype)
            new[:self._n] = self._buf[self._lo:self._lo + self._n]
            self._buf, self._lo = new, 0
        self._buf[self._lo + self._n:self._lo + self._n + m] = rows
        self._n += m

    def drop_before(self, g: int) -> None:
        """Forget the rows with global index < g."""
        k = min(max(int(g) - self.base, 0), self._n)
        self._lo += k
        self._n -= k
        self.base += k

    def array(self) -> np.ndarray:
        """The kept rows (global rows base .. end-1) as a view."""
        return self._buf[self._lo:self._lo + self._n]

    def __getitem__(self, idx):
        if isinstance(idx, slice):
            if idx.step not in (None, 1):
                raise IndexError(f"_Tail slices take step 1, got {idx.step}")
            start = self.base if idx.start is None else int(idx.start)
            stop = self.end if idx.stop is None else int(idx.stop)
            if start < self.base or stop > self.end or start > stop:
                raise IndexError(f"rows [{start}, {stop}) outside the kept rows [{self.base}, {self.end})")
            return self._buf[self._lo + start - self.base:self._lo + stop - self.base]
        g = int(idx)
        if not self.base <= g < self.end:
            raise IndexError(f"row {g} outside the kept rows [{self.base}, {self.end})")
        return self._buf[self._lo + g - self.base]


def _increasing_mask(t_ns: np.ndarray, last_ns: Optional[int]) -> np.ndarray:
    """Rows whose stamp is above every earlier stamp (and above ``last_ns``)."""
    if len(t_ns) == 0:
        return np.zeros(0, dtype=bool)
    floor = np.iinfo(np.int64).min if last_ns is None else last_ns
    prev = np.maximum.accumulate(np.concatenate([[floor], t_ns[:-1]]))
    prev = np.maximum(prev, floor)
    return t_ns > prev


# ----------------------------------------------------------------------------- the streaming problem

class StreamProblem:
    """``fusion.estimators.graph.Problem`` for a stream: rows arrive at the front, old ones are forgotten.

    Same rows as ``graph.build_problem`` gives for the data received so far: gyro rows with NaN dropped
    and stamps moved back by ``gyro_delay_s``; keyframes every ``step`` gyro samples from the first
    (``step`` is fixed at the alignment, from the median gyro period of the buffer); magnetometer samples
    with NaN or stamped before the first keyframe dropped; ``mag_slices[j]`` = index of the first sample
    attached to keyframe j (samples in (t_j-1, t_j]). Keyframe j is cut once gyro sample j*step and every
    message stamped before it have arrived (``cut_keyframes`` after each delivery). Arrays are ``_Tail``
    objects indexed globally, so ``GraphBuilder`` and ``IncrementalGraph`` use this object unchanged;
    the scalar fields and counters come from ``build_problem`` on the buffer (``adopt``).
    """

    def __init__(self, config):
        self.config = config
        self.delay_ns = int(round(config.gyro_delay_s * 1e9))
        self.gyro_t_ns = _Tail((), np.int64)       # delayed stamps (build_problem's gyro_t)
        self.omega = _Tail((3,))
        self.accel: Optional[_Tail] = None
        self.mag_t_ns = _Tail((), np.int64)
        self.b_body_T = _Tail((3,))
        self.b_ref_T = _Tail((3,))
        self.kf_t_ns = _Tail((), np.int64)
        self.kf_gyro_idx = _Tail((), np.int64)
        self.mag_slices = _Tail((), np.int64)
        self.step: Optional[int] = None
        self.t0_ns: Optional[int] = None
        self.closed = False
        self._last_gyro_raw: Optional[int] = None
        self._last_mag: Optional[int] = None
        self._early_mag: list = []                 # magnetometer rows before the first gyro sample
        self.counts = {"gyro_samples": 0, "gyro_nan_dropped": 0, "mag_samples": 0, "gyro_out_of_order": 0,
                       "mag_out_of_order": 0, "mag_nan_skipped": 0, "mag_outside_gyro_span": 0, "mag_gated": 0,
                       "mag_magnitude_gate_reopened": 0}
        # the magnitude gate of build_problem cannot use a whole-log median here: its causal twin
        from fusion.estimators.gates import CausalMagnitudeGate
        self.mag_gate = CausalMagnitudeGate(getattr(config, "mag_gate_fraction", 0.0))

    # -- what GraphBuilder / IncrementalGraph read -----------------------------------------------
    @property
    def n_keyframes(self) -> int:
        return self.kf_t_ns.end

    def t_s(self, k: int) -> float:
        return (int(self.kf_t_ns[k]) - self.t0_ns) * 1e-9

    # -- input -----------------------------------------------------------------------------------
    def add_gyro(self, t_raw_ns: np.ndarray, omega_body_rad_s: np.ndarray, accel_body_m_s2=None) -> None:
        if self.closed or len(t_raw_ns) == 0:
            return
        t_raw_ns = np.asarray(t_raw_ns, dtype=np.int64)
        omega_body_rad_s = np.asarray(omega_body_rad_s)
        finite = np.all(np.isfinite(omega_body_rad_s), axis=1)     # NaN rows: dropped, the previous held
        self.counts["gyro_nan_dropped"] += int((~finite).sum())
        keep = np.zeros(len(t_raw_ns), dtype=bool)
        keep[finite] = _increasing_mask(t_raw_ns[finite], self._last_gyro_raw)
        self.counts["gyro_out_of_order"] += int((finite & ~keep).sum())
        if not keep.any():
            return
        t = t_raw_ns[keep]
        self._last_gyro_raw = int(t[-1])
        first = self.gyro_t_ns.end == 0
        if first and accel_body_m_s2 is not None:
            self.accel = _Tail((3,))
        self.gyro_t_ns.append(t - np.int64(self.delay_ns))
        self.omega.append(omega_body_rad_s[keep])
        if self.accel is not None:
            self.accel.append(np.full((len(t), 3), np.nan) if accel_body_m_s2 is None
                              else np.asarray(accel_body_m_s2)[keep])
        self.counts["gyro_samples"] += len(t)
        if first:
            self.t0_ns = int(self.gyro_t_ns[0])
            early, self._early_mag = self._early_mag, []
            for rows in early:
                self._append_mag(*rows)

    def add_mag(self, t_ns: np.ndarray, b_body_T: np.ndarray, b_ref_T: np.ndarray) -> None:
        if self.closed or len(t_ns) == 0:
            return
        t_ns = np.asarray(t_ns, dtype=np.int64)
        keep = _increasing_mask(t_ns, self._last_mag)
        self.counts["mag_out_of_order"] += int((~keep).sum())
        if not keep.any():
            return
        t, b, r = t_ns[keep], np.asarray(b_body_T)[keep], np.asarray(b_ref_T)[keep]
        self._last_mag = int(t[-1])
        self.counts["mag_samples"] += len(t)
        finite = np.all(np.isfinite(b), axis=1)
        self.counts["mag_nan_skipped"] += int((~finite).sum())
        t, b, r = t[finite], b[finite], r[finite]
        if self.t0_ns is None:
            # the first gyro stamp will be >= these stamps, so t_0 >= newest - delay: older rows can only be
            # dropped later (outside the gyro span); keep the buffer bounded
            self._early_mag.append((t, b, r))
            t_all = np.concatenate([e[0] for e in self._early_mag])
            keep = t_all >= t_all[-1] - self.delay_ns
            if not keep.all():
                self.counts["mag_outside_gyro_span"] += int((~keep).sum())
                b_all = np.concatenate([e[1] for e in self._early_mag])
                r_all = np.concatenate([e[2] for e in self._early_mag])
                self._early_mag = [(t_all[keep], b_all[keep], r_all[keep])]
            return
        self._append_mag(t, b, r)

    def _append_mag(self, t, b, r) -> None:
        inside = t >= self.t0_ns
        self.counts["mag_outside_gyro_span"] += int((~inside).sum())
        t, b, r = t[inside], b[inside], r[inside]
        keep = self.mag_gate.keep(t, b, r)          # magnitude gate, sample by sample (estimators/gates.py)
        self.counts["mag_gated"] += int((~keep).sum())
        self.counts["mag_magnitude_gate_reopened"] = self.mag_gate.reopened
        self.mag_t_ns.append(t[keep])
        self.b_body_T.append(b[keep])
        self.b_ref_T.append(r[keep])

    # -- keyframes -------------------------------------------------------------------------------
    def start_keyframes(self, step: int) -> None:
        """Fix the keyframe spacing (in gyro samples) and cut the buffer into keyframes."""
        self.step = int(step)
        self.mag_slices.append([0])
        self.cut_keyframes()

    def cut_keyframes(self) -> None:
        """Close every keyframe whose gyro sample has arrived. Call it after BOTH sensors' rows of a delivery
        are in: the magnetometer samples of (t_j-1, t_j] may arrive in the same delivery as gyro sample j*step."""
        if self.step is None or self.closed:
            return
        j, last = self.kf_t_ns.end, self.gyro_t_ns.end - 1
        if j * self.step > last:
            return
        self._add_keyframes(np.arange(j * self.step, last + 1, self.step, dtype=np.int64))

    def _add_keyframes(self, gyro_idx: np.ndarray) -> None:
        t = np.array([self.gyro_t_ns[i] for i in gyro_idx], dtype=np.int64)
        self.kf_gyro_idx.append(gyro_idx)
        self.kf_t_ns.append(t)
        # samples with stamp <= t_j belong to keyframes <= j (build_problem's searchsorted 'left')
        self.mag_slices.append(self.mag_t_ns.base + np.searchsorted(self.mag_t_ns.array(), t, side="right"))

    def close_last_keyframe(self) -> None:
        """End of stream: the last gyro sample closes a final (shorter) keyframe, as in build_problem."""
        self.closed = True
        if self.step is None or self.gyro_t_ns.end == 0:
            return
        last = self.gyro_t_ns.end - 1
        if self.kf_gyro_idx.end == 0 or int(self.kf_gyro_idx[self.kf_gyro_idx.end - 1]) != last:
            self._add_keyframes(np.array([last], dtype=np.int64))
        attached = int(self.mag_slices[self.mag_slices.end - 1])
        self.counts["mag_outside_gyro_span"] += self.mag_t_ns.end - attached

    def forget_before(self, k: int) -> None:
        """Forget what no interval >= k needs: keyframes < k, their magnetometer samples, and gyro samples
        before keyframe k (less 16, for the heading model's 10-sample accelerometer window)."""
        self.kf_t_ns.drop_before(k)
        self.mag_slices.drop_before(k)
        i = int(self.kf_gyro_idx[k]) - 16
        self.kf_gyro_idx.drop_before(k)
        for tail in (self.gyro_t_ns, self.omega, self.accel):
            if tail is not None:
                tail.drop_before(i)
        m = int(self.mag_slices[k])
        for tail in (self.mag_t_ns, self.b_body_T, self.b_ref_T):
            tail.drop_before(m)

    # -- alignment -------------------------------------------------------------------------------
    def n_mag_inside(self) -> int:
        """Kept magnetometer samples not after the newest gyro sample (build_problem's 'inside')."""
        if self.gyro_t_ns.end == 0:
            return 0
        return int(np.searchsorted(self.mag_t_ns.array(), self.gyro_t_ns[self.gyro_t_ns.end - 1], side="right"))

    def snapshot(self, position):
        """The buffer (nothing forgotten yet) through ``graph.build_problem``: the batch Problem of the
        data so far (what ``graph.align`` reads) and its Measurements. ``position`` supplies the site,
        orbit or GNSS track of the reference field."""
        from fusion.estimators.problem import build_problem
        from fusion.types import Measurements
        if self.gyro_t_ns.base != 0 or self.mag_t_ns.base != 0:
            raise EstimationError("live: the alignment snapshot needs the whole buffer, rows were forgotten")
        meas = Measurements(
            gyro_t_ns=self.gyro_t_ns.array() + np.int64(self.delay_ns), omega_body_rad_s=self.omega.array().copy(),
            mag_t_ns=self.mag_t_ns.array().copy(), b_body_T=self.b_body_T.array().copy(),
            accel_body_m_s2=None if self.accel is None else self.accel.array().copy(),
            site=getattr(position, "site", None), orbit=getattr(position, "orbit", None),
            gnss=getattr(position, "gnss", None), source=getattr(position, "source", "") or "live stream")
        return build_problem(meas, self.config), meas

    def adopt(self, snap) -> None:
        """Take from the buffer's batch Problem what the graph builder reads beyond the rows: fields this
        object lacks (e.g. the gravity gate's |g|, warnings) and the counters it increments."""
        import dataclasses
        for f in dataclasses.fields(snap):
            if not hasattr(self, f.name):
                setattr(self, f.name, getattr(snap, f.name))
        for key, value in snap.counts.items():
            self.counts.setdefault(key, value)


# ----------------------------------------------------------------------------- the live estimator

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
        self.estimator = estimator
        self.prob = StreamProblem(self.config)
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

    def add(self, gyro_t_ns, omega_body_rad_s, accel_body_m_s2, mag_t_ns, b_body_T, b_ref_T) -> None:
        """The messages of one delivery (every message stamped up to some time): gyro rows first (the first
        sets t_0), then the magnetometer rows, then the keyframes they complete."""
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
                          m[mb], sl(b_body_T, mb), sl(b_ref_T, mb))
            self._pending = [(g[i:], sl(omega_body_rad_s, slice(i, None)), sl(accel_body_m_s2, slice(i, None)),
                              m[ma], sl(b_body_T, ma), sl(b_ref_T, ma))]
            self._gap_s = (t_after - t_before) * 1e-9
            self._gap_at_ns = t_before
            return
        self._add_now(gyro_t_ns, omega_body_rad_s, accel_body_m_s2, mag_t_ns, b_body_T, b_ref_T)

    def _add_now(self, gyro_t_ns, omega_body_rad_s, accel_body_m_s2, mag_t_ns, b_body_T, b_ref_T) -> None:
        if len(gyro_t_ns):
            self._last_gyro_raw_ns = int(np.max(gyro_t_ns)) if self._last_gyro_raw_ns is None \
                else max(self._last_gyro_raw_ns, int(np.max(gyro_t_ns)))
        self.prob.add_gyro(gyro_t_ns, omega_body_rad_s, accel_body_m_s2)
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
        prev = np.concatenate([[self._last_gyro_raw_ns], g[:-1]]) if self._last_gyro_raw_ns is not None else None
        if prev is None:
            steps = np.diff(g)
            idx = np.nonzero(steps > thr_ns)[0]
            return int(idx[0]) + 1 if len(idx) else None
        idx = np.nonzero((g - prev) > thr_ns)[0]
        return int(idx[0]) if len(idx) else None

    def _restart(self) -> None:
        """A new segment after a gyro gap: new StreamProblem and alignment, the bias carried over."""
        self._counts_before = self.counts            # the totals so far; the new segment counts from zero
        self.gap_restarts += 1
        self.warnings.append(f"live: gyro gap of {self._gap_s:.1f} s at stream time "
                             f"{(self._gap_at_ns - (self.prob.t0_ns or self._gap_at_ns)) * 1e-9:.1f} s of the "
                             f"segment: the attitude restarts from a new alignment, the bias is kept")
        self.prob = StreamProblem(self.config)
        self.loop = None
        self.alignment = None
        self._next_k = 0
        self._checked_at = (-1, -1)
        self._gyro_period_ns = None
        self._last_gyro_raw_ns = None              # the gap is behind: the new segment starts after it
        pending, self._pending = self._pending, None
        for item in pending:
            self.add(*item)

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
        """True once the buffer holds everything ``graph.align`` reads from the full log (its selection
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
        return self._collect(0, t_start)

    def _step(self) -> Update:
        t_start = time.perf_counter()
        k = self._next_k
        self.loop.step(k)                      # always an update: keyframes_per_update == 1
        self._next_k = k + 1
        return self._collect(k + 1, t_start)

    def _collect(self, j: int, t_start: float) -> Update:
        from scipy.spatial.transform import Rotation

        from fusion import frames
        L = self.loop
        R, b, P, Pb, solver_s = L.filt_R[-1], L.filt_b[-1], L.filt_P[-1], L.filt_Pb[-1], L.latency_s[-1]
        for lst in (L.filt_k, L.filt_R, L.filt_b, L.filt_P, L.filt_Pb, L.latency_s):
            lst.clear()                         # bounded memory: the session keeps what it needs
        latency_s = time.perf_counter() - t_start
        # bookkeeping below is outside the measured latency
        p = self.prob
        q = frames.rotation_to_quat_wxyz(Rotation.from_matrix(np.asarray(R)[None]))[0]
        omega = p.omega[p.kf_gyro_idx[j]] - b
        s0, s1 = int(p.mag_slices[j]), int(p.mag_slices[j + 1])
        mag = self._mag_prediction(j, s1 - 1, np.asarray(R), b) if s1 > s0 else (None, None, None)
        self._carry = (np.asarray(b, float).copy(), np.asarray(Pb, float).copy(), int(p.kf_t_ns[j]))
        upd = Update(k=j, t_ns=int(p.kf_t_ns[j]), data_t_ns=int(p.kf_t_ns[j]) + p.delay_ns,
                     R_ref_body=np.asarray(R), q_ref_body_wxyz=q, gyro_bias_body_rad_s=np.asarray(b),
                     cov_att_ref_rad2=np.asarray(P), cov_bias_rad2_s2=np.asarray(Pb), omega_body_rad_s=omega,
                     latency_s=latency_s, solver_latency_s=float(solver_s), n_mag=s1 - s0,
                     mag_t_ns=mag[0], b_meas_body_T=mag[1], b_pred_body_T=mag[2])
        if j >= 1:
            p.forget_before(j)
        return upd

    def _mag_prediction(self, j: int, m: int, R_ref_body: np.ndarray, bias: np.ndarray):
        """Measured and predicted body field at magnetometer sample m (attached to keyframe j):
        b_pred(t_m) = DeltaR(t_m -> t_j) R_ref_body(t_j)^T b_ref(t_m), the gyro's partial rotation as
        in GraphBuilder.add_mag_factors (to_end maps body(t_m) vectors into body(t_j))."""
        from factors import gyro
        p = self.prob
        t_m, t_j = int(p.mag_t_ns[m]), int(p.kf_t_ns[j])
        b_meas = np.array(p.b_body_T[m])
        b_pred_kf = R_ref_body.T @ p.b_ref_T[m]
        if j == 0 or t_m >= t_j:
            return t_m, b_meas, b_pred_kf
        i0, i1 = int(p.kf_gyro_idx[j - 1]), int(p.kf_gyro_idx[j])
        a = max(i0, i0 + int(np.searchsorted(p.gyro_t_ns[i0:i1], t_m, side="right")) - 1)
        dR = gyro.partial_rotations(p.omega[a:i1], p.gyro_t_ns[a:i1], t_j, np.array([t_m, t_j], dtype=np.int64), bias)
        to_end = dR[1].T @ dR[0]
        return t_m, b_meas, to_end.T @ b_pred_kf


# ----------------------------------------------------------------------------- sources

@dataclass
class Block:
    """A slab of stream covering stamps [t_start_ns, t_end_ns); truth may reach one sample past it."""

    t_start_ns: int
    t_end_ns: int
    gyro_t_ns: np.ndarray                       # (N,) raw stamps
    omega_body_rad_s: np.ndarray                # (N, 3)
    mag_t_ns: np.ndarray                        # (M,)
    b_body_T: np.ndarray                        # (M, 3)
    accel_body_m_s2: Optional[np.ndarray] = None
    b_ref_T: Optional[np.ndarray] = None        # (M, 3) IGRF reference, filled by the session
    truth_t_ns: Optional[np.ndarray] = None
    truth_q_ref_body_wxyz: Optional[np.ndarray] = None
    truth_bias_t_ns: Optional[np.ndarray] = None
    truth_bias_body_rad_s: Optional[np.ndarray] = None


def truth_slice(t_ns: np.ndarray, a_ns: int, b_ns: int) -> slice:
    """Truth samples for the block [a, b): those inside and one either side (interpolation at the edges)."""
    lo, hi = np.searchsorted(t_ns, [a_ns, b_ns], side="left")
    return slice(max(int(lo) - 1, 0), int(hi) + 1)


class LogReplay:
    """A log's Measurements handed over in blocks of ``block_s`` seconds of stamps (in memory;
    ``fusion live LOG`` uses ``fusion.replay.StreamReplay``, the same blocks read from disk)."""

    is_log = True

    def __init__(self, meas, frame: str, block_s: float = BLOCK_S):
        self.meas = meas
        self.position = meas                    # for the reference field (gnss / orbit / site)
        self.block_ns = int(block_s * 1e9)
        tr = meas.truth
        self.has_truth = tr is not None and tr.frame == frame
        self.description = f"{meas.source}"
        stamps = [a[i] for a in (meas.gyro_t_ns, meas.mag_t_ns) if len(a) for i in (0, -1)]
        if not stamps:
            raise EstimationError(f"{meas.source}: expected gyro and magnetometer samples, got none")
        self.t_first_ns, self.t_last_ns = int(min(stamps)), int(max(stamps))

    def blocks(self) -> Iterator[Block]:
        m, tr = self.meas, self.meas.truth if self.has_truth else None
        a = self.t_first_ns
        while a <= self.t_last_ns:
            b = a + self.block_ns
            g = slice(*np.searchsorted(m.gyro_t_ns, [a, b], side="left"))
            s = slice(*np.searchsorted(m.mag_t_ns, [a, b], side="left"))
            blk = Block(a, b, m.gyro_t_ns[g], m.omega_body_rad_s[g], m.mag_t_ns[s], m.b_body_T[s],
                        accel_body_m_s2=None if m.accel_body_m_s2 is None else m.accel_body_m_s2[g])
            if tr is not None:
                sl = truth_slice(tr.attitude_t_ns, a, b)
                blk.truth_t_ns, blk.truth_q_ref_body_wxyz = tr.attitude_t_ns[sl], tr.q_ref_body_wxyz[sl]
                if tr.bias_t_ns is not None:
                    sl = truth_slice(tr.bias_t_ns, a, b)
                    blk.truth_bias_t_ns, blk.truth_bias_body_rad_s = tr.bias_t_ns[sl], tr.gyro_bias_body_rad_s[sl]
            yield blk
            a = b


class _StreamingGyro:
    """``fusion.simulate.profiles.gyro_measure``'s model with its state carried across blocks: the
    bias random walk, the Butterworth low-pass (started at rest on the first sample) and the
    quantiser. Same random draws in the same order (bias, then noise children of ``rng``)."""

    def __init__(self, profile, rate_hz: float, rng: np.random.Generator):
        from scipy import signal
        self.p = profile
        self.rng_bias, self.rng_noise = rng.spawn(2)
        self.bias = profile.turn_on_bias_body_rad_s + profile.turn_on_bias_sigma_rad_s * self.rng_bias.standard_normal(3)
        self.sigma_white_rad_s = profile.white_noise_sigma_rad_s(rate_hz)
        self.last_t_ns: Optional[int] = None
        self.ba = None
        if profile.lowpass_hz is not None:
            if not profile.lowpass_hz < 0.45 * rate_hz:
                raise ConfigError(f"gyro profile {profile.name!r}: low-pass at {profile.lowpass_hz} Hz needs a sample "
                                  f"rate above {profile.lowpass_hz / 0.45:.3g} Hz, got {rate_hz:.6g} Hz")
            self.ba = signal.butter(int(profile.lowpass_order), profile.lowpass_hz, btype="low", fs=rate_hz)
        self.zi = None

    def measure(self, t_ns: np.ndarray, omega_true_body_rad_s: np.ndarray):
        from scipy import signal

        from fusion.simulate.profiles import _digitise
        p, n = self.p, len(t_ns)
        if self.last_t_ns is None:
            dt_s = np.diff(t_ns) * 1e-9
            steps = self.rng_bias.standard_normal((n - 1, 3)) * (p.bias_rw_rad_s2_sqrt_hz * np.sqrt(dt_s))[:, None]
            bias = np.vstack([self.bias, self.bias + np.cumsum(steps, axis=0)])
        else:
            dt_s = np.diff(np.concatenate([[self.last_t_ns], t_ns])) * 1e-9
            steps = self.rng_bias.standard_normal((n, 3)) * (p.bias_rw_rad_s2_sqrt_hz * np.sqrt(dt_s))[:, None]
            bias = self.bias + np.cumsum(steps, axis=0)
        self.bias, self.last_t_ns = bias[-1].copy(), int(t_ns[-1])
        raw = omega_true_body_rad_s + bias + self.rng_noise.standard_normal((n, 3)) * self.sigma_white_rad_s
        if self.ba is not None:
            b, a = self.ba
            if self.zi is None:
                self.zi = signal.lfilter_zi(b, a)[:, None] * raw[0][None, :]
            raw, self.zi = signal.lfilter(b, a, raw, axis=0, zi=self.zi)
        meas, _ = _digitise(raw, p.quantize, p.lsb_rad_s, p.bits, p.range_rad_s)
        return meas, bias


class OrbitStream:
    """The simulator's ``orbit`` scenario as an endless stream, in blocks of ``block_s`` seconds.

    Same initial conditions, turn-on bias and sensor models as ``simulate('orbit', seed=seed)``
    (``fusion.simulate.scenarios``); the rigid body is integrated block by block from the state at the
    end of the previous block (Euler's equations with the gravity-gradient torque), and the gyro's bias
    random walk and low-pass state carry over. Truth at the magnetometer epochs (and at each block's
    end). Memory: one block at a time.
    """

    def __init__(self, seed: int = 0, *, block_s: float = BLOCK_S, gyro_rate_hz: float = 100.0,
                 mag_rate_hz: float = 10.0, gyro_profile="mpu6050", mag_profile="hmc5883l"):
        from fusion.simulate import dynamics as dyn
        from fusion.simulate.scenarios import TUMBLE_RATE_RANGE_DEG_S, scenario_config
        from fusion.types import Measurements
        if not block_s > 0:
            raise ConfigError(f"block_s: expected > 0 s, got {block_s!r}")
        self.cfg = scenario_config("orbit", duration_s=block_s, seed=seed, gyro_rate_hz=gyro_rate_hz,
                                   mag_rate_hz=mag_rate_hz, gyro_profile=gyro_profile, mag_profile=mag_profile)
        self.block_s = float(block_s)
        init, rng_gyro, self._rng_mag, _ = (np.random.default_rng(c) for c in np.random.SeedSequence(seed).spawn(4))
        self._q0 = dyn.random_quat_wxyz(init)
        axis = dyn.random_unit_vector(init)
        self._w0 = axis * init.uniform(*TUMBLE_RATE_RANGE_DEG_S) * DEG2RAD
        self._gyro = _StreamingGyro(self.cfg.gyro_profile, self.cfg.gyro_rate_hz, rng_gyro)
        self.has_truth = True
        self.description = f"simulated orbit (seed {seed}, {gyro_rate_hz:g} Hz gyro, {mag_rate_hz:g} Hz magnetometer)"
        # what the estimator configuration and the reference field need: rates, profiles, the orbit
        g_t = self._times(0.0, 2.0, self.cfg.gyro_rate_hz)
        m_t = self._times(0.0, 2.0, self.cfg.mag_rate_hz)
        self.position = Measurements(gyro_t_ns=g_t, omega_body_rad_s=np.zeros((len(g_t), 3)), mag_t_ns=m_t,
                                     b_body_T=np.full((len(m_t), 3), np.nan), orbit=self.cfg.tle,
                                     source=self.description,
                                     sensor_profile={"gyro": self.cfg.gyro_profile.name,
                                                     "mag": self.cfg.mag_profile.name})

    def _times(self, a_s: float, b_s: float, rate_hz: float) -> np.ndarray:
        """Sample stamps in [a_s, b_s) on the simulator's grid start + round(k * 1e9 / rate)."""
        k0 = int(math.ceil(a_s * rate_hz - 1e-9))
        k1 = int(math.ceil(b_s * rate_hz - 1e-9))
        k = np.arange(k0, k1, dtype=np.int64)
        return np.int64(self.cfg.start_t_ns) + np.rint(k * (1e9 / rate_hz)).astype(np.int64)

    def blocks(self) -> Iterator[Block]:
        from fusion import field
        from fusion.simulate import dynamics as dyn
        from fusion.simulate.profiles import mag_measure
        from fusion.simulate.scenarios import CUBESAT_3U, ORBIT_KNOT_STEP_S
        cfg, tle, start = self.cfg, self.cfg.tle, self.cfg.start_t_ns
        q, w = self._q0, self._w0
        i = 0
        while True:
            a_s, b_s = i * self.block_s, (i + 1) * self.block_s
            knots_s = np.arange(a_s, b_s + 2.0 * ORBIT_KNOT_STEP_S, ORBIT_KNOT_STEP_S)
            r_k, v_k = field.orbit_eci(tle, start + np.rint(knots_s * 1e9).astype(np.int64))
            torque = dyn.GravityGradientTorque(CUBESAT_3U, dyn.HermitePosition(a_s, ORBIT_KNOT_STEP_S, r_k, v_k))
            traj = dyn.propagate_rigid_body(CUBESAT_3U, q, w, b_s, torque=torque, t_start_s=a_s)
            gyro_t = self._times(a_s, b_s, cfg.gyro_rate_hz)
            mag_t = self._times(a_s, b_s, cfg.mag_rate_hz)

            def ts(t_ns):
                return (t_ns - start) * 1e-9

            omega_meas, bias_true = self._gyro.measure(gyro_t, traj.omega_body_rad_s(ts(gyro_t)))
            q_mag = traj.q_ref_body_wxyz(ts(mag_t))
            r_eci_m, _ = field.orbit_eci(tle, mag_t)
            b_true_ref_T = field.field_eci_T(mag_t, r_eci_m)
            b_true_body_T = np.einsum("nji,nj->ni", dyn.quat_wxyz_to_matrix(q_mag), b_true_ref_T)
            b_meas_T, _ = mag_measure(cfg.mag_profile, b_true_body_T, self._rng_mag)
            t_end_ns = start + int(round(b_s * 1e9))
            truth_t = np.append(mag_t, np.int64(t_end_ns))
            q_truth = np.vstack([q_mag, traj.q_ref_body_wxyz(ts(truth_t[-1:]))])
            tg, tq = (gyro_t - start).astype(float), (truth_t - start).astype(float)
            bias_truth = np.stack([np.interp(tq, tg, bias_true[:, j]) for j in range(3)], axis=-1)
            q = traj.q_ref_body_wxyz(np.array([b_s]))[0]
            w = traj.omega_body_rad_s(np.array([b_s]))[0]
            yield Block(start + int(round(a_s * 1e9)), t_end_ns, gyro_t, omega_meas, mag_t, b_meas_T,
                        truth_t_ns=truth_t, truth_q_ref_body_wxyz=q_truth, truth_bias_t_ns=truth_t,
                        truth_bias_body_rad_s=bias_truth)
            i += 1


def _with_reference(blocks: Iterator[Block], position, config) -> Iterator[Block]:
    """Attach the IGRF reference at each block's magnetometer epochs (ahead of delivery), with
    ``config.declination_deg`` applied as ``graph.build_problem`` does (sample by sample)."""
    from fusion import field
    from fusion.estimators.problem import with_declination
    declination = getattr(config, "declination_deg", None)
    for blk in blocks:
        if config.ref_field_T is None and blk.b_ref_T is not None:   # the source knows it (fusion.live_serial)
            yield blk
            continue
        if not len(blk.mag_t_ns):
            b_ref = np.zeros((0, 3))
        elif config.ref_field_T is not None:        # the local field on the ground, as build_problem uses it
            b_ref = np.tile(np.asarray(config.ref_field_T, dtype=float), (len(blk.mag_t_ns), 1))
        else:
            b_ref = field.reference_field_T(position, config.frame, blk.mag_t_ns)
        if declination is not None and len(b_ref):
            b_ref = with_declination(b_ref, config.frame, declination)
        blk.b_ref_T = b_ref
        yield blk



_END = object()


class _Prefetch:
    """Runs a block generator one or two blocks ahead in a daemon thread (bounded queue)."""

    def __init__(self, blocks: Iterator[Block], depth: int = 2):
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(blocks,), name="fusion-live-source", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._done.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self, blocks) -> None:
        try:
            for blk in blocks:
                if not self._put(blk):
                    return
            self._put(_END)
        except BaseException as exc:        # handed to the consumer, raised there
            self._put(exc)

    def get(self, give_up) -> object:
        """The next block, None at the end; ``_END`` is never returned. ``give_up()`` True: returns
        ``_END`` while waiting (a stop was requested)."""
        while True:
            try:
                item = self._q.get(timeout=0.1)
            except queue.Empty:
                if give_up():
                    return _END
                continue
            if isinstance(item, BaseException):
                raise item
            return None if item is _END else item

    def close(self) -> None:
        self._done.set()
        self._thread.join(timeout=10.0)


class _TruthWindow:
    """Truth of the last two blocks, interpolated at keyframe times (slerp; linear for the bias)."""

    def __init__(self):
        self._att: deque = deque(maxlen=2)
        self._bias: deque = deque(maxlen=2)
        self._cache = None

    def push(self, blk: Block) -> None:
        if blk.truth_t_ns is not None and len(blk.truth_t_ns):
            self._att.append((blk.truth_t_ns, blk.truth_q_ref_body_wxyz))
        if blk.truth_bias_t_ns is not None and len(blk.truth_bias_t_ns):
            self._bias.append((blk.truth_bias_t_ns, blk.truth_bias_body_rad_s))
        self._cache = None

    @staticmethod
    def _joined(parts):
        if not parts:
            return None
        t = np.concatenate([p[0] for p in parts])
        x = np.concatenate([p[1] for p in parts])
        keep = _increasing_mask(t, None)
        return t[keep], x[keep]

    def at(self, t_ns: int):
        """(R_ref_body_true (3, 3) or None, bias_true (3,) or None) at t_ns."""
        from scipy.spatial.transform import Rotation

        from fusion import frames
        if self._cache is None:
            self._cache = (self._joined(list(self._att)), self._joined(list(self._bias)))
        att, bias = self._cache
        R_true = b_true = None
        if att is not None:
            tt, q = att
            i = int(np.clip(np.searchsorted(tt, t_ns, side="right") - 1, 0, len(tt) - 1))
            r0 = frames.quat_wxyz_to_rotation(q[i])
            if i + 1 < len(tt) and tt[i] <= t_ns:
                frac = min((t_ns - int(tt[i])) / float(int(tt[i + 1]) - int(tt[i])), 1.0)
                dr = (r0.inv() * frames.quat_wxyz_to_rotation(q[i + 1])).as_rotvec()
                r0 = r0 * Rotation.from_rotvec(frac * dr)
            R_true = r0.as_matrix()
        if bias is not None:
            tb, xb = bias
            tq = float(t_ns - int(tb[0]))
            b_true = np.array([np.interp(tq, (tb - tb[0]).astype(float), xb[:, j]) for j in range(3)])
        return R_true, b_true


# ----------------------------------------------------------------------------- statistics

class LatencyHistogram:
    """Latency percentiles in bounded memory: 1000 log-spaced bins per decade from 100 ns to 100 s
    (a percentile is good to 0.23 %), plus the exact count, sum and maximum, and the last 1000 values."""

    EDGES_S = np.logspace(-7, 2, 9 * 1000 + 1)

    def __init__(self):
        self.counts = np.zeros(len(self.EDGES_S) + 1, dtype=np.int64)
        self.n = 0
        self.sum_s = 0.0
        self.max_s = 0.0
        self.recent = deque(maxlen=1000)

    def add(self, x_s: float) -> None:
        self.counts[int(np.searchsorted(self.EDGES_S, x_s))] += 1
        self.n += 1
        self.sum_s += x_s
        self.max_s = max(self.max_s, x_s)
        self.recent.append(x_s)

    def percentile_s(self, p: float) -> float:
        if self.n == 0:
            return float("nan")
        i = int(np.searchsorted(np.cumsum(self.counts), math.ceil(p / 100.0 * self.n)))
        e = self.EDGES_S
        if i == 0:
            return float(e[0])
        if i >= len(e):
            return self.max_s
        return min(float(math.sqrt(e[i - 1] * e[i])), self.max_s)

    def summary_ms(self) -> dict:
        return {"updates": self.n, "p50_ms": self.percentile_s(50) * 1e3, "p95_ms": self.percentile_s(95) * 1e3,
                "p99_ms": self.percentile_s(99) * 1e3, "max_ms": self.max_s * 1e3,
                "mean_ms": (self.sum_s / self.n * 1e3) if self.n else float("nan")}


@dataclass(frozen=True)
class LiveOptions:
    """How to run the stream: ``speed`` x real time (None = as fast as possible), ``duration_s`` of
    stream to run (None = to the end of the source), and which estimator."""

    speed: Optional[float] = 1.0
    duration_s: Optional[float] = None
    estimator: str = "fixed-lag"

    def __post_init__(self):
        if self.speed is not None and not (self.speed > 0 and math.isfinite(self.speed)):
            raise ConfigError(f"--speed: expected a factor > 0 or 'max', got {self.speed!r}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ConfigError(f"--duration: expected seconds > 0, got {self.duration_s!r}")
        if self.estimator not in LIVE_ESTIMATORS:
            raise ConfigError(f"--estimator: expected one of {', '.join(LIVE_ESTIMATORS)} for live use, "
                              f"got {self.estimator!r}")


@dataclass(frozen=True)
class LiveStatus:
    """What the dashboards show (a snapshot)."""

    source: str
    estimator: str
    frame: str
    speed: Optional[float]
    stream_s: float
    phase: str                          # aligning | estimating | stopping
    align_sweep_deg: float
    align_target_deg: float
    align_window_s: float
    last: Optional[Update]
    latency_p50_ms: float
    latency_p99_ms: float
    updates: int
    msgs_per_s: float
    behind_s: float
    late_updates: int
    late_messages: int
    dropped: int
    att_err_deg: Optional[float]
    bias_err_deg_h: Optional[np.ndarray]
    source_status: str = ""             # a serial port's line counters (fusion.live_serial)


@dataclass
class LiveSummary:
    """The end-of-run report (``format()`` for the terminal)."""

    source: str
    estimator: str
    frame: str
    speed: Optional[float]
    stop_reason: str
    stream_s: float
    wall_s: float
    keyframe_dt_s: float
    lag_s: Optional[float]
    updates: int
    catch_up_updates: int
    late_updates: int
    late_messages: int
    late_messages_catch_up: int
    behind_episodes: int
    max_behind_s: float
    messages: int
    dropped: dict
    latency: dict
    solver_latency: dict
    align_ms: Optional[float]
    alignment_method: Optional[str]
    final: Optional[Update]
    truth: Optional[dict]
    record: Optional[str] = None
    record_epochs: int = 0
    gated: Optional[dict] = None   # magnetometer samples gated: mag_gated (magnitude), mag_innovation_gated, ...

    def format(self) -> str:
        rows = [("source", self.source),
                ("estimator", f"{self.estimator} (frame {self.frame}, keyframes every {self.keyframe_dt_s:g} s"
                              + (f", lag {self.lag_s:g} s" if self.lag_s is not None else "") + ")"),
                ("stopped by", self.stop_reason),
                ("stream", f"{self.stream_s:.1f} s in {self.wall_s:.1f} s of wall time ("
                           f"{self.stream_s / max(self.wall_s, 1e-9):.2f}x; requested "
                           f"{'max' if self.speed is None else f'{self.speed:g}x'})"),
                ("messages", f"{self.messages} (gyro + magnetometer)"),
                ("updates", f"{self.updates}" + (f" ({self.catch_up_updates} in the post-alignment catch-up)"
                                                 if self.catch_up_updates else ""))]
        if self.alignment_method:
            rows.append(("alignment", f"{self.alignment_method}, {self.align_ms:.1f} ms"))
        lat, sol = self.latency, self.solver_latency
        if lat["updates"]:
            rows.append(("update latency", f"p50 {lat['p50_ms']:.2f} ms, p95 {lat['p95_ms']:.2f} ms, "
                                           f"p99 {lat['p99_ms']:.2f} ms, max {lat['max_ms']:.2f} ms "
                                           f"over {lat['updates']} updates"))
            rows.append(("  solver alone", f"p50 {sol['p50_ms']:.2f} ms, p95 {sol['p95_ms']:.2f} ms, "
                                           f"p99 {sol['p99_ms']:.2f} ms, max {sol['max_ms']:.2f} ms"))
        if self.speed is None:
            rows.append(("late", "not applicable at --speed max"))
        else:
            rows.append(("late", f"{self.late_updates} updates, {self.late_messages} messages"
                                 + (f" (+{self.late_messages_catch_up} during the catch-up)"
                                    if self.late_messages_catch_up else "")
                                 + (f"; behind schedule {self.behind_episodes} time(s), at most "
                                    f"{self.max_behind_s:.2f} s" if self.behind_episodes else "")))
        n_drop = sum(self.dropped.values())
        detail = ", ".join(f"{k} {v}" for k, v in self.dropped.items() if v)
        rows.append(("dropped", f"{n_drop} messages" + (f" ({detail})" if detail else "")))
        if self.gated:
            rows.append(("gated", ", ".join(f"{k} {v}" for k, v in self.gated.items())))
        f = self.final
        if f is not None:
            sig_att = np.sqrt(np.maximum(np.diag(f.cov_att_ref_rad2), 0.0)) * RAD2DEG
            b = f.gyro_bias_body_rad_s * DEG_H_PER_RAD_S
            sb = np.sqrt(np.maximum(np.diag(f.cov_bias_rad2_s2), 0.0)) * DEG_H_PER_RAD_S
            rows += [("final attitude", f"q_ref_body_wxyz {_fmt(f.q_ref_body_wxyz, '{:+.5f}')}"),
                     ("  sigma [deg]", _fmt(sig_att, "{:.3f}") + f" about the {self.frame} axes"),
                     ("gyro bias [deg/h]", _fmt(b, "{:+.2f}") + " +- " + _fmt(sb, "{:.2f}"))]
        if self.truth:
            t = self.truth
            rows.append(("error vs truth", f"attitude last {t['att_last_deg']:.3f} deg, RMS {t['att_rms_deg']:.3f} deg, "
                                           f"max {t['att_max_deg']:.3f} deg over {t['n']} updates"))
            if t.get("bias_last_deg_h") is not None:
                rows.append(("  bias error [deg/h]", _fmt(t["bias_last_deg_h"], "{:+.2f}")))
        if self.record:
            rows.append(("record", f"{self.record} ({self.record_epochs} epochs)"))
        w = max(len(k) for k, _ in rows)
        title = "fusion live summary"
        return "\n".join([title, "-" * len(title)] + [f"  {k:<{w}}  {v}" for k, v in rows])


def _fmt(v, fmt="{:+.3f}") -> str:
    return "[" + ", ".join(fmt.format(x) for x in v) + "]"


# ----------------------------------------------------------------------------- the session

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
        self.config = self.estimator.config
        self.sinks = list(sinks)
        self.stop = stop or StopRequest()
        self.reader_dropped = dict(reader_dropped or {})
        self.latency = LatencyHistogram()
        self.solver_latency = LatencyHistogram()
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

    # -- time ------------------------------------------------------------------------------------
    def _stream_at(self, wall_s: float) -> int:
        return self._t_first_ns + int((wall_s - self._wall0) * self.options.speed * 1e9)

    def _due(self, t_ns: int) -> float:
        return self._wall0 + (t_ns - self._t_first_ns) * 1e-9 / self.options.speed

    @property
    def stream_s(self) -> float:
        """Stream time of the newest delivered message, s since the first."""
        if self._t_first_ns is None or self._last_stamp_ns is None:
            return 0.0
        return (self._last_stamp_ns - self._t_first_ns) * 1e-9

    # -- blocks ----------------------------------------------------------------------------------
    def _load_next_block(self) -> None:
        item = self._pf.get(give_up=self.stop.is_set)
        if item is _END:                    # stop requested while waiting
            self._block = None
            return
        self._block, self._ig, self._im = item, 0, 0
        if item is None:
            self._exhausted = True
        else:
            self.truth.push(item)

    def _next_stamp(self) -> Optional[int]:
        blk = self._block
        if blk is None:
            return None
        cand = [int(a[i]) for a, i in ((blk.gyro_t_ns, self._ig), (blk.mag_t_ns, self._im)) if i < len(a)]
        return min(cand) if cand else blk.t_end_ns

    def _deliver(self, target_ns: int, now: float) -> None:
        """Hand every message stamped <= target_ns to the estimator (loading blocks as needed)."""
        while self._block is not None:
            blk = self._block
            g1 = int(np.searchsorted(blk.gyro_t_ns, target_ns, side="right"))
            m1 = int(np.searchsorted(blk.mag_t_ns, target_ns, side="right"))
            g0, m0 = self._ig, self._im
            if g1 > g0 or m1 > m0:
                acc = None if blk.accel_body_m_s2 is None else blk.accel_body_m_s2[g0:g1]
                self.estimator.add(blk.gyro_t_ns[g0:g1], blk.omega_body_rad_s[g0:g1], acc,
                                   blk.mag_t_ns[m0:m1], blk.b_body_T[m0:m1], blk.b_ref_T[m0:m1])
                n = (g1 - g0) + (m1 - m0)
                self.messages += n
                self._last_stamp_ns = max(int(blk.gyro_t_ns[g1 - 1]) if g1 > g0 else -1,
                                          int(blk.mag_t_ns[m1 - 1]) if m1 > m0 else -1, self._last_stamp_ns or -1)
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
                self._load_next_block()
                continue
            return

    # -- updates ---------------------------------------------------------------------------------
    def _handle(self, updates) -> int:
        n = 0
        for upd in updates:
            n += 1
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
                if self._catching_up:
                    self.catch_up_updates += 1
                elif self.options.speed is not None and \
                        now - self._due(upd.data_t_ns) > self.config.keyframe_dt_s / self.options.speed:
                    self.late_updates += 1
            self._score(upd)
            self.last = upd
            for s in self.sinks:
                s.on_update(upd, self)
        return n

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
            source_status=self.source.status_text() if hasattr(self.source, "status_text") else "")

    # -- the loop --------------------------------------------------------------------------------
    def run(self) -> LiveSummary:
        """Run until the source ends, ``duration_s`` of stream passed, or a stop request."""
        opt = self.options
        self._wall0 = time.perf_counter()
        self._pf = _Prefetch(_with_reference(self.source.blocks(), self.source.position, self.config))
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
                    if target > self._horizon_ns:
                        self._deliver(target, now)
                        self._horizon_ns = target
                    n_updates = self._handle(self.estimator.updates(stop=self.stop.is_set))
                    if n_updates == 0 or opt.speed is None:     # the backlog after the alignment is gone
                        self._catching_up = False
                    now = time.perf_counter()
                    self._tick(now)
                    if self._exhausted:
                        reason = "end of the log" if getattr(self.source, "is_log", False) else "end of the source"
                        break
                    if t_stop is not None and self._horizon_ns >= t_stop:
                        reason = f"--duration {opt.duration_s:g} s"
                        break
                    if opt.speed is not None:
                        nxt = self._next_stamp()
                        wait = MAX_SLEEP_S if nxt is None else min(max(self._due(nxt) - now, 0.0), MAX_SLEEP_S)
                        if wait > 0:
                            self.stop.event.wait(wait)
                if self._t_first_ns is not None:
                    self._phase = "stopping"
                    if self.stop.count < 2:
                        self._handle(self.estimator.finish(stop=lambda: self.stop.count >= 2))
                    self._tick(time.perf_counter())
        finally:
            self._pf.close()
        return self._summary(reason or "stop requested")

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
            align_ms=self.align_ms, alignment_method=None if al is None else al.method, final=self.last, truth=truth,
            gated=self.gated())


# ----------------------------------------------------------------------------- sinks

class Recorder:
    """Keeps every update and its diagnostic rows (``LiveSession.extras_of``) and writes them with
    ``logs.writer.write_fused`` (atomic) at the end: the topics the Foxglove stream published."""

    def __init__(self, path: str, estimator: str, frame: str):
        target = os.path.abspath(os.fspath(path))
        if not os.path.isdir(os.path.dirname(target)):
            raise ConfigError(f"--record {path}: expected an existing output folder, got none at "
                              f"{os.path.dirname(target)}")
        if os.path.isdir(target):
            raise ConfigError(f"--record {path}: expected a file path, got a directory")
        self.path, self.estimator, self.frame = os.fspath(path), estimator, frame
        self._t = _Tail((), np.int64)
        self._q = _Tail((4,))
        self._b = _Tail((3,))
        self._P = _Tail((3, 3))
        self._Pb = _Tail((3, 3))
        self._w = _Tail((3,))
        self._extras = None

    @property
    def epochs(self) -> int:
        return self._t.end

    def on_update(self, upd: Update, session) -> None:
        self._t.append([upd.t_ns])
        self._q.append(upd.q_ref_body_wxyz)
        self._b.append(upd.gyro_bias_body_rad_s)
        self._P.append(upd.cov_att_ref_rad2)
        self._Pb.append(upd.cov_bias_rad2_s2)
        self._w.append(upd.omega_body_rad_s)
        if self._extras is None:
            from fusion.output_extras import ExtrasRows
            self._extras = ExtrasRows(session.config.mag_sigma_T)
        self._extras.append(session.extras_of(upd))

    def extras(self):
        return None if self._extras is None else self._extras.extras()

    def on_tick(self, session) -> None:
        pass

    def estimate(self):
        from fusion.types import Estimate
        return Estimate(estimator=self.estimator, frame=self.frame, t_ns=self._t.array().copy(),
                        q_ref_body_wxyz=self._q.array().copy(), gyro_bias_body_rad_s=self._b.array().copy(),
                        cov_att_rad2=self._P.array().copy(), cov_bias_rad2_s2=self._Pb.array().copy(),
                        omega_body_rad_s=self._w.array().copy(), diagnostics={"live": True})

    def close(self) -> Optional[str]:
        """Write the file; None (and nothing written) when there is no estimate yet."""
        if self.epochs == 0:
            return None
        from logs.writer import write_fused
        write_fused(self.path, self.estimate(), extras=self.extras())
        return self.path


def _status_fields(st: LiveStatus) -> list[tuple[str, str]]:
    from scipy.spatial.transform import Rotation
    rows = [("stream", f"{st.stream_s:9.1f} s  {st.phase}  ({st.estimator}, "
                       f"{'max' if st.speed is None else f'{st.speed:g}x'})")]
    u = st.last
    if u is None:
        rows.append(("alignment", f"reference field swept {st.align_sweep_deg:.1f} of {st.align_target_deg:g} deg "
                                  f"over {st.align_window_s:.0f} s (waiting for data)"))
    else:
        ypr = Rotation.from_matrix(u.R_ref_body).as_euler("ZYX", degrees=True)
        sig = np.sqrt(np.maximum(np.diag(u.cov_att_ref_rad2), 0.0)) * RAD2DEG
        w = np.linalg.eigvalsh(0.5 * (u.cov_att_ref_rad2 + u.cov_att_ref_rad2.T))
        weakest = float(np.sqrt(max(w[-1], 0.0)) * RAD2DEG)
        b = u.gyro_bias_body_rad_s * DEG_H_PER_RAD_S
        sb = np.sqrt(np.maximum(np.diag(u.cov_bias_rad2_s2), 0.0)) * DEG_H_PER_RAD_S
        rows += [("attitude", f"q_{st.frame}_body_wxyz {_fmt(u.q_ref_body_wxyz, '{:+.4f}')}  "
                              f"yaw/pitch/roll {_fmt(ypr, '{:+.2f}')} deg"),
                 ("gyro bias", "  ".join(f"{ax} {b[i]:+7.2f} +- {sb[i]:5.2f}" for i, ax in enumerate("xyz")) + " deg/h"),
                 ("attitude sigma", f"{_fmt(sig, '{:.3f}')} deg ({st.frame} axes)"),
                 ("observability", f"weakest axis sigma {weakest:.3f} deg: "
                                   + ("UNOBSERVABLE" if weakest > UNOBSERVABLE_SIGMA_DEG else "observable"))]
        if u.b_meas_body_T is not None:
            r = (u.b_meas_body_T - u.b_pred_body_T) * NT_PER_T
            rows.append(("mag residual", f"{_fmt(r, '{:+.0f}')} nT (|r| {np.linalg.norm(r):.0f} nT, "
                                         f"{u.n_mag} epochs in the update)"))
    rows.append(("latency", f"p50 {st.latency_p50_ms:.2f} ms  p99 {st.latency_p99_ms:.2f} ms  "
                            + (f"last {u.latency_s * 1e3:.2f} ms  " if u is not None else "") + f"({st.updates} updates)"))
    behind = f"  BEHIND by {st.behind_s:.1f} s" if st.behind_s > BEHIND_WARN_S else ""
    rows.append(("stream rate", f"{st.msgs_per_s:,.0f} msg/s  late: {st.late_updates} updates, "
                                f"{st.late_messages} msgs  dropped {st.dropped}{behind}"))
    if st.att_err_deg is not None:
        txt = f"attitude {st.att_err_deg:.3f} deg"
        if st.bias_err_deg_h is not None:
            txt += f"  bias {_fmt(st.bias_err_deg_h, '{:+.2f}')} deg/h"
        rows.append(("error vs truth", txt))
    if st.source_status:
        rows.append(("input", st.source_status))
    return rows


class PlainDashboard:
    """One status line every ``every_s`` of stream time (at most one per ``min_wall_s``)."""

    def __init__(self, out=None, every_s: float = PLAIN_EVERY_S, min_wall_s: float = PLAIN_MIN_WALL_S):
        self.out = out
        self.every_s, self.min_wall_s = every_s, min_wall_s
        self._next_s = every_s
        self._last_wall = -math.inf

    def _print(self, text: str) -> None:
        print(text, file=self.out or sys.stdout, flush=True)

    def on_update(self, upd, session) -> None:
        pass

    def on_tick(self, session) -> None:
        t = session.stream_s
        now = time.perf_counter()
        if t < self._next_s or now - self._last_wall < self.min_wall_s:
            return
        self._next_s = (math.floor(t / self.every_s) + 1) * self.every_s
        self._last_wall = now
        self._print("  ".join(f"{k}: {v}" for k, v in _status_fields(session.status())))

    def note(self, text: str) -> None:
        self._print(text)

    def close(self) -> None:
        pass


class RichDashboard:
    """A rich ``Live`` table, redrawn every ``TTY_REFRESH_S``."""

    def __init__(self):
        from rich.console import Console
        from rich.live import Live
        self.console = Console()
        self.live = Live(console=self.console, auto_refresh=False, transient=False)
        self.live.start()
        self._last = -math.inf

    def on_update(self, upd, session) -> None:
        pass

    def on_tick(self, session) -> None:
        now = time.perf_counter()
        if now - self._last < TTY_REFRESH_S:
            return
        self._last = now
        from rich.table import Table
        st = session.status()
        table = Table(title=f"fusion live: {st.source}", show_header=False, box=None, title_justify="left")
        table.add_column(style="bold cyan", no_wrap=True)
        table.add_column()
        for k, v in _status_fields(st):
            table.add_row(k, ("[bold red]" + v + "[/]") if "BEHIND" in v or "UNOBSERVABLE" in v else v)
        self.live.update(table, refresh=True)

    def note(self, text: str) -> None:
        self.console.print(text)

    def close(self) -> None:
        self.live.stop()


def _json_schema(title: str, fields: dict) -> dict:
    return {"title": title, "type": "object",
            "properties": {k: {"type": t, "description": d} for k, (t, d) in fields.items()}}


class FoxglovePublisher:
    """A Foxglove WebSocket server (foxglove-sdk) with the topics of the module docstring, in its own
    ``foxglove.Context`` (so several can coexist in one process)."""

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, frame: str = "eci",
                 truth: bool = False, name: str = "satfusion live"):
        try:
            import foxglove
        except ImportError:
            raise ConfigError("--foxglove: expected the foxglove-sdk package, got none installed "
                              "(pip install foxglove-sdk)") from None
        self.host, self.frame = host, frame
        self.ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self.ctx,
                                                capabilities=[foxglove.Capability.Time])
        except Exception as exc:
            raise ConfigError(f"--foxglove: expected to listen on {host}:{port}, got {exc}; "
                              f"choose another --port") from None
        from logs import schemas as S
        from logs.writer import FUSED_SCHEMAS, TRUTH_ONLY_TOPICS
        # the fused file's topics as ROS 2 messages (ros2msg schema, CDR): the same bytes a file holds
        self._raw = {topic: foxglove.Channel(topic, context=self.ctx, message_encoding=S.MESSAGE_ENCODING,
                                             schema=foxglove.Schema(name=schema_name, encoding=S.SCHEMA_ENCODING,
                                                                    data=S.MSGDEF_TEXT[schema_name].encode()))
                     for topic, schema_name in FUSED_SCHEMAS.items() if truth or topic not in TRUTH_ONLY_TOPICS}
        self._att_sigma = foxglove.Channel("/fusion/attitude_sigma", context=self.ctx, schema=_json_schema(
            "attitude sigma", {**{f"{a}_deg": ("number", f"1 sigma about the reference {a} axis, deg") for a in "xyz"},
                               "weakest_deg": ("number", "largest principal sigma, deg"),
                               "unobservable": ("boolean", f"weakest sigma above {UNOBSERVABLE_SIGMA_DEG:g} deg")}))
        self._lat = foxglove.Channel("/fusion/latency", context=self.ctx, schema=_json_schema(
            "update latency", {"update_ms": ("number", "this update"), "p50_ms": ("number", "median so far"),
                               "p99_ms": ("number", "99th percentile so far"),
                               "behind_s": ("number", "how far the stream is behind schedule")}))
        self.truth = truth

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def on_update(self, upd: Update, session) -> None:
        from logs.writer import fused_messages
        t = upd.t_ns
        for topic, _schema, log_time, payload in fused_messages(
                self.frame, [t], upd.q_ref_body_wxyz[None], upd.gyro_bias_body_rad_s[None], upd.cov_att_ref_rad2[None],
                upd.cov_bias_rad2_s2[None], upd.omega_body_rad_s[None], extras=session.extras_of(upd)):
            channel = self._raw.get(topic)
            if channel is not None:
                channel.log(payload, log_time=log_time)
        sig = np.sqrt(np.maximum(np.diag(upd.cov_att_ref_rad2), 0.0)) * RAD2DEG
        weakest = float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (upd.cov_att_ref_rad2 + upd.cov_att_ref_rad2.T))[-1], 0.0))
                        * RAD2DEG)
        self._att_sigma.log({**{f"{a}_deg": float(sig[i]) for i, a in enumerate("xyz")}, "weakest_deg": weakest,
                             "unobservable": weakest > UNOBSERVABLE_SIGMA_DEG}, log_time=t)
        self._lat.log({"update_ms": upd.latency_s * 1e3, "p50_ms": session.latency.percentile_s(50) * 1e3,
                       "p99_ms": session.latency.percentile_s(99) * 1e3, "behind_s": session.behind_s}, log_time=t)
        self.server.broadcast_time(t)

    def on_tick(self, session) -> None:
        pass

    def close(self) -> None:
        self.server.stop()


# ----------------------------------------------------------------------------- the command

def _parse_speed(text: str) -> Optional[float]:
    if str(text).lower() == "max":
        return None
    try:
        v = float(text)
    except ValueError:
        raise ConfigError(f"--speed: expected a factor > 0 (e.g. 1, 10) or 'max', got {text!r}") from None
    if not (v > 0 and math.isfinite(v)):
        raise ConfigError(f"--speed: expected a factor > 0 (e.g. 1, 10) or 'max', got {text!r}")
    return v


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Register ``fusion live`` on the ``fusion`` command's sub-parsers."""
    s = subparsers.add_parser(
        "live", help="real-time estimation of a log replay or a simulated orbit stream, with a dashboard "
                     "and an optional Foxglove stream",
        description="Replays LOG (or, without one, streams the simulator's orbit scenario until stopped) "
                    "and runs the fixed-lag or iSAM2 estimator incrementally. Magnetometer epochs are "
                    "batched per keyframe (--keyframe-dt, default 1 s; 0.1 s updates on every 10 Hz "
                    "epoch where the machine keeps up). Ctrl-C stops cleanly.")
    s.add_argument("log", nargs="?", default=None, help="MCAP log to replay (default: simulated orbit stream)")
    s.add_argument("--speed", default="1", help="replay speed, x real time, or 'max' (default 1)")
    s.add_argument("--estimator", default="fixed-lag", choices=list(LIVE_ESTIMATORS),
                   help="fixed-lag (bounded memory, default) | isam2 (full history: grows)")
    s.add_argument("--lag", type=float, default=None, help="fixed-lag window, s (default 10)")
    s.add_argument("--keyframe-dt", type=float, default=None,
                   help="keyframe spacing, s (default 1; the magnetometer period gives an update per epoch)")
    s.add_argument("--duration", type=float, default=None, help="stop after S seconds of stream")
    s.add_argument("--record", default=None, metavar="OUT.mcap",
                   help="write the estimates (the fused topics, atomically) when the stream ends or is stopped")
    s.add_argument("--foxglove", action="store_true", help="serve a Foxglove WebSocket stream")
    s.add_argument("--host", default=DEFAULT_HOST, help=f"Foxglove server address (default {DEFAULT_HOST})")
    s.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"Foxglove server port (default {DEFAULT_PORT})")
    s.add_argument("--seed", type=int, default=0, help="simulated stream: scenario seed (default 0)")
    s.add_argument("--site", default=None, help="LAT,LON,ALT_M for the reference field of a ground log without one")
    s.add_argument("--frame", default=None, choices=["eci", "ned", "enu"], help="reference frame (default from the log)")
    s.add_argument("--gyro", default=None, help="gyro profile (default: the log's, else mpu6050)")
    s.add_argument("--mag", default=None, help="magnetometer profile (default: the log's, else hmc5883l)")
    from fusion.live_serial import add_serial_options
    add_serial_options(s)
    s.set_defaults(func=cmd_live, imu_topic=None, mag_topic=None, mag_model=None, hard_iron=False)
    return s


def _install_signal_handlers(stop: StopRequest) -> dict:
    """SIGINT / SIGTERM request a clean stop (main thread only); returns the previous handlers."""
    if threading.current_thread() is not threading.main_thread():
        return {}
    previous = {}

    def handler(signum, _frame):
        if stop.count >= 2:                 # a third request: give up at once
            raise KeyboardInterrupt
        stop.request(signal.Signals(signum).name)

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, handler)
    return previous


def cmd_live(args) -> int:
    """``fusion live``: see the module docstring."""
    from fusion.cli import _estimator_config
    stop = StopRequest()
    previous = _install_signal_handlers(stop)
    sinks = []                               # dashboards and the server, closed on every path
    try:
        options = LiveOptions(speed=_parse_speed(args.speed), duration_s=args.duration, estimator=args.estimator)
        if args.record and args.log and os.path.exists(args.record) and os.path.samefile(args.record, args.log):
            raise ConfigError(f"--record {args.record}: expected an output other than the input log, got the input itself")
        recorder_class, source_sinks = Recorder, []
        if getattr(args, "serial", None):    # a board on a serial port (fusion/live_serial.py)
            from fusion.live_serial import open_serial_source
            source, config, recorder_class, source_sinks = open_serial_source(args)
            reader_dropped = {}
        elif args.log:
            # streamed from disk in bounded memory (fusion.replay): a day-long log replays like a short one
            from fusion.replay import StreamReplay, open_stream
            stream, first, parts, probe = open_stream(args)
            config, _ = _estimator_config(probe, args)
            source = StreamReplay(stream, config.frame, first_part=first, parts=parts)
            reader_dropped = {}
        else:
            source = OrbitStream(seed=args.seed, gyro_profile=args.gyro or "mpu6050", mag_profile=args.mag or "hmc5883l")
            config, _ = _estimator_config(source.position, args)
            reader_dropped = {}
        recorder = recorder_class(args.record, f"{options.estimator} (live)", config.frame) if args.record else None
        dash = RichDashboard() if sys.stdout.isatty() else PlainDashboard()
        sinks.append(dash)
        speed = "max" if options.speed is None else f"{options.speed:g}x"
        dash.note(f"fusion live: {source.description} at {speed}, {options.estimator}, frame {config.frame}, "
                  f"keyframes every {config.keyframe_dt_s:g} s"
                  + (f", lag {config.lag_s:g} s" if options.estimator == "fixed-lag" else "")
                  + ("" if options.duration_s is None else f", for {options.duration_s:g} s")
                  + "; Ctrl-C stops")
        if args.foxglove:
            fox = FoxglovePublisher(args.host, args.port, config.frame, truth=source.has_truth)
            sinks.append(fox)
            dash.note(f"Foxglove: {fox.url} (Foxglove app -> Open connection -> Foxglove WebSocket; 3D panel, "
                      f"display frame {config.frame}, frames {BODY_FRAME!r}"
                      + (f" and {TRUTH_BODY_FRAME!r}" if source.has_truth else "") + ")")
        session = LiveSession(source, config, options, sinks + source_sinks + ([recorder] if recorder is not None else []),
                              stop=stop, reader_dropped=reader_dropped)
        summary = session.run()
        for s in sinks:
            s.close()
        sinks = []
        if recorder is not None:
            summary.record = recorder.close()
            summary.record_epochs = recorder.epochs if summary.record else 0
            if summary.record is None:
                print(f"--record {args.record}: nothing written, no estimate yet (stopped before the first keyframe)",
                      flush=True)
        print(summary.format(), flush=True)
        for line in source.summary_lines() if hasattr(source, "summary_lines") else []:
            print(line, flush=True)
        return 0
    finally:
        for s in sinks:                      # an error path: release the server and the terminal (no record)
            try:
                s.close()
            except Exception:
                pass
        for sig, h in previous.items():
            signal.signal(sig, h)


def main(argv=None) -> int:
    """``python -m fusion.live [LOG] [options]``: the ``live`` sub-command on its own (same options)."""
    from fusion.errors import FusionError
    parser = argparse.ArgumentParser(prog="python -m fusion.live")
    add_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["live"] + list(sys.argv[1:] if argv is None else argv))
    try:
        return int(args.func(args) or 0)
    except FusionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
