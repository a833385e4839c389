"""The paper's mobile scan: a front view, a box estimate, two side views, one fused cloud.

Depth and label images come from Drake's VTK renderer through the scene graph's
``QueryObject`` at any camera pose, the way a head camera sees the world once the robot
has driven there. Each point carries its ground-truth part (from the label image) and an
``interior`` flag: the point lies on a surface that no camera on a dome around the object
sees with every part closed, through a slit not counted (DESIGN.md section 5).
"""

from __future__ import annotations

import dataclasses as dc
from pathlib import Path

import numpy as np
import open3d as o3d
from pydrake.math import RigidTransform
from scipy.ndimage import minimum_filter
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from drake_recon.config import ScanConfig
from drake_recon.errors import InputError
from drake_recon.world import World
from perception.sampling import farthest_point_indices

MIN_POINTS = 200  # a fused scan with fewer valid points is reported as empty
SIDE_NEIGHBOURS = 16  # dome points per scan point checked for a view from the point's side
SAME_SIDE = 0.2  # cosine between a point's normal and a dome view direction: that view saw this face
SAME_FACE = 0.004  # m; a dome point this close lies on the same face (the thinnest wall is 8 mm)
HIDDEN_PIXEL = 8  # C0's depth buffer for hidden_at_rest: 8 x 8 camera pixels a cell (8,192 points leave finer cells empty)
HIDDEN_MARGIN = 0.02  # m behind C0's surface on the line of sight: hidden at rest
# A dome pixel with a surface nearer by SLIT_DEPTH within SLIT_PX pixels on both sides of it (across a
# row or a column) looks through a slit; what is seen only so is not seen: through the 3 mm clearance
# between a closed door and its carcass (a pixel or two wide), a microwave's dome cameras saw stripes of
# its cavity floor, 198 of 591 floor points of its C1. One side is an edge, not a slit: past a drawer's
# rim, its inner wall seen at a grazing angle.
SLIT_PX = 3
SLIT_DEPTH = 0.03  # m
NEARER = 0.1  # m: a nearer front view that gains less than this is not worth another view (a drive, for the robot)
# Camera pixels a side of a cell of a view's depth map (``View.depth``): 320 x 240 cells of the nearest return, which
# keep the free space a scan saw (``Scan.seen_through``) in a quarter of the full image's bytes. A cell with no return
# within range takes the nearest return within OUTLINE_GUARD pixels, so that a point the noise put past the object's
# outline is not seen through (1.3 % of a table's rest scan's own points, against 9.1 % without); a cell with a return
# keeps its own, so that a cavity seen through an opening is carved at the cell's size (with the neighbours' nearest in
# every cell, 0.0 % of dishwasher 0's body was carved in the loop, against 5.9 %: stop 59). The bodies' E_recon CD
# (16 draws) went 1.689 at 4-pixel cells, 1.677 at 2 and 1.678 at 1 pixel, where a one-pixel guard let the cameras
# see past dishwasher 0's and oven 0's true faces (benchmarks/HISTORY.md, stop 61).
DEPTH_CELL = 2
OUTLINE_GUARD = 4  # camera pixels (the 4-pixel cells' eight neighbours before stop 61)
GRAZING_COS = np.cos(np.deg2rad(85.0))  # a face seen more obliquely takes the slack of one seen at 85 degrees


