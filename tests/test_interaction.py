import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from drake_recon.cli import main
from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError
from drake_recon.metrics import n_executed
from perception.action_selection import PART_MASK_MARGIN, SelectionConfig, best_candidate, hot_count, should_stop
from perception.backbone import BackboneConfig, PointBackbone, ball_query
from perception.interaction_data import InteractionDataConfig, object_states
from perception.interaction_net import InteractionNet, InteractionNetConfig
from perception.interaction_rules import cone_directions, on_face, raw_scores
from perception.systems import InteractionSystem, point_cloud
from perception.train_interaction import TrainConfig, calibrate_T_a, train, warm_start


def test_cone_directions_stay_in_the_cone_per_point():
    rng = np.random.default_rng(0)
    normals = np.array([[1.0, 0, 0], [0, 0, 1.0]])
    d = cone_directions(normals, 50, rng)
    assert d.shape == (2, 50, 3)
    assert np.allclose(np.linalg.norm(d, axis=-1), 1)
    cos = np.einsum("nkc,nc->nk", d, normals)
    assert cos.min() >= np.cos(np.deg2rad(22.5)) - 1e-9 and np.allclose(d[:, 0], normals)


def test_revolute_rule_prefers_the_far_edge_and_the_tangent():
    pts = np.array([[0.0, 0.1, 0], [0.0, 0.5, 0]])  # hinge along z through the origin
    dirs = np.array([[-1.0, 0, 0], [0, 1.0, 0]])  # tangent (z x y: the opening sense) vs radial
    s = raw_scores(pts, dirs, "revolute", [0, 0, 0], [0, 0, 1])
    assert s[1, 0] > s[0, 0] > 0  # farther from the axis scores higher
    assert s[1, 1] < 0 < s[1, 0]  # pulling along the radius does not turn the door


@pytest.fixture(scope="module")
def states():
    return object_states("storage", 1, InteractionDataConfig(masked_states=1))


def test_labels_are_zero_on_the_static_body_and_when_masked(states):
    rest = states["scores"][0].astype(float)
    ids = states["part_ids"][0]
    assert rest[ids == 0].max() == 0.0
    assert (rest.max(1)[ids > 0] > 0.8).sum() >= 30  # the door alone keeps the loop going
    assert 0 < (rest.max(1)[ids > 0] > 0).mean() < 1  # the handle and the edges score 0: the cup cannot seal there
    masked = states["scores"][1].astype(float)
    assert masked.max() == 0.0 and not np.isin(states["part_ids"][1], [1]).any()  # a one-door cabinet, door masked
    assert states["xyz"].min() > -0.05 and states["xyz"].max() < 1.05


def test_a_masked_state_is_the_rest_scan_less_the_part_and_its_seam_as_the_loop_masks_it(states):
    Ti = np.linalg.inv(states["T_NS"])
    world = states["xyz"].astype(float) @ Ti[:3, :3].T + Ti[:3, 3]
    door = world[0][states["part_ids"][0] == 1]
    gap = cKDTree(door).query(world[1])[0]
    assert gap.min() >= PART_MASK_MARGIN  # no seam left for a pull, nor the cabinet's inside that the door hid
    assert cKDTree(world[0]).query(world[1])[0].max() < 0.05  # every point is the rest scan's (FPS draws differ)


def test_backbone_gives_every_point_a_feature_and_ball_query_respects_the_radius():
    torch.manual_seed(0)
    net = PointBackbone(BackboneConfig())
    xyz = torch.rand(2, 1024, 3)
    f = net(xyz, torch.cat([xyz, xyz], -1))
    assert f.shape == (2, 1024, 64) and torch.isfinite(f).all()
    idx = ball_query(xyz[:, :10], xyz, 0.05, 16)
    d = (torch.gather(xyz, 1, idx.reshape(2, -1, 1).expand(-1, -1, 3)).reshape(2, 10, 16, 3) - xyz[:, :10, None]).norm(dim=-1)
    assert (d <= 0.05 + 1e-6).all()


def test_the_cup_aims_at_the_face_around_a_point_not_at_a_noisy_point():
    rng = np.random.default_rng(0)
    g = np.arange(0.0, 0.2, 0.015)
    face = np.column_stack([*(a.ravel() for a in np.meshgrid(g, g)), rng.normal(0, 0.007, g.size**2)])  # the sensor's noise at 2.6 m
    out = np.array([[0.1, 0.1, 0.021]])  # a point standing 2.1 cm off its face (storage seed 0's door)
    lone = np.array([[0.5, 0.5, 0.3]])
    points = np.concatenate([face, out, lone])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1)) + rng.normal(0, 0.05, (len(points), 3))
    assert abs(on_face(points, normals, out[0])[2]) < 0.007
    assert np.allclose(on_face(points, normals, lone[0]), lone[0])  # no patch to tell a plane: as it is


