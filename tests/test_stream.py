"""The locator on a stream: the colony lives on between frames."""

import numpy as np
import pytest

import quorumstereo as qs
from quorumstereo.synth import box_scene, render_pair


@pytest.fixture(scope="module")
def rig():
    return qs.StereoRig.seed().scaled(400, 300)


def _pose(z):
    T = np.eye(4)
    T[2, 3] = z
    return T


@pytest.fixture(scope="module")
def approach(rig):
    """The rig drives 5 cm per frame towards a box (box at 2.0 m in the world)."""
    scene = box_scene(rig, box_z_m=2.0, box_x_m=0.1, wall_z_m=2.9)
    return [render_pair(scene, rig, T_world_rig=_pose(0.05 * k), seed=k) for k in range(6)]


def _acc5(res, pair):
    ui = np.round(res.uv[:, 0]).astype(int)
    vi = np.round(res.uv[:, 1]).astype(int)
    z = pair.depth_m[vi, ui]
    return np.mean(np.abs(res.points[:, 2] - z) / z <= 0.05)


def test_bacteria_carry_over_and_stay_accurate(rig, approach):
    loc = qs.Locator(rig)
    for k, pair in enumerate(approach):
        res = loc.update(pair.left, pair.right, t_ns=k * 33_333_333, T_world_rig=_pose(0.05 * k))
        assert len(res) >= 50
        assert _acc5(res, pair) >= 0.97
        if k:
            assert res.stats["carried_over"] >= 0.3 * loc.config.agents
        box = [o for o in res.obstacles if abs(o.nearest_distance - (2.0 - 0.05 * k)) < 0.05]
        assert box, f"frame {k}: the box is lost"
    assert res.stats["t_ns"] == 5 * 33_333_333


def test_carried_over_bacteria_whose_surface_moved_run_the_local_tests_only(rig, approach):
    # without a pose the box comes nearer by 5 cm a frame unannounced: the carried-over
    # bacteria on it climb a pixel or two; with track_local_px they skip the whole-ray tests,
    # which costs far fewer window evaluations and keeps the points as accurate
    evals = {}
    for tol in (0.0, 2.0):
        loc = qs.Locator(rig, qs.LocatorConfig(track_local_px=tol))
        evals[tol] = 0
        for k, pair in enumerate(approach):
            res = loc.update(pair.left, pair.right)
            assert _acc5(res, pair) >= 0.97
            if k:
                evals[tol] += res.stats["window_evaluations"]
                assert [o for o in res.obstacles if abs(o.nearest_distance - (2.0 - 0.05 * k)) < 0.05]
    assert evals[2.0] < 0.85 * evals[0.0]
    with pytest.raises(ValueError, match="track_local_px must be a non-negative number"):
        qs.LocatorConfig(track_local_px=-1.0)


def test_fresh_bacteria_on_a_tracked_surface_run_the_local_tests_only(rig, approach):
    # immigrants that settle beside a carried-over point reported this frame, at its
    # disparity, are on its surface: with tracked_neighbour_px they skip the whole-ray tests,
    # which costs fewer window evaluations and keeps the points as accurate
    evals, n_points = {}, {}
    for px in (0.0, 6.0):
        loc = qs.Locator(rig, qs.LocatorConfig(tracked_neighbour_px=px))
        evals[px] = n_points[px] = 0
        for k, pair in enumerate(approach):
            res = loc.update(pair.left, pair.right, T_world_rig=_pose(0.05 * k))
            assert _acc5(res, pair) >= 0.97
            if k:
                evals[px] += res.stats["window_evaluations"]
                n_points[px] += len(res)
                assert [o for o in res.obstacles if abs(o.nearest_distance - (2.0 - 0.05 * k)) < 0.05]
    assert evals[6.0] < 0.95 * evals[0.0]
    assert n_points[6.0] >= 0.9 * n_points[0.0]
    with pytest.raises(ValueError, match="tracked_neighbour_px must be a non-negative number"):
        qs.LocatorConfig(tracked_neighbour_px=-1.0)


