"""World frame: poses from odometry, equation (1), and the local obstacle map."""

import json
import math
import os
import threading

import numpy as np
import pytest

import quorumstereo as qs
from quorumstereo.locator import search_volume
from quorumstereo.obstacles import group_obstacles
from quorumstereo.result import LocateResult
from quorumstereo.worldmap import (LocalObstacleMap, MapConfig, PoseError, PoseStream, PoseTrack, matrix_to_quaternion,
                                   odom_pose_matrix, open_poses, parse_poses, points_to_world, pose_matrix,
                                   quaternion_to_matrix, read_poses)

RIG = qs.StereoRig.seed().scaled(320, 240)


# ---------------------------------------------------------------------- conventions
def test_pose_conventions():
    T = pose_matrix(1.0, 2.0, 0.0)
    np.testing.assert_allclose(T[:3, 2], [0, 0, 1])  # heading 0 faces world +z
    T = pose_matrix(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(T[:3, 2], [1, 0, 0], atol=1e-12)  # yaw +90 deg: forward is world +x
    np.testing.assert_allclose(T[:3, 1], [0, 1, 0])  # yaw about +y
    # planar odometry: x forward, y left, heading counter-clockwise
    np.testing.assert_allclose(odom_pose_matrix(2.0, 0.0, 0.0)[:3, 3], [0, 0, 2])
    np.testing.assert_allclose(odom_pose_matrix(0.0, 1.0, 0.0)[:3, 3], [-1, 0, 0])
    np.testing.assert_allclose(odom_pose_matrix(0, 0, math.pi / 2)[:3, 2], [-1, 0, 0], atol=1e-12)  # turned left


def test_equation_1():
    T = pose_matrix(0.5, 1.0, math.pi / 2)
    p = np.array([[0.0, 0.0, 2.0], [1.0, 0.2, 0.0]])
    # forward 2 m of a rig facing +x at (0.5, 1.0): x = 2.5; the rig's right (+x) is world -z
    np.testing.assert_allclose(points_to_world(p, T), [[2.5, 0.0, 1.0], [0.5, 0.2, 0.0]], atol=1e-12)
    with pytest.raises(ValueError, match=r"T_world_rig must be \(4, 4\)"):
        points_to_world(p, np.eye(3))


def test_quaternions_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quaternion_to_matrix(q)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(R)), R, atol=1e-12)
    with pytest.raises(PoseError, match="not a rotation quaternion"):
        quaternion_to_matrix([0, 0, 0, 0])


# ---------------------------------------------------------------------- odometry files
def test_read_csv_formats(tmp_path):
    f = tmp_path / "a.csv"
    f.write_text("# odometry\nt_ns,x,z,yaw\n0,0,0,0\n1000000000,0,1,0.5\n")
    tr = read_poses(f)
    assert len(tr) == 2
    np.testing.assert_array_equal(tr.pose_at(1_000_000_000), pose_matrix(0, 1, 0.5))
    mid = tr.pose_at(500_000_000)
    np.testing.assert_allclose(mid, pose_matrix(0, 0.5, 0.25), atol=1e-12)  # linear, spherical
    assert tr.pose_at(1_000_000_000 + 200_000_000) is None  # beyond the extrapolation window
    np.testing.assert_array_equal(tr.pose_at(-50_000_000), pose_matrix(0, 0, 0))

    f.write_text("time x y heading_deg\n0.0 0 0 0\n0.5 1.0 0.0 90\n")  # seconds, odometry convention
    T = read_poses(f).pose_at(500_000_000)
    np.testing.assert_allclose(T, odom_pose_matrix(1.0, 0.0, math.pi / 2), atol=1e-12)

    f.write_text("0 0 0 0\n100000000 0.1 0.0 0.0\n")  # no header: time, x, y, heading (ns)
    np.testing.assert_allclose(read_poses(f).pose_at(100_000_000)[:3, 3], [0, 0, 0.1])

    q = matrix_to_quaternion(pose_matrix(0, 0, 0.3)[:3, :3])
    f.write_text(f"0.0,1,2,3,{q[0]},{q[1]},{q[2]},{q[3]}\n")  # 3D: time (s), x y z, quaternion
    np.testing.assert_allclose(read_poses(f).pose_at(0), pose_matrix(1, 3, 0.3, y_m=2), atol=1e-12)


