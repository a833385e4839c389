import json

import numpy as np

from drake_recon.cli import main
from perception.scanning import Scan


def test_generate_writes_sdf_meshes_and_ground_truth(tmp_path, capsys):
    assert main(["generate", "--category", "dishwasher", "--seed", "3", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "object.sdf").is_file() and list((tmp_path / "meshes").glob("*.obj"))
    gt = json.loads((tmp_path / "object.json").read_text())
    assert gt["category"] == "dishwasher" and gt["split"] == "train"
    assert "door_0" in capsys.readouterr().out


def test_scan_with_an_open_part_writes_npz_ply_png(tmp_path, capsys):
    out = tmp_path / "scan"
    assert main(["scan", "--category", "storage", "--seed", "2", "--open", "door_0=1.0", "--points", "4096", "--out", str(out)]) == 0
    scan = Scan.load(out / "scan.npz")
    assert len(scan.points) == 4096 and scan.interior.sum() > 200
    assert scan.joint_positions["door_0"] > 1.5
    assert (out / "scan.png").stat().st_size > 20000 and (out / "scan.ply").is_file()
    assert "interior" in capsys.readouterr().out


def test_cli_errors_are_one_line_with_exit_code_2(tmp_path, capsys):
    cases = [["scan", "--category", "storage", "--seed", "2", "--open", "door_0", "--out", str(tmp_path)],
             ["scan", "--category", "storage", "--seed", "2", "--open", "nope=1", "--out", str(tmp_path)],
             ["generate", "--seed", "1", "--out", str(tmp_path)],
             ["generate", "--category", "oven", "--seed", "1", "--variant", "nested", "--out", str(tmp_path)],
             ["scan", "--object", str(tmp_path / "missing.urdf"), "--out", str(tmp_path / "s")],
             ["train", "completion", "--oversample", "table=3", "--out", str(tmp_path / "c.pt")],
             ["train", "segmentation", "--oversample", "tables=3", "--out", str(tmp_path / "s.pt")]]
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("drake-recon: error:"), err
        assert "--oversample" in err[0] or "--oversample" not in argv, err


def test_bench_scan_writes_json_and_markdown(tmp_path):
    assert main(["bench", "scan", "--split", "test", "--per-category", "1", "--out", str(tmp_path)]) == 0
    figures = json.loads((tmp_path / "scan.json").read_text())
    assert figures["n_objects"] == 7 and set(figures["per_category"]) >= {"storage", "trashcan"}
    assert 0 < figures["scan_s"] < 30 and np.isfinite(figures["gen_s"])
    md = (tmp_path / "scan.md").read_text()
    assert "| scan_s" in md and "drake-recon bench scan" in md
