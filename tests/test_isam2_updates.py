"""The incremental loop shared by iSAM2 and fixed-lag (fusion/estimators/isam2.py ``IncrementalGraph``) when
several keyframes go into one solver update (``keyframes_per_update`` > 1, GTSAM_NOTES: fewer updates cost
less, each full-history iSAM2 update walking the whole Bayes tree in GTSAM 4.3).

Between two updates the innovation gate predicts each new keyframe with the gyro from the last solved one;
its covariance must grow by the angle random walk over all the time since that solve (a random walk's
variance is linear in elapsed time), not over one interval only, or the gate would test later samples
against a covariance too small and reject good ones.
"""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fusion.estimators.alignment import align
from fusion.estimators.graph import GraphBuilder, isam2_params
from fusion.estimators.isam2 import IncrementalGraph
from fusion.estimators.problem import build_problem
from fusion.estimators.setup import RunOptions, resolve
from fusion.simulate.scenarios import simulate


@pytest.mark.parametrize("per_update", [1, 4])
def test_gate_prediction_grows_over_every_interval_since_the_update(per_update):
    meas = simulate("orbit", duration_s=40.0, seed=3)
    config = resolve(meas, RunOptions()).config.replace(keyframes_per_update=per_update)
    assert config.innovation_gate
    prob = build_problem(meas, config)
    nd2 = config.gyro_noise_density_rad_s_sqrt_hz ** 2
    # the prediction handed to the builder before each interval, beside the last solve's covariance and time
    loop = IncrementalGraph(prob, GraphBuilder(prob, config), align(prob, meas, config),
                            gtsam.ISAM2(isam2_params(config)), config, fixed_lag=False)
    seen = []
    orig = loop.builder.interval

    def interval(k, b_hat):
        seen.append((k, loop.builder.predicted[1].copy(), loop.P_cur.copy(), last_update_t[0]))
        return orig(k, b_hat)

    loop.builder.interval = interval
    last_update_t = [prob.t_s(0)]
    for k in range(prob.n_keyframes - 1):
        if loop.step(k):
            last_update_t[0] = prob.t_s(k + 1)
    assert len(seen) == prob.n_keyframes - 1
    for k, P_pred, P_cur, t_update in seen:
        elapsed_s = prob.t_s(k + 1) - t_update          # from the last solve to the keyframe predicted
        # pure arithmetic on the same numbers: equal to rounding (1e-12 relative)
        np.testing.assert_allclose(P_pred, P_cur + np.eye(3) * nd2 * elapsed_s, rtol=1e-12, atol=0)
    n_multi = sum(1 for k, _, _, t in seen if prob.t_s(k + 1) - t > 1.5 * config.keyframe_dt_s)
    # with 4 keyframes an update, 3 of every 4 predictions span more than one interval; with 1, none
    assert (n_multi > 0) == (per_update > 1)