@dc.dataclass
class Scan:
    """One fused scan of one state. Points are in the world frame; ``T_NW`` maps to the normalised frame."""

    points: np.ndarray  # (N, 3) float32
    normals: np.ndarray  # (N, 3) float32, unit, toward the camera that saw the point
    part_ids: np.ndarray  # (N,) int16, index into part_names
    interior: np.ndarray  # (N,) bool
    camera_poses: np.ndarray  # (V, 4, 4) X_WC of the views, in scan order
    T_NW: np.ndarray  # (4, 4)
    part_names: list[str]
    joint_positions: dict[str, float]
    # Evaluation only (the truth behind the simulation): each view's registration error, mm (``view_error_mm``).
    view_errors_mm: np.ndarray = dc.field(default_factory=lambda: np.zeros(0))
    # A rest scan whose front view was taken nearer (``near_front_view``): the same scan with the first look in
    # that view's place, fused with the same side views.
    first_look: Scan | None = None
    # The robot's own account: the planned viewpoints it found no collision-free way to, whose views the scan lacks.
    missed_views: list[str] = dc.field(default_factory=list)
    # Each view's ``View.depth``, in camera_poses' order, and the cells' intrinsics (fx, fy, cx, cy): the free space
    # the scan saw. None in scans saved before stop 59.
    depth_maps: np.ndarray | None = None  # (V, h, w) float32
    depth_K: np.ndarray | None = None  # (4,)

    def missed_note(self, name: str) -> str:
        """What a log says of the views the scan ``name`` lacks (``missed_views``; its callers ask only where there are some)."""
        return f"no collision-free way to {' or '.join(self.missed_views)}: {name} from the views the robot could take"

    def seen_through(self, points: np.ndarray, margin: float, normals: np.ndarray | None = None) -> np.ndarray:
        """Which ``points`` (world frame, as the scan's) a view of the scan saw through: its camera measured every
        return of the point's cell at least ``margin`` beyond it along the ray, so nothing stood there. With the
        points' ``normals`` the margin is taken along them: a face seen at a grazing angle lies a ray's length of
        decimetres in front of the surface it stands a few millimetres off (a table's top seen from 1.1 m high)."""
        through = np.zeros(len(points), bool)
        if self.depth_maps is None:
            return through
        points = np.asarray(points, float)
        fx, fy, cx, cy = self.depth_K
        h, w = self.depth_maps.shape[1:]
        for X_WC, depth in zip(self.camera_poses, self.depth_maps):
            p_C = (points - X_WC[:3, 3]) @ X_WC[:3, :3]
            z = np.maximum(p_C[:, 2], 1e-6)
            u, v = np.floor(p_C[:, 0] / z * fx + cx), np.floor(p_C[:, 1] / z * fy + cy)
            inside = (p_C[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            beyond = np.zeros(len(points))
            beyond[inside] = depth[v[inside].astype(int), u[inside].astype(int)]
            ray = np.linalg.norm(p_C, axis=1)
            slack = margin
            if normals is not None:
                cos = np.abs(np.einsum("ij,ij->i", p_C, np.asarray(normals, float) @ X_WC[:3, :3])) / ray
                slack = margin / np.maximum(cos, GRAZING_COS)
            through |= z < beyond - slack * z / ray  # the slack along the ray, in depth
        return through

    @property
    def points_norm(self) -> np.ndarray:
        return self.points @ self.T_NW[:3, :3].T + self.T_NW[:3, 3]

    @property
    def for_interaction(self) -> Scan:
        """What the interaction network takes: the first look's scan where a nearer front view replaced it. The
        network learned on scans from where the robot starts; on the nearer one it pulled a microwave's control
        panel seven times (benchmarks/HISTORY.md, stop 38). The reconstruction takes this scan itself."""
        return self if self.first_look is None else self.first_look

    def save(self, out: Path) -> None:
        out = Path(out)
        np.savez_compressed(out / "scan.npz", points=self.points, normals=self.normals, part_ids=self.part_ids,
                            interior=self.interior, camera_poses=self.camera_poses, T_NW=self.T_NW,
                            part_names=np.array(self.part_names), joint_names=np.array(list(self.joint_positions)),
                            joint_positions=np.array(list(self.joint_positions.values()), float), view_errors_mm=self.view_errors_mm,
                            **({} if self.depth_maps is None else {"depth_maps": self.depth_maps, "depth_K": self.depth_K}))
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.points.astype(float)))
        pcd.normals = o3d.utility.Vector3dVector(self.normals.astype(float))
        pcd.colors = o3d.utility.Vector3dVector(part_colors(self.part_ids))
        o3d.io.write_point_cloud(str(out / "scan.ply"), pcd)
        if self.first_look is not None:
            (out / "first_look").mkdir(exist_ok=True)
            self.first_look.save(out / "first_look")

    @staticmethod
    def load(path: Path) -> Scan:
        path = Path(path)
        d = np.load(path)
        look = path.parent / "first_look" / path.name
        return Scan(d["points"], d["normals"], d["part_ids"], d["interior"], d["camera_poses"], d["T_NW"],
                    [str(s) for s in d["part_names"]], dict(zip([str(s) for s in d["joint_names"]], d["joint_positions"].tolist())),
                    d["view_errors_mm"] if "view_errors_mm" in d.files else np.zeros(0), Scan.load(look) if look.is_file() else None,
                    depth_maps=d["depth_maps"] if "depth_maps" in d.files else None, depth_K=d["depth_K"] if "depth_K" in d.files else None)


