"""Furniture pieces from primitives: carcasses, drawers, doors, lids, handles, shelves, racks.

Conventions: object frame, front face toward +x, y to the left, z up. A carcass spans
x in [-D/2, D/2], y in [-W/2, W/2]. Moving parts keep a gap ``GAP`` to the body so that
closed parts never touch it.
"""

from __future__ import annotations

import numpy as np

from drake_recon.objects.model import Box, Cylinder, Joint, Part, Primitive

GAP = 0.003  # m, clearance between a moving part and the body
PANEL_DENSITY = 600.0  # kg/m^3, as the SDF writer's inertias
HANDLE_STYLES = ("bar", "knob", "lip", "pull")
HANDLE_MAX_Z = 1.1  # m: a tall door's vertical handle is lowered to this, within the arm's reach
HANDLE_INSET = 0.015  # m: a vertical handle's ends stay this far inside its panel (a pull's plate reaches 12 mm past its length)

BODY_COLOR = (0.78, 0.72, 0.62)
PART_COLORS = [(0.45, 0.60, 0.78), (0.80, 0.52, 0.40), (0.55, 0.72, 0.48), (0.75, 0.62, 0.82), (0.85, 0.78, 0.40)]
HANDLE_COLOR = (0.25, 0.25, 0.28)
CONTENT_COLOR = (0.70, 0.35, 0.35)


