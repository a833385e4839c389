import dataclasses as dc
import json
import shutil
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import trimesh

from drake_recon.cli import main
from drake_recon.errors import InputError
from drake_recon.evaluation import Truth
from drake_recon.interact_job import LoopConfig
from drake_recon.objects.ground_truth import GroundTruth
from drake_recon.objects.source import ObjectSource
from drake_recon.reconstruct_job import _resume, reconstruct
from drake_recon.reconstruction import CONTACT_OFF_PART, LoopState, ModelFiles, PartModel, ReconstructConfig, off_part, repeated_part
from drake_recon.twin import check_twin, write_twin
from perception.action_selection import SelectionConfig
from perception.cloud_update import Cloud
from planning.motion_fit import FittedMotion

REPORT_KEYS = {"A_action", "mIoU_start", "mIoU_end", "A_seg_start", "A_seg_end", "E_comp_cd", "E_comp_emd", "E_recon_cd",
               "E_recon_emd", "E_mo_dir", "E_mo_pos", "E_mo_pos_at_part", "interior_coverage", "twin_cd", "n_parts_true", "n_parts_found", "timing",
               "object_source", "object_scale", "object_pose_world"}


def _slab(rng, lo, hi, n=800) -> np.ndarray:
    return rng.uniform(lo, hi, (n, 3))


def _part(name, joint_type, origin, direction, points) -> PartModel:
    fit = FittedMotion(joint_type, np.asarray(origin, float), np.asarray(direction, float), 0.3, 0.0, np.inf)
    return PartModel(name, fit, Cloud(points, np.zeros_like(points)), points, "test", trimesh.Trimesh(), None)


def test_a_part_pulled_again_is_found_as_the_earlier_part_and_its_neighbours_are_not():
    rng = np.random.default_rng(0)
    x = np.array([1.0, 0.0, 0.0])
    # A drawer's rest points (front at x 0.5, box behind it) seen first over y 0..0.4, then over y 0.2..0.6.
    first = _part("part_0", "prismatic", [0.5, 0.2, 0.7], x, _slab(rng, [0.1, 0.0, 0.6], [0.5, 0.4, 0.75]))
    neighbour = _part("part_1", "prismatic", [0.5, -0.3, 0.7], x, _slab(rng, [0.1, -0.6, 0.6], [0.5, -0.02, 0.75]))
    again = _part("new", "prismatic", [0.5, 0.4, 0.7], x, _slab(rng, [0.1, 0.2, 0.6], [0.5, 0.6, 0.75]))
    assert repeated_part([neighbour, first], again.motion, again.partial) == 1
    assert repeated_part([neighbour], again.motion, again.partial) is None
    turned = FittedMotion("prismatic", again.motion.origin, np.array([np.cos(0.5), np.sin(0.5), 0.0]), 0.3, 0.0, np.inf)
    assert repeated_part([first], turned, again.partial) is None
    hinged = FittedMotion("revolute", again.motion.origin, np.array([0.0, 0.0, 1.0]), 1.0, 0.0, 0.3)
    assert repeated_part([first], hinged, again.partial) is None
    # Doors on a vertical hinge at (0.5, 0): the lower one seen twice; an upper door on the same hinge line and
    # one on a parallel hinge 0.8 m away are other parts.
    z = np.array([0.0, 0.0, 1.0])
    lower = _part("part_0", "revolute", [0.5, 0.0, 0.0], z, _slab(rng, [0.48, 0.0, 0.1], [0.5, 0.5, 0.8]))
    upper = _part("part_1", "revolute", [0.5, 0.0, 1.0], z, _slab(rng, [0.48, 0.0, 0.9], [0.5, 0.5, 1.6]))
    beside = _part("part_2", "revolute", [0.5, 0.8, 0.0], z, _slab(rng, [0.48, 0.3, 0.1], [0.5, 0.8, 0.8]))
    door = _part("new", "revolute", [0.51, 0.01, 0.5], z, _slab(rng, [0.48, 0.0, 0.3], [0.5, 0.5, 0.8]))
    assert repeated_part([upper, beside, lower], door.motion, door.partial) == 2
    assert repeated_part([upper, beside], door.motion, door.partial) is None
    # The loop keeps one model per part: the part seen again takes its earlier model's place.
    state = LoopState(static=first.partial, candidates=np.ones(len(first.partial.points), bool), parts=[neighbour, first])
    state.keep(dc.replace(again, name="part_0"))
    assert [p.name for p in state.parts] == ["part_1", "part_0"] and state.parts[1].motion is again.motion
    state.keep(dc.replace(again, name="part_2"))
    assert [p.name for p in state.parts] == ["part_1", "part_0", "part_2"]


