// Register-only multiply-add rates of the instruction sequences behind the MLP kernels, one core.
// Built and run by bench_isa_rates.py (which documents the use); standalone:
//   c++ -O3 -std=c++17 benchmarks/isa_rates.cpp -o /tmp/isa_rates && /tmp/isa_rates [rounds]
//
// Each kernel keeps its accumulators in registers, with enough independent chains to hide the
// latency, and reads inputs that an empty asm statement marks as changed before every use: the
// compiler can then neither hoist nor merge the multiplies (without that barrier GCC 12 folded
// the int8 rows of one iteration into one and "measured" 320 GMAC/s). The kernels run
// alternated, `rounds` times, so that a host whose speed drifts affects all of them alike; the
// driver reports medians and ratios to the FMA rate of the same round. Output: one JSON object per
// line, {"kernel": ..., "round": r, "gmacs": ...}; kernels the CPU lacks are skipped.
#include <immintrin.h>

#include <chrono>
#include <cstdio>
#include <cstdlib>

namespace {

using Clock = std::chrono::steady_clock;

// GMAC/s of `iters` iterations of `macs` products each that took from t0 to now
double gmacs(Clock::time_point t0, long iters, double macs) {
  const double dt = std::chrono::duration<double>(Clock::now() - t0).count();
  return iters * macs / dt / 1e9;
}

// the accumulators reach memory once, so the loop's results stay live
volatile int g_sink;

__attribute__((target("avx2,fma"))) double fma_ymm(long iters) {
  __m256 acc[12];
  for (int i = 0; i < 12; ++i) acc[i] = _mm256_set1_ps(static_cast<float>(i));
  __m256 a = _mm256_set1_ps(1.0001f), b = _mm256_set1_ps(0.9999f);
  const auto t0 = Clock::now();
  for (long i = 0; i < iters; ++i) {
    for (int r = 0; r < 12; ++r) acc[r] = _mm256_fmadd_ps(a, b, acc[r]);
    __asm__ volatile("" : "+x"(a), "+x"(b));
  }
  const double r = gmacs(t0, iters, 12 * 8);
  float s = 0;
  for (int i = 0; i < 12; ++i) s += _mm256_cvtss_f32(acc[i]);
  g_sink = static_cast<int>(s);
  return r;
}

// The AVX2 int8 kernel's step (cpp/src/mlp_int8.cpp, tile8_avx2): two vpmaddubsw pair sums added
// in int16, widened by one vpmaddwd, accumulated by vpaddd — 64 products per accumulator step.
__attribute__((target("avx2"))) double int8_avx2(long iters) {
  __m256i acc[6];
  for (int i = 0; i < 6; ++i) acc[i] = _mm256_set1_epi32(i);
  __m256i w0 = _mm256_set1_epi8(3), w1 = _mm256_set1_epi8(5);
  __m256i b0 = _mm256_set1_epi8(7), b1 = _mm256_set1_epi8(9);
  const __m256i ones = _mm256_set1_epi16(1);
  const auto t0 = Clock::now();
  for (long i = 0; i < iters; ++i) {
    for (int r = 0; r < 6; ++r) {
      __asm__ volatile("" : "+x"(b0), "+x"(b1));
      const __m256i s =
          _mm256_add_epi16(_mm256_maddubs_epi16(b0, w0), _mm256_maddubs_epi16(b1, w1));
      acc[r] = _mm256_add_epi32(acc[r], _mm256_madd_epi16(s, ones));
    }
    __asm__ volatile("" : "+x"(w0), "+x"(w1));
  }
  const double r = gmacs(t0, iters, 6 * 64);
  int s = 0;
  for (int i = 0; i < 6; ++i) s += _mm256_extract_epi32(acc[i], 0);
  g_sink = s;
  return r;
}

// Its short form (tile8_avx2's sums8_avx2<..., true>, for rows of small codes): the octets' two
// vpmaddubsw pair sums added in int16 into an int16 accumulator for a block of 8 octets, then one
// vpmaddwd + vpaddd — 4.25 instructions per 64 products.
__attribute__((target("avx2"))) double int8_avx2_short(long iters) {
  __m256i acc[4];
  for (int i = 0; i < 4; ++i) acc[i] = _mm256_set1_epi32(i);
  __m256i w0 = _mm256_set1_epi8(3), w1 = _mm256_set1_epi8(5);
  __m256i b0 = _mm256_set1_epi8(7), b1 = _mm256_set1_epi8(9);
  const __m256i ones = _mm256_set1_epi16(1);
  const auto t0 = Clock::now();
  for (long i = 0; i < iters; i += 8) {
    __m256i a16[4];
    for (int r = 0; r < 4; ++r) a16[r] = _mm256_setzero_si256();
    for (int o = 0; o < 8; ++o) {
      for (int r = 0; r < 4; ++r) {
        __asm__ volatile("" : "+x"(b0), "+x"(b1));
        a16[r] = _mm256_add_epi16(
            a16[r], _mm256_add_epi16(_mm256_maddubs_epi16(b0, w0), _mm256_maddubs_epi16(b1, w1)));
        // keeps each row's step in program order: else GCC hoists all 64 vpmaddubsw of a block
        // ahead of their adds and spills them
        __asm__ volatile("" : "+x"(a16[r]));
      }
      __asm__ volatile("" : "+x"(w0), "+x"(w1));
    }
    for (int r = 0; r < 4; ++r) acc[r] = _mm256_add_epi32(acc[r], _mm256_madd_epi16(a16[r], ones));
  }
  const double r = gmacs(t0, iters, 4 * 64);
  int s = 0;
  for (int i = 0; i < 4; ++i) s += _mm256_extract_epi32(acc[i], 0);
  g_sink = s;
  return r;
}

__attribute__((target("avx512f"))) double fma_zmm(long iters) {
  __m512 acc[12];
  for (int i = 0; i < 12; ++i) acc[i] = _mm512_set1_ps(static_cast<float>(i));
  __m512 a = _mm512_set1_ps(1.0001f), b = _mm512_set1_ps(0.9999f);
  const auto t0 = Clock::now();
  for (long i = 0; i < iters; ++i) {
    for (int r = 0; r < 12; ++r) acc[r] = _mm512_fmadd_ps(a, b, acc[r]);
    __asm__ volatile("" : "+v"(a), "+v"(b));
  }
  const double r = gmacs(t0, iters, 12 * 16);
  float s = 0;
  for (int i = 0; i < 12; ++i) s += _mm512_reduce_add_ps(acc[i]);
  g_sink = static_cast<int>(s);
  return r;
}

// The VNNI kernel's step (tile8_vnni): 4 u8 x s8 products into each int32 lane.
__attribute__((target("avx512f,avx512vnni"))) double vpdpbusd_zmm(long iters) {
  __m512i acc[12];
  for (int i = 0; i < 12; ++i) acc[i] = _mm512_set1_epi32(i);
  __m512i w = _mm512_set1_epi8(3), b = _mm512_set1_epi8(7);
  const auto t0 = Clock::now();
  for (long i = 0; i < iters; ++i) {
    for (int r = 0; r < 12; ++r) acc[r] = _mm512_dpbusd_epi32(acc[r], b, w);
    __asm__ volatile("" : "+v"(w), "+v"(b));
  }
  const double r = gmacs(t0, iters, 12 * 64);
  int s = 0;
  for (int i = 0; i < 12; ++i) s += _mm512_reduce_add_epi32(acc[i]);
  g_sink = s;
  return r;
}

// VEX-encoded AVX-VNNI on ymm (CPUs with AVX-VNNI but possibly no AVX-512), the int8 kernel's
// avx-vnni step (mlp_int8.cpp, dpbusd_vex). asm as there: GCC 12.2 compiled the intrinsic in this
// loop with a store of an accumulator per vpdpbusd (it measured 117 GMAC/s on the Zen 5, a store
// rate, not the instruction's).
__attribute__((always_inline, target("avx2"))) inline __m256i dpbusd_vex(__m256i acc, __m256i x,
                                                                 __m256i w) {
  __asm__("%{vex%} vpdpbusd {%[w], %[x], %[acc]|%[acc], %[x], %[w]}"
          : [acc] "+x"(acc)
          : [x] "x"(x), [w] "x"(w));
  return acc;
}

__attribute__((target("avx2"))) double vpdpbusd_ymm_vex(long iters) {
  __m256i acc[12];
  for (int i = 0; i < 12; ++i) acc[i] = _mm256_set1_epi32(i);
  __m256i w = _mm256_set1_epi8(3), b = _mm256_set1_epi8(7);
  const auto t0 = Clock::now();
  for (long i = 0; i < iters; ++i) {
    for (int r = 0; r < 12; ++r) acc[r] = dpbusd_vex(acc[r], b, w);
    __asm__ volatile("" : "+x"(w), "+x"(b));
  }
  const double r = gmacs(t0, iters, 12 * 32);
  int s = 0;
  for (int i = 0; i < 12; ++i) s += _mm256_extract_epi32(acc[i], 0);
  g_sink = s;
  return r;
}

// The bf16 kernel's AVX512-BF16 step (mlp_bf16.cpp): 2 bf16 products into each fp32 lane.
__attribute__((target("avx512f,avx512bf16"))) double vdpbf16ps_zmm(long iters) {
  __m512 acc[12];
  for (int i = 0; i < 12; ++i) acc[i] = _mm512_set1_ps(static_cast<float>(i));
  __m512bh a = (__m512bh)_mm512_set1_epi16(0x3f80), b = (__m512bh)_mm512_set1_epi16(0x3f80);
  const auto t0 = Clock::now();
  for (long i = 0; i < iters; ++i) {
    for (int r = 0; r < 12; ++r) acc[r] = _mm512_dpbf16_ps(acc[r], a, b);
    __asm__ volatile("" : "+v"(a), "+v"(b));
  }
  const double r = gmacs(t0, iters, 12 * 32);
  float s = 0;
  for (int i = 0; i < 12; ++i) s += _mm512_reduce_add_ps(acc[i]);
  g_sink = static_cast<int>(s);
  return r;
}

struct Kernel {
  const char* name;
  bool present;
  double (*fn)(long);
  long iters;
};

}  // namespace

