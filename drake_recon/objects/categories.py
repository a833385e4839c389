"""Procedural generators for the paper's seven categories, at real-world size.

``generate(category, seed, variant)`` is deterministic: one (category, seed, variant) is
one object. Seeds split by a fixed rule (see ``split_of``) so train and test never meet.
"""

from __future__ import annotations

import numpy as np

from drake_recon.errors import InputError
from drake_recon.objects import builders as b
from drake_recon.objects.model import ArticulatedObject, Box, Cylinder, Joint, Part

CATEGORIES = ("storage", "table", "refrigerator", "microwave", "dishwasher", "oven", "trashcan")
VARIANTS = ("default", "sliding", "nested")
INNER_DRAWER_HEIGHT = 0.6  # m; the nested variant's drawer stands on the shelf level nearest this
# rad: a trash can lid's stop, past vertical, so that a lid opened to it stays open for the scan, as on a real bin: Drake's
# SDF parser models no joint friction that could hold one short of vertical. With stops of 69-97 degrees (before stop
# 55) 83 of the first 100 lids fell shut when the cup let go (trash cans 10 and 15 in the loop: no opened state to scan).
LID_STOP = (1.62, 1.75)
TEST_EVERY = 5  # seed % 5 == 0 is a held-out test seed (20 %, as the paper's 8:2 split)


def split_of(seed: int) -> str:
    return "test" if seed % TEST_EVERY == 0 else "train"


def seeds_of(split: str, n: int) -> list[int]:
    """The first ``n`` seeds of a split."""
    if split not in ("train", "test"):
        raise InputError(f"unknown split {split!r}; use 'train' or 'test'")
    return [s for s in range(n * TEST_EVERY + TEST_EVERY) if split_of(s) == split][:n]


def generate(category: str, seed: int, variant: str = "default") -> ArticulatedObject:
    if category not in CATEGORIES:
        raise InputError(f"unknown category {category!r}; choose one of {', '.join(CATEGORIES)}")
    if variant not in VARIANTS:
        raise InputError(f"unknown variant {variant!r}; choose one of {', '.join(VARIANTS)}")
    if variant != "default" and category != "storage":
        raise InputError(f"the {variant!r} variant exists for the storage category only")
    if seed < 0:
        raise InputError(f"seed must be >= 0, got {seed}")
    rng = np.random.default_rng([CATEGORIES.index(category), VARIANTS.index(variant), seed])
    parts = _GENERATORS[category](rng, variant)
    X_WO = np.eye(4)
    X_WO[2, 3] = _MOUNT_HEIGHT.get(category, 0.0)
    return ArticulatedObject(category=category, seed=seed, parts=parts, variant=variant, X_WO=X_WO)


# Microwaves stand on a counter that is not modelled; the object is welded at its height.
_MOUNT_HEIGHT = {"microwave": 0.8}


def _body(prims, contents=()) -> Part:
    return Part("body", "static", {"shell": list(prims), "contents": list(contents)}, b.BODY_COLOR)


