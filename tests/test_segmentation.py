"""Segmentation: ground-truth pairs, the network and its ablations, the LeafSystem, the update."""

import dataclasses as dc

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from drake_recon.cli import main
from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError
from drake_recon.metrics import mean_iou, segmentation_accuracy
from drake_recon.objects.categories import generate
from perception.cloud_update import (CARRIED, PANEL_SEAM, PANEL_THICKNESS, Cloud, dominant_plane, door_fittings,
                                     labels_the_motion_allows, labels_the_rest_part_holds,
                                     masked_candidates, merge, opened_amount, panel_angle, part_cloud, start_labels_the_motion_allows,
                                     start_labels_the_panel_holds, undo_motion, update_static)
from perception.segmentation_data import (MOVING, REVEALED, STATIC, SegmentationDataConfig, build_dataset, built_with, make_pair,
                                         object_pairs)
from perception.segmentation_net import VARIANTS, VOTE_DRAWS, SegmentationNet, SegmentationNetConfig, vote
from perception.systems import SegmentationSystem, point_cloud
from perception.train_segmentation import MODEL_FILES, SegTrainConfig, lovasz_softmax, train
from perception.weights import lineage


@pytest.fixture(scope="module")
def pairs_data():
    return object_pairs("storage", 3, SegmentationDataConfig())  # a drawer and a door


def test_labels_follow_part_ids_and_interior_flags(pairs_data):
    d = pairs_data
    assert list(d["joint_type"]) == ["prismatic", "revolute"]
    for j, part in enumerate(d["part"]):
        pair = make_pair(d, j, np.random.default_rng(0), noise=None)
        assert pair.xyz0.shape == pair.xyz1.shape == (4096, 3)
        assert set(np.unique(pair.labels0)) == {STATIC, MOVING}
        assert (pair.labels1 == REVEALED).sum() > (5 if j == 0 else 500), "opening a part must reveal some interior"
        # The exact motion: the type flag and the axis direction as ground truth has them.
        T = d["T_NS"]
        true_dir = T[:3, :3] @ d["joint_direction"][j]
        assert pair.motion[0] == (1.0 if d["joint_type"][j] == "revolute" else 0.0)
        assert np.allclose(pair.motion[4:], true_dir / np.linalg.norm(true_dir), atol=1e-6)


def test_interior_already_in_the_updated_start_scan_is_not_new(pairs_data):
    d = pairs_data
    rest = make_pair(d, 1, np.random.default_rng(0), None)
    # C0 updated with the door's own opening: the door's points are gone, and what the
    # same opening reveals is already in C0, so (almost) nothing is new.
    again = make_pair(d, 1, np.random.default_rng(0), updated_with=1)
    assert (again.labels0 == MOVING).sum() == 0
    assert (again.labels1 == REVEALED).sum() < 0.05 * (rest.labels1 == REVEALED).sum()


def test_motion_noise_matches_its_configuration(pairs_data):
    rng = np.random.default_rng(1)
    T = pairs_data["T_NS"]
    true_dir = T[:3, :3] @ pairs_data["joint_direction"][1]
    true_dir /= np.linalg.norm(true_dir)
    angles = [np.degrees(np.arccos(np.clip(make_pair(pairs_data, 1, rng).motion[4:] @ true_dir, -1, 1))) for _ in range(40)]
    assert 0.5 < np.mean(angles) < 4.0  # the default 2-degree sigma


def test_opened_states_near_the_stop_take_the_share_asked_for(pairs_data):
    default = _shares(pairs_data)
    near = _shares(object_pairs("storage", 3, SegmentationDataConfig(near_stop_share=1.0)))
    assert min(default) < 0.75  # the default draw reaches below the last quarter of the range...
    assert min(near) >= 0.75  # ...and a share of 1 keeps every opened state in it


def test_a_dataset_keeps_its_settings_and_refuses_to_mix_two(tmp_path):
    build_dataset(tmp_path, SegmentationDataConfig(per_category=0, near_stop_share=0.5))
    assert built_with(tmp_path) == " --near-stop-share 0.5"  # what the model card names
    with pytest.raises(InputError, match="was built with"):
        build_dataset(tmp_path, SegmentationDataConfig(per_category=0))


def _shares(d) -> list[float]:
    """Each opened state's share of its joint's range."""
    parts = generate("storage", 3).parts
    return [d["opened"][j] / (parts[k].joint.upper - parts[k].joint.lower) for j, k in enumerate(d["part"])]


def test_metrics_on_hand_made_labels():
    true = np.array([0, 0, 1, 1, 2, 2])
    pred = np.array([0, 1, 1, 1, 2, 0])
    assert segmentation_accuracy(pred, true) == pytest.approx(4 / 6)
    assert mean_iou(pred, true, 3) == pytest.approx(np.mean([1 / 3, 2 / 3, 1 / 2]))
    assert mean_iou(np.zeros(4, int), np.zeros(4, int), 3) == 1.0  # absent labels do not count


