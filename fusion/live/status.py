"""What a live session reports: options, the dashboard snapshot, the end-of-run summary, latency percentiles."""
from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass
from typing import Optional

import numpy as np

from fusion.errors import ConfigError
from fusion.live.estimator import LIVE_ESTIMATORS, Update
from fusion.units import DEG_H_PER_RAD_S, RAD2DEG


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

    def add_many(self, x_s) -> None:
        """``add`` for each value of ``x_s`` (one bin search for all: a delivery's per-sample latencies)."""
        x = np.asarray(x_s, dtype=float).ravel()
        if not len(x):
            return
        np.add.at(self.counts, np.searchsorted(self.EDGES_S, x), 1)
        self.n += len(x)
        self.sum_s += float(x.sum())
        self.max_s = max(self.max_s, float(x.max()))
        self.recent.extend(x.tolist())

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
    source_status: str = ""             # a serial port's line counters (fusion.live.serial)
    last_sample: Optional[object] = None  # the newest per-sample estimates (fusion.live.propagate.SampleRows)
    sample_latency_p50_ms: float = float("nan")
    sample_latency_p99_ms: float = float("nan")
    solution_latency_p99_ms: float = float("nan")


@dataclass
class LiveSummary:
    """The end-of-run report (``format()`` for the terminal, ``as_dict()`` for JSON)."""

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
    sample_latency: Optional[dict] = None     # arrival of a gyro sample -> its per-sample estimate
    solution_latency: Optional[dict] = None   # arrival of a keyframe's closing sample -> the keyframe solution
    samples: int = 0                          # per-sample estimates emitted
    catch_up_samples: int = 0                 # of which during the post-alignment catch-up (not in the latency)
    closing_updates: int = 0                  # keyframes closed by a gyro gap or the end (not in the latency)

    def as_dict(self) -> dict:
        """The fields as a dict, the final update as its state (time, attitude, bias, covariances)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fin = d.pop("final")
        if fin is not None:
            d["final"] = {"t_ns": int(fin.t_ns), "q_ref_body_wxyz": fin.q_ref_body_wxyz,
                          "gyro_bias_body_rad_s": fin.gyro_bias_body_rad_s, "cov_att_ref_rad2": fin.cov_att_ref_rad2,
                          "cov_bias_rad2_s2": fin.cov_bias_rad2_s2}
        return d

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
        smp, kfs = self.sample_latency, self.solution_latency
        if smp and smp["updates"]:
            rows.append(("sample latency", f"{_pcts(smp)} over {smp['updates']} gyro samples (arrival -> the "
                                           f"per-sample estimate)" + (f"; {self.catch_up_samples} more in the "
                                                                      f"catch-up" if self.catch_up_samples else "")))
        if kfs and kfs["updates"]:
            rows.append(("solution latency", f"{_pcts(kfs)} (arrival of a keyframe's last sample -> its solution)"
                                             + (f"; {self.closing_updates} keyframes closed by a gap or the end "
                                                f"apart" if self.closing_updates else "")))
        if lat["updates"]:
            rows.append(("update latency", f"{_pcts(lat)} over {lat['updates']} updates (factors + solver + "
                                           f"marginals)"))
            rows.append(("  solver alone", _pcts(sol)))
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


def _pcts(d: dict) -> str:
    return f"p50 {d['p50_ms']:.2f} ms, p95 {d['p95_ms']:.2f} ms, p99 {d['p99_ms']:.2f} ms, max {d['max_ms']:.2f} ms"


def _fmt(v, fmt="{:+.3f}") -> str:
    return "[" + ", ".join(fmt.format(x) for x in v) + "]"
