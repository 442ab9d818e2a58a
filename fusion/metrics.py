"""Accuracy against truth, consistency (NEES), and the observability report.

Errors are compared on the manifold (H9): the attitude error is the rotation vector of
``R_est R_true^T`` about the reference axes (the axes of ``Estimate.cov_att_rad2``), its norm the
geodesic angle; NEES = e^T P^-1 e (3 dof, mean 3 when consistent).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from fusion.calibration_summary import calibration_rows, calibration_summary
from fusion.frames import (cone_angle_deg, quat_conj_wxyz, quat_exp_wxyz, quat_log_wxyz, quat_multiply_wxyz,
                           quat_unit_wxyz, quat_wxyz_to_rotation)
from fusion.types import Estimate, Measurements, Reference, Truth
from fusion.units import DEG_H_PER_RAD_S, RAD2DEG
from fusion.units import fmt3 as _fmt3

# the per-row metrics (slerped truth, error, NEES) run this many rows at a time: at every gyro sample of a 3 h
# log (1.08 M rows) the whole-array temporaries took ~270 MiB; elementwise, so the numbers are the same
BLOCK_ROWS = 1 << 16
SETTLE_FRACTION = 0.25     # accuracy is scored after the first quarter of the record (alignment, bias)
UNOBSERVABLE_SIGMA_DEG = 10.0


def slerp_wxyz_at(key_t_ns: np.ndarray, q_wxyz: np.ndarray, t_ns: np.ndarray) -> Rotation:
    """scipy's ``Slerp`` of the attitudes ``q_wxyz`` at ``key_t_ns`` (>= 2, increasing) evaluated at
    ``t_ns`` (inside the keys' span), times in float ns counted from ``key_t_ns[0]`` in ns.

    The same numbers as ``Slerp((key_t_ns - t0).astype(float), R)((t_ns - t0).astype(float))``, to the bit,
    but at a cost that follows the queries: Slerp's set-up (a relative rotation and its rotation vector per
    key interval) is made only for the intervals a query falls in, so 36,000 magnetometer stamps against
    360,000 gyro-rate attitudes cost what 36,000 keys would. The interval of a query is Slerp's own rule
    (``searchsorted(times, t) - 1``, the first key for t = t0), and each interval's arithmetic is the same
    element-wise operations on the same numbers, so the result is identical."""
    t0 = key_t_ns[0]
    times = (np.asarray(key_t_ns) - t0).astype(float)
    tq = (np.asarray(t_ns) - t0).astype(float)
    if 2 * len(tq) < len(times) and len(tq) and tq.min() >= times[0] and tq.max() <= times[-1]:
        i = np.clip(np.searchsorted(times, tq) - 1, 0, len(times) - 2)
        keep = np.zeros(len(times), dtype=bool)
        keep[i], keep[i + 1] = True, True
        times, q_wxyz = times[keep], np.asarray(q_wxyz)[keep]
    return Slerp(times, quat_wxyz_to_rotation(q_wxyz))(tq)


def truth_attitude_at(truth: Truth, t_ns: np.ndarray) -> tuple[Rotation, np.ndarray]:
    """Truth R_ref_body slerped to t_ns; also a mask of times inside the truth span."""
    tt = truth.attitude_t_ns
    inside = (t_ns >= tt[0]) & (t_ns <= tt[-1])
    if len(tt) == 1:
        rot = quat_wxyz_to_rotation(truth.q_ref_body_wxyz)
        return Rotation.from_quat(np.repeat(rot.as_quat()[None], len(t_ns), 0)), inside
    return slerp_wxyz_at(tt, truth.q_ref_body_wxyz, np.clip(t_ns, tt[0], tt[-1])), inside


def truth_bias_at(truth: Truth, t_ns: np.ndarray) -> np.ndarray | None:
    if truth.bias_t_ns is None:
        return None
    tb = (truth.bias_t_ns - truth.bias_t_ns[0]).astype(float)
    tq = (t_ns - truth.bias_t_ns[0]).astype(float)
    return np.stack([np.interp(tq, tb, truth.gyro_bias_body_rad_s[:, i]) for i in range(3)], axis=-1)


# Quaternion algebra on arrays, here rather than with scipy's Rotation: scipy 1.17 costs ~0.5 us per
# element and operation, so the per-sample accuracy of one hour (360,000 gyro-rate attitudes against the
# truth: a slerp, a product and a logarithm) took ~0.6 s; these numpy lines do it ~20x faster and agree
# with scipy to float64 round-off (tests/test_metrics.py). Hamilton product, scalar first (wxyz):
# quat_mul(p, q) is the rotation R_p R_q, as scipy's Rotation p * q.

def slerp_quat_wxyz(key_t_ns: np.ndarray, q_wxyz: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """The attitudes ``q_wxyz`` at ``key_t_ns`` (increasing) slerped to ``t_ns`` (clipped to the keys' span),
    as scipy's ``Slerp``: in the key interval [t_i, t_i+1) holding t (the first for t = t_0, the last for
    t = t_end), q_i Exp(alpha Log(q_i^-1 q_i+1)) with alpha the fraction of the interval."""
    q_wxyz = quat_unit_wxyz(np.asarray(q_wxyz, dtype=float))
    if len(key_t_ns) == 1:
        return np.repeat(q_wxyz, len(t_ns), axis=0)
    times = (np.asarray(key_t_ns) - key_t_ns[0]).astype(float)
    tq = (np.clip(t_ns, key_t_ns[0], key_t_ns[-1]) - key_t_ns[0]).astype(float)
    i = np.clip(np.searchsorted(times, tq) - 1, 0, len(times) - 2)
    alpha = (tq - times[i]) / (times[i + 1] - times[i])
    rel = quat_log_wxyz(quat_multiply_wxyz(quat_conj_wxyz(q_wxyz[i]), q_wxyz[i + 1]))
    return quat_multiply_wxyz(q_wxyz[i], quat_exp_wxyz(rel * alpha[:, None]))


def attitude_error_ref_rad(est: Estimate, truth: Truth) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) error rotation vectors about the reference axes, Log(R_est R_true^T) with the truth slerped to
    the estimate's epochs (clipped to its span), and the in-span mask."""
    tt = truth.attitude_t_ns
    inside = (est.t_ns >= tt[0]) & (est.t_ns <= tt[-1])
    err = np.empty((len(est.t_ns), 3))
    for a in range(0, len(est.t_ns), BLOCK_ROWS):
        b = a + BLOCK_ROWS
        q_true = slerp_quat_wxyz(tt, truth.q_ref_body_wxyz, est.t_ns[a:b])
        q_est = quat_unit_wxyz(np.asarray(est.q_ref_body_wxyz[a:b], dtype=float))
        err[a:b] = quat_log_wxyz(quat_multiply_wxyz(q_est, quat_conj_wxyz(q_true)))
    return err, inside


