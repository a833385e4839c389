"""`drake-recon train meshing`: the UNDC mesher on the project's ground-truth part meshes.

No dataset on disk: every step draws a part of a generated training object, samples a
cloud on its true surface the way the completion network's output looks (about 4,096
points, noise of 0.2-1.2 grid cells with a tail of strays, a few holes; measured on its
validation clouds: median error 0.5-0.9 cells, 90 % within 1-3), and cuts a crop of the
part's grid around a random point; the truth of the crop comes from the mesh itself
(``meshing_net.targets``). Validation meshes whole held-out parts from such clouds and
compares with ball pivoting on the same clouds, for the surface (CD) and for the thin
pieces (handles: the share of their surface within 0.01 of the mesh).
"""

from __future__ import annotations

import csv
import dataclasses as dc
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh
from scipy.spatial import cKDTree
from tqdm import tqdm

from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError
from drake_recon.metrics import chamfer
from drake_recon.objects.categories import CATEGORIES, generate, seeds_of
from drake_recon.objects.model import normalisation
from perception.meshing import mesh_cloud, surface_samples
from perception.meshing_net import Grid, UNDCConfig, UNDCNet, edge_band, targets, vertex_features
from perception.weights import model_card, publish, shown

EVAL_POINTS = 2048  # samples per mesh for CD (DESIGN.md section 5)
THIN_REACH = 0.01  # a thin piece's surface point counts as kept within this of the mesh (as interior coverage)


@dc.dataclass
class MeshingTrainConfig:
    out: str = str(MODELS_DIR / "meshing.pt")
    per_category: int = 40  # training-split objects per category (the completion's)
    steps: int = 3000
    batch: int = 8
    crop: int = 24  # grid vertices along each side of a training crop
    lr: float = 2e-3
    weight_decay: float = 1e-4
    val_share: float = 0.1
    val_every: int = 500
    seed: int = 0
    threads: int = 2


@dc.dataclass(frozen=True)
class CloudNoise:
    """How the completion's clouds differ from the true surface, in grid cells."""

    points: tuple[int, int] = (3000, 6000)
    sigma: tuple[float, float] = (0.2, 1.2)
    strays: float = 0.03  # share of points thrown three times as far
    holes: int = 3  # up to this many missing patches
    hole_radius: tuple[float, float] = (2.0, 6.0)


@dc.dataclass
class TruePart:
    category: str
    seed: int
    name: str
    mesh: trimesh.Trimesh  # object's normalised frame
    handle: np.ndarray | None  # samples on its handle, if it has one


def object_parts(category: str, seed: int) -> list[TruePart]:
    obj = generate(category, seed)
    T = normalisation(obj.bounds())
    out = []
    for part in obj.parts:
        groups = part.group_meshes()
        handle = trimesh.sample.sample_surface(groups["handle"].copy().apply_transform(T), 512, seed=seed)[0] \
            if "handle" in groups else None
        out.append(TruePart(category, seed, part.name, part.mesh().copy().apply_transform(T), handle))
    return out


def true_parts(split: str, per_category: int) -> list[TruePart]:
    return [p for category in CATEGORIES for seed in seeds_of(split, per_category) for p in object_parts(category, seed)]


def noisy_cloud(mesh: trimesh.Trimesh, noise: CloudNoise, resolution: int, rng: np.random.Generator) -> np.ndarray:
    n = int(rng.integers(*noise.points))
    points = trimesh.sample.sample_surface(mesh, n, seed=int(rng.integers(2**31)))[0]
    h = float(np.ptp(points, 0).max()) / resolution
    for _ in range(int(rng.integers(noise.holes + 1))):
        centre = points[rng.integers(len(points))]
        keep = np.linalg.norm(points - centre, axis=1) > rng.uniform(*noise.hole_radius) * h
        if keep.sum() > n // 2:
            points = points[keep]
    sigma = rng.uniform(*noise.sigma) * h * np.where(rng.random(len(points)) < noise.strays, 3.0, 1.0)
    return points + rng.normal(size=points.shape) * sigma[:, None]


