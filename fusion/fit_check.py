"""Does the estimate fit its own magnetometer samples? A check that needs no truth.

The residual of a magnetometer sample against the estimate, r = b_meas - R^T b_ref, divided by the model's
sigma, is chi-square with 3 degrees of freedom if the model holds: its median is 2.366. A disturbance or
an outlier moves the tail, not the median (up to half the samples), so the median over every sample used
is the statistic: a ratio ``median(|r|^2 / sigma^2) / 2.366`` well above 1 means the attitude does not
explain the field it saw. Two causes: the field model is worse than modelled, or the estimator converged
to a wrong solution (measured: an unfiltered MEMS gyro tumbling about the axis the orbit turns the field
about has a mirror solution whose spin-axis bias is off by about twice the field's turn rate; median
residual 475 nT against 311 nT at truth, ratio 2.6). Either way the estimate must not be printed as
confident: the run says so (a warning) and, where it can, restarts the alignment (``fusion.api``).
"""
from __future__ import annotations

import numpy as np

CHI2_3DOF_MEDIAN = 2.3660          # scipy.stats.chi2(3).median()
CHI2_CLIP = 16.0                   # 4 sigma: a sample beyond counts as 16 (a disturbance must not decide a comparison)
FIT_RATIO_LIMIT = 2.0              # residual RMS 1.41x the model's: beyond a sigma misjudged by 20-30 %


def magnetometer_fit(est, meas, config) -> dict | None:
    """{'median_chi2_ratio', 'mean_clipped_chi2', 'samples'} over the magnetometer samples inside the
    estimate's span; None without samples. ``mean_clipped_chi2`` compares two estimates of the same log
    (the same samples and noise in both: their difference is far more precise than either value)."""
    from fusion.output_extras import mag_residuals_T
    t, r = mag_residuals_T(est, meas, config, est.diagnostics.get("hard_iron_T"))
    if len(t) == 0:
        return None
    chi2 = np.sum(r * r, axis=1) / float(config.mag_sigma_T) ** 2
    return {"median_chi2_ratio": float(np.median(chi2) / CHI2_3DOF_MEDIAN),
            "mean_clipped_chi2": float(np.mean(np.minimum(chi2, CHI2_CLIP))), "samples": int(len(t))}


def fit_warning(fit: dict | None, what: str) -> str | None:
    """The one-line warning for a poor fit, None when it fits."""
    if fit is None or fit["median_chi2_ratio"] <= FIT_RATIO_LIMIT:
        return None
    return (f"{what}: the estimate does not fit its magnetometer samples (median residual "
            f"{np.sqrt(fit['median_chi2_ratio']):.1f}x the model's sigma over {fit['samples']} samples): "
            "a field model worse than modelled or a wrong convergence; do not trust this attitude or bias")
