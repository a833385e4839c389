"""`drake-recon reconstruct`: the whole method on the Drake simulation (DESIGN.md section 1).

Scan C0; then, until Count(I > T_a) < T_c: the interactability map of the static cloud, the
best candidate, base placement and the compliant pull, the motion fit, the scan C1 of the
opened state, the segmentation of (static cloud, C1, M), the part's merged cloud completed
and meshed, the part pushed back, and the static cloud updated (C0 <- C0 - P0 + P1_interior,
which masks the part out of the next map). Last, the static body is completed (M = 0) and
meshed, and the parts and their fitted joints are written as an articulated twin.

The networks run as LeafSystems of one perception diagram. Ground truth is read only to
measure (``Truth``), except under ``--oracle``, which takes actions, labels and part
surfaces from it and says so. Every iteration writes ``DIR/iter_K/`` as it ends; ``resume``
reloads them and goes on from the first iteration not written.
"""

from __future__ import annotations

import dataclasses as dc
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from drake_recon.config import MODELS_DIR, PAPER
from drake_recon.errors import InputError
from drake_recon.evaluation import Truth
from drake_recon.interact_job import MIN_OPENED, Action, LoopConfig, Outcome, _drop_near, _jsonable, _mean, execute, oracle_actions
from drake_recon.metrics import axis_errors, mean_iou, segmentation_accuracy
from drake_recon.objects.ground_truth import GroundTruth
from drake_recon.objects.source import DEMO_OBJECT, ObjectSource
from drake_recon.pictures import (completion_picture, interactability_picture, mesh_error_picture, model_picture,
                                  scan_picture, segmentation_picture)
from drake_recon.world import Scenario, build_world
from perception.action_selection import SelectionConfig, best_candidate, should_stop
from perception.cloud_update import Cloud, part_cloud, update_static
from perception.completion_net import CompletionNet, complete_part
from perception.interaction_data import scan_frame
from perception.interaction_net import InteractionNet
from perception.meshing import DEFAULT_MESHER, mesh_cloud
from perception.sampling import farthest_point_indices
from perception.scanning import Scan, Scanner
from perception.segmentation_data import END_CLASSES, MOVING, START_CLASSES, motion_vector, pair_labels
from perception.segmentation_net import SegmentationNet
from perception.systems import perception_diagram, point_cloud
from planning.executive import Executive
from planning.motion_fit import FittedMotion, disturbed
from planning.scene import PlanningScene

MIN_MOVING_POINTS = 30  # the segmentation must find at least this many moving points in C0 to call it a part


@dc.dataclass
class ModelFiles:
    interaction: Path = MODELS_DIR / "interaction.pt"
    segmentation: Path = MODELS_DIR / "segmentation.pt"
    completion: Path = MODELS_DIR / "completion.pt"


@dc.dataclass
class ReconstructConfig:
    models: ModelFiles = dc.field(default_factory=ModelFiles)
    loop: LoopConfig | None = None  # None: T_a calibrated in the interaction model's card
    mesher: str = DEFAULT_MESHER
    cup: str = "force"
    replay: bool = True


@dc.dataclass
class PartModel:
    """One reconstructed part: its fitted joint, merged partial cloud, completed cloud and mesh (world frame)."""

    name: str
    motion: FittedMotion | None  # None for the static body
    partial: Cloud
    completed: np.ndarray
    how: str
    mesh: trimesh.Trimesh
    true_part: int | None = None  # evaluation: the ground-truth part the action opened

    def save(self, out: Path) -> None:
        np.savez_compressed(out / f"{self.name}.npz", partial_points=self.partial.points, partial_normals=self.partial.normals,
                            completed=self.completed)
        self.mesh.export(out / f"{self.name}.obj")

    @staticmethod
    def load(out: Path, name: str, motion: FittedMotion | None, how: str, true_part: int | None) -> "PartModel":
        d = np.load(out / f"{name}.npz")
        mesh = trimesh.load(out / f"{name}.obj", force="mesh", process=False)
        return PartModel(name, motion, Cloud(d["partial_points"], d["partial_normals"]), d["completed"], how, mesh, true_part)


