// ball_query.cpp — grid-pruned exact ball / shell query (see det6d/ball_query.h).
#include "det6d/ball_query.h"

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <vector>

#if defined(_MSC_VER) && !defined(__clang__)
#include <intrin.h>
#endif

#include "det6d/common.h"
#include "det6d/cpu.h"
#include "det6d/parallel.h"

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#include <immintrin.h>
#define DET6D_BQ_X86 1
#endif

namespace det6d {

namespace {

// Cells are a little larger than the radius, and centre cell ranges are widened by a small slack in
// cell units, so double rounding of cell coordinates can never drop a hit. Pruning itself is exact:
// if |p_a - c_a| >= radius on some axis then float32 rounding (monotone) gives d2 >= radius^2.
constexpr double kCellMargin = 1e-5;
constexpr double kCoordSlack = 1e-6;
// Enlarging cells keeps results exact and bounds the integer cell coordinates and dense table.
constexpr double kMaxCellsPerAxis = 1048576.0;
constexpr int kMaxRanges = 32;  // 4 x 4 rows, each split in two when a hashed row wraps

struct Grid {
  double origin[3] = {0, 0, 0};
  double inv_cell = 1.0;
  Index dims[3] = {1, 1, 1};
  bool dense = true;
  std::uint64_t table = 1;  // number of buckets (a power of two in hash mode)
  std::vector<std::int32_t> start;  // bucket b holds sorted points [start[b], start[b + 1])
  std::vector<float> px, py, pz;    // points in bucket order, index order inside a bucket
  std::vector<std::int32_t> pid;    // their original indices
};

inline std::uint64_t row_hash(Index cy, Index cz) {
  std::uint64_t h = static_cast<std::uint64_t>(cy) * 0x9E3779B97F4A7C15ull ^
                    static_cast<std::uint64_t>(cz) * 0xC2B2AE3D27D4EB4Full;
  return h ^ (h >> 29);
}

// First bucket of row (cy, cz); consecutive x cells of a row are consecutive buckets (mod table).
inline std::uint64_t row_base(const Grid& g, Index cy, Index cz) {
  if (g.dense) return static_cast<std::uint64_t>((cz * g.dims[1] + cy) * g.dims[0]);
  return row_hash(cy, cz);
}

// Non-finite points (a NaN or Inf coordinate) are never hits: their float distance to any centre is
// NaN or Inf, and neither is < a finite r_out². They are kept out of the grid (bounds, cells), whose
// geometry is then finite; a centre with a non-finite coordinate has no hits (same argument).
inline bool finite3(float x, float y, float z) {
  // x - x is 0 for a finite x and NaN for NaN / Inf; branch-free so that the loops vectorise.
  return ((x - x) + (y - y)) + (z - z) == 0.0f;
}

// Bounds of the finite points; lo > hi (+Inf / -Inf) when there is none.
DET6D_MULTIVERSIONED(void, bounds, (const float* xyz, Index n, float* lo, float* hi),
                      (xyz, n, lo, hi)) {
  const float inf = std::numeric_limits<float>::infinity();
  float lx = inf, ly = inf, lz = inf, hx = -inf, hy = -inf, hz = -inf;
  for (Index i = 0; i < n; ++i) {
    const float x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
    const bool f = finite3(x, y, z);
    lx = f && x < lx ? x : lx;
    ly = f && y < ly ? y : ly;
    lz = f && z < lz ? z : lz;
    hx = f && x > hx ? x : hx;
    hy = f && y > hy ? y : hy;
    hz = f && z > hz ? z : hz;
  }
  lo[0] = lx, lo[1] = ly, lo[2] = lz, hi[0] = hx, hi[1] = hy, hi[2] = hz;
}

// Cell coordinate of one axis, branch-free so that the loops below vectorise: the clamp makes
// u >= 0, where truncation is floor (and no libm call is needed on baseline x86-64).
inline std::int32_t axis_cell(float v, double o, double inv, double top) {
  double u = (static_cast<double>(v) - o) * inv;
  u = u > 0.0 ? u : 0.0;
  u = u < top ? u : top;
  return static_cast<std::int32_t>(u);
}

DET6D_MULTIVERSIONED(void, point_buckets, (const float* xyz, Index n, const Grid& g, std::uint32_t* out),
                      (xyz, n, g, out)) {
  const double ox = g.origin[0], oy = g.origin[1], oz = g.origin[2], inv = g.inv_cell;
  const double tx = static_cast<double>(g.dims[0] - 1), ty = static_cast<double>(g.dims[1] - 1),
               tz = static_cast<double>(g.dims[2] - 1);
  if (g.dense) {
    // total cells <= 2^31, so the flat index is exact in double and fits 32 bits.
    const double nx = static_cast<double>(g.dims[0]), ny = static_cast<double>(g.dims[1]);
    for (Index i = 0; i < n; ++i) {
      const float x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
      const double cx = axis_cell(x, ox, inv, tx);
      const double cy = axis_cell(y, oy, inv, ty);
      const double cz = axis_cell(z, oz, inv, tz);
      const std::uint32_t cell = static_cast<std::uint32_t>((cz * ny + cy) * nx + cx);
      out[i] = finite3(x, y, z) ? cell : static_cast<std::uint32_t>(g.table);  // table: never read
    }
    return;
  }
  const std::uint64_t mask = g.table - 1;
  for (Index i = 0; i < n; ++i) {
    const float x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
    const Index cx = axis_cell(x, ox, inv, tx);
    const Index cy = axis_cell(y, oy, inv, ty);
    const Index cz = axis_cell(z, oz, inv, tz);
    const std::uint32_t cell =
        static_cast<std::uint32_t>((row_hash(cy, cz) + static_cast<std::uint64_t>(cx)) & mask);
    out[i] = finite3(x, y, z) ? cell : static_cast<std::uint32_t>(g.table);
  }
}

void build_grid(const float* xyz, Index n, double cell_hint, Grid& g) {
  float flo[3] = {0, 0, 0}, fhi[3] = {0, 0, 0};
  if (n > 0) bounds(xyz, n, flo, fhi);
  if (!(flo[0] <= fhi[0])) {  // no finite point: any finite grid (every point is in the extra bucket)
    for (int a = 0; a < 3; ++a) flo[a] = fhi[a] = 0.0f;
  }
  double lo[3], hi[3], extent = 0.0;
  for (int a = 0; a < 3; ++a) {
    lo[a] = flo[a];
    hi[a] = fhi[a];
    extent = std::max(extent, hi[a] - lo[a]);
  }
  const double cell = std::max({cell_hint, extent / kMaxCellsPerAxis, 1e-30});
  g.inv_cell = 1.0 / cell;
  double total = 1.0;
  for (int a = 0; a < 3; ++a) {
    g.origin[a] = lo[a];
    g.dims[a] = static_cast<Index>((hi[a] - lo[a]) * g.inv_cell) + 1;
    total *= static_cast<double>(g.dims[a]);
  }
  const double dense_cap = std::min(std::max(4.0 * static_cast<double>(n), 4096.0), 2147483647.0);
  g.dense = total <= dense_cap;
  if (g.dense) {
    g.table = static_cast<std::uint64_t>(total);
  } else {
    g.table = 1024;
    while (g.table < 2 * static_cast<std::uint64_t>(n)) g.table <<= 1;
  }

  std::vector<std::uint32_t> bucket(static_cast<size_t>(n));
  point_buckets(xyz, n, g, bucket.data());
  // Counting sort with one array: counts, inclusive prefix sums (= bucket ends), then a scatter in
  // reverse index order that decrements the ends to the bucket starts. Reverse visiting keeps every
  // bucket in increasing index order. Bucket `table` holds the non-finite points after all cells;
  // queries read start[0..table] only, so they never see it.
  g.start.assign(g.table + 2, 0);
  std::int32_t* st = g.start.data();
  for (Index i = 0; i < n; ++i) ++st[bucket[i]];
  for (std::uint64_t b = 1; b <= g.table; ++b) st[b] += st[b - 1];
  st[g.table + 1] = static_cast<std::int32_t>(n);
  g.px.resize(static_cast<size_t>(n));
  g.py.resize(static_cast<size_t>(n));
  g.pz.resize(static_cast<size_t>(n));
  g.pid.resize(static_cast<size_t>(n));
  for (Index i = n - 1; i >= 0; --i) {
    const std::int32_t p = --st[bucket[i]];
    g.px[p] = xyz[3 * i];
    g.py[p] = xyz[3 * i + 1];
    g.pz[p] = xyz[3 * i + 2];
    g.pid[p] = static_cast<std::int32_t>(i);
  }
}

// One centre and up to kMaxBalls (inner, outer) radius pairs, squared in float32: several balls /
// shells around the same centres share one grid and one pass over the candidates.
constexpr int kMaxBalls = 8;

struct Query {
  float cx, cy, cz;
  int nb;
  float r2_in[kMaxBalls], r2_out[kMaxBalls];
};

// Per ball: where its hit ids go (>= candidates + 16 slots: vector stores run 15 past the last
// hit), how many there are, and their min / max id (meaningful when h > 0).
struct Hits {
  std::int32_t* out[kMaxBalls];
  Index h[kMaxBalls];
  std::int32_t lo[kMaxBalls], hi[kMaxBalls];
};

struct Range {
  Index begin, end;
};

// Collects the hits of every ball among the sorted points of ranges[0, nr). kNb > 0 fixes the
// number of balls at compile time (the single-ball op keeps everything in registers).
template <int kNb>
void scan_scalar(const Grid& g, const Range* ranges, int nr, const Query& q, Hits& hits) {
  const int nb = kNb > 0 ? kNb : q.nb;
  for (int b = 0; b < nb; ++b) hits.h[b] = 0;
  for (int r = 0; r < nr; ++r) {
    for (Index i = ranges[r].begin; i < ranges[r].end; ++i) {
      const float dx = g.px[i] - q.cx;
      const float dy = g.py[i] - q.cy;
      const float dz = g.pz[i] - q.cz;
      const float d2 = (dx * dx + dy * dy) + dz * dz;
      for (int b = 0; b < nb; ++b) {
        hits.out[b][hits.h[b]] = g.pid[i];
        hits.h[b] += (d2 >= q.r2_in[b]) & (d2 < q.r2_out[b]);
      }
    }
  }
  for (int b = 0; b < nb; ++b) {
    const std::int32_t* o = hits.out[b];
    if (hits.h[b] > 0) {
      hits.lo[b] = *std::min_element(o, o + hits.h[b]);
      hits.hi[b] = *std::max_element(o, o + hits.h[b]);
    }
  }
}

#ifdef DET6D_BQ_X86
// Same arithmetic lane by lane: separate sub / mul / add, so rounding equals the scalar expression.
template <int kNb>
__attribute__((target("avx512f,popcnt"))) void scan_avx512(const Grid& g, const Range* ranges,
                                                           int nr, const Query& q, Hits& hits) {
  const int nb = kNb > 0 ? kNb : q.nb;
  const __m512 vcx = _mm512_set1_ps(q.cx), vcy = _mm512_set1_ps(q.cy), vcz = _mm512_set1_ps(q.cz);
  const float* x = g.px.data();
  const float* y = g.py.data();
  const float* z = g.pz.data();
  const std::int32_t* id = g.pid.data();
  __m512 vin[kMaxBalls], vout[kMaxBalls];
  __m512i vmin[kMaxBalls], vmax[kMaxBalls];
  for (int b = 0; b < nb; ++b) {
    vin[b] = _mm512_set1_ps(q.r2_in[b]);
    vout[b] = _mm512_set1_ps(q.r2_out[b]);
    vmin[b] = _mm512_set1_epi32(std::numeric_limits<std::int32_t>::max());
    vmax[b] = _mm512_set1_epi32(-1);
    hits.h[b] = 0;
  }
  for (int r = 0; r < nr; ++r) {
    const Index e = ranges[r].end;
    for (Index i = ranges[r].begin; i < e; i += 16) {
      const Index left = e - i;
      const __mmask16 lm = left >= 16 ? static_cast<__mmask16>(0xFFFF)
                                      : static_cast<__mmask16>((1u << left) - 1u);
      const __m512 dx = _mm512_sub_ps(_mm512_maskz_loadu_ps(lm, x + i), vcx);
      const __m512 dy = _mm512_sub_ps(_mm512_maskz_loadu_ps(lm, y + i), vcy);
      const __m512 dz = _mm512_sub_ps(_mm512_maskz_loadu_ps(lm, z + i), vcz);
      const __m512 d2 = _mm512_add_ps(
          _mm512_add_ps(_mm512_mul_ps(dx, dx), _mm512_mul_ps(dy, dy)), _mm512_mul_ps(dz, dz));
      const __m512i raw = _mm512_maskz_loadu_epi32(lm, id + i);
      for (int b = 0; b < nb; ++b) {
        __mmask16 ok = _mm512_mask_cmp_ps_mask(lm, d2, vout[b], _CMP_LT_OQ);
        ok = _mm512_mask_cmp_ps_mask(ok, d2, vin[b], _CMP_GE_OQ);
        vmin[b] = _mm512_mask_min_epi32(vmin[b], ok, vmin[b], raw);
        vmax[b] = _mm512_mask_max_epi32(vmax[b], ok, vmax[b], raw);
        _mm512_storeu_si512(reinterpret_cast<void*>(hits.out[b] + hits.h[b]),
                            _mm512_maskz_compress_epi32(ok, raw));
        hits.h[b] += __builtin_popcount(static_cast<unsigned>(ok));
      }
    }
  }
  for (int b = 0; b < nb; ++b) {
    if (hits.h[b] == 0) continue;
    alignas(64) std::int32_t mn[16], mx[16];
    _mm512_store_si512(reinterpret_cast<void*>(mn), vmin[b]);
    _mm512_store_si512(reinterpret_cast<void*>(mx), vmax[b]);
    hits.lo[b] = *std::min_element(mn, mn + 16);
    hits.hi[b] = *std::max_element(mx, mx + 16);
  }
}

#endif

// Kernel level: the process's cpu_isa() (det6d/cpu.h; DET6D_ISA caps it), portable where the
// intrinsics kernels are not compiled.
Isa kernel_isa() {
#ifdef DET6D_BQ_X86
  return cpu_isa();
#else
  return Isa::kPortable;
#endif
}

#ifdef DET6D_BQ_X86
// Left-packing tables for 8 lanes: kPack.lanes[m] lists the set lanes of mask m first.
struct PackTable {
  std::int32_t lanes[256][8];
  constexpr PackTable() : lanes() {
    for (int m = 0; m < 256; ++m) {
      int w = 0;
      for (int l = 0; l < 8; ++l) {
        if ((m >> l) & 1) lanes[m][w++] = l;
      }
      for (; w < 8; ++w) lanes[m][w] = 0;
    }
  }
};
constexpr PackTable kPack{};

template <int kNb>
__attribute__((target("avx2,popcnt"))) void scan_avx2(const Grid& g, const Range* ranges, int nr,
                                                      const Query& q, Hits& hits) {
  const int nb = kNb > 0 ? kNb : q.nb;
  const __m256 vcx = _mm256_set1_ps(q.cx), vcy = _mm256_set1_ps(q.cy), vcz = _mm256_set1_ps(q.cz);
  const __m256i lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
  const __m256i big = _mm256_set1_epi32(std::numeric_limits<std::int32_t>::max());
  const __m256i neg = _mm256_set1_epi32(-1);
  __m256 vin[kMaxBalls], vout[kMaxBalls];
  __m256i vmin[kMaxBalls], vmax[kMaxBalls];
  for (int b = 0; b < nb; ++b) {
    vin[b] = _mm256_set1_ps(q.r2_in[b]);
    vout[b] = _mm256_set1_ps(q.r2_out[b]);
    vmin[b] = big;
    vmax[b] = neg;
    hits.h[b] = 0;
  }
  for (int r = 0; r < nr; ++r) {
    const Index e = ranges[r].end;
    for (Index i = ranges[r].begin; i < e; i += 8) {
      const int left = e - i >= 8 ? 8 : static_cast<int>(e - i);
      const __m256i lm = _mm256_cmpgt_epi32(_mm256_set1_epi32(left), lane);
      const __m256 dx = _mm256_sub_ps(_mm256_maskload_ps(g.px.data() + i, lm), vcx);
      const __m256 dy = _mm256_sub_ps(_mm256_maskload_ps(g.py.data() + i, lm), vcy);
      const __m256 dz = _mm256_sub_ps(_mm256_maskload_ps(g.pz.data() + i, lm), vcz);
      const __m256 d2 = _mm256_add_ps(
          _mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)), _mm256_mul_ps(dz, dz));
      const __m256i raw = _mm256_maskload_epi32(g.pid.data() + i, lm);
      for (int b = 0; b < nb; ++b) {
        const __m256 okv = _mm256_and_ps(_mm256_and_ps(_mm256_cmp_ps(d2, vout[b], _CMP_LT_OQ),
                                                       _mm256_cmp_ps(d2, vin[b], _CMP_GE_OQ)),
                                         _mm256_castsi256_ps(lm));
        const int ok = _mm256_movemask_ps(okv);
        const __m256i okm = _mm256_castps_si256(okv);
        vmin[b] = _mm256_min_epi32(vmin[b], _mm256_blendv_epi8(big, raw, okm));
        vmax[b] = _mm256_max_epi32(vmax[b], _mm256_blendv_epi8(neg, raw, okm));
        const __m256i perm = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(kPack.lanes[ok]));
        _mm256_storeu_si256(reinterpret_cast<__m256i*>(hits.out[b] + hits.h[b]),
                            _mm256_permutevar8x32_epi32(raw, perm));
        hits.h[b] += __builtin_popcount(static_cast<unsigned>(ok));
      }
    }
  }
  for (int b = 0; b < nb; ++b) {
    if (hits.h[b] == 0) continue;
    alignas(32) std::int32_t mn[8], mx[8];
    _mm256_store_si256(reinterpret_cast<__m256i*>(mn), vmin[b]);
    _mm256_store_si256(reinterpret_cast<__m256i*>(mx), vmax[b]);
    hits.lo[b] = *std::min_element(mn, mn + 8);
    hits.hi[b] = *std::max_element(mx, mx + 8);
  }
}
#endif

