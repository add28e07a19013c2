// kd_leaves.h — private to the FPS kernels: the KD-leaf layout of one slice (structure of arrays,
// leaves padded to kW, groups of kW leaves) and its builder.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "aligned.h"
#include "det6d/common.h"

namespace det6d {
namespace fps {

using detail::AlignedBuffer;
using detail::round_up;

constexpr int kW = 16;  // layout block: leaves padded to kW entries, kW leaves per group (>= V)
constexpr Index kLeafSize = 128;  // max points per KD leaf (best of 48..256 on KITTI 16384 -> 4096)
constexpr Index kSplitSample = 63;  // keys sampled per KD node to pick its split value
constexpr float kInitDist = 1e10f;
constexpr double kMinWeight = 1e-12;
constexpr std::int32_t kBigIdx = std::numeric_limits<std::int32_t>::max();
// Pad entries have temp = score = -1 so they never win an argmax over real values (>= 0).
constexpr float kPadValue = -1.0f;

// ---------------------------------------------------------------------------------------------
// KD leaves: the points of one slice in leaf order, structure of arrays, each leaf padded to kW.
// Consecutive runs of kW leaves (neighbours in depth-first order, so spatially close) form a group
// with the union box and the maxima of its leaves: a pick first tests the groups, then the leaves of
// the groups it may touch, and the argmax runs over the group maxima.

struct Leaves {
  Index n = 0;               // real points
  Index num = 0;             // leaves
  Index num_pad = 0;         // leaves rounded up to kW (padded leaves never update, never win)
  Index groups = 0;          // num_pad / kW
  Index groups_pad = 0;      // groups rounded up to kW
  std::vector<Index> begin;  // leaf l owns entries [begin[l], begin[l + 1]), a multiple of kW
  AlignedBuffer<float> x, y, z, t;    // coordinates and current min distance
  AlignedBuffer<float> w, s;          // S-FPS only: weights and current scores
  AlignedBuffer<std::int32_t> orig;   // local index of each entry (kBigIdx for pads)
  // Per leaf (index l) and per group (index g, the same layout): box, max temp (the pruning
  // bound), max score (S-FPS; equals max temp for D-FPS) and the lowest local index attaining it.
  AlignedBuffer<float> bx0, bx1, by0, by1, bz0, bz1, tmax, smax;
  AlignedBuffer<std::int32_t> sarg;
  AlignedBuffer<float> gx0, gx1, gy0, gy1, gz0, gz1, gtmax, gsmax;
  AlignedBuffer<std::int32_t> gsarg;
  std::vector<unsigned char> tiny;  // S-FPS: leaf holds a weight below 1e-12 (double path)
};

// S-FPS weight as the kernels use it: NaN counts as 0 (the lowest weight: its score is the 1e-12
// floor times the distance) and +Inf as the largest float, so that every score is a number >= 0
// (an Inf weight times temp 0 would be NaN) and no leaf maximum can be NaN. Finite weights are
// used as given, so finite input keeps the reference's bits.
inline float clean_weight(float w) {
  if (std::isnan(w)) return 0.0f;
  return w > std::numeric_limits<float>::max() ? std::numeric_limits<float>::max() : w;
}

// Recomputes the maxima of group g from its leaves (same tie rule as the leaves).
inline void refresh_group(Leaves& L, Index g) {
  float tm = kPadValue, sm = kPadValue;
  std::int32_t arg = kBigIdx;
  for (Index l = g * kW; l < (g + 1) * kW; ++l) {
    tm = std::max(tm, L.tmax[l]);
    if (L.smax[l] > sm || (L.smax[l] == sm && L.sarg[l] < arg)) {
      sm = L.smax[l];
      arg = L.sarg[l];
    }
  }
  L.gtmax[g] = tm;
  L.gsmax[g] = sm;
  L.gsarg[g] = arg;
}

// Builds the leaves of the n points xyz (n, 3) (weights w (n,) for S-FPS, else nullptr): see
// kd_leaves.cpp.
void build_leaves(const float* xyz, const float* w, Index n, Leaves& L);

}  // namespace fps
}  // namespace det6d