@dc.dataclass
class LoopState:
    """What the loop carries from one iteration to the next (and what ``resume`` reloads)."""

    static: Cloud  # the static cloud C0^k, updated after every reconstructed part
    # C0's own points not yet reconstructed: the interaction map's input. The interior an opening
    # revealed lies behind a part that is closed again, out of the cup's reach, and would only thin
    # out the exterior's samples (and with them Count(I > T_a)).
    exterior: Cloud
    failed: list = dc.field(default_factory=list)  # points of failed pulls
    parts: list = dc.field(default_factory=list)  # PartModel
    iterations: list = dc.field(default_factory=list)  # each iteration's record
    object_q: dict = dc.field(default_factory=dict)  # the simulated object's joints at the end (to resume the world)


class Perception:
    """The three networks behind one perception diagram (loop steps 2, 7, 8)."""

    oracle = False

    def __init__(self, models: ModelFiles):
        # Loaded before the minutes of set-up, so a missing weight file fails at once.
        self.interaction = InteractionNet.load(models.interaction)
        segmentation, completion = SegmentationNet.load(models.segmentation), CompletionNet.load(models.completion)
        self.diagram = perception_diagram(self.interaction, segmentation, completion)
        self.context = self.diagram.CreateDefaultContext()

    def _fix(self, port: str, value) -> None:
        self.diagram.GetInputPort(port).FixValue(self.context, value)

    def _out(self, port: str):
        return self.diagram.GetOutputPort(port).Eval(self.context)

    def interactability(self, points_n: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._fix("interaction_point_cloud", point_cloud(points_n, normals))
        return self._out("interactability"), self._out("directions")

    def segment(self, start_n, start_normals, end_n, end_normals, motion: np.ndarray, **_) -> tuple[np.ndarray, np.ndarray]:
        self._fix("segmentation_start_cloud", point_cloud(start_n, start_normals))
        self._fix("segmentation_end_cloud", point_cloud(end_n, end_normals))
        self._fix("segmentation_motion", motion)
        return self._out("start_labels"), self._out("end_labels")

    def complete(self, partial_n: np.ndarray, motion: np.ndarray, **_) -> tuple[np.ndarray, str]:
        self._fix("completion_partial_cloud", point_cloud(partial_n, np.zeros_like(partial_n)))
        self._fix("completion_motion", motion)
        return self._out("completed"), self._out("how")


class OraclePerception:
    """Ground truth in the networks' place, for upper bounds: labels from the scans' truth, the
    part's true surface as its completion. Actions come from ``oracle_actions``."""

    oracle = True

    def __init__(self, truth: Truth):
        self.truth = truth

    def segment(self, start_n, start_normals, end_n, end_normals, motion, start_labels, end_labels):
        return start_labels, end_labels

    def complete(self, partial_n, motion, true_part: int, to_norm) -> tuple[np.ndarray, str]:
        return to_norm(self.truth.surfaces[true_part]), "ORACLE: the part's true surface"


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

    scenario = Scenario(object_dir=str(object_dir))
    scenario.robot.enabled = True
    scenario.robot.suction.model = config.cup
    scenario.plant.time_step = 2e-3
    meshcat = None
    if config.replay:
        from pydrake.geometry import Meshcat

        meshcat = Meshcat()
    world = build_world(scenario, meshcat=meshcat)
    rng = np.random.default_rng(seed)
    exe = Executive(world, PlanningScene(world), Scanner(world, dome=free.prepare_ground_truth()), rng)
    if world.visualizer is not None:
        world.visualizer.StartRecording(False)

    state = _resume(out, truth, say) if resume else None
    t0 = time.perf_counter()
    if state is None:
        say("scan | C0 at rest with the head camera from three viewpoints")
        c0 = exe.scan_object()
        (out / "c0").mkdir(exist_ok=True)
        c0.save(out / "c0")
        scan_picture(c0, out / "c0" / "scan.png", f"C0 of {source.describe()} (colour: true part, for the eye only)")
        state = LoopState(static=_cloud_of(c0), exterior=_cloud_of(c0))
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
    job = _Loop(exe, world, gt, truth, perception, c0, T_NS, loop, config, rng, out, say, clock)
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
    say(f"{report['n_parts_found']}/{report['n_parts_true']} parts, A_action {report['A_action']:.2f}, "
        f"E_recon CD {report['E_recon_cd']:.2f}, interior coverage {report['interior_coverage']:.2f}, twin CD "
        f"{report['twin_cd']:.2f} -> {out / 'report.html'}")
    return report


def exterior_only(run: Path) -> dict:
    """The baseline without interaction, from a run's own C0: the whole scan completed as one body
    (M = 0) and meshed; what a scan alone recovers of the interior."""
    c0 = Scan.load(run / "c0" / "scan.npz")
    gt = GroundTruth.load(run / "object" / "object.json")
    truth = Truth(gt, run / "object", Scanner(build_world(Scenario(object_dir=str(run / "object")))))
    T_NS = scan_frame(c0.points)
    Ti = np.linalg.inv(T_NS)
    completed_n, how = complete_part(CompletionNet.load(ModelFiles().completion), c0.points @ T_NS[:3, :3].T + T_NS[:3, 3],
                                     np.zeros(7, np.float32), np.random.default_rng(0))
    mesh = mesh_cloud(completed_n @ Ti[:3, :3].T + Ti[:3, 3])
    return {"interior_coverage": truth.interior_coverage([mesh]), "completion": how}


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


class _Loop:
    """The iterations of one run; holds the robot, the perception and the run's folders."""

    def __init__(self, exe, world, gt, truth, perception, c0, T_NS, loop, config, rng, out, say, clock):
        self.exe, self.world, self.gt, self.truth, self.perception = exe, world, gt, truth, perception
        self.c0, self.T_NS, self.loop, self.config, self.rng, self.out, self.say, self.clock = \
            c0, T_NS, loop, config, rng, out, say, clock
        self.moving = {p.name: k for k, p in enumerate(gt.parts) if p.joint is not None}

    def to_norm(self, p: np.ndarray) -> np.ndarray:
        return np.asarray(p, float) @ self.T_NS[:3, :3].T + self.T_NS[:3, 3]

    def to_world(self, p: np.ndarray) -> np.ndarray:
        Ti = np.linalg.inv(self.T_NS)
        return np.asarray(p, float) @ Ti[:3, :3].T + Ti[:3, 3]

    def motion_n(self, fit: FittedMotion | None) -> np.ndarray:
        if fit is None:
            return np.zeros(7, np.float32)
        d = self.T_NS[:3, :3] @ fit.direction
        return motion_vector(fit.type, self.to_norm(fit.origin), d / np.linalg.norm(d))

    # --- the loop ---------------------------------------------------------------------------
    def run(self, state: LoopState) -> str:
        while len(state.iterations) < self.loop.max_actions:
            k = len(state.iterations)
            t0 = time.perf_counter()
            action, why = self.select(state, k)
            self.clock("interaction", t0)
            if action is None:
                self.say(f"loop ended: {why}")
                return why
            record = self.iterate(state, action, k)
            state.iterations.append(record)
            state.object_q = self.world.joint_positions(self.exe.context)
            self.save_iteration(state, record, k)
        why = f"action limit ({self.loop.max_actions})"
        self.say(f"loop ended: {why}")
        return why

    def select(self, state: LoopState, k: int) -> tuple[Action | None, str]:
        if self.perception.oracle:
            done = {p.true_part for p in state.parts}
            for name, j in self.moving.items():
                if j in done or self.gt.parts[j].behind:
                    continue
                tried = sum(1 for r in state.iterations if r.get("target") == name)
                if tried >= 3:
                    continue
                candidates = oracle_actions(self.c0, self.gt, j, self.rng)
                for p in state.failed:
                    candidates = _drop_near(candidates, Action(np.asarray(p), np.zeros(3), 0.0))
                if candidates:
                    return candidates[0], name
            return None, "ORACLE: every reachable part tried"
        cloud = state.exterior
        idx = farthest_point_indices(cloud.points, PAPER.n_points, self.rng)
        pts, nrm = cloud.points[idx], cloud.normals[idx]
        I, D = self.perception.interactability(self.to_norm(pts), nrm)
        n_hot = int(np.count_nonzero(I > self.loop.selection.T_a))
        if should_stop(I, self.loop.selection):
            return None, f"terminated: Count(I > {self.loop.selection.T_a:.2f}) = {n_hot} < {self.loop.selection.T_c}"
        i = best_candidate(pts, I, [np.asarray(p) for p in state.failed], self.loop.selection)
        if i is None:
            return None, "no candidate left"
        action = Action(pts[i], D[i] / np.linalg.norm(D[i]), float(I[i]))
        iter_dir = self.out / f"iter_{k}"
        iter_dir.mkdir(exist_ok=True)
        interactability_picture(self.to_norm(pts), I, self.to_norm(pts[i]), action.direction, self.to_norm(self.c0.camera_poses[0][:3, 3]),
                                iter_dir / "interactability.png", f"I{k} ({n_hot} points above T_a)")
        np.savez_compressed(iter_dir / "interactability.npz", points=pts, I=I, directions=D)
        return action, f"I = {action.score:.2f}, {n_hot} hot points"

    def iterate(self, state: LoopState, action: Action, k: int) -> dict:
        """One action: pull, fit, scan the opened state, segment, reconstruct the part, restore, update."""
        exe, world = self.exe, self.world
        iter_dir = self.out / f"iter_{k}"
        iter_dir.mkdir(exist_ok=True)
        q_before = world.joint_positions(exe.context)
        scans: list[Scan] = []

        def scan_opened(o: Outcome) -> Scan:
            self.say(f"iter {k} | scan | C1 of the opened state")
            scans.append(exe.rescan_object(self.c0, lambda p: disturbed(o.fit, action.point, p)))
            return scans[-1]

        t0 = time.perf_counter()
        self.say(f"iter {k} | manipulation | action at I = {action.score:.2f}")
        o = execute(exe, world, action, self.c0, self.say, f"iter {k}", while_open=scan_opened)
        self.clock("manipulation", t0)
        record = {"iteration": k, "action": o.entry, "timing": o.timing}
        # Evaluation only: which part the pull opened, from the simulator's joints.
        q_open = o.q_open or q_before
        share = {n: (q_open[n] - q_before[n]) / (self.gt.parts[j].joint.upper - self.gt.parts[j].joint.lower) for n, j in self.moving.items()}
        opened = max(share, key=share.get) if share else None
        record["opened_part"] = opened if opened and share[opened] >= MIN_OPENED else None
        record["opened_fraction"] = share.get(opened, 0.0) if opened else 0.0
        if self.perception.oracle:
            record["target"] = action_target(self.gt, self.c0, action)
        if o.fit is None or not scans:
            state.failed.append(action.point.tolist())
            record["result"] = "failed: " + o.entry["result"]
            return record
        c1 = scans[0]
        self.truth.add_scan(c1)
        c1.save(iter_dir)

        # Segmentation (loop step 7) on the static cloud and C1, 4,096 points each, with M.
        t0 = time.perf_counter()
        self.say(f"iter {k} | segmentation")
        M = self.motion_n(o.fit)
        S = state.static
        i0 = farthest_point_indices(S.points, PAPER.n_points, self.rng)
        i1 = farthest_point_indices(c1.points, PAPER.n_points, self.rng)
        ids0, int0 = self.truth.labels(S.points)
        part = self.moving[opened] if record["opened_part"] else -1
        t0_labels, t1_labels = pair_labels(S.points, ids0, int0, c1.points, c1.part_ids, c1.interior, part)
        l0, l1 = self.perception.segment(self.to_norm(S.points[i0]), S.normals[i0], self.to_norm(c1.points[i1]), c1.normals[i1], M,
                                         start_labels=t0_labels[i0], end_labels=t1_labels[i1])
        record["segmentation"] = {"mIoU_start": mean_iou(l0, t0_labels[i0], len(START_CLASSES)),
                                  "mIoU_end": mean_iou(l1, t1_labels[i1], len(END_CLASSES)),
                                  "A_seg_start": segmentation_accuracy(l0, t0_labels[i0]),
                                  "A_seg_end": segmentation_accuracy(l1, t1_labels[i1])}
        segmentation_picture(self.to_norm(S.points[i0]), self.to_norm(c1.points[i1]), (l0, l1), (t0_labels[i0], t1_labels[i1]),
                             self.to_norm(self.c0.camera_poses[0][:3, 3]), iter_dir / "segmentation.png", f"iteration {k}")
        # Every point of both full clouds takes the label of its nearest labelled point.
        L0 = l0[cKDTree(S.points[i0]).query(S.points)[1]]
        L1 = l1[cKDTree(c1.points[i1]).query(c1.points)[1]]
        self.clock("segmentation", t0)
        n_moving = int(np.count_nonzero(l0 == MOVING))
        if n_moving < MIN_MOVING_POINTS:
            # The cup moved along a fitted path, yet C1 shows nothing moved: the part swung back when
            # let go (a bottom-hinged door below its balance angle does). Pulling it again would end the
            # same way, so the region it swept leaves the map's input, as a reconstructed part does.
            state.failed.append(action.point.tolist())
            state.exterior = state.exterior.subset(~disturbed(o.fit, action.point, state.exterior.points))
            record["result"] = (f"no part: the segmentation found {n_moving} moving points in C0 (at least {MIN_MOVING_POINTS}); "
                                "the part moved but did not stay open, and the region it swept is left out of the map")
            self.say(f"iter {k} | {record['result']}")
            return record

        # The part (loop step 8): P0 plus P1 moved back, completed with M, meshed.
        t0 = time.perf_counter()
        name = f"part_{len(state.parts)}"
        self.say(f"iter {k} | completion | {name} ({o.fit.type})")
        fit = o.fit
        merged = part_cloud(S, L0, _cloud_of(c1), L1, fit.type, fit.origin,
                            fit.direction, fit.range)
        completed_n, how = self.perception.complete(self.to_norm(merged.points), M, true_part=part, to_norm=self.to_norm)
        completed = self.to_world(completed_n)
        self.clock("completion", t0)
        t0 = time.perf_counter()
        self.say(f"iter {k} | meshing | {name} ({self.config.mesher})")
        mesh = mesh_cloud(completed, self.config.mesher)
        self.clock("meshing", t0)
        model = PartModel(name, fit, merged, completed, how, mesh, part if part >= 0 else None)
        model.save(iter_dir)
        completion_picture(self.to_norm(merged.points), completed_n, self.to_norm(self.truth.surfaces[part]) if part >= 0 else completed_n,
                           iter_dir / "completion.png", f"{name}: {how}")
        state.parts.append(model)
        # The update (loop step 9): the part leaves the static cloud, what its opening revealed joins it.
        state.static = update_static(S, L0, _cloud_of(c1), L1)
        state.exterior = state.exterior.subset(L0[cKDTree(S.points).query(state.exterior.points)[1]] != MOVING)
        record |= {"result": "reconstructed", "part": name, "fitted": fit.to_dict(), "completion": how,
                   "n_moving_start": n_moving, "static_points": len(state.static)}
        self.say(f"iter {k} | {name} reconstructed; the static cloud now holds {len(state.static)} points")
        return record

    def static_body(self, state: LoopState) -> PartModel:
        static = state.static
        completed_n, how = self.perception.complete(self.to_norm(static.points), np.zeros(7, np.float32),
                                                    true_part=next(i for i, p in enumerate(self.gt.parts) if p.joint is None),
                                                    to_norm=self.to_norm)
        completed = self.to_world(completed_n)
        body = PartModel("body", None, static, completed, how, mesh_cloud(completed, self.config.mesher))
        body.true_part = next(i for i, p in enumerate(self.gt.parts) if p.joint is None)
        (self.out / "body").mkdir(exist_ok=True)
        body.save(self.out / "body")
        completion_picture(self.to_norm(static.points), completed_n, self.to_norm(self.truth.surfaces[body.true_part]),
                           self.out / "body" / "completion.png", f"static body: {how}")
        return body

    def save_iteration(self, state: LoopState, record: dict, k: int) -> None:
        iter_dir = self.out / f"iter_{k}"
        np.savez_compressed(iter_dir / "state.npz", static_points=state.static.points, static_normals=state.static.normals,
                            exterior_points=state.exterior.points, exterior_normals=state.exterior.normals,
                            failed=np.asarray(state.failed, float).reshape(-1, 3))
        record["object_q"] = state.object_q
        # Written last: an iteration folder without it was cut off and is redone on resume.
        (iter_dir / "iteration.json").write_text(json.dumps(record, indent=1, default=_jsonable) + "\n")


def action_target(gt, c0: Scan, action: Action) -> str | None:
    """ORACLE: the part whose scan points hold the oracle's action point."""
    i = int(np.argmin(np.linalg.norm(c0.points - action.point, axis=1)))
    k = int(c0.part_ids[i])
    return gt.parts[k].name if 0 <= k < len(gt.parts) else None


def _cloud_of(scan: Scan) -> Cloud:
    return Cloud(scan.points.astype(float), scan.normals.astype(float))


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
        c0 = Scan.load(out / "c0" / "scan.npz")
        return LoopState(static=_cloud_of(c0), exterior=_cloud_of(c0))
    last = np.load(out / f"iter_{k - 1}" / "state.npz")
    state = LoopState(static=Cloud(last["static_points"], last["static_normals"]),
                      exterior=Cloud(last["exterior_points"], last["exterior_normals"]), failed=last["failed"].tolist(),
                      iterations=records, object_q=records[-1]["object_q"])
    for r in records:
        it = out / f"iter_{r['iteration']}"
        if (it / "scan.npz").is_file():
            truth.add_scan(Scan.load(it / "scan.npz"))
        if r.get("result") == "reconstructed":
            f = r["fitted"]
            fit = FittedMotion(f["type"], np.asarray(f["origin"]), np.asarray(f["direction"]), f["range"], f["residual"], f["radius"])
            true_part = truth.gt.parts.index(truth.gt.part(r["opened_part"])) if r.get("opened_part") else None
            state.parts.append(PartModel.load(it, r["part"], fit, r["completion"], true_part))
    say(f"resuming after iteration {k - 1}: {len(state.parts)} parts so far")
    return state


def _pictures(out: Path, truth: Truth, state: LoopState, body: PartModel) -> None:
    """Error maps of every mesh against its true part (evaluation), and the final model with its axes."""
    folders = {p.name: out / f"iter_{r['iteration']}" for r in state.iterations if r.get("result") == "reconstructed"
               for p in state.parts if p.name == r["part"]}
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
    n_true = sum(1 for p in moving if not p.behind)
    found = {p.true_part for p in state.parts if p.true_part is not None}
    parts = []
    for p in state.parts:
        row = {"name": p.name, "true_part": gt.parts[p.true_part].name if p.true_part is not None else None,
               "fitted": p.motion.to_dict(), "completion": p.how}
        if p.true_part is not None:
            j = gt.parts[p.true_part].joint
            row["errors"] = axis_errors(p.motion.origin, p.motion.direction, j.origin_world, j.direction_world, j.type == "revolute",
                                        gt.scale_norm)
            row["type_correct"] = p.motion.type == j.type
            row |= truth.surface_errors(p.true_part, p.completed, p.mesh)
        parts.append(row)
    body_row = {"name": "body", "completion": body.how} | truth.surface_errors(body.true_part, body.completed, body.mesh)
    measured = [r for r in parts if "E_comp_cd" in r] + [body_row]
    segs = [r["segmentation"] for r in state.iterations if r.get("result") == "reconstructed"]
    n_actions = len(state.iterations)
    report = {
        "oracle": oracle,
        "note": "ORACLE: actions, segmentation labels and part surfaces came from ground truth" if oracle else
                "actions, labels and completions came from the networks; ground truth only measured them",
        "object": source.describe(),
        # The imported file, or for a generated object the SDF the run wrote (the generator's seed in "object").
        "object_source": gt.source if gt.source != "generated" else str((out / "object" / "object.sdf").resolve()),
        "object_scale": gt.object_scale,
        "object_pose_world": gt.source_pose_world,
        "A_action": len(found) / n_actions if n_actions else 0.0,
        "n_actions": n_actions,
        "n_parts_true": n_true,
        "n_parts_found": len(found),
        "n_parts_spurious": sum(1 for p in state.parts if p.true_part is None),
        "stop_reason": stop,
        "T_a": loop.selection.T_a,
        **{k: _mean([s[k] for s in segs]) for k in ("mIoU_start", "mIoU_end", "A_seg_start", "A_seg_end")},
        **{k: _mean([r[k] for r in measured if k in r]) for k in ("E_comp_cd", "E_comp_emd", "E_recon_cd", "E_recon_emd", "cd_floor")},
        "E_mo_dir": _mean([r["errors"]["E_mo_dir"] for r in parts if "errors" in r]),
        "E_mo_pos": _mean([r["errors"]["E_mo_pos"] for r in parts if "errors" in r and "E_mo_pos" in r["errors"]]),
        "interior_coverage": truth.interior_coverage([p.mesh for p in state.parts] + [body.mesh]),
        "twin_cd": twin_check["twin_cd"],
        "twin": twin_check,
        "mesher": config.mesher,
        "parts": parts,
        "body": body_row,
        "iterations": state.iterations,
    }
    return report
