"""KITTI AP / R3DM / 9-DoF AP from first principles: hand-computed matching, ignore rules,
thresholds, both interpolations, and the R3DM numbers of a hand-built case."""

from __future__ import annotations

import json

import numpy as np
import pytest
from helpers import assert_close

from det6d_rt import reference
from det6d_rt.data.kitti import empty_anno, read_label, write_label
from det6d_rt.eval import evaluate, format_table, rods, to_json
from det6d_rt.eval import kitti as ke
from det6d_rt.eval import overlaps as ov
from det6d_rt.eval.io import fill_missing_bboxes, load_eval_inputs

def anno(
    n,
    name="Car",
    x=None,
    z=None,
    y=1.5,
    dims=(4.0, 1.5, 1.8),
    ry=0.0,
    bbox=None,
    score=None,
    trunc=0.0,
    occ=0,
    pitch=0.0,
    roll=0.0,
    alpha=0.0,
):
    """n camera boxes in a row along x (default 10 m apart) at depth z, with easy-sized 2D boxes."""
    a = empty_anno(n)
    a["name"] = np.broadcast_to(np.asarray(name), (n,)).astype("<U16")
    xs = np.arange(n) * 10.0 if x is None else np.broadcast_to(x, (n,))
    a["location"] = np.stack(
        [xs, np.full(n, y), np.full(n, 20.0) if z is None else np.broadcast_to(z, (n,))], 1
    )
    a["dimensions"] = np.tile(np.asarray(dims, dtype=float), (n, 1))
    a["rotation_y"] = np.broadcast_to(np.asarray(ry, dtype=float), (n,)).copy()
    a["pitch"] = np.broadcast_to(np.asarray(pitch, dtype=float), (n,)).copy()
    a["roll"] = np.broadcast_to(np.asarray(roll, dtype=float), (n,)).copy()
    a["alpha"] = np.broadcast_to(np.asarray(alpha, dtype=float), (n,)).copy()
    a["truncated"] = np.broadcast_to(np.asarray(trunc, dtype=float), (n,)).copy()
    a["occluded"] = np.broadcast_to(np.asarray(occ), (n,)).astype(np.int64)
    if bbox is None:
        bbox = np.stack(
            [np.arange(n) * 100.0, np.full(n, 100.0), np.arange(n) * 100.0 + 80, np.full(n, 160.0)],
            1,
        )
    a["bbox"] = np.broadcast_to(np.asarray(bbox, dtype=float), (n, 4)).copy()
    if score is not None:
        a["score"] = np.broadcast_to(np.asarray(score, dtype=float), (n,)).copy()
    return a


def det_of(gt, score, **changes):
    d = {k: np.array(v, copy=True) for k, v in gt.items()}
    d["score"] = np.broadcast_to(np.asarray(score, dtype=float), (len(gt["name"]),)).copy()
    for k, v in changes.items():
        d[k] = v
    return d


# ---------------------------------------------------------------- overlaps


def _shapely_inter(a, b):
    sg = pytest.importorskip("shapely.geometry")
    sa = pytest.importorskip("shapely.affinity")

    def poly(r):
        p = sg.box(-r[2] / 2, -r[3] / 2, r[2] / 2, r[3] / 2)
        return sa.translate(sa.rotate(p, r[4], use_radians=True, origin=(0, 0)), r[0], r[1])

    return np.array([[poly(x).intersection(poly(y)).area for y in b] for x in a])


def test_reference_bev_intersection_matches_shapely(rng):
    a = np.c_[rng.uniform(-2, 2, (40, 2)), rng.uniform(0.3, 4, (40, 2)), rng.uniform(-4, 4, 40)]
    b = np.c_[rng.uniform(-2, 2, (30, 2)), rng.uniform(0.3, 4, (30, 2)), rng.uniform(-4, 4, 30)]
    b[0] = a[0]  # identical pair
    b[1] = a[1] + [0, 0, 0, 0, np.pi / 2]  # crossed
    got = reference.bev_intersection_areas(a, b)
    assert_close(got, _shapely_inter(a, b), atol=1e-9, name="area")


def test_compiled_bev_overlap_agrees_with_reference(rng):
    g = anno(6, x=rng.uniform(-3, 3, 6), z=rng.uniform(18, 22, 6), ry=rng.uniform(-3, 3, 6))
    d = anno(5, x=rng.uniform(-3, 3, 5), z=rng.uniform(18, 22, 5), ry=rng.uniform(-3, 3, 5))
    a9, b9 = ov._pseudo(g), ov._pseudo(d)
    assert_close(
        ov._bev_inter(a9, b9, use_ops=False), ov._bev_inter(a9, b9), atol=1e-9, name="bev inter"
    )


