"""The initial alignment of a sensor that is already turning (fusion/estimators/alignment.py).

With gravity, TRIAD takes the accelerometer's and the magnetometer's mean directions over a window; both
must be carried into keyframe 0's body frame by the gyro first. A plain mean of the magnetometer samples
over 0.5 s of a 1 rad/s tumble put the alignment 23 deg off its claimed 4 deg, and the innovation gate
then rejected 758 of 1196 samples (the ones that would have corrected it) for 30 s.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.estimators.alignment import align
from fusion.estimators.problem import build_problem
from fusion.estimators.registry import get_estimator
from tests.test_gyro_calibration import _config, _log, _tumbling

R_BODY0 = Rotation.from_rotvec([0.2, -0.1, 0.7])    # _log's attitude at its first gyro sample (keyframe 0)


@pytest.mark.parametrize("rate_scale", [0.05, 1.0])
def test_triad_alignment_of_a_tumbling_sensor(rate_scale):
    meas = _log(np.random.default_rng(11), lambda t: rate_scale * _tumbling(t))
    cfg = _config(False)
    prob = build_problem(meas, cfg)
    al = align(prob, meas, cfg)
    assert al.method == "triad-gravity-mag"
    err_deg = math.degrees((R_BODY0.inv() * Rotation.from_matrix(al.R_ref_body0)).magnitude())
    # the carried vectors are off only by the unknown turn-on bias (0.3 deg/s over the 0.5-1 s windows:
    # < 0.3 deg) and the sensor noise (0.01 m/s^2 on 100 samples, 0.14 deg per magnetometer sample); 1 deg is
    # a quarter of the 4 deg the alignment claims, and 20x below the uncarried mean's error at 1 rad/s
    assert err_deg < 1.0, f"alignment {err_deg:.2f} deg off at {rate_scale} x the tumble"


def test_innovation_gate_keeps_a_perfect_gyro_tumbling_at_1_rad_s():
    meas = _log(np.random.default_rng(11), _tumbling)
    est = get_estimator("isam2")(meas, _config(False))
    c = est.diagnostics["counts"]
    # a Gaussian sample is rejected 1 in 10,000 by the chi-square(3) gate; 1 % leaves room for the filter's
    # first keyframes (a 4 deg prior) and is 60x below what the uncarried alignment caused (758 of 1196)
    assert c.get("mag_innovation_gated", 0) <= 0.01 * c["mag_used"], c
