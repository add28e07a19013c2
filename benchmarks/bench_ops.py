"""Benchmarks of the C++ point ops against CPU peers, on case A's real KITTI frame (16384 points).

Every section checks that our results equal the reference before timing, times the peers in the
same run on the same input, and returns table rows (median ms, ratios). Run:

    PYTHONPATH=python taskset -c 1 python benchmarks/bench_ops.py [--sections fps ball_query grouping mlp dense crop] [--quick]

(`taskset` pins the single-thread rows to one core; multi-thread rows are skipped when only one
core is available; `DET6D_ISA=avx2` or `=portable` times the AVX2 / portable kernels (8 / 4 FPS
lanes, ball query, MLP) on a wider machine.)
Machines here are shared and noisy: read medians and ratios, not absolute
numbers. The JSON goes to benchmarks/results/bench_ops.json.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import SHARED, kitti_frame, print_table, timeit, write_json  # noqa: E402

from det6d_rt import _ext, ops, reference  # noqa: E402

CASE_A = SHARED / "reference" / "official_de6d" / "case_a"
F32 = np.float32


def _fallback_points() -> np.ndarray:
    """DESIGN §6 on harness.kitti_frame: crop x to [0, 70.4], |y| <= 40; keep far points; sample."""
    pts = kitti_frame("000000")
    pts = pts[(pts[:, 0] >= 0) & (pts[:, 0] <= 70.4) & (np.abs(pts[:, 1]) <= 40)]
    far = np.linalg.norm(pts[:, :3], axis=1) >= 40
    near_idx = np.flatnonzero(~far)
    rng = np.random.default_rng(1)
    pick = rng.choice(near_idx, 16384 - int(far.sum()), replace=False)
    return pts[np.sort(np.concatenate([pick, np.flatnonzero(far)]))]


def make_context(quick: bool = False) -> Dict:
    """Input cloud and layer inputs: case A's points and its official SA outputs when present."""
    path = CASE_A / "input_points.npy"
    points = np.load(path) if path.is_file() else _fallback_points()
    ctx: Dict = {
        "points": points,
        "source": "case_a/input_points.npy" if path.is_file() else "kitti 000000 cropped + sampled",
        "quick": quick,
        "repeats": 5 if quick else 30,
    }
    inter = CASE_A / "intermediates.npz"
    if inter.is_file():
        with np.load(inter) as z:
            ctx["case_a"] = {k: z[k] for k in z.files}
    return ctx


def _with_threads(n: int, fn):
    old = ops.get_num_threads()
    ops.set_num_threads(n)
    try:
        return fn()
    finally:
        ops.set_num_threads(old)


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


# --- FPS --------------------------------------------------------------------------------------


def _open3d_fps(xyz: np.ndarray, m: int):
    """open3d's FPS returns a point cloud; map its points back to indices (it starts at index 0)."""
    try:
        import open3d as o3d
    except (ImportError, OSError):
        return None
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))

    def run():
        return pc.farthest_point_down_sample(m)

    def indices(res) -> np.ndarray:
        where: Dict[tuple, List[int]] = {}
        for i, p in enumerate(map(tuple, xyz.astype(np.float64))):
            where.setdefault(p, []).append(i)
        out = [where[tuple(p)].pop(0) for p in np.asarray(res.points)]
        return np.asarray(out, np.int64)

    return run, indices


def _fpsample_fns(xyz: np.ndarray, m: int):
    try:
        import fpsample
    except ImportError:
        return []
    return [
        ("fpsample fps_sampling (exact)", lambda: fpsample.fps_sampling(xyz, m, start_idx=0)),
        ("fpsample bucket_fps_kdline h=5 (inexact)",
         lambda: fpsample.bucket_fps_kdline_sampling(xyz, m, h=5, start_idx=0)),
    ]


def _compare(picks: np.ndarray, want: np.ndarray, ordered: bool) -> str:
    """'yes' when the picks equal the reference (as a sequence, or as a set for unordered peers)."""
    picks = np.asarray(picks, np.int64)
    if ordered and np.array_equal(picks, want):
        return "yes"
    same = len(np.intersect1d(picks, want))
    if not ordered and same == len(want) == len(picks):
        return "yes (as set)"
    return f"no ({len(want) - same} of {len(want)} differ)"


