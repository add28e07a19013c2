"""Register-only multiply-add rates of the MLP kernels' instruction sequences on one core: the
ceiling each precision mode can reach against fp32 on this CPU.

    python benchmarks/bench_isa_rates.py [--rounds 10] [--cxx c++]

Compiles ``benchmarks/isa_rates.cpp`` (a C++17 compiler; ``CXX`` or ``--cxx``), runs its kernels
alternated ``--rounds`` times and prints, per kernel, the median GMAC/s and the median over rounds of
its ratio to the FMA rate of the same round and vector width:

- ``fma_ymm`` / ``fma_zmm``: the fp32 kernels' step (8 / 16 products per instruction);
- ``int8_avx2``: the AVX2 int8 kernel's step (2 vpmaddubsw + vpaddw + vpmaddwd + vpaddd per 64
  products; ``cpp/src/mlp_int8.cpp``) and ``int8_avx2_short``, its short form for rows of small
  codes (the int16 pair sums accumulated in int16 over 8 octets, then widened: 4.25 instructions
  per 64 products); ``vpdpbusd_ymm_vex``: AVX-VNNI on ymm, for comparison;
- ``vpdpbusd_zmm``: the AVX512-VNNI int8 kernel's step; ``vdpbf16ps_zmm``: the AVX512-BF16 kernel's.

Kernels the CPU lacks are skipped (AMX is not measured here). Why it matters: where a kernel runs at
this rate (the wide layers do; benchmarks/README.md, #15), its MLP time against fp32 is bounded by
1 / ratio, so this says what an int8 or bf16 mode can gain on a CPU before any of it is run. The
JSON goes to benchmarks/results/bench_isa_rates.json. Run it with nothing else on the core: the
host's speed drifts on shared machines, which is why the ratios are taken round by round.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Dict, List

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness import cpu_name, print_table, write_json  # noqa: E402

SOURCE = Path(__file__).resolve().parent / "isa_rates.cpp"
# the FMA rate each kernel is compared with (same vector width)
BASELINE = {"fma_ymm": "fma_ymm", "int8_avx2": "fma_ymm", "int8_avx2_short": "fma_ymm",
            "vpdpbusd_ymm_vex": "fma_ymm",
            "fma_zmm": "fma_zmm", "vpdpbusd_zmm": "fma_zmm", "vdpbf16ps_zmm": "fma_zmm"}


def build(cxx: str, out_dir: Path) -> Path:
    exe = out_dir / "isa_rates"
    cmd = [cxx, "-O3", "-std=c++17", "-w", str(SOURCE), "-o", str(exe)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"compiling {SOURCE.name} with {cxx!r} failed:\n{res.stderr}")
    return exe


def measure(exe: Path, rounds: int) -> List[Dict]:
    res = subprocess.run([str(exe), str(rounds)], capture_output=True, text=True, check=True)
    return [json.loads(line) for line in res.stdout.splitlines() if line.strip()]


def summarise(samples: List[Dict]) -> List[Dict]:
    by_round: Dict[int, Dict[str, float]] = {}
    for s in samples:
        by_round.setdefault(s["round"], {})[s["kernel"]] = s["gmacs"]
    kernels = list(dict.fromkeys(s["kernel"] for s in samples))
    rows = []
    for k in kernels:
        rates = [r[k] for r in by_round.values() if k in r]
        base = BASELINE[k]
        ratios = [r[k] / r[base] for r in by_round.values() if k in r and base in r]
        rows.append({
            "kernel": k,
            "median_gmacs": statistics.median(rates),
            "min_gmacs": min(rates),
            "max_gmacs": max(rates),
            "vs": base,
            "ratio_median": statistics.median(ratios) if ratios else None,
            "ratio_min": min(ratios) if ratios else None,
            "ratio_max": max(ratios) if ratios else None,
        })
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=10, help="alternated rounds (default 10)")
    ap.add_argument("--cxx", default=os.environ.get("CXX") or shutil.which("c++") or "g++",
                    help="C++ compiler (default: $CXX, else c++)")
    ap.add_argument("--out", type=Path, help="JSON path (default benchmarks/results/)")
    args = ap.parse_args(argv)
    if args.rounds < 1:
        ap.error(f"--rounds: expected an integer >= 1, got {args.rounds}")
    with tempfile.TemporaryDirectory() as tmp:
        samples = measure(build(args.cxx, Path(tmp)), args.rounds)
    if not samples:
        print("no kernel ran: this CPU has none of AVX2+FMA / AVX-512")
        return 1
    rows = summarise(samples)
    print(f"CPU: {cpu_name() or 'unknown'}; one core, register-only loops, {args.rounds} rounds "
          "(ratio: to the FMA rate of the same round and width)")
    print_table(rows, ["kernel", "median_gmacs", "min_gmacs", "max_gmacs", "vs", "ratio_median",
                       "ratio_min", "ratio_max"])
    path = write_json("bench_isa_rates", {"rounds": args.rounds, "compiler": args.cxx,
                                          "rows": rows, "samples": samples}, args.out)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
