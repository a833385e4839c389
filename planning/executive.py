"""The executive: runs the robot in the Drake simulation, phase by phase, at 50 Hz.

Approach (base placement, IK, a collision-checked joint path, a straight approach and the
paper's extra press to seal the cup), the compliant pull with the paper's stop rule
(rescan every t = 3 s, stop when consecutive scans differ by less than 1.5e-3 Chamfer),
the informed opening along the fitted motion with the base following (``open_along``;
the base carries no fresh odometry error there, it drives a few centimetres per step
under the arm), hold, push back along the recorded path, release and retreat. Everything it decides
comes from the robot's own state and its head camera; ground truth is never read here.
"""

from __future__ import annotations

import dataclasses as dc
from typing import Callable

import numpy as np
import open3d as o3d
from pydrake.systems.analysis import Simulator
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from drake_recon.config import PAPER
from drake_recon.errors import InputError
from drake_recon.metrics import chamfer
from drake_recon.robot import ARM_JOINTS, BASE_JOINTS, HEAD_JOINTS, READY_ARM, TORSO_JOINT, TUCKED_ARM
from drake_recon.world import World
from perception.cloud_update import open3d_cloud
from perception.sampling import farthest_point_indices
from perception.scanning import Scan, Scanner, View, normals_toward
from planning.control import RobotCommand
from planning.motion_fit import FittedMotion, MovedPart
from planning.opening import OpeningConfig
from planning.scene import JointPath, PlanningScene

TICK = 0.02  # s, the executive's rate (the controller runs at the plant's step)
WINDOW = 10  # ticks over which the cup's motion is measured to steer the pull
GUARD_TICKS = 15  # the force guard acts on the median force over this many ticks
MAX_SHIFT, MAX_YAW_DEG = 0.3, 5.0  # m, deg: far beyond the odometry's 3 cm and 1 degree (several sigma, about the world origin)
ICP_ITERATIONS = 30  # at most, Gauss-Newton steps per correspondence distance (each stops once a step is under 1e-4)
HEAD_TOLERANCE, HEAD_PATIENCE = 0.02, 2.0  # rad, s: a view is taken once the head stands this near its aim, or after this
# Every COARSE_STRIDE-th source point is used while the correspondence distance exceeds COARSE_UNTIL (m): a
# neighbour query's cost grows with its bound, and the coarse stages only bring the cloud within the fine ones' reach.
COARSE_STRIDE, COARSE_UNTIL = 3, 0.015
# A scan's side views onto its front view (C0's and an opened state's). The drive there leaves a side view up to 18 cm
# off (storage seed 12; the yaw's drift times 2-3 m), and from there ICP's 6 cm pairs hold almost none of the right ones:
# it slid off and gave up, the view unregistered (storage seed 12: 184 mm off; refrigerator seed 9: 110 mm off, and 15
# pulls found no door where C0 put it). When under SIDE_MIN_OVERLAP of the view lands within SIDE_OVERLAP_TOLERANCE of
# the front view, it is registered again from SIDE_VIEW_REACH (both 2-4 mm off then). From SIDE_VIEW_REACH every time,
# views that start a few cm off slid instead (microwave seed 0: 43 -> 103 mm). Registered well, 48-73 % of a view
# overlaps (12 objects). In bench_full88 it took over one of storage seed 5's opened states' side views (6.9 -> 4.9 mm).
SIDE_VIEW_REACH = 0.15  # m
SIDE_MIN_OVERLAP, SIDE_OVERLAP_TOLERANCE = 0.2, 0.01  # share of the view's points, m
# m: a voxel's residual against the odometry prior of a localisation. Far above the sensor's 3 mm because a
# view's points are far from independent: at 3 mm a flat cabinet front slid the base 7-17 cm along itself.
PRIOR_RESIDUAL_SIGMA = 0.03
REGISTER_ROUNDS = 2  # an opened state's registrations to C0 run ICP twice, the second from the first's result (more rounds wandered on a fridge)
REGISTER_VOXEL = 0.01  # m: the opened state's views are thinned to this before their registrations
NORMAL_KNN = 20  # neighbours for the registrations' normals
NORMAL_AGREE_DEG = 60.0  # registration pairs facing farther apart are different faces (an inner wall behind an outer one)
# Of a registration's information per source point (yaw scaled to metres at the cloud's radius), the least a direction
# needs to be moved along (``register``'s ``hold_weak``). A fridge view of its hinge-side wall pinned its depth at
# under 5e-5 and slid 11 cm along it; at 5e-4 to 8e-4 it still ended 7 cm off, and 1.5e-3 held a fridge view that
# needed to move (9 -> 20 mm).
WEAK_INFORMATION = 1e-3
# A ``register`` pair on a part carried by M (``MovedPart.carried``) weighs this much of a pair on what did not move:
# the carried part sits where the frame the robot pulled in put it (0.4 to 37 mm off on bench_full65's pulls). Replayed
# on the opened states of refrigerators 0 and 5, refrigerator 0's oracle draw and storage 5's door, the views' mean
# error went (mm) at 1: 8.3 / 6.9 / 41.2 / 8.5; 0.5: 8.6 / 6.5 / 17.9 / 8.4; 0.25: 4.8 / 7.4 / 18.8 / 5.0; 0.1: 26.9 /
# 27.9 / 14.1 / 2.6 (an opened fridge's depth falls back below WEAK_INFORMATION and is held); none: 32.5 / 43.0 / 18.9 / 9.4.
CARRIED_WEIGHT = 0.25
BACK_OFF = 0.8  # m the base backs away from an opened part before it turns or folds the arm
APPROACH_OUT = 0.15  # m; the arm first goes this much farther out along the approach axis
APPROACH_STEP = 0.03  # m; the steps of ``come_in_along`` where one edge from there collides
FOLLOW_NO_FURTHER = "the robot can follow the fitted motion no further"
OUT_OF_REACH = "from where the base truly stands the arm cannot reach the pre-contact pose"
NO_BASE_POSE = "no base pose reaches the approach and the pull"  # planned before anything moves
# A trash can's lid, reached from above, lies at the edge of the arm's reach, and each drive ends with a fresh odometry
# error: trash can seed 9's lid was reached on the third drive, seed 4's on the fourth (0 -> 1 of 1 parts each; with two
# drives both stopped there, and the loop then pulled the body or stopped).
REACH_DRIVES = 4
LIMP_DAMPING = 5.0  # N s/m at the cup of a limp arm: at the impedance's 40 a door settling on its spring still crept on after 4 s
LIMP_HOLD = 500.0  # N/m: a limp arm stays stiff across the part's motion


@dc.dataclass
class PullConfig:
    approach_offset: float = 0.06  # m; pre-contact pose this far off the surface
    approach_speed: float = 0.05  # m/s
    search_depth: float = 0.02  # m pressed further when the first press found no surface
    pull_speed: float = 0.08  # m/s; the impedance target advances along the pull direction at this speed
    lead: float = 0.05  # m; ...but never more than this ahead of the cup: k_along * lead stays under the cup limit
    k_along: float = 500.0
    k_across: float = 40.0
    f_max: float = 60.0  # N; above the cup's holding limit, so a stuck part loses the cup
    follow_gain: float = 0.15  # low-pass gain of the direction toward the measured cup velocity
    min_speed: float = 0.01  # m/s; below this the direction is not updated (stall)
    time_limit: float = 18.0  # s of simulated pulling
    force_guard: float = 0.8  # stop pulling above this share of the cup's holding limit
    restore_speed: float = 0.08  # m/s along the recorded path
    # Base poses tried in order: distance behind the action point and sideways offset (m).
    # Standing to the side lets the pull sweep across the arm's workspace instead of folding it.
    base_distances: tuple = (0.95, 0.8, 1.1, 0.65)
    base_offsets: tuple = (0.0, 0.3, -0.3, 0.5, -0.5)
    check_lengths: tuple = (0.05, 0.1, 0.15, 0.2, 0.3)  # m along the pull that must be reachable from the base

    @property
    def deepest_press(self) -> float:
        """m past the point that ``approach_and_seal`` presses at most."""
        return PAPER.press_depth + self.search_depth

    def pull_checks(self, pull_m: float) -> list[tuple]:
        """The pulls (lengths along them) a base must let the arm alone follow, in order of preference: all of
        ``check_lengths`` first, which leaves the informed opening room (microwave seed 0's door, from a base
        that followed only its first pull, tore the cup at 64 % open instead of 88 %); then the pull of
        ``pull_m`` the arm makes alone, one step past it, since the informed opening drives the base (a low
        fridge door was pressed from no base that followed 30 cm)."""
        first = tuple(length for length in self.check_lengths if length < pull_m + 0.05)
        return [self.check_lengths] + ([first] if first != self.check_lengths else [])