def test_read_json_lines(tmp_path):
    f = tmp_path / "p.jsonl"
    T = pose_matrix(0.25, -1.0, 0.1)
    lines = [json.dumps({"t_ns": 0, "T_world_rig": T.tolist()}),
             json.dumps({"t": 0.1, "position": [0, 0, 1], "orientation": [0, 0, 0, 1]}),
             json.dumps({"t_ns": 200000000, "x": 1.0, "y": 0.0, "heading": 0.0})]
    f.write_text("\n".join(lines) + "\n")
    tr = read_poses(f)
    np.testing.assert_array_equal(tr.pose_at(0), T)  # bit for bit at a pose's own time
    np.testing.assert_allclose(tr.pose_at(100_000_000)[:3, 3], [0, 0, 1])
    np.testing.assert_allclose(tr.pose_at(200_000_000)[:3, 3], [0, 0, 1])


@pytest.mark.parametrize("text, match", [
    ("t_ns,x,z,yaw\n0,0,0\n", "3 fields but the header has 4"),
    ("x,z,yaw\n0,0,0\n", "names no time column"),
    ("0 1 2\n", "expected 4 fields"),
    ("t_ns,x,z,yaw\n5,0,0,0\n4,0,0,0\n", "pose times must increase"),
    ('{"t_ns": 0, "T_world_rig": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}\n', "not a rigid transform"),
    ('{"t_ns": 0, "a": 1}\n', "no pose"),
    ("t_ns,x,z,yaw\n0,0,zero,0\n", "z is not a number"),
])
def test_bad_pose_files(tmp_path, text, match):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(PoseError, match=match):
        read_poses(f)


def test_missing_or_empty_pose_file(tmp_path):
    with pytest.raises(PoseError, match="pose file not found"):
        open_poses(tmp_path / "nope.csv")
    (tmp_path / "e.csv").write_text("# nothing\n")
    with pytest.raises(PoseError, match="no poses"):
        read_poses(tmp_path / "e.csv")


def test_pose_stream_from_a_pipe():
    r, w = os.pipe()
    rf, wf = os.fdopen(r, "r"), os.fdopen(w, "w")
    stream = PoseStream(rf, name="pipe", wait_s=2.0)

    def writer():
        wf.write("t_ns,x,z,yaw\n0,0,0,0\n")
        wf.flush()
        wf.write("100000000,0,0.1,0\n")
        wf.close()

    threading.Thread(target=writer).start()
    T = stream.pose_at(50_000_000)  # waits for a pose at or after the frame
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.05])
    stream._thread.join(2.0)
    assert stream.finished and stream.error is None and len(stream) == 2


# ---------------------------------------------------------------------- the map
def fake_result(points, rig=RIG):
    pts = np.asarray(points, float).reshape(-1, 3)
    uv, disp = rig.project(pts)
    fit = np.full(len(pts), 0.9)
    ids, obstacles, on_floor = group_obstacles(pts, uv, fit, mount_height_m=rig.mount_height_m)
    return LocateResult(points=pts, uv=uv, disparity=disp, fitness=fit, obstacle=ids, obstacles=obstacles,
                        rig=rig, volume=search_volume(rig, qs.LocatorConfig()), config={}, timing_ms={},
                        on_floor=on_floor)


def scene_points(rng, box_x, *, box_z=1.3, n_box=40, n_wall=150, n_floor=80):
    """A box front face (0.4 wide, 0.5 high) at (box_x, box_z) before a wall at z = 2.9, and the
    floor; points hidden by the box are dropped (rig at the origin, rig frame)."""
    wall = np.stack([rng.uniform(-1.2, 1.2, n_wall), rng.uniform(-0.45, 0.6, n_wall), np.full(n_wall, 2.9)], 1)
    floor = np.stack([rng.uniform(-1.0, 1.0, n_floor), np.full(n_floor, -0.5), rng.uniform(0.8, 2.8, n_floor)], 1)
    pts = [wall, floor]
    if box_x is not None:
        box = np.stack([rng.uniform(box_x - 0.2, box_x + 0.2, n_box), rng.uniform(-0.4, 0.0, n_box),
                        np.full(n_box, box_z)], 1)
        pts.append(box)
    p = np.vstack(pts)
    if box_x is not None:  # occlusion by the box
        s = box_z / p[:, 2]
        hidden = (p[:, 2] > box_z + 0.01) & (np.abs(p[:, 0] * s - box_x) < 0.2) & (p[:, 1] * s < 0.0) & \
            (p[:, 1] * s > -0.5)
        p = p[~hidden]
    return p


