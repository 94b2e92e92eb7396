import numpy as np
import pytest

from quorumstereo.obstacles import floor_mask, group_obstacles, robust_nearest


def _blob(rng, centre, n, spread=0.03):
    return np.asarray(centre) + rng.normal(0, spread, (n, 3))


def test_two_blobs_and_the_floor():
    rng = np.random.default_rng(0)
    a = _blob(rng, (0.0, 0.0, 1.0), 30)
    b = _blob(rng, (1.0, 0.2, 2.0), 20)
    floor = np.c_[rng.uniform(-1, 1, 25), np.full(25, -0.5) + rng.normal(0, 0.01, 25), rng.uniform(0.5, 3, 25)]
    lone = np.array([[-1.2, 1.0, 2.5]])
    pts = np.vstack([a, b, floor, lone])
    uv = rng.uniform(0, 100, (pts.shape[0], 2))
    ids, obs, on_floor = group_obstacles(pts, uv, np.full(pts.shape[0], 0.8), mount_height_m=0.5)
    assert len(obs) == 2
    assert obs[0].nearest_distance < obs[1].nearest_distance  # ordered nearest first
    assert np.all(ids[:30] == 0) and np.all(ids[30:50] == 1)
    assert np.all(on_floor[50:75]) and not on_floor[:50].any()
    assert np.all(ids[50:] == -1)
    assert obs[0].n_points == 30 and obs[1].n_points == 20
    np.testing.assert_allclose(obs[0].centroid, a.mean(axis=0))
    np.testing.assert_allclose(obs[1].bbox_min, b.min(axis=0))
    np.testing.assert_allclose(obs[1].uv_max, uv[30:50].max(axis=0))
    assert obs[0].confidence == pytest.approx(0.8)
    assert abs(obs[0].nearest_distance - robust_nearest(a[:, 2])) < 1e-12


def test_without_mount_height_floor_is_kept():
    pts = np.array([[0, -0.5, 1.0], [0.05, -0.5, 1.0], [0.1, -0.5, 1.0]])
    ids, obs, on_floor = group_obstacles(pts, np.zeros((3, 2)), np.ones(3))
    assert not on_floor.any() and len(obs) == 1
    assert floor_mask(pts, 0.5).all()


def test_link_radius_grows_with_depth():
    # points 0.25 m apart: separate at 1 m, joined at 4 m where sparse points spread out
    near = np.array([[0, 0, 1.0], [0.25, 0, 1.0], [0.5, 0, 1.0]])
    far = near + [0, 0, 3.0]
    for pts, groups in ((near, 0), (far, 1)):
        ids, obs, _ = group_obstacles(pts, np.zeros((3, 2)), np.ones(3), min_points=2)
        assert len(obs) == groups


def test_robust_nearest_ignores_one_outlier():
    z = np.r_[0.2, np.full(40, 1.0) + np.linspace(0, 0.5, 40)]
    assert robust_nearest(z) == pytest.approx(1.0, abs=0.04)


def test_empty_and_bad_options():
    ids, obs, on_floor = group_obstacles(np.zeros((0, 3)), np.zeros((0, 2)), np.zeros(0))
    assert ids.shape == (0,) and obs == []
    with pytest.raises(ValueError, match="min_points"):
        group_obstacles(np.zeros((1, 3)), np.zeros((1, 2)), np.zeros(1), min_points=0)


