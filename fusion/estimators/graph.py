"""The factor graph shared by the graph estimators (isam2, fixed-lag, batch).

Key scheme (factors/__init__.py): R(k) = symbol('r', k) is the Rot3 R_ref_body at keyframe k;
B(k) = symbol('b', k) is the gyro bias (3-vector, rad/s) over interval [k, k+1).

Graph, per keyframe interval k -> k+1 (keyframes every ``keyframe_dt_s`` on gyro sample times)::

    R(k) --AHRSFactor(B(k))--> R(k+1)          preintegrated gyro samples in [t_k, t_k+1)
    B(k) --Between(sigma_rw sqrt(dt))--> B(k+1)  bias random walk
    R(k+1) --MagFactor1 x n                      every magnetometer sample in (t_k, t_k+1], moved into
                                                 keyframe k+1's body frame by the gyro's partial rotation
    R(k+1) --AttitudeFactorRot3 (gravity)        ground logs with an accelerometer (frame ned/enu,
                                                 ``config.gravity``): the interval's specific force moved
                                                 into keyframe k+1's frame, when it passes the low-dynamics
                                                 gate (factors/gravity.py); used / gated counted
    R(0): prior from the alignment (TRIAD / Wahba / single vector with a wide weak axis)
    B(0): prior N(0, turn-on spread)

Magnetometer samples attach to the END keyframe of their interval, so after the update that adds
interval k the newest state R(k+1) already carries the latest measurements (a true filtered estimate).
Only built-in factors are used in the hot path (no Python callbacks at linearisation: GTSAM_NOTES).

Gyro rows with a NaN component (an axis not measured, e.g. the thesis firmware's serial output) are
dropped before anything else and counted (``counts['gyro_nan_dropped']``): the previous sample is held
across the gap (zero-order hold), so nothing NaN is integrated; with fewer than 2 finite rows left the
estimators raise EstimationError. In 'ned' / 'enu' ``config.declination_deg`` rotates the IGRF reference
field about the vertical so that its declination is that value (0: a magnetic-north frame).
``Problem.warnings`` (copied into ``diagnostics['warnings']``) says when the magnetometer's magnitude
disagrees with the reference field's (a normalised, uncalibrated or disturbed magnetometer).
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from factors import B, H, R
from factors import bias_random_walk, gravity, gyro, heading, magnetometer, priors, rest
from fusion import field, frames
from fusion.errors import EstimationError
from fusion.estimators import gates
from fusion.estimators.base import EstimatorConfig
from fusion.types import Estimate, Measurements


@dataclass
class Problem:
    """Measurements cut into keyframe intervals, with the reference field at every magnetometer epoch."""

    t0_ns: int
    kf_t_ns: np.ndarray            # (K+1,) keyframe times
    kf_gyro_idx: np.ndarray        # (K+1,) index of the first gyro sample of each interval (last: end)
    gyro_t_ns: np.ndarray
    omega: np.ndarray
    mag_t_ns: np.ndarray           # valid samples only
    b_body_T: np.ndarray
    b_ref_T: np.ndarray
    mag_kf: np.ndarray             # (M,) the keyframe each valid magnetometer sample attaches to
    mag_slices: np.ndarray         # (K+2,) mag_kf sorted: samples of keyframe j are [s[j], s[j+1])
    counts: dict
    accel: np.ndarray | None = None   # (N, 3) at gyro_t_ns, m/s^2, when the log has it
    gravity_m_s2: float = gravity.G0_M_S2   # |g| the gravity gate compares against (normal gravity at the site)
    warnings: list = dataclasses.field(default_factory=list)
    gap_intervals: frozenset = frozenset()   # intervals k -> k+1 that span a gyro gap (not integrated)
    gap_gyro_idx: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0, np.int64))
                                         # gyro samples i followed by a gap (i -> i+1 not integrated; the MEKF's too)
    mag_dip_deg: float | None = None     # dip measured against gravity (ground logs with an accelerometer)
    rest_intervals: frozenset = frozenset()  # intervals k -> k+1 at rest (factors/rest.py): zero-rotation factors

    @property
    def n_keyframes(self) -> int:
        return len(self.kf_t_ns)

    def t_s(self, k: int) -> float:
        return (int(self.kf_t_ns[k]) - self.t0_ns) * 1e-9


def build_problem(meas: Measurements, config: EstimatorConfig) -> Problem:
    """Keyframes on gyro sample times, magnetometer samples assigned to the end of their interval."""
    n_gyro = len(meas.gyro_t_ns)
    if n_gyro < 2:
        raise EstimationError(f"{meas.source or 'measurements'}: expected at least 2 gyro samples, got {n_gyro}")
    # gyro rows with a NaN component are dropped (the previous sample is held across them): never integrated
    gyro_ok = np.all(np.isfinite(meas.omega_body_rad_s), axis=1)
    n_gyro_nan = int((~gyro_ok).sum())
    omega_all, accel_all, gyro_t_all = meas.omega_body_rad_s, meas.accel_body_m_s2, meas.gyro_t_ns
    if n_gyro_nan:
        if int(gyro_ok.sum()) < 2:
            axes = [ax for i, ax in enumerate("xyz") if np.all(np.isnan(meas.omega_body_rad_s[:, i]))]
            raise EstimationError(
                f"{meas.source or 'measurements'}: expected finite gyro rates, got a NaN component in "
                f"{n_gyro_nan} of {n_gyro} rows" + (f" (axis {', '.join(axes)} never measured)" if axes else "")
                + "; a rate that is not measured cannot be integrated: fill it at import (e.g. "
                  "`fusion import serial --gyro-z-fill 0` for a platform that does not turn about z)")
        omega_all, gyro_t_all = omega_all[gyro_ok], gyro_t_all[gyro_ok]
        accel_all = accel_all[gyro_ok] if accel_all is not None else None
        n_gyro = len(gyro_t_all)
    # the gyro reports the rate of gyro_delay_s ago (its low-pass): move the stamps back
    gyro_t = gyro_t_all - np.int64(round(config.gyro_delay_s * 1e9))
    if np.any(np.diff(gyro_t) <= 0):
        raise EstimationError(f"{meas.source or 'measurements'}: gyro times must be strictly increasing")
    period_s = float(np.median(np.diff(gyro_t))) * 1e-9
    step = max(1, int(round(config.keyframe_dt_s / period_s)))
    kf_idx = keyframe_indices(gyro_t, omega_all, step, config.keyframe_max_angle_rad)
    # gyro gaps: keyframes on both sides; the interval across is never integrated (the attitude restarts
    # from a new alignment after it; the bias random walk spans it)
    gap_ns = gyro_gap_threshold_s(config, period_s) * 1e9
    gap_at = np.nonzero(np.diff(gyro_t) > gap_ns)[0]          # gap between samples i and i+1
    if len(gap_at):
        kf_idx = np.union1d(kf_idx, np.concatenate([gap_at, gap_at + 1]))
    kf_t = gyro_t[kf_idx]
    gap_intervals = frozenset(int(np.searchsorted(kf_idx, i)) for i in gap_at)
    counts = {"gyro_samples": int(n_gyro), "keyframes": int(len(kf_idx)), "gyro_nan_dropped": n_gyro_nan,
              "gyro_gaps": int(len(gap_at)), "gyro_gap_total_s": float(np.sum(np.diff(gyro_t)[gap_at]) * 1e-9)}
    warnings: list = []
    if len(gap_at):
        warnings.append(f"{meas.source or 'measurements'}: {len(gap_at)} gyro gap(s) longer than {gap_ns * 1e-9:.2f} s "
                        f"({counts['gyro_gap_total_s']:.1f} s in all): the attitude restarts after each (new alignment, "
                        f"wide prior), it is not integrated across")
    if n_gyro_nan:
        warnings.append(f"{meas.source or 'measurements'}: {n_gyro_nan} gyro rows with a NaN component dropped "
                        f"(the previous sample held across them)")

    finite = np.all(np.isfinite(meas.b_body_T), axis=1)
    counts["mag_nan_skipped"] = int((~finite).sum())
    inside = (meas.mag_t_ns >= kf_t[0]) & (meas.mag_t_ns <= kf_t[-1])
    counts["mag_outside_gyro_span"] = int((finite & ~inside).sum())
    # samples strictly inside a gyro gap cannot be carried to a keyframe by the gyro: dropped, counted
    in_gap = np.zeros(len(meas.mag_t_ns), bool)
    for i in gap_at:
        in_gap |= (meas.mag_t_ns > gyro_t[i]) & (meas.mag_t_ns < gyro_t[i + 1])
    counts["mag_in_gyro_gap"] = int((finite & inside & in_gap).sum())
    keep = finite & inside & ~in_gap
    mag_t = meas.mag_t_ns[keep]
    b_body = meas.b_body_T[keep]
    if len(mag_t) == 0:
        raise EstimationError(f"{meas.source or 'measurements'}: expected magnetometer samples inside the gyro "
                              f"time span, got none usable ({counts['mag_nan_skipped']} NaN)")
    if config.ref_field_T is not None:          # the local field on the ground (fusion.estimators.setup)
        b_ref = np.tile(np.asarray(config.ref_field_T, dtype=float), (len(mag_t), 1))
    else:
        b_ref = field.reference_field_T(meas, config.frame, mag_t)
    if config.declination_deg is not None:
        b_ref = with_declination(b_ref, config.frame, config.declination_deg)
    warnings += magnitude_warnings(meas.source or "measurements", b_body, b_ref)
    # magnetic disturbance gate (a nearby magnet, magnetorquers): the magnitude ratio to the reference
    # against the log's own median ratio, so that a global scale error (warned above) does not gate all
    # (fusion/estimators/gates.py; the live stream uses its causal twin there)
    gated = gates.whole_log_gate(b_body, b_ref, config.mag_gate_fraction, mag_t, config.mag_gate_margin_s,
                                 config.mag_max_rejection_s or None, config.mag_gate_smooth_s)
    counts["mag_gated"] = int(gated.sum())
    if gated.all():
        raise EstimationError(f"{meas.source or 'measurements'}: every magnetometer sample failed the magnitude "
                              f"gate ({config.mag_gate_fraction:.0%} from the median |B|/|B_ref|); disable it with "
                              f"mag_gate_fraction=0 (--mag-gate 0)")
    if gated.any():
        mag_t, b_body, b_ref = mag_t[~gated], b_body[~gated], b_ref[~gated]
        if gated.mean() > 0.05:
            warnings.append(f"{meas.source or 'measurements'}: {int(gated.sum())} of {len(gated)} magnetometer samples "
                            f"({gated.mean():.0%}) gated out: their |B| departs from the log's median ratio to the "
                            f"reference field by more than {config.mag_gate_fraction:.0%} (a magnetic disturbance)")
    g = local_gravity_m_s2(meas)
    dip = None
    if accel_all is not None and config.frame in ("ned", "enu"):
        dip = measured_dip_deg(gyro_t_all, omega_all, accel_all, mag_t, b_body, g, config)
        if dip is not None:
            counts["mag_dip_samples"] = dip[1]
            warnings += dip_warnings(meas.source or "measurements", dip[0], b_ref, config.frame)
    # sample at t in (t_k, t_k+1] attaches to keyframe k+1; a sample exactly at t_0 attaches to 0
    mag_kf = np.searchsorted(kf_t, mag_t, side="left")
    counts["mag_used"] = int(len(mag_t))
    slices = np.searchsorted(mag_kf, np.arange(len(kf_t) + 1), side="left")
    if config.mag_model == "yaw" and meas.accel_body_m_s2 is None:
        raise EstimationError(f"{meas.source or 'measurements'}: mag_model 'yaw' takes the tilt from the "
                              f"accelerometer (gravity factors), got a log without linear_acceleration")
    if config.mag_model == "heading" and meas.accel_body_m_s2 is None:
        raise EstimationError(f"{meas.source or 'measurements'}: mag_model 'heading' needs the accelerometer's "
                              f"tilt (linear_acceleration), got a log without it")
    if config.gravity and accel_all is not None and config.frame in ("ned", "enu"):
        counts.update(gravity_used=0, gravity_rest=0, gravity_gated=0, gravity_no_accel=0)
    prob = Problem(int(kf_t[0]), kf_t, kf_idx, gyro_t, omega_all, mag_t, b_body, b_ref,
                   mag_kf, slices, counts, accel_all, g, warnings, None if dip is None else dip[0])
    prob.gap_intervals = gap_intervals
    prob.gap_gyro_idx = gap_at.astype(np.int64)
    if config.rest_detection and accel_all is not None and config.frame in ("ned", "enu"):
        prob.rest_intervals = rest_intervals(prob, config, gap_intervals)
        counts["rest_intervals"] = len(prob.rest_intervals)
    return prob


def rest_intervals(prob: Problem, config: EstimatorConfig, skip=frozenset()) -> frozenset:
    """Keyframe intervals k -> k+1 that pass factors/rest.py's still test (gyro, accelerometer, field)."""
    cand = []
    dt_sample = float(np.median(np.diff(prob.gyro_t_ns))) * 1e-9
    for k in range(len(prob.kf_t_ns) - 1):
        if k in skip:
            continue
        i0, i1 = prob.kf_gyro_idx[k], prob.kf_gyro_idx[k + 1]
        m0, m1 = prob.mag_slices[k + 1], prob.mag_slices[k + 2]
        dirs = rest.still_interval(prob.omega[i0:i1], prob.accel[i0:i1], prob.b_body_T[m0:m1],
                                   config.gyro_noise_density_rad_s_sqrt_hz, dt_sample, prob.gravity_m_s2,
                                   config.gravity_gate_m_s2)
        if dirs is not None:
            cand.append((k, dirs))
    return frozenset(rest.still_runs(cand))


