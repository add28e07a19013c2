"""Verify an artifact: (1) every graph against the *unfolded* checkpoint in float64 numpy; (2) the
whole runtime against the PyTorch model (``det6d_rt.model``) on a sample cloud, stage by stage.

Prints one line per check with the max abs / max rel difference (rel = abs diff / max |reference|)
and returns False when any check exceeds its tolerance.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np

from det6d_rt.data.synthetic import synthetic_scene  # noqa: F401  (re-exported for callers)

from .checkpoint import BN_EPS, load_checkpoint

# Float tolerances (relative to the largest reference magnitude of the tensor): fp32 summation order
# and BN folding move values by ~1e-6 relative per graph (case_a README, "Numerical robustness").
# The stage-by-stage check chains the runtime's own outputs through the network, so its noise
# grows with depth and with the trained weights' range: on the shipped-model run's iteration 4 600
# (synthetic scene) two fp32 torch formulations of the same model (ragged vs padded grouping)
# differ by 5.5e-5 at head_sa_features and the runtime (BN folded) by 1.1e-4 (2 400: 3.0e-5 and
# < 1e-4); 3e-4 leaves a margin over that noise, still ~2500 float32 ulps of the largest value.
GRAPH_RTOL = 1e-4
STAGE_RTOL = 3e-4
BOX_ATOL = 1e-3
SCORE_ATOL = 1e-4


def _raw_sequential(state, prefix: str, x: np.ndarray, relu_last: bool) -> np.ndarray:
    """Unfolded float64 forward of an nn.Sequential (conv → BN → ReLU ...) on rows x (R, C)."""
    import re

    pat = re.compile(re.escape(prefix) + r"\.(\d+)\.weight$")
    idx = sorted(int(m.group(1)) for k in state if (m := pat.match(k)))
    convs = [i for i in idx if state[f"{prefix}.{i}.weight"].ndim >= 2]
    for n, i in enumerate(convs):
        w = state[f"{prefix}.{i}.weight"]
        x = x @ w.reshape(w.shape[0], w.shape[1]).T
        if f"{prefix}.{i}.bias" in state:
            x = x + state[f"{prefix}.{i}.bias"]
        bn = f"{prefix}.{i + 1}"
        if f"{bn}.running_mean" in state:
            x = (x - state[f"{bn}.running_mean"]) / np.sqrt(state[f"{bn}.running_var"] + BN_EPS)
            x = x * state[f"{bn}.weight"] + state[f"{bn}.bias"]
        if n < len(convs) - 1 or relu_last:
            x = np.maximum(x, 0)
    return x


def _first_layer_bn(state, prefix: str, x: np.ndarray) -> np.ndarray:
    """float32 rows of the first conv + BN of a per-scale MLP `prefix` (no ReLU): what a `*_mlp`
    graph receives from the hoisted grouping."""
    w0 = state[f"{prefix}.0.weight"]
    pre = x @ w0.reshape(w0.shape[0], -1).T
    bn = f"{prefix}.1"
    scale = state[f"{bn}.weight"] / np.sqrt(state[f"{bn}.running_var"] + BN_EPS)
    return ((pre - state[f"{bn}.running_mean"]) * scale + state[f"{bn}.bias"]).astype(np.float32)


def _diff(a, r) -> Tuple[float, float]:
    a = np.asarray(a, np.float64)
    r = np.asarray(r, np.float64)
    if a.size == 0:
        return 0.0, 0.0
    d = float(np.abs(a - r).max())
    return d, d / max(float(np.abs(r).max()), 1e-12)


class _WeightsMLP:
    """A fused-only MLP graph (no ONNX file) computed from the artifact's ``mlp_weights`` arrays in
    float64 numpy, in the graph's place: ReLU of the hoisted first layer, then each stored layer
    with its ReLU. So verification still checks those weights against the unfolded checkpoint
    (the fused C++ kernel itself is tested against a numpy reference in test_runtime_mlp)."""

    def __init__(self, graph: str, layers_per_scale, arrays):
        self.graph, self.layers, self.arrays = graph, layers_per_scale, arrays

    def run(self, _names, feeds):
        from det6d_rt.runtime.artifact import scale_tensor

        out = []
        for s, n in enumerate(self.layers):
            h = np.maximum(np.asarray(feeds[scale_tensor("rows", s)], np.float64), 0.0)
            for l in range(n):
                key = f"{self.graph}.s{s}.l{l}"
                h = np.maximum(h @ self.arrays[f"{key}.wt"].astype(np.float64)
                               + self.arrays[f"{key}.b"], 0.0)
            out.append(h)
        return out


class _DenseSession:
    """A post-only graph (no ONNX file) in the graph's place: the runtime's fp32 post stage
    (``det6d_rt.runtime.dense``) on the artifact's ``mlp_weights.dense`` arrays, behind the two
    session calls check_graphs makes — so verification checks those weights against the unfolded
    checkpoint as it checks the graphs' (the bf16 dense kernel itself is tested in
    tests/test_mlp_bf16.py)."""

    class _Out:
        def __init__(self, name):
            self.name = name

    def __init__(self, stage, names):
        self.stage, self.names = stage, names

    def get_outputs(self):
        return [self._Out(n) for n in self.names]

    def run(self, _names, feeds):
        out = self.stage.run(feeds)
        return [out[n] for n in self.names]


def check_graphs(
    artifact: Path,
    checkpoint: Path,
    log: Callable[[str], None] = print,
    rows: int = 257,
    seed: int = 0,
) -> List[Tuple[str, float, float, bool]]:
    """Each exported MLP vs the unfolded checkpoint on random rows; returns (name, abs, rel, ok)."""
    import onnxruntime as ort

    from det6d_rt.runtime.artifact import load_manifest, scale_tensor

    man = load_manifest(artifact)
    plan = man["_plan"]  # the typed plan of the artifact's config
    st = load_checkpoint(checkpoint).state
    rng = np.random.default_rng(seed)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.log_severity_level = 3
    sess = {
        n: ort.InferenceSession(
            str(Path(artifact) / g["file"]), so, providers=["CPUExecutionProvider"]
        )
        for n, g in man["graphs"].items()
    }
    from det6d_rt.runtime.artifact import load_mlp_weights

    arrays = load_mlp_weights(man)
    for g in man["mlp_weights"].get("fused_only", []):
        sess[g] = _WeightsMLP(g, man["mlp_weights"]["mlps"][g], arrays)
    from det6d_rt.runtime.dense import load_dense_stages

    dense_only = man["mlp_weights"].get("dense_only", [])
    for g, stage in load_dense_stages(man, arrays, dense_only, bf16=False).items():
        sess[g] = _DenseSession(stage, stage.output_names())
    results = []

    def record(name, got, want):
        a, r = _diff(got, want)
        ok = r <= GRAPH_RTOL
        results.append((name, a, r, ok))
        log(f"  {'ok  ' if ok else 'FAIL'} {name:<34s} max abs {a:.2e}  max rel {r:.2e}")

    bb = "backbone_3d.SA_modules"
    src_feat = plan.feature_channels
    for i, layer in enumerate(plan.layers):
        n_sc = len(layer.scales)
        # Inputs of the scale MLPs: rows [p − c; f] through the raw first layer = hoisted
        # pre-activation.
        feeds, want = {}, []
        for s in range(n_sc):
            x = rng.normal(size=(rows, 3 + src_feat))
            x[:, 3:] = np.abs(x[:, 3:])  # features are post-ReLU (or intensity >= 0)
            feeds[scale_tensor("rows", s)] = _first_layer_bn(st, f"{bb}.{i}.mlps.{s}", x)
            want.append(_raw_sequential(st, f"{bb}.{i}.mlps.{s}", x, True))
        got = sess[layer.graphs.mlp].run(None, feeds)
        for s in range(n_sc):
            record(f"{layer.graphs.mlp}.{scale_tensor('values', s)}", got[s], want[s])
        # post graph: aggregation / confidence
        widths = [w.shape[1] for w in want]
        m = 129
        pooled = [np.abs(rng.normal(size=(m, c))) for c in widths]
        xyz = rng.normal(size=(m, 3)) * 10
        names = sess[layer.graphs.post].get_outputs()
        feeds = {scale_tensor("pooled", s): p.astype(np.float32) for s, p in enumerate(pooled)}
        feeds["xyz"] = xyz.astype(np.float32)
        if "vote_offsets_raw" in [o.name for o in names]:
            lo, hi = plan.vote.sample_range
            if m < hi:
                pooled = [np.abs(rng.normal(size=(hi + 3, c))) for c in widths]
                xyz = rng.normal(size=(hi + 3, 3)) * 10
                feeds = {
                    scale_tensor("pooled", s): p.astype(np.float32) for s, p in enumerate(pooled)
                }
                feeds["xyz"] = xyz.astype(np.float32)
        out = dict(zip([o.name for o in names], sess[layer.graphs.post].run(None, feeds)))
        cat = np.concatenate(pooled, axis=1)
        feats = (
            _raw_sequential(st, f"{bb}.{i}.aggregation_mlp", cat, True)
            if any(k.startswith(f"{bb}.{i}.aggregation_mlp.") for k in st)
            else cat
        )
        record(f"sa{i}_post.features", out["features"], feats)
        if "conf_logits" in out:
            record(
                f"sa{i}_post.conf_logits",
                out["conf_logits"],
                _raw_sequential(st, f"{bb}.{i}.confidence_mlp", feats, False)[:, 0],
            )
        if "vote_offsets_raw" in out:
            lo, hi = plan.vote.sample_range
            vote = _raw_sequential(st, "point_head.vote_layers", feats[lo:hi], False)
            record(f"sa{i}_post.vote_offsets_raw", out["vote_offsets_raw"], vote)
            lim = np.asarray(plan.vote.max_translation)
            record(f"sa{i}_post.vote_xyz", out["vote_xyz"], xyz[lo:hi] + np.clip(vote, -lim, lim))
        src_feat = out["features"].shape[1]
    # head MLPs + FCs
    hs = plan.head
    feeds, want = {}, []
    for s in range(len(hs.scales)):
        p = "point_head.SA_module.mlps"
        w0 = st[f"{p}.{s}.0.weight"]
        x = rng.normal(size=(rows, w0.shape[1]))
        x[:, 3:] = np.abs(x[:, 3:])
        feeds[scale_tensor("rows", s)] = _first_layer_bn(st, f"{p}.{s}", x)
        want.append(_raw_sequential(st, f"{p}.{s}", x, True))
    got = sess[hs.graphs.mlp].run(None, feeds)
    for s in range(len(want)):
        record(f"{hs.graphs.mlp}.{scale_tensor('values', s)}", got[s], want[s])
    pooled = [np.abs(rng.normal(size=(67, w.shape[1]))) for w in want]
    names = [o.name for o in sess[hs.graphs.post].get_outputs()]
    feeds = {scale_tensor("pooled", s): p.astype(np.float32) for s, p in enumerate(pooled)}
    out = dict(zip(names, sess[hs.graphs.post].run(None, feeds)))
    shared = _raw_sequential(st, "point_head.shared_fc_layer", np.concatenate(pooled, axis=1), True)
    record("head_post.shared_features", out["shared_features"], shared)
    record(
        "head_post.cls_logits",
        out["cls_logits"],
        _raw_sequential(st, "point_head.cls_layers", shared, False),
    )
    record(
        "head_post.reg_codes",
        out["reg_codes"],
        _raw_sequential(st, "point_head.reg_layers", shared, False),
    )
    return results


def _kept_sets_tied(out, ref, k_rt: np.ndarray, k_ref: np.ndarray):
    """(ok, number of boxes kept by one side only, max abs box / score difference over the boxes
    both kept) for kept sets that differ; ok when the difference is explained by score ties."""
    only_rt = ~np.isin(k_rt, k_ref)
    only_ref = ~np.isin(k_ref, k_rt)
    s_rt, s_ref = np.asarray(out.scores, np.float64), np.asarray(ref["final_scores"], np.float64)
    n_diff = int(only_rt.sum() + only_ref.sum())
    tied = only_rt.sum() == only_ref.sum() and all(
        np.abs(s_ref[only_ref] - v).min() <= SCORE_ATOL for v in s_rt[only_rt])
    pos = {int(k): i for i, k in enumerate(k_ref)}
    both = [(i, pos[int(k)]) for i, k in enumerate(k_rt) if int(k) in pos]
    a = s = 0.0
    if both:
        i_rt, i_ref = map(np.asarray, zip(*both))
        a = float(np.abs(np.asarray(out.boxes)[i_rt] - np.asarray(ref["final_boxes"])[i_ref]).max())
        s = float(np.abs(s_rt[i_rt] - s_ref[i_ref]).max())
    return bool(tied) and a <= BOX_ATOL and s <= SCORE_ATOL, n_diff, a, s


def _chan_last(ref: Dict[str, np.ndarray], key: str) -> np.ndarray:
    """Official layouts → the runtime's: (1, C, M) features → (M, C); (1, M[, K]) → (M[, K])."""
    v = np.asarray(ref[key])
    if key.endswith(("features", "features_pre_agg")) and v.ndim == 3:
        return v[0].T
    if key.startswith("vote_offsets") and v.ndim == 3:
        return v[0].T
    return (
        v[0]
        if v.ndim >= 2
        and v.shape[0] == 1
        and not key.startswith(("head_cls", "head_reg", "head_box"))
        else v
    )


