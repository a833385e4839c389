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
from scipy.spatial import cKDTree

from drake_recon.config import MODELS_DIR
from drake_recon.errors import InputError
from perception.meshing_net import UNDCNet
from perception.sampling import spacing
from perception.scanning import Scan

MESHERS = ("undc", "poisson", "ball_pivoting", "alpha_shape")
UNDC_WEIGHTS = MODELS_DIR / "meshing.pt"
DEFAULT_MESHER = "undc"
NORMAL_KNN = 20
POISSON_DEPTH = 8  # a 256^3 octree over the part: finer than the completion's point spacing
POISSON_TRIM = 0.05  # share of lowest-density vertices removed (Poisson closes open parts with a balloon)
# UNDC's grid for a panel (a door, a lid: a revolute part), finer than its default 56 cells: a thin door's two faces,
# 2-3 cm apart, then fall in separate cells. Re-meshing bench_full40's clouds (benchmarks/HISTORY.md, stop 39), a microwave door's
# inner face went from 0.30 covered to 0.93 and the mean interior coverage from 0.764 to 0.807 at an equal E_recon;
# the drawers, boxes whose faces stand far apart, lost coverage on finer grids (0.98 -> 0.90 at 72) and keep 56.
PANEL_RESOLUTION = 72
# UNDC's grid for a static body, plated and carved as the loop makes it. Re-meshing bench_full77's 14 bodies (stop 60):
# E_recon CD (16 draws) 1.696 at 56 cells, 1.689 at 64, 1.700 at 72; the body's share of the interior covered 0.524,
# 0.537, 0.535 (table 0: 0.393 -> 0.456 at 64).
BODY_RESOLUTION = 64
# m; the alpha shape's radius over a door's inner fittings, about their spacing (0.023-0.036 m on 14 doors of 11
# training fridges). UNDC, their points in the door's cloud, meshes little of them (a fridge door's bins, 100-700
# points); on those 14 doors their alpha shape beside gained 0.057 of the door's interior covered at a CD 0.006 lower,
# and at 4 spacings (``mesh_cloud``'s default) spanned past the bins, CD 0.028 higher (stop 64).
FITTINGS_ALPHA = 0.04
# Which grid a cloud is meshed on: a drawer's or a box's (UNDC's default), a panel's (a door, a lid), a static body's.
RESOLUTIONS = {"part": None, "panel": PANEL_RESOLUTION, "body": BODY_RESOLUTION}


def _cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(NORMAL_KNN))
    pcd.orient_normals_consistent_tangent_plane(NORMAL_KNN)
    return pcd


def mesh_cloud(points: np.ndarray, mesher: str = DEFAULT_MESHER, undc_weights: Path = UNDC_WEIGHTS, kind: str = "part",
               alpha: float | None = None) -> trimesh.Trimesh:
    """A triangle mesh through ``points`` (N, 3); an error names what went wrong instead of an empty mesh.
    ``kind`` (``RESOLUTIONS``): the cloud is a drawer's or a box's ("part"), a revolute part's ("panel": a door, a lid)
    or a static body's ("body"); UNDC meshes each on its own grid. ``alpha``: the alpha shape's radius, by default
    four of the cloud's spacings."""
    if mesher not in MESHERS:
        raise InputError(f"unknown mesher {mesher!r}; use one of {', '.join(MESHERS)}")
    if kind not in RESOLUTIONS:
        raise ValueError(f"unknown kind of cloud {kind!r}; use one of {', '.join(RESOLUTIONS)}")
    points = np.asarray(points, float)
    if len(points) < 16:
        raise InputError(f"{len(points)} points are too few to mesh")
    if mesher == "undc":
        out = UNDCNet.load(undc_weights).mesh(points, RESOLUTIONS[kind])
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
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_alpha_shape(pcd, alpha or 4 * h)
    out = trimesh.Trimesh(np.asarray(mesh.vertices), np.asarray(mesh.triangles), process=True)
    if len(out.faces) == 0:
        raise InputError(f"{mesher} made no triangle from {len(points)} points")
    return out


