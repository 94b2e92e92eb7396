"""Side faces: vertical surfaces seen obliquely, matched with windows stretched along their slant."""

import dataclasses

import numpy as np
import pytest

import quorumstereo as qs
from quorumstereo.kernels import LOWEST, slant_score
from quorumstereo.synth import Box, Texture, box_scene, render_pair


def _slant_score_numpy(left, right, u, v, d, slant, r, dv=0):
    """The obvious version: column ``u + i`` at disparity ``d + slant i``, right rows interpolated."""
    i = np.arange(-r, r + 1)
    a = left[v - r:v + r + 1, u - r:u + r + 1].astype(float)
    x = u + i - (d + slant * i)
    rows = right[v + dv - r:v + dv + r + 1].astype(float)
    cols = np.arange(right.shape[1])
    b = np.stack([np.interp(x, cols, row) for row in rows])
    a, b = a - a.mean(), b - b.mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den)


def test_slant_score_matches_the_numpy_version():
    rng = np.random.default_rng(7)
    left = rng.integers(0, 256, (60, 160), dtype=np.uint8)
    right = rng.integers(0, 256, (60, 160), dtype=np.uint8)
    for _ in range(200):
        r = int(rng.integers(1, 6))
        u, v = int(rng.integers(40, 150 - r)), int(rng.integers(r + 2, 58 - r - 2))
        d, slant, dv = float(rng.uniform(0, 30)), float(rng.uniform(-0.95, 0.95)), int(rng.integers(-2, 3))
        got = slant_score(left, right, u, v, d, slant, radius=r, dv=dv)
        assert got == pytest.approx(_slant_score_numpy(left, right, u, v, d, slant, r, dv), abs=1e-9)


def test_slant_score_finds_the_plane_it_was_made_with():
    # a left image made from the right one along a plane whose disparity is 20 + 0.6 (u - 100)
    rng = np.random.default_rng(1)
    right = rng.integers(0, 256, (40, 240), dtype=np.uint8).astype(float)
    u = np.arange(240)
    src = u - (20 + 0.6 * (u - 100))
    left = np.stack([np.interp(src, u, row) for row in right]).round().astype(np.uint8)
    right = right.astype(np.uint8)
    scores = {s: slant_score(left, right, 100, 20, 20.0, s) for s in (-0.6, 0.0, 0.3, 0.6, 0.8)}
    assert max(scores, key=scores.get) == 0.6
    assert scores[0.6] > 0.95 > scores[0.0]
    # an upright window is the plain ZNCC of two square windows
    assert slant_score(left, right, 100, 20, 20.0, 0.0) == pytest.approx(
        _slant_score_numpy(left, right, 100, 20, 20.0, 0.0, 4), abs=1e-12)


def test_slant_score_outside_the_images_and_bad_arguments():
    img = np.full((30, 60), 100, np.uint8)
    assert slant_score(img, img, 2, 15, 0.0, 0.0) == LOWEST  # the window leaves the left image
    assert slant_score(img, img, 30, 15, 40.0, 0.0) == LOWEST  # ... and the right one
    with pytest.raises(ValueError, match="below 1"):
        slant_score(img, img, 30, 15, 5.0, 1.0)
    with pytest.raises(ValueError, match="similarity must be one of"):
        slant_score(img, img, 30, 15, 5.0, 0.0, similarity="sad")


@pytest.fixture(scope="module")
def oblique():
    """A box turned so that one of its sides is seen obliquely (its plane passes 0.3 m from the
    cameras: its disparity changes by up to 0.9 px per column) beside a face that looks at them."""
    rig = qs.StereoRig.seed()
    scene = box_scene(rig, box_z_m=1.0, wall_z_m=3.0)
    box = Box(x_m=0.2, z_m=1.16, size_m=(0.53, 0.98, 0.24), yaw_deg=-56.0,
              texture=Texture(kind="noise", scale_m=0.5, seed=5))
    return rig, render_pair(dataclasses.replace(scene, obstacles=(box,)), rig, preset="day", seed=4)


def _oblique_points(res, pair, rig):
    d_true = rig.focal_baseline / pair.depth_m - rig.doffs
    slope = np.zeros_like(d_true)
    slope[:, 3:-3] = (d_true[:, 6:] - d_true[:, :-6]) / 6.0
    u = np.round(res.uv[:, 0]).astype(int)
    v = np.round(res.uv[:, 1]).astype(int)
    # on a face slanted 0.5 to 1 px a column (steeper: a finite difference across a depth edge)
    on_side = (np.abs(slope[v, u]) >= 0.5) & (np.abs(slope[v, u]) <= 1.0) & (pair.label[v, u] == 3)
    return on_side, np.abs(res.disparity - d_true[v, u])


def test_side_faces_find_the_oblique_side_of_a_box(oblique):
    rig, pair = oblique
    plain = qs.locate(pair.left, pair.right, rig, seed=4)
    side = qs.locate(pair.left, pair.right, rig, seed=4, side_probes=8)
    on_plain, _ = _oblique_points(plain, pair, rig)
    on_side, err = _oblique_points(side, pair, rig)
    assert plain.stats["side_faces"] == 0
    assert on_plain.sum() <= 5, "upright windows should hardly match the oblique side"
    assert side.stats["side_faces"] >= 20
    assert on_side.sum() >= 20
    assert np.all(err[on_side] <= 1.0)
    assert np.mean(err <= 2.0) >= 0.99
    # the side face's points belong to the box's obstacle
    box_ids = {int(i) for i in side.obstacle[on_side] if i >= 0}
    assert len(box_ids) == 1


def test_side_faces_are_deterministic(oblique):
    rig, pair = oblique
    a = qs.locate(pair.left, pair.right, rig, seed=2, side_probes=8)
    b = qs.locate(pair.left, pair.right, rig, seed=2, side_probes=8)
    assert np.array_equal(a.points, b.points) and np.array_equal(a.uv, b.uv)


def test_side_probes_must_be_a_count():
    with pytest.raises(ValueError, match="side_probes"):
        qs.LocatorConfig(side_probes=-1)
    with pytest.raises(ValueError, match="side_similarity"):
        qs.LocatorConfig(side_similarity=1.5)


@pytest.mark.parametrize("levels", [0, 2])
def test_side_faces_on_shallower_pyramids(oblique, levels):
    # the wide search runs on level 2, or on the coarsest level there is; the colony runs as it
    # would without side faces, and the points they add lie on the side, within 1 px
    rig, pair = oblique
    many, good = 0, []
    for seed in range(5):  # a run's probes may all miss the side (1 or 2 of 10 seeds)
        plain = qs.locate(pair.left, pair.right, rig, seed=seed, levels=levels)
        res = qs.locate(pair.left, pair.right, rig, seed=seed, side_probes=8, levels=levels)
        before = {tuple(p) for p in plain.uv}
        added = np.array([tuple(p) not in before for p in res.uv])
        assert added.sum() == res.stats["side_faces"]
        many += res.stats["side_faces"] >= 5
        on_side, err = _oblique_points(res, pair, rig)
        good.extend(on_side[added] & (err[added] <= 1.0))
    # (over 10 seeds and both depths: 5 of about 480 points at the side's border, 1 off by 2.8 px)
    assert many >= 3 and np.mean(good) >= 0.95
