"""A gyro that clips (fusion.saturation): the estimators widen its covariance across the clipped runs instead of
trusting the clipped rates, so the magnetometer and gravity hold the attitude there."""
import numpy as np
import pytest

from fusion import saturation
from fusion.api import estimate
from fusion.estimators.mekf import run_mekf
from fusion.estimators.mekf_config import MEKFConfig
from fusion.estimators.clipped import clip_cov, clip_var_after
from fusion.estimators.problem import build_problem
from fusion.estimators.setup import RunOptions, resolve
from fusion.frames import quat_wxyz_to_rotation
from fusion.simulate import simulate
from fusion.units import DEG2RAD


def test_a_run_costs_the_level_times_its_clipped_time():
    # 200 Hz; x clipped over samples 3-6 (4 samples, 20 ms), z over 5-6 (10 ms): both runs end at sample 6
    dt = np.full(12, 0.005)
    mask = np.zeros((12, 3), bool)
    mask[3:7, 0] = True
    mask[5:7, 2] = True
    mask[9, 1] = True                         # y: one sample
    level = np.array([250.0, 500.0, 250.0]) * DEG2RAD
    rows, var = saturation.run_variances(mask, dt, level)
    assert rows.tolist() == [6, 9]
    np.testing.assert_allclose(var[0], [(level[0] * 0.020) ** 2, 0.0, (level[2] * 0.010) ** 2], rtol=1e-12)
    np.testing.assert_allclose(var[1], [0.0, (level[1] * 0.005) ** 2, 0.0], rtol=1e-12)


def test_clip_levels_find_a_clipped_side_and_not_a_smooth_signal():
    rng = np.random.default_rng(0)
    w = rng.normal(0.0, 1.0, (2000, 3))
    assert saturation.clip_levels(w) is None                # Gaussian rates: no value repeats
    w[:40, 1] = 3.5                                         # +y held at a level 40 times
    levels = saturation.clip_levels(np.clip(w, None, 3.5))
    assert levels[1, 0] == 3.5 and np.isnan(levels[1, 1]) and np.all(np.isnan(levels[[0, 2]]))
    mask = saturation.clip_mask(w, levels)
    assert mask[:, 1].sum() == np.count_nonzero(w[:, 1] == 3.5) and not mask[:, [0, 2]].any()


@pytest.fixture(scope="module")
def clipped_walk():
    """Two minutes of the handheld walk with the thesis's MPU6050 (+-250 deg/s): its swings peak near 370 deg/s,
    so ~8 % of the samples clip (21 % inside the swinging phases)."""
    meas = simulate("handheld", duration_s=120.0, seed=1, gyro_profile="mpu6050")
    cfg = resolve(meas, RunOptions(frame="enu")).config
    return meas, cfg


def test_the_clipped_runs_widen_the_rotation_factor_and_the_carried_samples(clipped_walk):
    meas, cfg = clipped_walk
    prob = build_problem(meas, cfg)
    n = prob.counts["gyro_clipped_samples"]
    assert 0.03 * len(prob.omega) < n < 0.2 * len(prob.omega)
    assert any("clip level" in w for w in prob.warnings)
    clipped = saturation.clip_mask(prob.omega, prob.gyro_clip_levels)
    k = int(np.nonzero([clipped[prob.kf_gyro_idx[j]:prob.kf_gyro_idx[j + 1]].any()
                        for j in range(len(prob.kf_t_ns) - 1)])[0][0])
    i0, i1 = int(prob.kf_gyro_idx[k]), int(prob.kf_gyro_idx[k + 1])
    rows, var = saturation.run_variances(clipped[i0:i1], np.diff(prob.gyro_t_ns[i0:i1 + 1]) * 1e-9,
                                         saturation.axis_levels(prob.gyro_clip_levels))
    # transported by rotations, the covariance keeps its trace (the runs' total variance)
    cov = clip_cov(prob, i0, i1, lambda r: np.repeat(np.eye(3)[None], len(r), axis=0))
    assert np.trace(cov) == pytest.approx(var.sum(), rel=1e-12)
    # a sample carried from the interval's start passes every run; one at its end, none
    v = clip_var_after(prob, i0, i1, np.array([prob.gyro_t_ns[i0], prob.gyro_t_ns[i1]]))
    assert v[0] == pytest.approx(var.sum(), rel=1e-12) and v[1] == 0.0
    # sigma = L tau: one run of 10 ms at 250 deg/s is 2.5 deg
    assert np.degrees(np.sqrt(var.max())) >= 250.0 * 0.005


def _tilt_and_nees(meas, name, cfg_overrides=None):
    run = estimate(meas, name, check=False, frame="enu")
    acc = run.summary["accuracy_per_sample"]
    return np.asarray(acc["attitude_rms_per_axis_deg"]), acc["nees_mean"]


def test_a_clipping_gyro_keeps_the_attitude(clipped_walk, monkeypatch):
    # measured (seed 1, 120 s): isam2 tilt 4.3 / 3.2 deg RMS per axis, NEES 2.1; MEKF 2.6 / 6.2, NEES 2.0. The
    # error is made in the swinging phases, where the gravity windows alone hold the tilt (sigma 9-14 deg
    # there), and is gone within a second after them. Bound 10 deg per axis: above those, far below the ~27
    # deg of an estimate that lost the attitude; NEES below 6: the sigmas say how little is known there
    meas, _ = clipped_walk
    for name in ("isam2", "mekf"):
        rms, nees = _tilt_and_nees(meas, name)
        assert np.all(rms[:2] < 10.0), (name, rms)
        assert nees < 6.0, (name, nees)
    # the control: without the clipped runs' covariance the same log is lost (101 deg RMS on 300 s before)
    monkeypatch.setattr(saturation, "clip_levels", lambda w: None)
    rms, nees = _tilt_and_nees(meas, "isam2")
    assert np.max(rms[:2]) > 20.0 and nees > 100.0


