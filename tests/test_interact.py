import json

import numpy as np
import pytest

from drake_recon.cli import main
from drake_recon.interact_job import interact, oracle_actions
from perception.interaction_rules import sealable
from drake_recon.objects.source import ObjectSource
from conftest import scan_with


@pytest.mark.parametrize("cup, opening", [("force", "informed"), ("constraint", "single")])
def test_oracle_interaction_opens_fits_and_restores_a_drawer(tmp_path, capsys, cup, opening):
    assert main(["interact", "--category", "table", "--seed", "2", "--oracle", "--cup", cup, "--opening", opening, "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "interact.json").read_text())
    assert report["oracle"] is True and "ORACLE" in report["note"] and report["cup_model"] == cup
    assert "ORACLE MODE" in capsys.readouterr().err
    part = report["parts"][0]
    assert part["success"] and part["type_correct"] and part["restored"]
    assert part["errors"]["angle_deg"] < {"force": 2.0, "constraint": 4.0}[cup]  # the constraint's tip wanders (README)
    assert part["opened_fraction"] > 0.3
    assert report["success_rate"] == 1.0
    assert (tmp_path / "replay.html").stat().st_size > 10000  # the Meshcat replay, self-contained


@pytest.mark.slow  # minutes on 2 cores; .ci/run runs it
def test_the_informed_opening_follows_a_fridge_door_to_its_limit_and_closes_it_again(tmp_path):
    # The paper's single pull stops at about a third of this door's range: the arm runs out of reach.
    report = interact(ObjectSource(category="refrigerator", seed=0), tmp_path, replay=False, quiet=True, oracle=True)
    part = report["parts"][0]
    assert part["opened_fraction"] > 0.9 and part["restored"] and part["type_correct"]
    assert part["errors"]["angle_deg"] < 1.0 and "informed" in part["actions"][-1]


def test_a_dishwasher_door_is_held_as_far_as_the_arm_reaches_then_its_weight_opens_it_further(tmp_path):
    # The door's face turns to the floor: the Fetch holds it against the face to about 67 degrees, then
    # the arm goes limp on the sealed cup and the door's weight takes it on to where its spring holds it.
    report = interact(ObjectSource(category="dishwasher", seed=0), tmp_path, replay=False, quiet=True, oracle=True)
    part = report["parts"][0]
    assert "weight opened it further" in part["actions"][-1]["informed"]
    assert part["opened_fraction"] > 0.8 and part["opened_fraction"] > part["opened_fraction_first_pull"] + 0.5
    assert part["restored"] and part["type_correct"] and part["errors"]["angle_deg"] < 1.0


def test_a_trash_can_lid_is_reached_round_the_object_and_lifted(tmp_path):
    # The rule's best points lie at the lid's far corners, across the bin from where the robot ends
    # its scan: the straight drive there runs through the bin, and a face turned up gives no side to stand on.
    report = interact(ObjectSource(category="trashcan", seed=0), tmp_path, replay=False, quiet=True, oracle=True)
    part = report["parts"][0]
    assert part["success"] and part["restored"] and part["type_correct"]
    assert part["opened_fraction_first_pull"] > 0.1
    # Held 1.5 cm short of the opening's first chunk at the arm's limits, the lid stopped at 51 degrees and fell
    # shut when the loop let go; planned on, it reaches its 100 degree stop, past vertical, where it stays open.
    assert part["opened"] > np.pi / 2 and part["opened_fraction"] > 0.95


def test_a_sliding_door_is_pulled_along_its_face_with_the_cup_against_it(tmp_path):
    report = interact(ObjectSource(category="storage", seed=0, variant="sliding"), tmp_path, replay=False, quiet=True, oracle=True)
    part = report["parts"][0]
    assert part["kind"] == "sliding_door" and part["success"] and part["restored"] and part["type_correct"]
    action = part["actions"][-1]
    assert abs(np.dot(action["normal"], action["direction"])) < 0.2  # the pull runs along the face, not off it
    # The E_mo_dir target (1.8 degrees): what is left is the localisation's yaw on a flat front (1.3 here).
    assert part["opened_fraction"] > 0.8 and part["errors"]["E_mo_dir"] < 0.05


@pytest.mark.slow  # minutes on 2 cores; .ci/run runs it
def test_a_drawer_behind_a_door_is_tried_only_from_a_scan_with_the_door_open(tmp_path):
    report = interact(ObjectSource(category="storage", seed=10, variant="nested"), tmp_path, replay=False, quiet=True, oracle=True)
    inner = next(p for p in report["parts"] if p.get("behind") == "door_0")
    door = next(p for p in report["parts"] if p["part"] == "door_0")
    assert door["success"] and door["opened_fraction"] > 0.5
    # The drawer shows in no scan at rest: its candidates come from the scan taken while the door stood open
    # (whether the arm then reaches it varies: README, bench robot's success_nested).
    assert inner["actions"] and all(a["point"][2] > 0.3 for a in inner["actions"])
    assert report["parts"].index(inner) < report["parts"].index(door)  # finished before the door was closed


def test_a_locked_part_is_reported_and_the_run_goes_on(tmp_path):
    # Lock the door in its SDF: the ground truth still says it opens, the physics says no.
    src = ObjectSource(category="microwave", seed=1)
    obj_dir, gt = src.materialise(tmp_path / "object")
    sdf = (obj_dir / "object.sdf").read_text()
    upper = f"<upper>{gt.moving_parts[0].joint.upper:.6g}</upper>"
    assert upper in sdf
    (obj_dir / "object.sdf").write_text(sdf.replace(upper, "<upper>0.001</upper>"))
    report = interact(ObjectSource(path=str(obj_dir)), tmp_path, replay=False, quiet=True, oracle=True)
    part = report["parts"][0]
    assert not part["success"] and part["opened_fraction"] < 0.05
    assert part["actions"] and all("result" in a for a in part["actions"])
    assert report["success_rate"] == 0.0


def test_the_oracle_picks_flat_faces_far_from_the_hinge(scanner_of):
    scanner = scanner_of("refrigerator", 3)
    scan, _ = scan_with(scanner, {})
    gt = scanner.world.gt
    k = next(i for i, p in enumerate(gt.parts) if p.joint is not None)
    actions = oracle_actions(scan, gt, k, np.random.default_rng(0))
    assert actions and actions[0].score > 0.9  # near the best pull on the part; the cup rim keeps it off the very edge
    j = gt.parts[k].joint
    rel = actions[0].point - np.asarray(j.origin_world)
    radial = rel - (rel @ np.asarray(j.direction_world)) * np.asarray(j.direction_world)
    assert np.linalg.norm(radial) > 0.25  # far from the hinge line
    sel = scan.part_ids == k
    assert 0 < sealable(scan.points[sel], scan.normals[sel]).sum() < sel.sum()  # handles and edges are not sealable


def test_the_network_loop_opens_a_cabinet_part_by_part_and_stops(tmp_path, capsys):
    assert main(["interact", "--category", "storage", "--seed", "5", "--no-replay", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "interact.json").read_text())
    assert report["oracle"] is False and "ground-truth part labels" in report["note"]
    assert "GROUND-TRUTH" in capsys.readouterr().err
    assert report["n_parts_found"] == report["n_parts_true"] == 3 and report["termination_exact"]
    assert report["A_action"] == 3 / report["n_actions"] and {a["opened_part"] for a in report["actions"]} >= {"drawer_0", "drawer_1", "door_0"}
    assert (tmp_path / "interactability.png").stat().st_size > 10000