// Point ranges of the grid that can hold hits of centre c; disjoint, at most kMaxRanges.
int candidate_ranges(const Grid& g, const float* c, double reach, Range* out) {
  if (!finite3(c[0], c[1], c[2])) return 0;  // no point is within a finite radius of it
  Index lo[3], hi[3];
  for (int a = 0; a < 3; ++a) {
    const double u0 = (static_cast<double>(c[a]) - reach - g.origin[a]) * g.inv_cell - kCoordSlack;
    const double u1 = (static_cast<double>(c[a]) + reach - g.origin[a]) * g.inv_cell + kCoordSlack;
    const double top = static_cast<double>(g.dims[a] - 1);
    if (u1 < 0.0 || u0 >= top + 1.0) return 0;
    lo[a] = u0 <= 0.0 ? 0 : static_cast<Index>(u0);  // u0, u1 > 0: truncation == floor
    hi[a] = u1 >= top ? g.dims[a] - 1 : static_cast<Index>(u1);
  }
  // Cells are wider than the reach, so a centre spans <= 3 cells per axis: <= 9 rows, <= 18 ranges.
  DET6D_CHECK((hi[1] - lo[1] + 1) * (hi[2] - lo[2] + 1) * 2 <= kMaxRanges,
              "ball_query: internal error, too many candidate rows");
  const std::int32_t* st = g.start.data();
  const std::uint64_t mask = g.table - 1;
  const std::uint64_t len = static_cast<std::uint64_t>(hi[0] - lo[0] + 1);
  int r = 0;
  for (Index cz = lo[2]; cz <= hi[2]; ++cz) {
    for (Index cy = lo[1]; cy <= hi[1]; ++cy) {
      std::uint64_t b0 = row_base(g, cy, cz) + static_cast<std::uint64_t>(lo[0]);
      if (g.dense) {
        if (st[b0 + len] > st[b0]) out[r++] = {st[b0], st[b0 + len]};
        continue;
      }
      b0 &= mask;
      if (b0 + len <= g.table) {
        if (st[b0 + len] > st[b0]) out[r++] = {st[b0], st[b0 + len]};
      } else {
        const std::uint64_t wrap = b0 + len - g.table;
        if (st[g.table] > st[b0]) out[r++] = {st[b0], st[g.table]};
        if (st[wrap] > st[0]) out[r++] = {st[0], st[wrap]};
      }
    }
  }
  if (g.dense || r <= 1) return r;
  // Hashed rows may share buckets (rarely): then merge overlapping ranges so that no point is
  // scanned twice. The pairwise test is cheaper than sorting the ranges of every centre.
  bool overlap = false;
  for (int i = 0; i < r; ++i) {
    for (int j = i + 1; j < r; ++j) {
      overlap |= (out[i].begin < out[j].end) & (out[j].begin < out[i].end);
    }
  }
  if (!overlap) return r;
  std::sort(out, out + r, [](const Range& a, const Range& b) { return a.begin < b.begin; });
  int w = 0;
  for (int i = 1; i < r; ++i) {
    if (out[i].begin <= out[w].end) {
      out[w].end = std::max(out[w].end, out[i].end);
    } else {
      out[++w] = out[i];
    }
  }
  return w + 1;
}

