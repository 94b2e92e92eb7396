import math
import subprocess
import sys

import numpy as np
import pytest

from quorumstereo.planner import GridPlanner


def line(a, b, step=0.04):
    a, b = np.asarray(a, float), np.asarray(b, float)
    n = max(2, int(math.ceil(np.linalg.norm(b - a) / step)) + 1)
    f = np.linspace(0, 1, n)[:, None]
    return a + f * (b - a)


def path_clearance(plan, pts):
    p = plan.path_xz
    d = np.hypot(p[:, None, 0] - pts[None, :, 0], p[:, None, 1] - pts[None, :, 1])
    return float(d.min())


def test_wall_with_a_gap_goes_through_the_gap():
    # a wall across z = 2 from x = -4 to 4 with a 0.7 m gap centred at x = 1.0
    pts = np.vstack([line((-4.0, 2.0), (0.65, 2.0)), line((1.35, 2.0), (4.0, 2.0))])
    plan = GridPlanner().plan(pts, start_xz=(-1.0, 0.0), goal_xz=(-1.0, 4.0))
    assert plan.found, plan.reason
    # it crosses the wall's line inside the gap
    k = int(np.argmin(np.abs(plan.path_xz[:, 1] - 2.0)))
    assert 0.8 <= plan.path_xz[k, 0] <= 1.2
    assert path_clearance(plan, pts) >= 0.25 - 1e-9
    assert plan.detour and plan.length_m > plan.straight_m + 0.5
    assert plan.path_xz[0] == pytest.approx([-1.0, 0.0]) and plan.path_xz[-1] == pytest.approx([-1.0, 4.0])
    # the point to steer at: towards the gap (to the right, +x), not straight at the goal
    c = plan.carrot((-1.0, 0.0), 1.2)
    assert c[0] > -0.8 and math.hypot(c[0] + 1.0, c[1]) <= 1.25
    assert "around known obstacles" in plan.reason
    # a gap narrower than twice the clearance is closed
    narrow = np.vstack([line((-4.0, 2.0), (0.8, 2.0)), line((1.2, 2.0), (4.0, 2.0))])
    plan = GridPlanner(pad_m=0.5).plan(np.vstack([narrow, line((-4.0, -1.0), (-4.0, 5.0)),
                                                  line((4.0, -1.0), (4.0, 5.0))]),
                                       start_xz=(-1.0, 0.0), goal_xz=(-1.0, 4.0))
    assert plan.found  # round the ends of the wall: inside the padding, unknown is free
    assert abs(plan.path_xz[np.argmin(np.abs(plan.path_xz[:, 1] - 2.0)), 0]) > 3.9


def test_u_trap_is_left_the_way_it_came():
    # a U open towards -z, the robot inside it, the goal beyond its bottom
    u = np.vstack([line((-1.0, 2.0), (1.0, 2.0)), line((-1.0, 0.3), (-1.0, 2.0)), line((1.0, 0.3), (1.0, 2.0))])
    plan = GridPlanner().plan(u, start_xz=(0.0, 1.0), goal_xz=(0.0, 4.0))
    assert plan.found
    assert plan.path_xz[:, 1].min() < 0.3  # out of the opening first
    assert np.abs(plan.path_xz[:, 0]).max() > 1.2  # then round a side
    assert path_clearance(plan, u) >= 0.25 - 1e-9
    # the straight bearing leads into the bottom; the carrot does not
    c = plan.carrot((0.0, 1.0), 1.2)
    assert c[1] < 1.0


def test_no_path_says_so():
    box = np.vstack([line((-3.0, -1.0), (3.0, -1.0)), line((3.0, -1.0), (3.0, 2.0)), line((3.0, 2.0), (-3.0, 2.0)),
                     line((-3.0, 2.0), (-3.0, -1.0))])
    plan = GridPlanner().plan(box, start_xz=(0.0, 0.0), goal_xz=(0.0, 4.0))
    assert not plan.found and plan.path_xz.shape == (0, 2) and math.isinf(plan.length_m)
    assert plan.reason.startswith("no path") and plan.carrot((0.0, 0.0)) is None
    # the goal itself inside an obstacle's clearance
    plan = GridPlanner().plan(line((-1.0, 4.0), (1.0, 4.0)), start_xz=(0.0, 0.0), goal_xz=(0.0, 4.05))
    assert not plan.found and "goal" in plan.reason


def test_start_near_an_obstacle_leaves_it():
    pts = line((-1.0, 0.15), (1.0, 0.15))  # the robot's centre is 0.15 m from a wall ahead
    plan = GridPlanner().plan(pts, start_xz=(0.0, 0.0), goal_xz=(0.0, 3.0))
    assert plan.found
    assert plan.path_xz[0] == pytest.approx([0.0, 0.0])
    assert path_clearance(plan, pts) < 0.25 and plan.path_xz[5:, 1].min() > -1.0
    assert np.abs(plan.path_xz[:, 0]).max() > 1.1  # round an end of the wall


