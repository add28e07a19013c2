"""ball_query vs the numpy reference and the official case-A tensors: exact, index for index."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import load_kitti_scan
from helpers import assert_same_indices
from hypothesis import given, settings
from hypothesis import strategies as st

from det6d_rt import _ext, ops, reference

F32 = np.float32


def _check(xyz, centers, radius, k, min_radius=0.0):
    idx, cnt = ops.ball_query(xyz, centers, radius, k, min_radius=min_radius)
    with np.errstate(over="ignore", under="ignore"):  # extreme-coordinate cases overflow to inf
        ref_idx, ref_cnt = reference.ball_query(xyz, centers, radius, k, min_radius)
    assert idx.dtype == np.int64 and cnt.dtype == np.int64
    assert_same_indices(cnt, ref_cnt, name="counts")
    assert_same_indices(idx, ref_idx, name="indices")
    return idx, cnt


# --- official tensors -------------------------------------------------------------------------

SA_SHELLS = {
    "sa0": [(0.0, 0.2, 32), (0.2, 0.4, 32), (0.4, 0.8, 64)],
    "sa1": [(0.0, 0.4, 32), (0.4, 0.8, 32), (0.8, 1.6, 64)],
    "sa2": [(0.0, 1.6, 32), (1.6, 3.2, 32), (3.2, 4.8, 64)],
}
SA_SOURCES = {"sa0": "input_points", "sa1": "sa0_xyz", "sa2": "sa1_xyz"}


@pytest.fixture(scope="module")
def case_a(case_a_dir):
    with np.load(case_a_dir / "intermediates.npz") as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("layer", ["sa0", "sa1", "sa2"])
def test_official_backbone_shells(case_a, layer):
    src = case_a[SA_SOURCES[layer]]
    xyz = src[:, :3] if src.ndim == 2 else src[0]
    centers = case_a[f"{layer}_xyz"][0]
    for s, (r_in, r_out, k) in enumerate(SA_SHELLS[layer]):
        idx, cnt = ops.ball_query(xyz, centers, r_out, k, min_radius=r_in)
        assert_same_indices(cnt, case_a[f"{layer}_scale{s}_idx_cnt"][0], name=f"{layer} scale{s} cnt")
        assert_same_indices(idx, case_a[f"{layer}_scale{s}_idx"][0], name=f"{layer} scale{s} idx")


def test_official_head_balls(case_a):
    xyz, centers = case_a["sa2_xyz"][0], case_a["vote_xyz"][0]
    for s, (r, k) in enumerate([(4.8, 48), (6.4, 64)]):
        idx, cnt = ops.ball_query(xyz, centers, r, k)
        assert_same_indices(cnt, case_a[f"head_sa_scale{s}_idx_cnt"][0], name=f"head{s} cnt")
        assert_same_indices(idx, case_a[f"head_sa_scale{s}_idx"][0], name=f"head{s} idx")


def test_official_batch_of_two(case_a):
    xyz = case_a["input_points"][:, :3]
    centers = case_a["sa0_xyz"][0]
    idx, cnt = ops.ball_query(np.stack([xyz, xyz]), np.stack([centers, centers[::-1]]), 0.4, 32, 0.2)
    assert_same_indices(idx[0], case_a["sa0_scale1_idx"][0])
    assert_same_indices(idx[1], case_a["sa0_scale1_idx"][0][::-1])
    assert_same_indices(cnt[1], case_a["sa0_scale1_idx_cnt"][0][::-1])


# --- real frame and random clouds vs the reference -----------------------------------------------


def test_kitti_frame_vs_reference(kitti_dir, rng):
    scan = load_kitti_scan(kitti_dir)[:, :3]
    xyz = scan[rng.choice(scan.shape[0], 8192, replace=False)]
    centers = np.concatenate([xyz[rng.choice(8192, 200, replace=False)],
                              (xyz[:50] + rng.normal(0, 0.5, (50, 3))).astype(F32)])
    for r_in, r_out, k in [(0.0, 0.8, 32), (0.4, 0.8, 64), (0.2, 0.4, 32), (0.0, 4.8, 48)]:
        _check(xyz, centers, r_out, k, r_in)


@pytest.mark.parametrize(
    "extent,radius,k",
    [(1.0, 0.2, 16), (1.0, 0.5, 200), (100.0, 0.5, 8), (100.0, 7.0, 32), (1e4, 3.0, 4), (1.0, 50.0, 64)],
)
def test_random_clouds_vs_reference(rng, extent, radius, k):
    # (100, 0.5) and (1e4, 3) exceed the dense-table cap and run the hashed grid.
    xyz = (rng.random((3000, 3)) * extent).astype(F32)
    centers = np.concatenate([xyz[:100], (rng.random((100, 3)) * 1.4 - 0.2).astype(F32) * extent])
    _check(xyz, centers, radius, k)
    _check(xyz, centers, radius, k, min_radius=radius / 2)


def test_clustered_cloud_many_hits(rng):
    # Dense clusters: hundreds of hits per ball, so the first-K selection does real work.
    xyz = np.concatenate([rng.normal(c, 0.05, (700, 3)) for c in (0.0, 0.3, 5.0)]).astype(F32)
    xyz = xyz[rng.permutation(len(xyz))]
    _check(xyz, xyz[::7], 0.25, 32)
    _check(xyz, xyz[::7], 0.25, 5, 0.05)


def test_points_on_the_sphere_float_rounding(rng):
    # Points on |d| = r rounded to float32 and nudged by a few ulp: acceptance is decided by the
    # float32 rounding of d2, which the grid must never second-guess.
    r = 0.8
    v = rng.normal(size=(4000, 3))
    pts = (v / np.linalg.norm(v, axis=1, keepdims=True) * r).astype(F32)
    pts = np.nextafter(pts, pts * (1 + rng.integers(-3, 4, (4000, 1)).astype(F32)))
    centers = np.zeros((1, 3), F32)
    shifted = (pts + F32(37.25)).astype(F32)
    for xyz, c in [(pts, centers), (shifted, centers + F32(37.25))]:
        _check(xyz, c, r, 4000)
        _check(xyz, c, 1.0, 4000, min_radius=r)


# --- one constructed case per boundary rule ----------------------------------------------------


def test_point_exactly_at_outer_radius_is_excluded():
    xyz = np.array([[0.5, 0, 0], [0, 0.5, 0], [np.nextafter(F32(0.5), F32(0)), 0, 0]], F32)
    idx, cnt = ops.ball_query(xyz, np.zeros((1, 3), F32), 0.5, 4)
    assert cnt.tolist() == [1] and idx.tolist() == [[2, 2, 2, 2]]


def test_point_exactly_at_inner_radius_is_included():
    xyz = np.array([[0.25, 0, 0], [np.nextafter(F32(0.25), F32(0)), 0, 0], [0, 0, 0.3]], F32)
    idx, cnt = ops.ball_query(xyz, np.zeros((1, 3), F32), 0.5, 3, min_radius=0.25)
    assert cnt.tolist() == [2] and idx.tolist() == [[0, 2, 0]]


def test_centre_itself_in_ball_included_in_shell_excluded():
    xyz = np.array([[1, 2, 3], [1, 2, 3.1]], F32)
    idx, cnt = ops.ball_query(xyz, xyz[:1], 0.5, 2)
    assert cnt.tolist() == [2] and idx.tolist() == [[0, 1]]
    idx, cnt = ops.ball_query(xyz, xyz[:1], 0.5, 2, min_radius=0.05)
    assert cnt.tolist() == [1] and idx.tolist() == [[1, 1]]


def test_cyclic_padding_pattern():
    xyz = np.array([[9, 9, 9], [0.1, 0, 0], [9, 9, 9], [0, 0.1, 0], [0, 0, 0.1]], F32)
    idx, cnt = ops.ball_query(xyz, np.zeros((1, 3), F32), 0.5, 8)
    assert cnt.tolist() == [3] and idx.tolist() == [[1, 3, 4, 1, 3, 4, 1, 3]]


def test_first_k_in_index_order_not_nearest():
    # The nearest points come last in index order; the group must still be the first K indices.
    d = np.linspace(0.49, 0.0, 40, dtype=F32)
    xyz = np.stack([d, np.zeros_like(d), np.zeros_like(d)], axis=1)
    xyz = np.concatenate([xyz, -xyz[:, [1, 0, 2]]])  # spread over several grid cells
    idx, cnt = ops.ball_query(xyz, np.zeros((1, 3), F32), 0.5, 10)
    assert cnt.tolist() == [10] and idx.tolist() == [list(range(10))]


def test_empty_group_is_zeros_with_count_zero():
    xyz = np.array([[0, 0, 0], [1, 1, 1]], F32)
    centers = np.array([[5, 5, 5], [0.5, 0.5, 0.5], [-1e6, 0, 0]], F32)
    idx, cnt = ops.ball_query(xyz, centers, 0.2, 4)
    assert cnt.tolist() == [0, 0, 0] and not idx.any()


# --- property tests ----------------------------------------------------------------------------

coords = st.sampled_from([0.0, 0.1, -0.1, 0.25, 0.5, 1.0, 3.0]) | st.floats(-2, 2, width=32)


@settings(max_examples=150, deadline=None)
@given(
    pts=st.lists(st.tuples(coords, coords, coords), min_size=0, max_size=40),
    ctr=st.lists(st.tuples(coords, coords, coords), min_size=0, max_size=8),
    radius=st.floats(0.01, 4.0),
    inner=st.floats(0.0, 0.99),
    k=st.integers(1, 12),
)
def test_property_small_clouds(pts, ctr, radius, inner, k):
    xyz = np.array(pts, F32).reshape(-1, 3)
    centers = np.array(ctr, F32).reshape(-1, 3)
    if len(xyz):
        centers = np.concatenate([centers, xyz[: min(3, len(xyz))]])
    _check(xyz, centers, radius, k, min_radius=radius * inner)


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 300), k=st.integers(1, 400), value=coords)
def test_property_all_points_equal(n, k, value):
    xyz = np.full((n, 3), value, F32)
    idx, cnt = _check(xyz, xyz[:2], 0.3, k)
    assert cnt[0] == min(n, k)
    _check(xyz, xyz[:2], 0.3, k, min_radius=0.1)  # the shell misses every duplicate


# --- batch, threads, shapes --------------------------------------------------------------------


def test_batch_equals_loop(rng):
    xyz = (rng.random((3, 2000, 3)) * 4).astype(F32)
    centers = xyz[:, ::20].copy()
    idx, cnt = ops.ball_query(xyz, centers, 0.5, 16, min_radius=0.1)
    assert idx.shape == (3, 100, 16) and cnt.shape == (3, 100)
    for b in range(3):
        i1, c1 = ops.ball_query(xyz[b], centers[b], 0.5, 16, min_radius=0.1)
        assert_same_indices(idx[b], i1)
        assert_same_indices(cnt[b], c1)


def test_thread_count_does_not_change_results(rng):
    xyz = (rng.random((8000, 3)) * 10).astype(F32)
    centers = xyz[::4]
    old = ops.get_num_threads()
    try:
        outs = []
        for t in (1, 2, 3, 7):
            ops.set_num_threads(t)
            outs.append(ops.ball_query(xyz, centers, 0.8, 32, min_radius=0.2))
    finally:
        ops.set_num_threads(old)
    for idx, cnt in outs[1:]:
        assert_same_indices(idx, outs[0][0])
        assert_same_indices(cnt, outs[0][1])


def test_empty_centres_and_empty_clouds():
    xyz = np.zeros((10, 3), F32)
    idx, cnt = ops.ball_query(xyz, np.zeros((0, 3), F32), 1.0, 5)
    assert idx.shape == (0, 5) and cnt.shape == (0,) and idx.dtype == np.int64
    idx, cnt = ops.ball_query(np.zeros((0, 3), F32), np.ones((4, 3), F32), 1.0, 5)
    assert idx.shape == (4, 5) and not idx.any() and not cnt.any()
    idx, cnt = ops.ball_query(np.zeros((2, 0, 3), F32), np.zeros((2, 0, 3), F32), 1.0, 3)
    assert idx.shape == (2, 0, 3) and cnt.shape == (2, 0)


def test_converts_float64_and_int_inputs():
    xyz = np.array([[0, 0, 0], [1, 0, 0]], np.int32)
    idx, cnt = ops.ball_query(xyz, np.zeros((1, 3)), 1.5, 2)
    assert cnt.tolist() == [2] and idx.tolist() == [[0, 1]]


# --- bad input ---------------------------------------------------------------------------------

GOOD = np.zeros((4, 3), F32)


@pytest.mark.parametrize(
    "kwargs,exc,match",
    [
        (dict(xyz=np.zeros((4, 2), F32)), ValueError, r"xyz: expected shape \(N, 3\) or \(B, N, 3\), got \(4, 2\)"),
        (dict(xyz=np.zeros(12, F32)), ValueError, r"xyz: expected shape .*got \(12,\)"),
        (dict(centers=np.zeros((2, 4), F32)), ValueError, r"centers: expected shape \(M, 3\), got \(2, 4\)"),
        (dict(centers=np.zeros((1, 2, 3), F32)), ValueError, r"centers: expected shape \(M, 3\), got \(1, 2, 3\)"),
        (dict(xyz=GOOD.astype(complex)), TypeError, r"xyz: expected a real numeric array.*complex"),
        (dict(xyz=GOOD.astype(bool)), TypeError, r"xyz: .*got dtype bool"),
        (dict(centers=np.array([["a", "b", "c"]])), TypeError, r"centers: .*dtype"),
        (dict(xyz=np.array([[0, 0, np.nan]] * 4, F32)), ValueError, r"xyz: expected finite values, got nan"),
        (dict(centers=np.array([[np.inf, 0, 0]])), ValueError, r"centers: expected finite values, got inf"),
        (dict(radius=-1.0), ValueError, r"radius: expected a number >= 0.0, got -1.0"),
        (dict(radius=float("nan")), ValueError, r"radius: expected a finite number"),
        (dict(radius="1"), TypeError, r"radius: expected a real number"),
        (dict(min_radius=-0.1), ValueError, r"min_radius: expected a number >= 0.0, got -0.1"),
        (dict(min_radius=1.0), ValueError, r"min_radius: expected a number < radius \(1.0\).*got 1.0"),
        (dict(min_radius=2.0), ValueError, r"min_radius: expected a number < radius"),
        (dict(radius=0.0), ValueError, r"min_radius: expected a number < radius \(0.0\)"),
        (dict(num_neighbors=0), ValueError, r"num_neighbors: expected an integer >= 1, got 0"),
        (dict(num_neighbors=2.0), TypeError, r"num_neighbors: expected an integer, got float"),
    ],
)
def test_bad_input(kwargs, exc, match):
    args = dict(xyz=GOOD, centers=np.zeros((1, 3), F32), radius=1.0, num_neighbors=2)
    args.update(kwargs)
    with pytest.raises(exc, match=match):
        ops.ball_query(**args)


def test_bad_batch_sizes():
    with pytest.raises(ValueError, match=r"centers: expected batch size 2 \(as xyz\), got 3"):
        ops.ball_query(np.zeros((2, 5, 3), F32), np.zeros((3, 1, 3), F32), 1.0, 2)
    with pytest.raises(ValueError, match=r"centers: expected shape \(B, M, 3\), got \(1, 3\)"):
        ops.ball_query(np.zeros((2, 5, 3), F32), np.zeros((1, 3), F32), 1.0, 2)


def test_private_module_checks_shapes_too():
    from det6d_rt import _ext

    with pytest.raises(ValueError, match=r"xyz: expected shape \(B, N, 3\)"):
        _ext.ball_query(np.zeros((5, 3), F32), np.zeros((1, 1, 3), F32), 1.0, 0.0, 2)
    with pytest.raises(ValueError, match=r"centers: expected batch size 1"):
        _ext.ball_query(np.zeros((1, 5, 3), F32), np.zeros((2, 1, 3), F32), 1.0, 0.0, 2)
    with pytest.raises(TypeError):
        _ext.ball_query(np.zeros((1, 5, 3)), np.zeros((1, 1, 3), F32), 1.0, 0.0, 2)


def test_hashed_grid_with_colliding_rows(rng):
    # 600 points in a 50 m cube with r = 3: too many cells for the dense table, and a hash table of
    # 2048 buckets, so the rows of many queries share buckets and their ranges must be merged.
    xyz = (rng.random((600, 3)) * 50).astype(F32)
    centers = np.concatenate([xyz, (rng.random((300, 3)) * 50).astype(F32)])
    _check(xyz, centers, 3.0, 64)
    _check(xyz, centers, 3.0, 3, min_radius=1.0)


def test_sparse_wide_hits_take_the_sort_path(rng):
    # Hits few and far apart in index order (random order of a big uniform cloud): sorted directly.
    xyz = (rng.random((40000, 3)) * 10).astype(F32)
    _check(xyz, xyz[:300], 0.35, 8)
    _check(xyz, xyz[:300], 0.35, 64)


_PORTABLE_CHECK = """
import numpy as np
from det6d_rt import _ext, ops, reference
rng = np.random.default_rng(3)
clouds = [
    (rng.random((3000, 3)) * 4).astype(np.float32),
    np.concatenate([rng.normal(c, 0.05, (500, 3)) for c in (0.0, 0.3)]).astype(np.float32),
    (rng.random((30000, 3)) * 10).astype(np.float32),
]
for xyz in clouds:
    centers = np.concatenate([xyz[::97], (rng.random((20, 3)) * 4).astype(np.float32)])
    for r_in, r_out, k in [(0.0, 0.3, 16), (0.1, 0.4, 64), (0.0, 0.35, 8)]:
        got = ops.ball_query(xyz, centers, r_out, k, min_radius=r_in)
        ref = reference.ball_query(xyz, centers, r_out, k, r_in)
        assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]), (r_in, r_out, k)
