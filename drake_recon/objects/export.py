"""Writes an object folder: ``object.sdf``, ``meshes/*.obj`` and ``object.json``.

Each link's frame sits on its joint axis (the static body's at the object origin), so the
joint pose is the identity and its axis reads directly in the object frame.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import trimesh

from drake_recon.objects.builders import CONTENT_COLOR, HANDLE_COLOR, PANEL_DENSITY
from drake_recon.objects.ground_truth import GroundTruth, ground_truth_of
from drake_recon.objects.model import ArticulatedObject, Box, Part

DENSITY = PANEL_DENSITY  # kg/m^3, wood and sheet-metal panels on average
SDF_NAME, JSON_NAME = "object.sdf", "object.json"


def write_object(obj: ArticulatedObject, out: Path, split: str | None = None) -> GroundTruth:
    out = Path(out)
    (out / "meshes").mkdir(parents=True, exist_ok=True)
    mesh_files: dict[str, list[str]] = {}
    model = ET.Element("model", name=f"{obj.category}_{obj.seed if obj.seed is not None else 'imported'}")
    for part in obj.parts:
        origin = np.asarray(part.joint.origin if part.joint else (0.0, 0.0, 0.0), float)
        mesh_files[part.name] = _write_meshes(part, origin, out)
        model.append(_link(part, origin, mesh_files[part.name], imported=part.meshes is not None))
    for part in obj.moving_parts:
        model.append(_joint(part))
    sdf = ET.Element("sdf", version="1.9")
    sdf.append(model)
    ET.indent(sdf)
    (out / SDF_NAME).write_text('<?xml version="1.0"?>\n' + ET.tostring(sdf, encoding="unicode") + "\n")
    gt = ground_truth_of(obj, mesh_files, split)
    gt.save(out / JSON_NAME)
    return gt


def _write_meshes(part: Part, origin: np.ndarray, out: Path) -> list[str]:
    files = []
    for group, mesh in part.group_meshes().items():
        m = mesh.copy()
        m.apply_translation(-origin)
        m.unmerge_vertices()  # flat shading: each face gets its own normals (Drake's VTK needs them)
        rel = f"meshes/{part.name}_{group}.obj"
        (out / rel).write_text(trimesh.exchange.obj.export_obj(m, include_normals=True, include_texture=False, digits=6))
        files.append(rel)
    return files


def _link(part: Part, origin: np.ndarray, files: list[str], imported: bool) -> ET.Element:
    link = ET.Element("link", name=part.name)
    _sub(link, "pose", _vec(origin) + " 0 0 0")
    mass, com, inertia = _inertia(part)
    inertial = ET.SubElement(link, "inertial")
    _sub(inertial, "pose", _vec(com - origin) + " 0 0 0")
    _sub(inertial, "mass", f"{mass:.6g}")
    I = ET.SubElement(inertial, "inertia")
    for k, (a, c) in {"ixx": (0, 0), "ixy": (0, 1), "ixz": (0, 2), "iyy": (1, 1), "iyz": (1, 2), "izz": (2, 2)}.items():
        _sub(I, k, f"{inertia[a, c]:.6g}")
    for rel in files:
        group = Path(rel).stem.removeprefix(part.name + "_")
        vis = ET.SubElement(link, "visual", name=f"{group}_visual")
        _sub(ET.SubElement(ET.SubElement(vis, "geometry"), "mesh"), "uri", rel)
        color = _group_color(part, group)
        mat = ET.SubElement(vis, "material")
        _sub(mat, "diffuse", f"{color[0]:.3f} {color[1]:.3f} {color[2]:.3f} 1")
        if imported:  # Drake collides with a mesh's convex hull, so each imported piece is its own hull
            col = ET.SubElement(link, "collision", name=f"{group}_collision")
            _sub(ET.SubElement(ET.SubElement(col, "geometry"), "mesh"), "uri", rel)
    for i, prim in enumerate(part.primitives()):
        col = ET.SubElement(link, "collision", name=f"c{i}")
        center = np.asarray(prim.center) - origin
        geo = ET.SubElement(col, "geometry")
        if isinstance(prim, Box):
            _sub(col, "pose", _vec(center) + " 0 0 0")
            _sub(ET.SubElement(geo, "box"), "size", _vec(prim.size))
        else:
            rpy = {"x": "0 1.5707963 0", "y": "1.5707963 0 0", "z": "0 0 0"}[prim.axis]
            _sub(col, "pose", _vec(center) + " " + rpy)
            cyl = ET.SubElement(geo, "cylinder")
            _sub(cyl, "radius", f"{prim.radius:.6g}")
            _sub(cyl, "length", f"{prim.length:.6g}")
    return link


def _joint(part: Part) -> ET.Element:
    j = part.joint
    joint = ET.Element("joint", name=f"{part.name}_joint", type=j.type)
    _sub(joint, "parent", j.parent)
    _sub(joint, "child", part.name)
    axis = ET.SubElement(joint, "axis")
    _sub(axis, "xyz", _vec(j.axis))
    limit = ET.SubElement(axis, "limit")
    _sub(limit, "lower", f"{j.lower:.6g}")
    _sub(limit, "upper", f"{j.upper:.6g}")
    dyn = ET.SubElement(axis, "dynamics")
    _sub(dyn, "damping", f"{j.damping:.6g}")
    _sub(dyn, "friction", f"{j.friction:.6g}")
    if j.spring > 0:
        _sub(dyn, "spring_reference", "0")
        _sub(dyn, "spring_stiffness", f"{j.spring:.6g}")
    return joint


def _inertia(part: Part) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass, centre of mass and inertia about it, summed over solid pieces (parallel axes)."""
    pieces = [p.mesh() for p in part.primitives()] if part.meshes is None else \
        [trimesh.creation.box(extents=np.maximum(m.extents, 0.01), transform=trimesh.transformations.translation_matrix(m.bounds.mean(0)))
         for m in part.meshes.values()]
    masses, coms, inertias = [], [], []
    for m in pieces:
        m.density = DENSITY
        masses.append(max(m.mass, 1e-4))
        coms.append(m.center_mass)
        inertias.append(m.moment_inertia)
    masses = np.array(masses)
    com = (np.array(coms) * masses[:, None]).sum(0) / masses.sum()
    I = np.zeros((3, 3))
    for mi, ci, Ii in zip(masses, coms, inertias):
        d = ci - com
        I += Ii + mi * (d @ d * np.eye(3) - np.outer(d, d))
    return float(masses.sum()), com, I


def _group_color(part: Part, group: str):
    return {"handle": HANDLE_COLOR, "contents": CONTENT_COLOR}.get(group, part.color)


def _sub(parent: ET.Element, tag: str, text: str) -> ET.Element:
    e = ET.SubElement(parent, tag)
    e.text = text
    return e


def _vec(v) -> str:
    return " ".join(f"{float(x) + 0.0:.6g}" for x in v)
