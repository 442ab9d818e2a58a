"""A phone carried by a person walking indoors: attitude, position and acceleration as functions of
time (H8), the building's magnetic field, and the irregular sample clock of a phone's sensors.

Frames: ``enu`` (the site's local East-North-Up, treated as inertial like ``ned`` in the lab scenarios),
``walker`` (x forward along the walking direction, y left, z up, origin at the hip), ``body`` (the phone:
Android's convention, x right, y towards the top edge, z out of the screen).

Attitude (a chain of rotations about fixed axes, so the body rate is exact and analytic):

    R_enu_body(t) = Rz(psi + gamma) Ry(alpha) Rx(beta) R_walker_phone0,   R_walker_phone0 = Rz(-90 deg)
    omega_body    = R0^T [ Rx(beta)^T ( Ry(alpha)^T z (dpsi + dgamma) + y dalpha ) + x dbeta ]

``R_walker_phone0`` is the phone lying flat, screen up, top edge forward. ``psi`` is the walker's heading
(ENU yaw), ``alpha`` the pitch about the walker's left axis (+90 deg: top edge down), ``beta`` a roll about
the forward axis, ``gamma`` a yaw of the phone against the walker. Each motion sets the three angles
and the phone's offset from the hip ``r_walker_m`` as smooth functions of time:

- ``rest``: the phone lies flat on a table, the person stands (no gait, no turning);
- ``texting``: held in front at chest height, top edge raised 35 deg, a slow hand wobble (3-5 deg at
  0.07-0.21 Hz) plus the gait's small bounce (1-2 deg at the step and stride frequencies);
- ``swinging``: in the hand of a swinging arm (0.62 m from the shoulder): +-48 deg at the stride frequency
  (1 Hz) plus a 6 deg second harmonic, ~300-380 deg/s peak;
- ``pocket``: in a trouser pocket, top edge down, following the thigh: +-24 deg at the stride frequency
  (~150-200 deg/s peak).

Phases follow each other with a smooth (quintic "smootherstep", C2) blend of the angles, the offset and
the walking speed over ``transition_s``, so rate and acceleration stay continuous. The walker walks at
``speed_m_s`` (+-6 % at the step frequency, 2 Hz) round a corridor loop: legs of 11 s and 6 s joined by
smooth 90 deg left turns of 2.5 s (peak 72 deg/s); during ``rest`` the walk (and its clock) stops.

Position: p_enu = p_walker + Rz(psi) r_walker, with p_walker the time integral of the walking velocity
(trapezoid on a 2 ms grid, linearly interpolated: ~1e-6 m, far below the field's length scale; the
acceleration is analytic):

    a_enu = a_walker + Rz(psi) [ r'' + 2 dpsi z x r' + ddpsi z x r - dpsi^2 (r_x, r_y, 0) ]

The accelerometer senses f_body = R_enu_body^T (a_enu + [0, 0, g]).

The building's field along the walk is ``fusion.simulate.building``; the phone's irregular clock is
``fusion.simulate.sensor_models.irregular_times_ns``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.integrate import cumulative_trapezoid

from fusion.errors import ConfigError
from fusion.frames import quat_multiply_wxyz
from fusion.simulate.dynamics import quat_about_z_wxyz, quat_wxyz_to_matrix
from fusion.units import DEG2RAD

MOTIONS = ("rest", "texting", "swinging", "pocket")
DEFAULT_PHASES = (("texting", 20.0), ("swinging", 15.0), ("pocket", 15.0))   # cycled over the run
STEP_HZ = 2.0                          # steps per second (normal walking: 1.8-2.0)
STRIDE_HZ = STEP_HZ / 2.0              # one arm / leg cycle per two steps
SPEED_M_S = 1.3                        # normal indoor walking pace
TRANSITION_S = 2.0                     # blend between motions
LEGS_S = (11.0, 6.0)                   # corridor legs (walking time), alternating
TURN_S = 2.5                           # a 90 deg left turn at each corner
POSITION_GRID_S = 2e-3
_MOUNT_Q_WXYZ = quat_about_z_wxyz(-0.5 * math.pi)[0]      # R_walker_phone0: flat, screen up, top forward


# ----------------------------------------------------------------------------- second-order jets

@dataclass(frozen=True, eq=False)
class Jet:
    """A signal and its first two time derivatives (arrays of one shape). Forward-mode differentiation
    of the closed-form motion, written out because it needs only +, * and composition with sin / cos /
    polynomials (an autodiff library such as jax is not a dependency of this project)."""

    v: np.ndarray
    d1: np.ndarray
    d2: np.ndarray

    @staticmethod
    def const(c, like: np.ndarray) -> "Jet":
        z = np.zeros_like(like, dtype=float)
        return Jet(z + c, z, z)

    def __add__(self, o):
        if isinstance(o, Jet):
            return Jet(self.v + o.v, self.d1 + o.d1, self.d2 + o.d2)
        return Jet(self.v + o, self.d1, self.d2)

    __radd__ = __add__

    def __sub__(self, o):
        return self + (-1.0) * o

    def __mul__(self, o):
        if isinstance(o, Jet):
            return Jet(self.v * o.v, self.d1 * o.v + self.v * o.d1,
                       self.d2 * o.v + 2.0 * self.d1 * o.d1 + self.v * o.d2)
        return Jet(self.v * o, self.d1 * o, self.d2 * o)

    __rmul__ = __mul__

    def compose(self, f, df, ddf) -> "Jet":
        """f(self): chain rule to second order."""
        return Jet(f(self.v), df(self.v) * self.d1, ddf(self.v) * self.d1 ** 2 + df(self.v) * self.d2)

    def sin(self) -> "Jet":
        return self.compose(np.sin, np.cos, lambda x: -np.sin(x))

    def cos(self) -> "Jet":
        return self.compose(np.cos, lambda x: -np.sin(x), lambda x: -np.cos(x))


def _time(t_s) -> Jet:
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    return Jet(t, np.ones_like(t), np.zeros_like(t))


def _sines(t: Jet, const: float, terms) -> Jet:
    """const + sum A sin(2 pi f t + phi) for (A, f_hz, phi_rad) in terms."""
    out = Jet.const(const, t.v)
    for a, f, phi in terms:
        out = out + a * (2.0 * math.pi * f * t + phi).sin()
    return out


def _smootherstep(x: Jet) -> Jet:
    """S(x) = 6x^5 - 15x^4 + 10x^3 on [0, 1], 0 before, 1 after (C2)."""
    def f(u):
        u = np.clip(u, 0.0, 1.0)
        return u ** 3 * (u * (6.0 * u - 15.0) + 10.0)

    def df(u):
        inside = (u > 0.0) & (u < 1.0)
        return np.where(inside, 30.0 * u ** 2 * (1.0 - u) ** 2, 0.0)

    def ddf(u):
        inside = (u > 0.0) & (u < 1.0)
        return np.where(inside, 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u), 0.0)

    return x.compose(f, df, ddf)


def _smootherstep_integral(u: np.ndarray) -> np.ndarray:
    """int_{-inf}^{u} S: 0 before 0, u^6 - 3u^5 + 5/2 u^4 on [0, 1], 1/2 + (u - 1) after."""
    c = np.clip(u, 0.0, 1.0)
    return c ** 4 * (c * (c - 3.0) + 2.5) + np.maximum(u - 1.0, 0.0)


# ----------------------------------------------------------------------------- the motion

@dataclass(frozen=True, eq=False)
class _Pose:
    alpha: Jet
    beta: Jet
    gamma: Jet
    r: tuple            # (Jet, Jet, Jet) phone offset from the hip, walker axes, m


def _arm(t: Jet, joint, length_m: float, theta: Jet):
    """A point ``length_m`` down a limb hinged at ``joint`` (walker axes) swung by theta about y."""
    return (joint[0] + (-length_m) * theta.sin(), Jet.const(joint[1], t.v) + 0.0 * theta,
            joint[2] + (-length_m) * theta.cos())


def _pose(kind: str, t: Jet, ph: np.ndarray) -> _Pose:
    """The phone's angles and offset for one motion (ph: the seed's gait phases, rad)."""
    d = DEG2RAD
    if kind == "rest":
        z = Jet.const(0.0, t.v)
        return _Pose(z, z, z, (z + 0.45, z - 0.10, z - 0.25))
    if kind == "texting":
        alpha = _sines(t, -35.0 * d, [(4.0 * d, 0.21, ph[0]), (1.5 * d, STEP_HZ, ph[1])])
        beta = _sines(t, 0.0, [(3.0 * d, 0.13, ph[2]), (1.0 * d, STRIDE_HZ, ph[3])])
        gamma = _sines(t, 0.0, [(5.0 * d, 0.07, ph[4]), (2.0 * d, STRIDE_HZ, ph[5])])
        r = (_sines(t, 0.30, [(0.01, 0.21, ph[0])]), _sines(t, -0.05, [(0.01, 0.13, ph[2])]),
             Jet.const(0.35, t.v))
        return _Pose(alpha, beta, gamma, r)
    if kind == "swinging":
        theta = _sines(t, 0.0, [(48.0 * d, STRIDE_HZ, ph[6]), (6.0 * d, 2.0 * STRIDE_HZ, ph[7])])
        beta = _sines(t, 90.0 * d, [(8.0 * d, STRIDE_HZ, ph[6] + 0.6)])
        gamma = _sines(t, 0.0, [(8.0 * d, STRIDE_HZ, ph[6] + 1.2)])
        return _Pose(theta + 90.0 * d, beta, gamma, _arm(t, (0.0, -0.22, 0.45), 0.62, theta))
    if kind == "pocket":
        theta = _sines(t, 0.0, [(24.0 * d, STRIDE_HZ, ph[8]), (4.0 * d, 2.0 * STRIDE_HZ, ph[9])])
        beta = _sines(t, -90.0 * d, [(3.0 * d, STRIDE_HZ, ph[8] + 0.4)])
        gamma = Jet.const(10.0 * d, t.v)
        return _Pose(theta + 90.0 * d, beta, gamma, _arm(t, (0.0, -0.16, -0.05), 0.22, theta))
    raise ConfigError(f"handheld motion: expected one of {MOTIONS}, got {kind!r}")


def check_phases(phases) -> tuple:
    """Validate ``[(motion, duration_s), ...]``: known motions, durations >= the blend time."""
    try:
        out = tuple((str(k), float(d)) for k, d in phases)
    except (TypeError, ValueError):
        raise ConfigError(f"phases: expected a sequence of (motion, duration_s) pairs, got {phases!r}") from None
    if not out:
        raise ConfigError("phases: expected at least one (motion, duration_s) pair, got none")
    for k, d in out:
        if k not in MOTIONS:
            raise ConfigError(f"phases: expected motions from {MOTIONS}, got {k!r}")
        if not (math.isfinite(d) and d >= TRANSITION_S):
            raise ConfigError(f"phases: each duration must be >= the {TRANSITION_S} s blend, got {d!r} for {k!r}")
    return out


@dataclass(frozen=True, eq=False)
class HandheldState:
    q_enu_body_wxyz: np.ndarray        # (N, 4)
    omega_body_rad_s: np.ndarray       # (N, 3) relative to ENU
    p_enu_m: np.ndarray                # (N, 3) phone position from the site origin
    a_enu_m_s2: np.ndarray             # (N, 3) phone acceleration (kinematic, no gravity)


class HandheldTrajectory:
    """The walking phone over [0, t_end_s] (an ``AttitudeTrajectory``, plus position and acceleration)."""

    def __init__(self, phases: Sequence, t_end_s: float, heading0_rad: float, gait_phases_rad: np.ndarray,
                 hip_height_m: float = 1.0):
        self.phases = check_phases(phases)
        self.t_end_s = float(t_end_s)
        self.heading0_rad = float(heading0_rad)
        self.gait_phases_rad = np.asarray(gait_phases_rad, dtype=float)
        if self.gait_phases_rad.shape != (10,):
            raise ConfigError(f"gait_phases_rad: expected shape (10,), got {self.gait_phases_rad.shape}")
        self.hip_height_m = float(hip_height_m)
        # the phase list cycled to cover the run; boundaries b_1..b_{P-1}
        kinds, bounds, t = [], [], 0.0
        while True:
            for k, d in self.phases:
                kinds.append(k)
                t += d
                if t > self.t_end_s + TRANSITION_S:
                    break
                bounds.append(t)
            else:
                continue
            break
        self._kinds = np.array(kinds)
        self._blend_starts = np.array(bounds) - 0.5 * TRANSITION_S       # blend j: phase j -> j + 1
        # int_0^{c_j} (rest weight) at each blend start c_j, for the walking clock
        rest = self._kinds == "rest"
        c = self._blend_starts
        cum = np.zeros(len(c))
        if len(c):
            cum[0] = float(rest[0]) * c[0]
            for j in range(len(c) - 1):
                x = (c[j + 1] - c[j]) / TRANSITION_S
                ix = float(_smootherstep_integral(np.array([x]))[0])
                cum[j + 1] = cum[j] + TRANSITION_S * (float(rest[j]) * (x - ix) + float(rest[j + 1]) * ix)
        self._rest_cum = cum
        # turns at the corners, in walking-clock time
        starts, tau, i = [], 0.0, 0
        while tau <= self.t_end_s:
            tau += LEGS_S[i % 2]
            starts.append(tau)
            tau += TURN_S
            i += 1
        self._turn_starts = np.array(starts)
        grid = np.arange(0.0, self.t_end_s + 2.0 * POSITION_GRID_S, POSITION_GRID_S)
        v = self._walker_velocity(grid)
        self._grid_s = grid
        self._p_grid = cumulative_trapezoid(v, grid, axis=0, initial=0.0)

    # ---- pieces
    def _blend(self, t: Jet):
        """(j, x, S): index of the last blend started (-1 before the first), its coordinate
        x = (t - c_j) / T and S(x). Phase j has weight 1 - S, phase j + 1 weight S (durations >= T,
        so at most two phases overlap)."""
        j = np.searchsorted(self._blend_starts, t.v, side="right") - 1
        cj = np.where(j >= 0, self._blend_starts[np.maximum(j, 0)] if len(self._blend_starts) else 0.0, 0.0)
        x = Jet(np.where(j >= 0, (t.v - cj) / TRANSITION_S, -1.0),
                np.where(j >= 0, t.d1 / TRANSITION_S, 0.0), np.where(j >= 0, t.d2 / TRANSITION_S, 0.0))
        return j, x, _smootherstep(x)

    def _kind_weights(self, t: Jet) -> dict:
        """{motion: blend weight Jet} (they sum to one)."""
        j, _, s = self._blend(t)
        a = self._kinds[np.maximum(j, 0)]
        b = self._kinds[np.minimum(j + 1, len(self._kinds) - 1)]
        b = np.where(j >= 0, b, a)
        one = Jet.const(1.0, t.v)
        out = {}
        for k in MOTIONS:
            ma, mb = (a == k).astype(float), (b == k).astype(float)
            if ma.any() or mb.any():
                out[k] = (one - s) * ma + s * mb
        return out

    def _walking(self, t: Jet) -> tuple:
        """(W, tau_w): the walking weight (1 walking, 0 at rest) and the walking clock int_0^t W."""
        j, x, _ = self._blend(t)
        rest = self._kinds == "rest"
        w = self._kind_weights(t)
        walk = Jet.const(1.0, t.v) - w["rest"] if "rest" in w else Jet.const(1.0, t.v)
        jj = np.maximum(j, 0)
        ix = _smootherstep_integral(x.v)
        r_a = rest[jj].astype(float)
        r_b = rest[np.minimum(jj + 1, len(rest) - 1)].astype(float)
        cum = self._rest_cum[jj] if len(self._rest_cum) else np.zeros_like(t.v)
        rest_int = np.where(j >= 0, cum + TRANSITION_S * (r_a * (x.v - ix) + r_b * ix), float(rest[0]) * t.v)
        return walk, Jet(t.v - rest_int, walk.v, walk.d1)

    def _heading(self, tau: Jet) -> Jet:
        """psi(tau_w) = psi0 + 90 deg per completed turn + the current one, u - sin(2 pi u) / (2 pi)."""
        k = np.searchsorted(self._turn_starts, tau.v, side="right") - 1       # last turn started
        u = np.where(k >= 0, (tau.v - self._turn_starts[np.maximum(k, 0)]) / TURN_S, 0.0)
        inside = (u > 0.0) & (u < 1.0)
        uc = np.clip(u, 0.0, 1.0)
        change = 0.5 * math.pi
        f = self.heading0_rad + change * (np.maximum(k, 0) + uc - np.sin(2.0 * math.pi * uc) / (2.0 * math.pi))
        df = np.where(inside, change / TURN_S * (1.0 - np.cos(2.0 * math.pi * u)), 0.0)
        ddf = np.where(inside, change / TURN_S ** 2 * 2.0 * math.pi * np.sin(2.0 * math.pi * u), 0.0)
        return Jet(f, df * tau.d1, ddf * tau.d1 ** 2 + df * tau.d2)

    def _speed(self, t: Jet, walk: Jet) -> Jet:
        return SPEED_M_S * walk * _sines(t, 1.0, [(0.06, STEP_HZ, self.gait_phases_rad[1] + 0.3)])

    def _walker_velocity(self, t_s: np.ndarray) -> np.ndarray:
        t = _time(t_s)
        walk, tau = self._walking(t)
        psi = self._heading(tau)
        v = self._speed(t, walk)
        return np.stack([v.v * np.cos(psi.v), v.v * np.sin(psi.v)], axis=-1)

    def _pose_blend(self, t: Jet, walk: Jet) -> _Pose:
        ph = self.gait_phases_rad
        acc = None
        for k, w in self._kind_weights(t).items():
            p = _pose(k, t, ph)
            terms = (p.alpha, p.beta, p.gamma) + tuple(p.r)
            acc = [w * x for x in terms] if acc is None else [a + w * x for a, x in zip(acc, terms)]
        # the gait's sway and bounce of the whole upper body, scaled by the walking weight
        sway = walk * _sines(t, 0.0, [(0.02, STRIDE_HZ, ph[3])])
        bob = walk * _sines(t, 0.0, [(0.02, STEP_HZ, ph[1])])
        return _Pose(acc[0], acc[1], acc[2], (acc[3], acc[4] + sway, acc[5] + bob + self.hip_height_m))

    # ---- the public face
    def state(self, t_s) -> HandheldState:
        t = _time(t_s)
        if np.any(t.v < -1e-9) or np.any(t.v > self.t_end_s + 1e-6):
            raise ConfigError(f"handheld trajectory covers [0, {self.t_end_s}] s, asked for "
                              f"[{t.v.min()}, {t.v.max()}] s")
        walk, tau = self._walking(t)
        psi = self._heading(tau)
        pose = self._pose_blend(t, walk)
        yaw = psi + pose.gamma
        # attitude: Rz(yaw) Ry(alpha) Rx(beta) R0
        half = 0.5
        qz = np.stack([np.cos(half * yaw.v), 0 * yaw.v, 0 * yaw.v, np.sin(half * yaw.v)], axis=-1)
        qy = np.stack([np.cos(half * pose.alpha.v), 0 * yaw.v, np.sin(half * pose.alpha.v), 0 * yaw.v], axis=-1)
        qx = np.stack([np.cos(half * pose.beta.v), np.sin(half * pose.beta.v), 0 * yaw.v, 0 * yaw.v], axis=-1)
        q = quat_multiply_wxyz(quat_multiply_wxyz(quat_multiply_wxyz(qz, qy), qx), _MOUNT_Q_WXYZ)
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        # body rate (module docstring), evaluated in the frame after Rx then mapped through R0^T
        Ry = quat_wxyz_to_matrix(qy)
        Rx = quat_wxyz_to_matrix(qx)
        R0 = quat_wxyz_to_matrix(_MOUNT_Q_WXYZ)
        ez = np.zeros((len(t.v), 3))
        ez[:, 2] = yaw.d1
        ey = np.zeros_like(ez)
        ey[:, 1] = pose.alpha.d1
        ex = np.zeros_like(ez)
        ex[:, 0] = pose.beta.d1
        w_after_y = np.einsum("nji,nj->ni", Ry, ez) + ey
        w_after_x = np.einsum("nji,nj->ni", Rx, w_after_y) + ex
        omega = w_after_x @ R0            # R0^T w (row form)
        # position and acceleration
        c, s = np.cos(psi.v), np.sin(psi.v)
        r = np.stack([x.v for x in pose.r], axis=-1)
        rd = np.stack([x.d1 for x in pose.r], axis=-1)
        rdd = np.stack([x.d2 for x in pose.r], axis=-1)

        def rot_z(v):
            return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1], v[:, 2]], axis=-1)

        def z_cross(v):
            return np.stack([-v[:, 1], v[:, 0], np.zeros(len(v))], axis=-1)

        horiz = r.copy()
        horiz[:, 2] = 0.0
        a_rel = rdd + 2.0 * psi.d1[:, None] * z_cross(rd) + psi.d2[:, None] * z_cross(r) - psi.d1[:, None] ** 2 * horiz
        v = self._speed(t, walk)
        a_walker = np.stack([v.d1 * c - v.v * psi.d1 * s, v.d1 * s + v.v * psi.d1 * c, np.zeros(len(c))], axis=-1)
        p_walker = np.stack([np.interp(t.v, self._grid_s, self._p_grid[:, i]) for i in range(2)]
                            + [np.zeros(len(c))], axis=-1)
        return HandheldState(q, omega, p_walker + rot_z(r), a_walker + rot_z(a_rel))

    def q_ref_body_wxyz(self, t_s) -> np.ndarray:
        return self.state(t_s).q_enu_body_wxyz

    def omega_body_rad_s(self, t_s) -> np.ndarray:
        return self.state(t_s).omega_body_rad_s

    def motion_at(self, t_s) -> np.ndarray:
        """The dominant motion (largest blend weight) at each time."""
        w = self._kind_weights(_time(t_s))
        names = list(w)
        return np.array(names)[np.argmax(np.stack([w[k].v for k in names], axis=-1), axis=1)]


def check_offset_s(name: str, value: Optional[float]) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name}: expected seconds (a number), got {value!r}") from None
    if not (math.isfinite(v) and abs(v) < 1.0):
        raise ConfigError(f"{name}: expected a finite offset below 1 s in magnitude, got {value!r}")
    return v
