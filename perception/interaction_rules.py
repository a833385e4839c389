"""The paper's physics rules for how well a pull at a point moves its part (vectorised).

For a point p on a moving part and a unit pull direction v (DESIGN.md section 6):
revolute: d * (v . t) - mu * |v . r| (doubled when v points back toward the axis), with t
the direction p moves when the part opens, r the radial direction and d the distance to
the axis; prismatic: v . a - mu * |v x a|. Scores are min-max normalised per part; the
static body scores 0.
"""

from __future__ import annotations

import numpy as np

from drake_recon.config import PAPER


def cone_directions(mean_normal: np.ndarray, n: int, rng: np.random.Generator,
                    half_angle_deg: float = PAPER.cone_half_angle_deg) -> np.ndarray:
    """``n`` unit directions uniformly in a cone around ``mean_normal`` (the first is the normal itself)."""
    a = np.asarray(mean_normal, float) / np.linalg.norm(mean_normal)
    e1 = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(a, e1)
    cos_max = np.cos(np.deg2rad(half_angle_deg))
    c = np.concatenate([[1.0], rng.uniform(cos_max, 1.0, n - 1)])
    phi = rng.uniform(0, 2 * np.pi, n)
    s = np.sqrt(1 - c**2)
    return c[:, None] * a + s[:, None] * (np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2)


def raw_scores(points: np.ndarray, dirs: np.ndarray, joint_type: str, origin, axis, mu: float = PAPER.mu) -> np.ndarray:
    """Scores (N, K) of K directions per point; ``dirs`` is (K, 3) or (N, K, 3)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    V = np.broadcast_to(dirs, (len(points),) + np.shape(dirs)[-2:]) if np.ndim(dirs) == 2 else dirs
    if joint_type == "prismatic":
        along = V @ axis
        return along - mu * np.linalg.norm(V - along[..., None] * axis, axis=-1)
    rel = points - np.asarray(origin, float)
    radial = rel - (rel @ axis)[:, None] * axis
    dist = np.linalg.norm(radial, axis=1)
    r_hat = radial / np.maximum(dist, 1e-9)[:, None]
    t_hat = np.cross(axis, r_hat)  # where the point goes when the part opens
    tangential = np.einsum("nkc,nc->nk", V, t_hat)
    radial_c = np.einsum("nkc,nc->nk", V, r_hat)
    score = dist[:, None] * tangential - mu * np.abs(radial_c)
    return score - mu * np.abs(radial_c) * (radial_c < 0)


def normalise_per_part(scores: np.ndarray) -> np.ndarray:
    lo, hi = scores.min(), scores.max()
    return np.zeros_like(scores) if hi - lo < 1e-12 else (scores - lo) / (hi - lo)
