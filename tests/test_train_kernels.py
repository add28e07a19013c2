"""The fused C++ kernels of the training step (det6d_rt.model.ragged with set_kernels("fused")):
BatchNorm + ReLU on rows, segment max with arg-max, the hoisted gather, forward and backward.

Each kernel against a float64 numpy loop (the definition), against the torch ops it replaces
(F.batch_norm + relu, SegmentMax, index_select) through autograd, for determinism (two runs and
1 vs 2 threads give the same bits) and for its argument errors. Sizes cross the kernels' row
partitions (2048 rows per part) so the multi-part reductions are exercised.
"""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from det6d_rt import _ext, ops  # noqa: E402
from det6d_rt.model import ragged  # noqa: E402

F = torch.nn.functional
U32 = 2.0 ** -24


@pytest.fixture(autouse=True)
def _fused_two_threads():
    prev = _ext.get_num_threads()
    ops.set_num_threads(2)
    with ragged.use_kernels("fused"):
        yield
    ops.set_num_threads(prev)


def _groups(counts, n_src, rng):
    """RaggedGroups of one frame: centre m has counts[m] distinct hits among n_src points."""
    k = max(1, int(max(counts)) if len(counts) else 1)
    idx = np.zeros((len(counts), k), np.int64)
    for m, c in enumerate(counts):
        idx[m, :c] = rng.choice(n_src, size=c, replace=False)
    return ragged.ragged_groups([idx], [np.asarray(counts, np.int64)], n_src, "cpu")


def _bn(c, rng, momentum=0.1):
    bn = torch.nn.BatchNorm1d(c, momentum=momentum)
    with torch.no_grad():
        bn.weight.copy_(torch.from_numpy(rng.uniform(0.5, 1.5, c).astype(np.float32)))
        bn.bias.copy_(torch.from_numpy(rng.uniform(-0.3, 0.3, c).astype(np.float32)))
        bn.running_mean.copy_(torch.from_numpy(rng.uniform(-0.2, 0.2, c).astype(np.float32)))
        bn.running_var.copy_(torch.from_numpy(rng.uniform(0.5, 2.0, c).astype(np.float32)))
    return bn


# ------------------------------------------------------------------ numpy float64 references


def _bn_ref(y, w, b, eps, relu, go, mask=None):
    """Loop reference of train-mode BN (+ ReLU): out, mean, biased var, dy, dw, db. `mask`: the
    ReLU's pass mask to use in the backward (default: pre-activation > 0 in float64)."""
    t, c = y.shape
    y = y.astype(np.float64)
    out = np.zeros((t, c))
    mean, var = np.zeros(c), np.zeros(c)
    dy, dw, db = np.zeros((t, c)), np.zeros(c), np.zeros(c)
    for q in range(c):
        col = y[:, q]
        mu = sum(col) / t
        v = sum((x - mu) ** 2 for x in col) / t
        inv = 1.0 / np.sqrt(v + eps)
        xhat = [(x - mu) * inv for x in col]
        pre = [xh * w[q] + b[q] for xh in xhat]
        keep = [pre[r] > 0 if mask is None else mask[r, q] for r in range(t)]
        g = [go[r, q] if (not relu or keep[r]) else 0.0 for r in range(t)]
        for r in range(t):
            out[r, q] = max(pre[r], 0.0) if relu else pre[r]
        mean[q], var[q] = mu, v
        db[q] = sum(g)
        dw[q] = sum(g[r] * xhat[r] for r in range(t))
        for r in range(t):  # d/dy of w·x̂ + b through mean and var
            dy[r, q] = w[q] * inv * (g[r] - db[q] / t - xhat[r] * dw[q] / t)
    return out, mean, var, dy, dw, db


def _segmax_ref(x, offsets, up):
    """Loop reference: max, first arg-max row (first NaN when the max is NaN), -1 when empty;
    the gradient routed to the arg-max row."""
    s, c = len(offsets) - 1, x.shape[1]
    out = np.zeros((s, c), np.float32)
    arg = np.full((s, c), -1, np.int64)
    grad = np.zeros(x.shape, np.float32)
    for i in range(s):
        for q in range(c):
            best = -1
            for r in range(offsets[i], offsets[i + 1]):
                if best < 0:
                    best = r
                elif np.isnan(x[best, q]):
                    break
                elif np.isnan(x[r, q]) or x[r, q] > x[best, q]:
                    best = r
            if best >= 0:
                out[i, q], arg[i, q] = x[best, q], best
                grad[best, q] = up[i, q]
    return out, arg, grad


def _gather_ref(p, q, src, offsets, up):
    t, c = len(src), p.shape[1]
    rows = np.zeros((t, c), np.float32)
    dp, dq = np.zeros(p.shape), np.zeros(q.shape)
    for s in range(len(offsets) - 1):
        for r in range(offsets[s], offsets[s + 1]):
            rows[r] = p[src[r]] - q[s]  # one float32 subtraction, as the kernel
            dp[src[r]] += up[r]
            dq[s] -= up[r]
    return rows, dp, dq


# ------------------------------------------------------------------ BatchNorm + ReLU


