"""The seed paper's ablation on our own data: five models trained on flat simulated worlds, tested on
sloped ones — one command, resumable.

    python benchmarks/experiments.py DATA --runs RUNS [--rows 1 2 3 4 5] [--epochs E]
        [--batch-size B] [--lr LR] [--max-iters N] [--threads T] [--kitti DIR]
        [--eval-frames N] [--angles=-10,-5,...,30] [--no-train] [--out benchmarks/EXPERIMENTS.md]

DATA holds the sets of ``benchmarks/zoo_data.py`` (``train`` and the test sets). Training uses only
the **flat** frames of ``DATA/train`` (their scene files say ``terrain_kind: flat``), gathered into
``RUNS/data_flat`` (links, its own split and its own GT database, so no sloped object is ever pasted):
the KITTI analogue of the paper. Rows (the paper's Table, SlopedKITTI figures beside ours):

| row | model | G.O.B. | D.R. | Slope-Aug |
|---|---|---|---|---|
| 1 | 3DSSD-SASA box code (7-DoF) | – | – | – |
| 2 | same | – | – | official |
| 3 | direct pitch + roll regression | – | ✓ | official |
| 4 | Det6D ground-aware branch | ✓ | – | official |
| 5 | Det6D ground-aware branch | ✓ | – | improved (ours) |

Every row gets the same schedule (``--epochs``, ``--batch-size``, ``--lr``, seed 0) and is run by
``det6d-train`` into ``RUNS/rowN_<name>/`` — rerunning the command resumes an unfinished row from its
``latest.pth`` (exactly: schedule, RNG and iteration) and skips finished ones; then each row's final
checkpoint is exported (``det6d-export``) and evaluated through :class:`det6d_rt.Detector` by
``benchmarks/eval_zoo.py`` (every test set, the real KITTI frames with ``--kitti``, the fixed-angle
AP-vs-slope warps), and the results document is written: per set and row Car 3D / BEV AP R40 @0.7,
AP_cd, ATS, ASS, AOS, RODS, mean angle errors, the training time, the machine; the AP-vs-slope
picture of all rows; one sloped scene detected by rows 1 and 5.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
from harness import cpu_name  # noqa: E402
CONFIGS = REPO / "python" / "det6d_rt" / "configs"
TEST_SETS = ("sim_flat", "sim_slopes", "sim_overpass", "sim_flat_warped")

# The Slope-Aug blocks: the official De6D one (det6d_car.yaml) and our improved one
# (det6d_car_sim.yaml), read from the shipped configs so that they stay in step with them.
ROWS = {
    1: {"name": "sasa", "base": "3dssd_sasa_car", "slope_aug": None, "box_code": None,
        "label": "3DSSD-SASA box code (7-DoF)",
        "paper": {"3d_mod": 36.34, "AOS": 69.01, "RODS": 72.68, "yaw_err": 0.15, "pr_err": 0.33}},
    2: {"name": "sasa_slopeaug", "base": "3dssd_sasa_car", "slope_aug": "official",
        "box_code": None, "label": "3DSSD-SASA + Slope-Aug",
        "paper": {"3d_mod": 70.27, "AOS": 65.56, "RODS": 81.89, "yaw_err": 0.15, "pr_err": 0.34}},
    3: {"name": "direct", "base": "det6d_car", "slope_aug": "official",
        "box_code": {"ground_aware": False, "roll": "direct"},
        "label": "direct pitch + roll regression + Slope-Aug",
        "paper": {"3d_mod": 59.57, "AOS": 72.09, "RODS": 81.03, "yaw_err": 0.20, "pr_err": 0.15}},
    4: {"name": "det6d", "base": "det6d_car", "slope_aug": "official", "box_code": None,
        "label": "Det6D ground-aware + Slope-Aug",
        "paper": {"3d_mod": 73.55, "AOS": 84.36, "RODS": 85.48, "yaw_err": 0.12, "pr_err": 0.05}},
    5: {"name": "det6d_improved", "base": "det6d_car", "slope_aug": "improved", "box_code": None,
        "label": "Det6D ground-aware + improved Slope-Aug (ours)", "paper": None},
}


def _yaml():
    import yaml  # a dependency of the package (configs)

    return yaml


def _load(name: str) -> dict:
    return _yaml().safe_load((CONFIGS / f"{name}.yaml").read_text())


def _aug_list(cfg: dict) -> List[dict]:
    return cfg["DATA_CONFIG"]["DATA_AUGMENTOR"]["AUG_CONFIG_LIST"]


def _slope_block(mode: str) -> dict:
    src = _load("det6d_car" if mode == "official" else "det6d_car_sim")
    block = next(a for a in _aug_list(src) if a["NAME"] == "slope_augmentation")
    if block.get("MODE") != mode:
        raise ValueError(f"slope_augmentation: expected MODE {mode!r} in the shipped config, got "
                         f"{block.get('MODE')!r}")
    return copy.deepcopy(block)


def row_config(row: int) -> dict:
    """The full config of a row: its base config with the row's Slope-Aug and box code."""
    spec = ROWS[row]
    cfg = copy.deepcopy(_load(spec["base"]))
    augs = [a for a in _aug_list(cfg) if a["NAME"] != "slope_augmentation"]
    if spec["slope_aug"]:
        at = next((i + 1 for i, a in enumerate(augs) if a["NAME"] == "gt_sampling"), 0)
        augs.insert(at, _slope_block(spec["slope_aug"]))  # after GT sampling, as in De6D
    cfg["DATA_CONFIG"]["DATA_AUGMENTOR"]["AUG_CONFIG_LIST"] = augs
    if spec["box_code"]:
        bc = cfg["MODEL"]["POINT_HEAD"]["TARGET_CONFIG"]["BOX_CODER_CONFIG"]
        bc.update(spec["box_code"])
    return cfg


