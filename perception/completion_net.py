"""The completion network (the paper's step 8): a SeedFormer-style completion of one part's cloud.

SeedFormer (Zhou et al. 2022), as the paper adapts it: the shared point backbone encodes
the partial cloud (2,048 points, the part's frame: bounding-box centre at 0, diagonal 1)
down to patch features and a global feature, to which the 7-d motion vector is appended
(all zeros for the static body); a seed generator turns every patch into seeds with
features; the seeds and the input, farthest-point sampled together, are the coarse cloud,
which upsampling transformer layers (attention over each point's k nearest neighbours,
guided by the seed features interpolated at the point) split into a denser cloud. A
Chamfer loss at every stage.
"""

from __future__ import annotations

import dataclasses as dc
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from perception.backbone import BackboneConfig, PointBackbone, fps_indices, gather, mlp
from perception.sampling import farthest_point_indices, spacing
from perception.weights import backbone_config, load_weights, save_weights

MOTION_DIM = 7
MIN_POINTS = 64  # fewer points give the network nothing to complete
FLAT = 2e-3  # smallest/largest principal spread below this: a plane (real panels, seen with depth noise, stay above)
THIN = 1e-2  # second/largest below this: a line
SLAB = 0.01  # normalised units; the thickness given to a flat cloud
# The static body (M = 0) is completed from this many FPS draws of its input, the outputs together: one output's
# 4,096 points over its outer and inner faces lie a median 0.02-0.03 apart, more than the mesher's cell (bench_full39's
# 14 bodies re-completed: the body's interior coverage 0.70 -> 0.74, its E_recon CD 2.00 -> 1.98; benchmarks/HISTORY.md, stop 38).
BODY_DRAWS = 4
# No camera sees a body's underside, and the network blurs its bottom plate over both faces, 0.01-0.03 above
# the support: a copy of the completed body's points within SUPPORT_BAND of its support (the plane at the
# SUPPORT_PERCENTILE of its scanned heights: the floor, or a microwave's counter) is laid on that plane. On
# bench_full46's 14 bodies re-meshed: the bodies' interior coverage 0.73 -> 0.77 at an equal E_recon (bands of
# 0.02 and 0.04 no better; the 1st and 2nd percentiles, which lie above the floor, worse; benchmarks/HISTORY.md, stop 41).
SUPPORT_BAND, SUPPORT_PERCENTILE = 0.03, 0.1
# A moving part's network point lying this many of the completion's own spacings behind the nearest scanned point
# of each of two opposite faces (within MATERIAL_REACH spacings) is inside the part's material: the network fills a
# door's 2-3 cm between its scanned outer and inner faces (bench_full30's clouds), and UNDC then keeps one face or the
# other. On those clouds 0.75 beat 0.5, 1.0 and 1.5 (benchmarks/HISTORY.md, stop 31); the body gained nothing.
MATERIAL_DEPTH, MATERIAL_REACH = 0.75, 4.0
FACING = 0.5  # cosine above which two scanned normals face the same way; below its negative, opposite ways (a panel's two faces)


@dc.dataclass(frozen=True)
class CompletionNetConfig:
    backbone: BackboneConfig = BackboneConfig(in_channels=3, radius=0.05)  # xyz alone; the part frame's diagonal is 1
    n_input: int = 2048
    seeds_per_patch: int = 4  # 128 patches -> 512 seeds
    n_coarse: int = 512
    # 512 -> 512 -> 1,024 -> 4,096 points; attention runs on the parents, so the dense last
    # split is cheap (the release: 1,024 seeds, factors 1-2-2, widths 128; 4x the time here)
    up_factors: tuple = (1, 2, 4)
    width: int = 64  # seed and point features
    k: int = 16  # neighbours of the upsampling attention (the release: 20)


@dc.dataclass(frozen=True)
class PartFrame:
    """The part's own frame (the release): bounding-box centre to 0, diagonal to 1."""

    centre: np.ndarray
    scale: float

    @staticmethod
    def of(points: np.ndarray) -> "PartFrame":
        lo, hi = points.min(0), points.max(0)
        return PartFrame((lo + hi) / 2, 1.0 / max(float(np.linalg.norm(hi - lo)), 1e-6))

    def to(self, p: np.ndarray) -> np.ndarray:
        return ((p - self.centre) * self.scale).astype(np.float32)

    def back(self, p: np.ndarray) -> np.ndarray:
        return p / self.scale + self.centre

    def motion(self, m: np.ndarray) -> np.ndarray:
        if not m.any():
            return m.astype(np.float32)
        return np.concatenate([m[:1], (m[1:4] - self.centre) * self.scale, m[4:]]).astype(np.float32)


