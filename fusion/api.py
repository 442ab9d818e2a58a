"""The library face: the calls `fusion run` makes, for a notebook or another program (DESIGN: api).

    from fusion import read_log, estimate, write_fused
    meas = read_log("flight.mcap")
    run = estimate(meas, "isam2")                 # or estimate(meas, "batch", frame="enu", declination_deg=0)
    print(run.summary["accuracy_per_sample"])     # the same summary `fusion run --json` writes
    write_fused("flight.fused.mcap", run, copy_from="flight.mcap")

and the live engine as an iterator of updates:

    session = live_updates("flight.mcap", "fixed-lag", lag_s=10)   # live_updates(): the orbit stream
    for upd in session:                           # fusion.live.Update, one per keyframe, as it is solved
        print(upd.t_ns, upd.q_ref_body_wxyz, upd.gyro_bias_body_rad_s)
    print(session.summary.format())               # what `fusion live` prints at the end

``estimate`` resolves the options with the log (``fusion.estimators.setup.resolve``: every model number and
its source), runs the estimator, the attitude at every gyro sample, the summary, and for isam2 the MEKF
check beside it, exactly as the CLI does: the CLI is a thin layer over these calls.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Optional

from fusion.errors import ConfigError, FusionError
from fusion.estimators.setup import RunOptions, Setup, resolve
from fusion.types import Estimate, Measurements


@dataclass(frozen=True)
class Run:
    """One estimation: the estimator's epochs, the attitude at every gyro sample, the summary, the setup."""

    estimate: Estimate
    dense: Estimate
    summary: dict
    setup: Setup
    mekf: Optional[Estimate] = None
    meas: Optional[Measurements] = None     # the input (for the fused file's diagnostic topics)


def read_log(path, *, site=None, orbit=None, imu_topic=None, mag_topic=None, mag_calibration=None) -> Measurements:
    """A log as Measurements (``logs.reader.read_log``; ``orbit``, a ``fusion.types.Orbit``, replaces or supplies the
    log's), with a magnetometer calibration file applied."""
    from fusion import heap
    heap.tune()                  # large arrays in their own mappings, given back when freed (fusion/heap.py)
    from logs.reader import read_log as _read
    meas = _read(path, imu_topic=imu_topic, mag_topic=mag_topic, site=site, orbit=orbit)
    if mag_calibration:
        from fusion.calibrate import apply_mag_calibration, load_mag_calibration
        meas = apply_mag_calibration(meas, load_mag_calibration(mag_calibration))
    return meas


def estimate(meas: Measurements, estimator: str = "isam2", options: Optional[RunOptions] = None, *,
             check: bool = True, output_rate_hz: Optional[float] = None, progress=None, mekf_progress=None,
             **option_fields) -> Run:
    """Estimate attitude and gyro bias (module docstring). ``option_fields`` are RunOptions fields
    (``frame='enu'``, ``declination_deg=0``, ...), applied over ``options``."""
    from fusion.estimators import get_estimator
    from fusion.estimators.dense import dense_estimate
    from fusion.metrics import accuracy, summary
    options = replace(options or RunOptions(), **option_fields)
    if output_rate_hz is not None and not (output_rate_hz > 0):
        raise ConfigError(f"output_rate_hz: expected a rate in Hz > 0, got {output_rate_hz!r}")
    from fusion import heap, timing
    heap.tune()
    heap.trim()                  # what reading the log freed (fusion/heap.py)
    fn = get_estimator(estimator)
    with timing.phase("setup"):
        setup = resolve(meas, options)
    config = setup.config
    from fusion.estimators.base import with_heading_reference_sigma
    with timing.phase("estimate"):
        est = fn(meas, config, progress=progress)
    with timing.phase("second start"):
        # the alignment's zero-bias assumption checked against an attitude-free bias (fusion.second_start)
        from fusion.second_start import second_start
        est, config, _ = second_start(meas, config, est, fn, progress=progress)
    heap.trim()                  # the solver's graph is gone: its pages back before the dense output
    est = with_heading_reference_sigma(est, config)
    with timing.phase("metrics"):
        s = summary(est, meas, config)
    s["model"] = setup.model_json()
    # once each: the setup and build_problem can reach the same finding (e.g. the dip against gravity checked
    # against IGRF and against a local field that kept IGRF's dip)
    found = list(setup.warnings) + list(s["diagnostics"].get("warnings") or [])
    s["diagnostics"]["warnings"] = list(dict.fromkeys(found))
    mekf = None
    if estimator == "isam2" and check:
        # the design card's check: the iSAM2 estimate against a Kalman filter (the MEKF) on the same log
        from fusion.compare import mekf_agreement
        with timing.phase("mekf check"):
            mekf = with_heading_reference_sigma(get_estimator("mekf")(meas, config, progress=mekf_progress), config)
            try:
                ag = mekf_agreement(est, mekf)
            except FusionError as exc:
                raise FusionError(f"{meas.source}: {exc}") from None
        ag["mekf_converge_time_s"] = mekf.diagnostics.get("converge_time_s")
        if config.gyro_calibration:
            # the MEKF has no scale / cross-axis state: where the graph needs one the two differ by its effect
            ag["note"] = ("the MEKF has no gyro scale / cross-axis state (on in the graph here): a disagreement "
                          "is that state's effect, not a check of it")
        s["mekf_agreement"] = ag
    with timing.phase("dense output"):
        dense = dense_estimate(est, meas, config, output_rate_hz=output_rate_hz)
        # the blend's freed temporaries back to the system: without it they stayed resident beside the
        # output (an hour of 100 Hz gyro: 399 -> 348 MiB RSS with the 80 MiB output held; issue #17)
        heap.trim()
    with timing.phase("metrics"):
        acc_dense = accuracy(dense, meas)
        heap.trim()              # its per-sample temporaries (~60 MiB an hour stayed resident) before the write
    if acc_dense is not None:
        s["accuracy_per_sample"] = acc_dense
    return Run(est, dense, s, setup, mekf, meas)


