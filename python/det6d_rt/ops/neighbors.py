"""Ball / shell query and the grouping ops that feed the per-neighbour MLPs.

All ops take one cloud (no batch axis) or a batch with a leading ``B`` axis on every per-cloud
argument, and return the matching form. Index outputs are int64. Semantics are pinned by
:mod:`det6d_rt.reference` (``ball_query``, ``group_points``, ``group_points_ragged``,
``segment_max``, ``group_ragged_hoisted``); results equal it element for element.

Ragged outputs of a batch are concatenated cloud-major over all ``B * M`` centres: the rows of
centre ``m`` of cloud ``b`` are ``rows[offsets[b * M + m]:offsets[b * M + m + 1]]``.

:func:`ball_query_multi` runs all balls / shells of one layer in a single pass, with results
identical to one :func:`ball_query` per shell (benchmarks/README.md has the timings). The ragged ops
and :func:`segment_max` accept ``out=`` buffers: a runtime that reuses them avoids the first-touch
page faults of fresh multi-MB outputs.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np

from .. import _ext
from ._validate import as_array, check_float, check_int, shape_str, to_ndarray

__all__ = [
    "ball_query",
    "ball_query_multi",
    "group_points",
    "group_points_ragged",
    "group_ragged_hoisted",
    "segment_max",
]

_F32_MAX = float(np.finfo(np.float32).max)
# Upper bound of num_neighbors (det6d::kMaxNeighbors): far above any detector's K (<= 128 in the
# official models), and it keeps B * M * K far from int64 overflow and absurd allocations.
MAX_NEIGHBORS = 2**16


def _coords(value, name: str, ndims: Tuple[int, ...], letter: str) -> np.ndarray:
    expected = {2: f"({letter}, 3)", 3: f"(B, {letter}, 3)"}
    exp = " or ".join(expected[d] for d in ndims)
    return as_array(value, name, np.float32, ndims=ndims, last=3, expected=exp)


def _channels(value, name: str, ndim: int, letter: str) -> np.ndarray:
    exp = f"({letter}, C)" if ndim == 2 else f"(B, {letter}, C)"
    return as_array(value, name, np.float32, ndims=(ndim,), expected=exp, finite=False)


def _ints(value, name: str, ndim: int, expected: str) -> np.ndarray:
    """Integer array -> C-contiguous int64; float / bool dtypes are refused (no silent rounding)."""
    arr = to_ndarray(value, name, f"an integer array of shape {expected}")
    if arr.dtype.kind not in "iu" and not (arr.size == 0 and arr.dtype.kind == "f"):
        raise TypeError(
            f"{name}: expected an integer array of shape {expected}, got dtype {arr.dtype}"
        )
    if arr.ndim != ndim:
        raise ValueError(f"{name}: expected shape {expected}, got {shape_str(arr.shape)}")
    if arr.dtype.kind == "u" and arr.size and int(arr.max()) > np.iinfo(np.int64).max:
        raise ValueError(f"{name}: expected values that fit int64, got {int(arr.max())}")
    return np.ascontiguousarray(arr, dtype=np.int64)


def _check_buffer(a, name: str, dtype, inputs) -> None:
    """A caller's output buffer: `dtype`, C-contiguous, writeable, disjoint from the inputs."""
    if not isinstance(a, np.ndarray) or a.dtype != dtype:
        got = a.dtype if isinstance(a, np.ndarray) else type(a).__name__
        want = np.dtype(dtype).name
        article = "an" if want[0] in "aeiou" else "a"
        raise TypeError(f"{name}: expected {article} {want} numpy array, got {got}")
    if not a.flags.c_contiguous or not a.flags.writeable:
        got = "a read-only array" if a.flags.c_contiguous else "a non-C-contiguous array"
        raise ValueError(f"{name}: expected a C-contiguous, writeable array, got {got}")
    if any(np.may_share_memory(a, x) for x in inputs):
        raise ValueError(f"{name}: expected an array that does not overlap the inputs, got one "
                         "that shares memory with an input")


def _out(out, *inputs: np.ndarray) -> Optional[np.ndarray]:
    """Check a caller's output buffer: float32, C-contiguous, writeable, disjoint from the inputs.

    Its shape is checked by the compiled op, which knows T. Reusing one buffer across frames avoids
    the page faults of a fresh allocation, which cost more than the gather itself at SA1 sizes.
    """
    if out is None:
        return None
    _check_buffer(out, "out", np.float32, inputs)
    return out


