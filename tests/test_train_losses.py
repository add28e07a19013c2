"""Training targets and losses (det6d_rt.train.targets / .losses) against hand-built scenes and
plain numpy computations (loops, np.log / np.exp; rotations from scipy)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
Rotation = pytest.importorskip("scipy.spatial.transform").Rotation

from det6d_rt import config as C  # noqa: E402
from det6d_rt.box_coder import decode_boxes_numpy  # noqa: E402
from det6d_rt.data.augment import points_in_boxes_mask  # noqa: E402
from det6d_rt.model.box_coder import decode_boxes  # noqa: E402
from det6d_rt.train import losses as L  # noqa: E402
from det6d_rt.train import targets as T  # noqa: E402

DEG = math.pi / 180.0


# --------------------------------------------------------------------------------------------------
# config helpers


def _replace_head(cfg, **kw):
    head = dataclasses.replace(cfg.head, **kw)
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, point_head=head))


def _replace_target(cfg, **kw):
    return _replace_head(cfg, target_config=dataclasses.replace(cfg.head.target_config, **kw))


def _with_coder(cfg, coder):
    return _replace_target(cfg, box_coder_config=coder)


def _with_loss(cfg, loss_config):
    return _replace_head(cfg, loss_config=None if loss_config is None else C.Opaque.of(loss_config))


def _coder_cfg(mode):
    """(config, resolved BoxCode) for a coder mode."""
    if mode == "none":
        cfg = C.default_config("3dssd_sasa_car")
    else:
        cfg = C.default_config("det6d_car")
        base = cfg.head.target_config.box_coder_config
        if mode == "ground_aware_minus":
            cfg = _with_coder(cfg, dataclasses.replace(base, minus=True))
        elif mode == "direct":
            cfg = _with_coder(cfg, dataclasses.replace(base, ground_aware=False))
        elif mode == "roll":  # the BOX_CODER_CONFIG roll key (our extension)
            cfg = _with_coder(cfg, dataclasses.replace(base, roll="direct"))
    code = cfg.coder._code()
    return cfg, code


MODES = ["ground_aware", "ground_aware_minus", "direct", "none", "roll"]


def _rot(box):
    """scipy: R = Rx(rx)·Ry(ry)·Rz(rz) = extrinsic 'zyx' (DESIGN §2)."""
    return Rotation.from_euler("zyx", [box[6], box[7], box[8]]).as_matrix()


def _world(box, local):
    return np.asarray(box[:3]) + _rot(box) @ np.asarray(local, dtype=np.float64)


# --------------------------------------------------------------------------------------------------
# geometry


def test_points_in_boxes_matches_numpy_9dof(rng):
    boxes = np.c_[rng.uniform(-5, 5, (6, 3)), rng.uniform(0.5, 4, (6, 3)),
                  rng.uniform(-np.pi, np.pi, 6), rng.uniform(-0.5, 0.5, (6, 2))]
    pts = rng.uniform(-7, 7, (4000, 3))
    for margin in (0.0, 0.3):
        want = points_in_boxes_mask(pts, boxes, margin=margin)
        got = T.points_in_boxes(torch.from_numpy(pts), torch.from_numpy(boxes),
                                (2 * margin,) * 3).numpy()
        np.testing.assert_array_equal(got, want)
        assert want.sum() > 50  # the test sees inside points
    flat = boxes.copy()
    flat[:, 7:] = 0
    upright = T.points_in_boxes(torch.from_numpy(pts), torch.from_numpy(flat)).numpy()
    assert (upright != points_in_boxes_mask(pts, boxes)).sum() > 10
    r = T.rotation_matrices(torch.from_numpy(boxes)).numpy()
    for j in range(6):
        np.testing.assert_allclose(r[j], _rot(boxes[j]), atol=1e-12)


def test_centerness_hand_value_full_pose():
    box = np.array([3.0, -1.0, 0.8, 4.0, 2.0, 1.6, 0.7, -15 * DEG, 10 * DEG])
    p = _world(box, [1.2, -0.6, 0.4])
    # front/back 0.8/3.2, left/right 1.6/0.4, top/bottom 0.4/1.2
    want = (0.8 / 3.2 * (0.4 / 1.6) * (0.4 / 1.2)) ** (1.0 / 3.0)
    got = T.centerness(torch.tensor(p)[None], torch.tensor(box)[None]).item()
    assert got == pytest.approx(want, rel=1e-12)
    assert want == pytest.approx(0.2751606, abs=1e-7)  # (1/48) ** (1/3)
    # the official reading (roll column as yaw, about z only) gives another value here
    d = p - box[:3]
    c, s = math.cos(-box[8]), math.sin(-box[8])
    x, y, z = c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]
    ratios = [min(h - v, h + v) / max(h - v, h + v) for h, v in zip(box[3:6] / 2, (x, y, z))]
    official = max(ratios[0] * ratios[1] * ratios[2], 1e-6) ** (1 / 3)
    assert abs(official - want) > 0.05


# --------------------------------------------------------------------------------------------------
# box code round trip


def _boxes_for(mode, rng, n):
    rz = rng.uniform(-2 * np.pi, 2 * np.pi, n)
    sloped = rng.random(n) < 0.5
    if mode == "ground_aware":
        ry = np.where(sloped, rng.uniform(-0.7, -10.5 * DEG, n), 0.0)
    elif mode == "ground_aware_minus":
        ry = np.where(sloped, rng.choice([-1, 1], n) * rng.uniform(10.5 * DEG, 0.7, n), 0.0)
    elif mode == "direct":
        ry = rng.uniform(-0.6, 0.6, n)
    elif mode == "roll":  # the Det6D ground-aware pitch + the direct roll column
        ry = np.where(sloped, rng.uniform(-0.7, -10.5 * DEG, n), 0.0)
    else:
        ry = np.zeros(n)
    rx = rng.uniform(-0.4, 0.4, n) if mode == "roll" else np.zeros(n)
    return np.c_[rng.uniform(-30, 30, (n, 3)), rng.uniform(0.3, 6, (n, 3)), rz, ry, rx]


@pytest.mark.parametrize("mode", MODES)
def test_encode_decode_round_trip(mode, rng):
    cfg, code = _coder_cfg(mode)
    coder = cfg.coder
    n = 300
    boxes = _boxes_for(mode, rng, n)
    pts = boxes[:, :3] + rng.normal(0, 1.0, (n, 3))
    enc = T.encode_box_targets(torch.from_numpy(boxes), torch.from_numpy(pts), coder)
    assert enc.shape == (n, code.code_size) and enc.dtype == torch.float32
    lay = code.layout()
    if "pitch_logit" in lay:  # 0/1 label → a confident logit, so that decode reads it
        g = lay["pitch_logit"][0]
        assert set(np.unique(enc[:, g].numpy())) <= {0.0, 1.0}
        enc[:, g] = torch.where(enc[:, g] > 0.5, 10.0, -10.0)
    p32 = torch.from_numpy(pts.astype(np.float32))
    dec_np = decode_boxes_numpy(enc.numpy(), pts.astype(np.float32), code)
    dec_t = decode_boxes(enc, p32, coder).numpy()
    for dec in (dec_np, dec_t):
        np.testing.assert_allclose(dec[:, :3], boxes[:, :3], atol=1e-4)
        np.testing.assert_allclose(dec[:, 3:6], boxes[:, 3:6], rtol=1e-5)
        d_rz = np.angle(np.exp(1j * (dec[:, 6] - boxes[:, 6])))
        np.testing.assert_allclose(d_rz, 0, atol=2e-6)
        np.testing.assert_allclose(dec[:, 7], boxes[:, 7], atol=2e-6)
    if mode == "roll":
        np.testing.assert_allclose(dec_np[:, 8], boxes[:, 8], atol=1e-6)
        assert lay["roll"] == (code.code_size - 1, code.code_size)
    else:
        assert np.all(dec_np[:, 8] == 0)
    # one row by hand: rz = 100° → bin floor((100 + 15) / 30) = 3, residual (115 - 105) / 30
    one = np.array([[1.0, 2.0, 3.0, 4.0, 2.0, 1.5, 100 * DEG, 0.0, 0.0]])
    c1 = T.encode_box_targets(torch.from_numpy(one), torch.zeros(1, 3, dtype=torch.float64),
                              coder).numpy()[0]
    b0, r0 = lay["bin_logits"][0], lay["bin_residuals"][0]
    np.testing.assert_array_equal(c1[b0:b0 + 12], np.eye(12)[3])
    assert c1[r0 + 3] == pytest.approx(10.0 / 30.0, abs=1e-6)
    np.testing.assert_allclose(c1[:6], [1, 2, 3, np.log(4), np.log(2), np.log(1.5)], atol=1e-6)


# --------------------------------------------------------------------------------------------------
# target assignment on a tilted scene


def _tilted_scene():
    box = np.array([10.0, 2.0, 0.5, 4.0, 1.8, 1.5, 30 * DEG, -15 * DEG, 10 * DEG])
    vote_local = [
        [1.9, 0.0, 0.6],    # 0: in the tilted box; its upright twin misses it (far, high corner)
        None,               # 1: in the upright box, not in the tilted one (set below)
        [0.3, 0.2, 0.1],    # 2: near the centre: positive
        [1.95, 0.8, -0.65],  # 3: inside, 2.21 m from the centre > GT_CENTRAL_RADIUS 2.1: ignored
        [0.0, 3.0, 0.0],    # 4: outside
        [-1.9, 0.0, -0.6],  # 5: in the tilted box, missed by the upright one
    ]
    votes = [(_world(box, v) if v is not None else None) for v in vote_local]
    flat = box.copy()
    flat[7:] = 0
    votes[1] = _world(flat, [1.9, 0.0, -0.7])  # a low front corner of the upright box
    # candidates: just inside / outside the box grown by VOTE_EXTRA_WIDTH 0.1 (0.05 per side)
    cand_local = [[2.04, 0.0, 0.0], [2.07, 0.0, 0.0], [0.0, 0.94, 0.0], [0.0, 0.0, 0.79],
                  [0.0, 0.0, 0.0], [-2.06, -0.9, -0.75]]
    cands = [_world(box, c) for c in cand_local]
    return box, np.array(votes), np.array(cands)


def _scene_out(votes, cands, m_extra=0):
    """A fake model output of 2 frames: frame 0 the scene, frame 1 the same points, no GT."""
    v = np.stack([votes, votes]).astype(np.float32)
    c = np.stack([cands, cands]).astype(np.float32)
    m = v.shape[1]
    sa0 = np.concatenate([v, c], axis=1)
    return {
        "vote_candidate_xyz": torch.from_numpy(c),
        "vote_xyz": torch.from_numpy(v).requires_grad_(),
        "vote_offsets": torch.from_numpy(v - c),
        "cls_logits": torch.zeros(2 * m, 1, requires_grad=True),
        "reg_codes": torch.zeros(2 * m, 32, requires_grad=True),
        "sa_xyz": [torch.from_numpy(sa0), torch.from_numpy(v), torch.from_numpy(c)],
        "sa_conf_logits": [torch.zeros(2, 2 * m), torch.zeros(2, m), None],
    }


def test_assign_targets_tilted_boxes():
    box, votes, cands = _tilted_scene()
    cfg = _replace_target(C.default_config("det6d_car"), gt_central_radius=2.1)
    out = _scene_out(votes, cands)
    gt = [torch.tensor(box[None], dtype=torch.float32), torch.zeros(0, 9)]
    lab = [torch.tensor([1]), torch.zeros(0, dtype=torch.long)]
    t = T.assign_targets(out, gt, lab, cfg)
    m = votes.shape[0]
    # the numpy reference (data.augment) for the 9-DoF tests, and the hand expectation
    inside = points_in_boxes_mask(votes.astype(np.float32), box[None])[:, 0]
    np.testing.assert_array_equal(inside, [True, False, True, True, False, True])
    want_cls = [1, 0, 1, -1, 0, 1]
    np.testing.assert_array_equal(t["cls_labels"][:m].numpy(), want_cls)
    assert np.all(t["cls_labels"][m:].numpy() == 0)  # frame 1 has no GT: frame-major rows
    flat = box.copy()
    flat[7:] = 0
    upright = points_in_boxes_mask(votes.astype(np.float32), flat[None])[:, 0]
    assert not upright[0] and upright[1] and not upright[5]
    t_flat = T.assign_targets(out, [torch.tensor(flat[None], dtype=torch.float32), gt[1]], lab,
                              cfg)
    assert not np.array_equal(t_flat["cls_labels"][:m].numpy(), want_cls)  # upright differs
    # votes: grown box (dims + 0.1)
    want_vote = points_in_boxes_mask(cands.astype(np.float32), box[None], margin=0.05)[:, 0]
    np.testing.assert_array_equal(want_vote, [True, False, True, True, True, False])
    np.testing.assert_array_equal(t["vote_labels"][:m].numpy(), want_vote.astype(int))
    np.testing.assert_allclose(t["vote_targets"][:m][want_vote].numpy(),
                               np.repeat(box[None, :3], want_vote.sum(), 0), atol=1e-6)
    assert np.all(t["vote_targets"][:m][~want_vote].numpy() == 0)
    # positives: the GT box, its code (decodes back to it) and the full-pose centerness
    pos = np.array(want_cls) > 0
    np.testing.assert_allclose(t["box_targets"][:m][pos].numpy(),
                               np.repeat(box[None].astype(np.float32), 3, 0))
    assert np.all(t["box_targets"][:m][~pos].numpy() == 0)
    code = t["reg_targets"][:m][pos].clone()
    code[:, 30] = torch.where(code[:, 30] > 0.5, 10.0, -10.0)
    dec = decode_boxes_numpy(code.numpy(), votes[pos].astype(np.float32), cfg.coder.to_code())
    np.testing.assert_allclose(dec[:, :8], np.repeat(box[None, :8], 3, 0), atol=2e-5)
    for row in np.nonzero(pos)[0]:
        d = _rot(box).T @ (votes[row].astype(np.float32) - box[:3])
        ratios = [min(h - v, h + v) / max(h - v, h + v) for h, v in zip(box[3:6] / 2, d)]
        assert t["centerness"][row].item() == pytest.approx(
            (ratios[0] * ratios[1] * ratios[2]) ** (1 / 3), rel=1e-5)
    assert np.all(t["centerness"][:m][~pos].numpy() == 0)
    # SASA: 7-DoF (flat) boxes; extra_width 1 m added to the dims = 0.5 m per side ignore band
    for i in (0, 1):
        pts = out["sa_xyz"][i][0].numpy()
        inb = points_in_boxes_mask(pts, flat[None])[:, 0]
        big = points_in_boxes_mask(pts, flat[None], margin=0.5)[:, 0]
        want = np.where(inb, 1, np.where(big, -1, 0))
        assert (want == -1).any() and (want == 1).any()
        np.testing.assert_array_equal(t["sa_labels"][i][0].numpy(), want)
        assert np.all(t["sa_labels"][i][1].numpy() == 0)
    assert t["sa_labels"][2] is None


def test_assign_targets_7_column_boxes_and_bad_input():
    box, votes, cands = _tilted_scene()
    cfg = C.default_config("det6d_car")
    out = _scene_out(votes, cands)
    lab = [torch.tensor([1]), torch.zeros(0, dtype=torch.long)]
    b7 = torch.tensor(box[None, :7], dtype=torch.float32)
    b9 = torch.cat([b7, torch.zeros(1, 2)], dim=1)
    t7 = T.assign_targets(out, [b7, torch.zeros(0, 7)], lab, cfg)
    t9 = T.assign_targets(out, [b9, torch.zeros(0, 9)], lab, cfg)
    for k in ("cls_labels", "vote_labels", "reg_targets", "box_targets", "centerness"):
        assert torch.equal(t7[k], t9[k]), k
    with pytest.raises(ValueError, match=r"gt_labels\[0\]: expected 1-based"):
        T.assign_targets(out, [b7, torch.zeros(0, 7)], [torch.tensor([2]), lab[1]], cfg)
    with pytest.raises(ValueError, match=r"gt_boxes\[0\]: expected shape \(G, 7\) or \(G, 9\)"):
        T.assign_targets(out, [b7[:, :6], torch.zeros(0, 7)], lab, cfg)
    with pytest.raises(ValueError, match="expected 2 frames"):
        T.assign_targets(out, [b7], lab[:1], cfg)
    with pytest.raises(C.ConfigError, match="TARGET_CONFIG.ASSIGN_METHOD"):
        T.assign_targets(out, [b7, b7[:0]], lab, _replace_target(cfg, assign_method="iou"))


# --------------------------------------------------------------------------------------------------
# losses against numpy


def _np_sl1(d, beta):
    out = 0.0
    for x in np.ravel(d):
        a = abs(float(x))
        out += 0.5 * a * a / beta if a < beta else a - 0.5 * beta
    return out


def _np_bce(x, t):
    x = float(x)
    p = 1.0 / (1.0 + math.exp(-x))
    return -(t * math.log(p) + (1 - t) * math.log(1 - p))


def _np_focal(x, t, alpha=0.25, gamma=2.0):
    p = 1.0 / (1.0 + math.exp(-float(x)))
    aw = alpha if t == 1 else 1 - alpha
    pt = 1 - p if t == 1 else p
    return aw * pt ** gamma * _np_bce(x, t)


def _np_corners(b):
    out = []
    for sx, sy, sz in [(1, 1, -1), (1, -1, -1), (-1, -1, -1), (-1, 1, -1),
                       (1, 1, 1), (1, -1, 1), (-1, -1, 1), (-1, 1, 1)]:
        lx, ly, lz = sx * b[3] / 2, sy * b[4] / 2, sz * b[5] / 2
        c, s = math.cos(b[6]), math.sin(b[6])
        out.append([b[0] + c * lx - s * ly, b[1] + s * lx + c * ly, b[2] + lz])
    return np.array(out)


def _np_decode(code, p, nb=12):
    b = int(np.argmax(code[6:6 + nb]))
    rz = (b + code[6 + nb + b]) * (2 * math.pi / nb)
    return np.r_[p + code[0:3], np.exp(code[3:6]), rz]


_WEIGHTS = {"vote_reg_weight": 1.5, "point_cls_weight": 0.7, "point_offset_reg_weight": 1.3,
            "point_angle_cls_weight": 0.4, "point_angle_reg_weight": 2.0,
            "point_pitch_cls_weight": 3.0, "point_pitch_reg_weight": 0.6,
            "point_roll_reg_weight": 0.9, "point_iou_weight": 1.1, "point_corner_weight": 0.8}


def _loss_case(mode, rng):
    """A hand-built batch: B = 2 frames of M = 4 vote points, GT codes from real boxes."""
    cfg, code = _coder_cfg(mode)
    lc = cfg.head.loss_config.value()
    keys = [k for k in _WEIGHTS if ("pitch" not in k or mode != "none")
            and ("roll" not in k or mode == "roll")]
    lc["LOSS_WEIGHTS"] = {k: _WEIGHTS[k] for k in keys}
    cfg = _with_loss(cfg, lc)
    b, m, cs = 2, 4, code.code_size
    n = b * m
    votes = rng.normal(0, 2, (b, m, 3)).astype(np.float32)
    cls_labels = np.array([1, 0, -1, 1, 0, 1, 1, 0])
    pos = cls_labels > 0
    gt = np.zeros((n, 9))
    gt[pos] = _boxes_for(mode, rng, pos.sum())
    gt[pos, :3] = votes.reshape(n, 3)[pos] + rng.normal(0, 0.5, (pos.sum(), 3))
    if mode == "ground_aware":
        gt[np.nonzero(pos)[0], 7] = [-0.4, 0.0, -0.25, -0.3]  # 3 of 4 positives sloped
    elif mode == "ground_aware_minus":
        gt[np.nonzero(pos)[0], 7] = [0.4, 0.0, -0.25, 0.1]    # 2 of 4 (|ry| > 10°)
    reg_t = np.zeros((n, cs), dtype=np.float32)
    reg_t[pos] = T.encode_box_targets(torch.from_numpy(gt[pos]),
                                      torch.from_numpy(votes.reshape(n, 3)[pos].astype(np.float64)),
                                      cfg.coder).numpy()
    targets = {
        "vote_labels": torch.tensor([1, 1, 0, 0, 1, 0, 0, 1]),
        "vote_targets": torch.from_numpy(rng.normal(0, 2, (n, 3)).astype(np.float32)),
        "cls_labels": torch.from_numpy(cls_labels),
        "centerness": torch.from_numpy(np.where(pos, rng.uniform(0.2, 1, n), 0).astype(np.float32)),
        "reg_targets": torch.from_numpy(reg_t),
        "box_targets": torch.from_numpy(gt.astype(np.float32)),
        "sa_labels": [torch.tensor([[1, 0, -1, 0, 1], [0, 0, 1, -1, -1]]),
                      torch.tensor([[0, 1, 1], [-1, 0, 0]]), None],
    }
    reg = rng.normal(0, 0.4, (n, cs)).astype(np.float32)
    reg[:, 3:6] += np.log(gt[:, 3:6].clip(1, None)).astype(np.float32)
    out = {
        "vote_xyz": torch.from_numpy(votes).requires_grad_(),
        "cls_logits": torch.from_numpy(rng.normal(0, 2, (n, 1)).astype(np.float32))
        .requires_grad_(),
        "reg_codes": torch.from_numpy(reg).requires_grad_(),
        "sa_conf_logits": [torch.from_numpy(rng.normal(0, 2, (2, 5)).astype(np.float32))
                           .requires_grad_(),
                           torch.from_numpy(rng.normal(0, 2, (2, 3)).astype(np.float32))
                           .requires_grad_(), None],
    }
    return cfg, code, out, targets


def _np_losses(cfg, code, out, targets):
    """Every term by hand, from the config's yaml dict (not from LossConfig)."""
    lc = cfg.head.loss_config.value()
    w = {k: lc["LOSS_WEIGHTS"].get(k, 1.0) for k in _WEIGHTS}
    beta = 1.0 / 9.0
    v = out["vote_xyz"].detach().numpy().reshape(-1, 3)
    x = out["cls_logits"].detach().numpy()
    reg = out["reg_codes"].detach().numpy()
    tv, vl = targets["vote_targets"].numpy(), targets["vote_labels"].numpy()
    cl, ctr = targets["cls_labels"].numpy(), targets["centerness"].numpy()
    rt, bt = targets["reg_targets"].numpy(), targets["box_targets"].numpy()
    res = {}
    nv = max(sum(1 for i in range(len(vl)) if vl[i] > 0), 1)
    res["point_loss_vote"] = sum(_np_sl1(v[i] - tv[i], beta) for i in range(len(vl))
                                 if vl[i] > 0) / nv * w["vote_reg_weight"]
    cnt, acc = 0, 0.0
    for i in range(len(cl)):
        if cl[i] < 0:
            continue
        cnt += 1
        acc += _np_bce(x[i, 0], ctr[i] if cl[i] > 0 else 0.0)
    res["point_loss_cls"] = acc / max(cnt, 1) * w["point_cls_weight"]
    rows = [i for i in range(len(cl)) if cl[i] > 0]
    npos = max(len(rows), 1)
    nb = 12
    off = ang_c = ang_r = 0.0
    for i in rows:
        off += _np_sl1(reg[i, 0:6] - rt[i, 0:6], beta)
        gb = int(np.argmax(rt[i, 6:6 + nb]))
        logits = reg[i, 6:6 + nb].astype(np.float64)
        ang_c += math.log(np.sum(np.exp(logits))) - logits[gb]
        ang_r += _np_sl1(reg[i, 6 + nb + gb] - rt[i, 6 + nb + gb], beta)
    res["point_loss_offset_reg"] = off / npos * w["point_offset_reg_weight"]
    res["point_loss_angle_cls"] = ang_c / npos * w["point_angle_cls_weight"]
    res["point_loss_angle_reg"] = ang_r / npos * w["point_angle_reg_weight"]
    p0 = 30
    if code.pitch in ("ground_aware", "ground_aware_minus"):
        res["point_loss_pitch_cls"] = sum(_np_focal(reg[i, p0], rt[i, p0]) for i in rows) / npos \
            * w["point_pitch_cls_weight"]
        sloped = [i for i in rows if rt[i, p0] > 0]
        res["point_loss_pitch_reg"] = sum(_np_sl1(reg[i, p0 + 1] - rt[i, p0 + 1], beta)
                                          for i in sloped) / max(len(sloped), 1) \
            * w["point_pitch_reg_weight"]
    elif code.pitch == "direct":
        res["point_loss_pitch_reg"] = sum(_np_sl1(reg[i, p0] - rt[i, p0], beta)
                                          for i in rows) / npos * w["point_pitch_reg_weight"]
    if code.roll == "direct":
        c = code.code_size - 1
        res["point_loss_roll_reg"] = sum(_np_sl1(reg[i, c] - rt[i, c], beta)
                                         for i in rows) / npos * w["point_roll_reg_weight"]
    iou = cor = 0.0
    for i in rows:
        pb, g = _np_decode(reg[i].astype(np.float64), v[i].astype(np.float64)), bt[i]
        inter, vp, vg = 1.0, 1.0, 1.0
        for a in range(3):
            lo = max(pb[a] - pb[3 + a] / 2, g[a] - g[3 + a] / 2)
            hi = min(pb[a] + pb[3 + a] / 2, g[a] + g[3 + a] / 2)
            inter *= max(hi - lo, 0.0)
            vp *= pb[3 + a]
            vg *= g[3 + a]
        iou += 1 - inter / (vp + vg - inter)
        pc = _np_corners(pb)
        g0 = _np_corners(g[:7])
        gf = g[:7].copy()
        gf[6] += math.pi
        g1 = _np_corners(gf)
        cor += np.mean([min(_np_sl1(pc[k] - g0[k], 1.0), _np_sl1(pc[k] - g1[k], 1.0))
                        for k in range(8)])
    res["point_loss_iou"] = iou / npos * w["point_iou_weight"]
    res["point_loss_corner"] = cor / npos * w["point_corner_weight"]
    res["point_loss_box"] = sum(val for k, val in res.items()
                                if k not in ("point_loss_vote", "point_loss_cls"))
    sasa = lc.get("LOSS_SASA_CONFIG")
    total = res["point_loss_vote"] + res["point_loss_cls"] + res["point_loss_box"]
    if sasa is not None:
        s_all = 0.0
        for li, (lg, lab) in enumerate(zip(out["sa_conf_logits"], targets["sa_labels"])):
            wl = sasa["layer_weights"][li]
            if lg is None or lab is None or wl == 0:
                continue
            xs, ys = lg.detach().numpy().ravel(), lab.numpy().ravel()
            keep = [j for j in range(len(ys)) if ys[j] >= 0]
            val = sum(_np_bce(xs[j], 1.0 if ys[j] > 0 else 0.0) for j in keep) \
                / max(len(keep), 1) * wl
            res[f"point_loss_sasa_layer_{li}"] = val
            s_all += val
        res["point_loss_sasa"] = s_all
        total += s_all
    res["loss"] = total
    return res


