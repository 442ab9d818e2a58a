"""``fusion live --serial PORT``: a board printing gyro + magnetometer lines on a serial port, as one more
source of the live engine (``fusion.live.session.LiveSession``: the same estimator, dashboard, Foxglove stream and
``--record``).

    fusion live --serial /dev/ttyACM0 --site 19.43,-99.13,2240 --gyro-z-fill 0 [--baud 9600]
                [--format thesis|csv] [--period 0.05] [--record OUT.mcap] [--foxglove]

Lines: ``logs.serial_lines`` (the thesis firmware's printf line, as ``fusion import serial`` reads it, or
a CSV with a header naming columns and units). The port: pyserial, read in the source's background
thread (``fusion.live.sources._Prefetch``), the lines handed to the session as soon as they arrived (a block
of whatever came; an empty block after ``BLOCK_S`` = 0.5 s without any). The session delivers each line at its
arrival (``SerialSource.arrival_s``) and measures the per-sample estimate's latency from it; the site's IGRF
reference is computed once an hour, outside the line path.

Time
----
The lines carry no clock (the thesis firmware's do not; a CSV's ``t_s`` column is ignored), so each is
stamped on arrival with the host clock: UTC read once at the start, the monotonic clock after it (an NTP
step cannot reorder samples). Lines that arrive in one read (the reader was late, or the USB adapter
packs them) are spaced back from the arrival by the line period; stamps are strictly increasing.

The stamps are checked against the firmware's period (``--period``, default 0.05 s): ``LineClock`` keeps
the lower envelope of the arrival times on the period grid (a late read only delays, it never makes a line
early) and counts a line k periods after the envelope's prediction as k - 1 dropped lines (a gap), with
``LATE_TOLERANCE`` = 0.9 of a period of lateness before that happens. The period actually kept is
measured (median of the intervals, the first 20 lines before any gap is counted), and jitter is the RMS spread of
the single-step intervals; a measured
period more than ``PERIOD_WARN`` = 5 % from ``--period`` is reported and counting then uses the measured
one (at 9600 baud a ~120-byte thesis line takes 0.125 s to send: the firmware cannot keep 50 ms).

Faults, never a crash
---------------------
- garbage and lines that do not parse: counted (``lines_malformed``); a line torn in transit merges with
  the next and shows as one malformed line and two dropped ones;
- partial lines: bytes without a newline when the device goes away, or more than ``MAX_LINE_BYTES``
  without one, are discarded and counted (``lines_partial``);
- the device unplugged (a read error): reported, the port closed and reopened every ``REOPEN_EVERY_S``
  until it comes back (same path: a ``/dev/serial/by-id`` link survives re-enumeration best); the lines
  missed meanwhile are counted apart (``lines_missed_disconnected``), the estimator restarts after the gap
  as after any gyro gap (the bias carried over), and ``--record`` keeps both sides of it.

``--site`` is required: a board on the bench is on the ground and the IGRF reference needs where. At a
fixed site the reference field does not sweep, so the alignment waits ``GROUND_ALIGN_WINDOW_S`` = 5 s
(not the orbit's up-to-300 s window) and, without an accelerometer, is a single-vector alignment whose
rotation about the field is reported as weak. ``--gyro-z-fill DEG_S`` replaces the thesis firmware's
``Z: f``; the rate about z is then not measured and the summary says that z is held by the magnetometer
alone.

``--record OUT.mcap`` writes the session as an input log (``/imu``, ``/mag``, the site, an ``import``
record with the counters) with the estimate's output topics (``logs.writer.write_recording``): ``fusion
run OUT.mcap`` estimates it again, ``fusion report`` shows it. The samples are kept in memory until then
(~60 bytes a line: 100 MB for a day at 20 Hz).
"""
from __future__ import annotations

import math
import os
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np

from fusion.defaults import DEFAULT_BAUD, DEFAULT_PERIOD_S
from fusion.errors import ConfigError, LogError
from fusion.live.line_clock import LineClock
from fusion.live.recorder import Recorder
from fusion.live.sources import Block, _with_reference

BLOCK_S = 0.5                    # lines handed to the session per block
HANDOVER_MARGIN_S = 0.005       # a block is handed over this long after its end (a line stamped just before)
READ_TIMEOUT_S = 0.02            # pyserial read timeout (the thread checks the block end this often)
REOPEN_EVERY_S = 0.25            # reopen attempts while the device is away
MAX_LINE_BYTES = 1024            # longer without a newline: a flood of noise, discarded as partial
GROUND_ALIGN_WINDOW_S = 5.0
REFERENCE_EVERY_S = 3600.0       # the site's IGRF reference is recomputed this often


