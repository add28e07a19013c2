"""Ground-truth database for GT sampling, and pasting sampled objects on the target scene's ground.

Database (``det6d-gt-db DATA [--split train] [--out DIR]``)
-----------------------------------------------------------
For every labelled object (DontCare excepted) of the split's frames, the scan points inside its
full-pose box are written to ``OUT/<frame>_<class>_<row>.bin`` (float32, the scan's columns, xyz
**in the box frame**: ``Rᵀ (p - centre)``), and one JSON index ``OUT/db_infos.json`` lists them
(class, frame, row, LiDAR box (9), point count, KITTI difficulty, file). No pickle anywhere. The
default OUT is ``DATA/gt_database_<split>/``; the shipped configs name
``DB_INFO_PATH: [gt_database_train/db_infos.json]`` (relative to the data folder).

The index records a key: sha256 of the split file and, per frame, the label file, the calibration
file and the scan's size. :func:`ensure_gt_database` reuses a database whose key matches and
rebuilds a stale one (labels edited, frames added, another split), so a database never silently
disagrees with its data.

Pasting (:func:`paste_objects`, the ``gt_sampling`` step)
---------------------------------------------------------
Per ``SAMPLE_GROUPS`` entry ``Class:n`` (n minus the objects already there with
``LIMIT_WHOLE_SCENE``), n objects are drawn without replacement from those with at least the
``filter_by_min_points`` count and a difficulty not in ``filter_by_difficulty``. Each keeps its
recorded BEV pose (x, y, length, width, yaw — the official rule, which keeps the points consistent
with the sensor's view), and is rejected if its exact rotated BEV IoU (:func:`det6d_rt.ops.iou_bev`)
with an existing or already accepted box is > 0.

Placement. The official code pastes 7-DoF objects flat: it lifts or lowers the box to KITTI's road
plane and keeps pitch = roll = 0, which is wrong on sloped data (the object floats over or sinks
into the slope, and its label lacks the slope). Here, with ``USE_ROAD_PLANE`` (the default), a plane
is fitted to the target scan around the spot (:func:`fit_ground_plane`: lowest point per 0.5 m cell
in a disc of the footprint's half-diagonal + ``GROUND_MARGIN``, points of existing boxes excluded,
seeds above the plane by more than 2·``GROUND_INLIER`` rejected, then a least-squares refit on every
point within ``GROUND_INLIER`` of it, three times; slopes are ridge-regularised so that a window
with points on one line only, e.g. one far ring, falls back to level in the direction it cannot
see). The box gets the plane's pitch and roll (``R = Rx(rx)·Ry(ry)·Rz(rz)`` with the box's up axis
= the plane normal; yaw kept), its bottom centre is put on the plane, and its points are moved
rigidly with it (box frame → new pose), so the object neither floats nor sinks and its label has
the slope. A spot with fewer than ``GROUND_MIN_POINTS`` ground points (occluded, out of the scan)
is rejected: there is no ground to stand on. Then the target scan's points inside the pasted boxes
(grown by ``REMOVE_EXTRA_WIDTH``, added to the dimensions as in the official code) are removed.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from ..boxes import DZ, as_boxes9, rotation_matrices
from ..data.augment import points_in_boxes_mask

__all__ = [
    "DB_VERSION",
    "INDEX_NAME",
    "GTDatabase",
    "GroundPlane",
    "build_gt_database",
    "ensure_gt_database",
    "database_key",
    "default_index_path",
    "kitti_difficulty",
    "fit_ground_plane",
    "place_on_ground",
    "paste_objects",
    "main",
]

DB_VERSION = 1
INDEX_NAME = "db_infos.json"
PathLike = Union[str, os.PathLike]


def default_index_path(root: PathLike, split: str = "train") -> Path:
    return Path(root) / f"gt_database_{split}" / INDEX_NAME


def kitti_difficulty(bbox: np.ndarray, truncated: np.ndarray, occluded: np.ndarray) -> np.ndarray:
    """(N,) int64 KITTI difficulty: 0 easy, 1 moderate, 2 hard, -1 none of them (the benchmark's
    thresholds on 2D box height 40 / 25 / 25 px, occlusion 0 / 1 / 2, truncation .15 / .3 / .5).
    """
    h = np.asarray(bbox, dtype=np.float64).reshape(-1, 4)
    height = h[:, 3] - h[:, 1] + 1
    t, o = np.asarray(truncated, dtype=np.float64), np.asarray(occluded)
    out = np.full(height.shape[0], -1, dtype=np.int64)
    for level, (min_h, max_o, max_t) in reversed(
        list(enumerate(((40, 0, 0.15), (25, 1, 0.3), (25, 2, 0.5))))
    ):
        out[(height >= min_h) & (o <= max_o) & (t <= max_t)] = level
    return out


# --------------------------------------------------------------------------------------------------
# building and loading


def database_key(layout) -> str:
    """sha256 of the split file and, per frame, the label and calibration bytes and the scan
    size."""
    h = hashlib.sha256(f"det6d-gt-db v{DB_VERSION}\n".encode())
    h.update("\n".join(layout.frame_ids).encode())
    if layout.split_file is not None:
        h.update(Path(layout.split_file).read_bytes())
    for fid in layout.frame_ids:
        for p in (layout.label_path(fid), layout.calib_path(fid)):
            h.update(p.name.encode())
            h.update(p.read_bytes() if p.is_file() else b"<missing>")
        v = layout.velodyne_path(fid)
        h.update(f"{v.name}:{v.stat().st_size if v.is_file() else -1}".encode())
    return h.hexdigest()


def build_gt_database(
    root: PathLike,
    split: Optional[str] = "train",
    out: Optional[PathLike] = None,
    *,
    skip_bad: bool = False,
    progress=None,
) -> Path:
    """Write the database of `split`'s objects; returns the index path (see the module docstring).

    Bad frame files raise the dataset's ValueError naming the file (with `skip_bad`, the frame is
    left out and listed in the index's ``skipped``). The database is written to a temporary
    sibling folder and renamed into place when complete, so a reader never sees half of one and
    several processes building at once (DDP ranks) are safe: the first to finish installs its
    folder, a later one with the same key discards its own, a stale one is replaced. An existing
    `out` that is not a database folder (no index) is refused, never overwritten.
    """
    from ..data.kitti import anno_to_lidar_boxes
    from .dataset import DataFileError, read_frame, resolve_layout

    layout = resolve_layout(root, split)
    out_dir = Path(out) if out is not None else default_index_path(root, split or "all").parent
    key = database_key(layout)
    if out_dir.exists() and any(out_dir.iterdir()) and not (out_dir / INDEX_NAME).is_file():
        raise ValueError(f"{out_dir}: exists and is not a det6d-gt-db folder (no {INDEX_NAME})")
    final_dir = out_dir
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    out_dir = Path(tempfile.mkdtemp(prefix=f".{final_dir.name}.building-", dir=final_dir.parent))
    index = out_dir / INDEX_NAME
    objects = []
    num_features = None
    skipped: Dict[str, str] = {}
    for k, fid in enumerate(layout.frame_ids):
        try:
            fr = read_frame(layout, fid)
        except DataFileError as e:
            if not skip_bad:
                raise
            skipped[fid] = str(e)
            continue
        pts, anno = fr["points"], fr["anno"]
        num_features = pts.shape[1] if num_features is None else num_features
        if pts.shape[1] != num_features:
            raise ValueError(
                f"{layout.velodyne_path(fid)}: expected {num_features} columns as the "
                f"other scans, got {pts.shape[1]}"
            )
        care = np.flatnonzero(anno["name"] != "DontCare")
        if care.size:
            sub = {key_: v[care] for key_, v in anno.items()}
            boxes = anno_to_lidar_boxes(sub, fr["calib"])
            diff = kitti_difficulty(sub["bbox"], sub["truncated"], sub["occluded"])
            inside = points_in_boxes_mask(pts, boxes)
            rot = rotation_matrices(boxes)
            for j in range(boxes.shape[0]):
                sel = pts[inside[:, j]]
                local = (sel[:, :3].astype(np.float64) - boxes[j, :3]) @ rot[j]
                arr = np.concatenate([local, sel[:, 3:]], axis=1).astype(np.float32)
                name = str(sub["name"][j])
                fname = f"{fid}_{name}_{int(care[j])}.bin"
                arr.tofile(out_dir / fname)
                objects.append(
                    {
                        "name": name,
                        "frame_id": fid,
                        "row": int(care[j]),
                        "file": fname,
                        "box": [float(x) for x in boxes[j]],
                        "num_points": int(sel.shape[0]),
                        "difficulty": int(diff[j]),
                    }
                )
        if progress is not None:
            progress(k + 1, len(layout.frame_ids))
    meta = {
        "version": DB_VERSION,
        "key": key,
        "split": split,
        "source": os.fspath(layout.split_dir),
        "num_point_features": int(num_features or 4),
        "frames": len(layout.frame_ids),
        "point_frame": "box",
        "skipped": skipped,
        "objects": objects,
    }
    index.write_text(json.dumps(meta, indent=0))
    return _install(out_dir, final_dir, key) / INDEX_NAME


def _install(built: Path, final: Path, key: str) -> Path:
    """Rename the finished folder `built` to `final` (see :func:`build_gt_database`)."""
    for _ in range(10):
        try:
            os.rename(built, final)  # atomic; fails when `final` exists and is not empty
            return final
        except OSError:
            pass
        try:
            current = json.loads((final / INDEX_NAME).read_text()).get("key")
        except (OSError, ValueError):
            current = None
        if current == key:  # another process installed the same database first
            shutil.rmtree(built, ignore_errors=True)
            return final
        stale = Path(tempfile.mkdtemp(prefix=f".{final.name}.stale-", dir=final.parent))
        try:
            os.rename(final, stale / final.name)
        except OSError:
            pass  # someone else moved it first
        shutil.rmtree(stale, ignore_errors=True)
    raise ValueError(f"{final}: could not install the GT database built in {built}")


class GTDatabase:
    """A loaded database: per-object arrays plus lazy point files (see the module docstring)."""

    def __init__(self, index_path: PathLike):
        self.index_path = Path(index_path)
        try:
            meta = json.loads(self.index_path.read_text())
        except OSError as e:
            raise ValueError(
                f"{self.index_path}: cannot read the GT database index ({e.strerror or e})"
            ) from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{self.index_path}: not a JSON GT database index ({e})") from None
        if not isinstance(meta, dict) or meta.get("version") != DB_VERSION or "objects" not in meta:
            got = meta.get("version") if isinstance(meta, dict) else type(meta).__name__
            raise ValueError(
                f"{self.index_path}: expected a det6d-gt-db index version {DB_VERSION}, got {got!r}"
            )
        self.meta = {k: v for k, v in meta.items() if k != "objects"}
        objs = meta["objects"]
        self.names = np.array([o["name"] for o in objs], dtype="<U32")
        self.boxes = np.array([o["box"] for o in objs], dtype=np.float64).reshape(-1, 9)
        self.num_points = np.array([o["num_points"] for o in objs], dtype=np.int64)
        self.difficulty = np.array([o["difficulty"] for o in objs], dtype=np.int64)
        self.frame_ids = [o["frame_id"] for o in objs]
        self.files = [o["file"] for o in objs]
        self.num_point_features = int(self.meta["num_point_features"])
        self._pools: Dict[Tuple, np.ndarray] = {}

    @property
    def key(self) -> str:
        return str(self.meta["key"])

    def __len__(self) -> int:
        return len(self.files)

    def points(self, i: int) -> np.ndarray:
        """(K, F) float32 points of object i, xyz in its box frame."""
        path = self.index_path.parent / self.files[i]
        raw = np.fromfile(path, dtype=np.float32)
        f = self.num_point_features
        if raw.size != self.num_points[i] * f:
            raise ValueError(
                f"{path}: expected {self.num_points[i]} x {f} float32 values, got {raw.size}"
            )
        return raw.reshape(-1, f)

    def pool(
        self, name: str, min_points: int = 0, drop_difficulty: Sequence[int] = ()
    ) -> np.ndarray:
        """Indices of the objects of class `name` with >= min_points points and an allowed
        difficulty."""
        key = (name, int(min_points), tuple(sorted(drop_difficulty)))
        if key not in self._pools:
            ok = (self.names == name) & (self.num_points >= min_points)
            if len(drop_difficulty):
                ok &= ~np.isin(self.difficulty, list(drop_difficulty))
            self._pools[key] = np.flatnonzero(ok)
        return self._pools[key]


def ensure_gt_database(
    root: PathLike,
    split: Optional[str] = "train",
    index_path: Optional[PathLike] = None,
    *,
    rebuild: bool = False,
    skip_bad: bool = False,
    progress=None,
) -> GTDatabase:
    """Load the database at `index_path` (default ``ROOT/gt_database_<split>/db_infos.json``) if its
    key matches the data, else (re)build it there."""
    from .dataset import resolve_layout

    index = Path(index_path) if index_path is not None else default_index_path(root, split or "all")
    if not rebuild and index.is_file():
        try:
            db = GTDatabase(index)
            if db.key == database_key(resolve_layout(root, split)):
                return db
        except ValueError:
            pass  # unreadable / other version: rebuilt below
    return GTDatabase(
        build_gt_database(root, split, index.parent, skip_bad=skip_bad, progress=progress)
    )


# --------------------------------------------------------------------------------------------------
# ground and placement


class GroundPlane(NamedTuple):
    """z = z0 + a (x - x0) + b (y - y0); `n_points` inliers of the last fit."""

    x0: float
    y0: float
    z0: float
    a: float
    b: float
    n_points: int

    @property
    def normal(self) -> np.ndarray:
        n = np.array([-self.a, -self.b, 1.0])
        return n / np.linalg.norm(n)

    def height(self, x, y):
        return self.z0 + self.a * (np.asarray(x) - self.x0) + self.b * (np.asarray(y) - self.y0)

    def tilt(self) -> Tuple[float, float]:
        """(ry, rx) of a box whose up axis is the normal: n = Rx(rx) Ry(ry) e_z."""
        n = self.normal
        return float(np.arcsin(np.clip(n[0], -1, 1))), float(np.arctan2(-n[1], n[2]))


def _lsq_plane(p: np.ndarray, ridge: float) -> GroundPlane:
    c = p.mean(axis=0)
    d = p - c
    m = d[:, :2].T @ d[:, :2] + ridge * np.eye(2)
    a, b = np.linalg.solve(m, d[:, :2].T @ d[:, 2])
    return GroundPlane(float(c[0]), float(c[1]), float(c[2]), float(a), float(b), int(p.shape[0]))


def fit_ground_plane(
    xyz: np.ndarray,
    center_xy,
    radius: float,
    *,
    inlier: float = 0.1,
    min_points: int = 10,
    exclude_boxes: Optional[np.ndarray] = None,
    cell: float = 0.5,
    ridge: float = 0.5,
    iterations: int = 3,
) -> Optional[GroundPlane]:
    """Ground plane of the scan points within `radius` (BEV) of `center_xy`, or None when fewer than
    `min_points` ground points are there. Method in the module docstring; `ridge` (m² per point
    cloud) pulls unobservable slopes to 0 and is negligible for a window with spread-out points.
    """
    xyz = np.asarray(xyz)
    cx, cy = float(center_xy[0]), float(center_xy[1])
    dx, dy = xyz[:, 0] - cx, xyz[:, 1] - cy
    p = xyz[dx * dx + dy * dy <= radius * radius, :3].astype(np.float64)
    if exclude_boxes is not None and len(exclude_boxes) and p.shape[0]:
        eb = as_boxes9(exclude_boxes)
        near = np.hypot(eb[:, 0] - cx, eb[:, 1] - cy) <= radius + 0.5 * np.linalg.norm(
            eb[:, 3:6], axis=1
        )
        if near.any():
            p = p[~points_in_boxes_mask(p, eb[near]).any(axis=1)]
    if p.shape[0] < min_points:
        return None
    # seeds: the lowest point of each BEV cell (car bodies rarely fill a whole cell without ground)
    ij = np.floor((p[:, :2] - (cx, cy)) / cell).astype(np.int64)
    cell_id = (ij[:, 0] + 100_000) * 200_003 + ij[:, 1]
    order = np.lexsort((p[:, 2], cell_id))
    first = order[np.r_[True, cell_id[order][1:] != cell_id[order][:-1]]]
    seeds = p[first]
    if seeds.shape[0] < 3:
        return None
    plane = _lsq_plane(seeds, ridge)
    for _ in range(iterations):
        res = seeds[:, 2] - plane.height(seeds[:, 0], seeds[:, 1])
        keep = res <= 2 * inlier
        if keep.sum() < 3:
            return None
        plane = _lsq_plane(seeds[keep], ridge)
    for _ in range(iterations):
        res = np.abs(p[:, 2] - plane.height(p[:, 0], p[:, 1]))
        ok = res <= inlier
        if ok.sum() < min_points:
            return None
        plane = _lsq_plane(p[ok], ridge)
    return plane


def place_on_ground(box: np.ndarray, plane: GroundPlane) -> np.ndarray:
    """(9,) box with the plane's pitch and roll, its yaw and BEV centre kept, bottom centre on the
    plane."""
    b = as_boxes9(np.asarray(box).reshape(1, -1))[0].copy()
    ry, rx = plane.tilt()
    b[7], b[8] = ry, rx
    n = plane.normal
    half = b[DZ] / 2
    bx, by = b[0] - n[0] * half, b[1] - n[1] * half
    b[:3] = np.array([bx, by, float(plane.height(bx, by))]) + n * half
    return b


@dataclass
class PasteStats:
    drawn: int = 0
    collided: int = 0
    no_ground: int = 0
    pasted: int = 0


def _inside_any(xyz: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N,) bool: in at least one box (exact full-pose test on the points near each box)."""
    out = np.zeros(xyz.shape[0], dtype=bool)
    for bx in boxes:
        r = 0.5 * float(np.linalg.norm(bx[3:6])) + 1e-6
        near = np.flatnonzero((np.abs(xyz[:, 0] - bx[0]) <= r) & (np.abs(xyz[:, 1] - bx[1]) <= r))
        if near.size:
            out[near[points_in_boxes_mask(xyz[near], bx[None])[:, 0]]] = True
    return out


