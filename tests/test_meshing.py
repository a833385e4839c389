"""The UNDC mesher: its truth, its dual contouring, the shipped weights, its trainer."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from drake_recon.errors import InputError
from drake_recon.metrics import chamfer
from perception.meshing import as_plates, carved, mesh_cloud, network_mesh, surface_samples, with_measured
from perception.meshing_net import Grid, UNDCConfig, UNDCNet, dual_contour, edge_band, targets, vertex_features
from perception.scanning import Scan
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


def test_a_part_meshed_with_its_measured_points_keeps_the_handle_its_completion_left_out():
    door = _door()
    rng = np.random.default_rng(0)
    cloud = noisy_cloud(door.mesh, CloudNoise(), UNDCConfig().resolution, rng)
    completed = cloud[cKDTree(door.handle).query(cloud)[0] > 0.02]  # a completion that lost the handle
    measured = door.handle + rng.normal(0.0, 0.002, door.handle.shape)  # the scans saw it
    assert thin_kept(mesh_cloud(completed, kind="panel"), door.handle) < 0.2  # 0.05
    assert thin_kept(mesh_cloud(with_measured(completed, measured), kind="panel"), door.handle) > 0.5  # 0.60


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

    assert covered(mesh_cloud(cloud, kind="panel")) > 0.85  # 0.93
    assert covered(mesh_cloud(cloud)) < 0.5


def _sheet(x: float, n: int = 13, half: float = 0.3) -> trimesh.Trimesh:
    """A square sheet in the plane x = ``x``, ``n`` x ``n`` vertices."""
    y, z = np.meshgrid(np.linspace(-half, half, n), np.linspace(-half, half, n), indexing="ij")
    v = np.stack([np.full(n * n, x), y.ravel(), z.ravel()], 1)
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    return trimesh.Trimesh(v, np.concatenate([np.stack([i, i + n, i + 1], 1), np.stack([i + 1, i + n, i + n + 1], 1)]), process=False)


def test_a_wall_meshed_as_one_sheet_gets_its_two_scanned_faces_back():
    t = 0.025  # normalised, as a cabinet's wall
    wall = trimesh.creation.box(extents=(t, 0.6, 0.6))
    rng = np.random.default_rng(0)
    front = np.column_stack([np.full(3000, t / 2), rng.uniform(-0.3, 0.3, (3000, 2))])
    back = np.column_stack([np.full(600, -t / 2), rng.uniform(-0.3, 0.3, 600), rng.uniform(-0.3, 0.0, 600)])  # a strip seen from behind
    points = np.concatenate([front, back]) + rng.normal(0, 0.001, (3600, 3))
    normals = np.repeat([[1.0, 0, 0], [-1.0, 0, 0]], [3000, 600], axis=0)
    mid = _sheet(0.0)  # where a completion that blurs both faces puts the mesher's one sheet
    faces = surface_samples(wall, 20000, seed=3)
    faces = faces[np.abs(np.abs(faces[:, 0]) - t / 2) < 1e-9]  # the two broad faces
    faces = faces[np.abs(faces[:, 1:]).max(1) < 0.27]  # away from the sheet's rim
    band = np.column_stack([rng.uniform(-t / 2, t / 2, 5000), rng.uniform(-0.3, 0.3, (5000, 2))])  # the blurred completion
    plated, how = as_plates(mid, points, normals, band, np.eye(4))
    assert "0.02" in how and "plates" in how
    d_mid = cKDTree(surface_samples(mid, 50000)).query(faces)[0]
    d = cKDTree(surface_samples(plated, 100000)).query(faces)[0]
    assert np.median(d_mid) > 0.012 and np.quantile(d, 0.95) < 0.004  # both faces, not the middle between them
    # Seen from one side only, no thickness is measured and the sheet stays as it was.
    same, how = as_plates(mid, front, np.repeat([[1.0, 0, 0]], 3000, axis=0), band, np.eye(4))
    assert np.allclose(same.vertices, mid.vertices) and len(same.faces) == len(mid.faces) and "one sheet" in how
    # Where the completion put no material behind the scanned face, no second face is made.
    alone, how = as_plates(mid, points, normals, band[band[:, 0] > 0.008], np.eye(4))
    assert len(alone.faces) == len(mid.faces) and "0% given a second face" in how


def test_a_sheet_standing_in_for_a_walls_other_face_moves_onto_it():
    t = 0.03  # a fridge's wall, normalised: its front's scans lie beyond the inner sheet's reach
    rng = np.random.default_rng(1)
    front = np.column_stack([np.full(3000, t / 2), rng.uniform(-0.3, 0.3, (3000, 2))])
    back = np.column_stack([np.full(600, -t / 2), rng.uniform(-0.3, 0.3, 600), rng.uniform(-0.3, 0.0, 600)])  # seen below z = 0 only
    points = np.concatenate([front, back]) + rng.normal(0, 0.001, (3600, 3))
    normals = np.repeat([[1.0, 0, 0], [-1.0, 0, 0]], [3000, 600], axis=0)
    # The mesher's two sheets: one on the front, one 0.006 short of the inner face.
    mesh = trimesh.util.concatenate([_sheet(t / 2), _sheet(-t / 2 + 0.006)])
    band = np.column_stack([rng.uniform(-t / 2, t / 2, 5000), rng.uniform(-0.3, 0.3, (5000, 2))])
    plated, how = as_plates(mesh, points, normals, band, np.eye(4))
    assert len(plated.faces) == len(mesh.faces), how  # no copy beside a face the mesh has
    inner = plated.vertices[len(_sheet(t / 2).vertices):]
    assert np.abs(inner[:, 0] + t / 2).max() < 0.003, how  # on the inner face, seen there or not
    assert "25% moved onto the second face they stand in for" in how  # the half no scan saw from behind


def test_a_sheet_on_a_walls_inner_face_stays_there_where_the_wall_is_thinner():
    # A door's inner face seen everywhere, its outer face 3 cm in front of it, and 2 cm where a recess thins it (z > 0);
    # the mesher's sheet lies on the inner face with its normals pointing into the door.
    rng = np.random.default_rng(2)
    back = np.column_stack([np.full(3000, -0.015), rng.uniform(-0.3, 0.3, (3000, 2))])
    thick = np.column_stack([np.full(3000, 0.015), rng.uniform(-0.3, 0.3, 3000), rng.uniform(-0.3, 0.0, 3000)])
    thin = np.column_stack([np.full(1000, 0.005), rng.uniform(-0.3, 0.3, 1000), rng.uniform(0.0, 0.3, 1000)])
    points = np.concatenate([back, thick, thin]) + rng.normal(0, 0.001, (7000, 3))
    normals = np.repeat([[-1.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]], [3000, 3000, 1000], axis=0)
    band = np.column_stack([rng.uniform(-0.015, 0.015, 5000), rng.uniform(-0.3, 0.3, (5000, 2))])
    plated, how = as_plates(_sheet(-0.012), points, normals, band, np.eye(4))
    inner = np.column_stack([np.full(2000, -0.015), rng.uniform(-0.25, 0.25, 2000), rng.uniform(0.03, 0.25, 2000)])
    samples = cKDTree(surface_samples(plated, 100_000))
    # Moved onto the thin part's outer face, the sheet had left the inner face 0.02 away (95th percentile).
    assert np.quantile(samples.query(inner)[0], 0.95) < 0.004, how
    assert np.quantile(samples.query(inner + [0.02, 0, 0])[0], 0.95) < 0.005, how  # the copy on the outer face


def test_a_doors_sparse_fittings_are_meshed_on_their_own():
    # A door panel's dense cloud, and a bin's floor 3-9 cm behind it that the opened scans saw in 50 points (4 cm apart, as a
    # fridge door's bins): in the door's cloud alone UNDC meshes a quarter of it; their alpha shape beside, two thirds.
    panel = trimesh.creation.box(extents=(0.04, 0.6, 0.6))
    board = trimesh.creation.box(extents=(0.06, 0.5, 0.01)).apply_translation([-0.05, 0.0, 0.0])
    points, faces = trimesh.sample.sample_surface(panel, 4000, seed=1)
    fittings = trimesh.sample.sample_surface(board, 50, seed=2)[0]
    truth = surface_samples(board, 3000, seed=3)

    def covered(fit):
        mesh, how = network_mesh(np.concatenate([points, fittings]), points, panel.face_normals[faces], "panel", np.eye(4), fittings=fit)
        return np.mean(cKDTree(surface_samples(mesh, 200_000, seed=4)).query(truth)[0] < 0.01), len(mesh.faces), how

    alone, n_alone, _ = covered(np.zeros((0, 3)))
    beside, _, how = covered(fittings)
    assert alone < 0.35 and beside > 0.6 and "its fittings' 50 points also as an alpha shape" in how
    few, n_few, how = covered(fittings[:3])  # too few for a triangle: said, and the mesh is the door's alone
    assert n_few == n_alone and "fittings not meshed on their own" in how


def test_faces_a_camera_saw_through_are_carved_away_and_nothing_it_could_not_see():
    # One camera at the origin looking along +z (Drake's camera frame) at a wall 2 m off; its left half measured nothing.
    depth = np.full((120, 160), 2.0, np.float32)
    depth[:, :40] = np.nan
    scan = Scan(np.zeros((1, 3), np.float32), np.zeros((1, 3), np.float32), np.zeros(1, np.int16), np.zeros(1, bool),
                np.eye(4)[None], np.eye(4), ["body"], {}, depth_maps=depth[None], depth_K=np.array([145.0, 145.0, 80.0, 60.0]))

    def sheet(z, x0):  # a 20 cm square facing the camera
        return trimesh.Trimesh([[x0, -0.1, z], [x0 + 0.2, -0.1, z], [x0 + 0.2, 0.1, z], [x0, 0.1, z]], [[0, 1, 2], [0, 2, 3]])

    invented, on_wall, behind, unseen = sheet(1.0, -0.1), sheet(1.99, -0.1), sheet(2.5, -0.1), sheet(1.0, -0.5)
    out, how = carved(trimesh.util.concatenate([invented, on_wall, behind, unseen]), [scan])
    kept = {(round(z, 2), round(x, 1)) for x, _, z in out.triangles_center.round(2)}
    assert kept == {(1.99, 0.0), (2.5, 0.0), (1.0, -0.4)}  # within the margin, behind the wall, where nothing was measured
    assert "25.0% of the area" in how
    with pytest.raises(InputError, match="free space"):
        carved(invented, [scan])
