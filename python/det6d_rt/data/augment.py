"""World augmentations that keep 9-DoF boxes exact, and Slope-Aug (DESIGN.md §2, §9).

Boxes are ``(N, 9)`` ``[x, y, z, dx, dy, dz, rz, ry, rx]`` (7 columns are accepted and come out as
9) with ``R = Rx(rx) · Ry(ry) · Rz(rz)``. Every rigid world transform ``T`` is applied to a box as
``R' = T · R`` and converted back with :func:`det6d_rt.boxes.matrix_to_euler`, so pitch and roll
stay right whatever the yaw (the official global rotation rotates the (ry, rx) pair as a vector,
with the wrong sign on one of the cross terms). Points are ``(N, 3 + C)``; extra columns (intensity)
are kept.

Slope-Aug
---------
``mode="official"`` reproduces the De6D code: hinge line ``x = d`` at height 0 (the sensor's
height), points and box centres with x > d rotated about the y axis through ``(d, 0, 0)`` by ``-a``
(a > 0 is uphill), boxes ``ry -= a``; ``smooth`` splits the angle over two hinges on a circle of
radius d / a.

``mode="improved"`` (default) bends the ground instead: the hinge lies on the ground (``ground_z``,
KITTI's -1.73 m), its normal direction in the ground plane is any azimuth (``azimuth``), the angle
may be negative (downhill), a sideways azimuth gives roll, and ``smooth`` > 0 is the length (m) of a
circular-arc transition — every point keeps its arc length along the ground and its height above it,
so there is no seam gap or overlap. Objects cut by the hinge move rigidly with the transform of
their bottom centre (points inside a box follow the box). ``resimulate=True`` then makes the moved
part look scanned: moved points above the scan's top beam are dropped, and moved points hidden
behind nearer returns in the same range-image cell (0.4° elevation × 0.2° azimuth) are removed
(occlusion). It does not re-create returns the original scan never had.
"""

from __future__ import annotations

from typing import Optional, Sequence, Tuple, Union

import numpy as np

from ..boxes import DZ, as_boxes9, limit_period, matrix_to_euler, rotation_matrices

__all__ = [
    "points_in_boxes_mask",
    "transform_boxes",
    "random_flip",
    "global_rotation",
    "global_scaling",
    "slope_augment",
    "estimate_ground_z",
    "SlopeParams",
]

KITTI_GROUND_Z = -1.73


def _points(points) -> np.ndarray:
    p = np.array(
        points,
        dtype=np.float64 if np.asarray(points).dtype != np.float32 else np.float32,
        copy=True,
    )
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"points: expected shape (N, 3 + C), got {p.shape}")
    return p


