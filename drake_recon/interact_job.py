"""`drake-recon interact`: open the object's parts with the Fetch and fit each joint.

Two action sources. The interaction network (default) picks the point and direction from
the scan alone and the loop runs until the paper's termination rule fires. ``--oracle``
reads ground truth for one thing only: which point to pull on each part and in which
direction (the best rule-based score of DESIGN.md section 6). Everything else (placement,
reach, pull, stop, fit, restore) is the robot's own work; ground truth comes back only to
evaluate, and, in network mode, to mask an opened part's points out of the cloud (said in
the output): this job takes no scan of the opened state. ``reconstruct_job`` runs the loop
with that scan and the segmentation network instead, through ``execute`` below.
"""

from __future__ import annotations

import contextlib
import dataclasses as dc
import json
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial import cKDTree

from drake_recon.config import DOOR_CAP_DEG, MODELS_DIR, PAPER
from drake_recon.errors import InputError
from drake_recon.pictures import interactability_picture
from drake_recon.objects.ground_truth import GroundTruth, PartTruth
from drake_recon.objects.source import ObjectSource
from drake_recon.world import LOOP_TIME_STEP, Scenario, World, build_world
from perception.action_selection import SelectionConfig, best_candidate, hot_count, off_seam, should_stop
from perception.interaction_data import scan_frame
from perception.interaction_net import InteractionNet
from perception.interaction_rules import on_face, rule_labels, sealable
from perception.sampling import farthest_point_indices
from perception.scanning import Scan, Scanner
from perception.systems import InteractionSystem, point_cloud
from planning.executive import FOLLOW_NO_FURTHER, NO_BASE_POSE, Executive, PullConfig
from drake_recon.metrics import action_accuracy, axis_errors, n_executed
from planning.motion_fit import FittedMotion, MovedPart, fit_motion
from planning.opening import OpeningConfig, opening_direction, opening_path
from planning.scene import PlanningScene

MAX_ATTEMPTS = 3  # oracle: actions per part before it is reported as failed
DEFAULT_MODEL = MODELS_DIR / "interaction.pt"
MIN_OPENED = 0.1  # evaluation: share of the joint range a successful pull opens at least
ORACLE_MARGIN = 0.03  # m; every scan point this close to the oracle's point must be sealable too
ORACLE_MIN_RIM = 10  # points with a full rim the oracle needs before it insists on the rim
MIN_TRAVEL = 0.05  # m; the robot retries elsewhere when its cup moved less than this
INNER_SCAN_POINTS = 24000  # the scan for a part behind another: at 8,192 a drawer deep in its compartment had no
# sealable patch (under 4 points within the cup's radius), at 24,000 it had hundreds
FRONT_LAYER = 0.03  # m; a part behind another is pulled on its front, this deep
SLIDING_COS = 0.5  # a prismatic part whose axis is this far from its face normal slides along its face
TRIM_START, TRIM_END = 3, 5  # ticks of the recorded pull left out of the fit


@dc.dataclass
class LoopConfig:
    """The network-driven loop: selection thresholds and a cap that ends a run going nowhere."""

    selection: SelectionConfig = dc.field(default_factory=SelectionConfig)
    max_actions: int = 15


@dc.dataclass
class Action:
    point: np.ndarray
    direction: np.ndarray  # the pull
    score: float
    normal: np.ndarray | None = None  # the face's normal at the point, from the scan

    @property
    def sliding(self) -> bool:
        """A pull along the face (a sliding door)."""
        return self.normal is not None and abs(float(np.dot(self.direction, self.normal))) < SLIDING_COS

    @property
    def approach(self) -> np.ndarray:
        """The cup comes in against this: the pull, as the paper; the face for a pull along it."""
        return self.normal if self.sliding else self.direction

    @property
    def cup_axis(self) -> np.ndarray | None:
        """Held through the informed opening along a face (otherwise the cup turns with the path)."""
        return -self.normal if self.sliding else None