def test_near_tracked_kernel_matches_a_plain_loop():
    from quorumstereo.colony import STATE_REPORTED, STATE_REJECTED_FINE, _near_tracked

    rng = np.random.default_rng(3)
    n = 60
    bu, bv = rng.uniform(0, 100, n), rng.uniform(0, 80, n)
    bd = rng.uniform(10, 40, n)
    bstate = np.where(rng.random(n) < 0.7, STATE_REPORTED, STATE_REJECTED_FINE).astype(np.int64)
    for _ in range(200):
        u, v, d = rng.uniform(0, 100), rng.uniform(0, 80), rng.uniform(10, 40)
        k = int(rng.integers(0, n + 1))
        slow = any(bstate[j] == STATE_REPORTED and abs(bu[j] - u) <= 8.0 and abs(bv[j] - v) <= 8.0
                   and abs(bd[j] - d) <= 1.0 for j in range(k))
        assert _near_tracked(bu, bv, bd, bstate, k, u, v, d, 8.0) == slow
    # on the boundary: within means <=
    assert _near_tracked(np.array([10.0]), np.array([10.0]), np.array([20.0]), np.array([STATE_REPORTED]), 1,
                         18.0, 2.0, 21.0, 8.0)


def test_stream_frames_run_stream_iterations_rounds(rig, approach):
    def rounds(stream_iterations):
        loc = qs.Locator(rig, qs.LocatorConfig(seed=0, iterations=6, stop_fraction=0.0,
                                               stream_iterations=stream_iterations))
        return [loc.update(p.left, p.right).stats["iterations"] for p in approach]

    assert rounds(1) == [1] * len(approach)
    assert rounds(2) == [2] * len(approach)
    assert max(rounds(None)) > 2  # iterations (6) caps the rounds; the stopping rule ends them
    with pytest.raises(ValueError, match="stream_iterations"):
        qs.LocatorConfig(stream_iterations=-1)


def test_stream_is_reproducible(rig, approach):
    loc = qs.Locator(rig, qs.LocatorConfig(seed=4))
    runs = []
    for _ in range(2):
        loc.reset()
        runs.append([loc.update(p.left, p.right, T_world_rig=_pose(0.05 * k)).uv for k, p in enumerate(approach)])
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a, b)


def test_the_colony_compiled_for_the_stream_runs_as_numbas_dispatch(rig, approach):
    """The locator calls the colony compiled for its arguments' types (colony_kernel) without
    numba's dispatch: the same frames as through the dispatch, colour and grey frames mixed,
    and with locate between them."""
    import cv2

    class Dispatched(qs.Locator):
        _colony_kernel = property(lambda self: None, lambda self, value: None)

    frames = [(p.left, p.right) if k % 3 else (cv2.cvtColor(p.left, cv2.COLOR_BGR2GRAY),
                                               cv2.cvtColor(p.right, cv2.COLOR_BGR2GRAY))
              for k, p in enumerate(approach)]
    a, b = qs.Locator(rig, qs.LocatorConfig(seed=2)), Dispatched(rig, qs.LocatorConfig(seed=2))
    for k, (left, right) in enumerate(frames):
        ra, rb = a.update(left, right, T_world_rig=_pose(0.05 * k)), b.update(left, right, T_world_rig=_pose(0.05 * k))
        np.testing.assert_array_equal(ra.points, rb.points)
        np.testing.assert_array_equal(ra.fitness, rb.fitness)
        if k == 2:
            np.testing.assert_array_equal(a.locate(left, right).points, b.locate(left, right).points)
    assert a._colony_kernel is not None and b._colony_kernel is None
    # frames of two sizes in turn (resize=True): new pyramids each time, the kept arguments with them
    a, b = (cls(rig, qs.LocatorConfig(seed=2), resize=True) for cls in (qs.Locator, Dispatched))
    for k, p in enumerate(approach[:4]):
        left, right = (p.left, p.right) if k % 2 else (cv2.resize(p.left, (200, 150)), cv2.resize(p.right, (200, 150)))
        ra, rb = a.update(left, right), b.update(left, right)
        assert ra.rig.width == left.shape[1]
        np.testing.assert_array_equal(ra.points, rb.points)


