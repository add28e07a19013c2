"""ops.mlp_max_hoisted (the fused SA scale) against a plain numpy loop; the Detector using it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import assert_close, child_env

REPO = Path(__file__).resolve().parents[1]


def reference(pt, ct, idx, cnt, weights, biases):
    """Per centre: ReLU rows of the real hits, every layer in float64, max over rows, 0 if empty."""
    width = weights[-1].shape[1] if weights else pt.shape[1]
    out = np.zeros((ct.shape[0], width))
    for m in range(ct.shape[0]):
        if cnt[m] == 0:
            continue
        rows = []
        for r in range(cnt[m]):
            x = np.maximum(pt[idx[m, r]].astype(np.float64) - ct[m], 0.0)
            for w, b in zip(weights, biases):
                x = np.maximum(x @ w.astype(np.float64) + b, 0.0)
            rows.append(x)
        out[m] = np.max(rows, axis=0)
    return out


def make_case(widths, n=300, m=29, k=24, seed=0):
    rng = np.random.default_rng(seed)
    pt = rng.normal(size=(n, widths[0])).astype(np.float32)
    ct = rng.normal(size=(m, widths[0])).astype(np.float32)
    idx = rng.integers(0, n, (m, k))
    cnt = rng.integers(0, k + 1, m)
    cnt[:2] = [0, k]  # an empty group and a full one
    ws = [
        (rng.normal(size=(a, b)) / np.sqrt(a)).astype(np.float32)
        for a, b in zip(widths, widths[1:])
    ]
    bs = [(0.1 * rng.normal(size=b)).astype(np.float32) for b in widths[1:]]
    return pt, ct, idx, cnt, ws, bs


# the default config's SA / head widths, plus widths that are not multiples of 16 or 64
WIDTHS = [[16, 16, 32], [32, 32, 64], [64, 96, 128], [128, 196, 256], [7], [5, 17, 33, 70, 3]]


@pytest.mark.parametrize("widths", WIDTHS)
def test_matches_numpy_reference(widths):
    from det6d_rt import ops

    pt, ct, idx, cnt, ws, bs = make_case(widths)
    got = ops.mlp_max_hoisted(pt, ct, idx, cnt, ws, bs)
    assert got.dtype == np.float32 and got.shape == (ct.shape[0], widths[-1])
    assert_close(got, reference(pt, ct, idx, cnt, ws, bs), rtol=1e-5, atol=1e-5, name="pooled")
    assert np.all(got[0] == 0)  # empty group


def test_wide_head_layer():
    from det6d_rt import ops

    pt, ct, idx, cnt, ws, bs = make_case([256, 512, 1024], n=120, m=7, k=64)
    assert_close(
        ops.mlp_max_hoisted(pt, ct, idx, cnt, ws, bs),
        reference(pt, ct, idx, cnt, ws, bs),
        rtol=1e-5,
        atol=1e-5,
    )


def test_inputs_wider_than_one_k_block():
    from det6d_rt import ops

    # 2050 input channels > the kernel's k block (2048): partial sums carried across blocks
    pt, ct, idx, cnt, ws, bs = make_case([2050, 40, 17], n=40, m=6, k=8)
    assert_close(
        ops.mlp_max_hoisted(pt, ct, idx, cnt, ws, bs),
        reference(pt, ct, idx, cnt, ws, bs),
        rtol=1e-5,
        atol=1e-5,
    )


def test_threads_out_buffer_and_isa_paths_give_same_bits():
    from det6d_rt import ops

    pt, ct, idx, cnt, ws, bs = make_case([32, 48, 80], m=301, seed=3)
    old = ops.get_num_threads()
    try:
        ops.set_num_threads(1)
        one = ops.mlp_max_hoisted(pt, ct, idx, cnt, ws, bs)
        ops.set_num_threads(3)
        buf = np.full((301, 80), np.nan, np.float32)
        three = ops.mlp_max_hoisted(pt, ct, idx, cnt, ws, bs, out=buf)
    finally:
        ops.set_num_threads(old)
    assert three is buf
    np.testing.assert_array_equal(one, three)
    packed = ops.pack_mlp(ws, bs)
    assert (packed.in_width, packed.out_width, packed.num_layers) == (32, 80, 2)
    np.testing.assert_array_equal(ops.mlp_max_hoisted(pt, ct, idx, cnt, packed), one)
    with pytest.raises(ValueError, match=r"point_terms: expected shape \(N, 32\)"):
        ops.mlp_max_hoisted(pt[:, :16], ct[:, :16], idx, cnt, packed)
    # The AVX2 and scalar paths (FMAs in the same order) must give the AVX-512 kernel's bits.
    code = (
        "import os, sys, numpy as np; sys.path.insert(0, 'tests')\n"
        "from test_runtime_mlp import make_case\n"
        "from det6d_rt import ops\n"
        "if os.environ['DET6D_ISA'] == 'portable': assert not ops.mlp_max_has_fast_path()\n"
        "np.save(sys.argv[1], ops.mlp_max_hoisted(*make_case([32, 48, 80], m=301, seed=3)))\n"
        "np.save(sys.argv[1] + '.k.npy', ops.mlp_max_hoisted(*make_case([2050, 17], n=40, m=6)))\n"
    )
    wide = ops.mlp_max_hoisted(*make_case([2050, 17], n=40, m=6))
    for isa in ("avx2", "portable"):
        out = Path(os.environ.get("TMPDIR", "/tmp")) / f"mlp_{isa}_{os.getpid()}.npy"
        env = child_env(DET6D_ISA=isa)
        subprocess.run([sys.executable, "-c", code, str(out)], cwd=REPO, env=env, check=True)
        try:
            np.testing.assert_array_equal(np.load(out), one, err_msg=isa)
            np.testing.assert_array_equal(np.load(str(out) + ".k.npy"), wide, err_msg=isa)
        finally:
            out.unlink()
            Path(str(out) + ".k.npy").unlink(missing_ok=True)


def test_center_terms_bit_for_bit_numpy():
    from det6d_rt import ops

    rng = np.random.default_rng(5)
    xyz = (rng.normal(size=(77, 3)) * 30).astype(np.float32)
    wx = rng.normal(size=(3, 37)).astype(np.float32)
    want = (xyz[:, 0:1] * wx[0] + xyz[:, 1:2] * wx[1]) + xyz[:, 2:3] * wx[2]
    np.testing.assert_array_equal(ops.center_terms(xyz, wx), want)
    assert ops.center_terms(xyz[:0], wx).shape == (0, 37)
    with pytest.raises(ValueError, match=r"wx: expected shape \(3, C\)"):
        ops.center_terms(xyz, wx.T)


def test_no_layers_is_relu_max_and_empty_inputs():
    from det6d_rt import ops

    pt, ct, idx, cnt, _, _ = make_case([9])
    assert_close(ops.mlp_max_hoisted(pt, ct, idx, cnt, [], []), reference(pt, ct, idx, cnt, [], []))
    assert ops.pack_mlp([], [], c0=9).out_width == 9
    w, b = np.ones((9, 4), np.float32), np.zeros(4, np.float32)
    empty = ops.mlp_max_hoisted(pt, ct[:0], idx[:0], cnt[:0], [w], [b])
    assert empty.shape == (0, 4)
    zero = ops.mlp_max_hoisted(pt[:0], ct, idx, np.zeros_like(cnt), [w], [b])
    assert np.all(zero == 0)


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda a: a.update(idx=a["idx"] + 1000), r"indices: expected values in \[0, 300\)"),
        (lambda a: a.update(cnt=a["cnt"] + 100), r"counts: expected values in \[0, 24\]"),
        (lambda a: a.update(ct=a["ct"][:, :3]), r"center_terms: expected shape \(M, 16\)"),
        (
            lambda a: a.update(ws=[a["ws"][1].T, a["ws"][1]]),
            r"weights\[0\]: expected shape \(16, C\)",
        ),
        (lambda a: a.update(bs=a["bs"][:1]), r"biases: expected one bias per weight"),
        (
            lambda a: a.update(bs=[a["bs"][0][:3], a["bs"][1]]),
            r"biases\[0\]: expected shape \(16,\)",
        ),
        (lambda a: a.update(cnt=a["cnt"][:5]), r"counts: expected shape \(29,\)"),
        (lambda a: a.update(out=np.zeros((29, 31), np.float32)), r"out: expected shape \(29, 32\)"),
    ],
)
def test_errors_name_the_argument(change, match):
    from det6d_rt import ops

    pt, ct, idx, cnt, ws, bs = make_case([16, 16, 32])
    args = dict(pt=pt, ct=ct, idx=idx, cnt=cnt, ws=ws, bs=bs, out=None)
    change(args)
    with pytest.raises(ValueError, match=match):
        ops.mlp_max_hoisted(
            *(args[k] for k in ("pt", "ct", "idx", "cnt", "ws", "bs")), out=args["out"]
        )
    with pytest.raises(TypeError, match="indices: expected an integer array"):
        ops.mlp_max_hoisted(pt, ct, idx.astype(np.float32), cnt, ws, bs)


@pytest.mark.parametrize("bad", [1e-30, 3, None, "w", np.float32(1)])
@pytest.mark.parametrize("which", ["weights", "biases"])
def test_layer_lists_that_are_not_sequences_name_the_argument(bad, which):
    from det6d_rt import ops

    pt, ct, idx, cnt, ws, bs = make_case([16, 16, 32])
    args = {"weights": ws, "biases": bs, which: bad}
    if which == "biases" and bad is None:  # None means "no biases": one per weight is missing
        with pytest.raises(ValueError, match=r"biases: expected one bias per weight \(2\), got 0"):
            ops.mlp_max_hoisted(pt, ct, idx, cnt, ws, None)
        return
    with pytest.raises(TypeError, match=which + r": expected a sequence of float32 arrays \(one "
                       r"per layer\), got " + type(bad).__name__):
        ops.mlp_max_hoisted(pt, ct, idx, cnt, args["weights"], args["biases"])


def test_detector_fused_equals_onnxruntime_path():
    pytest.importorskip("torch")
    pytest.importorskip("onnx")
    import tempfile

    from det6d_export.exporter import export_artifact
    from det6d_export.random_checkpoint import write_random_checkpoint

    from det6d_rt import Detector, ops
    from det6d_rt.data.synthetic import synthetic_scene

    with tempfile.TemporaryDirectory() as d:
        ckpt = write_random_checkpoint(Path(d) / "r.pth", seed=7)
        art = export_artifact(ckpt, out=Path(d) / "a", log=lambda s: None)
        fused = Detector(art, num_threads=2, fused_mlp="all")
        plain = Detector(art, num_threads=2, fused_mlp="none")
        assert not plain._fused
        if ops.mlp_max_has_fast_path():
            assert set(fused._fused) == {"sa0_mlp", "sa1_mlp", "sa2_mlp", "head_mlp"}
        for bad in ("some", 3, ["sa0_mlp", "sa9_mlp"]):
            with pytest.raises(ValueError, match="fused_mlp"):
                Detector(art, num_threads=2, fused_mlp=bad)
        only = Detector(art, num_threads=2, fused_mlp=("sa0_mlp",))
        assert set(only._fused) <= {"sa0_mlp"}
        pts = synthetic_scene(20000, seed=4)
        _, a = fused.run_with_intermediates(pts)
        _, b = plain.run_with_intermediates(pts)
    for key in (
        "sa0_features_pre_agg",
        "sa1_features_pre_agg",
        "sa2_features_pre_agg",
        "head_sa_features",
        "head_box_preds",
    ):
        assert_close(a[key], b[key], rtol=1e-4, atol=1e-4, name=key)
    np.testing.assert_array_equal(a["final_point_indices"], b["final_point_indices"])
    assert int(a["ragged_rows"]) == int(b["ragged_rows"])
