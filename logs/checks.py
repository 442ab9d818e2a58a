"""The checks a log's samples pass on the way in: stamps, values, saturation, the units gate.

Time: samples are ordered by ``header.stamp`` (int64 ns since the epoch, UTC). A stamp of exactly
zero is replaced by the message's MCAP log_time (counted in ``notes['<role>_stamp_from_log_time']``).
Repeated stamps keep the first message in file order (the later ones are dropped and counted in
``notes['<role>_duplicates']``). A stamp that is no builtin_interfaces/Time (a negative ``sec``,
or ``nanosec`` >= 1e9) is not a time: that message is dropped, counted in
``notes['<role>_invalid_stamps']`` and warned about. For the gyro and the magnetometer the reader
also counts, for the estimator to react (H3: from the int64 stamps): ``<role>_backwards`` (steps
back in file order; also ``<role>_out_of_order`` when > 0) and ``<role>_gaps``, a list of
``[start_s, length_s]`` (start in s since that sensor's first sample, after sorting) for every step
that is a gap (``fusion.gaps``: longer than 0.5 s and 10 median periods, the estimators' definition),
at most ``MAX_GAPS_LISTED`` of them, the total in ``<role>_gap_count``.

Values (gyro, magnetometer, accelerometer): a component that is +-inf or beyond
``VALUE_LIMIT`` (1e12, not a measurement in any unit) makes its row NaN, "not measured", as the
log contract says (counted in ``notes['<role>_invalid']``, and so in ``<role>_nan``); an
all-zero magnetometer row (a driver's placeholder: the geomagnetic field is never zero) is NaN too
(``notes['mag_zero']``). Saturation (``fusion.saturation``'s rule: an extreme value per axis and sign
that repeats exactly, far more often than the next value below it):
``notes['gyro_saturated']`` = rows at a clip level, ``notes['gyro_saturation_level_rad_s']`` = the
largest such level (None without), and a warning. A ``/truth/attitude`` quaternion that is not of
unit norm (within ``TRUTH_QUAT_NORM_TOL``) is a ``LogError``.

Units gate (raises ``LogUnitsError``, H14): the median magnetometer magnitude must lie in
[1e-6, 1e-3] T (the geomagnetic field is 15-70 uT; the gate leaves room for disturbed or
uncalibrated sensors and only catches a wrong unit); the 99th percentile of |omega| must be below
35 rad/s (~2000 deg/s, the largest common MEMS range). ``logs.info`` applies the tighter 15-70 uT
check as a warning.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from fusion.errors import LogError, LogUnitsError
from fusion.gaps import gap_steps
from fusion.saturation import clip_levels, clip_mask
from fusion.types import Orbit

# Units gate (see module docstring). Thresholds are in SI units, tesla and rad/s.
MAG_GATE_T = (1e-6, 1e-3)
MAG_EARTH_T = (15e-6, 70e-6)
GYRO_P99_MAX_RAD_S = 35.0
# (unit, tesla per unit, band of values in that unit that a 15-70 uT field would produce, widened)
_MAG_UNIT_GUESSES = (
    ("gauss", "1e-4", (0.05, 5.0)),
    ("microtesla", "1e-6", (5.0, 200.0)),
    ("milligauss", "1e-7", (200.0, 5000.0)),
    ("nanotesla", "1e-9", (5000.0, 5e5)),
)


VALUE_LIMIT = 1e12                    # |component| above this is no measurement in any unit
MAX_GAPS_LISTED = 1000
TRUTH_QUAT_NORM_TOL = 1e-3


def valid_rows(x: np.ndarray) -> np.ndarray:
    """Rows whose components are all finite and within +-VALUE_LIMIT."""
    with np.errstate(invalid="ignore"):
        return np.all(np.isfinite(x) & (np.abs(x) <= VALUE_LIMIT), axis=1)


def guess_mag_unit(median_magnitude: float) -> Optional[str]:
    """'looks like gauss: multiply by 1e-4' when the median |B| (read as tesla) fits a unit."""
    for unit, factor, (lo, hi) in _MAG_UNIT_GUESSES:
        if lo <= median_magnitude < hi:
            return f"looks like {unit}: multiply by {factor}"
    return None


def mag_median_T(b_body_T: np.ndarray) -> Optional[float]:
    """Median magnitude over the valid rows (``valid_rows``); None when there is none."""
    ok = valid_rows(b_body_T)
    if not ok.any():
        return None
    return float(np.median(np.linalg.norm(b_body_T[ok], axis=1)))


def gyro_p99_rad_s(omega_body_rad_s: np.ndarray) -> Optional[float]:
    ok = valid_rows(omega_body_rad_s)
    if not ok.any():
        return None
    return float(np.percentile(np.linalg.norm(omega_body_rad_s[ok], axis=1), 99.0))


def invalidate_rows(x: np.ndarray, *, zero_rows: bool = False) -> tuple[np.ndarray, int, int]:
    """``x`` with its invalid rows (and with ``zero_rows`` its all-zero rows) set to NaN.

    Returns (array, rows invalid, rows zero); rows already NaN count as neither."""
    x = np.array(x, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        nan_row = np.any(np.isnan(x), axis=1)
        bad = ~valid_rows(x) & ~nan_row
        zero = np.all(x == 0.0, axis=1) if zero_rows else np.zeros(len(x), dtype=bool)
    x[bad | zero] = np.nan
    return x, int(bad.sum()), int(zero.sum())


def timing_notes(stamp_ns: np.ndarray, role: str, notes: dict) -> None:
    """``<role>_gaps`` ([start_s, length_s], steps that are gaps: ``fusion.gaps``) and ``<role>_gap_count``
    from sorted, unique int64 stamps."""
    gaps: list = []
    count = 0
    if stamp_ns.size > 2:
        dt_ns = np.diff(stamp_ns)
        median_ns = float(np.median(dt_ns))
        if median_ns > 0:
            idx = gap_steps(dt_ns, median_ns)
            count = int(idx.size)
            start_s = (stamp_ns[idx[:MAX_GAPS_LISTED]] - stamp_ns[0]) * 1e-9
            gaps = [[float(a), float(b)] for a, b in zip(start_s, dt_ns[idx[:MAX_GAPS_LISTED]] * 1e-9)]
    notes[f"{role}_gaps"] = gaps
    notes[f"{role}_gap_count"] = count


def saturation(omega_body_rad_s: np.ndarray) -> tuple[int, Optional[float]]:
    """(rows at a clip level, the largest clip level in rad/s or None): the rule is fusion.saturation's."""
    ok = valid_rows(omega_body_rad_s)
    w = omega_body_rad_s if ok.all() else omega_body_rad_s[ok]
    levels = clip_levels(w)
    if levels is None:
        return 0, None
    return int(np.count_nonzero(clip_mask(w, levels).any(axis=1))), float(np.nanmax(levels))


