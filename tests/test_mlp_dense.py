"""The dense form of the fused MLP op (``_ext.mlp_dense``, det6d/mlp.h): the post stages' layers on
plain rows, fp32 (``PackedMlp``) and bf16 (``PackedMlpBf16``), against numpy loops — float64 sums
of the fp32 products, and of the bf16-rounded operands (test_mlp_bf16.ref_bf16) for the bf16 form.
.ci/run reruns this file with DET6D_ISA=avx2 and portable (the other kernel paths)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from det6d_rt import _ext, ops

from helpers import child_env
from test_mlp_bf16 import ref_bf16

REPO = Path(__file__).resolve().parents[1]

F = np.float32


def make_layers(rng, widths):
    ws = [(rng.normal(size=(a, b)) / np.sqrt(a)).astype(F) for a, b in zip(widths, widths[1:])]
    bs = [rng.normal(size=b).astype(F) for b in widths[1:]]
    return ws, bs


def ref_dense(x, ws, bs, relu_last, bf16=False, prefix=0):
    """Row by row: each layer a float64 sum of the products, ReLU on the hidden layers (and on the
    last when relu_last); bf16: the row and every weight rounded first, each hidden output too —
    but the first `prefix` input channels of layer 0 and their weights, kept float32."""
    rnd = ref_bf16 if bf16 else (lambda v: np.asarray(v, F))
    wr = [rnd(w).astype(np.float64) for w in ws]
    w0 = np.asarray(ws[0], np.float64)
    out = np.zeros((x.shape[0], ws[-1].shape[1]), F)
    for m in range(x.shape[0]):
        h = rnd(x[m])
        h[:prefix] = x[m, :prefix]
        for l, (w, b) in enumerate(zip(wr, bs)):
            if l == 0 and prefix:
                w = np.concatenate([w0[:prefix], w[prefix:]])
            y = (h.astype(np.float64) @ w).astype(F) + b
            last = l + 1 == len(wr)
            if not last or relu_last:
                y = np.maximum(y, F(0))
            h = y if last else rnd(y)
        out[m] = h
    return out


@pytest.mark.parametrize("bf16", [False, True])
@pytest.mark.parametrize(
    "m,widths",
    # rows below / at / past the 32-row AMX blocks and the 96-row worker blocks; widths that are
    # not multiples of the 16-lane panels or 32-channel k blocks; one layer and several
    [(1, (3, 5)), (31, (67, 64)), (97, (13, 40, 1)), (130, (128, 64, 32, 1)), (64, (259, 3)),
     # one layer on <= 8 inputs (SA layer 0's terms) takes a direct row path: two panels and a
     # 16-lane tail, rows on both threads
     (5000, (4, 83)), (7, (8, 16))],
)
def test_matches_the_numpy_loop(m, widths, bf16):
    rng = np.random.default_rng(m + sum(widths))
    ws, bs = make_layers(rng, widths)
    x = (rng.normal(size=(m, widths[0])) * 10).astype(F)  # negative inputs stay negative
    packed = (_ext.PackedMlpBf16 if bf16 else _ext.PackedMlp)(widths[0], ws, bs)
    for relu_last in (True, False):
        got = _ext.mlp_dense(x, packed, relu_last)
        want = ref_dense(x, ws, bs, relu_last, bf16)
        assert got.dtype == F and got.shape == (m, widths[-1])
        scale = float(np.abs(want).max())
        tol = 2.0 ** -7 if bf16 and len(ws) > 1 else 2.0 ** -18
        np.testing.assert_allclose(got, want, rtol=0, atol=tol * scale)
        if not relu_last:
            assert (got < 0).any()  # the last layer is not ReLU'd
    if bf16 and ops.mlp_bf16_path() != "portable":
        # it is the bf16 arithmetic, not fp32's
        f32 = _ext.mlp_dense(x, _ext.PackedMlp(widths[0], ws, bs), False)
        assert np.abs(_ext.mlp_dense(x, packed, False) - f32).max() > 2.0 ** -20 * scale


@pytest.mark.parametrize("bf16", [False, True])
def test_parts_threads_and_the_fused_op_agree(bf16):
    """Parts side by side give the concatenated rows' bits; 1 and 2 threads the same bits; and the
    fp32 dense form equals the fused op on one-row groups of the same (non-negative) rows."""
    rng = np.random.default_rng(11)
    ws, bs = make_layers(rng, (70, 48, 33))
    x = np.abs(rng.normal(size=(300, 70))).astype(F)
    packed = (_ext.PackedMlpBf16 if bf16 else _ext.PackedMlp)(70, ws, bs)
    whole = _ext.mlp_dense(x, packed, True)
    parts = [np.ascontiguousarray(x[:, :3]), np.ascontiguousarray(x[:, 3:40]),
             np.ascontiguousarray(x[:, 40:])]
    np.testing.assert_array_equal(_ext.mlp_dense(parts, packed, True), whole)
    prev = ops.get_num_threads()
    try:
        ops.set_num_threads(1)
        one = _ext.mlp_dense(x, packed, True)
    finally:
        ops.set_num_threads(prev)
    np.testing.assert_array_equal(one, whole)
    # the fused op's rows are relu(point_terms[j] - centre_terms[m]): x itself for zero centres
    idx = np.arange(300, dtype=np.int64)[:, None]
    pooled = ops.mlp_max_hoisted(x, np.zeros_like(x), idx, np.ones(300, np.int64), packed)
    np.testing.assert_array_equal(pooled, whole)


@pytest.mark.parametrize("bf16", [False, True])
@pytest.mark.parametrize("m,widths,split", [
    (300, (67, 192), [64, 64, 64]),        # a layer's next terms (block path)
    (5000, (4, 64), [16, 16, 32]),         # SA layer 0's terms (the direct row path)
    (50, (4, 40), [13, 27]),               # runs that start inside a 16-lane group
    (97, (70, 48, 33), [1, 30, 2]),        # a chain with hidden layers
])
def test_split_outputs_equal_one_pack_per_run(m, widths, split, bf16):
    """split=[w_0, ...]: the output columns as one array per run, bit for bit the output of a pack
    of each run's columns alone (what the runtime did before: one call per scale)."""
    rng = np.random.default_rng(m)
    ws, bs = make_layers(rng, widths)
    x = (rng.normal(size=(m, widths[0])) * 5).astype(F)
    parts = [np.ascontiguousarray(x[:, :3]), np.ascontiguousarray(x[:, 3:])]
    Pack = _ext.PackedMlpBf16 if bf16 else _ext.PackedMlp
    kw = {"fp32_prefix": 3} if bf16 and widths[0] > 3 else {}
    got = _ext.mlp_dense(parts, Pack(widths[0], ws, bs, **kw), False, split)
    assert isinstance(got, list) and len(got) == len(split)
    edges = np.cumsum([0] + split)
    for g, lo, hi in zip(got, edges[:-1], edges[1:]):
        one = Pack(widths[0], ws[:-1] + [np.ascontiguousarray(ws[-1][:, lo:hi])],
                   bs[:-1] + [np.ascontiguousarray(bs[-1][lo:hi])], **kw)
        assert g.shape == (m, hi - lo) and g.flags.c_contiguous
        np.testing.assert_array_equal(g, _ext.mlp_dense(parts, one, False))
    whole = _ext.mlp_dense(parts, Pack(widths[0], ws, bs, **kw), False)
    np.testing.assert_array_equal(np.concatenate(got, axis=1), whole)
    for bad in ([widths[-1] + 1], [0, widths[-1]], []):
        with pytest.raises(ValueError, match="split"):
            _ext.mlp_dense(parts, Pack(widths[0], ws, bs, **kw), False, bad)


