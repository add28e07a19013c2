// mlp_int8.cpp — the fused per-neighbour MLP + max pool on quantised rows (det6d/mlp.h, "int8
// mode", for the arithmetic). Same walk as the fp32 op (mlp_blocks.h): a worker gathers a block of
// rows, quantises them to u7 on the way, runs every layer on the block and max-pools the last one
// into the output rows. Rows are u8 with a stride that is a multiple of 8 (zero padded), weights s8
// packed in panels of <= 16 columns, k in octets: for every octet, the quads k 0..3 then k 4..7,
// each quad 32 bytes per group of 8 columns, each column's 4 weights adjacent — the vpmaddubsw
// layout of one ymm per group, and for a 16-column panel one zmm per quad (vpdpbusd).
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <type_traits>
#include <vector>

#include "aligned.h"
#include "det6d/common.h"
#include "det6d/cpu.h"
#include "det6d/mlp.h"
#include "mlp_blocks.h"

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define DET6D_MLP8_X86 1
#include <immintrin.h>
#endif

namespace det6d {

namespace {

constexpr int kGroup = 8;       // columns per int32 vector group
constexpr int kPanelGroups = 2; // groups per panel (16 columns)
constexpr int kTileRows = 3;    // rows per register tile (3 x 2 groups: 6 accumulators)
constexpr int kTileRowsVnni = 6;  // AVX512-VNNI: 6 rows x 2 panels of 16 columns: 12 zmm accumulators
constexpr Index kTargetRows = 96;
constexpr float kActMax = static_cast<float>(kInt8ActMax);
// The AVX2 kernel's short form (sums8_avx2): int16 sums over runs of octets, widened to int32
// once per run. Each int16 lane of a column sums the products of half the run's inputs (those at
// k % 4 = 0, 1, or at 2, 3: vpmaddubsw pairs adjacent bytes, and the two quads of an octet add
// lane by lane), so a lane stays inside int16 when each half's codes sum to <= kShortSum:
// 64 * 511 = 32 704. One octet always fits (4 * 127 <= 511). The runs of a tile follow its rows'
// codes, block by block of kShortOctets octets (64 inputs): the whole block where every tile row's
// codes fit it, else each half block (kShortHalf octets) that they fit, else octet by octet — the
// long form's widening once per octet. short_flags_avx2 records, per row and block, which fit
// (kFitBlock, kFitHalf0, kFitHalf1). Why per block and half: the codes of dense scenes are larger
// (the demo scene's head: the whole row of the 512-input layer fits in 49 % of 3-row tiles, the
// block in 73 %, the half block in 98 %). Layers of fewer than kShortMinIn inputs keep the long
// form: there the check and the form's set-up cost more than they save (SA layer 0's 16- and
// 32-wide layers ran 20-28 % slower in it, SA layer 1's 64-wide ones 4-18 %).
constexpr Index kShortOctets = 8;
constexpr Index kShortHalf = kShortOctets / 2;
constexpr int kShortSum = 32767 / kInt8WeightMax;  // 511
constexpr Index kShortMinIn = 128;
constexpr std::uint8_t kFitBlock = 1, kFitHalf0 = 2, kFitHalf1 = 4;

using detail::AlignedBuffer;
using detail::round_up;

struct PackedLayer8 {
  Index cin = 0, cout = 0, cin8 = 0, ld = 0;  // ld = round_up(cout, 8): output row stride
  AlignedBuffer<std::int8_t> w;
  AlignedBuffer<float> mult, bias;  // (ld,), zero padded
  std::vector<Index> w_off, col0;
  std::vector<int> groups;
  std::vector<std::int8_t> wq;  // (cin, cout) as quantised, for PackedMlpInt8::weights
  std::vector<float> sw;        // (cout,)
};

inline float rint_clamped(float t) {
  // t >= 0 or NaN-free by construction; min first so the int conversion never overflows
  t = t < kActMax ? t : kActMax;
  return std::nearbyint(t);
}

// The u7 code of one gathered value relu(p - c) (a NaN difference becomes 0 at the relu).
inline std::uint8_t gathered_code(float p, float c, float inv) {
  float v = p - c;
  v = v > 0.f ? v : 0.f;
  return static_cast<std::uint8_t>(rint_clamped(v * inv));
}

PackedLayer8 pack8(const DenseLayer& l, float s_in) {
  PackedLayer8 p;
  p.cin = l.cin;
  p.cout = l.cout;
  p.cin8 = round_up(l.cin, kGroup);
  p.ld = round_up(l.cout, kGroup);
  p.wq.assign(static_cast<size_t>(l.cin * l.cout), 0);
  p.sw.assign(static_cast<size_t>(l.cout), 1.f);
  const float wmax = static_cast<float>(kInt8WeightMax);
  for (Index c = 0; c < l.cout; ++c) {
    float a = 0.f;
    for (Index k = 0; k < l.cin; ++k) a = std::max(a, std::fabs(l.wt[k * l.cout + c]));
    const float s = a > 0.f ? a / wmax : 1.f;
    p.sw[static_cast<size_t>(c)] = s;
    for (Index k = 0; k < l.cin; ++k) {
      float q = std::nearbyint(l.wt[k * l.cout + c] / s);
      q = std::min(wmax, std::max(-wmax, q));
      p.wq[static_cast<size_t>(k * l.cout + c)] = static_cast<std::int8_t>(q);
    }
  }
  p.mult.reset(p.ld, true);
  p.bias.reset(p.ld, true);
  for (Index c = 0; c < l.cout; ++c) {
    p.mult[c] = s_in * p.sw[static_cast<size_t>(c)];
    p.bias[c] = l.bias[c];
  }
  Index wn = 0;
  for (Index c0 = 0; c0 < p.ld; c0 += kGroup * kPanelGroups) {
    const int g = static_cast<int>(std::min<Index>(kPanelGroups, (p.ld - c0) / kGroup));
    p.w_off.push_back(wn);
    p.col0.push_back(c0);
    p.groups.push_back(g);
    wn += (p.cin8 / 8) * 64 * g;
  }
  p.w.reset(wn, true);
  for (size_t q = 0; q < p.groups.size(); ++q) {
    const int g = p.groups[q];
    std::int8_t* w = p.w.data() + p.w_off[q];
    for (Index o = 0; o < p.cin8 / 8; ++o) {
      for (int v = 0; v < g; ++v) {
        for (int h = 0; h < 2; ++h) {
          for (int c = 0; c < kGroup; ++c) {
            for (int kk = 0; kk < 4; ++kk) {
              const Index k = 8 * o + 4 * h + kk;
              const Index col = p.col0[q] + kGroup * v + c;
              w[((o * 2 + h) * g + v) * 32 + c * 4 + kk] =
                  k < l.cin && col < l.cout ? p.wq[static_cast<size_t>(k * l.cout + col)] : 0;
            }
          }
        }
      }
    }
  }
  return p;
}

// One register tile: rows [x, x + rows * ldx) (u8) against one packed panel.
struct Tile8 {
  const std::uint8_t* x;
  Index ldx, octets;
  const std::int8_t* w;  // panel, octet-major
  const float* mult;     // at the panel's first column
  const float* bias;
  std::uint8_t* y;       // hidden layer: output block at the panel's first column (stride ldy)
  Index ldy;
  float inv;             // hidden layer: 1 / scale of the next layer's input
  float* const* orow;    // last layer: output row of each tile row, at the panel's first column
  int ncols;             // last layer: valid columns of this panel
  bool linear = false;   // last layer of a dense form: y stored as it is (no ReLU, no pool)
  // AVX2 short form: the tile's first row's short_flags_avx2, one byte per block of
  // kShortOctets octets; row r's at fits + r * ldf
  const std::uint8_t* fits = nullptr;
  Index ldf = 0;
};

// The walk over a panel's rows shared by the kernels of every path: tiles of TH rows, then one of
// the rows left, each placed (its rows of x and y, and for the last layer its output rows, the
// panel at col0 of them) and handed to f(std::integral_constant<int, RT>{}) — the row count at
// compile time, for the register tiles. The tile loop lives here, with direct calls, so that a
// narrow layer's small tiles (SA layer 0's first: 3 x 16 x 32 products) do not each go through
// the driver and a switch on the row count. Outside the target regions: generic code, which the
// AVX2 and AVX-512 kernels inline and the portable path may run.
template <int RT, class F>
inline void last_tile(Index left, F& one) {
  if constexpr (RT > 0) {
    if (left == RT) {
      one(std::integral_constant<int, RT>{});
    } else {
      last_tile<RT - 1>(left, one);
    }
  }
}

template <int TH, class F>
inline void for_panel_tiles(Tile8& t, Index rows, float* const* orow, Index col0, F&& f) {
  const std::uint8_t* x = t.x;
  std::uint8_t* y = t.y;
  float* shifted[TH];
  Index r0 = 0;
  auto one = [&](auto rt) {
    t.x = x + r0 * t.ldx;
    t.y = y + r0 * t.ldy;
    if (orow != nullptr) {
      for (int r = 0; r < decltype(rt)::value; ++r) shifted[r] = orow[r0 + r] + col0;
      t.orow = shifted;
    }
    f(rt, r0);
  };
  for (; r0 + TH <= rows; r0 += TH) one(std::integral_constant<int, TH>{});
  last_tile<TH - 1>(rows - r0, one);
}

// ---- portable path ------------------------------------------------------------------------------

void tile8_scalar(const Tile8& t, int rows, int groups) {
  const int pw = groups * kGroup;
  for (int r = 0; r < rows; ++r) {
    const std::uint8_t* x = t.x + r * t.ldx;
    for (int c = 0; c < pw; ++c) {
      const int v = c / kGroup, cc = c % kGroup;
      std::int32_t acc = 0;
      for (Index o = 0; o < t.octets; ++o) {
        for (int h = 0; h < 2; ++h) {
          const std::int8_t* w = t.w + ((o * 2 + h) * groups + v) * 32 + cc * 4;
          for (int kk = 0; kk < 4; ++kk) acc += std::int32_t{x[8 * o + 4 * h + kk]} * w[kk];
        }
      }
      const float prod = static_cast<float>(acc) * t.mult[c];
      float y = prod + t.bias[c];
      if (t.linear) {
        if (c < t.ncols) t.orow[r][c] = y;
        continue;
      }
      y = y > 0.f ? y : 0.f;
      if (t.orow == nullptr) {
        t.y[r * t.ldy + c] = static_cast<std::uint8_t>(rint_clamped(y * t.inv));
      } else if (c < t.ncols) {
        float& o = t.orow[r][c];
        o = y > o ? y : o;
      }
    }
  }
}

void gather8_scalar(const float* pt, const float* ct, Index c0, Index ld,
                    const Index* idx, Index cnt, float inv, std::uint8_t* x) {
  for (Index r = 0; r < cnt; ++r) {
    const float* p = pt + idx[r] * c0;
    std::uint8_t* row = x + r * ld;
    for (Index c = 0; c < c0; ++c) row[c] = gathered_code(p[c], ct[c], inv);
    for (Index c = c0; c < ld; ++c) row[c] = 0;
  }
}

// ---- AVX2 path ----------------------------------------------------------------------------------

#ifdef DET6D_MLP8_X86
#pragma GCC push_options
#pragma GCC target("avx2,fma")

// u7 codes of scaled values s (s = v * inv with v the value before the relu): min(top, s) keeps a
// NaN (the second operand), which converts to INT_MIN; the signed then unsigned saturating packs
// below send it and every negative code to 0 and keep [0, 127] as is — so the relu need not run
// first, and the codes are those of the relu'd value to the bit (gathered_code, tile8_scalar).
inline __m256i codes8(__m256 s, __m256 top) { return _mm256_cvtps_epi32(_mm256_min_ps(top, s)); }

// 16 codes (a: 8 columns, b: the next 8) -> 16 bytes at dst.
inline void store16_codes(std::uint8_t* dst, __m256i a, __m256i b) {
  const __m256i w = _mm256_packs_epi32(a, b);   // int16; lane 0: a0-3 b0-3, lane 1: a4-7 b4-7
  const __m256i u = _mm256_packus_epi16(w, w);  // u8; dwords 0, 4, 1, 5: a0-3, a4-7, b0-3, b4-7
  const __m256i d = _mm256_permutevar8x32_epi32(u, _mm256_setr_epi32(0, 4, 1, 5, 0, 4, 1, 5));
  _mm_storeu_si128(reinterpret_cast<__m128i*>(dst), _mm256_castsi256_si128(d));
}

// 8 codes -> 8 bytes at dst.
inline void store8_codes(std::uint8_t* dst, __m256i a) {
  const __m256i w = _mm256_packs_epi32(a, a);
  const __m256i u = _mm256_packus_epi16(w, w);  // dwords 0 and 4: a0-3, a4-7
  const __m256i d = _mm256_permutevar8x32_epi32(u, _mm256_setr_epi32(0, 4, 0, 4, 0, 4, 0, 4));
  _mm_storel_epi64(reinterpret_cast<__m128i*>(dst), _mm256_castsi256_si128(d));
}

inline __m256i bcast4(const std::uint8_t* p) {
  std::int32_t v;
  std::memcpy(&v, p, 4);
  return _mm256_set1_epi32(v);
}

// The last layer's pool, in int32: y = max(float(acc) * mult + bias, 0) rises with acc (mult > 0;
// each float32 step rounds monotonically), so the max of y over a centre's rows is y of the max
// acc, to the bit. Runs of tile rows with the same output row (one centre) are max-reduced as
// int32 and the epilogue runs once per run (not once per row), then maxed into the output row
// (rows of one centre in earlier tiles; it starts at 0). `left` of the 8 columns are valid.
inline void pool_runs8_int(float* const* orow, const __m256i* acc, int stride, int rows, Index col,
                           int left, __m256 mu, __m256 bi) {
  const __m256i mk = detail::mask8(left);
  const __m256 zero = _mm256_setzero_ps();
  detail::for_runs(
      orow, acc, stride, rows, [](__m256i a, __m256i b) { return _mm256_max_epi32(a, b); },
      [&](float* o, __m256i run) {
        const __m256 y = _mm256_max_ps(
            _mm256_add_ps(_mm256_mul_ps(_mm256_cvtepi32_ps(run), mu), bi), zero);
        detail::max_into8(o + col, mk, y);
      });
}

// One octet of the short form for a tile of 3 rows x 2 groups (16 columns; the head's and SA layer
// 2's tiles), written as asm: the six int16 accumulators, the octet's four weight vectors and four
// temporaries need 14 of the 16 ymm registers, and GCC 12.2 compiled the intrinsic form with
// register copies and spills to the stack around them (36 moves per 36 vpmaddubsw). In asm: the
// head 0.85-0.94x, the int8 frame 0.956x on the AVX2 path (benchmarks/README.md). The operations
// and their order are those of the intrinsic form (sums8_avx2), so the int16 sums are the same.
// Memory operands are "m" so that GCC writes them in either assembler dialect.
__attribute__((always_inline)) inline void short_octet_3x2(__m256i (&a)[3][2],
                                                           const std::int8_t* w,
                                                           const std::uint8_t* x0,
                                                           const std::uint8_t* x1,
                                                           const std::uint8_t* x2) {
  using V = __m256i;
  using Q = std::int32_t;  // four codes, broadcast
  __m256i w0, w1, w2, w3, b0, b1, t0, t1;
  // a += (b0 * wl) + (b1 * wh): wl pairs with the octet's first quad, wh with its second
#define DET6D_SHORT_PAIR(WL, WH, A)                                              \
  "vpmaddubsw {%[" WL "], %[b0], %[t0]|%[t0], %[b0], %[" WL "]}\n\t"           \
  "vpmaddubsw {%[" WH "], %[b1], %[t1]|%[t1], %[b1], %[" WH "]}\n\t"           \
  "vpaddw {%[t1], %[t0], %[t0]|%[t0], %[t0], %[t1]}\n\t"                       \
  "vpaddw {%[t0], %[" A "], %[" A "]|%[" A "], %[" A "], %[t0]}\n\t"
#define DET6D_SHORT_ROW(X, A0, A1)                                               \
  "vpbroadcastd {%[" X "l], %[b0]|%[b0], %[" X "l]}\n\t"                       \
  "vpbroadcastd {%[" X "h], %[b1]|%[b1], %[" X "h]}\n\t"                       \
  DET6D_SHORT_PAIR("w0", "w2", A0) DET6D_SHORT_PAIR("w1", "w3", A1)
  __asm__(
      "vmovdqa {%[m0], %[w0]|%[w0], %[m0]}\n\t"
      "vmovdqa {%[m1], %[w1]|%[w1], %[m1]}\n\t"
      "vmovdqa {%[m2], %[w2]|%[w2], %[m2]}\n\t"
      "vmovdqa {%[m3], %[w3]|%[w3], %[m3]}\n\t"
      DET6D_SHORT_ROW("x0", "a00", "a01")
      DET6D_SHORT_ROW("x1", "a10", "a11")
      DET6D_SHORT_ROW("x2", "a20", "a21")
      : [a00] "+x"(a[0][0]), [a01] "+x"(a[0][1]), [a10] "+x"(a[1][0]), [a11] "+x"(a[1][1]),
        [a20] "+x"(a[2][0]), [a21] "+x"(a[2][1]), [w0] "=&x"(w0), [w1] "=&x"(w1),
        [w2] "=&x"(w2), [w3] "=&x"(w3), [b0] "=&x"(b0), [b1] "=&x"(b1), [t0] "=&x"(t0),
        [t1] "=&x"(t1)
      : [m0] "m"(*reinterpret_cast<const V*>(w)), [m1] "m"(*reinterpret_cast<const V*>(w + 32)),
        [m2] "m"(*reinterpret_cast<const V*>(w + 64)),
        [m3] "m"(*reinterpret_cast<const V*>(w + 96)),
        [x0l] "m"(*reinterpret_cast<const Q*>(x0)), [x0h] "m"(*reinterpret_cast<const Q*>(x0 + 4)),
        [x1l] "m"(*reinterpret_cast<const Q*>(x1)), [x1h] "m"(*reinterpret_cast<const Q*>(x1 + 4)),
        [x2l] "m"(*reinterpret_cast<const Q*>(x2)),
        [x2h] "m"(*reinterpret_cast<const Q*>(x2 + 4)));
#undef DET6D_SHORT_ROW
#undef DET6D_SHORT_PAIR
}

// acc += vpdpbusd(u8 x, s8 w) on ymm, the VEX (AVX-VNNI) encoding: four products into each int32
// lane, exact (no saturation), so the sums are those of the two AVX2 forms. asm for the same
// reason as dpbusd below, and because this translation unit's AVX2 part is compiled without the
// avxvnni target; "%{vex%}" is the literal {vex} that selects the VEX form, and "x" keeps the
// operands in ymm0-15, which the VEX form can encode.
__attribute__((always_inline)) inline __m256i dpbusd_vex(__m256i acc, __m256i x, __m256i w) {
  __asm__("%{vex%} vpdpbusd {%[w], %[x], %[acc]|%[acc], %[x], %[w]}"
          : [acc] "+x"(acc)
          : [x] "x"(x), [w] "x"(w));
  return acc;
}

// How a tile's sums are formed: the long and short AVX2 forms, or AVX-VNNI (no bound, no check).
enum class Form8 { kLong, kShort, kAvxVnni };

// The short form's runs of a tile (kShortOctets, above): for each block, run(o0, n) over the
// whole block where all RT rows' flags say it fits, else over each half that fits, else over each
// octet of the half alone.
template <int RT, class F>
inline void short_runs(const Tile8& t, F& run) {
  for (Index b = 0, o0 = 0; o0 < t.octets; ++b, o0 += kShortOctets) {
    unsigned f = 0xff;
    for (int r = 0; r < RT; ++r) f &= t.fits[r * t.ldf + b];
    const Index n = std::min<Index>(kShortOctets, t.octets - o0);
    if (f & kFitBlock) {
      run(o0, n);
      continue;
    }
    for (Index h = 0; h < 2 && h * kShortHalf < n; ++h) {
      const Index a = o0 + h * kShortHalf, m = std::min<Index>(kShortHalf, n - h * kShortHalf);
      if (f & (h == 0 ? kFitHalf0 : kFitHalf1)) {
        run(a, m);
      } else {
        for (Index j = 0; j < m; ++j) run(a + j, 1);
      }
    }
  }
}

// The tile's sums. Long form: per octet, two u8 x s8 pair sums per int16 lane added in int16
// (<= 4 * 127 * 64: no saturation), widened by vpmaddwd and added in int32 — five instructions
// per 64 products. Short form (layers of >= kShortMinIn inputs): the octets' int16 sums are
// added in int16 over a run of octets and widened once per run (short_runs: a block of
// kShortOctets octets, 4.25 instructions per 64 products; a half block, 4.5; one octet, 6) —
// the int16 lanes wrap, not saturate, so their sums are exact whenever each lane's true run sum
// fits int16, which the rows' short_flags_avx2 guarantee. Either way the int32 sums are the
// exact dot products. In the long form the weights are memory operands (held in registers they
// pushed the 4 x 2 accumulators out to the stack); the short form holds an octet's in registers
// (for the 3 x 2 tile in asm: short_octet_3x2). AVX-VNNI form (where the CPU has it): two vpdpbusd
// per 64 products into the int32 accumulators, for every tile.
template <int RT, int NV, Form8 Form, int OCT = 0>
inline void sums8_avx2(const Tile8& t, __m256i (&acc)[RT][NV]) {
  // OCT: a narrow layer's octet count, known at compile time (with_octets); 0: read from t
  const Index octets = OCT > 0 ? OCT : t.octets;
  const __m256i ones = _mm256_set1_epi16(1);
  const std::int8_t* w = t.w;
  auto pair_sums = [](int v, __m256i b0, __m256i b1, const std::int8_t* wo) {
    return _mm256_add_epi16(
        _mm256_maddubs_epi16(b0, _mm256_load_si256(reinterpret_cast<const __m256i*>(wo + v * 32))),
        _mm256_maddubs_epi16(b1, _mm256_load_si256(
                                     reinterpret_cast<const __m256i*>(wo + (NV + v) * 32))));
  };
  if constexpr (Form == Form8::kAvxVnni) {
    for (Index o = 0; o < octets; ++o, w += 64 * NV) {
      __m256i wv[2][NV];
      for (int v = 0; v < NV; ++v) {
        wv[0][v] = _mm256_load_si256(reinterpret_cast<const __m256i*>(w + v * 32));
        wv[1][v] = _mm256_load_si256(reinterpret_cast<const __m256i*>(w + (NV + v) * 32));
      }
      for (int r = 0; r < RT; ++r) {
        const std::uint8_t* x = t.x + r * t.ldx + 8 * o;
        const __m256i b0 = bcast4(x), b1 = bcast4(x + 4);
        for (int v = 0; v < NV; ++v) {
          acc[r][v] = dpbusd_vex(dpbusd_vex(acc[r][v], b0, wv[0][v]), b1, wv[1][v]);
        }
      }
    }
  } else if constexpr (Form == Form8::kLong) {
#pragma GCC unroll 2
    for (Index o = 0; o < octets; ++o, w += 64 * NV) {
      for (int r = 0; r < RT; ++r) {
        const std::uint8_t* x = t.x + r * t.ldx + 8 * o;
        const __m256i b0 = bcast4(x), b1 = bcast4(x + 4);
        for (int v = 0; v < NV; ++v) {
          acc[r][v] = _mm256_add_epi32(acc[r][v],
                                       _mm256_madd_epi16(pair_sums(v, b0, b1, w), ones));
        }
      }
    }
  } else if constexpr (RT == 3 && NV == 2) {
    // one run: octets [o0, o0 + n) summed in int16, then widened
    auto run = [&](Index o0, Index n) {
      const std::int8_t* wo = w + o0 * 128;
      const std::uint8_t* x0 = t.x + 8 * o0;
      const std::uint8_t* x1 = x0 + t.ldx;
      const std::uint8_t* x2 = x0 + 2 * t.ldx;
      __m256i a16[3][2];
      for (int r = 0; r < 3; ++r) {
        for (int v = 0; v < 2; ++v) a16[r][v] = _mm256_setzero_si256();
      }
      for (Index j = 0; j < n; ++j, wo += 128, x0 += 8, x1 += 8, x2 += 8) {
        short_octet_3x2(a16, wo, x0, x1, x2);
      }
      for (int r = 0; r < 3; ++r) {
        for (int v = 0; v < 2; ++v) {
          acc[r][v] = _mm256_add_epi32(acc[r][v], _mm256_madd_epi16(a16[r][v], ones));
        }
      }
    };
    short_runs<RT>(t, run);
  } else {
    auto run = [&](Index o0, Index n) {
      const std::int8_t* wo = w + o0 * 64 * NV;
      __m256i a16[RT][NV];
      for (int r = 0; r < RT; ++r) {
        for (int v = 0; v < NV; ++v) a16[r][v] = _mm256_setzero_si256();
      }
#pragma GCC unroll 8
      for (Index j = 0; j < n; ++j, wo += 64 * NV) {
        __m256i wv[2][NV];
        for (int v = 0; v < NV; ++v) {
          wv[0][v] = _mm256_load_si256(reinterpret_cast<const __m256i*>(wo + v * 32));
          wv[1][v] = _mm256_load_si256(reinterpret_cast<const __m256i*>(wo + (NV + v) * 32));
          // in registers for the tile's rows: GCC otherwise folds each use back into a memory
          // operand (three loads of each vector an octet), and the short form, whose int32
          // accumulators leave the registers between blocks, has room for them (head 0.93-0.985x)
          __asm__("" : "+x"(wv[0][v]), "+x"(wv[1][v]));
        }
        for (int r = 0; r < RT; ++r) {
          const std::uint8_t* x = t.x + r * t.ldx + 8 * (o0 + j);
          const __m256i b0 = bcast4(x), b1 = bcast4(x + 4);
          for (int v = 0; v < NV; ++v) {
            a16[r][v] = _mm256_add_epi16(
                a16[r][v], _mm256_add_epi16(_mm256_maddubs_epi16(b0, wv[0][v]),
                                            _mm256_maddubs_epi16(b1, wv[1][v])));
          }
        }
      }
      for (int r = 0; r < RT; ++r) {
        for (int v = 0; v < NV; ++v) {
          acc[r][v] = _mm256_add_epi32(acc[r][v], _mm256_madd_epi16(a16[r][v], ones));
        }
      }
    };
    short_runs<RT>(t, run);
  }
}

template <int RT, int NV, Form8 Form, int OCT = 0>
void tile8_avx2(const Tile8& t) {
  __m256i acc[RT][NV];
  for (int r = 0; r < RT; ++r) {
    for (int v = 0; v < NV; ++v) acc[r][v] = _mm256_setzero_si256();
  }
  sums8_avx2<RT, NV, Form, OCT>(t, acc);
  if (t.orow != nullptr && t.linear) {
    for (int v = 0; v < NV; ++v) {
      const int left = t.ncols - v * kGroup;
      if (left <= 0) break;
      const __m256i mk = detail::mask8(left);
      const __m256 mu = _mm256_loadu_ps(t.mult + v * kGroup);
      const __m256 bi = _mm256_loadu_ps(t.bias + v * kGroup);
      for (int r = 0; r < RT; ++r) {
        const __m256 y = _mm256_add_ps(_mm256_mul_ps(_mm256_cvtepi32_ps(acc[r][v]), mu), bi);
        _mm256_maskstore_ps(t.orow[r] + v * kGroup, mk, y);
      }
    }
    return;
  }
  if (t.orow != nullptr) {
    for (int v = 0; v < NV; ++v) {
      const int left = t.ncols - v * kGroup;
      if (left <= 0) break;
      pool_runs8_int(t.orow, &acc[0][v], NV, RT, v * kGroup, left,
                     _mm256_loadu_ps(t.mult + v * kGroup), _mm256_loadu_ps(t.bias + v * kGroup));
    }
    return;
  }
  // the hidden layer's codes of relu(acc * mult + bias) / s_next, the relu left to codes8's packs
  const __m256 inv = _mm256_set1_ps(t.inv), top = _mm256_set1_ps(kActMax);
  __m256i q[RT][NV];
  for (int v = 0; v < NV; ++v) {
    const __m256 mu = _mm256_loadu_ps(t.mult + v * kGroup);
    const __m256 bi = _mm256_loadu_ps(t.bias + v * kGroup);
    for (int r = 0; r < RT; ++r) {
      const __m256 y = _mm256_add_ps(_mm256_mul_ps(_mm256_cvtepi32_ps(acc[r][v]), mu), bi);
      q[r][v] = codes8(_mm256_mul_ps(y, inv), top);
    }
  }
  for (int r = 0; r < RT; ++r) {
    std::uint8_t* dst = t.y + r * t.ldy;
    if constexpr (NV == 2) {
      store16_codes(dst, q[r][0], q[r][1]);
    } else {
      store8_codes(dst, q[r][0]);
    }
  }
}

// f(std::integral_constant<int, OCT>{}) with the narrow layers' octet counts (2, 4, 8: 16-, 32-
// and 64-wide inputs) as OCT, so that their octet loops unroll completely; OCT = 0 (the count read
// at run time) for the others.
template <class F>
inline void with_octets(Index octets, F&& f) {
  switch (octets) {
    case 2: return f(std::integral_constant<int, 2>{});
    case 4: return f(std::integral_constant<int, 4>{});
    case 8: return f(std::integral_constant<int, 8>{});
    default: return f(std::integral_constant<int, 0>{});
  }
}

// One panel's tiles (for_panel_tiles). Form kShort: fits holds the block rows' short_flags_avx2
// (t.ldf bytes a row), from which each tile takes its runs.
template <int NV, Form8 Form, int OCT>
void panel8_avx2(Tile8 t, Index rows, float* const* orow, Index col0, const std::uint8_t* fits) {
  for_panel_tiles<kTileRows>(t, rows, orow, col0, [&](auto rt, Index r0) {
    constexpr int RT = decltype(rt)::value;
    if constexpr (Form == Form8::kShort) t.fits = fits + r0 * t.ldf;
    tile8_avx2<RT, NV, Form, OCT>(t);
  });
}

using Panel8Fn = void (*)(Tile8, Index, float* const*, Index, const std::uint8_t*);

// (The short form is for >= 128 inputs: no compile-time octet counts.)
template <Form8 Form>
Panel8Fn pick_panel(int groups, Index octets) {
  Panel8Fn f = nullptr;
  with_octets(Form == Form8::kShort ? 0 : octets, [&](auto oct) {
    constexpr int OCT = decltype(oct)::value;
    if constexpr (Form != Form8::kShort || OCT == 0) {
      f = groups == 1 ? &panel8_avx2<1, Form, OCT> : &panel8_avx2<2, Form, OCT>;
    }
  });
  return f;
}

// A panel of a layer in `form`; fits: the block rows' short_flags_avx2 for Form8::kShort.
void panel8_run_avx2(const Tile8& t, Index rows, int groups, Form8 form, float* const* orow,
                     Index col0, const std::uint8_t* fits) {
  Panel8Fn f = nullptr;
  switch (form) {
    case Form8::kAvxVnni: f = pick_panel<Form8::kAvxVnni>(groups, t.octets); break;
    case Form8::kShort: f = pick_panel<Form8::kShort>(groups, t.octets); break;
    default: f = pick_panel<Form8::kLong>(groups, t.octets); break;
  }
  f(t, rows, orow, col0, fits);
}

// Which runs of one row of `octets` octets of codes may be summed in int16 (short_runs): per
// block of kShortOctets octets a byte of kFitBlock / kFitHalf0 / kFitHalf1, from the sums of the
// codes at k % 4 = 0, 1 and at k % 4 = 2, 3 of each half block (vpsadbw adds eight bytes into each
// 64-bit lane: of the half, and of the half with the second kind masked out) against kShortSum.
void short_flags_avx2(const std::uint8_t* x, Index octets, std::uint8_t* flags) {
  const __m256i zero = _mm256_setzero_si256();
  const __m256i first = _mm256_set1_epi32(0x0000ffff);  // the bytes at k % 4 = 0, 1
  auto lanes = [](__m256i v) {  // the four 64-bit lanes added
    const __m128i a = _mm_add_epi64(_mm256_castsi256_si128(v), _mm256_extracti128_si256(v, 1));
    return static_cast<int>(_mm_cvtsi128_si64(a) + _mm_extract_epi64(a, 1));
  };
  // half block [o, o + n): (sum at k % 4 = 0, 1; sum at 2, 3)
  auto half = [&](Index o, Index n, int& lo, int& hi) {
    if (n == kShortHalf) {
      const __m256i v = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(x + 8 * o));
      lo = lanes(_mm256_sad_epu8(_mm256_and_si256(v, first), zero));
      hi = lanes(_mm256_sad_epu8(v, zero)) - lo;
      return;
    }
    int sums[2] = {0, 0};
    for (Index k = 8 * o; k < 8 * (o + n); ++k) sums[(k & 3) >> 1] += x[k];
    lo = sums[0];
    hi = sums[1];
  };
  for (Index b = 0, o = 0; o < octets; ++b, o += kShortOctets) {
    const Index n = std::min<Index>(kShortOctets, octets - o);
    int lo0 = 0, hi0 = 0, lo1 = 0, hi1 = 0;
    half(o, std::min<Index>(kShortHalf, n), lo0, hi0);
    if (n > kShortHalf) half(o + kShortHalf, n - kShortHalf, lo1, hi1);
    flags[b] = static_cast<std::uint8_t>(
        (lo0 + lo1 <= kShortSum && hi0 + hi1 <= kShortSum ? kFitBlock : 0) |
        (lo0 <= kShortSum && hi0 <= kShortSum ? kFitHalf0 : 0) |
        (lo1 <= kShortSum && hi1 <= kShortSum ? kFitHalf1 : 0));
  }
}

// The codes of relu(p - c) * inv, 16 channels a step where 16 remain (codes8: the relu is the
// packs' saturation).
void gather8_avx2(const float* pt, const float* ct, Index c0, Index ld,
                  const Index* idx, Index cnt, float inv, std::uint8_t* x) {
  const __m256 vinv = _mm256_set1_ps(inv), top = _mm256_set1_ps(kActMax);
  auto codes = [&](const float* p, Index c) {
    return codes8(_mm256_mul_ps(_mm256_sub_ps(_mm256_loadu_ps(p + c), _mm256_loadu_ps(ct + c)),
                                vinv), top);
  };
  for (Index r = 0; r < cnt; ++r) {
    if (r + 4 < cnt) __builtin_prefetch(pt + idx[r + 4] * c0);
    const float* p = pt + idx[r] * c0;
    std::uint8_t* row = x + r * ld;
    Index c = 0;
    for (; c + 2 * kGroup <= c0; c += 2 * kGroup) {
      store16_codes(row + c, codes(p, c), codes(p, c + kGroup));
    }
    if (c + kGroup <= c0) {
      store8_codes(row + c, codes(p, c));
      c += kGroup;
    }
    for (; c < c0; ++c) row[c] = gathered_code(p[c], ct[c], inv);
    for (; c < ld; ++c) row[c] = 0;
  }
}

#pragma GCC pop_options

// ---- AVX512-VNNI path ---------------------------------------------------------------------------
// vpdpbusd sums 4 u8 x s8 products into each int32 lane in one instruction (the AVX2 path needs
// vpmaddubsw + vpaddw + vpmaddwd for the same), 16 columns per zmm: one zmm per quad of a 16-column
// panel in the layout above. The int32 sums are exact on both paths and the float32 epilogue is the
// same operations in the same order, so the two paths give the same bits.

#pragma GCC push_options
#pragma GCC target("avx512f,avx512bw,avx512vl,avx512vnni,avx2,fma")

// acc += vpdpbusd(u8 x, s8 w), accumulated in place. Written as asm because GCC 12.2 (this build's)
// compiles the intrinsic in the unrolled tile into register copies around the accumulators (38
// moves per 24 vpdpbusd), which held the head layer ~16 % slower on the Zen 5 EPYC
// (benchmarks/README.md, "Design measurements"). Both assembler dialects are spelled out.
__attribute__((always_inline)) inline __m512i dpbusd(__m512i acc, __m512i x, __m512i w) {
  __asm__("vpdpbusd {%[w], %[x], %[acc]|%[acc], %[x], %[w]}"
          : [acc] "+v"(acc)
          : [x] "v"(x), [w] "v"(w));
  return acc;
}

inline __m512i bcast4_512(const std::uint8_t* p) {
  std::int32_t v;
  std::memcpy(&v, p, 4);
  return _mm512_set1_epi32(v);
}

// gather8_avx2's codes, 16 channels per step: the narrow SA layers spend about a third of their
// int8 time gathering and quantising rows. The relu runs here before the scaling: vpmovusdb
// saturates as unsigned, so a negative code would become 255, not 0 (AVX2's signed packs give 0).
void gather8_512(const float* pt, const float* ct, Index c0, Index ld, const Index* idx,
                 Index cnt, float inv, std::uint8_t* x) {
  const __m512 zero = _mm512_setzero_ps(), vinv = _mm512_set1_ps(inv),
               top = _mm512_set1_ps(kActMax);
  for (Index r = 0; r < cnt; ++r) {
    if (r + 4 < cnt) __builtin_prefetch(pt + idx[r + 4] * c0);
    const float* p = pt + idx[r] * c0;
    std::uint8_t* row = x + r * ld;
    Index c = 0;
    for (; c + 16 <= c0; c += 16) {
      const __m512 v = _mm512_sub_ps(_mm512_loadu_ps(p + c), _mm512_loadu_ps(ct + c));
      const __m512 s = _mm512_min_ps(_mm512_mul_ps(_mm512_max_ps(v, zero), vinv), top);
      _mm_storeu_si128(reinterpret_cast<__m128i*>(row + c),
                       _mm512_cvtusepi32_epi8(_mm512_cvtps_epi32(s)));
    }
    for (; c < c0; ++c) row[c] = gathered_code(p[c], ct[c], inv);
    for (; c < ld; ++c) row[c] = 0;
  }
}

// RT rows against NP consecutive 16-column panels (panel p's weights at t.w + p * pstride).
template <int RT, int NP, int OCT = 0>
void tile8_vnni(const Tile8& t, Index pstride) {
  const Index octets = OCT > 0 ? OCT : t.octets;  // OCT as in sums8_avx2
  __m512i acc[RT][NP];
  for (int r = 0; r < RT; ++r) {
    for (int p = 0; p < NP; ++p) acc[r][p] = _mm512_setzero_si512();
  }
  const std::int8_t* w = t.w;
  for (Index o = 0; o < octets; ++o, w += 128) {
    __m512i w0[NP], w1[NP];
    for (int p = 0; p < NP; ++p) {
      w0[p] = _mm512_loadu_si512(w + p * pstride);
      w1[p] = _mm512_loadu_si512(w + p * pstride + 64);
    }
    for (int r = 0; r < RT; ++r) {
      const std::uint8_t* x = t.x + r * t.ldx + 8 * o;
      const __m512i b0 = bcast4_512(x), b1 = bcast4_512(x + 4);
      for (int p = 0; p < NP; ++p) {
        acc[r][p] = dpbusd(dpbusd(acc[r][p], b0, w0[p]), b1, w1[p]);
      }
    }
  }
  const __m512 zero = _mm512_setzero_ps();
  if (t.orow != nullptr && t.linear) {
    for (int p = 0; p < NP; ++p) {
      const int left = t.ncols - 16 * p;
      if (left <= 0) break;
      const __mmask16 mk = detail::mask16(left);
      const __m512 mu = _mm512_loadu_ps(t.mult + 16 * p), bi = _mm512_loadu_ps(t.bias + 16 * p);
      for (int r = 0; r < RT; ++r) {
        const __m512 y = _mm512_add_ps(_mm512_mul_ps(_mm512_cvtepi32_ps(acc[r][p]), mu), bi);
        _mm512_mask_storeu_ps(t.orow[r] + 16 * p, mk, y);
      }
    }
    return;
  }
  if (t.orow != nullptr) {
    // the int32 pool of pool_runs8_int on 16 columns (a mask for the valid ones)
    for (int p = 0; p < NP; ++p) {
      const int left = t.ncols - 16 * p;
      if (left <= 0) break;
      const __mmask16 mk = detail::mask16(left);
      const __m512 mu = _mm512_loadu_ps(t.mult + 16 * p);
      const __m512 bi = _mm512_loadu_ps(t.bias + 16 * p);
      detail::for_runs(
          t.orow, &acc[0][p], NP, RT,
          [](__m512i a, __m512i b) { return _mm512_max_epi32(a, b); },
          [&](float* o, __m512i run) {
            const __m512 y = _mm512_max_ps(
                _mm512_add_ps(_mm512_mul_ps(_mm512_cvtepi32_ps(run), mu), bi), zero);
            detail::max_into16(o + 16 * p, mk, y);
          });
    }
    return;
  }
  __m512 y[RT][NP];
  for (int p = 0; p < NP; ++p) {
    const __m512 mu = _mm512_loadu_ps(t.mult + 16 * p);
    const __m512 bi = _mm512_loadu_ps(t.bias + 16 * p);
    for (int r = 0; r < RT; ++r) {
      const __m512 prod = _mm512_mul_ps(_mm512_cvtepi32_ps(acc[r][p]), mu);
      y[r][p] = _mm512_max_ps(_mm512_add_ps(prod, bi), zero);  // NaN -> 0 (second operand)
    }
  }
  const __m512 inv = _mm512_set1_ps(t.inv), top = _mm512_set1_ps(kActMax);
  for (int r = 0; r < RT; ++r) {
    for (int p = 0; p < NP; ++p) {
      const __m512 s = _mm512_min_ps(_mm512_mul_ps(y[r][p], inv), top);
      _mm_storeu_si128(reinterpret_cast<__m128i*>(t.y + r * t.ldy + 16 * p),
                       _mm512_cvtusepi32_epi8(_mm512_cvtps_epi32(s)));
    }
  }
}

// panel8_avx2 for the VNNI kernel: one panel's (or pair of panels') tiles of kTileRowsVnni rows.
template <int NP, int OCT>
void panel8_vnni(Tile8 t, Index rows, float* const* orow, Index col0, Index pstride) {
  for_panel_tiles<kTileRowsVnni>(t, rows, orow, col0, [&](auto rt, Index) {
    tile8_vnni<decltype(rt)::value, NP, OCT>(t, pstride);
  });
}

void panel8_run_vnni(const Tile8& t, Index rows, int panels, float* const* orow, Index col0) {
  void (*f)(Tile8, Index, float* const*, Index, Index) = nullptr;
  with_octets(t.octets, [&](auto oct) {
    constexpr int OCT = decltype(oct)::value;
    f = panels == 1 ? &panel8_vnni<1, OCT> : &panel8_vnni<2, OCT>;
  });
  f(t, rows, orow, col0, t.octets * 128);
}

#pragma GCC pop_options
#endif  // DET6D_MLP8_X86

bool use_avx2() {
#ifdef DET6D_MLP8_X86
  return cpu_isa() != Isa::kPortable;
#else
  return false;
#endif
}

// AVX512-VNNI where the dispatch allows AVX-512 (DET6D_ISA=avx2 turns it off with the fp32 ones).
bool use_vnni() {
#ifdef DET6D_MLP8_X86
  return cpu_has_avx512_vnni();
#else
  return false;
#endif
}

// AVX-VNNI at the AVX2 level (det6d/cpu.h: off under DET6D_ISA=avx2, on under avx2-vnni).
bool use_avx_vnni() {
#ifdef DET6D_MLP8_X86
  return cpu_has_avx_vnni();
#else
  return false;
#endif
}

}  // namespace

