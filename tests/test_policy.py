import json
import math

import numpy as np
import pytest

from quorumstereo.obstacles import Obstacle
from quorumstereo.policy import (ACTIONS, REASONS, MotionPolicy, PolicyConfig, decide, goal_bearing,
                                 obstacle_points_xz, safety_status)


def box(i, x0, x1, z0, z1, y0=-0.5, y1=0.3, n=20):
    """An obstacle in the rig frame (the floor is y = -0.5 for the default mount height)."""
    lo, hi = np.array([x0, y0, z0], float), np.array([x1, y1, z1], float)
    return Obstacle(i, float(z0), (lo + hi) / 2, lo, hi, n)


def test_wall_ahead_stops_it():
    cmd = decide([box(0, -2.0, 2.0, 0.35, 0.45)])
    assert cmd.linear_mps <= 0.0
    assert cmd.action in ("stop", "turn_left", "turn_right", "back_off")
    assert cmd.reason.kind == "stop" and cmd.reason.obstacle_id == 0 and cmd.reason.source == "obstacle"
    assert "obstacle 0" in cmd.reason.text
    assert not cmd.safety.go and cmd.safety.danger


def test_obstacle_on_the_left_turns_it_right():
    cmd = decide([box(0, -0.6, 0.05, 0.8, 1.0)])
    assert cmd.angular_rps < 0 and cmd.heading_rad < 0  # right is negative (counter-clockwise positive)
    assert cmd.action == "turn_right" or (cmd.action == "forward" and cmd.angular_rps < 0)
    assert cmd.reason.kind == "avoid" and cmd.reason.obstacle_id == 0
    lo, hi = cmd.reason.gap_rad
    assert lo <= cmd.heading_rad <= hi
    assert cmd.linear_mps >= 0  # it turns in place beyond 25 degrees, drives while turning below


def test_obstacle_on_the_right_turns_it_left():
    cmd = decide([box(0, -0.05, 0.6, 0.8, 1.0)])
    assert cmd.angular_rps > 0 and cmd.heading_rad > 0


def test_clear_corridor_keeps_it_straight():
    obs = [box(0, -1.5, -0.65, 0.6, 1.2), box(1, 0.65, 1.5, 0.6, 1.5)]
    cmd = decide(obs)
    assert cmd.angular_rps == 0.0 and cmd.heading_rad == 0.0
    assert cmd.action == "forward" and cmd.linear_mps == pytest.approx(PolicyConfig().max_linear_mps)
    assert cmd.reason.kind == "clear" and cmd.safety.go
    assert decide([]).reason.kind == "clear"


def test_obstacles_near_the_path_slow_it_smoothly():
    cfg = PolicyConfig()
    # beside the corridor: the nearer, the slower, never stopped
    speeds = [decide([box(0, 0.35, 0.6, z, z + 0.2)], config=cfg).linear_mps for z in (0.45, 0.7, 0.9, 1.1, 1.3)]
    assert speeds == sorted(speeds) and 0 < speeds[0] < speeds[-2] < speeds[-1] == cfg.max_linear_mps
    # ahead, with the goal just before it: the speed falls smoothly to zero at the stop distance
    ahead = [decide([box(0, -0.2, 0.2, z, z + 0.2)], config=cfg.replace(lookahead_m=0.4)).linear_mps
             for z in (0.45, 0.6, 0.8, 1.0, 1.3)]
    assert ahead == sorted(ahead) and ahead[0] < ahead[1] < ahead[2] < ahead[3]
    beside = decide([box(0, 0.32, 0.5, 0.5, 0.9)], config=cfg)
    assert 0 < beside.linear_mps < cfg.max_linear_mps and beside.reason.kind == "slow"


def test_within_stop_distance_never_moves_forward():
    rng = np.random.default_rng(3)
    cfg = PolicyConfig()
    c = cfg.corridor_half_width_m
    for _ in range(300):
        z = rng.uniform(0.05, cfg.stop_distance_m)
        x = rng.uniform(-c, c)
        others = [box(k + 1, *sorted(rng.uniform(-2, 2, 2)), *sorted(rng.uniform(0.3, 3, 2))) for k in range(3)]
        pts = np.array([[x, 0.0, z]])
        cmd = decide(others, points=pts, goal_bearing_rad=float(rng.uniform(-math.pi, math.pi)), config=cfg)
        assert cmd.linear_mps <= 0.0
        assert cmd.action != "forward"
    # a mapped point works the same
    cmd = decide([], map_xz=np.array([[0.1, 0.3]]))
    assert cmd.linear_mps <= 0 and cmd.reason.source == "map"