@pytest.mark.parametrize("t,c,relu,loc,scale", [
    (2, 3, True, 5, 2), (7, 5, False, 5, 2), (37, 9, True, 5, 2), (4500, 3, True, 5, 2),
    (5000, 2, True, 300, 0.05),  # mean 6000 std: E[y²] - E[y]² would cancel; centred sums do not
])
def test_bn_rows_against_numpy_loop(t, c, relu, loc, scale):
    rng = np.random.default_rng(t + c)
    y = (rng.normal(size=(t, c)) * scale + loc).astype(np.float32)
    w = rng.uniform(0.5, 1.5, c).astype(np.float32)
    b = rng.uniform(-0.5, 0.5, c).astype(np.float32)
    go = rng.normal(size=(t, c)).astype(np.float32)
    out, mean, var = _ext.batch_norm_rows_train(y, w, b, 1e-5, relu)
    dy, dw, db = _ext.batch_norm_rows_backward(go, y, mean, var, w, b, 1e-5, relu)
    # the kernel's own ReLU mask: pre-activations within float32 rounding of 0 may fall either way
    r_out, r_mean, r_var, r_dy, r_dw, r_db = _bn_ref(y, w, b, 1e-5, relu, go, mask=out > 0)
    # float32 sums over blocks of 16 centred rows, added in float64: ~16 u relative
    np.testing.assert_allclose(mean, r_mean, rtol=0, atol=32 * U32 * np.abs(y).max())
    np.testing.assert_allclose(var, r_var, rtol=64 * U32, atol=0)
    # out = y·a + b in float32 (as torch's kernel): terms of size |y|·|a| cancel to the output
    inv = 1.0 / np.sqrt(r_var + 1e-5)
    a = np.abs(w) * inv
    np.testing.assert_allclose(out, r_out, rtol=0,
                               atol=16 * U32 * (np.abs(y).max() * a.max() + np.abs(r_out).max()))
    if relu:  # the mask is the forward's ReLU: gradients only where it cut carry nothing
        cut = np.where(out > 0, 0.0, go).astype(np.float32)
        assert cut.any()
        dy0, dw0, db0 = _ext.batch_norm_rows_backward(cut, y, mean, var, w, b, 1e-5, relu)
        assert not dy0.any() and not dw0.any() and not db0.any()
    np.testing.assert_allclose(db, r_db, rtol=1e-6, atol=1e-6 * t)
    np.testing.assert_allclose(dw, r_dw, rtol=1e-5, atol=1e-5 * np.sqrt(t))
    # dy is a difference of terms of size w·invstd·|g| (they cancel exactly at T = 2), and
    # (y - mean) is formed in float32 from values of size |y|
    term = float(a.max() * np.abs(go).max())
    proj = float(np.max(a * inv * np.abs(r_dw) / t))
    np.testing.assert_allclose(dy, r_dy, rtol=0,
                               atol=16 * U32 * (term + np.abs(y).max() * proj))


