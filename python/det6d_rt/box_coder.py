"""The Det6D point-wise box code (DESIGN.md §5): layout, numpy encoder (training targets), decoder.

This is the official ``PointBinResidual6DCoder`` of De6D with ``use_mean_size = False`` (the only
mode the Det6D config uses), plus the variants the official class offers and one extension (roll),
all selected by :class:`~det6d_rt.box_code.BoxCode` (the leaf module every coder reads its
layout from). The compiled decoder :func:`det6d_rt.ops.decode_boxes` is
the fast path; :func:`decode_boxes_numpy` here is its plain mirror (same float32 arithmetic) and
:func:`encode_boxes` builds targets. The torch head (branch ``model``) mirrors this module.

Code layout of one row, ``B = angle_bin_num`` (official default B = 12 → 32 columns)::

    columns        meaning                              decode (float32)
    [0, 3)         centre offset from the vote point, m centre = point + code
    [3, 6)         log of (dx, dy, dz)                  dims = exp(code)
    [6, 6+B)       yaw-bin logits                       b = argmax (first maximum on ties)
    [6+B, 6+2B)    yaw residual of every bin, bin units rz = (b + res[b]) * (2π/B), NOT wrapped
    pitch block, after column 6+2B, by ``pitch``:
      "ground_aware"        2 cols [gate g, res r]  ry = -thr - factor*r if sigmoid(g) >= 0.5 else 0
      "ground_aware_minus"  2 cols [gate g, res r]  ry = factor*r        if sigmoid(g) >= 0.5 else 0
      "direct"              1 col  [ry]             ry = code (radians)
      "none"                0 cols                  ry = 0 (3DSSD / SASA PointBinResidualCoder)
    roll block, after the pitch block, by ``roll``:
      "none"                0 cols                  rx = 0 (the official decoder)
      "direct"              1 col  [rx]             rx = code (radians)  (our extension)

``thr`` = ``threshold_deg`` (official 10°), ``factor`` = ``factor_deg`` (official 45°), in radians.
Official default: ``pitch="ground_aware", roll="none"``: columns 30 (gate logit) and 31 (residual).
The gate is the float32 sigmoid compared with 0.5, as the official ``sigmoid(g) < 0.5 ⇒ pitch 0``:
sigmoid(0) = 0.5 exactly, so g = 0 is *pitched*; because 1 + exp(-g) rounds to 2 in float32 for
tiny negative g, every g > -1.788e-7 (= -ln(1 + 1.5·2⁻²³)) is pitched as well — torch and the C++
decoder do the same, given a correctly rounded float32 exp.

Encoding (training targets; float32 output, computed in float64):

* offset = centre - point; log dims with dims clamped to >= ``MIN_DIM`` (1e-5 m, the official clamp,
  so that a degenerate label never gives log(0));
* yaw: a = rz mod 2π, shifted = (a + δ/2) mod 2π with δ = 2π/B, b = floor(shifted / δ) (clipped to
  B - 1 when rounding puts shifted/δ at B), res = (shifted - (b δ + δ/2)) / δ ∈ [-0.5, 0.5);
  target columns: one-hot(b) in the logit columns, res at column 6+B+b and 0 in the other residuals;
* "ground_aware": label = ry < -thr, res = (-thr - ry)/factor where labelled else 0;
  "ground_aware_minus": label = |ry| > thr, res = ry/factor where labelled else 0;
  "direct": ry; "none": no column. Roll "direct": rx.
* The gate label is written as 0/1 (what the classification loss wants). ``as_logits=True`` writes
  ±``TARGET_LOGIT`` instead, so that ``decode(encode(b, as_logits=True))`` reproduces ``b`` (a 0/1
  label would decode as sigmoid(0) = 0.5 ⇒ pitched).

What survives a round trip: centre, dims (>= MIN_DIM), rz modulo 2π (decoded in [-δ/2, 2π - δ/2)),
ry for ry < -thr or ry = 0 ("ground_aware"), |ry| > thr or 0 ("minus"), any ry ("direct"), only
ry = 0 ("none"); rx only with roll "direct".
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from .box_code import MIN_DIM, PITCH_MODES, ROLL_MODES, BoxCode
from .ops._validate import check_finite

__all__ = [
    "MIN_DIM",
    "TARGET_LOGIT",
    "PITCH_MODES",
    "ROLL_MODES",
    "BoxCode",
    "encode_boxes",
    "decode_boxes_numpy",
]

TARGET_LOGIT = 10.0  # |logit| written for the gate label by encode_boxes(as_logits=True)


def _check_pair(a: np.ndarray, an: str, width, points: np.ndarray) -> None:
    widths = width if isinstance(width, tuple) else (width,)
    if not (a.ndim == 2 and a.shape[1] in widths):
        exp = " or ".join(f"(N, {w})" for w in widths)
        raise ValueError(f"{an}: expected shape {exp}, got {tuple(a.shape)}")
    if points.shape != (a.shape[0], 3):
        raise ValueError(f"points: expected shape ({a.shape[0]}, 3), got {tuple(points.shape)}")


def encode_boxes(
    boxes, points, config: Optional[BoxCode] = None, *, as_logits: bool = False
) -> np.ndarray:
    """Encode boxes (N, 7 | 9) relative to points (N, 3) → codes (N, config.code_size) float32."""
    cfg = config or BoxCode()
    b = np.asarray(boxes, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    _check_pair(b, "boxes", (7, 9), p)
    check_finite(b, "boxes")
    check_finite(p, "points")
    n = b.shape[0]
    ry = b[:, 7] if b.shape[1] == 9 else np.zeros(n)
    rx = b[:, 8] if b.shape[1] == 9 else np.zeros(n)
    nb = cfg.angle_bin_num
    delta = 2.0 * np.pi / nb
    code = np.zeros((n, cfg.code_size), dtype=np.float64)
    code[:, 0:3] = b[:, 0:3] - p
    code[:, 3:6] = np.log(np.maximum(b[:, 3:6], MIN_DIM))
    angle = np.mod(b[:, 6], 2.0 * np.pi)
    shifted = np.mod(angle + delta / 2.0, 2.0 * np.pi)
    cls = np.minimum(np.floor(shifted / delta), nb - 1).astype(np.int64)
    res = (shifted - (cls * delta + delta / 2.0)) / delta
    rows = np.arange(n)
    code[rows, 6 + cls] = 1.0
    code[rows, 6 + nb + cls] = res
    thr, factor = cfg.threshold_rad, cfg.factor_rad
    c0 = cfg.pitch_start
    if cfg.pitch == "direct":
        code[:, c0] = ry
    elif cfg.has_pitch_gate:
        if cfg.pitch == "ground_aware":
            label = ry < -thr
            pres = np.where(label, (-thr - ry) / factor, 0.0)
        else:
            label = np.abs(ry) > thr
            pres = np.where(label, ry / factor, 0.0)
        code[:, c0] = np.where(label, TARGET_LOGIT, -TARGET_LOGIT) if as_logits else label
        code[:, c0 + 1] = pres
    if cfg.roll == "direct":
        code[:, cfg.roll_start] = rx
    return code.astype(np.float32)


def decode_boxes_numpy(codes, points, config: Optional[BoxCode] = None) -> np.ndarray:
    """Decode codes (n, code_size) at points (n, 3) → boxes (n, 9), in float32 like the official code.

    Plain numpy mirror of :func:`det6d_rt.ops.decode_boxes` (the fast path, a C++ op).
    """
    cfg = config or BoxCode()
    c = np.asarray(codes, dtype=np.float32)
    p = np.asarray(points, dtype=np.float32)
    _check_pair(c, "codes", cfg.code_size, p)
    n, nb = c.shape[0], cfg.angle_bin_num
    f32 = np.float32
    out = np.zeros((n, 9), dtype=np.float32)
    out[:, 0:3] = c[:, 0:3] + p
    out[:, 3:6] = np.exp(c[:, 3:6])
    b = np.argmax(c[:, 6:6 + nb], axis=1)
    res = c[np.arange(n), 6 + nb + b]
    out[:, 6] = (b.astype(np.float32) + res) * f32(2.0 * np.pi / nb)
    c0 = cfg.pitch_start
    if cfg.pitch == "direct":
        out[:, 7] = c[:, c0]
    elif cfg.has_pitch_gate:
        # exp in float64 rounded once to float32 = a correctly rounded float32 exp (numpy's own
        # float32 exp may be 1 ulp off, which moves the gate boundary); exp(-g) = inf for g << 0
        # gives gate 0, as intended.
        with np.errstate(over="ignore"):
            e = np.exp(-c[:, c0].astype(np.float64)).astype(np.float32)
            gate = f32(1.0) / (f32(1.0) + e)
        r = c[:, c0 + 1]
        if cfg.pitch == "ground_aware":
            pitch = f32(-cfg.threshold_rad) - r * f32(cfg.factor_rad)
        else:
            pitch = r * f32(cfg.factor_rad)
        out[:, 7] = np.where(gate >= f32(0.5), pitch, f32(0.0))
    if cfg.roll == "direct":
        out[:, 8] = c[:, cfg.roll_start]
    return out
