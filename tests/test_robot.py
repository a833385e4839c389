from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.analysis import Simulator

from drake_recon.robot import ARM_JOINTS, FETCH_SDF, RobotConfig
from drake_recon.world import Scenario, build_world
from planning import executive
from planning.control import RobotCommand
from perception.scanning import Scan, Scanner, View, view_error_mm
from drake_recon.interact_job import Action, execute
from drake_recon.metrics import action_accuracy
from planning.executive import NO_BASE_POSE, Executive, _planar, register, register_side_view
from planning.motion_fit import FittedMotion, MovedPart
from planning.scene import PlanningScene
from conftest import scan_with


@pytest.fixture(scope="module")
def robot_world(object_dirs):
    scenario = Scenario(object_dir=str(object_dirs("storage", 1)), robot=RobotConfig(enabled=True))
    scenario.plant.time_step = 2e-3
    return build_world(scenario)


def test_fetch_has_the_published_kinematics():
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(FETCH_SDF))
    plant.Finalize()
    assert plant.num_positions() == 13 and plant.num_actuators() == 13
    j = plant.GetJointByName("shoulder_pan_joint")
    assert j.position_upper_limits()[0] == pytest.approx(1.6056) and j.velocity_upper_limits()[0] == pytest.approx(1.256)
    torso = plant.GetJointByName("torso_lift_joint")
    assert torso.position_upper_limits()[0] == pytest.approx(0.38615)
    efforts = {plant.get_joint_actuator(a).joint().name(): plant.get_joint_actuator(a).effort_limit() for a in plant.GetJointActuatorIndices()}
    assert efforts["shoulder_lift_joint"] == pytest.approx(131.76) and efforts["wrist_roll_joint"] == pytest.approx(7.36)
    plant.GetFrameByName("head_camera")  # the RGB-D camera rides on the head


def test_controller_holds_the_robot_against_gravity(robot_world):
    context = robot_world.new_context()
    n = robot_world.plant.num_positions(robot_world.robot)
    q0 = robot_world.diagram.GetOutputPort("robot_state").Eval(context)[:n].copy()
    robot_world.diagram.GetInputPort("robot_command").FixValue(context, RobotCommand(q0, np.zeros(n)))
    Simulator(robot_world.diagram, context).AdvanceTo(1.0)
    q1 = robot_world.diagram.GetOutputPort("robot_state").Eval(context)[:n]
    assert np.max(np.abs(q1 - q0)) < 2e-3
    assert not robot_world.suction.is_attached(context)  # constraints start active: the world switches the cup off


def test_controller_settles_the_roll_joints_of_a_straight_elbow(robot_world):
    # With the elbow straight, the upper-arm and forearm rolls turn nearly the same bodies about one axis:
    # damping held over a 2 ms step rang on that light mode (the joints spun at 12 rad/s and stayed put).
    context = robot_world.new_context()
    plant, robot = robot_world.plant, robot_world.robot
    plant_context = plant.GetMyContextFromRoot(context)
    first = min(plant.get_joint(j).position_start() for j in plant.GetJointIndices(robot) if plant.get_joint(j).num_positions())
    arm = [plant.GetJointByName(j, robot).position_start() - first for j in ARM_JOINTS]
    q = plant.GetPositions(plant_context, robot)
    q[arm] = [1.3, 0.0, -0.96, 0.07, 1.16, 1.5, -1.32]  # the pose microwave seed 0's arm stalled in
    plant.SetPositions(plant_context, robot, q)
    goal = q.copy()
    goal[arm] = [1.3, 0.0, -0.62, 0.07, 2.34, 1.5, -1.36]
    robot_world.diagram.GetInputPort("robot_command").FixValue(context, RobotCommand(goal, np.zeros(len(q))))
    Simulator(robot_world.diagram, context).AdvanceTo(2.0)
    assert np.max(np.abs(plant.GetPositions(plant_context, robot)[arm] - goal[arm])) < 0.02


def test_the_cup_seals_only_on_a_surface_in_front_of_it(robot_world):
    context = robot_world.new_context()
    query = robot_world.diagram.GetOutputPort("query_object").Eval(context)
    assert robot_world.suction.try_attach(context, query, robot_world.object_bodies) is None  # tucked arm, far from the cabinet
    assert robot_world.suction.holding_force(context) == 0.0