def test_selection_drops_near_failures_and_terminates():
    pts = np.array([[0.0, 0, 0], [0.03, 0, 0], [0.2, 0, 0]])
    I = np.array([0.9, 0.85, 0.5])
    cfg = SelectionConfig()
    assert best_candidate(pts, I, [], cfg) == 0
    assert best_candidate(pts, I, [pts[0]], cfg) == 2  # the second lies within r = 0.05 m of the failure
    assert best_candidate(pts, I, [pts[0], pts[2]], cfg) is None
    assert should_stop(29, cfg, 1, 1) and not should_stop(30, cfg, 1, 1)
    assert not should_stop(0, cfg, 0, 0)  # the first map always gets its best pull
    # Until a part is found the best candidate gets blind_pulls (2) executed pulls, however cold the map ...
    assert not should_stop(0, cfg, 1, 0) and should_stop(0, cfg, 2, 0)
    # ... and a candidate no base pose reached was skipped, not executed: it does not use a pull up.
    skipped = [{"executed": False}]
    assert not should_stop(0, cfg, n_executed(skipped + [{}]), 0) and should_stop(0, cfg, n_executed(skipped + [{}, {}]), 0)
    # A lone spike among cold points loses to a patch that is warm all over: the cup seals on a patch.
    patch = np.column_stack([np.linspace(0.5, 0.58, 9), np.zeros(9), np.zeros(9)])
    spike = np.column_stack([np.linspace(0.0, 0.08, 9), np.zeros(9), np.zeros(9)])
    I_sp = np.r_[np.full(9, 0.3), np.full(9, 0.01)]
    I_sp[13] = 0.6
    assert best_candidate(np.r_[patch, spike], I_sp, [], cfg) < 9
    hot = np.column_stack([np.linspace(0.0, 0.2, 40), np.zeros(40), np.zeros(40)])  # 40 hot points 5.1 mm apart
    assert hot_count(hot, np.full(40, 0.9), [], cfg) == 40
    assert hot_count(hot, np.full(40, 0.9), [hot[20]], cfg) == 21  # a failed pull drops its neighbours from the count


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory, states):
    root = tmp_path_factory.mktemp("interaction")
    for name in ("storage_1", "storage_2"):
        np.savez_compressed(root / f"{name}.npz", **states)
    card = train(TrainConfig(data=str(root), out=str(root / "m.pt"), epochs_critic=1, epochs_joint=1, batch=2), quiet=True)
    return root / "m.pt", card


def test_training_writes_weights_log_and_card(tiny_model):
    path, card = tiny_model
    assert path.is_file() and path.with_suffix(".csv").is_file() and "Validation" in path.with_suffix(".md").read_text()
    lines = path.with_suffix(".csv").read_text().splitlines()
    assert lines[0].startswith("phase") and any(l.startswith("joint") for l in lines[1:])
    assert set(card["metrics"]) == {"critic_mse", "proposal_1_minus_cos", "top_point_good", "termination_correct",
                                    "T_a_calibrated", "termination_correct_calibrated"}
    assert card["metrics"]["termination_correct_calibrated"] >= card["metrics"]["termination_correct"]


def test_weights_trained_without_the_global_context_warm_start_it_unchanged(tmp_path, states):
    torch.manual_seed(0)
    plain = InteractionNet(InteractionNetConfig(global_context=False))
    plain.save(tmp_path / "plain.pt", {})
    net = warm_start(str(tmp_path / "plain.pt"))
    assert net.config.global_context and not InteractionNet.load(tmp_path / "plain.pt").config.global_context
    for a, b in zip(plain.predict(states["xyz"][0], states["normals"][0]), net.predict(states["xyz"][0], states["normals"][0])):
        assert np.allclose(a, b, atol=1e-6)
    # ... and the context then changes what the net says once it has weights.
    torch.nn.init.normal_(net.context.weight, std=0.1)
    assert not np.allclose(plain.predict(states["xyz"][0], states["normals"][0])[0], net.predict(states["xyz"][0], states["normals"][0])[0])