def compare_with_model(
    artifact: Path,
    checkpoint: Path,
    config: Optional[Path],
    points: np.ndarray,
    log: Callable[[str], None] = print,
    num_threads: int = 2,
):
    """Runtime vs ``det6d_rt.model`` on one cloud: end to end, then stage by stage with aligned
    indices.

    Returns a list of (name, max abs, max rel, ok). Index checks report the number of differing
    entries as `abs` (rel = fraction). End to end, sampled indices may legitimately differ where two
    S-FPS candidates are within fp32 noise of each other (case_a README); the check allows 1 % of a
    layer's picks to flip, and compares the final detections only when every index agrees.
    Aligned (the runtime replays the model's sample indices and vote points), every stage must agree
    to STAGE_RTOL relative to the largest reference magnitude.
    """
    from det6d_rt import Detector
    from det6d_rt import model as tm

    net = tm.load_model(checkpoint, config=config)
    det = Detector(artifact, num_threads=num_threads)
    results: List[Tuple[str, float, float, bool]] = []

    def rec_float(name, got, want, rtol=STAGE_RTOL):
        a, r = _diff(got, want)
        ok = r <= rtol
        results.append((name, a, r, ok))
        log(f"  {'ok  ' if ok else 'FAIL'} {name:<34s} max abs {a:.2e}  max rel {r:.2e}")

    def rec_index(name, got, want, allowed_fraction):
        got, want = np.asarray(got), np.asarray(want)
        if got.shape != want.shape:
            results.append((name, float("inf"), 1.0, False))
            log(f"  FAIL {name:<34s} shape {got.shape} != {want.shape}")
            return False
        n = int((got != want).sum())
        ok = n <= allowed_fraction * got.size
        results.append((name, float(n), n / max(got.size, 1), ok))
        log(f"  {'ok  ' if ok else 'FAIL'} {name:<34s} {n} of {got.size} differ")
        return n == 0

    out, mine = det.run_with_intermediates(points)
    ref = tm.intermediates(net, mine["input_points"], thr0=False)
    n_sa = len(det.pipeline.layers)
    log("  end to end:")
    same = all(
        [
            rec_index(
                f"sa{i}_sample_idx",
                mine[f"sa{i}_sample_idx"],
                _chan_last(ref, f"sa{i}_sample_idx"),
                0.01,
            )
            for i in range(n_sa)
        ]
    )
    if same:
        k_rt = np.asarray(mine["final_point_indices"])
        k_ref = np.asarray(ref["final_point_indices"])
        if k_rt.shape == k_ref.shape and (k_rt == k_ref).all():
            rec_index("final kept set", k_rt, k_ref, 0.0)
            a = float(np.abs(out.boxes - ref["final_boxes"]).max()) if len(out) else 0.0
            s = float(np.abs(out.scores - ref["final_scores"]).max()) if len(out) else 0.0
            ok = a <= BOX_ATOL and s <= SCORE_ATOL
        else:
            # NMS visits the candidates by score: two within fp32 noise of each other (an
            # untrained model scores most boxes alike) may be visited in either order, and the
            # kept sets then differ legitimately. Accepted when every box kept by one side only
            # has a score within SCORE_ATOL of a box kept by the other side only, and the boxes
            # both kept agree.
            ok, n_diff, a, s = _kept_sets_tied(out, ref, k_rt, k_ref)
            results.append(("final kept set", float(n_diff), n_diff / max(k_ref.size, 1), ok))
            log(f"  {'ok  ' if ok else 'FAIL'} {'final kept set':<34s} {n_diff} of {k_ref.size} "
                f"differ{' (score ties within ' + format(SCORE_ATOL, 'g') + ')' if ok else ''}")
        results.append(("final boxes/scores", a, s, ok))
        log(
            f"  {'ok  ' if ok else 'FAIL'} {'final boxes / scores':<34s} max abs {a:.2e} / "
            f"{s:.2e}"
        )
    log("  stage by stage (runtime replays the model's sample indices and vote points):")
    ov = {f"sa{i}_sample_idx": _chan_last(ref, f"sa{i}_sample_idx") for i in range(n_sa)}
    ov["vote_xyz"] = _chan_last(ref, "vote_xyz")
    _, al = det.run_with_intermediates(points, overrides=ov)
    for i in range(n_sa):
        for key in (f"sa{i}_features_pre_agg", f"sa{i}_features", f"sa{i}_conf_logits"):
            if key in ref and key in al:
                rec_float(key, al[key], _chan_last(ref, key))
    for key in (
        "vote_offsets_raw",
        "head_sa_features",
        "head_shared_fc_features",
        "head_cls_logits",
        "head_reg_codes",
        "head_box_preds",
    ):
        rec_float(key, al[key], _chan_last(ref, key))
    return results


