"""The Fetch in the world: its SDF, joint groups, configuration, and the suction cup.

The cup is a compliant Drake distance constraint (DESIGN.md section 8), declared before
Finalize and re-targeted in the context onto whatever surface the cup touches. It
transmits no torque (a point cup) and lets go above a holding-force limit.
"""

import dataclasses as dc
from pathlib import Path

import numpy as np
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import DistanceConstraintParams, MultibodyPlant

FETCH_SDF = Path(__file__).resolve().parent.parent / "sdf" / "fetch.sdf"
BASE_JOINTS = ("base_x_joint", "base_y_joint", "base_theta_joint")
TORSO_JOINT = "torso_lift_joint"
HEAD_JOINTS = ("head_pan_joint", "head_tilt_joint")
ARM_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "upperarm_roll_joint", "elbow_flex_joint",
              "forearm_roll_joint", "wrist_flex_joint", "wrist_roll_joint")
CUP_FRAME = "gripper_link"  # its origin is the cup tip, its +x the cup axis
CAMERA_FRAME = "head_camera"
# A posture with the arm folded in front of the torso, clear of the object.
TUCKED_ARM = (1.32, 1.40, -0.2, 1.72, 0.0, 1.66, 0.0)
READY_ARM = (0.0, 0.4, 0.0, -1.8, 0.0, 1.0, 0.0)


@dc.dataclass
class SuctionConfig:
    max_force: float = 40.0  # N; a 40 mm cup at about 35 kPa of vacuum
    attach_distance: float = 0.01  # m; the cup seals only this close to a surface along its axis
    rest_distance: float = 0.0005  # m; rest length of the constraint: the tip can swing this far about its anchor
    stiffness: float = 20000.0  # N/m; stiff enough that the cup tip stays within ~2 mm of its anchor at 40 N
    damping: float = 100.0  # N s/m


@dc.dataclass
class RobotConfig:
    enabled: bool = False
    # Where the robot starts, facing the object: its head camera takes the first view from here.
    base_pose: list[float] = dc.field(default_factory=lambda: [2.8, 0.0, 180.0])  # x, y, yaw_deg
    # Localisation error of the base (seeded): the robot believes it stands elsewhere.
    localisation_sigma_xy: float = 0.03  # m
    localisation_sigma_yaw_deg: float = 1.0
    suction: SuctionConfig = dc.field(default_factory=SuctionConfig)


def add_fetch(plant: MultibodyPlant):
    return Parser(plant).AddModels(str(FETCH_SDF))[0]


def robot_only_plant() -> tuple[MultibodyPlant, object]:
    """A separate robot-only plant for the controller and the planner's kinematics."""
    plant = MultibodyPlant(0.0)
    instance = add_fetch(plant)
    plant.Finalize()
    return plant, instance


class SuctionCup:
    """Attach, hold and release through one re-targetable distance constraint."""

    def __init__(self, plant: MultibodyPlant, robot, anchor_body, config: SuctionConfig):
        self.plant = plant
        self.config = config
        self.cup_body = plant.GetBodyByName(CUP_FRAME, robot)
        # Declared on any object body; attach() re-targets it.
        self.constraint = plant.AddDistanceConstraint(self.cup_body, np.zeros(3), anchor_body, np.zeros(3),
                                                      config.rest_distance, config.stiffness, config.damping)

    def reset(self, context) -> None:
        """Constraints start active in a new context: switch the cup off."""
        self.plant.SetConstraintActiveStatus(self.plant.GetMyMutableContextFromRoot(context), self.constraint, False)

    def is_attached(self, context) -> bool:
        return self.plant.GetConstraintActiveStatus(self.plant.GetMyContextFromRoot(context), self.constraint)

    def tip(self, context) -> tuple[np.ndarray, np.ndarray]:
        X = self.plant.EvalBodyPoseInWorld(self.plant.GetMyContextFromRoot(context), self.cup_body)
        return X.translation(), X.rotation().matrix()[:, 0]

    def try_attach(self, context, query_object, object_bodies: dict) -> str | None:
        """Seal onto the nearest object surface ahead of the cup; returns the body name, or None."""
        p, axis = self.tip(context)
        best = None
        for sd in query_object.ComputeSignedDistanceToPoint(p, threshold=self.config.attach_distance + 0.02):
            body = self.plant.GetBodyFromFrameId(query_object.inspector().GetFrameId(sd.id_G))
            if body.index() not in object_bodies:
                continue
            p_WN = query_object.GetPoseInWorld(sd.id_G).multiply(np.asarray(sd.p_GN).ravel())
            ahead = float(np.dot(p_WN - p, axis))  # the surface must lie in front of the cup, not beside it
            if sd.distance <= self.config.attach_distance and ahead > -0.003 and (best is None or sd.distance < best[0]):
                best = (sd.distance, body, p_WN)
        if best is None:
            return None
        distance, body, p_WN = best
        plant_context = self.plant.GetMyMutableContextFromRoot(context)
        p_BQ = self.plant.EvalBodyPoseInWorld(plant_context, body).inverse().multiply(p_WN)
        rest = max(self.config.rest_distance, distance)  # no spring snap when sealing short of the surface
        self.plant.SetDistanceConstraintParams(plant_context, self.constraint, DistanceConstraintParams(
            self.cup_body.index(), np.zeros(3), body.index(), p_BQ, rest, self.config.stiffness, self.config.damping))
        self.plant.SetConstraintActiveStatus(plant_context, self.constraint, True)
        return body.name()

    def holding_force(self, context) -> float:
        """The constraint's spring force: stiffness times stretch beyond the rest length (N)."""
        if not self.is_attached(context):
            return 0.0
        plant_context = self.plant.GetMyContextFromRoot(context)
        params = self.plant.GetDistanceConstraintParams(plant_context, self.constraint)
        p_P = self.plant.EvalBodyPoseInWorld(plant_context, self.plant.get_body(params.bodyA())).multiply(params.p_AP())
        p_Q = self.plant.EvalBodyPoseInWorld(plant_context, self.plant.get_body(params.bodyB())).multiply(params.p_BQ())
        return float(params.stiffness() * max(np.linalg.norm(p_Q - p_P) - params.distance(), 0.0))

    def release(self, context) -> None:
        self.plant.SetConstraintActiveStatus(self.plant.GetMyMutableContextFromRoot(context), self.constraint, False)
