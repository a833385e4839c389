"""Scan pairs for the segmentation network (loop step 7), with ground-truth labels.

Per object: the rest scan C0 and, for every movable part the robot can reach first (not
behind another), the scan C1 of that part opened to a random share of its range. Both
are full fused scans (8,192 points, noise on) kept in the world frame with the robot's
normalisation T_NS (C0's own bounding box), so that pairs are composed at training time:
C0 either at rest or as the loop has updated it after another part (C0 minus that part
plus the interior its opening revealed).

Labels come from the scans' part labels and interior flags (DESIGN.md section 5):
in C0, 1 = the moving part, 0 = the rest; in C1, 1 = the moving part, 2 = newly
revealed interior (any other part's point on a surface no camera sees with all parts
closed, and not already in C0), 0 = static.

The motion vector M (7-d, normalised frame) is what the robot's fit gives: the type
(1 revolute, 0 prismatic), a point on the axis, the axis direction (positive = opening).
The fit's point is where the cup held the part (prismatic: the contact point; revolute:
its foot on the axis), so a training M takes a visible point of the part as the contact
and perturbs the ground-truth axis by the fit's error, scaled up (``MotionNoise``).
"""

from __future__ import annotations

import dataclasses as dc
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from drake_recon.config import PAPER
from drake_recon.objects.categories import CATEGORIES
from perception.interaction_data import scan_frame
from perception.object_datasets import build_per_object, data_settings, generated
from perception.sampling import farthest_point_indices

STATIC, MOVING, REVEALED = 0, 1, 2
END_CLASSES = ("static", "moving", "revealed interior")
START_CLASSES = END_CLASSES[:2]
NEW_TOLERANCE = 0.012  # m; an interior point of C1 this close to an interior point of C0 is not new


@dc.dataclass
class SegmentationDataConfig:
    split: str = "train"
    per_category: int = 80  # the shipped weights' data (models/segmentation.md)
    open_min: float = 0.25  # share of the joint range; the robot's single pull opens 0.6 on average (bench robot)
    open_max: float = 1.0
    # Share of opened states drawn from [near_stop, 1] of the range instead: the loop's informed opening leaves 13 of
    # bench_full67's 17 opened states at their stop and its bottom-hinged doors at 0.75-0.92.
    near_stop_share: float = 0.0
    near_stop: float = 0.75
    workers: int = 2


@dc.dataclass(frozen=True)
class MotionNoise:
    """Error put on a ground-truth motion: the robot's fit (bench robot: 0.4 deg, 0.002 units), times 5."""

    direction_deg: float = 2.0
    position: float = 0.01  # normalised units


@dc.dataclass
class ScanPair:
    """One network input: C0 and C1 (normalised frame, with normals), M, and the labels when known."""

    xyz0: np.ndarray  # (N, 3)
    normals0: np.ndarray
    xyz1: np.ndarray
    normals1: np.ndarray
    motion: np.ndarray  # (7,) type, origin, direction
    labels0: np.ndarray | None = None  # (N,) in START_CLASSES
    labels1: np.ndarray | None = None  # (N,) in END_CLASSES


def motion_vector(joint_type: str, origin: np.ndarray, direction: np.ndarray) -> np.ndarray:
    return np.concatenate([[1.0 if joint_type == "revolute" else 0.0], origin, direction]).astype(np.float32)


def object_pairs(category: str, seed: int, config: SegmentationDataConfig) -> dict[str, np.ndarray]:
    """C0, every first-reachable part's C1 and its joint, for one generated object (deterministic)."""
    rng = np.random.default_rng([CATEGORIES.index(category), seed, 11])
    with generated(category, seed) as (_, gt, world, scanner):
        scans = [scanner.scan(world.diagram.CreateDefaultContext(), rng)]
        moving = [k for k, p in enumerate(gt.parts) if p.joint is not None and not p.behind]
        opened = []
        for k in moving:
            j = gt.parts[k].joint
            near = config.near_stop_share > 0 and rng.uniform() < config.near_stop_share  # no draw at 0: the benches keep their pairs
            share = rng.uniform(config.near_stop if near else config.open_min, config.open_max)
            context = world.diagram.CreateDefaultContext()
            world.set_open_fractions(context, {gt.parts[k].name: share})
            scans.append(scanner.scan(context, rng))
            opened.append(share * (j.upper - j.lower))
    return {"points": np.stack([s.points for s in scans]), "normals": np.stack([s.normals for s in scans]).astype(np.float16),
            "part_ids": np.stack([s.part_ids for s in scans]).astype(np.int8), "interior": np.stack([s.interior for s in scans]),
            "part": np.array(moving, np.int8), "opened": np.array(opened),
            "joint_type": np.array([gt.parts[k].joint.type for k in moving]),
            "joint_origin": np.array([gt.parts[k].joint.origin_world for k in moving]).reshape(-1, 3),
            "joint_direction": np.array([gt.parts[k].joint.direction_world for k in moving]).reshape(-1, 3),
            "T_NS": scan_frame(scans[0].points)}


def build_dataset(out: Path, config: SegmentationDataConfig) -> list[Path]:
    """Write (or complete) the pair dataset under ``out``; returns its files."""
    return build_per_object(out, object_pairs, config, config.split, config.per_category, config.workers, "segmentation data")