const char* mlp_int8_path() {
  return use_vnni()       ? "avx512-vnni"
         : use_avx_vnni() ? "avx-vnni"
         : use_avx2()     ? "avx2"
                          : "portable";
}

struct PackedMlpInt8::Impl {
  Index c0 = 0, ld0 = 0, c_last = 0, max_ld = kGroup;
  Index k32 = 0;          // fp32 prefix: layer 0's first k32 input channels stay float32
  std::vector<float> wf;  // (k32, c_last) their weights
  std::vector<float> scales;  // s_l
  std::vector<float> inv;     // 1 / s_l, formed once (the hot loops read it per centre and tile)
  std::vector<PackedLayer8> layers;
};

PackedMlpInt8::PackedMlpInt8(Index c0, const DenseLayer* layers, int num_layers,
                             const float* act_scales, Index fp32_prefix)
    : impl_(new Impl) {
  DET6D_CHECK(c0 >= 1, "c0: expected >= 1 input channels, got ", c0);
  DET6D_CHECK(num_layers >= 1, "layers: the int8 op expects >= 1 layer after the hoisted one, got ",
              num_layers);
  const Index c_last = detail::check_layer_chain(c0, layers, num_layers);
  DET6D_CHECK(fp32_prefix >= 0 && fp32_prefix < c0, "fp32_prefix: expected 0 <= k < ", c0,
              " (the input width), got ", fp32_prefix);
  DET6D_CHECK(fp32_prefix == 0 || num_layers == 1, "fp32_prefix: expected one layer (the prefix "
              "is added to the dense form's output), got ", num_layers, " layers");
  for (int l = 0; l < num_layers; ++l) {
    DET6D_CHECK(layers[l].cin <= 2048, "layers[", l, "]: expected <= 2048 input channels (int32 "
                "sums exact in float32), got ", layers[l].cin);
    const float s = act_scales[l];
    DET6D_CHECK(std::isfinite(s) && s > 0.f, "act_scales[", l,
                "]: expected a positive finite scale, got ", s);
  }
  impl_->c0 = c0;
  impl_->k32 = fp32_prefix;
  impl_->ld0 = round_up(c0 - fp32_prefix, kGroup);
  impl_->c_last = c_last;
  impl_->scales.assign(act_scales, act_scales + num_layers);
  for (int l = 0; l < num_layers; ++l) impl_->inv.push_back(1.f / act_scales[l]);
  for (int l = 0; l < num_layers; ++l) {
    DenseLayer rest = layers[l];
    if (l == 0) {  // the quantised rows of layer 0: those after the prefix
      rest.wt += fp32_prefix * rest.cout;
      rest.cin -= fp32_prefix;
    }
    impl_->layers.push_back(pack8(rest, act_scales[l]));
    impl_->max_ld = std::max(impl_->max_ld, impl_->layers.back().ld);
  }
  impl_->wf.assign(layers[0].wt, layers[0].wt + fp32_prefix * layers[0].cout);
}

