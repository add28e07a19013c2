"""The int8 mode of the fused MLP op (ops.pack_mlp_int8 + ops.mlp_max_hoisted) against a plain
numpy emulation of the arithmetic written in det6d/mlp.h ("int8 mode"): bit for bit, on every ISA
path (.ci/run reruns the suite with DET6D_ISA=avx2 and portable; the AVX-VNNI kernel, which no
such pass reaches on an AVX-512 CPU, runs these tests in a child with DET6D_ISA=avx2-vnni)."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from det6d_rt import ops

from helpers import child_env, cpu_flags

REPO = Path(__file__).resolve().parents[1]

F = np.float32
AMAX, WMAX = 127, 64


def ref_quantise_weights(wt):
    """sw[c] = max|wt[:, c]| / 64 (1 for a zero column); wq = clip(rint(wt / sw), -64, 64)."""
    wq = np.zeros(wt.shape, np.int64)
    sw = np.ones(wt.shape[1], F)
    for c in range(wt.shape[1]):
        a = F(0)
        for k in range(wt.shape[0]):
            a = max(a, F(abs(wt[k, c])))
        s = F(a / F(WMAX)) if a > 0 else F(1)
        sw[c] = s
        for k in range(wt.shape[0]):
            wq[k, c] = min(WMAX, max(-WMAX, int(np.rint(F(wt[k, c] / s)))))
    return wq, sw


def ref_q(v, inv):
    """u7 code of a non-negative (or NaN) float32 value."""
    v = F(v) if v > 0 else F(0)  # NaN > 0 is False: NaN becomes 0
    t = F(v * inv)
    return int(np.rint(min(t, F(AMAX))))


def ref_mlp_int8(pt, ct, idx, cnt, weights, biases, scales):
    """Loops over centres, rows and columns; int dot products in Python ints (exact)."""
    quant = [ref_quantise_weights(w) for w in weights]
    inv = [F(F(1) / F(s)) for s in scales]
    mult = [(F(scales[l]) * quant[l][1]).astype(F) for l in range(len(weights))]
    out = np.zeros((len(cnt), weights[-1].shape[1]), F)
    for m in range(len(cnt)):
        for r in range(cnt[m]):
            j = idx[m, r]
            q = [ref_q(F(pt[j, c] - ct[m, c]), inv[0]) for c in range(pt.shape[1])]
            for l, (wq, _) in enumerate(quant):
                last = l + 1 == len(quant)
                nxt = []
                for c in range(wq.shape[1]):
                    acc = sum(q[k] * int(wq[k, c]) for k in range(wq.shape[0]))
                    y = F(F(F(acc) * mult[l][c]) + biases[l][c])
                    y = y if y > 0 else F(0)
                    if last:
                        out[m, c] = max(out[m, c], y)
                    else:
                        nxt.append(ref_q(y, inv[l + 1]))
                q = nxt
    return out


def make_case(rng, n=40, m=9, k=6, widths=(13, 20, 37), spread=1.0):
    pt = (rng.normal(size=(n, widths[0])) * spread).astype(F)
    ct = (rng.normal(size=(m, widths[0])) * 0.5 * spread).astype(F)
    idx = rng.integers(0, n, size=(m, k))
    cnt = rng.integers(0, k + 1, size=m)
    cnt[0] = 0  # an empty group
    cnt[1] = k
    ws = [(rng.normal(size=(a, b)) / np.sqrt(a)).astype(F) for a, b in zip(widths, widths[1:])]
    bs = [(rng.normal(size=b) * 0.1).astype(F) for b in widths[1:]]
    return pt, ct, idx, cnt, ws, bs


@pytest.mark.parametrize(
    "widths,k",
    # widths cover every panel walk: pairs of 16-column panels (32, 33, 80), a lone 16-column panel
    # after pairs (48, 80), 8-column tails (20, 37, 33), narrow layers (5, 7, 8); inputs of 2, 4
    # and 8 octets (16, 32, 64 wide: the kernels' compile-time octet counts) and others
    [((13, 20, 37), 6), ((16, 16, 32), 8), ((3, 8), 4), ((24, 5, 7, 17), 5), ((40, 33), 3),
     ((21, 48, 80), 9), ((64, 32, 40), 7)],
)
def test_matches_numpy_emulation_bit_for_bit(widths, k):
    rng = np.random.default_rng(sum(widths) + k)
    pt, ct, idx, cnt, ws, bs = make_case(rng, widths=widths, k=k)
    # scales small enough that some values saturate at 127 (the clamp is exercised too)
    scales = np.array([0.004 + 0.01 * l for l in range(len(ws))], F)
    packed = ops.pack_mlp_int8(ws, bs, scales)
    got = ops.mlp_max_hoisted(pt, ct, idx, cnt, packed)
    want = ref_mlp_int8(pt, ct, idx, cnt, ws, bs, scales)
    assert got.dtype == F and got.shape == want.shape
    np.testing.assert_array_equal(got, want)
    assert np.all(got[0] == 0)  # the empty group


def test_quantised_weights_and_scales_are_the_documented_ones():
    rng = np.random.default_rng(3)
    _, _, _, _, ws, bs = make_case(rng, widths=(11, 19, 6))
    ws[0][:, 4] = 0  # an all-zero column: scale 1, codes 0
    packed = ops.pack_mlp_int8(ws, bs, np.array([0.1, 0.2], F))
    for l, w in enumerate(ws):
        wq, sw = packed.weights(l)
        rq, rs = ref_quantise_weights(w)
        assert wq.dtype == np.int8 and wq.shape == w.shape
        np.testing.assert_array_equal(wq.astype(np.int64), rq)
        np.testing.assert_array_equal(sw, rs)
        assert np.abs(wq).max() == WMAX
    assert packed.weights(0)[1][4] == 1 and not packed.weights(0)[0][:, 4].any()
    assert packed.act_scale(1) == F(0.2)


def test_many_rows_threads_and_out_buffer_agree():
    """Groups bigger than a block (flushes mid-centre), 1 vs 2 threads, the out= form."""
    rng = np.random.default_rng(11)
    pt, ct, idx, cnt, ws, bs = make_case(rng, n=500, m=300, k=40, widths=(32, 48, 64))
    scales = np.array([0.02, 0.05], F)
    packed = ops.pack_mlp_int8(ws, bs, scales)
    before = ops.get_num_threads()
    try:
        ops.set_num_threads(1)
        one = ops.mlp_max_hoisted(pt, ct, idx, cnt, packed)
        ops.set_num_threads(2)
        buf = np.full((300, 64), 7, F)
        two = ops.mlp_max_hoisted(pt, ct, idx, cnt, packed, out=buf)
    finally:
        ops.set_num_threads(before)
    assert two is buf
    np.testing.assert_array_equal(one, two)
    sub = [0, 1, 2, 299]
    want = ref_mlp_int8(pt, ct[sub], idx[sub], cnt[sub], ws, bs, scales)
    np.testing.assert_array_equal(one[sub], want)


def test_close_to_fp32_with_calibrated_scales():
    """With scales from the rows' own maxima the int8 result tracks the fp32 op (a few % of the
    output range): the mode is a fast approximation, not a different network."""
    rng = np.random.default_rng(5)
    pt, ct, idx, cnt, ws, bs = make_case(rng, n=300, m=120, k=16, widths=(32, 64, 128))
    x = np.maximum(pt[idx[cnt > 0]] - ct[cnt > 0][:, None], 0).reshape(-1, 32)
    h = np.maximum(x @ ws[0] + bs[0], 0)
    scales = np.array([x.max() / AMAX, h.max() / AMAX], F)
    got = ops.mlp_max_hoisted(pt, ct, idx, cnt, ops.pack_mlp_int8(ws, bs, scales))
    want = ops.mlp_max_hoisted(pt, ct, idx, cnt, ws, bs)
    err = np.abs(got - want).max() / np.abs(want).max()
    assert err < 0.03, err
    assert err > 0  # it is quantised


def code_case(rng, codes, widths):
    """One centre per row of `codes` (integer u7 values, scale 1: the gathered codes are exactly
    these), layers of `widths`."""
    m = len(codes)
    pt = np.asarray(codes, F)
    ct = np.zeros((m, pt.shape[1]), F)
    idx = np.arange(m).reshape(m, 1)
    cnt = np.ones(m, np.int64)
    ws = [(rng.normal(size=(a, b)) / np.sqrt(a)).astype(F) for a, b in zip(widths, widths[1:])]
    bs = [(rng.normal(size=b) * 0.1).astype(F) for b in widths[1:]]
    return pt, ct, idx, cnt, ws, bs


def test_small_and_large_code_rows_in_one_block():
    """The AVX2 kernel's short form (int16 sums over blocks of 64 inputs, for tiles whose rows'
    half-block code sums are <= 511) next to the long form, in tiles of small-code rows,
    large-code rows and mixed ones; 200 inputs (three blocks and a partial one), so the layer
    qualifies, and a narrow second layer that does not. Groups of several rows too (the centres
    pool over both forms)."""
    rng = np.random.default_rng(21)
    small = rng.integers(0, 16, size=(40, 200))    # half-block sums <= 15 * 32 = 480
    large = rng.integers(60, 128, size=(20, 200))  # half-block sums >= 1920
    codes = np.concatenate([small[:25], large[:5], small[25:], large[5:]])
    pt, _, idx, cnt, ws, bs = code_case(rng, codes, (200, 40, 16))
    groups = rng.integers(0, len(codes), size=(12, 5))
    gcnt = np.array([5, 3, 1, 5, 4, 2, 5, 5, 1, 3, 5, 0])
    scales = np.array([1.0, 0.05], F)
    packed = ops.pack_mlp_int8(ws, bs, scales)
    for i, c in ((idx, cnt), (groups, gcnt)):
        z = np.zeros((len(c), 200), F)
        got = ops.mlp_max_hoisted(pt, z, i, c, packed)
        np.testing.assert_array_equal(got, ref_mlp_int8(pt, z, i, c, ws, bs, scales))


def edge_row(total, half, width=136):
    """Codes 16 (and one remainder) summing to `total` at the inputs k % 4 in {0, 1} (half 0) or
    {2, 3} (half 1) of the first 64-input block, 7 elsewhere (4 * 7 = 28 per half of the partial
    block at inputs 128-135, 7 * 32 = 224 per half of the second block)."""
    r = np.full(width, 7)
    r[:64] = 0
    ks = [k for k in range(64) if (k % 4 >= 2) == bool(half)]
    for j, k in enumerate(ks[: total // 16]):
        r[k] = 16
    if total % 16:
        r[ks[total // 16]] = total % 16
    return r


def edge_columns_case(rng, rows, cout, col1_bias):
    """One layer on the code rows `rows` (one centre each) whose column 0's weights all quantise
    to +64 and column 1's to -64 (biased by `col1_bias` to stay above the ReLU), the others
    random: the op's output, checked equal to the emulation, and the column scales."""
    codes = np.array(rows)
    pt, ct, idx, cnt, ws, bs = code_case(rng, codes, (codes.shape[1], cout))
    ws[0][:, 0] = 0.5
    ws[0][:, 1] = -0.25
    bs[0][:] = 0
    bs[0][1] = col1_bias
    scales = np.array([1.0], F)
    packed = ops.pack_mlp_int8(ws, bs, scales)
    wq, sw = packed.weights(0)
    assert np.all(wq[:, 0] == WMAX) and np.all(wq[:, 1] == -WMAX)
    got = ops.mlp_max_hoisted(pt, ct, idx, cnt, packed)
    np.testing.assert_array_equal(got, ref_mlp_int8(pt, ct, idx, cnt, ws, bs, scales))
    return got, sw


