"""Checkpoint + config → artifact directory (graphs + manifest.json)."""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np
import onnx

from det6d_rt.config import Det6DConfig, Plan
from det6d_rt.runtime.artifact import FORMAT, MANIFEST, SCHEMA_VERSION, sha256_file

from . import graphs as G
from .checkpoint import Checkpoint, Layer, fold_sequential, load_checkpoint, sequential_exists
from .plan import load_config
from .random_checkpoint import RANDOM_VERSION

DEFAULT_OPSET = 17

_BB = "backbone_3d.SA_modules"
_PH = "point_head"


def _check_widths(name: str, layers: List[Layer], in_width: int, widths: List[int]) -> None:
    got = [l.weight.shape[0] for l in layers]
    if layers[0].weight.shape[1] != in_width or (widths and got != list(widths)):
        raise ValueError(
            f"checkpoint '{name}': layer widths {[tuple(l.weight.shape) for l in layers]} do not "
            "match "
            f"the config (input {in_width}, outputs {list(widths)})"
        )


def fold_all(ckpt: Checkpoint, cfg: Det6DConfig, plan: Plan) -> Dict[str, Any]:
    """Every MLP of the network, BN folded (float64)."""
    st = ckpt.state
    sa_cfg = cfg.sa
    folded: Dict[str, Any] = {"sa": []}
    in_feat = plan.feature_channels
    for i, layer in enumerate(plan.layers):
        scales = []
        for s in range(len(layer.scales)):
            name = f"{_BB}.{i}.mlps.{s}"
            ls = fold_sequential(st, name, relu_last=True)
            _check_widths(name, ls, 3 + in_feat, sa_cfg.mlps[i][s])
            scales.append(ls)
        pooled = sum(ls[-1].weight.shape[0] for ls in scales)
        agg = None
        if sequential_exists(st, f"{_BB}.{i}.aggregation_mlp"):
            agg = fold_sequential(st, f"{_BB}.{i}.aggregation_mlp", relu_last=True)
            _check_widths(f"{_BB}.{i}.aggregation_mlp", agg, pooled, sa_cfg.aggregation_mlps[i])
        conf = None
        if layer.confidence:
            conf = fold_sequential(st, f"{_BB}.{i}.confidence_mlp", relu_last=False)
        folded["sa"].append({"scales": scales, "agg": agg, "conf": conf})
        in_feat = agg[-1].weight.shape[0] if agg else pooled
    folded["vote"] = fold_sequential(st, f"{_PH}.vote_layers", relu_last=False)
    folded["head"] = [
        fold_sequential(st, f"{_PH}.SA_module.mlps.{s}", relu_last=True)
        for s in range(len(plan.head.scales))
    ]
    folded["shared"] = fold_sequential(st, f"{_PH}.shared_fc_layer", relu_last=True)
    folded["cls"] = fold_sequential(st, f"{_PH}.cls_layers", relu_last=False)
    folded["reg"] = fold_sequential(st, f"{_PH}.reg_layers", relu_last=False)
    # the outputs the decoder reads: one logit per class, the box code's columns
    widths = cfg.head_channels()
    for key, prefix in (("cls", "cls_layers"), ("reg", "reg_layers")):
        ls = folded[key]
        _check_widths(f"{_PH}.{prefix}", ls, ls[0].weight.shape[1], list(widths[key][1:]))
    return folded


# The artifact is fp32. The reduced-precision mode is the runtime's (Detector(precision="int8"):
# the fused C++ op on quantised rows, calibrated by det6d-rt calibrate); the former onnxruntime
# dynamic-int8 head ("int8-head") ran that head in 55 ms where the fused int8 op takes 34 (shipped
# model, KITTI 000001, 2-core EPYC) and is gone.
PRECISIONS = ("fp32",)