def nees(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """e^T P^-1 e per row, ``BLOCK_ROWS`` rows at a time."""
    out = np.empty(len(err))
    for a in range(0, len(err), BLOCK_ROWS):
        e = err[a:a + BLOCK_ROWS]
        out[a:a + BLOCK_ROWS] = np.einsum("ni,ni->n", e, np.linalg.solve(cov[a:a + BLOCK_ROWS], e[..., None])[..., 0])
    return out


def effective_samples(x: np.ndarray) -> float:
    """How many independent values the mean of the correlated series ``x`` is worth: n / tau, tau its integrated
    autocorrelation time 1 + 2 sum_k rho(k), summed over the smallest window M with M >= 5 tau(M) (Sokal's
    automatic window; the autocorrelation from an FFT). A run's NEES values are correlated over the errors'
    correlation time (the bias's wander, the field's sweep), so their mean scatters far more than n independent
    chi-square values would say."""
    x = np.asarray(x, dtype=float)
    n = len(x)
    if n < 8:
        return float(n)
    x = x - x.mean()
    # zero-padded to a power of two >= 2n: a linear (not circular) autocorrelation, and a length numpy's pocketfft
    # does directly; at 2n itself (2 x 360,000 per-sample values of an hour) it fell back to Bluestein's
    # algorithm, ~110 MiB of work buffers (the run's peak RSS) and 0.25 s
    nfft = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, nfft)
    acf = np.fft.irfft(f * np.conj(f), nfft)[:n]
    if not acf[0] > 0:
        return float(n)
    acf = acf / acf[0]
    taus = 1.0 + 2.0 * np.cumsum(acf[1:])                  # tau(M), M = 1 .. n-1
    m = np.arange(1, n)
    ok = np.nonzero(m >= 5.0 * taus)[0]
    tau = float(taus[ok[0]]) if len(ok) else float(taus[-1])
    return float(n / max(tau, 1.0))


