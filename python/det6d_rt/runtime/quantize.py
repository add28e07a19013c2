"""int8 calibration of an artifact: the activation scales of ``Detector(path, precision="int8")``.

The int8 mode (``det6d/mlp.h``, "int8 mode") runs every per-neighbour MLP that the fused C++ op
runs on quantised rows: weights s7 with one scale per output column (computed from the weights when
the Detector loads), activations u7 (0..127) with one *static* scale per layer input. Those scales
come from scans: :func:`calibrate` runs the fp32 Detector on a few scans, rebuilds each fused
scale's rows and layer outputs in numpy and keeps a high percentile of the positive values of
every layer input (``scale = percentile / 127``; values above saturate at 127). Static scales were
chosen over per-row ones by measurement: on the shipped model, 20 sim-slopes frames, RODS moved by
< 0.5 for the percentiles 99.9 / 99.99 / 100 alike (benchmarks/README.md, "Design measurements"),
and a per-row scale would cost a max-reduction pass over every row block.

With ``dense_stages=True`` (``det6d-rt calibrate --dense-stages``) the record also holds a scale
per layer of the wide dense layers whose outputs reach no sampler (``dense[graph][block]``: the
last SA layer's aggregation and head-point terms, the layer before it's next-layer terms — of their
feature channels: the xyz channels stay an fp32 prefix — and the head's shared layers;
``DenseStage.int8_calibrated``), from the same scans run through their fp32 dense form; the int8
mode then runs those on quantised rows too, the other dense layers in bf16 where the bf16 kernel
runs, else fp32 (``Detector.DENSE_BF16_IN_INT8``; all of them so without the field). The shipped
model's record has the field, by measurement: 0.60x -> 0.56x of fp32 on the AVX2 path of the Zen 5
EPYC, and no moderate 3D AP or RODS more than 0.33 under fp32 on any evaluation set; the earlier
aggregations were left out because in int8 they moved the next layers' sampled points and some
sets by more than the 0.5 AP budget (benchmarks/README.md, "Reduced precision"). A record with
scales for them (made before 25 Dec) still loads and runs them in int8.

The result is the artifact's ``int8_calibration.json`` (written by :func:`write_calibration` or
``det6d-rt calibrate ARTIFACT DATA``), tied to the MLP weights by their sha256: a re-exported
artifact needs a new calibration.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Tuple

import numpy as np

from .artifact import ArtifactError

CALIBRATION_FILE = "int8_calibration.json"
CALIBRATION_SCHEMA = 1
ACT_MAX = 127  # ops.mlp.INT8_ACT_MAX
# per layer input and scan: at most this many positive values are kept for the percentile
_SAMPLES = 1 << 20


def calibrate(artifact, scans: Iterable[Tuple[np.ndarray, Any]], *, percentile: float = 99.99,
              threads: Optional[int] = None, seed: int = 0,
              dense_stages: bool = False) -> Dict[str, Any]:
    """The calibration record of `artifact` from `scans`.

    Parameters
    ----------
    artifact : artifact folder, manifest or zoo name
    scans : iterable of ``(points (N, 4), calib or None)``; calib as in :meth:`Detector.run`
        (the camera crop of FOV models; the KITTI image size is assumed)
    percentile : of the positive values of each layer input, pooled over the scans (100 = max)
    dense_stages : also calibrate the dense stages' int8 blocks (``DenseStage.int8_calibrated``:
        the blocks whose outputs reach no sampler)

    Returns
    -------
    dict : the JSON record (``scales[graph][scale][layer]``, the weights' sha256, how it was made)
    """
    from .detector import Detector

    if not (isinstance(percentile, (int, float)) and 50 <= percentile <= 100):
        raise ValueError(f"percentile: expected a number in [50, 100], got {percentile!r}")
    det = Detector(artifact, num_threads=threads, fused_mlp="all")
    if not det._fused:
        # (an artifact with ONNX MLP graphs on a CPU without AVX2: they run in onnxruntime there)
        raise ValueError(
            f"{det.path}: no MLP of this artifact runs in the fused C++ op on this CPU, so there "
            "is nothing to calibrate; calibrate on an AVX2 machine or export with --no-mlp-graphs")
    mw = det.manifest["mlp_weights"]
    rng = np.random.default_rng(seed)
    pools: Dict[Tuple[str, int], List[List[np.ndarray]]] = {}

    def observe(graph, s, point_terms, center_terms, idx, cnt):
        n_layers = mw["mlps"][graph][s]
        if n_layers == 0:
            return
        mask = np.arange(idx.shape[1])[None, :] < cnt[:, None]
        x = np.maximum(point_terms[idx[mask]] - np.repeat(center_terms, cnt, axis=0), 0)
        pool = pools.setdefault((graph, s), [[] for _ in range(n_layers)])
        ws, bs = det._fused_layers[graph][s]  # the Detector's checked float32 layers
        _sample_layers(x, list(zip(ws, bs)), pool, rng)

    # The dense stages in their fp32 dense form (an artifact with ONNX graphs runs them in
    # onnxruntime otherwise: the same layers), each int8 block's input rows observed on the way.
    from .dense import DenseStage, load_dense_stages

    dpools: Dict[Tuple[str, str], List[List[np.ndarray]]] = {}
    if dense_stages:
        det._dense = load_dense_stages(det.manifest, det._arrays, list(mw.get("dense", {})), False)
    drng = np.random.default_rng(seed + 1)  # its own stream: the fused scales stay as without
    chosen = DenseStage.int8_calibrated(det.pipeline)
    for g, stage in (det._dense.items() if dense_stages else ()):
        for name, block in stage.blocks.items():
            spec = mw["dense"][g][name]
            if name not in chosen.get(g, ()):
                continue
            # hoisted terms: [xyz, features], the xyz channels an fp32 prefix (not quantised):
            # layer 0's input scale is its feature channels'
            k32 = DenseStage.XYZ_PREFIX if name in DenseStage.HOISTED else 0
            layers = [(det._arrays[f"{g}.{name}.l{k}.wt"].astype(np.float32),
                       det._arrays[f"{g}.{name}.l{k}.b"].astype(np.float32))
                      for k in range(int(spec["layers"]))]
            layers[0] = (layers[0][0][k32:], layers[0][1])
            pool = dpools.setdefault((g, name), [[] for _ in layers])

            def watch(*x, _real=block.parts, _layers=layers, _pool=pool, _k32=k32):
                h = np.concatenate([np.asarray(a, np.float32) for a in x], axis=1)[:, _k32:]
                _sample_layers(np.maximum(h, 0), _layers, _pool, drng)
                return _real(*x)

            block.parts = watch

    fov = bool(det.manifest["config"].get("DATA_CONFIG", {}).get("FOV_POINTS_ONLY", False))
    det._observer = observe
    n = 0
    for points, calib in scans:
        use = calib if fov else None
        det.run(points, calib=use, image_shape=(375, 1242) if use is not None else None)
        n += 1
    det._observer = None
    if n == 0:
        raise ValueError("scans: expected at least one scan")
    scales: Dict[str, List[List[float]]] = {}
    for g, per_scale in mw["mlps"].items():
        if g not in det._fused:
            continue
        scales[g] = [_to_scales(pools.get((g, s), [[] for _ in range(n_layers)]), percentile)
                     for s, n_layers in enumerate(per_scale)]
    rec = {
        "schema": CALIBRATION_SCHEMA,
        "weights_sha256": mw["sha256"],
        "act_max": ACT_MAX,
        "percentile": float(percentile),
        "scans": n,
        "scales": scales,
    }
    if dense_stages:
        dense: Dict[str, Dict[str, List[float]]] = {}
        for (g, name), pool in dpools.items():
            dense.setdefault(g, {})[name] = _to_scales(pool, percentile)
        rec["dense"] = dense
    return rec


def _sample_layers(x: np.ndarray, layers, pool: List[List[np.ndarray]], rng) -> None:
    """Walks non-negative rows `x` through the fp32 `layers` [(wt, b)], ReLU'd, adding to
    ``pool[l]`` (at most ``_SAMPLES`` drawn from) the positive values of layer l's input."""
    for l, (wt, b) in enumerate(layers):
        v = x[x > 0]
        if v.size > _SAMPLES:
            v = rng.choice(v, _SAMPLES, replace=False)
        pool[l].append(v.astype(np.float32))
        x = np.maximum(x @ wt + b, 0)


def _to_scales(pool: List[List[np.ndarray]], percentile: float) -> List[float]:
    """One scale per layer: the `percentile` of its pooled input values / ACT_MAX."""
    out = []
    for vals in pool:
        v = np.concatenate(vals) if vals else np.zeros(0, np.float32)
        top = float(np.percentile(v, percentile)) if v.size else 0.0
        # a layer input that never fired gets the unit scale (its codes stay 0 anyway)
        out.append(top / ACT_MAX if top > 0 else 1.0)
    return out


def write_calibration(artifact_dir, record: Dict[str, Any]) -> Path:
    """Write `record` as ``ARTIFACT/int8_calibration.json``; returns the path."""
    path = Path(artifact_dir) / CALIBRATION_FILE
    path.write_text(json.dumps(record, indent=1) + "\n")
    return path


def _read_record(manifest: Dict[str, Any]) -> Tuple[Path, Any]:
    """The artifact's calibration file and its parsed JSON (None when there is no file);
    ArtifactError naming the file when it cannot be read."""
    path = Path(manifest["_dir"]) / CALIBRATION_FILE
    if not path.is_file():
        return path, None
    try:
        return path, json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ArtifactError(f"{path}: cannot read the int8 calibration ({e})") from e


def load_calibration(manifest: Dict[str, Any]) -> Optional[Dict[str, List[np.ndarray]]]:
    """``{graph: [per scale (L,) float32 scales]}`` of the artifact's calibration, None when it has
    none. ArtifactError naming the file and the field when it is malformed or made for other
    weights."""
    path, rec = _read_record(manifest)
    if rec is None:
        return None
    if not isinstance(rec, dict) or rec.get("schema") != CALIBRATION_SCHEMA:
        raise ArtifactError(f"{path}: field 'schema': expected {CALIBRATION_SCHEMA}, got "
                            f"{rec.get('schema') if isinstance(rec, dict) else type(rec).__name__}")
    mw = manifest.get("mlp_weights") or {}
    if rec.get("weights_sha256") != mw.get("sha256"):
        raise ArtifactError(
            f"{path}: field 'weights_sha256' ({rec.get('weights_sha256')}) is not the sha256 of "
            f"this artifact's MLP weights ({mw.get('sha256')}): it was calibrated for other "
            "weights; run det6d-rt calibrate again")
    if rec.get("act_max") != ACT_MAX:
        raise ArtifactError(f"{path}: field 'act_max': expected {ACT_MAX}, got {rec.get('act_max')}")
    scales = rec.get("scales")
    if not isinstance(scales, dict):
        raise ArtifactError(f"{path}: field 'scales': expected an object of graphs")
    out = {}
    for g, per_scale in scales.items():
        layers = mw.get("mlps", {}).get(g)
        if layers is None:
            raise ArtifactError(f"{path}: field 'scales.{g}': not an MLP graph of the artifact")
        if not isinstance(per_scale, list) or len(per_scale) != len(layers):
            raise ArtifactError(f"{path}: field 'scales.{g}': expected {len(layers)} scales")
        rows = []
        for s, (vals, n_layers) in enumerate(zip(per_scale, layers)):
            ok = (isinstance(vals, list) and len(vals) == n_layers
                  and all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in vals))
            if not ok:
                raise ArtifactError(f"{path}: field 'scales.{g}[{s}]': expected {n_layers} positive "
                                    f"finite numbers, got {vals!r:.80}")
            rows.append(np.asarray(vals, np.float32))
        out[g] = rows
    return out


