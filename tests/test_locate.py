"""The locator on rendered pairs whose every depth is known."""

import dataclasses

import cv2
import numpy as np
import pytest

import quorumstereo as qs
from quorumstereo.config import LocatorConfig
from quorumstereo.evaluation import score_points
from quorumstereo.preprocess import ImageError, to_grey
from quorumstereo.synth import CameraEffects, Floor, Scene, Texture, box_scene, render_pair


@pytest.fixture(scope="module")
def rig():
    return qs.StereoRig.seed()


@pytest.fixture(scope="module")
def box12(rig):
    return render_pair(box_scene(rig, box_z_m=1.2, box_x_m=0.1, wall_z_m=2.8), rig, preset="day", seed=3)


def _depth_errors(res, pair):
    ui = np.round(res.uv[:, 0]).astype(int)
    vi = np.round(res.uv[:, 1]).astype(int)
    z_true = pair.depth_m[vi, ui]
    return np.abs(res.points[:, 2] - z_true) / z_true, pair.label[vi, ui]


def test_box_scene_points_and_obstacle(rig, box12):
    res = qs.locate(box12.left, box12.right, rig, agents=300, seed=0)
    assert res.points.shape == (len(res), 3) and res.uv.shape == (len(res), 2)
    assert len(res) >= 100
    rel, label = _depth_errors(res, box12)
    assert np.mean(rel <= 0.05) >= 0.97
    assert np.median(100 * (1 - rel)) >= 98.0
    assert np.all((res.fitness >= 0) & (res.fitness <= 1))
    # the box is an obstacle at its true distance, the floor is not
    box_label = 3
    truth = box12.obstacles[0].nearest_z_m
    on_box = [o for o in res.obstacles if np.mean(label[res.obstacle == o.id] == box_label) > 0.8]
    assert on_box, "the box was not found"
    assert abs(on_box[0].nearest_distance - truth) / truth <= 0.02
    assert not np.any((label == 1) & (res.obstacle >= 0)), "floor points became obstacles"


def test_close_range_box(rig):
    # tall enough to be seen from 0.5 m up at 0.35 m (the view reaches down to 0.35 m above the floor)
    pair = render_pair(box_scene(rig, box_z_m=0.35, box_size_m=(0.6, 1.0, 0.3), wall_z_m=2.5), rig, seed=4)
    res = qs.locate(pair.left, pair.right, rig, seed=1)
    rel, label = _depth_errors(res, pair)
    on_box = label == 3
    assert on_box.sum() >= 20
    assert np.mean(rel[on_box] <= 0.05) >= 0.95
    near = min(o.nearest_distance for o in res.obstacles)
    assert abs(near - 0.35) / 0.35 <= 0.03


def test_robust_to_gain_and_offset_between_cameras(rig):
    scene = box_scene(rig, box_z_m=1.5, wall_z_m=2.8)
    pair = render_pair(scene, rig, effects_right=CameraEffects(gain=0.55, offset=35.0,
                                                               white_balance_bgr=(1.1, 1.0, 0.85)), seed=5)
    zncc = qs.locate(pair.left, pair.right, rig, seed=0)
    rel, _ = _depth_errors(zncc, pair)
    assert len(zncc) >= 100
    assert np.mean(rel <= 0.05) >= 0.97
    # the paper's squared differences are not invariant: far fewer good points
    ssd = qs.locate(pair.left, pair.right, rig, seed=0, similarity="ssd")
    rel_s, _ = _depth_errors(ssd, pair)
    good_ssd = int(np.sum(rel_s <= 0.05))
    assert good_ssd < 0.5 * int(np.sum(rel <= 0.05))


def test_same_seed_same_output(rig, box12):
    a = qs.locate(box12.left, box12.right, rig, seed=11)
    b = qs.locate(box12.left, box12.right, rig, seed=11)
    c = qs.locate(box12.left, box12.right, rig, seed=12)
    for name in ("points", "uv", "disparity", "fitness", "obstacle"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.uv, c.uv)


def test_scan_engine_on_same_kernels(rig, box12):
    res = qs.locate(box12.left, box12.right, rig, engine="scan", agents=300)
    assert res.engine == "scan"
    rel, _ = _depth_errors(res, box12)
    assert len(res) >= 50
    assert np.mean(rel <= 0.05) >= 0.95


