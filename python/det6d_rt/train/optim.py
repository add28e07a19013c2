"""``OPTIMIZATION`` section (OpenPCDet vocabulary), the optimiser and the learning-rate schedule.

The section is parsed with the same typed-field mechanism as the model config (:mod:`det6d_rt.config`),
so an error names the key path, e.g. ``OPTIMIZATION.PCT_START: expected a number in (0, 1), got 1.5``.

``adam_onecycle`` is OpenPCDet's default for point detectors (SASA, 3DSSD): Adam with β = (0.9, 0.99)
and *decoupled* weight decay applied to every parameter, BN included (OpenPCDet's ``OptimWrapper`` with
``true_wd=True, bn_wd=True`` — the same update as :class:`torch.optim.AdamW`), under a one-cycle schedule:
the learning rate rises from ``LR / DIV_FACTOR`` to ``LR`` by a cosine over the first ``PCT_START`` of
the steps, then falls by a cosine to ``LR / DIV_FACTOR / 1e4``, while β₁ goes ``MOMS[0] → MOMS[1]`` and
back. :class:`torch.optim.lr_scheduler.OneCycleLR` has exactly these phases, so it is used as is (its
state is part of our checkpoints). ``adamw_cosine`` is the alternative: AdamW, a linear warm-up of
``WARMUP_EPOCH`` epochs when ``LR_WARMUP``, then a cosine to zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Tuple

import torch

from ..config import ConfigError, Det6DConfig, _bool, _float, _int, _key, _list, _parse, _str

__all__ = ["OptimizationConfig", "build_optimizer", "build_scheduler", "OPTIMIZERS"]

OPTIMIZERS = ("adam_onecycle", "adamw_cosine")


@dataclass(frozen=True)
class OptimizationConfig:
    """``OPTIMIZATION`` (defaults: the official SASA / Det6D recipe, DESIGN §11)."""

    batch_size_per_gpu: int = _key("BATCH_SIZE_PER_GPU", _int, 8, "frames per process and step")
    num_epochs: int = _key("NUM_EPOCHS", _int, 80, "epochs over the training split")
    optimizer: str = _key("OPTIMIZER", _str, "adam_onecycle", "adam_onecycle | adamw_cosine")
    lr: float = _key("LR", _float, 0.01, "peak learning rate")
    weight_decay: float = _key("WEIGHT_DECAY", _float, 0.01, "decoupled weight decay")
    momentum: float = _key("MOMENTUM", _float, 0.9, "kept for OpenPCDet compatibility (sgd only)")
    moms: Tuple[float, float] = _key("MOMS", _list(_float, 2), (0.95, 0.85),
                                     "one-cycle β₁: start/end of the rise")
    pct_start: float = _key("PCT_START", _float, 0.4, "one-cycle: fraction of steps rising")
    div_factor: float = _key("DIV_FACTOR", _float, 10.0, "one-cycle: LR / start learning rate")
    decay_step_list: Tuple[int, ...] = _key("DECAY_STEP_LIST", _list(_int), (35, 45),
                                            "kept for OpenPCDet compatibility (step schedules)")
    lr_decay: float = _key("LR_DECAY", _float, 0.1, "kept for OpenPCDet compatibility")
    lr_clip: float = _key("LR_CLIP", _float, 1e-7, "kept for OpenPCDet compatibility")
    lr_warmup: bool = _key("LR_WARMUP", _bool, False, "adamw_cosine: linear warm-up")
    warmup_epoch: int = _key("WARMUP_EPOCH", _int, 1, "adamw_cosine: warm-up epochs")
    grad_norm_clip: float = _key("GRAD_NORM_CLIP", _float, 10.0, "clip the global grad norm")

    @staticmethod
    def from_config(cfg: Det6DConfig) -> "OptimizationConfig":
        """The config's OPTIMIZATION section (official defaults where it has none), validated."""
        raw = cfg.optimization.value() if cfg.optimization is not None else {}
        return OptimizationConfig.from_dict(raw)

    @staticmethod
    def from_dict(raw: dict, path: str = "OPTIMIZATION") -> "OptimizationConfig":
        o = _parse(OptimizationConfig, raw, path)
        o.validate(path)
        return o

    def validate(self, path: str = "OPTIMIZATION") -> None:
        def bad(key, msg):
            raise ConfigError(f"{path}.{key}: {msg}")

        if self.optimizer not in OPTIMIZERS:
            bad("OPTIMIZER", f"expected one of {', '.join(OPTIMIZERS)}, got {self.optimizer!r}")
        if self.batch_size_per_gpu < 1:
            bad("BATCH_SIZE_PER_GPU", f"expected >= 1, got {self.batch_size_per_gpu}")
        if self.num_epochs < 1:
            bad("NUM_EPOCHS", f"expected >= 1, got {self.num_epochs}")
        if not self.lr > 0:
            bad("LR", f"expected > 0, got {self.lr}")
        if self.weight_decay < 0:
            bad("WEIGHT_DECAY", f"expected >= 0, got {self.weight_decay}")
        if not 0 < self.pct_start < 1:
            bad("PCT_START", f"expected a number in (0, 1), got {self.pct_start}")
        if not self.div_factor >= 1:
            bad("DIV_FACTOR", f"expected >= 1, got {self.div_factor}")
        for i, m in enumerate(self.moms):
            if not 0 <= m < 1:
                bad(f"MOMS[{i}]", f"expected a number in [0, 1), got {m}")
        if not self.grad_norm_clip > 0:
            bad("GRAD_NORM_CLIP", f"expected > 0, got {self.grad_norm_clip}")
        if self.warmup_epoch < 0:
            bad("WARMUP_EPOCH", f"expected >= 0, got {self.warmup_epoch}")