def _storage(rng, variant):
    style = str(rng.choice(b.HANDLE_STYLES))
    layout = {"sliding": "sliding", "nested": "nested"}.get(variant) or str(rng.choice(["drawers", "doors", "mixed"]))
    H = float(rng.uniform(0.5, 1.2) if layout == "drawers" else rng.uniform(0.8, 1.8))
    W = float(rng.uniform(0.5, 1.2))
    D = float(rng.uniform(0.4, 0.6))
    t = float(rng.uniform(0.015, 0.025))
    plinth = float(rng.uniform(0.04, 0.1))
    shell = b.carcass(W, D, H - plinth, t, z0=plinth)
    shell.append(b.box((-D / 2 + 0.03, -W / 2 + 0.02, 0.0), (D / 2 - 0.04, W / 2 - 0.02, plinth)))
    yo = (-W / 2 + t, W / 2 - t)
    z_lo, z_hi = plinth + t, H - t
    x_in = (-D / 2 + t, D / 2)
    parts, contents = [], []
    colors = iter(b.PART_COLORS * 4)
    ov = t / 2 - b.GAP  # fronts cover half of each wall edge around them

    n_drawers = {"drawers": int(rng.integers(1, min(4, int((z_hi - z_lo) / 0.18)) + 1)),
                 "mixed": int(rng.integers(1, 3))}.get(layout, 0)
    drawer_h = (z_hi - z_lo) / n_drawers if layout == "drawers" else float(rng.uniform(0.15, 0.22))
    # Drawers from the top down; what is left below holds the door compartment.
    z_top = z_hi
    for i in range(n_drawers):
        z1, z0 = z_top, z_top - drawer_h + (t if i < n_drawers - 1 or layout != "drawers" else 0.0)
        parts.append(b.drawer(f"drawer_{i}", yo, (z0, z1), D / 2, D - t - 0.03, rng, next(colors), style,
                              contents=bool(rng.random() < 0.5), overlay=ov))
        if i < n_drawers - 1 or layout != "drawers":
            shell.append(b.box((x_in[0], yo[0], z0 - t), (D / 2, yo[1], z0)))  # divider under the drawer
        z_top = z0 - t
    if layout == "drawers":
        return [_body(shell, contents)] + parts

    comp = (z_lo, z_top)  # the compartment behind the door(s)
    n_shelves = int(rng.integers(1, max(2, int((comp[1] - comp[0]) / 0.35)) + 1))
    shelf_x = (x_in[0], D / 2 - 0.04)
    shelf_list = b.shelves(yo, shelf_x, comp, n_shelves, t=t * 0.8)
    shell += shelf_list
    floors = [comp[0]] + [s.center[2] + s.size[2] / 2 for s in shelf_list]
    ceilings = [s.center[2] - s.size[2] / 2 for s in shelf_list] + [comp[1]]
    for zf, zc in zip(floors, ceilings):
        if rng.random() < 0.6:
            contents += b.small_contents(rng, (shelf_x[0] + 0.02, shelf_x[1] - 0.08), (yo[0] + 0.02, yo[1] - 0.02), zf, 0.8 * (zc - zf))

    if layout == "sliding":
        tf = 0.018
        half = (yo[0] + yo[1]) / 2
        shell.append(b.box((D / 2 + b.GAP, yo[0], comp[0]), (D / 2 + b.GAP + tf, half, comp[1])))  # fixed panel
        xs = D / 2 + 2 * b.GAP + tf
        panel = [b.box((xs, half - 0.02, comp[0] + b.GAP), (xs + tf, yo[1] + t / 2, comp[1] - b.GAP))]  # overlaps the fixed panel
        hl = min(0.3, 0.5 * (comp[1] - comp[0]))
        groups = {"panel": panel, "handle": b.handle("lip", xs + tf, (yo[1] - 0.04, b.handle_height(*comp, hl)), True, hl)}
        travel = float(rng.uniform(0.8, 0.95)) * (half - yo[0])
        joint = Joint("prismatic", origin=(xs, half, comp[0]), axis=(0.0, -1.0, 0.0), lower=0.0, upper=travel,
                      damping=float(rng.uniform(2.0, 6.0)), friction=float(rng.uniform(0.5, 2.0)))
        parts.append(Part("sliding_door_0", "sliding_door", groups, next(colors), joint))
        return [_body(shell, contents)] + parts

    n_doors = 1 if layout == "nested" or W < 0.7 else int(rng.integers(1, 3))
    if n_doors == 1:
        hinge_left = bool(rng.random() < 0.5)
        parts.append(b.side_door("door_0", yo, comp, D / 2, hinge_left, rng, next(colors), style, overlay=ov, hinge_wall=t))
    else:
        mid = (yo[0] + yo[1]) / 2
        parts.append(b.side_door("door_0", (mid, yo[1]), comp, D / 2, True, rng, next(colors), style, overlay=(-b.GAP, ov, ov, ov), hinge_wall=t))
        parts.append(b.side_door("door_1", (yo[0], mid), comp, D / 2, False, rng, next(colors), style, overlay=(ov, -b.GAP, ov, ov), hinge_wall=t))
    if layout == "nested":
        # A drawer inside the compartment, set back so the door closes in front of it, on the level
        # nearest the arm's height (on the compartment floor, 10-20 cm up, no base pose reached it:
        # `drake-recon reach`).
        level = int(np.argmin([abs(zf - INNER_DRAWER_HEIGHT) if zc - zf > 0.12 else np.inf for zf, zc in zip(floors, ceilings)]))
        zf, zc = floors[level], ceilings[level]
        z1 = zf + min(0.2, 0.8 * (zc - zf))
        inner = b.drawer("inner_drawer_0", (yo[0] + 0.01, yo[1] - 0.01), (zf, z1), D / 2 - 0.05,
                         D - t - 0.09, rng, next(colors), "knob", contents=False)
        inner.behind = "door_0"
        contents = [c for c in contents if not zf - 0.01 < c.center[2] < zc]
        parts.append(inner)
    return [_body(shell, contents)] + parts


