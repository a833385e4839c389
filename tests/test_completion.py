"""Completion and meshing: partial clouds, the network, degenerate input, the meshers, EMD."""

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError
from drake_recon.metrics import chamfer, emd, floor_draw
from perception.completion_data import CompletionDataConfig, moving_partial, object_surfaces, static_partial
from perception.completion_net import (BODY_DRAWS, SUPPORT_BAND, CompletionNet, PartFrame, complete_part, inside_material,
                                      with_underside)
from perception.meshing import MESHERS, mesh_cloud, surface_samples
from perception.segmentation_data import SegmentationDataConfig, object_pairs
from perception.train_completion import CompletionSample, CompletionTrainConfig, loss_of, train


@pytest.fixture(scope="module")
def storage():
    pairs = object_pairs("storage", 3, SegmentationDataConfig())  # a drawer and a door
    return pairs, object_surfaces("storage", 3, CompletionDataConfig())


def _to_object(surfaces, p):
    T = surfaces["T_NW"]
    return p @ T[:3, :3].T + T[:3, 3]


def test_partial_clouds_lie_on_their_parts_surface(storage):
    pairs, surfaces = storage
    assert surfaces["surfaces"].shape == (3, 8192, 3) and list(surfaces["part_names"]) == ["body", "drawer_0", "door_0"]
    for j, part in enumerate(pairs["part"]):
        partial = _to_object(surfaces, moving_partial(pairs, j).points)
        own = chamfer(partial[::4], surfaces["surfaces"][part])
        others = chamfer(partial[::4], surfaces["surfaces"][0])
        assert own < 0.25 * others, "a moving part's partial cloud must sit on its own surface, in the rest pose"
    body = _to_object(surfaces, static_partial(pairs).points)
    assert chamfer(body[::4], surfaces["surfaces"][0]) < chamfer(body[::4], surfaces["surfaces"][2])


def test_part_frame_round_trip():
    p = np.random.default_rng(0).random((100, 3)) * [1, 2, 3]
    f = PartFrame.of(p)
    q = f.to(p)
    assert np.linalg.norm(q.max(0) - q.min(0)) == pytest.approx(1.0, abs=1e-5)
    assert np.allclose(f.back(q), p, atol=1e-5)
    assert not f.motion(np.zeros(7)).any()


def test_training_steps_reduce_the_loss_on_one_part(storage):
    pairs, surfaces = storage
    partial = _to_object(surfaces, moving_partial(pairs, 1).points)
    sample = CompletionSample(partial, surfaces["surfaces"][2], np.array([1, 0.7, 0.2, 0.1, 0, 0, 1], np.float32), "storage", "door_0", 1)
    torch.manual_seed(0)
    net = CompletionNet()
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    rng = np.random.default_rng(0)
    first = None
    for _ in range(8):
        loss, stages = loss_of(net, [sample], rng)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first or stages[-1]
    assert stages[-1] < 0.8 * first
    out = complete_part(net, partial, sample.motion, rng)
    assert out[0].shape == (4096, 3) and out[1] == "completed by the network"
    carved, how = complete_part(net, partial, sample.motion, np.random.default_rng(0), np.tile([0.0, 0.0, 1.0], (len(partial), 1)))
    assert len(carved) == 4096 and "; 0 points between two opposite scanned faces left out" in how  # normals one way: one face
    body = complete_part(net, partial, np.zeros(7), np.random.default_rng(0), np.tile([0.0, 0.0, 1.0], (len(partial), 1)))
    # The static body keeps the network's cloud whole, and has it from BODY_DRAWS draws of its input: as many
    # different outputs, not one repeated; its underside's copy comes after them.
    assert body[1] == f"completed by the network ({BODY_DRAWS} draws of the input), its underside on the support"
    assert len(body[0]) >= BODY_DRAWS * 4096
    one, other = body[0][:4096], body[0][4096:8192]
    assert cKDTree(one).query(other)[0].mean() > 1e-4


def test_a_bodys_lowest_band_is_copied_onto_the_plane_of_its_lowest_scanned_points():
    rng = np.random.default_rng(0)
    # A box on the floor: scanned on its sides down to the floor, its completion's bottom plate blurred 0.01-0.02 above it.
    sides = np.column_stack([rng.random(2000), np.zeros(2000), rng.random(2000) * 0.5])
    plate = np.column_stack([rng.random((500, 2)), rng.uniform(0.01, 0.02, 500)])
    above = np.column_stack([rng.random((1500, 2)), rng.uniform(SUPPORT_BAND + 0.01, 0.5, 1500)])
    out = with_underside(np.vstack([plate, above]), sides)
    assert np.array_equal(out[:2000], np.vstack([plate, above]))  # the network's points stay as they were
    underside = out[2000:]
    assert len(underside) == 500 and np.allclose(underside[:, :2], plate[:, :2])  # the band, and nothing above it
    assert np.abs(underside[:, 2]).max() < 0.005  # on the floor the scan reaches


