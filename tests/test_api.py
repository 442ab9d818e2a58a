"""The library face (fusion/api.py): a Python user gets exactly what `fusion run` gives."""
from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from fusion import RunOptions, estimate, live_updates, read_log, write_fused
from fusion.cli import main as cli_main
from fusion.simulate.scenarios import simulate
from logs.reader import read_fused
from logs.writer import write_log

ROOT = Path(__file__).resolve().parents[1]


def _strip(s: dict) -> dict:
    """The summary less what differs between two runs by nature (wall times, latencies, the output path)."""
    s = json.loads(json.dumps(s, default=float))
    s.pop("output", None)
    d = s.get("diagnostics", {})
    for k in ("wall_time_s", "latency", "filter_time_s"):
        d.pop(k, None)
    return s


def test_api_equals_the_cli(tmp_path, capsys):
    # same log, same estimator: the same summary (every number, every model row and its source) and the
    # same fused attitudes at every gyro sample, bit for bit
    log = tmp_path / "lab.mcap"
    write_log(str(log), simulate("lab-turn", duration_s=60.0, seed=2))
    js = tmp_path / "cli.json"
    assert cli_main(["run", str(log), "--estimator", "batch", "-o", str(tmp_path / "cli.fused.mcap"),
                     "--json", str(js)]) == 0
    capsys.readouterr()
    run = estimate(read_log(log), "batch", RunOptions())
    write_fused(tmp_path / "api.fused.mcap", run, copy_from=log)
    assert _strip(json.loads(js.read_text())) == _strip(run.summary)
    a, b = read_fused(tmp_path / "cli.fused.mcap"), read_fused(tmp_path / "api.fused.mcap")
    np.testing.assert_array_equal(a.t_ns, b.t_ns)
    np.testing.assert_array_equal(a.q_ref_body_wxyz, b.q_ref_body_wxyz)


def test_the_example_script_runs():
    # examples/api_example.py as a user runs it (a 10 min orbit that names no sensor)
    r = subprocess.run([sys.executable, str(ROOT / "examples" / "api_example.py")], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "attitudes (one per gyro sample)" in r.stdout and "gyro_noise_density" in r.stdout
    assert "estimated from this log" in r.stdout


def test_live_iterator_yields_what_fusion_live_records(tmp_path, capsys):
    # the same log through `fusion live --speed max --record` and through the API's iterator: the same
    # updates (keyframe times, attitudes, biases, covariances) bit for bit, since it is the same session
    # loop; the summary is set at the end and counts every update the iterator yielded
    log = tmp_path / "lab.mcap"
    write_log(str(log), simulate("lab-turn", duration_s=60.0, seed=2))
    rec = tmp_path / "live.mcap"
    assert cli_main(["live", str(log), "--speed", "max", "--lag", "5", "--record", str(rec)]) == 0
    capsys.readouterr()
    session = live_updates(log, "fixed-lag", lag_s=5.0)
    assert session.summary is None                     # nothing has run yet: the iterator drives the session
    ups = list(session)
    want = read_fused(rec)
    at = np.isin(want.t_ns, want.diagnostics["epoch_t_ns"])     # the keyframes among the per-sample rows
    want = dataclasses.replace(want, t_ns=want.t_ns[at], q_ref_body_wxyz=want.q_ref_body_wxyz[at],
                               gyro_bias_body_rad_s=want.gyro_bias_body_rad_s[at], cov_att_rad2=want.cov_att_rad2[at],
                               cov_bias_rad2_s2=want.cov_bias_rad2_s2[at], omega_body_rad_s=None)
    np.testing.assert_array_equal([u.t_ns for u in ups], want.t_ns)
    np.testing.assert_array_equal([u.q_ref_body_wxyz for u in ups], want.q_ref_body_wxyz)
    np.testing.assert_array_equal([u.gyro_bias_body_rad_s for u in ups], want.gyro_bias_body_rad_s)
    np.testing.assert_array_equal([u.cov_att_ref_rad2 for u in ups], want.cov_att_rad2)
    assert session.summary.updates == len(ups) and session.summary.stop_reason == "end of the log"
    assert session.setup.config.lag_s == 5.0


def test_live_iterator_left_early_stops_its_source():
    # a caller that breaks out of the loop: the source's prefetch thread ends with the iterator (no
    # thread left behind), and no summary claims a finished run
    before = {t.name for t in threading.enumerate()}
    session = live_updates(None, "fixed-lag", duration_s=600.0)           # the simulated orbit stream
    it = iter(session)
    first = [next(it) for _ in range(3)]
    assert [u.k for u in first] == [0, 1, 2]                    # keyframe 0 is the alignment prior
    it.close()
    assert "fusion-live-source" not in {t.name for t in threading.enumerate()} - before
    assert session.summary is None
