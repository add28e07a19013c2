"""Evaluate a model (artifact folder or zoo name) on the held-out test sets, in the paper's layout.

    python benchmarks/eval_zoo.py ARTIFACT_OR_NAME --data ROOT
        [--sets sim_flat sim_slopes sim_overpass sim_flat_warped] [--kitti DIR]
        [--angles=-10,-5,0,5,10,15,20,25,30] [--no-curve] [--cache DIR] [--curve PNG]
        [--max-frames N] [--threads N] [--out table.md] [--json results.json]

ROOT holds the folders written by ``benchmarks/zoo_data.py`` (split file ``ImageSets/test.txt``).
Every frame runs through :class:`det6d_rt.Detector` (the artifact, not the torch model): the camera
FOV crop when the model's config has ``FOV_POINTS_ONLY``, detections become KITTI annos with the
frame's calibration (:func:`det6d_rt.data.kitti.lidar_boxes_to_anno`, 2D boxes clipped to the image:
its PNG size when ``image_2`` exists, else KITTI's 375 × 1242; boxes outside the image left out as in
a KITTI result file), scored by :func:`det6d_rt.eval.evaluate`.

Per set: Car 3D AP R40 at IoU 0.7 (easy / moderate / hard), BEV AP moderate, the R3DM row at the
strict centre score (AP_cd, ATS, ASS, AOS, RODS), and the mean |Δ yaw|, |Δ pitch|, |Δ roll| (rad)
over the R3DM true positives. Beside each, the *ceiling*: the ground truth itself scored as
detections (score 1) — what a perfect detector reaches under the KITTI threshold sampling (≥ 99
moderate AP needs ~40 frames; the real KITTI sample frames are far too few). ``--kitti DIR`` adds
the real frames of ``DIR/training`` that have labels and a scan, with the found / missed car
counts at BEV IoU 0.5 (greedy by score, cars inside the model's x / y range), and the same frames
warped as SlopedKITTI (``det6d-make-sloped`` defaults, seed 7204; set ``kitti_sloped``).

The AP-vs-slope curve: ``sim_flat`` warped by ``det6d-make-sloped`` at each fixed angle of
``--angles`` (hinge distance U[14, 30] m as SlopedKITTI, seed 7204, cached under ``--cache``,
default ``ROOT/sim_flat_angles``), evaluated the same way, drawn to ``--curve`` (default next to
``--out``, else ``ROOT/ap_vs_slope.png``) with the paper's figures as stated in issue 11 ("Det6D loses
15 % at 20°, the others up to 45 %") as labelled reference marks.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

DEFAULT_SETS = ("sim_flat", "sim_slopes", "sim_overpass", "sim_flat_warped")
DEFAULT_ANGLES = (-10, -5, 0, 5, 10, 15, 20, 25, 30)
KITTI_IMAGE_SHAPE = (375, 1242)
WARP_SEED = 7204  # benchmarks/zoo_data.py's warp seed: the same hinge draws as sim_flat_warped
# The paper's AP-vs-slope statement as issue 11 quotes it (retention of the 0° AP at 20°).
PAPER_MARKS = ((20.0, 85.0, "Det6D (paper): −15 % at 20°"),
               (20.0, 55.0, "other detectors (paper): up to −45 %"))

__all__ = [
    "count_found",
    "evaluate_folder",
    "format_markdown",
    "frame_ids",
    "gt_as_detections",
    "main",
    "run_frames",
    "slope_curve",
    "summarize",
]


def frame_ids(folder: Path) -> List[str]:
    """The frames of a test folder: ``ImageSets/test.txt``, else ``split.txt``, else the labels."""
    from det6d_rt.eval.io import read_split

    for f in (folder / "ImageSets" / "test.txt", folder / "split.txt"):
        if f.is_file():
            return read_split(f)
    if not (folder / "label_2").is_dir():
        raise FileNotFoundError(f"{folder}: expected ImageSets/test.txt, split.txt or label_2/")
    return sorted(p.stem for p in (folder / "label_2").glob("*.txt"))


def _scan(folder: Path, fid: str) -> Optional[Path]:
    for sub in ("velodyne", "velodyne_reduced"):
        p = folder / sub / f"{fid}.bin"
        if p.is_file():
            return p
    return None


def run_frames(det, folder: Path, ids: Sequence[str], image_dir: Optional[Path] = None):
    """({fid: gt anno}, {fid: dt anno}, [Detector ms per frame], {fid: Calibration}) of `det`
    on `ids` of `folder` (image sizes from `image_dir`, default ``folder/image_2``)."""
    from det6d_rt.data.calib import Calibration
    from det6d_rt.data.kitti import in_image, lidar_boxes_to_anno, read_label, read_velodyne
    from det6d_rt.eval.io import png_shape

    fov = bool(det.manifest["config"].get("DATA_CONFIG", {}).get("FOV_POINTS_ONLY", False))
    names = np.asarray(det.class_names)
    gts, dts, ms, calibs = {}, {}, [], {}
    for fid in ids:
        scan = _scan(folder, fid)
        if scan is None:
            raise FileNotFoundError(f"{folder}: frame {fid} has no velodyne/ or "
                                    "velodyne_reduced/ scan")
        calib = calibs[fid] = Calibration.from_file(folder / "calib" / f"{fid}.txt")
        img = (image_dir or folder / "image_2") / f"{fid}.png"
        shape = (png_shape(img) if img.is_file() else None) or KITTI_IMAGE_SHAPE
        d = det.run(read_velodyne(scan), calib=calib if fov else None,
                    image_shape=shape if fov else None)
        ms.append(d.timings.get("total", float("nan")))
        gts[fid] = read_label(folder / "label_2" / f"{fid}.txt")
        # As in a KITTI result file (det6d_rt.data.kitti.result_lines): boxes outside image 2
        # are left out (KITTI evaluates the camera's view; their clipped 2D box is empty).
        keep = in_image(d.boxes, calib, shape)
        dts[fid] = lidar_boxes_to_anno(d.boxes[keep], calib, names[d.labels[keep] - 1],
                                       d.scores[keep], image_shape=shape)
    return gts, dts, ms, calibs


def gt_as_detections(gt: dict) -> dict:
    """The labelled objects (DontCare left out) as detections of score 1: the ceiling."""
    keep = np.asarray(gt["name"]) != "DontCare"
    out = {k: np.asarray(v)[keep] for k, v in gt.items()}
    out["score"] = np.ones(int(keep.sum()))
    return out


def summarize(result: dict, gts: Dict[str, dict], dts: Dict[str, dict], cls: str = "Car") -> dict:
    """Flat figures of one :func:`det6d_rt.eval.evaluate` result (percent; errors in rad)."""
    from det6d_rt.eval.io import normalize_anno
    from det6d_rt.eval.r3dm import tp_errors

    c = result["classes"].index(cls)
    m3, mb = result["metrics"]["3d"], result["metrics"]["bev"]
    out = {"frames": result["num_frames"],
           "3d_easy": float(m3["ap_r40"][c, 0, 0]), "3d_mod": float(m3["ap_r40"][c, 1, 0]),
           "3d_hard": float(m3["ap_r40"][c, 2, 0]), "bev_mod": float(mb["ap_r40"][c, 1, 0]),
           "iou_3d": float(m3["min_overlaps"][0, c])}
    r = result["r3dm"][cls][0]
    out.update(AP_cd=r["AP_cd_R40"], ATS=r["ATS"], ASS=r["ASS"], AOS=r["AOS"], RODS=r["RODS_R40"],
               num_tp=r["num_tp"])
    # Mean angle errors over the same true positives as ATS / ASS / AOS (the first-pass matching
    # of the strict centre-distance row, difficulty "all").
    pairs = result["metrics"]["cd"]["tp_pairs"][c][0][0]
    ids = result["frame_ids"]
    errs = []
    for fid, (gi, dj) in zip(ids, pairs):
        if len(gi):
            g = normalize_anno(gts[fid], "gt")
            d = normalize_anno(dts[fid], "dt")
            errs.append(tp_errors(g, d, gi, dj)[2])
    e = np.concatenate(errs) if errs else np.full((0, 3), np.nan)
    mean = e.mean(axis=0) if len(e) else np.full(3, np.nan)
    out.update(yaw_err=float(mean[0]), pitch_err=float(mean[1]), roll_err=float(mean[2]))
    return out


def count_found(gts: Dict[str, dict], dts: Dict[str, dict], calibs=None, pc_range=None,
                iou: float = 0.5, cls: str = "Car") -> dict:
    """Labelled cars found / missed at BEV IoU ≥ `iou` (each detection matches at most one car,
    greedily by score). Cars whose LiDAR centre lies outside `pc_range`'s x / y are not counted
    (the model never sees them)."""
    from det6d_rt.data.kitti import anno_to_lidar_boxes
    from det6d_rt.eval.overlaps import bev_overlap

    found = missed = outside = 0
    for fid, g in gts.items():
        d = dts[fid]
        gk = np.asarray(g["name"]) == cls
        dk = np.asarray(d["name"]) == cls
        gsub = {k: np.asarray(v)[gk] for k, v in g.items()}
        dsub = {k: np.asarray(v)[dk] for k, v in d.items()}
        counted = np.ones(int(gk.sum()), dtype=bool)
        if pc_range is not None and counted.any():
            lidar = anno_to_lidar_boxes(gsub, calibs[fid])
            x, y = lidar[:, 0], lidar[:, 1]
            counted = ((x >= pc_range[0]) & (x < pc_range[3]) & (y >= pc_range[1])
                       & (y < pc_range[4]))
        outside += int((~counted).sum())
        hit = np.zeros(len(counted), dtype=bool)
        if len(dsub["name"]) and counted.any():
            ov = bev_overlap(gsub, dsub)
            for j in np.argsort(-dsub["score"], kind="stable"):
                cand = np.where(~hit & counted & (ov[:, j] >= iou), ov[:, j], -1.0)
                if cand.max() >= iou:
                    hit[int(cand.argmax())] = True
        found += int((hit & counted).sum())
        missed += int((~hit & counted).sum())
    return {"cars": found + missed, "found": found, "missed": missed, "outside_range": outside}


def _labels(folder: Path, ids: Sequence[str]):
    from det6d_rt.data.calib import Calibration
    from det6d_rt.data.kitti import read_label

    gts = {f: read_label(folder / "label_2" / f"{f}.txt") for f in ids}
    return gts, {f: Calibration.from_file(folder / "calib" / f"{f}.txt") for f in ids}


def evaluate_folder(det, folder: Path, ids: Sequence[str], *, counts: bool = False,
                    pc_range=None, image_dir: Optional[Path] = None) -> dict:
    """Model and ceiling figures of one folder (``counts``: also found / missed cars). `det`
    None: the ceiling only (no model run; `pc_range` bounds the counted cars then)."""
    from det6d_rt.eval import evaluate

    t0 = time.perf_counter()
    if det is not None:
        gts, dts, ms, calibs = run_frames(det, folder, ids, image_dir)
        pc_range = list(det.pipeline.point_cloud_range)
    else:
        (gts, calibs), dts, ms = _labels(folder, ids), None, []
    t_run = time.perf_counter() - t0
    ceil = {f: gt_as_detections(g) for f, g in gts.items()}
    out = {"folder": str(folder), "frames": len(ids),
           "detector_ms_p50": float(np.median(ms)) if ms else float("nan"),
           "run_s": t_run,
           "model": summarize(evaluate(gts, dts, classes=("Car",)), gts, dts) if dts else None,
           "ceiling": summarize(evaluate(gts, ceil, classes=("Car",)), gts, ceil)}
    if counts:
        if dts:
            out["model"]["counts"] = count_found(gts, dts, calibs, pc_range)
        out["ceiling"]["counts"] = count_found(gts, ceil, calibs, pc_range)
    return out


def _warp(src: Path, cache: Path, ids: Sequence[str], angles: Sequence[float]) -> None:
    """``det6d-make-sloped`` of `src`'s `ids` (seed 7204): fixed-angle variants under
    `cache`/angle_<deg>/, or with no `angles` the SlopedKITTI defaults into `cache` itself. A
    variant whose ``split.txt`` already lists `ids` is kept."""
    from det6d_rt.cli_eval import main_make_sloped
    from det6d_rt.eval.io import read_split

    def ok(folder: Path) -> bool:
        f = folder / "split.txt"
        return f.is_file() and read_split(f) == list(ids)

    todo = [a for a in angles if not ok(cache / f"angle_{float(a):g}")]
    if (not todo if angles else ok(cache)):
        return
    cache.mkdir(parents=True, exist_ok=True)
    split = cache / "frames.txt"
    split.write_text("".join(f"{i}\n" for i in ids))
    argv = [str(src), str(cache), "--split", str(split), "--seed", str(WARP_SEED)]
    if todo:
        argv.append("--angles=" + ",".join(f"{float(a):g}" for a in todo))
    rc = main_make_sloped(argv)
    if rc != 0:
        raise RuntimeError(f"det6d-make-sloped failed (exit {rc}) writing {cache}")


def slope_curve(det, flat: Path, ids: Sequence[str], angles: Sequence[float],
                cache: Path) -> List[dict]:
    """Model / ceiling figures of `flat` warped at each angle (deg); `det` None: ceiling only."""
    _warp(flat, cache, ids, angles)
    rows = []
    for a in angles:
        r = evaluate_folder(det, cache / f"angle_{float(a):g}", ids)
        r["angle_deg"] = float(a)
        rows.append(r)
    return rows


def plot_curve(rows: List[dict], path: Path, title: str) -> Path:
    from det6d_rt import viz

    ang = np.array([r["angle_deg"] for r in rows])
    ap = np.array([r["model"]["3d_mod"] if r["model"] else np.nan for r in rows])
    ceil = np.array([r["ceiling"]["3d_mod"] for r in rows])
    fig = viz.new_figure(figsize=(12, 4.5), dpi=110)
    a1, a2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    a1.plot(ang, ap, "o-", label="this model")
    a1.plot(ang, ceil, "k--", lw=0.8, label="ceiling (ground truth as detections)")
    a1.set_xlabel("slope angle (deg)")
    a1.set_ylabel("Car 3D AP R40 @0.7, moderate")
    a1.set_ylim(0, 105)
    a1.legend(loc="lower left")
    a1.grid(alpha=0.3)
    zero = np.flatnonzero(ang == 0)
    if len(zero) and np.isfinite(ap[zero[0]]) and ap[zero[0]] > 0:
        a2.plot(ang, 100 * ap / ap[zero[0]], "o-", label="this model")
    for x, y, lab in PAPER_MARKS:
        a2.plot([x], [y], marker="D" if "Det6D" in lab else "v", ls="none", ms=9, label=lab)
    a2.axhline(100, color="0.6", lw=0.8)
    a2.set_xlabel("slope angle (deg)")
    a2.set_ylabel("AP relative to 0° (%)")
    a2.set_ylim(0, 130)
    a2.set_xlim(a1.get_xlim())
    a2.legend(loc="lower left", fontsize=8)
    a2.grid(alpha=0.3)
    fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path


def _f(v, nd=2) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{nd}f}"


_HEAD = ("| set | frames | | 3D easy | 3D mod | 3D hard | BEV mod | AP_cd | ATS | ASS | AOS | RODS "
         "| yaw err | pitch err | roll err | TP |")


def _row(name: str, frames, what: str, s: dict) -> str:
    cells = [name, str(frames), what] + [_f(s[k]) for k in (
        "3d_easy", "3d_mod", "3d_hard", "bev_mod", "AP_cd", "ATS", "ASS", "AOS", "RODS")]
    cells += [_f(s[k], 3) for k in ("yaw_err", "pitch_err", "roll_err")] + [str(s["num_tp"])]
    return "| " + " | ".join(cells) + " |"


def format_markdown(res: dict) -> str:
    lines = [f"### {res['model']}: Car, KITTI AP R40 (3D at IoU 0.7), R3DM strict row",
             "",
             (f"Runtime `det6d_rt.Detector` ({res['threads']} threads)" if res["threads"]
              else "No model run") + f" on {res['machine']}; "
             f"{res['date']}. Errors: mean |Δ| (rad) over the R3DM true positives. "
             "*ceiling* = the ground truth scored as detections (score 1).",
             "", _HEAD, "|" + "---|" * 16]
    for name, r in res["sets"].items():
        if r["model"]:
            lines.append(_row(name, r["frames"], "model", r["model"]))
        lines.append(_row(name, r["frames"], "ceiling", r["ceiling"]))
    if res["threads"]:
        lines += ["", "Detector p50 per frame: " + ", ".join(
            f"{n} {_f(r['detector_ms_p50'], 0)} ms" for n, r in res["sets"].items())]
    kitti = [(n, r) for n, r in res["sets"].items() if "counts" in r["ceiling"]]
    if kitti:
        lines += ["", ("Real KITTI frames: labelled cars inside the model's x / y range, found "
                       "at BEV IoU 0.5 (greedy by score)"), "",
                  "| set | frames | cars | found | missed | ceiling found | outside range |",
                  "|---|---|---|---|---|---|---|"]
        for n, k in kitti:
            cc = k["ceiling"]["counts"]
            c = k["model"]["counts"] if k["model"] else {key: "–" for key in cc}
            lines.append(f"| {n} | {k['frames']} | {cc['cars']} | {c['found']} | {c['missed']} "
                         f"| {cc['found']} | {cc['outside_range']} |")
    if res.get("slope"):
        lines += ["", (f"AP vs slope: sim_flat warped at fixed angles ({res['slope_frames']} "
                       "frames, hinge U[14, 30] m); picture: " + res.get("curve", "–")), "",
                  ("| angle (deg) | 3D mod | BEV mod | RODS | pitch err | AP / AP(0°) (%) "
                   "| ceiling 3D mod |"), "|---|---|---|---|---|---|---|"]
        base = next((r["model"]["3d_mod"] for r in res["slope"]
                     if r["angle_deg"] == 0 and r["model"]), None)
        for r in res["slope"]:
            m = r["model"] or {key: float("nan") for key in r["ceiling"]}
            rel = 100 * m["3d_mod"] / base if base else float("nan")
            lines.append(f"| {r['angle_deg']:g} | {_f(m['3d_mod'])} | {_f(m['bev_mod'])} | "
                         f"{_f(m['RODS'])} | {_f(m['pitch_err'], 3)} | {_f(rel, 1)} | "
                         f"{_f(r['ceiling']['3d_mod'])} |")
    return "\n".join(lines) + "\n"


CARD_BEGIN = "<!-- eval_zoo.py: begin -->"
CARD_END = "<!-- eval_zoo.py: end -->"


def write_card_section(card: Path, table: str) -> Path:
    """Put `table` between the card's markers (the rest of the card is left as written)."""
    text = card.read_text(encoding="utf-8") if card.is_file() else ""
    block = f"{CARD_BEGIN}\n{table.rstrip()}\n{CARD_END}"
    if CARD_BEGIN in text and CARD_END in text.split(CARD_BEGIN, 1)[1]:
        head, rest = text.split(CARD_BEGIN, 1)
        text = head + block + rest.split(CARD_END, 1)[1]
    else:
        text = (text.rstrip() + "\n\n" if text.strip() else "") + block + "\n"
    card.parent.mkdir(parents=True, exist_ok=True)
    card.write_text(text, encoding="utf-8")
    return card


