"""Training loader throughput on one worker: real KITTI frames through KittiTrainDataset.

    PYTHONPATH=python:export python benchmarks/bench_loader.py [--repeats 40]

Frames: the full-scan KITTI training samples (000001-000005, ~120k points each) in a temporary
KITTI-layout folder (symlinks). Pipeline per item (det6d_car.yaml): read scan / label / calib, FOV
crop, GT sampling (Car:15, placement on the fitted local ground), Slope-Aug, flip, world rotation,
scaling, range mask, sample_points 16384, shuffle. Variants:

* ``shipped``: the config as shipped (Slope-Aug official mode, PROB 0.5), the database of the five
  frames' own objects (few cars: most draws collide with their own source box);
* ``full_db``: the same five frames' cars, each also stored at 12 other poses obtained by turning it
  about the sensor's z axis (the view of the object stays consistent), so every frame gets its 15
  draws, most of them pasted — the realistic load of a KITTI-sized database;
* ``full_db_improved``: ``full_db`` with Slope-Aug in improved mode (azimuth U[-90°, 90°], 4 m arc)
  on every frame.

Reports frames/s (1 / median item time) and a per-stage split of one variant. Target: >= 4 frames/s.
Runs with ``OPENBLAS_NUM_THREADS=1`` unless set (see below): that is what a DataLoader worker should
use.
"""

from __future__ import annotations

import os

# One loader worker = one thread: numpy's OpenBLAS would otherwise spread each small (N, 3) @ (3, 3)
# product over a thread pool, which costs 5-7x on a busy 2-core machine (measured: 120k-point FOV
# mask 300 ms vs 47 ms). Set before numpy is imported; an explicit setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import KITTI, print_table, timeit, write_json  # noqa: E402

from det6d_rt.boxes import limit_period  # noqa: E402
from det6d_rt.config import default_config, from_dict  # noqa: E402
from det6d_rt.train import gt_database as gdb  # noqa: E402
from det6d_rt.train.dataset import KittiTrainDataset  # noqa: E402

IDS = ["000001", "000002", "000003", "000004", "000005"]


def make_folder(tmp: Path) -> Path:
    root = tmp / "kitti"
    for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt"), ("image_2", "png")):
        (root / "training" / sub).mkdir(parents=True)
        for i in IDS:
            os.symlink(
                KITTI / "training" / sub / f"{i}.{ext}", root / "training" / sub / f"{i}.{ext}"
            )
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "train.txt").write_text("\n".join(IDS) + "\n")
    return root


def turned_database(index: Path, out: Path, turns: int = 12, seed: int = 0) -> Path:
    """A copy of the index whose objects also appear turned about the sensor z axis."""
    meta = json.loads(index.read_text())
    rng = np.random.default_rng(seed)

    def moved(o):  # point files stay where they are, named relative to the new index
        return dict(o, file=os.path.relpath(index.parent / o["file"], out.parent))

    objs = [moved(o) for o in meta["objects"]]
    for o in meta["objects"]:
        for _ in range(turns):
            t = rng.uniform(-np.pi / 3, np.pi / 3)
            b = np.array(o["box"])
            c, s = np.cos(t), np.sin(t)
            b[:2] = [c * b[0] - s * b[1], s * b[0] + c * b[1]]
            b[6] = limit_period(
                b[6] + t
            )  # pitch / roll: the small fitted tilt is replaced on paste
            objs.append(dict(moved(o), box=[float(x) for x in b]))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(dict(meta, objects=objs)))
    return out


def config(improved: bool):
    d = default_config().to_dict()
    for s in d["DATA_CONFIG"]["DATA_AUGMENTOR"]["AUG_CONFIG_LIST"]:
        if s["NAME"] == "slope_augmentation" and improved:
            s.clear()
            s.update(
                NAME="slope_augmentation",
                MODE="improved",
                PROB=1.0,
                DISTANCE=[14.0, 30.0],
                ANGLE_DEG=[10.0, 20.0],
                AZIMUTH_DEG=[-90.0, 90.0],
                SMOOTH=4.0,
            )
    return from_dict(d)