def test_the_lovasz_loss_is_one_minus_the_miou_of_a_certain_prediction():
    true = torch.tensor([[0, 0, 1, 1, 2, 2]])
    pred = torch.tensor([[0, 1, 1, 1, 2, 0]])
    certain = 50.0 * torch.nn.functional.one_hot(pred, 3).float()
    assert lovasz_softmax(certain, true).item() == pytest.approx(1 - mean_iou(pred[0].numpy(), true[0].numpy(), 3), abs=1e-6)
    assert lovasz_softmax(50.0 * torch.nn.functional.one_hot(true, 3).float(), true).item() == pytest.approx(0.0, abs=1e-6)
    # A few points of a class weigh as much as many: one revealed point missed costs a third, like the figure.
    true = torch.tensor([[0] * 50 + [1] * 49 + [2]])
    missed = 50.0 * torch.nn.functional.one_hot(torch.tensor([[0] * 50 + [1] * 50]), 3).float()
    assert lovasz_softmax(missed, true).item() == pytest.approx((1 + 1 / 50) / 3, abs=1e-6)


@pytest.mark.parametrize("variant", VARIANTS)
def test_every_variant_labels_both_scans(pairs_data, variant):
    net = SegmentationNet(SegmentationNetConfig(variant=variant))
    y0, y1 = net.predict(make_pair(pairs_data, 0, np.random.default_rng(0)))
    assert y0.shape == y1.shape == (4096,)
    assert y0.max() <= 1 and y1.max() <= 2


def test_motion_changes_the_full_models_output_only(pairs_data):
    pair = make_pair(pairs_data, 0, np.random.default_rng(0))
    torch.manual_seed(0)
    other = dc.replace(pair, motion=np.array([1.0, 0, 0, 0, 0, 0, 1], np.float32))
    for variant, differs in (("full", True), ("wo_motion", False)):
        net = SegmentationNet(SegmentationNetConfig(variant=variant)).eval()
        t = [torch.tensor(a)[None] for a in (pair.xyz0, pair.normals0, pair.xyz1, pair.normals1)]
        a = net(*t, torch.tensor(pair.motion)[None])[0]
        b = net(*t, torch.tensor(other.motion)[None])[0]
        assert (not torch.allclose(a, b)) == differs


@pytest.fixture(scope="module")
def tiny_segmentation(tmp_path_factory):
    data = tmp_path_factory.mktemp("segdata")
    for seed in (3, 4):  # two objects: one trains, one validates
        np.savez_compressed(data / f"storage_{seed}.npz", **object_pairs("storage", seed, SegmentationDataConfig()))
    out = tmp_path_factory.mktemp("segmodel") / "seg.pt"
    card = train(SegTrainConfig(data=str(data), out=str(out), epochs=1, batch=2, threads=1), quiet=True)
    return out, card


def test_tiny_training_writes_weights_log_and_card(tiny_segmentation):
    out, card = tiny_segmentation
    assert out.is_file() and out.with_suffix(".csv").is_file() and out.with_suffix(".md").is_file()
    assert set(card["metrics"]) == {"mIoU_start", "mIoU_end", "A_seg_start", "A_seg_end"}
    assert 0 <= card["metrics"]["A_seg_start"] <= 1
    assert SegmentationNet.load(out).card["facts"]["data"].startswith("2 pairs of 1 training objects")


def test_a_fine_tune_goes_on_from_weights_and_says_so(tiny_segmentation, tmp_path):
    out, _ = tiny_segmentation
    data = SegmentationNet.load(out).card["config"]["train"]["data"]
    tuned = tmp_path / "tuned.pt"
    card = train(SegTrainConfig(data=data, out=str(tuned), epochs=1, batch=2, threads=1, init=str(out), lovasz_weight=1.0, lr=1e-4),
                 quiet=True)
    assert f"--init {out}" in card["facts"]["command"] and "--lovasz-weight 1" in card["facts"]["command"]
    assert card["facts"]["continued_from"].startswith(str(out))
    again = lineage(str(tuned), card["facts"])  # a fine-tune of this fine-tune names both runs before it
    assert again.startswith(f"{tuned}, trained by `drake-recon train segmentation") and f"that one continued from {out}" in again
    before = out.with_suffix(".csv").read_text().splitlines()
    rows = tuned.with_suffix(".csv").read_text().splitlines()
    assert len(rows) == 2 * len(before) - 1  # the earlier curve, then this one's
    first, last = rows[1].split(","), rows[-1].split(",")
    assert first[4] == "" and 0 < float(last[4]) < 1 and 0 < float(last[5]) < 1  # both scans' Lovász terms, from this run on
    assert int(last[0]) == 1 and float(last[-1]) > float(first[-1])
    with pytest.raises(InputError, match="variant"):
        train(SegTrainConfig(data=data, out=str(tmp_path / "x.pt"), variant="baseline", epochs=1, init=str(out)), quiet=True)


