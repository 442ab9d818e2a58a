"""The per-sample live estimate (fusion/live/propagate.py) and live rest detection (fusion/live/estimator.py)."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors import rest
from fusion import live
from fusion.estimators import config_from_profiles
from fusion.estimators.problem import build_problem
from fusion.field import default_frame
from fusion.frames import quat_wxyz_to_rotation
from fusion.sensors import get_gyro_profile, get_mag_profile
from fusion.simulate import simulate
from logs.reader import read_fused


class _Keep:
    """A sink keeping every per-sample emission and every update, in the order the session gave them."""

    def __init__(self):
        self.events: list = []

    def on_samples(self, rows, session) -> None:
        self.events.append(("s", rows))

    def on_update(self, upd, session) -> None:
        self.events.append(("u", upd))

    def on_tick(self, session) -> None:
        pass

    def close(self) -> None:
        pass


def _config(meas, **kw):
    return config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), 100.0,
                                frame=default_frame(meas), lag_s=20.0, **kw)


@pytest.fixture(scope="module")
def turn_session(tmp_path_factory):
    meas = simulate("lab-turn", duration_s=40.0, seed=3)
    config = _config(meas, keyframe_dt_s=0.7)        # keyframes off the 1 s grid
    keep = _Keep()
    path = tmp_path_factory.mktemp("samples") / "live.mcap"
    rec = live.Recorder(str(path), "fixed-lag", config.frame)
    session = live.LiveSession(live.LogReplay(meas, config.frame), config, live.LiveOptions(speed=None),
                               sinks=[keep, rec])
    summary = session.run()
    return meas, config, keep.events, read_fused(rec.close()), summary


def test_every_gyro_sample_gets_an_estimate_and_the_keyframe_solution_replaces_it(turn_session):
    meas, config, events, fused, summary = turn_session
    updates = [e for kind, e in events if kind == "u"]
    samples = [e for kind, e in events if kind == "s"]
    t_s = np.concatenate([r.t_ns for r in samples])
    t0 = updates[0].t_ns
    gyro_t = meas.gyro_t_ns - int(round(config.gyro_delay_s * 1e9))
    # one estimate per gyro sample after the alignment's keyframe, in order, none twice
    np.testing.assert_array_equal(t_s, gyro_t[gyro_t > t0])
    assert summary.samples == len(t_s) and "sample latency" in summary.format()
    # the sample closing a keyframe comes (flagged) before that keyframe's solution, the next ones after it
    order = [(kind, int(e.t_ns[-1]) if kind == "s" else e.t_ns) for kind, e in events]
    for i, (kind, t) in enumerate(order):
        if kind == "u" and i > 0 and updates[0].t_ns != t:
            assert order[i - 1] == ("s", t), (i, order[i - 1], t)
    # (the last keyframe is the end of the stream's last sample, made a keyframe after it was emitted)
    kf_flags = np.concatenate([r.at_keyframe for r in samples])
    np.testing.assert_array_equal(t_s[kf_flags], [u.t_ns for u in updates[1:-1]])
    # the recording: /fusion/imu at every gyro sample from the alignment on, the keyframe solution's row
    # (bit for bit) at each keyframe stamp, the bias at the keyframes
    np.testing.assert_array_equal(fused.t_ns, gyro_t[gyro_t >= t0])
    np.testing.assert_array_equal(fused.diagnostics["epoch_t_ns"], [u.t_ns for u in updates])
    at = np.searchsorted(fused.t_ns, [u.t_ns for u in updates])
    np.testing.assert_array_equal(fused.q_ref_body_wxyz[at], [u.q_ref_body_wxyz for u in updates])
    np.testing.assert_array_equal(fused.cov_att_rad2[at], [u.cov_att_ref_rad2 for u in updates])


def test_samples_are_the_gyro_carried_from_the_newest_solution(turn_session):
    meas, config, events, _, _ = turn_session
    delay_ns = int(round(config.gyro_delay_s * 1e9))
    gyro_t = meas.gyro_t_ns - delay_ns
    nd2 = config.gyro_noise_density_rad_s_sqrt_hz ** 2
    last = None
    checked = 0
    for kind, e in events:
        if kind == "u":
            last = e
            continue
        assert e.k == last.k and e.kf_t_ns == last.t_ns      # carried from the newest solution
        np.testing.assert_array_equal(e.gyro_bias_body_rad_s, last.gyro_bias_body_rad_s)
        # independently: scipy's rotation vectors composed sample by sample from the keyframe (rate i held
        # over [t_i, t_i+1)); the kernel's quaternion steps agree to float rounding (~1e-15 rad a step,
        # 70 steps a keyframe at most)
        i0 = int(np.searchsorted(gyro_t, last.t_ns))
        i1 = int(np.searchsorted(gyro_t, e.t_ns[-1])) + 1
        dt = np.diff(gyro_t[i0:i1]) * 1e-9
        steps = Rotation.from_rotvec((meas.omega_body_rad_s[i0:i1 - 1] - last.gyro_bias_body_rad_s) * dt[:, None])
        R = Rotation.from_matrix(last.R_ref_body)
        want = []
        for s in steps:
            R = R * s
            want.append(R)
        want = Rotation.concatenate(want[-len(e.t_ns):])
        err = (quat_wxyz_to_rotation(e.q_ref_body_wxyz) * want.inv()).magnitude()
        assert err.max() < 1e-12, err.max()
        # covariance grown by the angle random walk and the bias sigma over the time since the keyframe
        tau = (e.t_ns - last.t_ns) * 1e-9
        sb2 = np.trace(last.cov_bias_rad2_s2) / 3.0
        np.testing.assert_allclose(e.cov_att_ref_rad2, last.cov_att_ref_rad2 + (tau * nd2 + tau ** 2 * sb2)[:, None, None]
                                   * np.eye(3), rtol=1e-12, atol=0)
        checked += len(e.t_ns)
    assert checked > 3000


def test_live_rest_detection_finds_the_batch_rest_intervals(monkeypatch):
    # lab-turn: still phases between turns (the simulator's accelerometer, 100 Hz); the live decision is
    # causal (a run is known once MIN_RUN_INTERVALS long, its first factors join a later update) but the
    # set of intervals with a zero-rotation factor must be the batch builder's own
    meas = simulate("lab-turn", duration_s=60.0, seed=4)
    config = _config(meas)
    want = sorted(build_problem(meas, config).rest_intervals)
    got = []
    real = rest.rest_factor

    def spy(key_i, key_j, dt_s, *a, **kw):
        got.append((gtsam.Symbol(key_i).index(), gtsam.Symbol(key_j).index(), dt_s))
        return real(key_i, key_j, dt_s, *a, **kw)
    monkeypatch.setattr(rest, "rest_factor", spy)
    session = live.LiveSession(live.LogReplay(meas, config.frame), config, live.LiveOptions(speed=None), sinks=[])
    session.run()
    assert len(want) > 20 and sorted(k for k, _, _ in got) == want
    assert all(j == k + 1 and dt == pytest.approx(config.keyframe_dt_s, abs=0.011) for k, j, dt in got)  # 1 s (+-1 sample)
    assert session.estimator.counts["rest_intervals"] == len(want)
