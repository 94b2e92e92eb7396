"""Repeated textures (stripes, checkerboards): the colony's resolution of their repeats."""

import numpy as np
import pytest

import quorumstereo as qs
from quorumstereo.colony import EngineBuffers, _resolve_repeat
from quorumstereo.config import LocatorConfig
from quorumstereo.locator import _engine_params, search_volume
from quorumstereo.preprocess import grey_pyramid
from quorumstereo.synth import Texture, box_scene, render_pair

PERIOD_PX = 24.0
D_FACE = 100  # the striped face's disparity (px)
D_BACK = 20  # the background's


@pytest.fixture(scope="module")
def rig():
    return qs.StereoRig.seed()


def _stripes(u):
    return 128.0 + 70.0 * np.clip(3.0 * np.sin(2.0 * np.pi * u / PERIOD_PX), -1.0, 1.0)


def _pair(face_cols, *, seed=0):
    """A rectified 800x600 pair by construction: a striped face (``face_cols`` of the left
    image, rows 180-420) at ``D_FACE`` px before a random background at ``D_BACK`` px.
    The stripes are painted on the face, so the right image sees them shifted with it."""
    rng = np.random.default_rng(seed)
    H, W = 600, 800
    back = rng.uniform(0, 255, (H, W + D_BACK + 8))
    k = np.ones(5) / 5.0  # a texture a few pixels coarse, not the sensor's noise
    back = np.apply_along_axis(lambda r: np.convolve(r, k, "same"), 1, back)
    back = np.apply_along_axis(lambda c: np.convolve(c, k, "same"), 0, back)
    back = 60.0 + 1.5 * (back - back.mean())
    left = back[:, D_BACK:D_BACK + W].copy()  # the background point at left column u sits at back[u + D_BACK]
    right = back[:, :W].copy()
    u = np.arange(W, dtype=float)
    lo, hi = face_cols
    rows = slice(180, 420)
    face_left = (u >= lo) & (u < hi)
    face_right = (u >= lo - D_FACE) & (u < hi - D_FACE)
    left[rows, face_left] = _stripes(u[face_left] - lo)
    right[rows, face_right] = _stripes(u[face_right] - (lo - D_FACE))
    return tuple(np.clip(np.round(a), 0, 255).astype(np.uint8) for a in (left, right))


def _resolve(rig, left, right, u, v, *, swap=False):
    cfg = LocatorConfig(depth_range=(0.3, 3.0))
    p = _engine_params(rig, cfg, search_volume(rig, cfg))._replace(dv=0)
    buf = EngineBuffers(cfg.agents, int(np.ceil(p.d_max - min(p.d_min, p.d_guard))) + 4)
    pl, pr = grey_pyramid(left, p.levels), grey_pyramid(right, p.levels)
    lo, hi = (p.d_guard, p.d_max) if swap else (p.d_min, p.d_max)
    return _resolve_repeat(tuple(pl), tuple(pr), float(u), float(v), lo, hi, p, buf.scratch, buf.acc, buf.stats, swap)


def test_a_striped_face_of_finite_width_is_resolved(rig):
    # the stripes match at D_FACE and at every repeat D_FACE +- k * PERIOD_PX; along the row the
    # face's windows match at D_FACE over the whole face, at a repeat over less of it
    left, right = _pair((300, 560))
    for u, v in ((330, 250), (420, 300), (520, 380)):
        d, lev, ok, u_lo, u_hi = _resolve(rig, left, right, u, v)
        assert ok and abs(d - D_FACE) <= 1.0 and u_lo == u_hi == -1, (u, v, d, lev, ok)
        # the right pixel's ray, resolved the same way, comes back (the left-right check)
        d2, _, ok2, _, _ = _resolve(rig, left, right, u - d, v, swap=True)
        assert ok2 and abs(d2 - D_FACE) <= 1.0, (u, v, d2)


def test_stripes_without_ends_stay_unresolved(rig):
    # stripes across the whole row: no end tells the repeats apart, so no peak is chosen, and
    # the stretch of the row the walks covered (so that no ray there is tried again) holds it
    left, right = _pair((0, 800))
    for u, v in ((330, 250), (420, 300)):
        _, _, ok, u_lo, u_hi = _resolve(rig, left, right, u, v)
        assert not ok and 0 <= u_lo < u - 40 and u + 40 < u_hi < 800, (u, v, u_lo, u_hi)
    # further right the ray holds more repeats than the resolution keeps track of
    assert not _resolve(rig, left, right, 600, 380)[2]


def test_checkered_box_is_found_with_repeats_resolved(rig):
    # a checkered box at 1.5 m: every window on it matches at its repeats too, and fails the
    # uniqueness test; resolved by the face's extent, its points are where the box is
    checker = Texture(kind="checker", scale_m=0.6, color_bgr=(0.45, 0.5, 0.55), seed=3, frequency=8)
    scene = box_scene(rig, box_z_m=1.5, box_size_m=(0.5, 0.6, 0.4), wall_z_m=3.5, texture=checker)
    pair = render_pair(scene, rig, preset="day", seed=1)
    on, off = 0, 0
    for seed in range(3):
        res = qs.locate(pair.left, pair.right, rig, seed=seed)
        ui, vi = np.round(res.uv[:, 0]).astype(int), np.round(res.uv[:, 1]).astype(int)
        z_true, label = pair.depth_m[vi, ui], pair.label[vi, ui]
        rel = np.abs(res.points[:, 2] - z_true) / z_true
        on_box = label == 3
        assert on_box.sum() >= 15 and np.all(rel[on_box] <= 0.05), f"seed {seed}"
        near = [o for o in res.obstacles if np.mean(label[res.obstacle == o.id] == 3) > 0.8]
        assert near and abs(near[0].nearest_distance - 1.5) / 1.5 <= 0.03, f"seed {seed}"
        on += int(on_box.sum())
        plain = qs.locate(pair.left, pair.right, rig, seed=seed, repeat_budget=0)
        off += int(np.sum(pair.label[np.round(plain.uv[:, 1]).astype(int), np.round(plain.uv[:, 0]).astype(int)] == 3))
    assert off <= on / 3, (on, off)  # without the resolution the box is hardly seen


def test_repeat_budget_is_checked():
    with pytest.raises(ValueError, match="repeat_budget"):
        LocatorConfig(repeat_budget=-1)