def _true_model(truth: Truth, k: int, joint=None, shift=0.0) -> PartModel:
    mesh = truth.meshes[k].copy()
    fit = None
    if joint is not None:
        fit = FittedMotion(joint.type, np.asarray(joint.origin_world) + shift, np.asarray(joint.direction_world), joint.upper, 0.0, np.inf)
    pts = truth.surfaces[k]
    return PartModel(truth.gt.parts[k].name, fit, Cloud(pts, np.zeros_like(pts)), pts, "truth", mesh, k)


def test_a_part_found_away_from_where_the_cup_held_is_flagged():
    u, v = np.meshgrid(np.linspace(0.0, 0.4, 41), np.linspace(0.0, 0.3, 31))
    front = Cloud(np.column_stack([np.full(u.size, 0.5), u.ravel(), v.ravel()]), np.tile([1.0, 0.0, 0.0], (u.size, 1)))
    assert off_part(np.array([0.503, 0.2, 0.15]), front) == (pytest.approx(0.003), None)  # held on the part found
    d, warning = off_part(np.array([0.5, 0.2, 0.36]), front)  # 6 cm above it: the segmentation missed the half the cup held
    assert d == pytest.approx(0.06) and d > CONTACT_OFF_PART and "60 mm" in warning


def test_a_twin_of_the_true_parts_re_simulates_onto_the_object_and_a_wrong_axis_does_not(object_dirs, scanner_of, tmp_path):
    obj = object_dirs("storage", 4)
    gt = GroundTruth.load(obj / "object.json")
    truth = Truth(gt, obj, scanner_of("storage", 4, noise=False))
    body = _true_model(truth, 0)
    parts = [_true_model(truth, k, p.joint) for k, p in enumerate(gt.parts) if p.joint is not None]
    write_twin(body, parts, tmp_path / "twin")
    check = check_twin(tmp_path / "twin", parts, truth)  # strict parsing: a warning fails the load
    floor = truth.surface_errors(0, None, None)["cd_floor"]
    assert set(check) >= {"cd_at_0", "cd_at_50", "cd_at_100"} and check["twin_cd"] < 3 * floor
    # The joints carry the fitted axes and limits 0 .. range, in the world frame.
    joints = {j.get("name"): j for j in ET.parse(tmp_path / "twin" / "twin.sdf").getroot().iter("joint")}
    door = joints["door_0_joint"]
    assert door.get("type") == "revolute" and float(door.find("axis/limit/upper").text) == pytest.approx(gt.part("door_0").joint.upper, rel=1e-5)
    assert len(list((tmp_path / "twin" / "meshes").glob("body_collision_*.obj"))) > 4  # decomposed, not one hull
    # A door hinged 15 cm off its true axis swings somewhere else: the check must see it.
    shifted = [_true_model(truth, k, p.joint, shift=np.array([0.15, 0.0, 0.0]) if p.kind == "door" else 0.0)
               for k, p in enumerate(gt.parts) if p.joint is not None]
    write_twin(body, shifted, tmp_path / "wrong")
    wrong = check_twin(tmp_path / "wrong", shifted, truth)
    assert wrong["cd_at_0"] == pytest.approx(check["cd_at_0"], rel=0.5) and wrong["cd_at_100"] > 2 * check["cd_at_100"]


