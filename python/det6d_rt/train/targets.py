"""Training targets of the vote head (DESIGN §11, ``ASSIGN_METHOD: mask``), torch, no gradient.

:func:`assign_targets` labels one batch of model output against the GT boxes of each frame, with
the semantics of the public De6D ``PointHeadBox6DVote`` / SASA ``PointHeadVote``:

* **vote**: a vote *candidate* (``vote_candidate_xyz``) inside a GT box grown by
  ``TARGET_CONFIG.VOTE_EXTRA_WIDTH`` regresses its vote to that box's centre. The growth is added
  to (dx, dy, dz) as the official ``enlarge_box3d`` does, i.e. half of it on each side.
* **cls / box**: a *vote point* (``vote_xyz``) inside a GT box and closer than
  ``GT_CENTRAL_RADIUS`` (official default 2 m when the key is absent) to its centre is positive
  (label = the GT class, 1-based); inside but farther: ignored (-1); elsewhere 0. A positive
  gets the encoded box (:func:`encode_box_targets`, the exact inverse of the model decoder), the GT
  box itself (for the IoU / corner losses) and its 3-D centerness (:func:`centerness`).
* **SASA** (``LOSS_SASA_CONFIG``): the sampled points of each SA layer that has confidence logits
  and a non-zero layer weight: inside a GT box → 1; with ``set_ignore_flag``, inside the box grown
  by ``extra_width`` (added to the dims) but not the box → -1; else 0. This test is the official
  **7-DoF** one (pitch and roll of the GT box set to 0), as DESIGN §11 states.

Every other point-in-box test uses the full 9-DoF pose (R = Rx·Ry·Rz, DESIGN §2), in float64: De6D
does so too (``points_in_boxes3d`` of the 9-column boxes, a convex-hull test). A point inside two
boxes goes to the first (lowest index) box; De6D's hull loop keeps the last one — GT boxes do not
overlap, so this only matters for degenerate labels. 7-column GT boxes mean pitch = roll = 0.

Targets (all rows frame-major, row ``b·M + m``, on the device of ``out['vote_xyz']``):

=================  ==================  =====================================================
key                shape, dtype        meaning
=================  ==================  =====================================================
``vote_labels``    (B·M,) int64        1: candidate inside a grown GT box, 0: not
``vote_targets``   (B·M, 3) float32    centre of that box (0 where label 0)
``cls_labels``     (B·M,) int64        GT class 1..C (positive), 0 (negative), -1 (ignored)
``centerness``     (B·M,) float32      3-D centerness of a positive vote point, 0 elsewhere
``reg_targets``    (B·M, code) float32 encoded GT box of a positive, 0 elsewhere
``box_targets``    (B·M, 9) float32    the GT box of a positive, 0 elsewhere
``sa_labels``      list per SA layer   (B, M_i) int64 1 / 0 / -1, or None where the layer has
                                       no confidence logits, no SASA config or weight 0
=================  ==================  =====================================================
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence, Tuple

import torch

from ..config import BoxCoderConfig, ConfigError, Det6DConfig
from ..model.box_coder import encode_boxes as _encode_codes
from .losses import LossConfig

__all__ = [
    "rotation_matrices",
    "points_to_box_frame",
    "points_in_boxes",
    "first_box",
    "centerness",
    "encode_box_targets",
    "assign_targets",
]

TARGET_PATH = "MODEL.POINT_HEAD.TARGET_CONFIG"
_TOL = 1e-9  # metres: faces inclusive, same tolerance as data.augment.points_in_boxes_mask


def _boxes9(boxes: torch.Tensor, name: str = "boxes") -> torch.Tensor:
    if boxes.ndim != 2 or boxes.shape[1] not in (7, 9):
        raise ValueError(f"{name}: expected shape (G, 7) or (G, 9), got {tuple(boxes.shape)}")
    if boxes.shape[1] == 7:
        boxes = torch.cat([boxes, boxes.new_zeros(boxes.shape[0], 2)], dim=1)
    return boxes


def rotation_matrices(boxes: torch.Tensor) -> torch.Tensor:
    """(G, 7 | 9) boxes → (G, 3, 3) R = Rx(rx)·Ry(ry)·Rz(rz) (box frame → LiDAR frame)."""
    b = _boxes9(boxes)
    one, zero = torch.ones_like(b[:, 6]), torch.zeros_like(b[:, 6])

    def mat(rows):
        return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)

    cz, sz = torch.cos(b[:, 6]), torch.sin(b[:, 6])
    cy, sy = torch.cos(b[:, 7]), torch.sin(b[:, 7])
    cx, sx = torch.cos(b[:, 8]), torch.sin(b[:, 8])
    rz = mat([[cz, -sz, zero], [sz, cz, zero], [zero, zero, one]])
    ry = mat([[cy, zero, sy], [zero, one, zero], [-sy, zero, cy]])
    rx = mat([[one, zero, zero], [zero, cx, -sx], [zero, sx, cx]])
    return rx @ ry @ rz


def points_to_box_frame(points: torch.Tensor, boxes: torch.Tensor) -> torch.Tensor:
    """points (N, 3), boxes (G, 7 | 9) → (N, G, 3) coordinates Rᵀ(p − c) in each box's frame."""
    b = _boxes9(boxes)
    rot = rotation_matrices(b)
    d = points[:, None, :3] - b[None, :, 0:3]
    return torch.einsum("ngj,gjk->ngk", d, rot)  # row vector d·R = (Rᵀ d)ᵀ


