"""The Fetch controller: one LeafSystem writing the robot's actuation.

Free motion: joint PD plus gravity compensation toward a joint reference. Pull: a
Cartesian impedance at the cup tip through the Jacobian transpose (stiff along the pull,
soft across it, force capped) and gravity compensation; base, torso and head stay on
their joint references. The executive (planning/executive.py)
updates the reference at 50 Hz through the abstract ``command`` input port.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.framework import BasicVector, LeafSystem

from drake_recon.robot import ARM_JOINTS, CUP_FRAME, robot_only_plant


@dc.dataclass
class RobotCommand:
    q_ref: np.ndarray  # (n,) joint reference, robot position order
    v_ref: np.ndarray  # (n,)
    cup_target: np.ndarray | None = None  # world point: impedance mode for the arm when set
    pull_dir: np.ndarray | None = None  # unit; the stiff direction of the impedance
    k_along: float = 400.0  # N/m
    k_across: float = 50.0  # N/m
    d_task: float = 40.0  # N s/m
    f_max: float = 60.0  # N
    cup_axis: np.ndarray | None = None  # where the cup axis points; None: against the pull (-pull_dir)
    # N m/rad: keeps the cup axis on its target, so the cup turns with a door; at 8 the gripper lagged
    # 5-12 degrees behind and leaned on the part (a door in the opening, a trash can's lid in the pull).
    k_rot: float = 25.0
    d_rot: float = 0.8  # N m s/rad


class FetchController(LeafSystem):
    def __init__(self, time_step: float = 0.0):
        """``time_step``: the plant's discrete step, over which the actuation is held."""
        super().__init__()
        self.dt = time_step
        self.plant, self.instance = robot_only_plant()
        self.context = self.plant.CreateDefaultContext()
        n = self.plant.num_positions()
        self.n = n
        self.cup_frame = self.plant.GetFrameByName(CUP_FRAME)
        self.arm = np.array([self.plant.GetJointByName(j).velocity_start() for j in ARM_JOINTS])
        joints = [self.plant.get_joint(self.plant.get_joint_actuator(a).joint().index()) for a in self.plant.GetJointActuatorIndices()]
        self.act_dof = np.array([j.velocity_start() for j in joints])
        self.effort = np.array([self.plant.get_joint_actuator(a).effort_limit() for a in self.plant.GetJointActuatorIndices()])
        names = [j.name() for j in joints]
        kp = {"base_x_joint": 4000, "base_y_joint": 4000, "base_theta_joint": 2000, "torso_lift_joint": 8000,
              "head_pan_joint": 20, "head_tilt_joint": 20, "shoulder_pan_joint": 300, "shoulder_lift_joint": 500,
              "upperarm_roll_joint": 200, "elbow_flex_joint": 200, "forearm_roll_joint": 80, "wrist_flex_joint": 80,
              "wrist_roll_joint": 20}
        kd = {"base_x_joint": 1500, "base_y_joint": 1500, "base_theta_joint": 500, "torso_lift_joint": 1500,
              "head_pan_joint": 2, "head_tilt_joint": 2}
        self.kp = np.zeros(n)
        self.kd = np.zeros(n)
        for name, dof in zip(names, self.act_dof):
            self.kp[dof] = kp[name]
            self.kd[dof] = kd.get(name, 2.0 * np.sqrt(kp[name] * 0.3))
        self.state_port = self.DeclareVectorInputPort("robot_state", 2 * n)
        self.command_port = self.DeclareAbstractInputPort("command", AbstractValue.Make(RobotCommand(np.zeros(n), np.zeros(n))))
        self.DeclareVectorOutputPort("actuation", len(self.act_dof), self._calc)

    def _calc(self, context, output: BasicVector) -> None:
        x = self.state_port.Eval(context)
        cmd: RobotCommand = self.command_port.Eval(context)
        q, v = x[: self.n], x[self.n:]
        self.plant.SetPositionsAndVelocities(self.context, x)
        tau = -self.plant.CalcGravityGeneralizedForces(self.context)
        kd = self.kd.copy()
        if cmd.cup_target is not None:
            kd[self.arm] = 0.0
        # The damping the joints get over the coming step, solved as an implicit step would: the actuation
        # is held for a whole plant step, and explicit damping on a light mode rings instead of settling
        # (a straight elbow's two roll joints: dt M^-1 Kd up to 6.6 at 2 ms, the arm stuck 42 cm short).
        M = self.plant.CalcMassMatrix(self.context)
        v_next = np.linalg.solve(M + self.dt * np.diag(kd), M @ v + self.dt * kd * cmd.v_ref)
        joint = self.kp * (cmd.q_ref - q) + kd * (cmd.v_ref - v_next)
        tau += joint
        if cmd.cup_target is not None:
            tau[self.arm] -= joint[self.arm]  # the arm answers to the impedance alone
            world = self.plant.world_frame()
            J = self.plant.CalcJacobianSpatialVelocity(self.context, JacobianWrtVariable.kV, self.cup_frame, np.zeros(3), world, world)
            Jw, Jv = J[:3], J[3:]
            X = self.plant.CalcRelativeTransform(self.context, world, self.cup_frame)
            d = cmd.pull_dir / np.linalg.norm(cmd.pull_dir)
            K = cmd.k_along * np.outer(d, d) + cmd.k_across * (np.eye(3) - np.outer(d, d))
            F = K @ (cmd.cup_target - X.translation()) - cmd.d_task * (Jv @ v)
            norm = np.linalg.norm(F)
            if norm > cmd.f_max:
                F *= cmd.f_max / norm
            # No null-space posture term: a kinematic null-space projection is not dynamically
            # consistent, and its leak pressed the cup across the part's path (up to 40 N, measured).
            # Orientation: the cup axis (gripper +x) follows -pull_dir, or cup_axis (a door that slides
            # along its face is pulled across the cup's axis). A point cup transmits no
            # torque, but the gripper behind it must not lean on a part that turns under it.
            axis = -d if cmd.cup_axis is None else cmd.cup_axis / np.linalg.norm(cmd.cup_axis)
            torque = cmd.k_rot * np.cross(X.rotation().matrix()[:, 0], axis) - cmd.d_rot * (Jw @ v)
            tau[self.arm] += Jv[:, self.arm].T @ F + Jw[:, self.arm].T @ torque
        u = np.clip(tau[self.act_dof], -self.effort, self.effort)
        output.SetFromVector(u)
