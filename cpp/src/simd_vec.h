// simd_vec.h — private to sampling.cpp: the lane-count templates of the FPS kernels (GCC/Clang
// vector extensions) and their butterfly reductions. Why vector extensions here rather than
// target_clones: see sampling.cpp's header.
#pragma once

#include <cstdint>
#include <utility>

#include "det6d/common.h"

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC diagnostic ignored "-Wpsabi"  // wide vectors stay inside sampling.cpp; no ABI exposure
#endif

namespace det6d {
namespace fps {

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

}  // namespace fps
}  // namespace det6d
