"""``det6d-rt demo``: the shipped model on the built-in sloped scene (or a scan of one's own).

What a new user runs first, so it says plainly what ran and how well: the model (the zoo's
``det6d_car_sim`` when this install ships it; otherwise the random-weight demo artifact, exported once
into a cache folder, and a warning that its boxes mean nothing), the scene, every detection with its
yaw / pitch / roll in degrees beside the matched ground truth when the scene has labels, the cars it
missed, the median latency of each stage in milliseconds, and a picture (:mod:`det6d_rt.viz`; needs
matplotlib, the ``viz`` extra) whose path it prints. numpy + onnxruntime + the C++ ops: no torch,
except for the one-time export of the random-weight fallback.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from . import __version__

__all__ = ["SHIPPED_MODEL", "run_demo", "match_ground_truth"]

SHIPPED_MODEL = "det6d_car_sim"
MATCH_IOU = 0.1  # BEV IoU for pairing a detection with a labelled car in the printout


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "det6d_rt"


def _random_sources() -> List[Path]:
    """What the random-weight artifact is made of: the exporter, the model the weights are drawn
    for, the runtime's manifest contract, the config code and the shipped default config."""
    import det6d_export

    here = Path(__file__).resolve().parent
    files = sorted(Path(det6d_export.__file__).resolve().parent.glob("*.py"))
    files += sorted((here / "model").glob("*.py"))
    files += [here / "runtime" / "artifact.py", here / "config.py", here / "box_coder.py",
              here / "box_code.py"]
    return files + [here / "configs" / "det6d_car.yaml"]


def random_key(sources: Optional[List[Path]] = None) -> str:
    """Content hash (12 hex digits) of the version and the random artifact's source files: a commit
    that changes any of them gets a fresh export instead of a stale cached one."""
    h = hashlib.sha256(__version__.encode())
    for f in _random_sources() if sources is None else sources:
        h.update(f.name.encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:12]


def _random_artifact() -> Path:
    """Export the random-weight demo model once (needs the ``export`` extra: torch, onnx)."""
    from det6d_export.cli import main as export_main  # ImportError: handled by the caller

    artifact = cache_dir() / f"demo_det6d_car_seed0_{random_key()}.det6d"
    if not (artifact / "manifest.json").is_file():
        print(f"exporting the random-weight demo model (seed 0) to {artifact} ...")
        code = export_main(["--random-weights", "0", "-o", str(artifact), "--no-verify", "--quiet"])
        if code != 0:
            raise RuntimeError(f"det6d-export exited with {code}")
    return artifact


def _choose_model(artifact) -> Tuple[object, str]:
    """(artifact path or zoo name, how to name it in the printout)."""
    from . import zoo

    if artifact is not None:
        return artifact, str(artifact)
    if SHIPPED_MODEL in zoo.list():
        return SHIPPED_MODEL, f"{SHIPPED_MODEL} (zoo: {zoo.path(SHIPPED_MODEL)})"
    return _random_artifact(), "random-weight demo model"


def match_ground_truth(boxes: np.ndarray, scores: np.ndarray, gt_boxes: np.ndarray,
                       min_iou: float = MATCH_IOU, names=None, gt_names=None) -> np.ndarray:
    """Greedy one-to-one pairing by score: (K,) index of each detection's ground-truth box (-1:
    none), the best-overlapping free box at BEV IoU ≥ `min_iou` (of the same class when both
    `names` and `gt_names` are given)."""
    from .ops import iou_bev

    match = np.full(len(boxes), -1, dtype=np.int64)
    if len(boxes) == 0 or len(gt_boxes) == 0:
        return match
    iou = iou_bev(np.asarray(boxes, np.float32), np.asarray(gt_boxes, np.float32))
    if names is not None and gt_names is not None:
        same = np.asarray(names, dtype=str)[:, None] == np.asarray(gt_names, dtype=str)[None, :]
        iou = np.where(same, iou, -1.0)
    free = np.ones(len(gt_boxes), bool)
    for k in np.argsort(-np.asarray(scores), kind="stable"):
        cand = np.where(free, iou[k], -1.0)
        j = int(np.argmax(cand))
        if cand[j] >= min_iou:
            match[k], free[j] = j, False
    return match


