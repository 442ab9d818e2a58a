"""Scenarios: truth trajectories (``dynamics``) + sensor models (``sensor_models``) -> ``Measurements``.

``simulate(scenario, ...)`` returns a ``fusion.types.Measurements`` with ``truth`` filled. Scenarios:

- ``orbit``: a 3U CubeSat (4 kg, generic non-diagonal inertia) tumbling at 3-5 deg/s about a random
  axis, from a random attitude, on a 500 km circular 97.4 deg orbit (or ``tle=``); Euler's equations
  with the gravity-gradient torque (``gravity_gradient=False`` for torque-free); IGRF-14 along the
  sgp4 orbit in ``eci``; a 1 Hz GNSS track (geodetic, from the sgp4 position); ``orbit`` = the TLE.
  Produced in 60 s blocks by ``fusion.simulate.orbit.orbit_blocks`` (the live engine's simulated stream
  iterates the same generator) with every state carried across blocks, so the result does not depend
  on the block length.
- ``lab-static``: the thesis's static drift test: the IMU level and at rest (random heading) at a fixed
  site (default Mexico City), one hour; truth frame ``ned``; field = IGRF NED at the site;
  accelerometer = the reaction to gravity (WGS-84 normal gravity at the site, 9.779 m/s^2 there),
  [0, 0, -g] in a level body.
- ``lab-turn``: the thesis's air-bearing trajectory: 5 s at rest, a smooth 60 deg turn about the vertical
  in 5 s (peak 24 deg/s), rest; 20 s. ``free_platform=True`` instead releases a rigid table (5 kg,
  diag(0.10, 0.10, 0.15) kg m^2, centre of mass 2 mm below the bearing's centre and 0.11 mm off-axis,
  so it rocks like a pendulum: tau = r_cm x m g, thesis eq. 3.31) after the 5 s rest with the yaw rate
  that would turn it 60 deg in 5 s; a free table has no brake, so it keeps turning.
- ``handheld``: a person walking indoors round a corridor loop with a phone, texting, swinging it in
  the hand and carrying it in a pocket in turn (``phases``, default texting 20 s, swinging 15 s, pocket
  15 s, cycled; see ``fusion.simulate.handheld``); truth frame ``enu`` at the site; the accelerometer
  senses the motion's acceleration plus the reaction to gravity; the field at the phone is IGRF at the
  site plus a building's smooth disturbance (a uniform part and four dipoles beside the path) whose
  largest deviation from IGRF on the walked path is ``indoor_field_peak_T`` (default 15 uT), and
  ``/truth/magnetic_field_ref`` is that local field. Phone timing: the gyro (default 200 Hz, BMI160)
  and magnetometer (default 50 Hz, AK09911) sample at jittered instants (std 10 % of a period) with
  occasional dropped samples (0.2 % gyro, 0.5 % magnetometer); the gyro stamps are the true instants,
  the magnetometer's are late by ``mag_time_offset_s`` (default 30 ms: a sample stamped t saw the field
  at t - offset). Truth is sampled at the magnetometer's sampling instants (its stamps minus the offset)
  unless ``truth_rate_hz`` asks for a regular grid. The offset and the gyro's low-pass delay are written
  in the ``truth`` metadata record, which the reader does not put into ``Measurements``.

Earth rotation in the lab scenarios (``earth_rate``, default False): the 'ned' frame is treated as
inertial, as the estimators do. With the default the simulated gyro senses only the motion relative to
NED, so truth omega is the derivative of the truth attitude. With ``earth_rate=True`` the gyro senses
the inertial rate omega_nb + R_body_ned omega_ie_ned (15.04 deg/h, 5.0 deg/h vertical at Mexico City),
truth ``omega_body_rad_s`` includes it (gyro - truth omega - truth bias stays pure noise) and so differs
from the rate of the truth attitude by that term; an estimator that treats ned as inertial will take it
for bias. The MPU6050's bias (~30 deg/h) and noise dwarf it, which is why it is off by default.

Sensor names: ``anonymous=True`` leaves the sensor unnamed: ``Measurements.sensor_profile`` is empty
and the metadata records ``sensor_profile``, ``gyro_profile`` and ``mag_profile`` are not produced, so a
log written from it names no sensor (the data are the same bit for bit).

Time: every series starts at ``start_t_ns`` and sample k is at ``start_t_ns + round(k * 1e9 / rate)``
(int64 ns, H3); the run covers [0, duration] inclusive. Truth is sampled at ``truth_rate_hz`` (default
the magnetometer rate, so truth epochs are the magnetometer epochs).

Randomness: one ``numpy.random.SeedSequence(seed)`` is split into independent streams (initial
conditions, gyro, magnetometer, accelerometer): the same seed gives bit-identical arrays, and changing
the duration or a rate leaves the initial conditions and turn-on bias unchanged.
"""
from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass
from typing import Optional, Union

