import filecmp
import json

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from drake_recon.errors import InputError
from drake_recon.objects.categories import CATEGORIES, generate, seeds_of, split_of
from drake_recon.objects.export import write_object
from drake_recon.objects.ground_truth import GroundTruth

CASES = [(c, s, "default") for c in CATEGORIES for s in (0, 1, 2, 3)] + [("storage", s, v) for v in ("sliding", "nested") for s in (0, 1)]


def _plant(object_dir, adjacent_filters=True, time_step=0.0):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step)
    plant.set_adjacent_bodies_collision_filters(adjacent_filters)
    Parser(plant).AddModels(str(object_dir / "object.sdf"))
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("body"))
    plant.Finalize()
    return builder, plant, scene_graph


def _set_q(plant, plant_context, gt, fractions):
    q = plant.GetPositions(plant_context)
    for part in gt.moving_parts:
        j = plant.GetJointByName(part.joint.name)
        q[j.position_start()] = part.joint.lower + fractions.get(part.name, 0.0) * (part.joint.upper - part.joint.lower)
    plant.SetPositions(plant_context, q)


@pytest.mark.parametrize("category,seed,variant", CASES)
def test_sdf_loads_and_joints_match_ground_truth(object_dirs, category, seed, variant):
    d = object_dirs(category, seed, variant)
    gt = GroundTruth.load(d / "object.json")
    _, plant, _ = _plant(d)
    assert len(gt.moving_parts) >= 1
    assert plant.num_positions() == len(gt.moving_parts)
    for part in gt.moving_parts:
        joint = plant.GetJointByName(part.joint.name)
        assert joint.type_name() == part.joint.type
        assert joint.child_body().name() == part.link
        assert joint.position_lower_limits()[0] == pytest.approx(part.joint.lower)
        assert joint.position_upper_limits()[0] == pytest.approx(part.joint.upper, abs=1e-5)
        assert part.joint.upper > part.joint.lower
        assert np.linalg.norm(part.joint.direction_world) == pytest.approx(1.0)
        # The normalised frame maps the rest box into the unit box.
        assert all(-1e-6 <= x <= 1 + 1e-6 for x in part.joint.origin_norm) or part.kind == "door"
    lo, hi = gt.to_norm(np.asarray(gt.bounds_world))
    assert lo.min() == pytest.approx(0.0, abs=1e-5) and hi.max() == pytest.approx(1.0, abs=1e-5)
    for part in gt.parts:
        for rel in part.meshes:
            assert (d / rel).is_file()


# Opening shares each part is checked at, alone: every 4 % of the range, a door's 4-8 degrees, so that a part sweeping
# through another's handle is caught on the way and not only where it ends (refrigerator seed 1's freezer handle).
TRAVEL = np.linspace(0.0, 1.0, 26)[1:]


@pytest.mark.parametrize("category,seed,variant", CASES)
def test_parts_clear_the_body_and_each_other_along_their_travel(object_dirs, category, seed, variant):
    d = object_dirs(category, seed, variant)
    gt = GroundTruth.load(d / "object.json")
    builder, plant, scene_graph = _plant(d, adjacent_filters=False)
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    sg_context = scene_graph.GetMyContextFromRoot(context)
    inspector = scene_graph.model_inspector()
    for fractions in [{}] + [{p.name: f} for p in gt.moving_parts if p.behind is None for f in TRAVEL]:
        _set_q(plant, plant_context, gt, fractions)
        query = scene_graph.get_query_output_port().Eval(sg_context)
        deep = [(plant.GetBodyFromFrameId(inspector.GetFrameId(pp.id_A)).name(),
                 plant.GetBodyFromFrameId(inspector.GetFrameId(pp.id_B)).name(), pp.depth)
                for pp in query.ComputePointPairPenetration() if pp.depth > 1e-4]
        assert not deep, f"{fractions or 'closed'}: overlapping {deep[:3]}"


@pytest.mark.parametrize("category", CATEGORIES)
def test_joint_limits_hold_when_pushed_past_the_range(object_dirs, category):
    d = object_dirs(category, 0)
    gt = GroundTruth.load(d / "object.json")
    builder, plant, _ = _plant(d, time_step=1e-3)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    plant.get_applied_generalized_force_input_port().FixValue(plant_context, np.full(plant.num_velocities(), 20.0))
    simulator.AdvanceTo(1.0)
    for part in gt.moving_parts:
        q = plant.GetJointByName(part.joint.name).GetOnePosition(plant_context)
        assert part.joint.lower - 1e-3 <= q <= part.joint.upper + 0.02 * max(part.joint.upper, 0.1), (part.name, q)
        assert q > part.joint.lower + 0.5 * (part.joint.upper - part.joint.lower), f"{part.name} did not open when pushed"


def test_same_category_and_seed_give_identical_bytes(tmp_path):
    for category in CATEGORIES:
        write_object(generate(category, 7), tmp_path / "a" / category)
        write_object(generate(category, 7), tmp_path / "b" / category)
        cmp = filecmp.dircmp(tmp_path / "a" / category, tmp_path / "b" / category)
        assert not cmp.diff_files and not cmp.left_only and not cmp.right_only
        files = sorted(p.name for p in (tmp_path / "a" / category / "meshes").iterdir())
        for name in files:
            assert (tmp_path / "a" / category / "meshes" / name).read_bytes() == (tmp_path / "b" / category / "meshes" / name).read_bytes()
    a = json.loads((tmp_path / "a" / "storage" / "object.json").read_text())
    write_object(generate("storage", 8), tmp_path / "c")
    assert a != json.loads((tmp_path / "c" / "object.json").read_text())


def test_train_and_test_seeds_are_disjoint():
    train, test = set(seeds_of("train", 200)), set(seeds_of("test", 50))
    assert len(train) == 200 and len(test) == 50
    assert not train & test
    assert all(split_of(s) == "test" for s in test)


def test_categories_have_their_parts():
    kinds = {c: {p.kind for s in range(10) for p in generate(c, s).moving_parts} for c in CATEGORIES}
    assert {"drawer", "door"} <= kinds["storage"]
    assert kinds["table"] == {"drawer"}
    assert kinds["trashcan"] == {"lid"}
    assert kinds["dishwasher"] == {"door"} and kinds["oven"] == {"door"}
    # Bottom-hinged doors open downward: axis horizontal, along y.
    for c in ("dishwasher", "oven"):
        assert abs(generate(c, 0).moving_parts[0].joint.axis[1]) == 1.0
    lid = generate("trashcan", 0).moving_parts[0].joint
    assert lid.axis == (0.0, -1.0, 0.0) and lid.origin[0] < 0  # hinged at the back, opening upward
    assert generate("storage", 0, "sliding").moving_parts[0].joint.axis == (0.0, -1.0, 0.0)
    nested = generate("storage", 0, "nested")
    assert [p.behind for p in nested.moving_parts] == [None, "door_0"]
    heights = [generate("refrigerator", s).bounds()[1][2] for s in range(10)]
    assert 1.3 < min(heights) and max(heights) < 2.0


@pytest.mark.parametrize("args,match", [(("sofa", 0), "unknown category"), (("storage", -1), "seed"),
                                        (("oven", 0, "sliding"), "storage category only"), (("storage", 0, "twisted"), "unknown variant")])
def test_generate_rejects_bad_input(args, match):
    with pytest.raises(InputError, match=match):
        generate(*args)


def test_multibody_plant_parses_without_scene_graph(object_dirs):
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(object_dirs("table", 1) / "object.sdf"))
    plant.Finalize()
    assert plant.num_bodies() >= 3
