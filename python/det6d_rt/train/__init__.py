"""Training (imports torch; the runtime never imports this package).

``det6d-train`` / ``python -m det6d_rt.train`` (:mod:`.cli`) drive :func:`train` (:mod:`.loop`):
the KITTI-layout data set with GT sampling and Slope-Aug (:mod:`.dataset`, :mod:`.augmentor`,
:mod:`.gt_database`), the paper's targets and losses (:mod:`.targets`, :mod:`.losses`), Adam one-cycle
(:mod:`.optim`), JSON-lines logs and curves (:mod:`.logging`), evaluation through
:mod:`det6d_rt.eval` (:mod:`.evaluation`), OpenPCDet-format checkpoints that resume exactly, and
torchrun / DDP.
"""

from .loop import EpochSampler, TrainArgs, Trainer, TrainingDiverged, resolve_config, train
from .optim import OptimizationConfig

__all__ = ["train", "TrainArgs", "Trainer", "TrainingDiverged", "EpochSampler", "resolve_config",
           "OptimizationConfig"]
