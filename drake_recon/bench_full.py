"""`drake-recon bench full`: the whole loop over held-out objects, in the layout of the paper's Table 1.

Per object three runs: the networks (the figure), the oracle (ground truth in their place:
the upper bound) and the exterior-only baseline (the networks' own C0, completed and meshed
as one body with no interaction: what a scan alone recovers of the interior). Objects run in
worker processes, or on a Ray cluster (``--ray ADDRESS``, with Ray installed by the user).
Each run keeps its folder (report.html, twin) under ``OUT/objects/``.
"""

from __future__ import annotations

import csv
import dataclasses as dc
import multiprocessing
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from drake_recon.errors import InputError
from drake_recon.objects.categories import CATEGORIES, seeds_of

KEYS = ("A_action", "mIoU_start", "mIoU_end", "A_seg_start", "A_seg_end", "E_comp_cd", "E_comp_emd", "E_recon_cd", "E_recon_emd",
        "cd_floor", "emd_floor", "E_mo_dir", "E_mo_pos", "E_mo_pos_at_part", "E_range_deg", "E_range", "interior_coverage", "interior_coverage_revealable",
        "interior_coverage_sealed", "interior_revealable_share", "twin_cd", "registration_mm", "pull_frame_mm", "n_parts_true", "n_parts_found")
# The exterior-only run's figures, by the names the bench gives them.
BASELINE = {k: "exterior_only_" + k.removeprefix("interior_") for k in ("interior_coverage", "interior_coverage_revealable",
                                                                          "interior_coverage_sealed")}
# Table 1 of the paper (average over its 7 categories) and the targets.
PAPER = {"A_action": "0.41", "mIoU_start": "0.957", "mIoU_end": "0.963", "A_seg_start": "0.989", "A_seg_end": "0.990",
         "E_comp_cd": "0.254", "E_comp_emd": "1.583", "E_recon_cd": "0.448", "E_recon_emd": "0.999", "E_mo_dir": "2.00",
         "E_mo_pos": "1.13"}
TARGET = {"A_action": ">= 0.8", "mIoU_end": ">= 0.975", "E_recon_cd": "<= 0.30", "E_mo_dir": "<= 0.5", "E_mo_pos": "<= 0.5",
          "interior_coverage": ">= 0.9", "wall_s": "<= 180"}
WORKERS = 2


@dc.dataclass(frozen=True)
class FullJob:
    category: str
    seed: int
    oracle: bool
    out: str

    @property
    def name(self) -> str:
        return f"{self.category}_{self.seed}_{'oracle' if self.oracle else 'network'}"


def run_one(job: FullJob) -> tuple[FullJob, dict]:
    from drake_recon.objects.source import ObjectSource
    from drake_recon.reconstruct_job import exterior_only, reconstruct
    from drake_recon.reconstruction import ReconstructConfig

    out = Path(job.out) / job.name
    report = reconstruct(ObjectSource(category=job.category, seed=job.seed), out, seed=job.seed, oracle=job.oracle,
                         resume=(out / "c0").is_dir(), quiet=True, config=ReconstructConfig(replay=False))
    row = {k: report[k] for k in KEYS} | {"wall_s": report["timing"]["total_s"], "stop_reason": report["stop_reason"]}
    if not job.oracle:
        baseline = exterior_only(out)
        row |= {name: baseline[k] for k, name in BASELINE.items()}
    return job, row


def network_runs(out: Path) -> list[Path]:
    """The folders of a finished bench's network runs, which the offline benchmarks re-score."""
    runs = sorted(out.glob("objects/*_network"))
    if not runs:
        raise InputError(f"no network runs under {out}/objects: give a `drake-recon bench full --out` folder")
    return runs


def saved_part(run: Path, name: str, suffix: str) -> Path:
    """The file (``.npz`` clouds or ``.obj`` mesh) of a run's reconstructed part, from the iteration that made it."""
    return max(run.glob(f"iter_*/{name}{suffix}"), key=lambda f: int(f.parent.name.split("_")[1]))


def _pool(ray: str | None, workers: int):
    if ray is None:
        return multiprocessing.get_context("spawn").Pool(workers)
    try:
        from ray.util.multiprocessing import Pool
    except ImportError as e:
        raise InputError("--ray needs Ray on this machine and the cluster's (pip install 'ray[default]')") from e
    return Pool(ray_address=ray)


def _average(rows: list[dict], keys) -> dict:
    """Mean over categories of the per-category means (the paper's average), NaNs left out."""
    per_category = {}
    for c in CATEGORIES:
        mine = [r for r in rows if r["category"] == c]
        if mine:
            per_category[c] = {k: _nanmean([r.get(k, np.nan) for r in mine]) for k in keys}
    return {k: _nanmean([v[k] for v in per_category.values()]) for k in keys} | {"per_category": per_category}


def _nanmean(xs) -> float:
    xs = [float(x) for x in xs if x is not None and np.isfinite(x)]
    return float(np.mean(xs)) if xs else float("nan")


def bench_full(split: str, per_category: int, work: Path, out: Path, ray: str | None = None) -> tuple[dict, list]:
    objects = out / "objects"
    jobs = [FullJob(c, s, oracle, str(objects)) for c in CATEGORIES for s in seeds_of(split, per_category) for oracle in (False, True)]
    with _pool(ray, WORKERS) as pool:
        done = list(tqdm(pool.imap_unordered(run_one, jobs), total=len(jobs), desc="bench full", unit="run", file=sys.stderr))
    rows = sorted(({"category": j.category, "seed": j.seed, "mode": "oracle" if j.oracle else "network"} | r for j, r in done),
                  key=lambda r: (CATEGORIES.index(r["category"]), r["seed"], r["mode"]))
    network = [r for r in rows if r["mode"] == "network"]
    oracle = [r for r in rows if r["mode"] == "oracle"]
    figures = _average(network, KEYS + ("wall_s",))
    figures["oracle"] = _average(oracle, KEYS + ("wall_s",))
    figures["exterior_only"] = _average(network, tuple(BASELINE.values()))
    figures["runs"] = rows
    with open(out / "full.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    table = [(f"{k} (networks / oracle)", f"{figures[k]:.3f} / {figures['oracle'][k]:.3f}", PAPER.get(k, "-"), TARGET.get(k, ""))
             for k in KEYS + ("wall_s",)]
    table += [(f"{k}, exterior-only baseline", f"{figures['exterior_only'][name]:.3f}", "-", "") for k, name in BASELINE.items()]
    table += [(f"{c}: A_action / mIoU_end / E_recon_cd / coverage", f"{v['A_action']:.2f} / {v['mIoU_end']:.3f} / {v['E_recon_cd']:.2f} / "
               f"{v['interior_coverage']:.2f}", "-", "") for c, v in figures["per_category"].items()]
    return figures, table
