"""Make the simulated data sets of the shipped model: the training set and the held-out test sets.

    python benchmarks/zoo_data.py OUT [--train-frames 1200] [--test-frames 60] [--only NAME ...]

Seeds and frame counts are fixed here so the sets are reproducible (same seed and frame index → the
same world and scan, :func:`det6d_rt.sim.scene.random_scene`). The test sets use other seeds than the
training set and are never trained on:

| folder | terrain | seed | frames | split file |
|---|---|---|---|---|
| ``train`` | flat (first half) + mixed (second half) | 7101 / 7102 | ``--train-frames`` | train.txt |
| ``sim_flat`` | flat | 7201 | ``--test-frames`` | test.txt |
| ``sim_slopes`` | slopes (real sloped terrain, the GTA-V / GAZEBO analogue) | 7202 | ``--test-frames`` | test.txt |
| ``sim_overpass`` | overpass | 7203 | ``--test-frames`` | test.txt |
| ``sim_flat_warped`` | ``sim_flat`` warped by ``det6d-make-sloped`` (the SlopedKITTI analogue) | 7204 | same | test.txt |

60 test frames: the ground truth scored as detections reaches 100 moderate AP there (the KITTI
threshold sampling caps 10 frames at 52.5). Existing complete folders are kept (delete one to remake it).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

TRAIN = ((7101, "flat"), (7102, "mixed"))
TESTS = {"sim_flat": (7201, "flat"), "sim_slopes": (7202, "slopes"),
         "sim_overpass": (7203, "overpass")}
WARP_SEED = 7204


def _write_split(folder: Path, name: str, ids) -> None:
    (folder / "ImageSets").mkdir(parents=True, exist_ok=True)
    (folder / "ImageSets" / f"{name}.txt").write_text("".join(f"{i}\n" for i in ids))


def _done(folder: Path, split: str, n: int) -> bool:
    f = folder / "ImageSets" / f"{split}.txt"
    return f.is_file() and len(f.read_text().split()) == n


def make(out: Path, train_frames: int, test_frames: int, only=None, threads: int = 0) -> None:
    from det6d_rt.sim.cli import generate

    out.mkdir(parents=True, exist_ok=True)
    want = set(only or ["train", *TESTS, "sim_flat_warped"])
    if "train" in want and not _done(out / "train", "train", train_frames):
        ids = []
        half = train_frames // 2
        for (seed, terrain), (start, n) in zip(TRAIN, ((0, half), (half, train_frames - half))):
            t0 = time.time()
            ids += generate(out / "train", n, seed=seed, terrain=terrain, start=start,
                            threads=threads, progress=True)
            print(f"\ntrain {terrain}: {n} frames in {time.time() - t0:.0f} s", file=sys.stderr)
        _write_split(out / "train", "train", ids)
    for name, (seed, terrain) in TESTS.items():
        if name in want and not _done(out / name, "test", test_frames):
            ids = generate(out / name, test_frames, seed=seed, terrain=terrain, threads=threads,
                           progress=True)
            _write_split(out / name, "test", ids)
            print(f"\n{name}: {test_frames} frames", file=sys.stderr)
    if "sim_flat_warped" in want and not _done(out / "sim_flat_warped", "test", test_frames):
        from det6d_rt.cli_eval import main_make_sloped

        split = out / "sim_flat" / "ImageSets" / "test.txt"
        rc = main_make_sloped([str(out / "sim_flat"), str(out / "sim_flat_warped"),
                               "--split", str(split), "--seed", str(WARP_SEED)])
        if rc != 0:
            raise SystemExit(rc)
        _write_split(out / "sim_flat_warped", "test", split.read_text().split())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="output folder")
    ap.add_argument("--train-frames", type=int, default=1200)
    ap.add_argument("--test-frames", type=int, default=60)
    ap.add_argument("--only", nargs="*", default=None,
                    help="subset of: train sim_flat sim_slopes sim_overpass sim_flat_warped")
    ap.add_argument("--threads", type=int, default=0, help="ray-casting threads (0: all cores)")
    a = ap.parse_args(argv)
    make(Path(a.out), a.train_frames, a.test_frames, a.only, a.threads)
    return 0


if __name__ == "__main__":
    sys.exit(main())