def build_graphs(folded: Dict[str, Any], plan: Plan, opset: int) -> Dict[str, Any]:
    """name → (role, onnx.ModelProto)."""
    out: Dict[str, Any] = {}
    sa = folded["sa"]
    # the per-centre terms c·W_xᵀ come from mlp_weights (".wx"), for the sampled centres only
    first = [ls[0] for ls in sa[0]["scales"]]
    out[plan.layers[0].graphs.pre] = ("sa_pre", G.build_pre(first, plan.feature_channels, opset))
    head_firsts = [ls[0] for ls in folded["head"]]
    for i, (layer, names) in enumerate(zip(sa, plan.layers)):
        out[names.graphs.mlp] = ("sa_mlp", G.build_mlp(names.graphs.mlp, layer["scales"], opset))
        last = i == len(sa) - 1
        widths = [ls[-1].weight.shape[0] for ls in layer["scales"]]
        vote = (folded["vote"], tuple(plan.vote.sample_range), list(plan.vote.max_translation))
        out[names.graphs.post] = (
            "sa_post",
            G.build_sa_post(
                names.graphs.post,
                widths,
                layer["agg"],
                layer["conf"],
                None if last else [ls[0] for ls in sa[i + 1]["scales"]],
                vote if last else None,
                head_firsts if last else None,
                opset,
            ),
        )
    hg = plan.head.graphs
    out[hg.pre] = ("head_pre", G.build_head_pre(head_firsts, opset))
    out[hg.mlp] = (
        "head_mlp",
        G.build_mlp(hg.mlp, folded["head"], opset),
    )
    out[hg.post] = (
        "head_post",
        G.build_head_post(
            [ls[-1].weight.shape[0] for ls in folded["head"]],
            folded["shared"],
            folded["cls"],
            folded["reg"],
            opset,
        ),
    )
    return out


WEIGHTS_FILE = "mlp_weights.npz"


def mlp_weight_arrays(folded: Dict[str, Any], plan: Plan):
    """The per-neighbour MLP layers after the hoisted one, for the runtime's fused C++ op.

    Returns ``({"<graph>.s<s>.l<l>.wt": (C_in, C_out) float32, ".b": (C_out,) float32,
    "<graph>.s<s>.wx": (3, C1) float32}, {graph: [layers per scale]}, [graphs with .wx])``: the
    layers for every ``sa*_mlp`` / ``head_mlp`` graph whose layers all end in a ReLU (the op's
    contract), and for every SA layer the first layer's xyz weights (its centre terms); the float32
    values are the same roundings the ONNX Gemms hold.
    """
    arrays: Dict[str, np.ndarray] = {}
    index: Dict[str, List[int]] = {}
    groups = [(layer.graphs.mlp, f["scales"]) for layer, f in zip(plan.layers, folded["sa"])]
    groups.append((plan.head.graphs.mlp, folded["head"]))
    centre: List[str] = []
    for graph, scales in groups[: len(plan.layers)]:
        # first layer's xyz columns W_x, transposed (3, C1): the runtime's per-centre terms
        for s, ls in enumerate(scales):
            wx = ls[0].weight[:, :3].T.astype(np.float32)
            arrays[f"{graph}.s{s}.wx"] = np.ascontiguousarray(wx)
        centre.append(graph)
    for graph, scales in groups:
        if not all(l.relu for ls in scales for l in ls):
            continue
        for s, ls in enumerate(scales):
            for l, layer in enumerate(ls[1:]):
                wt = np.ascontiguousarray(layer.weight.T.astype(np.float32))
                arrays[f"{graph}.s{s}.l{l}.wt"] = wt
                arrays[f"{graph}.s{s}.l{l}.b"] = layer.bias.astype(np.float32)
        index[graph] = [len(ls) - 1 for ls in scales]
    return arrays, index, centre


def _concat_firsts(firsts) -> Tuple[Layer, List[int]]:
    """The first layers of several scales as one layer over the same input (the graphs' one Gemm
    + Split): weights stacked along the output axis, no ReLU (hoisted pre-activations)."""
    widths = [int(l.weight.shape[0]) for l in firsts]
    w = np.concatenate([l.weight for l in firsts], axis=0)
    b = np.concatenate([l.bias for l in firsts], axis=0)
    return Layer(w, b, False), widths