def flat_training_folder(data: Path, runs: Path) -> Path:
    """RUNS/data_flat: the flat frames of DATA/train (links to its files, its own split)."""
    src = data / "train"
    out = runs / "data_flat"
    split = out / "ImageSets" / "train.txt"
    if split.is_file():
        return out
    ids = (src / "ImageSets" / "train.txt").read_text().split()
    flat = [i for i in ids
            if json.loads((src / "scenes" / f"{i}.json").read_text())["terrain_kind"] == "flat"]
    if not flat:
        raise SystemExit(f"{src}: no flat frames in ImageSets/train.txt (scenes/*.json)")
    out.mkdir(parents=True, exist_ok=True)
    for sub in ("velodyne", "label_2", "calib", "scenes"):
        link = out / sub
        if not link.exists():
            link.symlink_to((src / sub).resolve(), target_is_directory=True)
    split.parent.mkdir(exist_ok=True)
    tmp = split.with_suffix(".tmp")
    tmp.write_text("".join(f"{i}\n" for i in flat))
    os.replace(tmp, split)  # last: the folder counts as made only when the split exists
    return out


def _final_checkpoint(run: Path, epochs: int, max_iters: Optional[int]) -> Path:
    ck = run / "checkpoints"
    return ck / (f"checkpoint_it{max_iters}.pth" if max_iters else f"checkpoint_epoch{epochs}.pth")


def train_row(row: int, data_flat: Path, runs: Path, a) -> Path:
    spec = ROWS[row]
    run = runs / f"row{row}_{spec['name']}"
    run.mkdir(parents=True, exist_ok=True)
    final = _final_checkpoint(run, a.epochs, a.max_iters)
    if final.is_file():
        return final
    cfg_path = run / "config.yaml"
    cfg_path.write_text(_yaml().safe_dump(row_config(row), sort_keys=False))
    cmd = [sys.executable, "-m", "det6d_rt.train", str(cfg_path), "--data", str(data_flat),
           "--split", "train", "--out", str(run), "--epochs", str(a.epochs),
           "--batch-size", str(a.batch_size), "--seed", "0", "--threads", str(a.threads),
           "--workers", "0", "--no-progress", "--ckpt-every", str(a.ckpt_every)]
    if a.lr is not None:
        cmd += ["--lr", str(a.lr)]
    if a.max_iters:
        cmd += ["--max-iters", str(a.max_iters)]
    latest = run / "checkpoints" / "latest.pth"
    if latest.is_file():
        cmd += ["--resume", str(latest)]
    print(f"row {row}: {' '.join(cmd[2:])}", file=sys.stderr)
    rc = subprocess.call(cmd)
    if rc != 0 or not final.is_file():
        raise SystemExit(f"row {row}: det6d-train exited with {rc} before {final.name}; rerun "
                         "this command to resume it")
    return final


