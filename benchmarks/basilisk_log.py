"""A log from ANOTHER simulator: a tumbling small satellite in LEO simulated by Basilisk (AVS Lab, PyPI
``bsk``), written in our log contract, to test the estimator on data that our own simulator did not make.

    pip install -e '.[basilisk]'                       # bsk==2.12.1 (or: make basilisk-logs)
    .venv/bin/python benchmarks/basilisk_log.py -o bsk.mcap --duration 2700 --seed 1 --noise-out bsk.noise.yaml
    .venv/bin/python benchmarks/basilisk_log.py -o bsk.mcap --duration 2700 --evaluate   # + fusion run table

What Basilisk simulates (its own modules, not ours):
- ``spacecraft`` rigid-body dynamics (its RK4) of a 4 kg body with an asymmetric inertia, tumbling from
  a random attitude at 2-5 deg/s, with Basilisk's ``GravityGradientEffector``; the orbit is Basilisk's
  own propagation (point mass + J2 from ``GGM03S-J2-only.txt``), a near-circular 500 km, 97.4 deg orbit.
- ``magneticFieldWMM`` (WMM2025 from ``WMM2025.COF``; the default) or ``magneticFieldCenteredDipole``
  (Basilisk's centred dipole, ``--field dipole``) at the spacecraft position: the field that the
  magnetometer senses. Our estimator computes IGRF-14 itself: WMM2025 differs from it by tens of nT
  in LEO (realistic: another field model), the dipole by thousands. The log names the model.
- ``imuSensor`` for the gyro: an unfiltered MEMS (NOT the thesis's MPU6050: no low-pass, no
  quantisation), white rate noise 0.01 deg/s/sqrt(Hz), a turn-on bias of (+0.05, -0.07, +0.03) deg/s
  and a rate random walk of 4e-6 rad/s^2/sqrt(Hz). Basilisk's IMU error is ONE Gauss-Markov process per
  axis (x_k+1 = A x_k + P w_k, clipped at bounds; imuSensor.cpp): A = 0 makes it white noise, A = I a
  random walk, never both; A's default is 0, so the walk instance sets A = I. So two imuSensor instances read the same spacecraft state: one with A = 0
  (white noise) and the constant bias, one with A = I (the walk alone), and the gyro reading is
  ``imu_white + (imu_walk - omega_true)``. The rate is Basilisk's instantaneous omega_BN_B at the stamp.
- ``magnetometer``: 120 nT white noise per axis (its Gauss-Markov with A = 0; Basilisk's default A = I
  would make the "noise" a random walk), no bias, no quantisation.

Frames (README "Frames and quaternions"). Basilisk's inertial frame N is whatever its planet ephemeris
says: with SPICE it is J2000, which in 2026 differs from our true-of-date ``eci`` (TEME) by precession
and nutation, ~0.37 deg (50.3 arcsec/yr of general precession over 26.4 yr). Here the Earth's state comes
from Basilisk's ``planetEphemeris`` with the pole on N's z axis and the rotation angle lst0 + rate t with
lst0 = GMST(epoch) and rate = dGMST/dt from ``fusion.frames.gmst_rad`` (IAU-82, the formula of SGP4's
TEME): so [PN] = ``J20002Pfix`` = Rz(GMST)^T = our ``R_eci_ecef``^T, N IS our ``eci`` by construction
(checked per sample to 1e-9; the linearised GMST departs from the formula by < 1e-12 rad over a day),
and no precession/nutation conversion is needed. Basilisk's gravity (J2) and field models use the same
[PN]. Attitude: ``sigma_BN`` is the MRP of [BN] = ``R_body_ref``; the log's ``q_ref_body_wxyz`` is that of
[BN]^T (Basilisk's ``MRP2C`` then transposed; equal to scipy ``Rotation.from_mrp(sigma_BN)``).
Position: written as ``/gnss`` (geodetic WGS-84 from ECEF = [PN] (r_BN_N - r_earth_N), 1 Hz), so our
IGRF-14 is evaluated where Basilisk's spacecraft actually is (no TLE: Basilisk's orbit is not SGP4's).

The log carries NO ``sensor_profile`` metadata (the estimator is not told the sensor); the true sensor
numbers go to ``--noise-out`` (a noise file for ``fusion run --gyro ideal --mag ideal --noise FILE``)
and the truth topics. Metadata record ``simulator`` names Basilisk, its version, the field model,
the gravity model and the frame construction. Truth: /truth/attitude (frame ``eci``),
/truth/angular_velocity, /truth/gyro_bias (turn-on bias + the walk), /truth/magnetic_field_ref (the
field Basilisk's magnetometer sensed, in N = eci), at the magnetometer's stamps.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
REPO_ROOT = os.path.dirname(HERE)
if REPO_ROOT not in sys.path:
    sys.path.insert(0, REPO_ROOT)

from fusion import frames  # noqa: E402
from fusion.errors import ConfigError, FusionError  # noqa: E402
from fusion.noise_file import NoiseModel  # noqa: E402
from fusion.types import GnssTrack, Measurements, Truth  # noqa: E402
from fusion.units import DEG2RAD  # noqa: E402

BSK_VERSION = "2.12.1"
SUPPORT_DIR = os.path.join(REPO_ROOT, "..", "shared", "data", "basilisk")
WMM_FILE = "WMM2025.COF"
GRAVITY_FILE = "GGM03S-J2-only.txt"
FIELD_MODELS = ("wmm", "dipole")

EPOCH_T_NS = 1_780_272_000_000_000_000          # 2026-06-01T00:00:00Z (our simulator's default epoch)
AU_M = 149_597_870_700.0

# --- the sensor (an unfiltered MEMS gyro; not the thesis's MPU6050 / HMC5883L) -----------------------
GYRO_NOISE_DENSITY_RAD_S_SQRT_HZ = 0.01 * DEG2RAD             # white rate noise (ARW 0.6 deg/sqrt(h))
GYRO_RANDOM_WALK_RAD_S2_SQRT_HZ = 4.0e-6                      # rate random walk (~50 deg/h 1-sigma per hour)
GYRO_TURN_ON_BIAS_RAD_S = np.array([0.05, -0.07, 0.03]) * DEG2RAD   # 180, -252, 108 deg/h
GYRO_WALK_CLIP_RAD_S = 0.1                                    # Basilisk's walk bound: never reached (~2e-4)
MAG_NOISE_SIGMA_T = 120e-9                                    # per-sample white noise, per axis

# --- the spacecraft and its orbit ------------------------------------------------------------------
MASS_KG = 4.0
INERTIA_KG_M2 = np.diag([0.050, 0.042, 0.012])                # asymmetric: a non-trivial free tumble
TUMBLE_RATE_DEG_S = (2.0, 5.0)
ORBIT_ALT_M = 500e3
ORBIT_ECC = 0.001
ORBIT_INC_DEG = 97.4
GNSS_RATE_HZ = 1.0


@dataclasses.dataclass(frozen=True)
class BasiliskRun:
    """One Basilisk run: what goes into the log, the metadata, the true noise model and checks of the
    frame construction (``diagnostics``)."""

    meas: Measurements
    metadata: dict
    noise: NoiseModel
    diagnostics: dict


def _bsk():
    """Import Basilisk's modules, or a clear error when it is not installed."""
    try:
        from Basilisk.architecture import messaging
        from Basilisk.simulation import (GravityGradientEffector, imuSensor, magneticFieldCenteredDipole,
                                         magneticFieldWMM, magnetometer, planetEphemeris, spacecraft)
        from Basilisk.utilities import (RigidBodyKinematics, SimulationBaseClass, orbitalMotion,
                                        simIncludeGravBody, simSetPlanetEnvironment)
    except ImportError as exc:
        raise FusionError(f"Basilisk: expected the package bsk=={BSK_VERSION} (pip install -e '.[basilisk]'), "
                          f"got an import error: {exc}") from None
    return dict(messaging=messaging, GravityGradientEffector=GravityGradientEffector, imuSensor=imuSensor,
                magneticFieldCenteredDipole=magneticFieldCenteredDipole, magneticFieldWMM=magneticFieldWMM,
                magnetometer=magnetometer, planetEphemeris=planetEphemeris, spacecraft=spacecraft,
                rbk=RigidBodyKinematics, SimulationBaseClass=SimulationBaseClass, orbitalMotion=orbitalMotion,
                simIncludeGravBody=simIncludeGravBody, simSetPlanetEnvironment=simSetPlanetEnvironment)


