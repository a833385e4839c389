"""Scan speed: generation time per object and scan time per state, over held-out objects.

Prints the table (ours beside the paper's figure, where it has one) and the command.
Run: .venv/bin/python benchmarks/bench_scan.py [--per-category N] [--out DIR]
"""

import argparse
from pathlib import Path

from drake_recon.bench import run_bench

if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--per-category", type=int, default=3)
    ap.add_argument("--out", default="runs/bench")
    args = ap.parse_args()
    run_bench("scan", "test", args.per_category, Path(args.out))
