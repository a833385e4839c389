"""Training data of the interaction network: scans of generated objects with rule labels.

Per object (training seeds, all seven categories): the rest-state scan C0, plus the states
the loop's map sees after it has reconstructed some parts: C0 without those parts' points and
the seam their mask leaves (``cloud_update.masked_candidates``), down to the static body alone,
where every label is 0 (what teaches termination). The interior an opening revealed stays out,
as it stays out of the loop's map (``LoopState.candidates``). Each state is
4,096 FPS points in the scan's own normalised frame (its bounding box into the unit box,
as the robot normalises C0), with the noise model on, and K = 10 rule-scored pull
directions per point; optionally Where2Act-style labels too (pulls executed in Drake at
sampled points of the same states). One ``.npz`` per object (``object_datasets``).
"""

from __future__ import annotations

import dataclasses as dc
from pathlib import Path

import numpy as np

from drake_recon.config import PAPER
from drake_recon.objects.categories import CATEGORIES
from drake_recon.objects.model import normalisation
from perception.action_selection import off_seam
from perception.interaction_rules import rule_labels, sealable
from perception.object_datasets import build_per_object, generated
from perception.sampling import farthest_point_indices
from perception.where2act_labels import Where2ActLabeller


@dc.dataclass
class InteractionDataConfig:
    split: str = "train"
    per_category: int = 40
    masked_states: int = 2  # states with parts masked out, besides the rest state
    n_dirs: int = 10  # labelled pull directions per point
    n_points: int = PAPER.n_points
    where2act_pulls: int = 0  # per state: pulls executed in Drake for the Where2Act-style baseline labels
    workers: int = 2


def scan_frame(points: np.ndarray) -> np.ndarray:
    """T_NS: the cloud's own bounding box into the unit box (the robot knows no better frame)."""
    return normalisation(np.stack([points.min(0), points.max(0)]))


def object_states(category: str, seed: int, config: InteractionDataConfig) -> dict[str, np.ndarray]:
    """All labelled states of one generated object, stacked (deterministic in category and seed)."""
    rng = np.random.default_rng([CATEGORIES.index(category), seed, 7])
    with generated(category, seed) as (tmp, gt, world, scanner):
        c0 = scanner.scan(world.diagram.CreateDefaultContext(), rng).for_interaction
        T_NS = scan_frame(c0.points)
        labeller = Where2ActLabeller(tmp) if config.where2act_pulls else None
        out = {key: [] for key in ("xyz", "normals", "part_ids", "dirs", "scores", "w2a_idx", "w2a_dirs", "w2a_success")}
        for pts, nrm, ids, dirs, scores in labelled_states(c0, gt, rng, config):
            out["xyz"].append((pts @ T_NS[:3, :3].T + T_NS[:3, 3]).astype(np.float32))
            out["normals"].append(nrm.astype(np.float32))
            out["part_ids"].append(ids.astype(np.int8))
            out["dirs"].append(dirs.astype(np.float16))
            out["scores"].append(scores.astype(np.float16))
            if labeller is not None:  # the same points and direction cone, labelled by executing the pull
                w_idx = rng.choice(len(pts), config.where2act_pulls, replace=False)
                w_dirs = dirs[w_idx, rng.integers(0, config.n_dirs, len(w_idx))]
                out["w2a_idx"].append(w_idx)
                out["w2a_dirs"].append(w_dirs.astype(np.float32))
                out["w2a_success"].append(np.array([labeller.pull(pts[i].astype(float), d, int(ids[i]))[0]
                                                    for i, d in zip(w_idx, w_dirs)]))
    arrays = {k: np.stack(v) for k, v in out.items() if v}
    arrays["T_NS"] = T_NS
    return arrays


def labelled_states(c0, gt, rng: np.random.Generator, config: InteractionDataConfig) -> list[tuple]:
    """The rest-state scan ``c0`` (world frame) and ``config.masked_states`` states the loop's map sees after
    reconstructing random sets of parts (their points and seams out), each as FPS points, normals, part ids
    and rule-labelled directions and scores (world frame). They held the interior the openings revealed until
    stop 46, as the loop's static cloud does, but the loop's map input leaves it out. Calibrated on those, T_a
    0.40 left bench_full56's two microwaves and oven 5 with 34-76 points above it beside the gap a door left:
    4 pulls where nothing moved. Calibrated on these, 0.45 left 1 (bench_full58)."""
    moving = [k for k, p in enumerate(gt.parts) if p.joint is not None and not p.behind]
    masks = [()] + [tuple(sorted(rng.choice(moving, size=rng.integers(1, len(moving) + 1), replace=False)))
                    for _ in range(config.masked_states if moving else 0)]
    joints = {k: (gt.parts[k].joint.type, gt.parts[k].joint.origin_world, gt.parts[k].joint.direction_world) for k in moving}
    states = []
    for masked in masks:
        on_part = np.isin(c0.part_ids, masked)
        keep = ~on_part & off_seam(c0.points, c0.points[on_part])
        pts, nrm, ids = c0.points[keep], c0.normals[keep], c0.part_ids[keep]
        ok = sealable(pts, nrm, ids)
        idx = farthest_point_indices(pts, config.n_points, rng)
        pts, nrm, ids, ok = pts[idx], nrm[idx], ids[idx], ok[idx]
        live = {k: j for k, j in joints.items() if k not in masked}
        states.append((pts, nrm, ids, *rule_labels(pts, nrm, ids, live, ok, rng, config.n_dirs)))
    return states


def build_dataset(out: Path, config: InteractionDataConfig) -> list[Path]:
    """Write (or complete) the dataset under ``out``; returns its files."""
    return build_per_object(out, object_states, config, config.split, config.per_category, config.workers, "interaction data")