def test_map_sees_the_box_and_a_moved_box_leaves_no_ghost():
    rng = np.random.default_rng(1)
    m = LocalObstacleMap()
    T = np.eye(4)
    for k in range(10):
        m.update(fake_result(scene_points(rng, 0.0)), T, k * 33_333_333)
    assert m.occupied_near(0.0, 1.35, 0.15)
    assert m.occupied_near(0.0, 2.95, 0.15)  # the wall
    assert not m.occupied_near(-0.7, 1.3, 0.15)  # free floor
    for k in range(10, 25):  # the box was moved 0.7 m to the right
        m.update(fake_result(scene_points(rng, 0.7)), T, k * 33_333_333)
    assert m.occupied_near(0.7, 1.35, 0.15)
    assert not m.occupied_near(0.0, 1.35, 0.2), "the moved box left a ghost"
    assert m.occupied_near(0.0, 2.95, 0.15)


def test_map_in_the_world_frame_as_the_robot_drives():
    """The robot drives towards a box that stands still: the box stays in the same world cells."""
    rng = np.random.default_rng(2)
    m = LocalObstacleMap()
    for k in range(15):
        dz = 0.02 * k
        T = pose_matrix(0.0, dz, 0.0)
        pts = scene_points(rng, 0.3, box_z=1.5 - dz)
        pts = pts[pts[:, 2] < 2.9 - dz + 1e-9]  # the wall is fixed in the world too
        m.update(fake_result(pts), T, k * 33_333_333)
    assert m.occupied_near(0.3, 1.55, 0.15)
    occ = m.occupied()
    box_cells = occ[(np.abs(occ[:, 0] - 0.3) < 0.35) & (occ[:, 1] < 2.0)]
    assert box_cells.size and np.all(np.abs(box_cells[:, 1] - 1.5) < 0.25)


def test_evidence_fades_when_not_seen():
    rng = np.random.default_rng(3)
    m = LocalObstacleMap(MapConfig(half_life_s=0.5))
    m.update(fake_result(scene_points(rng, 0.0, n_wall=0, n_floor=0)), np.eye(4), 0)
    v0 = m.value_at(0.0, 1.35)
    assert v0 > 0
    away = pose_matrix(0.0, 0.0, math.pi)  # looks the other way: the box is behind
    empty = fake_result(np.zeros((0, 3)))
    m.update(empty, away, 500_000_000)
    assert m.value_at(0.0, 1.35) == pytest.approx(v0 / 2, rel=1e-5)
    m.update(empty, away, 1_500_000_000)
    assert m.value_at(0.0, 1.35) == pytest.approx(v0 / 8, rel=1e-5)


def test_map_scrolls_with_the_robot():
    rng = np.random.default_rng(4)
    m = LocalObstacleMap(MapConfig(half_life_s=1e9, size_m=8.0))
    m.update(fake_result(scene_points(rng, 0.0, n_wall=0, n_floor=0)), np.eye(4), 0)
    v = m.value_at(0.0, 1.35)
    origin = m.origin.copy()
    empty = fake_result(np.zeros((0, 3)))
    for k, z in enumerate((-1.0, -2.0, -2.5)):
        m.update(empty, pose_matrix(0.0, z, math.pi), (k + 1) * 10**8)  # backing away, facing -z
    assert not np.allclose(m.origin, origin)  # recentred
    assert m.value_at(0.0, 1.35) == pytest.approx(v)
    doc = m.to_dict()
    json.dumps(doc, allow_nan=False)
    assert doc["occupied"] == len(doc["cells"]) > 0
    img = m.to_image(scale_px=2, T_world_rig=pose_matrix(0.0, -2.5, math.pi))
    assert img.shape == (160, 160, 3) and img.dtype == np.uint8


def test_map_bad_input():
    with pytest.raises(ValueError, match="resolution_m must be a positive number"):
        MapConfig(resolution_m=0)
    with pytest.raises(ValueError, match="miss_factor must be in"):
        MapConfig(miss_factor=2.0)
    m = LocalObstacleMap()
    with pytest.raises(ValueError, match=r"finite \(4, 4\)"):
        m.update(fake_result(np.zeros((0, 3))), np.eye(3))
    with pytest.raises(ValueError, match="mount height"):
        m.update(fake_result(np.zeros((0, 3)), rig=RIG.with_mount_height(None)), np.eye(4))


