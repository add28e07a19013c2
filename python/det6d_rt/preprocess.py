"""Test-time preprocessing of a LiDAR scan (DESIGN §6), made deterministic; numpy and one C++ op
(the crop, ``det6d_rt.ops.crop_rows``).

Steps, in this order (every step keeps the scan order of the rows it keeps):

1. drop rows with a non-finite value in the used columns (counted in ``n_nonfinite``);
2. optional camera-FOV crop (KITTI ``FOV_POINTS_ONLY``: projected inside the image, depth ≥ 0);
3. crop to POINT_CLOUD_RANGE on **x and y, inclusive** — the official ``mask_points_by_range``; z is
   not cropped unless ``crop_z=True`` (point-based nets see objects high on a slope that way);
4. sample to exactly ``num_points`` (official ``sample_points`` rule):

   * more points: keep every point with ``||xyz|| >= 40 m`` and draw the rest among the near points
     without replacement; if the far points alone are more than ``num_points``, draw uniformly from
     all;
   * fewer points: all of them, then random duplicates (without replacement while possible);
   * exactly ``num_points``: used as is, in order;
   * ``indices`` given: exactly those rows of the cropped cloud, in that order (reproduces a
     recorded subset).

   Draws use ``np.random.default_rng(seed)`` created per call (same input + seed → same output) and
   the chosen indices are **sorted ascending** (scan order). The official code shuffles at test
   time; we do not, so a run is reproducible. With seed 1 this reproduces the case_a input of KITTI
   000000 exactly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

__all__ = ["Preprocessed", "preprocess", "crop_mask", "fov_mask", "sample_indices", "FAR_THRESHOLD"]

FAR_THRESHOLD = 40.0  # metres; the official sample_points keeps every point at least this far
DEFAULT_RANGE = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)


@dataclass(frozen=True)
class Preprocessed:
    """Output of :func:`preprocess`.

    points: (num_points, C) float32 network input; source_index: (num_points,) int64 row of each
    point in the raw input; the counts say what each step removed.
    """

    points: np.ndarray
    source_index: np.ndarray
    n_input: int
    n_nonfinite: int
    n_outside_fov: int
    n_outside_range: int
    n_cropped: int  # points left after the crops, before sampling
    n_far: int      # of those, points with ||xyz|| >= 40 m

    @property
    def n_duplicates(self) -> int:
        return max(0, int(self.points.shape[0]) - self.n_cropped)


def _f32_bounds(lo: float, hi: float) -> Tuple[np.float32, np.float32]:
    """The float32 interval [a, b] holding exactly the float32 values v with lo <= v <= hi (float64
    comparison): a is the smallest float32 >= lo, b the largest <= hi."""
    with np.errstate(over="ignore"):  # a limit beyond float32's range rounds to ±inf: still right
        a, b = np.float32(lo), np.float32(hi)
    if np.float64(a) < lo:
        a = np.nextafter(a, np.float32(np.inf))
    if np.float64(b) > hi:
        b = np.nextafter(b, np.float32(-np.inf))
    return a, b


def _limits(points: np.ndarray, point_cloud_range: Sequence[float], crop_z: bool):
    """[(column, lo, hi)] of the crop, compared as the official code does (float32 points vs a
    float64 array: a point at float32(70.4) = 70.40000153 lies outside 70.4). For float32 points
    the float64 limits become the float32 bounds that decide every value the same way, which
    spares the float64 casts of the columns (a third of preprocess on a 120 k-point scan)."""
    r = [np.float64(v) for v in point_cloud_range]
    cols = [(a, r[a], r[a + 3]) for a in range(3 if crop_z else 2)]
    if points.dtype == np.float32:
        cols = [(a, *_f32_bounds(lo, hi)) for a, lo, hi in cols]
    return cols


def crop_mask(
    points: np.ndarray, point_cloud_range: Sequence[float], crop_z: bool = False) -> np.ndarray:
    """(N,) bool: x and y inside the range, inclusive (and z too if `crop_z`)."""
    m = None
    for col, lo, hi in _limits(points, point_cloud_range, crop_z):
        v = points[:, col]
        inside = v >= lo
        inside &= v <= hi
        m = inside if m is None else (m & inside)
    return m


def _crop_rows(points: np.ndarray, point_cloud_range: Sequence[float], crop_z: bool) -> np.ndarray:
    """Indices of the rows :func:`crop_mask` keeps, increasing: float32 points in one C++ pass
    (``det6d_rt.ops.crop_rows``), others by the mask."""
    if points.dtype != np.float32:
        with np.errstate(invalid="ignore"):
            return np.flatnonzero(crop_mask(points, point_cloud_range, crop_z))
    from .ops import crop_rows

    cols = _limits(points, point_cloud_range, crop_z)
    return crop_rows(points, [lo for _, lo, _ in cols], [hi for _, _, hi in cols])


def fov_mask(points: np.ndarray, calib, image_shape: Tuple[int, int]) -> np.ndarray:
    """(N,) bool: projects inside an image of `image_shape` (height, width), depth >= 0."""
    uv, depth = calib.lidar_to_img(points[:, :3])
    h, w = int(image_shape[0]), int(image_shape[1])
    with np.errstate(invalid="ignore"):
        return (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (depth >= 0)


def _depth(xyz: np.ndarray) -> np.ndarray:
    """(N,) float32 ||xyz||, rounded as ``np.linalg.norm(xyz, axis=1)`` on float32 (the official
    code): squares summed left to right, then sqrt, so the 40 m boundary is decided identically."""
    x = xyz[:, 0].astype(np.float32, copy=False)
    y = xyz[:, 1].astype(np.float32, copy=False)
    z = xyz[:, 2].astype(np.float32, copy=False)
    s = x * x
    s += y * y
    s += z * z
    return np.sqrt(s, out=s)


def sample_indices(xyz: np.ndarray, num_points: int, seed: int = 0) -> Tuple[np.ndarray, int]:
    """(num_points,) int64 indices of the official sampling rule (sorted) and the far count."""
    n = xyz.shape[0]
    rng = np.random.default_rng(seed)
    # float32 norm as in the official code, so the 40 m boundary is decided identically
    far = _depth(xyz) >= np.float32(FAR_THRESHOLD)
    n_far = int(np.count_nonzero(far))
    if n == num_points:
        return np.arange(n, dtype=np.int64), n_far
    if n > num_points:
        # The draws are distinct rows: marking them and reading the marks back in order sorts
        # them in one pass (np.sort of the 16384 indices took 3x as long).
        if num_points > n_far:
            near_idx = np.flatnonzero(~far)
            chosen = rng.choice(near_idx, num_points - n_far, replace=False)
            mark = far.copy()
            mark[chosen] = True
        else:
            mark = np.zeros(n, dtype=bool)
            mark[rng.choice(n, num_points, replace=False)] = True
        return np.flatnonzero(mark).astype(np.int64, copy=False), n_far
    if n == 0:
        raise ValueError(
            f"points: no point left after the crops; cannot sample {num_points} points")
    extra = rng.choice(n, num_points - n, replace=(num_points - n) > n)
    return np.concatenate([np.arange(n, dtype=np.int64), np.sort(extra).astype(np.int64)]), n_far


def preprocess(
    points,
    *,
    point_cloud_range: Sequence[float] = DEFAULT_RANGE,
    num_points: int = 16384,
    num_features: int = 4,
    seed: int = 0,
    crop_z: bool = False,
    calib=None,
    image_shape: Optional[Tuple[int, int]] = None,
    indices=None,
    checked_finite: bool = False,
) -> Preprocessed:
    """Crop and sample a raw scan into the network input (see the module docstring for the rules).

    Parameters ---------- points : (N, C >= num_features) float array: x, y, z, intensity, ...
    point_cloud_range : [x_min, y_min, z_min, x_max, y_max, z_max] num_points : points fed to the
    network (16384) num_features : leading columns kept (4 = x, y, z, intensity) seed : seed of the
    sampling rng (a fresh ``np.random.default_rng(seed)`` per call) crop_z : also crop z to the
    range (the official test pipeline does not) calib, image_shape : a
    ``det6d_rt.data.calib.Calibration`` and the image (height, width) for the FOV crop indices :
    (num_points,) rows of the cropped cloud to use instead of sampling checked_finite : the caller
    has checked that every value of `points` is finite (the Detector's input check does): step 1's
    check (~0.1 ms on a 120 k-point scan) is skipped

    Returns
    -------
    Preprocessed with points (num_points, num_features) float32.
    """
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] < num_features:
        raise ValueError(f"points: expected shape (N, >={num_features}), got {arr.shape}")
    if arr.dtype.kind not in "fiu":
        raise TypeError(f"points: expected a float array, got dtype {arr.dtype}")
    if len(point_cloud_range) != 6:
        raise ValueError(f"point_cloud_range: expected 6 values, got {len(point_cloud_range)}")
    if num_points < 1:
        raise ValueError(f"num_points: expected >= 1, got {num_points}")
    if (calib is None) != (image_shape is None):
        raise ValueError("calib and image_shape: give both for the FOV crop, or neither")
    pts = arr[:, :num_features]
    if pts.dtype != np.float32:
        pts = pts.astype(np.float32)
    n_input = pts.shape[0]

    # fast path: one flat sum is finite unless some value is not (or the sum overflows: then check
    # rows)
    with np.errstate(over="ignore", invalid="ignore"):
        all_finite = checked_finite or bool(np.isfinite(pts.sum()))
    keep = np.ones(n_input, dtype=bool) if all_finite else np.isfinite(pts).all(axis=1)
    n_nonfinite = n_input - int(np.count_nonzero(keep))
    n_outside_fov = 0
    if calib is not None:
        fov = fov_mask(np.where(keep[:, None], pts, 0), calib, image_shape) & keep
        n_outside_fov = int(np.count_nonzero(keep)) - int(np.count_nonzero(fov))
        keep = fov
    src = _crop_rows(pts, point_cloud_range, crop_z)
    n_kept = n_input
    if n_nonfinite or calib is not None:
        src = src[keep[src]]
        n_kept = int(np.count_nonzero(keep))
    n_outside_range = n_kept - int(src.shape[0])
    # np.take on axis 0 copies whole rows; pts[src] on a 2-D array is ~8x slower here
    cropped = np.take(pts, src, axis=0)

    if indices is not None:
        idx = np.asarray(indices)
        if idx.ndim != 1 or idx.shape[0] != num_points or idx.dtype.kind not in "iu":
            raise ValueError(
                f"indices: expected ({num_points},) integers, got {idx.shape} {idx.dtype}")
        if idx.size and (idx.min() < 0 or idx.max() >= cropped.shape[0]):
            raise ValueError(f"indices: values must be in [0, {cropped.shape[0]}) "
                             "(points after the crops), "
                             f"got [{idx.min()}, {idx.max()}]")
        idx = idx.astype(np.int64)
        n_far = int(np.count_nonzero(_depth(cropped) >= np.float32(FAR_THRESHOLD)))
    else:
        idx, n_far = sample_indices(cropped, num_points, seed)
    return Preprocessed(
        points=np.take(cropped, idx, axis=0),
        source_index=np.take(src, idx),
        n_input=n_input,
        n_nonfinite=n_nonfinite,
        n_outside_fov=n_outside_fov,
        n_outside_range=n_outside_range,
        n_cropped=int(cropped.shape[0]),
        n_far=n_far,
    )


def preprocess_for(config, points, **kwargs) -> Preprocessed:
    """:func:`preprocess` with the range and point count of a Det6DConfig."""
    kwargs.setdefault("point_cloud_range", config.point_cloud_range)
    kwargs.setdefault("num_points", config.num_points)
    kwargs.setdefault("num_features", config.data_config.num_point_features)
    return preprocess(points, **kwargs)


__all__.append("preprocess_for")