def points_in_boxes_mask(points: np.ndarray, boxes: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """(N, B) bool: point n lies in box b (full pose, faces inclusive).

    Each box is grown by `margin` metres on every side.
    """
    p = np.asarray(points, dtype=np.float64)[:, :3]
    b = as_boxes9(boxes)
    if b.shape[0] == 0 or p.shape[0] == 0:
        return np.zeros((p.shape[0], b.shape[0]), dtype=bool)
    rot = rotation_matrices(b)
    out = np.empty((p.shape[0], b.shape[0]), dtype=bool)
    for j in range(b.shape[0]):
        local = (p - b[j, :3]) @ rot[j]  # rows: Rᵀ (p - c)
        out[:, j] = np.all(np.abs(local) <= b[j, 3:6] / 2 + margin + 1e-9, axis=1)
    return out


def transform_boxes(
    boxes: np.ndarray, rot: np.ndarray, trans: Optional[np.ndarray] = None
) -> np.ndarray:
    """Boxes after the rigid map ``p ↦ rot · p + trans`` (rot (3, 3) or per box (N, 3, 3))."""
    b = as_boxes9(boxes).copy()
    n = b.shape[0]
    r = np.broadcast_to(np.asarray(rot, dtype=np.float64), (n, 3, 3))
    t = (
        np.zeros((n, 3))
        if trans is None
        else np.broadcast_to(np.asarray(trans, dtype=np.float64), (n, 3))
    )
    if n == 0:
        return b
    b[:, :3] = np.einsum("nij,nj->ni", r, b[:, :3]) + t
    b[:, 6:9] = matrix_to_euler(r @ rotation_matrices(b))
    b[:, 6] = limit_period(b[:, 6])
    return b


def random_flip(
    points, boxes, rng: np.random.Generator, axes: Sequence[str] = ("x",), p: float = 0.5
):
    """Mirror the world, each axis with probability p: "x" flips y → -y, "y" flips x → -x.

    The box is mirrored and re-expressed as a proper rotation (boxes are symmetric):
    flip "x": (rz, ry, rx) → (-rz, ry, -rx); flip "y": → (π - rz, -ry, rx).
    """
    pts, b = _points(points), as_boxes9(boxes).copy()
    for ax in axes:
        if ax not in ("x", "y"):
            raise ValueError(f"axes: expected 'x' or 'y', got {ax!r}")
        if rng.random() >= p:
            continue
        if ax == "x":
            pts[:, 1] = -pts[:, 1]
            b[:, 1] = -b[:, 1]
            b[:, 6], b[:, 8] = -b[:, 6], -b[:, 8]
        else:
            pts[:, 0] = -pts[:, 0]
            b[:, 0] = -b[:, 0]
            b[:, 6], b[:, 7] = np.pi - b[:, 6], -b[:, 7]
        b[:, 6] = limit_period(b[:, 6])
    return pts, b


def _rz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def global_rotation(
    points,
    boxes,
    rng: np.random.Generator,
    rot_range: Tuple[float, float] = (-np.pi / 4, np.pi / 4),
    angle: Optional[float] = None,
):
    """Rotate the world about z by U[rot_range] (or `angle`); pitch and roll follow exactly."""
    theta = float(rng.uniform(*rot_range)) if angle is None else float(angle)
    r = _rz(theta)
    pts = _points(points)
    pts[:, :3] = pts[:, :3] @ r.T
    return pts, transform_boxes(boxes, r)


def global_scaling(
    points,
    boxes,
    rng: np.random.Generator,
    scale_range: Tuple[float, float] = (0.95, 1.05),
    scale: Optional[float] = None,
):
    """Scale the world about the origin by U[scale_range] (or `scale`); angles are unchanged."""
    s = float(rng.uniform(*scale_range)) if scale is None else float(scale)
    pts, b = _points(points), as_boxes9(boxes).copy()
    pts[:, :3] *= s
    b[:, :6] *= s
    return pts, b


class SlopeParams(dict):
    """What :func:`slope_augment` drew.

    Keys: distance, angle (rad, > 0 uphill), azimuth (rad), ground_z, smooth.
    """


def _rotvec_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations by `angle` (N,) about the unit `axis` (3,) (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    a = np.asarray(angle, dtype=np.float64).reshape(-1, 1, 1)
    return np.eye(3)[None] + np.sin(a) * kx[None] + (1 - np.cos(a)) * (kx @ kx)[None]


def _bend(s: np.ndarray, h: np.ndarray, angle: float, length: float):
    """Bent-ground map of (along-distance past the hinge s, height above ground h).

    Returns (new s, new h, local ground angle θ(s)). θ rises linearly from 0 to `angle` over
    `length` metres (a circular arc; length 0 = sharp hinge), then stays; arc length and normal
    height are kept.
    """
    theta = np.where(s <= 0, 0.0, angle * (np.clip(s / length, 0.0, 1.0) if length > 0 else 1.0))
    sa = np.clip(s, 0.0, length) if length > 0 else np.zeros_like(s)  # part of s on the arc
    if length > 0 and angle != 0:
        kappa = angle / length
        gs, gh = np.sin(kappa * sa) / kappa, (1 - np.cos(kappa * sa)) / kappa
    else:
        gs, gh = sa.copy(), np.zeros_like(sa)
    rest = np.maximum(s - (length if length > 0 else 0.0), 0.0)  # straight part beyond the arc
    gs = gs + rest * np.cos(theta)
    gh = gh + rest * np.sin(theta)
    gs = np.where(s <= 0, s, gs)
    return gs - h * np.sin(theta), gh + h * np.cos(theta), theta


def _uniform(rng, v) -> float:
    if np.ndim(v) == 0:
        return float(v)
    lo, hi = v
    return float(rng.uniform(lo, hi))


def slope_augment(
    points: np.ndarray,
    boxes: np.ndarray,
    rng: np.random.Generator,
    *,
    mode: str = "improved",
    distance: Union[float, Tuple[float, float]] = (14.0, 30.0),
    angle: Union[float, Tuple[float, float]] = (np.deg2rad(10), np.deg2rad(20)),
    azimuth: Union[float, Tuple[float, float]] = 0.0,
    downhill_prob: float = 0.0,
    ground_z: Union[float, str] = KITTI_GROUND_Z,
    smooth: Union[bool, float] = 0.0,
    resimulate: bool = False,
    return_params: bool = False,
):
    """Synthesize a slope: points and boxes beyond a hinge line are bent up (or down).

    Parameters
    ----------
    points : (N, 3 + C) float32 / float64.
    boxes : (B, 7 | 9) LiDAR boxes.
    rng : numpy Generator (all randomness comes from it).
    mode : "improved" or "official" (see module docstring).
    distance, angle, azimuth : value or (low, high) of a uniform draw; metres / radians. `angle` > 0
        is uphill. `azimuth` is the direction of the slope in the ground plane (0 = ahead, +x;
        π/2 = to the left, which gives roll). The official mode uses azimuth 0 and ignores it.
    downhill_prob : probability of negating the angle (improved mode).
    ground_z : ground height at the hinge (improved mode), or "auto" for :func:`estimate_ground_z`
        near the hinge; the official hinge is at z = 0.
    smooth : improved mode — length (m) of the arc transition (0 = sharp); official mode — truthy to
        split the angle over two hinges as the official code does.
    resimulate : improved mode — drop moved points that the sensor could not see (module docstring).
    return_params : also return the :class:`SlopeParams` drawn.

    Returns
    -------
    (points (M, 3 + C), boxes (B, 9)[, params]) — M < N only with `resimulate`.
    """
    pts = _points(points)
    b = as_boxes9(boxes).copy()
    d = _uniform(rng, distance)
    a = _uniform(rng, angle)
    if mode == "official":
        params = SlopeParams(
            distance=d, angle=a, azimuth=0.0, ground_z=0.0, smooth=float(bool(smooth)), mode=mode
        )
        if smooth:
            radius = d / abs(a) if a else np.inf
            for theta in (
                0.0,
                -a,
            ):  # the official hinges: (d, 0, 0), then one on the circle, each by a / 2
                hinge = np.array(
                    [
                        d - radius * np.sin(theta) if np.isfinite(radius) else d,
                        0.0,
                        radius - radius * np.cos(theta) if np.isfinite(radius) else 0.0,
                    ]
                )
                pts, b = _official_hinge(pts, b, hinge, a / 2)
        else:
            pts, b = _official_hinge(pts, b, np.array([d, 0.0, 0.0]), a)
        return (pts, b, params) if return_params else (pts, b)
    if mode != "improved":
        raise ValueError(f"mode: expected 'improved' or 'official', got {mode!r}")
    phi = _uniform(rng, azimuth)
    if downhill_prob > 0 and rng.random() < downhill_prob:
        a = -a
    length = float(smooth) if not isinstance(smooth, bool) else (4.0 if smooth else 0.0)
    if isinstance(ground_z, str):
        if ground_z != "auto":
            raise ValueError(f"ground_z: expected a height (m) or 'auto', got {ground_z!r}")
        ground_z = estimate_ground_z(pts, d, phi)
    params = SlopeParams(
        distance=d, angle=a, azimuth=phi, ground_z=ground_z, smooth=length, mode=mode
    )

    u = np.array([np.cos(phi), np.sin(phi), 0.0])  # slope direction (ground plane)
    t = np.array([-np.sin(phi), np.cos(phi), 0.0])  # hinge axis
    origin = d * u + np.array([0.0, 0.0, ground_z])

    def bend_points(xyz):
        rel = xyz - origin
        s, h = rel @ u, rel[:, 2]
        lat = rel @ t
        s2, h2, theta = _bend(s, h, a, length)
        return (
            origin + s2[:, None] * u + lat[:, None] * t + h2[:, None] * np.array([0, 0, 1.0]),
            theta,
        )

    xyz = pts[:, :3].astype(np.float64)
    new_xyz, _ = bend_points(xyz)
    # Objects: a rigid motion fixed by the bottom centre (rotation θ about the hinge axis).
    if b.shape[0]:
        rot_b = rotation_matrices(b)
        bottom = b[:, :3] - rot_b[:, :, 2] * (b[:, DZ : DZ + 1] / 2)
        new_bottom, theta_b = bend_points(bottom)
        # the bent ground rotates "beyond" upward for a > 0: a rotation by -θ about t (right-hand
        # rule)
        r_slope = _rotvec_matrix(t, -theta_b)
        inside = points_in_boxes_mask(xyz, b)
        moved_by_box = inside.any(axis=1)
        owner = np.argmax(inside, axis=1)
        idx = np.flatnonzero(moved_by_box)
        if idx.size:
            j = owner[idx]
            new_xyz[idx] = np.einsum("nij,nj->ni", r_slope[j], xyz[idx] - bottom[j]) + new_bottom[j]
        new_rot = r_slope @ rot_b
        centre = new_bottom + new_rot[:, :, 2] * (b[:, DZ : DZ + 1] / 2)
        b[:, :3] = centre
        b[:, 6:9] = matrix_to_euler(new_rot)
        b[:, 6] = limit_period(b[:, 6])
    moved = np.any(np.abs(new_xyz - xyz) > 1e-9, axis=1)
    pts[:, :3] = new_xyz
    if resimulate:
        keep = _visible(pts[:, :3], moved, xyz)
        pts = pts[keep]
    return (pts, b, params) if return_params else (pts, b)


def estimate_ground_z(
    points: np.ndarray,
    distance: float,
    azimuth: float,
    band: float = 5.0,
    lateral: float = 20.0,
    min_points: int = 50,
) -> float:
    """Ground height near the hinge line: the 10th percentile of z of the points within `band` m of
    it (and `lateral` m of the slope axis); KITTI's -1.73 m when fewer than `min_points` are there.
    """
    p = np.asarray(points, dtype=np.float64)[:, :3]
    s = p[:, 0] * np.cos(azimuth) + p[:, 1] * np.sin(azimuth)
    lat = -p[:, 0] * np.sin(azimuth) + p[:, 1] * np.cos(azimuth)
    sel = (np.abs(s - distance) < band) & (np.abs(lat) < lateral)
    if sel.sum() < min_points:
        return KITTI_GROUND_Z
    return float(np.percentile(p[sel, 2], 10))


def _official_hinge(pts: np.ndarray, b: np.ndarray, hinge: np.ndarray, a: float):
    """Rotate everything with x > hinge x about the y axis through `hinge` by -a; boxes ry -= a."""
    c, s = np.cos(-a), np.sin(-a)
    ry_m = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    m = pts[:, 0] > hinge[0]
    pts[m, :3] = ((pts[m, :3].astype(np.float64) - hinge) @ ry_m.T + hinge).astype(pts.dtype)
    mb = b[:, 0] > hinge[0]
    b[mb, :3] = (b[mb, :3] - hinge) @ ry_m.T + hinge
    b[mb, 7] -= a  # the official update: additive on ry (exact for boxes without roll)
    b[:, 6:9] = limit_period(b[:, 6:9])
    return pts, b


def _visible(
    xyz: np.ndarray,
    moved: np.ndarray,
    original: np.ndarray,
    elev_res: float = np.deg2rad(0.4),
    azim_res: float = np.deg2rad(0.2),
    margin: float = 1.0,
) -> np.ndarray:
    """Mask of the points a scan would still return once the moved ones changed place.

    See the module docstring for the visibility model.
    """
    rng_ = np.linalg.norm(xyz, axis=1)
    elev = np.arcsin(np.clip(xyz[:, 2] / np.maximum(rng_, 1e-9), -1, 1))
    azim = np.arctan2(xyz[:, 1], xyz[:, 0])
    o_r = np.linalg.norm(original, axis=1)
    top = (
        np.max(np.arcsin(np.clip(original[:, 2] / np.maximum(o_r, 1e-9), -1, 1)))
        if len(original)
        else 0.0
    )
    keep = ~(moved & (elev > top + elev_res / 2))
    cell = np.floor(elev / elev_res).astype(np.int64) * 1_000_003 + np.floor(
        azim / azim_res
    ).astype(np.int64)
    uniq, inv = np.unique(cell, return_inverse=True)
    nearest = np.full(uniq.shape[0], np.inf)
    np.minimum.at(nearest, inv, rng_)
    keep &= ~(moved & (rng_ > nearest[inv] + margin))
    return keep