def check_model(
    artifact: Path,
    checkpoint: Path,
    config: Optional[Path],
    points: np.ndarray,
    log: Callable[[str], None] = print,
) -> Optional[List[Tuple[str, float, float, bool]]]:
    """Runtime vs the PyTorch model on `points`; None when det6d_rt.model is not installed."""
    try:
        from det6d_rt import model  # noqa: F401  (imports torch)
    except ImportError:
        return None
    return compare_with_model(artifact, checkpoint, config, points, log)


def verify_artifact(
    artifact: Path,
    checkpoint: Path,
    config: Optional[Path] = None,
    *,
    points_path: Optional[Path] = None,
    log: Callable[[str], None] = print,
) -> bool:
    log("verify 1/2: each graph vs the unfolded checkpoint (float64), random rows")
    res = check_graphs(artifact, checkpoint, log)
    ok = all(r[3] for r in res)
    if points_path is not None:
        p = Path(points_path)
        pts = np.load(p) if p.suffix == ".npy" else np.fromfile(p, np.float32).reshape(-1, 4)
        src = str(p.name)
    else:
        pts, src = synthetic_scene(), "synthetic scene"
    log(f"verify 2/2: runtime vs the PyTorch model on {src} ({pts.shape[0]} points)")
    res2 = check_model(artifact, checkpoint, config, pts, log)
    if res2 is None:
        log("  skipped: det6d_rt.model (the PyTorch model) is not available in this installation")
    else:
        ok = ok and all(r[3] for r in res2)
    log("verification " + ("passed" if ok else "FAILED (differences above tolerance)"))
    return ok