import numpy as np

from fusion import field, frames
from fusion.errors import ConfigError
from fusion.constants import normal_gravity_m_s2
from fusion.simulate import dynamics as dyn
from fusion.simulate import building
from fusion.simulate import handheld as hh
from fusion.sensors import GyroProfile, MagProfile, get_gyro_profile, get_mag_profile, lowpass_delay_s
from fusion.simulate.orbit import CUBESAT_3U, orbit_measurements  # noqa: F401 (CUBESAT_3U: the scenario's body)
from fusion.simulate.sensor_models import (RandomStreams, accel_measure, gyro_measure, irregular_times_ns, mag_measure,
                                          random_streams)
from fusion.types import Measurements, Orbit, Site, Truth
from fusion.units import DEG2RAD, NS_PER_S

SCENARIOS = ("orbit", "lab-static", "lab-turn", "handheld")

DEFAULT_START_T_NS = 1_780_272_000_000_000_000          # 2026-06-01T00:00:00Z
DEFAULT_DURATION_S = {"orbit": 3600.0, "lab-static": 3600.0, "lab-turn": 20.0, "handheld": 300.0}
# (gyro Hz, magnetometer Hz) and (gyro profile, magnetometer profile) when not given
DEFAULT_RATES_HZ = {"orbit": (100.0, 10.0), "lab-static": (100.0, 10.0), "lab-turn": (100.0, 10.0),
                    "handheld": (200.0, 50.0)}
DEFAULT_PROFILES = {"orbit": ("mpu6050", "hmc5883l"), "lab-static": ("mpu6050", "hmc5883l"),
                    "lab-turn": ("mpu6050", "hmc5883l"), "handheld": ("bmi160", "ak09911")}
HANDHELD_MAG_TIME_OFFSET_S = 0.030          # magnetometer stamped 30 ms late against the gyro
HANDHELD_FIELD_PEAK_T = 15e-6               # largest building disturbance on the path (<= 20 uT)
HANDHELD_GYRO_DROP_PROBABILITY = 0.002
HANDHELD_MAG_DROP_PROBABILITY = 0.005
HANDHELD_JITTER_FRACTION = 0.1              # clock jitter std, fraction of a sample period
MEXICO_CITY = Site(lat_deg=19.43, lon_deg=-99.13, alt_m=2240.0)

DEFAULT_ORBIT_ALT_KM = 500.0
DEFAULT_ORBIT_INC_DEG = 97.4

# Air-bearing table (thesis eq. 3.31): mass, inertia about the bearing's centre of rotation, and the
# centre-of-mass offset from it (body axes; +z = down when level: below the centre -> stable pendulum,
# equilibrium tilt atan(0.11 / 2) = 3.2 deg, rocking period ~ 2 pi sqrt(I / (m g d)) ~ 6 s).
AIR_BEARING_TABLE = dyn.RigidBody(inertia_body_kg_m2=np.diag([0.10, 0.10, 0.15]), mass_kg=5.0)
AIR_BEARING_R_CM_BODY_M = np.array([0.10e-3, -0.05e-3, 2.0e-3])
LAB_TURN_REST_BEFORE_S = 5.0
LAB_TURN_DURATION_S = 5.0
LAB_TURN_YAW_CHANGE_DEG = 60.0
FIELD_GRID_STEP_S = 60.0                    # lab: IGRF at the fixed site on this grid, then linear


