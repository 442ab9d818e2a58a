"""The one atomic writer (``fusion.atomic``): every output of the tree goes through it, and what it
promises (old file or new one, never half; nothing left behind on failure; permissions kept; one-line
errors of the caller's kind) holds for text and MCAP outputs alike."""
from __future__ import annotations

import ast
import os
from pathlib import Path

import numpy as np
import pytest

from fusion.atomic import atomic_output, atomic_write_text
from fusion.errors import ConfigError, LogError
from logs import write_log
from tests.test_logs import make_measurements

REPO = Path(__file__).resolve().parents[1]


def _renames(path: Path) -> list[int]:
    """Lines of ``path`` that call os.replace / os.rename (the step that makes a write atomic)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) \
                and node.func.attr in ("replace", "rename") and isinstance(node.func.value, ast.Name) \
                and node.func.value.id == "os":
            out.append(node.lineno)
    return out


def test_only_fusion_atomic_renames_a_file_into_place():
    found = {str(p.relative_to(REPO)): lines for pkg in ("fusion", "logs", "factors", "benchmarks")
             for p in sorted((REPO / pkg).rglob("*.py")) if (lines := _renames(p))}
    assert list(found) == ["fusion/atomic.py"], f"os.replace / os.rename outside the one atomic writer: {found}"


def test_text_write_replaces_keeps_the_mode_and_leaves_nothing_behind(tmp_path):
    target = tmp_path / "summary.json"
    target.write_text("old\n")
    os.chmod(target, 0o600)                     # a user's private file stays private when rewritten
    atomic_write_text(target, "new \u00b5T\n")
    assert target.read_text(encoding="utf-8") == "new \u00b5T\n"
    assert target.stat().st_mode & 0o777 == 0o600
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]
    fresh = tmp_path / "fresh.txt"
    atomic_write_text(fresh, "x")
    assert fresh.stat().st_mode & 0o777 == 0o644


def test_failure_midway_keeps_the_old_file(tmp_path):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError, match="disk full"):
        with atomic_output(target) as fh:
            fh.write(b"half of the new")
            raise RuntimeError("disk full")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_errors_name_the_file_and_are_of_the_callers_kind(tmp_path):
    with pytest.raises(ConfigError, match=r"^noise file .*n\.yaml: expected an existing output folder, got none at "):
        atomic_write_text(tmp_path / "no" / "n.yaml", "x", "noise file")
    with pytest.raises(ConfigError, match=r"expected a file path, got a directory"):
        atomic_write_text(tmp_path, "x")
    # the MCAP writer goes through the same writer and raises a LogError
    meas = make_measurements(np.random.default_rng(3), n_gyro=100, n_mag=10, full=False)
    with pytest.raises(LogError, match=r"^MCAP output .*x\.mcap: expected an existing output folder"):
        write_log(tmp_path / "no" / "x.mcap", meas)
    (tmp_path / "d.mcap").mkdir()
    with pytest.raises(LogError, match=r"expected a file path, got a directory"):
        write_log(tmp_path / "d.mcap", meas)