def chi2_band_of_mean(dof: int, n: float, prob: float = 0.95) -> tuple[float, float]:
    """Two-sided band of the mean of n independent chi-square(dof) values divided by n (n may be an
    effective, non-integer count: ``effective_samples``)."""
    # scipy.special's inverse of the chi-square survival function: the same numbers as scipy.stats.chi2.ppf
    # (which it calls), without scipy.stats' import (0.5 s of every fusion run)
    from scipy.special import chdtri
    lo = chdtri(dof * n, 1 - (1 - prob) / 2) / n
    hi = chdtri(dof * n, (1 - prob) / 2) / n
    return float(lo), float(hi)


def accuracy(est: Estimate, meas: Measurements) -> dict | None:
    """Accuracy against the log's truth, or None when the log has none."""
    truth = meas.truth
    if truth is None or truth.frame != est.frame:
        return None
    err, inside = attitude_error_ref_rad(est, truth)
    if not inside.any():
        return None          # truth and estimate do not overlap in time: nothing to score
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    settled = inside & (t_s >= SETTLE_FRACTION * t_s[-1])
    if not settled.any():
        settled = inside
    ang_deg = np.linalg.norm(err, axis=1) * RAD2DEG
    first = int(np.argmax(settled))                  # settled is one run of rows (in span, after the quarter)
    if settled[first:].all():                        # a view of the covariances, not a copy of them
        e_nees = nees(err[first:], est.cov_att_rad2[first:])
    else:
        e_nees = nees(err[settled], est.cov_att_rad2[settled])
    out = {
        "settle_after_s": float(SETTLE_FRACTION * t_s[-1]),
        "attitude_rms_deg": float(np.sqrt(np.mean(ang_deg[settled] ** 2))),
        "attitude_max_deg": float(ang_deg[settled].max()),
        "attitude_rms_all_deg": float(np.sqrt(np.mean(ang_deg[inside] ** 2))),
        "attitude_rms_per_axis_deg": [float(x) for x in np.sqrt(np.mean(err[settled] ** 2, axis=0)) * RAD2DEG],
        "nees_mean": float(np.mean(e_nees)),
        "nees_samples": int(settled.sum()),
    }
    # the band the mean of a consistent run would fall in, for this run's correlated values
    n_eff = effective_samples(e_nees)
    out["nees_effective_samples"] = n_eff
    out["nees_band95"] = list(chi2_band_of_mean(3, n_eff, 0.95))
    if truth.bias_t_ns is not None:
        sum2, n = np.zeros(3), 0
        for a in range(0, len(est.t_ns), BLOCK_ROWS):
            b = a + BLOCK_ROWS
            db = est.gyro_bias_body_rad_s[a:b] - truth_bias_at(truth, est.t_ns[a:b])
            sel = settled[a:b]
            sum2 += np.sum(db[sel] ** 2, axis=0)
            n += int(sel.sum())
        out["bias_error_final_deg_h"] = [float(x) for x in db[-1] * DEG_H_PER_RAD_S]
        sig = np.sqrt(np.diag(est.cov_bias_rad2_s2[-1]))
        out["bias_sigma_final_deg_h"] = [float(x) for x in sig * DEG_H_PER_RAD_S]
        out["bias_rms_deg_h"] = [float(x) for x in np.sqrt(sum2 / n) * DEG_H_PER_RAD_S]
    return out