def cells_touched(edges: np.ndarray) -> np.ndarray:
    """(X-1, Y-1, Z-1) bool: cells with a crossed edge among their twelve."""
    ex, ey, ez = edges
    return (ex[:-1, :-1, :-1] | ex[:-1, 1:, :-1] | ex[:-1, :-1, 1:] | ex[:-1, 1:, 1:]
            | ey[:-1, :-1, :-1] | ey[1:, :-1, :-1] | ey[:-1, :-1, 1:] | ey[1:, :-1, 1:]
            | ez[:-1, :-1, :-1] | ez[1:, :-1, :-1] | ez[:-1, 1:, :-1] | ez[1:, 1:, :-1])


def crop_sample(part: TruePart, net_config: UNDCConfig, crop: int, noise: CloudNoise, rng: np.random.Generator):
    """One training crop: features, edge truth, band, cell-vertex truth and its mask."""
    cloud = noisy_cloud(part.mesh, noise, net_config.resolution, rng)
    whole = Grid.around(cloud, net_config.resolution)
    centre = cloud[rng.integers(len(cloud))]
    corner = whole.origin + whole.h * np.floor((centre - whole.origin) / whole.h - crop / 2)
    grid = Grid(corner, whole.h, (crop,) * 3)
    features = vertex_features(cloud, grid, net_config)
    edges, local = targets(part.mesh, grid)
    band = edge_band(features, net_config)
    return features, edges & band, band, local, cells_touched(edges & band)


def crop_batch(parts: list[TruePart], net_config: UNDCConfig, config: MeshingTrainConfig, noise: CloudNoise,
               rng: np.random.Generator) -> list[torch.Tensor]:
    samples = [crop_sample(parts[rng.integers(len(parts))], net_config, config.crop, noise, rng) for _ in range(config.batch)]
    return [torch.from_numpy(np.stack(x)) for x in zip(*samples)]


def loss_of(net: UNDCNet, batch: list[torch.Tensor]) -> tuple[torch.Tensor, dict]:
    features, edges, band, local, touched = batch
    logits, vertices = net(features)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits[band], edges[band].float())
    # Cell vertices in cell units, only where the truth has a surface.
    l2 = ((vertices.permute(0, 2, 3, 4, 1)[touched] - local[touched]) ** 2).sum(-1).mean() if touched.any() else 0.0 * bce
    with torch.no_grad():
        pred = logits > 0
        tp = (pred & edges & band).sum().item()
        precision, recall = tp / max((pred & band).sum().item(), 1), tp / max(edges.sum().item(), 1)
    return bce + l2, {"bce": bce.item(), "vertex_l2": l2.item(), "precision": precision, "recall": recall}


def thin_kept(mesh: trimesh.Trimesh, handle: np.ndarray) -> float:
    samples = surface_samples(mesh, 20000)
    return float(np.mean(cKDTree(samples).query(handle)[0] < THIN_REACH))


def validate(net: UNDCNet, parts: list[TruePart], noise: CloudNoise, seed: int = 1) -> dict:
    """Whole held-out parts meshed from completion-like clouds: UNDC beside ball pivoting on the same clouds."""
    rng = np.random.default_rng(seed)
    rows = []
    for p in parts:
        cloud = noisy_cloud(p.mesh, noise, net.config.resolution, rng)
        gt = surface_samples(p.mesh, EVAL_POINTS, seed=p.seed)
        meshes = {"undc": net.mesh(cloud)}
        try:
            meshes["ball_pivoting"] = mesh_cloud(cloud, "ball_pivoting")
        except InputError:
            meshes["ball_pivoting"] = trimesh.Trimesh()
        row = {}
        for name, mesh in meshes.items():
            row[f"{name}_failed"] = float(len(mesh.faces) == 0)
            if len(mesh.faces):
                row[f"{name}_cd"] = chamfer(surface_samples(mesh, EVAL_POINTS), gt) * 1e3
                if p.handle is not None:
                    row[f"{name}_handle_kept"] = thin_kept(mesh, p.handle)
        rows.append(row)
    keys = sorted({k for r in rows for k in r})
    return {k: float(np.mean(v)) if (v := [r[k] for r in rows if k in r]) else float("nan") for k in keys}


