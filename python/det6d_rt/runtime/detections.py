"""The result of one :meth:`det6d_rt.Detector.run` call."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Sequence

import numpy as np

__all__ = ["Detections"]


@dataclass
class Detections:
    """Detected boxes of one frame, in descending score order.

    Attributes
    ----------
    boxes : (K, 9) float32 ``[x, y, z, dx, dy, dz, rz, ry, rx]`` (LiDAR frame, metres / radians)
    scores : (K,) float32 sigmoid scores
    labels : (K,) int64 class labels, **1-based** as in OpenPCDet (``class_names[labels - 1]``)
    class_names : the model's class names
    timings : wall-clock milliseconds per stage (``preprocess`` = validation, crop and sampling;
        ``sa0.pre`` = first-layer terms; then per layer ``sample``, ``group``, ``mlp``, ``pool``,
        ``post``;
        ``head_sa.*``, ``head.post``, ``decode``, ``nms``), plus ``"total"``
    num_input : rows of the input array
    num_dropped : input rows dropped because they held NaN / Inf or a coordinate beyond ±10 km
    num_in_range : finite rows inside the point-cloud range (before sampling to the network size)
    num_clamped : input rows whose intensity was clamped to [0, 1]
    num_dropped_boxes : decoded boxes not below the score threshold that were dropped before NMS
        because a value of the box or its score was NaN / Inf (0 for any sane model and input)
    precision : the arithmetic of the per-neighbour MLPs that ran: ``"fp32"``, ``"int8"`` or ``"bf16"``
        (``Detector(precision=...)``)
    """

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray
    class_names: Sequence[str]
    timings: Dict[str, float] = field(default_factory=dict)
    num_input: int = 0
    num_dropped: int = 0
    num_in_range: int = 0
    num_clamped: int = 0
    num_dropped_boxes: int = 0
    precision: str = "fp32"

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def names(self) -> List[str]:
        """Class name of every box."""
        return [self.class_names[int(l) - 1] for l in self.labels]

    def to_dict(self) -> Dict[str, Any]:
        """JSON-serialisable form (lists of floats)."""
        return {
            "boxes": self.boxes.astype(float).tolist(),
            "scores": self.scores.astype(float).tolist(),
            "labels": self.labels.astype(int).tolist(),
            "names": self.names,
            "timings_ms": {k: float(v) for k, v in self.timings.items()},
            "num_input": self.num_input,
            "num_dropped": self.num_dropped,
            "num_in_range": self.num_in_range,
            "num_clamped": self.num_clamped,
            "num_dropped_boxes": self.num_dropped_boxes,
            "precision": self.precision,
        }

    def to_kitti(self, calib, image_shape=None) -> List[str]:
        """KITTI result lines (one per box) in the rectified camera frame of `calib`.

        Columns: ``type truncated occluded alpha x1 y1 x2 y2 h w l x y z rotation_y score pitch
        roll`` — the KITTI result format plus the 9-DoF label convention's two extra columns (pitch
        ry, roll rx) at the end; truncated / occluded are -1 (unknown), rotation_y and alpha
        wrapped to [-π, π) as KITTI expects. The 2D box is the bounding rectangle of the projected
        corners; with `image_shape` (height, width) it is clipped to the image and boxes outside
        the image are left out (KITTI evaluates the camera's view only; their clipped box would
        have zero width). `calib` is a :class:`det6d_rt.data.calib.Calibration`. The writer is
        :func:`det6d_rt.data.kitti.result_lines`, the one det6d-eval reads back.
        """
        from ..data.kitti import result_lines

        return result_lines(self.boxes, self.scores, self.names, calib, image_shape)

    def __repr__(self) -> str:
        t = self.timings.get("total")
        ms = f", {t:.1f} ms" if t is not None else ""
        return f"Detections({len(self)} boxes{ms})"