def oracle_actions(scan: Scan, gt: GroundTruth, part_index: int, rng: np.random.Generator, n_dirs: int = 10) -> list[Action]:
    """Candidate pulls on one part, best first, from ground truth (the oracle's only use of it)."""
    j = gt.parts[part_index].joint
    on = scan.part_ids == part_index
    if gt.parts[part_index].behind:
        # All interior (no camera sees it at rest): its front, the layer farthest along its opening, not the
        # inside of its back wall, which faces the same way (the oracle chose it twice).
        ahead = scan.points @ np.asarray(j.direction_world, float)
        on &= ahead > ahead[on].max() - FRONT_LAYER if on.any() else on
    else:
        on &= ~scan.interior  # of any other part, only its outside
    ok = sealable(scan.points, scan.normals, scan.part_ids) & on
    # The oracle wants the safest seal, not any seal: the whole cup rim on sealable surface. Without
    # this margin it chose points by free edges: a fridge door gave no seal, a storage door's short
    # pull fitted 90 degrees off (bench robot E_mo_dir 4.5, with the margin 0.002).
    rim = ok & np.array([ok[nb].all() for nb in cKDTree(scan.points).query_ball_point(scan.points, ORACLE_MARGIN)])
    # A small face seen at a slant (a drawer behind a door) may have no full rim, or so few rim points that
    # the rule's per-part min-max scores them all 0 (one point: no candidate at all).
    ok = rim if rim.sum() >= ORACLE_MIN_RIM else ok
    if not ok.any():
        return []
    axis = np.asarray(j.direction_world, float)
    normal = scan.normals[ok].mean(0)
    if j.type == "prismatic" and abs(np.dot(axis, normal / np.linalg.norm(normal))) < SLIDING_COS:
        # A door that slides along its face: the rule's pulls off the face all score below zero.
        # Pull along the joint, the cup against the face; the middle of the face seals safest.
        pts, nrm = scan.points[ok], scan.normals[ok]
        order = np.argsort(np.linalg.norm(pts - pts.mean(0), axis=1))
        return [Action(pts[i].astype(float), axis, 1.0, nrm[i].astype(float)) for i in order]
    dirs, s = rule_labels(scan.points[on], scan.normals[on], np.zeros(on.sum(), int), {0: (j.type, j.origin_world, j.direction_world)},
                          ok[on], rng, n_dirs)
    pts = scan.points[on]
    best = np.argmax(s, axis=1)
    score = s[np.arange(len(pts)), best]
    order = np.argsort(-score)
    nrm = scan.normals[on]
    return [Action(pts[i].astype(float), dirs[i, best[i]], float(score[i]), nrm[i].astype(float)) for i in order if score[i] > 0]


def _drop_near(actions: list[Action], failed: Action) -> list[Action]:
    return [a for a in actions if np.linalg.norm(a.point - failed.point) > PAPER.r]


