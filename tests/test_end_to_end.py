"""What the user waits for (issue #17): lazy imports for --help / info, and FUSION_PROFILE's phases."""
from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from fusion import timing
from fusion.cli import main

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("gtsam", "numba", "scipy", "dask", "matplotlib", "pandas", "ppigrf", "distributed")


def _modules_after(code: str) -> set[str]:
    """Top-level packages a fresh interpreter holds after ``code`` (the test process has them all)."""
    probe = code + "\nimport sys\nprint(' '.join(sorted({m.split('.')[0] for m in sys.modules})))"
    p = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    return set(p.stdout.split())


@pytest.fixture(scope="module")
def short_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("e2e") / "orbit.mcap"
    assert main(["simulate", "--scenario", "orbit", "--duration", "120", "--seed", "5", "-o", str(path)]) == 0
    return path


def test_help_imports_nothing_heavy():
    mods = _modules_after("from fusion.cli import build_parser\nbuild_parser().format_help()")
    assert "fusion" in mods                  # the probe did import the CLI
    assert not mods & set(HEAVY), f"--help imported {sorted(mods & set(HEAVY))}"


def test_info_imports_nothing_heavy(short_log):
    code = ("import contextlib, io\nfrom fusion.cli import main\n"
            f"with contextlib.redirect_stdout(io.StringIO()) as out:\n    rc = main(['info', {str(short_log)!r}])\n"
            "assert rc == 0 and '/imu' in out.getvalue(), out.getvalue()")
    mods = _modules_after(code)
    assert "logs" in mods
    assert not mods & set(HEAVY), f"fusion info imported {sorted(mods & set(HEAVY))}"


def test_phases_are_exclusive_and_add_up():
    timing.enable()
    try:
        timing.reset()
        t0 = time.perf_counter()
        with timing.phase("outer"):
            time.sleep(0.02)
            with timing.phase("inner"):
                time.sleep(0.05)
            timing.add("measured", 0.01)       # a time the caller measured (batch's solve thread)
        wall = time.perf_counter() - t0
        worker = threading.Thread(target=lambda: timing.add("thread", 5.0))
        worker.start()
        worker.join()
        got = timing.totals()
    finally:
        timing.enable(False)
        timing.reset()
    assert "thread" not in got                 # other threads' times are not counted
    assert got["inner"] >= 0.05 and got["outer"] >= 0.02 - 0.01   # sleeps last at least as asked;
    # outer excludes inner and the added 0.01 s (so 0.02 s of sleep less the 0.01 s charged elsewhere)
    assert got["measured"] == 0.01
    # exclusive times add up to the outer block's wall time (float rounding only)
    assert abs(sum(got.values()) - wall) < 1e-3


def test_run_profile_names_the_phases_and_adds_up(short_log, tmp_path, capsys):
    from fusion import field
    field.clear_caches()        # an earlier test's run of the same log left its field cached: evaluate it here
    timing.enable()
    try:
        timing.reset()
        t0 = time.perf_counter()
        rc = main(["run", str(short_log), "--estimator", "batch", "-o", str(tmp_path / "out.mcap")])
        wall = time.perf_counter() - t0
    finally:
        timing.enable(False)
    _, err = capsys.readouterr()
    assert rc == 0
    phases = {}
    for line in err.splitlines():
        parts = line.split()
        if line.startswith("  ") and len(parts) >= 3 and parts[-1] in ("s", "%"):
            phases[" ".join(parts[:-4] if parts[-1] == "%" else parts[:-2])] = float(
                parts[-4] if parts[-1] == "%" else parts[-2])
    for name in ("import", "read", "setup", "field", "build", "solve", "marginals", "dense output", "write"):
        assert name in phases and phases[name] >= 0.0, (name, err)
    assert phases["field"] > 0.0 and phases["solve"] > 0.0
    # the total runs from reset() to the report; the command's own wall time bounds it
    assert phases["total"] <= wall + 1e-3
    # what the named phases leave out is printing the summary: well under a tenth of the run
    assert abs(phases["unaccounted"]) < 0.1 * phases["total"], err