def test_bare_floor_has_no_obstacle(rig):
    scene = Scene(floor=Floor(Texture(kind="noise", scale_m=5.0, seed=9)), walls=(), obstacles=())
    pair = render_pair(scene, rig, seed=6)
    # bacteria may start on the floor (floor_skip_similarity=None): the floor within 3 m fills
    # the bottom third of the view, steeply slanted in disparity (0.56 px per row), which
    # square windows match poorly: few points, all of them floor
    runs = [qs.locate(pair.left, pair.right, rig, seed=s, floor_skip_similarity=None) for s in range(3)]
    assert sum(len(r) for r in runs) >= 5
    for res in runs:
        assert res.on_floor.all()
        assert res.obstacles == []  # ...and dropped
    # by default they do not start where the floor matches, and still no obstacle is reported
    res = qs.locate(pair.left, pair.right, rig, seed=0)
    assert len(res) < 5 and res.obstacles == []


def test_without_mount_height_everything_counts(rig, box12):
    res = qs.locate(box12.left, box12.right, rig.with_mount_height(None), seed=0)
    assert res.volume.x_m is None
    assert not res.on_floor.any()


def test_middlebury_pair_meets_its_budget():
    """ArtL (Middlebury 2014, shipped with the package): accuracy of the reported points."""
    from quorumstereo.datasets import load_scene, shipped_scene_path

    scene = load_scene(shipped_scene_path())
    res = qs.locate(scene.left, scene.right, scene.rig, seed=0)
    sc = score_points(res.uv, res.disparity, scene.disparity_gt, scene.rig)
    assert sc.n_scored >= 60
    assert sc.acc5 >= 0.90
    assert sc.coverage >= 0.4


def test_all_black_pair_gives_empty_result(rig):
    black = np.zeros((rig.height, rig.width, 3), np.uint8)
    res = qs.locate(black, black, rig)
    assert len(res) == 0 and res.obstacles == []
    assert res.to_json_dict()["points"] == []


def test_size_checks_and_resizing(rig, box12):
    small = box12.left[::2, ::2].copy()
    with pytest.raises(ImageError, match="differ in size"):
        qs.locate(box12.left, small, rig)
    with pytest.raises(ImageError, match="calibration is for 800x600"):
        qs.locate(small, box12.right[::2, ::2].copy(), rig)
    res = qs.locate(small, box12.right[::2, ::2].copy(), rig, resize=True)
    assert res.rig.width == 400 and res.rig.fx == pytest.approx(rig.fx / 2)


@pytest.mark.parametrize("kwargs, match", [
    (dict(agents=0), "agents must be an integer"),
    (dict(window=8), "window sizes must be odd"),
    (dict(engine="random"), "engine must be one of bacteria, scan"),
    (dict(depth_range=(2.0, 1.0)), "0 < near < far"),
    (dict(similarity="sad"), "similarity must be one of"),
    (dict(levels=5), "levels must be an integer in"),
    (dict(bogus=1), "unknown LocatorConfig fields: bogus"),
    (dict(floor_skip_similarity=2.0), "floor_skip_similarity must be None or in"),
    (dict(barren_repulsion=-1.0), "barren_repulsion must be a non-negative number"),
])
def test_impossible_parameters(rig, box12, kwargs, match):
    with pytest.raises(ValueError, match=match):
        qs.locate(box12.left, box12.right, rig, **kwargs)


def test_the_colony_is_compiled_once_for_every_pyramid_depth(rig, box12):
    """Pyramids are padded to MAX_LEVELS, the most levels a config allows, so that a rig with
    another disparity range (or ``levels``) does not compile the colony again (about 100 s)."""
    from quorumstereo.colony import MAX_LEVELS, _colony

    LocatorConfig(levels=MAX_LEVELS)
    with pytest.raises(ValueError, match="levels must be an integer in"):
        LocatorConfig(levels=MAX_LEVELS + 1)
    small = rig.scaled(400, 300)
    left, right = (cv2.resize(im, (400, 300), interpolation=cv2.INTER_AREA) for im in (box12.left, box12.right))
    counts = {lv: len(qs.locate(left, right, small, levels=lv, seed=0)) for lv in range(1, MAX_LEVELS + 1)}
    assert min(counts.values()) >= 20, counts
    assert len(getattr(_colony, "signatures", [None])) == 1


def test_depth_range_outside_the_view_is_an_error(rig, box12):
    with pytest.raises(ValueError, match="holds no disparity"):
        qs.locate(box12.left, box12.right, rig, depth_range=(0.01, 0.02))


