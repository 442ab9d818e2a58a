"""Estimators behind one interface: ``get_estimator(name)(meas, config, progress=None) -> Estimate``.

Only this package touches gtsam solvers (ISAM2, IncrementalFixedLagSmoother, Levenberg-Marquardt);
it never imports ``logs``, the CLI or the simulator, so it can be used from a notebook on numpy arrays
(tests/test_imports.py holds it to that). The names are ``registry``'s; the MEKF and the thesis filter
are numpy / numba (``mekf*``, ``thesis_kf``; attitude determination from ``fusion.attitude``).
"""
from fusion.estimators.base import EstimatorConfig, config_from_profiles
from fusion.estimators.registry import ESTIMATOR_NAMES, get_estimator

__all__ = ["ESTIMATOR_NAMES", "EstimatorConfig", "config_from_profiles", "get_estimator"]
