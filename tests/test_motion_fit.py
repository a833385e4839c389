import dataclasses as dc

import numpy as np
import pytest

from drake_recon.metrics import axis_errors
from planning.motion_fit import FittedMotion, fit_motion, resample
from planning.opening import OpeningConfig, opening_path


def _arc(center, axis, radius, a0, a1, n=300, noise=0.0, seed=0):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    e1 = np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t = np.linspace(a0, a1, n)
    p = np.asarray(center) + radius * (np.cos(t)[:, None] * e1 + np.sin(t)[:, None] * e2)
    return p + np.random.default_rng(seed).normal(0, noise, p.shape)


def test_a_door_arc_fits_a_revolute_axis():
    path = _arc([0.3, -0.4, 0.1], [0, 0, -1], 0.7, 0.0, 0.9, noise=0.0005)
    fit = fit_motion(path, scale_norm=1 / 1.2)
    assert fit.type == "revolute"
    err = axis_errors(fit.origin, fit.direction, [0.3, -0.4, 0.5], [0, 0, -1], True, 1 / 1.2)
    assert err["angle_deg"] < 0.5 and err["E_mo_pos"] < 0.3
    assert fit.range == pytest.approx(0.9, abs=0.02) and fit.radius == pytest.approx(0.7, abs=0.005)
    assert np.dot(fit.direction, [0, 0, -1]) > 0  # the opening sense is kept


def test_a_drawer_line_fits_prismatic_even_when_it_sags():
    t = np.linspace(0, 0.3, 200)
    path = np.column_stack([0.3 + t, np.zeros_like(t), 0.8 - 0.002 * np.sin(np.pi * t / 0.3)])  # 2 mm sag
    fit = fit_motion(path + np.random.default_rng(1).normal(0, 0.0003, path.shape), scale_norm=1.0)
    assert fit.type == "prismatic"
    assert np.dot(fit.direction, [1, 0, 0]) > 0.999 and fit.range == pytest.approx(0.3, abs=0.01)


def test_the_radius_rule_calls_a_huge_circle_a_line():
    path = _arc([0, 5.0, 0], [0, 0, 1], 5.0, -0.1, 0.0)  # radius 5 m, normalised 5 > T_r
    assert fit_motion(path, scale_norm=1.0).type == "prismatic"


def test_resample_gives_uniform_spacing_and_rejects_a_still_gripper():
    p = resample(np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.0]]), 21)
    assert np.allclose(np.linalg.norm(np.diff(p, axis=0), axis=1), 0.1)
    with pytest.raises(ValueError, match="did not move"):
        resample(np.zeros((5, 3)))


def test_axis_errors_of_known_lines():
    e = axis_errors([0, 0, 0], [0, 0, 1], [0.1, 0, 0], [0, np.sin(0.01), np.cos(0.01)], True, 2.0)
    assert e["E_mo_dir"] == pytest.approx((1 - np.cos(0.01)) * 100)
    assert e["E_mo_pos"] == pytest.approx(0.1 * 2.0 * 100, rel=1e-3)
    assert "E_mo_pos" not in axis_errors([0, 0, 0], [1, 0, 0], [0, 0, 0], [1, 0, 0], False, 1.0)


def test_a_tilted_axis_that_crosses_the_true_one_is_off_at_the_part():
    # Crossing at the origin, 0.01 rad apart: the paper's line-line distance is 0, yet 1 unit along the axis, where the
    # part stands, the fitted axis passes 0.01 from the true one.
    e = axis_errors([0, 0, 0], [0, np.sin(0.01), np.cos(0.01)], [0, 0, 0], [0, 0, 1], True, 2.0, at=[0.3, 0, 1.0])
    assert e["E_mo_pos"] == pytest.approx(0, abs=1e-9)
    assert e["E_mo_pos_at_part"] == pytest.approx(0.01 * 2.0 * 100, rel=1e-3)
    assert "E_mo_pos_at_part" not in axis_errors([0, 0, 0], [0, 0, 1], [0, 0, 0], [0, 0, 1], True, 2.0)


