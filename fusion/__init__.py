"""satfusion: gyro + magnetometer attitude and gyro-drift estimation in a GTSAM factor graph.

Packages: ``logs`` (file formats), ``factors`` (measurement models), ``fusion`` (field, simulator,
estimators, CLI). Data flows one way: Measurements -> Estimate (see README, Architecture).
"""
from fusion.version import __version__  # noqa: F401  (fusion.__version__)

__all__ = ["LiveRun", "Run", "RunOptions", "estimate", "live_updates", "read_log", "write_fused"]


def __getattr__(name):
    """The library face (fusion/api.py), imported on first use so that `fusion --help` stays light."""
    if name in ("LiveRun", "Run", "estimate", "live_updates", "read_log", "write_fused"):
        from fusion import api
        return getattr(api, name)
    if name == "RunOptions":
        from fusion.estimators.setup import RunOptions
        return RunOptions
    raise AttributeError(f"module 'fusion' has no attribute {name!r}")