def test_image_box_overlap_by_hand():
    a = np.array([[0, 0, 10, 10.0]])
    b = np.array([[5, 0, 15, 10.0], [20, 20, 30, 30.0], [0, 0, 5, 5.0]])
    assert_close(ov.image_box_overlap(a, b), [[50 / 150, 0, 25 / 100]])
    # criterion 0 divides by the area of a (the DontCare rule)
    assert_close(ov.image_box_overlap(a, b, criterion=0), [[0.5, 0, 0.25]])


def test_official_3d_iou_heights_are_camera_y_down():
    g = anno(1, y=1.5, dims=(4.0, 2.0, 2.0))
    # bottom 1 m higher (camera y points down): half overlap
    d = anno(1, y=0.5, dims=(4.0, 2.0, 2.0))
    assert_close(ov.bev_overlap(g, d), [[1.0]])
    assert_close(ov.official_3d_overlap(g, d), [[1 / 3]])
    # BEV: 90° rotation of a 4 x 2 footprint about the same centre overlaps 2 x 2 = 4 of 8 + 8 - 4.
    d2 = anno(1, y=1.5, dims=(4.0, 2.0, 2.0), ry=np.pi / 2)
    assert_close(ov.bev_overlap(g, d2), [[4 / 12]])


def test_full_pose_iou_reduces_to_official_when_upright(rng):
    g = anno(
        5,
        x=rng.uniform(-2, 2, 5),
        z=rng.uniform(19, 21, 5),
        y=rng.uniform(1, 2, 5),
        ry=rng.uniform(-3, 3, 5),
    )
    d = anno(
        4,
        x=rng.uniform(-2, 2, 4),
        z=rng.uniform(19, 21, 4),
        y=rng.uniform(1, 2, 4),
        ry=rng.uniform(-3, 3, 4),
    )
    assert_close(
        ov.full_pose_3d_overlap(g, d), ov.official_3d_overlap(g, d), atol=1e-9, name="9dof vs 7dof"
    )


def test_center_score_threshold_is_about_one_metre():
    assert ov.score_from_distance(1.0) > 0.53 > ov.score_from_distance(1.03)
    assert ov.score_from_distance(2.19) > 0.20 > ov.score_from_distance(2.2)


# ---------------------------------------------------------------- matching, thresholds


def test_first_pass_takes_highest_score_threshold_pass_largest_overlap():
    ovl = np.array([[0.8, 0.9]])  # one gt, two detections
    s, gi, dj = ke.frame_statistics(ovl, np.array([0]), np.array([0, 0]), np.array([0.5, 0.3]), 0.7)
    assert s.tolist() == [0.5] and gi.tolist() == [0] and dj.tolist() == [0]
    tp, fp, fn, _ = ke.frame_statistics(
        ovl,
        np.array([0]),
        np.array([0, 0]),
        np.array([0.5, 0.3]),
        0.7,
        thresholds=np.array([0.3, 0.4]),
    )
    # at 0.3 both are live: the 0.9-overlap one matches, the other is a false positive
    assert tp.tolist() == [1, 1] and fp.tolist() == [1, 0] and fn.tolist() == [0, 0]


def test_min_overlap_is_strict():
    tp, fp, fn, _ = ke.frame_statistics(
        np.array([[0.7]]),
        np.array([0]),
        np.array([0]),
        np.array([1.0]),
        0.7,
        thresholds=np.array([0.0]),
    )
    assert (tp[0], fp[0], fn[0]) == (0, 1, 1)


def test_ignored_ground_truth_and_detection_absorb_matches():
    thr = np.array([0.0])

    def _tp_fp_fn(gt_ignore, det_ignore):
        """(TP, FP, FN) at threshold 0 of one detection overlapping one gt at IoU 0.9."""
        stats = ke.frame_statistics(np.array([[0.9]]), np.array([gt_ignore]),
                                    np.array([det_ignore]), np.array([1.0]), 0.7, thr)
        return [x[0] for x in stats[:3]]

    # gt flagged 1 (e.g. Van for Car) takes the detection: neither TP, FP nor FN
    assert _tp_fp_fn(gt_ignore=1, det_ignore=0) == [0, 0, 0]
    # detection flagged 1 (too small): the gt is not missed, nothing counts
    assert _tp_fp_fn(gt_ignore=0, det_ignore=1) == [0, 0, 0]
    # a normal detection is preferred over an ignored one even with less overlap
    tp, fp, fn, _ = ke.frame_statistics(
        np.array([[0.95, 0.8]]), np.array([0]), np.array([1, 0]), np.array([1.0, 1.0]), 0.7, thr
    )
    assert (tp[0], fp[0], fn[0]) == (1, 0, 0)


