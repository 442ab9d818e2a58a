"""A magnet placed near a hand-turned IMU (the BROAD 'stationary magnet' kind): for the middle third of the
log the field is turned by 15 deg about the east axis (a constant world-frame offset of 11.6 uT that keeps
|B|: the magnitude gate cannot see it). The graph's dip test (VQF's, against its predicted vertical) rejects
those samples; the MEKF had no such test and followed the turned field. It now applies the same test to its
own predicted vertical (fusion/estimators/mekf_kernels.py ``dip_gate``)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion import api
from fusion.estimators import EstimatorConfig
from fusion.estimators.mekf import MEKFConfig, run_mekf
from fusion.estimators.problem import build_problem
from fusion.estimators.setup import RunOptions, resolve
from fusion.metrics import attitude_error_ref_rad
from tests.test_fast_rotation import DECLINATION_DEG, fast_rotation_log

DURATION_S, MAGNET_FROM_S, MAGNET_TO_S = 90.0, 30.0, 60.0
TURN_DEG = 15.0


def magnet_log():
    from tests.test_fast_rotation import B_NED_T
    meas = fast_rotation_log(seed=2, peak_deg_s=120.0, duration_s=DURATION_S)
    offset_ned_T = Rotation.from_rotvec([0.0, np.radians(TURN_DEG), 0.0]).apply(B_NED_T) - B_NED_T
    R = Rotation.from_quat(meas.truth.q_ref_body_wxyz[:, [1, 2, 3, 0]]).as_matrix()
    km = np.searchsorted(meas.gyro_t_ns, meas.mag_t_ns)             # the magnetometer samples at gyro stamps
    t_s = (meas.mag_t_ns - meas.mag_t_ns[0]) * 1e-9
    near = (t_s > MAGNET_FROM_S) & (t_s < MAGNET_TO_S)
    b = meas.b_body_T + np.where(near[:, None], np.einsum("nji,j->ni", R[km], offset_ned_T), 0.0)
    return dataclasses.replace(meas, b_body_T=b, source="test:magnet"), near


@pytest.fixture(scope="module")
def magnet():
    return magnet_log()


def _errors_deg(est, meas):
    """Error angle at each estimate against the truth slerped to its stamp (fusion.metrics)."""
    err, inside = attitude_error_ref_rad(est, meas.truth)
    return np.where(inside, np.degrees(np.linalg.norm(err, axis=1)), np.nan)


def test_mekf_rejects_a_magnet_by_its_dip(magnet):
    meas, near = magnet
    run = api.estimate(meas, "mekf", check=False, frame="ned", declination_deg=DECLINATION_DEG)
    est = run.estimate
    c = est.diagnostics["counts"]
    # the segment's 3,000 samples are 15 deg off in dip, 1.5x the 10 deg gate, and rejected (the 0.3 uT noise
    # on 44 uT is 0.4 deg of dip; the filter's tilt ~1 deg); outside it no sample is 10 deg off
    assert 0.9 * near.sum() <= c["mag_dip_gated"] <= near.sum() + 0.05 * (~near).sum(), (c, near.sum())
    e = _errors_deg(est, meas)
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    seg = (t_s > MAGNET_FROM_S) & (t_s < MAGNET_TO_S)
    # in the segment the gyro carries the attitude, gravity holds the tilt: the heading drifts with the bias
    # error over 30 s of 120 deg/s turns (and the filter's ~1.3 deg outside it): measured 2.0 deg; 3 deg is
    # 3.5x below following the turned field (10.7 deg, below)
    rms_seg = float(np.sqrt(np.nanmean(e[seg] ** 2)))
    assert rms_seg < 3.0, rms_seg
    # the same filter without the test, with the gate-derived gravity sigma (1.75 deg): this log's quiet windows
    # tighten it to ~0.3 deg (setup._gravity_sigma), and gravity held that tightly keeps the tilt off the magnet's
    # turned field on its own (measured 1.9 deg without the dip test), so the test's own effect is seen at 1.75
    cfg = run.setup.config.replace(mag_dip_gate_deg=0.0, gravity_sigma_rad=EstimatorConfig().gravity_sigma_rad)
    e_off = _errors_deg(run_mekf(build_problem(meas, cfg), meas, cfg), meas)
    rms_off = float(np.sqrt(np.nanmean(e_off[seg] ** 2)))
    assert rms_off > 2.0 * rms_seg and rms_off > 4.0, (rms_off, rms_seg)


def test_mekf_dip_gate_numpy_equals_compiled(magnet):
    meas, _ = magnet
    cfg = resolve(meas, RunOptions(frame="ned", declination_deg=DECLINATION_DEG)).config
    assert cfg.mag_dip_gate_deg > 0
    prob = build_problem(meas, cfg)
    fast = run_mekf(prob, meas, cfg)
    slow = run_mekf(build_problem(meas, cfg), meas, cfg, options=MEKFConfig(use_numba=False))
    assert fast.diagnostics["counts"]["mag_dip_gated"] == slow.diagnostics["counts"]["mag_dip_gated"]
    # the same arithmetic in another order (the numpy twin propagates a hold's samples together): 1e-9 rad
    np.testing.assert_allclose(fast.q_ref_body_wxyz, slow.q_ref_body_wxyz, atol=1e-8)


def test_live_carries_the_local_fields_reference_sigmas(tmp_path, magnet):
    """`fusion live` adds the local field's heading / dip reference covariance to each update as `fusion run`
    does (fusion.estimators.base.reference_field_cov_rad2): without it the live sigma about the axis across
    the field fell to the solver's ~0.05 deg, 6x below what the dip measured against the accelerometer allows."""
    from logs.writer import write_log
    from fusion.estimators.base import reference_field_cov_rad2
    meas, _ = magnet
    path = tmp_path / "magnet.mcap"
    write_log(path, meas)
    live = api.live_updates(str(path), frame="ned", declination_deg=DECLINATION_DEG, duration_s=40.0)
    cfg = live.setup.config
    uu = reference_field_cov_rad2(cfg)
    assert cfg.dip_reference_sigma_rad > np.radians(0.25)          # 0.05 m/s^2 over g, and the dip's own
    b = np.asarray(cfg.ref_field_T)
    across = np.array([-b[1], b[0], 0.0]) / np.hypot(b[0], b[1])
    ups = [u for u in live if u.k > 0]
    assert len(ups) > 20
    for u in ups:
        # the solver's own covariance is positive semi-definite: the update's is at least the reference term
        assert across @ u.cov_att_ref_rad2 @ across >= (1.0 - 1e-9) * (across @ uu @ across)