def write_fused(path, run: Run, *, copy_from=None) -> None:
    """The fused MCAP of a Run (``logs.writer.write_fused``: /fusion/imu at every gyro sample)."""
    from logs.writer import write_fused as _write
    extras = None
    if run.meas is not None:                 # /tf body_truth, /fusion/mag_residual, /fusion/attitude_error
        from fusion.output_extras import run_extras
        extras = run_extras(run.estimate, run.meas, run.setup.config, run.dense)
        from fusion import heap
        heap.trim()                          # its problem arrays, freed (an hour: 36 MiB stayed resident)
    _write(str(path), run.estimate, copy_from=None if copy_from is None else str(copy_from), dense=run.dense,
           extras=extras)


@dataclass
class LiveRun:
    """A live session (``fusion.live.LiveSession``) as an iterator of ``fusion.live.Update``s; ``summary``
    (a ``fusion.live.LiveSummary``) is set once the iteration has ended."""

    session: object
    setup: Setup

    def __iter__(self):
        return self.session.iter_updates()

    @property
    def summary(self):
        return self.session.summary

    def stop(self, reason: str = "stopped by the caller") -> None:
        """Ask the session to stop (from another thread, or a sink): the data already in is still processed."""
        self.session.stop.request(reason)


def live_updates(log=None, estimator: str = "fixed-lag", options: Optional[RunOptions] = None, *, speed=None,
         duration_s=None, seed: int = 0, site=None, serial=None, sinks=(), **option_fields) -> LiveRun:
    """The live engine of ``fusion live`` (``fusion.live``): a log streamed from disk (``log``), a board
    on a serial port (``serial``: ``fusion.live.serial.SerialOptions``), else the simulated orbit stream
    (``seed``), estimated incrementally by ``estimator`` (fixed-lag | isam2). ``speed`` x real time, None
    (default) as fast as it goes; ``duration_s`` of stream at most; ``sinks`` get every update as in
    ``fusion live`` (``fusion.live.Recorder(path, ...)``, a dashboard). ``option_fields`` are RunOptions
    fields, applied over ``options``; the configuration is resolved as ``estimate`` does, against the
    source's first data."""
    from fusion.live import LiveOptions, LiveSession, open_source
    options = replace(options or RunOptions(), **option_fields)
    live_options = LiveOptions(speed=speed, duration_s=duration_s, estimator=estimator)
    source, setup, _, source_sinks = open_source(log, options, serial=serial, seed=seed, site=site)
    session = LiveSession(source, setup.config, live_options, list(sinks) + list(source_sinks))
    return LiveRun(session, setup)
