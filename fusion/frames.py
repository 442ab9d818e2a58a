"""Frames and their transforms (pure functions named by frames, as pymap3d does; H1, H5).

Frames (README, "Frames and quaternions"):
- ``ecef``: WGS-84 Earth-centred Earth-fixed.
- ``eci``: the true-of-date inertial frame related to ECEF by the GMST rotation alone (the frame of
  SGP4's TEME output; polar motion and the equation of the equinoxes ignored):
  ``r_eci = R_eci_ecef(t) @ r_ecef`` with ``R_eci_ecef = Rz(+GMST)``.
- ``ned`` / ``enu``: local frames at a geodetic point (north-east-down / east-north-up).

``R_a_b`` maps coordinates from frame b into frame a: ``v_a = R_a_b @ v_b``.
Times are int64 nanoseconds since the Unix epoch (UTC; UT1 - UTC < 0.9 s is ignored: 0.9 s of Earth
rotation moves the field direction by < 4e-3 deg).
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from fusion.constants import WGS84_A_M, WGS84_B_M, WGS84_E2

UNIX_EPOCH_JD = 2440587.5
NS_PER_DAY = 86_400_000_000_000

# ENU <-> NED: x_ned = R_NED_ENU @ x_enu (swap x/y, negate z); it is its own inverse.
R_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
R_ENU_NED = R_NED_ENU.T


def julian_date_split(t_ns) -> tuple[np.ndarray, np.ndarray]:
    """(whole JD, fraction) of UTC times, split so that float64 keeps sub-microsecond resolution (H3)."""
    t_ns = np.asarray(t_ns, dtype=np.int64)
    days, rem_ns = np.divmod(t_ns, NS_PER_DAY)
    return UNIX_EPOCH_JD + days.astype(np.float64), rem_ns.astype(np.float64) / NS_PER_DAY


def gmst_rad(t_ns) -> np.ndarray:
    """Greenwich mean sidereal time (IAU-82, the formula sgp4's ``gstime`` uses for TEME), vectorised.

    Written out here because ``sgp4.propagation.gstime`` is scalar-only; a test checks the two agree.
    """
    jd, fr = julian_date_split(t_ns)
    tut1 = ((jd - 2451545.0) + fr) / 36525.0
    temp_s = (-6.2e-6 * tut1**3 + 0.093104 * tut1**2
              + (876600.0 * 3600.0 + 8640184.812866) * tut1 + 67310.54841)
    return np.mod(np.deg2rad(temp_s / 240.0), 2.0 * np.pi)


def _rz(angle_rad: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    out = np.zeros(angle_rad.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def R_eci_ecef(t_ns) -> np.ndarray:
    """(N, 3, 3) rotation taking ECEF coordinates into eci at each time: Rz(GMST)."""
    return _rz(np.atleast_1d(gmst_rad(t_ns)))


def geodetic_to_ecef_m(lat_deg, lon_deg, alt_m) -> np.ndarray:
    """WGS-84 geodetic (deg, deg, m above the ellipsoid) -> ECEF metres, (N, 3)."""
    lat = np.deg2rad(np.atleast_1d(np.asarray(lat_deg, dtype=float)))
    lon = np.deg2rad(np.atleast_1d(np.asarray(lon_deg, dtype=float)))
    alt = np.atleast_1d(np.asarray(alt_m, dtype=float))
    lat, lon, alt = np.broadcast_arrays(lat, lon, alt)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    x = (n + alt) * np.cos(lat) * np.cos(lon)
    y = (n + alt) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + alt) * np.sin(lat)
    return np.stack([x, y, z], axis=-1)


def ecef_to_geodetic(r_ecef_m) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF metres (N, 3) -> WGS-84 (lat_deg, lon_deg, alt_m).

    Bowring's iteration; five passes converge to < 1 micrometre for altitudes from the ground to GEO.
    """
    r = np.atleast_2d(np.asarray(r_ecef_m, dtype=float))
    x, y, z = r[:, 0], r[:, 1], r[:, 2]
    lon = np.arctan2(y, x)
    p = np.hypot(x, y)
    lat = np.arctan2(z, p * (1.0 - WGS84_E2))
    for _ in range(5):
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        alt = np.where(np.abs(np.cos(lat)) > 1e-9, p / np.maximum(np.cos(lat), 1e-300) - n,
                       np.abs(z) - WGS84_B_M)
        lat = np.arctan2(z, p * (1.0 - WGS84_E2 * n / (n + alt)))
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    cos_lat, sin_lat = np.cos(lat), np.sin(lat)
    alt = p * cos_lat + z * sin_lat - WGS84_A_M**2 / n   # numerically stable at any latitude
    return np.rad2deg(lat), np.rad2deg(lon), alt


def R_ecef_ned(lat_deg, lon_deg) -> np.ndarray:
    """(N, 3, 3) rotation taking local NED coordinates at (lat, lon) into ECEF."""
    lat = np.deg2rad(np.atleast_1d(np.asarray(lat_deg, dtype=float)))
    lon = np.deg2rad(np.atleast_1d(np.asarray(lon_deg, dtype=float)))
    lat, lon = np.broadcast_arrays(lat, lon)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    out = np.empty(lat.shape + (3, 3))
    # columns: north, east, down unit vectors in ECEF
    out[..., :, 0] = np.stack([-sl * co, -sl * so, cl], axis=-1)
    out[..., :, 1] = np.stack([-so, co, np.zeros_like(lat)], axis=-1)
    out[..., :, 2] = np.stack([-cl * co, -cl * so, -sl], axis=-1)
    return out


def R_ned_ref(frame: str) -> np.ndarray:
    """Rotation taking coordinates of a local reference frame ('ned' or 'enu') into NED."""
    if frame == "ned":
        return np.eye(3)
    if frame == "enu":
        return R_NED_ENU
    raise ValueError(f"local frame must be 'ned' or 'enu', got {frame!r}")


def quat_multiply_wxyz(p_wxyz: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    """Hamilton product p (x) q of scalar-first quaternions, broadcasting over leading axes."""
    p = np.asarray(p_wxyz, dtype=float)
    q = np.asarray(q_wxyz, dtype=float)
    pw, px, py, pz = np.moveaxis(p, -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw], axis=-1)


def quat_wxyz_to_rotation(q_wxyz) -> Rotation:
    """scipy Rotation from scalar-first quaternions (scipy's own default is xyzw: H4)."""
    q = np.asarray(q_wxyz, dtype=float)
    return Rotation.from_quat(q[..., [1, 2, 3, 0]])


def rotation_to_quat_wxyz(rot: Rotation) -> np.ndarray:
    """Scalar-first quaternions with w >= 0 (a canonical sign) from a scipy Rotation."""
    q = rot.as_quat()[..., [3, 0, 1, 2]]
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_unit_wxyz(q: np.ndarray) -> np.ndarray:
    """Quaternions (N, 4) scaled to unit norm."""
    return q / np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]