def test_an_oversampled_category_is_drawn_that_many_times_an_epoch(tiny_segmentation, tmp_path):
    out, _ = tiny_segmentation
    data = SegmentationNet.load(out).card["config"]["train"]["data"]
    x3 = tmp_path / "x3.pt"
    card = train(SegTrainConfig(data=data, out=str(x3), epochs=1, batch=2, threads=1, oversample=(("storage", 3),)), quiet=True)
    steps = {w: len(w.with_suffix(".csv").read_text().splitlines()) - 1 for w in (out, x3)}
    assert steps[x3] == 3 * steps[out]
    assert "--oversample storage=3" in card["facts"]["command"]


def test_leaf_system_labels_every_point_of_the_whole_scans(tiny_segmentation, pairs_data):
    net = SegmentationNet.load(tiny_segmentation[0])
    system = SegmentationSystem(net, seed=3)
    context = system.CreateDefaultContext()
    pair = make_pair(pairs_data, 1, np.random.default_rng(0), n_points=None)
    assert len(pair.xyz0) > 4096 and len(pair.xyz1) > 4096
    system.GetInputPort("start_cloud").FixValue(context, point_cloud(pair.xyz0, pair.normals0))
    system.GetInputPort("end_cloud").FixValue(context, point_cloud(pair.xyz1, pair.normals1))
    system.GetInputPort("motion").FixValue(context, pair.motion.astype(float))
    y0 = system.GetOutputPort("start_labels").Eval(context)
    y1 = system.GetOutputPort("end_labels").Eval(context)
    assert y0.shape == (len(pair.xyz0),) and y1.shape == (len(pair.xyz1),)
    p0, p1 = net.label_scans(pair, np.random.default_rng(3), VOTE_DRAWS)
    assert np.array_equal(y0, p0) and np.array_equal(y1, p1)


def test_one_draw_of_a_pair_of_the_networks_size_is_its_own_answer(tiny_segmentation, pairs_data):
    net = SegmentationNet.load(tiny_segmentation[0])
    pair = make_pair(pairs_data, 0, np.random.default_rng(0))
    for a, b in zip(net.label_scans(pair, np.random.default_rng(0), draws=1), net.predict(pair)):
        assert np.array_equal(a, b)


def test_the_vote_averages_a_points_own_answers_and_borrows_only_where_it_has_none():
    xyz = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0], [4.4, 0, 0]])
    drawn = [np.array([0, 1, 2]), np.array([2, 3, 4])]
    probabilities = [np.array([[1.0, 0], [0.9, 0.1], [0.8, 0.2]]), np.array([[0.0, 1], [0.3, 0.7], [0.4, 0.6]])]
    p = vote(xyz, drawn, probabilities)
    assert np.allclose(p[2], [0.4, 0.6])  # held by both draws: their mean
    assert np.allclose(p[:2], probabilities[0][:2]) and np.allclose(p[3:5], probabilities[1][1:])
    assert np.allclose(p[5], p[4])  # held by none: its nearest drawn point's


def test_bad_input_is_refused(tiny_segmentation, pairs_data, tmp_path, capsys):
    net = SegmentationNet.load(tiny_segmentation[0])
    pair = make_pair(pairs_data, 0, np.random.default_rng(0))
    with pytest.raises(InputError, match="at least"):
        net.predict(dc.replace(pair, xyz1=pair.xyz1[:10], normals1=pair.normals1[:10]))
    with pytest.raises(InputError, match="motion vector"):
        net.predict(dc.replace(pair, motion=np.zeros(6, np.float32)))
    with pytest.raises(InputError, match="unknown segmentation variant"):
        SegmentationNet(SegmentationNetConfig(variant="nope"))
    assert main(["train", "segmentation", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "m.pt")]) == 2
    assert "drake-recon data segmentation" in capsys.readouterr().err
    with pytest.raises(InputError, match="train segmentation"):
        SegmentationNet.load(tmp_path / "absent.pt")


def test_undo_motion_inverts_a_door_swing_and_a_drawer_pull():
    rng = np.random.default_rng(0)
    rest = Cloud(rng.random((100, 3)), np.tile([1.0, 0, 0], (100, 1)))
    origin, axis, angle = np.array([0.2, 0.1, 0.0]), np.array([0, 0, 1.0]), 0.7
    R = Rotation.from_rotvec(angle * axis).as_matrix()
    opened = Cloud((rest.points - origin) @ R.T + origin, rest.normals @ R.T)
    back = undo_motion(opened, "revolute", origin, axis, angle)
    assert np.allclose(back.points, rest.points) and np.allclose(back.normals, rest.normals)
    pulled = Cloud(rest.points + 0.3 * np.array([1.0, 0, 0]), rest.normals)
    assert np.allclose(undo_motion(pulled, "prismatic", origin, [2.0, 0, 0], 0.3).points, rest.points)


