"""`drake-recon bench STAGE`: measured figures over held-out objects, as JSON and a Markdown table.

Each stage is one function returning (figures, rows); the paper's figure, where one
exists, stands beside ours in the table. Later stages register here.
"""

from __future__ import annotations

import json
import multiprocessing
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from drake_recon.objects.categories import CATEGORIES, generate, seeds_of, split_of
from drake_recon.objects.export import write_object
from drake_recon.world import Scenario, build_world
from perception.scanning import Scanner

SCAN_TARGET_S = 1.0
WORKERS = 2  # the machine's cores


def bench_scan(split: str, per_category: int, work: Path) -> tuple[dict, list[tuple[str, str, str, str]]]:
    """Generation time per object and scan time per state (rest, and each part fully open)."""
    gen, scan, dome = [], [], []
    per_cat: dict[str, dict] = {}
    jobs = [(c, s) for c in CATEGORIES for s in seeds_of(split, per_category)]
    for category, seed in tqdm(jobs, desc="bench scan", unit="object", file=sys.stderr):
        t0 = time.perf_counter()
        gt = write_object(generate(category, seed), work / f"{category}_{seed}", split=split_of(seed))
        gen_s = time.perf_counter() - t0
        world = build_world(Scenario(object_dir=str(work / f"{category}_{seed}")))
        scanner = Scanner(world)
        t0 = time.perf_counter()
        scanner.prepare_ground_truth()
        dome.append(time.perf_counter() - t0)
        rng = np.random.default_rng(seed)
        states = [{}] + [{p.name: 1.0} for p in gt.moving_parts]
        times, interior = [], []
        for fractions in states:
            context = world.diagram.CreateDefaultContext()
            world.set_open_fractions(context, fractions)
            t0 = time.perf_counter()
            s = scanner.scan(context, rng)
            times.append(time.perf_counter() - t0)
            interior.append(float(s.interior.mean()))
        gen.append(gen_s)
        scan += times
        c = per_cat.setdefault(category, {"gen_s": [], "scan_s": [], "interior_share_rest": [], "interior_share_open": []})
        c["gen_s"].append(gen_s)
        c["scan_s"] += times
        c["interior_share_rest"].append(interior[0])
        c["interior_share_open"] += interior[1:]
    figures = {
        "gen_s": statistics.median(gen), "scan_s": statistics.median(scan), "scan_s_max": max(scan),
        "dome_s": statistics.median(dome), "n_objects": len(gen), "n_states": len(scan), "target_scan_s": SCAN_TARGET_S,
        "per_category": {k: {"gen_s": statistics.median(v["gen_s"]), "scan_s": statistics.median(v["scan_s"]),
                             "interior_share_rest": float(np.mean(v["interior_share_rest"])),
                             "interior_share_open": float(np.mean(v["interior_share_open"])) if v["interior_share_open"] else 0.0}
                         for k, v in per_cat.items()},
    }
    rows = [("gen_s (median per object)", f"{figures['gen_s']:.3f}", "-", ""),
            ("scan_s (median per state: 3 views 640x480, fusion, normals, FPS 8192)", f"{figures['scan_s']:.3f}", "-",
             f"target < {SCAN_TARGET_S}"),
            ("scan_s max", f"{figures['scan_s_max']:.3f}", "-", ""),
            ("dome_s (ground-truth visibility per object, not part of a scan)", f"{figures['dome_s']:.3f}", "-", "")]
    rows += [(f"{k}: scan_s / interior share rest / open", f"{v['scan_s']:.3f} / {v['interior_share_rest']:.3f} / {v['interior_share_open']:.3f}", "-", "")
             for k, v in figures["per_category"].items()]
    return figures, rows


def interact_one(job: tuple) -> tuple[str, int, dict]:
    """One oracle interaction (a worker process's job): (category, seed, work folder[, cup model])."""
    from drake_recon.interact_job import interact
    from drake_recon.objects.source import ObjectSource

    category, seed, work, *cup = job
    out = Path(work) / f"{category}_{seed}{'_' + cup[0] if cup else ''}"
    report = interact(ObjectSource(category=category, seed=seed), out, seed=seed, replay=False, quiet=True, cup=cup[0] if cup else "force")
    return category, seed, report