@pytest.mark.parametrize("mode", MODES)
def test_losses_match_numpy(mode, rng):
    cfg, code, out, targets = _loss_case(mode, rng)
    loss, terms = L.compute_losses(out, targets, cfg)
    want = _np_losses(cfg, code, out, targets)
    got = {k: v for k, v in terms.items() if k not in ("point_pos_num", "vote_pos_num")}
    assert set(got) == set(want)
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=2e-5, abs=1e-6), k
    assert terms["point_pos_num"] == 4 and terms["vote_pos_num"] == 4
    assert loss.item() == pytest.approx(terms["loss"], rel=1e-6)
    if mode == "none":
        assert not any("pitch" in k or "roll" in k for k in terms)
    if mode == "ground_aware":
        assert terms["point_loss_pitch_reg"] > 0 and terms["point_loss_pitch_cls"] > 0
    loss.backward()
    for name in ("vote_xyz", "cls_logits", "reg_codes"):
        g = out[name].grad
        assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0, name
    for lg in out["sa_conf_logits"][:2]:
        assert lg.grad is not None and lg.grad.abs().sum() > 0
    # rows that are neither positive nor vote-positive get no box / vote gradient
    pos = targets["cls_labels"].numpy() > 0
    assert torch.all(out["reg_codes"].grad[torch.from_numpy(~pos)] == 0)