def _load_scan(scan: Path) -> np.ndarray:
    if scan.suffix == ".npy":
        return np.load(scan, allow_pickle=False)
    from .data.kitti import read_velodyne

    return read_velodyne(scan)


def _user_scene(scan: Path, calib_path: Optional[Path], label_path: Optional[Path]):
    from .data.calib import Calibration

    points = _load_scan(scan)
    calib = Calibration.from_file(calib_path) if calib_path is not None else None
    gt_boxes, gt_names = np.zeros((0, 9), np.float32), np.zeros(0, str)
    if label_path is not None:
        if calib is None:
            raise ValueError(f"--label {label_path}: a KITTI label is in camera coordinates; "
                             "expected --calib with it")
        from .data.kitti import anno_to_lidar_boxes, read_label

        anno = read_label(label_path)
        keep = np.asarray(anno["name"]) != "DontCare"
        sub = {k: (np.asarray(v)[keep] if np.ndim(v) else v) for k, v in anno.items()}
        gt_boxes = anno_to_lidar_boxes(sub, calib).astype(np.float32)
        gt_names = np.asarray(sub["name"], dtype=str)
    return points, gt_boxes, gt_names, calib, scan.name


def _deg(v: float) -> str:
    """Degrees in (-180, 180] (the decoder's yaw bins span [0, 2π))."""
    d = float(np.degrees(v))
    d = d - 360.0 * np.ceil((d - 180.0) / 360.0)
    return f"{d:6.1f}"


def _print_detections(res, gt_boxes: np.ndarray, gt_names: np.ndarray, top: int) -> None:
    from .ops import iou_3d

    has_gt = len(gt_boxes) > 0
    match = match_ground_truth(res.boxes, res.scores, gt_boxes, names=res.names,
                               gt_names=gt_names)
    head = (f"{'#':>3} {'class':8s} {'score':>5s}  {'x':>6s} {'y':>6s} {'z':>5s}  {'dx':>4s} "
            f"{'dy':>4s} {'dz':>4s}  {'yaw':>6s} {'pitch':>6s} {'roll':>6s}")
    if has_gt:
        head += f"  | {'truth':10s} {'yaw':>6s} {'pitch':>6s} {'roll':>6s} {'IoU3D':>5s}"
    print(head)
    for k in range(min(top, len(res))):
        b = res.boxes[k]
        line = (f"{k:3d} {res.names[k]:8s} {res.scores[k]:5.2f}  {b[0]:6.1f} {b[1]:6.1f} "
                f"{b[2]:5.1f}  {b[3]:4.1f} {b[4]:4.1f} {b[5]:4.1f}  {_deg(b[6])} {_deg(b[7])} "
                f"{_deg(b[8])}")
        if has_gt:
            j = match[k]
            if j >= 0:
                g = gt_boxes[j]
                iou = float(iou_3d(b[None].astype(np.float32), g[None].astype(np.float32))[0, 0])
                line += (f"  | {gt_names[j] + ' ' + str(j):10s} {_deg(g[6])} {_deg(g[7])} "
                         f"{_deg(g[8])} {iou:5.2f}")
            else:
                line += "  | (no labelled object)"
        print(line)
    if len(res) > top:
        print(f"    ... {len(res) - top} more (--top)")
    if has_gt:
        found = set(match[match >= 0].tolist())
        missed = [j for j in range(len(gt_boxes)) if j not in found]
        cars = int(np.count_nonzero(gt_names == "Car"))
        print(f"ground truth: {len(gt_boxes)} labelled objects ({cars} Car); "
              f"{len(gt_boxes) - len(missed)} matched at BEV IoU >= {MATCH_IOU}, "
              f"{len(missed)} missed" + (":" if missed else ""))
        for j in missed:
            g = gt_boxes[j]
            print(f"    {gt_names[j]} {j} at x {g[0]:.1f} y {g[1]:.1f} (pitch {_deg(g[7]).strip()}°, "
                  f"roll {_deg(g[8]).strip()}°)")


