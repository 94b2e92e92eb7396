"""The arc controller (``PolicyConfig(controller="arcs")``): sampled arcs scored by the route."""

import math

import numpy as np
import pytest

from quorumstereo.policy import CONTROLLERS, MotionPolicy, PolicyConfig, _arc_points
from quorumstereo.simulate import robot_pose_matrix


def _line(a, b, step=0.03):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(2, int(math.ceil(np.hypot(*(b - a)) / step)) + 1)
    return a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)


def _arcs(**kw):
    return MotionPolicy(PolicyConfig(controller="arcs", **kw))


def test_controller_is_validated():
    assert CONTROLLERS == ("headings", "arcs") and PolicyConfig().controller == "headings"
    with pytest.raises(ValueError, match="controller must be one of headings, arcs"):
        PolicyConfig(controller="dwa")


def test_open_floor_drives_straight_at_the_goal_at_full_speed():
    pol = _arcs(goal_xz_m=(0.0, 4.0))
    cmd = pol.command(map_xz=np.zeros((0, 2)), T_world_rig=np.eye(4), t_ns=0)
    assert cmd.linear_mps == pytest.approx(PolicyConfig().max_linear_mps)
    assert abs(cmd.angular_rps) < 1e-9 and cmd.action == "forward" and cmd.reason.kind == "clear"
    assert "arc 0.50 m/s" in cmd.reason.text


def test_a_wall_with_a_gap_off_to_the_side_turns_it_towards_the_gap():
    # a wall across the way 1.0 m ahead, its only gap 1.3 m to the right (x > 0 is the right)
    wall = np.vstack([_line((-4.0, 1.0), (1.0, 1.0)), _line((1.7, 1.0), (4.0, 1.0))])
    cmd = _arcs(goal_xz_m=(0.0, 4.0)).command(map_xz=wall, T_world_rig=np.eye(4), t_ns=0)
    assert cmd.angular_rps < 0  # to the right
    assert cmd.reason.route is not None and "route around" in cmd.reason.route
    assert cmd.reason.source == "map" and cmd.heading_rad < -math.radians(20)


def test_facing_a_wall_it_turns_in_place_towards_the_way_round():
    # the robot 0.35 m before a wall that ends 0.8 m to its left; the goal beyond the wall
    wall = _line((-0.8, 0.35), (4.0, 0.35))
    cmd = _arcs(goal_xz_m=(0.0, 3.0)).command(map_xz=wall, T_world_rig=np.eye(4), t_ns=0)
    assert cmd.linear_mps == 0.0 and cmd.angular_rps > 0 and cmd.action == "turn_left"
    assert cmd.reason.kind == "stop" and "in place" in cmd.reason.text


@pytest.mark.parametrize("seed", range(12))
def test_the_chosen_arc_keeps_clear_of_every_known_point(seed):
    rng = np.random.default_rng(seed)
    cfg = PolicyConfig(controller="arcs", goal_xz_m=(float(rng.uniform(-2, 2)), float(rng.uniform(2, 4))))
    pts = np.c_[rng.uniform(-1.5, 1.5, 60), rng.uniform(0.3, 2.5, 60)]
    pts = pts[np.hypot(pts[:, 0], pts[:, 1]) > 0.5 * cfg.robot_width_m + cfg.arc_margin_m + 0.02]
    cmd = MotionPolicy(cfg).command(map_xz=pts, T_world_rig=np.eye(4), t_ns=0)
    keep = 0.5 * cfg.robot_width_m + cfg.arc_margin_m
    ts = np.linspace(cfg.arc_horizon_s / 10, cfg.arc_horizon_s, 10)
    arc = _arc_points(cmd.linear_mps, cmd.angular_rps, ts)
    d = np.hypot(arc[:, None, 0] - pts[None, :, 0], arc[:, None, 1] - pts[None, :, 1])
    assert cmd.linear_mps >= 0 and d.min() >= keep - 1e-3


def test_drives_to_the_goal_round_a_box_in_a_simple_loop():
    # a unicycle driven by the controller's commands reaches a goal behind a box it knows of
    box = np.vstack([_line((-0.5, 1.5), (0.5, 1.5)), _line((-0.5, 1.9), (0.5, 1.9)),
                     _line((-0.5, 1.5), (-0.5, 1.9)), _line((0.5, 1.5), (0.5, 1.9))])
    goal = (0.0, 3.2)
    pol = _arcs(goal_xz_m=goal)
    x, z, yaw, dt = 0.0, 0.0, 0.0, 1.0 / 15.0
    keep = 0.5 * pol.config.robot_width_m
    for step in range(600):
        T = robot_pose_matrix(x, z, yaw)
        R = T[[0, 2]][:, [0, 2]]
        rel = (box - np.array([x, z])) @ R  # world to rig (x, z)
        cmd = pol.command(map_xz=rel, T_world_rig=T, t_ns=int(step * dt * 1e9))
        if cmd.reason.kind == "goal_reached":
            break
        assert np.hypot(box[:, 0] - x, box[:, 1] - z).min() > keep
        yaw += cmd.angular_rps * dt
        x -= math.sin(yaw) * cmd.linear_mps * dt
        z += math.cos(yaw) * cmd.linear_mps * dt
    assert math.hypot(x - goal[0], z - goal[1]) <= pol.config.goal_tolerance_m + 1e-9
    assert step < 300  # about 4 m at up to 0.5 m/s, with the turns


