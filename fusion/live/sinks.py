"""Sinks of a live session: the plain and rich terminal dashboards and the Foxglove WebSocket stream."""
from __future__ import annotations

import math
import sys
import time

import numpy as np

from fusion.defaults import DEFAULT_HOST, DEFAULT_PORT
from fusion.errors import ConfigError
from fusion.live.estimator import UNOBSERVABLE_SIGMA_DEG, Update
from fusion.live.session import BEHIND_WARN_S
from fusion.live.status import LiveStatus, _fmt
from fusion.units import DEG_H_PER_RAD_S, NT_PER_T, RAD2DEG

PLAIN_EVERY_S = 10.0             # plain status line every 10 s of stream time ...
PLAIN_MIN_WALL_S = 1.0           # ... but at most one a second of wall time
TTY_REFRESH_S = 0.25             # rich dashboard refresh
TOPIC_TF = "/tf"
BODY_FRAME = "body"
TRUTH_BODY_FRAME = "body_truth"
# the fused file's topics (logs.writer.FUSED_SCHEMAS: same names, types and bytes) and two of the stream's own
FOXGLOVE_TOPICS = (TOPIC_TF, "/fusion/imu", "/fusion/gyro_bias", "/fusion/gyro_bias_sigma", "/fusion/attitude_sigma_ref",
                   "/fusion/mag_residual", "/fusion/attitude_sigma", "/fusion/latency")
FOXGLOVE_TRUTH_TOPICS = ("/fusion/attitude_error", "/truth/gyro_bias")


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
    smp = st.last_sample
    if smp is not None and len(smp):
        ypr_now = Rotation.from_quat(smp.q_ref_body_wxyz[-1][[1, 2, 3, 0]]).as_euler("ZYX", degrees=True)
        sig_now = np.sqrt(np.maximum(np.diag(smp.cov_att_ref_rad2[-1]), 0.0)) * RAD2DEG
        rows.append(("attitude now", f"yaw/pitch/roll {_fmt(ypr_now, '{:+.2f}')} deg, sigma {_fmt(sig_now, '{:.3f}')} "
                                     f"deg ({(smp.t_ns[-1] - smp.kf_t_ns) * 1e-9:.2f} s of gyro since keyframe "
                                     f"{smp.k})"))
    rows.append(("latency", f"sample p50 {st.sample_latency_p50_ms:.3f} ms  p99 {st.sample_latency_p99_ms:.3f} ms;  "
                            f"keyframe solution p99 {st.solution_latency_p99_ms:.2f} ms;  update p50 "
                            f"{st.latency_p50_ms:.2f} ms  p99 {st.latency_p99_ms:.2f} ms  "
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
                               "behind_s": ("number", "how far the stream is behind schedule"),
                               "sample_p99_ms": ("number", "per-sample estimate latency, 99th percentile so far")}))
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
                       "p99_ms": session.latency.percentile_s(99) * 1e3, "behind_s": session.behind_s,
                       "sample_p99_ms": session.sample_latency.percentile_s(99) * 1e3}, log_time=t)
        self.server.broadcast_time(t)

    def on_samples(self, rows, session) -> None:
        """The per-sample estimate: ``/fusion/imu``, ``/tf`` and the attitude sigma at every gyro sample (the
        bias topics with the keyframe solution's bias, held), the bytes a recording holds."""
        from logs.writer import fused_messages
        n = len(rows)
        for topic, _schema, log_time, payload in fused_messages(
                self.frame, rows.t_ns, rows.q_ref_body_wxyz, np.repeat(rows.gyro_bias_body_rad_s[None], n, axis=0),
                rows.cov_att_ref_rad2, np.repeat(rows.cov_bias_rad2_s2[None], n, axis=0), rows.omega_body_rad_s):
            channel = self._raw.get(topic)
            if channel is not None:
                channel.log(payload, log_time=log_time)
        self.server.broadcast_time(int(rows.t_ns[-1]))

    def on_tick(self, session) -> None:
        pass

    def close(self) -> None:
        self.server.stop()
