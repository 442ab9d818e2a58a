"""The overlapping Allan deviation of a rate-type record, axis by axis, and the noise terms read off it
(IEEE Std 952-1997 Annex C; El-Sheimy, Hou & Niu, IEEE TIM 57(1) 2008); ``fusion.characterize`` runs it
on a static log:

* the overlapping Allan deviation sigma(tau) (allantools ``oadev``, NIST SP 1065 eq. 11) on a log
  grid of ``TAUS_PER_DECADE`` taus per decade from one sample to ``MAX_TAU_FRACTION`` of the record;
* three read-offs, each with a ``CI_LEVEL`` (1 sigma) confidence interval:

  - white noise, slope -1/2: sigma(tau) = N / sqrt(tau), N = sigma(1 s) on a -1/2 line fitted over
    the white-noise region. For the gyro N is the angle random walk (rad/s/sqrt(Hz) = rad/sqrt(s),
    Kalibr's ``gyroscope_noise_density``); for the magnetometer the noise density (T/sqrt(Hz));
  - bias instability, the flat minimum: B = sigma_min / sqrt(2 ln 2 / pi) = sigma_min / 0.664
    (flicker noise: sigma = 0.664 B). With no flicker in the record (the simulator has none) the
    minimum is where the white and random-walk lines cross, B = sqrt(2 N K / sqrt(3)) / 0.664;
  - random walk, slope +1/2: sigma(tau) = K sqrt(tau / 3), K = sigma(3 s) on a +1/2 line fitted over
    the random-walk region (rate random walk, rad/s^2/sqrt(Hz), Kalibr's ``gyroscope_random_walk``).

Why allantools: it is the reference Python implementation of NIST SP 1065 (oadev, Greenhall's
equivalent degrees of freedom, the chi-square interval), and on one hour at 100 Hz its ``oadev``
takes ~0.1 s an axis on our ~50-tau grid (a cumulative-sum phase, one vectorised pass per tau), so
there is no speed reason for our own. Its wheel declares pytest, numpydoc and matplotlib as
run-time requirements, which pulls sphinx into an install; that is packaging weight, not a defect.

Fit regions, chosen from the curve itself (no sensor-specific tuning). The local slope s(tau) of
ln sigma against ln tau is a least-squares slope over ``SLOPE_WINDOW`` neighbours either side, with
its statistical std s_sd from the points' degrees of freedom (var ln sigma = 1 / (2 edf)). A point
is on a line of slope s0 when |s - s0| <= max(``SLOPE_TOL``, 2 s_sd). The systematic part matters: a
bend of the curve biases a fit by about as much as it bends the slope (for sigma^2 = N^2/tau (1 - d),
s = -1/2 + d/2 while sigma is low by d/2), so ``SLOPE_TOL`` = 0.025 keeps that bias below ~2.5 %
where the curve is precise, and the noise term widens the band only where the curve is itself that
uncertain. The longest run of such points is the region. For the white line it is searched from the
first falling point (past a low-pass's rising part) to the curve's minimum; this excludes the gyro
low-pass's bend at short tau (the MPU6050's 5 Hz DLPF pulls sigma 5 % low at 0.3 s, 2 % at 1 s) and
the turn towards the minimum, whatever the filter or the noise levels.

The two lines are fitted alternately (up to ``MAX_PASSES``), each on the curve with the other one
removed in variance (independent processes add in Allan variance): the +1/2 fit uses
sigma_r^2 = sigma^2 - N^2 / tau, whose slope is +1/2 wherever the walk is the only other process, so it
can use the well-determined taus near the crossing; the -1/2 fit uses sigma^2 - K^2 tau / 3. Each
point's variance is scaled by the subtraction's amplification (sigma^2 / sigma_r^2)^2, and a point
counts only if sigma_r^2 stands ``Z_SIGNIFICANT`` (3) standard deviations above zero (otherwise a chance
upward excursion of a white-noise-only curve would pass for a walk). The random-walk region must have
``MIN_RW_POINTS`` (0.4 decade); without one the record is too short, or the walk too small, to show
it, and K is an upper bound, the +1/2 line through the last point (``rw_status = 'upper-bound'``).

Fits: with the slope fixed, ln N = sum w_i (ln sigma_i + ln(tau_i)/2) / sum w_i with inverse-variance
weights w_i (= 2 edf_i without a subtraction); K likewise with the +1/2 slope. The free-slope weighted
fit over the white region is reported as ``white_fit_slope`` (+- its formal standard error). The
minimum is searched among the points whose variance is known to 1/3 (edf >= 18; the deepest chance
dip of the noisy long-tau tail would otherwise be taken) and refined by a weighted parabola in
(ln tau, ln sigma) through its ``SLOPE_WINDOW`` neighbours either side. If the curve is still falling
at the last such point, B is an upper bound (``bi_status = 'upper-bound'``).

Confidence intervals: the chi-square interval of the Allan deviation (NIST SP 1065 eq. 45) with
Greenhall's equivalent degrees of freedom (Greenhall & Riley 2004, allantools ``edf_greenhall``,
overlapping ADEV, d = 2) for the noise type that the local slope shows (alpha = -2 s - 1 rounded and
clipped to white FM 0 .. random-walk FM -2). A fitted N or K takes the relative interval of the
best-determined point of its region (for K after the subtraction's amplification): the overlapping
estimates at neighbouring taus share most of their data, so a least-squares standard error over the
region would treat them as independent and be too narrow, while the fit cannot be much better
determined than its best point. B takes the interval of its lowest point. Upper bounds have none
(NaN). The intervals are statistical only: a low-pass bend inside the white region (<= ``SLOPE_TOL``)
is a bias they do not cover (on the 5 Hz DLPF model, N comes out ~1 % low).

Known limits: flicker (the bias-instability floor) is not removed before the +1/2 fit, so with a
strong floor K is found only where the walk clearly dominates it (often an upper bound on records of
a few hours); B read at the minimum is high when the floor is not flat there (white noise or the
walk still contribute), as with every Allan minimum read-off. Gaps in the sample times (``fusion.gaps``)
are counted (``n_gaps``) but not bridged: the Allan deviation assumes uniform sampling. Rows with NaN are
dropped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy import stats

CI_LEVEL = math.erf(1.0 / math.sqrt(2.0))   # 0.6827: one-sigma intervals
TAUS_PER_DECADE = 10
MAX_TAU_FRACTION = 0.25                     # longest tau: a quarter of the record (>= 4 averages)
SLOPE_WINDOW = 2                            # local slope from +-2 grid neighbours (~ +-0.2 decade)
SLOPE_TOL = 0.025                           # systematic slope tolerance (~2.5 % bias at most)
MIN_WHITE_POINTS = 3
MIN_RW_POINTS = 5                           # >= 0.4 decade of +1/2 slope
Z_SIGNIFICANT = 3.0                         # a fitted point's sigma_r^2 > 3 sd above 0
MAX_PASSES = 4                              # alternating white / random-walk fits
TAU_WHITE_READ_S = 1.0                      # N = sigma(1 s) on the -1/2 line
TAU_RW_READ_S = 3.0                         # K = sigma(3 s) on the +1/2 line
BI_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)   # 0.6643: flicker sigma = 0.664 B


@dataclass(frozen=True, eq=False)
class AllanCurve:
    """One axis's overlapping Allan deviation with its statistics (all arrays (K,))."""

    tau_s: np.ndarray
    adev: np.ndarray            # in the unit of the samples
    edf: np.ndarray             # Greenhall equivalent degrees of freedom
    adev_lo: np.ndarray         # CI_LEVEL interval
    adev_hi: np.ndarray
    slope: np.ndarray           # local d ln(adev) / d ln(tau)
    slope_sd: np.ndarray        # its statistical std