def dense_weight_arrays(folded: Dict[str, Any], plan: Plan):
    """The dense layers of the ``sa0_pre`` graph and of every ``sa*_post`` / ``head_post`` graph,
    block by block, for the runtime's own dense stages (``det6d_rt.runtime.dense``, in the dense
    form of the fused op: in every mode for a fused-only artifact, which leaves these graphs out;
    the bf16 mode runs them so in any artifact).

    Blocks, in the order the graphs apply them (``graphs.build_pre`` / ``build_sa_post`` /
    ``build_head_post``): ``sa0_pre``: ``pre`` (layer 0's hoisted first layers on [xyz, features],
    split per scale); SA layer post: ``agg`` (on the concatenated pooled scales), ``conf`` (on its
    output), ``next`` (the next layer's hoisted first layers on [xyz, features], split per scale)
    or, for the last
    layer, ``vote`` (on the vote candidates' features) and ``head_pt`` (the head SA's hoisted first
    layers, split per scale); head post: ``shared``, then ``cls`` and ``reg`` on its output.
    Returns ``(arrays {"<graph>.<block>.l<l>.wt": (C_in, C_out), ".b": (C_out,)}, index {graph:
    {block: {"layers": n, "relu_last": bool, "split": [widths]?}}})``; a graph with a block whose
    hidden layers are not all ReLU'd (not the dense form's contract) is left out (it runs in
    onnxruntime).
    """
    arrays: Dict[str, np.ndarray] = {}
    index: Dict[str, Dict[str, Any]] = {}
    sa = folded["sa"]
    first, widths = _concat_firsts([ls[0] for ls in sa[0]["scales"]])
    stages = [(plan.layers[0].graphs.pre, [("pre", [first], widths)])]
    for i, (layer, names) in enumerate(zip(sa, plan.layers)):
        blocks: List[Tuple[str, List[Layer], Optional[List[int]]]] = []
        if layer["agg"]:
            blocks.append(("agg", layer["agg"], None))
        if layer["conf"]:
            blocks.append(("conf", layer["conf"], None))
        if i < len(sa) - 1:
            first, widths = _concat_firsts([ls[0] for ls in sa[i + 1]["scales"]])
            blocks.append(("next", [first], widths))
        else:
            blocks.append(("vote", folded["vote"], None))
            first, widths = _concat_firsts([ls[0] for ls in folded["head"]])
            blocks.append(("head_pt", [first], widths))
        stages.append((names.graphs.post, blocks))
    stages.append((plan.head.graphs.post, [("shared", folded["shared"], None),
                                          ("cls", folded["cls"], None),
                                          ("reg", folded["reg"], None)]))
    for graph, blocks in stages:
        if not all(all(l.relu for l in ls[:-1]) for _, ls, _ in blocks):
            continue
        entry: Dict[str, Any] = {}
        for block, ls, widths in blocks:
            for k, layer in enumerate(ls):
                arrays[f"{graph}.{block}.l{k}.wt"] = np.ascontiguousarray(
                    layer.weight.T.astype(np.float32))
                arrays[f"{graph}.{block}.l{k}.b"] = layer.bias.astype(np.float32)
            entry[block] = {"layers": len(ls), "relu_last": bool(ls[-1].relu)}
            if widths is not None:
                entry[block]["split"] = widths
        index[graph] = entry
    return arrays, index


def padded_flops(plan: Plan, folded: Dict[str, Any]) -> Dict[str, float]:
    """FLOPs of the MLPs as the official model runs them (padded groups), for the benchmark
    report."""
    total = 0.0
    for layer, f in zip(plan.layers, folded["sa"]):
        m = sum(s.count for s in layer.samplers)
        for sc, ls in zip(layer.scales, f["scales"]):
            total += 2.0 * m * sc.k * sum(l.weight.size for l in ls)
        for ls in (f["agg"] or []), (f["conf"] or []):
            total += 2.0 * m * sum(l.weight.size for l in ls)
    v = plan.vote.sample_range[1] - plan.vote.sample_range[0]
    for sc, ls in zip(plan.head.scales, folded["head"]):
        total += 2.0 * v * sc.k * sum(l.weight.size for l in ls)
    for key in ("vote", "shared", "cls", "reg"):
        total += 2.0 * v * sum(l.weight.size for l in folded[key])
    return {"padded_mlp_flops": total}


class VerificationFailed(RuntimeError):
    """Verification of a freshly written artifact failed (or could not run); nothing was kept."""