def test_the_opened_amount_comes_from_the_scans_when_the_part_swung_on():
    rng = np.random.default_rng(1)
    door = np.column_stack([np.zeros(400), rng.uniform(0, 0.5, 400), rng.uniform(0, 0.8, 400)])  # a panel, hinge on z at y = 0
    c0 = Cloud(door, np.tile([-1.0, 0, 0], (400, 1)))
    R = Rotation.from_rotvec([0, 0, -1.1]).as_matrix()  # it stood open by 1.1 rad at the scan; the cup saw 0.99
    c1 = Cloud(door @ R.T, c0.normals @ R.T)
    labels = np.full(400, MOVING)
    amount = opened_amount(c0, labels, c1, labels, "revolute", np.zeros(3), np.array([0, 0, -1.0]), 0.99)
    assert amount == pytest.approx(1.1, abs=np.deg2rad(1.0))
    # A part with no panel in it (a bin that swings out) gets its amount by matching the points.
    bin_ = rng.uniform([0.05, 0.05, 0.0], [0.4, 0.5, 0.8], (400, 3))
    amount = opened_amount(Cloud(bin_, c0.normals), labels, Cloud(bin_ @ R.T, c0.normals), labels, "revolute", np.zeros(3),
                           np.array([0, 0, -1.0]), 0.99)
    assert amount == pytest.approx(1.1, abs=np.deg2rad(1.0))
    # Where the scans cannot tell (too few points), the cup's figure stands.
    assert opened_amount(c0, labels * 0, c1, labels, "revolute", np.zeros(3), np.array([0, 0, -1.0]), 0.99) == 0.99


def test_a_door_seen_from_its_two_faces_takes_the_turn_of_its_panel():
    """C0 saw the door's outer face, C1 (opened) only its inner face 2 cm behind: matching the points pulls
    one face onto the other (72.3 degrees for the true 68.8), the panel's plane turns by the true angle."""
    rng = np.random.default_rng(2)
    face = np.column_stack([np.zeros(600), rng.uniform(0, 0.5, 600), rng.uniform(0, 0.8, 600)])
    c0 = Cloud(face + rng.normal(0, 0.001, face.shape), np.tile([-1.0, 0, 0], (600, 1)))
    R = Rotation.from_rotvec([0, 0, -1.2]).as_matrix()
    inner = face + [0.02, 0, 0]
    c1 = Cloud(inner @ R.T + rng.normal(0, 0.001, face.shape), np.tile([1.0, 0, 0], (600, 1)) @ R.T)
    labels = np.full(600, MOVING)
    cup = 1.2 - np.deg2rad(5.0)
    assert opened_amount(c0, labels, c1, labels, "revolute", np.zeros(3), np.array([0, 0, -1.0]), cup) == pytest.approx(1.2, abs=np.deg2rad(0.5))
    # A cloud with no panel in it (points through a volume) leaves the angle to the matching.
    assert panel_angle(rng.random((600, 3)), c1.points, np.array([0, 0, -1.0]), cup) is None


def test_the_part_cloud_drops_static_points_mislabelled_as_moving():
    rng = np.random.default_rng(2)
    door = np.column_stack([np.zeros(400), rng.uniform(0, 0.5, 400), rng.uniform(0, 0.8, 400)])
    R = Rotation.from_rotvec([0, 0, -1.9]).as_matrix()
    shelf = np.column_stack([rng.uniform(-0.5, -0.1, 60), rng.uniform(0.1, 0.4, 60), np.full(60, 0.4)])  # inside, dense
    c0 = Cloud(door, np.tile([1.0, 0, 0], (400, 1)))
    c1 = Cloud(np.vstack([door @ R.T, shelf]), np.tile([1.0, 0, 0], (460, 1)))
    part = part_cloud(c0, np.full(400, MOVING), c1, np.full(460, MOVING), "revolute", np.zeros(3), [0, 0, -1.0], 1.9)
    assert np.abs(part.points[:, 0]).max() < 0.01  # the door's points only: the shelf, carried 1.9 rad back, is gone
    assert len(part) > 400