def test_the_true_surface_scores_its_floors_and_covers_its_interior(object_dirs, scanner_of):
    obj = object_dirs("storage", 4)
    truth = Truth(GroundTruth.load(obj / "object.json"), obj, scanner_of("storage", 4, noise=False))
    door = next(k for k, p in enumerate(truth.gt.parts) if p.kind == "door")
    mesh = truth.meshes[door]
    exact = truth.surface_errors(door, trimesh.sample.sample_surface(mesh, 4096, seed=1)[0], mesh)
    assert 0 < exact["cd_floor"] and 0 < exact["emd_floor"]
    # A perfect reconstruction scores about its floor, not 0 and not a third above it, as it did while the floor's two
    # draws shared a quarter of their samples.
    for k, rel in (("cd", 0.15), ("emd", 0.25)):
        assert exact[f"E_comp_{k}"] == pytest.approx(exact[f"{k}_floor"], rel=rel)
        assert exact[f"E_recon_{k}"] == pytest.approx(exact[f"{k}_floor"], rel=rel)
    moved = truth.surface_errors(door, None, mesh.copy().apply_translation([0.03, 0.0, 0.0]))
    assert moved["E_recon_cd"] > 2 * moved["cd_floor"] and moved["E_recon_emd"] > 1.5 * moved["emd_floor"]
    # Interior coverage, part by part: the true meshes cover every interior sample, the body's alone not the parts'.
    assert truth.interior_coverage(truth.meshes) == 1.0 and truth.interior_coverage([]) == 0.0
    body = truth.gt.body_index
    body_only = truth.interior_covered([truth.meshes[body]])
    assert body_only[body].all() and all(c.mean() < 0.5 for k, c in enumerate(body_only) if k != body)
    # Apart: the interior an opening reveals and the sealed rest. The door shows its compartment, no opening the underside.
    figures = truth.coverage_figures(truth.meshes)
    assert figures["interior_coverage_revealable"] == figures["interior_coverage_sealed"] == 1.0
    assert 0.1 < figures["interior_revealable_share"] < 0.9
    inner = truth.surfaces[body][truth.interior[body]]
    underside = inner[:, 2] < inner[:, 2].min() + 1e-3
    assert underside.sum() > 50 and truth.revealable[body][underside].mean() < 0.05
    behind_door = (inner[:, 2] > 0.1) & (inner[:, 2] < 0.4)  # the compartment's walls, below the drawer
    assert truth.revealable[body][behind_door].mean() > 0.3


def test_a_missing_weight_file_names_its_train_command(tmp_path):
    config = ReconstructConfig(models=ModelFiles(segmentation=tmp_path / "none.pt"))
    with pytest.raises(InputError, match="drake-recon train segmentation"):
        reconstruct(ObjectSource("storage", 4), tmp_path / "run", quiet=True, config=config)


def test_reconstruct_writes_parts_twin_and_report_and_resumes_a_killed_run(tmp_path, capsys):
    out = tmp_path / "run"
    one = ReconstructConfig(loop=LoopConfig(SelectionConfig(T_a=0.6), max_actions=1), replay=False)
    first = reconstruct(ObjectSource("storage", 4), out, config=one)
    assert REPORT_KEYS <= set(first) and first["oracle"] is False and first["n_parts_true"] == 2
    assert first["n_parts_found"] == 1 and first["A_action"] == 1.0  # the first pull of the demo object opens a part
    assert first["mIoU_start"] > 0.9 and first["twin"]["cd_at_100"] < 10
    # The opened state's views were registered to C0 to within a centimetre (measured against the truth).
    assert 0 < first["registration_mm"] < 10
    # The frame the robot pulled in, localised on C0 first, stood millimetres off the truth, not the odometry's centimetres.
    assert 0 < first["pull_frame_mm"] < 15
    # The paper's E_mo_pos is the axes' closest approach, so at the door they stand no nearer.
    assert first["E_mo_pos_at_part"] >= first["E_mo_pos"] > 0
    record = json.loads((out / "iter_0" / "iteration.json").read_text())
    assert record["result"] == "reconstructed" and (out / "iter_0" / f"{record['part']}.obj").is_file()
    assert record["contact_off_part_m"] < CONTACT_OFF_PART and "warning" not in record  # the cup held on the part found
    # How far the part stood open in C1, from the scans, against the simulator's joint.
    assert record["range_error"] < (np.deg2rad(2.0) if record["fitted"]["type"] == "revolute" else 0.01)
    assert (out / "twin" / "twin.sdf").is_file() and (out / "twin" / "twin.urdf").is_file()
    assert (out / "report.html").stat().st_size > 100_000 and (out / "model.png").is_file()
    # Without --resume an earlier run is not overwritten.
    with pytest.raises(InputError, match="--resume"):
        reconstruct(ObjectSource("storage", 4), out, config=one, quiet=True)
    # Killed during the second iteration: its folder exists without its record.
    (out / "iter_1").mkdir()
    (out / "iter_1" / "interactability.png").write_bytes(b"cut off")
    two = ReconstructConfig(loop=LoopConfig(SelectionConfig(T_a=0.6), max_actions=2), replay=False)
    capsys.readouterr()
    second = reconstruct(ObjectSource("storage", 4), out, resume=True, config=two)
    assert "resuming after iteration 0" in capsys.readouterr().err
    assert second["iterations"][0] == {**record} and len(second["iterations"]) >= 1
    assert second["n_parts_found"] >= first["n_parts_found"]
    stale = out / "iter_1" / "interactability.png"  # redone, or gone where the loop stopped there
    assert not stale.exists() or stale.read_bytes() != b"cut off"


