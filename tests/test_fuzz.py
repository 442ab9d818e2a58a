"""Robustness of the log reader and the ``fusion`` command against damaged and hostile MCAP files.

The short fuzz run of ``make test`` (hypothesis-driven structure-aware mutation, a few hundred
cases, derandomized so CI is reproducible); the long campaign is ``make fuzz`` (fuzz/run_fuzz.py).
Mutators, seeds and the contract live in tests/fuzz_corpus.py. Also here: resource bounds for
huge claimed sizes, input files never modified and outputs never half-written, the reader's
timing counters (gaps, steps back, duplicates, invalid stamps), saturation and unit mistakes.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import resource
import struct
import subprocess
import sys
import time
import tracemalloc
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests import fuzz_corpus as fc
import logs.mcap_file
import logs.writer
from fusion.cli import main
from fusion.errors import LogError, LogUnitsError
from fusion.types import Measurements
from logs import log_info, read_log
from logs import cdr
from logs import schemas as S
from fusion.gaps import gap_threshold_s
from logs.mcap_walk import MAX_CHUNK_UNCOMPRESSED_BYTES

T0_NS = 1_700_000_000_000_000_000
FUZZ_SETTINGS = dict(derandomize=True, deadline=None, database=None, print_blob=True,
                     suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                            HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    paths = fc.make_seeds(tmp_path_factory.mktemp("seeds"))
    data = {k: Path(p).read_bytes() for k, p in paths.items()}
    return data, {k: fc.parse_layout(v) for k, v in data.items()}


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _assert_contract(outcome: fc.Outcome, descs) -> None:
    assert not outcome.violations, "\n".join(["mutations:"] + list(descs) + ["violations:"] + outcome.violations)


# ---------------------------------------------------------------------------------------------
# Fuzzing (short run; the long one is `make fuzz`)

@settings(max_examples=220, **FUZZ_SETTINGS)
@given(data=st.data())
def test_fuzz_reader_mutated_files(seeds, tmp_path, data):
    """read_log / log_info / read_fused: a result or one-line LogError naming the file, nothing else."""
    blobs, layouts = seeds
    ch = fc.DrawChooser(data)
    name = fc.pick(ch, sorted(blobs))
    blob, descs = fc.mutate(blobs[name], ch, layout=layouts[name],
                            max_mutations=1 if name.startswith("real_") else 3)
    path = tmp_path / "mutated.mcap"
    path.write_bytes(blob)
    _assert_contract(fc.check_file(path, fused=name == "fused"), descs)


@settings(max_examples=25, **FUZZ_SETTINGS)
@given(data=st.data())
def test_fuzz_cli_run_mutated_files(seeds, tmp_path, data):
    """`fusion info` and `fusion run` exit 0 or 2 (one `error:` line naming the file), never 3; a
    failed run leaves the previous output and no .partial file; the input is unchanged."""
    blobs, layouts = seeds
    ch = fc.DrawChooser(data)
    name = fc.pick(ch, ("lab_turn", "lab_turn_chunks", "mcap_lz4", "fused"))
    blob, descs = fc.mutate(blobs[name], ch, layout=layouts[name])
    work = tmp_path / f"w{time.perf_counter_ns()}"
    work.mkdir()
    path = work / "mutated.mcap"
    path.write_bytes(blob)
    _assert_contract(fc.check_file(path, fused=name == "fused", cli_run=True, work_dir=work), descs)


@pytest.mark.parametrize("seed_name", fc.SMALL_SEEDS)
def test_truncated_removed_duplicated_at_every_record(seeds, tmp_path, seed_name):
    """Every top-level record boundary (and one byte past it), every record removed and duplicated,
    and every record boundary inside the first chunk (with a valid CRC); here 30 top-level records and
    40 inner boundaries a seed, spread evenly: `make fuzz` does every one."""
    blobs, layouts = seeds
    cases = list(fc.systematic_cases(blobs, layouts, inner_cap=40, names=(seed_name,), top_cap=30))
    assert len(cases) > 40
    path = tmp_path / "cut.mcap"
    for label, _name, blob in cases:
        path.write_bytes(blob)
        _assert_contract(fc.check_file(path, fused=seed_name == "fused"), [label])


def test_systematic_truncation_keeps_a_clean_prefix(seeds, tmp_path):
    """Cut after each chunk of the multi-chunk log: the gyro read is a prefix of the intact log's."""
    blobs, layouts = seeds
    lay = layouts["lab_turn_chunks"]
    full = read_log(_write(tmp_path / "full.mcap", blobs["lab_turn_chunks"]))
    chunk_ends = [lay.records[i].end for i in lay.chunks()]
    n_prev = 0
    for cut in chunk_ends[len(chunk_ends) // 3::5]:
        m = read_log(_write(tmp_path / "cut.mcap", blobs["lab_turn_chunks"][:cut]))
        n = len(m.gyro_t_ns)
        assert m.notes["truncated"] is True and n >= n_prev
        np.testing.assert_array_equal(m.gyro_t_ns, full.gyro_t_ns[:n])
        np.testing.assert_array_equal(m.omega_body_rad_s, full.omega_body_rad_s[:n])
        n_prev = n


def _write(path: Path, blob: bytes) -> Path:
    path.write_bytes(blob)
    return path


# ---------------------------------------------------------------------------------------------
# Resource bounds: huge claimed sizes fail fast with a small footprint

def _with_chunk(blob: bytes, lay, fn) -> bytes:
    """Replace the first chunk record with fn(record bytes) -> new bytes."""
    rec = lay.records[lay.chunks()[0]]
    return blob[:rec.start] + fn(bytearray(blob[rec.start:rec.end]), rec) + blob[rec.end:]


def _claim_uncompressed(size):
    def fn(b, rec):
        struct.pack_into("<Q", b, 9 + 16, size)
        return bytes(b)
    return fn


def _record_length(size):
    def fn(b, rec):
        struct.pack_into("<Q", b, 1, size)
        return bytes(b)
    return fn


def _records_length(size):
    def fn(b, rec):
        n = struct.unpack_from("<I", b, 9 + 28)[0]
        struct.pack_into("<Q", b, 9 + 32 + n, size)
        return bytes(b)
    return fn


def _zstd_content_size_huge(b, rec):
    class One:
        def randint(self, lo, hi):
            return lo
    lay = fc.Layout(buf=bytes(b), records=[dataclasses.replace(rec, start=0, end=len(b))])
    new, _ = fc._zstd_huge_frame(bytes(b), lay, 0, One())
    return new


def _inner_edit(edit):
    """Edit the first chunk's decompressed records, recompress with a valid CRC and sizes."""
    def fn(b, rec):
        records = bytearray(rec.chunk.records)
        edit(records, rec.chunk.inner)
        return fc.chunk_record(bytes(b), dataclasses.replace(rec, start=0, end=len(b)), bytes(records))
    return fn


def _every_imu_frame_id_len(value):
    def edit(records, inner):
        for m in inner.messages:
            if m.schema == S.IMU:
                struct.pack_into("<I", records, m.payload + 12, value)
    return edit


def _every_message_length(value):
    def edit(records, inner):
        for m in inner.messages[:1]:
            struct.pack_into("<Q", records, inner.records[m.record].start + 1, value)
    return edit


HUGE_CASES = {
    "chunk claims 2**62 bytes uncompressed": _claim_uncompressed(1 << 62),
    "chunk claims 1 GiB + 1 uncompressed": _claim_uncompressed(MAX_CHUNK_UNCOMPRESSED_BYTES + 1),
    "chunk claims 65 MiB from 20 kB (ratio)": _claim_uncompressed(65 << 20),
    "chunk record length 2**63": _record_length(1 << 63),
    "chunk record length 2**64-1": _record_length((1 << 64) - 1),
    "chunk records length 2**62": _records_length(1 << 62),
    "zstd frame claims a huge content size": _zstd_content_size_huge,
    "CDR frame_id length 2**32-1 in every Imu": _inner_edit(_every_imu_frame_id_len(0xFFFFFFFF)),
    "CDR frame_id length 2**31 in every Imu": _inner_edit(_every_imu_frame_id_len(1 << 31)),
    "message record length 2**63 inside the chunk": _inner_edit(_every_message_length(1 << 63)),
}


@pytest.mark.parametrize("case", sorted(HUGE_CASES))
def test_huge_claimed_sizes_fail_fast_with_small_memory(seeds, tmp_path, case):
    blobs, layouts = seeds
    blob = _with_chunk(blobs["lab_turn"], layouts["lab_turn"], HUGE_CASES[case])
    path = _write(tmp_path / "huge.mcap", blob)
    rss0_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    t = time.perf_counter()
    try:
        with pytest.raises(LogError, match=r"huge\.mcap: ") as exc:
            read_log(path)
        info = log_info(path)
        elapsed_s = time.perf_counter() - t
        peak_bytes = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    rss_delta_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0_kb) / 1024
    assert "\n" not in str(exc.value)
    assert info["truncated"] or "undecodable" in str(exc.value) or "cannot decode" in " ".join(info["warnings"])
    assert elapsed_s < 2.0, f"{case}: {elapsed_s:.2f} s"
    assert peak_bytes < 200e6, f"{case}: tracemalloc peak {peak_bytes / 1e6:.0f} MB"
    assert rss_delta_mb < 200, f"{case}: ru_maxrss grew {rss_delta_mb:.0f} MB"


