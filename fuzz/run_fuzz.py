"""The long fuzz campaign of the log reader and ``fusion run`` (``make fuzz``).

    .venv/bin/python fuzz/run_fuzz.py --cases 10000            # the campaign (about 10-15 min)
    .venv/bin/python fuzz/run_fuzz.py --case 1234              # replay one random case, verbose
    .venv/bin/python fuzz/run_fuzz.py --atheris --cases 2000   # coverage-guided (atheris installed)

Cases: first a systematic pass over every small seed (truncation at each top-level record start
and one byte into it, each record removed and duplicated, each record boundary inside the first
chunk cut with a fresh CRC), then random structure-aware mutations (``tests/fuzz_corpus.py``):
case ``i`` draws from ``random.Random(f"{seed}:{i}")``, so ``--case i --seed s`` replays it. Every
case checks the contract of ``tests/fuzz_corpus.check_file`` on ``read_log`` and ``log_info``
(and ``read_fused`` for the fused seed); every ``--run-every``-th case built on a small seed also
runs ``fusion info`` and ``fusion run`` (default estimator isam2 with its MEKF check) through
``fusion.cli.main``. Failing inputs are kept in ``--out`` (one per distinct violation, with a
.txt describing the mutations), and the exit status is 1 when any violation was seen.
"""
from __future__ import annotations

import argparse
import collections
import os
import random
import re
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests import fuzz_corpus as fc  # noqa: E402

SLOW_CASE_S = 5.0


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def random_case(seed: int, i: int, seeds: dict, layouts: dict, real_names: list):
    rng = random.Random(f"{seed}:{i}")
    if real_names and rng.randint(0, 99) < 12:
        name = rng.choice(real_names)
        max_mut = 1
    else:
        name = rng.choice(fc.SMALL_SEEDS)
        max_mut = 3
    data, descs = fc.mutate(seeds[name], rng, layout=layouts[name], max_mutations=max_mut)
    return name, data, descs


def _signature(violation: str) -> str:
    """A violation without its numbers, offsets and quoted values: one bucket per bug."""
    v = re.sub(r"'[^']*'|\"[^\"]*\"", "'…'", violation)
    v = re.sub(r"\d+", "N", v)
    return v[:220]


