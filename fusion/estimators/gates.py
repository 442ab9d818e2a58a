"""The magnetometer magnitude gate against magnetic disturbances (a nearby magnet, magnetorquers, a
vehicle passing): one formula, two centres.

A sample is gated when its magnitude ratio to the reference field departs from a centre ratio by
more than ``fraction`` (``config.mag_gate_fraction``, 0.25 by default; 0 turns the gate off)::

    rho = |b_meas| / |b_ref|,   gated  <=>  | rho / rho_c - 1 | > fraction

Dividing by the reference magnitude takes out the field's own change along an orbit or a track, and
comparing with a centre ``rho_c`` instead of 1 keeps a global scale error (an uncalibrated or normalised
magnetometer, warned about separately by ``graph.magnitude_warnings``) from gating every sample.

- Offline (``problem.build_problem``, every batch / incremental estimator on a whole log): ``rho_c`` is
  the median ratio of the whole log (``whole_log_gate``): it sees everything, so a disturbance that
  covers less than half of the log cannot move it.
- Streaming (``fusion live``): ``CausalMagnitudeGate``, ``rho_c`` the running median of the ratios of
  recently ACCEPTED samples (the last ``window_s`` seconds, at most ``max_samples`` of them: bounded
  memory on a day-long stream). Each sample is decided with the samples before it only, one at a time,
  so the decisions do not depend on how the stream is cut into deliveries.

  Warm-up: until the window holds ``min_samples`` accepted ratios every sample is accepted (and enters
  the window). 50 samples (5 s at 10 Hz) fix the median of a ratio with 0.4 % noise (200 nT on a 50 uT
  field) to better than 0.1 %, far inside a 25 % gate; a start inside a disturbance is handled by the
  reopening below.

  Reopening: accepted ratios older than ``window_s`` (300 s) are forgotten, so when every sample for
  that long has been gated the window runs below ``min_samples``; it is then cleared and warm-up starts
  again at the current level (counted, ``reopened``): a level that has lasted as long as the window is
  the new normal (a moved sensor, a changed magnetic environment), not a transient, and the gate must
  not lock the magnetometer out for ever. A shorter disturbance (the 200 s of tests/test_live.py) is
  gated throughout.
"""
from __future__ import annotations

import bisect
from collections import deque

import numpy as np


def magnitude_ratio(b_body_T: np.ndarray, b_ref_T: np.ndarray) -> np.ndarray:
    """rho = |b_meas| / |b_ref| per sample (rows), dimensionless."""
    return np.linalg.norm(b_body_T, axis=-1) / np.linalg.norm(b_ref_T, axis=-1)


def outside_gate(ratio, center: float, fraction: float):
    """True where |rho / rho_c - 1| > fraction (never with fraction <= 0: the gate is off)."""
    ratio = np.asarray(ratio, dtype=float)
    if not fraction > 0:
        return np.zeros(ratio.shape, dtype=bool)
    return np.abs(ratio / center - 1.0) > fraction


def whole_log_gate(b_body_T: np.ndarray, b_ref_T: np.ndarray, fraction: float, t_ns: np.ndarray | None = None,
                   margin_s: float = 0.0, max_rejection_s: float | None = None, smooth_s: float = 0.0) -> np.ndarray:
    """The offline gate: centre = the median ratio of all samples given. Returns the gated mask.

    With stamps ``t_ns``: ``margin_s`` > 0 also gates the samples that close in time to a gated one
    (``near_in_time``); a run of gated samples longer than ``max_rejection_s`` is a new level, not a
    transient (``relearn_long_runs``)."""
    ratio = magnitude_ratio(b_body_T, b_ref_T)
    if len(ratio) == 0:
        return np.zeros(0, dtype=bool)
    if t_ns is None:
        return outside_gate(ratio, float(np.median(ratio)), fraction)
    t_ns = np.asarray(t_ns, dtype=np.int64)
    if smooth_s > 0 and len(t_ns) > 2:
        # VQF low-pass filters the norm (magCurrentTau 0.05 s) before the test: one noisy sample is not a
        # disturbance (scipy's moving mean over smooth_s)
        from scipy.ndimage import uniform_filter1d
        k = int(round(smooth_s / (float(np.median(np.diff(t_ns))) * 1e-9)))
        if k > 1:
            ratio = uniform_filter1d(ratio, k, mode="nearest")
    gated = outside_gate(ratio, float(np.median(ratio)), fraction)
    if max_rejection_s is not None:
        gated = relearn_long_runs(ratio, gated, t_ns, fraction, max_rejection_s)
    return near_in_time(gated, t_ns, margin_s)


