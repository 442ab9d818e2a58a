"""Estimators behind one interface: ``get_estimator(name)(meas, config, progress=None) -> Estimate``.

Only this package touches gtsam solvers (ISAM2, IncrementalFixedLagSmoother, Levenberg-Marquardt);
it never imports ``logs`` or the CLI, so it can be used from a notebook on numpy arrays.
"""
from fusion.estimators.base import EstimatorConfig, config_from_profiles
from fusion.estimators.registry import ESTIMATOR_NAMES, get_estimator

__all__ = ["ESTIMATOR_NAMES", "EstimatorConfig", "config_from_profiles", "get_estimator"]
