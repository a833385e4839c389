"""The loop's update after a part is segmented (the paper's step 9), and the part's merged cloud.

Static cloud: C0 <- (C0 minus P0) plus P1_interior, de-duplicated on a voxel grid where
C0's own points win (they were seen at rest, the state the model is built in). Part cloud:
the moving part's points of both states, C1's brought back into the rest pose by the
inverse of the fitted motion, merged the same way: the completion network's input.
C1's labels are held to the fitted motion first (``labels_the_motion_allows``), C0's to the outline
of the drawer C1 shows opened (``start_labels_the_motion_allows``) or of the door's or lid's panel at
rest and opened (``start_labels_the_panel_holds``), and C1's then to the part at rest
(``labels_the_rest_part_holds``). Everything here is in the world frame (metres), as the robot's scans are.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
import open3d as o3d
from scipy.spatial import ConvexHull, QhullError, cKDTree
from scipy.spatial.transform import Rotation

from perception.action_selection import PART_MASK_MARGIN, off_seam
from perception.segmentation_data import MOVING, NEW_TOLERANCE, REVEALED, STATIC

VOXEL = 0.005  # m; about the scans' point spacing on a 1 m object at 8,192 points
OUTLIER_NEIGHBOURS, OUTLIER_RADIUS = 3, 0.04  # m; isolated points, several scan spacings from any other
NEAR_P0 = 0.05  # m; P1 moved back lies this close to P0 (a part's thickness) or was mislabelled
# m; how far behind a door's front its inner fittings reach (a fridge's bins stand 7 cm behind its 5 cm door)
FITTINGS_REACH = 0.15
REST_BOX_MARGIN = 0.02  # m; about the scans' noise and registration error at the box's faces
# m; a C1 point the inverse motion puts this near P0, from C0's every point in its own place, and carried at least
# CARRIED by the motion (``labels_the_rest_part_holds``): the body's points at a door's hinge side moved 6-10 cm
ON_REST_PART, CARRIED = 0.03, 0.12
# A door's or lid's panel (``panel_angle``): its plane holds this share of the part's points within
# PANEL_THICKNESS (m; under a panel's thickness, so one face wins), and its normal stands at least
# PANEL_ACROSS_AXIS (sine) off the hinge's direction, as a plane holding the hinge does.
PANEL_INLIERS, PANEL_THICKNESS, PANEL_ACROSS_AXIS = 0.2, 0.005, 0.8
REFITS = 3  # least-squares refits of the best RANSAC plane, each to the points within the threshold of the last
# m; a static point this near a panel's outline is the seam's (a frame's edge, a neighbour's front): on the demo's door, 19
# of 33 points inside both outlines were not the door's, 2 of 8 past 1 cm in (stop 56)
PANEL_SEAM = 0.01


@dc.dataclass
class Cloud:
    """Points with normals (world frame)."""

    points: np.ndarray  # (N, 3)
    normals: np.ndarray  # (N, 3)

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, mask: np.ndarray) -> "Cloud":
        return Cloud(self.points[mask], self.normals[mask])


def merge(first: Cloud, second: Cloud, voxel: float = VOXEL) -> Cloud:
    """Both clouds, one point per voxel, the first cloud's point where both have one.

    Open3D's voxel filter averages a voxel's points and normals, which folds the two faces of a
    thin panel into one; keeping an original point needs only the voxel keys."""
    points = np.concatenate([first.points, second.points])
    normals = np.concatenate([first.normals, second.normals])
    _, keep = np.unique(np.floor(points / voxel).astype(np.int64), axis=0, return_index=True)
    keep.sort()  # np.unique returns the first index per voxel: the first cloud's point where it has one
    return Cloud(points[keep], normals[keep])


def update_static(c0: Cloud, labels0: np.ndarray, c1: Cloud, labels1: np.ndarray, voxel: float = VOXEL) -> Cloud:
    """C0 <- (C0 minus P0) plus P1_interior."""
    return merge(c0.subset(labels0 != MOVING), c1.subset(labels1 == REVEALED), voxel)


def masked_candidates(candidates: np.ndarray, exterior: np.ndarray, c0: Cloud, labels0: np.ndarray, part: Cloud,
                      margin: float = PART_MASK_MARGIN) -> np.ndarray:
    """Which of C0's ``exterior`` points stay where the interaction map keeps its values once a part is reconstructed
    (the paper's mask): the ``candidates`` without the points C0 labelled moving, nor those within ``margin`` of the
    part's merged cloud."""
    on_part = labels0[cKDTree(c0.points).query(exterior)[1]] == MOVING
    return candidates & ~on_part & off_seam(exterior, part.points, margin)


def in_rest_box(points: np.ndarray, c0: Cloud) -> np.ndarray:
    """Which points lie inside C0's box grown by REST_BOX_MARGIN: where a part at rest can lie."""
    lo, hi = c0.points.min(0) - REST_BOX_MARGIN, c0.points.max(0) + REST_BOX_MARGIN
    return np.all((points >= lo) & (points <= hi), axis=1)


def labels_the_motion_allows(c0: Cloud, c1: Cloud, labels1: np.ndarray, joint_type: str, origin: np.ndarray,
                             direction: np.ndarray, amount: float) -> tuple[np.ndarray, int]:
    """C1's labels with the points of a drawer that its motion cannot have carried taken off it, and
    how many. A point labelled moving that the inverse motion puts outside C0's box was not on the
    part at rest, which lies inside the object: it becomes revealed where C0 holds no point within
    NEW_TOLERANCE of it, static where C0 does (the revealed class's definition). The network called
    a table's slot, seen behind its drawer pulled full out, moving (bench_full50's table 0: 80 of 146
    revealed points, end mIoU 0.78; 76 of them land outside the box). A door's rest pose is left to
    the network: its points move by their distance from the hinge times the angle's error, and the
    validation pairs' 2 degrees put 154-165 true points of two fridge doors outside the box."""
    if joint_type != "prismatic":
        return labels1, 0
    moving = np.flatnonzero(labels1 == MOVING)
    back = undo_motion(c1.subset(moving), joint_type, origin, direction, amount).points
    off = moving[~in_rest_box(back, c0)]
    labels = labels1.copy()
    if len(off):
        seen = cKDTree(c0.points).query(c1.points[off], distance_upper_bound=NEW_TOLERANCE)[0] < NEW_TOLERANCE
        labels[off] = np.where(seen, STATIC, REVEALED)
    return labels, len(off)


def labels_the_rest_part_holds(c0: Cloud, labels0: np.ndarray, c1: Cloud, labels1: np.ndarray, joint_type: str,
                               origin: np.ndarray, direction: np.ndarray, amount: float) -> tuple[np.ndarray, int]:
    """C1's labels with the points that the inverse motion puts on P0 made moving, and how many: a point not
    labelled moving that lands within ON_REST_PART of C0's moving points, lies farther than that from every
    point of C0 in its own place (a static face it stands on was seen there at rest) and is carried at least
    CARRIED (the body's points at a door's hinge side land on the door too: on the oracle's true labels of
    bench_full74, twice ON_REST_PART let 57 such points onto two doors, CARRIED 19). Nothing static stands
    where the opened part does. A fine-tune (runs/seg57, stop 57) called 398 of storage seed 5's door's 1,966 C1
    points static once the drawer over it had been opened (bench_full72, end mIoU 0.807): this puts 392 points on
    the door, all the door's (0.900). It moves none of the shipped network's 17 pairs of bench_full71. The mirror
    of ``labels_the_motion_allows``."""
    p0 = c0.points[labels0 == MOVING]
    candidates = np.flatnonzero(labels1 != MOVING)
    if len(p0) < 30 or not len(candidates):
        return labels1, 0
    points = c1.points[candidates]
    back = undo_motion(c1.subset(candidates), joint_type, origin, direction, amount).points
    on_p0 = cKDTree(p0).query(back, distance_upper_bound=ON_REST_PART)[0] < ON_REST_PART
    seen_in_place = cKDTree(c0.points).query(points, distance_upper_bound=ON_REST_PART)[0] < ON_REST_PART
    moves = np.linalg.norm(back - points, axis=1) > CARRIED
    held = candidates[on_p0 & ~seen_in_place & moves]
    labels = labels1.copy()
    labels[held] = MOVING
    return labels, len(held)


def start_labels_the_motion_allows(c0: Cloud, labels0: np.ndarray, c1: Cloud, labels1: np.ndarray, joint_type: str,
                                   direction: np.ndarray) -> tuple[np.ndarray, int]:
    """C0's labels with the points outside the outline of the drawer C1 shows opened (``_behind_outline``,
    seen along its axis) made static, and how many. A drawer slides along its axis, so its front's outline is
    the same in both states, and the opened front faces the camera that saw it at rest. The network stretched
    storage seed 5's lower drawer 7 cm down over the door below it (200 static points of 880 labelled moving;
    this takes 90 of them off it and no point of the drawer). A door's rest pose is left to the network: turned
    open, its outer face can face no camera (a dishwasher's faces the floor), so C1 need not show it."""
    p1 = c1.points[labels1 == MOVING]
    if joint_type != "prismatic" or len(p1) < 30:
        return labels0, 0
    moving = np.flatnonzero(labels0 == MOVING)
    off = moving[~_behind_outline(c0.points[moving], p1, direction)]
    if 2 * len(off) > len(moving):  # C1 shows under half of the drawer (a view it missed): it tells about C1, not C0's labels
        return labels0, 0
    labels = labels0.copy()
    labels[off] = STATIC
    return labels, len(off)


def start_labels_the_panel_holds(c0: Cloud, labels0: np.ndarray, c1: Cloud, labels1: np.ndarray, joint_type: str,
                                 origin: np.ndarray, direction: np.ndarray, amount: float) -> tuple[np.ndarray, int]:
    """C0's labels with the static points on a door's or lid's panel made moving, and how many: those within
    REST_BOX_MARGIN of P0's dominant plane and inside both the panel's outlines on it by PANEL_SEAM, P0's and that of
    P1 moved back (within NEAR_P0 of the plane, as ``part_cloud`` keeps it). Both outlines must hold a point, so a
    stray label on a neighbour's front, coplanar with a door, takes nothing with it. The network left a band 15 cm
    high across storage seed 0 nested's door static, and the part's cloud, P0 plus P1 cut at NEAR_P0 from it, kept the
    gap: the exterior map's mask then left the band hot, and the loop pulled the reconstructed door three times more
    (stop 56; this puts 817 points back on it, 816 of them the door's). A drawer's is ``start_labels_the_motion_allows``."""
    p0, p1 = c0.points[labels0 == MOVING], c1.subset(labels1 == MOVING)
    if joint_type != "revolute" or len(p0) < 30 or len(p1) < 30:
        return labels0, 0
    normal, inliers = dominant_plane(p0, PANEL_THICKNESS)
    if inliers.sum() < PANEL_INLIERS * len(p0):
        return labels0, 0
    height = float(np.median(p0[inliers] @ normal))
    back = undo_motion(p1, joint_type, origin, direction, amount).points
    back = back[np.abs(back @ normal - height) < NEAR_P0]
    candidates = np.flatnonzero((labels0 == STATIC) & (np.abs(c0.points @ normal - height) < REST_BOX_MARGIN))
    across = _across_axes(normal)
    on = c0.points[candidates] @ across.T
    held = candidates[_inside_outline(p0[inliers] @ across.T, on) & _inside_outline(back @ across.T, on)]
    labels = labels0.copy()
    labels[held] = MOVING
    return labels, len(held)


def _inside_outline(outline: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Which 2D ``points`` lie inside the convex hull of ``outline`` by at least PANEL_SEAM (none where it spans no area)."""
    try:
        facets = ConvexHull(outline).equations  # outward normals and offsets: negative inside
    except (QhullError, ValueError):  # no point, under three, or all on a line
        return np.zeros(len(points), bool)
    return np.all(points @ facets[:, :2].T + facets[:, 2] <= -PANEL_SEAM, axis=1)


def undo_motion(cloud: Cloud, joint_type: str, origin: np.ndarray, direction: np.ndarray, amount: float) -> Cloud:
    """Move points of the opened state back to the rest pose: the fitted motion, inverted."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    if joint_type == "prismatic":
        return Cloud(cloud.points - amount * d, cloud.normals.copy())
    R = Rotation.from_rotvec(-amount * d).as_matrix()
    o = np.asarray(origin, float)
    return Cloud((cloud.points - o) @ R.T + o, cloud.normals @ R.T)


def opened_amount(c0: Cloud, labels0: np.ndarray, c1: Cloud, labels1: np.ndarray, joint_type: str, origin: np.ndarray,
                  direction: np.ndarray, amount: float, tolerance: float = 0.01) -> float:
    """How far the part stood open in C1, from the scans. The part can go on moving after the cup
    lets go (a door swung on by 6 degrees, and P1 moved back by the cup's range missed P0 by
    centimetres, one flung to its limit stood 45 degrees past the cup's last sample). A door or lid
    takes the turn of its panel (``panel_angle``) where that lies in the window around the fitted
    amount (the cup's path); any other part the amount in the window that brings most of P1 back
    within ``tolerance`` of P0, where it is clearly better than the fitted one."""
    p0, p1 = c0.points[labels0 == MOVING], c1.subset(labels1 == MOVING)
    if len(p0) < 30 or len(p1) < 30:
        return amount
    # Short of the cup's figure by a little (a part that swung back), beyond it by much (one that swung on).
    back, on, step = (np.deg2rad(25.0), np.deg2rad(90.0), np.deg2rad(0.5)) if joint_type == "revolute" else (0.08, 0.3, 0.002)
    if joint_type == "revolute":
        panel = panel_angle(p0, p1.points, direction, amount)
        if panel is not None and amount - back <= panel <= amount + on:
            return panel
    tree = cKDTree(p0)
    p1 = p1.subset(np.linspace(0, len(p1) - 1, min(len(p1), 1000)).astype(int))  # a thousand points tell the angle
    amounts = amount + np.arange(-back, on + step / 2, step)

    def share(a: float) -> float:
        return float(np.mean(tree.query(undo_motion(p1, joint_type, origin, direction, a).points)[0] < tolerance))

    shares = np.array([share(a) for a in amounts])
    best = int(np.argmax(shares))
    return float(amounts[best]) if shares[best] > share(amount) + 0.1 else amount


def panel_angle(p0: np.ndarray, p1: np.ndarray, direction: np.ndarray, near: float) -> float | None:
    """The angle about ``direction`` from P0's dominant plane to P1's (``dominant_plane``), the one of the
    two that a plane's unsigned normal leaves nearest ``near``; None where either cloud holds no
    panel (under PANEL_INLIERS of its points on one plane, or a plane across the axis). A door's or
    lid's panel turns by the opened angle whichever face each scan saw, while matching points pulls
    the inner face C1 sees onto the outer face C0 saw: on bench_full24's five doors and lids the
    matched angle stood 0.1 to 5.0 degrees off the truth, the panels' 0.0 to 0.5."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    normals = []
    for points in (p0, p1):
        normal, inliers = dominant_plane(np.asarray(points, float), PANEL_THICKNESS)
        n = normal - d * np.dot(normal, d)
        if inliers.sum() < PANEL_INLIERS * len(points) or np.linalg.norm(n) < PANEL_ACROSS_AXIS:
            return None
        normals.append(n / np.linalg.norm(n))
    a = np.arctan2(np.dot(np.cross(*normals), d), np.dot(*normals))
    return float(a + np.pi * np.round((near - a) / np.pi))


def dominant_plane(points: np.ndarray, threshold: float, iterations: int = 500, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The unit normal of the plane most ``points`` lie within ``threshold`` of (RANSAC over seeded triples,
    refitted to its inliers by least squares) and which points lie there. By hand, because Open3D 0.20's seeded
    ``segment_plane`` does not repeat: four copies of one call on trash can seed 0's lid points, run at once,
    gave two planes 0.97 degrees apart, and two runs of that can gave opened angles 0.44 degrees apart."""
    rng = np.random.default_rng(seed)
    triples = points[rng.integers(0, len(points), (iterations, 3))]
    n = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    length = np.linalg.norm(n, axis=1)
    n, o = n[length > 1e-12] / length[length > 1e-12, None], triples[length > 1e-12, 0]
    if not len(n):
        return np.array([0.0, 0.0, 1.0]), np.zeros(len(points), bool)
    near = np.abs(points @ n.T - np.einsum("kc,kc->k", o, n)) < threshold  # (points, hypotheses)
    best = int(np.argmax(near.sum(0)))
    normal, inliers = n[best], near[:, best]
    for _ in range(REFITS):
        if inliers.sum() < 3:
            break
        c = points[inliers].mean(0)
        normal = np.linalg.svd(points[inliers] - c)[2][-1]
        inliers = np.abs((points - c) @ normal) < threshold
    return normal, inliers


def open3d_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, float)))