def test_json_is_finite(rig, box12):
    import json

    res = qs.locate(box12.left, box12.right, rig)
    text = json.dumps(res.to_json_dict(), allow_nan=False)
    doc = json.loads(text)
    assert {"points", "obstacles", "rig", "config", "timing_ms"} <= set(doc)
    assert doc["timing_ms"]["total"] > 0
    p = doc["points"][0]
    assert set(p) == {"x", "y", "z", "u", "v", "disparity", "fitness", "obstacle"}


def test_config_is_frozen():
    cfg = LocatorConfig()
    with pytest.raises(Exception):
        cfg.agents = 5
    assert cfg.replace(agents=50).agents == 50


def test_vertical_offset_is_measured_and_tolerated(rig, box12):
    """A right camera knocked 3 rows down after calibration: 'auto' finds and absorbs it."""
    right = np.roll(box12.right, 3, axis=0)
    plain = qs.locate(box12.left, right, rig, seed=0)
    loc = qs.Locator(rig, LocatorConfig(vertical_offset_px="auto"))
    res = loc.locate(box12.left, right)
    assert loc.vertical_offset_px == 3
    rel, _ = _depth_errors(res, box12)
    assert len(res) >= 100 and np.mean(rel <= 0.05) >= 0.97
    assert len(res) > 1.5 * len(plain)
    # a well-rectified pair measures 0
    loc0 = qs.Locator(rig, LocatorConfig(vertical_offset_px="auto"))
    loc0.locate(box12.left, box12.right)
    assert loc0.vertical_offset_px == 0


def test_floor_pixels_are_not_where_bacteria_start(rig, box12):
    # in robot mode a random pixel that matches at the floor's own disparity is skipped: fewer
    # bacteria land on the floor and tumble, for the same points on what is an obstacle
    # (full-resolution bases only: with coarse ones the back wall's 5 m texture tiles become
    # matchable too and share the bacteria with the box, see test_coarse_texture_is_matched_on_a_coarser_level)
    off = [qs.locate(box12.left, box12.right, rig, seed=s, floor_skip_similarity=None, base_levels=0) for s in range(3)]
    on = [qs.locate(box12.left, box12.right, rig, seed=s, base_levels=0) for s in range(3)]
    assert sum(r.stats["tumbles"] for r in on) < 0.9 * sum(r.stats["tumbles"] for r in off)
    assert sum(len(r) for r in on) >= sum(len(r) for r in off)
    for r in on:
        _, label = _depth_errors(r, box12)
        assert np.sum(label == 3) >= 80


def test_immigrants_avoid_where_the_far_wall_was_sensed(rig):
    # a wall beyond the volume (4 m > 3 m) fills most of the view: bacteria that sensed it leave
    # a repellent, so later immigrants tumble less and more of them settle on the box
    pair = render_pair(box_scene(rig, box_z_m=1.5, box_x_m=0.1, wall_z_m=4.0), rig, preset="day", seed=5)
    runs = {a: [qs.locate(pair.left, pair.right, rig, seed=s, barren_repulsion=a) for s in range(4)]
            for a in (0.0, 2.0)}
    tumbles = {a: sum(r.stats["tumbles"] for r in rs) for a, rs in runs.items()}
    on_box = {a: sum(int(np.sum(_depth_errors(r, pair)[1] == 3)) for r in rs) for a, rs in runs.items()}
    assert tumbles[2.0] < 0.95 * tumbles[0.0]
    assert on_box[2.0] >= on_box[0.0]


def test_repeated_texture_far_behind_is_not_matched_at_an_alias(rig):
    # a checkerboard wall far behind the volume: at the coarsest level its squares blur, and a
    # bacterium recruited next to the box can lock onto a repeat of the pattern at the box's
    # disparity; the uniqueness test over the whole ray on a finer level rejects it
    wall = Texture(kind="checker", scale_m=4.84, frequency=14, contrast=0.93, seed=3)
    scene = box_scene(rig, box_z_m=2.2, box_x_m=0.1, box_size_m=(0.25, 0.6, 0.25), wall_z_m=9.46, wall_texture=wall)
    pair = render_pair(scene, rig, preset="day", seed=2)

    def bad_share(**kw):
        bad = n = 0
        for s in range(3):
            res = qs.locate(pair.left, pair.right, rig, seed=s, **kw)
            rel, _ = _depth_errors(res, pair)
            bad += int(np.sum(rel > 0.05))
            n += len(res)
        return bad / max(n, 1)

    assert bad_share() <= 0.02
    assert bad_share(uniqueness_span_px=64) > 0.04  # a span that misses the repeat does not