def tilt_heading_deg(est: Estimate, ref_t_ns: np.ndarray, ref_q_wxyz: np.ndarray, frame: str):
    """Per estimate epoch inside the reference's span: the tilt difference (angle between the two
    body-frame vertical directions: z is the vertical of both 'ned' and 'enu'), the heading difference
    (ZYX yaw, wrapped to +-180 deg) and the whole-rotation (geodesic) difference, in degrees; and the
    in-span mask. The reference attitude is slerped to the estimate epochs."""
    R_ref, inside = truth_attitude_at(Truth(frame=frame, attitude_t_ns=ref_t_ns, q_ref_body_wxyz=ref_q_wxyz), est.t_ns)
    R_est = quat_wxyz_to_rotation(est.q_ref_body_wxyz)
    ue, ur = R_est.inv().apply([0.0, 0.0, 1.0]), R_ref.inv().apply([0.0, 0.0, 1.0])
    tilt = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", ue, ur), -1.0, 1.0)))
    dh = (R_est.as_euler("ZYX")[:, 0] - R_ref.as_euler("ZYX")[:, 0] + math.pi) % (2 * math.pi) - math.pi
    whole = (R_est * R_ref.inv()).magnitude()
    return tilt[inside], np.degrees(dh[inside]), np.degrees(whole[inside]), inside


def against_reference(est: Estimate, ref: Reference | None) -> dict | None:
    """Our estimate beside another estimator's output in the log (``Measurements.reference``, e.g. PX4's
    onboard EKF2). Differences, not errors: neither side is truth. Scored after the first quarter of
    the record (as ``accuracy``). None when there is no reference, its frame differs or nothing overlaps.

    Keys: ``name``, ``epochs``, ``settle_after_s``, ``attitude_diff_rms_deg`` (whole rotation), and in
    'ned'/'enu' ``tilt_diff_rms_deg`` / ``tilt_diff_max_deg`` / ``heading_diff_mean_deg`` /
    ``heading_diff_rms_deg``; with a reference bias ``bias_diff_final_deg_h`` (ours minus theirs at our
    last epoch inside their span) and ``bias_diff_rms_deg_h`` (per body axis)."""
    if ref is None or ref.frame != est.frame:
        return None
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    settled = t_s >= SETTLE_FRACTION * t_s[-1]
    out = {"name": ref.name, "settle_after_s": float(SETTLE_FRACTION * t_s[-1])}
    if ref.attitude_t_ns is not None:
        tilt, dh, whole, inside = tilt_heading_deg(est, ref.attitude_t_ns, ref.q_ref_body_wxyz, ref.frame)
        sel = settled[inside]
        if sel.any():
            out["epochs"] = int(sel.sum())
            out["attitude_diff_rms_deg"] = float(np.sqrt(np.mean(whole[sel] ** 2)))
            if ref.frame in ("ned", "enu"):
                out["tilt_diff_rms_deg"] = float(np.sqrt(np.mean(tilt[sel] ** 2)))
                out["tilt_diff_max_deg"] = float(tilt[sel].max())
                out["heading_diff_mean_deg"] = float(np.mean(dh[sel]))
                out["heading_diff_rms_deg"] = float(np.sqrt(np.mean(dh[sel] ** 2)))
    if ref.bias_t_ns is not None:
        tb = ref.bias_t_ns
        inside = (est.t_ns >= tb[0]) & (est.t_ns <= tb[-1]) & settled
        if inside.any():
            tq = (est.t_ns[inside] - tb[0]).astype(float)
            b_ref = np.stack([np.interp(tq, (tb - tb[0]).astype(float), ref.gyro_bias_body_rad_s[:, i])
                              for i in range(3)], axis=-1)
            db = (est.gyro_bias_body_rad_s[inside] - b_ref) * DEG_H_PER_RAD_S
            out["bias_diff_final_deg_h"] = [float(x) for x in db[-1]]
            out["bias_diff_rms_deg_h"] = [float(x) for x in np.sqrt(np.mean(db ** 2, axis=0))]
            out["bias_reference_final_deg_h"] = [float(x) for x in b_ref[-1] * DEG_H_PER_RAD_S]
    return out if len(out) > 2 else None


