"""The Det6D / 3DSSD(+SASA) network in PyTorch, with the official module names and data flow.

State-dict keys and shapes equal the official OpenPCDet ones (DESIGN §3), e.g.
``backbone_3d.SA_modules.0.mlps.0.0.weight`` (Conv2d), ``point_head.reg_layers.3.weight`` (Conv1d),
plus the ``global_step`` buffer, so official checkpoints load strictly. Module interfaces use the
official layouts with a batch axis: xyz (B, N, 3), features (B, C, N); a forward takes one frame
(N, F) or a batch (B, N, F) of preprocessed frames.

Two formulations of the grouped per-neighbour MLPs compute the same function (eval mode):

* ``grouping="ragged"`` (default; the one that trains, predicts and exports): the distinct hits
  only, first layer hoisted, channels-last matmuls, segment max (:mod:`det6d_rt.model.ragged`,
  DESIGN §7); the un-grouped MLPs (aggregation, confidence, vote, shared FC, cls, reg) also run as
  channels-last matmuls on the (B·M, C) rows. In train mode its BN statistics are taken over the
  distinct rows, not the official padded columns (the ragged module docstring says how they differ).
* ``grouping="padded"``: the official NCHW formulation, grouped features (B, 3 + C, M, K) with
  ``[dx, dy, dz, f]``, d = neighbour − centre (not divided by the radius), Conv2d MLP, the output
  zeroed where the group is empty (count mask), max over K. Kept as the baseline of
  ``benchmarks/bench_train.py`` and of the gradient-equality test.

Point ops (FPS, ball query) run per frame on host numpy copies of xyz (indices carry no gradient)
from :mod:`det6d_rt.model.point_ops` (C++ when built, else numpy); their indices go back to the
tensors' device, so a model on CUDA runs its MLPs there.

Every forward can record the intermediate tensors named in the case_a README (numpy, official
layouts with the batch axis first, indices int32) into a dict, and can be forced to use given
sample / group indices, so parity is checked layer by layer.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..config import Det6DConfig, Scale
from . import point_ops, ragged
from .box_coder import decode_boxes

__all__ = ["Det6DModel", "SAModule", "HeadSAModule", "VoteHead", "Backbone", "build_model",
           "GROUPINGS"]

Record = Optional[Dict[str, np.ndarray]]
Force = Optional[Dict[str, np.ndarray]]

GROUPINGS = ("ragged", "padded")
_TAGS = {"d-fps": "dfps", "s-fps": "sfps", "f-fps": "ffps"}


def _mlp2d(widths) -> nn.Sequential:
    layers: List[nn.Module] = []
    for a, b in zip(widths[:-1], widths[1:]):
        layers += [nn.Conv2d(a, b, kernel_size=1, bias=False), nn.BatchNorm2d(b), nn.ReLU()]
    return nn.Sequential(*layers)


def _mlp1d(c_in: int, widths) -> nn.Sequential:
    layers: List[nn.Module] = []
    for w in widths:
        layers += [nn.Conv1d(c_in, w, kernel_size=1, bias=False), nn.BatchNorm1d(w), nn.ReLU()]
        c_in = w
    return nn.Sequential(*layers)


def _prediction_mlp(c_in: int, hidden, c_out: int) -> nn.Sequential:
    """Conv1d-BN-ReLU blocks, then a plain Conv1d with bias (vote / confidence / cls / reg)."""
    seq = _mlp1d(c_in, hidden)
    seq.append(nn.Conv1d(hidden[-1] if hidden else c_in, c_out, kernel_size=1, bias=True))
    return seq


def _np(t: torch.Tensor) -> np.ndarray:
    t = t.detach()
    if t.dtype in (torch.bfloat16, torch.float16):  # autocast outputs: numpy has no bfloat16
        t = t.float()
    return t.cpu().numpy()


def _frames(t: torch.Tensor) -> List[np.ndarray]:
    """(B, N, 3) tensor → per-frame contiguous float32 host arrays (the point ops' input)."""
    arr = _np(t)
    return [np.ascontiguousarray(arr[b], dtype=np.float32) for b in range(arr.shape[0])]


def _check_grouping(grouping: str) -> str:
    if grouping not in GROUPINGS:
        raise ValueError(f"grouping: expected one of {GROUPINGS}, got {grouping!r}")
    return grouping


def _rows(x: torch.Tensor) -> torch.Tensor:
    """(B, C, M) official layout → (B·M, C) channels-last rows (free when x is a rows view)."""
    b, c, m = x.shape
    return x.permute(0, 2, 1).reshape(b * m, c)


def _official(rows: torch.Tensor, b: int) -> torch.Tensor:
    """(B·M, C) rows → (B, C, M) official layout (a view)."""
    return rows.view(b, -1, rows.shape[1]).permute(0, 2, 1)


def _query(xyz_f: List[np.ndarray], ctr_f: List[np.ndarray], scale: Scale, key: str,
           rec: Record, force: Force) -> Tuple[List[np.ndarray], List[np.ndarray]]:
    """Ball / shell query per frame (or the forced indices) → per-frame idx (M, k), cnt (M,)."""
    n_b, m = len(ctr_f), ctr_f[0].shape[0]
    if force is not None and key in force:
        idx_all = np.asarray(force[key]).reshape(n_b, m, scale.k).astype(np.int64)
        cnt_all = np.asarray(force[key + "_cnt"]).reshape(n_b, m).astype(np.int64)
        idx, cnt = list(idx_all), list(cnt_all)
    else:
        idx, cnt = [], []
        for p, c in zip(xyz_f, ctr_f):
            i, n = point_ops.ball_query(p, c, scale.r_out, scale.k, scale.r_in)
            idx.append(i)
            cnt.append(n)
    if rec is not None:
        rec[key + "_cnt"] = np.stack(cnt).astype(np.int32)
        rec[key] = np.stack(idx).astype(np.int32)
    return idx, cnt


def _group_and_pool(xyz: torch.Tensor, features: Optional[torch.Tensor], new_xyz: torch.Tensor,
                    scales: List[Scale], mlps: nn.ModuleList, rec: Record, name: str,
                    force: Force, grouping: str) -> torch.Tensor:
    """Multi-scale grouping + shared MLP + masked max.

    xyz (B, N, 3), new_xyz (B, M, 3); features: ragged (B·N, C) rows | None, padded (B, C, N) |
    None. Returns ragged (B·M, Σ scale outputs) rows, padded (B, Σ scale outputs, M).
    """
    n_b, n, _ = xyz.shape
    m = new_xyz.shape[1]
    xyz_f, ctr_f = _frames(xyz), _frames(new_xyz)
    dev = xyz.device
    pooled = []
    if grouping == "ragged":
        x_src = xyz.reshape(n_b * n, 3)
        if features is not None:
            x_src = torch.cat([x_src, features], dim=1)
        centres = new_xyz.reshape(n_b * m, 3)
        for s, (scale, mlp) in enumerate(zip(scales, mlps)):
            idx, cnt = _query(xyz_f, ctr_f, scale, f"{name}_scale{s}_idx", rec, force)
            groups = ragged.ragged_groups(idx, cnt, n, dev)
            if rec is not None:
                rec[f"{name}_scale{s}_rows"] = np.int64(groups.rows)
            pooled.append(ragged.ragged_mlp_max(mlp, x_src, centres, groups))
        return torch.cat(pooled, dim=1)
    ctr_t = new_xyz.transpose(1, 2).unsqueeze(-1)  # (B, 3, M, 1)
    for s, (scale, mlp) in enumerate(zip(scales, mlps)):
        idx, cnt = _query(xyz_f, ctr_f, scale, f"{name}_scale{s}_idx", rec, force)
        idx_t = torch.from_numpy(np.stack(idx)).to(dev)  # (B, M, K)
        bidx = torch.arange(n_b, device=dev)[:, None, None]
        grouped = xyz[bidx, idx_t].permute(0, 3, 1, 2) - ctr_t  # (B, 3, M, K)
        if features is not None:
            grouped = torch.cat(
                [grouped, features.permute(0, 2, 1)[bidx, idx_t].permute(0, 3, 1, 2)], dim=1)
        out = mlp(grouped)
        mask = torch.from_numpy(np.stack(cnt) > 0).to(out.dtype).to(dev)[:, None, :, None]
        out = out * mask
        pooled.append(F.max_pool2d(out, kernel_size=[1, out.size(3)]).squeeze(-1))
    return torch.cat(pooled, dim=1)


def _run_mlp(seq: nn.Sequential, x: torch.Tensor, grouping: str) -> torch.Tensor:
    """An un-grouped Conv1d MLP: ragged on (R, C) rows, padded on (B, C, M) as the official."""
    return ragged.rows_forward(seq, x) if grouping == "ragged" else seq(x)


class SAModule(nn.Module):
    """A backbone SA layer (official ``PointnetSAModuleFSMSG``): sampling, shells, MLPs, agg."""

    def __init__(self, config: Det6DConfig, i: int, grouping: str = "ragged"):
        super().__init__()
        self.index = i
        self.grouping = _check_grouping(grouping)
        plan = config.plan()  # the one resolved plan (det6d-export and the runtime read it too)
        self.samplers = list(plan.layers[i].samplers)
        self.scales = list(plan.layers[i].scales)
        self.weight_gamma = plan.weight_gamma
        ch = config.channels()[i]
        self.mlps = nn.ModuleList(_mlp2d(s.widths) for s in self.scales)
        sa = config.sa
        self.aggregation_mlp = (
            _mlp1d(ch.pre_agg, sa.aggregation_mlps[i]) if config.has_aggregation(i) else None)
        self.confidence_mlp = (
            _prediction_mlp(ch.out, sa.confidence_mlps[i], 1) if config.has_confidence(i) else None)

    def _sample_frame(self, xyz_np: np.ndarray, feats: Optional[torch.Tensor],
                      scores: Optional[torch.Tensor], rec: Record, name: str) -> np.ndarray:
        parts = []
        for j, s in enumerate(self.samplers):
            sl = xyz_np[s.start:s.stop]
            if s.method == "d-fps":
                loc = point_ops.furthest_point_sample(sl, s.count)
            elif s.method == "s-fps":
                if scores is None:
                    raise ValueError(f"{name}: s-fps needs the previous layer's confidence logits")
                w = scores[s.start:s.stop].float().sigmoid() ** self.weight_gamma
                if rec is not None:
                    rec.setdefault(f"{name}_sample{j}_sfps_weights", []).append(_np(w))
                loc = point_ops.weighted_furthest_point_sample(
                    sl, np.ascontiguousarray(_np(w), dtype=np.float32), s.count)
            else:  # f-fps on the layer's input features
                if feats is None:
                    raise ValueError(f"{name}: f-fps needs point features")
                f = np.ascontiguousarray(_np(feats[s.start:s.stop]), dtype=np.float32)
                loc = point_ops.feature_furthest_point_sample(sl, f, s.count, self.weight_gamma)
            if rec is not None:
                rec.setdefault(f"{name}_sample{j}_{_TAGS[s.method]}_local_idx", []).append(
                    loc.astype(np.int32))
            parts.append(loc + s.start)
        return np.concatenate(parts)

    def sample(
        self, xyz: torch.Tensor, features: Optional[torch.Tensor], scores: Optional[torch.Tensor],
        rec: Record = None, name: str = "sa",
    ) -> np.ndarray:
        """(B, M) int64 sampled indices into each frame's layer input, samplers concatenated.

        xyz (B, N, 3), features (B, C, N) | None, scores (B, N) | None; sampling runs per frame.
        """
        sub: Optional[Dict[str, list]] = {} if rec is not None else None
        out = []
        for b, xyz_np in enumerate(_frames(xyz)):
            fb = features[b].t() if features is not None else None
            sb = scores[b] if scores is not None else None
            out.append(self._sample_frame(xyz_np, fb, sb, sub, name))
        if rec is not None and sub is not None:
            for k, v in sub.items():
                rec[k] = np.stack(v)
        return np.stack(out)

    def forward(
        self, xyz: torch.Tensor, features: Optional[torch.Tensor],
        scores: Optional[torch.Tensor] = None, rec: Record = None, name: str = "sa",
        force: Force = None,
    ):
        """xyz (B, N, 3), features (B, C, N) | None, scores (B, N) | None →
        new_xyz (B, M, 3), new_features (B, C', M), new_scores (B, M) | None."""
        n_b = xyz.shape[0]
        key = f"{name}_sample_idx"
        if force is not None and key in force:
            idx = np.asarray(force[key]).reshape(n_b, -1).astype(np.int64)
        else:
            idx = self.sample(xyz, features, scores, rec, name)
        if rec is not None:
            rec[key] = idx.astype(np.int32)
        idx_t = torch.from_numpy(idx).to(xyz.device)
        new_xyz = torch.gather(xyz, 1, idx_t[:, :, None].expand(-1, -1, 3))
        if rec is not None:
            rec[f"{name}_xyz"] = _np(new_xyz)
        g = self.grouping
        feats_in = _rows(features) if (features is not None and g == "ragged") else features
        feats = _group_and_pool(xyz, feats_in, new_xyz, self.scales, self.mlps, rec, name, force, g)
        if self.aggregation_mlp is not None:
            if rec is not None:
                rec[f"{name}_features_pre_agg"] = _np(_official(feats, n_b) if g == "ragged"
                                                      else feats)
            feats = _run_mlp(self.aggregation_mlp, feats, g)
        new_scores = None
        if self.confidence_mlp is not None:
            new_scores = _run_mlp(self.confidence_mlp, feats, g)
            new_scores = new_scores.view(n_b, -1) if g == "ragged" else new_scores.squeeze(1)
            if rec is not None:
                rec[f"{name}_conf_logits"] = _np(new_scores)
        if g == "ragged":
            feats = _official(feats, n_b)
        if rec is not None:
            rec[f"{name}_features"] = _np(feats)
        return new_xyz, feats, new_scores


class Backbone(nn.Module):
    """``backbone_3d``: the SA layers (official ``PointNet2FSMSG`` without FP modules)."""

    def __init__(self, config: Det6DConfig, grouping: str = "ragged"):
        super().__init__()
        self.SA_modules = nn.ModuleList(
            SAModule(config, i, grouping) for i in range(config.num_layers))

    def forward(self, xyz, features, rec: Record = None, force: Force = None):
        """xyz (B, N, 3), features (B, C, N) | None → last xyz (B, M, 3), features (B, C, M), and
        per layer its sampled xyz (B, M_i, 3) and confidence logits (B, M_i) | None."""
        scores = None
        sa_xyz, sa_conf = [], []
        for i, sa in enumerate(self.SA_modules):
            xyz, features, scores = sa(xyz, features, scores, rec=rec, name=f"sa{i}", force=force)
            sa_xyz.append(xyz)
            sa_conf.append(scores)
        return xyz, features, sa_xyz, sa_conf


class HeadSAModule(nn.Module):
    """``point_head.SA_module``: plain balls around the vote points, MLPs, masked max."""

    def __init__(self, config: Det6DConfig, grouping: str = "ragged"):
        super().__init__()
        self.grouping = _check_grouping(grouping)
        self.scales = list(config.plan().head.scales)
        self.mlps = nn.ModuleList(_mlp2d(s.widths) for s in self.scales)

    def forward(self, xyz, features, new_xyz, rec: Record = None, force: Force = None):
        """xyz (B, N, 3), new_xyz (B, M, 3); features ragged (B·N, C) rows, padded (B, C, N) →
        ragged (B·M, C') rows, padded (B, C', M)."""
        return _group_and_pool(
            xyz, features, new_xyz, self.scales, self.mlps, rec, "head_sa", force, self.grouping)


class VoteHead(nn.Module):
    """``point_head``: vote layer, head SA, shared FC, cls and reg layers, box decode."""

    def __init__(self, config: Det6DConfig, grouping: str = "ragged"):
        super().__init__()
        self.config = config
        self.grouping = _check_grouping(grouping)
        h = config.head
        hc = config.head_channels()
        c_in = hc["vote"][0]
        self.sample_range = tuple(h.sample_range)
        self.register_buffer(
            "_max_translation",
            torch.tensor(h.vote_config.max_translation_range, dtype=torch.float32),
            persistent=False)
        self.vote_layers = _prediction_mlp(c_in, h.vote_config.vote_fc, 3)
        self.SA_module = HeadSAModule(config, grouping)
        self.shared_fc_layer = _mlp1d(hc["sa_out"][0], h.shared_fc)
        self.cls_layers = _prediction_mlp(h.shared_fc[-1], h.cls_fc, config.num_class)
        self.reg_layers = _prediction_mlp(h.shared_fc[-1], h.reg_fc, config.coder.code_size)

    def forward(
        self, xyz, features, rec: Record = None, force: Force = None) -> Dict[str, torch.Tensor]:
        """xyz (B, N, 3), features (B, C, N) of the last SA layer → head outputs (rows b·M + m)."""
        g = self.grouping
        n_b = xyz.shape[0]
        a, b = self.sample_range
        cand_xyz = xyz[:, a:b, :].contiguous()
        lim = self._max_translation
        if g == "ragged":
            f_rows = _rows(features)  # (B·N, C)
            n = xyz.shape[1]
            cand_rows = f_rows.view(n_b, n, -1)[:, a:b].reshape(-1, f_rows.shape[1])
            raw = ragged.rows_forward(self.vote_layers, cand_rows).view(n_b, -1, 3)
            off = torch.min(torch.max(raw, -lim), lim)  # (B, M, 3)
            raw_rec, off_rec = raw.permute(0, 2, 1), off.permute(0, 2, 1)
        else:
            cand_feat = features[:, :, a:b].contiguous()
            raw_rec = self.vote_layers(cand_feat)  # (B, 3, M)
            lim3 = lim[None, :, None]
            off_rec = torch.min(torch.max(raw_rec, -lim3), lim3)
            off = off_rec.permute(0, 2, 1)
            f_rows = features
        vote_xyz = cand_xyz + off
        if rec is not None:
            rec["vote_candidate_xyz"] = _np(cand_xyz)
            rec["vote_offsets_raw"] = _np(raw_rec)
            rec["vote_offsets_clamped"] = _np(off_rec)
            rec["vote_xyz"] = _np(vote_xyz)
        head_feat = self.SA_module(xyz, f_rows, vote_xyz, rec=rec, force=force)
        n_cls, n_code = self.config.num_class, self.config.coder.code_size
        if g == "ragged":
            shared = ragged.rows_forward(self.shared_fc_layer, head_feat)
            cls = ragged.rows_forward(self.cls_layers, shared)
            reg = ragged.rows_forward(self.reg_layers, shared)
            head_rec, shared_rec = _official(head_feat, n_b), _official(shared, n_b)
        else:
            shared = self.shared_fc_layer(head_feat)
            cls = self.cls_layers(shared).permute(0, 2, 1).reshape(-1, n_cls).contiguous()
            reg = self.reg_layers(shared).permute(0, 2, 1).reshape(-1, n_code).contiguous()
            head_rec, shared_rec = head_feat, shared
        scores = torch.sigmoid(cls)
        pred_classes = cls.max(dim=-1)[1] + 1 if self.config.coder.use_mean_size else None
        boxes = decode_boxes(reg, vote_xyz.reshape(-1, 3), self.config.coder, pred_classes)
        if rec is not None:
            rec["head_sa_features"] = _np(head_rec)
            rec["head_shared_fc_features"] = _np(shared_rec)
            rec["head_cls_logits"] = _np(cls)
            rec["head_reg_codes"] = _np(reg)
            rec["head_box_preds"] = _np(boxes)
            rec["head_cls_scores"] = _np(scores)
        return {
            "vote_xyz": vote_xyz, "cls_logits": cls, "cls_scores": scores, "reg_codes": reg,
            "boxes": boxes, "vote_candidate_xyz": cand_xyz, "vote_offsets": off}


class Det6DModel(nn.Module):
    """The whole detector for frames of ``config.num_points`` points (from a Det6DConfig).

    ``grouping`` selects the formulation of the grouped MLPs ("ragged", the default, or the
    official "padded"); both hold the same parameters, and the attribute can be switched on a built
    model (``model.grouping = "padded"``).
    """

    def __init__(self, config: Det6DConfig, grouping: str = "ragged"):
        super().__init__()
        config.validate()
        self.config = config
        self.register_buffer("global_step", torch.zeros(1, dtype=torch.long))
        self.backbone_3d = Backbone(config, grouping)
        self.point_head = VoteHead(config, grouping)
        self._grouping = _check_grouping(grouping)

    @property
    def grouping(self) -> str:
        return self._grouping

    @grouping.setter
    def grouping(self, value: str) -> None:
        self._grouping = _check_grouping(value)
        for mod in self.modules():
            if isinstance(mod, (SAModule, HeadSAModule, VoteHead)):
                mod.grouping = value

    @staticmethod
    def split_points(points) -> Tuple[torch.Tensor, Optional[torch.Tensor]]:
        """(N, 3 + C) or (B, N, 3 + C) array/tensor → xyz (B, N, 3), features (B, C, N) | None
        (official layouts; B = 1 for one frame). A tensor keeps its device (and float64)."""
        if not torch.is_tensor(points):
            points = np.asarray(points, dtype=np.float32)
        # float64 tensors stay float64 (a model converted with .double(): the tests' reference
        # precision); everything else runs in float32
        keep64 = torch.is_tensor(points) and points.dtype == torch.float64
        p = points if keep64 else torch.as_tensor(points, dtype=torch.float32)
        if p.ndim == 2:
            p = p[None]
        if p.ndim != 3 or p.shape[2] < 3:
            raise ValueError(f"points: expected shape (N, >=3) or (B, N, >=3), got "
                             f"{tuple(p.shape)}")
        xyz = p[:, :, 0:3].contiguous()
        feats = p[:, :, 3:].permute(0, 2, 1).contiguous() if p.shape[2] > 3 else None
        return xyz, feats

    def forward(self, points, rec: Record = None, force: Force = None) -> Dict[str, torch.Tensor]:
        """points (N, F) or (B, N, F) float32 (N = config.num_points, preprocessed) → dict:

        ``vote_xyz`` (B, M, 3), ``vote_candidate_xyz`` (B, M, 3), ``vote_offsets`` (B, M, 3)
        (clamped); ``cls_logits`` / ``cls_scores`` (B·M, num_class), ``reg_codes`` (B·M, code),
        ``boxes`` (B·M, 9), rows frame-major (b·M + m); ``sa_xyz`` list over SA layers of
        (B, M_i, 3), ``sa_conf_logits`` list of (B, M_i) or None (no confidence MLP).
        """
        n_expected = self.config.num_points
        n_feat = self.config.data_config.num_point_features
        shape = tuple(points.shape)
        if len(shape) not in (2, 3) or shape[-2:] != (n_expected, n_feat) or (
                len(shape) == 3 and shape[0] < 1):
            raise ValueError(f"points: expected shape ({n_expected}, {n_feat}) or "
                             f"(B, {n_expected}, {n_feat}) (preprocessed), got {shape}")
        xyz, feats = self.split_points(points)
        dev = self.global_step.device  # numpy input to a model on CUDA: its device
        xyz = xyz.to(dev)
        feats = feats.to(dev) if feats is not None else None
        if rec is not None:
            arr = _np(points) if torch.is_tensor(points) else np.asarray(points)
            rec["input_points"] = arr.astype(np.float32, copy=True)
        xyz, feats, sa_xyz, sa_conf = self.backbone_3d(xyz, feats, rec=rec, force=force)
        out = self.point_head(xyz, feats, rec=rec, force=force)
        out["sa_xyz"] = sa_xyz
        out["sa_conf_logits"] = sa_conf
        return out


def build_model(config: Det6DConfig, grouping: str = "ragged") -> Det6DModel:
    """A model in eval mode with freshly initialised weights (PyTorch defaults)."""
    return Det6DModel(config, grouping).eval()
