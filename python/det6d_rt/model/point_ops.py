"""The point ops the model calls, behind one indirection: C++ ``det6d_rt.ops``, or numpy on request.

Both backends have identical semantics (DESIGN §4; the numpy ones in :mod:`det6d_rt.reference` are
the definition and the C++ ops are tested element for element against them), so the choice changes
speed, never results. Every function takes one cloud (no batch axis) as numpy arrays and returns
int64 indices; indices carry no gradient. ``set_backend("reference")`` forces the numpy versions
(tests).
"""

from __future__ import annotations

from typing import Callable, Optional, Tuple

import numpy as np

from .. import ops as _ops
from .. import reference as _reference

__all__ = [
    "furthest_point_sample",
    "weighted_furthest_point_sample",
    "feature_furthest_point_sample",
    "ball_query",
    "backend_of",
    "set_backend",
]

_NAMES = (
    "furthest_point_sample",
    "weighted_furthest_point_sample",
    "feature_furthest_point_sample",
    "ball_query",
)
_forced: Optional[str] = None


def _resolve(name: str) -> Tuple[str, Callable]:
    if _forced == "reference":
        return "reference", getattr(_reference, name)
    return "ops", getattr(_ops, name)


def set_backend(kind: Optional[str]) -> None:
    """None or "ops" = the C++ ops (the default), "reference" = the numpy definitions."""
    global _forced
    if kind not in (None, "reference", "ops"):
        raise ValueError(f"kind: expected None, 'reference' or 'ops', got {kind!r}")
    _forced = kind


def backend_of(name: str) -> str:
    """'ops' or 'reference': which implementation `name` currently uses."""
    return _resolve(name)[0]


def furthest_point_sample(xyz: np.ndarray, n: int) -> np.ndarray:
    """D-FPS of (N, 3) float32 → (n,) int64 in pick order."""
    return np.asarray(_resolve("furthest_point_sample")[1](xyz, n), dtype=np.int64)


def weighted_furthest_point_sample(xyz: np.ndarray, w: np.ndarray, n: int) -> np.ndarray:
    """S-FPS of (N, 3) float32 with weights (N,) float32 → (n,) int64."""
    return np.asarray(_resolve("weighted_furthest_point_sample")[1](xyz, w, n), dtype=np.int64)


def feature_furthest_point_sample(
    xyz: np.ndarray, f: np.ndarray, n: int, gamma: float) -> np.ndarray:
    """F-FPS of (N, 3) float32 with features (N, C) float32 → (n,) int64."""
    return np.asarray(
        _resolve("feature_furthest_point_sample")[1](xyz, f, n, gamma), dtype=np.int64)


def ball_query(xyz: np.ndarray, centers: np.ndarray, radius: float, k: int,
               min_radius: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """Ball / shell query → (idx (M, k) int64, cnt (M,) int64), first k hits in index order."""
    idx, cnt = _resolve("ball_query")[1](xyz, centers, radius, k, min_radius)
    return np.asarray(idx, dtype=np.int64), np.asarray(cnt, dtype=np.int64)