def keyframe_indices(gyro_t_ns: np.ndarray, omega: np.ndarray, step: int, max_angle_rad: float) -> np.ndarray:
    """Keyframes on gyro samples: every ``step`` samples (the time cap), and sooner where the gyro has turned
    by ``max_angle_rad`` since the last keyframe (0: time only), so a fast rotation does not ride on one
    long preintegration (its magnetometer samples moved through tens of degrees with the bias guess) and
    a still sensor is not keyframed more than the time cap asks. The last sample is always a keyframe."""
    n = len(gyro_t_ns)
    if max_angle_rad <= 0 or n < 2:
        idx = np.arange(0, n, step)
    else:
        dt = np.diff(gyro_t_ns) * 1e-9
        turned = np.concatenate([[0.0], np.cumsum(np.linalg.norm(omega[:-1], axis=1) * dt)])
        out = [0]
        i = 0
        while i < n - 1:
            j = int(np.searchsorted(turned, turned[i] + max_angle_rad, side="left"))
            i = max(i + 1, min(i + step, j))
            if i < n:
                out.append(i)
        idx = np.asarray(out, dtype=np.int64)
    if idx[-1] != n - 1:
        idx = np.append(idx, n - 1)
    return idx


def gyro_gap_threshold_s(config: EstimatorConfig, period_s: float) -> float:
    """The one definition of a gyro gap (graph estimators and MEKF): two consecutive gyro stamps further
    apart than ``config.gap_s`` and than 10 median periods. Nothing is integrated across a gap; the
    attitude restarts from a new alignment after it."""
    return max(config.gap_s, 10.0 * period_s)