def test_a_doors_bins_deeper_than_the_completions_input_join_its_output():
    rng = np.random.default_rng(5)
    # A fridge door at rest: its front at x = 0.05 (P0), hinged on the z axis at the origin; a bin 10 cm behind the front.
    front = np.column_stack([np.full(400, 0.05), rng.uniform(0, 0.5, 400), rng.uniform(0, 0.8, 400)])
    inner = front - [0.04, 0, 0]  # a 4 cm door
    bin_ = np.column_stack([rng.uniform(-0.07, -0.05, 200), rng.uniform(0.05, 0.45, 200), np.full(200, 0.3)])
    body = np.column_stack([rng.uniform(-0.6, 0.0, 300), np.full(300, -0.05), rng.uniform(0, 0.8, 300)])  # a side wall
    c0 = Cloud(np.vstack([front, body]), np.tile([1.0, 0, 0], (700, 1)))
    labels0 = np.r_[np.full(400, MOVING), np.full(300, STATIC)]
    R = Rotation.from_rotvec([0, 0, 1.6]).as_matrix()
    shelf = np.column_stack([rng.uniform(-0.5, -0.1, 60), rng.uniform(0.1, 0.4, 60), np.full(60, 0.4)])  # mislabelled
    c1 = Cloud(np.vstack([inner @ R.T, bin_ @ R.T, shelf]), np.tile([1.0, 0, 0], (660, 1)))
    args = (c0, labels0, c1, np.full(660, MOVING), "revolute", np.zeros(3), [0, 0, 1.0], 1.6)
    merged = part_cloud(*args)
    assert merged.points[:, 0].min() > 0.0  # the completion's input: the door's two faces, the bin 10-12 cm behind the front cut
    fittings = door_fittings(*args, merged)
    assert len(fittings) > 150 and np.all((fittings[:, 0] > -0.071) & (fittings[:, 0] < -0.049))  # the bin, and nothing else
    assert np.abs(fittings[:, 2] - 0.3).max() < 1e-9  # the shelf, swung a metre away, stays out
    assert len(door_fittings(c0, labels0, c1, np.full(660, MOVING), "prismatic", np.zeros(3), [1.0, 0, 0], 0.1, merged)) == 0


def test_the_part_cloud_keeps_a_drawer_inside_the_object_at_rest():
    rng = np.random.default_rng(3)
    # C0: a cabinet 0.5 deep (front at x = 0, back wall at x = -0.5); its drawer's front is P0.
    front = np.column_stack([np.zeros(300), rng.uniform(0, 0.5, 300), rng.uniform(0.3, 0.5, 300)])
    back = np.column_stack([np.full(300, -0.5), rng.uniform(0, 0.5, 300), rng.uniform(0, 0.8, 300)])
    c0 = Cloud(np.vstack([front, back]), np.tile([1.0, 0, 0], (600, 1)))
    labels0 = np.r_[np.full(300, MOVING), np.full(300, STATIC)]
    # C1: the drawer pulled 0.4 out, its floor seen; the cavity it left, 10-40 cm deep, labelled moving too.
    floor = np.column_stack([rng.uniform(-0.05, 0.4, 300), rng.uniform(0, 0.5, 300), np.full(300, 0.3)])
    cavity = np.column_stack([rng.uniform(-0.4, -0.1, 100), rng.uniform(0, 0.5, 100), np.full(100, 0.28)])
    # and a shelf below the drawer, inside the cabinet, carried back into the cabinet but under the front.
    shelf = np.column_stack([rng.uniform(0.0, 0.3, 100), rng.uniform(0, 0.5, 100), np.full(100, 0.1)])
    c1 = Cloud(np.vstack([front + [0.4, 0, 0], floor, cavity, shelf]), np.tile([0, 0, 1.0], (800, 1)))
    part = part_cloud(c0, labels0, c1, np.full(800, MOVING), "prismatic", np.zeros(3), [1.0, 0, 0], 0.4)
    assert part.points[:, 0].min() > -0.5  # the cavity, carried behind the back wall, is gone
    assert part.points[:, 2].min() > 0.25  # the shelf, below the front's outline, too
    assert part.points[:, 0].min() < -0.4  # the drawer's floor, deep behind its front, stays
    assert len(part) > 550


def test_c1_points_a_drawer_cannot_have_carried_are_taken_off_it():
    rng = np.random.default_rng(4)
    # C0: a table 0.6 deep (x from -0.3 to 0.3), its drawer's front at x = 0.3; a rail at the slot's back, seen at rest.
    front = np.column_stack([np.full(300, 0.3), rng.uniform(0, 0.5, 300), rng.uniform(0.6, 0.7, 300)])
    top = np.column_stack([rng.uniform(-0.3, 0.3, 600), rng.uniform(-0.5, 0.5, 600), np.full(600, 0.75)])
    rail = np.column_stack([np.full(50, -0.25), rng.uniform(0, 0.5, 50), np.full(50, 0.6)])
    c0 = Cloud(np.vstack([front, top, rail]), np.tile([1.0, 0, 0], (950, 1)))
    # C1: the drawer pulled 0.3 out: its front, its floor 0.5 deep; the slot's back it uncovered, and the rail, all labelled moving.
    floor = np.column_stack([rng.uniform(-0.2, 0.3, 300), rng.uniform(0, 0.5, 300), np.full(300, 0.62)]) + [0.3, 0, 0]
    slot = np.column_stack([rng.uniform(-0.28, -0.2, 80), rng.uniform(0, 0.5, 80), np.full(80, 0.6)])
    c1 = Cloud(np.vstack([front + [0.3, 0, 0], floor, slot, rail]), np.tile([0, 0, 1.0], (730, 1)))
    labels1 = np.full(730, MOVING)
    labels, n_off = labels_the_motion_allows(c0, c1, labels1, "prismatic", np.zeros(3), [1.0, 0, 0], 0.3)
    assert (labels[:600] == MOVING).all()  # the drawer, moved back, lies inside the table
    assert n_off == 130
    assert (labels[600:680][np.abs(slot[:, 0] + 0.25) > 0.02] == REVEALED).all()  # the slot: nothing of C0 near it
    assert (labels[680:] == STATIC).all()  # the rail: C0 saw it there
    assert (labels1 == MOVING).all()  # the network's labels are left as they were
    # A door's rest pose is the network's: its points move by the angle's error times their reach.
    door_labels, n_door = labels_the_motion_allows(c0, c1, labels1, "revolute", np.zeros(3), [0, 0, 1.0], 1.5)
    assert n_door == 0 and (door_labels == MOVING).all()


