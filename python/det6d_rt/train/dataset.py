"""KITTI-layout training data: frames → augmented, preprocessed network inputs (numpy only).

Layouts read (:func:`resolve_layout`): a KITTI root (``ImageSets/<split>.txt`` + ``training/``), or
a folder holding ``velodyne/`` (or ``velodyne_reduced/``), ``label_2/``, ``calib/`` and optionally
``image_2/`` itself — ``det6d-sim`` output (``ImageSets/all.txt``) and ``det6d-make-sloped`` output
(``split.txt``: pass ``split="split"``) included. The split is looked up as a file path, then
``ImageSets/<split>.txt`` and ``<split>.txt`` in the root and the split folder; ``split=None`` takes
every label file. Labels may have 15/16 (7-DoF) or 17/18 (9-DoF: pitch, roll) columns; DontCare and
classes outside ``CLASS_NAMES`` are dropped; labels are 1-based indices into ``CLASS_NAMES``. An
empty label file is a frame without objects (our writers produce them).

Training item (``training=True``), in this order:

1. read the scan (non-finite rows dropped), labels, calibration; the image size from the
   ``image_2`` PNG header, else KITTI's 375 x 1242;
2. camera-FOV crop when ``FOV_POINTS_ONLY`` (the official loader does it before augmenting);
3. ``DATA_AUGMENTOR`` steps in the configured order (:mod:`det6d_rt.train.augmentor`);
4. range mask on x, y (inclusive; z is not cropped, as in :func:`det6d_rt.preprocess.crop_mask`);
   with ``REMOVE_OUTSIDE_BOXES`` a box is kept when at least one of its full-pose corners lies
   inside the x/y range (the official test also requires z in [z_min, z_max] on yaw-only corners,
   which drops objects high on a slope while keeping their points — so we test x and y only);
5. ``sample_points`` ``NUM_POINTS['train']`` with the official rule
   (:func:`det6d_rt.preprocess.sample_indices`: every point >= 40 m kept, the rest drawn among the
   near ones, padding by duplicates), then ``shuffle_points`` when ``SHUFFLE_ENABLED['train']``.

Randomness: item i of epoch e uses ``np.random.default_rng([seed, e, i])`` only, so a run is
reproducible whatever the number of workers or the order items are fetched in.

``training=False`` is the deterministic test pipeline: no augmentation, no box removal,
:func:`det6d_rt.preprocess.preprocess` with ``NUM_POINTS['test']`` and seed 0, as the Detector runs
it.

Bad files (missing, malformed or empty scan; missing or malformed label or calibration; a scan with
no point in range) raise :class:`DataFileError` (a ValueError) naming the file. With
``skip_bad=True`` the frame is recorded in ``ds.bad`` (frame id → message), a
:class:`BadFrameWarning` is issued once per frame (per process: each DataLoader worker counts its
own; :meth:`KittiTrainDataset.validate` checks every frame up front in the calling process), and the
item is replaced by the next good frame in split order (i + 1, i + 2, … cyclically), drawn with item
i's random stream so the replacement is reproducible too.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Optional, Sequence, Tuple, Union

import numpy as np

from ..boxes import as_boxes9, boxes_to_corners
from ..config import Det6DConfig, default_config
from ..data.calib import Calibration
from ..data.kitti import anno_to_lidar_boxes, read_label, read_velodyne
from ..preprocess import crop_mask, fov_mask, preprocess, sample_indices
from .augmentor import AugmentorConfig

__all__ = [
    "DataFileError",
    "BadFrameWarning",
    "KittiLayout",
    "resolve_layout",
    "read_frame",
    "KittiTrainDataset",
    "collate",
    "KITTI_IMAGE_SHAPE",
]

PathLike = Union[str, os.PathLike]
KITTI_IMAGE_SHAPE = (375, 1242)  # image 2 (height, width) when a frame has no image (as det6d-sim)


class DataFileError(ValueError):
    """A data file is missing, malformed or empty; ``path`` names it."""

    def __init__(self, path, message: str):
        self.path = os.fspath(path)
        super().__init__(message if message.startswith(self.path) else f"{self.path}: {message}")


class BadFrameWarning(RuntimeWarning):
    """A bad frame was skipped (``skip_bad=True``)."""


@dataclass(frozen=True)
class KittiLayout:
    """Where a split's files are."""

    root: Path
    split_dir: Path
    split_file: Optional[Path]
    frame_ids: Tuple[str, ...]

    def velodyne_path(self, fid: str) -> Path:
        p = self.split_dir / "velodyne" / f"{fid}.bin"
        if not p.is_file():
            q = self.split_dir / "velodyne_reduced" / f"{fid}.bin"
            if q.is_file():
                return q
        return p

    def label_path(self, fid: str) -> Path:
        return self.split_dir / "label_2" / f"{fid}.txt"

    def calib_path(self, fid: str) -> Path:
        return self.split_dir / "calib" / f"{fid}.txt"

    def image_path(self, fid: str) -> Path:
        return self.split_dir / "image_2" / f"{fid}.png"