# Points on the sphere |d| = 0.8, nudged by a few ulp: the kernels must round d2 like the reference.
v = rng.normal(size=(3000, 3))
sphere = (v / np.linalg.norm(v, axis=1, keepdims=True) * 0.8).astype(np.float32)
sphere = np.nextafter(sphere, sphere * (1 + rng.integers(-3, 4, (3000, 1)).astype(np.float32)))
zero = np.zeros((1, 3), np.float32)
for r_in, r_out in [(0.0, 0.8), (0.8, 1.0)]:
    got = ops.ball_query(sphere, zero, r_out, 3000, min_radius=r_in)
    ref = reference.ball_query(sphere, zero, r_out, 3000, r_in)
    assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]), (r_in, r_out)
print("ok")
"""


@pytest.mark.parametrize("isa", ["portable", "avx2"])
def test_kernels_below_avx512(isa):
    # Kernels are chosen at run time from the CPU; DET6D_ISA caps the choice so that the AVX2 and
    # portable kernels, which machines without AVX-512 run, are checked here too. A fresh
    # interpreter, because the choice is made once per process.
    import os
    import subprocess
    import sys

    env = dict(os.environ, DET6D_ISA=isa)
    out = subprocess.run([sys.executable, "-c", _PORTABLE_CHECK], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


@pytest.mark.parametrize("radius", [1e-30, 1e-3, 2.0, 1e25, 3e38])
def test_extreme_coordinates_and_radii(rng, radius):
    # Huge extents enlarge the cells (bounded cell coordinates); squares may overflow to inf or
    # underflow to 0 in float32, and the reference decides what that means.
    xyz = np.concatenate([rng.normal(0, 1, (200, 3)), rng.normal(0, 1e30, (50, 3)),
                          np.full((5, 3), 1e-38)]).astype(F32)
    centers = np.concatenate([xyz[::10], np.zeros((1, 3)), np.full((1, 3), -3e38)]).astype(F32)
    _check(xyz, centers, radius, 16)
    _check(xyz, centers, radius, 16, min_radius=radius / 3)


def test_concurrent_calls_from_python_threads(rng):
    # The GIL is released while the op runs and it keeps no shared state: parallel callers get the
    # same results as sequential ones.
    from concurrent.futures import ThreadPoolExecutor

    clouds = [(rng.random((4000, 3)) * 5).astype(F32) for _ in range(4)]
    expected = [ops.ball_query(x, x[::3], 0.6, 24, min_radius=0.2) for x in clouds]
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda x: ops.ball_query(x, x[::3], 0.6, 24, min_radius=0.2), clouds * 3))
    for i, (idx, cnt) in enumerate(got):
        assert_same_indices(idx, expected[i % 4][0])
        assert_same_indices(cnt, expected[i % 4][1])


@pytest.mark.slow
@pytest.mark.parametrize("frame", ["000000", "000001", "000002", "000003", "000004", "000005"])
def test_every_kitti_frame_sa1_shells(kitti_dir, frame):
    # Full SA1 size on every sample frame: crop as DESIGN §6, 16384 points in scan order, 4096
    # random centres, the three SA1 shells, against the reference (about 3 s per frame).
    scan = load_kitti_scan(kitti_dir, frame)[:, :3]
    scan = scan[(scan[:, 0] >= 0) & (scan[:, 0] <= 70.4) & (np.abs(scan[:, 1]) <= 40)]
    rng = np.random.default_rng(int(frame))
    xyz = scan[np.sort(rng.choice(len(scan), min(16384, len(scan)), replace=False))]
    centers = xyz[rng.choice(len(xyz), 4096, replace=False)]
    for r_in, r_out, k in SA_SHELLS["sa0"]:
        _check(xyz, centers, r_out, k, r_in)


def test_more_candidates_than_the_initial_scratch(rng):
    # 10000 points all within reach of every centre: the per-thread hit buffer has to grow.
    xyz = rng.random((10000, 3)).astype(F32)
    _check(xyz, xyz[:40], 2.0, 5000)
    _check(xyz, xyz[:40], 2.0, 7, min_radius=0.5)


# --- several balls in one pass -----------------------------------------------------------------


@pytest.mark.parametrize("layer", ["sa0", "sa1", "sa2"])
def test_multi_official_shells(case_a, layer):
    src = case_a[SA_SOURCES[layer]]
    xyz = src[:, :3] if src.ndim == 2 else src[0]
    balls = [(r_out, k, r_in) for r_in, r_out, k in SA_SHELLS[layer]]
    out = ops.ball_query_multi(xyz, case_a[f"{layer}_xyz"][0], balls)
    assert len(out) == 3
    for s, (idx, cnt) in enumerate(out):
        assert_same_indices(cnt, case_a[f"{layer}_scale{s}_idx_cnt"][0], name=f"{layer} scale{s} cnt")
        assert_same_indices(idx, case_a[f"{layer}_scale{s}_idx"][0], name=f"{layer} scale{s} idx")


def test_multi_official_head_balls(case_a):
    out = ops.ball_query_multi(case_a["sa2_xyz"][0], case_a["vote_xyz"][0], [(4.8, 48), (6.4, 64)])
    for s, (idx, cnt) in enumerate(out):
        assert_same_indices(cnt, case_a[f"head_sa_scale{s}_idx_cnt"][0])
        assert_same_indices(idx, case_a[f"head_sa_scale{s}_idx"][0])


@settings(max_examples=60, deadline=None)
@given(
    pts=st.lists(st.tuples(coords, coords, coords), min_size=0, max_size=40),
    balls=st.lists(st.tuples(st.floats(0.01, 4.0), st.integers(1, 12), st.floats(0.0, 0.99)),
                   min_size=1, max_size=8),
)
def test_multi_equals_single_property(pts, balls):
    xyz = np.array(pts, F32).reshape(-1, 3)
    centers = np.concatenate([xyz[:5], np.array([[0.0, 0.0, 0.0], [1.0, -1.0, 0.5]], F32)])
    specs = [(r, k, r * f) for r, k, f in balls]
    out = ops.ball_query_multi(xyz, centers, specs)
    for (r, k, r_in), (idx, cnt) in zip(specs, out):
        ref_idx, ref_cnt = reference.ball_query(xyz, centers, r, k, r_in)
        assert_same_indices(cnt, ref_cnt)
        assert_same_indices(idx, ref_idx)


@pytest.mark.parametrize("isa", ["native", "avx2", "portable"])
def test_multi_batch_threads_and_kernels(rng, isa):
    import os
    import subprocess
    import sys

    code = """