void insertion_sort(std::int32_t* a, Index n) {
  for (Index i = 1; i < n; ++i) {
    const std::int32_t v = a[i];
    Index j = i;
    while (j > 0 && a[j - 1] > v) {
      a[j] = a[j - 1];
      --j;
    }
    a[j] = v;
  }
}

// Ordering the hits. A few hits: insertion sort. Otherwise, when their indices are dense enough
// (the usual case: about one hit per 64-index word on KITTI), set one bit per hit in a bitmap over
// [min, max] and read the bits back in index order, stopping after K; sparse or very wide hit sets
// (> 1M indices: 128 KiB of bitmap per thread at most) use nth_element + sort instead.
constexpr Index kBitmapSpan = Index{1} << 20;
constexpr Index kSortBelow = 8;
constexpr Index kWordsPerHit = 16;

// Per-thread scratch: a hit list per ball, and one bitmap that is all-zero between uses (every use
// clears what it set), shared by the balls in turn.
struct Scratch {
  std::vector<std::int32_t> hits[kMaxBalls];  // grown to >= candidates + 16 before a scan
  std::vector<std::uint64_t> bits;
  explicit Scratch(Index n)
      : bits(static_cast<size_t>(std::min(n, kBitmapSpan) / 64 + 1), 0) {}
};

