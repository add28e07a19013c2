"""Checkpoints: load official OpenPCDet / De6D / SASA files strictly; save ours with the config.

Official format: ``{'model_state', 'optimizer_state', 'epoch', 'it', 'version'}`` (often legacy,
non-zip torch serialisation); a bare state dict is accepted too. Ours adds ``det6d_config`` (the
resolved config as the OpenPCDet dict), ``det6d_config_hash`` and ``det6d_rt_version`` /
``det6d_format``, so a checkpoint is self-describing. Files are read with
``torch.load(weights_only=True)`` (no code execution).

Config resolution in :func:`load_model`: the ``config`` argument (a Det6DConfig, yaml path or
shipped name) → the config embedded in our checkpoint → a shipped default chosen by the weights (30
regression outputs with confidence MLPs ⇒ 3DSSD+SASA, 30 without ⇒ plain 3DSSD, else Det6D:
:func:`det6d_rt.config.default_for_weights`, the rule ``det6d-export`` applies too) and checked
against every shape. Any missing, unexpected or mis-shaped key is a :class:`CheckpointError`
naming the file, the first mismatched key and both shapes; the only tolerated difference is a
missing ``global_step`` buffer (a step counter, not a weight), which is reported in the
:class:`LoadReport`.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple, Union

import torch

from .. import config as C
from .detector import Det6DModel

__all__ = ["CheckpointError", "LoadReport", "read_checkpoint", "load_model", "save_checkpoint",
           "check_state_dict", "FORMAT_VERSION"]

FORMAT_VERSION = 1
_TOLERATED_MISSING = ("global_step",)


class CheckpointError(ValueError):
    """A file is not a usable checkpoint, or its weights do not match the config."""


@dataclass
class LoadReport:
    path: str
    config_source: str  # "argument" | "embedded" | "default:<name>"
    config_name: Optional[str]
    n_tensors: int
    n_parameters: int
    tolerated_missing: List[str] = field(default_factory=list)
    meta: Dict[str, Any] = field(default_factory=dict)


def _shape(t) -> Tuple[int, ...]:
    return tuple(int(s) for s in t.shape)


def read_checkpoint(
    path: Union[str, os.PathLike]) -> Tuple[Dict[str, torch.Tensor], Dict[str, Any]]:
    """(state_dict, the other top-level entries) of an OpenPCDet-style or bare state-dict file."""
    p = os.fspath(path)
    if not os.path.isfile(p):
        raise CheckpointError(f"{p}: no such checkpoint file")
    try:
        obj = torch.load(p, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, EOFError, RuntimeError, zipfile.BadZipFile, ValueError, OSError,
            AttributeError, TypeError, KeyError, IndexError, UnicodeDecodeError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{p}: not a readable torch checkpoint "
                              "(truncated or not a checkpoint?): "
                              f"{type(e).__name__}: {msg[:300]}") from None
    if not isinstance(obj, dict):
        raise CheckpointError(
            f"{p}: expected a dict (OpenPCDet checkpoint or state dict), got {type(obj).__name__}")
    if "model_state" in obj:
        state, meta = obj["model_state"], {k: v for k, v in obj.items() if k != "model_state"}
        if not isinstance(state, dict):
            raise CheckpointError(
                f"{p}: field 'model_state' is a {type(state).__name__}, expected a state dict "
                "(parameter name -> tensor)")
        bad = [k for k, v in state.items() if not torch.is_tensor(v)]
        if bad:
            raise CheckpointError(
                f"{p}: field 'model_state' entry {bad[0]!r} is a {type(state[bad[0]]).__name__}, "
                "expected a tensor")
    else:
        state, meta = obj, {}
        bad = [k for k, v in state.items() if not torch.is_tensor(v)]
        if bad:
            raise CheckpointError(f"{p}: no 'model_state' and entry {bad[0]!r} is not a tensor "
                                  f"(expected an OpenPCDet checkpoint or a bare state dict)")
    if not state:
        raise CheckpointError(f"{p}: the state dict is empty")
    return state, meta


def check_state_dict(model: Det6DModel, state: Dict[str, torch.Tensor], where: str) -> List[str]:
    """Raise CheckpointError on the first mismatch; returns the tolerated missing keys."""
    own = model.state_dict()
    missing = [k for k in own if k not in state]
    unexpected = [k for k in state if k not in own]
    shaped = [k for k in own if k in state and _shape(own[k]) != _shape(state[k])]
    tolerated = [k for k in missing if k in _TOLERATED_MISSING]
    missing = [k for k in missing if k not in _TOLERATED_MISSING]
    if shaped or missing or unexpected:
        parts = []
        if shaped:
            k = shaped[0]
            parts.append(
                f"first mis-shaped key {k!r}: checkpoint {_shape(state[k])}, "
                f"model {_shape(own[k])}")
        if missing:
            k = missing[0]
            parts.append(f"first missing key {k!r} (model {_shape(own[k])})")
        if unexpected:
            k = unexpected[0]
            parts.append(f"first unexpected key {k!r} (checkpoint {_shape(state[k])})")
        counts = f"{len(shaped)} mis-shaped, {len(missing)} missing, {len(unexpected)} unexpected"
        raise CheckpointError(
            f"{where}: weights do not match the config ({counts}); " + "; ".join(parts))
    return tolerated


def _as_config(config) -> C.Det6DConfig:
    if isinstance(config, C.Det6DConfig):
        return config.validate()
    if isinstance(config, dict):
        return C.from_dict(config)
    s = os.fspath(config) if isinstance(config, os.PathLike) else str(config)
    if s in C.CONFIG_NAMES:
        return C.default_config(s)
    return C.from_yaml(s)


def load_model(checkpoint_path: Union[str, os.PathLike], config=None, *,
               return_report: bool = False):
    """Build the model for a checkpoint and load its weights strictly (eval mode, CPU).

    Parameters ---------- checkpoint_path : OpenPCDet checkpoint dict (``model_state``) or a bare
    state dict, any torch format. config : Det6DConfig, yaml path, shipped name, or None (embedded
    config, else default by the weights). return_report : also return a :class:`LoadReport`.
    """
    p = os.fspath(checkpoint_path)
    state, meta = read_checkpoint(p)
    name = None
    if config is not None:
        cfg, source = _as_config(config), "argument"
    elif isinstance(meta.get("det6d_config"), dict):
        try:
            cfg = C.from_dict(meta["det6d_config"])
        except C.ConfigError as e:
            raise CheckpointError(f"{p}: embedded config is invalid: {e}") from None
        source = "embedded"
        want = meta.get("det6d_config_hash")
        if want is not None and want != cfg.hash():
            raise CheckpointError(
                f"{p}: embedded config hash {want} does not match its content ({cfg.hash()})")
    else:
        name = C.default_for_weights(state)  # det6d-export's rule too
        cfg, source = C.default_config(name), f"default:{name}"
    model = Det6DModel(cfg)
    tolerated = check_state_dict(model, state, f"{p} (config: {source})")
    to_load = dict(state)
    for k in tolerated:
        to_load[k] = model.state_dict()[k]
    model.load_state_dict(to_load, strict=True)
    model.eval()
    if not return_report:
        return model
    buffers = ("running_", "num_batches", "global_step")
    n_params = sum(int(v.numel()) for k, v in state.items() if not any(b in k for b in buffers))
    rep = LoadReport(p, source, name, len(state), n_params, tolerated,
                     {k: v for k, v in meta.items()
                      if k in ("epoch", "it", "version", "det6d_rt_version")})
    return model, rep


def save_checkpoint(
    model: Det6DModel, path: Union[str, os.PathLike], *, epoch: int = 0, it: int = 0,
    optimizer_state: Optional[dict] = None, extra: Optional[Dict[str, Any]] = None,
) -> Path:
    """Write our format: the OpenPCDet dict plus the resolved config, its hash and our version.

    `extra` adds top-level entries (the trainer's scheduler / RNG state); they cannot replace the
    entries above. The file is written to a temporary name and renamed into place.
    """
    from .._ext import __version__

    cfg = model.config
    obj = {
        "model_state": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "optimizer_state": optimizer_state,
        "epoch": int(epoch),
        "it": int(it),
        "version": f"det6d_rt+{__version__}",
        "det6d_rt_version": __version__,
        "det6d_format": FORMAT_VERSION,
        "det6d_config": cfg.to_dict(),
        "det6d_config_hash": cfg.hash(),
    }
    for k, v in (extra or {}).items():
        if k in obj:
            raise ValueError(f"extra: key {k!r} is reserved for the checkpoint format")
        obj[k] = v
    out = Path(path)
    tmp = out.with_name(out.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, out)
    return out
