"""The Det6D model in PyTorch (imports torch; the runtime never imports this package).

* :func:`build_model` (config → model), :func:`load_model` (official or our checkpoint, strict),
  :func:`save_checkpoint` (our format: OpenPCDet dict + resolved config + version);
* :func:`predict` (raw or preprocessed points → ``{'boxes' (K, 9), 'scores' (K,), 'labels' (K,)}``);
* :func:`intermediates` (every tensor named in the case_a README, numpy, official layouts) for
  parity tests and debugging; ``force=`` replays given sample / group indices layer by layer.
"""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np
import torch

from ..config import Det6DConfig
from ..preprocess import preprocess_for
from .checkpoint import CheckpointError, LoadReport, load_model, read_checkpoint, save_checkpoint
from .detector import Det6DModel, build_model
from .postprocess import post_process

__all__ = [
    "Det6DModel",
    "build_model",
    "load_model",
    "save_checkpoint",
    "read_checkpoint",
    "CheckpointError",
    "LoadReport",
    "predict",
    "intermediates",
    "prepare_points",
]


def prepare_points(model: Det6DModel, points, *, seed: int = 0, calib=None, image_shape=None,
                   crop_z: bool = False) -> np.ndarray:
    """Raw scan (N, >=4) → the (num_points, F) network input (DESIGN §6 preprocessing, seeded)."""
    return preprocess_for(model.config, points, seed=seed, calib=calib, image_shape=image_shape,
                          crop_z=crop_z).points


def _run(model: Det6DModel, points: np.ndarray, rec, force, score_thresh: Optional[float]):
    with torch.no_grad():
        out = model(points, rec=rec, force=force)
    cfg: Det6DConfig = model.config
    if score_thresh is not None:
        import dataclasses

        post = dataclasses.replace(cfg.post, score_thresh=float(score_thresh))
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, post_processing=post))
    return post_process(out["cls_scores"].float().cpu().numpy(), out["boxes"].float().cpu().numpy(),
                        cfg)


def predict(
    model: Det6DModel, points, *, preprocessed: bool = False, seed: int = 0,
    calib=None, image_shape=None, score_thresh: Optional[float] = None,
) -> Dict[str, np.ndarray]:
    """Detect objects in one scan.

    points: a raw scan (N, >=4), preprocessed here (non-finite rows dropped, x/y crop, optional FOV
    crop when `calib` and `image_shape` are given, seeded sampling to ``num_points``). A cloud that is
    already the network input passes through unchanged (in range, exactly ``num_points`` rows: used
    as is, in order); ``preprocessed=True`` skips the step entirely.
    Returns {'boxes' (K, 9) float32, 'scores' (K,) float32, 'labels' (K,) int64 (1-based)}.
    """
    pts = np.asarray(points, dtype=np.float32)
    if not preprocessed:
        pts = prepare_points(model, pts, seed=seed, calib=calib, image_shape=image_shape)
    res = _run(model, pts, None, None, score_thresh)
    return {"boxes": res["boxes"], "scores": res["scores"], "labels": res["labels"]}


def intermediates(model: Det6DModel, points, *, force: Optional[Dict[str, np.ndarray]] = None,
                  thr0: bool = True) -> Dict[str, np.ndarray]:
    """All intermediate tensors of one forward on the network input `points` (num_points, F).

    Names and layouts are those of the case_a README (``sa{i}_sample_idx`` (1, M) int32, features
    (1, C, M), ``head_reg_codes`` (M, code), ``final_*`` ...); ``final_point_indices`` are the head
    rows of the kept boxes. With `thr0`, ``final_thr0_*`` repeat the post-processing at SCORE_THRESH
    0.
    """
    rec: Dict[str, np.ndarray] = {}
    res = _run(model, np.asarray(points, dtype=np.float32), rec, force, None)
    for k in ("boxes", "scores", "labels"):
        rec[f"final_{k}"] = res[k]
    rec["final_point_indices"] = res["indices"]
    if thr0:
        r0 = post_process(rec["head_cls_scores"], rec["head_box_preds"], _thr0(model.config))
        for k in ("boxes", "scores", "labels"):
            rec[f"final_thr0_{k}"] = r0[k]
        rec["final_thr0_point_indices"] = r0["indices"]
    return rec


def _thr0(cfg: Det6DConfig) -> Det6DConfig:
    import dataclasses

    post = dataclasses.replace(cfg.post, score_thresh=0.0)
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, post_processing=post))