def _open_port(port: str, baud: int):
    import serial
    return serial.Serial(port, baudrate=baud, timeout=READ_TIMEOUT_S)


class SerialSource:
    """A serial port's lines as ``fusion.live.sources.Block``s of ``BLOCK_S`` seconds on the host clock."""

    is_log = False
    has_truth = False

    def __init__(self, port: str, parser, *, site, baud: int = DEFAULT_BAUD, period_s: float = DEFAULT_PERIOD_S,
                 block_s: float = BLOCK_S, open_port=_open_port):
        from fusion.types import Measurements
        if not (isinstance(baud, int) and baud > 0):
            raise ConfigError(f"--baud: expected a positive integer, got {baud!r}")
        if not (math.isfinite(period_s) and period_s > 0):
            raise ConfigError(f"--period: expected a line period in seconds > 0, got {period_s!r}")
        if site is None:
            raise ConfigError(f"--serial {port}: expected --site LAT,LON,ALT_M (a board on the bench is on the "
                              f"ground; the IGRF reference field needs where), got none")
        self.port, self.baud, self.parser, self.period_s = port, baud, parser, float(period_s)
        self.block_ns = int(block_s * 1e9)
        self._open = open_port
        try:
            self._ser = open_port(port, baud)
        except Exception as exc:                  # pyserial's SerialException, or OSError
            raise ConfigError(f"--serial {port}: expected a serial device to read, got: {exc}") from None
        self._utc0_ns, self._mono0_ns = time.time_ns(), time.monotonic_ns()
        self._perf0_s = time.perf_counter()       # the session's wall clock at the same instant
        self.clock = LineClock(period_s)
        self.notes: queue.SimpleQueue = queue.SimpleQueue()
        self.counters = {"lines_ok": 0, "lines_malformed": 0, "lines_partial": 0, "lines_blank": 0, "headers": 0,
                         "disconnects": 0, "reconnects": 0, "gyro_z_filled": 0}
        self.connected = True
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._period_noted = False
        self.config = None                        # set by open_serial_source: the frame of the reference
        self._ref = None
        self.keep_measurements = False
        self._rec_t: list = []
        self._rec_w: list = []
        self._rec_b: list = []
        self._last_stamp = -1
        self._lost_at: Optional[float] = None
        self._next_try = 0.0
        self._line_no = 0
        self._reader: Optional[threading.Thread] = None
        self._a = 0                               # start of the next block (host clock)
        self._pending: deque = deque()            # stamped lines not handed over yet
        self._last_handed = -1
        self.description = f"serial {port} ({parser.name} lines, {baud} baud, {self.period_s:g} s period)"
        n = 40
        g_t = self._utc0_ns + np.rint(np.arange(n) * self.period_s * 1e9).astype(np.int64)
        self.position = Measurements(gyro_t_ns=g_t, omega_body_rad_s=np.zeros((n, 3)), mag_t_ns=g_t.copy(),
                                     b_body_T=np.full((n, 3), np.nan), site=site, source=port,
                                     sensor_profile=dict(parser.sensor_profile))

    # -- the host clock ------------------------------------------------------------------------
    def now_ns(self) -> int:
        return self._utc0_ns + (time.monotonic_ns() - self._mono0_ns)

    def arrival_s(self, t_ns: int) -> float:
        """The session's wall time (``time.perf_counter``) of the host-clock stamp ``t_ns``: when the line
        arrived (the session delivers each line then, and measures its latency from it)."""
        return self._perf0_s + (int(t_ns) - self._utc0_ns) * 1e-9

    def stamp_ns_at(self, wall_s: float) -> int:
        """The host-clock stamp of the session's wall time ``wall_s`` (``arrival_s``'s inverse)."""
        return self._utc0_ns + int(round((wall_s - self._perf0_s) * 1e9))

    # -- the port ------------------------------------------------------------------------------
    def _lost(self, exc, buf: bytearray) -> None:
        try:
            self._ser.close()
        except Exception:
            pass
        self._ser = None
        self.connected = False
        self.counters["disconnects"] += 1
        if buf.strip():
            self.counters["lines_partial"] += 1
        buf.clear()
        self.clock.mark_disconnect()
        self._lost_at = time.monotonic()
        self._next_try = self._lost_at + REOPEN_EVERY_S
        self.notes.put(f"live: serial {self.port}: device lost ({exc}); estimating on what arrived, reopening "
                       f"every {REOPEN_EVERY_S:g} s")

    def _try_reopen(self) -> None:
        now = time.monotonic()
        if now < self._next_try:
            self._stop.wait(min(self._next_try - now, REOPEN_EVERY_S))
            return
        self._next_try = now + REOPEN_EVERY_S
        try:
            self._ser = self._open(self.port, self.baud)
        except Exception:
            return
        self.connected = True
        self.counters["reconnects"] += 1
        self.notes.put(f"live: serial {self.port}: reopened after {now - self._lost_at:.1f} s")

    # -- lines ---------------------------------------------------------------------------------
    def _take(self, raw_lines: list, t_arrival_ns: int) -> None:
        ok = []
        for raw in raw_lines:
            self._line_no += 1
            text = raw.decode("utf-8", errors="replace").rstrip("\r")
            try:
                p = self.parser.parse(text)
            except LogError as exc:
                raise type(exc)(f"--serial {self.port}: line {self._line_no}: {exc}") from None
            if p.kind == "ok":
                ok.append(p)
            else:
                self.counters[{"blank": "lines_blank", "header": "headers"}.get(p.kind, "lines_malformed")] += 1
        P = int(self.clock.period_ns)
        for i, p in enumerate(ok):
            t = t_arrival_ns - (len(ok) - 1 - i) * P        # read together: spaced back by the period
            t = max(t, self._last_stamp + 1)
            self._last_stamp = t
            self.clock.arrive(t, same_read=i > 0)
            self.counters["lines_ok"] += 1
            self.counters["gyro_z_filled"] += int(p.gyro_z_filled)
            self._q.put((t, p.omega_body_rad_s, p.b_body_T))
        if self.clock.period_warning and not self._period_noted:
            self._period_noted = True
            self.notes.put(f"live: serial {self.port}: {self.clock.period_warning}")

    def _read_loop(self) -> None:
        """The reader thread: bytes -> lines -> stamped samples on the queue (an error goes on it too).
        Its own thread, so that nothing the session does (the IGRF of a block, an update) delays a stamp."""
        buf = bytearray()
        try:
            while not self._stop.is_set():
                if self._ser is None:
                    self._try_reopen()
                    continue
                try:
                    data = self._ser.read(max(1, self._ser.in_waiting))
                except Exception as exc:          # SerialException / OSError: unplugged
                    self._lost(exc, buf)
                    continue
                if not data:
                    continue
                t_arr = self.now_ns()
                buf += data
                lines = buf.split(b"\n")
                buf = bytearray(lines.pop())
                if len(buf) > MAX_LINE_BYTES:
                    self.counters["lines_partial"] += 1
                    buf.clear()
                if lines:
                    self._take(lines, t_arr)
        except BaseException as exc:              # handed to blocks(), raised in the session
            self._q.put(exc)
        finally:
            if self._ser is not None:
                try:
                    self._ser.close()
                except Exception:
                    pass

    def blocks(self) -> Iterator:
        """``next_block`` for ever (the generator form of a live source); the reader stops when it is closed."""
        try:
            while True:
                yield self.next_block()
        finally:
            self.close()

    def next_block(self, timeout: Optional[float] = None):
        """The next block [a, b) on the host clock: handed over as soon as lines arrived (b = the host clock
        then), or empty after ``BLOCK_S`` without any (so the session sees time pass); ``timeout`` s passed
        before either: ``fusion.live.sources.NOT_YET``. The session calls it from its own thread (no
        prefetch thread between the reader and the estimator). A line stamped before a block already handed
        over (stamped, not yet queued by the reader thread) goes into the next one, its stamp moved up to
        that block's start (microseconds)."""
        from fusion.live.sources import NOT_YET
        if self._reader is None:
            self._reader = threading.Thread(target=self._read_loop, name="fusion-live-serial", daemon=True)
            self._reader.start()
            self._a = self.now_ns()
        a, pending = self._a, self._pending
        b = a + self.block_ns
        wait_s = (b - self.now_ns()) * 1e-9 + HANDOVER_MARGIN_S
        early = timeout is not None and timeout < wait_s
        if early:
            wait_s = timeout
        try:
            pending.append(self._q.get(timeout=wait_s) if wait_s > 0 else self._q.get_nowait())
        except queue.Empty:
            if early and not pending:
                return NOT_YET
        while True:
            try:
                pending.append(self._q.get_nowait())
            except queue.Empty:
                break
        for item in pending:
            if isinstance(item, BaseException):
                raise item
        if pending:                               # lines: hand them over now
            b = min(b, max(self.now_ns(), max(int(x[0]) for x in pending), a) + 1)
        t, w, m = [], [], []
        last = self._last_handed
        while pending and pending[0][0] < b:
            ti, wi, bi = pending.popleft()
            last = max(int(ti), last + 1, a)
            t.append(last), w.append(wi), m.append(bi)
        self._last_handed = last
        b = max(b, last + 1)                      # stamps moved up to the start stay inside
        t = np.array(t, dtype=np.int64)
        w = np.array(w, dtype=float).reshape(-1, 3)
        m = np.array(m, dtype=float).reshape(-1, 3)
        if self.keep_measurements and len(t):
            self._rec_t.append(t), self._rec_w.append(w), self._rec_b.append(m)
        blk = Block(a, b, t, w, t.copy(), m)
        if self.config is not None:
            blk.b_ref_T = np.repeat(self._reference_at(a)[None, :], len(t), axis=0)
        self._a = b
        return blk

    def close(self) -> None:
        """Stop the reader thread (it closes the port)."""
        self._stop.set()
        if self._reader is not None:
            self._reader.join(timeout=5.0)

    def _reference_at(self, t_ns: int) -> np.ndarray:
        """The IGRF reference at the site, computed once an hour (``REFERENCE_EVERY_S``): at a fixed
        site it changes by < 0.1 nT a day (secular variation), against the magnetometer's 200 nT noise;
        one ppigrf call (~25 ms) per block would instead hold the interpreter lock beside the updates.
        Through ``fusion.live.sources._with_reference``, so the frame and declination are the session's own."""
        hour = int((t_ns - self._utc0_ns) // int(REFERENCE_EVERY_S * 1e9))
        if self._ref is None or self._ref[0] != hour:
            one = np.array([t_ns], dtype=np.int64)
            blk = next(_with_reference(iter([Block(t_ns, t_ns + 1, one, np.zeros((1, 3)), one, np.zeros((1, 3)))]),
                                       self.position, self.config))
            self._ref = (hour, blk.b_ref_T[0].copy())
        return self._ref[1]

    # -- reporting -----------------------------------------------------------------------------
    def counts(self) -> dict:
        c = self.clock
        return {**self.counters, "gaps": c.gaps, "lines_dropped": c.dropped,
                "lines_missed_disconnected": c.missed_disconnected, "period_expected_s": self.period_s,
                "period_measured_s": c.measured_period_s, "jitter_ms": c.jitter_ms}

    def z_note(self) -> Optional[str]:
        n = self.counters["gyro_z_filled"]
        if not n:
            return None
        return (f"gyro z printed as 'Z: f' in {n} lines, filled with {self.parser.gyro_z_fill_deg_s:g} deg/s "
                f"(--gyro-z-fill): the z rate is not measured; the attitude about body z is held by the "
                f"magnetometer alone")

    def status_text(self) -> str:
        c = self.counts()
        txt = (f"{c['lines_ok']} lines ok, {c['lines_malformed']} malformed, {c['lines_partial']} partial; period "
               f"{c['period_measured_s'] * 1e3:.1f} ms (expected {self.period_s * 1e3:g}), jitter {c['jitter_ms']:.1f} ms; "
               f"{c['gaps']} gaps, {c['lines_dropped']} lines dropped; {c['disconnects']} disconnects "
               f"({c['lines_missed_disconnected']} lines missed)")
        return txt + ("" if self.connected else "  DISCONNECTED, reopening")

    def summary_lines(self) -> list[str]:
        c = self.counts()
        rows = [("serial input", self.description),
                ("  lines", f"{c['lines_ok']} well formed, {c['lines_malformed']} malformed, {c['lines_partial']} "
                            f"partial, {c['headers']} headers"),
                ("  timing", f"period {c['period_measured_s'] * 1e3:.2f} ms measured, {self.period_s * 1e3:g} ms expected; "
                             f"jitter {c['jitter_ms']:.2f} ms RMS; {c['gaps']} gaps, {c['lines_dropped']} lines dropped"),
                ("  device", f"{c['disconnects']} disconnects, {c['reconnects']} reopened, "
                             f"{c['lines_missed_disconnected']} lines missed while away")]
        if self.clock.period_warning:
            rows.append(("  warning", self.clock.period_warning))
        z = self.z_note()
        if z:
            rows.append(("  gyro z", z))
        w = max(len(k) for k, _ in rows)
        return [f"  {k:<{w}}  {v}" for k, v in rows]

    def recorded_measurements(self):
        from fusion.types import Measurements
        t = np.concatenate(self._rec_t) if self._rec_t else np.zeros(0, dtype=np.int64)
        w = np.concatenate(self._rec_w) if self._rec_w else np.zeros((0, 3))
        b = np.concatenate(self._rec_b) if self._rec_b else np.zeros((0, 3))
        return Measurements(gyro_t_ns=t, omega_body_rad_s=w, mag_t_ns=t.copy(), b_body_T=b,
                            site=self.position.site, source=self.port, sensor_profile=dict(self.position.sensor_profile))

    def import_record(self) -> dict:
        from logs.importers import format_utc
        rec = {"importer": "serial-live", "source": self.port, "format": self.parser.name, "baud": str(self.baud),
               "period_s": repr(self.period_s), "units": self.parser.units,
               "time_source": f"host clock at arrival (UTC {format_utc(self._utc0_ns)} at the start, monotonic after)",
               "site_source": "option --site", "reference_frame": "ned (ground test)",
               "body_frame": "the board's sensor axes as printed (x, y, z)"}
        rec.update({k: str(v) for k, v in self.counts().items()})
        z = self.z_note()
        rec["gyro_z_fill"] = z if z else "none (the z rate was printed)"
        return rec


class SerialNotes:
    """A sink that hands the source thread's notes (device lost, reopened, period) to the dashboard."""

    def __init__(self, source: SerialSource):
        self.source = source

    def _drain(self, session) -> None:
        while True:
            try:
                text = self.source.notes.get_nowait()
            except queue.Empty:
                return
            session._note(text)

    def on_update(self, upd, session) -> None:
        pass

    def on_tick(self, session) -> None:
        self._drain(session)

    def close(self) -> None:
        pass


def serial_recorder(source: SerialSource):
    """The ``Recorder`` for a serial session: the measurements and the estimate in one file."""

    class SerialRecorder(Recorder):
        """The estimate streamed to a staging file beside the target; ``close`` joins it with the
        measurements into the recording (``logs.writer.write_recording``)."""

        def __init__(self, path: str, estimator: str, frame: str):
            target = os.path.abspath(os.fspath(path))
            if os.path.isdir(target):
                raise ConfigError(f"recording {path}: expected a file path, got a directory")
            self._stage = os.path.join(os.path.dirname(target), f".{os.path.basename(target)}.{os.getpid()}.fused")
            super().__init__(self._stage, estimator, frame)
            self.path = os.fspath(path)

        def close(self) -> Optional[str]:
            try:
                if super().close() is None:
                    return None
                from logs.importers import IMPORT_RECORD
                from logs.writer import write_recording
                write_recording(self.path, source.recorded_measurements(), self._stage,
                                metadata={IMPORT_RECORD: source.import_record()})
                return self.path
            finally:
                if os.path.exists(self._stage):
                    os.unlink(self._stage)

        def abort(self) -> None:
            super().abort()
            if os.path.exists(self._stage):
                os.unlink(self._stage)

    source.keep_measurements = True
    return SerialRecorder


@dataclass(frozen=True)
class SerialOptions:
    """A board on a serial port: the port, its baud rate, the line format (``logs.serial_lines``: thesis |
    csv), the firmware's line period, and for thesis lines the z-rate fill and the magnetometer units."""

    port: str
    baud: int = DEFAULT_BAUD
    line_format: str = "thesis"
    period_s: float = DEFAULT_PERIOD_S
    gyro_z_fill_deg_s: Optional[float] = None
    mag_units: str = "counts"


def open_serial_source(serial: SerialOptions, options=None, *, site=None, warn=None):
    """(source, Setup, recorder class, extra sinks) for ``fusion live --serial``: the board's stream and
    the configuration of ``options`` (``RunOptions``) resolved against it, a short ground alignment."""
    import dataclasses

    from fusion.estimators.setup import RunOptions, resolve
    from logs.serial_lines import line_parser
    options = options or RunOptions()
    if options.frame not in (None, "ned", "enu"):
        raise ConfigError(f"--frame: a board on the ground uses 'ned' or 'enu', got {options.frame!r}")
    parser = line_parser(serial.line_format, mag_units=serial.mag_units, gyro_z_fill_deg_s=serial.gyro_z_fill_deg_s)
    from fusion.live.estimator import warm_up
    warm_up()                                  # before the port opens: nothing loads while lines arrive
    source = SerialSource(serial.port, parser, site=site, baud=serial.baud, period_s=serial.period_s)
    setup = resolve(source.position, options)
    for w in setup.warnings if warn is not None else ():
        warn(w)
    config = dataclasses.replace(setup.config, align_window_s=min(setup.config.align_window_s, GROUND_ALIGN_WINDOW_S))
    setup = dataclasses.replace(setup, config=config)
    source.config = config
    return source, setup, serial_recorder(source), [SerialNotes(source)]