def step_hours(run: Path) -> Optional[float]:
    """Hours of training steps of a row: the log's step + load time of each iteration (its last
    record: a resumed run repeats the iterations after its checkpoint). Unlike a wall clock around
    det6d-train it survives a run stopped and resumed, and leaves out evaluation and pauses."""
    log = run / "log.jsonl"
    if not log.is_file():
        return None
    last = {}
    for line in log.read_text().splitlines():
        rec = json.loads(line)
        if "it" in rec and "step_s" in rec:
            last[rec["it"]] = rec["step_s"] + rec.get("load_s", 0.0)
    return sum(last.values()) / 3600 if last else None


def export_row(ckpt: Path, run: Path, verify: bool = True) -> Path:
    """det6d-export of a row's final checkpoint (verified against the torch model unless `verify`
    is False: a smoke run of a few iterations scores many boxes within 1e-7 of each other, and the
    end-to-end check then sees NMS break those ties differently)."""
    art = run / "artifact"
    if (art / "manifest.json").is_file() and (run / "artifact.from").is_file() and \
            (run / "artifact.from").read_text() == ckpt.name:
        return art
    rc = subprocess.call([sys.executable, "-m", "det6d_export.cli", str(ckpt), "-o", str(art),
                          "--quiet"] + ([] if verify else ["--no-verify"]))
    if rc != 0:
        raise SystemExit(f"{ckpt}: det6d-export exited with {rc}")
    (run / "artifact.from").write_text(ckpt.name)
    return art


def eval_key(run: Path, argv: List[str]) -> str:
    """What a row's results.json is of: the checkpoint its artifact came from and eval_zoo's
    command line, less the thread count (results do not depend on it)."""
    i = argv.index("--threads")
    return json.dumps({"from": (run / "artifact.from").read_text(),
                       "argv": argv[:i] + argv[i + 2:]})


def eval_argv(art: Path, run: Path, data: Path, runs: Path, a) -> List[str]:
    """eval_zoo's command line for a row (the test sets, the AP-vs-slope angles, the KITTI frames)."""
    argv = [str(art), "--data", str(data), "--sets", *TEST_SETS, "--json", str(run / "results.json"),
            "--cache", str(runs / "angles"), "--curve", str(run / "ap_vs_slope.png"),
            "--threads", str(a.threads), "--out", str(run / "results.md")]
    if a.kitti:
        argv += ["--kitti", str(a.kitti)]
    if a.eval_frames:
        argv += ["--max-frames", str(a.eval_frames)]
    if a.angles is not None:
        argv += [f"--angles={','.join(f'{v:g}' for v in a.angles)}"]
    return argv


def evaluate_row(art: Path, run: Path, data: Path, runs: Path, a) -> dict:
    """eval_zoo's results of the row, and the tilt check (``tilt``), each computed again only
    when the row's checkpoint or the command changed (or with --re-eval)."""
    import eval_zoo

    res_path = run / "results.json"
    argv = eval_argv(art, run, data, runs, a)
    # An evaluation is kept with the checkpoint it scored and its command line: rerunning the
    # command (e.g. to write the document once the last row is trained) reuses it (~6 min a row).
    key = eval_key(run, argv)
    stamp = run / "results.from"
    tilt = run / "tilt.json"
    fresh = a.re_eval or not (res_path.is_file() and stamp.is_file() and stamp.read_text() == key)
    if fresh:
        if eval_zoo.main(argv) != 0:
            raise SystemExit(f"{art}: eval_zoo failed")
        stamp.write_text(key)
    if fresh or not tilt.is_file():
        tilt.write_text(json.dumps(tilt_errors(art, data / "sim_slopes", a.eval_frames)))
    res = json.loads(res_path.read_text())
    res["tilt"] = json.loads(tilt.read_text())
    return res