@pytest.mark.parametrize("cout", [8, 24])
def test_short_form_bound_is_exact_at_the_int16_edge(cout):
    """A column whose weights all quantise to +64 (and one to -64): half a 64-input block of codes
    summing to 511 puts +-32 704 in one int16 lane, inside int16 (one run over the block); 512
    puts +-32 768 there, whose +32 768 an int16 sum would wrap to -32 768 — those rows must not
    run the block at once (they take its half blocks, 256 each). With the bound one higher, column
    0 of the 512 rows would come out 0 (the wrapped sum is negative) instead of the right
    32 768 + 28 * 64 * 2 + ... times mult. 8 output columns: one
    8-column group (the intrinsic kernels); 24: a 16-column panel first (the AVX2 short form's
    3-row tile of it is asm) and an 8-column one."""
    rng = np.random.default_rng(22)
    rows = [edge_row(t, h) for t, h in ((511, 0), (512, 0), (511, 1), (512, 1), (300, 0), (511, 0))]
    rows.append(np.full(136, 15))  # every half-block 480: short form throughout
    rows += [np.full(136, 15), edge_row(511, 1)]  # a third 3-row tile, all short
    got, sw = edge_columns_case(rng, rows, cout, 400.0)
    acc = int(np.sum(rows[1])) * WMAX
    assert got[1, 0] == F(F(acc) * F(sw[0])) and acc > 32768  # the 512 row: no wrap


