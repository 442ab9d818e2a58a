"""Another estimator's output carried in a log (PX4's EKF2 as /px4/attitude, /px4/gyro_bias) set beside
ours: the writer/reader round trip, the difference metrics and `fusion compare`'s second table.

The reference here is the simulated truth turned by a known heading offset and with a known bias
offset, so the differences against it follow exactly from the errors against truth:
Rz(d) R_true has the yaw of R_true plus d (ZYX yaw adds under a rotation about the vertical) and the
same vertical axis in the body, so heading(ours - ref) = heading(ours - truth) - d and tilt(ours, ref)
= tilt(ours, truth); bias(ours - ref) = bias(ours - truth) - c. Tolerances are float round-off
(1e-6 deg; 1e-6 deg/h), because the identities are exact."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion import frames
from fusion.cli import main
from fusion.estimators import EstimatorConfig, get_estimator
from fusion.metrics import against_reference, tilt_heading_deg
from fusion.simulate.scenarios import simulate
from fusion.types import Reference
from fusion.units import DEG_H_PER_RAD_S
from logs.reader import read_log
from logs.writer import write_log

HEADING_OFFSET_DEG = 7.0
BIAS_OFFSET_DEG_H = np.array([10.0, -20.0, 30.0])


@pytest.fixture(scope="module")
def log_with_reference(tmp_path_factory):
    meas = simulate("lab-turn", duration_s=120.0, seed=4)
    tr = meas.truth
    R = Rotation.from_euler("z", HEADING_OFFSET_DEG, degrees=True) * frames.quat_wxyz_to_rotation(tr.q_ref_body_wxyz)
    ref = Reference(name="PX4 EKF2 (onboard)", frame=tr.frame, attitude_t_ns=tr.attitude_t_ns[::5],
                    q_ref_body_wxyz=frames.rotation_to_quat_wxyz(R)[::5], bias_t_ns=tr.bias_t_ns,
                    gyro_bias_body_rad_s=tr.gyro_bias_body_rad_s + BIAS_OFFSET_DEG_H / DEG_H_PER_RAD_S)
    path = tmp_path_factory.mktemp("ref") / "lab_ref.mcap"
    write_log(path, dataclasses.replace(meas, reference=ref))
    return path, ref


def test_reference_round_trips_and_is_not_taken_as_sensor_input(log_with_reference):
    path, ref = log_with_reference
    meas = read_log(path)
    assert meas.reference is not None and meas.reference.name == ref.name and meas.reference.frame == ref.frame
    np.testing.assert_array_equal(meas.reference.attitude_t_ns, ref.attitude_t_ns)
    np.testing.assert_allclose(meas.reference.q_ref_body_wxyz, ref.q_ref_body_wxyz, atol=1e-12)
    np.testing.assert_allclose(meas.reference.gyro_bias_body_rad_s, ref.gyro_bias_body_rad_s, atol=1e-15)
    assert meas.notes["topics"]["gyro"] == "/imu" and meas.notes["reference_invalid"] == 0


def test_differences_against_the_reference_follow_from_the_errors_against_truth(log_with_reference):
    path, ref = log_with_reference
    meas = read_log(path)
    # no gyro delay: the estimate's epochs on the truth's and the reference's own stamps (compared pointwise)
    est = get_estimator("batch")(meas, EstimatorConfig(frame=meas.truth.frame, gyro_delay_s=0.0))
    d = against_reference(est, meas.reference)
    tilt_r, dh_r, _, in_r = tilt_heading_deg(est, ref.attitude_t_ns, ref.q_ref_body_wxyz, ref.frame)
    tilt_t, dh_t, _, in_t = tilt_heading_deg(est, meas.truth.attitude_t_ns, meas.truth.q_ref_body_wxyz, ref.frame)
    both = in_r & in_t
    np.testing.assert_allclose(tilt_r[both[in_r]], tilt_t[both[in_t]], atol=1e-6)
    wrap = lambda x: (x + 180.0) % 360.0 - 180.0
    np.testing.assert_allclose(wrap(dh_r[both[in_r]] - (dh_t[both[in_t]] - HEADING_OFFSET_DEG)), 0.0, atol=1e-6)
    # the summary statistics carry the offsets with the right sign
    t_s = (est.t_ns - est.t_ns[0]) * 1e-9
    late = (t_s >= d["settle_after_s"])[in_r]
    assert d["heading_diff_mean_deg"] == pytest.approx(float(np.mean(dh_r[late])), abs=1e-9)
    assert d["heading_diff_mean_deg"] < -HEADING_OFFSET_DEG + 3.0      # ours is near truth, theirs +7 deg
    from fusion.metrics import truth_bias_at
    b_err_final = (est.gyro_bias_body_rad_s[-1] - truth_bias_at(meas.truth, est.t_ns[-1:])[0]) * DEG_H_PER_RAD_S
    np.testing.assert_allclose(d["bias_diff_final_deg_h"], b_err_final - BIAS_OFFSET_DEG_H, atol=1e-6)


def test_compare_prints_our_estimates_beside_the_reference(log_with_reference, tmp_path, capsys):
    path, _ = log_with_reference
    js = tmp_path / "c.json"
    rc = main(["compare", str(path), "--estimators", "batch,mekf", "--json", str(js), "--plots", str(tmp_path / "p")])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "Against PX4 EKF2 (onboard)" in out and "not truth" in out
    rows = json.loads(js.read_text())["rows"]
    for r in rows:
        assert r["reference"]["heading_diff_mean_deg"] < -HEADING_OFFSET_DEG + 3.0
    assert (tmp_path / "p" / "reference_diff.png").stat().st_size > 20_000


def test_run_summary_has_the_reference_block(log_with_reference, tmp_path, capsys):
    path, _ = log_with_reference
    js = tmp_path / "s.json"
    rc = main(["run", str(path), "--estimator", "mekf", "-o", str(tmp_path / "f.mcap"), "--json", str(js)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "vs PX4 EKF2 (onboard)" in out
    s = json.loads(js.read_text())
    assert set(s["reference"]) >= {"tilt_diff_rms_deg", "heading_diff_mean_deg", "bias_diff_final_deg_h"}
