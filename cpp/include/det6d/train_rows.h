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

}  // namespace det6d
