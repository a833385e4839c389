"""Action selection and termination from the interactability map (the paper's steps 3 and 10).

Highest I first, judged by the median over the patch within r of each point; a failed pull
drops every candidate within r of its point; a reconstructed part's points are masked out
of the map, computed again on C0's whole exterior; the loop stops after an iteration when Count(I > T_a) < T_c
over the candidates left, once a part has been found or ``blind_pulls`` pulls found none. T_a, T_c
and r are configuration (the paper's by default).
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from scipy.spatial import cKDTree

from drake_recon.config import PAPER

# m; a reconstructed part's seam with its neighbours: the segmentation's boundary is uncertain by a few
# scan spacings, and points left there drew pulls that rebuilt the part (storage seed 5: drawer_1's
# edge, 14 mm from its merged cloud, pulled again after the drawer was reconstructed).
PART_MASK_MARGIN = 0.02


@dc.dataclass
class SelectionConfig:
    T_a: float = PAPER.T_a
    T_c: int = PAPER.T_c
    r: float = PAPER.r  # m
    # Ours: executed pulls the map's best candidate gets while no part has been found, whatever Count(I > T_a).
    # One failed pull on the body is weak evidence of no part: trash can seed 6's map peaked on its body (0.19),
    # its lid (0.085) was the next candidate, and one try left the can at 0 of 1 parts.
    blind_pulls: int = 2


def live(points: np.ndarray, failed: list[np.ndarray], config: SelectionConfig) -> np.ndarray:
    """The candidates left: points farther than r from every failed pull."""
    ok = np.ones(len(points), bool)
    for p in failed:
        ok &= np.linalg.norm(points - p, axis=1) > config.r
    return ok


def off_seam(points: np.ndarray, part_points: np.ndarray, margin: float = PART_MASK_MARGIN) -> np.ndarray:
    """Which ``points`` lie farther than ``margin`` from every point of a reconstructed part: the seam its mask leaves."""
    if not len(part_points):
        return np.ones(len(points), bool)
    return cKDTree(part_points).query(points, distance_upper_bound=margin)[0] >= margin


def hot_count(points: np.ndarray, I: np.ndarray, failed: list[np.ndarray], config: SelectionConfig) -> int:
    """Count(I > T_a) over the candidates left: a failed pull's neighbours are no candidates any more, so they
    leave the count too (counted, a microwave's panel beside its door drew 14 failed pulls, the last at I = 0.08)."""
    return int(np.count_nonzero((I > config.T_a) & live(points, failed, config)))


def should_stop(n_hot: int, config: SelectionConfig, n_executed: int, n_found: int) -> bool:
    """The paper's test (step 10), which follows an iteration's update. Until a part has been found the map gets its
    best pull, up to ``config.blind_pulls`` executed ones, so a part whose map stays under T_a is still tried (both
    test trash cans' maps peaked at 0.09 on their lids, T_a 0.40), and candidates no base pose reaches (skipped, not
    executed) do not use those tries up."""
    return n_executed > 0 and n_hot < config.T_c and (n_found > 0 or n_executed >= config.blind_pulls)


def best_candidate(points: np.ndarray, I: np.ndarray, failed: list[np.ndarray], config: SelectionConfig) -> int | None:
    """Index of the point farther than r from every failed pull whose neighbourhood (the map's points within
    r) has the highest median I, ties to the higher I; None when none is left. The cup seals on a patch,
    and a lone high point is the map's noise: trash can seed 0's best point (I = 0.24) stood on its body,
    its 64 neighbours' median 0.016, and the pull went to its lid (I and median 0.082); on the 37
    validation states with a part left to open, the top point had a working pull in 29 against 25."""
    ok = (I > 0) & live(points, failed, config)
    if not ok.any():
        return None
    near = cKDTree(points).query_ball_point(points[ok], config.r)
    patch = np.array([np.median(I[n]) for n in near])
    cand = np.flatnonzero(ok)
    return int(cand[np.lexsort((I[cand], patch))[-1]])
