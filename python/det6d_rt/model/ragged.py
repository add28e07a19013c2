"""Ragged grouping for the per-neighbour MLPs: DESIGN §7 applied to training (and inference).

The official SA layer gathers every group padded to k neighbours (``(B, 3 + C, M, K)``, cyclic
repeats of the hits), runs the 1×1-conv MLP on all M·K columns and max-pools over K. Max over a
multiset equals max over its set, so the same output comes from the ``cnt`` distinct hits alone:

* **ragged rows**: the hits of every centre of every frame, concatenated (``T = Σ cnt`` rows, those
  of one centre contiguous, in hit order), channels-last ``(T, C)``;
* **first-layer hoisting**: ``W·[p_j − c; f_j] = (W_x p_j + W_f f_j) − W_x c``: the first layer is
  computed once per source point (``P``, ``(N, C1)``) and once per centre (``Q``), gathered per row
  and subtracted (the gather's backward is an index-add, autograd's ``index_select`` backward);
* **channels-last matmuls** ``(T, C) @ Wᵀ`` with the official Conv / BatchNorm modules' parameters
  (``conv.weight`` viewed as (out, in)), so state dicts are unchanged;
* **segment max** (:class:`SegmentMax`): per centre and channel the max over its rows; the backward
  sends the gradient to the (first) arg-max row, as ``max_pool2d`` does over the padded columns;
  an empty group gives exactly 0 and no gradient. The last ReLU is applied after the max
  (``max relu(y) = relu(max y)``, same values and gradients; one (T, C) pass fewer).

BatchNorm in train mode uses the statistics of the **distinct rows** (T per channel). The official
padded formulation counts every padded column (M·K per channel): a hit repeated by the cyclic
padding is counted as often as it is repeated (a centre with 2 hits and k = 32 counts each 16
times), and an empty group contributes k copies of the point at index 0, which are masked out of
the output but not out of the statistics. So in train mode the batch statistics (and the running
averages they feed) weight dense and sparse neighbourhoods differently from the official code
(distinct-row statistics weight every real neighbour once, whatever the group's fill); in eval
mode (running statistics) both formulations compute the same function. Gradients are equal when
BN is frozen (tests/test_model_train.py).

**Fused CPU kernels** (``set_kernels("fused")``, the default; C++ in ``det6d_rt._ext``):
on CPU float32 tensors the memory-bound steps run as C++ kernels with a backward of their own
(:class:`BatchNormRows`: train-mode BatchNorm + ReLU in two passes forward and two backward, the
ReLU mask recomputed; :class:`SegmentMaxFused`: max and arg-max in one call, the gradient rows
written in one pass; :class:`HoistedGather`: ``P[src] - Q[seg]`` in one pass, its backward an
index-add and a per-segment sum; :class:`LinearBatchNormMax`: a pooled last layer's matmul,
BatchNorm and segment max, whose backward never forms the dense (T, C_out) gradient — see there;
:class:`RowsMatmul`: the layers' products and their gradients by the C++ dense op and
``_ext.rows_outer_sum`` instead of torch's matmul, where the ops have a vector path).
The torch ops they replace (batch_norm, relu and their
backwards, zero fills, index_select / index_add, scatter_reduce) each make a full (T, C) pass.
Eval-mode BatchNorm, float64, bfloat16 (autocast), CUDA, Sync / RowSync BatchNorm and anything
unusual take the torch path unchanged; segment max and the gather are exact, so eval outputs do not
depend on the kernels. ``set_kernels("torch")`` restores the torch ops everywhere (benchmarks,
tests). All kernel reductions use a row partition fixed by the shapes: results are the same bits
whatever the thread count (``det6d_rt.ops.set_num_threads``).
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass
from typing import Iterator, List, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.autograd.function import once_differentiable

from .. import _ext as _cext

__all__ = [
    "RaggedGroups",
    "ragged_groups",
    "SegmentMax",
    "SegmentMaxFused",
    "HoistedGather",
    "BatchNormRows",
    "LinearBatchNormMax",
    "RowsMatmul",
    "rows_matmul",
    "segment_max",
    "hoisted_gather",
    "batch_norm_rows",
    "rows_forward",
    "ragged_mlp_max",
    "set_kernels",
    "kernels",
    "use_kernels",
]

KERNELS = ("fused", "torch")
_kernels = ["fused"]


def set_kernels(kind: str) -> None:
    """"fused": the C++ kernels on CPU float32 tensors (the default); "torch": the torch ops."""
    if kind not in KERNELS:
        raise ValueError(f"kind: expected one of {KERNELS}, got {kind!r}")
    _kernels[0] = kind


def kernels() -> str:
    """The kernels in use: "fused" or "torch"."""
    return _kernels[0]


@contextmanager
def use_kernels(kind: str) -> Iterator[None]:
    """``with use_kernels("torch"): ...`` — set_kernels for a block, then the previous choice."""
    prev = _kernels[0]
    set_kernels(kind)
    try:
        yield
    finally:
        _kernels[0] = prev


def _fused(*ts: torch.Tensor) -> bool:
    return _kernels[0] == "fused" and all(
        t.device.type == "cpu" and t.dtype == torch.float32 for t in ts)


def _fused_groups(groups: "RaggedGroups") -> bool:
    return groups.offsets is not None and groups.offsets.device.type == "cpu"


def _np(t: torch.Tensor) -> np.ndarray:
    """A CPU tensor's memory as a C-contiguous numpy array (no copy when already contiguous)."""
    return t.detach().contiguous().numpy()