def _frame(folder: Path, fid: str):
    """(scan (N, 4), calibration, Car boxes (G, 9) LiDAR) of one KITTI-layout frame."""
    from det6d_rt.data.calib import Calibration
    from det6d_rt.data.kitti import anno_to_lidar_boxes, read_label, read_velodyne

    calib = Calibration.from_file(folder / "calib" / f"{fid}.txt")
    anno = read_label(folder / "label_2" / f"{fid}.txt")
    cars = np.asarray(anno["name"]) == "Car"
    gt = anno_to_lidar_boxes({k: (np.asarray(v)[cars] if np.ndim(v) else v)
                              for k, v in anno.items()}, calib)
    return read_velodyne(folder / "velodyne" / f"{fid}.bin"), calib, gt


def tilt_errors(art: Path, folder: Path, max_frames: Optional[int] = None) -> dict:
    """The paper's qualitative claim as a number: on `folder` (sim_slopes), the angle between
    each detected car's up axis and the local ground's normal under it, over the detections
    matched to a labelled car (BEV IoU ≥ 0.5, greedy by score). The simulator puts every car on
    a plane fitted to the terrain under its footprint (``det6d_rt.sim.render._pose_on``), so a
    label's up axis is that ground normal, in the (tilted) sensor frame."""
    from det6d_rt import Detector
    from det6d_rt.boxes import rotation_matrices
    from det6d_rt.demo import match_ground_truth

    det = Detector(art)
    ids = (folder / "ImageSets" / "test.txt").read_text().split()[:max_frames]
    errs, ground = [], []
    for fid in ids:
        pts, calib, gt = _frame(folder, fid)
        res = det.run(pts, calib=calib, image_shape=(375, 1242))
        m = match_ground_truth(res.boxes, res.scores, gt, min_iou=0.5)
        k = np.flatnonzero(m >= 0)
        if not len(k):
            continue
        up_d = rotation_matrices(res.boxes[k, 6], res.boxes[k, 7], res.boxes[k, 8])[:, :, 2]
        up_g = rotation_matrices(gt[m[k], 6], gt[m[k], 7], gt[m[k], 8])[:, :, 2]
        errs.append(np.degrees(np.arccos(np.clip((up_d * up_g).sum(1), -1.0, 1.0))))
        ground.append(np.degrees(np.arccos(np.clip(up_g[:, 2], -1.0, 1.0))))
    e = np.concatenate(errs) if errs else np.zeros(0)
    g = np.concatenate(ground) if ground else np.zeros(0)
    return {"matched": int(e.size), "frames": len(ids),
            "mean_deg": float(e.mean()) if e.size else float("nan"),
            "median_deg": float(np.median(e)) if e.size else float("nan"),
            "ground_tilt_mean_deg": float(g.mean()) if g.size else float("nan")}


def _f(v, nd=2) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{nd}f}"


