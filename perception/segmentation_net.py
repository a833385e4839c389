"""The segmentation network (the paper's step 7): what moved, and what the opening revealed.

C0 and C1 (4,096 points each, normalised frame) are concatenated into one cloud of 8,192
with a fourth channel saying which scan a point came from, so that the shared backbone's
neighbourhoods span both states; the 7-d motion vector M is appended to every point's
64-d feature; two residual-MLP heads label C0 (static / moving) and C1 (static / moving /
revealed interior). Two ablations of the paper share the module: ``wo_motion`` (no M) and
``baseline`` (each scan encoded on its own, so no neighbourhood spans the two states).
``label_scans`` labels every point of two whole scans (the loop's hold about 8,000 each) by
voting over several draws of 4,096.
"""

from __future__ import annotations

import dataclasses as dc
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from drake_recon.config import PAPER
from drake_recon.errors import InputError
from perception.backbone import BackboneConfig, PointBackbone, mlp
from perception.sampling import farthest_point_indices
from perception.segmentation_data import END_CLASSES, START_CLASSES, ScanPair
from perception.weights import OPENED_SLACK, backbone_config, check_cloud, load_weights, save_weights

VARIANTS = ("full", "wo_motion", "baseline")
MOTION_DIM = 7
# FPS draws voted on in ``label_scans``. On the 79 validation pairs' whole scans, every point scored (mIoU start / end):
# one draw, the rest labelled by the nearest drawn point, 0.967 / 0.896; 8 draws 0.978 / 0.917; 16 draws 0.979 / 0.921,
# every category up, at 4.5 s a pair against 2.1.
VOTE_DRAWS = 16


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

    def predict(self, pair: ScanPair) -> tuple[np.ndarray, np.ndarray]:
        """Labels of C0 (N0,) in START_CLASSES and of C1 (N1,) in END_CLASSES, the network run once on the pair."""
        m = self._checked(pair)
        p0, p1 = self._probabilities(pair.xyz0, pair.normals0, pair.xyz1, pair.normals1, m)
        return p0.argmax(-1), p1.argmax(-1)

    def label_scans(self, pair: ScanPair, rng: np.random.Generator, draws: int = VOTE_DRAWS) -> tuple[np.ndarray, np.ndarray]:
        """Labels of every point of two whole scans: the network on ``draws`` FPS draws of PAPER.n_points a
        scan, combined by ``vote``. One draw leaves half of an 8,192-point scan to a neighbour's answer."""
        m = self._checked(pair)
        drawn = [tuple(farthest_point_indices(xyz, PAPER.n_points, rng) for xyz in (pair.xyz0, pair.xyz1)) for _ in range(draws)]
        answers = [self._probabilities(pair.xyz0[i0], pair.normals0[i0], pair.xyz1[i1], pair.normals1[i1], m) for i0, i1 in drawn]
        return tuple(vote(xyz, [d[k] for d in drawn], [a[k] for a in answers]).argmax(-1) for k, xyz in enumerate((pair.xyz0, pair.xyz1)))

    def _checked(self, pair: ScanPair) -> np.ndarray:
        """The pair's motion vector, once both clouds and it are found fit for the network."""
        check_cloud(pair.xyz0, pair.normals0, "segmentation network (start scan)")
        check_cloud(pair.xyz1, pair.normals1, "segmentation network (end scan)", OPENED_SLACK)
        m = np.asarray(pair.motion, np.float32)
        if m.shape != (MOTION_DIM,) or not np.isfinite(m).all():
            raise InputError(f"the motion vector must be 7 finite numbers (type, axis point, axis direction), got {m.shape}")
        return m

    @torch.no_grad()
    def _probabilities(self, xyz0, normals0, xyz1, normals1, motion) -> tuple[np.ndarray, np.ndarray]:
        self.eval()
        l0, l1 = self(*(_batch_of_one(a) for a in (xyz0, normals0, xyz1, normals1, motion)))
        return torch.softmax(l0[0], -1).numpy(), torch.softmax(l1[0], -1).numpy()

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


def vote(xyz: np.ndarray, drawn: list[np.ndarray], probabilities: list[np.ndarray]) -> np.ndarray:
    """Class probabilities (N, C) of every point of a cloud from draws of it (``drawn[k]`` indexes the points
    draw k held, ``probabilities[k]`` the network's answers there): the mean over the draws that held a
    point, and for a point no draw held, its nearest drawn point's. A neighbour's answer stands in only
    where no draw gives the point's own: on the same 8 draws of the validation pairs' whole scans, mixed into
    every point's mean it gave 0.977 / 0.910 (mIoU start / end), weighted a hundredth of a point's own 0.979 / 0.920."""
    n_classes = probabilities[0].shape[1]
    total, count = np.zeros((len(xyz), n_classes)), np.zeros(len(xyz))
    for i, p in zip(drawn, probabilities):
        np.add.at(total, i, p)
        np.add.at(count, i, 1.0)
    held = count > 0
    out = np.empty_like(total)
    out[held] = total[held] / count[held, None]
    if not held.all():
        anchors = np.flatnonzero(held)
        out[~held] = out[anchors[cKDTree(xyz[anchors]).query(xyz[~held])[1]]]
    return out


def _batch_of_one(a) -> torch.Tensor:
    return torch.tensor(np.asarray(a, np.float32))[None]