@pytest.mark.parametrize("m,widths,prefix", [(40, (67, 64), 3), (97, (259, 512), 3),
                                             (33, (20, 40, 5), 7)])
def test_an_fp32_prefix_keeps_its_channels_exact(m, widths, prefix):
    """xyz-like inputs (tens of metres) ahead of the features: with the prefix their products
    are float32 (the bound is fp32 rounding of the xyz part, not bf16's 2^-9 of it)."""
    rng = np.random.default_rng(m)
    ws, bs = make_layers(rng, widths)
    x = rng.normal(size=(m, widths[0])).astype(F)
    x[:, :prefix] *= 70.0  # large coordinates
    packed = _ext.PackedMlpBf16(widths[0], ws, bs, fp32_prefix=prefix)
    assert packed.fp32_prefix == prefix
    parts = [np.ascontiguousarray(x[:, :2]), np.ascontiguousarray(x[:, 2:])]  # a part straddles
    got = _ext.mlp_dense(parts, packed, False)
    want = ref_dense(x, ws, bs, False, bf16=True, prefix=prefix)
    plain = ref_dense(x, ws, bs, False, bf16=True)  # the same without the prefix
    contrib = np.abs(x[:, :prefix].astype(np.float64) @ ws[0][:prefix].astype(np.float64)).max()
    tol = (2.0 ** -7 if len(ws) > 1 else 2.0 ** -18) * float(np.abs(want).max())
    np.testing.assert_allclose(got, want, rtol=0, atol=tol)
    if len(ws) == 1:
        assert np.abs(plain - want).max() > 2.0 ** -12 * contrib  # it is not the all-bf16 result
    with pytest.raises(ValueError, match="for the dense form only"):
        idx = np.zeros((m, 1), np.int64)
        ops.mlp_max_hoisted(x, np.zeros_like(x), idx, np.ones(m, np.int64), packed)


