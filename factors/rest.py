"""Rest (zero-rotation) factor: a keyframe interval during which the sensor is still (issue #16, item 4).

At rest the gyro's mean IS its bias (VQF's rest bias estimation: Laidig & Seel, "VQF: highly accurate
IMU orientation estimation with bias estimation and magnetic disturbance rejection", Information Fusion
91, 2023). In the graph that is one factor per still interval, ``BetweenFactorRot3(R(k), R(k+1), I)``:
with the interval's preintegrated gyro factor it pins ``DeltaR(b) = I``, i.e. the bias to the mean rate,
to the gyro's own noise over the interval. Its sigma is ``rate_sigma_rad_s * dt``: how far a sensor that
passed the rest test can still have turned, 0.01 deg/s by default (a table or floor: the Earth's rate,
0.004 deg/s, which the local frames do not model, plus slow creep).

The still test that picks the intervals is ``fusion.estimators.stillness`` (numpy only: the problem
builder runs it without gtsam).
"""
from __future__ import annotations

import math

import gtsam

REST_RATE_SIGMA_RAD_S = math.radians(0.01)


def rest_factor(key_i, key_j, dt_s: float, rate_sigma_rad_s: float = REST_RATE_SIGMA_RAD_S):
    """R(j) = R(i) over a still interval of dt_s seconds."""
    sigma = max(rate_sigma_rad_s * dt_s, 1e-9)
    return gtsam.BetweenFactorRot3(key_i, key_j, gtsam.Rot3(), gtsam.noiseModel.Isotropic.Sigma(3, sigma))
