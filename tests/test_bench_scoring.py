"""The BROAD benchmark's scoring (benchmarks/broad_scoring.py ``truth_at_times`` / ``_score_rows``, used by bench_peers.py): an
estimate is compared with the truth at ITS OWN stamp, slerped between the samples around it.

Our estimates carry the gyro stamps less the modelled gyro delay (setup.py: half a sample for a sensor we do
not know), so they fall between the truth samples. Rounding such a stamp to a sample index is off by half a sample
or more (a whole one where round-half-to-even alternates between the neighbours); on BROAD (2 rad/s, 3.5 ms
samples) the scoring alone moved our RMSE by 0.1 deg and our tilt by 0.1 deg.
"""
from __future__ import annotations

import importlib.util
import math
import os
import sys
import types

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def bp():
    """benchmarks/broad_scoring.py (bench_peers.py's BROAD loading and scoring) as a module (it imports its
    siblings ``common`` and ``peers``)."""
    bench_dir = os.path.join(ROOT, "benchmarks")
    spec = importlib.util.spec_from_file_location("bench_broad_scoring", os.path.join(bench_dir, "broad_scoring.py"))
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod                     # dataclasses resolve their annotations through it
    sys.path.insert(0, bench_dir)
    try:
        spec.loader.exec_module(mod)
    finally:
        sys.path.remove(bench_dir)
    yield mod
    sys.modules.pop(spec.name, None)


RATE_HZ = 285.714                      # BROAD's sampling rate
OMEGA_RAD_S = np.array([0.3, -1.2, 1.6])   # 2.0 rad/s, BROAD 02's faster phases


def _trial(bp, n=2000):
    """A constant-rate rotation sampled at BROAD's rate: truth at the sample stamps, all in movement."""
    period_ns = 1e9 / RATE_HZ
    t_ns = np.rint(np.arange(n) * period_ns).astype(np.int64) + 10**18
    t_s = (t_ns - t_ns[0]) * 1e-9
    R_true = Rotation.from_rotvec([0.1, 0.2, 0.3]) * Rotation.from_rotvec(t_s[:, None] * OMEGA_RAD_S)
    q = R_true.as_quat()[:, [3, 0, 1, 2]]
    meas = types.SimpleNamespace(gyro_t_ns=t_ns)
    imu = bp.ImuArrays(np.tile(OMEGA_RAD_S, (n, 1)), np.zeros((n, 3)), np.zeros((n, 3)), 1.0 / RATE_HZ, 60.0)
    trial = bp.BroadTrial("synthetic", RATE_HZ, imu, q, np.ones(n, bool), np.zeros(3), 0, meas)
    return trial, t_ns, t_s


def test_an_exact_estimate_between_samples_scores_zero_and_rounding_would_not(bp):
    trial, t_ns, t_s = _trial(bp)
    half_ns = int(round(0.5e9 / RATE_HZ))
    t_est = t_ns[1:-1] - half_ns                                     # stamps half a sample early (ours)
    R_est = Rotation.from_rotvec([0.1, 0.2, 0.3]) * Rotation.from_rotvec(
        ((t_est - t_ns[0]) * 1e-9)[:, None] * OMEGA_RAD_S)       # the exact attitude at those stamps
    q_est = R_est.as_quat()[:, [3, 0, 1, 2]]
    rmse, tilt, mx, n_ok, *_ = bp._score_rows(trial, t_est, q_est, None)
    # slerp between samples of a constant-rate rotation is exact: only float rounding is left (1e-6 deg)
    assert rmse < 1e-6 and tilt < 1e-6, (rmse, tilt)
    assert n_ok == len(t_est)
    # the index-rounding it replaces puts every stamp on a sample half a sample away (or a whole one where
    # the shift is an exact half and round-half-to-even alternates): 2 rad/s x 1.75 ms = 0.2 deg
    idx = np.rint((t_est - t_ns[0]) * (RATE_HZ * 1e-9)).astype(int)
    ang, _ = bp.angle_errors_deg(q_est, trial.q_true_wxyz[idx])
    one_sample_deg = math.degrees(np.linalg.norm(OMEGA_RAD_S) / RATE_HZ)
    assert float(np.min(ang)) > 0.45 * one_sample_deg        # half a sample, less float rounding


def test_stamps_next_to_lost_tracking_or_rest_are_not_scored(bp):
    trial, t_ns, _ = _trial(bp, n=200)
    trial.q_true_wxyz[50] = np.nan           # the optical track lost at sample 50
    trial.movement[120:] = False             # rest from sample 120
    t_est = t_ns[:-1] + int(round(0.5e9 / RATE_HZ))          # between sample k and k+1
    q_true, ok = bp.truth_at_times(trial, t_est)
    assert not ok[49] and not ok[50]          # both intervals touching the lost sample
    assert ok[48] and ok[51]
    assert not ok[119:].any() and ok[118]     # an interval with a rest end does not count
    assert np.all(np.isnan(q_true[~ok]))
    # a stamp outside the truth's span is not scored either
    _, ok_out = bp.truth_at_times(trial, np.array([t_ns[0] - 10**6, t_ns[-1] + 10**6]))
    assert not ok_out.any()
