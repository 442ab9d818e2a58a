"""Batch Levenberg-Marquardt and iSAM2's final smoothed estimate solve the same factor graph, so they
must give the same trajectory (issue #16 item 8).

The two used to differ because every interval's factors are built about a gyro bias point that the
optimiser cannot move (the magnetometer samples are carried into their keyframe's frame by the gyro
less that bias; fusion/estimators/bias_point.py): the batch built about zero, iSAM2 about its filtered
bias. On a log that names no sensor (``fusion run``'s setup), a ~0.2 deg/s turn-on bias put the batch
0.22 deg RMS off iSAM2 (1.1 attitude sigmas) and 3x further from truth. Both now re-build about the
smoothed bias, with the same magnetometer samples (the innovation gate's decisions are kept).

Tolerance: 0.05 x the mean attitude sigma (RMS over all keyframes) and 0.1 x (max). What may remain is
iSAM2's relinearisation (one forced step at the end; measured 0.0013 deg against LM on its own graph),
the bias-point tolerance (1e-5 rad = 0.0006 deg) and the Huber weights at the two linearisation points;
measured 0.011-0.016 sigma on 1800 s orbits. A twentieth of a sigma is invisible against truth: it moves
the expected NEES by 0.25 % (1 + 0.05^2).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.estimators import get_estimator
from fusion.estimators.bias_point import bias_point_error_rad
from fusion.estimators.graph import GraphBuilder
from fusion.estimators.problem import build_problem
from fusion.estimators.setup import RunOptions, resolve
from fusion.frames import quat_wxyz_to_rotation
from fusion.metrics import accuracy
from fusion.simulate.scenarios import simulate
from factors import gyro
from fusion.estimators import rotations

DURATION_S = 600.0        # 10 min: the first quarter (bias not yet settled in the filter) is 1/4 of the RMS


def _rotations(est) -> Rotation:
    return quat_wxyz_to_rotation(est.q_ref_body_wxyz)


def _agreement(meas):
    cfg = resolve(meas, RunOptions()).config               # what `fusion run LOG` resolves
    est_i = get_estimator("isam2")(meas, cfg)
    est_b = get_estimator("batch")(meas, cfg)
    assert np.array_equal(est_i.t_ns, est_b.t_ns)
    d_deg = np.degrees((_rotations(est_i).inv() * _rotations(est_b)).magnitude())
    sigma_deg = np.degrees(np.sqrt(np.trace(est_b.cov_att_rad2, axis1=1, axis2=2) / 3.0))
    return est_i, est_b, d_deg, float(sigma_deg.mean())


@pytest.fixture(scope="module")
def unseen_orbit():
    """Our orbit with a gyro that has no low-pass and a ~0.2 deg/s turn-on bias, profile names removed."""
    meas = simulate("orbit", duration_s=DURATION_S, seed=3, gyro_profile="mems-nodlpf", anonymous=True)
    assert meas.sensor_profile == {}
    return meas


def test_batch_equals_smoothed_isam2_on_a_log_that_names_no_sensor(unseen_orbit):
    meas = unseen_orbit
    bias_deg_s = np.degrees(np.linalg.norm(meas.truth.gyro_bias_body_rad_s[0]))
    assert bias_deg_s > 0.1          # the case that exposed it: a bias far from the zero point
    est_i, est_b, d_deg, sigma_deg = _agreement(meas)
    rms = float(np.sqrt(np.mean(d_deg**2)))
    assert rms < 0.05 * sigma_deg, (rms, sigma_deg)
    assert d_deg.max() < 0.1 * sigma_deg, (d_deg.max(), sigma_deg)
    # and so the same accuracy against truth (the zero bias point left the batch 3x worse)
    acc_i, acc_b = accuracy(est_i, meas), accuracy(est_b, meas)
    assert abs(acc_b["attitude_rms_deg"] - acc_i["attitude_rms_deg"]) < 0.05 * sigma_deg, (acc_i, acc_b)
    # the smoothers re-built about their own bias: more than one pass, fewer than the cap
    assert 2 <= est_b.diagnostics["bias_passes"] <= 4
    assert 2 <= est_i.diagnostics["bias_passes"] <= 4


def test_batch_equals_smoothed_isam2_with_the_named_profile():
    meas = simulate("orbit", duration_s=DURATION_S, seed=4)       # the thesis's mpu6050 / hmc5883l, named
    assert meas.sensor_profile.get("gyro") == "mpu6050"
    _, _, d_deg, sigma_deg = _agreement(meas)
    rms = float(np.sqrt(np.mean(d_deg**2)))
    assert rms < 0.05 * sigma_deg, (rms, sigma_deg)
    assert d_deg.max() < 0.1 * sigma_deg, (d_deg.max(), sigma_deg)


def test_bias_point_error_bounds_the_turn_of_a_moved_sample():
    """bias_point_error_rad is the largest turn a bias-point error gives a magnetometer sample moved to
    its keyframe: checked against fusion.estimators.rotations.partial_rotations on a tumbling interval."""
    rng = np.random.default_rng(7)
    t_ns = np.arange(0, 100) * 10_000_000                          # 100 Hz over one 1 s keyframe interval
    omega = np.radians([3.0, -2.0, 1.0]) + rng.normal(0, 1e-3, (100, 3))
    b1, b2 = np.radians([0.2, -0.1, 0.15]), np.radians([0.21, -0.12, 0.15])
    q = np.array([0, 250_000_000, 500_000_000, 990_000_000])
    end = 1_000_000_000
    turn = []
    for b in (b1, b2):
        dR = rotations.partial_rotations(omega, t_ns, end, np.append(q, end), b)
        turn.append(np.einsum("ji,njk->nik", dR[-1], dR[:-1]))     # sample -> keyframe, as graph.py moves it
    ang = Rotation.from_matrix(np.einsum("nji,njk->nik", turn[0], turn[1])).magnitude()
    bound = bias_point_error_rad(np.array([0, end]), np.array([0]), b2[None], b1[None])[0]
    # |db| dt with |db|_inf = 0.02 deg/s: the sample at t_k turns by |db|_2 dt (here 1.1x the inf-norm)
    assert ang.max() < 1.2 * bound and ang.max() > 0.8 * bound, (ang, bound)
    assert ang[-1] < 0.02 * bound                                 # a sample at its keyframe does not move


def test_rebuilt_interval_keeps_the_gate_decisions(unseen_orbit):
    """rebuild_interval (the smoothers' final pass) uses the samples the innovation gate kept, never
    re-gates: a prediction 30 deg off rejects every sample of the interval, and the rebuild adds none."""
    meas = unseen_orbit
    cfg = resolve(meas, RunOptions()).config
    prob = build_problem(meas, cfg)
    builder = GraphBuilder(prob, cfg)
    builder.mag_keep = {}
    k = 100
    n_samples = int(prob.mag_slices[k + 2] - prob.mag_slices[k + 1])
    assert n_samples > 0
    open_graph, _ = builder.interval(k, np.zeros(3))               # no prediction: every sample used
    i = int(np.argmin(np.abs(meas.truth.attitude_t_ns - prob.kf_t_ns[k])))
    R_true = quat_wxyz_to_rotation(meas.truth.q_ref_body_wxyz[i])
    R_off = Rotation.from_rotvec([0.0, 0.0, np.radians(30.0)]) * R_true
    builder.predicted = (R_off.as_matrix(), np.eye(3) * np.radians(0.1) ** 2)
    gated_graph, _ = builder.interval(k, np.zeros(3))
    assert not builder.mag_keep[k + 1].any()
    assert gated_graph.size() == open_graph.size() - n_samples
    rebuilt, _ = builder.rebuild_interval(k, np.radians([0.1, 0.1, 0.1]))
    assert rebuilt.size() == gated_graph.size()
