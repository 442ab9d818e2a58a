"""Gravity (accelerometer) direction factor for ground logs: the specific force at low dynamics points
up, which fixes roll and pitch (two degrees of freedom).

Model (body frame b, reference frame 'ned' or 'enu', specific force f in m/s^2)::

    f_body = R_ref_body^T (a_ref - g_ref) + noise,       g_ref = gravity, pointing DOWN
    at low dynamics (a_ref ~ 0):  f_body / |f_body| = R_ref_body^T up_ref

so the measured body direction of "up" is ``f / |f|`` (an accelerometer at rest reads +g along the
body axis that points up: BROAD's level IMU reads [0, 0, +9.82] with z up; PX4's FRD reads
[0, 0, -9.8] with z down: the same physics). The factor is GTSAM's
``AttitudeFactorRot3(key, nRef=Unit3(up_ref), model2, bMeasured=Unit3(f/|f|))``, whose error is zero
when ``R_ref_body * bMeasured == nRef`` (GTSAM_NOTES) and which carries 2 degrees of freedom (the
rotation about the vertical is not observed).

One factor per keyframe: the specific force of every gyro sample of the interval is moved into the END
keyframe's body frame with the gyro's partial rotation (as the magnetometer samples are,
factors/magnetometer.py) and averaged. Averaging in one frame is averaging in the (fixed) reference
frame, so a linear acceleration contributes only its mean over the interval, Delta v / T, and those
means telescope over consecutive intervals (their sum is v_end - v_start): the smoother, which links
the keyframes with the gyro, averages them away over many keyframes.

Gate (low dynamics): the interval is used when ``| |f_mean| - g | < gate_m_s2`` and the mean
bias-corrected rate is below ``max_rate_rad_s``. A horizontal acceleration of the gate's size tilts the
measured direction by up to gate / g, the default sigma (1.75 deg for a 0.3 m/s^2 gate). The rate gate
follows from the centripetal acceleration omega^2 r of a sensor r = 0.1 m from the rotation centre (a
hand-held or table-top IMU): it reaches the gate at omega = sqrt(gate / r) = 1.7 rad/s. In free fall
(an orbit: f ~ 0) the magnitude gate always rejects, so the factor is never used there.

At rest the specific force is gravity up to the accelerometer's own errors, and the gate-derived sigma
would throw that away (and with it the gyro bias that a still tilt reveals). A window counts as at rest
when the moved samples' spread about their mean is below 0.5 m/s^2 and the mean rate below 2 deg/s (the
rest thresholds of VQF: Laidig & Seel, "VQF: highly accurate IMU orientation estimation with bias
estimation and magnetic disturbance rejection", Information Fusion 91, 2023); it gets
``rest_sigma_rad``, by default 0.05 m/s^2 / g = 0.29 deg, a calibrated MEMS accelerometer's residual bias.

The windows, the gate and the rest test are ``fusion.estimators.gravity_windows`` (numpy only: the MEKF
uses them without gtsam); ``gravity_factor`` is the MEKF's model and the graph's before velocity states.

The graph's model (``velocity_gravity_factor``): the window means' errors are NOT independent. Window k's
mean specific force in the reference frame is gravity plus (v_k+1 - v_k) / T, so consecutive errors
telescope: over N windows their mean is (v_end - v_start) / (N T), which falls as 1 / N, not 1 / sqrt(N).
Measured against BROAD's optical truth (benchmarks/RESULTS.md, the README's tilt paragraph): a window's
mean direction is off by 0.37-0.50 deg per axis over 1 s, 0.14-0.28 over 2 s, 0.06-0.13 over 4 s. An
independent sigma per keyframe throws that structure away (and the gate threw away every window with
motion in it). So the graph carries the sensor's velocity V(k) (reference frame, m/s) at each keyframe and
each window is the 3-D measurement of a velocity change::

    v_k+1 - v_k = T (R_ref_body(k+1) f_mean_body - g up_ref) + e,    e ~ N(0, (sigma_a T)^2 I)

with sigma_a the window mean's error beyond the motion (an accelerometer's residual bias, 0.05 m/s^2;
its white noise averages to ~0.002 m/s^2 over a 1 s window of a phone-grade MEMS). A constant bias is
not white (N windows average it down as 1 / sqrt(N), which no data can do while the sensor does not
turn); a constant bias state A(0) (prior 0.05 m/s^2 per axis) was tried and measured, and is not in the
model: on BROAD 02 it moved the smoothed tilt 0.51 -> 0.54 deg (real-sensor settings RMSE 0.91 -> 1.02)
and made the simulated walk (whose accelerometer has no bias) too cautious (NEES 0.45 per dof).
The velocity is a carried sensor's: a first-order Gauss-Markov process (``velocity_markov_factor``: stationary ``SPEED_SIGMA_M_S`` per axis,
correlation time ``SPEED_CORRELATION_S``, Huber so a faster stretch gives way instead of pulling the
tilt), and a window at rest (the rest test above) stands still (``REST_SPEED_SIGMA_M_S``: a zero-velocity
update). An independent bound per keyframe (the first version of this model) told the smoother at every
keyframe anew that the velocity is near zero and so ruled out the velocity ramp that a tilt error makes
(g * tilt per second) far more firmly than a walker's velocity, which keeps its direction between turns,
allows: the tilt covariance came out ~2x too small in sigma (NEES 3.3-4.4 per 2 dof on the simulated walk).
The price: a sensor turned by hand on the spot (BROAD) reverses its velocity within ~1 s, faster than
the 3 s, and the filtered / fixed-lag tilt there leans on the bound less (BROAD 02: 0.97 -> 1.21 deg; the
smoothed tilt is unchanged); one correlation time does not fit every motion (10 s, a walker's leg alone,
gave 1.34 there and 1.73 -> 1.97 deg tilt on the front-pocket phone trial; 3 s gives 1.75).
The smoother then averages the specific force in the reference frame over as long as the velocity bound
allows, with the attitude it estimates (gyro, field and gravity together) rather than a gyro
extrapolation: VQF's low-pass of the accelerometer in an almost-inertial frame (Laidig & Seel 2023), as
a smoother. No magnitude or rate gate is needed: the motion is modelled, not gated. Position is not
estimated (it is unobservable without an aid and would drift).

A ``CustomFactor`` (3 keys, one per keyframe: GTSAM_NOTES' cost is for per-sample factors): no factor in
the GTSAM 4.3 wheel relates a Rot3, two velocities and a body-frame specific force (ImuFactor needs Pose3
states and position).
"""
from __future__ import annotations

