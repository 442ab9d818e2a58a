"""The per-sample live estimate (issues #17 and #16 item 6 for a stream): the attitude at every gyro sample,
carried forward from the newest keyframe solution with the bias-corrected gyro.

The keyframe solver gives R_ref_body(t_k), the bias b_k and their marginals once per keyframe. Between two
keyframes every gyro sample i yields

    R(t_i) = R_k prod_{m = k .. i-1} Exp((omega_m - b_k) (t_m+1 - t_m))       (rate m held over [t_m, t_m+1))
    P(t_i) = P_k + ((t_i - t_k) nd^2 + (t_i - t_k)^2 tr(P_b,k) / 3) I        (reference axes)

the causal ("filters") branch of ``fusion.estimators.dense``: the same zero-order hold as the estimators'
preintegration, the gyro's angle random walk and the bias uncertainty integrated over the elapsed time. At
the sample that closes keyframe k+1 the prediction is emitted first (the line's own estimate, before the
solver runs) and the keyframe solution then replaces it (``SampleRows.at_keyframe``; the recorder keeps the
solution's row there, so the written per-sample rows equal the keyframe estimates at the keyframes).

Written by hand: it is a loop over samples carrying one quaternion, compiled with numba
(``fusion.live.propagate_kernel``, imported on first use so that ``fusion --help`` loads no numba), on the
scalar kernels of the MEKF (``mekf_kernels``) so that the rotation step is the dense output's own.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass(frozen=True)
class SampleRows:
    """Per-sample estimates of one emission (n gyro samples, oldest first), all propagated from keyframe ``k``."""

    k: int                                  # the keyframe solution they start from
    kf_t_ns: int                            # its time
    t_ns: np.ndarray                        # (n,) estimator time (gyro stamps less gyro_delay_s)
    data_t_ns: np.ndarray                   # (n,) the messages' own stamps (arrival on the stream's clock)
    q_ref_body_wxyz: np.ndarray             # (n, 4)
    cov_att_ref_rad2: np.ndarray            # (n, 3, 3) about the reference axes
    omega_body_rad_s: np.ndarray            # (n, 3) bias-corrected rate
    gyro_bias_body_rad_s: np.ndarray        # (3,) b_k
    cov_bias_rad2_s2: np.ndarray            # (3, 3) its marginal
    at_keyframe: np.ndarray                 # (n,) bool: this sample closes a keyframe (the solution follows)

    def __len__(self) -> int:
        return len(self.t_ns)


class Propagator:
    """The newest keyframe solution and the gyro samples carried from it (one per stream segment)."""

    def __init__(self, noise_density_rad_s_sqrt_hz: float, delay_ns: int):
        self.nd2 = float(noise_density_rad_s_sqrt_hz) ** 2
        self.delay_ns = int(delay_ns)
        self.k: Optional[int] = None
        self._i = -1                         # global gyro index of the newest sample carried

    def reset(self, k: int, gyro_idx: int, t_ns: int, q_ref_body_wxyz, bias, P_ref, P_bias) -> None:
        """A new keyframe solution (keyframe k at gyro sample ``gyro_idx``): carry from it from now on."""
        self.k, self._i, self.kf_t_ns = int(k), int(gyro_idx), int(t_ns)
        self.q = np.array(q_ref_body_wxyz, dtype=float)
        self.bias = np.array(bias, dtype=float)
        self.P = np.array(P_ref, dtype=float)
        self.P_bias = np.array(P_bias, dtype=float)
        self.sb2 = float(np.trace(P_bias)) / 3.0

    @staticmethod
    def warm_up() -> None:
        """Compile (or load from numba's disk cache) the kernel now, not at the first sample."""
        from fusion.live.propagate_kernel import carry_rows
        carry_rows(np.array([1.0, 0.0, 0.0, 0.0]), np.zeros((2, 3)), np.array([0, 1], dtype=np.int64), np.zeros(3), 0,
                   np.eye(3), 1.0, 1.0, np.empty((1, 4)), np.empty((1, 3, 3)), np.empty((1, 3)))

    @property
    def next_index(self) -> int:
        return self._i + 1

    def carry(self, prob, i_end: int, keyframe_idx: Optional[int]) -> Optional[SampleRows]:
        """Samples next_index .. i_end - 1 of ``prob`` (a StreamProblem: global indices), or None."""
        if self.k is None or i_end <= self._i + 1:
            return None
        i0 = self._i
        t = np.ascontiguousarray(prob.gyro_t_ns[i0:i_end])
        w = np.ascontiguousarray(prob.omega[i0:i_end])
        n = i_end - 1 - i0
        q_out, cov, omega = np.empty((n, 4)), np.empty((n, 3, 3)), np.empty((n, 3))
        from fusion.live.propagate_kernel import carry_rows
        carry_rows(self.q, w, t, self.bias, self.kf_t_ns, self.P, self.nd2, self.sb2, q_out, cov, omega)
        t_new = t[1:]
        at_kf = np.zeros(n, dtype=bool)
        if keyframe_idx is not None and i0 < keyframe_idx < i_end:
            at_kf[keyframe_idx - i0 - 1] = True
        self._i = i_end - 1
        return SampleRows(self.k, self.kf_t_ns, t_new.astype(np.int64), t_new + np.int64(self.delay_ns), q_out, cov,
                          omega, self.bias.copy(), self.P_bias.copy(), at_kf)
