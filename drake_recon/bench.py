"""`drake-recon bench STAGE`: measured figures over held-out objects, as JSON and a Markdown table.

Each stage is one function (split, per_category, work, out) returning (figures, rows), its
pictures written to out; the paper's figure, where one
exists, stands beside ours in the table. Later stages register here.
"""

from __future__ import annotations

import dataclasses as dc
import json
import multiprocessing
import shlex
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from drake_recon.bench_full import bench_full
from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError
from drake_recon.objects.categories import CATEGORIES, generate, seeds_of, split_of
from drake_recon.objects.export import write_object
from drake_recon.world import Scenario, build_world
from perception.scanning import Scanner
from planning.opening import OPENINGS, OpeningConfig

SCAN_TARGET_S = 1.0
WORKERS = 2  # the machine's cores
HARD_VARIANTS = ("sliding", "nested")  # issue 8's hard parts (storage only), with the informed opening


def bench_scan(split: str, per_category: int, work: Path, out: Path) -> tuple[dict, list[tuple[str, str, str, str]]]:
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


@dc.dataclass(frozen=True)
class InteractJob:
    """One interaction run in a worker process; ``model`` None means oracle actions."""

    category: str
    seed: int
    work: str
    cup: str = "force"
    model: str | None = None
    opening: str = "informed"
    variant: str = "default"

    @property
    def name(self) -> str:
        return f"{self.category}_{self.variant}_{self.seed}_{self.cup}_{Path(self.model).stem if self.model else 'oracle'}_{self.opening}"


def interact_one(job: InteractJob) -> tuple[InteractJob, dict]:
    from drake_recon.interact_job import interact
    from drake_recon.objects.source import ObjectSource

    report = interact(ObjectSource(category=job.category, seed=job.seed, variant=job.variant), Path(job.work) / job.name, seed=job.seed, replay=False,
                      quiet=True, cup=job.cup, oracle=job.model is None, opening=OpeningConfig(mode=job.opening),
                      **({"model": Path(job.model)} if job.model else {}))
    return job, report