def without_outliers(cloud: Cloud) -> Cloud:
    """Drop points with fewer than OUTLIER_NEIGHBOURS others within OUTLIER_RADIUS (Open3D). A static
    point mislabelled moving near a hinge is carried by the inverse motion up to a metre away, and one
    such point stretches the part's box (the completion network's frame) to a size the part does not
    have; a statistical filter also took the sparse far side of a drawer, which the box needs."""
    _, keep = open3d_cloud(cloud.points).remove_radius_outlier(OUTLIER_NEIGHBOURS, OUTLIER_RADIUS)
    return cloud.subset(np.asarray(keep, int)) if len(keep) else cloud


def part_cloud(c0: Cloud, labels0: np.ndarray, c1: Cloud, labels1: np.ndarray, joint_type: str, origin: np.ndarray,
               direction: np.ndarray, amount: float, reach: float = NEAR_P0, voxel: float = VOXEL) -> Cloud:
    """P0 plus P1 brought into the rest pose, de-duplicated, outliers removed. Static points of C1
    mislabelled as moving are carried by the whole motion, so of P1 only points that land inside
    C0's box (grown by REST_BOX_MARGIN) are kept: the part at rest lies inside the object. A
    drawer's cavity labelled moving landed behind the back wall, and its few dozen points
    stretched the part frame the completion works in (storage seed 5's drawer: E_recon CD 16 ->
    1.6). Of a revolute part's P1, only points within ``reach`` (NEAR_P0) of P0 are kept: a door's or
    lid's inner face lands there, while a fridge door opened to 111 degrees swung its mislabelled
    shelves a metre away (E_recon CD 75). A drawer keeps P1 within its front's outline: its box, which P0 never
    saw, lies deep behind its front (the NEAR_P0 filter cut the default object's drawer to its front,
    CD 5.5 -> 31)."""
    p0 = c0.subset(labels0 == MOVING)
    moved_back = undo_motion(c1.subset(labels1 == MOVING), joint_type, origin, direction, amount)
    moved_back = moved_back.subset(in_rest_box(moved_back.points, c0))
    if len(p0) >= 30 and len(moved_back):
        if joint_type == "revolute":
            moved_back = moved_back.subset(cKDTree(p0.points).query(moved_back.points)[0] < reach)
        else:
            moved_back = moved_back.subset(_behind_outline(moved_back.points, p0.points, direction))
    return without_outliers(merge(p0, moved_back, voxel))


