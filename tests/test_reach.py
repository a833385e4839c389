import csv

import trimesh

from drake_recon.cli import main
from drake_recon.objects.source import ObjectSource
from drake_recon.reach_job import reach
from planning.reachability import ReachConfig

# Two base positions per action, 1.0 m and 2.2 m behind it and 0.4 m to its side (straight behind, the arm cannot
# follow a 30 cm pull toward the base).
NEAR_AND_FAR = ReachConfig(distance_min=1.0, distance_max=2.2, step=1.2, lateral_max=0.4)


def test_a_drawer_is_reached_from_a_metre_and_not_from_two(tmp_path):
    report = reach(ObjectSource(category="table", seed=2), tmp_path, points_per_part=1, config=NEAR_AND_FAR, quiet=True)
    assert "ground truth" in report["actions_from"] and report["poses_per_map"] == 4  # 1.0 / 2.2 m behind, 0.4 / 0.8 m aside
    rows = list(csv.DictReader(open(tmp_path / "reach.csv")))
    assert len(rows) == 4 * len(report["actions"])
    assert {r["outcome"] for r in rows if r["distance"] == "2.2"} == {"no IK for the approach"}
    assert {r["outcome"] for r in rows if r["distance"] == "1.0" and r["lateral"] == "-0.4"} == {"reachable"}
    for action in report["actions"]:
        assert action["best_pose"]["distance"] == 1.0 and 0 < action["best_pose"]["effort_margin"] < 1
    assert (tmp_path / "reach_map.png").stat().st_size > 10000 and (tmp_path / "reach_points.png").stat().st_size > 10000
    assert report["seconds_per_map"] > 0


def test_the_sweep_finds_the_reachable_band_of_a_fridge_front(tmp_path):
    report = reach(ObjectSource(category="refrigerator", seed=0), tmp_path, sweep=True, config=NEAR_AND_FAR, quiet=True)
    band = report["sweep"]["reachable_distances_by_height"]
    assert all(2.2 not in d for d in band.values())
    assert band["1.00"] == [1.0] and band["0.10"] == []  # elbow height from a metre, not the floor
    assert (tmp_path / "reach_sweep.png").is_file() and (tmp_path / "reach_sweep.csv").is_file()


def test_an_object_without_a_movable_part_is_refused(tmp_path, capsys):
    box = trimesh.creation.box((0.5, 0.6, 0.8))
    box.apply_translation((0, 0, 0.4))
    box.export(tmp_path / "box.obj")
    urdf = tmp_path / "box.urdf"
    urdf.write_text('<robot name="box"><link name="base"><visual><geometry><mesh filename="box.obj"/></geometry></visual>'
                    '<collision><geometry><mesh filename="box.obj"/></geometry></collision></link></robot>')
    assert main(["reach", "--object", str(urdf), "--height", "0.8", "--out", str(tmp_path / "out")]) != 0
    err = capsys.readouterr().err
    assert "no movable part" in err and "Traceback" not in err
    assert not (tmp_path / "out" / "reach.json").exists()
