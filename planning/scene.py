"""The planner's model of the world: the object (parts at their current positions) and the Fetch.

A separate kinematic copy of the world, where only robot-object pairs collide, for IK
(Drake ``InverseKinematics`` with SNOPT), base placement and collision checks of joint
paths. Time parametrisation is Drake's ``Toppra`` within the joint velocity and
acceleration limits.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.geometry import CollisionFilterDeclaration, GeometrySet
from pydrake.math import RigidTransform
from pydrake.multibody.inverse_kinematics import InverseKinematics, MinimumDistanceLowerBoundConstraint
from pydrake.multibody.optimization import CalcGridPointsOptions, Toppra
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.solvers import Solve
from pydrake.systems.framework import DiagramBuilder
from pydrake.trajectories import PiecewisePolynomial

from drake_recon.objects.export import SDF_NAME
from drake_recon.robot import ARM_JOINTS, BASE_JOINTS, CUP_FRAME, HEAD_JOINTS, TORSO_JOINT, TUCKED_ARM, add_fetch, robot_only_plant
from drake_recon.world import World

ACCEL_SCALE = 1.5  # joint acceleration limit, as a multiple of the velocity limit per second
SPEED_SCALE = 0.6  # share of the published joint speed limits used in free motion
CONTACT_STANDOFF, CONTACT_CLEARANCE = 0.01, 0.005  # m: the cup's distance off the face, and the robot's from everything, checked before a pull


@dc.dataclass
class JointPath:
    """A time-parametrised joint path of the robot (its own position order)."""

    path: PiecewisePolynomial  # q(s), s in [0, 1]
    s_of_t: PiecewisePolynomial  # s(t)

    @property
    def duration(self) -> float:
        return self.s_of_t.end_time()

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        t = min(max(t, 0.0), self.duration)
        s = float(self.s_of_t.value(t)[0, 0])
        sd = float(self.s_of_t.derivative(1).value(t)[0, 0])
        return self.path.value(s).ravel(), self.path.derivative(1).value(s).ravel() * sd


class PlanningScene:
    def __init__(self, world: World):
        builder = DiagramBuilder()
        self.plant, self.scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
        obj = Parser(self.plant).AddModels(str(world.scenario.object_dir + "/" + SDF_NAME))[0]
        self.plant.WeldFrames(self.plant.world_frame(), self.plant.GetFrameByName("body", obj), RigidTransform(world.X_WO))
        self.robot = add_fetch(self.plant)
        self.plant.Finalize()
        cfm = self.scene_graph.collision_filter_manager()
        for inst in (obj, self.robot):
            g = GeometrySet()
            for b in self.plant.GetBodyIndices(inst):
                g.Add(self.plant.GetCollisionGeometriesForBody(self.plant.get_body(b)))
            cfm.Apply(CollisionFilterDeclaration().ExcludeWithin(g))
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = self.plant.GetMyMutableContextFromRoot(self.context)
        self.object_instance = obj
        self.world = world
        self.n = self.plant.num_positions(self.robot)
        idx = {n: self.plant.GetJointByName(n, self.robot).position_start() for n in BASE_JOINTS + (TORSO_JOINT,) + HEAD_JOINTS + ARM_JOINTS}
        self.robot_start = min(idx.values())
        self.idx = {n: i - self.robot_start for n, i in idx.items()}
        lo = self.plant.GetPositionLowerLimits()[self.robot_start:self.robot_start + self.n]
        hi = self.plant.GetPositionUpperLimits()[self.robot_start:self.robot_start + self.n]
        self.q_lo, self.q_hi = lo, hi
        v = self.plant.GetVelocityUpperLimits()[self.robot_start:self.robot_start + self.n]
        self.v_max = SPEED_SCALE * v
        self.cup = self.plant.GetFrameByName(CUP_FRAME, self.robot)
        self.robot_plant, _ = robot_only_plant()  # Toppra wants a plant of the path's dimension

    # --- state sync -----------------------------------------------------------------------
    def sync(self, object_q: dict[str, float], q_robot: np.ndarray) -> None:
        """Put the object's joints at ``object_q`` (by part name; every other part closed: a part the
        planner was told of once stays open no longer than it is told) and the robot at ``q_robot``."""
        q = self.plant.GetPositions(self.plant_context)
        for part in self.world.gt.moving_parts:
            q[self.plant.GetJointByName(part.joint.name, self.object_instance).position_start()] = object_q.get(part.name, part.joint.lower)
        q[self.robot_start:self.robot_start + self.n] = q_robot
        # The simulator's joint limits are compliant: a closed part rests a hair past its limit,
        # which the planner's hard bounds would call infeasible.
        q = np.clip(q, self.plant.GetPositionLowerLimits(), self.plant.GetPositionUpperLimits())
        self.plant.SetPositions(self.plant_context, q)

    def _full(self, q_robot) -> np.ndarray:
        q = self.plant.GetPositions(self.plant_context).copy()
        q[self.robot_start:self.robot_start + self.n] = q_robot
        return q

    def cup_pose(self, q_robot) -> tuple[np.ndarray, np.ndarray]:
        self.plant.SetPositions(self.plant_context, self._full(q_robot))
        X = self.cup.CalcPoseInWorld(self.plant_context)
        return X.translation(), X.rotation().matrix()[:, 0]

    def frame_pose(self, q_robot, frame: str) -> np.ndarray:
        self.plant.SetPositions(self.plant_context, self._full(q_robot))
        return self.plant.GetFrameByName(frame, self.robot).CalcPoseInWorld(self.plant_context).GetAsMatrix4()

    def in_collision(self, q_robot, margin: float = 0.0) -> bool:
        self.plant.SetPositions(self.plant_context, self._full(q_robot))
        query = self.scene_graph.get_query_output_port().Eval(self.scene_graph.GetMyContextFromRoot(self.context))
        if margin <= 0:
            return query.HasCollisions()
        return any(p.distance < margin for p in query.ComputeSignedDistancePairwiseClosestPoints(margin))

    # --- IK -------------------------------------------------------------------------------
    def solve_ik(self, p_target: np.ndarray, cup_axis: np.ndarray, q_seed: np.ndarray, base_box: tuple | None = None,
                 fix_base: bool = False, min_distance: float = 0.01, pos_tol: float = 0.004, angle_tol_deg: float = 4.0,
                 q_nominal: np.ndarray | None = None) -> np.ndarray | None:
        """Robot q with the cup tip at ``p_target`` and its axis along ``cup_axis``; None when infeasible."""
        ik = InverseKinematics(self.plant, self.plant_context, with_joint_limits=True)
        q = ik.q()
        prog = ik.get_mutable_prog()
        full_seed = self._full(q_seed)
        s = self.robot_start
        fixed = [i for i in range(len(full_seed)) if i < s or i >= s + self.n]  # the object's joints
        fixed += [s + self.idx[j] for j in HEAD_JOINTS]
        if fix_base:  # the pull moves the arm alone: base and torso hold
            fixed += [s + self.idx[j] for j in BASE_JOINTS + (TORSO_JOINT,)]
        for i in fixed:
            prog.AddBoundingBoxConstraint(full_seed[i], full_seed[i], q[i])
        if base_box is not None and not fix_base:
            (x0, x1), (y0, y1), (t0, t1) = base_box
            for j, (a, b) in zip(BASE_JOINTS, ((x0, x1), (y0, y1), (t0, t1))):
                prog.AddBoundingBoxConstraint(a, b, q[s + self.idx[j]])
        tol = np.full(3, pos_tol)
        ik.AddPositionConstraint(self.cup, np.zeros(3), self.plant.world_frame(), p_target - tol, p_target + tol)
        ik.AddAngleBetweenVectorsConstraint(self.cup, np.array([1.0, 0, 0]), self.plant.world_frame(), np.asarray(cup_axis, float),
                                            0.0, np.deg2rad(angle_tol_deg))
        if min_distance > 0:
            prog.AddConstraint(MinimumDistanceLowerBoundConstraint(self.plant, min_distance, self.plant_context, None, 0.05), q)
        nominal = self._full(q_nominal if q_nominal is not None else q_seed)
        W = np.zeros(len(nominal))
        W[s:s + self.n] = 1.0
        for j in BASE_JOINTS:
            W[s + self.idx[j]] = 0.2
        prog.AddQuadraticErrorCost(np.diag(W), nominal, q)
        prog.SetInitialGuess(q, full_seed)
        result = Solve(prog)
        if not result.is_success():
            return None
        return result.GetSolution(q)[s:s + self.n]

    def reaches_press(self, q: np.ndarray, point: np.ndarray, approach: np.ndarray, depth: float) -> bool:
        """Whether the arm, from ``q``'s base and torso, brings the cup ``depth`` past ``point`` against
        ``approach`` within the approach's 10 degrees. From a base at the edge of the arm's reach the press
        stalled on a straight elbow short of the face (refrigerator seed 5: 1.1 cm short at the deeper press, no seal)."""
        d = np.asarray(approach, float)
        return self.solve_ik(point - depth * d, -d, q, fix_base=True, min_distance=0.0, angle_tol_deg=10.0, q_nominal=q) is not None

    def clears_contact(self, q: np.ndarray, point: np.ndarray, approach: np.ndarray) -> bool:
        """Whether the arm, from ``q``'s base and torso, holds the cup CONTACT_STANDOFF off ``point`` with the robot
        CONTACT_CLEARANCE clear of everything. The pre-contact pose's clearance is checked 6 cm out, in front of
        what overhangs the face: a cup sealed 2 cm under a table top's 5.5 cm overhang pulled its drawer out, and
        pushing it back the gripper caught the top's edge with the drawer 5.6 cm open (table seed 2, oracle)."""
        d = np.asarray(approach, float)
        return self.solve_ik(point + CONTACT_STANDOFF * d, -d, q, fix_base=True, min_distance=CONTACT_CLEARANCE, q_nominal=q) is not None

    def follow(self, q_start: np.ndarray, points, cup_axis: np.ndarray, max_step: float = 0.6, margin: float = 0.08) -> list | None:
        """The robot q's along ``points`` from ``q_start`` with the base fixed (warm-started IK, each
        solution close to the last and clear of the joint limits), or None where the arm cannot follow."""
        q_prev, qs = q_start, []
        arm = [self.idx[j] for j in ARM_JOINTS]
        lo, hi = self.q_lo[arm] + margin, self.q_hi[arm] - margin
        for p in points:
            q = self.solve_ik(p, cup_axis, q_prev, fix_base=True, angle_tol_deg=60.0, min_distance=0.0, q_nominal=q_prev)
            if q is None or np.max(np.abs(q - q_prev)) > max_step or np.any(q[arm] < lo) or np.any(q[arm] > hi):
                return None
            qs.append(q)
            q_prev = q
        return qs

    # --- joint paths ----------------------------------------------------------------------
    def plan_path(self, q_start: np.ndarray, q_goal: np.ndarray, step: float = 0.05) -> JointPath | None:
        """A collision-checked joint path; folds the arm first when the direct one collides; None
        when that collides too."""
        waypoints = [q_start, q_goal]
        if not self.edge_free(q_start, q_goal, step):
            tucked_start, tucked_goal = q_start.copy(), q_goal.copy()
            for name, value in zip(ARM_JOINTS, TUCKED_ARM):
                tucked_start[self.idx[name]] = value
                tucked_goal[self.idx[name]] = value
            waypoints = [q_start, tucked_start, tucked_goal, q_goal]
            if not all(self.edge_free(a, b, step) for a, b in zip(waypoints[1:], waypoints[2:])):
                return None
        return self.time_parametrise(waypoints)

    def edge_free(self, qa, qb, step: float) -> bool:
        n = max(2, int(np.ceil(np.max(np.abs(np.asarray(qb) - qa)) / step)) + 1)
        return not any(self.in_collision(qa + (qb - qa) * t) for t in np.linspace(0, 1, n)[1:])

    def time_parametrise(self, waypoints: list[np.ndarray]) -> JointPath:
        W = np.column_stack(waypoints)
        seg = np.linalg.norm(np.diff(W, axis=1), axis=0)
        keep = np.concatenate([[True], seg > 1e-6])
        W = W[:, keep]
        if W.shape[1] == 1:
            W = np.column_stack([W, W + 1e-6])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(W, axis=1), axis=0))])
        s /= s[-1]
        path = PiecewisePolynomial.FirstOrderHold(s, W) if W.shape[1] == 2 else \
            PiecewisePolynomial.CubicShapePreserving(s, W, zero_end_point_derivatives=True)
        toppra = Toppra(path, self.robot_plant, Toppra.CalcGridPoints(path, CalcGridPointsOptions()))
        toppra.AddJointVelocityLimit(-self.v_max, self.v_max)
        toppra.AddJointAccelerationLimit(-ACCEL_SCALE * self.v_max, ACCEL_SCALE * self.v_max)
        s_of_t = toppra.SolvePathParameterization()
        if s_of_t is None:
            raise RuntimeError("Toppra found no time parametrisation")
        return JointPath(path, s_of_t)
