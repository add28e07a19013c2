"""Official post-processing (class-agnostic): score threshold, top-k, rotated BEV NMS, post max.

NMS is ``det6d_rt.ops.nms(boxes, scores, thr, kind="bev")``. Greedy rule: visit boxes by
descending score (stable), keep a box unless its BEV IoU with an already kept box is > ``thr``. The
IoU uses (x, y, dx, dy, rz) only. The plain-numpy definition is :func:`det6d_rt.reference.nms_bev`
(exact float64 polygon clipping; it keeps case A's official lists too).
"""

from __future__ import annotations

from typing import Dict

import numpy as np

from .. import ops

__all__ = ["nms_bev", "class_agnostic_nms", "post_process"]


def nms_bev(boxes: np.ndarray, scores: np.ndarray, thr: float) -> np.ndarray:
    """Kept indices (descending score) of greedy rotated-BEV NMS (the compiled ``ops.nms``)."""
    keep = ops.nms(np.ascontiguousarray(boxes, dtype=np.float32),
                   np.ascontiguousarray(scores, dtype=np.float32), thr, kind="bev")
    return np.asarray(keep, dtype=np.int64)


def class_agnostic_nms(
    scores: np.ndarray, boxes: np.ndarray, *, score_thresh: float, nms_thresh: float,
    pre_maxsize: int, post_maxsize: int,
) -> np.ndarray:
    """Rows of `boxes` kept by the official class-agnostic NMS, in descending score order."""
    cand = np.flatnonzero(scores >= np.float32(score_thresh))
    if cand.size == 0:
        return np.zeros(0, dtype=np.int64)
    s = scores[cand]
    # top-k by descending score, ties by index (the official torch.topk); exact score ties are
    # measure-zero
    top = np.argsort(-s, kind="stable")[:min(pre_maxsize, s.size)]
    keep = nms_bev(boxes[cand[top]], s[top], nms_thresh)[:post_maxsize]
    return cand[top[keep]]


def post_process(cls_scores: np.ndarray, boxes: np.ndarray, config) -> Dict[str, np.ndarray]:
    """Official post-processing of one frame: max over classes, class-agnostic NMS.

    cls_scores (N, num_class) sigmoid probabilities (computed by the model with torch.sigmoid, as
    the official code), boxes (N, 9) → {'boxes' (K, 9), 'scores' (K,), 'labels' (K,) 1-based int64,
    'indices' (K,) rows of the inputs}.
    """
    pp = config.post
    nms = pp.nms_config
    probs = np.asarray(cls_scores, dtype=np.float32)
    scores = probs.max(axis=1).astype(np.float32)
    labels = probs.argmax(axis=1).astype(np.int64) + 1
    keep = class_agnostic_nms(
        scores, boxes, score_thresh=pp.score_thresh, nms_thresh=nms.nms_thresh,
        pre_maxsize=nms.nms_pre_maxsize, post_maxsize=nms.nms_post_maxsize)
    return {"boxes": boxes[keep], "scores": scores[keep], "labels": labels[keep], "indices": keep}