def tau_grid_m(n_samples: int, taus_per_decade: int = TAUS_PER_DECADE,
               max_tau_fraction: float = MAX_TAU_FRACTION) -> np.ndarray:
    """Averaging factors m (tau = m / rate): log-spaced, unique integers from 1 to a fraction of N."""
    m_max = max(int(max_tau_fraction * (n_samples - 1)), 1)
    n = max(int(math.ceil(taus_per_decade * math.log10(m_max))) + 1, 2)
    return np.unique(np.rint(np.logspace(0.0, math.log10(m_max), n)).astype(np.int64))


def _local_slope(ln_tau: np.ndarray, ln_adev: np.ndarray, var_ln: np.ndarray,
                 half_window: int = SLOPE_WINDOW) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares slope over +-half_window neighbours and its std for independent errors var_ln."""
    k = len(ln_tau)
    slope = np.full(k, np.nan)
    sd = np.full(k, np.nan)
    for i in range(k):
        lo, hi = max(0, i - half_window), min(k, i + half_window + 1)
        x = ln_tau[lo:hi]
        y = ln_adev[lo:hi]
        v = var_ln[lo:hi]
        ok = np.isfinite(y) & np.isfinite(v)
        if np.count_nonzero(ok) < 2:
            continue
        x, y, v = x[ok], y[ok], v[ok]
        dx = x - x.mean()
        sxx = float(dx @ dx)
        slope[i] = float(dx @ (y - y.mean())) / sxx
        sd[i] = math.sqrt(float((dx * dx) @ v)) / sxx
    return slope, sd


def _alpha_from_slope(slope: np.ndarray) -> np.ndarray:
    """Power-law noise type of the frequency data from the Allan slope mu/2 (mu = -alpha - 1),
    clipped to white FM (0) .. random-walk FM (-2)."""
    s = np.where(np.isfinite(slope), slope, 0.0)
    return np.clip(np.rint(-2.0 * s - 1.0), -2, 0).astype(int)


def chi2_interval(adev: np.ndarray, edf: np.ndarray, ci: float = CI_LEVEL) -> tuple[np.ndarray, np.ndarray]:
    """The chi-square interval of an Allan deviation with ``edf`` degrees of freedom (NIST SP 1065
    eq. 45; the same as allantools ``confidence_interval``, vectorised)."""
    edf = np.asarray(edf, dtype=float)
    lo_q, hi_q = (1.0 - ci) / 2.0, 1.0 - (1.0 - ci) / 2.0
    adev = np.asarray(adev, dtype=float)
    return (adev * np.sqrt(edf / stats.chi2.ppf(hi_q, edf)),
            adev * np.sqrt(edf / stats.chi2.ppf(lo_q, edf)))


def allan_deviation(x: np.ndarray, rate_hz: float, *, taus_per_decade: int = TAUS_PER_DECADE,
                    max_tau_fraction: float = MAX_TAU_FRACTION) -> AllanCurve:
    """Overlapping Allan deviation of rate-type samples ``x`` (1-D) at ``rate_hz``.

    The mean is removed first (it does not change sigma, but keeps the integrated phase small).
    """
    import allantools

    x = np.asarray(x, dtype=float)
    x = x - x.mean()
    m = tau_grid_m(len(x), taus_per_decade, max_tau_fraction)
    tau, adev, _, _ = allantools.oadev(x, rate=rate_hz, data_type="freq", taus=m / rate_hz)
    tau = np.asarray(tau, dtype=float)
    adev = np.asarray(adev, dtype=float)
    m_used = np.rint(tau * rate_hz).astype(np.int64)
    ln_tau = np.log(tau)
    with np.errstate(divide="ignore"):
        ln_adev = np.log(adev)
    # first pass: slope with a rough edf (white FM) -> noise type -> Greenhall edf -> final slope
    n_phase = len(x) + 1
    edf = _edf(np.zeros(len(m_used), dtype=int), m_used, n_phase)
    slope, _ = _local_slope(ln_tau, ln_adev, 1.0 / (2.0 * edf))
    edf = _edf(_alpha_from_slope(slope), m_used, n_phase)
    slope, slope_sd = _local_slope(ln_tau, ln_adev, 1.0 / (2.0 * edf))
    lo, hi = chi2_interval(adev, edf)
    return AllanCurve(tau, adev, edf, lo, hi, slope, slope_sd)


def _edf(alpha: np.ndarray, m: np.ndarray, n_phase: int) -> np.ndarray:
    import allantools

    return np.array([float(allantools.edf_greenhall(alpha=int(a), d=2, m=int(mi), N=n_phase,
                                                    overlapping=True, modified=False))
                     for a, mi in zip(alpha, m)])


# ----------------------------------------------------------------------------- read-offs

def _longest_run(mask: np.ndarray) -> Optional[tuple[int, int]]:
    """(start, stop) of the longest run of True (first of equals), or None."""
    best, start = None, None
    for i, v in enumerate(list(mask) + [False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if best is None or i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    return best


def _weighted_line(ln_tau, ln_adev, w):
    """Free-slope weighted fit ln sigma = a + b ln tau: (b, formal std of b)."""
    if len(ln_tau) < 3:
        return math.nan, math.nan
    sw = w.sum()
    xm = (w @ ln_tau) / sw
    ym = (w @ ln_adev) / sw
    sxx = float(w @ (ln_tau - xm) ** 2)
    b = float(w @ ((ln_tau - xm) * (ln_adev - ym))) / sxx
    resid = ln_adev - (ym + b * (ln_tau - xm))
    s2 = float(w @ resid**2) / (len(ln_tau) - 2)
    return b, math.sqrt(s2 / sxx)


def _line_fit(c: AllanCurve, slope0: float, tau_read_s: float, var_other: np.ndarray, lo: int, hi: int,
              min_points: int) -> Optional[dict]:
    """Fit a line of slope ``slope0`` to ln sigma_r = ln sqrt(sigma^2 - var_other) over the longest run of
    grid points in [lo, hi) whose local slope is within max(SLOPE_TOL, 2 sd) of ``slope0``; the line's
    value at ``tau_read_s`` with the interval of the run's best point. None without such a run."""
    var_r = c.adev**2 - var_other
    pos = (var_r > 0) & (c.adev > 0)
    safe = np.where(pos, var_r, 1.0)
    amp = np.where(pos, c.adev**2 / safe, np.inf)           # variance amplification of the subtraction
    ln_r = np.where(pos, 0.5 * np.log(safe), np.nan)
    var_ln = np.where(pos, amp**2 / (2.0 * c.edf), np.nan)   # var ln sigma_r
    ln_tau = np.log(c.tau_s)
    slope, slope_sd = _local_slope(ln_tau, ln_r, var_ln)
    # sigma_r^2 must stand Z_SIGNIFICANT sd above zero (var sigma^2 = 2 sigma^4 / edf): without it a
    # chance upward excursion of a white-noise-only curve at long tau would pass as a random walk
    z = np.where(pos, (1.0 / amp) * np.sqrt(c.edf / 2.0), 0.0)
    ok = (pos & (z >= Z_SIGNIFICANT) & np.isfinite(slope)
          & (np.abs(slope - slope0) <= np.maximum(SLOPE_TOL, 2.0 * slope_sd)))
    ok[:max(lo, 0)] = False
    ok[max(hi, 0):] = False
    run = _longest_run(ok)
    if run is None or run[1] - run[0] < min_points:
        return None
    idx = np.arange(*run)
    w = 1.0 / var_ln[idx]
    ln_value = float(w @ (ln_r[idx] - slope0 * ln_tau[idx]) / w.sum()) + slope0 * math.log(tau_read_s)
    value = math.exp(ln_value)
    edf_eff = c.edf[idx] / amp[idx] ** 2
    j = int(np.argmax(edf_eff))
    ci_lo, ci_hi = chi2_interval(1.0, edf_eff[j])
    b, b_se = _weighted_line(ln_tau[idx], ln_r[idx], w)
    return dict(value=value, ci=(value * float(ci_lo), value * float(ci_hi)), status="fit",
                i0=int(idx[0]), i1=int(idx[-1]), slope=b, slope_se=b_se)


