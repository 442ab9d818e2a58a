"""Our estimators against the peer libraries (imufusion, VQF, ahrs): speed, memory, accuracy, scaling.

Prints markdown (``benchmarks/run_all.py`` collects it into ``benchmarks/RESULTS.md``). Sections:

1. Frame conventions: how every third-party call maps (quaternion order, direction, earth frame), each
   mapping checked on BROAD trial 02, and the traps measured (imufusion's ignored keyword, ahrs EKF's
   accelerometer sign).
2. Speed and memory on one simulated orbit hour (100 Hz gyro, 10 Hz magnetometer): seconds per simulated
   hour and gyro samples per second (medians of ``--repeat`` runs), as ratios to imufusion measured in the
   same run; per-update latency p50 / p99 / max of the incremental estimators; peak RSS. Every estimator
   runs in its own child process, which reports its own peak (VmHWM: ``ru_maxrss`` carries the parent's
   high-water mark across fork + exec, and the parent's ``RUSAGE_CHILDREN`` gives only the largest child
   so far; see common.peak_rss_kib). The peers need gravity: for timing they get the orbit's gyro and
   magnetometer with a synthetic 1 g accelerometer (a fixed eci "up"), so each runs its full 9-axis
   update; that input is not scored. ahrs (a Python loop per sample) runs on the first ``--ahrs-slice``
   seconds and is scaled to the hour.
3. In orbit (free fall: the accelerometer reads zero): what each peer does (NaN, exception, a frozen
   output, drift) and what ours do (they use no accelerometer in 'eci').
4. Accuracy on BROAD trials 02 and 05 (``../shared/data/broad``): geodesic RMSE over the ``movement``
   samples, heading included (no offset removed), and gyro-bias error against the rest-phase mean.
   Ours run in frame 'enu' at the BROAD lab (TU Berlin) with ``declination_deg=0`` (BROAD's heading is
   magnetic north) when the installed EstimatorConfig applies it; the table says whether it did.
5. Scaling: iSAM2 and fixed-lag per-update latency against the number of keyframes, plotted to
   ``--plot`` (PNG).

The magnetometer reaches the peers (which take every sensor at one rate) held from its last 10 Hz sample
(zero-order hold to 100 Hz). The peers run with their documented defaults, except: imufusion gets the
settings of its upstream "advanced" example (gain 0.5, 2000 deg/s range, 10 deg rejection, 5 s timeout,
gyroscope ``Bias`` correction); ahrs EKF gets the accelerometer negated, a start from its own
``ecompass`` and the IGRF dip as ``magnetic_ref`` (see ``run_ahrs_ekf``). Ours use
``config_from_profiles`` (mpu6050, hmc5883l) on the simulation and the default ``EstimatorConfig`` on
BROAD, plus an isam2 / mekf run there with ``mag_sigma_T`` = 2 uT (the lab field's mismatch to IGRF).

    .venv/bin/python benchmarks/bench_peers.py [--duration 3600] [--repeat 3] [--ahrs-slice 600]
    .venv/bin/python benchmarks/bench_peers.py --quick      # smoke test: 5 simulated minutes, 15 s of BROAD 05's movement

Needs the ``bench`` extra (imufusion, vqf, ahrs, h5py, psutil); a missing peer is reported, not fatal.
"""
from __future__ import annotations

import argparse
import math
import os
import pickle
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))
sys.path.insert(0, HERE)

from common import (PEER_DISTS, CORE_DISTS, current_rss_kib, fmt, latency_by_size, load_average,  # noqa: E402
                    machine, md_table, median_time, peak_rss_kib, slice_meas, versions_line)

OUR_ESTIMATORS = ("isam2", "fixed-lag", "batch", "mekf", "thesis-kf")
JIT_ESTIMATORS = ("mekf", "thesis-kf")          # numba: one untimed warm-up call on a short slice
DEG_H_PER_RAD_S = 180.0 / math.pi * 3600.0
G_M_S2 = 9.80665
BROAD_DIR = os.path.join(os.path.dirname(HERE), "..", "shared", "data", "broad")
BROAD_TRIALS = ("02_undisturbed_slow_rotation_B", "05_undisturbed_slow_rotation_with_breaks_B")
# Without logs.importers.broad: its site and start (the BROAD lab at TU Berlin, documented, not measured:
# a kilometre moves the IGRF field direction by < 0.05 deg; the files carry no date).
BROAD_SITE_LAT_DEG, BROAD_SITE_LON_DEG, BROAD_SITE_ALT_M = 52.5167, 13.3233, 80.0
BROAD_START_T_NS = 1_577_836_800_000_000_000     # 2020-01-01T00:00Z
SIM_EKF_DIP_DEG = 60.0                           # ahrs EKF magnetic_ref on the (unscored) orbit timing input


# ----------------------------------------------------------------------------- peer inputs and runners

@dataclass(frozen=True)
class ImuArrays:
    """One common-rate record, the form every peer takes: all three sensors at every sample."""

    gyr_rad_s: np.ndarray      # (N, 3) sensor frame
    acc_m_s2: np.ndarray       # (N, 3) specific force: reads +g along the body axis pointing up at rest
    mag_uT: np.ndarray         # (N, 3) sensor frame
    dt_s: float
    mag_dip_deg: float         # inclination of the reference field (ahrs EKF's magnetic_ref)

    def head(self, n: int) -> "ImuArrays":
        return ImuArrays(self.gyr_rad_s[:n], self.acc_m_s2[:n], self.mag_uT[:n], self.dt_s, self.mag_dip_deg)

    def __len__(self) -> int:
        return len(self.gyr_rad_s)


@dataclass
class PeerOutput:
    q_enu_sensor_wxyz: np.ndarray          # (N, 4) sensor -> ENU (for the orbit input: the peer's own earth frame)
    bias_rad_s: Optional[np.ndarray]       # (N, 3), or (3,) when the peer exposes only its final value


