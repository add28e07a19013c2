// mlp_bf16.cpp — the fused per-neighbour MLP + max pool with bf16 operands (det6d/mlp.h, "bf16
// mode", for the arithmetic). Same walk as the fp32 and int8 ops (mlp_blocks.h): a worker gathers
// a block of rows, rounds them to bf16 on the way, runs every layer on the block and max-pools the
// last one into the output rows.
//
// AMX layout: rows are bf16 with a stride of round_up(C, 32) elements (one 64-byte tile row per 32
// channels, zero padded), blocks of round_up(rows, 32) rows (two 16-row tiles); weights packed per
// 16-column panel and 32-channel k block as the 16 x 64-byte B tile TDPBF16PS reads: row kp holds,
// for each of the 16 columns, the weights of channels 2 kp and 2 kp + 1 side by side. Every layer
// runs 32 x 32 output blocks: 2 A tiles x 2 B tiles into 4 float32 accumulator tiles over the k
// blocks, stored to a scratch block, then the epilogue (bias, ReLU, bf16 or the max pool) in
// AVX-512.
//
// AVX512-BF16 path (CPUs with the vector instruction but no tile unit: AMD Zen 4 / 5, Cooper
// Lake): the same packed rows and weights and the same 32 x 32 blocks, each computed by
// VDPBF16PS — a B panel's row kp is exactly the 16 column pairs one instruction reads, the row's
// channel pair (2 kp, 2 kp + 1) is broadcast — 8 rows x 2 panels in registers at a time; then the
// same epilogues.
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <memory>
#include <vector>

#include "aligned.h"
#include "det6d/common.h"
#include "det6d/cpu.h"
#include "det6d/mlp.h"
#include "mlp_blocks.h"

#if defined(__x86_64__) && defined(__GNUC__) && defined(__linux__)
#define DET6D_MLP16_AMX 1
#include <immintrin.h>
#include <sys/syscall.h>
#include <unistd.h>
#endif

