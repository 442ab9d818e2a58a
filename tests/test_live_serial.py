"""``fusion live --serial``: line formats, the period check, and whole sessions through a pseudo-terminal
fed by a fake thesis board (tests/serial_board.py) with jitter, drops, garbage, a torn line and an unplug."""
from __future__ import annotations

import math
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.cli import main as cli_main
from fusion.errors import LogError
from fusion.live.line_clock import LineClock
from fusion.simulate import simulate
from fusion.units import DEG_H_PER_RAD_S
from logs.mcap_walk import scan_mcap
from logs.reader import read_fused, read_log
from logs.serial_lines import BLANK, HEADER, MALFORMED, OK, CsvLines, GyroZMissing, ThesisLines
from fusion.foxglove_layout import layout
from tests.layout_check import check_file
from tests.serial_board import FakeBoard, thesis_lines

LINE = ("X: 218.00 [mG],\t Y: -54.00 [mG],\t Z: 436.00  [mG],\t\t Direccion: 123.40 [Grados]\t\t  "
        "X: 1.5000 [Grad/s], Y: -0.5000 [Grad/s], Z: {z} [Grad/s]")


# ----------------------------------------------------------------------------- line formats

def test_thesis_line_counts_and_z_fill():
    p = ThesisLines(gyro_z_fill_deg_s=0.0).parse(LINE.format(z="f"))
    assert p.kind == OK and p.gyro_z_filled
    np.testing.assert_allclose(p.b_body_T, np.array([218.0, -54.0, 436.0]) / 1090.0 * 1e-4, rtol=1e-12)
    np.testing.assert_allclose(p.omega_body_rad_s, np.radians([1.5, -0.5, 0.0]), rtol=1e-12)
    q = ThesisLines().parse(LINE.format(z="2.25"))
    assert q.kind == OK and not q.gyro_z_filled and q.omega_body_rad_s[2] == pytest.approx(math.radians(2.25))
    with pytest.raises(GyroZMissing, match=r"'Z: f'.*--gyro-z-fill 0.*magnetometer alone"):
        ThesisLines().parse(LINE.format(z="f"))
    t = ThesisLines(gyro_z_fill_deg_s=0.0)
    assert [t.parse(x).kind for x in ("", "  \t", LINE[:40], "\xff\xfe garbage", LINE.format(z="nan"))] == \
        [BLANK, BLANK, MALFORMED, MALFORMED, MALFORMED]


def test_csv_lines_header_units_and_garbage():
    c = CsvLines()
    assert c.parse("0.05,1,2,3,4,5,6").kind == MALFORMED            # before any header
    assert c.parse("t_s,gx_deg_s,gy_deg_s,gz_deg_s,mx_uT,my_uT,mz_uT").kind == HEADER
    p = c.parse("0.05,1.0,-2.0,3.0,20.0,-5.0,40.0")
    assert p.kind == OK
    np.testing.assert_allclose(p.omega_body_rad_s, np.radians([1.0, -2.0, 3.0]), rtol=1e-12)
    np.testing.assert_allclose(p.b_body_T, [20e-6, -5e-6, 40e-6], rtol=1e-12)
    assert [c.parse(x).kind for x in ("0.1,1,2", "0.1,a,b,c,d,e,f", "0.1,1,2,3,4,5,6,7", "0.1,1,2,3,nan,5,6")] == \
        [MALFORMED] * 4
    # a device reset reprints the header, in another order and units
    assert c.parse("mz_T,my_T,mx_T,gz_rad_s,gy_rad_s,gx_rad_s").kind == HEADER
    np.testing.assert_allclose(c.parse("3e-5,2e-5,1e-5,0.3,0.2,0.1").b_body_T, [1e-5, 2e-5, 3e-5])
    assert c.parse("gx_furlong,gy_rad_s,gz_rad_s,mx_T,my_T,mz_T").kind == MALFORMED   # a bad unit: noise


# ----------------------------------------------------------------------------- the period check

def test_line_clock_counts_drops_not_late_reads():
    P = 50_000_000
    rng = np.random.default_rng(4)
    clock = LineClock(0.05)
    slots = [k for k in range(2000) if k not in (100, 500, 501, 900)]          # 3 gaps, 4 lines dropped
    # (a late read is never followed by a drop here: a line read late just after a lost one is
    # indistinguishable from two lost lines)
    late = rng.uniform(0.0, 0.99 * P, len(slots)) * (rng.random(len(slots)) < 0.05)  # 5 % read late by < 50 ms
    late[1::2] = 0.0                # a stall delays one line (a longer one makes a burst, spaced back by the source)
    late[np.isin(slots, [101, 502, 901])] = 0.0
    jitter = rng.uniform(-2e6, 2e6, len(slots))                                 # +-2 ms firmware jitter
    for k, dl, j in zip(slots, late, jitter):
        clock.arrive(int(k * P + j + dl))
    assert (clock.gaps, clock.dropped) == (3, 4)
    assert clock.measured_period_s == pytest.approx(0.05, abs=2e-4)   # median of 2000 intervals, +-2 ms jitter
    clock.mark_disconnect()
    clock.arrive(int(2040 * P))
    assert clock.missed_disconnected == 40 and clock.dropped == 4