// Position of the lowest set bit of b != 0 (the x86 kernels below are GCC / Clang only).
inline Index lowest_bit(std::uint64_t b) {
#if defined(_MSC_VER) && !defined(__clang__)
  unsigned long i;
  _BitScanForward64(&i, b);
  return static_cast<Index>(i);
#else
  return __builtin_ctzll(b);
#endif
}

// Reads up to `want` set bits of bits[0, words) in order as lo + position, then clears the words.
Index read_bits_scalar(std::uint64_t* bits, Index words, std::int32_t lo,
                              std::int32_t* out, Index want) {
  Index got = 0;
  for (Index w = 0; w < words && got < want; ++w) {
    std::uint64_t b = bits[w];
    while (b != 0 && got < want) {
      out[got++] = static_cast<std::int32_t>(lo + (w << 6) + lowest_bit(b));
      b &= b - 1;
    }
  }
  std::memset(bits, 0, static_cast<size_t>(words) * sizeof(std::uint64_t));
  return got;
}

#ifdef DET6D_BQ_X86
// Branch-free read: each 16-bit slice of a word selects lanes of an index vector (vpcompressd).
__attribute__((target("avx512f,popcnt"))) Index read_bits_avx512(std::uint64_t* bits,
                                                                 Index words,
                                                                 std::int32_t lo,
                                                                 std::int32_t* out,
                                                                 Index want) {
  __m512i idx = _mm512_add_epi32(_mm512_set1_epi32(lo), _mm512_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7,
                                                                          8, 9, 10, 11, 12, 13,
                                                                          14, 15));
  const __m512i step = _mm512_set1_epi32(16);
  Index got = 0;
  for (Index w = 0; w < words && got < want; ++w) {
    const std::uint64_t b = bits[w];
    for (int q = 0; q < 4; ++q) {
      const __mmask16 m = static_cast<__mmask16>(b >> (16 * q));
      _mm512_storeu_si512(reinterpret_cast<void*>(out + got), _mm512_maskz_compress_epi32(m, idx));
      got += __builtin_popcount(static_cast<unsigned>(m));
      idx = _mm512_add_epi32(idx, step);
    }
  }
  std::memset(bits, 0, static_cast<size_t>(words) * sizeof(std::uint64_t));
  return std::min(got, want);
}

