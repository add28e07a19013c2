"""KITTI object AP with the semantics of the python kitti-object-eval.

That is the evaluator OpenPCDet and De6D ship.

What is reproduced, in order of application:

* **Ignore rules** (:func:`clean_data`). Difficulty k (easy, moderate, hard, all) keeps ground truth
  with bbox height > 40 / 25 / 25 / -1 px, occlusion ≤ 0 / 1 / 2 / any and truncation ≤ .15 / .3 /
  .5 / any; other objects of the class are "ignored" (they may absorb a detection, never count as
  misses). Van is an ignored neighbour of Car and Person_sitting of Pedestrian; every other class is
  not part of the evaluation. Detections of the class with a 2D box lower than the minimum height
  are ignored.
* **Matching** (:func:`frame_statistics`). Ground truth in file order; a detection matches when the
  overlap is strictly greater than the class's minimum overlap. The first pass (all detections)
  takes the highest-scoring candidate and yields the true-positive scores; each threshold pass takes
  the candidate of largest overlap among non-ignored detections, else the first ignored one.
  Unmatched detections are false positives, except (2D metric only) those covering a DontCare region
  by more than the minimum overlap (intersection over the detection's area).
* **Thresholds** (:func:`get_thresholds`): up to 41 scores taken from the sorted true-positive
  scores at recall steps of 1/40; precision / recall / orientation similarity at each, then made
  monotone by the running maximum from the right.
* **AP** (:func:`ap_r11`, :func:`ap_r40`): mean of precision at sample points 0, 4, …, 40 (11
  points, recall 0 included) or at 1…40 (40 points).

Overlaps: ``bbox`` (2D IoU), ``bev`` (rotated BEV IoU), ``3d`` (7-DoF: BEV intersection × height
overlap), ``9dof`` (exact full-pose 3D IoU, our addition) and ``cd`` (the R3DM centre-distance
score); see :mod:`det6d_rt.eval.overlaps`. AOS is computed with the 2D matching, as the official
code does.
"""

from __future__ import annotations

from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

from . import overlaps as ov

__all__ = [
    "CLASS_NAMES",
    "DIFFICULTIES",
    "MIN_OVERLAPS",
    "N_SAMPLE_PTS",
    "clean_data",
    "frame_statistics",
    "get_thresholds",
    "ap_r11",
    "ap_r40",
    "compute_overlaps",
    "eval_metric",
]