def test_ik_reaches_the_front_and_toppra_respects_speed_limits(robot_world):
    scene = PlanningScene(robot_world)
    context = robot_world.new_context()
    n = scene.n
    q0 = robot_world.diagram.GetOutputPort("robot_state").Eval(context)[:n].copy()
    scene.sync(robot_world.joint_positions(context), q0)
    front = np.asarray(robot_world.gt.bounds_world)[1][0]
    target = np.array([front + 0.06, 0.0, 0.6])
    q = scene.solve_ik(target, np.array([-1.0, 0, 0]), q0, base_box=((front + 0.5, front + 1.2), (-0.4, 0.4), (np.pi - 0.6, np.pi + 0.6)))
    assert q is not None
    p, axis = scene.cup_pose(q)
    assert np.linalg.norm(p - target) < 0.008 and axis @ [-1.0, 0, 0] > np.cos(np.deg2rad(5))
    assert not scene.in_collision(q)
    path = scene.plan_path(q0, q)
    v = np.array([path.at(t)[1] for t in np.linspace(0, path.duration, 200)])
    assert np.all(np.abs(v) <= scene.v_max * 1.02 + 1e-6)
    np.testing.assert_allclose(path.at(path.duration)[0], q, atol=1e-6)


def test_a_candidate_no_base_pose_reaches_is_skipped_and_no_action(robot_world):
    # Four of oven seed 5's seven candidates (three of them 6-8 cm off the floor) had no base pose reaching them:
    # counted as actions though the robot never moved for them, they made its A_action 1/7 instead of 1/3.
    exe = Executive(robot_world, PlanningScene(robot_world), Scanner(robot_world), np.random.default_rng(0))
    base = exe.q()[exe.base].copy()
    above = robot_world.X_WO[:3, 3] + np.array([0.0, 0.0, 2.5])  # far over the cabinet, out of the arm's reach
    o = execute(exe, robot_world, Action(above, np.array([1.0, 0.0, 0.0]), 0.5), None, lambda *_: None, "test")
    assert o.entry["result"] == f"unreachable: {NO_BASE_POSE}" and o.entry["executed"] is False
    assert np.allclose(exe.q()[exe.base], base, atol=1e-3)
    assert action_accuracy(1, [{"executed": True}, o.entry]) == (1.0, 1)


def test_a_base_from_which_the_arm_just_reaches_the_pre_contact_pose_cannot_press(robot_world):
    # Refrigerator seed 5: a base chosen so the arm could follow a 0.3 m pull left the press stalled on a
    # straight elbow 1.1 cm short of the door, and the cup never sealed.
    exe = Executive(robot_world, PlanningScene(robot_world), Scanner(robot_world), np.random.default_rng(0))
    front = np.asarray(robot_world.gt.bounds_world)[1][0]
    point, d = np.array([front, 0.0, 0.6]), np.array([1.0, 0.0, 0.0])
    pre = point + exe.config.approach_offset * d

    def reach_from(distance):
        q = exe.q()
        q[exe.base] = [front + distance, 0.0, np.pi]
        return exe.scene.solve_ik(pre, -d, q, fix_base=True)

    near, far = 0.6, 1.6
    assert reach_from(near) is not None and reach_from(far) is None
    for _ in range(10):  # the farthest base the pre-contact pose is reached from, to 1 mm
        mid = (near + far) / 2
        near, far = (mid, far) if reach_from(mid) is not None else (near, mid)
    assert not exe.can_press(reach_from(near), point, d)
    assert exe.can_press(reach_from(near - 0.1), point, d)


def test_the_gripper_needs_room_at_a_face_under_an_overhang(object_dirs, scanner_of):
    # Table seed 2 (oracle): the cup sealed 1.5 cm under the top's 5.5 cm overhang pulled the drawer out, and
    # pushing it back the gripper caught the top's edge with the drawer 5.6 cm open. The press reached it.
    scan, _ = scan_with(scanner_of("table", 2, noise=False), {})
    front = scan.points[(scan.part_ids == scan.part_names.index("drawer_0")) & (scan.normals[:, 0] > 0.9)]
    face_x, (bottom, top), d = float(np.median(front[:, 0])), np.percentile(front[:, 2], [1, 99]), np.array([1.0, 0.0, 0.0])
    world = build_world(Scenario(object_dir=str(object_dirs("table", 2)), robot=RobotConfig(enabled=True)))
    exe = Executive(world, PlanningScene(world), Scanner(world), np.random.default_rng(0))
    scene, q = exe.scene, exe.q()
    q[exe.base] = [scan.points[:, 0].max() + 0.7, 0.3, np.pi]  # 0.7 m in front of the table, facing it
    high, low = np.array([face_x, 0.3, top - 0.01]), np.array([face_x, 0.3, (bottom + top) / 2])  # 0.684 and 0.630 m up
    assert scene.reaches_press(q, high, d, 0.01) and scene.reaches_press(q, low, d, 0.01)
    assert not scene.clears_contact(q, high, d) and scene.clears_contact(q, low, d)


