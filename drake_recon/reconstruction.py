"""The reconstruction loop's pieces: its typed values (a reconstructed part, the loop's state), the
perception behind one diagram (or the oracle in its place), and the iterations themselves
(``Loop``: select, pull, scan the opened state, segment, complete, mesh, restore, update).
``reconstruct_job`` runs them on an object and reports."""

from __future__ import annotations

import dataclasses as dc
import json
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from drake_recon.config import MODELS_DIR, PAPER
from drake_recon.errors import InputError
from drake_recon.evaluation import Truth
from drake_recon.interact_job import (INNER_SCAN_POINTS, MIN_OPENED, Action, LoopConfig, Outcome, _apply, _drop_near, _jsonable,
                                      believed_open, execute, oracle_actions)
from drake_recon.metrics import axis_errors, mean_iou, n_executed, segmentation_accuracy
from drake_recon.pictures import completion_picture, interactability_picture, segmentation_picture
from perception.action_selection import best_candidate, hot_count, should_stop
from perception.cloud_update import (FITTINGS_REACH, Cloud, door_fittings, labels_the_motion_allows, labels_the_rest_part_holds,
                                     masked_candidates, merge, opened_amount, outline_overlap, part_cloud,
                                     start_labels_the_motion_allows, start_labels_the_panel_holds, update_static)
from perception.completion_net import CompletionNet
from perception.interaction_data import scan_frame
from perception.interaction_net import InteractionNet
from perception.meshing import DEFAULT_MESHER, mesh_cloud, network_mesh
from perception.sampling import farthest_point_indices
from perception.scanning import Scan
from perception.segmentation_data import END_CLASSES, MOVING, START_CLASSES, STATIC, motion_vector, pair_labels
from perception.segmentation_net import SegmentationNet
from perception.systems import perception_diagram, point_cloud
from planning.motion_fit import FittedMotion, MovedPart, disturbed, lifted
from planning.opening import OpeningConfig

# The segmentation must find at least this many moving points in the static cloud (about 8,000) to call it a part:
# the 30 of the network's 4,096 it counted before it labelled every point.
MIN_MOVING_POINTS = 60
# A new part is an earlier one seen again (``repeated_part``) when its joint is the earlier one's, within
# REPEAT_ANGLE_DEG (and, revolute, its axis within REPEAT_AXIS_DISTANCE m of the other's line), and their outlines
# across the motion share REPEAT_OUTLINE_SHARE: distinct drawers of bench_full56-58 shared none, bench_full57's drawer
# pulled twice 0.54.
REPEAT_ANGLE_DEG, REPEAT_AXIS_DISTANCE, REPEAT_OUTLINE_SHARE = 10.0, 0.05, 0.25
# m; the cup held on the part it pulled, so a part cloud this far from the contact is a segmentation that missed it: in
# 68 of bench_full56-59's 69 reconstructed iterations the contact lay within 0.02 of it (median 0.005), and the one
# beyond, 0.078 (bench_full57's table 0, start mIoU 0.71), had missed the half of the drawer the cup held.
CONTACT_OFF_PART = 0.04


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
    opening: OpeningConfig = dc.field(default_factory=OpeningConfig)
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
    fittings: np.ndarray = dc.field(default_factory=lambda: np.zeros((0, 3)))  # a door's inner fittings, in ``completed`` too

    def save(self, out: Path) -> None:
        np.savez_compressed(out / f"{self.name}.npz", partial_points=self.partial.points, partial_normals=self.partial.normals,
                            completed=self.completed, fittings=self.fittings)
        self.mesh.export(out / f"{self.name}.obj")

    @staticmethod
    def load(out: Path, name: str, motion: FittedMotion | None, how: str, true_part: int | None) -> "PartModel":
        d = np.load(out / f"{name}.npz")
        mesh = trimesh.load(out / f"{name}.obj", force="mesh", process=False)
        return PartModel(name, motion, Cloud(d["partial_points"], d["partial_normals"]), d["completed"], how, mesh, true_part,
                         saved_fittings(d))


def saved_fittings(saved) -> np.ndarray:
    """A saved part's inner fittings (``PartModel.save``); none in a part saved before stop 64, which kept them only in
    its completed cloud."""
    return saved["fittings"] if "fittings" in saved else np.zeros((0, 3))


