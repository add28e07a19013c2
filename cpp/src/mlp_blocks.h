// mlp_blocks.h — private: how the fused MLP ops (fp32 mlp.cpp, int8 mlp_int8.cpp) walk the groups.
//
// Both ops check the groups the same way and hand centres to the workers the same way: a worker
// claims a block of consecutive centres with one atomic add (per-centre claims made the two cores
// fight over the counter's cache line in SA1, ~8 rows per centre), gathers their rows into its
// block and pushes the block through the layers whenever it holds >= target rows. Only the row
// format and the layer kernels differ, so they come in as callables.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <vector>

#include "det6d/common.h"
#include "det6d/mlp.h"
#include "det6d/parallel.h"

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define DET6D_MLP_POOL_AVX2 1
#include <immintrin.h>
#endif

namespace det6d {
namespace detail {

// Preconditions shared by the fused ops (std::invalid_argument naming the argument otherwise).
inline void check_groups(Index n, Index m, const Index* indices,
                         const Index* counts, Index k) {
  DET6D_CHECK(n >= 0 && m >= 0 && k >= 1, "mlp_max_hoisted: bad sizes N=", n, " M=", m, " K=", k);
  for (Index i = 0; i < m; ++i) {
    const Index c = counts[i];
    DET6D_CHECK(c >= 0 && c <= k, "counts: expected values in [0, ", k, "], got ", c,
                " at centre ", i);
    for (Index r = 0; r < c; ++r) {
      const Index j = indices[i * k + r];
      DET6D_CHECK(j >= 0 && j < n, "indices: expected values in [0, ", n, "), got ", j,
                  " at centre ", i, " slot ", r);
    }
  }
}

// The dense forms' precondition: rows >= 0, parts of widths >= 1 summing to c0.
inline void check_dense(const DenseInput& x, Index c0) {
  DET6D_CHECK(x.m >= 0 && x.nparts >= 1, "mlp_dense: bad sizes M=", x.m, " parts=", x.nparts);
  Index sum = 0;
  for (int q = 0; q < x.nparts; ++q) {
    DET6D_CHECK(x.widths[q] >= 1, "x[", q, "]: expected >= 1 column, got ", x.widths[q]);
    sum += x.widths[q];
  }
  DET6D_CHECK(sum == c0, "x: expected parts of ", c0, " columns in all (the MLP's input), got ",
              sum);
}

// The packed forms' shared precondition: layer l takes layer l-1's width (layer 0: c0), widths
// >= 1; returns the last width (c0 without layers).
inline Index check_layer_chain(Index c0, const DenseLayer* layers, int num_layers) {
  Index cprev = c0;
  for (int l = 0; l < num_layers; ++l) {
    DET6D_CHECK(layers[l].cin == cprev && layers[l].cout >= 1, "layers[", l,
                "]: expected weights of shape (", cprev, ", C), got (", layers[l].cin, ", ",
                layers[l].cout, ")");
    cprev = layers[l].cout;
  }
  return cprev;
}

// What both ops read and write: the hoisted terms, the groups, the output rows.
struct GroupInputs {
  const float* point_terms;
  const float* center_terms;
  const Index* indices;
  const Index* counts;
  Index k;
  float* out;
};

// The last layer's pool walk, every kernel's: the tile's `rows` rows (vals[r * stride]) in runs of
// equal output rows (rows of one centre are consecutive), reduced in registers by `max(a, b)`, and
// `emit(output row, run)` once per run. Touching memory once per run matters: a load-max-store per
// row made every row wait for the previous row's store to forward (a third of the narrow SA1
// layers' time). Each output row starts at 0, so emit's max with it is also the ReLU.
template <class V, class Max, class Emit>
__attribute__((always_inline)) inline void for_runs(float* const* orow, const V* vals, int stride,
                                                    int rows, Max max, Emit emit) {
  float* cur = orow[0];
  V run = vals[0];
  for (int r = 1; r < rows; ++r) {
    if (orow[r] == cur) {
      run = max(run, vals[r * stride]);
    } else {
      emit(cur, run);
      cur = orow[r];
      run = vals[r * stride];
    }
  }
  emit(cur, run);
}

#ifdef DET6D_MLP_POOL_AVX2
// a target region, not per-function attributes: the lambdas given to for_runs need AVX2 too
#pragma GCC push_options
#pragma GCC target("avx2")
// The mask of the first `left` of 8 int32 / float lanes (none for left <= 0).
__attribute__((always_inline)) inline __m256i mask8(int left) {
  return _mm256_cmpgt_epi32(_mm256_set1_epi32(left), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
}

__attribute__((always_inline)) inline void max_into8(float* o, __m256i mk, __m256 run) {
  _mm256_maskstore_ps(o, mk, _mm256_max_ps(_mm256_maskload_ps(o, mk), run));
}

// Max-pools the last layer's 8-column vectors of `rows` tile rows (vals[r * stride]) into their
// output rows at column `col`, `left` of the 8 columns valid (for_runs).
__attribute__((always_inline)) inline void pool_runs8(float* const* orow, const __m256* vals,
                                                     int stride, int rows, Index col, int left) {
  const __m256i mk = mask8(left);
  for_runs(
      orow, vals, stride, rows, [](__m256 a, __m256 b) { return _mm256_max_ps(a, b); },
      [&](float* o, __m256 run) { max_into8(o + col, mk, run); });
}

// The 16-lane (AVX-512) counterparts: the mask of the first `left` of 16 columns (none for
// left <= 0) and the masked max of a pooled run into its output row.
#pragma GCC target("avx512f")
__attribute__((always_inline)) inline __mmask16 mask16(Index left) {
  return left >= 16 ? static_cast<__mmask16>(0xFFFF)
                    : left <= 0 ? static_cast<__mmask16>(0)
                                : static_cast<__mmask16>((1u << left) - 1u);
}

__attribute__((always_inline)) inline void max_into16(float* o, __mmask16 mk, __m512 run) {
  _mm512_mask_storeu_ps(o, mk, _mm512_max_ps(_mm512_maskz_loadu_ps(mk, o), run));
}
#pragma GCC pop_options
#endif

struct CentreBlocks {
  Index workers = 1;  // threads that run (<= m)
  Index step = 1;     // centres per claim
};

// Claim size: about `target` rows per claim, but >= 16 claims per worker so that uneven groups
// balance, and at most 64 centres.
inline CentreBlocks plan_blocks(Index m, const Index* counts, Index target) {
  CentreBlocks b;
  b.workers = std::max<Index>(1, std::min<Index>(get_num_threads(), m));
  Index total = 0;
  for (Index i = 0; i < m; ++i) total += counts[i];
  const Index avg = std::max<Index>(1, total / std::max<Index>(m, 1));
  b.step = std::max<Index>(
      1, std::min({target / avg, m / (b.workers * 16), Index{64}}));
  return b;
}

// The dense forms' claims (one row per "centre"): a worker per 32 rows up to the thread count,
// >= 16 claims per worker, at most `target` rows per claim.
inline CentreBlocks dense_blocks(Index m, Index target) {
  CentreBlocks b;
  b.workers = std::max<Index>(1, std::min<Index>(get_num_threads(), m / 32 + 1));
  b.step = std::max<Index>(1, std::min<Index>(m / (b.workers * 16), target));
  return b;
}

// The dense forms' output runs: >= 1, widths >= 1 summing to the last layer's c_last columns.
inline void check_dense_out(const DenseOutput& out, Index c_last) {
  DET6D_CHECK(out.nouts >= 1, "mlp_dense: expected >= 1 output, got ", out.nouts);
  Index sum = 0;
  for (int s = 0; s < out.nouts; ++s) {
    DET6D_CHECK(out.widths[s] >= 1, "split[", s, "]: expected >= 1 column, got ", out.widths[s]);
    sum += out.widths[s];
  }
  DET6D_CHECK(sum == c_last, "split: expected widths summing to the MLP's ", c_last,
              " output columns, got ", sum);
}

// Copies one output row (c_last values at `src`) to row i of every output run.
inline void store_dense_row(const DenseOutput& out, Index i, const float* src) {
  for (int s = 0; s < out.nouts; ++s) {
    const Index w = out.widths[s];
    std::copy(src, src + w, out.outs[s] + i * w);
    src += w;
  }
}

// The dense forms' entry (either packed form): checks the rows and the outputs, gives each worker
// of `make(plan, inputs)` the rows, the outputs and the last layer's ReLU flag (set_dense), and
// runs them (one row per "centre").
template <class Make>
void run_dense_form(const DenseInput& x, Index c0, Index c_last, Index target, bool relu_last,
                    const DenseOutput& out, Make make) {
  check_dense(x, c0);
  check_dense_out(out, c_last);
  if (x.m == 0) return;
  const CentreBlocks plan = dense_blocks(x.m, target);
  auto workers = make(plan, GroupInputs{nullptr, nullptr, nullptr, nullptr, 1, nullptr});
  for (auto& w : workers) w.set_dense(&x, &out, relu_last);
  run_blocks(x.m, target, plan, workers);
}

// The grouped (max-pooled) forms' entry, every packed form: checks the groups, plans the blocks
// and runs the workers of `make(plan, inputs)` on them.
template <class Make>
void run_hoisted_form(const float* point_terms, Index n, const float* center_terms, Index m,
                      const Index* indices, const Index* counts, Index k, Index target,
                      float* out, Make make) {
  check_groups(n, m, indices, counts, k);
  if (m == 0) return;
  const CentreBlocks plan = plan_blocks(m, counts, target);
  auto workers = make(plan, GroupInputs{point_terms, center_terms, indices, counts, k, out});
  run_blocks(m, target, plan, workers);
}

// Runs `make_worker(w)` → worker on each of plan.workers threads; a worker is called as
// `add(i, rows)` for every claimed centre i (it gathers centre i's rows at row `rows` of its block
// and returns how many it added) and `flush(rows)` when its block holds >= target rows and once
// at the end. Workers are built in the calling thread (one malloc arena for their blocks).
template <class Worker>
void run_blocks(Index m, Index target, const CentreBlocks& plan,
                std::vector<Worker>& workers) {
  std::atomic<Index> next{0};
  parallel_for(plan.workers, 1, [&](Index b, Index e) {
    for (Index w = b; w < e; ++w) {
      Worker& wk = workers[static_cast<size_t>(w)];
      Index rows = 0;
      for (;;) {
        const Index i0 = next.fetch_add(plan.step, std::memory_order_relaxed);
        if (i0 >= m) break;
        const Index i1 = std::min(m, i0 + plan.step);
        for (Index i = i0; i < i1; ++i) {
          rows += wk.add(i, rows);
          if (rows >= target) {
            wk.flush(rows);
            rows = 0;
          }
        }
      }
      if (rows > 0) wk.flush(rows);
    }
  });
}

}  // namespace detail
}  // namespace det6d