R_EARTH_DIPOLE_M = 6.3712e6           # the radius at which the geomagnetic 15-70 uT is quoted (IGRF's reference)


def orbit_field_scale(orbit: Optional[Orbit]) -> tuple[float, float]:
    """(smallest, largest) factor by which the field at an orbit's apogee / perigee is weaker than at the
    ground: the dipole's (R_E / r)^3, r from the TLE's mean motion (Kepler) and eccentricity as sgp4 reads
    them. (1, 1) without an orbit (or a TLE that does not parse: the sgp4 propagation reports that one)."""
    if orbit is None:
        return 1.0, 1.0
    from sgp4.api import Satrec
    try:
        sat = Satrec.twoline2rv(orbit.tle_line1, orbit.tle_line2)
    except Exception:                     # sgp4 raises ValueError / IndexError on malformed lines
        return 1.0, 1.0
    n_rad_s, ecc = sat.no_kozai / 60.0, sat.ecco       # rad/min -> rad/s
    if not (n_rad_s > 0 and 0.0 <= ecc < 1.0):
        return 1.0, 1.0
    from fusion.constants import MU_EARTH_M3_S2
    a_m = (MU_EARTH_M3_S2 / n_rad_s ** 2) ** (1.0 / 3.0)
    r_p, r_a = max(a_m * (1.0 - ecc), R_EARTH_DIPOLE_M), max(a_m * (1.0 + ecc), R_EARTH_DIPOLE_M)
    return (R_EARTH_DIPOLE_M / r_a) ** 3, (R_EARTH_DIPOLE_M / r_p) ** 3


def earth_field_text(orbit: Optional[Orbit]) -> str:
    """'geomagnetic 15-70 uT', or its band at an orbit's altitudes (``orbit_field_scale``), for the units messages."""
    if orbit is None:
        return "geomagnetic 15-70 uT"
    lo_f, hi_f = orbit_field_scale(orbit)
    return (f"geomagnetic {MAG_EARTH_T[0] * lo_f * 1e9:.3g}-{MAG_EARTH_T[1] * hi_f * 1e9:.3g} nT "
            f"at the orbit's altitudes")


