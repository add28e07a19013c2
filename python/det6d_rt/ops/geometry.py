"""Box geometry ops: corners, rotations, exact rotated BEV / full-pose 3D IoU, NMS, box decoding.

Boxes are ``(N, 9)`` ``[x, y, z, dx, dy, dz, rz, ry, rx]`` or ``(N, 7)`` (pitch = roll = 0), with
R = Rx(rx) · Ry(ry) · Rz(rz) (see :mod:`det6d_rt.boxes` for the conventions and the corner diagram).
Geometry is computed in float64 whatever the input dtype.

Rules shared by the IoU functions and :func:`nms`:

* IoU is exact up to float64 rounding: BEV by convex polygon clipping of the (x, y, dx, dy, rz)
  rectangles, 3D by clipping one box polyhedron by the other's six face planes (any yaw, pitch,
  roll). When both boxes have pitch = roll = 0 exactly, 3D IoU is BEV overlap × height overlap.
* A box with a non-positive dimension that the IoU uses (dx, dy for BEV; dx, dy, dz for 3D) has IoU
  0 with every box, itself included — never NaN.
* NaN / Inf anywhere in a box is a ``ValueError`` naming the row; a wrong width is a ``ValueError``
  with the shape; empty inputs give empty outputs of the right shape.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Optional, Tuple

import numpy as np

from .. import _ext
from ..box_code import BoxCode
from ..config import BoxCoderConfig
from ._validate import as_array, check_float, check_int, shape_str

__all__ = [
    "boxes_to_corners",
    "rotation_matrices",
    "matrix_to_euler",
    "iou_bev",
    "iou_bev_aligned",
    "iou_3d",
    "iou_3d_aligned",
    "nms",
    "decode_boxes",
]

_BOX_SHAPE = "(N, 7) or (N, 9)"


def _boxes(value, name: str) -> np.ndarray:
    if isinstance(value, np.ndarray) and value.ndim == 1 and value.size == 0:
        value = value.reshape(0, 7)
    elif isinstance(value, (list, tuple)) and len(value) == 0:
        value = np.zeros((0, 7))
    arr = as_array(value, name, np.float64, ndims=(2,), expected=_BOX_SHAPE)
    if arr.shape[1] not in (7, 9):
        raise ValueError(f"{name}: expected shape {_BOX_SHAPE}, got {shape_str(arr.shape)}")
    return arr


def boxes_to_corners(boxes) -> np.ndarray:
    """Corners of boxes, OpenPCDet order (diagram in :mod:`det6d_rt.boxes`).

    Parameters
    ----------
    boxes : (N, 7) or (N, 9) float array

    Returns
    -------
    (N, 8, 3) float64 (float32 if `boxes` is float32)
    """
    out = _ext.boxes_to_corners(_boxes(boxes, "boxes"))
    return out.astype(np.float32) if getattr(boxes, "dtype", None) == np.float32 else out


def rotation_matrices(boxes) -> np.ndarray:
    """Rotation matrices R = Rx(rx) · Ry(ry) · Rz(rz) of boxes (N, 7 | 9) → (N, 3, 3) float64."""
    return _ext.box_rotation_matrices(_boxes(boxes, "boxes"))


def matrix_to_euler(matrices) -> np.ndarray:
    """Inverse of :func:`rotation_matrices`: (N, 3, 3) → (N, 3) float64 angles (rz, ry, rx).

    ry is in [-π/2, π/2], rz and rx in (-π, π]. At gimbal lock (|cos ry| < 1e-6) rx = 0 and the
    whole rotation about z is reported as rz.
    """
    m = as_array(matrices, "matrices", np.float64, ndims=(3,), expected="(N, 3, 3)")
    if m.shape[1:] != (3, 3):
        raise ValueError(f"matrices: expected shape (N, 3, 3), got {shape_str(m.shape)}")
    return _ext.matrix_to_euler(m)


def iou_bev(boxes_a, boxes_b) -> np.ndarray:
    """Rotated bird's-eye-view IoU of every pair, from (x, y, dx, dy, rz).

    Parameters
    ----------
    boxes_a : (N, 7) or (N, 9) float array
    boxes_b : (M, 7) or (M, 9) float array

    Returns
    -------
    (N, M) float64 in [0, 1]
    """
    return _ext.iou_bev(_boxes(boxes_a, "boxes_a"), _boxes(boxes_b, "boxes_b"))


def _aligned(a, b) -> Tuple[np.ndarray, np.ndarray]:
    a = _boxes(a, "boxes_a")
    b = _boxes(b, "boxes_b")
    if a.shape[0] != b.shape[0]:
        raise ValueError(
            f"boxes_b: expected {a.shape[0]} rows (as boxes_a), got {shape_str(b.shape)}"
        )
    return a, b


def iou_bev_aligned(boxes_a, boxes_b) -> np.ndarray:
    """Rotated BEV IoU of row pairs: (N, 7 | 9), (N, 7 | 9) → (N,) float64."""
    return _ext.iou_bev_aligned(*_aligned(boxes_a, boxes_b))


def iou_3d(boxes_a, boxes_b) -> np.ndarray:
    """Exact 3D IoU of every pair of full-pose boxes (any yaw, pitch, roll).

    Parameters
    ----------
    boxes_a : (N, 7) or (N, 9) float array
    boxes_b : (M, 7) or (M, 9) float array

    Returns
    -------
    (N, M) float64 in [0, 1]. Equal to BEV overlap × height overlap / union when pitch = roll = 0.
    """
    return _ext.iou_3d(_boxes(boxes_a, "boxes_a"), _boxes(boxes_b, "boxes_b"))


def iou_3d_aligned(boxes_a, boxes_b) -> np.ndarray:
    """Exact 3D IoU of row pairs: (N, 7 | 9), (N, 7 | 9) → (N,) float64."""
    return _ext.iou_3d_aligned(*_aligned(boxes_a, boxes_b))


_NMS_KINDS = {"bev": 0, "3d": 1}


def nms(
    boxes,
    scores,
    iou_threshold: float,
    kind: str = "bev",
    pre_max_size: Optional[int] = None,
    post_max_size: Optional[int] = None,
) -> np.ndarray:
    """Greedy non-maximum suppression, the official De6D / OpenPCDet rule.

    Boxes are ranked by descending score, equal scores by ascending index (stable). Only the first
    `pre_max_size` ranked boxes take part. Walking the ranking, a box is kept unless its IoU with an
    already kept box is **strictly greater** than `iou_threshold` (OpenPCDet's ``nms_gpu``; note
    that mmcv's ``nms_rotated`` / ``nms3d`` suppress at IoU >= threshold). At most `post_max_size`
    boxes are kept. IoU is :func:`iou_bev` (``kind="bev"``, the official post-processing) or
    :func:`iou_3d` (``kind="3d"``), exactly the values those functions return. The official CUDA
    kernel's corner test has a MARGIN = 1e-2 artefact; this IoU is exact (the official case A keep
    lists are the same). Boxes with a non-positive dimension never suppress and are never
    suppressed (their IoU is 0). Score thresholding is the caller's (``scores >= thresh``).

    Parameters
    ----------
    boxes : (N, 7) or (N, 9) float array
    scores : (N,) float array, finite
    iou_threshold : float in [0, 1]
    kind : "bev" or "3d"
    pre_max_size, post_max_size : int >= 0 or None (no limit); any value >= N means no limit

    Returns
    -------
    (K,) int64 indices into `boxes`, in descending score order.
    """
    b = _boxes(boxes, "boxes")
    s = as_array(scores, "scores", np.float64, ndims=(1,), expected="(N,)")
    if s.shape[0] != b.shape[0]:
        raise ValueError(
            f"scores: expected shape ({b.shape[0]},) (one per box), got {shape_str(s.shape)}"
        )
    thr = check_float(iou_threshold, "iou_threshold", low=0.0, high=1.0)
    if kind not in _NMS_KINDS:
        raise ValueError(f"kind: expected 'bev' or '3d', got {kind!r}")
    # A limit >= N is no limit: clamp to N so that any Python int fits the kernel's int64.
    n = b.shape[0]
    pre = -1 if pre_max_size is None else min(check_int(pre_max_size, "pre_max_size", low=0), n)
    post = -1 if post_max_size is None else min(check_int(post_max_size, "post_max_size", low=0), n)
    return _ext.nms(b, s, thr, _NMS_KINDS[kind], pre, post)


@lru_cache(maxsize=32)
def _coder_args(code: BoxCode) -> tuple:
    return code.cpp_args()


_DEFAULT_CODE = BoxCode()


def decode_boxes(codes, points, config=None, *, check_finite: bool = True) -> np.ndarray:
    """Decode the Det6D point-wise box code (layout in :mod:`det6d_rt.box_coder`).

    Parameters
    ----------
    codes : (n, code_size) float array (32 columns for the official default)
    points : (n, 3) float array, the vote points the codes are relative to
    config : BoxCode or det6d_rt.config.BoxCoderConfig, optional
        The code (:mod:`det6d_rt.box_code`); a model config's yaml section is resolved with its
        ``to_code()``. Default: the official ``PointBinResidual6DCoder`` (12 bins, ground aware,
        threshold 10°, factor 45°, no roll).
    check_finite : refuse NaN / Inf codes or points (ValueError naming the first). ``False``
        decodes them: NaN propagates (the Detector's network outputs; it drops and counts the
        non-finite boxes).

    Returns
    -------
    (n, 9) float32 boxes ``[x, y, z, dx, dy, dz, rz, ry, rx]``; rz = (bin + residual) · 2π/B is not
    wrapped; ry follows the pitch gate (sigmoid(logit) >= 0.5 ⇒ pitched); rx = 0 unless the code
    carries roll. Float32 arithmetic in the official order (matches the official decoder to ~1 ulp).
    Sizes are exp(log size) as decoded, not clamped (the official decoder
    does not clamp either), so a log size above ~88.7 gives an Inf size: callers that keep boxes
    check ``np.isfinite`` (the Detector drops and counts them before NMS).
    """
    code = _DEFAULT_CODE if config is None else config
    if isinstance(code, BoxCoderConfig):
        code = code.to_code()
    if not isinstance(code, BoxCode):
        raise TypeError(
            f"config: expected a BoxCode or a config.BoxCoderConfig, got {type(code).__name__}"
        )
    width = code.code_size
    c = as_array(
        codes, "codes", np.float32, ndims=(2,), last=width, expected=f"(n, {width})",
        finite=check_finite,
    )
    p = as_array(
        points, "points", np.float32, ndims=(2,), last=3, expected="(n, 3)", finite=check_finite
    )
    if p.shape[0] != c.shape[0]:
        raise ValueError(
            f"points: expected shape ({c.shape[0]}, 3) (one per code), got {shape_str(p.shape)}"
        )
    return _ext.decode_boxes(c, p, *_coder_args(code))