def _index_out(out, idx_shape: Tuple[int, ...], cnt_shape: Tuple[int, ...], *inputs: np.ndarray):
    """Check a caller's (indices, counts) pair: int64, C-contiguous, writeable, right shapes,
    disjoint from each other and from the inputs. Returns the pair, or None."""
    if out is None:
        return None
    if not (isinstance(out, (tuple, list)) and len(out) == 2):
        raise TypeError("out: expected a pair (indices, counts) of int64 arrays, got "
                        f"{type(out).__name__}")
    for name, a, shape in (("out indices", out[0], idx_shape), ("out counts", out[1], cnt_shape)):
        _check_buffer(a, name, np.int64, inputs)
        if a.shape != shape:
            raise ValueError(f"{name}: expected shape {shape_str(shape)}, got {shape_str(a.shape)}")
    if np.may_share_memory(out[0], out[1]):
        raise ValueError("out: expected indices and counts that do not overlap, got overlapping "
                         "arrays")
    return out[0], out[1]


def _same(got: int, want: int, name: str, what: str, ref: str) -> None:
    if got != want:
        raise ValueError(f"{name}: expected {what} {want} (as {ref}), got {got}")


def _query_points(xyz, centers) -> Tuple[np.ndarray, np.ndarray]:
    xyz = _coords(xyz, "xyz", (2, 3), "N")
    centers = _coords(centers, "centers", (xyz.ndim,), "M")
    if xyz.ndim == 3:
        _same(centers.shape[0], xyz.shape[0], "centers", "batch size", "xyz")
    return xyz, centers


def _radii(radius, min_radius, prefix: str) -> Tuple[float, float]:
    """(r_out, r_in) of one ball / shell, r_in < r_out in float32 (the kernel compares them so)."""
    r_out = check_float(radius, f"{prefix}radius", low=0.0, high=_F32_MAX)
    r_in = check_float(min_radius, f"{prefix}min_radius", low=0.0, high=_F32_MAX)
    if not np.float32(r_in) < np.float32(r_out):
        raise ValueError(
            f"{prefix}min_radius: expected a number < radius ({r_out}) in float32, got {r_in}"
        )
    return r_out, r_in


def ball_query(
    xyz, centers, radius: float, num_neighbors: int, min_radius: float = 0.0, out=None
) -> Tuple[np.ndarray, np.ndarray]:
    """Exact ball / shell query: the first `num_neighbors` hits of each centre in index order.

    Parameters
    ----------
    xyz : (N, 3) or (B, N, 3) float32
        Source points (converted to float32; must be finite).
    centers : (M, 3) or (B, M, 3) float32
        Query centres (same rank and batch size as `xyz`; any positions).
    radius : float
        Outer radius r_out > min_radius (strict: a point at exactly r_out is excluded).
    num_neighbors : int
        K, slots per centre, ``1 <= K <= 65536`` (``MAX_NEIGHBORS``).
    min_radius : float
        Inner radius r_in >= 0 (inclusive), 0 for a ball.
    out : (indices, counts), optional
        int64 buffers of the result shapes to write into (and return); reusing them across frames
        saves the page faults of fresh outputs.

    Returns
    -------
    indices : (M, K) or (B, M, K) int64
        Hits j with ``r_in² <= d² < r_out²`` (float32 ``(dx*dx + dy*dy) + dz*dz``, d = xyz[j] -
        centre, radii squared in float32), the first K in index order, the row padded by repeating
        the hits cyclically; all zeros for an empty group.
    counts : (M,) or (B, M) int64
        Number of real hits kept (0..K).
    """
    xyz, centers = _query_points(xyz, centers)
    r_out, r_in = _radii(radius, min_radius, "")
    k = check_int(num_neighbors, "num_neighbors", low=1, high=MAX_NEIGHBORS)
    buf = _index_out(out, centers.shape[:-1] + (k,), centers.shape[:-1], xyz, centers)
    if xyz.ndim == 2:
        bi, bc = (None, None) if buf is None else (buf[0][None], buf[1][None])
        idx, cnt = _ext.ball_query(xyz[None], centers[None], r_out, r_in, k, bi, bc)
        return (idx[0], cnt[0]) if buf is None else buf
    bi, bc = (None, None) if buf is None else buf
    return _ext.ball_query(xyz, centers, r_out, r_in, k, bi, bc)


_MAX_BALLS = 8


