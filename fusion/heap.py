"""The C heap's large blocks given back to the operating system (issue #17): numpy arrays freed by a run stop
counting in its resident memory.

glibc's malloc serves a block from its heap, not from its own ``mmap``, once a block that large has been
freed (the "dynamic mmap threshold" rises to the largest freed mapping, up to 32 MiB): after the log's
decoding frees its temporaries, every later array of a few MiB lands in the heap, and the heap is rarely
given back because something small stays allocated at its top. Measured on the simulated orbit
(``benchmarks/mem_phases.py``, ``fusion.api`` calling both): the resident memory left by reading the log
when the estimator starts fell from +147 to +20 MiB on the one-hour log and from +922 to +107 MiB on the
six-hour one.

``tune()`` fixes the threshold (arrays of ``MMAP_THRESHOLD_BYTES`` and more get their own mapping,
returned whole when freed); ``trim()`` gives back the free pages at the heap's top. Both are no-ops where
the C library is not glibc (macOS, musl, Windows): there the allocator's own policy holds.

Written with ctypes rather than a package: the two calls are glibc's ``mallopt`` and ``malloc_trim``, and
no maintained Python package wraps them (the ``MALLOC_MMAP_THRESHOLD_`` environment variable does the
same, but only when set before the interpreter starts, which a library call cannot do).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import sys

M_MMAP_THRESHOLD = -3                   # glibc malloc.h
MMAP_THRESHOLD_BYTES = 1 << 20          # 1 MiB: a 1-hour log's per-sample arrays are 3-30 MiB; small objects
                                        # (GTSAM factors, Python objects) stay in the fast heap

_libc = None
_tuned = False


def _glibc():
    global _libc
    if _libc is None:
        _libc = False
        if sys.platform.startswith("linux"):
            try:
                lib = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
                if hasattr(lib, "mallopt") and hasattr(lib, "malloc_trim"):
                    _libc = lib
            except OSError:
                _libc = False
    return _libc


def tune() -> bool:
    """Fix malloc's mmap threshold at ``MMAP_THRESHOLD_BYTES`` (once per process); True if it was set."""
    global _tuned
    lib = _glibc()
    if not lib:
        return False
    if not _tuned:
        _tuned = bool(lib.mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES))
    return _tuned


def trim() -> None:
    """Give the heap's free pages back to the operating system (glibc ``malloc_trim(0)``)."""
    lib = _glibc()
    if lib:
        lib.malloc_trim(0)