def with_declination(b_ref_T: np.ndarray, frame: str, declination_deg: float) -> np.ndarray:
    """The reference field rotated about the vertical so that its declination is ``declination_deg``
    (east of the frame's north), sample by sample: horizontal magnitude and vertical component kept."""
    if frame not in ("ned", "enu"):
        raise EstimationError(f"declination: expected frame 'ned' or 'enu', got {frame!r}")
    b = np.array(b_ref_T, dtype=float)
    i_n, i_e = (0, 1) if frame == "ned" else (1, 0)
    h = np.hypot(b[:, i_n], b[:, i_e])
    d = math.radians(declination_deg)
    b[:, i_n] = h * math.cos(d)
    b[:, i_e] = h * math.sin(d)
    return b


def _dip_of(b_ref_T: np.ndarray, frame: str) -> np.ndarray:
    down = b_ref_T[:, 2] if frame == "ned" else -b_ref_T[:, 2]
    return np.degrees(np.arctan2(down, np.hypot(b_ref_T[:, 0], b_ref_T[:, 1])))


DIP_MIN_SAMPLES = 20


def measured_dip_deg(gyro_t_ns, omega, accel, mag_t_ns, b_body_T, g_m_s2: float, config: EstimatorConfig):
    """The field's dip below the horizontal, attitude-independent: 90 deg less the median angle between
    the specific force (up, at low dynamics: the gravity gate, sample by sample) and the magnetometer
    sample nearest in time. Returns (dip_deg, samples used, sigma_deg of the median: 1.2533 x the robust
    spread / sqrt(n)), or None with fewer than DIP_MIN_SAMPLES."""
    j = np.clip(np.searchsorted(gyro_t_ns, mag_t_ns), 0, len(gyro_t_ns) - 1)
    f = accel[j]
    fn = np.linalg.norm(f, axis=1)
    ok = (np.isfinite(fn) & (np.abs(fn - g_m_s2) < config.gravity_gate_m_s2)
          & (np.linalg.norm(omega[j], axis=1) < config.gravity_max_rate_rad_s))
    if int(ok.sum()) < DIP_MIN_SAMPLES:
        return None
    c = np.einsum("ni,ni->n", f[ok], b_body_T[ok]) / (fn[ok] * np.linalg.norm(b_body_T[ok], axis=1))
    ang = np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
    med = float(np.median(ang))
    sigma = 1.2533 * 1.4826 * float(np.median(np.abs(ang - med))) / math.sqrt(int(ok.sum()))
    return med - 90.0, int(ok.sum()), sigma