def test_backs_off_when_very_near_and_nothing_behind():
    cmd = decide([], points=np.array([[0.0, 0.0, 0.2]]))
    assert cmd.action == "back_off" and cmd.linear_mps < 0 and cmd.reason.kind == "back_off"
    cmd = decide([], points=np.array([[0.0, 0.0, 0.2]]), map_xz=np.array([[0.0, -0.3]]))
    assert cmd.linear_mps == 0.0


def test_height_band():
    # robot 0.6 m high, rig 0.5 m up, 0.4 m overhead margin: rig y from -0.44 to +0.5 matters
    cfg = PolicyConfig()
    shelf = box(0, -1.0, 1.0, 0.5, 1.0, y0=0.55, y1=0.6)  # 1.05 m up: above the band
    table_top = box(2, -1.0, 1.0, 0.5, 1.0, y0=0.25, y1=0.3)  # 0.75 m up: blocks (legs unseen)
    floor_patch = box(1, -1.0, 1.0, 0.5, 1.0, y0=-0.5, y1=-0.47)
    assert decide([shelf, floor_patch], config=cfg).reason.kind == "clear"
    assert decide([table_top], config=cfg).reason.obstacle_id == 2
    under = cfg.replace(overhead_margin_m=0.0)  # drive under anything above the robot
    assert decide([table_top, floor_patch], config=under).reason.kind == "clear"
    xz, tag = obstacle_points_xz(points=np.array([[0, 0.6, 1.0], [0, -0.48, 1.0], [0, 0.0, 1.0]]), config=cfg)
    assert xz.shape == (1, 2)
    assert cfg.band_top_m == pytest.approx(1.0)


def test_safety_zones():
    cfg = PolicyConfig(danger_distance_m=0.6)
    s = safety_status([box(0, -0.8, -0.45, 0.4, 0.5)], config=cfg)  # left zone only
    assert s.go and s.left_danger and not s.right_danger and not s.danger
    s = safety_status([box(0, 0.4, 0.55, 0.5, 0.7)], config=cfg)
    assert s.right_danger and not s.left_danger and s.go
    s = safety_status([box(3, -0.1, 0.1, 0.55, 0.7)], config=cfg)
    assert not s.go and s.danger and s.obstacle_id == 3 and s.nearest_m == pytest.approx(0.55)
    s = safety_status([box(3, -0.1, 0.1, 0.9, 1.0)], config=cfg)
    assert s.go and s.nearest_m == pytest.approx(0.9)
    assert safety_status([]).nearest_m is None


def test_goal_point_and_pose():
    T = np.eye(4)
    b, d = goal_bearing((-1.0, 1.0), T)  # to the left and ahead
    assert b == pytest.approx(math.pi / 4) and d == pytest.approx(math.sqrt(2))
    cfg = PolicyConfig(goal_xz_m=(0.0, 0.1))
    assert decide([], config=cfg, T_world_rig=T).reason.kind == "goal_reached"
    cfg = PolicyConfig(goal_xz_m=(-2.0, 0.0))  # straight to the left: turn in place to the left
    cmd = decide([], config=cfg, T_world_rig=T)
    assert cmd.angular_rps > 0 and cmd.linear_mps == 0 and cmd.action == "turn_left"


def test_blocked_everywhere_turns_in_place():
    ring = np.array([[math.sin(a) * 0.35, math.cos(a) * 0.35] for a in np.linspace(-math.pi, math.pi, 73)])
    cmd = decide([], map_xz=ring)
    assert cmd.linear_mps <= 0 and abs(cmd.angular_rps) > 0


def test_command_json_and_records():
    cmd = decide([box(0, -0.6, 0.05, 0.8, 1.0)], t_ns=123)
    d = cmd.to_dict()
    text = json.dumps(d, allow_nan=False)
    assert json.loads(text)["t_ns"] == 123
    assert d["action"] in ACTIONS and d["reason"]["kind"] in REASONS
    with pytest.raises(Exception):
        cmd.linear_mps = 1.0  # frozen
    far = decide([])
    json.dumps(far.to_dict(), allow_nan=False)
    assert far.to_dict()["safety"]["nearest_m"] is None


