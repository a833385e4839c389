"""Import an existing URDF/SDF articulated object (PartNet-Mobility's ``mobility.urdf`` included).

Drake's own parser reads the file and poses it; we only check what it would report
poorly (a broken file, no links, missing meshes), group the links into parts (a movable
joint starts a part, fixed joints merge), move the object onto the floor at a chosen
height, and hand it to the same writer as the generated objects.
"""

from __future__ import annotations

import logging
import warnings
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import trimesh
from pydrake.geometry import Mesh, Role, SceneGraph
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

from drake_recon.errors import InputError
from drake_recon.objects.builders import BODY_COLOR, PART_COLORS
from drake_recon.objects.model import ArticulatedObject, Joint, Part

DEFAULT_HEIGHT = {"storage": 1.0, "table": 0.75, "refrigerator": 1.7, "microwave": 0.3, "dishwasher": 0.85,
                  "oven": 0.9, "trashcan": 0.6}
FRONTS = {"+x": 0.0, "+y": -90.0, "-x": 180.0, "-y": 90.0}  # yaw that turns the named axis onto +x
_MOVABLE = ("revolute", "prismatic")


class NoMovablePartWarning(UserWarning):
    pass


def import_object(path: str | Path, height: float | None = None, category: str | None = None,
                  up: str = "z", front: str = "+x") -> ArticulatedObject:
    path = Path(path)
    _check_file(path)
    if height is None:
        height = DEFAULT_HEIGHT.get(category, 1.0)
    if height <= 0:
        raise InputError(f"--height must be positive, got {height}")
    if up not in ("z", "y") or front not in FRONTS:
        raise InputError(f"--up must be z or y and --front one of {', '.join(FRONTS)}")

    plant = MultibodyPlant(0.0)
    scene_graph = SceneGraph()
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    drake_log = logging.getLogger("drake")
    level = drake_log.level
    drake_log.setLevel(logging.ERROR)  # PartNet-Mobility repeats visual names; Drake renames them, as we want
    try:
        instances = Parser(plant).AddModels(str(path))
    except Exception as e:  # Drake raises RuntimeError with a multi-line message
        raise InputError(f"{path} does not parse: {str(e).strip().splitlines()[0]}") from e
    finally:
        drake_log.setLevel(level)
    bodies = [plant.get_body(i) for inst in instances for i in plant.GetBodyIndices(inst)]
    children = {plant.get_joint(j).child_body().index() for inst in instances for j in plant.GetJointIndices(inst)}
    roots = [b for b in bodies if b.index() not in children]
    if len(roots) > 1:
        raise InputError(f"{path}: expected one root link, found {', '.join(b.name() for b in roots)}")
    if roots:  # PartNet-Mobility leaves its root link `base` floating: weld it
        plant.WeldFrames(plant.world_frame(), roots[0].body_frame())
    plant.Finalize()
    context = plant.CreateDefaultContext()

    joints = [plant.get_joint(j) for inst in instances for j in plant.GetJointIndices(inst)]
    movable = [j for j in joints if _kind(j) in _MOVABLE]
    for j in movable:  # rest (closed) at the lower limit
        lo, hi = _limits(j)
        q = plant.GetPositions(context)
        q[j.position_start()] = lo
        plant.SetPositions(context, q)

    # Object frame: the source frame turned z-up and front to +x (scale and floor come below).
    R = _rotation(up, front)
    owner = _part_owner(plant, bodies, movable)
    inspector = scene_graph.model_inspector()
    meshes: dict[str, list[trimesh.Trimesh]] = {}
    for body in bodies:
        X_WB = plant.EvalBodyPoseInWorld(context, body).GetAsMatrix4()
        for gid in inspector.GetGeometries(plant.GetBodyFrameIdOrThrow(body.index()), Role.kIllustration):
            shape = inspector.GetShape(gid)
            if not isinstance(shape, Mesh):
                continue
            m = trimesh.load(shape.source().path(), force="mesh", process=False)
            m.apply_scale(shape.scale3())
            m.apply_transform(R @ X_WB @ inspector.GetPoseInFrame(gid).GetAsMatrix4())
            meshes.setdefault(owner[body.index()], []).append(m)
    if not meshes:
        raise InputError(f"{path}: no link carries a visual mesh")

    allv = np.concatenate([m.vertices for ms in meshes.values() for m in ms])
    lo, hi = allv.min(0), allv.max(0)
    s = height / float(hi[2] - lo[2])
    shift = -np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]]) * s
    T = np.eye(4)
    T[:3, :3] *= s
    T[:3, 3] = shift

    parts = []
    names = sorted(meshes, key=lambda n: (n != "body", n))
    for k, name in enumerate(names):
        pieces = {}
        for i, m in enumerate(meshes[name]):
            m.apply_transform(T)
            pieces[f"piece{i:02d}"] = m
        joint, kind = None, "static"
        if name != "body":
            j = next(j for j in movable if j.child_body().name() == name)
            joint, kind = _joint(plant, context, j, R, s, shift, height)
        parts.append(Part(name, kind, {}, BODY_COLOR if name == "body" else PART_COLORS[(k - 1) % len(PART_COLORS)], joint, meshes=pieces))
    if not any(p.is_moving for p in parts):
        warnings.warn(f"{path} has no movable joint: the object loads as one static body", NoMovablePartWarning, stacklevel=2)
    X_OS = np.eye(4)
    X_OS[:3, :3], X_OS[:3, 3] = R[:3, :3], shift
    return ArticulatedObject(category=category or "imported", seed=None, parts=parts, source=str(path.resolve()), scale=s, X_OS=X_OS)


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise InputError(f"no such file: {path}")
    if path.suffix.lower() not in (".urdf", ".sdf"):
        raise InputError(f"{path}: expected a .urdf or .sdf file")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise InputError(f"{path} does not parse: {e}") from e
    if next(root.iter("link"), None) is None:
        raise InputError(f"{path} has no links")
    uris = [m.get("filename") for m in root.iter("mesh") if m.get("filename")] + \
           [u.text.strip() for m in root.iter("mesh") for u in m.iter("uri") if u.text]
    for uri in uris:
        rel = uri.removeprefix("file://")
        if rel.startswith("package://"):
            raise InputError(f"{path}: mesh {uri} uses package://, which needs a package map; use relative paths")
        if not (path.parent / rel).is_file():
            raise InputError(f"{path}: mesh {uri} is missing")


