"""Write an OpenPCDet-format checkpoint with random weights for a config (tests, demos, benchmarks).

The weights are random (seeded), so detections have no physical meaning; the work per frame is the
same as with trained weights. Key names follow DESIGN.md §3; every BatchNorm gets random statistics
so that folding is exercised; the config is embedded (``'det6d_config'``), as in det6d_rt's own
checkpoints.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List

import numpy as np

RANDOM_VERSION = "det6d_rt-random"  # the checkpoint 'version' that marks random weights


def _seq(
    state, rng, prefix: str, widths: List[int], c_in: int, last_plain: bool, conv2d: bool = False
):
    """Sequential of conv(+BN+ReLU) blocks; the last block is a plain conv with bias if
    `last_plain`."""
    k = 0
    for n, c_out in enumerate(widths):
        plain = last_plain and n == len(widths) - 1
        shape = (c_out, c_in, 1, 1) if conv2d else (c_out, c_in, 1)
        state[f"{prefix}.{k}.weight"] = rng.normal(0, np.sqrt(2.0 / c_in), shape)
        if plain:
            state[f"{prefix}.{k}.bias"] = rng.normal(0, 0.1, c_out)
            k += 1
        else:
            bn = f"{prefix}.{k + 1}"
            state[f"{bn}.weight"] = rng.uniform(0.5, 1.5, c_out)
            state[f"{bn}.bias"] = rng.uniform(-0.3, 0.3, c_out)
            state[f"{bn}.running_mean"] = rng.normal(0, 0.2, c_out)
            state[f"{bn}.running_var"] = rng.uniform(0.5, 2.0, c_out)
            state[f"{bn}.num_batches_tracked"] = np.asarray(1, np.int64)
            k += 3
        c_in = c_out
    return c_in


def random_state(cfg: Dict[str, Any], seed: int = 0) -> Dict[str, np.ndarray]:
    """Random weights (seeded) for the model of config dict `cfg`, every width from its typed,
    validated form (:mod:`det6d_rt.config`: channels, head widths, the box code's columns)."""
    from det6d_rt import config as cfgmod

    c_typed = cfgmod.from_dict(cfg)
    rng = np.random.default_rng(seed)
    st: Dict[str, np.ndarray] = {"global_step": np.zeros(1, np.int64)}
    sa = c_typed.sa
    head = c_typed.head
    c = c_typed.data_config.num_point_features - 3
    for i in range(c_typed.num_layers):
        pooled = 0
        for s, widths in enumerate(sa.mlps[i]):
            pooled += _seq(
                st, rng, f"backbone_3d.SA_modules.{i}.mlps.{s}", list(widths), c + 3, False, True
            )
        c = pooled
        if c_typed.has_aggregation(i):
            agg = list(sa.aggregation_mlps[i])
            c = _seq(st, rng, f"backbone_3d.SA_modules.{i}.aggregation_mlp", agg, c, False)
        if c_typed.has_confidence(i):
            conf = list(sa.confidence_mlps[i]) + [1]
            _seq(st, rng, f"backbone_3d.SA_modules.{i}.confidence_mlp", conf, c, True)
    _seq(st, rng, "point_head.vote_layers", list(head.vote_config.vote_fc) + [3], c, True)
    pooled = 0
    for s, widths in enumerate(head.sa_config.mlps):
        pooled += _seq(st, rng, f"point_head.SA_module.mlps.{s}", list(widths), c + 3, False, True)
    c = _seq(st, rng, "point_head.shared_fc_layer", list(head.shared_fc), pooled, False)
    hc = c_typed.head_channels()  # cls: one logit per class; reg: the box code's columns
    _seq(st, rng, "point_head.cls_layers", list(hc["cls"][1:]), c, True)
    _seq(st, rng, "point_head.reg_layers", list(hc["reg"][1:]), c, True)
    # Sensible output ranges: log sizes around a car (dx, dy, dz) = (3.9, 1.6, 1.56) m, and scores
    # spread around the 0.1 threshold so that post-processing has work to do.
    st["point_head.reg_layers.3.weight"] *= 0.1
    st["point_head.reg_layers.3.bias"][3:6] = np.log([3.9, 1.6, 1.56])
    st["point_head.cls_layers.3.weight"] *= 0.02
    st["point_head.cls_layers.3.bias"][:] = -1.8
    return st


def write_random_checkpoint(path, config=None, seed: int = 0) -> Path:
    """Save a random-weight checkpoint for `config` (a yaml path, a config dict, or None =
    default)."""
    import torch

    from det6d_rt import config as cfgmod

    if config is None:
        cfg = cfgmod.default_config().to_dict()
    elif isinstance(config, dict):
        cfg = cfgmod.from_dict(config).to_dict()
    else:
        cfg = cfgmod.from_yaml(config).to_dict()
    st = random_state(cfg, seed)
    model_state = {
        k: torch.from_numpy(np.asarray(v, np.float32 if v.dtype.kind == "f" else v.dtype))
        for k, v in st.items()
    }
    path = Path(path)
    torch.save(
        {
            "model_state": model_state,
            "optimizer_state": None,
            "epoch": 0,
            "it": 0,
            "version": RANDOM_VERSION,
            "det6d_config": cfg,
        },
        str(path),
    )
    return path
