"""Pairwise overlap measures of the KITTI evaluation, computed on camera-frame annos.

All functions take camera-frame boxes as the evaluator stores them (rows of an anno, see
:mod:`det6d_rt.data.kitti`): ``location`` (bottom-face centre, rectified camera frame, y down),
``dimensions`` (l, h, w), ``rotation_y`` and, for the full-pose measures, ``pitch`` / ``roll``.

Frames. The official kitti-object-eval treats a camera box as a box in the camera frame (yaw about
the camera y axis, height along -y). We do the same through one fixed proper rotation of the
rectified camera frame onto LiDAR-style axes ("pseudo-LiDAR", x = z_cam, y = -x_cam, z = -y_cam) —
no calibration needed, and the 9-DoF boxes built there reduce exactly to the official 7-DoF boxes
when pitch = roll = 0.

Which IoU code runs. Rotated BEV overlaps use the compiled ``ops.iou_bev`` and the full-pose 3D IoU
the compiled ``ops.iou_3d``; :func:`det6d_rt.reference.bev_intersection_areas` (exact numpy polygon
clipping) is the reference the BEV path is tested against.
"""

from __future__ import annotations

import numpy as np

from .. import ops, reference
from ..boxes import rotation_matrices

__all__ = [
    "image_box_overlap",
    "camera_to_pseudo_lidar",
    "bev_overlap",
    "official_3d_overlap",
    "center_distance_score",
    "full_pose_3d_overlap",
    "aligned_box_iou",
    "score_from_distance",
]

_CAM_TO_PSEUDO = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def image_box_overlap(boxes: np.ndarray, query: np.ndarray, criterion: int = -1) -> np.ndarray:
    """(N, M) overlap of 2D boxes (N, 4) and (M, 4) ``left, top, right, bottom``.

    criterion -1: IoU; 0: intersection / area of ``boxes`` (the DontCare rule); 1: intersection /
    area of ``query``. Widths are ``right - left`` (no +1 pixel), as in the python
    kitti-object-eval.
    """
    a = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    b = np.asarray(query, dtype=np.float64).reshape(-1, 4)
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    if criterion == -1:
        union = area_a[:, None] + area_b[None, :] - inter
    elif criterion == 0:
        union = np.broadcast_to(area_a[:, None], inter.shape)
    elif criterion == 1:
        union = np.broadcast_to(area_b[None, :], inter.shape)
    else:
        raise ValueError(f"criterion: expected -1, 0 or 1, got {criterion}")
    out = np.zeros_like(inter)
    np.divide(inter, union, out=out, where=inter > 0)
    return out


def camera_to_pseudo_lidar(location, dimensions, rotation_y, pitch=None, roll=None) -> np.ndarray:
    """Camera boxes → (N, 9) boxes ``[x, y, z, dx, dy, dz, rz, ry, rx]`` in the pseudo-LiDAR frame.

    The bottom-face centre is moved up along the box's own up axis, as :mod:`det6d_rt.boxes` does.
    """
    loc = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(dimensions, dtype=np.float64).reshape(-1, 3)
    n = loc.shape[0]
    rot_y = np.asarray(rotation_y, dtype=np.float64).reshape(n)
    ry = np.zeros(n) if pitch is None else np.asarray(pitch, dtype=np.float64).reshape(n)
    rx = np.zeros(n) if roll is None else np.asarray(roll, dtype=np.float64).reshape(n)
    rz = -rot_y - np.pi / 2
    l, h, w = dims[:, 0], dims[:, 1], dims[:, 2]
    up = rotation_matrices(rz, ry, rx)[:, :, 2] if n else np.zeros((0, 3))
    centre = loc @ _CAM_TO_PSEUDO.T + up * (h[:, None] / 2)
    return np.concatenate([centre, np.stack([l, w, h, rz, ry, rx], axis=1)], axis=1)


