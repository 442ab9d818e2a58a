"""The ``orbit`` scenario as one generator of consecutive blocks: ``orbit_blocks(cfg)``.

``simulate('orbit', ...)`` is the concatenation of these blocks (``orbit_measurements``), and the live
engine's simulated stream (``fusion.live.sources.OrbitStream``) iterates the same generator without an
end, so the two cannot drift apart. Every piece of state is carried from block to block, never
restarted:

- the rigid body: one DOP853 integration stepped forward as the blocks ask (``dynamics.RigidBodyStepper``);
- the gravity-gradient torque's orbit positions: sgp4 knots every ``ORBIT_KNOT_STEP_S`` on one absolute
  grid, computed ahead in chunks (``_OrbitKnots``);
- the gyro: ``sensor_models.GyroModel`` (bias random walk, low-pass state, one random stream);
- the magnetometer: one random stream, drawn in sample order.

Block k covers the stamps [k block_s, (k + 1) block_s) (seconds since ``cfg.start_t_ns``) on the
simulator's grid start + round(j * 1e9 / rate). A finite run (``endless=False``) ends with the block
holding the run's last sample (``cfg.duration_s`` inclusive, as ``simulate`` always had). Truth bias at
a truth epoch is the linear interpolation of the gyro's true bias between the gyro samples around it;
at a block's end the gyro model draws the next block's first sample ahead, so the interpolation does
not depend on where blocks are cut. Each block also carries the truth at its end stamp (the live
engine interpolates truth up to there).

Memory: one block at a time (the integrator keeps only the steps not yet passed).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np

from fusion import field, frames
from fusion.errors import ConfigError
from fusion.simulate import dynamics as dyn
from fusion.simulate.sensor_models import GyroModel, mag_measure, random_streams
from fusion.types import GnssTrack, Measurements, Truth
from fusion.units import DEG2RAD, NS_PER_S

# 3U CubeSat, 4 kg, 10 x 10 x 34 cm: a uniform box gives diag(0.042, 0.042, 0.0067); mass concentrated
# near the long axis (batteries, boards) brings the transverse moments to ~0.033. Small products of
# inertia make the tumble generic (no symmetry, principal axes off the body axes).
CUBESAT_3U = dyn.RigidBody(inertia_body_kg_m2=np.array([[0.0335, 0.0004, -0.0002],
                                                        [0.0004, 0.0318, 0.0003],
                                                        [-0.0002, 0.0003, 0.0071]]), mass_kg=4.0)
TUMBLE_RATE_RANGE_DEG_S = (3.0, 5.0)        # initial tumble magnitude, uniform
ORBIT_KNOT_STEP_S = 10.0                    # sgp4 samples for the gravity-gradient torque (Hermite)
GNSS_RATE_HZ = 1.0
DEFAULT_BLOCK_S = 60.0
_KNOT_CHUNK = 64                            # sgp4 knots computed per call (640 s of orbit)


@dataclass
class OrbitBlock:
    """One block of the simulated orbit: measurements, truth and the GNSS track over [t_start, t_end)."""

    t_start_ns: int
    t_end_ns: int
    gyro_t_ns: np.ndarray                   # (N,)
    omega_body_rad_s: np.ndarray            # (N, 3) measured
    gyro_bias_body_rad_s: np.ndarray        # (N, 3) true bias at the gyro samples
    mag_t_ns: np.ndarray                    # (M,)
    b_body_T: np.ndarray                    # (M, 3) measured
    gnss_t_ns: np.ndarray                   # (G,)
    gnss_lat_deg: np.ndarray
    gnss_lon_deg: np.ndarray
    gnss_alt_m: np.ndarray
    truth_t_ns: np.ndarray                  # (T,) truth epochs
    truth_q_ref_body_wxyz: np.ndarray       # (T, 4)
    truth_omega_body_rad_s: np.ndarray      # (T, 3)
    truth_bias_body_rad_s: np.ndarray       # (T, 3)
    truth_b_ref_T: np.ndarray               # (T, 3) eci
    end_q_ref_body_wxyz: np.ndarray         # (4,) truth at t_end_ns
    end_bias_body_rad_s: np.ndarray         # (3,) truth bias at t_end_ns
    gyro_saturated: int
    mag_saturated: int
    integrator_steps: int                   # DOP853 steps taken so far (cumulative)
    gyro_lowpass_delay_s: float


class _OrbitKnots:
    """Orbit position r_eci(t) (m) for the torque: cubic Hermite between sgp4 knots at j * step_s
    (``dynamics.HermitePosition``'s interpolation, 0.3 mm error at 500 km), knots computed ahead in
    chunks on one absolute grid, so a knot's value never depends on which block asked for it."""

    def __init__(self, tle, start_t_ns: int, step_s: float):
        self.tle, self.start_t_ns, self.step_s = tle, int(start_t_ns), float(step_s)
        self._j0 = 0
        self._r = np.zeros((0, 3))
        self._v = np.zeros((0, 3))

    def _ensure(self, j: int) -> None:
        while self._j0 + len(self._r) <= j:
            j_next = self._j0 + len(self._r)
            knots_s = np.arange(j_next, j_next + _KNOT_CHUNK) * self.step_s
            r, v = field.orbit_eci(self.tle, self.start_t_ns + np.rint(knots_s * 1e9).astype(np.int64))
            self._r, self._v = np.vstack([self._r, r]), np.vstack([self._v, v])

    def forget_before(self, t_s: float) -> None:
        j = int(math.floor(t_s / self.step_s)) - 1
        if j > self._j0:
            k = min(j - self._j0, len(self._r))
            self._r, self._v, self._j0 = self._r[k:], self._v[k:], self._j0 + k

    def __call__(self, t_s: float) -> np.ndarray:
        u = t_s / self.step_s
        i = max(int(math.floor(u)), 0)
        self._ensure(i + 1)
        k = i - self._j0
        return dyn.hermite_point(self._r[k], self._v[k], self._r[k + 1], self._v[k + 1], u - i, self.step_s)


def grid_ns(start_t_ns: int, j0: int, j1: int, rate_hz: float) -> np.ndarray:
    """Stamps start + round(j * 1e9 / rate) for j in [j0, j1) (``scenarios.sample_times_ns``'s grid)."""
    j = np.arange(j0, j1, dtype=np.int64)
    return np.int64(start_t_ns) + np.rint(j * (NS_PER_S / rate_hz)).astype(np.int64)


def first_index(t_s: float, rate_hz: float) -> int:
    """The first grid index at or after t_s."""
    return int(math.ceil(t_s * rate_hz - 1e-9))


def _count(duration_s: float, rate_hz: float) -> int:
    """Samples in [0, duration] inclusive."""
    return int(math.floor(duration_s * rate_hz + 1e-9)) + 1


def orbit_blocks(cfg, block_s: float = DEFAULT_BLOCK_S, *,
                 endless: bool = False) -> Iterator[OrbitBlock]:
    """The orbit scenario of ``cfg`` (a ``scenarios.ScenarioConfig`` from ``scenario_config('orbit', ...)``;
    not imported here: scenarios imports this module) in blocks of
    ``block_s`` seconds (module docstring); ``endless`` ignores ``cfg.duration_s``."""
    if cfg.scenario != "orbit":
        raise ConfigError(f"orbit_blocks: expected an 'orbit' scenario configuration, got {cfg.scenario!r}")
    if not (block_s > 0 and math.isfinite(block_s)):
        raise ConfigError(f"block_s: expected a positive number of seconds, got {block_s!r}")
    rngs = random_streams(cfg.seed)
    q0 = dyn.random_quat_wxyz(rngs.init)
    axis = dyn.random_unit_vector(rngs.init)
    w0 = axis * rngs.init.uniform(*TUMBLE_RATE_RANGE_DEG_S) * DEG2RAD
    knots = _OrbitKnots(cfg.tle, cfg.start_t_ns, ORBIT_KNOT_STEP_S) if cfg.gravity_gradient else None
    torque = dyn.GravityGradientTorque(CUBESAT_3U, knots) if knots is not None else None
    body = dyn.RigidBodyStepper(CUBESAT_3U, q0, w0, torque=torque)
    gyro = GyroModel(cfg.gyro_profile, cfg.gyro_rate_hz, rngs.gyro)
    start = cfg.start_t_ns
    rates = {"gyro": cfg.gyro_rate_hz, "mag": cfg.mag_rate_hz, "truth": cfg.truth_rate_hz, "gnss": GNSS_RATE_HZ}
    counts = {k: _count(cfg.duration_s, r) for k, r in rates.items()}
    t_last_s = max((counts[k] - 1) / rates[k] for k in ("gyro", "mag", "truth"))
    prev_bias: Optional[tuple[int, np.ndarray]] = None        # the last gyro sample of the block before

    def ts(t_ns):
        return (t_ns - start) * 1e-9

    i = 0
    while endless or i * block_s <= t_last_s + 1e-9:
        a_s, b_s = i * block_s, (i + 1) * block_s
        idx = {}
        for k, r in rates.items():
            j0, j1 = first_index(a_s, r), first_index(b_s, r)
            if not endless:
                j0, j1 = min(j0, counts[k]), min(j1, counts[k])
            idx[k] = (j0, j1)
        gyro_t = grid_ns(start, *idx["gyro"], cfg.gyro_rate_hz)
        mag_t = grid_ns(start, *idx["mag"], cfg.mag_rate_hz)
        truth_t = grid_ns(start, *idx["truth"], cfg.truth_rate_hz)
        gnss_t = grid_ns(start, *idx["gnss"], GNSS_RATE_HZ)
        t_end_ns = start + int(round(b_s * 1e9))
        last = not endless and (i + 1) * block_s > t_last_s + 1e-9
        if last:        # a finite run's last block ends just past its last sample (the run is inclusive)
            t_end_ns = start + int(round(t_last_s * 1e9)) + 1

        # gyro; then the next block's first gyro sample drawn ahead, for the truth bias up to t_end
        g = gyro.measure(gyro_t, body.omega_body_rad_s(ts(gyro_t)))
        next_t = grid_ns(start, idx["gyro"][1], idx["gyro"][1] + 1, cfg.gyro_rate_hz)
        next_bias = gyro.bias_at(next_t)
        bt = [gyro_t, next_t]
        bb = [g.bias_body_rad_s, next_bias]
        if prev_bias is not None:
            bt.insert(0, np.array([prev_bias[0]], dtype=np.int64))
            bb.insert(0, prev_bias[1][None, :])
        bias_t, bias_b = np.concatenate(bt), np.vstack(bb)
        if len(gyro_t):
            prev_bias = (int(gyro_t[-1]), g.bias_body_rad_s[-1].copy())

        def bias_truth(t_ns):
            tq = (t_ns - start).astype(float)
            tg = (bias_t - start).astype(float)
            return np.stack([np.interp(tq, tg, bias_b[:, j]) for j in range(3)], axis=-1)

        # magnetometer: IGRF along the sgp4 orbit, in body axes
        q_mag = body.q_ref_body_wxyz(ts(mag_t))
        b_ref_mag_T = field.field_eci_T(mag_t, field.orbit_eci(cfg.tle, mag_t)[0]) if len(mag_t) else np.zeros((0, 3))
        b_meas_T, n_mag_sat = mag_measure(cfg.mag_profile, dyn.rotate_into_body(q_mag, b_ref_mag_T), rngs.mag)

        # truth
        same_as_mag = len(truth_t) == len(mag_t) and np.array_equal(truth_t, mag_t)
        q_truth = q_mag if same_as_mag else body.q_ref_body_wxyz(ts(truth_t))
        if same_as_mag:
            b_ref_truth_T = b_ref_mag_T
        elif len(truth_t):
            b_ref_truth_T = field.field_eci_T(truth_t, field.orbit_eci(cfg.tle, truth_t)[0])
        else:
            b_ref_truth_T = np.zeros((0, 3))

        # the GNSS track (geodetic, from the sgp4 position)
        if len(gnss_t):
            r_eci_m, _ = field.orbit_eci(cfg.tle, gnss_t)
            lat, lon, alt = frames.ecef_to_geodetic(np.einsum("nji,nj->ni", frames.R_eci_ecef(gnss_t), r_eci_m))
        else:
            lat = lon = alt = np.zeros(0)

        t_end = np.array([t_end_ns], dtype=np.int64)
        yield OrbitBlock(
            t_start_ns=start + int(round(a_s * 1e9)), t_end_ns=t_end_ns,
            gyro_t_ns=gyro_t, omega_body_rad_s=g.omega_body_rad_s, gyro_bias_body_rad_s=g.bias_body_rad_s,
            mag_t_ns=mag_t, b_body_T=b_meas_T,
            gnss_t_ns=gnss_t, gnss_lat_deg=np.asarray(lat), gnss_lon_deg=np.asarray(lon), gnss_alt_m=np.asarray(alt),
            truth_t_ns=truth_t, truth_q_ref_body_wxyz=q_truth,
            truth_omega_body_rad_s=body.omega_body_rad_s(ts(truth_t)),
            truth_bias_body_rad_s=bias_truth(truth_t), truth_b_ref_T=b_ref_truth_T,
            end_q_ref_body_wxyz=body.q_ref_body_wxyz(ts(t_end))[0], end_bias_body_rad_s=bias_truth(t_end)[0],
            gyro_saturated=g.n_saturated, mag_saturated=n_mag_sat, integrator_steps=body.n_steps,
            gyro_lowpass_delay_s=g.lowpass_delay_s)
        body.forget_before(b_s)
        if knots is not None:
            knots.forget_before(b_s)
        i += 1


def orbit_measurements(cfg, block_s: float = DEFAULT_BLOCK_S) -> Measurements:
    """``simulate('orbit', ...)``: the blocks of ``orbit_blocks(cfg, block_s)`` joined into Measurements."""
    blocks = list(orbit_blocks(cfg, block_s))

    def cat(name):
        return np.concatenate([getattr(b, name) for b in blocks])

    truth_t = cat("truth_t_ns")
    truth = Truth(frame="eci", attitude_t_ns=truth_t, q_ref_body_wxyz=cat("truth_q_ref_body_wxyz"),
                  rate_t_ns=truth_t, omega_body_rad_s=cat("truth_omega_body_rad_s"),
                  bias_t_ns=truth_t, gyro_bias_body_rad_s=cat("truth_bias_body_rad_s"),
                  field_t_ns=truth_t, b_ref_T=cat("truth_b_ref_T"))
    gnss = GnssTrack(cat("gnss_t_ns"), cat("gnss_lat_deg"), cat("gnss_lon_deg"), cat("gnss_alt_m"))
    notes = {"scenario": cfg.scenario, "seed": cfg.seed, "integrator_steps": blocks[-1].integrator_steps,
             "gyro_saturated": sum(b.gyro_saturated for b in blocks),
             "gyro_lowpass_delay_s": blocks[-1].gyro_lowpass_delay_s,
             "mag_saturated": sum(b.mag_saturated for b in blocks)}
    sensors = {} if cfg.anonymous else {"gyro": cfg.gyro_profile.name, "mag": cfg.mag_profile.name}
    return Measurements(
        gyro_t_ns=cat("gyro_t_ns"), omega_body_rad_s=cat("omega_body_rad_s"), mag_t_ns=cat("mag_t_ns"),
        b_body_T=cat("b_body_T"), accel_body_m_s2=None, site=cfg.site, orbit=cfg.tle, gnss=gnss, truth=truth,
        source=f"simulate:{cfg.scenario}:seed={cfg.seed}", sensor_profile=sensors, notes=notes)
