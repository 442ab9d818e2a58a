"""Memory of a run (issue #17): the dense output built in blocks, and freed arrays given back to the
operating system (fusion/heap.py). Each tolerance says why."""
from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest

from fusion import heap
from fusion.estimators import dense, get_estimator
from fusion.estimators.setup import RunOptions, resolve
from fusion.simulate.scenarios import simulate

FIELDS = ("t_ns", "q_ref_body_wxyz", "gyro_bias_body_rad_s", "cov_att_rad2", "cov_bias_rad2_s2", "omega_body_rad_s")


@pytest.fixture(scope="module")
def orbit_minute():
    meas = simulate("orbit", duration_s=60.0, seed=3)
    return meas, resolve(meas, RunOptions()).config


@pytest.mark.parametrize("name", ["batch", "mekf"])      # the smoothers' blend and the filters' propagation
@pytest.mark.parametrize("rate_hz", [None, 10.0])
def test_dense_output_in_blocks_is_bit_identical_to_one_block(orbit_minute, monkeypatch, name, rate_hz):
    # every operation of the blend is row by row, so cutting the rows into blocks (here 1,000 rows: 6 blocks
    # and a remainder of the minute's 6,001 samples) must not change a single bit (exact equality, no tolerance)
    meas, config = orbit_minute
    est = get_estimator(name)(meas, config)
    monkeypatch.setattr(dense, "DENSE_BLOCK_ROWS", 10**9)
    whole = dense.dense_estimate(est, meas, config, output_rate_hz=rate_hz)
    monkeypatch.setattr(dense, "DENSE_BLOCK_ROWS", 1000 if rate_hz is None else 97)
    blocks = dense.dense_estimate(est, meas, config, output_rate_hz=rate_hz)
    assert len(whole.t_ns) > 5 * (1000 if rate_hz is None else 97)     # several blocks really ran
    for f in FIELDS:
        a, b = getattr(whole, f), getattr(blocks, f)
        assert a.dtype == b.dtype and a.shape == b.shape, f
        np.testing.assert_array_equal(a, b, err_msg=f)
    assert blocks.diagnostics == whole.diagnostics


SCENARIO = """
import sys, numpy as np
from fusion import heap
def rss():
    with open("/proc/self/status") as fh:
        return next(int(l.split()[1]) for l in fh if l.startswith("VmRSS:")) / 1024.0
use = sys.argv[1] == "1"
big = np.ones(2 << 20)          # a 16 MiB array freed: glibc raises its mmap threshold to 16 MiB (and trim's to 32)
del big
if use:
    heap.tune()
before = rss()
arrays = [np.ones(1 << 18) for _ in range(40)]     # 2 MiB each, every page written: now from the heap
grown = rss()
del arrays
if use:
    heap.trim()
print(before, grown, rss())
"""


