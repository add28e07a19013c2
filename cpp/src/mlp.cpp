// mlp.cpp — fused per-neighbour MLP + max pool (see det6d/mlp.h for the contract).
//
// Layout of the work: a worker gathers the rows of a few centres (about kTargetRows) into a block,
// runs every layer on the block (weights packed into panels of <= 64 columns, so a panel stays in
// L1/L2 while all row tiles of the block stream past it) and max-pools the last layer straight into
// the output rows. Each output value is bias + Σ_k x_k w_k with one FMA per k in k order, in both
// the AVX-512 and the scalar path, so the bits depend neither on the ISA, nor on the batching, nor
// on the threads.
#include "det6d/mlp.h"

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdlib>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include "aligned.h"
#include "det6d/common.h"
#include "det6d/cpu.h"
#include "det6d/parallel.h"
#include "mlp_blocks.h"

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define DET6D_MLP_X86 1
#include <immintrin.h>
#endif

namespace det6d {

namespace {

constexpr int kLanes = 16;        // floats per packed column group (one zmm)
constexpr int kPanelGroups = 4;   // column groups per panel (64 columns)
// Rows per register tile: 6 x (3..4 zmm) for wide panels, 12 x (1..2 zmm) for narrow ones (the
// 16..32-column layers of SA1), so that 12..24 accumulators hide the FMA latency.
constexpr int kMaxTileRows = 12;
inline int tile_rows(int groups) { return groups <= 2 ? 12 : 6; }
// Rows gathered per block (plus one group): the block size hardly matters. k blocks (a panel slice
// kept in L1 across the row tiles) measured slower than whole-k runs once the k loop was unrolled,
// so kKc only splits inputs wider than any of the default config's (figures: benchmarks/README.md,
// "Design measurements").
constexpr Index kTargetRows = 96;
constexpr Index kKc = 2048;

using detail::round_up;
// AlignedBuffer is not zero-filled unless asked: the per-call worker blocks (up to 1.3 MB each
// for the head) are written before they are read.
using detail::AlignedBuffer;

// One layer, weights packed panel by panel: panel p covers columns [64 p, 64 p + width_p), holds
// (cin, 16 * groups_p) floats (zero padded) and a bias of 16 * groups_p floats (zero padded).
struct PackedLayer {
  Index cin = 0, cout = 0, ld = 0;  // ld: row stride of this layer's output block
  AlignedBuffer<float> w, b;
  std::vector<Index> w_off, b_off, col0;
  std::vector<int> groups;
};

PackedLayer pack(const DenseLayer& l) {
  PackedLayer p;
  p.cin = l.cin;
  p.cout = l.cout;
  p.ld = round_up(l.cout, kLanes);
  Index wn = 0, bn = 0;
  for (Index c0 = 0; c0 < l.cout; c0 += kLanes * kPanelGroups) {
    const Index width = std::min<Index>(kLanes * kPanelGroups, l.cout - c0);
    const int g = static_cast<int>((width + kLanes - 1) / kLanes);
    p.w_off.push_back(wn);
    p.b_off.push_back(bn);
    p.col0.push_back(c0);
    p.groups.push_back(g);
    wn += l.cin * g * kLanes;
    bn += g * kLanes;
  }
  p.w.reset(wn, true);  // zero padding columns
  p.b.reset(bn, true);
  for (size_t q = 0; q < p.groups.size(); ++q) {
    const Index c0 = p.col0[q], pw = p.groups[q] * kLanes;
    const Index width = std::min<Index>(pw, l.cout - c0);
    float* w = p.w.data() + p.w_off[q];
    for (Index k = 0; k < l.cin; ++k) {
      std::memcpy(w + k * pw, l.wt + k * l.cout + c0, static_cast<size_t>(width) * sizeof(float));
    }
    std::memcpy(p.b.data() + p.b_off[q], l.bias + c0, static_cast<size_t>(width) * sizeof(float));
  }
  return p;
}

// Arguments of one register tile: rows [x, x + rows * ldx) against one packed panel. (Packing the
// rows k-major so the broadcasts of one k share a cache line measured no faster, and slower for the
// narrow layers.)
struct Tile {
  const float* x;
  Index ldx, cin;
  const float* w;  // (cin, 16 * groups)
  const float* b;  // (16 * groups,)
  float* y;        // hidden layer: output block at the panel's first column (row stride ldy)
  Index ldy;
  float* const* orow;  // last layer: output row of each tile row, at the panel's first column
  int ncols;           // valid columns of this panel (last layer)
  bool first, final;   // first k block: start from the bias; final k block: ReLU / max pool
  bool relu = true;    // final k block stored (orow null): ReLU'd (false: the dense form's last)
};

// ---- portable path ------------------------------------------------------------------------------

void tile_scalar(const Tile& t, int rows, int groups) {
  const int pw = groups * kLanes;
  for (int r = 0; r < rows; ++r) {
    const float* x = t.x + r * t.ldx;
    for (int c = 0; c < pw; ++c) {
      float acc = t.first ? t.b[c] : t.y[r * t.ldy + c];
      for (Index k = 0; k < t.cin; ++k) acc = std::fma(x[k], t.w[k * pw + c], acc);
      if (!t.final) {
        t.y[r * t.ldy + c] = acc;
        continue;
      }
      if (t.orow == nullptr) {
        t.y[r * t.ldy + c] = t.relu ? (acc > 0.f ? acc : 0.f) : acc;
        continue;
      }
      acc = acc > 0.f ? acc : 0.f;
      if (c < t.ncols) {
        float& o = t.orow[r][c];
        o = acc > o ? acc : o;
      }
    }
  }
}

// ---- AVX-512 path ------------------------------------------------------------------------------

#ifdef DET6D_MLP_X86
#pragma GCC push_options
#pragma GCC target("avx512f,fma")
// GCC 12 flags _mm512_undefined_ps inside _mm512_max_ps as maybe-uninitialized (a false positive).
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wmaybe-uninitialized"

template <int RT, int NV>
void tile_avx512(const Tile& t) {
  constexpr int pw = NV * kLanes;
  __m512 acc[RT][NV];
  if (t.first) {
    for (int v = 0; v < NV; ++v) {
      const __m512 b = _mm512_loadu_ps(t.b + v * kLanes);
      for (int r = 0; r < RT; ++r) acc[r][v] = b;
    }
  } else {
    for (int r = 0; r < RT; ++r) {
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_loadu_ps(t.y + r * t.ldy + v * kLanes);
    }
  }
  const float* x = t.x;
  const float* w = t.w;
  // unrolled: faster on long k runs of the 6 x 4 tile (benchmarks/README.md, "Design measurements")
#pragma GCC unroll 4
  for (Index k = 0; k < t.cin; ++k, w += pw) {
    __m512 wv[NV];
    for (int v = 0; v < NV; ++v) wv[v] = _mm512_loadu_ps(w + v * kLanes);
    for (int r = 0; r < RT; ++r) {
      const __m512 xb = _mm512_set1_ps(x[r * t.ldx + k]);
      for (int v = 0; v < NV; ++v) acc[r][v] = _mm512_fmadd_ps(xb, wv[v], acc[r][v]);
    }
  }
  if (!t.final || t.orow == nullptr) {
    const __m512 zero = _mm512_setzero_ps();
    for (int r = 0; r < RT; ++r) {
      for (int v = 0; v < NV; ++v) {
        _mm512_storeu_ps(t.y + r * t.ldy + v * kLanes,
                         t.final && t.relu ? _mm512_max_ps(acc[r][v], zero) : acc[r][v]);
      }
    }
    return;
  }
  // the pool per run of one centre's rows (detail::for_runs)
  for (int v = 0; v < NV; ++v) {
    const int left = t.ncols - v * kLanes;
    if (left <= 0) break;
    const __mmask16 mk = detail::mask16(left);
    // out starts at 0 for every centre, so max(out, acc) is also the ReLU.
    detail::for_runs(
        t.orow, &acc[0][v], NV, RT, [](__m512 a, __m512 b) { return _mm512_max_ps(a, b); },
        [&](float* o, __m512 run) { detail::max_into16(o + v * kLanes, mk, run); });
  }
}

using TileFn = void (*)(const Tile&);

template <int RT>
TileFn pick_nv(int nv) {
  switch (nv) {
    case 1: return &tile_avx512<RT, 1>;
    case 2: return &tile_avx512<RT, 2>;
    case 3: return &tile_avx512<RT, 3>;
    default: return &tile_avx512<RT, 4>;
  }
}

template <int RT>
TileFn pick_narrow(int nv) {
  return nv == 1 ? &tile_avx512<RT, 1> : &tile_avx512<RT, 2>;
}

TileFn pick_tile(int rows, int nv) {
  switch (rows) {
    case 1: return pick_nv<1>(nv);
    case 2: return pick_nv<2>(nv);
    case 3: return pick_nv<3>(nv);
    case 4: return pick_nv<4>(nv);
    case 5: return pick_nv<5>(nv);
    case 6: return pick_nv<6>(nv);
    // rows > 6 only for narrow panels (tile_rows)
    case 7: return pick_narrow<7>(nv);
    case 8: return pick_narrow<8>(nv);
    case 9: return pick_narrow<9>(nv);
    case 10: return pick_narrow<10>(nv);
    case 11: return pick_narrow<11>(nv);
    default: return pick_narrow<12>(nv);
  }
}

#pragma GCC diagnostic pop
#pragma GCC pop_options
#endif  // DET6D_MLP_X86

// ---- AVX2 path (CPUs without AVX-512): one 16-column group (2 ymm) x <= 6 rows at a time ------

#ifdef DET6D_MLP_X86
#pragma GCC push_options
#pragma GCC target("avx2,fma")

template <int RT>
void group_avx2(const Tile& t, int pw, int v, const float* x, Index r_off) {
  __m256 acc[RT][2];
  const float* b = t.b + v * kLanes;
  for (int r = 0; r < RT; ++r) {
    for (int j = 0; j < 2; ++j) {
      acc[r][j] = t.first ? _mm256_loadu_ps(b + 8 * j)
                          : _mm256_loadu_ps(t.y + (r_off + r) * t.ldy + v * kLanes + 8 * j);
    }
  }
  const float* w = t.w + v * kLanes;
#pragma GCC unroll 4
  for (Index k = 0; k < t.cin; ++k, w += pw) {
    const __m256 w0 = _mm256_loadu_ps(w), w1 = _mm256_loadu_ps(w + 8);
    for (int r = 0; r < RT; ++r) {
      const __m256 xb = _mm256_set1_ps(x[r * t.ldx + k]);
      acc[r][0] = _mm256_fmadd_ps(xb, w0, acc[r][0]);
      acc[r][1] = _mm256_fmadd_ps(xb, w1, acc[r][1]);
    }
  }
  if (!t.final || t.orow == nullptr) {
    const __m256 zero = _mm256_setzero_ps();
    for (int r = 0; r < RT; ++r) {
      for (int j = 0; j < 2; ++j) {
        float* y = t.y + (r_off + r) * t.ldy + v * kLanes + 8 * j;
        _mm256_storeu_ps(y, t.final && t.relu ? _mm256_max_ps(acc[r][j], zero) : acc[r][j]);
      }
    }
    return;
  }
  for (int j = 0; j < 2; ++j) {
    const int left = t.ncols - v * kLanes - 8 * j;
    if (left <= 0) break;
    detail::pool_runs8(t.orow + r_off, &acc[0][j], 2, RT, v * kLanes + 8 * j, left);
  }
}

void tile_avx2(const Tile& t, int rows, int groups) {
  const int pw = groups * kLanes;
  for (int r0 = 0; r0 < rows; r0 += 6) {
    const int rt = std::min(6, rows - r0);
    const float* x = t.x + r0 * t.ldx;
    for (int v = 0; v < groups; ++v) {
      switch (rt) {
        case 1: group_avx2<1>(t, pw, v, x, r0); break;
        case 2: group_avx2<2>(t, pw, v, x, r0); break;
        case 3: group_avx2<3>(t, pw, v, x, r0); break;
        case 4: group_avx2<4>(t, pw, v, x, r0); break;
        case 5: group_avx2<5>(t, pw, v, x, r0); break;
        default: group_avx2<6>(t, pw, v, x, r0); break;
      }
    }
  }
}

#pragma GCC pop_options
#endif  // DET6D_MLP_X86

// 2: AVX-512F, 1: AVX2 + FMA, 0: portable — the process's cpu_isa() (det6d/cpu.h; DET6D_ISA caps
// it), portable where the intrinsics kernels are not compiled.
int kernel_isa() {
#ifdef DET6D_MLP_X86
  return static_cast<int>(cpu_isa());
#else
  return 0;
#endif
}

void run_tile(const Tile& t, int rows, int groups, int isa) {
#ifdef DET6D_MLP_X86
  if (isa == 2) {
    pick_tile(rows, groups)(t);
    return;
  }
  if (isa == 1) {
    tile_avx2(t, rows, groups);
    return;
  }
#endif
  (void)isa;
  tile_scalar(t, rows, groups);
}

DET6D_MULTIVERSIONED(void, gather_rows, (const float* pt, const float* ct, Index c0, const Index* idx, Index cnt, float* x),
                      (pt, ct, c0, idx, cnt, x)) {
  for (Index r = 0; r < cnt; ++r) {
    if (r + 4 < cnt) __builtin_prefetch(pt + idx[r + 4] * c0);
    const float* p = pt + idx[r] * c0;
    float* row = x + r * c0;
    for (Index c = 0; c < c0; ++c) {
      const float v = p[c] - ct[c];
      row[c] = v > 0.f ? v : 0.f;
    }
  }
}

DET6D_MULTIVERSIONED(void, max_rows, (const float* x, Index rows, Index c, float* out),
                      (x, rows, c, out)) {
  for (Index r = 0; r < rows; ++r) {
    for (Index j = 0; j < c; ++j) out[j] = x[r * c + j] > out[j] ? x[r * c + j] : out[j];
  }
}

}  // namespace

bool mlp_max_has_fast_path() { return kernel_isa() > 0; }

DET6D_MULTIVERSIONED(void, center_terms, (const float* xyz, Index m, const float* wx, Index c, float* out),
                      (xyz, m, wx, c, out)) {
  const float* w0 = wx;
  const float* w1 = wx + c;
  const float* w2 = wx + 2 * c;
  for (Index i = 0; i < m; ++i) {
    const float x = xyz[3 * i], y = xyz[3 * i + 1], z = xyz[3 * i + 2];
    float* o = out + i * c;
    for (Index j = 0; j < c; ++j) {
      const float a = x * w0[j];
      const float b = y * w1[j];
      const float ab = a + b;
      const float d = z * w2[j];
      o[j] = ab + d;
    }
  }
}

struct PackedMlp::Impl {
  Index c0 = 0, c_last = 0, max_ld = kLanes;
  std::vector<PackedLayer> layers;
};

PackedMlp::PackedMlp(Index c0, const DenseLayer* layers, int num_layers)
    : impl_(new Impl) {
  DET6D_CHECK(c0 >= 1, "c0: expected >= 1 input channels, got ", c0);
  DET6D_CHECK(num_layers >= 0, "layers: expected >= 0 layers, got ", num_layers);
  impl_->c0 = c0;
  impl_->c_last = detail::check_layer_chain(c0, layers, num_layers);
  impl_->layers.reserve(static_cast<size_t>(num_layers));
  for (int l = 0; l < num_layers; ++l) {
    impl_->layers.push_back(pack(layers[l]));
    impl_->max_ld = std::max(impl_->max_ld, impl_->layers.back().ld);
  }
}

PackedMlp::~PackedMlp() = default;
PackedMlp::PackedMlp(PackedMlp&&) noexcept = default;
PackedMlp& PackedMlp::operator=(PackedMlp&&) noexcept = default;
Index PackedMlp::in_width() const { return impl_->c0; }
Index PackedMlp::out_width() const { return impl_->c_last; }
int PackedMlp::num_layers() const { return static_cast<int>(impl_->layers.size()); }

void mlp_max_hoisted(const float* point_terms, Index n, const float* center_terms,
                     Index m, Index c0, const Index* indices,
                     const Index* counts, Index k, const DenseLayer* layers,
                     int num_layers, float* out) {
  const PackedMlp mlp(c0, layers, num_layers);
  mlp_max_hoisted(point_terms, n, center_terms, m, indices, counts, k, mlp, out);
}

namespace {

// One worker of mlp_max_hoisted: its row block, two hidden-layer blocks and the output row of every
// block row (the last layer max-pools into it).
struct Fp32Worker {
  detail::GroupInputs in;
  Index c0, c_last;
  const std::vector<PackedLayer>* packed;
  int fast;
  std::unique_ptr<float[]> xbuf;
  AlignedBuffer<float> hbuf[2];
  std::vector<float*> orow;
  // the dense form (mlp_dense): one row of `dense_x` per "centre"; the last layer is computed as a
  // hidden one (ReLU'd when relu_last) and its rows copied out to the runs of `dense_out` (row i
  // of the input for block row r: dense_row[r]), not pooled
  const DenseInput* dense_x = nullptr;
  const DenseOutput* dense_out = nullptr;
  bool relu_last = true;
  std::vector<Index> dense_row;

