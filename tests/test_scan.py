import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from conftest import scan_with
from drake_recon.errors import InputError
from drake_recon.objects.categories import CATEGORIES
from drake_recon.world import Scenario, build_world
from perception.scanning import SLIT_PX, Scan, Scanner, View, _through_slit, look_at, view_error_mm

SCAN_CASES = [(c, 0) for c in CATEGORIES] + [(c, 1) for c in ("storage", "table", "refrigerator")]


@pytest.mark.parametrize("category,seed", SCAN_CASES)
def test_opening_a_part_reveals_interior_points(scanner_of, category, seed):
    scanner = scanner_of(category, seed)
    rest, _ = scan_with(scanner, {})
    assert len(rest.points) == 8192
    assert rest.interior.mean() < 0.005, "with every part closed the scan should see (almost) no interior"
    for part in scanner.world.gt.moving_parts:
        if part.behind:
            continue
        opened, _ = scan_with(scanner, {part.name: 1.0})
        assert opened.interior.mean() > 0.05, f"opening {part.name} revealed nothing"
        assert opened.interior.sum() > 20 * max(rest.interior.sum(), 1)


def test_a_surface_seen_only_through_a_slit_is_not_seen():
    depth = np.full((40, 40), 2.0)  # a far wall
    depth[:, :18] = depth[:, 20:] = 1.0  # a nearer panel with a 2-pixel slit in it
    depth[25:, 30:] = 3.0  # past the panel's corner, one nearer side only: an edge, not a slit
    slit = _through_slit(depth)
    assert slit[:, 18:20].all() and slit.sum() == 2 * 40
    depth[:, 18 - SLIT_PX:20 + SLIT_PX] = 2.0  # a slit 2 SLIT_PX + 2 pixels wide: its middle is a view
    assert not _through_slit(depth)[:, 18:20].any()


def test_a_closed_microwaves_cavity_floor_is_interior_though_its_doors_clearance_is_open(scanner_of):
    # A dome camera above the front looks down the 3 mm clearance between the door and the carcass's top
    # onto the cavity floor: such stripes were flagged seen at rest (0.67 of these 269 floor points interior).
    scanner = scanner_of("microwave", 0)
    opened, _ = scan_with(scanner, {"door_0": 1.0})
    rest, _ = scan_with(scanner, {})
    door_y = rest.points[rest.part_ids == rest.part_names.index("door_0"), 1]
    body = opened.points[opened.part_ids == 0]
    floor = ((opened.part_ids == 0) & (opened.normals[:, 2] > 0.9) & (opened.points[:, 2] < body[:, 2].min() + 0.02)
             & (opened.points[:, 0] < body[:, 0].max() - 0.03) & (opened.points[:, 1] > door_y.min() + 0.02)
             & (opened.points[:, 1] < door_y.max() - 0.02))
    assert floor.sum() > 100 and opened.interior[floor].mean() > 0.97


@pytest.mark.parametrize("category,seed", [(c, 2) for c in CATEGORIES])
def test_labels_agree_with_the_nearest_ground_truth_surface(scanner_of, category, seed):
    scanner = scanner_of(category, seed, noise=False)
    world = scanner.world
    part = world.gt.moving_parts[0].name
    scan, context = scan_with(scanner, {part: 0.7})
    root = world.scenario.object_dir
    samples, owner = [], []
    for k, (p, X_WL) in enumerate(zip(world.gt.parts, world.link_poses(context))):
        mesh = trimesh.util.concatenate([trimesh.load(f"{root}/{rel}", force="mesh") for rel in p.meshes])
        mesh.apply_transform(X_WL)
        pts, _ = trimesh.sample.sample_surface_even(mesh, 60000, seed=0)
        samples.append(pts)
        owner.append(np.full(len(pts), k))
    _, nearest = cKDTree(np.concatenate(samples)).query(scan.points)
    agree = np.concatenate(owner)[nearest] == scan.part_ids
    assert agree.mean() > 0.97
    assert set(np.unique(scan.part_ids)) >= {0, world.part_index(part)}


