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
