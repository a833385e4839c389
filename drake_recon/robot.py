"""The Fetch in the world: its SDF, joint groups, configuration, and the suction cup.

The cup is a compliant Drake distance constraint (DESIGN.md section 8), declared before
Finalize and re-targeted in the context onto whatever surface the cup touches. It
transmits no torque (a point cup) and lets go above a holding-force limit.
"""

import dataclasses as dc
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import CollisionFilterDeclaration, GeometrySet
from pydrake.math import RigidTransform
from pydrake.multibody.math import SpatialForce, SpatialVelocity
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import DistanceConstraintParams, ExternallyAppliedSpatialForce, MultibodyPlant
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import LeafSystem

FETCH_SDF = Path(__file__).resolve().parent.parent / "sdf" / "fetch.sdf"
BASE_JOINTS = ("base_x_joint", "base_y_joint", "base_theta_joint")
TORSO_JOINT = "torso_lift_joint"
HEAD_JOINTS = ("head_pan_joint", "head_tilt_joint")
ARM_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "upperarm_roll_joint", "elbow_flex_joint",
              "forearm_roll_joint", "wrist_flex_joint", "wrist_roll_joint")
CUP_FRAME = "gripper_link"  # its origin is the cup tip, its +x the cup axis
CUP_COLLISION = "cup_collision"  # the cup's own shape on that link (fetch.sdf)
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
    model: str = "force"  # "force" (a spring LeafSystem; tracks better, benchmarks/bench_cup_models.py) or "constraint"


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


class _Cup:
    """What both cup models share: where the tip is, and which surface it may seal on."""

    def __init__(self, plant: MultibodyPlant, robot, config: SuctionConfig):
        self.plant = plant
        self.config = config
        self.cup_body = plant.GetBodyByName(CUP_FRAME, robot)
        self.scene_graph = None

    def connect(self, scene_graph) -> None:
        """After the plant is finalised: the cup's own collision shape, which a seal takes out of contact."""
        self.scene_graph = scene_graph
        inspector = scene_graph.model_inspector()
        self.rim = GeometrySet([g for g in self.plant.GetCollisionGeometriesForBody(self.cup_body)
                                if inspector.GetName(g).endswith(CUP_COLLISION)])

    def tip(self, context) -> tuple[np.ndarray, np.ndarray]:
        X = self.plant.EvalBodyPoseInWorld(self.plant.GetMyContextFromRoot(context), self.cup_body)
        return X.translation(), X.rotation().matrix()[:, 0]

    def _surface_ahead(self, context, query_object, object_bodies: dict):
        """(distance, body, p_BQ) of the nearest object surface within reach in front of the tip, or None."""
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
        p_BQ = self.plant.EvalBodyPoseInWorld(self.plant.GetMyContextFromRoot(context), body).inverse().multiply(p_WN)
        return distance, body, p_BQ

    def _rim_off(self, context, body) -> None:
        """A sealed cup is a point joint: its rim gives with the face, so it must not push on the part it
        holds (a rigid rim 6 degrees off a lid dug in as the lid turned, 9 N became 41 N and tore the seal)."""
        self._filter(context, self.plant.GetCollisionGeometriesForBody(body), CollisionFilterDeclaration().ExcludeBetween)

    def rim_on(self, context, object_bodies: dict) -> None:
        """The rim touches parts again; only once the cup is clear of the face it held (a rim sunk 2 mm
        into a door it had pushed shut kicked the door open again when contact came back at the release)."""
        held = [g for b in object_bodies for g in self.plant.GetCollisionGeometriesForBody(self.plant.get_body(BodyIndex(int(b))))]
        self._filter(context, held, CollisionFilterDeclaration().AllowBetween)

    def _filter(self, context, geometries, declare) -> None:
        manager = self.scene_graph.collision_filter_manager(self.scene_graph.GetMyMutableContextFromRoot(context))
        manager.Apply(declare(self.rim, GeometrySet(geometries)))


