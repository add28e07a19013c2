"""Run logs: a JSON-lines file with every loss term per iteration, a progress bar, and the plot.

``RUN_DIR/log.jsonl`` holds one object per line: ``{"event": "start", ...}``, one per iteration
(``it``, ``epoch``, ``loss``, every loss term, ``lr``, ``grad_norm``, ``step_s``, ``load_s``,
``frames_per_s``), ``{"event": "eval", ...}`` after each evaluation and ``{"event": "interrupted"}``
on Ctrl-C. A resumed run appends to the same file. :func:`plot_run` draws the loss terms and the
evaluation metrics into ``RUN_DIR/curves.png`` (``det6d-train --plot RUN_DIR``).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

__all__ = ["Logger", "read_log", "plot_run"]

# Keys of an iteration record that are not loss terms.
_META = {"it", "epoch", "frames", "step_s", "load_s", "frames_per_s", "lr", "grad_norm", "event",
         "time"}


class Logger:
    """Rank 0's log writer; a disabled logger (other ranks) does nothing."""

    def __init__(self, run_dir: Path, *, enabled: bool = True, progress: bool = True,
                 total: int = 0, start: int = 0):
        self.enabled = enabled
        self.file = None
        self.bar = None
        self.t0 = time.time()
        if not enabled:
            return
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        self.file = open(run_dir / "log.jsonl", "a", encoding="utf-8")
        if progress:
            try:
                from tqdm import tqdm
            except ImportError:  # the bar is a convenience: the log has everything
                tqdm = None
            if tqdm is not None:
                self.bar = tqdm(total=total, initial=start, unit="it", dynamic_ncols=True,
                                file=sys.stderr)

    def _write(self, rec: Dict[str, Any]) -> None:
        self.file.write(json.dumps({**rec, "time": round(time.time() - self.t0, 3)},
                                   allow_nan=True) + "\n")
        self.file.flush()

    def event(self, rec: Dict[str, Any]) -> None:
        if self.enabled:
            self._write(rec)
            if self.bar is None and rec.get("event") == "eval":
                print(json.dumps(rec), file=sys.stderr)

    def iteration(self, rec: Dict[str, Any]) -> None:
        if not self.enabled:
            return
        self._write(rec)
        if self.bar is not None:
            self.bar.set_postfix(loss=f"{rec['loss']:.3f}", lr=f"{rec['lr']:.2e}",
                                 fps=f"{rec['frames_per_s']:.2f}", refresh=False)
            self.bar.n = rec["it"]
            self.bar.update(0)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.file is not None:
            self.file.close()
            self.file = None


def read_log(run_dir) -> List[Dict[str, Any]]:
    """The records of ``RUN_DIR/log.jsonl`` (or of that file itself), in order."""
    p = Path(run_dir)
    p = p / "log.jsonl" if p.is_dir() else p
    if not p.is_file():
        raise FileNotFoundError(f"RUN_DIR: expected a run folder with log.jsonl, got {p} "
                                "(no such file)")
    out = []
    for n, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
        if not line.strip():
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise ValueError(f"{p}:{n}: not a JSON line ({e.msg})") from None
    return out


def _smooth(y: List[float], k: int) -> List[float]:
    out, acc, q = [], 0.0, []
    for v in y:
        q.append(v)
        acc += v
        if len(q) > k:
            acc -= q.pop(0)
        out.append(acc / len(q))
    return out


def plot_run(run_dir, out: Optional[str] = None) -> Path:
    """Loss terms (log scale, running mean) and evaluation metrics of a run → a PNG; its path."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise SystemExit("det6d-train --plot needs matplotlib: pip install matplotlib "
                         '(or, from a checkout, pip install ".[viz]")') from None
    recs = read_log(run_dir)
    its = [r for r in recs if "event" not in r and "it" in r]
    evals = [r for r in recs if r.get("event") == "eval"]
    if not its:
        raise ValueError(f"RUN_DIR: {run_dir} has no iteration records to plot")
    terms = sorted({k for r in its for k, v in r.items()
                    if k not in _META and isinstance(v, (int, float))})
    fig, axes = plt.subplots(1, 2 if evals else 1, figsize=(13 if evals else 7, 4.5), squeeze=False)
    ax = axes[0, 0]
    x = [r["it"] for r in its]
    k = max(1, len(its) // 50)
    for t in terms:
        y = [float(r.get(t, math.nan)) for r in its]
        if all(v > 0 for v in y if v == v):
            ax.plot(x, _smooth(y, k), label=t, lw=2.0 if t == "loss" else 1.0)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_title(f"losses (running mean of {k})")
    ax.legend(fontsize=7, ncol=2)
    if evals:
        ax = axes[0, 1]
        keys = sorted({k for r in evals for k, v in r.items()
                       if isinstance(v, (int, float)) and k not in ("epoch", "it", "time")})
        for key in keys:
            ax.plot([r["it"] for r in evals], [r.get(key, math.nan) for r in evals], "o-",
                    label=key)
        ax.set_xlabel("iteration")
        ax.set_title("evaluation (%)")
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(out) if out else (Path(run_dir) / "curves.png")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