namespace det6d {

namespace {

constexpr Index kTargetRows = 96;
constexpr Index kBlock = 32;  // rows / columns / channels per AMX step (two 16-row tiles)

using detail::AlignedBuffer;
using detail::round_up;

// float -> bf16, round to nearest even (a NaN stays a quiet NaN).
inline std::uint16_t to_bf16(float f) {
  std::uint32_t u;
  std::memcpy(&u, &f, 4);
  if ((u & 0x7fffffffu) > 0x7f800000u) return static_cast<std::uint16_t>((u >> 16) | 0x40u);
  u += 0x7fffu + ((u >> 16) & 1u);
  return static_cast<std::uint16_t>(u >> 16);
}

inline float from_bf16(std::uint16_t h) {
  const std::uint32_t u = static_cast<std::uint32_t>(h) << 16;
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}

struct PackedLayer16 {
  Index cin = 0, cout = 0, kpad = 0, npad = 0;
  AlignedBuffer<std::uint16_t> w;  // [npad / 16][kpad / 32][16 kp][16 c][2]
  AlignedBuffer<float> bias;       // (npad,), zero padded
  std::vector<std::uint16_t> wq;   // (cin, cout) bf16, for the portable path
};

PackedLayer16 pack16(const DenseLayer& l) {
  PackedLayer16 p;
  p.cin = l.cin;
  p.cout = l.cout;
  p.kpad = round_up(l.cin, kBlock);
  p.npad = round_up(l.cout, kBlock);
  p.wq.resize(static_cast<size_t>(l.cin * l.cout));
  for (Index i = 0; i < l.cin * l.cout; ++i) p.wq[static_cast<size_t>(i)] = to_bf16(l.wt[i]);
  p.w.reset(p.kpad * p.npad, true);
  const Index kblocks = p.kpad / kBlock;
  for (Index n = 0; n < l.cout; ++n) {
    for (Index k = 0; k < l.cin; ++k) {
      const Index nb = n / 16, c = n % 16, kb = k / kBlock, kp = (k % kBlock) / 2, i = k % 2;
      p.w[((nb * kblocks + kb) * 16 + kp) * 32 + c * 2 + i] = p.wq[static_cast<size_t>(k * l.cout + n)];
    }
  }
  p.bias.reset(p.npad, true);
  for (Index c = 0; c < l.cout; ++c) p.bias[c] = l.bias[c];
  return p;
}

// ---- AMX path -----------------------------------------------------------------------------------

#ifdef DET6D_MLP16_AMX

// The tile unit needs the kernel's permission (Linux >= 5.16, once per process) before first use.
bool amx_permitted() {
  static const bool ok = [] {
    if (!cpu_has_amx_bf16()) return false;
    constexpr long kReqXcompPerm = 0x1023, kXtileData = 18;
    return syscall(SYS_arch_prctl, kReqXcompPerm, kXtileData) == 0;
  }();
  return ok;
}

struct alignas(64) TileConfig {
  std::uint8_t palette = 1, start_row = 0;
  std::uint8_t reserved[14] = {};
  std::uint16_t colsb[16] = {};
  std::uint8_t rows[16] = {};
};

// Tiles 0-3: the 2 x 2 float32 accumulators, 4-5: A (16 rows x 32 bf16), 6-7: B (16 x 64 bytes).
__attribute__((target("amx-tile"))) void load_tile_config() {
  static const TileConfig cfg = [] {
    TileConfig c;
    for (int t = 0; t < 8; ++t) {
      c.rows[t] = 16;
      c.colsb[t] = 64;
    }
    return c;
  }();
  // inline asm, not _tile_loadconfig: GCC 12's intrinsic tells the compiler it reads 8 bytes,
  // so the stores of the rest of a local config could be dropped (ldtilecfg then faults)
  __asm__ volatile("ldtilecfg %0" ::"m"(cfg) : "memory");
}

__attribute__((target("amx-tile"))) void release_tiles() { _tile_release(); }

// One 32 x 32 block: rows [x, x + 32 ldx) against panels nb, nb + 1, into scratch (32 x 32 f32).
__attribute__((target("amx-tile,amx-bf16"))) void block_amx(const std::uint16_t* x, Index ldx,
                                                             const std::uint16_t* w0,
                                                             const std::uint16_t* w1,
                                                             Index kblocks, float* scratch) {
  _tile_zero(0);
  _tile_zero(1);
  _tile_zero(2);
  _tile_zero(3);
  const Index stride = ldx * 2;  // bytes
  for (Index kb = 0; kb < kblocks; ++kb) {
    _tile_loadd(4, x + kb * kBlock, stride);
    _tile_loadd(5, x + 16 * ldx + kb * kBlock, stride);
    _tile_loadd(6, w0 + kb * 512, 64);
    _tile_loadd(7, w1 + kb * 512, 64);
    _tile_dpbf16ps(0, 4, 6);
    _tile_dpbf16ps(1, 4, 7);
    _tile_dpbf16ps(2, 5, 6);
    _tile_dpbf16ps(3, 5, 7);
  }
  _tile_stored(0, scratch, 128);
  _tile_stored(1, scratch + 16, 128);
  _tile_stored(2, scratch + 16 * 32, 128);
  _tile_stored(3, scratch + 16 * 32 + 16, 128);
}

// The same 32 x 32 block with VDPBF16PS, rows [0, round_up(rows, 8)) only (the rows past a block's
// end are read, as by the tiles, and never used). Each float32 sum runs over the channel pairs in
// k order, each pair's two products added by the instruction (its own rounding, not AMX's).
__attribute__((target("avx512f,avx512bw,avx512vl,avx512bf16"))) void block_avx512(
    const std::uint16_t* x, Index ldx, const std::uint16_t* w0, const std::uint16_t* w1,
    Index kblocks, int rows, float* scratch) {
  for (int r0 = 0; r0 < rows; r0 += 8) {
    __m512 acc0[8], acc1[8];
    for (int r = 0; r < 8; ++r) acc0[r] = acc1[r] = _mm512_setzero_ps();
    const std::uint16_t* xr = x + r0 * ldx;
    for (Index kb = 0; kb < kblocks; ++kb) {
      const std::uint16_t* b0 = w0 + kb * 512;
      const std::uint16_t* b1 = w1 + kb * 512;
      const std::uint16_t* xk = xr + kb * kBlock;
      for (int kp = 0; kp < 16; ++kp) {
        const __m512bh v0 = (__m512bh)_mm512_loadu_si512(b0 + kp * 32);
        const __m512bh v1 = (__m512bh)_mm512_loadu_si512(b1 + kp * 32);
        for (int r = 0; r < 8; ++r) {
          std::int32_t pair;
          std::memcpy(&pair, xk + r * ldx + 2 * kp, 4);
          const __m512bh a = (__m512bh)_mm512_set1_epi32(pair);
          acc0[r] = _mm512_dpbf16_ps(acc0[r], a, v0);
          acc1[r] = _mm512_dpbf16_ps(acc1[r], a, v1);
        }
      }
    }
    for (int r = 0; r < 8; ++r) {
      _mm512_storeu_ps(scratch + (r0 + r) * 32, acc0[r]);
      _mm512_storeu_ps(scratch + (r0 + r) * 32 + 16, acc1[r]);
    }
  }
}

#pragma GCC push_options
#pragma GCC target("avx512f,avx512bw,avx512vl,avx512bf16,avx2,fma")

// Hidden layer epilogue: rows [0, rows) of the scratch block -> bf16 max(y + b, 0) at y (ldy).
void epilogue_hidden(const float* scratch, int rows, const float* bias, std::uint16_t* y,
                     Index ldy) {
  const __m512 b0 = _mm512_loadu_ps(bias), b1 = _mm512_loadu_ps(bias + 16);
  const __m512 zero = _mm512_setzero_ps();
  for (int r = 0; r < rows; ++r) {
    const __m512 v0 = _mm512_max_ps(_mm512_add_ps(_mm512_loadu_ps(scratch + r * 32), b0), zero);
    const __m512 v1 =
        _mm512_max_ps(_mm512_add_ps(_mm512_loadu_ps(scratch + r * 32 + 16), b1), zero);
    // NaN -> 0 at the ReLU (second operand); cvtne2ps: high half from the first argument
    _mm512_storeu_si512(y + r * ldy, (__m512i)_mm512_cvtne2ps_pbh(v1, v0));
  }
}

// Last layer epilogue: max-pool max(y + b, 0) of `rows` rows into their output rows at col, the
// first `left` (<= 32) columns; rows of one centre are consecutive, pooled in registers.
void epilogue_pool(const float* scratch, int rows, const float* bias, float* const* orow,
                   Index col, int left) {
  const __mmask16 m0 = detail::mask16(left), m1 = detail::mask16(left - 16);
  const __m512 b0 = _mm512_loadu_ps(bias), b1 = _mm512_loadu_ps(bias + 16);
  const __m512 zero = _mm512_setzero_ps();
  float* cur = nullptr;
  __m512 run0 = zero, run1 = zero;
  for (int r = 0; r < rows; ++r) {
    const __m512 v0 = _mm512_max_ps(_mm512_add_ps(_mm512_loadu_ps(scratch + r * 32), b0), zero);
    const __m512 v1 =
        _mm512_max_ps(_mm512_add_ps(_mm512_loadu_ps(scratch + r * 32 + 16), b1), zero);
    if (orow[r] == cur) {
      run0 = _mm512_max_ps(run0, v0);
      run1 = _mm512_max_ps(run1, v1);
      continue;
    }
    if (cur != nullptr) {
      detail::max_into16(cur + col, m0, run0);
      detail::max_into16(cur + col + 16, m1, run1);
    }
    cur = orow[r];
    run0 = v0;
    run1 = v1;
  }
  if (cur != nullptr) {
    detail::max_into16(cur + col, m0, run0);
    detail::max_into16(cur + col + 16, m1, run1);
  }
}

// Last layer epilogue of the dense form: y + b (ReLU'd when `relu`) of `rows` rows stored at
// their output rows' column col, the first `left` (<= 32) columns.
void epilogue_store(const float* scratch, int rows, const float* bias, float* const* orow,
                    Index col, int left, bool relu) {
  const __mmask16 m0 = detail::mask16(left), m1 = detail::mask16(left - 16);
  const __m512 b0 = _mm512_loadu_ps(bias), b1 = _mm512_loadu_ps(bias + 16);
  const __m512 zero = _mm512_setzero_ps();
  for (int r = 0; r < rows; ++r) {
    __m512 v0 = _mm512_add_ps(_mm512_loadu_ps(scratch + r * 32), b0);
    __m512 v1 = _mm512_add_ps(_mm512_loadu_ps(scratch + r * 32 + 16), b1);
    if (relu) {
      v0 = _mm512_max_ps(v0, zero);
      v1 = _mm512_max_ps(v1, zero);
    }
    _mm512_mask_storeu_ps(orow[r] + col, m0, v0);
    _mm512_mask_storeu_ps(orow[r] + col + 16, m1, v1);
  }
}

// The fp32 prefix of layer 0 added to the block's float32 sums: scratch[r][c] += Σ_k xf[r][k] *
// wf[k][c] for the block's 32 columns (wf at the block's first column, row stride ldw), FMAs in k
// order after the bf16 sum.
void prefix_add(float* scratch, int rows, const float* xf, Index k32, const float* wf, Index ldw) {
  for (int r = 0; r < rows; ++r) {
    __m512 a0 = _mm512_loadu_ps(scratch + r * 32), a1 = _mm512_loadu_ps(scratch + r * 32 + 16);
    for (Index k = 0; k < k32; ++k) {
      const __m512 xb = _mm512_set1_ps(xf[r * k32 + k]);
      a0 = _mm512_fmadd_ps(xb, _mm512_loadu_ps(wf + k * ldw), a0);
      a1 = _mm512_fmadd_ps(xb, _mm512_loadu_ps(wf + k * ldw + 16), a1);
    }
    _mm512_storeu_ps(scratch + r * 32, a0);
    _mm512_storeu_ps(scratch + r * 32 + 16, a1);
  }
}

// One dense row: bf16(x), c0 channels (no ReLU: the dense form's input may be negative).
void convert16_avx512(const float* x, Index c0, std::uint16_t* row) {
  for (Index c = 0; c < c0; c += 16) {
    const Index left = std::min<Index>(16, c0 - c);
    const __mmask16 mk = detail::mask16(left);
    _mm256_mask_storeu_epi16(row + c, mk, (__m256i)_mm512_cvtneps_pbh(_mm512_maskz_loadu_ps(mk, x + c)));
  }
}

// Gather one centre's rows: bf16(max(p - ct, 0)), c0 channels of each row (the padding stays 0).
void gather16_avx512(const float* pt, const float* ct, Index c0, Index ld, const Index* idx,
                     Index cnt, std::uint16_t* x) {
  const __m512 zero = _mm512_setzero_ps();
  for (Index r = 0; r < cnt; ++r) {
    if (r + 4 < cnt) __builtin_prefetch(pt + idx[r + 4] * c0);
    const float* p = pt + idx[r] * c0;
    std::uint16_t* row = x + r * ld;
    for (Index c = 0; c < c0; c += 16) {
      const Index left = std::min<Index>(16, c0 - c);
      const __mmask16 mk = detail::mask16(left);
      const __m512 v = _mm512_max_ps(
          _mm512_sub_ps(_mm512_maskz_loadu_ps(mk, p + c), _mm512_maskz_loadu_ps(mk, ct + c)),
          zero);
      _mm256_mask_storeu_epi16(row + c, mk, (__m256i)_mm512_cvtneps_pbh(v));
    }
  }
}

#pragma GCC pop_options
#endif  // DET6D_MLP16_AMX

// The kernel of this process: the tile unit where the kernel lets us use it, else AVX512-BF16,
// else the portable loop (DET6D_ISA below AVX-512 rules out both vector ones).
enum class Path { kPortable, kAvx512, kAmx };

Path bf16_path() {
#ifdef DET6D_MLP16_AMX
  if (amx_permitted()) return Path::kAmx;
  if (cpu_has_avx512_bf16()) return Path::kAvx512;
#endif
  return Path::kPortable;
}

}  // namespace

const char* mlp_bf16_path() {
  switch (bf16_path()) {
    case Path::kAmx:
      return "amx-bf16";
    case Path::kAvx512:
      return "avx512-bf16";
    default:
      return "portable";
  }
}

struct PackedMlpBf16::Impl {
  Index c0 = 0, kpad0 = 0, c_last = 0, max_npad = kBlock;
  Index k32 = 0;            // fp32 prefix: layer 0's first k32 input channels stay float32
  AlignedBuffer<float> wf;  // (k32, npad of layer 0) their weights, zero padded
  std::vector<PackedLayer16> layers;
};

PackedMlpBf16::PackedMlpBf16(Index c0, const DenseLayer* layers, int num_layers, Index fp32_prefix)
    : impl_(new Impl) {
  DET6D_CHECK(c0 >= 1, "c0: expected >= 1 input channels, got ", c0);
  DET6D_CHECK(num_layers >= 1, "layers: the bf16 op expects >= 1 layer after the hoisted one, got ",
              num_layers);
  DET6D_CHECK(fp32_prefix >= 0 && fp32_prefix < c0, "fp32_prefix: expected 0 <= k < ", c0,
              " (the input width), got ", fp32_prefix);
  impl_->c0 = c0;
  impl_->k32 = fp32_prefix;
  impl_->kpad0 = round_up(c0 - fp32_prefix, kBlock);
  impl_->c_last = detail::check_layer_chain(c0, layers, num_layers);
  for (int l = 0; l < num_layers; ++l) {
    DenseLayer rest = layers[l];
    if (l == 0) {  // the bf16 rows of layer 0: those after the prefix
      rest.wt += fp32_prefix * rest.cout;
      rest.cin -= fp32_prefix;
    }
    impl_->layers.push_back(pack16(rest));
    impl_->max_npad = std::max(impl_->max_npad, impl_->layers.back().npad);
  }
  const Index npad = impl_->layers[0].npad;
  impl_->wf.reset(std::max<Index>(1, fp32_prefix * npad), true);
  for (Index k = 0; k < fp32_prefix; ++k) {
    for (Index c = 0; c < layers[0].cout; ++c) impl_->wf[k * npad + c] = layers[0].wt[k * layers[0].cout + c];
  }
}

PackedMlpBf16::~PackedMlpBf16() = default;
PackedMlpBf16::PackedMlpBf16(PackedMlpBf16&&) noexcept = default;
PackedMlpBf16& PackedMlpBf16::operator=(PackedMlpBf16&&) noexcept = default;
Index PackedMlpBf16::in_width() const { return impl_->c0; }
Index PackedMlpBf16::fp32_prefix() const { return impl_->k32; }
Index PackedMlpBf16::out_width() const { return impl_->c_last; }
int PackedMlpBf16::num_layers() const { return static_cast<int>(impl_->layers.size()); }

namespace {

struct Bf16Worker {
  detail::GroupInputs in;
  Index c0, kpad0, c_last;
  const std::vector<PackedLayer16>* layers;
  Path path = Path::kPortable;
  Index k32 = 0;                // the fp32 prefix (dense form only): its rows' values, its weights
  const float* wf = nullptr;
  AlignedBuffer<float> xf;      // (block rows, k32)
  // the dense form (mlp_dense): one row of `dense_x` per "centre", the last layer stored, not
  // pooled: straight into the output row for one output run, else into the block's row of
  // `stage`, copied to the runs after the block (input row of block row r: dense_row[r])
  const DenseInput* dense_x = nullptr;
  const DenseOutput* dense_out = nullptr;
  bool relu_last = true;
  std::vector<Index> dense_row;
  AlignedBuffer<float> stage;