def bench(ds: KittiTrainDataset, repeats: int):
    state = {"k": 0}

    def one():
        k = state["k"]
        state["k"] += 1
        ds.set_epoch(k // len(ds))
        ds[k % len(ds)]

    return timeit(one, repeats=repeats, warmup=3)


def stage_split(ds: KittiTrainDataset, n: int = 20):
    """Median ms of each stage of `_item`, timed by hand around the same calls."""
    from det6d_rt.preprocess import crop_mask, fov_mask, sample_indices
    from det6d_rt.train.dataset import read_frame

    times = {k: [] for k in ("read", "fov", *ds.augmentor.names, "crop+sample+shuffle")}
    for k in range(n):
        fid = ds.frame_ids[k % len(ds)]
        rng = np.random.default_rng([0, k])
        t0 = time.perf_counter()
        fr = read_frame(ds.layout, fid)
        boxes, labels = ds._boxes(fid, fr)
        t1 = time.perf_counter()
        pts = fr["points"][fov_mask(fr["points"], fr["calib"], fr["image_shape"])]
        t2 = time.perf_counter()
        times["read"].append(t1 - t0)
        times["fov"].append(t2 - t1)
        for step in ds.augmentor.steps:
            t = time.perf_counter()
            pts, boxes, labels = step.apply(pts, boxes, labels, rng, ds.gt_db, ds.class_names)
            times[step.name].append(time.perf_counter() - t)
        t = time.perf_counter()
        pts = pts[crop_mask(pts, ds.point_cloud_range)]
        idx, _ = sample_indices(pts[:, :3], ds.num_points, seed=k)
        pts = pts[idx[rng.permutation(idx.size)]]
        times["crop+sample+shuffle"].append(time.perf_counter() - t)
    return {k: 1e3 * float(np.median(v)) for k, v in times.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=40)
    p.add_argument("--out", type=Path)
    a = p.parse_args(argv)
    if not (KITTI / "training" / "velodyne").is_dir():
        print(f"KITTI samples not found at {KITTI}", file=sys.stderr)
        return 1
    rows, payload = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        root = make_folder(Path(tmp))
        t = time.perf_counter()
        db = gdb.ensure_gt_database(root, "train", root / "gt_database_train" / gdb.INDEX_NAME)
        build_s = time.perf_counter() - t
        big = turned_database(db.index_path, root / "gt_turned" / gdb.INDEX_NAME)
        variants = {
            "shipped": KittiTrainDataset(root, "train", config(False), gt_db=db),
            "full_db": KittiTrainDataset(root, "train", config(False), gt_db=big),
            "full_db_improved": KittiTrainDataset(root, "train", config(True), gt_db=big),
        }
        for name, ds in variants.items():
            r = bench(ds, a.repeats)
            boxes = np.mean([len(ds[i]["gt_boxes"]) for i in range(len(ds))])
            payload[name] = dict(
                r,
                frames_per_s=1e3 / r["median_ms"],
                mean_boxes=float(boxes),
                db_objects=len(ds.gt_db),
            )
            rows.append(
                {
                    "variant": name,
                    "db objects": len(ds.gt_db),
                    "boxes/item": float(boxes),
                    "median ms": r["median_ms"],
                    "p90 ms": r["p90_ms"],
                    "frames/s": 1e3 / r["median_ms"],
                }
            )
        split = stage_split(variants["full_db_improved"])
        payload["stages_full_db_improved_ms"] = split
        payload["db_build_s"] = build_s
    print_table(rows, ["variant", "db objects", "boxes/item", "median ms", "p90 ms", "frames/s"])
    print(
        "stages (full_db_improved, median ms): "
        + ", ".join(f"{k} {v:.1f}" for k, v in split.items())
    )
    print(f"database build (5 frames): {build_s:.2f} s")
    out = write_json("bench_loader", payload, a.out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
