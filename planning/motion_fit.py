"""Motion acquisition (loop step 5): a joint from the gripper's own trajectory.

20 uniformly spaced samples; a least-squares line and a circle (plane fit, then a circle
in the plane), both with a robust (soft-L1) loss against the controller's and the cup's
jitter. A circle radius above T_r (normalised units) means the part translated.
"""

from __future__ import annotations

import dataclasses as dc

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from drake_recon.config import PAPER

PRISMATIC_CLEAR = 0.015  # m; a drawer's points stand this far in front of where the cup first held it once it moved
CIRCLE_GAIN = 0.25  # the circle's residual must be below this share of the line's (a 28 cm drawer pull that bowed
# 9 mm passed at 0.5; door arcs of 20 degrees measure below 0.15)
LIFTED_COS = 0.5  # a part lifted when the contact's travel stood within 60 degrees of straight up
PART_SLAB = 0.07  # m; a door at rest lies within its thickness behind, and its handle in front of, the plane
# through its axis and the contact (fridge doors 5 cm thick, handles up to 6.5 cm out)
# A door or lid stands at rest again in a scan of its opened state (``MovedPart.at_rest_in``) where that scan holds a point
# within AT_REST_TOLERANCE (m) of AT_REST_SHARE of the points on it at rest. A lid whose stop lies short of vertical falls
# shut when the cup lets go (trash cans 10 and 15, stops at 84 and 73 degrees: 1.00 of its points); a part standing open
# leaves its rest place empty but for the frame around it (every opened door and lid of bench_full67 and bench_full68,
# networks and oracle: 0.03 to 0.39; ten more test objects': 0.02 to 0.49).
AT_REST_TOLERANCE, AT_REST_SHARE = 0.015, 0.8
OUTLINE_MIN_POINTS = 30  # a drawer's points in front of the contact that outline it (``MovedPart.off_part``)


@dc.dataclass
class FittedMotion:
    """The motion M = (x, y, z, u, v, w) plus its type, in the world frame (metres, radians)."""

    type: str  # "revolute" or "prismatic"
    origin: np.ndarray  # a point on the axis
    direction: np.ndarray  # unit axis; positive motion is the observed opening
    range: float  # angle (rad) or length (m) from start to end
    residual: float  # RMS distance of the samples to the fitted curve (m)
    radius: float  # fitted circle radius (m); inf for a line

    def to_dict(self) -> dict:
        return {"type": self.type, "origin": self.origin.tolist(), "direction": self.direction.tolist(),
                "range": float(self.range), "residual": float(self.residual), "radius": float(self.radius)}


