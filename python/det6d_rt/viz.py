"""Pictures of a frame: bird's-eye view, side / front views and the camera image, with 9-DoF boxes.

numpy + matplotlib (the ``viz`` extra, imported on first use, never at ``import det6d_rt.viz``);
torch-free. Detections are coloured by score (viridis, 0 → 1, with a colour bar), ground truth is
outlined in a dashed line of its class colour. Every box is drawn with a fixed set of artists, so a
test or a caller can count what was drawn:

* :func:`bev_view` — one ``Polygon`` patch per box (its footprint: the bottom face seen from above)
  plus one heading line per box (centre → middle of the front face);
* :func:`side_view` — one ``Line2D`` per box holding its 12 edges projected on the x–z plane
  (``plane="xz"``: pitch is the tilt of the long edges) or the y–z plane (``plane="yz"``, the view
  along x: roll is the tilt of the top and bottom edges), segments separated by NaN;
* :func:`camera_view` — the image and one ``Line2D`` per box with at least one edge in front of the
  camera (edges with a corner behind the image plane are left out: they would project mirrored).

:func:`save_frame` writes one PNG with the panels that apply (camera only with an image and a
calibration) and returns its path. Boxes are LiDAR boxes (N, 7 | 9) ``[x y z dx dy dz rz ry rx]``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Union

import numpy as np

from .boxes import as_boxes9, boxes_to_corners

__all__ = [
    "CLASS_COLOURS",
    "EDGES",
    "bev_view",
    "camera_view",
    "new_figure",
    "require_matplotlib",
    "save_frame",
    "score_colours",
    "side_view",
]

# The 12 edges of a box in the corner order of det6d_rt.boxes (0-3 bottom, 4-7 top, 0 1 4 5 front).
EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4),
         (0, 4), (1, 5), (2, 6), (3, 7))
CLASS_COLOURS = {"Car": "tab:red", "Van": "tab:orange", "Truck": "tab:brown",
                 "Pedestrian": "tab:green", "Cyclist": "tab:purple"}
SCORE_CMAP = "viridis"

PathLike = Union[str, os.PathLike]


def require_matplotlib(why: str = "det6d_rt.viz") -> None:
    """Raise ImportError with the one line naming the extra when matplotlib is missing."""
    from .sim.cli import missing_package

    msg = missing_package("matplotlib", why)
    if msg:
        raise ImportError(msg)


def new_figure(**kw):
    """A matplotlib ``Figure`` not registered with pyplot: no window, no display needed, and the
    caller's pyplot backend and state are left alone (``fig.savefig`` writes it)."""
    require_matplotlib()
    from matplotlib.figure import Figure

    return Figure(**kw)


def _boxes(boxes, what: str) -> np.ndarray:
    if boxes is None:
        return np.zeros((0, 9))
    b = np.asarray(boxes, dtype=np.float64)
    if b.size == 0:
        return np.zeros((0, 9))
    if b.ndim != 2 or b.shape[1] not in (7, 9):
        raise ValueError(f"{what}: expected LiDAR boxes (N, 7) or (N, 9), got shape {b.shape}")
    return as_boxes9(b)


def _scores(scores, n: int) -> np.ndarray:
    if scores is None:
        return np.ones(n)
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    if s.shape[0] != n:
        raise ValueError(f"scores: expected {n} values (one per box), got {s.shape[0]}")
    return s


def score_colours(scores) -> np.ndarray:
    """(N, 4) RGBA of scores in [0, 1] on the score colour map (what the colour bar shows)."""
    import matplotlib

    return matplotlib.colormaps[SCORE_CMAP](np.clip(np.asarray(scores, dtype=np.float64), 0, 1))


def _gt_colours(names, n: int) -> list:
    if names is None:
        return ["k"] * n
    names = [str(x) for x in names]
    if len(names) != n:
        raise ValueError(f"gt_names: expected {n} names (one per box), got {len(names)}")
    return [CLASS_COLOURS.get(x, "k") for x in names]


def _colorbar(ax) -> None:
    import matplotlib

    sm = matplotlib.cm.ScalarMappable(norm=matplotlib.colors.Normalize(0, 1), cmap=SCORE_CMAP)
    ax.figure.colorbar(sm, ax=ax, fraction=0.04, pad=0.02, label="detection score")


def _points(points, what: str = "points") -> np.ndarray:
    if points is None:
        return np.zeros((0, 3))
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"{what}: expected an (N, >=3) array, got shape {p.shape}")
    return p