def test_standing_in_the_routes_clearance_it_still_moves_away_and_on():
    # a wall 0.22 m to the left, nearer than the route's clearance: the route's cost to go is carried
    # into that zone (policy._arc_field), so the robot moves off to the right and on, not waits
    wall = _line((-0.22, -1.0), (-0.22, 4.0))
    pol = _arcs(goal_xz_m=(0.0, 3.0))
    cmd = pol.command(map_xz=wall, T_world_rig=np.eye(4), t_ns=0)
    assert pol.plan.found and cmd.angular_rps < 0 and "waiting" not in cmd.reason.text
    from quorumstereo.policy import _arc_field

    field = _arc_field(pol.plan)
    assert np.isfinite(field).sum() > np.isfinite(pol.plan._field).sum()
    assert np.all(field[np.isfinite(pol.plan._field)] <= pol.plan._field[np.isfinite(pol.plan._field)] * pol.plan._cell + 1e-4)


# ---------------------------------------------------------------- looking first (look_first)
def test_seen_ground_is_the_view_of_both_cameras_up_to_what_hides_it():
    from quorumstereo.policy import SeenGround

    cfg = PolicyConfig(view_half_angle_deg=30.0, view_baseline_m=0.28, view_range_m=(0.3, 2.0), start_free_m=0.3)
    g = SeenGround(cfg)
    wall = np.c_[np.linspace(-0.1, 0.1, 9), np.full(9, 1.0)]  # a short wall 1 m ahead, straight on
    g.observe(np.eye(4), wall)
    q = np.array([
        [0.0, 0.8],    # in front of the wall: seen
        [0.0, 1.5],    # behind it: hidden
        [0.6, 1.5],    # in view beside it
        [0.0, 2.3],    # too far
        [0.5, 1.0],    # outside the left camera's view (x + b/2 > z tan 30)
        [0.4, 1.0],    # inside both
        [0.25, 0.0],   # beside the robot, outside the view, but in the start disc
        [0.0, -0.6],   # behind the robot
    ])
    assert g.seen_at(q).tolist() == [True, False, True, False, False, True, True, False]
    assert g.seen_at(np.array([[100.0, 100.0]])).tolist() == [False]  # off the grid


def test_seen_ground_keeps_what_it_saw_when_the_grid_follows_the_robot():
    from quorumstereo.policy import SeenGround

    g = SeenGround(PolicyConfig(), size_m=6.0)  # the robot is kept within its middle half
    g.observe(np.eye(4), np.zeros((0, 2)))
    assert g.seen_at(np.array([[0.0, 1.0]])).all()
    for z in np.arange(0.2, 3.01, 0.2):  # drives 3 m on: the grid moves with it
        g.observe(robot_pose_matrix(0.0, float(z), 0.0), np.zeros((0, 2)))
    assert g.seen_at(np.array([[0.0, 1.6], [0.0, 4.4]])).all()
    assert not g.seen_at(np.array([[0.0, -3.0], [1.4, 3.0]])).any()  # off the grid now; never in view


def _probes_seen(pol, cmd, T):
    """Whether the footprint along the arc of ``cmd`` (as _arc_decide probes it) stays on seen ground."""
    from quorumstereo.policy import _footprint_probes

    cfg = pol.config
    ts = np.linspace(cfg.arc_horizon_s / 10, cfg.arc_horizon_s, 10)
    q = _footprint_probes(cmd.linear_mps, cmd.angular_rps, ts, 0.5 * cfg.robot_width_m)
    world = T[[0, 2], 3][None, :] + q[:, 0:1] * T[[0, 2], 0][None, :] + q[:, 1:2] * T[[0, 2], 2][None, :]
    return bool(pol.seen.seen_at(world).all())


def test_footprint_probes_lie_on_the_footprint_circle_along_the_arc():
    from quorumstereo.policy import _footprint_probes

    ts = np.linspace(0.1, 1.0, 10)
    for v, w in ((0.5, 0.0), (0.25, 1.5), (0.25, -0.75)):
        q = _footprint_probes(v, w, ts, 0.2).reshape(10, 5, 2)
        C = _arc_points(v, w, ts)
        assert np.allclose(np.hypot(*(q - C[:, None, :]).transpose(2, 0, 1)), 0.2)
        ahead = q[:, 2] - C  # the middle probe points along the heading w t (left of +z is -x)
        assert np.allclose(ahead, 0.2 * np.c_[-np.sin(w * ts), np.cos(w * ts)])


