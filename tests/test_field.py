"""IGRF-14 field and frame transforms against authorities and round trips."""
import csv
import datetime as dt
from pathlib import Path

import numpy as np
import pytest
from sgp4.propagation import gstime

from fusion import field, frames
from fusion.types import Measurements, Site

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
T0_NS = int(dt.datetime(2026, 6, 1, tzinfo=dt.timezone.utc).timestamp()) * 10**9


def _check_rows():
    path = DATA / "igrf14" / "bgs_check_values.csv"
    if not path.exists():
        pytest.skip(f"IGRF-14 check values not found at {path} (../shared/data absent)")
    with path.open() as fh:
        rows = [r for r in csv.reader(fh) if r and not r[0].startswith("#")]
    return [tuple(map(float, r)) for r in rows[1:]]


def test_bgs_check_values_to_0p1_nT():
    rows = _check_rows()
    assert len(rows) == 12
    for year, colat, lon, radius, x, y, z in rows:
        yr = int(year)
        date = dt.datetime(yr, 1, 1) + (dt.datetime(yr + 1, 1, 1) - dt.datetime(yr, 1, 1)) * (year - yr)
        got = field.field_geocentric_nT(radius, colat, lon, date)[0]
        # the tolerance: 0.1 nT (values published to 0.01 nT)
        np.testing.assert_allclose(got, [x, y, z], atol=0.1, err_msg=f"year {year}")


def test_gmst_matches_sgp4_gstime():
    t = T0_NS + np.arange(0, 86400, 997, dtype=np.int64) * 10**9
    jd, fr = frames.julian_date_split(t)
    ref = np.array([gstime(a + b) for a, b in zip(jd, fr)])
    # 1e-8 rad: gstime adds jd + fr in one float64 (resolution ~4e-5 s of day = 3e-9 rad of Earth
    # rotation, scaled by the ~1e3 turns since J2000); far below the 1e-6 rad (0.2") that matters
    np.testing.assert_allclose(np.angle(np.exp(1j * (frames.gmst_rad(t) - ref))), 0.0, atol=1e-8)


def test_geodetic_ecef_round_trip():
    rng = np.random.default_rng(7)
    lat = rng.uniform(-90, 90, 500)
    lon = rng.uniform(-180, 180, 500)
    alt = rng.uniform(-400, 36_000_000, 500)
    la, lo, al = frames.ecef_to_geodetic(frames.geodetic_to_ecef_m(lat, lon, alt))
    np.testing.assert_allclose(al, alt, atol=1e-6)     # 1 micrometre
    np.testing.assert_allclose(la, lat, atol=1e-11)    # ~1 micrometre on the ground
    np.testing.assert_allclose(np.angle(np.exp(1j * np.deg2rad(lo - lon))), 0.0, atol=1e-12)


def test_ned_ecef_eci_chain_round_trip_and_magnitude():
    lat, lon, alt = 19.43, -99.13, 2240.0
    t = T0_NS + np.arange(0, 7200, 60, dtype=np.int64) * 10**9
    b_ned = field.field_ned_nT(lat, lon, alt, t)
    R_ecef_ned = frames.R_ecef_ned(lat, lon)[0]
    np.testing.assert_allclose(R_ecef_ned.T @ R_ecef_ned, np.eye(3), atol=1e-15)
    site = Site(lat, lon, alt)
    meas = Measurements(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 3)), site=site)
    b_eci = field.reference_field_T(meas, "eci", t)
    # back: eci -> ecef -> ned gives the NED field; rotations keep the magnitude (1e-9 nT rounding)
    b_back = np.einsum("ji,nj->ni", R_ecef_ned, np.einsum("nji,nj->ni", frames.R_eci_ecef(t), b_eci)) * 1e9
    np.testing.assert_allclose(b_back, b_ned, atol=1e-6)
    b_enu = field.reference_field_T(meas, "enu", t)
    np.testing.assert_allclose(b_enu[:, [1, 0]] * 1e9, b_ned[:, :2], atol=1e-6)
    np.testing.assert_allclose(-b_enu[:, 2] * 1e9, b_ned[:, 2], atol=1e-6)
    # the inertial direction of a ground site's field turns once per sidereal day about the pole
    ang = np.degrees(np.arccos(np.clip(np.sum(b_eci[0] * b_eci[-1]) / np.linalg.norm(b_eci[0]) /
                                       np.linalg.norm(b_eci[-1]), -1, 1)))
    assert ang > 1.0


