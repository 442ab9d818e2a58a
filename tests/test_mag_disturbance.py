"""Magnetic disturbances on the ground (issue #16): the local-field gates of fusion/estimators/gates.py
and GraphBuilder._dip_gate, as `fusion run` sets them up for a log that names no sensor (setup.py,
LOCAL_FIELD_GATES), on a simulated handheld phone in a clean field with a disturbance of known size
and duration added."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.estimators import gates, get_estimator
from fusion.estimators.setup import RunOptions, resolve
from fusion.metrics import attitude_error_ref_rad, truth_attitude_at
from fusion.simulate.scenarios import simulate

T0_S, DUR_S = 40.0, 20.0            # the disturbance: [40, 60] s of a 90 s walk


@pytest.fixture(scope="module")
def clean():
    # the building's field off (peak 0): the field is IGRF's everywhere, so nothing real is a disturbance
    return simulate("handheld", duration_s=90.0, seed=5, anonymous=True, indoor_field_peak_T=0.0)


def _window(meas):
    t = (meas.mag_t_ns - meas.mag_t_ns[0]) * 1e-9
    return (t > T0_S) & (t < T0_S + DUR_S)


def _disturbed(meas, kind: str):
    """'magnet': 25 uT added across the horizontal field (|B| +17 %, heading pulled ~40 deg, dip -9 deg);
    'rotated': the field turned 25 deg about a horizontal axis 30 deg from the across-field one (|B|
    unchanged: its dip moves by ~22 deg, its heading by several)."""
    R, _ = truth_attitude_at(meas.truth, meas.mag_t_ns)
    win = _window(meas)
    b_enu = R.apply(meas.b_body_T)
    h = np.median(b_enu, axis=0)
    h[2] = 0.0
    h /= np.linalg.norm(h)
    if kind == "magnet":
        d = np.cross([0.0, 0.0, 1.0], h) * 25e-6
        b_enu[win] += d
    else:
        axis = np.cross([0.0, 0.0, 1.0], h) * math.cos(math.radians(30.0)) + h * math.sin(math.radians(30.0))
        b_enu[win] = Rotation.from_rotvec(axis * math.radians(25.0)).apply(b_enu[win])
    return dataclasses.replace(meas, b_body_T=R.inv().apply(b_enu)), win


def _run(meas, **over):
    cfg = resolve(meas, RunOptions(frame="enu")).config.replace(**over)
    return get_estimator("isam2")(meas, cfg), cfg


def _gated(est) -> int:
    c = est.diagnostics["counts"]
    return int(c.get("mag_gated", 0) + c.get("mag_dip_gated", 0) + c.get("mag_innovation_gated", 0))


def test_undisturbed_log_gates_under_one_percent(clean):
    est, cfg = _run(clean)
    assert cfg.mag_gate_fraction == 0.10 and cfg.mag_dip_gate_deg == 10.0      # the ground defaults are on
    n = len(clean.mag_t_ns)
    # a clean field: |B| and dip scatter only by the AK09911's noise (~0.4 %, ~0.3 deg), far inside
    # 10 % / 10 deg; the 1 % allows the walk's worst moments (fast swings) to trip the dip test
    assert _gated(est) < 0.01 * n, est.diagnostics["counts"]


@pytest.mark.parametrize("kind, counter", [("magnet", "mag_gated"), ("rotated", "mag_dip_gated")])
def test_disturbance_is_rejected_counted_and_bounded_by_gyro_drift(clean, kind, counter):
    meas, win = _disturbed(clean, kind)
    est, cfg = _run(meas)
    c = est.diagnostics["counts"]
    n_win = int(win.sum())
    # the magnet moves |B| by 17 % (gate 10 %); the rotation keeps |B| and moves the dip by up to 25 deg
    # (gate 10 deg): nearly every window sample fails its test (the rotation's dip change is smaller
    # where the phone's vertical estimate tilts with the walk, hence 90 %)
    assert c.get(counter, 0) >= 0.9 * n_win, c
    # outside the window and its 0.5 s flanks little is gated: measured 160 / 254 of the other ~3,400
    # samples (a fifth of the log disturbed moves the log's own dip estimate by a few degrees, so the
    # walk's wider dip excursions trip the 10 deg test); 10 % keeps the magnetometer the heading's source
    assert _gated(est) <= n_win + 2 * 0.5 * 50 + 0.10 * (len(meas.mag_t_ns) - n_win), c

    ref, _ = _run(clean)
    t = (est.t_ns - est.t_ns[0]) * 1e-9
    inside = (t >= T0_S) & (t <= T0_S + DUR_S)
    err = np.degrees(np.linalg.norm(attitude_error_ref_rad(est, meas.truth)[0], axis=1))
    err0 = np.degrees(np.linalg.norm(attitude_error_ref_rad(ref, clean.truth)[0], axis=1))
    # gyro-only drift over the window: ARW nd sqrt(T) plus the bias uncertainty at its start times T,
    # 3 sigma, on top of the clean run's error there (the magnetometer's own accuracy)
    i0 = int(np.searchsorted(t, T0_S))
    sig_b = float(np.sqrt(np.max(np.diag(est.cov_bias_rad2_s2[i0]))))
    drift_deg = 3.0 * math.degrees(cfg.gyro_noise_density_rad_s_sqrt_hz * math.sqrt(DUR_S) + sig_b * DUR_S)
    bound = err0[inside].max() + drift_deg
    assert err[inside].max() <= bound, (err[inside].max(), bound)
    # the same disturbance without the local-field gates (the IGRF-era 25 % whole-log gate only) pulls
    # the attitude far further: the test can fail. Not against the bound itself: its drift term is 3 sigma
    # of the estimator's own bias uncertainty, which grew when the walk's velocity became a Gauss-Markov
    # process (factors/gravity.py: the independent per-keyframe speed bound overstated the gravity's
    # information, in the tilt and so in the bias; seed 5, rotated: bound 3.5 -> 5.5 deg). Measured: gated
    # 0.9 deg, bare 4.9 (magnet: 0.3, 14); twice the gated error leaves the gates a wide margin and a bare run
    # that followed the disturbance by half as much would still fail it
    bare, _ = _run(meas, mag_gate_fraction=0.25, mag_gate_smooth_s=0.0, mag_gate_margin_s=0.0,
                   mag_dip_gate_deg=0.0, mag_max_rejection_s=0.0)
    err_bare = np.degrees(np.linalg.norm(attitude_error_ref_rad(bare, meas.truth)[0], axis=1))
    assert err_bare[inside].max() > 2.0 * err[inside].max()


def test_near_in_time_widens_by_the_margin():
    t = np.arange(100, dtype=np.int64) * 20_000_000          # 50 Hz
    m = np.zeros(100, bool)
    m[50] = True
    w = gates.near_in_time(m, t, 0.1)                         # 0.1 s = 5 samples each side
    assert np.array_equal(np.nonzero(w)[0], np.arange(45, 56))
    assert np.array_equal(gates.near_in_time(m, t, 0.0), m)


def test_long_rejection_relearns_the_level():
    t = np.arange(10_000, dtype=np.int64) * 20_000_000        # 200 s at 50 Hz
    ratio = np.ones(10_000)
    ratio[1000:1500] = 1.3                                     # 10 s at +30 %: a transient, gated
    ratio[3000:8000] = 0.7                                     # 100 s at -30 %: a new place, re-learned
    ratio[5000] = 1.3                                          # ... with one sample off that new level
    g = gates.relearn_long_runs(ratio, gates.outside_gate(ratio, 1.0, 0.1), t, 0.1, 60.0)
    assert g[1000:1500].all() and not g[3000:5000].any() and not g[5001:8000].any() and g[5000]


def test_dip_of_a_vector():
    up = np.array([0.0, 0.0, 1.0])
    v = np.array([[math.cos(math.radians(50)), 0.0, -math.sin(math.radians(50))]])   # 50 deg below
    assert abs(gates.dip_deg(v, up)[0] - 50.0) < 1e-9