def half_edge_row(total, kind, rest=2, width=176):
    """Codes summing to `total` at the inputs k % 4 in {0, 1} (kind 0) or {2, 3} (kind 1) of the
    first half block (inputs 0-31: 16 such inputs), `rest` at those of the second half (so the
    block's sum passes 511 where `total` is near it), 0 elsewhere."""
    r = np.zeros(width, np.int64)
    ks = [k for k in range(64) if (k % 4 >= 2) == bool(kind)]
    first, second = ks[:16], ks[16:]
    for j, k in enumerate(first):
        r[k] = total // 16 + (1 if j < total % 16 else 0)
    r[second] = rest
    return r


@pytest.mark.parametrize("cout", [8, 24])
def test_short_runs_follow_each_blocks_codes(cout):
    """The AVX2 short form's runs per tile and block: the whole block where all the tile's rows
    fit it, else each half block that they fit, else octet by octet (kShortOctets in
    mlp_int8.cpp). 176 inputs: two blocks and a partial one of 48 (halves of 32 and 16). Rows: a
    half of 511 (fits; its block, 543, does not), a half of 512 (must go octet by octet: as a half
    its +32 768 would wrap), small codes, codes 127 (nothing fits), the same edges at the other
    lane kind and in the partial block's short second half (in a tile whose other rows fit it),
    codes 15 (every block fits) and 16 (only the halves) — tiles of three rows mixing them, and a
    one-row tile. Weights of columns 0
    and 1 all +64 / -64, so an int16 wrap changes the result."""
    rng = np.random.default_rng(23)
    r5 = half_edge_row(512, 1)
    r5[160:176:4] = r5[161:176:4] = 64  # the partial block's second half: 8 codes 64 = 512
    rows = [half_edge_row(511, 0), half_edge_row(512, 0), np.full(176, 3),
            np.full(176, 127), half_edge_row(511, 1), np.full(176, 5),
            r5, np.full(176, 15), np.full(176, 16),
            half_edge_row(496, 1, rest=1)]
    got, sw = edge_columns_case(rng, rows, cout, 3e5)
    for r in (1, 3, 6):  # the rows whose int16 sums would wrap in a longer run
        acc = int(np.sum(rows[r])) * WMAX
        assert got[r, 0] == F(F(acc) * F(sw[0]))