DIP_TOLERANCE_DEG = 10.0


def dip_warnings(source: str, dip_deg: float, b_ref_T: np.ndarray, frame: str) -> list[str]:
    """A magnetometer whose dip relative to gravity is far from the reference field's has axes that are
    not the body axes (a mount rotation) or is badly disturbed: its heading cannot be trusted."""
    ref = float(np.median(_dip_of(b_ref_T, frame)))
    if abs(dip_deg - ref) <= DIP_TOLERANCE_DEG:
        return []
    return [f"{source}: the magnetometer's dip measured against gravity is {dip_deg:.1f} deg, the reference "
            f"field's {ref:.1f} deg: magnetometer axes not aligned with the body (accelerometer / gyro) axes, or a "
            f"strong local disturbance; its heading (and with mag_model 'field' the tilt) cannot be trusted"]


MAG_MAGNITUDE_TOLERANCE = 0.2     # |B_meas| / |B_ref| outside 1 +- this: warn (uncalibrated, disturbed, normalised)


def magnitude_warnings(source: str, b_body_T: np.ndarray, b_ref_T: np.ndarray) -> list[str]:
    """Warnings when the measured field magnitude disagrees with the reference (IGRF) magnitude."""
    m = np.linalg.norm(b_body_T, axis=1)
    r = float(np.median(np.linalg.norm(b_ref_T, axis=1)))
    med = float(np.median(m))
    out = []
    if len(m) > 10 and med > 0 and float(np.std(m)) / med < 1e-6:
        out.append(f"{source}: the magnetometer magnitude is constant ({med * 1e6:.6g} uT in every sample): a "
                   f"normalised direction, not a field; the reference field |B| is {r * 1e6:.1f} uT, so only the "
                   f"direction is meaningful (field residuals and covariances are not)")
    elif r > 0 and abs(med / r - 1.0) > MAG_MAGNITUDE_TOLERANCE:
        out.append(f"{source}: magnetometer median |B| = {med * 1e6:.1f} uT disagrees with the reference field "
                   f"|B| = {r * 1e6:.1f} uT by {100 * (med / r - 1):+.0f} %: uncalibrated, disturbed or in another "
                   f"unit (`fusion calibrate-mag` fits hard / soft iron)")
    return out


def local_gravity_m_s2(meas: Measurements) -> float:
    """WGS-84 normal gravity at the site (or the GNSS track's median position); standard gravity without one."""
    from fusion.simulate.dynamics import normal_gravity_m_s2
    if meas.gnss is not None and len(meas.gnss.t_ns):
        return normal_gravity_m_s2(float(np.median(meas.gnss.lat_deg)), float(np.median(meas.gnss.alt_m)))
    if meas.site is not None:
        return normal_gravity_m_s2(meas.site.lat_deg, meas.site.alt_m)
    return gravity.G0_M_S2