def _bev_inter(a9: np.ndarray, b9: np.ndarray, use_ops: bool = True) -> np.ndarray:
    """(N, M) BEV intersection areas of pseudo-LiDAR boxes (yaw only); ``use_ops=False``: the
    numpy reference (tests and benchmarks compare the two)."""
    if not use_ops:
        return reference.bev_intersection_areas(a9[:, [0, 1, 3, 4, 6]], b9[:, [0, 1, 3, 4, 6]])
    if len(a9) == 0 or len(b9) == 0:
        return np.zeros((len(a9), len(b9)))
    iou = np.asarray(
        ops.iou_bev(np.ascontiguousarray(a9[:, :7]), np.ascontiguousarray(b9[:, :7])),
        dtype=np.float64,
    )
    area_a = a9[:, 3] * a9[:, 4]
    area_b = b9[:, 3] * b9[:, 4]
    # iou = I / (A + B - I)  ⇒  I = iou (A + B) / (1 + iou)
    return iou * (area_a[:, None] + area_b[None, :]) / (1.0 + iou)


def _pseudo(anno: dict, full_pose: bool = False) -> np.ndarray:
    return camera_to_pseudo_lidar(
        anno["location"],
        anno["dimensions"],
        anno["rotation_y"],
        anno.get("pitch") if full_pose else None,
        anno.get("roll") if full_pose else None,
    )


def bev_overlap(gt: dict, dt: dict) -> np.ndarray:
    """(G, D) rotated BEV IoU over (x, z, l, w, rotation_y): the official metric 1."""
    a, b = _pseudo(gt), _pseudo(dt)
    inter = _bev_inter(a, b)
    union = (a[:, 3] * a[:, 4])[:, None] + (b[:, 3] * b[:, 4])[None, :] - inter
    out = np.zeros_like(inter)
    np.divide(inter, union, out=out, where=inter > 0)
    return out


def official_3d_overlap(gt: dict, dt: dict) -> np.ndarray:
    """(G, D) 7-DoF 3D IoU, the official metric 2: BEV intersection × overlap of [y - h, y].

    Camera y points down, so a box spans [y - h, y] above its bottom-face centre.
    """
    a, b = _pseudo(gt), _pseudo(dt)
    inter = _bev_inter(a, b)
    ya, yb = np.asarray(gt["location"])[:, 1], np.asarray(dt["location"])[:, 1]
    ha, hb = np.asarray(gt["dimensions"])[:, 1], np.asarray(dt["dimensions"])[:, 1]
    iw = np.minimum(ya[:, None], yb[None, :]) - np.maximum((ya - ha)[:, None], (yb - hb)[None, :])
    inc = np.where((inter > 0) & (iw > 0), inter * iw, 0.0)
    vol_a = np.prod(np.asarray(gt["dimensions"], dtype=np.float64), axis=1)
    vol_b = np.prod(np.asarray(dt["dimensions"], dtype=np.float64), axis=1)
    union = vol_a[:, None] + vol_b[None, :] - inc
    out = np.zeros_like(inc)
    np.divide(inc, union, out=out, where=inc > 0)
    return out


def score_from_distance(d) -> np.ndarray:
    """The R3DM matching score s = 2 - 2·sigmoid(d) of a centre distance d (metres); s(0) = 1."""
    return 2.0 - 2.0 / (1.0 + np.exp(-np.asarray(d, dtype=np.float64)))


def center_distance_score(gt: dict, dt: dict) -> np.ndarray:
    """(G, D) R3DM score of the distance between camera bottom centres (``location``)."""
    a = np.asarray(gt["location"], dtype=np.float64).reshape(-1, 3)
    b = np.asarray(dt["location"], dtype=np.float64).reshape(-1, 3)
    d = np.linalg.norm(a[:, None] - b[None, :], axis=-1)
    return score_from_distance(d)


def full_pose_3d_overlap(gt: dict, dt: dict) -> np.ndarray:
    """(G, D) exact 3D IoU of the full-pose (9-DoF) boxes, via ``det6d_rt.ops.iou_3d``."""
    a, b = _pseudo(gt, True), _pseudo(dt, True)
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    return np.asarray(
        ops.iou_3d(np.ascontiguousarray(a), np.ascontiguousarray(b)), dtype=np.float64
    )


def aligned_box_iou(dims_a: np.ndarray, dims_b: np.ndarray) -> np.ndarray:
    """(N,) IoU of two boxes with the same centre and orientation, from their dims (N, 3) each."""
    a = np.asarray(dims_a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(dims_b, dtype=np.float64).reshape(-1, 3)
    inter = np.prod(np.minimum(a, b), axis=1)
    return inter / (np.prod(a, axis=1) + np.prod(b, axis=1) - inter)
