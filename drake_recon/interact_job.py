"""`drake-recon interact --oracle`: open every movable part with the Fetch, fit each joint.

The oracle reads ground truth for one thing only: which point to pull and in which
direction (the best rule-based score of DESIGN.md section 6 on the part's scanned
points). Everything else (placement, reach, pull, stop, fit, restore) is the robot's own
work; ground truth comes back only to evaluate.
"""

from __future__ import annotations

import dataclasses as dc
import json
import sys
import time
from pathlib import Path

import numpy as np

from drake_recon.config import PAPER
from drake_recon.objects.ground_truth import GroundTruth, PartTruth
from drake_recon.objects.source import ObjectSource
from drake_recon.world import Scenario, World, build_world
from perception.interaction_rules import rule_labels, sealable
from perception.scanning import Scan, Scanner
from planning.executive import Executive, PullConfig
from planning.motion_fit import axis_errors, fit_motion
from planning.scene import PlanningScene

MAX_ATTEMPTS = 3  # actions per part before it is reported as failed
MIN_OPENED = 0.1  # evaluation: share of the joint range a successful pull opens at least
MIN_TRAVEL = 0.05  # m; the robot retries elsewhere when its cup moved less than this
TRIM_START, TRIM_END = 3, 5  # ticks of the recorded pull left out of the fit


@dc.dataclass
class Action:
    point: np.ndarray
    direction: np.ndarray
    score: float


def oracle_actions(scan: Scan, gt: GroundTruth, part_index: int, rng: np.random.Generator, n_dirs: int = 10) -> list[Action]:
    """Candidate pulls on one part, best first, from ground truth (the oracle's only use of it)."""
    j = gt.parts[part_index].joint
    on = (scan.part_ids == part_index) & ~scan.interior
    ok = sealable(scan.points, scan.normals, scan.part_ids) & on
    if not ok.any():
        return []
    dirs, s = rule_labels(scan.points[on], scan.normals[on], np.zeros(on.sum(), int), {0: (j.type, j.origin_world, j.direction_world)},
                          ok[on], rng, n_dirs)
    pts = scan.points[on]
    best = np.argmax(s, axis=1)
    score = s[np.arange(len(pts)), best]
    order = np.argsort(-score)
    return [Action(pts[i].astype(float), dirs[i, best[i]], float(score[i])) for i in order if score[i] > 0]


def _drop_near(actions: list[Action], failed: Action) -> list[Action]:
    return [a for a in actions if np.linalg.norm(a.point - failed.point) > PAPER.r]


def interact(source: ObjectSource, out: Path, seed: int = 0, pull: PullConfig | None = None, replay: bool = True,
             quiet: bool = False, cup: str = "force") -> dict:
    say = (lambda *_: None) if quiet else (lambda m: print(f"[interact] {m}", file=sys.stderr, flush=True))
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    object_dir, gt = source.materialise(out / "object")
    say(f"ORACLE MODE: actions are chosen from ground truth (part labels and joints); {source.describe()}")
    rng = np.random.default_rng(seed)

    # Ground-truth interior flags need the visibility dome, which only a free camera can fly.
    dome = Scanner(build_world(Scenario(object_dir=str(object_dir)))).prepare_ground_truth()

    scenario = Scenario(object_dir=str(object_dir))
    scenario.robot.enabled = True
    scenario.robot.suction.model = cup
    scenario.plant.time_step = 2e-3
    meshcat = None
    if replay:
        from pydrake.geometry import Meshcat

        meshcat = Meshcat()
    world = build_world(scenario, meshcat=meshcat)
    scene = PlanningScene(world)
    exe = Executive(world, scene, Scanner(world, dome=dome), rng, pull)
    visualizer = world.visualizer
    if visualizer is not None:
        visualizer.StartRecording(False)
    say("scanning the object at rest (C0) with the head camera from three viewpoints")
    t0 = time.perf_counter()
    c0 = exe.scan_object()
    scan_s = time.perf_counter() - t0
    lo, hi = c0.points.min(0), c0.points.max(0)
    exe.scale_norm = 1.0 / float(np.max(hi - lo))  # the robot's own normalisation, from its scan

    results = []
    for k, part in enumerate(gt.parts):
        if part.joint is None:
            continue
        if part.behind:
            results.append({"part": part.name, "kind": part.kind, "success": False, "skipped": True,
                            "reason": f"behind {part.behind}: nested parts need the informed opening (issue 8)"})
            say(f"{part.name}: skipped (behind {part.behind})")
            continue
        say(f"{part.name} ({part.kind}, {part.joint.type})")
        results.append(_interact_part(exe, world, gt, part, k, c0, rng, say))
    if visualizer is not None:
        visualizer.StopRecording()
        visualizer.PublishRecording()
        (out / "replay.html").write_text(meshcat.StaticHtml())

    done = [r for r in results if not r.get("skipped")]
    ok = [r for r in done if r["success"]]
    fitted = [r for r in done if "errors" in r]
    report = {
        "oracle": True,
        "cup_model": cup,
        "note": "ORACLE: action points and directions were chosen from ground truth",
        "object": source.describe(),
        "n_parts": len(results),
        "success_rate": len(ok) / len(done) if done else 0.0,
        "E_mo_dir": _mean([r["errors"]["E_mo_dir"] for r in fitted]),
        "E_mo_pos": _mean([r["errors"]["E_mo_pos"] for r in fitted if "E_mo_pos" in r["errors"]]),
        "opened_fraction": _mean([r["opened_fraction"] for r in done]),
        "wall_s_per_part": _mean([r["timing"]["total_s"] for r in done]),
        "wall_s": time.perf_counter() - t_start,
        "scan_c0_s": scan_s,
        "localisation_sigma": {"xy_m": scenario.robot.localisation_sigma_xy, "yaw_deg": scenario.robot.localisation_sigma_yaw_deg},
        "parts": results,
    }
    (out / "interact.json").write_text(json.dumps(report, indent=1, default=_jsonable) + "\n")
    say(f"success {len(ok)}/{len(done)}, E_mo_dir {report['E_mo_dir']:.4f}, E_mo_pos {report['E_mo_pos']:.4f} (x1e2), "
        f"{report['wall_s_per_part']:.1f} s per part -> {out / 'interact.json'}")
    return report


