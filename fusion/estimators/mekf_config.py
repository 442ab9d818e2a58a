"""The MEKF's own settings (start-up bank and bookkeeping); its noise model is the ``EstimatorConfig``'s."""
from __future__ import annotations

import math
from dataclasses import dataclass

from fusion.errors import ConfigError
from fusion.units import DEG2RAD


@dataclass(frozen=True)
class MEKFConfig:
    """Start-up and bookkeeping settings of the MEKF (its noise model is the EstimatorConfig's)."""

    n_hypotheses: int = 4                          # starts spread evenly about the field (no gravity)
    weak_axis_sigma_rad: float = 45.0 * DEG2RAD    # per hypothesis, about the reference field
    cross_axis_sigma_rad: float = 5.0 * DEG2RAD    # across the field (one sample fixes it to ~0.5 deg)
    prune_delta_nll: float = 30.0                  # drop when J - J_best exceeds this (ratio e^-15)
    merge_angle_rad: float = 1.0 * DEG2RAD         # drop a hypothesis this close to a better one
    bank_decision_epochs: int = 10                 # prune / merge every this many magnetometer epochs
    converge_sigma_rad: float = 1.0 * DEG2RAD      # largest principal sigma that counts as converged
    replay_on_selection: bool = True               # relinearised replay of the start once one is left
    replay_sigma_rad: float = 10.0 * DEG2RAD       # attitude prior sigma of the replayed start
    use_numba: bool = True                         # False: the numpy loop (the benchmark's baseline)

    def __post_init__(self):
        if int(self.n_hypotheses) < 1:
            raise ConfigError(f"n_hypotheses: expected >= 1, got {self.n_hypotheses!r}")
        for name in ("weak_axis_sigma_rad", "cross_axis_sigma_rad", "prune_delta_nll", "merge_angle_rad",
                     "converge_sigma_rad", "replay_sigma_rad"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ConfigError(f"{name}: expected a finite value > 0, got {v!r}")
        if int(self.bank_decision_epochs) < 1:
            raise ConfigError(f"bank_decision_epochs: expected >= 1, got {self.bank_decision_epochs!r}")