def box(lo, hi) -> Box:
    """A box from its two corners."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return Box(center=tuple((lo + hi) / 2), size=tuple(hi - lo))


def carcass(W: float, D: float, H: float, t: float, z0: float = 0.0, top: bool = True) -> list[Primitive]:
    """A box open at the front: two sides, bottom, back and (optionally) top, walls ``t`` thick."""
    x0, x1, y0, y1, z1 = -D / 2, D / 2, -W / 2, W / 2, z0 + H
    walls = [
        box((x0, y0, z0), (x1, y0 + t, z1)),
        box((x0, y1 - t, z0), (x1, y1, z1)),
        box((x0, y0 + t, z0), (x1, y1 - t, z0 + t)),
        box((x0, y0 + t, z0 + t), (x0 + t, y1 - t, z1 - (t if top else 0))),
    ]
    if top:
        walls.append(box((x0, y0 + t, z1 - t), (x1, y1 - t, z1)))
    return walls


def handle(style: str, face_x: float, at: tuple[float, float], vertical: bool, length: float) -> list[Primitive]:
    """A handle on a front face at x = ``face_x``, centred at (y, z) = ``at``."""
    y, z = at
    if style == "knob":
        return [Cylinder(center=(face_x + 0.015, y, z), radius=0.015, length=0.03, axis="x")]
    if style == "lip":
        if vertical:
            return [box((face_x, y - 0.008, z - length / 2), (face_x + 0.025, y + 0.008, z + length / 2))]
        return [box((face_x, y - length / 2, z - 0.008), (face_x + 0.025, y + length / 2, z + 0.008))]
    if style == "pull":  # a flat plate standing off the face
        half = (0.0, length / 2) if vertical else (length / 2, 0.0)
        return [box((face_x + 0.02, y - half[0] - 0.012, z - half[1] - 0.012), (face_x + 0.03, y + half[0] + 0.012, z + half[1] + 0.012)),
                box((face_x, y - 0.01, z - 0.01), (face_x + 0.02, y + 0.01, z + 0.01))]
    # "bar": a round bar on two posts
    off = 0.045
    axis = "z" if vertical else "y"
    ends = [(y, z - length / 2 + 0.01), (y, z + length / 2 - 0.01)] if vertical else [(y - length / 2 + 0.01, z), (y + length / 2 - 0.01, z)]
    posts = [box((face_x, py - 0.007, pz - 0.007), (face_x + off - 0.008, py + 0.007, pz + 0.007)) for py, pz in ends]
    return posts + [Cylinder(center=(face_x + off, y, z), radius=0.009, length=length, axis=axis)]


def handle_height(z0: float, z1: float, length: float) -> float:
    """The centre height of a vertical handle ``length`` long on a panel spanning z0..z1: mid-height, lowered toward
    HANDLE_MAX_Z, but wholly on the panel. Capped alone, a top freezer door's handle hung below that door, in front
    of the one under it, which then swung the freezer door open with it (refrigerator seed 1 in the loop)."""
    return float(np.clip(min((z0 + z1) / 2, HANDLE_MAX_Z), z0 + length / 2 + HANDLE_INSET, z1 - length / 2 - HANDLE_INSET))


def _margins(overlay) -> tuple[float, float, float, float]:
    return (overlay,) * 4 if np.isscalar(overlay) else tuple(overlay)


def drawer(name: str, y: tuple[float, float], z: tuple[float, float], front_x: float, depth: float,
           rng: np.random.Generator, color, style: str, contents: bool, overlay=0.0) -> Part:
    """A drawer in the opening y x z, its front just before x = ``front_x``.

    The front overlaps the surrounding walls by ``overlay`` (y-, y+, z-, z+) so that no
    line of sight reaches the interior through the gap around a closed part.
    """
    tf, tw = 0.018, 0.012
    oy0, oy1, oz0, oz1 = _margins(overlay)
    y0, y1 = y[0] + GAP, y[1] - GAP
    z0, z1 = z[0] + GAP, z[1] - GAP
    xf = front_x + GAP
    xb = front_x - depth
    front = [box((xf, y[0] - oy0, z[0] - oz0), (xf + tf, y[1] + oy1, z[1] + oz1))]
    ih = 0.7 * (z1 - z0)  # the tray is lower than the front
    tray = [
        box((xb, y0 + 0.004, z0), (xf, y1 - 0.004, z0 + tw)),
        box((xb, y0 + 0.004, z0 + tw), (xf, y0 + 0.004 + tw, z0 + ih)),
        box((xb, y1 - 0.004 - tw, z0 + tw), (xf, y1 - 0.004, z0 + ih)),
        box((xb, y0 + 0.004 + tw, z0 + tw), (xb + tw, y1 - 0.004 - tw, z0 + ih)),
    ]
    hl = min(0.6 * (y1 - y0), 0.25)
    groups = {"panel": front + tray,
              "handle": handle(style, xf + tf, ((y0 + y1) / 2, z0 + 0.62 * (z1 - z0)), vertical=False, length=hl)}
    if contents:
        groups["contents"] = small_contents(rng, (xb + tw, xf - 0.01), (y0 + tw + 0.01, y1 - tw - 0.01), z0 + tw, ih - tw - 0.01)
    travel = float(rng.uniform(0.65, 0.85)) * depth
    joint = Joint("prismatic", origin=(xf, (y0 + y1) / 2, z0), axis=(1.0, 0.0, 0.0), lower=0.0, upper=travel,
                  damping=float(rng.uniform(2.0, 8.0)), friction=float(rng.uniform(0.5, 2.0)))
    return Part(name, "drawer", groups, color, joint)


def side_door(name: str, y: tuple[float, float], z: tuple[float, float], front_x: float, hinge_left: bool,
              rng: np.random.Generator, color, style: str, thickness: float = 0.02,
              inner: list[Primitive] | None = None, overlay=0.0, hinge_wall: float = 0.0) -> Part:
    """A door hinged on a vertical edge, opening outward; ``hinge_left`` puts the hinge at +y.

    ``overlay`` as for ``drawer``. The hinge sits on the panel's back edge; on the hinge
    side the panel covers the whole wall (``hinge_wall`` thick), so that a door swung
    past 90 degrees clears the wall's front edge.
    """
    oy0, oy1, oz0, oz1 = _margins(overlay)
    if hinge_wall > 0:
        oy0, oy1 = (oy0, hinge_wall - GAP) if hinge_left else (hinge_wall - GAP, oy1)
    y0, y1 = y[0] - oy0, y[1] + oy1
    z0, z1 = z[0] - oz0, z[1] + oz1
    xf = front_x + GAP
    panel = [box((xf, y0, z0), (xf + thickness, y1, z1))]
    free_y = y0 + 0.05 if hinge_left else y1 - 0.05
    hl = min(0.5 * (z1 - z0), 0.35)
    groups = {"panel": panel + (inner or []),
              "handle": handle(style, xf + thickness, (free_y, handle_height(z0, z1, hl)), vertical=True, length=hl)}
    hinge_y = y1 if hinge_left else y0
    joint = Joint("revolute", origin=(xf, hinge_y, z0), axis=(0.0, 0.0, 1.0 if hinge_left else -1.0),
                  lower=0.0, upper=float(rng.uniform(1.6, 2.0)),
                  damping=float(rng.uniform(0.2, 1.0)), friction=float(rng.uniform(0.05, 0.3)))
    return Part(name, "door", groups, color, joint)


# Of the closed door's weight torque per radian: at 0.9 a door let go above 60 degrees swung
# back shut (and the loop's scan of the opened state saw it closed); at 0.8 it rests near 64, and
# at 0.72 near 78 (sin t = 0.72 t): past the 61-70 degrees to which the Fetch can hold its face,
# so the informed opening's limp arm lets the weight take it on (bench robot: 0.68-0.75 -> 0.86-0.97).
BOTTOM_DOOR_SPRING = 0.72


def bottom_door(name: str, y: tuple[float, float], z: tuple[float, float], front_x: float,
                rng: np.random.Generator, color, style: str, thickness: float = 0.03, overlay=0.0) -> Part:
    """A door hinged on its bottom edge, opening downward (dishwasher, oven); ``overlay`` as for ``drawer``.

    The hinge runs along the panel's front-bottom edge, so the panel's weight sits behind it
    and holds the closed door shut, as a latch would; once open, a spring balances most of
    the door's weight, as in a real dishwasher or oven, so it does not drop: left a little
    open it closes, left further open it settles at about 78 degrees (where the weight,
    growing as the sine, meets the spring, growing with the angle) or on its stop, and stays
    for the scan.
    """
    oy0, oy1, oz0, oz1 = _margins(overlay)
    y0, y1 = y[0] - oy0, y[1] + oy1
    z0, z1 = z[0] - oz0, z[1] + oz1
    xf = front_x + GAP
    hl = min(0.6 * (y1 - y0), 0.45)
    groups = {"panel": [box((xf, y0, z0), (xf + thickness, y1, z1))],
              "handle": handle(style, xf + thickness, ((y0 + y1) / 2, z1 - 0.06), vertical=False, length=hl)}
    mass = PANEL_DENSITY * thickness * (y1 - y0) * (z1 - z0)
    joint = Joint("revolute", origin=(xf + thickness, (y0 + y1) / 2, z0), axis=(0.0, 1.0, 0.0), lower=0.0,
                  upper=float(rng.uniform(1.4, 1.57)), damping=float(rng.uniform(0.5, 2.0)),
                  friction=float(rng.uniform(0.1, 0.4)), spring=BOTTOM_DOOR_SPRING * mass * 9.81 * (z1 - z0) / 2)
    return Part(name, "door", groups, color, joint)


def shelves(y: tuple[float, float], x: tuple[float, float], z: tuple[float, float], n: int, t: float = 0.015) -> list[Primitive]:
    """``n`` horizontal shelves evenly spaced in the z interval."""
    zs = np.linspace(z[0], z[1], n + 2)[1:-1]
    return [box((x[0], y[0], zc - t / 2), (x[1], y[1], zc + t / 2)) for zc in zs]


def rack(y: tuple[float, float], x: tuple[float, float], zc: float, n_bars: int, r: float = 0.004) -> list[Primitive]:
    """A wire rack: a frame and ``n_bars`` bars front to back."""
    frame = [box((x[0], y[0], zc - r), (x[1], y[0] + 2 * r, zc + r)), box((x[0], y[1] - 2 * r, zc - r), (x[1], y[1], zc + r)),
             box((x[0], y[0], zc - r), (x[0] + 2 * r, y[1], zc + r)), box((x[1] - 2 * r, y[0], zc - r), (x[1], y[1], zc + r))]
    bars = [Cylinder(center=((x[0] + x[1]) / 2, yb, zc), radius=r, length=x[1] - x[0] - 4 * r, axis="x")
            for yb in np.linspace(y[0] + 4 * r, y[1] - 4 * r, n_bars)]
    return frame + bars


def small_contents(rng: np.random.Generator, x: tuple[float, float], y: tuple[float, float], z_floor: float,
                   max_h: float, n: int | None = None) -> list[Primitive]:
    """Boxes and cans standing on a floor at ``z_floor``, kept inside the x-y area, not overlapping."""
    n = int(rng.integers(1, 4)) if n is None else n
    items: list[Primitive] = []
    width = (y[1] - y[0]) / n
    for i in range(n):
        cy = y[0] + (i + 0.5) * width
        h = float(rng.uniform(0.3, 0.9)) * max_h
        foot = min(0.8 * width, 0.8 * (x[1] - x[0]), 0.12)
        if foot < 0.02 or h < 0.02:
            continue
        cx = float(rng.uniform(x[0] + foot / 2, x[1] - foot / 2))
        if rng.random() < 0.5:
            items.append(box((cx - foot / 2, cy - foot / 2 * 0.9, z_floor), (cx + foot / 2, cy + foot / 2 * 0.9, z_floor + h)))
        else:
            items.append(Cylinder(center=(cx, cy, z_floor + h / 2), radius=foot / 2 * 0.9, length=h, axis="z"))
    return items
