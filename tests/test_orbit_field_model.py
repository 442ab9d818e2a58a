"""A magnetometer in orbit that measured another field than IGRF-14 (another simulator's field model, e.g.
Basilisk's centred dipole): the reference direction's error is in the attitude covariance, not hidden behind
the keyframes' independent sigmas (fusion.estimators.setup_field.orbit_reference_direction)."""
import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.api import estimate
from fusion.estimators import setup_field
from fusion.frames import quat_wxyz_to_rotation
from fusion.simulate import simulate


@pytest.fixture(scope="module")
def other_field_log():
    """20 min of an orbit whose magnetometer sees a field 8 +- 3 deg turned from IGRF-14's and 12 % weaker, with a
    +-6 % variation along the orbit (about what Basilisk's dipole is against IGRF: 10 deg, -15.6 %, 2,800 nT
    spread); the log names no sensor. The truth's field is that field."""
    m = simulate("orbit", duration_s=1200.0, seed=1, gyro_profile="mems-nodlpf", anonymous=True)
    tr = m.truth
    assert np.array_equal(tr.field_t_ns, m.mag_t_ns)
    R = quat_wxyz_to_rotation(tr.q_ref_body_wxyz)
    noise = m.b_body_T - R.inv().apply(tr.b_ref_T)
    t = (m.mag_t_ns - m.mag_t_ns[0]) * 1e-9
    ang = np.radians(8.0 + 3.0 * np.sin(2 * np.pi * t / 1500.0))
    turn = Rotation.from_rotvec(ang[:, None] * np.array([0.6, 0.0, 0.8])[None])
    b_other = turn.apply(tr.b_ref_T) * (0.88 * (1.0 + 0.06 * np.sin(2 * np.pi * t / 900.0)))[:, None]
    return dataclasses.replace(m, b_body_T=R.inv().apply(b_other) + noise,
                               truth=dataclasses.replace(tr, b_ref_T=b_other))


def test_another_field_model_is_in_the_covariance_and_the_warnings(other_field_log):
    run = estimate(other_field_log, "isam2", check=False)
    acc = run.summary["accuracy_per_sample"]
    rows = {r.name: r for r in run.setup.model}
    # the error is the field model's (measured 9.9 deg RMS): the covariance says so, NEES inside its band
    # (measured 2.9 in 1.5-5.0); the sigma from the |B| departure, 10.0 deg, is within 2x of the true 8-11 deg turn
    assert 5.0 < acc["attitude_rms_deg"] < 15.0
    lo, hi = acc["nees_band95"]
    assert lo <= acc["nees_mean"] <= hi, (acc["nees_mean"], lo, hi)
    assert 5.0 < rows["reference_direction_sigma"].value < 20.0
    assert any("is not IGRF-14" in w for w in run.summary["diagnostics"]["warnings"])


def test_without_it_the_same_log_is_confidently_wrong(other_field_log, monkeypatch):
    # the control: the keyframes' sigmas alone average the common error away (NEES in the hundreds)
    monkeypatch.setattr(setup_field, "orbit_reference_direction", lambda *a: [])
    import fusion.estimators.setup as setup_mod
    monkeypatch.setattr(setup_mod, "orbit_reference_direction", lambda *a: [])
    acc = estimate(other_field_log, "isam2", check=False).summary["accuracy_per_sample"]
    assert acc["nees_mean"] > 50.0, acc["nees_mean"]


def test_a_field_that_is_igrf_adds_nothing():
    run = estimate(simulate("orbit", duration_s=300.0, seed=2, gyro_profile="mems-nodlpf", anonymous=True), "isam2",
                   check=False)
    assert "reference_direction_sigma" not in {r.name for r in run.setup.model}
    assert not any("is not IGRF-14" in w for w in run.summary["diagnostics"]["warnings"])