def test_pose_track_direct():
    tr = PoseTrack(max_extrapolation_ns=0)
    assert tr.pose_at(0) is None
    tr.add(0, pose_matrix(0, 0, 0))
    tr.add(0, pose_matrix(0, 1, 0))  # the same time replaces
    assert len(tr) == 1 and tr.pose_at(1) is None
    np.testing.assert_array_equal(tr.pose_at(0), pose_matrix(0, 1, 0))
    parse_poses(["t_ns,x,z,yaw", "10,0,2,0"], track=tr)
    np.testing.assert_allclose(tr.pose_at(5)[:3, 3], [0, 0, 1.5])


def test_unseen_cells_in_view_fade_but_hidden_ones_stay():
    """No background behind the box (nothing for rays to clear with): the cells it left fade
    because they are in view and get no point; cells hidden behind a nearer box do not."""
    rng = np.random.default_rng(5)
    cfg = MapConfig(half_life_s=1e9)
    m = LocalObstacleMap(cfg)
    for k in range(10):
        m.update(fake_result(scene_points(rng, 0.0, n_wall=0, n_floor=0)), np.eye(4), k * 33_333_333)
    for k in range(10, 25):
        m.update(fake_result(scene_points(rng, 0.7, n_wall=0, n_floor=0)), np.eye(4), k * 33_333_333)
    assert not m.occupied_near(0.0, 1.35, 0.2) and m.occupied_near(0.7, 1.35, 0.2)

    m = LocalObstacleMap(cfg)
    far = lambda: scene_points(rng, 0.0, box_z=2.2, n_wall=0, n_floor=0)  # noqa: E731
    for k in range(10):
        m.update(fake_result(far()), np.eye(4), k * 33_333_333)
    for k in range(10, 25):  # a wider box comes in front of it and hides it
        near = np.stack([rng.uniform(-0.4, 0.4, 60), rng.uniform(-0.45, 0.1, 60), np.full(60, 1.2)], 1)
        m.update(fake_result(near), np.eye(4), k * 33_333_333)
    assert m.occupied_near(0.0, 2.25, 0.15) and m.occupied_near(0.0, 1.25, 0.15)


def _clear_rays_numpy(xz, height, cam_x, cam_z, h_cam, ox, oz, res, margin, top_m):
    """The slow, obvious version of ``worldmap._clear_rays``: every ray sampled at once."""
    n = top_m.shape[0]
    cleared = np.zeros((n, n), bool)
    d = xz - np.array([cam_x, cam_z])
    length = np.hypot(d[:, 0], d[:, 1])
    step = 0.5 * res
    n_s = int(np.ceil(max(float(length.max()), step) / step))
    f = (np.arange(1, n_s + 1) * step)[None, :] / np.maximum(length[:, None], 1e-9)
    valid = (f * length[:, None]) <= (length[:, None] - margin)
    sx = (cam_x + f * d[:, :1])[valid]
    sz = (cam_z + f * d[:, 1:2])[valid]
    sh = (h_cam + f * (height[:, None] - h_cam))[valid]
    ix = np.floor((sx - ox) / res).astype(np.int64)
    iz = np.floor((sz - oz) / res).astype(np.int64)
    ok = (ix >= 0) & (ix < n) & (iz >= 0) & (iz < n)
    ix, iz, sh = ix[ok], iz[ok], sh[ok]
    passes = sh <= top_m[iz, ix] + np.float32(0.05)
    cleared[iz[passes], ix[passes]] = True
    return cleared


@pytest.mark.parametrize("chunk", [1, 7, 64])
def test_clear_rays_kernel_matches_the_numpy_version(chunk):
    from quorumstereo.worldmap import _clear_rays

    rng = np.random.default_rng(3)
    n, res = 60, 0.1
    for trial in range(5):
        top = np.zeros((n, n), np.float32)
        top[rng.integers(0, n, 300), rng.integers(0, n, 300)] = rng.uniform(0.0, 1.0, 300).astype(np.float32)
        xz = np.column_stack([rng.uniform(-4.0, 4.0, 200), rng.uniform(-1.0, 7.0, 200)])
        xz[0] = (0.3, 0.2)  # a point straight below the camera: a ray of length 0
        height = rng.uniform(-0.1, 1.5, 200)
        args = (xz, height, 0.3, 0.2, 0.5, -3.0, -2.0, res, 0.15 * trial)
        got = np.zeros((n, n), bool)
        _clear_rays(*args, top, got, np.empty((3, chunk)))
        want = _clear_rays_numpy(*args, top)
        np.testing.assert_array_equal(got, want)
        assert want.sum() > 50  # rays cross the map: the comparison is not vacuous


