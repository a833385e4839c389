"""The articulated twin: the reconstructed parts and fitted joints as SDFormat and URDF, and
its check by re-simulation.

Frames: the model frame is the simulation's world frame (z up, metres), so that the twin
loaded into the same world stands where the object stood. The body link sits at the origin
(welded to the world); every part's link sits on its fitted axis with the world's
orientation, its meshes in that link frame; joints move 0 (closed) to the observed range.
Collision geometry is a convex decomposition (V-HACD) of each mesh, so that hollow bodies
stay hollow instead of turning into one convex hull.
"""

from __future__ import annotations

import dataclasses as dc
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import trimesh
import trimesh.decomposition

from drake_recon.errors import InputError
from drake_recon.metrics import chamfer
from perception.meshing import surface_samples

TWIN_SDF, TWIN_URDF = "twin.sdf", "twin.urdf"
PART_MASS = 1.0  # kg; the scan says nothing of mass, and the joints' kinematics do not depend on it
DAMPING = 0.5  # N m s/rad or N s/m, so a released part settles
MAX_HULLS = 64  # per part: on a reconstructed cabinet 64 hulls fill 38 % of its box, 24 fill 56 % (2.4 s and 3.2 s)
VOXELS = 100_000  # V-HACD's voxel budget
CHECK_FRACTIONS = (0.0, 0.5, 1.0)  # of the fitted range, where the twin is compared with the object
CHECK_POINTS = 2048


@dc.dataclass
class TwinLink:
    name: str
    mesh: trimesh.Trimesh  # in the link frame
    origin: np.ndarray  # link frame origin in the world (on the axis); zeros for the body
    joint_type: str | None = None  # None for the body
    axis: np.ndarray | None = None
    upper: float = 0.0


def twin_links(body, parts) -> list[TwinLink]:
    links = [TwinLink("body", body.mesh.copy(), np.zeros(3))]
    for p in parts:
        origin = np.asarray(p.motion.origin, float)
        mesh = p.mesh.copy()
        mesh.apply_translation(-origin)
        links.append(TwinLink(p.name, mesh, origin, p.motion.type, np.asarray(p.motion.direction, float), float(p.motion.range)))
    return links


def convex_pieces(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh]:
    """V-HACD's decomposition (trimesh's binding); a mesh it cannot decompose keeps its hull."""
    try:
        pieces = [trimesh.Trimesh(**kw) for kw in trimesh.decomposition.convex_decomposition(
            mesh, maxConvexHulls=MAX_HULLS, resolution=VOXELS)]
    except Exception:  # V-HACD rejects degenerate input; the hull is the honest fallback
        pieces = []
    return [p for p in pieces if len(p.faces)] or [mesh.convex_hull]