def observability(est: Estimate, meas: Measurements, config) -> dict:
    """The weakest axis of the final attitude covariance, the bias sigma against the ARW floor, and
    how far the field direction swept in the body and reference frames."""
    P = est.cov_att_rad2[-1]
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    sig_deg = np.sqrt(np.maximum(w, 0.0)) * RAD2DEG
    weak = V[:, -1] * np.sign(V[np.argmax(np.abs(V[:, -1])), -1])
    b = meas.b_body_T[np.all(np.isfinite(meas.b_body_T), axis=1)]
    body_sweep = cone_angle_deg(b) if len(b) else 0.0
    ref_sweep = est.diagnostics.get("ref_field_sweep_deg")
    T_s = max((est.t_ns[-1] - est.t_ns[0]) * 1e-9, 1e-9)
    floor = config.gyro_noise_density_rad_s_sqrt_hz / math.sqrt(T_s)
    bias_sig = np.sqrt(np.diag(est.cov_bias_rad2_s2[-1]))
    unobs = bool(sig_deg[-1] > UNOBSERVABLE_SIGMA_DEG)
    prior = est.diagnostics.get("alignment", {}).get("prior_cov_ref_rad2")
    prior_sig_deg = (math.degrees(math.sqrt(float(weak @ np.asarray(prior) @ weak))) if prior is not None else None)
    # the data barely improved on the initial prior along the weak axis: it is held by the prior alone
    prior_only = bool(prior_sig_deg is not None and sig_deg[-1] > 0.7 * prior_sig_deg)
    if unobs:
        note = (f"attitude about the axis {np.round(weak, 3).tolist()} ({est.frame}) is NOT observable from this "
                f"log (sigma {sig_deg[-1]:.1f} deg): the field direction swept only {body_sweep:.1f} deg in the "
                f"body frame" + (f" and {ref_sweep:.1f} deg in the reference frame" if ref_sweep is not None else "")
                + "; one field vector fixes two axes only")
    elif prior_only:
        note = (f"the axis {np.round(weak, 3).tolist()} ({est.frame}) is held only by the initial alignment prior "
                f"(sigma {sig_deg[-1]:.2f} deg against a prior of {prior_sig_deg:.2f} deg): the magnetometer does not "
                f"observe it; field swept {body_sweep:.1f} deg in the body frame"
                + (f", {ref_sweep:.1f} deg in the reference frame" if ref_sweep is not None else ""))
    else:
        note = (f"all three axes observable; the weakest is {np.round(weak, 3).tolist()} ({est.frame}) with sigma "
                f"{sig_deg[-1]:.3f} deg; field swept {body_sweep:.1f} deg in the body frame"
                + (f", {ref_sweep:.1f} deg in the reference frame" if ref_sweep is not None else ""))
    return {
        "weakest_axis_ref": [float(x) for x in weak],
        "attitude_sigma_principal_deg": [float(x) for x in sig_deg],
        "weak_axis_unobservable": unobs,
        "weak_axis_prior_only": prior_only,
        "weak_axis_prior_sigma_deg": prior_sig_deg,
        "body_field_sweep_deg": body_sweep,
        "ref_field_sweep_deg": ref_sweep,
        "bias_sigma_floor_deg_h": float(floor * DEG_H_PER_RAD_S),
        "bias_sigma_below_floor": bool(np.any(bias_sig < 0.999 * floor)),
        "note": note,
        **bias_consistency(est, config),
    }


BIAS_WINDOW_S = 60.0          # bias changes are judged over non-overlapping windows of this length
BIAS_DRIFT_SIGMA_WARN = 4.0   # conservative z (the two sigmas added as if independent): 0.5-1.1 on consistent runs