def test_plain_3dssd_has_no_sasa_terms(rng):
    cfg = C.default_config("3dssd_car")
    _, code, out, targets = _loss_case("none", rng)
    assert L.LossConfig.from_config(cfg).sasa is None
    out["sa_conf_logits"] = [None, None, None]
    targets["sa_labels"] = [None, None, None]
    _, terms = L.compute_losses(out, targets, cfg)
    assert not any("sasa" in k or "pitch" in k for k in terms)
    want = _np_losses(cfg, code, out, targets)
    assert terms["loss"] == pytest.approx(want["loss"], rel=2e-5)


def test_losses_no_positive_and_overflowing_background(rng):
    cfg, _, out, targets = _loss_case("ground_aware", rng)
    with torch.no_grad():
        out["reg_codes"][~(targets["cls_labels"] > 0), 3:6] = 200.0  # exp → inf in float32
    loss, terms = L.compute_losses(out, targets, cfg)
    loss.backward()
    assert math.isfinite(terms["loss"]) and torch.isfinite(out["reg_codes"].grad).all()
    cfg, _, out, targets = _loss_case("ground_aware", rng)
    targets["cls_labels"] = torch.zeros_like(targets["cls_labels"])
    loss, terms = L.compute_losses(out, targets, cfg)
    loss.backward()
    assert terms["point_pos_num"] == 0 and terms["point_loss_box"] == 0.0
    assert terms["point_loss_iou"] == 0.0 and terms["point_loss_corner"] == 0.0
    assert terms["point_loss_cls"] > 0 and math.isfinite(terms["loss"])