def resolve_layout(root: PathLike, split: Optional[str] = "train") -> KittiLayout:
    """The split folder and frame ids of `root` (module docstring). Raises ValueError naming what
    was looked for."""
    root = Path(root)
    if not root.is_dir():
        raise DataFileError(root, "data folder not found")
    split_dir = root
    if not (root / "label_2").is_dir() and (root / "training" / "label_2").is_dir():
        split_dir = root / "training"
    if not (split_dir / "label_2").is_dir():
        raise DataFileError(root, "expected a label_2/ folder (or training/label_2/)")
    if split is None:
        ids = tuple(sorted(p.stem for p in (split_dir / "label_2").glob("*.txt")))
        split_file = None
    else:
        cands = [Path(split)] if Path(split).suffix == ".txt" else []
        for base in dict.fromkeys((root, split_dir)):
            cands += [base / "ImageSets" / f"{split}.txt", base / f"{split}.txt"]
        split_file = next((c for c in cands if c.is_file()), None)
        if split_file is None:
            raise DataFileError(
                root,
                f"split {split!r}: no split file; looked for "
                + ", ".join(os.fspath(c) for c in cands),
            )
        ids = tuple(ln.strip() for ln in split_file.read_text().splitlines() if ln.strip())
    if not ids:
        raise DataFileError(split_file or split_dir / "label_2", "no frames in the split")
    return KittiLayout(root=root, split_dir=split_dir, split_file=split_file, frame_ids=ids)


def read_frame(layout: KittiLayout, fid: str) -> Dict:
    """{points (N, C) float32 finite rows, anno, calib, image_shape (h, w) or None}; bad files raise
    :class:`DataFileError` naming the file."""
    from ..eval.io import png_shape

    vp = layout.velodyne_path(fid)
    if not vp.is_file():
        raise DataFileError(vp, "velodyne scan missing")
    try:
        points = read_velodyne(vp)
    except (ValueError, OSError) as e:
        raise DataFileError(vp, f"malformed velodyne scan ({e})") from None
    if points.shape[0] == 0:
        raise DataFileError(vp, "empty velodyne scan (0 points)")
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        points = points[finite]
        if points.shape[0] == 0:
            raise DataFileError(vp, "velodyne scan has no finite point")
    cp = layout.calib_path(fid)
    if not cp.is_file():
        raise DataFileError(cp, "calibration file missing")
    try:
        calib = Calibration.from_file(cp)
    except (ValueError, OSError) as e:
        raise DataFileError(cp, f"malformed calibration ({e})") from None
    if not (
        np.isfinite(calib.P2).all() and np.isfinite(calib.R0).all() and np.isfinite(calib.V2C).all()
    ):
        raise DataFileError(cp, "calibration has non-finite values")
    lp = layout.label_path(fid)
    if not lp.is_file():
        raise DataFileError(lp, "label file missing")
    try:
        anno = read_label(lp)
    except (ValueError, OSError, UnicodeDecodeError) as e:
        raise DataFileError(lp, f"malformed label ({e})") from None
    for k in ("location", "dimensions", "rotation_y", "pitch", "roll"):
        if not np.isfinite(anno[k]).all():
            raise DataFileError(lp, f"non-finite {k} value")
    return {
        "points": points,
        "anno": anno,
        "calib": calib,
        "image_shape": png_shape(layout.image_path(fid)),
    }


def _processor(config: Det6DConfig, name: str) -> Optional[dict]:
    dp = config.data_config.data_processor
    for p in dp.value() if dp is not None else []:
        if isinstance(p, dict) and p.get("NAME") == name:
            return p
    return None