// The same with 8-bit slices and the left-packing table.
__attribute__((target("avx2,popcnt"))) Index read_bits_avx2(std::uint64_t* bits,
                                                                   Index words,
                                                                   std::int32_t lo,
                                                                   std::int32_t* out,
                                                                   Index want) {
  __m256i idx = _mm256_add_epi32(_mm256_set1_epi32(lo), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
  const __m256i step = _mm256_set1_epi32(8);
  Index got = 0;
  for (Index w = 0; w < words && got < want; ++w) {
    const std::uint64_t b = bits[w];
    for (int q = 0; q < 8; ++q) {
      const unsigned m = static_cast<unsigned>(b >> (8 * q)) & 0xFFu;
      const __m256i perm = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(kPack.lanes[m]));
      _mm256_storeu_si256(reinterpret_cast<__m256i*>(out + got),
                          _mm256_permutevar8x32_epi32(idx, perm));
      got += __builtin_popcount(m);
      idx = _mm256_add_epi32(idx, step);
    }
  }
  std::memset(bits, 0, static_cast<size_t>(words) * sizeof(std::uint64_t));
  return std::min(got, want);
}
#endif

// Replaces hits[0, h) by its min(h, k) smallest values in increasing order; returns that count.
// lo / hi: the min / max of the hits. Hit indices are distinct (the candidate ranges are disjoint).
Index first_k_sorted(std::int32_t* hp, std::uint64_t* bits, Index h, Index k,
                            std::int32_t lo, std::int32_t hi, Isa isa) {
  if (h <= kSortBelow) {
    insertion_sort(hp, h);
    return std::min(h, k);
  }
  const Index span = static_cast<Index>(hi) - lo + 1;
  const Index words = (span + 63) / 64;
  if (span > kBitmapSpan || words > kWordsPerHit * h) {
    if (h > k) {
      std::nth_element(hp, hp + (k - 1), hp + h);
      h = k;
    }
    std::sort(hp, hp + h);
    return h;
  }
  for (Index i = 0; i < h; ++i) {
    const std::uint32_t v = static_cast<std::uint32_t>(hp[i] - lo);
    bits[v >> 6] |= std::uint64_t{1} << (v & 63);
  }
  const Index want = std::min(h, k);
#ifdef DET6D_BQ_X86
  if (isa == Isa::kAvx512) return read_bits_avx512(bits, words, lo, hp, want);
  if (isa == Isa::kAvx2) return read_bits_avx2(bits, words, lo, hp, want);
#endif
  (void)isa;
  return read_bits_scalar(bits, words, lo, hp, want);
}

