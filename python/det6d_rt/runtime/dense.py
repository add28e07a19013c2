"""The network's dense (per-point and per-centre) layers, run from the artifact's weights instead of
its ``sa0_pre`` / ``sa*_post`` / ``head_post`` graphs: layer 0's hoisted first-layer terms of the
input points; after each pool an SA layer's aggregation and confidence layers, then the next layer's
hoisted terms or (last layer) the vote layer and the head SA's hoisted terms; the head's shared, cls
and reg layers. Same outputs, by the same names, as the graphs (``det6d_export.graphs.build_pre`` /
``build_sa_post`` / ``build_head_post``), from the layers the exporter writes to
``mlp_weights.dense`` (``det6d_export.exporter.dense_weight_arrays``: ``"<graph>.<block>.l<l>.wt"``
(C_in, C_out) float32 and ``".b"``, every hidden layer ReLU'd, the last one per ``relu_last``).

Why a second way to run these layers: in the bf16 mode they are a third of the frame once the
per-neighbour MLPs run on AMX (1.3 GFLOP per KITTI frame in fp32 onnxruntime: 11 of 33 ms on the
2-core Xeon); the dense form of the bf16 op (``_ext.mlp_dense``, ``det6d/mlp.h``) runs them at
350-850 GFLOP/s. And a shipped (fused-only) artifact leaves these graphs out
(``mlp_weights.dense_only``) because the zoo's size limit leaves no room for their 1.5 M weights
twice; there every precision runs them here, fp32 in the dense form of the fp32 op (the graphs' arithmetic up to
summation order, like the fused MLP op against its graphs), int8 in that of the bf16 op where its kernel runs
(``Detector.DENSE_BF16_IN_INT8``: 1.5x faster on the Zen 5 EPYC, no AP lost) and of the fp32 op
elsewhere. numpy's own sgemm was tried for the fp32 form and left: its BLAS threads spin after each
call and took the two cores from the C++ ops (62 -> 105 ms).
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from .. import _ext
from .artifact import ArtifactError, scale_tensor

_F32 = np.float32


class DenseBlock:
    """A chain of dense layers: ``y = relu(x · wt_l + b_l)`` for every layer, the ReLU of the last
    one only when `relu_last` — the dense form of the fused MLP op (``_ext.mlp_dense``: fp32, or
    bf16 when `bf16`). A block with a ``split`` (the hoisted terms of several scales) is one chain
    whose last layer's columns the op writes as one contiguous array per scale (the graphs' Gemm
    + Split, without the copies; one call instead of one per scale, which cost ~0.2 ms more per
    frame in small calls)."""

    def __init__(self, layers, relu_last: bool, split: Optional[List[int]], bf16: bool,
                 fp32_prefix: int = 0, int8_scales=None):
        self.relu_last = relu_last
        self.split = list(split) if split else None
        self.in_width = int(layers[0][0].shape[0])
        self.out_width = int(layers[-1][0].shape[1])
        self.bf16 = bf16
        ws, bs = [w for w, _ in layers], [b for _, b in layers]
        # int8 (int8_scales: the calibrated input scale of each layer): the layers on quantised
        # rows; the fp32 prefix (hoisted terms' xyz) stays float32 there too
        if int8_scales is not None:
            self.packed = _ext.PackedMlpInt8(self.in_width, ws, bs, np.asarray(int8_scales, _F32),
                                             fp32_prefix=fp32_prefix)
        elif bf16:
            self.packed = _ext.PackedMlpBf16(self.in_width, ws, bs, fp32_prefix=fp32_prefix)
        else:
            self.packed = _ext.PackedMlp(self.in_width, ws, bs)

    def __call__(self, *x: np.ndarray) -> np.ndarray:
        """Rows x (M, C_in), or parts of them side by side (read in place, not concatenated) →
        (M, C_out); a split block: its first scale's output (see :meth:`parts`)."""
        return self.parts(*x)[0]

    def parts(self, *x: np.ndarray) -> List[np.ndarray]:
        """→ one (M, C_s) array per scale of the split (one array without)."""
        xs = [np.ascontiguousarray(a, _F32) for a in x]
        if self.split is None:
            return [_ext.mlp_dense(xs, self.packed, self.relu_last)]
        return _ext.mlp_dense(xs, self.packed, self.relu_last, self.split)


