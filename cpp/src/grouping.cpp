// grouping.cpp — padded / ragged gathers and segment max (see det6d/grouping.h).
#include "det6d/grouping.h"

#include <algorithm>
#include <cstdint>
#include <type_traits>

#include "det6d/common.h"
#include "det6d/cpu.h"
#include "det6d/parallel.h"

namespace det6d {

namespace {

inline void check_index(Index j, Index n, Index b, Index i,
                        Index slot, const char* name = "indices") {
  DET6D_CHECK(static_cast<std::uint64_t>(j) < static_cast<std::uint64_t>(n), name,
              ": expected values in [0, ", n, "), got ", j, " at (batch ", b, ", centre ", i,
              ", slot ", slot, ")");
}

// Rows [p - centre, f] of centres [begin, end) of one cloud; the subtraction is the same single
// float32 op as numpy's. po == nullptr: padded (all K slots, row i * K + s); else ragged (the
// po[i + 1] - po[i] real hits, rows from po[i]).
DET6D_MULTIVERSIONED(void, gather_chunk, (const float* __restrict px, const float* __restrict pf, Index c, const float* __restrict pc, const Index* pi, const Index* po, Index b, Index n, Index k, Index begin, Index end, float* __restrict out),
                      (px, pf, c, pc, pi, po, b, n, k, begin, end, out)) {
  const Index w = 3 + c;
  for (Index i = begin; i < end; ++i) {
    const Index cnt = po != nullptr ? po[i + 1] - po[i] : k;
    float* dst = out + (po != nullptr ? po[i] : i * k) * w;
    const float cx = pc[3 * i], cy = pc[3 * i + 1], cz = pc[3 * i + 2];
    for (Index s = 0; s < cnt; ++s, dst += w) {
      const Index j = pi[i * k + s];
      check_index(j, n, b, i, s);
      dst[0] = px[3 * j] - cx;
      dst[1] = px[3 * j + 1] - cy;
      dst[2] = px[3 * j + 2] - cz;
      const float* f = pf + j * c;
      for (Index q = 0; q < c; ++q) dst[3 + q] = f[q];
    }
  }
}

// Rows of centres [begin, end) of one cloud; one cloned call per chunk (not per row), so the ISA
// dispatch costs nothing and the channel loops vectorise for the best ISA. k > 0: centre i's hits
// are pi[i * k + s] (ball-query layout); k == 0: they are pi[po[i] + s] (one source row per
// output row, the flat layout of the training step).
DET6D_MULTIVERSIONED(void, hoisted_chunk, (const float* __restrict pt, const float* __restrict ct, Index c, const Index* pi, const Index* po, Index b, Index n, Index k, Index begin, Index end, float* __restrict rows),
                      (pt, ct, c, pi, po, b, n, k, begin, end, rows)) {
  const char* name = k > 0 ? "indices" : "src";
  for (Index i = begin; i < end; ++i) {
    const Index cnt = po[i + 1] - po[i];
    float* dst = rows + po[i] * c;
    const float* ctr = ct + i * c;
    const Index* hits = k > 0 ? pi + i * k : pi + po[i];
    for (Index s = 0; s < cnt; ++s, dst += c) {
      const Index j = hits[s];
      check_index(j, n, b, i, s, name);
      const float* src = pt + j * c;
      for (Index q = 0; q < c; ++q) dst[q] = src[q] - ctr[q];
    }
  }
}

// acc[q] = max of values[r * c + q0 + q] over rows [r0, r1) (r0 < r1), q < w. A row replaces the
// running max when it is greater, or when it is the first NaN (v != v while acc is not NaN): a NaN
// propagates (as numpy's max) and the first row at the max, or the first NaN, holds it. With kArg,
// rank[q] is then that row's rank in the segment, from a second sweep over the rows (still in L1),
// last to first, keeping the smallest rank equal to the max (or NaN when the max is): tracking the
// rank inside the max loop doubles the live registers of a block and ran 3-5x slower. int32
// ranks (8 lanes beside the 8 floats of an AVX2 register; segments are checked to be shorter than
// 2^31 rows). W is std::integral_constant for the register blocks (a compile-time trip count) and
// Index for the tail; always_inline puts it into each ISA clone of the caller.
template <bool kArg, typename W>
inline __attribute__((always_inline)) void rows_max(const float* __restrict values, Index c,
                                                    Index r0, Index r1,
                                                    Index q0, W w, float* __restrict acc,
                                                    std::int32_t* __restrict rank) {
  const float* v = values + r0 * c + q0;
  const Index width = w;
  for (Index q = 0; q < width; ++q) acc[q] = v[q];
  for (Index r = r0 + 1; r < r1; ++r) {
    v = values + r * c + q0;
    for (Index q = 0; q < width; ++q) {
      const bool take = v[q] > acc[q] || (v[q] != v[q] && acc[q] == acc[q]);
      acc[q] = take ? v[q] : acc[q];
    }
  }
  if (!kArg) return;
  for (Index q = 0; q < width; ++q) rank[q] = 0;
  for (Index r = r1 - 1; r >= r0; --r) {  // the max is in some row: rank is set
    v = values + r * c + q0;
    const std::int32_t k = static_cast<std::int32_t>(r - r0);
    for (Index q = 0; q < width; ++q) {
      const bool hit = v[q] == acc[q] || (v[q] != v[q] && acc[q] != acc[q]);
      rank[q] = hit ? k : rank[q];
    }
  }
}

// Max of segments [begin, end); an empty segment gives 0. kArg: argmax[s * c + q] = the row (in
// values) of that max, -1 for an empty segment.
template <bool kArg>
inline __attribute__((always_inline)) void segment_max_rows(const float* __restrict values,
                                                            Index c,
                                                            const Index* offsets,
                                                            Index begin, Index end,
                                                            float* __restrict out,
                                                            Index* __restrict argmax) {
  constexpr int kBlock = 64;
  using Block = std::integral_constant<int, kBlock>;
  std::int32_t rank[kBlock];
  for (Index s = begin; s < end; ++s) {
    float* o = out + s * c;
    const Index r0 = offsets[s], r1 = offsets[s + 1];
    if (r0 == r1) {
      for (Index q = 0; q < c; ++q) o[q] = 0.0f;
      if (kArg)
        for (Index q = 0; q < c; ++q) argmax[s * c + q] = -1;
      continue;
    }
    Index q0 = 0;
    // Blocks of 64 channels keep the running max in registers across the rows of a segment.
    for (; q0 + kBlock <= c; q0 += kBlock) {
      float acc[kBlock];
      rows_max<kArg>(values, c, r0, r1, q0, Block{}, acc, rank);
      for (int q = 0; q < kBlock; ++q) o[q0 + q] = acc[q];
      if (kArg)
        for (int q = 0; q < kBlock; ++q) argmax[s * c + q0 + q] = r0 + rank[q];
    }
    if (q0 < c) {
      rows_max<kArg>(values, c, r0, r1, q0, c - q0, o + q0, rank);
      if (kArg)
        for (Index q = q0; q < c; ++q) argmax[s * c + q] = r0 + rank[q - q0];
    }
  }
}

DET6D_MULTIVERSIONED(void, segment_max_chunk, (const float* __restrict values, Index c, const Index* offsets, Index begin, Index end, float* __restrict out),
                      (values, c, offsets, begin, end, out)) {
  segment_max_rows<false>(values, c, offsets, begin, end, out, nullptr);
}

DET6D_MULTIVERSIONED(void, segment_argmax_chunk, (const float* __restrict values, Index c, const Index* offsets, Index begin, Index end, float* __restrict out, Index* __restrict argmax),
                      (values, c, offsets, begin, end, out, argmax)) {
  segment_max_rows<true>(values, c, offsets, begin, end, out, argmax);
}

// Backward of segments [begin, end): the segment's rows zeroed, then each channel's gradient
// written to its arg-max row (one pass: the rows are in cache when the values land).
void segment_max_backward_chunk(const float* __restrict grad, const Index* argmax,
                                Index c, const Index* offsets, Index begin,
                                Index end, float* __restrict grad_values) {
  for (Index s = begin; s < end; ++s) {
    const Index r0 = offsets[s], r1 = offsets[s + 1];
    if (r0 == r1) continue;
    std::fill(grad_values + r0 * c, grad_values + r1 * c, 0.0f);
    for (Index q = 0; q < c; ++q) {
      const Index a = argmax[s * c + q];
      DET6D_CHECK(a >= r0 && a < r1, "argmax: expected rows of the segment [", r0, ", ", r1,
                  ") at (segment ", s, ", channel ", q, "), got ", a);
      grad_values[a * c + q] = grad[s * c + q];
    }
  }
}

// Index-add of the rows of segments [begin, end) whose source point lies in [j0, j1) into
// grad_point (N, C), and minus the per-segment sum into grad_center. Rows are visited in order, so
// each sum's order is that of the rows whatever the split (deterministic results).
DET6D_MULTIVERSIONED(void, hoisted_point_grad, (const float* __restrict grad, const Index* src, Index t, Index c, Index n, Index j0, Index j1, float* __restrict grad_point),
                      (grad, src, t, c, n, j0, j1, grad_point)) {
  std::fill(grad_point + j0 * c, grad_point + j1 * c, 0.0f);
  for (Index r = 0; r < t; ++r) {
    const Index j = src[r];
    DET6D_CHECK(static_cast<std::uint64_t>(j) < static_cast<std::uint64_t>(n),
                "src: expected values in [0, ", n, "), got ", j, " at row ", r);
    if (j < j0 || j >= j1) continue;
    const float* g = grad + r * c;
    float* d = grad_point + j * c;
    for (Index q = 0; q < c; ++q) d[q] += g[q];
  }
}

DET6D_MULTIVERSIONED(void, hoisted_center_grad, (const float* __restrict grad, Index c, const Index* offsets, Index begin, Index end, float* __restrict grad_center),
                      (grad, c, offsets, begin, end, grad_center)) {
  for (Index s = begin; s < end; ++s) {
    float* d = grad_center + s * c;
    for (Index q = 0; q < c; ++q) d[q] = 0.0f;
    for (Index r = offsets[s]; r < offsets[s + 1]; ++r) {
      const float* g = grad + r * c;
      for (Index q = 0; q < c; ++q) d[q] -= g[q];
    }
  }
}

// Runs fn(centre_begin, centre_end) over parts of about equal row counts. Ragged work follows the
// rows, and counts drift along the centre order (FPS picks sparse regions first), so splitting by
// centres would leave one thread with most of the rows. Parts hold >= kRowsPerPart rows, so small
// inputs run on the calling thread only.
template <typename Fn>
void parallel_rows(const Index* po, Index m, Fn&& fn) {
  constexpr Index kMaxParts = 64, kRowsPerPart = 2048;
  if (m <= 0) return;
  const Index t = po[m] - po[0];
  const Index parts = std::max<Index>(1, std::min(kMaxParts, t / kRowsPerPart));
  auto centre_at = [&](Index p) -> Index {
    if (p >= parts) return m;
    const Index target = po[0] + t / parts * p + t % parts * p / parts;
    return std::lower_bound(po, po + m, target) - po;
  };
  parallel_for(parts, 1,
               [&](Index pb, Index pe) { fn(centre_at(pb), centre_at(pe)); });
}

}  // namespace

void group_points(const float* xyz, const float* features, Index c, const float* centers,
                  const Index* indices, Index batch, Index n, Index m,
                  Index k, float* out) {
  for (Index b = 0; b < batch; ++b) {
    const float* px = xyz + b * n * 3;
    const float* pf = features + b * n * c;
    const float* pc = centers + b * m * 3;
    const Index* pi = indices + b * m * k;
    float* dst = out + b * m * k * (3 + c);
    parallel_for(m, 64, [&](Index begin, Index end) {
      gather_chunk(px, pf, c, pc, pi, nullptr, b, n, k, begin, end, dst);
    });
  }
}

Index ragged_offsets(const Index* counts, Index segments, Index k,
                            Index* offsets) {
  offsets[0] = 0;
  for (Index s = 0; s < segments; ++s) {
    const Index v = counts[s];
    DET6D_CHECK(v >= 0 && v <= k, "counts: expected values in [0, ", k, "] (num_neighbors), got ",
                v, " at flat centre ", s);
    offsets[s + 1] = offsets[s] + v;
  }
  return offsets[segments];
}

void group_points_ragged(const float* xyz, const float* features, Index c,
                         const float* centers, const Index* indices,
                         const Index* offsets, Index batch, Index n,
                         Index m, Index k, float* rows) {
  for (Index b = 0; b < batch; ++b) {
    const float* px = xyz + b * n * 3;
    const float* pf = features + b * n * c;
    const float* pc = centers + b * m * 3;
    const Index* pi = indices + b * m * k;
    const Index* po = offsets + b * m;
    parallel_rows(po, m, [&](Index begin, Index end) {
      gather_chunk(px, pf, c, pc, pi, po, b, n, k, begin, end, rows);
    });
  }
}

void group_ragged_hoisted(const float* point_terms, const float* center_terms, Index c,
                          const Index* indices, const Index* offsets,
                          Index batch, Index n, Index m, Index k,
                          float* rows) {
  for (Index b = 0; b < batch; ++b) {
    const float* pt = point_terms + b * n * c;
    const float* ct = center_terms + b * m * c;
    const Index* pi = indices + b * m * k;
    const Index* po = offsets + b * m;
    parallel_rows(po, m, [&](Index begin, Index end) {
      hoisted_chunk(pt, ct, c, pi, po, b, n, k, begin, end, rows);
    });
  }
}

// offsets (S + 1): 0 first, non-decreasing, t last (every ragged op's precondition).
static void check_offsets(const Index* offsets, Index segments, Index t) {
  DET6D_CHECK(offsets[0] == 0, "offsets: expected offsets[0] == 0, got ", offsets[0]);
  for (Index s = 0; s < segments; ++s) {
    DET6D_CHECK(offsets[s + 1] >= offsets[s], "offsets: expected non-decreasing values, got ",
                offsets[s + 1], " after ", offsets[s], " at position ", s + 1);
  }
  DET6D_CHECK(offsets[segments] == t, "offsets: expected last value == number of rows of values (",
              t, "), got ", offsets[segments]);
}

void segment_max(const float* values, Index t, Index c, const Index* offsets,
                 Index segments, float* out, Index* argmax) {
  check_offsets(offsets, segments, t);
  if (argmax == nullptr) {
    parallel_rows(offsets, segments, [&](Index begin, Index end) {
      segment_max_chunk(values, c, offsets, begin, end, out);
    });
    return;
  }
  for (Index s = 0; s < segments; ++s) {
    DET6D_CHECK(offsets[s + 1] - offsets[s] <= INT32_MAX,
                "offsets: expected segments shorter than 2^31 rows (argmax), got ",
                offsets[s + 1] - offsets[s], " rows at segment ", s);
  }
  parallel_rows(offsets, segments, [&](Index begin, Index end) {
    segment_argmax_chunk(values, c, offsets, begin, end, out, argmax);
  });
}

void segment_max_backward(const float* grad, const Index* argmax, Index t,
                          Index c, const Index* offsets, Index segments,
                          float* grad_values) {
  check_offsets(offsets, segments, t);
  parallel_rows(offsets, segments, [&](Index begin, Index end) {
    segment_max_backward_chunk(grad, argmax, c, offsets, begin, end, grad_values);
  });
}

void gather_rows_hoisted(const float* point_terms, Index n, const float* center_terms,
                         Index c, const Index* src, const Index* offsets,
                         Index segments, Index t, float* rows) {
  check_offsets(offsets, segments, t);
  parallel_rows(offsets, segments, [&](Index begin, Index end) {
    hoisted_chunk(point_terms, center_terms, c, src, offsets, 0, n, 0, begin, end, rows);
  });
}

void gather_rows_hoisted_backward(const float* grad_rows, const Index* src,
                                  const Index* offsets, Index segments,
                                  Index t, Index c, Index n,
                                  float* grad_point, float* grad_center) {
  check_offsets(offsets, segments, t);
  DET6D_CHECK(n > 0 || t == 0, "src: expected values in [0, 0) (no source points), got ", t,
              " rows");
  parallel_rows(offsets, segments, [&](Index begin, Index end) {
    hoisted_center_grad(grad_rows, c, offsets, begin, end, grad_center);
  });
  // Split by destination point: every thread scans all rows (8 bytes each) and adds those of its
  // points, so no two threads write one row and no atomics are needed.
  parallel_for(n, 4096, [&](Index j0, Index j1) {
    hoisted_point_grad(grad_rows, src, t, c, n, j0, j1, grad_point);
  });
}

}  // namespace det6d