def bias_consistency(est: Estimate, config, window_s: float = BIAS_WINDOW_S) -> dict:
    """Does the estimated gyro bias move as the model lets it? Over each window of ``window_s`` (after the
    first quarter, the settling), the change of the estimate is compared with what the random walk
    (``gyro_bias_rw_rad_s2_sqrt_hz``) and the two estimates' own sigmas allow:
    z = delta_b / sqrt(q^2 dt + sigma_1^2 + sigma_2^2), per body axis. A consistent estimate keeps
    |z| within a few; far beyond (``BIAS_DRIFT_SIGMA_WARN``) an error the model lacks (a gyro scale factor
    or misalignment met in fast rotations, a temperature step) is being absorbed as bias, and the bias
    sigma is optimistic. Keys: ``bias_drift_max_sigma`` (None when too short), ``bias_drift_axis``,
    ``bias_drift_t_s``, ``bias_drift_warning`` (None or the sentence)."""
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    out = {"bias_drift_max_sigma": None, "bias_drift_axis": None, "bias_drift_t_s": None, "bias_drift_warning": None}
    start = SETTLE_FRACTION * t_s[-1] if len(t_s) else 0.0
    marks = np.arange(start, t_s[-1] + 1e-9, window_s) if len(t_s) and t_s[-1] - start >= window_s else np.zeros(0)
    if len(marks) < 2:
        return out
    idx = np.searchsorted(t_s, marks)
    idx = idx[idx < len(t_s)]
    if len(idx) < 2:
        return out
    b = est.gyro_bias_body_rad_s[idx]
    var = np.einsum("nii->ni", est.cov_bias_rad2_s2[idx])
    dt = np.diff(t_s[idx])
    db = np.diff(b, axis=0)
    sd = np.sqrt(config.gyro_bias_rw_rad_s2_sqrt_hz ** 2 * dt[:, None] + var[:-1] + var[1:])
    z = np.abs(db) / sd
    i, ax = np.unravel_index(int(np.argmax(z)), z.shape)
    zmax = float(z[i, ax])
    out.update(bias_drift_max_sigma=zmax, bias_drift_axis="xyz"[ax], bias_drift_t_s=float(t_s[idx[i]]))
    if zmax > BIAS_DRIFT_SIGMA_WARN:
        out["bias_drift_warning"] = (
            f"the gyro bias estimate moved {zmax:.0f} sigma more than its random walk allows (body {'xyz'[ax]}, "
            f"{db[i, ax] * DEG_H_PER_RAD_S:+.0f} deg/h over {dt[i]:.0f} s at {t_s[idx[i]]:.0f} s): an error the model "
            f"lacks (gyro scale factor or misalignment in fast rotation, a temperature step) is absorbed as bias; "
            f"treat the bias sigma as optimistic")
    return out


def summary(est: Estimate, meas: Measurements, config) -> dict:
    """The run summary (README documents every key)."""
    b = est.gyro_bias_body_rad_s[-1] * DEG_H_PER_RAD_S
    bs = np.sqrt(np.diag(est.cov_bias_rad2_s2[-1])) * DEG_H_PER_RAD_S
    att_sig = np.sqrt(np.diag(est.cov_att_rad2[-1])) * RAD2DEG
    out = {
        "estimator": est.estimator,
        "frame": est.frame,
        "source": meas.source,
        "epochs": int(len(est.t_ns)),
        "duration_s": float((est.t_ns[-1] - est.t_ns[0]) * 1e-9),
        "gyro_bias_final_deg_h": [float(x) for x in b],
        "gyro_bias_sigma_final_deg_h": [float(x) for x in bs],
        "attitude_sigma_final_deg": [float(x) for x in att_sig],
        "observability": observability(est, meas, config),
        "diagnostics": _jsonable(est.diagnostics),
    }
    cal = calibration_summary(est.diagnostics)
    if cal is not None:
        out["gyro_calibration"] = cal
    acc = accuracy(est, meas)
    if acc is not None:
        out["accuracy"] = acc
        if est.filtered is not None:
            fa = accuracy(est.filtered, meas)
            out["accuracy_filtered"] = fa
    ref = against_reference(est, meas.reference)
    if ref is not None:
        out["reference"] = ref
    return out


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def _band_text(acc: dict) -> str:
    """'; 95 % band 2.2-3.9 for ~27 independent values: inside' for the NEES row (empty without a band)."""
    band, n_eff = acc.get("nees_band95"), acc.get("nees_effective_samples")
    if not band or not n_eff:
        return ""
    where = "inside" if band[0] <= acc["nees_mean"] <= band[1] else "OUTSIDE: the covariance is " + (
        "too small" if acc["nees_mean"] > band[1] else "too large")
    return f"; 95 % band {band[0]:.2f}-{band[1]:.2f} for this run's ~{n_eff:.0f} independent values: {where}"