def interact(source: ObjectSource, out: Path, seed: int = 0, pull: PullConfig | None = None, replay: bool = True,
             quiet: bool = False, cup: str = "force", oracle: bool = False, model: Path = DEFAULT_MODEL,
             loop: LoopConfig | None = None, opening: OpeningConfig | None = None) -> dict:
    say = (lambda *_: None) if quiet else (lambda m: print(f"[interact] {m}", file=sys.stderr, flush=True))
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    net = None if oracle else InteractionNet.load(model)  # fail before the minutes of set-up
    object_dir, gt = source.materialise(out / "object")
    if oracle:
        say(f"ORACLE MODE: actions are chosen from ground truth (part labels and joints); {source.describe()}")
    else:
        say(f"actions from the interaction network ({model.name}); opened parts are masked by GROUND-TRUTH part labels "
            f"(`reconstruct` segments them instead); {source.describe()}")
    rng = np.random.default_rng(seed)

    # Ground-truth interior flags need the visibility dome, which only a free camera can fly.
    dome = Scanner(build_world(Scenario(object_dir=str(object_dir)))).prepare_ground_truth()

    scenario = Scenario.with_robot(object_dir, cup, LOOP_TIME_STEP)
    meshcat = None
    if replay:
        from pydrake.geometry import Meshcat

        meshcat = Meshcat()
    world = build_world(scenario, meshcat=meshcat)
    scene = PlanningScene(world)
    exe = Executive(world, scene, Scanner(world, dome=dome), rng, pull, opening=opening)
    visualizer = world.visualizer
    if visualizer is not None:
        visualizer.StartRecording(False)
    say("scanning the object at rest (C0) with the head camera from three viewpoints")
    t0 = time.perf_counter()
    c0 = exe.scan_object()
    scan_s = time.perf_counter() - t0
    if c0.missed_views:
        say(c0.missed_note("C0"))
    T_NS = scan_frame(c0.points)  # the robot's own normalisation, from its scan, kept as the loop masks parts out
    exe.scale_norm = float(T_NS[0, 0])

    if oracle:
        results, extra = _oracle_parts(exe, world, gt, c0, rng, say), {}
    else:
        if loop is None:
            T_a, why = net.T_a
            loop = LoopConfig(selection=SelectionConfig(T_a=T_a))
            say(f"termination: Count(I > {T_a:.2f}) < {loop.selection.T_c}, T_a {why}")
        results, extra = _network_loop(exe, world, gt, c0, InteractionSystem(net), loop, rng, out, say)
        extra["T_a"] = loop.selection.T_a
    if visualizer is not None:
        visualizer.StopRecording()
        visualizer.PublishRecording()
        (out / "replay.html").write_text(meshcat.StaticHtml())

    done = [r for r in results if not r.get("skipped")]
    ok = [r for r in done if r["success"]]
    fitted = [r for r in done if "errors" in r]
    report = {
        "oracle": oracle,
        "actions_from": "ground truth (ORACLE)" if oracle else f"interaction network {model}",
        "cup_model": cup,
        "note": "ORACLE: action points and directions were chosen from ground truth" if oracle else
                "opened parts were masked out of the cloud by ground-truth part labels (reconstruct segments them instead)",
        "object": source.describe(),
        "n_parts": len(results),
        "success_rate": len(ok) / len(done) if done else 0.0,
        **extra,
        "E_mo_dir": _mean([r["errors"]["E_mo_dir"] for r in fitted]),
        "E_mo_pos": _mean([r["errors"]["E_mo_pos"] for r in fitted if "E_mo_pos" in r["errors"]]),
        "opened_fraction": _mean([r["opened_fraction"] for r in done]),
        "wall_s_per_part": _mean([r["timing"]["total_s"] for r in done if "timing" in r]),
        "wall_s": time.perf_counter() - t_start,
        "scan_c0_s": scan_s,
        "localisation_sigma": {"xy_m": scenario.robot.localisation_sigma_xy, "yaw_deg": scenario.robot.localisation_sigma_yaw_deg},
        "parts": results,
    }
    (out / "interact.json").write_text(json.dumps(report, indent=1, default=_jsonable) + "\n")
    summary = f"success {len(ok)}/{len(done)}"
    if not oracle:
        summary += f", A_action {report['A_action']:.2f} ({report['n_actions']} actions), stop: {report['stop_reason']}"
    say(f"{summary}, E_mo_dir {report['E_mo_dir']:.4f}, E_mo_pos {report['E_mo_pos']:.4f} (x1e2) -> {out / 'interact.json'}")
    return report


@dc.dataclass
class Outcome:
    """One executed action: what the report says about it, and the fitted motion when the cup moved."""

    entry: dict
    fit: FittedMotion | None = None
    q_open: dict | None = None  # joint positions at the end of the opening (evaluation only)
    q_first_pull: dict | None = None  # ... at the end of the first pull, before the informed opening
    q_after: dict | None = None  # ... after the restore (evaluation only)
    timing: dict = dc.field(default_factory=dict)