import numpy as np
from det6d_rt import ops
rng = np.random.default_rng(5)
xyz = (rng.random((2, 6000, 3)) * 6).astype(np.float32)
centers = xyz[:, ::7].copy()
balls = [(0.3, 16), (0.6, 32, 0.3), (1.2, 64, 0.6), (0.9, 8, 0.1)]
for t in (1, 2):
    ops.set_num_threads(t)
    out = ops.ball_query_multi(xyz, centers, balls)
    for (r, k, *rin), (idx, cnt) in zip(balls, out):
        ref = ops.ball_query(xyz, centers, r, k, min_radius=rin[0] if rin else 0.0)
        assert np.array_equal(idx, ref[0]) and np.array_equal(cnt, ref[1])
        one = ops.ball_query_multi(xyz[1], centers[1], [(r, k, rin[0] if rin else 0.0)])[0]
        assert np.array_equal(one[0], idx[1]) and np.array_equal(one[1], cnt[1])
print("ok")
"""
    env = dict(os.environ)
    if isa != "native":
        env["DET6D_ISA"] = isa
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


@pytest.mark.parametrize(
    "balls,exc,match",
    [
        ([], ValueError, r"balls: expected 1 to 8 balls, got 0"),
        ([(1.0, 2)] * 9, ValueError, r"balls: expected 1 to 8 balls, got 9"),
        (5, TypeError, r"balls: expected a sequence"),
        ([(1.0,)], TypeError, r"balls\[0\]: expected \(radius, num_neighbors\[, min_radius\]\)"),
        ([(1.0, 2), (0.5, 0)], ValueError, r"balls\[1\] num_neighbors: expected an integer >= 1"),
        ([(1.0, 2, 1.0)], ValueError, r"balls\[0\] min_radius: expected a number < radius"),
        ([(-1.0, 2)], ValueError, r"balls\[0\] radius: expected a number >= 0.0"),
        ([(1.0, 2.5)], TypeError, r"balls\[0\] num_neighbors: expected an integer"),
    ],
)
def test_multi_bad_input(balls, exc, match):
    with pytest.raises(exc, match=match):
        ops.ball_query_multi(np.zeros((4, 3), F32), np.zeros((1, 3), F32), balls)


def test_out_buffers(rng):
    xyz = (rng.random((3000, 3)) * 3).astype(F32)
    centers = xyz[::10]
    ref = ops.ball_query(xyz, centers, 0.5, 16, min_radius=0.1)
    buf = (np.full((300, 16), -7, np.int64), np.full(300, -7, np.int64))
    got = ops.ball_query(xyz, centers, 0.5, 16, min_radius=0.1, out=buf)
    assert got[0] is buf[0] and got[1] is buf[1]
    assert_same_indices(buf[0], ref[0])
    assert_same_indices(buf[1], ref[1])
    balls = [(0.3, 8), (0.5, 16, 0.1)]
    bufs = [(np.empty((2, 300, k), np.int64), np.empty((2, 300), np.int64)) for _, k, *_ in balls]
    multi = ops.ball_query_multi(np.stack([xyz, xyz]), np.stack([centers, centers]), balls, out=bufs)
    assert multi[1][0] is bufs[1][0]
    assert_same_indices(bufs[1][0][1], ref[0])
    assert_same_indices(bufs[0][1][0], ops.ball_query(xyz, centers, 0.3, 8)[1])


@pytest.mark.parametrize(
    "out,exc,match",
    [
        (np.zeros((5, 2), np.int64), TypeError, r"out: expected a pair \(indices, counts\)"),
        ((np.zeros((5, 2)), np.zeros(5, np.int64)), TypeError, r"out indices: expected an int64 numpy array, got float64"),
        ((np.zeros((5, 3), np.int64), np.zeros(5, np.int64)), ValueError, r"out indices: expected shape \(5, 2\), got \(5, 3\)"),
        ((np.zeros((5, 2), np.int64), np.zeros(4, np.int64)), ValueError, r"out counts: expected shape \(5,\), got \(4,\)"),
        ((np.zeros((2, 5), np.int64).T, np.zeros(5, np.int64)), ValueError, r"out indices: expected a C-contiguous"),
        ((np.zeros((10, 2), np.int64)[::2], np.zeros(5, np.int64)), ValueError, r"out indices: expected a C-contiguous"),
    ],
)
def test_bad_out_buffers(out, exc, match):
    with pytest.raises(exc, match=match):
        ops.ball_query(np.zeros((4, 3), F32), np.zeros((5, 3), F32), 1.0, 2, out=out)


def test_out_buffers_must_not_overlap():
    flat = np.zeros(15, np.int64)
    with pytest.raises(ValueError, match=r"out: expected indices and counts that do not overlap"):
        ops.ball_query(np.zeros((4, 3), F32), np.zeros((5, 3), F32), 1.0, 2,
                       out=(flat[:10].reshape(5, 2), flat[5:10]))
    with pytest.raises(TypeError, match=r"out: expected a list of 2 \(indices, counts\) pairs"):
        ops.ball_query_multi(np.zeros((4, 3), F32), np.zeros((5, 3), F32), [(1.0, 2), (2.0, 2)],
                             out=[(np.zeros((5, 2), np.int64), np.zeros(5, np.int64))])
    shared = (np.zeros((5, 2), np.int64), np.zeros(5, np.int64))
    with pytest.raises(ValueError, match=r"out: expected buffers that do not overlap each other"):
        ops.ball_query_multi(np.zeros((4, 3), F32), np.zeros((5, 3), F32), [(1.0, 2), (2.0, 2)],
                             out=[shared, shared])


_NON_FINITE_CHECK = """
import numpy as np
from det6d_rt import _ext, ops
rng = np.random.default_rng(11)
xyz = (rng.random((1, 5000, 3)) * 20).astype(np.float32)
centers = xyz[:, ::9].copy()
bad_p = rng.choice(5000, 700, replace=False)
bad_c = rng.choice(centers.shape[1], 60, replace=False)
for vals in ([np.nan], [np.inf, -np.inf], [np.nan, np.inf]):
    x, c = xyz.copy(), centers.copy()
    x[0, bad_p, rng.integers(0, 3, 700)] = rng.choice(vals, 700)
    c[0, bad_c, rng.integers(0, 3, 60)] = rng.choice(vals, 60)
    # the same query with the non-finite points far away (never a hit) and the non-finite
    # centres far away on the other side (no hits)
    xf = np.where(np.isfinite(x).all(-1, keepdims=True), x, np.float32(3e38))
    cf = np.where(np.isfinite(c).all(-1, keepdims=True), c, np.float32(-3e38))
    for r_in, r_out, k in ((0.0, 1.5, 16), (0.5, 3.0, 64), (0.0, 1e30, 8)):
        got = _ext.ball_query(x, c, r_out, r_in, k)
        ref = ops.ball_query(xf, cf, r_out, k, min_radius=r_in)
        assert np.array_equal(got[0], ref[0]) and np.array_equal(got[1], ref[1]), (vals, r_out)
        assert not got[1][0, bad_c].any() and not got[0][0, bad_c].any()
    multi = _ext.ball_query_multi(x, c, [1.5, 3.0], [0.0, 0.5], [16, 64])
    assert np.array_equal(multi[1][0], _ext.ball_query(x, c, 3.0, 0.5, 64)[0])
    allbad = np.full((1, 300, 3), vals[0], np.float32)
    idx, cnt = _ext.ball_query(allbad, c, 2.0, 0.0, 4)
    assert not idx.any() and not cnt.any()
