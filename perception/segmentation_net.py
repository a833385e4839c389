"""The segmentation network (the paper's step 7): what moved, and what the opening revealed.

C0 and C1 (4,096 points each, normalised frame) are concatenated into one cloud of 8,192
with a fourth channel saying which scan a point came from, so that the shared backbone's
neighbourhoods span both states; the 7-d motion vector M is appended to every point's
64-d feature; two residual-MLP heads label C0 (static / moving) and C1 (static / moving /
revealed interior). Two ablations of the paper share the module: ``wo_motion`` (no M) and
``baseline`` (each scan encoded on its own, so no neighbourhood spans the two states).
"""

from __future__ import annotations

import dataclasses as dc
from pathlib import Path

import numpy as np
import torch
from torch import nn

from drake_recon.errors import InputError
from perception.backbone import BackboneConfig, PointBackbone, mlp
from perception.segmentation_data import END_CLASSES, START_CLASSES, ScanPair
from perception.weights import OPENED_SLACK, backbone_config, check_cloud, load_weights, save_weights

VARIANTS = ("full", "wo_motion", "baseline")
MOTION_DIM = 7


@dc.dataclass(frozen=True)
class SegmentationNetConfig:
    backbone: BackboneConfig = BackboneConfig(in_channels=7)  # xyz - 0.5, the normal, the source scan
    variant: str = "full"
    head_width: int = 128


class ResidualHead(nn.Module):
    """Per-point classifier: a projection, one residual MLP block, the logits."""

    def __init__(self, c_in: int, width: int, n_classes: int):
        super().__init__()
        self.project = mlp([c_in, width])
        self.block = mlp([width, width, width], last_act=False)
        self.act = nn.GELU()
        self.out = nn.Linear(width, n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.project(x)
        return self.out(self.act(h + self.block(h)))


class SegmentationNet(nn.Module):
    def __init__(self, config: SegmentationNetConfig = SegmentationNetConfig()):
        super().__init__()
        if config.variant not in VARIANTS:
            raise InputError(f"unknown segmentation variant {config.variant!r}; use one of {', '.join(VARIANTS)}")
        self.config = config
        self.backbone = PointBackbone(config.backbone)
        c = config.backbone.out_channels + (0 if config.variant == "wo_motion" else MOTION_DIM)
        self.start_head = ResidualHead(c, config.head_width, len(START_CLASSES))
        self.end_head = ResidualHead(c, config.head_width, len(END_CLASSES))

    def forward(self, xyz0, normals0, xyz1, normals1, motion) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, 3) clouds and normals of both scans, (B, 7) M -> logits (B, N, 2) and (B, N, 3)."""
        n0 = xyz0.shape[1]
        f0, f1 = self._inputs(xyz0, normals0, 0.0), self._inputs(xyz1, normals1, 1.0)
        if self.config.variant == "baseline":
            feats = torch.cat([self.backbone(*f0), self.backbone(*f1)], 1)
        else:
            feats = self.backbone(torch.cat([f0[0], f1[0]], 1), torch.cat([f0[1], f1[1]], 1))
        if self.config.variant != "wo_motion":
            m = motion.clone()
            m[:, 1:4] -= 0.5  # the axis point in the backbone's centred frame
            feats = torch.cat([feats, m[:, None, :].expand(-1, feats.shape[1], -1)], -1)
        return self.start_head(feats[:, :n0]), self.end_head(feats[:, n0:])

    @staticmethod
    def _inputs(xyz, normals, source: float) -> tuple[torch.Tensor, torch.Tensor]:
        centred = xyz - 0.5
        flag = torch.full_like(xyz[..., :1], source)
        return centred, torch.cat([centred, normals, flag], -1)

    @torch.no_grad()
    def predict(self, pair: ScanPair) -> tuple[np.ndarray, np.ndarray]:
        """Labels of C0 (N0,) in START_CLASSES and of C1 (N1,) in END_CLASSES."""
        check_cloud(pair.xyz0, pair.normals0, "segmentation network (start scan)")
        check_cloud(pair.xyz1, pair.normals1, "segmentation network (end scan)", OPENED_SLACK)
        m = np.asarray(pair.motion, np.float32)
        if m.shape != (MOTION_DIM,) or not np.isfinite(m).all():
            raise InputError(f"the motion vector must be 7 finite numbers (type, axis point, axis direction), got {m.shape}")
        self.eval()
        l0, l1 = self(*(_batch_of_one(a) for a in (pair.xyz0, pair.normals0, pair.xyz1, pair.normals1, m)))
        return l0[0].argmax(-1).numpy(), l1[0].argmax(-1).numpy()

    def save(self, path: Path, card: dict) -> None:
        save_weights(path, dc.asdict(self.config), self.state_dict(), card)

    @staticmethod
    def load(path: Path) -> "SegmentationNet":
        blob = load_weights(path, "drake-recon train segmentation")
        cfg = blob["config"]
        net = SegmentationNet(SegmentationNetConfig(backbone=backbone_config(cfg["backbone"]), variant=cfg["variant"],
                                                    head_width=cfg["head_width"]))
        net.load_state_dict(blob["state"])
        net.card = blob.get("card", {})
        return net.eval()


def _batch_of_one(a) -> torch.Tensor:
    return torch.tensor(np.asarray(a, np.float32))[None]