def _thin(p: np.ndarray, max_points: int) -> np.ndarray:
    return p[:: max(1, -(-len(p) // max_points))] if len(p) > max_points else p


def bev_view(ax, points=None, boxes=None, scores=None, gt_boxes=None, gt_names=None, *,
             extent: float = 60.0, colorbar: bool = True, max_points: int = 200_000,
             title: Optional[str] = "bird's-eye view"):
    """Bird's-eye view on `ax`: points (grey, darker = higher), detections (colour = score),
    ground truth (dashed, class colour). `extent`: half-width of the square shown (m). Returns
    `ax`."""
    from matplotlib.patches import Polygon

    p = _points(points)
    det, gt = _boxes(boxes, "boxes"), _boxes(gt_boxes, "gt_boxes")
    s = _scores(scores, len(det))
    if len(p):
        m = (np.abs(p[:, 0]) < extent) & (np.abs(p[:, 1]) < extent)
        q = _thin(p[m], max_points)
        ax.scatter(q[:, 0], q[:, 1], s=0.3, c=q[:, 2], cmap="Greys", vmin=-4, vmax=2,
                   linewidths=0, rasterized=True)
    for corners, colours, kw in (
        (boxes_to_corners(gt), _gt_colours(gt_names, len(gt)), {"ls": "--", "lw": 1.4}),
        (boxes_to_corners(det), score_colours(s), {"ls": "-", "lw": 1.2}),
    ):
        for c, col in zip(corners, colours):
            ax.add_patch(Polygon(c[:4, :2], closed=True, fill=False, edgecolor=col, **kw))
            front = c[[0, 1], :2].mean(axis=0)
            centre = c[:4, :2].mean(axis=0)
            ax.plot([centre[0], front[0]], [centre[1], front[1]], color=col, lw=kw["lw"] * 0.7)
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    if title:
        ax.set_title(title)
    if colorbar and len(det):
        _colorbar(ax)
    return ax


def _edge_polyline(corners: np.ndarray, i: int, j: int) -> np.ndarray:
    """(36, 2) the 12 edges of one box in plane axes (i, j), NaN rows between segments."""
    seg = np.full((len(EDGES), 3, 2), np.nan)
    for k, (a, b) in enumerate(EDGES):
        seg[k, 0] = corners[a, [i, j]]
        seg[k, 1] = corners[b, [i, j]]
    return seg.reshape(-1, 2)


def side_view(ax, points=None, boxes=None, scores=None, gt_boxes=None, gt_names=None, *,
              plane: str = "xz", band: float = 12.0, horizontal=(-60.0, 60.0), vertical=None,
              point_colour=None, box_colour=None, label: Optional[str] = None,
              exaggerate: float = 1.0, colorbar: bool = True, max_points: int = 100_000,
              title: Optional[str] = None):
    """Side view on `ax`: the 12 edges of every box projected on `plane` ("xz": seen from the side,
    pitch visible; "yz": seen along x, roll visible) and the points within `band` metres of that
    plane.

    Points shown: for "xz" those with |y| < `band` and x in `horizontal`; for "yz" those with
    0 < x < `horizontal[1]` and |y| < `band`. `point_colour` None colours them by the third axis,
    else one colour; `box_colour` overrides the score / class colours (e.g. before / after
    pictures); `label` names the points in a legend. `exaggerate` scales z in the picture (aspect)
    so that small grades are readable. Returns `ax`.
    """
    if plane not in ("xz", "yz"):
        raise ValueError(f"plane: expected 'xz' or 'yz', got {plane!r}")
    h_axis, depth_axis = (0, 1) if plane == "xz" else (1, 0)
    p = _points(points)
    det, gt = _boxes(boxes, "boxes"), _boxes(gt_boxes, "gt_boxes")
    s = _scores(scores, len(det))
    lo, hi = float(horizontal[0]), float(horizontal[1])
    if len(p):
        if plane == "xz":
            m = (np.abs(p[:, 1]) < band) & (p[:, 0] > lo) & (p[:, 0] < hi)
        else:
            m = (p[:, 0] > 0) & (p[:, 0] < hi) & (np.abs(p[:, 1]) < band)
        q = _thin(p[m], max_points)
        if point_colour is None:
            ax.scatter(q[:, h_axis], q[:, 2], s=0.3, c=q[:, depth_axis], cmap="coolwarm",
                       vmin=-band, vmax=band, linewidths=0, rasterized=True, label=label)
        else:
            ax.scatter(q[:, h_axis], q[:, 2], s=0.3, c=point_colour, linewidths=0,
                       rasterized=True, label=label)
    for corners, colours, ls in (
        (boxes_to_corners(gt), _gt_colours(gt_names, len(gt)), "--"),
        (boxes_to_corners(det), score_colours(s), "-"),
    ):
        for c, col in zip(corners, colours):
            line = _edge_polyline(c, h_axis, 2)
            ax.plot(line[:, 0], line[:, 1], color=box_colour if box_colour is not None else col,
                    ls=ls, lw=0.9)
    if plane == "yz":
        lo, hi = -band, band
    ax.set_xlim(lo, hi)
    if vertical is None and len(p):
        zs = p[m, 2] if m.any() else np.array([-3.0, 4.0])
        vertical = (min(-3.0, float(np.percentile(zs, 1)) - 0.5),
                    max(4.0, float(np.percentile(zs, 99)) + 1.0))
    if vertical is not None:
        ax.set_ylim(*vertical)
    ax.set_aspect(exaggerate, adjustable="box")
    ax.set_xlabel(f"{plane[0]} (m)")
    ax.set_ylabel("z (m)" if exaggerate == 1 else f"z (m, {exaggerate:g}x)")
    if title:
        ax.set_title(title)
    if label:
        ax.legend(loc="upper left", markerscale=20)
    if colorbar and len(det) and box_colour is None:
        _colorbar(ax)
    return ax


def camera_view(ax, image, calib, boxes=None, scores=None, gt_boxes=None, gt_names=None, *,
                colorbar: bool = True, title: Optional[str] = "camera (image 2)"):
    """The image (an array, or a PNG path read with matplotlib's ``imread``) with the boxes
    projected by `calib` (:class:`det6d_rt.data.calib.Calibration`). Returns `ax`."""
    if isinstance(image, (str, os.PathLike)):
        import matplotlib.image

        image = matplotlib.image.imread(os.fspath(image))
    img = np.asarray(image)
    h, w = img.shape[:2]
    ax.imshow(img)
    det, gt = _boxes(boxes, "boxes"), _boxes(gt_boxes, "gt_boxes")
    s = _scores(scores, len(det))
    for b, colours, ls in ((gt, _gt_colours(gt_names, len(gt)), "--"), (det, score_colours(s), "-")):
        if not len(b):
            continue
        corners = boxes_to_corners(b)
        uv, depth = calib.lidar_to_img(corners.reshape(-1, 3))
        uv, depth = uv.reshape(-1, 8, 2), depth.reshape(-1, 8)
        for k, col in enumerate(colours):
            seg = [np.stack([uv[k, a], uv[k, c]]) for a, c in EDGES
                   if depth[k, a] > 0.1 and depth[k, c] > 0.1]
            if not seg:
                continue
            line = np.concatenate([np.vstack([sg, [np.nan, np.nan]]) for sg in seg])
            ax.plot(line[:, 0], line[:, 1], color=col, ls=ls, lw=1.0)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_axis_off()
    if title:
        ax.set_title(title)
    if colorbar and len(det):
        _colorbar(ax)
    return ax


def save_frame(path: PathLike, points=None, boxes=None, scores=None, gt_boxes=None,
               gt_names=None, *, calib=None, image=None, extent: float = 60.0,
               title: Optional[str] = None, dpi: int = 100) -> Path:
    """One PNG of a frame: bird's-eye view, side view (x–z), front view (y–z), and the camera
    image with the boxes when both `image` (array or PNG path) and `calib` are given. `boxes`
    may also be a :class:`det6d_rt.Detections` (its boxes and scores are used). Returns the path.
    """
    if hasattr(boxes, "boxes") and hasattr(boxes, "scores"):
        boxes, scores = boxes.boxes, boxes.scores if scores is None else scores
    camera = image is not None and calib is not None
    fig = new_figure(figsize=(16, 13 if camera else 10), dpi=dpi)
    grid = fig.add_gridspec(3 if camera else 2, 2, height_ratios=([1.0] if camera else [])
                            + [2.2, 1.0])
    row = 0
    if camera:
        camera_view(fig.add_subplot(grid[0, :]), image, calib, boxes, scores, gt_boxes, gt_names)
        row = 1
    bev_view(fig.add_subplot(grid[row, 0]), points, boxes, scores, gt_boxes, gt_names,
             extent=extent)
    side_view(fig.add_subplot(grid[row, 1]), points, boxes, scores, gt_boxes, gt_names,
              plane="yz", band=extent / 4, horizontal=(0, extent), exaggerate=1.0,
              title=f"front view, 0 < x < {extent:g} m (roll)", colorbar=False)
    side_view(fig.add_subplot(grid[row + 1, :]), points, boxes, scores, gt_boxes, gt_names,
              plane="xz", band=12.0, horizontal=(-extent, extent), exaggerate=2.5,
              title="side view, |y| < 12 m (pitch)", colorbar=False)
    if title:
        fig.suptitle(title)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    return path
