"""The estimators by name: ``get_estimator(name)(meas, config, progress=None) -> Estimate``.

Each estimator module imports ``fusion.estimators.base`` (its configuration); nothing imports this
module back from inside the estimators, so the registry closes no cycle. The estimator modules are
imported on first use: ``fusion --help`` does not load gtsam or numba.
"""
from __future__ import annotations

from fusion.errors import ConfigError

ESTIMATOR_NAMES = ("isam2", "fixed-lag", "batch", "mekf", "thesis-kf")


def get_estimator(name: str):
    """The estimate function of a named estimator: f(meas, config, progress=None) -> Estimate."""
    if name == "isam2":
        from fusion.estimators.isam2 import estimate_isam2
        return estimate_isam2
    if name == "fixed-lag":
        from fusion.estimators.fixed_lag import estimate_fixed_lag
        return estimate_fixed_lag
    if name == "batch":
        from fusion.estimators.batch import estimate_batch
        return estimate_batch
    if name == "mekf":
        from fusion.estimators.mekf import estimate_mekf
        return estimate_mekf
    if name == "thesis-kf":
        from fusion.estimators.thesis_kf import estimate_thesis_kf
        return estimate_thesis_kf
    raise ConfigError(f"estimator: expected one of {', '.join(ESTIMATOR_NAMES)}, got {name!r}")
