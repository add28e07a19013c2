"""Exact FPS ops (D-FPS, S-FPS, F-FPS) vs the numpy reference, official tensors; bad input."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_same_indices
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import load_kitti_scan
from det6d_rt import _ext, ops
from det6d_rt import reference as ref

F32 = np.float32


def _cloud(rng, n, scale=10.0):
    return (rng.normal(size=(n, 3)) * scale).astype(F32)


def _run_all(xyz, w, f, m, gamma=1.0, **kw):
    return (
        ops.furthest_point_sample(xyz, m, **kw),
        ops.weighted_furthest_point_sample(xyz, w, m, **kw),
        ops.feature_furthest_point_sample(xyz, f, m, gamma, **kw),
    )


def _ref_all(xyz, w, f, m, gamma=1.0):
    return (
        ref.furthest_point_sample(xyz, m),
        ref.weighted_furthest_point_sample(xyz, w, m),
        ref.feature_furthest_point_sample(xyz, f, m, gamma),
    )


def _check_all(xyz, w, f, m, gamma=1.0):
    got_all, want_all = _run_all(xyz, w, f, m, gamma), _ref_all(xyz, w, f, m, gamma)
    for name, got, want in zip(("dfps", "sfps", "ffps"), got_all, want_all):
        assert got.dtype == np.int64 and got.flags.c_contiguous, name
        assert_same_indices(got, want, name=name)


# ------------------------------------------------------------------------------------------------
# Random clouds against the reference.


@pytest.mark.parametrize(
    "n, m",
    [(1, 1), (2, 2), (5, 3), (16, 16), (17, 9), (63, 20), (64, 64), (65, 65), (129, 40), (300, 300),
     (1000, 250), (3000, 400)],
)
def test_random_clouds_match_reference(rng, n, m):
    xyz = _cloud(rng, n)
    w = rng.random(n).astype(F32)
    f = rng.normal(size=(n, 4)).astype(F32)
    _check_all(xyz, w, f, m, gamma=0.7)


def test_anisotropic_lidar_like_cloud(rng):
    # A long thin strip plus a dense blob: unbalanced KD leaves and very different leaf maxima.
    strip = np.c_[rng.uniform(0, 70, 1500), rng.uniform(-1, 1, 1500), rng.uniform(-0.1, 0.1, 1500)]
    blob = rng.normal(size=(1500, 3)) * 0.2 + [10, 0, 0]
    xyz = np.concatenate([strip, blob]).astype(F32)
    w = rng.random(3000).astype(F32) ** 4
    f = rng.normal(size=(3000, 2)).astype(F32)
    _check_all(xyz, w, f, 600)


def test_feature_fps_many_channels_and_gamma(rng):
    xyz = _cloud(rng, 500)
    f = rng.normal(size=(500, 33)).astype(F32)
    for gamma in (0.0, 1.0, 3.5):
        assert_same_indices(
            ops.feature_furthest_point_sample(xyz, f, 120, gamma),
            ref.feature_furthest_point_sample(xyz, f, 120, gamma),
            name=f"ffps gamma={gamma}",
        )
    # zero channels: the xyz distance alone (sqrt of D-FPS's), still exact.
    f0 = np.zeros((500, 0), F32)
    assert_same_indices(
        ops.feature_furthest_point_sample(xyz, f0, 120),
        ref.feature_furthest_point_sample(xyz, f0, 120),
    )


def test_sfps_tiny_and_zero_weights_use_the_double_floor(rng):
    # Weights below 1e-12 are floored in float64 (not a float32 value): the product differs from a
    # float32 product, so this exercises the double path of the kernel.
    n = 700
    xyz = _cloud(rng, n)
    w = rng.random(n).astype(F32)
    w[rng.random(n) < 0.4] = 0.0
    w[rng.random(n) < 0.2] = F32(1e-13)
    w[rng.random(n) < 0.1] = F32(1e-40)  # subnormal
    assert_same_indices(
        ops.weighted_furthest_point_sample(xyz, w, 300),
        ref.weighted_furthest_point_sample(xyz, w, 300),
    )
    zero = np.zeros(n, F32)
    assert_same_indices(
        ops.weighted_furthest_point_sample(xyz, zero, 50),
        ref.weighted_furthest_point_sample(xyz, zero, 50),
    )


def test_far_points_keep_the_initial_distance(rng):
    # Points more than 1e5 apart never lower temp below its 1e10 start: pruning must keep the ties.
    blobs = [_cloud(rng, 100, 1.0), _cloud(rng, 100, 1.0) + [3e5, 0, 0],
             _cloud(rng, 100, 1.0) - [0, 4e5, 0]]
    xyz = np.concatenate(blobs)
    w = rng.random(300).astype(F32)
    f = rng.normal(size=(300, 2)).astype(F32)
    _check_all(xyz.astype(F32), w, f, 40)


def test_huge_coordinates_overflow_like_the_reference(rng):
    xyz = (rng.normal(size=(200, 3)) * 1e30).astype(F32)  # d² overflows to inf
    w = rng.random(200).astype(F32)
    f = rng.normal(size=(200, 2)).astype(F32)
    with np.errstate(over="ignore"):  # the reference overflows the same way, with a warning
        _check_all(xyz, w, f, 30)


# ------------------------------------------------------------------------------------------------
# Degenerate clouds and ties (hypothesis).

coords = st.integers(min_value=-3, max_value=3)


@st.composite
def grid_clouds(draw, max_n=200, max_m=None):
    """Small-integer clouds: many exact duplicates and equal distances, i.e. many exact ties."""
    n = draw(st.integers(min_value=1, max_value=max_n))
    kind = draw(st.sampled_from(["grid", "collinear", "equal", "two"]))
    seed = draw(st.integers(0, 2**32 - 1))
    r = np.random.default_rng(seed)
    if kind == "grid":
        xyz = r.integers(-3, 4, size=(n, 3))
    elif kind == "collinear":
        xyz = np.outer(r.integers(-5, 6, size=n), [1, 2, -1])
    elif kind == "equal":
        xyz = np.tile(r.integers(-3, 4, size=3), (n, 1))
    else:
        xyz = np.where(r.random((n, 1)) < 0.5, [0, 0, 0], [1, 1, 1])
    m = draw(st.integers(min_value=1, max_value=n if max_m is None else min(n, max_m)))
    w = r.integers(0, 3, size=n).astype(F32) / 2  # ties in the weights, zeros included
    f = r.integers(-1, 2, size=(n, 2)).astype(F32)
    return xyz.astype(F32), w, f, m


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(grid_clouds())
def test_degenerate_clouds_match_reference(case):
    xyz, w, f, m = case
    _check_all(xyz, w, f, m)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(grid_clouds(max_n=5000, max_m=40))
def test_large_degenerate_clouds_match_reference(case):
    # Many KD leaves and leaf groups holding exact ties (lopsided splits of duplicated keys).
    xyz, w, f, m = case
    _check_all(xyz, w, f, m)


def test_skewed_clouds_build_and_match_reference(rng):
    # 97 % of the points on one spot, the rest spread out, plus a heavy-tailed cloud.
    n = 6000
    xyz = np.zeros((n, 3), F32)
    out = rng.random(n) < 0.03
    xyz[out] = rng.normal(size=(int(out.sum()), 3)) * 20
    heavy = (rng.standard_cauchy(size=(n, 3))).astype(F32)
    for cloud in (xyz, heavy):
        w = rng.random(n).astype(F32)
        f = rng.normal(size=(n, 1)).astype(F32)
        _check_all(cloud, w, f, 60)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 400), st.integers(0, 2**32 - 1), st.floats(1e-3, 1e3))
def test_sizes_and_scales_match_reference(n, seed, scale):
    r = np.random.default_rng(seed)
    xyz = (r.random((n, 3)) * scale).astype(F32)
    m = int(r.integers(1, n + 1))
    w = r.random(n).astype(F32)
    f = r.normal(size=(n, 3)).astype(F32)
    _check_all(xyz, w, f, m)


# ------------------------------------------------------------------------------------------------
# One constructed case per tie rule.


def _blob_with(rng, n, special):
    xyz = (rng.random((n, 3)) * 0.5).astype(F32)
    for i, p in special.items():
        xyz[i] = p
    return xyz


@pytest.mark.parametrize("n", [200, 40000])  # 40000: > 16 leaf groups (several group vectors)
@pytest.mark.parametrize("lo_pos, hi_pos", [((-10, 0, 0), (10, 0, 0)), ((10, 0, 0), (-10, 0, 0))])
def test_dfps_tie_between_leaves_goes_to_lowest_index(rng, n, lo_pos, hi_pos):
    # Index 0 at the origin; indices 5 and n-1 equally far (in different KD leaves, either order).
    xyz = _blob_with(rng, n, {0: (0, 0, 0), 5: lo_pos, n - 1: hi_pos})
    got = ops.furthest_point_sample(xyz, 3)
    assert got[1] == 5 and got[2] == n - 1
    assert_same_indices(got, ref.furthest_point_sample(xyz, 3))


def test_dfps_duplicate_points_tie_within_a_leaf():
    xyz = np.array([[0, 0, 0], [1, 0, 0], [3, 0, 0], [0.5, 0, 0], [3, 0, 0]], F32)
    got = ops.furthest_point_sample(xyz, 5)
    # 2 and 4 (the same point) tie at d² = 9: 2; then 4 is at 0, 1 wins, 3 next, then all at 0: 0.
    assert list(got) == [0, 2, 1, 3, 0]
    assert_same_indices(got, ref.furthest_point_sample(xyz, 5))


@pytest.mark.parametrize("n", [100, 40000])
def test_all_points_equal_repeat_index_zero(n):
    xyz = np.ones((n, 3), F32)
    assert_same_indices(ops.furthest_point_sample(xyz, 5), np.zeros(5, np.int64))
    zeros = np.zeros(5, np.int64)
    assert_same_indices(ops.weighted_furthest_point_sample(xyz, np.full(n, 0.5, F32), 5), zeros)
    assert_same_indices(ops.feature_furthest_point_sample(xyz, np.zeros((n, 2), F32), 5), zeros)


def test_sfps_first_pick_tie_goes_to_lowest_index(rng):
    xyz = _cloud(rng, 150)
    w = (rng.random(150) * 0.5).astype(F32)
    w[[40, 9, 120]] = 0.9
    got = ops.weighted_furthest_point_sample(xyz, w, 4)
    assert got[0] == 9
    assert_same_indices(got, ref.weighted_furthest_point_sample(xyz, w, 4))


@pytest.mark.parametrize("lo_pos, hi_pos", [((-10, 0, 0), (10, 0, 0)), ((10, 0, 0), (-10, 0, 0))])
def test_sfps_score_tie_goes_to_lowest_index(rng, lo_pos, hi_pos):
    xyz = _blob_with(rng, 200, {0: (0, 0, 0), 5: lo_pos, 199: hi_pos})
    w = np.full(200, 0.25, F32)
    w[0] = 1.0
    got = ops.weighted_furthest_point_sample(xyz, w, 3)
    assert list(got) == [0, 5, 199]
    assert_same_indices(got, ref.weighted_furthest_point_sample(xyz, w, 3))


def test_sfps_weight_changes_the_pick():
    # Point 2 is farther but its weight makes point 1 the better score.
    xyz = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0]], F32)
    w = np.array([1.0, 1.0, 0.1], F32)
    assert list(ops.weighted_furthest_point_sample(xyz, w, 2)) == [0, 1]


def test_ffps_tie_goes_to_lowest_index():
    xyz = np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 0]], F32)
    f = np.array([[0], [0], [0], [2]], F32)
    got = ops.feature_furthest_point_sample(xyz, f, 3, gamma=0.5)
    # 1, 2 and 3 are all at distance 1 from 0 (3 through its feature): 1; then 2 and 3 keep 1: 2.
    assert list(got) == [0, 1, 2]
    assert_same_indices(got, ref.feature_furthest_point_sample(xyz, f, 3, 0.5))


# ------------------------------------------------------------------------------------------------
# Slices, batches, threads.


def test_slice_offsets_indices(rng):
    xyz = _cloud(rng, 400)
    w = rng.random(400).astype(F32)
    f = rng.normal(size=(400, 3)).astype(F32)
    got = _run_all(xyz, w, f, 50, start=100, end=350)
    want = _ref_all(xyz[100:350], w[100:350], f[100:350], 50)
    for g, e in zip(got, want):
        assert_same_indices(g, e + 100)


def test_batch_equals_loop(rng):
    b, n, m = 4, 300, 70
    xyz = (rng.normal(size=(b, n, 3)) * 5).astype(F32)
    w = rng.random((b, n)).astype(F32)
    f = rng.normal(size=(b, n, 2)).astype(F32)
    for kw in ({}, {"start": 20, "end": 260}):
        got = _run_all(xyz, w, f, m, **kw)
        for i in range(b):
            one = _run_all(xyz[i], w[i], f[i], m, **kw)
            for g, e in zip(got, one):
                assert g.shape == (b, m)
                assert_same_indices(g[i], e)


def test_empty_batch(rng):
    assert ops.furthest_point_sample(np.zeros((0, 10, 3), F32), 4).shape == (0, 4)


def test_thread_count_does_not_change_results(rng):
    b, n, m = 5, 2000, 300
    xyz = (rng.normal(size=(b, n, 3)) * 5).astype(F32)
    w = rng.random((b, n)).astype(F32)
    f = rng.normal(size=(b, n, 2)).astype(F32)
    old = ops.get_num_threads()
    try:
        ops.set_num_threads(1)
        one = _run_all(xyz, w, f, m)
        ops.set_num_threads(3)
        many = _run_all(xyz, w, f, m)
    finally:
        ops.set_num_threads(old)
    for a, c in zip(one, many):
        assert_same_indices(c, a)


def test_concurrent_calls_from_python_threads(rng):
    xyz = _cloud(rng, 3000)
    want = ops.furthest_point_sample(xyz, 500)
    results = [None] * 4

    def work(i):
        results[i] = ops.furthest_point_sample(xyz, 500)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results:
        assert_same_indices(r, want)


def test_input_dtypes_are_converted(rng):
    xyz64 = rng.normal(size=(200, 3)) * 3
    xyz32 = xyz64.astype(F32)
    want = ops.furthest_point_sample(xyz32, 20)
    assert_same_indices(ops.furthest_point_sample(xyz64, 20), want)
    assert_same_indices(ops.furthest_point_sample(xyz64.tolist(), 20), want)
    assert_same_indices(ops.furthest_point_sample(np.asfortranarray(xyz32), 20), want)
    ints = rng.integers(-5, 5, size=(50, 3))
    want_int = ref.furthest_point_sample(ints.astype(F32), 10)
    assert_same_indices(ops.furthest_point_sample(ints, 10), want_int)
    assert_same_indices(ops.furthest_point_sample(xyz32, np.int16(20)), want)


# ------------------------------------------------------------------------------------------------
# Real data: the official case A tensors and a KITTI frame.


def test_case_a_sa1_dfps_16384_to_4096(case_a_dir):
    z = np.load(case_a_dir / "intermediates.npz")
    pts = np.load(case_a_dir / "input_points.npy")
    got = ops.furthest_point_sample(pts[None, :, :3], 4096)
    assert_same_indices(got, z["sa0_sample0_dfps_local_idx"].astype(np.int64), name="sa0 D-FPS")
    assert_same_indices(got, z["sa0_sample_idx"].astype(np.int64))


def test_case_a_sa2_sfps_and_dfps(case_a_dir):
    z = np.load(case_a_dir / "intermediates.npz")
    xyz = z["sa0_xyz"]  # (1, 4096, 3)
    s = ops.weighted_furthest_point_sample(xyz, z["sa1_sample0_sfps_weights"], 512)
    d = ops.furthest_point_sample(xyz, 512)
    assert_same_indices(s, z["sa1_sample0_sfps_local_idx"].astype(np.int64), name="sa1 S-FPS")
    assert_same_indices(d, z["sa1_sample1_dfps_local_idx"].astype(np.int64), name="sa1 D-FPS")
    assert_same_indices(np.concatenate([s, d], axis=1), z["sa1_sample_idx"].astype(np.int64))
    # The same with the numpy reference (once, at this size).
    w_ref = ref.weighted_furthest_point_sample(xyz[0], z["sa1_sample0_sfps_weights"][0], 512)
    assert_same_indices(s[0], w_ref)


def test_case_a_sa3_slices(case_a_dir):
    z = np.load(case_a_dir / "intermediates.npz")
    xyz = z["sa1_xyz"]  # (1, 1024, 3); S-FPS on [0, 512), D-FPS on [512, 1024)
    w = z["sa2_sample0_sfps_weights"]  # (1, 512): weights of the slice
    s = ops.weighted_furthest_point_sample(xyz[:, :512], w, 256)
    full_w = np.concatenate([w, np.zeros_like(w)], axis=1)
    assert_same_indices(ops.weighted_furthest_point_sample(xyz, full_w, 256, end=512), s)
    d = ops.furthest_point_sample(xyz, 256, start=512)
    assert_same_indices(s, z["sa2_sample0_sfps_local_idx"].astype(np.int64), name="sa2 S-FPS")
    assert_same_indices(d - 512, z["sa2_sample1_dfps_local_idx"].astype(np.int64), name="sa2 D-FPS")
    assert_same_indices(np.concatenate([s, d], axis=1), z["sa2_sample_idx"].astype(np.int64))


def test_kitti_frame_matches_reference(kitti_dir):
    pts = load_kitti_scan(kitti_dir, "000001")
    keep = (pts[:, 0] >= 0) & (pts[:, 0] <= 70.4) & (np.abs(pts[:, 1]) <= 40)
    pts = pts[keep][::10]  # ~2-3k points in scan order, a real spatial distribution
    xyz, inten = pts[:, :3], pts[:, 3:]
    r = np.random.default_rng(0)
    w = (1 / (1 + np.exp(-r.normal(0, 2, len(xyz))))).astype(F32)
    _check_all(xyz, w, inten, 512, gamma=2.0)


# ------------------------------------------------------------------------------------------------
# Bad input: ValueError / TypeError naming the argument, never a crash.

XYZ = np.zeros((10, 3), F32)
W = np.ones(10, F32)
FEAT = np.zeros((10, 2), F32)


@pytest.mark.parametrize(
    "xyz, exc, msg",
    [
        (np.zeros(10, F32), ValueError,
         r"xyz: expected shape \(N, 3\) or \(B, N, 3\), got \(10,\)"),
        (np.zeros((10, 4), F32), ValueError, r"xyz: expected shape .*got \(10, 4\)"),
        (np.zeros((1, 2, 10, 3), F32), ValueError, r"xyz: expected shape .*got \(1, 2, 10, 3\)"),
        (np.zeros((0, 3), F32), ValueError, r"xyz: expected at least 1 point, got shape \(0, 3\)"),
        (np.zeros((10, 3), bool), TypeError, r"xyz: .*dtype bool"),
        (np.zeros((10, 3), complex), TypeError, r"xyz: .*dtype complex128"),
        (np.full((10, 3), "a"), TypeError, r"xyz: .*dtype <U1"),
        (np.zeros((10, 3), object), TypeError, r"xyz: .*dtype object"),
        ([[1, 2, 3], [1, 2]], TypeError, r"xyz: expected a numeric array"),
        (np.where(np.arange(30).reshape(10, 3) == 7, np.nan, 0).astype(F32), ValueError,
         r"xyz: expected finite values, got nan at row \(2,\)"),
        (np.where(np.arange(30).reshape(10, 3) == 4, np.inf, 0), ValueError,
         r"xyz: expected finite values, got inf"),
    ],
)
def test_bad_xyz(xyz, exc, msg):
    for call in (
        lambda: ops.furthest_point_sample(xyz, 2),
        lambda: ops.weighted_furthest_point_sample(xyz, W, 2),
        lambda: ops.feature_furthest_point_sample(xyz, FEAT, 2),
    ):
        with pytest.raises(exc, match=msg):
            call()


def test_float64_beyond_float32_range_is_refused():
    with pytest.raises(ValueError, match=r"xyz: expected finite values, got inf"):
        ops.furthest_point_sample(np.full((10, 3), 1e39), 2)
    with pytest.raises(ValueError, match=r"weights: expected finite values, got inf"):
        ops.weighted_furthest_point_sample(XYZ, np.full(10, 1e39), 2)


@pytest.mark.parametrize(
    "m, exc, msg",
    [
        (0, ValueError, r"num_samples: expected an integer >= 1, got 0"),
        (-2, ValueError, r"num_samples: expected an integer >= 1, got -2"),
        (11, ValueError, r"num_samples: expected an integer <= 10, got 11"),
        (2.0, TypeError, r"num_samples: expected an integer, got float"),
        (True, TypeError, r"num_samples: expected an integer, got bool"),
        ("3", TypeError, r"num_samples: expected an integer, got str"),
    ],
)
def test_bad_num_samples(m, exc, msg):
    for call in (
        lambda: ops.furthest_point_sample(XYZ, m),
        lambda: ops.weighted_furthest_point_sample(XYZ, W, m),
        lambda: ops.feature_furthest_point_sample(XYZ, FEAT, m),
    ):
        with pytest.raises(exc, match=msg):
            call()


@pytest.mark.parametrize(
    "kw, msg",
    [
        ({"start": -1}, r"start: expected an integer >= 0, got -1"),
        ({"start": 10}, r"start: expected an integer <= 9, got 10"),
        ({"start": 5, "end": 5}, r"start: expected an integer <= 4, got 5"),
        ({"end": 11}, r"end: expected an integer <= 10, got 11"),
        ({"end": 0}, r"end: expected an integer >= 1, got 0"),
        ({"start": 8, "num_samples": 3}, r"num_samples: expected an integer <= 2, got 3"),
    ],
)
def test_bad_slice(kw, msg):
    kw = dict(kw)
    m = kw.pop("num_samples", 1)
    with pytest.raises(ValueError, match=msg):
        ops.furthest_point_sample(XYZ, m, **kw)


@pytest.mark.parametrize(
    "w, exc, msg",
    [
        (np.ones(9, F32), ValueError,
         r"weights: expected shape \(N,\) matching xyz \(10, 3\), got \(9,\)"),
        (np.ones((1, 10), F32), ValueError,
         r"weights: expected shape \(N,\) matching xyz \(10, 3\), got \(1, 10\)"),
        (np.where(np.arange(10) == 3, -0.5, 1.0), ValueError,
         r"weights: expected values >= 0, got -0.5 at index \(3,\)"),
        (np.where(np.arange(10) == 6, np.nan, 1.0), ValueError,
         r"weights: expected finite values, got nan"),
        (np.where(np.arange(10) == 6, np.inf, 1.0), ValueError,
         r"weights: expected finite values, got inf"),
        (np.ones(10, bool), TypeError, r"weights: .*dtype bool"),
        (np.ones(10, complex), TypeError, r"weights: .*dtype complex128"),
    ],
)
def test_bad_weights(w, exc, msg):
    with pytest.raises(exc, match=msg):
        ops.weighted_furthest_point_sample(XYZ, w, 2)


def test_bad_weights_batch():
    msg = r"weights: expected shape \(B, N\) matching xyz \(2, 10, 3\), got \(2, 9\)"
    with pytest.raises(ValueError, match=msg):
        ops.weighted_furthest_point_sample(np.zeros((2, 10, 3), F32), np.ones((2, 9), F32), 2)


@pytest.mark.parametrize(
    "f, exc, msg",
    [
        (np.zeros((9, 2), F32), ValueError,
         r"features: expected shape \(N, C\) matching xyz \(10, 3\), got \(9, 2\)"),
        (np.zeros(10, F32), ValueError,
         r"features: expected shape \(N, C\) matching xyz \(10, 3\), got \(10,\)"),
        (np.where(np.arange(20).reshape(10, 2) == 5, np.nan, 0.0), ValueError,
         r"features: expected finite values, got nan at row \(2,\)"),
        (np.zeros((10, 2), bool), TypeError, r"features: .*dtype bool"),
        (np.zeros((10, 2), object), TypeError, r"features: .*dtype object"),
    ],
)
def test_bad_features(f, exc, msg):
    with pytest.raises(exc, match=msg):
        ops.feature_furthest_point_sample(XYZ, f, 2)


@pytest.mark.parametrize(
    "gamma, exc, msg",
    [
        (-0.5, ValueError, r"gamma: expected a number >= 0.0, got -0.5"),
        (float("nan"), ValueError, r"gamma: expected a finite number, got nan"),
        (float("inf"), ValueError, r"gamma: expected a finite number, got inf"),
        ("1", TypeError, r"gamma: expected a real number, got str"),
        (None, TypeError, r"gamma: expected a real number, got NoneType"),
    ],
)
def test_bad_gamma(gamma, exc, msg):
    with pytest.raises(exc, match=msg):
        ops.feature_furthest_point_sample(XYZ, FEAT, 2, gamma)


def test_private_module_rejects_bad_calls_without_crashing():
    x3 = np.zeros((1, 10, 3), F32)
    with pytest.raises(ValueError, match=r"xyz: expected shape \(B, N, 3\), got \(10, 3\)"):
        _ext.furthest_point_sample(np.zeros((10, 3), F32), 2, 0, 10)
    with pytest.raises(TypeError):  # .noconvert(): no silent float64 -> float32 copy
        _ext.furthest_point_sample(np.zeros((1, 10, 3)), 2, 0, 10)
    with pytest.raises(ValueError, match=r"num_samples: expected 1 <= num_samples <= 10, got 11"):
        _ext.furthest_point_sample(x3, 11, 0, 10)
    with pytest.raises(ValueError, match=r"num_samples: expected 1 <= num_samples <= 10, got 1099"):
        _ext.furthest_point_sample(x3, 2**40, 0, 10)  # checked before the output is allocated
    with pytest.raises(ValueError, match=r"num_samples: expected 1 <= num_samples <= 10, got -1"):
        _ext.weighted_furthest_point_sample(x3, np.zeros((1, 10), F32), -1, 0, 10)
    with pytest.raises(ValueError, match=r"start, end: expected 0 <= start < end <= 10"):
        _ext.furthest_point_sample(x3, 1, 4, 12)
    with pytest.raises(ValueError, match=r"start, end: expected 0 <= start < end <= 0"):
        _ext.feature_furthest_point_sample(
            np.zeros((1, 0, 3), F32), np.zeros((1, 0, 2), F32), 1, 1.0, 0, 0
        )
    with pytest.raises(ValueError, match=r"weights: expected shape \(B, N\) matching xyz"):
        _ext.weighted_furthest_point_sample(x3, np.zeros((1, 9), F32), 2, 0, 10)
    with pytest.raises(ValueError, match=r"features: expected shape \(B, N, C\) matching xyz"):
        _ext.feature_furthest_point_sample(x3, np.zeros((1, 9, 2), F32), 2, 1.0, 0, 10)
    with pytest.raises(ValueError, match=r"gamma: expected a finite number >= 0"):
        _ext.feature_furthest_point_sample(x3, np.zeros((1, 10, 2), F32), 2, -1.0, 0, 10)


# ------------------------------------------------------------------------------------------------
# Every kernel width (AVX-512 / AVX2 / SSE2) gives the same picks. The width is chosen once per
# process, so narrower paths run in a subprocess with DET6D_ISA (avx2: 8 lanes, portable: 4).


def _exactness_suite(case_a: str = "") -> None:
    """Ties, tiny weights, many leaf groups, random clouds and (if given) case A vs reference."""
    r = np.random.default_rng(5)
    for n, m in [(1, 1), (17, 9), (300, 300), (3000, 400)]:
        _check_all(_cloud(r, n), r.random(n).astype(F32), r.normal(size=(n, 3)).astype(F32), m)
    grid = r.integers(-3, 4, size=(4000, 3)).astype(F32)
    w = (r.integers(0, 3, size=4000) / 2).astype(F32)
    w[:500] = F32(1e-13)
    _check_all(grid, w, r.integers(-1, 2, size=(4000, 2)).astype(F32), 60)
    xyz = _blob_with(r, 40000, {0: (0, 0, 0), 5: (10, 0, 0), 39999: (-10, 0, 0)})
    assert_same_indices(ops.furthest_point_sample(xyz, 3), [0, 5, 39999])
    same = np.ones((40000, 3), F32)
    assert_same_indices(ops.furthest_point_sample(same, 4), np.zeros(4, np.int64))
    _non_finite_suite(r)
    if case_a:
        z = np.load(Path(case_a) / "intermediates.npz")
        pts = np.load(Path(case_a) / "input_points.npy")[:, :3]
        d = ops.furthest_point_sample(pts, 4096)
        assert_same_indices(d, z["sa0_sample0_dfps_local_idx"][0])
        w1 = z["sa1_sample0_sfps_weights"][0]
        s = ops.weighted_furthest_point_sample(z["sa0_xyz"][0], w1, 512)
        assert_same_indices(s, z["sa1_sample0_sfps_local_idx"][0])
    print("width", _ext._fps_vector_width())


def _non_finite_suite(r) -> None:
    """The kernels' rule for values ops refuses (the runtime's S-FPS weights come from network
    logits): NaN weights count as 0, +Inf as the largest float; non-finite xyz is a ValueError."""
    xyz = _cloud(r, 3000)[None]
    w = r.random((1, 3000)).astype(F32)
    w[0, ::3] = np.nan
    w[0, 5::7] = np.inf
    clean = np.where(np.isnan(w), F32(0), np.where(np.isinf(w), np.finfo(F32).max, w)).astype(F32)
    for a, b, m in [(0, 3000, 400), (100, 2500, 300)]:
        got = _ext.weighted_furthest_point_sample(xyz, w, m, a, b)
        ref = ops.weighted_furthest_point_sample(xyz[0], clean[0], m, start=a, end=b)
        assert_same_indices(got[0], ref)
    nan = np.full((1, 3000), np.nan, F32)  # every leaf all-NaN: its maximum must stay a real point
    got = _ext.weighted_furthest_point_sample(xyz, nan, 200, 0, 3000)
    assert_same_indices(got[0], ops.weighted_furthest_point_sample(xyz[0], np.zeros(3000, F32), 200))
    f = r.normal(size=(1, 3000, 2)).astype(F32)
    f[0, ::5] = np.nan
    got = _ext.feature_furthest_point_sample(xyz, f, 100, 1.0, 0, 3000)[0]
    assert got.min() >= 0 and got.max() < 3000
    for op, args in [
        (_ext.furthest_point_sample, ()),
        (_ext.weighted_furthest_point_sample, (w,)),
        (_ext.feature_furthest_point_sample, (f,)),
    ]:
        for bad in (np.nan, np.inf):
            x = xyz.copy()
            x[0, 1234, 1] = bad
            tail = (1.0, 0, 3000) if op is _ext.feature_furthest_point_sample else (0, 3000)
            with pytest.raises(ValueError, match=r"xyz: expected finite values, got .* at row "
                               r"\(0, 1234\)"):
                op(x, *args, 10, *tail)
        # outside the sampled slice it is never read, so it does not matter
        tail = (1.0, 0, 1000) if op is _ext.feature_furthest_point_sample else (0, 1000)
        assert op(x, *args, 10, *tail).max() < 1000


@pytest.mark.parametrize("width", [8, 4])
def test_narrow_kernel_widths_give_the_same_picks(width, request):
    native = _ext._fps_vector_width()
    if native < width:
        pytest.skip(f"this CPU's widest FPS kernel has {native} lanes")
    try:
        case_a = str(request.getfixturevalue("case_a_dir"))
    except pytest.skip.Exception:
        case_a = ""
    here = Path(__file__).resolve().parent
    env = dict(os.environ, DET6D_ISA={8: "avx2", 4: "portable"}[width])
    env["PYTHONPATH"] = os.pathsep.join([str(here)] + [p for p in sys.path if p])
    code = f"from test_sampling import _exactness_suite; _exactness_suite({case_a!r})"
    res = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stdout + res.stderr
    assert res.stdout.strip().splitlines()[-1] == f"width {width}"


def test_native_width_passes_the_same_suite(case_a_dir):
    _exactness_suite(str(case_a_dir))


def test_public_names():
    for name in ("furthest_point_sample", "weighted_furthest_point_sample",
                 "feature_furthest_point_sample"):
        assert name in ops.__all__
