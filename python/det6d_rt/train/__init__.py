"""Training (imports torch; the runtime never imports this package).

``det6d-train`` / ``python -m det6d_rt.train`` (:mod:`.cli`) drive :func:`train` (:mod:`.loop`):
the KITTI-layout data set with GT sampling and Slope-Aug (:mod:`.dataset`, :mod:`.augmentor`,
:mod:`.gt_database`), the paper's targets and losses (:mod:`.targets`, :mod:`.losses`), Adam one-cycle
(:mod:`.optim`), JSON-lines logs and curves (:mod:`.logging`), evaluation through
:mod:`det6d_rt.eval` (:mod:`.evaluation`), OpenPCDet-format checkpoints that resume exactly, and
torchrun / DDP (:mod:`.distributed`: synchronised BatchNorm on CPU too).

The names below load on first use, so the numpy-only data modules (``det6d_rt.train.dataset``,
``det6d-gt-db``) import without torch.
"""

from __future__ import annotations

import importlib

__all__ = ["train", "TrainArgs", "Trainer", "TrainingDiverged", "EpochSampler", "resolve_config",
           "OptimizationConfig"]

_WHERE = {"train": ".loop", "TrainArgs": ".loop", "Trainer": ".loop",
          "TrainingDiverged": ".loop", "EpochSampler": ".loop", "resolve_config": ".loop",
          "OptimizationConfig": ".optim"}


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(_WHERE[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + __all__)
