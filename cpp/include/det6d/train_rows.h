// det6d/train_rows.h — fused BatchNorm (+ ReLU) kernels of the training step on channels-last rows.
//
// y (T, C) row-major float32: the rows of one BatchNorm (training mode: statistics over the T rows,
// channel q in column q). The torch path runs batch_norm, then relu, then in the backward
// threshold_backward and batch_norm_backward: five (T, C) passes forward + backward more than the
// work needs. These kernels read y once for the statistics and once to normalise; the backward
// reads (grad_out, y) twice and writes grad_y once, the ReLU mask recomputed from y.
//
// batch_norm_rows_stats: mean (C) and biased var (C) in float64. The rows are split into parts that
//                        depend on T only (never on the thread count); within a part the values
//                        centred on the part's first row are summed (Σ d, Σ d²) in float32 over
//                        blocks of 16 rows and the block sums added in float64; the parts are
//                        merged in order (mean, Σ (y - mean)², Chan et al.). Relative error ~1e-6
//                        (float32 block sums), the same bits on any machine load.
// batch_norm_rows_apply: out = y * a + b (float32; relu: max(., 0)), with per channel
//                        a = float(gamma / sqrt(var + eps)), b = float(beta - mean * gamma /
//                        sqrt(var + eps)) computed in float64.
// batch_norm_rows_backward: with x̂ = (y - mean) / sqrt(var + eps) and g = grad_out (relu: 0 where
//                        y * a + b <= 0, the same float32 expression as the forward, so the mask is
//                        the forward's ReLU mask bit for bit):
//                        grad_beta = Σ g, grad_gamma = Σ g·x̂ (Σ g·(y - mean) in float32
//                        blocks added in float64, the same partition),
//                        grad_y = gamma / sqrt(var + eps) · (g - Σg / T - x̂ · Σ g·x̂ / T).
//
// pooled_rows_backward: the sparse part of the backward of a layer whose output rows only reach the
//                        loss through a segment max, z = x · wᵀ then pooled (S, C)[s, q] =
//                        max over segment s of f(z)[r, q] (f per channel: BatchNorm): the gradient
//                        of f(z) is coef[s, q] at row argmax[s, q] of segment s and 0 elsewhere, so
//                        grad_x (T, C_in) = Σ_q coef[s, q] · w[q, :] at row argmax[s, q] (0 in the
//                        other rows) and grad_w (C, C_in) = Σ_s coef[s, q] · x[argmax[s, q], :]:
//                        S · C · C_in multiply-adds each instead of the dense T · C · C_in.
//                        argmax −1 (an empty segment) is skipped; every other argmax must lie in
//                        its segment (offsets, S + 1 values). Sums in a fixed order (q ascending per
//                        row of grad_x, s ascending per row of grad_w): the same bits on any thread
//                        count.
//
// rows_outer_sum:       out (P, Q) = aᵀ · b = Σ_r a[r, :]ᵀ b[r, :] for rows a (T, P), b (T, Q): the
//                        weight gradient gᵀ · x of a channels-last layer (torch's matmul there:
//                        MKL on AMD EPYC runs it at 60-150 GFLOP/s). Every output value is one
//                        fused multiply-add per row, r ascending from 0 (so the same bits on every
//                        ISA and thread count: threads split the output rows); register tiles of
//                        8 x 32 (AVX-512) or 4 x 24 (AVX2) outputs over chunks of rows that stay
//                        in L2. T = 0 gives zeros.
//
// Preconditions (std::invalid_argument naming the argument): t >= 1 and eps >= 0. mean and var are
// those batch_norm_rows_stats returned (not checked); channel data are not checked for finiteness
// (a NaN propagates).
// Threading: parallel_for over the row parts; re-entrant, no global state.
#pragma once

#include <cstdint>

#include "det6d/common.h"

namespace det6d {

void batch_norm_rows_stats(const float* y, Index t, Index c, double* mean,
                           double* var);

void batch_norm_rows_apply(const float* y, Index t, Index c, const double* mean,
                           const double* var, const float* gamma, const float* beta, double eps,
                           bool relu, float* out);

void batch_norm_rows_backward(const float* grad_out, const float* y, Index t,
                              Index c, const double* mean, const double* var,
                              const float* gamma, const float* beta, double eps, bool relu,
                              float* grad_y, float* grad_gamma, float* grad_beta);

void rows_outer_sum(const float* a, Index t, Index p, const float* b, Index q, float* out);

void pooled_rows_backward(const float* coef, const Index* argmax, const Index* offsets,
                          Index segments, const float* x, Index t, Index c_in, const float* w,
                          Index c, float* grad_x, float* grad_w);

}  // namespace det6d
