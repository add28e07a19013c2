"""Losses of the Det6D / 3DSSD+SASA / 3DSSD vote head (DESIGN §11), torch.

:func:`compute_losses` takes the model's output dict (the training keys of ``Det6DModel.forward``),
the targets of :func:`det6d_rt.train.targets.assign_targets` and the model config, and returns the
total loss and every term as a float. Terms, normalisers and weights are those of the public De6D
``PointHeadBox6DVote.get_loss`` (SASA's ``PointHeadVote.get_loss`` for the 30-column coder), with
the keys of ``MODEL.POINT_HEAD.LOSS_CONFIG``. Term (what; divided by):

* ``point_loss_vote``: smooth-L1 (β) of vote_xyz − GT centre summed over x, y, z, on the vote
  candidates inside a GT box grown by VOTE_EXTRA_WIDTH; #vote positives.
* ``point_loss_cls``: ``WeightedBinaryCrossEntropy[WithCenterness]``, BCE with logits (mean over
  classes) against one-hot × centerness, on positives and negatives (ignored points weigh 0);
  #pos + #neg.
* ``point_loss_offset_reg``: smooth-L1 (β) of code columns 0:6 (centre offset, log size); #pos.
* ``point_loss_angle_cls``: cross entropy of the yaw-bin logits against the GT bin; #pos.
* ``point_loss_angle_reg``: smooth-L1 (β) of the residual of the GT bin; #pos.
* ``point_loss_pitch_cls`` (ground-aware coders): sigmoid focal (α 0.25, γ 2) of the slope logit
  against its 0/1 label, on positives; #pos.
* ``point_loss_pitch_reg``: ground-aware: smooth-L1 (β) of the pitch residual on *sloped*
  positives only; #sloped (the official sum / #pos re-weighted by #pos / #sloped). Direct pitch:
  on every positive; #pos.
* ``point_loss_roll_reg``: the direct roll column (``BoxCode.roll == "direct"``), as direct pitch
  (our extension; no yaml key selects it today); #pos.
* ``point_loss_iou`` (AXIS_ALIGNED_IOU_LOSS_REGULARIZATION): 1 − axis-aligned IoU of (centre,
  size) of the decoded box and the GT box; #pos.
* ``point_loss_corner`` (CORNER_LOSS_REGULARIZATION): yaw-only corners (x y z dx dy dz rz) of the
  decoded box vs GT, smooth-L1 (β = 1) summed over x, y, z per corner, the min with the
  180°-flipped GT *per corner*, mean over the 8 corners; #pos.
* ``point_loss_sasa_layer_i`` (LOSS_SASA_CONFIG): BCE (or focal) of the confidence logits of SA
  layer i against the 0/1 labels, ignored points weigh 0, × layer_weights[i]; #pos + #neg of
  that layer.

Counts are over the whole batch, clamped to >= 1 (official). ``#pos`` are the vote points with a
class label > 0. cls is normalised by the non-ignored points, not by #pos: the official code
does that (``cls_weights = positives + negatives``). ``point_loss_box`` is the sum of the box
terms, ``point_loss_sasa`` of the SASA terms; ``loss`` = vote + cls + box + sasa. Each term is
reported weighted (``LOSS_WEIGHTS``) and normalised, so the terms add up to ``loss``. β is
``LOSS_REG_CONFIG.beta`` (default 1/9, the official ``WeightedSmoothL1Loss``; ``WeightedL1Loss``
is β = 0). The IoU and corner terms are decoded on the positive rows only, so an overflowing
``exp`` of a background row's log size cannot put NaN into the gradient.

:class:`LossConfig` parses and validates ``MODEL.POINT_HEAD.LOSS_CONFIG`` (kept verbatim by
:mod:`det6d_rt.config`) with the key-path errors of the model sections. A missing
``LOSS_WEIGHTS`` key weighs 1.0 (the official head indexes the keys and would stop with a
KeyError instead). ``code_weights`` is not supported (an unknown key).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence, Tuple

import torch
import torch.nn.functional as F

from ..config import (  # the yaml-section mechanism of the model config, reused here
    ConfigError,
    Det6DConfig,
    _bool,
    _float,
    _key,
    _list,
    _opt,
    _parse,
    _section,
    _str,
)
from ..model.box_coder import decode_boxes

__all__ = [
    "LossWeights",
    "SASALossConfig",
    "LossConfig",
    "smooth_l1",
    "sigmoid_focal",
    "axis_aligned_iou_loss",
    "corner_loss",
    "yaw_corners",
    "compute_losses",
]

LOSS_PATH = "MODEL.POINT_HEAD.LOSS_CONFIG"
CLS_LOSSES = ("WeightedBinaryCrossEntropyWithCenterness", "WeightedBinaryCrossEntropy")
REG_LOSSES = ("WeightedSmoothL1Loss", "WeightedL1Loss")
SASA_FUNCS = ("BCE", "Focal")
FOCAL_ALPHA = 0.25  # the pitch classifier of PointHeadBox6DVote (hard-coded there)
FOCAL_GAMMA = 2.0


# --------------------------------------------------------------------------------------------------
# config


@dataclass(frozen=True)
class LossWeights:
    """``LOSS_CONFIG.LOSS_WEIGHTS``; a key left out weighs 1.0."""

    vote_reg_weight: float = _key("vote_reg_weight", _float, 1.0, "vote smooth-L1")
    point_cls_weight: float = _key("point_cls_weight", _float, 1.0, "vote-point classification")
    point_offset_reg_weight: float = _key(
        "point_offset_reg_weight", _float, 1.0, "centre offset + log size")
    point_angle_cls_weight: float = _key("point_angle_cls_weight", _float, 1.0, "yaw bin CE")
    point_angle_reg_weight: float = _key("point_angle_reg_weight", _float, 1.0, "yaw residual")
    point_pitch_cls_weight: float = _key(
        "point_pitch_cls_weight", _float, 1.0, "slope focal loss (ground-aware coders)")
    point_pitch_reg_weight: float = _key("point_pitch_reg_weight", _float, 1.0, "pitch residual")
    point_roll_reg_weight: float = _key(
        "point_roll_reg_weight", _float, 1.0, "direct roll column (our extension)")
    point_iou_weight: float = _key("point_iou_weight", _float, 1.0, "axis-aligned IoU")
    point_corner_weight: float = _key("point_corner_weight", _float, 1.0, "yaw-only corners")


@dataclass(frozen=True)
class SASALossConfig:
    """``LOSS_CONFIG.LOSS_SASA_CONFIG`` (SASA's ``PointSASALoss`` arguments)."""

    layer_weights: Tuple[float, ...] = _key(
        "layer_weights", _list(_float), doc="loss weight per SA layer (0 = no loss)")
    func: str = _key("func", _str, "BCE", "BCE | Focal")
    extra_width: Optional[Tuple[float, float, float]] = _key(
        "extra_width", _opt(_list(_float, 3)), None, "box growth (added to dx, dy, dz), metres")
    set_ignore_flag: bool = _key(
        "set_ignore_flag", _bool, False,
        "points in the grown box but not in the box are ignored (else positive)")


@dataclass(frozen=True)
class _ClsConfig:
    centerness_min: float = _key("centerness_min", _float, 0.0)
    centerness_max: float = _key("centerness_max", _float, 1.0)


@dataclass(frozen=True)
class _RegConfig:
    beta: float = _key("beta", _float, 1.0 / 9.0, "smooth-L1 change point")


@dataclass(frozen=True)
class _LossSection:
    loss_cls: str = _key("LOSS_CLS", _str, doc="|".join(CLS_LOSSES))
    loss_reg: str = _key("LOSS_REG", _str, "WeightedSmoothL1Loss", "|".join(REG_LOSSES))
    loss_cls_config: Optional[_ClsConfig] = _key("LOSS_CLS_CONFIG", _section(_ClsConfig), None)
    loss_reg_config: Optional[_RegConfig] = _key("LOSS_REG_CONFIG", _section(_RegConfig), None)
    loss_sasa_config: Optional[SASALossConfig] = _key(
        "LOSS_SASA_CONFIG", _section(SASALossConfig), None)
    axis_aligned_iou: bool = _key("AXIS_ALIGNED_IOU_LOSS_REGULARIZATION", _bool, False)
    corner: bool = _key("CORNER_LOSS_REGULARIZATION", _bool, False)
    loss_weights: LossWeights = _key("LOSS_WEIGHTS", _section(LossWeights), LossWeights())


@dataclass(frozen=True)
class LossConfig:
    """``MODEL.POINT_HEAD.LOSS_CONFIG``, parsed and validated (:meth:`from_config`)."""

    loss_cls: str = "WeightedBinaryCrossEntropyWithCenterness"
    beta: float = 1.0 / 9.0
    centerness_min: float = 0.0
    centerness_max: float = 1.0
    axis_aligned_iou: bool = False  # the official .get(..., False) defaults
    corner: bool = False
    weights: LossWeights = LossWeights()
    sasa: Optional[SASALossConfig] = None

    @property
    def centerness(self) -> bool:
        return "WithCenterness" in self.loss_cls

    @classmethod
    def from_config(cls, config: Det6DConfig) -> "LossConfig":
        """From a model config; ConfigError naming the key path on anything we cannot train."""
        return _loss_config(config)

    @classmethod
    def from_dict(cls, loss_config: Mapping, num_layers: int,
                  has_confidence: Sequence[bool]) -> "LossConfig":
        """From the raw ``LOSS_CONFIG`` mapping, for a backbone of `num_layers` SA layers."""
        p = LOSS_PATH
        s = _parse(_LossSection, loss_config, p)
        if s.loss_cls not in CLS_LOSSES:
            raise ConfigError(f"{p}.LOSS_CLS: expected one of {CLS_LOSSES}, got {s.loss_cls!r}")
        if s.loss_reg not in REG_LOSSES:
            raise ConfigError(f"{p}.LOSS_REG: expected one of {REG_LOSSES}, got {s.loss_reg!r}")
        beta = s.loss_reg_config.beta if s.loss_reg_config is not None else 1.0 / 9.0
        if s.loss_reg == "WeightedL1Loss":
            if s.loss_reg_config is not None:
                raise ConfigError(f"{p}.LOSS_REG_CONFIG: WeightedL1Loss takes no arguments")
            beta = 0.0
        if beta < 0:
            raise ConfigError(f"{p}.LOSS_REG_CONFIG.beta: expected >= 0, got {beta}")
        cc = s.loss_cls_config or _ClsConfig()
        if not 0.0 <= cc.centerness_min <= cc.centerness_max <= 1.0:
            raise ConfigError(
                f"{p}.LOSS_CLS_CONFIG: expected 0 <= centerness_min <= centerness_max <= 1, "
                f"got {cc.centerness_min}, {cc.centerness_max}")
        for f in dataclasses.fields(LossWeights):
            v = getattr(s.loss_weights, f.name)
            if v < 0:
                raise ConfigError(f"{p}.LOSS_WEIGHTS.{f.name}: expected >= 0, got {v}")
        sasa = s.loss_sasa_config
        if sasa is not None:
            q = f"{p}.LOSS_SASA_CONFIG"
            if sasa.func not in SASA_FUNCS:
                raise ConfigError(f"{q}.func: expected one of {SASA_FUNCS}, got {sasa.func!r}")
            if len(sasa.layer_weights) != num_layers:
                raise ConfigError(
                    f"{q}.layer_weights: expected {num_layers} values (one per SA layer), got "
                    f"{len(sasa.layer_weights)}")
            for i, (w, conf) in enumerate(zip(sasa.layer_weights, has_confidence)):
                if w < 0:
                    raise ConfigError(f"{q}.layer_weights[{i}]: expected >= 0, got {w}")
                if w > 0 and not conf:
                    raise ConfigError(
                        f"{q}.layer_weights[{i}]: SA layer {i} has no confidence MLP "
                        f"(CONFIDENCE_MLPS[{i}] is empty), expected weight 0, got {w}")
            if sasa.set_ignore_flag and sasa.extra_width is None:
                raise ConfigError(f"{q}.extra_width: required when set_ignore_flag is true")
            if sasa.extra_width is not None and any(e < 0 for e in sasa.extra_width):
                raise ConfigError(f"{q}.extra_width: expected values >= 0, got "
                                  f"{list(sasa.extra_width)}")
        return cls(loss_cls=s.loss_cls, beta=float(beta), centerness_min=cc.centerness_min,
                   centerness_max=cc.centerness_max, axis_aligned_iou=s.axis_aligned_iou,
                   corner=s.corner, weights=s.loss_weights, sasa=sasa)


@lru_cache(maxsize=16)
def _loss_config(config: Det6DConfig) -> LossConfig:
    # Cached: compute_losses is called every iteration with the same (frozen, hashable) config.
    lc = config.head.loss_config
    if lc is None:
        raise ConfigError(f"{LOSS_PATH}: required for training, the config has none")
    n = config.num_layers
    return LossConfig.from_dict(lc.value(), n, tuple(config.has_confidence(i) for i in range(n)))


# --------------------------------------------------------------------------------------------------
# loss functions (elementwise; no reduction)


def smooth_l1(diff: torch.Tensor, beta: float) -> torch.Tensor:
    """0.5·d²/β where |d| < β, else |d| − β/2; plain |d| for β < 1e-5 (official rule)."""
    n = diff.abs()
    if beta < 1e-5:
        return n
    return torch.where(n < beta, 0.5 * n * n / beta, n - 0.5 * beta)


def sigmoid_focal(logits: torch.Tensor, target: torch.Tensor, alpha: float = FOCAL_ALPHA,
                  gamma: float = FOCAL_GAMMA) -> torch.Tensor:
    """Sigmoid focal loss (α-balanced, ``(1 − p_t)^γ``) on logits against 0/1 (or soft) targets."""
    p = torch.sigmoid(logits)
    alpha_w = target * alpha + (1.0 - target) * (1.0 - alpha)
    pt = target * (1.0 - p) + (1.0 - target) * p
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    return alpha_w * pt.pow(gamma) * bce


def axis_aligned_iou_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(N, >=6) boxes → (N,) 1 − IoU of the axis-aligned boxes (centre, size); sizes and the union
    clamped to >= 1e-5 as the official ``get_axis_aligned_iou_loss_lidar``."""
    lp = pred[:, 3:6].clamp_min(1e-5)
    lg = gt[:, 3:6].clamp_min(1e-5)
    lo = torch.maximum(pred[:, 0:3] - lp / 2, gt[:, 0:3] - lg / 2)
    hi = torch.minimum(pred[:, 0:3] + lp / 2, gt[:, 0:3] + lg / 2)
    inter = (hi - lo).clamp_min(0).prod(dim=1)
    union = lp.prod(dim=1) + lg.prod(dim=1) - inter
    return 1.0 - inter / union.clamp_min(1e-5)


_TEMPLATE = ((1, 1, -1), (1, -1, -1), (-1, -1, -1), (-1, 1, -1),
             (1, 1, 1), (1, -1, 1), (-1, -1, 1), (-1, 1, 1))  # OpenPCDet corner order


def yaw_corners(boxes: torch.Tensor) -> torch.Tensor:
    """(N, >=7) → (N, 8, 3) corners of the box turned by its yaw only (pitch / roll ignored)."""
    t = torch.tensor(_TEMPLATE, dtype=boxes.dtype, device=boxes.device) * 0.5
    local = boxes[:, None, 3:6] * t[None]
    c, s = torch.cos(boxes[:, 6])[:, None], torch.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return torch.stack([x, y, local[..., 2]], dim=-1) + boxes[:, None, 0:3]


def corner_loss(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(N, >=7) decoded vs GT → (N,): yaw-only corners, smooth-L1 (β = 1) summed over x, y, z,
    min with the GT turned by 180° per corner, mean over the 8 corners (official)."""
    pc = yaw_corners(pred)
    flipped = gt[:, 0:7].clone()
    flipped[:, 6] = flipped[:, 6] + math.pi
    d0 = smooth_l1(pc - yaw_corners(gt), 1.0).sum(dim=2)
    d1 = smooth_l1(pc - yaw_corners(flipped), 1.0).sum(dim=2)
    return torch.minimum(d0, d1).mean(dim=1)


# --------------------------------------------------------------------------------------------------
# the head loss


def _need(d: Mapping, name: str, key: str):
    if key not in d:
        raise KeyError(f"{name}: expected key {key!r}, got keys {sorted(d)}")
    return d[key]


def _check(t, name: str, shape: Tuple[Optional[int], ...]) -> torch.Tensor:
    if not torch.is_tensor(t):
        raise TypeError(f"{name}: expected a torch tensor, got {type(t).__name__}")
    if t.ndim != len(shape) or any(s is not None and s != g for s, g in zip(shape, t.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(t.shape)}")
    return t


def compute_losses(out: Mapping[str, Any], targets: Mapping[str, Any],
                   config: Det6DConfig, *,
                   reduce_count: Optional[Callable[[torch.Tensor], torch.Tensor]] = None,
                   ) -> Tuple[torch.Tensor, Dict[str, float]]:
    """The training loss of one batch → (scalar tensor with the graph, {term: float}).

    `reduce_count` maps each normaliser (a count of positives / non-ignored rows of this batch) to
    the one to divide by; data-parallel training passes "sum over the processes / world size", so
    that N processes averaging their gradients train exactly like one process with the whole batch
    (the official code divides by each GPU's own counts, which weighs a frame by how many positives
    its GPU's other frames have). Counts are clamped to ≥ 1 after the reduction.

    `out` is the model's dict (``vote_xyz`` (B, M, 3), ``cls_logits`` (B·M, C), ``reg_codes``
    (B·M, code_size), ``sa_conf_logits`` list of (B, M_i) or None), `targets` the dict of
    :func:`det6d_rt.train.targets.assign_targets` for that output. Term names: module docstring;
    ``point_pos_num`` / ``vote_pos_num`` are the positive counts of the batch.
    """
    lc = LossConfig.from_config(config)
    coder = config.coder
    layout = coder.layout()
    w = lc.weights
    votes = _check(_need(out, "out", "vote_xyz"), "out['vote_xyz']", (None, None, 3))
    b, m = votes.shape[0], votes.shape[1]
    n = b * m
    cls_logits = _check(_need(out, "out", "cls_logits"), "out['cls_logits']",
                        (n, config.num_class))
    reg = _check(_need(out, "out", "reg_codes"), "out['reg_codes']", (n, coder.code_size))
    t_vote_lab = _check(_need(targets, "targets", "vote_labels"), "targets['vote_labels']", (n,))
    t_vote = _check(_need(targets, "targets", "vote_targets"), "targets['vote_targets']", (n, 3))
    t_cls = _check(_need(targets, "targets", "cls_labels"), "targets['cls_labels']", (n,))
    t_ctr = _check(_need(targets, "targets", "centerness"), "targets['centerness']", (n,))
    t_reg = _check(_need(targets, "targets", "reg_targets"), "targets['reg_targets']",
                   (n, coder.code_size))
    t_box = _check(_need(targets, "targets", "box_targets"), "targets['box_targets']", (n, 9))
    terms: Dict[str, torch.Tensor] = {}
    beta = lc.beta

    def norm(count: torch.Tensor, dtype) -> torch.Tensor:
        c = count.to(dtype)
        if reduce_count is not None:
            c = reduce_count(c.detach())
        return c.clamp_min(1.0)

    vote_flat = votes.reshape(n, 3)

    # vote: smooth-L1 on the candidates inside a (grown) GT box, / #vote positives
    vpos = t_vote_lab > 0
    n_vpos = norm(vpos.sum(), votes.dtype)
    terms["point_loss_vote"] = (
        smooth_l1(vote_flat[vpos] - t_vote[vpos], beta).sum() / n_vpos * w.vote_reg_weight)

    # cls: BCE (mean over classes) × (pos + neg), / (#pos + #neg)
    pos = t_cls > 0
    cls_w = (t_cls >= 0).to(cls_logits.dtype)
    onehot = torch.zeros_like(cls_logits)
    rows = torch.nonzero(pos, as_tuple=True)[0]
    onehot[rows, t_cls[rows] - 1] = 1.0
    if lc.centerness:
        scaled = lc.centerness_min + (lc.centerness_max - lc.centerness_min) * t_ctr
        onehot = onehot * scaled[:, None].to(onehot.dtype)
    bce = F.binary_cross_entropy_with_logits(cls_logits, onehot, reduction="none").mean(dim=1)
    terms["point_loss_cls"] = (
        (bce * cls_w).sum() / norm(cls_w.sum(), cls_w.dtype) * w.point_cls_weight)

    # box terms on the positive rows, / #pos
    n_pos = norm(pos.sum(), reg.dtype)
    rp, rt = reg[pos], t_reg[pos]
    terms["point_loss_offset_reg"] = (
        smooth_l1(rp[:, 0:6] - rt[:, 0:6], beta).sum() / n_pos * w.point_offset_reg_weight)
    b0, b1 = layout["bin_logits"]
    r0, r1 = layout["bin_residuals"]
    gt_bin = rt[:, b0:b1].argmax(dim=1)
    terms["point_loss_angle_cls"] = (
        F.cross_entropy(rp[:, b0:b1], gt_bin, reduction="sum") / n_pos * w.point_angle_cls_weight)
    res_p = rp[:, r0:r1].gather(1, gt_bin[:, None])[:, 0]
    res_t = rt[:, r0:r1].gather(1, gt_bin[:, None])[:, 0]
    terms["point_loss_angle_reg"] = (
        smooth_l1(res_p - res_t, beta).sum() / n_pos * w.point_angle_reg_weight)
    if "pitch_logit" in layout:
        g = layout["pitch_logit"][0]
        pr = layout["pitch_residual"][0]
        terms["point_loss_pitch_cls"] = (
            sigmoid_focal(rp[:, g], rt[:, g]).sum() / n_pos * w.point_pitch_cls_weight)
        sloped = rt[:, g] > 0
        n_sloped = norm(sloped.sum(), reg.dtype)
        terms["point_loss_pitch_reg"] = (
            smooth_l1(rp[sloped, pr] - rt[sloped, pr], beta).sum() / n_sloped
            * w.point_pitch_reg_weight)
    elif "pitch" in layout:
        c = layout["pitch"][0]
        terms["point_loss_pitch_reg"] = (
            smooth_l1(rp[:, c] - rt[:, c], beta).sum() / n_pos * w.point_pitch_reg_weight)
    if "roll" in layout:
        c = layout["roll"][0]
        terms["point_loss_roll_reg"] = (
            smooth_l1(rp[:, c] - rt[:, c], beta).sum() / n_pos * w.point_roll_reg_weight)
    if (lc.axis_aligned_iou or lc.corner) and bool(pos.any()):
        pred_classes = None
        if coder.use_mean_size:
            pred_classes = cls_logits[pos].argmax(dim=1) + 1
        boxes = decode_boxes(rp, vote_flat[pos], coder, pred_classes)
        gt = t_box[pos]
        if lc.axis_aligned_iou:
            terms["point_loss_iou"] = (
                axis_aligned_iou_loss(boxes, gt).sum() / n_pos * w.point_iou_weight)
        if lc.corner:
            terms["point_loss_corner"] = (
                corner_loss(boxes, gt).sum() / n_pos * w.point_corner_weight)
    elif lc.axis_aligned_iou or lc.corner:
        # No positive: the official head skips these terms; keep the names (0) for the logs.
        zero = reg.sum() * 0.0
        if lc.axis_aligned_iou:
            terms["point_loss_iou"] = zero
        if lc.corner:
            terms["point_loss_corner"] = zero
    box_names = [k for k in terms if k not in ("point_loss_vote", "point_loss_cls")]
    terms["point_loss_box"] = sum((terms[k] for k in box_names), reg.new_zeros(()))
    total = terms["point_loss_vote"] + terms["point_loss_cls"] + terms["point_loss_box"]

    # SASA layers
    if lc.sasa is not None:
        logits_list = _need(out, "out", "sa_conf_logits")
        labels_list = _need(targets, "targets", "sa_labels")
        if len(labels_list) != len(logits_list):
            raise ValueError(f"targets['sa_labels']: expected {len(logits_list)} layers (as "
                             f"out['sa_conf_logits']), got {len(labels_list)}")
        sasa_terms: List[torch.Tensor] = []
        for i, (lg, lab) in enumerate(zip(logits_list, labels_list)):
            if lg is None or lab is None or lc.sasa.layer_weights[i] == 0:
                continue
            _check(lab, f"targets['sa_labels'][{i}]", tuple(lg.shape))
            x, y = lg.reshape(-1), lab.reshape(-1)
            wt = (y >= 0).to(x.dtype)
            tgt = (y > 0).to(x.dtype)
            if lc.sasa.func == "BCE":
                li = F.binary_cross_entropy_with_logits(x, tgt, reduction="none")
            else:
                li = sigmoid_focal(x, tgt)
            li = (li * wt).sum() / norm(wt.sum(), wt.dtype) * lc.sasa.layer_weights[i]
            terms[f"point_loss_sasa_layer_{i}"] = li
            sasa_terms.append(li)
        terms["point_loss_sasa"] = sum(sasa_terms, reg.new_zeros(()))
        total = total + terms["point_loss_sasa"]
    report = {k: float(v.detach()) for k, v in terms.items()}
    report["point_pos_num"] = float(pos.sum())
    report["vote_pos_num"] = float(vpos.sum())
    report["loss"] = float(total.detach())
    return total, report