constexpr Index kBlock = 16;  // centres per unit of work

Index gcd(Index a, Index b) {
  while (b != 0) {
    const Index t = a % b;
    a = b;
    b = t;
  }
  return a;
}

// A stride near nb / golden ratio and coprime to nb: t -> t * stride mod nb is a permutation of
// [0, nb) that sends every contiguous run of t to blocks spread evenly over [0, nb).
Index coprime_stride(Index nb) {
  if (nb <= 2 || nb > (Index{1} << 31)) return 1;  // t * stride must fit 64 bits
  Index s = static_cast<Index>(static_cast<double>(nb) * 0.6180339887) | 1;
  while (gcd(s, nb) != 1) ++s;
  return s;
}

void query_cloud(const Grid& g, const float* centers, Index m, Index n,
                 const BallSpec* specs, int nb, Index batch_index) {
  Query base{0.0f, 0.0f, 0.0f, nb, {}, {}};
  double reach = 0.0;
  for (int b = 0; b < nb; ++b) {
    base.r2_out[b] = specs[b].radius * specs[b].radius;
    base.r2_in[b] = specs[b].min_radius * specs[b].min_radius;
    reach = std::max(reach, static_cast<double>(specs[b].radius) * (1.0 + kCellMargin));
  }
  const Isa isa = kernel_isa();
  // Work per centre follows the local point density, and FPS-ordered centres are sparse first,
  // dense later: contiguous halves differ by ~1.5x. Blocks of centres are therefore dealt to the
  // threads' contiguous chunks in a coprime-stride order, which spreads every chunk over the whole
  // centre range. Each centre's row is computed independently, so results never depend on it.
  const Index blocks = (m + kBlock - 1) / kBlock;
  const Index stride = coprime_stride(blocks);
  auto one = [&](Index i, Scratch& scratch, Range* ranges) {
    const float* c = centers + 3 * i;
    Query q = base;
    q.cx = c[0], q.cy = c[1], q.cz = c[2];
    const int nr = n > 0 ? candidate_ranges(g, c, reach, ranges) : 0;
    Index candidates = 0;
    for (int r = 0; r < nr; ++r) candidates += ranges[r].end - ranges[r].begin;
    Hits hits;
    for (int b = 0; b < nb; ++b) {
      std::vector<std::int32_t>& buf = scratch.hits[b];
      if (static_cast<Index>(buf.size()) < candidates + 16) {
        buf.resize(static_cast<size_t>(candidates) + 16);
      }
      hits.out[b] = buf.data();
    }
#ifdef DET6D_BQ_X86
    if (isa == Isa::kAvx512) {
      nb == 1 ? scan_avx512<1>(g, ranges, nr, q, hits) : scan_avx512<0>(g, ranges, nr, q, hits);
    } else if (isa == Isa::kAvx2) {
      nb == 1 ? scan_avx2<1>(g, ranges, nr, q, hits) : scan_avx2<0>(g, ranges, nr, q, hits);
    } else {
      nb == 1 ? scan_scalar<1>(g, ranges, nr, q, hits) : scan_scalar<0>(g, ranges, nr, q, hits);
    }
#else
    nb == 1 ? scan_scalar<1>(g, ranges, nr, q, hits) : scan_scalar<0>(g, ranges, nr, q, hits);
#endif
    for (int b = 0; b < nb; ++b) {
      const Index k = specs[b].k;
      const std::int32_t* hp = hits.out[b];
      const Index h = first_k_sorted(hits.out[b], scratch.bits.data(), hits.h[b], k,
                                            hits.lo[b], hits.hi[b], isa);
      Index* row = specs[b].indices + (batch_index * m + i) * k;
      specs[b].counts[batch_index * m + i] = h;
      if (h == 0) {
        std::fill(row, row + k, Index{0});
        continue;
      }
      // Cyclic padding without a wrap-around branch: slot j repeats slot j - h.
      for (Index j = 0; j < h; ++j) row[j] = hp[j];
      for (Index j = h; j < k; ++j) row[j] = row[j - h];
    }
  };
  parallel_for(blocks, 4, [&](Index tb, Index te) {
    Scratch scratch(n);
    Range ranges[kMaxRanges];
    for (Index t = tb; t < te; ++t) {
      const Index blk = static_cast<Index>(static_cast<std::uint64_t>(t) *
                                                         static_cast<std::uint64_t>(stride) %
                                                         static_cast<std::uint64_t>(blocks));
      const Index i_end = std::min(m, (blk + 1) * kBlock);
      for (Index i = blk * kBlock; i < i_end; ++i) one(i, scratch, ranges);
    }
  });
}

}  // namespace