def _update_numpy(m, result, T_world_rig, t_ns=None):
    """The slow, obvious ``LocalObstacleMap.update`` (whole-grid numpy, ``_clear_rays_numpy``)
    on the map ``m``; returns how many cells the rays cleared and how many missed."""
    cfg = m.config
    T = np.asarray(T_world_rig, dtype=np.float64)
    h_cam = m.mount_height_m if m.mount_height_m is not None else result.rig.mount_height_m
    floor_y = T[1, 3] - h_cam
    cam = T[:3, 3]
    m._recentre(cam[0], cam[2])
    factor = cfg.decay_per_frame
    if t_ns is not None and m._last_t is not None and t_ns > m._last_t:
        factor *= 0.5 ** ((t_ns - m._last_t) * 1e-9 / cfg.half_life_s)
    if t_ns is not None:
        m._last_t = int(t_ns)
    if factor != 1.0:
        m.evidence *= np.float32(factor)
    m.frames += 1
    pts = np.asarray(result.points, dtype=np.float64)
    finite = np.all(np.isfinite(pts), axis=1)
    pts = pts[finite]
    obstacle = np.asarray(result.obstacle)[finite] >= 0
    pw = points_to_world(pts, T)
    height = pw[:, 1] - floor_y
    xz = pw[:, [0, 2]]
    hit = np.zeros((m.n, m.n), bool)
    if obstacle.any():
        ix, iz, ok = m._cells(xz[obstacle])
        ix, iz, h = ix[ok], iz[ok], height[obstacle][ok]
        np.add.at(m.evidence, (iz, ix), np.float32(cfg.hit_weight))
        np.maximum.at(m.top_m, (iz, ix), h.astype(np.float32))
        hit[iz, ix] = True
    np.minimum(m.evidence, np.float32(cfg.max_evidence), out=m.evidence)
    cleared = np.zeros((m.n, m.n), bool)
    if pts.shape[0]:
        cleared = _clear_rays_numpy(xz, height, float(cam[0]), float(cam[2]), float(h_cam), float(m.origin[0]),
                                    float(m.origin[1]), float(cfg.resolution_m), float(cfg.clear_margin_m), m.top_m)
        cleared &= ~hit
        m.evidence[cleared] *= np.float32(cfg.free_factor)
    cand = (m.evidence >= 0.5 * cfg.occupied_threshold) & ~hit & ~cleared
    n_miss = 0
    if cand.any():
        iz, ix = np.nonzero(cand)
        xs, zs = m.cell_centres()
        cw = np.stack([xs[ix], floor_y + 0.5 * m.top_m[iz, ix], zs[iz]], axis=1)
        cr = (cw - T[:3, 3]) @ T[:3, :3]
        rig = result.rig
        z_lo, z_hi = result.volume.z_m
        with np.errstate(divide="ignore", invalid="ignore"):
            uv, _ = rig.project(cr)
            ur = rig.project_right(cr)
        b = cfg.border_margin_px
        inview = (cr[:, 2] > z_lo) & (cr[:, 2] < z_hi - cfg.resolution_m) & rig.in_view(uv, b) & rig.in_view(ur, b)
        if result.volume.x_m is not None:
            inview &= (cr[:, 0] > result.volume.x_m[0]) & (cr[:, 0] < result.volume.x_m[1])
        if inview.any() and pts.shape[0]:
            sel_i = np.flatnonzero(inview)
            c = cr[sel_i]
            half = 0.5 * cfg.resolution_m
            zc = np.maximum(c[:, 2], 1e-3)
            u0 = rig.fx * (c[:, 0] - half + 0.5 * rig.baseline_m) / zc + rig.cx0
            u1 = rig.fx * (c[:, 0] + half + 0.5 * rig.baseline_m) / zc + rig.cx0
            y_top = c[:, 1] + 0.5 * m.top_m[iz[sel_i], ix[sel_i]]
            y_bot = c[:, 1] - 0.5 * m.top_m[iz[sel_i], ix[sel_i]]
            v0 = rig.cy0 - rig.fy * y_top / zc
            v1 = rig.cy0 - rig.fy * y_bot / zc
            puv = np.asarray(result.uv, dtype=np.float64)[finite]
            pz = pts[:, 2]
            hidden = ((puv[None, :, 0] >= u0[:, None] - 2) & (puv[None, :, 0] <= u1[:, None] + 2)
                      & (puv[None, :, 1] >= v0[:, None] - 2) & (puv[None, :, 1] <= v1[:, None] + 2)
                      & (pz[None, :] < zc[:, None] - 1.5 * cfg.resolution_m)).any(axis=1)
            inview[sel_i[hidden]] = False
        m.evidence[iz[inview], ix[inview]] *= np.float32(cfg.miss_factor)
        n_miss = int(inview.sum())
    m.top_m[m.evidence < 0.05] = 0.0
    return int(cleared.sum()), n_miss


