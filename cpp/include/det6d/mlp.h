// det6d/mlp.h — fused per-neighbour MLP + max pool of one SA scale (DESIGN §7.1-§7.3).
//
// One cloud (no batch axis). Shapes (row-major, float32 unless noted):
//   point_terms   (N, C0)   hoisted first layer of every source point: W_x p + W_f f + b
//   center_terms  (M, C0)   hoisted first layer of every centre: W_x c
//   indices       (M, K)    int64 neighbour indices into the N points (ball_query layout)
//   counts        (M,)      int64 real hits of each group, 0..K; slots >= counts[m] are ignored
//   layers        L >= 0 dense layers: wt (C_{l-1}, C_l) = W_lᵀ, bias (C_l,)
//   out           (M, C_L)  max pool of the last layer's outputs (C_L = C0 when L = 0)
//
// Semantics: for the group of centre m, every real hit j = indices[m, r], r < counts[m], gives the
// row x = relu(point_terms[j] - center_terms[m]); then x = relu(x · wt_l + bias_l) for every layer
// l; out[m] is the element-wise max of the rows, 0 for an empty group (the official count mask).
// This equals group_ragged_hoisted → ReLU → Gemm+ReLU chain → segment_max up to float summation
// order: each output is bias + Σ_k x_k w_k accumulated in k order with fused multiply-adds (the
// scalar fallback uses std::fma, so every ISA path gives the same bits and results do not depend on
// the thread count or on how centres are batched). No (T, C) intermediate leaves the cache: rows of
// a few centres are gathered into a thread-local block, pushed through all layers, and max-pooled
// in the last layer's epilogue.
//
// ISA: an AVX-512 kernel (6 rows x 64 columns register tile, packed weights) is chosen at run time
// when the CPU has AVX-512F, else an AVX2 + FMA kernel (6 rows x 16 columns), else a portable
// scalar loop, following cpu_isa() (det6d/cpu.h; DET6D_ISA caps it); all three give the same bits.
// mlp_max_has_fast_path() reports whether a vectorised kernel runs. Why hand-written, not an Eigen
// product: Eigen's GEMM (AVX2 + FMA) then bias, ReLU and the max pool runs the head's widest layer
// (12288 rows, 512 -> 1024) at 46-50 GFLOP/s on one core of the 2-core EPYC, this fused op at 62-80
// (gather included; benchmarks/README.md, "Design measurements"), and Eigen's separate passes would
// also write the (T, C) rows out of cache.
//
// Threading: parallel_for workers take centres dynamically (one atomic counter), so uneven group
// sizes balance; outputs are disjoint per centre. Re-entrant, no global state besides the one-time
// ISA choice.
//
// Preconditions (std::invalid_argument otherwise): used indices in [0, N); 0 <= counts <= K;
// layer widths chain (wt_0 has C0 rows, wt_l has C_{l-1} rows); bias_l has C_l entries.
#pragma once

#include <cstdint>
#include <memory>

#include "det6d/common.h"