@pytest.mark.parametrize("widths", [(9, 12), (40, 24, 16)])
def test_non_finite_rows_become_zero_at_the_relu(widths):
    """NaN -> code 0, +inf -> 127, -inf -> 0: in a vector step of 8 channels and a scalar tail
    (9 wide), and in the AVX2 gather's 16-channel steps and its 8-channel step (40 wide)."""
    rng = np.random.default_rng(8)
    pt, ct, idx, cnt, ws, bs = make_case(rng, widths=widths)
    pt[idx[1, 0], 2] = np.nan
    pt[idx[1, 1], 3] = np.inf
    c = widths[0] - 1
    cnt[2] = idx.shape[1]
    pt[idx[2, 0], c] = np.nan
    pt[idx[2, 1], c - 1] = -np.inf
    pt[idx[2, 1], c - 12] = np.nan
    scales = np.full(len(ws), 0.05, F)
    got = ops.mlp_max_hoisted(pt, ct, idx, cnt, ops.pack_mlp_int8(ws, bs, scales))
    np.testing.assert_array_equal(got, ref_mlp_int8(pt, ct, idx, cnt, ws, bs, scales))
    assert np.all(np.isfinite(got))


def test_bad_arguments_name_themselves():
    rng = np.random.default_rng(1)
    pt, ct, idx, cnt, ws, bs = make_case(rng, widths=(13, 20, 37))
    with pytest.raises(ValueError, match="act_scales: expected shape \\(2,\\)"):
        ops.pack_mlp_int8(ws, bs, np.ones(3, F))
    with pytest.raises(ValueError, match="act_scales: expected positive finite"):
        ops.pack_mlp_int8(ws, bs, np.array([0.1, -1], F))
    with pytest.raises(ValueError, match="act_scales: expected positive finite"):
        ops.pack_mlp_int8(ws, bs, np.array([np.nan, 1], F))
    with pytest.raises(ValueError, match="at least one layer"):
        ops.pack_mlp_int8([], [], np.ones(0, F), c0=13)
    with pytest.raises(ValueError, match="weights\\[1\\]: expected shape \\(20, C\\)"):
        ops.pack_mlp_int8([ws[0], ws[0]], bs, np.ones(2, F))
    packed = ops.pack_mlp_int8(ws, bs, np.ones(2, F))
    with pytest.raises(ValueError, match="point_terms: expected shape \\(N, 13\\)"):
        ops.mlp_max_hoisted(pt[:, :5], ct, idx, cnt, packed)
    with pytest.raises(ValueError, match="biases: expected None with a packed MLP"):
        ops.mlp_max_hoisted(pt, ct, idx, cnt, packed, bs)
    bad = idx.copy()
    bad[1, 0] = 10_000
    with pytest.raises(ValueError, match="indices: expected values in \\[0, 40\\)"):
        ops.mlp_max_hoisted(pt, ct, bad, cnt, packed)
    with pytest.raises(ValueError, match="layer: expected 0..1"):
        packed.weights(2)


