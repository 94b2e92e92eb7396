"""Obstacle tracking: ids across frames, velocities, hysteresis, and scoring against truth."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

import quorumstereo as qs
from quorumstereo.locator import search_volume
from quorumstereo.obstacles import group_obstacles
from quorumstereo.result import LocateResult
from quorumstereo.sequences import FrameTruth, ObstacleState, make_sequence
from quorumstereo.tracking import (ObstacleTracker, TrackerConfig, match_tracks_to_truth, score_tracking,
                                  share_in_view)
from quorumstereo.worldmap import pose_matrix

RIG = qs.StereoRig.seed().scaled(320, 240)
DT_NS = 33_333_333


def box_points(rng, centre_xz, size=(0.4, 0.5, 0.4), n=40, floor_y=-0.5):
    """Points on the front face (nearest z) of a box standing on the floor, rig frame."""
    cx, cz = centre_xz
    w, h, d = size
    x = rng.uniform(cx - w / 2, cx + w / 2, n)
    y = rng.uniform(floor_y + 0.1, floor_y + h, n)
    z = np.full(n, cz - d / 2) + rng.normal(0, 0.003, n)
    return np.stack([x, y, z], axis=1)


def fake_result(points, rig=RIG):
    """A LocateResult built by construction from rig-frame points."""
    pts = np.asarray(points, float).reshape(-1, 3)
    uv, disp = rig.project(pts)
    fit = np.full(len(pts), 0.9)
    ids, obstacles, on_floor = group_obstacles(pts, uv, fit, mount_height_m=rig.mount_height_m)
    return LocateResult(points=pts, uv=uv, disparity=disp, fitness=fit, obstacle=ids, obstacles=obstacles,
                        rig=rig, volume=search_volume(rig, qs.LocatorConfig()), config={}, timing_ms={},
                        on_floor=on_floor)


def test_ids_persist_and_velocity_is_estimated():
    rng = np.random.default_rng(0)
    trk = ObstacleTracker(TrackerConfig(confirm_points=None))  # two hits confirm, whatever the size
    v = np.array([0.3, -0.5])  # m/s: towards the robot and to the right
    for k in range(40):
        t = k * DT_NS * 1e-9
        a = box_points(rng, (-0.6 + v[0] * t, 2.6 + v[1] * t))
        b = box_points(rng, (0.7, 2.0))  # standing still
        tracks = trk.update(fake_result(np.vstack([a, b])), k * DT_NS)
        if k == 0:
            assert tracks == []  # tentative: not reported yet
            assert [t.state for t in trk.all_tracks()] == ["tentative", "tentative"]
            assert all(t.id == -1 for t in trk.all_tracks())
        else:
            assert len(tracks) == 2 and {t.state for t in tracks} == {"confirmed"}
    by_x = sorted(tracks, key=lambda t: t.front_rig[0])
    assert [t.id for t in by_x] == [0, 1] or [t.id for t in by_x] == [1, 0]
    assert trk.ids_issued == 2  # never a new id: the same two obstacles all along
    moving, still = by_x
    assert moving.frame == "rig"
    assert abs(moving.velocity_world[0] - v[0]) < 0.05 and abs(moving.velocity_world[2] - v[1]) < 0.05
    assert moving.speed == pytest.approx(math.hypot(*v), abs=0.05)
    assert np.hypot(still.velocity_world[0], still.velocity_world[2]) < 0.05
    t_end = 39 * DT_NS * 1e-9
    assert moving.nearest_distance == pytest.approx(2.6 + v[1] * t_end - 0.2, abs=0.01)
    assert moving.hits == 40 and moving.misses == 0 and moving.age == 40
    assert moving.velocity_sigma < 0.1
    assert moving.obstacles and moving.last_seen_ns == 39 * DT_NS


def test_hysteresis_lost_then_deleted_and_no_flicker():
    rng = np.random.default_rng(1)
    cfg = TrackerConfig(max_misses=3)
    trk = ObstacleTracker(cfg)
    for k in range(5):
        trk.update(fake_result(box_points(rng, (0.0, 1.5))), k * DT_NS)
    empty = fake_result(np.zeros((0, 3)))
    states = []
    for k in range(5, 10):
        tracks = trk.update(empty, k * DT_NS)
        states.append([(t.id, t.state, t.misses) for t in tracks])
    # lost (reported, coasting) for max_misses frames, then gone
    assert states[:3] == [[(0, "lost", 1)], [(0, "lost", 2)], [(0, "lost", 3)]]
    assert states[3:] == [[], []]
    # the obstacle comes back: a new id (the old track was deleted)
    for k in range(10, 12):
        tracks = trk.update(fake_result(box_points(rng, (0.0, 1.5))), k * DT_NS)
    assert [t.id for t in tracks] == [1]


def test_one_missed_frame_keeps_the_id():
    rng = np.random.default_rng(2)
    trk = ObstacleTracker()
    ids = []
    for k in range(20):
        pts = box_points(rng, (0.2, 1.8 - 0.5 * k * DT_NS * 1e-9)) if k % 4 != 3 else np.zeros((0, 3))
        ids.append([t.id for t in trk.update(fake_result(pts), k * DT_NS)])
    assert all(i == [0] for i in ids[1:])


def test_a_one_frame_blob_is_never_reported():
    rng = np.random.default_rng(3)
    trk = ObstacleTracker()
    for k in range(10):
        pts = [box_points(rng, (0.0, 2.0))]
        if k == 4:
            pts.append(box_points(rng, (-0.9, 1.2), n=6))  # a spurious blob, one frame only
        tracks = trk.update(fake_result(np.vstack(pts)), k * DT_NS)
        # the box's 40 points confirm it at first sight; the blob's 6 never confirm it alone
        assert [t.id for t in tracks] == [0]
    assert trk.ids_issued == 1


def test_a_strong_first_sight_confirms_at_once():
    rng = np.random.default_rng(11)
    for n, cfg, first in [(40, TrackerConfig(), [0]), (10, TrackerConfig(), []),
                          (40, TrackerConfig(confirm_points=None), []), (10, TrackerConfig(confirm_points=8), [0])]:
        trk = ObstacleTracker(cfg)
        ids = [[t.id for t in trk.update(fake_result(box_points(rng, (0.2, 1.5), n=n)), k * DT_NS)]
               for k in range(3)]
        assert ids == [first, [0], [0]], (n, cfg.confirm_points)
    with pytest.raises(ValueError, match="confirm_points must be a positive integer or None"):
        TrackerConfig(confirm_points=0)


def test_fragments_of_one_obstacle_make_one_track():
    rng = np.random.default_rng(4)
    trk = ObstacleTracker()
    for k in range(8):
        p = box_points(rng, (0.0, 2.0), size=(1.0, 0.5, 0.4), n=60)
        if k >= 3:  # from frame 3 on the face comes in two groups, 0.4 m apart
            p = p[np.abs(p[:, 0]) > 0.2]
        res = fake_result(p)
        if k >= 3:
            assert len(res.obstacles) == 2
        tracks = trk.update(res, k * DT_NS)
    assert [t.id for t in tracks] == [0] and len(tracks[0].obstacles) == 2
    assert trk.ids_issued == 1


def test_world_frame_with_poses_gives_ground_velocity():
    """A box standing in the world, seen from a rig driving at 0.5 m/s: still in the world,
    coming closer in the rig frame."""
    rng = np.random.default_rng(5)
    box_world = np.array([0.3, 2.5])
    trk_w, trk_r = ObstacleTracker(), ObstacleTracker()
    for k in range(30):
        T = pose_matrix(0.0, 0.5 * k * DT_NS * 1e-9, 0.0)
        centre_rig = box_world - np.array([T[0, 3], T[2, 3]])
        res = fake_result(box_points(rng, centre_rig))
        w = trk_w.update(res, k * DT_NS, T_world_rig=T)
        r = trk_r.update(res, k * DT_NS)
    assert w[0].frame == "world" and r[0].frame == "rig"
    assert np.hypot(w[0].velocity_world[0], w[0].velocity_world[2]) < 0.05
    assert r[0].velocity_world[2] == pytest.approx(-0.5, abs=0.05)
    np.testing.assert_allclose(w[0].front_world[[0, 2]], [0.3, 2.3], atol=0.06)
    np.testing.assert_allclose(w[0].front_rig, r[0].front_rig, atol=0.02)


def test_track_to_dict_is_strict_json():
    rng = np.random.default_rng(6)
    trk = ObstacleTracker()
    for k in range(3):
        tracks = trk.update(fake_result(box_points(rng, (0.0, 1.5))), k * DT_NS)
    d = tracks[0].to_dict()
    text = json.dumps(d, allow_nan=False)
    assert json.loads(text)["id"] == 0
    assert d["front_world"] is None and d["state"] == "confirmed" and len(d["velocity"]) == 3


def test_bad_input():
    with pytest.raises(ValueError, match="confirm_hits must be a positive integer"):
        TrackerConfig(confirm_hits=0)
    with pytest.raises(ValueError, match="gate_m must be a positive number"):
        TrackerConfig(gate_m=-1.0)
    with pytest.raises(ValueError, match="unknown TrackerConfig fields: nope"):
        TrackerConfig().replace(nope=1)
    trk = ObstacleTracker()
    empty = fake_result(np.zeros((0, 3)))
    trk.update(empty, 10)
    with pytest.raises(ValueError, match="timestamps must not go back"):
        trk.update(empty, 5)
    with pytest.raises(TypeError, match="t_ns must be an integer"):
        trk.update(empty, 1.5)
    with pytest.raises(ValueError, match=r"T_world_rig must be a finite \(4, 4\)"):
        trk.update(empty, 20, T_world_rig=np.eye(3))
    # a pose that is not finite: refused before anything changes
    rng = np.random.default_rng(2)
    trk = ObstacleTracker()
    trk.update(fake_result(box_points(rng, (0.0, 1.5))), 0, T_world_rig=np.eye(4))
    before = [t.to_dict() for t in trk.all_tracks()]
    bad = np.eye(4)
    bad[0, 3] = np.nan
    with pytest.raises(ValueError, match=r"T_world_rig must be a finite \(4, 4\) matrix, got non-finite"):
        trk.update(fake_result(box_points(rng, (0.0, 1.4))), DT_NS, T_world_rig=bad)
    assert [t.to_dict() for t in trk.all_tracks()] == before and trk.frames == 1
    tracks = trk.update(fake_result(box_points(rng, (0.0, 1.5))), DT_NS, T_world_rig=np.eye(4))
    assert [(t.id, t.hits) for t in tracks] == [(0, 2)]


def test_many_obstacles_grow_the_tracker_and_keep_their_ids():
    """More obstacles than the tracker first makes room for (8 tracks, 4 obstacles a frame,
    256 points): the arrays grow, every track keeps its id and place, and those missed for a
    while come back under their ids."""
    rng = np.random.default_rng(21)
    rig = qs.StereoRig.seed()
    centres = [(x, z) for z, xs in ((1.6, (-0.6, 0.0, 0.6)), (2.3, (-1.0, -0.3, 0.4, 1.1)),
                                    (3.0, (-1.2, -0.4, 0.4, 1.2))) for x in xs]
    trk = ObstacleTracker()
    first = {}
    for k in range(6):
        boxes = centres if k < 3 or k == 5 else centres[:2]
        res = fake_result(np.vstack([box_points(rng, c, size=(0.2, 0.5, 0.2), n=30) for c in boxes]), rig=rig)
        tracks = trk.update(res, k * DT_NS)
        if k in (1, 2, 5):
            assert len(tracks) == len(res.obstacles) == len(centres) > 8
            assert all(t.state == "confirmed" for t in tracks)
            for t in tracks:
                x, z = first.setdefault(t.id, (t.front_rig[0], t.nearest_distance))
                assert abs(t.front_rig[0] - x) < 0.05 and abs(t.nearest_distance - z) < 0.02
        if k in (3, 4):
            assert sum(t.state == "confirmed" for t in tracks) == 2 and len(tracks) == len(centres)
    assert trk.ids_issued == len(centres)


# ---------------------------------------------------------------------- scoring
def _truth(k, z, visible=True, oid=0):
    o = ObstacleState(id=oid, kind="box", position_world=(0.0, -0.5, z + 0.2), velocity_world=(0.0, 0.0, -0.5),
                      velocity_rig=(0.0, 0.0, -0.5), nearest_z_m=z, nearest_visible_z_m=z if visible else math.inf,
                      n_pixels=1000 if visible else 0, n_pixels_both=1000 if visible else 0,
                      bbox_min_rig=(-0.2, -0.5, z), bbox_max_rig=(0.2, 0.0, z + 0.4))
    return FrameTruth(index=k, t_ns=k * DT_NS, T_world_rig=np.eye(4), rig_velocity_world=(0.0, 0.0, 0.0),
                      rig_yaw_rate_rad_s=0.0, obstacles=(o,))


def test_score_tracking_by_construction():
    rng = np.random.default_rng(7)
    trk = ObstacleTracker(TrackerConfig(confirm_points=None))  # two hits confirm
    frames = []
    for k in range(30):
        z = 1.8 - 0.5 * k * DT_NS * 1e-9
        visible = k >= 2  # appears at frame 2
        pts = box_points(rng, (0.0, z + 0.2)) if visible else np.zeros((0, 3))
        frames.append((trk.update(fake_result(pts), k * DT_NS), _truth(k, z, visible)))
    sc = score_tracking(frames, min_pixels=100)
    assert sc.frames == 30 and sc.visible == 28
    assert sc.latency_frames == {0: 2}  # seen at frame 2, confirmed at frame 3
    assert sc.latency_near_max == 2 and sc.never_found == 0
    assert sc.matched == 27 and sc.id_persistence == 1.0 and sc.id_switches == 0
    assert sc.distance_error_median < 0.01
    assert sc.velocity_error_median < 0.1 and 0 < sc.velocity_scored_share <= 1
    json.dumps(sc.to_dict(), allow_nan=False)


def test_score_counts_id_switches():
    """A track replaced by another one halfway: persistence is the share of the main id."""
    from quorumstereo.tracking import Track

    def tr(i):
        return Track(id=i, state="confirmed", nearest_distance=1.5, nearest_distance_measured=1.5,
                     front_rig=np.array([0.0, 0.0, 1.5]), front_world=None, centroid_rig=np.array([0.0, -0.2, 1.6]),
                     centroid_world=None, velocity_world=np.zeros(3), velocity_sigma=1.0, frame="rig",
                     bbox_min=np.zeros(3), bbox_max=np.zeros(3), n_points=10, age=1, hits=1, misses=0,
                     first_seen_ns=0, last_seen_ns=0)
    frames = [([tr(0 if k < 6 else 1)], _truth(k, 1.5)) for k in range(10)]
    sc = score_tracking(frames, min_pixels=100)
    assert sc.id_persistence == pytest.approx(0.6) and sc.id_switches == 1
    assert match_tracks_to_truth([tr(3)], _truth(0, 1.5))[0].id == 3
    assert match_tracks_to_truth([tr(3)], _truth(0, 2.5)) == {}  # outside the box


# ---------------------------------------------------------------------- on a rendered sequence
def _track_rendered(spec):
    """Locator and tracker over a rendered sequence: ``(frames, tracker, score)``."""
    loc, trk = qs.Locator(spec.rig), ObstacleTracker()
    frames = []
    for pair, truth in spec.frames():
        res = loc.update(pair.left, pair.right, truth.t_ns)
        frames.append((trk.update(res, truth.t_ns), truth))
    return frames, trk, score_tracking(frames, image_size=(RIG.width, RIG.height))


def test_tracks_an_approaching_box_on_a_rendered_sequence():
    """The box comes at 0.5 m/s from 2.6 m (paper's rig at 320x240, 30 fps, 30 frames)."""
    frames, trk, sc = _track_rendered(make_sequence("approach", rig=RIG, frames=30))
    assert sc.latency_frames[0] <= 3
    assert sc.id_persistence >= 0.95 and trk.ids_issued == 1
    assert sc.distance_error_median <= 0.02
    assert sc.velocity_error_median <= 0.1
    last = frames[-1][0][0]
    assert last.velocity_world[2] == pytest.approx(-0.5, abs=0.1)


def test_a_box_crossing_in_from_the_side_is_confirmed_within_three_frames():
    """The box enters the stereo view from the left at 1.5-1.9 m (320x240, 30 fps): the entry
    immigrants crowd the narrow strip where it shows first (with 48 px strips: 4 frames)."""
    _, _, sc = _track_rendered(make_sequence("crossing", rig=RIG, frames=30, seed=0))
    assert sc.latency_near_max is not None and sc.latency_near_max <= 3
    assert sc.id_persistence >= 0.95 and sc.distance_error_median <= 0.02


# ---------------------------------------------------------------------- out of view, cut by a border
def _face_points(rng, x0, x1, z, n=60, floor_y=-0.5):
    """Points on a vertical face ``x0..x1`` at depth ``z`` standing on the floor (world frame)."""
    return np.stack([rng.uniform(x0, x1, n), rng.uniform(floor_y + 0.1, floor_y + 0.5, n), np.full(n, z)], axis=1)


def _matchable(points_rig, margin=12):
    """The points a colony could match: inside both images by ``margin`` pixels."""
    uv, d = RIG.project(points_rig)
    ok = ((points_rig[:, 2] > 0.3) & (uv[:, 0] - d >= margin) & (uv[:, 0] <= RIG.width - 1 - margin)
          & (uv[:, 1] >= margin) & (uv[:, 1] <= RIG.height - 1 - margin))
    return points_rig[ok]


def _turn_past_box(cfg, frames=45, extra=None):
    """The rig turns right at 0.36 rad/s; a box standing 1.6 m ahead on the left slides out
    of the stereo view at its left border (the right image's left edge) by frame 13."""
    rng = np.random.default_rng(11)
    trk = ObstacleTracker(cfg)
    out = []
    for k in range(frames):
        T = pose_matrix(0.0, 0.0, 0.012 * k)
        pw = _face_points(rng, -0.8, -0.4, 1.6)
        if extra is not None and k >= extra[0]:
            pw = np.vstack([pw, _face_points(rng, *extra[1])])
        vis = _matchable((pw - T[:3, 3]) @ T[:3, :3])
        tracks = trk.update(fake_result(vis if len(vis) >= 3 else np.zeros((0, 3))), k * DT_NS, T_world_rig=T)
        out.append((len(vis), tracks))
    return trk, out


def test_an_obstacle_that_slides_out_of_the_view_coasts_with_its_id():
    trk, out = _turn_past_box(TrackerConfig(max_misses=3, max_misses_out_of_view=15))
    last_seen = max(k for k, (n, tr) in enumerate(out) if tr and tr[0].state == "confirmed")
    assert 10 <= last_seen <= 14 and out[last_seen][1][0].truncated
    coasting = [tr for n, tr in out[last_seen + 1:last_seen + 16]]
    # more frames than max_misses: a miss out of view is no miss
    assert all(len(tr) == 1 and tr[0].id == 0 and tr[0].state == "lost" and not tr[0].in_view for tr in coasting)
    assert all(tr == [] for n, tr in out[last_seen + 16:])  # then dropped
    # placed by its edge away from the border, not by the sliver's sliding median: it stays
    # where the box stands (median x -0.6 m, front 1.6 m) and does not drift off
    for tr in coasting:
        assert abs(tr[0].front_world[0] - (-0.6)) < 0.1 and abs(tr[0].front_world[2] - 1.6) < 0.05
    assert coasting[-1][0].speed < 0.15
    assert trk.ids_issued == 1
    d = coasting[0][0].to_dict()
    assert d["in_view"] is False and json.dumps(d, allow_nan=False)


def test_a_coasting_track_does_not_take_a_new_obstacle_elsewhere():
    """A box put down 1.1 m to the right of where a long-coasting track is predicted gets its
    own id: the gate stops at ``gate_max_m`` however wide the prediction has grown (here made
    wide fast by a large acceleration noise)."""
    def run(gate_max_m):
        cfg = TrackerConfig(max_misses_out_of_view=30, accel_sigma_mps2=3.0, gate_max_m=gate_max_m)
        return _turn_past_box(cfg, frames=34, extra=(28, (0.4, 0.7, 1.6)))[1]

    out = run(1.0)
    assert {t.id for n, tr in out[28:] for t in tr} == {0, 1}
    new = [t for t in out[-1][1] if t.id == 1][0]
    assert new.state == "confirmed" and abs(new.front_world[0] - 0.55) < 0.1
    old = [t for t in out[-1][1] if t.id == 0][0]
    assert old.state == "lost" and not old.in_view and abs(old.front_world[0] - (-0.6)) < 0.15
    hijacked = run(100.0)  # without the cap the old track takes the new box
    assert {t.id for n, tr in hijacked[28:] for t in tr} == {0}


def test_an_obstacle_taken_away_in_the_middle_of_the_view_is_dropped():
    rng = np.random.default_rng(12)
    trk = ObstacleTracker(TrackerConfig(max_misses=3, max_misses_out_of_view=30))
    for k in range(5):
        trk.update(fake_result(box_points(rng, (0.0, 1.5))), k * DT_NS)
    empty = fake_result(np.zeros((0, 3)))
    states = [[(t.state, t.in_view) for t in trk.update(empty, k * DT_NS)] for k in range(5, 10)]
    assert states == [[("lost", True)]] * 3 + [[], []]  # in view, so each frame is a miss


def test_share_in_view_by_construction():
    vol = search_volume(RIG, qs.LocatorConfig())
    ahead = np.array([[0.0, -0.2, 1.5], [0.1, -0.3, 2.0]])
    assert share_in_view(ahead, RIG, vol, margin_px=10) == 1.0
    behind = np.array([[0.0, -0.2, -1.0]])
    assert share_in_view(behind, RIG) == 0.0
    # the right camera sees x = 0.14 - z * (cx1 / fx) at its left edge: a point just left of it
    z = 1.5
    x_edge = 0.5 * RIG.baseline_m - RIG.cx1 * z / RIG.fx
    assert share_in_view(np.array([[x_edge - 0.05, -0.2, z]]), RIG) == 0.0
    assert share_in_view(np.array([[x_edge + 0.05, -0.2, z]]), RIG) == 1.0
    far = np.array([[0.0, -0.2, vol.z_m[1] + 0.5]])
    assert share_in_view(far, RIG) == 1.0 and share_in_view(far, RIG, vol) == 0.0
    assert share_in_view(np.vstack([ahead, behind, far]), RIG, vol) == pytest.approx(0.5)
    assert share_in_view(np.zeros((0, 3)), RIG) == 0.0


def test_score_censors_an_obstacle_that_appears_at_the_end_and_counts_coasting():
    from quorumstereo.tracking import Track

    def tr(i, state, z):
        return Track(id=i, state=state, nearest_distance=z, nearest_distance_measured=z,
                     front_rig=np.array([0.0, 0.0, z]), front_world=None, centroid_rig=np.array([0.0, -0.2, z + 0.1]),
                     centroid_world=None, velocity_world=np.zeros(3), velocity_sigma=1.0, frame="rig",
                     bbox_min=np.zeros(3), bbox_max=np.zeros(3), n_points=10, age=1, hits=1, misses=0,
                     first_seen_ns=0, last_seen_ns=0)

    frames = []
    for k in range(10):
        truth = _truth(k, 1.5)
        if k == 9:  # a second obstacle, 1.2 m ahead, visible in the last frame only
            o = _truth(k, 1.2, oid=1).obstacles[0]
            truth = FrameTruth(index=k, t_ns=truth.t_ns, T_world_rig=truth.T_world_rig,
                               rig_velocity_world=truth.rig_velocity_world, rig_yaw_rate_rad_s=0.0,
                               obstacles=truth.obstacles + (replace(o, bbox_min_rig=(0.8, -0.5, 1.2),
                                                                    bbox_max_rig=(1.2, 0.0, 1.6)),))
        state = "lost" if k in (4, 5) else "confirmed"
        tracks = [tr(0, state, 1.5)] if k >= 1 else []
        if k >= 7:
            tracks.append(tr(7, "lost", 2.5))  # coasting where nothing is
        frames.append((tracks, truth))
    sc = score_tracking(frames, min_pixels=100)
    assert sc.latency_frames == {0: 2, 1: None} and sc.latency_censored == [1]
    assert sc.never_found == 1 and sc.latency_near_max == 2  # the censored obstacle does not count
    assert sc.matched == 9 and sc.matched_lost == 2 and sc.lost_unmatched == 3
    assert sc.per_obstacle[0]["matched_lost"] == 2 and sc.per_obstacle[0]["matched_frames"] == 9
    strict = score_tracking(frames, min_pixels=100, censor_frames=0)
    assert strict.latency_censored == [] and strict.latency_near_max is None


def test_a_few_points_on_another_face_are_not_taken_for_motion():
    """A standing box seen whole for 20 frames, then only 3 points on its side, 0.15 m deeper
    (its front slid out of the view): the track neither jumps back nor picks up a velocity."""
    rng = np.random.default_rng(13)
    trk = ObstacleTracker()
    for k in range(20):
        tracks = trk.update(fake_result(box_points(rng, (0.0, 1.7), n=80)), k * DT_NS)
    for k in range(20, 26):
        side = np.column_stack([np.full(3, 0.2), rng.uniform(-0.4, 0.0, 3), rng.uniform(1.62, 1.68, 3)])
        tracks = trk.update(fake_result(side), k * DT_NS)
        assert [t.id for t in tracks] == [0] and tracks[0].state == "confirmed"
        assert tracks[0].nearest_distance == pytest.approx(1.5, abs=0.05)
        assert tracks[0].speed < 0.15


# ---------------------------------------------------------------------- kernels
def slow_stats(points, uv, disp):
    """The obvious numpy version of ``tracking._stats_into`` (the tracker's measurement before
    it had a kernel)."""
    def q_sorted(a, q):
        h = (a.size - 1) * q
        i = int(h)
        j = min(i + 1, a.size - 1)
        return float(a[i] + (h - i) * (a[j] - a[i]))

    xs, ys, zs = np.sort(points[:, 0]), np.sort(points[:, 1]), np.sort(points[:, 2])
    k = min(zs.size, max(3, zs.size // 10))
    out = [q_sorted(xs, 0.5), q_sorted(ys, 0.5), q_sorted(zs[:k], 0.5), *points.mean(axis=0),
           *points.min(axis=0), *points.max(axis=0), q_sorted(xs, 0.1), q_sorted(xs, 0.9)]
    if uv.shape[0]:
        out += [float((uv[:, 0] - disp).min()), float(uv[:, 0].max())]
    else:
        out += [np.nan, np.nan]
    return np.array(out)


def kernel_cases(rng):
    """Point sets that a selection can trip on: tiny, sorted, reversed, constant, many ties."""
    for n in list(range(1, 40)) + [63, 64, 65, 100, 127, 128, 129, 257, 1000, 4000]:
        yield rng.normal(size=(n, 3))
        yield rng.integers(0, 4, size=(n, 3)).astype(np.float64)  # ties
    for n in (17, 50, 300, 2000):
        s = np.linspace(-1.0, 2.0, n)
        yield np.column_stack([s, s[::-1], np.full(n, 0.7)])  # sorted, reversed, constant
        organ = np.concatenate([s[::2], s[1::2][::-1]])
        yield np.column_stack([organ, np.roll(s, n // 3), -organ])


def _one_group_stats(p, uv, disp):
    from quorumstereo.tracking import _measure
    return _measure(p, None, uv, disp)["stats"]


def test_stats_kernel_matches_numpy_exactly():
    from quorumstereo.tracking import _N_STATS, _measure
    rng = np.random.default_rng(3)
    for p in kernel_cases(rng):
        n = p.shape[0]
        uv = rng.uniform(0, 320, (n, 2))
        disp = rng.uniform(1, 40, n)
        want = slow_stats(p, uv, disp)
        got = _one_group_stats(p, uv, disp)
        assert got.shape == (_N_STATS,)
        np.testing.assert_array_equal(got, want)  # bit-identical, not close
        m = _measure(p)  # without pixels: no border cuts it
        np.testing.assert_array_equal(np.concatenate([m["front_rig"], m["centroid_rig"], m["bbox_min"],
                                                      m["bbox_max"], m["x_q"]]), want[:14])
        assert m["cut"] == 0 and not m["truncated"]
        np.testing.assert_array_equal(m["points_f"], p)  # the rig frame is the filter's
        np.testing.assert_array_equal(m["front_f"], m["front_rig"])  # the rig frame is the filter's
        np.testing.assert_array_equal(m["foot_lo"], want[[6, 8]])
        np.testing.assert_array_equal(m["foot_hi"], want[[9, 11]])
    uv[3, 0] = np.nan  # a NaN pixel makes the pixel bounds NaN, as np.min and np.max do
    assert np.isnan(_one_group_stats(p, uv, disp)[14:]).all()


def test_measurement_in_the_world_matches_numpy():
    from quorumstereo.tracking import _measure
    rng = np.random.default_rng(6)
    for n in (1, 2, 5, 40, 300):
        p = rng.normal(size=(n, 3)) + [0.0, 0.0, 2.0]
        yaw = rng.uniform(-np.pi, np.pi)
        T = np.eye(4)
        T[:3, :3] = [[np.cos(yaw), 0.0, np.sin(yaw)], [0.0, 1.0, 0.0], [-np.sin(yaw), 0.0, np.cos(yaw)]]
        T[:3, 3] = rng.normal(size=3) * 3.0
        R, r = T[:3, :3], T[:3, 3]
        m = _measure(p, T)
        np.testing.assert_allclose(m["points_f"], p @ R.T + r, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m["front_f"], R @ m["front_rig"] + r, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m["centroid_f"], R @ p.mean(axis=0) + r, rtol=0, atol=1e-12)
        lo, hi = p.min(axis=0), p.max(axis=0)
        corners = np.array([[x, 0.0, z] for x in (lo[0], hi[0]) for z in (lo[2], hi[2])]) @ R.T + r
        np.testing.assert_allclose(m["foot_lo"], corners[:, [0, 2]].min(axis=0), rtol=0, atol=1e-12)
        np.testing.assert_allclose(m["foot_hi"], corners[:, [0, 2]].max(axis=0), rtol=0, atol=1e-12)
        assert m["nearest"] == float(m["front_rig"][2])


def test_selection_kernel_places_the_order_statistic():
    from quorumstereo.tracking import _select
    rng = np.random.default_rng(4)
    for a in kernel_cases(rng):
        want = np.sort(a[:, 0])
        lo = int(rng.integers(0, want.size))
        for k in sorted({lo, min(lo + 1, want.size - 1), (lo + want.size - 1) // 2, want.size - 1}):
            # what an earlier selection leaves: the lo smallest first, in any order
            rest = want[lo:][rng.permutation(want.size - lo)] if k % 2 else want[lo:][::-1]
            b = np.concatenate([want[:lo][rng.permutation(lo)], rest])
            assert _select(b, lo, k) == k + 1
            assert b[k] == want[k]
            assert (b[lo:k] <= b[k]).all() and (b[k + 1:] >= b[k]).all()
            np.testing.assert_array_equal(np.sort(b), want)  # a permutation


def test_group_kernel_matches_numpy_selection():
    from quorumstereo.tracking import _N_STATS, _group_stats
    rng = np.random.default_rng(5)
    for n in (0, 1, 7, 300):
        ids = rng.integers(-1, 4, n)
        pts = rng.normal(size=(n, 3))
        if n > 5:
            pts[rng.integers(0, n, 4), rng.integers(0, 3, 4)] = [np.nan, np.inf, -np.inf, np.nan]
        uv, disp = rng.uniform(0, 320, (n, 2)), rng.uniform(1, 40, n)
        groups = np.array([2, 0, 5, 1])  # 5: no points
        k = groups.size
        p_g, uv_g, d_g = np.empty((n, 3)), np.empty((n, 2)), np.empty(n)
        start, count, stats = np.empty(k, dtype=np.int64), np.empty(k, dtype=np.int64), np.full((k, _N_STATS), -7.0)
        _group_stats(ids, pts, uv, disp, groups, np.empty(n, dtype=np.int64), p_g, uv_g, d_g, start, count,
                     np.empty(n), stats)
        finite = np.all(np.isfinite(pts), axis=1)
        for g, oid in enumerate(groups):
            sel = (ids == oid) & finite
            assert count[g] == sel.sum()
            a, b = start[g], start[g] + count[g]
            np.testing.assert_array_equal(p_g[a:b], pts[sel])  # in their order
            np.testing.assert_array_equal(uv_g[a:b], uv[sel])
            np.testing.assert_array_equal(d_g[a:b], disp[sel])
            if count[g]:
                np.testing.assert_array_equal(stats[g], slow_stats(pts[sel], uv[sel], disp[sel]))
            else:
                assert (stats[g] == -7.0).all()


def slow_kf(x, P, dt, q, z, R):
    """The obvious numpy version of the filter's step (``tracking._kf_predict``,
    ``_kf_nis``, ``_kf_update``): prediction, normalised innovation, Joseph-form update."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    q11, q12, q22 = dt ** 4 / 4, dt ** 3 / 2, dt ** 2
    Q = q * np.array([[q11, 0, q12, 0], [0, q11, 0, q12], [q12, 0, q22, 0], [0, q12, 0, q22]])
    xp, Pp = F @ x, F @ P @ F.T + Q
    nu = z - xp[:2]
    nis = float(nu @ np.linalg.solve(Pp[:2, :2] + R, nu))
    K = Pp[:, :2] @ np.linalg.inv(Pp[:2, :2] + R)
    IKH = np.eye(4)
    IKH[:, :2] -= K
    return xp, Pp, nis, xp + K @ nu, IKH @ Pp @ IKH.T + K @ R @ K.T


def test_filter_kernels_match_numpy():
    from quorumstereo.tracking import _kf_nis, _kf_predict, _kf_update
    rng = np.random.default_rng(6)
    for _ in range(200):
        A = rng.normal(size=(4, 4)) * rng.uniform(0.01, 1.0, 4)
        P = A @ A.T + 1e-6 * np.eye(4)
        B = rng.normal(size=(2, 2)) * 0.05
        R = B @ B.T + 1e-4 * np.eye(2)
        x, z = rng.normal(size=4), rng.normal(size=2)
        dt, q = float(rng.uniform(0.0, 0.2)), float(rng.uniform(0.1, 4.0))
        want = slow_kf(x, P, dt, q, z, R)
        xp, Pp = np.empty(4), np.empty((4, 4))
        _kf_predict(x, P, dt, q, xp, Pp)
        np.testing.assert_allclose(xp, want[0], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(Pp, want[1], rtol=1e-12, atol=1e-14)
        assert _kf_nis(xp, Pp, z, R) == pytest.approx(want[2], rel=1e-10)
        xu, Pu = np.empty(4), np.empty((4, 4))
        _kf_update(xp, Pp, z, R, xu, Pu)
        scale = np.abs(want[4]).max()
        np.testing.assert_allclose(xu, want[3], rtol=1e-10, atol=1e-12 * np.abs(want[3]).max())
        np.testing.assert_allclose(Pu, want[4], rtol=1e-9, atol=1e-12 * scale)