def _is_artifact_or_empty(path: Path) -> bool:
    if not path.is_dir():
        return False
    entries = list(path.iterdir())
    if not entries:
        return True
    from det6d_rt.runtime.artifact import FORMAT

    try:
        man = json.loads((path / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(man, dict) and man.get("format") == FORMAT


def check_out_dir(out: Path) -> None:
    """`out` may be replaced: absent, an empty folder or an earlier artifact (ValueError if not)."""
    if out.exists() and not _is_artifact_or_empty(out):
        raise ValueError(
            f"{out}: exists and is not a det6d_rt artifact (no {MANIFEST} of format "
            f"{FORMAT!r}); choose another output folder with -o (nothing is overwritten)"
        )


def _move_into_place(tmp: Path, out: Path) -> None:
    """Replace `out` by `tmp` (same parent folder, so both renames stay on one file system)."""
    old = None
    if out.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        os.rmdir(old)
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _check_shapes(ckpt, cfg: Det6DConfig, cfg_source: str) -> None:
    """Every tensor of the checkpoint has the shape the config's model has (the same rule as
    ``det6d_rt.model.load_model``: only the ``global_step`` counter may be missing), so a wrong
    width is reported with its key instead of surfacing later as a numpy broadcast error."""
    from det6d_rt.model import Det6DModel

    model = Det6DModel(cfg)
    want = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    have = {k: tuple(np.shape(v)) for k, v in ckpt.state.items()}
    where = f"{ckpt.path} (config: {cfg_source})"
    missing = sorted(set(want) - set(have) - {"global_step"})
    if missing:
        raise ValueError(f"{where}: checkpoint tensor '{missing[0]}' is missing "
                         f"({len(missing)} missing in all)")
    extra = sorted(set(have) - set(want))
    if extra:
        raise ValueError(f"{where}: checkpoint tensor '{extra[0]}' is not in the model "
                         f"({len(extra)} unexpected in all)")
    for k in want:  # network order: the first layer that disagrees
        if k in have and have[k] != want[k]:
            raise ValueError(f"{where}: checkpoint tensor '{k}' has shape {have[k]}, the config's "
                             f"model expects {want[k]}")


def export_artifact(
    checkpoint,
    config: Optional[Path] = None,
    out: Optional[Path] = None,
    opset: int = DEFAULT_OPSET,
    log: Callable[[str], None] = print,
    precision: str = "fp32",
    verify: Optional[Callable[[Path], bool]] = None,
    mlp_graphs: bool = True,
) -> Path:
    """Write the artifact; return its directory.

    mlp_graphs: False writes a *fused-only* artifact: the per-neighbour MLP graphs whose layers are
    in ``mlp_weights`` (those the runtime's fused C++ op runs) are left out — they hold the same
    weights a second time — and listed in
    ``mlp_weights.fused_only``; the runtime then runs them in the fused op on every CPU (its
    portable kernel where there is no AVX2) and refuses ``fused_mlp="none"``. The ``sa0_pre`` and
    post graphs (``sa*_post``, ``head_post``) are left out the same way
    (``mlp_weights.dense_only``; their layers are in ``mlp_weights.dense``, run by
    ``det6d_rt.runtime.dense``). For shipping: the default model's artifact is 10.5 MB so, 21 MB
    with every graph (mlp_weights holds all MLP and dense layers in either form).

    precision: ``"fp32"``, the only one (exact up to float summation order): the reduced-precision
    mode is the runtime's (``det6d-rt calibrate`` + ``Detector(precision="int8")``).

    Nothing half-made is ever left at `out`: the weights are checked (finite, variances >= 0, no
    float32 overflow after folding) before anything is written; the files go to a temporary folder
    beside `out`, `verify(folder)` (when given) runs on it, and only when it returns True is the
    folder moved to `out` (replacing an earlier artifact there). A False or an exception from
    `verify` removes the folder and raises :class:`VerificationFailed`.
    """
    if precision not in PRECISIONS:
        raise ValueError(
            f"precision: expected one of {PRECISIONS}, got {precision!r}: int8 runs in the runtime "
            "(det6d-rt calibrate ARTIFACT DATA, then Detector(..., precision='int8'))")
    checkpoint = Path(checkpoint)
    out = Path(out) if out is not None else checkpoint.with_name(checkpoint.stem + ".det6d")
    check_out_dir(out)
    log(f"[1/4] reading {checkpoint}")
    ckpt = load_checkpoint(checkpoint)
    cfg, cfg_source = load_config(config, ckpt)
    log(f"      config: {cfg_source}")
    _check_shapes(ckpt, cfg, cfg_source)
    plan = cfg.plan()
    if plan.box_coder.use_mean_size:
        raise ValueError(
            "config: BOX_CODER_CONFIG.use_mean_size=True is not supported by the runtime"
        )
    log(
        "[2/4] folding BatchNorm (eps 1e-5) into "
        f"{sum(1 for k in ckpt.state if k.endswith('running_mean'))}"
        " convs"
    )
    folded = fold_all(ckpt, cfg, plan)  # refuses non-finite weights / negative variances
    log(f"[3/4] building ONNX graphs (opset {opset})")
    models = build_graphs(folded, plan, opset)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=out.parent))
    try:
        _write(tmp, models, folded, plan, cfg, cfg_source, ckpt, checkpoint, opset, precision, log,
               mlp_graphs)
        if verify is not None:
            try:
                ok = verify(tmp)
            except Exception as e:  # any failure inside verification means: do not ship it
                raise VerificationFailed(
                    f"verification could not run ({type(e).__name__}: {e}); nothing was written "
                    f"to {out}"
                ) from e
            if not ok:
                raise VerificationFailed(
                    f"verification failed (differences above tolerance, see above); nothing was "
                    f"written to {out}"
                )
        _move_into_place(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    log(f"      artifact in place: {out}")
    return out


def _write(out, models, folded, plan, cfg, cfg_source, ckpt, checkpoint, opset, precision, log,
           mlp_graphs=True):
    import det6d_rt

    graphs: Dict[str, Any] = {}
    arrays, index, centre = mlp_weight_arrays(folded, plan)
    dense_arrays, dense_index = dense_weight_arrays(folded, plan)
    arrays.update(dense_arrays)
    # fused-only: the graphs whose weights mlp_weights holds are not written a second time — the
    # per-neighbour MLPs (the fused op runs them), layer 0's hoisted terms and the post stages
    # (runtime/dense.py)
    fused_only = [] if mlp_graphs else [n for n, (role, _) in models.items()
                                        if role in ("sa_mlp", "head_mlp") and n in index]
    dense_only = [] if mlp_graphs else [n for n, (role, _) in models.items()
                                       if role in ("sa_pre", "sa_post", "head_post")
                                       and n in dense_index]
    for name, (role, model) in models.items():
        if name in fused_only or name in dense_only:
            continue
        file = f"{name}.onnx"
        onnx.save(model, str(out / file))
        graphs[name] = {
            "file": file,
            "role": role,
            **G.io_names(model),
            "sha256": sha256_file(out / file),
        }
    np.savez(out / WEIGHTS_FILE, **arrays)
    weights = {
        "file": WEIGHTS_FILE,
        "sha256": sha256_file(out / WEIGHTS_FILE),
        "mlps": index,
        "center_terms": centre,
        "dense": dense_index,
    }
    if fused_only:
        weights["fused_only"] = fused_only
    if dense_only:
        weights["dense_only"] = dense_only
    n_params = int(
        sum(
            v.size
            for k, v in ckpt.state.items()
            if not k.endswith("num_batches_tracked") and k != "global_step"
        )
    )
    manifest = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "package_version": det6d_rt.__version__,
        "created": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "source": {
            "checkpoint": checkpoint.name,
            "sha256": sha256_file(checkpoint),
            "config": cfg_source,
            "checkpoint_meta": ckpt.meta,
            "num_state_values": n_params,
            "random_weights": ckpt.meta.get("version") == RANDOM_VERSION,
        },
        "opset": opset,
        "bn_folded": True,
        "precision": precision,
        "first_layer_hoisted": True,
        "stats": padded_flops(plan, folded),
        "config": _jsonable(cfg.to_dict()),
        "pipeline": plan.to_manifest(),
        "graphs": graphs,
    }
    manifest["mlp_weights"] = weights
    (out / MANIFEST).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
    log(f"[4/4] wrote {len(graphs)} graphs + {WEIGHTS_FILE} + {MANIFEST} to {out}")


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.generic,)):
        return obj.item()
    return obj
