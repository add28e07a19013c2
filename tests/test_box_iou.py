"""Exact rotated BEV IoU and full-pose 3D IoU vs independent references (shapely, scipy half-space
intersection volume, Monte-Carlo) and geometric invariants."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import assert_close

from det6d_rt import ops

shapely = pytest.importorskip("shapely")
spatial = pytest.importorskip("scipy.spatial")
from scipy.optimize import linprog  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402


# ---------------------------------------------------------------- plain references (float64)

def ref_rotation(box):
    """R = Rx(rx) Ry(ry) Rz(rz), written out from the three elementary matrices."""
    rz, ry, rx = (list(box[6:9]) + [0.0, 0.0])[:3]
    cz, sz, cy, sy, cx, sx = np.cos(rz), np.sin(rz), np.cos(ry), np.sin(ry), np.cos(rx), np.sin(rx)
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return mx @ my @ mz


def ref_bev_polygon(box):
    c, s = np.cos(box[6]), np.sin(box[6])
    pts = []
    for lx, ly in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        lx, ly = lx * box[3] / 2, ly * box[4] / 2
        pts.append((box[0] + c * lx - s * ly, box[1] + s * lx + c * ly))
    return shapely.Polygon(pts)


def ref_iou_bev(a, b):
    if min(a[3], a[4], b[3], b[4]) <= 0:
        return 0.0
    pa, pb = ref_bev_polygon(a), ref_bev_polygon(b)
    inter = pa.intersection(pb).area
    return inter / (pa.area + pb.area - inter)


def halfspaces(box):
    r = ref_rotation(box)
    out = []
    for k in range(3):
        for sgn in (-1.0, 1.0):
            n = sgn * r[:, k]
            out.append(np.r_[n, -(n @ box[:3] + box[3 + k] / 2)])  # n·x - d <= 0
    return out


def ref_overlap_3d(a, b):
    """Volume of the intersection by scipy: Chebyshev centre (LP) + HalfspaceIntersection + hull."""
    hs = np.array(halfspaces(a) + halfspaces(b))
    A, d = hs[:, :3], -hs[:, 3]
    res = linprog(np.r_[0, 0, 0, -1.0], A_ub=np.c_[A, np.linalg.norm(A, axis=1)], b_ub=d,
                  bounds=[(None, None)] * 3 + [(0, None)])
    if res.status != 0 or res.x[3] < 1e-7:
        return 0.0
    hsi = spatial.HalfspaceIntersection(hs, res.x[:3])
    return spatial.ConvexHull(hsi.intersections).volume


def ref_iou_3d(a, b):
    inter = ref_overlap_3d(a, b)
    return inter / (np.prod(a[3:6]) + np.prod(b[3:6]) - inter)


def random_boxes(rng, n, spread=3.0, pose=True):
    b = np.c_[rng.uniform(-spread, spread, (n, 3)), rng.uniform(0.5, 4.0, (n, 3)),
              rng.uniform(-np.pi, np.pi, n)]
    if pose:
        b = np.c_[b, rng.uniform(-0.6, 0.6, (n, 2))]
    return b


# ---------------------------------------------------------------- against the references

def test_bev_matches_shapely(rng):
    a, b = random_boxes(rng, 30, 2.0, pose=False), random_boxes(rng, 25, 2.0, pose=False)
    got = ops.iou_bev(a, b)
    ref = np.array([[ref_iou_bev(x, y) for y in b] for x in a])
    assert (ref > 0).sum() > 200
    assert_close(got, ref, rtol=0, atol=1e-12, name="iou_bev")
    assert_close(ops.iou_bev_aligned(a[:25], b), np.diag(ref[:25]), rtol=0, atol=1e-12)


def test_bev_ignores_z_and_pitch(rng):
    a = random_boxes(rng, 10, 2.0)
    b = a.copy()
    b[:, 2] += 5.0
    b[:, 5] *= 3.0
    b[:, 7:] = rng.uniform(-1, 1, (10, 2))
    assert_close(ops.iou_bev(a, b), ops.iou_bev(a[:, :7], b[:, :7]), rtol=0, atol=0)


def test_3d_matches_halfspace_volume(rng):
    a, b = random_boxes(rng, 14, 1.5), random_boxes(rng, 12, 1.5)
    got = ops.iou_3d(a, b)
    ref = np.array([[ref_iou_3d(x, y) for y in b] for x in a])
    assert (ref > 0.05).sum() > 40
    assert_close(got, ref, rtol=0, atol=1e-9, name="iou_3d")
    assert_close(ops.iou_3d_aligned(a[:12], b), np.diag(ref[:12]), rtol=0, atol=1e-9)


def test_3d_matches_monte_carlo():
    rng = np.random.default_rng(7)
    a = np.array([0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.3, -0.25, 0.15])
    b = np.array([0.8, 0.4, 0.2, 3.5, 1.8, 1.6, -0.4, 0.2, -0.3])
    # Uniform samples in a's local box, mapped to the world; fraction inside b → overlap volume.
    n = 400_000
    local = (rng.random((n, 3)) - 0.5) * a[3:6]
    world = local @ ref_rotation(a).T + a[:3]
    in_b = np.all(np.abs((world - b[:3]) @ ref_rotation(b)) <= b[3:6] / 2, axis=1)
    frac = in_b.mean()
    inter = frac * np.prod(a[3:6])
    sigma = np.sqrt(frac * (1 - frac) / n) * np.prod(a[3:6])
    got_inter = ops.iou_3d(a[None], b[None])[0, 0]
    va, vb = np.prod(a[3:6]), np.prod(b[3:6])
    got_overlap = got_inter * (va + vb) / (1 + got_inter)
    assert 0.2 * va < inter < 0.9 * va
    assert abs(got_overlap - inter) < 4 * sigma, (got_overlap, inter, sigma)


def test_3d_upright_is_bev_times_height(rng):
    a, b = random_boxes(rng, 20, 2.0, pose=False), random_boxes(rng, 20, 2.0, pose=False)
    bev = np.array([[ref_bev_polygon(x).intersection(ref_bev_polygon(y)).area for y in b] for x in a])
    za0, za1 = a[:, 2] - a[:, 5] / 2, a[:, 2] + a[:, 5] / 2
    zb0, zb1 = b[:, 2] - b[:, 5] / 2, b[:, 2] + b[:, 5] / 2
    h = np.clip(np.minimum(za1[:, None], zb1[None]) - np.maximum(za0[:, None], zb0[None]), 0, None)
    inter = bev * h
    ref = inter / (np.prod(a[:, 3:6], 1)[:, None] + np.prod(b[:, 3:6], 1)[None] - inter)
    assert_close(ops.iou_3d(a, b), ref, rtol=0, atol=1e-12, name="upright 7-col")
    a9, b9 = np.c_[a, np.zeros((20, 2))], np.c_[b, np.zeros((20, 2))]
    assert_close(ops.iou_3d(a9, b9), ref, rtol=0, atol=1e-12, name="upright 9-col")
    # A pitch of 1e-13 takes the general polyhedron path: same numbers to clipping accuracy.
    a9[:, 7] = 1e-13
    assert_close(ops.iou_3d(a9, b9), ref, rtol=0, atol=1e-8, name="polyhedron path")


# ---------------------------------------------------------------- invariants

def test_symmetry_and_self_iou(rng):
    a = random_boxes(rng, 40, 3.0)
    for fn in (ops.iou_bev, ops.iou_3d):
        m = fn(a, a)
        assert np.array_equal(m, m.T), fn.__name__ + " symmetry (bit for bit: a fixed clipping order)"
        assert_close(np.diag(m), np.ones(40), rtol=0, atol=1e-12, name=fn.__name__ + " self")
        assert np.all((m >= 0) & (m <= 1))


def test_identical_boxes_any_pose_is_one():
    # Coincident faces are the hard case of polyhedron clipping (kPlaneRelEps).
    rng = np.random.default_rng(3)
    b = random_boxes(rng, 200, 50.0)
    b[:100, 7:] = rng.choice([0.0, np.pi / 2, -np.pi / 2, 1e-12, 0.3], (100, 2))
    assert_close(ops.iou_3d_aligned(b, b), np.ones(200), rtol=0, atol=1e-9)


def test_translation_and_common_rotation_invariance(rng):
    a, b = random_boxes(rng, 12, 1.5), random_boxes(rng, 12, 1.5)
    base = ops.iou_3d(a, b)
    shift = np.array([123.4, -56.7, 8.9])
    a2, b2 = a.copy(), b.copy()
    a2[:, :3] += shift
    b2[:, :3] += shift
    assert_close(ops.iou_3d(a2, b2), base, rtol=0, atol=1e-9, name="translation")
    q = Rotation.from_euler("zyx", [0.7, -0.4, 1.1]).as_matrix()

    def rotate(x):
        y = x.copy()
        y[:, :3] = x[:, :3] @ q.T
        y[:, 6:9] = ops.matrix_to_euler(q[None] @ ops.rotation_matrices(x))
        return y

    assert_close(ops.iou_3d(rotate(a), rotate(b)), base, rtol=0, atol=1e-9, name="rotation")
    # BEV: a common yaw about the origin.
    a7, b7 = a[:, :7].copy(), b[:, :7].copy()
    bev = ops.iou_bev(a7, b7)
    t = 0.9
    c, s = np.cos(t), np.sin(t)
    for x in (a7, b7):
        x[:, :2] = x[:, :2] @ np.array([[c, -s], [s, c]]).T
        x[:, 6] += t
    assert_close(ops.iou_bev(a7, b7), bev, rtol=0, atol=1e-9, name="bev rotation")


def test_yaw_plus_pi(rng):
    a, b = random_boxes(rng, 15, 1.5), random_boxes(rng, 15, 1.5)
    a2 = a.copy()
    a2[:, 6] += np.pi
    # Rz(π) is applied in the box's own frame first, so the box is the same set for any pitch/roll.
    assert_close(ops.iou_bev(a2, b), ops.iou_bev(a, b), rtol=0, atol=1e-9)
    assert_close(ops.iou_3d(a2, b), ops.iou_3d(a, b), rtol=0, atol=1e-9)


def test_nested_touching_and_disjoint():
    big = np.array([0, 0, 0, 4, 4, 4, 0.3, 0.2, -0.1])
    small = big.copy()
    small[3:6] = [1, 2, 1]
    assert ops.iou_3d(big[None], small[None])[0, 0] == pytest.approx(2 / 64, abs=1e-12)
    a = np.array([[0, 0, 0, 2, 2, 2, 0.0], [0, 0, 2, 2, 2, 2, 0.0], [2, 0, 0, 2, 2, 2, 0.0]])
    assert ops.iou_3d(a[:1], a[1:]).tolist() == [[0.0, 0.0]]  # face-to-face contact
    assert ops.iou_bev(a[:1], a[2:]).tolist() == [[0.0]]
    tilted = np.c_[a, np.full((3, 2), 0.2)]
    tilted[1, :3] = ops.rotation_matrices(tilted[:1])[0] @ [0, 0, 2]  # stacked along its own up
    assert ops.iou_3d(tilted[:1], tilted[1:2])[0, 0] == pytest.approx(0.0, abs=1e-9)
    far = np.array([[100.0, 0, 0, 2, 2, 2, 0, 0.3, 0.3]])
    assert ops.iou_3d(tilted[:1], far).tolist() == [[0.0]]


def test_common_ground_plane(rng):
    # Cars on one slope: same pitch, roll and bottom plane — coplanar bottom faces.
    n = 8
    b = np.c_[rng.uniform(-2, 2, (n, 2)), np.zeros(n), np.full((n, 3), [4.0, 1.8, 1.5]),
              rng.uniform(-np.pi, np.pi, n), np.full(n, -0.3), np.full(n, 0.1)]
    up = ops.rotation_matrices(b)[:, :, 2]
    b[:, :3] += up * 0.75  # bottom faces on the plane through the origin
    got = ops.iou_3d(b, b)
    ref = np.array([[ref_iou_3d(x, y) for y in b] for x in b])
    assert_close(got, ref, rtol=0, atol=1e-9)


# ---------------------------------------------------------------- bad input, degenerate, empty

def test_degenerate_dims_give_zero():
    a = np.array([[0, 0, 0, 2, 2, 2, 0.1, 0.2, 0.3]] * 4, dtype=np.float64)
    a[1, 3] = 0.0
    a[2, 4] = -1.0
    a[3, 5] = 0.0  # zero height: still a BEV rectangle
    bev, iou3 = ops.iou_bev(a, a), ops.iou_3d(a, a)
    assert not np.isnan(bev).any() and not np.isnan(iou3).any()
    assert bev[1].tolist() == [0.0] * 4 and bev[:, 2].tolist() == [0.0] * 4
    assert bev[3, 3] == pytest.approx(1.0) and bev[0, 3] == pytest.approx(1.0)
    assert iou3[3].tolist() == [0.0] * 4 and iou3[1:, 1:].max() == 0.0


@pytest.mark.parametrize("fn", [ops.iou_bev, ops.iou_3d, ops.iou_bev_aligned, ops.iou_3d_aligned])
def test_bad_input(fn):
    good = np.zeros((5, 9))
    good[:, 3:6] = 1.0
    bad = good.copy()
    bad[3, 6] = np.nan
    with pytest.raises(ValueError, match=r"boxes_b: expected finite values.*row \(3,\)"):
        fn(good, bad)
    with pytest.raises(ValueError, match=r"boxes_a: expected finite values.*row \(2,\)"):
        bad2 = good.copy()
        bad2[2, 0] = np.inf
        fn(bad2, good)
    with pytest.raises(ValueError, match=r"boxes_a: expected shape \(N, 7\) or \(N, 9\), got \(5, 8\)"):
        fn(np.zeros((5, 8)), good)
    with pytest.raises(ValueError, match=r"got \(9,\)"):
        fn(good, good[0])


def test_aligned_length_mismatch():
    with pytest.raises(ValueError, match=r"boxes_b: expected 3 rows"):
        ops.iou_3d_aligned(np.ones((3, 7)), np.ones((2, 7)))


def test_empty_inputs():
    e7, one = np.zeros((0, 7)), np.ones((1, 9))
    assert ops.iou_bev(e7, one).shape == (0, 1)
    assert ops.iou_3d(one, e7).shape == (1, 0)
    assert ops.iou_3d(e7, e7).shape == (0, 0)
    assert ops.iou_bev_aligned(e7, np.zeros((0, 9))).shape == (0,)
    assert ops.iou_3d_aligned(e7, e7).dtype == np.float64


def test_float32_and_threads(rng):
    a, b = random_boxes(rng, 64, 3.0), random_boxes(rng, 48, 3.0)
    one = ops.iou_3d(a, b)
    old = ops.get_num_threads()
    try:
        ops.set_num_threads(2)
        assert np.array_equal(ops.iou_3d(a, b), one)
    finally:
        ops.set_num_threads(old)
    assert_close(ops.iou_bev(a.astype(np.float32), b), ops.iou_bev(a.astype(np.float32).astype(np.float64), b),
                 rtol=0, atol=0)


def test_shared_faces_any_pose():
    # b2 extends b along its own x by 0.5 m: 5 of its faces lie in b's face planes, and the IoU is
    # dx / (dx + 0.5) < 1, so an over-counted coplanar face cannot hide behind the clamp to 1.
    rng = np.random.default_rng(11)
    b = random_boxes(rng, 300, 40.0)
    b[:60, 7:] = 0.0
    b[60:120, 7] = 1e-12
    b2 = b.copy()
    b2[:, 3] += 0.5
    b2[:, :3] += ops.rotation_matrices(b)[:, :, 0] * 0.25
    want = b[:, 3] / (b[:, 3] + 0.5)
    assert_close(ops.iou_3d_aligned(b, b2), want, rtol=0, atol=1e-9, name="iou_3d shared faces")
    assert_close(ops.iou_3d_aligned(b2, b), want, rtol=0, atol=1e-9, name="iou_3d shared faces (swapped)")
    # In BEV the same holds for the upright rows (a pitched box's x axis leaves the ground plane).
    assert_close(ops.iou_bev_aligned(b[:60], b2[:60]), want[:60], rtol=0, atol=1e-9, name="iou_bev shared edges")


def test_near_degenerate_configurations(rng):
    # Copies of boxes nudged by 0 … 1e-6 m / rad, snapped angles, mixed 7/9 columns: no error, no NaN,
    # IoU in [0, 1], symmetric, and close to the scipy volume where that is well conditioned.
    base = random_boxes(rng, 40, 2.0)
    base[::3, 7:] = 0.0
    base[1::3, 6:] = np.round(base[1::3, 6:] / (np.pi / 2)) * (np.pi / 2)
    nudged = []
    for scale in (0.0, 1e-15, 1e-12, 1e-9, 1e-6):
        x = base + rng.normal(0, scale, base.shape) * (rng.random(base.shape) < 0.3)
        nudged.append(x)
    allb = np.concatenate(nudged)
    m = ops.iou_3d(allb, allb)
    assert np.isfinite(m).all() and m.min() >= 0 and m.max() <= 1
    assert np.array_equal(m, m.T)
    same = np.tile(np.eye(40, dtype=bool), (5, 5))
    assert m[same].min() > 1 - 1e-5  # a box and its nudged copies
    pick = rng.choice(len(allb), (25, 2))
    for i, j in pick:
        assert m[i, j] == pytest.approx(ref_iou_3d(allb[i], allb[j]), abs=1e-6)


@pytest.mark.slow
def test_3d_exhaustive_vs_halfspace_volume():
    # Nightly: 3000 pairs over several regimes (general, snapped right angles, shared planes, thin).
    rng = np.random.default_rng(2024)
    worst = 0.0
    for regime in range(6):
        a, b = random_boxes(rng, 500, 1.5), random_boxes(rng, 500, 1.5)
        if regime == 1:
            a[:, 6:] = np.round(a[:, 6:] / (np.pi / 2)) * (np.pi / 2)
            b[:, 6:] = np.round(b[:, 6:] / (np.pi / 2)) * (np.pi / 2)
        elif regime == 2:
            b[:, 6:] = a[:, 6:]
            b[:, 2] = a[:, 2] + (b[:, 5] - a[:, 5]) / 2
        elif regime == 3:
            a[:, 3 + rng.integers(0, 3, 500)] = 0.02
        elif regime == 4:
            a[:, 7:] = 0.0
            b[:, 7:] = 1e-10
        got = ops.iou_3d_aligned(a, b)
        ref = np.array([ref_iou_3d(x, y) for x, y in zip(a, b)])
        worst = max(worst, float(np.abs(got - ref).max()))
    assert worst < 1e-7, worst


@pytest.mark.parametrize("name", ["iou_bev", "iou_3d", "iou_bev_aligned", "iou_3d_aligned"])
def test_private_iou_refuses_non_finite_boxes(name):
    from det6d_rt import _ext

    good = np.array([[0, 0, 0, 2, 2, 2, 0.3, 0.1, 0.0]] * 4)
    for side in ("boxes_a", "boxes_b"):
        a, b = good.copy(), good.copy()
        (a if side == "boxes_a" else b)[2, 4] = np.nan
        with pytest.raises(ValueError, match=side + r": expected finite values, got nan at row \(2,\)"):
            getattr(_ext, name)(a, b)
    assert np.allclose(getattr(_ext, name)(good, good), 1.0)
