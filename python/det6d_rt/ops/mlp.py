"""Fused per-neighbour MLP + max pool of one set-abstraction scale (DESIGN.md §7.1-§7.3).

One op replaces ``group_ragged_hoisted`` → ReLU → the scale's dense layers → ``segment_max`` for the
small MLPs where onnxruntime's per-call overheads dominate: rows of a few centres at a time go
through every layer in cache and are max-pooled in the last layer's epilogue, so no ``(T, C)``
intermediate is written. Outputs equal that chain up to float summation order. ``pack_mlp`` packs
the layers once (reusable, immutable); ``center_terms`` forms the per-centre hoisted terms
``c · W_xᵀ`` the op subtracts. ``pack_mlp_int8`` packs the same layers for the int8 mode: weights
quantised per output column, activations per layer with calibrated scales, exact int32 sums (the
arithmetic: ``det6d/mlp.h``, "int8 mode"); ``pack_mlp_bf16`` for the bf16 mode (rows and weights
rounded to bfloat16, float32 sums; AMX where the CPU has it, "bf16 mode" there);
``mlp_max_hoisted`` runs any packed form.
"""

from __future__ import annotations

import numbers
from typing import Optional, Sequence

import numpy as np

from .. import _ext
from ._validate import as_array, check_int, shape_str
from .neighbors import _ints

__all__ = [
    "center_terms",
    "mlp_bf16_path",
    "mlp_int8_path",
    "mlp_max_hoisted",
    "mlp_max_has_fast_path",
    "pack_mlp",
    "pack_mlp_bf16",
    "pack_mlp_int8",
]

PackedMlp = _ext.PackedMlp
PackedMlpInt8 = _ext.PackedMlpInt8
PackedMlpBf16 = _ext.PackedMlpBf16
# The int8 mode's ranges (det6d/mlp.h): activations 0..127, weights -64..64.
INT8_ACT_MAX = 127
INT8_WEIGHT_MAX = 64


def _layers(value, name: str) -> list:
    """`value` as a list of per-layer arrays; TypeError naming `name` if it is not a sequence."""
    want = f"{name}: expected a sequence of float32 arrays (one per layer)"
    if value is None or isinstance(value, (str, bytes, numbers.Number, np.generic)):
        raise TypeError(f"{want}, got {type(value).__name__} {value!r:.60}")
    try:
        return list(value)
    except TypeError as e:
        raise TypeError(f"{want}, got {type(value).__name__}") from e


def pack_mlp(weights: Sequence[np.ndarray], biases: Sequence[np.ndarray], c0: Optional[int] = None):
    """Pack dense ReLU layers once for :func:`mlp_max_hoisted` (reuse it across calls/threads).

    Parameters
    ----------
    weights : sequence of (C_{l-1}, C_l) float32
        Transposed weights ``W_lᵀ`` of the layers after the hoisted one (may be empty); every layer
        is followed by a ReLU.
    biases : sequence of (C_l,) float32
    c0 : int, optional
        Input width; required when `weights` is empty, else ``weights[0].shape[0]``.

    Returns
    -------
    PackedMlp
        Immutable; ``in_width``, ``out_width``, ``num_layers``.
    """
    c0, ws, bs = _checked_layers(weights, biases, c0)
    return _ext.PackedMlp(c0, ws, bs)


def _checked_layers(weights, biases, c0):
    """(c0, weights, biases) as float32 arrays whose widths chain; errors name the argument."""
    weights, biases = _layers(weights, "weights"), _layers(biases, "biases")
    if len(weights) != len(biases):
        raise ValueError(
            f"biases: expected one bias per weight ({len(weights)}), got {len(biases)}"
        )
    if c0 is None:
        if not weights:
            raise ValueError("c0: required when there are no layers")
        c0 = int(np.shape(weights[0])[0]) if np.ndim(weights[0]) == 2 else 0
    c0 = check_int(c0, "c0", low=1)
    ws, bs = [], []
    cin = c0
    for l, (w, b) in enumerate(zip(weights, biases)):
        w = as_array(w, f"weights[{l}]", np.float32, ndims=(2,), expected=f"({cin}, C)")
        if w.shape[0] != cin or w.shape[1] < 1:
            raise ValueError(
                f"weights[{l}]: expected shape ({cin}, C) with C >= 1 (chaining the widths), got "
                f"{shape_str(w.shape)}"
            )
        cin = w.shape[1]
        b = as_array(b, f"biases[{l}]", np.float32, ndims=(1,), expected=f"({cin},)")
        if b.shape[0] != cin:
            raise ValueError(f"biases[{l}]: expected shape ({cin},), got {shape_str(b.shape)}")
        ws.append(w)
        bs.append(b)
    return c0, ws, bs