def with_measured(completed: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """A moving part's mesher input: its completed cloud with the measured points it left out, those farther than its
    own spacing from every completed point. The completion's 4,096 points over a whole part miss what is small (a
    fridge door's handle: 283 scanned points, 4 completed). Offline on bench_full77's 17 network parts (CD 8 draws,
    EMD 2, the part's own interior coverage): 0.436 / 2.80 / 0.938 as completed, 0.424 / 2.71 / 0.941 with these
    points, 0.422 / 2.83 / 0.933 with every measured point (doors lost coverage; in the loop, runs/bench_full80,
    interior coverage 0.922 -> 0.919). The static body, completed from four draws, gained nothing (14 bodies, E_recon
    CD 1.778 -> 1.779, uncarved) and is meshed from its completion alone."""
    lost = cKDTree(completed).query(measured)[0] > spacing(completed)
    return np.concatenate([completed, measured[lost]])


# m along a face's normal: a mesh face this far in front of every return of its cell of a view was seen through
# (``carved``); two to three times the sensor's noise at the views' 2-3 m.
FREE_MARGIN = 0.02


def carved(mesh: trimesh.Trimesh, scans: list[Scan], margin: float = FREE_MARGIN) -> tuple[trimesh.Trimesh, str]:
    """``mesh`` (the scans' frame) without the faces that a view of ``scans`` saw through at their centres, ``margin``
    along their normals (``Scan.seen_through``): surfaces the completion put where a camera saw free space, as sheets
    under a table's drawers that its views saw past, into nothing within range. Says what it did."""
    through = np.zeros(len(mesh.faces), bool)
    for scan in scans:
        through |= scan.seen_through(mesh.triangles_center, margin, mesh.face_normals)
    if through.all():
        raise InputError("every face of the mesh lies where the cameras saw free space")
    share = mesh.area_faces[through].sum() / mesh.area
    return mesh.submesh([np.flatnonzero(~through)], append=True), f"{share:.1%} of the area carved away (seen through by a camera)"


def surface_samples(mesh: trimesh.Trimesh, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly on the mesh's area (E_recon's samples)."""
    points, _ = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(points)


# The static body's and the parts' walls as plates (``as_plates``; normalised units). The completion blurs a wall's
# two faces into one band and UNDC meshes one sheet inside it (bench_full48's bodies: the true exterior lay a median
# 0.004-0.015 from the mesh), while the scans saw one face of most walls, and both faces of some, to a median 0.003
# (stop 38).
WALL_REACH = 0.06  # farthest apart the two faces of one wall are looked for in the scanned cloud
WALL_LATERAL = 0.005  # the opposite face's point lies this close to the line along the first point's normal
WALL_MIN = 0.002  # thinner than any wall: opposite normals nearer than this are one face's noise
WALL_OPPOSITE = -0.9  # cosine below which two scanned normals face opposite ways: a wall's two faces
WALL_MIN_PAIRS = 50  # scanned points with an opposite face behind them, for a measured thickness
WALL_NEIGHBOURS = 128  # scanned points looked at for each one's opposite face
PLATE_REACH = 0.02  # a mesh face takes the plane of the scanned points within this of its centre
PLATE_ALIGN = 0.8  # |cosine| between a mesh face's normal and a scanned normal of the same plane
PLATE_SNAP = 0.75  # of the thickness: a mesh face farther from a scanned plane is another face's sheet, or another wall's
PLATE_NEIGHBOURS = 32  # scanned points looked at for each mesh face's plane
# of the thickness: a copy with no completed point this near lies where the network put no material (past a thin
# shelf's or a rim's back); on bench_full48's bodies 0.7 kept most of the coverage at a lower CD and EMD than none.
PLATE_SUPPORT = 0.7
# of the thickness: a mesh face this near a copy's place is the wall's other face already, and takes the copy's plane.
# A copy beside it (left out only within 0.15) cost 14 training objects' bodies 0.6 of EMD (x1e2) for 0.012 of coverage.
PLATE_STAND_IN = 1 / 3


def wall_thickness(points: np.ndarray, normals: np.ndarray) -> float | None:
    """The walls' thickness seen in a scanned cloud (normals facing out of the surface): the median distance from a
    point to the nearest point behind it whose normal faces the other way; None where too few such pairs were seen."""
    d, idx = cKDTree(points).query(points, min(WALL_NEIGHBOURS, len(points)), distance_upper_bound=WALL_REACH)
    found = np.isfinite(d)
    idx = np.where(found, idx, 0)
    v = points[:, None] - points[idx]
    along = np.einsum("nkd,nd->nk", v, normals)
    lateral = np.linalg.norm(v - along[..., None] * normals[:, None], axis=-1)
    opposite = found & (np.einsum("nkd,nd->nk", normals[idx], normals) < WALL_OPPOSITE) & (along > WALL_MIN) & (lateral < WALL_LATERAL)
    seen = opposite.any(1)
    if seen.sum() < WALL_MIN_PAIRS:
        return None
    return float(np.median(np.where(opposite, along, np.inf)[seen].min(1)))


def as_plates(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray, completed: np.ndarray, T_N: np.ndarray) -> tuple[trimesh.Trimesh, str]:
    """A static body's or a part's ``mesh`` with its walls given their scanned faces and thickness: a mesh face with scanned
    points of its plane nearby (``points``, ``normals`` facing out; the mesh's frame) moves onto them, and a copy of it
    goes the measured wall thickness behind them, or onto the opposite face where the scans saw both. A copy is left
    out where the mesh already has it (a face within a third of the thickness, which then moves onto the copy's plane)
    and where the ``completed`` cloud the mesh was made from has no point near it; other faces no scan saw stay.
    ``T_N`` (4x4) takes the mesh's frame to the object's normalised frame, in whose units the walls are measured.
    Says what it did."""
    R = T_N[:3, :3]
    normals = np.asarray(normals, float) @ R.T
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    mesh_n = mesh.copy().apply_transform(T_N)
    plated, how = _plates(mesh_n, np.asarray(points, float) @ R.T + T_N[:3, 3], normals, np.asarray(completed, float) @ R.T + T_N[:3, 3])
    return plated.apply_transform(np.linalg.inv(T_N)), how


def network_mesh(completed: np.ndarray, points: np.ndarray, normals: np.ndarray, kind: str, T_N: np.ndarray,
                 mesher: str = DEFAULT_MESHER, scans: list[Scan] = (), fittings: np.ndarray = ()) -> tuple[trimesh.Trimesh, str]:
    """The mesh the loop makes of a network's ``completed`` cloud (world frame) of a ``kind`` (``RESOLUTIONS``) whose
    scanned cloud is ``points``, ``normals``: a moving part's with the measured points its completion left out
    (``with_measured``), a static body's from its completion alone and carved by the free space ``scans`` saw; the
    walls of both as plates. A door's inner ``fittings`` (``cloud_update.door_fittings``, in ``completed`` too) get an
    alpha shape of their own as well. One place, so that ``benchmarks/bench_remesh.py`` meshes as the loop does. Says
    what it did."""
    cloud = completed if kind == "body" else with_measured(completed, points)
    mesh, plates = as_plates(mesh_cloud(cloud, mesher, kind=kind), points, normals, cloud, T_N)
    if len(fittings):
        try:
            mesh = trimesh.util.concatenate([mesh, mesh_cloud(fittings, "alpha_shape", alpha=FITTINGS_ALPHA)])
            plates = f"{plates}; its fittings' {len(fittings)} points also as an alpha shape"
        except InputError as e:  # too few, or too far apart for a triangle
            plates = f"{plates}; its fittings not meshed on their own ({e})"
    if kind != "body":
        return mesh, f"meshed with {len(cloud) - len(completed)} measured points it left out; {plates}"
    mesh, carving = carved(mesh, scans)
    return mesh, f"{plates}; {carving}"


def _plates(mesh: trimesh.Trimesh, points: np.ndarray, normals: np.ndarray, completed: np.ndarray) -> tuple[trimesh.Trimesh, str]:
    t = wall_thickness(points, normals)
    if t is None:
        return mesh, "one sheet a wall (too few walls seen from both sides to measure their thickness)"
    n, c = mesh.face_normals, mesh.triangles_center
    h_front, h_back = _heights(c, n, points, normals, PLATE_REACH, lambda cos: cos > PLATE_ALIGN, lambda cos: cos < -PLATE_ALIGN)
    h_front, h_back = (np.where(np.abs(h) < PLATE_SNAP * t, h, np.nan) for h in (h_front, h_back))
    # The face's plane: its front's (normal along n) if seen, unless it already stands on its back's, as a sheet whose
    # normals point into the wall does; the copy lies on the other plane, or the thickness beyond the one.
    front = np.isfinite(h_front) & ~((np.abs(h_back) < PLATE_STAND_IN * t) & (np.abs(h_back) < np.abs(h_front)))
    onto = np.where(front, h_front, h_back)
    behind = np.where(front, np.where(np.isfinite(h_back), h_back, h_front - t), np.where(np.isfinite(h_front), h_front, h_back + t))
    seen = np.isfinite(onto)
    target = c + np.nan_to_num(behind)[:, None] * n
    absent = cKDTree(surface_samples(mesh, int(np.clip(mesh.area / (t / 6) ** 2, 1000, 500_000)))).query(target)[0] > PLATE_STAND_IN * t
    supported = cKDTree(completed).query(target)[0] < PLATE_SUPPORT * t
    copy = seen & absent & supported
    skipped, stand_in = seen & ~absent, np.full(len(n), np.nan)
    stand_in[~seen] = _heights(c[~seen], n[~seen], target[skipped], n[skipped], PLATE_STAND_IN * t, lambda cos: np.abs(cos) > PLATE_ALIGN)[0]
    first = _displaced(mesh, np.nan_to_num(np.where(seen, onto, stand_in))[:, None] * n, np.ones(len(n), bool))
    second = _displaced(mesh, np.nan_to_num(behind)[:, None] * n, copy)
    how = (f"walls as plates {t:.3f} thick (normalised): {seen.mean():.0%} of the faces on their scanned plane, {copy.mean():.0%} "
           f"given a second face, {np.isfinite(stand_in).mean():.0%} moved onto the second face they stand in for")
    return trimesh.util.concatenate([first, second]), how


def _heights(centres: np.ndarray, normals: np.ndarray, points: np.ndarray, point_normals: np.ndarray, reach: float, *facings) -> list[np.ndarray]:
    """Per face (``centres``, ``normals``) and per test in ``facings`` (of the cosine between a point's normal and the
    face's), the median height along the face's normal of the ``points`` within ``reach`` that pass it; NaN: none."""
    if not len(points):
        return [np.full(len(centres), np.nan) for _ in facings]
    d, idx = cKDTree(points).query(centres, min(PLATE_NEIGHBOURS, len(points)), distance_upper_bound=reach)
    near = np.isfinite(d)
    idx = np.where(near, idx, 0)
    cos = np.einsum("fkd,fd->fk", point_normals[idx], normals)
    height = np.einsum("fkd,fd->fk", points[idx] - centres[:, None], normals)
    return [np.ma.median(np.ma.masked_array(height, ~(near & f(cos))), 1).filled(np.nan) for f in facings]


def _displaced(mesh: trimesh.Trimesh, face_shift: np.ndarray, keep: np.ndarray) -> trimesh.Trimesh:
    """The ``keep`` faces of ``mesh``, each vertex moved by the mean shift of its kept faces (a shift along a face's
    normal does not depend on which way the normal points, so an unoriented sheet's faces agree)."""
    faces = mesh.faces[keep]
    shift, count = np.zeros_like(mesh.vertices), np.zeros(len(mesh.vertices))
    np.add.at(shift, faces.ravel(), np.repeat(face_shift[keep], 3, axis=0))
    np.add.at(count, faces.ravel(), 1)
    out = trimesh.Trimesh(mesh.vertices + shift / np.maximum(count, 1)[:, None], faces, process=False)
    out.remove_unreferenced_vertices()
    return out
