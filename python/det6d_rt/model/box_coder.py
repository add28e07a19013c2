"""Torch encode / decode of the point-wise box codes (DESIGN §5), official float32 arithmetic.

Mirrors the numpy coder of :mod:`det6d_rt.box_coder` (and the C++ ``ops.decode_boxes``) for the
Det6D code, and also covers the 3DSSD / SASA ``PointBinResidualCoder`` (30 columns, no pitch) and
the ``use_mean_size`` scaling. The coder is given as its :class:`det6d_rt.config.BoxCoderConfig`
(the mean sizes live there); the columns and the pitch / roll rules are read from its resolved
:class:`det6d_rt.box_code.BoxCode`, as every coder reads them:

* centre = point + code[0:3] (× mean diagonal / height with mean sizes); dims = exp(code[3:6]) (×
  mean);
* rz = (b + res[b]) · 2π/B with b = argmax of the bin logits (first maximum), **not wrapped**;
* Det6D ground-aware pitch: ry = −thr − factor·code[31] if sigmoid(code[30]) ≥ 0.5 else 0
  (``minus``: ry = factor·code[31]); not ground-aware: ry = code[30]; roll = 0 (the official
  decoder) unless ``roll: direct`` (our extension) adds a regressed roll column after the pitch.

Output boxes are (N, 9) ``[x, y, z, dx, dy, dz, rz, ry, rx]``; the 3DSSD coder gives ry = rx = 0.
"""

from __future__ import annotations

import math
from typing import Optional

import torch

from ..box_code import MIN_DIM, BoxCode
from ..config import BoxCoderConfig

__all__ = ["decode_boxes", "encode_boxes"]


def _mean_sizes(
    coder: BoxCoderConfig, classes: Optional[torch.Tensor], like: torch.Tensor) -> torch.Tensor:
    if classes is None:
        raise ValueError("pred_classes: required when use_mean_size is on")
    table = torch.tensor(coder.mean_size, dtype=like.dtype, device=like.device)
    return table[classes.long() - 1]


def decode_boxes(codes: torch.Tensor, points: torch.Tensor, coder: BoxCoderConfig,
                 pred_classes: Optional[torch.Tensor] = None) -> torch.Tensor:
    """codes (N, code_size) float32, points (N, 3) → boxes (N, 9) float32."""
    code = coder.code  # columns and rules (use_mean_size scales values, here below)
    if codes.ndim != 2 or codes.shape[1] != code.code_size:
        raise ValueError(f"codes: expected shape (N, {code.code_size}), got {tuple(codes.shape)}")
    if points.shape != (codes.shape[0], 3):
        raise ValueError(f"points: expected shape ({codes.shape[0]}, 3), got {tuple(points.shape)}")
    nb = code.angle_bin_num
    off, log_dims = codes[:, 0:3], codes[:, 3:6]
    if coder.use_mean_size:
        ms = _mean_sizes(coder, pred_classes, codes)
        diag = torch.sqrt(ms[:, 0:1] ** 2 + ms[:, 1:2] ** 2)
        xy = off[:, 0:2] * diag + points[:, 0:2]
        z = off[:, 2:3] * ms[:, 2:3] + points[:, 2:3]
        center = torch.cat([xy, z], dim=1)
        dims = torch.exp(log_dims) * ms
    else:
        center = off + points
        dims = torch.exp(log_dims)
    b = codes[:, 6:6 + nb].argmax(dim=1)
    res = codes[:, 6 + nb:6 + 2 * nb].gather(1, b[:, None])[:, 0]
    rz = (b.to(codes.dtype) + res) * (math.pi * 2.0 / float(nb))
    pitch = torch.zeros_like(rz)
    c0 = code.pitch_start
    if code.has_pitch_gate:
        thr, factor = code.threshold_rad, code.factor_rad
        r = codes[:, c0 + 1]
        p = r * factor if code.pitch == "ground_aware_minus" else -thr - r * factor
        pitch = torch.where(torch.sigmoid(codes[:, c0]) < 0.5, torch.zeros_like(p), p)
    elif code.pitch == "direct":
        pitch = codes[:, c0].clone()
    if code.roll == "direct":  # our extension: regressed roll after the pitch
        roll = codes[:, code.roll_start].clone()
    else:
        roll = torch.zeros_like(rz)
    return torch.cat([center, dims, rz[:, None], pitch[:, None], roll[:, None]], dim=1)


def encode_boxes(boxes: torch.Tensor, points: torch.Tensor, coder: BoxCoderConfig,
                 gt_classes: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Training targets: boxes (N, 7 or 9), points (N, 3) → codes (N, code_size) float32.

    Bin logit columns hold the one-hot bin, the residual column of that bin its residual (others 0);
    the Det6D slope columns hold the 0/1 label and the residual (0 where unlabelled), as the
    official encoder.
    """
    code: BoxCode = coder.code
    nb = code.angle_bin_num
    boxes = boxes.clone()
    boxes[:, 3:6] = torch.clamp_min(boxes[:, 3:6], MIN_DIM)
    if coder.use_mean_size:
        ms = _mean_sizes(coder, gt_classes, boxes)
        diag = torch.sqrt(ms[:, 0:1] ** 2 + ms[:, 1:2] ** 2)
        off = torch.cat([(boxes[:, 0:2] - points[:, 0:2]) / diag,
                         (boxes[:, 2:3] - points[:, 2:3]) / ms[:, 2:3]], 1)
        log_dims = torch.log(boxes[:, 3:6] / ms)
    else:
        off = boxes[:, 0:3] - points
        log_dims = torch.log(boxes[:, 3:6])
    delta = math.pi * 2.0 / float(nb)
    a = torch.remainder(boxes[:, 6], math.pi * 2.0)
    shifted = torch.remainder(a + delta / 2.0, math.pi * 2.0)
    b = torch.clamp((shifted / delta).floor(), max=nb - 1)
    res = (shifted - (b * delta + delta / 2.0)) / delta
    onehot = torch.zeros(boxes.shape[0], nb, dtype=boxes.dtype, device=boxes.device)
    onehot.scatter_(1, b.long()[:, None], 1.0)
    cols = [off, log_dims, onehot, onehot * res[:, None]]
    ry = boxes[:, 7] if boxes.shape[1] > 7 else torch.zeros_like(a)
    if code.has_pitch_gate:
        minus = code.pitch == "ground_aware_minus"
        thr, factor = code.threshold_rad, code.factor_rad
        label = ry.abs() > thr if minus else ry < -thr
        r = ry / factor if minus else (-thr - ry) / factor
        cols += [
            label.to(boxes.dtype)[:, None], torch.where(label, r, torch.zeros_like(r))[:, None]]
    elif code.pitch == "direct":
        cols.append(ry[:, None])
    if code.roll == "direct":
        cols.append((boxes[:, 8] if boxes.shape[1] > 8 else torch.zeros_like(a))[:, None])
    return torch.cat(cols, dim=1).to(torch.float32)
