"""Plain-numpy reference implementations of the ops: slow, simple, and the definition of "exact".

Point ops. Each function mirrors one op of :mod:`det6d_rt.ops` for a single cloud (no batch axis)
and follows DESIGN.md §4 literally, in float32 where the official CUDA kernels compute in float32:

* squared distance = ``(dx*dx + dy*dy) + dz*dz`` rounded after every operation (no FMA), with
  ``d = neighbour - centre``; radii are squared in float32 (``float32(r) * float32(r)``);
* arg-max ties go to the lowest index (``np.argmax`` semantics);
* ball / shell query accepts ``r_in² <= d² < r_out²``, keeps the first ``k`` hits in index order, pads
  cyclically with the hits, and gives all-zero indices with count 0 for an empty group.

Rotated BEV rectangles (:func:`bev_intersection_areas`, :func:`bev_iou`, :func:`nms_bev`): exact
float64 polygon clipping (Sutherland–Hodgman) of the footprints (x, y, dx, dy, rz); the greedy NMS
visits boxes by descending score (stable) and drops a box whose BEV IoU with a kept box is > thr.
With exact IoUs it keeps case A's official lists (the compiled ``ops.nms`` is checked against it).

Tests and benchmarks compare the C++ ops against these element for element. They are shipped in the
package (numpy only) so that tests need no path tricks, as pytorch3d ships its naive FPS.
"""

from __future__ import annotations

from typing import Tuple

import numpy as np

__all__ = [
    "squared_distances",
    "furthest_point_sample",
    "weighted_furthest_point_sample",
    "feature_furthest_point_sample",
    "ball_query",
    "group_points",
    "group_points_ragged",
    "segment_max",
    "group_ragged_hoisted",
    "bev_rectangle",
    "clip_convex_polygon",
    "polygon_area",
    "bev_intersection_areas",
    "bev_iou",
    "nms_bev",
]

_F32 = np.float32
_INIT_DIST = _F32(1e10)  # initial min-distance of every point, as in the official kernels
_MIN_WEIGHT = 1e-12  # S-FPS floor on the weights (a double constant in the official kernel)


def squared_distances(xyz: np.ndarray, center: np.ndarray) -> np.ndarray:
    """(N,) float32 squared distances of every row of `xyz` to `center`, evaluated left to right."""
    xyz = np.asarray(xyz, dtype=_F32)
    c = np.asarray(center, dtype=_F32)
    dx = xyz[:, 0] - c[0]
    dy = xyz[:, 1] - c[1]
    dz = xyz[:, 2] - c[2]
    return (dx * dx + dy * dy) + dz * dz


def furthest_point_sample(xyz: np.ndarray, num_samples: int) -> np.ndarray:
    """D-FPS: first pick 0; then argmax of the min squared distance to the picked set. (M,) int64."""
    xyz = np.asarray(xyz, dtype=_F32)
    n = xyz.shape[0]
    out = np.zeros(num_samples, dtype=np.int64)
    temp = np.full(n, _INIT_DIST, dtype=_F32)
    last = 0
    for i in range(1, num_samples):
        temp = np.minimum(temp, squared_distances(xyz, xyz[last]))
        last = int(np.argmax(temp))
        out[i] = last
    return out


def weighted_furthest_point_sample(xyz: np.ndarray, weights: np.ndarray, num_samples: int) -> np.ndarray:
    """S-FPS: first pick argmax(w); then argmax(min_sq_dist * max(w, 1e-12)). (M,) int64.

    The product is formed in float64 and rounded to float32, as CUDA's ``max(float, double)`` overload
    does in the official kernel (identical to a float32 product whenever w >= 1e-12).
    """
    xyz = np.asarray(xyz, dtype=_F32)
    w = np.maximum(np.asarray(weights, dtype=_F32).astype(np.float64), _MIN_WEIGHT)
    n = xyz.shape[0]
    out = np.zeros(num_samples, dtype=np.int64)
    temp = np.full(n, _INIT_DIST, dtype=_F32)
    last = int(np.argmax(np.asarray(weights, dtype=_F32)))
    out[0] = last
    for i in range(1, num_samples):
        temp = np.minimum(temp, squared_distances(xyz, xyz[last]))
        score = (temp.astype(np.float64) * w).astype(_F32)
        last = int(np.argmax(score))
        out[i] = last
    return out