def _kind(joint) -> str:
    t = joint.type_name()
    return "revolute" if t in ("revolute", "continuous") else t


def _limits(joint) -> tuple[float, float]:
    lo, hi = float(joint.position_lower_limits()[0]), float(joint.position_upper_limits()[0])
    if not np.isfinite(lo) or not np.isfinite(hi):  # continuous joints: a quarter turn from where it stands
        lo = 0.0 if not np.isfinite(lo) else lo
        hi = lo + np.pi / 2
    return lo, hi


def _part_owner(plant, bodies, movable) -> dict:
    """Body index -> part name: the child link of the nearest movable joint above it, or "body"."""
    starts = {j.child_body().index(): j.child_body().name() for j in movable}
    parent_of = {}
    for ji in plant.GetJointIndices():
        j = plant.get_joint(ji)
        parent_of[j.child_body().index()] = j.parent_body().index()
    owner = {}
    for b in bodies:
        i = b.index()
        while i not in starts and i in parent_of:
            i = parent_of[i]
        owner[b.index()] = starts.get(i, "body")
    return owner


def _rotation(up: str, front: str) -> np.ndarray:
    R = np.eye(4)
    if up == "y":
        R = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
    return trimesh.transformations.rotation_matrix(np.deg2rad(FRONTS[front]), [0, 0, 1]) @ R


def _joint(plant, context, j, R, s, shift, height) -> tuple[Joint, str]:
    X_WF = j.frame_on_parent().CalcPoseInWorld(context).GetAsMatrix4()
    X_WM = j.frame_on_child().CalcPoseInWorld(context).GetAsMatrix4()
    axis_F = np.asarray(j.revolute_axis() if _kind(j) == "revolute" else j.translation_axis())
    axis = R[:3, :3] @ X_WF[:3, :3] @ axis_F
    origin = (R[:3, :3] @ X_WM[:3, 3] + R[:3, 3]) * s + shift
    lo, hi = _limits(j)
    rng = hi - lo if _kind(j) == "revolute" else (hi - lo) * s
    damping = float(j.default_damping()) if hasattr(j, "default_damping") else 0.0
    joint = Joint(_kind(j), origin=tuple(map(float, origin)), axis=tuple(map(float, axis / np.linalg.norm(axis))), lower=0.0, upper=float(rng),
                  damping=damping, friction=0.0)
    if _kind(j) == "prismatic":
        kind = "drawer" if abs(axis[0]) > 0.7 else "sliding_door"
    else:
        kind = "lid" if abs(axis[2]) < 0.5 and origin[2] > 0.7 * height else "door"
    return joint, kind
