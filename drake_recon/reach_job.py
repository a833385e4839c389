"""`drake-recon reach`: where must the robot stand? Reachability maps of an object's actions.

Per movable part, a few action points with their pull directions, the rule's best on the
part's sealable surface (from GROUND TRUTH, said in the output: this is a study of the
robot's reach, not of perception), and per action a grid of base poses behind it, each
checked for approach plus pull within joint limits, efforts and collisions
(``planning/reachability.py``). ``--sweep`` studies the object's front instead: action
heights along its face x base distances in front, pulled along the face normal.
"""

from __future__ import annotations

import csv
import dataclasses as dc
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from drake_recon.errors import InputError
from drake_recon.interact_job import oracle_actions
from drake_recon.objects.source import ObjectSource
from drake_recon.pictures import reach_picture, reach_points_picture, reach_sweep_picture
from drake_recon.world import Scenario, build_world
from perception.scanning import Scanner
from planning.reachability import REASONS, ReachConfig, Reachability, ReachMap
from planning.scene import PlanningScene

SPREAD = 0.1  # m between the action points studied on one part
SWEEP_LATERALS = (0.0, 0.3, -0.3)  # m beside the point that a sweep's base may stand at one distance
_FAILURE_ORDER = (0, 3, 2, 4, 1)  # reached; else the check that got furthest (efforts, following the pull, the press, the approach)


def reach(source: ObjectSource, out: Path, points_per_part: int = 2, sweep: bool = False, config: ReachConfig | None = None,
          quiet: bool = False) -> dict:
    say = (lambda *_: None) if quiet else (lambda m: print(f"[reach] {m}", file=sys.stderr, flush=True))
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    object_dir, gt = source.materialise(out / "object")
    scanner = Scanner(build_world(Scenario(object_dir=str(object_dir))))
    scanner.prepare_ground_truth()
    scan = scanner.scan(scanner.world.diagram.CreateDefaultContext(), np.random.default_rng(0))
    world = build_world(Scenario.with_robot(object_dir))
    scene = PlanningScene(world)
    q_seed = world.diagram.GetOutputPort("robot_state").Eval(world.diagram.CreateDefaultContext())[: scene.n].copy()
    study = Reachability(scene, config)

    if sweep:
        say(f"sweep: action heights along the front of {source.describe()} x base distances in front")
        report = _sweep(study, scan, world.X_WO, q_seed, out, source.describe(), quiet)
    else:
        actions = []
        rng = np.random.default_rng(0)
        for k, part in enumerate(gt.parts):
            if part.joint is None:
                continue
            chosen = []
            for a in oracle_actions(scan, gt, k, rng):
                if all(np.linalg.norm(a.point - b.point) > SPREAD for b in chosen):
                    chosen.append(a)
                if len(chosen) == points_per_part:
                    break
            actions += [(part.name, i, a) for i, a in enumerate(chosen)]
        if not actions:
            raise InputError(f"{source.describe()} has no movable part with a sealable surface: nothing to reach for")
        say(f"{len(actions)} actions on {len({a[0] for a in actions})} parts, from GROUND TRUTH (the rule's best pulls); {source.describe()}")
        maps = _maps(study, actions, q_seed, say, quiet)
        footprint = scan.points[scan.points[:, 2] < np.quantile(scan.points[:, 2], 0.9)]
        report = _write_maps(actions, maps, footprint, scan.points, out, source.describe())
    report |= {"object": source.describe(), "actions_from": "ground truth (the rule's best pulls on each part)",
               "config": dc.asdict(study.config),
               "wall_s": time.perf_counter() - t_start}
    (out / "reach.json").write_text(json.dumps(report, indent=1) + "\n")
    say(f"{report['summary']} -> {out / 'reach.json'}")
    return report


def _maps(study: Reachability, actions: list, q_seed: np.ndarray, say, quiet: bool) -> list[ReachMap]:
    n_poses = int(np.prod([len(g) for g in study.grid()]))
    maps = []
    with tqdm(total=n_poses * len(actions), desc="reach", unit="pose", file=sys.stderr, disable=quiet) as bar:
        for name, i, a in actions:
            maps.append(study.map(a.point, a.direction, q_seed, on_pose=lambda: bar.update(1)))
            say(f"{name} point {i}: {100 * maps[-1].reachable_share:.0f} % of {n_poses} base poses reach it ({maps[-1].seconds:.1f} s)")
    return maps