def test_registration_recovers_a_planar_pose_error(scanner_of):
    scan, _ = scan_with(scanner_of("refrigerator", 1), {})
    truth = _planar(np.array([0.03, -0.02, np.deg2rad(1.5)]))
    moved = scan.points @ truth[:3, :3].T + truth[:3, 3]
    T = register(moved, scan.points)
    back = T @ truth
    assert np.linalg.norm(back[:2, 3]) < 0.004 and abs(np.arctan2(back[1, 0], back[0, 0])) < np.deg2rad(0.3)


def test_thinned_coarse_stages_end_where_full_density_does(scanner_of, monkeypatch):
    scan, _ = scan_with(scanner_of("refrigerator", 1), {})
    truth = _planar(np.array([0.03, -0.02, np.deg2rad(1.5)]))
    moved = scan.points @ truth[:3, :3].T + truth[:3, 3]
    assert executive.COARSE_STRIDE > 1
    thinned = register(moved, scan.points)
    monkeypatch.setattr(executive, "COARSE_STRIDE", 1)
    full = register(moved, scan.points)
    apart = thinned @ np.linalg.inv(full)
    assert np.linalg.norm(apart[:2, 3]) < 0.001 and abs(np.arctan2(apart[1, 0], apart[0, 0])) < np.deg2rad(0.05)


def test_localisation_on_a_flat_front_stays_where_odometry_put_it():
    # A close head view of a cabinet's front and the C0 it localised on (storage seed 5, nested; mm): without the
    # odometry prior the base slid 13 cm along the front (19 at full density, 7-17 in the run).
    f = np.load(Path(__file__).parent / "fixtures" / "flat_front_localisation.npz")
    view, c0 = f["view_mm"] / 1000.0, f["c0_mm"] / 1000.0
    robot = RobotConfig()
    sigma = np.array([robot.localisation_sigma_xy, robot.localisation_sigma_xy, np.deg2rad(robot.localisation_sigma_yaw_deg)])
    T = register(view, c0, prior_sigma=sigma, pivot=f["base"])
    error = f["E"] @ np.linalg.inv(T)  # the base's true pose error after the correction
    assert np.linalg.norm(error[:2, 3]) < 0.02 and abs(np.arctan2(error[1, 0], error[0, 0])) < np.deg2rad(0.5)


def test_a_base_left_out_of_reach_drives_again_up_to_reach_drives():
    class Robot:  # reach_action's planner and arm, stubbed: the base lands out of reach until drive ``lands``
        def __init__(self, lands):
            self.lands, self.drives = lands, 0

        def place_and_reach(self, *_):
            self.drives += 1
            return np.zeros(3)

        def reach_from(self, *_):
            return None if self.drives >= self.lands else executive.OUT_OF_REACH

    c0 = SimpleNamespace(points=np.zeros((2, 3)))  # all reach_action reads of C0: its centre
    for lands in (1, 3, executive.REACH_DRIVES):
        robot = Robot(lands)
        assert Executive.reach_action(robot, np.zeros(3), np.array([1.0, 0, 0]), [], c0) is None and robot.drives == lands
    robot = Robot(executive.REACH_DRIVES + 1)
    assert Executive.reach_action(robot, np.zeros(3), np.array([1.0, 0, 0]), [], c0) == executive.OUT_OF_REACH
    assert robot.drives == executive.REACH_DRIVES


def test_a_side_view_that_starts_far_off_is_registered_from_farther():
    # Storage seed 12's first C0 side view (noise seed 0) and the front view, thinned to 3 cm (mm): the drive left it
    # 18 cm off, where ICP's 6 cm pairs slid off and gave up, and C0 kept it there (184 mm off in the run, 2.3 now).
    f = np.load(Path(__file__).parent / "fixtures" / "far_side_view.npz")
    source, clean, target = (f[k] / 1000.0 for k in ("source_mm", "clean_mm", "target_mm"))

    def off_mm(T):
        return np.linalg.norm(source @ T[:3, :3].T + T[:3, 3] - clean, axis=1).mean() * 1000

    assert off_mm(register(source, target)) > 100
    T = register_side_view(source, target)
    assert off_mm(T) < 20
    # A view that starts near: the first registration stands.
    near = source @ T[:3, :3].T + T[:3, 3]
    assert np.array_equal(register_side_view(near, target), register(near, target))


