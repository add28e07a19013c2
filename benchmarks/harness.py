"""Benchmark harness: warm-up, repeats, median / p90 / IQR, environment header, JSON output.

Machines here are noisy: report medians and ratios against a baseline timed in the same run,
never absolute wall-clock targets in tests.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("DET6D_SHARED", REPO.parent / "shared"))
KITTI = SHARED / "data" / "kitti_samples"


def timeit(fn: Callable[[], object], *, repeats: int = 20, warmup: int = 2, min_time: float = 0.0) -> Dict:
    """Run `fn` warmup + repeats times (and at least min_time seconds); return timing stats in ms."""
    for _ in range(warmup):
        fn()
    samples: List[float] = []
    t_start = time.perf_counter()
    while len(samples) < repeats or (time.perf_counter() - t_start) < min_time:
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
        if len(samples) >= 10000:
            break
    q = np.percentile(samples, [10, 25, 50, 75, 90])
    return {
        "median_ms": float(q[2]),
        "p90_ms": float(q[4]),
        "p10_ms": float(q[0]),
        "iqr_ms": float(q[3] - q[1]),
        "min_ms": float(min(samples)),
        "mean_ms": float(statistics.fmean(samples)),
        "n": len(samples),
    }


def cpu_name() -> Optional[str]:
    """The CPU's model name from /proc/cpuinfo (None where there is none)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")),
                        None)
    except OSError:
        return None


def environment() -> Dict:
    info = {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "numpy": np.__version__,
        "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    cpu = cpu_name()
    if cpu is not None:
        info["cpu"] = cpu
    try:
        import det6d_rt

        info["det6d_rt"] = det6d_rt.__version__
    except ImportError:
        pass
    return info


def write_json(name: str, payload: Dict, out: Optional[Path] = None) -> Path:
    out = out or RESULTS / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    payload = {"environment": environment(), **payload}
    out.write_text(json.dumps(payload, indent=1))
    return out


def print_table(rows: List[Dict], columns: List[str]) -> None:
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).ljust(w) for c, w in zip(columns, widths)))


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
    return str(v)


def kitti_frame(frame: str = "000001") -> np.ndarray:
    """A real KITTI scan (N, 4) float32 from the shared samples (never copied into the repo)."""
    path = KITTI / "training" / "velodyne" / f"{frame}.bin"
    if not path.is_file():
        raise SystemExit(f"KITTI sample {path} not found: set DET6D_SHARED to the shared folder")
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)
