"""``python -m det6d_rt.runtime ARTIFACT [SCAN] [--threads N] [--repeats R]``: detect and print.

SCAN is a KITTI ``.bin`` (float32 x, y, z, intensity) or an ``(N, 4)`` ``.npy``; without it, the
bundled deterministic synthetic scene (:func:`det6d_rt.data.synthetic.synthetic_scene`, 60000
points). Prints the detections and the latency (median of R runs, per stage), and says so plainly
when the artifact's weights are random.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np


def quiet_broken_pipe(fn, argv) -> int:
    """Run ``fn(argv)``; when stdout is a pipe closed early (``... | head``) exit with status 1
    and no BrokenPipeError traceback, as other Unix tools do."""
    try:
        code = fn(argv)
        sys.stdout.flush()
        return code
    except BrokenPipeError:
        # Python flushes stdout again at exit; point it at devnull so that flush cannot fail too.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 1


def main(argv=None) -> int:
    return quiet_broken_pipe(_main, argv)


def _main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m det6d_rt.runtime",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "artifact", type=Path, help="artifact directory written by det6d-export (or its manifest)"
    )
    ap.add_argument(
        "scan",
        type=Path,
        nargs="?",
        default=None,
        help="KITTI velodyne .bin (float32 x y z intensity) or (N, 4) .npy; default: the built-in "
        "synthetic scene",
    )
    ap.add_argument(
        "--threads",
        type=int,
        default=None,
        help="thread budget of onnxruntime and the C++ ops (default: the CPUs this process may "
        "use)",
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=10,
        help="timed runs after one warm-up; the median latency is printed (default %(default)s)",
    )
    ap.add_argument(
        "--top", type=int, default=10, help="detections to print (default %(default)s)"
    )
    args = ap.parse_args(argv)
    if args.threads is not None and args.threads < 1:
        ap.error(f"--threads: expected >= 1, got {args.threads}")
    if args.repeats < 1:
        ap.error(f"--repeats: expected >= 1, got {args.repeats}")
    from . import ArtifactError, Detector

    try:
        det = Detector(args.artifact, num_threads=args.threads)
    except (ArtifactError, ValueError) as e:  # ArtifactError names the file and the field
        print(f"error: {e}", file=sys.stderr)
        return 1
    if args.scan is None:
        from ..data.synthetic import synthetic_scene

        pts, name = synthetic_scene(60000, seed=0), "synthetic scene"
    elif not args.scan.is_file():
        print(f"error: {args.scan}: scan not found", file=sys.stderr)
        return 1
    else:
        try:
            if args.scan.suffix == ".npy":
                pts = np.load(args.scan, allow_pickle=False)
            else:
                from ..data.kitti import read_velodyne

                pts = read_velodyne(args.scan)
        except (ValueError, TypeError, OSError) as e:
            where = "" if str(args.scan) in str(e) else f"{args.scan}: "
            print(f"error: {where}{e}", file=sys.stderr)
            return 1
        name = args.scan.name
    src = det.manifest.get("source", {})
    if src.get("random_weights"):
        print(
            "NOTE: this artifact has RANDOM weights (det6d-export --random-weights); the boxes "
            "below "
            "are meaningless until a trained model replaces it."
        )
    try:
        det.run(pts)  # warm-up; also where a malformed scan is refused
    except (ValueError, TypeError) as e:
        print(f"error: {name}: {e}", file=sys.stderr)
        return 1
    walls, res = [], None
    for _ in range(max(1, args.repeats)):
        t0 = time.perf_counter()
        res = det.run(pts)
        walls.append((time.perf_counter() - t0) * 1e3)
    print(
        f"{name}: {res.num_input} points ({res.num_dropped} non-finite or beyond 10 km dropped, "
        f"{res.num_clamped} intensities clamped to [0, 1], {res.num_in_range} in range) → "
        f"{len(res)} detections ({res.num_dropped_boxes} non-finite boxes dropped); latency median "
        f"{np.median(walls):.1f} ms "
        f"over {len(walls)} runs, {det.num_threads} threads"
    )
    print("  " + "  ".join(f"{k} {v:.1f} ms" for k, v in res.timings.items() if k != "total"))
    print(
        f"{'class':8s} {'score':>6s}  {'x':>7s} {'y':>7s} {'z':>6s}  {'dx':>5s} {'dy':>5s} "
        f"{'dz':>5s}  "
        f"{'yaw':>6s} {'pitch':>6s} {'roll':>6s}"
    )
    for name, s, b in list(zip(res.names, res.scores, res.boxes))[: args.top]:
        print(
            f"{name:8s} {s:6.3f}  {b[0]:7.2f} {b[1]:7.2f} {b[2]:6.2f}  {b[3]:5.2f} {b[4]:5.2f} "
            f"{b[5]:5.2f}  "
            f"{b[6]:6.3f} {b[7]:6.3f} {b[8]:6.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
