"""Which config an export runs: ``--config`` yaml, else the checkpoint's embedded config, else the
shipped config the weights select; and its typed plan.

The plan is :meth:`det6d_rt.config.Det6DConfig.plan` — the one description of the pipeline that
the PyTorch model, this exporter (graphs, the manifest's ``pipeline`` = ``plan.to_manifest()``) and
the runtime read; nothing here re-reads a config dict.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional, Tuple

from det6d_rt import config as cfgmod

from .checkpoint import Checkpoint


def load_config(path: Optional[Path], ckpt: Checkpoint) -> Tuple[cfgmod.Det6DConfig, str]:
    """The validated config and where it came from (the manifest's ``source.config``).

    Order: ``--config`` yaml (``yaml:<name>``); else the config embedded in the checkpoint
    (``checkpoint``); else the shipped default that the weights select
    (``default:<name>``, :func:`det6d_rt.config.default_for_weights`, the rule
    ``det6d_rt.model.load_model`` applies too).
    """
    if path is not None:
        return cfgmod.from_yaml(path), f"yaml:{Path(path).name}"
    if ckpt.config:
        cfg = ckpt.config
        if isinstance(cfg, str):
            cfg = json.loads(cfg)
        return cfgmod.from_dict(cfg), "checkpoint"
    name = cfgmod.default_for_weights(ckpt.state)
    return cfgmod.default_config(name), f"default:{name}"