def knn(query: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    return torch.topk(torch.cdist(query, points), min(k, points.shape[1]), dim=-1, largest=False)[1]


def interpolate(xyz: torch.Tensor, src_xyz: torch.Tensor, src_f: torch.Tensor) -> torch.Tensor:
    """Features at ``xyz`` by inverse-distance weighting of the 3 nearest source points."""
    d, idx = torch.topk(torch.cdist(xyz, src_xyz), 3, dim=-1, largest=False)
    w = 1.0 / (d + 1e-8)
    w = w / w.sum(-1, keepdim=True)
    return (gather(src_f, idx) * w.unsqueeze(-1)).sum(2)


class SeedGenerator(nn.Module):
    """Patch features + the global feature -> seeds (points near their patch) with features."""

    def __init__(self, c_patch: int, c_global: int, width: int, per_patch: int):
        super().__init__()
        self.per_patch, self.width = per_patch, width
        self.expand = nn.Sequential(mlp([c_patch + c_global, 2 * width]), nn.Linear(2 * width, per_patch * width))
        self.refine = mlp([width + c_global, width, width])
        self.offset = nn.Sequential(mlp([width, 64]), nn.Linear(64, 3))

    def forward(self, patch_xyz, patch_f, g):
        B, P, _ = patch_xyz.shape
        h = self.expand(torch.cat([patch_f, g[:, None].expand(-1, P, -1)], -1)).reshape(B, P * self.per_patch, self.width)
        h = self.refine(torch.cat([h, g[:, None].expand(-1, h.shape[1], -1)], -1))
        xyz = patch_xyz.repeat_interleave(self.per_patch, dim=1) + self.offset(h)
        return xyz, h


class UpsampleTransformer(nn.Module):
    """SeedFormer's upsample transformer: attention over k neighbours, then ``factor`` children per point."""

    def __init__(self, width: int, k: int, factor: int, step_scale: float):
        super().__init__()
        self.k, self.factor, self.width, self.step_scale = k, factor, width, step_scale
        self.inp = mlp([3 + 2 * width, width])  # xyz, seed feature, parent feature
        self.q, self.kv = nn.Linear(width, width), nn.Linear(width, 2 * width)
        self.pos = nn.Sequential(mlp([3, 64]), nn.Linear(64, width))
        self.attn = nn.Sequential(mlp([width, width]), nn.Linear(width, width))
        self.child = nn.Linear(width, factor * width)
        self.offset = nn.Sequential(mlp([width, 64]), nn.Linear(64, 3))

    def forward(self, xyz, seed_xyz, seed_f, parent_f):
        B, N, _ = xyz.shape
        f = self.inp(torch.cat([xyz, interpolate(xyz, seed_xyz, seed_f), parent_f], -1))
        idx = knn(xyz, xyz, self.k)
        key, value = self.kv(f).chunk(2, -1)
        pos = self.pos(xyz.unsqueeze(2) - gather(xyz, idx))
        w = torch.softmax(self.attn(self.q(f).unsqueeze(2) - gather(key, idx) + pos), dim=2)
        h = f + (w * (gather(value, idx) + pos)).sum(2)
        children = torch.nn.functional.gelu(self.child(h)).reshape(B, N * self.factor, self.width)
        step = torch.tanh(self.offset(children)) * self.step_scale
        return xyz.repeat_interleave(self.factor, dim=1) + step, children


class CompletionNet(nn.Module):
    def __init__(self, config: CompletionNetConfig = CompletionNetConfig()):
        super().__init__()
        self.config = c = config
        self.backbone = PointBackbone(c.backbone)
        widths = [c.backbone.width * 2**i for i in range(len(c.backbone.strides))]
        c_global = 256
        self.global_mlp = mlp([widths[-1] + MOTION_DIM, c_global])
        self.seeds = SeedGenerator(widths[-2], c_global, c.width, c.seeds_per_patch)
        # Later layers move their children less: each refines the one before.
        self.ups = nn.ModuleList(UpsampleTransformer(c.width, c.k, f, 0.1 / 2**i) for i, f in enumerate(c.up_factors))

    def forward(self, partial: torch.Tensor, motion: torch.Tensor) -> list[torch.Tensor]:
        """(B, N, 3) partial cloud and (B, 7) motion, part frame -> the clouds of every stage, coarse first."""
        levels = self.backbone.encode(partial, partial)
        g = self.global_mlp(torch.cat([levels[-1][1].amax(1), motion], -1))
        seed_xyz, seed_f = self.seeds(levels[-2][0], levels[-2][1], g)
        both = torch.cat([seed_xyz, partial], 1)
        xyz = gather(both, fps_indices(both, self.config.n_coarse))
        stages = [seed_xyz, xyz]
        f = interpolate(xyz, seed_xyz, seed_f)
        for up in self.ups:
            xyz, f = up(xyz, seed_xyz, seed_f, f)
            stages.append(xyz)
        return stages

    @torch.no_grad()
    def complete(self, partial: np.ndarray, motion: np.ndarray) -> np.ndarray:
        """One partial cloud (N, 3) and its motion vector, both in the part frame -> the completed cloud."""
        self.eval()
        out = self(torch.tensor(np.asarray(partial, np.float32))[None], torch.tensor(np.asarray(motion, np.float32))[None])
        return out[-1][0].numpy()

    def save(self, path: Path, card: dict) -> None:
        save_weights(path, dc.asdict(self.config), self.state_dict(), card)

    @staticmethod
    def load(path: Path) -> "CompletionNet":
        blob = load_weights(path, "drake-recon train completion")
        cfg = dict(blob["config"])
        cfg["backbone"] = backbone_config(cfg["backbone"])
        cfg["up_factors"] = tuple(cfg["up_factors"])
        net = CompletionNet(CompletionNetConfig(**cfg))
        net.load_state_dict(blob["state"])
        net.card = blob.get("card", {})
        return net.eval()


def complete_part(net: CompletionNet, partial: np.ndarray, motion: np.ndarray, rng: np.random.Generator,
                  normals: np.ndarray | None = None) -> tuple[np.ndarray, str]:
    """Complete one part's cloud (object's normalised frame) and say how; degenerate clouds get a
    fallback instead of the network: too few points are kept as measured, a line too, a plane
    becomes a thin slab. The static body (``motion`` all zeros) is completed from BODY_DRAWS draws of its
    input, the outputs together. A moving part's cloud with its scan ``normals`` (facing out of the surface)
    loses the network's points that lie inside its material (``inside_material``)."""
    partial = np.asarray(partial, float)
    if len(partial) < MIN_POINTS:
        return partial, f"kept as measured: {len(partial)} points are too few to complete (at least {MIN_POINTS})"
    spread = np.linalg.svd(partial - partial.mean(0), compute_uv=False)
    if spread[1] < THIN * spread[0]:
        return partial, "kept as measured: the points lie on a line"
    if spread[2] < FLAT * spread[0]:
        normal = np.linalg.svd(partial - partial.mean(0))[2][2]
        offsets = rng.uniform(-SLAB / 2, SLAB / 2, len(partial))[:, None] * normal
        return np.concatenate([partial, partial + offsets]), f"a {SLAB} thick slab: the points lie on a plane"
    frame = PartFrame.of(partial)
    m = frame.motion(np.asarray(motion, np.float32))
    draws = 1 if np.any(motion) else BODY_DRAWS
    completed = np.concatenate([frame.back(net.complete(frame.to(partial[farthest_point_indices(partial, net.config.n_input, rng)]), m))
                                for _ in range(draws)])
    if not np.any(motion):
        return with_underside(completed, partial), f"completed by the network ({draws} draws of the input), its underside on the support"
    if normals is None:
        return completed, "completed by the network"
    inside = inside_material(partial, np.asarray(normals, float), completed)
    return completed[~inside], f"completed by the network; {inside.sum()} points between two opposite scanned faces left out"


def with_underside(completed: np.ndarray, partial: np.ndarray) -> np.ndarray:
    """A static body's ``completed`` cloud (z up) with its lowest SUPPORT_BAND copied onto its support, the plane
    at the SUPPORT_PERCENTILE of the scanned ``partial`` cloud's heights."""
    z = np.percentile(partial[:, 2], SUPPORT_PERCENTILE)
    underside = completed[completed[:, 2] < z + SUPPORT_BAND].copy()
    underside[:, 2] = z
    return np.concatenate([completed, underside])


def inside_material(partial: np.ndarray, normals: np.ndarray, completed: np.ndarray) -> np.ndarray:
    """Which ``completed`` points lie behind both of two opposite faces of the scanned ``partial`` (normals
    facing out of the surface): behind the nearest scanned point whose normal faces as the nearest one's does,
    and behind the nearest whose normal faces the other way, each by MATERIAL_DEPTH spacings."""
    h = spacing(completed)
    inside = np.zeros(len(completed), bool)
    for i, near in enumerate(cKDTree(partial).query_ball_point(completed, MATERIAL_REACH * h)):
        if len(near) < 2:
            continue
        near = np.asarray(near)
        d = np.linalg.norm(partial[near] - completed[i], axis=1)
        side = normals[near] @ normals[near[np.argmin(d)]]
        faces = [near[group][np.argmin(d[group])] for group in (side > FACING, side < -FACING) if group.any()]
        inside[i] = len(faces) == 2 and all((completed[i] - partial[j]) @ normals[j] < -MATERIAL_DEPTH * h for j in faces)
    return inside
