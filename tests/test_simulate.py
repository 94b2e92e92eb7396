import json
import math
from dataclasses import replace

import numpy as np
import pytest

from quorumstereo import synth
from quorumstereo.policy import PolicyConfig
from quorumstereo.rig import StereoRig
from quorumstereo.simulate import (GroundTruthDetector, Mover, ObstacleMemory, Room, Shape, StereoBMDetector,
                                   clearance,
                                   command_simulate, make_room, min_clearance, obstacle_shapes, robot_footprint,
                                   robot_pose_matrix, room_is_solvable, room_seed, simulate_room, summarize,
                                   wall_shapes, widest_free_path_m)

FLOOR = -0.5


def robot(x, z, yaw=0.0, **kw):
    return robot_footprint(x, z, yaw, width_m=0.4, **kw)


def test_circle_against_box_touching_near_miss_and_overlap():
    (box,) = obstacle_shapes(synth.Box(0.0, 2.0, (0.4, 0.5, 0.4)), 0, floor_y_m=FLOOR, height_m=0.6)
    # the box spans z 1.8..2.2: a robot of radius 0.2 centred at z = 1.6 touches it exactly
    assert clearance(robot(0.0, 1.6), box) == pytest.approx(0.0, abs=1e-12)
    assert clearance(robot(0.0, 1.59), box) == pytest.approx(0.01)
    assert clearance(robot(0.0, 1.7), box) < 0
    # a corner: nearest point (0.2, 1.8), robot centre 0.01 m beyond the radius along the diagonal
    d = 0.2 + 0.01
    c = (0.2 + d / math.sqrt(2), 1.8 - d / math.sqrt(2))
    assert clearance(robot(*c), box) == pytest.approx(0.01)


def test_rotated_box():
    # a 45 degree box: its corner reaches x = 0.2 * sqrt(2) = 0.283 from the centre along x
    (box,) = obstacle_shapes(synth.Box(0.0, 2.0, (0.4, 0.5, 0.4), yaw_deg=45.0), 0, floor_y_m=FLOOR, height_m=0.6)
    corner = 0.2 * math.sqrt(2)
    assert clearance(robot(corner + 0.2, 2.0), box) == pytest.approx(0.0, abs=1e-9)
    assert clearance(robot(corner + 0.25, 2.0), box) == pytest.approx(0.05)
    # the axis-aligned box would have been missed at x = 0.4 + 0.02; the rotated one is hit
    assert clearance(robot(0.2 + 0.2 + 0.02, 2.0), box) < 0
    # a rotated rectangular robot against it: corner to corner
    r = robot_footprint(2 * corner + 0.01, 2.0, math.radians(45), width_m=0.4, shape="rectangle")
    assert clearance(r, box) == pytest.approx(0.01, abs=1e-9)
    r = robot_footprint(2 * corner - 0.01, 2.0, math.radians(45), width_m=0.4, shape="rectangle")
    assert clearance(r, box) < 0


def test_cylinders_poles_walls():
    (cyl,) = obstacle_shapes(synth.Cylinder(1.0, 1.0, 0.3, 0.5), 0, floor_y_m=FLOOR, height_m=0.6)
    assert clearance(robot(1.0, 0.5), cyl) == pytest.approx(0.0, abs=1e-12)
    assert clearance(robot(1.0, 0.45), cyl) == pytest.approx(0.05)
    (pole,) = obstacle_shapes(synth.Pole(0.0, 1.0, 0.02, 2.0), 0, floor_y_m=FLOOR, height_m=0.6)
    assert clearance(robot(0.0, 0.78), pole) == pytest.approx(0.0, abs=1e-12)
    scene = synth.Scene(walls=(synth.Wall.side(1.5), synth.Wall.back(4.0)))
    walls = wall_shapes(scene)
    assert clearance(robot(1.3, 0.0), walls[0]) == pytest.approx(0.0, abs=1e-12)
    assert clearance(robot(1.0, 0.0), walls[0]) == pytest.approx(0.3)
    assert clearance(robot(0.0, 3.9), walls[1]) < 0
    d, lab = min_clearance(robot(1.25, 3.0), walls)
    assert d == pytest.approx(0.05) and lab == "wall 0"