def _skew_rows(v: np.ndarray) -> np.ndarray:
    """(n, 3, 3) cross-product matrices of the rows of v (``frames.skew`` of each)."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


INNOVATION_CHI2_3DOF = 21.1     # chi-square(3) upper 1e-4 tail: a Gaussian sample is rejected 1 in 10,000
INNOVATION_REOPEN_S = 30.0      # after this long rejecting everything, trust the magnetometer again


class GraphBuilder:
    """Turns one keyframe interval into GTSAM factors (built-in factors only)."""

    def __init__(self, prob: Problem, config: EstimatorConfig):
        self.prob = prob
        self.config = config
        self.params = gyro.rotation_params(config.gyro_noise_density_rad_s_sqrt_hz)
        gyro.warm_up()               # the compiled kernels loaded now, not in the first update
        self.use_gravity = "gravity_used" in prob.counts
        self.up_ref = gravity.up_ref(config.frame) if self.use_gravity else None
        self.meas = None
        self.resets: dict = {}       # gap interval k -> the Alignment that restarts R(k+1)
        self.predicted = None        # (R_ref_body(k), P_ref(k)) of the newest estimate, set by incremental solvers
        self._pred = None            # the gate's prediction of R(k+1) for the interval being built
        self._rejecting_since = None
        self.mag_keep = None         # a dict: keyframe j -> the gate's decisions, recorded for rebuild_interval
        self.dip_keep: dict = {}     # the dip gate's, recorded alike (while mag_keep is a dict)
        self._dip_rejecting_since = None

    def _interval_gyro(self, k: int):
        p = self.prob
        i0, i1 = p.kf_gyro_idx[k], p.kf_gyro_idx[k + 1]
        t = p.gyro_t_ns[i0:i1]
        dt_s = np.diff(np.append(t, p.gyro_t_ns[i1])) * 1e-9
        return t, p.omega[i0:i1], dt_s

    def reset_rotation(self, k: int):
        """After a gyro gap (interval k -> k+1): the new alignment's R(k+1) as a Rot3, else None."""
        al = self.resets.get(k)
        return None if al is None else gtsam.Rot3(al.R_ref_body0)

    def _gap_interval(self, k: int, bias_hat: np.ndarray):
        """Interval k -> k+1 spans a gyro gap: no rotation factor at all (nothing measured the motion);
        R(k+1) gets a fresh alignment's prior; the bias random walk spans the gap."""
        p, cfg = self.prob, self.config
        self._pred = None                       # nothing predicts across a gap: no innovation gate
        graph = gtsam.NonlinearFactorGraph()
        gap_s = (int(p.kf_t_ns[k + 1]) - int(p.kf_t_ns[k])) * 1e-9
        graph.add(bias_random_walk.bias_between_factor(B(k), B(k + 1), cfg.gyro_bias_rw_rad_s2_sqrt_hz, gap_s))
        al = align(p, self.meas, cfg, start_kf=k + 1)
        self.resets[k] = al
        graph.add(priors.attitude_prior_factor(R(k + 1), al.R_ref_body0, al.cov_ref_rad2))
        self.add_mag_factors(graph, k + 1, bias_hat)     # only samples exactly at t_k+1 remain
        return graph, gtsam.Rot3()

    def interval(self, k: int, bias_hat: np.ndarray):
        """Factors of interval k -> k+1 and the predicted rotation DeltaR(t_k -> t_k+1)."""
        p, cfg = self.prob, self.config
        if k in p.gap_intervals:
            return self._gap_interval(k, bias_hat)
        t, w, dt_s = self._interval_gyro(k)
        pim = gyro.preintegrate(self.params, w, dt_s, bias_hat)
        if self.predicted is not None:          # the innovation gate's prediction of R(k+1)
            Rk, P = self.predicted
            self._pred = (Rk @ pim.deltaRij().matrix(), P)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gyro.gyro_factor(R(k), R(k + 1), B(k), pim))
        graph.add(bias_random_walk.bias_between_factor(B(k), B(k + 1), cfg.gyro_bias_rw_rad_s2_sqrt_hz,
                                                       float(dt_s.sum())))
        if k in p.rest_intervals:               # still: R(k+1) = R(k), the gyro's mean is its bias
            graph.add(rest.rest_factor(R(k), R(k + 1), float(dt_s.sum())))
        self.add_mag_factors(graph, k + 1, bias_hat, interval=(t, w))
        if self.use_gravity:
            self.add_gravity_factor(graph, k + 1, bias_hat, t, w)
        return graph, pim.deltaRij()

    def rebuild_interval(self, k: int, bias_hat: np.ndarray):
        """Interval k built again about another bias point (a smoother's final pass), with the same
        magnetometer samples: the innovation gate's recorded decisions (``mag_keep``), nothing re-gated."""
        self.predicted = self._pred = None
        return self.interval(k, bias_hat)

    def add_gravity_factor(self, graph, j: int, bias_hat, t, w) -> None:
        """The interval's mean specific force, in keyframe j's body frame, as a gravity factor on R(j)
        when it passes the low-dynamics gate (factors/gravity.py)."""
        p, cfg = self.prob, self.config
        i0, i1 = p.kf_gyro_idx[j - 1], p.kf_gyro_idx[j]
        f, rate, n, spread = gravity.window_specific_force(w, p.accel[i0:i1], t, int(p.kf_t_ns[j]), bias_hat)
        if n == 0:
            p.counts["gravity_no_accel"] += 1
        elif gravity.passes_gate(f, rate, p.gravity_m_s2, cfg.gravity_gate_m_s2, cfg.gravity_max_rate_rad_s):
            rest = gravity.is_rest(spread, rate, gravity.REST_SPREAD_M_S2, gravity.REST_RATE_RAD_S)
            sigma = cfg.gravity_rest_sigma_rad if rest else cfg.gravity_sigma_rad
            graph.add(gravity.gravity_factor(R(j), f, self.up_ref, sigma))
            p.counts["gravity_used"] += 1
            p.counts["gravity_rest"] += int(rest)
        else:
            p.counts["gravity_gated"] += 1

    def _innovation_gate(self, j: int, moved: np.ndarray, b_ref: np.ndarray, sig: np.ndarray) -> np.ndarray:
        """Chi-square gate of each sample against the incremental solver's prediction of R(j) (the
        magnetic-disturbance gate a filter has; a sample far outside its predicted covariance is not used).
        After ``INNOVATION_REOPEN_S`` of continuous rejections the gate reopens (no lock-out)."""
        if self._pred is None:                                  # rebuild_interval: the recorded decisions
            return self.mag_keep[j]
        R_pred, P_ref = self._pred
        pred = b_ref @ R_pred                                   # R^T b_ref, row form
        r_ref = (moved - pred) @ R_pred.T                       # residual about the reference axes
        Bx = _skew_rows(b_ref)                                  # (n, 3, 3), all samples at once
        S = np.einsum("nij,jk,nlk->nil", Bx, P_ref, Bx)
        S[:, (0, 1, 2), (0, 1, 2)] += (sig ** 2)[:, None]
        d2 = np.einsum("ni,ni->n", r_ref, np.linalg.solve(S, r_ref[:, :, None])[:, :, 0])
        keep = d2 <= INNOVATION_CHI2_3DOF
        t_j = int(self.prob.kf_t_ns[j])
        if keep.any():
            self._rejecting_since = None
        else:
            if self._rejecting_since is None:
                self._rejecting_since = t_j
            if (t_j - self._rejecting_since) * 1e-9 > INNOVATION_REOPEN_S:
                keep[:] = True
                self.prob.counts["mag_gate_reopened"] = self.prob.counts.get("mag_gate_reopened", 0) + 1
                self._rejecting_since = None
        self.prob.counts["mag_innovation_gated"] = self.prob.counts.get("mag_innovation_gated", 0) + int((~keep).sum())
        if self.mag_keep is not None:
            self.mag_keep[j] = keep
        return keep

    def _vertical_body(self, j: int, bias_hat, t, w):
        """The up direction in keyframe j's body frame, independent of the magnetometer: the incremental
        solver's prediction of R(j) (its tilt is held by the gravity factors), else the interval's mean
        specific force when it passes the low-dynamics gate (factors/gravity.py); None without either."""
        if self._pred is not None:
            return self._pred[0].T @ gravity.up_ref(self.config.frame)
        p, cfg = self.prob, self.config
        if p.accel is None or cfg.frame not in ("ned", "enu"):
            return None
        i0, i1 = p.kf_gyro_idx[j - 1], p.kf_gyro_idx[j]
        f, rate, n, _ = gravity.window_specific_force(w, p.accel[i0:i1], t, int(p.kf_t_ns[j]), bias_hat)
        if n and gravity.passes_gate(f, rate, p.gravity_m_s2, cfg.gravity_gate_m_s2, cfg.gravity_max_rate_rad_s):
            return f / np.linalg.norm(f)
        return None

    def _dip_gate(self, j: int, moved: np.ndarray, b_ref: np.ndarray, bias_hat, t, w) -> np.ndarray:
        """VQF's dip test (Laidig & Seel 2023), sample by sample: a sample whose dip below the horizontal
        (against ``_vertical_body``) departs from the reference field's by more than ``mag_dip_gate_deg``
        is disturbed and not used. The dip needs only the vertical, so the test does not depend on the
        heading the magnetometer is there to give. After ``mag_max_rejection_s`` of continuous rejection
        the field has changed for good (a new place): the samples are used again (no lock-out)."""
        cfg, p = self.config, self.prob
        keep = np.ones(len(moved), bool)
        up_body = self._vertical_body(j, bias_hat, t, w)
        if up_body is None:
            return keep
        up_ref = gravity.up_ref(cfg.frame)
        keep = np.abs(gates.dip_deg(moved, up_body) - gates.dip_deg(b_ref, up_ref)) <= cfg.mag_dip_gate_deg
        t_j = int(p.kf_t_ns[j])
        if keep.any():
            self._dip_rejecting_since = None
        else:
            if self._dip_rejecting_since is None:
                self._dip_rejecting_since = t_j
            if cfg.mag_max_rejection_s > 0 and (t_j - self._dip_rejecting_since) * 1e-9 > cfg.mag_max_rejection_s:
                keep[:] = True
                p.counts["mag_dip_gate_reopened"] = p.counts.get("mag_dip_gate_reopened", 0) + 1
                self._dip_rejecting_since = None
        p.counts["mag_dip_gated"] = p.counts.get("mag_dip_gated", 0) + int((~keep).sum())
        return keep

    def add_mag_factors(self, graph, j: int, bias_hat, interval=None):
        """Magnetometer samples of keyframe j (those in (t_j-1, t_j]) as factors on R(j)."""
        p, cfg = self.prob, self.config
        s0, s1 = p.mag_slices[j], p.mag_slices[j + 1]
        if s1 <= s0:
            return
        if j == 0:   # only samples exactly at t_0
            moved = p.b_body_T[s0:s1]
            to_end = np.repeat(np.eye(3)[None], s1 - s0, axis=0)
            dts = np.zeros(s1 - s0)
        else:
            if interval is None:
                t, w, _ = self._interval_gyro(j - 1)
            else:
                t, w = interval
            t_end = int(p.kf_t_ns[j])
            q = np.append(p.mag_t_ns[s0:s1], t_end)
            dR = gyro.partial_rotations(w, t, t_end, q, bias_hat)
            # R(t) = R_j DeltaR(t->t_j)^T with DeltaR(t->t_j) = DeltaR(t_k->t)^T DeltaR(t_k->t_j)
            to_end = np.einsum("ji,njk->nik", dR[-1], dR[:-1])        # dR_full^T dR_partial
            moved = np.einsum("nij,nj->ni", to_end, p.b_body_T[s0:s1])
            dts = (t_end - p.mag_t_ns[s0:s1]) * 1e-9
        b_ref = p.b_ref_T[s0:s1]
        sig = magnetometer.effective_sigma_T(cfg.mag_sigma_T, b_ref, cfg.gyro_noise_density_rad_s_sqrt_hz, dts)
        if cfg.mag_dip_gate_deg > 0 and j > 0:
            if self._pred is None and self.mag_keep is not None and j in self.dip_keep:
                keep = self.dip_keep[j]                  # rebuild_interval: the recorded decisions
            else:
                keep = self._dip_gate(j, moved, b_ref, bias_hat, t, w)
                if self.mag_keep is not None:
                    self.dip_keep[j] = keep
            if not keep.any():
                return
            moved, sig, to_end, b_ref = moved[keep], sig[keep], to_end[keep], b_ref[keep]
        gated_before = self.mag_keep is not None and j in self.mag_keep
        if (self._pred is not None or gated_before) and cfg.mag_model == "field" and not cfg.hard_iron:
            keep = self._innovation_gate(j, moved, b_ref, sig)
            if not keep.any():
                return
            moved, sig, to_end, b_ref = moved[keep], sig[keep], to_end[keep], b_ref[keep]
        if cfg.mag_model == "heading":
            self._add_heading_factor(graph, j, moved, sig, b_ref)
            return
        if cfg.mag_model == "yaw":
            self._add_yaw_factor(graph, j, moved, sig, b_ref)
            return
        if cfg.hard_iron:
            for i, (m, bref, s) in enumerate(zip(moved, b_ref, sig)):
                graph.add(magnetometer.hard_iron_field_factor(R(j), H(0), m, bref, to_end[i], float(s)))
        else:
            for f in magnetometer.field_factors(R(j), moved, b_ref, sig, cfg.mag_huber_k):
                graph.add(f)

    def _add_yaw_factor(self, graph, j: int, moved: np.ndarray, sig_T: np.ndarray, b_ref_T: np.ndarray) -> None:
        """``mag_model='yaw'``: one heading factor per keyframe from the mean of its samples (already in
        keyframe j's body frame), projected with the ESTIMATED attitude (factors/gravity.py); the tilt
        is left to the gravity factors."""
        b_ref = b_ref_T.mean(axis=0)
        b_h = math.hypot(b_ref[0], b_ref[1])
        sigma_rad = float(np.sqrt(np.mean(sig_T**2) / len(moved))) / b_h
        graph.add(gravity.mag_heading_factor(R(j), moved.mean(axis=0), b_ref, self.config.frame, sigma_rad))

    def _add_heading_factor(self, graph, j: int, moved: np.ndarray, sig_T: np.ndarray, b_ref_T: np.ndarray) -> None:
        """One thesis compass heading per keyframe: the mean of its samples (already in keyframe j's
        body frame), tilt from the accelerometer around t_j, declination from the IGRF reference."""
        p = self.prob
        i = p.kf_gyro_idx[j]
        f = np.nanmean(p.accel[max(i - 10, 0):i + 1], axis=0)      # specific force, body, m/s^2
        if not np.all(np.isfinite(f)):
            return
        roll = math.atan2(-f[1], -f[2])
        pitch = math.atan2(f[0], math.hypot(f[1], f[2]))
        b_ned = b_ref_T.mean(axis=0)
        decl = math.atan2(b_ned[1], b_ned[0])
        b_h = math.hypot(b_ned[0], b_ned[1])
        # per-sample direction noise across the horizontal field, averaged over the n samples
        sigma_rad = float(np.sqrt(np.mean(sig_T**2) / len(moved))) / b_h
        graph.add(heading.heading_factor(R(j), moved.mean(axis=0), roll, pitch, decl, sigma_rad))