import math

import gtsam
import numpy as np

from fusion.constants import G0_M_S2   # standard gravity, when the site is not known
from fusion.constants import (ACCEL_SIGMA_M_S2, REST_SPEED_SIGMA_M_S, SPEED_CORRELATION_S,  # noqa: F401
                              SPEED_HUBER_K, SPEED_SIGMA_M_S)

DEFAULT_GATE_M_S2 = 0.3
DEFAULT_LEVER_M = 0.1               # sensor offset from the rotation centre assumed by the rate gate
DEFAULT_MAX_RATE_RAD_S = math.sqrt(DEFAULT_GATE_M_S2 / DEFAULT_LEVER_M)
DEFAULT_SIGMA_RAD = DEFAULT_GATE_M_S2 / G0_M_S2
DEFAULT_REST_SIGMA_RAD = 0.05 / G0_M_S2                 # a MEMS accelerometer's residual bias, 0.05 m/s^2
# the carried sensor's velocity model: defined in fusion/constants.py (setup prints them with their sources)



def predict_up_body(R_ref_body: gtsam.Rot3, up_ref_unit: np.ndarray) -> np.ndarray:
    """Predicted body-frame direction of 'up' (what f / |f| measures at rest): R^T up_ref."""
    return R_ref_body.unrotate(np.asarray(up_ref_unit, dtype=float))


