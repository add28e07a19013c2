"""``det6d-rt`` command line: ``demo`` (the main job on built-in data), ``calibrate`` and ``info``.

``det6d-rt demo [SCAN]`` runs the shipped model (the zoo's ``det6d_car_sim``) on the built-in simulated
sloped scene, or on SCAN (a KITTI ``.bin`` or an (N, 4) ``.npy``; ``--calib`` / ``--label`` add the
camera crop and the ground truth), and prints the detections with yaw / pitch / roll in degrees beside
the ground truth, the latency of each stage in milliseconds, and the path of a picture
(:mod:`det6d_rt.demo`). Without a shipped model it falls back to a RANDOM-weight artifact exported
once into a cache folder (the ``export`` extra) and says so.
``det6d-rt demo --ops`` times the SA1 point ops alone (no torch, no model).
``det6d-rt calibrate ARTIFACT DATA`` writes the artifact's int8 calibration (activation scales from
the scans of DATA) for ``Detector(..., precision="int8")``.
``det6d-rt info`` prints the versions, the CPU, the SIMD paths the C++ kernels take and the threads.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path
from typing import List, Optional

import numpy as np

from . import __version__


def _timed(fn, repeats: int = 5):
    fn()  # warm-up
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    return out, float(np.median(samples))


def demo_ops(threads: int) -> int:
    """Run the SA1 point ops of Det6D on the built-in scan and print what they did and how long it took."""
    from . import ops
    from .data.synthetic import synthetic_scene

    ops.set_num_threads(threads)
    scan = synthetic_scene(60000, seed=0)
    rng = np.random.default_rng(0)
    pts = scan[rng.choice(scan.shape[0], 16384, replace=False)] if scan.shape[0] >= 16384 else scan
    xyz = np.ascontiguousarray(pts[:, :3])
    print(f"built-in scan: {scan.shape[0]} points, using {xyz.shape[0]}; C++ ops on {threads} thread(s)")
    rows = []
    idx, ms = _timed(lambda: ops.furthest_point_sample(xyz, 4096))
    rows.append(("D-FPS 16384 -> 4096", ms, f"{np.unique(idx).size} distinct picks"))
    centers = xyz[idx]
    feats = np.ascontiguousarray(pts[:, 3:4])
    for r_in, r_out, k in ((0.0, 0.2, 32), (0.2, 0.4, 32), (0.4, 0.8, 64)):
        (nbr, cnt), ms = _timed(lambda: ops.ball_query(xyz, centers, r_out, k, min_radius=r_in))
        rows.append((f"shell query [{r_in}, {r_out}) k={k}", ms, f"mean {cnt.mean():.1f} hits, {int((cnt == 0).sum())} empty"))
    (ragged, offsets), ms = _timed(lambda: ops.group_points_ragged(xyz, feats, centers, nbr, cnt))
    rows.append(("ragged grouping (last shell)", ms, f"{ragged.shape[0]} rows x {ragged.shape[1]}"))
    pooled, ms = _timed(lambda: ops.segment_max(ragged, offsets))
    rows.append(("segment max", ms, f"-> {pooled.shape}"))
    width = max(len(r[0]) for r in rows)
    for name, ms, what in rows:
        print(f"  {name:<{width}}  {ms:8.3f} ms   {what}")
    return 0


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("model name", "Hardware", "Model")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _cpu_flags() -> set:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def info() -> None:
    """Versions, CPU, the kernels' SIMD paths and the thread settings, one fact per line."""
    from . import _ext

    try:
        import onnxruntime as ort

        ort_v = f"{ort.__version__} ({', '.join(ort.get_available_providers())})"
    except ImportError:
        ort_v = 'not installed (pip install ".")'
    flags = _cpu_flags()
    isa = [n for n, f in (("AVX-512F", "avx512f"), ("AVX2", "avx2"), ("FMA", "fma"),
                          ("NEON", "asimd")) if f in flags]
    lanes = {16: "AVX-512", 8: "AVX2", 4: "SSE2 / NEON", 1: "scalar"}
    w = _ext._fps_vector_width()  # measured from the extension: the FPS kernels' own choice

    # one choice for every kernel family (det6d/cpu.h): the CPU's widest, capped by DET6D_ISA
    kernels = {"avx512": "AVX-512", "avx2": "AVX2 + FMA", "portable": "portable"}[_ext.cpu_isa()]
    try:
        affinity = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        affinity = os.cpu_count() or 1
    cap = os.environ.get("DET6D_ISA")
    rows = [
        ("det6d_rt", f"{__version__} ({Path(__file__).resolve().parent})"),
        ("python", f"{platform.python_version()} ({sys.executable})"),
        ("numpy", np.__version__),
        ("onnxruntime", ort_v),
        ("cpu", f"{_cpu_model()} ({platform.machine()}; {' '.join(isa) or 'no AVX2 / AVX-512'})"),
        ("simd", f"{kernels} kernels (FPS {w} lanes, {lanes.get(w, '?')}; ball query, fused "
                 f"MLP, loops)" + (f"; capped by DET6D_ISA={cap}" if cap else "")),
        ("precision", f"fused MLP int8 kernel: {_ext.mlp_int8_path()}, bf16 kernel: "
                      f"{_ext.mlp_bf16_path()} (Detector(precision='int8' | 'bf16' | 'auto'))"),
        ("threads", f"{_ext.hardware_threads()} hardware, {affinity} usable by this process, "
                    f"C++ ops now {_ext.get_num_threads()} (Detector(num_threads=...) sets it)"),
    ]
    for k, v in rows:
        print(f"{k:<12} {v}")


