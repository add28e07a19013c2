"""det6d_rt.Detector: the torch-free CPU pipeline (numpy + onnxruntime + the C++ ops).

Per frame (DESIGN.md §1, §7)::

    preprocess → for each SA layer: sample (C++) → all balls / shells of the layer in one grid
    scan (C++ ball_query_multi) → per scale, the fused C++ op ``mlp_max_hoisted``: gather the
    hoisted first layer, ReLU, the scale's remaining layers and the max pool, block by block in
    cache, 0 for an empty group = the official count mask (or, without AVX2 / mlp_weights /
    with ``fused_mlp="none"``: ragged grouping (C++) → ORT MLPs on (T, C) rows → segment max
    (C++)) → ORT aggregation / confidence / next layer's hoisted point terms → (last layer) vote →
    head SA (same scheme) → ORT shared / cls / reg FCs → decode → NMS.

The fused op is the default because it runs the per-neighbour MLPs several times faster than
onnxruntime on ragged rows, which also pays a (T, C) round trip through memory for the segment max
(benchmarks/bench_detector.py prints the per-layer comparison; the design figures are in
benchmarks/README.md, "Design measurements"). The per-centre first-layer terms c·W_x are formed for the sampled centres only (``ops.center_terms``,
from the artifact's ``mlp_weights``).

The Detector runs the typed plan of the artifact's config (``Detector.pipeline``, a
:class:`det6d_rt.config.Plan`), one method per stage (``_first_terms``, ``_sa_layer``, ``_head``,
decode, ``_postprocess``); :meth:`Detector.run_with_intermediates` passes a ``_Tap`` that records
and replaces tensors, the plain run one that does nothing.

Threads: one budget ``num_threads`` for both onnxruntime and the C++ ops. The stages run one after
the other, so each may use the whole budget; what must not happen is ORT's intra-op workers
*spinning* while the C++ ops (or the other sessions) run. There are 10 small sessions (one per
graph), each with ``intra_op_num_threads = num_threads`` and
``session.intra_op.allow_spinning = 0``, so idle workers sleep: spinning workers took CPU time
from the C++ ops (benchmarks/bench_detector.py repeats the comparison; figures in
benchmarks/README.md, "Design measurements").

Sessions and the packed MLP weights (immutable ``ops.pack_mlp`` objects) are created once in the
constructor; :meth:`Detector.run` holds no mutable state and may be called from several threads at
once (onnxruntime sessions are thread-safe for ``run``; the C++ ops allocate their work blocks per
call). The C++ op budget is process-wide: the last Detector constructed sets it. Buffers are fresh
per call: after warm-up glibc reuses the freed blocks, so buffer pools were measured and not
adopted (benchmarks/README.md, "Design measurements").

Exact shortcuts (outputs change only by float summation order): only the ``cnt`` real hits of a
group go through the MLPs (DESIGN §7.1), BN is folded (§7.2), the first layer is hoisted (§7.3), and
centres that are copies of the same input point (S-FPS and D-FPS picking the same index, 170 of 1024
in SA2 of case A) are grouped and pooled once.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Dict, List, NamedTuple, Optional, Tuple

import numpy as np

from .. import ops
from ..config import LayerPlan, Plan, PostPlan
from . import _kernels as K
from .artifact import (
    ArtifactError,
    check_graph_widths,
    load_manifest,
    load_mlp_weights,
    scale_tensor,
)
from .detections import Detections
from .dense import load_dense_stages

__all__ = ["Detector"]

_F32 = np.float32
# per thread: whether the frame running on it holds the C++ pool (Detector.hold_pool)
_FRAME = threading.local()


# Input contract of Detector.run (see its docstring). A coordinate beyond 10 km is no LiDAR return
# (KITTI's HDL-64E reaches ~120 m), and bounding coordinates keeps every squared distance and the
# network's activations far from float32 overflow. Features (KITTI reflectance) are clamped to the
# range the official data holds: training and KITTI frames have intensity in [0, 1].
COORD_LIMIT = 1e4
FEATURE_RANGE = (0.0, 1.0)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    x = x.astype(_F32, copy=False)
    # exp(-x) overflows to inf for x < -88.7, and 1 / (1 + inf) = 0 is the correct limit: no warning.
    with np.errstate(over="ignore"):
        return (_F32(1) / (_F32(1) + np.exp(-x))).astype(_F32)


def _copies(ids: np.ndarray) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """None when the (small, non-negative) ids are pairwise distinct (the usual case); else
    (reps, inverse): the positions of one occurrence of each distinct id, and for every position
    the index into `reps` of its id's occurrence (so ``x[reps][inverse]`` equals ``x`` for rows
    that are equal per id).

    One slot per id in a table: every position writes its index to its id's slot and one write
    wins; which one is immaterial, since copies of one point give bit-identical rows. ~40 us for
    4 096 ids of a 120 k-point scan, where np.unique's sort took ~0.1-0.3 ms."""
    n = int(ids.size)
    if n <= 1:
        return None
    slot = np.empty(int(ids.max()) + 1, dtype=np.int64)
    pos = np.arange(n, dtype=np.int64)
    slot[ids] = pos
    owner = slot[ids]  # a position holding the same id (the one whose write won)
    is_rep = owner == pos
    k = int(np.count_nonzero(is_rep))
    if k == n:
        return None
    rank = np.cumsum(is_rep) - 1  # at a representative: its index among the representatives
    return np.flatnonzero(is_rep), rank[owner]


