"""The built-in demo scene: one simulated frame on real sloped terrain, shipped with the package.

``det6d-rt demo`` needs a scan that holds cars on slopes and its true 9-DoF labels, on a machine that
has neither KITTI (whose licence keeps it out of the repository) nor the simulator's ray caster (an
optional extra). So one frame of the simulator is rendered once, by :func:`make_demo_scene`, and
shipped as ``demo_scene.npz`` next to this module; :func:`load_demo_scene` reads it with numpy only.

The frame: :func:`det6d_rt.sim.scene.random_scene` seed ``DEMO["seed"]``, frame ``DEMO["frame"]``,
terrain ``"slopes"`` — five cars, uphill and downhill, two of them on a cross slope (roll ≈ 11°).
The seed is none of the training or test seeds of the shipped model (``benchmarks/zoo_data.py``).
Only the points inside the camera field of view are kept (what the shipped model was trained on:
``FOV_POINTS_ONLY``), which also keeps the file small. Remake it with
``python -m det6d_rt.sim.demo`` (needs the ``sim`` extra); the test suite checks that the shipped
file is what that command writes.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Union

import numpy as np

from ..data.calib import Calibration

__all__ = ["DEMO", "FILE", "DemoScene", "load_demo_scene", "make_demo_scene"]

DEMO = {"seed": 7301, "frame": 6, "terrain": "slopes"}
IMAGE_SHAPE = (375, 1242)  # KITTI's image size (rows, columns): the simulator's camera
FILE = Path(__file__).resolve().with_name("demo_scene.npz")


@dataclass
class DemoScene:
    """points (N, 4) float32 x y z intensity (LiDAR frame; camera-FOV points only);
    gt_boxes (G, 9) float32 ``[x y z dx dy dz yaw pitch roll]`` and gt_names (G,) of the labelled
    objects; calib and image_shape (the FOV crop the model expects); description (one line)."""

    points: np.ndarray
    gt_boxes: np.ndarray
    gt_names: np.ndarray
    calib: Calibration
    image_shape: tuple
    description: str


def make_demo_scene(path: Union[str, Path, None] = None) -> Path:
    """Render the demo frame with the simulator and write it to `path` (default: the shipped file)."""
    from ..preprocess import fov_mask
    from .render import simulate
    from .scene import random_scene

    path = FILE if path is None else Path(path)
    scene = random_scene(DEMO["seed"], DEMO["frame"], DEMO["terrain"])
    frame = simulate(scene, nthreads=1)  # one thread: the same bits whatever the machine
    keep = fov_mask(frame.points, frame.calib, IMAGE_SHAPE)
    np.savez_compressed(
        path,
        points=np.ascontiguousarray(frame.points[keep], dtype=np.float32),
        gt_boxes=np.asarray(frame.boxes, dtype=np.float32).reshape(-1, 9),
        gt_names=np.asarray(frame.names, dtype=str),
        P2=frame.calib.P2, R0=frame.calib.R0, V2C=frame.calib.V2C,
        image_shape=np.asarray(IMAGE_SHAPE, dtype=np.int64),
        seed=DEMO["seed"], frame=DEMO["frame"], terrain=DEMO["terrain"],
    )
    return path


def load_demo_scene(path: Optional[Union[str, Path]] = None) -> DemoScene:
    """The shipped demo frame (or a file written by :func:`make_demo_scene`)."""
    path = FILE if path is None else Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: demo scene not found (python -m det6d_rt.sim.demo "
                                "writes it; it ships inside the package)")
    with np.load(path, allow_pickle=False) as z:
        calib = Calibration(z["P2"], z["R0"], z["V2C"])
        desc = (f"simulated frame {int(z['frame'])} of seed {int(z['seed'])}, terrain "
                f"'{z['terrain']}' (det6d_rt.sim), camera field of view")
        return DemoScene(z["points"], z["gt_boxes"], z["gt_names"], calib,
                         tuple(int(v) for v in z["image_shape"]), desc)


def main(argv=None) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m det6d_rt.sim.demo",
                                 description="write the demo scene (" + __doc__.splitlines()[0] + ")")
    ap.add_argument("out", nargs="?", default=None, help=f"output .npz (default: {FILE})")
    a = ap.parse_args(argv)
    from .cli import missing_package

    why = missing_package("open3d", "rendering the demo scene")
    if why:
        print(why, file=sys.stderr)
        return 2
    print(make_demo_scene(a.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
