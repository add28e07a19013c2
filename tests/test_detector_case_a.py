"""Parity of det6d-export + Detector with the official Det6D model (shared reference case A).

Case A: the official De6D classes run on CPU in fp32 with random weights on KITTI 000000 (see the
case's README). The input has exactly 16384 in-range points, so the Detector uses it as is.
"""

from __future__ import annotations

import numpy as np
import pytest

from helpers import assert_close, assert_same_indices

pytest.importorskip("torch")
pytest.importorskip("onnx")


@pytest.fixture(scope="module")
def case_a(case_a_dir):
    return dict(np.load(case_a_dir / "intermediates.npz"))


@pytest.fixture(scope="module")
def artifact(case_a_dir, tmp_path_factory):
    from det6d_export.exporter import export_artifact

    out = tmp_path_factory.mktemp("case_a") / "artifact"
    return export_artifact(
        case_a_dir / "checkpoint_seed1.pth",
        case_a_dir / "det6d_car_reconstructed.yaml",
        out,
        log=lambda s: None,
    )


@pytest.fixture(scope="module")
def detector(artifact):
    from det6d_rt import Detector

    return Detector(artifact, num_threads=2)


@pytest.fixture(scope="module")
def end_to_end(detector, case_a_dir):
    points = np.load(case_a_dir / "input_points.npy")
    return detector.run_with_intermediates(points)


def _report(name, got, want):
    d = np.abs(np.asarray(got, np.float64) - want)
    print(
        f"{name:28s} max abs {d.max():.2e}  max rel {d.max() / max(np.abs(want).max(), 1e-12):.2e}"
    )


def _near_boundary(ref, centre_key, src_key, radius, centre, margin=1e-3):
    """True if some source point's d² to the reference centre is within `margin` of radius²."""
    c = ref[centre_key][0][centre]
    d = ref[src_key][0] - c
    d2 = (d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) + d[:, 2] * d[:, 2]
    return bool(np.any(np.abs(d2 - np.float32(radius) ** 2) < margin))


def test_end_to_end_indices_identical(end_to_end, case_a, detector):
    _, rec = end_to_end
    for i, layer in enumerate(detector.pipeline.layers):
        assert_same_indices(
            rec[f"sa{i}_sample_idx"], case_a[f"sa{i}_sample_idx"][0], name=f"sa{i}_sample_idx"
        )
        for s in range(len(layer.scales)):
            assert_same_indices(
                rec[f"sa{i}_scale{s}_idx_cnt"],
                case_a[f"sa{i}_scale{s}_idx_cnt"][0],
                name=f"sa{i}_scale{s}_idx_cnt",
            )
            assert_same_indices(
                rec[f"sa{i}_scale{s}_idx"],
                case_a[f"sa{i}_scale{s}_idx"][0],
                name=f"sa{i}_scale{s}_idx",
            )


def test_end_to_end_head_groups(end_to_end, case_a, detector):
    """Head ball-query counts equal the official ones except where a point lies on the ball's
    surface.

    The vote points carry ~2e-5 m of fp32 summation noise (the official torch conv itself is 1e-5
    away from the float64 value), and one source point of case A lies 1.3e-5 m from the 4.8 m sphere
    of vote point 254; such a pair may flip. test_layer_by_layer feeds the official vote points and
    requires every head group to be identical.
    """
    _, rec = end_to_end
    for s, sc in enumerate(detector.pipeline.head.scales):
        got, want = rec[f"head_sa_scale{s}_idx_cnt"], case_a[f"head_sa_scale{s}_idx_cnt"][0]
        for m in np.flatnonzero(got != want):
            assert _near_boundary(case_a, "vote_xyz", "sa2_xyz", sc.r_out, m), (
                f"head scale {s} centre {m}: count {got[m]} != official {want[m]} and no point "
                "near the ball"
            )


def test_end_to_end_detections(end_to_end, case_a):
    det, rec = end_to_end
    assert_same_indices(rec["final_point_indices"], case_a["final_point_indices"], name="kept set")
    assert_close(det.boxes, case_a["final_boxes"], rtol=0, atol=1e-3, name="final_boxes")
    assert_close(det.scores, case_a["final_scores"], rtol=0, atol=1e-4, name="final_scores")
    assert_same_indices(det.labels, case_a["final_labels"], name="final_labels")
    assert det.boxes.dtype == np.float32 and det.boxes.shape == (40, 9)
    assert det.names == ["Car"] * 40
    _report("final_boxes", det.boxes, case_a["final_boxes"])
    _report("final_scores", det.scores, case_a["final_scores"])