def read_curve(c: AllanCurve) -> tuple[dict, dict, dict]:
    """White (-1/2), random-walk (+1/2) and minimum read-offs of one axis; see the module docstring.

    The two lines are fitted alternately, each on the curve with the other removed in variance,
    until the white-noise value settles (a few passes)."""
    neg = np.flatnonzero(np.isfinite(c.slope) & (c.slope < 0))
    start = int(neg[0]) if len(neg) else 0              # past a low-pass's rising part
    i_min = start + int(np.argmin(c.adev[start:]))
    last = len(c.tau_s) - 1
    var_k = np.zeros_like(c.tau_s)
    white = rw = None
    for _ in range(MAX_PASSES):
        white = _line_fit(c, -0.5, TAU_WHITE_READ_S, var_k, start, max(i_min, start + MIN_WHITE_POINTS),
                          MIN_WHITE_POINTS)
        if white is None:
            # no clean -1/2 stretch: the single point whose slope is nearest -1/2, before the minimum
            seg = np.abs(c.slope[start:max(i_min, start + 1)] + 0.5)
            i = start + int(np.nanargmin(seg)) if np.any(np.isfinite(seg)) else start
            n = c.adev[i] * math.sqrt(c.tau_s[i] / TAU_WHITE_READ_S)
            white = dict(value=n, ci=(n * c.adev_lo[i] / c.adev[i], n * c.adev_hi[i] / c.adev[i]),
                         status="nearest-slope", i0=i, i1=i, slope=math.nan, slope_se=math.nan)
        var_n = white["value"] ** 2 / c.tau_s * TAU_WHITE_READ_S
        new_rw = _line_fit(c, 0.5, TAU_RW_READ_S, var_n, white["i1"] + 1, last + 1, MIN_RW_POINTS)
        if new_rw is None:
            k = c.adev[last] * math.sqrt(TAU_RW_READ_S / c.tau_s[last])
            new_rw = dict(value=k, ci=(math.nan, math.nan), status="upper-bound", i0=last, i1=last)
            new_var_k = np.zeros_like(c.tau_s)
        else:
            new_var_k = new_rw["value"] ** 2 * c.tau_s / TAU_RW_READ_S
        done = rw is not None and abs(new_rw["value"] / rw["value"] - 1.0) < 1e-3
        rw, var_k = new_rw, new_var_k
        if done:
            break
    return white, rw, _bi_read(c, start)