def load_dense_calibration(manifest: Dict[str, Any]) -> Optional[Dict[str, Dict[str, np.ndarray]]]:
    """``{graph: {block: (L,) float32 scales}}``: the int8 scales of the dense stages in the
    artifact's calibration; None without a calibration or without that field (an older record:
    the dense stages then run in fp32). ArtifactError naming the file and the field when it is
    malformed (the record's other fields: :func:`load_calibration`)."""
    from .dense import DenseStage

    path, rec = _read_record(manifest)
    dense = rec.get("dense") if isinstance(rec, dict) else None
    if dense is None:
        return None
    entries = (manifest.get("mlp_weights") or {}).get("dense", {})
    if not isinstance(dense, dict):
        raise ArtifactError(f"{path}: field 'dense': expected an object of graphs")
    out: Dict[str, Dict[str, np.ndarray]] = {}
    for g, blocks in dense.items():
        if g not in entries or not isinstance(blocks, dict):
            raise ArtifactError(f"{path}: field 'dense.{g}': not a dense stage of the artifact "
                                f"(expected one of {sorted(entries)}) or not an object of blocks")
        for b, vals in blocks.items():
            spec = entries[g].get(b)
            if spec is None or b not in DenseStage.INT8_BLOCKS:
                raise ArtifactError(f"{path}: field 'dense.{g}.{b}': not an int8 block of that "
                                    f"stage (expected one of {sorted(set(entries[g]) & set(DenseStage.INT8_BLOCKS))})")
            n8 = int(spec["layers"])
            ok = (isinstance(vals, list) and len(vals) == n8
                  and all(isinstance(v, (int, float)) and math.isfinite(v) and v > 0 for v in vals))
            if not ok:
                raise ArtifactError(f"{path}: field 'dense.{g}.{b}': expected {n8} positive "
                                    f"finite numbers, got {vals!r:.80}")
            out.setdefault(g, {})[b] = np.asarray(vals, np.float32)
    return out


def read_scans(folder, frames: int) -> List[Tuple[np.ndarray, Any]]:
    """The first `frames` scans of a KITTI-layout folder (``velodyne/*.bin``, ``calib/*.txt`` when
    present) for :func:`calibrate`."""
    from ..data.calib import Calibration
    from ..data.kitti import read_velodyne

    folder = Path(folder)
    bins = sorted((folder / "velodyne").glob("*.bin"))[:frames]
    if not bins:
        raise FileNotFoundError(f"{folder}: no velodyne/*.bin scans")
    out = []
    for b in bins:
        c = folder / "calib" / f"{b.stem}.txt"
        out.append((read_velodyne(b), Calibration.from_file(c) if c.is_file() else None))
    return out