class DenseStage:
    """One graph's layers; ``run(feeds)`` → ``{output name: array}`` as the graph gives."""

    SA_BLOCKS = ("agg", "conf", "next", "vote", "head_pt")
    # the blocks the int8 mode may run on quantised rows: the wide layers on pooled features (the
    # aggregations, the head's shared layers) and the hoisted terms (next, head_pt: their features
    # quantised, their xyz channels an fp32 prefix) — ~97 % of the dense stages' FLOPs. The narrow
    # confidence, vote, cls and reg layers stay fp32 / bf16: little time, and in int8 they moved
    # the boxes (3D AP on sim-overpass -3.7 with them, benchmarks/README.md)
    INT8_BLOCKS = ("agg", "shared", "next", "head_pt")
    HEAD_BLOCKS = ("shared", "cls", "reg")
    PRE_BLOCKS = ("pre",)
    HOISTED = ("next", "head_pt")  # on [xyz, features]
    XYZ_PREFIX = 3  # a hoisted block's xyz channels: the fp32 prefix of its bf16 / int8 forms

    @staticmethod
    def int8_calibrated(plan) -> Dict[str, Tuple[str, ...]]:
        """{graph: blocks} that ``calibrate(dense_stages=True)`` quantises: those of INT8_BLOCKS
        whose outputs reach no sampler — the last SA layer's aggregation and head-point terms,
        the layer before it's next-layer terms (the last SA layer's MLP runs on them, after its
        sampling) and the head's shared layers. Their errors reach the boxes only; the earlier
        aggregations feed the next layers' S-FPS / F-FPS picks, where a small change moves the
        sampled points (with them in int8, 3D AP moved by up to -2.8 on the shipped model;
        without them by none beyond -0.33, benchmarks/README.md)."""
        out = {plan.layers[-1].graphs.post: ("agg", "head_pt"), plan.head.graphs.post: ("shared",)}
        if len(plan.layers) > 1:
            out[plan.layers[-2].graphs.post] = ("next",)
        return out

    def __init__(self, graph: str, entry: Dict[str, Any], arrays: Dict[str, np.ndarray],
                 n_scales: int, plan, bf16: bool, manifest_path: str,
                 int8: Optional[Dict[str, np.ndarray]] = None):
        self.graph = graph
        self.n_scales = n_scales
        self.head = "shared" in entry
        self.pre = "pre" in entry
        allowed = (self.HEAD_BLOCKS if self.head else self.PRE_BLOCKS if self.pre
                   else self.SA_BLOCKS)
        self.blocks: Dict[str, DenseBlock] = {}
        field = f"{manifest_path}: field 'mlp_weights.dense.{graph}"  # the quote closes per message
        for block, spec in entry.items():
            where = f"{field}.{block}'"
            if block not in allowed:
                raise ArtifactError(f"{where}: unknown block (expected one of {allowed})")
            layers = []
            for k in range(int(spec["layers"])):
                key = f"{graph}.{block}.l{k}"
                if f"{key}.wt" not in arrays or f"{key}.b" not in arrays:
                    raise ArtifactError(f"{where}: array '{key}.wt' or '{key}.b' is missing "
                                        "from the weights file")
                wt, b = arrays[f"{key}.wt"], arrays[f"{key}.b"]
                want = layers[-1][0].shape[1] if layers else wt.shape[0]
                if wt.ndim != 2 or wt.shape[0] != want or b.shape != (wt.shape[1],):
                    raise ArtifactError(
                        f"{where}: array '{key}.wt' {wt.shape} / '.b' {b.shape} do not "
                        f"chain (expected ({want}, C) and (C,))")
                layers.append((np.ascontiguousarray(wt, _F32), np.ascontiguousarray(b, _F32)))
            if not layers:
                raise ArtifactError(f"{where}: expected >= 1 layer")
            split = spec.get("split")
            if split is not None and sum(split) != layers[-1][0].shape[1]:
                raise ArtifactError(f"{where}: split widths {split} do not sum to the block's "
                                    f"{layers[-1][0].shape[1]} outputs")
            # Hoisted terms hold W_x·xyz (xyz up to ~70 m), from which the gather subtracts the
            # centre's W_x·c: bf16's 8-bit mantissa would leave errors of ~0.3 m in the local
            # difference the ball radii (0.2-4 m) measure (all-bf16 terms moved KITTI 000001's
            # kept boxes 114 -> 111). In the bf16 mode their xyz channels stay fp32 (the op's fp32
            # prefix) and only the feature channels are bf16; layer 0's terms (xyz + intensity:
            # nothing to gain) stay all fp32.
            hoisted = block in self.HOISTED
            sc = (int8 or {}).get(block)
            if sc is not None and (len(sc) != len(layers) or (hoisted and len(layers) != 1)):
                raise ArtifactError(f"{where}: {len(sc)} int8 scales for its {len(layers)} "
                                    "layers (one per layer; hoisted terms: one layer)")
            self.blocks[block] = DenseBlock(
                layers, bool(spec["relu_last"]), split, bf16 and block != "pre",
                fp32_prefix=self.XYZ_PREFIX if (bf16 or sc is not None) and hoisted else 0,
                int8_scales=sc)
        need = self.HEAD_BLOCKS if self.head else self.PRE_BLOCKS if self.pre else (
            ("vote", "head_pt") if "vote" in self.blocks else ("next",))
        missing = [b for b in need if b not in self.blocks]
        if missing:
            raise ArtifactError(f"{field}': block '{missing[0]}' is missing")
        self.vote_range = tuple(plan.vote.sample_range)
        self.vote_lim = np.asarray(plan.vote.max_translation, _F32)

    def output_names(self) -> List[str]:
        """The names :meth:`run` returns, in the graph's output order."""
        b = self.blocks

        def scales(role, block):
            return [scale_tensor(role, s) for s in range(len(b[block].split or [0]))]

        if self.head:
            return ["shared_features", "cls_logits", "reg_codes"]
        if self.pre:
            return scales("point_terms", "pre")
        names = ["features"] + (["conf_logits"] if "conf" in b else [])
        if "next" in b:
            names += scales("next_point_terms", "next")
        if "vote" in b:
            names += ["vote_offsets_raw", "vote_xyz"] + scales("head_point_terms", "head_pt")
        return names

    def run(self, feeds: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        b = self.blocks
        if self.pre:
            # "points": the network input, xyz and features side by side in one array (one part
            # reads faster than two in the op's direct row path of these 4-input layers)
            x = ([feeds["points"]] if "points" in feeds else
                 [feeds["xyz"]] + ([feeds["features"]] if "features" in feeds else []))
            return {scale_tensor("point_terms", s): p for s, p in enumerate(b["pre"].parts(*x))}
        pooled = [feeds[scale_tensor("pooled", s)] for s in range(self.n_scales)]
        if self.head:
            shared = b["shared"](*pooled)
            return {"shared_features": shared, "cls_logits": b["cls"](shared),
                    "reg_codes": b["reg"](shared)}
        if "agg" in b:
            x = b["agg"](*pooled)
        else:
            x = pooled[0] if len(pooled) == 1 else np.concatenate(pooled, axis=1)
        out = {"features": x}
        if "conf" in b:
            out["conf_logits"] = b["conf"](x).reshape(-1)
        xyz = feeds["xyz"]
        if "next" in b:
            for s, p in enumerate(b["next"].parts(xyz, x)):
                out[scale_tensor("next_point_terms", s)] = p
        if "vote" in b:
            lo, hi = self.vote_range
            off = b["vote"](x[lo:hi])
            out["vote_offsets_raw"] = off
            out["vote_xyz"] = xyz[lo:hi] + np.minimum(np.maximum(off, -self.vote_lim),
                                                      self.vote_lim)
            for s, p in enumerate(b["head_pt"].parts(xyz, x)):
                out[scale_tensor("head_point_terms", s)] = p
        return out


def load_dense_stages(manifest: Dict[str, Any], arrays: Dict[str, np.ndarray], graphs,
                     bf16: bool, int8: Optional[Dict[str, Dict[str, np.ndarray]]] = None
                     ) -> Dict[str, DenseStage]:
    """{graph: DenseStage} for the graphs in `graphs` that ``mlp_weights.dense`` describes;
    `int8`: {graph: {block: the int8 layers' input scales}} of the blocks the int8 mode runs so."""
    plan = manifest["_plan"]
    entries = manifest["mlp_weights"].get("dense", {})
    scales = {layer.graphs.post: len(layer.scales) for layer in plan.layers}
    scales[plan.layers[0].graphs.pre] = len(plan.layers[0].scales)
    scales[plan.head.graphs.post] = len(plan.head.scales)
    out = {}
    for g in graphs:
        if g in entries and g not in scales:
            raise ArtifactError(f"{manifest['_path']}: field 'mlp_weights.dense.{g}': not a graph "
                                f"this runtime runs from weights (expected one of {sorted(scales)})")
        if g in entries:
            out[g] = DenseStage(g, entries[g], arrays, scales[g], plan, bf16, manifest["_path"],
                                int8=(int8 or {}).get(g))
    return out
