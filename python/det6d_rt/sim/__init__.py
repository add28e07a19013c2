"""LiDAR simulator with sloped terrain and true 9-DoF labels (``det6d-sim``).

numpy + Open3D's Embree ray caster (``pip install ".[sim]"`` from a checkout); Open3D is imported only when a
frame is rendered. Modules: :mod:`.sensor` (beam tables), :mod:`.meshes` (convex-part objects),
:mod:`.terrain` (height field, overpass), :mod:`.scene` (random scenes as json-able dicts),
:mod:`.render` (ray casting, noise, labels), :mod:`.output` (KITTI files), :mod:`.preview`,
:mod:`.cli`.

Command line (KITTI layout with 9-DoF labels, a scene json per frame, optional previews)::

    det6d-sim OUT --frames 100 --seed 0 --terrain mixed [--beams 64|32|16] [--preview] [--motion]

From Python::

    scene = random_scene(seed=0, frame=3, kind="slopes")   # json-able dict
    frame = simulate(scene)        # points (N, 4) float32, boxes (M, 9), anno, calib, ...
    write_frame("out", "000003", frame, scene)
"""

from __future__ import annotations

from .output import load_scene, save_scene, write_frame
from .render import Frame, World, build_world, kitti_calibration, simulate
from .scene import LABEL_CLASSES, TERRAIN_KINDS, make_scene, random_scene
from .sensor import Lidar, make_lidar
from .terrain import Terrain

__all__ = [
    "Lidar", "make_lidar", "Terrain", "TERRAIN_KINDS", "LABEL_CLASSES", "make_scene",
    "random_scene",
    "Frame", "World", "build_world", "simulate", "kitti_calibration", "write_frame", "load_scene",
    "save_scene",
]