def test_config_validation():
    with pytest.raises(ValueError, match="stop_distance_m"):
        PolicyConfig(stop_distance_m=2.0, slow_distance_m=1.0)
    with pytest.raises(ValueError, match="robot_width_m"):
        PolicyConfig(robot_width_m=float("nan"))
    with pytest.raises(ValueError, match="unknown PolicyConfig"):
        PolicyConfig().replace(speed=1)
    with pytest.raises(ValueError, match="goal_xz_m"):
        PolicyConfig(goal_xz_m=(1.0,))
    with pytest.raises(ValueError, match="point_obstacle"):
        decide([], points=np.zeros((2, 3)), point_obstacle=np.zeros(3))


def test_motion_policy_hysteresis_and_points():
    pol = MotionPolicy()
    # obstacle straight ahead, symmetric: either side will do, but it must keep its choice
    ob = [box(0, -0.25, 0.25, 0.9, 1.1)]
    first = pol.command(ob, t_ns=0)
    assert first.heading_rad != 0
    for k in range(1, 6):
        again = pol.command(ob, t_ns=k * 66_666_667)
        assert math.copysign(1, again.heading_rad) == math.copysign(1, first.heading_rad)
    # points stand for their obstacle instead of its box
    pts = np.array([[0.0, 0.0, 0.5], [0.02, 0.0, 0.5], [0.04, 0.0, 0.5]])
    cmd = MotionPolicy().command([box(0, -2, 2, 0.5, 0.6)], points=pts, point_obstacle=np.array([0, 0, 0]))
    assert cmd.reason.obstacle_id == 0
    with pytest.raises(TypeError, match="PolicyConfig"):
        MotionPolicy(config={})


def _line(a, b, step=0.04):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / step)) + 1)
    return a + np.linspace(0, 1, n)[:, None] * (b - a)


def test_route_through_a_gap_off_to_the_side():
    # a wall across the way 1.5 m ahead, its only gap 1.3 m to the right (x > 0 is the right);
    # the goal straight ahead beyond it; the robot at the world origin facing +z (rig = world)
    wall = np.vstack([_line((-4.0, 1.5), (1.0, 1.5)), _line((1.7, 1.5), (4.0, 1.5))])
    T = np.eye(4)
    cfg = PolicyConfig(goal_xz_m=(0.0, 4.0), plan_when_stuck_s=0.0)  # the route from the start
    cmd = MotionPolicy(cfg).command(map_xz=wall, T_world_rig=T, t_ns=0)
    assert cmd.reason.goal_bearing_rad < -math.radians(20)  # steers by the route: to the right, to the gap
    assert cmd.heading_rad < -math.radians(20) and cmd.angular_rps < 0
    assert cmd.reason.route is not None and "route around" in cmd.reason.route and "mapped obstacle" in cmd.reason.route
    assert cmd.reason.text.startswith(cmd.reason.route) and cmd.to_dict()["reason"]["route"] == cmd.reason.route
    # without the planner, the straight bearing: the goal is dead ahead and the wall still 1.5 m off
    straight = MotionPolicy(cfg.replace(plan_every_s=0.0)).command(map_xz=wall, T_world_rig=T, t_ns=0)
    assert straight.reason.route is None and abs(straight.reason.goal_bearing_rad) < 1e-9
    assert abs(straight.heading_rad) < math.radians(15)


