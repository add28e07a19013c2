"""Evaluation speed on a synthetic KITTI-val-sized set, and the BEV overlap backends.

    PYTHONPATH=python:export python benchmarks/bench_eval.py [--frames 3769]

Synthetic frames: ~4 Car, 1 Pedestrian, 0.4 Cyclist, 1 Van, 3 DontCare ground-truth objects and 30
detections (noisy copies of the objects plus clutter). Reports the wall time of `evaluate` (all
metrics, R3DM included) once, and per-frame BEV overlap times of the compiled iou_bev vs the numpy
fallback.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import environment, print_table, timeit, write_json  # noqa: E402

from det6d_rt.data.kitti import empty_anno  # noqa: E402
from det6d_rt.eval import evaluate, full_pose_iou_available  # noqa: E402
from det6d_rt.eval import overlaps as ov  # noqa: E402


def synth_frame(rng):
    names = (
        ["Car"] * rng.poisson(4)
        + ["Pedestrian"] * rng.poisson(1)
        + ["Cyclist"] * rng.poisson(0.4)
        + ["Van"] * rng.poisson(1)
    )
    n = len(names)
    g = empty_anno(n)
    g["name"] = np.array(names, dtype="<U16")
    g["location"] = np.c_[rng.uniform(-15, 15, n), rng.uniform(1.4, 1.8, n), rng.uniform(5, 60, n)]
    g["dimensions"] = np.c_[
        rng.uniform(3.5, 4.5, n), rng.uniform(1.4, 1.7, n), rng.uniform(1.5, 1.9, n)
    ]
    g["rotation_y"] = rng.uniform(-np.pi, np.pi, n)
    top = rng.uniform(150, 200, n)
    g["bbox"] = np.c_[rng.uniform(0, 1100, n), top, np.zeros(n), top + 2000 / g["location"][:, 2]]
    g["bbox"][:, 2] = g["bbox"][:, 0] + 2500 / g["location"][:, 2]
    g["occluded"] = rng.integers(0, 3, n)
    g["truncated"] = rng.uniform(0, 0.4, n)
    g["alpha"] = g["rotation_y"].copy()
    dc = empty_anno(3)
    dc["name"] = np.array(["DontCare"] * 3, dtype="<U16")
    dc["bbox"] = np.c_[rng.uniform(0, 1100, 3), np.full(3, 170.0), np.zeros(3), np.full(3, 190.0)]
    dc["bbox"][:, 2] = dc["bbox"][:, 0] + 40
    g = {k: np.concatenate([g[k], dc[k]]) for k in g}
    k = 30
    src = rng.integers(0, max(n, 1), k) if n else np.zeros(k, int)
    d = empty_anno(k)
    base = g if n else empty_anno(1)
    for key in ("location", "dimensions", "rotation_y", "bbox", "alpha"):
        d[key] = np.array(base[key][src], dtype=float)
    d["name"] = np.where(
        rng.random(k) < 0.8, "Car", rng.choice(["Pedestrian", "Cyclist"], k)
    ).astype("<U16")
    d["location"] += rng.normal(0, 0.3, (k, 3)) * [1, 0.2, 1]
    d["location"][k // 2 :] += rng.uniform(-20, 20, (k - k // 2, 3)) * [1, 0, 1]
    d["rotation_y"] += rng.normal(0, 0.1, k)
    d["bbox"] += rng.normal(0, 3, (k, 4))
    d["bbox"][:, 3] = np.maximum(d["bbox"][:, 3], d["bbox"][:, 1] + 5)
    d["bbox"][:, 2] = np.maximum(d["bbox"][:, 2], d["bbox"][:, 0] + 5)
    d["score"] = rng.random(k)
    return g, d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=3769)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    frames = [synth_frame(rng) for _ in range(a.frames)]
    gts, dts = [f[0] for f in frames], [f[1] for f in frames]
    rows = []
    g9, d9 = ov._pseudo(gts[0]), ov._pseudo(dts[0])
    t = timeit(lambda: ov._bev_inter(g9, d9), repeats=200)
    rows.append({"item": f"BEV overlap {len(g9)}x{len(d9)} compiled", "median_ms": t["median_ms"]})
    t = timeit(lambda: ov._bev_inter(g9, d9, use_ops=False), repeats=200)
    rows.append(
        {"item": f"BEV overlap {len(g9)}x{len(d9)} numpy reference", "median_ms": t["median_ms"]}
    )
    metrics = ["bbox", "bev", "3d"] + (["9dof"] if full_pose_iou_available() else [])
    t0 = time.perf_counter()
    evaluate(gts, dts, metrics=metrics)
    total = time.perf_counter() - t0
    rows.append(
        {"item": f"evaluate {a.frames} frames ({', '.join(metrics)}, cd)", "median_ms": total * 1e3}
    )
    print_table(rows, ["item", "median_ms"])
    write_json("eval", {"env": environment(), "rows": rows})


if __name__ == "__main__":
    main()