def _interact_part(exe: Executive, world: World, gt: GroundTruth, part: PartTruth, k: int, c0: Scan, rng, say) -> dict:
    t0 = time.perf_counter()
    timing = {}
    candidates = oracle_actions(c0, gt, k, rng)
    attempts = []
    joint_range = part.joint.upper - part.joint.lower
    for attempt in range(MAX_ATTEMPTS):
        if not candidates:
            break
        action = candidates[0]
        entry = {"point": action.point.tolist(), "direction": action.direction.tolist(), "score": action.score}
        attempts.append(entry)
        ta = time.perf_counter()
        path_check = [action.point + action.direction * length for length in exe.config.check_lengths]
        if not exe.reach_action(action.point, action.direction, path_check, c0):
            entry["result"] = "unreachable: no base pose reaches the approach and the pull"
            candidates = _drop_near(candidates, action)
            say(f"  attempt {attempt + 1}: {entry['result']}")
            continue
        body = exe.approach_and_seal(action.point, action.direction)
        timing["approach_s"] = time.perf_counter() - ta
        if body is None:
            entry["result"] = "no seal: the cup found no surface within 1 cm"
            exe.release_and_retreat()
            candidates = _drop_near(candidates, action)
            say(f"  attempt {attempt + 1}: {entry['result']}")
            continue
        entry["attached_to"] = body
        tp = time.perf_counter()
        rec = exe.pull(action.direction)
        timing["pull_s"] = time.perf_counter() - tp
        q_open = world.joint_positions(exe.context)[part.name]  # evaluation only
        opened = (q_open - part.joint.lower) / joint_range
        entry.update({"result": rec.reason, "max_force_N": rec.max_force, "pull_sim_s": rec.sim_s, "rescans": rec.n_rescans,
                      "opened_fraction": opened})
        say(f"  attempt {attempt + 1}: {rec.reason}; opened {opened:.0%} of the range, peak cup force {rec.max_force:.0f} N")
        # The robot judges the pull by its own cup path, never by the simulator's joint.
        travelled = float(np.sum(np.linalg.norm(np.diff(np.asarray(rec.cup_path), axis=0), axis=1))) if len(rec.cup_path) > 1 else 0.0
        entry["cup_travel_m"] = travelled
        if travelled < MIN_TRAVEL:
            if world.suction.is_attached(exe.context):
                exe.release_and_retreat()
            candidates = _drop_near(candidates, action)
            continue
        # The first ticks carry the seal's settling, the last ones a torn-off cup: fit what is between.
        path = np.asarray(rec.cup_path)[TRIM_START:len(rec.cup_path) - (TRIM_END if "lost" in rec.reason else 0)]
        fit = fit_motion(path, exe.scale_norm)
        tr = time.perf_counter()
        if not world.suction.is_attached(exe.context):  # the cup let go at the end: seal again where it left
            _, axis = exe.cup()
            exe.approach_and_seal(np.asarray(rec.cup_path[-1]) + 0.005 * axis, -axis)
        if world.suction.is_attached(exe.context):
            exe.push_back(np.asarray(rec.cup_path))
        exe.release_and_retreat()
        timing["restore_s"] = time.perf_counter() - tr
        q_after = world.joint_positions(exe.context)[part.name]
        errors = axis_errors(fit.origin, fit.direction, part.joint.origin_world, part.joint.direction_world,
                             part.joint.type == "revolute", gt.scale_norm)
        timing["total_s"] = time.perf_counter() - t0
        return {"part": part.name, "kind": part.kind, "success": bool(opened >= MIN_OPENED), "actions": attempts,
                "fitted": fit.to_dict(), "type_correct": fit.type == part.joint.type,
                "ground_truth": {"type": part.joint.type, "origin": part.joint.origin_world, "direction": part.joint.direction_world,
                                 "range": joint_range},
                "errors": errors, "opened": q_open - part.joint.lower, "opened_fraction": opened,
                "range_error": abs(fit.range - (q_open - part.joint.lower)),  # rad or m, as the joint
                "restored": bool(abs(q_after - part.joint.lower) < 0.03 * joint_range + 1e-3), "closed_at": q_after,
                "timing": timing}
    timing["total_s"] = time.perf_counter() - t0
    opened = (world.joint_positions(exe.context)[part.name] - part.joint.lower) / joint_range
    return {"part": part.name, "kind": part.kind, "success": False, "actions": attempts, "opened_fraction": opened,
            "reason": attempts[-1]["result"] if attempts else "no candidate action", "timing": timing}


def _mean(xs) -> float:
    return float(np.mean(xs)) if xs else float("nan")


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    raise TypeError(type(x))
