"""The Drake world: one builder turns a ``Scenario`` into a diagram with named ports.

The pattern is the "hardware station" of Drake-based manipulation code: a typed scenario
(loadable from YAML with ``yaml_load_typed``) holding Drake's own config structs, and a
single ``build_world`` that adds the plant, the scene graph, the renderer and the object,
and, with ``robot.enabled``, the Fetch, its controller and the suction cup, with the scanning
camera on the robot's head.
"""


import dataclasses as dc
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_load_typed
from pydrake.geometry import (ClippingRange, CollisionFilterDeclaration, ColorRenderCamera, GeometrySet, DepthRange, DepthRenderCamera, MakeRenderEngineVtk,
                              RenderCameraCore, RenderEngineVtkParams, Role, SceneGraph)
from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import Context, Diagram, DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from drake_recon.config import CameraConfig, ScanConfig
from drake_recon.robot import (ARM_JOINTS, BASE_JOINTS, CAMERA_FRAME, TUCKED_ARM, ForceCup, RobotConfig, SuctionCup,
                               add_fetch)
from drake_recon.errors import InputError
from drake_recon.objects.export import JSON_NAME, SDF_NAME
from drake_recon.objects.ground_truth import GroundTruth

RENDERER = "vtk"


LOOP_TIME_STEP = 2e-3  # s: the loops' plant step (DESIGN.md section 8: the accuracy of 1 ms at about half the cost)


@dc.dataclass
class Scenario:
    plant: MultibodyPlantConfig = dc.field(
        default_factory=lambda: MultibodyPlantConfig(time_step=1e-3, discrete_contact_approximation="sap"))
    object_dir: str = ""
    # Object placement override [x, y, z, yaw_deg]; empty keeps the object's default placement.
    object_pose: list[float] = dc.field(default_factory=list)
    scan: ScanConfig = dc.field(default_factory=ScanConfig)
    robot: RobotConfig = dc.field(default_factory=RobotConfig)

    @staticmethod
    def load(path: "str | Path", **overrides) -> "Scenario":
        return dc.replace(yaml_load_typed(schema=Scenario, filename=str(path)), **overrides)

    @staticmethod
    def with_robot(object_dir: "str | Path", cup: str | None = None, time_step: float | None = None) -> "Scenario":
        """The object's world with the Fetch in it; ``cup`` and ``time_step`` override the defaults."""
        scenario = Scenario(object_dir=str(object_dir))
        scenario.robot.enabled = True
        if cup is not None:
            scenario.robot.suction.model = cup
        if time_step is not None:
            scenario.plant.time_step = time_step
        return scenario


@dc.dataclass
class World:
    diagram: Diagram
    plant: object  # MultibodyPlant
    scene_graph: SceneGraph
    camera: RgbdSensor  # the scanning camera; its pose and parent frame are context parameters
    gt: GroundTruth
    X_WO: np.ndarray  # object placement used in this world
    label_to_part: dict[int, int]  # render label value -> index into gt.parts
    scenario: Scenario
    object_instance: object = None
    robot: object = None  # the Fetch's model instance, when the scenario has the robot
    suction: SuctionCup | ForceCup | None = None
    visualizer: MeshcatVisualizer | None = None  # records the replay when the world has a Meshcat

    def new_context(self) -> Context:
        """A fresh context with the cup switched off (constraints start active in Drake)."""
        context = self.diagram.CreateDefaultContext()
        if self.suction is not None:
            self.suction.reset(context)
        return context

    def camera_pose(self, context: Context) -> np.ndarray:
        """X_WC of the scanning camera: on the head when there is a robot, else where it was put."""
        if self.robot is None:
            return self.camera.GetX_PB(self.camera.GetMyContextFromRoot(context)).GetAsMatrix4()
        head = self.plant.GetFrameByName(CAMERA_FRAME, self.robot)
        return head.CalcPoseInWorld(self.plant.GetMyContextFromRoot(context)).GetAsMatrix4()

    @property
    def object_bodies(self) -> dict:
        """Body index -> part index, for the object's links."""
        return {self.plant.GetBodyByName(p.link, self.object_instance).index(): i for i, p in enumerate(self.gt.parts)}

    def part_index(self, name: str) -> int:
        return [p.name for p in self.gt.parts].index(self.gt.part(name).name)

    def set_joint_positions(self, context: Context, q: dict[str, float]) -> None:
        plant_context = self.plant.GetMyMutableContextFromRoot(context)
        positions = self.plant.GetPositions(plant_context)
        for name, value in q.items():
            joint = self.gt.part(name).joint
            if joint is None:
                raise InputError(f"part {name!r} is static and cannot be opened")
            positions[self.plant.GetJointByName(joint.name).position_start()] = value
        self.plant.SetPositions(plant_context, positions)

    def set_open_fractions(self, context: Context, fractions: dict[str, float]) -> None:
        q = {}
        for name, f in fractions.items():
            joint = self.gt.part(name).joint
            if joint is None:
                raise InputError(f"part {name!r} is static and cannot be opened")
            if not 0.0 <= f <= 1.0:
                raise InputError(f"open fraction for {name!r} must lie in [0, 1], got {f}")
            q[name] = joint.lower + f * (joint.upper - joint.lower)
        self.set_joint_positions(context, q)

    def joint_positions(self, context: Context) -> dict[str, float]:
        plant_context = self.plant.GetMyContextFromRoot(context)
        return {p.name: float(self.plant.GetJointByName(p.joint.name).GetOnePosition(plant_context)) for p in self.gt.moving_parts}

    def link_poses(self, context: Context) -> list[np.ndarray]:
        """World pose (4x4) of every part's link, in ``gt.parts`` order."""
        plant_context = self.plant.GetMyContextFromRoot(context)
        return [self.plant.EvalBodyPoseInWorld(plant_context, self.plant.GetBodyByName(p.link)).GetAsMatrix4()
                for p in self.gt.parts]


