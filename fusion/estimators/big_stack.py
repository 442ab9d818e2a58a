"""A solver run on a thread with a large stack.

GTSAM's Bayes-tree operations recurse once per clique along a chain of keyframes: a full re-elimination
(iSAM2's re-build pass, a batch Levenberg-Marquardt solve) and a full back-substitution go as deep as the
log is long, and overflowed the default 8 MB stack (exit 139): batch on two orbits at 10 Hz keyframes
(GTSAM_NOTES), isam2 on a 24 h log at 1 s keyframes (its re-build pass; with the stack cut to 512 KB, on
one hour). A thread's stack is set when it starts (``threading.stack_size``); only the pages it touches are
committed, so 512 MB costs what the recursion uses (a few MB an hour of 1 s keyframes).
"""
from __future__ import annotations

import threading

SOLVER_STACK_BYTES = 512 * 1024 * 1024


def run_with_big_stack(fn, name: str = "fusion-solve", *, profiled: bool = False):
    """Run fn() in a thread with a SOLVER_STACK_BYTES stack; return its value, re-raise its exception here.
    ``profiled``: fn's ``fusion.timing`` phases count (``timing.as_main``) as if it ran in the caller's thread."""
    out: dict = {}

    def target():
        try:
            if profiled:
                from fusion import timing
                with timing.as_main():
                    out["value"] = fn()
            else:
                out["value"] = fn()
        except BaseException as exc:  # re-raised below in the calling thread
            out["error"] = exc

    old = threading.stack_size()
    threading.stack_size(SOLVER_STACK_BYTES)
    try:
        th = threading.Thread(target=target, name=name)
        th.start()
    finally:
        threading.stack_size(old)
    th.join()
    if "error" in out:
        raise out["error"]
    return out["value"]