def bench_robot(split: str, per_category: int, work: Path) -> tuple[dict, list[tuple[str, str, str, str]]]:
    """The oracle interaction loop over held-out objects, two worker processes."""
    jobs = [(c, s, str(work)) for c in CATEGORIES for s in seeds_of(split, per_category)]
    with multiprocessing.get_context("spawn").Pool(WORKERS) as pool:
        reports = list(tqdm(pool.imap_unordered(interact_one, jobs), total=len(jobs), desc="bench robot", unit="object", file=sys.stderr))
    parts = {c: [] for c in CATEGORIES}
    listing = []
    for category, seed, report in sorted(reports, key=lambda r: (CATEGORIES.index(r[0]), r[1])):
        parts[category] += [p for p in report["parts"] if not p.get("skipped")]
        listing += [{"category": category, "seed": seed, "part": p["part"], "success": p["success"],
                     "result": p.get("reason") or (p["actions"][-1]["result"] if p.get("actions") else ""),
                     "opened_fraction": p.get("opened_fraction"), "errors": p.get("errors")} for p in report["parts"]]

    def summary(ps):
        ok = [p for p in ps if "errors" in p]  # every part the robot fitted, opened enough or not
        return {"n_parts": len(ps), "success_rate": sum(p["success"] for p in ps) / len(ps) if ps else float("nan"),
                "E_mo_dir": _mean([p["errors"]["E_mo_dir"] for p in ok]),
                "E_mo_pos": _mean([p["errors"]["E_mo_pos"] for p in ok if "E_mo_pos" in p["errors"]]),
                "angle_deg": _mean([p["errors"]["angle_deg"] for p in ok]),
                "E_mo_dir_median": _median([p["errors"]["E_mo_dir"] for p in ok]),
                "E_mo_pos_median": _median([p["errors"]["E_mo_pos"] for p in ok if "E_mo_pos" in p["errors"]]),
                "opened_fraction": _mean([p["opened_fraction"] for p in ps]),
                "type_correct": _mean([float(p["type_correct"]) for p in ok]),
                "restored": _mean([float(p["restored"]) for p in ok]),
                "wall_s_per_part": _mean([p["timing"]["total_s"] for p in ps])}

    figures = summary([p for ps in parts.values() for p in ps])
    figures["oracle"] = True
    figures["per_category"] = {c: summary(ps) for c, ps in parts.items() if ps}
    figures["parts"] = listing
    paper = {"E_mo_dir": "2.00 (Ditto 9.68)", "E_mo_pos": "1.13 (Ditto 5.21)"}
    target = {"success_rate": ">= 0.95", "E_mo_dir": "<= 0.05", "E_mo_pos": "<= 0.5", "wall_s_per_part": "< 20"}
    rows = [(k, f"{figures[k]:.4f}", paper.get(k, "-"), target.get(k, "")) for k in
            ("success_rate", "E_mo_dir", "E_mo_pos", "E_mo_dir_median", "E_mo_pos_median", "angle_deg", "opened_fraction",
             "type_correct", "restored", "wall_s_per_part")]
    rows += [(f"{c}: success / E_mo_dir / E_mo_pos / opened", f"{v['success_rate']:.2f} / {v['E_mo_dir']:.4f} / {v['E_mo_pos']:.4f} / "
              f"{v['opened_fraction']:.2f}", "-", "") for c, v in figures["per_category"].items()]
    rows.append(("actions", "ORACLE: chosen from ground truth", "", ""))
    return figures, rows


def _mean(xs) -> float:
    return float(np.mean(xs)) if xs else float("nan")


def _median(xs) -> float:
    return float(np.median(xs)) if xs else float("nan")


STAGES = {"scan": bench_scan, "robot": bench_robot}


def run_bench(stage: str, split: str, per_category: int, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    command = f"drake-recon bench {stage} --split {split} --per-category {per_category} --out {shlex.quote(str(out))}"
    with tempfile.TemporaryDirectory(prefix=f"bench_{stage}_") as work:
        figures, rows = STAGES[stage](split, per_category, Path(work))
    figures = {"stage": stage, "split": split, "per_category_n": per_category, "command": command, **figures}
    (out / f"{stage}.json").write_text(json.dumps(figures, indent=1) + "\n")
    table = [f"# bench {stage} ({split} split, {per_category} per category)", "",
             "| figure | ours | paper | note |", "|---|---|---|---|"]
    table += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    table += ["", f"Reproduce: `{command}`", ""]
    (out / f"{stage}.md").write_text("\n".join(table))
    print("\n".join(table))
    return figures