  void set_dense(const DenseInput* x, const DenseOutput* out, bool relu) {
    dense_x = x;
    dense_out = out;
    relu_last = relu;
    dense_row.resize(orow.size());
  }

  Index add(Index i, Index rows) {
    if (dense_x != nullptr) {
      float* x = xbuf.get() + rows * c0;
      for (int q = 0; q < dense_x->nparts; ++q) {
        const Index w = dense_x->widths[q];
        std::copy(dense_x->parts[q] + i * w, dense_x->parts[q] + (i + 1) * w, x);
        x += w;
      }
      dense_row[static_cast<size_t>(rows)] = i;
      return 1;
    }
    float* o = in.out + i * c_last;
    std::fill(o, o + c_last, 0.f);
    const Index c = in.counts[i];
    gather_rows(in.point_terms, in.center_terms + i * c0, c0, in.indices + i * in.k, c,
                xbuf.get() + rows * c0);
    if (packed->empty()) {
      max_rows(xbuf.get() + rows * c0, c, c0, o);
      return 0;
    }
    for (Index r = 0; r < c; ++r) orow[static_cast<size_t>(rows + r)] = o;
    return c;
  }

  void flush(Index rows) {
    const int num_layers = static_cast<int>(packed->size());
    const float* x = xbuf.get();
    Index ldx = c0;
    for (int l = 0; l < num_layers; ++l) {
      const PackedLayer& p = (*packed)[static_cast<size_t>(l)];
      const bool last = l + 1 == num_layers;
      const bool pool = last && dense_x == nullptr;
      // Partial sums of the last layer live in hbuf too until the final k block pools them.
      float* hout = hbuf[l & 1].data();
      for (size_t q = 0; q < p.groups.size(); ++q) {
        const int g = p.groups[q];
        const Index pw = g * kLanes;
        Tile t{};
        t.ldx = ldx;
        t.b = p.b.data() + p.b_off[q];
        t.ldy = p.ld;
        t.ncols = static_cast<int>(std::min<Index>(pw, p.cout - p.col0[q]));
        t.relu = !last || relu_last;
        float* shifted[kMaxTileRows];
        const int tr = tile_rows(g);
        // k blocks of <= kKc rows of the panel (kKc x 64 floats = 32 KB stay in L1 while every
        // row tile of the block streams past); summation stays in k order.
        for (Index k0 = 0; k0 < p.cin; k0 += kKc) {
          t.cin = std::min<Index>(kKc, p.cin - k0);
          t.w = p.w.data() + p.w_off[q] + k0 * pw;
          t.first = k0 == 0;
          t.final = k0 + t.cin == p.cin;
          for (Index r0 = 0; r0 < rows; r0 += tr) {
            const int rt = static_cast<int>(std::min<Index>(tr, rows - r0));
            t.x = x + r0 * ldx + k0;
            t.y = hout + r0 * p.ld + p.col0[q];
            if (pool && t.final) {
              for (int r = 0; r < rt; ++r) {
                shifted[r] = orow[static_cast<size_t>(r0 + r)] + p.col0[q];
              }
              t.orow = shifted;
            } else {
              t.orow = nullptr;
            }
            run_tile(t, rt, g, fast);
          }
        }
      }
      x = hout;
      ldx = p.ld;
    }
    if (dense_x != nullptr) {
      for (Index r = 0; r < rows; ++r) {
        detail::store_dense_row(*dense_out, dense_row[static_cast<size_t>(r)], x + r * ldx);
      }
    }
  }
};

template <class PackedImpl>
std::vector<Fp32Worker> make_fp32_workers(const PackedImpl& im, const detail::CentreBlocks& plan,
                                          const detail::GroupInputs& in) {
  const Index cap = kTargetRows + in.k;
  // Work blocks are allocated here, in the calling thread, so they come from one malloc arena
  // rather than from arenas of the short-lived worker threads (peak RSS measured the same either
  // way: 112-113 MB for a 5-frame KITTI run).
  std::vector<Fp32Worker> workers(static_cast<size_t>(plan.workers));
  for (auto& w : workers) {
    w.in = in;
    w.c0 = im.c0;
    w.c_last = im.c_last;
    w.packed = &im.layers;
    w.fast = kernel_isa();
    w.xbuf.reset(new float[static_cast<size_t>(cap * im.c0)]);
    if (!im.layers.empty()) {
      w.hbuf[0].reset(cap * im.max_ld);
      w.hbuf[1].reset(cap * im.max_ld);
    }
    w.orow.resize(static_cast<size_t>(cap));
  }
  return workers;
}

}  // namespace

void mlp_max_hoisted(const float* point_terms, Index n, const float* center_terms,
                     Index m, const Index* indices, const Index* counts,
                     Index k, const PackedMlp& mlp, float* out) {
  detail::run_hoisted_form(point_terms, n, center_terms, m, indices, counts, k, kTargetRows, out,
                           [&](const detail::CentreBlocks& plan, const detail::GroupInputs& in) {
                             return make_fp32_workers(*mlp.impl_, plan, in);
                           });
}

namespace {

// The dense form of one layer on rows of at most kDirectMaxIn inputs (SA layer 0's hoisted terms:
// xyz + intensity -> 16..64 columns, 16 384 rows): each row straight from its parts to its output
// row, the row's few inputs in registers. The block path copies every row into a block and every
// result row out again, which made these 4-input layers cost ~14 ns per row, several times their
// memory traffic. The arithmetic is the tiles': bias + Σ_k x_k w_k, one FMA per k in k order, so
// the bits are those of every other path.
constexpr Index kDirectMaxIn = 8;

// Where the direct path stores 16-column group g: output run `out` (row stride ld) at column col.
struct RunCol {
  float* out;
  Index ld, col;
};

inline void load_row(const DenseInput& x, Index i, float* xr) {
  for (int q = 0; q < x.nparts; ++q) {
    const Index w = x.widths[q];
    const float* src = x.parts[q] + i * w;
    for (Index k = 0; k < w; ++k) *xr++ = src[k];
  }
}

#ifdef DET6D_MLP_X86
#pragma GCC push_options
#pragma GCC target("avx512f,fma")
// R rows at a time, so that R independent FMA chains hide the FMA latency.
template <int R>
void direct_block_avx512(const DenseInput& x, const PackedLayer& p, bool relu,
                         const std::vector<RunCol>& cols,
                         Index i) {
  float xr[R][kDirectMaxIn];
  for (int r = 0; r < R; ++r) load_row(x, i + r, xr[r]);
  const __m512 zero = _mm512_setzero_ps();
  for (size_t q = 0; q < p.groups.size(); ++q) {
    const Index pw = p.groups[q] * kLanes;
    const float* w = p.w.data() + p.w_off[q];
    const float* b = p.b.data() + p.b_off[q];
    for (int v = 0; v < p.groups[q]; ++v) {
      __m512 acc[R];
      for (int r = 0; r < R; ++r) acc[r] = _mm512_loadu_ps(b + v * kLanes);
      for (Index k = 0; k < p.cin; ++k) {
        const __m512 wv = _mm512_loadu_ps(w + k * pw + v * kLanes);
        for (int r = 0; r < R; ++r) acc[r] = _mm512_fmadd_ps(_mm512_set1_ps(xr[r][k]), wv, acc[r]);
      }
      const Index c = p.col0[q] + v * kLanes, left = p.cout - c;
      const __mmask16 mk = detail::mask16(left);
      const RunCol& rc = cols[static_cast<size_t>(c / kLanes)];
      for (int r = 0; r < R; ++r) {
        _mm512_mask_storeu_ps(rc.out + (i + r) * rc.ld + rc.col, mk,
                              relu ? _mm512_max_ps(acc[r], zero) : acc[r]);
      }
    }
  }
}

void direct_rows_avx512(const DenseInput& x, const PackedLayer& p, bool relu,
                         const std::vector<RunCol>& cols,
                        Index i0, Index i1) {
  Index i = i0;
  for (; i + 8 <= i1; i += 8) direct_block_avx512<8>(x, p, relu, cols, i);
  for (; i < i1; ++i) direct_block_avx512<1>(x, p, relu, cols, i);
}
#pragma GCC pop_options

#pragma GCC push_options
#pragma GCC target("avx2,fma")
template <int R>
void direct_block_avx2(const DenseInput& x, const PackedLayer& p, bool relu,
                         const std::vector<RunCol>& cols,
                       Index i) {
  float xr[R][kDirectMaxIn];
  for (int r = 0; r < R; ++r) load_row(x, i + r, xr[r]);
  const __m256 zero = _mm256_setzero_ps();
  for (size_t q = 0; q < p.groups.size(); ++q) {
    const Index pw = p.groups[q] * kLanes;
    const float* w = p.w.data() + p.w_off[q];
    const float* b = p.b.data() + p.b_off[q];
    for (Index v = 0; v < pw; v += 8) {
      const Index c = p.col0[q] + v;
      if (c >= p.cout) break;
      __m256 acc[R];
      for (int r = 0; r < R; ++r) acc[r] = _mm256_loadu_ps(b + v);
      for (Index k = 0; k < p.cin; ++k) {
        const __m256 wv = _mm256_loadu_ps(w + k * pw + v);
        for (int r = 0; r < R; ++r) acc[r] = _mm256_fmadd_ps(_mm256_set1_ps(xr[r][k]), wv, acc[r]);
      }
      const RunCol& rc = cols[static_cast<size_t>(c / kLanes)];
      for (int r = 0; r < R; ++r) {
        const __m256 y = relu ? _mm256_max_ps(acc[r], zero) : acc[r];
        float* o = rc.out + (i + r) * rc.ld + rc.col + (c % kLanes);
        if (p.cout - c >= 8) {
          _mm256_storeu_ps(o, y);
        } else {
          float tail[8];
          _mm256_storeu_ps(tail, y);
          std::copy(tail, tail + (p.cout - c), o);
        }
      }
    }
  }
}

void direct_rows_avx2(const DenseInput& x, const PackedLayer& p, bool relu,
                         const std::vector<RunCol>& cols,
                      Index i0, Index i1) {
  Index i = i0;
  for (; i + 8 <= i1; i += 8) direct_block_avx2<8>(x, p, relu, cols, i);
  for (; i < i1; ++i) direct_block_avx2<1>(x, p, relu, cols, i);
}
#pragma GCC pop_options
#endif  // DET6D_MLP_X86

// The direct path's store targets, one per 16-column group; empty when a run starts inside a
// group (its width not a multiple of 16: then the block path runs).
std::vector<RunCol> run_cols(const DenseOutput& out) {
  std::vector<RunCol> cols;
  for (int s = 0; s < out.nouts; ++s) {
    const Index w = out.widths[s];
    if (s + 1 < out.nouts && w % kLanes != 0) return {};
    for (Index c = 0; c < w; c += kLanes) cols.push_back({out.outs[s], w, c});
  }
  return cols;
}

}  // namespace

void mlp_dense(const DenseInput& x, const PackedMlp& mlp, bool relu_last, const DenseOutput& out) {
  DET6D_CHECK(mlp.num_layers() >= 1, "mlp: the dense form expects >= 1 layer, got 0");
#ifdef DET6D_MLP_X86
  const int isa = kernel_isa();
  if (mlp.num_layers() == 1 && mlp.in_width() <= kDirectMaxIn && isa >= 1) {
    detail::check_dense(x, mlp.in_width());
    detail::check_dense_out(out, mlp.out_width());
    const std::vector<RunCol> cols = run_cols(out);
    if (!cols.empty()) {
      const PackedLayer& p = mlp.impl_->layers[0];
      // ~1-2 ns per row: chunks of >= 2048 rows, so a call of a few hundred rows stays on one
      // thread
      parallel_for(x.m, 2048, [&](Index i0, Index i1) {
        if (isa == 2) {
          direct_rows_avx512(x, p, relu_last, cols, i0, i1);
        } else {
          direct_rows_avx2(x, p, relu_last, cols, i0, i1);
        }
      });
      return;
    }
  }
#endif
  detail::run_dense_form(x, mlp.in_width(), mlp.out_width(), kTargetRows, relu_last, out,
                         [&](const detail::CentreBlocks& plan, const detail::GroupInputs& in) {
                           return make_fp32_workers(*mlp.impl_, plan, in);
                         });
}

}  // namespace det6d
