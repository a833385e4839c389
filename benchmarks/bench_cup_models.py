"""Which suction model tracks the part better: the SAP distance constraint or the spring LeafSystem.

Runs the oracle interaction on the same held-out objects with both and prints the fitted-axis
errors (x1e2) and the success rate side by side. Run:
    .venv/bin/python benchmarks/bench_cup_models.py [--per-category N]
"""

import argparse
import sys
import tempfile

import numpy as np

from drake_recon.bench import InteractJob, run_jobs
from drake_recon.objects.categories import CATEGORIES, seeds_of

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-category", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as work:
        jobs = [InteractJob(c, s, work, cup) for cup in ("constraint", "force") for c in CATEGORIES for s in seeds_of("test", args.per_category)]
        results = run_jobs(jobs, "cup models")
    print(f"{'model':<11} {'parts':>5} {'success':>8} {'E_mo_dir mean':>14} {'median':>8} {'E_mo_pos mean':>14} {'median':>8}")
    for cup in ("constraint", "force"):
        parts = [p for job, r in results if job.cup == cup for p in r["parts"] if not p.get("skipped")]
        e = [p["errors"] for p in parts if "errors" in p]
        d = [x["E_mo_dir"] for x in e]
        q = [x["E_mo_pos"] for x in e if "E_mo_pos" in x]
        print(f"{cup:<11} {len(parts):>5} {np.mean([p['success'] for p in parts]):>8.2f} {np.mean(d):>14.4f} {np.median(d):>8.4f} "
              f"{np.mean(q):>14.4f} {np.median(q):>8.4f}")
    print("paper: E_mo_dir 2.00, E_mo_pos 1.13 (x1e2)")
    print(f"reproduce: .venv/bin/python benchmarks/bench_cup_models.py --per-category {args.per_category}", file=sys.stderr)