@dc.dataclass
class PullRecord:
    reason: str = ""
    cup_path: list = dc.field(default_factory=list)  # the cup tip in the world, from the robot's own kinematics
    max_force: float = 0.0
    body_path: list = dc.field(default_factory=list)  # the base and torso (believed) at each cup_path sample
    cup_axes: list = dc.field(default_factory=list)  # the cup's axis at each sample: the way back turns the cup as the way out did
    n_rescans: int = 0
    sim_s: float = 0.0

    def trim_end(self, n: int) -> None:
        """Drop the last ``n`` samples (a torn-off cup flying free)."""
        del self.cup_path[-n:], self.body_path[-n:], self.cup_axes[-n:]


class Executive:
    def __init__(self, world: World, scene: PlanningScene, scanner: Scanner, rng: np.random.Generator,
                 config: PullConfig | None = None, scale_norm: float = 1.0, opening: OpeningConfig | None = None):
        self.world, self.scene, self.scanner, self.rng = world, scene, scanner, rng
        self.config = config or PullConfig()
        self.opening = opening or OpeningConfig()
        self.scale_norm = scale_norm  # metres -> normalised units, from the robot's own scan C0
        self.context = world.new_context()
        self.simulator = Simulator(world.diagram, self.context)
        self.simulator.Initialize()
        self.command_port = world.diagram.GetInputPort("robot_command")
        self.n = scene.n
        self.base = [scene.idx[j] for j in BASE_JOINTS]
        self.body = self.base + [scene.idx[TORSO_JOINT]]  # what drives under the arm in a whole-body opening
        # Odometry error: the planar transform from the world the robot believes in to the true one.
        # Rigid, as from wheel odometry that integrates body-frame motion from a wrong start pose: a
        # base driving under a held part keeps one consistent (if shifted) frame. The simulation of the
        # physics uses it; the robot's reasoning never reads it (it only sees its belief).
        self.E = np.eye(4)
        robot = world.scenario.robot
        self.drift_sigma = np.array([robot.localisation_sigma_xy, robot.localisation_sigma_xy,
                                     np.deg2rad(robot.localisation_sigma_yaw_deg)])
        # What the planner assumes of the object's joints: every part closed (each is pushed back
        # before the next move). Never the simulator's joint state.
        self.believed_parts: dict[str, float] = {}
        self.retreat: list[np.ndarray] = []  # the way the last rescan of an opened state left the part (return_to reverses it)
        self.q_ref = self.q().copy()
        self._send(self.q_ref, np.zeros(self.n))

    # --- state and commands (in the robot's believed frame) -------------------------------------
    def _true_q(self) -> np.ndarray:
        return self.world.diagram.GetOutputPort("robot_state").Eval(self.context)[: self.n].copy()

    def q(self) -> np.ndarray:
        q = self._true_q()
        q[self.base] = _moved_base(np.linalg.inv(self.E), q[self.base])
        return q

    def belief_to_true(self) -> np.ndarray:
        """4x4 from the believed world frame to the true one (the base's pose error)."""
        return self.E.copy()

    def cup(self) -> tuple[np.ndarray, np.ndarray]:
        """Cup tip and axis from the robot's joint state (its own kinematics, believed frame)."""
        return self.scene.cup_pose(self.q())

    def _send(self, q_ref, v_ref, **task) -> None:
        """Commands in the believed frame; the robot executes them relative to its true base."""
        q_ref = np.asarray(q_ref, float).copy()
        q_ref[self.base] = _moved_base(self.E, q_ref[self.base])
        if task.get("cup_target") is not None:
            T = self.belief_to_true()
            task["cup_target"] = T[:3, :3] @ task["cup_target"] + T[:3, 3]
            task["pull_dir"] = T[:3, :3] @ task["pull_dir"]
            if task.get("cup_axis") is not None:
                task["cup_axis"] = T[:3, :3] @ task["cup_axis"]
        self.command_port.FixValue(self.context, RobotCommand(q_ref, np.asarray(v_ref, float), **task))

    def _step(self) -> None:
        self.simulator.AdvanceTo(self.context.get_time() + TICK)

    def now(self) -> float:
        return self.context.get_time()

    # --- free motion ----------------------------------------------------------------------
    def run_path(self, jp: JointPath) -> None:
        """Follow a joint path. A base that drives ends up with a fresh localisation error (seeded,
        the scenario's sigma, reached gradually on the way): odometry, not a random walk."""
        q0, q1 = jp.at(0.0)[0], jp.at(jp.duration)[0]
        travel = float(np.linalg.norm(q1[self.base[:2]] - q0[self.base[:2]]) + 0.5 * abs(q1[self.base[2]] - q0[self.base[2]]))
        start_error = end_error = _planar_params(self.E)
        if travel > 0.05:  # a fresh error of the base's own pose where it ends up
            B = _planar(q1[self.base])
            end_error = _planar_params(B @ _planar(self.rng.normal(0.0, 1.0, 3) * self.drift_sigma) @ np.linalg.inv(B))
        t0 = self.now()
        while self.now() - t0 < jp.duration + 0.3:
            q, v = jp.at(self.now() - t0 + TICK)
            blend = min((self.now() - t0) / max(jp.duration, 1e-6), 1.0)
            self.E = _planar(start_error + blend * (end_error - start_error))
            self.q_ref = q
            self._send(q, v)
            self._step()

    def move_to(self, q_goal: np.ndarray, tolerance: float = 0.01, patience: float = 2.0) -> bool:
        """A planned joint move, then holding the goal until the joints settle within ``tolerance``;
        False (and no motion) when no collision-free path was found."""
        self.scene.sync(self.believed_parts, self.q())
        path = self.scene.plan_path(self.q(), q_goal)
        if path is None:
            return False
        self.run_path(path)
        t0 = self.now()
        while np.max(np.abs(self.q() - q_goal)) > tolerance and self.now() - t0 < patience:
            self._send(q_goal, np.zeros(self.n))
            self._step()
        return True

    def drive_to(self, q_goal: np.ndarray, around: np.ndarray, step_deg: float = 20.0) -> bool:
        """``move_to`` a base pose; when the straight drive collides (the goal lies across the object),
        around ``around`` (a point on the object) on the circle through the farther end, the shorter
        way first, facing the object; then in. False when neither way is free."""
        if self.move_to(q_goal):
            return True
        xy = [self.scene.idx[j] for j in BASE_JOINTS[:2]]
        yaw = self.scene.idx[BASE_JOINTS[2]]
        c = np.asarray(around, float)[:2]
        goal = q_goal[xy] - c
        r = max(np.linalg.norm(self.q()[xy] - c), np.linalg.norm(goal))
        a1 = np.arctan2(goal[1], goal[0])
        ccw = (a1 - np.arctan2(*(self.q()[xy] - c)[::-1])) % (2 * np.pi)
        for way in sorted((1.0, -1.0), key=lambda w: ccw if w > 0 else 2 * np.pi - ccw):
            a_now = np.arctan2(*(self.q()[xy] - c)[::-1])  # a failed way may have left the robot part-way round
            sweep = (a1 - a_now) % (2 * np.pi) if way > 0 else -((a_now - a1) % (2 * np.pi))
            ok = True
            for a in np.linspace(a_now, a_now + sweep, max(int(np.ceil(abs(np.degrees(sweep)) / step_deg)), 1) + 1)[1:]:
                q = q_goal.copy()
                q[xy] = c + r * np.array([np.cos(a), np.sin(a)])
                q[yaw] = _unwrap_near(a + np.pi, self.q()[yaw])  # facing the object
                if not self.move_to(q):
                    ok = False
                    break
            if ok and self.move_to(q_goal):
                return True
        return False

    def look_at(self, target: np.ndarray) -> None:
        """Aim the head camera at a world point: pan, then tilt, from the head links' kinematics."""
        q = self.q_ref.copy()
        idx = self.scene.idx
        q[idx["head_pan_joint"]] = q[idx["head_tilt_joint"]] = 0.0
        X_pan = self.scene.frame_pose(q, "head_pan_link")
        rel = X_pan[:3, :3].T @ (np.asarray(target) - X_pan[:3, 3])
        q[idx["head_pan_joint"]] = float(np.clip(np.arctan2(rel[1], rel[0]), -1.5, 1.5))
        X_tilt = self.scene.frame_pose(q, "head_tilt_link")
        rel = X_tilt[:3, :3].T @ (np.asarray(target) - X_tilt[:3, 3])
        q[idx["head_tilt_joint"]] = float(np.clip(np.arctan2(-rel[2], rel[0]), -0.7, 1.4))
        self.q_ref = q

    def settle(self, duration: float) -> None:
        t0 = self.now()
        while self.now() - t0 < duration:
            self._send(self.q_ref, np.zeros(self.n))
            self._step()

    # --- approach -------------------------------------------------------------------------
    def place_and_reach(self, point: np.ndarray, approach: np.ndarray, path_checks: list[list[np.ndarray]],
                        centre: np.ndarray | None = None) -> np.ndarray | None:
        """A robot q with the cup ``approach_offset`` off ``point`` along ``approach`` (the face's outward
        normal; the cup axis is its inverse), standing in front of it, from a base pose from which the arm
        reaches the deepest press and follows the intended pull: the first of ``path_checks`` (point lists, in
        order of preference) that some pose lets it follow; None if no pose works. ``centre``: the scanned
        object's centre, for faces that look up or down."""
        c = self.config
        self.scene.sync(self.believed_parts, self.q())
        d = np.asarray(approach, float)
        dh = self._stand_toward(point, d, centre)
        side = np.array([-dh[1], dh[0], 0.0])
        pre = point + c.approach_offset * d
        seed = self.q()
        idx = self.scene.idx

        def pressing_pose(dist: float, off: float) -> np.ndarray | None:
            base = point + dh * dist + side * off
            yaw = float(np.arctan2(point[1] - base[1], point[0] - base[0]))
            q_seed = seed.copy()
            q_seed[idx["base_x_joint"]], q_seed[idx["base_y_joint"]] = base[0], base[1]
            q_seed[idx["base_theta_joint"]] = _unwrap_near(yaw, seed[idx["base_theta_joint"]])
            for j, v in zip(ARM_JOINTS, READY_ARM):
                q_seed[idx[j]] = v
            box = ((base[0] - 0.1, base[0] + 0.1), (base[1] - 0.1, base[1] + 0.1),
                   (q_seed[idx["base_theta_joint"]] - 0.6, q_seed[idx["base_theta_joint"]] + 0.6))
            q_pre = self.scene.solve_ik(pre, -d, q_seed, base_box=box)
            return q_pre if q_pre is not None and self.can_press(q_pre, point, d) else None

        solved: dict[tuple, np.ndarray | None] = {}  # each base pose is solved once, for every check
        for path_check in path_checks:
            for key in [(dist, off) for dist in c.base_distances for off in c.base_offsets]:
                if key not in solved:
                    solved[key] = pressing_pose(*key)
                if solved[key] is not None and self.scene.follow(solved[key], path_check, -d) is not None:
                    return solved[key]
        return None

    def can_press(self, q: np.ndarray, point: np.ndarray, approach: np.ndarray) -> bool:
        """Whether the arm, from ``q``'s base and torso, reaches the deepest press of ``approach_and_seal``, with
        room for the gripper at the face."""
        return self.scene.reaches_press(q, point, approach, self.config.deepest_press) and self.scene.clears_contact(q, point, approach)

    def reach_action(self, point: np.ndarray, approach: np.ndarray, path_checks: list[list[np.ndarray]], c0: Scan | None) -> str | None:
        """Drive to a base pose for the action, localise against C0 there, and bring the cup to
        its pre-contact pose from where the base truly is; returns why it could not, or None (NO_BASE_POSE: the
        robot has not moved). Where the base ended too far off its plan, the pose is planned again from the
        corrected belief (a short drive, with an error of its own), for up to REACH_DRIVES drives in all."""
        why = NO_BASE_POSE
        for _ in range(REACH_DRIVES):
            q_pre = self.place_and_reach(point, approach, path_checks, None if c0 is None else c0.points.mean(0))
            if q_pre is None:
                return why  # the first time nothing moved; later, the base drove and the arm fell short
            why = self.reach_from(q_pre, point, approach, c0)
            if why != OUT_OF_REACH or c0 is None:
                return why
        return why

    def reach_from(self, q_pre: np.ndarray, point: np.ndarray, approach: np.ndarray, c_ref: Scan | None,
                   fold: bool = True) -> str | None:
        """Drive to ``q_pre``'s base pose (with the arm folded, or as it is in ``q_pre``), localise
        against ``c_ref`` there, and bring the cup to its pre-contact pose for ``point`` from where
        the base truly is; returns why it could not, or None."""
        arm = [self.scene.idx[j] for j in ARM_JOINTS]
        q_drive = q_pre.copy()
        if fold:
            q_drive[arm] = TUCKED_ARM  # drive with the arm folded, then reach
        if not self.drive_to(q_drive, point):
            return "no collision-free drive to the base pose"
        if c_ref is not None:
            self.look_at(point)
            self.settle(0.4)
            self.localise(c_ref)
        d = np.asarray(approach, float)
        pre = point + self.config.approach_offset * d
        seed = self.q()
        seed[arm] = q_pre[arm]  # the planned arm posture, from where the base truly is
        # Where the base stands a few centimetres off the plan, the pose may lie just out of reach at
        # the planner's 4 degrees; a flat face still seals with the cup 10 degrees off its normal.
        q_fixed = self.scene.solve_ik(pre, -d, seed, fix_base=True, q_nominal=seed)
        if q_fixed is None:
            q_fixed = self.scene.solve_ik(pre, -d, seed, fix_base=True, q_nominal=seed, angle_tol_deg=10.0)
        if q_fixed is None or not self.can_press(q_fixed, point, d):
            return OUT_OF_REACH
        # Come in along the approach axis from farther out, so the arm does not sweep over the part.
        q_out = self.scene.solve_ik(pre + APPROACH_OUT * d, -d, q_fixed, fix_base=True, q_nominal=q_fixed)
        if q_out is not None and not self.move_to(q_out):
            return "no collision-free arm path to the approach"
        if not self.move_to(q_fixed) and not self.come_in_along(pre, d, q_fixed):
            return "no collision-free arm path to the pre-contact pose"
        miss = float(np.linalg.norm(self.cup()[0] - pre))
        return None if miss < 0.02 else f"the cup stopped {100 * miss:.0f} cm short of the pre-contact pose"

    def come_in_along(self, pre: np.ndarray, d: np.ndarray, q_pre: np.ndarray) -> bool:
        """Down the approach axis to the pre-contact pose ``q_pre`` in IK steps of APPROACH_STEP, from as far out
        as APPROACH_OUT as a pose is found: one joint-space edge can swing the gripper into the face (trash can
        seed 0's lid: from the folded arm, 1.6 mm deep at 95 % of the edge). False when the steps find no free path."""
        q, on_axis = q_pre, False
        for s in np.arange(APPROACH_OUT, 0.0, -APPROACH_STEP):
            q_s = self.scene.solve_ik(pre + s * d, -d, q, fix_base=True, q_nominal=q)
            if q_s is None:
                if on_axis:
                    return False
                continue
            if not self.move_to(q_s):
                return False
            q, on_axis = q_s, True
        return on_axis and self.move_to(q_pre)

    def _stand_toward(self, point: np.ndarray, approach: np.ndarray, centre: np.ndarray | None) -> np.ndarray:
        """The horizontal direction from ``point`` to where the base stands: out of the face; for a face
        turned up or down (a lid), out from the object's centre through the point (the best pull point of a
        lid lies far from its hinge, so the robot stands on the side it swings toward); else toward the robot."""
        h = np.array([approach[0], approach[1], 0.0])
        if np.linalg.norm(h) > 0.2:
            return h / np.linalg.norm(h)
        if centre is not None:
            h = np.array([point[0] - centre[0], point[1] - centre[1], 0.0])
            if np.linalg.norm(h) > 0.03:
                return h / np.linalg.norm(h)
        q = self.q()
        b = np.array([q[self.scene.idx["base_x_joint"]], q[self.scene.idx["base_y_joint"]], 0.0])
        v = b - np.array([point[0], point[1], 0.0])
        return v / np.linalg.norm(v)

    def approach_and_seal(self, point: np.ndarray, approach: np.ndarray) -> str | None:
        """Straight approach from the pre-contact pose and the paper's extra press of PAPER.press_depth
        past the surface, along -``approach``; then the cup seals if it touches a surface. Returns the
        attached body or None."""
        c = self.config
        d = np.asarray(approach, float)
        self.world.suction.rim_on(self.context, self.world.object_bodies)  # a cup torn off a part may still lie in it
        start, _ = self.cup()
        query_port = self.world.diagram.GetOutputPort("query_object")
        # The press, then (when the cup felt nothing) up to c.search_depth further: the scanned point
        # and the localisation can be off by a few millimetres.
        for depth in (PAPER.press_depth, PAPER.press_depth + c.search_depth):
            goal = point - depth * d
            length = float(np.linalg.norm(goal - start))
            t0 = self.now()
            while self.now() - t0 < length / c.approach_speed + 0.5:
                s = min((self.now() - t0) * c.approach_speed / max(length, 1e-6), 1.0)
                self._send(self.q_ref, np.zeros(self.n), cup_target=start + s * (goal - start), pull_dir=d,
                           k_along=600.0, k_across=600.0, f_max=25.0)
                self._step()
            body = self.world.suction.try_attach(self.context, query_port.Eval(self.context), self.world.object_bodies)
            if body is not None:
                return body
            start, _ = self.cup()
        return None

    # --- pull -----------------------------------------------------------------------------
    def capture(self) -> View:
        """One head-camera view of the object, back-projected from where the robot believes its head is.

        Robot pixels are dropped (self-filtering: the robot knows its own body; here through the
        label image)."""
        view = self.scanner.render(self.context, None, self.rng)
        T = np.linalg.inv(self.belief_to_true())
        return dc.replace(view, points=view.points @ T[:3, :3].T + T[:3, 3], X_WC=T @ view.X_WC)

    def head_cloud(self) -> np.ndarray:
        """A head view in normalised units, 4,096 points, for the stop rule."""
        pts = self.capture().points
        if len(pts) > 4096:
            pts = pts[farthest_point_indices(pts, 4096, self.rng)]
        return pts * self.scale_norm

    # --- scanning and localisation ---------------------------------------------------------
    def drive_to_view(self, eye: np.ndarray, target: np.ndarray) -> bool:
        """Put the head camera near ``eye`` looking at ``target``: base, torso, then head; False when
        no collision-free way there was found."""
        q = self.q_ref.copy()
        idx = self.scene.idx
        for j, v in zip(ARM_JOINTS, TUCKED_ARM):
            q[idx[j]] = v
        yaw = float(np.arctan2(target[1] - eye[1], target[0] - eye[0]))
        q[idx["base_theta_joint"]] = _unwrap_near(yaw, self.q()[idx["base_theta_joint"]])
        q[idx[TORSO_JOINT]] = 0.0
        q[idx["head_pan_joint"]] = q[idx["head_tilt_joint"]] = 0.0
        cam = self.scene.frame_pose(q, "head_camera")
        q[idx["base_x_joint"]] += eye[0] - cam[0, 3]
        q[idx["base_y_joint"]] += eye[1] - cam[1, 3]
        q[idx[TORSO_JOINT]] = float(np.clip(eye[2] - cam[2, 3], 0.0, 0.38))
        if not self.move_to(q):
            return False
        self.look_at(target)
        self.settle(0.6)
        return True

    def settle_head(self) -> None:
        """Hold until the head stands within HEAD_TOLERANCE of its aim (HEAD_PATIENCE at most): the tilt's effort
        limit over its damping holds it to about 0.7 rad/s, and a look 60 degrees down into a bin is still turning
        after the 0.6 s that level views wait (one was taken 24 degrees down)."""
        head = [self.scene.idx[j] for j in HEAD_JOINTS]
        t0 = self.now()
        while np.max(np.abs(self.q()[head] - self.q_ref[head])) > HEAD_TOLERANCE and self.now() - t0 < HEAD_PATIENCE:
            self.settle(TICK)

    def rescan_object(self, c0: Scan, moved: MovedPart | None = None, n_points: int | None = None,
                      look_in: bool = False) -> Scan:
        """A scan of the object's current state taken like C0: from C0's first viewpoint, then the two
        side views (and with ``look_in`` one from above, ``Scanner.look_in_view``), registered to C0 so that
        both scans share a frame. ``moved`` marks the points that may lie on the part just moved
        (``MovedPart.marks``): they differ between the states, and C0's stay out of the registration where they
        stood at rest (with them, an open fridge door turned the scan by degrees); a door's come back carried by M."""
        eye, target = c0.camera_poses[0][:3, 3], (c0.points.min(0) + c0.points.max(0)) / 2
        # The planner's object is closed, but the part just pulled stands open beside the arm: back
        # straight away from it, fold the arm, drive straight out from the object's front to the
        # viewpoint's distance, and only there across (a diagonal drive knocked a wide-open door shut).
        q_back, q_folded = self.backed_off(self.q()), self.backed_off(self.q(), fold=True)
        front = np.array([eye[0] - target[0], eye[1] - target[1], 0.0])
        front /= np.linalg.norm(front)
        q_out = q_folded.copy()
        q_out[self.base[:2]] += (max(np.dot(eye - np.array([*q_folded[self.base[:2]], 0.0]), front), 0.0) * front)[:2]
        self.retreat = [q_back, q_folded, q_out]
        for q in self.retreat:
            self.move_to(q, patience=1.0)
        if not self.drive_to_view(eye, target):
            raise InputError("no collision-free way back to the first viewpoint for the scan of the opened state")
        self.localise(c0, moved)
        return self.scan_object(n_points, look=False, c0=c0, moved=moved, look_in=look_in)

    def backed_off(self, q: np.ndarray, fold: bool = False) -> np.ndarray:
        """``q`` with the base moved BACK_OFF straight away from what the cup faces, the arm folded or as it is."""
        q = q.copy()
        axis = self.scene.cup_pose(q)[1]
        away = -np.array([axis[0], axis[1]])
        if np.linalg.norm(away) < 0.3:  # the cup points down or up: back away along the base's heading
            away = -np.array([np.cos(q[self.base[2]]), np.sin(q[self.base[2]])])
        q[self.base[:2]] += BACK_OFF * away / np.linalg.norm(away)
        if fold:
            q[[self.scene.idx[j] for j in ARM_JOINTS]] = TUCKED_ARM
        return q

    def return_to(self, q_back: np.ndarray, point: np.ndarray, approach: np.ndarray, c_ref: Scan | None) -> str | None:
        """Come back to ``q_back`` (where the cup let go of an opened part) the way ``rescan_object``
        left it, in reverse: out in front, BACK_OFF behind the part with the arm folded, unfold there,
        and drive straight in with the arm as it was, so that the arm never sweeps through the open
        part the planner does not know of. Where that falls short, drive in with the arm folded and reach
        from there, as a first approach does: under a bottom-hinged door let go of, the arm as it was stopped
        15-20 cm short (benchmarks/HISTORY.md, stop 59)."""
        for q in self.retreat[::-1]:
            if not self.move_to(q):
                return "no way back behind the part"
        why = self.reach_from(q_back, point, approach, c_ref, fold=False)
        if why is not None:
            why = self.reach_from(q_back, point, approach, c_ref)
        return why

    def _comparable(self, points: np.ndarray, normals: np.ndarray | None, c0: Scan,
                    moved: MovedPart | None) -> np.ndarray:
        """Of a view or scan taken after a part moved, the points C0 has a counterpart for: neither on
        the moved part (``moved``) nor revealed by it (hidden at rest, judged with the points' normals if given).
        A drawer behind an open door, 3 cm behind the front C0 saw, pulled the scan 6 to 11 cm toward
        it; a fridge's inner side walls drew the opened views 9-23 cm off."""
        if moved is None:
            return points
        keep = moved.off_part(points)
        keep[keep] = ~self.scanner.hidden_at_rest(points[keep], c0, None if normals is None else normals[keep])
        return points[keep]

    def scan_object(self, n_points: int | None = None, look: bool = True, c0: Scan | None = None,
                    moved: MovedPart | None = None, look_in: bool = False) -> Scan:
        """The paper's three-view scan with the head camera: from where the robot stands, then
        from the two front sides of the box it estimates; later views are registered to the first. In a
        scan of an opened state (``c0`` given, ``moved`` marking where the part moved) the views are
        then brought into C0's frame (``registered_to``); ``look_in`` adds the view down into C0's box. A viewpoint
        with no collision-free way to it is left out and named in the scan's ``missed_views``."""
        if look:
            self.look_at(self.world.X_WO[:3, 3] + np.array([0.0, 0.0, 0.6]))
            self.settle(0.6)
        first_look = self.capture()
        if len(first_look.points) < 200:
            raise InputError("empty scan: the head camera sees no object from where the robot stands")
        center = (first_look.points.min(0) + first_look.points.max(0)) / 2
        front = first_look
        # A scan of an opened state stands where C0's front view stood, and takes no nearer one.
        X_near = self.scanner.nearer_front_view(first_look.points, first_look.X_WC) if c0 is None else None
        if X_near is not None and self.drive_to_view(X_near[:3, 3], center):
            near = self.capture()  # seen through the odometry's drift (C0's views 23 mm off on a microwave): localised on the look
            front = _moved_view(near, self.correct_belief(near.points, first_look.points))
        side, missed = [], []
        for k, X in enumerate(self.scanner.side_views(first_look.points, first_look.X_WC)):  # as without the nearer view (``fused_rest_scan``)
            if self.drive_to_view(X[:3, 3], center):  # fuse the views the robot could take
                side.append(self.capture())
            else:
                missed.append(f"side view {k + 1}")
        side = [_moved_view(v, register_side_view(v.points, front.points)) for v in side]
        if c0 is None:
            scan = self.scanner.fused_rest_scan(self.context, first_look, front, side, self.rng, n_points)
        else:
            views = self.registered_to(c0, moved, [front, *side])
            if look_in and self.drive_to_view(*self.scanner.look_in_view(c0.points, c0.camera_poses[0])):
                self.settle_head()
                views.append(self.looked_in(self.capture(), views, c0, moved))
            elif look_in:
                missed.append("the view down into the opening")
            scan = self.scanner.fuse(self.context, views, self.rng, n_points)
        scan.missed_views = missed
        return scan

    def registered_to(self, c0: Scan, moved: MovedPart | None, views: list[View]) -> list[View]:
        """The views of an opened state (the first, then the side views registered to it), each brought into
        C0's frame. First all together, on the points C0 has a counterpart for (``_comparable``), held by the
        odometry prior: the side views start up to 14 cm off (two degrees of yaw, 4 m from a fridge), beyond
        ICP's reach on the little they share with C0. Then one by one, each held where the points leave it free
        (``hold_weak``): a side view sees the body's side walls, which did not move, and goes to C0 on its own
        (pairs facing apart dropped: an inner wall seen through the opening lies a wall's thickness behind the
        outer face C0 saw, facing the other way), with a door or lid C0 saw carried by M (``MovedPart.carried``,
        weighed CARRIED_WEIGHT), whose free edge is the one face of an opened fridge that pins the depth its side
        walls leave free (bench_full64's two fridges' views ended 31-52 mm off along it). The first view looks into the
        opening and shares little with C0, so it goes to C0 plus the side views, which saw the same open part
        and interior. Before the prior and the hold, on one pull each of an oven, two dishwashers, a microwave,
        two fridges and a table, the two steps left the views 3.6 mm off on average (largest 16), against 32
        (77) all together only and 38 (137) one by one only. With both, the recorded views of 11 pulls (3 of
        them oracle draws) ended 16.1 mm off on average, the eight network pulls' 5.1 (18.3 and 8.2 unheld)."""
        thin, thin_normals = zip(*map(_thinned, views))
        together = self._comparable(np.concatenate(thin), np.concatenate(thin_normals), c0, moved)
        # With the odometry prior of the first view's base (the camera stands a hand's width from it): with the door
        # and the interior left out, a fridge leaves little but side walls, and along them the views slid 10 cm.
        T0 = _rounds(lambda T: register(_apply(T, together), _unmoved(c0.points, moved),
                                        prior_sigma=self.drift_sigma, pivot=views[0].X_WC[:2, 3]))
        with_normals = [(_apply(T0, p), n @ T0[:3, :3].T) for p, n in zip(thin, thin_normals)]
        target, target_normals = _unmoved(c0.points, moved), _unmoved(c0.normals, moved, c0.points)
        carried = None if moved is None else moved.carried(c0.points, c0.normals)
        Ts, placed = [], []
        for p, n in with_normals[1:]:
            # The moved part left out where C0 has no counterpart for it (a drawer's open box)
            keep = np.ones(len(p), bool) if moved is None or carried is not None else moved.off_part(p)
            source, source_normals = p[keep], n[keep]
            T = _rounds(lambda T: register(_apply(T, source), target, source_normals=source_normals @ T[:3, :3].T,
                                           target_normals=target_normals, hold_weak=True, carried=carried))
            Ts.append(T @ T0)
            placed.append((_apply(T, p), n @ T[:3, :3].T))  # the whole view: its open part is the first view's too
        p, n = with_normals[0]
        target = np.concatenate([target, *(q for q, _ in placed)])
        target_normals = np.concatenate([target_normals, *(qn for _, qn in placed)])
        T = _rounds(lambda T: register(_apply(T, p), target, source_normals=n @ T[:3, :3].T, target_normals=target_normals,
                                       hold_weak=True, carried=carried))
        return [_moved_view(view, T_view) for view, T_view in zip(views, [T @ T0, *Ts])]

    def looked_in(self, view: View, placed: list[View], c0: Scan, moved: MovedPart | None) -> View:
        """A look-in view brought into C0's frame: onto what C0 saw and the ``placed`` views of the same opened state,
        which saw its open part and the upper inside too. Of C0 alone it sees little but the moved lid and the
        hidden inside: registered to C0 alone, as a side view is, a trash can's ended 10.3 mm off, this way 2.4 mm."""
        thin, normals = _thinned(view)
        others, others_normals = zip(*map(_thinned, placed))
        target = np.concatenate([_unmoved(c0.points, moved), *others])
        target_normals = np.concatenate([_unmoved(c0.normals, moved, c0.points), *others_normals])
        T = _rounds(lambda T: register(_apply(T, thin), target, source_normals=normals @ T[:3, :3].T, target_normals=target_normals,
                                       prior_sigma=self.drift_sigma, pivot=self.q()[self.base],
                                       carried=None if moved is None else moved.carried(c0.points, c0.normals)))
        return _moved_view(view, T)

    def localise(self, c0: Scan, moved: MovedPart | None = None) -> None:
        """Register a head view to C0 (leaving out what ``moved`` marks) and correct the base belief."""
        view = self.capture()
        # The hidden test without normals: a cabinet's inner side wall seen through its open door, 2 cm inside the
        # outer face, then stays in, and its length holds the yaw (left out, storage seed 10 nested ended 0.8
        # degrees off, not 0.4, and missed its inner drawer); a fridge's 4-6 cm wall was left 1 degree off either way.
        self.correct_belief(self._comparable(view.points, None, c0, moved), _unmoved(c0.points, moved))

    def correct_belief(self, seen: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Register points seen from here (believed frame) to ``reference`` (the frame the robot keeps), correct
        the base belief by it, and return it (4x4, believed frame -> reference frame)."""
        T = register(seen, reference, prior_sigma=self.drift_sigma, pivot=self.q()[self.base])
        self.E = self.E @ np.linalg.inv(T)
        self.q_ref[self.base] = _moved_base(T, self.q_ref[self.base])
        return T

    def pull(self, pull_dir: np.ndarray, max_travel: float = np.inf, normal: np.ndarray | None = None) -> PullRecord:
        """The compliant pull with the paper's stop rule; it also ends once the cup travelled ``max_travel``.
        The cup's axis stays against the sealed face (``normal``, from the scan, where it lies within the
        cone of the axis the cup sealed with; that axis otherwise), turned as the pull's direction turns with
        the part: the paper's approach seals the cup along the pull, up to the cone's 22.5 degrees off the
        face, and a gripper held there leans on a part that turns under it."""
        c = self.config
        d = np.asarray(pull_dir, float) / np.linalg.norm(pull_dir)
        d0 = d.copy()
        ref, sealed = self.cup()
        face = sealed
        if normal is not None:  # scan normals face the camera
            n = -np.asarray(normal, float) / np.linalg.norm(normal)
            # A normal further off the sealed axis than the cone is the scan's noise by an edge or a handle: turning
            # the cup that far at once tore it off (a network's pick on a dishwasher door, 29 degrees: 54 N at once).
            if np.dot(n, sealed) >= np.cos(np.deg2rad(PAPER.cone_half_angle_deg)):
                face = n
        rec = PullRecord()
        last_cloud = self.head_cloud()
        t0 = self.now()
        next_scan = t0 + PAPER.rescan_period_s
        recent: list[float] = []
        while True:
            p = self.record(rec)
            if len(rec.cup_path) > WINDOW:
                # The motion itself steers the pull (DESIGN.md section 8), from the displacement over a
                # short window and only while the part moves forward: a stalled or recoiling part must
                # not turn the direction around.
                disp = p - np.asarray(rec.cup_path[-WINDOW - 1])
                speed = float(np.linalg.norm(disp)) / (WINDOW * TICK)
                if speed > c.min_speed and np.dot(disp, d) > 0:
                    d = d + c.follow_gain * (disp / np.linalg.norm(disp) - d)
                    d /= np.linalg.norm(d)
            # Advance the reference along d, relax it across d toward the cup, cap its lead.
            ref = ref + c.pull_speed * TICK * d
            off = p - ref
            ref = ref + 0.2 * (off - np.dot(off, d) * d)
            ref = ref - max(np.dot(ref - p, d) - c.lead, 0.0) * d
            cup_axis = Rotation.align_vectors(d[None], d0[None])[0].apply(face)
            self._send(self.q_ref, np.zeros(self.n), cup_target=ref, pull_dir=d, cup_axis=cup_axis, k_along=c.k_along,
                       k_across=c.k_across, f_max=c.f_max)
            self._step()
            rec.reason = self._force_stop(rec, recent)
            if rec.reason:
                break
            if self.now() >= next_scan:
                cloud = self.head_cloud()
                rec.n_rescans += 1
                next_scan += PAPER.rescan_period_s
                if chamfer(cloud, last_cloud) < PAPER.stop_chamfer:
                    rec.reason = "stopped moving (consecutive scans agree)"
                    break
                last_cloud = cloud
            if self.now() - t0 > c.time_limit:
                rec.reason = "time limit"
                break
            if np.linalg.norm(p - np.asarray(rec.cup_path[0])) > max_travel:
                rec.reason = f"travelled {max_travel:.2f} m: enough to fit the motion"
                break
        rec.sim_s = self.now() - t0
        return rec

    def push_back(self, rec: PullRecord, overshoot: float = 0.015, ease_s: float = 0.5) -> None:
        """Drive the cup back along the recorded path, the base and torso back along theirs, then the
        cup a little past its start to seat the part, and back to its start for ``ease_s`` before it
        lets go: a drawer pressed into its stop and let go at once sprang 1 cm back out (no joint friction)."""
        c = self.config
        path, body, axes = (np.asarray(x)[::-1] for x in (rec.cup_path, rec.body_path, rec.cup_axes))
        start = path[-1]
        end_dir = path[-1] - path[max(len(path) - 5, 0)]
        if np.linalg.norm(end_dir) > 1e-6:
            path = np.vstack([path, path[-1] + overshoot * end_dir / np.linalg.norm(end_dir)])
            body, axes = np.vstack([body, body[-1]]), np.vstack([axes, axes[-1]])
        s = _arc_length(path)

        def push_toward(q_ref: np.ndarray, target: np.ndarray, axis: np.ndarray) -> None:
            self._send(q_ref, np.zeros(self.n), cup_target=target, pull_dir=np.array([1.0, 0, 0]), cup_axis=axis,
                       k_along=700.0, k_across=700.0, f_max=35.0)
            self._step()

        t0 = self.now()
        while True:
            along = min((self.now() - t0) * c.restore_speed, s[-1])
            q_ref = self.q_ref.copy()
            q_ref[self.body] = _along(s, body, along)
            # The cup turns back as it turned on the way out: a cup held at one angle meets a door turning
            # under it with its gripper (a fridge door stuck 12 degrees short, 63 N on the cup).
            push_toward(q_ref, _along(s, path, along), _along(s, axes, along))
            if (self.now() - t0) * c.restore_speed > s[-1] + 0.05:
                break
        t1 = self.now()
        while self.now() - t1 < ease_s:
            push_toward(q_ref, start, axes[-1])
        self.q_ref = q_ref

    def record(self, rec: PullRecord) -> np.ndarray:
        """Append the cup tip and the base/torso (the robot's own kinematics) to ``rec``; the cup tip."""
        q = self.q()
        p, axis = self.scene.cup_pose(q)
        rec.cup_path.append(p.tolist())
        rec.body_path.append(q[self.body].tolist())
        rec.cup_axes.append(axis.tolist())
        return p

    def _force_stop(self, rec: PullRecord, recent: list[float]) -> str:
        """Why the pull must stop on the cup's force ("" when it need not): above the cup's holding
        limit the cup is torn off; a steady force above the guard means the part or the arm resists."""
        suction = self.world.suction
        force = suction.holding_force(self.context)
        rec.max_force = max(rec.max_force, force)
        if force > suction.config.max_force:
            suction.release(self.context)
            return f"suction lost at {force:.0f} N"
        recent.append(force)
        steady = float(np.median(recent[-GUARD_TICKS:]))  # transients at the start of a motion do not count
        if len(recent) >= GUARD_TICKS and steady > self.config.force_guard * suction.config.max_force:
            return f"force guard at {steady:.0f} N"  # stop, still holding
        return ""

    # --- informed opening (issue 8) ---------------------------------------------------------
    def plan_opening(self, points: np.ndarray, tangents: np.ndarray, cup_axis: np.ndarray | None = None) -> list[np.ndarray]:
        """Whole-body IK along the opening's cup waypoints, each warm-started from the last, the base
        free to drive a little per step, the cup axis against the tangent (or ``cup_axis``): the
        reachable prefix of the path, as robot q's."""
        c = self.opening
        arm = [self.scene.idx[j] for j in ARM_JOINTS]
        q_prev, plan = self.q(), []
        posture = q_prev[arm]  # the arm keeps the posture it pulled with; the base carries it along the path
        for p, t in zip(points, tangents):
            x, y, th = q_prev[self.base]
            box = ((x - c.base_step, x + c.base_step), (y - c.base_step, y + c.base_step), (th - c.base_yaw_step, th + c.base_yaw_step))
            nominal = q_prev.copy()
            nominal[arm] = posture
            q = None
            for tol in (5.0, PAPER.cone_half_angle_deg):
                q = self.scene.solve_ik(p, -t if cup_axis is None else cup_axis, q_prev, base_box=box, angle_tol_deg=tol,
                                        min_distance=0.0, q_nominal=nominal)
                if q is not None:
                    break
            if q is None or np.max(np.abs(q[arm] - q_prev[arm])) > 0.6:
                break
            plan.append(q)
            q_prev = q
        return plan

    def open_along(self, points: np.ndarray, tangents: np.ndarray, rec: PullRecord, cup_axis: np.ndarray | None = None) -> str:
        """Open the held part further along the planned waypoints: the cup tracks them compliantly a
        little ahead of its own progress while the base and torso follow the whole-body plan at that
        progress; appends to ``rec`` and returns why it stopped ("" at the end of the waypoints)."""
        plan = self.plan_opening(points, tangents, cup_axis)
        if not plan:
            return FOLLOW_NO_FURTHER
        why = self._track(points[:len(plan)], tangents[:len(plan)], plan, rec, cup_axis)
        return FOLLOW_NO_FURTHER if not why and len(plan) < len(points) else why

    def hold_still(self, duration: float, cup_axis: np.ndarray | None = None) -> None:
        """Hold the cup where it is (the part it holds comes to rest)."""
        p, axis = self.cup()
        t0 = self.now()
        while self.now() - t0 < duration:
            self._send(self.q_ref, np.zeros(self.n), cup_target=p, pull_dir=-axis, cup_axis=cup_axis, k_along=self.config.k_along,
                       k_across=self.config.k_along, f_max=self.config.f_max)
            self._step()

    def yield_to_part(self, duration: float, rec: PullRecord, fit: FittedMotion) -> None:
        """Keep the seal and let the arm go limp (gravity-compensated, damped) along the part's fitted
        motion for ``duration``, stiff across it: the held part's own weight carries the cup on along its
        path, which goes on being recorded. The arm's reach binds a cup held against the face; a point cup
        that may tilt on it goes further. Limp every way, the gripper drifted 20 cm along a door's hinge."""
        a = fit.direction / np.linalg.norm(fit.direction)
        start = self.cup()[0]
        t0 = self.now()
        while self.now() - t0 < duration:
            p, axis = self.cup()
            self.record(rec)
            along = np.dot(p - start, a) * a
            if fit.type == "revolute":  # free in the plane the part turns in; the cup axis kept in it
                target, k, axis = p - along, dict(k_along=LIMP_HOLD, k_across=0.0), axis - np.dot(axis, a) * a
            else:  # free along the line
                target, k = start + along, dict(k_along=0.0, k_across=LIMP_HOLD)
            self._send(self.q_ref, np.zeros(self.n), cup_target=target, pull_dir=a, cup_axis=axis / np.linalg.norm(axis),
                       d_task=LIMP_DAMPING, f_max=self.config.f_max, **k)
            self._step()

    def _track(self, points: np.ndarray, tangents: np.ndarray, plan: list, rec: PullRecord, cup_axis: np.ndarray | None) -> str:
        """Track planned waypoints (``plan`` holds a whole-body q for each); why it stopped, "" at their end."""
        c = self.opening
        path = np.vstack([self.cup()[0], points])
        dirs = np.vstack([tangents[:1], tangents])
        body = np.vstack([self.q()[self.body], np.asarray(plan)[:, self.body]])
        axes = np.vstack([self.cup()[1]] + [self.scene.cup_pose(q)[1] for q in plan])
        s = _arc_length(path)
        progress = ref_s = best = 0.0
        t0 = t_best = self.now()
        recent: list[float] = []
        while True:
            p = self.record(rec)
            near = np.flatnonzero((s >= progress - 0.02) & (s <= progress + 0.15))
            k = near[np.argmin(np.linalg.norm(path[near] - p, axis=1))]
            if k + 1 < len(s):  # the cup's progress: its projection on the nearest segment
                seg = path[k + 1] - path[k]
                progress = max(progress, s[k] + float(np.clip(np.dot(p - path[k], seg) / np.dot(seg, seg), 0, 1)) * (s[k + 1] - s[k]))
            else:
                progress = s[-1]
            ref_s = min(ref_s + c.speed * TICK, progress + c.lead, s[-1])
            d = _along(s, dirs, ref_s)
            q_ref = self.q_ref.copy()
            q_ref[self.body] = _along(s, body, progress)
            self._send(q_ref, np.zeros(self.n), cup_target=_along(s, path, ref_s), pull_dir=d / np.linalg.norm(d),
                       cup_axis=_along(s, axes, ref_s) if cup_axis is None else cup_axis, k_along=self.config.k_along,
                       k_across=self.config.k_across, f_max=self.config.f_max)
            self._step()
            self.q_ref = q_ref
            why = self._force_stop(rec, recent)
            if why:
                return why
            if progress > best + c.stall_m:
                best, t_best = progress, self.now()
            elif self.now() - t_best > c.stall_s:
                # Within the lead of the chunk's end the cup has come as near as compliance at the arm's limits
                # lets it: the chunk counts as done and the next is planned from there (a trash can's lid held
                # at 51 degrees, 1.5 cm short, fell shut when let go; planned on, it went past vertical and stayed).
                return "" if progress >= s[-1] - c.lead else f"the part stopped moving {progress:.2f} m along the planned opening"
            if progress >= s[-1] - 0.01:
                return ""
            if self.now() - t0 > c.time_limit:
                return "time limit of the informed opening"

    def release_and_retreat(self) -> None:
        self.world.suction.release(self.context)
        p, axis = self.cup()
        t0 = self.now()
        while self.now() - t0 < 1.5:
            target = p - axis * min((self.now() - t0) * 0.1, 0.1)
            self._send(self.q_ref, np.zeros(self.n), cup_target=target, pull_dir=np.array([1.0, 0, 0]), cup_axis=axis,
                       k_along=600.0, k_across=600.0)
            self._step()
        self.world.suction.rim_on(self.context, self.world.object_bodies)
        self.q_ref = self.q()
        self.settle(0.2)


def register(source: np.ndarray, target: np.ndarray, max_distance: float = 0.06, source_normals: np.ndarray | None = None,
             target_normals: np.ndarray | None = None, prior_sigma: np.ndarray | None = None,
             pivot: np.ndarray | None = None, hold_weak: bool = False,
             carried: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Point-to-plane ICP of ``source`` onto ``target`` in the base's three degrees of freedom (x, y, yaw):
    4x4. Hand-written because Open3D's ICP solves for all six: on a view of one fridge door its fine stages
    tilted the cloud by a degree, and that tilt times the door's height came back as 3 to 10 cm of slide once
    cut to planar. Gauss-Newton with a Huber weight, the correspondence distance shrinking from
    ``max_distance``. With both clouds' normals (oriented toward their cameras), pairs facing more than
    NORMAL_AGREE_DEG apart are dropped. A result beyond what odometry can be off (MAX_SHIFT, MAX_YAW_DEG) is
    ICP sliding along a box's faces, and the identity is returned instead (an opened microwave's scan came
    back turned by 25 degrees). ``prior_sigma`` (x, y, yaw of the base standing at ``pivot``): the
    odometry's spread as a Gaussian prior on the correction (against residuals of PRIOR_RESIDUAL_SIGMA), so a
    direction the clouds leave free (along a flat front) stays where odometry put it. Without a prior, ``hold_weak``
    keeps such a direction where it started instead: each step is cut to the eigen-directions of the information
    matrix that carry at least WEAK_INFORMATION per point (Zhang, Kaess and Singh's degeneracy-aware solution
    remapping, ICRA 2016); along the others a few mismatched pairs are all that moves the cloud. ``carried``
    (points, normals): more target, on a part that moved, its pairs weighed CARRIED_WEIGHT."""
    src_cloud = open3d_cloud(source)
    if source_normals is not None:
        src_cloud.normals = o3d.utility.Vector3dVector(np.asarray(source_normals, float))
    src_cloud = src_cloud.voxel_down_sample(0.005)
    src, src_n = np.asarray(src_cloud.points), _unit(np.asarray(src_cloud.normals))
    points, normals, facing = _reference(target, target_normals)
    weights = np.ones(len(points))
    if carried is not None:
        more_points, more_normals, more_facing = _reference(*carried)
        points, normals = np.concatenate([points, more_points]), np.concatenate([normals, more_normals])
        facing = None if facing is None else np.concatenate([facing, more_facing])
        weights = np.concatenate([weights, np.full(len(more_points), CARRIED_WEIGHT)])
    use_normals = facing is not None and source_normals is not None
    tree = cKDTree(points)
    centre = src.mean(0)  # turning about the cloud's own centre keeps the yaw and the shift apart
    metres = np.array([1.0, 1.0, np.sqrt(np.mean(np.sum((src[:, :2] - centre[:2]) ** 2, axis=1)))])  # yaw to metres at the radius
    x = np.zeros(3)
    prior = np.zeros((3, 3)) if prior_sigma is None else _prior_information(prior_sigma, centre[:2] - pivot[:2]) * PRIOR_RESIDUAL_SIGMA**2
    for dist in (max_distance, max_distance / 3, max_distance / 6, max_distance / 12):  # stopped at a third, side views came out a degree off
        stride = COARSE_STRIDE if dist > COARSE_UNTIL else 1
        used, used_n = src[::stride], src_n[::stride]
        for _ in range(ICP_ITERATIONS):
            p = _turned(used - centre, x)
            d, j = tree.query(p + centre, distance_upper_bound=dist)
            ok = np.isfinite(d)
            if use_normals:
                ok[ok] = np.einsum("ij,ij->i", _turned(used_n[ok], np.array([0.0, 0.0, x[2]])), facing[j[ok]]) > np.cos(np.deg2rad(NORMAL_AGREE_DEG))
            if ok.sum() < 10:
                return np.eye(4)
            p, n = p[ok], normals[j[ok]]
            r = np.sum((p + centre - points[j[ok]]) * n, axis=1)
            J = np.column_stack([n[:, 0], n[:, 1], (p[:, 0] - x[0]) * n[:, 1] - (p[:, 1] - x[1]) * n[:, 0]])
            w = weights[j[ok]] * stride / np.maximum(np.abs(r) / (dist / 3), 1.0)  # each used point stands for ``stride``, against the prior
            H = J.T @ (J * w[:, None])
            step = -np.linalg.solve(H + prior + 1e-9 * np.eye(3), J.T @ (w * r) + prior @ x)
            if hold_weak:
                information, directions = np.linalg.eigh(H / np.outer(metres, metres) / len(src))
                kept = directions[:, information >= WEAK_INFORMATION]
                step = kept @ kept.T @ (step * metres) / metres
            x += step
            if np.linalg.norm(step) < 1e-4:
                break
    T = _planar(np.array([0.0, 0.0, x[2]]))
    T[:2, 3] = centre[:2] - T[:2, :2] @ centre[:2] + x[:2]
    if np.linalg.norm(T[:2, 3]) > MAX_SHIFT or abs(np.degrees(x[2])) > MAX_YAW_DEG:
        return np.eye(4)
    return T


def register_side_view(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """A scan's side view (``source``) onto its front view: ``register``, again from SIDE_VIEW_REACH where the first
    left under SIDE_MIN_OVERLAP of the view on the front view (it started too far off for ICP's pairs)."""
    tree = cKDTree(target)

    def overlap(T: np.ndarray) -> float:
        return float(np.mean(np.isfinite(tree.query(_apply(T, source[::10]), distance_upper_bound=SIDE_OVERLAP_TOLERANCE)[0])))

    T = register(source, target)
    return T if overlap(T) >= SIDE_MIN_OVERLAP else register(source, target, max_distance=SIDE_VIEW_REACH)


def _reference(points: np.ndarray, normals: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A registration's target on a 5 mm grid: its points, their fitted normals, and the oriented ones if given."""
    cloud = open3d_cloud(points)
    if normals is not None:
        cloud.normals = o3d.utility.Vector3dVector(np.asarray(normals, float))
    cloud = cloud.voxel_down_sample(0.005)
    # The oriented normals (averaged per voxel); the fitted ones below have no side.
    facing = _unit(np.asarray(cloud.normals)) if normals is not None else None
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(NORMAL_KNN))
    return np.asarray(cloud.points), np.asarray(cloud.normals), facing


def _prior_information(sigma: np.ndarray, d: np.ndarray) -> np.ndarray:
    """The information matrix of a base pose prior (sigma: x, y, yaw) in ``register``'s parameters, which turn
    about the cloud's centre lying ``d`` from the base: the centre's shift is the base's plus yaw times d turned."""
    A = np.array([[1.0, 0.0, -d[1]], [0.0, 1.0, d[0]], [0.0, 0.0, 1.0]])  # register's x = A (base's x, y, yaw)
    A_inv = np.linalg.inv(A)
    return A_inv.T @ np.diag(1.0 / np.asarray(sigma, float) ** 2) @ A_inv


def _thinned(view: View) -> tuple[np.ndarray, np.ndarray]:
    """A view thinned to REGISTER_VOXEL, with normals toward its camera, for the registrations of an opened state
    (a view's 40,000 to 140,000 points took half a minute a scan)."""
    points = np.asarray(open3d_cloud(view.points).voxel_down_sample(REGISTER_VOXEL).points)
    return points, normals_toward(points, view.X_WC[:3, 3], NORMAL_KNN)


def _rounds(step_of: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """ICP restarted from its own result (from a start several cm off it stops short; restarting goes on)."""
    T = np.eye(4)
    for _ in range(REGISTER_ROUNDS):
        step = step_of(T)
        T = step @ T
        if np.linalg.norm(step[:2, 3]) < 1e-3 and abs(np.arctan2(step[1, 0], step[0, 0])) < 1e-3:
            break
    return T


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12) if len(v) else v


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def _moved_view(view: View, T: np.ndarray) -> View:
    return dc.replace(view, points=_apply(T, view.points), X_WC=T @ view.X_WC)


def _turned(p: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Points ``p`` turned by yaw x[2] about the origin, then shifted by (x[0], x[1])."""
    c, s = np.cos(x[2]), np.sin(x[2])
    return p @ np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]]) + np.array([x[0], x[1], 0.0])


def _arc_length(path: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])


def _along(s: np.ndarray, values: np.ndarray, at: float) -> np.ndarray:
    """Linear interpolation of per-sample ``values`` (N, k) at arc length ``at``."""
    return np.array([np.interp(at, s, values[:, k]) for k in range(values.shape[1])])


def _unmoved(values: np.ndarray, moved: MovedPart | None, points: np.ndarray | None = None) -> np.ndarray:
    """``values`` (of ``points``, by default the points themselves) where ``moved`` does not mark them."""
    return values if moved is None else values[~moved.marks(values if points is None else points)]


def _planar(xy_yaw: np.ndarray) -> np.ndarray:
    x, y, th = xy_yaw
    c, s = np.cos(th), np.sin(th)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])


def _planar_params(T: np.ndarray) -> np.ndarray:
    return np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


def _moved_base(T: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Base joints (x, y, yaw) of the pose ``base`` carried by the planar 4x4 ``T``; the yaw stays unwrapped."""
    X = T @ _planar(base)
    return np.array([X[0, 3], X[1, 3], base[2] + np.arctan2(T[1, 0], T[0, 0])])


def _unwrap_near(angle: float, ref: float) -> float:
    return ref + (angle - ref + np.pi) % (2 * np.pi) - np.pi