def paste_objects(
    points: np.ndarray,
    boxes: np.ndarray,
    labels: np.ndarray,
    rng: np.random.Generator,
    db: GTDatabase,
    step,
    class_names: Sequence[str],
):
    """The ``gt_sampling`` step (module docstring). `step` is an augmentor ``GTSamplingStep``.

    Returns (points (M, F) float32 — pasted objects' points first, boxes (G + S, 9),
    labels (G + S,) int64, PasteStats).
    """
    from ..ops import iou_bev

    pts = np.asarray(points)
    b = as_boxes9(boxes)
    lab = np.asarray(labels, dtype=np.int64).reshape(-1)
    f = step.num_point_features
    if pts.shape[1] < f or db.num_point_features < f:
        raise ValueError(
            f"points: NUM_POINT_FEATURES is {f}, the scan has {pts.shape[1]} columns and "
            f"the database {db.index_path} {db.num_point_features}"
        )
    stats = PasteStats()
    xyz = pts[:, :3]
    current = b.copy()  # existing + accepted, for the collision test
    new_boxes: List[np.ndarray] = []
    new_labels: List[int] = []
    new_points: List[np.ndarray] = []
    min_pts = dict(step.min_points)
    for cls_name, count in step.sample_groups:
        cls_label = list(class_names).index(cls_name) + 1
        n = count - int(np.count_nonzero(lab == cls_label)) if step.limit_whole_scene else count
        pool = db.pool(cls_name, min_pts.get(cls_name, 0), step.drop_difficulty)
        if n <= 0 or pool.size == 0:
            continue
        pick = rng.choice(pool, size=min(n, pool.size), replace=False)
        stats.drawn += len(pick)
        for idx in pick:
            src = db.boxes[idx]
            if current.shape[0] and iou_bev(src[None], current).max() > 0:
                stats.collided += 1
                continue
            if step.use_road_plane:
                radius = 0.5 * float(np.hypot(src[3], src[4])) + step.ground_margin
                plane = fit_ground_plane(
                    xyz,
                    src[:2],
                    radius,
                    inlier=step.ground_inlier,
                    min_points=step.ground_min_points,
                    exclude_boxes=b,
                )
                if plane is None:
                    stats.no_ground += 1
                    continue
                dst = place_on_ground(src, plane)
            else:
                dst = src.copy()
            local = db.points(int(idx))[:, :f]
            moved = local.astype(np.float64)
            moved[:, :3] = local[:, :3] @ rotation_matrices(dst[None])[0].T + dst[:3]
            new_points.append(moved.astype(np.float32))
            new_boxes.append(dst)
            new_labels.append(cls_label)
            current = np.concatenate([current, dst[None]], axis=0)
            stats.pasted += 1
    if not new_boxes:
        return np.asarray(pts[:, :f] if pts.shape[1] != f else pts, dtype=np.float32), b, lab, stats
    pasted = np.stack(new_boxes)
    grown = pasted.copy()
    grown[:, 3:6] += np.asarray(step.remove_extra_width, dtype=np.float64)
    keep = ~_inside_any(xyz, grown)
    out_pts = np.concatenate([*new_points, np.asarray(pts[keep, :f], dtype=np.float32)], axis=0)
    return (
        out_pts,
        np.concatenate([b, pasted], axis=0),
        np.concatenate([lab, np.asarray(new_labels, dtype=np.int64)]),
        stats,
    )