def calibrate_cli(args, parser) -> int:
    """``det6d-rt calibrate``: scans → ``ARTIFACT/int8_calibration.json``."""
    from . import zoo
    from .runtime import ArtifactError
    from .runtime.quantize import calibrate, read_scans, write_calibration

    if args.frames < 1:
        parser.error(f"--frames: expected >= 1, got {args.frames}")
    if not 50 <= args.percentile <= 100:
        parser.error(f"--percentile: expected a number in [50, 100], got {args.percentile}")
    try:
        folder = Path(zoo.resolve(args.artifact))
        if folder.is_file():
            folder = folder.parent
        scans = read_scans(args.data, args.frames)
        rec = calibrate(folder, scans, percentile=args.percentile, threads=args.threads,
                        dense_stages=args.dense_stages)
    except (ArtifactError, ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    path = write_calibration(folder, rec)
    n = sum(len(v) for per in rec["scales"].values() for v in per)
    dense = ""
    if "dense" in rec:
        nd = sum(len(v) for per in rec["dense"].values() for v in per.values())
        dense = f" and {nd} of {len(rec['dense'])} dense stages"
    print(f"wrote {path}: {n} activation scales of {len(rec['scales'])} graphs{dense} from "
          f"{rec['scans']} scans of {args.data} (percentile {rec['percentile']:g})")
    return 0


def _main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog="det6d-rt", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p_demo = sub.add_parser(
        "demo", help="run the shipped model on the built-in sloped scene (or SCAN), print the "
                     "detections and timings, draw a picture")
    p_demo.add_argument("scan", type=Path, nargs="?", default=None,
                        help="KITTI velodyne .bin or (N, 4) .npy (default: the built-in simulated "
                             "sloped scene, with its ground truth)")
    p_demo.add_argument("--calib", type=Path, default=None,
                        help="KITTI calibration of SCAN (the camera crop the model was trained on)")
    p_demo.add_argument("--label", type=Path, default=None,
                        help="KITTI label of SCAN (needs --calib): the ground truth beside the boxes")
    p_demo.add_argument("--artifact", default=None,
                        help="an exported artifact folder or zoo name (default: det6d_car_sim)")
    p_demo.add_argument("--picture", type=Path, default=None,
                        help="PNG to write (default: ~/.cache/det6d_rt/demo/<scan>.png)")
    p_demo.add_argument("--no-picture", action="store_true", help="do not draw the picture")
    p_demo.add_argument("--threads", type=int, default=None, help="thread budget (default: all cores)")
    p_demo.add_argument("--repeats", type=int, default=10, help="timed runs (medians are printed)")
    p_demo.add_argument("--top", type=int, default=15, help="detections to print")
    p_demo.add_argument("--ops", action="store_true", help="time the SA1 point ops only (no model)")
    p_demo.add_argument("--precision", default="fp32", choices=["fp32", "int8", "bf16", "auto"],
                        help="MLP arithmetic (int8: the model's calibration; bf16: AMX; "
                        "default fp32)")
    p_cal = sub.add_parser(
        "calibrate", help="write an artifact's int8 calibration (Detector(precision='int8')) "
                          "from the scans of a KITTI-layout folder")
    p_cal.add_argument("artifact", help="artifact folder or zoo name (the file is written there)")
    p_cal.add_argument("data", type=Path,
                       help="KITTI-layout folder: velodyne/*.bin (calib/*.txt for FOV models); "
                            "training data, not a test set")
    p_cal.add_argument("--frames", type=int, default=8, help="scans to use (default 8)")
    p_cal.add_argument("--percentile", type=float, default=99.99,
                       help="of each layer input's positive values (default 99.99; 100 = max)")
    p_cal.add_argument("--threads", type=int, default=None, help="thread budget")
    p_cal.add_argument("--dense-stages", action="store_true",
                       help="also calibrate the wide dense layers whose outputs reach no "
                            "sampler (the last SA aggregation, the hoisted terms of the last SA "
                            "layer and the head, the head's shared layers: the int8 mode then "
                            "runs them quantised too; the shipped model's record has them; "
                            "benchmarks/README.md, 'Reduced precision')")
    sub.add_parser(
        "info", help="print versions (numpy, onnxruntime), CPU model, SIMD paths and threads")
    args = parser.parse_args(argv)
    if args.command == "calibrate":
        return calibrate_cli(args, parser)
    if args.command == "demo":
        if args.ops:
            return demo_ops(args.threads or 2)
        for flag, v in (("--threads", args.threads), ("--repeats", args.repeats),
                        ("--top", args.top)):
            if v is not None and v < 1:
                parser.error(f"{flag}: expected >= 1, got {v}")
        from .demo import run_demo

        return run_demo(args.scan, artifact=args.artifact, calib=args.calib, label=args.label,
                        picture=args.picture, threads=args.threads, repeats=args.repeats,
                        top=args.top, no_picture=args.no_picture, precision=args.precision)
    if args.command == "info":
        info()
        return 0
    return 2


def main(argv: Optional[List[str]] = None) -> int:
    """The ``det6d-rt`` console script (a pipe closed early, ``det6d-rt demo | head``, ends it
    quietly with status 1 instead of a BrokenPipeError traceback)."""
    from .runtime.__main__ import quiet_broken_pipe

    return quiet_broken_pipe(_main, argv)


if __name__ == "__main__":
    sys.exit(main())