int main(int argc, char** argv) {
  const int rounds = argc > 1 ? std::atoi(argv[1]) : 10;
  if (rounds < 1) {
    std::fprintf(stderr, "rounds: expected an integer >= 1, got '%s'\n", argv[1]);
    return 2;
  }
  __builtin_cpu_init();
  const bool avx2 = __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
  const bool avx512 = __builtin_cpu_supports("avx512f");
  const Kernel kernels[] = {
      {"fma_ymm", avx2, fma_ymm, 40000000},
      {"int8_avx2", avx2, int8_avx2, 20000000},
      {"int8_avx2_short", avx2, int8_avx2_short, 20000000},
      {"vpdpbusd_ymm_vex", avx2 && __builtin_cpu_supports("avxvnni"), vpdpbusd_ymm_vex, 20000000},
      {"fma_zmm", avx512, fma_zmm, 40000000},
      {"vpdpbusd_zmm", avx512 && __builtin_cpu_supports("avx512vnni"), vpdpbusd_zmm, 20000000},
      {"vdpbf16ps_zmm", avx512 && __builtin_cpu_supports("avx512bf16"), vdpbf16ps_zmm, 20000000},
  };
  for (int r = 0; r < rounds; ++r) {
    for (const Kernel& k : kernels) {
      if (!k.present) continue;
      std::printf("{\"kernel\": \"%s\", \"round\": %d, \"gmacs\": %.3f}\n", k.name, r, k.fn(k.iters));
      std::fflush(stdout);
    }
  }
  return 0;
}