def bsk_version() -> Optional[str]:
    import importlib.metadata
    try:
        return importlib.metadata.version("bsk")
    except importlib.metadata.PackageNotFoundError:
        return None


def _support_file(support_dir: str, name: str) -> str:
    path = os.path.join(support_dir, name)
    if not os.path.isfile(path):
        raise ConfigError(f"Basilisk support file: expected {name} in {support_dir} (../shared/data/basilisk; "
                          f"Basilisk would download it, this machine is offline), got no such file")
    return path


def _gmst_epoch_and_rate(epoch_t_ns: int) -> tuple[float, float]:
    """GMST at the epoch (rad) and its rate (rad/s), from our formula (the one TEME uses)."""
    span_ns = 86_400_000_000_000
    g = frames.gmst_rad(np.array([epoch_t_ns, epoch_t_ns + span_ns], dtype=np.int64))
    turns = 1.0027379093507951            # sidereal turns per solar day: unwrap the one-day difference
    dg = (g[1] - g[0]) % (2.0 * math.pi) + 2.0 * math.pi * math.floor(turns)
    return float(g[0]), float(dg / (span_ns * 1e-9))


def _rec(recorder, name: str) -> np.ndarray:
    return np.asarray(getattr(recorder, name), dtype=np.float64)


def simulate_basilisk(duration_s: float = 2700.0, seed: int = 1, *, field_model: str = "wmm",
                      gyro_rate_hz: float = 100.0, mag_rate_hz: float = 10.0,
                      support_dir: str = SUPPORT_DIR, epoch_t_ns: int = EPOCH_T_NS) -> BasiliskRun:
    """Run the Basilisk scenario (module docstring) and return its log content."""
    if field_model not in FIELD_MODELS:
        raise ConfigError(f"field model: expected one of {FIELD_MODELS}, got {field_model!r}")
    if not (duration_s > 0 and math.isfinite(duration_s)):
        raise ConfigError(f"duration: expected seconds > 0, got {duration_s!r}")
    dt_gyro_ns = round(1e9 / gyro_rate_hz)
    dt_mag_ns = round(1e9 / mag_rate_hz)
    if dt_mag_ns % dt_gyro_ns:
        raise ConfigError(f"rates: expected the magnetometer period to be a multiple of the gyro period, got "
                          f"{gyro_rate_hz} Hz and {mag_rate_hz} Hz")
    bsk = _bsk()
    gravity_path = _support_file(support_dir, GRAVITY_FILE)
    wmm_path = _support_file(support_dir, WMM_FILE) if field_model == "wmm" else None
    rng = np.random.default_rng(seed)
    from scipy.spatial.transform import Rotation

    sim = bsk["SimulationBaseClass"].SimBaseClass()
    proc = sim.CreateNewProcess("satfusion")
    # the gyro task runs before the magnetometer task at their common ticks (higher priority first)
    proc.addTask(sim.CreateNewTask("gyro", dt_gyro_ns), 20)
    proc.addTask(sim.CreateNewTask("mag", dt_mag_ns), 10)

    # Earth: heliocentric ephemeris (Basilisk needs one), orientation = our GMST rotation (see docstring)
    pe = bsk["planetEphemeris"]
    lst0, rot_rate = _gmst_epoch_and_rate(epoch_t_ns)
    ephem = pe.PlanetEphemeris()
    ephem.ModelTag = "earthEphemeris"
    ephem.setPlanetNames(pe.StringVector(["earth"]))
    oe_earth = pe.ClassicElements()
    oe_earth.a, oe_earth.e, oe_earth.i, oe_earth.Omega, oe_earth.omega, oe_earth.f = AU_M, 0.0, 0.0, 0.0, 0.0, 0.0
    ephem.planetElements = pe.classicElementVector([oe_earth])
    ephem.rightAscension = pe.DoubleVector([0.0])
    ephem.declination = pe.DoubleVector([math.pi / 2.0])
    ephem.lst0 = pe.DoubleVector([lst0])
    ephem.rotRate = pe.DoubleVector([rot_rate])
    sim.AddModelToTask("gyro", ephem, 100)

    sc = bsk["spacecraft"].Spacecraft()
    sc.ModelTag = "smallsat"
    sc.hub.mHub = MASS_KG
    sc.hub.IHubPntBc_B = INERTIA_KG_M2.tolist()
    grav = bsk["simIncludeGravBody"].gravBodyFactory()
    earth = grav.createEarth()
    earth.isCentralBody = True
    earth.useSphericalHarmonicsGravityModel(gravity_path, 2)
    earth.planetBodyInMsg.subscribeTo(ephem.planetOutMsgs[0])
    grav.addBodiesTo(sc)
    om = bsk["orbitalMotion"]
    oe = om.ClassicElements()
    oe.a = frames.WGS84_A_M + ORBIT_ALT_M
    oe.e = ORBIT_ECC
    oe.i = ORBIT_INC_DEG * DEG2RAD
    oe.Omega = rng.uniform(0.0, 2.0 * math.pi)
    oe.omega = rng.uniform(0.0, 2.0 * math.pi)
    oe.f = rng.uniform(0.0, 2.0 * math.pi)
    r0_N, v0_N = om.elem2rv(earth.mu, oe)
    sc.hub.r_CN_NInit = np.asarray(r0_N).reshape(3, 1).tolist()
    sc.hub.v_CN_NInit = np.asarray(v0_N).reshape(3, 1).tolist()
    R0_ref_body = Rotation.random(random_state=rng)
    sc.hub.sigma_BNInit = R0_ref_body.as_mrp().reshape(3, 1).tolist()     # MRP of [BN] (see docstring)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    w0 = axis * rng.uniform(*TUMBLE_RATE_DEG_S) * DEG2RAD
    sc.hub.omega_BN_BInit = w0.reshape(3, 1).tolist()
    gg = bsk["GravityGradientEffector"].GravityGradientEffector()
    gg.ModelTag = "gravityGradient"
    gg.addPlanetName(earth.planetName)
    sc.addDynamicEffector(gg)
    sim.AddModelToTask("gyro", sc, 90)
    sim.AddModelToTask("gyro", gg, 80)

    seeds = rng.integers(1, 2**31 - 1, size=3)
    imu_mod = bsk["imuSensor"]
    imu = imu_mod.ImuSensor()                           # white noise + constant bias
    imu.ModelTag = "imuWhite"
    imu.scStateInMsg.subscribeTo(sc.scStateOutMsg)
    imu.setAMatrixGyro(np.zeros((3, 3)).tolist())
    imu.PMatrixGyro = (np.eye(3) * GYRO_NOISE_DENSITY_RAD_S_SQRT_HZ * math.sqrt(gyro_rate_hz)).tolist()
    imu.senRotBias = GYRO_TURN_ON_BIAS_RAD_S.tolist()
    imu.RNGSeed = int(seeds[0])
    walk = imu_mod.ImuSensor()                          # the rate random walk alone: A = I
    walk.ModelTag = "imuWalk"
    walk.scStateInMsg.subscribeTo(sc.scStateOutMsg)
    # set, not assumed: bsk 2.12.1's default A is ZERO (a white process). Logs written before this line had
    # no walk at all (its white 4e-7 rad/s a sample moved the bias ~0.1 deg/h in 45 min, not ~40), and
    # the noise file's 4e-6 described a sensor the log did not contain
    walk.setAMatrixGyro(np.eye(3).tolist())
    walk.PMatrixGyro = (np.eye(3) * GYRO_RANDOM_WALK_RAD_S2_SQRT_HZ * math.sqrt(1.0 / gyro_rate_hz)).tolist()
    walk.setWalkBoundsGyro([GYRO_WALK_CLIP_RAD_S] * 3)
    walk.RNGSeed = int(seeds[1])
    sim.AddModelToTask("gyro", imu, 50)
    sim.AddModelToTask("gyro", walk, 49)

    msg = bsk["messaging"]
    if field_model == "wmm":
        field_mod = bsk["magneticFieldWMM"].MagneticFieldWMM()
        field_mod.configureWMMFile(wmm_path)
        epoch = np.datetime64(epoch_t_ns, "ns").astype("datetime64[us]").item()
        ep = msg.EpochMsgPayload()
        ep.year, ep.month, ep.day = epoch.year, epoch.month, epoch.day
        ep.hours, ep.minutes = epoch.hour, epoch.minute
        ep.seconds = epoch.second + epoch.microsecond * 1e-6
        epoch_msg = msg.EpochMsg().write(ep)
        field_mod.epochInMsg.subscribeTo(epoch_msg)
        field_name = "WMM2025 (Basilisk magneticFieldWMM, " + WMM_FILE + ")"
    else:
        field_mod = bsk["magneticFieldCenteredDipole"].MagneticFieldCenteredDipole()
        bsk["simSetPlanetEnvironment"].centeredDipoleMagField(field_mod, "earth")
        field_name = "centred dipole (Basilisk magneticFieldCenteredDipole, simSetPlanetEnvironment 'earth')"
    field_mod.ModelTag = "geomagneticField"
    field_mod.planetPosInMsg.subscribeTo(ephem.planetOutMsgs[0])
    field_mod.addSpacecraftToModel(sc.scStateOutMsg)
    tam = bsk["magnetometer"].Magnetometer()
    tam.ModelTag = "magnetometer"
    tam.stateInMsg.subscribeTo(sc.scStateOutMsg)
    tam.magInMsg.subscribeTo(field_mod.envOutMsgs[0])
    tam.setAMatrix(np.zeros((3, 3)).tolist())
    tam.senNoiseStd = [MAG_NOISE_SIGMA_T] * 3
    tam.RNGSeed = int(seeds[2])
    sim.AddModelToTask("mag", field_mod, 40)
    sim.AddModelToTask("mag", tam, 30)

    rec_sc = sc.scStateOutMsg.recorder()
    rec_imu = imu.sensorOutMsg.recorder()
    rec_walk = walk.sensorOutMsg.recorder()
    for r in (rec_sc, rec_imu, rec_walk):
        sim.AddModelToTask("gyro", r)
    rec_sc_m = sc.scStateOutMsg.recorder()
    rec_tam = tam.tamDataOutMsg.recorder()
    rec_field = field_mod.envOutMsgs[0].recorder()
    rec_earth = ephem.planetOutMsgs[0].recorder()
    for r in (rec_sc_m, rec_tam, rec_field, rec_earth):
        sim.AddModelToTask("mag", r)

    sim.InitializeSimulation()
    n_mag_steps = int(math.floor(duration_s * 1e9 / dt_mag_ns + 1e-9))
    sim.ConfigureStopTime(n_mag_steps * dt_mag_ns)
    wall = time.perf_counter()
    sim.ExecuteSimulation()
    wall = time.perf_counter() - wall

    # gyro: imuSensor writes zeros on its first call (no previous state): that sample is dropped
    tg_sim = np.asarray(rec_imu.times(), dtype=np.int64)
    if not (np.array_equal(tg_sim, np.asarray(rec_sc.times(), dtype=np.int64))
            and np.array_equal(tg_sim, np.asarray(rec_walk.times(), dtype=np.int64))):
        raise FusionError("Basilisk: expected the gyro and spacecraft recorders on the same ticks, got different times")
    omega_true = _rec(rec_sc, "omega_BN_B")
    walk_rad_s = _rec(rec_walk, "AngVelPlatform") - omega_true
    walk_rad_s[0] = 0.0                  # the walk's Gauss-Markov state starts at zero (tick 0 is the zeros)
    omega_meas = _rec(rec_imu, "AngVelPlatform") + walk_rad_s
    keep = slice(1, None)
    gyro_t_ns = epoch_t_ns + tg_sim[keep]
    bias_at_gyro = GYRO_TURN_ON_BIAS_RAD_S + walk_rad_s

    # magnetometer, truth, position at the magnetometer ticks
    tm_sim = np.asarray(rec_tam.times(), dtype=np.int64)
    mag_t_ns = epoch_t_ns + tm_sim
    b_body_T = _rec(rec_tam, "tam_S")
    b_ref_T = _rec(rec_field, "magField_N")
    sigma_BN = _rec(rec_sc_m, "sigma_BN")
    dcm_BN = np.array([bsk["rbk"].MRP2C(s) for s in sigma_BN])
    q_ref_body_wxyz = frames.rotation_to_quat_wxyz(Rotation.from_matrix(np.transpose(dcm_BN, (0, 2, 1))))
    idx = np.searchsorted(tg_sim, tm_sim)
    if not np.array_equal(tg_sim[idx], tm_sim):
        raise FusionError("Basilisk: expected every magnetometer tick on a gyro tick, got others")
    J_PN = _rec(rec_earth, "J20002Pfix").reshape(-1, 3, 3)
    r_rel_N = _rec(rec_sc_m, "r_BN_N") - _rec(rec_earth, "PositionVector")
    r_ecef = np.einsum("nij,nj->ni", J_PN, r_rel_N)
    frame_dev = float(np.abs(J_PN - np.transpose(frames.R_eci_ecef(mag_t_ns), (0, 2, 1))).max())
    step = max(int(round(mag_rate_hz / GNSS_RATE_HZ)), 1)
    lat, lon, alt = frames.ecef_to_geodetic(r_ecef[::step])
    gnss = GnssTrack(mag_t_ns[::step].copy(), lat, lon, alt)

    truth = Truth(frame="eci", attitude_t_ns=mag_t_ns, q_ref_body_wxyz=q_ref_body_wxyz,
                  rate_t_ns=mag_t_ns, omega_body_rad_s=omega_true[idx],
                  bias_t_ns=mag_t_ns, gyro_bias_body_rad_s=bias_at_gyro[idx],
                  field_t_ns=mag_t_ns, b_ref_T=b_ref_T)
    meas = Measurements(gyro_t_ns=gyro_t_ns, omega_body_rad_s=omega_meas[keep], mag_t_ns=mag_t_ns,
                        b_body_T=b_body_T, gnss=gnss, truth=truth, source=f"basilisk:seed={seed}")
    version = bsk_version() or "unknown"
    metadata = {"simulator": {
        "name": "Basilisk", "package": f"bsk {version}", "script": "benchmarks/basilisk_log.py",
        "seed": str(seed), "duration_s": repr(float(n_mag_steps * dt_mag_ns * 1e-9)),
        "magnetic_field_model": field_name,
        "estimator_field_model_differs": "yes: the estimator uses IGRF-14",
        "gravity": f"point mass + J2 ({GRAVITY_FILE}), gravity-gradient torque",
        "inertial_frame": "Basilisk N with Earth's [PN] = Rz(GMST IAU-82)^T (planetEphemeris): the log's eci",
        "attitude": "truth q_ref_body = [BN]^T from sigma_BN",
        "orbit": f"a = R_e + {ORBIT_ALT_M / 1e3:.0f} km, e = {ORBIT_ECC}, i = {ORBIT_INC_DEG} deg",
    }}
    noise = NoiseModel(
        source=f"benchmarks/basilisk_log.py (Basilisk seed {seed}): the simulated sensor's true numbers",
        gyro_sensor="Basilisk imuSensor: unfiltered MEMS", gyro_rate_hz=float(gyro_rate_hz),
        gyro_noise_density_rad_s_sqrt_hz=GYRO_NOISE_DENSITY_RAD_S_SQRT_HZ,
        gyro_random_walk_rad_s2_sqrt_hz=GYRO_RANDOM_WALK_RAD_S2_SQRT_HZ,
        gyro_bias_rad_s=tuple(float(x) for x in GYRO_TURN_ON_BIAS_RAD_S),
        mag_sensor="Basilisk magnetometer", mag_rate_hz=float(mag_rate_hz), mag_noise_sigma_T=MAG_NOISE_SIGMA_T)
    diagnostics = {"wall_s": wall, "frame_deviation_max": frame_dev, "gmst_rate_rad_s": rot_rate,
                   "initial_rate_deg_s": float(np.linalg.norm(w0) / DEG2RAD)}
    return BasiliskRun(meas=meas, metadata=metadata, noise=noise, diagnostics=diagnostics)