def test_targets_feed_losses_end_to_end():
    box, votes, cands = _tilted_scene()
    cfg = C.default_config("det6d_car")
    out = _scene_out(votes, cands)
    gt = [torch.tensor(box[None], dtype=torch.float32), torch.zeros(0, 9)]
    lab = [torch.tensor([1]), torch.zeros(0, dtype=torch.long)]
    t = T.assign_targets(out, gt, lab, cfg)
    loss, terms = L.compute_losses(out, t, cfg)
    loss.backward()
    assert terms["point_pos_num"] == 4 and math.isfinite(terms["loss"])
    assert out["vote_xyz"].grad.abs().sum() > 0


# --------------------------------------------------------------------------------------------------
# LossConfig


def test_loss_config_shipped():
    d6 = L.LossConfig.from_config(C.default_config("det6d_car"))
    assert d6.centerness and d6.axis_aligned_iou and d6.corner and d6.beta == pytest.approx(1 / 9)
    assert d6.sasa.layer_weights == (0.01, 0.1, 0.0) and d6.sasa.set_ignore_flag
    assert d6.sasa.extra_width == (1.0, 1.0, 1.0)
    sasa = L.LossConfig.from_config(C.default_config("3dssd_sasa_car"))
    assert sasa.sasa is not None and sasa.weights.point_pitch_cls_weight == 1.0  # default
    assert L.LossConfig.from_config(C.default_config("3dssd_car")).sasa is None