def test_table_legs_and_height_band():
    # a high table (0.8 m): only its legs matter to a 0.6 m robot; a low one (0.45 m) is solid
    high = synth.Table(0.0, 2.0, (1.0, 0.6), 0.8, 0.04, 0.05)
    legs = obstacle_shapes(high, 0, floor_y_m=FLOOR, height_m=0.6)
    assert len(legs) == 4
    assert clearance(robot(0.0, 2.0), Shape("circle", (0.0, 2.0), radius=0.0)) < 0  # sanity
    assert min(clearance(robot(0.0, 2.0), s) for s in legs) > 0  # under the table, between the legs
    low = synth.Table(0.0, 2.0, (1.0, 0.6), 0.45, 0.04, 0.05)
    assert min(clearance(robot(0.0, 2.0), s) for s in obstacle_shapes(low, 0, floor_y_m=FLOOR, height_m=0.6)) < 0
    shelf = synth.Shelf(0.0, 2.0, (0.8, 0.05, 0.3), elevation_m=0.9)
    assert obstacle_shapes(shelf, 0, floor_y_m=FLOOR, height_m=0.6) == []


def test_solvability_check():
    bounds = (-1.5, 1.5, -0.5, 5.0)
    wall_across = [Shape("polygon", vertices=((-1.5, 2.0), (1.5, 2.0), (1.5, 2.3), (-1.5, 2.3)))]
    assert not room_is_solvable(wall_across, bounds, (0, 0), (0, 4), gap_m=0.5)
    with_gap = [Shape("polygon", vertices=((-1.5, 2.0), (0.6, 2.0), (0.6, 2.3), (-1.5, 2.3)))]
    assert room_is_solvable(with_gap, bounds, (0, 0), (0, 4), gap_m=0.5)  # 0.9 m gap
    assert not room_is_solvable(with_gap, bounds, (0, 0), (0, 4), gap_m=1.0)


def test_widest_free_path_matches_the_solvability_check():
    bounds = (-1.5, 1.5, -0.5, 5.0)
    wall_across = [Shape("polygon", vertices=((-1.5, 2.0), (1.5, 2.0), (1.5, 2.3), (-1.5, 2.3)))]
    assert widest_free_path_m(wall_across, bounds, (0, 0), (0, 4)) == 0.0
    # a 0.9 m gap between a wall piece and the right wall, and a pole 0.5 m from the left wall
    with_gap = [Shape("polygon", vertices=((-1.5, 2.0), (0.6, 2.0), (0.6, 2.3), (-1.5, 2.3))),
                Shape("circle", (-0.85, 1.0), radius=0.15)]
    w = widest_free_path_m(with_gap, bounds, (0, 0), (0, 4))
    assert 0.85 <= w <= 0.9  # the grid's cell centres lie up to half a cell inside the gap
    rig = StereoRig.seed()
    for case in [(with_gap, bounds, (0, 0), (0, 4))] + [
            ([s for k, o in enumerate(r.scene.obstacles) if k not in {m.obstacle for m in r.movers}
              for s in obstacle_shapes(o, k, floor_y_m=FLOOR, height_m=0.6)], r.bounds, (0, 0), r.goal_xz)
            for r in (make_room(room_seed(2, i), index=i, rig=rig) for i in range(3))]:
        w = widest_free_path_m(*case)
        assert room_is_solvable(*case, gap_m=w - 1e-9) and not room_is_solvable(*case, gap_m=w + 1e-6)


def test_rooms_are_seeded_and_solvable():
    rig = StereoRig.seed()
    a = make_room(room_seed(0, 3), index=3, rig=rig)
    b = make_room(room_seed(0, 3), index=3, rig=rig)
    assert a.scene == b.scene and a.goal_xz == b.goal_xz and a.movers == b.movers
    for i in range(4):
        r = make_room(room_seed(1, i), index=i, rig=rig, n_static=(3, 8), n_moving=(0, 2))
        assert 3 <= r.n_static <= 8 and len(r.movers) <= 2
        low = [s for k, o in enumerate(r.scene.obstacles) if k not in {m.obstacle for m in r.movers}
               for s in obstacle_shapes(o, k, floor_y_m=FLOOR, height_m=0.6)]
        assert room_is_solvable(low, r.bounds, (0, 0), r.goal_xz, gap_m=0.5)
        start = robot(0.0, 0.0)
        assert min_clearance(start, low + wall_shapes(r.scene))[0] > 0.4


