"""Process settings that decide a CPU training step's speed on a small machine (no torch import).

Both are applied by ``det6d-train`` before torch loads, and by ``benchmarks/bench_train.py``.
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


def retain_malloc() -> str:
    """glibc: keep freed memory for reuse (mmap threshold at its 32 MiB maximum, trim threshold
    1 GiB, top pad 256 MiB). A training step allocates and frees hundreds of MB of temporaries;
    with the defaults each large one is a fresh mmap and every page faults in again (a tenth to a
    quarter of a step: benchmarks/README.md, "Design measurements"). Returns what was done, for
    the printout."""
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