print("ok")
"""


@pytest.mark.parametrize("isa", ["native", "avx2", "portable"])
def test_non_finite_points_and_centres_are_never_hits(isa):
    # The private kernel (the runtime passes network vote centres, which may be NaN) never indexes
    # out of bounds: a NaN / Inf point is never a hit and a NaN / Inf centre has none, exactly as if
    # they were finite and out of reach. ops.ball_query itself refuses them (below).
    import os
    import subprocess
    import sys

    env = dict(os.environ)
    if isa != "native":
        env["DET6D_ISA"] = isa
    out = subprocess.run([sys.executable, "-c", _NON_FINITE_CHECK], env=env, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr[-2000:]


def test_num_neighbors_upper_bound():
    xyz = np.zeros((10, 3), F32)
    for k in (2**16 + 1, 2**62, 2**63, 2**64):
        with pytest.raises(ValueError, match=r"num_neighbors: expected an integer <= 65536, got"):
            ops.ball_query(xyz, xyz, 1.0, k)
        with pytest.raises(ValueError, match=r"balls\[0\] num_neighbors: expected an integer <= 65536"):
            ops.ball_query_multi(xyz, xyz, [(1.0, k)])
    with pytest.raises(ValueError, match=r"num_neighbors: expected an integer in \[1, 65536\], got"):
        _ext.ball_query(xyz[None], xyz[None], 1.0, 0.0, 2**62)
    assert ops.ball_query(xyz, xyz[:1], 1.0, 2**16)[0].shape == (1, 2**16)
    with pytest.raises(ValueError, match=r"centers: expected finite values, got nan at row \(0,\)"):
        ops.ball_query(xyz, np.full((1, 3), np.nan, F32), 1.0, 4)
