"""KITTI object-format files: velodyne scans and label / result files, with the 9-DoF extension.

A label line is::

    type truncated occluded alpha  left top right bottom  h w l  x y z  rotation_y  [score]  [pitch roll]

so a line has 15 values (ground truth), 16 (a detection with score), 17 (ground truth + pitch, roll) or
18 (detection + pitch, roll). In memory a frame's objects are a dict of arrays (an "anno"):

==============  =============  ======================================================
key             shape / dtype  meaning
==============  =============  ======================================================
name            (N,) str       class name ("Car", "DontCare", ...)
truncated       (N,) float64   0..1
occluded        (N,) int64     0..3
alpha           (N,) float64   observation angle
bbox            (N, 4)         2D box in image 2: left, top, right, bottom (pixels)
dimensions      (N, 3)         **(l, h, w)** — reordered from the file's (h, w, l), as OpenPCDet does
location        (N, 3)         bottom-face centre in the rectified camera frame
rotation_y      (N,)           camera yaw; LiDAR rz = -rotation_y - pi/2
score           (N,)           detection score (0 for ground truth)
pitch, roll     (N,)           LiDAR ry, rx (0 when the file has no 9-DoF columns)
==============  =============  ======================================================
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, Optional, Sequence, Union

import numpy as np

from ..boxes import boxes_to_corners, camera_boxes_to_lidar, limit_period, lidar_boxes_to_camera

__all__ = [
    "read_velodyne",
    "write_velodyne",
    "empty_anno",
    "parse_label_lines",
    "read_label",
    "format_label_lines",
    "write_label",
    "anno_to_lidar_boxes",
    "lidar_boxes_to_anno",
    "image_bbox",
    "in_image",
    "result_lines",
]

PathLike = Union[str, os.PathLike]
_ARRAY_KEYS = ("truncated", "occluded", "alpha", "bbox", "dimensions", "location", "rotation_y", "score", "pitch", "roll")


def read_velodyne(path: PathLike) -> np.ndarray:
    """(N, 4) float32 x, y, z, intensity from a KITTI ``.bin`` scan."""
    raw = np.fromfile(path, dtype=np.float32)
    if raw.size % 4:
        raise ValueError(f"{os.fspath(path)}: expected a multiple of 4 float32 values, got {raw.size}")
    return raw.reshape(-1, 4)


def write_velodyne(path: PathLike, points: np.ndarray) -> None:
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"points: expected shape (N, 4), got {pts.shape}")
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    pts.tofile(path)


def empty_anno(n: int = 0) -> Dict[str, np.ndarray]:
    return {
        "name": np.full(n, "", dtype="<U16"),
        "truncated": np.zeros(n),
        "occluded": np.zeros(n, dtype=np.int64),
        "alpha": np.zeros(n),
        "bbox": np.zeros((n, 4)),
        "dimensions": np.zeros((n, 3)),
        "location": np.zeros((n, 3)),
        "rotation_y": np.zeros(n),
        "score": np.zeros(n),
        "pitch": np.zeros(n),
        "roll": np.zeros(n),
    }


def _check_row(v, name: str, where: str) -> None:
    """Values of one parsed line: finite, an integer occlusion level, sizes >= 0 (DontCare rows
    carry the KITTI placeholders -1 / -1000 / -10 and are only checked for finiteness)."""
    fields = ("truncated", "occluded", "alpha", "bbox left", "bbox top", "bbox right",
              "bbox bottom", "height", "width", "length", "x", "y", "z", "rotation_y")
    extra = {1: ("score",), 2: ("pitch", "roll"), 3: ("score", "pitch", "roll")}.get(
        len(v) - 14, ())
    for key, x in zip(fields + extra, v):
        if not np.isfinite(x):
            raise ValueError(f"{where}: field '{key}': expected a finite number, got {x}")
    occ = v[1]
    if occ != int(occ) or not -1 <= occ <= 3:
        raise ValueError(
            f"{where}: field 'occluded': expected an integer level -1..3 (0 visible .. 3 unknown, "
            f"-1 for detections), got {occ:g}")
    if not -1 <= v[0] <= 1:
        raise ValueError(
            f"{where}: field 'truncated': expected 0..1 (or -1 for detections), got {v[0]:g}")
    if name != "DontCare":
        for key, x in zip(("height", "width", "length"), v[7:10]):
            if x < 0:
                raise ValueError(f"{where}: field '{key}': expected a size >= 0 m, got {x:g}")


def parse_label_lines(lines: Sequence[str], source: str = "<label>") -> Dict[str, np.ndarray]:
    """Anno of label / result lines. Errors name `source`, the line and the field: wrong field
    count, non-numeric or non-finite values, a fractional or out-of-range ``occluded``,
    ``truncated`` outside [-1, 1], negative sizes (except on DontCare rows)."""
    numbered = [(i + 1, ln.split()) for i, ln in enumerate(lines) if ln.strip()]
    anno = empty_anno(len(numbered))
    if not numbered:
        return anno
    names = []
    for i, (line_no, r) in enumerate(numbered):
        where = f"{source}: line {line_no}"
        if len(r) not in (15, 16, 17, 18):
            raise ValueError(f"{where}: expected 15-18 fields, got {len(r)}")
        try:
            v = [float(x) for x in r[1:]]
        except ValueError as e:
            raise ValueError(f"{where}: non-numeric field ({e})") from e
        _check_row(v, r[0], where)
        names.append(r[0])
        anno["truncated"][i] = v[0]
        anno["occluded"][i] = int(v[1])
        anno["alpha"][i] = v[2]
        anno["bbox"][i] = v[3:7]
        h, w, l = v[7:10]
        anno["dimensions"][i] = (l, h, w)
        anno["location"][i] = v[10:13]
        anno["rotation_y"][i] = v[13]
        extra = v[14:]
        if len(extra) in (1, 3):
            anno["score"][i] = extra[0]
            extra = extra[1:]
        if len(extra) == 2:
            anno["pitch"][i], anno["roll"][i] = extra
    anno["name"] = np.array(names)
    return anno


def read_label(path: PathLike) -> Dict[str, np.ndarray]:
    """Anno of a label / result file (see :func:`parse_label_lines`; errors name the file)."""
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.readlines()
    except UnicodeDecodeError as e:
        raise ValueError(
            f"{os.fspath(path)}: not a KITTI text file (byte {e.start} is not UTF-8 text: "
            f"{e.object[e.start:e.start + 1]!r})") from None
    return parse_label_lines(lines, source=os.fspath(path))


def format_label_lines(anno: Dict[str, np.ndarray], *, with_score: bool = False, with_pose: Optional[bool] = None) -> list:
    """Lines of a label (``with_score=False``) or result file. `with_pose` defaults to "any pitch/roll != 0"."""
    n = len(anno["name"])
    if with_pose is None:
        with_pose = bool(np.any(anno.get("pitch", np.zeros(n)) != 0) or np.any(anno.get("roll", np.zeros(n)) != 0))
    lines = []
    for i in range(n):
        l, h, w = anno["dimensions"][i]
        fields = [
            str(anno["name"][i]),
            f"{anno['truncated'][i]:.2f}",
            f"{int(anno['occluded'][i])}",
            f"{anno['alpha'][i]:.4f}",
            *(f"{x:.2f}" for x in anno["bbox"][i]),
            f"{h:.4f}", f"{w:.4f}", f"{l:.4f}",
            *(f"{x:.4f}" for x in anno["location"][i]),
            f"{anno['rotation_y'][i]:.4f}",
        ]
        if with_score:
            fields.append(f"{anno['score'][i]:.6f}")
        if with_pose:
            fields += [f"{anno['pitch'][i]:.6f}", f"{anno['roll'][i]:.6f}"]
        lines.append(" ".join(fields))
    return lines


def write_label(path: PathLike, anno: Dict[str, np.ndarray], **kwargs) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    lines = format_label_lines(anno, **kwargs)
    Path(path).write_text("\n".join(lines) + ("\n" if lines else ""))


def anno_to_lidar_boxes(anno: Dict[str, np.ndarray], calib) -> np.ndarray:
    """(N, 9) LiDAR boxes of an anno (DontCare rows included; filter by name first if needed)."""
    cam = np.concatenate(
        [anno["location"], anno["dimensions"], anno["rotation_y"][:, None], anno["pitch"][:, None], anno["roll"][:, None]],
        axis=1,
    )
    return camera_boxes_to_lidar(cam, calib)


def image_bbox(
    boxes: np.ndarray, calib, image_shape: Optional[Sequence[int]] = None
) -> np.ndarray:
    """(N, 4) float64 image-2 boxes ``[u0, v0, u1, v1]`` around the projected corners of LiDAR
    boxes (N, 7 | 9), clipped to `image_shape` (height, width) when given.

    Only corners in front of the camera count (a corner behind it projects mirrored). A box with no
    corner in front is not in the image: with `image_shape` its box is ``[0, 0, 0, 0]`` (empty, as
    for any box clipped away), without it the projection of all eight corners.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    uv, depth = calib.lidar_to_img(boxes_to_corners(boxes).reshape(-1, 3))
    uv = uv.reshape(boxes.shape[0], 8, 2)
    front = depth.reshape(-1, 8, 1) > 0
    behind = ~front.any(axis=1)[:, 0]
    front = front | behind[:, None, None]
    lo = np.where(front, uv, np.inf).min(axis=1)
    hi = np.where(front, uv, -np.inf).max(axis=1)
    bbox = np.concatenate([lo, hi], axis=1)
    if image_shape is not None:
        h, w = image_shape[:2]
        bbox[:, [0, 2]] = np.clip(bbox[:, [0, 2]], 0, w - 1)
        bbox[:, [1, 3]] = np.clip(bbox[:, [1, 3]], 0, h - 1)
        bbox[behind] = 0.0
    return bbox


