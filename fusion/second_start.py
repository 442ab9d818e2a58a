"""A second start when the alignment's zero-bias assumption may have chosen the basin (``fusion.api``).

Without gravity (orbit, or a ground log without an accelerometer) the alignment carries its window's
magnetometer samples to the first keyframe with the gyro, the bias taken as zero. A turn-on bias of a few
tenths of a deg/s smears a 100 s window by tens of degrees, and the estimate can settle in a wrong basin
that fits the field almost as well: measured on an unfiltered MEMS gyro tumbling in orbit (seed 1 of
``fusion simulate --scenario orbit --gyro mems-nodlpf``), every estimator ended 173 deg from truth with a
median residual only 5 % above the model's.

So: the bias is estimated without the attitude over the log's first ``bias_init.WINDOW_S``
(``fusion.estimators.bias_init``). If carrying the alignment window with it instead of zero moves the
window's far end by more than ``SMEAR_LIMIT_DEG``, the estimator runs again from that alignment and the
run keeps the solution that fits the magnetometer better (``fusion.fit_check``: the same samples and noise
in both, so the comparison is sharp). The summary says which was kept and by how much.
"""
from __future__ import annotations

import math

import numpy as np

SMEAR_LIMIT_DEG = 5.0    # below: the two alignments differ by less than the alignment prior resolves
GAIN_MIN = 0.01          # the second solution must lower the mean clipped chi-square by 1 % to be kept


def second_start(meas, config, est, estimator_fn, progress=None):
    """(estimate, config, note): the estimate kept, the configuration that made it, and what was tried
    (None when no second start was needed)."""
    from fusion.estimators.bias_init import window_bias
    from fusion.estimators.problem import build_problem
    from fusion.fit_check import magnetometer_fit
    al = est.diagnostics.get("alignment") or {}
    if al.get("method") not in ("wahba-gyro-window", "single-vector") or config.align_bias_rad_s is not None:
        return est, config, None
    window_s = float(al.get("window_s") or 0.0)
    prob = build_problem(meas, config)
    wb = window_bias(prob, config)
    if wb is None:
        return est, config, None
    b_free = wb[0]
    smear_deg = math.degrees(float(np.linalg.norm(b_free)) * window_s)
    note = {"attitude_free_bias_deg_h": [float(x) for x in np.degrees(b_free) * 3600.0],
            "alignment_smear_deg": smear_deg, "tried": smear_deg > SMEAR_LIMIT_DEG}
    if smear_deg <= SMEAR_LIMIT_DEG:
        est.diagnostics["second_start"] = note
        return est, config, note
    config2 = config.replace(align_bias_rad_s=tuple(float(x) for x in b_free))
    est2 = estimator_fn(meas, config2, progress=progress)
    f1, f2 = magnetometer_fit(est, meas, config), magnetometer_fit(est2, meas, config2)
    note["fit_first_mean_clipped_chi2"] = None if f1 is None else f1["mean_clipped_chi2"]
    note["fit_second_mean_clipped_chi2"] = None if f2 is None else f2["mean_clipped_chi2"]
    keep2 = f1 is not None and f2 is not None and f2["mean_clipped_chi2"] < (1.0 - GAIN_MIN) * f1["mean_clipped_chi2"]
    note["kept"] = "second" if keep2 else "first"
    R1, R2 = _rot(est), _rot(est2)
    n = min(len(R1), len(R2))
    note["solutions_differ_deg"] = float(np.degrees(np.max((R1[:n].inv() * R2[:n]).magnitude()))) if n else None
    out, cfg = (est2, config2) if keep2 else (est, config)
    out.diagnostics["second_start"] = note
    if note["solutions_differ_deg"] is not None and note["solutions_differ_deg"] > 5.0:
        w = (f"two starts gave solutions up to {note['solutions_differ_deg']:.0f} deg apart (alignment with zero bias, "
             f"and with the attitude-free bias {np.round(np.degrees(b_free) * 3600.0).tolist()} deg/h); kept the "
             f"{note['kept']}, which fits the magnetometer better (mean clipped chi-square "
             f"{note['fit_first_mean_clipped_chi2']:.3f} vs {note['fit_second_mean_clipped_chi2']:.3f}): the log "
             "barely tells them apart, treat the attitude and bias sigmas as optimistic")
        out.diagnostics.setdefault("warnings", []).append(w)
    return out, cfg, note


def _rot(est):
    from fusion.frames import quat_wxyz_to_rotation
    return quat_wxyz_to_rotation(est.q_ref_body_wxyz)