def test_gathered_points_match_the_numpy_triangulation():
    import quorumstereo as qs
    from quorumstereo.colony import gather_obstacles, reported_indices
    from quorumstereo.datasets import load_scene, shipped_scene_path

    scene = load_scene(shipped_scene_path())
    loc = qs.Locator(scene.rig)
    res = loc.locate(scene.left, scene.right)
    buf = loc._buffers
    uv, disp, fit, pts, climb = gather_obstacles(buf, scene.rig.width, loc._params, mount_height_m=None,
                                                 floor_tolerance_m=0.06, link_radius_m=0.25, min_points=3)[:5]
    sel = reported_indices(buf, scene.rig.width)
    np.testing.assert_array_equal(uv, np.stack([buf.bu[sel], buf.bv[sel]], axis=1))
    np.testing.assert_array_equal(disp, buf.bd[sel])
    np.testing.assert_array_equal(fit, np.clip(buf.bfit[sel], 0.0, 1.0))
    np.testing.assert_allclose(pts, scene.rig.triangulate(uv, disp), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(res.points, pts)


@pytest.mark.parametrize("mount", [0.5, None])
def test_gathered_and_grouped_in_one_call_as_in_two(mount):
    """gather_obstacles (the locator's one compiled call) gives the reported bacteria and what
    group_obstacles gives on their points, exactly; each result has arrays of its own."""
    import quorumstereo as qs
    from quorumstereo.colony import gather_obstacles, reported_indices
    from quorumstereo.sequences import make_sequence

    rig = qs.StereoRig.seed()
    loc = qs.Locator(rig)
    kw = dict(mount_height_m=mount, floor_tolerance_m=0.06, link_radius_m=0.25, min_points=3)
    kept = []
    for pair, truth in make_sequence("crossing", rig=rig, frames=4, seed=3).frames():
        loc.update(pair.left, pair.right, truth.t_ns)
        buf = loc._buffers
        got = gather_obstacles(buf, rig.width, loc._params, **kw)
        sel = reported_indices(buf, rig.width)
        uv, disp, fit = np.stack([buf.bu[sel], buf.bv[sel]], axis=1), buf.bd[sel], np.clip(buf.bfit[sel], 0.0, 1.0)
        pts, climb = rig.triangulate(uv, disp), buf.work[sel, 11]
        np.testing.assert_allclose(got[3], pts, rtol=1e-12, atol=1e-12)
        ids, obs, on_floor = group_obstacles(got[3], uv, fit, **kw)
        for a, b in zip(got[:3] + got[4:6] + got[7:], (uv, disp, fit, climb, ids, on_floor)):
            assert a.dtype == b.dtype and a.flags.c_contiguous
            np.testing.assert_array_equal(a, b)
        assert [o.to_dict() for o in got[6]] == [o.to_dict() for o in obs]
        kept.append((got, [o.to_dict() for o in obs]))
    assert max(len(want) for _, want in kept) >= 1
    for got, want in kept:  # later frames left the earlier ones alone
        assert [o.to_dict() for o in got[6]] == want
    with pytest.raises(ValueError, match="min_points"):
        gather_obstacles(loc._buffers, rig.width, loc._params, **{**kw, "min_points": 0})


def _components_brute_force(pts, keep, link_m, ref_m):
    """The obvious version: every pair, then a flood fill; labels are each component's least index."""
    n = len(pts)
    r = link_m * np.maximum(1.0, pts[:, 2] / ref_m)
    d = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    adj = (d < np.maximum(r[:, None], r[None, :])) & keep[:, None] & keep[None, :]
    label = np.arange(n)
    for i in range(n):
        if not keep[i] or label[i] != i:
            continue
        stack = [i]
        while stack:
            k = stack.pop()
            for j in np.flatnonzero(adj[k]):
                if label[j] == j and j != i and j > i:
                    label[j] = i
                    stack.append(j)
    return label


@pytest.mark.parametrize("seed", range(6))
def test_linking_matches_every_pair(seed):
    from quorumstereo.obstacles import _link_components

    rng = np.random.default_rng(seed)
    # dense blobs (hundreds of points within one radius), sparse scatter, far points
    blobs = [rng.normal(c, s, (k, 3)) for c, s, k in
             [((0.0, 0.0, 1.0), 0.05, 150), ((0.6, 0.2, 2.4), 0.15, 80), ((-1.0, 0.5, 2.9), 0.3, 40)]]
    pts = np.concatenate(blobs + [rng.uniform((-1.5, -0.5, 0.3), (1.5, 1.5, 3.0), (60, 3))])
    pts = pts[rng.permutation(len(pts))]
    keep = rng.random(len(pts)) > 0.1
    parent = np.empty(len(pts), np.int64)
    _link_components(pts, keep, 0.25, 1.5, parent)
    want = _components_brute_force(pts, keep, 0.25, 1.5)
    np.testing.assert_array_equal(parent, want)
