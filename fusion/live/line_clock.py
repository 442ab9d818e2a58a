"""The arrival times of a board's lines against its firmware's period (``fusion.live.serial``'s module
docstring: the lower envelope on the period grid, gaps, dropped lines, the measured period, jitter)."""
from __future__ import annotations

import math
from collections import deque
from typing import Optional

import numpy as np

LATE_TOLERANCE = 0.9             # of a period: lateness tolerated before a line counts as dropped
EARLY = 0.5                      # of a period: a line this soon after a gap shows the gap was a late read
ENVELOPE_PULL = 0.02             # per line: how fast the envelope follows late arrivals (period error)
WARM_UP_LINES = 20               # lines that measure the period before any gap is counted
PERIOD_WARN = 0.05               # measured period this far from --period: reported


class LineClock:
    """The arrival times against the firmware's period: gaps, dropped lines, measured period, jitter."""

    def __init__(self, period_s: float):
        self.nominal_ns = period_s * 1e9
        self.period_ns = self.nominal_ns
        self._E: Optional[float] = None         # envelope: expected arrival of the last line
        self._prev: Optional[int] = None
        self._after_disconnect = False
        self._intervals: deque = deque(maxlen=400)       # single-step intervals (the period's spread)
        self._all: deque = deque(maxlen=400)             # every interval (the period kept)
        self._warm: Optional[list] = []
        self._last_gap: Optional[tuple] = None
        self._n_int = 0
        self._sum = self._sum2 = 0.0
        self.lines = 0
        self.gaps = 0
        self.dropped = 0
        self.missed_disconnected = 0
        self.period_warning: Optional[str] = None

    def mark_disconnect(self) -> None:
        self._after_disconnect = True

    def arrive(self, t_ns: int, same_read: bool = False) -> int:
        """Count one well-formed line stamped ``t_ns``; returns the lines missed just before it (0 during
        the first ``WARM_UP_LINES``, which set the period the rest is counted on, then are counted).
        ``same_read``: the line came in the same read as the one before (a burst after the host stalled:
        the stamps are spaced back from the read), so a gap seen in the burst can still be taken back by
        the next read's line."""
        self.lines += 1
        if self._warm is not None:
            self._warm.append((t_ns, self._after_disconnect, same_read))
            self._after_disconnect = False
            if len(self._warm) < WARM_UP_LINES:
                return 0
            warm, self._warm = self._warm, None
            self._check_period(np.diff([t for t, _, _ in warm]))
            for t, away, same in warm:
                self._after_disconnect = away
                self._count(t, same)
            return 0
        return self._count(t_ns, same_read)

    def _count(self, t_ns: int, same_read: bool = False) -> int:
        if self._E is None:
            self._E, self._prev = float(t_ns), t_ns
            return 0
        P = self.period_ns
        x = (t_ns - self._E) / P
        if x < EARLY and self._last_gap is not None and not same_read:
            # a line this early after a "gap": the line before was read late (> LATE_TOLERANCE), not
            # preceded by lost ones; the gap is taken back
            kind, n = self._last_gap
            if kind == "away":
                self.missed_disconnected -= n
            else:
                self.gaps -= 1
                self.dropped -= n
        if not same_read:
            self._last_gap = None
        m = max(1, math.floor(x + 1.0 - LATE_TOLERANCE))
        pred = self._E + m * P
        r = t_ns - pred
        self._E = float(t_ns) if r < 0 else pred + ENVELOPE_PULL * r
        dt = t_ns - self._prev
        self._prev = t_ns
        self._all.append(dt)
        if len(self._all) % 100 == 0:
            self._check_period(np.asarray(self._all))
        missed = m - 1
        if self._after_disconnect:
            self._after_disconnect = False
            self.missed_disconnected += missed
            self._last_gap = ("away", missed) if missed else None
            return missed
        if missed:
            self.gaps += 1
            self.dropped += missed
            self._last_gap = ("gap", missed)
        elif 0.5 * P < dt < 1.5 * P:
            self._intervals.append(dt)
            self._n_int += 1
            d = dt - P
            self._sum += d
            self._sum2 += d * d
        return missed

    def _check_period(self, intervals_ns) -> None:
        x = np.asarray(intervals_ns, dtype=float)
        x = x[x > 1000.0]        # not the 1 ns steps of a burst's stamps forced increasing (serial.py: spaced back)
        if not len(x):
            return
        med = float(np.median(x))
        if abs(med - self.nominal_ns) > PERIOD_WARN * self.nominal_ns:
            if self.period_warning is None:
                self.period_warning = (f"measured line period {med * 1e-6:.1f} ms, expected {self.nominal_ns * 1e-6:.1f} ms "
                                       f"(--period): the firmware does not keep it; gaps are counted on the measured one")
            self.period_ns = med
        else:
            self.period_ns = self.nominal_ns

    @property
    def measured_period_s(self) -> float:
        return float(np.median(self._intervals)) * 1e-9 if self._intervals else float("nan")

    @property
    def jitter_ms(self) -> float:
        """RMS of the single-step intervals' deviation from their mean, ms."""
        if self._n_int < 2:
            return float("nan")
        mean = self._sum / self._n_int
        return math.sqrt(max(self._sum2 / self._n_int - mean * mean, 0.0)) * 1e-6