# ----------------------------------------------------------------------------- alignment

@dataclass(frozen=True)
class Alignment:
    R_ref_body0: np.ndarray
    cov_ref_rad2: np.ndarray
    method: str
    window_s: float
    sweep_ref_deg: float
    weak_axis_ref: np.ndarray | None
    # a restart after a gyro gap in a stream (fusion.live) keeps what was known of the bias: B(0)'s prior
    # mean and covariance (None: zero and the turn-on spread, config.gyro_bias_prior_sigma_rad_s)
    bias0_rad_s: np.ndarray | None = None
    bias0_cov_rad2_s2: np.ndarray | None = None


ALIGN_ACCEL_WINDOW_S = 1.0      # the accelerometer's averaging window for the initial tilt


def align_accel_end(gyro_t_ns: np.ndarray, i0: int, complete: bool):
    """The end (exclusive) of the alignment's specific-force window from gyro sample i0: ALIGN_ACCEL_WINDOW_S
    and at least 50 samples. ``complete``: the log is whole (the window is cut at its end); otherwise (a
    stream's buffer) None until the buffer reaches the window's end, so that a stream aligns as the log does."""
    n = len(gyro_t_ns)
    i1 = max(int(np.searchsorted(gyro_t_ns, int(gyro_t_ns[i0]) + int(ALIGN_ACCEL_WINDOW_S * 1e9))), i0 + 50)
    if i1 <= n - 1:
        return i1
    return n - 1 if complete else None


