"""What a user waits for: each ``fusion`` command end to end in its own process, beside imufusion and VQF
processing the same log in the same run (issue #17).

Prints markdown (``benchmarks/run_all.py`` collects it into ``benchmarks/RESULTS.md``):

1. Wall time (process start to exit) and peak RSS of ``fusion --help``, ``fusion info``, ``fusion run``
   (isam2 with its MEKF check, batch, fixed-lag, fixed-lag ``--stream``, mekf), ``fusion live --speed max``
   and the peers, each as a ratio to imufusion's process. Every command runs in a fresh process started
   from a small wrapper (``python -c``) that writes the process's own ``VmHWM`` at exit: ``ru_maxrss``
   would carry the parent's high-water mark across fork + exec (see common.peak_rss_kib).
2. Where the time of ``fusion run`` goes: the phases ``FUSION_PROFILE=1`` prints (fusion/timing.py),
   exclusive seconds; "interpreter start and exit" is the wall time less the profile's total.

The log: ``fusion simulate --scenario orbit --duration D --seed 1`` (100 Hz gyro, 10 Hz magnetometer).
Before the timed runs one untimed ``fusion run`` (isam2, with the MEKF check and the dense output) on a
2-minute log fills numba's disk cache, as any second run on a machine would find it.

Each peer's process does what ours does up to the estimate: imports, reads the same MCAP through
``logs.reader.read_log``, builds the arrays the peer takes (gyro at 100 Hz, magnetometer held from its
last sample, a synthetic 1 g accelerometer from the nearest truth attitude: a timing input, as in
bench_peers.py) and saves the quaternions with ``numpy.save``; the peer calls and their frame traps are
bench_peers.py's (``run_imufusion``, ``run_vqf_batch``). Ours also write a fused MCAP (with the input
copied into it) and an attitude at every gyro sample.

    .venv/bin/python benchmarks/bench_end_to_end.py                 # one simulated hour
    .venv/bin/python benchmarks/bench_end_to_end.py --quick         # 10 minutes (smoke test)
"""
from __future__ import annotations

# stdlib only at module level: the peer child processes import this file, and the parent stays small
import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(HERE)

# the wrapper: run argv[2:] as `python -m fusion ...` (or this file's --peer), then write VmHWM to argv[1]
_WRAPPER = r"""
import atexit, sys
out = sys.argv[1]
def _hwm():
    try:
        with open('/proc/self/status') as fh:
            kib = next(int(l.split()[1]) for l in fh if l.startswith('VmHWM:'))
    except (OSError, StopIteration, ValueError):
        import resource
        kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with open(out, 'w') as fh:
        fh.write(str(kib))
atexit.register(_hwm)
args = sys.argv[2:]
import runpy
if args[0] == 'fusion':
    sys.argv = ['fusion'] + args[1:]
    runpy.run_module('fusion', run_name='__main__', alter_sys=True)
else:
    sys.argv = args
    runpy.run_path(args[0], run_name='__main__')
"""

PROFILE_LINE = re.compile(r"^  (\S.*?)\s+(-?[0-9.]+) s\b")
LATENCY_LINE = re.compile(r"update latency\s+p50 ([0-9.]+) ms, p95 [0-9.]+ ms, p99 ([0-9.]+) ms")


# ----------------------------------------------------------------------------- peer child

def _synthetic_accel(meas, g_m_s2: float = 9.80665):
    """A 1 g reaction to a fixed reference 'up' in the body, from the truth attitude nearest each gyro
    sample (numpy only: the peer's process imports no scipy). Timing input, never scored."""
    import numpy as np
    tr = meas.truth
    j = np.clip(np.searchsorted(tr.attitude_t_ns, meas.gyro_t_ns), 0, len(tr.attitude_t_ns) - 1)
    w, x, y, z = np.asarray(tr.q_ref_body_wxyz)[j].T
    # third row of R_ref_body (body -> reference): up_body = R_ref_body^T e_z
    up_body = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1)
    return g_m_s2 * up_body


def _peer_main(name: str, log: str, out: str) -> int:
    """One peer on the log, in this process: read (our reader), arrays, filter, save; phases on stderr."""
    t = [time.perf_counter()]
    phases = []

    def mark(label):
        t.append(time.perf_counter())
        phases.append((label, t[-1] - t[-2]))

    sys.path.insert(0, REPO)
    sys.path.insert(0, HERE)
    import numpy as np
    from peers import PEERS, ImuArrays
    from logs.reader import read_log
    mark("import")
    meas = read_log(log)
    mark("read")
    k = np.searchsorted(meas.mag_t_ns, meas.gyro_t_ns, side="right") - 1
    mag_uT = meas.b_body_T[np.clip(k, 0, len(meas.mag_t_ns) - 1)] * 1e6
    dt_s = float(np.median(np.diff(meas.gyro_t_ns))) * 1e-9
    x = ImuArrays(meas.omega_body_rad_s, _synthetic_accel(meas), mag_uT, dt_s, 60.0)
    mark("arrays")
    res = PEERS[name][1](x)
    mark("filter")
    np.save(out, res.q_enu_sensor_wxyz)
    mark("write")
    print(f"{name} profile: seconds per phase", file=sys.stderr)
    for label, s in phases:
        print(f"  {label}  {s:.3f} s", file=sys.stderr)
    print(f"  total  {t[-1] - t[0]:.3f} s", file=sys.stderr)
    return 0


