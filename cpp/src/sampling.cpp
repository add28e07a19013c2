// sampling.cpp — exact D-FPS / S-FPS with KD-leaf pruning, and F-FPS (see det6d/sampling.h).
//
// The hot loops use GCC/Clang vector extensions: templates on the lane count V, instantiated at the
// native width of each ISA (V = 16 AVX-512, 8 AVX2, 4 SSE2/NEON) inside one entry point per ISA that
// is picked at run time. (DET6D_TARGET_CLONES does not fit here: a fixed wide vector type that the
// compiler must split for a narrower clone is lowered lane by lane through memory, ~8x slower.)
// Every lane computes exactly the scalar expression of the reference (no reassociation, no FMA), so
// all widths and the scalar fallback give identical bits.
#include "det6d/sampling.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <new>
#include <numeric>
#include <stdexcept>
#include <utility>
#include <vector>

#include "aligned.h"
#include "det6d/parallel.h"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wpsabi"  // wide vectors stay inside this file; no ABI exposure
#endif

namespace det6d {
namespace {

constexpr int kW = 16;  // layout block: leaves padded to kW entries, kW leaves per group (>= V)
constexpr Index kLeafSize = 128;  // max points per KD leaf (best of 48..256 on KITTI 16384 -> 4096)
constexpr Index kSplitSample = 63;  // keys sampled per KD node to pick its split value
constexpr float kInitDist = 1e10f;
constexpr double kMinWeight = 1e-12;
constexpr std::int32_t kBigIdx = std::numeric_limits<std::int32_t>::max();
// Pad entries have temp = score = -1 so they never win an argmax over real values (>= 0).
constexpr float kPadValue = -1.0f;

using detail::round_up;
using detail::AlignedBuffer;

// DET6D_SCALAR_FPS forces the scalar fallback (used to check it against the vector path).
#if (defined(__GNUC__) || defined(__clang__)) && !defined(DET6D_SCALAR_FPS)
#define DET6D_HAVE_VEC 1
#define DET6D_INLINE inline __attribute__((always_inline))
#define DET6D_FFPS_INLINE DET6D_INLINE

template <int V>
struct VT;
template <>
struct VT<4> {
  typedef float f __attribute__((vector_size(16)));
  typedef std::int32_t i __attribute__((vector_size(16)));
};
template <>
struct VT<8> {
  typedef float f __attribute__((vector_size(32)));
  typedef std::int32_t i __attribute__((vector_size(32)));
};
template <>
struct VT<16> {
  typedef float f __attribute__((vector_size(64)));
  typedef std::int32_t i __attribute__((vector_size(64)));
};
template <int V>
using vf_t = typename VT<V>::f;
template <int V>
using vi_t = typename VT<V>::i;

template <int V>
DET6D_INLINE vf_t<V> loadf(const float* p) {
  vf_t<V> v;
  std::memcpy(&v, __builtin_assume_aligned(p, sizeof(vf_t<V>)), sizeof v);
  return v;
}
template <int V>
DET6D_INLINE vi_t<V> loadi(const std::int32_t* p) {
  vi_t<V> v;
  std::memcpy(&v, __builtin_assume_aligned(p, sizeof(vi_t<V>)), sizeof v);
  return v;
}
template <int V>
DET6D_INLINE void storef(float* p, vf_t<V> v) {
  std::memcpy(__builtin_assume_aligned(p, sizeof(vf_t<V>)), &v, sizeof v);
}
// 0 + s: a broadcast that GCC schedules best here. It maps -0 to +0, which changes no result: a
// difference x - (±0) differs at most in the sign of a zero, and only squares of it are used.
template <int V>
DET6D_INLINE vf_t<V> bcast(float s) {
  return vf_t<V>{} + s;
}
template <int V>
DET6D_INLINE vi_t<V> bcasti(std::int32_t s) {
  return vi_t<V>{} + s;
}
template <int V, std::size_t... I>
DET6D_INLINE vi_t<V> lane_ids_impl(std::index_sequence<I...>) {
  return vi_t<V>{static_cast<std::int32_t>(I)...};
}
template <int V>
DET6D_INLINE vi_t<V> lane_ids() {
  return lane_ids_impl<V>(std::make_index_sequence<V>{});
}
template <int V, std::size_t... I>
DET6D_INLINE vi_t<V> lane_bits_impl(std::index_sequence<I...>) {
  return vi_t<V>{static_cast<std::int32_t>(1u << I)...};
}

// Lane j <- lane j ^ D (a butterfly step of the reductions below).
template <int D, typename T, typename M, std::size_t... I>
DET6D_INLINE T swap_lanes(T v, std::index_sequence<I...>) {
#if defined(__clang__)
  return __builtin_shufflevector(v, v, static_cast<int>(I ^ D)...);
#else
  return __builtin_shuffle(v, M{static_cast<std::int32_t>(I ^ D)...});
#endif
}
struct MaxOp {
  template <typename T>
  DET6D_INLINE T operator()(T a, T b) const {
    return a > b ? a : b;
  }
};
struct MinOp {
  template <typename T>
  DET6D_INLINE T operator()(T a, T b) const {
    return a < b ? a : b;
  }
};
struct OrOp {
  template <typename T>
  DET6D_INLINE T operator()(T a, T b) const {
    return a | b;
  }
};
// Reduction of all V lanes (every lane ends up holding it; lane 0 is returned).
template <int V, typename T, typename Op>
DET6D_INLINE auto reduce(T v, Op op) {
  using M = vi_t<V>;
  const auto seq = std::make_index_sequence<V>{};
  if constexpr (V >= 16) v = op(v, swap_lanes<8, T, M>(v, seq));
  if constexpr (V >= 8) v = op(v, swap_lanes<4, T, M>(v, seq));
  v = op(v, swap_lanes<2, T, M>(v, seq));
  v = op(v, swap_lanes<1, T, M>(v, seq));
  return v[0];
}
template <int V>
DET6D_INLINE float hmax(vf_t<V> v) {
  return reduce<V>(v, MaxOp{});
}
template <int V>
DET6D_INLINE std::int32_t hmin(vi_t<V> v) {
  return reduce<V>(v, MinOp{});
}
// Bit j set <=> lane j of the comparison mask is true.
template <int V>
DET6D_INLINE unsigned bitmask(vi_t<V> m) {
  return static_cast<unsigned>(reduce<V>(m & lane_bits_impl<V>(std::make_index_sequence<V>{}), OrOp{}));
}
#else
#define DET6D_HAVE_VEC 0
#define DET6D_FFPS_INLINE inline
#endif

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

struct KdPoint {
  float c[3];
  std::int32_t i;
};

// Recomputes the maxima of group g from its leaves (same tie rule as the leaves).
void refresh_group(Leaves& L, Index g) {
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

// Copies src[lo, hi) to dst: the points with goes_left(i) to [lo, mid), the others to [mid, hi),
// both in their order. Branch-free: the side of a point is a coin flip for the branch predictor.
template <typename F>
void stable_partition_to(const KdPoint* __restrict src, KdPoint* __restrict dst, Index lo, Index hi,
                         Index mid, F&& goes_left) {
  Index l = lo, r = mid;
  for (Index i = lo; i < hi; ++i) {
    const Index left = goes_left(i);
    const Index pos = left ? l : r;
    l += left;
    r += left ^ 1;
    dst[pos] = src[i];
  }
}

// Splits at a sampled median until a node has <= kLeafSize points; the split axis is the widest side
// of the node's (loose) box. Both only steer the shape of the tree (any tree gives the same picks):
// leaf boxes are recomputed tight. Splits are stable partitions, so every node, and hence every leaf,
// keeps its points in ascending index order: the first maximum in leaf order is the lowest index.
// Leaf and group maxima are initialised for temp = 1e10 (S-FPS scores are set by the caller, see
// rescore_leaf_scalar).
void build_leaves(const float* xyz, const float* w, Index n, Leaves& L) {
  // Two buffers: a node at depth d lives in buf[d % 2] and writes its children into the other one
  // over the same range; pending nodes have disjoint ranges, so nothing live is overwritten.
  std::vector<KdPoint> buf[2];
  buf[0].resize(static_cast<size_t>(n));
  buf[1].resize(static_cast<size_t>(n));
  std::vector<float> keys(static_cast<size_t>(kSplitSample)), exact_keys;
  float root[6] = {xyz[0], xyz[0], xyz[1], xyz[1], xyz[2], xyz[2]};  // lo/hi per axis
  for (Index i = 0; i < n; ++i) {
    KdPoint& p = buf[0][static_cast<size_t>(i)];
    for (int a = 0; a < 3; ++a) {
      p.c[a] = xyz[3 * i + a];
      root[2 * a] = std::min(root[2 * a], p.c[a]);
      root[2 * a + 1] = std::max(root[2 * a + 1], p.c[a]);
    }
    p.i = static_cast<std::int32_t>(i);
  }
  struct Node {
    Index lo, hi;
    int depth;
    float box[6];
  };
  struct Range {
    Index lo, hi;
    int side;  // buffer holding the leaf's points
  };
  std::vector<Range> ranges;
  std::vector<Node> stack;
  stack.push_back(Node{0, n, 0, {root[0], root[1], root[2], root[3], root[4], root[5]}});
  while (!stack.empty()) {
    const Node nd = stack.back();
    stack.pop_back();
    const int side = nd.depth & 1;
    if (nd.hi - nd.lo <= kLeafSize) {
      ranges.push_back(Range{nd.lo, nd.hi, side});
      continue;
    }
    int axis = 0;
    for (int a = 1; a < 3; ++a)
      if (nd.box[2 * a + 1] - nd.box[2 * a] > nd.box[2 * axis + 1] - nd.box[2 * axis]) axis = a;
    const KdPoint* src = buf[side].data();
    KdPoint* dst = buf[side ^ 1].data();
    // Split value: the median of a strided sample of the node's keys. Any split gives the same
    // picks; a sampled median keeps the tree balanced enough at a fraction of a full selection.
    const Index cnt = nd.hi - nd.lo;
    const Index ns = std::min<Index>(cnt, kSplitSample);
    float* k = keys.data();
    for (Index j = 0; j < ns; ++j) k[j] = src[nd.lo + j * cnt / ns].c[axis];
    std::nth_element(k, k + ns / 2, k + ns);
    float split = k[ns / 2];
    Index n_left = 0;
    for (Index i = nd.lo; i < nd.hi; ++i) n_left += src[i].c[axis] < split;
    // n_left == 0 happens when the sampled median is the minimum (many equal keys): try "<=".
    bool le = false;
    if (n_left == 0) {
      for (Index i = nd.lo; i < nd.hi; ++i) n_left += src[i].c[axis] <= split;
      le = true;
    }
    auto partition = [src, dst, &nd](Index mid, auto&& goes_left) {
      stable_partition_to(src, dst, nd.lo, nd.hi, mid, goes_left);
    };
    if (n_left < cnt / 16 || n_left > cnt - cnt / 16) {
      // A lopsided sample (skewed or duplicated keys): split at the exact median instead, the
      // left half taking the keys below it and then keys equal to it in index order. This bounds
      // the depth by log2(n) + O(1) on any input.
      exact_keys.resize(static_cast<size_t>(cnt));
      for (Index i = 0; i < cnt; ++i) exact_keys[i] = src[nd.lo + i].c[axis];
      std::nth_element(exact_keys.begin(), exact_keys.begin() + cnt / 2, exact_keys.end());
      split = exact_keys[cnt / 2];
      Index below = 0;
      for (Index i = 0; i < cnt / 2; ++i) below += exact_keys[i] < split;
      Index eq_left = cnt / 2 - below;
      n_left = cnt / 2;
      partition(nd.lo + n_left, [&](Index i) {
        const float v = src[i].c[axis];
        const Index take = (v == split) & (eq_left > 0);
        eq_left -= take;
        return static_cast<Index>(v < split) | take;
      });
    } else if (le) {
      partition(nd.lo + n_left, [&](Index i) { return static_cast<Index>(src[i].c[axis] <= split); });
    } else {
      partition(nd.lo + n_left, [&](Index i) { return static_cast<Index>(src[i].c[axis] < split); });
    }
    const Index mid = nd.lo + n_left;
    Node left_node = nd, right_node = nd;
    left_node.hi = mid;
    left_node.depth = right_node.depth = nd.depth + 1;
    right_node.lo = mid;
    left_node.box[2 * axis + 1] = split;
    right_node.box[2 * axis] = split;
    stack.push_back(right_node);
    stack.push_back(left_node);  // popped first: leaves come out depth first, left to right
  }

  L.n = n;
  L.num = static_cast<Index>(ranges.size());
  L.num_pad = round_up(L.num, kW);
  L.groups = L.num_pad / kW;
  L.groups_pad = round_up(L.groups, kW);
  L.begin.assign(static_cast<size_t>(L.num + 1), 0);
  for (Index l = 0; l < L.num; ++l)
    L.begin[l + 1] = L.begin[l] + round_up(ranges[l].hi - ranges[l].lo, kW);
  const Index total = L.begin[L.num];
  for (auto* b : {&L.x, &L.y, &L.z, &L.t}) b->reset(total);
  L.orig.reset(total);
  if (w) {
    L.w.reset(total);
    L.s.reset(total);
    L.tiny.assign(static_cast<size_t>(L.num), 0);
  }
  for (auto* b : {&L.bx0, &L.bx1, &L.by0, &L.by1, &L.bz0, &L.bz1, &L.tmax, &L.smax})
    b->reset(L.num_pad);
  L.sarg.reset(L.num_pad);
  for (auto* b : {&L.gx0, &L.gx1, &L.gy0, &L.gy1, &L.gz0, &L.gz1, &L.gtmax, &L.gsmax})
    b->reset(L.groups_pad);
  L.gsarg.reset(L.groups_pad);

  for (Index l = 0; l < L.num_pad; ++l) {
    if (l >= L.num) {  // padded leaf: box at the origin, max -1 => always skipped, never the argmax
      L.bx0[l] = L.bx1[l] = L.by0[l] = L.by1[l] = L.bz0[l] = L.bz1[l] = 0.0f;
      L.tmax[l] = L.smax[l] = kPadValue;
      L.sarg[l] = kBigIdx;
      continue;
    }
    const Index lo = ranges[l].lo, hi = ranges[l].hi;
    const KdPoint* pts = buf[ranges[l].side].data();
    const Index b = L.begin[l], e = L.begin[l + 1];
    const KdPoint& p0 = pts[lo];
    float mn[3] = {p0.c[0], p0.c[1], p0.c[2]}, mx[3] = {p0.c[0], p0.c[1], p0.c[2]};
    for (Index k = b; k < e; ++k) {
      const bool real = k - b < hi - lo;
      const KdPoint& p = pts[real ? lo + (k - b) : lo];  // pads copy the leaf's first point
      L.x[k] = p.c[0];
      L.y[k] = p.c[1];
      L.z[k] = p.c[2];
      L.t[k] = real ? kInitDist : kPadValue;
      L.orig[k] = real ? p.i : kBigIdx;
      if (w) {
        const float wk = real ? clean_weight(w[p.i]) : 1.0f;
        L.w[k] = wk;
        if (real && static_cast<double>(wk) < kMinWeight) L.tiny[static_cast<size_t>(l)] = 1;
      }
      for (int a = 0; a < 3; ++a) {
        mn[a] = std::min(mn[a], p.c[a]);
        mx[a] = std::max(mx[a], p.c[a]);
      }
    }
    L.bx0[l] = mn[0];
    L.bx1[l] = mx[0];
    L.by0[l] = mn[1];
    L.by1[l] = mx[1];
    L.bz0[l] = mn[2];
    L.bz1[l] = mx[2];
    L.tmax[l] = kInitDist;
    L.smax[l] = kInitDist;
    L.sarg[l] = p0.i;
  }
  for (Index g = 0; g < L.groups_pad; ++g) {
    if (g >= L.groups) {
      L.gx0[g] = L.gx1[g] = L.gy0[g] = L.gy1[g] = L.gz0[g] = L.gz1[g] = 0.0f;
      L.gtmax[g] = L.gsmax[g] = kPadValue;
      L.gsarg[g] = kBigIdx;
      continue;
    }
    const Index l0 = g * kW, l1 = std::min((g + 1) * kW, L.num);  // real leaves of the group
    L.gx0[g] = L.bx0[l0];
    L.gx1[g] = L.bx1[l0];
    L.gy0[g] = L.by0[l0];
    L.gy1[g] = L.by1[l0];
    L.gz0[g] = L.bz0[l0];
    L.gz1[g] = L.bz1[l0];
    for (Index l = l0 + 1; l < l1; ++l) {
      L.gx0[g] = std::min(L.gx0[g], L.bx0[l]);
      L.gx1[g] = std::max(L.gx1[g], L.bx1[l]);
      L.gy0[g] = std::min(L.gy0[g], L.by0[l]);
      L.gy1[g] = std::max(L.gy1[g], L.by1[l]);
      L.gz0[g] = std::min(L.gz0[g], L.bz0[l]);
      L.gz1[g] = std::max(L.gz1[g], L.bz1[l]);
    }
    refresh_group(L, g);
  }
}

// Every real entry scores >= 0 > the pads' -1 (finite xyz, clean weights), so the argmax is always
// a real point; this one compare per pick keeps a broken invariant from reading out of bounds.
inline void check_pick(Index pick, Index n) {
  if (pick < 0 || pick >= n)
    throw std::runtime_error(format("det6d internal error: FPS pick ", pick, " outside [0, ", n,
                                    ") (please report the input)"));
}

// S-FPS score of one entry, exactly as the reference: float(double(t) * max(double(w), 1e-12)).
inline float score_exact(float t, float w) {
  return static_cast<float>(static_cast<double>(t) * std::max(static_cast<double>(w), kMinWeight));
}

// Scalar S-FPS leaf refresh for leaves holding a weight < 1e-12 (the floor is not a float, so the
// double product is needed); also used once at start-up for every leaf. Temps must be current.
void rescore_leaf_scalar(Leaves& L, Index l) {
  const Index b = L.begin[l], e = L.begin[l + 1];
  float tm = kPadValue, sm = kPadValue;
  std::int32_t arg = kBigIdx;
  for (Index k = b; k < e; ++k) {
    const float t = L.t[k];
    const float sc = L.orig[k] == kBigIdx ? kPadValue : score_exact(t, L.w[k]);
    L.s[k] = sc;
    tm = std::max(tm, t);
    if (sc > sm) {  // strict: first maximum in leaf order = lowest index
      sm = sc;
      arg = L.orig[k];
    }
  }
  L.tmax[l] = tm;
  L.smax[l] = sm;
  L.sarg[l] = arg;
}

// ---------------------------------------------------------------------------------------------
// Hot loops.

#if DET6D_HAVE_VEC

// Boxes i..i+15 (SoA) whose float distance to p is below their bound, as a 16-bit mask. The gap per
// axis and the squared sum use the rounding sequence of a point distance, and rounding is
// monotone, so the box value is <= the float d² of every point inside: a box at or beyond its
// bound holds no point whose temp can drop.
template <int V>
DET6D_INLINE unsigned box_hits(const float* x0, const float* x1, const float* y0, const float* y1,
                               const float* z0, const float* z1, const float* bound, Index i,
                               vf_t<V> vx, vf_t<V> vy, vf_t<V> vz) {
  using vf = vf_t<V>;
  const vf zero = bcast<V>(0.0f);
  unsigned mask = 0;
  for (int j = 0; j < kW; j += V) {
    const Index o = i + j;
    const vf a0 = loadf<V>(x0 + o) - vx, a1 = vx - loadf<V>(x1 + o);
    const vf b0 = loadf<V>(y0 + o) - vy, b1 = vy - loadf<V>(y1 + o);
    const vf c0 = loadf<V>(z0 + o) - vz, c1 = vz - loadf<V>(z1 + o);
    vf gx = a0 > a1 ? a0 : a1, gy = b0 > b1 ? b0 : b1, gz = c0 > c1 ? c0 : c1;
    gx = gx > zero ? gx : zero;
    gy = gy > zero ? gy : zero;
    gz = gz > zero ? gz : zero;
    const vf lb = (gx * gx + gy * gy) + gz * gz;
    mask |= bitmask<V>(lb < loadf<V>(bound + o)) << j;
  }
  return mask;
}

// Group g's maxima from its kW leaves: max temp, max score and the lowest index attaining it.
template <int V>
DET6D_INLINE void refresh_group_vec(Leaves& L, Index g) {
  using vf = vf_t<V>;
  using vi = vi_t<V>;
  const Index l = g * kW;
  vf tm = loadf<V>(L.tmax.data() + l), sm = loadf<V>(L.smax.data() + l);
  for (int j = V; j < kW; j += V) {
    const vf t = loadf<V>(L.tmax.data() + l + j), s = loadf<V>(L.smax.data() + l + j);
    tm = t > tm ? t : tm;
    sm = s > sm ? s : sm;
  }
  const float best = hmax<V>(sm);
  const vf vb = bcast<V>(best);
  const vi big = bcasti<V>(kBigIdx);
  vi va = big;
  for (int j = 0; j < kW; j += V) {
    // Two single-compare selects: GCC scalarises "(cmp) & (cmp) ? a : b" under AVX-512.
    const vi a = loadf<V>(L.smax.data() + l + j) == vb ? loadi<V>(L.sarg.data() + l + j) : big;
    va = a < va ? a : va;
  }
  L.gtmax[g] = hmax<V>(tm);
  L.gsmax[g] = best;
  L.gsarg[g] = hmin<V>(va);
}

// Calls fn(l) for every leaf whose temps a pick at p may lower (groups first, then their leaves),
// then refreshes the maxima of the groups that changed. fn must be inlined (always_inline).
template <int V, typename Fn>
DET6D_INLINE void for_each_touched_leaf(Leaves& L, float px, float py, float pz, Fn&& fn) {
  const vf_t<V> vx = bcast<V>(px), vy = bcast<V>(py), vz = bcast<V>(pz);
  for (Index gg = 0; gg < L.groups_pad; gg += kW) {
    unsigned gm = box_hits<V>(L.gx0.data(), L.gx1.data(), L.gy0.data(), L.gy1.data(),
                              L.gz0.data(), L.gz1.data(), L.gtmax.data(), gg, vx, vy, vz);
    while (gm) {
      const Index g = gg + __builtin_ctz(gm);
      gm &= gm - 1;
      unsigned lm = box_hits<V>(L.bx0.data(), L.bx1.data(), L.by0.data(), L.by1.data(),
                                L.bz0.data(), L.bz1.data(), L.tmax.data(), g * kW, vx, vy, vz);
      if (!lm) continue;
      while (lm) {
        fn(g * kW + __builtin_ctz(lm));
        lm &= lm - 1;
      }
      refresh_group_vec<V>(L, g);
    }
  }
}

// Global argmax over the group maxima: max value, then the lowest index among groups holding it.
template <int V>
DET6D_INLINE std::int32_t leaf_argmax(const Leaves& L) {
  using vf = vf_t<V>;
  using vi = vi_t<V>;
  vf vm = bcast<V>(kPadValue);
  for (Index g = 0; g < L.groups_pad; g += V) {
    const vf v = loadf<V>(L.gsmax.data() + g);
    vm = v > vm ? v : vm;
  }
  const vf best = bcast<V>(hmax<V>(vm));
  const vi big = bcasti<V>(kBigIdx);
  vi va = big;
  for (Index g = 0; g < L.groups_pad; g += V) {
    const vi a = loadf<V>(L.gsmax.data() + g) == best ? loadi<V>(L.gsarg.data() + g) : big;
    va = a < va ? a : va;
  }
  return hmin<V>(va);
}

// Lowers the temps of entries [k, k + V) to their squared distance to the pick (vx, vy, vz) and
// returns the new temps.
template <int V>
DET6D_INLINE vf_t<V> lower_temps(Leaves& L, Index k, vf_t<V> vx, vf_t<V> vy, vf_t<V> vz) {
  using vf = vf_t<V>;
  const vf dx = loadf<V>(L.x.data() + k) - vx;
  const vf dy = loadf<V>(L.y.data() + k) - vy;
  const vf dz = loadf<V>(L.z.data() + k) - vz;
  const vf d = (dx * dx + dy * dy) + dz * dz;
  vf t = loadf<V>(L.t.data() + k);
  t = d < t ? d : t;
  storef<V>(L.t.data() + k, t);
  return t;
}

// Running argmax per lane over blocks of V values; strict ">" keeps the first maximum of each lane,
// i.e. its lowest position, so result() is the maximum and the lowest position holding it.
template <int V>
struct LaneArgmax {
  vf_t<V> max = bcast<V>(-2.0f);
  vi_t<V> pos = bcasti<V>(kBigIdx);

  DET6D_INLINE void update(vf_t<V> v, vi_t<V> p) {
    const vi_t<V> gt = v > max;
    max = gt ? v : max;
    pos = gt ? p : pos;
  }
  DET6D_INLINE std::pair<float, std::int32_t> result() const {
    const float mx = hmax<V>(max);
    return {mx, hmin<V>(max == bcast<V>(mx) ? pos : bcasti<V>(kBigIdx))};
  }
};

// The pick loop of D-FPS and S-FPS: out[0] = first + offset; each pick calls
// update(l, vx, vy, vz) (which must be always_inline) for every leaf whose temps it may lower, to
// lower them and refresh the leaf's maxima, and the next pick is the argmax over the group maxima.
template <int V, typename Update>
DET6D_INLINE void pick_loop(const float* xyz, Leaves& L, Index first, Index m, Index offset,
                            Index* out, Update&& update) {
  out[0] = first + offset;
  Index last = first;
  for (Index i = 1; i < m; ++i) {
    const float px = xyz[3 * last], py = xyz[3 * last + 1], pz = xyz[3 * last + 2];
    const vf_t<V> vx = bcast<V>(px), vy = bcast<V>(py), vz = bcast<V>(pz);
    for_each_touched_leaf<V>(L, px, py, pz, [&](Index l) __attribute__((always_inline)) {
      update(l, vx, vy, vz);
    });
    last = leaf_argmax<V>(L);
    check_pick(last, L.n);
    out[i] = last + offset;
  }
}

template <int V>
DET6D_INLINE void dfps_kernel(const float* xyz, Leaves& L, Index m, Index offset, Index* out) {
  using vf = vf_t<V>;
  const vi_t<V> lanes = lane_ids<V>();
  pick_loop<V>(xyz, L, 0, m, offset, out,
               [&](Index l, vf vx, vf vy, vf vz) __attribute__((always_inline)) {
                 const Index b = L.begin[l], e = L.begin[l + 1];
                 LaneArgmax<V> best;
                 for (Index k = b; k < e; k += V) {
                   best.update(lower_temps<V>(L, k, vx, vy, vz),
                               lanes + static_cast<std::int32_t>(k - b));
                 }
                 const auto [mx, pos] = best.result();
                 L.tmax[l] = mx;
                 L.smax[l] = mx;
                 L.sarg[l] = L.orig[b + pos];
               });
}

template <int V>
DET6D_INLINE void sfps_kernel(const float* xyz, Leaves& L, Index first, Index m, Index offset,
                              Index* out) {
  using vf = vf_t<V>;
  const vi_t<V> lanes = lane_ids<V>();
  pick_loop<V>(xyz, L, first, m, offset, out,
               [&](Index l, vf vx, vf vy, vf vz) __attribute__((always_inline)) {
                 const Index b = L.begin[l], e = L.begin[l + 1];
                 vf vtmax = bcast<V>(-2.0f);
                 LaneArgmax<V> best;
                 for (Index k = b; k < e; k += V) {
                   const vf t = lower_temps<V>(L, k, vx, vy, vz);
                   vtmax = t > vtmax ? t : vtmax;
                   // With w >= 1e-12 the double product of two floats is exact, so rounding it to
                   // float is the float product: the vector path is bit-identical to the reference.
                   const vf sc = t * loadf<V>(L.w.data() + k);
                   storef<V>(L.s.data() + k, sc);
                   best.update(sc, lanes + static_cast<std::int32_t>(k - b));
                 }
                 if (L.tiny[l]) {
                   rescore_leaf_scalar(L, l);
                   return;
                 }
                 const auto [mx, pos] = best.result();
                 L.tmax[l] = hmax<V>(vtmax);
                 L.smax[l] = mx;
                 L.sarg[l] = L.orig[b + pos];
               });
}

#else  // scalar fallback (compilers without vector extensions)

template <typename Fn>
void for_each_touched_leaf(const Leaves& L, float px, float py, float pz, Fn&& fn) {
  for (Index l = 0; l < L.num; ++l) {
    const float gx = std::max(std::max(L.bx0[l] - px, px - L.bx1[l]), 0.0f);
    const float gy = std::max(std::max(L.by0[l] - py, py - L.by1[l]), 0.0f);
    const float gz = std::max(std::max(L.bz0[l] - pz, pz - L.bz1[l]), 0.0f);
    if ((gx * gx + gy * gy) + gz * gz < L.tmax[l]) fn(l);
  }
}

std::int32_t leaf_argmax(const Leaves& L) {
  float best = kPadValue;
  std::int32_t arg = kBigIdx;
  for (Index l = 0; l < L.num; ++l)
    if (L.smax[l] > best || (L.smax[l] == best && L.sarg[l] < arg)) {
      best = L.smax[l];
      arg = L.sarg[l];
    }
  return arg;
}

void update_temps(Leaves& L, Index l, float px, float py, float pz) {
  for (Index k = L.begin[l]; k < L.begin[l + 1]; ++k) {
    const float dx = L.x[k] - px, dy = L.y[k] - py, dz = L.z[k] - pz;
    const float d = (dx * dx + dy * dy) + dz * dz;
    if (d < L.t[k]) L.t[k] = d;
  }
}

// The pick loop of D-FPS and S-FPS (as the vector one above).
template <typename Update>
void pick_loop(const float* xyz, Leaves& L, Index first, Index m, Index offset, Index* out,
               Update&& update) {
  out[0] = first + offset;
  Index last = first;
  for (Index i = 1; i < m; ++i) {
    const float px = xyz[3 * last], py = xyz[3 * last + 1], pz = xyz[3 * last + 2];
    for_each_touched_leaf(L, px, py, pz, [&](Index l) {
      update_temps(L, l, px, py, pz);
      update(l);
    });
    last = leaf_argmax(L);
    check_pick(last, L.n);
    out[i] = last + offset;
  }
}

void dfps_run(const float* xyz, Leaves& L, Index m, Index offset, Index* out) {
  pick_loop(xyz, L, 0, m, offset, out, [&](Index l) {
    float mx = kPadValue;
    std::int32_t arg = kBigIdx;
    for (Index k = L.begin[l]; k < L.begin[l + 1]; ++k)
      if (L.t[k] > mx) {
        mx = L.t[k];
        arg = L.orig[k];
      }
    L.tmax[l] = L.smax[l] = mx;
    L.sarg[l] = arg;
  });
}

void sfps_run(const float* xyz, Leaves& L, Index first, Index m, Index offset, Index* out) {
  pick_loop(xyz, L, first, m, offset, out, [&](Index l) { rescore_leaf_scalar(L, l); });
}

#endif  // DET6D_HAVE_VEC

// F-FPS: plain O(n·m·(3 + c)) loop over padded SoA arrays; the loops are written so that the
// compiler vectorises them lane-wise without changing any rounding. V = 0: scalar argmax.
template <int V>
DET6D_FFPS_INLINE void ffps_kernel(const float* xyz, const float* feat, Index n, Index c, Index m,
                                   float gamma, Index offset, Index* out) {
  const Index np = round_up(n, kW);
  AlignedBuffer<float> x, y, z, t, acc, f;
  x.reset(np);
  y.reset(np);
  z.reset(np);
  t.reset(np);
  acc.reset(np);
  f.reset(np * std::max<Index>(c, 1));
  for (Index j = 0; j < np; ++j) {
    const Index s = j < n ? j : 0;  // pads copy point 0 and hold temp -1: never the argmax
    x[j] = xyz[3 * s];
    y[j] = xyz[3 * s + 1];
    z[j] = xyz[3 * s + 2];
    t[j] = j < n ? kInitDist : kPadValue;
    for (Index ch = 0; ch < c; ++ch) f[ch * np + j] = feat[s * c + ch];
  }
  out[0] = offset;
  Index last = 0;
  std::vector<float> pf(static_cast<size_t>(std::max<Index>(c, 1)));
  for (Index i = 1; i < m; ++i) {
    const float px = x[last], py = y[last], pz = z[last];
    for (Index ch = 0; ch < c; ++ch) pf[ch] = f[ch * np + last];
    float* __restrict a = acc.data();
    for (Index j = 0; j < np; ++j) a[j] = 0.0f;
    for (Index ch = 0; ch < c; ++ch) {
      const float* __restrict fc = f.data() + ch * np;
      const float q = pf[ch];
      for (Index j = 0; j < np; ++j) {
        const float d = fc[j] - q;
        a[j] = a[j] + d * d;
      }
    }
    float* __restrict tt = t.data();
    const float* __restrict xs = x.data();
    const float* __restrict ys = y.data();
    const float* __restrict zs = z.data();
    for (Index j = 0; j < np; ++j) {
      const float dx = xs[j] - px, dy = ys[j] - py, dz = zs[j] - pz;
      const float dist = std::sqrt((dx * dx + dy * dy) + dz * dz) + gamma * std::sqrt(a[j]);
      const float cur = tt[j];
      tt[j] = dist < cur ? dist : cur;
    }
#if DET6D_HAVE_VEC
    if constexpr (V > 0) {
      const vi_t<V> lanes = lane_ids<V>();
      LaneArgmax<V> best;
      for (Index j = 0; j < np; j += V)
        best.update(loadf<V>(tt + j), lanes + static_cast<std::int32_t>(j));
      last = best.result().second;
      out[i] = last + offset;
      continue;
    }
#endif
    float mx = kPadValue;
    for (Index j = 0; j < n; ++j)
      if (tt[j] > mx) {
        mx = tt[j];
        last = j;
      }
    out[i] = last + offset;
  }
}

// ---------------------------------------------------------------------------------------------
// One entry point per ISA, chosen once at run time (libgcc checks CPU and OS support).

#if DET6D_HAVE_VEC && (defined(__x86_64__) || defined(__i386__))
#define DET6D_X86_DISPATCH 1
int vector_width() {
  static const int width = [] {
    __builtin_cpu_init();
    int w = __builtin_cpu_supports("avx512f") ? 16 : __builtin_cpu_supports("avx2") ? 8 : 4;
    // Tests and benchmarks may ask for a narrower path (never a wider one: that could fault).
    if (const char* env = std::getenv("DET6D_FPS_VECTOR_WIDTH")) {
      const int want = std::atoi(env);
      if (want == 4 || want == 8) w = std::min(w, want);
    }
    return w;
  }();
  return width;
}
#define DET6D_ISA_ENTRY(name, kernel, params, args)                                   \
  __attribute__((target("avx512f"))) void name##_w16 params { kernel<16> args; } \
  __attribute__((target("avx2"))) void name##_w8 params { kernel<8> args; }      \
  void name##_w4 params { kernel<4> args; }                                          \
  void name params {                                                                 \
    const int w = vector_width();                                                    \
    if (w == 16) return name##_w16 args;                                             \
    if (w == 8) return name##_w8 args;                                               \
    name##_w4 args;                                                                  \
  }
#elif DET6D_HAVE_VEC  // e.g. aarch64: NEON is 4 float lanes and always present
int vector_width() { return 4; }
#define DET6D_ISA_ENTRY(name, kernel, params, args) \
  void name params { kernel<4> args; }
#else
int vector_width() { return 1; }
#endif

#if DET6D_HAVE_VEC
DET6D_ISA_ENTRY(dfps_run, dfps_kernel,
                (const float* xyz, Leaves& L, Index m, Index offset, Index* out),
                (xyz, L, m, offset, out))
DET6D_ISA_ENTRY(sfps_run, sfps_kernel,
                (const float* xyz, Leaves& L, Index first, Index m, Index offset, Index* out),
                (xyz, L, first, m, offset, out))
DET6D_ISA_ENTRY(ffps_run, ffps_kernel,
                (const float* xyz, const float* feat, Index n, Index c, Index m, float gamma,
                 Index offset, Index* out),
                (xyz, feat, n, c, m, gamma, offset, out))
#else
void ffps_run(const float* xyz, const float* feat, Index n, Index c, Index m, float gamma,
              Index offset, Index* out) {
  ffps_kernel<0>(xyz, feat, n, c, m, gamma, offset, out);
}
#endif

}  // namespace

int fps_vector_width() { return vector_width(); }

void check_sample_args(Index batch, Index n, Index start, Index end, Index m) {
  DET6D_CHECK(batch >= 0, "xyz: expected batch >= 0, got ", batch);
  DET6D_CHECK(start >= 0 && start < end && end <= n, "start, end: expected 0 <= start < end <= ", n,
              ", got start=", start, ", end=", end);
  DET6D_CHECK(end - start < (Index{1} << 31), "xyz: expected fewer than 2^31 points per slice, got ",
              end - start);
  DET6D_CHECK(m >= 1 && m <= end - start, "num_samples: expected 1 <= num_samples <= ",
              end - start, ", got ", m);
}

static void check_finite_xyz(const float* xyz, Index batch, Index n, Index start, Index end) {
  for (Index b = 0; b < batch; ++b) {
    const float* p = xyz + (b * n + start) * 3;
    const Index cnt = (end - start) * 3;
    // Branch-free (vectorised) first pass: a float is NaN or Inf iff its exponent bits are all set.
    std::uint32_t bad = 0;
    for (Index j = 0; j < cnt; ++j) {
      std::uint32_t bits;
      std::memcpy(&bits, p + j, sizeof bits);
      bad |= static_cast<std::uint32_t>((bits & 0x7f800000u) == 0x7f800000u);
    }
    if (!bad) continue;
    for (Index j = 0; j < cnt; ++j) {
      DET6D_CHECK(std::isfinite(p[j]), "xyz: expected finite values, got ", p[j], " at row (", b,
                  ", ", start + j / 3, ")");
    }
  }
}

void furthest_point_sample(const float* xyz, Index batch, Index n, Index start, Index end, Index m,
                           Index* out) {
  check_sample_args(batch, n, start, end, m);
  check_finite_xyz(xyz, batch, n, start, end);
  parallel_for(batch, 1, [&](Index b0, Index b1) {
    for (Index b = b0; b < b1; ++b) {
      const float* p = xyz + (b * n + start) * 3;
      Leaves L;
      build_leaves(p, nullptr, end - start, L);
      dfps_run(p, L, m, start, out + b * m);
    }
  });
}

void weighted_furthest_point_sample(const float* xyz, const float* weights, Index batch, Index n,
                                    Index start, Index end, Index m, Index* out) {
  check_sample_args(batch, n, start, end, m);
  check_finite_xyz(xyz, batch, n, start, end);
  parallel_for(batch, 1, [&](Index b0, Index b1) {
    for (Index b = b0; b < b1; ++b) {
      const float* p = xyz + (b * n + start) * 3;
      const float* w = weights + b * n + start;
      const Index cnt = end - start;
      Index first = 0;  // argmax of the (clean) float weights, lowest index on ties
      float wmax = clean_weight(w[0]);
      for (Index j = 1; j < cnt; ++j) {
        const float wj = clean_weight(w[j]);
        if (wj > wmax) {
          first = j;
          wmax = wj;
        }
      }
      Leaves L;
      build_leaves(p, w, cnt, L);
      for (Index l = 0; l < L.num; ++l) rescore_leaf_scalar(L, l);  // scores of temp = 1e10
      for (Index g = 0; g < L.groups; ++g) refresh_group(L, g);
      sfps_run(p, L, first, m, start, out + b * m);
    }
  });
}

void feature_furthest_point_sample(const float* xyz, const float* features, Index batch, Index n,
                                   Index c, Index start, Index end, Index m, float gamma,
                                   Index* out) {
  check_sample_args(batch, n, start, end, m);
  check_finite_xyz(xyz, batch, n, start, end);
  DET6D_CHECK(c >= 0, "features: expected >= 0 channels, got ", c);
  DET6D_CHECK(gamma >= 0.0f && std::isfinite(gamma), "gamma: expected a finite number >= 0, got ",
              gamma);
  parallel_for(batch, 1, [&](Index b0, Index b1) {
    for (Index b = b0; b < b1; ++b) {
      ffps_run(xyz + (b * n + start) * 3, features + (b * n + start) * c, end - start, c, m, gamma,
               start, out + b * m);
    }
  });
}

}  // namespace det6d