PackedMlpInt8::~PackedMlpInt8() = default;
PackedMlpInt8::PackedMlpInt8(PackedMlpInt8&&) noexcept = default;
PackedMlpInt8& PackedMlpInt8::operator=(PackedMlpInt8&&) noexcept = default;
Index PackedMlpInt8::in_width() const { return impl_->c0; }
Index PackedMlpInt8::fp32_prefix() const { return impl_->k32; }
Index PackedMlpInt8::out_width() const { return impl_->c_last; }
int PackedMlpInt8::num_layers() const { return static_cast<int>(impl_->layers.size()); }
float PackedMlpInt8::act_scale(int l) const { return impl_->scales.at(static_cast<size_t>(l)); }
Index PackedMlpInt8::layer_width(int l) const {
  return impl_->layers.at(static_cast<size_t>(l)).cout;
}

void PackedMlpInt8::weights(int l, std::int8_t* wq, float* sw) const {
  const PackedLayer8& p = impl_->layers.at(static_cast<size_t>(l));
  std::copy(p.wq.begin(), p.wq.end(), wq);
  std::copy(p.sw.begin(), p.sw.end(), sw);
}

namespace {

// The dense form's finish of one output row (n columns): the fp32 prefix's products added to y in
// k order, each a product then a sum (x[k] * w[k][c], no FMA), then the ReLU when `relu` (a NaN
// becomes 0, as at every ReLU of the op).
DET6D_MULTIVERSIONED(void, prefix_relu_row,
                      (float* y, Index n, const float* x, Index k32, const float* w, bool relu),
                      (y, n, x, k32, w, relu)) {
  for (Index k = 0; k < k32; ++k) {
    const float xk = x[k];
    const float* wk = w + k * n;
    for (Index c = 0; c < n; ++c) y[c] = y[c] + xk * wk[c];
  }
  if (relu) {
    for (Index c = 0; c < n; ++c) y[c] = y[c] > 0.f ? y[c] : 0.f;
  }
}

struct Int8Worker {
  detail::GroupInputs in;
  Index c0, ld0, c_last;
  const std::vector<PackedLayer8>* layers;
  const std::vector<float>* inv;  // 1 / s_l
  bool avx2, vnni, avx_vnni;
  AlignedBuffer<std::uint8_t> xbuf, hbuf[2];
  std::vector<float*> orow;
  std::vector<std::uint8_t> fits;  // AVX2: the block rows' short_flags for the layer being run
  Index ldf = 0;                   // bytes of fits a row: blocks of the widest input
  // the dense form (mlp_dense): one row of `dense_x` per "centre" (a one-row group, quantised part
  // by part against a zero centre), pooled into its zeroed output row — straight into the output
  // for one output run, else into the block's row of `stage`, copied to the runs after the block.
  // `linear` (no ReLU on the last layer, or an fp32 prefix): the last layer's y is stored instead,
  // then the prefix added and the ReLU applied (finish_dense).
  const DenseInput* dense_x = nullptr;
  const DenseOutput* dense_out = nullptr;
  std::vector<Index> dense_row;
  std::vector<float> zero;
  AlignedBuffer<float> stage;
  Index k32 = 0;               // the fp32 prefix: its weights (k32, c_last), the block rows' values
  const float* wf = nullptr;
  std::vector<float> xf;
  bool linear = false, relu_last = true;