def write_twin(body, parts, out: Path) -> Path:
    """Write ``out/twin.sdf``, ``out/twin.urdf`` and their meshes; returns ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "meshes").mkdir(exist_ok=True)
    links = twin_links(body, parts)
    files = {}
    for link in links:
        link.mesh.export(out / "meshes" / f"{link.name}.obj")
        pieces = convex_pieces(link.mesh)
        names = []
        for i, piece in enumerate(pieces):
            piece.export(out / "meshes" / f"{link.name}_collision_{i}.obj")
            names.append(f"meshes/{link.name}_collision_{i}.obj")
        files[link.name] = names
    _write_sdf(links, files, out / TWIN_SDF)
    _write_urdf(links, files, out / TWIN_URDF)
    return out


def _inertia(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """Centre and diagonal inertia of a box of PART_MASS spanning the mesh (a mesh from a scan need not be closed)."""
    lo, hi = mesh.bounds
    size = np.maximum(hi - lo, 1e-3)
    ixx, iyy, izz = (PART_MASS / 12 * (size[1] ** 2 + size[2] ** 2), PART_MASS / 12 * (size[0] ** 2 + size[2] ** 2),
                     PART_MASS / 12 * (size[0] ** 2 + size[1] ** 2))
    return (lo + hi) / 2, np.array([ixx, iyy, izz])


def _v(x) -> str:
    return " ".join(f"{float(c):.6g}" for c in x)


def _sub(parent, tag, text=None, **attrib):
    e = ET.SubElement(parent, tag, attrib)
    if text is not None:
        e.text = text
    return e


def _write_sdf(links: list[TwinLink], files: dict, path: Path) -> None:
    sdf = ET.Element("sdf", version="1.9")
    model = _sub(sdf, "model", name="twin")
    for link in links:
        el = _sub(model, "link", name=link.name)
        _sub(el, "pose", _v([*link.origin, 0, 0, 0]))
        c, I = _inertia(link.mesh)
        inertial = _sub(el, "inertial")
        _sub(inertial, "pose", _v([*c, 0, 0, 0]))
        _sub(inertial, "mass", f"{PART_MASS}")
        inertia = _sub(inertial, "inertia")
        for tag, value in zip(("ixx", "iyy", "izz", "ixy", "ixz", "iyz"), (*I, 0, 0, 0)):
            _sub(inertia, tag, f"{value:.6g}")
        visual = _sub(el, "visual", name="visual")
        _sub(_sub(_sub(visual, "geometry"), "mesh"), "uri", f"meshes/{link.name}.obj")
        for i, f in enumerate(files[link.name]):
            col = _sub(el, "collision", name=f"collision_{i}")
            _sub(_sub(_sub(col, "geometry"), "mesh"), "uri", f)
    weld = _sub(model, "joint", name="body_weld", type="fixed")
    _sub(weld, "parent", "world")
    _sub(weld, "child", "body")
    for link in links[1:]:
        j = _sub(model, "joint", name=f"{link.name}_joint", type=link.joint_type)
        _sub(j, "parent", "body")
        _sub(j, "child", link.name)
        axis = _sub(j, "axis")
        _sub(axis, "xyz", _v(link.axis), expressed_in="__model__")
        limit = _sub(axis, "limit")
        _sub(limit, "lower", "0")
        _sub(limit, "upper", f"{link.upper:.6g}")
        _sub(_sub(axis, "dynamics"), "damping", f"{DAMPING}")
    ET.indent(sdf)
    path.write_text('<?xml version="1.0"?>\n' + ET.tostring(sdf, encoding="unicode") + "\n")


def _write_urdf(links: list[TwinLink], files: dict, path: Path) -> None:
    robot = ET.Element("robot", name="twin")
    _sub(robot, "link", name="world")
    for link in links:
        el = _sub(robot, "link", name=link.name)
        c, I = _inertia(link.mesh)
        inertial = _sub(el, "inertial")
        _sub(inertial, "origin", xyz=_v(c), rpy="0 0 0")
        _sub(inertial, "mass", value=f"{PART_MASS}")
        _sub(inertial, "inertia", ixx=f"{I[0]:.6g}", iyy=f"{I[1]:.6g}", izz=f"{I[2]:.6g}", ixy="0", ixz="0", iyz="0")
        _sub(_sub(_sub(el, "visual"), "geometry"), "mesh", filename=f"meshes/{link.name}.obj")
        for f in files[link.name]:
            _sub(_sub(_sub(el, "collision"), "geometry"), "mesh", filename=f)
    weld = _sub(robot, "joint", name="body_weld", type="fixed")
    _sub(weld, "parent", link="world")
    _sub(weld, "child", link="body")
    for link in links[1:]:
        j = _sub(robot, "joint", name=f"{link.name}_joint", type=link.joint_type)
        _sub(j, "parent", link="body")
        _sub(j, "child", link=link.name)
        _sub(j, "origin", xyz=_v(link.origin), rpy="0 0 0")  # the body's frame is the world's
        _sub(j, "axis", xyz=_v(link.axis))
        _sub(j, "limit", lower="0", upper=f"{link.upper:.6g}", effort="100", velocity="1")
        _sub(j, "dynamics", damping=f"{DAMPING}")
    ET.indent(robot)
    path.write_text('<?xml version="1.0"?>\n' + ET.tostring(robot, encoding="unicode") + "\n")


def load_twin(path: Path):
    """A fresh MultibodyPlant with the twin (strict parsing: a warning is an error); returns (plant, context)."""
    from pydrake.multibody.parsing import Parser
    from pydrake.multibody.plant import MultibodyPlant

    plant = MultibodyPlant(0.0)
    parser = Parser(plant)
    parser.SetStrictParsing()
    try:
        parser.AddModels(str(path))
    except RuntimeError as e:
        raise InputError(f"the twin {path} does not load cleanly in Drake: {str(e).splitlines()[0]}") from e
    plant.Finalize()
    return plant, plant.CreateDefaultContext()


def check_twin(twin_dir: Path, parts, truth) -> dict:
    """Load ``twin.sdf`` (and ``twin.urdf``) into fresh plants, drive each joint through CHECK_FRACTIONS of its range,
    and compare the posed twin with the ground-truth object posed the same way (CD x1e3, object's normalised frame)."""
    rows = {}
    plant, context = load_twin(twin_dir / TWIN_SDF)
    load_twin(twin_dir / TWIN_URDF)  # both files must load
    world = truth.world
    gt_context = world.diagram.CreateDefaultContext()
    rest = world.link_poses(gt_context)
    twin_meshes = {b: trimesh.load(twin_dir / "meshes" / f"{b}.obj", force="mesh", process=False)
                   for b in ["body"] + [p.name for p in parts]}
    rng = np.random.default_rng(0)
    for f in CHECK_FRACTIONS:
        q_gt, q = {}, plant.GetPositions(context)
        for p in parts:
            q[plant.GetJointByName(f"{p.name}_joint").position_start()] = f * p.motion.range
            if p.true_part is not None:
                j = truth.gt.parts[p.true_part].joint
                q_gt[truth.gt.parts[p.true_part].name] = float(np.clip(j.lower + f * p.motion.range, j.lower, j.upper))
        plant.SetPositions(context, q)
        world.set_joint_positions(gt_context, q_gt)
        posed = world.link_poses(gt_context)
        gt_meshes = [m.copy().apply_transform(X @ np.linalg.inv(X0)) for m, X, X0 in zip(truth.meshes, posed, rest)]
        twin = []
        for name, mesh in twin_meshes.items():
            X = plant.EvalBodyPoseInWorld(context, plant.GetBodyByName(name)).GetAsMatrix4()
            twin.append(mesh.copy().apply_transform(X))
        a = truth.norm(surface_samples(trimesh.util.concatenate(twin), CHECK_POINTS, seed=int(rng.integers(2**31))))
        b = truth.norm(surface_samples(trimesh.util.concatenate(gt_meshes), CHECK_POINTS, seed=int(rng.integers(2**31))))
        rows[f"cd_at_{int(round(f * 100))}"] = chamfer(a, b) * 1e3
    return {"twin_cd": float(np.mean(list(rows.values()))), **rows, "sdf": str(twin_dir / TWIN_SDF), "urdf": str(twin_dir / TWIN_URDF),
            "loads_without_warnings": True}
