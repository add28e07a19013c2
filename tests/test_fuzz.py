"""Seeded, bounded fuzz of the public ops, the private kernels the Detector calls, and Detector.run.

Contract under test (issue 13): whatever the arguments, every call ends in one of

* ``ok``: a result that passes the op's structural checks (indices in range, finite boxes from the
  Detector, the documented shapes), or
* ``named``: a ValueError / TypeError whose message starts with the name of one of the call's
  arguments (``"xyz: expected finite values, got nan at row (3,)"``).

Anything else is counted as a failure: ``unnamed`` (a ValueError / TypeError that names no argument,
e.g. pybind11's "incompatible function arguments"), ``exception:<type>``, ``warning:<category>``
(numpy overflow warnings and the like; warnings are errors here), ``invalid`` (a result that fails
the checks: silent garbage) and ``crash`` (the process died: segfault, abort, heap corruption).

Each family of cases runs in a child process (``python tests/test_fuzz.py FAMILY ...``) so that a
crash fails the test instead of killing pytest. The child writes the case number before each case
and its outcome after it; when the child dies, the parent records ``crash`` for the case it was
running and starts a new child at the next case, so the counts cover every case even before the
kernels were fixed. Case ``i`` of a family is generated from ``default_rng([SEED, i])`` alone, so a
failing case can be replayed by number: ``python tests/test_fuzz.py sampling 0 <i> /dev/stdout``.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import traceback
import warnings
from collections import Counter
from pathlib import Path

import numpy as np

SEED = 20261217
# Cases per family: a few hundred per op family, bounded so that the module stays < ~60 s on 2 cores.
CASES = {
    "sampling": 360,
    "neighbors": 360,
    "grouping": 300,
    "boxes": 400,
    "mlp": 300,
    "kernels": 360,
    "detector": 120,
}

# ---------------------------------------------------------------------------------------------
# value generators

_SPECIAL = (np.nan, np.inf, -np.inf, 3e38, -3e38, 1e30, -1e30, 1e-40, 0.0, -0.0)
_BAD_INTS = (0, -1, 2**31, 2**31 - 1, 2**62, 2**63, 2**64, -(2**63) - 1, 1.5, "3", None, True,
             np.int64(-5), np.uint64(2**63))


def _poison(rng, arr, frac=None):
    """A float copy of `arr` with a few entries replaced by NaN / Inf / huge / tiny values."""
    out = np.array(arr, dtype=np.float64 if arr.dtype == np.float64 else np.float32, copy=True)
    if out.size == 0:
        return out
    flat = out.reshape(-1)
    k = max(1, int(flat.size * (frac if frac is not None else rng.choice([0.001, 0.05, 0.5, 1.0]))))
    pos = rng.choice(flat.size, size=min(k, flat.size), replace=False)
    pool = [(np.nan,), (np.inf, -np.inf), (3e38, -3e38, 1e30), _SPECIAL[:8]][int(rng.integers(0, 4))]
    vals = rng.choice(np.array(pool), size=pos.size)
    with np.errstate(over="ignore"):
        flat[pos] = vals.astype(flat.dtype)
    return out


def _bad_array(rng, arr):
    """A structurally wrong stand-in for `arr`: wrong rank, width, dtype, or not an array."""
    choice = rng.integers(0, 10)
    if choice == 0:
        return arr.reshape(-1)
    if choice == 1:
        return arr[..., :-1] if arr.ndim and arr.shape[-1] > 1 else arr[None]
    if choice == 2:
        return arr.astype(np.bool_)
    if choice == 3:
        return arr.astype(np.complex64)
    if choice == 4:
        return "not an array"
    if choice == 5:
        return None
    if choice == 6:
        return float(rng.normal())
    if choice == 7:
        return np.zeros((0,) + arr.shape[1:], arr.dtype)
    if choice == 8:
        return arr[None, None]
    return np.asfortranarray(arr.astype(np.float64))


def _bad_int(rng):
    return _BAD_INTS[int(rng.integers(0, len(_BAD_INTS)))]


def _bad_float(rng):
    return [np.nan, np.inf, -1.0, 0.0, 1e39, "0.5", None, [0.5], 2**70, -np.inf][
        int(rng.integers(0, 10))]


class Case:
    """One call: the op, its keyword arguments (names are what an error must start with), and a
    check of a returned result."""

    def __init__(self, fn, kwargs, check=None, names=None):
        self.fn, self.kwargs, self.check = fn, kwargs, check
        self.names = set(kwargs) | set(names or ())


def KCase(fn, kwargs, check=None):  # noqa: N802
    return Case(fn, kwargs, check, names=_KERNEL_NAMES)


def _corrupt(rng, kwargs, slots):
    """Replace 0-2 of the arguments in `slots` ({name: kind}) by bad values."""
    names = list(slots)
    n_bad = int(rng.choice([0, 1, 1, 2]))
    for name in rng.choice(names, size=min(n_bad, len(names)), replace=False):
        kind = slots[name]
        v = kwargs[name]
        r = rng.random()
        if kind == "floats":
            kwargs[name] = _poison(rng, v) if r < 0.7 else _bad_array(rng, v)
        elif kind == "ints":
            if r < 0.4:
                kwargs[name] = v + rng.choice([-(2**40), -1, 1, 2**40, 2**62])
            else:
                kwargs[name] = _bad_array(rng, v) if r < 0.8 else v.astype(np.float32)
        elif kind == "int":
            kwargs[name] = _bad_int(rng)
        elif kind == "float":
            kwargs[name] = _bad_float(rng)
        elif kind == "seq":
            kwargs[name] = [1e-30, None, 1e-30 * np.ones(2, np.float32), "x", 3][
                int(rng.integers(0, 5))]
    return kwargs


# ---------------------------------------------------------------------------------------------
# checks of returned results


def _idx_ok(idx, lo, hi, shape=None):
    idx = np.asarray(idx)
    if idx.dtype != np.int64 or (shape is not None and idx.shape != tuple(shape)):
        return False
    return idx.size == 0 or (int(idx.min()) >= lo and int(idx.max()) < hi)


def _ball_ok(res, xyz, centers, k):
    idx, cnt = res
    n = xyz.shape[-2]
    if idx.shape != centers.shape[:-1] + (k,) or cnt.shape != centers.shape[:-1]:
        return False
    if cnt.size and (cnt.min() < 0 or cnt.max() > k):
        return False
    return idx.size == 0 or (idx.min() >= 0 and idx.max() < max(n, 1))


# ---------------------------------------------------------------------------------------------
# families


def _cloud(rng, n=None, batch=False):
    n = int(rng.integers(1, 400)) if n is None else n
    shape = (int(rng.integers(1, 3)), n, 3) if batch else (n, 3)
    return (rng.normal(0, 10, shape)).astype(np.float32)


def fam_sampling(rng):
    from det6d_rt import ops

    batch = rng.random() < 0.3
    xyz = _cloud(rng, batch=batch)
    n = xyz.shape[-2]
    m = int(rng.integers(1, n + 1))
    which = int(rng.integers(0, 3))
    kw = {"xyz": xyz, "num_samples": m}
    slots = {"xyz": "floats", "num_samples": "int"}
    if rng.random() < 0.3:
        kw["start"] = int(rng.integers(0, n))
        kw["end"] = int(rng.integers(kw["start"] + 1, n + 1))
        kw["num_samples"] = int(rng.integers(1, kw["end"] - kw["start"] + 1))
        slots.update(start="int", end="int")
    if which == 0:
        fn = ops.furthest_point_sample
    elif which == 1:
        fn = ops.weighted_furthest_point_sample
        kw["weights"] = rng.random(xyz.shape[:-1]).astype(np.float32)
        slots["weights"] = "floats"
    else:
        fn = ops.feature_furthest_point_sample
        kw["features"] = rng.normal(0, 1, xyz.shape[:-1] + (int(rng.integers(0, 5)),)).astype(
            np.float32)
        kw["gamma"] = float(rng.random())
        slots.update(features="floats", gamma="float")
    _corrupt(rng, kw, slots)

    def check(res):
        a = kw.get("start", 0)
        b = kw.get("end", None)
        b = n if b is None else b
        return _idx_ok(res, a, b)

    return Case(fn, kw, check)


def fam_neighbors(rng):
    from det6d_rt import ops

    batch = rng.random() < 0.3
    xyz = _cloud(rng, batch=batch)
    centers = _cloud(rng, int(rng.integers(0, 50)), batch=False)
    if batch:
        centers = np.broadcast_to(centers, (xyz.shape[0],) + centers.shape).copy()
    if rng.random() < 0.5:
        k = int(rng.integers(1, 40))
        kw = {"xyz": xyz, "centers": centers, "radius": float(rng.uniform(0.5, 20)),
              "num_neighbors": k, "min_radius": 0.0}
        slots = {"xyz": "floats", "centers": "floats", "radius": "float",
                 "num_neighbors": "int", "min_radius": "float"}
        _corrupt(rng, kw, slots)
        kk = kw["num_neighbors"]
        return Case(ops.ball_query, kw,
                    lambda r: _ball_ok(r, kw["xyz"], kw["centers"], kk))
    balls = [(float(rng.uniform(0.5, 5)), int(rng.integers(1, 20))),
             (float(rng.uniform(5, 20)), int(rng.integers(1, 20)), 5.0)]
    if rng.random() < 0.4:
        balls[int(rng.integers(0, 2))] = [(1.0, 2**62), (np.nan, 3), (1.0, 1.5), 1e-30, (2.0, 3, 5.0),
                                          (1.0, 2**63), (3.0,), ("1", 2)][int(rng.integers(0, 8))]
    if rng.random() < 0.1:
        balls = [1e-30, None, [], balls * 5][int(rng.integers(0, 4))]
    kw = {"xyz": xyz, "centers": centers, "balls": balls}
    _corrupt(rng, kw, {"xyz": "floats", "centers": "floats"})

    def check(res):
        return len(res) == len(balls) and all(
            _ball_ok(r, kw["xyz"], kw["centers"], b[1]) for r, b in zip(res, balls))

    return Case(ops.ball_query_multi, kw, check)


def fam_grouping(rng):
    from det6d_rt import ops

    n = int(rng.integers(1, 200))
    m = int(rng.integers(0, 30))
    k = int(rng.integers(1, 16))
    c = int(rng.integers(0, 6))
    xyz = _cloud(rng, n)
    feats = rng.normal(0, 1, (n, c)).astype(np.float32)
    centers = _cloud(rng, m)
    idx = rng.integers(0, n, (m, k)).astype(np.int64)
    cnt = rng.integers(0, k + 1, m).astype(np.int64)
    which = int(rng.integers(0, 4))
    if which == 0:
        kw = {"xyz": xyz, "features": feats, "centers": centers, "indices": idx}
        slots = {"xyz": "floats", "features": "floats", "centers": "floats", "indices": "ints"}
        fn = ops.group_points
        check = lambda r: r.shape == np.shape(kw["indices"]) + (3 + np.shape(kw["features"])[-1],)  # noqa: E501
    elif which == 1:
        kw = {"xyz": xyz, "features": feats, "centers": centers, "indices": idx, "counts": cnt}
        slots = {"xyz": "floats", "features": "floats", "centers": "floats", "indices": "ints",
                 "counts": "ints"}
        fn = ops.group_points_ragged
        check = lambda r: r[0].shape == (int(np.sum(kw["counts"])),  # noqa: E731
                                         3 + np.shape(kw["features"])[-1])
    elif which == 2:
        pt = rng.normal(0, 1, (n, c + 1)).astype(np.float32)
        ct = rng.normal(0, 1, (m, c + 1)).astype(np.float32)
        kw = {"point_terms": pt, "center_terms": ct, "indices": idx, "counts": cnt}
        slots = {"point_terms": "floats", "center_terms": "floats", "indices": "ints",
                 "counts": "ints"}
        fn = ops.group_ragged_hoisted
        check = lambda r: r[0].shape == (int(np.sum(kw["counts"])),  # noqa: E731
                                         np.shape(kw["point_terms"])[-1])
    else:
        t = int(rng.integers(0, 50))
        vals = rng.normal(0, 1, (t, c + 1)).astype(np.float32)
        offs = np.sort(rng.integers(0, t + 1, int(rng.integers(1, 10))))
        offs[0], offs[-1] = 0, t
        kw = {"values": vals, "offsets": offs.astype(np.int64)}
        slots = {"values": "floats", "offsets": "ints"}
        fn = ops.segment_max
        check = lambda r: r.shape == (len(kw["offsets"]) - 1,  # noqa: E731
                                      np.shape(kw["values"])[-1])
    _corrupt(rng, kw, slots)
    return Case(fn, kw, check)


def _boxes(rng, n, width=9):
    b = np.zeros((n, width))
    b[:, :3] = rng.normal(0, 20, (n, 3))
    b[:, 3:6] = rng.uniform(0.5, 5, (n, 3))
    b[:, 6:] = rng.uniform(-3.2, 3.2, (n, width - 6))
    return b


def fam_boxes(rng):
    from det6d_rt import ops

    n = int(rng.integers(0, 60))
    width = int(rng.choice([7, 9]))
    a = _boxes(rng, n, width)
    which = int(rng.integers(0, 7))
    if which == 0:
        kw = {"boxes": a, "scores": rng.random(n), "iou_threshold": float(rng.random()),
              "kind": str(rng.choice(["bev", "3d"])), "pre_max_size": int(rng.integers(0, 80)),
              "post_max_size": int(rng.integers(0, 80))}
        slots = {"boxes": "floats", "scores": "floats", "iou_threshold": "float",
                 "pre_max_size": "int", "post_max_size": "int"}
        _corrupt(rng, kw, slots)
        nn = n

        def check(r):
            return _idx_ok(r, 0, max(nn, 1)) and len(set(r.tolist())) == len(r)

        return Case(ops.nms, kw, check)
    if which in (1, 2, 3, 4):
        fn = [ops.iou_bev, ops.iou_3d, ops.iou_bev_aligned, ops.iou_3d_aligned][which - 1]
        b = _boxes(rng, n if which >= 3 else int(rng.integers(0, 30)), width)
        kw = {"boxes_a": a, "boxes_b": b}
        _corrupt(rng, kw, {"boxes_a": "floats", "boxes_b": "floats"})

        def check(r):
            r = np.asarray(r)
            return r.size == 0 or (np.isfinite(r).all() and r.min() >= 0 and r.max() <= 1)

        return Case(fn, kw, check)
    if which == 5:
        code = ops.geometry._DEFAULT_CODE
        codes = rng.normal(0, 1, (n, code.code_size)).astype(np.float32)
        if rng.random() < 0.3:
            codes[:, 3:6] = rng.choice([80.0, 100.0, -100.0, 1e30])
        kw = {"codes": codes, "points": _cloud(rng, n) if n else np.zeros((0, 3), np.float32)}
        _corrupt(rng, kw, {"codes": "floats", "points": "floats"})
        return Case(ops.decode_boxes, kw, lambda r: r.shape == (n, 9) and r.dtype == np.float32)
    kw = {"boxes": a}
    _corrupt(rng, kw, {"boxes": "floats"})
    fn = [ops.boxes_to_corners, ops.rotation_matrices][int(rng.integers(0, 2))]
    return Case(fn, kw, lambda r: r.shape[0] == n)


def fam_mlp(rng):
    from det6d_rt import ops

    n = int(rng.integers(1, 100))
    m = int(rng.integers(0, 20))
    k = int(rng.integers(1, 12))
    c0 = int(rng.integers(1, 20))
    widths = [int(w) for w in rng.integers(1, 40, int(rng.integers(0, 3)))]
    ws, bs, cin = [], [], c0
    for w in widths:
        ws.append(rng.normal(0, 0.3, (cin, w)).astype(np.float32))
        bs.append(rng.normal(0, 0.1, w).astype(np.float32))
        cin = w
    which = int(rng.integers(0, 4))
    if which == 3:
        kw = {"n": _bad_int(rng) if rng.random() < 0.7 else int(rng.integers(1, 4))}
        return Case(ops.set_num_threads, kw, lambda r: r is None)
    if which == 2:
        kw = {"xyz": _cloud(rng, m), "wx": rng.normal(0, 1, (3, c0)).astype(np.float32)}
        _corrupt(rng, kw, {"xyz": "floats", "wx": "floats"})
        return Case(ops.center_terms, kw, lambda r: r.shape == (m, c0))
    kw = {
        "point_terms": rng.normal(0, 1, (n, c0)).astype(np.float32),
        "center_terms": rng.normal(0, 1, (m, c0)).astype(np.float32),
        "indices": rng.integers(0, n, (m, k)).astype(np.int64),
        "counts": rng.integers(0, k + 1, m).astype(np.int64),
        "weights": ws,
        "biases": bs,
    }
    slots = {"point_terms": "floats", "center_terms": "floats", "indices": "ints",
             "counts": "ints", "weights": "seq", "biases": "seq"}
    if which == 1 and widths:
        kw["weights"] = ops.pack_mlp(ws, bs, c0=c0)
        kw["biases"] = None
        del slots["weights"], slots["biases"]
    _corrupt(rng, kw, slots)
    return Case(ops.mlp_max_hoisted, kw, lambda r: r.shape == (m, cin))


def fam_kernels(rng):
    """The private kernels as runtime/_kernels.py calls them: well-formed arrays, any floats."""
    from det6d_rt.runtime import _kernels as K

    return _kernel_case(K, rng)


# the names the C++ messages use for the kernels' positional arguments
_KERNEL_NAMES = ("weights", "features", "num_samples", "radius", "min_radius", "num_neighbors",
                 "iou_threshold", "boxes", "scores", "codes", "points")


def _kernel_case(K, rng):

    n = int(rng.integers(1, 3000))
    xyz = _cloud(rng, n)
    frac = float(rng.choice([0.0, 0.001, 0.1, 1.0]))
    which = int(rng.integers(0, 7))
    a = int(rng.integers(0, n))
    b = int(rng.integers(a + 1, n + 1))
    m = int(rng.integers(1, b - a + 1))
    if which == 0:
        kw = {"xyz": _poison(rng, xyz, frac) if frac else xyz, "n": m, "start": a, "end": b}
        return KCase(K.fps, kw, lambda r: _idx_ok(r, a, b, (m,)))
    if which == 1:
        w = rng.random(n).astype(np.float32)
        w = _poison(rng, w, frac if frac else 0.5)
        kw = {"xyz": xyz, "w": w, "n": m, "start": a, "end": b}
        return KCase(K.sfps, kw, lambda r: _idx_ok(r, a, b, (m,)))
    if which == 2:
        f = rng.normal(0, 1, (n, 4)).astype(np.float32)
        kw = {"xyz": _poison(rng, xyz, frac) if rng.random() < 0.3 and frac else xyz,
              "f": _poison(rng, f, frac if frac else 0.5), "n": m, "gamma": 1.0, "start": a,
              "end": b}
        return KCase(K.ffps, kw, lambda r: _idx_ok(r, a, b, (m,)))
    if which in (3, 4):
        cen = _cloud(rng, int(rng.integers(1, 64)))
        pts = _poison(rng, xyz, frac) if rng.random() < 0.5 and frac else xyz
        cen = _poison(rng, cen, frac if frac else 0.3)
        if which == 3:
            kw = {"xyz": pts, "centers": cen, "r_out": 4.0, "k": 16, "r_in": 0.0}
            return KCase(K.ball_query, kw, lambda r: _ball_ok(r, pts, cen, 16))
        from det6d_rt.config import Scale

        scales = [Scale(0.0, 2.0, 8, (4, 16)), Scale(2.0, 6.0, 16, (4, 16))]
        kw = {"xyz": pts, "centers": cen, "scales": scales}
        return KCase(K.ball_query_multi, kw,
                    lambda r: _ball_ok(r[0], pts, cen, 8) and _ball_ok(r[1], pts, cen, 16))
    if which == 5:
        bx = _poison(rng, _boxes(rng, n, 7), frac if frac else 0.05)
        sc = rng.random(n)
        if rng.random() < 0.3:
            sc = _poison(rng, sc, 0.1)
        kw = {"boxes": bx, "scores": sc, "thr": 0.1, "pre_max": 100, "post_max": 50}
        return KCase(K.nms_bev, kw, lambda r: _idx_ok(r, 0, n) and len(set(r.tolist())) == len(r))
    codes = rng.normal(0, 1, (n, 32)).astype(np.float32)
    codes = _poison(rng, codes, frac if frac else 0.05)
    # the Detector's decode: the official code, non-finite network outputs decoded (NaN propagates)
    from det6d_rt import ops
    from det6d_rt.box_code import BoxCode

    kw = {"codes": codes, "points": xyz, "config": BoxCode(), "check_finite": False}
    return KCase(ops.decode_boxes, kw, lambda r: r.shape == (n, 9))


_DETECTOR = {}


def _construct(**kwargs):
    """Detector(**kwargs).num_threads; more threads than the hardware's must be capped with a
    RuntimeWarning naming num_threads (the documented behaviour, so not a failure here)."""
    from det6d_rt import Detector

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        det = Detector(**kwargs)
    n = kwargs.get("num_threads")
    capped = isinstance(n, int) and n > det.num_threads
    named = [w for w in caught if str(w.message).startswith("num_threads:")]
    if capped != bool(named) or len(caught) != len(named):
        raise AssertionError(f"warnings {[str(w.message) for w in caught]} for num_threads={n}")
    return det.num_threads


def fam_detector(rng):
    from det6d_rt import Detector
    from det6d_rt.data.synthetic import synthetic_scene

    art = os.environ["DET6D_FUZZ_ARTIFACT"]
    if "det" not in _DETECTOR:
        _DETECTOR["det"] = Detector(art, num_threads=1)
        _DETECTOR["names"] = _DETECTOR["det"].class_names
    det = _DETECTOR["det"]
    n_cls = len(_DETECTOR["names"])

    def check(r):
        b = r.boxes
        return (
            b.dtype == np.float32 and b.ndim == 2 and b.shape[1] == 9 and np.isfinite(b).all()
            and r.scores.shape == (len(b),) and np.isfinite(r.scores).all()
            and (len(b) == 0 or (r.scores.min() >= 0 and r.scores.max() <= 1))
            and r.labels.shape == (len(b),)
            and (len(b) == 0 or (r.labels.min() >= 1 and r.labels.max() <= n_cls))
        )

    if rng.random() < 0.06:  # constructor arguments
        kw = {"artifact": art}
        key = str(rng.choice(["num_threads", "score_threshold", "nms_threshold",
                              "max_detections", "seed"]))
        kw[key] = _bad_int(rng) if key in ("num_threads", "max_detections", "seed") and \
            rng.random() < 0.8 else _bad_float(rng)
        if key == "num_threads" and rng.random() < 0.5:
            kw[key] = int(rng.choice([1000, 2**31, 2**63]))
        return Case(_construct, kw, lambda r: 1 <= r <= (os.cpu_count() or 1))
    pts = synthetic_scene(int(rng.choice([50, 2000, 20000])), seed=int(rng.integers(0, 4)))
    r = rng.random()
    if r < 0.15:
        pts = _bad_array(rng, pts)
    elif r < 0.85:
        rows = slice(int(rng.integers(0, 10)), None, int(rng.choice([1, 2, 10, 1000])))
        cols = [slice(2, 4), slice(3, 4), slice(0, 3), slice(0, 4), slice(2, 3)][
            int(rng.integers(0, 5))]
        val = [3e38, -3e38, 1e4, 1e30, -1e30, np.nan, np.inf, 255.0, -1.0, 1e6][
            int(rng.integers(0, 10))]
        pts = pts.copy()
        pts[rows, cols] = val
        if rng.random() < 0.3:
            pts = pts.astype(np.float64)
    return Case(det.run, {"points": pts}, check)


FAMILIES = {
    "sampling": fam_sampling,
    "neighbors": fam_neighbors,
    "grouping": fam_grouping,
    "boxes": fam_boxes,
    "mlp": fam_mlp,
    "kernels": fam_kernels,
    "detector": fam_detector,
}


# ---------------------------------------------------------------------------------------------
# child: run cases [start, CASES[family]) and write "<i> start" / "<i> <outcome> <detail>" lines


def _leading_name(msg: str) -> str:
    head = msg.split(":", 1)[0] if ":" in msg else ""
    return head.split("[", 1)[0].split(" ", 1)[0].strip()


def run_case(family: str, i: int):
    rng = np.random.default_rng([SEED, i])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            case = FAMILIES[family](rng)
        except Exception as e:  # a bug of the generator itself
            return "generator", f"{type(e).__name__}: {e}"
        try:
            res = case.fn(**case.kwargs)  # numpy's default errstate: overflow warns
        except (ValueError, TypeError) as e:
            msg = str(e)
            if _leading_name(msg) in case.names:
                return "named", ""
            return "unnamed", f"{type(e).__name__}: {msg[:200]}"
        except Warning as w:
            return f"warning:{type(w).__name__}", str(w)[:200]
        except Exception as e:
            return f"exception:{type(e).__name__}", str(e)[:200]
        try:
            ok = bool(case.check(res)) if case.check else True
        except Exception as e:
            ok = False
            traceback.print_exc()
            return "invalid", f"check raised {type(e).__name__}: {e}"
        return ("ok", "") if ok else ("invalid", repr(res)[:200])


def child(family: str, start: int, log_path: str) -> None:
    with open(log_path, "a") as log:
        for i in range(start, CASES[family]):
            log.write(f"{i} start\n")
            log.flush()
            outcome, detail = run_case(family, i)
            log.write(f"{i} {outcome} {json.dumps(detail)}\n")
            log.flush()
        log.write("done\n")


# ---------------------------------------------------------------------------------------------
# parent


def run_family(family: str, log_path: Path, env=None, timeout: float = 300.0):
    """Outcome counts of every case of `family` and the details of the failures."""
    counts: Counter = Counter()
    failures = []
    start = 0
    log_path.write_text("")
    here = str(Path(__file__).resolve())
    while start < CASES[family]:
        proc = subprocess.run(
            [sys.executable, here, family, str(start), str(log_path)],
            env=env, capture_output=True, text=True, timeout=timeout,
        )
        lines = log_path.read_text().splitlines()
        log_path.write_text("")
        last_started = None
        done = False
        for line in lines:
            if line == "done":
                done = True
                continue
            i, outcome, *rest = line.split(" ", 2)
            if outcome == "start":
                last_started = int(i)
                continue
            last_started = None
            counts[outcome] += 1
            if outcome != "ok" and outcome != "named":
                failures.append((family, int(i), outcome, json.loads(rest[0]) if rest else ""))
        if done:
            break
        if last_started is None:  # died between cases (import error and the like)
            raise RuntimeError(f"fuzz child {family} died outside a case: rc={proc.returncode}\n"
                               f"{proc.stderr[-2000:]}")
        counts["crash"] += 1
        failures.append((family, last_started, "crash", f"rc={proc.returncode} "
                         + proc.stderr[-300:].replace("\n", " | ")))
        start = last_started + 1
    return counts, failures


def _artifact(tmp_path_factory):
    import pytest

    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    from det6d_export.exporter import export_artifact
    from det6d_export.random_checkpoint import write_random_checkpoint

    d = tmp_path_factory.mktemp("fuzz")
    ckpt = write_random_checkpoint(d / "random.pth", seed=5)
    return export_artifact(ckpt, out=d / "artifact", log=lambda s: None)


if __name__ == "__main__":
    if len(sys.argv) == 4:
        child(sys.argv[1], int(sys.argv[2]), sys.argv[3])
        sys.exit(0)
    # python tests/test_fuzz.py --counts [ARTIFACT]: print the outcome counts of every family.
    if len(sys.argv) >= 2 and sys.argv[1] == "--counts":
        import tempfile

        if len(sys.argv) > 2:
            os.environ["DET6D_FUZZ_ARTIFACT"] = sys.argv[2]
        total: Counter = Counter()
        with tempfile.TemporaryDirectory() as d:
            for fam in FAMILIES:
                if fam == "detector" and "DET6D_FUZZ_ARTIFACT" not in os.environ:
                    continue
                c, f = run_family(fam, Path(d) / f"{fam}.log", env=dict(os.environ))
                total.update(c)
                print(fam, dict(sorted(c.items())))
                for x in f[:12]:
                    print("   ", x)
        print("total", dict(sorted(total.items())))
        sys.exit(0)
    raise SystemExit("usage: test_fuzz.py FAMILY START LOG | --counts [ARTIFACT]")


# ---------------------------------------------------------------------------------------------
# tests

import pytest  # noqa: E402

from helpers import child_env  # noqa: E402

_OPS = [f for f in FAMILIES if f != "detector"]


def _assert_clean(counts, failures):
    bad = {k: v for k, v in counts.items() if k not in ("ok", "named")}
    assert not bad, f"fuzz outcomes {dict(counts)}; first failures: {failures[:8]}"
    # the bounded cases must exercise both accepted results and refusals
    assert counts["ok"] > 0 and counts["named"] > 0, dict(counts)


@pytest.mark.parametrize("family", _OPS)
def test_fuzz_ops(family, tmp_path):
    counts, failures = run_family(family, tmp_path / "log", env=child_env())
    assert sum(counts.values()) == CASES[family]
    _assert_clean(counts, failures)


def test_fuzz_detector(tmp_path, tmp_path_factory):
    art = _artifact(tmp_path_factory)
    counts, failures = run_family(
        "detector", tmp_path / "log", env=child_env(DET6D_FUZZ_ARTIFACT=art))
    assert sum(counts.values()) == CASES["detector"]
    _assert_clean(counts, failures)


def test_leading_name():
    assert _leading_name("balls[0] num_neighbors: expected") == "balls"
    assert _leading_name("xyz: expected finite values") == "xyz"
    assert _leading_name("incompatible function arguments. The following") == ""