  void set_dense(const DenseInput* x, const DenseOutput* out, bool relu) {
    dense_x = x;
    dense_out = out;
    relu_last = relu;
    dense_row.resize(orow.size());
    if (out->nouts > 1) stage.reset(static_cast<Index>(orow.size()) * c_last);
  }

  // After a dense block: its staged rows to the output runs.
  void store_staged(Index rows) {
    if (dense_x == nullptr || dense_out->nouts == 1) return;
    for (Index r = 0; r < rows; ++r) {
      detail::store_dense_row(*dense_out, dense_row[static_cast<size_t>(r)],
                              stage.data() + r * c_last);
    }
  }
  AlignedBuffer<std::uint16_t> xbuf, hbuf[2];
  AlignedBuffer<float> scratch;
  std::vector<float*> orow;

  Index add(Index i, Index rows) {
    if (dense_x != nullptr) return add_dense(i, rows);
    float* o = in.out + i * c_last;
    std::fill(o, o + c_last, 0.f);
    const Index c = in.counts[i];
    const float* ct = in.center_terms + i * c0;
    const Index* idx = in.indices + i * in.k;
    std::uint16_t* x = xbuf.data() + rows * kpad0;
#ifdef DET6D_MLP16_AMX
    if (path != Path::kPortable) {
      gather16_avx512(in.point_terms, ct, c0, kpad0, idx, c, x);
    } else
#endif
    {
      for (Index r = 0; r < c; ++r) {
        const float* p = in.point_terms + idx[r] * c0;
        for (Index q = 0; q < c0; ++q) {
          const float v = p[q] - ct[q];
          x[r * kpad0 + q] = to_bf16(v > 0.f ? v : 0.f);  // NaN -> 0
        }
      }
    }
    for (Index r = 0; r < c; ++r) orow[static_cast<size_t>(rows + r)] = o;
    return c;
  }