def lidar_boxes_to_anno(
    boxes: np.ndarray,
    calib,
    names,
    scores: Optional[np.ndarray] = None,
    image_shape: Optional[Sequence[int]] = None,
) -> Dict[str, np.ndarray]:
    """Anno of LiDAR boxes (N, 7 | 9): camera box, alpha, and the 2D box from the projected corners.

    The 2D box is clipped to `image_shape` (height, width) when given. truncated / occluded are 0.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    n = boxes.shape[0]
    anno = empty_anno(n)
    if n == 0:
        return anno
    cam = lidar_boxes_to_camera(boxes, calib)
    anno["name"] = np.broadcast_to(np.asarray(names), (n,)).astype(str)
    anno["location"] = cam[:, :3]
    anno["dimensions"] = cam[:, 3:6]
    # KITTI keeps rotation_y and alpha in [-pi, pi): wrap them (rz may be any angle).
    anno["rotation_y"] = limit_period(cam[:, 6])
    anno["pitch"] = cam[:, 7]
    anno["roll"] = cam[:, 8]
    anno["alpha"] = limit_period(-np.arctan2(-boxes[:, 1], boxes[:, 0]) + cam[:, 6])
    anno["bbox"] = image_bbox(boxes, calib, image_shape)
    if scores is not None:
        anno["score"] = np.asarray(scores, dtype=np.float64).reshape(n)
    return anno


def in_image(boxes: np.ndarray, calib, image_shape: Sequence[int]) -> np.ndarray:
    """(N,) bool: LiDAR boxes (N, 7 | 9) that KITTI can evaluate in image 2 of `image_shape`
    (height, width): its centre in front of the camera and a projected 2D box (of the corners in
    front, :func:`image_bbox`) that keeps a positive width and height after clipping to the image (a box entirely outside the image clips
    to a zero-width box, which the KITTI difficulty filters cannot use)."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.shape[0] == 0:
        return np.zeros(0, dtype=bool)
    _, depth = calib.lidar_to_img(boxes[:, :3])
    front = depth > 0  # the centre: a box mostly behind the camera is not in image 2
    bb = image_bbox(boxes, calib, image_shape)
    with np.errstate(invalid="ignore"):
        return front & (bb[:, 2] > bb[:, 0]) & (bb[:, 3] > bb[:, 1])


def result_lines(
    boxes: np.ndarray,
    scores: np.ndarray,
    names,
    calib,
    image_shape: Optional[Sequence[int]] = None,
) -> list:
    """KITTI result lines of detections: LiDAR boxes (N, 7 | 9), scores (N,), class names.

    ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y score pitch roll`` with
    truncated / occluded -1 (unknown), rotation_y and alpha wrapped to [-pi, pi) (KITTI's range),
    and the 2D box of the projected corners. With `image_shape` (height, width) the 2D boxes are
    clipped to the image and boxes outside it (:func:`in_image`) are left out: KITTI evaluates the
    camera field of view only, and their clipped 2D box would have zero width.
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    n = boxes.shape[0]
    if n == 0:
        return []
    anno = lidar_boxes_to_anno(boxes, calib, names, scores, image_shape)
    anno["truncated"][:] = -1
    anno["occluded"][:] = -1
    if image_shape is not None:
        keep = in_image(boxes, calib, image_shape)
        anno = {k: v[keep] for k, v in anno.items()}
    return format_label_lines(anno, with_score=True, with_pose=True)
