"""Re-mesh a `bench full` run's saved clouds and score the meshes, without running the robot again.

The loop's meshes feed nothing the robot decides, so the clouds each network run saved
(`iter_K/part_N.npz`, `body/body.npz`: merged and completed) are all a meshing change needs:
minutes instead of a bench's hour. The meshes are made as the loop makes them (`network_mesh`): a part's from its completion with the
measured points it left out, the body's from its completion, the walls of both as plates (from each one's scanned
cloud), and the body carved by the free space its run's scans saw. Prints E_recon CD
(x1e3), EMD (x1e2) and interior coverage per run and their means for every mesher asked, beside the run's own report
and the paper's figures.
Run:
    .venv/bin/python benchmarks/bench_remesh.py runs/bench_full30 [--mesher undc ball_pivoting]
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from drake_recon.bench import COMPLETION_TARGETS, PAPER_COMPLETION
from drake_recon.bench_full import network_runs, saved_part
from drake_recon.errors import InputError
from drake_recon.objects.ground_truth import GroundTruth
from drake_recon.reconstruct_job import run_truth
from drake_recon.reconstruction import saved_fittings
from perception.interaction_data import scan_frame
from perception.meshing import DEFAULT_MESHER, MESHERS, network_mesh
from perception.scanning import Scan

SURFACE = ("E_recon_cd", "E_recon_emd")  # a mean over the body and the parts
FIGURES = (*SURFACE, "interior_coverage")


def clouds(run: Path, gt: GroundTruth, report: dict) -> list[tuple[str, dict, int, str]]:
    """(name, saved clouds: scanned ``partial_*`` and ``completed``, world frame, true part, ``mesh_cloud``'s kind) of
    the body (its ``body.npz``) and every reconstructed part."""
    names = [p.name for p in gt.parts]
    out = [("body", np.load(run / "body" / "body.npz"), gt.body_index, "body")]
    for part in report["parts"]:
        out.append((part["name"], np.load(saved_part(run, part["name"], ".npz")), names.index(part["true_part"]),
                    "panel" if part["fitted"]["type"] == "revolute" else "part"))
    return out


def score(run: Path, report: dict, meshers: list[str]) -> dict:
    truth = run_truth(run)
    items = clouds(run, truth.gt, report)
    c0 = Scan.load(run / "c0" / "scan.npz")
    T_NS = scan_frame(c0.points)  # the loop's normalisation, from its own C0
    seen_by = [c0, *(Scan.load(f) for f in sorted(run.glob("iter_*/scan.npz")))]  # the free space that carves the body
    out = {}
    for mesher in meshers:
        meshes, errors = [], []
        for k, (name, saved, part, kind) in enumerate(items):
            truth.rng = np.random.default_rng(k)  # the same truth draws for every mesher
            try:
                meshes.append(network_mesh(saved["completed"], saved["partial_points"], saved["partial_normals"], kind, T_NS,
                                           mesher, seen_by, saved_fittings(saved))[0])
            except InputError:  # that mesher made nothing of this cloud: it scores as missing
                continue
            errors.append(truth.surface_errors(part, None, meshes[-1]))
        out[mesher] = {f: float(np.mean([e[f] for e in errors])) if errors else float("nan") for f in SURFACE}
        out[mesher] |= {"interior_coverage": truth.interior_coverage(meshes), "parts_meshed": f"{len(meshes)}/{len(items)}"}
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("bench", type=Path, help="a `drake-recon bench full --out` folder")
    ap.add_argument("--mesher", nargs="+", choices=MESHERS, default=[DEFAULT_MESHER])
    args = ap.parse_args()
    try:
        runs = network_runs(args.bench)
    except InputError as e:
        sys.exit(str(e))
    rows = {}
    for i, run in enumerate(runs):
        print(f"[remesh] {i + 1}/{len(runs)} {run.name}", file=sys.stderr, flush=True)
        report = json.loads((run / "report.json").read_text())
        rows[run.name] = {"bench": {k: report[k] for k in FIGURES}, **score(run, report, args.mesher)}
    print(f"{'run':<24}" + "".join(f"{m + ' CD / EMD / coverage':>36}" for m in ["bench"] + args.mesher))
    for name, r in [*rows.items(), ("mean", {m: {k: np.mean([r[m][k] for r in rows.values()]) for k in FIGURES} for m in ["bench"] + args.mesher})]:
        print(f"{name:<24}" + "".join(f"{r[m]['E_recon_cd']:>20.3f} / {r[m]['E_recon_emd']:.3f} / {r[m]['interior_coverage']:.3f}"
                                      for m in ["bench"] + args.mesher))
    print(f"paper: E_recon CD {PAPER_COMPLETION['E_recon_cd']} (x1e3), EMD {PAPER_COMPLETION['E_recon_emd']} (x1e2); "
          f"targets E_recon CD <= {COMPLETION_TARGETS['E_recon_cd']}, EMD <= {COMPLETION_TARGETS['E_recon_emd']}, interior coverage >= 0.9")
    print(f"reproduce: .venv/bin/python benchmarks/bench_remesh.py {args.bench} --mesher {' '.join(args.mesher)}", file=sys.stderr)