def align_specific_force(gyro_t_ns, omega, accel, i0: int, i1: int) -> np.ndarray:
    """The mean specific force over gyro samples [i0, i1) (a stride of a walk: its accelerations average
    out), each sample carried into sample i0's body frame by the gyro (bias unknown: zero)."""
    dR = gyro.partial_rotations(omega[i0:i1], gyro_t_ns[i0:i1], int(gyro_t_ns[i1]), gyro_t_ns[i0:i1], np.zeros(3))
    with np.errstate(all="ignore"):
        return np.nanmean(np.einsum("nij,nj->ni", dR, accel[i0:i1]), axis=0)


def align(prob: Problem, meas: Measurements | None, config: EstimatorConfig, start_kf: int = 0) -> Alignment:
    """Initial attitude without truth (at keyframe ``start_kf``: 0, or the first after a gyro gap).

    - gravity present (ground log, accelerometer at rest): TRIAD with gravity as the primary vector;
    - otherwise Wahba's problem over a window that grows until the REFERENCE field direction has swept
      ``align_min_sweep_deg`` (or ``align_window_s``), body vectors carried to keyframe 0 by the gyro;
    - if the reference direction barely moves (a fixed site without gravity): the smallest rotation
      aligning the field, with a wide prior about the field axis, which is reported as weak.
    """
    cfg = config
    i0 = int(prob.kf_gyro_idx[start_kf])
    t_start = int(prob.kf_t_ns[start_kf])
    m0 = int(np.searchsorted(prob.mag_t_ns, t_start, side="left"))
    if m0 >= len(prob.mag_t_ns):
        m0 = len(prob.mag_t_ns) - 1          # no magnetometer after a late gap: the last sample
    n0 = min(len(prob.mag_t_ns) - m0, 10)
    if prob.accel is not None and cfg.frame in ("ned", "enu"):
        i1 = align_accel_end(prob.gyro_t_ns, i0, complete=True)
        acc = align_specific_force(prob.gyro_t_ns, prob.omega, prob.accel, i0, i1)
        g = np.linalg.norm(acc)
        if np.isfinite(g) and abs(g - 9.8) < 0.5:
            up_ref = frames.R_ned_ref(cfg.frame).T @ np.array([0.0, 0.0, -1.0])
            Rb = priors.triad(up_ref, acc, prob.b_ref_T[m0:m0 + n0].mean(axis=0),
                              prob.b_body_T[m0:m0 + n0].mean(axis=0))
            s = math.radians(2.0)   # an accelerometer tilt is good to ~1 deg at rest; heading from the compass
            return Alignment(Rb, np.eye(3) * s**2 * 4, "triad-gravity-mag", 0.0, 0.0, None)
    # the window must not reach across the next gyro gap
    later_gaps = [k for k in getattr(prob, "gap_intervals", ()) if k >= start_kf]
    t_stop = int(prob.kf_t_ns[min(later_gaps)]) if later_gaps else int(prob.kf_t_ns[-1])
    t_end = min(prob.mag_t_ns[m0] + int(cfg.align_window_s * 1e9), t_stop)
    sel = np.nonzero((prob.mag_t_ns >= prob.mag_t_ns[m0]) & (prob.mag_t_ns <= t_end))[0]
    if len(sel) == 0:
        sel = np.array([m0])
    # stop early when the reference direction has swept enough
    ref_u = prob.b_ref_T / np.linalg.norm(prob.b_ref_T, axis=1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(ref_u[sel] @ ref_u[sel[0]], -1, 1)))
    enough = np.nonzero(ang >= cfg.align_min_sweep_deg)[0]
    if len(enough):
        sel = sel[: enough[0] + 1]
    sweep = frames.cone_angle_deg(prob.b_ref_T[sel])
    # carry body vectors to keyframe start_kf with the gyro (bias unknown: zero)
    i_end = np.searchsorted(prob.gyro_t_ns, prob.mag_t_ns[sel[-1]], side="right")
    i_end = min(max(i_end, i0 + 2), len(prob.gyro_t_ns) - 1)
    dR = gyro.partial_rotations(prob.omega[i0:i_end], prob.gyro_t_ns[i0:i_end], int(prob.gyro_t_ns[i_end]),
                                np.maximum(prob.mag_t_ns[sel], prob.gyro_t_ns[i0]), np.zeros(3))
    b0 = np.einsum("nij,nj->ni", dR, prob.b_body_T[sel])
    window_s = (prob.mag_t_ns[sel[-1]] - prob.mag_t_ns[sel[0]]) * 1e-9
    if sweep < 3.0:
        Rb = priors.align_single_vector(prob.b_ref_T[sel].mean(axis=0), b0.mean(axis=0))
        axis = prob.b_ref_T[sel].mean(axis=0)
        axis = axis / np.linalg.norm(axis)
        cov = priors.weak_axis_covariance(axis, cfg.weak_axis_prior_sigma_rad, cfg.attitude_prior_sigma_rad)
        return Alignment(Rb, cov, "single-vector", window_s, sweep, axis)
    Rw, _ = priors.wahba_svd(prob.b_ref_T[sel], b0)
    return Alignment(Rw, np.eye(3) * cfg.attitude_prior_sigma_rad**2, "wahba-gyro-window", window_s, sweep, None)