def test_normals_face_the_cameras_and_noise_is_seeded(scanner_of):
    scanner = scanner_of("microwave", 1)
    a, _ = scan_with(scanner, {}, seed=3)
    b, _ = scan_with(scanner, {}, seed=3)
    c, _ = scan_with(scanner, {}, seed=4)
    np.testing.assert_array_equal(a.points, b.points)
    assert not np.array_equal(a.points, c.points)
    assert np.allclose(np.linalg.norm(a.normals, axis=1), 1.0, atol=1e-4)
    to_cam = a.camera_poses[:, None, :3, 3] - a.points[None]
    facing = np.max(np.einsum("vnk,nk->vn", to_cam, a.normals), axis=0) > 0
    assert facing.mean() > 0.99
    assert len(a.camera_poses) == 3


def test_noise_model_can_be_switched_off(scanner_of):
    noisy, _ = scan_with(scanner_of("oven", 1), {})
    clean, _ = scan_with(scanner_of("oven", 1, noise=False), {})
    # A flat face is flatter without noise: compare the spread of points on the front plane.
    def front_spread(s):
        x = s.points[:, 0]
        front = x > np.quantile(x, 0.98) - 0.004
        return np.std(x[front])
    assert front_spread(clean) < front_spread(noisy)


def test_scan_round_trips_through_npz(scanner_of, tmp_path):
    scan, _ = scan_with(scanner_of("trashcan", 1), {"lid_0": 1.0})
    scan.save(tmp_path)
    back = Scan.load(tmp_path / "scan.npz")
    np.testing.assert_array_equal(back.points, scan.points)
    np.testing.assert_array_equal(back.interior, scan.interior)
    assert back.part_names == scan.part_names and back.joint_positions == pytest.approx(scan.joint_positions)
    np.testing.assert_array_equal(back.view_errors_mm, scan.view_errors_mm)
    np.testing.assert_array_equal(back.depth_maps, scan.depth_maps)
    assert (tmp_path / "scan.ply").stat().st_size > 8192 * 12
    pn = back.points_norm
    assert pn.min() > -0.6 and pn.max() < 1.6


def test_an_object_out_of_view_gives_an_empty_scan_error(object_dirs):
    world = build_world(Scenario(object_dir=str(object_dirs("table", 1)), object_pose=[0.0, 0.0, -20.0, 0.0]))
    with pytest.raises(InputError, match="empty scan"):
        Scanner(world).scan(world.diagram.CreateDefaultContext(), np.random.default_rng(0))


