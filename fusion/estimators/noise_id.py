"""Sensor noise and the local field identified from the log itself (any log: in motion, in orbit, at rest).

A log that names no sensor must not get the thesis's sensor (issue #16): its model numbers come from the
data. Written here because no library does this on a moving sensor: allantools needs a static record.

Gyro noise density, in motion. What integration needs is the noise's density at low frequency (a
sensor's own low-pass keeps it while lowering the per-sample spread, so a per-sample std would be several
times too low for a filtered gyro). It is read off the Hadamard variance: with m_k the means over
consecutive runs of tau, (m_k+2 - 2 m_k+1 + m_k)^2 / 6 = nd^2 / tau for noise that is white at tau; the
second difference cancels the bias and any steady angular acceleration. Over the log the quietest blocks
(8 triples) are pooled: those below twice the lower quartile (a noise-only block scatters by ~35 %, so the
cut keeps the noise-only blocks and drops the moving ones); the cut also drops a noise-only pool's noisiest
~13 %, so the pool's mean is divided by its value on white noise (``quiet_consistency``, computed once on a
fixed draw: 0.896 for these blocks). nd(tau) is computed for tau from one sample
to 0.25 s: a low-pass makes it rise at short tau up to the true density (measured: the MPU6050 model's
DLPF plateaus from ~0.2 s), motion makes it rise at long tau (a walking person: from the first samples
on), white noise is flat. The estimate is the flattest stretch of that curve (the mean of its two ends)
before it first rises faster than tau^2 (``MOTION_SLOPE``: motion grows as tau^2.5, a low-pass at most
as tau^1.5; a phone carried on a walk moves at every tau and its curve flattens again only far above the
noise: 500x the true density on a simulated walk, seed 1, before this cut); its sigma is the scatter of the pooled blocks over sqrt(blocks).

Magnetometer: the first differences of the quietest 0.5 s windows give the per-sample white noise. The field model's own
error (a building's field, another field model in orbit) is not white: it shows as the spread of
|B_meas| - |B_ref| beyond the white noise, and is treated as common to the samples of one keyframe
(those samples together count as one measurement of the disturbed field).

Gravity direction, in motion: a gravity factor (factors/gravity.py) takes the mean specific force of a
keyframe window moved into one body frame. Averaged in one frame, a linear acceleration contributes its
window mean, (v_end - v_start) / T, which tilts the measured "up" by its horizontal part over g. Its size
is read off each window's two halves, moved into the same frame, without the attitude: with independent
velocities at the window's start, middle and end (sigma_v per axis), the whole mean has variance
2 sigma_v^2 / T^2 and the difference of the half means, d = 2 (2 v_mid - v_start - v_end) / T, has
24 sigma_v^2 / T^2, so var(mean) = var(d) / 12 per axis; d's part across the measured "up" (two axes) gives
the tilt: sigma_tilt^2 = mean |d_perp|^2 / 24 / g^2, over the windows in motion below the gravity factor's
rate gate (all of them, not only those that pass its magnitude gate: that gate cuts the vertical part,
never the horizontal one). Windows at rest are left out (they get the rest sigma). The halves are moved
with the raw gyro (no bias yet): an unknown bias b adds |g| b T / 2 to d, so the sigma errs on the large side.

The local field on the ground: indoors the field is not IGRF's. Its magnitude is the median |B_meas|;
its dip below the horizontal is measured against gravity (the angle between the specific force at low
dynamics and the field, which does not depend on the attitude); the declination stays IGRF's (or the
user's), so the heading keeps its geographic reference.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

WINDOW_S = 0.5                 # window of the quiet-window search
MIN_WINDOW_SAMPLES = 8
QUIET_FACTOR = 2.0             # windows with variance below this times the lower quartile are pooled
MODEL_ERROR_MIN_RATIO = 1.25   # a |B| residual spread below this x the white noise is not a model error
                               # (quantisation and the radial projection of the noise reach ~1.1 x)


@dataclass(frozen=True)
class NoiseEstimate:
    """A white-noise level estimated from a log: value, its 1-sigma, and how."""

    value: float
    sigma: float
    method: str
    windows: int


def _window_stats(x: np.ndarray, n_win: int, carry: np.ndarray | None = None):
    """Per window of n_win first differences: their variance (mean over axes). ``carry`` (n-1, 3, 3): the
    rotation of each step (``carried_steps``); then a window's variance is the smaller of the plain and the
    carried differences' (module docstring of ``white_noise``)."""
    d = np.diff(x, axis=0)
    if carry is not None:
        dc = x[1:] - np.einsum("nji,nj->ni", carry, x[:-1])
        ok = np.all(np.isfinite(d), axis=1) & np.all(np.isfinite(dc), axis=1)
        a, b = _window_stats_of(d[ok], n_win), _window_stats_of(dc[ok], n_win)
        return None if a is None else np.minimum(a, b)
    return _window_stats_of(d[np.all(np.isfinite(d), axis=1)], n_win)