  Index add_dense(Index i, Index rows) {
    std::uint16_t* x = xbuf.data() + rows * kpad0;
    float* xp = xf.data() + rows * k32;
    Index col = 0;  // input column of the current part's first value
    for (int q = 0; q < dense_x->nparts; ++q) {
      Index w = dense_x->widths[q];
      const float* xi = dense_x->parts[q] + i * w;
      for (; col < k32 && w > 0; ++col, --w) *xp++ = *xi++;  // the fp32 prefix, as it is
      col += w;
#ifdef DET6D_MLP16_AMX
      if (path != Path::kPortable) {
        convert16_avx512(xi, w, x);
      } else
#endif
      {
        for (Index c = 0; c < w; ++c) x[c] = to_bf16(xi[c]);
      }
      x += w;
    }
    dense_row[static_cast<size_t>(rows)] = i;
    orow[static_cast<size_t>(rows)] = dense_out->nouts == 1 ? dense_out->outs[0] + i * c_last
                                                            : stage.data() + rows * c_last;
    return 1;
  }

  void flush(Index rows) {
#ifdef DET6D_MLP16_AMX
    if (path != Path::kPortable) {
      flush_blocks(rows);
    } else
#endif
    {
      flush_portable(rows);
    }
    store_staged(rows);
  }

#ifdef DET6D_MLP16_AMX
  // Every layer in 32 x 32 blocks, on the tile unit or by VDPBF16PS, with the AVX-512 epilogues.
  void flush_blocks(Index rows) {
    const std::vector<PackedLayer16>& layers = *this->layers;
    const bool amx = path == Path::kAmx;
    if (amx) load_tile_config();
    const std::uint16_t* x = xbuf.data();
    Index ldx = kpad0;
    const Index blocks = round_up(rows, kBlock);
    for (size_t l = 0; l < layers.size(); ++l) {
      const PackedLayer16& p = layers[l];
      const bool last = l + 1 == layers.size();
      std::uint16_t* hout = hbuf[l & 1].data();
      const Index kblocks = p.kpad / kBlock;
      for (Index r0 = 0; r0 < blocks; r0 += kBlock) {
        const int rt = static_cast<int>(std::min<Index>(kBlock, rows - r0));
        for (Index n0 = 0; n0 < p.npad; n0 += kBlock) {
          const std::uint16_t* w0 = p.w.data() + (n0 / 16) * kblocks * 512;
          if (amx) {
            block_amx(x + r0 * ldx, ldx, w0, w0 + kblocks * 512, kblocks, scratch.data());
          } else {
            block_avx512(x + r0 * ldx, ldx, w0, w0 + kblocks * 512, kblocks, rt, scratch.data());
          }
          if (l == 0 && k32 > 0) prefix_add(scratch.data(), rt, xf.data() + r0 * k32, k32,
                                            wf + n0, p.npad);
          if (last) {
            const int left = static_cast<int>(std::min<Index>(kBlock, p.cout - n0));
            if (left > 0 && dense_x != nullptr) {
              epilogue_store(scratch.data(), rt, p.bias.data() + n0, orow.data() + r0, n0, left,
                             relu_last);
            } else if (left > 0) {
              epilogue_pool(scratch.data(), rt, p.bias.data() + n0, orow.data() + r0, n0, left);
            }
          } else {
            epilogue_hidden(scratch.data(), rt, p.bias.data() + n0, hout + r0 * p.npad + n0,
                            p.npad);
          }
        }
      }
      x = hout;
      ldx = p.npad;
    }
    if (amx) release_tiles();
  }
#endif

