"""fusion.metrics helpers that must give scipy's numbers exactly (the fused output and the summary are
compared bit for bit before and after a speed change)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from fusion import frames
from fusion.metrics import slerp_wxyz_at


def test_slerp_at_few_queries_is_scipy_slerp_to_the_bit():
    rng = np.random.default_rng(7)
    key_t_ns = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(5_000_000, 15_000_000, 5000))  # ~100 Hz, jittered
    q_wxyz = frames.rotation_to_quat_wxyz(Rotation.random(len(key_t_ns), random_state=3))
    # a few queries (the set-up is made for their intervals only): the ends, exact keys, random stamps
    t_ns = np.sort(np.concatenate([key_t_ns[[0, 1, 2, 2500, -2, -1]],
                                   rng.integers(key_t_ns[0], key_t_ns[-1], 400)]))
    t0 = key_t_ns[0]
    expected = Slerp((key_t_ns - t0).astype(float), frames.quat_wxyz_to_rotation(q_wxyz))((t_ns - t0).astype(float))
    got = slerp_wxyz_at(key_t_ns, q_wxyz, t_ns)
    np.testing.assert_array_equal(got.as_quat(), expected.as_quat())      # identical, not close
    # as many queries as keys: scipy's Slerp itself, the same numbers
    t_all = np.sort(rng.integers(key_t_ns[0], key_t_ns[-1], 6000))
    np.testing.assert_array_equal(slerp_wxyz_at(key_t_ns, q_wxyz, t_all).as_quat(),
                                  Slerp((key_t_ns - t0).astype(float), frames.quat_wxyz_to_rotation(q_wxyz))(
                                      (t_all - t0).astype(float)).as_quat())