def gravity_factor(key_R: int, f_body_m_s2: np.ndarray, up_ref_unit: np.ndarray,
                   sigma_rad: float) -> gtsam.AttitudeFactorRot3:
    """AttitudeFactorRot3 on ``key_R`` from a (low-dynamics) specific force in the body frame."""
    f = np.asarray(f_body_m_s2, dtype=float)
    n = float(np.linalg.norm(f))
    if not (n > 0.0 and math.isfinite(n)):
        raise ValueError(f"gravity factor: expected a finite non-zero specific force, got {f.tolist()}")
    if not sigma_rad > 0.0:
        raise ValueError(f"gravity factor: expected sigma > 0 rad, got {sigma_rad!r}")
    return gtsam.AttitudeFactorRot3(key_R, gtsam.Unit3(np.asarray(up_ref_unit, dtype=float)),
                                    gtsam.noiseModel.Isotropic.Sigma(2, float(sigma_rad)),
                                    gtsam.Unit3(f / n))


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def velocity_gravity_factor(key_R: int, key_v0: int, key_v1: int, f_body_m_s2: np.ndarray, up_ref_unit: np.ndarray,
                            g_m_s2: float, T_s: float, sigma_a_m_s2: float) -> gtsam.CustomFactor:
    """The window's velocity change (module docstring): error v1 - v0 - T (R f - g up), m/s, 3-D.

    Jacobians: R retracts as R Exp(xi), so d(R f)/dxi = -R [f]x and d(error)/dxi = T R [f]x."""
    f = np.asarray(f_body_m_s2, dtype=float).copy()
    if not (f.shape == (3,) and np.all(np.isfinite(f))):
        raise ValueError(f"velocity gravity factor: expected a finite specific force (3,), got {f.tolist()}")
    if not (T_s > 0.0 and sigma_a_m_s2 > 0.0):
        raise ValueError(f"velocity gravity factor: expected T > 0 s and sigma > 0 m/s^2, got {T_s!r}, "
                         f"{sigma_a_m_s2!r}")
    g_up = float(g_m_s2) * np.asarray(up_ref_unit, dtype=float)
    Tfx = T_s * _skew(f)
    minus_I, plus_I = np.asfortranarray(-np.eye(3)), np.asfortranarray(np.eye(3))   # built once, not per call

    def error(this, values, H):
        Rm = values.atRot3(key_R).matrix()
        e = values.atVector(key_v1) - values.atVector(key_v0) - T_s * (Rm @ f - g_up)
        if H is not None:
            H[0] = np.asfortranarray(Rm @ Tfx)
            H[1] = minus_I
            H[2] = plus_I
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, float(sigma_a_m_s2) * T_s),
                              gtsam.KeyVector([key_R, key_v0, key_v1]), error)


def velocity_prior_factor(key_v: int, sigma_m_s: float, huber_k: float = SPEED_HUBER_K) -> gtsam.PriorFactorVector:
    """The bound on a carried sensor's velocity: N(0, sigma^2 I) per axis, Huber beyond ``huber_k`` sigma."""
    if not sigma_m_s > 0.0:
        raise ValueError(f"velocity prior: expected sigma > 0 m/s, got {sigma_m_s!r}")
    model = gtsam.noiseModel.Isotropic.Sigma(3, float(sigma_m_s))
    if huber_k > 0:
        model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k), model)
    return gtsam.PriorFactorVector(key_v, np.zeros(3), model)


def velocity_markov_factor(key_v0: int, key_v1: int, T_s: float, sigma_m_s: float = SPEED_SIGMA_M_S,
                           tau_s: float = SPEED_CORRELATION_S,
                           huber_k: float = SPEED_HUBER_K) -> gtsam.CustomFactor:
    """A carried sensor's velocity as a first-order Gauss-Markov process (stationary sigma ``sigma_m_s`` per
    axis, correlation time ``tau_s``): v1 = phi v0 + w, phi = exp(-T / tau), w ~ N(0, sigma^2 (1 - phi^2) I).

    A walker's velocity is not independent from keyframe to keyframe: it keeps its direction between
    turns. Independent per-keyframe bounds would each tell the smoother again that the velocity is near
    zero, and a tilt error (a velocity ramp of g * tilt per second) would be ruled out by N such
    measurements as if they were independent: the covariance of the tilt came out ~3.5x too small
    (NEES 7.4 per 2 dof on the simulated walk). The process carries the bound once per correlation time.

    A ``CustomFactor`` (2 keys, linear): GTSAM's BetweenFactorVector is v1 - v0, phi = 1 only."""
    if not (T_s > 0.0 and sigma_m_s > 0.0 and tau_s > 0.0):
        raise ValueError(f"velocity process: expected T > 0 s, sigma > 0 m/s and tau > 0 s, got {T_s!r}, "
                         f"{sigma_m_s!r}, {tau_s!r}")
    phi = math.exp(-T_s / tau_s)
    model = gtsam.noiseModel.Isotropic.Sigma(3, float(sigma_m_s) * math.sqrt(1.0 - phi * phi))
    if huber_k > 0:
        model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k), model)
    H0 = np.asfortranarray(-phi * np.eye(3))
    H1 = np.asfortranarray(np.eye(3))

    def error(this, values, H):
        if H is not None:
            H[0] = H0
            H[1] = H1
        return values.atVector(key_v1) - phi * values.atVector(key_v0)

    return gtsam.CustomFactor(model, gtsam.KeyVector([key_v0, key_v1]), error)
