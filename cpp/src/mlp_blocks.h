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
#include "det6d/parallel.h"

namespace det6d {
namespace detail {

// Preconditions shared by the fused ops (std::invalid_argument naming the argument otherwise).
inline void check_groups(std::int64_t n, std::int64_t m, const std::int64_t* indices,
                         const std::int64_t* counts, std::int64_t k) {
  DET6D_CHECK(n >= 0 && m >= 0 && k >= 1, "mlp_max_hoisted: bad sizes N=", n, " M=", m, " K=", k);
  for (std::int64_t i = 0; i < m; ++i) {
    const std::int64_t c = counts[i];
    DET6D_CHECK(c >= 0 && c <= k, "counts: expected values in [0, ", k, "], got ", c,
                " at centre ", i);
    for (std::int64_t r = 0; r < c; ++r) {
      const std::int64_t j = indices[i * k + r];
      DET6D_CHECK(j >= 0 && j < n, "indices: expected values in [0, ", n, "), got ", j,
                  " at centre ", i, " slot ", r);
    }
  }
}

struct CentreBlocks {
  std::int64_t workers = 1;  // threads that run (<= m)
  std::int64_t step = 1;     // centres per claim
};

// Claim size: about `target` rows per claim, but >= 16 claims per worker so that uneven groups
// balance, and at most 64 centres.
inline CentreBlocks plan_blocks(std::int64_t m, const std::int64_t* counts, std::int64_t target) {
  CentreBlocks b;
  b.workers = std::max<std::int64_t>(1, std::min<std::int64_t>(get_num_threads(), m));
  std::int64_t total = 0;
  for (std::int64_t i = 0; i < m; ++i) total += counts[i];
  const std::int64_t avg = std::max<std::int64_t>(1, total / std::max<std::int64_t>(m, 1));
  b.step = std::max<std::int64_t>(
      1, std::min({target / avg, m / (b.workers * 16), std::int64_t{64}}));
  return b;
}

// Runs `make_worker(w)` → worker on each of plan.workers threads; a worker is called as
// `add(i, rows)` for every claimed centre i (it gathers centre i's rows at row `rows` of its block
// and returns how many it added) and `flush(rows)` when its block holds >= target rows and once
// at the end. Workers are built in the calling thread (one malloc arena for their blocks).
template <class Worker>
void run_blocks(std::int64_t m, std::int64_t target, const CentreBlocks& plan,
                std::vector<Worker>& workers) {
  std::atomic<std::int64_t> next{0};
  parallel_for(plan.workers, 1, [&](std::int64_t b, std::int64_t e) {
    for (std::int64_t w = b; w < e; ++w) {
      Worker& wk = workers[static_cast<size_t>(w)];
      std::int64_t rows = 0;
      for (;;) {
        const std::int64_t i0 = next.fetch_add(plan.step, std::memory_order_relaxed);
        if (i0 >= m) break;
        const std::int64_t i1 = std::min(m, i0 + plan.step);
        for (std::int64_t i = i0; i < i1; ++i) {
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
