"""The built-in scene: a deterministic synthetic LiDAR-like cloud for demos and tests that must not
depend on KITTI data (numpy only, so the runtime, the exporter and the tests share it).

Not a simulator (see :mod:`det6d_rt.sim` for that): uniform ground returns with a 0.15 slope beyond
30 m plus points on the faces of eight car-sized boxes. Same seed → same array.
"""

from __future__ import annotations

import numpy as np

__all__ = ["synthetic_scene"]


def synthetic_scene(n: int = 16384, seed: int = 0) -> np.ndarray:
    """A deterministic (n, 4) float32 scene: sloped ground and a few car-sized boxes."""
    rng = np.random.default_rng(seed)
    k = n * 3 // 4
    x = rng.uniform(0.5, 70.0, k)
    y = rng.uniform(-39.5, 39.5, k)
    z = -1.7 + np.where(x > 30, (x - 30) * 0.15, 0.0) + rng.normal(0, 0.02, k)
    parts = [np.stack([x, y, z, rng.uniform(0, 1, k)], 1)]
    rest = n - k
    centres = np.stack([rng.uniform(5, 60, 8), rng.uniform(-20, 20, 8)], 1)
    per = np.full(8, rest // 8)
    per[: rest - per.sum()] += 1
    for (cx, cy), m in zip(centres, per):
        half = np.asarray([2.0, 0.9, 0.75])
        u = rng.uniform(-1, 1, (m, 3)) * half
        face = rng.integers(0, 3, m)  # put each point on one face of the box
        rows = np.arange(m)
        u[rows, face] = np.where(u[rows, face] >= 0, 1.0, -1.0) * half[face]
        gz = -1.7 + max(cx - 30, 0) * 0.15
        parts.append(
            np.stack([cx + u[:, 0], cy + u[:, 1], gz + 0.75 + u[:, 2], rng.uniform(0, 1, m)], 1)
        )
    return np.concatenate(parts).astype(np.float32)