ISA_CASES = {"blocks": (300, (67, 40, 33)), "direct": (4100, (4, 83))}


def _isa_case(name):
    m, widths = ISA_CASES[name]
    rng = np.random.default_rng(3)
    ws, bs = make_layers(rng, widths)
    x = (rng.normal(size=(m, widths[0])) * 5).astype(F)
    return [np.ascontiguousarray(x[:, :3]), np.ascontiguousarray(x[:, 3:])], ws, bs


@pytest.mark.parametrize("case", sorted(ISA_CASES))
def test_fp32_form_gives_the_same_bits_on_every_isa_path(case):
    """FMAs in k order on every path (as the fused op): AVX2 and portable give AVX-512's bits —
    for the direct row path of one layer on a few inputs (SA layer 0's terms) too, which the
    portable path runs through the blocks."""
    parts, ws, bs = _isa_case(case)
    c0 = ws[0].shape[0]
    here = _ext.mlp_dense(parts, _ext.PackedMlp(c0, ws, bs), False)
    code = ("import sys, numpy as np; sys.path.insert(0, 'tests')\n"
            "from test_mlp_dense import _isa_case\n"
            "from det6d_rt import _ext\n"
            f"parts, ws, bs = _isa_case({case!r})\n"
            f"np.save(sys.argv[1], _ext.mlp_dense(parts, _ext.PackedMlp({c0}, ws, bs), False))\n")
    for isa in ("avx2", "portable"):
        out = Path(os.environ.get("TMPDIR", "/tmp")) / f"dense_{isa}_{case}_{os.getpid()}.npy"
        subprocess.run([sys.executable, "-c", code, str(out)], cwd=REPO,
                       env=child_env(DET6D_ISA=isa), check=True)
        try:
            np.testing.assert_array_equal(np.load(out), here, err_msg=isa)
        finally:
            out.unlink()


@pytest.mark.parametrize("m,widths,split", [
    (7, (13, 20, 37), None), (300, (128, 64), None), (97, (40, 33, 48), [16, 32]),
    (260, (70, 8), [3, 5])])
