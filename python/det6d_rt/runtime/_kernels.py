"""The point / box kernels the Detector calls: thin bindings of the C++ ops.

The Detector's own arrays are always well-formed (float32 C-contiguous, int64 indices), so the hot
path calls ``det6d_rt._ext`` directly where the public :mod:`det6d_rt.ops` wrapper would re-convert
them. Nothing that keeps memory safe is skipped that way: shapes, sizes, index ranges, counts and
offsets are checked in C++ (ValueError naming the argument), and every float value has a defined
outcome there, because network outputs here may be NaN / Inf where ops would refuse them:

* FPS: non-finite ``xyz`` is a ValueError (the Detector's xyz are input points, always finite);
  S-FPS weights NaN count as 0, +Inf as the largest float; F-FPS: a NaN feature distance never
  lowers a temp;
* ball query: a NaN / Inf point is never a hit, a NaN / Inf centre has no hits;
* ``nms_bev``: non-finite boxes or scores are a ValueError (the Detector never passes them). Boxes
  are decoded by the public ``ops.decode_boxes(..., check_finite=False)``: NaN propagates and large
  log sizes give Inf (the Detector drops such boxes and counts them).

Semantics (DESIGN.md §4-§5):

* ``fps(xyz, n, start, end)``, ``sfps(xyz, w, n, start, end)``, ``ffps(xyz, f, n, gamma, start,
end)``
  → (n,) int64 picks from the slice [start, end), as indices into the whole cloud;
* ``ball_query(xyz, centers, r_out, k, r_in)`` → (idx (M, k) int64, cnt (M,) int64);
* ``ball_query_multi(xyz, centers, scales)`` → [(idx, cnt) per scale], one grid scan;
* ``mlp_max(point_terms, center_terms, idx, cnt, packed)`` → (M, C_L): grouping, the scale's MLP
  and the max pool fused (``ops.mlp_max_hoisted``);
* ``center_terms(xyz (M, 3), wx (3, C))`` → (M, C) = (x·wx[0] + y·wx[1]) + z·wx[2];
* ``group_hoisted(point_terms (N, C), center_terms (M, C), idx, cnt)`` →
  (rows (T, C) float32 = point_terms[idx[m, :cnt[m]]] − center_terms[m], offsets (M + 1,) int64);
* ``segment_max(values (T, C), offsets)`` → (M, C), an empty segment gives 0;
* ``nms_bev(boxes (K, 7), scores (K,), thr, pre_max, post_max)`` → kept indices, ranking order.
"""

from __future__ import annotations

from typing import Dict, Tuple

import numpy as np

from .. import _ext

BACKENDS: Dict[str, str] = {}


hardware_threads = _ext.hardware_threads
cpu_isa = _ext.cpu_isa


def fps(xyz, n, start, end):
    return _ext.furthest_point_sample(xyz[None], int(n), int(start), int(end))[0]


def sfps(xyz, w, n, start, end):
    return _ext.weighted_furthest_point_sample(xyz[None], w[None], int(n), int(start), int(end))[0]


def ffps(xyz, f, n, gamma, start, end):
    return _ext.feature_furthest_point_sample(
        xyz[None], f[None], int(n), float(gamma), int(start), int(end)
    )[0]


def ball_query(xyz, centers, r_out, k, r_in) -> Tuple[np.ndarray, np.ndarray]:
    idx, cnt = _ext.ball_query(xyz[None], centers[None], float(r_out), float(r_in), int(k))
    return idx[0], cnt[0]


def ball_query_multi(xyz, centers, scales):
    """All balls / shells of `scales` (the plan's :class:`det6d_rt.config.Scale`: r_in, r_out, k)
    in one grid scan → [(idx (M, k), cnt (M,)), ...]."""
    res = _ext.ball_query_multi(
        xyz[None],
        centers[None],
        [float(sc.r_out) for sc in scales],
        [float(sc.r_in) for sc in scales],
        [int(sc.k) for sc in scales],
    )
    return [(idx[0], cnt[0]) for idx, cnt in res]


def mlp_max(point_terms, center_terms, idx, cnt, packed):
    return _ext.mlp_max_hoisted(point_terms, center_terms, idx, cnt, packed)


def center_terms(xyz, wx):
    return _ext.center_terms(xyz, wx)


def group_hoisted(point_terms, center_terms, idx, cnt):
    return _ext.group_ragged_hoisted(point_terms[None], center_terms[None], idx[None], cnt[None])


def segment_max(values, offsets):
    return _ext.segment_max(values, offsets)


def nms_bev(
    boxes: np.ndarray, scores: np.ndarray, thr: float, pre_max: int = -1, post_max: int = -1
):
    return _ext.nms(
        np.ascontiguousarray(boxes, np.float64),
        np.ascontiguousarray(scores, np.float64),
        float(thr),
        0,
        int(pre_max),
        int(post_max),
    )


for _name in (
    "fps",
    "sfps",
    "ffps",
    "ball_query",
    "ball_query_multi",
    "mlp_max",
    "center_terms",
    "group_hoisted",
    "segment_max",
    "decode",  # ops.decode_boxes, the C++ decoder
    "nms_bev",
):
    BACKENDS[_name] = "c++"
