"""Parity with the official De6D classes on case_a: end to end and layer by layer.

Every tensor of case_a's intermediates.npz is compared: index tensors must be identical, floats
within 1e-4 relative to the value plus an absolute floor derived from the reduction length (DESIGN
§12): float32 dot products of length n summed in another order (another CPU's SIMD width, another
BLAS blocking) differ by at most about n·u·Σ|a·b| (u = 2⁻²⁴), and along the network the lengths of
the layers traversed add up. So each tensor's floor is ``depth · u · scale`` with ``depth`` the sum of
the reduction lengths from the compared input to that tensor (:func:`reduction_depths`) and
``scale`` the tensor's largest magnitude. The max abs / rel error of each is printed (``-s``). One
full forward is shared by the module (a few seconds with the C++ ops, tens of seconds with the numpy
references).
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import assert_close, assert_same_indices  # noqa: E402

from det6d_rt import config as C  # noqa: E402
from det6d_rt.model import intermediates, load_model, predict  # noqa: E402
from det6d_rt.model.box_coder import decode_boxes  # noqa: E402
from det6d_rt.model.postprocess import post_process  # noqa: E402

RTOL = 1e-4
U32 = 2.0 ** -24  # float32 unit roundoff


def reduction_depths(cfg, start: str = "input") -> dict:
    """Tensor-name prefix → summed reduction length from `start` ("input", "sa1", "sa2", "head":
    the layer fed the reference tensors) to that tensor, longest path (max over scales)."""
    order = [f"sa{i}" for i in range(cfg.num_layers)] + ["head"]
    start = "sa0" if start == "input" else start
    depth, d = {}, 0
    chans = cfg.channels()
    for i in range(cfg.num_layers):
        name = f"sa{i}"
        if order.index(name) < order.index(start):
            continue
        d_pre = d + max(sum(s.widths[:-1]) for s in cfg.scales(i))
        depth[f"{name}_features_pre_agg"] = d_pre
        d_feat = d_pre + (chans[i].pre_agg if cfg.has_aggregation(i) else 0)
        depth[f"{name}_features"] = d_feat
        depth[f"{name}_conf_logits"] = d_feat + sum(chans[i].confidence[:-1])
        depth[f"sa{i + 1}_sample"] = depth[f"{name}_conf_logits"]  # S-FPS weights of the next
        depth[f"{name}_xyz"] = 0  # a gather of input points: exact
        d = d_feat
    depth["vote_candidate_xyz"] = 0
    hc = cfg.head_channels()
    d_vote = d + sum(hc["vote"][:-1])
    depth["vote_"] = d_vote
    d_sa = max(d, d_vote) + max(sum(s.widths[:-1]) for s in cfg.head_scales())
    depth["head_sa_features"] = d_sa
    d_fc = d_sa + sum(hc["shared_fc"][:-1])
    depth["head_shared_fc_features"] = d_fc
    d_out = d_fc + max(sum(hc["cls"][:-1]), sum(hc["reg"][:-1]))
    for k in ("head_cls", "head_reg", "head_box", "final_"):
        depth[k] = d_out
    return depth


# decode / post-processing alone: a few elementwise ops (exp, sin, cos, adds), each a few ulps
ELEMENTWISE = {"": 8}


def _depth_of(name: str, depths: dict) -> int:
    hits = [v for k, v in depths.items() if name.startswith(k)]
    if name in depths:
        return depths[name]
    # sa{i}_xyz and the index tensors carry no reduction of their own: depth of what picked them
    return max(hits) if hits else max([0] + [
        v for k, v in depths.items() if k.startswith(name.split("_")[0] + "_")])


@pytest.fixture(scope="module")
def case(case_a_dir):
    torch.set_num_threads(2)
    model, report = load_model(case_a_dir / "checkpoint_seed1.pth", return_report=True)
    ref = dict(np.load(case_a_dir / "intermediates.npz"))
    return model, report, ref


@pytest.fixture(scope="module")
def ours(case):
    model, _, ref = case
    return intermediates(model, ref["input_points"])


def _compare(actual: dict, ref: dict, names, depths: dict) -> None:
    lines = []
    for k in names:
        a, e = actual[k], ref[k]
        if e.dtype.kind in "iu":
            assert_same_indices(a.astype(e.dtype), e, name=k)
            lines.append(f"{k:32s} indices identical {e.shape}")
            continue
        d = np.abs(a.astype(np.float64) - e.astype(np.float64))
        rel = d / np.maximum(np.abs(e.astype(np.float64)), 1e-30)
        da, dr = (d.max(), rel.max()) if d.size else (0.0, 0.0)
        lines.append(f"{k:32s} max abs {da:.3g}  max rel {dr:.3g}")
        # relative to the value, with the absolute floor of the reduction length (values ~0)
        scale = float(np.abs(e).max()) if e.size else 0.0
        depth = _depth_of(k, depths)
        lines[-1] += f"  (depth {depth}, floor {depth * U32 * scale:.3g})"
        assert_close(a, e, rtol=RTOL, atol=depth * U32 * scale, name=k)
    print("\n" + "\n".join(lines))


def test_checkpoint_layout(case):
    model, report, _ = case
    assert report.config_source == "default:det6d_car"
    assert report.n_tensors == 269 and report.n_parameters == 2_617_678
    assert sum(p.numel() for p in model.parameters()) == 2_617_678
    assert len(model.state_dict()) == 269


def test_end_to_end(case, ours):
    model, _, ref = case
    missing = sorted(set(ref) - set(ours))
    assert not missing, f"tensors not produced: {missing}"
    _compare(ours, ref, sorted(ref), reduction_depths(model.config))


def test_layer_by_layer_backbone(case):
    """Each SA layer fed its reference inputs (sampling and grouping run for SA2 and SA3)."""
    model, _, ref = case
    t = lambda k: torch.from_numpy(ref[k])  # noqa: E731
    sa = model.backbone_3d.SA_modules
    with torch.no_grad():
        # SA1 with the reference indices forced: checks grouping + MLPs + aggregation + confidence
        # alone
        rec: dict = {}
        force = {
            k: ref[k] for k in ref if k.startswith("sa0_") and k.endswith(("_idx", "_idx_cnt"))}
        pts = torch.from_numpy(ref["input_points"])
        sa[0](pts[None, :, :3].contiguous(), pts[None, :, 3:].permute(0, 2, 1).contiguous(), None,
              rec=rec, name="sa0", force=force)
        _compare(rec, ref, ["sa0_xyz", "sa0_features_pre_agg", "sa0_features", "sa0_conf_logits"],
                 reduction_depths(model.config))
        for i in (1, 2):
            rec = {}
            sa[i](
                t(f"sa{i - 1}_xyz"), t(f"sa{i - 1}_features"), t(f"sa{i - 1}_conf_logits"), rec=rec,
                name=f"sa{i}")
            names = sorted(k for k in ref if k.startswith(f"sa{i}_"))
            assert set(names) <= set(rec), sorted(set(names) - set(rec))
            _compare(rec, ref, names, reduction_depths(model.config, start=f"sa{i}"))


def test_layer_by_layer_head(case):
    model, _, ref = case
    rec: dict = {}
    with torch.no_grad():
        model.point_head(
            torch.from_numpy(ref["sa2_xyz"]), torch.from_numpy(ref["sa2_features"]), rec=rec)
        names = sorted(k for k in ref if k.startswith(("vote_", "head_")))
        _compare(rec, ref, names, reduction_depths(model.config, start="head"))
        # decode alone, from the reference codes and vote points
        boxes = decode_boxes(torch.from_numpy(ref["head_reg_codes"]),
                             torch.from_numpy(ref["vote_xyz"][0]), model.config.coder)
    _compare({"head_box_preds": boxes.numpy()}, ref, ["head_box_preds"], ELEMENTWISE)
    # post-processing alone, from the reference scores and boxes, at SCORE_THRESH 0.1 and 0
    res = post_process(ref["head_cls_scores"], ref["head_box_preds"], model.config)
    assert_same_indices(res["indices"], ref["final_point_indices"], name="final_point_indices")
    finals = {f"final_{k}": res[k] for k in ("boxes", "scores", "labels")}
    _compare(finals, ref, ["final_boxes", "final_scores", "final_labels"], ELEMENTWISE)
    import dataclasses

    cfg = model.config
    cfg0 = dataclasses.replace(cfg, model=dataclasses.replace(
        cfg.model, post_processing=dataclasses.replace(cfg.post, score_thresh=0.0)))
    res0 = post_process(ref["head_cls_scores"], ref["head_box_preds"], cfg0)
    assert_same_indices(
        res0["indices"], ref["final_thr0_point_indices"], name="final_thr0_point_indices")


def test_exact_nms_reference_matches(case):
    """The numpy float64 polygon NMS (det6d_rt.reference.nms_bev) gives case_a's keep list."""
    from det6d_rt.reference import nms_bev

    _, _, ref = case
    s = ref["head_cls_scores"][:, 0]
    cand = np.flatnonzero(s >= np.float32(0.1))
    order = cand[np.argsort(-s[cand], kind="stable")]
    keep = order[nms_bev(ref["head_box_preds"][order], s[order], 0.01)]
    assert_same_indices(keep, ref["final_point_indices"], name="nms keep")


def test_predict_from_raw_scan(case, ours, kitti_dir):
    """predict() on the raw KITTI scan (preprocessed, seed 1) gives case_a's final detections."""
    from conftest import load_kitti_scan

    model, _, ref = case
    det = predict(model, load_kitti_scan(kitti_dir, "000000"), seed=1)
    assert set(det) == {"boxes", "scores", "labels"}
    assert det["boxes"].shape == (40, 9)
    _compare(
        {"final_" + k: v for k, v in det.items()}, ref,
        ["final_boxes", "final_scores", "final_labels"], reduction_depths(model.config))


def test_config_is_the_reconstructed_one(case_a_dir):
    ours = C.default_config("det6d_car")
    reconstructed = C.from_yaml(case_a_dir / "det6d_car_reconstructed.yaml")
    # The training-only augmentation section is ours (the reconstruction has none): it does not
    # change the network or its input pipeline at inference.
    import dataclasses

    def inference(dc):
        return dataclasses.replace(dc, data_augmentor=None)

    assert reconstructed.model == ours.model
    assert inference(reconstructed.data_config) == inference(ours.data_config)