def build_optimizer(model: torch.nn.Module, o: OptimizationConfig,
                    lr: float = None) -> torch.optim.Optimizer:
    """AdamW over every parameter (OpenPCDet's adam_onecycle: Adam β=(0.9, 0.99), true wd on all)."""
    peak = o.lr if lr is None else float(lr)
    beta1 = o.moms[0] if o.optimizer == "adam_onecycle" else 0.9
    # The fused kernel: one pass over all parameters, two orders of magnitude faster on CPU than
    # the default per-tensor loop (benchmarks/README.md, "Design measurements").
    try:
        return torch.optim.AdamW(model.parameters(), lr=peak, betas=(beta1, 0.99),
                                 weight_decay=o.weight_decay, fused=True)
    except (RuntimeError, TypeError, ValueError):  # a device / torch without the fused kernel
        return torch.optim.AdamW(model.parameters(), lr=peak, betas=(beta1, 0.99),
                                 weight_decay=o.weight_decay, foreach=True)


def build_scheduler(optimizer: torch.optim.Optimizer, o: OptimizationConfig, total_steps: int,
                    steps_per_epoch: int, lr: float = None):
    """The per-iteration schedule (``scheduler.step()`` after every optimiser step)."""
    peak = o.lr if lr is None else float(lr)
    total_steps = max(int(total_steps), 2)
    if o.optimizer == "adam_onecycle":
        return torch.optim.lr_scheduler.OneCycleLR(
            optimizer, max_lr=peak, total_steps=total_steps, pct_start=o.pct_start,
            anneal_strategy="cos", cycle_momentum=True, base_momentum=o.moms[1],
            max_momentum=o.moms[0], div_factor=o.div_factor, final_div_factor=1e4)
    warm = o.warmup_epoch * steps_per_epoch if o.lr_warmup else 0
    warm = min(warm, total_steps - 1)
    return torch.optim.lr_scheduler.LambdaLR(optimizer, _WarmCosine(warm, total_steps))


class _WarmCosine:
    """Picklable lr factor: linear warm-up over `warm` steps, then a cosine from 1 to 0."""

    def __init__(self, warm: int, total: int):
        self.warm, self.total = int(warm), int(total)

    def __call__(self, step: int) -> float:
        if step < self.warm:
            return (step + 1) / self.warm
        t = (step - self.warm) / max(self.total - self.warm, 1)
        return 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0)))
