"""Plain-array data types that flow between the rooms (see shared DESIGN: logs -> Measurements ->
estimators -> Estimate -> writers/reports).

Conventions (README, "Frames and quaternions"):
- time: int64 nanoseconds since the Unix epoch (UTC), named ``*_t_ns`` (H3);
- quaternions: Hamilton, scalar first, named ``q_<to>_<from>_wxyz``; ``q_ref_body_wxyz`` rotates body
  coordinates into the reference frame (GTSAM ``nRb``, ROS ``orientation``);
- vectors: ``<quantity>_<frame>_<unit>``; the magnetic field is in tesla at this boundary.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from fusion.errors import ConfigError

REFERENCE_FRAMES = ("eci", "ned", "enu")


def _check_times(name: str, t_ns: np.ndarray, n: int) -> None:
    if t_ns.dtype != np.int64:
        raise ConfigError(f"{name}: expected int64 nanoseconds, got dtype {t_ns.dtype}")
    if t_ns.shape != (n,):
        raise ConfigError(f"{name}: expected shape ({n},), got {t_ns.shape}")


def _check_vec3(name: str, x: np.ndarray, n: int) -> None:
    if x.shape != (n, 3):
        raise ConfigError(f"{name}: expected shape ({n}, 3), got {x.shape}")


@dataclass(frozen=True)
class Site:
    """A fixed geodetic site (WGS-84): ground tests."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self):
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ConfigError(f"site latitude must be in [-90, 90] deg, got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 360.0:
            raise ConfigError(f"site longitude must be in [-180, 360] deg, got {self.lon_deg}")
        if not -12_000.0 <= self.alt_m <= 100_000_000.0:
            raise ConfigError(f"site altitude must be in metres above the ellipsoid, got {self.alt_m}")


@dataclass(frozen=True)
class Orbit:
    """An orbit given by a two-line element set, propagated with sgp4 (TEME output = our ``eci``)."""

    tle_line1: str
    tle_line2: str


@dataclass(frozen=True)
class GnssTrack:
    """Geodetic positions at any rate (NavSatFix), interpolated to sample times by the field module."""

    t_ns: np.ndarray          # (K,) int64
    lat_deg: np.ndarray       # (K,)
    lon_deg: np.ndarray       # (K,)
    alt_m: np.ndarray         # (K,)

    def __post_init__(self):
        _check_times("gnss t_ns", self.t_ns, len(self.t_ns))
        for nm in ("lat_deg", "lon_deg", "alt_m"):
            if getattr(self, nm).shape != self.t_ns.shape:
                raise ConfigError(f"gnss {nm}: expected shape {self.t_ns.shape}, got {getattr(self, nm).shape}")


@dataclass(frozen=True)
class Truth:
    """Simulated truth. Each series has its own time base; absent series are None."""

    frame: str                                        # reference frame: 'eci', 'ned' or 'enu'
    attitude_t_ns: np.ndarray                         # (N,) int64
    q_ref_body_wxyz: np.ndarray                       # (N, 4) body -> reference
    rate_t_ns: Optional[np.ndarray] = None            # (N2,) int64
    omega_body_rad_s: Optional[np.ndarray] = None     # (N2, 3)
    bias_t_ns: Optional[np.ndarray] = None            # (N3,) int64
    gyro_bias_body_rad_s: Optional[np.ndarray] = None  # (N3, 3)
    field_t_ns: Optional[np.ndarray] = None           # (N4,) int64
    b_ref_T: Optional[np.ndarray] = None              # (N4, 3) reference-frame field, tesla

    def __post_init__(self):
        if self.frame not in REFERENCE_FRAMES:
            raise ConfigError(f"truth frame: expected one of {REFERENCE_FRAMES}, got {self.frame!r}")
        n = len(self.attitude_t_ns)
        _check_times("truth attitude_t_ns", self.attitude_t_ns, n)
        if self.q_ref_body_wxyz.shape != (n, 4):
            raise ConfigError(f"truth q_ref_body_wxyz: expected shape ({n}, 4), got {self.q_ref_body_wxyz.shape}")
        for t_name, x_name in (("rate_t_ns", "omega_body_rad_s"), ("bias_t_ns", "gyro_bias_body_rad_s"),
                               ("field_t_ns", "b_ref_T")):
            t, x = getattr(self, t_name), getattr(self, x_name)
            if (t is None) != (x is None):
                raise ConfigError(f"truth {t_name} and {x_name} must be given together")
            if t is not None:
                _check_times(f"truth {t_name}", t, len(t))
                _check_vec3(f"truth {x_name}", x, len(t))


@dataclass(frozen=True)
class Reference:
    """Another estimator's output carried in the log (e.g. PX4's onboard EKF2 as ``/px4/attitude`` and
    ``/px4/gyro_bias``), set beside ours by ``fusion compare`` / ``fusion run``. Not truth: an estimate
    with its own errors. Either series may be absent (None)."""

    name: str                                          # e.g. 'PX4 EKF2 (onboard)'
    frame: str                                         # reference frame of the attitude: 'ned' or 'enu' ('eci')
    attitude_t_ns: Optional[np.ndarray] = None         # (N,) int64
    q_ref_body_wxyz: Optional[np.ndarray] = None       # (N, 4) body -> reference
    bias_t_ns: Optional[np.ndarray] = None             # (N2,) int64
    gyro_bias_body_rad_s: Optional[np.ndarray] = None  # (N2, 3)

    def __post_init__(self):
        if self.frame not in REFERENCE_FRAMES:
            raise ConfigError(f"reference frame: expected one of {REFERENCE_FRAMES}, got {self.frame!r}")
        if (self.attitude_t_ns is None) != (self.q_ref_body_wxyz is None):
            raise ConfigError("reference attitude_t_ns and q_ref_body_wxyz must be given together")
        if (self.bias_t_ns is None) != (self.gyro_bias_body_rad_s is None):
            raise ConfigError("reference bias_t_ns and gyro_bias_body_rad_s must be given together")
        if self.attitude_t_ns is not None:
            n = len(self.attitude_t_ns)
            _check_times("reference attitude_t_ns", self.attitude_t_ns, n)
            if self.q_ref_body_wxyz.shape != (n, 4):
                raise ConfigError(f"reference q_ref_body_wxyz: expected shape ({n}, 4), got {self.q_ref_body_wxyz.shape}")
        if self.bias_t_ns is not None:
            _check_times("reference bias_t_ns", self.bias_t_ns, len(self.bias_t_ns))
            _check_vec3("reference gyro_bias_body_rad_s", self.gyro_bias_body_rad_s, len(self.bias_t_ns))


@dataclass(frozen=True)
class Measurements:
    """What the estimators consume: gyro and magnetometer samples, a position source, optional truth.

    NaN components of ``b_body_T`` mean "not measured" (the log contract); readers keep such rows and
    count them in ``notes``; estimators skip them.
    """

    gyro_t_ns: np.ndarray                             # (N,) int64, strictly increasing
    omega_body_rad_s: np.ndarray                      # (N, 3) rad/s, body frame
    mag_t_ns: np.ndarray                              # (M,) int64, strictly increasing
    b_body_T: np.ndarray                              # (M, 3) tesla, body frame
    accel_body_m_s2: Optional[np.ndarray] = None      # (N, 3) at gyro_t_ns, when the log has it
    site: Optional[Site] = None
    orbit: Optional[Orbit] = None
    gnss: Optional[GnssTrack] = None
    truth: Optional[Truth] = None
    reference: Optional[Reference] = None             # another estimator's output in the log (not truth)
    source: str = ""                                  # file name or scenario, for messages
    sensor_profile: dict = field(default_factory=dict)  # e.g. {'gyro': 'mpu6050', 'mag': 'hmc5883l'}
    notes: dict = field(default_factory=dict)         # counters and warnings from the reader

    def __post_init__(self):
        n, m = len(self.gyro_t_ns), len(self.mag_t_ns)
        _check_times("gyro_t_ns", self.gyro_t_ns, n)
        _check_vec3("omega_body_rad_s", self.omega_body_rad_s, n)
        _check_times("mag_t_ns", self.mag_t_ns, m)
        _check_vec3("b_body_T", self.b_body_T, m)
        if self.accel_body_m_s2 is not None:
            _check_vec3("accel_body_m_s2", self.accel_body_m_s2, n)

    @property
    def has_position(self) -> bool:
        return self.site is not None or self.orbit is not None or self.gnss is not None

    def first(self, seconds: float) -> "Measurements":
        """The first ``seconds`` from the first gyro stamp: gyro, magnetometer and accelerometer rows; position
        and truth are kept whole (the metrics score only the estimate's span)."""
        t_end = int(self.gyro_t_ns[0]) + int(seconds * 1e9)
        g, m = self.gyro_t_ns <= t_end, self.mag_t_ns <= t_end
        return replace(self, gyro_t_ns=self.gyro_t_ns[g], omega_body_rad_s=self.omega_body_rad_s[g],
                       mag_t_ns=self.mag_t_ns[m], b_body_T=self.b_body_T[m],
                       accel_body_m_s2=None if self.accel_body_m_s2 is None else self.accel_body_m_s2[g])


@dataclass(frozen=True)
class Estimate:
    """What the estimators return: one row per estimate epoch.

    ``cov_att_rad2`` is the 3x3 attitude covariance about the REFERENCE frame's axes (the log contract's
    ``orientation_covariance``); ``cov_bias_rad2_s2`` is the gyro-bias covariance (body frame).
    """

    estimator: str
    frame: str
    t_ns: np.ndarray                                  # (K,) int64
    q_ref_body_wxyz: np.ndarray                       # (K, 4)
    gyro_bias_body_rad_s: np.ndarray                  # (K, 3)
    cov_att_rad2: np.ndarray                          # (K, 3, 3)
    cov_bias_rad2_s2: np.ndarray                      # (K, 3, 3)
    omega_body_rad_s: Optional[np.ndarray] = None     # (K, 3) bias-corrected rate at t_ns
    filtered: Optional["Estimate"] = None             # at-the-time estimates, for smoothers
    diagnostics: dict = field(default_factory=dict)

    def __post_init__(self):
        k = len(self.t_ns)
        _check_times("estimate t_ns", self.t_ns, k)
        if self.q_ref_body_wxyz.shape != (k, 4):
            raise ConfigError(f"estimate q_ref_body_wxyz: expected ({k}, 4), got {self.q_ref_body_wxyz.shape}")
        _check_vec3("estimate gyro_bias_body_rad_s", self.gyro_bias_body_rad_s, k)
        for nm in ("cov_att_rad2", "cov_bias_rad2_s2"):
            if getattr(self, nm).shape != (k, 3, 3):
                raise ConfigError(f"estimate {nm}: expected ({k}, 3, 3), got {getattr(self, nm).shape}")


@dataclass(frozen=True)
class FusedExtras:
    """Diagnostic rows written beside an ``Estimate`` (``logs.writer.write_fused``; computed in
    ``fusion.output_extras``): what the Foxglove layout plots besides the estimate itself. Absent
    series are None.

    - ``mag_t_ns`` / ``mag_residual_body_T``: measured minus predicted field (R_ref_body^T b_ref) at
      magnetometer epochs, body axes, tesla; ``mag_sigma_T`` the magnetometer sigma it is normalised by;
    - ``truth_t_ns`` / ``truth_q_ref_body_wxyz``: the true attitude (``/tf`` reference -> ``body_truth``);
    - ``error_t_ns`` / ``error_rotvec_ref_rad``: Log(R_est R_true^T), about the reference axes;
    - ``truth_bias_t_ns`` / ``truth_gyro_bias_body_rad_s``: the true bias, for outputs that copy no input
      log (a live recording; ``fusion run`` copies the input's ``/truth/gyro_bias``).
    """
    mag_t_ns: Optional[np.ndarray] = None                 # (M,) int64
    mag_residual_body_T: Optional[np.ndarray] = None      # (M, 3)
    mag_sigma_T: float = float("nan")
    truth_t_ns: Optional[np.ndarray] = None               # (N,) int64
    truth_q_ref_body_wxyz: Optional[np.ndarray] = None    # (N, 4)
    error_t_ns: Optional[np.ndarray] = None               # (K,) int64
    error_rotvec_ref_rad: Optional[np.ndarray] = None     # (K, 3)
    truth_bias_t_ns: Optional[np.ndarray] = None          # (B,) int64
    truth_gyro_bias_body_rad_s: Optional[np.ndarray] = None  # (B, 3)

    def __post_init__(self):
        for t_name, x_name in (("mag_t_ns", "mag_residual_body_T"), ("error_t_ns", "error_rotvec_ref_rad"),
                               ("truth_bias_t_ns", "truth_gyro_bias_body_rad_s")):
            t, x = getattr(self, t_name), getattr(self, x_name)
            if (t is None) != (x is None):
                raise ConfigError(f"extras {t_name} and {x_name} must be given together")
            if t is not None:
                _check_times(f"extras {t_name}", t, len(t))
                _check_vec3(f"extras {x_name}", x, len(t))
        if (self.truth_t_ns is None) != (self.truth_q_ref_body_wxyz is None):
            raise ConfigError("extras truth_t_ns and truth_q_ref_body_wxyz must be given together")
        if self.truth_t_ns is not None:
            _check_times("extras truth_t_ns", self.truth_t_ns, len(self.truth_t_ns))
            if self.truth_q_ref_body_wxyz.shape != (len(self.truth_t_ns), 4):
                raise ConfigError(f"extras truth_q_ref_body_wxyz: expected ({len(self.truth_t_ns)}, 4), "
                                  f"got {self.truth_q_ref_body_wxyz.shape}")
