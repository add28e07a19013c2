"""Evaluation (numpy only): KITTI AP (2D, BEV, 3D, AOS; R11 / R40), the paper's R3DM and a 9-DoF AP.

Entry point: :func:`evaluate` on two aligned lists (or frame-id dicts) of annos, then
:func:`format_table` / :func:`to_json`. The command line is ``det6d-eval``
(:mod:`det6d_rt.cli_eval`).
"""

from __future__ import annotations

from typing import Callable, Dict, Optional, Sequence, Union

import numpy as np

from . import overlaps
from .io import load_eval_inputs, missing_bbox, normalize_anno
from .kitti import CLASS_NAMES, DIFFICULTIES, MIN_OVERLAPS, ap_r11, ap_r40, eval_metric
from .r3dm import rods, tp_scores

__all__ = [
    "evaluate",
    "format_table",
    "to_json",
    "full_pose_iou_available",
    "load_eval_inputs",
    "eval_metric",
    "rods",
    "ap_r11",
    "ap_r40",
    "CLASS_NAMES",
    "DIFFICULTIES",
    "MIN_OVERLAPS",
    "overlaps",
]

Annos = Union[Sequence[dict], Dict[str, dict]]


def full_pose_iou_available() -> bool:
    """True: the full-pose 3D IoU of the 9-DoF AP (``det6d_rt.ops.iou_3d``) is compiled into the
    package, which does not import without it. Kept for callers that still branch on it."""
    return True


def _align(gt: Annos, dt: Annos):
    if isinstance(gt, dict) or isinstance(dt, dict):
        if not (isinstance(gt, dict) and isinstance(dt, dict)):
            raise ValueError(
                "gt, dt: pass two lists or two {frame id: anno} dicts, not one of each"
            )
        extra = sorted(set(dt) - set(gt))
        if extra:
            raise ValueError(
                f"dt: predictions for {len(extra)} frame(s) without ground truth, e.g. {extra[:3]}"
            )
        ids = list(gt)
        from ..data.kitti import empty_anno

        return ids, [gt[i] for i in ids], [dt.get(i, empty_anno(0)) for i in ids]
    gt, dt = list(gt), list(dt)
    if len(dt) != len(gt):
        raise ValueError(
            f"dt: expected {len(gt)} frames (one per ground-truth frame), got {len(dt)}"
        )
    return [str(i) for i in range(len(gt))], gt, dt


