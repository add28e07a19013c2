"""Console scripts of the evaluation and data tools: ``det6d-eval`` and ``det6d-make-sloped``."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import List, Optional

import numpy as np

__all__ = ["main_eval", "main_make_sloped"]


class _Progress:
    """One updating stderr line for long runs (large sets only; silent below `min_total`)."""

    def __init__(self, enabled: bool, min_total: int = 200):
        self.enabled, self.min_total, self._last = enabled, min_total, 0.0

    def __call__(self, label: str, i: int, n: int) -> None:
        if not self.enabled or (n < self.min_total and not label.startswith("match")):
            return
        now = time.monotonic()
        if i == n or now - self._last > 0.5:
            self._last = now
            sys.stderr.write(f"\r{label}: {i}/{n}" + ("\n" if i == n else ""))
            sys.stderr.flush()


def _plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mets = [m for m in ("3d", "bev", "9dof", "cd") if m in result["metrics"]]
    fig, axes = plt.subplots(1, len(mets), figsize=(4 * len(mets), 3.6), squeeze=False)
    recall_pts = np.linspace(0, 1, 41)
    for ax, m in zip(axes[0], mets):
        res = result["metrics"][m]
        di = res["difficulties"].index("moderate") if "moderate" in res["difficulties"] else 0
        for c, cls in enumerate(res["classes"]):
            ax.plot(
                recall_pts,
                res["precision"][c, di, 0],
                label=f"{cls} ({res['min_overlaps'][0, c]:.2f})",
            )
        ax.set_title(f"{m} — {res['difficulties'][di]}")
        ax.set_xlabel("recall sample")
        ax.set_ylabel("interpolated precision")
        ax.set_ylim(0, 1.02)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main_eval(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(
        prog="det6d-eval",
        description="KITTI AP (2D / BEV / 3D / AOS, R11 and R40), R3DM (AP_cd, ATS, ASS, AOS, "
        "RODS) and the "
        "9-DoF 3D-IoU AP of a KITTI result folder against label_2 ground truth.",
    )
    p.add_argument(
        "gt", help="ground-truth label folder (KITTI label_2; optional trailing pitch roll columns)"
    )
    p.add_argument(
        "pred", help="result folder (… score [pitch roll] per line; a missing file = no detections)"
    )
    p.add_argument(
        "--split", help="file of frame ids to evaluate (default: every ground-truth file)"
    )
    p.add_argument(
        "--calib",
        help="calib folder, to project detections that carry no 2D box "
        "(images in a sibling image_2 folder clip the boxes)",
    )
    p.add_argument(
        "--classes", default="Car,Pedestrian,Cyclist", help="comma-separated (default %(default)s)"
    )
    p.add_argument("--recall", choices=["R40", "R11"], default="R40", help="printed interpolation")
    p.add_argument("--no-9dof", action="store_true", help="skip the full-pose 3D-IoU AP")
    p.add_argument("--json", help="write the summary as JSON here")
    p.add_argument("--plot", help="write precision curves (PNG, needs matplotlib) here")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    a = p.parse_args(argv)

    from .eval import evaluate, format_table, full_pose_iou_available, to_json
    from .eval.io import fill_missing_bboxes, load_eval_inputs, missing_bbox, png_shape

    if a.plot:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            p.error('--plot needs matplotlib: pip install ".[viz]" (from a det6d_rt checkout)')
    try:
        ids, gts, dts = load_eval_inputs(a.gt, a.pred, a.split)
    except (ValueError, FileNotFoundError) as e:
        p.error(str(e))
    gt_files = [str(Path(a.gt) / f"{i}.txt") for i in ids]
    dt_files = [str(Path(a.pred) / f"{i}.txt") for i in ids]
    if a.calib:
        from .data.calib import Calibration
        from .eval.io import normalize_anno

        cdir = Path(a.calib)
        outside, first = 0, None
        for n, (i, d) in enumerate(zip(ids, dts)):
            if len(d["name"]) and missing_bbox(d).any():
                cfile = cdir / f"{i}.txt"
                try:
                    calib = Calibration.from_file(cfile)
                except (OSError, ValueError) as e:
                    p.error(f"--calib: {cfile}: cannot read the calibration ({e})")
                shape = png_shape(cdir.parent / "image_2" / f"{i}.png")
                d = fill_missing_bboxes(normalize_anno(d, dt_files[n]), calib, shape)
                # Still no 2D box: the box projects outside image 2. The KITTI evaluation ignores
                # detections below its minimum 2D height, so leaving them out is what it would do.
                miss = missing_bbox(d)
                if miss.any():
                    outside += int(miss.sum())
                    first = first or dt_files[n]
                    d = {k: np.asarray(v)[~miss] for k, v in d.items()}
                dts[n] = d
        if outside:
            print(
                f"note: {outside} detection(s) project outside image 2 (e.g. in {first}): not "
                "evaluated (KITTI evaluates the camera field of view only)",
                file=sys.stderr,
            )
    metrics = ["bbox", "bev", "3d"]
    if not a.no_9dof:
        if full_pose_iou_available():
            metrics.append("9dof")
        else:
            print("note: det6d_rt.ops.iou_3d not available, 9-DoF AP skipped", file=sys.stderr)
    classes = [c.strip() for c in a.classes.split(",") if c.strip()]
    t0 = time.perf_counter()
    try:
        result = evaluate(
            gts,
            dts,
            classes=classes,
            metrics=metrics,
            progress=_Progress(not a.quiet and len(ids) >= 200),
            sources=(gt_files, dt_files),
        )
    except ValueError as e:
        p.error(str(e))
    print(format_table(result, a.recall))
    print(f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    if a.json:
        Path(a.json).write_text(json.dumps(to_json(result), indent=1, allow_nan=True))
    if a.plot:
        _plot(result, a.plot)
    return 0


def main_make_sloped(argv: Optional[List[str]] = None) -> int:
    from .data.sloped_kitti import main

    return main(argv)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main_eval())