def _mode_value(v, mode: str, default):
    if isinstance(v, dict):
        return v.get(mode, default)
    return default if v is None else v


class KittiTrainDataset:
    """Training / validation frames of a KITTI-layout folder (module docstring).

    ``ds[i]`` → {``frame_id`` str, ``points`` (num_points, F) float32, ``gt_boxes`` (G, 9) float32
    LiDAR frame, ``gt_labels`` (G,) int64 1-based}. `gt_db`: a :class:`GTDatabase`, an index path,
    or None = load / build the one at the config's ``DB_INFO_PATH`` (relative to `root`) from this
    split when the config has a ``gt_sampling`` step.
    """

    def __init__(
        self,
        root: PathLike,
        split: Optional[str] = "train",
        config: Optional[Det6DConfig] = None,
        *,
        training: bool = True,
        seed: int = 0,
        skip_bad: bool = False,
        gt_db=None,
    ):
        from .gt_database import GTDatabase, ensure_gt_database

        self.config = config if config is not None else default_config()
        self.layout = resolve_layout(root, split)
        self.training = bool(training)
        self.seed = int(seed)
        self.skip_bad = bool(skip_bad)
        self.epoch = 0
        self.bad: Dict[str, str] = {}
        self.class_names = tuple(self.config.class_names)
        dc = self.config.data_config
        self.num_features = dc.num_point_features
        self.point_cloud_range = tuple(self.config.point_cloud_range)
        self.fov_points_only = bool(dc.fov_points_only)
        mode = "train" if self.training else "test"
        sp = _processor(self.config, "sample_points")
        self.num_points = int(
            _mode_value(sp.get("NUM_POINTS") if sp else None, mode, dc.num_points)
        )
        sh = _processor(self.config, "shuffle_points")
        self.shuffle = bool(_mode_value(sh.get("SHUFFLE_ENABLED") if sh else None, mode, False))
        mk = _processor(self.config, "mask_points_and_boxes_outside_range")
        self.remove_outside_boxes = bool(mk.get("REMOVE_OUTSIDE_BOXES", True)) if mk else False
        self.augmentor = (
            AugmentorConfig.from_config(self.config)
            if self.training
            else AugmentorConfig(steps=(), class_names=self.class_names)
        )
        self.gt_db = None
        step = self.augmentor.gt_sampling
        if step is not None:
            if gt_db is None:
                self.gt_db = ensure_gt_database(
                    root, split, Path(root) / step.db_info_path, skip_bad=self.skip_bad
                )
            elif isinstance(gt_db, GTDatabase):
                self.gt_db = gt_db
            else:
                self.gt_db = GTDatabase(gt_db)

    # -- sizes and epochs -------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.layout.frame_ids)

    @property
    def frame_ids(self) -> Tuple[str, ...]:
        return self.layout.frame_ids

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch, int(index)])

    # -- items --------------------------------------------------------------------------------
    def __getitem__(self, index: int) -> Dict:
        n = len(self)
        if not -n <= index < n:
            raise IndexError(f"index: expected 0 <= index < {n}, got {index}")
        index %= n
        for k in range(n):
            j = (index + k) % n
            fid = self.layout.frame_ids[j]
            if fid in self.bad:
                continue
            try:
                # a fresh stream of item `index` per attempt: the replacement does not depend on how
                # far a failed attempt got
                return self._item(fid, self.rng(index))
            except DataFileError as e:
                if not self.skip_bad:
                    raise
                self._record_bad(fid, str(e))
        raise ValueError(
            f"{self.layout.split_dir}: every frame of the split is bad ({len(self.bad)}); "
            f"first: {next(iter(self.bad.values()))}"
        )

    def _record_bad(self, fid: str, msg: str) -> None:
        if fid not in self.bad:
            self.bad[fid] = msg
            warnings.warn(
                f"skipping bad frame {fid} ({len(self.bad)} so far): {msg}",
                BadFrameWarning,
                stacklevel=3,
            )

    @property
    def n_bad(self) -> int:
        return len(self.bad)

    def validate(self) -> Dict[str, str]:
        """Read every frame's files (no augmentation); raise on the first bad one, or with
        `skip_bad` record them all (warning once each). Returns ``ds.bad``."""
        for fid in self.layout.frame_ids:
            if fid in self.bad:
                continue
            try:
                read_frame(self.layout, fid)
            except DataFileError as e:
                if not self.skip_bad:
                    raise
                self._record_bad(fid, str(e))
        return self.bad

    def _boxes(self, fid: str, fr: Dict) -> Tuple[np.ndarray, np.ndarray]:
        anno = fr["anno"]
        names = anno["name"]
        keep = np.flatnonzero(np.isin(names, self.class_names))
        if keep.size == 0:
            return np.zeros((0, 9)), np.zeros(0, dtype=np.int64)
        boxes = anno_to_lidar_boxes({k: v[keep] for k, v in anno.items()}, fr["calib"])
        labels = np.array([self.class_names.index(str(n)) + 1 for n in names[keep]], dtype=np.int64)
        return boxes, labels

    def _item(self, fid: str, rng: np.random.Generator) -> Dict:
        fr = read_frame(self.layout, fid)
        points = fr["points"]
        if points.shape[1] < self.num_features:
            raise DataFileError(
                self.layout.velodyne_path(fid),
                f"expected >= {self.num_features} columns, got {points.shape[1]}",
            )
        points = points[:, : self.num_features]
        boxes, labels = self._boxes(fid, fr)
        image_shape = fr["image_shape"] or KITTI_IMAGE_SHAPE
        if not self.training:
            try:
                pre = preprocess(
                    points,
                    point_cloud_range=self.point_cloud_range,
                    num_points=self.num_points,
                    num_features=self.num_features,
                    seed=0,
                    calib=fr["calib"] if self.fov_points_only else None,
                    image_shape=image_shape if self.fov_points_only else None,
                )
            except ValueError as e:
                raise DataFileError(self.layout.velodyne_path(fid), str(e)) from None
            return self._out(fid, pre.points, boxes, labels)
        if self.fov_points_only:
            points = points[fov_mask(points, fr["calib"], image_shape)]
        points, boxes, labels = self.augmentor.apply(points, boxes, labels, rng, self.gt_db)
        points = points[crop_mask(points, self.point_cloud_range)]
        if self.remove_outside_boxes and boxes.shape[0]:
            r = self.point_cloud_range
            c = boxes_to_corners(boxes)[:, :, :2]
            inside = (
                (c[..., 0] >= r[0])
                & (c[..., 0] <= r[3])
                & (c[..., 1] >= r[1])
                & (c[..., 1] <= r[4])
            )
            keep = inside.any(axis=1)
            boxes, labels = boxes[keep], labels[keep]
        if points.shape[0] == 0:
            raise DataFileError(
                self.layout.velodyne_path(fid),
                f"no point left in POINT_CLOUD_RANGE {list(self.point_cloud_range)}",
            )
        if self.num_points == -1:  # the official "no sampling"
            idx = np.arange(points.shape[0])
        else:
            seed = int(rng.integers(0, 2**63 - 1))
            idx, _ = sample_indices(points[:, :3], self.num_points, seed=seed)
        if self.shuffle:
            idx = idx[rng.permutation(idx.shape[0])]
        return self._out(fid, points[idx], boxes, labels)

    @staticmethod
    def _out(fid, points, boxes, labels) -> Dict:
        return {
            "frame_id": fid,
            "points": np.ascontiguousarray(points, dtype=np.float32),
            "gt_boxes": as_boxes9(boxes).astype(np.float32),
            "gt_labels": np.asarray(labels, dtype=np.int64),
        }


def collate(items: Sequence[Dict]) -> Dict:
    """Batch items: ``frame_id`` list, ``points`` (B, N, F) float32, ``gt_boxes`` / ``gt_labels``
    lists."""
    if not items:
        raise ValueError("items: expected at least one item, got 0")
    shapes = {it["points"].shape for it in items}
    if len(shapes) != 1:
        raise ValueError(f"items: expected points of one shape to stack, got {sorted(shapes)}")
    return {
        "frame_id": [it["frame_id"] for it in items],
        "points": np.stack([it["points"] for it in items]).astype(np.float32, copy=False),
        "gt_boxes": [it["gt_boxes"] for it in items],
        "gt_labels": [it["gt_labels"] for it in items],
    }