def test_registration_refuses_a_pose_jump_odometry_cannot_make(scanner_of):
    scan, _ = scan_with(scanner_of("refrigerator", 1), {})
    turned = _planar(np.array([0.0, 0.0, np.deg2rad(25.0)]))
    T = register(scan.points @ turned[:3, :3].T, scan.points, max_distance=0.6)  # wide enough to find the turn
    assert np.allclose(T, np.eye(4))


def test_the_planner_closes_a_part_it_is_no_longer_told_is_open(robot_world):
    scene = PlanningScene(robot_world)
    q0 = robot_world.diagram.GetOutputPort("robot_state").Eval(robot_world.new_context())[:scene.n].copy()
    door = robot_world.gt.moving_parts[0]
    joint = scene.plant.GetJointByName(door.joint.name, scene.object_instance)
    scene.sync({door.name: door.joint.lower + 1.0}, q0)
    assert joint.GetOnePosition(scene.plant_context) == pytest.approx(door.joint.lower + 1.0)
    scene.sync({}, q0)  # the robot pushed it shut: the planner's belief goes with it
    assert joint.GetOnePosition(scene.plant_context) == pytest.approx(door.joint.lower)


@pytest.mark.parametrize("seed, limits_mm", [(5, (12.0, 12.0, 12.0)), (0, (10.0, 10.0, 12.0))])
def test_the_views_of_an_opened_fridge_do_not_slide_along_its_side_walls(object_dirs, seed, limits_mm):
    # Refrigerators seed 5 and 0, their doors opened (noise seeds 5 and 0): the opened state's three head views,
    # thinned as the registration thins them, and 2,000 of each view's points with where they truly lie (mm).
    # With the door and the interior left out, C0 shares little but side walls with them.
    # Seed 5: without the odometry prior the first two views slid along them from 20 and 25 mm off to 157 and 155
    # in the run, and to 30 and 27 here (the points rounded to mm); with it they end 12 and 10 (10 and 8 with hold_weak).
    # Seed 0: the third view sees the hinge-side wall, which leaves its depth free; registered on its own it slid
    # from 98 mm off (after the side-to-first step) to 85; held along that direction (hold_weak) it ends 25.
    # With the door C0 saw carried by M into the reference (``MovedPart.carried``), whose free edge faces the depth
    # the walls leave free, weighed a quarter: seed 5 10.1 / 7.4 / 12.7 -> 8.3 / 4.8 / 11.0, seed 0 4.8 / 5.1 / 24.1 ->
    # 2.8 / 3.9 / 9.0.
    f = np.load(Path(__file__).parent / "fixtures" / f"opened_fridge{seed}_views.npz")
    world = build_world(Scenario(object_dir=str(object_dirs("refrigerator", seed)), robot=RobotConfig(enabled=True)))
    exe = Executive(world, PlanningScene(world), Scanner(world), np.random.default_rng(0))
    mm = lambda key: f[key].astype(float) / 1000.0
    c0 = Scan(mm("c0_points_mm"), f["c0_normals"].astype(float), np.zeros(len(f["c0_normals"]), np.int16),
              np.zeros(len(f["c0_normals"]), bool), f["c0_camera_poses"], np.eye(4), ["body"], {})
    fit = FittedMotion(str(f["fit_type"]), f["fit_origin"], f["fit_direction"], float(f["fit_range"]), 0.0, np.inf)
    views = [View(mm(f"view{k}_mm"), mm(f"view{k}_mm"), np.zeros(len(f[f"view{k}_mm"]), int), X) for k, X in enumerate(f["X_WC"])]
    placed = exe.registered_to(c0, MovedPart(fit, f["contact"]), views)
    for k, (view, done, limit) in enumerate(zip(views, placed, limits_mm)):
        T = done.X_WC @ np.linalg.inv(view.X_WC)
        check = View(mm(f"check{k}_clean_mm"), mm(f"check{k}_points_mm") @ T[:3, :3].T + T[:3, 3], np.zeros(0, int), done.X_WC)
        assert view_error_mm(check) < limit