def test_look_first_keeps_the_robot_on_ground_it_has_seen():
    # it has driven 0.5 m straight on (north); the goal now lies 3 m to its right (east): ground
    # beside it that was never in view
    def drive(**kw):
        pol = _arcs(goal_xz_m=(3.0, 0.5), **kw)
        for k, z in enumerate(np.arange(0.0, 0.51, 0.1)):
            T = robot_pose_matrix(0.0, float(z), 0.0)
            cmd = pol.command(map_xz=np.zeros((0, 2)), T_world_rig=T, t_ns=k * 100_000_000)
        return pol, cmd, T

    pol, cmd, T = drive(look_first=True)
    assert _probes_seen(pol, cmd, T)
    assert cmd.angular_rps < 0  # towards the goal, on the right
    blind, bcmd, _ = drive(look_first=False)
    assert blind.seen is None and bcmd.linear_mps > 0 and bcmd.angular_rps < 0
    # turned to face the goal on the spot: whatever it does, it moves only over seen ground
    T = robot_pose_matrix(0.0, 0.5, -math.pi / 2)
    for k in range(3):
        cmd = pol.command(map_xz=np.zeros((0, 2)), T_world_rig=T, t_ns=(20 + k) * 100_000_000)
        assert cmd.linear_mps == 0.0 or _probes_seen(pol, cmd, T)
    # looked at from 0.7 m further back along the way, it goes straight on
    pol.command(map_xz=np.zeros((0, 2)), T_world_rig=robot_pose_matrix(-0.7, 0.5, -math.pi / 2), t_ns=3_000_000_000)
    cmd = pol.command(map_xz=np.zeros((0, 2)), T_world_rig=T, t_ns=3_100_000_000)
    assert cmd.linear_mps > 0 and _probes_seen(pol, cmd, T)


def test_look_first_turns_in_place_to_look_and_says_so():
    # (and never waits: waiting shows nothing new)
    # nothing seen beyond a small start disc, and the view starts 0.15 m out: the goal to the right
    pol = _arcs(goal_xz_m=(3.0, 0.0), look_first=True, start_free_m=0.3, view_range_m=(0.15, 2.0))
    cmd = pol.command(map_xz=np.zeros((0, 2)), T_world_rig=np.eye(4), t_ns=0)
    assert cmd.linear_mps == 0.0 and cmd.angular_rps < 0 and cmd.action == "turn_right"
    assert "would leave the ground seen: looking first" in cmd.reason.text


@pytest.mark.parametrize("kw, match", [
    ({"view_range_m": (2.0, 1.0)}, "near < far"),
    ({"view_range_m": 2.0}, r"\(near, far\)"),
    ({"view_half_angle_deg": 95.0}, r"in \(0, 90\)"),
    ({"look_first": "yes"}, "True or False"),
])
def test_look_first_options_are_checked(kw, match):
    with pytest.raises(ValueError, match=match):
        PolicyConfig(**kw)


# ------------------------------------------------- the planner's cost of unseen ground
def _crossing_x(path_xz, z):
    return float(path_xz[int(np.argmin(np.abs(path_xz[:, 1] - z))), 0])


@pytest.mark.parametrize("controller", ["headings", "arcs"])
def test_plan_unseen_cost_routes_through_ground_seen(controller):
    # a wall across z = 1.5 with a 0.7 m gap straight ahead (in view) that ends at x = 1.2 (the
    # open end lies outside the view); the goal beyond the wall, to the right: round the open
    # end is shorter, through the gap is over ground the cameras have looked at
    wall = np.vstack([_line((-3.0, 1.5), (-0.35, 1.5)), _line((0.35, 1.5), (1.2, 1.5))])

    def route(**kw):
        pol = MotionPolicy(PolicyConfig(controller=controller, goal_xz_m=(1.8, 3.0), plan_when_stuck_s=0.0, **kw))
        pol.command(map_xz=wall, T_world_rig=np.eye(4), t_ns=0)
        return pol

    plain = route()
    assert plain.seen is None and plain.plan.found
    assert _crossing_x(plain.plan.path_xz, 1.5) > 1.2
    pol = route(plan_unseen_cost=3.0)
    assert pol.seen is not None and pol.plan.found
    assert abs(_crossing_x(pol.plan.path_xz, 1.5)) < 0.35
    assert pol.seen.seen_at(np.array([[0.0, 1.5], [1.6, 1.5]])).tolist() == [True, False]


def test_plan_unseen_cost_is_checked():
    assert PolicyConfig().plan_unseen_cost == 1.0
    with pytest.raises(ValueError, match="plan_unseen_cost must be at least 1"):
        PolicyConfig(plan_unseen_cost=0.5)