def test_movers_and_poses():
    m = Mover(0, (-1.0, 2.0), (1.0, 2.0), 0.2)
    assert m.position(0.0) == (-1.0, 2.0) and m.position(2.0) == (1.0, 2.0) and m.position(3.0) == (0.0, 2.0)
    T = robot_pose_matrix(1.0, 2.0, math.pi / 2)  # facing -x (turned left)
    np.testing.assert_allclose(T[:3, 2], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 0], [0, 0, 1], atol=1e-12)  # its right is +z
    synth.render_pair(synth.Scene(), StereoRig.seed().scaled(64, 48), T_world_rig=T)  # a valid rigid pose
    from quorumstereo import worldmap

    np.testing.assert_allclose(T, worldmap.pose_matrix(1.0, 2.0, -math.pi / 2), atol=1e-12)


def test_memory_forgets_what_it_no_longer_sees():
    mem = ObstacleMemory(duration_s=6.0, view_timeout_s=1.0)
    T = robot_pose_matrix(0.0, 0.0, 0.0)
    view = (math.radians(26), 0.6, 2.5)
    mem.add(np.array([[0.0, 1.5], [2.0, 0.0]]), 0.0, T_world_rig=T, view=view)
    mem.add(np.zeros((0, 2)), 0.5, T_world_rig=T, view=view)
    assert mem.xz.shape[0] == 2
    mem.add(np.zeros((0, 2)), 1.5, T_world_rig=T, view=view)
    np.testing.assert_allclose(mem.xz, [[2.0, 0.0]])  # in view, unconfirmed: gone; beside: kept
    mem.add(np.zeros((0, 2)), 6.5, T_world_rig=T, view=view)
    assert mem.xz.shape[0] == 0
    mem.add(np.array([[0.0, 1.0]]), 7.0)
    np.testing.assert_allclose(mem.in_rig(robot_pose_matrix(0.0, 0.5, 0.0)), [[0.0, 0.5]], atol=1e-12)


def test_stereobm_detector_finds_a_box():
    rig = StereoRig.seed().scaled(320, 240)
    scene = synth.box_scene(rig, box_z_m=1.5, box_size_m=(0.6, 0.6, 0.4))
    pair = synth.render_pair(scene, rig)
    det = StereoBMDetector(rig, num_disparities=96, stride_px=4)
    res = det.locate(pair.left, pair.right)
    assert res.engine == "stereobm" and len(res.obstacles) >= 1
    biggest = max(res.obstacles, key=lambda o: o.n_points)
    assert abs(biggest.nearest_distance - 1.5) < 0.15
    with pytest.raises(ValueError, match="multiple of 16"):
        StereoBMDetector(rig, num_disparities=100)


def test_ground_truth_detector_is_exact_and_needs_its_depth():
    rig = StereoRig.seed().scaled(320, 240)
    scene = synth.box_scene(rig, box_z_m=1.2, box_size_m=(0.6, 0.6, 0.4))
    pair = synth.render_pair(scene, rig)
    det = GroundTruthDetector(rig, stride_px=4)
    with pytest.raises(ValueError, match="set_depth"):
        det.locate(pair.left, pair.right)
    with pytest.raises(ValueError, match="depth must be 240x320"):
        det.set_depth(np.zeros((10, 10)))
    det.set_depth(pair.depth_m)
    res = det.locate(pair.left, pair.right)
    assert res.engine == "truth" and len(res) > 100
    u, v = res.uv[:, 0].astype(int), res.uv[:, 1].astype(int)
    np.testing.assert_allclose(res.points[:, 2], pair.depth_m[v, u], rtol=1e-9)
    box = [o for o in res.obstacles if abs(o.nearest_distance - 1.2) < 0.02]
    assert box, [o.nearest_distance for o in res.obstacles]
    with pytest.raises(ValueError, match="set_depth"):  # one depth, one frame
        det.locate(pair.left, pair.right)