def bench_robot(split: str, per_category: int, work: Path, out: Path) -> tuple[dict, list[tuple[str, str, str, str]]]:
    """The oracle interaction loop over held-out objects, two worker processes; each object twice, with
    the informed opening (the figures) and with the paper's single pull (its opened fraction beside)."""
    seeds = seeds_of(split, per_category)
    jobs = [InteractJob(c, s, str(work), opening=o) for c in CATEGORIES for s in seeds for o in OPENINGS]
    jobs += [InteractJob("storage", s, str(work), variant=v) for v in HARD_VARIANTS for s in seeds]
    parts = {o: {c: [] for c in CATEGORIES} for o in OPENINGS}
    hard = {v: [] for v in HARD_VARIANTS}
    listing = []
    for job, report in run_jobs(jobs, "bench robot"):
        category, seed = job.category, job.seed
        (hard[job.variant] if job.variant in hard else parts[job.opening][category]).extend(report["parts"])
        listing += [{"category": category, "variant": job.variant, "seed": seed, "opening": job.opening, "part": p["part"],
                     "behind": p.get("behind"), "success": p["success"], "restored": p.get("restored"),
                     "result": p.get("reason") or (p["actions"][-1]["result"] if p.get("actions") else ""),
                     "informed": p["actions"][-1].get("informed") if p.get("actions") else None,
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
                "opened_above_0.8": _mean([float(p["opened_fraction"] > 0.8) for p in ps]),
                "type_correct": _mean([float(p["type_correct"]) for p in ok]),
                "restored": _mean([float(p["restored"]) for p in ok]),
                "wall_s_per_part": _mean([p["timing"]["total_s"] for p in ps])}

    informed_parts, single_parts = ([p for ps in parts[o].values() for p in ps] for o in OPENINGS)
    figures, single = summary(informed_parts), summary(single_parts)
    figures["oracle"] = True
    figures["opened_fraction_informed"], figures["opened_fraction_single"] = figures["opened_fraction"], single["opened_fraction"]
    figures["opened_above_0.8_single"] = single["opened_above_0.8"]
    figures["single"] = single | {"per_category": {c: summary(ps) for c, ps in parts["single"].items() if ps}}
    figures["per_category"] = {c: summary(ps) for c, ps in parts["informed"].items() if ps}
    for v, ps in hard.items():
        figures[f"success_{v}"] = summary(ps)["success_rate"]
        figures[v] = summary(ps) | {"n_objects": len(seeds), "inner_success": _mean([float(p["success"]) for p in ps if p.get("behind")])}
    figures["parts"] = listing
    paper = {"E_mo_dir": "2.00 (Ditto 9.68)", "E_mo_pos": "1.13 (Ditto 5.21)"}
    target = {"success_rate": ">= 0.95", "E_mo_dir": "<= 0.05", "E_mo_pos": "<= 0.5", "wall_s_per_part": "< 20",
              "opened_fraction_informed": ">= 0.9", "opened_above_0.8": ">= 0.9", "success_sliding": ">= 0.8", "success_nested": ">= 0.8"}
    rows = [(k, f"{figures[k]:.4f}", paper.get(k, "-"), target.get(k, "")) for k in
            ("success_rate", "E_mo_dir", "E_mo_pos", "E_mo_dir_median", "E_mo_pos_median", "angle_deg", "opened_fraction_informed",
             "opened_above_0.8", "opened_fraction_single", "opened_above_0.8_single", "type_correct", "restored", "wall_s_per_part",
             "success_sliding", "success_nested")]
    rows += [(f"{v}: opened / restored / inner part success", f"{figures[v]['opened_fraction']:.2f} / {figures[v]['restored']:.2f} / "
              f"{figures[v]['inner_success']:.2f}", "-", f"storage, {len(seeds)} seeds") for v in HARD_VARIANTS]
    rows.append(("single pull: success / E_mo_dir / E_mo_pos / restored / s per part",
                 " / ".join(f"{figures['single'][k]:.4f}" for k in ("success_rate", "E_mo_dir", "E_mo_pos", "restored", "wall_s_per_part")),
                 "-", "the paper's pull"))
    rows += [(f"{c}: success / E_mo_dir / E_mo_pos / opened (single)", f"{v['success_rate']:.2f} / {v['E_mo_dir']:.4f} / "
              f"{v['E_mo_pos']:.4f} / {v['opened_fraction']:.2f} ({figures['single']['per_category'][c]['opened_fraction']:.2f})", "-", "")
             for c, v in figures["per_category"].items()]
    rows.append(("actions", "ORACLE: chosen from ground truth", "", ""))
    return figures, rows


PAPER_A_ACTION = {"storage": 0.21, "table": 0.25, "refrigerator": 0.25, "microwave": 0.68, "dishwasher": 0.58, "oven": 0.38,
                  "trashcan": 0.58}
LABEL_SOURCES = {"rule": "interaction.pt", "where2act": "interaction_where2act.pt"}


def bench_interaction(split: str, per_category: int, work: Path, out: Path) -> tuple[dict, list[tuple[str, str, str, str]]]:
    """Label cost, network speed, and the network-driven loop with the Fetch, for both label sources in one run."""
    from perception.interaction_net import InteractionNet

    nets = {k: InteractionNet.load(MODELS_DIR / f) for k, f in LABEL_SOURCES.items()}  # fail before the minutes of work
    timing = label_and_inference_times(nets, split, work)
    jobs = [InteractJob(c, s, str(work), model=str(MODELS_DIR / f)) for f in LABEL_SOURCES.values()
            for c in CATEGORIES for s in seeds_of(split, per_category)]
    runs = run_jobs(jobs, "bench interaction")
    figures: dict = {**timing}
    for source, f in LABEL_SOURCES.items():
        mine = [(j, r) for j, r in runs if Path(j.model).name == f]
        per_cat = {}
        for c in CATEGORIES:
            rs = [r for j, r in mine if j.category == c]
            per_cat[c] = {"A_action": sum(r["n_parts_found"] for r in rs) / max(sum(r["n_actions"] for r in rs), 1),
                          "termination_exact": _mean([float(r["termination_exact"]) for r in rs]),
                          "parts_found": sum(r["n_parts_found"] for r in rs), "parts_true": sum(r["n_parts_true"] for r in rs),
                          "actions": sum(r["n_actions"] for r in rs)}
        reports = [r for _, r in mine]
        summary = {"A_action": _mean([v["A_action"] for v in per_cat.values()]),  # the paper averages over categories
                   "termination_exact": _mean([float(r["termination_exact"]) for r in reports]),
                   "parts_found_share": sum(r["n_parts_found"] for r in reports) / max(sum(r["n_parts_true"] for r in reports), 1),
                   "n_actions": sum(r["n_actions"] for r in reports),  # 0: the map never crossed T_a, A_action says nothing
                   "per_category": per_cat,
                   "objects": [{"category": j.category, "seed": j.seed, "A_action": r["A_action"], "found": r["n_parts_found"],
                                "true": r["n_parts_true"], "actions": r["n_actions"], "stop": r["stop_reason"]} for j, r in mine]}
        if source == "rule":
            figures.update({"A_action": summary["A_action"], "termination_exact": summary["termination_exact"],
                            "parts_found_share": summary["parts_found_share"], "per_category": per_cat, "objects": summary["objects"]})
        else:
            figures.update({"A_action_where2act": summary["A_action"], "termination_exact_where2act": summary["termination_exact"],
                            "parts_found_share_where2act": summary["parts_found_share"], "where2act": summary})
    figures["executor"] = "the Fetch (robot issue): base placement, IK, compliant pull, restore"
    figures["masking"] = "opened parts masked out of the cloud by ground-truth part labels (the interaction alone; bench full runs the loop with segmentation)"
    for job, _ in runs:  # one picture per category: the first object's first map, with the chosen action
        src = Path(job.work) / job.name / "interactability.png"
        dst = out / f"interaction_{job.category}_{Path(job.model).stem}.png"
        if src.is_file() and not dst.exists():
            shutil.copy(src, dst)
    rows = [("A_action (Fetch executes; mean over categories)", f"{figures['A_action']:.3f}", "0.41 (Where2Act 0.16)", "target >= 0.8"),
            ("A_action, Where2Act-style labels (actions taken)",
             f"{figures['A_action_where2act']:.3f} ({figures['where2act']['n_actions']})", "0.16", "same network and training"),
            ("termination_exact (share of objects)", f"{figures['termination_exact']:.3f}", "-", ""),
            ("termination_exact, Where2Act-style labels", f"{figures['termination_exact_where2act']:.3f}", "-", ""),
            ("parts found / parts (rule / where2act)", f"{figures['parts_found_share']:.3f} / {figures['parts_found_share_where2act']:.3f}", "-", ""),
            ("T_test_s (one 4,096-point scan, this CPU)", f"{figures['T_test_s']:.4f}", "0.251 (Where2Act 1.203)", "target < 0.1"),
            ("T_gen_s (rule, per action sample, incl. sealability)", f"{figures['T_gen_s']:.2e}", "0.0012", ""),
            ("T_gen_where2act_s (one pull executed in Drake)", f"{figures['T_gen_where2act_s']:.4f}", "18.044", "")]
    rows += [(f"{c}: A_action rule / where2act (found/true, actions)",
              f"{v['A_action']:.2f} / {figures['where2act']['per_category'][c]['A_action']:.2f} ({v['parts_found']}/{v['parts_true']}, "
              f"{v['actions']})", f"{PAPER_A_ACTION[c]:.2f}", "") for c, v in figures["per_category"].items()]
    rows.append(("masking", "ground-truth part labels (bench full: the loop with segmentation)", "", ""))
    return figures, rows


def label_and_inference_times(nets: dict, split: str, work: Path) -> dict:
    """T_gen of both label sources and T_test of the network, on one held-out object per category."""
    from perception.interaction_data import scan_frame
    from perception.interaction_rules import rule_labels, sealable
    from perception.where2act_labels import Where2ActLabeller

    rule_s, w2a_s, test_s = [], [], []
    for c in tqdm(CATEGORIES, desc="label and inference times", unit="object", file=sys.stderr):
        seed = seeds_of(split, 1)[0]
        gt = write_object(generate(c, seed), work / f"timing_{c}", split=split_of(seed))
        world = build_world(Scenario(object_dir=str(work / f"timing_{c}")))
        rng = np.random.default_rng(seed)
        scan = Scanner(world).scan(world.diagram.CreateDefaultContext(), rng)
        joints = {k: (p.joint.type, p.joint.origin_world, p.joint.direction_world) for k, p in enumerate(gt.parts) if p.joint}
        t0 = time.perf_counter()
        ok = sealable(scan.points, scan.normals, scan.part_ids)
        dirs, _ = rule_labels(scan.points, scan.normals, scan.part_ids, joints, ok, rng)
        rule_s.append((time.perf_counter() - t0) / dirs[..., 0].size)
        labeller = Where2ActLabeller(work / f"timing_{c}")
        for i in rng.choice(len(scan.points), 10, replace=False):
            t0 = time.perf_counter()
            labeller.pull(scan.points[i].astype(float), dirs[i, 0], int(scan.part_ids[i]))
            w2a_s.append(time.perf_counter() - t0)
        T = scan_frame(scan.points)
        idx = np.random.default_rng(0).permutation(len(scan.points))[:4096]
        pts = scan.points[idx] @ T[:3, :3].T + T[:3, 3]
        for _ in range(3):
            t0 = time.perf_counter()
            nets["rule"].predict(pts, scan.normals[idx])
            test_s.append(time.perf_counter() - t0)
    return {"T_gen_s": statistics.median(rule_s), "T_gen_where2act_s": statistics.median(w2a_s), "T_test_s": statistics.median(test_s),
            "T_gen_note": "rule: sealability + scores of 10 directions per point, per (point, direction); "
                          "where2act: one 1.5 s pull of a free-floating cup simulated in Drake"}


PAPER_SEGMENTATION = {"full": (0.957, 0.963, 0.989, 0.990), "wo_motion": (0.951, 0.962, 0.982, 0.988),
                      "baseline": (0.928, 0.934, 0.963, 0.971)}  # mIoU start/end, A_seg start/end
SEGMENTATION_TARGETS = (0.97, 0.975, 0.99, 0.99)


def bench_segmentation(split: str, per_category: int, work: Path, out: Path) -> tuple[dict, list[tuple[str, str, str, str]]]:
    """The segmentation network and both ablations on the same held-out scan pairs, in one run."""
    from drake_recon.pictures import segmentation_picture
    from perception.segmentation_data import END_CLASSES, MotionNoise, SegmentationDataConfig, build_dataset, make_pair
    from perception.segmentation_net import VOTE_DRAWS, SegmentationNet
    from perception.train_segmentation import FIGURES, MODEL_FILES, load_objects, pair_index, score_pairs

    nets = {v: SegmentationNet.load(MODELS_DIR / f) for v, f in MODEL_FILES.items()}  # fail before the minutes of work
    files = build_dataset(work / "pairs", SegmentationDataConfig(split=split, per_category=per_category, workers=WORKERS))
    objects = load_objects(files)
    rng = np.random.default_rng(0)
    noise = MotionNoise()
    items = pair_index(objects)
    pairs = [make_pair(objects[i], j, rng, None, noise) for i, j in items]
    # The loop's later pairs: C0 already updated after another part of the same object.
    updated = [(i, j) for i, j in items if len(objects[i]["part"]) > 1]
    later = [make_pair(objects[i], j, rng, (j + 1) % len(objects[i]["part"]), noise) for i, j in updated]
    figures: dict = {"n_pairs": len(pairs), "n_objects": len(objects),
                     "motion_source": f"ground-truth joints placed as the robot's fit places them, with {noise.direction_deg} deg "
                                      f"and {noise.position} units of error (5x the fit's, bench robot)",
                     # The ablations compare only when trained on the same data; the table shows each one's.
                     "trained": {v: net.card.get("facts", {}).get("data", "unknown") for v, net in nets.items()}}
    ablations = {}
    for variant, net in nets.items():
        rows_v = score_pairs(net, tqdm(pairs, desc=f"bench segmentation ({variant})", unit="pair", file=sys.stderr))
        per_cat = {}
        for c in CATEGORIES:
            rs = [r for (i, _), r in zip(items, rows_v) if objects[i]["category"] == c]
            if rs:
                per_cat[c] = {k: _mean([r[k] for r in rs]) for k in FIGURES} | {"n_pairs": len(rs)}
        summary = {k: _mean([v[k] for v in per_cat.values()]) for k in FIGURES}  # the paper averages over categories
        summary["infer_s"] = _median([r["infer_s"] for r in rows_v])
        counts = np.sum([r["end_counts"] for r in rows_v], axis=0)  # (class, intersection/union) over all pairs
        summary["end_iou_per_class_pooled"] = dict(zip(END_CLASSES, (counts[:, 0] / np.maximum(counts[:, 1], 1)).round(4).tolist()))
        if variant == "full":
            figures.update(summary)
            figures["per_category"] = per_cat
            if later:
                rows_l = score_pairs(net, later)
                figures["updated_c0"] = {k: _mean([r[k] for r in rows_l]) for k in FIGURES} | {"n_pairs": len(later)}
            # What the loop labels: every point of the whole scans, by the network voting over draws (and by one draw).
            whole = [make_pair(objects[i], j, np.random.default_rng(n), None, noise, n_points=None) for n, (i, j) in enumerate(items)]
            figures["whole_scans"] = {"n_pairs": len(whole), "draws": VOTE_DRAWS, "points_per_scan": _median([len(p.xyz1) for p in whole])}
            for name, draws in (("voted", VOTE_DRAWS), ("one_draw", 1)):
                rows_w = score_pairs(net, whole, lambda p: net.label_scans(p, np.random.default_rng(0), draws))
                figures["whole_scans"][name] = {k: _mean([r[k] for r in rows_w]) for k in FIGURES} | {"infer_s": _median([r["infer_s"] for r in rows_w])}
            for c in per_cat:  # one picture per category: its first pair
                k = next(n for n, (i, _) in enumerate(items) if objects[i]["category"] == c)
                p = pairs[k]
                facing = p.normals0.mean(0) * np.array([1.0, 1.0, 0.0])  # most of a scan faces the first view
                segmentation_picture(p.xyz0, p.xyz1, net.predict(p), (p.labels0, p.labels1), 0.5 + facing / np.linalg.norm(facing),
                                     out / f"segmentation_{c}.png",
                                     f"{c}: part {int(objects[items[k][0]]['part'][items[k][1]])} "
                                     f"({objects[items[k][0]]['joint_type'][items[k][1]]}) opened "
                                     f"(mIoU start {rows_v[k]['mIoU_start']:.3f}, end {rows_v[k]['mIoU_end']:.3f})")
        else:
            ablations[variant] = summary | {"per_category": per_cat}
    figures["ablations"] = ablations
    names = {"full": "ours", "wo_motion": "without motion", "baseline": "Seg-baseline"}
    rows = []
    for variant in nets:
        v = figures if variant == "full" else ablations[variant]
        paper = PAPER_SEGMENTATION[variant]
        rows += [(f"{k} ({names[variant]})", f"{v[k]:.4f}", f"{paper[n]:.3f}", f"target >= {SEGMENTATION_TARGETS[n]}" if variant == "full" else "")
                 for n, k in enumerate(FIGURES)]
    rows.append(("infer_s per pair (this CPU; ours / without motion / baseline)",
                 " / ".join(f"{(figures if v == 'full' else ablations[v])['infer_s']:.3f}" for v in nets), "-", ""))
    rows.append(("end-scan IoU per class, pooled over pairs (static / moving / revealed)",
                 " / ".join(f"{v:.3f}" for v in figures["end_iou_per_class_pooled"].values()), "-", "small revealed areas weigh "
                 "as much as large ones in the per-pair mIoU"))
    if "updated_c0" in figures:
        u = figures["updated_c0"]
        rows.append((f"ours on pairs with C0 updated after another part ({u['n_pairs']}): mIoU start / end, A_seg start / end",
                     " / ".join(f"{u[k]:.4f}" for k in FIGURES), "-", ""))
    w = figures["whole_scans"]
    rows.append((f"ours on every point of the whole scans (median {w['points_per_scan']:.0f} a scan), the loop's labels: "
                 f"{w['draws']} draws of 4,096 voted; one draw, the rest by the nearest drawn point",
                 "; ".join(" / ".join(f"{w[v][k]:.4f}" for k in FIGURES) for v in ("voted", "one_draw")), "-",
                 f"{w['voted']['infer_s']:.2f} s a pair voted"))
    rows += [(f"{c}: mIoU start / end, A_seg start / end ({v['n_pairs']} pairs)", " / ".join(f"{v[k]:.4f}" for k in FIGURES), "-", "")
             for c, v in figures["per_category"].items()]
    rows.append(("motion vector", "ground truth + 5x the fit's error (said in the JSON)", "", ""))
    rows += [(f"trained on ({names[v]})", d, "", "") for v, d in figures["trained"].items()]
    return figures, rows


PAPER_COMPLETION = {"E_comp_cd": 0.254, "E_comp_emd": 1.583, "E_recon_cd": 0.448, "E_recon_emd": 0.999}
COMPLETION_TARGETS = {"E_comp_cd": 0.20, "E_comp_emd": 1.2, "E_recon_cd": 0.30, "E_recon_emd": 0.8}


def completed_test_parts(split: str, per_category: int, work: Path) -> tuple[list, list[np.ndarray], list[dict]]:
    """Held-out parts: their partial clouds, the network's completions, and E_comp per part."""
    from perception.completion_data import CompletionDataConfig
    from perception.completion_data import build_dataset as build_surfaces
    from perception.completion_net import CompletionNet
    from perception.segmentation_data import SegmentationDataConfig
    from perception.segmentation_data import build_dataset as build_pairs
    from perception.train_completion import evaluate, object_samples

    net = CompletionNet.load(MODELS_DIR / "completion.pt")  # fail before the minutes of work
    pairs = build_pairs(work / "pairs", SegmentationDataConfig(split=split, per_category=per_category, workers=WORKERS))
    surfaces = build_surfaces(work / "surfaces", CompletionDataConfig(split=split, per_category=per_category, workers=WORKERS))
    rng = np.random.default_rng(0)
    samples = [s for p, f in zip(pairs, surfaces) for s in object_samples(p, f, rng)]
    rows, completed = evaluate(net, tqdm(samples, desc="completion", unit="part", file=sys.stderr))
    return samples, completed, rows


def _per_category(rows: list[dict], keys: tuple[str, ...]) -> dict:
    out = {}
    for c in CATEGORIES:
        rs = [r for r in rows if r["category"] == c]
        if rs:
            out[c] = {k: _mean([r[k] for r in rs]) for k in keys} | {"n_parts": len(rs)}
    return out


def bench_completion(split: str, per_category: int, work: Path, out: Path) -> tuple[dict, list[tuple[str, str, str, str]]]:
    """E_comp (CD x1e3, EMD x1e2, object's normalised frame, 2,048 points) of the completion network, per part."""
    from drake_recon.pictures import completion_picture

    samples, completed, rows = completed_test_parts(split, per_category, work)
    keys = ("E_comp_cd", "E_comp_emd", "cd_floor", "emd_floor", "partial_cd")
    per_cat = _per_category(rows, keys)
    figures = {k: _mean([v[k] for v in per_cat.values()]) for k in keys}  # the paper averages over categories
    figures.update({"infer_s": _median([r["infer_s"] for r in rows]), "n_parts": len(rows), "per_category": per_cat,
                    "static_body": {k: _mean([r[k] for r in rows if r["static"]]) for k in keys},
                    "moving_parts": {k: _mean([r[k] for r in rows if not r["static"]]) for k in keys},
                    "input": "partial clouds cut from the noisy scan pairs by GROUND-TRUTH labels (segmentation is not yet in "
                             "the loop); moving parts brought back by the true motion with the robot's fit error",
                    "parts": rows})
    for c in per_cat:  # one picture per category: its first moving part
        k = next(i for i, s in enumerate(samples) if s.category == c and s.motion.any())
        completion_picture(samples[k].partial, completed[k], samples[k].truth, out / f"completion_{c}.png",
                           f"{c} {samples[k].part}: E_comp CD {rows[k]['E_comp_cd']:.3f} (floor {rows[k]['cd_floor']:.3f}), "
                           f"EMD {rows[k]['E_comp_emd']:.2f}")
    rows_md = [(f"{k} (mean over categories)", f"{figures[k]:.3f}", f"{PAPER_COMPLETION[k]:.3f}", f"target <= {COMPLETION_TARGETS[k]}")
               for k in ("E_comp_cd", "E_comp_emd")]
    rows_md += [("CD / EMD floor (two 2,048-point draws of the 8,192 truth samples that share none)",
                 f"{figures['cd_floor']:.3f} / {figures['emd_floor']:.2f}", "-", ""),
                ("CD of the partial input itself", f"{figures['partial_cd']:.3f}", "-", ""),
                ("static bodies / moving parts: E_comp CD", f"{figures['static_body']['E_comp_cd']:.3f} / "
                 f"{figures['moving_parts']['E_comp_cd']:.3f}", "-", ""),
                ("infer_s per part (this CPU)", f"{figures['infer_s']:.3f}", "-", "")]
    rows_md += [(f"{c}: CD / EMD / floor / partial ({v['n_parts']} parts)",
                 f"{v['E_comp_cd']:.3f} / {v['E_comp_emd']:.2f} / {v['cd_floor']:.3f} / {v['partial_cd']:.3f}", "-", "")
                for c, v in per_cat.items()]
    rows_md.append(("input", "ground-truth-segmented partial clouds (said in the JSON)", "", ""))
    return figures, rows_md


def bench_meshing(split: str, per_category: int, work: Path, out: Path) -> tuple[dict, list[tuple[str, str, str, str]]]:
    """E_recon (CD x1e3, EMD x1e2 on 2,048 surface samples) of every mesher on the same completed clouds."""
    from drake_recon.metrics import chamfer, emd, floor_draw
    from drake_recon.pictures import mesh_error_picture
    from perception.meshing import DEFAULT_MESHER, MESHERS, mesh_cloud, surface_samples
    from perception.train_meshing import THIN_REACH, object_parts, thin_kept

    samples, completed, _ = completed_test_parts(split, per_category, work)
    rng = np.random.default_rng(0)
    firsts = [rng.choice(len(s.truth), 2048, replace=False) for s in samples]  # one draw per part, every mesher
    truths = [s.truth[f] for s, f in zip(samples, firsts)]
    # What a perfect mesh would score: a second draw of each true surface, sharing no sample with the first.
    others = [s.truth[floor_draw(len(s.truth), f, 2048, rng)] for s, f in zip(samples, firsts)]
    floors = [{"category": s.category, "cd_floor": chamfer(o, gt) * 1e3, "emd_floor": emd(o, gt) * 1e2}
              for s, gt, o in zip(samples, truths, others)]
    floor_keys = ("cd_floor", "emd_floor")
    floor_per_cat = _per_category(floors, floor_keys)
    floor = {k: _mean([v[k] for v in floor_per_cat.values()]) for k in floor_keys}
    # Thin pieces: the handles' surface, to see which mesher keeps them.
    handles = [next(p.handle for p in object_parts(s.category, s.seed) if p.name == s.part) for s in samples]
    by_mesher, per_part = {}, {m: [] for m in MESHERS}
    for mesher in MESHERS:
        for k, (s, c, gt, handle) in enumerate(tqdm(list(zip(samples, completed, truths, handles)), desc=f"meshing ({mesher})",
                                                    unit="part", file=sys.stderr)):
            t0 = time.perf_counter()
            try:
                mesh = mesh_cloud(c, mesher, kind="panel" if s.motion[0] else "part" if s.motion.any() else "body")  # M[0]: revolute
                mesh_s = time.perf_counter() - t0
                pts = surface_samples(mesh, 2048, seed=k)
                row = {"category": s.category, "part": s.part, "E_recon_cd": chamfer(pts, gt) * 1e3, "E_recon_emd": emd(pts, gt) * 1e2,
                       "mesh_s": mesh_s, "failed": False} | ({} if handle is None else {"handle_kept": thin_kept(mesh, handle)})
                if mesher == DEFAULT_MESHER and not any(r["category"] == s.category for r in per_part[mesher]) and s.motion.any():
                    mesh_error_picture(mesh, s.truth, out / f"meshing_{s.category}.png",
                                       f"{s.category} {s.part} ({mesher}): E_recon CD {row['E_recon_cd']:.3f}")
            except InputError as e:
                row = {"category": s.category, "part": s.part, "failed": True, "reason": str(e), "mesh_s": time.perf_counter() - t0}
            per_part[mesher].append(row)
        ok = [r for r in per_part[mesher] if not r["failed"]]
        per_cat = _per_category(ok, ("E_recon_cd", "E_recon_emd", "mesh_s"))
        by_mesher[mesher] = {k: _mean([v[k] for v in per_cat.values()]) for k in ("E_recon_cd", "E_recon_emd")} | \
            {"mesh_s": _median([r["mesh_s"] for r in per_part[mesher]]), "failed": len(per_part[mesher]) - len(ok),
             "handle_kept": _mean([r["handle_kept"] for r in ok if "handle_kept" in r]), "per_category": per_cat}
    best = min(by_mesher, key=lambda m: by_mesher[m]["E_recon_cd"] + 1e3 * by_mesher[m]["failed"])
    figures = {"default_mesher": DEFAULT_MESHER, "best_mesher": best, "E_recon_cd": by_mesher[DEFAULT_MESHER]["E_recon_cd"],
               "E_recon_emd": by_mesher[DEFAULT_MESHER]["E_recon_emd"], **floor, "by_mesher": by_mesher,
               "per_category": by_mesher[DEFAULT_MESHER]["per_category"], "n_parts": len(samples),
               "input": "the completion network's clouds of ground-truth-segmented partial clouds"}
    rows = [(f"{k} ({DEFAULT_MESHER}, the default)", f"{figures[k]:.3f}", f"{PAPER_COMPLETION[k]:.3f}", f"target <= {COMPLETION_TARGETS[k]}")
            for k in ("E_recon_cd", "E_recon_emd")]
    rows.append(("CD / EMD floor (two 2,048-point draws of the truth samples that share none)", f"{floor['cd_floor']:.3f} / {floor['emd_floor']:.2f}", "-", ""))
    rows += [(f"{m}: CD / EMD / s per part / failed / handle kept", f"{v['E_recon_cd']:.3f} / {v['E_recon_emd']:.3f} / "
              f"{v['mesh_s']:.2f} / {v['failed']} / {v['handle_kept']:.2f}", "-", "best" if m == best else "") for m, v in by_mesher.items()]
    rows.append((f"handle kept = share of a handle's true surface within {THIN_REACH} of the mesh", "", "", ""))
    return figures, rows


def run_jobs(jobs: list[InteractJob], desc: str) -> list[tuple[InteractJob, dict]]:
    """Interaction runs in worker processes, in category then seed order."""
    with multiprocessing.get_context("spawn").Pool(WORKERS) as pool:
        done = list(tqdm(pool.imap_unordered(interact_one, jobs), total=len(jobs), desc=desc, unit="object", file=sys.stderr))
    return sorted(done, key=lambda r: (CATEGORIES.index(r[0].category), r[0].seed, str(r[0].model)))


def _mean(xs) -> float:
    return float(np.mean(xs)) if xs else float("nan")


def _median(xs) -> float:
    return float(np.median(xs)) if xs else float("nan")


STAGES = {"scan": bench_scan, "robot": bench_robot, "interaction": bench_interaction, "segmentation": bench_segmentation,
          "completion": bench_completion, "meshing": bench_meshing, "full": bench_full}


def run_bench(stage: str, split: str, per_category: int, out: Path, ray: str | None = None) -> dict:
    """``ray``: a Ray cluster's address for the stages that run whole objects in parallel (full)."""
    if ray is not None and stage != "full":
        raise InputError("--ray is for `bench full`")
    out.mkdir(parents=True, exist_ok=True)
    command = f"drake-recon bench {stage} --split {split} --per-category {per_category} --out {shlex.quote(str(out))}"
    with tempfile.TemporaryDirectory(prefix=f"bench_{stage}_") as work:
        figures, rows = STAGES[stage](split, per_category, Path(work), out, **({"ray": ray} if ray else {}))
    figures = {"stage": stage, "split": split, "per_category_n": per_category, "command": command, **figures}
    (out / f"{stage}.json").write_text(json.dumps(figures, indent=1) + "\n")
    table = [f"# bench {stage} ({split} split, {per_category} per category)", "",
             "| figure | ours | paper | note |", "|---|---|---|---|"]
    table += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    table += ["", f"Reproduce: `{command}`", ""]
    (out / f"{stage}.md").write_text("\n".join(table))
    print("\n".join(table))
    return figures
