"""The simulator's obstacle memory: what counts as in view (both cameras, not hidden)."""

from __future__ import annotations

import math

import numpy as np

from quorumstereo.simulate import ObstacleMemory, robot_pose_matrix

VIEW = (math.radians(26), 0.6, 2.5, 0.14)  # half-angle, near, far, half-baseline


def test_cells_seen_by_one_camera_only_are_kept():
    T = robot_pose_matrix(0.0, 0.0, 0.0)
    # 24 degrees left of the rig's axis at 0.8 m: inside the rig's half-angle, but the right
    # camera (0.14 m to the right) sees it at 32 degrees, outside its view: no stereo there
    x, z = -0.8 * math.sin(math.radians(24)), 0.8 * math.cos(math.radians(24))
    mem = ObstacleMemory(duration_s=6.0, view_timeout_s=1.0)
    mem.add(np.array([[x, z], [0.0, 1.5]]), 0.0, T_world_rig=T, view=VIEW)
    mem.add(np.zeros((0, 2)), 1.5, T_world_rig=T, view=VIEW)
    np.testing.assert_allclose(mem.xz, [[x, z]])  # the straight-ahead cell, unconfirmed, is gone
    # without the baseline (a single camera at the rig's origin) it would have been dropped too
    mem2 = ObstacleMemory(duration_s=6.0, view_timeout_s=1.0)
    mem2.add(np.array([[x, z]]), 0.0, T_world_rig=T, view=VIEW[:3])
    mem2.add(np.zeros((0, 2)), 1.5, T_world_rig=T, view=VIEW[:3])
    assert mem2.xz.shape[0] == 0


def test_cells_hidden_behind_what_is_seen_now_are_kept():
    T = robot_pose_matrix(0.0, 0.0, 0.0)
    mem = ObstacleMemory(duration_s=6.0, view_timeout_s=1.0)
    behind, beside = [0.0, 2.0], [0.5, 1.5]
    mem.add(np.array([behind, beside]), 0.0, T_world_rig=T, view=VIEW)
    front = np.c_[np.linspace(-0.2, 0.2, 9), np.full(9, 1.0)]  # a box front at 1 m hides the first
    for t in (0.5, 1.0, 1.5, 2.0):
        mem.add(front, t, T_world_rig=T, view=VIEW)
    kept = {tuple(np.round(p, 3)) for p in mem.xz}
    assert (0.0, 2.0) in kept  # hidden: kept
    assert (0.5, 1.5) not in kept  # in plain view and not seen again: forgotten
    # out of view cells still expire after duration_s
    mem.add(np.zeros((0, 2)), 8.0, T_world_rig=robot_pose_matrix(0.0, 0.0, math.pi), view=VIEW)
    assert mem.xz.shape[0] == 0


def test_command_simulate_writes_the_json_as_rooms_finish(tmp_path):
    import json

    from quorumstereo.rig import StereoRig
    from quorumstereo.simulate import command_simulate, simulate_rooms

    seen = []
    res = simulate_rooms(rooms=2, seed=3, moving=0, n_static=(3, 3), rig=StereoRig.seed().scaled(160, 120),
                         max_steps=2, on_room=lambda r: seen.append(sum(x is not None for x in r["bacteria"])))
    assert seen == [1, 2] and len(res["bacteria"]) == 2
    out = tmp_path / "sim.json"
    assert command_simulate(rooms=2, seed=3, moving=0, static=(3, 3), size="160x120", max_steps=2, json_out=str(out),
                            quiet=True) == 0
    doc = json.loads(out.read_text())
    assert doc["partial"] is False and doc["rooms_done"] == 2 and len(doc["results"]["bacteria"]) == 2
    assert doc["summary"]["bacteria"]["rooms"] == 2


def test_a_point_enters_the_map_once_a_later_frame_confirms_it():
    T = robot_pose_matrix(0.0, 0.0, 0.0)
    mem = ObstacleMemory(duration_s=6.0, view_timeout_s=1.0, pending_s=0.3)
    mem.add(np.array([[0.0, 0.32], [0.5, 1.5]]), 0.0, T_world_rig=T, view=VIEW)
    assert mem.in_rig(T).shape == (0, 2)  # a single frame: both pending
    mem.add(np.array([[0.52, 1.49]]), 0.1, T_world_rig=T, view=VIEW)  # the second seen again, 2 cm off
    assert {tuple(np.round(p, 3)) for p in mem.xz} == {(0.5, 1.5), (0.52, 1.49)}  # it and its confirmation
    # a point beside a remembered cell enters at once; the lone near one, not seen again, never does
    mem.add(np.array([[0.55, 1.55]]), 0.2, T_world_rig=T, view=VIEW)
    assert any(np.allclose(p, [0.55, 1.55]) for p in mem.xz)
    mem.add(np.array([[0.01, 0.33]]), 0.5, T_world_rig=T, view=VIEW)  # 0.5 s after it: too late to confirm it
    assert not any(p[1] < 1.0 for p in mem.xz)
    # without pending_s every point enters at once (the default)
    mem0 = ObstacleMemory(duration_s=6.0, view_timeout_s=1.0)
    mem0.add(np.array([[0.0, 0.32]]), 0.0, T_world_rig=T, view=VIEW)
    assert mem0.xz.shape[0] == 1