def test_object_placement_moves_the_ground_truth(object_dirs):
    d = object_dirs("storage", 1)
    base = build_world(Scenario(object_dir=str(d)))
    moved = build_world(Scenario(object_dir=str(d), object_pose=[1.0, 2.0, 0.0, 90.0]))
    j0, j1 = base.gt.moving_parts[0].joint, moved.gt.moving_parts[0].joint
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    np.testing.assert_allclose(j1.origin_world, R @ np.asarray(j0.origin_world) + [1.0, 2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(j1.origin_norm, j0.origin_norm, atol=1e-6)
    np.testing.assert_allclose(moved.gt.to_norm(np.array([j1.origin_world]))[0], j0.origin_norm, atol=1e-6)


def test_open_fraction_out_of_range_is_rejected(scanner_of):
    world = scanner_of("table", 1).world
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        world.set_open_fractions(world.diagram.CreateDefaultContext(), {"drawer_0": 1.5})
    with pytest.raises(InputError, match="static"):
        world.set_open_fractions(world.diagram.CreateDefaultContext(), {"body": 0.5})


def test_scenario_loads_from_yaml_with_drake_config_structs(tmp_path, object_dirs):
    (tmp_path / "s.yaml").write_text(
        f"plant:\n  time_step: 0.002\nobject_dir: {object_dirs('table', 1)}\nobject_pose: [0.5, 0, 0, 30]\n"
        "scan:\n  noise:\n    enabled: false\n  camera:\n    width: 320\n    height: 240\n")
    scenario = Scenario.load(tmp_path / "s.yaml")
    assert scenario.plant.time_step == 0.002 and scenario.plant.discrete_contact_approximation == "sap"
    assert scenario.scan.camera.width == 320 and not scenario.scan.noise.enabled
    world = build_world(scenario)
    assert world.plant.time_step() == 0.002
    np.testing.assert_allclose(world.X_WO[:3, 3], [0.5, 0, 0])
    image = world.diagram.GetOutputPort("depth_image").Eval(world.diagram.CreateDefaultContext())
    assert (image.width(), image.height()) == (320, 240)


def test_what_an_opening_revealed_is_hidden_at_rest(scanner_of):
    # The points an opened scan may not be registered on: those C0's own surface hid from its cameras.
    scanner = scanner_of("storage", 2)
    c0, _ = scan_with(scanner, {})
    c1, _ = scan_with(scanner, {"door_0": 1.0}, seed=1)
    hidden = scanner.hidden_at_rest(c1.points, c0)
    door = c1.part_ids == c1.part_names.index("door_0")
    assert hidden[c1.interior].mean() > 0.4  # the compartment behind the door (0.52)
    assert hidden[~c1.interior & ~door].mean() < 0.15  # the front frame, sides and top C0 saw (0.04)
    assert not hidden[door].any()  # the door swung open stands in front of what C0 saw
    assert scanner.hidden_at_rest(c0.points, c0).mean() < 0.03  # faces behind a handle (0.01)


def test_a_scan_sees_through_the_space_in_front_of_what_it_measured_and_not_behind_it(scanner_of):
    # The free space a scan keeps (``Scan.seen_through``), from every ray's measured depth, noise and dropout included.
    scan, _ = scan_with(scanner_of("table", 0), {})
    assert scan.depth_maps.shape == (3, 240, 320)
    eye = scan.camera_poses[0][:3, 3]
    front = scan.points[np.einsum("ij,ij->i", scan.normals, eye - scan.points) > 0.5 * np.linalg.norm(eye - scan.points, axis=1)]
    toward = (eye - front) / np.linalg.norm(eye - front, axis=1, keepdims=True)
    assert scan.seen_through(scan.points, 0.02, scan.normals).mean() < 0.02  # what it measured stood there (0.013)
    assert scan.seen_through(front + 0.1 * toward, 0.02).mean() > 0.9  # 10 cm nearer the front camera: free (0.97)
    assert scan.seen_through(front - 0.05 * toward, 0.02).mean() < 0.05  # behind the face it saw: unknown (0.021)
    under_top = np.array([*(scan.points.min(0)[:2] + scan.points.max(0)[:2]) / 2, 0.1])  # between the legs, 10 cm up
    assert scan.seen_through(under_top[None], 0.02)[0]


def test_a_fridges_inner_side_walls_seen_through_its_door_are_hidden_at_rest(scanner_of):
    # A side camera saw the outer face of each side wall at a grazing angle, so the inner face a wall's
    # thickness (4-6 cm) behind it lies within that cell's depth slack; only its normal, turned away from that camera, tells.
    scanner = scanner_of("refrigerator", 0)
    c0, _ = scan_with(scanner, {})
    c1, _ = scan_with(scanner, {"door_0": 1.0}, seed=1)
    across = np.abs(c1.normals @ scanner.world.X_WO[:3, 1]) > 0.9
    inner_sides = c1.interior & across & (c1.part_ids != c1.part_names.index("door_0"))
    assert inner_sides.sum() > 500
    assert scanner.hidden_at_rest(c1.points[inner_sides], c0).mean() < 0.9  # without the normals (0.86)
    assert scanner.hidden_at_rest(c1.points[inner_sides], c0, c1.normals[inner_sides]).mean() > 0.97  # 0.99
    door = c1.part_ids == c1.part_names.index("door_0")
    assert scanner.hidden_at_rest(c1.points[door], c0, c1.normals[door]).mean() < 0.02  # the open door stands in front (0.005)


def test_a_views_registration_error_is_measured_through_its_noise(scanner_of):
    scanner = scanner_of("storage", 4)
    view = scanner.render(scanner.world.diagram.CreateDefaultContext(), scanner.front_view(), np.random.default_rng(0))
    assert view_error_mm(view) < 1.0  # the depth noise alone (mm-scale per point) averages out
    turned = Rotation.from_euler("z", 1.0, degrees=True).as_matrix()
    off = View(view.clean, view.points @ turned.T + np.array([0.03, 0.0, 0.0]), view.part_ids, view.X_WC)
    shift = np.linalg.norm(view.points @ turned.T + np.array([0.03, 0.0, 0.0]) - view.points, axis=1).mean() * 1000
    assert view_error_mm(off) == pytest.approx(shift, rel=0.05)


@pytest.mark.parametrize("category, nearer", [("microwave", True), ("refrigerator", False)])
def test_the_near_front_view_stands_as_near_as_the_box_allows_and_no_farther_than_the_first_look(object_dirs, tmp_path, category, nearer):
    scenario = Scenario(object_dir=str(object_dirs(category, 0)))
    scenario.scan.near_front_view = True
    scanner = Scanner(build_world(scenario))
    context = scanner.world.diagram.CreateDefaultContext()
    look = scanner.render(context, scanner.front_view(), np.random.default_rng(0))
    X = scanner.nearer_front_view(look.points, look.X_WC)
    assert (X is not None) == nearer  # a fridge's box asks for more than the 2.6 m the robot starts at
    if not nearer:
        scan = scanner.scan(context, np.random.default_rng(1))
        assert scan.first_look is None and scan.for_interaction is scan
        return
    assert np.linalg.norm(X[:2, 3] - look.X_WC[:2, 3]) > 1.0  # a microwave's: 1.4 m nearer, 1.2 m from its centre
    noise = lambda view: np.linalg.norm(view.points - view.clean, axis=1).mean()
    assert noise(scanner.render(context, X, np.random.default_rng(0))) < 0.35 * noise(look)  # mean 1.2 mm against 4.8 (sigma ~ z^2)
    scan = scanner.scan(context, np.random.default_rng(1))
    np.testing.assert_allclose(scan.camera_poses[0][:3, 3], X[:3, 3], atol=0.03)  # the scan's front view is the near one
    # The interaction network's scan: the first look with the same side views.
    assert scan.for_interaction is scan.first_look
    np.testing.assert_allclose(scan.first_look.camera_poses[0], look.X_WC)
    np.testing.assert_allclose(scan.first_look.camera_poses[1:], scan.camera_poses[1:])
    scan.save(tmp_path)
    back = Scan.load(tmp_path / "scan.npz")
    np.testing.assert_array_equal(back.first_look.points, scan.first_look.points)
    assert back.first_look.first_look is None


def test_the_look_in_view_sees_an_open_bins_floor_that_the_three_views_miss(scanner_of):
    scanner = scanner_of("trashcan", 0)
    c = scanner.config
    context = scanner.world.diagram.CreateDefaultContext()
    rest = scanner.render(context, scanner.front_view(), np.random.default_rng(0))
    eye, target = scanner.look_in_view(rest.points, rest.X_WC)
    front = np.max(rest.points[:, 0])  # the can faces +x, toward the robot
    assert eye[2] == c.look_in_height and eye[0] == pytest.approx(front + c.look_in_standoff, abs=0.005)
    assert target[2] == pytest.approx(rest.points[:, 2].max() - c.look_in_depth)
    scanner.world.set_open_fractions(context, {"lid_0": 1.0})
    rng = np.random.default_rng(1)
    look = scanner.render(context, scanner.front_view(), rng)
    three = [look] + [scanner.render(context, X, rng) for X in scanner.side_views(look.points, look.X_WC)]
    body = scanner.world.gt.body_index

    def floor_points(view: View) -> int:  # the bin's floor, inside its walls and the liner's
        p = view.clean[view.part_ids == body]
        return int(np.count_nonzero((p[:, 2] < 0.03) & (np.abs(p[:, 1]) < 0.1) & (np.abs(p[:, 0]) < 0.1)))

    assert sum(floor_points(v) for v in three) < 20
    assert floor_points(scanner.render(context, look_at(eye, target), rng)) > 500  # 926
