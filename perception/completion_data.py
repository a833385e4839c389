"""Training data of the completion network: partial part clouds and the surfaces they come from.

Built on the segmentation pairs (`drake-recon data segmentation`): for every object, the
ground-truth surface of each part, sampled uniformly on its meshes at rest in the object's
normalised frame (DESIGN.md section 3). The partial clouds are composed from the pair
scans when used, as the loop composes them (``perception.cloud_update``): a moving part
is its points at rest plus its points of the opened scan brought back by the inverse of
its motion; the static body is C0 without the moving parts plus the interior every
opening revealed. Until segmentation runs inside the loop, the partial clouds of the
training data are cut by the scans' ground-truth labels (the bench can use the network's).
"""

from __future__ import annotations

import dataclasses as dc
from pathlib import Path

import numpy as np
import trimesh

from drake_recon.objects.categories import generate
from drake_recon.objects.model import normalisation
from perception.cloud_update import Cloud, merge, part_cloud
from perception.object_datasets import build_per_object
from perception.segmentation_data import MOVING, STATIC

GT_POINTS = 8192  # samples on each part's ground-truth surface


@dc.dataclass
class CompletionDataConfig:
    split: str = "train"
    per_category: int = 80  # the shipped weights' data (models/completion.md), the segmentation pairs' objects
    workers: int = 2


def object_surfaces(category: str, seed: int, config: CompletionDataConfig) -> dict[str, np.ndarray]:
    """Every part's surface samples (object's normalised frame) and T_NW, for one generated object."""
    obj = generate(category, seed)
    T_NO = normalisation(obj.bounds())
    rng = np.random.default_rng(seed)
    surfaces = []
    for part in obj.parts:
        mesh = part.mesh()
        points, _ = trimesh.sample.sample_surface(mesh, GT_POINTS, seed=int(rng.integers(2**31)))
        surfaces.append(points @ T_NO[:3, :3].T + T_NO[:3, 3])
    return {"surfaces": np.stack(surfaces).astype(np.float32), "T_NW": T_NO @ np.linalg.inv(np.asarray(obj.X_WO, float)),
            "part_names": np.array([p.name for p in obj.parts])}


def build_dataset(out: Path, config: CompletionDataConfig) -> list[Path]:
    return build_per_object(out, object_surfaces, config, config.split, config.per_category, config.workers, "completion data")


def scan_cloud(d, s: int) -> Cloud:
    return Cloud(d["points"][s].astype(float), d["normals"][s].astype(float))


def moving_partial(d, j: int, joint=None) -> Cloud:
    """Part ``d['part'][j]`` of a segmentation pair file, at rest: P0 plus P1 moved back.
    ``joint`` (type, origin, direction, amount) replaces the true motion (a fitted one)."""
    part = int(d["part"][j])
    joint = joint or (str(d["joint_type"][j]), d["joint_origin"][j], d["joint_direction"][j], float(d["opened"][j]))
    return part_cloud(scan_cloud(d, 0), np.where(d["part_ids"][0] == part, MOVING, STATIC), scan_cloud(d, j + 1),
                      np.where(d["part_ids"][j + 1] == part, MOVING, STATIC), *joint)


def static_partial(d) -> Cloud:
    """The static body as the loop leaves it: C0 without the moving parts, plus every opening's revealed interior."""
    c0 = scan_cloud(d, 0)
    body = c0.subset(~np.isin(d["part_ids"][0], d["part"]))
    for j, part in enumerate(d["part"]):
        revealed = (d["part_ids"][j + 1] != part) & d["interior"][j + 1] & ~np.isin(d["part_ids"][j + 1], d["part"])
        body = merge(body, scan_cloud(d, j + 1).subset(revealed))
    return body