def test_cells_near_the_robot_are_not_forgotten_for_their_age():
    T = robot_pose_matrix(0.0, 0.0, 0.0)
    beside, far_aside = [0.6, 0.0], [1.5, 0.0]  # right of the robot: out of view
    for keep_near in (0.0, 1.0):
        mem = ObstacleMemory(duration_s=6.0, view_timeout_s=1.0, keep_near_m=keep_near)
        mem.add(np.array([beside, far_aside]), 0.0, T_world_rig=T, view=VIEW)
        mem.add(np.zeros((0, 2)), 30.0, T_world_rig=T, view=VIEW)  # it stood there for 30 s
        kept = [tuple(np.round(p, 3)) for p in mem.xz]
        assert kept == ([(0.6, 0.0)] if keep_near else [])
    # once the robot has moved away, the old cell's age counts again
    mem.add(np.zeros((0, 2)), 31.0, T_world_rig=robot_pose_matrix(0.0, -1.0, 0.0), view=VIEW)
    assert mem.xz.shape[0] == 0
    # in view and not seen again it still goes (what moved away), near or not
    mem = ObstacleMemory(duration_s=6.0, view_timeout_s=1.0, keep_near_m=3.0)
    mem.add(np.array([[0.0, 1.5]]), 0.0, T_world_rig=T, view=VIEW)
    mem.add(np.zeros((0, 2)), 1.5, T_world_rig=T, view=VIEW)
    assert mem.xz.shape[0] == 0


def test_time_out_of_view_does_not_count_towards_the_view_timeout():
    # a cell seen at t = 0, then out of view (the robot looks the other way) for 6 s: when the
    # robot turns back to it, the locator must get its frames to find it again before the cell
    # is taken as gone (dev room 103 #19: a pole swept back into view was dropped in its first
    # frame there, and later driven into)
    dt = 1.0 / 15
    away, facing = robot_pose_matrix(0.0, 0.0, math.pi), robot_pose_matrix(0.0, 0.0, 0.0)
    mem = ObstacleMemory(duration_s=20.0, view_timeout_s=1.0)
    mem.add(np.array([[0.0, 1.5]]), 0.0, T_world_rig=facing, view=VIEW)
    for k in range(1, 91):  # 6 s looking away: out of view, kept
        mem.add(np.zeros((0, 2)), k * dt, T_world_rig=away, view=VIEW)
    assert mem.xz.shape[0] == 1
    t = 90 * dt
    for k in range(1, 15):  # back in view, not found again for 14 frames (0.93 s): still kept
        mem.add(np.zeros((0, 2)), t + k * dt, T_world_rig=facing, view=VIEW)
        assert mem.xz.shape[0] == 1, k
    mem.add(np.array([[0.01, 1.51]]), t + 15 * dt, T_world_rig=facing, view=VIEW)  # found again
    t += 15 * dt
    for k in range(1, 16):  # 1 s in view (15 frames) not seen again: kept; the 16th drops it
        mem.add(np.zeros((0, 2)), t + k * dt, T_world_rig=facing, view=VIEW)
    assert mem.xz.shape[0] == 1  # kept, counted from its last sight
    mem.add(np.zeros((0, 2)), t + 16 * dt, T_world_rig=facing, view=VIEW)
    assert mem.xz.shape[0] == 0  # what is gone from a place in view still leaves no ghost
    # what was in view, went out of view, and came back counts its time in view only, summed
    mem = ObstacleMemory(duration_s=20.0, view_timeout_s=1.0)
    mem.add(np.array([[0.0, 1.5]]), 0.0, T_world_rig=facing, view=VIEW)
    poses = [facing] * 10 + [away] * 30 + [facing] * 4 + [away] * 30 + [facing] * 2
    for k, T in enumerate(poses, 1):  # 0.67 s + 0.27 s + 0.13 s in view: more than 1 s at the last
        mem.add(np.zeros((0, 2)), k * dt, T_world_rig=T, view=VIEW)
        assert mem.xz.shape[0] == (0 if k == len(poses) else 1), k