def quat_conj_wxyz(q: np.ndarray) -> np.ndarray:
    """Conjugates (N, 4): of a unit quaternion, its inverse."""
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_log_wxyz(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3) of unit quaternions: the shortest rotation (angle <= pi), as scipy's as_rotvec."""
    q = np.where(q[:, :1] < 0.0, -q, q)
    v = q[:, 1:]
    s = np.sqrt(np.einsum("ij,ij->i", v, v))
    angle = 2.0 * np.arctan2(s, q[:, 0])
    # angle / s -> 2 / w as s -> 0 (atan2(s, w) ~ s / w): no division by zero at the identity
    # (w = 0, a half turn, has s = 1: the where keeps 2 / 0 out of the result and errstate out of the warnings)
    with np.errstate(divide="ignore"):
        scale = np.where(s > 0.0, angle / np.where(s > 0.0, s, 1.0), 2.0 / q[:, 0])
    return v * scale[:, None]


def quat_exp_wxyz(v: np.ndarray) -> np.ndarray:
    """Unit quaternions of rotation vectors (N, 3)."""
    angle = np.sqrt(np.einsum("ij,ij->i", v, v))
    # sin(angle / 2) / angle = sinc(angle / 2pi) / 2 (numpy's sinc is sin(pi x) / (pi x), 1 at 0)
    return np.concatenate([np.cos(0.5 * angle)[:, None], v * (0.5 * np.sinc(angle / (2.0 * math.pi)))[:, None]],
                          axis=1)


def skew(v) -> np.ndarray:
    """Cross-product matrix: skew(a) @ b == np.cross(a, b)."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def cone_angle_deg(v: np.ndarray) -> float:
    """Full angle (deg) of the smallest cone about the mean direction that holds every vector of v
    (N, 3): how far a direction swept. 360 when the directions average out."""
    u = v / np.linalg.norm(v, axis=1, keepdims=True)
    m = u.mean(axis=0)
    if np.linalg.norm(m) < 1e-6:
        return 360.0
    m /= np.linalg.norm(m)
    return float(min(2.0 * np.degrees(np.max(np.arccos(np.clip(u @ m, -1.0, 1.0)))), 360.0))


def parse_site(text: str):
    """A ``LAT,LON,ALT_M`` text (degrees, degrees, metres) as a ``fusion.types.Site``."""
    from fusion.errors import ConfigError
    from fusion.types import Site
    parts = text.split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"--site: expected LAT,LON,ALT_M (degrees, degrees, metres), got {text!r}") from None
    return Site(lat, lon, alt)
