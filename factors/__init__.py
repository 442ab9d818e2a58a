"""Measurement models, one per module. Each takes plain numbers (SI units) and returns GTSAM factors;
none of them knows about files (DESIGN: factors/ never imports logs/ or the CLI).

Key scheme (used by fusion/estimators/graph.py): ``R(k)`` = gtsam.symbol('r', k) is the Rot3
``R_ref_body`` at keyframe k (GTSAM's ``nRb``); ``B(k)`` = gtsam.symbol('b', k) is the gyro bias
(a plain 3-vector, rad/s, body frame) over keyframe interval [k, k+1).
"""
import gtsam


def R(k: int) -> int:
    return gtsam.symbol("r", k)


def B(k: int) -> int:
    return gtsam.symbol("b", k)


def H(k: int) -> int:
    """Hard-iron magnetometer offset (3-vector, tesla), when estimated."""
    return gtsam.symbol("h", k)


def V(k: int) -> int:
    """Velocity of the sensor at keyframe k (3-vector, m/s, reference frame), on ground logs with an
    accelerometer (factors/gravity.py)."""
    return gtsam.symbol("v", k)
