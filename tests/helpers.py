"""Assertions with diagnostics: where two arrays differ, by how much, and at which index."""

from __future__ import annotations

import numpy as np


def assert_close(actual, expected, *, rtol: float = 1e-5, atol: float = 1e-8, name: str = "value") -> None:
    a = np.asarray(actual)
    e = np.asarray(expected)
    assert a.shape == e.shape, f"{name}: shape {a.shape} != expected {e.shape}"
    if a.size == 0:
        return
    a64, e64 = a.astype(np.float64), e.astype(np.float64)
    diff = np.abs(a64 - e64)
    tol = atol + rtol * np.abs(e64)
    bad = ~(diff <= tol) & ~((a64 == e64) | (np.isnan(a64) & np.isnan(e64)))
    if bad.any():
        loc = np.unravel_index(np.argmax(np.where(bad, diff, -1)), a.shape)
        rel = diff / np.maximum(np.abs(e64), 1e-30)
        raise AssertionError(
            f"{name}: not close ({int(bad.sum())} of {a.size} elements). Max abs diff {diff.max():.3g}, "
            f"max rel diff {rel.max():.3g}, shape {a.shape}. Worst at {tuple(int(i) for i in loc)}: "
            f"actual {a64[loc]!r} expected {e64[loc]!r} (rtol={rtol}, atol={atol})"
        )


def assert_same_indices(actual, expected, *, name: str = "indices") -> None:
    a = np.asarray(actual)
    e = np.asarray(expected)
    assert a.shape == e.shape, f"{name}: shape {a.shape} != expected {e.shape}"
    neq = a != e
    if neq.any():
        first = tuple(int(i) for i in np.argwhere(neq)[0])
        raise AssertionError(
            f"{name}: {int(neq.sum())} of {a.size} differ; first at {first}: actual {a[first]} expected {e[first]}"
        )


def child_env(**extra) -> dict:
    """Environment for a child Python that imports exactly what this test process imports.

    The child's PYTHONPATH is this process's sys.path, so a PYTHONPATH=python:export development run
    and an installed-package run (CI) both find the same det6d_rt, with its compiled _ext.
    """
    import os
    import sys

    env = {**os.environ, **{k: str(v) for k, v in extra.items()}}
    env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
    return env


def random_artifact(folder, seed: int, name: str = "artifact", **export_kw):
    """An artifact of the default config exported from seeded RANDOM weights into folder/name (the
    checkpoint beside it, folder/random.pth); skips the test without the export extra. For the
    mechanism tests (runtime, zoo, demo): the weights mean nothing."""
    import pytest

    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from pathlib import Path

    from det6d_export.exporter import export_artifact
    from det6d_export.random_checkpoint import write_random_checkpoint

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ckpt = write_random_checkpoint(folder / "random.pth", seed=seed)
    return export_artifact(ckpt, out=folder / name, log=lambda s: None, **export_kw)


def cpu_flags():
    """The CPU's flags from /proc/cpuinfo (Linux), or None where it cannot be read."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return None
