"""``fusion live``: the incremental estimators (fixed-lag, iSAM2) run on a stream in real time, with a
terminal dashboard and an optional Foxglove WebSocket stream.

    fusion live [LOG.mcap] [--speed X|max] [--estimator fixed-lag|isam2] [--foxglove] [--host H]
                [--port P] [--record OUT.mcap] [--duration S] [--lag S] [--keyframe-dt S] [--seed N]

Sources
-------
- With a log: its messages are replayed in stamp order at ``--speed`` times real time (default 1;
  ``max`` = as fast as the estimator goes). The log is streamed from disk part by part
  (``logs.stream.LogStream`` through ``StreamReplay``: bounded memory whatever its
  length); the estimator sees it one message at a time.
- Without one: the simulator's ``orbit`` scenario (``--seed``) runs as a live sensor stream until
  stopped, in blocks of ``BLOCK_S`` = 60 s (``OrbitStream``): the blocks of
  ``fusion.simulate.orbit.orbit_blocks``, the generator ``simulate('orbit')`` itself joins, so the
  stream is the simulated orbit bit for bit (one integration stepped on, the gyro model's bias walk
  and low-pass state carried). Memory stays bounded, so it can run for ever; ``--duration S`` stops
  after S simulated seconds.

A source produces blocks one or two ahead of the stream in a background thread; the IGRF reference
at the block's magnetometer epochs is evaluated there too (ppigrf costs ~25 ms a call whatever the
number of points; the position source, an orbit TLE, a site or a GNSS track, is known ahead), so
neither is inside the update latency.

Estimator updates
-----------------
The graph is the one of ``fusion.estimators.graph`` (keyframes every ``--keyframe-dt`` on gyro
sample times; magnetometer samples attach to the END keyframe of their interval) and the loop is
``fusion.estimators.isam2.IncrementalGraph`` fed by ``StreamProblem``, a ``problem.Problem`` that grows
at the front and forgets rows no future interval needs. The update for keyframe k+1 runs as soon as
the gyro sample that closes interval k arrives, i.e. with every magnetometer epoch of (t_k, t_k+1]
already in. Initial alignment: the stream is buffered until ``alignment.align`` has all it would read
from the full log (the reference field swept ``align_min_sweep_deg`` or ``align_window_s`` passed;
~100 s on the default orbit); then ``problem.build_problem`` runs on the buffer (so the alignment, the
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

Rest: on the ground with an accelerometer (``config.rest_detection``), still intervals get the batch's
zero-rotation factors (``factors/rest.py``) by the batch's own test (``fusion.estimators.stillness``), decided
causally: a run of still intervals is known once ``stillness.MIN_RUN_INTERVALS`` long, so its first intervals'
factors join that later update (the set of intervals is the batch's; the filtered estimate at a run's first
intervals is not). A board without an accelerometer (the thesis firmware prints none) gets none.

The per-sample estimate and what "latency" means
------------------------------------------------
Every gyro sample yields an estimate at once (``fusion.live.propagate``): R_ref_body carried from the
newest keyframe solution with the bias-corrected gyro, its covariance grown by the gyro noise
(``SampleRows``; sinks with ``on_samples``). The sample that closes a keyframe gets its prediction first;
the keyframe's solution follows and replaces it (in a ``--record`` file the row at a keyframe stamp is the
solution's, bit for bit), and the next samples are carried from it. So the session handles, per delivery:
the messages, the per-sample estimates of the new gyro samples (up to the next keyframe to solve), then
each keyframe update followed by the samples after it (the estimates go out as soon as a delivery's gyro
rows are in, before the magnetometer's bookkeeping; at ``--speed max`` a delivery ends at the sample that
closes the next keyframe, so the samples after it are taken once its update is done). Latencies, all wall clock from the message's
ARRIVAL (a board's line: its host-clock stamp taken by the reader thread; a paced replay: when the message
was due; ``--speed max``: when it was delivered):

- sample latency: arrival -> the per-sample estimate handed to the sinks (what the user sees);
- solution latency: arrival of the message that closes a keyframe -> its solution (the solver's time is
  inside it, never hidden); keyframes closed by a gyro gap or the end of the stream (known only then)
  are counted apart;
- update latency: the update's own work (factors + solver + estimate + marginals) and, inside it, the
  solver part ("solver alone").

gtsam holds the interpreter lock through ``update`` and ``marginalCovariance`` (measured: a thread running
Levenberg-Marquardt on a 30,000-key graph left the main thread 83 wake-ups in 0.76 s, gaps up to 52 ms),
so a solver thread would not free the line path; the ordering above keeps the solver off it instead: at
20 Hz (a line every 50 ms) an update of a few ms ends before the next line. A board's lines are handed to
the session as they arrive (``SerialSource.next_block``, polled from the session's thread) and gtsam, the
graph modules and the numba kernels are loaded before the port opens (``estimator.warm_up``).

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

Dropped messages are those the estimator cannot use, as ``problem.build_problem`` drops them (gyro or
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
(GTSAM_NOTES: its cost and memory grow with the keyframe count); ``--record`` streams the estimate and
its diagnostic topics to disk, holding at most an hour of keyframes (``fusion.live.Recorder``).
``benchmarks/bench_live_memory.py``
measures RSS over six simulated hours.

Stopping
--------
Ctrl-C (SIGINT) or SIGTERM stops cleanly: the data that arrived is processed (if the alignment was
still waiting, it aligns on what it has, as the batch estimators would on a log ending there; a
second Ctrl-C skips this), the ``--record`` file is finished (``logs.writer.FusedStreamWriter``: renamed into place,
complete and readable by ``logs.reader.read_fused``), the final summary prints (sample, solution and
update latency p50 / p95 / p99 / max, updates, late and dropped messages) and the exit status is 0.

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

Topics (log time = the stream's stamp, ns since the epoch), one message each per update, and ``/tf``,
``/fusion/imu``, ``/fusion/attitude_sigma_ref`` and the bias topics (the solution's bias, held) also at every
gyro sample (the per-sample estimate):

- ``/tf`` tf2_msgs/TFMessage ``<frame>`` -> ``body`` (q_ref_body) and, with truth, ``<frame>`` -> ``body_truth``;
- ``/fusion/imu``, ``/fusion/gyro_bias``, ``/fusion/gyro_bias_sigma`` (rad/s, body),
  ``/fusion/attitude_sigma_ref`` (rad, reference axes): as in a fused file (README, the log contract);
- ``/fusion/mag_residual`` satfusion_msgs/MagResidual: residual_tesla, norm_tesla, normalized (the update's
  latest magnetometer epoch: measured minus the filter's gyro-propagated prediction, body axes);
- with truth: ``/fusion/attitude_error`` satfusion_msgs/AttitudeError (rotation_vector_rad about the
  reference axes, angle_rad, angle_deg) and ``/truth/gyro_bias`` Vector3Stamped (rad/s, body);
- the stream's own, JSON: ``/fusion/attitude_sigma`` {x,y,z}_deg (about the reference axes), weakest_deg,
  unobservable; ``/fusion/latency`` update_ms, p50_ms, p99_ms, behind_s.

Modules
-------
``problem`` (``StreamProblem``), ``estimator`` (``LiveEstimator``, ``Update``, live rest detection),
``propagate`` (the per-sample estimate; its compiled loop in ``propagate_kernel``), ``sources`` (``LogReplay``,
``StreamReplay``, ``OrbitStream``, the prefetch thread), ``serial`` (a board on a serial port), ``status``
(``LiveOptions``, ``LiveStatus``, ``LiveSummary``, latency), ``session`` (``LiveSession``, ``open_source``),
``recorder`` (``Recorder``: streamed, with the diagnostic topics), ``sinks`` (dashboards, ``FoxglovePublisher``). The
command-line face is ``fusion.cli.live``.
"""
from __future__ import annotations

from fusion.live.estimator import LIVE_ESTIMATORS, LiveEstimator, Update
from fusion.live.problem import StreamProblem
from fusion.live.recorder import Recorder
from fusion.live.session import LiveSession, StopRequest, open_source
from fusion.live.sinks import (BODY_FRAME, DEFAULT_HOST, DEFAULT_PORT, TRUTH_BODY_FRAME, FoxglovePublisher,
                               PlainDashboard, RichDashboard)
from fusion.live.sources import Block, LogReplay, OrbitStream, StreamReplay
from fusion.live.status import LiveOptions, LiveStatus, LiveSummary

__all__ = ["BODY_FRAME", "DEFAULT_HOST", "DEFAULT_PORT", "LIVE_ESTIMATORS", "TRUTH_BODY_FRAME", "Block",
           "FoxglovePublisher", "LiveEstimator", "LiveOptions", "LiveSession", "LiveStatus", "LiveSummary", "LogReplay",
           "OrbitStream", "PlainDashboard", "Recorder", "RichDashboard", "StopRequest", "StreamProblem",
           "StreamReplay", "Update", "open_source"]