def pack_mlp_int8(weights, biases, act_scales, c0: Optional[int] = None, fp32_prefix: int = 0):
    """Pack dense ReLU layers for the int8 mode of :func:`mlp_max_hoisted`.

    Parameters
    ----------
    weights, biases, c0 : as :func:`pack_mlp` (at least one layer)
    act_scales : (L,) positive float
        Scale of each layer's input rows (layer 0: the gathered ``relu(point_terms - center_terms)``
        rows; layer l: layer l-1's ReLU output), so that a value x is stored as
        ``rint(min(x / s, 127))``; values above ``127 s`` saturate. Calibrate them on scans
        (:func:`det6d_rt.runtime.quantize.calibrate`).
    fp32_prefix : for the dense form of one layer only (``_ext.mlp_dense``, the int8 dense
        stages): the first k input channels and their weights stay float32, their products added
        to the quantised layer's float32 output (``det6d/mlp.h``) — for [xyz, features] rows, whose
        xyz 7 bits would not hold. ``act_scales[0]`` and ``weights(0)`` are the other channels'.

    Returns
    -------
    PackedMlpInt8
        Immutable; ``in_width``, ``out_width``, ``num_layers``, ``act_scale(l)``, and
        ``weights(l)`` → (the quantised (C_{l-1}, C_l) int8 weights, their (C_l,) column scales).
    """
    c0, ws, bs = _checked_layers(weights, biases, c0)
    if not ws:
        raise ValueError("weights: the int8 mode expects at least one layer after the hoisted one")
    sc = as_array(act_scales, "act_scales", np.float32, ndims=(1,), expected=f"({len(ws)},)",
                  finite=False)
    if sc.shape != (len(ws),):
        raise ValueError(
            f"act_scales: expected shape ({len(ws)},) (one per layer), got {shape_str(sc.shape)}"
        )
    if not (np.all(np.isfinite(sc)) and np.all(sc > 0)):
        raise ValueError(f"act_scales: expected positive finite scales, got {sc.tolist()}")
    k = check_int(fp32_prefix, "fp32_prefix", low=0)
    return _ext.PackedMlpInt8(c0, ws, bs, sc, k)


def pack_mlp_bf16(weights, biases, c0: Optional[int] = None):
    """Pack dense ReLU layers for the bf16 mode of :func:`mlp_max_hoisted` (weights rounded to
    bfloat16, round to nearest even; no calibration).

    Parameters
    ----------
    weights, biases, c0 : as :func:`pack_mlp` (at least one layer)

    Returns
    -------
    PackedMlpBf16
        Immutable; ``in_width``, ``out_width``, ``num_layers``.
    """
    c0, ws, bs = _checked_layers(weights, biases, c0)
    if not ws:
        raise ValueError("weights: the bf16 mode expects at least one layer after the hoisted one")
    return _ext.PackedMlpBf16(c0, ws, bs)