# --------------------------------------------------------------------------------------------------
# CLI


def main(argv: Optional[List[str]] = None) -> int:
    """``det6d-gt-db DATA [--split train] [--out DIR] [--force]``."""
    p = argparse.ArgumentParser(prog="det6d-gt-db", description=__doc__.split("\n\n")[0])
    p.add_argument(
        "data", help="KITTI-layout folder (ImageSets/<split>.txt, velodyne/, label_2/, calib/)"
    )
    p.add_argument(
        "--split", default="train", help="split name or split file (default %(default)s)"
    )
    p.add_argument("--out", help="database folder (default DATA/gt_database_<split>)")
    p.add_argument(
        "--force", action="store_true", help="rebuild even if an up-to-date database exists"
    )
    a = p.parse_args(argv)
    index = Path(a.out) / INDEX_NAME if a.out else default_index_path(a.data, Path(a.split).stem)
    try:
        db = ensure_gt_database(a.data, a.split, index, rebuild=a.force)
    except (ValueError, FileNotFoundError) as e:
        print(f"det6d-gt-db: {e}", file=sys.stderr)
        return 2
    counts: Dict[str, int] = {}
    for n in db.names:
        counts[str(n)] = counts.get(str(n), 0) + 1
    summary = ", ".join(f"{k} {v}" for k, v in sorted(counts.items())) or "no objects"
    print(f"{db.index_path}: {len(db)} objects from {db.meta['frames']} frames ({summary})")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