def write_document(results: Dict[int, dict], runs: Path, out: Path, a) -> None:
    """The results document at `out`; a hand-written reading of the results kept beside it
    (``<out stem>_reading.md``) is appended, so that regenerating the tables keeps it."""
    lines = ["# The paper's ablation on simulated data (issue 12)", "",
             f"Generated by `python benchmarks/experiments.py` on {cpu_name() or platform.machine()} "
             f"({os.cpu_count()} CPUs), {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}. "
             f"Training: the flat frames of the shipped model's training set only "
             f"({len((runs / 'data_flat' / 'ImageSets' / 'train.txt').read_text().split())} frames), "
             f"the same schedule for every row: {a.epochs} epochs, batch {a.batch_size}"
             + (f", stopped at {a.max_iters} iterations" if a.max_iters else "")
             + (f", LR {a.lr}" if a.lr else ", the config's LR") + ", seed 0 "
             "(\"step h\": hours of training steps, from the run's log). "
             "Paper figures: SlopedKITTI (3D AP R40 moderate, AOS and RODS at the 1 m centre "
             "threshold, yaw and pitch & roll errors in rad).", ""]
    missing = sorted(set(ROWS) - set(results))
    if missing:
        lines += [f"**Partial: rows {', '.join(map(str, sorted(results)))} of {len(ROWS)}** — rows "
                  f"{', '.join(map(str, missing))} are not trained yet (rerun the command to resume "
                  "them).", ""]
    for s in results[next(iter(results))]["sets"]:
        lines += [f"## {s}", "",
                  "| row | model | step h | 3D easy | 3D mod | 3D hard | BEV mod | AP_cd | ATS | "
                  "ASS | AOS | RODS | yaw err | pitch err | roll err | paper 3D mod / AOS / RODS |",
                  "|" + "---|" * 16]
        for row, res in results.items():
            m = res["sets"][s]["model"]
            p = ROWS[row]["paper"]
            paper = f"{p['3d_mod']} / {p['AOS']} / {p['RODS']}" if p else "—"
            lines.append(
                f"| {row} | {ROWS[row]['label']} | {_f(res.get('train_h'), 1)} | "
                + " | ".join(_f(m[k]) for k in ("3d_easy", "3d_mod", "3d_hard", "bev_mod", "AP_cd",
                                               "ATS", "ASS", "AOS", "RODS"))
                + " | " + " | ".join(_f(m[k], 3) for k in ("yaw_err", "pitch_err", "roll_err"))
                + f" | {paper} |")
        ceil = results[next(iter(results))]["sets"][s]["ceiling"]
        lines += ["", f"Ceiling (ground truth as detections): 3D mod {_f(ceil['3d_mod'])}; "
                  f"{results[next(iter(results))]['sets'][s]['frames']} frames.", ""]
    tilt = {r: res["tilt"] for r, res in results.items() if res.get("tilt")}
    if tilt:
        lines += ["## Is the predicted tilt the local ground's? (sim_slopes)", "",
                  "Angle between each detected car's up axis and the ground normal under it "
                  "(detections matched to labelled cars at BEV IoU ≥ 0.5); the mean tilt of that "
                  "ground from the sensor's up axis beside it.", "",
                  "| row | matched cars | mean (deg) | median (deg) | ground tilt mean (deg) |",
                  "|---|---|---|---|---|"]
        for r, t in tilt.items():
            lines.append(f"| {r} | {t['matched']} | {_f(t['mean_deg'])} | {_f(t['median_deg'])} "
                         f"| {_f(t['ground_tilt_mean_deg'])} |")
        lines.append("")
    # the pictures go beside the document (the run folders stay outside the repository)
    png = plot_rows(results, out.with_name(out.stem + "_ap_vs_slope.png"))
    if png:
        lines += ["## AP vs slope", "", f"![AP vs slope]({os.path.relpath(png, out.parent)})", ""]
    pic = scene_picture(results, runs, a.data, out.with_name(out.stem + "_scene.png"))
    if pic:
        lines += ["## One sloped scene, rows " + " and ".join(str(r) for r in pic[1]), "",
                  f"![scene]({os.path.relpath(pic[0], out.parent)})", ""]
    reading = out.with_name(out.stem + "_reading.md")
    if reading.is_file():
        lines += ["", reading.read_text().rstrip()]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(lines) + "\n")
    print(out)


def plot_rows(results: Dict[int, dict], path: Path) -> Optional[Path]:
    rows = {r: res["slope"] for r, res in results.items() if res.get("slope")}
    if not rows:
        return None
    from det6d_rt import viz

    fig = viz.new_figure(figsize=(12, 4.5), dpi=110)
    a1, a2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for r, slope in rows.items():
        ang = np.array([s["angle_deg"] for s in slope])
        ap = np.array([s["model"]["3d_mod"] for s in slope])
        a1.plot(ang, ap, "o-", label=f"row {r}: {ROWS[r]['label']}")
        z = np.flatnonzero(ang == 0)
        if len(z) and ap[z[0]] > 0:
            a2.plot(ang, 100 * ap / ap[z[0]], "o-", label=f"row {r}")
    a1.set_xlabel("slope angle (deg)")
    a1.set_ylabel("Car 3D AP R40 @0.7, moderate")
    a1.legend(fontsize=7)
    a2.set_xlabel("slope angle (deg)")
    a2.set_ylabel("AP relative to 0° (%)")
    a2.axhline(100, color="0.6", lw=0.8)
    for ax in (a1, a2):
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:  # a row with AP 0 at 0° has no relative curve
            ax.legend(fontsize=7)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path