def feature_furthest_point_sample(
    xyz: np.ndarray, features: np.ndarray, num_samples: int, gamma: float = 1.0
) -> np.ndarray:
    """F-FPS: distance = ||dxyz|| + gamma * ||dfeature|| (Euclidean, float32); first pick 0. (M,) int64.

    Feature squared distances are summed channel by channel in order, then square-rooted.
    """
    xyz = np.asarray(xyz, dtype=_F32)
    f = np.asarray(features, dtype=_F32)
    g = _F32(gamma)
    n = xyz.shape[0]
    out = np.zeros(num_samples, dtype=np.int64)
    temp = np.full(n, _INIT_DIST, dtype=_F32)
    last = 0
    for i in range(1, num_samples):
        d_xyz = np.sqrt(squared_distances(xyz, xyz[last]))
        acc = np.zeros(n, dtype=_F32)
        for c in range(f.shape[1]):
            d = f[:, c] - f[last, c]
            acc = acc + d * d
        dist = d_xyz + g * np.sqrt(acc)
        temp = np.minimum(temp, dist)
        last = int(np.argmax(temp))
        out[i] = last
    return out


def ball_query(
    xyz: np.ndarray, centers: np.ndarray, radius: float, num_neighbors: int, min_radius: float = 0.0
) -> Tuple[np.ndarray, np.ndarray]:
    """Ball / shell query. Returns (indices (M, K) int64, counts (M,) int64).

    Scans the source points in index order and accepts ``min_radius² <= d² < radius²``; keeps the first
    K hits, pads the rest of the row by repeating the hits cyclically (h0, h1, ..., h0, h1, ...);
    an empty group is all zeros with count 0.
    """
    xyz = np.asarray(xyz, dtype=_F32)
    centers = np.asarray(centers, dtype=_F32)
    r2_out = _F32(radius) * _F32(radius)
    r2_in = _F32(min_radius) * _F32(min_radius)
    m = centers.shape[0]
    idx = np.zeros((m, num_neighbors), dtype=np.int64)
    cnt = np.zeros(m, dtype=np.int64)
    for i in range(m):
        d2 = squared_distances(xyz, centers[i])
        hits = np.flatnonzero((d2 >= r2_in) & (d2 < r2_out))[:num_neighbors]
        cnt[i] = hits.size
        if hits.size:
            idx[i] = hits[np.arange(num_neighbors) % hits.size]
    return idx, cnt


def group_points(
    xyz: np.ndarray, features, centers: np.ndarray, indices: np.ndarray
) -> np.ndarray:
    """Padded grouping: (M, K, 3 + C) float32 rows ``[xyz[j] - center, features[j]]`` for j = indices[m, k].

    `features` may be None (then C = 0). Empty groups hold the rows of index 0, as the official grouping
    does; the MLP output of those groups is zeroed by the caller (counts == 0).
    """
    xyz = np.asarray(xyz, dtype=_F32)
    centers = np.asarray(centers, dtype=_F32)
    m, k = indices.shape
    c = 0 if features is None else np.asarray(features).shape[1]
    out = np.zeros((m, k, 3 + c), dtype=_F32)
    for i in range(m):
        for j in range(k):
            p = indices[i, j]
            out[i, j, :3] = xyz[p] - centers[i]
            if c:
                out[i, j, 3:] = features[p]
    return out


