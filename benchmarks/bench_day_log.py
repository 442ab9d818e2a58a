"""A day of 100 Hz gyro in bounded memory (issues #10, #17): peak RSS of
``fusion run --estimator fixed-lag --stream`` on simulated orbit logs of growing length, beside the
in-memory ``fusion run --estimator fixed-lag`` on the shorter ones, and the in-memory ``fusion run``
of isam2 and batch (the whole log in memory) with their peak RSS and growth per hour of log (same run, same
machine).

    .venv/bin/python benchmarks/bench_day_log.py                    # 1, 6 and 24 h (make bench); isam2 and
                                                                    # batch on 1 and 6 h
    .venv/bin/python benchmarks/bench_day_log.py --hours 24 --graph-max-hours 24 --estimators isam2,batch
                                                                    # the day through isam2 and batch (~10+ min each)
    .venv/bin/python benchmarks/bench_day_log.py --hours 0.5,2      # quick

Each run is its own process (``resource.getrusage(RUSAGE_CHILDREN).ru_maxrss`` of a wrapper that starts
only that run), so the numbers are the run's own peak resident memory. The logs are simulated once into
``--work`` (default ``benchmarks/.cache/day_log``, kept: the 24 h log is ~500 MB and takes ~2 min to make). Bounded memory shows as a streamed peak
that does not grow with the hours (ratio to the shortest log ~1); the in-memory run grows with them.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from common import REPO_ROOT, machine, md_table  # noqa: E402

WRAPPER = ("import resource, subprocess, sys; r = subprocess.run(sys.argv[1:]); "
           "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(r.returncode)")


def fusion_cmd(*args) -> list[str]:
    return [sys.executable, "-m", "fusion", *args]


def peak_run(cmd: list[str]) -> tuple[float, float]:
    """(peak RSS MiB, wall s) of ``cmd`` in its own process."""
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", WRAPPER, *cmd], cwd=REPO_ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t
    if p.returncode != 0:
        raise SystemExit(f"bench_day_log: {' '.join(cmd)} failed:\n{p.stderr[-2000:]}")
    return int(p.stdout.strip().splitlines()[-1]) / 1024.0, wall


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hours", default="1,6,24", help="comma list of log lengths, hours (default 1,6,24)")
    ap.add_argument("--in-memory-max-hours", type=float, default=6.0,
                    help="also run the in-memory fixed-lag on logs up to this length (default 6)")
    ap.add_argument("--work", default=os.path.join(HERE, ".cache", "day_log"),
                    help="folder for the simulated logs, kept for the next run (default benchmarks/.cache/day_log; "
                         "'' for a temporary folder removed afterwards)")
    ap.add_argument("--graph-max-hours", type=float, default=6.0,
                    help="run isam2 and batch (in memory) on logs up to this length (default 6: the 24 h log only "
                         "when asked, it takes ~10+ min per estimator)")
    ap.add_argument("--estimators", default="fixed-lag,isam2,batch",
                    help="comma list from fixed-lag (streamed and in memory), isam2, batch (default all three)")
    args = ap.parse_args(argv)
    hours = [float(h) for h in args.hours.split(",") if h.strip()]
    names = [e.strip() for e in args.estimators.split(",") if e.strip()]
    bad = [e for e in names if e not in ("fixed-lag", "isam2", "batch")]
    if bad or not names:
        raise SystemExit(f"error: --estimators: expected a comma list of fixed-lag, isam2, batch, got "
                         f"{args.estimators!r}")
    if not hours or min(hours) <= 0:
        raise SystemExit(f"error: --hours: expected a comma list of log lengths > 0 in hours, got {args.hours!r}")
    graph_rows = []
    work = args.work or tempfile.mkdtemp(prefix="bench_day_log_")
    os.makedirs(work, exist_ok=True)
    rows = []
    try:
        for h in hours:
            log = os.path.join(work, f"orbit_{h:g}h.mcap")
            if not os.path.exists(log):
                print(f"bench_day_log: simulating {h:g} h ...", file=sys.stderr, flush=True)
                sim_rss, sim_s = peak_run(fusion_cmd("simulate", "--scenario", "orbit", "--duration", str(h * 3600),
                                                     "--seed", "7", "-o", log))
            out = os.path.join(work, f"orbit_{h:g}h.fused.mcap")
            js = os.path.join(work, f"orbit_{h:g}h.json")
            for name in [e for e in names if e != "fixed-lag"] if h <= args.graph_max_hours else []:
                print(f"bench_day_log: fusion run --estimator {name} on {h:g} h ...", file=sys.stderr, flush=True)
                gjs = os.path.join(work, f"orbit_{h:g}h.{name}.json")
                rss_g, wall_g = peak_run(fusion_cmd("run", log, "--estimator", name, "-o", out + f".{name}.mcap",
                                                    "--json", gjs))
                gs = json.load(open(gjs))
                graph_rows.append(dict(hours=h, estimator=name, rss=rss_g, wall=wall_g, epochs=gs.get("epochs"),
                                       rms=(gs.get("accuracy") or {}).get("attitude_rms_deg")))
                for p in (out + f".{name}.mcap", gjs):
                    if os.path.exists(p):
                        os.remove(p)
            if "fixed-lag" not in names:
                continue
            print(f"bench_day_log: fusion run --stream on {h:g} h ...", file=sys.stderr, flush=True)
            rss_s, wall_s = peak_run(fusion_cmd("run", log, "--estimator", "fixed-lag", "--stream", "-o", out,
                                                "--json", js))
            s = json.load(open(js))
            rss_m = wall_m = None
            if h <= args.in_memory_max_hours:
                print(f"bench_day_log: in-memory fusion run on {h:g} h ...", file=sys.stderr, flush=True)
                rss_m, wall_m = peak_run(fusion_cmd("run", log, "--estimator", "fixed-lag", "-o", out + ".mem.mcap"))
            rows.append(dict(hours=h, mb=os.path.getsize(log) / 1e6, messages=s["messages"], updates=s["updates"],
                             rss_s=rss_s, wall_s=wall_s, rss_m=rss_m, wall_m=wall_m,
                             p50=s["latency"]["p50_ms"], p99=s["latency"]["p99_ms"],
                             ))
            for p in (out, out + ".mem.mcap"):
                if os.path.exists(p):
                    os.remove(p)
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    print(f"Machine: {machine()}\n")
    if graph_rows:
        print_graph_table(graph_rows)
    if not rows:
        return 0
    base = rows[0]["rss_s"]
    print("# A day-long log in fixed-lag mode: peak memory\n")
    print(md_table(["log h", "file MB", "gyro+mag msgs", "updates", "streamed peak RSS MiB", "x shortest",
                    "streamed wall s", "x real time", "in-memory peak RSS MiB", "in-memory wall s",
                    "update p50 / p99 ms"],
                   [[f"{r['hours']:g}", f"{r['mb']:.0f}", r["messages"], r["updates"], f"{r['rss_s']:.0f}",
                     f"{r['rss_s'] / base:.2f}", f"{r['wall_s']:.0f}", f"{r['hours'] * 3600 / r['wall_s']:.0f}",
                     "-" if r["rss_m"] is None else f"{r['rss_m']:.0f}",
                     "-" if r["wall_m"] is None else f"{r['wall_m']:.0f}", f"{r['p50']:.2f} / {r['p99']:.2f}"]
                    for r in rows]))
    print("\n`fusion run --estimator fixed-lag --stream` (simulated orbit, 100 Hz gyro, 10 Hz magnetometer, "
          "keyframes every 1 s, lag 10 s); each run in its own process, peak RSS from getrusage. In-memory: "
          "the same estimator after `read_log` (not run beyond "
          f"{args.in_memory_max_hours:g} h).")
    return 0


def print_graph_table(graph_rows: list[dict]) -> None:
    """isam2 and batch in memory: peak RSS, growth per hour of log against the estimator's shortest log."""
    print("# A day-long log in memory: isam2 and batch, peak memory\n")
    table = []
    for r in graph_rows:
        first = next(g for g in graph_rows if g["estimator"] == r["estimator"])
        growth = ("-" if r is first else
                  f"{(r['rss'] - first['rss']) / (r['hours'] - first['hours']):.0f}")
        table.append([f"{r['hours']:g}", r["estimator"], r["epochs"] if r["epochs"] is not None else "-",
                      f"{r['rss']:.0f}", growth, f"{r['wall']:.0f}", f"{r['hours'] * 3600 / r['wall']:.0f}",
                      "-" if r["rms"] is None else f"{r['rms']:.3f}"])
    print(md_table(["log h", "estimator", "keyframes", "peak RSS MiB", "MiB per hour of log (vs its shortest)",
                    "wall s", "x real time", "attitude RMS deg"], table))
    print("\n`fusion run --estimator isam2` (with its MEKF check) and `--estimator batch`, defaults, the whole log "
          "in memory, the fused MCAP written; each run in its own process, peak RSS from getrusage (the whole "
          "command: reading, estimating, the dense output and writing). Growth = (peak - peak on the shortest "
          "log) / (hours - shortest hours).\n")


if __name__ == "__main__":
    raise SystemExit(main())