def test_line_clock_a_host_stall_is_not_a_dropped_line():
    # the host stalls (a loaded machine): three lines are read together 0.95 period after the third's slot,
    # stamped back from the read (serial.py), so the first looks 0.95 period late (> the 0.9 tolerance);
    # the next read's line comes on time, 0.05 period after the burst: the burst was a late read, not a drop
    P = 50_000_000
    clock = LineClock(0.05)
    for k in range(100):
        clock.arrive(k * P)
    T = 102 * P + int(0.95 * P)
    for i, t in enumerate((T - 2 * P, T - P, T)):
        clock.arrive(t, same_read=i > 0)
    for k in range(103, 200):
        clock.arrive(k * P)
    assert (clock.gaps, clock.dropped) == (0, 0)
    for k in range(201, 300):                    # slot 200 really lost: still counted
        clock.arrive(k * P)
    assert (clock.gaps, clock.dropped) == (1, 1)


def test_line_clock_reports_a_period_the_firmware_does_not_keep():
    clock = LineClock(0.05)
    for k in range(300):
        clock.arrive(int(k * 0.175e9))            # a 120-byte line at 9600 baud: 125 ms + the 50 ms wait
    assert "175.0 ms" in clock.period_warning
    assert clock.dropped == 0 and clock.period_ns == pytest.approx(0.175e9)   # counted on the measured period
    clock.arrive(int(301 * 0.175e9))
    assert (clock.gaps, clock.dropped) == (1, 1)


# ----------------------------------------------------------------------------- whole sessions

SITE = "19.43,-99.13,2240"


def _static_board_log(duration_s: float, seed: int = 7):
    return simulate("lab-static", duration_s=duration_s, seed=seed, gyro_rate_hz=20.0, mag_rate_hz=20.0)


def _run_session(tmp_path, capsys, duration_s, board_kw, seed=7):
    meas = _static_board_log(duration_s + 2.0, seed)
    link = tmp_path / "ttyBOARD"
    board = FakeBoard(thesis_lines(meas)[: int(duration_s / 0.05)], link, **board_kw).start()
    out = tmp_path / "session.mcap"
    try:
        rc = cli_main(["live", "--serial", str(link), "--site", SITE, "--gyro-z-fill", "0",
                       "--duration", f"{duration_s + 1.5:g}", "--record", str(out)])
    finally:
        board.stop()
    assert board.error is None
    text = capsys.readouterr().out
    assert rc == 0, text
    return meas, board, out, text


def _check_session(meas, board, out, text):
    rec = scan_mcap(out).metadata_dict()["import"]
    inj = board.injected
    # counters equal to what the board did (exact: each fault is far from the 0.9-period tolerance)
    assert int(rec["lines_ok"]) == inj["lines_sent_whole"]
    for key in ("lines_malformed", "lines_partial", "disconnects", "lines_dropped", "gaps", "lines_missed_disconnected"):
        assert int(rec[key]) == inj[key], (key, rec[key], inj[key])
    assert int(rec["reconnects"]) == inj["disconnects"]
    assert float(rec["period_measured_s"]) == pytest.approx(0.05, abs=1e-3)     # anchored 50 ms schedule
    assert 1.0 < float(rec["jitter_ms"]) < 15.0        # injected +-5 ms uniform: 4.1 ms RMS on an interval
    assert "held by the magnetometer alone" in text and "device lost" in text and "reopened after" in text
    # the recording: an input log fusion run reads, and the live estimate
    got = read_log(out)
    assert len(got.gyro_t_ns) == inj["lines_sent_whole"] and got.site is not None
    assert np.all(np.diff(got.gyro_t_ns) > 0)
    est = read_fused(out)
    # the per-sample estimate: a /fusion/imu row at every line after each alignment (20 a keyframe of 1 s;
    # the two 5 s alignment windows have none), the keyframes' rows among them
    n_kf = len(est.diagnostics["epoch_t_ns"])
    assert np.isin(est.diagnostics["epoch_t_ns"], est.t_ns).all()
    assert 19 * (n_kf - 2) <= len(est.t_ns) <= inj["lines_sent_whole"], (len(est.t_ns), n_kf)
    assert "sample latency" in text and "solution latency" in text
    R_true = Rotation.from_quat(meas.truth.q_ref_body_wxyz[-1][[1, 2, 3, 0]]).as_matrix()
    R_est = Rotation.from_quat(est.q_ref_body_wxyz[-1][[1, 2, 3, 0]]).as_matrix()
    b_ref = np.asarray(meas.truth.b_ref_T[-1]) if meas.truth.b_ref_T is not None else None
    from fusion import field
    b_ref = field.reference_field_T(got, "ned", got.mag_t_ns[-1:])[0] if b_ref is None else b_ref
    u_true, u_est = R_true.T @ b_ref, R_est.T @ b_ref
    ang_deg = math.degrees(math.acos(np.clip(u_true @ u_est / np.linalg.norm(u_true) ** 2, -1, 1)))
    # the field direction in the body (the two observable axes): 200 nT noise on ~40 uT is 0.3 deg a
    # sample, averaged over seconds at 20 Hz; the 30 deg/h bias adds < 0.1 deg over a 10 s segment
    assert ang_deg < 1.0, ang_deg
    # gyro bias along its best-determined direction (the z rate being the fill, 0, the z bias seen is 0);
    # at rest without gravity one attitude axis is unobservable and the bias learns slowly: the check is
    # that it was learnt (sigma well below the 360 deg/h prior of the mpu6050 profile) and is consistent
    b_eff = meas.truth.gyro_bias_body_rad_s[-1].copy()
    b_eff[2] = 0.0
    P = est.cov_bias_rad2_s2[-1]
    lam, vec = np.linalg.eigh(0.5 * (P + P.T))
    e = vec[:, 0]
    sig = math.sqrt(lam[0]) * DEG_H_PER_RAD_S
    err = e @ (est.gyro_bias_body_rad_s[-1] - b_eff) * DEG_H_PER_RAD_S
    assert sig < 0.25 * 360.0, sig
    assert abs(err) < 3.0 * sig + 1.0, (err, sig)      # 3 sigma (+1 deg/h: the printed 0.0001 deg/s digits)