def test_int8_form_is_the_emulated_quantised_arithmetic(m, widths, split):
    """PackedMlpInt8: each row quantised as the fused op quantises its rows (a negative value
    counts as 0), every layer ReLU'd — bit for bit the numpy emulation of the int8 mode on one-row
    groups against zero centres (test_mlp_int8.ref_mlp_int8), whatever the parts and the split."""
    from test_mlp_int8 import ref_mlp_int8

    rng = np.random.default_rng(m + len(widths))
    ws, bs = make_layers(rng, widths)
    x = rng.normal(size=(m, widths[0])).astype(F)  # about half negative: they count as 0
    scales = np.array([0.01 + 0.005 * l for l in range(len(ws))], F)
    packed = ops.pack_mlp_int8(ws, bs, scales)
    parts = [np.ascontiguousarray(x[:, :5]), np.ascontiguousarray(x[:, 5:])]
    got = _ext.mlp_dense(parts, packed, True, split)
    got = np.concatenate(got, axis=1) if split else got
    idx = np.arange(m)[:, None]
    want = ref_mlp_int8(x, np.zeros_like(x), idx, np.ones(m, np.int64), ws, bs, scales)
    np.testing.assert_array_equal(got, want)
    assert (got > 0).any()


def ref_dense_int8(x, ws, bs, scales, relu_last, k32=0):
    """The int8 dense form written out (loops, Python ints): channels k32.. quantised, hidden
    layers as the fused op's (ReLU, codes), the last layer's y = float(acc) * mult + bias, then
    y + x_k * w_k for each prefix channel k in order (a product, then a sum), then the ReLU when
    relu_last."""
    from test_mlp_int8 import ref_q, ref_quantise_weights

    quant = [ref_quantise_weights(w[k32:] if l == 0 else w) for l, w in enumerate(ws)]
    inv = [F(F(1) / F(s)) for s in scales]
    out = np.zeros((x.shape[0], ws[-1].shape[1]), F)
    for r in range(x.shape[0]):
        q = [ref_q(F(v), inv[0]) for v in x[r, k32:]]
        for l, (wq, sw) in enumerate(quant):
            mult = F(scales[l]) * sw
            last = l + 1 == len(quant)
            nxt = []
            for c in range(wq.shape[1]):
                acc = sum(q[k] * int(wq[k, c]) for k in range(wq.shape[0]))
                y = F(F(F(acc) * F(mult[c])) + bs[l][c])
                if not last:
                    nxt.append(ref_q(y if y > 0 else F(0), inv[l + 1]))
                    continue
                for k in range(k32):
                    y = F(y + F(x[r, k] * ws[0][k, c]))
                out[r, c] = (y if y > 0 else F(0)) if relu_last else y
            q = nxt
    return out


@pytest.mark.parametrize("widths,k32,relu_last,split,parts_at", [
    ((13, 20, 37), 0, False, None, (5,)),   # a linear last layer after a hidden one
    ((40, 33), 0, False, [16, 17], (8,)),
    ((67, 48), 3, False, [16, 32], (3,)),   # hoisted terms: [xyz, features], a split per scale
    ((67, 48), 3, True, None, (3,)),        # prefix, then the ReLU
    ((20, 9), 5, False, None, (3, 7)),      # a prefix ending inside a part
    ((131, 40), 3, False, None, (3,)),
])
def test_int8_linear_last_layer_and_fp32_prefix(widths, k32, relu_last, split, parts_at):
    """The int8 dense form with a linear last layer (relu_last False: y stored, negatives kept)
    and an fp32 prefix (the first k32 channels float32, their products added after the quantised
    sum): bit for bit the emulation on every ISA path (.ci/run reruns this file per path), with
    prefix values far outside the quantised channels' range (xyz of ~70 m)."""
    rng = np.random.default_rng(sum(widths) + k32)
    ws, bs = make_layers(rng, widths)
    m = 45
    x = rng.normal(size=(m, widths[0])).astype(F)
    x[:, :k32] = rng.uniform(-70, 70, size=(m, k32)).astype(F)
    scales = np.array([0.02 + 0.01 * l for l in range(len(ws))], F)
    packed = ops.pack_mlp_int8(ws, bs, scales, fp32_prefix=k32)
    assert packed.fp32_prefix == k32 and packed.in_width == widths[0]
    cuts = [0, *parts_at, widths[0]]
    parts = [np.ascontiguousarray(x[:, a:b]) for a, b in zip(cuts, cuts[1:])]
    got = _ext.mlp_dense(parts, packed, relu_last, split)
    got = np.concatenate(got, axis=1) if split else got
    want = ref_dense_int8(x, ws, bs, scales, relu_last, k32)
    np.testing.assert_array_equal(got, want)
    assert (got < 0).any() != relu_last
    if k32:  # the prefix is not quantised: its contribution is in float32
        wq0, _ = packed.weights(0)
        assert wq0.shape == (widths[0] - k32, widths[1])


