"""Build the artifact's ONNX graphs directly from folded numpy weights (no torch in the graph path).

Every per-point MLP runs channels-last on rows ``(R, C)`` float32 with a dynamic row count: a folded
layer is ``Gemm(x, W'ᵀ, b')`` (+ ``Relu``). The first layer of each SA scale is *hoisted* (DESIGN.md
§7.3): for a neighbour j of centre c,

    W·[p_j − c; f_j] + b = (W_x p_j + W_f f_j + b) − W_x c,

so the graph that produces a layer's source points also emits ``point_terms = [p, f]·Wᵀ + b`` for
the next layer; the runtime forms the per-centre terms ``c·W_xᵀ`` for the sampled centres only
(``W_x`` from the artifact's ``mlp_weights``), the C++ grouping gathers ``point_terms[j] − c·W_xᵀ``
and the scale's ``*_mlp`` graph starts with the ReLU of those rows. Tensor names come from the
runtime's one table (:func:`det6d_rt.runtime.artifact.scale_tensor`).
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from det6d_rt.runtime.artifact import scale_tensor

from .checkpoint import Layer

F32 = TensorProto.FLOAT


class GraphBuilder:
    """Tiny helper: named float32 inputs with a dynamic first axis, initializers, nodes, outputs."""

    def __init__(self, name: str):
        self.name = name
        self.nodes: List[onnx.NodeProto] = []
        self.inits: List[onnx.TensorProto] = []
        self.inputs: List[onnx.ValueInfoProto] = []
        self.outputs: List[onnx.ValueInfoProto] = []
        self._n = 0

    def fresh(self, stem: str) -> str:
        self._n += 1
        return f"{stem}_{self._n}"

    def input(self, name: str, rows: str, cols: Optional[int]) -> str:
        shape = [rows] if cols is None else [rows, cols]
        self.inputs.append(helper.make_tensor_value_info(name, F32, shape))
        return name

    def output(self, value: str, name: str, rows: str, cols: Optional[int]) -> str:
        if value != name:
            self.nodes.append(helper.make_node("Identity", [value], [name]))
        shape = [rows] if cols is None else [rows, cols]
        self.outputs.append(helper.make_tensor_value_info(name, F32, shape))
        return name

    def const(self, array: np.ndarray, stem: str) -> str:
        name = self.fresh(stem)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(array), name))
        return name

    def op(self, op_type: str, inputs: Sequence[str], stem: str, n_out: int = 1, **attrs):
        outs = [self.fresh(stem) for _ in range(n_out)]
        self.nodes.append(helper.make_node(op_type, list(inputs), outs, **attrs))
        return outs[0] if n_out == 1 else outs

    def dense(
        self, x: str, weight: np.ndarray, bias: Optional[np.ndarray], relu: bool, stem: str
    ) -> str:
        """x (R, in) @ weight.T (+ bias) (+ ReLU); weight (out, in) float64 → float32."""
        w = self.const(weight.T.astype(np.float32), f"{stem}_w")
        ins = [x, w]
        if bias is not None:
            ins.append(self.const(bias.astype(np.float32), f"{stem}_b"))
        y = self.op("Gemm", ins, stem)
        return self.op("Relu", [y], f"{stem}_relu") if relu else y

    def mlp(self, x: str, layers: Sequence[Layer], stem: str) -> str:
        for k, layer in enumerate(layers):
            x = self.dense(x, layer.weight, layer.bias, layer.relu, f"{stem}_l{k}")
        return x

    def split_cols(self, x: str, widths: Sequence[int], stem: str) -> List[str]:
        if len(widths) == 1:
            return [x]
        sizes = self.const(np.asarray(widths, np.int64), f"{stem}_split")
        return list(self.op("Split", [x, sizes], stem, n_out=len(widths), axis=1))

    def build(self, opset: int) -> onnx.ModelProto:
        graph = helper.make_graph(self.nodes, self.name, self.inputs, self.outputs, self.inits)
        model = helper.make_model(
            graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="det6d-export"
        )
        model.ir_version = min(model.ir_version, 9)  # readable by onnxruntime >= 1.17
        onnx.checker.check_model(model, full_check=True)
        return model


def hoisted_terms(
    g: GraphBuilder,
    xyz: str,
    feats: Optional[str],
    firsts: Sequence[Layer],
    stem: str,
    role: str,
    rows: str,
) -> List[str]:
    """Emit the per-point terms of first layers `firsts`, one output per scale named by `role`
    (``point_terms`` / ``next_point_terms``) — one Gemm (weights concatenated along the output
    axis), then a Split."""
    widths = [l.weight.shape[0] for l in firsts]
    w_all = np.concatenate([l.weight for l in firsts], axis=0)  # (ΣC1, 3 + Cf)
    b_all = np.concatenate([l.bias for l in firsts], axis=0)
    x_in = xyz if feats is None else g.op("Concat", [xyz, feats], f"{stem}_in", axis=1)
    pt = g.dense(x_in, w_all, b_all, False, f"{stem}_pt")
    names = []
    for s, p in enumerate(g.split_cols(pt, widths, f"{stem}_pts")):
        names.append(g.output(p, scale_tensor(role, s), rows, widths[s]))
    return names


def build_pre(firsts: Sequence[Layer], feat_channels: int, opset: int) -> onnx.ModelProto:
    """Layer 0's hoisted first-layer terms of the input cloud: xyz (N, 3), features (N, Cf)."""
    g = GraphBuilder("sa0_pre")
    xyz = g.input("xyz", "N", 3)
    feats = g.input("features", "N", feat_channels) if feat_channels else None
    hoisted_terms(g, xyz, feats, firsts, "pre", "point_terms", "N")
    return g.build(opset)