namespace det6d {

// The input rows of the dense form: m rows of parts[0..nparts) side by side, part p (m, widths[p])
// row-major, the widths summing to the MLP's input width.
struct DenseInput {
  const float* const* parts;
  const Index* widths;
  int nparts;
  Index m;
};

// The outputs of the dense form: the last layer's C_L columns as consecutive runs of widths[s]
// columns (>= 1 each, summing to C_L), run s written to outs[s] as (M, widths[s]) row-major. One
// run is the plain (M, C_L) output; several give the hoisted terms of every scale of a layer from
// one call, each scale's its own array (one call reads the rows once and starts the threads once).
struct DenseOutput {
  float* const* outs;
  const Index* widths;
  int nouts;
};

struct DenseLayer {
  const float* wt;    // (cin, cout) row-major
  const float* bias;  // (cout,)
  Index cin;
  Index cout;
};

// The layers packed once for the kernel (64-column panels, 64-byte aligned, zero padded), so a
// caller that runs the same MLP on every frame does not re-pack ~3 MB of head weights per call
// (0.6 ms). Immutable after construction: one instance may be used by several threads at once.
class PackedMlp {
 public:
  PackedMlp(Index c0, const DenseLayer* layers, int num_layers);  // copies the weights
  ~PackedMlp();
  PackedMlp(PackedMlp&&) noexcept;
  PackedMlp& operator=(PackedMlp&&) noexcept;
  PackedMlp(const PackedMlp&) = delete;
  PackedMlp& operator=(const PackedMlp&) = delete;
  Index in_width() const;   // C0
  Index out_width() const;  // C_L
  int num_layers() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
  friend void mlp_max_hoisted(const float*, Index, const float*, Index,
                              const Index*, const Index*, Index,
                              const PackedMlp&, float*);
  friend void mlp_dense(const DenseInput&, const PackedMlp&, bool, const DenseOutput&);
};

void mlp_max_hoisted(const float* point_terms, Index n, const float* center_terms,
                     Index m, const Index* indices, const Index* counts,
                     Index k, const PackedMlp& mlp, float* out);

// The dense form, for the per-centre layers after the pool (aggregation, confidence, vote, the
// next layer's hoisted terms, the head's shared / cls / reg layers): out (M, C_L, split into the
// runs of `out`) = the packed
// layers applied to the rows x (M, c0) = [part_0 | part_1 | ...] (the parts side by side, read in
// place: the pooled scales, or xyz and the features, need no concatenated copy) as they are (no gather, no input ReLU: these inputs may be
// negative, e.g. xyz), every hidden layer ReLU'd, the last one only when relu_last; no pooling.
// The same kernels and summation order as the fused op (the fp32 form: bit-identical across ISA
// paths and thread counts); threads take blocks of rows. Requires >= 1 layer.
void mlp_dense(const DenseInput& x, const PackedMlp& mlp, bool relu_last,
               const DenseOutput& out);

// Convenience form: packs `layers` for this one call.
void mlp_max_hoisted(const float* point_terms, Index n, const float* center_terms,
                     Index m, Index c0, const Index* indices,
                     const Index* counts, Index k, const DenseLayer* layers,
                     int num_layers, float* out);

// ---- int8 mode (the reduced-precision fast path) ------------------------------------------------
//
// The same op on quantised rows: activations u7 (0..kInt8ActMax) with one scale per layer input
// (calibrated on scans: the caller passes them), weights s7 (-kInt8WeightMax..kInt8WeightMax) with
// one scale per output column, products summed exactly in int32. Every value is defined in float32
// and int32, so a numpy emulation reproduces it bit for bit:
//   gather   x = max(point_terms[j] - center_terms[m], 0); q0 = rint(min(x * inv_0, 127))
//   weights  sw[c] = max_k |wt[k, c]| / 64 (1 for an all-zero column);
//            wq = clip(rint(wt / sw[c]), -64, 64); mult_l[c] = s_l * sw[c]; inv_l = 1 / s_l
//   layer l  acc = Σ_k q[k] wq[k, c] (int32, exact); y = float(acc) * mult_l[c] + bias_l[c]
//            (a product, then a sum: no FMA); hidden: q = rint(min(max(y, 0) * inv_{l+1}, 127));
//            last: out[m] = max over the group's rows of max(y, 0) (fp32), 0 for an empty group.
// rint rounds half to even; a NaN row value becomes 0 at its ReLU. The ranges are what makes the
// AVX2 kernel exact: it multiplies u8 x s8 pairs into int16 (vpmaddubsw), adds two such int16
// pair sums, then widens to int32 (vpmaddwd) — four products per int16 lane, and 4 * 127 * 64 =
// 32512 < 32767, so nothing saturates and the int32 sums are the exact dot products whatever the
// order. That int16 stage is why 7 bits and not 8: it halves the widening instructions against a
// u8 x s7 scheme (2.0x the FMA rate in a register-only loop on the Zen 3 EPYC, against 1.3x;
// benchmarks/README.md, "Design measurements"). Where codes are small the kernel keeps adding
// those int16 sums over a run of octets and widens once per run: a 64-input block where each
// int16 lane's inputs in it (half the block's) sum to <= 511 codes in every row of a register
// tile (so |sum| <= 64 * 511), else each 32-input half block that passes the same check, else
// octet by octet (checked per row, block and half) — the same exact int32 sums (mlp_int8.cpp,
// "short form"). Where AVX512-VNNI runs (DET6D_ISA allowing
// AVX-512), vpdpbusd sums four u8 x s8 products straight into int32 — exact for any 8-bit range —
// on 16 columns per instruction; same sums, same epilogue, same bits as the AVX2 kernel. On AVX2
// CPUs with AVX-VNNI (Intel Alder Lake / N100 / Sierra Forest class; det6d/cpu.h), the AVX2 kernel
// forms its sums with the VEX vpdpbusd on 8 columns instead (two instructions per 64 products, no
// code bound): the same sums again.
constexpr int kInt8ActMax = 127;
constexpr int kInt8WeightMax = 64;

class PackedMlpInt8 {
 public:
  // act_scales: num_layers positive finite scales, s_l of the input of layer l (row values
  // x ≈ s_l * q). Requires num_layers >= 1. fp32_prefix (the dense form of a one-layer MLP only):
  // the first k input channels and their weights stay float32 — after y = float(acc) * mult +
  // bias over the quantised channels, y += x_k * w_k for k = 0 .. k-1 in order (a product, then a
  // sum), then the ReLU if relu_last. For [xyz, features] rows (hoisted terms: the gather later
  // subtracts a centre's W_x·c from them, which 7 bits of xyz would not survive); s_0 and layer
  // 0's quantised weights (weights(0)) are those of the other channels.
  PackedMlpInt8(Index c0, const DenseLayer* layers, int num_layers, const float* act_scales,
                Index fp32_prefix = 0);
  ~PackedMlpInt8();
  PackedMlpInt8(PackedMlpInt8&&) noexcept;
  PackedMlpInt8& operator=(PackedMlpInt8&&) noexcept;
  PackedMlpInt8(const PackedMlpInt8&) = delete;
  PackedMlpInt8& operator=(const PackedMlpInt8&) = delete;
  Index in_width() const;
  Index out_width() const;
  int num_layers() const;
  float act_scale(int l) const;
  Index fp32_prefix() const;
  Index layer_width(int l) const;  // C_l, the output width of layer l
  // The quantised weights of layer l, (cin, cout) row-major, and their column scales sw (cout,).
  void weights(int l, std::int8_t* wq, float* sw) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
  friend void mlp_max_hoisted(const float*, Index, const float*, Index,
                              const Index*, const Index*, Index,
                              const PackedMlpInt8&, float*);
  friend void mlp_dense(const DenseInput&, const PackedMlpInt8&, bool, const DenseOutput&);
};

void mlp_max_hoisted(const float* point_terms, Index n, const float* center_terms,
                     Index m, const Index* indices, const Index* counts,
                     Index k, const PackedMlpInt8& mlp, float* out);

// The dense form (above) in the int8 mode, for layers on non-negative rows (pooled features and
// the ReLU'd layers after them): each row is quantised as the fused op quantises its rows, so a
// negative input counts as 0 (the fused op's relu(p - c)) — it is the fused op on one-row groups.
// The last layer: with relu_last and no fp32 prefix, max(y, 0) (the pool into a zeroed row);
// else y stored as it is, the prefix's products added (PackedMlpInt8), and the ReLU applied only
// when relu_last. The prefix is the first k32 channels of the parts side by side (it may end
// inside a part).
void mlp_dense(const DenseInput& x, const PackedMlpInt8& mlp, bool relu_last,
               const DenseOutput& out);

// "avx512-vnni", "avx-vnni", "avx2" or "portable": the int8 kernel this process runs (cpu_isa()
// and the CPU's AVX512-VNNI / BW / VL or AVX-VNNI, capped by DET6D_ISA).
const char* mlp_int8_path();

// ---- bf16 mode (AMX) ----------------------------------------------------------------------------
//
// The same op with bf16 operands: every row value (the gather's max(point_terms[j] -
// center_terms[m], 0) and each hidden layer's max(y, 0)) and every weight rounded to bfloat16
// (round to nearest even), products exact in float32 and summed in float32, then y = sum +
// bias[c] in float32; the last layer max-pools max(y, 0) in float32 as the fp32 op does. No
// calibration: bf16 keeps float32's range. On CPUs with AMX-BF16 (and AVX512-BF16 for the
// epilogue's conversions; DET6D_ISA allowing AVX-512) the products run on the tile unit
// (TDPBF16PS, 32 rows x 32 columns per step); on CPUs with AVX512-BF16 but no tile unit (AMD Zen
// 4 / 5) on VDPBF16PS over the same blocks; elsewhere a portable loop sums the same products in
// k order. The paths round the float32 sums in different orders (not bit-identical; each is
// deterministic for a given CPU kind), tests bound them against a float64 emulation.
class PackedMlpBf16 {
 public:
  // fp32_prefix (the dense form only): layer 0's first k input channels and their weights stay
  // float32 — their products are added in float32 to the bf16 sum, before the bias. For inputs
  // like [xyz, features] whose xyz part must not lose bf16's low bits (hoisted terms: the gather
  // later subtracts a centre's W_x·c from them).
  PackedMlpBf16(Index c0, const DenseLayer* layers, int num_layers, Index fp32_prefix = 0);
  ~PackedMlpBf16();
  PackedMlpBf16(PackedMlpBf16&&) noexcept;
  PackedMlpBf16& operator=(PackedMlpBf16&&) noexcept;
  PackedMlpBf16(const PackedMlpBf16&) = delete;
  PackedMlpBf16& operator=(const PackedMlpBf16&) = delete;
  Index in_width() const;
  Index out_width() const;
  int num_layers() const;
  Index fp32_prefix() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
  friend void mlp_max_hoisted(const float*, Index, const float*, Index,
                              const Index*, const Index*, Index,
                              const PackedMlpBf16&, float*);
  friend void mlp_dense(const DenseInput&, const PackedMlpBf16&, bool, const DenseOutput&);
};

void mlp_max_hoisted(const float* point_terms, Index n, const float* center_terms,
                     Index m, const Index* indices, const Index* counts,
                     Index k, const PackedMlpBf16& mlp, float* out);


// "amx-bf16", "avx512-bf16" or "portable": the bf16 kernel this process runs (AMX-TILE + AMX-BF16
// + AVX512-BF16 / BW / VL with the kernel's permission to use the tile registers granted; else
// AVX512-BF16 / BW / VL; both need cpu_isa() AVX-512, which DET6D_ISA caps).
const char* mlp_bf16_path();

// The dense form (above) with bf16 operands, the arithmetic of the bf16 mode.
void mlp_dense(const DenseInput& x, const PackedMlpBf16& mlp, bool relu_last,
               const DenseOutput& out);

// Per-centre hoisted terms of a first layer: out (M, C)[m, c] = (x_m * wx[0, c] + y_m * wx[1, c])
// + z_m * wx[2, c], each product and sum rounded to float32 in that order (the build uses
// -ffp-contract=off), i.e. bit for bit numpy's (x * w0 + y * w1) + z * w2. xyz (M, 3), wx (3, C)
// = W_xᵀ. Single-threaded (M x C is small; the runtime calls it for the sampled centres only).
void center_terms(const float* xyz, Index m, const float* wx, Index c, float* out);

// True when a vectorised (AVX-512 or AVX2) kernel is used on this CPU.
bool mlp_max_has_fast_path();

}  // namespace det6d