def _bad(patch, match):
    cfg = C.default_config("det6d_car")
    lc = cfg.head.loss_config.value()
    patch(lc)
    with pytest.raises(C.ConfigError, match=match):
        L.LossConfig.from_config(_with_loss(cfg, lc))


def test_loss_config_errors_name_the_key_path():
    P = r"MODEL\.POINT_HEAD\.LOSS_CONFIG"
    _bad(lambda d: d["LOSS_WEIGHTS"].update(foo=1.0), P + r"\.LOSS_WEIGHTS\.foo: unknown key")
    _bad(lambda d: d["LOSS_WEIGHTS"].update(point_cls_weight="x"),
         P + r"\.LOSS_WEIGHTS\.point_cls_weight: expected a number")
    _bad(lambda d: d["LOSS_WEIGHTS"].update(point_iou_weight=-1.0),
         P + r"\.LOSS_WEIGHTS\.point_iou_weight: expected >= 0")
    _bad(lambda d: d.update(LOSS_CLS="FocalLoss"), P + r"\.LOSS_CLS: expected one of")
    _bad(lambda d: d.update(LOSS_REG="L2"), P + r"\.LOSS_REG: expected one of")
    _bad(lambda d: d.update(FOO=1), P + r"\.FOO: unknown key")
    _bad(lambda d: d.pop("LOSS_CLS"), P + r"\.LOSS_CLS: required key is missing")
    _bad(lambda d: d["LOSS_SASA_CONFIG"].update(layer_weights=[0.01, 0.1]),
         P + r"\.LOSS_SASA_CONFIG\.layer_weights: expected 3 values")
    _bad(lambda d: d["LOSS_SASA_CONFIG"].update(layer_weights=[0.01, 0.1, 0.5]),
         P + r"\.LOSS_SASA_CONFIG\.layer_weights\[2\]: SA layer 2 has no confidence MLP")
    _bad(lambda d: d["LOSS_SASA_CONFIG"].update(func="Hinge"),
         P + r"\.LOSS_SASA_CONFIG\.func: expected one of")
    _bad(lambda d: d["LOSS_SASA_CONFIG"].pop("extra_width"),
         P + r"\.LOSS_SASA_CONFIG\.extra_width: required when set_ignore_flag")
    _bad(lambda d: d.update(LOSS_CLS_CONFIG={"centerness_min": 0.5, "centerness_max": 0.2}),
         P + r"\.LOSS_CLS_CONFIG: expected 0 <= centerness_min")
    _bad(lambda d: d["LOSS_WEIGHTS"].update(code_weights=[1.0] * 32),
         P + r"\.LOSS_WEIGHTS\.code_weights: unknown key")
    with pytest.raises(C.ConfigError, match=P + ": required for training"):
        L.LossConfig.from_config(_with_loss(C.default_config("det6d_car"), None))


