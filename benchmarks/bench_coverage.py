"""Where a `bench full` run's interior coverage is lost: on the body's interior the opened states' scans saw,
on the body's interior no scan saw (left to the completion), or on the moving parts' interiors.

A body interior sample counts as seen when an opened-state scan (`iter_K/scan.npz`) has a body point the
scanner's truth flags interior within SEEN_REACH of it (the scans' 8,192 points are sparser than the
coverage radius, so "seen" means "near what a scan measured", not "measured at that spot"). Covered is
interior coverage's own test (`Truth.interior_covered`) on the run's saved meshes. Run:
    .venv/bin/python benchmarks/bench_coverage.py runs/bench_full33
"""

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from tqdm import tqdm

from drake_recon.bench_full import network_runs, saved_part
from drake_recon.errors import InputError
from drake_recon.reconstruct_job import run_truth

SEEN_REACH = 0.025  # normalised units: about the scans' point spacing on a body


def split(run: Path) -> dict:
    truth = run_truth(run)
    report = json.loads((run / "report.json").read_text())
    meshes = [trimesh.load(run / "body" / "body.obj", force="mesh")]
    meshes += [trimesh.load(saved_part(run, p["name"], ".obj"), force="mesh") for p in report["parts"]]
    covered = truth.interior_covered(meshes)
    body = truth.gt.body_index
    scans = [np.load(f) for f in sorted(run.glob("iter_*/scan.npz"))]
    measured = [s["points"][(s["part_ids"] == body) & s["interior"].astype(bool)] for s in scans]
    measured = np.concatenate(measured) if measured else np.zeros((0, 3))
    inner = truth.norm(truth.surfaces[body][truth.interior[body]])
    seen = (cKDTree(truth.norm(measured)).query(inner)[0] < SEEN_REACH) if len(measured) else np.zeros(len(inner), bool)
    parts = np.concatenate([c for k, c in enumerate(covered) if k != body] or [np.zeros(0, bool)])
    return {"n_body": len(inner), "n_seen": int(seen.sum()), "covered_seen": int(covered[body][seen].sum()),
            "covered_unseen": int(covered[body][~seen].sum()), "n_parts": len(parts), "covered_parts": int(parts.sum()),
            "interior_coverage": report["interior_coverage"]}


def share(a: int, b: int) -> str:
    return f"{a / b:.3f}" if b else "  -  "


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("bench", type=Path, help="a `drake-recon bench full --out` folder")
    args = ap.parse_args()
    try:
        runs = network_runs(args.bench)
    except InputError as e:
        sys.exit(str(e))
    rows = {run.name: split(run) for run in tqdm(runs, desc="coverage", unit="run", file=sys.stderr)}
    print(f"{'run':<24}{'coverage':>9}{'body seen':>11}{'covered seen':>14}{'unseen':>8}{'parts':>7}")
    for name, r in rows.items():
        print(f"{name:<24}{r['interior_coverage']:>9.3f}{share(r['n_seen'], r['n_body']):>11}{share(r['covered_seen'], r['n_seen']):>14}"
              f"{share(r['covered_unseen'], r['n_body'] - r['n_seen']):>8}{share(r['covered_parts'], r['n_parts']):>7}")
    total = {k: sum(r[k] for r in rows.values()) for k in ("n_body", "n_seen", "covered_seen", "covered_unseen", "n_parts", "covered_parts")}
    print(f"{'pooled':<24}{'':>9}{share(total['n_seen'], total['n_body']):>11}{share(total['covered_seen'], total['n_seen']):>14}"
          f"{share(total['covered_unseen'], total['n_body'] - total['n_seen']):>8}{share(total['covered_parts'], total['n_parts']):>7}")
    print(f"mean interior coverage {np.mean([r['interior_coverage'] for r in rows.values()]):.3f} (target >= 0.9; the paper reports none)")
    print(f"reproduce: .venv/bin/python benchmarks/bench_coverage.py {args.bench}", file=sys.stderr)