def build_mlp(name: str, scales: Sequence[Sequence[Layer]], opset: int) -> onnx.ModelProto:
    """Per-scale MLPs on ragged rows: rows_s (T_s, C1_s) hoisted pre-activations → values_s (T_s,
    C_s)."""
    g = GraphBuilder(name)
    for s, layers in enumerate(scales):
        x = g.input(scale_tensor("rows", s), f"T{s}", layers[0].weight.shape[0])
        x = g.op("Relu", [x], f"s{s}_relu0")
        x = g.mlp(x, layers[1:], f"s{s}")
        g.output(x, scale_tensor("values", s), f"T{s}", layers[-1].weight.shape[0])
    return g.build(opset)


def build_sa_post(
    name: str,
    pooled_widths: Sequence[int],
    aggregation: Optional[Sequence[Layer]],
    confidence: Optional[Sequence[Layer]],
    next_firsts: Optional[Sequence[Layer]],
    vote: Optional[Tuple[Sequence[Layer], Tuple[int, int], Sequence[float]]],
    head_firsts: Optional[Sequence[Layer]],
    opset: int,
) -> onnx.ModelProto:
    """After the segment max of an SA layer: concat → aggregation → confidence; then the hoisted
    terms of the next layer (or, for the last layer, the vote layer and the head SA's hoisted
    terms)."""
    g = GraphBuilder(name)
    pooled = [g.input(scale_tensor("pooled", s), "M", c) for s, c in enumerate(pooled_widths)]
    xyz = g.input("xyz", "M", 3)
    x = pooled[0] if len(pooled) == 1 else g.op("Concat", pooled, "concat", axis=1)
    width = int(sum(pooled_widths))
    if aggregation:
        x = g.mlp(x, aggregation, "agg")
        width = aggregation[-1].weight.shape[0]
    g.output(x, "features", "M", width)
    if confidence:
        c = g.mlp(x, confidence, "conf")
        c = g.op("Flatten", [c], "conf_flat", axis=0)  # (1, M) → reshape to (M,)
        c = g.op("Reshape", [c, g.const(np.asarray([-1], np.int64), "shape")], "conf_vec")
        g.output(c, "conf_logits", "M", None)
    if next_firsts:
        hoisted_terms(g, xyz, x, next_firsts, "next", "next_point_terms", "M")
    if vote:
        layers, (a, b), max_t = vote
        starts = g.const(np.asarray([a], np.int64), "start")
        ends = g.const(np.asarray([b], np.int64), "end")
        axes = g.const(np.asarray([0], np.int64), "axes")
        cf = g.op("Slice", [x, starts, ends, axes], "cand_feat")
        cxyz = g.op("Slice", [xyz, starts, ends, axes], "cand_xyz")
        off = g.mlp(cf, layers, "vote")
        g.output(off, "vote_offsets_raw", "V", 3)
        lim = np.asarray(max_t, np.float32)
        off = g.op("Max", [off, g.const(-lim, "neg_lim")], "clamp_lo")
        off = g.op("Min", [off, g.const(lim, "lim")], "clamp_hi")
        vxyz = g.op("Add", [cxyz, off], "vote_xyz")
        g.output(vxyz, "vote_xyz", "V", 3)
        if head_firsts:
            # Head SA: sources = all M points of this layer, centres = the V vote points.
            widths = [l.weight.shape[0] for l in head_firsts]
            w_all = np.concatenate([l.weight for l in head_firsts], axis=0)
            b_all = np.concatenate([l.bias for l in head_firsts], axis=0)
            x_in = g.op("Concat", [xyz, x], "head_in", axis=1)
            pt = g.dense(x_in, w_all, b_all, False, "head_pt")
            for s, p in enumerate(g.split_cols(pt, widths, "head_pts")):
                g.output(p, scale_tensor("head_point_terms", s), "M", widths[s])
    return g.build(opset)


def build_head_pre(head_firsts: Sequence[Layer], opset: int) -> onnx.ModelProto:
    """The head SA's per-centre hoisted terms ``vote_xyz · W_xᵀ`` (V, C1_s); a separate graph so
    that the vote points can be replaced (layer-by-layer checks) without re-running the backbone."""
    g = GraphBuilder("head_pre")
    vxyz = g.input("vote_xyz", "V", 3)
    widths = [l.weight.shape[0] for l in head_firsts]
    w_all = np.concatenate([l.weight for l in head_firsts], axis=0)
    ct = g.dense(vxyz, w_all[:, :3], None, False, "head_ct")
    for s, c in enumerate(g.split_cols(ct, widths, "head_cts")):
        g.output(c, scale_tensor("center_terms", s), "V", widths[s])
    return g.build(opset)


def build_head_post(
    pooled_widths: Sequence[int],
    shared: Sequence[Layer],
    cls: Sequence[Layer],
    reg: Sequence[Layer],
    opset: int,
) -> onnx.ModelProto:
    g = GraphBuilder("head_post")
    pooled = [g.input(scale_tensor("pooled", s), "V", c) for s, c in enumerate(pooled_widths)]
    x = pooled[0] if len(pooled) == 1 else g.op("Concat", pooled, "concat", axis=1)
    x = g.mlp(x, shared, "shared")
    g.output(x, "shared_features", "V", shared[-1].weight.shape[0])
    g.output(g.mlp(x, cls, "cls"), "cls_logits", "V", cls[-1].weight.shape[0])
    g.output(g.mlp(x, reg, "reg"), "reg_codes", "V", reg[-1].weight.shape[0])
    return g.build(opset)


def io_names(model: onnx.ModelProto) -> Dict[str, List[str]]:
    return {
        "inputs": [i.name for i in model.graph.input],
        "outputs": [o.name for o in model.graph.output],
    }
