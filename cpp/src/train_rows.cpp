// train_rows.cpp — fused BatchNorm (+ ReLU) row kernels of the training step (see
// det6d/train_rows.h).
#include "det6d/train_rows.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#include "det6d/common.h"
#include "det6d/cpu.h"
#include "det6d/parallel.h"

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define DET6D_OUTER_X86 1
#include <immintrin.h>
#endif

namespace det6d {

namespace {

// The row partition of the reductions: a function of T only (never of the thread count), so the
// float64 partial sums, combined in part order, are the same bits on any machine load.
constexpr Index kRowsPerPart = 2048, kMaxParts = 64;

Index row_parts(Index t) {
  return std::max<Index>(1, std::min(kMaxParts, t / kRowsPerPart));
}

Index part_begin(Index t, Index parts, Index p) {
  return t / parts * p + t % parts * p / parts;
}

// Rows per float32 partial sum: the reductions run in float32 SIMD (8 lanes, no conversions)
// over blocks of 16 rows of centred values, and each block's sums are added into float64 totals.
// A block sum of 16 terms carries a relative error of ~16 u = 1e-6; the float64 pass it replaced
// was compute-bound (4 lanes, a conversion per element) and slower than torch's float32 kernel.
constexpr Index kBlockRows = 16;

// Σ d and Σ d² per channel over rows [r0, r1), d = y - shift (float32; shift near the data keeps
// Σ d² - (Σ d)² / n free of cancellation): float32 block sums into float64 s1, s2. f1, f2: C
// floats of scratch.
DET6D_MULTIVERSIONED(void, sums_part, (const float* __restrict y, Index c, Index r0, Index r1, const float* __restrict shift, double* __restrict s1, double* __restrict s2, float* __restrict f1, float* __restrict f2),
                      (y, c, r0, r1, shift, s1, s2, f1, f2)) {
  for (Index q = 0; q < c; ++q) s1[q] = s2[q] = 0.0;
  for (Index rb = r0; rb < r1; rb += kBlockRows) {
    const Index re = std::min(rb + kBlockRows, r1);
    for (Index q = 0; q < c; ++q) f1[q] = f2[q] = 0.0f;
    Index r = rb;
    for (; r + 2 <= re; r += 2) {
      const float* a = y + r * c;
      for (Index q = 0; q < c; ++q) {
        const float d0 = a[q] - shift[q], d1 = a[c + q] - shift[q];
        f1[q] += d0 + d1;
        f2[q] += d0 * d0 + d1 * d1;
      }
    }
    for (; r < re; ++r) {
      const float* a = y + r * c;
      for (Index q = 0; q < c; ++q) {
        const float d0 = a[q] - shift[q];
        f1[q] += d0;
        f2[q] += d0 * d0;
      }
    }
    for (Index q = 0; q < c; ++q) {
      s1[q] += f1[q];
      s2[q] += f2[q];
    }
  }
}

// The forward's normalised value; the backward recomputes its ReLU mask with this same
// expression, so both see the same float32 bits.
inline __attribute__((always_inline)) float bn_value(float y, float a, float b) {
  return y * a + b;
}

// The gradient through the ReLU: g where the forward's value is > 0, else +0 (torch's
// threshold_backward). Written as a bit mask, not `? :`: GCC left the select a branch per element
// (mispredicted half the time on random signs, 8x slower); the AND vectorises.
template <bool kRelu>
inline __attribute__((always_inline)) float masked(float g, float y, float a, float b) {
  if (!kRelu) return g;
  std::uint32_t bits;
  std::memcpy(&bits, &g, sizeof bits);
  bits &= 0u - static_cast<std::uint32_t>(bn_value(y, a, b) > 0.0f);
  float out;
  std::memcpy(&out, &bits, sizeof out);
  return out;
}

template <bool kRelu>
inline __attribute__((always_inline)) void apply_rows(const float* __restrict y, Index c,
                                                      Index r0, Index r1,
                                                      const float* __restrict a,
                                                      const float* __restrict b,
                                                      float* __restrict out) {
  for (Index r = r0; r < r1; ++r) {
    const float* yr = y + r * c;
    float* o = out + r * c;
    for (Index q = 0; q < c; ++q) {
      const float v = bn_value(yr[q], a[q], b[q]);
      o[q] = kRelu ? (v < 0.0f ? 0.0f : v) : v;  // a NaN stays NaN, as torch.relu
    }
  }
}

DET6D_MULTIVERSIONED(void, apply_part, (const float* __restrict y, Index c, Index r0, Index r1, const float* __restrict a, const float* __restrict b, bool relu, float* __restrict out),
                      (y, c, r0, r1, a, b, relu, out)) {
  if (relu)
    apply_rows<true>(y, c, r0, r1, a, b, out);
  else
    apply_rows<false>(y, c, r0, r1, a, b, out);
}

// g = grad_out masked by the ReLU (relu), Σ g and Σ g·(y - mean) per channel over rows [r0, r1):
// float32 block sums (as sums_part) into float64 sg, sgd; f1, f2: C floats of scratch.
template <bool kRelu>
inline __attribute__((always_inline)) void grad_sums_rows(
    const float* __restrict go, const float* __restrict y, Index c, Index r0,
    Index r1, const float* __restrict a, const float* __restrict b,
    const float* __restrict mean, double* __restrict sg, double* __restrict sgd,
    float* __restrict f1, float* __restrict f2) {
  for (Index q = 0; q < c; ++q) sg[q] = sgd[q] = 0.0;
  for (Index rb = r0; rb < r1; rb += kBlockRows) {
    const Index re = std::min(rb + kBlockRows, r1);
    for (Index q = 0; q < c; ++q) f1[q] = f2[q] = 0.0f;
    for (Index r = rb; r < re; ++r) {
      const float* gr = go + r * c;
      const float* yr = y + r * c;
      for (Index q = 0; q < c; ++q) {
        const float g = masked<kRelu>(gr[q], yr[q], a[q], b[q]);
        f1[q] += g;
        f2[q] += g * (yr[q] - mean[q]);
      }
    }
    for (Index q = 0; q < c; ++q) {
      sg[q] += f1[q];
      sgd[q] += f2[q];
    }
  }
}

DET6D_MULTIVERSIONED(void, grad_sums_part, (const float* __restrict go, const float* __restrict y, Index c, Index r0, Index r1, const float* __restrict a, const float* __restrict b, bool relu, const float* __restrict mean, double* __restrict sg, double* __restrict sgd, float* __restrict f1, float* __restrict f2),
                      (go, y, c, r0, r1, a, b, relu, mean, sg, sgd, f1, f2)) {
  if (relu)
    grad_sums_rows<true>(go, y, c, r0, r1, a, b, mean, sg, sgd, f1, f2);
  else
    grad_sums_rows<false>(go, y, c, r0, r1, a, b, mean, sg, sgd, f1, f2);
}

// grad_y = (g - m1 - (y - mean) * m2) * k per channel (float32).
template <bool kRelu>
inline __attribute__((always_inline)) void grad_rows(
    const float* __restrict go, const float* __restrict y, Index c, Index r0,
    Index r1, const float* __restrict a, const float* __restrict b,
    const float* __restrict mean, const float* __restrict m1, const float* __restrict m2,
    const float* __restrict k, float* __restrict gy) {
  for (Index r = r0; r < r1; ++r) {
    const float* gr = go + r * c;
    const float* yr = y + r * c;
    float* o = gy + r * c;
    for (Index q = 0; q < c; ++q) {
      const float g = masked<kRelu>(gr[q], yr[q], a[q], b[q]);
      o[q] = (g - m1[q] - (yr[q] - mean[q]) * m2[q]) * k[q];
    }
  }
}

DET6D_MULTIVERSIONED(void, grad_part, (const float* __restrict go, const float* __restrict y, Index c, Index r0, Index r1, const float* __restrict a, const float* __restrict b, bool relu, const float* __restrict mean, const float* __restrict m1, const float* __restrict m2, const float* __restrict k, float* __restrict gy),
                      (go, y, c, r0, r1, a, b, relu, mean, m1, m2, k, gy)) {
  if (relu)
    grad_rows<true>(go, y, c, r0, r1, a, b, mean, m1, m2, k, gy);
  else
    grad_rows<false>(go, y, c, r0, r1, a, b, mean, m1, m2, k, gy);
}

// Per-part float64 sums (two arrays of C per part, and 2 C floats of scratch), computed by
// part(r0, r1, s1, s2, f1, f2) on the threads; returns them, the parts in row order.
template <typename PartFn>
std::vector<double> part_sums(Index t, Index c, PartFn&& part) {
  const Index parts = row_parts(t);
  std::vector<double> acc(static_cast<size_t>(parts * 2 * c));
  parallel_for(parts, 1, [&](Index pb, Index pe) {
    std::vector<float> scratch(static_cast<size_t>(2 * c));
    for (Index p = pb; p < pe; ++p) {
      double* a = acc.data() + p * 2 * c;
      part(part_begin(t, parts, p), part_begin(t, parts, p + 1), a, a + c, scratch.data(),
           scratch.data() + c);
    }
  });
  return acc;
}

// Rows in parts of >= 2048 (enough work per thread start), the same split as the reductions.
template <typename Fn>
void for_row_parts(Index t, Fn&& fn) {
  const Index parts = row_parts(t);
  parallel_for(parts, 1, [&](Index pb, Index pe) {
    fn(part_begin(t, parts, pb), part_begin(t, parts, pe));
  });
}

struct Affine {
  std::vector<float> a, b;
};

Affine coefficients(Index c, const double* mean, const double* var, const float* gamma,
                    const float* beta, double eps) {
  Affine f{std::vector<float>(static_cast<size_t>(c)), std::vector<float>(static_cast<size_t>(c))};
  for (Index q = 0; q < c; ++q) {
    const double scale = static_cast<double>(gamma[q]) / std::sqrt(var[q] + eps);
    f.a[q] = static_cast<float>(scale);
    f.b[q] = static_cast<float>(static_cast<double>(beta[q]) - mean[q] * scale);
  }
  return f;
}

void check_rows(Index t, double eps) {
  DET6D_CHECK(t >= 1, "y: expected at least 1 row, got ", t);
  DET6D_CHECK(eps >= 0.0, "eps: expected a value >= 0, got ", eps);
}

}  // namespace

void batch_norm_rows_stats(const float* y, Index t, Index c, double* mean,
                           double* var) {
  DET6D_CHECK(t >= 1, "y: expected at least 1 row, got ", t);
  const Index parts = row_parts(t);
  // each part's values centred on its first row (close to the data: no cancellation)
  const std::vector<double> acc = part_sums(
      t, c, [&](Index r0, Index r1, double* s1, double* s2, float* f1, float* f2) {
        sums_part(y, c, r0, r1, y + r0 * c, s1, s2, f1, f2);
      });
  // parts merged in order (Chan et al.): mean and M2 = Σ (y - mean)², float64
  std::vector<double> m2(static_cast<size_t>(c));
  double n = 0.0;
  for (Index p = 0; p < parts; ++p) {
    const Index r0 = part_begin(t, parts, p);
    const double np = static_cast<double>(part_begin(t, parts, p + 1) - r0);
    const double* s1 = acc.data() + p * 2 * c;
    const double* s2 = s1 + c;
    const double tot = n + np;
    for (Index q = 0; q < c; ++q) {
      const double mp = static_cast<double>(y[r0 * c + q]) + s1[q] / np;
      const double m2p = std::max(0.0, s2[q] - s1[q] * s1[q] / np);
      if (p == 0) {
        mean[q] = mp;
        m2[q] = m2p;
      } else {
        const double delta = mp - mean[q];
        mean[q] += delta * (np / tot);
        m2[q] += m2p + delta * delta * (n * np / tot);
      }
    }
    n = tot;
  }
  for (Index q = 0; q < c; ++q) var[q] = m2[q] / n;
}

void batch_norm_rows_apply(const float* y, Index t, Index c, const double* mean,
                           const double* var, const float* gamma, const float* beta, double eps,
                           bool relu, float* out) {
  check_rows(t, eps);
  const Affine f = coefficients(c, mean, var, gamma, beta, eps);
  for_row_parts(t, [&](Index r0, Index r1) {
    apply_part(y, c, r0, r1, f.a.data(), f.b.data(), relu, out);
  });
}

void batch_norm_rows_backward(const float* grad_out, const float* y, Index t,
                              Index c, const double* mean, const double* var,
                              const float* gamma, const float* beta, double eps, bool relu,
                              float* grad_y, float* grad_gamma, float* grad_beta) {
  check_rows(t, eps);
  const Affine f = coefficients(c, mean, var, gamma, beta, eps);
  std::vector<float> meanf(static_cast<size_t>(c)), m1(static_cast<size_t>(c)),
      m2(static_cast<size_t>(c)), k(static_cast<size_t>(c));
  for (Index q = 0; q < c; ++q) meanf[q] = static_cast<float>(mean[q]);
  const std::vector<double> acc = part_sums(
      t, c, [&](Index r0, Index r1, double* s1, double* s2, float* f1, float* f2) {
        grad_sums_part(grad_out, y, c, r0, r1, f.a.data(), f.b.data(), relu, meanf.data(), s1,
                       s2, f1, f2);
      });
  const Index parts = row_parts(t);
  const double n = static_cast<double>(t);
  for (Index q = 0; q < c; ++q) {
    double sg = 0.0, sgd = 0.0;
    for (Index p = 0; p < parts; ++p) {
      sg += acc[p * 2 * c + q];
      sgd += acc[p * 2 * c + c + q];
    }
    const double invstd = 1.0 / std::sqrt(var[q] + eps);
    // Σ g·x̂ = invstd · Σ g·(y - mean): the sums used the float32 mean, hence the correction
    const double sgx = (sgd + (static_cast<double>(meanf[q]) - mean[q]) * sg) * invstd;
    grad_beta[q] = static_cast<float>(sg);
    grad_gamma[q] = static_cast<float>(sgx);
    m1[q] = static_cast<float>(sg / n);
    m2[q] = static_cast<float>(sgx / n * invstd);
    k[q] = static_cast<float>(static_cast<double>(gamma[q]) * invstd);
  }
  for_row_parts(t, [&](Index r0, Index r1) {
    grad_part(grad_out, y, c, r0, r1, f.a.data(), f.b.data(), relu, meanf.data(), m1.data(),
              m2.data(), k.data(), grad_y);
  });
}

namespace {

// The two sparse sweeps of pooled_rows_backward, compiled per ISA (DET6D_MULTIVERSIONED); the
// inner loop is out[k] += a · v[k] (one multiply and one add: -ffp-contract=off), so every ISA
// gives the same bits. (Sweeping C_in in blocks of 64 columns, to keep the re-read rows in L2,
// measured slower on the head's 1024 × 512 layer: 94 vs 51 ms, the per-entry overhead repeated.)
// grad_x rows of segments [s0, s1): Σ_q coef · w[q] at row argmax[s, q].
DET6D_MULTIVERSIONED(void, scatter_w_rows, (const float* __restrict coef, const Index* __restrict argmax, Index c, const float* __restrict w, Index c_in, Index s0, Index s1, float* __restrict grad_x),
                     (coef, argmax, c, w, c_in, s0, s1, grad_x)) {
  for (Index s = s0; s < s1; ++s)
    for (Index q = 0; q < c; ++q) {
      const Index r = argmax[s * c + q];
      if (r < 0) continue;
      const float a = coef[s * c + q];
      const float* v = w + q * c_in;
      float* out = grad_x + r * c_in;
      for (Index k = 0; k < c_in; ++k) out[k] += a * v[k];
    }
}

// grad_w rows [q0, q1): Σ_s coef[s, q] · x[argmax[s, q]], s ascending.
DET6D_MULTIVERSIONED(void, gather_x_rows, (const float* __restrict coef, const Index* __restrict argmax, Index segments, Index c, const float* __restrict x, Index c_in, Index q0, Index q1, float* __restrict grad_w),
                     (coef, argmax, segments, c, x, c_in, q0, q1, grad_w)) {
  for (Index s = 0; s < segments; ++s)
    for (Index q = q0; q < q1; ++q) {
      const Index r = argmax[s * c + q];
      if (r < 0) continue;
      const float a = coef[s * c + q];
      const float* v = x + r * c_in;
      float* out = grad_w + q * c_in;
      for (Index k = 0; k < c_in; ++k) out[k] += a * v[k];
    }
}

// ---- rows_outer_sum --------------------------------------------------------------------------

// Rows per pass over the output tiles: a chunk of a and of b (≤ ~512 KB) stays in L2 while every
// tile of the thread's output rows takes its products (the tile is loaded and stored once a chunk).
Index outer_chunk(Index p, Index q) {
  return std::max<Index>(16, std::min<Index>(256, (512 * 1024 / 4) / std::max<Index>(1, p + q)));
}

// out rows [p0, p1), every column: the portable path (std::fma: the vector paths' rounding).
void outer_portable(const float* a, Index t, Index p, const float* b, Index q, Index p0, Index p1,
                    float* out) {
  for (Index r = 0; r < t; ++r) {
    const float* ar = a + r * p;
    const float* br = b + r * q;
    for (Index i = p0; i < p1; ++i) {
      float* o = out + i * q;
      for (Index j = 0; j < q; ++j) o[j] = std::fma(ar[i], br[j], o[j]);
    }
  }
}

#ifdef DET6D_OUTER_X86

// One output row's 32 columns (the tail rows below a multiple of 8) over rows [r0, r1).
__attribute__((target("avx512f,fma"))) inline void outer_tile512_1(
    const float* a, Index p, const float* b, Index q, Index r0, Index r1, __mmask16 m0,
    __mmask16 m1, float* out) {
  __m512 c0 = _mm512_maskz_loadu_ps(m0, out), c1 = _mm512_maskz_loadu_ps(m1, out + 16);
  for (Index r = r0; r < r1; ++r) {
    const __m512 av = _mm512_set1_ps(a[r * p]);
    c0 = _mm512_fmadd_ps(av, _mm512_maskz_loadu_ps(m0, b + r * q), c0);
    c1 = _mm512_fmadd_ps(av, _mm512_maskz_loadu_ps(m1, b + r * q + 16), c1);
  }
  _mm512_mask_storeu_ps(out, m0, c0);
  _mm512_mask_storeu_ps(out + 16, m1, c1);
}

// The 8 x 32 tile with its 16 accumulators as named variables: GCC 12 keeps an array of vectors
// in memory and stores all 16 every row (measured: ~60 GFLOP/s on 2 Zen 5 cores instead of ~200).
__attribute__((target("avx512f,fma"))) inline void outer_tile512_8(
    const float* a, Index p, const float* b, Index q, Index r0, Index r1, __mmask16 m0,
    __mmask16 m1, float* out) {
#define DET6D_OUTER_ROW(i) \
  __m512 c##i##0 = _mm512_maskz_loadu_ps(m0, out + (i) * q), \
         c##i##1 = _mm512_maskz_loadu_ps(m1, out + (i) * q + 16);
  DET6D_OUTER_ROW(0) DET6D_OUTER_ROW(1) DET6D_OUTER_ROW(2) DET6D_OUTER_ROW(3)
  DET6D_OUTER_ROW(4) DET6D_OUTER_ROW(5) DET6D_OUTER_ROW(6) DET6D_OUTER_ROW(7)
#undef DET6D_OUTER_ROW
  for (Index r = r0; r < r1; ++r) {
    const float* ar = a + r * p;
    const float* br = b + r * q;
    const __m512 b0 = _mm512_maskz_loadu_ps(m0, br), b1 = _mm512_maskz_loadu_ps(m1, br + 16);
#define DET6D_OUTER_FMA(i)                         \
  {                                                \
    const __m512 av = _mm512_set1_ps(ar[i]);       \
    c##i##0 = _mm512_fmadd_ps(av, b0, c##i##0);    \
    c##i##1 = _mm512_fmadd_ps(av, b1, c##i##1);    \
  }
    DET6D_OUTER_FMA(0) DET6D_OUTER_FMA(1) DET6D_OUTER_FMA(2) DET6D_OUTER_FMA(3)
    DET6D_OUTER_FMA(4) DET6D_OUTER_FMA(5) DET6D_OUTER_FMA(6) DET6D_OUTER_FMA(7)
#undef DET6D_OUTER_FMA
  }
#define DET6D_OUTER_STORE(i)                                    \
  _mm512_mask_storeu_ps(out + (i) * q, m0, c##i##0);            \
  _mm512_mask_storeu_ps(out + (i) * q + 16, m1, c##i##1);
  DET6D_OUTER_STORE(0) DET6D_OUTER_STORE(1) DET6D_OUTER_STORE(2) DET6D_OUTER_STORE(3)
  DET6D_OUTER_STORE(4) DET6D_OUTER_STORE(5) DET6D_OUTER_STORE(6) DET6D_OUTER_STORE(7)
#undef DET6D_OUTER_STORE
}

// Chunks of rows outermost: the chunk's rows of a and b stay in L2 while every tile of the
// thread's output rows [p0, p1) takes their products (a b column slice of 32 stays in L1 across the
// tiles of one column block).
__attribute__((target("avx512f,fma"))) void outer_avx512(const float* a, Index t, Index p,
                                                         const float* b, Index q, Index p0,
                                                         Index p1, float* out) {
  const Index chunk = outer_chunk(p, q);
  for (Index r0 = 0; r0 < t; r0 += chunk) {
    const Index r1 = std::min(t, r0 + chunk);
    for (Index j = 0; j < q; j += 32) {
      __mmask16 mk[2];
      for (int v = 0; v < 2; ++v) {
        const Index left = std::max<Index>(0, std::min<Index>(16, q - j - 16 * v));
        mk[v] = static_cast<__mmask16>(left == 16 ? 0xffff : (1u << left) - 1u);
      }
      Index i = p0;
      for (; i + 8 <= p1; i += 8) {
        outer_tile512_8(a + i, p, b + j, q, r0, r1, mk[0], mk[1], out + i * q + j);
      }
      for (; i < p1; ++i) {
        outer_tile512_1(a + i, p, b + j, q, r0, r1, mk[0], mk[1], out + i * q + j);
      }
    }
  }
}

// AVX2: 16 registers, so 4 x 24 tiles (12 accumulators, 3 of b, 1 broadcast).
// (Masked only in the last column block: VMASKMOVPS is slow on AMD cores.)
template <int PT, int NV, bool Masked>
__attribute__((target("avx2,fma"))) inline void outer_tile256(const float* a, Index p,
                                                              const float* b, Index q, Index r0,
                                                              Index r1, const __m256i* mk,
                                                              float* out) {
  __m256 acc[PT][NV];
  for (int i = 0; i < PT; ++i)
    for (int v = 0; v < NV; ++v) {
      acc[i][v] = Masked ? _mm256_maskload_ps(out + i * q + 8 * v, mk[v])
                         : _mm256_loadu_ps(out + i * q + 8 * v);
    }
  for (Index r = r0; r < r1; ++r) {
    const float* ar = a + r * p;
    const float* br = b + r * q;
    __m256 bv[NV];
    for (int v = 0; v < NV; ++v) {
      bv[v] = Masked ? _mm256_maskload_ps(br + 8 * v, mk[v]) : _mm256_loadu_ps(br + 8 * v);
    }
    for (int i = 0; i < PT; ++i) {
      const __m256 av = _mm256_broadcast_ss(ar + i);
      for (int v = 0; v < NV; ++v) acc[i][v] = _mm256_fmadd_ps(av, bv[v], acc[i][v]);
    }
  }
  for (int i = 0; i < PT; ++i)
    for (int v = 0; v < NV; ++v) {
      if (Masked) {
        _mm256_maskstore_ps(out + i * q + 8 * v, mk[v], acc[i][v]);
      } else {
        _mm256_storeu_ps(out + i * q + 8 * v, acc[i][v]);
      }
    }
}

__attribute__((target("avx2,fma"))) void outer_avx2(const float* a, Index t, Index p,
                                                    const float* b, Index q, Index p0, Index p1,
                                                    float* out) {
  const Index chunk = outer_chunk(p, q);
  for (Index r0 = 0; r0 < t; r0 += chunk) {
    const Index r1 = std::min(t, r0 + chunk);
    for (Index j = 0; j < q; j += 24) {
      __m256i mk[3];
      for (int v = 0; v < 3; ++v) {
        const Index left = std::max<Index>(0, std::min<Index>(8, q - j - 8 * v));
        mk[v] = _mm256_cmpgt_epi32(_mm256_set1_epi32(static_cast<int>(left)),
                                   _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
      }
      Index i = p0;
      if (j + 24 <= q) {
        for (; i + 4 <= p1; i += 4) {
          outer_tile256<4, 3, false>(a + i, p, b + j, q, r0, r1, mk, out + i * q + j);
        }
        for (; i < p1; ++i) outer_tile256<1, 3, false>(a + i, p, b + j, q, r0, r1, mk, out + i * q + j);
      } else {
        for (; i + 4 <= p1; i += 4) {
          outer_tile256<4, 3, true>(a + i, p, b + j, q, r0, r1, mk, out + i * q + j);
        }
        for (; i < p1; ++i) outer_tile256<1, 3, true>(a + i, p, b + j, q, r0, r1, mk, out + i * q + j);
      }
    }
  }
}

#endif  // DET6D_OUTER_X86

}  // namespace

void rows_outer_sum(const float* a, Index t, Index p, const float* b, Index q, float* out) {
  DET6D_CHECK(t >= 0 && p >= 0 && q >= 0, "rows_outer_sum: expected non-negative sizes, got t=",
              t, ", p=", p, ", q=", q);
  // threads split the output rows (8 at a time: the AVX-512 tile), each summing every row
  parallel_for(p, 8, [&](Index p0, Index p1) {
    std::fill(out + p0 * q, out + p1 * q, 0.0f);
    if (t == 0 || q == 0) return;
#ifdef DET6D_OUTER_X86
    switch (cpu_isa()) {
      case Isa::kAvx512:
        return outer_avx512(a, t, p, b, q, p0, p1, out);
      case Isa::kAvx2:
        return outer_avx2(a, t, p, b, q, p0, p1, out);
      default:
        break;
    }
#endif
    outer_portable(a, t, p, b, q, p0, p1, out);
  });
}

void pooled_rows_backward(const float* coef, const Index* argmax, const Index* offsets,
                          Index segments, const float* x, Index t, Index c_in, const float* w,
                          Index c, float* grad_x, float* grad_w) {
  DET6D_CHECK(offsets[0] == 0 && offsets[segments] == t, "offsets: expected 0 ... ", t,
              " (the rows of x), got ", offsets[0], " ... ", offsets[segments]);
  for (Index s = 0; s < segments; ++s) {
    DET6D_CHECK(offsets[s + 1] >= offsets[s], "offsets: expected non-decreasing values, got ",
                offsets[s], " then ", offsets[s + 1], " at ", s);
    for (Index q = 0; q < c; ++q) {
      const Index r = argmax[s * c + q];
      DET6D_CHECK(r == -1 || (r >= offsets[s] && r < offsets[s + 1]),
                  "argmax: expected rows of the segment [", offsets[s], ", ", offsets[s + 1],
                  ") or -1 at (segment ", s, ", channel ", q, "), got ", r);
    }
  }
  // grad_x: segments own disjoint rows, so threads split the segments.
  parallel_for(segments, 16, [&](Index s0, Index s1) {
    std::fill(grad_x + offsets[s0] * c_in, grad_x + offsets[s1] * c_in, 0.0f);
    scatter_w_rows(coef, argmax, c, w, c_in, s0, s1, grad_x);
  });
  // grad_w: threads split the output channels; each row sums over the segments in order.
  parallel_for(c, 8, [&](Index q0, Index q1) {
    std::fill(grad_w + q0 * c_in, grad_w + q1 * c_in, 0.0f);
    gather_x_rows(coef, argmax, segments, c, x, c_in, q0, q1, grad_w);
  });
}

}  // namespace det6d