def check_units(path: str, gyro_topic: str, omega_body_rad_s: np.ndarray, mag_topic: str,
                b_body_T: np.ndarray, orbit: Optional[Orbit] = None) -> None:
    """Raise LogUnitsError for a magnetometer clearly not in tesla or a gyro clearly in deg/s. In orbit
    (``orbit``, the log's) the field's band shrinks with the dipole's (R_E / r)^3: at geostationary altitude
    the Earth's field is ~100 nT, not 15-70 uT."""
    median = mag_median_T(b_body_T)
    lo_f, hi_f = orbit_field_scale(orbit)
    gate = (MAG_GATE_T[0] * lo_f, MAG_GATE_T[1] * hi_f)
    if median is not None and not gate[0] <= median <= gate[1]:
        hint = guess_mag_unit(median / hi_f if median > gate[1] else median / lo_f) \
            or "unit not recognised (expected gauss, uT, mG or nT)"
        raise LogUnitsError(
            f"{path}: topic {mag_topic!r}: expected magnetic field in tesla ({earth_field_text(orbit)}; "
            f"median |B| within [{gate[0]:g}, {gate[1]:g}] T), got median |B| = {median:.6g}; {hint}")
    p99 = gyro_p99_rad_s(omega_body_rad_s)
    if p99 is not None and p99 >= GYRO_P99_MAX_RAD_S:
        raise LogUnitsError(
            f"{path}: topic {gyro_topic!r}: expected angular velocity in rad/s (99th-percentile |omega| "
            f"< {GYRO_P99_MAX_RAD_S:g} rad/s = 2000 deg/s), got 99th percentile {p99:.6g}; "
            f"looks like deg/s: multiply by pi/180 = {math.pi / 180:.7g}")


_STAMP_MAX_NS = (1 << 31) * 1_000_000_000          # builtin_interfaces/Time: sec int32 >= 0


def ordered_by_stamp(d: dict, role: str, notes: dict, path: str = "", topic: str = "") -> np.ndarray:
    """Indices that sort ``d`` by stamp with invalid and repeated stamps dropped (module docstring)."""
    stamp = d["stamp_ns"]
    zero = stamp == 0
    if zero.any():
        stamp = np.where(zero, d["log_time_ns"], stamp)
        d["stamp_ns"] = stamp
        notes[f"{role}_stamp_from_log_time"] = int(zero.sum())
    valid = (stamp >= 0) & (stamp < _STAMP_MAX_NS) & d.get("stamp_ok", True)
    n_invalid = int((~valid).sum())
    if n_invalid:
        notes[f"{role}_invalid_stamps"] = n_invalid
        notes.setdefault("warnings", []).append(
            f"{path}: topic {topic!r}: {n_invalid} messages with an invalid header.stamp (sec < 0 or "
            f"nanosec >= 1e9) dropped")
    backwards = int(np.sum(np.diff(stamp[valid]) < 0))
    notes[f"{role}_backwards"] = backwards
    if backwards:
        notes[f"{role}_out_of_order"] = backwards
    idx = np.nonzero(valid)[0]
    order = idx[np.argsort(stamp[idx], kind="stable")]
    s = stamp[order]
    keep = np.ones(len(s), dtype=bool)
    keep[1:] = s[1:] != s[:-1]
    notes[f"{role}_duplicates"] = int((~keep).sum())
    return order[keep]


def require_stamps(path: str, topic: str, role: str, keep: np.ndarray) -> None:
    if keep.size == 0:
        raise LogError(f"{path}: topic {topic!r} ({role}): expected messages with a valid header.stamp "
                       f"(sec >= 0, nanosec < 1e9), got none")



GYRO_FIELDS = ("angular_velocity", "linear_acceleration", "linear_acceleration_covariance")   # what gyro_rows uses
# the same for scan_mcap(eager=...): of the covariance gyro_rows reads the first element (the -1 marker) only
GYRO_EAGER_FIELDS = ("angular_velocity", "linear_acceleration", ("linear_acceleration_covariance", 1))


def gyro_rows(imu: dict, keep: np.ndarray):
    """Decoded Imu messages ``keep`` -> (stamps, omega with invalid rows NaN, rows invalid, rows NaN,
    accelerometer or None). The accelerometer is absent when every row's covariance is -1 (the
    contract's "not measured") or all present rows are zero (a driver's placeholder); rows flagged -1
    among measured ones are NaN."""
    t = imu["stamp_ns"][keep]
    omega, n_invalid, _ = invalidate_rows(imu["angular_velocity"][keep])
    acc, _, _ = invalidate_rows(imu["linear_acceleration"][keep])
    present = imu["linear_acceleration_covariance"][keep, 0] != -1.0
    accel = None
    if present.any() and np.any(acc[present] != 0.0):
        acc[~present] = np.nan
        accel = acc
    return t, omega, n_invalid, int(np.any(np.isnan(omega), axis=1).sum()), accel


def mag_rows(mag: dict, keep: np.ndarray):
    """Decoded MagneticField messages ``keep`` -> (stamps, field with invalid and all-zero rows NaN,
    rows invalid, rows zero, rows NaN)."""
    t = mag["stamp_ns"][keep]
    b, n_invalid, n_zero = invalidate_rows(mag["magnetic_field"][keep], zero_rows=True)
    return t, b, n_invalid, n_zero, int(np.any(np.isnan(b), axis=1).sum())