def test_field_summary_declination_inclination_consistent():
    s = field.field_summary(19.43, -99.13, 2240.0, T0_NS)
    assert 25_000 < s.total_nT < 50_000           # Mexico City ~40 uT
    assert np.isclose(np.tan(np.radians(s.declination_deg)), s.east_nT / s.north_nT)
    assert np.isclose(np.tan(np.radians(s.inclination_deg)), s.down_nT / s.horizontal_nT)


def test_orbit_field_magnitude_and_radius():
    orbit = field.circular_orbit_tle(500.0, 97.4, epoch_t_ns=T0_NS)
    t = T0_NS + np.arange(0, 5700, 10, dtype=np.int64) * 10**9
    r, v = field.orbit_eci(orbit, t)
    alt_km = (np.linalg.norm(r, axis=1) - frames.WGS84_A_M) / 1e3
    assert np.all(np.abs(alt_km - 500) < 30)      # circular up to J2 / Earth oblateness (~20 km)
    b = np.linalg.norm(field.field_eci_T(t, r), axis=1)
    assert 15e-6 < b.min() and b.max() < 60e-6    # LEO field at 500 km: ~18-50 uT


def _orbit_stamps(t0_ns: int, seconds: int) -> np.ndarray:
    """Stamps where linear interpolation on the 1 s grid errs most: about midway between grid points
    (k + 0.5 s and k + 0.51 s; t0 a whole UTC second, so the grid's points are t0 + k)."""
    mid = np.concatenate([np.arange(seconds) + 0.5, np.arange(seconds) + 0.51])
    return t0_ns + np.sort(np.rint(mid * 1e9).astype(np.int64))


def test_orbit_field_on_a_1s_grid_matches_direct_ppigrf_over_an_orbit():
    orbit = field.circular_orbit_tle(500.0, 97.4, epoch_t_ns=T0_NS)
    t = _orbit_stamps(T0_NS, 5670)                              # one 500 km orbit (94.5 min)
    got = field.orbit_field_eci_T(orbit, t)
    r, _ = field.orbit_eci(orbit, t)
    direct = field.field_eci_T(t, r)
    err_nT = np.abs(got - direct).max() * 1e9
    # the bound in orbit_field_eci_T's docstring: h^2/8 (2 w)^2 |B| = 0.03 nT for the dipole at 1 s;
    # 0.1 nT leaves room for the higher IGRF degrees, 2000x below the hmc5883l's 200 nT noise
    assert err_nT < 0.1, f"interpolated field off by {err_nT:.3f} nT"
    assert err_nT > 1e-6          # the grid path ran (the direct one would agree to rounding)
    # a 1 s grid that skipped the interpolation would still pass; a 60 s grid must not: the error
    # grows as h^2 (3600 x 0.03 nT ~ 100 nT), which the test resolves
    coarse = np.abs(field.orbit_field_eci_T(orbit, t, grid_s=60.0) - direct).max() * 1e9
    assert coarse > 10.0


def test_orbit_field_across_utc_midnight_within_the_day_step():
    orbit = field.circular_orbit_tle(500.0, 97.4, epoch_t_ns=T0_NS)
    t = _orbit_stamps(T0_NS - 300 * 10**9, 600)                # 5 min either side of 2026-06-01T00:00Z
    r, _ = field.orbit_eci(orbit, t)
    err_nT = np.abs(field.orbit_field_eci_T(orbit, t) - field.field_eci_T(t, r)).max() * 1e9
    # ppigrf is evaluated per UTC day (< 0.6 nT/day secular variation): the grid interval across
    # midnight mixes the two days' coefficients, so the error may reach that step but not 1 nT
    assert err_nT < 1.0


def test_field_at_a_fixed_site_is_one_evaluation_broadcast_exactly():
    t = T0_NS + np.arange(6000, dtype=np.int64) * 100_000_000      # 10 min at 10 Hz
    b = field.field_ned_nT(52.5, 13.3, 80.0, t)
    one = field.field_ned_nT(52.5, 13.3, 80.0, t[:1])[0]
    np.testing.assert_array_equal(b, np.broadcast_to(one, b.shape))    # the same numbers, not close ones
    # a moving point is still evaluated point by point
    moving = field.field_ned_nT(np.linspace(52.0, 53.0, 50), 13.3, 80.0, t[:50])
    assert np.ptp(moving[:, 2]) > 100.0     # ~1 deg of latitude changes the down component by > 100 nT


