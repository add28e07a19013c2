// det6d/crop.h — the rows of a point array inside an axis-aligned range (the scan crop of
// preprocessing, DESIGN §6).
//
// points (n, stride) float32 row-major (the first `axes` columns are tested; the others are not
// read); lo, hi (axes,) float32, 1 <= axes <= stride. Row r is inside when lo[a] <= p[r][a] <=
// hi[a] for every tested column a, compared in float32: a NaN value is never inside (every
// comparison with it is false), ±inf only between infinite bounds. Writes the inside rows to
// out[0, count) in increasing order and returns count; `out` must hold n indices.
//
// Why an op: numpy needs a pass over the whole array per comparison and per `&`, plus one for
// np.flatnonzero (~0.5 ms for a 120 k-point KITTI scan on the 2-core Xeon); this is one branch-free
// pass. The float64 limits of the official crop are turned into the equivalent float32 bounds by
// the caller (det6d_rt.preprocess.crop_mask). Single-threaded (memory-bound), re-entrant.
//
// Preconditions (std::invalid_argument otherwise): n >= 0, 1 <= axes <= min(stride, 3).
#pragma once

#include "det6d/common.h"

namespace det6d {

Index crop_rows(const float* points, Index n, Index stride, const float* lo, const float* hi,
                int axes, Index* out);

}  // namespace det6d