  void set_dense(const DenseInput* x, const DenseOutput* out, bool relu) {
    dense_x = x;
    dense_out = out;
    relu_last = relu;
    linear = !relu || k32 > 0;
    xf.resize(orow.size() * static_cast<size_t>(k32));
    dense_row.resize(orow.size());
    Index widest = 0;
    for (int q = 0; q < x->nparts; ++q) widest = std::max(widest, x->widths[q]);
    zero.assign(static_cast<size_t>(widest), 0.f);
    if (out->nouts > 1) stage.reset(static_cast<Index>(orow.size()) * c_last);
  }

  void quantise(const float* part, Index w, Index i, float inv, std::uint8_t* dst) {
    const Index one = i;  // row i of a (m, w) part: the one-row "group" {i}
#ifdef DET6D_MLP8_X86
    if (vnni) {
      gather8_512(part, zero.data(), w, w, &one, 1, inv, dst);
      return;
    }
    if (avx2) {
      gather8_avx2(part, zero.data(), w, w, &one, 1, inv, dst);
      return;
    }
#endif
    gather8_scalar(part, zero.data(), w, w, &one, 1, inv, dst);
  }

  Index add_dense(Index i, Index rows) {
    float* o = dense_out->nouts == 1 ? dense_out->outs[0] + i * c_last
                                     : stage.data() + rows * c_last;
    if (!linear) std::fill(o, o + c_last, 0.f);  // the pool's start (a linear row is stored)
    std::uint8_t* x = xbuf.data() + rows * ld0;
    float* xp = xf.data() + rows * k32;
    const float inv = (*this->inv)[0];
    Index ch = 0, col = 0;  // input channel, quantised column
    for (int q = 0; q < dense_x->nparts; ++q) {
      const Index w = dense_x->widths[q];
      const float* row = dense_x->parts[q] + i * w;
      Index c = 0;
      for (; c < w && ch < k32; ++c, ++ch) *xp++ = row[c];  // the fp32 prefix, as it is
      if (c == 0) {
        quantise(dense_x->parts[q], w, i, inv, x + col);
      } else {  // a part that the prefix ends inside: its other channels one by one
        for (Index j = c; j < w; ++j) x[col + j - c] = gathered_code(row[j], 0.f, inv);
      }
      col += w - c;
      ch += w - c;
    }
    std::fill(x + col, x + ld0, std::uint8_t{0});
    dense_row[static_cast<size_t>(rows)] = i;
    orow[static_cast<size_t>(rows)] = o;
    return 1;
  }