def _table(rng, variant):
    style = str(rng.choice(b.HANDLE_STYLES))
    W, D, H = float(rng.uniform(0.8, 1.6)), float(rng.uniform(0.5, 0.8)), float(rng.uniform(0.7, 0.78))
    tt, leg, ha, t = float(rng.uniform(0.03, 0.05)), float(rng.uniform(0.04, 0.06)), float(rng.uniform(0.12, 0.18)), 0.015
    zt = H - tt
    shell = [b.box((-D / 2, -W / 2, zt), (D / 2, W / 2, H))]
    inset = 0.02
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (D / 2 - inset - leg / 2), sy * (W / 2 - inset - leg / 2)
            shell.append(b.box((cx - leg / 2, cy - leg / 2, 0.0), (cx + leg / 2, cy + leg / 2, zt)))
    # The drawer housing hangs under the top, between the legs.
    xf, xb = D / 2 - inset - leg, -D / 2 + inset + leg
    y0, y1 = -W / 2 + inset + leg, W / 2 - inset - leg
    zb = zt - ha
    shell += [b.box((xb, y0, zb), (xf, y1, zb + t)), b.box((xb, y0, zb + t), (xb + t, y1, zt))]
    n = int(rng.integers(1, 4))
    edges = np.linspace(y0, y1, n + 1)
    parts = []
    colors = iter(b.PART_COLORS * 2)
    for i, e in enumerate(edges):  # outer sides and dividers of the housing
        lo, hi = (e, e + t) if i == 0 else (e - t, e) if i == n else (e - t / 2, e + t / 2)
        shell.append(b.box((xb + t, lo, zb + t), (xf, hi, zt)))
    for i in range(n):
        lo = edges[i] + (t if i == 0 else t / 2)
        hi = edges[i + 1] - (t if i == n - 1 else t / 2)
        ov = t / 2 - b.GAP
        parts.append(b.drawer(f"drawer_{i}", (lo, hi), (zb + t, zt), xf, xf - xb - t - 0.02, rng, next(colors), style,
                              contents=bool(rng.random() < 0.5), overlay=(ov, ov, ov, -b.GAP)))
    return [_body(shell)] + parts


def _refrigerator(rng, variant):
    style = str(rng.choice(["bar", "lip", "pull"]))
    H, W, D = float(rng.uniform(1.4, 1.9)), float(rng.uniform(0.6, 0.9)), float(rng.uniform(0.6, 0.75))
    t = float(rng.uniform(0.04, 0.06))
    z0 = 0.05
    shell = b.carcass(W, D, H - z0, t, z0=z0) + [b.box((-D / 2 + 0.05, -W / 2 + 0.03, 0.0), (D / 2 - 0.05, W / 2 - 0.03, z0))]
    yo = (-W / 2 + t, W / 2 - t)
    z_lo, z_hi = z0 + t, H - t
    layout = str(rng.choice(["single", "top_freezer", "side_by_side"] if W > 0.75 else ["single", "top_freezer"]))
    shelf_x = (-D / 2 + t, D / 2 - 0.1)  # shallow, leaving room for the door bins
    colors = iter(b.PART_COLORS * 2)
    compartments = []  # (y range, z range, hinge_left)
    if layout == "single":
        compartments.append((yo, (z_lo, z_hi), bool(rng.random() < 0.5)))
    elif layout == "top_freezer":
        zs = z_hi - float(rng.uniform(0.3, 0.45))
        shell.append(b.box((-D / 2 + t, yo[0], zs - t), (D / 2, yo[1], zs)))
        hl = bool(rng.random() < 0.5)
        compartments += [(yo, (zs, z_hi), hl), (yo, (z_lo, zs - t), hl)]
    else:
        mid = (yo[0] + yo[1]) / 2
        shell.append(b.box((-D / 2 + t, mid - t / 2, z_lo), (D / 2, mid + t / 2, z_hi)))
        compartments += [((mid + t / 2, yo[1]), (z_lo, z_hi), True), ((yo[0], mid - t / 2), (z_lo, z_hi), False)]
    parts, contents = [], []
    for i, (yr, zr, hinge_left) in enumerate(compartments):
        n_shelves = max(1, int((zr[1] - zr[0]) / 0.35))
        sl = b.shelves(yr, shelf_x, zr, n_shelves, t=0.008)
        shell += sl
        floors = [zr[0]] + [s.center[2] + 0.004 for s in sl]
        ceilings = [s.center[2] - 0.004 for s in sl] + [zr[1]]
        for zf, zc in zip(floors, ceilings):
            if rng.random() < 0.7:
                contents += b.small_contents(rng, (shelf_x[0] + 0.02, shelf_x[1] - 0.02), (yr[0] + 0.02, yr[1] - 0.02), zf, 0.8 * (zc - zf))
        xf = D / 2 + b.GAP
        bins = []
        for zb in np.linspace(zr[0] + 0.1, zr[1] - 0.15, max(1, int((zr[1] - zr[0]) / 0.4))):
            bins += [b.box((xf - 0.07, yr[0] + 0.03, zb), (xf, yr[1] - 0.03, zb + 0.01)),
                     b.box((xf - 0.07, yr[0] + 0.03, zb + 0.01), (xf - 0.06, yr[1] - 0.03, zb + 0.06))]
        parts.append(b.side_door(f"door_{i}", yr, zr, D / 2, hinge_left, rng, next(colors), style, thickness=0.05, inner=bins,
                                  overlay=t / 2 - b.GAP, hinge_wall=t))
    return [_body(shell, contents)] + parts