def points_in_boxes(points: torch.Tensor, boxes: torch.Tensor,
                    extra_width: Optional[Sequence[float]] = None) -> torch.Tensor:
    """(N, G) bool: point n inside box g, full 9-DoF pose, faces inclusive, in float64.

    ``extra_width`` (3,) is added to (dx, dy, dz) first (the official ``enlarge_box3d``: half on
    each side).
    """
    return _points_in_boxes(points, boxes, [extra_width])[0]


def _points_in_boxes(points: torch.Tensor, boxes: torch.Tensor,
                     extra_widths: Sequence[Optional[Sequence[float]]]) -> List[torch.Tensor]:
    # One (N, G) mask per growth. Only the (point, box) pairs within the bounding sphere of the
    # largest grown box are rotated into the box frame: exact (the sphere holds the box) and ~10×
    # less work than rotating every point into every box for an SA layer of 4096 points.
    p = points.detach().to(torch.float64)[:, :3]
    b = _boxes9(boxes.detach().to(torch.float64))
    n, g = p.shape[0], b.shape[0]
    masks = [torch.zeros(n, g, dtype=torch.bool, device=p.device) for _ in extra_widths]
    if n == 0 or g == 0:
        return masks
    halves = []
    for e in extra_widths:
        h = b[:, 3:6] / 2
        if e is not None:
            h = h + torch.as_tensor(e, dtype=torch.float64, device=p.device) / 2
        halves.append(h)
    reach = torch.stack([torch.linalg.vector_norm(h, dim=1) for h in halves]).amax(dim=0)
    dist = torch.cdist(p, b[:, 0:3], compute_mode="use_mm_for_euclid_dist")
    pi, gi = torch.nonzero(dist <= reach[None] + 1e-6, as_tuple=True)  # slack ≫ cdist rounding
    if pi.numel() == 0:
        return masks
    local = torch.einsum("kj,kjl->kl", p[pi] - b[gi, 0:3], rotation_matrices(b)[gi]).abs()
    for mask, h in zip(masks, halves):
        ok = (local <= h[gi] + _TOL).all(dim=1)
        mask[pi[ok], gi[ok]] = True
    return masks


def first_box(mask: torch.Tensor) -> torch.Tensor:
    """(N, G) bool → (N,) int64 index of the first box containing each point, -1 for none."""
    if mask.shape[1] == 0:
        return torch.full((mask.shape[0],), -1, dtype=torch.long, device=mask.device)
    idx = mask.to(torch.uint8).argmax(dim=1)  # first maximum (torch.argmax contract)
    return torch.where(mask.any(dim=1), idx, torch.full_like(idx, -1))


