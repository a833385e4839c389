"""Farthest-point sampling to a fixed count, and a cloud's point spacing."""

from __future__ import annotations

import fpsample
import numpy as np
from scipy.spatial import cKDTree


def farthest_point_indices(points: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` points by FPS; fewer points than ``n`` are topped up by repetition.

    fpsample's bucket KD-tree FPS is exact FPS at a fraction of a plain loop's cost.
    """
    m = len(points)
    if m == 0:
        raise ValueError("cannot sample from an empty cloud")
    if m <= n:
        extra = rng.choice(m, size=n - m, replace=True)
        return np.concatenate([np.arange(m), extra])
    start = int(rng.integers(m))
    return np.asarray(fpsample.bucket_fps_kdline_sampling(points.astype(np.float32), n, h=7, start_idx=start), dtype=np.int64)


def spacing(points: np.ndarray) -> float:
    """The cloud's median distance from a point to its nearest other point."""
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))