def resample(path: np.ndarray, n: int = PAPER.n_fit_samples) -> np.ndarray:
    """``n`` samples uniformly spaced by arc length along a recorded path (T, 3)."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        raise ValueError("the gripper did not move: nothing to fit")
    t = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(t, s, path[:, k]) for k in range(3)])


def fit_motion(path: np.ndarray, scale_norm: float) -> FittedMotion:
    """Fit a recorded gripper path (world frame, metres); ``scale_norm`` converts metres to normalised units."""
    p = resample(np.asarray(path, float))
    line = _fit_line(p)
    circle = _fit_circle(p)
    # The paper's radius rule, plus: a circle must explain the path clearly better than a
    # line, or a slightly sagging straight pull would pass for a wide arc.
    if circle is None or circle.radius * scale_norm > PAPER.T_r or circle.residual > CIRCLE_GAIN * line.residual:
        return line
    return circle


def _fit_line(p: np.ndarray) -> FittedMotion:
    c = p.mean(0)
    d = np.linalg.svd(p - c)[2][0]
    if np.dot(p[-1] - p[0], d) < 0:
        d = -d
    proj = (p - c) @ d
    res = np.linalg.norm((p - c) - np.outer(proj, d), axis=1)
    return FittedMotion("prismatic", c + d * proj[0], d, float(proj[-1] - proj[0]), float(np.sqrt(np.mean(res**2))), np.inf)


def _fit_circle(p: np.ndarray) -> FittedMotion | None:
    c = p.mean(0)
    vt = np.linalg.svd(p - c)[2]
    e1, e2 = vt[0], vt[1]
    n = np.cross(e1, e2)  # SVD may return a left-handed basis; the angle's sign needs e1 x e2
    uv = np.column_stack([(p - c) @ e1, (p - c) @ e2])
    # Algebraic (Kasa) fit as the start, then a geometric fit with a soft-L1 loss.
    A = np.column_stack([2 * uv, np.ones(len(uv))])
    sol, *_ = np.linalg.lstsq(A, (uv**2).sum(1), rcond=None)
    x0 = np.array([sol[0], sol[1], np.sqrt(max(sol[2] + sol[0] ** 2 + sol[1] ** 2, 1e-12))])
    if not np.all(np.isfinite(x0)) or x0[2] > 1e3:
        return None
    r = least_squares(lambda x: np.hypot(uv[:, 0] - x[0], uv[:, 1] - x[1]) - x[2], x0, loss="soft_l1", f_scale=0.002)
    cu, cv, radius = r.x
    center = c + cu * e1 + cv * e2
    a0 = np.arctan2(uv[0, 1] - cv, uv[0, 0] - cu)
    angles = np.unwrap(np.arctan2(uv[:, 1] - cv, uv[:, 0] - cu) - a0)
    axis = n if angles[-1] > 0 else -n  # right-handed about the axis: positive angle opens
    res = np.hypot(uv[:, 0] - cu, uv[:, 1] - cv) - radius
    # Residual of the plane fit too: a circle fit is only as good as the path is planar.
    off = (p - c) @ n
    rms = float(np.sqrt(np.mean(res**2 + off**2)))
    return FittedMotion("revolute", center, axis, float(abs(angles[-1])), rms, float(abs(radius)))


def disturbed(fit: FittedMotion, start: np.ndarray, points: np.ndarray, margin: float = 0.1,
              margin_deg: float = 15.0) -> np.ndarray:
    """Points that may belong to the moved part in either state, from the fit alone: for a door the
    sector it swept around its axis (out to 1.3 times the contact's radius, the cup holds near the
    free edge), for a drawer whatever stands in front of where the cup first held it."""
    p = np.asarray(points, float)
    a = fit.direction / np.linalg.norm(fit.direction)
    if fit.type == "prismatic":
        return (p - start) @ a > PRISMATIC_CLEAR
    w0 = start - fit.origin
    u0 = w0 - np.dot(w0, a) * a
    r_c = float(np.linalg.norm(u0))
    u0 /= max(r_c, 1e-9)
    w = p - fit.origin
    v = w - np.outer(w @ a, a)
    r = np.linalg.norm(v, axis=1)
    phi = np.arctan2(np.cross(u0, v) @ a, v @ u0)
    m = np.deg2rad(margin_deg)
    return (r < 1.3 * r_c + margin) & (phi > -m) & (phi < fit.range + m)


@dc.dataclass(frozen=True)
class MovedPart:
    """What the fitted motion M says of the part it moved from ``start`` (where the cup first held it)."""

    fit: FittedMotion
    start: np.ndarray

    def marks(self, points: np.ndarray) -> np.ndarray:
        """The points that may lie on the part in either state (``disturbed``)."""
        return disturbed(self.fit, self.start, points)

    def off_part(self, points: np.ndarray) -> np.ndarray:
        """Of a view of the opened state, the points a comparison with C0 can use: neither marked nor, for a drawer,
        behind where the cup first held it within the outline (5th-95th percentiles across its axis) of the view's
        points in front of it, the drawer pulled out. There C0 saw the closed front alone, and the view sees the
        drawer's own inside and its compartment: through a table's drawer as wide as its apron (table seed 2), the
        drawer's inner back wall, 7-10 cm behind the front, drew the views onto that front, 7 cm off along the pull."""
        p = np.asarray(points, float)
        marked = self.marks(p)
        if self.fit.type != "prismatic" or marked.sum() < OUTLINE_MIN_POINTS:
            return ~marked
        a = self.fit.direction / np.linalg.norm(self.fit.direction)
        across = np.linalg.svd(a[None])[2][1:]  # two unit axes normal to the pull
        uv = p @ across.T
        lo, hi = np.percentile(uv[marked], [5, 95], axis=0)
        return ~marked & ~np.all((uv >= lo) & (uv <= hi), axis=1)

    def carried(self, points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Of a scan at rest, the points on a door or lid (``on_part``), turned by M over its range to where the part
        now stands, with their normals. An opened door's free edge faces the camera that faced its front: the one
        surface of an opened fridge that pins the scan's depth, which its side walls leave free. None of a drawer: its
        front C0 saw stays in the scan's counterpart (``disturbed`` marks only what stands in front of the contact)
        and pins the pull's direction. None too where no point lies on the part."""
        p = np.asarray(points, float)
        if self.fit.type == "prismatic":
            return None
        on_part = self.on_part(p)
        if not on_part.any():
            return None
        R = Rotation.from_rotvec(self.fit.range * self.fit.direction / np.linalg.norm(self.fit.direction))
        return R.apply(p[on_part] - self.fit.origin) + self.fit.origin, R.apply(np.asarray(normals, float)[on_part])

    def on_part(self, points: np.ndarray) -> np.ndarray:
        """Of a scan at rest, the points on a door or lid: marked, and within PART_SLAB of the plane through its axis
        and the contact."""
        p = np.asarray(points, float)
        across = np.cross(self.fit.direction / np.linalg.norm(self.fit.direction), self.start - self.fit.origin)
        return self.marks(p) & (np.abs((p - self.fit.origin) @ across) < PART_SLAB * np.linalg.norm(across))

    def at_rest_in(self, rest: np.ndarray, opened: np.ndarray) -> bool:
        """Whether a door or lid stands at rest again in ``opened``, a scan taken after the cup let go of it: that scan
        holds a point near AT_REST_SHARE of the points of ``rest`` on it (``on_part``). Never a drawer: one stays
        where it is pulled."""
        if self.fit.type == "prismatic":
            return False
        on = np.asarray(rest, float)[self.on_part(rest)]
        if not len(on):
            return False
        d = cKDTree(np.asarray(opened, float)).query(on, distance_upper_bound=AT_REST_TOLERANCE)[0]
        return bool(np.mean(d < AT_REST_TOLERANCE) >= AT_REST_SHARE)


def lifted(fit: FittedMotion, start: np.ndarray) -> bool:
    """Whether the fitted motion carried the contact ``start`` mostly upward: a lid's free edge, whose
    opening then faces up (a side door's and a drawer's travel is level, a bottom-hinged door's goes down)."""
    a = fit.direction / np.linalg.norm(fit.direction)
    w0 = np.asarray(start, float) - fit.origin
    travel = fit.range * a if fit.type == "prismatic" else Rotation.from_rotvec(fit.range * a).apply(w0) - w0
    return bool(travel[2] > LIFTED_COS * np.linalg.norm(travel))
