"""The model zoo: trained artifacts shipped inside the package, one folder each.

``det6d_rt/zoo/<name>/`` holds an artifact written by ``det6d-export`` (``manifest.json`` and its
graphs) and its model card (``README.md``). :func:`list` names the folders that hold a valid
artifact, :func:`path` gives one's folder, and ``det6d_rt.Detector("<name>")`` runs it (a zoo name
is resolved when the argument is not an existing path: :func:`resolve`).

Extra zoo folders (laid out the same way) are searched before the package's when the environment
variable ``DET6D_ZOO_PATH`` names them (``os.pathsep``-separated, like ``PATH``): for models of
one's own, and for the tests of this mechanism. numpy only (never torch, never onnxruntime).
"""

from __future__ import annotations

import builtins
import os
from pathlib import Path
from typing import Dict, List, Union

__all__ = ["ENV_VAR", "PACKAGE_DIR", "list", "path", "resolve", "search_dirs"]

ENV_VAR = "DET6D_ZOO_PATH"
PACKAGE_DIR = Path(__file__).resolve().parent


def search_dirs() -> List[Path]:
    """The folders searched for zoo models, first match wins: ``DET6D_ZOO_PATH`` entries, then
    the package's own zoo folder."""
    extra = [Path(p) for p in os.environ.get(ENV_VAR, "").split(os.pathsep) if p]
    return extra + [PACKAGE_DIR]


def _is_artifact(folder: Path) -> bool:
    from ..runtime.artifact import ArtifactError, load_manifest

    if not (folder / "manifest.json").is_file():
        return False
    try:
        # Checksums are left to Detector (it verifies them on load); listing stays cheap.
        load_manifest(folder, verify_checksums=False)
    except ArtifactError:
        return False
    return True


def _models() -> Dict[str, Path]:
    found: Dict[str, Path] = {}
    for d in search_dirs():
        if not d.is_dir():
            continue
        for sub in sorted(d.iterdir()):
            if sub.is_dir() and sub.name not in found and _is_artifact(sub):
                found[sub.name] = sub
    return found


def list() -> List[str]:
    """Sorted names of the models in the zoo (folders holding a valid artifact)."""
    return sorted(_models())


def path(name: str) -> Path:
    """The artifact folder of zoo model `name`; ``KeyError`` naming the known models otherwise."""
    if not isinstance(name, str):
        raise TypeError(f"name: expected a zoo model name (str), got {type(name).__name__}")
    models = _models()
    if name not in models:
        known = ", ".join(sorted(models)) or "none"
        where = ", ".join(str(d) for d in search_dirs())
        raise KeyError(f"name: no zoo model {name!r}; known models: {known} (searched {where}; "
                       f"extra folders via {ENV_VAR})")
    return models[name]


def resolve(artifact: Union[str, os.PathLike]):
    """`artifact` itself when it is an existing path or not a bare name; the zoo folder when it
    is a zoo model name; else :class:`~det6d_rt.runtime.ArtifactError` naming both readings."""
    if not isinstance(artifact, str) or Path(artifact).exists():
        return artifact
    if "/" in artifact or os.sep in artifact or artifact in ("", ".", ".."):
        return artifact  # a path that does not exist: load_manifest reports it
    models = _models()
    if artifact in models:
        return models[artifact]
    from ..runtime.artifact import ArtifactError

    known = ", ".join(builtins.sorted(models)) or "none"
    raise ArtifactError(f"{artifact}: artifact not found: neither a folder nor a zoo model name "
                        f"(zoo models: {known}; det6d_rt.zoo.list())")