def door_fittings(c0: Cloud, labels0: np.ndarray, c1: Cloud, labels1: np.ndarray, joint_type: str, origin: np.ndarray,
                  direction: np.ndarray, amount: float, merged: Cloud) -> np.ndarray:
    """A door's measured points that ``merged`` (``part_cloud`` at NEAR_P0) leaves out: those up to
    FITTINGS_REACH from P0 once moved back, a fridge door's bins. The completion network learned on
    partials cut at NEAR_P0 (``completion_data``), so they join its output rather than its input: in
    its input, fridge 0's door (bench_full51) lost coverage, 0.76 -> 0.49 (E_recon CD 0.60 -> 0.71),
    and beside its output gained, 0.76 -> 0.87 (0.60 -> 0.52). None for a drawer, whose box
    ``part_cloud`` keeps whole."""
    if joint_type != "revolute" or not len(merged):
        return np.zeros((0, 3))
    fuller = part_cloud(c0, labels0, c1, labels1, joint_type, origin, direction, amount, reach=FITTINGS_REACH)
    return fuller.points[cKDTree(merged.points).query(fuller.points)[0] > VOXEL]


def _across_axes(direction: np.ndarray) -> np.ndarray:
    """Two unit axes normal to ``direction`` (2, 3)."""
    return np.linalg.svd(np.asarray(direction, float)[None] / np.linalg.norm(direction))[2][1:]


