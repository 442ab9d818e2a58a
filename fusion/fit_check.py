"""How well an estimate fits its own magnetometer samples: a check that needs no truth (``fusion.second_start``).

The residual of a magnetometer sample against the estimate, r = b_meas - R^T b_ref, divided by the model's
sigma, is chi-square with 3 degrees of freedom if the model holds. Two estimates of the same log see the
same samples and the same noise, so the difference of their mean chi-square is far more precise than
either value: that comparison picks the basin when two starts disagree (measured: an unfiltered MEMS gyro
tumbling about the axis the orbit turns the field about has a mirror solution whose spin-axis bias is off
by about twice the field's turn rate; its mean clipped chi-square was 3.31 against 3.27 at the right one).
Each sample counts at most ``CHI2_CLIP``, so a disturbance cannot decide the comparison.
"""
from __future__ import annotations

import numpy as np

CHI2_CLIP = 16.0                   # 4 sigma: a sample beyond counts as 16


def magnetometer_fit(est, meas, config) -> dict | None:
    """{'mean_clipped_chi2', 'samples'} over the magnetometer samples inside the estimate's span; None
    without samples."""
    from fusion.output_extras import mag_residuals_T
    t, r = mag_residuals_T(est, meas, config, est.diagnostics.get("hard_iron_T"))
    if len(t) == 0:
        return None
    chi2 = np.sum(r * r, axis=1) / float(config.mag_sigma_T) ** 2
    return {"mean_clipped_chi2": float(np.mean(np.minimum(chi2, CHI2_CLIP))), "samples": int(len(t))}
