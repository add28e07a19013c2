"""``det6d-sim``: write a simulated KITTI-layout data set with true 9-DoF labels."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

__all__ = ["main", "generate", "missing_package"]

_EXTRAS = {"open3d": "sim", "matplotlib": "viz"}


def missing_package(name: str, why: str) -> Optional[str]:
    """None when `name` imports, else the one line telling which extra installs it (checked before
    any work, so a missing package never ends a long run with a traceback)."""
    try:
        __import__(name)
        return None
    except ImportError as e:  # also OSError-like failures surface as ImportError (missing .so)
        detail = "" if type(e) is ModuleNotFoundError else f" ({e})"
        return (f"{why} needs {name}, which is not installed{detail}: "
                f'pip install ".[{_EXTRAS.get(name, name)}]" (from a det6d_rt checkout)')


def _progress(i: int, n: int, t0: float, stream=sys.stderr) -> None:
    done = i / max(n, 1)
    bar = "#" * int(30 * done)
    rate = i / max(time.perf_counter() - t0, 1e-9)
    stream.write(f"\r[{bar:<30}] {i}/{n}  {rate:.1f} frames/s")
    if i == n:
        stream.write("\n")
    stream.flush()


def generate(out, frames: int, seed: int = 0, terrain: str = "mixed", beams: int = 64,
             preview: bool = False, label_all: bool = False, start: int = 0, threads: int = 0,
             progress: bool = True, motion: bool = False) -> list:
    """Simulate `frames` frames into `out`; return the frame ids."""
    from .output import write_frame
    from .render import simulate
    from .scene import random_scene

    out = Path(out)
    ids = []
    t0 = time.perf_counter()
    for i in range(frames):
        idx = start + i
        fid = f"{idx:06d}"
        scene = random_scene(seed, idx, terrain, beams=beams, label_all=label_all, motion=motion)
        fr = simulate(scene, nthreads=threads)
        write_frame(out, fid, fr, scene)
        if preview:
            from .preview import save_preview
            save_preview(out / "preview" / fid, fr)
        ids.append(fid)
        if progress:
            _progress(i + 1, frames, t0)
    (out / "ImageSets").mkdir(parents=True, exist_ok=True)
    (out / "ImageSets" / "all.txt").write_text("".join(f"{f}\n" for f in ids))
    return ids


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(
        prog="det6d-sim",
        description="Write a simulated KITTI-layout LiDAR data set with true 9-DoF labels.")
    ap.add_argument("out",
                    help="output folder (KITTI layout: velodyne/, label_2/, calib/, scenes/)")
    ap.add_argument("--frames", type=int, default=10,
                    help="number of frames (scans) to write (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of the random worlds: same seed and frame index, same frame "
                         "(default %(default)s)")
    ap.add_argument("--terrain", choices=["flat", "slopes", "mixed", "overpass"], default="mixed",
                    help="ground of the worlds (default %(default)s)")
    ap.add_argument("--beams", type=int, choices=[64, 32, 16], default=64,
                    help="LiDAR rows (HDL-64E-like; default %(default)s)")
    ap.add_argument("--start", type=int, default=0, help="index of the first frame")
    ap.add_argument("--label-all", action="store_true",
                    help="label objects outside the camera's view too (truncated = 1)")
    ap.add_argument("--motion", action="store_true",
                    help="distort the scan by the ego's and the objects' motion during the sweep")
    ap.add_argument("--threads", type=int, default=0, help="ray-casting threads (0: all cores)")
    ap.add_argument("--preview", action="store_true",
                    help="also write preview/<id>_bev.png, _side.png")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    if a.frames < 0:
        ap.error(f"--frames: expected >= 0, got {a.frames}")
    if a.start < 0:
        ap.error(f"--start: expected >= 0, got {a.start}")
    for name, why in (("open3d", "det6d-sim (ray casting)"),) + (
            (("matplotlib", "det6d-sim --preview"),) if a.preview else ()):
        msg = missing_package(name, why)
        if msg:
            print(f"det6d-sim: {msg}", file=sys.stderr)
            return 2
    generate(a.out, a.frames, a.seed, a.terrain, a.beams, a.preview, a.label_all, a.start,
             a.threads, progress=not a.quiet, motion=a.motion)
    return 0


if __name__ == "__main__":
    sys.exit(main())