def mlp_max_hoisted(
    point_terms,
    center_terms,
    indices,
    counts,
    weights,
    biases: Optional[Sequence[np.ndarray]] = None,
    out: Optional[np.ndarray] = None,
) -> np.ndarray:
    """Max pool over each group of ``relu(... relu(relu(point_terms[j] - center_terms[m]) @ W_1ᵀ +
    b_1) ...)``.

    Parameters
    ----------
    point_terms : (N, C0) float32
        Hoisted first layer of the source points, ``W_x p + W_f f + b``.
    center_terms : (M, C0) float32
        Hoisted first layer of the centres, ``W_x c``.
    indices : (M, K) integer
        Neighbour indices (``ball_query`` layout); only the first ``counts[m]`` of a row are used,
        and they must lie in [0, N).
    counts : (M,) integer
        Real hits per group, in [0, K].
    weights : sequence of (C_{l-1}, C_l) float32, or a :func:`pack_mlp` / :func:`pack_mlp_int8` /
        :func:`pack_mlp_bf16` result (the latter two: the int8 / bf16 modes)
        Transposed weights ``W_lᵀ`` of the layers after the hoisted one (may be empty); every
        layer is followed by a ReLU.
    biases : sequence of (C_l,) float32
        With a weight sequence; None with a packed MLP.
    out : (M, C_L) float32, optional
        Buffer to write the result into (and return).

    Returns
    -------
    (M, C_L) float32
        0 for an empty group (``counts[m] == 0``).
    """
    point_terms = as_array(
        point_terms, "point_terms", np.float32, ndims=(2,), expected="(N, C0)", finite=False
    )
    c0 = point_terms.shape[1]
    if isinstance(weights, (PackedMlp, PackedMlpInt8, PackedMlpBf16)):
        if biases is not None:
            raise ValueError("biases: expected None with a packed MLP (its biases are packed)")
        mlp = weights
        if mlp.in_width != c0:
            raise ValueError(
                f"point_terms: expected shape (N, {mlp.in_width}) (the MLP's input width), got "
                f"{shape_str(point_terms.shape)}"
            )
    else:
        mlp = pack_mlp(weights, [] if biases is None else biases, c0=c0)
    center_terms = as_array(
        center_terms, "center_terms", np.float32, ndims=(2,), expected=f"(M, {c0})", finite=False
    )
    if center_terms.shape[1] != c0:
        raise ValueError(
            f"center_terms: expected shape (M, {c0}) (C0 of point_terms), got "
            f"{shape_str(center_terms.shape)}"
        )
    m = center_terms.shape[0]
    indices = _ints(indices, "indices", 2, f"({m}, K)")
    if indices.shape[0] != m or indices.shape[1] < 1:
        raise ValueError(
            f"indices: expected shape ({m}, K) with K >= 1, got {shape_str(indices.shape)}"
        )
    counts = _ints(counts, "counts", 1, f"({m},)")
    if counts.shape[0] != m:
        raise ValueError(f"counts: expected shape ({m},), got {shape_str(counts.shape)}")
    if out is not None and not (
        isinstance(out, np.ndarray) and out.dtype == np.float32 and out.flags.c_contiguous
    ):
        raise TypeError("out: expected a C-contiguous float32 array")
    return _ext.mlp_max_hoisted(point_terms, center_terms, indices, counts, mlp, out)


def center_terms(xyz, wx) -> np.ndarray:
    """Per-centre terms of a hoisted first layer, ``c · W_xᵀ``.

    Parameters
    ----------
    xyz : (M, 3) float32
        Centres.
    wx : (3, C) float32
        ``W_xᵀ``: the first layer's xyz columns, transposed.

    Returns
    -------
    (M, C) float32
        ``(x * wx[0] + y * wx[1]) + z * wx[2]``, rounded in that order (bit for bit the numpy
        expression).
    """
    xyz = as_array(xyz, "xyz", np.float32, ndims=(2,), last=3, expected="(M, 3)", finite=False)
    wx = as_array(wx, "wx", np.float32, ndims=(2,), expected="(3, C)", finite=False)
    if wx.shape[0] != 3:
        raise ValueError(f"wx: expected shape (3, C), got {shape_str(wx.shape)}")
    return _ext.center_terms(xyz, wx)


def mlp_bf16_path() -> str:
    """``"amx-bf16"``, ``"avx512-bf16"`` or ``"portable"``: the bf16 kernel on this CPU
    (``DET6D_ISA`` caps it)."""
    return str(_ext.mlp_bf16_path())


def mlp_int8_path() -> str:
    """``"avx512-vnni"``, ``"avx-vnni"`` (AVX2 with the VEX form of vpdpbusd: Intel Alder Lake,
    N100, Sierra Forest class CPUs), ``"avx2"`` or ``"portable"``: the int8 kernel on this CPU
    (``DET6D_ISA`` caps it: ``avx2`` is the plain AVX2 kernel, ``avx2-vnni`` keeps AVX-VNNI; all
    give the same bits)."""
    return str(_ext.mlp_int8_path())


def mlp_max_has_fast_path() -> bool:
    """True when :func:`mlp_max_hoisted` runs a vectorised (AVX-512 or AVX2) kernel on this CPU."""
    return bool(_ext.mlp_max_has_fast_path())
