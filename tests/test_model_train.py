"""The trainable formulation of det6d_rt.model: ragged rows + hoisted first layer + segment max
(det6d_rt.model.ragged) against the official padded NCHW formulation and plain numpy.

Most tests use a reduced config (2048 points, narrow MLPs, large radii so groups fill up and some
overflow k) so that forward + backward of both formulations stay well under a second; the eval
equality test runs the official size on case_a's input and checkpoint.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from conftest import load_kitti_scan  # noqa: E402
from helpers import assert_close, assert_same_indices  # noqa: E402

from det6d_rt import config as C  # noqa: E402
from det6d_rt.model import build_model, intermediates, load_model  # noqa: E402
from det6d_rt.model import ragged  # noqa: E402
from det6d_rt.preprocess import preprocess_for  # noqa: E402

U32 = 2.0 ** -24  # float32 unit roundoff
N_SMALL = 2048


def small_config() -> C.Det6DConfig:
    d = C.default_config("det6d_car").to_dict()
    for p in d["DATA_CONFIG"]["DATA_PROCESSOR"]:
        if p["NAME"] == "sample_points":
            p["NUM_POINTS"] = {"train": N_SMALL, "test": N_SMALL}
    sa = d["MODEL"]["BACKBONE_3D"]["SA_CONFIG"]
    sa["NPOINT_LIST"] = [[512], [128, 128], [64, 64]]
    sa["SAMPLE_RANGE_LIST"] = [[[0, N_SMALL]], [[0, 512], [0, 512]], [[0, 128], [128, 256]]]
    sa["MLPS"] = [[[8, 8, 16], [8, 8, 16], [8, 16, 16]], [[16, 16, 32], [16, 16, 32], [16, 24, 32]],
                  [[32, 32, 48], [32, 40, 48], [32, 48, 48]]]
    sa["AGGREGATION_MLPS"] = [[16], [32], [48]]
    sa["CONFIDENCE_MLPS"] = [[8], [16], []]
    sa["RADIUS"] = [[0.8, 1.6, 3.2], [1.6, 3.2, 6.4], [3.2, 6.4, 9.6]]
    h = d["MODEL"]["POINT_HEAD"]
    h["SAMPLE_RANGE"] = [0, 64]
    h["VOTE_CONFIG"]["VOTE_FC"] = [16]
    h["SA_CONFIG"]["MLPS"] = [[32, 32, 64], [32, 48, 64]]
    h["SHARED_FC"], h["CLS_FC"], h["REG_FC"] = [64, 32], [16], [16]
    return C.from_dict(d)


def _randomise_bn(model, seed: int) -> None:
    """BN running statistics / affine parameters away from the identity, so eval-mode BN is
    exercised (fresh BN is mean 0, var 1, weight 1, bias 0)."""
    g = torch.Generator().manual_seed(seed)
    for mod in model.modules():
        if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
            c = mod.num_features
            mod.running_mean.copy_(torch.rand(c, generator=g) * 0.4 - 0.2)
            mod.running_var.copy_(torch.rand(c, generator=g) * 1.5 + 0.5)
            with torch.no_grad():
                mod.weight.copy_(torch.rand(c, generator=g) + 0.5)
                mod.bias.copy_(torch.rand(c, generator=g) * 0.4 - 0.2)


@pytest.fixture(scope="module")
def small(kitti_dir):
    torch.set_num_threads(2)
    cfg = small_config()
    torch.manual_seed(0)
    model = build_model(cfg)
    _randomise_bn(model, 1)
    frames = [preprocess_for(cfg, load_kitti_scan(kitti_dir, f), seed=0).points
              for f in ("000001", "000002")]
    return model, np.stack(frames)


def _training_loss(out):
    """Sum of squares of every head output and SASA logit (every parameter gets a gradient)."""
    terms = [out["cls_logits"], out["reg_codes"], out["vote_offsets"]]
    terms += [c for c in out["sa_conf_logits"] if c is not None]
    return sum((t.double() ** 2).sum() for t in terms)


def _grads(model, points, grouping: str):
    model.grouping = grouping
    model.zero_grad(set_to_none=True)
    x = points.clone().requires_grad_(True)
    _training_loss(model(x)).backward()
    return {k: p.grad.detach().clone() for k, p in model.named_parameters()}, x.grad.detach()


@pytest.mark.parametrize("tie", [False, True])
def test_segment_max_routes_gradient_to_argmax(tie):
    """Hand-built groups of two frames (an empty group, a full group; with `tie` two rows of a
    group share the max: the first one gets the gradient) vs a numpy loop."""
    rng = np.random.default_rng(3)
    # frame 0: 3 centres over 6 source points, k = 3; frame 1: 2 centres, k = 3
    idx = [np.array([[4, 1, 2], [0, 0, 0], [5, 3, 3]]), np.array([[2, 0, 1], [1, 1, 1]])]
    cnt = [np.array([3, 0, 2]), np.array([3, 1])]
    g = ragged.ragged_groups(idx, cnt, 6, "cpu")
    np.testing.assert_array_equal(g.src.numpy(), [4, 1, 2, 5, 3, 8, 6, 7, 7])
    np.testing.assert_array_equal(g.seg.numpy(), [0, 0, 0, 2, 2, 3, 3, 3, 4])
    x = rng.normal(size=(9, 4)).astype(np.float32)
    if tie:
        x[1, 2] = x[0, 2] = x[0:3, 2].max() + 1.0  # rows 0 and 1 (centre 0) tie in channel 2
        x[7, 0] = x[6, 0] = x[5:8, 0].max() + 1.0  # rows 6 and 7 (centre 3) in channel 0
    xt = torch.from_numpy(x).requires_grad_(True)
    out = ragged.segment_max(xt, g)
    up = rng.normal(size=(5, 4)).astype(np.float32)
    out.backward(torch.from_numpy(up))
    seg = g.seg.numpy()
    want = np.zeros((5, 4), np.float32)
    want_grad = np.zeros_like(x)
    for s in range(5):
        rows = [r for r in range(9) if seg[r] == s]
        for c in range(4):
            if not rows:
                continue  # empty group: exactly 0, no gradient
            best = rows[0]
            for r in rows[1:]:
                if x[r, c] > x[best, c]:
                    best = r
            want[s, c] = x[best, c]
            want_grad[best, c] = up[s, c]
    np.testing.assert_array_equal(out.detach().numpy(), want)
    np.testing.assert_array_equal(xt.grad.numpy(), want_grad)
    if tie:
        assert want_grad[0, 2] != 0 and want_grad[1, 2] == 0 and want_grad[7, 0] == 0


def test_ragged_mlp_equals_padded_numpy():
    """One scale (hoisted first layer, BN eval, segment max, empty group) vs the padded numpy
    loop."""
    rng = np.random.default_rng(4)
    pts = rng.uniform(-1, 1, (20, 3)).astype(np.float32) + np.float32(30.0)  # far from the origin
    feat = rng.normal(size=(20, 2)).astype(np.float32)
    ctr = pts[[0, 5, 9]] + np.float32(0.05)
    idx = np.array([[1, 2, 3, 1], [5, 6, 5, 5], [0, 0, 0, 0]])
    cnt = np.array([3, 2, 0])
    seq = torch.nn.Sequential(torch.nn.Conv2d(5, 4, 1, bias=False), torch.nn.BatchNorm2d(4),
                              torch.nn.ReLU(), torch.nn.Conv2d(4, 3, 1, bias=False),
                              torch.nn.BatchNorm2d(3), torch.nn.ReLU())
    _randomise_bn(seq, 2)
    seq.eval()
    got = ragged.ragged_mlp_max(seq, torch.from_numpy(np.c_[pts, feat]), torch.from_numpy(ctr),
                                ragged.ragged_groups([idx], [cnt], 20, "cpu")).detach().numpy()
    ws = [seq[i].weight.detach().numpy()[:, :, 0, 0].astype(np.float64) for i in (0, 3)]
    bns = [seq[i] for i in (1, 4)]
    want = np.zeros((3, 3))
    for m in range(3):
        for j in range(4):  # padded columns: repeats included, masked when the group is empty
            h = np.r_[pts[idx[m, j]] - ctr[m], feat[idx[m, j]]].astype(np.float64)
            for w, bn in zip(ws, bns):
                z = w @ h
                h = np.maximum((z - bn.running_mean.numpy()) / np.sqrt(bn.running_var.numpy()
                                                                       + bn.eps)
                               * bn.weight.detach().numpy() + bn.bias.detach().numpy(), 0)
            want[m] = np.maximum(want[m], h * (cnt[m] > 0))
    # the hoisted first layer subtracts terms of size |W|·30 m: error ~ u·30·|W|
    assert_close(got, want, rtol=1e-5, atol=64 * U32 * 30 * np.abs(want).max(), name="pooled")
    assert np.all(got[2] == 0)


def test_gradients_ragged_equal_padded(small):
    """BN frozen (eval): every parameter's gradient and the input's, ragged fp32 and padded fp32
    against the padded formulation in float64."""
    model, frames = small
    pts = torch.from_numpy(frames[:1])
    g_rag, x_rag = _grads(model, pts, "ragged")
    g_pad, x_pad = _grads(model, pts, "padded")
    m64 = copy.deepcopy(model).double()
    g_ref, x_ref = _grads(m64, pts.double(), "padded")
    model.grouping = "ragged"
    cfg = model.config
    # reduction length of a weight gradient: the rows summed (B·M·K for a grouped layer) times the
    # depth of the path to the loss; bound u·L·scale (the hoisted xyz columns add the ratio of the
    # coordinates' magnitude to the smallest radius: terms of size |p| cancel to |p − c|)
    rows = max(cfg.layer_npoint(0) * s.k for s in cfg.scales(0))
    depth = sum(sum(s.widths) for i in range(cfg.num_layers) for s in cfg.scales(i))
    coord = float(np.abs(frames[0, :, :3]).max()) / min(s.r_out for s in cfg.scales(0))
    for k, ref in g_ref.items():
        scale = float(ref.abs().max())
        assert scale > 0, k
        first_layer = ".mlps." in k and k.endswith(".0.weight")  # hoisted: xyz columns cancel
        tol = U32 * (rows + depth) * scale * (coord if first_layer else 1.0)
        for name, g in (("ragged", g_rag[k]), ("padded", g_pad[k])):
            assert_close(g.double().numpy(), ref.numpy(), rtol=1e-4, atol=tol, name=f"{name} {k}")
    for name, g in (("ragged", x_rag), ("padded", x_pad)):
        assert_close(g.double().numpy(), x_ref.numpy(), rtol=1e-4,
                     atol=U32 * (rows + depth) * coord * float(x_ref.abs().max()),
                     name=f"{name} d loss / d points")


@pytest.mark.parametrize("grouping", ["ragged", "padded"])
def test_batch_equals_single_frames(small, grouping):
    """Eval mode: a batch of 2 frames gives each frame's outputs, rows frame-major."""
    model, frames = small
    model.grouping = grouping
    rec_b: dict = {}
    with torch.no_grad():
        out_b = model(torch.from_numpy(frames), rec=rec_b)
        singles = []
        for b in range(2):
            rec: dict = {}
            singles.append((model(torch.from_numpy(frames[b]), rec=rec), rec))
    m = out_b["vote_xyz"].shape[1]
    assert out_b["cls_logits"].shape == (2 * m, 1) and out_b["boxes"].shape == (2 * m, 9)
    for b, (out, rec) in enumerate(singles):
        for key in [k for k in rec if k.endswith(("_idx", "_cnt"))]:
            assert_same_indices(rec_b[key][b], rec[key][0], name=f"frame {b} {key}")
        rows = slice(b * m, (b + 1) * m)
        for key in ("cls_logits", "reg_codes", "boxes", "cls_scores"):
            a, e = out_b[key][rows].numpy(), out[key].numpy()
            assert_close(a, e, rtol=1e-5, atol=1e-5 * np.abs(e).max(), name=f"frame {b} {key}")
        for key in ("vote_xyz", "vote_candidate_xyz", "vote_offsets"):
            assert_close(out_b[key][b].numpy(), out[key][0].numpy(), rtol=1e-5, atol=1e-5,
                         name=f"frame {b} {key}")
        for i, (xb, x1) in enumerate(zip(out_b["sa_xyz"], out["sa_xyz"])):
            np.testing.assert_array_equal(xb[b].numpy(), x1[0].numpy())
        for i, (cb, c1) in enumerate(zip(out_b["sa_conf_logits"], out["sa_conf_logits"])):
            assert (cb is None) == (c1 is None) and (cb is None or cb.shape[0] == 2)
            if cb is not None:
                assert_close(cb[b].numpy(), c1[0].numpy(), rtol=1e-5, atol=1e-5,
                             name=f"frame {b} sa_conf_logits[{i}]")
    model.grouping = "ragged"