CLASS_NAMES = ("Car", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck")
DIFFICULTIES = ("easy", "moderate", "hard", "all")
MIN_HEIGHT = (40.0, 25.0, 25.0, -1.0)
MAX_OCCLUSION = (0, 1, 2, 10000)
MAX_TRUNCATION = (0.15, 0.3, 0.5, 10000.0)
N_SAMPLE_PTS = 41

# Minimum overlaps, (strict, loose) per class — the official tables (SlopedKITTI eval of De6D):
# 2D keeps 0.7 / 0.5 in the loose set; BEV / 3D relax to 0.5 / 0.25; the centre score is
# 0.53 (d < 1.02 m) and 0.20 (d < 2.20 m).
_STRICT = {
    "Car": 0.7,
    "Pedestrian": 0.5,
    "Cyclist": 0.5,
    "Van": 0.7,
    "Person_sitting": 0.5,
    "Truck": 0.7,
}
_LOOSE_3D = {
    "Car": 0.5,
    "Pedestrian": 0.25,
    "Cyclist": 0.25,
    "Van": 0.5,
    "Person_sitting": 0.25,
    "Truck": 0.5,
}
_LOOSE_2D = dict(_STRICT, Truck=0.5)
MIN_OVERLAPS: Dict[str, Dict[str, tuple]] = {
    "bbox": {c: (_STRICT[c], _LOOSE_2D[c]) for c in CLASS_NAMES},
    "bev": {c: (_STRICT[c], _LOOSE_3D[c]) for c in CLASS_NAMES},
    "3d": {c: (_STRICT[c], _LOOSE_3D[c]) for c in CLASS_NAMES},
    "9dof": {c: (_STRICT[c], _LOOSE_3D[c]) for c in CLASS_NAMES},
    "cd": {c: (0.53, 0.20) for c in CLASS_NAMES},
}

_OVERLAP_FUNCS = {
    "bbox": lambda g, d: ov.image_box_overlap(g["bbox"], d["bbox"]),
    "bev": ov.bev_overlap,
    "3d": ov.official_3d_overlap,
    "9dof": ov.full_pose_3d_overlap,
    "cd": ov.center_distance_score,
}


def _lower_names(anno: dict) -> np.ndarray:
    # set by evaluate(): lower-casing is a visible cost on big sets
    cached = anno.get("_name_lower")
    return cached if cached is not None else np.char.lower(np.asarray(anno["name"]).astype(str))


def clean_data(gt: dict, dt: dict, current_class: str, difficulty: int):
    """Ignore flags of one frame for one class and difficulty index (0..3).

    Returns ``(num_valid_gt, ignored_gt (G,) int, ignored_dt (D,) int, dontcare_boxes (C, 4))`` with
    flags 0 = evaluated, 1 = ignored (may absorb a match), -1 = not part of this evaluation.
    """
    cls = current_class.lower()
    names = _lower_names(gt)
    bbox = np.asarray(gt["bbox"], dtype=np.float64).reshape(-1, 4)
    height = bbox[:, 3] - bbox[:, 1]
    valid = np.where(names == cls, 1, -1)
    if cls == "pedestrian":
        valid[names == "person_sitting"] = 0
    elif cls == "car":
        valid[names == "van"] = 0
    ignore = (
        (np.asarray(gt["occluded"]) > MAX_OCCLUSION[difficulty])
        | (np.asarray(gt["truncated"]) > MAX_TRUNCATION[difficulty])
        | (height <= MIN_HEIGHT[difficulty])
    )
    ignored_gt = np.full(len(names), -1, dtype=np.int64)
    ignored_gt[(valid == 1) & ~ignore] = 0
    ignored_gt[(valid == 0) | ((valid == 1) & ignore)] = 1
    dc = bbox[np.asarray(gt["name"]) == "DontCare"]

    dnames = _lower_names(dt)
    dbox = np.asarray(dt["bbox"], dtype=np.float64).reshape(-1, 4)
    dheight = np.abs(dbox[:, 3] - dbox[:, 1])
    ignored_dt = np.where(dnames == cls, 0, -1).astype(np.int64)
    ignored_dt[dheight < MIN_HEIGHT[difficulty]] = 1
    return int(np.sum(ignored_gt == 0)), ignored_gt, ignored_dt, dc


def get_thresholds(
    scores: np.ndarray, num_gt: int, num_sample_pts: int = N_SAMPLE_PTS
) -> np.ndarray:
    """Score thresholds at recall steps of 1 / (num_sample_pts - 1) from the true-positive `scores`.

    Walking the scores from high to low, score i (recall (i + 1) / num_gt) is kept when the next
    recall is no closer to the current target recall than this one; the target then advances by one
    step.
    """
    s = np.sort(np.asarray(scores, dtype=np.float64))[::-1]
    out: List[float] = []
    if num_gt <= 0:
        return np.zeros(0)
    current = 0.0
    for i, score in enumerate(s):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < len(s) - 1 else l_recall
        if (r_recall - current) < (current - l_recall) and i < len(s) - 1:
            continue
        out.append(score)
        current += 1.0 / (num_sample_pts - 1.0)
    return np.asarray(out)


def frame_statistics(
    overlaps: np.ndarray,
    ignored_gt: np.ndarray,
    ignored_dt: np.ndarray,
    scores: np.ndarray,
    min_overlap: float,
    thresholds: Optional[np.ndarray] = None,
    dc_overlaps: Optional[np.ndarray] = None,
    delta_alpha: Optional[np.ndarray] = None,
):
    """Greedy KITTI matching of one frame.

    Parameters
    ----------
    overlaps : (G, D) float — ground truth × detection overlap.
    ignored_gt, ignored_dt : (G,), (D,) int — flags from :func:`clean_data`.
    scores : (D,) float.
    thresholds : (T,) float or None. None runs the first pass (all detections, highest score wins)
        and returns ``(tp_scores (P,), gt_index (P,), dt_index (P,))`` of the true positives.
        Otherwise every threshold is matched at once (largest overlap wins) and ``(tp, fp, fn,
        similarity)`` arrays (T,) are returned.
    dc_overlaps : (D, C) float or None — detection × DontCare overlap (2D metric only).
    delta_alpha : (G, D) float or None — gt alpha − detection alpha, for the orientation similarity.
    """
    ovl = np.asarray(overlaps, dtype=np.float64)
    g_n, d_n = ovl.shape
    ig_gt = np.asarray(ignored_gt)
    ig_dt = np.asarray(ignored_dt)
    sc = np.asarray(scores, dtype=np.float64)
    hit = ovl > min_overlap
    if thresholds is None:
        assigned = np.zeros(d_n, dtype=bool)
        usable = ig_dt != -1
        tp_s, gi, di = [], [], []
        for i in range(g_n):
            if ig_gt[i] == -1:
                continue
            cand = usable & ~assigned & hit[i]
            if not cand.any():
                continue
            j = int(np.argmax(np.where(cand, sc, -np.inf)))
            assigned[j] = True
            if ig_gt[i] == 1 or ig_dt[j] == 1:
                continue
            tp_s.append(sc[j])
            gi.append(i)
            di.append(j)
        return (
            np.asarray(tp_s, dtype=np.float64),
            np.asarray(gi, dtype=np.int64),
            np.asarray(di, dtype=np.int64),
        )

    thr = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    t_n = thr.shape[0]
    if d_n == 0:  # nothing to match: every evaluated gt is a miss
        z = np.zeros(t_n, dtype=np.int64)
        return z, z.copy(), np.full(t_n, int(np.sum(ig_gt == 0)), dtype=np.int64), np.zeros(t_n)
    normal = ig_dt == 0
    active = (sc[None, :] >= thr[:, None]) & (ig_dt != -1)[None, :]
    assigned = np.zeros((t_n, d_n), dtype=bool)
    tp = np.zeros(t_n, dtype=np.int64)
    fn = np.zeros(t_n, dtype=np.int64)
    sim = np.zeros(t_n)
    rows = np.arange(t_n)
    for i in range(g_n):
        if ig_gt[i] == -1:
            continue
        cand = active & ~assigned & hit[i][None, :]
        cn = cand & normal[None, :]
        ci = cand & ~normal[None, :]
        has_n = cn.any(axis=1)
        has = has_n | ci.any(axis=1)
        j = np.where(
            has_n, np.argmax(np.where(cn, ovl[i][None, :], -np.inf), axis=1), np.argmax(ci, axis=1)
        )
        assigned[rows[has], j[has]] = True
        if ig_gt[i] == 0:
            fn += ~has
            tp += has_n
            if delta_alpha is not None:
                sim += np.where(has_n, (1.0 + np.cos(delta_alpha[i, j])) / 2.0, 0.0)
    free = active & ~assigned & normal[None, :]
    fp = free.sum(axis=1)
    if dc_overlaps is not None and dc_overlaps.size:
        in_dc = (np.asarray(dc_overlaps) > min_overlap).any(axis=1)
        fp = fp - (free & in_dc[None, :]).sum(axis=1)
    return tp, fp, fn, sim


def ap_r11(precision: np.ndarray) -> np.ndarray:
    """AP (percent) over 11 recall points: precision samples 0, 4, …, 40 (last axis of 41)."""
    p = np.asarray(precision)
    return p[..., 0:N_SAMPLE_PTS:4].sum(axis=-1) / 11 * 100


def ap_r40(precision: np.ndarray) -> np.ndarray:
    """AP (percent) over 40 recall points: precision samples 1 … 40."""
    p = np.asarray(precision)
    return p[..., 1:N_SAMPLE_PTS].sum(axis=-1) / 40 * 100


def compute_overlaps(
    gt_annos: Sequence[dict],
    dt_annos: Sequence[dict],
    metric: str,
    progress: Optional[Callable[[str, int, int], None]] = None,
) -> List[np.ndarray]:
    """Per-frame (G, D) overlap matrices of `metric` (see module docstring)."""
    if metric not in _OVERLAP_FUNCS:
        raise ValueError(f"metric: expected one of {sorted(_OVERLAP_FUNCS)}, got {metric!r}")
    fn = _OVERLAP_FUNCS[metric]
    out = []
    for f, (g, d) in enumerate(zip(gt_annos, dt_annos)):
        g_n, d_n = len(g["name"]), len(d["name"])
        out.append(fn(g, d) if g_n and d_n else np.zeros((g_n, d_n)))
        if progress is not None:
            progress(f"overlaps {metric}", f + 1, len(gt_annos))
    return out


def eval_metric(
    gt_annos: Sequence[dict],
    dt_annos: Sequence[dict],
    metric: str,
    classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
    difficulties: Sequence[int] = (0, 1, 2, 3),
    min_overlaps: Optional[np.ndarray] = None,
    compute_aos: bool = False,
    overlaps: Optional[List[np.ndarray]] = None,
    progress: Optional[Callable[[str, int, int], None]] = None,
) -> dict:
    """Precision / recall curves of one overlap measure.

    Parameters
    ----------
    gt_annos, dt_annos : frames' annos, same length and order.
    metric : "bbox", "bev", "3d", "9dof" or "cd".
    min_overlaps : (K, C) float or None — minimum overlap per set and class; default the official
        (strict, loose) pair of :data:`MIN_OVERLAPS`.
    compute_aos : also the orientation similarity curve (meaningful for "bbox").

    Returns
    -------
    dict with ``precision``, ``recall``, ``aos`` (C, Dif, K, 41), ``ap_r11`` / ``ap_r40`` (C, Dif,
    K), ``aos_r11`` / ``aos_r40`` when computed, ``num_valid_gt`` (C, Dif), ``min_overlaps`` (K, C)
    and ``tp_pairs[c][d][k]``: per frame the (gt_index, dt_index) arrays of the first-pass true
    positives.
    """
    if len(gt_annos) != len(dt_annos):
        raise ValueError(
            f"dt_annos: expected {len(gt_annos)} frames (as gt_annos), got {len(dt_annos)}"
        )
    classes = list(classes)
    if min_overlaps is None:
        min_overlaps = np.array([[MIN_OVERLAPS[metric][c][k] for c in classes] for k in range(2)])
    min_overlaps = np.asarray(min_overlaps, dtype=np.float64).reshape(-1, len(classes))
    if overlaps is None:
        overlaps = compute_overlaps(gt_annos, dt_annos, metric, progress)
    n_f = len(gt_annos)
    shape = (len(classes), len(difficulties), min_overlaps.shape[0])
    precision = np.zeros(shape + (N_SAMPLE_PTS,))
    recall = np.zeros_like(precision)
    aos = np.zeros_like(precision)
    num_valid = np.zeros(shape[:2], dtype=np.int64)
    tp_pairs: list = [[[None] * shape[2] for _ in difficulties] for _ in classes]

    dc_ovs = None
    if metric == "bbox":
        dc_ovs = []
        for g, d in zip(gt_annos, dt_annos):
            dc = np.asarray(g["bbox"]).reshape(-1, 4)[
                np.asarray(g["name"]).astype(str) == "DontCare"
            ]
            dc_ovs.append(ov.image_box_overlap(d["bbox"], dc, criterion=0))
    dalpha = None
    if compute_aos:
        dalpha = [
            np.asarray(g["alpha"], dtype=np.float64)[:, None]
            - np.asarray(d["alpha"], dtype=np.float64)[None, :]
            for g, d in zip(gt_annos, dt_annos)
        ]

    steps, step = len(classes) * len(difficulties), 0
    for c, cls in enumerate(classes):
        for di, diff in enumerate(difficulties):
            # Per frame: keep only the rows / columns that take part (flags != -1).
            frames = []
            for f in range(n_f):
                nv, ig_g, ig_d, _ = clean_data(gt_annos[f], dt_annos[f], cls, diff)
                num_valid[c, di] += nv
                gs, ds = np.flatnonzero(ig_g != -1), np.flatnonzero(ig_d != -1)
                if gs.size == 0 and ds.size == 0:
                    continue
                sub = overlaps[f][np.ix_(gs, ds)]
                sc = np.asarray(dt_annos[f]["score"], dtype=np.float64)[ds]
                dco = dc_ovs[f][ds] if dc_ovs is not None else None
                da = dalpha[f][np.ix_(gs, ds)] if dalpha is not None else None
                frames.append((f, gs, ds, sub, ig_g[gs], ig_d[ds], sc, dco, da))
            for k in range(min_overlaps.shape[0]):
                mo = min_overlaps[k, c]
                all_scores, pairs = [], [(np.zeros(0, np.int64), np.zeros(0, np.int64))] * n_f
                pairs = list(pairs)
                for f, gs, ds, sub, igg, igd, sc, _, _ in frames:
                    s, gi, dj = frame_statistics(sub, igg, igd, sc, mo)
                    all_scores.append(s)
                    pairs[f] = (gs[gi], ds[dj])
                tp_pairs[c][di][k] = pairs
                scores = np.concatenate(all_scores) if all_scores else np.zeros(0)
                thr = get_thresholds(scores, int(num_valid[c, di]))[:N_SAMPLE_PTS]
                if thr.size == 0:
                    continue
                pr = np.zeros((thr.size, 4))
                for f, gs, ds, sub, igg, igd, sc, dco, da in frames:
                    tp, fp, fn, sim = frame_statistics(sub, igg, igd, sc, mo, thr, dco, da)
                    pr[:, 0] += tp
                    pr[:, 1] += fp
                    pr[:, 2] += fn
                    pr[:, 3] += sim
                t = thr.size
                with np.errstate(divide="ignore", invalid="ignore"):
                    recall[c, di, k, :t] = pr[:, 0] / (pr[:, 0] + pr[:, 2])
                    precision[c, di, k, :t] = pr[:, 0] / (pr[:, 0] + pr[:, 1])
                    if compute_aos:
                        aos[c, di, k, :t] = pr[:, 3] / (pr[:, 0] + pr[:, 1])
                for arr in (precision, recall, aos):
                    arr[c, di, k] = np.maximum.accumulate(arr[c, di, k][::-1])[::-1]
            step += 1
            if progress is not None:
                progress(f"match {metric}", step, steps)
    out = {
        "metric": metric,
        "classes": classes,
        "difficulties": [DIFFICULTIES[d] for d in difficulties],
        "min_overlaps": min_overlaps,
        "precision": precision,
        "recall": recall,
        "ap_r11": ap_r11(precision),
        "ap_r40": ap_r40(precision),
        "num_valid_gt": num_valid,
        "tp_pairs": tp_pairs,
    }
    if compute_aos:
        out.update(aos=aos, aos_r11=ap_r11(aos), aos_r40=ap_r40(aos))
    return out
