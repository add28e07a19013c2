"""``DATA_CONFIG.DATA_AUGMENTOR`` in OpenPCDet vocabulary: parsed, validated, applied (numpy only).

The section is a list of steps run **in the configured order** (``AUG_CONFIG_LIST``); a step whose
``NAME`` is in ``DISABLE_AUG_LIST`` is skipped (its keys are not read, so a disabled step may be one
we do not implement). Every error names the key path, e.g.::

    DATA_CONFIG.DATA_AUGMENTOR.AUG_CONFIG_LIST[2].WORLD_ROT_ANGLE: expected [low, high] ...

Steps and their keys (``ENABLE_PROB`` is SASA's per-step probability; without it OpenPCDet flips
each axis with probability 0.5 and always rotates / scales, which are our defaults):

``gt_sampling``
    ``DB_INFO_PATH`` [path] — the JSON index written by ``det6d-gt-db`` (relative to the data
    folder; pickle files are never read); ``PREPARE`` {``filter_by_min_points``: ['Car:5'],
    ``filter_by_difficulty``: [-1]}; ``SAMPLE_GROUPS`` ['Car:15']; ``NUM_POINT_FEATURES`` 4;
    ``DATABASE_WITH_FAKELIDAR`` False (True is refused); ``REMOVE_EXTRA_WIDTH`` [0, 0, 0];
    ``LIMIT_WHOLE_SCENE`` False; ``USE_ROAD_PLANE`` True = place each object on the ground plane
    fitted to the target scan under it (the official code reads KITTI's ``planes/`` files and
    pastes flat; False pastes at the stored pose). Ours, optional: ``GROUND_MARGIN`` 1.0 (m around
    the footprint used for the fit), ``GROUND_MIN_POINTS`` 10, ``GROUND_INLIER`` 0.1 (m). See
    :func:`det6d_rt.train.gt_database.paste_objects`.
``slope_augmentation`` (ours; :func:`det6d_rt.data.augment.slope_augment`)
    ``MODE`` official | improved; ``PROB`` (probability of a slope per frame); ``DISTANCE`` [lo, hi]
    m of the hinge; ``ANGLE_DEG`` [lo, hi] (> 0 uphill); ``AZIMUTH_DEG`` [lo, hi] or value
    (improved: 0 = ahead, 90 = left, gives roll); ``DOWNHILL_PROB`` (improved); ``SMOOTH``
    (improved: arc length in m; official: true/false = the official two-hinge split);
    ``GROUND_Z`` (improved: m or 'auto'); ``RESIMULATE`` (improved). A scalar where a range is
    allowed means that fixed value.
``random_make_slope_in_scene`` (the De6D code's name, official semantics)
    ``PROB``; ``SLOPE_DISTANCE`` {MEAN, VAR}; ``SLOPE_ANGLE`` {MEAN, VAR} in degrees (the draw is
    MEAN + U[-1, 1]·VAR); ``SMOOTH``. Same as ``slope_augmentation`` with ``MODE: official``.
``random_world_flip``
    ``ALONG_AXIS_LIST`` ['x'] ('x' mirrors y, 'y' mirrors x); ``ENABLE_PROB`` 0.5 per axis.
``random_world_rotation``
    ``WORLD_ROT_ANGLE`` [lo, hi] rad (a scalar a means [-a, a]); ``ENABLE_PROB`` 1.0.
``random_world_scaling``
    ``WORLD_SCALE_RANGE`` [lo, hi]; ``ENABLE_PROB`` 1.0.
``random_box_noise`` (SASA)
    ``LOC_NOISE`` [sx, sy, sz] (normal std, m), ``SCALE_RANGE`` [lo, hi], ``ROTATION_RANGE`` [lo,
    hi] rad; ``ENABLE_PROB`` 1.0. Up to 100 draws per box, the first whose BEV footprint (grown by
    0.1 m) overlaps no other box wins. Unlike the official code, a tilted box moves in its own
    ground plane and turns about its own up axis, so it stays on its slope.

All world transforms keep pitch and roll exact (they come from :mod:`det6d_rt.data.augment`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from ..boxes import DZ, as_boxes9, limit_period, rotation_matrices
from ..config import ConfigError, Det6DConfig
from ..data import augment as aug

__all__ = [
    "AUGMENTOR_PATH",
    "AugmentorConfig",
    "GTSamplingStep",
    "SlopeStep",
    "FlipStep",
    "RotationStep",
    "ScalingStep",
    "BoxNoiseStep",
    "box_noise",
]

AUGMENTOR_PATH = "DATA_CONFIG.DATA_AUGMENTOR"


# --------------------------------------------------------------------------------------------------
# value checks (each raises ConfigError naming `path`)


def _err(path: str, msg: str) -> ConfigError:
    return ConfigError(f"{path}: {msg}")


def _num(v, path: str, low: Optional[float] = None, high: Optional[float] = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise _err(path, f"expected a finite number, got {v!r}")
    f = float(v)
    if (low is not None and f < low) or (high is not None and f > high):
        raise _err(path, f"expected a number in [{low}, {high}], got {v!r}")
    return f


def _int(v, path: str, low: Optional[int] = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _err(path, f"expected an integer, got {v!r}")
    if low is not None and v < low:
        raise _err(path, f"expected an integer >= {low}, got {v!r}")
    return int(v)


def _bool(v, path: str) -> bool:
    if not isinstance(v, bool):
        raise _err(path, f"expected true/false, got {v!r}")
    return v


def _str(v, path: str, choices: Optional[Sequence[str]] = None) -> str:
    if not isinstance(v, str):
        raise _err(path, f"expected a string, got {v!r}")
    if choices is not None and v not in choices:
        raise _err(path, f"expected one of {list(choices)}, got {v!r}")
    return v


def _strs(v, path: str) -> Tuple[str, ...]:
    if not isinstance(v, (list, tuple)):
        raise _err(path, f"expected a list of strings, got {v!r}")
    return tuple(_str(x, f"{path}[{i}]") for i, x in enumerate(v))


def _range(
    v,
    path: str,
    *,
    symmetric_scalar: bool = False,
    scalar_ok: bool = False,
    low: Optional[float] = None,
    high: Optional[float] = None,
) -> Tuple[float, float]:
    """[lo, hi] with lo <= hi; a scalar a gives [-a, a] (symmetric_scalar) or [a, a] (scalar_ok)."""
    if not isinstance(v, (list, tuple)):
        if symmetric_scalar or scalar_ok:
            a = _num(v, path, low, high)
            return (-abs(a), abs(a)) if symmetric_scalar else (a, a)
        raise _err(path, f"expected [low, high], got {v!r}")
    if len(v) != 2:
        raise _err(path, f"expected [low, high] (2 numbers), got {len(v)} values {v!r}")
    lo, hi = (_num(x, f"{path}[{i}]", low, high) for i, x in enumerate(v))
    if lo > hi:
        raise _err(path, f"expected low <= high, got [{lo}, {hi}]")
    return lo, hi


def _angle_range(v, path):
    """An angle range in radians within ±2π; a scalar a means [-a, a]."""
    return _range(v, path, symmetric_scalar=True, low=-2 * math.pi, high=2 * math.pi)


def _name_counts(v, path: str) -> Tuple[Tuple[str, int], ...]:
    """['Car:15', 'Pedestrian: 8'] → (('Car', 15), ('Pedestrian', 8))."""
    out = []
    for i, s in enumerate(_strs(v, path)):
        name, sep, num = s.partition(":")
        try:
            n = int(num.strip())
        except ValueError:
            n = -1
        if not sep or not name.strip() or n < 0:
            raise _err(f"{path}[{i}]", f"expected 'Class:count' with a count >= 0, got {s!r}")
        out.append((name.strip(), n))
    return tuple(out)


class _Keys:
    """The mapping of one step: read keys by name, then refuse any key nobody read."""

    def __init__(self, d: Dict[str, Any], path: str, known: Sequence[str]):
        self.d, self.path, self.known = d, path, tuple(known)
        for k in d:
            if k not in self.known:
                raise _err(
                    f"{path}.{k}", f"unknown key (known here: {', '.join(sorted(self.known))})"
                )

    def get(self, key: str, conv, default=None, required: bool = False, **kw):
        p = f"{self.path}.{key}"
        if key not in self.d or self.d[key] is None:
            if required:
                raise _err(p, "required key is missing")
            return default
        return conv(self.d[key], p, **kw)


# --------------------------------------------------------------------------------------------------
# steps


@dataclass(frozen=True)
class GTSamplingStep:
    """``gt_sampling``: paste database objects (see :func:`gt_database.paste_objects`)."""

    db_info_path: str
    sample_groups: Tuple[Tuple[str, int], ...]
    min_points: Tuple[Tuple[str, int], ...] = ()
    drop_difficulty: Tuple[int, ...] = ()
    num_point_features: int = 4
    remove_extra_width: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    limit_whole_scene: bool = False
    use_road_plane: bool = True
    ground_margin: float = 1.0
    ground_min_points: int = 10
    ground_inlier: float = 0.1
    name: str = field(default="gt_sampling", init=False)

    KEYS = (
        "NAME",
        "DB_INFO_PATH",
        "PREPARE",
        "SAMPLE_GROUPS",
        "NUM_POINT_FEATURES",
        "DATABASE_WITH_FAKELIDAR",
        "REMOVE_EXTRA_WIDTH",
        "LIMIT_WHOLE_SCENE",
        "USE_ROAD_PLANE",
        "GROUND_MARGIN",
        "GROUND_MIN_POINTS",
        "GROUND_INLIER",
    )

    @classmethod
    def parse(cls, d, path: str, class_names: Sequence[str]) -> "GTSamplingStep":
        k = _Keys(d, path, cls.KEYS)
        paths = k.get("DB_INFO_PATH", _strs, required=True)
        if len(paths) != 1:
            raise _err(
                f"{path}.DB_INFO_PATH", f"expected one index file, got {len(paths)}: {list(paths)}"
            )
        if not paths[0].endswith(".json"):
            raise _err(
                f"{path}.DB_INFO_PATH[0]",
                "expected the JSON index written by det6d-gt-db (e.g. "
                f"'gt_database_train/db_infos.json'), got {paths[0]!r}: "
                "pickle files are never read",
            )
        groups = k.get("SAMPLE_GROUPS", _name_counts, required=True)
        for i, (n, _) in enumerate(groups):
            if n not in class_names:
                raise _err(
                    f"{path}.SAMPLE_GROUPS[{i}]",
                    f"class {n!r} is not in CLASS_NAMES {list(class_names)}",
                )
        prep = k.get("PREPARE", lambda v, p: v, {})
        if not isinstance(prep, dict):
            raise _err(f"{path}.PREPARE", f"expected a mapping, got {prep!r}")
        pk = _Keys(prep, f"{path}.PREPARE", ("filter_by_min_points", "filter_by_difficulty"))
        min_points = pk.get("filter_by_min_points", _name_counts, ())
        diff = pk.get("filter_by_difficulty", lambda v, p: v, [])
        if not isinstance(diff, (list, tuple)):
            raise _err(
                f"{path}.PREPARE.filter_by_difficulty", f"expected a list of integers, got {diff!r}"
            )
        drop = tuple(
            _int(x, f"{path}.PREPARE.filter_by_difficulty[{i}]", low=-1) for i, x in enumerate(diff)
        )
        if k.get("DATABASE_WITH_FAKELIDAR", _bool, False):
            raise _err(
                f"{path}.DATABASE_WITH_FAKELIDAR",
                "expected False: det6d-gt-db writes LiDAR-frame databases only, got True",
            )
        width = k.get("REMOVE_EXTRA_WIDTH", _list3, (0.0, 0.0, 0.0))
        return cls(
            db_info_path=paths[0],
            sample_groups=groups,
            min_points=min_points,
            drop_difficulty=drop,
            num_point_features=k.get("NUM_POINT_FEATURES", _int, 4, low=3),
            remove_extra_width=width,
            limit_whole_scene=k.get("LIMIT_WHOLE_SCENE", _bool, False),
            use_road_plane=k.get("USE_ROAD_PLANE", _bool, True),
            ground_margin=k.get("GROUND_MARGIN", _num, 1.0, low=0.0, high=20.0),
            ground_min_points=k.get("GROUND_MIN_POINTS", _int, 10, low=3),
            ground_inlier=k.get("GROUND_INLIER", _num, 0.1, low=1e-3, high=5.0),
        )

    def apply(self, points, boxes, labels, rng, gt_db, class_names):
        from .gt_database import paste_objects

        if gt_db is None:
            raise ValueError(
                "gt_db: the config has a gt_sampling step, so a GTDatabase is required, got None "
                "(KittiTrainDataset loads or builds it; det6d-gt-db DATA writes it)"
            )
        pts, b, lab, _ = paste_objects(points, boxes, labels, rng, gt_db, self, class_names)
        return pts, b, lab


def _list3(v, path: str) -> Tuple[float, float, float]:
    if not isinstance(v, (list, tuple)) or len(v) != 3:
        raise _err(path, f"expected 3 numbers, got {v!r}")
    out = tuple(_num(x, f"{path}[{i}]", low=0.0) for i, x in enumerate(v))
    return out  # type: ignore[return-value]


@dataclass(frozen=True)
class SlopeStep:
    """``slope_augmentation`` / ``random_make_slope_in_scene`` (angles stored in radians)."""

    mode: str = "improved"
    prob: float = 0.5
    distance: Tuple[float, float] = (14.0, 30.0)
    angle: Tuple[float, float] = (math.radians(10.0), math.radians(20.0))
    azimuth: Tuple[float, float] = (0.0, 0.0)
    downhill_prob: float = 0.0
    smooth: float = 0.0
    ground_z: Union[float, str] = aug.KITTI_GROUND_Z
    resimulate: bool = False
    name: str = "slope_augmentation"

    KEYS = (
        "NAME",
        "MODE",
        "PROB",
        "DISTANCE",
        "ANGLE_DEG",
        "AZIMUTH_DEG",
        "DOWNHILL_PROB",
        "SMOOTH",
        "GROUND_Z",
        "RESIMULATE",
    )
    OFFICIAL_KEYS = ("NAME", "PROB", "SLOPE_DISTANCE", "SLOPE_ANGLE", "SMOOTH")

    @classmethod
    def parse(cls, d, path: str) -> "SlopeStep":
        if d.get("NAME") == "random_make_slope_in_scene":
            return cls._parse_official(d, path)
        k = _Keys(d, path, cls.KEYS)
        mode = k.get("MODE", _str, "improved", choices=("official", "improved"))
        smooth_v = d.get("SMOOTH", False if mode == "official" else 0.0)
        if mode == "official":
            smooth = float(_bool(smooth_v, f"{path}.SMOOTH"))
            for key in ("AZIMUTH_DEG", "DOWNHILL_PROB", "GROUND_Z", "RESIMULATE"):
                if key in d:
                    raise _err(
                        f"{path}.{key}",
                        "only used with MODE: improved (the official slope "
                        "has its hinge at z = 0, ahead, uphill)",
                    )
        else:
            smooth = _num(smooth_v, f"{path}.SMOOTH", low=0.0, high=100.0)
        gz = d.get("GROUND_Z", aug.KITTI_GROUND_Z)
        if isinstance(gz, str):
            ground_z: Union[float, str] = _str(gz, f"{path}.GROUND_Z", choices=("auto",))
        else:
            ground_z = _num(gz, f"{path}.GROUND_Z")
        angle = k.get("ANGLE_DEG", _range, (10.0, 20.0), scalar_ok=True, low=-60.0, high=60.0)
        azim = k.get("AZIMUTH_DEG", _range, (0.0, 0.0), scalar_ok=True, low=-360.0, high=360.0)
        return cls(
            mode=mode,
            prob=k.get("PROB", _num, 0.5, low=0.0, high=1.0),
            distance=k.get("DISTANCE", _range, (14.0, 30.0), scalar_ok=True, low=0.0, high=200.0),
            angle=(math.radians(angle[0]), math.radians(angle[1])),
            azimuth=(math.radians(azim[0]), math.radians(azim[1])),
            downhill_prob=k.get("DOWNHILL_PROB", _num, 0.0, low=0.0, high=1.0),
            smooth=smooth,
            ground_z=ground_z,
            resimulate=k.get("RESIMULATE", _bool, False),
        )

    @classmethod
    def _parse_official(cls, d, path: str) -> "SlopeStep":
        k = _Keys(d, path, cls.OFFICIAL_KEYS)

        def mean_var(v, p):
            if not isinstance(v, dict) or set(v) != {"MEAN", "VAR"}:
                raise _err(p, f"expected {{MEAN: m, VAR: v}}, got {v!r}")
            m, s = _num(v["MEAN"], f"{p}.MEAN"), _num(v["VAR"], f"{p}.VAR", low=0.0)
            return m - s, m + s

        dist = k.get("SLOPE_DISTANCE", mean_var, required=True)
        ang = k.get("SLOPE_ANGLE", mean_var, required=True)
        return cls(
            mode="official",
            prob=k.get("PROB", _num, required=True, low=0.0, high=1.0),
            distance=dist,
            angle=(math.radians(ang[0]), math.radians(ang[1])),
            smooth=float(k.get("SMOOTH", _bool, False)),
            ground_z=0.0,
            name="random_make_slope_in_scene",
        )

    def apply(self, points, boxes, labels, rng, gt_db, class_names):
        # the draw happens whatever PROB is, so the rng stream does not depend on the outcome
        if rng.random() >= self.prob:
            return points, boxes, labels
        kw: Dict[str, Any] = dict(mode=self.mode, distance=self.distance, angle=self.angle)
        if self.mode == "official":
            kw["smooth"] = bool(self.smooth)
        else:
            kw.update(
                azimuth=self.azimuth,
                downhill_prob=self.downhill_prob,
                smooth=self.smooth,
                ground_z=self.ground_z,
                resimulate=self.resimulate,
            )
        pts, b = aug.slope_augment(points, boxes, rng, **kw)
        return pts, b, labels


@dataclass(frozen=True)
class FlipStep:
    axes: Tuple[str, ...] = ("x",)
    prob: float = 0.5
    name: str = field(default="random_world_flip", init=False)

    @classmethod
    def parse(cls, d, path: str) -> "FlipStep":
        k = _Keys(d, path, ("NAME", "ALONG_AXIS_LIST", "ENABLE_PROB"))
        axes = k.get("ALONG_AXIS_LIST", _strs, required=True)
        for i, a in enumerate(axes):
            _str(a, f"{path}.ALONG_AXIS_LIST[{i}]", choices=("x", "y"))
        return cls(axes=axes, prob=k.get("ENABLE_PROB", _num, 0.5, low=0.0, high=1.0))

    def apply(self, points, boxes, labels, rng, gt_db, class_names):
        pts, b = aug.random_flip(points, boxes, rng, axes=self.axes, p=self.prob)
        return pts, b, labels


@dataclass(frozen=True)
class RotationStep:
    angle: Tuple[float, float] = (-math.pi / 4, math.pi / 4)
    prob: float = 1.0
    name: str = field(default="random_world_rotation", init=False)

    @classmethod
    def parse(cls, d, path: str) -> "RotationStep":
        k = _Keys(d, path, ("NAME", "WORLD_ROT_ANGLE", "ENABLE_PROB"))
        return cls(
            angle=k.get("WORLD_ROT_ANGLE", _angle_range, required=True),
            prob=k.get("ENABLE_PROB", _num, 1.0, low=0.0, high=1.0),
        )

    def apply(self, points, boxes, labels, rng, gt_db, class_names):
        if self.prob < 1.0 and rng.random() >= self.prob:
            return points, boxes, labels
        pts, b = aug.global_rotation(points, boxes, rng, rot_range=self.angle)
        return pts, b, labels


@dataclass(frozen=True)
class ScalingStep:
    scale: Tuple[float, float] = (0.95, 1.05)
    prob: float = 1.0
    name: str = field(default="random_world_scaling", init=False)

    @classmethod
    def parse(cls, d, path: str) -> "ScalingStep":
        k = _Keys(d, path, ("NAME", "WORLD_SCALE_RANGE", "ENABLE_PROB"))
        return cls(
            scale=k.get("WORLD_SCALE_RANGE", _range, required=True, low=1e-3, high=1e3),
            prob=k.get("ENABLE_PROB", _num, 1.0, low=0.0, high=1.0),
        )

    def apply(self, points, boxes, labels, rng, gt_db, class_names):
        if self.scale[1] - self.scale[0] < 1e-3:  # the official no-op rule (no draw either)
            return points, boxes, labels
        if self.prob < 1.0 and rng.random() >= self.prob:
            return points, boxes, labels
        pts, b = aug.global_scaling(points, boxes, rng, scale_range=self.scale)
        return pts, b, labels


@dataclass(frozen=True)
class BoxNoiseStep:
    loc_noise: Tuple[float, float, float] = (1.0, 1.0, 0.0)
    scale: Tuple[float, float] = (1.0, 1.0)
    rotation: Tuple[float, float] = (0.0, 0.0)
    prob: float = 1.0
    name: str = field(default="random_box_noise", init=False)

    @classmethod
    def parse(cls, d, path: str) -> "BoxNoiseStep":
        k = _Keys(d, path, ("NAME", "LOC_NOISE", "SCALE_RANGE", "ROTATION_RANGE", "ENABLE_PROB"))
        loc = d.get("LOC_NOISE", [1.0, 1.0, 0.0])
        loc3 = (
            (_num(loc, f"{path}.LOC_NOISE", low=0.0),) * 3
            if not isinstance(loc, (list, tuple))
            else _list3(loc, f"{path}.LOC_NOISE")
        )
        sc = d.get("SCALE_RANGE", [1.0, 1.0])
        if not isinstance(sc, (list, tuple)):  # the official scalar form: [1 - s, 1 + s]
            s = _num(sc, f"{path}.SCALE_RANGE", low=0.0, high=0.99)
            scale = (1.0 - s, 1.0 + s)
        else:
            scale = _range(sc, f"{path}.SCALE_RANGE", low=1e-2, high=1e2)
        return cls(
            loc_noise=loc3,  # type: ignore[arg-type]
            scale=scale,
            rotation=k.get("ROTATION_RANGE", _angle_range, (0.0, 0.0)),
            prob=k.get("ENABLE_PROB", _num, 1.0, low=0.0, high=1.0),
        )

    def apply(self, points, boxes, labels, rng, gt_db, class_names):
        if self.prob < 1.0 and rng.random() >= self.prob:
            return points, boxes, labels
        pts, b = box_noise(
            points,
            boxes,
            rng,
            loc_noise=self.loc_noise,
            scale_range=self.scale,
            rotation_range=self.rotation,
        )
        return pts, b, labels


Step = Union[GTSamplingStep, SlopeStep, FlipStep, RotationStep, ScalingStep, BoxNoiseStep]
_PARSERS = {
    "gt_sampling": None,  # needs the class names
    "slope_augmentation": SlopeStep.parse,
    "random_make_slope_in_scene": SlopeStep.parse,
    "random_world_flip": FlipStep.parse,
    "random_world_rotation": RotationStep.parse,
    "random_world_scaling": ScalingStep.parse,
    "random_box_noise": BoxNoiseStep.parse,
}


def box_noise(
    points,
    boxes,
    rng: np.random.Generator,
    *,
    loc_noise=(1.0, 1.0, 0.0),
    scale_range=(1.0, 1.0),
    rotation_range=(0.0, 0.0),
    num_try: int = 100,
    extra_width: float = 0.1,
):
    """Move, scale and turn each box (and the points inside it grown by `extra_width`) by a random
    draw whose BEV footprint (grown by `extra_width`) overlaps no other box; a box without such a
    draw in `num_try` stays. The x, y noise moves the box in its own ground plane and the z noise
    along its up axis, the turn is about its up axis (rz += δ), scaling is about the bottom centre —
    so a tilted box stays on its slope; for flat boxes this is the official ``box_noise``.
    """
    from ..ops import iou_bev

    pts = np.array(points, copy=True)
    b = as_boxes9(boxes).copy()
    nb = b.shape[0]
    if nb == 0:
        return pts, b
    loc = rng.normal(scale=np.asarray(loc_noise, dtype=np.float64), size=(nb, num_try, 3))
    scl = rng.uniform(scale_range[0], scale_range[1], size=(nb, num_try))
    rot = rng.uniform(rotation_range[0], rotation_range[1], size=(nb, num_try))
    rmat = rotation_matrices(b)
    up = rmat[:, :, 2]
    # (tx, ty) move the box in its ground plane (tz chosen so that this part is ⟂ its up axis); the
    # drawn z noise moves it along its up axis (for a flat box: exactly the official x, y, z noise)
    along_up = loc[:, :, 2].copy()
    loc[:, :, 2] = -(up[:, None, 0] * loc[:, :, 0] + up[:, None, 1] * loc[:, :, 1]) / up[:, None, 2]
    loc += along_up[:, :, None] * up[:, None, :]
    grown = b.copy()
    grown[:, 3:6] += extra_width
    owner = np.full(pts.shape[0], -1, dtype=np.int64)
    inside = aug.points_in_boxes_mask(pts, grown)
    has = inside.any(axis=1)
    owner[has] = np.argmax(inside[has], axis=1)  # the first box wins, as in the official code
    current = grown.copy()
    new = b.copy()
    for i in range(nb):
        cand = np.repeat(grown[i : i + 1], num_try, axis=0)
        cand[:, :3] += loc[i] + up[i] * (b[i, DZ] * (scl[i, :, None] - 1) / 2)
        cand[:, 3:6] = b[i, 3:6] * scl[i, :, None] + extra_width
        cand[:, 6] += rot[i]
        others = np.delete(current, i, axis=0)
        ok = (
            np.ones(num_try, dtype=bool)
            if others.shape[0] == 0
            else iou_bev(cand, others).max(axis=1) <= 0
        )
        if not ok.any():
            continue
        j = int(np.argmax(ok))
        current[i] = cand[j]
        s, t, d = scl[i, j], loc[i, j], rot[i, j]
        new[i, :3] = b[i, :3] + t + up[i] * (b[i, DZ] * (s - 1) / 2)
        new[i, 3:6] = b[i, 3:6] * s
        new[i, 6] = limit_period(b[i, 6] + d)
        sel = owner == i
        if sel.any():
            local = (pts[sel, :3].astype(np.float64) - b[i, :3]) @ rmat[i]  # Rᵀ (p - c)
            r_new = rotation_matrices(new[i : i + 1])[0]
            pts[sel, :3] = (s * local) @ r_new.T + new[i, :3]
    return pts, new


@dataclass(frozen=True)
class AugmentorConfig:
    """The parsed ``DATA_AUGMENTOR`` section: the enabled steps in order, and the class names."""

    steps: Tuple[Step, ...]
    class_names: Tuple[str, ...]
    disabled: Tuple[str, ...] = ()

    @classmethod
    def from_config(cls, config: Det6DConfig) -> "AugmentorConfig":
        """Read ``config.data_config.data_augmentor`` (no section: no augmentation)."""
        opaque = config.data_config.data_augmentor
        value = None if opaque is None else opaque.value()
        return cls.from_dict(value, config.class_names)

    @classmethod
    def from_dict(
        cls, d: Optional[Dict[str, Any]], class_names: Sequence[str], path: str = AUGMENTOR_PATH
    ) -> "AugmentorConfig":
        class_names = tuple(class_names)
        if d is None:
            return cls(steps=(), class_names=class_names)
        if not isinstance(d, dict):
            raise _err(path, f"expected a mapping, got {d!r}")
        k = _Keys(d, path, ("DISABLE_AUG_LIST", "AUG_CONFIG_LIST"))
        disabled = k.get("DISABLE_AUG_LIST", _strs, ())
        lst = k.get("AUG_CONFIG_LIST", lambda v, p: v, [])
        if not isinstance(lst, (list, tuple)):
            raise _err(f"{path}.AUG_CONFIG_LIST", f"expected a list of steps, got {lst!r}")
        steps: List[Step] = []
        for i, entry in enumerate(lst):
            p = f"{path}.AUG_CONFIG_LIST[{i}]"
            if not isinstance(entry, dict):
                raise _err(p, f"expected a mapping with NAME, got {entry!r}")
            if "NAME" not in entry:
                raise _err(f"{p}.NAME", "required key is missing")
            name = _str(entry["NAME"], f"{p}.NAME")
            if name in disabled:
                continue
            if name not in _PARSERS:
                raise _err(f"{p}.NAME", f"expected one of {sorted(_PARSERS)}, got {name!r}")
            if name == "gt_sampling":
                steps.append(GTSamplingStep.parse(entry, p, class_names))
            else:
                steps.append(_PARSERS[name](entry, p))
        names = [s.name for s in steps]
        for n in set(names):
            if names.count(n) > 1:
                raise _err(f"{path}.AUG_CONFIG_LIST", f"step {n!r} appears {names.count(n)} times")
        return cls(steps=tuple(steps), class_names=class_names, disabled=disabled)

    @property
    def gt_sampling(self) -> Optional[GTSamplingStep]:
        for s in self.steps:
            if isinstance(s, GTSamplingStep):
                return s
        return None

    @property
    def names(self) -> Tuple[str, ...]:
        return tuple(s.name for s in self.steps)

    def apply(
        self,
        points: np.ndarray,
        boxes: np.ndarray,
        labels: np.ndarray,
        rng: np.random.Generator,
        gt_db=None,
    ):
        """Run the steps in order. points (N, 3 + C) float, boxes (G, 7 | 9), labels (G,) 1-based.

        Returns (points (M, 3 + C) float32, boxes (G', 9) float64 with rz wrapped to [-π, π),
        labels (G',) int64). All randomness comes from `rng`.
        """
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"points: expected shape (N, 3 + C), got {pts.shape}")
        b = as_boxes9(boxes)
        lab = np.asarray(labels, dtype=np.int64).reshape(-1)
        if lab.shape[0] != b.shape[0]:
            raise ValueError(f"labels: expected ({b.shape[0]},) to match boxes, got {lab.shape}")
        for step in self.steps:
            pts, b, lab = step.apply(pts, b, lab, rng, gt_db, self.class_names)
        b = as_boxes9(b).copy()
        b[:, 6] = limit_period(b[:, 6])
        return np.asarray(pts, dtype=np.float32), b, np.asarray(lab, dtype=np.int64)