def test_c1_points_the_inverse_motion_puts_on_the_door_at_rest_are_put_on_it():
    rng = np.random.default_rng(6)
    hinge, axis, angle = np.array([0.3, 0.0, 0.0]), np.array([0, 0, -1.0]), 1.4
    turn = Rotation.from_rotvec(angle * axis).as_matrix()
    # C0: a door's front at x = 0.3 (y 0-0.5, z 0.2-0.9, hinge at y = 0), a side wall at y = -0.02, and a neighbour's side
    # standing 2.5 cm past where the door's front turns to, all labelled as they are.
    door = np.column_stack([np.full(1000, 0.3), rng.uniform(0, 0.5, 1000), rng.uniform(0.2, 0.9, 1000)])
    wall = np.column_stack([rng.uniform(-0.3, 0.3, 300), np.full(300, -0.02), rng.uniform(0.2, 0.9, 300)])
    neighbour = (door[:200] + [0.025, 0, 0] - hinge) @ turn.T + hinge
    c0 = Cloud(np.vstack([door, wall, neighbour]), np.tile([1.0, 0, 0], (1500, 1)))
    labels0 = np.r_[np.full(1000, MOVING), np.full(500, STATIC)]
    # C1: the door turned 1.4 rad out, its front labelled moving and its inner face, 2 cm behind, static; the wall and the
    # neighbour where they were; a shelf inside.
    front = (door - hinge) @ turn.T + hinge
    inner = (door - [0.02, 0, 0] - hinge) @ turn.T + hinge
    shelf = np.column_stack([rng.uniform(-0.25, 0.25, 200), rng.uniform(0.02, 0.48, 200), np.full(200, 0.5)])
    c1 = Cloud(np.vstack([front, inner, wall, neighbour, shelf]), np.tile([0, 1.0, 0], (2700, 1)))
    labels1 = np.r_[np.full(1000, MOVING), np.full(1500, STATIC), np.full(200, REVEALED)]
    labels, n_on = labels_the_rest_part_holds(c0, labels0, c1, labels1, "revolute", hinge, axis, angle)
    # The inner face but for its strip at the hinge, carried less than CARRIED: the turn's chord at its distance from the hinge.
    away = 2 * np.hypot(0.02, door[:, 1]) * np.sin(angle / 2) > CARRIED
    assert (labels[1000:2000][away] == MOVING).all() and n_on == away.sum() > 700
    assert (labels[1000:2000][~away] == STATIC).all()
    # The wall, the neighbour (the inverse motion puts it on the door, but C0 saw it in its place) and the shelf keep theirs.
    assert (labels[2000:] == labels1[2000:]).all()
    assert (labels1[1000:2000] == STATIC).all()  # the network's labels are left as they were
    # Without P0 (C0 labelled all static) there is no part at rest to hold anything.
    kept, n_kept = labels_the_rest_part_holds(c0, np.full(1500, STATIC), c1, labels1, "revolute", hinge, axis, angle)
    assert n_kept == 0 and (kept == labels1).all()