def run_demo(scan: Optional[Path] = None, *, artifact=None, calib: Optional[Path] = None,
             label: Optional[Path] = None, picture: Optional[Path] = None,
             threads: Optional[int] = None, repeats: int = 10, top: int = 15,
             no_picture: bool = False, precision: str = "fp32") -> int:
    """The ``det6d-rt demo`` command; returns the exit status (0 ok, 1 bad input, 2 missing
    package)."""
    from .runtime import ArtifactError, Detector

    try:
        model, model_name = _choose_model(artifact)
    except ImportError as e:
        print(f"det6d-rt demo: no trained model ships in this install and the random-weight "
              f"fallback cannot be exported ({e}); pip install \".[export]\"", file=sys.stderr)
        return 2
    try:
        det = Detector(model, num_threads=threads, precision=precision)
    except (ArtifactError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    try:
        if scan is None:
            from .sim.demo import load_demo_scene

            s = load_demo_scene()
            points, gt_boxes, gt_names, cal, scene_name = (
                s.points, s.gt_boxes, s.gt_names, s.calib, s.description)
            image_shape = s.image_shape
        else:
            if not Path(scan).is_file():
                print(f"error: {scan}: scan not found", file=sys.stderr)
                return 1
            points, gt_boxes, gt_names, cal, scene_name = _user_scene(Path(scan), calib, label)
            image_shape = (375, 1242)  # KITTI's image size: the FOV crop's image when no image
    except (ValueError, TypeError, OSError, KeyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    fov = bool(det.manifest["config"].get("DATA_CONFIG", {}).get("FOV_POINTS_ONLY", False))
    kw = {"calib": cal, "image_shape": image_shape} if (fov and cal is not None) else {}

    src = det.manifest.get("source", {})
    meta = src.get("checkpoint_meta", {}) or {}
    if src.get("random_weights"):
        print("NOTE: RANDOM weights (no trained model ships in this install): the boxes below "
              "mean nothing.")
    trained = "" if src.get("random_weights") else (
        # the checkpoint's own counter: a run resumed from weights with a fresh optimiser restarts it
        f", checkpoint iteration {meta['it']}" if "it" in meta else "")
    print(f"model    {model_name}{trained}")
    card = Path(det.path) / "README.md"
    if card.is_file():  # a zoo model's card: its title line says what state the model is in
        title = next((l.lstrip("# ").strip() for l in card.read_text(encoding="utf-8").splitlines()
                      if l.startswith("# ")), "")
        print(f"card     {card}" + (f": {title}" if title else ""))
    try:
        det.run(points, **kw)  # warm-up; also where a malformed scan is refused
    except (ValueError, TypeError) as e:
        print(f"error: {scene_name}: {e}", file=sys.stderr)
        return 1
    runs = [det.run(points, **kw) for _ in range(max(1, repeats))]
    res = runs[-1]
    stages: Dict[str, float] = {}
    for key in res.timings:
        stages[key] = float(np.median([r.timings.get(key, np.nan) for r in runs]))
    print(f"scene    {scene_name}: {res.num_input} points, {res.num_in_range} in range"
          + (" and the camera field of view" if kw else "")
          + (f"; {res.num_dropped} dropped (non-finite or beyond 10 km)" if res.num_dropped else ""))
    total = stages.pop("total", float("nan"))
    print(f"latency  {total:.1f} ms median of {len(runs)} runs on {det.num_threads} threads, "
          f"{res.precision}: "
          + ", ".join(f"{k} {v:.1f} ms" for k, v in stages.items()))
    print(f"{len(res)} detections (angles in degrees; yaw about z, pitch about y, roll about x):")
    _print_detections(res, gt_boxes, gt_names, top)
    if no_picture:
        return 0
    from .sim.cli import missing_package

    why = missing_package("matplotlib", "the demo's picture")
    if why:
        print(f"picture  not drawn: {why}")
        return 0
    from . import viz

    if picture is None:
        stem = "demo_scene" if scan is None else Path(scan).stem
        picture = cache_dir() / "demo" / f"{stem}.png"
    title = f"{model_name.split(' (')[0]} on {scene_name}"
    path = viz.save_frame(picture, points, res, gt_boxes=gt_boxes, gt_names=gt_names, title=title)
    print(f"picture  {path}")
    return 0