def test_what_lies_between_a_panels_two_scanned_faces_is_inside_it_and_what_lies_behind_one_face_is_not():
    rng = np.random.default_rng(0)
    xy = rng.random((4000, 2))
    # A 3 cm panel scanned on both faces (normals out of it), and a second region scanned on its top face alone.
    top, bottom = np.column_stack([xy, np.full(4000, 0.03)]), np.column_stack([xy, np.zeros(4000)])
    alone = np.column_stack([xy + [1.5, 0.0], np.full(4000, 0.03)])
    partial = np.vstack([top, bottom, alone])
    normals = np.vstack([np.tile([0, 0, 1.0], (4000, 1)), np.tile([0, 0, -1.0], (4000, 1)), np.tile([0, 0, 1.0], (4000, 1))])
    grid = rng.random((3000, 2))
    faces = np.vstack([np.column_stack([grid, np.full(3000, 0.03)]), np.column_stack([grid, np.zeros(3000)])])
    middle = np.column_stack([grid[:1000], np.full(1000, 0.015)])
    under_alone = np.column_stack([grid[:1000] + [1.5, 0.0], np.full(1000, 0.0)])
    inside = inside_material(partial, normals, np.vstack([faces, middle, under_alone]))
    assert not inside[:6000].any()  # the network's points on the scanned faces stay
    assert inside[6000:7000].mean() > 0.95  # those in the panel's middle go
    assert not inside[7000:].any()  # behind a face seen alone lies what no scan saw: it stays


def test_a_continued_training_keeps_the_earlier_log_and_names_its_start(storage, tmp_path):
    pairs_dir, surfaces_dir = tmp_path / "pairs", tmp_path / "surfaces"
    pairs_dir.mkdir(), surfaces_dir.mkdir()
    np.savez_compressed(pairs_dir / "storage_3.npz", **storage[0])
    np.savez_compressed(surfaces_dir / "storage_3.npz", **storage[1])
    np.savez_compressed(pairs_dir / "storage_4.npz", **object_pairs("storage", 4, SegmentationDataConfig()))  # validates
    np.savez_compressed(surfaces_dir / "storage_4.npz", **object_surfaces("storage", 4, CompletionDataConfig()))
    common = dict(data=str(surfaces_dir), pairs=str(pairs_dir), epochs=1, batch=2, threads=1)
    first, second = tmp_path / "first.pt", tmp_path / "second.pt"
    train(CompletionTrainConfig(out=str(first), **common), quiet=True)
    card = train(CompletionTrainConfig(out=str(second), init=str(first), lr=5e-4, **common), quiet=True)
    rows = first.with_suffix(".csv").read_text().splitlines()[1:]
    both = second.with_suffix(".csv").read_text().splitlines()[1:]
    assert both[:len(rows)] == rows and len(both) == 2 * len(rows)
    assert [int(r.split(",")[1]) for r in both] == list(range(1, len(both) + 1))
    assert int(both[-1].split(",")[0]) == 1, "the continued run's epochs follow the earlier run's"
    assert card["facts"]["continued_from"].startswith(f"{first}, trained by `drake-recon train completion")
    assert f"--init {first} --lr 0.0005" in card["facts"]["command"]


def test_degenerate_clouds_get_a_fallback_that_says_what_it_did():
    net = CompletionNet()
    rng = np.random.default_rng(0)
    few, note = complete_part(net, np.zeros((10, 3)), np.zeros(7), rng)
    assert len(few) == 10 and "too few" in note
    line = np.outer(np.linspace(0, 1, 200), [1.0, 0.5, 0.2])
    assert "line" in complete_part(net, line, np.zeros(7), rng)[1]
    plane = np.column_stack([rng.random(500), rng.random(500), np.zeros(500)])
    slab, note = complete_part(net, plane, np.zeros(7), rng)
    assert "slab" in note and 0.004 < np.ptp(slab[:, 2]) <= 0.0101


@pytest.mark.parametrize("mesher", MESHERS)
def test_meshers_reproduce_a_sphere(mesher):
    rng = np.random.default_rng(0)
    p = rng.normal(size=(3000, 3))
    p = 0.3 * p / np.linalg.norm(p, axis=1, keepdims=True) + rng.normal(0, 0.002, p.shape)  # exactly co-spherical points
    mesh = mesh_cloud(p, mesher)  # leave the alpha shape's Delaunay degenerate
    # UNDC's vertices stand on a 56-cell grid (1 cm here): about twice the sampling floor of 2.8e-4.
    assert chamfer(surface_samples(mesh, 2048), p[:2048]) < (8e-4 if mesher == "undc" else 5e-4)


def test_meshing_refuses_what_it_cannot_mesh():
    with pytest.raises(InputError, match="unknown mesher"):
        mesh_cloud(np.zeros((100, 3)), "marching")
    with pytest.raises(InputError, match="too few"):
        mesh_cloud(np.zeros((5, 3)))


def test_emd_is_the_optimal_matching():
    a = np.random.default_rng(0).random((64, 3))
    assert emd(a, a[::-1]) == pytest.approx(0.0)
    assert emd(a, a + [0.1, 0, 0]) == pytest.approx(0.1)
    with pytest.raises(ValueError):
        emd(a, a[:10])


def test_shipped_weights_load_with_their_card():
    net = CompletionNet.load(MODELS_DIR / "completion.pt")
    assert (MODELS_DIR / "completion.md").is_file()
    m = net.card["metrics"]
    assert m["E_comp_cd"] < m["partial_cd"], "completion must beat its own input"


def test_a_floors_second_draw_shares_no_sample_with_the_first():
    rng = np.random.default_rng(0)
    first = rng.choice(8192, 2048, replace=False)
    second = floor_draw(8192, first, 2048, rng)
    assert len(second) == len(np.unique(second)) == 2048 and not np.isin(second, first).any()
    with pytest.raises(ValueError):  # too few samples left for a second draw
        floor_draw(3000, rng.choice(3000, 2048, replace=False), 2048, rng)