def test_dontcare_region_removes_false_positive():
    thr = np.array([0.0])
    args = (np.zeros((0, 1)), np.zeros(0, np.int64), np.array([0]), np.array([1.0]), 0.5, thr)
    assert ke.frame_statistics(*args)[1][0] == 1
    assert ke.frame_statistics(*args, dc_overlaps=np.array([[0.6]]))[1][0] == 0
    assert ke.frame_statistics(*args, dc_overlaps=np.array([[0.4]]))[1][0] == 1


def test_get_thresholds_by_hand():
    scores = np.linspace(1.0, 0.2, 80)  # 80 TPs of 80 gt: recall steps 1/80, sampling steps 1/40
    thr = ke.get_thresholds(scores.copy(), 80)
    assert_close(thr, scores[[0] + list(range(1, 80, 2))])
    assert len(ke.get_thresholds(scores[:4].copy(), 4)) == 4  # few gt: every score is a sample
    assert ke.get_thresholds(np.zeros(0), 0).size == 0


def test_clean_data_difficulties():
    g = anno(
        5,
        name=["Car", "Car", "Van", "Pedestrian", "DontCare"],
        occ=[0, 2, 0, 0, -1],
        bbox=[[0, 0, 50, 50], [0, 0, 50, 30], [0, 0, 50, 50], [0, 0, 50, 50], [0, 0, 9, 9]],
    )
    d = anno(2, name=["Car", "Car"], bbox=[[0, 0, 50, 50], [0, 0, 50, 30]], score=1.0)
    n, ig_g, ig_d, dc = ke.clean_data(g, d, "Car", 0)
    assert (
        n == 1
        and ig_g.tolist() == [0, 1, 1, -1, -1]
        and ig_d.tolist() == [0, 1]
        and dc.shape == (1, 4)
    )
    n, ig_g, ig_d, _ = ke.clean_data(g, d, "Car", 2)
    assert n == 2 and ig_g.tolist() == [0, 0, 1, -1, -1] and ig_d.tolist() == [0, 0]
    n, ig_g, _, _ = ke.clean_data(g, d, "Pedestrian", 1)
    assert n == 1 and ig_g.tolist() == [-1, -1, -1, 0, -1]


# ---------------------------------------------------------------- AP end to end


def _frames(n_obj, per_frame=4):
    gts = []
    for f in range(0, n_obj, per_frame):
        gts.append(anno(min(per_frame, n_obj - f)))
    return gts


def test_perfect_detections_give_100():
    gts = _frames(80)
    dts = [det_of(g, np.linspace(0.9, 0.5, len(g["name"])) - 0.01 * i) for i, g in enumerate(gts)]
    r = evaluate(gts, dts, classes=["Car"], metrics=["bbox", "bev", "3d"])
    for m in ("bbox", "bev", "3d"):
        assert_close(r["metrics"][m]["ap_r40"][0], np.full((4, 2), 100.0), name=m)
        assert_close(r["metrics"][m]["ap_r11"][0], np.full((4, 2), 100.0), name=m)
    assert_close(r["metrics"]["bbox"]["aos_r40"][0], np.full((4, 2), 100.0), name="aos")
    row = r["r3dm"]["Car"][0]
    assert row["AP_cd_R40"] == 100 and row["ATS"] == 100 and row["ASS"] == 100 and row["AOS"] == 100
    assert row["RODS_R40"] == 100 and row["num_tp"] == 80


def test_half_recall_r40_and_r11_by_hand():
    gts = _frames(80)
    # Detect the first two objects of every frame only: 40 of 80, precision 1 everywhere.
    dts = []
    for i, g in enumerate(gts):
        d = det_of(g, 1.0 - 0.01 * i)
        dts.append({k: v[:2] for k, v in d.items()})
    r = evaluate(gts, dts, classes=["Car"], metrics=["3d"], r3dm=False)
    # 40 TP scores over 80 gt: 21 sample thresholds (recall 0 … 0.5), precision 1 at each.
    assert_close(r["metrics"]["3d"]["ap_r40"][0, 1, 0], 20 / 40 * 100)
    assert_close(r["metrics"]["3d"]["ap_r11"][0, 1, 0], 6 / 11 * 100)