def centerness(points: torch.Tensor, boxes: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """3-D centerness of points (N, 3) in their boxes (N, 7 | 9) → (N,), in the box frame.

    With the distances f, k (front, back: dx/2 ∓ x), l, r (dy/2 ∓ y), t, u (dz/2 ∓ z) of the point
    in the box's own frame: ``(min(f,k)/max(f,k) · min(l,r)/max(l,r) · min(t,u)/max(t,u))^(1/3)``,
    the product clamped to >= `eps` (official). The frame is the box's full pose (yaw, pitch,
    roll). The official De6D ``generate_centerness_label`` turns the point by ``-box[:, -1]``
    about z only, and with its 9-column GT boxes that last column is the *roll*: it reads the roll
    as the yaw (a bug, correct only in SASA's 7-column case). We do not copy it.
    """
    b = _boxes9(boxes)
    d = points[:, :3] - b[:, 0:3]
    local = torch.einsum("nj,njk->nk", d, rotation_matrices(b))
    half = b[:, 3:6] / 2
    near, far = half - local, half + local
    ratio = torch.minimum(near, far) / torch.maximum(near, far)
    return ratio.prod(dim=1).clamp_min(eps).pow(1.0 / 3.0)


def encode_box_targets(boxes: torch.Tensor, points: torch.Tensor, coder: BoxCoderConfig,
                       gt_classes: Optional[torch.Tensor] = None) -> torch.Tensor:
    """GT boxes (N, 7 | 9) at points (N, 3) → codes (N, coder.code_size) float32.

    The torch encoder of :mod:`det6d_rt.model.box_coder` (the inverse of its decoder and of the
    numpy / C++ decoders of :mod:`det6d_rt.box_coder`), which also writes the direct roll column
    when the config has ``roll: direct`` (rx in radians, the last column).
    """
    b = _boxes9(boxes)
    if points.shape != (b.shape[0], 3):
        raise ValueError(f"points: expected shape ({b.shape[0]}, 3), got {tuple(points.shape)}")
    code = _encode_codes(b, points, coder, gt_classes)
    if code.shape[1] != coder.code_size:
        raise ValueError(f"coder: the encoder wrote {code.shape[1]} columns, the code has "
                         f"{coder.code_size} ({coder.layout()})")
    return code


def _target_settings(config: Det6DConfig) -> Tuple[Tuple[float, float, float], float]:
    tc = config.head.target_config
    method = tc.assign_method if tc.assign_method is not None else "mask"
    if method != "mask":
        raise ConfigError(f"{TARGET_PATH}.ASSIGN_METHOD: expected 'mask' (the only method "
                          f"implemented), got {method!r}")
    extra = tuple(tc.vote_extra_width) if tc.vote_extra_width is not None else (0.0, 0.0, 0.0)
    if any(e < 0 for e in extra):
        raise ConfigError(f"{TARGET_PATH}.VOTE_EXTRA_WIDTH: expected values >= 0, got "
                          f"{list(extra)}")
    radius = tc.gt_central_radius if tc.gt_central_radius is not None else 2.0
    if radius <= 0:
        raise ConfigError(f"{TARGET_PATH}.GT_CENTRAL_RADIUS: expected > 0, got {radius}")
    return extra, float(radius)  # type: ignore[return-value]


def _frame_gt(gt_boxes, gt_labels, b: int, num_class: int, device) -> Tuple[torch.Tensor, ...]:
    boxes, labels = gt_boxes[b], gt_labels[b]
    if not torch.is_tensor(boxes) or not torch.is_tensor(labels):
        raise TypeError(f"gt_boxes[{b}] / gt_labels[{b}]: expected torch tensors, got "
                        f"{type(boxes).__name__} / {type(labels).__name__}")
    boxes9 = _boxes9(boxes, f"gt_boxes[{b}]").to(device=device, dtype=torch.float64)
    if labels.shape != (boxes9.shape[0],):
        raise ValueError(f"gt_labels[{b}]: expected shape ({boxes9.shape[0]},), got "
                         f"{tuple(labels.shape)}")
    if labels.dtype.is_floating_point or labels.dtype == torch.bool:
        raise TypeError(f"gt_labels[{b}]: expected an integer dtype, got {labels.dtype}")
    labels = labels.to(device=device, dtype=torch.long)
    if labels.numel() and (int(labels.min()) < 1 or int(labels.max()) > num_class):
        raise ValueError(f"gt_labels[{b}]: expected 1-based class indices in [1, {num_class}], "
                         f"got values in [{int(labels.min())}, {int(labels.max())}]")
    if not bool(torch.isfinite(boxes9).all()):
        raise ValueError(f"gt_boxes[{b}]: expected finite values, got NaN / inf")
    return boxes9, labels


@torch.no_grad()
def assign_targets(out: Dict[str, Any], gt_boxes: Sequence[torch.Tensor],
                   gt_labels: Sequence[torch.Tensor], config: Det6DConfig) -> Dict[str, Any]:
    """Targets of one batch (module docstring for the keys): `out` the model's dict, `gt_boxes` /
    `gt_labels` one (G_b, 7 | 9) float / (G_b,) int64 (1-based) tensor per frame (G_b may be 0)."""
    lc = LossConfig.from_config(config)
    extra, radius = _target_settings(config)
    coder = config.coder
    for key in ("vote_candidate_xyz", "vote_xyz"):
        if key not in out:
            raise KeyError(f"out: expected key {key!r}, got keys {sorted(out)}")
    cand = out["vote_candidate_xyz"].detach()
    votes = out["vote_xyz"].detach()
    if votes.ndim != 3 or votes.shape[2] != 3:
        raise ValueError(f"out['vote_xyz']: expected shape (B, M, 3), got {tuple(votes.shape)}")
    if cand.shape != votes.shape:
        raise ValueError(f"out['vote_candidate_xyz']: expected shape {tuple(votes.shape)} (as "
                         f"vote_xyz), got {tuple(cand.shape)}")
    nb, m = votes.shape[0], votes.shape[1]
    if len(gt_boxes) != nb or len(gt_labels) != nb:
        raise ValueError(f"gt_boxes / gt_labels: expected {nb} frames (the batch of out), got "
                         f"{len(gt_boxes)} / {len(gt_labels)}")
    dev = votes.device
    f32 = torch.float32
    vote_labels = torch.zeros(nb, m, dtype=torch.long, device=dev)
    vote_targets = torch.zeros(nb, m, 3, dtype=f32, device=dev)
    cls_labels = torch.zeros(nb, m, dtype=torch.long, device=dev)
    ctr = torch.zeros(nb, m, dtype=f32, device=dev)
    reg_targets = torch.zeros(nb, m, coder.code_size, dtype=f32, device=dev)
    box_targets = torch.zeros(nb, m, 9, dtype=f32, device=dev)
    frames = [_frame_gt(gt_boxes, gt_labels, b, config.num_class, dev) for b in range(nb)]
    for b, (boxes9, labels) in enumerate(frames):
        # vote candidates in the grown boxes → the box centre
        idx = first_box(points_in_boxes(cand[b], boxes9, extra))
        fg = idx >= 0
        vote_labels[b, fg] = 1
        vote_targets[b, fg] = boxes9[idx[fg], 0:3].to(f32)
        # vote points in the boxes and near the centre → positive, in but far → ignored
        p = votes[b].to(torch.float64)
        idx = first_box(points_in_boxes(p, boxes9))
        inside = idx >= 0
        near = torch.zeros_like(inside)
        dist = torch.linalg.vector_norm(boxes9[idx[inside], 0:3] - p[inside], dim=1)
        near[inside] = dist < radius
        fg, ignore = inside & near, inside & ~near
        cls_labels[b, ignore] = -1
        if bool(fg.any()):
            gb = boxes9[idx[fg]]
            cls_labels[b, fg] = labels[idx[fg]]
            box_targets[b, fg] = gb.to(f32)
            ctr[b, fg] = centerness(p[fg], gb).to(f32)
            reg_targets[b, fg] = encode_box_targets(gb, p[fg], coder, labels[idx[fg]])
    sa_labels: List[Optional[torch.Tensor]] = []
    sa_xyz = out.get("sa_xyz")
    sa_conf = out.get("sa_conf_logits")
    if lc.sasa is not None:
        if sa_xyz is None or sa_conf is None:
            raise KeyError("out: LOSS_SASA_CONFIG needs keys 'sa_xyz' and 'sa_conf_logits', got "
                           f"keys {sorted(out)}")
        if len(sa_xyz) != len(sa_conf):
            raise ValueError(f"out['sa_xyz'] / out['sa_conf_logits']: expected the same number "
                             f"of SA layers, got {len(sa_xyz)} / {len(sa_conf)}")
        sasa = lc.sasa
        for i, (xyz, conf) in enumerate(zip(sa_xyz, sa_conf)):
            if conf is None or i >= len(sasa.layer_weights) or sasa.layer_weights[i] == 0:
                sa_labels.append(None)
                continue
            xyz = xyz.detach()
            if xyz.ndim != 3 or xyz.shape[0] != nb or xyz.shape[2] != 3:
                raise ValueError(f"out['sa_xyz'][{i}]: expected shape ({nb}, M_{i}, 3), got "
                                 f"{tuple(xyz.shape)}")
            lab = torch.zeros(xyz.shape[0], xyz.shape[1], dtype=torch.long, device=dev)
            for b, (boxes9, _) in enumerate(frames):
                flat = boxes9.clone()
                flat[:, 7:9] = 0.0  # the official SASA test: 7-DoF boxes
                if sasa.set_ignore_flag:
                    m_box, m_big = _points_in_boxes(xyz[b], flat, [None, sasa.extra_width])
                    in_box, in_big = m_box.any(dim=1), m_big.any(dim=1)
                    lab[b, in_big & ~in_box] = -1
                    lab[b, in_box] = 1
                else:
                    grown = points_in_boxes(xyz[b], flat, sasa.extra_width).any(dim=1)
                    lab[b, grown] = 1
            sa_labels.append(lab)
    elif sa_conf is not None:
        sa_labels = [None] * len(sa_conf)
    n = nb * m
    return {
        "vote_labels": vote_labels.reshape(n),
        "vote_targets": vote_targets.reshape(n, 3),
        "cls_labels": cls_labels.reshape(n),
        "centerness": ctr.reshape(n),
        "reg_targets": reg_targets.reshape(n, coder.code_size),
        "box_targets": box_targets.reshape(n, 9),
        "sa_labels": sa_labels,
    }