def test_a_loop_state_of_an_older_version_is_refused_with_a_clear_error(tmp_path):
    (tmp_path / "c0").mkdir()
    (tmp_path / "c0" / "scan.npz").write_bytes(b"")
    (tmp_path / "iter_0").mkdir()
    (tmp_path / "iter_0" / "iteration.json").write_text("{}")
    # Before stop 63 the state kept what was left of C0's exterior as points, not as a mask over it.
    np.savez(tmp_path / "iter_0" / "state.npz", static_points=np.zeros((3, 3)), exterior_points=np.zeros((2, 3)))
    with pytest.raises(InputError, match="older drake-recon"):
        _resume(tmp_path, None, print)
    assert (tmp_path / "iter_0" / "state.npz").is_file()  # nothing lost


@pytest.mark.slow  # minutes on 2 cores; .ci/run runs it
def test_an_object_without_a_movable_part_reconstructs_its_body(tmp_path):
    box = trimesh.creation.box((0.5, 0.6, 0.8))
    box.apply_translation((0, 0, 0.4))
    (tmp_path / "box").mkdir()
    box.export(tmp_path / "box" / "box.obj")
    urdf = tmp_path / "box" / "box.urdf"
    urdf.write_text('<robot name="box"><link name="base"><visual><geometry><mesh filename="box.obj"/></geometry></visual>'
                    '<collision><geometry><mesh filename="box.obj"/></geometry></collision></link></robot>')
    assert main(["reconstruct", "--object", str(urdf), "--height", "0.8", "--no-replay", "--quiet", "--out", str(tmp_path / "run")]) == 0
    report = json.loads((tmp_path / "run" / "report.json").read_text())
    assert report["n_parts_true"] == 0 and report["n_parts_found"] == 0 and report["parts"] == []
    assert np.isfinite(report["body"]["E_recon_cd"]) and report["stop_reason"].startswith(("terminated", "action limit"))
    # A loop that terminated shows the map it stopped on.
    assert report["stop_reason"].startswith("action limit") or (tmp_path / "run" / "final_map.png").stat().st_size > 10000
    assert [j.get("name") for j in ET.parse(tmp_path / "run" / "twin" / "twin.sdf").getroot().iter("joint")] == ["body_weld"]
    shutil.rmtree(tmp_path / "run")


@pytest.mark.slow  # minutes on 2 cores; .ci/run runs it
def test_the_oracle_opens_a_door_again_for_the_drawer_behind_it_and_closes_both(tmp_path):
    report = reconstruct(ObjectSource(category="storage", seed=0, variant="nested"), tmp_path / "run", oracle=True,
                         config=ReconstructConfig(replay=False), quiet=True)
    assert report["n_parts_true"] == report["n_parts_found"] == 2 and report["parts_behind_left"] == []
    door, *retried, drawer = report["iterations"]
    assert door["opened_part"] == "door_0" and "opened_for" not in door
    # A pull whose cup finds no seal is tried again from another point: on stop 59's machine the door's reopening for
    # the drawer missed once ("no seal"), as it had not on stop 58's, and the next point opened it.
    assert len(retried) <= 2 and all(r["result"].startswith("failed") and r["opened_part"] is None for r in retried)
    # The drawer's pull came from the scan with the door open, the door pulled open for it first and both pushed back.
    assert drawer["opened_part"] == "inner_drawer_0" and drawer["result"] == "reconstructed" and drawer["opened_fraction"] > 0.5
    assert drawer["opened_for"]["attached_to"] == "door_0" and drawer["action"]["attached_to"] == "inner_drawer_0"
    assert all(abs(q) < 0.02 for q in drawer["object_q"].values())
    # The drawer, seen only through the opened door, is meshed near its truth, and its opening revealed the compartment.
    inner = next(p for p in report["parts"] if p["true_part"] == "inner_drawer_0")
    assert inner["E_recon_cd"] < 3 * inner["cd_floor"]
    assert report["interior_coverage"] > 0.9
