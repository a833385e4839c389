"""Reachability studies (issue 8): from which base poses the Fetch can execute an approach plus a pull.

For one action (a point and a pull direction) and one base position: IK of the pre-contact
pose with the base there (turning up to 0.6 rad from facing the point, torso free, joint
limits, 1 cm clearance from the object), IK of the executive's deepest press, warm-started
IK along as much of the pull as the arm alone makes (the executive's check lengths for the
informed opening's first pull) clear of the joint limits, and the static
joint torques of holding the pull force against gravity at every one of those poses within
the effort limits. Pure planning on the planner's kinematic model: nothing is simulated.
"""

from __future__ import annotations

import dataclasses as dc
import time

import numpy as np
from pydrake.multibody.tree import JacobianWrtVariable

from drake_recon.robot import ARM_JOINTS, BASE_JOINTS, CUP_FRAME, READY_ARM
from planning.executive import PullConfig
from planning.opening import OpeningConfig
from planning.scene import PlanningScene

REASONS = ("reachable", "no IK for the approach", "the arm cannot follow the pull", "over an effort limit",
           "the arm cannot press")


@dc.dataclass
class ReachConfig:
    distance_min: float = 0.3  # m behind the action point, along the pull
    distance_max: float = 1.4
    lateral_max: float = 0.8  # m to either side
    step: float = 0.1  # m between base poses
    pull: PullConfig = dc.field(default_factory=PullConfig)  # the executive's approach, press and pull checks
    pull_m: float = OpeningConfig().first_pull_m  # m the arm pulls alone (inf: the paper's single pull)
    pull_force: float = 20.0  # N held along the pull (half the cup's holding limit)
    yaw_free: float = 0.6  # rad either side of facing the point that the base may turn (as the executive's placement)


@dc.dataclass
class ReachMap:
    """One action's map: a base pose grid (distance behind the point x lateral offset), and per pose the outcome."""

    point: np.ndarray
    direction: np.ndarray
    distances: np.ndarray  # (D,)
    laterals: np.ndarray  # (L,)
    base: np.ndarray  # (D, L, 3) x, y, yaw in the world
    outcome: np.ndarray  # (D, L) index into REASONS
    effort_margin: np.ndarray  # (D, L) min over joints and poses of 1 - |tau| / effort; nan where not reached
    seconds: float = 0.0

    @property
    def reachable_share(self) -> float:
        return float(np.mean(self.outcome == 0))


class Reachability:
    def __init__(self, scene: PlanningScene, config: ReachConfig | None = None):
        self.scene, self.config = scene, config or ReachConfig()
        plant = scene.robot_plant
        self.plant, self.context = plant, plant.CreateDefaultContext()
        self.cup = plant.GetFrameByName(CUP_FRAME)
        # The arm's joints: the planar base models a wheeled one, and the torso carries the same
        # weight from every pose (it alone set every margin to 0.35).
        actuated = [plant.get_joint_actuator(a) for a in plant.GetJointActuatorIndices()]
        actuated = [a for a in actuated if a.joint().name() in ARM_JOINTS]
        self.dofs = np.array([a.joint().velocity_start() for a in actuated])
        self.effort = np.array([a.effort_limit() for a in actuated])

    def pose(self, point: np.ndarray, direction: np.ndarray, distance: float, lateral: float) -> np.ndarray:
        """x, y, yaw of a base pose ``distance`` behind ``point`` along the horizontal pull, ``lateral`` to its side, facing the point."""
        d = np.array([direction[0], direction[1], 0.0])
        d = d / np.linalg.norm(d) if np.linalg.norm(d) > 0.2 else np.array([1.0, 0, 0])  # a vertical pull: stand in front along +x
        side = np.array([-d[1], d[0], 0.0])
        b = point + d * distance + side * lateral
        return np.array([b[0], b[1], np.arctan2(point[1] - b[1], point[0] - b[0])])

    def check(self, point: np.ndarray, direction: np.ndarray, base: np.ndarray, q_seed: np.ndarray) -> tuple[int, float]:
        """(outcome index into REASONS, effort margin) of one action from one base pose."""
        c, idx = self.config, self.scene.idx
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        q = q_seed.copy()
        for j, v in zip(BASE_JOINTS, base):
            q[idx[j]] = v
        for j, v in zip(ARM_JOINTS, READY_ARM):
            q[idx[j]] = v
        box = ((base[0], base[0]), (base[1], base[1]), (base[2] - c.yaw_free, base[2] + c.yaw_free))  # a position; the base may turn
        q_pre = self.scene.solve_ik(point + c.pull.approach_offset * d, -d, q, base_box=box)
        if q_pre is None:
            return 1, float("nan")
        if not self.scene.reaches_press(q_pre, point, d, c.pull.deepest_press):
            return 4, float("nan")
        lengths = c.pull.pull_checks(c.pull_m)[-1]  # the least the executive accepts of a base
        path = self.scene.follow(q_pre, [point + d * length for length in lengths], -d)
        if path is None:
            return 2, float("nan")
        margin = min(self.effort_margin(qp, d) for qp in [q_pre, *path])
        return (0 if margin >= 0 else 3), margin

    def effort_margin(self, q: np.ndarray, direction: np.ndarray) -> float:
        """1 - max |tau| / effort over the arm, holding ``pull_force`` along ``direction`` against gravity."""
        self.plant.SetPositions(self.context, q)
        world = self.plant.world_frame()
        Jv = self.plant.CalcJacobianTranslationalVelocity(self.context, JacobianWrtVariable.kV, self.cup, np.zeros(3), world, world)
        tau = -self.plant.CalcGravityGeneralizedForces(self.context) + Jv.T @ (self.config.pull_force * direction)
        return float(np.min(1.0 - np.abs(tau[self.dofs]) / self.effort))

    def grid(self) -> tuple[np.ndarray, np.ndarray]:
        """The distances behind an action and the lateral offsets of a map's base positions."""
        c = self.config
        return (np.arange(c.distance_min, c.distance_max + c.step / 2, c.step),
                np.arange(-c.lateral_max, c.lateral_max + c.step / 2, c.step))

    def map(self, point: np.ndarray, direction: np.ndarray, q_seed: np.ndarray, on_pose=None) -> ReachMap:
        """The grid of base poses behind the action, each checked; ``on_pose`` is called after each (progress)."""
        t0 = time.perf_counter()
        distances, laterals = self.grid()
        base = np.array([[self.pose(point, direction, dd, ll) for ll in laterals] for dd in distances])
        outcome = np.zeros(base.shape[:2], int)
        margin = np.full(base.shape[:2], np.nan)
        for i in range(len(distances)):
            for j in range(len(laterals)):
                outcome[i, j], margin[i, j] = self.check(point, direction, base[i, j], q_seed)
                if on_pose is not None:
                    on_pose()
        return ReachMap(np.asarray(point, float), np.asarray(direction, float), distances, laterals, base, outcome, margin,
                        time.perf_counter() - t0)