def test_the_filter_loops_agree_with_a_clipping_gyro():
    # the compiled and the numpy MEKF add the clipped runs' noise at the same samples: agreement to 1e-9
    meas = simulate("handheld", duration_s=40.0, seed=2, gyro_profile="mpu6050")
    cfg = resolve(meas, RunOptions(frame="enu")).config
    prob = build_problem(meas, cfg)
    assert prob.counts["gyro_clipped_samples"] > 100
    fast = run_mekf(prob, meas, cfg, options=MEKFConfig())
    slow = run_mekf(prob, meas, cfg, options=MEKFConfig(use_numba=False))
    ang = (quat_wxyz_to_rotation(fast.q_ref_body_wxyz) * quat_wxyz_to_rotation(slow.q_ref_body_wxyz).inv()).magnitude()
    assert ang.max() < 1e-9
    A, B = fast.cov_att_rad2, slow.cov_att_rad2
    sig = np.sqrt(np.einsum("nii->ni", B))
    assert np.max(np.abs(A - B) / (sig[:, :, None] * sig[:, None, :])) < 1e-9
    assert np.degrees(sig.max()) > 10.0            # the swings widened it (the white noise alone: < 2 deg)


def test_fusion_info_reports_the_clipped_samples(tmp_path):
    # the reader's rule (fusion.saturation) in `fusion info`: the count, the level and a warning, before a run
    from fusion.cli import main
    from logs import log_info
    path = tmp_path / "clip.mcap"
    assert main(["simulate", "--scenario", "handheld", "--duration", "40", "--seed", "2", "--gyro", "mpu6050",
                 "-o", str(path)]) == 0
    info = log_info(path)
    u = info["units"]
    assert u["gyro_saturated_count"] > 100 and np.degrees(u["gyro_saturation_level_rad_s"]) == pytest.approx(250.1, abs=0.1)
    assert any("at a clip level" in w for w in info["warnings"])


def test_a_stream_finds_the_clip_levels_as_the_whole_log_does(clipped_walk):
    # fusion live / --stream: the same rule on the rows so far, merged block by block; at the end of the stream
    # the levels are the whole log's, and before the first clip there are none
    meas, _ = clipped_walk
    w = meas.omega_body_rad_s
    tracker = saturation.ClipTracker()
    first = None
    for a in range(0, len(w), 7):
        tracker.update(w[a:a + 7])
        if first is None and tracker.levels() is not None:
            first = a + 7
    np.testing.assert_array_equal(np.nan_to_num(tracker.levels(), nan=-1.0),
                                  np.nan_to_num(saturation.clip_levels(w), nan=-1.0))
    # found within 2 s of the first clipped sample (the swing's first seconds put > 30 samples on the level)
    first_clipped = int(np.argmax(saturation.clip_mask(w, tracker.levels()).any(axis=1)))
    assert 0 < first - first_clipped < 2.0 * 200.0, (first_clipped, first)


def test_a_stream_is_not_fooled_by_a_quantised_rate_at_its_turning_point():
    # a slow tumble of a 16-bit MPU6050 behind its 5 Hz low-pass dwells on one code at each turning point
    # (6-14 samples): with MIN_SAMPLES (30) the stream never sees a level there, nor the whole log or its start
    w = simulate("orbit", duration_s=1200.0, seed=3).omega_body_rad_s
    tracker = saturation.ClipTracker()
    for a in range(0, len(w), 10):
        tracker.update(w[a:a + 10])
        assert tracker.levels() is None, a
    assert saturation.clip_levels(w) is None
    for seed, dur in ((3, 15.0), (8, 30.0)):           # taken for clipped with 5 samples
        assert saturation.clip_levels(simulate("orbit", duration_s=dur, seed=seed).omega_body_rad_s) is None


def _live_rms_deg(log, rec, capsys) -> float:
    from fusion.cli import main
    assert main(["live", str(log), "--frame", "enu", "--speed", "max", "--record", str(rec)]) == 0
    line = next(x for x in capsys.readouterr().out.splitlines() if "error vs truth" in x and "RMS" in x)
    return float(line.split("RMS")[1].split("deg")[0])


def test_a_live_replay_of_a_clipping_gyro_keeps_the_attitude(tmp_path, capsys, monkeypatch):
    # measured: RMS 8.6 deg over the 121 updates (the batch fixed-lag's smoothed 8.7); before, the stream
    # took no clip levels after its alignment's first seconds and lost the attitude (77 deg RMS, 159 at the end)
    from fusion.cli import main
    log = tmp_path / "clip.mcap"
    assert main(["simulate", "--scenario", "handheld", "--duration", "120", "--seed", "1", "--gyro", "mpu6050",
                 "-o", str(log)]) == 0
    assert _live_rms_deg(log, tmp_path / "a.mcap", capsys) < 15.0
    # the control: a stream that never sees the levels loses it
    monkeypatch.setattr(saturation.ClipTracker, "levels", lambda self: None)
    assert _live_rms_deg(log, tmp_path / "b.mcap", capsys) > 30.0