def _expected_path(flags, isa_cap):
    """The int8 kernel that CPU flags and a DET6D_ISA value allow (det6d/cpu.h)."""
    if isa_cap == "portable" or not {"avx2", "fma", "popcnt"} <= flags:
        return "portable"
    wide = "avx512f" in flags and isa_cap not in ("avx2", "avx2-vnni")
    if wide:
        return "avx512-vnni" if {"avx512_vnni", "avx512bw", "avx512vl"} <= flags else "avx2"
    return "avx-vnni" if "avx_vnni" in flags and isa_cap != "avx2" else "avx2"


def test_path_is_reported():
    """The kernel named is the one the CPU's flags and DET6D_ISA allow (on Linux x86)."""
    path = ops.mlp_int8_path()
    assert path in ("avx512-vnni", "avx-vnni", "avx2", "portable")
    flags = cpu_flags()
    if flags is not None:
        assert path == _expected_path(flags, os.environ.get("DET6D_ISA"))


AVX_VNNI = (cpu_flags() or set()) >= {"avx_vnni", "avx2", "fma"}


@pytest.mark.skipif(not AVX_VNNI or os.environ.get("DET6D_ISA") in ("avx2-vnni", "portable"),
                    reason="needs AVX-VNNI; the child (DET6D_ISA=avx2-vnni) does not rerun itself")
def test_avx_vnni_kernel_gives_the_emulated_bits():
    """This file's and the dense form's int8 tests in a child with DET6D_ISA=avx2-vnni, where the
    AVX-VNNI kernel runs (no short / long form: vpdpbusd sums four products into int32)."""
    env = child_env(DET6D_ISA="avx2-vnni")
    probe = "from det6d_rt import ops; print(ops.mlp_int8_path())"
    got = subprocess.run([sys.executable, "-c", probe], env=env, cwd=REPO, capture_output=True,
                         text=True, check=True)
    assert got.stdout.strip() == "avx-vnni"
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                          "tests/test_mlp_int8.py", "tests/test_mlp_dense.py", "-k", "int8"],
                         env=env, cwd=REPO, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert " passed" in run.stdout and " failed" not in run.stdout