def carried_steps(gyro_t_ns: np.ndarray, omega_body_rad_s: np.ndarray, t_ns: np.ndarray) -> np.ndarray | None:
    """(n-1, 3, 3) DeltaR of the body from sample k to k+1 of the stamps ``t_ns`` by the gyro as measured (no
    bias known yet): a fixed reference vector reads DeltaR^T b_k at k+1. None without gyro samples around them."""
    from fusion.estimators.rotations import partial_rotations
    ok = np.all(np.isfinite(omega_body_rad_s), axis=1)
    gt, w = np.asarray(gyro_t_ns)[ok], np.asarray(omega_body_rad_s, dtype=float)[ok]
    if len(gt) < 2 or len(t_ns) < 2:
        return None
    R = partial_rotations(w, gt, int(gt[-1]), np.clip(np.asarray(t_ns), gt[0], gt[-1]), np.zeros(3))
    return np.einsum("nji,njk->nik", R[:-1], R[1:])                # R_k^T R_k+1


def _window_stats_of(d: np.ndarray, n_win: int):
    """Per window of n_win rows of the differences ``d``: their variance about the window's mean (mean over axes)."""
    k = len(d) // n_win
    if k < 1:
        return None
    D = d[:k * n_win].reshape(k, n_win, d.shape[1])
    D = D - D.mean(axis=1, keepdims=True)
    return np.mean(D**2, axis=(1, 2))


HADAMARD_TAU_S = 0.25          # longest averaging time of the density curve
HADAMARD_SAMPLES = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128)   # averaging lengths tried, in samples
HADAMARD_BLOCK = 8             # triples of tau-means per block (the block is what the quiet search ranks)
MOTION_SLOPE = 2.0             # d log nd / d log tau above which the curve is motion, not noise: a smooth rate's
                               # Hadamard residual grows as tau^2.5 (its second difference ~ tau^2); a sensor's
                               # low-pass makes white noise rise more slowly up to its density (the MPU6050
                               # model's DLPF: at most tau^1.5); white noise is flat


def _hadamard_blocks(means: np.ndarray, tau_s: float) -> np.ndarray:
    """nd^2 per block of HADAMARD_BLOCK overlapping triples of consecutive tau-means (mean over the axes):
    (m_k+2 - 2 m_k+1 + m_k)^2 / 6 * tau, what ``white_noise`` ranks and pools."""
    h = means[2:] - 2.0 * means[1:-1] + means[:-2]             # overlapping triples
    val = np.mean(h**2, axis=1) / 6.0 * tau_s
    nb = len(val) // HADAMARD_BLOCK
    return val[:nb * HADAMARD_BLOCK].reshape(nb, -1).mean(axis=1)


def _quiet_pool(var: np.ndarray) -> np.ndarray:
    """The windows whose variance lies below QUIET_FACTOR x the lower quartile (module docstring)."""
    q = float(np.percentile(var, 25))
    return var <= QUIET_FACTOR * q if q > 0 else np.zeros(len(var), bool)


