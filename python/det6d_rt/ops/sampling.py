"""Exact furthest point sampling: D-FPS, S-FPS (weighted) and F-FPS (feature distance).

All three follow DESIGN.md §4 and are pinned element for element (ties included) by
:mod:`det6d_rt.reference`:

* squared distances are float32 ``(dx*dx + dy*dy) + dz*dz`` with no FMA; every point keeps its
  min distance to the picked set, starting at ``float32(1e10)``;
* the next pick is the argmax, exact ties going to the **lowest index**;
* D-FPS and F-FPS pick index 0 first, S-FPS picks ``argmax(weights)`` first.

Each op takes one cloud ``(N, 3)`` or a batch ``(B, N, 3)`` and samples the slice ``[start, end)``
of every cloud (default: the whole cloud); the returned int64 indices index the full cloud, i.e.
they are offset by ``start`` (the official SAMPLE_RANGE_LIST semantics). Per-point inputs
(weights, features) are given for the full cloud and sliced the same way. A batch runs its clouds
in parallel on :func:`det6d_rt.ops.set_num_threads` threads; results never depend on the count.
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from .. import _ext
from ._validate import as_array, check_float, check_int, shape_str

__all__ = [
    "crop_rows",
    "furthest_point_sample",
    "weighted_furthest_point_sample",
    "feature_furthest_point_sample",
]

_XYZ_SHAPE = "(N, 3) or (B, N, 3)"


def _points(xyz) -> np.ndarray:
    xyz = as_array(xyz, "xyz", np.float32, ndims=(2, 3), last=3, expected=_XYZ_SHAPE)
    if xyz.shape[-2] < 1:
        raise ValueError(f"xyz: expected at least 1 point, got shape {shape_str(xyz.shape)}")
    return xyz


def _per_point(values, name: str, xyz: np.ndarray, channels: bool) -> np.ndarray:
    """Finite float32 values per point of `xyz`, shape ``xyz.shape[:-1]`` (+ ``(C,)``: channels)."""
    lead = "N" if xyz.ndim == 2 else "B, N"
    expected = f"({lead}, C)" if channels else ("(N,)" if xyz.ndim == 2 else "(B, N)")
    expected += f" matching xyz {shape_str(xyz.shape)}"
    ndim = xyz.ndim if channels else xyz.ndim - 1
    arr = as_array(values, name, np.float32, ndims=(ndim,), expected=expected)
    if (arr.shape[:-1] if channels else arr.shape) != xyz.shape[:-1]:
        raise ValueError(f"{name}: expected shape {expected}, got {shape_str(arr.shape)}")
    return arr


def _slice_and_count(n: int, num_samples, start, end) -> Tuple[int, int, int]:
    end_i = n if end is None else check_int(end, "end", low=1, high=n)
    start_i = check_int(start, "start", low=0, high=end_i - 1)
    m = check_int(num_samples, "num_samples", low=1, high=end_i - start_i)
    return m, start_i, end_i


def _batched(arr: np.ndarray, single: bool) -> np.ndarray:
    return arr[None] if single else arr


def furthest_point_sample(
    xyz, num_samples: int, *, start: int = 0, end: Optional[int] = None
) -> np.ndarray:
    """D-FPS: ``num_samples`` indices of an exact furthest point sampling, in pick order.

    Parameters
    ----------
    xyz : (N, 3) or (B, N, 3) float32
        Points (float or integer dtypes are converted to float32; values must be finite).
    num_samples : int
        M, with ``1 <= M <= end - start``.
    start, end : int, optional
        Sample from the slice ``[start, end)`` of each cloud (default the whole cloud).

    Returns
    -------
    (M,) or (B, M) int64
        Indices into the full cloud (``start`` added). The first is ``start``; each next one is the
        point with the largest squared distance to the picks so far (ties: lowest index).
    """
    xyz = _points(xyz)
    single = xyz.ndim == 2
    m, a, b = _slice_and_count(xyz.shape[-2], num_samples, start, end)
    out = _ext.furthest_point_sample(_batched(xyz, single), m, a, b)
    return out[0] if single else out


def weighted_furthest_point_sample(
    xyz, weights, num_samples: int, *, start: int = 0, end: Optional[int] = None
) -> np.ndarray:
    """S-FPS: furthest point sampling of the distance weighted by a per-point score.

    The first pick is ``argmax(weights)``; each next one maximises
    ``float32(float64(min_sq_dist) * max(float64(w), 1e-12))`` (the official kernel's product), ties
    to the lowest index.

    Parameters
    ----------
    xyz : (N, 3) or (B, N, 3) float32
        Points (finite).
    weights : (N,) or (B, N) float32
        Finite weights ``>= 0`` for the full cloud (e.g. ``sigmoid(logits) ** gamma``); the slice
        ``[start, end)`` is applied to them as to `xyz`.
    num_samples : int
        M, with ``1 <= M <= end - start``.
    start, end : int, optional
        Slice of each cloud to sample from (default the whole cloud).

    Returns
    -------
    (M,) or (B, M) int64
        Indices into the full cloud, in pick order.
    """
    xyz = _points(xyz)
    single = xyz.ndim == 2
    w = _per_point(weights, "weights", xyz, channels=False)
    neg = w < 0
    if neg.any():
        first = tuple(int(i) for i in np.argwhere(neg)[0])
        raise ValueError(
            f"weights: expected values >= 0, got {w[first]} at index {shape_str(first)}"
        )
    m, a, b = _slice_and_count(xyz.shape[-2], num_samples, start, end)
    out = _ext.weighted_furthest_point_sample(_batched(xyz, single), _batched(w, single), m, a, b)
    return out[0] if single else out


def feature_furthest_point_sample(
    xyz,
    features,
    num_samples: int,
    gamma: float = 1.0,
    *,
    start: int = 0,
    end: Optional[int] = None,
) -> np.ndarray:
    """F-FPS: furthest point sampling of ``||dxyz|| + gamma * ||dfeatures||``.

    Both norms are Euclidean in float32 (feature squares summed channel by channel in order, then
    square-rooted); the first pick is index 0 (``start``); ties go to the lowest index.

    Parameters
    ----------
    xyz : (N, 3) or (B, N, 3) float32
        Points (finite).
    features : (N, C) or (B, N, C) float32
        Finite per-point features of the full cloud (C >= 0), sliced like `xyz`.
    num_samples : int
        M, with ``1 <= M <= end - start``.
    gamma : float
        Weight of the feature distance, ``>= 0`` and finite in float32.
    start, end : int, optional
        Slice of each cloud to sample from (default the whole cloud).

    Returns
    -------
    (M,) or (B, M) int64
        Indices into the full cloud, in pick order.
    """
    xyz = _points(xyz)
    single = xyz.ndim == 2
    f = _per_point(features, "features", xyz, channels=True)
    g = check_float(gamma, "gamma", low=0.0, high=float(np.finfo(np.float32).max))
    m, a, b = _slice_and_count(xyz.shape[-2], num_samples, start, end)
    out = _ext.feature_furthest_point_sample(
        _batched(xyz, single), _batched(f, single), m, float(np.float32(g)), a, b
    )
    return out[0] if single else out


def crop_rows(points, lo, hi) -> np.ndarray:
    """Rows of ``points`` (N, C) inside the range: ``lo[a] <= points[r, a] <= hi[a]`` for the first
    ``A = len(lo)`` columns (1 <= A <= min(C, 3)), compared in float32 (points and bounds are
    converted to it). Returns their (count,) int64 indices, increasing. A NaN value is never
    inside; values need not be finite (the scan crop runs before any finiteness check is needed).

    One pass in C++ (``det6d/crop.h``); ``det6d_rt.preprocess.crop_mask`` gives it the float32
    bounds that decide every value as the official float64 comparison does.
    """
    pts = as_array(points, "points", np.float32, ndims=(2,), expected="(N, C)", finite=False)
    c = pts.shape[1]
    top = min(c, 3)
    lo_a = as_array(lo, "lo", np.float32, ndims=(1,), expected=f"(A,) with 1 <= A <= {top}",
                    finite=False)
    hi_a = as_array(hi, "hi", np.float32, ndims=(1,), expected=f"({lo_a.shape[0]},) matching lo",
                    finite=False)
    if not 1 <= lo_a.shape[0] <= top:
        raise ValueError(f"lo: expected shape (A,) with 1 <= A <= {top} (points has {c} columns), "
                         f"got {shape_str(lo_a.shape)}")
    if hi_a.shape != lo_a.shape:
        raise ValueError(f"hi: expected shape {shape_str(lo_a.shape)} matching lo, got "
                         f"{shape_str(hi_a.shape)}")
    return _ext.crop_rows(pts, lo_a, hi_a)