def prior_graph(prob: Problem, builder: GraphBuilder, al: Alignment) -> gtsam.NonlinearFactorGraph:
    g = gtsam.NonlinearFactorGraph()
    g.add(priors.attitude_prior_factor(R(0), al.R_ref_body0, al.cov_ref_rad2))
    if al.bias0_rad_s is not None:
        g.add(gtsam.PriorFactorVector(B(0), np.asarray(al.bias0_rad_s, float),
                                      gtsam.noiseModel.Gaussian.Covariance(np.asarray(al.bias0_cov_rad2_s2, float))))
    else:
        g.add(bias_random_walk.bias_prior_factor(B(0), builder.config.gyro_bias_prior_sigma_rad_s))
    builder.add_mag_factors(g, 0, np.zeros(3) if al.bias0_rad_s is None else np.asarray(al.bias0_rad_s, float))
    if builder.config.hard_iron:
        g.add(gtsam.PriorFactorVector(H(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(
            3, builder.config.hard_iron_prior_sigma_T * 1e9)))     # nT inside the graph
    return g


def initial_values(al: Alignment, config: EstimatorConfig) -> gtsam.Values:
    """R(0) from the alignment, B(0) = 0 and, with a hard-iron state, H(0) = 0."""
    v = gtsam.Values()
    v.insert(R(0), gtsam.Rot3(al.R_ref_body0))
    v.insert(B(0), np.zeros(3) if al.bias0_rad_s is None else np.asarray(al.bias0_rad_s, float))
    if config.hard_iron:
        v.insert(H(0), np.zeros(3))
    return v


def hard_iron_diagnostics(values_or_solver, marginal_fn) -> dict:
    """The estimated hard-iron offset (T) and its sigma, for the summary."""
    h_nT = np.asarray(values_or_solver(H(0)))
    sig_nT = np.sqrt(np.diag(np.asarray(marginal_fn(H(0)))))
    return {"hard_iron_T": (h_nT * 1e-9).tolist(), "hard_iron_sigma_T": (sig_nT * 1e-9).tolist()}


def isam2_params(config: EstimatorConfig) -> gtsam.ISAM2Params:
    params = gtsam.ISAM2Params()
    params.setFactorization("QR")     # CHOLESKY raised IndeterminateSystem on weakly observable graphs
    # per-variable-type thresholds: rotations in rad, biases in rad/s (a scalar would never relinearise
    # a bias: GTSAM_NOTES)
    tmap = gtsam.ISAM2ThresholdMap()
    tmap.insert(("r", np.full(3, config.relin_threshold_rot_rad)))
    tmap.insert(("b", np.full(3, config.relin_threshold_bias_rad_s)))
    tmap.insert(("h", np.full(3, 1.0)))          # hard-iron state, nT
    params.setRelinearizeThreshold(tmap)
    params.relinearizeSkip = config.relinearize_skip
    params.findUnusedFactorSlots = True   # passing own params silently turns it off (GTSAM_NOTES)
    return params


# ----------------------------------------------------------------------------- results

def cov_body_to_ref(R_ref_body: np.ndarray, cov_body: np.ndarray) -> np.ndarray:
    """GTSAM's Rot3 marginal is about body axes (right perturbation); the log contract wants the
    reference axes: R Exp(d_body) = Exp(R d_body) R  =>  Sigma_ref = R Sigma_body R^T."""
    return R_ref_body @ cov_body @ R_ref_body.T


def make_estimate(name: str, prob: Problem, config: EstimatorConfig, kf: np.ndarray, R_list, b_list,
                  cov_att_ref, cov_b, diagnostics: dict, filtered=None) -> Estimate:
    Rm = np.asarray(R_list)
    q = frames.rotation_to_quat_wxyz(Rotation.from_matrix(Rm))
    b = np.asarray(b_list)
    omega = prob.omega[prob.kf_gyro_idx[kf]] - b
    return Estimate(estimator=name, frame=config.frame, t_ns=prob.kf_t_ns[kf].astype(np.int64),
                    q_ref_body_wxyz=q, gyro_bias_body_rad_s=b, cov_att_rad2=np.asarray(cov_att_ref),
                    cov_bias_rad2_s2=np.asarray(cov_b), omega_body_rad_s=omega, filtered=filtered,
                    diagnostics=diagnostics)


def base_diagnostics(prob: Problem, al: Alignment, config: EstimatorConfig) -> dict:
    return {"counts": dict(prob.counts), "warnings": list(prob.warnings), "alignment": {
        "method": al.method, "window_s": al.window_s, "ref_sweep_deg": al.sweep_ref_deg,
        "weak_axis_ref": None if al.weak_axis_ref is None else [float(x) for x in al.weak_axis_ref],
        "prior_cov_ref_rad2": al.cov_ref_rad2.tolist()},
        "keyframe_dt_s": config.keyframe_dt_s,
        "mag_dip_measured_deg": prob.mag_dip_deg,
        "ref_field_sweep_deg": frames.cone_angle_deg(prob.b_ref_T)}