CONSISTENCY_SEED = 16          # the fixed white-noise draw of ``quiet_consistency`` (deterministic estimates)
CONSISTENCY_VALUES = 600_000   # its size: the factor to ~0.3 %


@lru_cache(maxsize=None)
def quiet_consistency(statistic: str, n_win: int = 0) -> float:
    """The quiet pool's mean over the true variance, for white Gaussian noise: a consistency factor (as 1.4826
    is the MAD's) that the estimates are divided by. The pool drops a noise-only log's noisiest windows too
    (the cut is QUIET_FACTOR x the lower quartile of a skewed chi-square-like spread), so its mean is low:
    measured on white noise, by 11 % in variance for the Hadamard blocks (the gyro density 5.6 % low: 0.0094
    for a Basilisk gyro of 0.0100 deg/s/sqrt(Hz)) and 9 % for 8-sample magnetometer windows, < 0.5 % from 25
    samples on. A log with motion in more than a quarter of its windows raises the cut, keeps more of the
    noise-only ones, and is then over-corrected by at most that much: the safe side.
    ``statistic``: "hadamard" (HADAMARD_BLOCK overlapping triples of white means, the same for every tau) or
    "windows" (``_window_stats`` of ``n_win`` first differences)."""
    rng = np.random.default_rng(CONSISTENCY_SEED)
    if statistic == "hadamard":
        pool = _hadamard_blocks(rng.standard_normal((CONSISTENCY_VALUES // 3, 3)), 1.0)   # unit variance: E = 1
        return float(np.mean(pool[_quiet_pool(pool)]))
    if statistic == "windows":
        k = max(500, CONSISTENCY_VALUES // (3 * int(n_win)))
        var = _window_stats(rng.standard_normal((int(n_win) * k + 1, 3)), int(n_win))
        return float(0.5 * np.mean(var[_quiet_pool(var)]))     # a first difference's variance is twice
    raise ValueError(f"quiet_consistency: expected 'hadamard' or 'windows', got {statistic!r}")


def white_noise(t_ns: np.ndarray, x: np.ndarray, *, correlated: bool, carry: np.ndarray | None = None
                ) -> NoiseEstimate | None:
    """Per-sample white noise (``correlated=False``: first differences of the quietest 0.5 s windows) or the
    long-run noise density (``correlated=True``, units of x times sqrt(s)) of a 3-axis series. None when the
    log is too short or constant (quantised to zero differences).

    A body-frame vector (the magnetometer's field) also changes as the body turns: each window's differences
    lose their mean (a steady turn), not a turn that changes inside the window. With ``carry`` (the gyro's
    rotation of each step, ``carried_steps``) each window also gets the differences against the previous
    sample carried by the gyro, and its variance is the smaller of the two: the carried ones for a turning
    body, the plain ones where the gyro's unknown bias would turn a still one. Both are noise plus a
    nonnegative excess, so the smaller is the closer bound; on white noise they are the same numbers. Measured
    on a Basilisk orbit with its magnetometer at 1 Hz (120 nT; the window is then 8 s, a tumble turns the
    field by 25-40 deg inside it): 188.5 nT plain (NEES 1.83: a covariance too large), 118.1 nT with it (NEES
    2.66, inside its band).

    The density is the Hadamard variance at tau = HADAMARD_TAU_S: with m_k the means over consecutive
    tau-long runs, (m_k+2 - 2 m_k+1 + m_k)^2 / 6 = nd^2 / tau for noise that is white at tau, whatever
    filter shaped it at shorter times (a unity-gain low-pass keeps the density at low frequency); the
    second difference cancels a bias and a steady angular acceleration, and the quietest blocks of
    HADAMARD_BLOCK triples are pooled as above."""
    t_ns = np.asarray(t_ns)
    x = np.asarray(x, dtype=float)
    if len(t_ns) < 4 * MIN_WINDOW_SAMPLES:
        return None
    dt_s = float(np.median(np.diff(t_ns))) * 1e-9
    if not correlated:
        n_win = max(MIN_WINDOW_SAMPLES, int(round(WINDOW_S / dt_s)))
        var = _window_stats(x, n_win, carry)
        if var is None:
            return None
        quiet = _quiet_pool(var)
        if not quiet.any():
            return None
        kappa = quiet_consistency("windows", n_win)
        per = np.sqrt(0.5 * var[quiet] / kappa)
        n = int(quiet.sum())
        return NoiseEstimate(math.sqrt(0.5 * float(np.mean(var[quiet])) / kappa), float(np.std(per) / math.sqrt(n)),
                             "first differences of the quietest 0.5 s windows", n)
    ok = np.all(np.isfinite(x), axis=1)
    x = x[ok]
    curve = []
    kappa = quiet_consistency("hadamard")
    for m in HADAMARD_SAMPLES:
        if m * dt_s > HADAMARD_TAU_S or len(x) // m < 3 * HADAMARD_BLOCK:
            break
        k = len(x) // m
        blocks = _hadamard_blocks(x[:k * m].reshape(k, m, 3).mean(axis=1), m * dt_s)
        quiet = _quiet_pool(blocks)
        if not quiet.any():
            break
        curve.append((m, math.sqrt(float(np.mean(blocks[quiet])) / kappa), np.sqrt(blocks[quiet] / kappa)))
    if not curve:
        return None
    if len(curve) == 1:
        j = 0
    else:                      # the flattest stretch of nd(tau): white noise there (module docstring)
        slopes = [abs(math.log(curve[i + 1][1] / curve[i][1]) / math.log(curve[i + 1][0] / curve[i][0]))
                  for i in range(len(curve) - 1)]
        # ... among the stretches before the curve first rises faster than MOTION_SLOPE: past that it is
        # motion, whose curve can flatten again at long tau far above the noise (a walk that never stops)
        steep = [i for i, sl in enumerate(slopes) if sl > MOTION_SLOPE]
        cand = slopes[:steep[0]] if steep and steep[0] > 0 else slopes[:1] if steep else slopes
        j = int(np.argmin(cand))
    m, value, per = curve[j]
    if j + 1 < len(curve):
        value = 0.5 * (value + curve[j + 1][1])
    n = len(per)
    return NoiseEstimate(value, float(np.std(per) / math.sqrt(n)),
                         f"Hadamard variance, flattest stretch at tau {m * dt_s * 1e3:.0f} ms, quietest blocks", n)


def field_model_error_T(b_body_T: np.ndarray, b_ref_T: np.ndarray, white_T: float) -> float:
    """The field model's error beyond white noise: robust spread of |B_meas| - s |B_ref| (s = the log's
    median ratio, so a scale error is not counted), with the white noise's share removed."""
    m = np.linalg.norm(b_body_T, axis=1)
    r = np.linalg.norm(b_ref_T, axis=1)
    ok = np.isfinite(m) & (r > 0)
    if ok.sum() < 10:
        return 0.0
    s = float(np.median(m[ok] / r[ok]))
    res = m[ok] - s * r[ok]
    spread = 1.4826 * float(np.median(np.abs(res - np.median(res))))
    if spread < MODEL_ERROR_MIN_RATIO * white_T:
        return 0.0          # within what the white noise and the robust spread's own scatter explain
    return math.sqrt(spread**2 - white_T**2)


@dataclass(frozen=True)
class LocalField:
    """A constant reference field on the ground, from the data (module docstring)."""

    b_ref_T: tuple                 # in the reference frame
    magnitude_T: float
    magnitude_sigma_T: float
    dip_deg: float | None          # None: no accelerometer; IGRF's dip kept
    dip_sigma_deg: float | None
    samples: int


def local_field(b_body_T: np.ndarray, dip: tuple | None, b_ref_model_T: np.ndarray, frame: str,
                n_eff: int | None = None) -> LocalField:
    """The local field: magnitude from |B_meas|, dip from ``dip`` = (deg, sigma_deg, n) or the model's,
    declination from the model field ``b_ref_model_T`` (already carrying any user declination); ``n_eff``:
    the independent samples behind the magnitude's sigma (default: every sample)."""
    m = np.linalg.norm(b_body_T, axis=1)
    m = m[np.isfinite(m)]
    mag = float(np.median(m))
    mag_sig = 1.2533 * 1.4826 * float(np.median(np.abs(m - mag))) / math.sqrt(n_eff or len(m))
    med = np.median(b_ref_model_T, axis=0)
    i_n, i_e, down = (0, 1, 1.0) if frame == "ned" else (1, 0, -1.0)
    decl = math.atan2(med[i_e], med[i_n])
    if dip is None:
        dip_rad = math.atan2(down * med[2], math.hypot(med[0], med[1]))
        dip_deg, dip_sig = None, None
    else:
        dip_deg, dip_sig = float(dip[0]), float(dip[1])
        dip_rad = math.radians(dip_deg)
    h, z = mag * math.cos(dip_rad), mag * math.sin(dip_rad)
    b = np.zeros(3)
    b[i_n], b[i_e], b[2] = h * math.cos(decl), h * math.sin(decl), down * z
    return LocalField(tuple(float(v) for v in b), mag, mag_sig, dip_deg, dip_sig, int(len(m)))


GRAVITY_MIN_WINDOWS = 10       # windows in motion needed to estimate the gravity-direction sigma


def gravity_direction_sigma(gyro_t_ns: np.ndarray, omega_body_rad_s: np.ndarray, accel_body_m_s2: np.ndarray,
                            window_s: float, g_m_s2: float, max_rate_rad_s: float, rest_spread_m_s2: float,
                            rest_rate_rad_s: float) -> NoiseEstimate | None:
    """Per-axis sigma (rad) of the measured 'up' of a keyframe window in motion (module docstring), from
    non-overlapping windows of ``window_s`` below the rate gate and not at rest; None with fewer than
    ``GRAVITY_MIN_WINDOWS`` of them."""
    from fusion.estimators import gravity_windows
    t = np.asarray(gyro_t_ns, dtype=np.int64)
    if len(t) < 4:
        return None
    edges = np.searchsorted(t, np.arange(int(t[0]), int(t[-1]), int(round(window_s * 1e9)), dtype=np.int64))
    zero = np.zeros(3)
    d_perp2 = []
    for i0, i1 in zip(edges[:-1], edges[1:]):
        if i1 - i0 < 4:
            continue
        w, a = omega_body_rad_s[i0:i1], accel_body_m_s2[i0:i1]
        rate = float(np.mean(np.linalg.norm(w, axis=1)))
        if not rate < max_rate_rad_s:
            continue
        moved, ok = gravity_windows.moved_specific_force(w, a, t[i0:i1], int(t[i1]), zero)
        if len(moved) < 4:
            continue
        f = moved.mean(axis=0)
        spread = float(np.sqrt(np.mean(np.sum((moved - f) ** 2, axis=1))))
        if gravity_windows.is_rest(spread, rate, rest_spread_m_s2, rest_rate_rad_s):
            continue
        h = len(moved) // 2
        d = moved[:h].mean(axis=0) - moved[h:].mean(axis=0)
        up = f / np.linalg.norm(f)
        d_perp = d - (d @ up) * up
        d_perp2.append(float(d_perp @ d_perp))
    if len(d_perp2) < GRAVITY_MIN_WINDOWS:
        return None
    value = math.sqrt(float(np.mean(d_perp2)) / 24.0) / g_m_s2
    # the mean of N squares of a 2-dof Gaussian: relative sigma 1 / sqrt(N) of the variance, half that of sigma
    return NoiseEstimate(value, value / (2.0 * math.sqrt(len(d_perp2))),
                         f"half-window differences of the moved specific force over {window_s:g} s windows in motion",
                         len(d_perp2))
