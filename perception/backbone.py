"""A PointNeXt-style point backbone in plain PyTorch that runs on the CPU.

Set abstraction (farthest-point sampling, ball query, grouped MLP, max-pool) with
inverted-residual blocks on the way down, feature propagation (3-NN inverse-distance
interpolation plus skip MLPs) back to every input point (Qian et al. 2022, PointNeXt).
No CUDA extension: FPS is fpsample's C++ wheel (a Python loop over 1,000 centroids costs
more than the whole network), grouping is ``torch.cdist`` plus ``topk``. The interaction,
segmentation and completion networks all share this module.
"""

from __future__ import annotations

import dataclasses as dc

import fpsample
import numpy as np
import torch
from torch import nn


@dc.dataclass(frozen=True)
class BackboneConfig:
    in_channels: int = 6  # xyz - 0.5 and the normal
    width: int = 32  # PointNeXt-S
    strides: tuple = (1, 4, 4, 4)
    blocks: tuple = (1, 1, 1, 1)  # inverted-residual blocks after each down-sampling
    radius: float = 0.1  # ball radius at the first down-sampling, doubled at each later one
    neighbours: int = 16  # 32 doubles the training time for little gain at 4,096 points
    out_channels: int = 64  # per-point feature


def fps_indices(xyz: torch.Tensor, m: int) -> torch.Tensor:
    """(B, m) farthest-point indices of (B, N, 3) points; the first centroid is point 0 (deterministic)."""
    out = [np.asarray(fpsample.bucket_fps_kdline_sampling(p, m, h=5, start_idx=0), np.int64)
           for p in xyz.detach().cpu().float().numpy()]
    return torch.from_numpy(np.stack(out)).to(xyz.device)


def gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C) indexed by idx (B, ...) -> (B, ..., C)."""
    B = x.shape[0]
    flat = idx.reshape(B, -1)
    return torch.gather(x, 1, flat.unsqueeze(-1).expand(-1, -1, x.shape[-1])).reshape(*idx.shape, x.shape[-1])


def ball_query(centres: torch.Tensor, xyz: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """(B, M, k) indices of the k nearest points within ``radius`` of each centre; slots with no
    point inside the ball repeat the nearest one (as PointNet++ pads with the first found)."""
    d2 = torch.cdist(centres, xyz).square_()
    k = min(k, xyz.shape[1])
    d_k, idx = torch.topk(d2, k, dim=-1, largest=False)
    return torch.where(d_k <= radius * radius, idx, idx[..., :1])


def mlp(channels: list[int], last_act: bool = True) -> nn.Sequential:
    layers = []
    for i, (a, b) in enumerate(zip(channels[:-1], channels[1:])):
        layers.append(nn.Linear(a, b, bias=False))
        layers.append(nn.LayerNorm(b))
        if last_act or i < len(channels) - 2:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


class LocalAggregation(nn.Module):
    """Group neighbours, MLP on [relative xyz / r, feature], max over the group."""

    def __init__(self, c_in: int, c_out: int, radius: float, k: int):
        super().__init__()
        self.radius, self.k = radius, k
        self.mlp = mlp([c_in + 3, c_out])

    def forward(self, centres, xyz, feats, groups=None):
        groups = ball_query(centres, xyz, self.radius, self.k) if groups is None else groups
        rel = (gather(xyz, groups) - centres.unsqueeze(2)) / self.radius
        return self.mlp(torch.cat([rel, gather(feats, groups)], -1)).amax(2), groups


class InvResBlock(nn.Module):
    """PointNeXt's InvResMLP: local aggregation, then a 4x-wide point-wise MLP, with a residual."""

    def __init__(self, c: int, radius: float, k: int):
        super().__init__()
        self.local = LocalAggregation(c, c, radius, k)
        self.pointwise = mlp([c, 4 * c, c], last_act=False)
        self.act = nn.GELU()

    def forward(self, xyz, feats, groups):
        y, _ = self.local(xyz, xyz, feats, groups)
        return self.act(feats + self.pointwise(y))


class Stage(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, radius: float, k: int, n_blocks: int):
        super().__init__()
        self.stride = stride
        self.down = LocalAggregation(c_in, c_out, radius, k) if stride > 1 else None
        self.project = mlp([c_in, c_out]) if stride == 1 else None
        self.blocks = nn.ModuleList(InvResBlock(c_out, radius, k) for _ in range(n_blocks if stride > 1 else 0))

    def forward(self, xyz, feats):
        if self.stride == 1:
            return xyz, self.project(feats)
        centres = gather(xyz, fps_indices(xyz, xyz.shape[1] // self.stride))
        feats, _ = self.down(centres, xyz, feats)
        groups = ball_query(centres, centres, self.down.radius, self.down.k) if self.blocks else None
        for block in self.blocks:
            feats = block(centres, feats, groups)
        return centres, feats


class FeaturePropagation(nn.Module):
    def __init__(self, c_coarse: int, c_skip: int, c_out: int):
        super().__init__()
        self.mlp = mlp([c_coarse + c_skip, c_out, c_out])

    def forward(self, xyz_fine, xyz_coarse, f_fine, f_coarse):
        d, idx = torch.topk(torch.cdist(xyz_fine, xyz_coarse), min(3, xyz_coarse.shape[1]), dim=-1, largest=False)
        w = 1.0 / (d + 1e-8)
        w = w / w.sum(-1, keepdim=True)
        up = (gather(f_coarse, idx) * w.unsqueeze(-1)).sum(2)
        return self.mlp(torch.cat([up, f_fine], -1))


class PointBackbone(nn.Module):
    """(B, N, 3) xyz and (B, N, C) features in, (B, N, out_channels) per-point features out."""

    def __init__(self, config: BackboneConfig = BackboneConfig()):
        super().__init__()
        self.config = c = config
        widths = [c.width * 2**i for i in range(len(c.strides))]
        self.stem = mlp([c.in_channels, c.width])
        stages, c_in, radius = [], c.width, c.radius
        for i, (stride, n_blocks) in enumerate(zip(c.strides, c.blocks)):
            stages.append(Stage(c_in, widths[i], stride, radius, c.neighbours, n_blocks))
            c_in = widths[i]
            if stride > 1:
                radius *= 2
        self.stages = nn.ModuleList(stages)
        ups, c_coarse = [], widths[-1]
        for i in range(len(widths) - 2, -1, -1):
            c_out = max(widths[i], c.out_channels)
            ups.append(FeaturePropagation(c_coarse, widths[i], c_out))
            c_coarse = c_out
        self.ups = nn.ModuleList(ups)
        self.head = nn.Linear(c_coarse, c.out_channels)

    def encode(self, xyz: torch.Tensor, feats: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The way down only: (points, features) of every stage, finest first."""
        f = self.stem(feats)
        levels = []
        for stage in self.stages:
            xyz, f = stage(xyz, f)
            levels.append((xyz, f))
        return levels

    @property
    def global_channels(self) -> int:
        return self.config.width * 2 ** (len(self.config.strides) - 1)

    def features_and_global(self, xyz: torch.Tensor, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-point features (B, N, out_channels) and the coarsest stage's max over its points (B, global_channels)."""
        levels = self.encode(xyz, feats)
        x_c, f_c = levels[-1]
        g = f_c.amax(1)
        for up, (x_f, f_f) in zip(self.ups, reversed(levels[:-1])):
            f_c = up(x_f, x_c, f_f, f_c)
            x_c = x_f
        return self.head(f_c), g

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        return self.features_and_global(xyz, feats)[0]