@pytest.mark.parametrize("relu", [True, False])
def test_bn_rows_against_torch_autograd(relu):
    """batch_norm_rows with the fused kernel vs the torch path (F.batch_norm + relu) on the same
    module state: outputs, all three gradients, running statistics, num_batches_tracked."""
    rng = np.random.default_rng(5)
    t, c = 5000, 7
    y0 = torch.from_numpy((rng.normal(size=(t, c)) * 3 - 2).astype(np.float32))
    up = torch.from_numpy(rng.normal(size=(t, c)).astype(np.float32))
    res = {}
    for kind in ("fused", "torch"):
        bn = _bn(c, np.random.default_rng(1)).train()
        y = y0.clone().requires_grad_(True)
        with ragged.use_kernels(kind):
            out = ragged.batch_norm_rows(bn, y, relu=relu)
        (out * up).sum().backward()
        res[kind] = (out.detach(), y.grad, bn.weight.grad, bn.bias.grad, bn.running_mean,
                     bn.running_var, bn.num_batches_tracked)
    f, r = res["fused"], res["torch"]
    scale = float(r[0].abs().max())
    torch.testing.assert_close(f[0], r[0], rtol=0, atol=16 * U32 * scale)
    torch.testing.assert_close(f[1], r[1], rtol=0, atol=1e-5 * float(r[1].abs().max()))
    torch.testing.assert_close(f[2], r[2], rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(f[3], r[3], rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(f[4], r[4], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(f[5], r[5], rtol=1e-6, atol=1e-6)
    assert int(f[6]) == int(r[6]) == 1
    assert bool((f[0] >= 0).all()) == relu


def test_bn_rows_float64_gradients():
    """The fused float32 gradients against torch's float64 autograd (the gradcheck reference)."""
    rng = np.random.default_rng(6)
    t, c = 300, 5
    y0 = rng.normal(size=(t, c)) + 1.0
    up = rng.normal(size=(t, c))
    bn32 = _bn(c, np.random.default_rng(2))
    bn64 = _bn(c, np.random.default_rng(2)).double()
    y32 = torch.tensor(y0, dtype=torch.float32, requires_grad=True)
    y64 = torch.tensor(y0.astype(np.float32).astype(np.float64), requires_grad=True)
    out32 = ragged.batch_norm_rows(bn32, y32, relu=True)
    out64 = ragged.batch_norm_rows(bn64, y64, relu=True)  # float64: the torch path
    (out32 * torch.tensor(up, dtype=torch.float32)).sum().backward()
    (out64 * torch.tensor(up)).sum().backward()
    for a, e in ((out32, out64), (y32.grad, y64.grad), (bn32.weight.grad, bn64.weight.grad),
                 (bn32.bias.grad, bn64.bias.grad)):
        e = e.detach().numpy()
        np.testing.assert_allclose(a.detach().double().numpy(), e, rtol=0,
                                   atol=64 * U32 * t ** 0.5 * (np.abs(e).max() + 1e-3))


def test_bn_rows_momentum_none_is_the_cumulative_average():
    rng = np.random.default_rng(7)
    c = 4
    batches = [torch.from_numpy(rng.normal(size=(50 + 10 * i, c)).astype(np.float32) + i)
               for i in range(3)]
    stats = {}
    for kind in ("fused", "torch"):
        bn = _bn(c, np.random.default_rng(3), momentum=None).train()
        with ragged.use_kernels(kind), torch.no_grad():
            for x in batches:
                ragged.batch_norm_rows(bn, x, relu=True)
        stats[kind] = (bn.running_mean.clone(), bn.running_var.clone(),
                       int(bn.num_batches_tracked))
    want_mean = np.mean([x.double().mean(0).numpy() for x in batches], axis=0)
    want_var = np.mean([x.double().var(0, unbiased=True).numpy() for x in batches], axis=0)
    for kind in ("fused", "torch"):
        m, v, n = stats[kind]
        assert n == 3
        np.testing.assert_allclose(m.numpy(), want_mean, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(v.numpy(), want_var, rtol=1e-5, atol=1e-6)


def test_bn_rows_eval_and_unusual_cases_keep_the_torch_path():
    """Eval mode is bit-identical to F.batch_norm; float64, T = 1 (torch's error), no-affine BN
    and a subclass run the torch path."""
    rng = np.random.default_rng(8)
    x = torch.from_numpy(rng.normal(size=(40, 6)).astype(np.float32))
    bn = _bn(6, rng).eval()
    want = F.relu(F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, False,
                               0.0, bn.eps))
    assert torch.equal(ragged.batch_norm_rows(bn, x, relu=True), want)
    bn.train()
    with pytest.raises(ValueError, match="Expected more than 1 value per channel"):
        ragged.batch_norm_rows(bn, x[:1], relu=True)
    plain = torch.nn.BatchNorm1d(6, affine=False).train()
    ref = torch.nn.BatchNorm1d(6, affine=False).train()
    assert torch.equal(ragged.batch_norm_rows(plain, x), ref(x))

    class Odd(torch.nn.BatchNorm1d):
        pass

    odd, ref = Odd(6).train(), torch.nn.BatchNorm1d(6).train()
    assert torch.equal(ragged.batch_norm_rows(odd, x), ref(x))
    assert torch.equal(odd.running_var, ref.running_var)


# ------------------------------------------------------------------ segment max


def _segmax_inputs(rng, counts, c, ties=False):
    g = _groups(counts, max(1, max(counts, default=0)) + 3, rng)
    x = rng.normal(size=(g.rows, c)).astype(np.float32)
    if ties and g.rows:
        x[::3] = np.round(x[::3])  # repeated values, some at the max
        x[1::3] = np.round(x[1::3])
        x[: g.rows // 2, 0] = 0.0  # a whole channel of equal rows in the first segments
    return g, x


@pytest.mark.parametrize("counts,c,ties", [
    ([3, 0, 2, 5], 4, False),   # an empty segment
    ([1], 1, False),            # T = 1
    ([0, 0], 3, False),         # T = 0: every segment empty
    ([4, 6, 0, 6, 1], 7, True),  # ties, C odd
    ([9] * 700, 65, True),       # > 2048 rows (several thread parts), C over a 64-channel block
])
def test_segment_max_against_numpy_loop_and_torch(counts, c, ties):
    rng = np.random.default_rng(len(counts) * 7 + c)
    g, x = _segmax_inputs(rng, counts, c, ties)
    up = rng.normal(size=(len(counts), c)).astype(np.float32)
    off = g.offsets.numpy()
    r_out, r_arg, r_grad = _segmax_ref(x, off, up)
    out, arg = _ext.segment_max(x, off, None, True)
    np.testing.assert_array_equal(out, r_out)
    np.testing.assert_array_equal(arg, r_arg)
    np.testing.assert_array_equal(_ext.segment_max_backward(up, arg, off, g.rows), r_grad)
    res = {}
    for kind in ("fused", "torch"):
        xt = torch.from_numpy(x).requires_grad_(True)
        with ragged.use_kernels(kind):
            o = ragged.segment_max(xt, g)
        o.backward(torch.from_numpy(up))
        res[kind] = (o.detach(), xt.grad)
    for a, e in zip(res["fused"], res["torch"]):
        assert torch.equal(a, e)
    np.testing.assert_array_equal(res["fused"][1].numpy(), r_grad)


def test_segment_max_nan_rule():
    """A NaN in a segment propagates to its max (as numpy's max) and its first NaN row is the
    arg-max; the other channels and segments are unaffected."""
    x = np.array([[1, 5], [np.nan, 2], [3, np.nan], [np.nan, 1], [4, 0]], np.float32)
    off = np.array([0, 4, 5])
    out, arg = _ext.segment_max(x, off, None, True)
    assert np.isnan(out[0]).all() and arg[0].tolist() == [1, 2]
    assert out[1].tolist() == [4, 0] and arg[1].tolist() == [4, 4]
    np.testing.assert_array_equal(_ext.segment_max(x, off), out)  # same rule without arg-max
    np.testing.assert_array_equal(out, _segmax_ref(x, off, np.zeros((2, 2)))[0])


def test_segment_max_without_grad_returns_no_arg():
    rng = np.random.default_rng(9)
    g, x = _segmax_inputs(rng, [3, 2], 3)
    with torch.no_grad():
        out = ragged.segment_max(torch.from_numpy(x), g)
    np.testing.assert_array_equal(out.numpy(), _ext.segment_max(x, g.offsets.numpy()))


# ------------------------------------------------------------------ hoisted gather


@pytest.mark.parametrize("counts,c", [([3, 0, 2], 5), ([1], 1), ([0], 2), ([30] * 200, 17)])
def test_hoisted_gather_against_numpy_loop_and_torch(counts, c):
    rng = np.random.default_rng(len(counts) + c)
    n = max(counts) + 5
    g = _groups(counts, n, rng)
    p = rng.normal(size=(n, c)).astype(np.float32) * 30
    q = rng.normal(size=(len(counts), c)).astype(np.float32) * 30
    up = rng.normal(size=(g.rows, c)).astype(np.float32)
    r_rows, r_dp, r_dq = _gather_ref(p, q, g.src.numpy(), g.offsets.numpy(), up)
    res = {}
    for kind in ("fused", "torch"):
        pt = torch.from_numpy(p).requires_grad_(True)
        qt = torch.from_numpy(q).requires_grad_(True)
        with ragged.use_kernels(kind):
            rows = ragged.hoisted_gather(pt, qt, g)
        rows.backward(torch.from_numpy(up))
        res[kind] = (rows.detach(), pt.grad, qt.grad)
    np.testing.assert_array_equal(res["fused"][0].numpy(), r_rows)
    assert torch.equal(res["fused"][0], res["torch"][0])
    tol = 8 * U32 * g.rows * float(np.abs(up).max(initial=0.0))  # sums of up to T rows
    for k, want in ((1, r_dp), (2, r_dq)):
        np.testing.assert_allclose(res["fused"][k].numpy(), want, rtol=0, atol=tol)
        torch.testing.assert_close(res["fused"][k], res["torch"][k], rtol=0, atol=tol)


# ------------------------------------------------------------------ pooled last layer


def _outer_ref(a, b):
    """aᵀ b with one float32 fused multiply-add per row, rows in order (np.float64 product of
    two float32 values is exact; rounding it with the running sum once is the fma)."""
    out = np.zeros((a.shape[1], b.shape[1]), np.float32)
    for r in range(a.shape[0]):
        out = (out.astype(np.float64) + np.outer(a[r].astype(np.float64), b[r])).astype(np.float32)
    return out


@pytest.mark.parametrize("t,p,q", [(0, 3, 5), (1, 1, 1), (37, 9, 33), (300, 17, 50),
                                   (700, 64, 128), (530, 5, 300)])
def test_rows_outer_sum_is_the_fma_loop_on_every_path(t, p, q):
    """One fused multiply-add per row, rows in order: the numpy loop's bits, here and with
    DET6D_ISA=avx2 / portable in child processes, at 1 and 2 threads."""
    rng = np.random.default_rng(t + p + q)
    a = rng.normal(size=(t, p)).astype(np.float32)
    b = rng.normal(size=(t, q)).astype(np.float32)
    want = _outer_ref(a, b)
    got = _ext.rows_outer_sum(a, b)
    assert got.shape == (p, q) and got.dtype == np.float32
    assert got.tobytes() == want.tobytes()
    ops.set_num_threads(1)
    try:
        assert _ext.rows_outer_sum(a, b).tobytes() == want.tobytes()
    finally:
        ops.set_num_threads(2)
    if t == 300:  # the narrower ISA paths, once
        import os
        import subprocess
        import sys

        from helpers import child_env

        code = ("import sys, numpy as np\nfrom det6d_rt import _ext\n"
                "a, b = np.load(sys.argv[1]), np.load(sys.argv[2])\n"
                "np.save(sys.argv[3], _ext.rows_outer_sum(a, b))\n")
        tmp = os.environ.get("TMPDIR", "/tmp")
        files = [f"{tmp}/outer_{n}_{os.getpid()}.npy" for n in ("a", "b", "out")]
        np.save(files[0], a)
        np.save(files[1], b)
        try:
            for isa in ("avx2", "portable"):
                subprocess.run([sys.executable, "-c", code, *files],
                               env=child_env(DET6D_ISA=isa), check=True)
                assert np.load(files[2]).tobytes() == want.tobytes(), isa
        finally:
            for f in files:
                if os.path.exists(f):
                    os.unlink(f)


def test_rows_outer_sum_errors_name_the_argument():
    a = np.zeros((4, 3), np.float32)
    with pytest.raises(ValueError, match=r"b: expected shape \(T, Q\) with the rows of a"):
        _ext.rows_outer_sum(a, np.zeros((5, 2), np.float32))
    with pytest.raises(ValueError, match=r"a: expected shape \(T, P\)"):
        _ext.rows_outer_sum(np.zeros(4, np.float32), a)
    with pytest.raises(TypeError):
        _ext.rows_outer_sum(a.astype(np.float64), a)


def _pooled_ref(coef, arg, x, w):
    """Loop reference of pooled_rows_backward in float64."""
    gx = np.zeros((x.shape[0], x.shape[1]))
    gw = np.zeros((w.shape[0], w.shape[1]))
    for s in range(arg.shape[0]):
        for q in range(arg.shape[1]):
            r = arg[s, q]
            if r < 0:
                continue
            gx[r] += float(coef[s, q]) * w[q].astype(np.float64)
            gw[q] += float(coef[s, q]) * x[r].astype(np.float64)
    return gx, gw


@pytest.mark.parametrize("counts,c_in,c", [([3, 0, 2], 4, 6), ([1], 1, 2), ([0, 0], 3, 5),
                                           ([30] * 120, 17, 40)])
def test_pooled_rows_backward_against_numpy_loop(counts, c_in, c):
    rng = np.random.default_rng(sum(counts) + c)
    off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    t = int(off[-1])
    x = rng.normal(size=(max(t, 1), c_in)).astype(np.float32)[:t]
    w = rng.normal(size=(c, c_in)).astype(np.float32)
    coef = rng.normal(size=(len(counts), c)).astype(np.float32)
    arg = np.full((len(counts), c), -1, np.int64)
    for s, n in enumerate(counts):
        if n:
            arg[s] = rng.integers(off[s], off[s + 1], size=c)
    if t == 0:  # x needs a row: the kernel's x is (T, C_in) with T >= 1
        return
    gx, gw = _ext.pooled_rows_backward(coef, arg, off, x, w)
    rx, rw = _pooled_ref(coef, arg, x, w)
    tol = 4 * U32 * c * float(np.abs(coef).max()) * max(float(np.abs(w).max()),
                                                        float(np.abs(x).max()))
    np.testing.assert_allclose(gx, rx, rtol=0, atol=tol * len(counts))
    np.testing.assert_allclose(gw, rw, rtol=0, atol=tol * len(counts))
    ops.set_num_threads(1)
    gx1, gw1 = _ext.pooled_rows_backward(coef, arg, off, x, w)
    assert gx1.tobytes() == gx.tobytes() and gw1.tobytes() == gw.tobytes()


def _pooled_layer_inputs(rng, counts, c_in, c):
    g = _groups(counts, max(counts) + 3, rng)
    x = torch.from_numpy(rng.normal(size=(g.rows, c_in)).astype(np.float32))
    conv = torch.nn.Conv2d(c_in, c, 1, bias=False)
    with torch.no_grad():
        conv.weight.copy_(torch.from_numpy(rng.normal(size=(c, c_in, 1, 1)).astype(np.float32)))
    return g, x, conv, _bn(c, rng)


def test_linear_bn_max_gradients_against_float64_autograd():
    """The structured backward (sparse arg-max part + two dense C_in × C_in products) against
    torch autograd of the plain composition in float64; the forward is the plain path's bits."""
    rng = np.random.default_rng(21)
    counts = list(rng.integers(0, 14, size=60)) + [0]
    g, x0, conv, bn = _pooled_layer_inputs(rng, counts, 12, 40)
    bn_plain = __import__("copy").deepcopy(bn)
    x = x0.clone().requires_grad_(True)
    out = ragged.linear_bn_max(x, conv, bn, g)
    assert out is not None
    up = torch.from_numpy(rng.normal(size=tuple(out.shape)).astype(np.float32))
    grads = torch.autograd.grad(out, (x, conv.weight, bn.weight, bn.bias), up)
    # forward: the same bits as the plain kernels (row product, BN rows, segment max)
    plain = ragged.segment_max(
        ragged.batch_norm_rows(bn_plain, ragged.rows_matmul(x0, conv.weight.flatten(1))), g)
    assert torch.equal(out.detach(), plain)
    for a, e in ((bn.running_mean, bn_plain.running_mean), (bn.running_var, bn_plain.running_var),
                 (bn.num_batches_tracked, bn_plain.num_batches_tracked)):
        assert torch.equal(a, e)
    # backward against float64 autograd of z = x wᵀ, batch_norm(training), max per segment
    x64 = x0.double().requires_grad_(True)
    w64 = conv.weight.detach().double().flatten(1).requires_grad_(True)
    g64 = bn.weight.detach().double().requires_grad_(True)
    b64 = bn.bias.detach().double().requires_grad_(True)
    y = F.batch_norm(x64 @ w64.t(), None, None, g64, b64, True, 0.0, bn.eps)
    off = g.offsets.numpy()
    ref = torch.stack([y[off[s]:off[s + 1]].max(0).values if off[s + 1] > off[s]
                       else torch.zeros(40, dtype=torch.float64) for s in range(len(counts))])
    want = torch.autograd.grad(ref, (x64, w64, g64, b64), up.double())
    for got, exp in zip(grads, want):
        got = got.double().reshape(exp.shape)
        assert float((got - exp).abs().max()) <= 1e-5 * float(exp.abs().max())


def test_linear_bn_max_applies_only_where_it_saves_work():
    rng = np.random.default_rng(22)
    g, x, conv, bn = _pooled_layer_inputs(rng, [5, 3, 7], 8, 16)
    assert ragged.linear_bn_max(x, conv, bn, g) is not None
    assert ragged.linear_bn_max(x, _pooled_layer_inputs(rng, [5, 3, 7], 16, 8)[2], _bn(8, rng),
                                g) is None  # C_out <= C_in: the plain backward is less work
    with torch.no_grad():
        assert ragged.linear_bn_max(x, conv, bn, g) is None  # no gradient wanted
    assert ragged.linear_bn_max(x, conv, bn.eval(), g) is None  # eval BN: running statistics
    with ragged.use_kernels("torch"):
        assert ragged.linear_bn_max(x, conv, bn.train(), g) is None
    with torch.autocast("cpu", dtype=torch.bfloat16):  # its matmul would run in bf16
        assert ragged.linear_bn_max(x, conv, bn, g) is None


def test_ragged_mlp_max_with_the_pooled_layer_matches_the_torch_kernels():
    """A whole shared MLP (hoisted first layer, 8 → 16 → 32, train mode): the fused kernels with
    the pooled last layer against the torch ops, outputs and every gradient."""
    rng = np.random.default_rng(23)
    seq = torch.nn.Sequential(
        torch.nn.Conv2d(7, 8, 1, bias=False), torch.nn.BatchNorm2d(8), torch.nn.ReLU(),
        torch.nn.Conv2d(8, 16, 1, bias=False), torch.nn.BatchNorm2d(16), torch.nn.ReLU(),
        torch.nn.Conv2d(16, 32, 1, bias=False), torch.nn.BatchNorm2d(32), torch.nn.ReLU())
    g = _groups(list(rng.integers(0, 20, size=50)), 40, rng)
    src0 = torch.from_numpy(rng.normal(size=(40, 7)).astype(np.float32))
    ctr = torch.from_numpy(rng.normal(size=(50, 3)).astype(np.float32))
    res = {}
    for kind in ("fused", "torch"):
        m = __import__("copy").deepcopy(seq).train()
        src = src0.clone().requires_grad_(True)
        with ragged.use_kernels(kind):
            out = ragged.ragged_mlp_max(m, src, ctr, g)
        (out ** 2).sum().backward()
        res[kind] = [out.detach(), src.grad] + [p.grad for p in m.parameters()]
    for a, e in zip(res["fused"], res["torch"]):
        torch.testing.assert_close(a, e, rtol=1e-4, atol=1e-4 * float(e.abs().max()))


# ------------------------------------------------------------------ determinism, model


def test_kernels_are_deterministic_whatever_the_thread_count():
    rng = np.random.default_rng(10)
    t, c = 9000, 33
    y = (rng.normal(size=(t, c)) + 2).astype(np.float32)
    w, b = np.ones(c, np.float32), np.zeros(c, np.float32)
    go = rng.normal(size=(t, c)).astype(np.float32)
    g = _groups([30] * 300, 200, rng)
    p = rng.normal(size=(200, c)).astype(np.float32)
    q = rng.normal(size=(300, c)).astype(np.float32)
    src, off = g.src.numpy(), g.offsets.numpy()

    def run():
        out, m, v = _ext.batch_norm_rows_train(y, w, b, 1e-5, True)
        grads = _ext.batch_norm_rows_backward(go, y, m, v, w, b, 1e-5, True)
        mx = _ext.segment_max(y, off, None, True)
        gather = _ext.gather_rows_hoisted(p, q, src, off)
        back = _ext.gather_rows_hoisted_backward(go, src, off, 200)
        return [out, m, v, *grads, *mx, gather, *back]

    first = run()
    ops.set_num_threads(1)
    for a, e in zip(run(), first):
        assert a.tobytes() == e.tobytes()
    ops.set_num_threads(2)
    for a, e in zip(run(), first):
        assert a.tobytes() == e.tobytes()


@pytest.mark.parametrize("r,c_in,c_out", [(0, 5, 7), (1, 3, 4), (517, 40, 33), (3000, 130, 96)])
def test_rows_matmul_against_float64_autograd(r, c_in, c_out):
    """The training step's row product (C++ dense op forward and input gradient, torch's weight
    gradient) against float64 autograd; the same bits at 1 and 2 threads; torch's own matmul
    without gradients (inference) and with the torch kernels."""
    rng = np.random.default_rng(r + c_in)
    x0 = torch.from_numpy(rng.normal(size=(r, c_in)).astype(np.float32))
    w0 = torch.from_numpy(rng.normal(size=(c_out, c_in)).astype(np.float32))
    up = torch.from_numpy(rng.normal(size=(r, c_out)).astype(np.float32))

    # the C++ products run where the ops have a vector path (the portable baseline: torch's)
    fast = _ext.cpu_isa() != "portable"

    def run():
        x, w = x0.clone().requires_grad_(True), w0.clone().requires_grad_(True)
        out = ragged.rows_matmul(x, w)
        assert (type(out.grad_fn).__name__ == "RowsMatmulBackward") == fast
        return [out.detach(), *torch.autograd.grad(out, (x, w), up)]

    got = run()
    x64, w64 = x0.double().requires_grad_(True), w0.double().requires_grad_(True)
    ref = x64 @ w64.t()
    want = [ref.detach(), *torch.autograd.grad(ref, (x64, w64), up.double())]
    for a, e in zip(got, want):
        assert a.dtype == torch.float32 and a.shape == e.shape
        if e.numel():
            assert float((a.double() - e).abs().max()) <= 1e-5 * max(float(e.abs().max()), 1.0)
    ops.set_num_threads(1)
    try:
        again = run()
    finally:
        ops.set_num_threads(2)
    if fast:  # the dense op's bits do not depend on the threads
        for a, e in zip(again, got):
            assert a.numpy().tobytes() == e.numpy().tobytes()
    with torch.no_grad():
        assert torch.equal(ragged.rows_matmul(x0, w0), x0 @ w0.t())
    with ragged.use_kernels("torch"):
        x = x0.clone().requires_grad_(True)
        assert type(ragged.rows_matmul(x, w0).grad_fn).__name__ != "RowsMatmulBackward"


def test_rows_forward_fused_matches_torch():
    """An official Conv1d / BN / ReLU stack (train mode) on rows: fused vs torch kernels."""
    rng = np.random.default_rng(11)
    seq = torch.nn.Sequential(torch.nn.Conv1d(6, 8, 1, bias=False), torch.nn.BatchNorm1d(8),
                              torch.nn.ReLU(), torch.nn.Conv1d(8, 3, 1))
    x0 = torch.from_numpy(rng.normal(size=(3000, 6)).astype(np.float32))
    res = {}
    for kind in ("fused", "torch"):
        m = __import__("copy").deepcopy(seq).train()
        x = x0.clone().requires_grad_(True)
        with ragged.use_kernels(kind):
            out = ragged.rows_forward(m, x)
        (out ** 2).sum().backward()
        res[kind] = [out.detach(), x.grad] + [p.grad for p in m.parameters()]
    for a, e in zip(res["fused"], res["torch"]):
        torch.testing.assert_close(a, e, rtol=1e-4, atol=1e-4 * float(e.abs().max()))


# ------------------------------------------------------------------ argument errors


def test_kernel_argument_errors_name_the_argument():
    y = np.zeros((4, 3), np.float32)
    w = np.ones(3, np.float32)
    with pytest.raises(ValueError, match=r"weight: expected shape \(C,\) matching y, got \(2,\)"):
        _ext.batch_norm_rows_train(y, w[:2], w, 1e-5, True)
    with pytest.raises(ValueError, match=r"y: expected at least 1 row, got shape \(0, 3\)"):
        _ext.batch_norm_rows_train(y[:0], w, w, 1e-5, True)
    with pytest.raises(ValueError, match="eps: expected a value >= 0, got -1"):
        _ext.batch_norm_rows_train(y, w, w, -1.0, True)
    with pytest.raises(TypeError):
        _ext.batch_norm_rows_train(y.astype(np.float64), w, w, 1e-5, True)
    m = np.zeros(3)
    with pytest.raises(ValueError, match=r"grad_out: expected shape \(T, C\) matching y, got "
                                         r"\(3, 3\)"):
        _ext.batch_norm_rows_backward(y[:3], y, m, m, w, w, 1e-5, True)
    with pytest.raises(ValueError, match=r"var: expected shape \(C,\) matching y"):
        _ext.batch_norm_rows_backward(y, y, m, m[:1], w, w, 1e-5, True)
    off = np.array([0, 2, 4])
    grad = np.zeros((2, 3), np.float32)
    bad = np.array([[0, 1, 2], [3, 3, 3]])
    with pytest.raises(ValueError, match=r"argmax: expected rows of the segment \[0, 2\) at "
                                         r"\(segment 0, channel 2\), got 2"):
        _ext.segment_max_backward(grad, bad, off, 4)
    with pytest.raises(ValueError, match=r"rows: expected the last offset \(4\), got 5"):
        _ext.segment_max_backward(grad, bad, off, 5)
    with pytest.raises(ValueError, match=r"argmax: expected shape \(S, C\) matching grad"):
        _ext.segment_max_backward(grad, bad[:1], off, 4)
    p = np.zeros((5, 3), np.float32)
    q = np.zeros((2, 3), np.float32)
    src = np.array([0, 1, 7, 2])
    with pytest.raises(ValueError, match=r"src: expected values in \[0, 5\), got 7 at \(batch 0, "
                                         r"centre 1, slot 0\)"):
        _ext.gather_rows_hoisted(p, q, src, off)
    with pytest.raises(ValueError, match=r"src: expected values in \[0, 5\), got 7 at row 2"):
        _ext.gather_rows_hoisted_backward(y, src, off, 5)
    with pytest.raises(ValueError, match=r"offsets: expected last value == number of rows"):
        _ext.gather_rows_hoisted(p, q, src[:3], off)
    with pytest.raises(ValueError, match=r"offsets: expected shape \(S \+ 1,\) matching "
                                         r"center_terms"):
        _ext.gather_rows_hoisted(p, q, src, off[:2])
    x, w32 = np.zeros((4, 2), np.float32), np.zeros((3, 2), np.float32)
    with pytest.raises(ValueError, match=r"argmax: expected rows of the segment \[2, 4\) or -1 at "
                                         r"\(segment 1, channel 0\), got 1"):
        _ext.pooled_rows_backward(grad, np.array([[0, 1, -1], [1, 3, 3]]), off, x, w32)
    with pytest.raises(ValueError, match=r"w: expected shape \(C, C_in\) matching coef and x"):
        _ext.pooled_rows_backward(grad, bad, off, x, y)
    with pytest.raises(ValueError, match=r"offsets: expected 0 \.\.\. 4 \(the rows of x\)"):
        _ext.pooled_rows_backward(grad, bad, np.array([0, 2, 3]), x, w32)
    with pytest.raises(ValueError, match="kind: expected one of"):
        ragged.set_kernels("cuda")


def test_eval_outputs_do_not_depend_on_the_kernels():
    """Eval mode: BN takes the torch path, segment max and the gather are exact, so a grouped
    MLP's output is the same bits with either kernels."""
    rng = np.random.default_rng(12)
    seq = torch.nn.Sequential(torch.nn.Conv2d(5, 8, 1, bias=False), torch.nn.BatchNorm2d(8),
                              torch.nn.ReLU(), torch.nn.Conv2d(8, 6, 1, bias=False),
                              torch.nn.BatchNorm2d(6), torch.nn.ReLU())
    for i in (1, 4):
        seq[i].running_mean.uniform_(-0.2, 0.2)
        seq[i].running_var.uniform_(0.5, 2.0)
    seq.eval()
    g = _groups([5, 0, 9, 1, 12], 30, rng)
    x = torch.from_numpy(rng.normal(size=(30, 5)).astype(np.float32) * 10)
    c = torch.from_numpy(rng.normal(size=(5, 3)).astype(np.float32) * 10)
    outs = {}
    for kind in ("fused", "torch"):
        with ragged.use_kernels(kind), torch.no_grad():
            outs[kind] = ragged.ragged_mlp_max(seq, x, c, g)
    assert torch.equal(outs["fused"], outs["torch"])
    assert (outs["fused"][1] == 0).all() and (outs["fused"] != 0).any()


def test_batch_norm_rows_takes_bf16_autocast_rows_into_the_fused_kernel(monkeypatch):
    """``--amp bf16``: autocast's matmul hands bf16 rows to BatchNorm; the fused kernel
    normalises them in float32 (out, running statistics and gradients as the float64 loop
    reference of the same rows) and the gradient flows back to the bf16 rows."""
    rng = np.random.default_rng(31)
    x = torch.from_numpy(rng.normal(1.0, 2.0, size=(200, 6)).astype(np.float32)).bfloat16()
    x.requires_grad_()
    bn = _bn(6, rng)
    rm0, rv0 = bn.running_mean.clone(), bn.running_var.clone()
    calls = []
    real = ragged.BatchNormRows.apply
    monkeypatch.setattr(ragged.BatchNormRows, "apply",
                        lambda *a: calls.append(a[0].dtype) or real(*a))
    go = rng.normal(size=(200, 6))
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = ragged.batch_norm_rows(bn, x, relu=True)
    out.backward(torch.from_numpy(go.astype(np.float32)))
    assert calls == [torch.float32] and out.dtype == torch.float32
    rows = x.detach().float().numpy()
    ref, mean, var, dy, dw, db = _bn_ref(rows, bn.weight.detach().numpy(),
                                         bn.bias.detach().numpy(), bn.eps, True, go)
    np.testing.assert_allclose(out.detach().numpy(), ref, rtol=1e-5, atol=1e-5)
    assert x.grad.dtype == torch.bfloat16
    # the gradient is rounded to bf16 on its way back: 8 bits of mantissa
    np.testing.assert_allclose(x.grad.float().numpy(), dy, rtol=1e-2, atol=1e-2 * np.abs(dy).max())
    np.testing.assert_allclose(bn.weight.grad.numpy(), dw, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(bn.bias.grad.numpy(), db, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(bn.running_mean.numpy(), 0.9 * rm0.numpy() + 0.1 * mean, rtol=1e-5)
    np.testing.assert_allclose(bn.running_var.numpy(),
                               0.9 * rv0.numpy() + 0.1 * var * 200 / 199, rtol=1e-5)
