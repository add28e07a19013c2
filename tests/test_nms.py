"""Greedy NMS vs a plain reference, threshold boundary, pre/post max sizes, ties, case_a parity."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import assert_close, assert_same_indices

from det6d_rt import ops, reference


def ref_nms(iou, scores, thr, pre=None, post=None):
    """Textbook greedy NMS on a precomputed IoU matrix: stable descending order, drop if IoU > thr."""
    order = sorted(range(len(scores)), key=lambda i: (-scores[i], i))
    if pre is not None:
        order = order[:pre]
    keep = []
    for i in order:
        if all(iou[i, k] <= thr for k in keep):
            keep.append(i)
    return np.array(keep[:post] if post is not None else keep, dtype=np.int64)


def detections(rng, n, pose=False):
    """Car-sized boxes in clusters, like a detector's raw output."""
    centres = rng.uniform([0, -30], [60, 30], (max(n // 8, 1), 2))
    pick = rng.integers(0, len(centres), n)
    xy = centres[pick] + rng.normal(0, 0.6, (n, 2))
    b = np.c_[xy, rng.normal(-1, 0.2, n), rng.normal([3.9, 1.6, 1.5], 0.2, (n, 3)),
              rng.normal(0, 0.3, n) + pick * 0.7]
    if pose:
        b = np.c_[b, rng.normal(0, 0.15, (n, 2))]
    return b, rng.random(n)


@pytest.mark.parametrize("thr", [0.0, 0.01, 0.1, 0.5, 0.7, 1.0])
@pytest.mark.parametrize("kind", ["bev", "3d"])
def test_matches_plain_greedy(rng, thr, kind):
    b, s = detections(rng, 300, pose=kind == "3d")
    iou = ops.iou_bev(b, b) if kind == "bev" else ops.iou_3d(b, b)
    got = ops.nms(b, s, thr, kind=kind)
    assert_same_indices(got, ref_nms(iou, s, thr))
    assert got.dtype == np.int64


@pytest.mark.parametrize("thr", [0.01, 0.1, 0.5])
def test_matches_exact_polygon_reference(rng, thr):
    """The compiled NMS keeps what det6d_rt.reference.nms_bev (float64 polygon clipping) keeps."""
    b, s = detections(rng, 200)
    assert_same_indices(ops.nms(b, s, thr), reference.nms_bev(b, s, thr))
    want = np.array([[reference.bev_iou(x, y) for y in b[:40]] for x in b[:40]])
    assert_close(ops.iou_bev(b[:40], b[:40]), want, atol=1e-5, name="iou_bev")


def test_pre_and_post_max_size(rng):
    b, s = detections(rng, 200)
    iou = ops.iou_bev(b, b)
    for pre, post in [(50, None), (None, 7), (120, 10), (0, None), (1000, 1000), (None, 0)]:
        got = ops.nms(b, s, 0.1, pre_max_size=pre, post_max_size=post)
        assert_same_indices(got, ref_nms(iou, s, 0.1, pre, post), name=f"pre={pre} post={post}")


def test_threshold_is_strictly_greater():
    # Two 2 × 1 rectangles overlapping by 0.8 × 1: IoU = 0.8 / 3.2; the threshold set to exactly the
    # computed IoU, and one ulp either side.
    b = np.array([[0.0, 0, 0, 2, 1, 1, 0], [1.2, 0, 0, 2, 1, 1, 0]])
    iou = ops.iou_bev(b, b)[0, 1]
    assert iou == pytest.approx(0.8 / 3.2)
    s = np.array([0.9, 0.8])
    assert ops.nms(b, s, iou).tolist() == [0, 1]  # IoU == threshold: kept (mmcv would drop it)
    assert ops.nms(b, s, np.nextafter(iou, 0)).tolist() == [0]
    assert ops.nms(b, s, np.nextafter(iou, 1)).tolist() == [0, 1]


def test_equal_scores_are_stable(rng):
    b, _ = detections(rng, 100)
    s = np.round(rng.random(100) * 4) / 4  # many exact ties
    got = ops.nms(b, s, 0.05)
    assert_same_indices(got, ref_nms(ops.iou_bev(b, b), s, 0.05))
    dup = np.repeat(b[:1], 5, axis=0)
    assert ops.nms(dup, np.ones(5), 0.5).tolist() == [0]
    assert ops.nms(dup, np.array([0.1, 0.5, 0.5, 0.2, 0.5]), 0.5).tolist() == [1]


def test_degenerate_boxes_are_kept(rng):
    b = np.tile([[0.0, 0, 0, 4, 2, 1.5, 0.2]], (3, 1))
    b[1, 3] = 0.0
    assert ops.nms(b, np.array([0.5, 0.9, 0.1]), 0.1).tolist() == [1, 0]


def test_bad_input():
    b = np.tile([[0.0, 0, 0, 4, 2, 1.5, 0.2]], (3, 1))
    with pytest.raises(ValueError, match=r"scores: expected shape \(3,\) \(one per box\), got \(2,\)"):
        ops.nms(b, np.ones(2), 0.1)
    with pytest.raises(ValueError, match=r"scores: expected finite values.*row \(1,\)"):
        ops.nms(b, np.array([1.0, np.nan, 0.0]), 0.1)
    bad = b.copy()
    bad[2, 6] = np.inf
    with pytest.raises(ValueError, match=r"boxes: expected finite values.*row \(2,\)"):
        ops.nms(bad, np.ones(3), 0.1)
    with pytest.raises(ValueError, match=r"boxes: expected shape \(N, 7\) or \(N, 9\), got \(3, 6\)"):
        ops.nms(b[:, :6], np.ones(3), 0.1)
    with pytest.raises(ValueError, match=r"iou_threshold"):
        ops.nms(b, np.ones(3), 1.5)
    with pytest.raises(ValueError, match=r"kind: expected 'bev' or '3d'"):
        ops.nms(b, np.ones(3), 0.1, kind="rotated")
    with pytest.raises(ValueError, match=r"pre_max_size"):
        ops.nms(b, np.ones(3), 0.1, pre_max_size=-1)
    assert ops.nms(np.zeros((0, 9)), np.zeros(0), 0.1).shape == (0,)


@pytest.mark.parametrize("tag, thresh", [("", 0.1), ("thr0_", 0.0)])
def test_case_a_post_processing(case_a_dir, tag, thresh):
    z = np.load(case_a_dir / "intermediates.npz")
    boxes, scores = z["head_box_preds"], z["head_cls_scores"][:, 0]
    cand = np.nonzero(scores >= thresh)[0]  # official SCORE_THRESH mask
    keep = ops.nms(boxes[cand], scores[cand], 0.01, kind="bev", pre_max_size=4096, post_max_size=500)
    sel = cand[keep]
    assert_same_indices(sel, z[f"final_{tag}point_indices"])
    assert np.array_equal(boxes[sel], z[f"final_{tag}boxes"])
    assert np.array_equal(scores[sel], z[f"final_{tag}scores"])


def test_absurd_boxes_do_not_break_the_grid():
    b = np.array([[0.0, 0, 0, 4, 2, 1.5, 0.2], [1e300, -1e300, 0, 1e300, 1e300, 1, 0.3],
                  [0.5, 0, 0, 4, 2, 1.5, 0.2], [-1e300, 1e300, 0, 1e-300, 1e-300, 1, 0.0]])
    s = np.array([0.9, 0.8, 0.7, 0.6])
    for kind in ("bev", "3d"):
        iou = ops.iou_bev(b, b) if kind == "bev" else ops.iou_3d(b, b)
        assert np.isfinite(iou).all()
        assert_same_indices(ops.nms(b, s, 0.1, kind=kind), ref_nms(iou, s, 0.1))


def _random_boxes(n, seed=3):
    r = np.random.default_rng(seed)
    b = np.zeros((n, 7))
    b[:, :2] = r.uniform(0, 20, (n, 2))
    b[:, 3:6] = r.uniform(1, 4, (n, 3))
    b[:, 6] = r.uniform(-3, 3, n)
    return b, r.random(n)


def test_limits_beyond_int64_mean_no_limit():
    b, s = _random_boxes(60)
    full = ops.nms(b, s, 0.1)
    for big in (60, 61, 2**62, 2**63, 2**70):
        assert_same_indices(ops.nms(b, s, 0.1, pre_max_size=big, post_max_size=big), full)
    assert_same_indices(ops.nms(b, s, 0.1, post_max_size=3), full[:3])


@pytest.mark.parametrize("kind", [0, 1])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_private_nms_refuses_non_finite_boxes(kind, bad):
    # NaN never reaches the ranking or the clipping, even through the private module (the runtime
    # drops non-finite boxes before NMS; ops.nms refuses them with the same message).
    from det6d_rt import _ext

    b, s = _random_boxes(40)
    b[17, 3 + kind] = bad
    with pytest.raises(ValueError, match=r"boxes: expected finite values, got .* at row \(17,\)"):
        _ext.nms(b, s, 0.1, kind, -1, -1)
    with pytest.raises(ValueError, match=r"boxes: expected finite values, got .* at row \(17,\)"):
        ops.nms(b, s, 0.1, kind=["bev", "3d"][kind])
    s[3] = np.nan
    b[17, 3 + kind] = 1.0
    with pytest.raises(ValueError, match=r"scores: expected finite values, got nan at row \(3,\)"):
        _ext.nms(b, s, 0.1, kind, -1, -1)