def test_no_rows_and_bad_arguments():
    rng = np.random.default_rng(2)
    ws, bs = make_layers(rng, (8, 4))
    for packed in (_ext.PackedMlp(8, ws, bs), _ext.PackedMlpBf16(8, ws, bs)):
        assert _ext.mlp_dense(np.zeros((0, 8), F), packed, True).shape == (0, 4)
        with pytest.raises(ValueError, match=r"x\[0\]: expected shape \(M, C\), got \(3,\)"):
            _ext.mlp_dense(np.zeros(3, F), packed, True)
        with pytest.raises(ValueError, match=r"x: expected 8 columns in all .*got 7"):
            _ext.mlp_dense(np.zeros((2, 7), F), packed, True)
        with pytest.raises(ValueError, match=r"x\[1\]: expected shape \(M, C\) with the rows of "
                                             r"x\[0\], got \(3, 5\)"):
            _ext.mlp_dense([np.zeros((2, 3), F), np.zeros((3, 5), F)], packed, True)
        with pytest.raises(ValueError, match=r"x\[0\]: expected a C-contiguous float32 array"):
            _ext.mlp_dense(np.zeros((2, 8)), packed, True)
    with pytest.raises(ValueError, match=r"fp32_prefix: expected 0 <= k < 8 \(the input width\), "
                                         r"got 8"):
        _ext.PackedMlpBf16(8, ws, bs, fp32_prefix=8)
    with pytest.raises(ValueError, match="the dense form expects >= 1 layer"):
        _ext.mlp_dense(np.zeros((2, 8), F), _ext.PackedMlp(8, [], []), True)
    sc = np.array([0.1], F)
    with pytest.raises(ValueError, match=r"fp32_prefix: expected 0 <= k < 8 \(the input width\), "
                                         r"got 8"):
        ops.pack_mlp_int8(ws, bs, sc, fp32_prefix=8)
    ws2, bs2 = make_layers(rng, (8, 4, 3))
    with pytest.raises(ValueError, match="fp32_prefix: expected one layer .*got 2 layers"):
        ops.pack_mlp_int8(ws2, bs2, np.array([0.1, 0.1], F), fp32_prefix=3)
    pre = ops.pack_mlp_int8(ws, bs, sc, fp32_prefix=3)
    with pytest.raises(ValueError, match=r"an fp32 prefix \(3 channels\) is for the dense form"):
        ops.mlp_max_hoisted(np.zeros((4, 8), F), np.zeros((1, 8), F), np.zeros((1, 2), np.int64),
                            np.ones(1, np.int64), pre)
    with pytest.raises(TypeError, match="mlp: expected a PackedMlp, PackedMlpBf16 or "
                                        "PackedMlpInt8, got list"):
        _ext.mlp_dense(np.zeros((2, 8), F), [ws, bs], True)
