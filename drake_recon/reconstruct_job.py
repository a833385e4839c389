"""`drake-recon reconstruct`: the whole method on the Drake simulation (DESIGN.md section 1).

Scan C0; then the iterations of ``reconstruction.Loop`` until Count(I > T_a) < T_c (the map
of C0's not yet reconstructed points, the best candidate, placement and the compliant pull,
the fit, the scan C1 of the opened state, segmentation, the part completed and meshed, the
part pushed back, the static cloud updated C0 <- C0 - P0 + P1_interior). Last, the static
body is completed (M = 0) and meshed, the parts and their fitted joints are written as an
articulated twin, and the run is measured and reported.

Ground truth is read only to measure (``Truth``), except under ``--oracle``, which takes
actions, labels and part surfaces from it and says so. Every iteration writes
``DIR/iter_K/`` as it ends; ``resume`` reloads them and goes on from the first iteration
not written.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from drake_recon.errors import InputError
from drake_recon.evaluation import Truth
from drake_recon.interact_job import LoopConfig, _jsonable, _mean
from drake_recon.metrics import action_accuracy, axis_errors
from drake_recon.objects.ground_truth import GroundTruth
from drake_recon.objects.source import DEMO_OBJECT, ObjectSource
from drake_recon.pictures import mesh_error_picture, model_picture, scan_picture
from drake_recon.reconstruction import Loop, LoopState, ModelFiles, OraclePerception, PartModel, Perception, ReconstructConfig
from drake_recon.world import LOOP_TIME_STEP, Scenario, build_world
from perception.action_selection import SelectionConfig
from perception.cloud_update import Cloud
from perception.completion_net import CompletionNet, complete_part
from perception.interaction_data import scan_frame
from perception.meshing import as_plates, mesh_cloud
from perception.scanning import Scan, Scanner
from planning.executive import Executive
from planning.motion_fit import FittedMotion
from planning.scene import PlanningScene


def reconstruct(source: ObjectSource, out: Path, seed: int = 0, oracle: bool = False, resume: bool = False,
                quiet: bool = False, config: ReconstructConfig | None = None) -> dict:
    config = config or ReconstructConfig()
    t_start = time.perf_counter()
    say = (lambda *_: None) if quiet else (lambda m: print(f"[reconstruct] {m}", file=sys.stderr, flush=True))
    if not resume and ((out / "c0").is_dir() or any(out.glob("iter_*"))):
        raise InputError(f"{out} holds an earlier run; pass --resume to continue it or choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    timing: dict[str, float] = {}

    def clock(phase: str, t0: float) -> None:
        timing[phase] = timing.get(phase, 0.0) + time.perf_counter() - t0

    networks = None if oracle else Perception(config.models)
    t0 = time.perf_counter()
    written = out / "object"
    object_dir, gt = (ObjectSource(path=str(written)) if resume and (written / "object.json").is_file() else source).materialise(written)
    say(("ORACLE MODE: actions, segmentation labels and part surfaces come from GROUND TRUTH; " if oracle else
         "networks: interaction, segmentation, completion (ground truth only measures); ") + source.describe())
    free = Scanner(build_world(Scenario(object_dir=str(object_dir))))
    truth = Truth(gt, object_dir, free, seed)
    perception = OraclePerception(truth) if oracle else networks
    clock("setup", t0)

    scenario = Scenario.with_robot(object_dir, config.cup, LOOP_TIME_STEP)
    meshcat = None
    if config.replay:
        from pydrake.geometry import Meshcat

        meshcat = Meshcat()
    world = build_world(scenario, meshcat=meshcat)
    rng = np.random.default_rng(seed)
    exe = Executive(world, PlanningScene(world), Scanner(world, dome=free.prepare_ground_truth()), rng, opening=config.opening)
    if world.visualizer is not None:
        world.visualizer.StartRecording(False)

    state = _resume(out, truth, say) if resume else None
    t0 = time.perf_counter()
    if state is None:
        say("scan | C0 at rest with the head camera from three viewpoints")
        c0 = exe.scan_object()
        if c0.missed_views:
            say(f"scan | {c0.missed_note('C0')}")
        (out / "c0").mkdir(exist_ok=True)
        c0.save(out / "c0")
        scan_picture(c0, out / "c0" / "scan.png", f"C0 of {source.describe()} (colour: true part, for the eye only)")
        state = LoopState.at_rest(c0)
    else:
        c0 = Scan.load(out / "c0" / "scan.npz")
        world.set_joint_positions(exe.context, state.object_q)  # the simulated world as the killed run left it
    truth.add_scan(c0)
    clock("scan", t0)
    T_NS = scan_frame(c0.points)  # the robot's normalisation, from its own scan C0
    exe.scale_norm = float(T_NS[0, 0])

    loop = config.loop
    if oracle:
        loop = loop or LoopConfig()
    elif loop is None:
        T_a, why = networks.interaction.T_a
        loop = LoopConfig(selection=SelectionConfig(T_a=T_a))
        say(f"termination: Count(I > {T_a:.2f}) < {loop.selection.T_c}, T_a {why}")
    job = Loop(exe, world, gt, truth, perception, c0, T_NS, loop, config, rng, out, say, clock)
    stop = job.run(state)

    say("static body | completion (M = 0) and meshing")
    t0 = time.perf_counter()
    body = job.static_body(state)
    clock("static_body", t0)
    if world.visualizer is not None:
        world.visualizer.StopRecording()
        world.visualizer.PublishRecording()
        (out / "replay.html").write_text(meshcat.StaticHtml())

    from drake_recon.twin import check_twin, write_twin

    t0 = time.perf_counter()
    say("twin | writing twin.sdf and twin.urdf (convex decomposition of every part)")
    twin_dir = write_twin(body, state.parts, out / "twin")
    clock("twin", t0)
    t0 = time.perf_counter()
    say("evaluation | re-simulating the twin against the object, figures against ground truth")
    twin_check = check_twin(twin_dir, state.parts, truth)
    report = _report(source, out, gt, truth, state, body, stop, loop, oracle, config, twin_check)
    _pictures(out, truth, state, body)
    clock("evaluation", t0)
    report["timing"] = {k: round(v, 2) for k, v in timing.items()} | {"total_s": round(time.perf_counter() - t_start, 2)}
    (out / "report.json").write_text(json.dumps(report, indent=1, default=_jsonable) + "\n")
    from drake_recon.report_page import write_report_page

    write_report_page(out, report)
    left = report["parts_behind_left"]
    say(f"{report['n_parts_found']}/{report['n_parts_true']} parts, A_action {report['A_action']:.2f} ({report['n_actions']} actions), "
        f"E_recon CD {report['E_recon_cd']:.2f}, interior coverage {report['interior_coverage']:.2f}, twin CD "
        f"{report['twin_cd']:.2f} -> {out / 'report.html'}"
        + (f"; left closed behind another part: {', '.join(left)}" + ("" if oracle else " (the network loop holds no part open for another)")
           if left else ""))
    return report


def run_truth(run: Path) -> Truth:
    """The ground truth of a finished run's object, for figures measured after the run."""
    gt = GroundTruth.load(run / "object" / "object.json")
    return Truth(gt, run / "object", Scanner(build_world(Scenario(object_dir=str(run / "object")))))


