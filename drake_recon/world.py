"""The Drake world: one builder turns a ``Scenario`` into a diagram with named ports.

The pattern is the "hardware station" of Drake-based manipulation code: a typed scenario
(loadable from YAML with ``yaml_load_typed``) holding Drake's own config structs, and a
single ``build_world`` that adds the plant, the scene graph, the renderer and the object.
The robot (a later stage) is added to the same plant by ``build_world`` before Finalize.
"""


import dataclasses as dc
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_load_typed
from pydrake.geometry import (ClippingRange, ColorRenderCamera, DepthRange, DepthRenderCamera, MakeRenderEngineVtk,
                              RenderCameraCore, RenderEngineVtkParams, Role, SceneGraph)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import Context, Diagram, DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from drake_recon.config import CameraConfig, ScanConfig
from drake_recon.errors import InputError
from drake_recon.objects.export import JSON_NAME, SDF_NAME
from drake_recon.objects.ground_truth import GroundTruth

RENDERER = "vtk"


@dc.dataclass
class Scenario:
    plant: MultibodyPlantConfig = dc.field(
        default_factory=lambda: MultibodyPlantConfig(time_step=1e-3, discrete_contact_approximation="sap"))
    object_dir: str = ""
    # Object placement override [x, y, z, yaw_deg]; empty keeps the object's default placement.
    object_pose: list[float] = dc.field(default_factory=list)
    scan: ScanConfig = dc.field(default_factory=ScanConfig)

    @staticmethod
    def load(path: "str | Path", **overrides) -> "Scenario":
        return dc.replace(yaml_load_typed(schema=Scenario, filename=str(path)), **overrides)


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


def build_world(scenario: Scenario) -> World:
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
    plant.Finalize()
    scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(RenderEngineVtkParams(backend="EGL")))
    camera = builder.AddNamedSystem("scan_camera", _rgbd_sensor(scenario.scan.camera))
    builder.Connect(scene_graph.get_query_output_port(), camera.query_object_input_port())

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
    return World(diagram, plant, scene_graph, camera, gt, X_WO, label_to_part, scenario)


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
