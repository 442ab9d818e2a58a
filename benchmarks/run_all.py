"""Run every benchmark (each in its own process) and collect their output into ``benchmarks/RESULTS.md``.

    .venv/bin/python benchmarks/run_all.py            # full: one simulated hour, medians of 3 (make bench)
    .venv/bin/python benchmarks/run_all.py --quick    # smoke test: short logs, one repeat (< 3 min),
                                                      # written to benchmarks/RESULTS-quick.md

The header names the date, the machine (cores, CPU model), the load average, the git revision and the
package versions. Markdown output (bench_estimators, bench_peers) goes in as it is, its headings moved
one level down; plain-text output (bench_mekf, bench_live_memory) goes in a code block. Benchmarks are
not tests: ``make test`` does not run them. The exit status is non-zero when any benchmark failed (its
section then shows the exit code and the end of its stderr; the others are still written).
"""
from __future__ import annotations

import argparse
import glob
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from common import (CORE_DISTS, PEER_DISTS, REPO_ROOT, git_revision, load_average, machine,  # noqa: E402
                    utc_now, versions_line)

# script -> (arguments for the full run, for --quick (None: not run in quick mode), output is markdown)
BENCHMARKS: dict[str, tuple[list[str], list[str] | None, bool]] = {
    # bench_peers.py's scaling section (with its plot) is the latency-by-keyframes measurement
    "bench_estimators.py": (["--no-scaling"], ["--duration", "180", "--repeat", "1", "--naive-minutes", "0.5",
                                               "--no-scaling"], True),
    "bench_mekf.py": ([], ["--duration", "300", "--repeats", "1"], False),
    "bench_peers.py": ([], ["--quick"], True),
    "bench_live_memory.py": ([], None, False),        # six simulated hours: full run only
    "bench_day_log.py": ([], ["--hours", "0.1,0.3", "--in-memory-max-hours", "0.3", "--work", ""], True),
    "bench_phones.py": ([], ["--quick"], True),       # the Inria phone trials (../shared/data/smartphones)
    # issue #17: each command end to end in its own process beside imufusion / VQF (one hour; --quick 10 min)
    "bench_end_to_end.py": ([], ["--quick"], True),
    # issues #17 / #18: fusion live's update latency, 20 Hz serial board and --speed max, beside bare GTSAM
    "bench_live_latency.py": ([], ["--serial-s", "120", "--orbit-s", "300"], False),
    # issue #16: logs that name no sensor against the true profile, each new gyro profile in orbit and handheld
    "bench_unknown_sensor.py": ([], ["--quick"], True),
}
FULL_TIMEOUT_S = 3 * 3600.0
QUICK_TIMEOUT_S = 170.0


def discover() -> list[str]:
    """The known benchmarks first (in order), then any other ``bench_*.py`` here (full run, no arguments)."""
    present = {os.path.basename(p) for p in glob.glob(os.path.join(HERE, "bench_*.py"))}
    return [s for s in BENCHMARKS if s in present] + sorted(present - set(BENCHMARKS))


def demote_headings(text: str) -> str:
    out, fenced = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        out.append("#" + line if (line.startswith("#") and not fenced) else line)
    return "\n".join(out)


def run_one(script: str, args: list[str], timeout_s: float) -> tuple[int | None, float, str, str]:
    cmd = [sys.executable, os.path.join(HERE, script), *args]
    t = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=REPO_ROOT, capture_output=True, text=True, timeout=timeout_s)
        return p.returncode, time.perf_counter() - t, p.stdout, p.stderr
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        err = exc.stderr.decode() if isinstance(exc.stderr, bytes) else (exc.stderr or "")
        return None, time.perf_counter() - t, out, err + f"\n(timed out after {timeout_s:.0f} s)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short logs, one repeat: a smoke test (< 3 min)")
    ap.add_argument("--out", help="output file (default benchmarks/RESULTS.md; --quick: RESULTS-quick.md)")
    ap.add_argument("--only", default="", help="comma list of scripts to run (e.g. bench_peers.py)")
    args = ap.parse_args(argv)
    out_path = args.out or os.path.join(HERE, "RESULTS-quick.md" if args.quick else "RESULTS.md")
    only = {s.strip() for s in args.only.split(",") if s.strip()}

    load_start = load_average()
    t_all = time.perf_counter()
    sections, failed = [], []
    for script in discover():
        if only and script not in only:
            continue
        full_args, quick_args, is_md = BENCHMARKS.get(script, ([], None, False))
        if args.quick and quick_args is None:
            sections.append(f"## {script}\n\nNot run in quick mode (full run only).\n")
            continue
        run_args = quick_args if args.quick else full_args
        print(f"run_all: {script} {' '.join(run_args)} ...", flush=True)
        rc, wall, out, err = run_one(script, run_args, QUICK_TIMEOUT_S if args.quick else FULL_TIMEOUT_S)
        status = "ok" if rc == 0 else ("TIMED OUT" if rc is None else f"FAILED (exit {rc})")
        print(f"run_all: {script}: {status} in {wall:.0f} s", flush=True)
        cmd = " ".join(["python", f"benchmarks/{script}", *run_args])
        head = f"## {script}\n\n`{cmd}`: {status}, {wall:.0f} s wall.\n"
        body = demote_headings(out.strip()) if is_md else f"```text\n{out.strip()}\n```"
        if rc != 0:
            failed.append(script)
            tail = "\n".join(err.strip().splitlines()[-15:])
            body += f"\n\nEnd of stderr:\n\n```text\n{tail}\n```"
        sections.append(head + "\n" + body + "\n")

    header = [
        "# Benchmark results",
        "",
        f"Generated {utc_now()} by `benchmarks/run_all.py{' --quick' if args.quick else ''}` "
        f"({'QUICK smoke run: short logs, one repeat; not the numbers to quote' if args.quick else 'full run'}); "
        f"regenerate with `make bench`.",
        "",
        f"- Machine: {machine()}",
        f"- Load average: at start {load_start}; at the end {load_average()} "
        f"(the machine is shared: compare the ratios measured within one run, not seconds across runs)",
        f"- Git revision: {git_revision()}",
        f"- Versions: {versions_line(CORE_DISTS)}, {versions_line(PEER_DISTS)}, "
        f"{versions_line(('h5py', 'psutil', 'matplotlib'))}",
        f"- Total wall time: {time.perf_counter() - t_all:.0f} s"
        + (f"; FAILED: {', '.join(failed)}" if failed else ""),
        "",
    ]
    with open(out_path, "w") as fh:
        fh.write("\n".join(header) + "\n" + "\n".join(sections))
    print(f"run_all: wrote {os.path.relpath(out_path, REPO_ROOT)} in {time.perf_counter() - t_all:.0f} s", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