def test_score_sweep_precision_by_reference():
    gts = _frames(80)
    rng = np.random.default_rng(3)
    tp_scores = rng.uniform(0.2, 0.9, 80)
    fp_scores = rng.uniform(0.0, 1.0, 20)
    dts = []
    k = 0
    for i, g in enumerate(gts):
        n = len(g["name"])
        d = det_of(g, tp_scores[k : k + n])
        k += n
        if i < 20:  # one false positive far away in each of the 20 frames
            fp = anno(1, x=500.0, score=fp_scores[i])
            d = {key: np.concatenate([d[key], fp[key]]) for key in d}
        dts.append(d)
    r = evaluate(gts, dts, classes=["Car"], metrics=["bev"], r3dm=False)
    # Reference: thresholds from the sorted TP scores; precision = TP / (TP + FP) above each.
    thr = ke.get_thresholds(tp_scores.copy(), 80)
    prec = np.array(
        [(tp_scores >= t).sum() / ((tp_scores >= t).sum() + (fp_scores >= t).sum()) for t in thr]
    )
    prec = np.maximum.accumulate(prec[::-1])[::-1]
    full = np.zeros(41)
    full[: len(prec)] = prec
    assert_close(r["metrics"]["bev"]["precision"][0, 1, 0], full, name="precision")
    assert_close(r["metrics"]["bev"]["ap_r40"][0, 1, 0], full[1:].sum() / 40 * 100)


def test_ignore_rules_end_to_end():
    # 80 easy cars + 80 Vans: Car detections on the Vans are neither TP nor FP; Van is not Car.
    cars, vans = _frames(80), [anno(4, name="Van", z=40.0) for _ in range(20)]
    gts = [{k: np.concatenate([c[k], v[k]]) for k in c} for c, v in zip(cars, vans)]
    dts = [det_of(g, 0.8, name=np.array(["Car"] * 8)) for g in gts]
    r = evaluate(gts, dts, classes=["Car"], metrics=["3d"], r3dm=False)
    assert_close(r["metrics"]["3d"]["ap_r40"][0, :, 0], np.full(4, 100.0))
    # a small (30 px) car is a miss in moderate, ignored in easy
    gts2 = [dict(g) for g in cars]
    for g in gts2:
        g["bbox"] = g["bbox"].copy()
        g["bbox"][0, 3] = g["bbox"][0, 1] + 30
    dts2 = [{k: v[1:] for k, v in det_of(g, 0.9).items()} for g in gts2]
    r = evaluate(gts2, dts2, classes=["Car"], metrics=["3d"], r3dm=False)
    assert r["metrics"]["3d"]["num_valid_gt"][0].tolist() == [60, 80, 80, 80]
    assert_close(r["metrics"]["3d"]["ap_r40"][0, 0, 0], 100.0)
    assert r["metrics"]["3d"]["ap_r40"][0, 1, 0] < 100.0


def test_empty_predictions_and_unknown_frames():
    gts = _frames(8)
    r = evaluate(gts, [empty_anno(0) for _ in gts], classes=["Car"])
    assert np.all(r["metrics"]["3d"]["ap_r40"] == 0)
    assert np.isnan(r["r3dm"]["Car"][0]["ATS"]) and r["r3dm"]["Car"][0]["num_tp"] == 0
    with pytest.raises(ValueError, match="without ground truth"):
        evaluate({"000001": gts[0]}, {"000001": gts[0], "000002": gts[1]})
    with pytest.raises(ValueError, match="expected 2 frames"):
        evaluate(gts[:2], gts[:1])
    with pytest.raises(ValueError, match="score: expected finite"):
        evaluate(gts[:1], [det_of(gts[0], np.nan)], classes=["Car"])
    with pytest.raises(ValueError, match="without a 2D box"):
        d = det_of(gts[0], 0.5, bbox=np.zeros((4, 4)))
        evaluate(gts[:1], [d], classes=["Car"])


# ---------------------------------------------------------------- R3DM