def pose_from_xyz_yaw(xyz_yaw: list[float]) -> np.ndarray:
    x, y, z, yaw = xyz_yaw
    return RigidTransform(RotationMatrix.MakeZRotation(np.deg2rad(yaw)), [x, y, z]).GetAsMatrix4()


def build_world(scenario: Scenario, meshcat=None) -> World:
    """The diagram of ``scenario``; with a ``Meshcat``, a visualizer that can record a replay."""
    object_dir = Path(scenario.object_dir)
    if not (object_dir / SDF_NAME).is_file() or not (object_dir / JSON_NAME).is_file():
        raise InputError(f"{object_dir} holds no object (expected {SDF_NAME} and {JSON_NAME}); run `drake-recon generate` first")
    gt = GroundTruth.load(object_dir / JSON_NAME)
    X_WO = pose_from_xyz_yaw(scenario.object_pose) if scenario.object_pose else np.asarray(gt.X_WO)
    if scenario.object_pose:
        gt = _replaced(gt, X_WO)

    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.plant, builder)
    instance = Parser(plant).AddModels(str(object_dir / SDF_NAME))[0]
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName("body", instance), RigidTransform(X_WO))
    robot = suction = None
    if scenario.robot.enabled:
        robot = add_fetch(plant)
        if scenario.robot.suction.model == "force":
            suction = ForceCup(plant, robot, scenario.robot.suction)
        elif scenario.robot.suction.model == "constraint":
            suction = SuctionCup(plant, robot, plant.GetBodyByName("body", instance), scenario.robot.suction)
        else:
            raise InputError(f"unknown suction model {scenario.robot.suction.model!r}; use 'constraint' or 'force'")
        _set_default_posture(plant, robot, scenario.robot.base_pose)
    plant.Finalize()
    if robot is not None:  # primitives of a folded arm touch each other; the robot never collides with itself
        geometries = GeometrySet()
        for b in plant.GetBodyIndices(robot):
            geometries.Add(plant.GetCollisionGeometriesForBody(plant.get_body(b)))
        scene_graph.collision_filter_manager().Apply(CollisionFilterDeclaration().ExcludeWithin(geometries))
        suction.connect(scene_graph)
    scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(RenderEngineVtkParams(backend="EGL")))
    camera = builder.AddNamedSystem("scan_camera", _rgbd_sensor(scenario.scan.camera))
    builder.Connect(scene_graph.get_query_output_port(), camera.query_object_input_port())
    if robot is not None:
        from planning.control import FetchController  # planning builds on the world, not the reverse

        head = plant.GetFrameByName(CAMERA_FRAME, robot)
        camera.set_default_parent_frame_id(plant.GetBodyFrameIdOrThrow(head.body().index()))
        camera.set_default_X_PB(head.GetFixedPoseInBodyFrame())
        controller = builder.AddNamedSystem("controller", FetchController(plant.time_step()))
        builder.Connect(plant.get_state_output_port(robot), controller.state_port)
        builder.Connect(controller.get_output_port(), plant.get_actuation_input_port(robot))
        builder.ExportInput(controller.command_port, "robot_command")
        if isinstance(suction, ForceCup):
            builder.AddNamedSystem("suction_cup", suction)
            builder.Connect(plant.get_body_poses_output_port(), suction.poses)
            builder.Connect(plant.get_body_spatial_velocities_output_port(), suction.velocities)
            builder.Connect(suction.get_output_port(), plant.get_applied_spatial_force_input_port())
        builder.ExportOutput(plant.get_state_output_port(robot), "robot_state")

    visualizer = None
    if meshcat is not None:
        visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, MeshcatVisualizerParams(publish_period=0.05))
    builder.ExportOutput(camera.depth_image_32F_output_port(), "depth_image")
    builder.ExportOutput(camera.label_image_output_port(), "label_image")
    builder.ExportOutput(camera.color_image_output_port(), "color_image")
    builder.ExportOutput(scene_graph.get_query_output_port(), "query_object")
    builder.ExportOutput(plant.get_state_output_port(instance), "object_state")
    builder.ExportOutput(plant.get_body_poses_output_port(), "body_poses")
    diagram = builder.Build()
    diagram.set_name("drake_recon_world")

    inspector = scene_graph.model_inspector()
    label_to_part = {}
    for i, part in enumerate(gt.parts):
        body = plant.GetBodyByName(part.link, instance)
        for gid in inspector.GetGeometries(plant.GetBodyFrameIdOrThrow(body.index()), Role.kPerception):
            label = inspector.GetPerceptionProperties(gid).GetProperty("label", "id")
            label_to_part[int(label)] = i
    return World(diagram, plant, scene_graph, camera, gt, X_WO, label_to_part, scenario, instance, robot, suction, visualizer)