def test_the_swept_region_holds_the_open_and_closed_door_and_not_the_far_side():
    from planning.motion_fit import FittedMotion, disturbed

    fit = FittedMotion("revolute", np.zeros(3), np.array([0.0, 0.0, 1.0]), np.pi / 2, 0.0, 0.4)
    start = np.array([0.4, 0.0, 0.5])  # the cup near the free edge of a 0.45 m door, closed along +x
    closed, opened = np.array([0.3, 0.0, 0.2]), np.array([0.0, 0.3, 1.0])
    behind_hinge, far = np.array([-0.3, -0.1, 0.5]), np.array([1.2, 0.0, 0.5])
    assert disturbed(fit, start, np.stack([closed, opened, behind_hinge, far])).tolist() == [True, True, False, False]
    drawer = FittedMotion("prismatic", start, np.array([1.0, 0.0, 0.0]), 0.3, 0.0, np.inf)
    assert disturbed(drawer, start, np.stack([start + [0.2, 0, 0], start + [0.005, 0.3, 0], start - [0.1, 0, 0]])).tolist() == [True, False, False]


def test_the_door_c0_saw_is_carried_to_where_it_opened_and_its_neighbours_stay():
    from planning.motion_fit import MovedPart

    fit = FittedMotion("revolute", np.zeros(3), np.array([0.0, 0.0, 1.0]), np.pi / 2, 0.0, 0.4)
    door_face, free_edge = np.array([0.3, -0.01, 0.5]), np.array([0.45, -0.03, 0.5])  # closed along +x, 5 cm thick
    side_wall = np.array([0.47, -0.1, 0.5])  # the body's far side: in the swept sector (``disturbed``), 10 cm behind the door
    normals = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    moved = MovedPart(fit, np.array([0.4, 0.0, 0.5]))
    points, turned = moved.carried(np.stack([door_face, free_edge, side_wall]), normals)
    np.testing.assert_allclose(points, [[0.01, 0.3, 0.5], [0.03, 0.45, 0.5]], atol=1e-12)
    np.testing.assert_allclose(turned, [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], atol=1e-12)  # the free edge now faces +y
    drawer = MovedPart(FittedMotion("prismatic", np.zeros(3), np.array([1.0, 0.0, 0.0]), 0.3, 0.0, np.inf), np.zeros(3))
    assert drawer.carried(np.stack([door_face]), normals[:1]) is None
    assert moved.carried(np.stack([side_wall]), normals[2:]) is None  # nothing on the door


def test_a_view_of_a_pulled_drawer_compares_only_what_c0_could_see():
    from planning.motion_fit import MovedPart

    # A drawer 0.6 m wide whose front stood at x = 0.2 (the cup held it there), pulled out 0.25 m along +x.
    rng = np.random.default_rng(0)
    drawer = MovedPart(FittedMotion("prismatic", np.zeros(3), np.array([1.0, 0.0, 0.0]), 0.25, 0.0, np.inf), np.array([0.2, 0.0, 0.6]))
    front = np.column_stack([np.full(400, 0.45), rng.uniform(-0.3, 0.3, 400), rng.uniform(0.55, 0.65, 400)])  # pulled out
    back = np.column_stack([np.full(200, 0.1), rng.uniform(-0.25, 0.25, 200), rng.uniform(0.57, 0.63, 200)])  # its inner back wall
    leg = np.column_stack([np.full(100, 0.2), np.full(100, 0.5), rng.uniform(0.0, 0.7, 100)])  # beside the drawer
    top = np.column_stack([rng.uniform(-0.25, 0.2, 300), rng.uniform(-0.6, 0.6, 300), np.full(300, 0.75)])  # above it
    keep = drawer.off_part(np.concatenate([front, back, leg, top]))
    assert not keep[:600].any()  # the drawer, out and in: C0 saw only its closed front there
    assert keep[600:].all()  # the table around it
    door = MovedPart(FittedMotion("revolute", np.zeros(3), np.array([0.0, 0.0, 1.0]), 1.0, 0.0, 0.4), np.array([0.4, 0.0, 0.5]))
    points = np.concatenate([front, back, leg, top])
    np.testing.assert_array_equal(door.off_part(points), ~door.marks(points))  # a door: what it swept, as before