def write_basilisk_log(path, run: BasiliskRun, noise_path=None) -> None:
    """The log through the project's writer (``logs.writer.write_log``); the noise file beside it."""
    from logs.noise_yaml import write_noise_model
    from logs.writer import write_log
    write_log(path, run.meas, metadata=run.metadata)
    if noise_path:
        write_noise_model(noise_path, run.noise)


# ----------------------------------------------------------------------------- evaluation

EVALUATIONS = (("isam2", []), ("batch", ["--estimator", "batch"]), ("mekf", ["--estimator", "mekf"]))


def evaluate(log_path: str, noise_path: str, out_dir: str) -> list[dict]:
    """``fusion run`` on the log: each estimator with defaults and with the true sensor given."""
    rows = []
    for name, args in EVALUATIONS:
        for mode, extra in (("defaults", []), ("true sensor", ["--gyro", "ideal", "--mag", "ideal", "--noise", noise_path])):
            js = os.path.join(out_dir, f"{name}_{mode.replace(' ', '_')}.json")
            cmd = [sys.executable, "-m", "fusion", "run", log_path, *args, *extra, "--json", js,
                   "-o", os.path.join(out_dir, f"{name}_{mode.replace(' ', '_')}.fused.mcap")]
            t = time.perf_counter()
            p = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True)
            wall = time.perf_counter() - t
            if p.returncode != 0:
                rows.append({"estimator": name, "mode": mode, "error": (p.stderr or p.stdout).strip().splitlines()[-1:]})
                continue
            with open(js, encoding="utf-8") as fh:
                s = json.load(fh)
            acc = s.get("accuracy", {})
            rows.append({"estimator": name, "mode": mode, "attitude_rms_deg": acc.get("attitude_rms_deg"),
                         "attitude_max_deg": acc.get("attitude_max_deg"), "nees_mean": acc.get("nees_mean"),
                         "bias_error_final_deg_h": acc.get("bias_error_final_deg_h"),
                         "bias_rms_deg_h": acc.get("bias_rms_deg_h"), "wall_s": wall})
    return rows