def _microwave(rng, variant):
    style = str(rng.choice(["bar", "lip", "pull"]))
    W, D, H, t = float(rng.uniform(0.45, 0.6)), float(rng.uniform(0.35, 0.45)), float(rng.uniform(0.26, 0.34)), 0.015
    shell = b.carcass(W, D, H, t)
    yd = -W / 2 + t + float(rng.uniform(0.22, 0.28)) * W  # control panel on the -y side
    shell.append(b.box((-D / 2 + t, yd - t, t), (D / 2, yd, H - t)))
    shell.append(b.box((D / 2 - 0.01, -W / 2 + t, t), (D / 2, yd - t, H - t)))  # control panel face
    knobs = [Cylinder(center=(D / 2 + 0.01, (-W / 2 + yd) / 2, zk), radius=0.018, length=0.02, axis="x")
             for zk in np.linspace(0.3 * H, 0.7 * H, 2)]
    cavity_y = (yd, W / 2 - t)
    cx, cy = (-D / 2 + t + D / 2) / 2, (cavity_y[0] + cavity_y[1]) / 2
    rad = 0.42 * min(cavity_y[1] - cavity_y[0], D - t)
    plate = [Cylinder(center=(cx, cy, t + 0.012), radius=0.25 * rad, length=0.024, axis="z"),
             Cylinder(center=(cx, cy, t + 0.028), radius=rad, length=0.008, axis="z")]
    door = b.side_door("door_0", cavity_y, (t, H - t), D / 2, True, rng, b.PART_COLORS[0], style, thickness=0.03, overlay=t / 2 - b.GAP, hinge_wall=t)
    return [_body(shell + knobs, plate)] + [door]


def _dishwasher(rng, variant):
    style = str(rng.choice(["bar", "lip", "pull"]))
    W, D, H, t = float(rng.uniform(0.55, 0.62)), float(rng.uniform(0.55, 0.62)), float(rng.uniform(0.8, 0.86)), 0.02
    k = float(rng.uniform(0.08, 0.12))
    shell = b.carcass(W, D, H - k + t, t, z0=k - t) + [b.box((-D / 2 + 0.05, -W / 2, 0.0), (D / 2 - 0.02, W / 2, k - t))]
    yo, zo = (-W / 2 + t, W / 2 - t), (k, H - t)
    rx = (-D / 2 + t + 0.02, D / 2 - 0.05)
    ry = (yo[0] + 0.02, yo[1] - 0.02)
    h = zo[1] - zo[0]
    shell += b.rack(ry, rx, k + 0.3 * h, 9) + b.rack(ry, rx, k + 0.65 * h, 9)
    shell.append(b.box((-0.02, -0.2 * W, k + 0.12 * h), (0.02, 0.2 * W, k + 0.12 * h + 0.01)))  # spray arm
    cups = b.small_contents(rng, (rx[0] + 0.02, rx[1] - 0.02), (ry[0] + 0.02, ry[1] - 0.02), k + 0.65 * h + 0.004, 0.12)
    door = b.bottom_door("door_0", yo, zo, D / 2, rng, b.PART_COLORS[1], style, overlay=t / 2 - b.GAP)
    return [_body(shell, cups)] + [door]


