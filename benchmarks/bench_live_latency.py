"""Latency of ``fusion live``: a paced 20 Hz serial session through a pseudo-terminal, the 20 Hz serial board
case and ``--speed max`` on a simulated orbit.

``paced``: ``fusion live --serial`` as a user runs it, in real time: the thesis board of tests/serial_board.py
(``FakeBoard``: a pty pair, ``lab-static`` lines at 20 Hz with +-5 ms jitter, three dropped lines, a burst of
garbage, a torn line and a 2 s unplug) read by ``fusion.live.serial.SerialSource`` into a ``LiveSession`` with
the recorder, for ``--paced-s`` (10 minutes by default, 60 s with ``--quick``). Per gyro line:

- sample latency: the line's arrival (the host clock's stamp, taken by the reader thread) to its per-sample
  estimate handed to the sinks (``LiveSession.sample_latency``): what the user sees;
- keyframe-solution latency: arrival of the line that closes a keyframe to that keyframe's solution
  (``solution_latency``), and inside it the update's work (factors + solver + marginals) and the solver +
  marginals alone, wall; the CPU time (``time.thread_time``) of the update and of the per-sample step;

then the counters against what the board injected, and ``fusion run`` on the recording.

Two more streams through ``fusion.live.LiveSession`` at full speed (no dashboard):

- ``serial``: the thesis board as ``fusion live --serial`` sees it: ``lab-static`` at 20 Hz gyro and
  magnetometer, the z rate filled with 0 (``--gyro-z-fill 0``), no accelerometer (the firmware prints none), a ground site, the model numbers and the
  alignment window of ``fusion.live.serial.open_serial_source``. Replayed at ``--serial-speed`` (default
  max: the update work is the same as in real time, a real-time run takes the stream's duration);
- ``orbit``: ``fusion live LOG --speed max`` on a simulated orbit (100 Hz gyro, 10 Hz magnetometer), the
  model numbers of ``fusion run``'s setup for that log; and the same paced at 1x (``--orbit-paced-s``).

At ``--speed max`` the stream is delivered 1 s at a time: a sample's latency runs from its delivery, so the
samples after a keyframe in the same delivery wait for that keyframe's update (their p50 is about an
update); paced, each message is delivered when due and its latency runs from then.

For each: per update (keyframe) the wall-clock latency the session measures (``Update.latency_s``: factors +
solver + estimate + marginals), the solver part alone (``Update.solver_latency_s``) and the process's CPU
time of the update (``time.thread_time`` around ``LiveEstimator._step``: the machine's load is left out of
it), as p50 / p99 / max; the load average (1 min) before and after each stream beside the numbers.

Baseline, measured in the same run: the bare GTSAM cost of an update of the same shape (an
``IncrementalFixedLagSmoother`` with the same lag, ISAM2 parameters and keyframe spacing, one Rot3
between-factor, one bias between-factor and the same number of ``MagFactor1`` per update, every value
read back with both marginals), built with constant objects outside the timed region: what the update
would cost if building the factors were free.

    .venv/bin/python benchmarks/bench_live_latency.py                # 10 min paced + 10 min serial + 1 h orbit
    .venv/bin/python benchmarks/bench_live_latency.py --quick        # 60 s paced, 60 s serial, 600 s orbit
    .venv/bin/python benchmarks/bench_live_latency.py --serial-s 60 --orbit-s 600 --paced-s 0 --profile

``--profile``: a cProfile of the updates only (inside ``_step``), top functions by own time.
Not part of the tests.
"""
from __future__ import annotations

import argparse
import cProfile
import dataclasses
import io
import os
import pstats
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

SITE = (19.43, -99.13, 2240.0)      # the serial test's site (tests/test_live_serial.py)


def _load() -> float:
    return os.getloadavg()[0]


class _Timed:
    """Wraps ``LiveEstimator._step`` (one keyframe update and the session's bookkeeping of it) and
    ``IncrementalGraph.step`` (factors + solver + estimate + marginals: the span of ``Update.latency_s``):
    thread CPU time of each per update and, optionally, a profile of the updates alone."""

    def __init__(self, estimator, profile: bool):
        from fusion.estimators.isam2 import IncrementalGraph
        self.cpu_s: list[float] = []
        self.cpu_core_s: list[float] = []
        self.prof = cProfile.Profile() if profile else None
        self._step = estimator._step
        estimator._step = self
        core = IncrementalGraph.step

        def timed_core(loop, k):
            c0 = time.thread_time()
            out = core(loop, k)
            self.cpu_core_s.append(time.thread_time() - c0)
            return out
        self._restore = (IncrementalGraph, core)
        IncrementalGraph.step = timed_core

    def restore(self) -> None:
        cls, core = self._restore
        cls.step = core

    def __call__(self):
        if self.prof is not None:
            self.prof.enable()
        c0 = time.thread_time()
        upd = self._step()
        self.cpu_s.append(time.thread_time() - c0)
        if self.prof is not None:
            self.prof.disable()
        return upd


