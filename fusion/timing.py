"""Where a command's time goes: phase timings printed to stderr when ``FUSION_PROFILE=1``.

``fusion run`` names its phases (import, read, setup, field, build, solve, marginals, estimate, mekf
check, metrics, dense output, write); the estimators add theirs where it is cheap (a few
``time.perf_counter`` calls per solver update, nothing per sample). Times are exclusive: a phase nested
in another (the IGRF field inside the graph's build) is subtracted from the outer one, so the phases add
up to the command's time from the CLI module's import to its end (interpreter start-up and exit are
outside; ``benchmarks/bench_end_to_end.py`` reports them as the rest of the wall time). Modules imported
lazily inside a phase (ppigrf inside ``field``) are charged to that phase.

Off (the default), ``phase`` is a no-op and nothing is kept. Only the main thread's phases count (one
stack, one command per process): work in other threads (the live replay's prefetch, a Dask worker's
tasks) is charged to the main thread's phase that waits for it; the isam2 and batch solver threads, which
the main thread only waits for, count in its place (``as_main``).
Written here rather than with cProfile: cProfile's per-call overhead doubles the run and names
functions, not the pipeline's phases.
"""
from __future__ import annotations

import os
import sys
import threading
import time
from contextlib import contextmanager

ENV_VAR = "FUSION_PROFILE"

_enabled = os.environ.get(ENV_VAR, "") not in ("", "0")
_owner: threading.Thread | None = None   # the thread whose phases count: the main thread, or ``as_main``'s
_totals: dict[str, float] = {}
_stack: list[list] = []          # [name, start_s, child_s]
_t_origin = time.perf_counter()


def enabled() -> bool:
    return _enabled


def enable(on: bool = True) -> None:
    """Switch collection on (tests; the environment variable does it for the CLI)."""
    global _enabled
    _enabled = on


def reset(origin_s: float | None = None) -> None:
    """Forget the phases so far; ``origin_s`` (a perf_counter value) starts the total."""
    global _t_origin
    _totals.clear()
    _stack.clear()
    _t_origin = time.perf_counter() if origin_s is None else origin_s


def _counted() -> bool:
    return threading.current_thread() is (_owner or threading.main_thread())


@contextmanager
def as_main():
    """The calling thread's phases count instead of the main thread's while the block runs: a solver run on
    its own thread (fusion/estimators/big_stack.py) while the main thread only waits for it. Its phases nest
    in the main thread's open one, as if run there."""
    global _owner
    before, _owner = _owner, threading.current_thread()
    try:
        yield
    finally:
        _owner = before


@contextmanager
def phase(name: str):
    """Time the block as ``name`` (exclusive of the phases nested inside it)."""
    if not _enabled or not _counted():
        yield
        return
    frame = [name, time.perf_counter(), 0.0]
    _stack.append(frame)
    try:
        yield
    finally:
        elapsed = time.perf_counter() - frame[1]
        _stack.pop()
        _totals[name] = _totals.get(name, 0.0) + elapsed - frame[2]
        if _stack:
            _stack[-1][2] += elapsed


def add(name: str, seconds: float) -> None:
    """Charge ``seconds`` measured by the caller to ``name`` (and take them out of the enclosing phase)."""
    if not _enabled or not _counted():
        return
    _totals[name] = _totals.get(name, 0.0) + seconds
    if _stack:
        _stack[-1][2] += seconds


def totals() -> dict[str, float]:
    """Phase -> seconds, in the order the phases first ran."""
    return dict(_totals)


def report(title: str = "fusion profile", file=None) -> str | None:
    """Print the phases (seconds and share of the total since ``reset``) when collection is on."""
    if not _enabled:
        return None
    total = time.perf_counter() - _t_origin
    w = max([len(k) for k in _totals] + [len("unaccounted")])
    lines = [f"{title} ({ENV_VAR}=1): exclusive seconds per phase"]
    for k, v in _totals.items():
        lines.append(f"  {k:<{w}}  {v:9.3f} s  {100.0 * v / total:5.1f} %" if total > 0 else f"  {k:<{w}}  {v:9.3f} s")
    rest = total - sum(_totals.values())
    lines.append(f"  {'unaccounted':<{w}}  {rest:9.3f} s")
    lines.append(f"  {'total':<{w}}  {total:9.3f} s")
    text = "\n".join(lines)
    print(text, file=file or sys.stderr, flush=True)
    return text


def elapsed_since_origin() -> float:
    """Seconds since ``reset`` (or this module's first import: the CLI imports it first)."""
    return time.perf_counter() - _t_origin