def _c(a: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _quat_mult_wxyz(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p (x) q, scalar first; p (4,) or (N, 4), q (N, 4)."""
    pw, px, py, pz = np.moveaxis(np.broadcast_to(p, q.shape), -1, 0)
    qw, qx, qy, qz = np.moveaxis(q, -1, 0)
    return np.stack([pw * qw - px * qx - py * qy - pz * qz, pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx, pw * qz + px * qy - py * qx + pz * qw], axis=-1)


# q_enu_nwu: NWU -> ENU is +90 deg about the common up axis (north x_nwu -> y_enu, west y_nwu -> -x_enu)
Q_ENU_NWU_WXYZ = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])


def run_imufusion(x: ImuArrays, convention_keyword: bool = False) -> PeerOutput:
    """x-io Fusion (imufusion 1.3.3), one ``Ahrs.update`` per sample (it has no batch API).

    Units in: gyroscope deg/s, accelerometer g, magnetometer any unit (uT here).
    Out: ``get_quaternion()`` = w, x, y, z rotating SENSOR coordinates into the earth frame of
    ``settings.convention``; with CONVENTION_ENU that is q_enu_sensor_wxyz (BROAD 02: a few deg).
    Trap: ``AhrsSettings(convention=CONVENTION_ENU)`` as a keyword is silently ignored in 1.3.3 (the
    setting stays NWU, and the output is then ~90 deg off as ENU): the attribute is set afterwards.
    ``convention_keyword=True`` reproduces the trap (for the conventions table).
    Gyroscope bias: ``imufusion.Bias`` (the upstream example's offset correction at rest), deg/s.
    """
    import imufusion
    rate_hz = 1.0 / x.dt_s
    kw = dict(sample_rate=rate_hz, gain=0.5, gyroscope_range=2000.0, acceleration_rejection=10.0,
              magnetic_rejection=10.0, rejection_timeout=int(5 * rate_hz))
    if convention_keyword:
        settings = imufusion.AhrsSettings(convention=imufusion.CONVENTION_ENU, **kw)   # ignored: stays NWU
    else:
        settings = imufusion.AhrsSettings(**kw)
        settings.convention = imufusion.CONVENTION_ENU
    ahrs = imufusion.Ahrs()
    ahrs.set_settings(settings)
    ahrs.set_sample_period(x.dt_s)
    bias = imufusion.Bias()
    bias.set_settings(imufusion.BiasSettings(sample_rate=rate_hz))
    gyr_deg_s = np.degrees(x.gyr_rad_s)
    acc_g = x.acc_m_s2 / G_M_S2
    mag = _c(x.mag_uT)
    n = len(x)
    q = np.empty((n, 4))
    b = np.empty((n, 3))
    for i in range(n):
        ahrs.update(bias.update(gyr_deg_s[i]), acc_g[i], mag[i])
        q[i] = ahrs.get_quaternion()
        b[i] = bias.get_offset()
    return PeerOutput(q, np.radians(b))


def run_vqf_batch(x: ImuArrays) -> PeerOutput:
    """VQF 2.1 ``VQF(Ts).updateBatch(gyr, acc, mag)``: the online filter, looped in C++.

    Units in: rad/s, m/s^2, magnetometer any unit. Out: ``quat9D`` = w, x, y, z, sensor -> ENU
    (VQF's earth frame E is ENU, heading = magnetic north), i.e. q_enu_sensor_wxyz; ``bias`` rad/s."""
    import vqf
    out = vqf.VQF(x.dt_s).updateBatch(_c(x.gyr_rad_s), _c(x.acc_m_s2), _c(x.mag_uT))
    return PeerOutput(np.asarray(out["quat9D"]), np.asarray(out["bias"]))


def run_vqf_offline(x: ImuArrays) -> PeerOutput:
    """VQF 2.1 ``offlineVQF(gyr, acc, mag, Ts)``: the acausal (forward-backward) variant; same frames
    and units as ``run_vqf_batch`` (quat9D = q_enu_sensor_wxyz)."""
    import vqf
    out = vqf.offlineVQF(_c(x.gyr_rad_s), _c(x.acc_m_s2), _c(x.mag_uT), x.dt_s)
    return PeerOutput(np.asarray(out["quat9D"]), np.asarray(out["bias"]))


def run_ahrs_madgwick(x: ImuArrays) -> PeerOutput:
    """ahrs 0.4 ``Madgwick(gyr, acc, mag, frequency)`` (MARG), default gain 0.041.

    Units in: rad/s, m/s^2 and magnetometer normalised inside. Out: ``.Q`` = w, x, y, z rotating SENSOR
    coordinates into NWU (its objective puts the horizontal field on the earth x axis and up on z):
    q_nwu_sensor. Mapped here: q_enu_sensor = q_enu_nwu (x) q_nwu_sensor (read as ENU it is ~90 deg off).
    With a zero accelerometer its start ``acc2q`` divides by |a| = 0: NaN from the first sample."""
    from ahrs.filters import Madgwick
    q = Madgwick(gyr=_c(x.gyr_rad_s), acc=_c(x.acc_m_s2), mag=_c(x.mag_uT), frequency=1.0 / x.dt_s).Q
    return PeerOutput(_quat_mult_wxyz(Q_ENU_NWU_WXYZ, q), None)


def run_ahrs_mahony(x: ImuArrays) -> PeerOutput:
    """ahrs 0.4 ``Mahony(gyr, acc, mag, frequency)`` (MARG), default k_P 1.0, k_I 0.3.

    Units in: rad/s, m/s^2, magnetometer normalised inside. Out: ``.Q`` = w, x, y, z, sensor -> ENU as it
    stands (its field reference puts the horizontal field on y): q_enu_sensor_wxyz, unlike its Madgwick.
    Bias: the integral term ``.b`` (rad/s, subtracted from the gyro), final value only."""
    from ahrs.filters import Mahony
    f = Mahony(gyr=_c(x.gyr_rad_s), acc=_c(x.acc_m_s2), mag=_c(x.mag_uT), frequency=1.0 / x.dt_s)
    return PeerOutput(np.asarray(f.Q), np.asarray(f.b, dtype=float).copy())


def run_ahrs_ekf(x: ImuArrays, documented_enu: bool = False) -> PeerOutput:
    """ahrs 0.4 ``EKF(gyr, acc, mag, frequency, frame='ENU', magnetic_ref=dip_deg, q0=...)``.

    Out: ``.Q`` = w, x, y, z, sensor -> ENU (its model is ``h(q) = C(q)^T [a_ref, m_ref]``):
    q_enu_sensor_wxyz. Trap: its ENU model takes the accelerometer as the gravity direction
    ``a_ref = [0, 0, -1]``, the opposite sign of a real accelerometer's specific force (+1 g up at rest),
    so the documented call (``documented_enu=True``) settles ~180 deg from truth on BROAD. Fixed here by
    passing -acc, and q0 from ahrs's own ``ecompass`` on the real-signed accelerometer (from -acc its
    internal start is upside down and takes minutes to recover). ``magnetic_ref`` = the reference
    field's inclination (deg), the information ours get from IGRF. A zero accelerometer makes its update
    return the prior unchanged: the output freezes (and ecompass on it is NaN)."""
    from ahrs.common.orientation import ecompass
    from ahrs.filters import EKF
    rate_hz = 1.0 / x.dt_s
    if documented_enu:
        f = EKF(gyr=_c(x.gyr_rad_s), acc=_c(x.acc_m_s2), mag=_c(x.mag_uT), frequency=rate_hz, frame="ENU",
                magnetic_ref=x.mag_dip_deg)
        return PeerOutput(np.asarray(f.Q), None)
    with np.errstate(all="ignore"):
        q0 = ecompass(_c(x.acc_m_s2[0]), _c(x.mag_uT[0]), frame="ENU", representation="quaternion")
    extra = {"q0": q0} if np.all(np.isfinite(q0)) else {}      # zero accelerometer: leave the start to ahrs
    f = EKF(gyr=_c(x.gyr_rad_s), acc=_c(-x.acc_m_s2), mag=_c(x.mag_uT), frequency=rate_hz, frame="ENU",
            magnetic_ref=x.mag_dip_deg, **extra)
    return PeerOutput(np.asarray(f.Q), None)


PEERS: dict[str, tuple[str, Callable[[ImuArrays], PeerOutput], str]] = {
    # key: (label, runner, distribution)
    "imufusion": ("imufusion Ahrs (+Bias), Python loop", run_imufusion, "imufusion"),
    "vqf-batch": ("VQF updateBatch (online)", run_vqf_batch, "vqf"),
    "vqf-offline": ("offlineVQF (acausal)", run_vqf_offline, "vqf"),
    "ahrs-madgwick": ("ahrs Madgwick", run_ahrs_madgwick, "AHRS"),
    "ahrs-mahony": ("ahrs Mahony", run_ahrs_mahony, "AHRS"),
    "ahrs-ekf": ("ahrs EKF (ENU, -acc)", run_ahrs_ekf, "AHRS"),
}
AHRS_PEERS = ("ahrs-madgwick", "ahrs-mahony", "ahrs-ekf")
BASELINE = "imufusion"


def peer_available(key: str) -> bool:
    import importlib.util
    mod = {"imufusion": "imufusion", "vqf": "vqf", "AHRS": "ahrs"}[PEERS[key][2]]
    return importlib.util.find_spec(mod) is not None


# ----------------------------------------------------------------------------- rotations and scoring

def _rot(q_wxyz: np.ndarray):
    from scipy.spatial.transform import Rotation
    return Rotation.from_quat(np.asarray(q_wxyz)[..., [1, 2, 3, 0]])


def _rms(x: np.ndarray) -> float:
    x = np.asarray(x, dtype=float)
    return float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")


def angle_errors_deg(q_est_wxyz: np.ndarray, q_true_wxyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Geodesic angle between estimate and truth, and the tilt error (angle between the two "up"
    directions seen in the body), degrees, row-wise. Rows with NaN give NaN."""
    bad = ~(np.all(np.isfinite(q_est_wxyz), 1) & np.all(np.isfinite(q_true_wxyz), 1))
    qe = np.where(bad[:, None], [1.0, 0, 0, 0], q_est_wxyz)
    qt = np.where(bad[:, None], [1.0, 0, 0, 0], q_true_wxyz)
    Re, Rt = _rot(qe), _rot(qt)
    ang = np.degrees((Re * Rt.inv()).magnitude())
    up_e, up_t = Re.inv().apply([0.0, 0.0, 1.0]), Rt.inv().apply([0.0, 0.0, 1.0])
    tilt = np.degrees(np.arccos(np.clip(np.sum(up_e * up_t, axis=1), -1.0, 1.0)))
    ang[bad], tilt[bad] = np.nan, np.nan
    return ang, tilt


def rmse_after_constant_frame_deg(q_est_wxyz: np.ndarray, q_true_wxyz: np.ndarray) -> float:
    """RMSE after the best constant rotation of the estimate's reference frame (a generous score for a
    peer whose earth frame is not ours: in orbit the peers' frame is defined by what they take for
    gravity and the field)."""
    ok = np.all(np.isfinite(q_est_wxyz), 1)
    if ok.sum() < 2:
        return float("nan")
    Re, Rt = _rot(q_est_wxyz[ok]), _rot(q_true_wxyz[ok])
    C = (Rt * Re.inv()).mean()
    return _rms(np.degrees(((C * Re) * Rt.inv()).magnitude()))


# ----------------------------------------------------------------------------- data

def _load_h5(path: str):
    import h5py
    with h5py.File(path, "r") as f:
        return {k: np.asarray(f[k]) for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement")}, \
            float(f.attrs["sampling_rate"])


@dataclass
class BroadTrial:
    name: str
    rate_hz: float
    imu: ImuArrays
    q_true_wxyz: np.ndarray      # (N, 4) sensor -> ENU (magnetic north), NaN where the optical track was lost
    movement: np.ndarray         # (N,) bool
    bias_rest_rad_s: np.ndarray  # mean gyro over the rest (movement == False) samples
    n_rest: int
    meas: object                 # fusion.types.Measurements (frame 'enu' truth, BROAD site)
    reader: str = "h5py"         # 'logs.importers.broad' or 'h5py'


def load_broad(trial: str, max_s: Optional[float]) -> BroadTrial:
    """A BROAD trial: arrays for the peers, Measurements for ours. Read with the project's importer
    (``logs.importers.broad.read_broad``: site, start date, units) when it is there, else with h5py
    here (the layout of shared/data/README.md; the same conversion: uT -> T, truth frame 'enu')."""
    import dataclasses as dc
    path = os.path.join(BROAD_DIR, trial + ".hdf5")
    try:
        from logs.importers.broad import read_broad
    except ImportError:
        read_broad = None
    if read_broad is not None:
        bt = read_broad(path)
        meas = bt.meas
        rate = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
        gyr, acc, mag = meas.omega_body_rad_s, meas.accel_body_m_s2, meas.b_body_T * 1e6
        q_all, mov_all = bt.q_truth_wxyz, bt.movement.astype(bool)
        reader = "logs.importers.broad"
    else:
        from fusion.types import Measurements, Site, Truth
        d, rate = _load_h5(path)
        gyr, acc, mag = d["imu_gyr"], d["imu_acc"], d["imu_mag"]
        q_all, mov_all = d["opt_quat"], d["movement"].astype(bool)
        t_ns = BROAD_START_T_NS + np.rint(np.arange(len(gyr)) * (1e9 / rate)).astype(np.int64)
        ok = np.all(np.isfinite(q_all), axis=1)
        truth = Truth(frame="enu", attitude_t_ns=t_ns[ok], q_ref_body_wxyz=q_all[ok])
        meas = Measurements(gyro_t_ns=t_ns, omega_body_rad_s=gyr, mag_t_ns=t_ns.copy(), b_body_T=mag * 1e-6,
                            accel_body_m_s2=acc, site=Site(BROAD_SITE_LAT_DEG, BROAD_SITE_LON_DEG, BROAD_SITE_ALT_M),
                            truth=truth, source=f"broad:{trial}")
        reader = "h5py"
    bias_rest = gyr[~mov_all].mean(axis=0)          # the rest mean from the whole trial
    # cropped: keep the rest at the start (the alignment needs it) and max_s seconds of movement after it
    first_move = int(np.argmax(mov_all))
    n = len(gyr) if max_s is None else min(len(gyr), first_move + int(round(max_s * rate)))
    if n < len(gyr):
        meas = dc.replace(meas, gyro_t_ns=meas.gyro_t_ns[:n], omega_body_rad_s=meas.omega_body_rad_s[:n],
                          mag_t_ns=meas.mag_t_ns[:n], b_body_T=meas.b_body_T[:n],
                          accel_body_m_s2=meas.accel_body_m_s2[:n])
    from fusion import field
    dip_deg = field.field_summary(meas.site.lat_deg, meas.site.lon_deg, meas.site.alt_m,
                                  int(meas.gyro_t_ns[0])).inclination_deg     # ahrs EKF's magnetic_ref
    imu = ImuArrays(gyr[:n], acc[:n], mag[:n], 1.0 / rate, dip_deg)
    return BroadTrial(trial, rate, imu, q_all[:n], mov_all[:n], bias_rest, int((~mov_all).sum()), meas, reader)


def sim_imu_arrays(meas, accel: str) -> ImuArrays:
    """The simulated log at the gyro rate for the peers: the magnetometer held from its last sample
    (T -> uT); the accelerometer zero ('zero': free fall, what an orbiting IMU reads) or a synthetic
    1 g reaction to a fixed eci 'up' from the true attitude ('synthetic': timing input only)."""
    from fusion.metrics import truth_attitude_at
    j = np.searchsorted(meas.mag_t_ns, meas.gyro_t_ns, side="right") - 1
    mag_uT = meas.b_body_T[np.clip(j, 0, len(meas.mag_t_ns) - 1)] * 1e6
    n = len(meas.gyro_t_ns)
    if accel == "zero":
        acc = np.zeros((n, 3))
    else:
        R, _ = truth_attitude_at(meas.truth, meas.gyro_t_ns)
        acc = R.inv().apply(np.array([0.0, 0.0, G_M_S2]))
    dt = float(np.median(np.diff(meas.gyro_t_ns))) * 1e-9
    return ImuArrays(meas.omega_body_rad_s, acc, mag_uT, dt, SIM_EKF_DIP_DEG)


def broad_config(meas=None):
    """Our config on BROAD: what `fusion run LOG --frame enu --declination 0` resolves (BROAD's north is
    magnetic; fusion.estimators.setup: the log names no sensor we have, so its numbers come from the
    data). Returns (config, note)."""
    from fusion.estimators import EstimatorConfig
    if meas is None:
        return EstimatorConfig(frame="enu", declination_deg=0.0), "declination_deg=0"
    from fusion.estimators.setup import RunOptions, resolve
    return resolve(meas, RunOptions(frame="enu", declination_deg=0.0)).config, "fusion run defaults, declination 0"


def real_sensor_config(meas, config):
    """The settings `fusion run` offers for real sensors without a profile (the same as
    tests/test_real_data.py): noise from the log's rest phases and field spread
    (``--noise-from-log``), the magnetometer for heading only with tilt from gravity
    (``--mag-model yaw``), keyframes every 0.5 s."""
    from fusion.calibrate import real_sensor_noise
    kf = 0.5
    return config.replace(keyframe_dt_s=kf, mag_model="yaw", **real_sensor_noise(meas, kf).overrides())


def declination_check(meas, config) -> tuple[bool, float]:
    """Does ``declination_deg=0`` change our reference field (is the option wired in)? And the IGRF
    declination at the site (deg): the heading offset ours carry when it is not."""
    from fusion import field
    from fusion.estimators.problem import build_problem
    short = slice_meas(meas, 1.0)
    decl = field.field_summary(meas.site.lat_deg, meas.site.lon_deg, meas.site.alt_m,
                               int(meas.gyro_t_ns[0])).declination_deg
    if getattr(config, "declination_deg", None) is None:
        return False, decl
    # against the same log resolved without the option (on the ground a sensor we do not know gets a local
    # field whose declination is set when it is resolved: replacing the config's field afterwards changes nothing)
    from fusion.estimators.setup import RunOptions, resolve
    b0 = build_problem(short, config).b_ref_T
    b1 = build_problem(short, resolve(short, RunOptions(frame=config.frame)).config).b_ref_T
    applied_deg = math.degrees(math.atan2(b1[0, 0], b1[0, 1]) - math.atan2(b0[0, 0], b0[0, 1]))
    return abs(applied_deg) > 0.5 * abs(decl) > 0.0, decl


# ----------------------------------------------------------------------------- child processes

def _child_main(spec_path: str) -> int:
    """Run one estimator ``repeat`` times in this (fresh) process; write times, RSS and the last result."""
    with open(spec_path, "rb") as fh:
        spec = pickle.load(fh)
    res: dict = {"error": None}
    try:
        with open(spec["input"], "rb") as fh:
            data = pickle.load(fh)
        if spec["kind"] == "peer":
            fn = PEERS[spec["name"]][1]
            x = data if spec.get("n") is None else data.head(spec["n"])
            res["rss_before_kib"] = current_rss_kib()
            med, times, out = median_time(lambda: fn(x), spec["repeat"])
        else:
            from fusion.estimators import get_estimator
            meas, config = data
            fn = get_estimator(spec["name"])
            if spec["name"] in JIT_ESTIMATORS:
                fn(slice_meas(meas, 60.0), config)            # numba cache load / compile, untimed
            res["rss_before_kib"] = current_rss_kib()
            med, times, out = median_time(lambda: fn(meas, config), spec["repeat"])
        res.update(times=times, median_s=med, peak_kib=peak_rss_kib(), out=out)
    except Exception as exc:  # reported in the table, not fatal
        res["error"] = f"{type(exc).__name__}: {exc}"
    with open(spec["output"], "wb") as fh:
        pickle.dump(res, fh, protocol=pickle.HIGHEST_PROTOCOL)
    return 0


def run_in_child(tmp: str, kind: str, name: str, input_path: str, repeat: int, n: Optional[int] = None,
                 timeout_s: float = 3600.0) -> dict:
    tag = f"{kind}-{name}"
    spec_path, out_path = os.path.join(tmp, tag + ".spec"), os.path.join(tmp, tag + ".out")
    with open(spec_path, "wb") as fh:
        pickle.dump({"kind": kind, "name": name, "input": input_path, "output": out_path, "repeat": repeat,
                     "n": n}, fh)
    try:
        p = subprocess.run([sys.executable, os.path.abspath(__file__), "--child", spec_path],
                           capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    if not os.path.exists(out_path):
        return {"error": f"child exited {p.returncode}: {(p.stderr or '').strip().splitlines()[-1:]}"}
    with open(out_path, "rb") as fh:
        return pickle.load(fh)


# ----------------------------------------------------------------------------- sections

def section_conventions(trial: Optional[BroadTrial], seconds: float) -> str:
    """Each mapping checked on BROAD, with the trap (unmapped / documented call) beside it."""
    out = ["## Peer frame conventions, checked on BROAD\n"]
    rows_doc = [
        ("imufusion 1.3.3", "`Ahrs.update(gyr_deg_s, acc_g, mag)`; `get_quaternion()`",
         "w,x,y,z; sensor -> earth of `settings.convention` (set as attribute: ENU)", "none (q_enu_sensor)"),
        ("vqf 2.1.2", "`VQF(Ts).updateBatch(gyr, acc, mag)['quat9D']`, `offlineVQF(...)['quat9D']`",
         "w,x,y,z; sensor -> ENU", "none"),
        ("ahrs 0.4 Madgwick", "`Madgwick(gyr, acc, mag, frequency).Q`", "w,x,y,z; sensor -> NWU",
         "q_enu_nwu (x) q (+90 deg about up)"),
        ("ahrs 0.4 Mahony", "`Mahony(gyr, acc, mag, frequency).Q`", "w,x,y,z; sensor -> ENU", "none"),
        ("ahrs 0.4 EKF", "`EKF(gyr, -acc, mag, frequency, frame='ENU', magnetic_ref=dip, q0=ecompass(+acc))`",
         "w,x,y,z; sensor -> ENU", "accelerometer negated in, q0 given"),
    ]
    out.append(md_table(["library", "call", "output (order; direction; earth frame)", "mapping applied here"],
                        rows_doc, "llll"))
    if trial is None:
        out.append("\nBROAD data not found: mappings not checked in this run.\n")
        return "\n".join(out)
    n = min(len(trial.imu), int(np.argmax(trial.movement)) + int(round(seconds * trial.rate_hz)))
    x = trial.imu.head(n)
    ok = trial.movement[:n] & np.all(np.isfinite(trial.q_true_wxyz[:n]), 1)
    qt = trial.q_true_wxyz[:n]

    def score(q):
        return _rms(angle_errors_deg(q, qt)[0][ok])

    rows = []
    checks = [
        ("imufusion", "convention set as attribute", lambda: run_imufusion(x).q_enu_sensor_wxyz,
         "`AhrsSettings(convention=CONVENTION_ENU)` keyword (ignored: NWU)",
         lambda: run_imufusion(x, convention_keyword=True).q_enu_sensor_wxyz),
        ("vqf-batch", "quat9D as is", lambda: run_vqf_batch(x).q_enu_sensor_wxyz, "-", None),
        ("vqf-offline", "quat9D as is", lambda: run_vqf_offline(x).q_enu_sensor_wxyz, "-", None),
        ("ahrs-madgwick", "NWU -> ENU applied", lambda: run_ahrs_madgwick(x).q_enu_sensor_wxyz,
         "`.Q` read as sensor -> ENU", "madgwick-raw"),
        ("ahrs-mahony", "`.Q` as is", lambda: run_ahrs_mahony(x).q_enu_sensor_wxyz,
         "`.Q` read as NWU and mapped", "mahony-nwu"),
        ("ahrs-ekf", "-acc and q0 = ecompass(+acc)", lambda: run_ahrs_ekf(x).q_enu_sensor_wxyz,
         "documented `EKF(frame='ENU')`, real acc", lambda: run_ahrs_ekf(x, documented_enu=True).q_enu_sensor_wxyz),
    ]
    q_inv_map = np.array([Q_ENU_NWU_WXYZ[0], 0.0, 0.0, -Q_ENU_NWU_WXYZ[3]])
    for key, used, fn, alt_name, alt in checks:
        if not peer_available(key):
            rows.append((PEERS[key][0], used, "not installed", alt_name, "-"))
            continue
        try:
            q = fn()
            e_used = score(q)
            if alt == "madgwick-raw":       # undo our mapping: the library's own output read as ENU
                e_alt = score(_quat_mult_wxyz(q_inv_map, q))
            elif alt == "mahony-nwu":
                e_alt = score(_quat_mult_wxyz(Q_ENU_NWU_WXYZ, q))
            elif alt is not None:
                e_alt = score(alt())
            else:
                e_alt = None
            rows.append((PEERS[key][0], used, fmt(e_used, ".1f"), alt_name, fmt(e_alt, ".1f")))
        except Exception as exc:
            rows.append((PEERS[key][0], used, f"{type(exc).__name__}", alt_name, "-"))
    out.append(f"\nRMSE (deg) over the movement samples of the first {n / trial.rate_hz:.0f} s of BROAD "
               f"{trial.name[:2]} (the rest before the movement and its first {seconds:.0f} s), heading included:\n")
    out.append(md_table(["peer", "as run here", "RMSE deg", "the trap / other reading", "RMSE deg"], rows,
                        "llrlr"))
    return "\n".join(out) + "\n"


def section_speed(meas, config, args, tmp: str, hours: float) -> tuple[str, dict]:
    """Speed and peak RSS; returns the markdown and our estimates (for the orbit accuracy section)."""
    n_gyro = len(meas.gyro_t_ns)
    x = sim_imu_arrays(meas, "synthetic")
    ours_in = os.path.join(tmp, "ours.pkl")
    peers_in = os.path.join(tmp, "peers.pkl")
    with open(ours_in, "wb") as fh:
        pickle.dump((meas, config), fh, protocol=pickle.HIGHEST_PROTOCOL)
    with open(peers_in, "wb") as fh:
        pickle.dump(x, fh, protocol=pickle.HIGHEST_PROTOCOL)
    n_ahrs = min(n_gyro, int(round(args.ahrs_slice * 1.0 / x.dt_s)) + 1)
    results: dict[str, dict] = {}
    ests: dict = {}
    for name in OUR_ESTIMATORS:
        r = run_in_child(tmp, "ours", name, ours_in, args.repeat)
        r.update(label=f"{name} (ours)", n=n_gyro, scale=1.0 / hours)
        results[name] = r
        if r.get("out") is not None:
            ests[name] = r["out"]
    for key, (label, _, _) in PEERS.items():
        if not peer_available(key):
            results[key] = {"error": "not installed", "label": label}
            continue
        n = n_ahrs if key in AHRS_PEERS else n_gyro
        r = run_in_child(tmp, "peer", key, peers_in, args.repeat, n=n if n < n_gyro else None)
        sim_s = (n - 1) * x.dt_s
        r.update(label=label + (f" ({_dur(sim_s)} slice, scaled)" if n < n_gyro else ""), n=n,
                 scale=3600.0 / sim_s)
        results[key] = r
    base = results.get(BASELINE, {})
    base_h = base["median_s"] * base["scale"] if base.get("median_s") else None
    rows = []
    for key, r in results.items():
        if r.get("error"):
            rows.append((r["label"], f"failed: {r['error'][:80]}", "", "", "", "", "", "", "", ""))
            continue
        s_h = r["median_s"] * r["scale"]
        lat = getattr(r.get("out"), "diagnostics", {}).get("latency") if key in OUR_ESTIMATORS else None
        rows.append((r["label"], fmt(s_h, ".2f"), f"{r['n'] / r['median_s']:,.0f}",
                     fmt(s_h / base_h, ".2f") if base_h else "-",
                     fmt(lat["p50_ms"], ".2f") if lat else "-", fmt(lat["p99_ms"], ".2f") if lat else "-",
                     fmt(lat.get("max_ms"), ".1f") if lat else "-",
                     fmt(r["peak_kib"] / 1024.0, ".0f"), fmt((r["peak_kib"] - r["rss_before_kib"]) / 1024.0, ".0f"),
                     " / ".join(f"{t * r['scale']:.2f}" for t in r["times"])))
    md = [f"## Speed and memory: one simulated orbit hour\n",
          f"Log: simulated orbit (seed {args.seed}), {meas.gyro_t_ns.size - 1} gyro intervals at 100 Hz, "
          f"{meas.mag_t_ns.size} magnetometer samples at 10 Hz, {args.duration:.0f} s "
          f"({'scaled to one hour' if hours != 1.0 else 'one hour'}). Medians of {args.repeat} runs, each "
          f"estimator in its own process. `ratio` = seconds per hour / imufusion's in this run (> 1: slower). "
          f"Ours include the IGRF reference field along the orbit (`build_problem`); mekf and thesis-kf get "
          f"one untimed numba warm-up call first. Peers: gyro and held magnetometer plus a synthetic 1 g "
          f"accelerometer (timing input only). Latency: per solver update (isam2 / fixed-lag). Peak RSS: the "
          f"child's VmHWM (its own peak; `ru_maxrss` would carry the parent's over fork + exec); Δ: over its "
          f"RSS after imports and loading the log (and the warm-up).\n",
          md_table(["estimator", "s per sim. hour", "gyro samples/s", "ratio to imufusion", "update p50 ms",
                    "update p99 ms", "update max ms", "peak RSS MiB", "Δ RSS MiB", "runs (s per hour)"], rows,
                   "lrrrrrrrrl")]
    return "\n".join(md) + "\n", ests


def _orbit_row(lab: str, q: np.ndarray, b: Optional[np.ndarray], meas, dt_s: float, gyro_ref_deg) -> tuple:
    """Outcome, NaN share, RMSE after a constant frame fit (truth epochs in the span, after the first
    quarter) and bias errors of one peer output on the orbit log."""
    n = len(q)
    t_truth = meas.truth.attitude_t_ns
    nan = ~np.all(np.isfinite(q), axis=1)
    t_g = meas.gyro_t_ns[:n]
    sel = (t_truth >= t_g[0]) & (t_truth <= t_g[-1])
    idx = np.searchsorted(t_g, t_truth[sel])
    t_rel = (t_truth[sel] - t_truth[0]) * 1e-9
    settled = t_rel >= 0.25 * t_rel[-1]
    q_at = q[idx][settled]
    qt = meas.truth.q_ref_body_wxyz[sel][settled]
    with np.errstate(invalid="ignore"):
        step = np.degrees(2 * np.arccos(np.clip(np.abs(np.sum(q[1:] * q[:-1], axis=1)), 0, 1)))
    ref = fmt(gyro_ref_deg.get(n) if gyro_ref_deg else None, "", missing="")
    if nan.all():
        outcome, e = "NaN from the first sample", None
    elif nan.any():
        outcome = f"NaN from t = {np.argmax(nan) * dt_s:.1f} s"
        e = rmse_after_constant_frame_deg(q_at, qt)
    elif np.nanmax(step) == 0.0:
        outcome, e = "output frozen at its initial attitude (its update returns the prior)", None
    else:
        e = rmse_after_constant_frame_deg(q_at, qt)
        g = float(ref) if ref not in ("", "-") else None
        if g is not None and abs(e - g) < 0.25 * g:
            outcome = f"drifts like gyro integration alone ({g:.1f} deg): no correction without gravity"
        elif e > 20.0:
            outcome = "does not track"
        elif g is not None and e > 1.5 * g:
            outcome = f"runs; worse than gyro integration alone ({g:.1f} deg)"
        else:
            outcome = "tracks (after a constant frame fit)"
    b_true = _truth_bias(meas, t_g)
    if b is None or b_true is None or nan.all():      # no attitude at all: its bias value means nothing
        b_fin, b_rms = None, None
    elif b.ndim == 1:
        b_fin, b_rms = float(np.linalg.norm(b - b_true[-1])) * DEG_H_PER_RAD_S, None
    else:
        keep = np.arange(n) >= n // 4
        b_fin = float(np.linalg.norm(b[-1] - b_true[-1])) * DEG_H_PER_RAD_S
        b_rms = _rms(np.linalg.norm(b[keep] - b_true[keep], axis=1)) * DEG_H_PER_RAD_S
    return (lab, outcome, f"{100.0 * nan.mean():.0f}", fmt(e, ".1f"), fmt(b_fin, ".1f"), fmt(b_rms, ".1f"))


def section_orbit(meas, ests: dict, args) -> str:
    """No gravity: what every estimator does with a zero accelerometer."""
    from fusion.metrics import accuracy
    rows = []
    for name in OUR_ESTIMATORS:
        est = ests.get(name)
        if est is None:
            rows.append((f"{name} (ours)", "failed (see the speed table)", "", "", "", ""))
            continue
        acc = accuracy(est, meas) or {}
        fin = acc.get("bias_error_final_deg_h")
        rms_b = acc.get("bias_rms_deg_h")
        outcome = "tracks (no accelerometer used in 'eci')"
        if name == "thesis-kf":
            outcome = "runs; its level, per-axis model is not an attitude estimate on a tumble (by design)"
        rows.append((f"{name} (ours)", outcome, "0", fmt(acc.get("attitude_rms_deg"), ".2f"),
                     fmt(float(np.linalg.norm(fin)) if fin else None, ".1f"),
                     fmt(float(np.linalg.norm(rms_b)) if rms_b else None, ".1f")))
    x = sim_imu_arrays(meas, "zero")
    n_ahrs = min(len(x), int(round(args.ahrs_slice / x.dt_s)) + 1)
    q_gyro = gyro_only_wxyz(meas)
    ref_row = _orbit_row("reference: gyro integration only, from the true start", q_gyro, None, meas, x.dt_s, None)
    gyro_ref_deg = {n: _orbit_row("", q_gyro[:n], None, meas, x.dt_s, None)[3] for n in {n_ahrs, len(x)}}
    rows.append(ref_row)
    for key, (label, fn, _) in PEERS.items():
        if not peer_available(key):
            rows.append((label, "not installed", "", "", "", ""))
            continue
        n = n_ahrs if key in AHRS_PEERS else len(x)
        xs = x.head(n)
        lab = label + (f" (first {_dur((n - 1) * x.dt_s)})" if n < len(x) else "")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                out = fn(xs)
        except Exception as exc:
            rows.append((lab, f"exception: `{type(exc).__name__}: {str(exc)[:70]}`", "-", "-", "-", "-"))
            continue
        rows.append(_orbit_row(lab, out.q_enu_sensor_wxyz, out.bias_rad_s, meas, x.dt_s, gyro_ref_deg))
    md = ["## In orbit: no gravity (the accelerometer reads zero)\n",
          f"The simulated orbit log above; the peers get a zero accelerometer (free fall) and the held "
          f"magnetometer; ahrs runs the first {_dur(args.ahrs_slice)}. Ours: RMSE against the eci truth "
          f"after the first quarter (`fusion.metrics.accuracy`). Peers have no eci frame: their RMSE is after "
          f"the best constant rotation of their output frame (a generous score), same window. Bias errors: "
          f"|b_est - b_true|, deg/h (final; RMS over the last three quarters).\n",
          md_table(["estimator", "what happens", "NaN rows %", "attitude RMSE deg", "bias err final deg/h",
                    "bias err RMS deg/h"], rows, "llrrrr")]
    return "\n".join(md) + "\n"


def _dur(seconds: float) -> str:
    return f"{seconds / 60:.0f} min" if seconds >= 120 else f"{seconds:.0f} s"


def gyro_only_wxyz(meas) -> np.ndarray:
    """Gyro integration from the true initial attitude (no bias removed): the reference for "the peer
    ignores its magnetometer". R_k = R_0 Exp(w_0 dt_0) ... Exp(w_k-1 dt_k-1), as a prefix product by
    doubling (log2 N vectorised passes)."""
    from scipy.spatial.transform import Rotation
    dt = np.diff(meas.gyro_t_ns) * 1e-9
    steps = Rotation.from_rotvec(meas.omega_body_rad_s[:-1] * dt[:, None])
    q = np.concatenate([meas.truth.q_ref_body_wxyz[:1][:, [1, 2, 3, 0]], steps.as_quat()])
    acc = Rotation.from_quat(q)
    shift = 1
    while shift < len(q):
        prev = acc[:-shift]
        acc = Rotation.concatenate([acc[:shift], prev * acc[shift:]])
        shift *= 2
    return acc.as_quat()[:, [3, 0, 1, 2]]


def _truth_bias(meas, t_ns):
    from fusion.metrics import truth_bias_at
    return truth_bias_at(meas.truth, t_ns) if meas.truth is not None else None


def truth_at_times(trial: BroadTrial, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The optical truth at arbitrary stamps ``t_ns`` (int64 ns on the log's clock), slerped between the two
    IMU samples around each stamp (BROAD's truth is synchronised with the IMU samples), and the mask of
    stamps that count: both neighbours tracked (finite) and both in ``movement``. An estimate whose stamp
    is not a sample stamp (ours: the gyro stamps less the modelled gyro delay, fusion.estimators.setup) is
    compared with the truth at ITS time: rounding such a stamp to a sample index is off by half a sample or
    more (a whole one where round-half-to-even alternates between the neighbours), 0.2-0.4 deg at BROAD's
    2 rad/s (tests/test_bench_scoring.py). The peers' stamps are the sample stamps: their truth is exact."""
    from scipy.spatial.transform import Rotation
    t_s = np.asarray(trial.meas.gyro_t_ns[:len(trial.imu)], dtype=np.int64)
    t = np.asarray(t_ns, dtype=np.int64)
    i = np.clip(np.searchsorted(t_s, t, side="right") - 1, 0, len(t_s) - 2)
    a = (t - t_s[i]).astype(float) / (t_s[i + 1] - t_s[i]).astype(float)
    inside = (a >= 0.0) & (a <= 1.0)
    q0, q1 = trial.q_true_wxyz[i], trial.q_true_wxyz[i + 1]
    ok = inside & np.all(np.isfinite(q0), 1) & np.all(np.isfinite(q1), 1)
    ok &= trial.movement[i] & trial.movement[i + 1]
    q = np.full((len(t), 4), np.nan)
    if ok.any():
        R0, R1 = _rot(q0[ok]), _rot(q1[ok])
        Ri = R0 * Rotation.from_rotvec((R0.inv() * R1).as_rotvec() * np.clip(a[ok], 0.0, 1.0)[:, None])
        q[ok] = Ri.as_quat()[:, [3, 0, 1, 2]]
    return q, ok


def _score_rows(trial: BroadTrial, t_ns: np.ndarray, q: np.ndarray, b: Optional[np.ndarray]):
    """RMSE total / tilt at stamps ``t_ns`` against the truth at those stamps (``truth_at_times``; movement
    & tracked ones), bias errors vs rest mean."""
    q_true, ok = truth_at_times(trial, t_ns)
    ang, tilt = angle_errors_deg(q[ok], q_true[ok])
    nan_pct = 100.0 * float(np.mean(~np.isfinite(ang))) if ang.size else float("nan")
    b_fin = b_rms = None
    if b is not None:
        if b.ndim == 1:
            b_fin = float(np.linalg.norm(b - trial.bias_rest_rad_s)) * DEG_H_PER_RAD_S
        else:
            b_fin = float(np.linalg.norm(b[-1] - trial.bias_rest_rad_s)) * DEG_H_PER_RAD_S
            b_rms = _rms(np.linalg.norm(b[ok] - trial.bias_rest_rad_s, axis=1)) * DEG_H_PER_RAD_S
    return (_rms(ang[np.isfinite(ang)]), _rms(tilt[np.isfinite(tilt)]), float(np.nanmax(ang)) if np.isfinite(ang).any()
            else float("nan"), int(ok.sum()), nan_pct, b_fin, b_rms)


BROAD_LAB_MAG_SIGMA_T = 2e-6      # second run of ours: the lab field differs from IGRF by ~6 uT and ~2 deg
BROAD_LAB_ESTIMATORS = ("isam2", "mekf")
THESIS_KF_NOTE = ("per-axis Euler model for a near-level FRD body; BROAD's IMU sits z-up (roll 180 deg in NED), "
                  "where body rates are not Euler rates")


def lab_field(trial: BroadTrial) -> dict:
    """The lab field seen through the optical truth: mean of R_enu_sensor b_sensor (uT), its dip and its
    declination from BROAD's (magnetic) north."""
    ok = np.all(np.isfinite(trial.q_true_wxyz), 1)
    b_enu = _rot(trial.q_true_wxyz[ok]).apply(trial.imu.mag_uT[ok]).mean(axis=0)
    return {"total_uT": float(np.linalg.norm(b_enu)),
            "dip_deg": math.degrees(math.atan2(-b_enu[2], math.hypot(b_enu[0], b_enu[1]))),
            "decl_deg": math.degrees(math.atan2(b_enu[0], b_enu[1]))}


def _our_rows(trial: BroadTrial, name: str, config, suffix: str) -> list[tuple]:
    from fusion.estimators import get_estimator
    n = len(trial.imu)
    t0 = time.perf_counter()
    try:
        est = get_estimator(name)(trial.meas, config)
    except Exception as exc:
        return [(f"{name}{suffix} (ours)", f"failed: `{type(exc).__name__}: {str(exc)[:60]}`", "", "", "", "", "", "",
                 "")]
    wall = time.perf_counter() - t0
    rows = []
    from fusion.estimators.dense import dense_estimate
    every = dense_estimate(est, trial.meas, config)        # what /fusion/imu holds: every gyro sample
    for e, lab in ((every, f"{name}{suffix} (ours, every sample)"), (est, f"{name}{suffix} (ours, epochs)"),
                   (est.filtered, f"{name}{suffix}, filtered (ours)")):
        if e is None:
            continue
        r = _score_rows(trial, e.t_ns, e.q_ref_body_wxyz, e.gyro_bias_body_rad_s)
        counts = e.diagnostics.get("counts", {}) or {}
        note = f"gravity factors {counts['gravity_used']}" if counts.get("gravity_used") else ""
        if name == "thesis-kf":
            note = THESIS_KF_NOTE
        rows.append((lab,) + _fmt_score(r) + (fmt(wall, ".1f") if e is est else "", note))
    return rows


def section_broad(trials: list[BroadTrial], args) -> str:
    config, cfg_note = broad_config(trials[0].meas)
    lab_cfg = config.replace(mag_sigma_T=BROAD_LAB_MAG_SIGMA_T)
    md = ["## Accuracy on BROAD (real data, optical truth)\n"]
    applied, decl = declination_check(trials[0].meas, config)
    lf = lab_field(trials[0])
    s = trials[0].meas.site
    site = (f"the BROAD lab (TU Berlin, {s.lat_deg} N {s.lon_deg} E, {s.alt_m:g} m; trials read with "
            f"`{trials[0].reader}`)")
    if applied:
        md.append(f"Ours: frame 'enu' at {site}, IGRF-14 field with `declination_deg=0` (magnetic north, as "
                  f"BROAD's truth).")
    else:
        md.append(f"Ours: frame 'enu' at {site}, IGRF-14 field. **NOTE: this build does not apply a zero "
                  f"declination ({cfg_note}: the option is absent or not wired into the reference field), so our "
                  f"heading is referenced to geographic north and every row of ours carries the IGRF "
                  f"declination there, {decl:+.1f} deg, as heading error.** BROAD's truth is magnetic north.")
    md.append(f"The lab field seen through the optical truth (trial {trials[0].name[:2]}): {lf['total_uT']:.1f} uT, "
              f"dip {lf['dip_deg']:.1f} deg, {lf['decl_deg']:+.1f} deg from BROAD's north; IGRF there: "
              f"{_igrf_total_uT(trials[0].meas):.1f} uT, dip {trials[0].imu.mag_dip_deg:.1f} deg. Ours fit the "
              f"full 3-D IGRF field, so a dip mismatch pulls their tilt; the peers take only heading from the "
              f"magnetometer. Rows `(ours, every sample)` / `(ours, epochs)`: what `fusion run LOG --frame enu "
              f"--declination 0` does (the log names no sensor we have: noise, field and priors from the data, "
              f"`mag_sigma_T` {config.mag_sigma_T * 1e9:.0f} nT on trial {trials[0].name[:2]}; BROAD's IMU is a "
              f"myon aktos-t), scored at every gyro sample (/fusion/imu) and at the estimator's epochs; rows "
              f"`lab sigma`: `mag_sigma_T` = {BROAD_LAB_MAG_SIGMA_T * 1e6:.0f} uT, the size of that mismatch; rows "
              f"`real-sensor settings`: what `fusion run --noise-from-log --mag-model yaw --keyframe-dt 0.5` "
              f"does (noise from the log's rest phases, magnetometer for heading only, tilt from gravity). "
              f"The peers are scored at every sample, all "
              f"over the `movement` samples with optical truth. Tilt = angle between the estimated and true "
              f"vertical. Bias error: |b_est - b_rest| (deg/h; final, and RMS over the scored samples) against "
              f"the mean gyro over the trial's rest samples (movement == False; BROAD documents it as the bias "
              f"for trial 05). ahrs EKF: `magnetic_ref` = IGRF dip at the lab.\n")
    for trial in trials:
        rows = []
        n = len(trial.imu)
        config, _ = broad_config(trial.meas)
        for name in OUR_ESTIMATORS:
            rows += _our_rows(trial, name, config, "")
        for name in BROAD_LAB_ESTIMATORS:
            rows += [r for r in _our_rows(trial, name, lab_cfg, ", lab sigma") if "filtered" not in r[0]]
        rs_cfg = real_sensor_config(trial.meas, config)
        for name in ("isam2", "batch", "mekf"):
            rows += _our_rows(trial, name, rs_cfg, ", real-sensor settings")
        for key, (label, fn, _) in PEERS.items():
            if not peer_available(key):
                rows.append((label, "not installed", "", "", "", "", "", "", ""))
                continue
            t0 = time.perf_counter()
            try:
                out = fn(trial.imu)
            except Exception as exc:
                rows.append((label, f"failed: `{type(exc).__name__}: {str(exc)[:60]}`", "", "", "", "", "", "", ""))
                continue
            wall = time.perf_counter() - t0
            r = _score_rows(trial, trial.meas.gyro_t_ns[:n], out.q_enu_sensor_wxyz, out.bias_rad_s)
            note = "bias: final integral term" if key == "ahrs-mahony" else ""
            rows.append((label,) + _fmt_score(r) + (fmt(wall, ".1f"), note))
        crop = f", cropped to {args.broad_max_s:.0f} s of movement" if args.broad_max_s else ""
        md.append(f"### BROAD {trial.name} ({n / trial.rate_hz:.0f} s at {trial.rate_hz:.3f} Hz{crop}; rest-mean "
                  f"bias {np.round(trial.bias_rest_rad_s, 4).tolist()} rad/s from {trial.n_rest} samples)\n")
        md.append(md_table(["estimator", "RMSE deg", "tilt RMSE deg", "max deg", "scored samples",
                            "bias err final deg/h", "bias err RMS deg/h", "wall s", "note"], rows, "lrrrrrrrl"))
        md.append("")
    return "\n".join(md) + "\n"


def _fmt_score(r) -> tuple:
    rmse, tilt, mx, n_ok, nan_pct, b_fin, b_rms = r
    rm = fmt(rmse, ".2f") + (f" ({nan_pct:.0f} % NaN)" if nan_pct and nan_pct > 0 else "")
    return (rm, fmt(tilt, ".2f"), fmt(mx, ".1f"), str(n_ok), fmt(b_fin, ".0f"), fmt(b_rms, ".0f"))


def _igrf_total_uT(meas) -> float:
    from fusion import field
    s = meas.site
    return field.field_summary(s.lat_deg, s.lon_deg, s.alt_m, int(meas.gyro_t_ns[0])).total_nT * 1e-3


def section_scaling(meas, config, plot_path: str) -> str:
    """iSAM2 / fixed-lag per-update latency against keyframes, from loops that keep every update."""
    import gtsam
    from fusion.estimators.fixed_lag import make_fixed_lag_loop
    from fusion.estimators.alignment import align
    from fusion.estimators.graph import GraphBuilder, isam2_params
    from fusion.estimators.problem import build_problem
    from fusion.estimators.isam2 import IncrementalGraph
    prob = build_problem(meas, config)
    al = align(prob, meas, config)
    loops = {"isam2": IncrementalGraph(prob, GraphBuilder(prob, config), al, gtsam.ISAM2(isam2_params(config)),
                                       config, fixed_lag=False)}
    _, _, loops["fixed-lag"] = make_fixed_lag_loop(meas, config)
    for loop in loops.values():
        for k in range(prob.n_keyframes - 1):
            loop.step(k)
    bin_size = max(50, prob.n_keyframes // 12)
    series = {}
    for name, loop in loops.items():
        k = np.asarray(loop.filt_k[1:])
        lat_ms = np.asarray(loop.latency_s[1:]) * 1e3
        series[name] = (k, lat_ms, latency_by_size(loop.latency_s[1:], bin_size))
    rows = []
    for (n, a50, a99), (_, b50, b99) in zip(series["isam2"][2], series["fixed-lag"][2]):
        rows.append((n * config.keyframes_per_update, f"{a50:.2f}", f"{a99:.2f}", f"{b50:.2f}", f"{b99:.2f}"))
    _plot_scaling(series, config, plot_path, len(meas.gyro_t_ns))
    md = ["## Scaling: per-update cost against the number of keyframes\n",
          f"Keyframes every {config.keyframe_dt_s:g} s, {config.keyframes_per_update} per update, fixed-lag "
          f"window {config.lag_s:g} s; one run each on the simulated log above (per-update latency = "
          f"`solver.update` + reading the newest state and its marginals). Bins of {bin_size} updates. "
          f"Plot: `{os.path.relpath(plot_path, os.path.dirname(HERE))}`.\n",
          md_table(["keyframes so far", "isam2 p50 ms", "isam2 p99 ms", "fixed-lag p50 ms", "fixed-lag p99 ms"],
                   rows, "rrrrr"),
          f"\n![per-update latency against keyframes]({os.path.basename(plot_path)})"]
    return "\n".join(md) + "\n"


def _plot_scaling(series: dict, config, path: str, n_gyro: int) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(8, 4.8), dpi=110)
    colours = {"isam2": "tab:blue", "fixed-lag": "tab:orange"}
    for name, (k, lat_ms, binned) in series.items():
        c = colours.get(name)
        ax.scatter(k, lat_ms, s=3, alpha=0.3, color=c, label=f"{name}: each update")
        if binned:
            n, p50, p99 = zip(*binned)
            n = np.asarray(n) * config.keyframes_per_update
            ax.plot(n, p50, "-o", color=c, ms=3, label=f"{name}: p50 per bin")
            ax.plot(n, p99, "--", color=c, label=f"{name}: p99 per bin")
    ax.set_yscale("log")
    ax.set_xlabel("keyframes in the graph (1 keyframe = %g s)" % config.keyframe_dt_s)
    ax.set_ylabel("per-update latency [ms]")
    ax.set_title(f"Per-update latency vs. keyframes: full-history iSAM2 and fixed-lag ({config.lag_s:g} s lag)\n"
                 f"(simulated orbit, {n_gyro} gyro samples; GTSAM {_v('gtsam')})", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", markerscale=2)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _v(dist: str) -> str:
    from common import dist_version
    return dist_version(dist)


# ----------------------------------------------------------------------------- main

def main(argv=None) -> int:
    sys.stdout.reconfigure(line_buffering=True)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="simulated seconds (default 3600)")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per estimator (median; default 3)")
    ap.add_argument("--ahrs-slice", type=float, default=600.0,
                    help="seconds of the simulated log given to ahrs (a Python loop; default 600), scaled")
    ap.add_argument("--broad-max-s", type=float, default=None, help="crop each BROAD trial to this many seconds")
    ap.add_argument("--check-s", type=float, default=60.0, help="seconds of BROAD 02 for the conventions table")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--plot", default=None, help="PNG path (default benchmarks/scaling_keyframes.png)")
    ap.add_argument("--skip", default="", help="comma list of sections to skip: conventions,speed,orbit,broad,scaling")
    ap.add_argument("--quick", action="store_true",
                    help="smoke test: --duration 300 --repeat 1 --ahrs-slice 30 --broad-max-s 15 --check-s 10, "
                         "BROAD trial 05 only")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return _child_main(args.child)
    if args.quick:
        args.duration, args.repeat, args.ahrs_slice = min(args.duration, 300.0), 1, min(args.ahrs_slice, 30.0)
        args.broad_max_s = args.broad_max_s or 15.0
        args.check_s = min(args.check_s, 10.0)
    plot = args.plot or os.path.join(HERE, "scaling_keyframes-quick.png" if args.quick else "scaling_keyframes.png")
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    args.ahrs_slice = min(args.ahrs_slice, args.duration)

    from fusion.estimators import config_from_profiles
    from fusion.sensors import get_gyro_profile, get_mag_profile
    from fusion.simulate.scenarios import simulate

    t_start = time.perf_counter()
    print("# Our estimators against imufusion, VQF and ahrs\n")
    print(f"Machine: {machine()}  ")
    print(f"Versions: {versions_line(CORE_DISTS)}, "
          f"{versions_line(PEER_DISTS)}, {versions_line(('h5py', 'psutil'))}  ")
    print(f"Load average at start: {load_average()}{'  (QUICK smoke run: short logs, 1 repeat)' if args.quick else ''}\n")

    meas = simulate("orbit", duration_s=args.duration, seed=args.seed)
    rate_hz = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
    config = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), rate_hz, frame="eci")
    hours = args.duration / 3600.0

    trials: list[BroadTrial] = []
    if {"conventions", "broad"} - skip:
        if all(os.path.exists(os.path.join(BROAD_DIR, t + ".hdf5")) for t in BROAD_TRIALS):
            names = BROAD_TRIALS[1:] if args.quick else BROAD_TRIALS      # quick: trial 05 only
            trials = [load_broad(t, args.broad_max_s) for t in names]
        else:
            print(f"BROAD not found in {os.path.normpath(BROAD_DIR)}: the BROAD sections are skipped.\n")

    timings: list[str] = []

    def timed_section(name: str, fn):
        t = time.perf_counter()
        md = fn()
        timings.append(f"{name} {time.perf_counter() - t:.0f} s")
        print(f"bench_peers: section {name}: {time.perf_counter() - t:.0f} s", file=sys.stderr, flush=True)
        print(md)

    if "conventions" not in skip:
        full02 = trials[0] if trials else None        # trial 02 (05 in --quick)
        if full02 is not None and args.broad_max_s and args.check_s > args.broad_max_s:
            args.check_s = args.broad_max_s
        timed_section("conventions", lambda: section_conventions(full02, args.check_s))
    ests: dict = {}
    if "speed" not in skip:
        def speed():
            with tempfile.TemporaryDirectory(prefix="bench_peers_") as tmp:
                md, got = section_speed(meas, config, args, tmp, hours)
            ests.update(got)
            return md
        timed_section("speed", speed)
    if "orbit" not in skip:
        if not ests:
            from fusion.estimators import get_estimator
            ests = {n: get_estimator(n)(meas, config) for n in OUR_ESTIMATORS}
        timed_section("orbit", lambda: section_orbit(meas, ests, args))
    if "broad" not in skip and trials:
        timed_section("broad", lambda: section_broad(trials, args))
    if "scaling" not in skip:
        timed_section("scaling", lambda: section_scaling(meas, config, plot))
    print(f"_bench_peers.py wall time {time.perf_counter() - t_start:.0f} s ({', '.join(timings)}); load average "
          f"at the end: {load_average()}._")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