def test_plain_box_is_found_along_its_crease(rig):
    # a plain box shows no texture but the crease between its two lit faces: with
    # flat_receptor_std the flat receptors across it are skipped, and pioneers there recruit
    # along the crease
    plain = Texture(kind="plain", color_bgr=(0.5, 0.6, 0.7))
    scene = box_scene(rig, box_z_m=1.2, box_x_m=0.1, box_size_m=(0.4, 0.5, 0.4), wall_z_m=4.0, texture=plain)
    scene = dataclasses.replace(scene, obstacles=(dataclasses.replace(scene.obstacles[0], yaw_deg=30.0),))
    pair = render_pair(scene, rig, preset="day", seed=0)
    # faint surfaces off: on this scene bacteria sensing the plain faces beside the crease on
    # the top level took from the crease's recruits (box points in seeds 0-2: 10, 14, 5 without,
    # 4, 6, 3 with them, none wrong either way)
    res = qs.locate(pair.left, pair.right, rig, seed=0, flat_receptor_std=3.0, faint_texture_min=0.0)
    rel, label = _depth_errors(res, pair)
    on_box = label == 3
    assert on_box.sum() >= 10 and np.all(rel[on_box] <= 0.05)
    near = [o for o in res.obstacles if np.mean(label[res.obstacle == o.id] == 3) > 0.8]
    assert near and abs(near[0].nearest_distance - 1.2) / 1.2 <= 0.1
    # by default every receptor must match on its own: the crease's points are rejected
    strict = qs.locate(pair.left, pair.right, rig, seed=0, faint_texture_min=0.0)
    assert np.sum(_depth_errors(strict, pair)[1] == 3) < 3
    # without recruitment along the crease, fewer points gather there
    lone = qs.locate(pair.left, pair.right, rig, seed=0, flat_receptor_std=3.0, edge_recruitment=False,
                     faint_texture_min=0.0)
    assert np.sum(_depth_errors(lone, pair)[1] == 3) < on_box.sum()


def test_edge_direction_of_a_straight_edge():
    from quorumstereo.colony import _edge_direction

    img = np.zeros((40, 40), np.uint8)
    img[:, 20:] = 200  # a vertical edge: it runs along v
    out = np.zeros(4)
    _edge_direction(img, 20, 20, out)
    assert out[2] == pytest.approx(1.0) and abs(out[0]) < 1e-9 and abs(out[1]) == pytest.approx(1.0)
    img = np.triu(np.full((40, 40), 200, np.uint8))  # a diagonal edge
    _edge_direction(img, 20, 20, out)
    assert out[2] > 0.9 and abs(abs(out[0]) - abs(out[1])) < 1e-6
    _edge_direction(np.full((40, 40), 7, np.uint8), 20, 20, out)
    assert out[2] == 0.0



def _flat_sides_case(left_bg, box_shade_left, box_shade_right, d_bg, d_fg, edge_u=160, W=320, H=240):
    """Rows of a left/right pair: a background (``left_bg``: (H, W) float array or None for
    flat) at disparity ``d_bg`` and, from column ``edge_u`` on, a plain box at ``d_fg`` whose
    face changes shade at ``edge_u + 40`` (a crease)."""
    us = np.arange(W, dtype=np.float64)
    bg = np.full((H, W + 200), 120.0) if left_bg is None else left_bg
    left = np.empty((H, W))
    right = np.empty((H, W))
    for img, shift in ((left, 0.0), (right, 1.0)):
        # the background's texture is anchored on the surface: the right image sees it d_bg to the left
        src = np.round(us + shift * d_bg).astype(int) + 100
        img[:] = bg[:, src]
        box_u = us + shift * d_fg  # where each right-image column lies in the left image on the box
        on = box_u >= edge_u
        img[:, on] = np.where(box_u[on] < edge_u + 40, box_shade_left, box_shade_right)
    return left.clip(0, 255).astype(np.uint8), right.clip(0, 255).astype(np.uint8)