def group_points_ragged(
    xyz: np.ndarray, features, centers: np.ndarray, indices: np.ndarray, counts: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """Unique-neighbour grouping (DESIGN §7.1): only the `counts[m]` real hits of each group.

    Returns (rows (T, 3 + C) float32, offsets (M + 1,) int64) with T = sum(counts); the rows of centre m
    are ``rows[offsets[m]:offsets[m + 1]]`` in the order of `indices[m]`.
    """
    xyz = np.asarray(xyz, dtype=_F32)
    centers = np.asarray(centers, dtype=_F32)
    m = indices.shape[0]
    c = 0 if features is None else np.asarray(features).shape[1]
    offsets = np.zeros(m + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(counts)
    rows = np.zeros((int(offsets[-1]), 3 + c), dtype=_F32)
    t = 0
    for i in range(m):
        for j in range(int(counts[i])):
            p = indices[i, j]
            rows[t, :3] = xyz[p] - centers[i]
            if c:
                rows[t, 3:] = features[p]
            t += 1
    return rows, offsets


def segment_max(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """(M, C) max over each segment ``values[offsets[m]:offsets[m+1]]``; an empty segment gives 0."""
    values = np.asarray(values)
    m = offsets.shape[0] - 1
    out = np.zeros((m, values.shape[1]), dtype=values.dtype)
    for i in range(m):
        if offsets[i + 1] > offsets[i]:
            out[i] = values[offsets[i] : offsets[i + 1]].max(axis=0)
    return out


def group_ragged_hoisted(
    point_terms: np.ndarray, center_terms: np.ndarray, indices: np.ndarray, counts: np.ndarray
) -> Tuple[np.ndarray, np.ndarray]:
    """First-layer hoisting (DESIGN §7.3): ragged rows ``point_terms[j] - center_terms[m]``.

    For the `counts[m]` real hits j = indices[m, :counts[m]] of each centre, in that order. Returns
    (rows (T, C) float32, offsets (M + 1,) int64) laid out as in :func:`group_points_ragged`.
    """
    point_terms = np.asarray(point_terms, dtype=_F32)
    center_terms = np.asarray(center_terms, dtype=_F32)
    m = indices.shape[0]
    offsets = np.zeros(m + 1, dtype=np.int64)
    offsets[1:] = np.cumsum(counts)
    rows = np.zeros((int(offsets[-1]), point_terms.shape[1]), dtype=_F32)
    t = 0
    for i in range(m):
        for j in range(int(counts[i])):
            rows[t] = point_terms[indices[i, j]] - center_terms[i]
            t += 1
    return rows, offsets


# ---- rotated BEV rectangles ------------------------------------------------------------------


def bev_rectangle(rect) -> np.ndarray:
    """(4, 2) float64 counter-clockwise corners of the rectangle ``(cx, cy, length, width, angle)``.

    Length runs along the rotated x axis, width along the rotated y axis (angle counter-clockwise).
    """
    x, y, dx, dy, rz = (float(v) for v in rect[:5])
    c, s = np.cos(rz), np.sin(rz)
    local = np.array([[0.5, 0.5], [-0.5, 0.5], [-0.5, -0.5], [0.5, -0.5]]) * (dx, dy)
    return local @ np.array([[c, s], [-s, c]]) + (x, y)


def clip_convex_polygon(subject: np.ndarray, clipper: np.ndarray) -> np.ndarray:
    """Sutherland–Hodgman: the part of convex polygon `subject` (P, 2) inside convex CCW `clipper`.

    A point on a clipping edge counts as inside. Returns (Q, 2); Q < 3 means no area.
    """
    out = subject
    n = len(clipper)
    for i in range(n):
        if len(out) == 0:
            break
        a, b = clipper[i], clipper[(i + 1) % n]
        e = b - a
        side = e[0] * (out[:, 1] - a[1]) - e[1] * (out[:, 0] - a[0])  # >= 0: inside (left of a→b)
        new = []
        m = len(out)
        for j in range(m):
            p, q = out[j], out[(j + 1) % m]
            sp, sq = side[j], side[(j + 1) % m]
            if sp >= 0:
                new.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                new.append(p + t * (q - p))
        out = np.array(new) if new else np.zeros((0, 2))
    return out


def polygon_area(poly: np.ndarray) -> float:
    """Area of a simple polygon (P, 2) by the shoelace formula; 0 for fewer than 3 vertices."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def bev_intersection_areas(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) float64 intersection areas of rectangles (N, 5) and (M, 5) ``cx, cy, l, w, angle``."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 5)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 5)
    ra = [bev_rectangle(r) for r in a]
    rb = [bev_rectangle(r) for r in b]
    out = np.zeros((len(a), len(b)))
    for i, p in enumerate(ra):
        for j, q in enumerate(rb):
            out[i, j] = polygon_area(clip_convex_polygon(p, q))
    return out


def bev_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Exact float64 BEV IoU of two boxes (rows ``x, y, z, dx, dy, dz, rz, ...``; z, dz unused)."""
    ra, rb = bev_rectangle(a[[0, 1, 3, 4, 6]]), bev_rectangle(b[[0, 1, 3, 4, 6]])
    inter = polygon_area(clip_convex_polygon(ra, rb))
    union = float(a[3] * a[4]) + float(b[3] * b[4]) - inter
    return inter / max(union, 1e-8)


def nms_bev(boxes: np.ndarray, scores: np.ndarray, thr: float) -> np.ndarray:
    """(K,) int64 rows kept by greedy rotated-BEV NMS, in descending score order (stable ties).

    `boxes` (N, >= 7); a box is dropped when its :func:`bev_iou` with a kept box is > `thr`.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    # circumscribed-circle test: boxes whose circles do not meet cannot overlap
    radius = 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])
    suppressed = np.zeros(len(boxes), dtype=bool)
    keep = []
    for pos, i in enumerate(order):
        if suppressed[i]:
            continue
        keep.append(int(i))
        rest = order[pos + 1 :]
        rest = rest[~suppressed[rest]]
        dist = np.hypot(boxes[rest, 0] - boxes[i, 0], boxes[rest, 1] - boxes[i, 1])
        near = rest[dist < radius[rest] + radius[i]]
        for j in near:
            if bev_iou(boxes[i], boxes[j]) > thr:
                suppressed[j] = True
    return np.asarray(keep, dtype=np.int64)