def test_score_threshold_zero(artifact, case_a_dir, case_a):
    from det6d_rt import Detector

    det = Detector(artifact, num_threads=2, score_threshold=0.0).run(
        np.load(case_a_dir / "input_points.npy")
    )
    assert len(det) == case_a["final_thr0_boxes"].shape[0]
    assert_close(det.boxes, case_a["final_thr0_boxes"], rtol=0, atol=1e-3, name="final_thr0_boxes")
    assert_close(
        det.scores, case_a["final_thr0_scores"], rtol=0, atol=1e-4, name="final_thr0_scores"
    )


def test_layer_by_layer(detector, case_a_dir, case_a):
    """Every stage fed the official inputs of that stage; outputs compared with the official
    outputs."""
    ref = case_a
    n_sa = len(detector.pipeline.layers)
    ov = {f"sa{i}_sample_idx": ref[f"sa{i}_sample_idx"][0] for i in range(n_sa)}
    ov.update({f"sa{i}_features_pre_agg": ref[f"sa{i}_features_pre_agg"][0].T for i in range(n_sa)})
    ov.update(
        {
            f"sa{i}_conf_logits": ref[f"sa{i}_conf_logits"][0]
            for i in range(n_sa)
            if f"sa{i}_conf_logits" in ref
        }
    )
    ov["vote_xyz"] = ref["vote_xyz"][0]
    ov["head_sa_features"] = ref["head_sa_features"][0].T
    _, rec = detector.run_with_intermediates(np.load(case_a_dir / "input_points.npy"), overrides=ov)
    print()
    for i in range(n_sa):
        # sampling given the official inputs (S-FPS weights from the official logits of layer i-1)
        for key in [k for k in ref if k.startswith(f"sa{i}_sample") and k.endswith("_local_idx")]:
            assert_same_indices(rec[key], ref[key][0], name=key)
        for s in range(3):
            assert_same_indices(
                rec[f"sa{i}_scale{s}_idx"],
                ref[f"sa{i}_scale{s}_idx"][0],
                name=f"sa{i}_scale{s}_idx",
            )
        for key, want, tol in [
            (f"sa{i}_features_pre_agg", ref[f"sa{i}_features_pre_agg"][0].T, 1e-5),
            (f"sa{i}_features", ref[f"sa{i}_features"][0].T, 1e-5),
            (f"sa{i}_conf_logits", ref.get(f"sa{i}_conf_logits", [None])[0], 4e-5),
        ]:
            if want is None:
                continue
            _report(key, rec[key], want)
            assert_close(rec[key], want, rtol=0, atol=tol, name=key)
    _report("vote_offsets_raw", rec["vote_offsets_raw"], ref["vote_offsets_raw"][0].T)
    assert_close(
        rec["vote_offsets_raw"],
        ref["vote_offsets_raw"][0].T,
        rtol=0,
        atol=1e-4,
        name="vote_offsets_raw",
    )
    for s in range(2):
        assert_same_indices(
            rec[f"head_sa_scale{s}_idx_cnt"],
            ref[f"head_sa_scale{s}_idx_cnt"][0],
            name=f"head_sa_scale{s}_idx_cnt",
        )
        assert_same_indices(
            rec[f"head_sa_scale{s}_idx"],
            ref[f"head_sa_scale{s}_idx"][0],
            name=f"head_sa_scale{s}_idx",
        )
    for key, want, tol in [
        ("head_sa_features", ref["head_sa_features"][0].T, 1e-4),
        ("head_shared_fc_features", ref["head_shared_fc_features"][0].T, 1e-4),
        ("head_cls_logits", ref["head_cls_logits"], 1e-4),
        ("head_reg_codes", ref["head_reg_codes"], 2e-4),
        ("head_box_preds", ref["head_box_preds"], 1e-3),
        ("head_cls_scores", ref["head_cls_scores"], 1e-4),
    ]:
        _report(key, rec[key], want)
        assert_close(rec[key], want, rtol=0, atol=tol, name=key)


def test_export_graph_check(artifact, case_a_dir):
    """Every exported graph vs the unfolded checkpoint in float64 (the exporter's verify step 1)."""
    from det6d_export.verify import check_graphs

    res = check_graphs(artifact, case_a_dir / "checkpoint_seed1.pth", log=lambda s: None)
    assert len(res) >= 20
    bad = [r for r in res if not r[3]]
    assert not bad, bad