def _hand_made_room(index, obstacles, goal=(0.0, 3.6)):
    tex = [synth.Texture(kind="noise", scale_m=0.6, color_bgr=(0.5 + 0.05 * k, 0.55, 0.6 - 0.05 * k), seed=40 + k)
           for k in range(8)]
    walls = (synth.Wall.side(-1.6, tex[0]), synth.Wall.side(1.6, tex[1]), synth.Wall.back(5.0, tex[2]),
             synth.Wall(point_m=(0.0, 0.0, -0.8), normal=(0.0, 0.0, 1.0), texture=tex[3]))
    obs = tuple(replace(o, texture=tex[4 + k]) for k, o in enumerate(obstacles))
    scene = synth.Scene(floor=synth.Floor(synth.Texture(kind="noise", scale_m=5.0, seed=9)), walls=walls,
                        obstacles=obs, floor_y_m=FLOOR)
    return Room(index=index, seed=100 + index, scene=scene, start=(0.0, 0.0, 0.0), goal_xz=goal, movers=(),
                bounds=(-1.6, 1.6, -0.8, 5.0))


def test_short_closed_loop_reaches_its_goals(tmp_path):
    rig = StereoRig.seed().scaled(320, 240)
    rooms = [_hand_made_room(0, [synth.Box(0.0, 1.9, (0.6, 0.7, 0.4))]),
             _hand_made_room(1, [synth.Cylinder(-0.7, 1.6, 0.25, 0.8), synth.Box(0.75, 2.4, (0.5, 0.8, 0.5), 30.0)],
                             goal=(0.3, 3.8))]
    results = []
    for room in rooms:
        video = tmp_path / "run.avi" if room.index == 0 else None
        # each frame located afresh: independent of the streaming colony's tuning
        res = simulate_room(room, rig=rig, max_steps=200, video=video, stream=False)
        results.append(res.to_dict())
        assert res.reached, res
        assert res.collisions == 0 and res.min_clearance_m > 0
        assert res.path_length_m >= math.hypot(*room.goal_xz) - 0.35
        assert res.perception_fps > 0 and res.loop_fps > 0
        assert res.reasons.get("avoid", 0) > 0  # it did go round something
    assert (tmp_path / "run.avi").stat().st_size > 10_000
    s = summarize(results)
    assert s["reached"] == 2 and s["targets"]["no_collision"]
    json.dumps(s, allow_nan=False)


def test_closed_loop_with_perfect_perception():
    rig = StereoRig.seed().scaled(320, 240)
    room = _hand_made_room(0, [synth.Box(0.0, 1.9, (0.6, 0.7, 0.4))])
    res = simulate_room(room, rig=rig, engine="truth", max_steps=200)
    assert res.engine == "truth" and res.reached and res.collisions == 0, res
    assert res.reasons.get("avoid", 0) > 0


@pytest.mark.parametrize("look_first", [False, True])
def test_closed_loop_with_the_arc_controller(look_first):
    # the same two rooms as the bacteria's closed loop, perfect perception, the sampled arcs
    # (and with look_first: only over ground the cameras have seen)
    rig = StereoRig.seed().scaled(320, 240)
    rooms = [_hand_made_room(0, [synth.Box(0.0, 1.9, (0.6, 0.7, 0.4))]),
             _hand_made_room(1, [synth.Cylinder(-0.7, 1.6, 0.25, 0.8), synth.Box(0.75, 2.4, (0.5, 0.8, 0.5), 30.0)],
                             goal=(0.3, 3.8))]
    for room in rooms:
        res = simulate_room(room, rig=rig, engine="truth", max_steps=300,
                            policy_config=PolicyConfig(controller="arcs", look_first=look_first))
        assert res.reached and res.collisions == 0 and res.min_clearance_m > 0, res
        assert res.path_length_m >= math.hypot(*room.goal_xz) - 0.35
        if room.index == 0:  # the box stands on the straight way: it went round it
            assert res.path_length_m > math.hypot(*room.goal_xz) - 0.3 + 0.05 and res.min_clearance_m < 0.5