def _write_maps(actions: list, maps: list[ReachMap], footprint: np.ndarray, cloud: np.ndarray, out: Path, what: str) -> dict:
    labels = [f"{name} #{i}" for name, i, _ in actions]
    with open(out / "reach.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["part", "point", "px", "py", "pz", "dx", "dy", "dz", "distance", "lateral", "base_x", "base_y", "base_yaw",
                    "outcome", "effort_margin"])
        for (name, i, a), m in zip(actions, maps):
            for r, dist in enumerate(m.distances):
                for s, lat in enumerate(m.laterals):
                    w.writerow([name, i, *np.round(a.point, 4), *np.round(a.direction, 4), round(dist, 3), round(lat, 3),
                                *np.round(m.base[r, s], 4), REASONS[m.outcome[r, s]], round(float(m.effort_margin[r, s]), 4)])
    reach_picture(footprint, maps, labels, out / "reach_map.png", f"where the Fetch can stand: {what}")
    shares = np.array([m.reachable_share for m in maps])
    reach_points_picture(np.array([a.point for _, _, a in actions]), shares, cloud, out / "reach_points.png",
                         f"share of base poses reaching each action: {what}")
    per_action = []
    for (name, i, a), m in zip(actions, maps):
        ok = np.argwhere(m.outcome == 0)
        best = None
        if len(ok):
            r, s = ok[np.argmax(m.effort_margin[m.outcome == 0])]
            best = {"distance": float(m.distances[r]), "lateral": float(m.laterals[s]), "base": m.base[r, s].tolist(),
                    "effort_margin": float(m.effort_margin[r, s])}
        per_action.append({"part": name, "point_index": i, "point": a.point.tolist(), "direction": a.direction.tolist(),
                           "reachable_share": m.reachable_share, "seconds": m.seconds, "best_pose": best,
                           "outcomes": {REASONS[k]: int(np.sum(m.outcome == k)) for k in range(len(REASONS))}})
    seconds = float(np.mean([m.seconds for m in maps]))
    return {"actions": per_action, "seconds_per_map": seconds, "poses_per_map": int(maps[0].outcome.size),
            "summary": f"{len(maps)} maps, {100 * float(np.mean(shares)):.0f} % of base poses reach on average, {seconds:.1f} s per map"}


def _sweep(study: Reachability, scan, X_WO: np.ndarray, q_seed: np.ndarray, out: Path, what: str, quiet: bool) -> dict:
    """Heights along the object's front face (its middle, every 10 cm) x base distances in front (straight behind
    the point or SWEEP_LATERALS to a side, whichever reaches)."""
    c = study.config
    front = np.array([X_WO[0, 0], X_WO[1, 0], 0.0]) / np.linalg.norm(X_WO[:2, 0])  # an object's +x is its front (scanning.front_view)
    rel = scan.points - X_WO[:3, 3]
    face = scan.points[(rel @ front) > np.quantile(rel @ front, 0.9)]  # the front face's points
    side = np.array([-front[1], front[0], 0.0])
    mid = np.median(face @ side)
    strip = face[np.abs(face @ side - mid) < 0.05]
    heights = np.arange(np.ceil(strip[:, 2].min() * 10) / 10, strip[:, 2].max(), 0.1)
    distances = np.arange(c.distance_min, c.distance_max + c.step / 2, c.step)
    outcome = np.zeros((len(heights), len(distances)), int)
    margin = np.full(outcome.shape, np.nan)
    t0 = time.perf_counter()
    rows = []
    with tqdm(total=outcome.size, desc="reach sweep", unit="pose", file=sys.stderr, disable=quiet) as bar:
        for i, h in enumerate(heights):
            point = strip[np.argmin(np.abs(strip[:, 2] - h))].astype(float)
            for j, dist in enumerate(distances):
                # Reached at this distance when the base can stand there straight behind the point or to a side.
                tries = [(lat, *study.check(point, front, study.pose(point, front, dist, lat), q_seed)) for lat in SWEEP_LATERALS]
                lat, outcome[i, j], margin[i, j] = min(tries, key=lambda t: _FAILURE_ORDER.index(t[1]))
                rows.append([round(h, 3), round(dist, 3), lat, *np.round(point, 4), REASONS[outcome[i, j]], round(float(margin[i, j]), 4)])
                bar.update(1)
    seconds = time.perf_counter() - t0
    with open(out / "reach_sweep.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["height", "distance", "lateral", "px", "py", "pz", "outcome", "effort_margin"])
        w.writerows(rows)
    reach_sweep_picture(heights, distances, outcome, margin, out / "reach_sweep.png", f"the front of {what}, pulled along its normal")
    ok = outcome == 0
    reach_band = {f"{h:.2f}": [float(distances[j]) for j in np.flatnonzero(ok[i])] for i, h in enumerate(heights)}
    return {"sweep": {"heights": heights.tolist(), "distances": distances.tolist(),
                      "outcome": [[REASONS[k] for k in row] for row in outcome], "effort_margin": np.round(margin, 4).tolist(),
                      "reachable_distances_by_height": reach_band},
            "seconds_per_map": seconds, "poses_per_map": int(outcome.size),
            "summary": f"sweep of {len(heights)} heights x {len(distances)} distances: {100 * ok.mean():.0f} % reachable, {seconds:.1f} s"}
