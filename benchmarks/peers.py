"""The peer libraries as ``bench_peers.py``, ``bench_phones.py`` and ``bench_end_to_end.py`` call them: inputs
(``ImuArrays``), one runner per peer (imufusion, VQF online and offline, ahrs Madgwick / Mahony / EKF) with
its frame conventions mapped to ours (sensor -> ENU, w,x,y,z), and ``PEERS`` by name. Not a benchmark itself.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

G_M_S2 = 9.80665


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