def test_the_robots_near_front_view_is_localised_on_its_first_look(object_dirs):
    # Driven to the near front view, the robot sees through the odometry's drift: before it localised on the
    # first look (taken where it started, its pose known), a microwave's C0 stood 23 to 35 mm off (view_errors_mm).
    scenario = Scenario(object_dir=str(object_dirs("microwave", 0)), robot=RobotConfig(enabled=True))
    scenario.scan.near_front_view = True
    world = build_world(scenario)
    exe = Executive(world, PlanningScene(world), Scanner(world), np.random.default_rng(0))
    start = exe.capture().X_WC[:3, 3]
    scan = exe.scan_object()
    assert np.linalg.norm(scan.camera_poses[0][:2, 3] - start[:2]) > 1.0
    assert scan.view_errors_mm.max() < 8.0
    # The interaction network's scan is the first look, taken where the robot started, with the same side views.
    assert np.linalg.norm(scan.for_interaction.camera_poses[0][:3, 3] - start) < 0.1  # the head turned toward the object
    np.testing.assert_allclose(scan.for_interaction.camera_poses[1:], scan.camera_poses[1:])


def test_a_lid_the_one_edge_from_the_folded_arm_clips_is_reached_down_its_approach_axis(object_dirs, monkeypatch):
    # Trash can seed 0 (the oracle's first pull): from the folded arm, the one joint-space edge to the
    # pre-contact pose over the lid swung the gripper 1.6 mm into it, and the pull failed (the network loop then ended).
    world = build_world(Scenario(object_dir=str(object_dirs("trashcan", 0)), robot=RobotConfig(enabled=True)))
    exe = Executive(world, PlanningScene(world), Scanner(world), np.random.default_rng(0))
    point, approach = np.array([0.162, 0.013, 0.602]), np.array([-0.0623, -0.1153, 0.9914])
    q_pre = np.array([0.7457, 0.563, 3.9135, 0.1925, -0.0, 0.4204, -0.0003, 0.1026, -0.0184, -0.1634, -0.0209, 1.6872, 0.0])
    came_in, come_in_along = [], Executive.come_in_along
    monkeypatch.setattr(Executive, "come_in_along", lambda self, *a: came_in.append(come_in_along(self, *a)) or came_in[-1])
    assert exe.reach_from(q_pre, point, approach, None) is None
    assert came_in == [True]  # the one edge collided, and the steps down the axis got there
    pre = point + exe.config.approach_offset * approach / np.linalg.norm(approach)
    assert np.linalg.norm(exe.cup()[0] - pre) < 0.02


def test_a_scan_says_which_viewpoints_the_robot_could_not_reach(object_dirs, monkeypatch):
    # Every drive to a viewpoint refused: the scan is the first look alone, and it names the two side views it lacks.
    world = build_world(Scenario(object_dir=str(object_dirs("trashcan", 0)), robot=RobotConfig(enabled=True)))
    exe = Executive(world, PlanningScene(world), Scanner(world), np.random.default_rng(0))
    monkeypatch.setattr(Executive, "drive_to_view", lambda self, eye, target: False)
    c0 = exe.scan_object()
    assert c0.missed_views == ["side view 1", "side view 2"]
    assert c0.missed_note("C0") == "no collision-free way to side view 1 or side view 2: C0 from the views the robot could take"
    assert len(c0.camera_poses) == 1


def test_an_open_lid_is_also_scanned_from_above_into_its_bin(object_dirs):
    # Trash can seed 0, its lid opened 90 % in the simulation as the robot stands where it scanned C0: the
    # rescan takes the look-in view once the head has tilted down to it (taken after the level views' 0.6 s,
    # it looked 24 degrees down and saw none of the bin's floor), and places it onto C0 and the other views.
    world = build_world(Scenario(object_dir=str(object_dirs("trashcan", 0)), robot=RobotConfig(enabled=True)))
    exe = Executive(world, PlanningScene(world), Scanner(world), np.random.default_rng(0))
    c0 = exe.scan_object()
    lid = world.gt.part("lid_0").joint
    world.set_open_fractions(exe.context, {"lid_0": 0.9})
    fit = FittedMotion("revolute", np.asarray(lid.origin_world), np.asarray(lid.direction_world), 0.9 * (lid.upper - lid.lower), 0.0, 0.3)
    contact = np.array([c0.points[:, 0].max(), 0.0, c0.points[:, 2].max()])
    c1 = exe.rescan_object(c0, MovedPart(fit, contact), look_in=True)
    assert len(c1.camera_poses) == 4 and c1.missed_views == []
    assert -c1.camera_poses[3][2, 2] > np.sin(np.deg2rad(50.0))  # its optical axis, 60 degrees down
    assert c1.view_errors_mm.max() < 5.0
    body = c1.part_names.index(world.gt.parts[world.gt.body_index].name)
    p = c1.points[c1.part_ids == body]
    assert np.count_nonzero((p[:, 2] < 0.03) & (np.abs(p[:, :2]).max(1) < 0.1)) > 10  # the bin's floor: 18 of C1's 8,192 points