def _scenario(use_heap: bool) -> tuple[float, float, float]:
    out = subprocess.run([sys.executable, "-c", SCENARIO, "1" if use_heap else "0"], capture_output=True, text=True,
                         check=True, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    before, grown, after = (float(x) for x in out.stdout.split())
    return before, grown, after


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc malloc and /proc/self/status: Linux only")
def test_freed_arrays_leave_the_resident_memory():
    # what a log's decoding does: a large temporary freed, then many arrays of a few MiB, freed again. Left to
    # glibc's dynamic thresholds, the freed arrays stay resident up to the raised trim threshold (measured
    # 16 MiB of the 80 standalone: more than 10 MiB shows the scenario is the real one, else it skips); with fusion.heap (threshold
    # fixed at 1 MiB, then trimmed) each array had its own mapping and the resident memory is back within
    # 4 MiB of where it started (measured 0: the margin is the interpreter's own small allocations)
    if not heap.tune():
        pytest.skip("the C library is not glibc: fusion.heap leaves the allocator alone")
    b0, g0, a0 = _scenario(False)
    b1, g1, a1 = _scenario(True)
    assert g0 - b0 > 70.0 and g1 - b1 > 70.0              # the 80 MiB really became resident both times
    if a0 - b0 <= 10.0:
        # seen once inside the whole suite (0 MiB retained without fusion.heap): then the scenario cannot
        # tell the two apart, and passing would prove nothing
        pytest.skip(f"glibc gave the arrays back without fusion.heap here ({a0 - b0:.1f} MiB retained)")
    assert a1 - b1 < 4.0, (b1, g1, a1)


def test_batch_guide_takes_the_filter_at_or_before_each_keyframe_after_convergence():
    # a fake filter at 10 Hz converged at 2.5 s: keyframes at 0..5 s get its epoch at or before them, and the
    # first keyframe guided is the first at or after the converge time (3 s)
    from types import SimpleNamespace

    from fusion.estimators.batch import guide_at_keyframes
    from fusion.types import Estimate
    t = np.arange(51, dtype=np.int64) * 100_000_000
    ang = np.radians(np.arange(51, dtype=float))          # a turn about z, 1 deg per epoch
    q = np.stack([np.cos(ang / 2), 0 * ang, 0 * ang, np.sin(ang / 2)], axis=1)
    b = np.tile([1e-3, 0.0, 0.0], (51, 1))
    guide = Estimate(estimator="mekf", frame="eci", t_ns=t, q_ref_body_wxyz=q, gyro_bias_body_rad_s=b,
                     cov_att_rad2=np.tile(np.eye(3), (51, 1, 1)), cov_bias_rad2_s2=np.tile(np.eye(3), (51, 1, 1)),
                     omega_body_rad_s=np.zeros((51, 3)), diagnostics={"converge_time_s": 2.5})
    prob = SimpleNamespace(kf_t_ns=np.arange(6, dtype=np.int64) * 1_000_000_000 + 50_000_000)   # 0.05 s after
    first, R, bias = guide_at_keyframes(prob, guide)
    assert first == 3
    yaw = np.degrees(np.arctan2(R[:, 1, 0], R[:, 0, 0]))
    np.testing.assert_allclose(yaw, [0, 10, 20, 30, 40, 50], atol=1e-9)     # epoch k*10, not the one after
    np.testing.assert_array_equal(bias, np.tile([1e-3, 0.0, 0.0], (6, 1)))
    assert guide_at_keyframes(prob, dataclasses.replace(guide, diagnostics={"converge_time_s": None})) is None


def test_batch_optimum_does_not_depend_on_the_filter_start(monkeypatch):
    # ten orbit minutes with the MPU6050's turn-on bias: the dead-reckoning drifts past the 10 deg switch,
    # so the filter's start is really used when the switch is 0 and never when it is infinite. The optimum
    # is the same either way: 1e-6 deg (Levenberg-Marquardt's relative tolerance 1e-9 on an error of ~1e4,
    # far below the 0.05 deg estimate error) and 1e-3 deg/h of bias
    from scipy.spatial.transform import Rotation

    from fusion.estimators import batch
    from fusion.estimators.problem import build_problem
    meas = simulate("orbit", duration_s=600.0, seed=5)
    config = resolve(meas, RunOptions()).config
    assert batch.initial_guide(build_problem(meas, config), meas, config) is not None   # the filter converged
    monkeypatch.setattr(batch, "GUIDE_AFTER_RAD", 0.0)
    guided = batch.estimate_batch(meas, config)
    monkeypatch.setattr(batch, "GUIDE_AFTER_RAD", float("inf"))
    dead = batch.estimate_batch(meas, config)
    d = (Rotation.from_quat(guided.q_ref_body_wxyz[:, [1, 2, 3, 0]]).inv()
         * Rotation.from_quat(dead.q_ref_body_wxyz[:, [1, 2, 3, 0]])).magnitude()
    assert np.degrees(d.max()) < 1e-6
    assert np.degrees(np.abs(guided.gyro_bias_body_rad_s - dead.gyro_bias_body_rad_s).max()) * 3600 < 1e-3


def _synthetic_hour(seconds: float = 3600.0):
    """A fused output of ``seconds`` of a 100 Hz gyro: 1 Hz estimator epochs and an attitude row at every
    gyro sample (what ``fusion run`` writes for an hour: /fusion/imu, /tf and sigma at 360,001 stamps)."""
    from fusion.types import Estimate
    rng = np.random.default_rng(17)
    n, k = int(seconds * 100) + 1, int(seconds) + 1
    t0 = 1_700_000_000_000_000_000

    def est(m, step_ns, name):
        q = rng.normal(size=(m, 4))
        a = rng.normal(size=(m, 3, 3)) * 1e-3
        return Estimate(estimator=name, frame="eci", t_ns=t0 + np.arange(m, dtype=np.int64) * step_ns,
                        q_ref_body_wxyz=q / np.linalg.norm(q, axis=1, keepdims=True),
                        gyro_bias_body_rad_s=rng.normal(size=(m, 3)) * 1e-4, cov_att_rad2=a @ a.transpose(0, 2, 1),
                        cov_bias_rad2_s2=a @ a.transpose(0, 2, 1) * 1e-4, omega_body_rad_s=rng.normal(size=(m, 3)))
    return est(k, 1_000_000_000, "batch"), est(n, 10_000_000, "batch")


def _traced_write_peak_mib(path, est, dense) -> float:
    import tracemalloc

    from logs.writer import write_fused
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        before = tracemalloc.get_traced_memory()[0]
        write_fused(path, est, dense=dense)
        return (tracemalloc.get_traced_memory()[1] - before) / 2**20
    finally:
        tracemalloc.stop()


def test_write_fused_holds_one_window_of_messages_not_the_whole_output(tmp_path):
    # issue #17: the writer must not hold every output message (nor a merge of all of them) at once. An hour's
    # output is 1.08 million messages, ~190 MiB of CDR payloads (Imu 332 B, TF 124 B, Vector3Stamped 64 B a
    # message); the whole-output merge alone (times, order, sizes, offsets: ~45 B a message) was ~50 MiB.
    # Measured on this synthetic hour: 73.3 MiB before the windowed merge and the chunk-wise derived fields,
    # 12.1 MiB after. What remains by design: one time window's merge (~2^17 messages x ~45 B = 6 MiB), one
    # chunk's records, its zstd copy and its rows' encoded fields (~4 MiB), arrays of the 3,601 epochs
    # (< 1 MiB). Bound 24 MiB: ~2x the measured for numpy / zstandard versions, a third of the old peak.
    from mcap.reader import make_reader
    est, dense = _synthetic_hour()
    peak = _traced_write_peak_mib(tmp_path / "hour.mcap", est, dense)
    with open(tmp_path / "hour.mcap", "rb") as fh:
        stats = make_reader(fh).get_summary().statistics
    assert stats.message_count == 3 * 360_001 + 2 * 3601                  # the file really holds the hour
    assert peak < 24.0, f"write_fused of an hour: traced peak {peak:.1f} MiB"
    # and it does not grow with the log: a quarter hour takes the same windows and chunks (measured 11.6 MiB,
    # 0.5 below the hour; before: 20.0, 53 below). 4 MiB: a tenth of what a per-message merge adds in 45 min
    est_q, dense_q = _synthetic_hour(900.0)
    peak_q = _traced_write_peak_mib(tmp_path / "quarter.mcap", est_q, dense_q)
    assert peak - peak_q < 4.0, f"hour {peak:.1f} MiB, quarter hour {peak_q:.1f} MiB"


def test_read_log_decodes_the_gyro_topic_chunk_by_chunk(tmp_path):
    # issue #17: read_log kept every payload of the log until it decoded each topic whole; the gyro's Imu
    # messages (~330 B each, 100 Hz: ~120 MiB an hour) were the bulk of the read's peak (3 h orbit: traced peak
    # 542 MiB, 223 after). Now the gyro topic is decoded after each chunk (scan_mcap(eager=...)) and only the
    # fields it needs are kept (~65 B a message). The arrays must be the same as the whole-topic decode's.
    import tracemalloc

    from logs.mcap_walk import scan_mcap
    from logs.reader import read_log
    from logs.writer import write_log
    path = tmp_path / "orbit.mcap"
    write_log(path, simulate("orbit", duration_s=1200.0, seed=2))
    scan = scan_mcap(path)                                   # no eager decoding: every payload kept
    imu_mib = sum(b[0].nbytes for cd in scan.topics()["/imu"] for b in cd.payloads.blocks()) / 2**20
    whole = read_log(path, scan=scan)
    del scan
    tracemalloc.start()
    try:
        eager = read_log(path)
        peak_mib = tracemalloc.get_traced_memory()[1] / 2**20
    finally:
        tracemalloc.stop()
    for name in ("gyro_t_ns", "omega_body_rad_s", "mag_t_ns", "b_body_T"):
        assert np.array_equal(getattr(whole, name), getattr(eager, name)), name
    assert (whole.accel_body_m_s2 is None) == (eager.accel_body_m_s2 is None)
    assert whole.notes == eager.notes
    # the whole read, every topic and the result included, below the gyro's payload bytes alone: they were all
    # held at once before (its decoded fields are a fifth of them, the other topics at 10 Hz a tenth each)
    assert peak_mib < imu_mib, (peak_mib, imu_mib)          # 20 min: 37 MiB of payloads; peak 61 before, 25 now