def split_parts(config: MeshingTrainConfig) -> tuple[list[TruePart], list[TruePart]]:
    parts = true_parts("train", config.per_category)
    seeds = seeds_of("train", config.per_category)
    held = set(seeds[len(seeds) - max(1, round(config.val_share * len(seeds))):])
    train, val = [p for p in parts if p.seed not in held], [p for p in parts if p.seed in held]
    if not train:
        raise InputError(f"--per-category {config.per_category} leaves no training objects")
    return train, val


def train(config: MeshingTrainConfig, quiet: bool = False) -> dict:
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    rng = np.random.default_rng(config.seed)
    say = (lambda *_: None) if quiet else (lambda m: print(f"[train] {m}", file=sys.stderr, flush=True))
    train_parts, val_parts = split_parts(config)
    say(f"meshing: {len(train_parts)} training parts, {len(val_parts)} validation parts")
    noise = CloudNoise()
    net = UNDCNet(UNDCConfig())
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    decay = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=config.steps)
    out = Path(config.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    log_path = out.with_suffix(".csv")
    history = []
    t0 = time.perf_counter()
    with open(log_path, "w", newline="") as fh:
        log = csv.writer(fh)
        log.writerow(["step", "total", "bce", "vertex_l2", "precision", "recall", "wall_s"])
        bar = tqdm(range(1, config.steps + 1), desc="meshing", unit="step", file=sys.stderr, disable=quiet)
        for step in bar:
            net.train()
            loss, parts = loss_of(net, crop_batch(train_parts, net.config, config, noise, rng))
            opt.zero_grad()
            loss.backward()
            opt.step()
            decay.step()
            log.writerow([step, f"{loss.item():.5f}"] + [f"{parts[k]:.5f}" for k in ("bce", "vertex_l2", "precision", "recall")]
                         + [f"{time.perf_counter() - t0:.1f}"])
            bar.set_postfix({k: f"{v:.3f}" for k, v in parts.items()})
            if (step % config.val_every == 0 or step == config.steps) and val_parts:
                fh.flush()
                m = validate(net, val_parts, noise)
                history.append({"step": step, **m})
                say(f"step {step}: " + ", ".join(f"{k} {v:.4f}" for k, v in m.items()))
    wall = time.perf_counter() - t0
    card = model_card(
        "Meshing network (unsigned Neural Dual Contouring)",
        f"A 3D CNN on a {net.config.resolution}-cell grid per part (features of each vertex's {net.config.k} nearest "
        "points) predicts which grid edges the surface crosses and each cell's dual vertex; the crossed edges become quads.",
        {"data": f"{len(train_parts)} parts of generated training objects ({config.per_category} per category less the "
                 f"held-out {config.val_share:.0%}), {len(val_parts)} held-out parts for validation; clouds sampled on the "
                 "true meshes with the completion's measured error, truth from the meshes (ray casts along every grid edge)",
         "command": f"drake-recon train meshing --out {shown(out)} --steps {config.steps}",
         "loss": "cross-entropy on the edges within the band of the cloud; squared cell-unit error of the dual vertices",
         "metrics": "whole held-out parts, object's normalised frame: CD x1e3 on 2,048 samples (UNDC and ball pivoting on "
                    f"the same clouds); handle_kept = share of a handle's surface within {THIN_REACH} of the mesh"},
        net, config, history, wall, log_path)
    say(f"{publish(net, out, card)} after {wall / 60:.1f} min")
    return card