def near_in_time(mask: np.ndarray, t_ns: np.ndarray, margin_s: float) -> np.ndarray:
    """``mask`` widened to every sample within ``margin_s`` of a masked one (stamps ``t_ns`` sorted):
    a disturbance ramps in and out, and the samples on its flanks are off by less than the threshold
    but in the same direction."""
    mask = np.asarray(mask, dtype=bool)
    if not margin_s > 0 or not mask.any():
        return mask.copy()
    t_ns = np.asarray(t_ns, dtype=np.int64)
    tg = t_ns[mask]
    m = int(round(margin_s * 1e9))
    i = np.searchsorted(tg, t_ns)
    before = tg[np.clip(i - 1, 0, len(tg) - 1)]
    after = tg[np.clip(i, 0, len(tg) - 1)]
    return mask | (np.abs(t_ns - before) <= m) | (np.abs(after - t_ns) <= m)


def relearn_long_runs(ratio: np.ndarray, gated: np.ndarray, t_ns: np.ndarray, fraction: float,
                      max_rejection_s: float) -> np.ndarray:
    """A run of consecutive gated samples that lasts longer than ``max_rejection_s`` is a new magnetic
    environment (the sensor moved, a vehicle's field), not a transient: the gate must not lock the
    magnetometer out for it (VQF's maximum rejection time and re-learned reference norm). Inside such a
    run the samples are gated against the run's own median ratio instead."""
    out = gated.copy()
    edges = np.diff(np.concatenate([[0], gated.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]      # run [s, e)
    for s, e in zip(starts, ends):
        if (int(t_ns[e - 1]) - int(t_ns[s])) * 1e-9 > max_rejection_s:
            out[s:e] = outside_gate(ratio[s:e], float(np.median(ratio[s:e])), fraction)
    return out


def dip_deg(v_body: np.ndarray, up_body: np.ndarray) -> np.ndarray:
    """Dip of each row of ``v_body`` below the horizontal plane normal to ``up_body`` (deg, down
    positive): asin(-v . up / |v|). Attitude-independent given the vertical."""
    v = np.atleast_2d(np.asarray(v_body, dtype=float))
    up = np.asarray(up_body, dtype=float)
    up = up / np.linalg.norm(up)
    s = -(v @ up) / np.linalg.norm(v, axis=1)
    return np.degrees(np.arcsin(np.clip(s, -1.0, 1.0)))


class CausalMagnitudeGate:
    """The streaming gate (module docstring): running median of recently accepted ratios as the centre.

    ``fraction``: the gate half-width (``config.mag_gate_fraction``; <= 0: every sample accepted);
    ``window_s``: how far back accepted ratios count, and so how long a lasting level is gated before
    the gate reopens (s); ``max_samples``: at most this many kept (memory bound; at rates above
    max_samples / window_s the median covers a shorter time); ``min_samples``: the warm-up length.
    """

    def __init__(self, fraction: float, window_s: float = 300.0, max_samples: int = 4096, min_samples: int = 50):
        self.fraction = float(fraction)
        self.window_ns = int(round(window_s * 1e9))
        self.max_samples = int(max_samples)
        self.min_samples = int(min_samples)
        self._fifo: deque = deque()          # (t_ns, ratio) of accepted samples, oldest first
        self._sorted: list = []              # the same ratios, sorted (the median is the middle one)
        self._rejecting = False              # the previous sample was gated
        self.gated = 0
        self.reopened = 0

    @property
    def center(self):
        """The running median ratio, or None during warm-up."""
        n = len(self._sorted)
        if n < self.min_samples:
            return None
        return 0.5 * (self._sorted[(n - 1) // 2] + self._sorted[n // 2])

    def _forget(self, t_ns: int) -> None:
        while self._fifo and (t_ns - self._fifo[0][0] > self.window_ns or len(self._fifo) >= self.max_samples):
            _, r = self._fifo.popleft()
            del self._sorted[bisect.bisect_left(self._sorted, r)]

    def keep(self, t_ns: np.ndarray, b_body_T: np.ndarray, b_ref_T: np.ndarray) -> np.ndarray:
        """Decide samples in stamp order, each against the accepted samples before it; True = use it."""
        n = len(t_ns)
        keep = np.ones(n, dtype=bool)
        if not self.fraction > 0 or n == 0:
            return keep
        ratio = magnitude_ratio(np.asarray(b_body_T), np.asarray(b_ref_T))
        for i in range(n):
            t, r = int(t_ns[i]), float(ratio[i])
            self._forget(t)
            c = self.center
            if c is None and self._rejecting:       # gated for window_s: the window ran dry, a new level
                self._fifo.clear()
                self._sorted.clear()
                self.reopened += 1
            elif c is not None and bool(outside_gate(r, c, self.fraction)):
                keep[i] = False
                self.gated += 1
                self._rejecting = True
                continue
            self._fifo.append((t, r))
            bisect.insort(self._sorted, r)
            self._rejecting = False
        return keep
