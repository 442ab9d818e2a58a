"""What a saturated gyro sample is, defined once for the reader's notes (``logs.checks``) and the estimators
(``fusion.estimators.problem``, the graph's rotation factors and the MEKF's propagation).

Detection (from the values alone; a log rarely names its sensor's full scale): a gyro axis whose extreme
value (per sign) repeats exactly in more than ``MIN_SAMPLES`` (30) samples, more than twice as often as the
next value below it, at a level above ``MIN_RAD_S``, sits at the sensor's clip level. 30, not fewer: a
quantised rate that turns slowly dwells on one code at its turning point (a simulated MPU6050 tumbling at 1-2
deg/s behind its 5 Hz low-pass puts 6-14 samples on it: 2 of 32 short orbit logs, 15-120 s, seeds 1-8, were
taken for clipped with 5, none with 30; a stream, whose extremes are still growing, met them all along). A
clipping swing puts tens of samples on its level within a second. A clipped sample says
only that the true rate on that axis was at least the level.

What the estimators do with it (the model): the rotation a clipped axis misses over a run of clipped
samples is unknown, of the run's sign, and grows with the run: a rate profile that peaks at P above the
level L for a time tau misses about (2/3) (P - L) tau. We take the run's missing rotation as one zero-mean
error with sigma = L tau on that axis (``run_variances``): a peak up to ~2.5x the full scale at one sigma,
for a sensor whose range was chosen for the motion it sees. It is added to the preintegrated rotation's
covariance (the graph) and to the filter's process noise (the MEKF) at the run's last sample, so the
magnetometer and gravity decide the attitude across the run instead of a gyro factor that claims to know
it to the white noise. Without it a handheld walk with a +-250 deg/s MPU6050 lost the attitude for good
(~100 deg RMS, simulated, seed 1): the confident factor pulled the estimate off and the magnetometer's
innovation gate then rejected the samples that would have brought it back.

numpy only: any layer may import it.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

MIN_SAMPLES = 30
MIN_RAD_S = 0.01           # 0.57 deg/s: above Earth rate and resting noise, below any full scale


def clip_levels(omega_body_rad_s: np.ndarray) -> Optional[np.ndarray]:
    """(3, 2) clip levels in rad/s, column 0 the positive and column 1 the negative side (as magnitudes; NaN
    where that side does not clip), or None when no axis clips. Rows with a non-finite value are ignored."""
    w = np.asarray(omega_body_rad_s, dtype=float)
    w = w[np.all(np.isfinite(w), axis=1)]
    if w.shape[0] == 0:
        return None
    levels = np.full((w.shape[1], 2), np.nan)
    for axis in range(w.shape[1]):
        column = w[:, axis]
        for side, (sign, level) in enumerate(((1.0, float(column.max())), (-1.0, -float(column.min())))):
            if level <= MIN_RAD_S:
                continue
            at = column == sign * level
            n_at = int(np.count_nonzero(at))
            if n_at <= MIN_SAMPLES or n_at == len(column):
                continue
            below = sign * column[~at]
            if n_at > 2 * int(np.count_nonzero(below == below.max())):
                levels[axis, side] = level
    return levels if np.isfinite(levels).any() else None


def clip_mask(omega_body_rad_s: np.ndarray, levels: Optional[np.ndarray]) -> np.ndarray:
    """(n, 3) True where a sample's axis sits at its clip level (``clip_levels``)."""
    w = np.asarray(omega_body_rad_s, dtype=float)
    mask = np.zeros(w.shape, dtype=bool)
    if levels is None:
        return mask
    for axis in range(w.shape[1]):
        for side, sign in enumerate((1.0, -1.0)):
            if np.isfinite(levels[axis, side]):
                mask[:, axis] |= w[:, axis] == sign * levels[axis, side]
    return mask


def axis_levels(levels: np.ndarray) -> np.ndarray:
    """(3,) each axis's clip level for ``run_variances``: the larger side's (0 where the axis does not clip)."""
    return np.max(np.nan_to_num(np.asarray(levels, dtype=float), nan=0.0), axis=1)


