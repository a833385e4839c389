"""The interaction network (the paper's step 2): interactability map I and pull proposals.

On the shared point backbone, three decoders as in the paper and the authors' release:
the action-scoring critic (point feature + direction -> score in [0, 1]), the action
proposal (point feature -> best pull direction) and the interactability decoder (point
feature -> the critic's mean over sampled directions). Input is a cloud in the normalised
frame (unit box centred at 0.5) with normals; the network sees xyz - 0.5 and the normal.
"""

from __future__ import annotations

import dataclasses as dc
from pathlib import Path

import numpy as np
import torch
from torch import nn

from drake_recon.config import PAPER
from perception.backbone import BackboneConfig, PointBackbone, mlp
from perception.weights import backbone_config, check_cloud, load_weights, save_weights


@dc.dataclass(frozen=True)
class InteractionNetConfig:
    backbone: BackboneConfig = BackboneConfig()
    critic_width: int = 64
    head_width: int = 256
    # The whole object's feature added to every point's: a trash can's lid and a cabinet's fixed top are
    # the same flat face locally. Without it the map was 0.00 on every lid, training objects too; with it
    # (and the cans drawn more often in training) it follows the lids' labels, if still under T_a.
    global_context: bool = True


class InteractionNet(nn.Module):
    def __init__(self, config: InteractionNetConfig = InteractionNetConfig()):
        super().__init__()
        self.config = config
        c = config.backbone.out_channels
        self.backbone = PointBackbone(config.backbone)
        self.critic = nn.Sequential(mlp([c + 3, config.critic_width]), nn.Linear(config.critic_width, 1))
        self.actor = nn.Sequential(mlp([c, config.head_width, config.head_width]), nn.Linear(config.head_width, 3))
        self.interactability = nn.Sequential(mlp([c, config.head_width]), nn.Linear(config.head_width, 1))
        self.context = nn.Linear(self.backbone.global_channels, c) if config.global_context else None
        if self.context is not None:  # starts as the net without it, so weights trained without it warm-start it
            nn.init.zeros_(self.context.weight)
            nn.init.zeros_(self.context.bias)
        # Most pulls score 0 (static body, no seal): start the critic and the map there, not at 0.5.
        for head in (self.critic, self.interactability):
            nn.init.constant_(head[-1].bias, -3.0)

    def features(self, xyz: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
        """(B, N, 3) normalised points and normals -> (B, N, C)."""
        centred = xyz - 0.5
        f, g = self.backbone.features_and_global(centred, torch.cat([centred, normals], -1))
        return f if self.context is None else f + self.context(g).unsqueeze(1)

    def score(self, feats: torch.Tensor, dirs: torch.Tensor) -> torch.Tensor:
        """Critic: (B, N, C) features and (B, N, K, 3) directions -> (B, N, K) in [0, 1]."""
        f = feats.unsqueeze(2).expand(-1, -1, dirs.shape[2], -1)
        return torch.sigmoid(self.critic(torch.cat([f, dirs], -1)).squeeze(-1))

    def propose(self, feats: torch.Tensor) -> torch.Tensor:
        return nn.functional.normalize(self.actor(feats), dim=-1)

    def interactable(self, feats: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.interactability(feats).squeeze(-1))

    @torch.no_grad()
    def predict(self, points_norm: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One cloud (N, 3) in the normalised frame with normals -> I (N,) and directions (N, 3)."""
        check_cloud(points_norm, normals, "interaction network")
        self.eval()
        xyz = torch.tensor(np.asarray(points_norm, np.float32))[None]
        nrm = torch.tensor(np.asarray(normals, np.float32))[None]
        f = self.features(xyz, nrm)
        return self.interactable(f)[0].numpy(), self.propose(f)[0].numpy()

    @property
    def T_a(self) -> tuple[float, str]:
        """The map threshold for termination: calibrated on the robot's scans of held-out objects
        (``drake-recon calibrate interaction``), else on their free-camera scans at training, else the paper's."""
        metrics = getattr(self, "card", {}).get("metrics", {})
        if metrics.get("T_a_robot"):
            return float(metrics["T_a_robot"]), "calibrated on the robot's scans of held-out training objects (model card)"
        if metrics.get("T_a_calibrated"):
            return float(metrics["T_a_calibrated"]), "calibrated on held-out training objects (model card)"
        return PAPER.T_a, "the paper's"

    def save(self, path: Path, card: dict) -> None:
        save_weights(path, dc.asdict(self.config), self.state_dict(), card)

    @staticmethod
    def load(path: Path) -> "InteractionNet":
        blob = load_weights(path, "drake-recon train interaction")
        cfg = blob["config"]
        net = InteractionNet(InteractionNetConfig(backbone=backbone_config(cfg["backbone"]), critic_width=cfg["critic_width"],
                                                  head_width=cfg["head_width"], global_context=cfg.get("global_context", False)))
        net.load_state_dict(blob["state"])
        net.card = blob.get("card", {})
        return net.eval()