def test_route_out_of_a_u_trap_and_no_route():
    # the robot inside a U open behind it, the goal beyond the U's bottom
    u = np.vstack([_line((-0.8, 1.2), (0.8, 1.2)), _line((-0.8, -0.6), (-0.8, 1.2)), _line((0.8, -0.6), (0.8, 1.2))])
    pol = MotionPolicy(PolicyConfig(goal_xz_m=(0.0, 4.0), plan_when_stuck_s=0.0))
    cmd = pol.command(map_xz=u, T_world_rig=np.eye(4), t_ns=0)
    assert abs(cmd.reason.goal_bearing_rad) > math.radians(100)  # back out first
    assert pol.plan.found and pol.plan.path_xz[:, 1].min() < -0.6
    assert cmd.linear_mps <= 0.05  # turns (nearly) in place rather than drive into the bottom
    # boxed in all round: no route, and the command says so (steering by the goal's bearing)
    box4 = np.vstack([u, _line((-0.8, -0.6), (0.8, -0.6))])
    pol = MotionPolicy(PolicyConfig(goal_xz_m=(0.0, 4.0), plan_when_stuck_s=0.0))
    cmd = pol.command(map_xz=box4, T_world_rig=np.eye(4), t_ns=0)
    assert not pol.plan.found and cmd.reason.route.startswith("no path")
    assert abs(cmd.reason.goal_bearing_rad) < 1e-9 and "no path" in cmd.reason.text
    # replanning happens every plan_every_s, not every frame
    first = pol.plan
    pol.command(map_xz=box4, T_world_rig=np.eye(4), t_ns=50_000_000)
    assert pol.plan is first
    pol.command(map_xz=box4, T_world_rig=np.eye(4), t_ns=250_000_000)
    assert pol.plan is not first


def test_footprint_keeps_clear_of_what_has_left_the_view():
    # a box side just left of the robot, beside and behind the cameras (only the map knows it);
    # the goal lies ahead-left: a forward arc to the left would sweep the robot's side into it
    side = _line((-0.29, -0.4), (-0.29, 0.12))
    cfg = PolicyConfig()
    blind = decide(config=cfg, goal_bearing_rad=math.radians(20))
    assert blind.linear_mps > 0.3 and blind.angular_rps > 0.3  # not knowing it: a full-speed arc left
    cmd = decide(map_xz=side, config=cfg, goal_bearing_rad=math.radians(20))
    assert cmd.linear_mps < blind.linear_mps
    # the arc it drives keeps the footprint (radius 0.2 m) clear of every mapped point
    from quorumstereo.policy import _arc_points

    ts = np.linspace(0.05, cfg.arc_horizon_s, 20)
    c = _arc_points(cmd.linear_mps, cmd.angular_rps, ts)
    d = np.hypot(c[:, None, 0] - side[None, :, 0], c[:, None, 1] - side[None, :, 1]).min()
    assert d >= 0.5 * cfg.robot_width_m
    assert cmd.reason.source == "map"


