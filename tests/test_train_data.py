"""Training data: GT database + sampling on a slope, augmentation order / reproducibility, 9-DoF
labels through flip and rotation, DATA_AUGMENTOR errors, bad files, the real KITTI frames."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from det6d_rt.boxes import boxes_to_corners, rotation_matrices
from det6d_rt.config import ConfigError, default_config, from_dict
from det6d_rt.data import augment as aug
from det6d_rt.data.kitti import lidar_boxes_to_anno, write_label, write_velodyne
from det6d_rt.ops import iou_bev
from det6d_rt.preprocess import preprocess
from det6d_rt.sim.render import kitti_calibration
from det6d_rt.train import gt_database as gdb
from det6d_rt.train.augmentor import AugmentorConfig
from det6d_rt.train.dataset import BadFrameWarning, KittiTrainDataset, collate

G = aug.KITTI_GROUND_Z
CALIB = kitti_calibration()
SCENE_TAG, SOURCE_GROUND_TAG, OBJECT_TAG = 0.25, 0.5, 0.75


# --------------------------------------------------------------------------------------------------
# synthetic KITTI-layout folders


def box_points(box, n, rng, tag):
    """n points filling a (9-DoF) box, bottom points touching its bottom face."""
    local = np.c_[rng.uniform(-0.45, 0.45, (n, 2)), rng.uniform(-0.5, 0.45, n)] * box[3:6]
    local[: n // 10, 2] = -0.5 * box[5] + 0.005  # wheels on the ground
    xyz = local @ rotation_matrices(box[None])[0].T + box[:3]
    return np.c_[xyz, np.full(n, tag)]


def flat_ground(rng, tag, x=(2, 50), y=(-20, 20), step=0.4, z=G - 0.03):
    gx, gy = np.meshgrid(np.arange(*x, step), np.arange(*y, step))
    xy = np.c_[gx.ravel(), gy.ravel()] + rng.uniform(-0.1, 0.1, (gx.size, 2))
    return np.c_[xy, np.full(len(xy), z), np.full(len(xy), tag)]


def car_boxes(rng, n, z_bottom=G, x=(6, 44), y=(-14, 14)):
    """n non-overlapping flat cars on a jittered grid."""
    cells = [(cx, cy) for cx in np.linspace(*x, 5) for cy in np.linspace(*y, 4)]
    pick = rng.choice(len(cells), n, replace=False)
    out = []
    for k in pick:
        cx, cy = cells[k]
        dims = [rng.uniform(3.6, 4.4), rng.uniform(1.6, 1.9), rng.uniform(1.4, 1.6)]
        out.append(
            [
                cx + rng.uniform(-1, 1),
                cy + rng.uniform(-1, 1),
                z_bottom + dims[2] / 2,
                *dims,
                rng.uniform(-np.pi, np.pi),
                0.0,
                0.0,
            ]
        )
    return np.array(out)


def write_frame(root: Path, fid: str, points, boxes, names=None, with_pose=True):
    write_velodyne(root / "velodyne" / f"{fid}.bin", np.asarray(points, dtype=np.float32))
    names = ["Car"] * len(boxes) if names is None else names
    anno = lidar_boxes_to_anno(
        np.asarray(boxes).reshape(-1, 9), CALIB, names, image_shape=(375, 1242)
    )
    write_label(root / "label_2" / f"{fid}.txt", anno, with_pose=with_pose)
    (root / "calib").mkdir(parents=True, exist_ok=True)
    (root / "calib" / f"{fid}.txt").write_text(CALIB.to_text())


def write_split(root: Path, ids, name="train"):
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    (root / "ImageSets" / f"{name}.txt").write_text("\n".join(ids) + "\n")


def source_folder(root: Path, rng, frames=3, cars=8):
    """Flat frames with cars (the GT database source)."""
    ids = []
    for k in range(frames):
        fid = f"{k:06d}"
        boxes = car_boxes(rng, cars)
        pts = [flat_ground(rng, SOURCE_GROUND_TAG)] + [
            box_points(b, int(rng.integers(100, 400)), rng, OBJECT_TAG) for b in boxes
        ]
        write_frame(root, fid, np.concatenate(pts), boxes)
        ids.append(fid)
    write_split(root, ids)
    return ids


def tilt_normal(ry, rx):
    return rotation_matrices(np.zeros(1), np.array([ry]), np.array([rx]))[0][:, 2]


def config_dict(steps, num_train=16384, fov=False):
    d = default_config().to_dict()
    d["DATA_CONFIG"]["FOV_POINTS_ONLY"] = fov
    d["DATA_CONFIG"]["DATA_AUGMENTOR"] = {
        "DISABLE_AUG_LIST": ["placeholder"],
        "AUG_CONFIG_LIST": steps,
    }
    for p in d["DATA_CONFIG"]["DATA_PROCESSOR"]:
        if p["NAME"] == "sample_points":
            p["NUM_POINTS"]["train"] = num_train
    return d


GT_STEP = {
    "NAME": "gt_sampling",
    "USE_ROAD_PLANE": True,
    "DB_INFO_PATH": ["gt_database_train/db_infos.json"],
    "PREPARE": {"filter_by_min_points": ["Car:5"], "filter_by_difficulty": [-1]},
    "SAMPLE_GROUPS": ["Car:15"],
    "NUM_POINT_FEATURES": 4,
    "DATABASE_WITH_FAKELIDAR": False,
    "REMOVE_EXTRA_WIDTH": [0.0, 0.0, 0.0],
    "LIMIT_WHOLE_SCENE": False,
}


@pytest.fixture(scope="module")
def source_db(tmp_path_factory):
    root = tmp_path_factory.mktemp("src")
    source_folder(root, np.random.default_rng(3))
    return root, gdb.ensure_gt_database(root, "train")


# --------------------------------------------------------------------------------------------------
# GT sampling on a slope


def sloped_scene(rng, ry, rx, step=0.2):
    n = tilt_normal(ry, rx)
    p0 = np.array([0.0, 0.0, G])
    gx, gy = np.meshgrid(np.arange(2, 50, step), np.arange(-20, 20, step))
    xy = np.c_[gx.ravel(), gy.ravel()] + rng.uniform(-0.05, 0.05, (gx.size, 2))
    z = G - (n[0] * xy[:, 0] + n[1] * xy[:, 1]) / n[2] + rng.normal(0, 0.005, len(xy))
    ground = np.c_[xy, z, np.full(len(xy), SCENE_TAG)]
    boxes = []
    for cx, cy in [(15.0, -3.0), (30.0, 6.0)]:  # two cars standing on the slope
        dims = np.array([4.0, 1.8, 1.5])
        bottom = np.array([cx, cy, p0[2] - (n[0] * cx + n[1] * cy) / n[2]])
        boxes.append([*(bottom + n * dims[2] / 2), *dims, 0.3, ry, rx])
    boxes = np.array(boxes)
    pts = np.concatenate([ground] + [box_points(b, 300, rng, SCENE_TAG) for b in boxes])
    return pts.astype(np.float32), boxes, ground


@pytest.mark.parametrize("use_plane", [True, False])
def test_gt_sampling_places_objects_on_sloped_ground(source_db, use_plane):
    _, db = source_db
    ry, rx = np.deg2rad(-12.0), np.deg2rad(5.0)
    rng = np.random.default_rng(7)
    pts, boxes, ground = sloped_scene(rng, ry, rx)
    step = dict(GT_STEP, USE_ROAD_PLANE=use_plane)
    augm = AugmentorConfig.from_dict({"AUG_CONFIG_LIST": [step]}, ["Car"])
    out_pts, out_boxes, out_labels = augm.apply(pts, boxes, np.ones(2, dtype=np.int64), rng, db)
    pasted = out_boxes[2:]
    assert len(pasted) >= 5, f"only {len(pasted)} objects pasted"
    assert np.all(out_labels == 1) and len(out_labels) == len(out_boxes)
    iou = iou_bev(out_boxes, out_boxes)
    np.fill_diagonal(iou, 0.0)
    assert iou.max() == 0.0, "pasted boxes overlap"
    # the scene's own points inside pasted boxes are gone; the pasted objects' points are inside
    inside = aug.points_in_boxes_mask(out_pts, pasted).any(axis=1)
    assert not np.any(inside & (out_pts[:, 3] == np.float32(SCENE_TAG)))
    assert np.any(inside & (out_pts[:, 3] == np.float32(OBJECT_TAG)))
    rot = rotation_matrices(pasted)
    worst_ground, worst_obj = 0.0, 0.0
    for k, b in enumerate(pasted):
        up = rot[k][:, 2]
        bottom = b[:3] - up * b[5] / 2
        # ground points of the scan under the footprint (box frame x, y inside)
        local = (ground[:, :3] - b[:3]) @ rot[k]
        under = (np.abs(local[:, 0]) <= b[3] / 2) & (np.abs(local[:, 1]) <= b[4] / 2)
        assert under.sum() > 20
        worst_ground = max(worst_ground, np.abs((ground[under, :3] - bottom) @ up).max())
        obj = out_pts[
            (out_pts[:, 3] == np.float32(OBJECT_TAG))
            & aug.points_in_boxes_mask(out_pts, b[None])[:, 0]
        ]
        worst_obj = max(worst_obj, abs((obj[:, :3] - bottom) @ up).min())
    if use_plane:
        assert worst_ground <= 0.05, f"ground {worst_ground:.3f} m from a pasted box's bottom face"
        assert worst_obj <= 0.02, (
            f"an object's lowest point is {worst_obj:.3f} m off its bottom face"
        )
        assert np.allclose(pasted[:, 7], ry, atol=np.deg2rad(0.5)), np.rad2deg(pasted[:, 7])
        assert np.allclose(pasted[:, 8], rx, atol=np.deg2rad(0.5)), np.rad2deg(pasted[:, 8])
    else:  # the official flat paste: objects float over / sink into the slope
        assert worst_ground > 0.5
        assert np.all(pasted[:, 7:9] == 0)


def test_gt_sampling_limit_whole_scene_and_min_points(source_db):
    _, db = source_db
    rng = np.random.default_rng(3)
    pts, boxes, _ = sloped_scene(rng, np.deg2rad(-5.0), 0.0)
    labels = np.ones(2, dtype=np.int64)
    for limit, groups, most in ((True, ["Car:3"], 1), (False, ["Car:3"], 3), (True, ["Car:2"], 0)):
        step = dict(GT_STEP, LIMIT_WHOLE_SCENE=limit, SAMPLE_GROUPS=groups)
        a = AugmentorConfig.from_dict({"AUG_CONFIG_LIST": [step]}, ["Car"])
        counts = {
            len(a.apply(pts, boxes, labels, np.random.default_rng(k), db)[1]) - 2 for k in range(6)
        }
        assert max(counts) == most, (limit, groups, counts)
    # objects with fewer points than filter_by_min_points are never drawn
    few = int(np.sort(db.num_points)[len(db) // 2])
    step = dict(GT_STEP, PREPARE={"filter_by_min_points": [f"Car:{few}"]}, SAMPLE_GROUPS=["Car:40"])
    a = AugmentorConfig.from_dict({"AUG_CONFIG_LIST": [step]}, ["Car"])
    pool = db.pool("Car", few)
    assert 0 < len(pool) < len(db) and np.all(db.num_points[pool] >= few)
    _, out, _ = a.apply(pts, boxes, labels, np.random.default_rng(0), db)
    pasted_dims = {tuple(np.round(b[3:6], 6)) for b in out[2:]}
    allowed = {tuple(np.round(b[3:6], 6)) for b in db.boxes[pool]}
    assert pasted_dims and pasted_dims <= allowed


def test_ground_fit_ignores_car_bodies_and_levels_unseen_slopes():
    rng = np.random.default_rng(2)
    a, b = 0.15, -0.05

    def height(xy):
        return 1.0 + a * xy[:, 0] + b * xy[:, 1]

    xy = rng.uniform(-3, 3, (1500, 2))
    under = (xy[:, 0] < 1) & (xy[:, 0] > -2) & (xy[:, 1] < 1) & (xy[:, 1] > -2)
    xy = xy[~under]  # the car hides the ground under it
    ground = np.c_[xy, height(xy) + rng.normal(0, 0.003, len(xy))]
    bxy = rng.uniform(-2, 1, (800, 2))  # its body: 0.3 m up to 1.5 m over the ground
    body = np.c_[bxy, height(bxy) + rng.uniform(0.3, 1.5, 800)]
    plane = gdb.fit_ground_plane(np.r_[ground, body], (0.0, 0.0), 3.0)
    assert abs(plane.a - a) < 0.005 and abs(plane.b - b) < 0.005, plane
    assert abs(plane.height(0, 0) - 1.0) < 0.01, plane
    # points on one line (a far ring): the slope across it is not observable and comes out level
    x = np.linspace(-3, 3, 60)
    line = np.c_[x, np.zeros(60), -1.5 + 0.1 * x]
    plane = gdb.fit_ground_plane(line, (0.0, 0.0), 3.0)
    assert abs(plane.a - 0.1) < 1e-3 and abs(plane.b) < 1e-9, plane
    assert gdb.fit_ground_plane(line[:5], (0.0, 0.0), 3.0) is None


def test_gt_database_reuse_rebuild_and_cli(tmp_path, capsys):
    ids = source_folder(tmp_path, np.random.default_rng(0), frames=2, cars=3)
    assert gdb.main([str(tmp_path)]) == 0
    index = tmp_path / "gt_database_train" / "db_infos.json"
    assert "6 objects from 2 frames (Car 6)" in capsys.readouterr().out
    meta = json.loads(index.read_text())
    assert all(not Path(o["file"]).is_absolute() for o in meta["objects"])
    mtime = index.stat().st_mtime_ns
    db = gdb.ensure_gt_database(tmp_path, "train")
    assert index.stat().st_mtime_ns == mtime and len(db) == 6  # reused
    for i in range(len(db)):  # stored points are in the box frame: inside the centred box
        local = db.points(i)
        assert local.shape == (db.num_points[i], 4)
        assert np.all(np.abs(local[:, :3]) <= db.boxes[i, 3:6] / 2 + 1e-4)
    # a label edited: the database is stale and rebuilt
    lab = tmp_path / "label_2" / f"{ids[1]}.txt"
    lab.write_text("\n".join(lab.read_text().splitlines()[:1]) + "\n")
    db2 = gdb.ensure_gt_database(tmp_path, "train")
    assert db2.key != db.key and len(db2) == 4
    assert sorted(p.name for p in index.parent.glob("*.bin")) == sorted(db2.files)


def test_gt_database_concurrent_builds_and_foreign_folder(tmp_path):
    import threading

    source_folder(tmp_path, np.random.default_rng(1), frames=2, cars=2)
    out = tmp_path / "db"
    errors = []

    def build():
        try:
            gdb.build_gt_database(tmp_path, "train", out)
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    threads = [threading.Thread(target=build) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    db = gdb.GTDatabase(out / gdb.INDEX_NAME)
    assert sorted(p.name for p in out.iterdir()) == sorted([*db.files, gdb.INDEX_NAME])
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="is not a det6d-gt-db folder"):
        gdb.build_gt_database(tmp_path, "train", foreign)
    assert (foreign / "notes.txt").read_text() == "keep me"


# --------------------------------------------------------------------------------------------------
# the dataset: order, reproducibility, 9-DoF labels


def tilted_folder(root: Path, rng, frames=2):
    """Frames of tilted cars (17-column labels), points tagged by box (intensity = box + 1)."""
    ids, all_boxes = [], []
    for k in range(frames):
        boxes = car_boxes(rng, 4, x=(22, 44), y=(-10, 10))
        boxes[:, 7] = rng.uniform(-0.3, 0.3, 4)
        boxes[:, 8] = rng.uniform(-0.2, 0.2, 4)
        pts = [flat_ground(rng, 0.0, step=0.5, z=G - 1.0)]
        pts += [box_points(b, 400, rng, j + 1.0) for j, b in enumerate(boxes)]
        fid = f"{k:06d}"
        write_frame(root, fid, np.concatenate(pts), boxes)
        ids.append(fid)
        all_boxes.append(boxes)
    write_split(root, ids)
    return ids, all_boxes


def test_9dof_labels_survive_flip_and_rotation(tmp_path):
    _, boxes = tilted_folder(tmp_path, np.random.default_rng(4))
    assert len((tmp_path / "label_2" / "000000.txt").read_text().splitlines()[0].split()) == 17
    steps = [
        {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x", "y"], "ENABLE_PROB": 1.0},
        # the "y" flip mirrors x; a half turn brings the scene back into the x >= 0 range
        {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [np.pi - 0.4, np.pi + 0.4]},
        {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.9, 1.1]},
    ]
    cfg = from_dict(config_dict(steps, num_train=8192))
    ds = KittiTrainDataset(tmp_path, "train", cfg, seed=1)
    for epoch in range(3):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            it = ds[i]
            b = it["gt_boxes"].astype(np.float64)
            assert b.shape == (4, 9) and np.all(it["gt_labels"] == 1)
            assert np.abs(b[:, 7:9]).max() > 0.05  # the tilt survived
            for j in range(4):
                own = it["points"][it["points"][:, 3] == j + 1]
                assert own.shape[0] > 50
                ok = aug.points_in_boxes_mask(own, b[j : j + 1], margin=2e-3)[:, 0]
                assert ok.all(), (
                    f"frame {i} epoch {epoch} box {j}: {int((~ok).sum())} points left the box"
                )
            # labels read from the 17-column files: the box volumes are unchanged up to the scaling
            s = b[:, 3] / boxes[i][:, 3]
            assert np.allclose(s, s[0], rtol=1e-3)


def test_augmentation_runs_in_configured_order(tmp_path):
    rng = np.random.default_rng(0)
    pts, boxes, _ = sloped_scene(rng, 0.0, 0.0, step=0.5)
    labels = np.ones(len(boxes), dtype=np.int64)
    steps = [
        {
            "NAME": "slope_augmentation",
            "MODE": "improved",
            "PROB": 1.0,
            "DISTANCE": 12.0,
            "ANGLE_DEG": 15.0,
            "AZIMUTH_DEG": 30.0,
            "SMOOTH": 2.0,
        },
        {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"], "ENABLE_PROB": 1.0},
        {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": [0.4, 0.4]},
        {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.9, 1.1]},
    ]
    a = AugmentorConfig.from_dict({"AUG_CONFIG_LIST": steps}, ["Car"])
    assert a.names == (
        "slope_augmentation",
        "random_world_flip",
        "random_world_rotation",
        "random_world_scaling",
    )
    p1, b1, _ = a.apply(pts, boxes, labels, np.random.default_rng(1))
    # by hand, in that order, from the same random stream
    r = np.random.default_rng(1)
    assert r.random() < 1.0  # the slope step's PROB draw
    # (a config scalar is a (v, v) range, drawn too: the stream does not depend on the values)
    p, b = aug.slope_augment(
        pts,
        boxes,
        r,
        mode="improved",
        distance=(12.0, 12.0),
        angle=(np.deg2rad(15.0),) * 2,
        azimuth=(np.deg2rad(30.0),) * 2,
        smooth=2.0,
    )
    p, b = aug.random_flip(p, b, r, axes=("x",), p=1.0)
    p, b = aug.global_rotation(p, b, r, rot_range=(0.4, 0.4))
    p, b = aug.global_scaling(p, b, r, scale_range=(0.9, 1.1))
    np.testing.assert_allclose(b1, b, atol=1e-6)
    np.testing.assert_allclose(p1, p, atol=1e-4)
    rev = AugmentorConfig.from_dict({"AUG_CONFIG_LIST": steps[::-1]}, ["Car"])
    _, b2, _ = rev.apply(pts, boxes, labels, np.random.default_rng(1))
    assert np.abs(b2 - b1).max() > 0.5  # another order is another result


def test_items_reproducible_by_seed_and_epoch(tmp_path):
    steps = [
        dict(GT_STEP, DB_INFO_PATH=["db/db_infos.json"]),
        {
            "NAME": "slope_augmentation",
            "MODE": "improved",
            "PROB": 0.5,
            "DISTANCE": [10, 30],
            "ANGLE_DEG": [-15, 15],
            "AZIMUTH_DEG": [-90, 90],
            "SMOOTH": 3.0,
        },
        {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]},
        {"NAME": "random_world_rotation", "WORLD_ROT_ANGLE": 0.78539816},
        {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.95, 1.05]},
    ]
    cfg = from_dict(config_dict(steps, num_train=4096, fov=True))
    root = tmp_path / "data"
    source_folder(root, np.random.default_rng(11), frames=2, cars=4)
    ds = KittiTrainDataset(root, "train", cfg, seed=5)
    assert (root / "db" / "db_infos.json").is_file()  # built where DB_INFO_PATH says
    first = [ds[i] for i in range(len(ds))]
    again = KittiTrainDataset(root, "train", cfg, seed=5)  # reuses the database
    for i in (1, 0):  # any fetch order
        it = again[i]
        assert it["frame_id"] == first[i]["frame_id"]
        for k in ("points", "gt_boxes", "gt_labels"):
            np.testing.assert_array_equal(it[k], first[i][k])
    assert first[0]["points"].shape == (4096, 4) and first[0]["points"].dtype == np.float32
    assert first[0]["gt_boxes"].dtype == np.float32 and first[0]["gt_labels"].dtype == np.int64
    assert max(len(it["gt_boxes"]) for it in first) > 4  # objects were pasted
    again.set_epoch(1)
    assert not np.array_equal(again[0]["points"], first[0]["points"])
    other = KittiTrainDataset(root, "train", cfg, seed=6)
    assert not np.array_equal(other[0]["points"], first[0]["points"])
    batch = collate(first)
    assert batch["points"].shape == (2, 4096, 4) and batch["frame_id"] == ["000000", "000001"]
    assert [len(b) for b in batch["gt_boxes"]] == [len(it["gt_boxes"]) for it in first]
    # FOV crop: every point projects into the image (no rotation step could take them out here?)
    # boxes outside the x/y range were dropped
    for it in first:
        c = boxes_to_corners(it["gt_boxes"])[:, :, :2]
        assert np.all(
            ((c[..., 0] >= 0) & (c[..., 0] <= 70.4) & (np.abs(c[..., 1]) <= 40)).any(axis=1)
        )
        assert np.all((it["points"][:, 0] >= 0) & (it["points"][:, 0] <= 70.4))


def test_sample_points_training_semantics(tmp_path):
    rng = np.random.default_rng(8)
    near = np.c_[
        rng.uniform(2, 30, (6000, 1)),
        rng.uniform(-10, 10, (6000, 1)),
        np.full((6000, 1), G),
        np.zeros((6000, 1)),
    ]
    far = np.c_[
        rng.uniform(45, 70, (700, 1)),
        rng.uniform(-10, 10, (700, 1)),
        np.full((700, 1), G),
        np.arange(1, 701)[:, None],
    ]
    write_frame(tmp_path, "000000", np.r_[near, far], np.zeros((0, 9)))
    write_frame(tmp_path, "000001", far, np.zeros((0, 9)))
    write_split(tmp_path, ["000000", "000001"])
    box = [30.0, 0.0, G + 0.75, 4.0, 1.8, 1.5, 0.3, 0.0, 0.0]
    boxes = np.array(
        [box, [75.0, *box[1:]], [72.0, *box[1:6], 0.0, 0.0, 0.0]]
    )  # in, out, straddling
    write_frame(tmp_path, "000002", near, boxes)
    write_split(tmp_path, ["000000", "000001", "000002"])
    cfg = from_dict(config_dict([], num_train=2048))
    ds = KittiTrainDataset(tmp_path, "train", cfg)
    np.testing.assert_allclose(ds[2]["gt_boxes"][:, 0], [30.0, 72.0], atol=1e-3)  # REMOVE_OUTSIDE
    assert len(KittiTrainDataset(tmp_path, "train", cfg, training=False)[2]["gt_boxes"]) == 3
    it = ds[0]
    tags = it["points"][:, 3]
    assert it["points"].shape == (2048, 4) and it["gt_boxes"].shape == (0, 9)
    assert np.array_equal(np.sort(tags[tags > 0]), np.arange(1, 701))  # every far point, once
    assert not np.all(np.diff(it["points"][:, 0]) >= 0)  # shuffled
    padded = ds[1]["points"]
    assert padded.shape == (2048, 4) and set(np.unique(padded[:, 3])) == set(range(1, 701))
    # test pipeline = the Detector's preprocess (seed 0, no shuffle, no augmentation)
    test = KittiTrainDataset(tmp_path, "train", cfg, training=False)
    raw = np.r_[near, far].astype(np.float32)
    np.testing.assert_array_equal(
        test[0]["points"],
        preprocess(raw, point_cloud_range=cfg.point_cloud_range, num_points=cfg.num_points).points,
    )


# --------------------------------------------------------------------------------------------------
# errors


@pytest.mark.parametrize(
    "mutate, where",
    [
        (
            lambda s: s[2].update(WORLD_ROT_ANGLE=[0.5]),
            "AUG_CONFIG_LIST[2].WORLD_ROT_ANGLE: expected [low, high]",
        ),
        (
            lambda s: s[2].update(WORLD_ROT_ANGLE="wide"),
            "AUG_CONFIG_LIST[2].WORLD_ROT_ANGLE: expected a finite",
        ),
        (
            lambda s: s[3].update(WORLD_SCALE_RANGE=[1.1, 0.9]),
            "AUG_CONFIG_LIST[3].WORLD_SCALE_RANGE: expected low <= high",
        ),
        (
            lambda s: s[1].update(ALONG_AXIS_LIST=["z"]),
            "AUG_CONFIG_LIST[1].ALONG_AXIS_LIST[0]: expected one of",
        ),
        (
            lambda s: s[1].update(ENABLE_PROB=1.5),
            "AUG_CONFIG_LIST[1].ENABLE_PROB: expected a number in",
        ),
        (
            lambda s: s[0].update(SAMPLE_GROUPS=["Car:many"]),
            "AUG_CONFIG_LIST[0].SAMPLE_GROUPS[0]: expected 'Class:count'",
        ),
        (
            lambda s: s[0].update(SAMPLE_GROUPS=["Van:4"]),
            "AUG_CONFIG_LIST[0].SAMPLE_GROUPS[0]: class 'Van' is not",
        ),
        (
            lambda s: s[0].update(DB_INFO_PATH=["kitti_dbinfos_train.pkl"]),
            "AUG_CONFIG_LIST[0].DB_INFO_PATH[0]: expected the JSON",
        ),
        (
            lambda s: s[0].update(DATABASE_WITH_FAKELIDAR=True),
            "AUG_CONFIG_LIST[0].DATABASE_WITH_FAKELIDAR: expected False",
        ),
        (
            lambda s: s[0]["PREPARE"].update(filter_by_points=[]),
            "AUG_CONFIG_LIST[0].PREPARE.filter_by_points: unknown key",
        ),
        (lambda s: s[4].update(MODE="steep"), "AUG_CONFIG_LIST[4].MODE: expected one of"),
        (lambda s: s[4].update(ANGLE=[10, 20]), "AUG_CONFIG_LIST[4].ANGLE: unknown key"),
        (
            lambda s: s[4].update(MODE="official", AZIMUTH_DEG=90),
            "AUG_CONFIG_LIST[4].AZIMUTH_DEG: only used with MODE",
        ),
        (
            lambda s: s.append({"NAME": "random_world_jitter"}),
            "AUG_CONFIG_LIST[5].NAME: expected one of",
        ),
        (
            lambda s: s.append(
                {
                    "NAME": "random_make_slope_in_scene",
                    "PROB": 0.5,
                    "SLOPE_DISTANCE": {"MEAN": 20},
                    "SLOPE_ANGLE": {"MEAN": 15, "VAR": 5},
                }
            ),
            "AUG_CONFIG_LIST[5].SLOPE_DISTANCE: expected {MEAN: m, VAR: v}",
        ),
    ],
)
def test_data_augmentor_errors_name_the_key_path(mutate, where):
    d = default_config().to_dict()
    steps = d["DATA_CONFIG"]["DATA_AUGMENTOR"]["AUG_CONFIG_LIST"]
    steps[:] = [
        steps[0],
        steps[2],
        steps[3],
        steps[4],
        steps[1],
    ]  # gt, flip, rotation, scaling, slope
    mutate(steps)
    cfg = from_dict(d)  # the model config keeps the section verbatim; the augmentor validates it
    with pytest.raises(ConfigError) as e:
        AugmentorConfig.from_config(cfg)
    assert f"DATA_CONFIG.DATA_AUGMENTOR.{where}" in str(e.value)


def test_shipped_configs_parse():
    det6d = AugmentorConfig.from_config(default_config("det6d_car"))
    assert det6d.names == (
        "gt_sampling",
        "slope_augmentation",
        "random_world_flip",
        "random_world_rotation",
        "random_world_scaling",
    )
    gt = det6d.gt_sampling
    assert (
        gt.sample_groups == (("Car", 15),) and gt.min_points == (("Car", 5),) and gt.use_road_plane
    )
    assert gt.db_info_path == "gt_database_train/db_infos.json" and gt.drop_difficulty == (-1,)
    rot = det6d.steps[3]
    assert rot.angle == (-0.78539816, 0.78539816) and rot.prob == 1.0
    assert det6d.steps[4].scale == (0.95, 1.05) and det6d.steps[2].prob == 0.5
    sasa = AugmentorConfig.from_config(default_config("3dssd_sasa_car"))
    assert sasa.names == (
        "gt_sampling",
        "random_world_flip",
        "random_box_noise",
        "random_world_rotation",
        "random_world_scaling",
    )
    assert sasa.steps[3].prob == 0.5 and sasa.steps[4].scale == (0.9, 1.1)


def test_disable_aug_list():
    d = {
        "DISABLE_AUG_LIST": ["random_world_flip", "random_image_flip"],
        "AUG_CONFIG_LIST": [
            {"NAME": "random_image_flip", "ALONG_AXIS_LIST": ["horizontal"]},  # not ours: disabled
            {"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]},
            {"NAME": "random_world_scaling", "WORLD_SCALE_RANGE": [0.95, 1.05]},
        ],
    }
    assert AugmentorConfig.from_dict(d, ["Car"]).names == ("random_world_scaling",)
    d["DISABLE_AUG_LIST"] = []
    with pytest.raises(ConfigError, match=r"AUG_CONFIG_LIST\[0\]\.NAME: expected one of"):
        AugmentorConfig.from_dict(d, ["Car"])


def test_box_noise_keeps_points_in_tilted_boxes():
    rng = np.random.default_rng(1)
    boxes = car_boxes(rng, 6)
    boxes[:, 7], boxes[:, 8] = -0.2, 0.1
    pts = np.concatenate([box_points(b, 200, rng, j + 1.0) for j, b in enumerate(boxes)])
    a = AugmentorConfig.from_dict(
        {
            "AUG_CONFIG_LIST": [
                {
                    "NAME": "random_box_noise",
                    "LOC_NOISE": [1.0, 1.0, 0.0],
                    "SCALE_RANGE": [0.9, 1.1],
                    "ROTATION_RANGE": [-1.0, 1.0],
                }
            ]
        },
        ["Car"],
    )
    p2, b2, _ = a.apply(pts, boxes, np.ones(6, dtype=np.int64), rng)
    assert np.abs(b2[:, :2] - boxes[:, :2]).max() > 0.1  # moved
    np.testing.assert_allclose(b2[:, 7:9], boxes[:, 7:9], atol=1e-9)  # still on their slope
    for j in range(6):
        assert aug.points_in_boxes_mask(p2[p2[:, 3] == j + 1], b2[j : j + 1], margin=1e-4).all()
    iou = iou_bev(b2, b2)
    np.fill_diagonal(iou, 0)
    assert iou.max() == 0
    # bottom centres stay in their (tilted) ground planes
    up = rotation_matrices(boxes)[:, :, 2]
    bot0 = boxes[:, :3] - up * boxes[:, 5:6] / 2
    bot1 = b2[:, :3] - up * b2[:, 5:6] / 2
    assert np.abs(np.einsum("ij,ij->i", bot1 - bot0, up)).max() < 1e-9


def _good_folder(root: Path, n=4):
    rng = np.random.default_rng(0)
    ids = []
    for k in range(n):
        boxes = car_boxes(rng, 2)
        pts = np.concatenate(
            [flat_ground(rng, 0.1, step=1.0)] + [box_points(b, 100, rng, 0.7) for b in boxes]
        )
        write_frame(root, f"{k:06d}", pts, boxes, with_pose=False)
        ids.append(f"{k:06d}")
    write_split(root, ids)
    return ids


BAD_FILES = {
    "missing scan": ("velodyne/000001.bin", None),
    "malformed scan": ("velodyne/000001.bin", b"\x00" * 10),
    "empty scan": ("velodyne/000001.bin", b""),
    "missing label": ("label_2/000001.txt", None),
    "malformed label": ("label_2/000001.txt", b"Car 0 0 0 1 2 3\n"),
    "non-numeric label": ("label_2/000001.txt", b"Car 0 0 x 1 2 3 4 1.5 1.6 4 1 1 10 0\n"),
    "missing calib": ("calib/000001.txt", None),
    "malformed calib": ("calib/000001.txt", b"P2: 1 2 3\n"),
    "calib without P2": ("calib/000001.txt", b"R0_rect: 1 0 0 0 1 0 0 0 1\n"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
@pytest.mark.parametrize("training", [True, False])
def test_bad_files_name_the_file(tmp_path, case, training):
    _good_folder(tmp_path)
    rel, content = BAD_FILES[case]
    path = tmp_path / rel
    if content is None:
        path.unlink()
    else:
        path.write_bytes(content)
    cfg = from_dict(
        config_dict([{"NAME": "random_world_flip", "ALONG_AXIS_LIST": ["x"]}], num_train=1024)
    )
    ds = KittiTrainDataset(tmp_path, "train", cfg, training=training)
    ds[0]
    with pytest.raises(ValueError) as e:
        ds[1]
    assert os.fspath(path) in str(e.value)


def test_skip_bad_counts_and_replaces(tmp_path):
    _good_folder(tmp_path, n=5)
    (tmp_path / "velodyne" / "000001.bin").write_bytes(b"")
    (tmp_path / "label_2" / "000002.txt").write_text("Car 1 2\n")
    (tmp_path / "label_2" / "000004.txt").write_text("")  # empty label = a frame without objects
    cfg = from_dict(config_dict([], num_train=1024))
    ds = KittiTrainDataset(tmp_path, "train", cfg, skip_bad=True)
    with pytest.warns(BadFrameWarning) as rec:
        items = [ds[i] for i in range(len(ds))]
    assert len(rec) == 2 and ds.n_bad == 2 and sorted(ds.bad) == ["000001", "000002"]
    assert "000001.bin" in ds.bad["000001"] and "000002.txt" in ds.bad["000002"]
    assert [it["frame_id"] for it in items] == ["000000", "000003", "000003", "000003", "000004"]
    assert items[4]["gt_boxes"].shape == (0, 9)
    # item 1 replaced by frame 000003 with item 1's random stream (not item 3's)
    assert not np.array_equal(items[1]["points"], items[3]["points"])
    np.testing.assert_array_equal(ds[1]["points"], items[1]["points"])  # no new warning: known bad
    fresh = KittiTrainDataset(tmp_path, "train", cfg, skip_bad=True)
    with pytest.warns(BadFrameWarning):
        assert sorted(fresh.validate()) == ["000001", "000002"]
    with pytest.raises(ValueError, match="000001.bin"):
        KittiTrainDataset(tmp_path, "train", cfg).validate()


def test_layouts_and_split_errors(tmp_path):
    ids = _good_folder(tmp_path / "training", n=2)
    write_split(tmp_path, ids, "val")  # KITTI root: ImageSets/ beside training/
    cfg = from_dict(config_dict([], num_train=1024))
    assert len(KittiTrainDataset(tmp_path, "val", cfg)) == 2
    (tmp_path / "training" / "split.txt").write_text(ids[1] + "\n")  # det6d-make-sloped output
    assert KittiTrainDataset(tmp_path / "training", "split", cfg).frame_ids == (ids[1],)
    assert len(KittiTrainDataset(tmp_path, None, cfg)) == 2  # every label file
    with pytest.raises(
        ValueError, match=r"split 'test': no split file; looked for .*ImageSets/test.txt"
    ):
        KittiTrainDataset(tmp_path, "test", cfg)


# --------------------------------------------------------------------------------------------------
# real KITTI frames


def test_real_kitti_frames(kitti_dir, tmp_path):
    ids = ["000001", "000002", "000003", "000004", "000005"]
    root = tmp_path / "kitti"
    for sub, ext in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt"), ("image_2", "png")):
        (root / "training" / sub).mkdir(parents=True)
        for i in ids:
            os.symlink(
                kitti_dir / "training" / sub / f"{i}.{ext}", root / "training" / sub / f"{i}.{ext}"
            )
    write_split(root, ids)
    d = default_config().to_dict()
    steps = d["DATA_CONFIG"]["DATA_AUGMENTOR"]["AUG_CONFIG_LIST"]
    steps[:] = [s for s in steps if s["NAME"] != "slope_augmentation"]
    cfg = from_dict(d)
    ds = KittiTrainDataset(root, "train", cfg, seed=0)
    assert set(ds.gt_db.names) >= {"Car", "Pedestrian", "Cyclist"}
    n_gt = {"000001": 1, "000002": 1, "000003": 1, "000004": 2, "000005": 0}  # Cars in the labels
    pasted_any = False
    for e in range(2):
        ds.set_epoch(e)
        for i, fid in enumerate(ids):
            it = ds[i]
            p, b = it["points"], it["gt_boxes"].astype(np.float64)
            assert p.shape == (16384, 4) and np.isfinite(p).all()
            assert np.all((p[:, 0] >= 0) & (p[:, 0] <= 70.4) & (np.abs(p[:, 1]) <= 40))
            assert len(b) >= n_gt[fid] - 1  # a car may leave the range after the world rotation
            pasted_any |= len(b) > n_gt[fid]
            # KITTI roads are nearly level: pasted cars take the local ground's small tilt
            assert np.abs(b[:, 7:9]).max(initial=0) < np.deg2rad(6)
            iou = iou_bev(b, b)
            np.fill_diagonal(iou, 0)
            assert iou.max(initial=0) == 0
    assert pasted_any


def test_data_modules_do_not_import_torch(tmp_path):
    """The data modules run in loader workers and data tools: numpy only. (The ``det6d_rt.train``
    package itself imports torch, so the child stands in a bare package for it.)"""
    import subprocess
    import sys

    from helpers import child_env

    ids = _good_folder(tmp_path, n=2)
    code = (
        "import sys, types, det6d_rt\n"
        "sys.modules['torch'] = None\n"
        "pkg = types.ModuleType('det6d_rt.train')\n"
        "pkg.__path__ = [det6d_rt.__path__[0] + '/train']\n"
        "sys.modules['det6d_rt.train'] = pkg\n"
        "from det6d_rt.train import augmentor, dataset, gt_database\n"
        "from det6d_rt.config import default_config\n"
        f"ds = dataset.KittiTrainDataset({str(tmp_path)!r}, 'train', default_config())\n"
        "it = ds[1]\n"
        "print(it['frame_id'], it['points'].shape, len(ds.gt_db))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=child_env()
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split()[0] == ids[1] and "(16384, 4)" in r.stdout