# ----------------------------------------------------------------------------- parent

def run_measured(argv: list[str], tmp: str, tag: str, env: dict | None = None, timeout_s: float = 3600.0) -> dict:
    """Run argv (['fusion', ...] or [script, ...]) in a fresh process: wall seconds, peak RSS, output."""
    hwm = os.path.join(tmp, tag + ".hwm")
    if os.path.exists(hwm):
        os.remove(hwm)
    cmd = [sys.executable, "-c", _WRAPPER, hwm, *argv]
    t0 = time.perf_counter()
    try:
        p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout_s,
                           env={**os.environ, **(env or {})})
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:.0f} s"}
    wall = time.perf_counter() - t0
    res = {"wall_s": wall, "rc": p.returncode, "stdout": p.stdout, "stderr": p.stderr}
    try:
        with open(hwm) as fh:
            res["peak_mib"] = int(fh.read()) / 1024.0
    except (OSError, ValueError):
        res["peak_mib"] = None
    if p.returncode != 0:
        tail = (p.stderr or p.stdout or "").strip().splitlines()[-1:] or [""]
        res["error"] = f"exit {p.returncode}: {tail[0][:120]}"
    res["profile"] = parse_profile(p.stderr)
    m = LATENCY_LINE.search(p.stdout or "")
    if m:
        res["latency_ms"] = (float(m.group(1)), float(m.group(2)))
    return res


def parse_profile(stderr: str) -> dict:
    """Phase -> seconds from a FUSION_PROFILE (or peer) block on stderr."""
    out, inside = {}, False
    for line in (stderr or "").splitlines():
        if "profile" in line and "per phase" in line:
            inside = True
            continue
        if inside:
            m = PROFILE_LINE.match(line)
            if not m:
                inside = False
                continue
            out[m.group(1)] = float(m.group(2))
    return out


def md_table(header, rows, align=None) -> str:
    align = align or ("l" + "r" * (len(header) - 1))
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" if a == "l" else "---:" for a in align) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _f(x, spec=".2f") -> str:
    return "-" if x is None else format(x, spec)


def load_average() -> str:
    try:
        a = os.getloadavg()
        return f"{a[0]:.2f} / {a[1]:.2f} / {a[2]:.2f} (1 / 5 / 15 min) on {os.cpu_count()} cores"
    except OSError:
        return "unknown"


def peer_installed(module: str) -> bool:
    import importlib.util
    return importlib.util.find_spec(module) is not None


def commands(log: str, out_dir: str) -> list[tuple[str, str, list[str], dict]]:
    """(key, label, argv, env) in the order they run."""
    prof = {"FUSION_PROFILE": "1"}
    me = os.path.abspath(__file__)
    runs = [("help", "`fusion --help`", ["fusion", "--help"], {}),
            ("info", "`fusion info`", ["fusion", "info", log], {})]
    for est, extra, key in (("isam2", [], "isam2"), ("batch", [], "batch"), ("fixed-lag", [], "fixed-lag"),
                            ("fixed-lag", ["--stream"], "fixed-lag --stream"), ("mekf", [], "mekf")):
        label = f"`fusion run --estimator {est}{' ' + ' '.join(extra) if extra else ''}`" + \
            (" (+ MEKF check)" if est == "isam2" else "")
        runs.append((key, label, ["fusion", "run", log, "--estimator", est, *extra, "-o",
                                  os.path.join(out_dir, key.replace(" ", "_") + ".fused.mcap")], prof))
    runs.append(("live", "`fusion live --speed max` (fixed-lag)", ["fusion", "live", log, "--speed", "max"], {}))
    for key, mod, label in (("imufusion", "imufusion", "imufusion Ahrs + Bias (peer)"),
                            ("vqf-batch", "vqf", "VQF updateBatch (peer)")):
        if peer_installed(mod):
            runs.append((key, label, [me, "--peer", key, log, os.path.join(out_dir, key + ".npy")], {}))
        else:
            runs.append((key, label + ": not installed", [], {}))
    return runs


