"""Give freed heap back to the operating system (a training run's resident memory).

Compiling a jitted update (XLA's LLVM passes) allocates a few hundred MB of
short-lived heap. glibc's malloc keeps freed blocks in its arenas, so a
training process stays that much larger for the rest of its run, beside a
replay that can take several GB (``benchmarks/replay_memory.py``). Measured on
ant ``action_rg2d_full`` after the first update: 887 MB resident, 686 MB after
:func:`release_freed_memory`. Only where the freed memory lives changes; no
value a run computes does.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

__all__ = ["release_freed_memory"]


@functools.lru_cache(maxsize=1)
def _malloc_trim():
    """glibc's ``malloc_trim``, or None where the C library has none (musl, macOS)."""
    name = ctypes.util.find_library("c")
    try:
        trim = getattr(ctypes.CDLL(name), "malloc_trim", None) if name else None
    except OSError:
        return None
    if trim is not None:
        trim.argtypes = [ctypes.c_size_t]
    return trim


def release_freed_memory() -> bool:
    """Return the heap's free pages to the operating system (glibc ``malloc_trim(0)``);
    True where that was possible, False where the C library cannot (nothing done)."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True