def test_loss_weights_default_to_one_and_scale_terms(rng):
    cfg, _, out, targets = _loss_case("ground_aware", rng)
    _, t1 = L.compute_losses(out, targets, cfg)
    lc = cfg.head.loss_config.value()
    lc["LOSS_WEIGHTS"].pop("point_pitch_cls_weight")  # 3.0 in the case → default 1.0
    lc["LOSS_CLS_CONFIG"] = {"centerness_min": 0.25, "centerness_max": 0.75}
    cfg2 = _with_loss(cfg, lc)
    assert L.LossConfig.from_config(cfg2).weights.point_pitch_cls_weight == 1.0
    _, t2 = L.compute_losses(out, targets, cfg2)
    assert t2["point_loss_pitch_cls"] == pytest.approx(t1["point_loss_pitch_cls"] / 3.0, rel=1e-6)
    # centerness scaled to [0.25, 0.75]: the cls term by hand
    x, cl = out["cls_logits"].detach().numpy()[:, 0], targets["cls_labels"].numpy()
    ctr = targets["centerness"].numpy()
    keep = [i for i in range(len(cl)) if cl[i] >= 0]
    want = sum(_np_bce(x[i], 0.25 + 0.5 * ctr[i] if cl[i] > 0 else 0.0) for i in keep) / len(keep)
    assert t2["point_loss_cls"] == pytest.approx(want * 0.7, rel=2e-5)