def test_flat_sides_agree_rejects_a_silhouette_before_a_weak_wall():
    from quorumstereo.colony import _flat_sides_agree
    from quorumstereo.preprocess import build_pyramid

    rig = qs.StereoRig.seed().scaled(320, 240)
    loc = qs.Locator(rig, LocatorConfig(depth_range=(0.4, 3.0), flat_receptor_std=3.0))
    p, _, buf = loc._prepare(rig)
    assert p.flat_std == 3.0
    rng = np.random.default_rng(0)
    import cv2

    # a weakly textured wall: flat at full resolution (std < 3), textured two levels up
    wall = cv2.GaussianBlur(rng.normal(120.0, 40.0, (240, 520)), (0, 0), 6.0)
    wall = 120.0 + (wall - wall.mean()) * (6.0 / wall.std())
    d_fg, d_bg = 60.0, 30.0

    def agree(left, right, u, d):
        pl = tuple(build_pyramid(left, p.levels))
        pr = tuple(build_pyramid(right, p.levels))
        return _flat_sides_agree(pl, pr, p.check_level + 1, float(u), 120.0, d, p, buf.scratch, buf.acc, buf.stats)

    left, right = _flat_sides_case(wall, 150.0, 90.0, d_bg, d_fg)
    for u in (158.0, 159.0, 161.0, 162.0):  # astride the silhouette, either side of it
        assert not agree(left, right, u, d_fg)
    assert agree(left, right, 200.0, d_fg)  # the crease between two plain faces
    # behind a flat wall the silhouette cannot be told from a crease: it passes
    flat_l, flat_r = _flat_sides_case(None, 150.0, 90.0, d_bg, d_fg)
    assert agree(flat_l, flat_r, 159.0, d_fg)
    # the wall's side agrees when the box stands at the wall's own depth
    same_l, same_r = _flat_sides_case(wall, 150.0, 90.0, d_fg, d_fg)
    assert agree(same_l, same_r, 159.0, d_fg)


def test_left_right_check_rejects_a_repeat_whose_match_is_out_of_view(tmp_path):
    # rendered dev scene day_003 of seed 99: a striped box 0.62 m away fills the left of the view;
    # for its left columns the true match lies left of the right image, so the left pixel's ray
    # sees one stripe edge (a wrong one, 1.9 m) where the right pixel's ray sees several: the
    # left-right test's uniqueness along the right ray rejects them (10 wrong points without it)
    from quorumstereo.datasets import load_scene
    from quorumstereo.experiments import render_scene_set

    render_scene_set(tmp_path, n_day=4, n_night=0, seed=99, workers=1, progress=False)
    scene = load_scene(tmp_path / "day_003")
    truth = scene.extras["scene"]
    assert [o["kind"] for o in truth["obstacles"]] == ["box"] and truth["obstacles"][0]["n_pixels"] > 200_000
    rig = scene.rig.with_mount_height(truth["mount_height_m"])
    depth = qs.pfm.read_pfm(tmp_path / "day_003" / "depth0GT.pfm")
    for seed in range(3):
        res = qs.locate(scene.left, scene.right, rig, depth_range=(0.3, 3.0), seed=seed)
        ui = np.round(res.uv[:, 0]).astype(int)
        vi = np.round(res.uv[:, 1]).astype(int)
        rel = np.abs(res.points[:, 2] - depth[vi, ui]) / depth[vi, ui]
        assert np.sum(rel > 0.05) == 0, f"seed {seed}"


