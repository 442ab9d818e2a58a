"""Attitude truth as functions of time (H8): rigid-body dynamics and commanded profiles.

Every trajectory here answers two questions at any float time ``t_s`` (seconds since the scenario's
first sample): ``q_ref_body_wxyz(t_s)`` (N, 4) (Hamilton, scalar first, body -> reference, unit norm)
and ``omega_body_rad_s(t_s)`` (N, 3), the body rate relative to the reference frame, in body axes.
Sensor errors are added elsewhere (``fusion.simulate.sensor_models``).

Rigid body (Wertz, *Spacecraft Attitude Determination and Control*, sec. 16.1; Markley & Crassidis,
*Fundamentals of Spacecraft Attitude Determination and Control*, eqs. 3.20 and 3.81):

    dq_ref_body/dt = 1/2 q_ref_body (x) [0, omega_body]           (Hamilton product)
    I domega_body/dt = tau_body - omega_body x (I omega_body)       (Euler's equations)

integrated with scipy's DOP853 (rtol 1e-12, atol 1e-14) and evaluated with its 7th-order dense output,
so a simulated hour costs a few thousand steps whatever the sensor rate. The reference frame is treated
as inertial: ``eci`` for orbits; ``ned`` for the air-bearing table (Earth rate, 15 deg/h, is left out of
the dynamics; the scenario adds it to the sensed rate on request).

Torques (callables ``torque(t_s, R_ref_body, omega_body) -> (3,)``):
- gravity gradient (Markley & Crassidis eq. 3.155): ``tau = 3 mu / r^3 (r_hat_b x I r_hat_b)`` with
  ``r_hat_b = R_ref_body^T r_hat_ref``;
- a pendulum-like air-bearing table whose centre of mass sits ``r_cm_body_m`` from the bearing's centre
  of rotation: ``tau = r_cm_body x (m R_ref_body^T g_ref)`` (the thesis's eq. 3.31).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Optional, Protocol

import numpy as np
from scipy.integrate import DOP853, OdeSolution, solve_ivp

from fusion.constants import MU_EARTH_M3_S2, OMEGA_EARTH_RAD_S
from fusion.frames import quat_multiply_wxyz
from fusion.errors import ConfigError, FusionError
from fusion.sensors import readonly_array


# ----------------------------------------------------------------------------- quaternion helpers

def quat_wxyz_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices R_a_b from unit quaternions q_a_b (scalar first)."""
    q = np.asarray(q_wxyz, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    out[..., 0, 1] = 2.0 * (x * y - w * z)
    out[..., 0, 2] = 2.0 * (x * z + w * y)
    out[..., 1, 0] = 2.0 * (x * y + w * z)
    out[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    out[..., 1, 2] = 2.0 * (y * z - w * x)
    out[..., 2, 0] = 2.0 * (x * z - w * y)
    out[..., 2, 1] = 2.0 * (y * z + w * x)
    out[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return out


def quat_about_z_wxyz(angle_rad) -> np.ndarray:
    """(N, 4) quaternions of rotations by ``angle_rad`` about the z axis."""
    a = np.atleast_1d(np.asarray(angle_rad, dtype=float))
    out = np.zeros(a.shape + (4,))
    out[..., 0] = np.cos(0.5 * a)
    out[..., 3] = np.sin(0.5 * a)
    return out


def rotate_into_body(q_ref_body_wxyz: np.ndarray, v_ref: np.ndarray) -> np.ndarray:
    """v_body = R_ref_body^T v_ref, row-wise."""
    return np.einsum("nji,nj->ni", quat_wxyz_to_matrix(q_ref_body_wxyz), v_ref)


def random_quat_wxyz(rng: np.random.Generator) -> np.ndarray:
    """A quaternion uniform on SO(3) (normalised 4-D Gaussian; Shoemake's argument), w >= 0."""
    q = rng.standard_normal(4)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0.0 else -q


def random_unit_vector(rng: np.random.Generator) -> np.ndarray:
    """A direction uniform on the unit sphere."""
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def _cross3(a, b) -> np.ndarray:
    """a x b for 3-vectors (np.cross costs ~40 us a call; this is the integrator's inner loop)."""
    a0, a1, a2 = a
    b0, b1, b2 = b
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _rotmat_scalar(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([[1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
                     [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
                     [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)]])


# ----------------------------------------------------------------------------- Earth rate
# (normal gravity: fusion.constants.normal_gravity_m_s2)

def earth_rate_ned_rad_s(lat_deg: float) -> np.ndarray:
    """Earth's rotation rate resolved in the local NED frame: Omega [cos(lat), 0, -sin(lat)]."""
    lat = math.radians(lat_deg)
    return OMEGA_EARTH_RAD_S * np.array([math.cos(lat), 0.0, -math.sin(lat)])


# ----------------------------------------------------------------------------- bodies and torques

@dataclass(frozen=True, eq=False)
class RigidBody:
    """Mass properties of a rigid body about its centre of rotation, body axes."""

    inertia_body_kg_m2: np.ndarray            # (3, 3) symmetric positive definite
    mass_kg: float = 1.0

    def __post_init__(self):
        inertia = readonly_array(self.inertia_body_kg_m2, (3, 3), "inertia_body_kg_m2")
        if not np.allclose(inertia, inertia.T, rtol=0.0, atol=1e-12 * np.abs(inertia).max()):
            raise ConfigError(f"inertia_body_kg_m2: expected a symmetric matrix, got {inertia.tolist()}")
        eig = np.linalg.eigvalsh(inertia)
        if eig[0] <= 0.0:
            raise ConfigError(f"inertia_body_kg_m2: expected positive definite, got eigenvalues {eig}")
        if eig[2] > eig[0] + eig[1] * (1.0 + 1e-12):
            raise ConfigError(f"inertia_body_kg_m2: principal moments {eig} violate the triangle "
                              f"inequality I3 <= I1 + I2 (no physical body has them)")
        if not self.mass_kg > 0.0:
            raise ConfigError(f"mass_kg: expected > 0, got {self.mass_kg!r}")
        object.__setattr__(self, "inertia_body_kg_m2", inertia)
        inv = np.linalg.inv(inertia)
        inv.setflags(write=False)
        object.__setattr__(self, "_inertia_inv", inv)

    @property
    def inertia_inv_body(self) -> np.ndarray:
        return self._inertia_inv

    def angular_momentum_ref(self, q_ref_body_wxyz: np.ndarray, omega_body_rad_s: np.ndarray) -> np.ndarray:
        """(N, 3) angular momentum in the reference frame, R_ref_body I omega_body (kg m^2/s)."""
        h_body = np.asarray(omega_body_rad_s) @ self.inertia_body_kg_m2.T
        return np.einsum("nij,nj->ni", quat_wxyz_to_matrix(q_ref_body_wxyz), h_body)

    def kinetic_energy_J(self, omega_body_rad_s: np.ndarray) -> np.ndarray:
        """(N,) rotational kinetic energy 1/2 omega^T I omega."""
        w = np.asarray(omega_body_rad_s)
        return 0.5 * np.einsum("ni,ij,nj->n", w, self.inertia_body_kg_m2, w)


class Torque(Protocol):
    def __call__(self, t_s: float, R_ref_body: np.ndarray, omega_body_rad_s: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class HermitePosition:
    """Position r_ref(t) (m) from samples of position and velocity on a uniform grid, cubic Hermite.

    Fast scalar evaluation inside the integrator. For a 500 km orbit sampled every 10 s the
    interpolation error is below h^4/384 * r * n^4 ~ 0.3 mm (n = mean motion).
    """

    t0_s: float
    step_s: float
    r_m: np.ndarray       # (K, 3)
    v_m_s: np.ndarray     # (K, 3)

    def __call__(self, t_s: float) -> np.ndarray:
        k = len(self.r_m)
        u = (t_s - self.t0_s) / self.step_s
        i = min(max(int(math.floor(u)), 0), k - 2)
        return hermite_point(self.r_m[i], self.v_m_s[i], self.r_m[i + 1], self.v_m_s[i + 1], u - i, self.step_s)


def hermite_point(r0, v0, r1, v1, s: float, h: float) -> np.ndarray:
    """Cubic Hermite between (r0, v0) and (r1, v1) a step ``h`` apart, at the fraction ``s`` of the step."""
    s2, s3 = s * s, s * s * s
    return ((2.0 * s3 - 3.0 * s2 + 1.0) * r0 + (s3 - 2.0 * s2 + s) * h * v0
            + (-2.0 * s3 + 3.0 * s2) * r1 + (s3 - s2) * h * v1)


@dataclass(frozen=True, eq=False)
class GravityGradientTorque:
    """tau_body = 3 mu / r^3 (r_hat_body x I r_hat_body), r from ``position_ref_m(t_s)`` (m)."""

    body: RigidBody
    position_ref_m: Callable[[float], np.ndarray]
    mu_m3_s2: float = MU_EARTH_M3_S2

    def __call__(self, t_s, R_ref_body, omega_body_rad_s):
        r_ref = self.position_ref_m(t_s)
        r = math.sqrt(r_ref @ r_ref)
        r_hat_body = R_ref_body.T @ (r_ref / r)
        return 3.0 * self.mu_m3_s2 / r**3 * _cross3(r_hat_body, self.body.inertia_body_kg_m2 @ r_hat_body)


@dataclass(frozen=True, eq=False)
class PendulumTorque:
    """Centre-of-mass offset under gravity: tau_body = r_cm_body x (m R_ref_body^T g_ref).

    ``g_ref_m_s2`` is the gravity vector in the reference frame (NED: [0, 0, +g]). Its potential energy
    is ``U = -m g_ref . (R_ref_body r_cm_body)``; with the table's kinetic energy it is conserved.
    """

    mass_kg: float
    r_cm_body_m: np.ndarray       # (3,)
    g_ref_m_s2: np.ndarray        # (3,)

    def __call__(self, t_s, R_ref_body, omega_body_rad_s):
        return _cross3(self.r_cm_body_m, self.mass_kg * (R_ref_body.T @ self.g_ref_m_s2))

    def potential_energy_J(self, q_ref_body_wxyz: np.ndarray) -> np.ndarray:
        r_cm_ref = quat_wxyz_to_matrix(q_ref_body_wxyz) @ np.asarray(self.r_cm_body_m)
        return -self.mass_kg * (r_cm_ref @ np.asarray(self.g_ref_m_s2))


# ----------------------------------------------------------------------------- trajectories

class AttitudeTrajectory(Protocol):
    """What the scenarios need from a truth trajectory (t_s: float seconds since the first sample)."""

    def q_ref_body_wxyz(self, t_s: np.ndarray) -> np.ndarray: ...

    def omega_body_rad_s(self, t_s: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class ConstantAttitude:
    """A body at rest in the reference frame."""

    q0_ref_body_wxyz: np.ndarray

    def q_ref_body_wxyz(self, t_s):
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        q = np.asarray(self.q0_ref_body_wxyz, dtype=float)
        return np.tile(q / np.linalg.norm(q), (len(t), 1))

    def omega_body_rad_s(self, t_s):
        return np.zeros((len(np.atleast_1d(t_s)), 3))


@dataclass(frozen=True, eq=False)
class YawTurn:
    """Rest, a smooth turn of ``yaw_change_rad`` about the reference z axis (NED down), rest.

    Profile (zero rate and zero angular acceleration at both ends, peak rate 2 * change / duration):
        psi(tau) = change * (tau - sin(2 pi tau) / (2 pi)),  tau = (t - start) / duration in [0, 1]
        R_ref_body(t) = Rz(psi(t)) R_ref_body_0,   omega_body = R_ref_body_0^T [0, 0, dpsi/dt]
    """

    q0_ref_body_wxyz: np.ndarray
    yaw_change_rad: float
    turn_start_s: float
    turn_duration_s: float

    def _tau(self, t_s):
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        return np.clip((t - self.turn_start_s) / self.turn_duration_s, 0.0, 1.0)

    def yaw_rad(self, t_s) -> np.ndarray:
        tau = self._tau(t_s)
        return self.yaw_change_rad * (tau - np.sin(2.0 * np.pi * tau) / (2.0 * np.pi))

    def yaw_rate_rad_s(self, t_s) -> np.ndarray:
        tau = self._tau(t_s)
        return self.yaw_change_rad / self.turn_duration_s * (1.0 - np.cos(2.0 * np.pi * tau))

    def q_ref_body_wxyz(self, t_s):
        q0 = np.asarray(self.q0_ref_body_wxyz, dtype=float)
        return quat_multiply_wxyz(quat_about_z_wxyz(self.yaw_rad(t_s)), q0 / np.linalg.norm(q0))

    def omega_body_rad_s(self, t_s):
        R0 = quat_wxyz_to_matrix(np.asarray(self.q0_ref_body_wxyz, dtype=float) /
                                 np.linalg.norm(self.q0_ref_body_wxyz))
        return np.outer(self.yaw_rate_rad_s(t_s), R0.T[:, 2])


@dataclass(frozen=True, eq=False)
class RigidBodyTrajectory:
    """A rigid-body solution: held at its initial attitude and rate-free before ``t_start_s``
    (a platform held until release), free motion from ``t_start_s`` to ``t_end_s``."""

    t_start_s: float
    t_end_s: float
    q0_ref_body_wxyz: np.ndarray
    solution: object                 # scipy OdeSolution over [t_start_s, t_end_s]
    held_before_start: bool = False
    n_steps: int = 0

    def _state(self, t_s):
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if np.any(t > self.t_end_s + 1e-9) or (not self.held_before_start and np.any(t < self.t_start_s - 1e-9)):
            raise FusionError(f"rigid-body trajectory covers [{self.t_start_s}, {self.t_end_s}] s, "
                              f"asked for [{t.min()}, {t.max()}] s")
        free = t >= self.t_start_s
        y = np.empty((len(t), 7))
        y[~free, :4] = self.q0_ref_body_wxyz
        y[~free, 4:] = 0.0
        if np.any(free):
            y[free] = self.solution(np.minimum(t[free], self.t_end_s)).T
        return y

    def q_ref_body_wxyz(self, t_s):
        q = self._state(t_s)[:, :4]
        return q / np.linalg.norm(q, axis=1, keepdims=True)

    def omega_body_rad_s(self, t_s):
        return self._state(t_s)[:, 4:]


def _rigid_body_rhs(body: RigidBody, torque: Optional[Torque]):
    """f(t, y) of the state y = [q_ref_body_wxyz, omega_body_rad_s] (module docstring)."""
    inertia = body.inertia_body_kg_m2
    inertia_inv = body.inertia_inv_body

    def rhs(t, y):
        q = y[:4]
        w = y[4:]
        qw, qx, qy, qz = q
        wx, wy, wz = w
        dq = 0.5 * np.array([-qx * wx - qy * wy - qz * wz,
                             qw * wx + qy * wz - qz * wy,
                             qw * wy + qz * wx - qx * wz,
                             qw * wz + qx * wy - qy * wx])
        tau = -_cross3(w, inertia @ w)
        if torque is not None:
            qn = q / math.sqrt(q @ q)
            tau = tau + torque(t, _rotmat_scalar(qn), w)
        return np.concatenate([dq, inertia_inv @ tau])

    return rhs


def _initial_state(q0_ref_body_wxyz, omega0_body_rad_s) -> np.ndarray:
    q0 = np.asarray(q0_ref_body_wxyz, dtype=float)
    if q0.shape != (4,) or not np.isfinite(q0).all() or np.linalg.norm(q0) == 0.0:
        raise ConfigError(f"q0_ref_body_wxyz: expected a non-zero finite (4,) quaternion, got {q0}")
    q0 = q0 / np.linalg.norm(q0)
    w0 = np.asarray(omega0_body_rad_s, dtype=float)
    if w0.shape != (3,) or not np.isfinite(w0).all():
        raise ConfigError(f"omega0_body_rad_s: expected a finite (3,) vector, got {w0}")
    return np.concatenate([q0, w0])


def propagate_rigid_body(body: RigidBody, q0_ref_body_wxyz, omega0_body_rad_s, t_end_s: float, *,
                         torque: Optional[Torque] = None, t_start_s: float = 0.0,
                         held_before_start: bool = False, rtol: float = 1e-12,
                         atol: float = 1e-14) -> RigidBodyTrajectory:
    """Integrate quaternion kinematics + Euler's equations from ``t_start_s`` to ``t_end_s`` (DOP853).

    The state is [q_ref_body_wxyz, omega_body_rad_s]; the quaternion's norm drifts by ~rtol per step
    and is normalised at evaluation. ``atol`` 1e-14 is absolute on both quaternion (unitless) and rate
    (rad/s, a tumble is ~1e-1): the relative tolerance governs.
    """
    y0 = _initial_state(q0_ref_body_wxyz, omega0_body_rad_s)
    q0 = y0[:4]
    if not t_end_s > t_start_s:
        raise ConfigError(f"rigid-body propagation: expected t_end_s > t_start_s, got {t_end_s} <= {t_start_s}")
    rhs = _rigid_body_rhs(body, torque)
    sol = solve_ivp(rhs, (t_start_s, t_end_s), y0, method="DOP853",
                    rtol=rtol, atol=atol, dense_output=True)
    if not sol.success:
        raise FusionError(f"rigid-body integration failed: {sol.message}")
    return RigidBodyTrajectory(t_start_s, t_end_s, q0, sol.sol, held_before_start, len(sol.t) - 1)


class RigidBodyStepper:
    """The rigid body of ``propagate_rigid_body`` integrated forward as far as it is asked, with no end
    time: the same DOP853 steps (same tolerances, same step-size control), each step's dense output
    kept until ``forget_before`` drops it. A trajectory evaluated in consecutive pieces is bit for bit
    the trajectory evaluated at once (an interpolant is chosen per time as ``scipy.integrate.OdeSolution``
    chooses it, the step with t_old < t <= t_new), which is what lets the simulated orbit be produced
    block by block (``fusion.simulate.orbit``). Against ``propagate_rigid_body`` to a fixed end only
    the last step differs (solve_ivp shortens it to land on the end).
    """

    def __init__(self, body: RigidBody, q0_ref_body_wxyz, omega0_body_rad_s, *,
                 torque: Optional[Torque] = None, t_start_s: float = 0.0, rtol: float = 1e-12,
                 atol: float = 1e-14):
        y0 = _initial_state(q0_ref_body_wxyz, omega0_body_rad_s)
        self._solver = DOP853(_rigid_body_rhs(body, torque), t_start_s, y0, np.inf, rtol=rtol, atol=atol)
        self._ts = [float(t_start_s)]
        self._interpolants: list = []
        self.n_steps = 0

    @property
    def t_reached_s(self) -> float:
        return self._ts[-1]

    def _advance_to(self, t_s: float) -> None:
        while self._ts[-1] < t_s or not self._interpolants:
            msg = self._solver.step()
            if self._solver.status == "failed":
                raise FusionError(f"rigid-body integration failed: {msg}")
            self._ts.append(float(self._solver.t))
            self._interpolants.append(self._solver.dense_output())
            self.n_steps += 1

    def forget_before(self, t_s: float) -> None:
        """Drop the steps that end before ``t_s`` (no later evaluation may ask for times before it)."""
        k = int(np.searchsorted(self._ts, t_s, side="left")) - 1      # steps [0, k) end before t_s
        if k > 0:
            del self._ts[:k], self._interpolants[:k]

    def _state(self, t_s) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if not len(t):
            return np.zeros((0, 7))
        if t.min() < self._ts[0]:
            raise FusionError(f"rigid-body stepper: asked for t = {t.min()} s, before the steps it kept "
                              f"(from {self._ts[0]} s)")
        self._advance_to(float(t.max()))
        return np.atleast_2d(OdeSolution(np.array(self._ts), self._interpolants)(t).T)

    def q_ref_body_wxyz(self, t_s):
        q = self._state(t_s)[:, :4]
        return q / np.linalg.norm(q, axis=1, keepdims=True)

    def omega_body_rad_s(self, t_s):
        return self._state(t_s)[:, 4:]