def test_c0_points_outside_the_opened_drawers_outline_are_taken_off_it():
    rng = np.random.default_rng(5)
    # C0: a drawer's front at x = 0.3 (z 0.6-0.7) over a door (z 0.2-0.58); the network took the door's top 7 cm for the drawer.
    drawer = np.column_stack([np.full(300, 0.3), rng.uniform(0, 0.5, 300), rng.uniform(0.6, 0.7, 300)])
    door = np.column_stack([np.full(400, 0.3), rng.uniform(0, 0.5, 400), rng.uniform(0.2, 0.58, 400)])
    c0 = Cloud(np.vstack([drawer, door]), np.tile([1.0, 0, 0], (700, 1)))
    labels0 = np.r_[np.full(300, MOVING), np.where(door[:, 2] > 0.51, MOVING, STATIC)]
    # C1: the drawer pulled 0.3 out, its front and floor labelled moving; the door where it was, static.
    floor = np.column_stack([rng.uniform(-0.2, 0.3, 300), rng.uniform(0, 0.5, 300), np.full(300, 0.62)]) + [0.3, 0, 0]
    c1 = Cloud(np.vstack([drawer + [0.3, 0, 0], floor, door]), np.tile([1.0, 0, 0], (1000, 1)))
    labels1 = np.r_[np.full(600, MOVING), np.full(400, STATIC)]
    labels, n_off = start_labels_the_motion_allows(c0, labels0, c1, labels1, "prismatic", [1.0, 0, 0])
    assert (labels[:300] == MOVING).all()  # the drawer's own front stays on it
    strip = door[:, 2] > 0.51
    far = strip & (door[:, 2] < 0.6 - 0.021)  # more than the margin below the opened front's outline
    assert (labels[300:][far] == STATIC).all() and n_off >= far.sum() > 50
    assert (labels[300:][~strip] == STATIC).all() and (labels0[300:][strip] == MOVING).all()  # the network's labels are left as they were
    # An opened state that shows under half of the drawer (here its front's top 2 cm) says nothing of C0's labels.
    top = np.r_[drawer[:, 2] > 0.68, np.zeros(700, bool)]
    same, n_same = start_labels_the_motion_allows(c0, labels0, c1, np.where(top, MOVING, STATIC), "prismatic", [1.0, 0, 0])
    assert n_same == 0 and (same == labels0).all()
    # A door opened can turn its outer face from every camera: its rest labels are the network's.
    door_labels, n_door = start_labels_the_motion_allows(c0, labels0, c1, labels1, "revolute", [0, 0, 1.0])
    assert n_door == 0 and (door_labels == labels0).all()


def test_c0_points_on_a_doors_panel_inside_its_outlines_are_put_on_it():
    rng = np.random.default_rng(7)
    # C0: a door's front at x = 0.3 (y 0-0.5, z 0.2-0.9, hinge at y = 0) under a drawer's front in the same plane (z 0.92-1.1);
    # the network left a band across the door (z 0.5-0.6) static and put 5 points of the drawer on the door.
    door = np.column_stack([np.full(1200, 0.3), rng.uniform(0, 0.5, 1200), rng.uniform(0.2, 0.9, 1200)])
    drawer = np.column_stack([np.full(300, 0.3), rng.uniform(0, 0.5, 300), rng.uniform(0.92, 1.1, 300)])
    frame = np.column_stack([rng.uniform(0.0, 0.3, 200), np.full(200, -0.02), rng.uniform(0.2, 0.9, 200)])  # a side wall
    points = np.vstack([door, drawer, frame]) + rng.normal(0, 0.003, (1700, 3)) * [1, 0, 0]
    c0 = Cloud(points, np.tile([1.0, 0, 0], (1700, 1)))
    band = (door[:, 2] > 0.5) & (door[:, 2] < 0.6)
    stray = np.zeros(300, bool)
    stray[:5] = True
    labels0 = np.r_[np.where(band, STATIC, MOVING), np.where(stray, MOVING, STATIC), np.full(200, STATIC)]
    # C1: the door turned 1.4 rad about its hinge (z axis through (0.3, 0)), its inner face 2 cm behind the front seen, all moving.
    hinge, axis, angle = np.array([0.3, 0.0, 0.0]), np.array([0, 0, 1.0]), 1.4
    inner = door - [0.02, 0, 0]
    opened = (inner - hinge) @ Rotation.from_rotvec(angle * axis).as_matrix().T + hinge
    c1 = Cloud(np.vstack([opened, drawer, frame]), np.tile([0, 1.0, 0], (1700, 1)))
    labels1 = np.r_[np.full(1200, MOVING), np.full(500, STATIC)]
    labels, n_on = start_labels_the_panel_holds(c0, labels0, c1, labels1, "revolute", hinge, axis, angle)
    clear_of_seam = band & (door[:, 1] > PANEL_SEAM + 0.005) & (door[:, 1] < 0.5 - PANEL_SEAM - 0.005)
    assert (labels[:1200][clear_of_seam] == MOVING).all() and clear_of_seam.sum() <= n_on <= band.sum()  # the band is the door's again
    assert (labels[:1200][~band] == MOVING).all() and clear_of_seam.sum() > 100  # but for its ends at the seam
    assert (labels[1200:] == labels0[1200:]).all()  # the drawer and the wall keep their labels: outside the opened door's outline
    # With the opened door's outline a sliver (C1 showed little of it), the rest labels stay the network's.
    few = np.r_[door[:, 1] < 0.02, np.zeros(500, bool)]
    same, n_same = start_labels_the_panel_holds(c0, labels0, c1, np.where(few, MOVING, STATIC), "revolute", hinge, axis, angle)
    assert (same[1200:1500] == labels0[1200:1500]).all() and ((same != labels0) <= np.r_[band, np.zeros(500, bool)]).all()
    assert n_same < band.sum() / 4
    # P1 moved back nowhere near the panel (mislabelled, or a fit far off): no outline, nothing put on it.
    far = np.column_stack([rng.uniform(2.2, 2.4, 100), np.zeros(100), rng.uniform(0.2, 0.9, 100)])
    kept, n_kept = start_labels_the_panel_holds(c0, labels0, Cloud(far, np.tile([0, 1.0, 0], (100, 1))), np.full(100, MOVING),
                                                "revolute", hinge, axis, angle)
    assert n_kept == 0 and (kept == labels0).all()
    # A drawer's rest labels are ``start_labels_the_motion_allows``'s.
    drawer_labels, n_drawer = start_labels_the_panel_holds(c0, labels0, c1, labels1, "prismatic", hinge, [1.0, 0, 0], 0.3)
    assert n_drawer == 0 and (drawer_labels == labels0).all()


