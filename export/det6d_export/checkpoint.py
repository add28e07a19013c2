"""Read a checkpoint (.pth) into float64 numpy weights and fold BatchNorm into the convs.

Accepted formats (both read with ``torch.load(weights_only=True)``, legacy or zip serialisation):

* OpenPCDet / De6D / SASA: ``{'model_state': {...}, 'optimizer_state', 'epoch', 'it', 'version'}``;
* det6d_rt checkpoints: the same dict plus an embedded ``'config'`` (OpenPCDet vocabulary);
* a bare state dict.

Key layout (DESIGN.md §3): nn.Sequential blocks whose convs (weight ndim >= 2) may be followed by a
BatchNorm (``running_mean`` present at the next index). Every block is folded into a list of
``Layer(weight (out, in) float64, bias (out,) float64, relu)``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

BN_EPS = 1e-5

__all__ = ["BN_EPS", "Layer", "Checkpoint", "load_checkpoint", "fold_sequential"]


@dataclass
class Layer:
    """One folded 1×1 conv / linear layer: y = relu?(x @ weight.T + bias)."""

    weight: np.ndarray  # (out, in) float64
    bias: np.ndarray  # (out,) float64
    relu: bool


@dataclass
class Checkpoint:
    path: Path
    state: Dict[str, np.ndarray]
    config: Optional[Dict[str, Any]]
    meta: Dict[str, Any]


def _import_torch():
    try:
        import torch  # noqa: F401
    except ImportError as e:  # pragma: no cover - exercised in a subprocess test
        raise SystemExit(
            'det6d-export needs PyTorch to read checkpoints: pip install ".[export]" (from a '
            "det6d_rt checkout)"
        ) from e
    return torch


def load_checkpoint(path) -> Checkpoint:
    """Load `path` with torch (weights only) and return its tensors as numpy arrays.

    The file is read by :func:`det6d_rt.model.checkpoint.read_checkpoint`, the one reader of
    checkpoints (so the exporter and the PyTorch model accept and refuse the same files, e.g. a
    ``model_state`` that is not a dict of tensors), then every tensor becomes a numpy array
    (floating point ones in float64).
    """
    torch = _import_torch()
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    from det6d_rt.model.checkpoint import read_checkpoint

    state, extra = read_checkpoint(path)  # CheckpointError (a ValueError) names the file
    config = extra.get("det6d_config", extra.get("config"))  # save_checkpoint: det6d_config
    if config is not None and not isinstance(config, (dict, str)):
        raise ValueError(
            f"{path}: field 'det6d_config' must be a config dict, got {type(config).__name__}"
        )
    meta: Dict[str, Any] = {
        k: extra[k]
        for k in ("epoch", "it", "version", "schema")
        if k in extra and isinstance(extra[k], (int, float, str))
    }
    out = {}
    for k, v in state.items():
        v = v.detach().cpu()
        out[k] = v.to(torch.float64).numpy() if v.is_floating_point() else v.numpy()
    return Checkpoint(path=path, state=out, config=config, meta=meta)


def _check_finite(state: Dict[str, np.ndarray], key: str) -> np.ndarray:
    from det6d_rt.ops._validate import first_non_finite

    v = state[key]
    hit = first_non_finite(v)
    if hit is not None:
        n, at, value = hit
        raise ValueError(
            f"checkpoint tensor '{key}': expected finite values, got {n} NaN/Inf "
            f"of {v.size} (first at {at}: {value}); the training diverged or the file is "
            "corrupt — nothing was exported"
        )
    return v


def fold_sequential(state: Dict[str, np.ndarray], prefix: str, *, relu_last: bool) -> List[Layer]:
    """Fold the nn.Sequential at `prefix` (e.g. ``point_head.cls_layers``) into Layers.

    Convs are the entries ``{prefix}.{i}.weight`` with ndim >= 2 (Conv1d/2d 1×1 or Linear); a
    BatchNorm at ``{prefix}.{i+1}`` (has ``running_mean``) is folded with eps 1e-5:
    ``s = gamma / sqrt(var + eps); W' = s·W; b' = s·(b − mean) + beta``. ReLU follows every layer
    but the last, and the last too when `relu_last`. Refuses (ValueError naming the tensor)
    NaN / Inf weights, a negative running variance, and folded values that overflow float32.
    """
    pat = re.compile(re.escape(prefix) + r"\.(\d+)\.weight$")
    idx = sorted(int(m.group(1)) for k in state if (m := pat.match(k)))
    convs = [i for i in idx if state[f"{prefix}.{i}.weight"].ndim >= 2]
    if not convs:
        raise KeyError(f"checkpoint has no layers under '{prefix}'")
    layers = []
    for n, i in enumerate(convs):
        w = state[f"{prefix}.{i}.weight"]
        if any(d != 1 for d in w.shape[2:]):
            raise ValueError(
                f"'{prefix}.{i}.weight': expected a 1x1 conv or linear weight, got {w.shape}"
            )
        _check_finite(state, f"{prefix}.{i}.weight")
        w = w.reshape(w.shape[0], w.shape[1])
        b = (
            _check_finite(state, f"{prefix}.{i}.bias")
            if f"{prefix}.{i}.bias" in state
            else np.zeros(w.shape[0])
        )
        bn = f"{prefix}.{i + 1}"
        if f"{bn}.running_mean" in state:
            for t in ("weight", "bias", "running_mean", "running_var"):
                _check_finite(state, f"{bn}.{t}")
            var = state[f"{bn}.running_var"]
            if (var < 0).any():
                j = int(np.flatnonzero(var < 0)[0])
                raise ValueError(
                    f"checkpoint tensor '{bn}.running_var': expected a variance >= 0, got "
                    f"{var[j]} at index {j} ({int((var < 0).sum())} negative); nothing was exported"
                )
            s = state[f"{bn}.weight"] / np.sqrt(var + BN_EPS)
            w = w * s[:, None]
            b = s * (b - state[f"{bn}.running_mean"]) + state[f"{bn}.bias"]
        with np.errstate(over="ignore"):
            w32, b32 = w.astype(np.float32), b.astype(np.float32)
        if not (np.isfinite(w32).all() and np.isfinite(b32).all()):
            raise ValueError(
                f"'{prefix}.{i}' folded with its BatchNorm gives weights that are not finite in "
                f"float32 (max |w| {np.abs(w).max():.3g}, max |b| {np.abs(b).max():.3g}); nothing "
                "was exported"
            )
        last = n == len(convs) - 1
        layers.append(
            Layer(
                np.asarray(w, np.float64), np.asarray(b, np.float64), relu=(not last) or relu_last
            )
        )
    return layers


def sequential_exists(state: Dict[str, np.ndarray], prefix: str) -> bool:
    return any(k.startswith(prefix + ".") for k in state)


def layer_shapes(layers: List[Layer]) -> List[Tuple[int, int]]:
    return [tuple(l.weight.shape) for l in layers]