def test_serial_session_through_a_pty_with_faults(tmp_path, capsys):
    kw = dict(drop_at=(60, 150, 480), garbage_at=100, garbage_lines=5, torn_at=200, disconnect_at=300,
              disconnect_s=2.0, jitter_s=0.005, seed=3)
    meas, board, out, text = _run_session(tmp_path, capsys, 28.0, kw)
    _check_session(meas, board, out, text)
    assert re.search(r"input: \d+ lines ok, \d+ malformed", text), "the dashboard shows the line counters"
    # fusion run reads the recording (the input topics) and estimates it again
    rerun = tmp_path / "rerun.mcap"
    assert cli_main(["run", str(out), "-o", str(rerun), "--estimator", "fixed-lag"]) == 0
    assert len(read_fused(rerun).t_ns) > 15
    # the one Foxglove layout opens the session's recording and its re-run (no truth on a bench)
    for path in (out, rerun):
        check_file(path, layout("ned"), "ned", truth=False)


@pytest.mark.slow
def test_ten_minute_serial_session_latency(tmp_path, capsys):
    kw = dict(drop_at=(600, 3000, 9000), garbage_at=1000, garbage_lines=20, torn_at=2000, disconnect_at=6000,
              disconnect_s=2.0, jitter_s=0.005, seed=5)
    meas, board, out, text = _run_session(tmp_path, capsys, 600.0, kw, seed=9)
    _check_session(meas, board, out, text)
    p99 = {}
    for name in ("sample", "solution", "update"):
        m = re.search(name + r" latency\s+p50 ([\d.]+) ms, p95 ([\d.]+) ms, p99 ([\d.]+) ms", text)
        p99[name] = float(m.group(3))
        print(f"10-minute serial session: {name} latency p50 {m.group(1)} ms, p99 {m.group(3)} ms")
    # the targets of issues #18 (an estimate p99 <= 2 ms after its data, the solver inside) and #17 (the
    # per-sample estimate p99 <= 0.2 ms after its line), wall clock: a loaded machine misses them
    assert p99["solution"] <= 2.0 and p99["sample"] <= 0.2, p99


# ----------------------------------------------------------------------------- bad input

def test_serial_needs_a_site_a_device_and_a_z_rate(tmp_path, capsys):
    link = tmp_path / "ttyNONE"
    assert cli_main(["live", "--serial", str(link), "--gyro-z-fill", "0"]) == 2
    assert "expected --site LAT,LON,ALT_M" in capsys.readouterr().err
    assert cli_main(["live", "--serial", str(link), "--site", SITE]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --serial") and "expected a serial device" in err
    meas = _static_board_log(3.0)
    board = FakeBoard(thesis_lines(meas), tmp_path / "ttyZ").start()
    try:
        rc = cli_main(["live", "--serial", str(tmp_path / "ttyZ"), "--site", SITE, "--duration", "3"])
    finally:
        board.stop()
    err = capsys.readouterr().err
    assert rc == 2 and re.search(r"error: --serial .*ttyZ: line \d+: .*'Z: f'.*--gyro-z-fill", err), err
    assert cli_main(["live", "--serial", str(link), "--site", SITE, "--speed", "10"]) == 2
    assert "real time" in capsys.readouterr().err