def test_r3dm_hand_built_case():
    gts = [anno(1, pitch=0.05) for _ in range(50)]
    dts = []
    for g in gts:
        d = det_of(g, 0.9)
        d["location"] = d["location"] + [0.3, 0.0, 0.0]
        d["dimensions"] = d["dimensions"] * [1.1, 1.0, 1.0]
        d["rotation_y"] = d["rotation_y"] + 0.1
        d["pitch"] = np.zeros(1)
        dts.append(d)
    r = evaluate(gts, dts, classes=["Car"], metrics=[])
    row = r["r3dm"]["Car"][0]
    assert row["num_tp"] == 50
    assert_close(row["AP_cd_R40"], 100.0)
    assert_close(row["ATS"], 70.0)
    assert_close(row["ASS"], 100 / 1.1)
    assert_close(row["AOS"], 85.0)  # 1 - (0.1 yaw + 0.05 pitch + 0 roll)
    assert_close(row["RODS_R40"], 50 + (70 + 100 / 1.1 + 85) / 6)
    # 1.5 m off: no match at the strict score, a match at the loose one
    far = [det_of(g, 0.9, location=g["location"] + [1.5, 0, 0]) for g in gts]
    r = evaluate(gts, far, classes=["Car"], metrics=[])
    assert r["r3dm"]["Car"][0]["AP_cd_R40"] == 0 and r["r3dm"]["Car"][1]["AP_cd_R40"] == 100
    assert_close(r["r3dm"]["Car"][1]["ATS"], 0.0)  # mean error 1.5 m clips to 0


def test_rods_formula():
    # The paper's table row (RODS 85.48) could not be retrieved; this checks the formula on our own
    # numbers: 0.5 AP_cd + (ATS + ASS + AOS) / 6, in percent.
    assert_close(rods(90.0, 80.0, 85.0, 75.0), 45.0 + 240.0 / 6)
    assert_close(rods(100.0, 100.0, 100.0, 100.0), 100.0)


def test_9dof_ap_sees_pitch_errors_that_7dof_misses():
    # heading along the camera z axis (LiDAR x): pitch tilts the 4 m length about the bottom centre
    gts = [anno(4, ry=-np.pi / 2, pitch=np.deg2rad(15)) for _ in range(20)]
    dts = [det_of(g, 0.5 + 0.01 * i, pitch=np.zeros(4)) for i, g in enumerate(gts)]
    r = evaluate(gts, dts, classes=["Car"], metrics=["3d", "9dof"])
    assert_close(r["metrics"]["3d"]["ap_r40"][0, :, 0], np.full(4, 100.0))
    assert np.all(r["metrics"]["9dof"]["ap_r40"][0, :, 0] == 0)  # full-pose IoU < 0.7 at 15° pitch
    good = [det_of(g, 0.5 + 0.01 * i) for i, g in enumerate(gts)]
    r = evaluate(gts, good, classes=["Car"], metrics=["9dof"])
    assert_close(r["metrics"]["9dof"]["ap_r40"][0, :, 0], np.full(4, 100.0))


# ---------------------------------------------------------------- files, calib, CLI


def test_projected_2d_boxes_match_labels(kitti_dir):
    from det6d_rt.data.calib import Calibration

    gt = read_label(kitti_dir / "training" / "label_2" / "000001.txt")
    calib = Calibration.from_file(kitti_dir / "training" / "calib" / "000001.txt")
    keep = (gt["name"] != "DontCare") & (gt["truncated"] == 0)
    d = {k: v[keep] for k, v in gt.items()}
    d["bbox"] = np.zeros_like(d["bbox"])
    filled = fill_missing_bboxes(d, calib, (375, 1242))
    iou = np.diag(ov.image_box_overlap(filled["bbox"], gt["bbox"][keep]))
    assert np.all(iou > 0.7), iou