def test_open_space_is_straight_and_fast():
    planner = GridPlanner()
    plan = planner.plan(np.zeros((0, 2)), start_xz=(0.0, 0.0), goal_xz=(1.0, 5.0))
    assert plan.found and not plan.detour
    # 8-connected moves: at most 8 % longer than the straight line
    assert math.hypot(1.0, 5.0) - 0.05 <= plan.length_m <= 1.083 * math.hypot(1.0, 5.0)
    # the point to steer at lies towards the goal (the grid path itself starts along a diagonal)
    c = plan.carrot((0.0, 0.0), 1.2)
    assert abs(math.atan2(c[0], c[1]) - math.atan2(1.0, 5.0)) < math.radians(6.0)
    assert 1.0 <= math.hypot(*c) <= 1.2 + 1e-9


def test_kernels_are_ready_before_the_first_plan():
    # A fresh process: making the policy (with a goal, so it may plan) compiles or loads every
    # search kernel, so the first route in a control loop does not stall (session 14's 3.4 s
    # "plan" was numba compiling _dijkstra at a robot's first detour). Without a goal: nothing.
    code = (
        "from quorumstereo import planner as p; from quorumstereo.policy import MotionPolicy, PolicyConfig; "
        "import sys; MotionPolicy(PolicyConfig(goal_xz_m=None if sys.argv[1] == 'none' else (0.0, 3.0))); "
        "print(*(len(k.signatures) for k in (p._dijkstra, p._descend, p._flood)))")
    for goal, want in (("none", "0 0 0"), ("goal", "1 1 1")):
        out = subprocess.run([sys.executable, "-c", code, goal], capture_output=True, text=True, check=True)
        assert out.stdout.split() == want.split(), (goal, out.stdout, out.stderr)


class _SeenLeftHalf:
    """Ground seen where x < 0 (a stand-in for policy.SeenGround: same method)."""

    def seen_at(self, xz):
        return np.asarray(xz, float)[:, 0] < 0.0


def crossing_x(plan, z):
    return float(plan.path_xz[int(np.argmin(np.abs(plan.path_xz[:, 1] - z))), 0])


def test_unseen_ground_costs_more():
    # a wall across z = 2 with two 0.7 m gaps, at x = -1.5 and at x = +1.0; the start and the
    # goal at x = 0.3: the right gap is the shorter way, but only the left half was seen
    pts = np.vstack([line((-4.0, 2.0), (-1.85, 2.0)), line((-1.15, 2.0), (0.65, 2.0)),
                     line((1.35, 2.0), (4.0, 2.0))])
    start, goal = (0.3, 0.0), (0.3, 4.0)
    plain = GridPlanner().plan(pts, start, goal)
    assert plain.found and abs(crossing_x(plain, 2.0) - 1.0) < 0.2
    # unseen_cost 1 (or no seen ground) changes nothing
    same = GridPlanner().plan(pts, start, goal, seen=_SeenLeftHalf(), unseen_cost=1.0)
    np.testing.assert_array_equal(same.path_xz, plain.path_xz)
    seen_way = GridPlanner().plan(pts, start, goal, seen=_SeenLeftHalf(), unseen_cost=3.0)
    assert seen_way.found and abs(crossing_x(seen_way, 2.0) + 1.5) < 0.2
    assert path_clearance(seen_way, pts) >= 0.25 - 1e-9
    assert seen_way.length_m > plain.length_m + 0.5
    with pytest.raises(ValueError, match="unseen_cost"):
        GridPlanner().plan(pts, start, goal, seen=_SeenLeftHalf(), unseen_cost=0.5)


def test_validation():
    with pytest.raises(ValueError, match="cell_m"):
        GridPlanner(cell_m=0.0)
    with pytest.raises(ValueError, match="comfort_m"):
        GridPlanner(clearance_m=0.3, comfort_m=0.2)


def segment_clearance(a, b, pts):
    """Least distance from the points to the segment a-b (the slow, obvious way)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    f = np.linspace(0.0, 1.0, 2001)[:, None]
    seg = a + f * (b - a)
    return float(np.hypot(seg[:, None, 0] - pts[None, :, 0], seg[:, None, 1] - pts[None, :, 1]).min())


def test_carrot_keeps_the_clearance_from_the_points_themselves():
    # a 0.56 m gap between two boxes, seen as jittered points off the 5 cm grid's cell centres:
    # the grid's distances are a few cm off, the carrot's segment must still keep 0.25 m
    rng = np.random.default_rng(3)
    for trial in range(20):
        gx = rng.uniform(-0.3, 0.3)
        w = 0.56
        boxes = [line((gx - w / 2 - 0.6, 1.0), (gx - w / 2, 1.0)), line((gx - w / 2, 1.0), (gx - w / 2, 1.5)),
                 line((gx + w / 2, 1.0), (gx + w / 2 + 0.6, 1.0)), line((gx + w / 2, 1.0), (gx + w / 2, 1.5))]
        pts = np.vstack(boxes) + rng.normal(0, 0.01, (sum(b.shape[0] for b in boxes), 2))
        start = (gx + rng.uniform(-0.3, 0.3), rng.uniform(0.2, 0.5))
        plan = GridPlanner().plan(pts, start_xz=start, goal_xz=(gx, 3.0))
        assert plan.found, plan.reason
        c = plan.carrot(start, 1.2)
        near_now = np.hypot(pts[:, 0] - start[0], pts[:, 1] - start[1]) < 0.25
        assert segment_clearance(start, c, pts[~near_now]) >= 0.25 - 1e-3, trial