def evaluate(
    gt: Annos,
    dt: Annos,
    classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
    metrics: Union[str, Sequence[str]] = "auto",
    r3dm: bool = True,
    progress: Optional[Callable[[str, int, int], None]] = None,
    sources: Optional[Sequence[Sequence[str]]] = None,
) -> dict:
    """KITTI AP (official semantics), R3DM and the 9-DoF AP of detections `dt` against truth `gt`.

    Parameters
    ----------
    gt, dt : lists of annos (same length and order) or {frame id: anno} dicts (a detection frame
        with no ground-truth frame is an error; a ground-truth frame without detections has none).
    classes : classes to evaluate (names of :data:`CLASS_NAMES`).
    metrics : subset of ("bbox", "bev", "3d", "9dof"); "auto" = all four. "bbox" includes AOS when
        the detections carry alphas.
    r3dm : also the centre-distance metrics (AP_cd, ATS, ASS, AOS, RODS).
    sources : optional (gt names, dt names), one per frame (e.g. the label / result file paths):
        what error messages call the frames; default ``gt[<frame>]`` / ``dt[<frame>]``.

    Returns
    -------
    dict: ``classes``, ``num_frames``, ``metrics`` {metric: :func:`eval_metric` output} and ``r3dm``
    {class: [row per minimum score (strict, loose)]}. AP values are percent.
    """
    ids, gts, dts = _align(gt, dt)
    for c in classes:
        if c not in CLASS_NAMES:
            raise ValueError(f"classes: expected names from {CLASS_NAMES}, got {c!r}")
    if sources is not None:
        gt_names, dt_names = (list(map(str, s)) for s in sources)
        if len(gt_names) != len(ids) or len(dt_names) != len(ids):
            raise ValueError(
                f"sources: expected two lists of {len(ids)} names, got {len(gt_names)} and "
                f"{len(dt_names)}"
            )
    else:
        gt_names, dt_names = [f"gt[{i}]" for i in ids], [f"dt[{i}]" for i in ids]
    gts = [normalize_anno(a, w) for w, a in zip(gt_names, gts)]
    dts = [normalize_anno(a, w) for w, a in zip(dt_names, dts)]
    for w, g in zip(gt_names, gts):
        care = g["name"] != "DontCare"
        for key in ("location", "dimensions", "rotation_y", "pitch", "roll", "bbox"):
            v = np.asarray(g[key], dtype=np.float64)
            bad = ~np.isfinite(v).all(axis=tuple(range(1, v.ndim)))
            if bad.any():
                raise ValueError(
                    f"{w}: {key}: expected finite values, got non-finite in row(s) "
                    f"{np.flatnonzero(bad)[:5].tolist()}"
                )
        neg = care & (g["dimensions"] < 0).any(axis=1)
        if neg.any():
            raise ValueError(
                f"{w}: dimensions: expected sizes >= 0, got negative in row(s) "
                f"{np.flatnonzero(neg)[:5].tolist()}"
            )
    for a in gts + dts:
        a["_name_lower"] = np.char.lower(a["name"])
    if metrics == "auto":
        metrics = ["bbox", "bev", "3d", "9dof"]
    metrics = list(metrics)
    for m in metrics:
        if m not in ("bbox", "bev", "3d", "9dof"):
            raise ValueError(f"metrics: expected a subset of bbox, bev, 3d, 9dof, got {m!r}")
    for w, d in zip(dt_names, dts):
        for key in ("score", "location", "dimensions", "rotation_y", "pitch", "roll"):
            arr = np.isfinite(np.asarray(d[key], dtype=np.float64))
            bad = ~arr.all(axis=tuple(range(1, arr.ndim)))
            if bad.any():
                raise ValueError(
                    f"{w}: {key}: expected finite values, got non-finite in row(s) "
                    f"{np.flatnonzero(bad)[:5].tolist()}"
                )
        neg = (d["dimensions"] < 0).any(axis=1)
        if neg.any():
            raise ValueError(
                f"{w}: dimensions: expected sizes >= 0, got negative in row(s) "
                f"{np.flatnonzero(neg)[:5].tolist()}"
            )
        miss = missing_bbox(d)
        if metrics and miss.any():
            raise ValueError(
                f"{w}: {int(miss.sum())} detection(s) without a 2D box; the difficulty filters "
                "need one (project them with the calibration: "
                "det6d_rt.eval.io.fill_missing_bboxes / det6d-eval --calib)"
            )
    compute_aos = any(np.any(d["alpha"] != -10) for d in dts if len(d["name"]))
    out = {
        "classes": list(classes),
        "num_frames": len(ids),
        "frame_ids": ids,
        "metrics": {},
        "r3dm": {},
    }
    for m in metrics:
        out["metrics"][m] = eval_metric(
            gts, dts, m, classes, compute_aos=(m == "bbox" and compute_aos), progress=progress
        )
    if r3dm:
        res = eval_metric(gts, dts, "cd", classes, difficulties=(3,), progress=progress)
        out["metrics"]["cd"] = res
        for c, cls in enumerate(classes):
            rows = []
            for k in range(res["min_overlaps"].shape[0]):
                s = tp_scores(gts, dts, res["tp_pairs"][c][0][k])
                ap11, ap40 = float(res["ap_r11"][c, 0, k]), float(res["ap_r40"][c, 0, k])
                rows.append(
                    {
                        "min_score": float(res["min_overlaps"][k, c]),
                        "max_distance_m": _score_to_distance(res["min_overlaps"][k, c]),
                        "AP_cd_R11": ap11,
                        "AP_cd_R40": ap40,
                        **s,
                        "RODS_R11": rods(ap11, s["ATS"], s["ASS"], s["AOS"]),
                        "RODS_R40": rods(ap40, s["ATS"], s["ASS"], s["AOS"]),
                    }
                )
            out["r3dm"][cls] = rows
    return out


def _score_to_distance(s: float) -> float:
    """Distance d with 2 - 2·sigmoid(d) = s."""
    p = 1.0 - s / 2.0  # sigmoid(d)
    return float(np.log(p / (1.0 - p)))