def _set_default_posture(plant, robot, base_pose: list[float]) -> None:
    x, y, yaw = base_pose
    for name, value in zip(BASE_JOINTS, (x, y, np.deg2rad(yaw))):
        plant.GetJointByName(name, robot).set_default_positions([value])
    for name, value in zip(ARM_JOINTS, TUCKED_ARM):
        plant.GetJointByName(name, robot).set_default_positions([value])
    plant.GetJointByName("torso_lift_joint", robot).set_default_positions([0.2])


def _rgbd_sensor(cam: CameraConfig) -> RgbdSensor:
    """An RGB-D camera on the world frame; the scanner (later the head) moves it through the context."""
    core = RenderCameraCore(RENDERER, CameraInfo(cam.width, cam.height, np.deg2rad(cam.fov_y_deg)),
                            ClippingRange(cam.near, cam.far), RigidTransform())
    return RgbdSensor(SceneGraph.world_frame_id(), RigidTransform(), ColorRenderCamera(core),
                      DepthRenderCamera(core, DepthRange(cam.near + 1e-3, cam.far - 1e-3)))


def _replaced(gt: GroundTruth, X_WO: np.ndarray) -> GroundTruth:
    """The ground truth re-expressed for another placement of the same object."""
    X_old = np.asarray(gt.X_WO)
    X = X_WO @ np.linalg.inv(X_old)  # old world -> new world
    T_NW = np.asarray(gt.T_NW) @ np.linalg.inv(X)
    parts = []
    for p in gt.parts:
        if p.joint is not None:
            o = X[:3, :3] @ np.asarray(p.joint.origin_world) + X[:3, 3]
            d = X[:3, :3] @ np.asarray(p.joint.direction_world)
            p = dc.replace(p, joint=dc.replace(p.joint, origin_world=o.tolist(), direction_world=d.tolist(),
                                               direction_norm=(T_NW[:3, :3] @ d / np.linalg.norm(T_NW[:3, :3] @ d)).tolist())
                           )
        parts.append(p)
    corners = np.array(np.meshgrid(*np.asarray(gt.bounds_world).T)).reshape(3, -1).T @ X[:3, :3].T + X[:3, 3]
    return dc.replace(gt, X_WO=X_WO.tolist(), T_NW=T_NW.tolist(), parts=parts,
                      bounds_world=[corners.min(0).tolist(), corners.max(0).tolist()])
