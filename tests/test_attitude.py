"""fusion.attitude: attitude determination from vector pairs, checked against rotations built
independently with scipy (never with the module's own expressions), and free of gtsam."""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion import attitude


def _angle_deg(R_a, R_b) -> float:
    return math.degrees(Rotation.from_matrix(R_a @ R_b.T).magnitude())


@pytest.mark.parametrize("seed", range(5))
def test_triad_recovers_a_rotation_from_two_exact_pairs(seed):
    R_true = Rotation.random(random_state=seed).as_matrix()
    rng = np.random.default_rng(seed)
    r1, r2 = rng.standard_normal(3), rng.standard_normal(3)
    R = attitude.triad(r1, R_true.T @ r1, r2, R_true.T @ r2)
    # exact data: only rounding (a few 1e-16 per product) separates R from the truth
    np.testing.assert_allclose(R, R_true, atol=1e-12)


def test_triad_matches_the_primary_pair_exactly_and_the_secondary_in_its_plane():
    # noisy secondary: the primary direction is reproduced exactly (TRIAD's defining property), the
    # secondary only up to its own error
    R_true = Rotation.from_euler("zyx", [30.0, -10.0, 5.0], degrees=True).as_matrix()
    r1, r2 = np.array([0.0, 0.0, 1.0]), np.array([0.6, 0.0, 0.8])
    b2 = Rotation.from_rotvec([0.0, 0.0, math.radians(2.0)]).apply(R_true.T @ r2)   # 2 deg off
    R = attitude.triad(r1, R_true.T @ r1, r2, b2)
    np.testing.assert_allclose(R @ (R_true.T @ r1), r1, atol=1e-12)
    # the whole error is a turn about the primary's reference direction, at most the secondary's 2 deg
    # over the sine of the pairs' separation (a displacement of b2 seen from the primary axis)
    err = Rotation.from_matrix(R @ R_true.T).as_rotvec()
    np.testing.assert_allclose(np.cross(err, r1), 0.0, atol=1e-12)
    sep = math.acos(r1 @ r2)
    assert 0.0 < math.degrees(np.linalg.norm(err)) <= 2.0 / math.sin(sep) + 1e-9


@pytest.mark.parametrize("seed", range(5))
def test_wahba_svd_and_davenport_q_method_agree_on_noisy_vectors(seed):
    # two independent solutions of one least-squares problem: the same optimum to rounding; both within
    # a few noise sigmas of the truth (10 vectors, 1e-3 rad noise each: ~3e-4 rad expected)
    rng = np.random.default_rng(seed)
    R_true = Rotation.random(random_state=100 + seed)
    r = rng.standard_normal((10, 3))
    r /= np.linalg.norm(r, axis=1, keepdims=True)
    b = R_true.inv().apply(r) + 1e-3 * rng.standard_normal((10, 3))
    w = rng.uniform(0.5, 2.0, 10)
    R_svd, S = attitude.wahba_svd(r, b, w)
    q = attitude.davenport_q(r, b, w)
    assert q[0] >= 0.0 and math.isclose(np.linalg.norm(q), 1.0, abs_tol=1e-12)
    R_q = Rotation.from_quat(q, scalar_first=True).as_matrix()
    np.testing.assert_allclose(R_q, R_svd, atol=1e-9)
    assert _angle_deg(R_svd, R_true.as_matrix()) < math.degrees(5e-3)
    assert S[0] >= S[1] >= S[2] > 0


def test_wahba_svd_reports_a_weak_axis_for_parallel_vectors():
    # every vector along one direction: the rotation about it is not determined, the second singular
    # value of the profile matrix is zero (to rounding) against the first
    r = np.tile([0.0, 0.0, 1.0], (5, 1))
    _, S = attitude.wahba_svd(r, r)
    assert S[1] < 1e-12 * S[0]


@pytest.mark.parametrize("b_body", [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.3, -0.4, 0.5]])
def test_align_single_vector_is_the_smallest_rotation(b_body):
    r_ref = np.array([0.0, 0.0, 1.0])
    R = attitude.align_single_vector(r_ref, b_body)
    u = np.asarray(b_body) / np.linalg.norm(b_body)
    np.testing.assert_allclose(R @ u, r_ref, atol=1e-12)
    assert math.isclose(np.linalg.det(R), 1.0, abs_tol=1e-12)
    # the smallest rotation turns by exactly the angle between the two vectors
    assert math.isclose(Rotation.from_matrix(R).magnitude(), math.acos(np.clip(u @ r_ref, -1, 1)), abs_tol=1e-9)


def test_weak_axis_covariance_has_the_two_sigmas_on_their_axes():
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    P = attitude.weak_axis_covariance(axis * 7.0, 0.5, 0.01)
    assert math.isclose(axis @ P @ axis, 0.25, rel_tol=1e-12)
    perp = np.cross(axis, [0.0, 0.0, 1.0])
    perp /= np.linalg.norm(perp)
    assert math.isclose(perp @ P @ perp, 1e-4, rel_tol=1e-9)


def test_tilt_compensated_heading_against_a_rotated_field():
    # a level-frame field rotated into a body with yaw 40 deg, pitch 10, roll -20 (ZYX): the compass
    # undoes the tilt and reads the yaw against magnetic north (the field's own declination is zero here)
    yaw, pitch, roll = 40.0, 10.0, -20.0
    R_ned_body = Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True)
    b_ned = np.array([25e-6, 0.0, 40e-6])
    m_body = R_ned_body.inv().apply(b_ned)
    psi = attitude.tilt_compensated_heading_rad(m_body, math.radians(roll), math.radians(pitch))
    assert math.isclose(math.degrees(psi), yaw, abs_tol=1e-9)


def test_wrap_pi():
    assert math.isclose(attitude.wrap_pi(3.0 * math.pi / 2.0), -math.pi / 2.0, abs_tol=1e-12)
    assert math.isclose(attitude.wrap_pi(-0.25), -0.25, abs_tol=1e-15)


def test_unit_rejects_a_zero_vector():
    with pytest.raises(ValueError, match="non-zero finite vector"):
        attitude.unit([0.0, 0.0, 0.0])


def test_attitude_sensors_and_mekf_loops_load_without_gtsam():
    # the numpy filters' building blocks, imported in a fresh interpreter: gtsam never loaded
    code = ("import sys\n"
            "import fusion.attitude, fusion.constants, fusion.sensors\n"
            "import fusion.estimators.mekf_config, fusion.estimators.mekf_kernels, fusion.estimators.mekf_numpy\n"
            "print('gtsam' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