def test_a_lid_that_fell_shut_when_let_go_is_found_at_rest_in_the_opened_scan():
    from planning.motion_fit import MovedPart

    # A 0.4 m lid hinged on y at the origin, lying along +x at rest; the cup opened it 70 degrees.
    fit = FittedMotion("revolute", np.zeros(3), np.array([0.0, -1.0, 0.0]), np.deg2rad(70.0), 0.0, 0.35)
    moved = MovedPart(fit, np.array([0.35, 0.0, 0.0]))
    rng = np.random.default_rng(0)
    lid = np.column_stack([rng.uniform(0.0, 0.4, 1500), rng.uniform(-0.2, 0.2, 1500), np.zeros(1500)])
    rim = np.column_stack([np.full(300, 0.41), rng.uniform(-0.2, 0.2, 300), np.full(300, -0.01)])  # the bin's front rim
    inside = np.column_stack([rng.uniform(0.02, 0.38, 1500), rng.uniform(-0.18, 0.18, 1500), np.full(1500, -0.5)])  # its floor
    c, s_ = np.cos(fit.range), np.sin(fit.range)
    opened = lid @ np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]])  # turned up about -y
    assert opened[:, 2].max() > 0.3  # the lid stands up
    rest = np.concatenate([lid, rim])
    assert moved.at_rest_in(rest, np.concatenate([lid + rng.normal(0, 0.002, lid.shape), rim, inside]))  # fell shut
    assert not moved.at_rest_in(rest, np.concatenate([opened, rim, inside]))  # stands open: its rest place is empty
    drawer = MovedPart(FittedMotion("prismatic", np.zeros(3), np.array([1.0, 0.0, 0.0]), 0.3, 0.0, np.inf), np.zeros(3))
    assert not drawer.at_rest_in(rest, rest)


def test_the_opening_path_continues_the_fitted_arc_and_line_chunk_by_chunk():
    config = OpeningConfig(chunk_deg=30.0, step_deg=3.0, door_cap_deg=120.0, chunk_m=0.12, step_m=0.015, drawer_max_m=0.3)
    door = FittedMotion("revolute", np.array([0.0, 0.0, 0.5]), np.array([0, 0, 1.0]), 0.6, 0.0, 0.6)
    cup = np.array([0.6 * np.cos(0.6), 0.6 * np.sin(0.6), 0.9])
    points, tangents, last = opening_path(door, cup, config)
    assert len(points) == 10 and not last  # 30 degrees in 3 degree steps; 120 is farther
    assert np.allclose(np.hypot(points[:, 0], points[:, 1]), 0.6) and np.allclose(points[:, 2], 0.9)
    assert np.allclose(np.arctan2(points[-1, 1], points[-1, 0]), 0.6 + np.deg2rad(30))  # onward, in the opening sense
    assert np.allclose(np.einsum("ij,ij->i", tangents, points - [0, 0, 0.9]), 0, atol=1e-9)  # along the arc
    assert np.all(np.cross(points - [0, 0, 0.9], tangents)[:, 2] > 0)
    nearly = dc.replace(door, range=np.deg2rad(110))
    assert opening_path(nearly, cup, config)[2]  # the last chunk
    drawer = FittedMotion("prismatic", np.zeros(3), np.array([1.0, 0, 0]), 0.25, 0.0, np.inf)
    points, tangents, last = opening_path(drawer, np.array([0.25, 0, 0.5]), config)
    assert last and len(points) == 3 and np.allclose(points[-1], [0.295, 0, 0.5]) and np.allclose(tangents, [1.0, 0, 0])
    assert not len(opening_path(dc.replace(drawer, range=0.3), np.zeros(3), config)[0])


def test_only_a_lid_lifts_the_contact():
    from planning.motion_fit import FittedMotion, lifted

    # A trash can's lid hinged along its back top edge, the cup at its front edge, opened 80 degrees.
    lid = FittedMotion("revolute", np.array([-0.2, 0.0, 0.6]), np.array([0.0, -1.0, 0.0]), np.deg2rad(80), 0.0, 0.4)
    assert lifted(lid, np.array([0.2, 0.0, 0.62]))
    side_door = FittedMotion("revolute", np.array([0.3, -0.3, 0.5]), np.array([0.0, 0.0, 1.0]), np.deg2rad(90), 0.0, 0.5)
    assert not lifted(side_door, np.array([0.3, 0.2, 0.8]))
    # An oven's door hinged along its bottom front edge, the cup at its top: the contact swings out and down.
    bottom_door = FittedMotion("revolute", np.array([0.3, 0.0, 0.1]), np.array([0.0, 1.0, 0.0]), np.deg2rad(80), 0.0, 0.5)
    assert not lifted(bottom_door, np.array([0.32, 0.0, 0.6]))
    drawer = FittedMotion("prismatic", np.zeros(3), np.array([1.0, 0.0, 0.0]), 0.3, 0.0, np.inf)
    assert not lifted(drawer, np.array([0.3, 0.0, 0.5]))
