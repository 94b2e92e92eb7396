"""The policy on hand-made obstacle sets: overhangs, arcs, narrow gaps, getting unstuck."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quorumstereo.obstacles import Obstacle
from quorumstereo.policy import MotionPolicy, PolicyConfig, _arc_points, _arc_safe_speed, decide

CFG = PolicyConfig()  # robot 0.4 m wide, 0.6 m high; rig 0.5 m up: the floor is rig y = -0.5
FLOOR = -CFG.mount_height_m


def slab(i, x0, x1, z0, z1, h0, h1, n=30):
    """An obstacle box in the rig frame, from ``h0`` to ``h1`` above the floor."""
    lo, hi = np.array([x0, FLOOR + h0, z0]), np.array([x1, FLOOR + h1, z1])
    return Obstacle(i, float(z0), (lo + hi) / 2, lo, hi, n)


def edge_points(x0, x1, z, h, n=25):
    """Located points along a horizontal edge ``h`` above the floor (a table top's front edge)."""
    x = np.linspace(x0, x1, n)
    return np.c_[x, np.full(n, FLOOR + h), np.full(n, z)]


def test_low_table_top_blocks_the_corridor_even_without_its_legs():
    # a table 0.45 m high (under the robot's 0.6 m): only its top's front edge is located
    pts = edge_points(-0.6, 0.6, 0.9, 0.43)
    cmd = decide([], points=pts, point_obstacle=np.zeros(len(pts), int))
    assert abs(cmd.heading_rad) > math.radians(20)  # it steers round the table, not under it
    assert cmd.reason.kind in ("avoid", "blocked") and cmd.reason.obstacle_id == 0
    # nearer than the stop distance: it never drives forward under the top
    near = edge_points(-0.6, 0.6, 0.35, 0.43)
    cmd = decide([], points=near, point_obstacle=np.zeros(len(near), int))
    assert cmd.linear_mps <= 0 and cmd.action != "forward"


def test_table_top_box_blocks_when_it_has_no_points_in_the_band():
    # the detector gives the top as an obstacle box (its bbox) inside the band, no points
    top = slab(4, -0.6, 0.6, 0.8, 1.4, 0.40, 0.45)
    cmd = decide([top])
    assert abs(cmd.heading_rad) > math.radians(20) and cmd.reason.obstacle_id == 4
    top_near = slab(4, -0.6, 0.6, 0.3, 0.9, 0.40, 0.45)
    assert decide([top_near]).linear_mps <= 0


def test_high_table_is_gone_round_unless_told_to_drive_under():
    top = slab(0, -0.6, 0.6, 0.9, 1.5, 0.75, 0.8)  # just above the robot (0.6 m)
    legs = [slab(1 + k, x - 0.03, x + 0.03, z - 0.03, z + 0.03, 0.0, 0.75)
            for k, (x, z) in enumerate([(-0.55, 0.95), (0.55, 0.95), (-0.55, 1.45), (0.55, 1.45)])]
    # by default the top blocks the way (its legs may go unseen): round it, not under it
    cmd = decide([top, *legs])
    assert abs(cmd.heading_rad) > math.radians(20) and cmd.reason.obstacle_id == 0
    # the top seen alone, its legs missed: the same
    assert abs(decide([top]).heading_rad) > math.radians(20)
    # with no overhead margin the robot drives under, between the legs
    cmd = decide([top, *legs], config=CFG.replace(overhead_margin_m=0.0))
    assert cmd.heading_rad == 0.0 and cmd.linear_mps > 0 and cmd.action == "forward"


def test_arc_check_slows_a_turn_that_would_graze_an_obstacle():
    pts = np.array([[-0.26, 0.45]])  # ahead on the left, outside the robot's straight path
    v, j = _arc_safe_speed(pts, 0.5, 0.0, CFG)
    assert v == 0.5 and j == -1  # straight on it passes 0.26 m from the centre: clear
    v, j = _arc_safe_speed(pts, 0.5, 0.8, CFG)  # turning left, towards it
    assert v < 0.5 and j == 0
    # whatever speed it keeps, the arc stays clear of the point
    ts = np.linspace(0.1, CFG.arc_horizon_s, 10)
    keep = 0.5 * CFG.robot_width_m + CFG.arc_margin_m
    assert np.hypot(*(_arc_points(v, 0.8, ts) - pts[0]).T).min() >= keep - 1e-3


def test_arc_points_follow_the_unicycle():
    ts = np.array([math.pi / 2])  # a quarter turn to the left at 1 rad/s and 1 m/s
    np.testing.assert_allclose(_arc_points(1.0, 1.0, ts), [[-1.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(_arc_points(1.0, -1.0, ts), [[1.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(_arc_points(0.5, 0.0, np.array([2.0])), [[0.0, 1.0]])


def test_a_point_already_near_does_not_freeze_moving_away():
    beside = np.array([[-0.22, -0.05]])  # on the left side, a little behind the centre
    v, _ = _arc_safe_speed(beside, 0.3, 0.0, CFG)
    assert v == 0.3  # straight on, it only gets farther
    front_left = np.array([[-0.15, 0.2]])  # 0.25 m away, on the path's edge
    v, j = _arc_safe_speed(front_left, 0.3, 0.0, CFG)
    assert v < 0.3 and j == 0


def test_decide_keeps_clear_along_its_arc():
    # goal 40 degrees to the left; a post at the left front, beside the straight corridor
    cmd = decide([], map_xz=np.array([[-0.33, 0.35]]), goal_bearing_rad=math.radians(40))
    if cmd.linear_mps > 0:
        ts = np.linspace(0.1, CFG.arc_horizon_s, 10)
        d = np.hypot(*(_arc_points(cmd.linear_mps, cmd.angular_rps, ts) - [-0.33, 0.35]).T)
        assert d.min() >= 0.5 * CFG.robot_width_m + CFG.arc_margin_m - 1e-3


def test_narrow_gap_is_taken_when_nothing_wider_is_open():
    # two walls leave a 0.52 m gap straight ahead: too narrow for the 0.1 m margin, wide enough
    # for the robot (0.4 m) with the narrow margin (0.05 m)
    left = np.c_[np.linspace(-0.8, -0.26, 30), np.full(30, 0.8)]
    right = np.c_[np.linspace(0.26, 0.8, 30), np.full(30, 0.8)]
    sides = [np.c_[np.full(40, x), np.linspace(-0.6, 0.8, 40)] for x in (-0.8, 0.8)]
    back = np.c_[np.linspace(-0.8, 0.8, 40), np.full(40, -0.6)]
    wall = np.vstack([left, right, *sides, back])
    cmd = decide([], map_xz=wall)
    assert cmd.heading_rad == 0.0 and cmd.linear_mps > 0
    assert "narrow" in cmd.reason.text
    wide_only = decide([], map_xz=wall, config=CFG.replace(narrow_margin_m=CFG.safety_margin_m))
    assert wide_only.reason.kind == "blocked"
    with pytest.raises(ValueError, match="narrow_margin_m"):
        PolicyConfig(narrow_margin_m=0.2)


def test_policy_gets_unstuck_from_a_dead_end():
    # a U-shaped dead end around the robot, open behind it; the goal beyond the bottom of the U
    u = np.vstack([np.c_[np.linspace(-0.5, 0.5, 30), np.full(30, 0.7)],
                   np.c_[np.full(30, -0.5), np.linspace(-0.2, 0.7, 30)],
                   np.c_[np.full(30, 0.5), np.linspace(-0.2, 0.7, 30)]])
    pol = MotionPolicy(CFG)
    cmds = [pol.command([], map_xz=u, t_ns=int(k * 1e9 / 15)) for k in range(60)]
    # it does not push into the bottom of the U, and it turns to leave
    assert all(c.linear_mps <= 0 or abs(c.heading_rad) > math.radians(60) for c in cmds)
    assert any(abs(c.angular_rps) > 0 for c in cmds)


def test_no_progress_for_a_while_starts_an_escape_to_the_more_open_side():
    cfg = CFG.replace(goal_xz_m=(0.0, 3.0))
    T = np.eye(4)  # the robot stays where it is (it is stuck), facing the goal
    wall = np.c_[np.linspace(-1.0, 1.0, 40), np.full(40, 0.7)]  # across the way, a dead end
    left_box = np.c_[np.full(20, -0.8), np.linspace(-0.5, 0.7, 20)]  # the left side is closed
    pol = MotionPolicy(cfg)
    texts = []
    for k in range(0, 12 * 15):
        cmd = pol.command([], map_xz=np.vstack([wall, left_box]), T_world_rig=T, t_ns=int(k * 1e9 / 15))
        texts.append(cmd.reason.text)
    assert not any("escaping" in t for t in texts[:15 * 9])  # not before stuck_time_s
    assert "escaping to the right" in texts[-1]
    assert cmd.heading_rad < -math.radians(60)  # steering well to the right of the goal
    # progress resets the watch: a policy that moves towards the goal never escapes
    pol = MotionPolicy(cfg)
    for k in range(0, 12 * 15):
        Tk = np.eye(4)
        Tk[2, 3] = 0.02 * k
        assert "escaping" not in pol.command([], T_world_rig=Tk, t_ns=int(k * 1e9 / 15)).reason.text
    # disabled
    pol = MotionPolicy(cfg.replace(stuck_time_s=0.0))
    for k in range(0, 12 * 15):
        cmd = pol.command([], map_xz=wall, T_world_rig=T, t_ns=int(k * 1e9 / 15))
    assert "escaping" not in cmd.reason.text


def test_a_route_through_a_narrow_gap_is_followed_though_a_wider_way_is_open():
    # boards ahead leave a 0.56 m gap to the front right (room for the robot with the narrow
    # margin only). The route goes through the gap: the policy takes its
    # bearing with the narrow corridor rather than the open way, which leads elsewhere
    from quorumstereo.policy import _decide_xz

    gx = 0.225  # the gap's centre: 0.56 m between two boards across z = 0.9
    left_box = np.c_[np.linspace(-1.5, gx - 0.28, 40), np.full(40, 0.9)]
    right_box = np.c_[np.linspace(gx + 0.28, 1.5, 30), np.full(30, 0.9)]
    xz = np.vstack([left_box, right_box])
    tag = np.full(xz.shape[0], -2, np.int64)
    cfg = CFG.replace(goal_xz_m=(0.3, 3.0))
    carrot = np.array([gx * 1.2 / 0.9, 1.2])  # the route's next point, through the gap's middle
    bearing = math.atan2(-carrot[0], carrot[1])  # positive left
    free = _decide_xz(xz, tag, cfg.replace(goal_xz_m=None), goal_bearing_rad=bearing)
    # by the bearing alone, the gap is too narrow for the full margin: another heading
    assert abs(free.heading_rad - bearing) > math.radians(5) and "narrow" not in free.reason.text
    cmd = _decide_xz(xz, tag, cfg, T_world_rig=np.eye(4), route=(bearing, None, float(np.hypot(*carrot))))
    assert cmd.heading_rad == pytest.approx(bearing)
    assert "narrow" in cmd.reason.text
    # its corridor (0.25 m half-width) along the route's bearing is free to the route's point
    s = -xz[:, 0] * math.sin(bearing) + xz[:, 1] * math.cos(bearing)
    lat = xz[:, 0] * math.cos(bearing) + xz[:, 1] * math.sin(bearing)
    assert not np.any((np.abs(lat) <= 0.25) & (s > 0) & (s < np.hypot(*carrot)))


def test_progress_along_the_route_counts_though_the_straight_distance_does_not_shrink():
    # a wall across the way: the robot stands still until the route is taken (after
    # plan_when_stuck_s), then moves sideways along it, towards the wall's right end. The straight
    # distance to the goal grows, the route's length shrinks: that is progress, no escape.
    # The route's length (about 4 m) is longer than the straight distance it replaces (3 m): the
    # switch itself is neither progress nor a step back
    cfg = CFG.replace(goal_xz_m=(0.0, 3.0), plan_when_stuck_s=4.0)
    wall = np.c_[np.linspace(-1.6, 0.8, 60), np.full(60, 0.8)]  # its right end is the nearer
    pol = MotionPolicy(cfg)
    texts = []
    x = 0.0
    for k in range(int(15 * (cfg.plan_when_stuck_s + cfg.stuck_time_s + 2))):
        T = np.eye(4)
        T[0, 3] = x
        texts.append(pol.command([], map_xz=wall - [x, 0.0], T_world_rig=T, t_ns=int(k * 1e9 / 15)).reason.text)
        if any("route around" in t for t in texts):
            x += 0.006
    assert any("route around" in t for t in texts)
    assert not any("escaping" in t for t in texts)
    # standing still, it escapes stuck_time_s after the last progress (the route's switch does
    # not restart the clock)
    pol = MotionPolicy(cfg)
    texts = [pol.command([], map_xz=wall, T_world_rig=np.eye(4), t_ns=int(k * 1e9 / 15)).reason.text
             for k in range(int(15 * (cfg.stuck_time_s + 1)))]
    first = next(k for k, t in enumerate(texts) if "escaping" in t)
    assert first <= 15 * cfg.stuck_time_s + 2
