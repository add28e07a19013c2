// det6d/grouping.h — gathers that feed the per-neighbour MLPs (padded, ragged: DESIGN §7.1/7.3).
//
// Layouts are row-major and channels-last. B clouds, N points, M centres, K slots, C channels.
// Ragged outputs of a batch are concatenated over all B * M segments, cloud-major: segment
// s = b * M + m holds rows [offsets[s], offsets[s + 1]).
//
// group_points:        out (B, M, K, 3 + C)[b, m, k] = [xyz[b, j] - centers[b, m], features[b, j]],
//                      j = indices[b, m, k] (every slot, padding included).
// ragged_offsets:      offsets (B * M + 1) = exclusive prefix sum of counts (B * M); returns T.
// group_points_ragged: rows (T, 3 + C): the same rows for slots k < counts[b, m] only.
// group_ragged_hoisted: rows (T, C) = point_terms[b, j] - center_terms[b, m] for k < counts[b, m]
//                      (first-layer hoisting: W·[p - c; f] = (W_x p + W_f f) - W_x c).
// segment_max:         out (S, C)[s] = max over rows [offsets[s], offsets[s + 1]) of values (T, C);
//                      0 for an empty segment; a NaN in a segment propagates (as numpy's max).
//                      argmax (S, C) (optional, nullptr: not computed): the row of values holding
//                      that max, the first one on ties (the tie rule of max_pool2d), the first NaN
//                      when the max is NaN; -1 for an empty segment.
// segment_max_backward: grad_values (T, C) = 0 except grad_values[argmax[s, q], q] = grad[s, q]
//                      (every row written: no zero-filled buffer needed); argmax must be rows of
//                      its segment (checked), as segment_max returns them.
// gather_rows_hoisted: rows (T, C)[r] = point_terms[src[r]] - center_terms[s] for the rows r of
//                      segment s (the training step's flat form of group_ragged_hoisted: frames
//                      already concatenated, src indexes all N source rows).
// gather_rows_hoisted_backward: grad_point (N, C) = sum of grad_rows[r] over rows with src[r] = j;
//                      grad_center (S, C) = -(sum of grad_rows over segment s). Sums run in row
//                      order whatever the thread count.
//
// Subtractions are single float32 operations, so results equal numpy's element for element.
// Preconditions checked here (std::invalid_argument naming the argument): every used index in
// [0, N); 0 <= counts <= K; offsets start at 0, never decrease and end at T; argmax rows inside
// their segment. Channel data are copied, never checked for finiteness.
//
// Threading: parallel_for over centres (group_points) or over parts of about equal row counts
// (ragged ops, segment_max: counts drift along the centre order), disjoint output rows; results
// do not depend on the thread count. Re-entrant, no global state.
#pragma once

#include <cstdint>

#include "det6d/common.h"

namespace det6d {

void group_points(const float* xyz, const float* features, Index c, const float* centers,
                  const Index* indices, Index batch, Index n, Index m,
                  Index k, float* out);

Index ragged_offsets(const Index* counts, Index segments, Index k,
                            Index* offsets);

void group_points_ragged(const float* xyz, const float* features, Index c,
                         const float* centers, const Index* indices,
                         const Index* offsets, Index batch, Index n,
                         Index m, Index k, float* rows);

void group_ragged_hoisted(const float* point_terms, const float* center_terms, Index c,
                          const Index* indices, const Index* offsets,
                          Index batch, Index n, Index m, Index k,
                          float* rows);

void segment_max(const float* values, Index t, Index c, const Index* offsets,
                 Index segments, float* out, Index* argmax = nullptr);

void segment_max_backward(const float* grad, const Index* argmax, Index t,
                          Index c, const Index* offsets, Index segments,
                          float* grad_values);

void gather_rows_hoisted(const float* point_terms, Index n, const float* center_terms,
                         Index c, const Index* src, const Index* offsets,
                         Index segments, Index t, float* rows);

void gather_rows_hoisted_backward(const float* grad_rows, const Index* src,
                                  const Index* offsets, Index segments,
                                  Index t, Index c, Index n,
                                  float* grad_point, float* grad_center);

}  // namespace det6d
