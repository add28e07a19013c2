"""The artifact contract shared by ``det6d-export`` (writer) and :class:`det6d_rt.Detector`
(reader).

An artifact is one directory::

    manifest.json        schema version, package version, resolved config, pipeline plan, graphs
    <graph>.onnx         one ONNX graph per role (see ``GRAPH_ROLES``)

``manifest.json`` fields (schema 1):

* ``schema_version`` (int, must equal :data:`SCHEMA_VERSION`), ``format`` (= :data:`FORMAT`),
  ``package_version`` (det6d_rt version that wrote it), ``created`` (UTC ISO time);
* ``source``: checkpoint file name and sha256, and where the config came from;
* ``config``: the resolved model config (OpenPCDet vocabulary), parsed and validated by
  :mod:`det6d_rt.config` (the same typed code the PyTorch model and the exporter use) on load;
* ``pipeline``: the plan the runtime executes (sampling, radii, group sizes, graph names, decode and
  post-processing parameters), the JSON form (``Plan.to_manifest``) of the typed
  :meth:`det6d_rt.config.Det6DConfig.plan` of ``config``: the reader derives it again, refuses
  any difference, naming the field, and runs the typed plan. So a pipeline field cannot hold a
  value the config code would refuse (an inverted ``point_cloud_range``, ``weight_gamma`` −1, a NaN
  ``score_thresh``, an unknown sampler, no class names) nor one that disagrees with the config the
  graphs were built from (``angle_bin_num`` 13 for a 12-bin head). Deriving rather than trusting
  was chosen over a checksum of the pipeline plus a separate schema: a checksum catches corruption
  but not an edited-and-rehashed or wrongly written plan, and a second schema would restate every
  rule of the config code;
* ``graphs``: ``{name: {file, role, inputs: [names], outputs: [names], sha256}}``;
* ``mlp_weights``: ``{file, sha256, mlps: {graph: [layers per scale]}, center_terms: [graph]}`` —
  an ``.npz`` with, for every SA layer's MLP graph (all listed in ``center_terms``), the first
  layer's xyz weights ``"<graph>.s<s>.wx"`` (3, C1) = W_xᵀ, from which the runtime forms the
  per-centre terms ``c·W_x`` for the sampled centres (the graphs emit the per-point terms only);
  and for the graphs in ``mlps`` (those whose layers all end in a ReLU; optional per graph: the
  others run in onnxruntime) the per-neighbour layers after the hoisted one,
  ``"<graph>.s<s>.l<l>.wt"`` (C_in, C_out) float32 = Wᵀ and ``".b"`` (C_out,), the same float32
  values as the graph's Gemms, which the fused C++ op :func:`det6d_rt.ops.mlp_max_hoisted` runs;
  ``dense: {graph: {block: {layers, relu_last[, split]}}}`` (optional) the dense layers of the
  ``sa0_pre`` and post graphs, ``"<graph>.<block>.l<l>.wt"`` / ``".b"``, which
  :mod:`det6d_rt.runtime.dense` runs (the graphs of ``dense_only``, which have no ONNX file, in
  every mode; in the bf16 mode all of them); and ``fused_only`` the MLP graphs without an ONNX
  file.

Graph tensors are named by role (:data:`SCALE_ROLES`, :func:`scale_tensor`: ``rows_0``,
``pooled_1``, …); both the exporter and the runtime build the names from that one table.

Every problem is reported as :class:`ArtifactError` naming the file and the field. A ``.pth`` given
instead of an artifact is recognised and answered with the ``det6d-export`` command to run.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ..ops._validate import first_non_finite

__all__ = [
    "SCHEMA_VERSION",
    "FORMAT",
    "MANIFEST",
    "GRAPH_ROLES",
    "SCALE_ROLES",
    "scale_tensor",
    "ArtifactError",
    "sha256_file",
    "load_manifest",
    "load_mlp_weights",
    "check_graph_widths",
]

SCHEMA_VERSION = 1
FORMAT = "det6d_rt.artifact"
MANIFEST = "manifest.json"
GRAPH_ROLES = ("sa_pre", "sa_mlp", "sa_post", "head_pre", "head_mlp", "head_post")

# The graphs' tensor names: the protocol between det6d-export (graphs.py writes them) and the
# runtime (feeds and reads them). A per-scale role is named "<role>_<s>" for scale s
# (:func:`scale_tensor`); the manifest lists each graph's names ('graphs.<name>.inputs/outputs').
SCALE_ROLES = (
    "point_terms",  # sa_pre: hoisted first layer [p, f]·Wᵀ + b of SA layer 0's scales (N, C1)
    "next_point_terms",  # sa_post: the same for the next SA layer's scales (M, C1)
    "head_point_terms",  # last sa_post: the same for the head SA's scales (M, C1)
    "center_terms",  # head_pre: the head's per-centre terms vote_xyz·W_xᵀ (V, C1)
    "rows",  # *_mlp input: the grouped hoisted rows of a scale (T, C1)
    "values",  # *_mlp output: the scale's last MLP layer on those rows (T, C_L)
    "pooled",  # *_post input: the scale's max-pooled features (M, C_L)
)


def scale_tensor(role: str, s: int) -> str:
    """The tensor name of per-scale `role` (:data:`SCALE_ROLES`) for scale `s`."""
    if role not in SCALE_ROLES:
        raise ValueError(f"role: expected one of {SCALE_ROLES}, got {role!r}")
    return f"{role}_{int(s)}"


class ArtifactError(ValueError):
    """An artifact that is missing, corrupt, of another schema version, or fails its checksums."""


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _require(obj: Dict[str, Any], key: str, kind, where: str, file: Path):
    if not isinstance(obj, dict) or key not in obj:
        raise ArtifactError(f"{file}: field '{where}{key}' is missing")
    value = obj[key]
    if not isinstance(value, kind) or isinstance(value, bool) and kind is not bool:
        name = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
        raise ArtifactError(
            f"{file}: field '{where}{key}' must be {name}, got {type(value).__name__}"
        )
    return value


def _check_file(directory, file, digest, where, kind, manifest_path, verify_checksums) -> None:
    """A file named by the manifest: a plain name inside the artifact, present, and (optionally)
    with the declared sha256. `where` is the field prefix, `kind` says what the file holds."""
    path = directory / file
    if Path(file).is_absolute() or ".." in Path(file).parts:
        raise ArtifactError(
            f"{manifest_path}: field '{where}file' must be a plain file name, got {file!r}"
        )
    if not path.is_file():
        raise ArtifactError(f"{path}: {kind} file named by field '{where}file' is missing")
    if verify_checksums:
        actual = sha256_file(path)
        if actual != digest:
            raise ArtifactError(
                f"{path}: sha256 does not match field '{where}sha256' (declared {digest}, file "
                f"{actual}); the file is corrupt or was modified after export"
            )


def _same(a, b) -> bool:
    """JSON values equal with their kinds: true is not 1, 1 equals 1.0, NaN equals nothing."""
    if isinstance(a, bool) or isinstance(b, bool):
        return isinstance(a, bool) and isinstance(b, bool) and a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isfinite(a) and a == b
    return type(a) is type(b) and a == b


def _first_difference(got, want, where: str) -> Optional[Tuple[str, str]]:
    """(field, what) of the first place where `got` (the manifest) departs from `want`."""
    if isinstance(want, dict):
        if not isinstance(got, dict):
            return where, f"must be a mapping, got {type(got).__name__}"
        for k in want:
            if k not in got:
                return f"{where}.{k}", "is missing"
        for k in got:
            if k not in want:
                return f"{where}.{k}", f"is not a field of this schema (known: {', '.join(want)})"
        for k in want:
            d = _first_difference(got[k], want[k], f"{where}.{k}")
            if d:
                return d
        return None
    if isinstance(want, list):
        if not isinstance(got, list):
            return where, f"must be a list, got {type(got).__name__}"
        if len(got) != len(want):
            return where, f"has {len(got)} entries, the config gives {len(want)}"
        for i, (g, w) in enumerate(zip(got, want)):
            d = _first_difference(g, w, f"{where}[{i}]")
            if d:
                return d
        return None
    if not _same(got, want):
        return where, f"is {got!r}, the manifest's config gives {want!r}"
    return None


_CHECKPOINT_SUFFIXES = (".pth", ".pt", ".ckpt", ".tar")


def _looks_like_checkpoint(path: Path) -> bool:
    """A torch file: zip serialisation ('PK'), legacy pickle (protocol byte 0x80), or its suffix."""
    try:
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError:
        return False
    if head.startswith(b"PK\x03\x04") or head[:1] == b"\x80":
        return True
    return path.suffix.lower() in _CHECKPOINT_SUFFIXES and not head.lstrip().startswith(b"{")


def _config_error(manifest_path: Path, e: Exception) -> "ArtifactError":
    """ConfigError 'PATH: message' → ArtifactError naming field 'config.PATH'."""
    path, sep, msg = str(e).partition(": ")
    if not sep or " " in path:
        path, msg = "", str(e)
    field = f"config.{path}" if path else "config"
    return ArtifactError(f"{manifest_path}: field '{field}': {msg}")


def _check_pipeline(manifest: Dict[str, Any], manifest_path: Path):
    """The typed plan of the manifest's config (:meth:`det6d_rt.config.Det6DConfig.plan`), after
    checking that field 'pipeline' is its JSON form."""
    from .. import config as cfgmod

    raw = _require(manifest, "config", dict, "", manifest_path)
    try:
        plan = cfgmod.from_dict(raw).plan()
    except (cfgmod.ConfigError, ValueError, TypeError) as e:
        raise _config_error(manifest_path, e) from None
    diff = _first_difference(manifest["pipeline"], plan.to_manifest(), "pipeline")
    if diff:
        field, what = diff
        raise ArtifactError(
            f"{manifest_path}: field '{field}' {what}; the pipeline must be the plan det6d-export "
            "derives from field 'config' (re-export instead of editing the manifest)"
        )
    return plan


def load_mlp_weights(manifest: Dict[str, Any]) -> Dict[str, np.ndarray]:
    """The arrays of the manifest's ``mlp_weights`` file (``{}`` when the artifact has none),
    checked: a readable ``.npz`` without pickles, every array float32 (or castable float),
    1- or 2-D and finite. Errors name the file and the array."""
    mw = manifest.get("mlp_weights")
    if mw is None:
        return {}
    file = Path(manifest["_dir"]) / mw["file"]
    try:
        with np.load(file, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile / numpy raise several types for a broken file
        raise ArtifactError(f"{file}: cannot read the MLP weights ({type(e).__name__}: {e})") from e
    for k, v in arrays.items():
        if v.dtype.kind != "f" or v.ndim not in (1, 2):
            raise ArtifactError(
                f"{file}: array '{k}': expected a 1-D or 2-D float32 array, got dtype {v.dtype} "
                f"shape {v.shape}"
            )
        hit = first_non_finite(v)
        if hit is not None:
            n, at, value = hit
            raise ArtifactError(
                f"{file}: array '{k}': expected finite values, got {n} NaN/Inf "
                f"(first at {at}: {value}); the file is corrupt or the model diverged"
            )
    return arrays


def check_graph_widths(manifest: Dict[str, Any], sessions: Dict[str, Any],
                       dense_widths: Optional[Dict[str, int]] = None) -> None:
    """The head's static output widths against the config: ``cls_logits`` has one column per class
    and ``reg_codes`` the box code's ``code_size`` (what the decoder reads). `sessions` maps graph
    names to objects with ``get_outputs()`` (onnxruntime sessions); `dense_widths` gives the widths
    of a head post stage that runs from ``mlp_weights.dense`` ({output name: columns})."""
    plan = manifest["_plan"]
    code, n_class = plan.box_code, len(plan.class_names)
    graph = plan.head.graphs.post
    want = {"cls_logits": n_class, "reg_codes": code.code_size}
    why = {
        "cls_logits": f"{n_class} class(es) in field 'config.CLASS_NAMES'",
        "reg_codes": (
            f"code_size {code.code_size} of field "
            "'config.MODEL.POINT_HEAD.TARGET_CONFIG.BOX_CODER_CONFIG' (angle_bin_num "
            f"{code.angle_bin_num}, pitch rule {code.pitch!r})"
        ),
    }
    got: Dict[str, int] = {}
    sess = sessions.get(graph)
    if sess is not None:
        where = str(Path(manifest["_dir"]) / manifest["graphs"][graph]["file"])
        for o in sess.get_outputs():
            if len(o.shape) == 2 and isinstance(o.shape[1], int):
                got[o.name] = o.shape[1]
    elif dense_widths:
        where = f"{manifest['_path']}: field 'mlp_weights.dense.{graph}'"
        got = dict(dense_widths)
    for name, cols in got.items():
        if name in want and cols != want[name]:
            raise ArtifactError(
                f"{where}: output '{name}' of graph '{graph}' has {cols} columns, "
                f"expected {want[name]} ({why[name]})"
            )


def load_manifest(artifact, *, verify_checksums: bool = True) -> Dict[str, Any]:
    """Read and validate ``<artifact>/manifest.json``; return it with ``_dir`` set to the folder,
    ``_path`` to the manifest file and ``_plan`` to the typed :class:`det6d_rt.config.Plan` of its
    config (what the runtime executes; field ``pipeline`` is checked to be its JSON form).

    `artifact` may be the directory or the manifest file itself. Checks the schema version, the
    presence and types of the fields the runtime reads, that every graph file exists, (by default)
    its sha256, the ``config`` with :mod:`det6d_rt.config`, that ``pipeline`` is the plan derived
    from it (``Plan.to_manifest``), and that the MLP weights are finite
    (:func:`load_mlp_weights`).
    """
    path = Path(artifact)
    if not path.exists():
        raise ArtifactError(f"{path}: artifact not found (expected a directory with {MANIFEST})")
    if path.is_dir():
        directory, manifest_path = path, path / MANIFEST
    else:
        directory, manifest_path = path.parent, path
        if _looks_like_checkpoint(path):
            raise ArtifactError(
                f"{path}: this is a PyTorch checkpoint, not a det6d_rt artifact; export it first: "
                f"det6d-export {path} (writes {path.with_suffix('.det6d')}/, which Detector reads)"
            )
    if not manifest_path.is_file():
        raise ArtifactError(f"{manifest_path}: artifact manifest not found")
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{manifest_path}: not valid JSON ({e})") from e
    except RecursionError:
        raise ArtifactError(
            f"{manifest_path}: not a det6d_rt manifest (JSON nested too deeply to read)"
        ) from None
    if not isinstance(manifest, dict):
        raise ArtifactError(
            f"{manifest_path}: expected a JSON object, got {type(manifest).__name__}"
        )
    fmt = manifest.get("format")
    if fmt != FORMAT:
        raise ArtifactError(f"{manifest_path}: field 'format' must be {FORMAT!r}, got {fmt!r}")
    version = _require(manifest, "schema_version", int, "", manifest_path)
    if version != SCHEMA_VERSION:
        raise ArtifactError(
            f"{manifest_path}: field 'schema_version' is {version}, this det6d_rt reads "
            f"schema {SCHEMA_VERSION}; re-export the checkpoint with this version's det6d-export"
        )
    _require(manifest, "package_version", str, "", manifest_path)
    _require(manifest, "pipeline", dict, "", manifest_path)
    graphs = _require(manifest, "graphs", dict, "", manifest_path)
    for name, g in graphs.items():
        where = f"graphs.{name}."
        file = _require(g, "file", str, where, manifest_path)
        role = _require(g, "role", str, where, manifest_path)
        if role not in GRAPH_ROLES:
            raise ArtifactError(
                f"{manifest_path}: field '{where}role' is {role!r}, expected one of {GRAPH_ROLES}"
            )
        _require(g, "inputs", list, where, manifest_path)
        _require(g, "outputs", list, where, manifest_path)
        digest = _require(g, "sha256", str, where, manifest_path)
        _check_file(directory, file, digest, where, "graph", manifest_path, verify_checksums)
    if "mlp_weights" in manifest:
        where = "mlp_weights."
        mw = _require(manifest, "mlp_weights", dict, "", manifest_path)
        file = _require(mw, "file", str, where, manifest_path)
        digest = _require(mw, "sha256", str, where, manifest_path)
        mlps = _require(mw, "mlps", dict, where, manifest_path)
        centre = mw.get("center_terms", [])
        if not isinstance(centre, list) or not all(isinstance(g, str) for g in centre):
            raise ArtifactError(
                f"{manifest_path}: field '{where}center_terms' must be a list of graph names"
            )
        for g, counts in mlps.items():
            if not isinstance(counts, list) or not all(
                isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in counts
            ):
                raise ArtifactError(
                    f"{manifest_path}: field '{where}mlps.{g}' must be a list of layer counts"
                )
        fused_only = mw.get("fused_only", [])
        if not isinstance(fused_only, list) or not all(isinstance(g, str) for g in fused_only):
            raise ArtifactError(
                f"{manifest_path}: field '{where}fused_only' must be a list of graph names"
            )
        for g in fused_only:
            if g not in mlps or g in graphs:
                raise ArtifactError(
                    f"{manifest_path}: field '{where}fused_only' lists '{g}', which must be in "
                    f"'{where}mlps' and not in 'graphs' (a fused-only graph has no ONNX file)"
                )
        dense = mw.get("dense", {})
        if not isinstance(dense, dict):
            raise ArtifactError(f"{manifest_path}: field '{where}dense' must be an object")
        for g, blocks in dense.items():
            if not isinstance(blocks, dict) or not blocks:
                raise ArtifactError(
                    f"{manifest_path}: field '{where}dense.{g}' must map block names to layers")
            for b, spec in blocks.items():
                n = spec.get("layers") if isinstance(spec, dict) else None
                split = spec.get("split", []) if isinstance(spec, dict) else None
                if (not isinstance(n, int) or isinstance(n, bool) or n < 1
                        or not isinstance(spec.get("relu_last"), bool)
                        or not isinstance(split, list)
                        or not all(isinstance(w, int) and w >= 1 for w in split)):
                    raise ArtifactError(
                        f"{manifest_path}: field '{where}dense.{g}.{b}' must be {{'layers': n >= 1, "
                        f"'relu_last': bool[, 'split': [widths]]}}, got {spec!r}")
        dense_only = mw.get("dense_only", [])
        if not isinstance(dense_only, list) or not all(isinstance(g, str) for g in dense_only):
            raise ArtifactError(
                f"{manifest_path}: field '{where}dense_only' must be a list of graph names")
        for g in dense_only:
            if g not in dense or g in graphs:
                raise ArtifactError(
                    f"{manifest_path}: field '{where}dense_only' lists '{g}', which must be in "
                    f"'{where}dense' and not in 'graphs' (a dense-only graph has no ONNX file)"
                )
        _check_file(directory, file, digest, where, "weights", manifest_path, verify_checksums)
    else:
        raise ArtifactError(
            f"{manifest_path}: field 'mlp_weights' is missing (the per-centre first-layer weights "
            "'<graph>.s<s>.wx' the runtime needs); re-export with this version's det6d-export"
        )
    plan = _check_pipeline(manifest, manifest_path)
    sa_graphs = [layer.graphs.mlp for layer in plan.layers]
    missing = [g for g in sa_graphs if g not in centre]
    if missing:
        raise ArtifactError(
            f"{manifest_path}: field 'mlp_weights.center_terms' must list every SA layer's MLP "
            f"graph {sa_graphs} (their per-centre terms c·W_x come from '<graph>.s<s>.wx'), "
            f"'{missing[0]}' is not listed"
        )
    manifest["_dir"] = str(directory)
    manifest["_path"] = str(manifest_path)
    manifest["_plan"] = plan
    load_mlp_weights(manifest)  # finite float arrays
    return manifest
