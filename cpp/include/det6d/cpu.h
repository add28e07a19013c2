// det6d/cpu.h — the one CPU dispatch of the C++ core: one probe, one override variable.
//
// cpu_isa() is the widest instruction set the kernels may use in this process, probed once: AVX-512F,
// AVX2 (with FMA and POPCNT, which every AVX2 CPU has and the ball-query and MLP kernels use), or
// the portable baseline (SSE2 on x86-64, NEON on aarch64). DET6D_ISA=avx2 or DET6D_ISA=portable caps
// it — never widens it, that could fault — so one machine runs the kernels of the narrower ones
// (.ci/run reruns the suite so; every path gives the same bits). DET6D_ISA=avx2 is the plain AVX2
// code of an AVX2-only CPU (no AVX-VNNI either); DET6D_ISA=avx2-vnni caps at AVX2 but keeps
// AVX-VNNI where the CPU has it (the code of an Intel Alder Lake / N100 / Sierra Forest class CPU).
//
// Kernel families map it to their variants: the FPS lane count (16 / 8 / 4), the ball-query and
// fused-MLP intrinsics kernels, and the loops compiled three times by DET6D_MULTIVERSIONED.
#pragma once

namespace det6d {

enum class Isa : int { kPortable = 0, kAvx2 = 1, kAvx512 = 2 };

Isa cpu_isa();
const char* isa_name(Isa isa);  // "avx512", "avx2", "portable"

// Extensions of the AVX-512 level that single kernels use on top of it (the answer already capped:
// false unless cpu_isa() is kAvx512): AVX512-VNNI (+ BW, VL) for the int8 MLP kernel; AMX-TILE +
// AMX-BF16 + AVX512-BF16 (+ BW, VL) for the bf16 one (its OS permission is the kernel's to ask),
// AVX512-BF16 (+ BW, VL) alone for its vector path (AMD Zen 4 / 5, Cooper Lake: no tile unit).
bool cpu_has_avx512_vnni();
bool cpu_has_avx512_bf16();
bool cpu_has_amx_bf16();
// AVX-VNNI (VEX-encoded vpdpbusd on ymm; CPUID.(7,1):EAX bit 4) at the AVX2 level: true when
// cpu_isa() is kAvx2 (an AVX2 CPU, or DET6D_ISA=avx2-vnni on a wider one) and the CPU has it;
// DET6D_ISA=avx2 turns it off. Where AVX-512 runs, the AVX512-VNNI kernel is the int8 one.
bool cpu_has_avx_vnni();

}  // namespace det6d

// DET6D_MULTIVERSIONED(ret, name, (params), (args)) { body } defines `ret name(params)`: the body is
// compiled for AVX-512F, for AVX2 and for the baseline, and each call runs the cpu_isa() one. The
// clones share -ffp-contract=off, so no clone introduces FMA: all round exactly like the baseline.
// (A GCC target_clones ifunc would pick by the CPU alone, deaf to DET6D_ISA.)
#if (defined(__x86_64__) || defined(__i386__)) && (defined(__GNUC__) || defined(__clang__))
#define DET6D_MULTIVERSIONED(ret, name, params, args)                                      \
  static inline __attribute__((always_inline)) ret name##_body params;                  \
  __attribute__((target("avx512f"))) static ret name##_avx512 params {                   \
    return name##_body args;                                                            \
  }                                                                                     \
  __attribute__((target("avx2"))) static ret name##_avx2 params { return name##_body args; } \
  ret name params {                                                                     \
    switch (::det6d::cpu_isa()) {                                                       \
      case ::det6d::Isa::kAvx512:                                                       \
        return name##_avx512 args;                                                      \
      case ::det6d::Isa::kAvx2:                                                         \
        return name##_avx2 args;                                                        \
      default:                                                                          \
        return name##_body args;                                                        \
    }                                                                                   \
  }                                                                                     \
  static inline __attribute__((always_inline)) ret name##_body params
#else
#define DET6D_MULTIVERSIONED(ret, name, params, args) ret name params
#endif