def test_command_simulate_errors():
    with pytest.raises(ValueError, match="engine"):
        command_simulate(rooms=1, engine="sgbm")
    with pytest.raises(ValueError, match="rooms"):
        command_simulate(rooms=0)
    with pytest.raises(ValueError, match="size"):
        command_simulate(rooms=1, size="320by240")
    with pytest.raises(ValueError, match=r"\.mp4, \.avi or \.gif"):
        command_simulate(rooms=1, video="out.mkv")
    with pytest.raises(ValueError, match="controller must be one of headings, arcs"):
        command_simulate(rooms=1, controller="dwa")
    with pytest.raises(ValueError, match="look_first needs the arc controller"):
        command_simulate(rooms=1, look_first=True)


def test_reached_is_judged_on_the_true_pose():
    # a policy that believes the goal reached 1 m short of it: it stops there; the truth is not the goal
    rig = StereoRig.seed().scaled(160, 120)
    room = _hand_made_room(5, [], goal=(0.0, 2.2))

    res = simulate_room(room, rig=rig, max_steps=150, stream=False, policy_config=PolicyConfig(goal_tolerance_m=1.0))
    assert not res.reached and res.believed_reached
    assert 0.9 <= res.final_distance_m <= 1.1 and res.collisions == 0
    assert res.steps < 150  # the room ends once the robot waits at its believed goal
    # the same room with the policy's usual tolerance reaches the goal for real
    res = simulate_room(room, rig=rig, max_steps=150, stream=False)
    assert res.reached and not res.believed_reached and res.final_distance_m <= 0.3


def _pole_detail(tex) -> float:
    """Fine texture on a rendered pole's face: std of the image minus its 9x9 blur, inside it."""
    import cv2

    rig = StereoRig.seed()
    scene = synth.Scene(obstacles=(synth.Pole(0.0, 1.5, 0.028, 1.8, tex),), floor_y_m=FLOOR)
    left, _ = synth.render_images(scene, rig, seed=1)
    grey = (left if left.ndim == 2 else left.mean(axis=2)).astype(float)
    u0, half = rig.fx * (rig.baseline_m / 2) / 1.5 + rig.cx0, rig.fx * 0.028 / 1.5
    band = grey[200:300, int(u0 - half + 4):int(u0 + half - 3)]
    return float((band - cv2.blur(band, (9, 9)))[4:-4, 4:-4].std())


@pytest.mark.parametrize("seed", [5, 6])
def test_thin_parts_of_rooms_are_textured_at_their_own_scale(seed):
    # a pole with a wall's texture tile (0.45-0.8 m) rendered nearly plain: the coarse octaves
    # span its width; one tile round it patterns it as a box's face
    from quorumstereo.simulate import _SURFACE_SCALE_M, _thin_texture

    wall = synth.Texture(kind="noise", scale_m=float(np.mean(_SURFACE_SCALE_M)), color_bgr=(0.25, 0.25, 0.3),
                         contrast=0.75, seed=seed)
    thin = _thin_texture(wall, 2 * math.pi * 0.028)
    assert thin.scale_m == pytest.approx(2 * math.pi * 0.028) and replace(thin, scale_m=wall.scale_m) == wall
    assert _pole_detail(thin) > 1.3 * _pole_detail(wall)
    rig = StereoRig.seed()
    poles = [o for i in range(12) for o in make_room(room_seed(0, i), index=i, rig=rig).scene.obstacles
             if isinstance(o, synth.Pole)]
    assert poles and all(o.texture.scale_m == pytest.approx(2 * math.pi * o.radius_m) for o in poles)


def test_nearest_point_of_each_shape():
    from quorumstereo.simulate import nearest_point

    (box,) = obstacle_shapes(synth.Box(0.0, 2.0, (0.4, 0.5, 0.4)), 0, floor_y_m=FLOOR, height_m=0.6)
    assert nearest_point(box, (0.0, 1.0)) == pytest.approx([0.0, 1.8])
    assert nearest_point(box, (1.0, 1.0)) == pytest.approx([0.2, 1.8])  # a corner
    assert nearest_point(box, (0.15, 1.95)) == pytest.approx([0.2, 1.95])  # inside: the nearest side
    (cyl,) = obstacle_shapes(synth.Cylinder(1.0, 1.0, 0.3, 0.5), 0, floor_y_m=FLOOR, height_m=0.6)
    assert nearest_point(cyl, (1.0, 0.0)) == pytest.approx([1.0, 0.7])
    wall = wall_shapes(synth.Scene(walls=(synth.Wall.side(1.5),)))[0]
    assert nearest_point(wall, (0.2, 0.7)) == pytest.approx([1.5, 0.7])


