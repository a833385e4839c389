"""Unsigned Neural Dual Contouring (UNDC, Chen et al. 2022) trained on the project's part meshes.

The paper meshes its completed clouds with pretrained NDC; no weights can be had here, so
this is our own. A part's cloud gets a grid of ``RESOLUTION`` cells along its longest side
(the grid is the part's, so the mesher is blind to scale and frame); every grid vertex
carries features of its nearest points; a small 3D CNN predicts, for the three grid edges
leaving each vertex, whether the surface crosses it, and for each cell where its dual
vertex lies. Every crossed edge becomes a quad joining the dual vertices of its four cells.
No inside/outside is ever asked, so an open or one-cell-thin surface (a panel, a shelf, a
handle) comes out as a sheet instead of vanishing, which is why the unsigned variant.

Written by hand: no library trains or runs NDC; Open3D's raycasting gives the training targets.
"""

from __future__ import annotations

import dataclasses as dc
from pathlib import Path

import numpy as np
import open3d as o3d
import torch
import trimesh
from scipy.spatial import cKDTree
from torch import nn

from perception.weights import load_weights, save_weights

TRAIN_COMMAND = "drake-recon train meshing"
# Around every cloud: the surface may lie up to a cell outside its points, and a quad needs its four cells.
MARGIN = 3
# The four cells around an edge along axis a, as offsets along the two other axes, in quad order.
QUAD = ((-1, -1), (0, -1), (0, 0), (-1, 0))


@dc.dataclass(frozen=True)
class UNDCConfig:
    resolution: int = 48  # cells along the cloud's longest side, in training
    # ... and when meshing: the features are in cell units, so a finer grid only shows more; on held-out parts
    # 56 kept more of the handles than 48 (0.61 -> 0.67) at the same CD, 64 more still (0.72) at a worse CD.
    mesh_resolution: int = 56
    k: int = 8  # nearest points per vertex for its features
    far: float = 3.0  # features saturate this many cells from the cloud
    band: float = 2.0  # an edge can be crossed only with an end within this many cells of a point
    width: int = 32
    blocks: int = 3  # residual blocks of two 3x3x3 convolutions: a receptive field of 15 cells
    # An edge counts as crossed above this logit (sigmoid 0.27): a missed edge leaves a hole, an extra one
    # a small flap; on held-out parts -1 kept more of the handles (0.49 -> 0.61) at an equal or lower CD.
    edge_logit: float = -1.0


FEATURES = 8  # nearest point's distance and offset, the k nearest's mean offset, the k-th's distance


@dc.dataclass(frozen=True)
class Grid:
    """Vertices ``origin + h * (i, j, k)`` for 0 <= i, j, k < shape."""

    origin: np.ndarray
    h: float
    shape: tuple[int, int, int]

    @staticmethod
    def around(points: np.ndarray, resolution: int) -> Grid:
        lo, hi = points.min(0), points.max(0)
        h = float((hi - lo).max()) / resolution
        if h <= 0:
            raise ValueError("the cloud spans no volume")
        # Half a cell off the cloud's box: a face at the box's side (an axis-aligned panel) then
        # crosses edges mid-way instead of touching vertices, which would count it twice.
        shape = tuple(int(n) for n in np.ceil((hi - lo) / h).astype(int) + 2 + 2 * MARGIN)
        return Grid(lo - (MARGIN + 0.5) * h, h, shape)

    def vertices(self) -> np.ndarray:
        """(X, Y, Z, 3) vertex positions."""
        axes = [np.arange(n) for n in self.shape]
        return self.origin + self.h * np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def vertex_features(points: np.ndarray, grid: Grid, config: UNDCConfig) -> np.ndarray:
    """(FEATURES, X, Y, Z) in cell units, saturated at ``far`` cells from the cloud."""
    v = grid.vertices().reshape(-1, 3)
    tree = cKDTree(points)
    f = np.tile(np.array([config.far, 0, 0, 0, 0, 0, 0, config.far]), (len(v), 1))
    # Most of a grid lies far from the cloud: ask for the k nearest only where the nearest is near.
    near = np.isfinite(tree.query(v, distance_upper_bound=config.far * grid.h)[0])
    d, idx = tree.query(v[near], k=config.k)
    offsets = (points[idx] - v[near][:, None]) / grid.h
    f[near] = np.concatenate([d[:, :1] / grid.h, offsets[:, 0], offsets.mean(1), d[:, -1:] / grid.h], 1)
    f = np.clip(f, -2 * config.far, 2 * config.far)
    return f.T.reshape(FEATURES, *grid.shape).astype(np.float32)


def edge_band(features: np.ndarray, config: UNDCConfig) -> np.ndarray:
    """(3, X, Y, Z) bool: the edges leaving each vertex that have an end near the cloud."""
    near = features[0] < config.band
    band = np.zeros((3, *near.shape), bool)
    band[0, :-1] = near[:-1] | near[1:]
    band[1, :, :-1] = near[:, :-1] | near[:, 1:]
    band[2, :, :, :-1] = near[:, :, :-1] | near[:, :, 1:]
    return band


