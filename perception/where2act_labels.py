"""Where2Act-style labels: execute a sampled pull in Drake and keep whether it worked.

The baseline label source of the paper's comparison. A free-floating suction cup: its
target advances along the pull direction at a fixed speed and drags the sealed point
through a spring as compliant as the robot's pull impedance, with the robot cup's
holding limit (it lets go above it, so a stuck part fails physically). The label is Where2Act's rule for a pull: the joint moved by more than
0.01 (rad or m) or more than half its range, and the sealed point moved along the pull
(cosine above 0.5). Slow by nature (a physics run per sample), which is the paper's point.
"""

from __future__ import annotations

import dataclasses as dc
from pathlib import Path

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.multibody.math import SpatialForce, SpatialVelocity
from pydrake.multibody.plant import AddMultibodyPlant, ExternallyAppliedSpatialForce, MultibodyPlantConfig
from pydrake.multibody.parsing import Parser
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem

from drake_recon.objects.export import SDF_NAME
from drake_recon.objects.ground_truth import GroundTruth
from drake_recon.robot import SuctionConfig

MOVED = 0.01  # rad or m: Where2Act's "the part moved"
ALIGNED = 0.5  # cosine between the point's motion and the pull


@dc.dataclass
class PullSample:
    speed: float = 0.1  # m/s of the cup tip
    duration: float = 1.5  # s of pulling
    tick: float = 0.02  # s between checks of the holding limit
    stiffness: float = 500.0  # N/m; the arm's impedance along the pull (PullConfig.k_along), in series with the stiff cup
    damping: float = 50.0  # N s/m


@dc.dataclass
class _Grip:
    body: int = -1
    p_BQ: tuple = (0.0, 0.0, 0.0)
    start: tuple = (0.0, 0.0, 0.0)
    direction: tuple = (0.0, 0.0, 0.0)
    t0: float = 0.0


class KinematicCup(LeafSystem):
    """The cup's target follows start + speed * (t - t0) * direction; a spring pulls the sealed point to it."""

    def __init__(self, sample: PullSample):
        super().__init__()
        self.sample = sample
        self.grip = self.DeclareAbstractState(AbstractValue.Make(_Grip()))
        self.poses = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.velocities = self.DeclareAbstractInputPort("body_spatial_velocities", AbstractValue.Make([SpatialVelocity()]))
        self.DeclareAbstractOutputPort("spatial_forces", lambda: AbstractValue.Make([ExternallyAppliedSpatialForce()]), self._forces)

    def force(self, context) -> np.ndarray | None:
        g = context.get_abstract_state(self.grip).get_value()
        if g.body < 0:
            return None
        X, V = self.poses.Eval(context)[g.body], self.velocities.Eval(context)[g.body]
        p_Q = X.multiply(np.asarray(g.p_BQ))
        v_Q = V.translational() + np.cross(V.rotational(), p_Q - X.translation())
        target = np.asarray(g.start) + self.sample.speed * (context.get_time() - g.t0) * np.asarray(g.direction)
        return self.sample.stiffness * (target - p_Q) - self.sample.damping * v_Q

    def _forces(self, context, output) -> None:
        F = self.force(context)
        out = []
        if F is not None:
            g = context.get_abstract_state(self.grip).get_value()
            f = ExternallyAppliedSpatialForce()
            f.body_index = BodyIndex(g.body)
            f.p_BoBq_B = np.asarray(g.p_BQ)
            f.F_Bq_W = SpatialForce(np.zeros(3), F)
            out.append(f)
        output.set_value(out)


class Where2ActLabeller:
    """One object's diagram, reused for every sampled pull (each starts from the rest state)."""

    def __init__(self, object_dir: Path, suction: SuctionConfig | None = None, sample: PullSample | None = None):
        self.gt = GroundTruth.load(Path(object_dir) / "object.json")
        self.suction, self.sample = suction or SuctionConfig(), sample or PullSample()
        builder = DiagramBuilder()
        self.plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=2e-3, discrete_contact_approximation="sap"), builder)
        self.instance = Parser(self.plant).AddModels(str(Path(object_dir) / SDF_NAME))[0]
        self.plant.WeldFrames(self.plant.world_frame(), self.plant.GetFrameByName("body", self.instance),
                              RigidTransform(np.asarray(self.gt.X_WO)))
        self.plant.Finalize()
        self.cup = builder.AddSystem(KinematicCup(self.sample))
        builder.Connect(self.plant.get_body_poses_output_port(), self.cup.poses)
        builder.Connect(self.plant.get_body_spatial_velocities_output_port(), self.cup.velocities)
        builder.Connect(self.cup.get_output_port(), self.plant.get_applied_spatial_force_input_port())
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.joints = {p.name: self.plant.GetJointByName(p.joint.name, self.instance) for p in self.gt.parts if p.joint}

    def pull(self, point: np.ndarray, direction: np.ndarray, part_index: int) -> tuple[bool, float]:
        """Pull at a world point lying on part ``part_index``; returns (success, joint motion)."""
        context = self.diagram.CreateDefaultContext()
        self.simulator.reset_context(context)
        plant_context = self.plant.GetMyContextFromRoot(context)
        body = self.plant.GetBodyByName(self.gt.parts[part_index].link, self.instance)
        X_WB = self.plant.EvalBodyPoseInWorld(plant_context, body)
        d = np.asarray(direction, float) / np.linalg.norm(direction)
        cup_context = self.cup.GetMyMutableContextFromRoot(context)
        cup_context.get_mutable_abstract_state(self.cup.grip).set_value(
            _Grip(int(body.index()), tuple(X_WB.inverse().multiply(point)), tuple(point), tuple(d), 0.0))
        q0 = {n: j.GetOnePosition(plant_context) for n, j in self.joints.items()}
        t = 0.0
        while t < self.sample.duration:
            t += self.sample.tick
            self.simulator.AdvanceTo(t)
            F = self.cup.force(self.cup.GetMyContextFromRoot(context))
            if F is None or np.linalg.norm(F) > self.suction.max_force:
                break  # the cup let go
        X_end = self.plant.EvalBodyPoseInWorld(plant_context, body)
        motion = X_end.multiply(X_WB.inverse().multiply(point)) - point
        name = self.gt.parts[part_index].name
        if name not in self.joints:
            return False, 0.0
        j = self.gt.parts[part_index].joint
        moved = abs(self.joints[name].GetOnePosition(plant_context) - q0[name])
        aligned = np.linalg.norm(motion) > 1e-6 and motion @ d / np.linalg.norm(motion) > ALIGNED
        return bool((moved > MOVED or moved > 0.5 * (j.upper - j.lower)) and aligned), float(moved)