def summary_rows(s: dict) -> list[tuple[str, str]]:
    """The run summary as (label, text) rows: what `fusion run` prints and `fusion report` shows."""
    rows = [("estimator", f"{s['estimator']} (frame {s['frame']}, {s['epochs']} epochs over {s['duration_s']:.0f} s)"),
            ("gyro bias [deg/h]", _fmt3(s["gyro_bias_final_deg_h"], "{:+.2f}")),
            ("  1-sigma [deg/h]", _fmt3(s["gyro_bias_sigma_final_deg_h"], "{:.2f}")),
            ("attitude sigma [deg]", _fmt3(s["attitude_sigma_final_deg"], "{:.3f}") + " about the reference axes"),
            ("bias sigma floor", f"{s['observability']['bias_sigma_floor_deg_h']:.2f} deg/h (ARW / sqrt(T))"),
            ("observability", s["observability"]["note"])]
    for m in s.get("model") or []:
        from fusion.estimators.model_number import ModelNumber
        rows.append((f"  {m['name']}", ModelNumber(**m).text()))
    rows += calibration_rows(s)
    acc = s.get("accuracy")
    if acc:
        rows += [("attitude error (smoothed)", f"RMS {acc['attitude_rms_deg']:.3f} deg, max {acc['attitude_max_deg']:.3f} "
                                                f"deg after {acc['settle_after_s']:.0f} s (RMS over all {acc['attitude_rms_all_deg']:.3f})"),
                 ("NEES mean", f"{acc['nees_mean']:.2f} (3 if consistent{_band_text(acc)})")]
        if "bias_error_final_deg_h" in acc:
            rows.append(("bias error [deg/h]", _fmt3(acc["bias_error_final_deg_h"], "{:+.2f}")))
        ad = s.get("accuracy_per_sample")
        if ad:
            rows.append(("  at every gyro sample", f"RMS {ad['attitude_rms_deg']:.3f} deg, max {ad['attitude_max_deg']:.3f} deg, "
                                                    f"NEES {ad['nees_mean']:.2f} (/fusion/imu)"))
        fa = s.get("accuracy_filtered")
        if fa:
            rows.append(("attitude error (filtered)", f"RMS {fa['attitude_rms_deg']:.3f} deg, max {fa['attitude_max_deg']:.3f} deg, "
                                                       f"NEES {fa['nees_mean']:.2f}"))
    ag = s.get("mekf_agreement")
    if ag:
        rows.append(("iSAM2 vs MEKF", f"{100 * ag['fraction_within_3sigma']:.1f} % of {ag['n']} epochs within 3 combined sigma; "
                                      f"RMS {ag['rms_sigma']:.2f} sigma ({ag['rms_deg']:.3f} deg), max {ag['max_sigma']:.2f} sigma "
                                      f"({ag['max_deg']:.3f} deg) after {ag['after_s']:.0f} s"))
        if ag.get("note"):
            rows.append(("  note", ag["note"]))
    ref = s.get("reference")
    if ref:
        parts = []
        if "tilt_diff_rms_deg" in ref:
            parts.append(f"tilt RMS {ref['tilt_diff_rms_deg']:.3f} deg, heading mean {ref['heading_diff_mean_deg']:+.2f} "
                         f"RMS {ref['heading_diff_rms_deg']:.2f} deg")
        elif "attitude_diff_rms_deg" in ref:
            parts.append(f"attitude RMS {ref['attitude_diff_rms_deg']:.3f} deg")
        if "bias_diff_final_deg_h" in ref:
            parts.append("bias ours-theirs " + _fmt3(ref["bias_diff_final_deg_h"], "{:+.2f}") + " deg/h")
        rows.append((f"vs {ref['name']}", "; ".join(parts) + f" after {ref['settle_after_s']:.0f} s (not truth)"))
    lat = s["diagnostics"].get("latency")
    if lat:
        rows.append(("update latency", f"p50 {lat['p50_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms over {lat['updates']} updates"))
    rows.append(("wall time", f"{s['diagnostics'].get('wall_time_s', float('nan')):.2f} s"))
    for w in s["diagnostics"].get("warnings") or []:
        rows.append(("warning", str(w)))
    if s["observability"].get("bias_drift_warning"):
        rows.append(("warning", s["observability"]["bias_drift_warning"]))
    return rows