def _oven(rng, variant):
    style = str(rng.choice(["bar", "lip"]))
    W, D, H, t = float(rng.uniform(0.58, 0.76)), float(rng.uniform(0.55, 0.65)), float(rng.uniform(0.85, 0.95)), 0.025
    k, cp = float(rng.uniform(0.1, 0.15)), float(rng.uniform(0.1, 0.14))
    shell = b.carcass(W, D, H, t)
    yo, zo = (-W / 2 + t, W / 2 - t), (k, H - cp)
    shell += [b.box((-D / 2 + t, yo[0], k - t), (D / 2, yo[1], k)), b.box((-D / 2 + t, yo[0], H - cp), (D / 2, yo[1], H - cp + t)),
              b.box((D / 2 - 0.01, yo[0], t), (D / 2, yo[1], k - t)), b.box((D / 2 - 0.01, yo[0], H - cp + t), (D / 2, yo[1], H - t))]
    knobs = [Cylinder(center=(D / 2 + 0.012, yk, H - cp / 2), radius=0.02, length=0.024, axis="x") for yk in np.linspace(-0.3 * W, 0.3 * W, 4)]
    rx, ry = (-D / 2 + t + 0.02, D / 2 - 0.05), (yo[0] + 0.01, yo[1] - 0.01)
    h = zo[1] - zo[0]
    shell += b.rack(ry, rx, k + 0.33 * h, 11) + b.rack(ry, rx, k + 0.66 * h, 11)
    tray = [b.box((rx[0] + 0.05, -0.25 * W, k + 0.33 * h + 0.004), (rx[1] - 0.05, 0.25 * W, k + 0.33 * h + 0.02))] if rng.random() < 0.6 else []
    door = b.bottom_door("door_0", yo, zo, D / 2, rng, b.PART_COLORS[2], style, thickness=0.04, overlay=t / 2 - b.GAP)
    return [_body(shell + knobs, tray)] + [door]


def _trashcan(rng, variant):
    W, D, H, t = float(rng.uniform(0.28, 0.45)), float(rng.uniform(0.28, 0.45)), float(rng.uniform(0.45, 0.8)), 0.012
    shell = [b.box((-D / 2, -W / 2, 0), (D / 2, W / 2, t)),
             b.box((-D / 2, -W / 2, t), (D / 2, -W / 2 + t, H)), b.box((-D / 2, W / 2 - t, t), (D / 2, W / 2, H)),
             b.box((-D / 2, -W / 2 + t, t), (-D / 2 + t, W / 2 - t, H)), b.box((D / 2 - t, -W / 2 + t, t), (D / 2, W / 2 - t, H))]
    g = 0.01  # the liner stands inside the bin
    x0, x1, y0, y1, tl = -D / 2 + t + g, D / 2 - t - g, -W / 2 + t + g, W / 2 - t - g, 0.004
    hl = H - 0.03
    liner = [b.box((x0, y0, t), (x1, y1, t + tl)), b.box((x0, y0, t), (x1, y0 + tl, hl)), b.box((x0, y1 - tl, t), (x1, y1, hl)),
             b.box((x0, y0 + tl, t), (x0 + tl, y1 - tl, hl)), b.box((x1 - tl, y0 + tl, t), (x1, y1 - tl, hl))]
    th = 0.02
    z = H + b.GAP
    lid = [b.box((-D / 2, -W / 2, z), (D / 2 + 0.015, W / 2, z + th))]
    style = str(rng.choice(["bar", "lip", "knob"]))
    handle = b.handle(style, D / 2 + 0.015, (0.0, z + th / 2), vertical=False, length=min(0.15, 0.5 * W)) if style != "bar" else \
        [Box(center=(D / 2 - 0.06, 0.0, z + th + 0.012), size=(0.025, min(0.15, 0.5 * W), 0.024))]
    joint = Joint("revolute", origin=(-D / 2, 0.0, z), axis=(0.0, -1.0, 0.0), lower=0.0, upper=float(rng.uniform(*LID_STOP)),
                  damping=float(rng.uniform(0.05, 0.3)), friction=float(rng.uniform(0.02, 0.1)))
    return [_body(shell, liner), Part("lid_0", "lid", {"panel": lid, "handle": handle}, b.PART_COLORS[3], joint)]


_GENERATORS = {"storage": _storage, "table": _table, "refrigerator": _refrigerator, "microwave": _microwave,
               "dishwasher": _dishwasher, "oven": _oven, "trashcan": _trashcan}
