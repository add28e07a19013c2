"""Process-wide settings that decide the speed of the CPU work on a small machine (no torch import).

``det6d-train`` applies both before torch loads (and ``benchmarks/bench_train.py`` by choice); the
runtime's ``Detector`` applies :func:`retain_malloc` when it is made (``retain_malloc=False`` to
leave the allocator alone).
"""

from __future__ import annotations

import os
import sys

__all__ = ["passive_openmp", "retain_malloc"]


def passive_openmp() -> str:
    """``OMP_WAIT_POLICY=PASSIVE`` unless the user set a policy: idle OpenMP threads sleep instead of
    spinning: under load, spinning threads lose most of a training step (benchmarks/README.md,
    "Design measurements"). libgomp reads it when it loads, so it must be set before torch is
    imported; returns the policy in force."""
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    return os.environ.get("OMP_WAIT_POLICY", "unset (torch was already imported)")


_RETAINED = None  # what retain_malloc did, once per process


def retain_malloc() -> str:
    """glibc: keep freed memory for reuse (mmap threshold at its 32 MiB maximum, trim threshold
    1 GiB, top pad 256 MiB), once per process. A training step allocates and frees hundreds of MB
    of temporaries, a detector frame ~10 MB of 0.1-4 MB arrays; with the defaults each large one is
    a fresh mmap (or the heap top trimmed and grown again) and every page faults in again: a tenth
    to a quarter of a training step, ~2 800 faults and ~6 ms of system time per KITTI frame in the
    bf16 runtime (benchmarks/README.md, "Design measurements"). Memory is only kept for reuse,
    up to what the process once held: the peak RSS does not grow. Returns what was done, for the
    printout."""
    global _RETAINED
    if _RETAINED is None:
        _RETAINED = _apply_mallopt()
    return _RETAINED


def _apply_mallopt() -> str:
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError as e:
        return f"default allocator (no glibc: {e})"
    m_trim, m_top_pad, m_mmap = -1, -2, -3  # <malloc.h>
    ok = [libc.mallopt(m_mmap, 32 << 20), libc.mallopt(m_trim, 1 << 30),
          libc.mallopt(m_top_pad, 256 << 20)]
    return ("glibc mallopt: mmap threshold 32 MiB, trim threshold 1 GiB, top pad 256 MiB"
            if all(ok) else f"glibc mallopt failed ({ok})")