def test_base_level_is_the_finest_textured_level(rig):
    # the compiled choice of a point's base level against the obvious loop over the pyramid
    from quorumstereo.colony import _base_level
    from quorumstereo.kernels import sobel_texture
    from quorumstereo.locator import _engine_params, search_volume
    from quorumstereo.preprocess import build_pyramid

    pair = render_pair(box_scene(rig, box_z_m=1.2, box_x_m=0.1, wall_z_m=2.8), rig, preset="night", seed=4)
    grey = pair.left if pair.left.ndim == 2 else pair.left.mean(axis=2).astype(np.uint8)
    pyr = tuple(build_pyramid(grey, 3))
    cfg = LocatorConfig(base_levels=2)
    p = _engine_params(rig, cfg, search_volume(rig, cfg))
    assert p.base_max == 2 and p.levels == 3 and p.faint_min == cfg.faint_texture_min > 0
    rng = np.random.default_rng(0)
    levels_seen = set()
    for u, v in rng.uniform((20, 20), (rig.width - 21, rig.height - 21), size=(400, 2)):
        g = [sobel_texture(pyr[k], int(round((u + 0.5) / 2**k - 0.5)), int(round((v + 0.5) / 2**k - 0.5)))
             for k in range(4)]
        want = next((k for k in range(3) if g[k] >= cfg.texture_min), None)
        lev, tex = _base_level(pyr, u, v, p)
        if want is not None:
            assert (lev, tex) == (want, pytest.approx(g[want]))
        elif cfg.faint_texture_min <= g[3] < cfg.texture_min:
            # faint: the top level, its texture in units of the gate
            assert (lev, tex) == (3, pytest.approx(g[3] * cfg.texture_min / cfg.faint_texture_min))
        else:
            assert (lev, tex) == (0, pytest.approx(g[0]))
        levels_seen.add(lev)
    assert levels_seen == {0, 1, 2, 3}
    p_off = p._replace(faint_min=0.0)
    assert all(_base_level(pyr, u, v, p_off)[0] < 3 for u, v in rng.uniform(20, 500, size=(200, 2)))
    p0 = p._replace(base_max=0)
    assert all(_base_level(pyr, u, v, p0)[0] == 0 for u, v in rng.uniform(20, 500, size=(50, 2)))


@pytest.mark.parametrize("box_z_m, preset", [(0.8, "day"), (1.2, "night")])
def test_faint_box_is_found_on_the_top_level(rig, box_z_m, preset):
    # a box of very low contrast noise ("weak"): on levels 0-2 its Sobel texture is the sensor
    # noise's, below the gate; on the top level (8x8 means) the texture stands out, and faint
    # sensing finds the box there, its disparity refined a level below
    weak = Texture(kind="weak", scale_m=0.6, color_bgr=(0.45, 0.5, 0.55), seed=3)
    scene = box_scene(rig, box_z_m=box_z_m, box_size_m=(0.5, 0.6, 0.4), wall_z_m=3.5, texture=weak)
    pair = render_pair(scene, rig, preset=preset, seed=1)
    for seed in range(3):
        res = qs.locate(pair.left, pair.right, rig, seed=seed)
        rel, label = _depth_errors(res, pair)
        on_box = label == 3
        assert on_box.sum() >= 15 and np.all(rel[on_box] <= 0.05), f"seed {seed}"
        near = [o for o in res.obstacles if np.mean(label[res.obstacle == o.id] == 3) > 0.8]
        assert near and abs(near[0].nearest_distance - box_z_m) / box_z_m <= 0.03, f"seed {seed}"
        # without it the box is all but invisible (a repeat's resolution, off too, settles a
        # few bacteria on it on one of these pairs: a faint texture's peaks can fall on a grid)
        off = qs.locate(pair.left, pair.right, rig, seed=seed, faint_texture_min=0.0, repeat_budget=0)
        assert np.sum(_depth_errors(off, pair)[1] == 3) < 3, f"seed {seed}"


def test_faint_sensing_needs_a_top_level_of_8x8_means(rig):
    # faint sensing needs a top level of 8x8 means (3 levels); with 2 (Middlebury's span) or
    # fewer it stays off, and faint_texture_min=0 turns it off
    from quorumstereo.colony import _faint_on
    from quorumstereo.locator import _engine_params, search_volume

    for levels, on in ((3, True), (2, False), (1, False)):
        cfg = LocatorConfig(levels=levels)
        assert _faint_on(_engine_params(rig, cfg, search_volume(rig, cfg))) is on
    cfg = LocatorConfig(faint_texture_min=0.0)
    assert not _faint_on(_engine_params(rig, cfg, search_volume(rig, cfg)))
    with pytest.raises(ValueError, match="faint_texture_min"):
        LocatorConfig(faint_texture_min=-1.0)
    with pytest.raises(ValueError, match="faint_similarity"):
        LocatorConfig(faint_similarity=1.5)