@dataclass
class RaggedGroups:
    """The distinct hits of S centres (all frames of a batch), as flat rows.

    src : (T,) int64
        Row of each hit in the flat source table (frame b's point j at ``b * N + j``).
    seg : (T,) int64
        Centre of each hit (``b * M + m``), nondecreasing: rows of a centre are contiguous.
    pos : (T,) int64
        ``compact_seg * kmax + rank`` of each hit: its slot in a dense (S', kmax) layout of the
        non-empty centres (used by the segment max).
    nonempty : (S',) int64
        The centres with at least one hit.
    starts : (S',) int64
        First row of each non-empty centre.
    kmax : int
        Largest hit count (0 when every group is empty).
    n_seg : int
        S, the number of centres (empty ones included).
    offsets : (S + 1,) int64, optional
        Exclusive prefix sum of the hit counts (rows of centre s: ``offsets[s]:offsets[s + 1]``),
        for the fused kernels; None: they are not used (torch ops).
    """

    src: torch.Tensor
    seg: torch.Tensor
    pos: torch.Tensor
    nonempty: torch.Tensor
    starts: torch.Tensor
    kmax: int
    n_seg: int
    offsets: Optional[torch.Tensor] = None

    @property
    def rows(self) -> int:
        return int(self.src.shape[0])


def ragged_groups(idx: Sequence[np.ndarray], cnt: Sequence[np.ndarray], n_src: int,
                  device) -> RaggedGroups:
    """Flatten per-frame ball-query results into :class:`RaggedGroups`.

    idx : per frame (M, k) int64 (the first ``cnt[m]`` entries of row m are the hits, in order);
    cnt : per frame (M,) int64; n_src : source points per frame (the frame offset of ``src``).
    """
    if len(idx) != len(cnt):
        raise ValueError(f"idx, cnt: expected one array per frame each, got {len(idx)} and "
                         f"{len(cnt)}")
    srcs, counts = [], []
    m_off = []
    total_m = 0
    for b, (ib, cb) in enumerate(zip(idx, cnt)):
        ib = np.asarray(ib)
        cb = np.asarray(cb, dtype=np.int64).reshape(-1)
        if ib.ndim != 2 or ib.shape[0] != cb.shape[0]:
            raise ValueError(f"idx[{b}], cnt[{b}]: expected shapes (M, k) and (M,), got "
                             f"{ib.shape} and {cb.shape}")
        k = ib.shape[1]
        if cb.size and (cb.min() < 0 or cb.max() > k):
            raise ValueError(f"cnt[{b}]: expected counts in [0, {k}], got [{cb.min()}, "
                             f"{cb.max()}]")
        mask = np.arange(k)[None, :] < cb[:, None]
        srcs.append(ib[mask].astype(np.int64) + b * n_src)  # row-major: per centre, hit order
        counts.append(cb)
        m_off.append(total_m)
        total_m += cb.shape[0]
    counts_np = np.concatenate(counts) if counts else np.zeros(0, np.int64)
    src = np.concatenate(srcs) if srcs else np.zeros(0, np.int64)
    seg = np.repeat(np.arange(total_m, dtype=np.int64), counts_np)
    nonempty = np.flatnonzero(counts_np > 0)
    ne_counts = counts_np[nonempty]
    starts = np.cumsum(ne_counts) - ne_counts
    kmax = int(ne_counts.max()) if ne_counts.size else 0
    compact = np.repeat(np.arange(nonempty.size, dtype=np.int64), ne_counts)
    rank = np.arange(src.size, dtype=np.int64) - np.repeat(starts, ne_counts)
    pos = compact * kmax + rank

    def t(a):
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.int64)).to(device)

    offsets = np.concatenate([[0], np.cumsum(counts_np)])
    return RaggedGroups(t(src), t(seg), t(pos), t(nonempty), t(starts), kmax, total_m, t(offsets))