def normals_toward(points: np.ndarray, eye: np.ndarray, knn: int) -> np.ndarray:
    """Normals of one view's points from their ``knn`` neighbours, turned toward the camera at ``eye``."""
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn))
    pcd.orient_normals_towards_camera_location(eye)
    return np.asarray(pcd.normals)


def view_error_mm(view: "View") -> float:
    """Evaluation only: how far, on average, a registered view's points sit from where they truly are
    (mm), the sensor's noise averaged out by a rigid fit of the measured points to the clean ones."""
    a, b = np.asarray(view.points, float), np.asarray(view.clean, float)
    R, _ = Rotation.align_vectors(b - b.mean(0), a - a.mean(0))
    fitted = (a - a.mean(0)) @ R.as_matrix().T + b.mean(0)
    return float(np.linalg.norm(fitted - a, axis=1).mean() * 1000)


def part_colors(part_ids: np.ndarray) -> np.ndarray:
    palette = np.array([[0.62, 0.62, 0.62], [0.12, 0.47, 0.71], [1.0, 0.5, 0.05], [0.17, 0.63, 0.17],
                        [0.84, 0.15, 0.16], [0.58, 0.40, 0.74], [0.55, 0.34, 0.29]])
    return palette[np.asarray(part_ids) % len(palette)]