class Campaign:
    def __init__(self, args, seeds_paths: dict):
        self.args = args
        self.work = Path(tempfile.mkdtemp(prefix="fuzz_work_"))
        self.out = Path(args.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.seeds = {k: Path(v).read_bytes() for k, v in seeds_paths.items()}
        self.layouts = {k: fc.parse_layout(v) for k, v in self.seeds.items()}
        self.real = sorted(k for k in self.seeds if k.startswith("real_"))
        self.stats = collections.Counter()
        self.buckets: dict = {}
        self.slow: list = []
        self.n = 0
        self.cli_runs = 0
        self.max_case_s = 0.0
        self.max_cli_s = (0.0, "")

    def check(self, label: str, seed_name: str, data: bytes, descs: list, *, cli: bool, verbose=False):
        path = self.work / f"case_{self.n:06d}.mcap"
        path.write_bytes(data)
        t = time.perf_counter()
        outcome = fc.check_file(path, fused=seed_name == "fused", cli_run=cli, work_dir=self.work)
        dt = time.perf_counter() - t
        self.n += 1
        self.cli_runs += int(cli)
        cli_s = outcome.seconds.get("cli run", 0.0) + outcome.seconds.get("cli info", 0.0)
        self.max_case_s = max(self.max_case_s, dt - cli_s)
        if cli_s > self.max_cli_s[0]:
            self.max_cli_s = (cli_s, label)
        self.stats[f"read_log {outcome.read}"] += 1
        self.stats[f"log_info {outcome.info}"] += 1
        for what, rc in outcome.cli.items():
            self.stats[f"{what} exit {rc}"] += 1
        reader_s = sum(v for k, v in outcome.seconds.items() if not k.startswith("cli"))
        if reader_s > SLOW_CASE_S:
            self.slow.append((label, round(reader_s, 2)))
        if verbose:
            print(f"{label}\n  mutations: {descs}\n  read_log: {outcome.read}  log_info: {outcome.info}  "
                  f"cli: {outcome.cli}  seconds: { {k: round(v, 3) for k, v in outcome.seconds.items()} }")
        for v in outcome.violations:
            sig = _signature(v)
            if sig not in self.buckets:
                keep = self.out / f"violation_{len(self.buckets):03d}.mcap"
                shutil.copyfile(path, keep)
                keep.with_suffix(".txt").write_text(f"{label}\nseed: {seed_name}\nmutations:\n"
                                                    + "".join(f"  {d}\n" for d in descs) + f"violation:\n  {v}\n")
                self.buckets[sig] = [v, label, 0, keep.name]
                print(f"VIOLATION [{keep.name}] {label}: {v}", flush=True)
            self.buckets[sig][2] += 1
        path.unlink()

    def report(self, t0: float) -> int:
        elapsed = time.perf_counter() - t0
        print(f"\n{self.n} cases ({self.cli_runs} with fusion info + fusion run) in {elapsed:.0f} s; "
              f"slowest reader case {self.max_case_s:.2f} s; slowest fusion info + run {self.max_cli_s[0]:.1f} s "
              f"({self.max_cli_s[1]}); peak RSS {_rss_mb():.0f} MB")
        for k, v in sorted(self.stats.items()):
            print(f"  {k}: {v}")
        if self.slow:
            print(f"slow cases (> {SLOW_CASE_S} s in the reader): {self.slow[:20]}")
        if self.buckets:
            print(f"{len(self.buckets)} distinct violations (inputs in {self.out}):")
            for v, label, count, keep in self.buckets.values():
                print(f"  [{keep}] x{count} {v}  (first: {label})")
            return 1
        print("no violations")
        return 0


def run_atheris(args, camp: Campaign) -> int:
    import atheris
    names = list(fc.SMALL_SEEDS) + camp.real

    def one_input(raw: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(raw)
        ch = fc.FdpChooser(fdp)
        name = names[ch.randint(0, len(names) - 1)]
        data, descs = fc.mutate(camp.seeds[name], ch, layout=camp.layouts[name],
                                max_mutations=1 if name.startswith("real_") else 3)
        camp.check(f"atheris input {camp.n}", name, data, descs,
                   cli=camp.n % args.run_every == 0 and not name.startswith("real_"))
        if camp.n >= args.cases or (camp.buckets and args.stop_on_violation):
            rc = camp.report(t0)                 # libFuzzer exits from C: report and leave here
            sys.stdout.flush()
            shutil.rmtree(camp.work, ignore_errors=True)
            os._exit(rc)

    t0 = time.perf_counter()
    import importlib
    modules = [importlib.import_module(f"logs.{m}") for m in
               ("mcap_scan", "mcap_walk", "topics", "checks", "reader", "payloads", "cdr", "schemas", "info")]
    atheris.instrument_func  # noqa: B018 - fail early on an atheris without the API
    instrumented = {}                                         # coverage feedback from the reader only
    for module in modules:
        for name in dir(module):
            fn = getattr(module, name)
            if callable(fn) and getattr(fn, "__module__", None) == module.__name__ and hasattr(fn, "__code__"):
                instrumented[id(fn)] = atheris.instrument_func(fn)
    for module in modules:                                    # the defining module and every importer of it
        for name in dir(module):
            new_fn = instrumented.get(id(getattr(module, name)))
            if new_fn is not None:
                setattr(module, name, new_fn)
    atheris.Setup([sys.argv[0], f"-runs={args.cases + 10}", "-max_len=256", "-len_control=0"], one_input)
    atheris.Fuzz()
    return camp.report(t0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", type=int, default=10_000, help="total cases, systematic ones included")
    p.add_argument("--seed", type=int, default=20260601)
    p.add_argument("--run-every", type=int, default=5, help="fusion info + fusion run on every k-th small-seed case")
    p.add_argument("--out", default=os.path.join(tempfile.gettempdir(), "satfusion_fuzz_out"),
                   help="folder for failing inputs")
    p.add_argument("--case", type=int, default=None, help="replay one random case (verbose)")
    p.add_argument("--no-real", action="store_true", help="skip the real ROS 2 recordings")
    p.add_argument("--no-systematic", action="store_true")
    p.add_argument("--max-seconds", type=float, default=None, help="stop the random phase after this long")
    p.add_argument("--atheris", action="store_true", help="coverage-guided with atheris instead of random")
    p.add_argument("--stop-on-violation", action="store_true")
    args = p.parse_args(argv)

    t0 = time.perf_counter()
    seed_dir = Path(tempfile.mkdtemp(prefix="fuzz_seeds_"))
    camp = Campaign(args, fc.make_seeds(seed_dir, real=not args.no_real))
    print(f"seeds: { {k: len(v) for k, v in camp.seeds.items()} } ({time.perf_counter() - t0:.1f} s)", flush=True)
    try:
        if args.case is not None:
            name, data, descs = random_case(args.seed, args.case, camp.seeds, camp.layouts, camp.real)
            camp.check(f"case {args.case}", name, data, descs, cli=not name.startswith("real_"), verbose=True)
            return camp.report(t0)
        if args.atheris:
            return run_atheris(args, camp)
        if not args.no_systematic:
            for k, (label, name, data) in enumerate(fc.systematic_cases(camp.seeds, camp.layouts)):
                if camp.n >= args.cases:
                    break
                camp.check(label, name, data, [label], cli=k % (4 * args.run_every) == 0)
            print(f"systematic: {camp.n} cases, {time.perf_counter() - t0:.0f} s", flush=True)
        i = 0
        t_random = time.perf_counter()
        while camp.n < args.cases:
            if args.max_seconds is not None and time.perf_counter() - t_random > args.max_seconds:
                print(f"stopped after --max-seconds {args.max_seconds:g}")
                break
            name, data, descs = random_case(args.seed, i, camp.seeds, camp.layouts, camp.real)
            cli = i % args.run_every == 0 and not name.startswith("real_")
            camp.check(f"case {i} (seed {name})", name, data, descs, cli=cli)
            i += 1
            if camp.n % 500 == 0:
                print(f"{camp.n} cases, {time.perf_counter() - t0:.0f} s, {len(camp.buckets)} distinct violations, "
                      f"RSS {_rss_mb():.0f} MB", flush=True)
        return camp.report(t0)
    finally:
        shutil.rmtree(camp.work, ignore_errors=True)
        shutil.rmtree(seed_dir, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