def test_bounded_chunk_limits_hold_at_their_edges():
    # the claimed-size check at its edges (the HUGE_CASES above go through whole files): 1 GiB is the most a
    # chunk may claim (mcap writers default to 1-4 MiB chunks), and above 64 MiB at most 64x its compressed
    # size (zstd on our float rows compresses ~3-10x); one byte over either edge is damage, named in one line
    import logs.mcap_walk as R
    one_gib = 1 << 30
    R._check_claimed_size("chunk at 0", one_gib, one_gib // 64)                  # both limits exactly met
    with pytest.raises(R._Damage, match="more than the 1073741824 bytes"):
        R._check_claimed_size("chunk at 0", one_gib + 1, one_gib)
    R._check_claimed_size("chunk at 0", 64 << 20, 1)                             # below 64 MiB: no ratio check
    with pytest.raises(R._Damage, match="more than 64x"):
        R._check_claimed_size("chunk at 0", 64 * (2 << 20) + 1, 2 << 20)


# ---------------------------------------------------------------------------------------------
# Nothing lost: inputs never modified, outputs never half-written

@pytest.fixture(scope="module")
def short_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("short") / "lab_turn.mcap"
    assert main(["simulate", "--scenario", "lab-turn", "--duration", "3", "--seed", "4", "-o", str(path)]) == 0
    return path


def test_input_unchanged_by_info_run_compare(short_log, tmp_path, capsys):
    before = (_sha(short_log), os.stat(short_log).st_mtime_ns, os.stat(short_log).st_mode)
    assert main(["info", str(short_log)]) == 0
    assert main(["info", str(short_log), "--json"]) == 0
    assert main(["run", str(short_log), "-o", str(tmp_path / "f.mcap")]) == 0
    assert main(["compare", str(short_log), "--estimators", "isam2,mekf", "--json", str(tmp_path / "c.json")]) == 0
    capsys.readouterr()
    assert (_sha(short_log), os.stat(short_log).st_mtime_ns, os.stat(short_log).st_mode) == before


def test_reader_opens_read_only(short_log, monkeypatch):
    import builtins
    modes = []
    real_open = builtins.open

    def spy(file, mode="r", *a, **k):
        if os.fspath(file) == os.fspath(short_log):
            modes.append(mode)
        return real_open(file, mode, *a, **k)

    monkeypatch.setattr(builtins, "open", spy)
    read_log(short_log)
    log_info(short_log)
    assert modes and set(modes) == {"rb"}


class _Boom(Exception):
    pass


def _fail_after(monkeypatch, n_calls: int, exc: BaseException):
    """The writer's chunk encoder (zstd) raises on its n-th call: a failure midway through a file."""
    real = logs.mcap_file.zstandard.compress
    calls = {"n": 0}

    def compress(data, *a, **k):
        calls["n"] += 1
        if calls["n"] >= n_calls:
            raise exc
        return real(data, *a, **k)

    monkeypatch.setattr(logs.mcap_file.zstandard, "compress", compress)
    monkeypatch.setattr(logs.mcap_file, "CHUNK_SIZE_BYTES", 8 * 1024)
    return calls


@pytest.mark.parametrize("exc, rc", [(KeyboardInterrupt(), 130), (OSError(28, "No space left on device"), 3)])
def test_run_failing_midway_keeps_the_previous_output(short_log, tmp_path, capsys, monkeypatch, exc, rc):
    out = tmp_path / "fused.mcap"
    assert main(["run", str(short_log), "-o", str(out), "--no-check"]) == 0
    good = _sha(out)
    calls = _fail_after(monkeypatch, 3, exc)
    assert main(["run", str(short_log), "-o", str(out), "--no-check"]) == rc
    _, err = capsys.readouterr()
    # two chunks had been written to the temp file when the third compression failed; the compression runs
    # one chunk ahead in a worker thread (logs.mcap_file), so the fourth may have started before it was seen
    assert calls["n"] in (3, 4)
    assert err.count("\n") == 1 and err.startswith("error: ")
    assert _sha(out) == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fused.mcap"]      # no .partial left


def test_write_log_failing_midway_keeps_the_previous_file(tmp_path, monkeypatch):
    from fusion.simulate.scenarios import simulate
    meas = simulate("lab-turn", seed=3, duration_s=3.0)
    path = tmp_path / "log.mcap"
    logs.writer.write_log(path, meas)
    good = _sha(path)
    _fail_after(monkeypatch, 2, _Boom("encoder failed"))
    with pytest.raises(_Boom):
        logs.writer.write_log(path, meas)
    assert _sha(path) == good and sorted(p.name for p in tmp_path.iterdir()) == ["log.mcap"]


def test_killed_writer_leaves_the_previous_output(short_log, tmp_path):
    """SIGKILL midway (no cleanup runs): the target is still the old file; only a .partial remains."""
    out = tmp_path / "fused.mcap"
    out.write_bytes(fc.PREVIOUS_OUTPUT)
    code = (
        "import os, signal, sys\n"
        "import logs.mcap_file\nimport logs.writer\n"
        "real = logs.mcap_file.zstandard.compress\n"
        "calls = [0]\n"
        "def compress(data, *a, **k):\n"
        "    calls[0] += 1\n"
        "    if calls[0] == 3:\n"
        "        os.kill(os.getpid(), signal.SIGKILL)\n"
        "    return real(data, *a, **k)\n"
        "logs.mcap_file.zstandard.compress = compress\n"
        "logs.mcap_file.CHUNK_SIZE_BYTES = 8192\n"
        "from fusion.cli import main\n"
        f"main(['run', {str(short_log)!r}, '-o', {str(out)!r}, '--no-check', '--estimator', 'mekf'])\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=fc.REPO, capture_output=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(fc.REPO)})
    assert r.returncode == -9, r.stderr.decode()[-2000:]
    assert out.read_bytes() == fc.PREVIOUS_OUTPUT
    leftovers = [p.name for p in tmp_path.iterdir() if p.name != "fused.mcap"]
    assert all(n.startswith(".fused.mcap.") and n.endswith(".partial") for n in leftovers)


# ---------------------------------------------------------------------------------------------
# Timestamps at the reader level

def _write_raw(path: Path, gyro_stamps_ns, mag_stamps_ns, *, omega=None, b=None, gyro_nanosec=None) -> Path:
    """/imu and /mag messages in exactly the given file order (log_time increasing regardless);
    ``gyro_nanosec`` {index: value} writes a raw header.stamp.nanosec (e.g. >= 1e9)."""
    from mcap.writer import Writer as McapWriter
    g = np.asarray(gyro_stamps_ns, dtype=np.int64)
    m = np.asarray(mag_stamps_ns, dtype=np.int64)
    rng = np.random.default_rng(11)
    omega = rng.normal(size=(len(g), 3)) * 0.1 if omega is None else omega
    b = rng.normal(size=(len(m), 3)) * 1e-6 + np.array([2e-5, 0.0, 4e-5]) if b is None else b
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start("ros2", "test")
        cid = w.register_channel("/imu", "cdr", w.register_schema(S.IMU, "ros2msg", S.MSGDEF_TEXT[S.IMU].encode()))
        mid = w.register_channel("/mag", "cdr", w.register_schema(S.MAGNETIC_FIELD, "ros2msg",
                                                                  S.MSGDEF_TEXT[S.MAGNETIC_FIELD].encode()))
        # negative stamps cannot go through cdr.encode (split_stamp checks): pack sec/nanosec here
        def payloads(schema, stamps, **fields):
            out = cdr.encode(schema, np.zeros(len(stamps), dtype=np.int64) + T0_NS, "body", **fields)
            fixed = []
            for p, t in zip(out, stamps.tolist()):
                sec, nsec = divmod(t, 1_000_000_000)
                fixed.append(p[:4] + struct.pack("<iI", sec, nsec) + p[12:])
            return fixed
        for i, p in enumerate(payloads(S.IMU, g, angular_velocity=omega)):
            if gyro_nanosec and i in gyro_nanosec:
                p = p[:8] + struct.pack("<I", gyro_nanosec[i]) + p[12:]
            w.add_message(cid, T0_NS + i, p, T0_NS + i)
        for i, p in enumerate(payloads(S.MAGNETIC_FIELD, m, magnetic_field=b)):
            w.add_message(mid, T0_NS + i, p, T0_NS + i)
        w.finish()
    return path


def _times(n, period_ns, t0=T0_NS):
    return t0 + np.arange(n, dtype=np.int64) * period_ns


def test_gaps_are_listed_with_start_and_length(tmp_path):
    g = _times(6000, 10_000_000)                      # 60 s at 100 Hz
    g = np.concatenate([g[:1000], g[4000:]])          # 30 s without gyro after 9.99 s
    m = _times(600, 100_000_000)
    m = np.concatenate([m[:300], m[310:]])            # a 1.1 s magnetometer hole after 29.9 s
    notes = read_log(_write_raw(tmp_path / "gap.mcap", g, m)).notes
    assert notes["gyro_gap_count"] == 1 and notes["mag_gap_count"] == 1
    (start_s, length_s), = notes["gyro_gaps"]
    assert start_s == pytest.approx(9.99, abs=1e-9) and length_s == pytest.approx(30.01, abs=1e-9)
    (start_s, length_s), = notes["mag_gaps"]
    assert start_s == pytest.approx(29.9, abs=1e-9) and length_s == pytest.approx(1.1, abs=1e-9)
    assert notes["gyro_backwards"] == 0 and notes["gyro_duplicates"] == 0


def test_gap_is_the_estimators_gap_half_a_second_and_ten_periods(tmp_path):
    # one definition (fusion.gaps): the reader's notes count exactly the steps the estimators will not
    # integrate across (problem.gyro_gap_threshold_s with the default gap_s); at 100 Hz the 0.5 s floor
    # decides, at 10 Hz ten periods (1 s) do
    from fusion.estimators.base import EstimatorConfig
    from fusion.estimators.problem import gyro_gap_threshold_s
    for period_s in (0.01, 0.1, 0.005):
        assert gap_threshold_s(period_s) == gyro_gap_threshold_s(EstimatorConfig(), period_s)
    g = _times(1000, 10_000_000)
    g[300:] += 490_000_000                             # one step of 0.5 s at 100 Hz: the threshold, not a gap
    g[600:] += 10_000_000                              # a step of 20 ms (one dropped sample): not a gap
    g[800:] += 500_000_000                             # one step of 0.51 s: a gap
    m = _times(100, 100_000_000, t0=T0_NS + 5_000_000)
    m[40:] += 900_000_000                              # one step of 1.0 s at 10 Hz: ten periods, not a gap
    m[70:] += 1_900_000_000                            # one step of 2.0 s: a gap
    notes = read_log(_write_raw(tmp_path / "g.mcap", g, m)).notes
    assert notes["gyro_gap_count"] == 1 and notes["gyro_gaps"][0][1] == pytest.approx(0.51, abs=1e-12)
    assert notes["mag_gap_count"] == 1 and notes["mag_gaps"][0][1] == pytest.approx(2.0, abs=1e-12)


def test_steps_backwards_duplicates_and_invalid_stamps_are_counted(tmp_path):
    g = _times(200, 10_000_000)
    g[[50, 51]] = g[[51, 50]]                          # one swap: one step back
    g[120] = g[100]                                    # a jump back to an earlier stamp (a duplicate too)
    g[150] = -5_000_000_000                            # sec = -5: not a builtin_interfaces/Time
    m = _times(20, 100_000_000)
    m[10] = m[9]                                       # a repeated magnetometer stamp
    m[15] = m[3] - 1                                   # a step back
    meas = read_log(_write_raw(tmp_path / "odd.mcap", g, m, gyro_nanosec={160: 1_500_000_000}))
    n = meas.notes
    assert n["gyro_backwards"] == 2 and n["gyro_out_of_order"] == 2      # 51->50 and 119->120; invalid not counted
    assert n["gyro_duplicates"] == 1 and n["gyro_invalid_stamps"] == 2   # sec < 0, nanosec >= 1e9
    assert n["mag_duplicates"] == 1 and n["mag_backwards"] == 1 and "mag_invalid_stamps" not in n
    assert any("2 messages with an invalid header.stamp (sec < 0 or nanosec >= 1e9) dropped" in w
               for w in n["warnings"])
    assert len(meas.gyro_t_ns) == 197 and np.all(np.diff(meas.gyro_t_ns) > 0) and meas.gyro_t_ns[0] > 0


def test_all_invalid_stamps_is_a_log_error(tmp_path):
    g = -np.arange(1, 11, dtype=np.int64) * 1_000_000_000
    with pytest.raises(LogError, match=r"bad\.mcap: topic '/imu' \(gyro\): expected messages with a valid "
                                       r"header\.stamp \(sec >= 0, nanosec < 1e9\), got none"):
        read_log(_write_raw(tmp_path / "bad.mcap", g, _times(5, 100_000_000)))


def test_clean_log_has_zero_counters(short_log):
    n = read_log(short_log).notes
    assert n["gyro_gaps"] == [] and n["mag_gaps"] == [] and n["gyro_gap_count"] == 0
    assert n["gyro_backwards"] == 0 and n["mag_backwards"] == 0
    assert n["gyro_saturated"] == 0 and n["gyro_saturation_level_rad_s"] is None
    assert n["gyro_invalid"] == 0 and n["mag_invalid"] == 0 and n["mag_zero"] == 0
    assert n["warnings"] == []


def test_non_finite_and_zero_values_become_not_measured(tmp_path):
    g, m = _times(100, 10_000_000), _times(10, 100_000_000)
    omega = np.full((100, 3), 0.05)
    omega[3, 1] = np.inf
    omega[4, 0] = 1e300
    omega[5, 2] = np.nan
    b = np.tile([2e-5, 0.0, 4e-5], (10, 1))
    b[2] = 0.0
    b[3, 0] = -np.inf
    meas = read_log(_write_raw(tmp_path / "v.mcap", g, m, omega=omega, b=b))
    n = meas.notes
    assert n["gyro_invalid"] == 2 and n["gyro_nan"] == 3
    assert n["mag_invalid"] == 1 and n["mag_zero"] == 1 and n["mag_nan"] == 2
    assert np.all(np.isnan(meas.omega_body_rad_s[[3, 4]])) and np.all(np.isnan(meas.b_body_T[[2, 3]]))
    assert np.isnan(meas.omega_body_rad_s[5, 2]) and meas.omega_body_rad_s[5, 0] == 0.05   # NaN rows as they were


def test_truth_quaternion_not_unit_is_a_log_error(tmp_path):
    from fusion.simulate.scenarios import simulate
    meas = simulate("lab-turn", seed=1, duration_s=2.0)
    q = meas.truth.q_ref_body_wxyz.copy()
    q[5] = 0.0
    bad = dataclasses.replace(meas, truth=dataclasses.replace(meas.truth, q_ref_body_wxyz=q))
    logs.writer.write_log(tmp_path / "t.mcap", bad)
    with pytest.raises(LogError, match=r"t\.mcap: topic '/truth/attitude': expected unit quaternions .* "
                                       r"the first \|q\| = 0 at sample 5"):
        read_log(tmp_path / "t.mcap")


# ---------------------------------------------------------------------------------------------
# Saturation and unit mistakes

def test_saturated_gyro_is_flagged_with_its_level(tmp_path):
    level = np.deg2rad(250.0)                          # a +-250 deg/s part
    t = np.arange(400) * 0.01
    omega = np.zeros((400, 3))
    omega[:, 0] = 6.0 * np.sin(2 * np.pi * 0.5 * t)    # peaks at 6 rad/s: clipped at 4.363
    omega[:, 1] = 0.01 * np.cos(t)
    omega[:, 0] = np.clip(omega[:, 0], -level, level)
    n_clipped = int(np.sum(np.abs(omega[:, 0]) == level))
    assert n_clipped > 50
    meas = read_log(_write_raw(tmp_path / "sat.mcap", _times(400, 10_000_000), _times(40, 100_000_000),
                               omega=omega))
    assert meas.notes["gyro_saturated"] == n_clipped
    assert meas.notes["gyro_saturation_level_rad_s"] == level
    assert any("clip level |omega| = 4.36332 rad/s (250 deg/s)" in w for w in meas.notes["warnings"])


def test_quantised_gyro_without_clipping_is_not_flagged(tmp_path):
    lsb = np.deg2rad(250.0) / 32768                    # 16-bit counts
    t = np.arange(2000) * 0.01
    rng = np.random.default_rng(3)
    omega = np.stack([0.4 * np.sin(2 * np.pi * 0.2 * t), rng.normal(size=2000) * 3 * lsb,
                      np.full(2000, 7.3e-5)], axis=1)  # a smooth turn, noise, a constant tiny rate
    omega = np.rint(omega / lsb) * lsb
    meas = read_log(_write_raw(tmp_path / "q.mcap", _times(2000, 10_000_000), _times(200, 100_000_000),
                               omega=omega))
    assert meas.notes["gyro_saturated"] == 0 and meas.notes["gyro_saturation_level_rad_s"] is None


def test_simulated_8bit_gyro_saturation_is_seen_by_the_reader(tmp_path):
    from fusion.sensors import MPU6050
    from fusion.simulate.scenarios import simulate
    prof = dataclasses.replace(MPU6050, name="8bit", bits=8)          # clips at 127 counts = 0.97 deg/s
    meas = simulate("lab-turn", seed=5, gyro_profile=prof)
    logs.writer.write_log(tmp_path / "8bit.mcap", meas)
    n = read_log(tmp_path / "8bit.mcap").notes
    assert n["gyro_saturated"] > 0
    assert n["gyro_saturation_level_rad_s"] == pytest.approx(np.abs(meas.omega_body_rad_s).max())
    assert _notes_of(simulate("lab-turn", seed=5), tmp_path)["gyro_saturated"] == 0


def _notes_of(meas: Measurements, folder: Path) -> dict:
    logs.writer.write_log(folder / "plain.mcap", meas)
    return read_log(folder / "plain.mcap").notes


@pytest.mark.parametrize("scale, pattern", [
    (1e6, r"topic '/mag': expected magnetic field in tesla .*; looks like microtesla: multiply by 1e-6"),
    (1e7, r"topic '/mag': expected magnetic field in tesla .*; looks like milligauss: multiply by 1e-7"),
])
def test_cli_magnetometer_unit_mistake_is_one_line_with_the_unit(tmp_path, capsys, scale, pattern):
    from fusion.simulate.scenarios import simulate
    meas = simulate("lab-turn", seed=2, duration_s=3.0)
    p = tmp_path / "unit.mcap"
    logs.writer.write_log(p, dataclasses.replace(meas, b_body_T=meas.b_body_T * scale))
    with pytest.raises(LogUnitsError, match=pattern):
        read_log(p)
    assert main(["run", str(p), "-o", str(tmp_path / "o.mcap")]) == 2
    _, err = capsys.readouterr()
    assert err.count("\n") == 1 and err.startswith("error: ") and "unit.mcap" in err
    assert not (tmp_path / "o.mcap").exists()


def test_cli_gyro_in_deg_s_is_one_line_with_the_unit(tmp_path, capsys):
    from fusion.simulate.scenarios import simulate
    meas = simulate("lab-turn", seed=2, duration_s=3.0)
    omega_deg_s = np.rad2deg(meas.omega_body_rad_s) + np.array([60.0, 0.0, 0.0])   # 24 deg/s turn + offset
    p = tmp_path / "deg.mcap"
    logs.writer.write_log(p, dataclasses.replace(meas, omega_body_rad_s=omega_deg_s))
    with pytest.raises(LogUnitsError, match=r"topic '/imu': expected angular velocity in rad/s .* "
                                            r"looks like deg/s: multiply by pi/180 = 0\.01745329"):
        read_log(p)
    assert main(["run", str(p), "-o", str(tmp_path / "o.mcap")]) == 2
    _, err = capsys.readouterr()
    assert err.count("\n") == 1 and "deg.mcap" in err and "deg/s" in err


def test_crc_still_guards_chunks(seeds, tmp_path):
    """A flipped byte inside a compressed chunk with the original CRC: damage, never wrong data."""
    blobs, layouts = seeds
    lay = layouts["lab_turn_chunks"]
    rec = lay.records[lay.chunks()[3]]
    records = bytearray(rec.chunk.records)
    m = next(x for x in rec.chunk.inner.messages if x.schema == S.IMU)
    records[m.payload + 100] ^= 0x40                     # inside angular_velocity / its covariance
    assert zlib.crc32(bytes(records)) != zlib.crc32(rec.chunk.records)
    blob = fc.replace_record(blobs["lab_turn_chunks"], rec,
                             fc.chunk_record(blobs["lab_turn_chunks"], rec, bytes(records), crc="stale"))
    meas = read_log(_write(tmp_path / "crc.mcap", blob))
    assert meas.notes["truncated"] is True and "CRC mismatch" in meas.notes["warnings"][0]