def execute(exe: Executive, world: World, action: Action, c0: Scan, say, label: str,
            while_open: Callable[[Outcome], Scan | None] | None = None) -> Outcome:
    """Reach, seal, pull, and, when the cup travelled, fit the motion and push the part back.

    ``while_open`` runs with the part left open and the cup let go (the reconstruction scans the
    opened state there) and returns the scan it took, or None; the robot then comes back to where
    it let go, localises against that scan (if any), seals again and pushes the part back."""
    # The cup aims at the face the scan measured around the point, not at the point itself.
    contact = action.point if c0 is None else on_face(c0.points.astype(float), c0.normals.astype(float), action.point)
    entry = {"point": action.point.tolist(), "contact": contact.tolist(), "direction": action.direction.tolist(), "score": action.score,
             **({} if action.normal is None else {"normal": action.normal.tolist()})}
    o = Outcome(entry)
    ta = time.perf_counter()
    informed = exe.opening.mode == "informed"
    pull_m = exe.opening.first_pull_m if informed else np.inf
    path_checks = [[contact + action.direction * length for length in lengths] for lengths in exe.config.pull_checks(pull_m)]
    why = exe.reach_action(contact, action.approach, path_checks, c0)
    entry["executed"] = why != NO_BASE_POSE  # A_action counts the actions the robot executed (action_accuracy)
    if why is not None:
        entry["result"] = f"unreachable: {why}"
        say(f"  {label}: {entry['result']}")
        return o
    body = exe.approach_and_seal(contact, action.approach)
    o.timing["approach_s"] = time.perf_counter() - ta
    if body is None:
        entry["result"] = "no seal: the cup found no surface within 1 cm"
        exe.release_and_retreat()
        say(f"  {label}: {entry['result']}")
        return o
    entry["attached_to"] = body
    tp = time.perf_counter()
    rec = exe.pull(action.direction, pull_m, action.normal)
    o.timing["pull_s"] = time.perf_counter() - tp
    # Evaluation only: how far the frame the robot believed it pulled in lay off the true one at the contact (mm). The
    # cup path is fitted in that frame, so the fitted joint carries the offset (bench_full64's trash can 5: 12.4 mm at its lid).
    E_inv = np.linalg.inv(exe.belief_to_true())
    entry["pull_frame_mm"] = float(np.linalg.norm(E_inv[:3, :3] @ contact + E_inv[:3, 3] - contact) * 1000)
    o.q_open = world.joint_positions(exe.context)
    # The robot judges the pull by its own cup path, never by the simulator's joint.
    travelled = float(np.sum(np.linalg.norm(np.diff(np.asarray(rec.cup_path), axis=0), axis=1))) if len(rec.cup_path) > 1 else 0.0
    entry.update({"result": rec.reason, "max_force_N": rec.max_force, "pull_sim_s": rec.sim_s, "rescans": rec.n_rescans,
                  "cup_travel_m": travelled})
    say(f"  {label}: {rec.reason}; the cup travelled {travelled:.2f} m, peak force {rec.max_force:.0f} N")
    if travelled < MIN_TRAVEL:
        if world.suction.is_attached(exe.context):
            exe.release_and_retreat()
        return o
    if "lost" in rec.reason:  # the last ticks carry a torn-off cup flying free
        rec.trim_end(TRIM_END)
    o.fit = fit_motion(np.asarray(rec.cup_path[TRIM_START:]), exe.scale_norm)  # the first ticks carry the seal's settling
    if informed:
        o.q_first_pull = o.q_open
        ti = time.perf_counter()
        entry["informed"] = _open_further(exe, world, o.fit, rec, action.cup_axis)
        o.timing["informed_s"] = time.perf_counter() - ti
        o.q_open = world.joint_positions(exe.context)
        o.fit = fit_motion(np.asarray(rec.cup_path[TRIM_START:]), exe.scale_norm)  # the longer path fits better
        say(f"  {label}: informed opening: {entry['informed']}")
    end, (_, axis) = np.asarray(rec.cup_path[-1]), exe.cup()
    if while_open is not None:
        if world.suction.is_attached(exe.context):
            exe.release_and_retreat()
        q_back = exe.q()
        ts = time.perf_counter()
        opened_scan = while_open(o)
        o.timing["open_scan_s"] = time.perf_counter() - ts
        why = exe.return_to(q_back, end, -axis, opened_scan)
        if why is not None:
            entry["restore"] = f"not restored: after the scan, {why}"
            say(f"  {label}: {entry['restore']}")
    tr = time.perf_counter()
    if "restore" not in entry:
        if not world.suction.is_attached(exe.context):  # seal again where the cup left
            exe.approach_and_seal(end + 0.005 * axis, -axis)
        # Pushing a part shut needs no seal: the cup presses on the face it pulled.
        sealed = world.suction.is_attached(exe.context)
        exe.push_back(rec)
        entry["restore"] = "pushed back along the recorded path" + ("" if sealed else " by contact (the cup did not seal)")
    exe.release_and_retreat()
    o.timing["restore_s"] = time.perf_counter() - tr
    o.q_after = world.joint_positions(exe.context)
    return o


