"""A gyro that clips, in the estimators (the model: ``fusion.saturation``): the clip levels found on the whole
log (``record_clip_levels``, on the ``Problem``; a stream adopts its alignment buffer's), and what its clipped runs
add to an interval's rotation covariance (``interval_clip_cov``, the graph's rotation factors and the innovation
gate's prediction) and to the samples carried through them with the gyro (``clip_var_after``: the magnetometer
samples and the gravity window moved into a keyframe's body frame). The MEKF reads the whole log's runs
(``fusion.estimators.mekf.clip_noise``)."""
from __future__ import annotations

import math

import numpy as np

from fusion import saturation
from fusion.estimators import rotations


def record_clip_levels(prob, source: str) -> None:
    """The gyro's clip levels (``fusion.saturation``), found on the whole log: recorded on the problem (the rotation
    factors' and the filter's wider covariance where a sample sits at one; a stream adopts them from its first
    buffer), the samples at one counted and warned about."""
    levels = saturation.clip_levels(prob.omega)
    prob.counts["gyro_clipped_samples"] = 0
    if levels is None:
        return
    prob.gyro_clip_levels = levels
    n = int(np.count_nonzero(saturation.clip_mask(prob.omega, levels).any(axis=1)))
    prob.counts["gyro_clipped_samples"] = n
    prob.warnings.append(f"{source}: {n} gyro samples ({100.0 * n / len(prob.omega):.2g} %) at the sensor's clip level "
                         f"({math.degrees(float(np.nanmax(levels))):.4g} deg/s): the rotation they miss is unknown, so "
                         f"the gyro's covariance widens there (sigma = the level x the clipped time) and the "
                         f"magnetometer and gravity hold the attitude across them")


def clip_runs(prob, i0: int, i1: int):
    """The clipped runs among gyro samples [i0, i1) (``fusion.saturation.run_variances``): (rows within the
    stretch, variances (m, 3) rad^2), or None when none is clipped."""
    levels = prob.gyro_clip_levels
    if levels is None:
        return None
    mask = saturation.clip_mask(prob.omega[i0:i1], levels)
    if not mask.any():
        return None
    dt_s = np.diff(prob.gyro_t_ns[i0:i1 + 1]) * 1e-9
    return saturation.run_variances(mask, dt_s, saturation.axis_levels(levels))


def clip_cov(prob, i0: int, i1: int, dR_to_end) -> np.ndarray | None:
    """The covariance (3x3, rad^2, body axes at the end of gyro samples [i0, i1)) the clipped runs among
    those samples add to their preintegrated rotation, or None when none is clipped. ``dR_to_end(rows)``:
    the rotations (m, 3, 3) from just after each of those samples (index within the stretch) to the
    stretch's end, which carry each run's error into the end's body axes (fusion.saturation)."""
    runs = clip_runs(prob, i0, i1)
    if runs is None:
        return None
    rows, var = runs
    A = dR_to_end(rows)                                  # R(after row -> end); error e_end = A^T e_row
    return np.einsum("nji,nj,njk->ik", A, var, A)


def clip_var_after(prob, i0: int, i1: int, t_ns: np.ndarray) -> np.ndarray | None:
    """For samples at ``t_ns`` carried with the gyro to the end of samples [i0, i1) (magnetometer samples and
    the accelerometer's window into a keyframe's body frame): the angle variance (rad^2, summed over the axes:
    isotropic and on the safe side) of the clipped runs that end after each of them, or None without any."""
    runs = clip_runs(prob, i0, i1)
    if runs is None:
        return None
    rows, var = runs
    t_after = np.asarray(prob.gyro_t_ns[i0:i1 + 1])[rows + 1]          # a slice: a stream's rows index no other way
    tail = np.concatenate([np.cumsum(var.sum(axis=1)[::-1])[::-1], [0.0]])
    return tail[np.searchsorted(t_after, np.asarray(t_ns), side="right")]


def interval_clip_cov(prob, k: int, t: np.ndarray, w: np.ndarray, bias_hat: np.ndarray) -> np.ndarray | None:
    """The covariance interval k's clipped gyro samples add to its rotation (``clip_cov``; body axes at t_k+1),
    carried to the interval's end with the rates ``w`` (those the interval is built with) less ``bias_hat``."""
    i0, i1 = int(prob.kf_gyro_idx[k]), int(prob.kf_gyro_idx[k + 1])
    t_end = int(prob.gyro_t_ns[i1])

    stamps = np.asarray(prob.gyro_t_ns[i0:i1 + 1])             # a slice: a stream's rows index no other way

    def to_end(rows):
        q = np.append(stamps[rows + 1], t_end)
        dR = rotations.partial_rotations(w, t, t_end, q, bias_hat)
        return np.einsum("nji,jk->nik", dR[:-1], dR[-1])            # DeltaR(after row -> end)
    return clip_cov(prob, i0, i1, to_end)
