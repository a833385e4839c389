"""Part meshes from completed clouds (the paper's step 8, second half).

Our own trained unsigned Neural Dual Contouring (``perception.meshing_net``; the paper's
pretrained NDC has no weights to be had here) beside Open3D's screened Poisson, ball
pivoting and alpha shapes, each selectable. The measured best is ``DEFAULT_MESHER``
(`drake-recon bench meshing`). Every mesher is blind to the cloud's frame and units.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import trimesh

from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError
from perception.meshing_net import UNDCNet
from perception.sampling import spacing

MESHERS = ("undc", "poisson", "ball_pivoting", "alpha_shape")
UNDC_WEIGHTS = MODELS_DIR / "meshing.pt"
DEFAULT_MESHER = "undc"
NORMAL_KNN = 20
POISSON_DEPTH = 8  # a 256^3 octree over the part: finer than the completion's point spacing
POISSON_TRIM = 0.05  # share of lowest-density vertices removed (Poisson closes open parts with a balloon)
# UNDC's grid for a panel (a door, a lid: a revolute part), finer than its default 56 cells: a thin door's two faces,
# 2-3 cm apart, then fall in separate cells. Re-meshing bench_full40's clouds (README, stop 39), a microwave door's
# inner face went from 0.30 covered to 0.93 and the mean interior coverage from 0.764 to 0.807 at an equal E_recon;
# the drawers, boxes whose faces stand far apart, lost coverage on finer grids (0.98 -> 0.90 at 72) and keep 56.
PANEL_RESOLUTION = 72


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(NORMAL_KNN))
    pcd.orient_normals_consistent_tangent_plane(NORMAL_KNN)
    return pcd


def mesh_cloud(points: np.ndarray, mesher: str = DEFAULT_MESHER, undc_weights: Path = UNDC_WEIGHTS, panel: bool = False) -> trimesh.Trimesh:
    """A triangle mesh through ``points`` (N, 3); an error names what went wrong instead of an empty mesh.
    ``panel``: the cloud is a revolute part's (a door, a lid), which UNDC meshes on its finer PANEL_RESOLUTION grid."""
    if mesher not in MESHERS:
        raise InputError(f"unknown mesher {mesher!r}; use one of {', '.join(MESHERS)}")
    points = np.asarray(points, float)
    if len(points) < 16:
        raise InputError(f"{len(points)} points are too few to mesh")
    if mesher == "undc":
        out = UNDCNet.load(undc_weights).mesh(points, PANEL_RESOLUTION if panel else None)
        if len(out.faces) == 0:
            raise InputError(f"undc found no surface in {len(points)} points")
        return out
    pcd = _cloud(points)
    h = spacing(points)
    if mesher == "poisson":
        mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=POISSON_DEPTH)
        density = np.asarray(density)
        mesh.remove_vertices_by_mask(density < np.quantile(density, POISSON_TRIM))
        # Poisson's surface reaches past the cloud's box; keep it within a few spacings of the points.
        lo, hi = points.min(0) - 3 * h, points.max(0) + 3 * h
        mesh = mesh.crop(o3d.geometry.AxisAlignedBoundingBox(lo, hi))
    elif mesher == "ball_pivoting":
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(pcd, o3d.utility.DoubleVector([1.5 * h, 3 * h, 6 * h]))
    else:
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_alpha_shape(pcd, 4 * h)
    out = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=True)
    if len(out.faces) == 0:
        raise InputError(f"{mesher} made no triangle from {len(points)} points")
    return out


def surface_samples(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly on the mesh's area (E_recon's samples)."""
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(points)