def _open_further(exe: Executive, world: World, fit: FittedMotion, rec, cup_axis: np.ndarray | None) -> str:
    """The informed opening after the first pull: seal again where the cup was torn off, then follow
    the fitted motion (the cup axis held at ``cup_axis`` if given); why it ended."""
    end = np.asarray(rec.cup_path[-1])
    if not world.suction.is_attached(exe.context):
        exe.approach_and_seal(end + 0.005 * exe.cup()[1], -exe.cup()[1])
        if not world.suction.is_attached(exe.context):
            return "the cup did not seal again where it was torn off"
        exe.record(rec)
    while True:  # chunk by chunk, each planned on the fit of the whole path so far
        points, tangents, last = opening_path(fit, exe.cup()[0], exe.opening)
        why = exe.open_along(points, tangents, rec, cup_axis) if len(points) else "opened fully"
        if "lost" in why:
            rec.trim_end(TRIM_END)
            return why
        if why or last:
            exe.hold_still(exe.opening.hold_s, cup_axis)  # the part comes to rest before the cup lets go
            if why == FOLLOW_NO_FURTHER and opening_direction(fit, exe.cup()[0][None])[0, 2] < -exe.opening.fall_descent:
                exe.yield_to_part(exe.opening.fall_s, rec, fit)
                return f"{why}; the arm went limp and the part's weight opened it further"
            return why or "opened fully"
        fit = fit_motion(np.asarray(rec.cup_path[TRIM_START:]), exe.scale_norm)


def opened_share(part: PartTruth, q: dict) -> float:
    """How far a part stands open: its joint over its range, a door's range capped at DOOR_CAP_DEG."""
    j = part.joint
    full = min(j.upper - j.lower, np.deg2rad(DOOR_CAP_DEG)) if j.type == "revolute" else j.upper - j.lower
    return float((q[part.name] - j.lower) / full)


def _fitted_part(gt: GroundTruth, part: PartTruth, actions: list[dict], o: Outcome, t0: float) -> dict:
    """A part the robot moved and fitted, with its figures against ground truth."""
    j = part.joint
    joint_range = j.upper - j.lower
    opened = opened_share(part, o.q_open)
    errors = axis_errors(o.fit.origin, o.fit.direction, j.origin_world, j.direction_world, j.type == "revolute", gt.scale_norm)
    return {"part": part.name, "kind": part.kind, "success": bool(opened >= MIN_OPENED), "actions": actions,
            "fitted": o.fit.to_dict(), "type_correct": o.fit.type == j.type,
            "ground_truth": {"type": j.type, "origin": j.origin_world, "direction": j.direction_world, "range": joint_range},
            "errors": errors, "opened": o.q_open[part.name] - j.lower, "opened_fraction": opened,
            "opened_fraction_first_pull": opened_share(part, o.q_first_pull or o.q_open),
            "range_error": abs(o.fit.range - (o.q_open[part.name] - j.lower)),  # rad or m, as the joint
            "restored": bool(abs(o.q_after[part.name] - j.lower) < 0.03 * joint_range + 1e-3), "closed_at": o.q_after[part.name],
            "timing": {**o.timing, "total_s": time.perf_counter() - t0}}


