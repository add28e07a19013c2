"""det6d_rt — full-pose (9-DoF) LiDAR 3D object detection (Det6D) with a fast CPU runtime.

``import det6d_rt`` needs numpy and the compiled ``_ext`` only. The runtime (``det6d_rt.Detector``)
adds onnxruntime. ``det6d_rt.model`` (the PyTorch model) needs torch; ``det6d_rt.train`` (the
``det6d-train`` loop) needs torch for its training names, while its data set and GT-database modules
are numpy only. The runtime imports neither. Every subpackage loads on first attribute access.
"""

from __future__ import annotations

import importlib

from ._ext import __version__

__all__ = ["__version__", "ops", "reference", "boxes", "Detector", "Detections"]

_LAZY_MODULES = {"ops", "reference", "boxes", "config", "preprocess", "data", "eval", "sim", "runtime",
                 "zoo", "viz", "model", "train"}
_LAZY_ATTRS = {"Detector": "runtime", "Detections": "runtime"}


def __getattr__(name: str):
    if name in _LAZY_MODULES:
        return importlib.import_module(f".{name}", __name__)
    if name in _LAZY_ATTRS:
        mod = importlib.import_module(f".{_LAZY_ATTRS[name]}", __name__)
        return getattr(mod, name)
    raise AttributeError(f"module 'det6d_rt' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | _LAZY_MODULES | set(_LAZY_ATTRS))