def run_variances(mask: np.ndarray, dt_s: np.ndarray, level_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The clipped runs of one stretch of samples (``mask`` (n, 3), each sample held ``dt_s`` (n,)):
    (rows (m,), variances (m, 3) rad^2), one row per sample where a run ends on some axis, the variance
    (L tau)^2 on that axis (module docstring). ``level_rad_s`` (3,): the axis's clip level."""
    mask = np.asarray(mask, dtype=bool)
    ends: dict[int, np.ndarray] = {}
    cum = np.concatenate([[0.0], np.cumsum(dt_s)])
    for axis in range(mask.shape[1]):
        col = mask[:, axis]
        if not col.any():
            continue
        edges = np.diff(np.concatenate([[0], col.view(np.int8), [0]]))
        starts, stops = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]       # run = [start, stop)
        for s0, s1 in zip(starts, stops):
            tau = cum[s1] - cum[s0]
            row = ends.setdefault(int(s1 - 1), np.zeros(mask.shape[1]))
            row[axis] += (float(level_rad_s[axis]) * tau) ** 2
    rows = np.array(sorted(ends), dtype=np.int64)
    var = np.array([ends[r] for r in rows]).reshape(len(rows), mask.shape[1]) if len(rows) else np.zeros((0, 3))
    return rows, var


class ClipTracker:
    """``clip_levels`` for a stream (``fusion live``, ``fusion run --stream``): the same rule on the rows seen so
    far, kept per axis and side as the two largest values and their counts (merged block by block), so the levels
    appear once a clip has repeated more than ``MIN_SAMPLES`` times, whenever in the stream it happens."""

    def __init__(self):
        # per axis and side (0: +, 1: -): the largest value, its count, the next value below it, its count
        self._top = np.full((3, 2), -np.inf)
        self._n_top = np.zeros((3, 2), np.int64)
        self._next = np.full((3, 2), -np.inf)
        self._n_next = np.zeros((3, 2), np.int64)
        self._rows = 0
        self._levels: Optional[np.ndarray] = None

    def update(self, omega_body_rad_s: np.ndarray) -> None:
        """Take in a block of finite rows (n, 3)."""
        w = np.asarray(omega_body_rad_s, dtype=float)
        if w.size == 0:
            return
        self._rows += len(w)
        changed = False
        for side, v_all in ((0, w), (1, -w)):
            hi = v_all.max(axis=0)
            for axis in np.nonzero(hi >= self._next[:, side])[0]:       # a block below both values changes nothing
                v = v_all[:, axis]
                cand: dict[float, int] = {}
                for val, cnt in ((self._top[axis, side], self._n_top[axis, side]),
                                 (self._next[axis, side], self._n_next[axis, side])):
                    if cnt:
                        cand[float(val)] = cand.get(float(val), 0) + int(cnt)
                top_b = float(hi[axis])
                cand[top_b] = cand.get(top_b, 0) + int(np.count_nonzero(v == top_b))
                rest = v[v < top_b]
                if len(rest):
                    nxt_b = float(rest.max())
                    cand[nxt_b] = cand.get(nxt_b, 0) + int(np.count_nonzero(rest == nxt_b))
                best = sorted(cand, reverse=True)[:2]
                self._top[axis, side], self._n_top[axis, side] = best[0], cand[best[0]]
                if len(best) > 1:
                    self._next[axis, side], self._n_next[axis, side] = best[1], cand[best[1]]
                changed = True
        if changed:
            clip = ((self._top > MIN_RAD_S) & (self._n_top > MIN_SAMPLES) & (self._n_top < self._rows)
                    & (self._n_top > 2 * self._n_next))
            self._levels = np.where(clip, self._top, np.nan) if clip.any() else None

    def levels(self) -> Optional[np.ndarray]:
        """(3, 2) as ``clip_levels`` gives for the rows seen so far, or None."""
        return self._levels