def exterior_only(run: Path) -> dict:
    """The baseline without interaction, from a run's own C0: the whole scan completed as one body
    (M = 0) and meshed, its walls as plates as the body's are; what a scan alone recovers of the interior."""
    c0 = Scan.load(run / "c0" / "scan.npz")
    truth = run_truth(run)
    T_NS = scan_frame(c0.points)
    Ti = np.linalg.inv(T_NS)
    completed_n, how = complete_part(CompletionNet.load(ModelFiles().completion), c0.points @ T_NS[:3, :3].T + T_NS[:3, 3],
                                     np.zeros(7, np.float32), np.random.default_rng(0))
    completed = completed_n @ Ti[:3, :3].T + Ti[:3, 3]
    mesh, plates = as_plates(mesh_cloud(completed, kind="body"), c0.points, c0.normals, completed, T_NS)
    return truth.coverage_figures([mesh]) | {"completion": f"{how}; {plates}"}


def demo(out: Path) -> dict:
    """The main job: ``reconstruct`` on the embedded default object (a storage cabinet with a drawer over
    a door and contents behind it)."""
    category, seed = DEMO_OBJECT
    t0 = time.perf_counter()
    print(f"[demo] reconstructing the default object ({category} seed {seed}) into {out}", flush=True)
    if out.exists():
        shutil.rmtree(out)  # the demo always starts afresh; `reconstruct --resume` continues a run
    report = reconstruct(ObjectSource(category=category, seed=seed), out)
    print(f"[demo] done in {time.perf_counter() - t0:.0f} s: {report['n_parts_found']}/{report['n_parts_true']} parts, "
          f"report {out / 'report.html'} (figures in {out / 'report.json'}), twin {out / 'twin' / 'twin.sdf'}, "
          f"replay {out / 'replay.html'}", flush=True)
    return report


