"""Preview images of a simulated frame: bird's-eye view and side view with the label boxes drawn
(by :mod:`det6d_rt.viz`, the package's one drawing module)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Union

__all__ = ["save_preview"]


def save_preview(prefix: Union[str, os.PathLike], frame, bev_range: float = 60.0) -> list:
    """Write ``<prefix>_bev.png`` and ``<prefix>_side.png``; return their paths.

    The label boxes are drawn as ground truth (dashed, class colour); matplotlib is imported here
    (only the preview needs it).
    """
    from .. import viz

    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    pts, boxes, names = frame.points, frame.boxes, list(frame.names)
    paths = []

    fig = viz.new_figure(figsize=(8, 8), dpi=100)
    viz.bev_view(fig.add_subplot(), pts, gt_boxes=boxes, gt_names=names, extent=bev_range,
                 title="bird's-eye view (labels dashed, colour = class)")
    paths.append(prefix.with_name(prefix.name + "_bev.png"))
    fig.savefig(paths[-1], bbox_inches="tight")

    fig = viz.new_figure(figsize=(14, 4), dpi=100)
    viz.side_view(fig.add_subplot(), pts, gt_boxes=boxes, gt_names=names, plane="xz", band=12.0,
                  horizontal=(-bev_range, bev_range), exaggerate=2.5,
                  title="side view, |y| < 12 m (colour = y)")
    paths.append(prefix.with_name(prefix.name + "_side.png"))
    fig.savefig(paths[-1], bbox_inches="tight")
    return paths