# --------------------------------------------------------------------------------------------------
# the real model (when its forward already returns the training keys)

TRAIN_KEYS = ("vote_candidate_xyz", "vote_xyz", "vote_offsets", "sa_xyz", "sa_conf_logits",
              "cls_logits", "reg_codes")


def _small_config():
    d = C.default_config("det6d_car").to_dict()
    for p in d["DATA_CONFIG"]["DATA_PROCESSOR"]:
        if p["NAME"] == "sample_points":
            p["NUM_POINTS"] = {"train": 1024, "test": 1024}
    sa = d["MODEL"]["BACKBONE_3D"]["SA_CONFIG"]
    sa["NPOINT_LIST"] = [[256], [64, 64], [32, 32]]
    sa["SAMPLE_RANGE_LIST"] = [[[0, 1024]], [[0, 256], [0, 256]], [[0, 64], [64, 128]]]
    d["MODEL"]["POINT_HEAD"]["SAMPLE_RANGE"] = [0, 32]
    return C.from_dict(d)


@pytest.fixture
def one_thread():
    # A 1024-point model is tiny: one thread avoids oversubscribing the shared CPUs (measured here
    # with other jobs running: 2 threads took seconds for what one thread does in 0.1 s).
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_real_model_output_feeds_targets_and_losses(one_thread):
    from det6d_rt.model import build_model

    torch.manual_seed(0)
    cfg = _small_config()
    model = build_model(cfg).train()
    rng = np.random.default_rng(3)
    box = np.array([12.0, 1.0, -0.8, 4.0, 1.8, 1.5, 0.4, -0.2, 0.05])
    car = np.array([_world(box, rng.uniform(-0.5, 0.5, 3) * box[3:6]) for _ in range(300)])
    bg = rng.uniform([0, -40, -3], [70.4, 40, 1], (1024 - len(car), 3))
    xyz = np.concatenate([car, bg]).astype(np.float32)
    pts = np.c_[xyz, rng.uniform(0, 1, len(xyz))].astype(np.float32)
    out = model(torch.from_numpy(pts))
    missing = [k for k in TRAIN_KEYS if k not in out]
    if missing:
        pytest.skip(f"Det6DModel.forward does not return the training keys yet: {missing}")
    b, m = out["vote_xyz"].shape[:2]
    gt = [torch.tensor(box[None], dtype=torch.float32)] * b
    lab = [torch.tensor([1])] * b
    t = T.assign_targets(out, gt, lab, cfg)
    assert t["cls_labels"].shape == (b * m,) and t["reg_targets"].shape == (b * m, 32)
    assert len(t["sa_labels"]) == len(out["sa_xyz"]) == cfg.num_layers
    for i, lab_i in enumerate(t["sa_labels"]):
        if lab_i is not None:
            assert lab_i.shape == out["sa_conf_logits"][i].shape
    loss, terms = L.compute_losses(out, t, cfg)
    loss.backward()
    assert math.isfinite(terms["loss"])
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
