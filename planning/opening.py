"""Informed opening (issue 8): after the first pull has been fitted, the rest of the opening
follows the fitted arc or line instead of the paper's single compliant pull.

``opening_path`` turns the fitted motion M and where the cup holds the part now into
waypoints for the cup with the local pull direction; the executive plans whole-body IK
along them (the base drives while the arm holds the part) and tracks them compliantly.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from scipy.spatial.transform import Rotation

from drake_recon.config import DOOR_CAP_DEG
from planning.motion_fit import FittedMotion

OPENINGS = ("informed", "single")


@dc.dataclass
class OpeningConfig:
    mode: str = "informed"  # or "single": the paper's one compliant pull
    first_pull_m: float = 0.12  # the first pull hands over once the cup travelled this far: enough to fit, before the arm's reach
    chunk_deg: float = 30.0  # the opening is planned this far ahead, then refitted on the whole path and planned again
    chunk_m: float = 0.12  # ... for a line
    door_cap_deg: float = DOOR_CAP_DEG  # doors open to this angle from closed at most
    drawer_max_m: float = 0.6  # drawers: beyond this much travel in total, stop
    step_deg: float = 3.0  # waypoint spacing along an arc
    step_m: float = 0.015  # ... along a line
    speed: float = 0.08  # m/s of the tracked reference along the path
    lead: float = 0.05  # m the reference runs ahead of the cup's progress
    stall_s: float = 1.5  # no progress for this long: the part reached its limit (within ``lead`` of a chunk's end: the chunk is done)
    stall_m: float = 0.01  # progress below this over stall_s counts as none
    time_limit: float = 25.0  # s of simulated tracking
    hold_s: float = 0.8  # s the cup holds still at the end, so the part comes to rest before it is let go
    base_step: float = 0.12  # m the base may move between consecutive waypoints
    base_yaw_step: float = 0.25  # rad, likewise
    # Where the arm can follow no further and the held point goes down as the part opens (a bottom-hinged
    # door whose face turns to the floor), the arm goes limp on the sealed cup: the part's weight opens it
    # further, to where its spring holds it.
    fall_descent: float = 0.5  # the opening direction's downward component beyond which the part is let fall
    fall_s: float = 3.0  # s the limp arm gives the part to come to rest


def opening_path(fit: FittedMotion, cup: np.ndarray, config: OpeningConfig) -> tuple[np.ndarray, np.ndarray, bool]:
    """Cup waypoints (N, 3) from ``cup`` (where it holds the part now, world) onward along the
    fitted motion, one chunk of it, and the unit pull direction at each; and whether the chunk
    reaches the configured full opening. No waypoints when the part is already open that far."""
    a = fit.direction / np.linalg.norm(fit.direction)
    if fit.type == "prismatic":
        remaining = config.drawer_max_m - fit.range
        n = int(min(remaining, config.chunk_m) / config.step_m + 1e-6)
        s = np.arange(1, n + 1) * config.step_m
        points = cup + np.outer(s, a)
        return points, opening_direction(fit, points), remaining <= config.chunk_m
    remaining = np.deg2rad(config.door_cap_deg) - fit.range
    step = np.deg2rad(config.step_deg)
    n = int(min(remaining, np.deg2rad(config.chunk_deg)) / step + 1e-6)
    angles = np.arange(1, n + 1) * step
    R = Rotation.from_rotvec(np.outer(angles, a))
    points = fit.origin + R.apply(cup - fit.origin)
    return points, opening_direction(fit, points), remaining <= np.deg2rad(config.chunk_deg)


def opening_direction(fit: FittedMotion, points: np.ndarray) -> np.ndarray:
    """Unit directions (N, 3) in which ``points`` move as the fitted part opens."""
    a = fit.direction / np.linalg.norm(fit.direction)
    if fit.type == "prismatic":
        return np.tile(a, (len(points), 1))
    tangents = np.cross(a, points - fit.origin)  # right-handed about the axis: the opening direction
    return tangents / np.linalg.norm(tangents, axis=1, keepdims=True)