class SuctionCup(_Cup):
    """The constraint model: one re-targetable distance constraint, solved by SAP with the contacts."""

    def __init__(self, plant: MultibodyPlant, robot, anchor_body, config: SuctionConfig):
        super().__init__(plant, robot, config)
        # Declared on any object body; attach() re-targets it.
        self.constraint = plant.AddDistanceConstraint(self.cup_body, np.zeros(3), anchor_body, np.zeros(3),
                                                      config.rest_distance, config.stiffness, config.damping)

    def reset(self, context) -> None:
        """Constraints start active in a new context: switch the cup off."""
        self.plant.SetConstraintActiveStatus(self.plant.GetMyMutableContextFromRoot(context), self.constraint, False)

    def is_attached(self, context) -> bool:
        return self.plant.GetConstraintActiveStatus(self.plant.GetMyContextFromRoot(context), self.constraint)

    def try_attach(self, context, query_object, object_bodies: dict) -> str | None:
        """Seal onto the nearest object surface ahead of the cup; returns the body name, or None."""
        found = self._surface_ahead(context, query_object, object_bodies)
        if found is None:
            return None
        distance, body, p_BQ = found
        plant_context = self.plant.GetMyMutableContextFromRoot(context)
        rest = max(self.config.rest_distance, distance)  # no spring snap when sealing short of the surface
        self.plant.SetDistanceConstraintParams(plant_context, self.constraint, DistanceConstraintParams(
            self.cup_body.index(), np.zeros(3), body.index(), p_BQ, rest, self.config.stiffness, self.config.damping))
        self.plant.SetConstraintActiveStatus(plant_context, self.constraint, True)
        self._rim_off(context, body)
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


@dc.dataclass
class _Seal:
    body: int = -1  # body index of the part held; -1 when the cup is off
    p_BQ: tuple = (0.0, 0.0, 0.0)


class ForceCup(_Cup, LeafSystem):
    """The force model: a LeafSystem writing a zero-length spring-damper between the tip and its
    anchor into the plant's ``applied_spatial_force`` port (explicit in the step, unlike SAP's constraint)."""

    def __init__(self, plant: MultibodyPlant, robot, config: SuctionConfig):
        LeafSystem.__init__(self)
        _Cup.__init__(self, plant, robot, config)
        self._seal = self.DeclareAbstractState(AbstractValue.Make(_Seal()))
        self.poses = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.velocities = self.DeclareAbstractInputPort("body_spatial_velocities", AbstractValue.Make([SpatialVelocity()]))
        self.DeclareAbstractOutputPort("spatial_forces", lambda: AbstractValue.Make([ExternallyAppliedSpatialForce()]), self._forces)

    def _spring(self, context):
        seal = context.get_abstract_state(self._seal).get_value()
        if seal.body < 0:
            return None
        X = self.poses.Eval(context)
        V = self.velocities.Eval(context)
        a, b = int(self.cup_body.index()), seal.body
        p_P, p_Q = X[a].translation(), X[b].multiply(np.asarray(seal.p_BQ))
        v_P = V[a].translational()
        v_Q = V[b].translational() + np.cross(V[b].rotational(), p_Q - X[b].translation())
        F = self.config.stiffness * (p_Q - p_P) + self.config.damping * (v_Q - v_P)  # on the cup, toward the anchor
        return seal, F, X[b]

    def _forces(self, context, output) -> None:
        spring = self._spring(context)
        out = []
        if spring is not None:
            seal, F, X_WB = spring
            for body, force, p in ((self.cup_body.index(), F, np.zeros(3)), (seal.body, -F, np.asarray(seal.p_BQ))):
                f = ExternallyAppliedSpatialForce()
                f.body_index = BodyIndex(int(body))
                f.p_BoBq_B = p
                f.F_Bq_W = SpatialForce(np.zeros(3), force)
                out.append(f)
        output.set_value(out)

    def reset(self, context) -> None:
        self.release(context)

    def is_attached(self, context) -> bool:
        return self.GetMyContextFromRoot(context).get_abstract_state(self._seal).get_value().body >= 0

    def try_attach(self, context, query_object, object_bodies: dict) -> str | None:
        found = self._surface_ahead(context, query_object, object_bodies)
        if found is None:
            return None
        _, body, _ = found
        # Anchor where the tip is now, in the part's frame: the spring starts unstretched.
        p, _ = self.tip(context)
        p_BQ = self.plant.EvalBodyPoseInWorld(self.plant.GetMyContextFromRoot(context), body).inverse().multiply(p)
        self.GetMyMutableContextFromRoot(context).get_mutable_abstract_state(self._seal).set_value(_Seal(int(body.index()), tuple(p_BQ)))
        self._rim_off(context, body)
        return body.name()

    def holding_force(self, context) -> float:
        spring = self._spring(self.GetMyContextFromRoot(context))
        return 0.0 if spring is None else float(np.linalg.norm(spring[1]))

    def release(self, context) -> None:
        self.GetMyMutableContextFromRoot(context).get_mutable_abstract_state(self._seal).set_value(_Seal())
