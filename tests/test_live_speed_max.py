"""``fusion live --speed max`` in one thread, the stream's rows checked as a fast path, the per-sample
latencies binned at once (issue #17's live latency)."""
from __future__ import annotations

import threading

import numpy as np

from fusion import live
from fusion.estimators import config_from_profiles
from fusion.field import default_frame
from fusion.live.problem import StreamProblem
from fusion.live.status import LatencyHistogram
from fusion.sensors import get_gyro_profile, get_mag_profile
from fusion.simulate import simulate


class _Threads:
    """A sink noting, at each update, the threads alive beside the session's."""

    def __init__(self):
        self.names: set = set()

    def on_update(self, upd, session) -> None:
        self.names |= {t.name for t in threading.enumerate()}

    def on_tick(self, session) -> None:
        pass

    def close(self) -> None:
        pass


def _session(speed):
    meas = simulate("orbit", duration_s=400.0, seed=2)
    config = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), 100.0,
                                  frame=default_frame(meas), lag_s=10.0)
    sink = _Threads()
    summary = live.LiveSession(live.LogReplay(meas, config.frame), config, live.LiveOptions(speed=speed),
                               sinks=[sink]).run()
    return sink.names, summary


def test_max_speed_makes_its_blocks_between_deliveries_not_in_a_thread():
    # --speed max never idles: a prefetch thread would take the interpreter lock from the updates (measured:
    # the keyframe solution's p99 5.8-8.9 ms with it, 2.9 without)
    names, summary = _session(None)
    assert "fusion-live-source" not in names          # (other tests may have left threads of their own)
    assert summary.updates >= 390            # every keyframe of the 400 s (the alignment's catch-up included)


def test_latency_histogram_add_many_equals_add_one_by_one():
    rng = np.random.default_rng(3)
    x = np.exp(rng.uniform(np.log(1e-6), np.log(0.05), 5000))
    one, many = LatencyHistogram(), LatencyHistogram()
    for v in x:
        one.add(float(v))
    many.add_many(x[:1234])
    many.add_many(x[1234:])
    many.add_many([])
    np.testing.assert_array_equal(one.counts, many.counts)
    assert (one.n, one.max_s) == (many.n, many.max_s) and abs(one.sum_s - many.sum_s) < 1e-12
    assert list(one.recent) == list(many.recent)
    for p in (50, 95, 99):
        assert one.percentile_s(p) == many.percentile_s(p)


def test_add_gyro_fast_path_keeps_the_checks_of_the_slow_one():
    """A delivery that is finite and increasing takes every row without masks; one with a NaN row or a stamp
    out of order still drops and counts them (the fast path must not take it)."""
    cfg = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), 100.0, frame="eci")
    p = StreamProblem(cfg)
    t = np.arange(10, dtype=np.int64) * 10_000_000
    w = np.full((10, 3), 0.01)
    p.add_gyro(t, w)
    assert p.gyro_t_ns.end == 10 and p.counts["gyro_out_of_order"] == 0
    w2 = np.full((4, 3), 0.02)
    w2[1] = np.nan
    p.add_gyro(t[-1] + np.array([1, 2, 3, 4], dtype=np.int64) * 10_000_000, w2)    # one NaN row
    assert p.gyro_t_ns.end == 13 and p.counts["gyro_nan_dropped"] == 1
    p.add_gyro(np.array([5, 6], dtype=np.int64) * 10_000_000, np.zeros((2, 3)))      # both before the newest
    assert p.gyro_t_ns.end == 13 and p.counts["gyro_out_of_order"] == 2
    last = int(t[-1]) + 4 * 10_000_000          # the newest raw stamp (the rows keep it less the profile's delay)
    p.add_gyro(np.array([last, last + 5, last + 4], dtype=np.int64), np.zeros((3, 3)))  # a repeat, then a step back
    assert p.gyro_t_ns.end == 14 and p.counts["gyro_out_of_order"] == 4
    assert np.all(np.diff(p.gyro_t_ns.array()) > 0)


def test_a_block_that_fails_is_raised_after_the_rows_before_it():
    """--speed max makes the next block ahead of time (between deliveries): a source that fails on its third
    block still has the first two delivered whole before the error reaches the caller, as the prefetch
    thread had them."""
    import pytest

    from fusion.errors import LogError

    meas = simulate("orbit", duration_s=200.0, seed=2)
    config = config_from_profiles(get_gyro_profile("mpu6050"), get_mag_profile("hmc5883l"), 100.0,
                                  frame=default_frame(meas), lag_s=10.0)

    class Failing(live.LogReplay):
        def blocks(self):
            for i, blk in enumerate(super().blocks()):
                if i == 2:
                    raise LogError("block 3: expected a chunk, got garbage")
                yield blk

    source = Failing(meas, config.frame)
    first_two = sum(len(b.gyro_t_ns) for _, b in zip(range(2), live.LogReplay(meas, config.frame).blocks()))
    session = live.LiveSession(source, config, live.LiveOptions(speed=None))
    with pytest.raises(LogError, match="block 3"):
        session.run()
    assert session.estimator.counts["gyro_samples"] == first_two == 12000     # two 60 s blocks at 100 Hz
