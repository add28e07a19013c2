"""Evaluation during training: the model on a split's frames, scored by :mod:`det6d_rt.eval`.

Each frame goes through the deterministic test pipeline (the data set with ``training=False``: FOV
crop where configured, range crop, seeded sampling — what the runtime does), the model in eval mode
predicts (``det6d_rt.model.predict``, post-processing of the config), boxes become KITTI annos with the
frame's calibration (2-D boxes projected and clipped to the image), and the split's label files are the
ground truth. The summary is flat, percent: KITTI AP R40 (3D, BEV, 9-DoF where the compiled full-pose
IoU loads) per difficulty at the strict overlap, and the paper's R3DM (AP_cd, ATS, ASS, AOS, RODS).
"""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional

import numpy as np
import torch

__all__ = ["evaluate_split", "summarize"]

KITTI_IMAGE_SHAPE = (375, 1242)  # image 2 (height, width) where a frame has no image_2 file


def summarize(result: dict) -> Dict[str, float]:
    """Flat ``{"Car_3d_R40_moderate": …, "Car_RODS_R40": …}`` from :func:`det6d_rt.eval.evaluate`."""
    out: Dict[str, float] = {}
    for m, res in result["metrics"].items():
        if m == "cd":
            continue
        for c, cls in enumerate(res["classes"]):
            for di, dn in enumerate(res["difficulties"]):
                out[f"{cls}_{m}_R40_{dn}"] = float(res["ap_r40"][c, di, 0])
    for cls, rows in result["r3dm"].items():
        r = rows[0]
        for k in ("AP_cd_R40", "ATS", "ASS", "AOS", "RODS_R40"):
            out[f"{cls}_{k}"] = float(r[k])
    return out


def evaluate_split(model, data_root, split: str, cfg, *, max_frames: Optional[int] = None,
                   return_raw: bool = False):
    """Score `model` on `split` of the KITTI-layout folder `data_root` (see the module docstring)."""
    from ..data.calib import Calibration
    from ..data.kitti import in_image, lidar_boxes_to_anno, read_label
    from ..eval import evaluate
    from ..eval.io import png_shape
    from ..model import predict
    from .dataset import KittiTrainDataset

    root = Path(data_root)
    ds = KittiTrainDataset(root, split, cfg, training=False)
    n = len(ds) if max_frames is None else min(len(ds), int(max_frames))
    was_training = model.training
    model.eval()
    gts, dts = {}, {}
    names = np.asarray(cfg.class_names)
    try:
        for i in range(n):
            item = ds[i]
            fid = item["frame_id"]
            calib = Calibration.from_file(root / "calib" / f"{fid}.txt")
            img = root / "image_2" / f"{fid}.png"
            shape = (png_shape(img) if img.is_file() else None) or KITTI_IMAGE_SHAPE
            with torch.no_grad():
                det = predict(model, item["points"], preprocessed=True)
            gts[fid] = read_label(root / "label_2" / f"{fid}.txt")
            # KITTI evaluates the camera's view: a box outside image 2 has no 2-D box to filter
            # by difficulty (det6d_rt.data.kitti.result_lines leaves them out the same way)
            inside = in_image(det["boxes"], calib, shape)
            dts[fid] = lidar_boxes_to_anno(det["boxes"][inside], calib,
                                           names[det["labels"][inside] - 1],
                                           det["scores"][inside], image_shape=shape)
    finally:
        model.train(was_training)
    result = evaluate(gts, dts, classes=tuple(cfg.class_names))
    flat = {"frames": n, **summarize(result)}
    return (flat, result) if return_raw else flat