def test_gnss_track_field_on_a_1s_grid_matches_direct_evaluation():
    from fusion.types import GnssTrack
    orbit = field.circular_orbit_tle(500.0, 97.4, epoch_t_ns=T0_NS)
    fix_t = T0_NS + np.arange(0, 1201, dtype=np.int64) * 10**9         # 20 min of 1 Hz fixes (the simulator's)
    r_eci, _ = field.orbit_eci(orbit, fix_t)
    r_ecef = np.einsum("nji,nj->ni", frames.R_eci_ecef(fix_t), r_eci)
    lat, lon, alt = frames.ecef_to_geodetic(r_ecef)
    meas = Measurements(gyro_t_ns=fix_t, omega_body_rad_s=np.zeros((len(fix_t), 3)), mag_t_ns=fix_t,
                        b_body_T=np.zeros((len(fix_t), 3)), gnss=GnssTrack(fix_t, lat, lon, alt))
    t = _orbit_stamps(T0_NS, 1200)
    got = field.reference_field_T(meas, "eci", t)
    direct = field._reference_field_T(meas, "eci", t)        # every stamp through ppigrf
    err_nT = np.abs(got - direct).max() * 1e9
    # orbit_field_eci_T's 0.03 nT plus the fixes' velocity kinks (reference_field_T: 0.03 nT): < 0.1 nT
    assert 1e-6 < err_nT < 0.1, f"{err_nT:.4f} nT"


def _count_ppigrf_calls(monkeypatch) -> list:
    calls = []
    real = field._ppigrf()

    class Counting:
        def igrf(self, *a, **k):
            calls.append(len(np.atleast_1d(a[0])))
            return real.igrf(*a, **k)

        def igrf_gc(self, *a, **k):
            calls.append(len(np.atleast_1d(a[0])))
            return real.igrf_gc(*a, **k)
    monkeypatch.setattr(field, "_ppigrf", lambda: Counting())
    return calls


def test_orbit_field_grid_is_cached_and_a_nested_request_is_bit_for_bit(monkeypatch):
    orbit = field.circular_orbit_tle(520.0, 51.6, epoch_t_ns=T0_NS + 7 * 10**9)   # a TLE no other test uses
    monkeypatch.setattr(field, "_grid_cache", type(field._grid_cache)())
    calls = _count_ppigrf_calls(monkeypatch)
    t = _orbit_stamps(T0_NS + 10 * 10**9, 600)
    whole = field.orbit_field_eci_T(orbit, t)
    assert len(calls) == 1                             # one ppigrf call on the 1 s grid
    inner = t[(t > t[0] + 100 * 10**9) & (t < t[-1] - 50 * 10**9)]     # a nested set, as build_problem asks
    got = field.orbit_field_eci_T(orbit, inner)
    assert len(calls) == 1                             # served from the cached grid
    monkeypatch.setattr(field, "_grid_cache", type(field._grid_cache)())
    fresh = field.orbit_field_eci_T(orbit, inner)
    assert len(calls) == 2
    # a fresh evaluation on the shorter grid: the same numbers but for BLAS summation order in ppigrf
    # (a 1e-16 relative rounding); the cached slice is exactly the whole evaluation's
    np.testing.assert_allclose(got, fresh, rtol=1e-14, atol=0)
    np.testing.assert_array_equal(got, whole[np.isin(t, inner)])
    # another orbit (another key) is not served from this one's grid
    other = field.circular_orbit_tle(520.0, 51.6, epoch_t_ns=T0_NS + 8 * 10**9)
    field.orbit_field_eci_T(other, inner)
    assert len(calls) == 3


def test_site_field_is_evaluated_once_per_site_and_day(monkeypatch):
    field._point_ned_nT.cache_clear()
    calls = _count_ppigrf_calls(monkeypatch)
    t = T0_NS + np.arange(600, dtype=np.int64) * 100_000_000
    meas = Measurements(gyro_t_ns=t, omega_body_rad_s=np.zeros((len(t), 3)), mag_t_ns=t,
                        b_body_T=np.zeros((len(t), 3)), site=Site(47.1, 8.5, 440.0))
    a = field.reference_field_T(meas, "ned", t)
    b = field.reference_field_T(meas, "ned", t[5:-3])              # the estimator's subset, as on a ground log
    assert len(calls) == 1
    np.testing.assert_array_equal(b, a[5:-3])
    field.reference_field_T(meas, "ned", t + 86_400 * 10**9)       # the next UTC day: its own coefficients
    assert len(calls) == 2