def _bi_read(c: AllanCurve, start: int) -> dict:
    # only points whose variance is known to 1/Z_SIGNIFICANT (edf >= 2 Z^2): the minimum of the noisy
    # long-tau tail would otherwise pick its deepest chance dip
    good = np.flatnonzero(c.edf >= 2.0 * Z_SIGNIFICANT**2)
    last = int(good[-1]) if len(good) and good[-1] > start else len(c.tau_s) - 1
    i = start + int(np.argmin(c.adev[start:last + 1]))
    if i == last:
        b = c.adev[i] / BI_FACTOR
        return dict(value=b, ci=(math.nan, math.nan), status="upper-bound", tau_s=float(c.tau_s[i]),
                    adev_min=float(c.adev[i]))
    lo, hi = max(start, i - SLOPE_WINDOW), min(last + 1, i + SLOPE_WINDOW + 1)
    x, y, w = np.log(c.tau_s[lo:hi]), np.log(c.adev[lo:hi]), 2.0 * c.edf[lo:hi]
    ln_min, ln_tau_min = y[i - lo], x[i - lo]
    if hi - lo >= 3:
        a2, a1, a0 = np.polyfit(x - x[i - lo], y, 2, w=np.sqrt(w))
        if a2 > 0:
            xv = -a1 / (2.0 * a2)
            if x[0] - x[i - lo] <= xv <= x[-1] - x[i - lo]:
                ln_min, ln_tau_min = a0 - a1**2 / (4.0 * a2), x[i - lo] + xv
    s_min = math.exp(ln_min)
    b = s_min / BI_FACTOR
    return dict(value=b, ci=(b * c.adev_lo[i] / c.adev[i], b * c.adev_hi[i] / c.adev[i]), status="minimum",
                tau_s=math.exp(ln_tau_min), adev_min=s_min)