@pytest.mark.parametrize("cfg, x_limits", [
    (MapConfig(), True),
    # a small map (its candidate list overflows), a threshold float32 rounds, no margins, no time
    (MapConfig(size_m=4.0, occupied_threshold=0.7, clear_margin_m=0.0, border_margin_px=0.0, miss_factor=0.6), False),
])
def test_map_update_matches_the_numpy_version(cfg, x_limits):
    """The kernels of ``update`` against the whole-grid numpy version, bit for bit, after every
    frame of a robot that drives, turns and jumps past boxes that come and go; some points are
    not finite and a block of cells is made occupied behind the map's back."""
    from dataclasses import replace as dc_replace

    from quorumstereo.result import SearchVolume

    rng = np.random.default_rng(11)
    fast, slow = LocalObstacleMap(cfg), LocalObstacleMap(cfg)
    x, z, yaw = 0.0, 0.0, 0.0
    n_miss = n_cleared = 0
    for k in range(40):
        boxes = [scene_points(rng, bx, box_z=bz, n_box=int(rng.integers(20, 120)), n_wall=int(rng.integers(0, 250)),
                              n_floor=int(rng.integers(0, 120)))
                 for bx, bz in rng.uniform([-0.8, 0.8], [0.8, 2.6], (int(rng.integers(0, 3)), 2))]
        pts = np.vstack(boxes + [np.zeros((0, 3))])
        res = fake_result(pts)
        if k % 5 == 2 and len(res):  # rows that are not finite
            bad = rng.random(len(res)) < 0.1
            p, uv = res.points.copy(), res.uv.copy()
            p[bad, int(rng.integers(0, 3))] = rng.choice([np.nan, np.inf, -np.inf])
            uv[bad] = np.nan
            res = dc_replace(res, points=p, uv=uv)
        if not x_limits:
            res = dc_replace(res, volume=SearchVolume(x_m=None, y_m=None, z_m=res.volume.z_m))
        x, z, yaw = x + 0.05 * math.sin(yaw), z + 0.05 * math.cos(yaw), yaw + rng.uniform(-0.1, 0.1)
        if k == 25:
            x += 3.0  # a jump: the map scrolls
        T = pose_matrix(x, z, yaw)
        t_ns = None if (k % 7 == 3 or not x_limits) else k * 33_333_333
        if k == 30:  # occupied cells in front of the robot, nothing there: many candidates
            c = fast.n // 2
            for m in (fast, slow):  # some right at the threshold (a candidate: numpy compares in float32)
                m.evidence[c:c + 14, c - 15:c + 15] = 2.0
                m.evidence[c + 12:c + 14, c - 15:c + 15] = np.float32(0.5 * cfg.occupied_threshold)
        fast.update(res, T, t_ns)
        cleared, missed = _update_numpy(slow, res, T, t_ns)
        for got, want in ((fast.evidence, slow.evidence), (fast.top_m, slow.top_m)):
            np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32), err_msg=f"frame {k}")
        np.testing.assert_array_equal(fast.origin, slow.origin)
        assert fast.frames == slow.frames and fast._last_t == slow._last_t
        n_cleared += cleared
        n_miss += missed
    # not vacuous: misses, clearing, a candidate list that overflowed its first room
    assert n_miss > 20 and n_cleared > 20
    assert fast._cand.shape[0] > 4 * fast.n