  void store_staged(Index rows) {
    if (dense_x == nullptr || dense_out->nouts == 1) return;
    for (Index r = 0; r < rows; ++r) {
      detail::store_dense_row(*dense_out, dense_row[static_cast<size_t>(r)],
                              stage.data() + r * c_last);
    }
  }

  Index add(Index i, Index rows) {
    if (dense_x != nullptr) return add_dense(i, rows);
    float* o = in.out + i * c_last;
    std::fill(o, o + c_last, 0.f);
    const Index c = in.counts[i];
    const float inv = (*this->inv)[0];
#ifdef DET6D_MLP8_X86
    if (vnni) {
      gather8_512(in.point_terms, in.center_terms + i * c0, c0, ld0, in.indices + i * in.k, c, inv,
                  xbuf.data() + rows * ld0);
    } else if (avx2) {
      gather8_avx2(in.point_terms, in.center_terms + i * c0, c0, ld0, in.indices + i * in.k, c, inv,
                   xbuf.data() + rows * ld0);
    } else
#endif
    {
      gather8_scalar(in.point_terms, in.center_terms + i * c0, c0, ld0, in.indices + i * in.k, c, inv,
                     xbuf.data() + rows * ld0);
    }
    for (Index r = 0; r < c; ++r) orow[static_cast<size_t>(rows + r)] = o;
    return c;
  }