def test_immigrants_do_not_retrace_the_last_frame(rig, approach):
    """Each frame draws fresh random numbers: no two reported points share a pixel."""
    loc = qs.Locator(rig)
    for pair in approach[:3]:
        res = loc.update(pair.left, pair.right)
        key = np.round(res.uv).astype(int)
        assert len({tuple(k) for k in key}) == len(key)
        # the reported points are one per pixel; before that, two bacteria may round to the same
        # pixel by chance, but immigrants retracing the last frame would make dozens do so
        assert len(res) <= res.stats["reported"] <= len(res) + 3


def test_locate_ignores_the_stream(rig, approach):
    loc = qs.Locator(rig)
    a = loc.locate(approach[0].left, approach[0].right)
    loc.update(approach[1].left, approach[1].right)
    b = loc.locate(approach[0].left, approach[0].right)
    np.testing.assert_array_equal(a.points, b.points)


def test_entry_immigrants_only_in_a_stream(rig, approach):
    """Immigrants drawn in the entry strips change a stream (reproducibly), not a single locate."""
    p = approach[0]
    a = qs.locate(p.left, p.right, rig, seed=1)
    b = qs.locate(p.left, p.right, rig, seed=1, entry_immigration=1.0)
    np.testing.assert_array_equal(a.points, b.points)
    runs = []
    for share in (0.0, 1.0, 1.0):
        loc = qs.Locator(rig, qs.LocatorConfig(seed=1, entry_immigration=share))
        runs.append([loc.update(q.left, q.right).uv for q in approach[:3]])
    assert any(x.shape != y.shape or not np.array_equal(x, y) for x, y in zip(runs[0], runs[1]))
    for x, y in zip(runs[1], runs[2]):
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match=r"entry_immigration must be in \[0, 1\]"):
        qs.LocatorConfig(entry_immigration=1.5)
    with pytest.raises(ValueError, match=r"entry_strip_px must be an integer in \[1, 4096\]"):
        qs.LocatorConfig(entry_strip_px=0)


def test_entry_immigrants_sense_next_to_the_border():
    """A box that has just entered from the left, seen by the right camera only within ~15 px
    of its left border (closer than the top pyramid level's windows reach): in a stream, entry
    immigrants there sense on a finer level, and the box's points are found, at its depth."""
    rig = qs.StereoRig.seed().scaled(800, 600)
    z, depth = 1.5, 0.4
    # the box's right edge (the back of its right side face) at 14 px in the right image
    x_r = 0.5 * rig.focal_baseline / rig.fx + (14.0 - (rig.cx0 + rig.doffs)) * (z + depth) / rig.fx
    pair = render_pair(box_scene(rig, box_z_m=z, box_x_m=x_r - 0.2, wall_z_m=2.9), rig, seed=3)
    single = qs.locate(pair.left, pair.right, rig, seed=0)
    assert not np.any(single.points[:, 2] < z + depth + 0.05)  # a single frame's margins exclude it
    found = 0
    for seed in range(6):  # how many points a few frames put there varies from seed to seed (0 to 9)
        loc = qs.Locator(rig, qs.LocatorConfig(seed=seed))
        for _ in range(4):
            res = loc.update(pair.left, pair.right)
        box = res.points[:, 2] < z + depth + 0.05
        u_right = res.uv[:, 0] - res.disparity
        assert np.all(u_right[box] < 16.0)
        ui = np.round(res.uv[box, 0]).astype(int)
        vi = np.round(res.uv[box, 1]).astype(int)
        z_true = pair.depth_m[vi, ui]
        np.testing.assert_array_less(np.abs(res.points[box, 2] - z_true) / z_true, 0.05)
        if box.sum() >= 3:
            found += 1
            assert any(o.nearest_distance < z + depth + 0.05 for o in res.obstacles)
    assert found >= 4, f"the box found with 3 or more points in {found} of 6 runs"


