from pathlib import Path

import numpy as np
import pytest

from drake_recon.cli import main
from drake_recon.errors import InputError
from drake_recon.objects.ground_truth import GroundTruth
from drake_recon.objects.importer import NoMovablePartWarning, import_object

FIXTURE = Path(__file__).parent / "fixtures" / "partnet_cabinet" / "mobility.urdf"


def test_partnet_style_urdf_imports_with_its_parts_and_joints():
    obj = import_object(FIXTURE, height=1.2, category="storage", front="-x")
    assert [p.name for p in obj.parts] == ["body", "link_1", "link_2"]
    door, drawer = obj.part("link_1"), obj.part("link_2")
    assert (door.kind, door.joint.type) == ("door", "revolute")
    assert (drawer.kind, drawer.joint.type) == ("drawer", "prismatic")
    assert abs(door.joint.axis[2]) == pytest.approx(1.0)  # y-up hinge became vertical
    np.testing.assert_allclose(drawer.joint.axis, [1, 0, 0], atol=1e-9)  # the drawer pulls toward the front (+x)
    lo, hi = obj.bounds()
    assert hi[2] - lo[2] == pytest.approx(1.2) and lo[2] == pytest.approx(0.0)
    assert obj.scale == pytest.approx(1.5)
    assert drawer.joint.upper == pytest.approx(0.3 * 1.5)  # prismatic range scales with the object
    assert door.joint.upper == pytest.approx(1.7)
    assert len(obj.part("body").meshes) == 6  # several OBJ pieces per link, repeated visual names


def test_import_writes_the_same_ground_truth_as_the_generator(tmp_path):
    assert main(["generate", "--object", str(FIXTURE), "--category", "storage", "--out", str(tmp_path / "o")]) == 0
    gt = GroundTruth.load(tmp_path / "o" / "object.json")
    assert gt.category == "storage" and gt.source.endswith("mobility.urdf") and gt.object_scale == pytest.approx(1.25)
    assert {p.kind for p in gt.moving_parts} == {"door", "drawer"}
    assert np.asarray(gt.bounds_world)[1, 2] == pytest.approx(1.0)  # storage default height


def _write(tmp_path, text, name="broken.urdf"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("text,match", [
    ("<robot name='x'><link name='a'>", "does not parse"),
    ("<robot name='x'></robot>", "has no links"),
    ("<robot name='x'><link name='a'><visual><geometry><mesh filename='gone.obj'/></geometry></visual></link></robot>", "gone.obj is missing"),
])
def test_bad_files_get_one_clear_error_and_exit_code_2(tmp_path, capsys, text, match):
    p = _write(tmp_path, text)
    with pytest.raises(InputError, match=match):
        import_object(p)
    assert main(["generate", "--object", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]


def test_object_without_movable_joints_loads_with_a_warning(tmp_path):
    src = FIXTURE.parent
    text = (src / "mobility.urdf").read_text()
    text = text.replace('type="revolute"', 'type="fixed"').replace('type="prismatic"', 'type="fixed"')
    p = src / "_static_copy.urdf"
    try:
        p.write_text(text)
        with pytest.warns(NoMovablePartWarning):
            obj = import_object(p)
    finally:
        p.unlink()
    assert [q.name for q in obj.parts] == ["body"] and not obj.moving_parts


def test_missing_file_and_wrong_suffix(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        import_object(tmp_path / "nothing.urdf")
    with pytest.raises(InputError, match=".urdf or .sdf"):
        import_object(_write(tmp_path, "x", "model.obj"))


def test_the_source_files_frame_maps_to_the_world_through_object_pose_world(tmp_path):
    """A point of the file, scaled by object_scale and moved by source_pose_world, lands where the
    import put it: checked on the door's hinge, read from the URDF by Drake independently."""
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    assert main(["generate", "--object", str(FIXTURE), "--category", "storage", "--height", "1.3", "--out", str(tmp_path / "o")]) == 0
    gt = GroundTruth.load(tmp_path / "o" / "object.json")
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(FIXTURE))
    plant.Finalize()
    context = plant.CreateDefaultContext()
    door = next(p for p in gt.parts if p.kind == "door")
    joint = next(plant.get_joint(j) for j in plant.GetJointIndices() if plant.get_joint(j).child_body().name() == door.name)
    hinge_file = joint.frame_on_child().CalcPoseInWorld(context).translation()
    X = gt.source_pose_world
    assert X @ np.append(gt.object_scale * hinge_file, 1.0) == pytest.approx(np.append(door.joint.origin_world, 1.0), abs=1e-6)
    assert np.allclose(X[:3, :3] @ X[:3, :3].T, np.eye(3))  # rigid: the scale is object_scale's alone