def test_update_removes_the_part_adds_the_revealed_interior_and_deduplicates():
    c0 = Cloud(np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]), np.tile([0, 0, 1.0], (3, 1)))
    c1 = Cloud(np.array([[0.001, 0, 0], [5.0, 0, 0], [3.0, 0, 0]]), np.tile([0, 1.0, 0], (3, 1)))
    new = update_static(c0, np.array([STATIC, MOVING, STATIC]), c1, np.array([REVEALED, MOVING, REVEALED]))
    assert sorted(new.points[:, 0].tolist()) == [0.0, 2.0, 3.0]  # the duplicate at 0 kept C0's point
    assert np.allclose(new.normals[new.points[:, 0] == 0.0], [0, 0, 1])
    merged = merge(c0, c0)
    assert len(merged) == 3
    part = part_cloud(c0, np.array([STATIC, MOVING, STATIC]), c1, np.array([STATIC, MOVING, STATIC]), "prismatic",
                      np.zeros(3), [1.0, 0, 0], 4.0)
    assert sorted(part.points[:, 0].tolist()) == [1.0]  # C1's drawer point moved back onto C0's


def test_the_mask_takes_the_part_and_its_seam_not_its_neighbour():
    # Two drawer fronts one above the other (x = 0), the upper one reconstructed; the segmentation
    # labelled its lowest row static.
    y, z = np.meshgrid(np.linspace(0, 0.4, 41), np.linspace(0, 0.4, 41))
    front = np.column_stack([np.zeros(y.size), y.ravel(), z.ravel()])
    c0 = Cloud(front, np.tile([1.0, 0, 0], (len(front), 1)))
    upper = front[:, 2] > 0.2
    labels = np.where(upper & (front[:, 2] > 0.215), MOVING, STATIC)
    kept = masked_candidates(np.ones(len(front), bool), front, c0, labels, c0.subset(labels == MOVING))
    assert front[kept, 2].max() < 0.2  # the row left static lay within the seam's margin
    assert np.count_nonzero(kept) > 0.95 * np.count_nonzero(~upper)  # the lower front stays
    # What an earlier mask took out stays out.
    assert not np.any(masked_candidates(~upper, front, c0, np.full(len(front), STATIC), Cloud(front[:1] + 9.0, front[:1])) & upper)


@pytest.mark.parametrize("variant", list(MODEL_FILES))
def test_shipped_weights_load_with_their_card(variant):
    net = SegmentationNet.load(MODELS_DIR / MODEL_FILES[variant])
    assert net.config.variant == variant
    assert (MODELS_DIR / MODEL_FILES[variant]).with_suffix(".md").is_file()
    if variant == "full":
        assert net.card["metrics"]["A_seg_start"] > 0.9 and net.card["metrics"]["mIoU_end"] > 0.8


def test_the_dominant_plane_is_one_face_of_a_panel_and_the_same_every_time():
    """A panel seen from both faces 2 cm apart, with a handle's points standing out: the plane is one face,
    refitted to it, and the same on every call (Open3D's seeded RANSAC was not, under load)."""
    rng = np.random.default_rng(3)
    normal = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    u, v = np.array([-np.sin(0.3), np.cos(0.3), 0.0]), np.array([0.0, 0.0, 1.0])
    face = rng.uniform(0, 0.5, (900, 1)) * u + rng.uniform(0, 0.8, (900, 1)) * v
    back = rng.uniform(0, 0.5, (300, 1)) * u + rng.uniform(0, 0.8, (300, 1)) * v - 0.02 * normal
    handle = 0.25 * u + rng.uniform(0.3, 0.5, (60, 1)) * v + 0.04 * normal
    points = np.concatenate([face, back, handle]) + rng.normal(0, 0.002, (1260, 3))
    found, inliers = dominant_plane(points, PANEL_THICKNESS)
    assert np.degrees(np.arccos(abs(found @ normal))) < 0.5 and 700 < inliers.sum() < 950  # the front face, not the back
    assert inliers[:900].mean() > 0.9 and not inliers[900:].any()
    again = dominant_plane(points, PANEL_THICKNESS)
    assert np.array_equal(found, again[0]) and np.array_equal(inliers, again[1])
