"""The UNDC mesher: its truth, its dual contouring, the shipped weights, its trainer."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from drake_recon.errors import InputError
from drake_recon.metrics import chamfer
from perception.meshing import mesh_cloud, surface_samples
from perception.meshing_net import Grid, UNDCConfig, UNDCNet, dual_contour, edge_band, targets, vertex_features
from perception.train_meshing import CloudNoise, MeshingTrainConfig, noisy_cloud, object_parts, thin_kept, train

TEST_SEED = 5  # a held-out (test-split) object
FIXTURES = Path(__file__).parent / "fixtures"


def _door():
    return next(p for p in object_parts("storage", TEST_SEED) if p.name == "door_0")


def _truth(part, seed: int = 1) -> np.ndarray:
    return surface_samples(part.mesh, 2048, seed=seed)


def _floor(part) -> float:
    """The CD of two samplings of the truth (DESIGN.md section 5)."""
    return chamfer(_truth(part, 2), _truth(part))


def test_dual_contouring_the_truth_gives_back_the_part():
    door = _door()
    points = surface_samples(door.mesh, 4096, seed=0)
    grid = Grid.around(points, UNDCConfig().resolution)
    edges, local = targets(door.mesh, grid)
    mesh = dual_contour(edges & edge_band(vertex_features(points, grid, UNDCConfig()), UNDCConfig()), local, grid)
    assert chamfer(surface_samples(mesh, 2048), _truth(door)) < 1.5 * _floor(door)
    assert thin_kept(mesh, door.handle) > 0.6  # a handle is about a cell thick: its sides fold into one sheet


def test_a_panel_thinner_than_a_cell_survives_as_a_sheet():
    panel = trimesh.creation.box(extents=(0.004, 0.5, 0.5))  # a 100th of its side: a fifth of a cell
    points = surface_samples(panel, 4096)
    grid = Grid.around(points, UNDCConfig().resolution)
    edges, local = targets(panel, grid)
    mesh = dual_contour(edges, local, grid)
    assert mesh.area == pytest.approx(0.25, rel=0.15)  # one sheet, not two faces nor none
    assert np.abs(mesh.vertices[:, 0]).max() <= grid.h


def test_shipped_undc_meshes_a_completion_like_cloud():
    door = _door()
    cloud = noisy_cloud(door.mesh, CloudNoise(), UNDCConfig().resolution, np.random.default_rng(0))
    mesh = mesh_cloud(cloud, "undc")
    assert chamfer(surface_samples(mesh, 2048), _truth(door)) < 3 * _floor(door)
    # Handles are the weak spot of every mesher on noisy clouds; UNDC keeps the most of this one.
    assert thin_kept(mesh, door.handle) > max(0.3, thin_kept(mesh_cloud(cloud, "ball_pivoting"), door.handle))


def test_undc_without_weights_names_the_command(tmp_path):
    with pytest.raises(InputError, match="drake-recon train meshing"):
        mesh_cloud(np.random.default_rng(0).random((500, 3)), "undc", undc_weights=tmp_path / "none.pt")


def test_meshing_training_writes_weights_and_card(tmp_path):
    out = tmp_path / "meshing.pt"
    card = train(MeshingTrainConfig(out=str(out), per_category=2, steps=4, batch=2, val_every=4), quiet=True)
    assert out.is_file() and out.with_suffix(".md").is_file() and out.with_suffix(".csv").is_file()
    assert np.isfinite(card["metrics"]["ball_pivoting_cd"])
    assert isinstance(UNDCNet.load(out).mesh(surface_samples(_door().mesh, 4096)), trimesh.Trimesh)  # four steps may find no surface yet


def test_a_doors_completed_cloud_meshed_as_a_panel_keeps_its_inner_face():
    # Microwave 0's door as the loop completed it (bench_full40), and its true inner face: on UNDC's default
    # grid the door's two faces, 2-3 cm apart, shared cells and the inner one was lost (0.31 covered).
    f = np.load(FIXTURES / "microwave0_door_completed.npz")
    cloud, inner, radius = f["completed_0p1mm"] / 1e4, f["inner_0p1mm"] / 1e4, float(f["radius_m"])

    def covered(mesh):
        return np.mean(cKDTree(surface_samples(mesh, 200_000)).query(inner)[0] < radius)

    assert covered(mesh_cloud(cloud, panel=True)) > 0.85  # 0.93
    assert covered(mesh_cloud(cloud)) < 0.5