def _resume(out: Path, truth: Truth, say) -> LoopState | None:
    """The loop state after the last complete iteration, or None when the run has no C0 yet."""
    if not (out / "c0" / "scan.npz").is_file():
        return None
    records = []
    k = 0
    while (out / f"iter_{k}" / "iteration.json").is_file():
        records.append(json.loads((out / f"iter_{k}" / "iteration.json").read_text()))
        k += 1
    for stale in sorted(out.glob("iter_*")):
        if int(stale.name.split("_")[1]) >= k:
            shutil.rmtree(stale)  # cut off mid-iteration: redone
    if not records:
        return LoopState.at_rest(Scan.load(out / "c0" / "scan.npz"))
    last = np.load(out / f"iter_{k - 1}" / "state.npz")
    if "candidates" not in last.files:
        raise InputError(f"{out} was written by an older drake-recon, whose loop state this one cannot resume; "
                         "run it again into a new --out")
    state = LoopState(static=Cloud(last["static_points"], last["static_normals"]), candidates=last["candidates"],
                      failed=last["failed"].tolist(), iterations=records, object_q=records[-1]["object_q"])
    for r in records:
        it = out / f"iter_{r['iteration']}"
        if (it / "scan.npz").is_file():
            c1 = Scan.load(it / "scan.npz")
            truth.add_scan(c1)
            state.opened_scans.append(c1)
        if r.get("result") == "reconstructed":
            f = r["fitted"]
            fit = FittedMotion(f["type"], np.asarray(f["origin"]), np.asarray(f["direction"]), f["range"], f["residual"], f["radius"])
            true_part = truth.gt.parts.index(truth.gt.part(r["opened_part"])) if r.get("opened_part") else None
            state.keep(PartModel.load(it, r["part"], fit, r["completion"], true_part))
    say(f"resuming after iteration {k - 1}: {len(state.parts)} parts so far")
    return state


def _pictures(out: Path, truth: Truth, state: LoopState, body: PartModel) -> None:
    """Error maps of every mesh against its true part (evaluation), and the final model with its axes."""
    folders = {r["part"]: out / f"iter_{r['iteration']}" for r in state.iterations if r.get("result") == "reconstructed"}
    for p in state.parts + [body]:
        if p.true_part is None:
            continue
        mesh = p.mesh.copy()
        mesh.vertices = truth.norm(mesh.vertices)
        mesh_error_picture(mesh, truth.norm(truth.surfaces[p.true_part]), folders.get(p.name, out / "body") / "mesh_error.png",
                           f"{p.name}: mesh and its distance to the true {truth.gt.parts[p.true_part].name}")
    model_picture([body.mesh] + [p.mesh for p in state.parts], [(p.motion.origin, p.motion.direction, p.motion.type) for p in state.parts],
                  out / "model.png", f"final model: body and {len(state.parts)} parts with their fitted axes")


