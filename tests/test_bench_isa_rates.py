"""benchmarks/bench_isa_rates.py: the register-only rate benchmark builds, runs the kernels this CPU
has, and takes each ratio against the FMA rate of the same round (the figures themselves are the
benchmark's, not a test's)."""

from __future__ import annotations

import json
import platform
import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_isa_rates  # noqa: E402

_CXX = shutil.which("c++") or shutil.which("g++")


def _flags() -> set:
    try:
        with open("/proc/cpuinfo") as f:
            return next((set(ln.split(":", 1)[1].split()) for ln in f if ln.startswith("flags")),
                        set())
    except OSError:
        return set()


def test_ratios_are_taken_round_by_round():
    # a host twice as fast in round 1: per-round ratios stay 2, a ratio of medians would not
    samples = [
        {"kernel": "fma_ymm", "round": 0, "gmacs": 10.0},
        {"kernel": "int8_avx2", "round": 0, "gmacs": 20.0},
        {"kernel": "fma_ymm", "round": 1, "gmacs": 20.0},
        {"kernel": "int8_avx2", "round": 1, "gmacs": 40.0},
        {"kernel": "fma_ymm", "round": 2, "gmacs": 21.0},
        {"kernel": "int8_avx2", "round": 2, "gmacs": 21.0},
    ]
    rows = {r["kernel"]: r for r in bench_isa_rates.summarise(samples)}
    assert rows["fma_ymm"]["ratio_median"] == 1.0
    assert rows["int8_avx2"]["ratio_median"] == 2.0
    assert rows["int8_avx2"]["ratio_min"] == 1.0 and rows["int8_avx2"]["ratio_max"] == 2.0
    assert rows["int8_avx2"]["median_gmacs"] == 21.0 and rows["int8_avx2"]["vs"] == "fma_ymm"


def test_every_kernel_has_a_baseline_of_its_width():
    source = bench_isa_rates.SOURCE.read_text()
    for kernel, base in bench_isa_rates.BASELINE.items():
        width = "ymm" if "ymm" in kernel or kernel.startswith("int8_avx2") else "zmm"
        assert base == f"fma_{width}", kernel
        assert f'"{kernel}"' in source  # the name the binary prints


@pytest.mark.skipif(_CXX is None, reason="no C++ compiler")
@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="x86 kernels only")
def test_builds_and_runs_the_kernels_this_cpu_has(tmp_path):
    flags = _flags()
    exe = bench_isa_rates.build(_CXX, tmp_path)
    samples = bench_isa_rates.measure(exe, 1)
    ran = {s["kernel"] for s in samples}
    want = set()
    if {"avx2", "fma"} <= flags:
        want |= {"fma_ymm", "int8_avx2", "int8_avx2_short"}
        if "avx_vnni" in flags:
            want.add("vpdpbusd_ymm_vex")
    if "avx512f" in flags:
        want.add("fma_zmm")
        if "avx512_vnni" in flags:
            want.add("vpdpbusd_zmm")
        if "avx512_bf16" in flags:
            want.add("vdpbf16ps_zmm")
    assert ran == want
    assert all(s["round"] == 0 and s["gmacs"] > 0 for s in samples)
    out = tmp_path / "r.json"
    assert bench_isa_rates.main(["--rounds", "1", "--cxx", _CXX, "--out", str(out)]) == (
        0 if want else 1)
    if want:
        assert {r["kernel"] for r in json.loads(out.read_text())["rows"]} == want


def test_rounds_must_be_positive(capsys):
    with pytest.raises(SystemExit):
        bench_isa_rates.main(["--rounds", "0"])
    assert "--rounds: expected an integer >= 1, got 0" in capsys.readouterr().err
