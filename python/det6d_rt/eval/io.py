"""Evaluation inputs: KITTI label / result folders, split files, 2D boxes from the calibration."""

from __future__ import annotations

import os
import struct
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..boxes import camera_boxes_to_lidar
from ..data.calib import Calibration
from ..data.kitti import empty_anno, image_bbox, read_label

__all__ = [
    "read_split",
    "load_label_dir",
    "load_eval_inputs",
    "normalize_anno",
    "missing_bbox",
    "project_bbox",
    "fill_missing_bboxes",
    "png_shape",
]

PathLike = Union[str, os.PathLike]


def read_split(path: PathLike) -> List[str]:
    """Frame ids of an ImageSets-style file (one id per line; blank lines skipped)."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{os.fspath(path)}: split file not found") from None
    except UnicodeDecodeError as e:
        raise ValueError(f"{os.fspath(path)}: not a text split file (byte {e.start})") from None
    return [ln.strip() for ln in text.splitlines() if ln.strip()]


def load_label_dir(folder: PathLike, ids: Optional[Sequence[str]] = None) -> Dict[str, dict]:
    """{frame id: anno} of the ``*.txt`` files of `folder`: all, or those of `ids` that exist."""
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: not a folder")
    if ids is None:
        files = sorted(folder.glob("*.txt"))
    else:
        files = [folder / f"{i}.txt" for i in ids if (folder / f"{i}.txt").is_file()]
    return {f.stem: read_label(f) for f in files}


def load_eval_inputs(
    gt_dir: PathLike, pred_dir: PathLike, split: Optional[PathLike] = None
) -> Tuple[List[str], List[dict], List[dict]]:
    """Ground-truth and prediction annos, aligned by frame id.

    Frames are the split's ids (every one must have a ground-truth file) or, without a split, every
    ground-truth file. A frame without a prediction file has no detections. A prediction file for a
    frame that has no ground truth is an error (it usually means mismatched folders), and so is an
    empty set of frames (an AP over nothing would read as 0). File errors name the file and line.
    """
    gt_dir, pred_dir = Path(gt_dir), Path(pred_dir)
    if not gt_dir.is_dir():
        raise FileNotFoundError(f"{gt_dir}: not a folder")
    if not pred_dir.is_dir():
        raise FileNotFoundError(f"{pred_dir}: not a folder")
    pred_ids = sorted(f.stem for f in pred_dir.glob("*.txt"))
    if split is not None:
        ids = read_split(split)
        missing = [i for i in ids if not (gt_dir / f"{i}.txt").is_file()]
        if missing:
            raise ValueError(
                f"{gt_dir}: no ground truth for {len(missing)} split frame(s), e.g. {missing[:3]}"
            )
        gt = load_label_dir(gt_dir, ids)
    else:
        gt = load_label_dir(gt_dir)
        ids = sorted(gt)
    orphan = [p for p in pred_ids if p not in gt and not (gt_dir / f"{p}.txt").is_file()]
    if orphan:
        raise ValueError(
            f"{pred_dir}: predictions for {len(orphan)} frame(s) without ground truth, "
            f"e.g. {orphan[:3]}"
        )
    if not ids:
        where = f"{split}: the split lists no frame ids" if split is not None else (
            f"{gt_dir}: no ground-truth *.txt files")
        raise ValueError(f"{where}; nothing to evaluate")
    dt = load_label_dir(pred_dir, ids)
    return ids, [gt[i] for i in ids], [dt.get(i, empty_anno(0)) for i in ids]


def normalize_anno(anno: dict, what: str = "anno") -> dict:
    """Copy of `anno` with float arrays of the expected shapes; pitch, roll, score default to 0."""
    if "name" not in anno:
        raise ValueError(f"{what}: missing key 'name'")
    n = len(anno["name"])
    out = {"name": np.asarray(anno["name"]).astype(str).reshape(n)}
    shapes = {"bbox": (n, 4), "dimensions": (n, 3), "location": (n, 3)}
    for key in (
        "truncated",
        "occluded",
        "alpha",
        "rotation_y",
        "score",
        "pitch",
        "roll",
        "bbox",
        "dimensions",
        "location",
    ):
        if key in anno:
            arr = np.asarray(anno[key], dtype=np.float64)
        elif key in ("pitch", "roll", "score", "truncated", "occluded"):
            arr = np.zeros(n)
        elif key == "alpha":
            arr = np.full(n, -10.0)
        else:
            raise ValueError(f"{what}: missing key {key!r}")
        want = shapes.get(key, (n,))
        if arr.size != int(np.prod(want)):
            raise ValueError(f"{what}: {key}: expected shape {want}, got {arr.shape}")
        out[key] = arr.reshape(want)
    return out


def missing_bbox(anno: dict) -> np.ndarray:
    """(N,) bool: rows whose 2D box is absent (non-finite or of zero / negative size)."""
    b = np.asarray(anno["bbox"], dtype=np.float64).reshape(-1, 4)
    return ~np.isfinite(b).all(axis=1) | (b[:, 2] <= b[:, 0]) | (b[:, 3] <= b[:, 1])


def project_bbox(
    anno: dict, calib: Calibration, image_shape: Optional[Sequence[int]] = None
) -> np.ndarray:
    """(N, 4) image-2 boxes around the projected corners of the camera boxes.

    Clipped to the image when `image_shape` (height, width) is given.
    """
    n = len(anno["name"])
    if n == 0:
        return np.zeros((0, 4))
    cam = np.concatenate(
        [
            anno["location"],
            anno["dimensions"],
            np.stack([anno["rotation_y"], anno["pitch"], anno["roll"]], axis=1),
        ],
        axis=1,
    )
    return image_bbox(camera_boxes_to_lidar(cam, calib), calib, image_shape)


def fill_missing_bboxes(anno: dict, calib: Calibration, image_shape=None) -> dict:
    """`anno` with each missing 2D box replaced by the projection (:func:`project_bbox`)."""
    miss = missing_bbox(anno)
    if miss.any():
        anno = dict(anno)
        anno["bbox"] = np.array(anno["bbox"], dtype=np.float64).reshape(-1, 4)
        anno["bbox"][miss] = project_bbox(anno, calib, image_shape)[miss]
    return anno


def png_shape(path: PathLike) -> Optional[Tuple[int, int]]:
    """(height, width) from a PNG header, or None when the file is absent or not a PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return h, w