def test_route_only_once_the_straight_way_makes_no_progress():
    # by default the straight bearing first (the reactive layer threads gaps the route's
    # clearance refuses); the route once the robot has not come nearer for plan_when_stuck_s
    u = np.vstack([_line((-0.8, 1.2), (0.8, 1.2)), _line((-0.8, -0.6), (-0.8, 1.2)), _line((0.8, -0.6), (0.8, 1.2))])
    cfg = PolicyConfig(goal_xz_m=(0.0, 4.0))
    assert cfg.plan_when_stuck_s > 0
    pol = MotionPolicy(cfg)
    first = pol.command(map_xz=u, T_world_rig=np.eye(4), t_ns=0)
    assert first.reason.route is None and pol.plan is None and abs(first.reason.goal_bearing_rad) < 1e-9
    t_stuck = int((cfg.plan_when_stuck_s + 0.5) * 1e9)
    still = pol.command(map_xz=u, T_world_rig=np.eye(4), t_ns=t_stuck // 2)
    assert still.reason.route is None
    later = pol.command(map_xz=u, T_world_rig=np.eye(4), t_ns=t_stuck)
    assert pol.plan is not None and pol.plan.found and abs(later.reason.goal_bearing_rad) > math.radians(100)
    # progress resets the watch: a robot that keeps coming nearer never needs the route
    pol = MotionPolicy(cfg)
    for k in range(12):
        T = np.eye(4)
        T[2, 3] = -3.0 + 0.1 * k  # 0.1 m nearer every second, the way open
        cmd = pol.command(map_xz=np.zeros((0, 2)), T_world_rig=T, t_ns=k * 10**9)
        assert cmd.reason.route is None
    with pytest.raises(ValueError, match="plan_when_stuck_s"):
        PolicyConfig(plan_when_stuck_s=-1.0)


def test_the_heading_fan_is_fixed_in_the_world():
    # a wall 1.2 m ahead with a gap to the left, the goal beyond the wall to the right: the
    # robot must choose a heading. Turned by a fraction of the fan's step, it must choose the
    # same heading in the world: a fan fixed to the rig moved every corridor with the turn
    # (and the policy dithered on the spot, turning left and right by turns)
    from quorumstereo.worldmap import pose_matrix

    wall = np.vstack([_line((-3.0, 1.2), (-0.9, 1.2)), _line((-0.2, 1.2), (3.0, 1.2))])
    cfg = PolicyConfig(goal_xz_m=(1.0, 3.0))
    chosen, free_goal = [], []
    for yaw_deg in np.arange(0.0, 5.0, 0.5):
        T = pose_matrix(0.0, 0.0, math.radians(yaw_deg))
        inv = np.linalg.inv(T)
        xz_rig = (np.c_[wall[:, 0], np.zeros(len(wall)), wall[:, 1], np.ones(len(wall))] @ inv.T)[:, [0, 2]]
        cmd = decide([], map_xz=xz_rig, config=cfg, T_world_rig=T)
        assert cmd.reason.kind == "avoid"
        chosen.append(cmd.heading_rad - math.radians(yaw_deg))  # pose_matrix's yaw is positive to the right
        free_goal.append(cmd.reason.distance_m)
    assert np.ptp(chosen) < 1e-6
    assert np.ptp(free_goal) < 1e-6  # the goal's own bearing is weighed, not its nearest fan heading


def test_held_beside_a_point_it_curves_away_rather_than_stand_still():
    # a 0.585 m passage, the robot 0.055 m from its left side (less than arc_margin_m), heading
    # and goal straight ahead: the straight arc comes nearer the left side than allowed, the
    # heading needs no turn. It used to stand there for ever (v = w = 0; dev room 103 #12, 15 s)
    z = np.arange(-1.0, 2.0, 0.05)
    left, right = np.c_[np.full_like(z, -0.255), z], np.c_[np.full_like(z, 0.33), z]
    cfg = PolicyConfig()
    cmd = decide(map_xz=np.vstack([left, right]), config=cfg, goal_bearing_rad=0.0, previous_heading_rad=0.0)
    assert cmd.angular_rps < 0  # away from the left side, to the right
    assert cmd.linear_mps >= 0 and cmd.reason.source == "map"
    assert "away from it" in cmd.reason.text
    mirrored = decide(map_xz=np.vstack([left * [-1, 1], right * [-1, 1]]), config=cfg,
                      goal_bearing_rad=0.0, previous_heading_rad=0.0)
    assert mirrored.angular_rps == pytest.approx(-cmd.angular_rps)
    # the arc it drives keeps clear of both sides
    from quorumstereo.policy import _arc_points

    c = _arc_points(cmd.linear_mps, cmd.angular_rps, np.linspace(0.05, cfg.arc_horizon_s, 20))
    pts = np.vstack([left, right])
    assert np.hypot(c[:, None, 0] - pts[None, :, 0], c[:, None, 1] - pts[None, :, 1]).min() >= 0.5 * cfg.robot_width_m


def test_a_robot_held_beside_a_wall_gets_on_down_the_passage():
    # closed loop (unicycle, exact odometry) down the same passage, 2.5 m long, to a goal 1 m beyond
    # its end: it gets there without touching either side
    z = np.arange(-1.0, 2.5, 0.05)
    walls = np.vstack([np.c_[np.full_like(z, -0.255), z], np.c_[np.full_like(z, 0.33), z]])  # world (x, z)
    cfg = PolicyConfig(goal_xz_m=(0.04, 3.5))
    pol = MotionPolicy(cfg)
    x = zz = yaw = 0.0
    dt = 1.0 / 15.0
    least = math.inf
    for k in range(450):
        c, s = math.cos(yaw), math.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]]
        T[0, 3], T[2, 3] = x, zz
        rel = walls - [x, zz]
        rig = np.c_[rel @ [c, s], rel @ [-s, c]]
        cmd = pol.command(map_xz=rig, T_world_rig=T, t_ns=int(round(k * dt * 1e9)))
        if cmd.reason.kind == "goal_reached":
            break
        ym = yaw + 0.5 * cmd.angular_rps * dt
        x, zz = x - cmd.linear_mps * dt * math.sin(ym), zz + cmd.linear_mps * dt * math.cos(ym)
        yaw += cmd.angular_rps * dt
        least = min(least, float(np.hypot(walls[:, 0] - x, walls[:, 1] - zz).min()))
    assert cmd.reason.kind == "goal_reached"
    assert least > 0.5 * cfg.robot_width_m
