"""A log replayed from disk in bounded memory: ``logs.stream.LogStream``'s parts cut into the live
engine's blocks (``StreamReplay``), and ``fusion run --stream``, the fixed-lag smoother over such a
replay at full speed with the estimates written as they come (``run_streamed``).

Why: ``read_log`` holds the whole log (a day at 100 Hz is ~9 million Imu messages, some GB as
Python objects); the fixed-lag estimator itself forgets everything older than its lag
(``fusion.live.StreamProblem``). With both the input and the output streamed, memory is set by
the part size, the lag and one MCAP chunk, not by the length of the log (``benchmarks/bench_day_log.py``
measures peak RSS for 1 h to 24 h logs).

The blocks are exactly those of ``fusion.live.LogReplay`` on ``read_log``'s Measurements (same
boundaries, same samples, truth one sample either side), so a streamed replay gives the same
estimates as the in-memory one (tests/test_replay.py).
"""
from __future__ import annotations

import sys
import time
from typing import Iterator, Optional

import numpy as np

from fusion.errors import ConfigError

BLOCK_S = 60.0


class StreamReplay:
    """``fusion.live.LogReplay``'s blocks from a ``logs.stream.LogStream`` (never the whole log)."""

    is_log = True

    def __init__(self, stream, frame: str, block_s: float = BLOCK_S, first_part=None, parts=None):
        self.stream = stream
        self.position = stream.position()
        self.block_ns = int(block_s * 1e9)
        self.description = f"{stream.path} (streamed)"
        self._parts = parts if parts is not None else stream.parts()
        self._first = first_part
        self.has_truth = stream.truth_frame == frame          # known once the first part is decoded

    def reader_dropped(self) -> dict:
        n = self.stream.notes
        return {k: int(n.get(k, 0)) for k in ("gyro_duplicates", "mag_duplicates", "gyro_backwards", "mag_backwards")
                if n.get(k)}

    def _all_parts(self):
        if self._first is not None:
            yield self._first
        yield from self._parts

    def blocks(self) -> Iterator:
        from fusion.live import Block, truth_slice
        keys = ("g_t", "g_w", "g_a", "m_t", "m_b", "t_t", "t_q", "b_t", "b_b")
        pend = {k: None for k in keys}
        accel_seen = False
        a = None
        last_ns = None
        truth = self.has_truth

        def cat(k, x):
            pend[k] = x if pend[k] is None else np.concatenate([pend[k], x])

        def cut(k, i):
            if pend[k] is not None:
                pend[k] = pend[k][i:]

        parts = self._all_parts()
        done = False
        while True:
            # read parts until every series reaches past the block's end (or the log ends)
            while not done and (a is None or not self._covers(pend, a + self.block_ns, truth)):
                part = next(parts, None)
                if part is None:
                    done = True
                    break
                n = len(part.gyro_t_ns)
                cat("g_t", part.gyro_t_ns)
                cat("g_w", part.omega_body_rad_s)
                if part.accel_body_m_s2 is not None:
                    accel_seen = True
                cat("g_a", part.accel_body_m_s2 if part.accel_body_m_s2 is not None else np.full((n, 3), np.nan))
                cat("m_t", part.mag_t_ns)
                cat("m_b", part.b_body_T)
                if truth and part.truth_t_ns is not None:
                    cat("t_t", part.truth_t_ns)
                    cat("t_q", part.truth_q_ref_body_wxyz)
                if truth and part.truth_bias_t_ns is not None:
                    cat("b_t", part.truth_bias_t_ns)
                    cat("b_b", part.truth_bias_body_rad_s)
                for k in ("g_t", "m_t"):
                    if pend[k] is not None and len(pend[k]):
                        last_ns = int(pend[k][-1]) if last_ns is None else max(last_ns, int(pend[k][-1]))
                if a is None:
                    firsts = [int(pend[k][0]) for k in ("g_t", "m_t") if pend[k] is not None and len(pend[k])]
                    if firsts:
                        a = min(firsts)
            if a is None:
                return
            if done and (last_ns is None or a > last_ns):
                return
            b = a + self.block_ns
            ig = int(np.searchsorted(pend["g_t"], b, side="left"))
            im = int(np.searchsorted(pend["m_t"], b, side="left"))
            blk = Block(a, b, pend["g_t"][:ig], pend["g_w"][:ig], pend["m_t"][:im], pend["m_b"][:im],
                        accel_body_m_s2=pend["g_a"][:ig] if accel_seen else None)
            cut("g_t", ig), cut("g_w", ig), cut("g_a", ig), cut("m_t", im), cut("m_b", im)
            if truth and pend["t_t"] is not None:
                sl = truth_slice(pend["t_t"], a, b)
                blk.truth_t_ns, blk.truth_q_ref_body_wxyz = pend["t_t"][sl], pend["t_q"][sl]
                if pend["b_t"] is not None:
                    sl2 = truth_slice(pend["b_t"], a, b)
                    blk.truth_bias_t_ns, blk.truth_bias_body_rad_s = pend["b_t"][sl2], pend["b_b"][sl2]
                    cut("b_t", max(sl2.stop - 2, 0)), cut("b_b", max(sl2.stop - 2, 0))   # keep the last before b
                cut("t_t", max(sl.stop - 2, 0)), cut("t_q", max(sl.stop - 2, 0))
            yield blk
            a = b

    @staticmethod
    def _covers(pend, b_ns: int, truth: bool) -> bool:
        """Every series has a sample at or past ``b_ns`` (and truth one more), so [a, b) is complete."""
        for k in ("g_t", "m_t") + (("t_t",) if truth else ()):
            x = pend[k]
            if x is None or not len(x) or int(x[-1]) < b_ns:
                return False
        if truth and pend["b_t"] is not None and int(pend["b_t"][-1]) < b_ns:
            return False
        return True