def test_coarse_texture_is_matched_on_a_coarser_level(rig, box12):
    # box12's back wall at 2.8 m carries 5 m texture tiles: at full resolution most of it is too
    # smooth for the texture gate, a level or two coarser it is not. With coarse base levels the
    # colony finds it, at the accuracy the docs claim for every point
    from quorumstereo.kernels import sobel_texture

    grey = to_grey(box12.left)  # the colony's grey
    runs = {b: [qs.locate(box12.left, box12.right, rig, seed=s, base_levels=b) for s in range(3)] for b in (0, 2)}
    smooth = {}  # correct points where the full-resolution texture fails the gate
    for b, rs in runs.items():
        n = 0
        for r in rs:
            err, label = _depth_errors(r, box12)
            assert np.mean(err <= 0.05) >= 0.97
            g0 = np.array([sobel_texture(grey, int(round(u)), int(round(v))) for u, v in r.uv])
            n += int(np.sum((g0 < r.config["texture_min"]) & (err <= 0.05) & (label >= 2)))
        smooth[b] = n
    assert smooth[0] == 0  # the gate at full resolution
    assert smooth[2] >= 150
    for r in runs[2]:
        assert not [o for o in r.obstacles if o.nearest_distance < 1.0]  # nothing before the box
    with pytest.raises(ValueError, match=r"base_levels must be an integer in \[0, 2\]"):
        LocatorConfig(base_levels=3)


def test_depth_sort_is_the_stable_argsort():
    """The colony's depth order (a merge sort, the quorum sweep's) against numpy's stable sort,
    from the index order each frame starts with and from shuffled ones, ties included."""
    from quorumstereo.colony import _sort_by_depth

    rng = np.random.default_rng(0)
    for trial in range(200):
        m = int(rng.integers(0, 400))
        n = m + int(rng.integers(0, 5))
        work = np.zeros((n, 11))
        work[:, 2] = np.round(rng.uniform(0.3, 3.0, n), int(rng.integers(0, 3)))  # 0 decimals: many ties
        order = rng.permutation(n).astype(np.int64) if trial % 2 else np.arange(n, dtype=np.int64)
        want = order.copy()
        want[:m] = order[:m][np.argsort(work[order[:m], 2], kind="stable")]
        got = order.copy()
        _sort_by_depth(got, work, m, np.zeros(n, np.int64))
        np.testing.assert_array_equal(got, want)


def _silhouette_case(left_tex, right_tex, support_u, point_u, support_d=60.0):
    """A vertical step at column 400|401 of an 800x600 image between two halves, a point at
    ``point_u`` on row 300 at disparity 60 and, when given, another at ``support_u`` (disparity
    ``support_d``); returns the point's column after :func:`quorumstereo.colony._own_silhouettes`."""
    from quorumstereo.colony import STATE_REPORTED, _own_silhouettes
    from quorumstereo.preprocess import grey_pyramid

    rig = qs.StereoRig.seed()
    rng = np.random.default_rng(3)
    img = np.empty((600, 800), np.uint8)
    img[:, :401] = 60 + (rng.integers(0, 40, (600, 401)) if left_tex else 0)
    img[:, 401:] = 160 + (rng.integers(0, 40, (600, 399)) if right_tex else 0)
    loc = qs.Locator(rig)
    p, _, _ = loc._prepare(rig)
    Lp = tuple(grey_pyramid(img, p.levels))
    us = [point_u] + ([support_u] if support_u is not None else [])
    m = len(us)
    bu = np.array(us, float)
    bv = np.full(m, 300.0)
    bd = np.array([60.0, support_d][:m])
    bstate = np.full(m, STATE_REPORTED, np.int64)
    work = np.zeros((m, 11))
    work[:, 5] = 0  # base level: full resolution
    _own_silhouettes(Lp, p, bu, bv, bd, bstate, work, np.zeros((5, m)), m)
    return bu[0]


def test_a_point_beside_a_silhouette_moves_to_its_surfaces_side():
    # the other point at its disparity lies left of the step: the surface is there
    assert _silhouette_case(False, False, support_u=370, point_u=402) == 400
    assert _silhouette_case(True, False, support_u=370, point_u=403) == 400
    # on the right: a point left of the step moves to its right
    assert _silhouette_case(False, False, support_u=430, point_u=399) == 401
    assert _silhouette_case(False, True, support_u=430, point_u=398) == 401
    # already on its surface's side, or nothing says which side: it stays
    assert _silhouette_case(False, False, support_u=370, point_u=399) == 399
    assert _silhouette_case(False, False, support_u=None, point_u=402) == 402
    # a neighbour at another disparity (the far surface's) says nothing
    assert _silhouette_case(False, False, support_u=370, point_u=402, support_d=58.0) == 402
    # texture on both sides: no silhouette (the receptor tests judge such a point)
    assert _silhouette_case(True, True, support_u=370, point_u=402) == 402
