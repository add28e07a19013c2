"""Data-set level tools (numpy only): KITTI I/O and calibration, augmentation, SlopedKITTI builder.

The names a user needs first are exported here::

    from det6d_rt.data import Calibration, read_velodyne, read_label, result_lines
"""

from .calib import Calibration
from .kitti import (
    anno_to_lidar_boxes,
    image_bbox,
    in_image,
    lidar_boxes_to_anno,
    read_label,
    read_velodyne,
    result_lines,
    write_label,
    write_velodyne,
)
from .synthetic import synthetic_scene

__all__ = [
    "Calibration",
    "read_velodyne",
    "write_velodyne",
    "read_label",
    "write_label",
    "anno_to_lidar_boxes",
    "lidar_boxes_to_anno",
    "image_bbox",
    "in_image",
    "result_lines",
    "synthetic_scene",
]