@dc.dataclass
class LoopState:
    """What the loop carries from one iteration to the next (and what ``resume`` reloads)."""

    static: Cloud  # the static cloud C0^k, updated after every reconstructed part
    # Over C0's exterior (``Scan.for_interaction``), the points not yet reconstructed: where the interaction map keeps
    # its values. The interior an opening revealed lies behind a part that is closed again, out of the cup's reach.
    candidates: np.ndarray
    failed: list = dc.field(default_factory=list)  # points of failed pulls
    parts: list = dc.field(default_factory=list)  # PartModel
    iterations: list = dc.field(default_factory=list)  # each iteration's record
    object_q: dict = dc.field(default_factory=dict)  # the simulated object's joints at the end (to resume the world)
    opened_scans: list = dc.field(default_factory=list)  # every C1 (Scan): with C0, the free space that carves the body

    @classmethod
    def at_rest(cls, c0: Scan) -> "LoopState":
        return cls(static=cloud_of(c0), candidates=np.ones(len(c0.for_interaction.points), bool))

    def keep(self, part: PartModel) -> None:
        """A new part, or one seen again (``repeated_part``) in the place of its earlier model."""
        names = [p.name for p in self.parts]
        if part.name in names:
            self.parts[names.index(part.name)] = part
        else:
            self.parts.append(part)


def repeated_part(parts: list[PartModel], fit: FittedMotion, cloud: Cloud) -> int | None:
    """The index of the earlier part that a new one (its rest ``cloud``, its ``fit``) is again, if any: a pull on
    what the mask left of a part opens that part again (bench_full57's table 0 reconstructed a drawer twice)."""
    for k, p in enumerate(parts):
        if p.motion.type != fit.type:
            continue
        e = axis_errors(p.motion.origin, p.motion.direction, fit.origin, fit.direction, fit.type == "revolute", scale_norm=1e-2)
        if e["angle_deg"] > REPEAT_ANGLE_DEG or e.get("E_mo_pos", 0.0) > REPEAT_AXIS_DISTANCE:  # E_mo_pos in m at this scale
            continue
        if outline_overlap(p.partial.points, cloud.points, fit.type, fit.origin, fit.direction) >= REPEAT_OUTLINE_SHARE:
            return k
    return None


def off_part(contact: np.ndarray, part: Cloud) -> tuple[float, str | None]:
    """How far (m) a part's merged cloud lies from where the cup held it, and a warning where that passes CONTACT_OFF_PART."""
    d = float(cKDTree(part.points).query(contact)[0])
    return d, (f"the cup held {d * 1000:.0f} mm from the part's points: its segmentation is suspect" if d > CONTACT_OFF_PART else None)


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

    def complete(self, partial_n: np.ndarray, motion: np.ndarray, normals: np.ndarray | None = None, **_) -> tuple[np.ndarray, str]:
        self._fix("completion_partial_cloud", point_cloud(partial_n, np.zeros_like(partial_n) if normals is None else normals))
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

    def complete(self, partial_n, motion, true_part: int, to_norm, **_) -> tuple[np.ndarray, str]:
        return to_norm(self.truth.surfaces[true_part]), "ORACLE: the part's true surface"