def _sanitize(arr: np.ndarray):
    """The rows of `arr` that meet the input contract, with the features clamped.

    Returns (points, rows dropped, rows clamped). A row is dropped when a value is NaN / Inf or a
    coordinate exceeds COORD_LIMIT in magnitude; feature columns are clamped to FEATURE_RANGE. The
    common case (nothing to do) is checked cheaply: min / max of the whole (contiguous) array bound
    the coordinates, and of a contiguous copy of the feature columns (reductions over a 2-D strided
    view are much slower).
    """
    xyz, feat = arr[:, :3], arr[:, 3:]
    lo, hi = FEATURE_RANGE
    n = arr.shape[0]
    if n == 0:
        return arr, 0, 0
    # min / max propagate NaN, and NaN fails every comparison: such input takes the slow path.
    # The whole array within ±COORD_LIMIT bounds the coordinates (a feature out of that range only
    # sends the scan to the exact check below).
    fast_xyz = bool(arr.min() >= -COORD_LIMIT and arr.max() <= COORD_LIMIT)
    fcopy = np.ascontiguousarray(feat)
    fast_feat = feat.size == 0 or bool(fcopy.min() >= lo and fcopy.max() <= hi)
    if fast_xyz and fast_feat:
        return arr, 0, 0
    dropped = 0
    if not fast_xyz or not np.isfinite(feat).all():
        with np.errstate(invalid="ignore"):
            ok = (np.abs(xyz) <= COORD_LIMIT).all(axis=1) & np.isfinite(feat).all(axis=1)
        dropped = n - int(np.count_nonzero(ok))
        if dropped:
            arr = arr[ok]
            feat = arr[:, 3:]
    clamped = 0
    if feat.size:
        out = ((feat < lo) | (feat > hi)).any(axis=1)
        clamped = int(np.count_nonzero(out))
        if clamped:
            arr = arr.copy() if not dropped else arr
            np.clip(arr[:, 3:], lo, hi, out=arr[:, 3:])
    return arr, dropped, clamped


_ARENA_LOCK = threading.Lock()
_ARENA_REGISTERED = False


def _register_shared_arena(ort) -> bool:
    """Register one process-wide CPU arena that every session may use (``use_env_allocators``).

    The graphs run one after the other, so one arena sized for the largest graph replaces ten
    per-session arenas: it halves the peak RSS at the same CPU time (benchmarks/README.md).
    Returns False if onnxruntime refuses (then each session keeps its own arena).
    """
    global _ARENA_REGISTERED
    with _ARENA_LOCK:
        if not _ARENA_REGISTERED:
            try:
                info = ort.OrtMemoryInfo(
                    "Cpu", ort.OrtAllocatorType.ORT_ARENA_ALLOCATOR, 0, ort.OrtMemType.DEFAULT
                )
                ort.create_and_register_allocator(info, ort.OrtArenaCfg(0, 0, -1, -1))
            except Exception:  # pragma: no cover - older onnxruntime without the API
                return False
            _ARENA_REGISTERED = True
        return True


def _default_threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


class _Clock:
    """Accumulates per-stage wall time in ms (local to one run; no shared state)."""

    def __init__(self):
        self.t = {}
        self._last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.t[stage] = self.t.get(stage, 0.0) + (now - self._last) * 1e3
        self._last = now