def look_at(eye, target) -> np.ndarray:
    """X_WC for a Drake camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([0.0, -1.0, 0.0])
    y = np.cross(z, x)
    X = np.eye(4)
    X[:3, :3] = np.column_stack([x, y, z])
    X[:3, 3] = eye
    return X


@dc.dataclass
class View:
    """One depth view: what the sensor measured, and the truth behind it for the labels."""

    clean: np.ndarray  # (M, 3) true world points before noise (ground truth, for the interior flags)
    points: np.ndarray  # (M, 3) measured, in the frame the robot believes it is in
    part_ids: np.ndarray
    X_WC: np.ndarray
    # What the camera measured along every ray, the robot's pixels and the empty ones too, as the nearest return of each
    # DEPTH_CELL-pixel cell (m along the camera's axis; inf: nothing within range in it nor its neighbours; 0: nothing
    # measured, the pixels dropped or too near).
    depth: np.ndarray | None = None


class Scanner:
    """Renders, fuses and labels scans of one world. Keep one per world: it caches the dome."""

    def __init__(self, world: World, config: ScanConfig | None = None, dome: list | None = None):
        """``dome``: visibility trees from another scanner of the same object (they live in link
        frames), for a world whose camera cannot fly around the object: the robot's head."""
        self.world = world
        self.config = config or world.scenario.scan
        K = world.camera.default_depth_render_camera().core().intrinsics()
        self._K = np.array([[K.focal_x(), K.center_x()], [K.focal_y(), K.center_y()]])
        self._dome: list[tuple[cKDTree, np.ndarray] | None] | None = dome

    # --- rendering -------------------------------------------------------------------
    def render(self, context, X_WC: np.ndarray | None, rng: np.random.Generator | None, through_slits: bool = True) -> View:
        """One depth + label view, back-projected to world points; noise when ``rng`` is given.

        ``X_WC`` moves a free camera there; None takes the camera where it is (the head).
        ``through_slits=False`` leaves out the pixels that look through a slit (SLIT_PX).
        """
        camera = self.world.camera
        if X_WC is None:
            X_WC = self.world.camera_pose(context)
        else:
            camera.SetX_PB(camera.GetMyMutableContextFromRoot(context), RigidTransform(X_WC))
        depth = np.asarray(self.world.diagram.GetOutputPort("depth_image").Eval(context).data, dtype=np.float32)[..., 0]
        label = np.asarray(self.world.diagram.GetOutputPort("label_image").Eval(context).data)[..., 0]
        part = _lookup(label, self.world.label_to_part)
        valid = np.isfinite(depth) & (part >= 0)
        if not through_slits:
            valid &= ~_through_slit(depth)
        v, u = np.nonzero(valid)
        z = depth[v, u].astype(np.float64)
        clean = self._backproject(u, v, z, X_WC)
        measured = np.where(depth > 0, depth, np.nan)  # 0: too near to measure
        if rng is not None and self.config.noise.enabled:
            noise = self.config.noise
            keep = rng.random(len(z)) >= noise.dropout
            measured[v[~keep], u[~keep]] = np.nan
            u, v, z, clean = u[keep], v[keep], z[keep], clean[keep]
            z_noisy = z + rng.normal(0.0, 1.0, len(z)) * (noise.sigma0 + noise.k * z**2)
            noisy = self._backproject(u, v, z_noisy, X_WC)
            # The other pixels' noise from a child generator: the points' draws, and every figure, stay as they were.
            rest = rng.spawn(1)[0]
            finite = np.isfinite(measured) & ~valid
            measured[finite] += rest.normal(0.0, 1.0, int(finite.sum())) * (noise.sigma0 + noise.k * measured[finite] ** 2)
            measured[finite & (rest.random(measured.shape) < noise.dropout)] = np.nan
            measured[v, u] = z_noisy
        else:
            noisy = clean
        return View(clean, noisy, part[v, u], X_WC, _cells(measured))

    def _backproject(self, u, v, z, X_WC) -> np.ndarray:
        (fx, cx), (fy, cy) = self._K
        p_C = np.column_stack([(u - cx) * z / fx, (v - cy) * z / fy, z])
        return p_C @ X_WC[:3, :3].T + X_WC[:3, 3]

    def hidden_at_rest(self, points: np.ndarray, c0: Scan, normals: np.ndarray | None = None,
                       margin: float = HIDDEN_MARGIN) -> np.ndarray:
        """Points that C0's own surface hid from every one of C0's cameras that had a surface on their
        line of sight: what opening a part revealed (an interior, a drawer behind a door), which C0 has
        no counterpart for. Judged per camera on a coarse depth buffer of C0's points (C0 is sparse),
        each cell's margin widened by how obliquely the camera saw its nearest face: across a cell, a
        face seen at a grazing angle spans decimetres of depth (with a fixed margin, 40 % of the static
        faces an opened scan saw passed for hidden). With the points' ``normals`` (turned toward the
        camera that saw them), a camera the face turns away from did not see it however near C0's
        surface it lies: the inner face of a fridge's side wall, seen through the opened door a wall's
        thickness (4-6 cm) inside the outer face a side camera saw at a grazing angle, passed for seen without them."""
        (fx, cx), (fy, cy) = self._K / HIDDEN_PIXEL
        w, h = int(2 * cx) + 1, int(2 * cy) + 1
        votes = np.zeros((2, len(points)), int)  # views that hid the point, views that saw it
        for X_WC in c0.camera_poses:
            def pixels(p):
                p_C = (p - X_WC[:3, 3]) @ X_WC[:3, :3]
                z = p_C[:, 2]
                u = np.floor(p_C[:, 0] / np.maximum(z, 1e-6) * fx + cx).astype(int)
                v = np.floor(p_C[:, 1] / np.maximum(z, 1e-6) * fy + cy).astype(int)
                ok = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
                return np.where(ok, v * w + u, -1), z
            k0, z0 = pixels(c0.points)
            ray = c0.points - X_WC[:3, 3]
            cos = np.abs(np.einsum("ij,ij->i", ray, c0.normals)) / np.linalg.norm(ray, axis=1)
            slack = margin + z0 / fx * np.tan(np.arccos(np.clip(cos, GRAZING_COS, 1.0)))
            nearest, allowed = np.full(w * h, np.inf), np.zeros(w * h)
            order = np.argsort(-z0)  # the nearest point of a cell is written last
            order = order[k0[order] >= 0]
            nearest[k0[order]], allowed[k0[order]] = z0[order], slack[order]
            k, z = pixels(points)
            cell = np.maximum(k, 0)
            seen = (k >= 0) & np.isfinite(nearest[cell])
            behind = z > nearest[cell] + allowed[cell]
            facing = True if normals is None else np.einsum("ij,ij->i", normals, X_WC[:3, 3] - points) > 0.0
            votes[0] += seen & behind
            votes[1] += seen & ~behind & facing
        return (votes[0] > 0) & (votes[1] == 0)

    # --- the paper's three views --------------------------------------------------------
    def front_view(self) -> np.ndarray:
        """The first look: in front of the object's placement, where the robot starts."""
        c = self.config
        X_WO = self.world.X_WO
        front = X_WO[:3, 0] * np.array([1.0, 1.0, 0.0])
        front /= np.linalg.norm(front)
        base = X_WO[:3, 3] * np.array([1.0, 1.0, 0.0])
        eye = base + c.first_view_distance * front + np.array([0.0, 0.0, c.first_view_height])
        return look_at(eye, base + np.array([0.0, 0.0, 0.7]))

    def nearer_front_view(self, points: np.ndarray, X_look: np.ndarray) -> np.ndarray | None:
        """With ``near_front_view`` on, the scan's front view: on the line from the box estimated from the first
        look's ``points`` toward that look's camera ``X_look``, as near as ``view_margin`` lets the box fill the
        view and no farther than the look; None where it is off or gains less than NEARER. The depth noise grows
        with the square of the distance (sigma 7 mm at 2.6 m; 1.5 mm at the 1 m a microwave's front then stands
        off), and the paper's cameras stand 2.5 box sizes off, not at a fixed distance."""
        c = self.config
        if not c.near_front_view:
            return None
        center, dist = self._box_distance(points)
        toward = (X_look[:3, 3] - center) * np.array([1.0, 1.0, 0.0])
        eye = center + min(dist, float(np.linalg.norm(toward))) * toward / np.linalg.norm(toward)
        eye[2] = c.first_view_height
        return look_at(eye, center) if np.linalg.norm(eye - X_look[:3, 3]) > NEARER else None

    def _box_distance(self, points: np.ndarray) -> tuple[np.ndarray, float]:
        """The centre of the box around ``points`` and the distance from which it fills 1/``view_margin`` of the view."""
        lo, hi = points.min(0), points.max(0)
        center, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
        return center, self.config.view_margin * radius / np.tan(np.deg2rad(self.config.camera.fov_y_deg) / 2)

    def side_views(self, points: np.ndarray, X_front: np.ndarray) -> list[np.ndarray]:
        """Two views from the front sides, aimed at the box estimated from the front view's points."""
        c = self.config
        center, dist = self._box_distance(points)
        toward = X_front[:3, 3] - center
        az0 = np.arctan2(toward[1], toward[0])
        views = []
        for sign in (1.0, -1.0):
            az = az0 + sign * np.deg2rad(c.side_view_azimuth_deg)
            height = float(np.clip(center[2] + 0.35 * dist, 1.0, 1.6))  # what a Fetch head reaches
            horiz = np.sqrt(max(dist**2 - (height - center[2]) ** 2, 0.25))
            eye = np.array([center[0] + horiz * np.cos(az), center[1] + horiz * np.sin(az), height])
            views.append(look_at(eye, center))
        return views

    def look_in_view(self, points: np.ndarray, X_front: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where a view down into the top of the box around ``points`` (a rest scan) stands, above the box's face
        toward ``X_front``, and the point it aims at."""
        c = self.config
        lo, hi = points.min(0), points.max(0)
        center = (lo + hi) / 2
        toward = (X_front[:3, 3] - center) * np.array([1.0, 1.0, 0.0])
        toward /= np.linalg.norm(toward)
        eye = center + (np.max((points - center) @ toward) + c.look_in_standoff) * toward
        eye[2] = c.look_in_height
        return eye, np.array([center[0], center[1], hi[2] - c.look_in_depth])

    def scan(self, context, rng: np.random.Generator, n_points: int | None = None) -> Scan:
        c = self.config
        n_points = n_points or c.n_points
        look = self.render(context, self.front_view(), rng)
        if len(look.points) < MIN_POINTS:
            raise InputError("empty scan: the front view sees no object (is it placed in front of the robot?)")
        X_near = self.nearer_front_view(look.points, look.X_WC)
        front = look if X_near is None else self.render(context, X_near, rng)
        side = [self.render(context, X, rng) for X in self.side_views(look.points, look.X_WC)]
        return self.fused_rest_scan(context, look, front, side, rng, n_points)

    def fused_rest_scan(self, context, look: View, front: View, side: list[View], rng: np.random.Generator,
                        n_points: int | None = None) -> Scan:
        """The rest scan from its registered views, with its ``first_look`` where the ``front`` view is not the ``look``.
        The side views are planned from the look either way, so the first look's scan is the one the robot takes
        without a nearer view (planned from the nearer view's tighter box, they stood nearer: other interaction maps)."""
        scan = self.fuse(context, [front, *side], rng, n_points)
        if front is not look:
            scan.first_look = self.fuse(context, [look, *side], rng, n_points)
        return scan

    def fuse(self, context, views: list["View"], rng: np.random.Generator, n_points: int | None = None) -> Scan:
        """One cloud from registered views: normals per view toward its camera, then FPS."""
        c = self.config
        n_points = n_points or c.n_points
        per_view = c.raw_cap // len(views)
        pts, nrm, clean, ids = [], [], [], []
        for view in views:
            keep = rng.permutation(len(view.points))[:per_view]
            p = view.points[keep]
            pts.append(p)
            nrm.append(normals_toward(p, view.X_WC[:3, 3], c.normal_knn))
            clean.append(view.clean[keep])
            ids.append(view.part_ids[keep])
        pts, nrm, clean, ids = map(np.concatenate, (pts, nrm, clean, ids))
        if len(pts) < MIN_POINTS:
            raise InputError(f"empty scan: only {len(pts)} valid points in {len(views)} views")
        idx = farthest_point_indices(pts, n_points, rng)
        interior = self.interior_flags(context, clean[idx], ids[idx], nrm[idx])
        return Scan(points=pts[idx].astype(np.float32), normals=nrm[idx].astype(np.float32), part_ids=ids[idx].astype(np.int16),
                    interior=interior, camera_poses=np.stack([v.X_WC for v in views]), T_NW=np.asarray(self.world.gt.T_NW),
                    part_names=[p.name for p in self.world.gt.parts], joint_positions=self.world.joint_positions(context),
                    view_errors_mm=np.array([view_error_mm(v) for v in views]), **self._depth_maps(views))

    def _depth_maps(self, views: list[View]) -> dict:
        """The views' depth maps and their cells' intrinsics, as ``Scan`` keeps them; none where a view has none."""
        if any(v.depth is None for v in views):
            return {}
        (fx, cx), (fy, cy) = self._K / DEPTH_CELL
        return {"depth_maps": np.stack([v.depth for v in views]), "depth_K": np.array([fx, fy, cx, cy])}

    # --- ground-truth interior flags ------------------------------------------------------
    def dome_views(self) -> list[np.ndarray]:
        """Cameras all around and above the object, for what is visible with all parts closed."""
        lo, hi = np.asarray(self.world.gt.bounds_world)
        center, radius = (lo + hi) / 2, np.linalg.norm(hi - lo) / 2
        dist = 1.2 * radius / np.tan(np.deg2rad(self.config.camera.fov_y_deg) / 2) + 0.2
        views = []
        for el in (5.0, 30.0, 60.0):
            for az in np.arange(0.0, 360.0, 30.0 if el < 50 else 45.0):
                e, a = np.deg2rad(el), np.deg2rad(az + (15.0 if el == 30.0 else 0.0))
                eye = center + dist * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
                views.append(look_at(eye, center))
        views.append(look_at(center + np.array([0.01, 0.0, dist]), center))
        return views

    def prepare_ground_truth(self) -> list[tuple[cKDTree, np.ndarray] | None]:
        """What the dome sees with every part closed (built once; see ``dome_visibility``)."""
        if self._dome is None:
            self._dome = self.dome_visibility(self.world.diagram.CreateDefaultContext())  # every joint at 0
        return self._dome

    def dome_visibility(self, context) -> list[tuple[cKDTree, np.ndarray] | None]:
        """Per part, the surface points the dome cameras see with the object posed as in ``context``, in the
        part's link frame (a KD-tree), and the unit direction from each toward the camera that saw it."""
        poses = self.world.link_poses(context)
        per_part: list[list[tuple[np.ndarray, np.ndarray]]] = [[] for _ in poses]
        for X in self.dome_views():
            view = self.render(context, X, rng=None, through_slits=False)
            for k in np.unique(view.part_ids):
                X_LW = np.linalg.inv(poses[k])
                p = view.clean[view.part_ids == k]
                toward = X[:3, 3] - p
                toward /= np.linalg.norm(toward, axis=1, keepdims=True)
                per_part[k].append((p @ X_LW[:3, :3].T + X_LW[:3, 3], toward @ X_LW[:3, :3].T))
        return [(cKDTree(np.concatenate([a for a, _ in v])), np.concatenate([b for _, b in v] + [np.zeros((1, 3))]))
                if v else None for v in per_part]

    def interior_flags(self, context, clean_points: np.ndarray, part_ids: np.ndarray, normals: np.ndarray,
                       dome: list[tuple[cKDTree, np.ndarray] | None] | None = None) -> np.ndarray:
        """True where no dome camera sees the point's surface from the side its normal faces: the
        inner face of a wall thinner than the tolerance is interior though its outer face is near.
        ``context`` poses the points; ``dome`` is what the cameras saw (``dome_visibility``; by default at rest)."""
        dome = self.prepare_ground_truth() if dome is None else dome
        poses = self.world.link_poses(context)
        flags = np.zeros(len(clean_points), bool)
        for k in np.unique(part_ids):
            sel = part_ids == k
            if dome[k] is None:
                flags[sel] = True
                continue
            tree, toward = dome[k]
            X_LW = np.linalg.inv(poses[k])
            local = clean_points[sel] @ X_LW[:3, :3].T + X_LW[:3, 3]
            n = normals[sel] @ X_LW[:3, :3].T
            d, idx = tree.query(local, k=SIDE_NEIGHBOURS, distance_upper_bound=self.config.interior_tolerance)
            cos = np.einsum("ik,ijk->ij", n, toward[idx])  # a missing neighbour has index n: toward's zero row
            # Seen from its side, or on a seen face itself (closer than any wall is thin; the
            # estimated normal is unreliable at edges).
            flags[sel] = ~(((cos > SAME_SIDE) & np.isfinite(d)).any(1) | (d[:, 0] < SAME_FACE))
        return flags


def _through_slit(depth: np.ndarray) -> np.ndarray:
    """Pixels with a surface nearer by SLIT_DEPTH within SLIT_PX on both sides, along a row or a column."""
    far = depth - SLIT_DEPTH
    before = np.r_[np.ones(SLIT_PX, bool), np.zeros(SLIT_PX + 1, bool)]  # the SLIT_PX pixels on one side, the pixel left out
    slit = np.zeros(depth.shape, bool)
    for side in (before[None], before[:, None]):
        near = [minimum_filter(depth, footprint=f, mode="constant", cval=np.inf) < far for f in (side, side[::-1, ::-1])]
        slit |= near[0] & near[1]
    return slit


def _cells(depth: np.ndarray) -> np.ndarray:
    """The nearest return of each DEPTH_CELL x DEPTH_CELL cell of a depth image, 0 where it measured nothing (NaN);
    a cell with nothing within range (inf) takes the nearest of its neighbours up to OUTLINE_GUARD pixels away."""
    h, w = depth.shape[0] // DEPTH_CELL, depth.shape[1] // DEPTH_CELL
    blocks = depth[:h * DEPTH_CELL, :w * DEPTH_CELL].reshape(h, DEPTH_CELL, w, DEPTH_CELL)
    nearest = np.fmin.reduce(np.fmin.reduce(blocks, axis=3), axis=1)  # fmin: a NaN loses to any number
    nearest = np.nan_to_num(nearest, nan=0.0, posinf=np.inf)
    reach = int(np.ceil(OUTLINE_GUARD / DEPTH_CELL))  # cells each side
    return np.where(np.isinf(nearest), minimum_filter(nearest, size=2 * reach + 1, mode="nearest"), nearest).astype(np.float32)


def _lookup(label: np.ndarray, table: dict[int, int]) -> np.ndarray:
    """Map render labels to part indices; anything else (background, floor) is -1."""
    lut = np.full(int(max(max(table), label.max())) + 1, -1, np.int16)
    for k, v in table.items():
        lut[k] = v
    out = np.full(label.shape, -1, np.int16)
    ok = label >= 0
    out[ok] = lut[label[ok]]
    return out