  void flush(Index rows) {
    const std::vector<PackedLayer8>& layers = *this->layers;
    const std::uint8_t* x = xbuf.data();
    Index ldx = ld0;
    for (size_t l = 0; l < layers.size(); ++l) {
      const PackedLayer8& p = layers[l];
      const bool last = l + 1 == layers.size();
      std::uint8_t* hout = hbuf[l & 1].data();
#ifdef DET6D_MLP8_X86
      const bool short_ok = avx2 && !vnni && !avx_vnni && p.cin8 >= kShortMinIn;
      if (short_ok) {
        for (Index r = 0; r < rows; ++r) {
          short_flags_avx2(x + r * ldx, p.cin8 / 8, fits.data() + r * ldf);
        }
      }
#endif
      for (size_t q = 0; q < p.groups.size(); ++q) {
        const int g = p.groups[q];
        Tile8 t{};
        t.ldx = ldx;
        t.octets = p.cin8 / 8;
        t.w = p.w.data() + p.w_off[q];
        t.mult = p.mult.data() + p.col0[q];
        t.bias = p.bias.data() + p.col0[q];
        t.ldy = p.ld;
        t.inv = last ? 0.f : (*inv)[l + 1];
        t.ncols = static_cast<int>(std::min<Index>(g * kGroup, p.cout - p.col0[q]));
        t.linear = last && linear;
        t.ldf = ldf;
        // VNNI on 16-column panels: two panels per tile where the next one is full too (the row
        // broadcasts then serve 32 columns), 6 rows; else 3 rows of one panel
        const bool wide = vnni && g == 2;
        const int np = wide && q + 1 < p.groups.size() && p.groups[q + 1] == 2 ? 2 : 1;
        if (wide) t.ncols = static_cast<int>(std::min<Index>(16 * np, p.cout - p.col0[q]));
        t.x = x;
        t.y = hout + p.col0[q];
#ifdef DET6D_MLP8_X86
        float* const* out_rows = last ? orow.data() : nullptr;
        if (wide) {
          panel8_run_vnni(t, rows, np, out_rows, p.col0[q]);
          q += static_cast<size_t>(np - 1);
          continue;
        }
        if (avx2) {
          panel8_run_avx2(t, rows, g,
                          avx_vnni ? Form8::kAvxVnni : short_ok ? Form8::kShort : Form8::kLong,
                          out_rows, p.col0[q], fits.data());
          continue;
        }
#endif
        for_panel_tiles<kTileRows>(t, rows, last ? orow.data() : nullptr, p.col0[q],
                                   [&](auto rt, Index) { tile8_scalar(t, decltype(rt)::value, g); });
        q += static_cast<size_t>(np - 1);
      }
      x = hout;
      ldx = p.ld;
    }
    if (dense_x != nullptr && linear) finish_dense(rows);
    store_staged(rows);
  }