def test_output_keys_and_shapes(small):
    model, frames = small
    cfg = model.config
    with torch.no_grad():
        out = model(torch.from_numpy(frames))
    m = cfg.head.sample_range[1] - cfg.head.sample_range[0]
    assert set(out) == {"vote_xyz", "cls_logits", "cls_scores", "reg_codes", "boxes",
                        "vote_candidate_xyz", "vote_offsets", "sa_xyz", "sa_conf_logits"}
    assert out["vote_xyz"].shape == out["vote_candidate_xyz"].shape == (2, m, 3)
    assert out["reg_codes"].shape == (2 * m, cfg.coder.code_size)
    lim = torch.tensor(cfg.head.vote_config.max_translation_range)
    assert torch.all(out["vote_offsets"].abs() <= lim)
    torch.testing.assert_close(out["vote_xyz"], out["vote_candidate_xyz"] + out["vote_offsets"])
    assert [tuple(x.shape) for x in out["sa_xyz"]] == [
        (2, cfg.layer_npoint(i), 3) for i in range(cfg.num_layers)]
    assert [None if c is None else tuple(c.shape) for c in out["sa_conf_logits"]] == [
        (2, 512), (2, 256), None]
    with pytest.raises(ValueError, match=r"points: expected shape \(2048, 4\) or \(B, 2048, 4\)"):
        model(torch.zeros(2, 100, 4))
    with pytest.raises(ValueError, match="grouping: expected one of"):
        model.grouping = "dense"