def slow_carry_over(pts, fit_all, group_all, climb, rig, n_max):
    """The obvious numpy version of :func:`quorumstereo.colony.carry_over_seeds`."""
    ahead = pts[:, 2] > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        uv, d = rig.project(pts[ahead])
    d = d + climb[ahead]
    keep = rig.in_view(uv) & np.isfinite(d)
    fit, group = fit_all[ahead][keep], group_all[ahead][keep]
    by_fit = np.argsort(-fit, kind="stable")
    rank = np.empty(by_fit.size, np.int64)
    count = {}
    for a, i in enumerate(by_fit):  # rank within its obstacle, fittest first
        rank[a] = count.get(group[i], 0)
        count[group[i]] = rank[a] + 1
    sel = by_fit[np.argsort(rank, kind="stable")][:n_max]
    return np.column_stack([uv[keep][sel], d[keep][sel], climb[ahead][keep][sel]])


def test_carry_over_matches_the_obvious_version():
    from quorumstereo.colony import carry_over_seeds

    rig = qs.StereoRig.seed()
    rng = np.random.default_rng(4)
    for trial in range(40):
        n = int(rng.integers(0, 300))
        pts = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-0.6, 1.5, n), rng.uniform(-0.5, 4, n)])
        pts[rng.random(n) < 0.05] = np.nan
        fit = np.round(rng.random(n), 1)  # ties
        group = rng.integers(-1, 5, n)
        climb = rng.normal(0, 2, n)
        n_max = int(rng.integers(0, 250))
        want = slow_carry_over(pts, fit, group, climb, rig, n_max)
        got = carry_over_seeds(pts, fit, group, climb, rig, n_max)
        assert got.shape == want.shape
        np.testing.assert_array_equal(got, want)


def _random_pose(rng):
    a = rng.uniform(-np.pi, np.pi)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]]
    T[:3, 3] = rng.uniform(-3, 3, 3)
    return T


def test_carry_over_moves_the_points_by_the_rigs_motion():
    """With both poses the kernel moves the last frame's points into the new rig frame itself:
    as the obvious version on points moved by ``inv(T_new) @ T_prev``."""
    from quorumstereo.colony import carry_over_seeds

    rig = qs.StereoRig.seed()
    rng = np.random.default_rng(5)
    for trial in range(30):
        n = int(rng.integers(0, 300))
        pts = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-0.6, 1.5, n), rng.uniform(0.3, 4, n)])
        fit, group, climb = rng.random(n), rng.integers(-1, 5, n), rng.normal(0, 2, n)
        T_prev = _random_pose(rng)
        T_new = T_prev.copy()
        T_new[:3, 3] += rng.normal(0, 0.05, 3)  # a small step, and a turn
        T_new[:3, :3] = _random_pose(np.random.default_rng(trial))[:3, :3] if trial % 3 == 0 else T_new[:3, :3]
        rel = np.linalg.inv(T_new) @ T_prev
        moved = pts @ rel[:3, :3].T + rel[:3, 3]
        want = slow_carry_over(moved, fit, group, climb, rig, 200)
        got = carry_over_seeds(pts, fit, group, climb, rig, 200, T_world_rig=T_new, T_world_rig_prev=T_prev)
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="poses must be"):
        carry_over_seeds(pts, fit, group, climb, rig, 200, T_world_rig=np.eye(3), T_world_rig_prev=np.eye(4))
    left = np.zeros((rig.height, rig.width), np.uint8)
    with pytest.raises(ValueError, match="T_world_rig must be a"):
        qs.Locator(rig).update(left, left, 0, T_world_rig=np.eye(3))


def test_a_stream_of_resized_frames_carries_its_bacteria_like_one_at_the_calibrations_size(rig, approach):
    """A calibration for 800x600 with 400x300 frames (resize=True): the carried-over bacteria are
    projected with the frame's scaled intrinsics, so the stream is the one a calibration for
    400x300 gives (the same rig, scaled once)."""
    big = qs.Locator(qs.StereoRig.seed(), qs.LocatorConfig(seed=3), resize=True)
    small = qs.Locator(rig, qs.LocatorConfig(seed=3))
    for k, p in enumerate(approach[:4]):
        T = _pose(0.05 * k)
        rb, rs = big.update(p.left, p.right, T_world_rig=T), small.update(p.left, p.right, T_world_rig=T)
        assert rb.rig.width == 400 and rb.stats["carried_over"] == rs.stats["carried_over"]
        np.testing.assert_array_equal(rb.points, rs.points)
    assert rs.stats["carried_over"] > 0
