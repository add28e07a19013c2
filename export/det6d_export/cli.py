"""``det6d-export CHECKPOINT [--config YAML] [-o OUT] [--opset N] [--no-verify]``.

Exit status: 0 the artifact is in place (verified, or --no-verify); 1 the checkpoint / config
cannot be exported (bad file, widths, non-finite weights: nothing written); 2 usage error or a
missing package; 3 verification failed or could not run (nothing written). One line on stderr for
each error, no traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import List, Optional


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="det6d-export",
        description="Export a Det6D / SASA / 3DSSD checkpoint (.pth) to a det6d_rt artifact "
        "(BN-folded ONNX graphs + manifest.json) and verify it against the PyTorch model.",
        epilog="Exit status: 0 artifact written (and verified unless --no-verify); 1 the "
        "checkpoint or config cannot be exported; 2 usage error or missing package; 3 "
        "verification failed. On 1 and 3 nothing is written to OUT.",
    )
    p.add_argument(
        "checkpoint",
        type=Path,
        nargs="?",
        default=None,
        help="OpenPCDet-format or det6d_rt checkpoint (.pth)",
    )
    p.add_argument(
        "--random-weights",
        type=int,
        metavar="SEED",
        default=None,
        help="instead of a checkpoint, write one with random weights (seeded) for the config "
        "and export it: a demo / benchmark model whose detections are meaningless",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="model yaml (OpenPCDet vocabulary); default: the config embedded in the "
        "checkpoint, else the shipped config its weights select (det6d_car, 3dssd_sasa_car or "
        "3dssd_car)",
    )
    p.add_argument(
        "-o",
        "--out",
        type=Path,
        default=None,
        help="artifact directory (default: next to the checkpoint, <name>.det6d/)",
    )
    p.add_argument("--opset", type=int, default=None, help="ONNX opset (default 17)")
    p.add_argument(
        "--no-verify", action="store_true", help="skip the torch-vs-runtime verification"
    )
    p.add_argument(
        "--no-mlp-graphs",
        action="store_true",
        help="fused-only artifact (~30%% smaller; what the model zoo ships): leave out the "
        "per-neighbour MLP graphs whose weights mlp_weights.npz already holds; the runtime runs "
        "them in its fused C++ op on every CPU",
    )
    p.add_argument(
        "--verify-points",
        type=Path,
        default=None,
        help="(N, 4) float32 .npy or KITTI .bin cloud for the verification (default: a "
        "synthetic scene)",
    )
    p.add_argument("--quiet", action="store_true", help="print errors only")
    return p


INSTALL_HINT = 'pip install ".[export]" (from a det6d_rt checkout)'


def main(argv: Optional[List[str]] = None) -> int:
    args = _parser().parse_args(argv)
    try:
        import torch  # noqa: F401
        import onnx  # noqa: F401
    except ImportError as e:
        print(f"det6d-export: {e.name} is not installed: {INSTALL_HINT}", file=sys.stderr)
        return 2
    from .exporter import DEFAULT_OPSET, VerificationFailed, check_out_dir, export_artifact

    log = (lambda s: None) if args.quiet else (lambda s: print(s, flush=True))
    if (args.checkpoint is None) == (args.random_weights is None):
        print(
            "det6d-export: give a CHECKPOINT or --random-weights SEED (not both)", file=sys.stderr
        )
        return 2
    opset = args.opset if args.opset is not None else DEFAULT_OPSET
    if not 13 <= opset <= 21:
        print(f"det6d-export: --opset: expected 13..21, got {opset}", file=sys.stderr)
        return 2
    if args.verify_points is not None and not args.verify_points.is_file():
        print(f"det6d-export: --verify-points: {args.verify_points}: not found", file=sys.stderr)
        return 2
    try:
        if args.random_weights is not None:
            from .random_checkpoint import write_random_checkpoint

            out_dir = (
                args.out
                if args.out is not None
                else Path(f"det6d_random_seed{args.random_weights}.det6d")
            )
            check_out_dir(out_dir)
            out_dir.parent.mkdir(parents=True, exist_ok=True)
            args.checkpoint = out_dir.with_suffix(".pth")
            args.out = out_dir
            write_random_checkpoint(args.checkpoint, args.config, seed=args.random_weights)
            log(
                f"wrote a RANDOM-weight checkpoint {args.checkpoint} (seed {args.random_weights}); "
                "its detections are meaningless until a trained model replaces it"
            )
        verify = None
        if not args.no_verify:
            from .verify import verify_artifact

            def verify(folder: Path) -> bool:
                return verify_artifact(
                    folder, args.checkpoint, args.config, points_path=args.verify_points, log=log
                )

        export_artifact(
            args.checkpoint,
            args.config,
            args.out,
            opset,
            log=log,
            verify=verify,
            mlp_graphs=not args.no_mlp_graphs,
        )
    except VerificationFailed as e:
        print(f"det6d-export: {e}", file=sys.stderr)
        return 3
    except (FileNotFoundError, ValueError, KeyError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"det6d-export: {msg}", file=sys.stderr)
        return 1
    if args.no_verify:
        log("verification skipped (--no-verify)")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