_LABELS = {"3d": "3D", "bev": "BEV", "9dof": "9-DoF", "bbox": "2D"}


def format_table(result: dict, recall: str = "R40") -> str:
    """The paper's layout: per class and overlap set, 3D / BEV AP (easy, moderate, hard), then
    AP_cd,
    ATS, ASS, AOS, RODS; below, the 2D, AOS and 9-DoF APs."""
    key = "ap_r40" if recall.upper() == "R40" else "ap_r11"
    mets = [m for m in ("3d", "bev") if m in result["metrics"]]
    head = f"{'class':<11}{'IoU':>5} |" + "".join(
        f" {_LABELS[m] + ' easy':>9} {'mod':>6} {'hard':>6} |" for m in mets
    )
    head += f" {'AP_cd':>6} {'ATS':>6} {'ASS':>6} {'AOS':>6} {'RODS':>6}"
    lines = [
        f"KITTI AP ({recall}), R3DM at difficulty 'all' — {result['num_frames']} frames",
        head,
        "-" * len(head),
    ]
    for c, cls in enumerate(result["classes"]):
        for k in range(2):
            mo = result["metrics"][mets[0]]["min_overlaps"][k, c] if mets else float("nan")
            row = f"{cls:<11}{mo:>5.2f} |"
            for m in mets:
                ap = result["metrics"][m][key][c]
                row += f" {ap[0, k]:>9.2f} {ap[1, k]:>6.2f} {ap[2, k]:>6.2f} |"
            r = result["r3dm"].get(cls)
            if r:
                rr = r[k]
                row += (
                    f" {rr['AP_cd_' + recall.upper()]:>6.2f} {rr['ATS']:>6.2f} {rr['ASS']:>6.2f}"
                    f" {rr['AOS']:>6.2f} {rr['RODS_' + recall.upper()]:>6.2f}"
                )
            lines.append(row)
    extra = [m for m in ("bbox", "9dof") if m in result["metrics"]]
    if extra:
        lines.append("")
        lines.append(
            f"{'class':<11}{'IoU':>5} | {'measure':<9}"
            f" {'easy':>6} {'mod':>6} {'hard':>6} {'all':>6}"
        )
        for c, cls in enumerate(result["classes"]):
            for m in extra:
                res = result["metrics"][m]
                items = [(_LABELS[m], res[key])]
                if m == "bbox" and "aos_r40" in res:
                    items.append(("AOS", res["aos_r40" if key == "ap_r40" else "aos_r11"]))
                for name, ap in items:
                    for k in range(2):
                        lines.append(
                            f"{cls:<11}{res['min_overlaps'][k, c]:>5.2f} | "
                            f"{name + ('' if k == 0 else ' (l)'):<9}"
                            + "".join(f" {v:>6.2f}" for v in ap[c, :, k])
                        )
    lines.append(
        "Rows: strict then loose (l) minimum overlaps; R3DM centre score > 0.53 (d < 1.02 m), "
        "loose > 0.20 (d < 2.20 m)."
    )
    return "\n".join(lines)


def to_json(result: dict) -> dict:
    """JSON-ready summary: AP per metric / class / difficulty / overlap set (R11, R40), and R3DM."""
    out = {
        "num_frames": result["num_frames"],
        "classes": result["classes"],
        "ap": {},
        "r3dm": result["r3dm"],
    }
    for m, res in result["metrics"].items():
        if m == "cd":
            continue
        d = {}
        for c, cls in enumerate(res["classes"]):
            d[cls] = []
            for k in range(res["min_overlaps"].shape[0]):
                row = {"min_overlap": float(res["min_overlaps"][k, c])}
                for di, dn in enumerate(res["difficulties"]):
                    row[f"{dn}_R11"] = float(res["ap_r11"][c, di, k])
                    row[f"{dn}_R40"] = float(res["ap_r40"][c, di, k])
                    if "aos_r40" in res:
                        row[f"aos_{dn}_R11"] = float(res["aos_r11"][c, di, k])
                        row[f"aos_{dn}_R40"] = float(res["aos_r40"][c, di, k])
                d[cls].append(row)
        out["ap"][m] = d
    return out