def _angles(text: str) -> List[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--angles: expected comma-separated degrees, got {text!r}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("model", nargs="?",
                    help="artifact folder (det6d-export) or a det6d_rt.zoo model name")
    ap.add_argument("--ceiling-only", action="store_true",
                    help="no model: only the ground truth scored as detections, per set")
    ap.add_argument("--data", required=True, type=Path,
                    help="folder of the test sets (benchmarks/zoo_data.py OUT)")
    ap.add_argument("--sets", nargs="*", default=list(DEFAULT_SETS),
                    help="sub-folders of --data to evaluate (default: %(default)s)")
    ap.add_argument("--kitti", type=Path,
                    help="real KITTI folder with training/ (frames with labels and a scan)")
    ap.add_argument("--angles", type=_angles, default=list(DEFAULT_ANGLES),
                    help="fixed slope angles (deg) of the AP-vs-slope curve; write negative lists "
                    "with '=', e.g. --angles=-10,0,20 (default -10 … 30 step 5)")
    ap.add_argument("--no-curve", action="store_true", help="skip the AP-vs-slope curve")
    ap.add_argument("--cache", type=Path, help="folder of the fixed-angle warps "
                    "(default DATA/sim_flat_angles)")
    ap.add_argument("--curve", type=Path, help="PNG of the AP-vs-slope curve "
                    "(default: OUT's folder, else DATA, /ap_vs_slope.png)")
    ap.add_argument("--max-frames", type=int, help="first N frames of every set (smoke tests)")
    ap.add_argument("--threads", type=int, default=None, help="Detector threads (default: all)")
    ap.add_argument("--precision", default="fp32", choices=["fp32", "int8", "bf16", "auto"],
                    help="Detector(precision=...) (int8: the artifact's calibration; bf16: AMX)")
    ap.add_argument("--out", type=Path, help="write the markdown table here")
    ap.add_argument("--card", type=Path, help="a model card (README.md) whose section between "
                    f"'{CARD_BEGIN}' and '{CARD_END}' is replaced by the table (appended when "
                    "the markers are missing)")
    ap.add_argument("--json", type=Path, help="write every figure as JSON here")
    a = ap.parse_args(argv)
    if (a.model is None) != a.ceiling_only:
        ap.error("model: expected an artifact or zoo name, or --ceiling-only without one")
    if a.max_frames is not None and a.max_frames < 1:
        ap.error(f"--max-frames: expected >= 1, got {a.max_frames}")
    curve = not a.no_curve and bool(a.angles)
    if curve:
        from det6d_rt.sim.cli import missing_package

        msg = missing_package("matplotlib", "eval_zoo.py's AP-vs-slope picture (or --no-curve)")
        if msg:
            print(f"eval_zoo: {msg}", file=sys.stderr)
            return 2
    folders = {s: a.data / s for s in a.sets}
    if curve:
        folders.setdefault("sim_flat", a.data / "sim_flat")
    for s, f in folders.items():
        if not f.is_dir():
            ap.error(f"--data: expected a folder {f} (set {s!r}; make it with "
                     "benchmarks/zoo_data.py)")
    if a.kitti is not None and not (a.kitti / "training" / "label_2").is_dir():
        ap.error(f"--kitti: expected {a.kitti}/training/label_2/")

    from det6d_rt import Detector

    det = None if a.ceiling_only else Detector(str(a.model), num_threads=a.threads,
                                               precision=a.precision)
    # Without a model the cars counted on KITTI are bounded by the default Det6D range.
    pcr = None if det is not None else [0.0, -40.0, -3.0, 70.4, 40.0, 1.0]

    def ids_of(folder: Path) -> List[str]:
        ids = frame_ids(folder)
        return ids[: a.max_frames] if a.max_frames else ids

    res = {"model": str(a.model) if det else "ground truth only",
           "artifact": str(det.path) if det else None, "threads": det.num_threads if det else 0,
           "precision": det.precision if det else None,
           "machine": f"{platform.machine()} {platform.processor() or ''} "
                      f"{os.cpu_count()} CPUs".replace("  ", " "),
           "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "sets": {}}
    for s in a.sets:
        r = res["sets"][s] = evaluate_folder(det, folders[s], ids_of(folders[s]))
        print(f"{s}: 3D mod {_f(r['model']['3d_mod'] if r['model'] else None)} "
              f"(ceiling {r['ceiling']['3d_mod']:.2f})", file=sys.stderr)
    if a.kitti is not None:
        tr = a.kitti / "training"
        ids = [f for f in sorted(p.stem for p in (tr / "label_2").glob("*.txt"))
               if _scan(tr, f) is not None and (tr / "calib" / f"{f}.txt").is_file()]
        ids = ids[: a.max_frames] if a.max_frames else ids
        res["sets"]["kitti"] = evaluate_folder(det, tr, ids, counts=True, pc_range=pcr)
        # The same frames warped as SlopedKITTI (det6d-make-sloped defaults: hinge U[14, 30] m,
        # angle U[10°, 20°] uphill), cached beside the fixed-angle warps.
        warped = (a.cache or a.data / "sim_flat_angles") / "kitti_sloped"
        _warp(tr, warped, ids, [])
        res["sets"]["kitti_sloped"] = evaluate_folder(det, warped, ids, counts=True,
                                                      pc_range=pcr, image_dir=tr / "image_2")
    if curve:
        ids = ids_of(folders["sim_flat"])
        cache = a.cache or a.data / "sim_flat_angles"
        res["slope"] = slope_curve(det, folders["sim_flat"], ids, a.angles, cache)
        res["slope_frames"] = len(ids)
        png = a.curve or ((a.out.parent if a.out else a.data) / "ap_vs_slope.png")
        res["curve"] = str(plot_curve(res["slope"], png, f"{a.model}: AP vs slope "
                                      f"(sim_flat warped, {len(ids)} frames)"))
    table = format_markdown(res)
    print(table)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(table)
    if a.card:
        write_card_section(a.card, table)
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
