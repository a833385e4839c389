"""The paper's physics rules for how well a pull at a point moves its part (vectorised).

For a point p on a moving part and a unit pull direction v (DESIGN.md section 6):
revolute: d * (v . t) - mu * |v . r| (doubled when v points back toward the axis), with t
the direction p moves when the part opens, r the radial direction and d the distance to
the axis; prismatic: v . a - mu * |v x a|. Scores are min-max normalised per part; the
static body scores 0.

Ours on top of the paper's rule, because the gripper is a suction cup: a point scores 0
where the cup cannot seal (a handle bar, an edge, a patch that spans two parts) and for a
direction that grazes the face the cup sits on. The labels then say where a pull *by this
robot* moves a part.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from drake_recon.config import PAPER

CUP_PATCH = 0.025  # m; radius of the flat patch a 40 mm cup needs to seal
CUP_CLEARANCE = 0.045  # m; nothing may stand out of the surface this close: the cup is 4 cm wide, the gripper box sits 7 cm back
FACING_DEG = 35.0  # a pull more than this off the sealed face's normal shears the cup off


def cone_directions(axis: np.ndarray, n: int, rng: np.random.Generator,
                    half_angle_deg: float = PAPER.cone_half_angle_deg) -> np.ndarray:
    """``n`` unit directions uniformly in a cone around ``axis`` (3,) -> (n, 3), or around each
    row of (N, 3) -> (N, n, 3); the first direction is the axis itself."""
    a = np.atleast_2d(np.asarray(axis, float))
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    helper = np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = np.cross(a, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(a, e1)
    cos_max = np.cos(np.deg2rad(half_angle_deg))
    c = rng.uniform(cos_max, 1.0, (len(a), n))
    c[:, 0] = 1.0
    phi = rng.uniform(0, 2 * np.pi, (len(a), n))
    s = np.sqrt(1 - c**2)
    out = c[..., None] * a[:, None] + s[..., None] * (np.cos(phi)[..., None] * e1[:, None] + np.sin(phi)[..., None] * e2[:, None])
    return out[0] if np.ndim(axis) == 1 else out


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


def sealable(points: np.ndarray, normals: np.ndarray, part_ids: np.ndarray | None = None, radius: float = CUP_PATCH) -> np.ndarray:
    """Points where a suction cup can seal: a flat patch of the cup's size around them (so not on
    a handle bar, an edge or a corner), nothing standing out of the surface within the cup's
    reach (a handle beside the cup would catch it), and, given ``part_ids``, the patch all on one
    part (a point by the seam between two drawers would seal on both). Metres, world frame."""
    tree = cKDTree(points)
    ok = np.zeros(len(points), bool)
    clearance = tree.query_ball_point(points, CUP_CLEARANCE)
    for i, nb in enumerate(tree.query_ball_point(points, radius)):
        if len(nb) < 4:  # 8,192 points leave ~1.5 cm between neighbours
            continue
        # Judged against the patch's mean plane, not the point itself: the depth noise at 2.6 m is ~7 mm.
        n = normals[nb].mean(0)
        n /= np.linalg.norm(n)
        c = points[nb].mean(0)
        flat = np.mean(np.abs((points[nb] - c) @ n) < 0.015) > 0.8 and np.mean(normals[nb] @ n > 0.8) > 0.85
        clear = np.sum((points[clearance[i]] - c) @ n > 0.025) <= 1  # a handle stands 3-5 cm off
        ok[i] = flat and clear and (part_ids is None or np.all(part_ids[nb] == part_ids[i]))
    return ok


def on_face(points: np.ndarray, normals: np.ndarray, p: np.ndarray, radius: float = CUP_PATCH) -> np.ndarray:
    """``p``, a point of the cloud (``points``, ``normals``), moved along its patch's mean normal onto the
    patch's median plane: where the cup meets the face. One scanned point stands up to 2 cm off its face
    (the depth noise at 2.6 m is ~7 mm), and the network favours such points: storage seed 0's best one
    stood 2.1 cm out of its door, and the cup, aimed at it, found no surface. ``p`` as it is where the
    patch holds too few points to tell a plane."""
    p = np.asarray(p, float)
    nb = cKDTree(points).query_ball_point(p, 2 * radius)  # a ball of the patch's radius misses a face 2 cm away
    n = normals[nb].mean(0) if nb else np.zeros(3)
    if np.linalg.norm(n) < 1e-6:
        return p
    n /= np.linalg.norm(n)
    rel = points[nb] - p
    along = rel @ n
    across = np.linalg.norm(rel - along[:, None] * n, axis=1) < radius  # the patch the cup covers, seen along the face's normal
    return p + float(np.median(along[across])) * n if across.sum() >= 4 else p


def rule_labels(points: np.ndarray, normals: np.ndarray, part_ids: np.ndarray, joints: dict, ok: np.ndarray,
                rng: np.random.Generator, n_dirs: int = 10) -> tuple[np.ndarray, np.ndarray]:
    """Directions (N, K, 3) and scores (N, K) in [0, 1] for every point of a cloud.

    ``joints`` maps a part index to (type, origin, axis) in the cloud's frame (missing: static);
    ``ok`` marks the points a cup can seal on. A moving part's points share K directions in the
    cone around the part's mean normal; every other point gets its own cone around its normal.
    """
    dirs = cone_directions(normals, n_dirs, rng)
    scores = np.zeros((len(points), n_dirs))
    for k, (joint_type, origin, axis) in joints.items():
        on = part_ids == k
        if not on.any():
            continue
        d = cone_directions(normals[on].mean(0), n_dirs, rng)
        dirs[on] = d
        scores[on] = normalise_per_part(raw_scores(points[on], d, joint_type, origin, axis))
    facing = np.einsum("nkc,nc->nk", dirs, normals) > np.cos(np.deg2rad(FACING_DEG))
    return dirs, np.where(facing & ok[:, None], scores, 0.0)