class Detector:
    """Run an exported Det6D model on LiDAR scans.

    Parameters
    ----------
    artifact : directory written by ``det6d-export`` (or its ``manifest.json``), or the name of a
        model of :mod:`det6d_rt.zoo` (``det6d_rt.zoo.list()``)
    num_threads : thread budget shared by onnxruntime and the C++ ops (default: the CPUs this
        process may run on). More than the machine's hardware threads is capped to that number with
        a RuntimeWarning. The C++ op budget is process-wide (``det6d_rt.ops.set_num_threads``).
    score_threshold, nms_threshold, max_detections : override the artifact's post-processing
        (``SCORE_THRESH``, ``NMS_THRESH``, ``NMS_POST_MAXSIZE``)
    seed : seed of the (deterministic) point sampling when a scan does not have exactly the
        network's point count after the crop
    allow_spinning : let onnxruntime's idle workers spin (off by default; see the module docstring)
    hold_pool : keep the C++ ops' idle pool workers polling, not sleeping, for the whole of a
        frame (``det6d_rt.ops.pool_hold``; released around every onnxruntime run, so its threads
        have the cores there). Off by default. A frame makes ~40 parallel C++ calls separated by
        Python, often longer than the pool's ~100 us poll, and on cores of its own a held pool
        saves the wake-ups: 1-2.5 % per KITTI frame on the 2-core Zen 5 EPYC. But where other
        processes compete for the cores a polling worker loses its time slice and each call then
        waits for it to be scheduled again: 1.3-1.9x slower frames with a test suite running on
        the same 2 cores (a sleeping worker is woken promptly instead; benchmarks/README.md,
        "Design measurements"). For dedicated cores only
    shared_arena : let all sessions share one process-wide onnxruntime CPU arena (halves peak RSS)
    retain_malloc : set glibc to keep freed memory for reuse, process-wide
        (:func:`det6d_rt._process.retain_malloc`, as ``det6d-train`` does): a frame's 0.1-4 MB
        arrays otherwise fault their pages in again on every frame (~2 800 faults, ~6 ms of
        system time per KITTI frame); ``False`` leaves the allocator as it is
    verify_checksums : check the sha256 of every graph file against the manifest
    fused_mlp : which per-neighbour MLP graphs run in the fused C++ op
        (:func:`det6d_rt.ops.mlp_max_hoisted`: grouping, all layers and the max pool in cache)
        instead of grouping → onnxruntime → segment max: ``"auto"`` (the graphs where it measured
        faster, see ``AUTO_FUSED``), ``"all"``, ``"none"``, or a collection of graph names. Needs
        the artifact's ``mlp_weights`` and a CPU with AVX2 or AVX-512 (else onnxruntime runs them).
    precision : ``"fp32"`` (default, exact), ``"int8"`` (the fused MLPs on quantised rows: s7
        weights per output column, u7 activations with the artifact's calibrated scales, exact
        int32 sums; ``det6d/mlp.h``; the per-centre layers whose outputs reach no sampler too
        where the calibration has their scales, as the shipped model's has (the xyz channels of
        hoisted terms stay fp32: the op's fp32 prefix), and the other per-centre layers
        in bf16 where the bf16 kernel runs, else fp32: ``DENSE_BF16_IN_INT8``), ``"bf16"`` (the
        fused MLPs with bf16 rows and weights and float32 sums on the AMX tile unit, or by
        AVX512-BF16 instructions on CPUs without one (AMD Zen 4 / 5), and so the per-centre
        layers after each pool, from ``mlp_weights.dense`` (runtime/dense.py; the xyz channels of
        hoisted terms stay fp32); no calibration; fp32 with a RuntimeWarning on a CPU with
        neither) or ``"auto"`` (the fastest mode measured: bf16 where the AMX kernel runs; else
        int8 where the artifact has a calibration and the int8 kernel is AVX512-VNNI, or AVX2 on
        a CPU whose fp32 kernels are AVX2 too; else fp32).
        ``int8`` needs ``int8_calibration.json`` (``det6d-rt calibrate``); on a CPU without AVX2 it
        falls back to fp32 with a RuntimeWarning. ``Detector.precision`` and
        ``Detections.precision`` say what ran.

    Raises
    ------
    ArtifactError (a ValueError) naming the file and the field when the artifact is missing,
    corrupt, of another schema version, or fails its checksums.

    Attributes
    ----------
    pipeline : the typed :class:`det6d_rt.config.Plan` of the artifact's config (what runs)
    box_code : its :class:`det6d_rt.box_code.BoxCode` (what the decoder reads)
    post : the :class:`det6d_rt.config.PostPlan` in effect (the plan's, with the overrides)
    plan : the manifest's ``pipeline`` field, the plan's JSON form as written on disk
    """

    def __init__(
        self,
        artifact,
        num_threads: Optional[int] = None,
        score_threshold: Optional[float] = None,
        nms_threshold: Optional[float] = None,
        max_detections: Optional[int] = None,
        *,
        seed: int = 0,
        allow_spinning: bool = False,
        hold_pool: bool = False,
        shared_arena: bool = True,
        retain_malloc: bool = True,
        verify_checksums: bool = True,
        fused_mlp="auto",
        precision: str = "fp32",
    ):
        import onnxruntime as ort

        from .. import zoo
        from ..ops import _validate as V

        # A string that is no existing path may name a model of det6d_rt.zoo.
        artifact = zoo.resolve(artifact)
        self.manifest = load_manifest(artifact, verify_checksums=verify_checksums)
        self.path = Path(self.manifest["_dir"])
        # What runs: the typed plan of the artifact's config (det6d_rt.config.Plan); the manifest's
        # JSON `pipeline` field is its serialised form (load_manifest checked that the two agree).
        pipeline: Plan = self.manifest["_plan"]
        self.pipeline = pipeline
        self.box_code = pipeline.box_code
        self._check_graphs(pipeline)
        self.num_threads = (
            V.check_int(num_threads, "num_threads", low=1)
            if num_threads is not None
            else _default_threads()
        )
        hw = max(1, int(K.hardware_threads()))
        if self.num_threads > hw:
            # Threads beyond the hardware's only add start-up and switching cost (and 1 000 would
            # start ~10 000 onnxruntime workers across the sessions).
            warnings.warn(
                f"num_threads: {self.num_threads} requested, capped at the {hw} hardware threads "
                "of this machine",
                RuntimeWarning,
                stacklevel=2,
            )
            self.num_threads = hw
        over = {}
        if score_threshold is not None:
            over["score_thresh"] = V.check_float(
                score_threshold, "score_threshold", low=0.0, high=1.0
            )
        if nms_threshold is not None:
            over["nms_thresh"] = V.check_float(nms_threshold, "nms_threshold", low=0.0, high=1.0)
        if max_detections is not None:
            over["nms_post_maxsize"] = V.check_int(max_detections, "max_detections", low=0)
        self.post: PostPlan = dataclasses.replace(pipeline.post, **over)  # what runs
        self.seed = V.check_int(seed, "seed", low=0)
        self.class_names = list(pipeline.class_names)

        if retain_malloc:
            from .._process import retain_malloc as _retain

            _retain()
        ops.set_num_threads(self.num_threads)
        self.hold_pool = bool(hold_pool)
        so = ort.SessionOptions()
        so.intra_op_num_threads = self.num_threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.add_session_config_entry(
            "session.intra_op.allow_spinning", "1" if allow_spinning else "0"
        )
        so.log_severity_level = 3
        if shared_arena and _register_shared_arena(ort):
            so.add_session_config_entry("session.use_env_allocators", "1")
        self._sessions: Dict[str, Any] = {}
        self._outputs: Dict[str, List[str]] = {}
        for name, g in self.manifest["graphs"].items():
            file = self.path / g["file"]
            try:
                sess = ort.InferenceSession(str(file), so, providers=["CPUExecutionProvider"])
            except Exception as e:  # onnxruntime raises its own exception types
                raise ArtifactError(f"{file}: onnxruntime cannot load graph '{name}' ({e})") from e
            ins = [i.name for i in sess.get_inputs()]
            outs = [o.name for o in sess.get_outputs()]
            if ins != g["inputs"] or outs != g["outputs"]:
                raise ArtifactError(
                    f"{file}: graph inputs/outputs {ins} / {outs} differ from manifest fields "
                    f"'graphs.{name}.inputs' / 'graphs.{name}.outputs' ({g['inputs']} / "
                    f"{g['outputs']})"
                )
            self._sessions[name] = sess
            self._outputs[name] = outs
        self.backends = dict(K.BACKENDS)
        self._arrays = load_mlp_weights(self.manifest)
        self._wx = self._load_center_weights()
        self._fused = self._load_fused(fused_mlp)
        for g in self._fused:
            self.backends[g] = "c++ fused"
        self._observer = None  # calibration hook (runtime.quantize): sees each fused op's inputs
        self._dense_int8 = None  # the int8 scales of the dense stages (_load_precision)
        self.precision = self._load_precision(precision, fused_mlp)
        self._dense = self._load_dense()
        head = self._dense.get(pipeline.head.graphs.post)
        # the head's static output widths against the config (a manifest whose config and
        # pipeline were edited together still cannot disagree with its graphs)
        check_graph_widths(self.manifest, self._sessions, dense_widths=head and {
            "cls_logits": head.blocks["cls"].out_width, "reg_codes": head.blocks["reg"].out_width})

    AUTO_FUSED = ("sa0_mlp", "sa1_mlp", "sa2_mlp", "head_mlp")

    def _load_center_weights(self) -> Dict[str, List[np.ndarray]]:
        """{SA mlp graph (and the head's, below): per scale W_xᵀ (3, C1)}, the first layers' xyz
        weights from which the per-centre terms are formed (load_manifest checked that every SA
        graph is listed)."""
        file = self.path / self.manifest["mlp_weights"]["file"]
        out = {}
        for layer in self.pipeline.layers:
            g = layer.graphs.mlp
            ws = []
            for s in range(len(layer.scales)):
                key = f"{g}.s{s}.wx"
                w = self._arrays.get(key)
                if w is None or w.ndim != 2 or w.shape[0] != 3:
                    raise ArtifactError(f"{file}: array '{key}' (3, C1) is missing or malformed")
                ws.append(np.ascontiguousarray(w, _F32))
            out[g] = ws
        # The head's centre terms vote_xyz · W_xᵀ (the head_pre graph) from the same weights: the
        # xyz rows of the hoisted head terms that the last SA layer's dense stage computes (the
        # graph's Gemm holds the same values). One C++ call instead of an onnxruntime run (~0.3 ms
        # of a frame); artifacts without that dense block run the graph.
        post = self.pipeline.layers[-1].graphs.post
        spec = self.manifest["mlp_weights"].get("dense", {}).get(post, {}).get("head_pt")
        wt = self._arrays.get(f"{post}.head_pt.l0.wt")
        if spec is not None and int(spec["layers"]) == 1 and wt is not None and wt.ndim == 2:
            edges = np.cumsum([0] + list(spec.get("split") or [wt.shape[1]]))
            if wt.shape[0] > 3 and edges[-1] == wt.shape[1]:
                out[self.pipeline.head.graphs.mlp] = [
                    np.ascontiguousarray(wt[:3, a:b], _F32) for a, b in zip(edges[:-1], edges[1:])]
        return out

    def _load_fused(self, choice) -> Dict[str, List[Any]]:
        """{graph: per scale packed layers (ops.pack_mlp)} of the MLP graphs the fused op runs."""
        mlp_graphs = [layer.graphs.mlp for layer in self.pipeline.layers]
        mlp_graphs.append(self.pipeline.head.graphs.mlp)
        names = self.AUTO_FUSED if choice == "auto" else None if choice == "all" else choice
        if choice != "none" and names is not None:
            bad = isinstance(names, str)
            try:
                names = set(names) if not bad else None
            except TypeError:
                bad = True
            if bad or not all(isinstance(n, str) for n in names):
                raise ValueError(
                    f"fused_mlp: expected 'auto', 'all', 'none' or a collection of graph names "
                    f"from {mlp_graphs}, got {choice!r}"
                )
            if choice != "auto" and not names <= set(mlp_graphs):
                raise ValueError(
                    f"fused_mlp: {sorted(names - set(mlp_graphs))} are not per-neighbour MLP "
                    f"graphs of this artifact ({mlp_graphs})"
                )
        mw = self.manifest["mlp_weights"]  # required (load_manifest)
        # Graphs of a fused-only artifact have no ONNX file: the fused op runs them on every CPU
        # (its portable kernel where there is no AVX2), whatever `choice` prefers.
        fused_only = list(mw.get("fused_only", []))
        if fused_only and (choice == "none" or (
                names is not None and choice != "auto" and not set(fused_only) <= names)):
            raise ValueError(
                f"fused_mlp: {choice!r} would run {fused_only} in onnxruntime, but this artifact "
                "is fused-only (det6d-export --no-mlp-graphs: those graphs have no ONNX file); "
                "expected 'auto', 'all' or a set including them"
            )
        fast = choice != "none" and ops.mlp_max_has_fast_path()
        arrays = self._arrays
        wanted = [
            g for g in mw["mlps"]
            if g in fused_only
            or (fast and g in self._sessions and (names is None or g in names))
        ]
        file = self.path / mw["file"]
        out = {}
        # the checked float32 layers of each fused scale, which the int8 packing and the
        # calibration (runtime.quantize) read too
        self._fused_layers: Dict[str, List[Any]] = {}
        for g in wanted:
            # the scales' first-layer widths, from the graph's inputs rows_s (T, C1)
            sess = self._sessions.get(g)
            shapes = {i.name: i.shape for i in sess.get_inputs()} if sess is not None else {}
            w_in = {}
            for s in range(len(mw["mlps"][g])):
                shape = shapes.get(scale_tensor("rows", s))
                if shape is not None and isinstance(shape[1], int):
                    w_in[s] = shape[1]
            scales = []
            for s, n_layers in enumerate(mw["mlps"][g]):
                ws, bs = [], []
                for l in range(n_layers):
                    key = f"{g}.s{s}.l{l}"
                    if f"{key}.wt" not in arrays or f"{key}.b" not in arrays:
                        raise ArtifactError(f"{file}: array '{key}.wt' / '{key}.b' is missing")
                    w = np.ascontiguousarray(arrays[f"{key}.wt"], _F32)
                    b = np.ascontiguousarray(arrays[f"{key}.b"], _F32)
                    if (
                        w.ndim != 2
                        or b.shape != (w.shape[1],)
                        or (ws and w.shape[0] != ws[-1].shape[1])
                    ):
                        raise ArtifactError(
                            f"{file}: arrays '{key}.*' have shapes {w.shape} / {b.shape}, which do "
                            "not chain"
                        )
                    ws.append(w)
                    bs.append(b)
                if ws and w_in.get(s, ws[0].shape[0]) != ws[0].shape[0]:
                    raise ArtifactError(
                        f"{file}: array '{g}.s{s}.l0.wt' has {ws[0].shape[0]} input rows, graph "
                        f"'{g}' input '{scale_tensor('rows', s)}' has {w_in[s]} columns"
                    )
                scales.append(ops.pack_mlp(ws, bs, c0=None if ws else w_in.get(s)))
                self._fused_layers.setdefault(g, []).append((ws, bs))
            out[g] = scales
        return out

    PRECISIONS = ("fp32", "int8", "bf16", "auto")
    # The int8 mode's dense stages in bf16 where the bf16 kernel runs (else fp32), by measurement
    # (2-core Zen 5 EPYC, KITTI 000001, interleaved: int8 0.53x -> 0.49x of fp32; eval_zoo: no
    # moderate 3D AP or RODS more than 0.07 under fp32; benchmarks/README.md). False keeps them
    # fp32 everywhere, so that int8 results are the same bits on every CPU with the int8 kernel.
    DENSE_BF16_IN_INT8 = True

    def _load_precision(self, precision, fused_mlp) -> str:
        """Swap the fused graphs' packed layers for int8 or bf16 ones when `precision` asks for it;
        returns the precision that runs."""
        from .quantize import CALIBRATION_FILE, load_calibration, load_dense_calibration

        if precision not in self.PRECISIONS:
            raise ValueError(f"precision: expected one of {list(self.PRECISIONS)}, got {precision!r}")
        if precision == "fp32":
            return "fp32"
        if precision == "bf16":
            return self._load_bf16(fused_mlp)
        fast = ops.mlp_int8_path() != "portable"
        cal = load_calibration(self.manifest)
        dense = load_dense_calibration(self.manifest)  # checked here, whichever mode then runs
        if precision == "auto" and self._fused and ops.mlp_bf16_path() == "amx-bf16":
            # the fastest mode measured where it runs (2-core Xeon: bf16 0.30-0.47x fp32, int8
            # 0.48-0.60x), and the closest to fp32; needs no calibration
            return self._load_bf16(fused_mlp)
        if precision == "auto":
            # int8 is measured faster with its AVX2 and AVX-VNNI kernels against 8-lane fp32
            # (EPYC: 0.58x; Zen 5's AVX2 code, benchmarks/README.md) and with its AVX512-VNNI
            # kernel against 16-lane fp32 (Xeon: 0.60x); an AVX-512 CPU without VNNI would pit
            # the AVX2 int8 kernel against 16-lane fp32: not measured, fp32
            path = ops.mlp_int8_path()
            measured = path == "avx512-vnni" or (
                path in ("avx2", "avx-vnni") and K.cpu_isa() == "avx2")
            if cal is None or not measured or not self._fused:
                return "fp32"
        else:
            if cal is None:
                raise ArtifactError(
                    f"{self.path / CALIBRATION_FILE}: precision 'int8' needs the artifact's int8 "
                    f"calibration; make it with: det6d-rt calibrate {self.path} DATA_DIR")
            if not self._fused:
                raise ValueError(
                    f"precision: 'int8' runs in the fused C++ MLP op, but fused_mlp={fused_mlp!r} "
                    "runs no graph there")
            if not fast:
                warnings.warn(
                    "precision: 'int8' needs AVX2 for its fast kernel and this CPU (or DET6D_ISA) "
                    "offers none; running fp32", RuntimeWarning, stacklevel=3)
                return "fp32"
        for g, packed in self._fused.items():
            sc = cal.get(g)
            if sc is None:
                raise ArtifactError(f"{self.path / CALIBRATION_FILE}: field 'scales.{g}' is "
                                    "missing (the graph runs in the fused op)")
            for s, (ws, bs) in enumerate(self._fused_layers[g]):
                if ws:  # no layers: nothing to quantise, the op pools the hoisted rows
                    packed[s] = ops.pack_mlp_int8(ws, bs, sc[s])
            self.backends[g] = "c++ fused int8"
        self._dense_int8 = dense
        return "int8"

    def _load_bf16(self, fused_mlp) -> str:
        """Swap the fused graphs' packed layers for bf16 ones (no calibration); fp32 with a
        RuntimeWarning where the CPU has neither AMX-BF16 nor AVX512-BF16."""
        if not self._fused:
            raise ValueError(
                f"precision: 'bf16' runs in the fused C++ MLP op, but fused_mlp={fused_mlp!r} "
                "runs no graph there")
        if ops.mlp_bf16_path() == "portable":
            warnings.warn(
                "precision: 'bf16' needs AVX512-BF16 (with AMX-BF16 for the fastest kernel) and "
                "this CPU (or DET6D_ISA) offers none; running fp32", RuntimeWarning, stacklevel=4)
            return "fp32"
        for g, packed in self._fused.items():
            for s, (ws, bs) in enumerate(self._fused_layers[g]):
                if ws:  # no layers: nothing to round, the op pools the hoisted rows
                    packed[s] = ops.pack_mlp_bf16(ws, bs)
            self.backends[g] = "c++ fused bf16"
        return "bf16"

    def _load_dense(self) -> Dict[str, Any]:
        """The dense stages that run from ``mlp_weights.dense`` (runtime/dense.py) rather than
        onnxruntime: the dense-only graphs in every mode; in the bf16 mode every one described
        there (in the dense form of the bf16 op), and so in the int8 mode where the bf16 kernel
        runs (AMX or AVX512-BF16: ~1.5x the fp32 dense form, against bf16's 1e-3 relative error,
        which moved no AP of the shipped model; ``DENSE_BF16_IN_INT8``) and where the calibration
        has the dense stages' int8 scales (those ReLU'd blocks on quantised rows, the others in
        bf16 or fp32)."""
        mw = self.manifest["mlp_weights"]
        int8 = self._dense_int8 if self.precision == "int8" else None
        bf16 = self.precision == "bf16" or (
            self.precision == "int8" and self.DENSE_BF16_IN_INT8 and ops.mlp_bf16_path() != "portable")
        graphs = list(mw.get("dense", {})) if bf16 or int8 else list(mw.get("dense_only", []))
        stages = load_dense_stages(self.manifest, self._arrays, graphs, bf16, int8)
        for g in stages:
            self.backends[g] = ("c++ dense int8" if int8 and g in int8 else
                                "c++ dense bf16" if bf16 else "c++ dense")
        return stages

    # ---- construction helpers -------------------------------------------------------------------

    def _check_graphs(self, plan: Plan) -> None:
        """Every graph the plan runs is in the manifest (its other fields: load_manifest)."""
        needed = [plan.layers[0].graphs.pre]
        needed += [n for l in plan.layers for n in (l.graphs.mlp, l.graphs.post)]
        needed += [plan.head.graphs.pre, plan.head.graphs.mlp, plan.head.graphs.post]
        mw = self.manifest["mlp_weights"]
        without_file = set(mw.get("fused_only", [])) | set(mw.get("dense_only", []))
        for n in needed:
            if n not in self.manifest["graphs"] and n not in without_file:
                raise ArtifactError(
                    f"{self.manifest['_path']}: field 'graphs.{n}' is missing (needed by the "
                    "pipeline)"
                )

    # ---- public API
    # -------------------------------------------------------------------------------

    @property
    def num_features(self) -> int:
        """Columns of an input row: x, y, z + the point features (4 for KITTI: intensity)."""
        return 3 + self.pipeline.feature_channels

    def run(self, points, *, calib=None, image_shape=None) -> Detections:
        """Detect objects in one scan.

        Parameters
        ----------
        points : (N, 4) float32 or float64 ``x, y, z, intensity`` (LiDAR frame, metres); any N,
            including 0. Input contract, applied before the official crop and sampling:

            * a row with NaN / Inf, or with a coordinate beyond ±10 km (``COORD_LIMIT``: no LiDAR
              return; it would overflow float32 squared distances), is dropped
              (``Detections.num_dropped``);
            * intensity is KITTI reflectance in [0, 1] (what the official data and training hold):
              values outside are clamped to [0, 1] (``Detections.num_clamped``). Scale 0-255
              intensities by 1/255 first: a scan whose rows are all clamped is not KITTI data.

            x and y are then cropped to the artifact's point-cloud range and z is not (the official
            test pipeline), so finite input of any magnitude runs.
        calib, image_shape : optional camera-FOV crop (KITTI ``FOV_POINTS_ONLY``)

        Returns
        -------
        Detections
            Never a non-finite box or score: decoded boxes with a NaN / Inf value (log sizes above
            ~88 overflow exp; the official decoder does not clamp them either) are dropped before
            NMS and counted in ``Detections.num_dropped_boxes``.
        """
        return self._run(points, calib=calib, image_shape=image_shape)[0]

    __call__ = run

    def run_with_intermediates(self, points, overrides: Optional[Dict[str, np.ndarray]] = None):
        """:meth:`run` plus a dict of every intermediate tensor (names as in the official case_a
        npz, without the batch axis; features channels-last (M, C)).

        `overrides` replaces stage inputs with given tensors, for layer-by-layer checks:
        ``sa{i}_sample_idx`` (M,) (the sampler still runs and is recorded),
        ``sa{i}_features_pre_agg`` (M, C), ``sa{i}_conf_logits`` (M,) (weights of the next S-FPS),
        ``vote_xyz`` (V, 3),
        ``head_sa_features`` (V, C). Recorded values are always this run's own outputs.
        """
        return self._run(points, tap=_Tap(record=True, overrides=overrides))

    # ---- pipeline
    # ---------------------------------------------------------------------------------

    def _validate(self, points) -> np.ndarray:
        c = self.num_features
        if isinstance(points, np.ndarray):
            arr = points
        else:
            try:
                arr = np.asarray(points)
            except (TypeError, ValueError) as e:
                raise TypeError(
                    f"points: expected a float32 or float64 array of shape (N, {c}), got "
                    f"{type(points).__name__}"
                ) from e
        if arr.dtype not in (np.float32, np.float64):
            raise TypeError(
                f"points: expected a float32 or float64 array of shape (N, {c}), got dtype "
                f"{arr.dtype}"
            )
        if arr.ndim != 2 or arr.shape[1] != c:
            shape = "(" + ", ".join(str(s) for s in arr.shape) + (",)" if arr.ndim == 1 else ")")
            raise ValueError(f"points: expected shape (N, {c}) (x, y, z, intensity), got {shape}")
        return arr

    def _empty(self, clock, n_in, n_drop, n_range, n_clamped) -> Detections:
        clock.lap("preprocess")
        t = dict(clock.t)
        t["total"] = sum(t.values())
        return Detections(
            np.zeros((0, 9), _F32),
            np.zeros(0, _F32),
            np.zeros(0, np.int64),
            self.class_names,
            t,
            n_in,
            n_drop,
            n_range,
            num_clamped=n_clamped,
            precision=self.precision,
        )

    def _ort(self, name: str, feeds: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        outs = self._outputs[name]
        held = self._held
        if held:  # onnxruntime's threads get the cores while it runs
            ops.pool_hold(False)
        try:
            return dict(zip(outs, self._sessions[name].run(outs, feeds)))
        finally:
            if held:
                ops.pool_hold(True)

    def _run_dense(self, name: str, feeds: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        stage = self._dense.get(name)
        return stage.run(feeds) if stage is not None else self._ort(name, feeds)

    def _group_pool(self, scales, mlp, src_xyz, centers, point_terms, center_terms, tag, clock):
        """Ball/shell query (all scales in one grid scan) → per scale: hoisted ragged grouping → ORT
        MLPs → segment max, or the fused C++ op doing all three in cache.

        Returns (pooled features per scale, the (idx, cnt) of each scale, MLP rows executed)."""
        balls = K.ball_query_multi(src_xyz, centers, scales)
        fused = self._fused.get(mlp)
        if fused is not None:
            if self._observer is not None:
                for s, (idx, cnt) in enumerate(balls):
                    self._observer(mlp, s, point_terms[s], center_terms[s], idx, cnt)
            clock.lap(f"{tag}.group")
            pooled = [
                K.mlp_max(point_terms[s], center_terms[s], idx, cnt, fused[s])
                for s, (idx, cnt) in enumerate(balls)
            ]
            clock.lap(f"{tag}.mlp")
            return pooled, balls, sum(int(cnt.sum()) for _, cnt in balls)
        feeds = {}
        offs = []
        for s, (idx, cnt) in enumerate(balls):
            rows, off = K.group_hoisted(point_terms[s], center_terms[s], idx, cnt)
            feeds[scale_tensor("rows", s)] = rows
            offs.append(off)
        clock.lap(f"{tag}.group")
        vals = self._ort(mlp, feeds)
        clock.lap(f"{tag}.mlp")
        pooled = [K.segment_max(vals[scale_tensor("values", s)], offs[s]) for s in range(len(scales))]
        clock.lap(f"{tag}.pool")
        return pooled, balls, sum(int(o[-1]) for o in offs)

    @property
    def _held(self) -> bool:
        """Whether this thread's frame holds the C++ pool (hold_pool, inside _run)."""
        return getattr(_FRAME, "held", False)

    def _run(self, points, *, calib=None, image_shape=None, tap: "_Tap" = None):
        """preprocess → SA layers → head → decode → NMS, with the C++ pool held (hold_pool)."""
        if not self.hold_pool or self._held:
            return self._run_frame(points, calib=calib, image_shape=image_shape, tap=tap)
        ops.pool_hold(True)
        _FRAME.held = True
        try:
            return self._run_frame(points, calib=calib, image_shape=image_shape, tap=tap)
        finally:
            _FRAME.held = False
            ops.pool_hold(False)

    def _run_frame(self, points, *, calib=None, image_shape=None, tap: "_Tap" = None):
        """preprocess → SA layers → head → decode → NMS; `tap` records / replaces tensors."""
        tap = _NO_TAP if tap is None else tap
        clock = _Clock()
        arr = self._validate(points)
        n_in = int(arr.shape[0])
        arr, n_drop, n_clamped = _sanitize(arr)
        pre = self._preprocess(arr, calib, image_shape)
        if pre is None:
            return self._empty(clock, n_in, n_drop, 0, n_clamped), {}
        n_drop += pre.n_nonfinite  # 0: _sanitize dropped them already
        clock.lap("preprocess")
        tap.put(input_points=pre.points)
        src, post, rows_total = self._first_terms(pre, clock), None, 0
        for i, layer in enumerate(self.pipeline.layers):
            src, post, rows = self._sa_layer(i, layer, src, tap, clock)
            rows_total += rows
        head, vote_xyz, rows = self._head(src, post, tap, clock)
        rows_total += rows
        cls_logits, codes = head["cls_logits"], head["reg_codes"]
        boxes = ops.decode_boxes(codes, vote_xyz, self.box_code, check_finite=False)
        cls_scores = _sigmoid(cls_logits)
        clock.lap("decode")
        keep, scores, labels, n_bad_boxes = self._postprocess(boxes, cls_scores)
        clock.lap("nms")
        t = dict(clock.t)
        t["total"] = sum(t.values())
        det = Detections(
            np.ascontiguousarray(boxes[keep]),
            scores,
            labels,
            self.class_names,
            t,
            n_in,
            n_drop,
            pre.n_cropped,
            num_clamped=n_clamped,
            num_dropped_boxes=n_bad_boxes,
            precision=self.precision,
        )
        tap.put(
            head_shared_fc_features=head["shared_features"],
            head_cls_logits=cls_logits,
            head_reg_codes=codes,
            head_box_preds=boxes,
            head_cls_scores=cls_scores,
            final_point_indices=keep,
            ragged_rows=np.asarray(rows_total),
        )
        return det, tap.recorded

    def _preprocess(self, arr, calib, image_shape):
        """The official crop and sampling (DESIGN §6) of the sanitised rows; None when no point is
        left after the crops (the only data-dependent refusal of preprocess)."""
        from .. import preprocess as P

        plan = self.pipeline
        try:
            return P.preprocess(
                arr,
                point_cloud_range=plan.point_cloud_range,
                num_points=plan.num_points,
                num_features=self.num_features,
                seed=self.seed,
                calib=calib,
                image_shape=image_shape,
                checked_finite=True,  # _sanitize dropped every row with a non-finite value
            )
        except ValueError:
            # Arguments were validated and _sanitize left finite rows only: anything but an empty
            # crop is re-raised.
            inside = P.crop_mask(arr, plan.point_cloud_range)
            if calib is not None and image_shape is not None and np.any(inside):
                inside &= P.fov_mask(arr, calib, image_shape)
            if np.any(inside):
                raise
            return None

    def _first_terms(self, pre, clock) -> "_Source":
        """The network's input points and SA layer 0's hoisted first-layer terms (``sa_pre``)."""
        plan = self.pipeline
        pts = pre.points
        xyz = np.ascontiguousarray(pts[:, :3])
        first = plan.layers[0]
        stage = self._dense.get(first.graphs.pre)
        if stage is not None:
            terms = stage.run({"points": pts})  # xyz + features as they lie (one part)
        else:
            feeds = {"xyz": xyz}
            if plan.feature_channels:
                feeds["features"] = np.ascontiguousarray(pts[:, 3:])
            terms = self._ort(first.graphs.pre, feeds)
        point_terms = [terms[scale_tensor("point_terms", s)] for s in range(len(first.scales))]
        clock.lap("sa0.pre")
        # origin: the raw input row each point of the current layer is a copy of
        return _Source(xyz, None, None, point_terms, pre.source_index)

    def _sa_layer(self, i: int, layer: LayerPlan, src: "_Source", tap: "_Tap", clock):
        """One SA layer: sample → group and pool every scale → ``sa{i}_post`` graph.

        Returns (the next layer's source points, the post graph's outputs, MLP rows executed)."""
        tag = f"sa{i}"
        idx = self._sample(layer, src, tag, tap)
        # the sampler still ran (and was recorded) on this stage's inputs
        idx = tap.replace(f"{tag}_sample_idx", idx, np.int64, flat=True)
        new_xyz = np.take(src.xyz, idx, axis=0)
        # Centres that are the same input point (a sampler pair picking the same index, or
        # copies of one point carried down from the layer before) have bit-identical xyz and
        # features, so their groups and pooled features are identical: compute each once
        # (exact), copy back.
        new_origin = src.origin[idx]
        copies = _copies(new_origin)
        dedup = copies is not None
        if dedup:
            reps, inverse = copies
        clock.lap(f"{tag}.sample")
        centres = np.take(new_xyz, reps, axis=0) if dedup else new_xyz
        mlp = layer.graphs.mlp
        centre_terms = [K.center_terms(centres, w) for w in self._wx[mlp]]
        pooled, balls, rows = self._group_pool(
            layer.scales, mlp, src.xyz, centres, src.point_terms, centre_terms, tag, clock
        )
        if dedup:
            # np.take copies whole rows; p[inverse] on a 2-D array is several times slower
            pooled = [np.take(p, inverse, axis=0) for p in pooled]
        tap.put_balls(tag, balls, inverse if dedup else None)
        pooled = tap.replace_scales(f"{tag}_features_pre_agg", pooled)
        feeds = {scale_tensor("pooled", s): p for s, p in enumerate(pooled)}
        post = self._run_dense(layer.graphs.post, {**feeds, "xyz": new_xyz})
        clock.lap(f"{tag}.post")
        tap.put(**{f"{tag}_sample_idx": idx, f"{tag}_xyz": new_xyz,
                   f"{tag}_features": post["features"]})
        if "conf_logits" in post:
            tap.put(**{f"{tag}_conf_logits": post["conf_logits"]})
        conf = post.get("conf_logits", src.conf if layer.confidence else None)
        conf = tap.replace(f"{tag}_conf_logits", conf, _F32, flat=True)
        layers = self.pipeline.layers
        point_terms = None
        if i < len(layers) - 1:
            point_terms = [
                post[scale_tensor("next_point_terms", s)] for s in range(len(layers[i + 1].scales))
            ]
        return _Source(new_xyz, post["features"], conf, point_terms, new_origin), post, rows

    def _head(self, src: "_Source", post, tap: "_Tap", clock):
        """Head SA around the vote points over all points of the last SA layer → ``head_post``.

        Returns (the head graph's outputs, the vote points, MLP rows executed)."""
        head = self.pipeline.head
        vote_xyz = post["vote_xyz"]
        tap.put(vote_xyz=vote_xyz)
        vote_xyz = tap.replace("vote_xyz", vote_xyz, _F32)
        n = len(head.scales)
        wx = self._wx.get(head.graphs.mlp)
        if wx is not None:
            centre_terms = [K.center_terms(vote_xyz, w) for w in wx]
        else:
            centre = self._ort(head.graphs.pre, {"vote_xyz": vote_xyz})
            centre_terms = [centre[scale_tensor("center_terms", s)] for s in range(n)]
        pooled, balls, rows = self._group_pool(
            head.scales,
            head.graphs.mlp,
            src.xyz,
            vote_xyz,
            [post[scale_tensor("head_point_terms", s)] for s in range(n)],
            centre_terms,
            "head_sa",
            clock,
        )
        tap.put_balls("head_sa", balls, None)
        tap.put(vote_offsets_raw=post["vote_offsets_raw"])
        pooled = tap.replace_scales("head_sa_features", pooled)
        out = self._run_dense(head.graphs.post,
                             {scale_tensor("pooled", s): p for s, p in enumerate(pooled)})
        clock.lap("head.post")
        return out, vote_xyz, rows

    def _sample(self, layer: LayerPlan, src: "_Source", tag: str, tap: "_Tap") -> np.ndarray:
        parts = []
        gamma = self.pipeline.weight_gamma  # S-FPS exponent and F-FPS feature weight
        xyz = src.xyz
        n_src = xyz.shape[0]
        for j, sp in enumerate(layer.samplers):
            a, b, n = sp.start, min(sp.stop, n_src), sp.count
            if not 0 <= a < b or n > b - a:
                raise ArtifactError(
                    f"{self.manifest['_path']}: field 'pipeline.sa_layers.{tag}.samplers' "
                    f"asks for {n} points from [{a}, {b}) of {n_src}"
                )
            if sp.method == "d-fps":
                picks = K.fps(xyz, n, a, b)
            elif sp.method == "s-fps":
                w = _sigmoid(src.conf)
                if gamma != 1.0:
                    w = (w ** _F32(gamma)).astype(_F32)
                picks = K.sfps(xyz, w, n, a, b)
                tap.put(**{f"{tag}_sample{j}_sfps_weights": w[a:b]})
            else:
                picks = K.ffps(xyz, src.feats, n, gamma, a, b)
            if tap.on:
                tap.put(**{f"{tag}_sample{j}_{sp.method.replace('-', '')}_local_idx": picks - a})
            parts.append(picks)
        return np.concatenate(parts) if len(parts) > 1 else parts[0]

    def _postprocess(self, boxes: np.ndarray, cls_scores: np.ndarray):
        """Official class-agnostic post-processing: max over classes, score threshold, top-k, BEV
        NMS; candidates with a non-finite box or score are dropped first (returned count)."""
        post = self.post
        scores = cls_scores.max(axis=1)
        labels = cls_scores.argmax(axis=1).astype(np.int64) + 1
        # "not below the threshold" so that a NaN score is counted with the non-finite boxes
        live = ~(scores < _F32(post.score_thresh))
        finite = np.isfinite(boxes).all(axis=1) & np.isfinite(cls_scores).all(axis=1)
        n_bad = int(np.count_nonzero(live & ~finite))
        cand = np.flatnonzero(live & finite)
        if cand.size == 0:
            return cand, np.zeros(0, _F32), np.zeros(0, np.int64), n_bad
        # Official order: top NMS_PRE_MAXSIZE by score, greedy NMS, first NMS_POST_MAXSIZE kept.
        kept = K.nms_bev(
            boxes[cand, :7],
            scores[cand],
            float(post.nms_thresh),
            post.nms_pre_maxsize,
            post.nms_post_maxsize,
        )
        keep = cand[kept]
        return keep, scores[keep], labels[keep], n_bad


class _Source(NamedTuple):
    """The points entering an SA layer (or the head): xyz (N, 3), features (N, C) (None before
    SA1), the confidence logits of the layer before (next S-FPS weights), the hoisted first-layer
    terms of this layer's scales, and the raw input row each point is a copy of."""

    xyz: np.ndarray
    feats: Optional[np.ndarray]
    conf: Optional[np.ndarray]
    point_terms: Optional[List[np.ndarray]]
    origin: np.ndarray


class _Tap:
    """What :meth:`Detector.run_with_intermediates` adds to a run: it records tensors under the
    official case_a names and replaces stage inputs by given ones (layer-by-layer checks). The plain
    run's tap (``_NO_TAP``) is off: nothing is recorded or replaced, and it holds no state, so
    concurrent runs may share it."""

    def __init__(self, record: bool = False, overrides: Optional[Dict[str, np.ndarray]] = None):
        self._rec: Optional[Dict[str, np.ndarray]] = {} if record else None
        self._ov = dict(overrides or {})

    @property
    def on(self) -> bool:
        return self._rec is not None

    @property
    def recorded(self) -> Dict[str, np.ndarray]:
        return self._rec if self._rec is not None else {}

    def put(self, **tensors) -> None:
        if self._rec is not None:
            self._rec.update(tensors)

    def put_balls(self, tag: str, balls, inverse: Optional[np.ndarray]) -> None:
        """Each scale's groups (expanded to every centre through `inverse` when copies of one point
        were grouped once) and the MLP rows the scale ran."""
        if self._rec is None:
            return
        for s, (idx, cnt) in enumerate(balls):
            self._rec[f"{tag}_scale{s}_rows"] = np.asarray(int(cnt.sum()))
            self._rec[f"{tag}_scale{s}_idx"] = idx if inverse is None else idx[inverse]
            self._rec[f"{tag}_scale{s}_idx_cnt"] = cnt if inverse is None else cnt[inverse]

    def replace(self, key: str, value, dtype, *, flat: bool = False):
        """`value`, or the override given for `key` as a contiguous `dtype` array."""
        if key not in self._ov:
            return value
        v = np.ascontiguousarray(self._ov[key], dtype)
        return v.reshape(-1) if flat else v

    def replace_scales(self, key: str, pooled: List[np.ndarray]) -> List[np.ndarray]:
        """Record the scales' pooled features concatenated under `key`; return the override for
        `key` split into the same per-scale widths, else `pooled`."""
        if self._rec is not None:
            self._rec[key] = np.concatenate(pooled, axis=1)
        if key not in self._ov:
            return pooled
        ref = np.asarray(self._ov[key], _F32)
        cuts = np.cumsum([p.shape[1] for p in pooled])[:-1]
        return [np.ascontiguousarray(p) for p in np.split(ref, cuts, axis=1)]


_NO_TAP = _Tap()
