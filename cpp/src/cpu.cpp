// cpu.cpp — the CPU probe behind det6d/cpu.h.
#include "det6d/cpu.h"

#include <cstdlib>
#include <cstring>

#if (defined(__x86_64__) || defined(__i386__)) && (defined(__GNUC__) || defined(__clang__))
#define DET6D_CPU_X86 1
#include <cpuid.h>
#endif

namespace det6d {

namespace {

// Whether DET6D_ISA says `name`. DET6D_ISA=avx2 means the plain AVX2 code (an AVX2-only CPU's,
// e.g. AMD Zen 2 / 3), so it turns AVX-VNNI off too; DET6D_ISA=avx2-vnni keeps it.
bool cap_is(const char* name) {
  const char* cap = std::getenv("DET6D_ISA");
  return cap != nullptr && std::strcmp(cap, name) == 0;
}

Isa probe() {
  Isa best = Isa::kPortable;
#if (defined(__x86_64__) || defined(__i386__)) && (defined(__GNUC__) || defined(__clang__))
  __builtin_cpu_init();
  if (__builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma") &&
      __builtin_cpu_supports("popcnt"))
    best = Isa::kAvx2;
  if (best == Isa::kAvx2 && __builtin_cpu_supports("avx512f")) best = Isa::kAvx512;
#endif
  if (cap_is("portable")) best = Isa::kPortable;
  if ((cap_is("avx2") || cap_is("avx2-vnni")) && best == Isa::kAvx512) best = Isa::kAvx2;
  return best;
}

struct Extensions {
  bool vnni = false, avx512_bf16 = false, amx_bf16 = false;
  bool avx_vnni = false;  // the VEX form of vpdpbusd (ymm), without AVX-512
};

Extensions probe_extensions() {
  Extensions e;
#ifdef DET6D_CPU_X86
  unsigned a = 0, b = 0, c = 0, d = 0;
  if (__get_cpuid_max(0, nullptr) < 7) return e;
  __cpuid_count(7, 0, a, b, c, d);
  const bool bw_vl = ((b >> 30) & 1u) && ((b >> 31) & 1u);  // AVX512BW, AVX512VL
  const bool vnni = (c >> 11) & 1u;
  const bool tile = (d >> 24) & 1u, amx_bf16 = (d >> 22) & 1u;
  __cpuid_count(7, 1, a, b, c, d);
  const bool avx512_bf16 = (a >> 5) & 1u;
  e.avx_vnni = (a >> 4) & 1u;
  e.vnni = bw_vl && vnni;
  e.avx512_bf16 = bw_vl && avx512_bf16;
  e.amx_bf16 = bw_vl && tile && amx_bf16 && avx512_bf16;
#endif
  return e;
}

const Extensions& extensions() {
  static const Extensions e = probe_extensions();
  return e;
}

}  // namespace

bool cpu_has_avx512_vnni() { return cpu_isa() == Isa::kAvx512 && extensions().vnni; }
bool cpu_has_avx512_bf16() { return cpu_isa() == Isa::kAvx512 && extensions().avx512_bf16; }
bool cpu_has_amx_bf16() { return cpu_isa() == Isa::kAvx512 && extensions().amx_bf16; }
bool cpu_has_avx_vnni() {
  static const bool plain = cap_is("avx2");
  return cpu_isa() == Isa::kAvx2 && !plain && extensions().avx_vnni;
}

Isa cpu_isa() {
  static const Isa isa = probe();
  return isa;
}

const char* isa_name(Isa isa) {
  switch (isa) {
    case Isa::kAvx512:
      return "avx512";
    case Isa::kAvx2:
      return "avx2";
    default:
      return "portable";
  }
}

}  // namespace det6d