def ball_query_multi(xyz, centers, balls, out=None) -> List[Tuple[np.ndarray, np.ndarray]]:
    """Several balls / shells around the same centres in one pass (e.g. the shells of an SA layer).

    One grid with cells of the largest radius and one scan of the candidates serve every ball; each
    result equals :func:`ball_query` with that ball's arguments, element for element.

    Parameters
    ----------
    xyz : (N, 3) or (B, N, 3) float32
    centers : (M, 3) or (B, M, 3) float32
    balls : sequence of (radius, num_neighbors) or (radius, num_neighbors, min_radius)
        1 to 8 balls, e.g. ``[(0.2, 32), (0.4, 32, 0.2), (0.8, 64, 0.4)]`` for SA1's shells.
    out : list of (indices, counts), optional
        One pair of int64 buffers per ball, as for :func:`ball_query`.

    Returns
    -------
    list of (indices (M, K_i) or (B, M, K_i) int64, counts (M,) or (B, M) int64), one per ball.
    """
    xyz, centers = _query_points(xyz, centers)
    try:
        specs = list(balls)
    except TypeError as e:
        raise TypeError(f"balls: expected a sequence of (radius, num_neighbors[, min_radius]), "
                        f"got {type(balls).__name__}") from e
    if not 1 <= len(specs) <= _MAX_BALLS:
        raise ValueError(f"balls: expected 1 to {_MAX_BALLS} balls, got {len(specs)}")
    radii, inner, ks = [], [], []
    for i, spec in enumerate(specs):
        if not isinstance(spec, (tuple, list)) or len(spec) not in (2, 3):
            raise TypeError(f"balls[{i}]: expected (radius, num_neighbors[, min_radius]), got {spec!r}")
        r_out, r_in = _radii(spec[0], spec[2] if len(spec) == 3 else 0.0, f"balls[{i}] ")
        k = check_int(spec[1], f"balls[{i}] num_neighbors", low=1, high=MAX_NEIGHBORS)
        radii.append(r_out)
        inner.append(r_in)
        ks.append(k)
    bufs = None
    if out is not None:
        if not isinstance(out, (list, tuple)) or len(out) != len(ks):
            raise TypeError(f"out: expected a list of {len(ks)} (indices, counts) pairs, got "
                            f"{type(out).__name__}")
        bufs = [_index_out(o, centers.shape[:-1] + (k,), centers.shape[:-1], xyz, centers)
                for o, k in zip(out, ks)]
        flat = [a for pair in bufs for a in pair]
        if any(np.may_share_memory(a, b) for i, a in enumerate(flat) for b in flat[i + 1:]):
            raise ValueError("out: expected buffers that do not overlap each other, got "
                             "overlapping buffers")
    lead = (lambda a: a[None]) if xyz.ndim == 2 else (lambda a: a)
    bi = None if bufs is None else [lead(p[0]) for p in bufs]
    bc = None if bufs is None else [lead(p[1]) for p in bufs]
    res = _ext.ball_query_multi(lead(xyz), lead(centers), radii, inner, ks, bi, bc)
    if bufs is not None:
        return [tuple(p) for p in bufs]
    return [(idx[0], cnt[0]) for idx, cnt in res] if xyz.ndim == 2 else list(res)


def _group_args(xyz, features, centers, indices):
    xyz = _coords(xyz, "xyz", (2, 3), "N")
    nd = xyz.ndim
    centers = _coords(centers, "centers", (nd,), "M")
    indices = _ints(indices, "indices", nd, "(M, K)" if nd == 2 else "(B, M, K)")
    if features is None:
        features = np.zeros(xyz.shape[:-1] + (0,), dtype=np.float32)
    else:
        features = _channels(features, "features", nd, "N")
    if nd == 2:
        xyz, centers, indices, features = xyz[None], centers[None], indices[None], features[None]
    b, n = xyz.shape[:2]
    _same(features.shape[0], b, "features", "batch size", "xyz")
    _same(features.shape[1], n, "features", "point count N", "xyz")
    _same(centers.shape[0], b, "centers", "batch size", "xyz")
    _same(indices.shape[0], b, "indices", "batch size", "xyz")
    _same(indices.shape[1], centers.shape[1], "indices", "centre count M", "centers")
    return nd == 3, xyz, features, centers, indices


def _counts(counts, indices: np.ndarray, batched: bool) -> np.ndarray:
    exp = "(B, M)" if batched else "(M,)"
    counts = _ints(counts, "counts", 2 if batched else 1, exp)
    if not batched:
        counts = counts[None]
    if counts.shape != indices.shape[:2]:
        want = indices.shape[:2] if batched else indices.shape[1:2]
        got = counts.shape if batched else counts.shape[1:]
        raise ValueError(f"counts: expected shape {shape_str(want)} (as indices), got {shape_str(got)}")
    return counts