def _fps_case(rows, name, xyz, m, reps, want, peers: bool, official: Optional[np.ndarray] = None):
    """Our D-FPS (1 thread) and, if `peers`, open3d and fpsample on the same cloud."""
    ours = ops.furthest_point_sample(xyz, m)
    assert np.array_equal(ours, want), f"{name}: D-FPS differs from the reference"
    if official is not None:
        assert np.array_equal(ours, official), f"{name}: D-FPS differs from the official tensor"
    t = _with_threads(1, lambda: timeit(lambda: ops.furthest_point_sample(xyz, m), repeats=reps))
    base = t["median_ms"]
    rows.append(dict(section="fps", case=name, impl="det6d_rt D-FPS", threads=1, ms=base,
                     min_ms=t["min_ms"], p90_ms=t["p90_ms"], x_ours=1.0, equal="yes"))
    if not peers:
        return base
    o3d = _open3d_fps(xyz, m)
    if o3d is not None:
        run, to_idx = o3d
        eq = _compare(to_idx(run()), want, ordered=False)
        t = timeit(run, repeats=max(3, reps // 4))
        rows.append(dict(section="fps", case=name, impl="open3d farthest_point_down_sample",
                         threads=1, ms=t["median_ms"], min_ms=t["min_ms"], p90_ms=t["p90_ms"],
                         x_ours=t["median_ms"] / base, equal=eq))
    for label, fn in _fpsample_fns(xyz, m):
        eq = _compare(fn(), want, ordered=True)
        t = timeit(fn, repeats=max(3, reps // 4))
        rows.append(dict(section="fps", case=name, impl=label, threads=1, ms=t["median_ms"],
                         min_ms=t["min_ms"], p90_ms=t["p90_ms"], x_ours=t["median_ms"] / base,
                         equal=eq))
    return base


def section_fps(ctx) -> List[Dict]:
    reps = ctx["repeats"]
    rows: List[Dict] = []
    xyz = np.ascontiguousarray(ctx["points"][:, :3], dtype=F32)
    ca = ctx.get("case_a")

    # SA1: D-FPS 16384 -> 4096 (the headline: <= 8 ms, >= 8x open3d). The reference is checked once.
    want = reference.furthest_point_sample(xyz, 4096)
    official = ca["sa0_sample0_dfps_local_idx"][0].astype(np.int64) if ca is not None else None
    _fps_case(rows, "D-FPS 16384->4096", xyz, 4096, reps, want, peers=True, official=official)

    # SA2 inputs: the official SA1 output and S-FPS weights, or our own stand-ins.
    if ca is not None:
        sa0 = ca["sa0_xyz"][0]
        w = ca["sa1_sample0_sfps_weights"][0]
        sa1 = ca["sa1_xyz"][0]
        w2 = ca["sa2_sample0_sfps_weights"][0]
    else:
        sa0 = xyz[want]
        w = (1 / (1 + np.exp(-np.random.default_rng(0).normal(0, 2, 4096)))).astype(F32)
        sa1 = sa0[:1024]
        w2 = w[:512]
    d_want = reference.furthest_point_sample(sa0, 512)
    d_ms = _fps_case(rows, "D-FPS 4096->512", sa0, 512, reps, d_want, peers=True)

    s_want = reference.weighted_furthest_point_sample(sa0, w, 512)
    s = ops.weighted_furthest_point_sample(sa0, w, 512)
    assert np.array_equal(s, s_want), "S-FPS 4096->512 differs from the reference"
    if ca is not None:
        assert np.array_equal(s, ca["sa1_sample0_sfps_local_idx"][0]), "S-FPS differs from case A"
    t = _with_threads(
        1, lambda: timeit(lambda: ops.weighted_furthest_point_sample(sa0, w, 512), repeats=reps)
    )
    rows.append(dict(section="fps", case="S-FPS 4096->512", impl="det6d_rt S-FPS", threads=1,
                     ms=t["median_ms"], min_ms=t["min_ms"], p90_ms=t["p90_ms"], x_ours=1.0,
                     equal="yes",
                     note=f"S/D at this size = {t['median_ms'] / d_ms:.2f} (target <= 1.5)"))

    # SA3: S-FPS on [0, 512) and D-FPS on [512, 1024) of the SA2 output; also 1024 -> 256 whole.
    _fps_case(rows, "D-FPS 1024->256", sa1, 256, reps, reference.furthest_point_sample(sa1, 256),
              peers=True)
    sa1_hi = np.ascontiguousarray(sa1[512:])
    _fps_case(rows, "D-FPS 512->256 (slice [512,1024))", sa1_hi, 256, reps,
              reference.furthest_point_sample(sa1_hi, 256), peers=False)
    sa1_lo = np.ascontiguousarray(sa1[:512])
    s_want = reference.weighted_furthest_point_sample(sa1_lo, w2, 256)
    assert np.array_equal(ops.weighted_furthest_point_sample(sa1_lo, w2, 256), s_want)
    t = _with_threads(1, lambda: timeit(lambda: ops.weighted_furthest_point_sample(sa1_lo, w2, 256),
                                        repeats=reps))
    rows.append(dict(section="fps", case="S-FPS 512->256", impl="det6d_rt S-FPS", threads=1,
                     ms=t["median_ms"], min_ms=t["min_ms"], p90_ms=t["p90_ms"], x_ours=1.0,
                     equal="yes"))

    # F-FPS (not in the Det6D config; plain O(N·M·C) loop): 4096 -> 512 with 64 feature channels.
    feats = np.random.default_rng(0).normal(size=(4096, 64)).astype(F32)
    f_want = reference.feature_furthest_point_sample(sa0, feats, 512)
    assert np.array_equal(ops.feature_furthest_point_sample(sa0, feats, 512), f_want)
    t = _with_threads(1, lambda: timeit(lambda: ops.feature_furthest_point_sample(sa0, feats, 512),
                                        repeats=max(5, reps // 3)))
    rows.append(dict(section="fps", case="F-FPS 4096->512 C=64", impl="det6d_rt F-FPS", threads=1,
                     ms=t["median_ms"], min_ms=t["min_ms"], p90_ms=t["p90_ms"], x_ours=1.0,
                     equal="yes"))

    # A batch of 2 frames: clouds run in parallel over the op thread budget.
    batch = np.stack([xyz, xyz[::-1] + F32(1.0)])
    one = ops.furthest_point_sample(batch, 4096)
    assert np.array_equal(one[0], want)
    for threads in (1, 2):
        if threads > _cores():
            rows.append(dict(section="fps", case="D-FPS 2x16384->4096 batch", impl="det6d_rt D-FPS",
                             threads=threads, note="skipped: one core available"))
            continue
        def run():
            return ops.furthest_point_sample(batch, 4096)

        assert np.array_equal(_with_threads(threads, run), one)
        t = _with_threads(threads, lambda: timeit(run, repeats=reps))
        rows.append(dict(section="fps", case="D-FPS 2x16384->4096 batch", impl="det6d_rt D-FPS",
                         threads=threads, ms=t["median_ms"], min_ms=t["min_ms"],
                         p90_ms=t["p90_ms"], equal="yes"))
    return rows


# --- ball query -------------------------------------------------------------------------------


def _scipy_first_k(xyz: np.ndarray, centers: np.ndarray, radius: float, k: int, workers: int):
    """scipy peer with the official semantics: sorted hit lists, first K, cyclic padding."""
    from scipy.spatial import cKDTree

    tree = cKDTree(xyz)
    lists = tree.query_ball_point(centers, radius, return_sorted=True, workers=workers)
    idx = np.zeros((len(centers), k), np.int64)
    cnt = np.zeros(len(centers), np.int64)
    for i, hits in enumerate(lists):
        if hits:
            h = hits[:k]
            cnt[i] = len(h)
            idx[i] = np.resize(h, k)
    return idx, cnt


def _layer_inputs(ctx) -> List[Dict]:
    pts = np.ascontiguousarray(ctx["points"][:, :3])
    ca = ctx.get("case_a")
    if ca is not None:
        sa0, sa1, sa2, votes = ca["sa0_xyz"][0], ca["sa1_xyz"][0], ca["sa2_xyz"][0], ca["vote_xyz"][0]
    else:  # no official tensors: D-FPS picks of our own stand in for the layer outputs
        sa0 = pts[ops.furthest_point_sample(pts, 4096)] if hasattr(ops, "furthest_point_sample") else pts[::4]
        sa1, sa2, votes = sa0[::4], sa0[::8], sa0[::16]
    layers = []
    for name, src, ctr, shells, tag in [
        ("SA1", pts, sa0, [(0.0, 0.2, 32), (0.2, 0.4, 32), (0.4, 0.8, 64)], "sa0"),
        ("SA2", sa0, sa1, [(0.0, 0.4, 32), (0.4, 0.8, 32), (0.8, 1.6, 64)], "sa1"),
        ("SA3", sa1, sa2, [(0.0, 1.6, 32), (1.6, 3.2, 32), (3.2, 4.8, 64)], "sa2"),
        ("head", sa2, votes, [(0.0, 4.8, 48), (0.0, 6.4, 64)], "head_sa"),
    ]:
        for s, (r_in, r_out, k) in enumerate(shells):
            official = None
            if ca is not None:
                official = (ca[f"{tag}_scale{s}_idx"][0], ca[f"{tag}_scale{s}_idx_cnt"][0])
            layers.append(dict(layer=f"{name} [{r_in:g},{r_out:g}) k{k}", xyz=src, centers=ctr,
                               r_in=r_in, r_out=r_out, k=k, official=official))
    return layers


def _check_equal(ours, expected, what: str) -> None:
    if not (np.array_equal(ours[0], expected[0]) and np.array_equal(ours[1], expected[1])):
        raise SystemExit(f"{what}: our ball_query differs from the reference; not timing it")


def section_ball_query(ctx) -> List[Dict]:
    rows = []
    reps = ctx["repeats"]
    # The headline size: 4096 centres over 16384 points, r = 0.8, K = 32, vs scipy in the same run.
    pts = np.ascontiguousarray(ctx["points"][:, :3])
    head = _layer_inputs(ctx)[0]["centers"]
    ours = ops.ball_query(pts, head, 0.8, 32)
    _check_equal(ours, reference.ball_query(pts, head, 0.8, 32), "r=0.8 k=32")
    peer = _scipy_first_k(pts, head, 0.8, 32, 1)
    peer_equal = bool(np.array_equal(peer[0], ours[0]) and np.array_equal(peer[1], ours[1]))
    for threads in (1, 2):
        t = _with_threads(threads, lambda: timeit(lambda: ops.ball_query(pts, head, 0.8, 32), repeats=reps))
        p = timeit(lambda: _scipy_first_k(pts, head, 0.8, 32, threads), repeats=max(5, reps // 3))
        rows.append(dict(section="ball_query", case="4096c/16384p r0.8 k32", threads=threads,
                         ms=t["median_ms"], p90_ms=t["p90_ms"], peer="scipy cKDTree first-K",
                         peer_ms=p["median_ms"], speedup=p["median_ms"] / t["median_ms"],
                         peer_equal=peer_equal))
    # Each layer's balls in one ball_query_multi pass vs one ball_query call per ball.
    by_layer: Dict[str, List[Dict]] = {}
    for lay in _layer_inputs(ctx):
        by_layer.setdefault(lay["layer"].split()[0], []).append(lay)
    for name, lays in by_layer.items():
        xyz, centers = lays[0]["xyz"], lays[0]["centers"]
        balls = [(lay["r_out"], lay["k"], lay["r_in"]) for lay in lays]
        fused = ops.ball_query_multi(xyz, centers, balls)
        for lay, got in zip(lays, fused):
            expected = lay["official"] or reference.ball_query(xyz, centers, lay["r_out"], lay["k"],
                                                               lay["r_in"])
            _check_equal(got, expected, f"ball_query_multi {lay['layer']}")
        separate = lambda: [ops.ball_query(xyz, centers, r, k, ri) for r, k, ri in balls]  # noqa: E731
        bufs = [(np.empty_like(i), np.empty_like(c)) for i, c in fused]
        for threads in (1, 2):
            tw = _with_threads(threads, lambda: timeit(
                lambda: ops.ball_query_multi(xyz, centers, balls, out=bufs), repeats=reps))
            tf = _with_threads(threads, lambda: timeit(
                lambda: ops.ball_query_multi(xyz, centers, balls), repeats=reps))
            ts = _with_threads(threads, lambda: timeit(separate, repeats=reps))
            rows.append(dict(section="ball_query", case=f"{name} all {len(balls)} balls, multi out=",
                             threads=threads, ms=tw["median_ms"], p90_ms=tw["p90_ms"],
                             fresh_ms=tf["median_ms"], peer="separate ball_query calls",
                             peer_ms=ts["median_ms"], speedup=ts["median_ms"] / tw["median_ms"]))
    # Every Det6D shell / ball size, checked against the official tensors (or the reference).
    for lay in _layer_inputs(ctx):
        fn = lambda lay=lay: ops.ball_query(lay["xyz"], lay["centers"], lay["r_out"], lay["k"], lay["r_in"])
        got = fn()
        expected = lay["official"] or reference.ball_query(lay["xyz"], lay["centers"], lay["r_out"],
                                                           lay["k"], lay["r_in"])
        _check_equal(got, expected, lay["layer"])
        for threads in (1, 2):
            t = _with_threads(threads, lambda: timeit(fn, repeats=reps))
            rows.append(dict(section="ball_query", case=lay["layer"], threads=threads,
                             ms=t["median_ms"], p90_ms=t["p90_ms"],
                             mean_cnt=float(got[1].mean())))
    return rows


# --- grouping ---------------------------------------------------------------------------------


def _copy_gbs(nbytes: int, repeats: int) -> float:
    """GB/s (read + write) of a numpy copy of `nbytes` between warm buffers: the same-size yardstick."""
    a = np.ones(max(nbytes // 4, 1), F32)
    b = np.empty_like(a)
    t = timeit(lambda: np.copyto(b, a), repeats=repeats)
    return 2 * a.nbytes / (t["median_ms"] * 1e-3) / 1e9


def section_grouping(ctx) -> List[Dict]:
    """Ragged / hoisted gathers and segment max at three Det6D sizes, with warm output buffers
    (``out=``, as a runtime reuses them) and with fresh ones (page faults included)."""
    reps = ctx["repeats"]
    rng = np.random.default_rng(0)
    rows = []
    layers = {lay["layer"]: lay for lay in _layer_inputs(ctx)}
    cases = [  # (layer, feature channels of the source points, hoisted first-layer width)
        ("SA1 [0.4,0.8) k64", 1, 64),
        ("SA2 [0.8,1.6) k64", 64, 128),
        ("head [0,6.4) k64", 256, 256),
    ]
    for name, c, width in cases:
        lay = layers[name]
        xyz, centers, k = lay["xyz"], lay["centers"], lay["k"]
        idx, cnt = ops.ball_query(xyz, centers, lay["r_out"], k, lay["r_in"])
        feats = rng.normal(size=(len(xyz), c)).astype(F32)
        pt = rng.normal(size=(len(xyz), width)).astype(F32)
        ct = rng.normal(size=(len(centers), width)).astype(F32)
        grp, off = ops.group_points_ragged(xyz, feats, centers, idx, cnt)
        ref_rows, ref_off = reference.group_points_ragged(xyz, feats, centers, idx, cnt)
        if not (np.array_equal(grp, ref_rows) and np.array_equal(off, ref_off)):
            raise SystemExit(f"{name}: group_points_ragged differs from the reference")
        h, hoff = ops.group_ragged_hoisted(pt, ct, idx, cnt)
        if not np.array_equal(h, reference.group_ragged_hoisted(pt, ct, idx, cnt)[0]):
            raise SystemExit(f"{name}: group_ragged_hoisted differs from the reference")
        seg = ops.segment_max(h, hoff)
        if not np.array_equal(seg, reference.segment_max(h, hoff)):
            raise SystemExit(f"{name}: segment_max differs from the reference")
        t_rows, m = int(off[-1]), len(centers)
        gbuf, hbuf, sbuf = np.empty_like(grp), np.empty_like(h), np.empty_like(seg)
        # Bytes that must move: source rows read + output rows written (+ indices), per op.
        jobs = [
            ("group_points_ragged", c, t_rows * (3 + c) * 8 + t_rows * 8,
             lambda: ops.group_points_ragged(xyz, feats, centers, idx, cnt),
             lambda: ops.group_points_ragged(xyz, feats, centers, idx, cnt, out=gbuf)),
            ("group_ragged_hoisted", width, t_rows * width * 8 + t_rows * 8,
             lambda: ops.group_ragged_hoisted(pt, ct, idx, cnt),
             lambda: ops.group_ragged_hoisted(pt, ct, idx, cnt, out=hbuf)),
            ("segment_max", width, t_rows * width * 4 + m * width * 4,
             lambda: ops.segment_max(h, hoff),
             lambda: ops.segment_max(h, hoff, out=sbuf)),
            ("hoisted + segment_max", width, t_rows * width * 12 + t_rows * 8,
             lambda: ops.segment_max(*ops.group_ragged_hoisted(pt, ct, idx, cnt)),
             lambda: ops.segment_max(ops.group_ragged_hoisted(pt, ct, idx, cnt, out=hbuf)[0], hoff, out=sbuf)),
        ]
        for op_name, ch, nbytes, fresh, warm in jobs:
            copy = _copy_gbs(nbytes, max(5, reps // 3))
            for threads in (1, 2):
                tw = _with_threads(threads, lambda: timeit(warm, repeats=reps))
                tf = _with_threads(threads, lambda: timeit(fresh, repeats=reps))
                gbs = nbytes / (tw["median_ms"] * 1e-3) / 1e9
                rows.append(dict(section="grouping", case=f"{op_name} {name} C={ch}", threads=threads,
                                 ms=tw["median_ms"], p90_ms=tw["p90_ms"], fresh_ms=tf["median_ms"],
                                 T=t_rows, gb_s=gbs, copy_gb_s=copy, of_copy=gbs / copy))
        padded = timeit(lambda: ops.group_points(xyz, feats, centers, idx), repeats=reps)
        rows.append(dict(section="grouping", case=f"group_points (padded) {name} C={c}", threads=1,
                         ms=padded["median_ms"], p90_ms=padded["p90_ms"], T=m * k))
        # The numpy way of the hoisted gather, as a same-run baseline.
        flat = np.concatenate([idx[i, : cnt[i]] for i in range(m)])
        segs = np.repeat(np.arange(m), cnt)
        t = timeit(lambda: pt[flat] - ct[segs], repeats=max(5, reps // 3))
        rows.append(dict(section="grouping", case=f"numpy pt[flat] - ct[seg] {name} C={width}", threads=1,
                         ms=t["median_ms"], T=t_rows))
    return rows


# Per-neighbour MLP scales of the default config (widths after the hoisted first layer), with group
# sizes like those of a KITTI frame: (name, centres, points, K, hit fraction, widths).
_MLP_CASES = [
    ("SA1 s2 32->32->64", 4096, 16384, 64, 0.3, (32, 32, 64)),
    ("SA3 s2 128->256->256", 256, 512, 32, 0.7, (128, 256, 256)),
    ("head s1 256->512->1024", 256, 512, 32, 1.0, (256, 512, 1024)),
]


def section_mlp(ctx) -> List[Dict]:
    """The fused MLP op, fp32 vs its int8 and bf16 modes (ops.pack_mlp_int8 / pack_mlp_bf16), same
    groups and weights.

    Activation scales from the fp32 rows' own maxima; the int8 and bf16 results are checked close
    to fp32 (< 3 % of the output range) before timing."""
    rng = np.random.default_rng(0)
    rows = []
    reps = 3 if ctx["quick"] else 11
    for name, m, n, k, fill, w in _MLP_CASES:
        pt = np.abs(rng.normal(size=(n, w[0]))).astype(F32)
        ct = (rng.normal(size=(m, w[0])) * 0.3).astype(F32)
        idx = rng.integers(0, n, size=(m, k))
        cnt = np.maximum(1, rng.binomial(k, fill, size=m)).astype(np.int64)
        ws = [(rng.normal(size=(a, b)) / np.sqrt(a)).astype(F32) for a, b in zip(w, w[1:])]
        bs = [(rng.normal(size=b) * 0.1).astype(F32) for b in w[1:]]
        hit = np.arange(k)[None, :] < cnt[:, None]
        x = np.maximum(pt[idx[hit]] - np.repeat(ct, cnt, axis=0), 0)
        scales = []
        for wt, b in zip(ws, bs):
            scales.append(x.max() / ops.mlp.INT8_ACT_MAX)
            x = np.maximum(x @ wt + b, 0)
        packed = {"fp32": ops.pack_mlp(ws, bs),
                  "int8": ops.pack_mlp_int8(ws, bs, np.asarray(scales, F32)),
                  "bf16": ops.pack_mlp_bf16(ws, bs)}
        path = {"fp32": "", "int8": f" ({ops.mlp_int8_path()})",
                "bf16": f" ({ops.mlp_bf16_path()})"}
        ref = ops.mlp_max_hoisted(pt, ct, idx, cnt, packed["fp32"])
        dev = {"fp32": 0.0}
        for mode in ("int8", "bf16"):
            dev[mode] = float(np.abs(ops.mlp_max_hoisted(pt, ct, idx, cnt, packed[mode]) - ref).max()
                              / max(float(np.abs(ref).max()), 1e-30))
            if dev[mode] > 0.03:
                raise AssertionError(f"{name}: {mode} deviates {dev[mode]:.3f} of the output range")
        flops = 2.0 * cnt.sum() * sum(a * b for a, b in zip(w, w[1:]))
        for threads in (1, 2) if _cores() >= 2 else (1,):
            t = {}
            for mode, p in packed.items():
                t[mode] = _with_threads(threads, lambda: timeit(
                    lambda: ops.mlp_max_hoisted(pt, ct, idx, cnt, p), repeats=reps))
            for mode in packed:
                ms = t[mode]["median_ms"]
                rows.append(dict(section="mlp", case=name, impl=f"fused {mode}{path[mode]}",
                                 threads=threads, ms=ms, **{"G(FL)OP/s": flops / ms / 1e6},
                                 vs_fp32=ms / t["fp32"]["median_ms"], max_dev=dev[mode]))
    return rows


# The post layers of the default Det6D model on a KITTI frame (rows, widths, last ReLU'd): the
# dense form of the fused op (runtime/dense.py runs them so).
_DENSE_CASES = [
    # layer 0's hoisted terms (xyz + intensity): the op's direct row path (one layer, <= 8 inputs)
    ("sa0 hoisted terms 16384x4->64", 16384, (4, 64), False),
    ("sa0 aggregation 4096x128->64", 4096, (128, 64), True),
    ("sa0 next terms 4096x67->192", 4096, (67, 192), False),
    ("sa1 aggregation 1024x384->128", 1024, (384, 128), True),
    ("sa2 head terms 512x259->512", 512, (259, 512), False),
    ("head shared 256x1536->512->256", 256, (1536, 512, 256), True),
]


def section_dense(ctx) -> List[Dict]:
    """The dense form of the fused op (``_ext.mlp_dense``: the post layers), fp32 and bf16, against
    numpy's float32 matmul + bias + ReLU (its BLAS, its own threads) on the same rows and weights;
    bf16 checked within 3 % of the output range of fp32 before timing. numpy is timed after every
    dense case: its BLAS threads spin for a while after each call and would take the cores from the
    C++ ops timed next (the reason runtime/dense.py does not use it)."""
    rng = np.random.default_rng(1)
    reps = 3 if ctx["quick"] else 21
    cases = []
    for name, m, w, relu_last in _DENSE_CASES:
        x = rng.normal(size=(m, w[0])).astype(F32)
        ws = [(rng.normal(size=(a, b)) / np.sqrt(a)).astype(F32) for a, b in zip(w, w[1:])]
        bs = [(rng.normal(size=b) * 0.1).astype(F32) for b in w[1:]]
        cases.append((name, m, w, relu_last, x, ws, bs))

    def numpy_chain(x, ws, bs, relu_last):
        h = x
        for i, (wt, b) in enumerate(zip(ws, bs)):
            h = h @ wt + b
            if i + 1 < len(ws) or relu_last:
                h = np.maximum(h, 0)
        return h

    timed = []
    for name, m, w, relu_last, x, ws, bs in cases:
        packed = {"fp32": _ext.PackedMlp(w[0], ws, bs), "bf16": _ext.PackedMlpBf16(w[0], ws, bs)}
        ref = numpy_chain(x, ws, bs, relu_last).astype(np.float64)  # one call: no timing follows
        scale = max(float(np.abs(ref).max()), 1e-30)
        dev = {"numpy": 0.0}
        for mode, pk in packed.items():
            dev[mode] = float(np.abs(_ext.mlp_dense(x, pk, relu_last) - ref).max()) / scale
            if dev[mode] > 0.03:
                raise AssertionError(f"{name}: dense {mode} deviates {dev[mode]:.3f} of the range")
        for threads in (1, 2) if _cores() >= 2 else (1,):
            t = {mode: _with_threads(threads, lambda pk=pk: timeit(
                lambda: _ext.mlp_dense(x, pk, relu_last), repeats=reps))["median_ms"]
                 for mode, pk in packed.items()}
            timed.append((name, m, w, threads, t, dev))
    numpy_ms = {name: timeit(lambda: numpy_chain(x, ws, bs, relu_last), repeats=reps)["median_ms"]
                for name, m, w, relu_last, x, ws, bs in cases}
    rows = []
    for name, m, w, threads, t, dev in timed:
        flops = 2.0 * m * sum(a * b for a, b in zip(w, w[1:]))
        t["numpy"] = numpy_ms[name]
        for mode in ("numpy", "fp32", "bf16"):
            ms = t[mode]
            impl = "numpy matmul (BLAS threads: its own)" if mode == "numpy" else (
                f"dense {mode}" + (f" ({ops.mlp_bf16_path()})" if mode == "bf16" else ""))
            rows.append(dict(section="dense", case=name, impl=impl, threads=threads, ms=ms,
                             **{"G(FL)OP/s": flops / ms / 1e6}, vs_fp32=ms / t["fp32"],
                             max_dev=dev[mode]))
    return rows


# Products of one training step on the default Det6D config (batch 2, KITTI frames): rows T,
# layer input C_in and output C_out (model/ragged.py, RowsMatmul and LinearBatchNormMax).
_TRAIN_PRODUCTS = [("head pooled 9919x512->1024", 9919, 512, 1024),
                   ("sa2 layer 13134x256->256", 13134, 256, 256),
                   ("sa0 layer 142668x32->64", 142668, 32, 64)]


def section_train(ctx) -> List[Dict]:
    """The training step's products: the weight gradient gᵀx (``_ext.rows_outer_sum``) and the
    row product x·Wᵀ (``_ext.mlp_dense``, as ``ragged.RowsMatmul`` runs it) against torch's
    matmul (skipped without torch) and numpy's, each checked against numpy to 1e-4 of the range
    first. Both threads counts the op's; torch and numpy use their own pools at 2 threads."""
    try:
        import torch
    except ImportError:
        torch = None
    rng = np.random.default_rng(3)
    reps = 3 if ctx["quick"] else 11
    rows = []
    for name, t_rows, c_in, c_out in _TRAIN_PRODUCTS:
        x = rng.normal(size=(t_rows, c_in)).astype(F32)
        g = rng.normal(size=(t_rows, c_out)).astype(F32)
        w = rng.normal(size=(c_out, c_in)).astype(F32)
        wt = np.ascontiguousarray(w.T)
        packed = _ext.PackedMlp(c_in, [wt], [np.zeros(c_out, F32)])
        fns = {"weight gradient g^T x": {
            "det6d_rt rows_outer_sum": lambda: _ext.rows_outer_sum(g, x),
            "numpy g.T @ x": lambda: g.T @ x},
            "row product x W^T": {
            "det6d_rt dense op": lambda: _ext.mlp_dense(x, packed, False),
            "numpy x @ W.T": lambda: x @ wt}}
        if torch is not None:
            tx, tg, tw = torch.from_numpy(x), torch.from_numpy(g), torch.from_numpy(w)
            fns["weight gradient g^T x"]["torch g.t() @ x"] = lambda: tg.t() @ tx
            fns["row product x W^T"]["torch x @ w.t()"] = lambda: tx @ tw.t()
        for product, impls in fns.items():
            flops = 2.0 * t_rows * c_in * c_out
            ref = np.asarray(impls[next(k for k in impls if k.startswith("numpy"))](), np.float64)
            scale = max(float(np.abs(ref).max()), 1e-30)
            base = None
            for impl, fn in impls.items():
                dev = float(np.abs(np.asarray(fn(), np.float64) - ref).max()) / scale
                if dev > 1e-4:
                    raise AssertionError(f"{name} {product}: {impl} deviates {dev:.2g}")
                ours = impl.startswith("det6d_rt")
                for threads in ((1, 2) if ours and _cores() >= 2 else (2,)):
                    if ours:
                        ms = _with_threads(threads, lambda: timeit(fn, repeats=reps))["median_ms"]
                    else:
                        if torch is not None:
                            torch.set_num_threads(2)
                        ms = timeit(fn, repeats=reps)["median_ms"]
                    if base is None:
                        base = ms
                    rows.append(dict(section="train", case=f"{name}: {product}", impl=impl,
                                     threads=threads, ms=ms, **{"GFLOP/s": flops / ms / 1e6},
                                     vs_first=ms / base))
    return rows


def section_crop(ctx) -> List[Dict]:
    """The scan crop of preprocessing (``ops.crop_rows``: x, y inside the default range, one C++
    pass) against numpy's float64 comparisons + np.flatnonzero (the crop before the op) and numpy
    in float32 with the same bounds, on the raw KITTI 000000 scan; all three checked equal first."""
    from det6d_rt.preprocess import DEFAULT_RANGE, _f32_bounds

    pts = kitti_frame("000000")
    reps = 5 if ctx["quick"] else 101
    r = [np.float64(v) for v in DEFAULT_RANGE]
    (lx, hx), (ly, hy) = _f32_bounds(r[0], r[3]), _f32_bounds(r[1], r[4])

    def numpy64():
        x, y = pts[:, 0], pts[:, 1]
        return np.flatnonzero((x >= r[0]) & (x <= r[3]) & (y >= r[1]) & (y <= r[4]))

    def numpy32():
        x, y = pts[:, 0], pts[:, 1]
        return np.flatnonzero((x >= lx) & (x <= hx) & (y >= ly) & (y <= hy))

    def op():
        return ops.crop_rows(pts, [lx, ly], [hx, hy])

    want = numpy64()
    for fn in (numpy32, op):
        if not np.array_equal(fn(), want):
            raise SystemExit(f"crop: {fn.__name__} differs from the float64 crop; not timing it")
    t = {name: timeit(fn, repeats=reps)["median_ms"]
         for name, fn in (("numpy float64 + flatnonzero", numpy64),
                          ("numpy float32 bounds + flatnonzero", numpy32), ("ops.crop_rows", op))}
    base = t["numpy float64 + flatnonzero"]
    return [dict(section="crop", case=f"KITTI 000000 raw, {pts.shape[0]} points, {want.size} inside",
                 impl=name, threads=1, ms=ms, vs_numpy64=ms / base) for name, ms in t.items()]


SECTIONS = [section_fps, section_ball_query, section_grouping, section_mlp, section_dense,
            section_train, section_crop]


def _columns(rows: List[Dict]) -> List[str]:
    cols: List[str] = []
    for r in rows:
        cols += [k for k in r if k not in cols]
    return cols


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    names = [s.__name__.replace("section_", "") for s in SECTIONS]
    ap.add_argument("--sections", nargs="*", default=names, choices=names)
    ap.add_argument("--quick", action="store_true", help="fewer repeats")
    args = ap.parse_args(argv)
    ctx = make_context(args.quick)
    width = _ext._fps_vector_width()
    print(f"input: {ctx['source']} {ctx['points'].shape}; cores available: {_cores()}; "
          f"FPS kernel lanes: {width} (DET6D_ISA=avx2 / portable selects 8 / 4)")
    rows: List[Dict] = []
    for sec in SECTIONS:
        if sec.__name__.replace("section_", "") in args.sections:
            sec_rows = sec(ctx)
            print()
            print_table(sec_rows, _columns(sec_rows))  # one table per section: its own columns
            rows += sec_rows
    # a partial run gets its own file (bench_ops_mlp.json, ...) so the full table stays
    tag = "" if set(args.sections) == set(names) else "_" + "_".join(args.sections)
    out = write_json("bench_ops" + tag, {"input": ctx["source"], "fps_vector_width": width,
                                         "rows": rows})
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