class SegmentMax(torch.autograd.Function):
    """Per-centre, per-channel max over contiguous row segments; empty segments give 0.

    Forward: ``scatter_reduce(amax)`` into zeros (``include_self=False``: an empty segment keeps
    its 0). When a gradient is needed, the arg-max row of each output is also found: the first
    row of the segment equal to the max (the tie rule of ``max_pool2d``; exact ties occur, e.g.
    rows whose ReLU inputs were all zero). With d = max − x ≥ 0 (0 exactly where x equals the
    max), the key ``sign(d)·2²⁴ + row`` is the row number at a maximum and ≥ 2²⁴ elsewhere, so
    ``scatter_reduce(amin)`` of the keys is the first arg-max row (all float ops, no bool
    masks: those run several times slower on CPU). Backward: each output's gradient goes to
    that row only (a scatter; no two outputs share a (row, channel): segments are disjoint).
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, seg: torch.Tensor, nonempty: torch.Tensor,
                n_seg: int) -> torch.Tensor:
        t, c = x.shape
        seg_c = seg[:, None].expand(t, c)
        out = x.new_zeros((n_seg, c)).scatter_reduce_(0, seg_c, x, "amax", include_self=False)
        ctx.rows = t
        if ctx.needs_input_grad[0]:
            ctx.save_for_backward(nonempty, _first_arg(out, x, seg, nonempty))
        return out

    @staticmethod
    def backward(ctx, grad):
        nonempty, arg = ctx.saved_tensors
        g = grad.new_zeros((ctx.rows, grad.shape[1]))
        if arg.numel():
            g.scatter_(0, arg, grad.index_select(0, nonempty))
        return g, None, None, None


def _first_arg(m: torch.Tensor, x: torch.Tensor, seg: torch.Tensor,
               nonempty: torch.Tensor) -> torch.Tensor:
    """(S', C) int64: per non-empty segment and channel the first row whose x equals the
    segment's max m, from float keys (see SegmentMax)."""
    t, c = x.shape
    kdt = torch.float32 if t < 2 ** 24 else torch.float64  # row numbers exact in the key
    big = float(2 ** 24) if kdt == torch.float32 else float(2 ** 53)
    rows = torch.arange(t, device=x.device, dtype=kdt)[:, None]
    # one (T, C) temporary, updated in place (big temporaries are fresh mmaps: page faults)
    key = m.index_select(0, seg).sub_(x).sign_().to(kdt).mul_(big).add_(rows)
    first = torch.full((m.shape[0], c), float("inf"), dtype=kdt, device=x.device)
    first.scatter_reduce_(0, seg[:, None].expand(t, c), key, "amin")
    arg = torch.nan_to_num(first.index_select(0, nonempty), nan=0.0).clamp_(max=t - 1)
    return arg.long()  # NaN rows: clamped, never a real max


class SegmentMaxFused(torch.autograd.Function):
    """:class:`SegmentMax` as C++ kernels (CPU float32): ``_ext.segment_max`` finds the max and,
    when a gradient is needed, the first arg-max row in the same call (per segment, a second
    sweep over its rows while they are in cache; a NaN max: the first NaN row); the backward
    writes the (T, C) gradient (zeros and the routed values) in one pass."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        off = offsets.numpy()
        ctx.rows = x.shape[0]
        if ctx.needs_input_grad[0]:
            out, arg = _cext.segment_max(_np(x), off, None, True)
            ctx.save_for_backward(offsets, torch.from_numpy(arg))
        else:
            out = _cext.segment_max(_np(x), off)
        return torch.from_numpy(out)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        offsets, arg = ctx.saved_tensors
        g = _cext.segment_max_backward(_np(grad), arg.numpy(), offsets.numpy(), ctx.rows)
        return torch.from_numpy(g), None


def segment_max(x: torch.Tensor, groups: RaggedGroups) -> torch.Tensor:
    """(T, C) rows of `groups` → (S, C): max per centre, 0 for an empty group."""
    if x.ndim != 2 or x.shape[0] != groups.rows:
        raise ValueError(f"x: expected shape ({groups.rows}, C), got {tuple(x.shape)}")
    if _fused_groups(groups) and _fused(x):
        return SegmentMaxFused.apply(x, groups.offsets)
    return SegmentMax.apply(x, groups.seg, groups.nonempty, groups.n_seg)


class HoistedGather(torch.autograd.Function):
    """``p[src] - q[seg]`` as one C++ pass (``_ext.gather_rows_hoisted``, the hoisted gather of
    the runtime in its flat form); backward: ``dp`` = index-add of the row gradients over src,
    ``dq`` = minus their per-segment sums (sums in row order: deterministic)."""

    @staticmethod
    def forward(ctx, p: torch.Tensor, q: torch.Tensor, src: torch.Tensor,
                offsets: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(src, offsets)
        ctx.n_src = p.shape[0]
        return torch.from_numpy(_cext.gather_rows_hoisted(_np(p), _np(q), src.numpy(),
                                                          offsets.numpy()))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        src, offsets = ctx.saved_tensors
        gp, gq = _cext.gather_rows_hoisted_backward(_np(grad), src.numpy(), offsets.numpy(),
                                                    ctx.n_src)
        return torch.from_numpy(gp), torch.from_numpy(gq), None, None


def hoisted_gather(p: torch.Tensor, q: torch.Tensor, groups: RaggedGroups) -> torch.Tensor:
    """(T, C) rows ``p[src] - q[seg]`` of `groups` (p: (B·N, C) per source point, q: (S, C) per
    centre): the first layer's pre-activations of the distinct hits."""
    if _fused_groups(groups) and _fused(p, q):
        return HoistedGather.apply(p, q, groups.src, groups.offsets)
    # in place on the gathered rows (index_select's backward does not need its output)
    return p.index_select(0, groups.src).sub_(q.index_select(0, groups.seg))


class BatchNormRows(torch.autograd.Function):
    """Train-mode BatchNorm over the rows of y (T, C) (+ ReLU when `relu`) as C++ kernels (CPU
    float32, T >= 2): ``_ext.batch_norm_rows_train`` → (out, mean, biased var) (mean, var float64,
    no gradient); the backward (``_ext.batch_norm_rows_backward``) masks the gradient by the ReLU
    (recomputed from y with the forward's float32 expression) and returns dy, dweight, dbias.
    Only y and the two statistics are kept for the backward, not the output."""

    @staticmethod
    def forward(ctx, y: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor, eps: float,
                relu: bool):
        y = y.contiguous()
        out, mean, var = _cext.batch_norm_rows_train(_np(y), _np(weight), _np(bias), float(eps),
                                                     bool(relu))
        mean_t, var_t = torch.from_numpy(mean), torch.from_numpy(var)
        ctx.save_for_backward(y, weight, bias, mean_t, var_t)
        ctx.eps, ctx.relu = float(eps), bool(relu)
        ctx.mark_non_differentiable(mean_t, var_t)
        return torch.from_numpy(out), mean_t, var_t

    @staticmethod
    @once_differentiable
    def backward(ctx, grad, _grad_mean, _grad_var):
        y, weight, bias, mean, var = ctx.saved_tensors
        gy, gw, gb = _cext.batch_norm_rows_backward(_np(grad), _np(y), mean.numpy(), var.numpy(),
                                                    _np(weight), _np(bias), ctx.eps, ctx.relu)
        return torch.from_numpy(gy), torch.from_numpy(gw), torch.from_numpy(gb), None, None


def _row_products() -> bool:
    """Whether the step's products run in C++ (:class:`RowsMatmul`): where the ops have a vector
    path (AVX2 / AVX-512, ``DET6D_ISA`` allowing). The portable baseline has no FMA instruction, so
    its exact-FMA loops (std::fma in software) are far slower than torch's matmul."""
    return _cext.cpu_isa() != "portable"


def _mm(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``x @ w`` (x: (R, K) rows, w: (K, N)) as :class:`RowsMatmul` computes it: the dense op where
    :func:`_row_products`, else torch's matmul."""
    if _row_products():
        return torch.from_numpy(_dense_rows(_np(x), _np(w)))
    return x @ w


def _gram(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``aᵀ @ b`` over the rows: ``_ext.rows_outer_sum`` where :func:`_row_products`, else torch's."""
    if _row_products():
        return torch.from_numpy(_cext.rows_outer_sum(_np(a), _np(b)))
    return a.t() @ b


def _dense_rows(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``x @ w`` for rows x (R, K) and a weight (K, N), float32, by the C++ dense op (one layer,
    zero bias; det6d/mlp.h, ``mlp_dense``): each row's sums in k order (the same bits on every
    SIMD path and thread count). Packing the weight is ~1 ms for 512 × 1024."""
    k, n = w.shape
    return _cext.mlp_dense(x, _cext.PackedMlp(k, [w], [np.zeros(n, np.float32)]), False)


class RowsMatmul(torch.autograd.Function):
    """``x @ wᵀ`` for channels-last rows (R, C_in) and a weight (C_out, C_in) in a training step
    (fused kernels, CPU float32): the product and the input gradient ``g @ w`` are row products,
    which the C++ dense op (the runtime's) runs 2-3× faster than torch's matmul on the
    2-core AMD EPYC (Zen 5; MKL there: 40-150 GFLOP/s on these shapes, the dense op 150-350 —
    benchmarks/README.md, "Training step"); the weight gradient ``gᵀ @ x``, a sum over the rows,
    by ``_ext.rows_outer_sum`` (one fused multiply-add per row in row order). Float32 sums in
    another order than torch's: values agree to float32 rounding, not bit for bit; the same bits
    on every SIMD path and thread count (eval mode and no-grad runs keep torch's matmul, so the
    inference parity tests see no change)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x, w)
        return torch.from_numpy(_dense_rows(_np(x), _np(w.t())))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        x, w = ctx.saved_tensors
        gx = gw = None
        if ctx.needs_input_grad[0]:
            gx = torch.from_numpy(_dense_rows(_np(grad), _np(w)))
        if ctx.needs_input_grad[1]:
            gw = torch.from_numpy(_cext.rows_outer_sum(_np(grad), _np(x)))
        return gx, gw


def rows_matmul(x: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``x @ wᵀ`` (x: (R, C_in) rows, w: (C_out, C_in)): :class:`RowsMatmul` when gradients are
    wanted with the fused kernels on CPU float32 tensors, no autocast and a vector ISA path
    (:func:`_row_products`), else torch's matmul."""
    if (torch.is_grad_enabled() and x.ndim == 2 and _fused(x, w)
            and not torch.is_autocast_enabled("cpu") and _row_products()):
        return RowsMatmul.apply(x, w)
    return x @ w.t()


class LinearBatchNormMax(torch.autograd.Function):
    """``segment_max(BN(x @ wᵀ))`` for the last block of a shared MLP (train-mode BatchNorm
    without ReLU; the ReLU comes after the max): the forward is the three kernels of the plain path
    (the product of :func:`rows_matmul`, ``_ext.batch_norm_rows_train``, ``_ext.segment_max``
    with arg-max rows), the same bits. Why a Function of its own: only the S · C arg-max entries of the BN output receive
    a gradient (g), so with a = γ/σ, x̂ = (z − μ)/σ and the per-channel means m1 = Σg / T,
    m2 = Σ g·x̂ / T (both over the arg-max entries only), BatchNorm's backward is

        dz = a·dy − a·m1 − a·m2·x̂ = a·dy + 1·vᵀ + z·diag(d2),
        v = a·(m2·μ/σ − m1),  d2 = −a·m2/σ,  z = x·wᵀ,

    and so dx = (a·dy)·w + 1·(v·w)ᵀ + x·(wᵀ·diag(d2)·w) and dw = (a·dy)ᵀ·x + v·(1ᵀx) +
    diag(d2)·w·(xᵀx), where the (a·dy) products are sparse (``_ext.pooled_rows_backward``:
    S · C rows of C_in) and the dense work is two T × C_in × C_in products (xᵀx and x·K) instead
    of two T × C_in × C (dx and dw of the plain path) — half of it for the head's 512 → 1024
    layer — and no (T, C) gradient is ever written. Only x, w, the (S, C) arg-max rows and their
    z values and the statistics are kept for the backward. Rounding differs from the plain path's
    backward (different association of the same sums): gradients agree to float32 tolerance
    (tests/test_train_kernels.py)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, w: torch.Tensor, gamma: torch.Tensor, beta: torch.Tensor,
                eps: float, offsets: torch.Tensor):
        z = _mm(x, w.t())  # RowsMatmul's product (rows_matmul's, on every ISA path)
        y, mean, var = _cext.batch_norm_rows_train(_np(z), _np(gamma), _np(beta), float(eps),
                                                   False)
        out, arg = _cext.segment_max(y, offsets.numpy(), None, True)
        arg_t = torch.from_numpy(arg)
        z_arg = z.gather(0, arg_t.clamp(min=0))  # z at the arg-max rows (empty segments: row 0)
        mean_t, var_t = torch.from_numpy(mean), torch.from_numpy(var)
        ctx.save_for_backward(x, w, gamma, arg_t, z_arg, offsets, mean_t, var_t)
        ctx.eps = float(eps)
        ctx.mark_non_differentiable(mean_t, var_t)
        return torch.from_numpy(out), mean_t, var_t

    @staticmethod
    @once_differentiable
    def backward(ctx, grad, _grad_mean, _grad_var):
        x, w, gamma, arg, z_arg, offsets, mean, var = ctx.saved_tensors
        t = x.shape[0]
        g = grad.double().masked_fill(arg < 0, 0.0)        # (S, C); empty segments: no gradient
        inv = 1.0 / torch.sqrt(var + ctx.eps)              # 1/σ, float64 (C,)
        xhat = (z_arg.double() - mean) * inv               # x̂ at the arg-max rows
        sg, sgx = g.sum(0), (g * xhat).sum(0)              # Σ g, Σ g·x̂ = grad beta, grad gamma
        a = gamma.double() * inv
        m1, m2 = sg / t, sgx / t
        v = (a * (m2 * mean * inv - m1)).float()           # (C,)
        d2 = (-a * m2 * inv).float()                       # (C,)
        coef = (g * a).float()
        gx, gw = _cext.pooled_rows_backward(_np(coef), arg.numpy(), offsets.numpy(), _np(x),
                                            _np(w))
        gx, gw = torch.from_numpy(gx), torch.from_numpy(gw)
        # + x·(wᵀ diag(d2) w) + 1·(v·w)ᵀ (the row product by the dense op, as RowsMatmul)
        gx.add_(_mm(x, (w.t() * d2) @ w)).add_(v @ w)
        xtx = _gram(x, x)  # xᵀx, as RowsMatmul's weight gradient
        gw.add_(d2[:, None] * (w @ xtx)).add_(v[:, None] * x.sum(0))
        return gx, gw, sgx.float(), sg.float(), None, None


def linear_bn_max(x: torch.Tensor, conv: nn.Module, bn: nn.Module,
                  groups: "RaggedGroups") -> Optional[torch.Tensor]:
    """``segment_max(BN(x @ wᵀ))`` through :class:`LinearBatchNormMax` where it applies (fused
    kernels, no autocast, train-mode BN of the fused kind, gradients wanted, C_out > C_in: only
    then is its backward less work), with BatchNorm's running-statistics bookkeeping; None
    elsewhere (the caller takes the plain path)."""
    w = _weight(conv)
    # autocast would run the Function's matmul in bf16, which the float32 kernels do not take
    if not (torch.is_grad_enabled() and not torch.is_autocast_enabled("cpu")
            and conv.bias is None and _fused_groups(groups) and _fused(x, w)
            and w.shape[0] > w.shape[1] and _fused_bn(bn, x)):
        return None
    factor = _count_batch(bn)
    out, mean, var = LinearBatchNormMax.apply(x, w.contiguous(), bn.weight, bn.bias, bn.eps,
                                              groups.offsets)
    _update_running(bn, mean, var, x.shape[0], factor)
    return out


def _fused_bn(bn: nn.Module, x: torch.Tensor) -> bool:
    """The cases BatchNormRows covers: train mode, affine float32 CPU, (R >= 2, C) rows, and a
    BatchNorm of torch's own (not a subclass that overrides the computation)."""
    return (bn.training and bn.affine and x.ndim == 2 and x.shape[0] > 1
            and type(bn) in (nn.BatchNorm1d, nn.BatchNorm2d) and _fused(x, bn.weight, bn.bias)
            and (bn.running_mean is None or _fused(bn.running_mean, bn.running_var)))


def _count_batch(bn: nn.Module) -> float:
    """``_BatchNorm.forward``'s bookkeeping: counts the batch; returns the running-average
    factor."""
    factor = 0.0 if bn.momentum is None else bn.momentum
    if bn.training and bn.track_running_stats and bn.num_batches_tracked is not None:
        bn.num_batches_tracked.add_(1)
        factor = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
    return factor


def _update_running(bn: nn.Module, mean: torch.Tensor, var: torch.Tensor, n: int,
                    factor: float) -> None:
    """Running statistics as torch's CPU kernel updates them: ``f · batch + (1 − f) · running``
    in float64, the unbiased variance into ``running_var`` (mean, var: the kernels' float64)."""
    if bn.track_running_stats and bn.running_mean is not None:
        with torch.no_grad():
            rm, rv = bn.running_mean, bn.running_var
            rm.copy_(mean * factor + rm.double() * (1.0 - factor))
            rv.copy_(var * (n / (n - 1)) * factor + rv.double() * (1.0 - factor))


def batch_norm_rows(bn: nn.Module, x: torch.Tensor, relu: bool = False) -> torch.Tensor:
    """A BatchNorm{1,2}d module applied to channels-last rows (R, C): statistics over the R rows,
    then a ReLU when `relu` (fused into the kernel where :class:`BatchNormRows` runs).

    Same bookkeeping as ``_BatchNorm.forward`` (``num_batches_tracked``, momentum None = cumulative
    average, running statistics in eval mode; the fused path updates the running statistics as
    torch's CPU kernel does: ``f · batch + (1 − f) · running`` in float64, the unbiased variance
    into ``running_var``). A ``SyncBatchNorm`` (DDP) accepts 2-D input and is called as is, so its
    statistics stay synchronised.
    """
    if isinstance(bn, nn.SyncBatchNorm) or getattr(bn, "takes_rows", False):
        # e.g. det6d_rt.train.distributed.RowSyncBatchNorm (CPU sync BN)
        return F.relu(bn(x), inplace=True) if relu else bn(x)
    if not isinstance(bn, nn.modules.batchnorm._BatchNorm):
        raise TypeError(f"bn: expected a BatchNorm module, got {type(bn).__name__}")
    factor = _count_batch(bn)
    if (x.dtype == torch.bfloat16 and _kernels[0] == "fused" and x.device.type == "cpu"
            and torch.is_autocast_enabled("cpu")):
        # bf16 autocast ran the matmul in bf16 (AMX / AVX512-BF16: most of the step); the
        # statistics and the normalisation stay float32 in the fused kernel, the next matmul
        # casts back. On the Xeon this keeps the fused kernels' gain under --amp bf16.
        x = x.float()
    if _fused_bn(bn, x):
        out, mean, var = BatchNormRows.apply(x, bn.weight, bn.bias, bn.eps, relu)
        _update_running(bn, mean, var, x.shape[0], factor)
        return out
    use_batch = bn.training or (bn.running_mean is None and bn.running_var is None)
    track = not bn.training or bn.track_running_stats
    out = F.batch_norm(
        x, bn.running_mean if track else None, bn.running_var if track else None,
        bn.weight, bn.bias, use_batch, factor, bn.eps)
    return F.relu(out, inplace=True) if relu else out  # batch_norm's backward needs its input


def _weight(conv: nn.Module) -> torch.Tensor:
    return conv.weight.flatten(1)  # (out, in, 1[, 1]) → (out, in), a view


def rows_forward(seq: Sequence[nn.Module], x: torch.Tensor) -> torch.Tensor:
    """An official Conv{1,2}d(1×1) / BatchNorm / ReLU sequence on channels-last rows (R, C_in)."""
    mods = list(seq)
    i = 0
    while i < len(mods):
        mod = mods[i]
        if isinstance(mod, (nn.Conv1d, nn.Conv2d)):
            x = rows_matmul(x, _weight(mod))
            if mod.bias is not None:
                x = x + mod.bias
        elif isinstance(mod, nn.modules.batchnorm._BatchNorm):
            relu = i + 1 < len(mods) and isinstance(mods[i + 1], nn.ReLU)
            x = batch_norm_rows(mod, x, relu=relu)
            i += relu  # the ReLU is done
        elif isinstance(mod, nn.ReLU):
            x = F.relu(x, inplace=True)  # batch_norm's backward needs its input, not its output
        else:
            raise TypeError(f"seq: unexpected module {type(mod).__name__}")
        i += 1
    return x


def _check_mlp(seq: nn.Sequential) -> List[nn.Module]:
    mods = list(seq)
    if len(mods) % 3 or len(mods) == 0 or not all(
            isinstance(mods[i], nn.Conv2d)
            and isinstance(mods[i + 1], nn.modules.batchnorm._BatchNorm)  # Sync / RowSync too
            and isinstance(mods[i + 2], nn.ReLU) for i in range(0, len(mods), 3)):
        raise TypeError("seq: expected (Conv2d, BatchNorm2d, ReLU) blocks (the official shared "
                        f"MLP), got {[type(m).__name__ for m in mods]}")
    return mods


def ragged_mlp_max(seq: nn.Sequential, x_src: torch.Tensor, centres: torch.Tensor,
                   groups: RaggedGroups) -> torch.Tensor:
    """One grouping scale: shared MLP on the distinct hits, then the segment max.

    x_src : (B·N, 3 + C) source rows ``[x, y, z, f…]``; centres : (B·M, 3);
    returns (B·M, C_out), 0 for an empty group. Equals the padded formulation's
    ``max_K(mask · mlp([p − c; f]))`` (up to rounding; BN in eval mode, or see the module
    docstring for train-mode statistics).
    """
    mods = _check_mlp(seq)
    w1 = _weight(mods[0])
    p = rows_matmul(x_src, w1)              # per source point: W_x p + W_f f
    q = centres @ w1[:, :3].t()             # per centre: W_x c
    h = hoisted_gather(p, q, groups)
    n_blocks = len(mods) // 3
    for i in range(n_blocks):
        conv, bn = mods[3 * i], mods[3 * i + 1]
        if i + 1 == n_blocks and i:
            pooled = linear_bn_max(h, conv, bn, groups)
            if pooled is not None:
                return F.relu(pooled)
        if i:
            h = rows_matmul(h, _weight(conv))
        # the last block's ReLU comes after the max (max relu(y) = relu(max y))
        h = batch_norm_rows(bn, h, relu=i + 1 < n_blocks)
    return F.relu(segment_max(h, groups))
