// kd_leaves.cpp — the KD-leaf builder of the FPS kernels (see kd_leaves.h).
#include "kd_leaves.h"

#include <cstddef>

namespace det6d {
namespace fps {

namespace {

struct KdPoint {
  float c[3];
  std::int32_t i;
};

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

}  // namespace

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

}  // namespace fps
}  // namespace det6d
