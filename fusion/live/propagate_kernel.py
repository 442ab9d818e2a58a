"""The per-sample estimate's compiled loop (``fusion.live.propagate``): the gyro carried sample by sample."""
from __future__ import annotations

from fusion.estimators.jit import maybe_njit
from fusion.estimators.dense import gyro_step


@maybe_njit
def carry(q, omega, gyro_t_ns, bias, out_q):
    """out_q[j]: q (the attitude at gyro_t_ns[0]) carried to gyro_t_ns[j+1] with the rate omega[j] - bias
    held over [gyro_t_ns[j], gyro_t_ns[j+1]); q is updated in place."""
    n = out_q.shape[0]
    for j in range(n):
        dt = (gyro_t_ns[j + 1] - gyro_t_ns[j]) * 1e-9
        gyro_step(q, omega[j, 0] - bias[0], omega[j, 1] - bias[1], omega[j, 2] - bias[2], dt)
        out_q[j] = q


@maybe_njit
def carry_rows(q, omega, gyro_t_ns, bias, kf_t_ns, P, nd2, sb2, out_q, out_cov, out_omega):
    """``carry`` and the rest of a per-sample row in one compiled pass (``Propagator.carry``): out_cov[j] =
    P + (dt nd2 + dt^2 sb2) I with dt = gyro_t_ns[j+1] - kf_t_ns (s), out_omega[j] = omega[j+1] - bias.
    ``omega`` and ``gyro_t_ns`` hold n + 1 rows for the n outputs."""
    carry(q, omega, gyro_t_ns, bias, out_q)
    n = out_q.shape[0]
    for j in range(n):
        dt = (gyro_t_ns[j + 1] - kf_t_ns) * 1e-9
        g = dt * nd2 + dt * dt * sb2
        for a in range(3):
            for c in range(3):
                out_cov[j, a, c] = P[a, c] + g if a == c else P[a, c]
            out_omega[j, a] = omega[j + 1, a] - bias[a]
