"""The bf16 mode of the fused MLP op (ops.pack_mlp_bf16 + ops.mlp_max_hoisted) against a plain
numpy emulation of the arithmetic written in det6d/mlp.h ("bf16 mode"): operands rounded to
bfloat16 by hand, the exact products summed in float64. Both kernels sum the same products in
float32 in their own order (AMX tiles, VDPBF16PS on AVX512-BF16 CPUs without tiles, or the
portable loop: .ci/run reruns this file with DET6D_ISA=avx2 and portable), so the bound is float32 rounding of the sums, plus one bf16 step of a
hidden value where a sum lands next to a rounding boundary."""

import os

import numpy as np
import pytest

from det6d_rt import ops

from helpers import cpu_flags
from test_mlp_int8 import make_case

F = np.float32


def ref_bf16(v):
    """float32 → the nearest bfloat16 (ties to even), as float32: by hand on the bit pattern."""
    out = np.empty(np.shape(v), F)
    flat = np.asarray(v, F).ravel()
    res = out.ravel()
    for i, x in enumerate(flat):
        u = int(np.array(x, F).view(np.uint32))
        lower = u & 0xFFFF
        u &= 0xFFFF0000
        if lower > 0x8000 or (lower == 0x8000 and (u >> 16) & 1):
            u += 0x10000
        res[i] = np.array(u, np.uint32).view(F)
    return out


def ref_mlp_bf16(pt, ct, idx, cnt, weights, biases):
    """Loops over centres and rows; each layer a float64 sum of the bf16 products."""
    wb = [ref_bf16(w).astype(np.float64) for w in weights]
    out = np.zeros((len(cnt), weights[-1].shape[1]), F)
    for m in range(len(cnt)):
        for r in range(cnt[m]):
            x = ref_bf16(np.maximum(pt[idx[m, r]] - ct[m], F(0)))
            for l, (w, b) in enumerate(zip(wb, biases)):
                y = np.maximum((x.astype(np.float64) @ w).astype(F) + b, F(0))
                x = y if l + 1 == len(wb) else ref_bf16(y)
            out[m] = np.maximum(out[m], x)
    return out


@pytest.mark.parametrize(
    "widths,k",
    # 32-channel k blocks and 32-column output blocks: widths below, at and past them, odd ones
    [((13, 20, 37), 6), ((16, 16, 32), 8), ((3, 8), 4), ((24, 5, 7, 17), 5), ((40, 33), 3),
     ((21, 48, 80), 9), ((64, 96, 33), 40)],
)
def test_matches_the_bf16_emulation(widths, k):
    rng = np.random.default_rng(sum(widths) + k)
    pt, ct, idx, cnt, ws, bs = make_case(rng, n=60, m=23, k=k, widths=widths)
    got = ops.mlp_max_hoisted(pt, ct, idx, cnt, ops.pack_mlp_bf16(ws, bs))
    want = ref_mlp_bf16(pt, ct, idx, cnt, ws, bs)
    assert got.dtype == F and got.shape == want.shape
    assert np.all(got[0] == 0)  # the empty group
    scale = float(np.abs(want).max())
    single = len(ws) == 1  # no hidden layer: no bf16 step inside, float32 sums only
    tol = (2.0 ** -20 if single else 2.0 ** -7) * scale
    np.testing.assert_allclose(got, want, rtol=0, atol=tol)
    # and it is the bf16 computation, not the fp32 one (which differs by ~2^-9 relative)
    f32 = ops.mlp_max_hoisted(pt, ct, idx, cnt, ws, bs)
    assert np.abs(got - f32).max() > 2.0 ** -20 * scale
    assert np.abs(got - f32).max() < 2.0 ** -5 * scale


def test_many_rows_threads_and_out_buffer_agree():
    """Blocks of many centres (the AMX path's 32-row blocks and their tails), 1 and 2 threads,
    and the out= buffer: the same values (each row's sums are independent of the blocking)."""
    rng = np.random.default_rng(5)
    pt, ct, idx, cnt, ws, bs = make_case(rng, n=500, m=300, k=40, widths=(32, 48, 64))
    packed = ops.pack_mlp_bf16(ws, bs)
    prev = ops.get_num_threads()
    try:
        ops.set_num_threads(1)
        one = ops.mlp_max_hoisted(pt, ct, idx, cnt, packed)
        ops.set_num_threads(2)
        two = ops.mlp_max_hoisted(pt, ct, idx, cnt, packed)
    finally:
        ops.set_num_threads(prev)
    np.testing.assert_array_equal(one, two)
    buf = np.full(one.shape, np.nan, F)
    got = ops.mlp_max_hoisted(pt, ct, idx, cnt, packed, out=buf)
    assert got is buf
    np.testing.assert_array_equal(buf, one)
    sub = np.arange(0, 300, 7)
    want = ref_mlp_bf16(pt, ct[sub], idx[sub], cnt[sub], ws, bs)
    np.testing.assert_allclose(one[sub], want, rtol=0, atol=2.0 ** -7 * np.abs(want).max())


def test_non_finite_rows_become_zero_at_the_relu():
    rng = np.random.default_rng(7)
    pt, ct, idx, cnt, ws, bs = make_case(rng, widths=(9, 12))
    pt[idx[1, 0]] = np.nan
    got = ops.mlp_max_hoisted(pt, ct, idx, cnt, ops.pack_mlp_bf16(ws, bs))
    assert np.all(np.isfinite(got))
    want = ref_mlp_bf16(np.nan_to_num(pt, nan=-1e30), ct, idx, cnt, ws, bs)
    np.testing.assert_allclose(got, want, rtol=0, atol=2.0 ** -20 * np.abs(want).max())


def test_bad_arguments_name_themselves():
    rng = np.random.default_rng(3)
    pt, ct, idx, cnt, ws, bs = make_case(rng, widths=(13, 20, 37))
    with pytest.raises(ValueError, match="weights: the bf16 mode expects at least one layer"):
        ops.pack_mlp_bf16([], [], c0=13)
    with pytest.raises(ValueError, match="weights"):
        ops.pack_mlp_bf16([ws[0], ws[0]], bs)
    packed = ops.pack_mlp_bf16(ws, bs)
    assert (packed.in_width, packed.out_width, packed.num_layers) == (13, 37, 2)
    with pytest.raises(ValueError, match="point_terms"):
        ops.mlp_max_hoisted(pt[:, :5], ct[:, :5], idx, cnt, packed)
    bad = idx.copy()
    bad[1, 0] = 10_000
    with pytest.raises(ValueError, match="indices: expected values in \\[0, 40\\)"):
        ops.mlp_max_hoisted(pt, ct, bad, cnt, packed)


def test_path_is_reported():
    """The kernel named is the one the CPU's flags and DET6D_ISA allow (on Linux x86; the tile
    unit also needs the kernel's permission, which a flag cannot show)."""
    path = ops.mlp_bf16_path()
    assert path in ("amx-bf16", "avx512-bf16", "portable")
    flags = cpu_flags()
    if flags is None or "avx512f" not in flags or os.environ.get("DET6D_ISA") in (
            "avx2", "avx2-vnni", "portable"):
        assert path == "portable" or flags is None
        return
    if "avx512_bf16" in flags and "amx_bf16" not in flags:
        assert path == "avx512-bf16"
    if "avx512_bf16" not in flags:
        assert path == "portable"
