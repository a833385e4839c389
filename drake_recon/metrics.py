"""The figures of DESIGN.md section 5, defined once: motion, segmentation and surface errors."""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist


def n_executed(actions: list[dict]) -> int:
    """M, the actions the robot executed: a candidate the planner finds no base pose for is turned down before
    anything moves (reported and skipped, ``executed`` False), so it is no action. Entries written before that
    flag (a run resumed from an older version) count as executed."""
    return sum(1 for a in actions if a.get("executed", True))


def action_accuracy(n_found: int, actions: list[dict]) -> tuple[float, int]:
    """A_action = k / M, and M (n_executed)."""
    executed = n_executed(actions)
    return (n_found / executed if executed else 0.0), executed


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """The paper's CD: mean squared nearest-neighbour distance a->b plus b->a."""
    if len(a) == 0 or len(b) == 0:
        return np.inf
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(np.mean(da**2) + np.mean(db**2))


def floor_draw(n: int, first: np.ndarray, size: int, rng: np.random.Generator) -> np.ndarray:
    """``size`` indices of ``n`` surface samples that ``first`` (the draw a reconstruction is scored on) does not hold:
    the CD and EMD floors' second draw. A sample in both draws scores 0, and two draws of 2,048 of 8,192 share a quarter,
    which put the floor below what the true mesh itself scores (bench_full88's dishwasher 0 body: 1.39 against 1.84)."""
    rest = np.delete(np.arange(n), first)
    return rest[rng.choice(len(rest), size, replace=False)]


def emd(a: np.ndarray, b: np.ndarray) -> float:
    """EMD: mean distance under the optimal one-to-one matching of two equal-size samples (exact)."""
    if len(a) != len(b):
        raise ValueError(f"EMD needs samples of equal size, got {len(a)} and {len(b)}")
    D = cdist(a, b)
    rows, cols = linear_sum_assignment(D)
    return float(D[rows, cols].mean())


def axis_errors(fit_origin, fit_dir, true_origin, true_dir, revolute: bool, scale_norm: float, at=None) -> dict:
    """E_mo^dir = 1 - |cos| (x1e2) with the angle in degrees; E_mo^pos = line-line distance (x1e2, normalised). Two
    skew lines' distance is their closest approach, which can lie far from the part: given the part's centre ``at``,
    also how far the fitted axis passes from the true one there (``E_mo_pos_at_part``, the same units)."""
    a, b = np.asarray(fit_dir, float), np.asarray(true_dir, float)
    cos = abs(float(np.dot(a, b)) / (np.linalg.norm(a) * np.linalg.norm(b)))
    out = {"E_mo_dir": (1 - min(cos, 1.0)) * 100, "angle_deg": float(np.degrees(np.arccos(min(cos, 1.0))))}
    if revolute:
        fo, to = np.asarray(fit_origin, float), np.asarray(true_origin, float)
        w = fo - to
        cr = np.cross(a, b)
        if np.linalg.norm(cr) < 1e-9:
            dist = np.linalg.norm(np.cross(w, b)) / np.linalg.norm(b)
        else:
            dist = abs(np.dot(w, cr)) / np.linalg.norm(cr)
        out["E_mo_pos"] = float(dist * scale_norm * 100)
        if at is not None:  # the true axis's point nearest the part, and its distance from the fitted line
            p = to + np.dot(np.asarray(at, float) - to, b) / np.dot(b, b) * b
            out["E_mo_pos_at_part"] = float(np.linalg.norm(np.cross(p - fo, a)) / np.linalg.norm(a) * scale_norm * 100)
    return out


def segmentation_accuracy(pred: np.ndarray, true: np.ndarray) -> float:
    """A_seg: correct points over all points."""
    return float(np.mean(np.asarray(pred) == np.asarray(true)))


def mean_iou(pred: np.ndarray, true: np.ndarray, n_classes: int) -> float:
    """mIoU over the labels present in the prediction or the truth (an absent label is no evidence)."""
    pred, true = np.asarray(pred), np.asarray(true)
    ious = []
    for c in range(n_classes):
        union = np.count_nonzero((pred == c) | (true == c))
        if union:
            ious.append(np.count_nonzero((pred == c) & (true == c)) / union)
    return float(np.mean(ious))