def outline_overlap(a: np.ndarray, b: np.ndarray, joint_type: str, origin: np.ndarray, direction: np.ndarray) -> float:
    """The share of the smaller of two parts' outlines (rest points ``a``, ``b``) that the other's covers, across
    the motion of their joint: a drawer's front seen along its axis, a door's span along its hinge and out from
    it. An outline is the box of the 5th to 95th percentiles, so that a few mislabelled points do not stretch it."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)

    def across(p: np.ndarray) -> np.ndarray:
        if joint_type == "revolute":
            v = p - origin
            t = v @ d
            return np.column_stack([t, np.linalg.norm(v - np.outer(t, d), axis=1)])
        return p @ _across_axes(d).T

    (la, ha), (lb, hb) = (np.percentile(across(p), [5, 95], axis=0) for p in (a, b))
    shared = np.prod(np.clip(np.minimum(ha, hb) - np.maximum(la, lb), 0.0, None))
    return float(shared / max(min(np.prod(ha - la), np.prod(hb - lb)), 1e-12))


def _behind_outline(points: np.ndarray, front: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Which points lie within the outline of a drawer's front seen along its axis (grown by
    REST_BOX_MARGIN): its box hides behind the front, which overlaps the walls around it."""
    across = _across_axes(direction)
    uv, uv0 = points @ across.T, front @ across.T
    return np.all((uv >= uv0.min(0) - REST_BOX_MARGIN) & (uv <= uv0.max(0) + REST_BOX_MARGIN), axis=1)
