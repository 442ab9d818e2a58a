"""The reference magnetic field: IGRF-14 through ppigrf (it ships the IGRF-14 coefficients; we do not
hand-roll spherical harmonics), in NED at geodetic points and in ``eci`` along an orbit.

Orbits are propagated with sgp4 (its TEME output is our ``eci``; see ``fusion.frames``).

Time handling: ppigrf evaluates its coefficients per date; the secular variation is below
~200 nT/year (< 0.6 nT/day), so points are grouped by UTC day and evaluated at that day's start plus
half a day: the error this introduces is < 0.3 nT, under the 0.1 nT check-value tolerance only at the
check dates themselves (tests use exact dates).
"""
from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from fusion import frames, timing
from fusion.constants import MU_EARTH_M3_S2
from fusion.errors import ConfigError, FusionError
from fusion.types import GnssTrack, Measurements, Orbit, Site


def _ppigrf():
    import ppigrf  # imported lazily: it reads pandas on import (~0.3 s)
    return ppigrf


def _to_datetime(t_ns: int) -> _dt.datetime:
    return _dt.datetime(1970, 1, 1) + _dt.timedelta(microseconds=int(t_ns) // 1000)


def _day_groups(t_ns: np.ndarray):
    """Yield (index array, datetime at mid-day) per UTC day covered by t_ns."""
    day = np.floor_divide(t_ns, frames.NS_PER_DAY)
    for d in np.unique(day):
        idx = np.nonzero(day == d)[0]
        mid_ns = int(d) * frames.NS_PER_DAY + frames.NS_PER_DAY // 2
        yield idx, _to_datetime(mid_ns)


def field_ned_nT(lat_deg, lon_deg, alt_m, t_ns) -> np.ndarray:
    """IGRF-14 field (N, 3) in nT, north-east-down relative to the WGS-84 ellipsoid.

    Inputs broadcast to one length N; ``t_ns`` is int64 UTC nanoseconds (scalar or (N,)).
    """
    lat, lon, alt, t = np.broadcast_arrays(np.atleast_1d(np.asarray(lat_deg, float)),
                                           np.atleast_1d(np.asarray(lon_deg, float)),
                                           np.atleast_1d(np.asarray(alt_m, float)),
                                           np.atleast_1d(np.asarray(t_ns, dtype=np.int64)))
    if np.any(~np.isfinite(lat)) or np.any(~np.isfinite(lon)) or np.any(~np.isfinite(alt)):
        raise ConfigError("field_ned_nT: expected finite latitude/longitude/altitude, got NaN or inf")
    out = np.empty(lat.shape + (3,))
    for idx, date in _day_groups(t):
        # a fixed site (every point of the day the same): one evaluation, the same numbers broadcast
        same = len(idx) == 1 or all(np.all(v[idx] == v[idx[0]]) for v in (lat, lon, alt))
        if same:
            out[idx] = _point_ned_nT(float(lat[idx[0]]), float(lon[idx[0]]), float(alt[idx[0]]), date)
            continue
        be, bn, bu = _ppigrf().igrf(lon[idx], lat[idx], alt[idx] / 1000.0, date)
        out[idx, 0] = np.asarray(bn).reshape(-1)
        out[idx, 1] = np.asarray(be).reshape(-1)
        out[idx, 2] = -np.asarray(bu).reshape(-1)
    return out


@functools.lru_cache(maxsize=64)
def _point_ned_nT(lat_deg: float, lon_deg: float, alt_m: float, date: _dt.datetime) -> np.ndarray:
    """One point's field on one date (a fixed site): cached, because every ppigrf call reads and
    interpolates its coefficient file (~0.1 s) and a ground log asks for its site's field more than once
    (the setup's local-field check, then the estimator's Problem)."""
    be, bn, bu = _ppigrf().igrf(np.array([lon_deg]), np.array([lat_deg]), np.array([alt_m]) / 1000.0, date)
    out = np.array([float(np.asarray(bn).reshape(-1)[0]), float(np.asarray(be).reshape(-1)[0]),
                    -float(np.asarray(bu).reshape(-1)[0])])
    out.setflags(write=False)
    return out


def field_geocentric_nT(radius_km, colatitude_deg, lon_deg, date: _dt.datetime) -> np.ndarray:
    """IGRF-14 in geocentric north (X = -B_theta), east (Y = B_phi), down (Z = -B_r), nT, (N, 3)."""
    br, bth, bph = _ppigrf().igrf_gc(np.atleast_1d(radius_km), np.atleast_1d(colatitude_deg),
                                     np.atleast_1d(lon_deg), date)
    return np.stack([-np.asarray(bth).reshape(-1), np.asarray(bph).reshape(-1),
                     -np.asarray(br).reshape(-1)], axis=-1)


@dataclass(frozen=True)
class FieldSummary:
    north_nT: float
    east_nT: float
    down_nT: float
    total_nT: float
    horizontal_nT: float
    inclination_deg: float
    declination_deg: float

    def as_dict(self) -> dict:
        return {"north_nT": self.north_nT, "east_nT": self.east_nT, "down_nT": self.down_nT,
                "total_nT": self.total_nT, "horizontal_nT": self.horizontal_nT,
                "inclination_deg": self.inclination_deg, "declination_deg": self.declination_deg}


def field_summary(lat_deg: float, lon_deg: float, alt_m: float, t_ns: int) -> FieldSummary:
    """North, east, down, total (nT), inclination and declination (deg) at one geodetic point."""
    n, e, d = field_ned_nT(lat_deg, lon_deg, alt_m, t_ns)[0]
    h = math.hypot(n, e)
    return FieldSummary(float(n), float(e), float(d), float(math.sqrt(h * h + d * d)), float(h),
                        math.degrees(math.atan2(d, h)), math.degrees(math.atan2(e, n)))


def declination_rad(site: Site, t_ns: int) -> float:
    """IGRF declination (east of geographic north) at a site, radians."""
    return math.radians(field_summary(site.lat_deg, site.lon_deg, site.alt_m, t_ns).declination_deg)


# ----------------------------------------------------------------------------- orbits (sgp4)

def _satrec(orbit: Orbit):
    from sgp4.api import Satrec
    try:
        sat = Satrec.twoline2rv(orbit.tle_line1, orbit.tle_line2)
    except Exception as exc:  # sgp4 raises ValueError/IndexError on malformed lines
        raise ConfigError(f"orbit TLE: expected two valid TLE lines, got {orbit.tle_line1!r} / "
                          f"{orbit.tle_line2!r} ({exc})") from None
    return sat


def orbit_eci(orbit: Orbit, t_ns) -> tuple[np.ndarray, np.ndarray]:
    """Position (m) and velocity (m/s) in eci (SGP4 TEME) at UTC times, (N, 3) each."""
    sat = _satrec(orbit)
    jd, fr = frames.julian_date_split(np.atleast_1d(np.asarray(t_ns, dtype=np.int64)))
    err, r_km, v_km_s = sat.sgp4_array(jd, fr)
    bad = np.nonzero(err)[0]
    if len(bad):
        raise FusionError(f"sgp4 could not propagate the orbit at {len(bad)} of {len(jd)} times "
                          f"(first error code {int(err[bad[0]])}): the TLE is outside its valid range")
    return np.asarray(r_km) * 1e3, np.asarray(v_km_s) * 1e3


def circular_orbit_tle(alt_km: float = 500.0, inc_deg: float = 97.4, *, epoch_t_ns: int,
                       raan_deg: float = 0.0, arg_lat_deg: float = 0.0, satnum: int = 99999) -> Orbit:
    """A TLE for a circular orbit (sgp4init + sgp4's exporter). Mean motion from Kepler at a = R_e + alt."""
    from sgp4.api import WGS72, Satrec
    from sgp4.exporter import export_tle
    if not 100.0 <= alt_km <= 40_000.0:
        raise ConfigError(f"circular orbit altitude: expected 100-40000 km, got {alt_km}")
    a_m = frames.WGS84_A_M + alt_km * 1e3
    n_rad_min = math.sqrt(MU_EARTH_M3_S2 / a_m**3) * 60.0
    jd, fr = frames.julian_date_split(np.array([epoch_t_ns]))
    epoch_days_1949 = float(jd[0] - 2433281.5 + fr[0])
    sat = Satrec()
    sat.sgp4init(WGS72, "i", satnum, epoch_days_1949, 0.0, 0.0, 0.0, 0.0, 0.0,
                 math.radians(inc_deg), math.radians(arg_lat_deg), n_rad_min, math.radians(raan_deg))
    line1, line2 = export_tle(sat)
    return Orbit(line1, line2)


def field_eci_T(t_ns, r_eci_m) -> np.ndarray:
    """IGRF-14 field (N, 3) in tesla, eci axes, at eci positions and UTC times."""
    t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
    r_eci_m = np.atleast_2d(r_eci_m)
    R_eci_ecef = frames.R_eci_ecef(t_ns)
    r_ecef_m = np.einsum("nji,nj->ni", R_eci_ecef, r_eci_m)
    lat, lon, alt = frames.ecef_to_geodetic(r_ecef_m)
    b_ned_nT = field_ned_nT(lat, lon, alt, t_ns)
    b_ecef_nT = np.einsum("nij,nj->ni", frames.R_ecef_ned(lat, lon), b_ned_nT)
    return np.einsum("nij,nj->ni", R_eci_ecef, b_ecef_nT) * 1e-9


ORBIT_FIELD_GRID_S = 1.0


def orbit_field_eci_T(orbit: Orbit, t_ns, grid_s: float = ORBIT_FIELD_GRID_S) -> np.ndarray:
    """IGRF-14 (N, 3) in tesla, eci axes, along an orbit at UTC times ``t_ns``: evaluated (sgp4 + ppigrf)
    on the UTC multiples of ``grid_s`` and interpolated linearly to the stamps (``_on_grid``).

    Why: a 10 Hz magnetometer asks for the field ten times a second, but along the orbit it changes
    smoothly: the dipole seen from a satellite turns at about twice the orbital rate w = 2 pi / 5670 s
    (500 km), so |d2B/dt2| <~ (2 w)^2 |B| = 4.9e-6 s^-2 x 50 uT = 0.25 nT/s^2, and linear interpolation
    over h = 1 s errs by at most h^2 / 8 |d2B/dt2| = 0.03 nT (higher IGRF degrees are weaker at 500 km and
    add less); the magnetometers' noise is 200 nT (hmc5883l). At a UTC midnight the direct evaluation
    steps by < 0.6 nT (ppigrf's coefficients are taken per day, see the module docstring); the grid
    spreads that step over one interval. tests/test_field.py checks < 0.1 nT over an orbit against direct
    evaluation.
    """
    t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
    if len(t_ns) == 0:
        return np.empty((0, 3))
    return _on_grid(t_ns, grid_s, lambda t: field_eci_T(t, orbit_eci(orbit, t)[0]),
                    key=("orbit", orbit.tle_line1, orbit.tle_line2, "eci"))


# ----------------------------------------------------------------------------- measurements -> B_ref

def _gnss_ecef_at(gnss: GnssTrack, t_ns: np.ndarray) -> np.ndarray:
    """Interpolate a GNSS track to t_ns in ECEF (no longitude wrap problems). Outside the track the
    end points are held."""
    if len(gnss.t_ns) == 0:
        raise FusionError("gnss track is empty: expected at least one NavSatFix with a finite position")
    r = frames.geodetic_to_ecef_m(gnss.lat_deg, gnss.lon_deg, gnss.alt_m)
    if len(gnss.t_ns) == 1:
        return np.repeat(r, len(t_ns), axis=0)
    tq = (t_ns - gnss.t_ns[0]).astype(float)
    tk = (gnss.t_ns - gnss.t_ns[0]).astype(float)
    return np.stack([np.interp(tq, tk, r[:, i]) for i in range(3)], axis=-1)


def position_source(meas: Measurements) -> str:
    """Which position source the reference field uses: 'gnss', 'orbit' or 'site' (in that order)."""
    if meas.gnss is not None and len(meas.gnss.t_ns) > 0:
        return "gnss"
    if meas.orbit is not None:
        return "orbit"
    if meas.site is not None:
        return "site"
    raise FusionError(f"{meas.source or 'log'}: expected a position for the reference field (a /gnss "
                      f"NavSatFix topic, an 'orbit' or 'site' metadata record, --site LAT,LON,ALT_M on the ground "
                      f"or --tle for an orbit), got none")


def default_frame(meas: Measurements) -> str:
    """eci for orbits and high-altitude tracks, ned for ground sites and low-altitude tracks."""
    src = position_source(meas)
    if src == "orbit":
        return "eci"
    if src == "gnss":
        return "eci" if float(np.nanmedian(meas.gnss.alt_m)) > 100_000.0 else "ned"
    return "ned"


def reference_field_T(meas: Measurements, frame: str, t_ns) -> np.ndarray:
    """The IGRF-14 reference field (N, 3) in tesla, in ``frame`` ('eci', 'ned', 'enu'), at ``t_ns``.

    For 'ned'/'enu' the local frame is taken at the (possibly moving) vehicle position and treated as
    non-rotating: right for ground tests; for orbits use 'eci'.
    """
    with timing.phase("field"):          # FUSION_PROFILE phases (fusion/timing.py)
        t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        if position_source(meas) != "gnss" or frame not in ("eci", "ned", "enu"):
            return _reference_field_T(meas, frame, t_ns)
        # a GNSS track (1 Hz fixes, linear between them in ECEF): the field on a 1 s grid, interpolated.
        # Along an orbit the bound of orbit_field_eci_T holds; the track's velocity also steps at each
        # fix (~8 m/s for 8.4 m/s^2 of gravity over 1 s), a kink of ~0.1 nT/s in dB/dt (0.012 nT/m along
        # track at 500 km), which linear interpolation on a 1 s grid follows within h/4 x 0.1 = 0.03 nT
        return _on_grid(t_ns, ORBIT_FIELD_GRID_S, lambda t: _reference_field_T(meas, frame, t),
                        key=_position_key(meas, frame))


GRID_CACHE_ENTRIES = 4          # grids kept (a day at 1 s is 2 MiB); least recently used dropped first
_grid_cache: "OrderedDict[tuple, tuple[int, int, np.ndarray]]" = OrderedDict()
_grid_lock = threading.Lock()


def _cached_grid(key, g_lo: int, n_grid: int, step_ns: int, evaluate) -> np.ndarray:
    """``evaluate`` on the grid g_lo + i step_ns, i < n_grid, or a slice of a cached grid of the same
    ``key`` (position and frame) and step that covers it: a log's field is asked for more than once
    (the setup's checks, the estimator's Problem, the output's residuals) on nested sets of stamps.
    Grid values are per point, so a slice is the value a fresh evaluation gives (to the 1e-16 rounding
    of ppigrf's vectorised sums, whose order depends on the array's length)."""
    with _grid_lock:
        for (k, step), (lo, n, b) in _grid_cache.items():
            if k == key and step == step_ns and lo <= g_lo and g_lo + n_grid * step_ns <= lo + n * step_ns:
                _grid_cache.move_to_end((k, step))
                i = (g_lo - lo) // step_ns
                return b[i:i + n_grid]
    b_grid = _evaluate_in_blocks(evaluate, g_lo, n_grid, step_ns)
    b_grid.setflags(write=False)
    with _grid_lock:
        old = _grid_cache.get((key, step_ns))
        if old is None or old[1] < n_grid:
            _grid_cache[(key, step_ns)] = (g_lo, n_grid, b_grid)
            _grid_cache.move_to_end((key, step_ns))
            while len(_grid_cache) > GRID_CACHE_ENTRIES:
                _grid_cache.popitem(last=False)
    return b_grid


# ppigrf's vectorised synthesis makes ~12 KiB of temporaries per point (Legendre terms of degree 13 and
# their products): one call over a day's 1 s grid (86,400 points) would hold ~1 GiB at once, an hour's 44 MiB.
# So a grid is evaluated in blocks of FIELD_BLOCK_POINTS, aligned to absolute multiples of the block (a point
# is evaluated in the same block whatever span asked for it). Measured on a 3 h orbit (10,800 points, warm):
# peak Python memory 109 -> 41 MiB, 0.149 -> 0.177 s (each call re-interpolates ppigrf's coefficient table);
# the values move by < 4e-21 T (the order of ppigrf's sums depends on the array's length).
FIELD_BLOCK_POINTS = 4096


def _evaluate_in_blocks(evaluate, g_lo: int, n_grid: int, step_ns: int) -> np.ndarray:
    """``evaluate`` (N, 3) on the grid g_lo + i step_ns, i < n_grid, a block of FIELD_BLOCK_POINTS at a time."""
    out = np.empty((n_grid, 3))
    first = g_lo // step_ns                          # absolute index of the first grid point
    i = 0
    while i < n_grid:
        j = min(n_grid, i + FIELD_BLOCK_POINTS - (first + i) % FIELD_BLOCK_POINTS)
        out[i:j] = evaluate(g_lo + np.arange(i, j, dtype=np.int64) * step_ns)
        i = j
    return out


def clear_caches() -> None:
    """Forget every cached field (the orbit / track grids and the fixed sites'): the next request
    evaluates IGRF again (e.g. to time it)."""
    with _grid_lock:
        _grid_cache.clear()
    _point_ned_nT.cache_clear()


def _position_key(meas: Measurements, frame: str):
    """What the reference field along ``meas`` depends on besides time: the position source and frame."""
    src = position_source(meas)
    if src == "orbit":
        return ("orbit", meas.orbit.tle_line1, meas.orbit.tle_line2, frame)
    if src == "gnss":
        g = meas.gnss
        h = hashlib.blake2b(digest_size=16)
        for a in (g.t_ns, g.lat_deg, g.lon_deg, g.alt_m):
            h.update(np.ascontiguousarray(a).tobytes())
        return ("gnss", h.hexdigest(), frame)
    return ("site", meas.site.lat_deg, meas.site.lon_deg, meas.site.alt_m, frame)


def _on_grid(t_ns: np.ndarray, grid_s: float, evaluate, key=None) -> np.ndarray:
    """``evaluate(t)`` (N, 3) on the UTC multiples of ``grid_s`` around t_ns, interpolated linearly to t_ns.

    The grid is anchored to absolute time, not to the first stamp, and used for any number of stamps:
    a log estimated in 60 s blocks (``fusion live``, ``fusion run --stream``) then gets bit for bit the
    numbers of the whole log at once (grid values per point, exact integer ns differences in np.interp).
    With a ``key`` (what else the values depend on) the grid is cached (``_cached_grid``).
    """
    step_ns = int(round(grid_s * 1e9))
    if len(t_ns) == 0 or step_ns <= 0:
        return evaluate(t_ns)
    g_lo = (int(t_ns.min()) // step_ns) * step_ns
    n_grid = (int(t_ns.max()) - g_lo) // step_ns + 2          # the last grid point after the last stamp
    grid_ns = g_lo + np.arange(n_grid, dtype=np.int64) * step_ns
    if key is None:
        b_grid = _evaluate_in_blocks(evaluate, g_lo, n_grid, step_ns)
    else:
        b_grid = _cached_grid(key, g_lo, n_grid, step_ns, evaluate)
    x = (t_ns - g_lo).astype(float)                   # relative ns: integers, exact in float64 for ~100 days
    xp = (grid_ns - g_lo).astype(float)
    return np.stack([np.interp(x, xp, b_grid[:, i]) for i in range(3)], axis=-1)


def _reference_field_T(meas: Measurements, frame: str, t_ns) -> np.ndarray:
    t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
    src = position_source(meas)
    if frame not in ("eci", "ned", "enu"):
        raise ConfigError(f"frame: expected 'eci', 'ned' or 'enu', got {frame!r}")
    if src == "orbit":
        if frame != "eci":
            raise ConfigError(f"frame {frame!r} needs a ground site or track; an orbit's reference frame is 'eci'")
        return orbit_field_eci_T(meas.orbit, t_ns)
    if src == "gnss":
        r_ecef_m = _gnss_ecef_at(meas.gnss, t_ns)
    else:
        r_ecef_m = frames.geodetic_to_ecef_m(meas.site.lat_deg, meas.site.lon_deg, meas.site.alt_m)
        r_ecef_m = np.repeat(r_ecef_m, len(t_ns), axis=0)
    lat, lon, alt = frames.ecef_to_geodetic(r_ecef_m)
    b_ned_T = field_ned_nT(lat, lon, alt, t_ns) * 1e-9
    if frame == "ned":
        return b_ned_T
    if frame == "enu":
        return b_ned_T @ frames.R_NED_ENU   # b_enu = R_ENU_NED @ b_ned (row form)
    R_eci_ecef = frames.R_eci_ecef(t_ns)
    b_ecef = np.einsum("nij,nj->ni", frames.R_ecef_ned(lat, lon), b_ned_T)
    return np.einsum("nij,nj->ni", R_eci_ecef, b_ecef)