def _report(source, out: Path, gt, truth: Truth, state: LoopState, body: PartModel, stop: str, loop: LoopConfig, oracle: bool,
            config: ReconstructConfig, twin_check: dict) -> dict:
    moving = [p for p in gt.parts if p.joint is not None]
    found = {p.true_part for p in state.parts if p.true_part is not None}
    # The network loop holds no part open for another, so a part behind one is not its to find; the oracle opens it.
    behind_left = [p.name for p in moving if p.behind and gt.parts.index(p) not in found]
    n_true = sum(1 for p in moving if oracle or not p.behind)
    parts = []
    for p in state.parts:
        row = {"name": p.name, "true_part": gt.parts[p.true_part].name if p.true_part is not None else None,
               "fitted": p.motion.to_dict(), "completion": p.how}
        if p.true_part is not None:
            j = gt.parts[p.true_part].joint
            row["errors"] = axis_errors(p.motion.origin, p.motion.direction, j.origin_world, j.direction_world, j.type == "revolute",
                                        gt.scale_norm, at=p.partial.points.mean(0))
            row["type_correct"] = p.motion.type == j.type
            row |= truth.surface_errors(p.true_part, p.completed, p.mesh)
        parts.append(row)
    body_row = {"name": "body", "completion": body.how} | truth.surface_errors(body.true_part, body.completed, body.mesh)
    measured = [r for r in parts if "E_comp_cd" in r] + [body_row]
    segs = [r["segmentation"] for r in state.iterations if r.get("result") == "reconstructed"]
    A_action, n_actions = action_accuracy(len(found), [r["action"] for r in state.iterations])
    report = {
        "oracle": oracle,
        "note": "ORACLE: actions, segmentation labels and part surfaces came from ground truth" if oracle else
                "actions, labels and completions came from the networks; ground truth only measured them",
        "object": source.describe(),
        # The imported file, or for a generated object the SDF the run wrote (the generator's seed in "object").
        "object_source": gt.source if gt.source != "generated" else str((out / "object" / "object.sdf").resolve()),
        "object_scale": gt.object_scale,
        "object_pose_world": gt.source_pose_world,
        "A_action": A_action,
        "n_actions": n_actions,
        "n_skipped_unreachable": len(state.iterations) - n_actions,
        "n_parts_true": n_true,
        "n_parts_found": len(found),
        "n_parts_spurious": sum(1 for p in state.parts if p.true_part is None),
        "parts_behind_left": behind_left,
        "stop_reason": stop,
        "T_a": loop.selection.T_a,
        **{k: _mean([s[k] for s in segs]) for k in ("mIoU_start", "mIoU_end", "A_seg_start", "A_seg_end")},
        **{k: _mean([r[k] for r in measured if k in r])
           for k in ("E_comp_cd", "E_comp_emd", "E_recon_cd", "E_recon_emd", "cd_floor", "emd_floor")},
        "E_mo_dir": _mean([r["errors"]["E_mo_dir"] for r in parts if "errors" in r]),
        "E_mo_pos": _mean([r["errors"]["E_mo_pos"] for r in parts if "errors" in r and "E_mo_pos" in r["errors"]]),
        "E_mo_pos_at_part": _mean([r["errors"]["E_mo_pos_at_part"] for r in parts if "errors" in r and "E_mo_pos_at_part" in r["errors"]]),
        # Motion range error (DESIGN.md section 5) of the amount the part stood open in C1: degrees, x1e2 normalised.
        "E_range_deg": _mean([np.degrees(r["range_error"]) for r in state.iterations if _opened_by(r, "revolute")]),
        "E_range": _mean([r["range_error"] * gt.scale_norm * 1e2 for r in state.iterations if _opened_by(r, "prismatic")]),
        # interior_coverage, and apart: of the interior an opening reveals (interior_coverage_revealable) and of the sealed rest.
        **truth.coverage_figures([p.mesh for p in state.parts] + [body.mesh]),
        # Evaluation: how far the views of the opened states sat from the truth once registered to C0.
        "registration_mm": _mean([e for r in state.iterations for e in r.get("registration_error_mm", [])]),
        # ... and how far the frame the robot pulled in lay off the true one at the contact (the fitted joints carry it).
        "pull_frame_mm": _mean([r["action"]["pull_frame_mm"] for r in state.iterations if "pull_frame_mm" in r.get("action", {})]),
        "twin_cd": twin_check["twin_cd"],
        "twin": twin_check,
        "mesher": config.mesher,
        "parts": parts,
        "body": body_row,
        "iterations": state.iterations,
    }
    return report


def _opened_by(record: dict, joint_type: str) -> bool:
    return "range_error" in record and record["fitted"]["type"] == joint_type