  // The same products summed in k order, one row and column at a time.
  void flush_portable(Index rows) {
    const std::vector<PackedLayer16>& layers = *this->layers;
    const std::uint16_t* x = xbuf.data();
    Index ldx = kpad0;
    for (size_t l = 0; l < layers.size(); ++l) {
      const PackedLayer16& p = layers[l];
      const bool last = l + 1 == layers.size();
      std::uint16_t* hout = hbuf[l & 1].data();
      for (Index r = 0; r < rows; ++r) {
        const std::uint16_t* xr = x + r * ldx;
        for (Index c = 0; c < p.cout; ++c) {
          float acc = 0.f;
          for (Index k = 0; k < p.cin; ++k) {
            acc += from_bf16(xr[k]) * from_bf16(p.wq[static_cast<size_t>(k * p.cout + c)]);
          }
          if (l == 0) {  // the fp32 prefix, after the bf16 sum (the AMX path's order)
            for (Index k = 0; k < k32; ++k) acc = std::fma(xf[r * k32 + k], wf[k * p.npad + c], acc);
          }
          const float y = acc + p.bias[c];
          const float ry = y > 0.f ? y : 0.f;  // NaN -> 0
          if (last && dense_x != nullptr) {
            orow[static_cast<size_t>(r)][c] = relu_last ? ry : y;
          } else if (last) {
            float& o = orow[static_cast<size_t>(r)][c];
            o = ry > o ? ry : o;
          } else {
            hout[r * p.npad + c] = to_bf16(ry);
          }
        }
      }
      x = hout;
      ldx = p.npad;
    }
  }
};

// Workers of either form (built in the calling thread: one malloc arena for their blocks). A
// template so that the private PackedMlpBf16::Impl is never named outside its friends.
template <class PackedImpl>
std::vector<Bf16Worker> make_workers(const PackedImpl& im, const detail::CentreBlocks& plan,
                                     const detail::GroupInputs& in) {
  // a block holds up to kTargetRows - 1 + k rows; the AMX steps read it in 32-row blocks
  const Index cap = round_up(kTargetRows + in.k, kBlock);
  std::vector<Bf16Worker> workers(static_cast<size_t>(plan.workers));
  for (auto& w : workers) {
    w.in = in;
    w.c0 = im.c0;
    w.kpad0 = im.kpad0;
    w.c_last = im.c_last;
    w.layers = &im.layers;
    w.path = bf16_path();
    // zeroed: the channel padding and the rows past a block's end are read by the tiles (their
    // results are never used, but they must not be NaN-producing garbage either)
    w.xbuf.reset(cap * im.kpad0, true);
    w.k32 = im.k32;
    w.wf = im.wf.data();
    w.xf.reset(std::max<Index>(1, cap * im.k32), true);
    w.hbuf[0].reset(cap * im.max_npad, true);
    w.hbuf[1].reset(cap * im.max_npad, true);
    w.scratch.reset(kBlock * kBlock);
    w.orow.resize(static_cast<size_t>(cap));
  }
  return workers;
}

}  // namespace

void mlp_max_hoisted(const float* point_terms, Index n, const float* center_terms, Index m,
                     const Index* indices, const Index* counts, Index k, const PackedMlpBf16& mlp,
                     float* out) {
  DET6D_CHECK(mlp.impl_->k32 == 0, "mlp: an fp32 prefix (", mlp.impl_->k32,
              " channels) is for the dense form only; mlp_max_hoisted takes none");
  detail::run_hoisted_form(point_terms, n, center_terms, m, indices, counts, k, kTargetRows, out,
                           [&](const detail::CentreBlocks& plan, const detail::GroupInputs& in) {
                             return make_workers(*mlp.impl_, plan, in);
                           });
}

void mlp_dense(const DenseInput& x, const PackedMlpBf16& mlp, bool relu_last,
               const DenseOutput& out) {
  detail::run_dense_form(x, mlp.in_width(), mlp.out_width(), kTargetRows, relu_last, out,
                         [&](const detail::CentreBlocks& plan, const detail::GroupInputs& in) {
                           return make_workers(*mlp.impl_, plan, in);
                         });
}

}  // namespace det6d
