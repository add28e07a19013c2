"""``det6d-train``: train a Det6D / 3DSSD(+SASA) model on a KITTI-layout folder.

::

    det6d-train det6d_car --data DATA [--split train] [--val-split val] [--epochs N]
                [--batch-size B] [--lr LR] [--workers W] [--out RUN_DIR] [--resume CKPT]
                [--eval-every N] [--device cpu|cuda] [--amp bf16] [--seed S]
    det6d-train --plot RUN_DIR
    torchrun --nproc_per_node=N -m det6d_rt.train det6d_car --data DATA …

Exit codes: 0 done, 1 the run diverged (non-finite loss; the message names the iteration and the last
good checkpoint), 2 bad arguments or data, 130 interrupted (a checkpoint was written first).
"""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="det6d-train",
        description="Train a Det6D / 3DSSD(+SASA) detector on a KITTI-layout folder (real KITTI, "
                    "det6d-sim or det6d-make-sloped output). Checkpoints are OpenPCDet dicts with "
                    "the resolved config: det6d-export and det6d_rt.model.load_model read them.")
    p.add_argument("config", nargs="?",
                   help="shipped config name (det6d_car, 3dssd_sasa_car, 3dssd_car) or a yaml path")
    p.add_argument("--data", help="KITTI-layout folder (ImageSets/, velodyne/, label_2/, calib/)")
    p.add_argument("--split", default="train", help="training split: ImageSets/SPLIT.txt")
    p.add_argument("--val-split", default=None, help="split evaluated every --eval-every epochs")
    p.add_argument("--epochs", type=int, default=None, help="default: OPTIMIZATION.NUM_EPOCHS")
    p.add_argument("--batch-size", type=int, default=None,
                   help="frames per process and step; default: OPTIMIZATION.BATCH_SIZE_PER_GPU")
    p.add_argument("--lr", type=float, default=None, help="peak learning rate; default: OPTIMIZATION.LR")
    p.add_argument("--workers", type=int, default=0, help="data-loader worker processes (0: inline)")
    p.add_argument("--out", default="runs/det6d", help="run folder (log.jsonl, checkpoints/)")
    p.add_argument("--resume", default=None,
                   help="checkpoint to continue from (a full one resumes exactly; a model-only one "
                        "starts a fresh optimiser from its weights)")
    p.add_argument("--eval-every", type=int, default=0, help="evaluate every N epochs (0: never)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    p.add_argument("--amp", default=None, choices=("bf16",), help="bf16 autocast (CPU: AMX / "
                   "AVX512-BF16 make it pay; CUDA: any recent GPU)")
    p.add_argument("--seed", type=int, default=0, help="frame order and augmentation seed")
    p.add_argument("--ckpt-every", type=int, default=500, help="checkpoint every N iterations")
    p.add_argument("--max-iters", type=int, default=None,
                   help="stop after N iterations (the schedule still spans --epochs)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads")
    p.add_argument("--skip-bad", action="store_true",
                   help="skip unreadable frames with a counted warning instead of stopping")
    p.add_argument("--gt-db", default=None, help="GT database folder (default: built or reused "
                   "inside DATA, see det6d-gt-db)")
    p.add_argument("--sync-bn", action="store_true", help="synchronised BatchNorm across "
                   "processes (CUDA only)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (the log has all)")
    p.add_argument("--plot", metavar="RUN_DIR", default=None,
                   help="draw RUN_DIR's loss and metric curves into RUN_DIR/curves.png and exit")
    return p


def main(argv: Optional[List[str]] = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    from .._process import passive_openmp, retain_malloc

    passive_openmp()  # before torch loads (a user's OMP_WAIT_POLICY wins)
    retain_malloc()
    try:
        import torch  # noqa: F401
    except ImportError:
        print('det6d-train needs torch: pip install torch (from a checkout: pip install ".[train]")',
              file=sys.stderr)
        return 2
    if a.plot:
        from .logging import plot_run

        try:
            print(plot_run(a.plot))
        except (FileNotFoundError, ValueError) as e:
            print(f"det6d-train: {e}", file=sys.stderr)
            return 2
        return 0
    if not a.config or not a.data:
        p.error("CONFIG and --data are required (or --plot RUN_DIR)")
    from ..config import ConfigError
    from .loop import TrainArgs, TrainingDiverged, train

    args = TrainArgs(
        config=a.config, data=a.data, split=a.split, val_split=a.val_split, epochs=a.epochs,
        batch_size=a.batch_size, lr=a.lr, workers=a.workers, out=a.out, resume=a.resume,
        eval_every=a.eval_every, device=a.device, amp=a.amp, seed=a.seed, ckpt_every=a.ckpt_every,
        max_iters=a.max_iters, skip_bad=a.skip_bad, gt_db=a.gt_db, threads=a.threads,
        progress=not a.no_progress, sync_bn=a.sync_bn)
    try:
        train(args)
    except TrainingDiverged as e:
        print(f"det6d-train: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("det6d-train: interrupted; a checkpoint was written to "
              f"{a.out}/checkpoints/latest.pth (resume with --resume)", file=sys.stderr)
        return 130
    except (ConfigError, FileNotFoundError, ValueError) as e:
        print(f"det6d-train: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