def targets(mesh: trimesh.Trimesh, grid: Grid) -> tuple[np.ndarray, np.ndarray]:
    """The truth of one grid: (3, X, Y, Z) whether the mesh crosses each edge, and
    (X-1, Y-1, Z-1, 3) each cell's dual vertex (the mesh's point nearest the cell centre, in cell units)."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
    v = grid.vertices().reshape(-1, 3).astype(np.float32)
    crossed = []
    for a in range(3):
        rays = np.concatenate([v, np.broadcast_to(np.eye(3, dtype=np.float32)[a], v.shape)], 1)
        crossed.append(scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() <= grid.h)
    edges = np.stack(crossed).reshape(3, *grid.shape)
    cells = (grid.vertices()[:-1, :-1, :-1] + grid.h / 2).reshape(-1, 3).astype(np.float32)
    nearest = scene.compute_closest_points(o3d.core.Tensor(cells))["points"].numpy()
    local = np.clip((nearest - cells) / grid.h + 0.5, 0.0, 1.0)
    return edges, local.reshape(*(n - 1 for n in grid.shape), 3).astype(np.float32)


def dual_contour(edges: np.ndarray, local: np.ndarray, grid: Grid) -> trimesh.Trimesh:
    """The quads of every crossed edge, split into triangles; ``local`` places each cell's vertex."""
    quads = []
    for a in range(3):
        b, c = [x for x in range(3) if x != a]
        idx = np.argwhere(edges[a])
        inner = (idx[:, a] < grid.shape[a] - 1) & (idx[:, b] >= 1) & (idx[:, c] >= 1) & \
                (idx[:, b] < grid.shape[b] - 1) & (idx[:, c] < grid.shape[c] - 1)
        idx = idx[inner]
        corners = []
        for db, dc_ in QUAD:
            cell = idx.copy()
            cell[:, b] += db
            cell[:, c] += dc_
            corners.append(cell)
        quads.append(np.stack(corners, 1))
    quads = np.concatenate(quads) if quads else np.zeros((0, 4, 3), int)
    if len(quads) == 0:
        return trimesh.Trimesh()
    cells, inverse = np.unique(quads.reshape(-1, 3), axis=0, return_inverse=True)
    vertices = grid.origin + grid.h * (cells + local[cells[:, 0], cells[:, 1], cells[:, 2]])
    q = inverse.reshape(-1, 4)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return trimesh.Trimesh(vertices, faces, process=True)


class Residual(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.a = nn.Conv3d(width, width, 3, padding=1)
        self.b = nn.Conv3d(width, width, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.leaky_relu(x + self.b(nn.functional.leaky_relu(self.a(x), 0.1)), 0.1)


class UNDCNet(nn.Module):
    def __init__(self, config: UNDCConfig = UNDCConfig()):
        super().__init__()
        self.config = c = config
        self.stem = nn.Conv3d(FEATURES, c.width, 3, padding=1)
        self.blocks = nn.Sequential(*[Residual(c.width) for _ in range(c.blocks)])
        self.edge_head = nn.Conv3d(c.width, 3, 1)
        # A cell's vertex from its eight corner vertices.
        self.vertex_head = nn.Sequential(nn.Conv3d(c.width, c.width, 2), nn.LeakyReLU(0.1), nn.Conv3d(c.width, 3, 1))

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, FEATURES, X, Y, Z) -> edge logits (B, 3, X, Y, Z) and cell vertices in [0, 1] (B, 3, X-1, Y-1, Z-1)."""
        f = self.blocks(nn.functional.leaky_relu(self.stem(features), 0.1))
        return self.edge_head(f), torch.sigmoid(self.vertex_head(f))

    @torch.no_grad()
    def mesh(self, points: np.ndarray, resolution: int | None = None) -> trimesh.Trimesh:
        """The surface through a cloud (N, 3), in the cloud's own frame and units, on a grid of ``resolution``
        cells along its longest side (the config's ``mesh_resolution`` by default)."""
        self.eval()
        points = np.asarray(points, float)
        grid = Grid.around(points, resolution or self.config.mesh_resolution)
        features = vertex_features(points, grid, self.config)
        logits, local = self(torch.from_numpy(features)[None])
        edges = (logits[0].numpy() > self.config.edge_logit) & edge_band(features, self.config)
        return dual_contour(edges, local[0].permute(1, 2, 3, 0).numpy(), grid)

    def save(self, path: Path, card: dict) -> None:
        save_weights(path, dc.asdict(self.config), self.state_dict(), card)

    @staticmethod
    def load(path: Path) -> UNDCNet:
        blob = load_weights(path, TRAIN_COMMAND)
        net = UNDCNet(UNDCConfig(**blob["config"]))
        net.load_state_dict(blob["state"])
        net.card = blob.get("card", {})
        return net.eval()