def test_cli_on_real_labels(kitti_dir, tmp_path, capsys):
    from det6d_rt.cli_eval import main_eval

    ids = ["000001", "000003", "000004", "000008"]
    pred = tmp_path / "pred"
    for i, f in enumerate(ids):
        gt = read_label(kitti_dir / "training" / "label_2" / f"{f}.txt")
        keep = gt["name"] != "DontCare"
        d = {k: v[keep] for k, v in gt.items()}
        d["score"] = np.linspace(0.9, 0.3, keep.sum())
        d["bbox"] = np.zeros_like(d["bbox"])  # results without 2D boxes: projected with --calib
        write_label(pred / f"{f}.txt", d, with_score=True)
    split = tmp_path / "val.txt"
    split.write_text("\n".join(ids) + "\n")
    out = tmp_path / "r.json"
    rc = main_eval(
        [
            str(kitti_dir / "training" / "label_2"),
            str(pred),
            "--split",
            str(split),
            "--calib",
            str(kitti_dir / "training" / "calib"),
            "--json",
            str(out),
            "--plot",
            str(tmp_path / "p.png"),
            "--classes",
            "Car",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "AP_cd" in text and "RODS" in text
    js = json.loads(out.read_text())
    assert js["r3dm"]["Car"][0]["ATS"] > 99.9  # predictions are the labels (rounded to 4 decimals)
    assert js["ap"]["3d"]["Car"][0]["all_R40"] > 0
    assert (tmp_path / "p.png").stat().st_size > 0
    # a prediction file for a frame without ground truth is an error
    write_label(pred / "999999.txt", d, with_score=True)
    with pytest.raises(SystemExit):
        main_eval([str(kitti_dir / "training" / "label_2"), str(pred), "--quiet"])
    with pytest.raises(ValueError, match="without ground truth"):
        load_eval_inputs(kitti_dir / "training" / "label_2", pred, split)


def test_format_and_json_roundtrip():
    gts = _frames(8)
    r = evaluate(
        gts,
        [det_of(g, 0.7) for g in gts],
        classes=["Car", "Pedestrian"],
        metrics=["bbox", "bev", "3d"],
    )
    text = format_table(r)
    assert "Pedestrian" in text and "3D easy" in text
    json.dumps(to_json(r))


def _loop_statistics(ovl, ig_gt, ig_dt, scores, mo, thr, dc, dalpha):
    """Plain-loop statement of the per-threshold matching rules (one threshold), to cross-check."""
    g_n, d_n = ovl.shape
    assigned = [False] * d_n
    tp = fp = fn = 0
    sim = 0.0
    for i in range(g_n):
        if ig_gt[i] == -1:
            continue
        best, best_ov, best_ign = -1, 0.0, -1
        for j in range(d_n):
            if ig_dt[j] == -1 or assigned[j] or scores[j] < thr or not ovl[i, j] > mo:
                continue
            if ig_dt[j] == 0 and (best == -1 or ovl[i, j] > best_ov):
                best, best_ov = j, ovl[i, j]
            elif ig_dt[j] == 1 and best_ign == -1:
                best_ign = j
        j = best if best != -1 else best_ign
        if j == -1:
            fn += ig_gt[i] == 0
            continue
        assigned[j] = True
        if ig_gt[i] == 0 and ig_dt[j] == 0:
            tp += 1
            sim += (1 + np.cos(dalpha[i, j])) / 2
    for j in range(d_n):
        if ig_dt[j] == 0 and not assigned[j] and scores[j] >= thr:
            if any(dc[j, c] > mo for c in range(dc.shape[1])):
                continue
            fp += 1
    return tp, fp, fn, sim


def test_vectorised_matching_equals_loop_statement(rng):
    for _ in range(60):
        g_n, d_n, c_n = rng.integers(0, 7), rng.integers(0, 9), rng.integers(0, 3)
        ovl = np.where(rng.random((g_n, d_n)) < 0.5, rng.random((g_n, d_n)), 0.0)
        ig_gt = rng.choice([-1, 0, 0, 1], g_n)
        ig_dt = rng.choice([-1, 0, 0, 1], d_n)
        scores = rng.choice([0.2, 0.5, 0.7, 0.9], d_n)  # ties included
        dc = rng.random((d_n, c_n))
        dalpha = rng.uniform(-3, 3, (g_n, d_n))
        thr = np.array([0.0, 0.2, 0.5, 0.6, 0.9, 1.0])
        tp, fp, fn, sim = ke.frame_statistics(ovl, ig_gt, ig_dt, scores, 0.4, thr, dc, dalpha)
        for t in range(len(thr)):
            want = _loop_statistics(ovl, ig_gt, ig_dt, scores, 0.4, thr[t], dc, dalpha)
            assert (tp[t], fp[t], fn[t]) == want[:3], (t, want)
            assert_close(sim[t], want[3], atol=1e-12)


def test_eval_and_slope_tools_run_without_torch():
    import subprocess
    import sys

    code = (
        "import sys; sys.modules['torch'] = None\n"
        "import numpy as np\n"
        "from det6d_rt.eval import evaluate\n"
        "from det6d_rt.data.augment import slope_augment\n"
        "from det6d_rt.data.kitti import empty_anno\n"
        "a = empty_anno(1); a['name'] = np.array(['Car']); a['dimensions'][:] = 1\n"
        "a['bbox'][:] = [0, 0, 50, 50]; a['score'][:] = 1\n"
        "evaluate([a], [a], classes=['Car'])\n"
        "slope_augment(np.zeros((4, 4)), np.zeros((0, 7)), np.random.default_rng(0))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