class _Collect:
    """A LiveSession sink keeping every update's wall latency and solver part."""

    def __init__(self):
        self.lat_s: list[float] = []
        self.solver_s: list[float] = []
        self.n_mag: list[int] = []

    def on_update(self, upd, session) -> None:
        if upd.k > 0:
            self.lat_s.append(upd.latency_s)
            self.solver_s.append(upd.solver_latency_s)
            self.n_mag.append(upd.n_mag)

    def on_tick(self, session) -> None:
        pass

    def close(self) -> None:
        pass


def _hist(h) -> str:
    """p50 / p99 / max of a ``fusion.live.status.LatencyHistogram``, ms."""
    return f"{h.percentile_s(50) * 1e3:6.3f} / {h.percentile_s(99) * 1e3:6.3f} / {h.max_s * 1e3:7.3f}"


def paced_session(duration_s: float, tmp: str) -> dict:
    """The paced serial session of the module docstring; returns its numbers (and prints them)."""
    from fusion import live
    from fusion.cli import main as cli_main
    from fusion.estimators.setup import RunOptions
    from fusion.live.serial import SerialOptions, open_serial_source
    from fusion.simulate import simulate
    from fusion.types import Site
    from logs.reader import read_fused
    from tests.serial_board import FakeBoard, thesis_lines
    n = int(round(duration_s / 0.05))
    # faults at fixed fractions of the session (a 60 s one gets each once, as the 10-minute one)
    faults = dict(drop_at=(n // 10, n // 2, (9 * n) // 10), garbage_at=n // 6, garbage_lines=20, torn_at=n // 3,
                  disconnect_at=(2 * n) // 3, disconnect_s=2.0, jitter_s=0.005, seed=5)
    meas = simulate("lab-static", duration_s=duration_s + 2.0, seed=9, gyro_rate_hz=20.0, mag_rate_hz=20.0)
    link = os.path.join(tmp, "ttyBENCH")
    board = FakeBoard(thesis_lines(meas)[:n], link, **faults)
    source, setup, recorder_class, extra = open_serial_source(
        SerialOptions(port=link, gyro_z_fill_deg_s=0.0), RunOptions(), site=Site(*SITE))
    rec_path = os.path.join(tmp, "paced.mcap")
    recorder = recorder_class(rec_path, "fixed-lag (live)", setup.config.frame)
    sink = _Collect()
    session = live.LiveSession(source, setup.config, live.LiveOptions(speed=1.0, duration_s=duration_s + 1.5),
                               sinks=[sink, recorder] + extra)
    timed = _Timed(session.estimator, False)
    emit = session._emit_samples
    emit_cpu: list = []

    def timed_emit():                          # the calls that emitted estimates (not the empty ones)
        n0, c0 = session.samples, time.thread_time()
        emit()
        if session.samples > n0:
            emit_cpu.append(time.thread_time() - c0)
    session._emit_samples = timed_emit
    load0, wall0, cpu0 = os.getloadavg(), time.perf_counter(), time.process_time()
    board.start()
    try:
        summary = session.run()
    finally:
        timed.restore()
        board.stop()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    load1 = os.getloadavg()
    path = recorder.close()
    inj, got = board.injected, source.counts()
    keys = ("lines_malformed", "lines_partial", "disconnects", "lines_dropped", "gaps", "lines_missed_disconnected")
    counters_ok = got["lines_ok"] == inj["lines_sent_whole"] and all(got[k] == inj[k] for k in keys)
    rerun = os.path.join(tmp, "paced_rerun.mcap")
    import contextlib
    with contextlib.redirect_stdout(io.StringIO()):
        rc = cli_main(["run", path, "-o", rerun, "--estimator", "fixed-lag"]) if path else -1
    n_rows = len(read_fused(path).t_ns) if path else 0
    emit_cpu = emit_cpu or [0.0]
    print(f"\npaced: fusion live --serial through a pty, {meas.source} lines at 20 Hz, real time, {duration_s:g} s; "
          f"{summary.updates} updates, {summary.samples} per-sample estimates; wall {wall:.1f} s, process CPU "
          f"{cpu:.1f} s; load average {load0[0]:.2f} {load0[1]:.2f} -> {load1[0]:.2f} {load1[1]:.2f}")
    print("  per line / keyframe, ms                p50 /    p99 /     max")
    print(f"  sample latency (arrival -> estimate) {_hist(session.sample_latency)}   ({session.sample_latency.n} lines)")
    print(f"  keyframe solution latency           {_hist(session.solution_latency)}   (arrival -> solution)")
    print(f"    update work (factors+solver+marg.) {_hist(session.latency)}")
    print(f"    solver + marginals                 {_hist(session.solver_latency)}")
    print(f"  CPU time of the update              {_pct(timed.cpu_core_s)}")
    print(f"  CPU time of the per-sample step     {_pct(emit_cpu)}")
    print(f"  counters: {'equal to' if counters_ok else 'DIFFERENT FROM'} the injected faults "
          f"({', '.join(f'{k} {got[k]}' for k in keys)}; injected {', '.join(f'{k} {inj[k]}' for k in keys)}); "
          f"late updates {summary.late_updates}, late lines {summary.late_messages}")
    print(f"  recording: {n_rows if path else 'NO FILE'} /fusion/imu rows ({summary.samples} per-sample estimates, "
          f"{summary.updates} keyframes); fusion run on it: exit {rc}")
    return {"sample": session.sample_latency, "solution": session.solution_latency, "update": session.latency,
            "counters_ok": counters_ok, "rerun_rc": rc, "n_mag": 20}


def _pct(x_s, skip: int = 0) -> str:
    x = np.asarray(x_s[skip:] or x_s) * 1e3
    return f"{np.percentile(x, 50):6.3f} / {np.percentile(x, 99):6.3f} / {x.max():7.3f}"


def serial_case(duration_s: float, seed: int = 9):
    """(Measurements, EstimatorConfig) of the 20 Hz thesis board (see the module docstring)."""
    from fusion.estimators.setup import RunOptions, resolve
    from fusion.live.serial import GROUND_ALIGN_WINDOW_S
    from fusion.simulate import simulate
    from fusion.types import Site
    meas = simulate("lab-static", duration_s=duration_s, seed=seed, gyro_rate_hz=20.0, mag_rate_hz=20.0)
    omega = np.array(meas.omega_body_rad_s)
    omega[:, 2] = 0.0                                  # --gyro-z-fill 0: the firmware prints no z rate
    site = Site(*SITE) if meas.site is None else meas.site
    # the thesis board's lines carry no accelerometer: none here either (and so no rest factors)
    meas = dataclasses.replace(meas, omega_body_rad_s=omega, site=site, accel_body_m_s2=None)
    # the serial source's position record: the site and the board's sensor profile, no data (fusion/live/serial.py)
    n = 40
    g_t = meas.gyro_t_ns[:n]
    position = dataclasses.replace(meas, gyro_t_ns=g_t, omega_body_rad_s=np.zeros((n, 3)), mag_t_ns=g_t.copy(),
                                   b_body_T=np.full((n, 3), np.nan), accel_body_m_s2=None, truth=None)
    config = resolve(position, RunOptions()).config
    config = dataclasses.replace(config, align_window_s=min(config.align_window_s, GROUND_ALIGN_WINDOW_S))
    return meas, config


def orbit_case(duration_s: float, seed: int = 0):
    from fusion.estimators.setup import RunOptions, resolve
    from fusion.simulate import simulate
    meas = simulate("orbit", duration_s=duration_s, seed=seed)
    return meas, resolve(meas, RunOptions()).config


def run_stream(name: str, meas, config, speed, profile: bool) -> dict:
    from fusion import live
    source = live.LogReplay(meas, config.frame)
    sink = _Collect()
    load0, wall0, cpu0 = _load(), time.perf_counter(), time.process_time()
    session = live.LiveSession(source, config, live.LiveOptions(speed=speed), sinks=[sink])
    timed = _Timed(session.estimator, profile)
    try:
        session.run()
    finally:
        timed.restore()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    load1 = _load()
    n_mag = float(np.mean(sink.n_mag)) if sink.n_mag else 0.0
    print(f"\n{name}: {source.description}, {len(sink.lat_s)} updates, keyframes every {config.keyframe_dt_s:g} s, "
          f"lag {config.lag_s:g} s, {n_mag:.1f} magnetometer samples a keyframe; speed "
          f"{'max' if speed is None else f'{speed:g}x'}; wall {wall:.1f} s, process CPU {cpu:.1f} s; "
          f"load average {load0:.2f} -> {load1:.2f}")
    print("  per update, ms                      p50 /    p99 /     max")
    print(f"  sample latency (per gyro sample) {_hist(session.sample_latency)}   (delivery -> per-sample estimate, "
          f"{session.sample_latency.n} samples)")
    print(f"  keyframe solution latency      {_hist(session.solution_latency)}   (delivery -> solution)")
    print(f"  latency (wall, session's)      {_pct(sink.lat_s)}")
    print(f"  solver + marginals (wall)      {_pct(sink.solver_s)}")
    print(f"  CPU time of the update         {_pct(timed.cpu_core_s)}   (the latency's span)")
    print(f"  CPU time with bookkeeping      {_pct(timed.cpu_s[1:])}   (LiveEstimator._step)")
    if timed.prof is not None:
        s = io.StringIO()
        pstats.Stats(timed.prof, stream=s).sort_stats("tottime").print_stats(22)
        print("\n".join(s.getvalue().splitlines()[:48]))
    return {"lat_s": sink.lat_s, "solver_s": sink.solver_s, "cpu_s": timed.cpu_core_s, "n_mag": n_mag,
            "load": (load0, load1)}


def bare_gtsam_baseline(config, n_updates: int, n_mag: int, idle_s: float = 0.0) -> dict:
    """The bare GTSAM update of the same shape, factors made outside the timed region (module docstring);
    ``idle_s`` > 0: the thread sleeps that long before each update, as a paced session waits for its lines
    (the machine's idle penalty: caches and predictors are cold when the work resumes)."""
    import gtsam

    from factors import B, R
    from fusion.estimators.graph import isam2_params
    smoother = gtsam.IncrementalFixedLagSmoother(config.lag_s, isam2_params(config))
    rng = np.random.default_rng(1)
    step = gtsam.Rot3.Expmap(np.array([0.0, 0.0, 0.01]))
    mag_model = gtsam.noiseModel.Isotropic.Sigma(3, 300.0)
    rot_model = gtsam.noiseModel.Isotropic.Sigma(3, 0.002)
    bias_model = gtsam.noiseModel.Isotropic.Sigma(3, 1e-5)
    ref = gtsam.Unit3(np.array([0.3, 0.1, 0.9]))
    g, v, ts = gtsam.NonlinearFactorGraph(), gtsam.Values(), gtsam.FixedLagSmootherKeyTimestampMap()
    g.add(gtsam.PriorFactorRot3(R(0), gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    g.add(gtsam.PriorFactorVector(B(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
    v.insert(R(0), gtsam.Rot3())
    v.insert(B(0), np.zeros(3))
    ts.insert((R(0), 0.0))
    ts.insert((B(0), 0.0))
    smoother.update(g, v, ts)
    Rk = gtsam.Rot3()
    wall, cpu = [], []
    for k in range(n_updates):
        Rn = Rk.compose(step)
        g, v, ts = gtsam.NonlinearFactorGraph(), gtsam.Values(), gtsam.FixedLagSmootherKeyTimestampMap()
        g.add(gtsam.BetweenFactorRot3(R(k), R(k + 1), step, rot_model))
        g.add(gtsam.BetweenFactorVector(B(k), B(k + 1), np.zeros(3), bias_model))
        meas_b = Rn.unrotate(np.array([0.3, 0.1, 0.9]) * 40000.0)
        for _ in range(n_mag):
            g.add(gtsam.MagFactor1(R(k + 1), meas_b + rng.normal(0, 300.0, 3), 40000.0, ref, np.zeros(3), mag_model))
        v.insert(R(k + 1), Rn)
        v.insert(B(k + 1), np.zeros(3))
        t = (k + 1) * config.keyframe_dt_s
        ts.insert((R(k + 1), t))
        ts.insert((B(k + 1), t))
        if idle_s > 0:
            time.sleep(idle_s)
        w0, c0 = time.perf_counter(), time.thread_time()
        smoother.update(g, v, ts)
        Rk = smoother.calculateEstimateRot3(R(k + 1))
        smoother.calculateEstimateVector(B(k + 1))
        smoother.marginalCovariance(R(k + 1))
        smoother.marginalCovariance(B(k + 1))
        wall.append(time.perf_counter() - w0)
        cpu.append(time.thread_time() - c0)
    return {"wall_s": wall, "cpu_s": cpu}


def main(argv=None) -> int:
    from common import machine
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--serial-s", type=float, default=600.0, help="serial stream, simulated s (default 600)")
    ap.add_argument("--serial-speed", default="max",
                    help="replay speed of the serial stream: max or a factor (1: real time)")
    ap.add_argument("--orbit-s", type=float, default=3600.0, help="orbit stream, simulated s (default 3600; 0: skip)")
    ap.add_argument("--paced-s", type=float, default=None,
                    help="paced serial session through a pty, real-time s (default 600, --quick 60; 0: skip)")
    ap.add_argument("--orbit-paced-s", type=float, default=None,
                    help="the orbit paced at 1x (100 Hz gyro), s of stream (default 300, --quick 150; the first "
                         "~100 s align; 0: skip)")
    ap.add_argument("--quick", action="store_true",
                    help="short defaults: paced 60 s, serial 60 s, orbit 600 s, orbit paced 150 s")
    ap.add_argument("--profile", action="store_true", help="cProfile of the updates (top functions by own time)")
    args = ap.parse_args(argv)
    if args.quick:
        args.serial_s = min(args.serial_s, 60.0)
        args.orbit_s = min(args.orbit_s, 600.0)
    paced_s = (60.0 if args.quick else 600.0) if args.paced_s is None else args.paced_s
    orbit_paced_s = (150.0 if args.quick else 300.0) if args.orbit_paced_s is None else args.orbit_paced_s
    print(f"bench_live_latency: {machine()}; load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    results = {}
    paced = None
    if paced_s > 0:
        import tempfile
        with tempfile.TemporaryDirectory() as tmp:
            paced = paced_session(paced_s, tmp)
    if args.serial_s > 0:
        meas, config = serial_case(args.serial_s)
        speed = None if args.serial_speed == "max" else float(args.serial_speed)
        results["serial"] = (config, run_stream("serial 20 Hz (thesis board)", meas, config, speed, args.profile))
    if args.orbit_s > 0:
        meas, config = orbit_case(args.orbit_s)
        results["orbit"] = (config, run_stream("orbit --speed max", meas, config, None, args.profile))
    if orbit_paced_s > 0:
        meas, config = orbit_case(orbit_paced_s)
        results["orbit paced"] = (config, run_stream("orbit paced at 1x (a 100 Hz gyro line every 10 ms)", meas,
                                                     config, 1.0, False))
    if paced is not None:
        meas, config = serial_case(60.0)
        load0 = _load()
        base = bare_gtsam_baseline(config, 600, 20)
        print(f"\nbaseline for paced: bare GTSAM fixed-lag update of the same shape, back to back (600 updates, 20 "
              f"MagFactor1 each, lag {config.lag_s:g} s); load average {load0:.2f} -> {_load():.2f}")
        print(f"  wall, ms p50 / p99 / max       {_pct(base['wall_s'], 1)}")
        print(f"  CPU,  ms p50 / p99 / max       {_pct(base['cpu_s'], 1)}")
        idle = bare_gtsam_baseline(config, 400, 20, idle_s=0.05)
        w0, w1 = np.asarray(base["wall_s"][1:]), np.asarray(idle["wall_s"][1:])
        print(f"  the same after 50 ms idle each (a 20 Hz line's wait), wall p50 / p99 / max "
              f"{_pct(idle['wall_s'], 1)}: {np.percentile(w1, 50) / np.percentile(w0, 50):.2f}x / "
              f"{np.percentile(w1, 99) / np.percentile(w0, 99):.2f}x back to back (this machine's idle penalty: "
              f"the paced session's work is inflated alike)")
    for name, (config, r) in results.items():
        n = min(len(r["lat_s"]), 2000)
        load0 = _load()
        base = bare_gtsam_baseline(config, n, max(1, int(round(r["n_mag"]))))
        print(f"\nbaseline for {name}: bare GTSAM fixed-lag update of the same shape ({n} updates, "
              f"{max(1, int(round(r['n_mag'])))} MagFactor1 each, lag {config.lag_s:g} s); load average "
              f"{load0:.2f} -> {_load():.2f}")
        print(f"  wall, ms p50 / p99 / max       {_pct(base['wall_s'], 1)}")
        print(f"  CPU,  ms p50 / p99 / max       {_pct(base['cpu_s'], 1)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