@contextlib.contextmanager
def believed_open(exe: Executive, part: PartTruth, fit: FittedMotion):
    """Within the block the planner models ``part`` as far open as the robot measured it (``fit``), for the work on a
    part behind it; after it, closed again for the way back and the push, planned as every restore is: with the door
    modelled open, IK found no pre-contact pose beside it."""
    exe.believed_parts[part.name] = part.joint.lower + fit.range
    try:
        yield
    finally:
        exe.believed_parts.pop(part.name)


def _oracle_parts(exe: Executive, world: World, gt: GroundTruth, c0: Scan, rng, say) -> list[dict]:
    """Every movable part in turn; a part behind another (a drawer behind a door) while the outer one
    stands open: open the outer part, let go, scan the opened state, open, fit and close the inner
    part, come back, close the outer one (the reverse order)."""
    results = []
    for k, part in enumerate(gt.parts):
        if part.joint is None or part.behind:
            continue
        inner = [i for i, p in enumerate(gt.parts) if p.behind == part.name]
        hook = None
        if inner:
            def hook(o: Outcome, inner=inner, outer=part) -> Scan | None:
                with believed_open(exe, outer, o.fit):
                    try:
                        scan = exe.rescan_object(c0, MovedPart(o.fit, np.asarray(o.entry["point"])), INNER_SCAN_POINTS)
                    except InputError as e:
                        results.extend(_unreached(gt, i, f"no scan with {outer.name} open: {e}") for i in inner)
                        return None
                    for i in inner:
                        results.append(_oracle_part(exe, world, gt, scan, i, rng, say))
                    return scan
        results.append(_oracle_part(exe, world, gt, c0, k, rng, say, hook))
    return results


def _oracle_part(exe: Executive, world: World, gt: GroundTruth, scan: Scan, k: int, rng, say,
                 while_open: Callable[[Outcome], Scan | None] | None = None) -> dict:
    """Up to MAX_ATTEMPTS of the oracle's best actions on part ``k``, from ``scan``, until one fits."""
    part = gt.parts[k]
    say(f"{part.name} ({part.kind}, {part.joint.type}" + (f", behind {part.behind})" if part.behind else ")"))
    t0 = time.perf_counter()
    candidates = oracle_actions(scan, gt, k, rng)
    attempts = []
    for attempt in range(MAX_ATTEMPTS):
        if not candidates:
            break
        o = execute(exe, world, candidates[0], scan, say, f"attempt {attempt + 1}", while_open)
        attempts.append(o.entry)
        if o.fit is not None:
            return _fitted_part(gt, part, attempts, o, t0) | ({"behind": part.behind} if part.behind else {})
        candidates = _drop_near(candidates, candidates[0])
    opened = opened_share(part, world.joint_positions(exe.context))
    return {"part": part.name, "kind": part.kind, "success": False, "actions": attempts, "opened_fraction": opened,
            "opened_fraction_first_pull": opened, "reason": attempts[-1]["result"] if attempts else "no candidate action",
            "timing": {"total_s": time.perf_counter() - t0}, **({"behind": part.behind} if part.behind else {})}


def _unreached(gt: GroundTruth, k: int, reason: str) -> dict:
    part = gt.parts[k]
    return {"part": part.name, "kind": part.kind, "success": False, "actions": [], "opened_fraction": 0.0,
            "opened_fraction_first_pull": 0.0, "reason": reason, "behind": part.behind}


