"""Helpers shared by the benchmark scripts (not a test module, not part of the package).

- ``machine()`` / ``versions_line()``: what every table names (cores, CPU model, package versions);
- ``slice_meas()``: the first seconds of a log;
- ``latency_by_size()``: per-update latency percentiles binned by the number of updates so far;
- ``median_time()``: median wall time of repeated calls;
- ``md_table()``: a markdown table from rows;
- ``peak_rss_kib()``: this process's peak resident set (VmHWM; see there why not ru_maxrss).

Every import here is light (stdlib + numpy): the peer benchmark's child processes import this module
and must not pull in gtsam when they measure a peer's memory.
"""
from __future__ import annotations

import datetime as _dt
import importlib.metadata
import os
import platform
import resource
import statistics
import subprocess
import time
from typing import Callable, Iterable, Sequence

import numpy as np

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# distribution names as pip knows them -> the name printed in the tables
CORE_DISTS = ("gtsam", "numpy", "scipy", "numba")
PEER_DISTS = ("imufusion", "vqf", "AHRS")


def cpu_model() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return cpu


def dist_version(name: str) -> str:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return "not installed"


def versions_line(dists: Iterable[str] = CORE_DISTS) -> str:
    return ", ".join(f"{d.lower()} {dist_version(d)}" for d in dists)


def machine() -> str:
    """'2 cores, <CPU model>; Python 3.11.x, gtsam 4.3.0, numpy 2.x' (the form bench_estimators prints)."""
    return (f"{os.cpu_count()} cores, {cpu_model()}; Python {platform.python_version()}, "
            f"gtsam {dist_version('gtsam')}, numpy {dist_version('numpy')}")


def load_average() -> str:
    try:
        one, five, fifteen = os.getloadavg()
        return f"{one:.2f} / {five:.2f} / {fifteen:.2f} (1 / 5 / 15 min) on {os.cpu_count()} cores"
    except OSError:
        return "unknown"


def git_revision() -> str:
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO_ROOT, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO_ROOT,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return f"{rev}{' (with uncommitted changes)' if dirty else ''}" if rev else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def slice_meas(meas, seconds: float):
    """The first ``seconds`` of a Measurements (``Measurements.first``: gyro, magnetometer and accelerometer
    rows; truth is kept whole: the metrics score only the estimate's span)."""
    return meas.first(seconds)


def latency_by_size(lat_s: Sequence[float], bin_size: int) -> list[tuple[int, float, float]]:
    """(updates so far at the bin's end, p50 ms, p99 ms) per bin of ``bin_size`` updates."""
    lat = np.asarray(lat_s) * 1e3
    rows = []
    for i in range(0, len(lat), bin_size):
        seg = lat[i:i + bin_size]
        if len(seg) >= bin_size // 2:
            rows.append((i + len(seg), float(np.percentile(seg, 50)), float(np.percentile(seg, 99))))
    return rows


def median_time(fn: Callable[[], object], repeat: int) -> tuple[float, list[float], object]:
    """Median wall time of ``repeat`` calls, every time, and the last call's result."""
    times, out = [], None
    for _ in range(max(1, repeat)):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), times, out


def peak_rss_kib() -> int:
    """Peak resident set of THIS process image in KiB: ``VmHWM`` from /proc/self/status.

    Not ``getrusage(RUSAGE_SELF).ru_maxrss``: Linux carries the high-water mark across fork + exec, so a
    child started by a 200 MiB parent reports at least 200 MiB (measured here). Nor ``RUSAGE_CHILDREN``
    in the parent: it reports the largest child waited for so far, not each one. Falls back to
    ru_maxrss where /proc is absent."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        pass
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def current_rss_kib() -> int:
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * (os.sysconf("SC_PAGE_SIZE") // 1024)
    except (OSError, ValueError):
        return -1


def md_table(header: Sequence[str], rows: Iterable[Sequence[object]], align: str | None = None) -> str:
    """A markdown table; ``align`` is one character per column: 'l' or 'r' (default: first l, rest r)."""
    header = list(header)
    align = align or ("l" + "r" * (len(header) - 1))
    sep = ["---" if a == "l" else "---:" for a in align]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(sep) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(str(c) for c in r) + " |")
    return "\n".join(lines)


def fmt(x, spec: str = ".2f", missing: str = "-") -> str:
    """Format a number, or ``missing`` for None / NaN."""
    if x is None:
        return missing
    try:
        if isinstance(x, float) and not np.isfinite(x):
            return missing
    except TypeError:
        return missing
    return format(x, spec)