def test_train_mode_every_parameter_gets_a_gradient(small):
    """Train mode, batch of 2: finite nonzero gradients everywhere, and BN's batch statistics are
    those of the distinct rows (checked on SA1's first BN against numpy)."""
    model, frames = small
    m = copy.deepcopy(model).train()
    m.grouping = "ragged"
    bn = m.backbone_3d.SA_modules[0].mlps[0][1]
    bn.running_mean.zero_()
    bn.momentum = 1.0  # running mean := this batch's mean
    rec: dict = {}
    out = m(torch.from_numpy(frames), rec=rec)
    _training_loss(out).backward()
    for k, p in m.named_parameters():
        assert p.grad is not None, f"{k}: no gradient"
        assert torch.isfinite(p.grad).all(), f"{k}: non-finite gradient"
        assert p.grad.abs().max() > 0, f"{k}: zero gradient"
    assert int(bn.num_batches_tracked) == 1
    # numpy: first layer on every distinct hit of both frames (not the padded repeats)
    w = m.backbone_3d.SA_modules[0].mlps[0][0].weight.detach().numpy()[:, :, 0, 0]
    rows = []
    for b in range(2):
        idx, cnt = rec["sa0_scale0_idx"][b], rec["sa0_scale0_idx_cnt"][b]
        ctr = rec["sa0_xyz"][b]
        for c in range(idx.shape[0]):
            hits = frames[b, idx[c, :cnt[c]]].astype(np.float64)
            rows.append(np.c_[hits[:, :3] - ctr[c], hits[:, 3:]] @ w.T.astype(np.float64))
    rows = np.concatenate(rows)
    assert_close(bn.running_mean.numpy(), np.mean(rows, axis=0), rtol=1e-4,
                 atol=1e-4 * np.abs(rows).max(), name="SA1 scale 0 BN batch mean")