  void finish_dense(Index rows) {
    if (k32 == 0 && !relu_last) return;
    for (Index r = 0; r < rows; ++r) {
      prefix_relu_row(orow[static_cast<size_t>(r)], c_last, xf.data() + r * k32, k32, wf,
                      relu_last);
    }
  }
};

// A template so that the private PackedMlpInt8::Impl is never named outside its friends.
template <class PackedImpl>
std::vector<Int8Worker> make_int8_workers(const PackedImpl& im, const detail::CentreBlocks& plan,
                                          const detail::GroupInputs& in) {
  const Index cap = kTargetRows + in.k;
  std::vector<Int8Worker> workers(static_cast<size_t>(plan.workers));
  for (auto& w : workers) {
    w.in = in;
    w.c0 = im.c0;
    w.ld0 = im.ld0;
    w.c_last = im.c_last;
    w.layers = &im.layers;
    w.inv = &im.inv;
    w.k32 = im.k32;
    w.wf = im.wf.data();
    w.avx2 = use_avx2();
    w.vnni = use_vnni();
    w.avx_vnni = use_avx_vnni();
    // written before read: the gather pads the rows, the tiles write every padded column
    w.xbuf.reset(cap * im.ld0);
    w.hbuf[0].reset(cap * im.max_ld);
    w.hbuf[1].reset(cap * im.max_ld);
    w.orow.resize(static_cast<size_t>(cap));
    Index widest = 0;  // octets of the widest layer input
    for (const PackedLayer8& l : im.layers) widest = std::max(widest, l.cin8 / 8);
    w.ldf = (widest + kShortOctets - 1) / kShortOctets;
    w.fits.resize(static_cast<size_t>(cap * w.ldf));
  }
  return workers;
}

}  // namespace

void mlp_max_hoisted(const float* point_terms, Index n, const float* center_terms,
                     Index m, const Index* indices, const Index* counts,
                     Index k, const PackedMlpInt8& mlp, float* out) {
  DET6D_CHECK(mlp.impl_->k32 == 0, "mlp: an fp32 prefix (", mlp.impl_->k32,
              " channels) is for the dense form only; mlp_max_hoisted takes none");
  detail::run_hoisted_form(point_terms, n, center_terms, m, indices, counts, k, kTargetRows, out,
                           [&](const detail::CentreBlocks& plan, const detail::GroupInputs& in) {
                             return make_int8_workers(*mlp.impl_, plan, in);
                           });
}

void mlp_dense(const DenseInput& x, const PackedMlpInt8& mlp, bool relu_last,
               const DenseOutput& out) {
  detail::run_dense_form(x, mlp.in_width(), mlp.out_width(), kTargetRows, relu_last, out,
                         [&](const detail::CentreBlocks& plan, const detail::GroupInputs& in) {
                           return make_int8_workers(*mlp.impl_, plan, in);
                         });
}

}  // namespace det6d