class Loop:
    """The iterations of one run; holds the robot, the perception and the run's folders."""

    def __init__(self, exe, world, gt, truth, perception, c0, T_NS, loop, config, rng, out, say, clock):
        self.exe, self.world, self.gt, self.truth, self.perception = exe, world, gt, truth, perception
        self.c0, self.T_NS, self.loop, self.config, self.rng, self.out, self.say, self.clock = \
            c0, T_NS, loop, config, rng, out, say, clock
        self.moving = {p.name: k for k, p in enumerate(gt.parts) if p.joint is not None}
        self.T_IS = scan_frame(c0.for_interaction.points)  # the interaction network's input in its own scan's box, as it learned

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
            behind = self.moving[why] if self.perception.oracle and self.gt.parts[self.moving[why]].behind else None
            record = self.iterate(state, action, k, behind)
            if self.perception.oracle:
                record["target"] = why  # the part the oracle chose, counted against its tries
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
                outer = self.gt.parts[j].behind
                # A part behind another once the outer one is reconstructed: the action opens the outer part for it.
                if j in done or (outer and self.moving[outer] not in done):
                    continue
                tried = sum(1 for r in state.iterations if r.get("target") == name)
                if tried >= 3:
                    continue
                candidates = oracle_actions(self.c0, self.gt, self.moving[outer] if outer else j, self.rng)
                for p in state.failed:
                    candidates = _drop_near(candidates, Action(np.asarray(p), np.zeros(3), 0.0))
                if candidates:
                    return candidates[0], name
            return None, "ORACLE: every reachable part tried"
        # The map of C0's whole exterior, the mask on its output (the paper's step 9). Masked on its input, the map
        # lost the parts beside a masked one: after one of table seed 1's three drawers, Count(I > T_a) on the other
        # two was under T_c in 6 of 8 draws (76 and 61 in the others); on the whole exterior, 30-94.
        rest = self.c0.for_interaction
        idx = farthest_point_indices(rest.points, PAPER.n_points, self.rng)
        pts, nrm = rest.points[idx], rest.normals[idx]
        I, D = self.perception.interactability(_apply(self.T_IS, pts), nrm)
        I = np.where(state.candidates[idx], I, 0.0)
        failed = [np.asarray(p) for p in state.failed]
        n_hot = hot_count(pts, I, failed, self.loop.selection)
        eye = self.to_norm(self.c0.camera_poses[0][:3, 3])
        if should_stop(n_hot, self.loop.selection, n_executed([r["action"] for r in state.iterations]), len(state.parts)):
            why = f"terminated: Count(I > {self.loop.selection.T_a:.2f}) = {n_hot} < {self.loop.selection.T_c} (candidates left)"
            # The map the loop stopped on, for the report: why no (further) part was tried.
            interactability_picture(self.to_norm(pts), I, None, None, eye, self.out / "final_map.png", f"I{k}, the loop stopped: {why}")
            return None, why
        i = best_candidate(pts, I, failed, self.loop.selection)
        if i is None:
            return None, "no candidate left"
        action = Action(pts[i], D[i] / np.linalg.norm(D[i]), float(I[i]), nrm[i].astype(float))
        iter_dir = self.out / f"iter_{k}"
        iter_dir.mkdir(exist_ok=True)
        interactability_picture(self.to_norm(pts), I, self.to_norm(pts[i]), action.direction, eye,
                                iter_dir / "interactability.png", f"I{k} ({n_hot} points above T_a)")
        np.savez_compressed(iter_dir / "interactability.npz", points=pts, I=I, directions=D)
        return action, f"I = {action.score:.2f}, {n_hot} hot points"

    def iterate(self, state: LoopState, action: Action, k: int, behind: int | None = None) -> dict:
        """One action: pull, fit, scan the opened state, segment, reconstruct the part, restore, update. ORACLE,
        ``behind``: the part behind another (a drawer behind a door) that ``action`` opens the outer part for
        (``open_behind``)."""
        exe, world = self.exe, self.world
        iter_dir = self.out / f"iter_{k}"
        iter_dir.mkdir(exist_ok=True)
        q_before = world.joint_positions(exe.context)
        scans: list[Scan] = []

        def scan_opened(o: Outcome, reference: Scan, start: np.ndarray) -> Scan | None:
            look_in = exe.scanner.config.look_in and lifted(o.fit, start)
            self.say(f"iter {k} | scan | C1 of the opened state" + (", and a view down into the opening the part lifted from"
                                                                    if look_in else ""))
            try:
                scans.append(exe.rescan_object(reference, MovedPart(o.fit, start), look_in=look_in))
            except InputError as e:  # no way to a viewpoint: this action gives no part, the run goes on
                o.entry["scan"] = f"no scan of the opened state: {e}"
                self.say(f"iter {k} | {o.entry['scan']}")
                return None
            if scans[-1].missed_views:
                o.entry["scan_missed"] = scans[-1].missed_views
                self.say(f"iter {k} | scan | {scans[-1].missed_note('C1')}")
            return scans[-1]

        t0 = time.perf_counter()
        self.say(f"iter {k} | manipulation | action at I = {action.score:.2f}")
        if behind is None:
            o = execute(exe, world, action, self.c0, self.say, f"iter {k}", while_open=lambda o: scan_opened(o, self.c0, action.point))
            record = {"iteration": k, "action": o.entry, "timing": o.timing}
        else:
            outer, o = self.open_behind(action, behind, k, scan_opened)
            record = {"iteration": k, "action": o.entry, "timing": o.timing, "opened_for": outer.entry}
        self.clock("manipulation", t0)
        # Evaluation only: which part the pull opened, from the simulator's joints.
        q_open = o.q_open or q_before
        share = {n: (q_open[n] - q_before[n]) / (self.gt.parts[j].joint.upper - self.gt.parts[j].joint.lower) for n, j in self.moving.items()
                 if behind is None or j == behind}
        opened = max(share, key=share.get) if share else None
        record["opened_part"] = opened if opened and share[opened] >= MIN_OPENED else None
        record["opened_fraction"] = share.get(opened, 0.0) if opened else 0.0
        if o.fit is None or not scans:
            state.failed.append(action.point.tolist())
            record["result"] = "failed: " + o.entry.get("scan", o.entry["result"])
            return record
        c1 = scans[0]
        C1 = cloud_of(c1)
        self.truth.add_scan(c1)
        state.opened_scans.append(c1)
        c1.save(iter_dir)
        record["registration_error_mm"] = c1.view_errors_mm.tolist()  # evaluation: each view of C1 against the truth
        S = state.static
        if MovedPart(o.fit, np.asarray(o.entry["point"])).at_rest_in(S.points, C1.points):
            # A lid whose stop lies short of vertical fell shut when the cup let go: C1 shows no opened state to segment.
            return self.no_part(state, o, record, "C1 shows it back at rest: it fell shut when the cup let go", k)

        # Segmentation (loop step 7): every point of the static cloud and of C1, with M (the network votes over draws of 4,096).
        t0 = time.perf_counter()
        self.say(f"iter {k} | segmentation")
        M = self.motion_n(o.fit)
        ids0, int0 = self.truth.labels(S.points)
        part = self.moving[opened] if record["opened_part"] else -1
        t0_labels, t1_labels = pair_labels(S.points, ids0, int0, c1.points, c1.part_ids, c1.interior, part)
        if behind is not None:  # the outer part, held open and reconstructed already, is no interior this opening revealed
            t1_labels[c1.part_ids == self.moving[self.gt.parts[behind].behind]] = STATIC
        L0, L1 = self.perception.segment(self.to_norm(S.points), S.normals, self.to_norm(c1.points), c1.normals, M,
                                         start_labels=t0_labels, end_labels=t1_labels)
        fit = dc.replace(o.fit, range=opened_amount(S, L0, C1, L1, o.fit.type, o.fit.origin, o.fit.direction, o.fit.range))
        L1, n_off = labels_the_motion_allows(S, C1, L1, fit.type, fit.origin, fit.direction, fit.range)
        L0, n_off0 = start_labels_the_motion_allows(S, L0, C1, L1, fit.type, fit.direction)
        L0, n_on0 = start_labels_the_panel_holds(S, L0, C1, L1, fit.type, fit.origin, fit.direction, fit.range)
        L1, n_on = labels_the_rest_part_holds(S, L0, C1, L1, fit.type, fit.origin, fit.direction, fit.range)
        record["segmentation"] = {"mIoU_start": mean_iou(L0, t0_labels, len(START_CLASSES)),
                                  "mIoU_end": mean_iou(L1, t1_labels, len(END_CLASSES)),
                                  "A_seg_start": segmentation_accuracy(L0, t0_labels),
                                  "A_seg_end": segmentation_accuracy(L1, t1_labels),
                                  "end_moving_outside_rest_box": n_off, "start_moving_outside_opened_outline": n_off0,
                                  "start_static_inside_panel_outline": n_on0, "end_static_on_rest_part": n_on}
        if n_off0:
            self.say(f"iter {k} | segmentation | {n_off0} points of the static cloud labelled moving lie outside the outline of the "
                     "drawer C1 shows opened: relabelled static")
        if n_on0:
            self.say(f"iter {k} | segmentation | {n_on0} points of the static cloud labelled static lie on the panel inside its "
                     "outline at rest and opened: relabelled moving")
        if n_off:
            self.say(f"iter {k} | segmentation | {n_off} points of C1 labelled moving lie outside the object at rest once moved back: "
                     "relabelled static or revealed")
        if n_on:
            self.say(f"iter {k} | segmentation | {n_on} points of C1 not labelled moving land on the part at rest once moved back: "
                     "relabelled moving")
        segmentation_picture(self.to_norm(S.points), self.to_norm(c1.points), (L0, L1), (t0_labels, t1_labels),
                             self.to_norm(self.c0.camera_poses[0][:3, 3]), iter_dir / "segmentation.png", f"iteration {k}")
        self.clock("segmentation", t0)
        n_moving = int(np.count_nonzero(L0 == MOVING))
        if n_moving < MIN_MOVING_POINTS:
            return self.no_part(state, o, record, f"the segmentation found {n_moving} moving points in C0 (at least "
                                f"{MIN_MOVING_POINTS}): the part moved but did not stay open", k)

        # The part (loop step 8): P0 plus P1 moved back, completed with M, meshed.
        t0 = time.perf_counter()
        record["range_fitted"], record["range_from_scans"] = o.fit.range, fit.range
        if part >= 0:  # evaluation: the amount C1 truly stood open, rad or m as the joint
            record["range_error"] = abs(fit.range - (c1.joint_positions[opened] - self.gt.parts[part].joint.lower))
        merged = part_cloud(S, L0, C1, L1, fit.type, fit.origin, fit.direction, fit.range)
        record["contact_off_part_m"], warning = off_part(np.asarray(o.entry["contact"]), merged)
        if warning:
            record["warning"] = warning
            self.say(f"iter {k} | segmentation | {warning}")
        motion, again = fit, repeated_part(state.parts, fit, merged)
        if again is None:
            name = f"part_{len(state.parts)}"
        else:  # one part seen twice: both pulls' points, and the fit that saw it open further (the twin's range)
            earlier = state.parts[again]
            name, merged = earlier.name, merge(earlier.partial, merged)
            motion = max(earlier.motion, fit, key=lambda m: m.range)
            record["repeats"] = name
            self.say(f"iter {k} | {name} opened again: the mask had left some of it; its points from both pulls make one part")
        self.say(f"iter {k} | completion | {name} ({motion.type})")
        # The normalised frame only scales and shifts the world's, so the scan normals carry over as they are.
        completed_n, how = self.perception.complete(self.to_norm(merged.points), self.motion_n(motion), normals=merged.normals,
                                                    true_part=part, to_norm=self.to_norm)
        completed = self.to_world(completed_n)
        fittings = np.zeros((0, 3))
        if not self.perception.oracle:  # the oracle's completion is the true surface already
            fittings = door_fittings(S, L0, C1, L1, fit.type, fit.origin, fit.direction, fit.range, merged)
            if len(fittings):
                completed = np.concatenate([completed, fittings])
                completed_n = self.to_norm(completed)
                how = f"{how}; {len(fittings)} measured points of its inner fittings added (up to {FITTINGS_REACH} m behind its front)"
        self.clock("completion", t0)
        t0 = time.perf_counter()
        self.say(f"iter {k} | meshing | {name} ({self.config.mesher})")
        kind = "panel" if motion.type == "revolute" else "part"
        if self.perception.oracle:  # the true surface already
            mesh = mesh_cloud(completed, self.config.mesher, kind=kind)
        else:  # as the body's walls: P0 saw a panel's outer face, P1 moved back its inner one
            mesh, meshing = network_mesh(completed, merged.points, merged.normals, kind, self.T_NS, self.config.mesher,
                                         fittings=fittings)
            how = f"{how}; {meshing}"
        self.clock("meshing", t0)
        model = PartModel(name, motion, merged, completed, how, mesh, part if part >= 0 else None, fittings)
        model.save(iter_dir)
        completion_picture(self.to_norm(merged.points), completed_n, self.to_norm(self.truth.surfaces[part]) if part >= 0 else completed_n,
                           iter_dir / "completion.png", f"{name}: {how}")
        state.keep(model)
        # The update (loop step 9): the part leaves the static cloud, what its opening revealed joins it.
        state.static = update_static(S, L0, C1, L1)
        state.candidates = masked_candidates(state.candidates, self.c0.for_interaction.points, S, L0, merged)
        record |= {"result": "reconstructed", "part": name, "fitted": motion.to_dict(), "completion": how,
                   "n_moving_start": n_moving, "static_points": len(state.static)}
        self.say(f"iter {k} | {name} reconstructed; the static cloud now holds {len(state.static)} points")
        return record

    def no_part(self, state: LoopState, o: Outcome, record: dict, why: str, k: int) -> dict:
        """An action whose part moved along a fitted path but gave no opened state: it swung back or fell shut when let
        go (a bottom-hinged door below its balance angle, a lid short of vertical). Pulling it again would end the same
        way, so the region it swept leaves the map's input, as a reconstructed part's does."""
        point = np.asarray(o.entry["point"])
        state.failed.append(point.tolist())
        state.candidates &= ~disturbed(o.fit, point, self.c0.for_interaction.points)
        record["result"] = f"no part: {why}; the region it swept is left out of the map"
        self.say(f"iter {k} | {record['result']}")
        return record

    def open_behind(self, action: Action, inner: int, k: int, scan_opened) -> tuple[Outcome, Outcome]:
        """ORACLE: the outer part pulled open by ``action`` and let go; a scan with it open (INNER_SCAN_POINTS: a drawer deep
        in its compartment shows few sealable points at 8,192); from that scan the oracle's pull on the ``inner`` part,
        whose opened state ``scan_opened`` scans, registered to the scan with the outer part open; the inner part pushed
        back, then the outer one. The planner models the outer part as far open as the robot measured it. The outcomes
        of the outer part's pull and of the inner part's (a failed one where it got no pull)."""
        exe, part = self.exe, self.gt.parts[inner]
        outer = self.gt.part(part.behind)
        label = f"iter {k} | {part.name} behind {outer.name}"
        inner_o = None

        def hold_open(o: Outcome) -> Scan | None:
            nonlocal inner_o
            with believed_open(exe, outer, o.fit):
                self.say(f"{label} | scan with {outer.name} open")
                try:
                    c0_open = exe.rescan_object(self.c0, MovedPart(o.fit, action.point), INNER_SCAN_POINTS)
                except InputError as e:
                    inner_o = Outcome({"result": f"no scan with {outer.name} open: {e}", "executed": True})
                    return None
                candidates = oracle_actions(c0_open, self.gt, inner, self.rng)
                if not candidates:
                    inner_o = Outcome({"result": f"no candidate action on {part.name} in the scan with {outer.name} open", "executed": True})
                    return c0_open
                a = candidates[0]
                inner_o = execute(exe, self.world, a, c0_open, self.say, label, while_open=lambda oi: scan_opened(oi, c0_open, a.point))
                return c0_open

        outer_o = execute(exe, self.world, action, self.c0, self.say, f"iter {k} | {outer.name}", while_open=hold_open)
        if inner_o is None:  # the outer part did not open: the action counts as the outer pull did (A_action)
            inner_o = Outcome({"result": f"{outer.name} was not opened for it: {outer_o.entry.get('result', '')}",
                               "executed": outer_o.entry.get("executed", False)})
        return outer_o, inner_o

    def static_body(self, state: LoopState) -> PartModel:
        static = state.static
        true_body = self.gt.body_index  # evaluation (and the oracle)
        completed_n, how = self.perception.complete(self.to_norm(static.points), np.zeros(7, np.float32), true_part=true_body,
                                                    to_norm=self.to_norm)
        completed = self.to_world(completed_n)
        if self.perception.oracle:  # the true surface has both faces of each wall already
            mesh = mesh_cloud(completed, self.config.mesher, kind="body")
        else:  # the network blurs a wall's two faces into one sheet
            mesh, meshing = network_mesh(completed, static.points, static.normals, "body", self.T_NS, self.config.mesher,
                                         [self.c0, *state.opened_scans])
            how = f"{how}; {meshing}"
        body = PartModel("body", None, static, completed, how, mesh, true_body)
        (self.out / "body").mkdir(exist_ok=True)
        body.save(self.out / "body")
        completion_picture(self.to_norm(static.points), completed_n, self.to_norm(self.truth.surfaces[body.true_part]),
                           self.out / "body" / "completion.png", f"static body: {how}")
        return body

    def save_iteration(self, state: LoopState, record: dict, k: int) -> None:
        iter_dir = self.out / f"iter_{k}"
        np.savez_compressed(iter_dir / "state.npz", static_points=state.static.points, static_normals=state.static.normals,
                            candidates=state.candidates,
                            failed=np.asarray(state.failed, float).reshape(-1, 3))
        record["object_q"] = state.object_q
        # Written last: an iteration folder without it was cut off and is redone on resume.
        (iter_dir / "iteration.json").write_text(json.dumps(record, indent=1, default=_jsonable) + "\n")


def cloud_of(scan: Scan) -> Cloud:
    return Cloud(scan.points.astype(float), scan.normals.astype(float))