def test_eval_ragged_equals_padded_case_a(case_a_dir):
    """Official size, case_a's checkpoint and input: every recorded tensor of the ragged
    formulation equals the padded one's (sample and group indices of the padded run replayed)."""
    torch.set_num_threads(2)
    model = load_model(case_a_dir / "checkpoint_seed1.pth")
    pts = np.load(case_a_dir / "intermediates.npz")["input_points"]
    model.grouping = "padded"
    pad = intermediates(model, pts, thr0=False)
    model.grouping = "ragged"
    force = {k: v for k, v in pad.items() if k.endswith(("_idx", "_idx_cnt"))}
    rag = intermediates(model, pts, force=force, thr0=False)
    cfg = model.config
    depth = sum(sum(s.widths[:-1]) for i in range(cfg.num_layers) for s in cfg.scales(i))
    depth += sum(sum(s.widths[:-1]) for s in cfg.head_scales()) + sum(
        sum(v[:-1]) for v in cfg.head_channels().values())
    compared = 0
    for k, e in pad.items():
        if k.startswith("final_") or k.endswith("_rows") or k == "input_points":
            continue
        if k not in rag:  # the replayed indices skip sampling: no per-sampler record
            assert "_sample" in k and k.endswith(("_local_idx", "_weights")), k
            continue
        a = rag[k]
        if e.dtype.kind in "iu":
            assert_same_indices(a, e, name=k)
            continue
        scale = float(np.abs(e).max()) if e.size else 0.0
        # fp32 dot products in another order: u·depth·scale; the hoisted first layer adds terms of
        # the coordinates' size (70 m) that cancel: u·70·scale per layer
        assert_close(a, e, rtol=1e-4, atol=U32 * (depth + 70 * 8) * scale, name=k)
        compared += 1
    assert compared >= 20
    assert_same_indices(rag["final_point_indices"], pad["final_point_indices"], name="kept boxes")


def test_autocast_bf16_forward_backward(small):
    """``--amp bf16`` (torch.autocast on CPU): the ragged step runs and every gradient is finite
    (the S-FPS weights are taken in float32, numpy has no bfloat16)."""
    model, frames = small
    m = copy.deepcopy(model).train()
    m.grouping = "ragged"
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = m(torch.from_numpy(frames[:1]))
        loss = _training_loss(out)
    loss.backward()
    assert torch.isfinite(loss)
    for k, p in m.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), k