def group_points(xyz, features: Optional[np.ndarray], centers, indices) -> np.ndarray:
    """Padded grouping for the per-neighbour MLPs.

    Parameters
    ----------
    xyz : (N, 3) or (B, N, 3) float32
    features : (N, C) or (B, N, C) float32, or None (C = 0)
    centers : (M, 3) or (B, M, 3) float32
    indices : (M, K) or (B, M, K) integer, values in [0, N) (e.g. from :func:`ball_query`)

    Returns
    -------
    (M, K, 3 + C) or (B, M, K, 3 + C) float32
        ``[xyz[j] - centre, features[j]]`` for every slot j = indices[m, k], padding included.
    """
    batched, xyz, features, centers, indices = _group_args(xyz, features, centers, indices)
    out = _ext.group_points(xyz, features, centers, indices)
    return out if batched else out[0]


def group_points_ragged(
    xyz, features: Optional[np.ndarray], centers, indices, counts, out: Optional[np.ndarray] = None
) -> Tuple[np.ndarray, np.ndarray]:
    """Unique-neighbour grouping (DESIGN §7.1): only the `counts[m]` real hits of each centre.

    Parameters
    ----------
    xyz, features, centers, indices :
        As for :func:`group_points`.
    counts : (M,) or (B, M) integer, values in [0, K]
    out : (T, 3 + C) float32, optional
        Buffer to write the rows into (returned as `rows`), T = sum(counts).

    Returns
    -------
    rows : (T, 3 + C) float32
        T = sum(counts); the rows of centre m are ``rows[offsets[m]:offsets[m + 1]]``, in the
        order of ``indices[m, :counts[m]]``.
    offsets : (M + 1,) or (B * M + 1,) int64
        Exclusive prefix sum of counts (cloud-major for a batch).
    """
    batched, xyz, features, centers, indices = _group_args(xyz, features, centers, indices)
    counts = _counts(counts, indices, batched)
    out = _out(out, xyz, features, centers)
    return _ext.group_points_ragged(xyz, features, centers, indices, counts, out)


def group_ragged_hoisted(
    point_terms, center_terms, indices, counts, out: Optional[np.ndarray] = None
) -> Tuple[np.ndarray, np.ndarray]:
    """Gather-and-subtract of the hoisted first MLP layer (DESIGN §7.3).

    The runtime computes ``W_x·p_j + W_f·f_j`` once per source point and ``W_x·c`` once per centre;
    this op forms the ragged first-layer rows ``point_terms[j] - center_terms[m]``.

    Parameters
    ----------
    point_terms : (N, C) or (B, N, C) float32
    center_terms : (M, C) or (B, M, C) float32
    indices : (M, K) or (B, M, K) integer, values in [0, N)
    counts : (M,) or (B, M) integer, values in [0, K]
    out : (T, C) float32, optional
        Buffer to write the rows into (returned as `rows`), T = sum(counts).

    Returns
    -------
    rows : (T, C) float32
    offsets : (M + 1,) or (B * M + 1,) int64
    """
    point_terms = as_array(
        point_terms, "point_terms", np.float32, ndims=(2, 3), expected="(N, C) or (B, N, C)",
        finite=False,
    )
    nd = point_terms.ndim
    center_terms = _channels(center_terms, "center_terms", nd, "M")
    indices = _ints(indices, "indices", nd, "(M, K)" if nd == 2 else "(B, M, K)")
    if nd == 2:
        point_terms, center_terms, indices = point_terms[None], center_terms[None], indices[None]
    _same(center_terms.shape[0], point_terms.shape[0], "center_terms", "batch size", "point_terms")
    _same(center_terms.shape[2], point_terms.shape[2], "center_terms", "channel count C",
          "point_terms")
    _same(indices.shape[0], point_terms.shape[0], "indices", "batch size", "point_terms")
    _same(indices.shape[1], center_terms.shape[1], "indices", "centre count M", "center_terms")
    counts = _counts(counts, indices, nd == 3)
    out = _out(out, point_terms, center_terms)
    return _ext.group_ragged_hoisted(point_terms, center_terms, indices, counts, out)


def segment_max(values, offsets, out: Optional[np.ndarray] = None) -> np.ndarray:
    """Max over ragged segments; an empty segment gives 0 (the official zeroing of empty groups).

    Parameters
    ----------
    values : (T, C) float32
        Rows, e.g. the per-neighbour MLP outputs of :func:`group_points_ragged` rows; NaN
        propagates.
    offsets : (S + 1,) integer
        0 first, non-decreasing, T last.
    out : (S, C) float32, optional
        Buffer to write the result into (and return).

    Returns
    -------
    (S, C) float32
    """
    values = as_array(values, "values", np.float32, ndims=(2,), expected="(T, C)", finite=False)
    offsets = _ints(offsets, "offsets", 1, "(S + 1,)")
    if offsets.shape[0] < 1:
        raise ValueError("offsets: expected shape (S + 1,) with S >= 0, got (0,)")
    return _ext.segment_max(values, offsets, _out(out, values))
