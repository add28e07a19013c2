"""Preprocessing: the official crop / sampling rules, made deterministic; case_a's exact input."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from conftest import load_kitti_scan
from det6d_rt.preprocess import FAR_THRESHOLD, preprocess

PCR = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)


def _cloud(rng, n, far=0):
    near = np.c_[
        rng.uniform(1, 30, n - far), rng.uniform(-20, 20, n - far), rng.uniform(-2, 0.5, n - far)]
    fars = np.c_[rng.uniform(45, 70, far), rng.uniform(-5, 5, far), rng.uniform(-2, 0.5, far)]
    xyz = np.concatenate([near, fars])[rng.permutation(n)]
    return np.c_[xyz, rng.uniform(0, 1, n)].astype(np.float32)


def test_reproduces_case_a_input(kitti_dir, case_a_dir):
    raw = load_kitti_scan(kitti_dir, "000000")
    out = preprocess(raw, seed=1)
    ref = np.load(case_a_dir / "input_points.npy")
    assert out.n_input == 115384 and out.n_cropped == 63082 and out.n_far == 46
    np.testing.assert_array_equal(out.points, ref)
    np.testing.assert_array_equal(raw[out.source_index], ref)


def test_crop_is_xy_inclusive_and_z_optional():
    f32 = np.float32
    pts = np.array([
        [0, 0, 0, 1],                       # x_min boundary: in
        [f32(70.4), 0, 0, 1],               # float32(70.4) > 70.4: out (official float64 compare)
        [np.nextafter(f32(70.4), f32(0)), 0, 0, 1],  # just below: in
        [10, -40, 0, 1], [10, 40, 0, 1],    # y boundaries: in
        [10, 40.001, 0, 1], [-0.001, 0, 0, 1],  # out
        [10, 0, 5.0, 1], [10, 0, -10.0, 1],  # z outside the range: kept by default
    ], dtype=np.float32)
    out = preprocess(pts, num_points=7, point_cloud_range=PCR)
    assert out.n_cropped == 6 and out.n_outside_range == 3
    np.testing.assert_array_equal(out.source_index[:6], [0, 2, 3, 4, 7, 8])
    out_z = preprocess(pts, num_points=4, point_cloud_range=PCR, crop_z=True)
    assert out_z.n_cropped == 4
    np.testing.assert_array_equal(out_z.source_index, [0, 2, 3, 4])


def test_crop_float32_bounds_decide_as_float64_compare(rng):
    """crop_mask compares float32 points against float32 bounds; every value near a limit (the
    float32 neighbours of it), NaN, ±inf and limits beyond float32's range must fall on the side
    the float64 comparison of the official code puts them."""
    from det6d_rt.preprocess import crop_mask

    f32 = np.float32
    limits = [0.0, -40.0, 70.4, 40.0, 0.1, -0.1, 1e-45, 3e38, 1e40, -1e40, float(rng.normal())]
    for lo in limits:
        for hi in limits:
            vals = [np.nan, np.inf, -np.inf, 0.0]
            for lim in (lo, hi):
                with np.errstate(over="ignore"):
                    c = f32(lim)
                for _ in range(3):
                    vals += [c]
                    c = np.nextafter(c, f32(np.inf))
                c = f32(lim) if abs(lim) < 3.4e38 else f32(np.copysign(3.4e38, lim))
                for _ in range(3):
                    c = np.nextafter(c, f32(-np.inf))
                    vals += [c]
            v = np.array(vals, dtype=np.float32)
            pts = np.zeros((v.size * v.size, 4), dtype=np.float32)
            pts[:, 0] = np.repeat(v, v.size)
            pts[:, 1] = np.tile(v, v.size)
            pcr = [lo, lo, lo, hi, hi, hi]
            want = np.array([lo <= float(x) <= hi and lo <= float(y) <= hi
                             for x, y in pts[:, :2]])
            np.testing.assert_array_equal(crop_mask(pts, pcr), want, err_msg=f"[{lo}, {hi}]")
            # float64 points take the float64 comparison itself
            np.testing.assert_array_equal(crop_mask(pts.astype(np.float64), pcr), want)


def test_nonfinite_rows_dropped_and_counted(rng):
    pts = _cloud(rng, 2000)
    pts[5, 0] = np.nan
    pts[17, 3] = np.inf
    pts[99, 2] = -np.inf
    out = preprocess(pts, num_points=1000)
    assert out.n_nonfinite == 3
    assert np.isfinite(out.points).all()
    assert not np.isin([5, 17, 99], out.source_index).any()
    # float overflow of the fast finite check must not drop rows
    big = _cloud(rng, 100)
    big[:, 3] = 3e38
    assert preprocess(big, num_points=100).n_nonfinite == 0


def test_exact_count_used_as_is(rng):
    pts = _cloud(rng, 500)
    out = preprocess(pts, num_points=500)
    np.testing.assert_array_equal(out.points, pts)
    np.testing.assert_array_equal(out.source_index, np.arange(500))


def test_downsampling_keeps_far_points_sorted_and_seeded(rng):
    pts = _cloud(rng, 5000, far=300)
    out = preprocess(pts, num_points=2000, seed=7)
    assert out.points.shape == (2000, 4) and out.n_far == 300
    far_rows = np.flatnonzero(np.linalg.norm(pts[:, :3], axis=1) >= FAR_THRESHOLD)
    assert np.isin(far_rows, out.source_index).all()
    assert len(np.unique(out.source_index)) == 2000          # without replacement
    assert np.all(np.diff(out.source_index) > 0)             # scan order
    again = preprocess(pts, num_points=2000, seed=7)
    np.testing.assert_array_equal(again.source_index, out.source_index)
    other = preprocess(pts, num_points=2000, seed=8)
    assert not np.array_equal(other.source_index, out.source_index)
    # the near draw is exactly rng(seed).choice(near, n - far, replace=False)
    near_rows = np.flatnonzero(np.linalg.norm(pts[:, :3], axis=1) < FAR_THRESHOLD)
    expect = np.sort(
        np.concatenate([np.random.default_rng(7).choice(near_rows, 1700, replace=False), far_rows]))
    np.testing.assert_array_equal(out.source_index, expect)


def test_far_alone_exceeding_samples_uniformly(rng):
    pts = _cloud(rng, 1000, far=800)
    out = preprocess(pts, num_points=500, seed=3)
    assert len(np.unique(out.source_index)) == 500
    expect = np.sort(np.random.default_rng(3).choice(1000, 500, replace=False))
    np.testing.assert_array_equal(out.source_index, expect)


def test_upsampling_appends_duplicates(rng):
    pts = _cloud(rng, 300)
    out = preprocess(pts, num_points=1000, seed=2)
    assert out.points.shape == (1000, 4) and out.n_duplicates == 700
    np.testing.assert_array_equal(out.source_index[:300], np.arange(300))
    assert set(out.source_index[300:]) <= set(range(300))
    small = preprocess(pts, num_points=400, seed=2)  # fewer extras than points: no repeats
    assert len(np.unique(small.source_index[300:])) == 100


def test_explicit_indices(rng):
    pts = _cloud(rng, 800)
    idx = rng.permutation(800)[:256]
    out = preprocess(pts, num_points=256, indices=idx)
    np.testing.assert_array_equal(out.points, pts[idx])
    with pytest.raises(ValueError, match=r"indices: values must be in \[0, 800\)"):
        preprocess(pts, num_points=2, indices=np.array([0, 800]))
    with pytest.raises(ValueError, match=r"indices: expected \(3,\) integers"):
        preprocess(pts, num_points=3, indices=np.array([0, 1]))


def test_fov_crop(kitti_dir):
    from det6d_rt.data.calib import Calibration

    raw = load_kitti_scan(kitti_dir, "000001")
    calib = Calibration.from_file(kitti_dir / "training" / "calib" / "000001.txt")
    h, w = 375, 1242
    out = preprocess(raw, calib=calib, image_shape=(h, w), num_points=4096)
    # independent projection: image = P2 · [R0 · (V2C · [p; 1]); 1]
    p = np.c_[raw[:, :3].astype(np.float64), np.ones(len(raw))]
    cam = (calib.R0 @ (calib.V2C @ p.T)).T
    img = (calib.P2 @ np.c_[cam, np.ones(len(cam))].T).T
    u, v, d = img[:, 0] / img[:, 2], img[:, 1] / img[:, 2], img[:, 2] - calib.P2[2, 3]
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (d >= 0)
    assert out.n_outside_fov == int((~inside).sum())
    assert inside[out.source_index].all()
    with pytest.raises(ValueError, match="calib and image_shape"):
        preprocess(raw, calib=calib)


def test_bad_input():
    with pytest.raises(ValueError, match=r"points: expected shape \(N, >=4\), got \(10, 3\)"):
        preprocess(np.zeros((10, 3), np.float32))
    with pytest.raises(ValueError, match="no point left"):
        preprocess(np.full((10, 4), 100.0, np.float32), num_points=4)
    with pytest.raises(TypeError, match="points: expected a float array"):
        preprocess(np.zeros((10, 4), dtype=bool))


def test_no_torch_import():
    code = "import sys, det6d_rt.preprocess; assert 'torch' not in sys.modules; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "ok"


def test_crop_rows_matches_a_row_loop(rng):
    """ops.crop_rows against a plain loop over rows and columns, on values that sit on, just
    inside and just outside the bounds, NaN and ±inf, with 1, 2 and 3 tested columns and extra
    untested ones."""
    from det6d_rt.ops import crop_rows

    f32 = np.float32
    lo, hi = np.array([0, -40, -3], f32), np.array([70.4, 40, 1], f32)
    edge = np.concatenate([lo, hi, np.nextafter(lo, f32(-np.inf)), np.nextafter(hi, f32(np.inf)),
                           np.nextafter(lo, f32(np.inf)), [np.nan, np.inf, -np.inf, 0.5]])
    pts = rng.uniform(-50, 80, (5000, 5)).astype(f32)
    pts[:, :3] = np.where(rng.random((5000, 3)) < 0.3, rng.choice(edge, (5000, 3)), pts[:, :3])
    for axes in (1, 2, 3):
        want = [r for r in range(pts.shape[0])
                if all(lo[a] <= pts[r, a] <= hi[a] for a in range(axes))]
        got = crop_rows(pts, lo[:axes], hi[:axes])
        assert got.dtype == np.int64
        np.testing.assert_array_equal(got, np.array(want, dtype=np.int64))
    assert crop_rows(np.zeros((0, 4), f32), [0], [1]).shape == (0,)
    assert crop_rows(pts, [np.nan], [1]).shape == (0,)  # a NaN bound admits nothing


def test_crop_rows_bad_input():
    from det6d_rt.ops import crop_rows

    pts = np.zeros((10, 2), np.float32)
    with pytest.raises(ValueError, match=r"lo: expected shape \(A,\) with 1 <= A <= 2 \(points has "
                                         r"2 columns\), got \(3,\)"):
        crop_rows(pts, [0, 0, 0], [1, 1, 1])
    with pytest.raises(ValueError, match=r"hi: expected shape \(2,\) matching lo, got \(1,\)"):
        crop_rows(pts, [0, 0], [1])
    with pytest.raises(ValueError, match=r"points: expected shape \(N, C\), got \(10,\)"):
        crop_rows(np.zeros(10, np.float32), [0], [1])
    with pytest.raises(TypeError, match="points: expected a real numeric array"):
        crop_rows(np.zeros((3, 3), np.complex64), [0], [1])