def noisy_axis(direction: np.ndarray, rng: np.random.Generator, sigma_deg: float) -> np.ndarray:
    """The direction turned by a Gaussian angle about a random perpendicular axis."""
    perp = np.cross(direction, rng.normal(size=3))
    perp /= np.linalg.norm(perp)
    a = np.deg2rad(rng.normal(0.0, sigma_deg))
    return direction * np.cos(a) + np.cross(perp, direction) * np.sin(a)


def training_motion(d, j: int, contact_world: np.ndarray, rng: np.random.Generator, noise: MotionNoise) -> np.ndarray:
    """M as the robot's fit would give it for part ``j``'s pair, in the normalised frame, with the fit's error."""
    T = d["T_NS"]
    direction = T[:3, :3] @ d["joint_direction"][j]
    direction /= np.linalg.norm(direction)
    contact = T[:3, :3] @ contact_world + T[:3, 3]
    origin = T[:3, :3] @ d["joint_origin"][j] + T[:3, 3]
    kind = str(d["joint_type"][j])
    if kind == "revolute":  # the circle's centre: the contact's foot on the axis
        origin = origin + direction * np.dot(contact - origin, direction)
    else:  # the line through the contact
        origin = contact
    direction = noisy_axis(direction, rng, noise.direction_deg)
    origin = origin + rng.normal(0.0, noise.position, 3)
    return motion_vector(kind, origin, direction)


def make_pair(d, j: int, rng: np.random.Generator, updated_with: int | None = None, noise: MotionNoise | None = MotionNoise(),
              n_points: int | None = PAPER.n_points) -> ScanPair:
    """The labelled pair of part ``d['part'][j]``: C0 at rest, or updated after part ``updated_with``
    (an index into ``d['part']``) as the loop would hold it; ``noise`` None puts the exact motion;
    ``n_points`` None keeps the whole scans (what the loop labels, ``SegmentationNet.label_scans``)."""
    T = d["T_NS"]
    part = int(d["part"][j])
    pts0, nrm0, ids0, int0 = (d[k][0] for k in ("points", "normals", "part_ids", "interior"))
    if updated_with is not None:  # C0 <- (C0 minus P0) plus P^2, from the truth
        other = int(d["part"][updated_with])
        s = updated_with + 1
        new = (d["part_ids"][s] != other) & d["interior"][s]
        keep = ids0 != other
        pts0, nrm0, ids0, int0 = (np.concatenate([a[keep], b[s][new]]) for a, b in
                                  ((pts0, d["points"]), (nrm0, d["normals"]), (ids0, d["part_ids"]), (int0, d["interior"])))
    pts1, nrm1, ids1, int1 = (d[k][j + 1] for k in ("points", "normals", "part_ids", "interior"))
    # Labels on the full scans (the interior C0 holds is denser there than after sampling).
    labels0, labels1 = pair_labels(pts0, ids0, int0, pts1, ids1, int1, part)
    # The cup's contact: a visible point of the part at rest (C1's part points only if C0 has none).
    contacts = pts0[(ids0 == part) & ~int0]
    contacts = contacts if len(contacts) else pts1[ids1 == part]
    contact = contacts[rng.integers(len(contacts))]
    if n_points is not None:
        i0 = farthest_point_indices(pts0, n_points, rng)
        i1 = farthest_point_indices(pts1, n_points, rng)
        pts0, nrm0, labels0 = pts0[i0], nrm0[i0], labels0[i0]
        pts1, nrm1, labels1 = pts1[i1], nrm1[i1], labels1[i1]
    motion = training_motion(d, j, contact, rng, noise or MotionNoise(0.0, 0.0))
    return ScanPair(_to_frame(T, pts0), nrm0.astype(np.float32), _to_frame(T, pts1), nrm1.astype(np.float32), motion,
                    labels0.astype(np.int64), labels1.astype(np.int64))


def pair_labels(pts0, ids0, int0, pts1, ids1, int1, part: int) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth labels of a pair from the scans' part ids and interior flags: C0 moving / static;
    C1 moving / revealed (another part's interior point that C0 holds nothing of within
    NEW_TOLERANCE) / static."""
    labels0 = np.where(ids0 == part, MOVING, STATIC)
    revealed = (ids1 != part) & int1
    if int0.any() and revealed.any():  # interior C0 already holds is not new
        dist, _ = cKDTree(pts0[int0]).query(pts1[revealed], distance_upper_bound=NEW_TOLERANCE)
        revealed[np.flatnonzero(revealed)[np.isfinite(dist)]] = False
    return labels0, np.where(ids1 == part, MOVING, np.where(revealed, REVEALED, STATIC))


def _to_frame(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return (p @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def built_with(data: Path) -> str:
    """The options a dataset was built with beyond the defaults, as the data command takes them (for a model card)."""
    defaults = dc.asdict(SegmentationDataConfig())
    given = {k: v for k, v in (data_settings(data) or {}).items() if k in defaults and v != defaults[k]}
    return "".join(f" --{k.replace('_', '-')} {format(v, 'g') if isinstance(v, float) else v}" for k, v in given.items())