@dataclass(frozen=True, eq=False)
class ScenarioConfig:
    """Every resolved parameter of one simulation (defaults filled in, profiles looked up)."""

    scenario: str
    duration_s: float
    seed: int
    gyro_rate_hz: float
    mag_rate_hz: float
    truth_rate_hz: float
    gyro_profile: GyroProfile
    mag_profile: MagProfile
    start_t_ns: int
    tle: Optional[Orbit] = None               # orbit only
    site: Optional[Site] = None               # lab only
    earth_rate: bool = False                  # lab only
    free_platform: bool = False               # lab-turn only
    gravity_gradient: bool = True             # orbit only
    phases: tuple = ()                        # handheld only: ((motion, duration_s), ...), cycled
    mag_time_offset_s: float = 0.0            # handheld only: magnetometer stamp - sampling instant
    indoor_field_peak_T: float = 0.0          # handheld only: max |B - B_IGRF| on the walked path
    anonymous: bool = False                   # name no sensor (no sensor_profile / *_profile records)

    def metadata(self) -> dict[str, dict[str, str]]:
        """Records for the log's metadata: enough to re-run ``simulate`` bit for bit."""
        start_utc = (_dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
                     + _dt.timedelta(microseconds=self.start_t_ns // 1000)).isoformat().replace("+00:00", "Z")
        rec = {"name": self.scenario, "duration_s": repr(self.duration_s), "seed": str(self.seed),
               "gyro_rate_hz": repr(self.gyro_rate_hz), "mag_rate_hz": repr(self.mag_rate_hz),
               "truth_rate_hz": ("mag-sampling-instants" if self.truth_rate_hz is None
                                 else repr(self.truth_rate_hz)),
               "start_t_ns": str(self.start_t_ns), "start_utc": start_utc, "simulator": "fusion.simulate"}
        if self.scenario == "orbit":
            rec.update(tle_line1=self.tle.tle_line1, tle_line2=self.tle.tle_line2,
                       gravity_gradient=str(self.gravity_gradient))
        else:
            rec.update(site_lat_deg=repr(self.site.lat_deg), site_lon_deg=repr(self.site.lon_deg),
                       site_alt_m=repr(self.site.alt_m), earth_rate=str(self.earth_rate))
            if self.scenario == "lab-turn":
                rec.update(free_platform=str(self.free_platform))
            if self.scenario == "handheld":
                rec.update(phases=",".join(f"{k}:{d!r}" for k, d in self.phases),
                           indoor_field_peak_T=repr(self.indoor_field_peak_T))
        out = {"scenario": rec}
        if not self.anonymous:
            out.update({"sensor_profile": {"gyro": self.gyro_profile.name, "mag": self.mag_profile.name},
                        "gyro_profile": self.gyro_profile.as_record(),
                        "mag_profile": self.mag_profile.as_record()})
        if self.scenario == "handheld" or self.anonymous:
            # what an estimator must find out for itself: kept out of Measurements by the reader
            truth = {"frame": "eci" if self.scenario == "orbit" else ("enu" if self.scenario == "handheld" else "ned"),
                     "gyro_lowpass_delay_s": repr(lowpass_delay_s(self.gyro_profile, self.gyro_rate_hz))}
            if self.scenario == "handheld":
                truth["mag_time_offset_s"] = repr(self.mag_time_offset_s)
            out["truth"] = truth
        return out


def _positive(name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected a positive number, got {value!r}") from None
    if not (v > 0.0 and math.isfinite(v)):
        raise ConfigError(f"{name}: expected a positive finite number, got {value!r}")
    return v


def scenario_config(scenario: str, *, duration_s: Optional[float] = None, seed: int = 0,
                    gyro_rate_hz: Optional[float] = None, mag_rate_hz: Optional[float] = None,
                    gyro_profile: Union[str, GyroProfile, None] = None,
                    mag_profile: Union[str, MagProfile, None] = None,
                    tle: Optional[Orbit] = None, site: Optional[Site] = None,
                    start_t_ns: int = DEFAULT_START_T_NS, truth_rate_hz: Optional[float] = None,
                    earth_rate: Optional[bool] = None, free_platform: Optional[bool] = None,
                    gravity_gradient: Optional[bool] = None, phases=None,
                    mag_time_offset_s: Optional[float] = None, indoor_field_peak_T: Optional[float] = None,
                    anonymous: bool = False) -> ScenarioConfig:
    """Validate the arguments of ``simulate`` and fill in the scenario's defaults.

    Options that do not apply to the scenario (``tle`` / ``gravity_gradient`` off-orbit, ``site`` /
    ``earth_rate`` in orbit, ``free_platform`` outside lab-turn, ``phases`` / ``mag_time_offset_s`` /
    ``indoor_field_peak_T`` outside handheld) raise ConfigError rather than being silently ignored.
    """
    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r}; choose one of {list(SCENARIOS)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: expected a non-negative integer, got {seed!r}")
    duration = DEFAULT_DURATION_S[scenario] if duration_s is None else _positive("duration_s", duration_s)
    gyro_rate = _positive("gyro_rate_hz", DEFAULT_RATES_HZ[scenario][0] if gyro_rate_hz is None else gyro_rate_hz)
    mag_rate = _positive("mag_rate_hz", DEFAULT_RATES_HZ[scenario][1] if mag_rate_hz is None else mag_rate_hz)
    if truth_rate_hz is not None:
        truth_rate = _positive("truth_rate_hz", truth_rate_hz)
    else:
        truth_rate = None if scenario == "handheld" else mag_rate     # handheld: the mag's sampling instants
    for nm, rate in (("gyro_rate_hz", gyro_rate), ("mag_rate_hz", mag_rate), ("truth_rate_hz", truth_rate)):
        if rate is None:
            continue
        if rate > 1e6:
            raise ConfigError(f"{nm}: expected at most 1 MHz (distinct integer-ns times), got {rate}")
        if duration * rate < 1.0:
            raise ConfigError(f"{nm}: a {duration} s run at {rate} Hz has fewer than 2 samples")
    if isinstance(start_t_ns, bool) or not isinstance(start_t_ns, (int, np.integer)):
        raise ConfigError(f"start_t_ns: expected an integer (ns since the Unix epoch, UTC), got {start_t_ns!r}")
    gyro = get_gyro_profile(DEFAULT_PROFILES[scenario][0] if gyro_profile is None else gyro_profile)
    mag = get_mag_profile(DEFAULT_PROFILES[scenario][1] if mag_profile is None else mag_profile)

    def not_for(name, value, allowed):
        if value is not None and scenario not in allowed:
            raise ConfigError(f"option {name}={value!r} does not apply to scenario {scenario!r} "
                              f"(only to {', '.join(allowed)})")

    not_for("tle", tle, ("orbit",))
    not_for("gravity_gradient", gravity_gradient, ("orbit",))
    not_for("site", site, ("lab-static", "lab-turn", "handheld"))
    not_for("earth_rate", earth_rate, ("lab-static", "lab-turn", "handheld"))
    not_for("free_platform", free_platform, ("lab-turn",))
    not_for("phases", phases, ("handheld",))
    not_for("mag_time_offset_s", mag_time_offset_s, ("handheld",))
    not_for("indoor_field_peak_T", indoor_field_peak_T, ("handheld",))
    extra = {}
    if scenario == "handheld":
        peak = HANDHELD_FIELD_PEAK_T if indoor_field_peak_T is None else indoor_field_peak_T
        if isinstance(peak, bool) or not isinstance(peak, (int, float, np.floating)) or not (0.0 <= peak < 1e-3):
            raise ConfigError(f"indoor_field_peak_T: expected tesla in [0, 1e-3), got {indoor_field_peak_T!r}")
        extra = dict(phases=hh.check_phases(hh.DEFAULT_PHASES if phases is None else phases),
                     mag_time_offset_s=hh.check_offset_s(
                         "mag_time_offset_s",
                         HANDHELD_MAG_TIME_OFFSET_S if mag_time_offset_s is None else mag_time_offset_s),
                     indoor_field_peak_T=float(peak))
    if tle is not None and not isinstance(tle, Orbit):
        raise ConfigError(f"tle: expected a fusion.types.Orbit, got {type(tle).__name__}")
    if site is not None and not isinstance(site, Site):
        raise ConfigError(f"site: expected a fusion.types.Site, got {type(site).__name__}")
    if scenario == "orbit" and tle is None:
        tle = field.circular_orbit_tle(DEFAULT_ORBIT_ALT_KM, DEFAULT_ORBIT_INC_DEG, epoch_t_ns=int(start_t_ns))
    if scenario != "orbit" and site is None:
        site = MEXICO_CITY
    return ScenarioConfig(scenario=scenario, duration_s=duration, seed=int(seed), gyro_rate_hz=gyro_rate,
                          mag_rate_hz=mag_rate, truth_rate_hz=truth_rate, gyro_profile=gyro,
                          mag_profile=mag, start_t_ns=int(start_t_ns), tle=tle, site=site,
                          earth_rate=bool(earth_rate), free_platform=bool(free_platform),
                          gravity_gradient=True if gravity_gradient is None else bool(gravity_gradient),
                          anonymous=bool(anonymous), **extra)


def simulate(scenario: str, **options) -> Measurements:
    """Simulate ``scenario`` (one of ``SCENARIOS``) and return Measurements with truth. ``options`` are
    those of ``scenario_config`` (duration_s, seed, gyro_rate_hz, mag_rate_hz, gyro_profile,
    mag_profile, tle, site, start_t_ns, truth_rate_hz, earth_rate, free_platform, gravity_gradient,
    phases, mag_time_offset_s, indoor_field_peak_T, anonymous).

    Defaults: duration 3600 s (lab-turn 20 s, handheld 300 s); gyro 100 Hz, magnetometer 10 Hz
    (handheld 200 / 50 Hz), truth at the magnetometer epochs; MPU6050 + HMC5883L profiles (handheld
    BMI160 + AK09911); start 2026-06-01T00:00:00Z; orbit 500 km circular, 97.4 deg; site Mexico City.
    See the module docstring for each scenario and option.
    """
    return run_scenario(scenario_config(scenario, **options))


def scenario_metadata(scenario: Union[str, ScenarioConfig], **options) -> dict[str, dict[str, str]]:
    """The metadata records of the simulation ``simulate`` would run with the same arguments:
    ``{'scenario': {...}, 'sensor_profile': {'gyro': name, 'mag': name}, 'gyro_profile': {...},
    'mag_profile': {...}}`` (all values strings), plus ``truth`` for handheld or anonymous runs; an
    anonymous run has no ``sensor_profile`` / ``gyro_profile`` / ``mag_profile``. A ScenarioConfig may
    be passed instead."""
    if isinstance(scenario, ScenarioConfig):
        return scenario.metadata()
    return scenario_config(scenario, **options).metadata()


# ----------------------------------------------------------------------------- the runner

def sample_times_ns(start_t_ns: int, duration_s: float, rate_hz: float) -> np.ndarray:
    """start + round(k * 1e9 / rate) for k = 0 .. floor(duration * rate), int64 (H3)."""
    n = int(math.floor(duration_s * rate_hz + 1e-9)) + 1
    k = np.arange(n, dtype=np.int64)
    return np.int64(start_t_ns) + np.rint(k * (NS_PER_S / rate_hz)).astype(np.int64)


_rotate_into_body = dyn.rotate_into_body


def _lab_field_ned_T(site: Site, t_ns: np.ndarray) -> np.ndarray:
    """IGRF NED at a fixed site on a 60 s grid, linearly interpolated: the field there changes only by
    secular variation (< 200 nT/yr = 4e-4 nT/min), so this is exact to far below a nanotesla."""
    t0 = int(t_ns[0])
    span_s = (int(t_ns[-1]) - t0) * 1e-9
    n_grid = int(math.ceil(span_s / FIELD_GRID_STEP_S)) + 1
    grid_ns = t0 + np.rint(np.linspace(0.0, span_s, max(n_grid, 2)) * 1e9).astype(np.int64)
    b_grid = field.field_ned_nT(site.lat_deg, site.lon_deg, site.alt_m, grid_ns) * 1e-9
    tq = (t_ns - t0).astype(float)
    tg = (grid_ns - t0).astype(float)
    return np.stack([np.interp(tq, tg, b_grid[:, i]) for i in range(3)], axis=-1)


def run_scenario(cfg: ScenarioConfig) -> Measurements:
    """Run one resolved ScenarioConfig."""
    if cfg.scenario == "orbit":           # one generator of blocks, shared with the live stream
        return orbit_measurements(cfg)
    rngs = random_streams(cfg.seed)
    if cfg.scenario == "handheld":
        return _run_handheld(cfg, rngs)
    gyro_t = sample_times_ns(cfg.start_t_ns, cfg.duration_s, cfg.gyro_rate_hz)
    mag_t = sample_times_ns(cfg.start_t_ns, cfg.duration_s, cfg.mag_rate_hz)
    truth_t = sample_times_ns(cfg.start_t_ns, cfg.duration_s, cfg.truth_rate_hz)
    t_end_s = max(int(t[-1]) - cfg.start_t_ns for t in (gyro_t, mag_t, truth_t)) * 1e-9

    def ts(t_ns):
        return (t_ns - cfg.start_t_ns) * 1e-9

    notes: dict = {"scenario": cfg.scenario, "seed": cfg.seed}
    gnss = None
    # the lab scenarios (the orbit: fusion.simulate.orbit, above)
    frame = "ned"
    site = cfg.site
    heading = rngs.init.uniform(0.0, 2.0 * np.pi)
    q0 = dyn.quat_about_z_wxyz(heading)[0]           # level, random heading
    if cfg.scenario == "lab-static":
        traj = dyn.ConstantAttitude(q0)
    elif not cfg.free_platform:
        traj = dyn.YawTurn(q0, LAB_TURN_YAW_CHANGE_DEG * DEG2RAD, LAB_TURN_REST_BEFORE_S, LAB_TURN_DURATION_S)
    elif t_end_s <= LAB_TURN_REST_BEFORE_S:
        traj = dyn.ConstantAttitude(q0)
    else:
        g_ned = np.array([0.0, 0.0, normal_gravity_m_s2(site.lat_deg, site.alt_m)])
        torque = dyn.PendulumTorque(AIR_BEARING_TABLE.mass_kg, AIR_BEARING_R_CM_BODY_M, g_ned)
        w_release = np.array([0.0, 0.0, LAB_TURN_YAW_CHANGE_DEG * DEG2RAD / LAB_TURN_DURATION_S])
        traj = dyn.propagate_rigid_body(AIR_BEARING_TABLE, q0, w_release, t_end_s, torque=torque,
                                        t_start_s=LAB_TURN_REST_BEFORE_S, held_before_start=True)
        notes["integrator_steps"] = traj.n_steps
    omega_ie_ned = dyn.earth_rate_ned_rad_s(site.lat_deg)

    def b_ref_T(t_ns):
        return _lab_field_ned_T(site, t_ns)

    def sensed_extra(t_ns, q):
        if not cfg.earth_rate:
            return 0.0
        return _rotate_into_body(q, np.broadcast_to(omega_ie_ned, (len(t_ns), 3)))

    # the IMU sits at the bearing's centre of rotation: it feels only the reaction to gravity
    g = normal_gravity_m_s2(site.lat_deg, site.alt_m)
    q_at_gyro = traj.q_ref_body_wxyz(ts(gyro_t))
    f_body = _rotate_into_body(q_at_gyro, np.broadcast_to([0.0, 0.0, -g], (len(gyro_t), 3)))
    accel = accel_measure(cfg.gyro_profile, gyro_t, f_body, rngs.accel)
    notes["gravity_m_s2"] = g
    notes["earth_rate_sensed"] = cfg.earth_rate

    # gyro
    omega_sensed = traj.omega_body_rad_s(ts(gyro_t)) + sensed_extra(gyro_t, q_at_gyro)
    gyro = gyro_measure(cfg.gyro_profile, gyro_t, omega_sensed, rngs.gyro)
    notes["gyro_saturated"] = gyro.n_saturated
    notes["gyro_lowpass_delay_s"] = gyro.lowpass_delay_s

    # magnetometer
    q_mag = traj.q_ref_body_wxyz(ts(mag_t))
    b_ref_mag_T = b_ref_T(mag_t)
    b_meas_T, n_mag_sat = mag_measure(cfg.mag_profile, _rotate_into_body(q_mag, b_ref_mag_T), rngs.mag)
    notes["mag_saturated"] = n_mag_sat

    # truth
    same_as_mag = len(truth_t) == len(mag_t) and np.array_equal(truth_t, mag_t)
    q_truth = q_mag if same_as_mag else traj.q_ref_body_wxyz(ts(truth_t))
    b_ref_truth_T = b_ref_mag_T if same_as_mag else b_ref_T(truth_t)
    omega_truth = traj.omega_body_rad_s(ts(truth_t)) + sensed_extra(truth_t, q_truth)
    tg = (gyro_t - cfg.start_t_ns).astype(float)
    tq = (truth_t - cfg.start_t_ns).astype(float)
    bias_truth = np.stack([np.interp(tq, tg, gyro.bias_body_rad_s[:, i]) for i in range(3)], axis=-1)
    truth = Truth(frame=frame, attitude_t_ns=truth_t, q_ref_body_wxyz=q_truth,
                  rate_t_ns=truth_t, omega_body_rad_s=omega_truth,
                  bias_t_ns=truth_t, gyro_bias_body_rad_s=bias_truth,
                  field_t_ns=truth_t, b_ref_T=b_ref_truth_T)

    return Measurements(
        gyro_t_ns=gyro_t, omega_body_rad_s=gyro.omega_body_rad_s, mag_t_ns=mag_t, b_body_T=b_meas_T,
        accel_body_m_s2=accel, site=cfg.site, orbit=cfg.tle, gnss=gnss, truth=truth,
        source=f"simulate:{cfg.scenario}:seed={cfg.seed}", sensor_profile=_sensor_names(cfg), notes=notes)


def _sensor_names(cfg: ScenarioConfig) -> dict:
    return {} if cfg.anonymous else {"gyro": cfg.gyro_profile.name, "mag": cfg.mag_profile.name}


def _run_handheld(cfg: ScenarioConfig, rngs: RandomStreams) -> Measurements:
    """The walking phone (module docstring; ``fusion.simulate.handheld``). Random draws: the initial
    heading, the gait phases, the two clocks and the building's field from four children of the
    ``init`` stream; gyro, magnetometer and accelerometer noise from their own streams."""
    rng_motion, rng_gyro_clock, rng_mag_clock, rng_field = rngs.init.spawn(4)
    gyro_t = irregular_times_ns(cfg.start_t_ns, cfg.duration_s, cfg.gyro_rate_hz, rng_gyro_clock,
                                   jitter_fraction=HANDHELD_JITTER_FRACTION,
                                   drop_probability=HANDHELD_GYRO_DROP_PROBABILITY)
    mag_sample_t = irregular_times_ns(cfg.start_t_ns, cfg.duration_s, cfg.mag_rate_hz, rng_mag_clock,
                                         jitter_fraction=HANDHELD_JITTER_FRACTION,
                                         drop_probability=HANDHELD_MAG_DROP_PROBABILITY)
    offset_ns = int(round(cfg.mag_time_offset_s * 1e9))
    mag_t = mag_sample_t + np.int64(offset_ns)
    truth_t = (mag_sample_t if cfg.truth_rate_hz is None
               else sample_times_ns(cfg.start_t_ns, cfg.duration_s, cfg.truth_rate_hz))

    def ts(t_ns):
        return (t_ns - cfg.start_t_ns) * 1e-9

    t_end_s = max(int(t[-1]) - cfg.start_t_ns for t in (gyro_t, mag_sample_t, truth_t)) * 1e-9
    traj = hh.HandheldTrajectory(cfg.phases, max(t_end_s, 1e-3), rng_motion.uniform(0.0, 2.0 * np.pi),
                                 rng_motion.uniform(0.0, 2.0 * np.pi, 10))
    site = cfg.site
    g = normal_gravity_m_s2(site.lat_deg, site.alt_m)
    omega_ie_enu = frames.R_ENU_NED @ dyn.earth_rate_ned_rad_s(site.lat_deg)

    def sensed_extra(q):
        if not cfg.earth_rate:
            return 0.0
        return _rotate_into_body(q, np.broadcast_to(omega_ie_enu, (len(q), 3)))

    # gyro and accelerometer at the gyro instants
    st_g = traj.state(ts(gyro_t))
    gyro = gyro_measure(cfg.gyro_profile, gyro_t, st_g.omega_body_rad_s + sensed_extra(st_g.q_enu_body_wxyz),
                        rngs.gyro)
    f_body = _rotate_into_body(st_g.q_enu_body_wxyz, st_g.a_enu_m_s2 + np.array([0.0, 0.0, g]))
    accel = accel_measure(cfg.gyro_profile, gyro_t, f_body, rngs.accel)

    # the building's field, scaled on every position where it is sampled (magnetometer and truth)
    st_m = traj.state(ts(mag_sample_t))
    same = len(truth_t) == len(mag_sample_t) and np.array_equal(truth_t, mag_sample_t)
    st_t = st_m if same else traj.state(ts(truth_t))
    b_igrf_enu_T = _lab_field_ned_T(site, mag_sample_t[:1])[0] @ frames.R_NED_ENU
    indoor = building.indoor_field(rng_field, np.vstack([st_m.p_enu_m, st_t.p_enu_m]), b_igrf_enu_T,
                                   cfg.indoor_field_peak_T)
    b_mag_enu_T = indoor.b_enu_T(st_m.p_enu_m)
    b_meas_T, n_mag_sat = mag_measure(cfg.mag_profile, _rotate_into_body(st_m.q_enu_body_wxyz, b_mag_enu_T),
                                      rngs.mag)

    # truth (the IGRF field at a fixed site changes by < 1e-3 nT over hours: one value serves)
    b_truth_enu_T = b_mag_enu_T if same else indoor.b_enu_T(st_t.p_enu_m)
    tg = (gyro_t - cfg.start_t_ns).astype(float)
    tq = (truth_t - cfg.start_t_ns).astype(float)
    bias_truth = np.stack([np.interp(tq, tg, gyro.bias_body_rad_s[:, i]) for i in range(3)], axis=-1)
    truth = Truth(frame="enu", attitude_t_ns=truth_t, q_ref_body_wxyz=st_t.q_enu_body_wxyz,
                  rate_t_ns=truth_t, omega_body_rad_s=st_t.omega_body_rad_s + sensed_extra(st_t.q_enu_body_wxyz),
                  bias_t_ns=truth_t, gyro_bias_body_rad_s=bias_truth,
                  field_t_ns=truth_t, b_ref_T=b_truth_enu_T)
    kinds = traj.motion_at(ts(truth_t))
    notes = {"scenario": cfg.scenario, "seed": cfg.seed, "gyro_saturated": gyro.n_saturated,
             "gyro_lowpass_delay_s": gyro.lowpass_delay_s, "mag_saturated": n_mag_sat,
             "mag_time_offset_s": offset_ns * 1e-9, "gravity_m_s2": g, "earth_rate_sensed": cfg.earth_rate,
             "indoor_field_max_deviation_T": float(np.max(np.linalg.norm(
                 np.vstack([b_mag_enu_T, b_truth_enu_T]) - b_igrf_enu_T, axis=1))),
             "b_igrf_enu_T": b_igrf_enu_T,
             "motion_fraction": {k: float(np.mean(kinds == k)) for k in hh.MOTIONS if np.any(kinds == k)},
             "gyro_dropped": int(math.floor(cfg.duration_s * cfg.gyro_rate_hz + 1e-9)) + 1 - len(gyro_t),
             "mag_dropped": int(math.floor(cfg.duration_s * cfg.mag_rate_hz + 1e-9)) + 1 - len(mag_t)}
    return Measurements(
        gyro_t_ns=gyro_t, omega_body_rad_s=gyro.omega_body_rad_s, mag_t_ns=mag_t, b_body_T=b_meas_T,
        accel_body_m_s2=accel, site=site, orbit=None, gnss=None, truth=truth,
        source=f"simulate:{cfg.scenario}:seed={cfg.seed}", sensor_profile=_sensor_names(cfg), notes=notes)