def test_contact_record_tells_a_mapped_part_from_an_unmapped_one():
    from types import SimpleNamespace

    from quorumstereo.simulate import contact_record

    (box,) = obstacle_shapes(synth.Box(0.3, 1.0, (0.4, 0.5, 0.4)), 3, floor_y_m=FLOOR, height_m=0.6)
    bot = robot(-0.09, 1.0)  # the box's left face at x = 0.1: touching, 1 cm deep, on the robot's right
    cmd = SimpleNamespace(linear_mps=0.2, angular_rps=-0.5, reason=SimpleNamespace(kind="clear"))
    T = robot_pose_matrix(-0.09, 1.0, 0.0)
    here = np.array([[0.19, 0.0], [0.19, 0.1]])  # the face beside the robot, rig frame
    rec = contact_record(7, bot, [box], clearance(bot, box), box.label, T_true=T, T_belief=T,
                         map_xz_in_rig=here, frame_xz_in_rig=np.zeros((0, 2)), command=cmd)
    assert rec["step"] == 7 and rec["with"] == box.label and rec["clearance_m"] == pytest.approx(-0.01)
    assert rec["touched_in_rig_m"] == pytest.approx([0.19, 0.0])
    assert rec["bearing_deg"] == pytest.approx(-90.0)  # on its right
    assert rec["map_gap_m"] == pytest.approx(0.0, abs=1e-12) and rec["frame_gap_m"] is None
    assert rec["odometry_drift_m"] == pytest.approx(0.0) and rec["heading_drift_deg"] == pytest.approx(0.0)
    assert rec["angular_rps"] == -0.5 and rec["reason"] == "clear"
    # the map held only the box's far side: the touched part was not in it
    rec = contact_record(7, bot, [box], -0.01, box.label, T_true=T, T_belief=T,
                         map_xz_in_rig=np.array([[0.59, 0.1]]), frame_xz_in_rig=here, command=cmd)
    assert rec["map_gap_m"] == pytest.approx(math.hypot(0.4, 0.1)) and rec["frame_gap_m"] == pytest.approx(0.0)
    # a belief 0.1 m ahead of the truth and turned 5 degrees: drift reported, belief minus truth
    Tb = robot_pose_matrix(-0.09, 1.1, math.radians(5.0))
    rec = contact_record(7, bot, [box], -0.01, box.label, T_true=T, T_belief=Tb, map_xz_in_rig=here,
                         frame_xz_in_rig=here, command=cmd)
    assert rec["odometry_drift_m"] == pytest.approx(0.1) and rec["heading_drift_deg"] == pytest.approx(5.0)
    json.dumps(rec, allow_nan=False)


def test_every_contact_of_a_room_is_recorded():
    # a cylinder comes from behind, faster than the robot, and yields only once 5 cm into it (a
    # negative yield): the cameras look forward, so the touched part is in neither the map nor the frame
    rig = StereoRig.seed().scaled(160, 120)
    room = _hand_made_room(6, [synth.Cylinder(0.0, -0.5, 0.15, 0.8)])
    room = replace(room, movers=(Mover(0, (0.0, -0.5), (0.0, 3.5), 0.8),))
    res = simulate_room(room, rig=rig, engine="truth", max_steps=60, mover_yield_m=-0.05, mover_ahead_s=0.0)
    assert res.collisions >= 1 and len(res.contacts) == res.collisions
    first = res.contacts[0]
    assert first["step"] == res.collision_steps[0] and first["with"] == res.collision_with[0]
    assert abs(first["bearing_deg"]) > 150.0  # behind the robot
    assert first["map_gap_m"] is None or first["map_gap_m"] > 0.3
    assert first["frame_gap_m"] is None or first["frame_gap_m"] > 0.3
    d = res.to_dict()
    assert len(d["contacts"]) == res.collisions
    s = summarize([d])
    assert s["contacts_not_in_map"] >= 1
    json.dumps(s, allow_nan=False)