def scene_picture(results: Dict[int, dict], runs: Path, data: Path, path: Path):
    """The first sim_slopes frame detected by row 1 and row 5 (or the first and last rows run):
    bird's-eye and side view per row, ground truth dashed. Returns (path, rows) or None."""
    if not results:
        return None
    rows = [1, 5] if {1, 5} <= set(results) else sorted({min(results), max(results)})
    from det6d_rt import Detector, viz

    folder = data / "sim_slopes"
    fid = (folder / "ImageSets" / "test.txt").read_text().split()[0]
    pts, calib, gt = _frame(folder, fid)
    fig = viz.new_figure(figsize=(16, 5.5 * len(rows)), dpi=90)
    for i, r in enumerate(rows):
        run = runs / f"row{r}_{ROWS[r]['name']}"
        det = Detector(run / "artifact")
        res = det.run(pts, calib=calib, image_shape=(375, 1242))
        viz.bev_view(fig.add_subplot(len(rows), 2, 2 * i + 1), pts, res.boxes, res.scores, gt,
                     ["Car"] * len(gt), extent=60.0, title=f"row {r}: {ROWS[r]['label']}")
        viz.side_view(fig.add_subplot(len(rows), 2, 2 * i + 2), pts, res.boxes, res.scores, gt,
                      ["Car"] * len(gt), plane="xz", band=12.0, horizontal=(0, 60),
                      exaggerate=2.5, title=f"row {r}: side view, |y| < 12 m", colorbar=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path, rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", type=Path, help="folder of benchmarks/zoo_data.py")
    ap.add_argument("--runs", type=Path, required=True, help="run folders (outside the repo)")
    ap.add_argument("--rows", type=int, nargs="*", default=sorted(ROWS))
    ap.add_argument("--epochs", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--max-iters", type=int, default=None)
    ap.add_argument("--ckpt-every", type=int, default=100)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--kitti", type=Path, default=None)
    ap.add_argument("--eval-frames", type=int, default=None, help="first N frames of every set")
    ap.add_argument("--angles", type=lambda t: [float(v) for v in t.split(",") if v.strip()],
                    default=None, help="AP-vs-slope angles (default eval_zoo's -10 … 30)")
    ap.add_argument("--no-train", action="store_true", help="evaluate finished rows only")
    ap.add_argument("--re-eval", action="store_true",
                    help="evaluate again even where a row's results are of its final checkpoint")
    ap.add_argument("--out", type=Path, default=HERE / "EXPERIMENTS.md")
    a = ap.parse_args(argv)
    bad = [r for r in a.rows if r not in ROWS]
    if bad:
        ap.error(f"--rows: expected values in {sorted(ROWS)}, got {bad}")
    for s in ("train", *TEST_SETS):
        if not (a.data / s).is_dir():
            ap.error(f"data: expected {a.data / s} (make it with benchmarks/zoo_data.py)")
    data_flat = flat_training_folder(a.data, a.runs)
    results = {}
    for row in a.rows:
        run = a.runs / f"row{row}_{ROWS[row]['name']}"
        final = _final_checkpoint(run, a.epochs, a.max_iters)
        if not a.no_train:
            final = train_row(row, data_flat, a.runs, a)
        if not final.is_file():
            print(f"row {row}: not trained yet ({final} missing)", file=sys.stderr)
            continue
        art = export_row(final, run, verify=not a.max_iters)
        res = evaluate_row(art, run, a.data, a.runs, a)
        res["train_h"] = step_hours(run)
        results[row] = res
    if results:
        write_document(results, a.runs, a.out, a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