void ball_query_multi(const float* xyz, Index batch, Index n, const float* centers,
                      Index m, const BallSpec* specs, int num_balls) {
  DET6D_CHECK(batch >= 0 && n >= 0 && m >= 0, "ball_query: expected non-negative sizes, got B=",
              batch, " N=", n, " M=", m);
  DET6D_CHECK(n < std::numeric_limits<std::int32_t>::max(),
              "xyz: expected fewer than 2^31 - 1 points, got ", n);
  DET6D_CHECK(num_balls >= 1 && num_balls <= kMaxBalls, "balls: expected 1 to ", kMaxBalls,
              " balls, got ", num_balls);
  float r_max = 0.0f;
  for (int b = 0; b < num_balls; ++b) {
    const BallSpec& s = specs[b];
    DET6D_CHECK(s.k >= 1 && s.k <= kMaxNeighbors, "num_neighbors: expected an integer in [1, ",
                kMaxNeighbors, "], got ", s.k);
    DET6D_CHECK(std::isfinite(s.radius), "radius: expected a finite number, got ", s.radius);
    DET6D_CHECK(std::isfinite(s.min_radius) && s.min_radius >= 0.0f,
                "min_radius: expected a finite number >= 0, got ", s.min_radius);
    DET6D_CHECK(s.min_radius < s.radius, "min_radius: expected a number < radius (", s.radius,
                "), got ", s.min_radius);
    r_max = std::max(r_max, s.radius);
  }
  const double cell = static_cast<double>(r_max) * (1.0 + 2.0 * kCellMargin);
  for (Index b = 0; b < batch; ++b) {
    if (m == 0) continue;
    Grid g;
    build_grid(xyz + b * n * 3, n, cell, g);
    query_cloud(g, centers + b * m * 3, m, n, specs, num_balls, b);
  }
}

void ball_query(const float* xyz, Index batch, Index n, const float* centers,
                Index m, float radius, float min_radius, Index k,
                Index* indices, Index* counts) {
  const BallSpec spec{radius, min_radius, k, indices, counts};
  ball_query_multi(xyz, batch, n, centers, m, &spec, 1);
}

}  // namespace det6d