class StreamingRecorder:
    """``fusion.live.Recorder``'s job without its history: each update goes to a
    ``logs.writer.FusedStreamWriter`` (chunks every hour of keyframes; atomic rename at ``close``)."""

    def __init__(self, path: str, estimator: str, frame: str):
        from logs.writer import FusedStreamWriter
        self.path = path
        self._w = FusedStreamWriter(path, estimator, frame)

    @property
    def epochs(self) -> int:
        return self._w.epochs

    def on_update(self, upd, session) -> None:
        self._w.append(upd.t_ns, upd.q_ref_body_wxyz, upd.gyro_bias_body_rad_s, upd.cov_att_ref_rad2,
                       upd.cov_bias_rad2_s2, upd.omega_body_rad_s)

    def on_tick(self, session) -> None:
        pass

    def close(self) -> Optional[str]:
        """Finish the file; None (and nothing left) when there is no estimate."""
        if self._w.epochs == 0:
            self._w.abort()
            return None
        return self._w.close()

    def abort(self) -> None:
        self._w.abort()


def open_stream(args):
    """(LogStream, its first part, the rest of the parts, a probe Measurements for the configuration)."""
    from fusion.cli import _parse_site
    from logs.stream import LogStream
    site = _parse_site(args.site) if getattr(args, "site", None) else None
    stream = LogStream(args.log, imu_topic=getattr(args, "imu_topic", None), mag_topic=getattr(args, "mag_topic", None),
                       site=site)
    parts = stream.parts()
    first = next(parts, None)
    if first is None:
        from fusion.errors import LogError
        raise LogError(f"{args.log}: expected gyro and magnetometer messages, got none")
    return stream, first, parts, stream.probe(first)


def run_streamed(args) -> int:
    """``fusion run --stream``: the fixed-lag smoother over a streamed replay at full speed, estimates
    written as they come (``logs.writer.FusedStreamWriter``); prints progress and the live summary."""
    from pathlib import Path

    from fusion.cli import _estimator_config
    from fusion.live import LiveOptions, LiveSession
    if args.estimator != "fixed-lag":
        raise ConfigError(f"--stream: expected --estimator fixed-lag (the bounded-memory smoother), got {args.estimator!r}")
    for opt in ("mag_calibration", "noise_from_log", "hard_iron"):
        if getattr(args, opt, None):
            raise ConfigError(f"--stream: --{opt.replace('_', '-')} needs the whole log; run without --stream")
    src = Path(args.log)
    out = Path(args.output) if args.output else src.with_name(src.stem + ".fused.mcap")
    stream, first, parts, probe = open_stream(args)
    config, _ = _estimator_config(probe, args)
    source = StreamReplay(stream, config.frame, first_part=first, parts=parts)
    recorder = StreamingRecorder(str(out), "fixed-lag (streamed)", config.frame)
    progress = _Progress()
    session = LiveSession(source, config, LiveOptions(speed=None, estimator="fixed-lag"), [progress, recorder])
    t0 = time.perf_counter()
    try:
        summary = session.run()
    except BaseException:
        recorder.abort()
        raise
    summary.record = recorder.close()
    summary.record_epochs = recorder.epochs if summary.record else 0
    print(summary.format(), flush=True)
    if args.json:
        d = summary_dict(summary)
        d["wall_time_s"] = time.perf_counter() - t0
        d["reader_notes"] = {k: v for k, v in stream.notes.items() if k not in ("scenario",)}
        from fusion.cli import _emit_json
        from fusion.metrics import _jsonable
        _emit_json(_jsonable(d), args.json)
    print(f"output: {summary.record or '(nothing written: no estimate)'}")
    return 0


PROGRESS_EVERY_S = 600.0        # one progress line per 10 minutes of log


class _Progress:
    """One line on stderr per ``PROGRESS_EVERY_S`` of log: position, updates, speed, resident memory."""

    def __init__(self, every_s: float = PROGRESS_EVERY_S):
        self.every_s = every_s
        self._next = every_s
        self._t0 = time.perf_counter()

    def on_update(self, upd, session) -> None:
        pass

    def on_tick(self, session) -> None:
        t = session.stream_s
        if t < self._next:
            return
        self._next = (int(t // self.every_s) + 1) * self.every_s
        wall = time.perf_counter() - self._t0
        print(f"fusion run --stream: {t / 3600:6.2f} h of log, {session.updates} updates, "
              f"{t / max(wall, 1e-9):,.0f}x real time, RSS {_rss_mib():.0f} MiB", file=sys.stderr, flush=True)

    def close(self) -> None:
        pass


def _rss_mib() -> float:
    try:
        with open("/proc/self/statm") as fh:
            import os
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return float("nan")


def summary_dict(summary) -> dict:
    import dataclasses
    d = {f.name: getattr(summary, f.name) for f in dataclasses.fields(summary)}
    fin = d.pop("final")
    if fin is not None:
        d["final"] = {"t_ns": int(fin.t_ns), "q_ref_body_wxyz": fin.q_ref_body_wxyz,
                      "gyro_bias_body_rad_s": fin.gyro_bias_body_rad_s, "cov_att_ref_rad2": fin.cov_att_ref_rad2,
                      "cov_bias_rad2_s2": fin.cov_bias_rad2_s2}
    return d