PHASE_ORDER = ("import", "read", "setup", "field", "build", "solve", "marginals", "estimate", "mekf check",
               "metrics", "dense output", "write", "stream (read, estimate, write)", "unaccounted")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=3600.0, help="simulated seconds (default one hour)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="a 10-minute log (smoke test)")
    ap.add_argument("--only", default="", help="comma list of row keys (e.g. help,info,imufusion,batch)")
    ap.add_argument("--work", default=None, help="folder for the logs and outputs (default: a temporary one)")
    ap.add_argument("--peer", nargs=3, metavar=("NAME", "LOG", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.peer:
        return _peer_main(*args.peer)
    duration = 600.0 if args.quick else args.duration
    only = {s.strip() for s in args.only.split(",") if s.strip()}
    with tempfile.TemporaryDirectory(prefix="bench_e2e_") as tmp_default:
        tmp = args.work or tmp_default
        os.makedirs(tmp, exist_ok=True)
        log = os.path.join(tmp, f"orbit_{duration:.0f}s.mcap")
        warm = os.path.join(tmp, "orbit_120s.mcap")
        for path, d in ((log, duration), (warm, 120.0)):
            if not os.path.exists(path):
                sim = run_measured(["fusion", "simulate", "--scenario", "orbit", "--duration", f"{d:g}", "--seed",
                                    str(args.seed), "-o", path], tmp, "simulate")
                if sim.get("error"):
                    print(f"error: fusion simulate failed: {sim['error']}", file=sys.stderr)
                    return 1
        warmup = run_measured(["fusion", "run", warm, "-o", os.path.join(tmp, "warm.fused.mcap")], tmp, "warmup")
        load_start = load_average()
        results = {}
        for key, label, cmd, env in commands(log, tmp):
            if only and key not in only:
                continue
            if not cmd:
                results[key] = {"label": label, "error": "not installed"}
                continue
            print(f"bench_end_to_end: {key} ...", file=sys.stderr, flush=True)
            r = run_measured(cmd, tmp, key.replace(" ", "_"), env)
            r["label"] = label
            results[key] = r
        load_end = load_average()
    print(report(results, duration, args.seed, load_start, load_end, warmup))
    return 1 if any(r.get("error") and r["error"] != "not installed" for r in results.values()) else 0


def report(results: dict, duration: float, seed: int, load_start: str, load_end: str, warmup: dict) -> str:
    base = results.get("imufusion", {})
    base_s, base_mib = base.get("wall_s") if not base.get("error") else None, base.get("peak_mib")
    rows = []
    for key, r in results.items():
        if r.get("error") and "wall_s" not in r:
            rows.append((r["label"], f"failed: {r['error']}", "", "", "", "", ""))
            continue
        lat = r.get("latency_ms")
        rows.append((r["label"] + (f" **{r['error']}**" if r.get("error") else ""), _f(r["wall_s"]),
                     _f(duration / r["wall_s"], ".0f") if key not in ("help",) else "-",
                     _f(r["wall_s"] / base_s) if base_s else "-", _f(r.get("peak_mib"), ".0f"),
                     _f(r["peak_mib"] / base_mib) if (base_mib and r.get("peak_mib")) else "-",
                     f"{lat[0]:.2f} / {lat[1]:.2f}" if lat else ""))
    md = [f"## End to end: what a user waits for ({duration / 60:.0f} simulated minutes)\n",
          f"Log: `fusion simulate --scenario orbit --duration {duration:g} --seed {seed}` (100 Hz gyro, 10 Hz "
          f"magnetometer). Each command in a fresh process, process start to exit; peak RSS = the process's own "
          f"VmHWM. `x real time` = simulated seconds per wall second. Ratios to imufusion's process in this run "
          f"(> 1: slower / larger). Load average at the start {load_start}; at the end {load_end}. numba's "
          f"cache was filled by an untimed warm-up run ({_f(warmup.get('wall_s'), '.1f')} s).\n",
          md_table(["command", "wall s", "x real time", "time ratio to imufusion", "peak RSS MiB",
                    "RSS ratio to imufusion", "live update latency p50 / p99 ms"], rows, "lrrrrrr")]
    prof_keys = [k for k, r in results.items() if r.get("profile")]
    if prof_keys:
        phases = [p for p in PHASE_ORDER if any(p in results[k]["profile"] for k in prof_keys)]
        phases += sorted({p for k in prof_keys for p in results[k]["profile"]} - set(phases) - {"total"})
        rows = []
        for p in phases:
            rows.append([p] + [_f(results[k]["profile"].get(p), ".2f") for k in prof_keys])
        rows.append(["interpreter start and exit"] + [
            _f(results[k]["wall_s"] - results[k]["profile"]["total"], ".2f") if "total" in results[k]["profile"]
            else "-" for k in prof_keys])
        rows.append(["**wall**"] + [_f(results[k]["wall_s"], ".2f") for k in prof_keys])
        md.append("\nWhere the time goes (exclusive seconds per phase: `FUSION_PROFILE=1` for ours, the same "
                  "marks in the peers' processes; `estimate` is what an estimator spends outside its named "
                  "phases, e.g. the whole MEKF filter; `field` is the IGRF reference field, also inside the "
                  "MEKF check and `setup`):\n")
        md.append(md_table(["phase"] + [results[k]["label"].split(" (")[0].replace("`fusion run ", "`")
                                        for k in prof_keys], rows, "l" + "r" * len(prof_keys)))
    return "\n".join(md) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