def test_a_fine_tune_names_the_weights_it_went_on_from(tiny_model):
    path, first = tiny_model
    card = train(TrainConfig(data=str(path.parent), out=str(path.parent / "tuned.pt"), epochs_critic=0, epochs_joint=1, batch=2,
                             init=str(path), lr=1e-4), quiet=True)
    assert f"--init {path}" in card["facts"]["command"]
    assert card["facts"]["continued_from"] == f"{path}, trained by `{first['facts']['command']}` ({first['facts']['training_time']})"


def test_an_oversampled_category_is_drawn_that_many_times_an_epoch(tiny_model):
    root = tiny_model[0].parent
    train(TrainConfig(data=str(root), out=str(root / "x3.pt"), epochs_critic=1, epochs_joint=0, batch=2, oversample=(("storage", 3),)),
          quiet=True)
    steps = {f: sum(1 for _ in open(root / f)) - 1 for f in ("m.csv", "x3.csv")}
    assert steps["x3.csv"] == 3 * sum(1 for line in open(root / "m.csv") if line.startswith("critic"))


def test_the_leaf_system_maps_a_cloud_to_I_and_directions(tiny_model, states):
    net = InteractionNet.load(tiny_model[0])
    system = InteractionSystem(net)
    context = system.CreateDefaultContext()
    system.get_input_port().FixValue(context, point_cloud(states["xyz"][0], states["normals"][0]))
    I = system.GetOutputPort("interactability").Eval(context)
    D = system.GetOutputPort("directions").Eval(context)
    assert I.shape == (4096,) and D.shape == (4096, 3)
    assert ((0 <= I) & (I <= 1)).all() and np.allclose(np.linalg.norm(D, axis=1), 1, atol=1e-5)
    I2, _ = net.predict(states["xyz"][0], states["normals"][0])
    assert np.allclose(I, I2)


def test_bad_clouds_are_refused(tiny_model, states):
    net = InteractionNet.load(tiny_model[0])
    xyz, nrm = states["xyz"][0], states["normals"][0]
    with pytest.raises(InputError, match="at least"):
        net.predict(xyz[:10], nrm[:10])
    bad = xyz.copy()
    bad[3] = np.nan
    with pytest.raises(InputError, match="NaN"):
        net.predict(bad, nrm)
    with pytest.raises(InputError, match="normalised frame"):
        net.predict(xyz * 3.0, nrm)  # metres, not the unit box


def test_missing_data_and_weights_are_one_line_errors(tmp_path, capsys):
    assert main(["train", "interaction", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "m.pt")]) == 2
    assert "drake-recon data interaction" in capsys.readouterr().err
    assert main(["calibrate", "interaction", "--model", str(tmp_path / "absent.pt")]) == 2
    assert "train interaction" in capsys.readouterr().err
    assert main(["calibrate", "interaction", "--per-category", "9"]) == 2  # only 4 per category were held out
    assert "held out 4" in capsys.readouterr().err
    with pytest.raises(InputError, match="train interaction"):
        InteractionNet.load(tmp_path / "absent.pt")


def test_shipped_weights_load_with_their_card():
    net = InteractionNet.load(MODELS_DIR / "interaction.pt")
    m = net.card["metrics"]
    assert m["termination_correct_calibrated"] > 0.8 and m["top_point_good"] > 0.5
    # The loop judges the robot's own scans: the card's T_a from them (drake-recon calibrate interaction) wins.
    assert net.T_a == (m["T_a_robot"], "calibrated on the robot's scans of held-out training objects (model card)")
    assert m["termination_correct_robot"] >= m["termination_correct_robot_at_free_camera_T_a"]  # equal where both pick one T_a
    assert (MODELS_DIR / "interaction.md").is_file()


def test_interact_without_weights_is_a_one_line_error(tmp_path, capsys):
    code = main(["interact", "--category", "storage", "--seed", "1", "--model", str(tmp_path / "none.pt"), "--out", str(tmp_path / "run")])
    assert code == 2 and "train interaction" in capsys.readouterr().err
    assert not (tmp_path / "run" / "object").exists()  # refused before any work


def test_T_a_calibration_picks_the_threshold_that_stops_only_on_dead_states():
    rng = np.random.default_rng(0)
    live_map = np.concatenate([rng.uniform(0.0, 0.5, 4000), rng.uniform(0.56, 0.6, 96)])  # peaks just under 0.6
    dead_map = rng.uniform(0.0, 0.5, 4096)
    T_a, correct = calibrate_T_a([live_map, dead_map, live_map], [True, False, True])
    assert correct == 1.0 and T_a == 0.55  # 0.5 and 0.55 both separate them: ties go to the higher
