// sampling.cpp — exact D-FPS / S-FPS with KD-leaf pruning, and F-FPS (see det6d/sampling.h).
//
// The hot loops use GCC/Clang vector extensions: templates on the lane count V, instantiated at the
// native width of each ISA (V = 16 AVX-512, 8 AVX2, 4 SSE2/NEON) inside one entry point per ISA that
// follows cpu_isa() (det6d/cpu.h). (DET6D_MULTIVERSIONED does not fit here: a fixed wide vector
// type that the compiler must split for a narrower clone is lowered lane by lane through memory,
// ~8x slower; so each width is its own instantiation.)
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

#include "det6d/cpu.h"
#include "det6d/parallel.h"
#include "kd_leaves.h"
#include "simd_vec.h"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wpsabi"  // wide vectors stay inside this file; no ABI exposure
#endif

namespace det6d {
namespace {

using namespace fps;  // the leaf layout (kd_leaves.h) and the vector helpers (simd_vec.h)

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
// Lanes of the process's cpu_isa() (det6d/cpu.h; DET6D_ISA caps it): 16 AVX-512, 8 AVX2, 4 SSE2.
int vector_width() {
  switch (cpu_isa()) {
    case Isa::kAvx512:
      return 16;
    case Isa::kAvx2:
      return 8;
    default:
      return 4;
  }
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
