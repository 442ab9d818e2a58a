"""Where the memory of ``fusion run`` goes, phase by phase (issue #17): resident memory after each phase and
the peak inside it, for one estimator on one log, in this process.

    .venv/bin/python benchmarks/mem_phases.py LOG [--estimator isam2] [--tracemalloc] [-- extra fusion run args]

The phases are ``fusion run``'s own (``fusion.timing.phase``: read, setup, field, build, solve, estimate,
mekf check, metrics, dense output, write, ...). The resident memory (``VmRSS``) is
sampled every 5 ms by a thread and at every phase boundary, so a phase's peak is the highest
resident memory while it ran, GTSAM's C++ side included. ``--tracemalloc`` also reports the Python
allocations (numpy arrays included, GTSAM's C++ heap not) held after each phase and their peak inside it;
it slows the run down about 2x and its own bookkeeping adds to the RSS.

Linux only (/proc). The table goes to stdout; ``fusion run``'s own output to stderr.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import sys
import threading
import tracemalloc

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

MIB = 1024.0 * 1024.0


def vm_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field}")


class PhaseMemory:
    """Per-phase resident memory (MiB): ``rows`` of dicts (phase, depth, RSS before, peak inside, RSS after,
    Python held after, Python peak inside). The peak is sampled by a thread every ``SAMPLE_S`` (VmRSS), so the
    process's own peak (``getrusage``, VmHWM) is left untouched; a spike shorter than a sample can be missed,
    which the process peak printed under the table shows."""

    SAMPLE_S = 0.005

    def __init__(self, python: bool):
        self.python = python
        self.open: list[dict] = []
        self.rows: list[dict] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        while not self._stop.wait(self.SAMPLE_S):
            rss = vm_kib("VmRSS") / 1024.0
            for ph in list(self.open):
                ph["peak"] = max(ph["peak"], rss)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join()

    def _boundary(self) -> None:
        rss = vm_kib("VmRSS") / 1024.0
        for ph in self.open:
            ph["peak"] = max(ph["peak"], rss)
        if self.python:
            _, py_peak = tracemalloc.get_traced_memory()
            for ph in self.open:
                ph["py_peak"] = max(ph["py_peak"], py_peak / MIB)
            tracemalloc.reset_peak()

    @contextlib.contextmanager
    def phase(self, name: str):
        self._boundary()
        ph = {"name": name, "depth": len(self.open), "before": vm_kib("VmRSS") / 1024.0, "peak": 0.0,
              "py_peak": 0.0}
        ph["peak"] = ph["before"]
        self.open.append(ph)
        try:
            yield
        finally:
            self._boundary()
            self.open.pop()
            ph["after"] = vm_kib("VmRSS") / 1024.0
            ph["py_after"] = tracemalloc.get_traced_memory()[0] / MIB if self.python else None
            self.rows.append(ph)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--estimator", default="isam2")
    ap.add_argument("--tracemalloc", action="store_true", help="also the Python allocations per phase")
    ap.add_argument("rest", nargs="*", help="more `fusion run` arguments (after --)")
    args = ap.parse_args(argv)
    from fusion import timing
    mem = PhaseMemory(args.tracemalloc)
    timing.phase = mem.phase          # every `with timing.phase(...)` of the run goes through the tracker
    if args.tracemalloc:
        tracemalloc.start()
    out = os.path.join("/tmp", f"mem_phases_{os.getpid()}.fused.mcap")
    from fusion.cli import main as fusion_main
    start = vm_kib("VmRSS") / 1024.0
    saved = sys.stdout
    sys.stdout = sys.stderr
    try:
        rc = fusion_main(["run", args.log, "--estimator", args.estimator, "-o", out, *args.rest])
    finally:
        sys.stdout = saved
        mem.stop()
        if os.path.exists(out):
            os.remove(out)
    print(f"mem_phases: fusion run {args.log} --estimator {args.estimator} (exit {rc}); RSS at start "
          f"{start:.0f} MiB (interpreter + imports before the run)\n")
    head = "| phase | RSS before MiB | peak inside MiB | RSS after MiB | held by the phase MiB |"
    sep = "|---|---:|---:|---:|---:|"
    if args.tracemalloc:
        head += " Python held after MiB | Python peak inside MiB |"
        sep += "---:|---:|"
    print(head)
    print(sep)
    for r in mem.rows:
        line = (f"| {'  ' * r['depth']}{r['name']} | {r['before']:.0f} | {r['peak']:.0f} | {r['after']:.0f} | "
                f"{r['after'] - r['before']:+.0f} |")
        if args.tracemalloc:
            line += f" {r['py_after']:.0f} | {r['py_peak']:.0f} |"
        print(line)
    print(f"\nprocess peak (VmHWM) {vm_kib('VmHWM') / 1024.0:.0f} MiB")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