def _fmt(x, f="{:.3f}"):
    if x is None:
        return "-"
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(f.format(v) for v in x) + "]"
    return f.format(x)


def format_rows(rows: list[dict]) -> str:
    lines = ["| estimator | given | attitude RMS deg (after 1st quarter) | max deg | NEES | final bias error deg/h | bias RMS deg/h |",
             "|---|---|---:|---:|---:|---|---|"]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['estimator']} | {r['mode']} | error: {r['error']} | | | | |")
            continue
        lines.append(f"| {r['estimator']} | {r['mode']} | {_fmt(r['attitude_rms_deg'])} | {_fmt(r['attitude_max_deg'])} | "
                     f"{_fmt(r['nees_mean'], '{:.2f}')} | {_fmt(r['bias_error_final_deg_h'], '{:+.1f}')} | "
                     f"{_fmt(r['bias_rms_deg_h'], '{:.1f}')} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-o", "--out", required=True, help="MCAP log to write")
    ap.add_argument("--duration", type=float, default=2700.0, help="s (default 2700: 45 min)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--field", default="wmm", choices=FIELD_MODELS, help="Basilisk's field model")
    ap.add_argument("--gyro-rate", type=float, default=100.0, help="Hz")
    ap.add_argument("--mag-rate", type=float, default=10.0, help="Hz")
    ap.add_argument("--support-dir", default=SUPPORT_DIR, help="folder with WMM2025.COF and GGM03S-J2-only.txt")
    ap.add_argument("--noise-out", default=None, help="noise file of the true sensor (default <out stem>.noise.yaml)")
    ap.add_argument("--evaluate", action="store_true",
                    help="then `fusion run` isam2 / batch / mekf with defaults and with the true sensor; print a table")
    ap.add_argument("--json", default=None, help="the evaluation rows as JSON")
    a = ap.parse_args(argv)
    try:
        run = simulate_basilisk(a.duration, a.seed, field_model=a.field, gyro_rate_hz=a.gyro_rate,
                                mag_rate_hz=a.mag_rate, support_dir=a.support_dir)
        noise_path = a.noise_out or str(Path(a.out).with_suffix("")) + ".noise.yaml"
        write_basilisk_log(a.out, run, noise_path)
    except FusionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    d = run.diagnostics
    print(f"Basilisk {bsk_version()}: {a.duration:.0f} s in {d['wall_s']:.1f} s; initial tumble "
          f"{d['initial_rate_deg_s']:.2f} deg/s; [PN] vs our Rz(GMST)^T max deviation {d['frame_deviation_max']:.1e}")
    print(f"log: {a.out}\nnoise file (true sensor): {noise_path}")
    if a.evaluate:
        with tempfile.TemporaryDirectory(prefix="basilisk_eval_") as tmp:
            rows = evaluate(a.out, noise_path, tmp)
        print(format_rows(rows))
        if a.json:
            from fusion.atomic import atomic_write_text
            atomic_write_text(a.json, json.dumps(rows, indent=2) + "\n", "evaluation JSON")
    return 0


if __name__ == "__main__":
    sys.exit(main())
