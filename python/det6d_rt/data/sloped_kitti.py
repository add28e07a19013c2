"""SlopedKITTI builder: a KITTI-layout folder → a sloped copy (``det6d-make-sloped SRC OUT``).

For every frame: read the scan, the labels and the calibration, turn the labelled objects into LiDAR
boxes, apply :func:`det6d_rt.data.augment.slope_augment`, and write the scan and the rewritten
labels (camera boxes, alpha and the 2D box re-projected with the calibration and clipped to the
image, pitch / roll columns appended; truncation / occlusion are kept; DontCare rows are copied
unchanged). The defaults follow the paper's SlopedKITTI: hinge distance U[14, 30] m, angle U[10°,
20°], smooth hinge, slope ahead. ``--angles -10,0,10,20,30`` writes fixed-angle variants
(``OUT/angle_<deg>/``) for the AP-vs-slope plot. Each output folder gets ``slope_params.json`` (what
was drawn, per frame) and a ``split.txt`` of its frames; the calibration files are copied.

Layout of SRC: either a KITTI root with ``training/`` or the split folder itself (``velodyne/`` or
``velodyne_reduced/``, ``label_2/``, ``calib/``, optional ``image_2/`` for image sizes).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from .augment import KITTI_GROUND_Z, slope_augment
from .calib import Calibration
from .kitti import (
    anno_to_lidar_boxes,
    lidar_boxes_to_anno,
    read_label,
    read_velodyne,
    write_label,
    write_velodyne,
)

__all__ = ["resolve_split_dir", "slope_frame", "build_sloped", "side_view", "main"]


def resolve_split_dir(src: Path) -> Path:
    src = Path(src)
    if (src / "training" / "label_2").is_dir():
        return src / "training"
    if (src / "label_2").is_dir():
        return src
    raise FileNotFoundError(
        f"{src}: no label_2 folder (expected SRC/label_2 or SRC/training/label_2)"
    )


def _scan_path(split_dir: Path, frame: str) -> Optional[Path]:
    for sub in ("velodyne", "velodyne_reduced"):
        p = split_dir / sub / f"{frame}.bin"
        if p.is_file():
            return p
    return None


def _image_shape(split_dir: Path, frame: str):
    from ..eval.io import png_shape

    return png_shape(split_dir / "image_2" / f"{frame}.png")


def slope_frame(
    points: np.ndarray,
    anno: Dict[str, np.ndarray],
    calib: Calibration,
    rng: np.random.Generator,
    image_shape=None,
    **slope_kwargs,
):
    """Slope one frame. Returns (points, new anno, params).

    The anno keeps its row order; DontCare rows stay as they are.
    """
    care = anno["name"] != "DontCare"
    boxes = anno_to_lidar_boxes({k: v[care] for k, v in anno.items()}, calib)
    new_pts, new_boxes, params = slope_augment(
        points, boxes, rng, return_params=True, **slope_kwargs
    )
    moved = lidar_boxes_to_anno(new_boxes, calib, anno["name"][care], image_shape=image_shape)
    out = {k: np.array(v, copy=True) for k, v in anno.items()}
    for k in ("bbox", "location", "dimensions", "rotation_y", "alpha", "pitch", "roll"):
        out[k] = out[k].astype(np.float64)
        out[k][care] = moved[k] + 0.0  # + 0.0 turns -0.0 into 0.0 in the files
    return new_pts.astype(np.float32), out, params


def build_sloped(
    src: Path,
    out: Path,
    *,
    frames: Optional[Sequence[str]] = None,
    seed: int = 0,
    distance=(14.0, 30.0),
    angle_deg=(10.0, 20.0),
    smooth: float = 4.0,
    mode: str = "improved",
    azimuth_deg=0.0,
    downhill_prob: float = 0.0,
    ground_z=KITTI_GROUND_Z,
    resimulate: bool = False,
    progress=None,
) -> List[str]:
    """Write a sloped copy of `src` into `out`; returns the frame ids written.

    The random draw of frame i uses ``numpy.random.default_rng([seed, i])``, so a frame's slope does
    not depend on which other frames are built.
    """
    split_dir = resolve_split_dir(src)
    out = Path(out)
    if frames is None:
        frames = sorted(p.stem for p in (split_dir / "label_2").glob("*.txt"))
    angle = np.deg2rad(angle_deg) if np.ndim(angle_deg) else float(np.deg2rad(angle_deg))
    azimuth = np.deg2rad(azimuth_deg) if np.ndim(azimuth_deg) else float(np.deg2rad(azimuth_deg))
    written, params_all = [], {}
    for i, f in enumerate(frames):
        scan = _scan_path(split_dir, f)
        if scan is None:
            raise FileNotFoundError(f"{split_dir}: no velodyne scan for frame {f}")
        calib = Calibration.from_file(split_dir / "calib" / f"{f}.txt")
        anno = read_label(split_dir / "label_2" / f"{f}.txt")
        rng = np.random.default_rng([seed, i])
        pts, new, params = slope_frame(
            read_velodyne(scan),
            anno,
            calib,
            rng,
            image_shape=_image_shape(split_dir, f),
            mode=mode,
            distance=distance,
            angle=angle,
            azimuth=azimuth,
            downhill_prob=downhill_prob,
            ground_z=ground_z,
            smooth=smooth if mode == "improved" else bool(smooth),
            resimulate=resimulate,
        )
        write_velodyne(out / "velodyne" / f"{f}.bin", pts)
        write_label(out / "label_2" / f"{f}.txt", new, with_pose=True)
        (out / "calib").mkdir(parents=True, exist_ok=True)
        shutil.copyfile(split_dir / "calib" / f"{f}.txt", out / "calib" / f"{f}.txt")
        params_all[f] = {
            k: (float(v) if isinstance(v, (float, np.floating)) else v) for k, v in params.items()
        }
        written.append(f)
        if progress is not None:
            progress(i + 1, len(frames))
    (out / "slope_params.json").write_text(
        json.dumps({"seed": seed, "frames": params_all}, indent=1)
    )
    (out / "split.txt").write_text("\n".join(written) + "\n")
    return written


def side_view(
    path: Path,
    before: np.ndarray,
    after: np.ndarray,
    boxes_before: np.ndarray,
    boxes_after: np.ndarray,
    title: str = "",
) -> None:
    """PNG of the x–z side view of a frame before and after (drawn by :mod:`det6d_rt.viz`)."""
    from .. import viz

    fig = viz.new_figure(figsize=(11, 3.6))
    ax = fig.add_subplot()
    for pts, bx, pc, bc, lab in ((before, boxes_before, "0.7", "0.4", "before"),
                                 (after, boxes_after, "tab:blue", "tab:red", "after")):
        viz.side_view(ax, pts, gt_boxes=bx, plane="xz", band=10.0, horizontal=(0.0, 70.0),
                      vertical=(-4.0, 16.0), point_colour=pc, box_colour=bc, label=lab,
                      max_points=30_000)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _range(text: str, name: str):
    vals = [float(v) for v in text.split(",")]
    if len(vals) not in (1, 2):
        raise argparse.ArgumentTypeError(f"{name}: expected a value or 'low,high', got {text!r}")
    return vals[0] if len(vals) == 1 else tuple(vals)


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="det6d-make-sloped", description=__doc__.split("\n\n")[0])
    p.add_argument("src", help="KITTI-layout folder (root with training/, or the split folder)")
    p.add_argument("out", help="output folder (velodyne/, label_2/ with pitch roll, calib/)")
    p.add_argument("--split", help="file of frame ids (default: every label file)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--distance",
        default="14,30",
        help="hinge distance (m): value or low,high (default %(default)s)",
    )
    p.add_argument(
        "--angle", default="10,20", help="slope angle (deg, > 0 uphill): value or low,high"
    )
    p.add_argument(
        "--angles",
        help="comma-separated fixed angles (deg), one variant folder each; "
        "write negative lists with '=', e.g. --angles=-10,0,10,20,30",
    )
    p.add_argument(
        "--azimuth",
        default="0",
        help="slope direction (deg, 0 = ahead, 90 = left): value or low,high",
    )
    p.add_argument("--downhill-prob", type=float, default=0.0)
    p.add_argument(
        "--smooth",
        type=float,
        default=4.0,
        help="arc length (m) of the transition; 0 = sharp hinge",
    )
    p.add_argument("--mode", choices=["improved", "official"], default="improved")
    p.add_argument(
        "--ground-z",
        default=str(KITTI_GROUND_Z),
        help="ground height at the hinge (m), or 'auto' to estimate it per frame "
        "(default %(default)s)",
    )
    p.add_argument(
        "--resimulate", action="store_true", help="drop moved points the sensor could not see"
    )
    p.add_argument("--preview", help="write a side-view PNG of the first frame here")
    a = p.parse_args(argv)
    if a.preview:  # checked before the data set is written, not after
        from ..sim.cli import missing_package

        msg = missing_package("matplotlib", "det6d-make-sloped --preview")
        if msg:
            p.error(msg)

    try:
        src_dir = resolve_split_dir(Path(a.src))
    except FileNotFoundError as e:
        p.error(str(e))
    frames = None
    if a.split:
        from ..eval.io import read_split

        frames = read_split(a.split)
    common = dict(
        frames=frames,
        seed=a.seed,
        distance=_range(a.distance, "--distance"),
        smooth=a.smooth,
        mode=a.mode,
        azimuth_deg=_range(a.azimuth, "--azimuth"),
        downhill_prob=a.downhill_prob,
        ground_z=a.ground_z if a.ground_z == "auto" else float(a.ground_z),
        resimulate=a.resimulate,
    )
    variants = [(Path(a.out), _range(a.angle, "--angle"))]
    if a.angles:
        variants = [(Path(a.out) / f"angle_{float(v):g}", float(v)) for v in a.angles.split(",")]
    first_written: List[str] = []
    for n, (out, ang) in enumerate(variants):
        written = build_sloped(Path(a.src), out, angle_deg=ang, **common)
        print(f"{out}: {len(written)} frames")
        if n == 0:
            first_written = list(written)
    if a.preview and first_written:
        out, _ = variants[0]
        f = first_written[0]
        calib = Calibration.from_file(src_dir / "calib" / f"{f}.txt")
        before = read_label(src_dir / "label_2" / f"{f}.txt")
        after = read_label(out / "label_2" / f"{f}.txt")
        keep_b, keep_a = before["name"] != "DontCare", after["name"] != "DontCare"
        side_view(
            Path(a.preview),
            read_velodyne(_scan_path(src_dir, f)),
            read_velodyne(out / "velodyne" / f"{f}.bin"),
            anno_to_lidar_boxes({k: v[keep_b] for k, v in before.items()}, calib),
            anno_to_lidar_boxes({k: v[keep_a] for k, v in after.items()}, calib),
            title=f"frame {f}",
        )
    return 0
