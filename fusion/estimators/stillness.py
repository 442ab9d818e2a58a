"""Which keyframe intervals are still (issue #16, item 4): the test behind ``factors/rest.py``'s zero-rotation
factors, in numpy (the problem builder and the filters run it without gtsam).

The test, per keyframe interval, needs an accelerometer (so never in orbit, where a constant slow spin
looks like rest to a gyro) and all of:

- the gyro's spread about its interval mean at the level of its white noise (<= ``SPREAD_FACTOR`` x the
  per-sample noise ``nd / sqrt(dt)``): no changing rate;
- its mean rate below 10 deg/s: no turn faster than any MEMS bias (datasheets: up to +-5 deg/s; a phone's
  was 4 deg/s); VQF's 2 deg/s (restThGyr) applies to its bias-corrected rate, and a 4 deg/s bias would
  never be at rest against it; slower steady turns are caught by the direction checks below;
- the specific force's spread below 0.5 m/s^2 (VQF's restThAcc) and its mean within the gravity gate;
- the body-frame directions of gravity and of the magnetic field the same in both halves of the
  interval, within ``max(4 x their own noise, floor)``: two non-parallel directions that do not move leave
  no axis about which a slow steady turn could hide. Floors: 0.25 deg for gravity (a low-passed MEMS
  accelerometer's still half-means differ by up to ~0.15 deg); 0.5 deg for the field,
  whose noise is often not white (a magnetometer's own filter, mains pickup: BROAD's still half-means
  differ by 0.1-0.55 deg where white noise would give 0.05), so 4 sigma from sample differences undercounts it;
- and over a run of consecutive still intervals (at least 3) both directions stay within those floors of
  the run's first interval: within one 1 s interval a steady turn of up to ~1.5 deg/s about the vertical
  moves the field less than the floor, over a run it drifts out (and starts a new run).
"""
from __future__ import annotations

import math

import numpy as np

from fusion.constants import REST_SPREAD_M_S2     # VQF's restThAcc, shared with the gravity factors

SPREAD_FACTOR = 1.5
MAX_MEAN_RATE_RAD_S = math.radians(10.0)
GRAVITY_FLOOR_RAD = math.radians(0.25)
FIELD_FLOOR_RAD = math.radians(0.5)
MIN_SAMPLES = 8
MIN_RUN_INTERVALS = 3           # a still run of at least 3 keyframe intervals (VQF: 1.5 s minimum rest time)


def _half_change_rad(x: np.ndarray) -> tuple[float, float]:
    """(angle between the two halves' mean directions, 4-sigma noise bound of that angle)."""
    n = len(x) // 2
    a, b = x[:n].mean(axis=0), x[n:2 * n].mean(axis=0)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if not (na > 0 and nb > 0):
        return math.inf, 0.0
    ang = math.acos(min(1.0, max(-1.0, float(a @ b) / (na * nb))))
    d = np.diff(x, axis=0)
    sig = float(np.sqrt(np.mean(d**2) / 2.0)) / (0.5 * (na + nb))   # per-sample direction noise, rad per axis
    return ang, 4.0 * sig * math.sqrt(2.0 / n)


def still_interval(omega: np.ndarray, accel: np.ndarray, b_body: np.ndarray, noise_density_rad_s_sqrt_hz: float,
                   dt_sample_s: float, g_m_s2: float, gate_m_s2: float):
    """The per-interval part of the test (module docstring) on one interval's samples: None when it fails,
    else the interval's mean gravity and field directions (unit, body) for the run check."""
    if len(omega) < MIN_SAMPLES or accel is None or len(b_body) < 4:
        return None
    if not (np.all(np.isfinite(accel)) and np.all(np.isfinite(omega)) and np.all(np.isfinite(b_body))):
        return None
    sd = noise_density_rad_s_sqrt_hz / math.sqrt(dt_sample_s)
    if np.max(np.std(omega, axis=0)) > SPREAD_FACTOR * sd:
        return None
    if np.linalg.norm(omega.mean(axis=0)) > MAX_MEAN_RATE_RAD_S:
        return None
    f = accel.mean(axis=0)
    if abs(np.linalg.norm(f) - g_m_s2) > gate_m_s2 or np.linalg.norm(accel.std(axis=0)) > REST_SPREAD_M_S2:
        return None
    for x, floor in ((accel, GRAVITY_FLOOR_RAD), (b_body, FIELD_FLOOR_RAD)):
        ang, bound = _half_change_rad(x)
        if ang > max(bound, floor):
            return None
    m = b_body.mean(axis=0)
    return f / np.linalg.norm(f), m / np.linalg.norm(m)


def _angle(u: np.ndarray, v: np.ndarray) -> float:
    return math.acos(min(1.0, max(-1.0, float(u @ v))))


def still_runs(candidates: list, min_intervals: int = MIN_RUN_INTERVALS) -> list:
    """Group consecutive still intervals [(k, (g_dir, b_dir)), ...] into runs whose gravity and field
    directions stay within the floors of the run's first interval (a steady slow turn drifts out and
    starts a new run), and keep the intervals of runs at least ``min_intervals`` long."""
    out, run, ref, last_k = [], [], None, None
    for k, (g_dir, b_dir) in candidates:
        if run and (k != last_k + 1 or _angle(g_dir, ref[0]) > GRAVITY_FLOOR_RAD
                    or _angle(b_dir, ref[1]) > FIELD_FLOOR_RAD):
            if len(run) >= min_intervals:
                out += run
            run = []
        if not run:
            ref = (g_dir, b_dir)
        run.append(k)
        last_k = k
    if len(run) >= min_intervals:
        out += run
    return out


def is_rest(omega, accel, b_body, noise_density_rad_s_sqrt_hz, dt_sample_s, g_m_s2, gate_m_s2) -> bool:
    """One interval's test alone (no run check): ``still_interval`` passes."""
    return still_interval(omega, accel, b_body, noise_density_rad_s_sqrt_hz, dt_sample_s, g_m_s2,
                          gate_m_s2) is not None
