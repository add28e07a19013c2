"""det6d_rt.viz: every box is drawn once per view (patches / lines counted), the projected edges
are where the box is, and save_frame writes a valid PNG with the panels that apply."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from det6d_rt import viz
from det6d_rt.data.calib import Calibration

PNG = b"\x89PNG\r\n\x1a\n"


def _boxes():
    # x y z dx dy dz rz ry rx: level, pitched (uphill 10°), rolled (8°), yawed.
    return np.array([
        [10.0, 2.0, -1.0, 4.0, 1.8, 1.5, 0.0, 0.0, 0.0],
        [20.0, -3.0, 0.5, 4.2, 1.7, 1.6, 0.3, -np.deg2rad(10), 0.0],
        [30.0, 5.0, 1.0, 3.9, 1.6, 1.5, -0.5, 0.0, np.deg2rad(8)],
    ])


def _points(rng, n=2000):
    return np.c_[rng.uniform(0, 50, n), rng.uniform(-20, 20, n), rng.uniform(-2, 2, n),
                 rng.uniform(0, 1, n)].astype(np.float32)


def _corners_loop(b):
    """Reference corners of one box, built with explicit rotations (R = Rx·Ry·Rz)."""
    x, y, z, dx, dy, dz, rz, ry, rx = b
    cz, sz, cy, sy, cx, sx = np.cos(rz), np.sin(rz), np.cos(ry), np.sin(ry), np.cos(rx), np.sin(rx)
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    R = Rx @ Ry @ Rz
    out = []
    for sgn in ([1, 1, -1], [1, -1, -1], [-1, -1, -1], [-1, 1, -1],
                [1, 1, 1], [1, -1, 1], [-1, -1, 1], [-1, 1, 1]):
        out.append(R @ (np.array(sgn) * [dx / 2, dy / 2, dz / 2]) + [x, y, z])
    return np.array(out)


def _fig():
    return viz.new_figure(figsize=(4, 4))


def test_bev_draws_one_patch_and_one_heading_per_box(rng):
    from matplotlib.patches import Polygon

    b = _boxes()
    ax = viz.bev_view(_fig().add_subplot(), _points(rng), b, [0.9, 0.5, 0.2], gt_boxes=b[:2],
                      gt_names=["Car", "Van"])
    polys = [p for p in ax.patches if isinstance(p, Polygon)]
    assert len(polys) == 5  # 2 ground truth + 3 detections
    assert len(ax.lines) == 5  # one heading line each
    # The footprint of the detection of box 1 is its bottom face seen from above.
    want = _corners_loop(b[1])[:4, :2]
    assert np.allclose(polys[3].get_xy()[:4], want, atol=1e-9)
    # Detections are coloured by score on the colour map, ground truth by class.
    assert np.allclose(polys[2].get_edgecolor(), viz.score_colours([0.9])[0])
    assert np.allclose(polys[4].get_edgecolor(), viz.score_colours([0.2])[0])
    assert polys[0].get_linestyle() == "--"
    # A colour bar was added (a second axes in the figure).
    assert len(ax.figure.axes) == 2


def test_side_view_edges_show_pitch_and_roll(rng):
    b = _boxes()
    ax = viz.side_view(_fig().add_subplot(), _points(rng), b, [0.9, 0.5, 0.2], plane="xz",
                       colorbar=False)
    assert len(ax.lines) == 3
    for line, box in zip(ax.lines, b):
        xy = np.asarray(line.get_xydata())
        c = _corners_loop(box)
        seg = xy.reshape(12, 3, 2)  # 12 edges: start, end, NaN separator
        assert np.isnan(seg[:, 2]).all()
        ends = {(round(p[0], 6), round(p[1], 6)) for p in seg[:, :2].reshape(-1, 2)}
        assert ends == {(round(p[0], 6), round(p[2], 6)) for p in c}
    # Pitch tilts the long edges seen from the side: box 1's bottom long edge rises by
    # dx·sin(10°)·cos(yaw) (uphill = negative ry lifts the front; R = Rx·Ry·Rz).
    seg = np.asarray(ax.lines[1].get_xydata()).reshape(12, 3, 2)
    c = _corners_loop(b[1])
    bottom_long = seg[3, :2]  # edge (3, 0): rear-left → front-left bottom corners
    assert np.allclose(bottom_long, c[[3, 0]][:, [0, 2]])
    assert c[0, 2] - c[3, 2] == pytest.approx(4.2 * np.sin(np.deg2rad(10)) * np.cos(0.3), rel=1e-9)
    # Roll shows in the view along x: the edges are the (y, z) projections of the corners, and
    # the rolled box's top corners stand at different heights (a level box's all share one).
    ax2 = viz.side_view(_fig().add_subplot(), None, b, plane="yz", colorbar=False)
    assert len(ax2.lines) == 3
    for line, box in zip(ax2.lines, b):
        xy = np.asarray(line.get_xydata()).reshape(12, 3, 2)[:, :2].reshape(-1, 2)
        c = _corners_loop(box)
        assert {tuple(np.round(p, 6)) for p in xy} == {tuple(np.round(p, 6)) for p in c[:, 1:]}
    top_z = lambda k: _corners_loop(b[k])[4:, 2]
    assert np.ptp(top_z(0)) < 1e-9 and np.ptp(top_z(2)) > 0.1
    with pytest.raises(ValueError, match="plane: expected 'xz' or 'yz', got 'xy'"):
        viz.side_view(_fig().add_subplot(), None, b, plane="xy")


def _calib():
    # KITTI-like rig: camera looks along LiDAR x, 0.27 m ahead of and 0.08 m below the LiDAR.
    P2 = np.array([[721.5, 0, 609.6, 44.9], [0, 721.5, 172.9, 0.2], [0, 0, 1, 0.003]])
    R0 = np.eye(3)
    Tr = np.array([[0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27]], dtype=np.float64)
    return Calibration(P2, R0, Tr)


def test_camera_view_projects_boxes_in_front_only():
    calib = _calib()
    b = np.vstack([_boxes(), [[-10.0, 0, 0, 4, 1.8, 1.5, 0, 0, 0]]])  # the last: behind the camera
    img = np.zeros((375, 1242, 3), dtype=np.float32)
    ax = viz.camera_view(_fig().add_subplot(), img, calib, b, [0.9, 0.5, 0.2, 0.8],
                         gt_boxes=b[:1], colorbar=False)
    assert len(ax.lines) == 4  # 1 ground truth + 3 detections in front; the one behind is not drawn
    line = np.asarray(ax.lines[1].get_xydata()).reshape(12, 3, 2)[:, :2].reshape(-1, 2)
    uv, _ = calib.lidar_to_img(_corners_loop(b[0]))
    assert {tuple(np.round(p, 6)) for p in line} == {tuple(np.round(p, 6)) for p in uv}
    assert len(ax.images) == 1


def test_save_frame_writes_png_with_the_panels_that_apply(tmp_path, rng):
    import matplotlib.image
    from det6d_rt.runtime.detections import Detections

    b = _boxes()
    # A Detections object is accepted as the boxes (its scores are used).
    d = Detections(b.astype(np.float32), np.array([0.9, 0.5, 0.2], np.float32),
                   np.ones(3, np.int64), ["Car"])
    p = viz.save_frame(tmp_path / "a" / "frame.png", _points(rng), d, gt_boxes=b,
                       gt_names=["Car"] * 3, dpi=40)
    assert p == tmp_path / "a" / "frame.png"
    assert p.read_bytes()[:8] == PNG
    h1, _w1 = matplotlib.image.imread(p).shape[:2]
    img = tmp_path / "img.png"
    matplotlib.image.imsave(img, np.full((375, 1242, 3), 0.5))
    p2 = viz.save_frame(tmp_path / "cam.png", _points(rng), b, [0.9, 0.5, 0.2], calib=_calib(),
                        image=img, dpi=40)
    assert p2.read_bytes()[:8] == PNG
    h2, _w2 = matplotlib.image.imread(p2).shape[:2]
    assert h2 > h1 * 1.1  # the camera panel was added on top


def test_bad_inputs_name_the_argument():
    ax = _fig().add_subplot()
    with pytest.raises(ValueError, match=r"boxes: expected LiDAR boxes \(N, 7\) or \(N, 9\), "
                                         r"got shape \(2, 5\)"):
        viz.bev_view(ax, None, np.zeros((2, 5)))
    with pytest.raises(ValueError, match="scores: expected 3 values"):
        viz.bev_view(ax, None, _boxes(), [0.5])
    with pytest.raises(ValueError, match="gt_names: expected 3 names"):
        viz.bev_view(ax, None, None, gt_boxes=_boxes(), gt_names=["Car"])


def test_missing_matplotlib_names_the_extra(monkeypatch):
    import builtins

    real = builtins.__import__

    def fake(name, *a, **k):
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ModuleNotFoundError("No module named 'matplotlib'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", fake)
    with pytest.raises(ImportError, match=r'needs matplotlib, which is not installed: '
                                          r'pip install "\.\[viz\]"'):
        viz.new_figure()
