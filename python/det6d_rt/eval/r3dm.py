"""The paper's rotated 3D metrics (R3DM, DESIGN.md §8): AP_cd, ATS, ASS, AOS and RODS.

Matching uses the centre-distance score s = 2 − 2·sigmoid(d) of the camera bottom centres (s > 0.53,
d < 1.02 m; the loose row s > 0.20, d < 2.20 m, as the official SlopedKITTI evaluation) with the
KITTI greedy matching at difficulty "all". AP_cd is the KITTI AP of that matching. Over the true
positives of the first (all-detections) pass:

* ATS = clip(1 − mean ‖Δ bottom centre‖ (m), 0, 1)
* ASS = clip(1 − mean (1 − IoU of the aligned boxes of dims (l, h, w)), 0, 1)
* AOS = clip(1 − Σ over (yaw, pitch, roll) of the mean wrapped |Δ angle| (rad), 0, 1)
* RODS = 0.5·AP_cd + (ATS + ASS + AOS) / 6

All values are returned in percent (RODS is linear, so the formula holds in percent too). With no
true positive ATS / ASS / AOS (and RODS) are NaN: the official code divides by zero there.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from .overlaps import aligned_box_iou

__all__ = ["rods", "tp_errors", "tp_scores"]


def rods(ap_cd: float, ats: float, ass: float, aos: float) -> float:
    """RODS = 0.5·AP_cd + (ATS + ASS + AOS)/6 (all in the same unit, e.g. percent)."""
    return 0.5 * ap_cd + (ats + ass + aos) / 6.0


def _wrapped_abs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = np.abs(np.mod(a, 2 * np.pi) - np.mod(b, 2 * np.pi))
    return np.where(d > np.pi, 2 * np.pi - d, d)


def tp_errors(gt: dict, dt: dict, gi: np.ndarray, dj: np.ndarray):
    """Per true-positive pair: translation error (m), 1 − aligned IoU, (P, 3) |Δ yaw, pitch, roll|.
    """
    gi, dj = np.asarray(gi, dtype=np.int64), np.asarray(dj, dtype=np.int64)
    te = np.linalg.norm(np.asarray(gt["location"])[gi] - np.asarray(dt["location"])[dj], axis=1)
    se = 1.0 - aligned_box_iou(np.asarray(gt["dimensions"])[gi], np.asarray(dt["dimensions"])[dj])

    def rot(a, idx):
        return np.stack(
            [np.asarray(a[k], dtype=np.float64)[idx] for k in ("rotation_y", "pitch", "roll")],
            axis=1,
        )

    oe = _wrapped_abs(rot(gt, gi), rot(dt, dj))
    return te, se, oe


def tp_scores(gt_annos: Sequence[dict], dt_annos: Sequence[dict], pairs) -> dict:
    """ATS, ASS, AOS (percent) and the true-positive count.

    `pairs`: per frame, the matched (gt_index, dt_index) pairs.
    """
    te, se, oe = [], [], []
    for g, d, (gi, dj) in zip(gt_annos, dt_annos, pairs):
        if len(gi):
            a, b, c = tp_errors(g, d, gi, dj)
            te.append(a)
            se.append(b)
            oe.append(c)
    n = int(sum(len(x) for x in te))
    if n == 0:
        return {"ATS": float("nan"), "ASS": float("nan"), "AOS": float("nan"), "num_tp": 0}
    te_m = np.concatenate(te).mean()
    se_m = np.concatenate(se).mean()
    oe_m = np.concatenate(oe).mean(axis=0).sum()
    return {
        "ATS": float(np.clip(1 - te_m, 0, 1) * 100),
        "ASS": float(np.clip(1 - se_m, 0, 1) * 100),
        "AOS": float(np.clip(1 - oe_m, 0, 1) * 100),
        "num_tp": n,
    }