def _network_loop(exe: Executive, world: World, gt: GroundTruth, c0: Scan, system: InteractionSystem,
                  config: LoopConfig, rng, out: Path, say) -> tuple[list[dict], dict]:
    """Select, pull, mask, until Count(I > T_a) < T_c (the paper's loop without segmentation and meshing)."""
    sys_context = system.CreateDefaultContext()
    look = c0.for_interaction
    T_NS = scan_frame(look.points)  # the network's input in its own scan's box, as it learned
    masked = np.zeros(len(look.points), bool)
    failed: list[np.ndarray] = []
    actions: list[dict] = []
    found: dict[str, dict] = {}
    moving = {p.name: k for k, p in enumerate(gt.parts) if p.joint is not None}
    stop = f"action limit ({config.max_actions})"
    t_infer = []
    t0 = time.perf_counter()
    while len(actions) < config.max_actions:
        keep = np.flatnonzero(~masked)
        idx = keep[farthest_point_indices(look.points[keep], PAPER.n_points, rng)]
        pts, nrm = look.points[idx].astype(float), look.normals[idx]
        ti = time.perf_counter()
        system.get_input_port().FixValue(sys_context, point_cloud(_apply(T_NS, pts), nrm))
        I = system.GetOutputPort("interactability").Eval(sys_context)
        D = system.GetOutputPort("directions").Eval(sys_context)
        t_infer.append(time.perf_counter() - ti)
        n_hot = hot_count(pts, I, failed, config.selection)
        if should_stop(n_hot, config.selection, n_executed(actions), len(found)):
            stop = f"terminated: Count(I > {config.selection.T_a}) = {n_hot} < {config.selection.T_c} (candidates left)"
            break
        i = best_candidate(pts, I, failed, config.selection)
        if i is None:
            stop = "no candidate left"
            break
        action = Action(pts[i], D[i] / np.linalg.norm(D[i]), float(I[i]), nrm[i].astype(float))
        if not actions:
            interactability_picture(_apply(T_NS, pts), I, _apply(T_NS, pts[i]), action.direction, _apply(T_NS, look.camera_poses[0][:3, 3]),
                                    out / "interactability.png", f"I0 of {gt.category} ({n_hot} points above T_a)")
        q_before = world.joint_positions(exe.context)
        o = execute(exe, world, action, c0, say, f"action {len(actions) + 1} (I = {action.score:.2f}, {n_hot} hot points)")
        actions.append(o.entry)
        # Evaluation: which part, if any, the pull opened (from the simulator's joints).
        q_open = o.q_open or q_before
        share = {n: (q_open[n] - q_before[n]) / (gt.parts[k].joint.upper - gt.parts[k].joint.lower) for n, k in moving.items()}
        name = max(share, key=share.get) if share else None
        o.entry["opened_part"] = name if name and share[name] >= MIN_OPENED else None
        o.entry["opened_fraction"] = share.get(name, 0.0) if name else 0.0
        if o.fit is None:
            failed.append(action.point)
            continue
        if name and share[name] > 0.01:
            part = look.part_ids == moving[name]  # GROUND-TRUTH mask: this job scans no opened state
            masked |= part | ~off_seam(look.points, look.points[part])  # and its seam, as the loop's and the training's
            if name in found:
                # The mask missed the point: labelled by the face it lay on (storage seed 5: a door's top edge
                # under a drawer), it sealed on the drawer found before, and was chosen again 13 times.
                failed.append(action.point)
            elif o.entry["opened_part"]:
                found[name] = _fitted_part(gt, gt.parts[moving[name]], [o.entry], o, t0)
                say(f"  found {name} ({len(found)} parts so far)")
        else:
            failed.append(action.point)  # the cup travelled but nothing opened: it slid
        t0 = time.perf_counter()
    say(f"loop ended: {stop}")
    results = [found.get(n) or {"part": n, "kind": gt.parts[k].kind, "success": False, "found": False, "opened_fraction": 0.0,
                                "skipped": bool(gt.parts[k].behind), "reason": "not found by the loop"}
               for n, k in moving.items()]
    last_found = max((i for i, a in enumerate(actions) if a.get("opened_part")), default=-1)
    n_true = sum(1 for r in results if not r.get("skipped"))
    A_action, n_actions = action_accuracy(len(found), actions)
    extra = {"A_action": A_action, "n_actions": n_actions, "n_skipped_unreachable": len(actions) - n_actions, "n_parts_true": n_true,
             "n_parts_found": len(found), "stop_reason": stop,
             "termination_exact": bool(len(found) == n_true and stop.startswith("terminated") and last_found == len(actions) - 1),
             "infer_s": _mean(t_infer), "actions": actions}
    return results, extra


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def _mean(xs) -> float:
    return float(np.mean(xs)) if xs else float("nan")


def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    raise TypeError(type(x))
