"""The compiled renderer against the numpy reference: the same pixels, bit for bit."""

from __future__ import annotations

import math

import numpy as np
import pytest

from quorumstereo import synth
from quorumstereo.rig import StereoRig
from quorumstereo.synth import (
    Box, Cylinder, Floor, Lighting, Pole, Scene, Shelf, Table, Texture, Wall, preset_effects, random_scene,
    render_images, render_pair,
)

FIELDS = ("left", "right", "depth_m", "disparity_px", "label", "occluded")


@pytest.fixture(scope="module")
def rig() -> StereoRig:
    return StereoRig.seed(width=160, height=120)


def pose(x: float, z: float, heading: float) -> np.ndarray:
    c, s = math.cos(heading), math.sin(heading)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]]
    T[0, 3], T[2, 3] = x, z
    return T


def render_both(monkeypatch, scene, rig, **kw):
    monkeypatch.setattr(synth, "_RENDERER", "numpy")
    ref = render_pair(scene, rig, **kw)
    monkeypatch.setattr(synth, "_RENDERER", "numba")
    new = render_pair(scene, rig, **kw)
    return ref, new


def assert_same(ref, new):
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(new, f), getattr(ref, f), err_msg=f)
    assert new.obstacles == ref.obstacles


def every_kind_scene() -> Scene:
    """Every part kind and texture kind (plain, photo mirrored, stripes, checker, noise, weak)."""
    tex = {k: Texture(kind=k, scale_m=0.7, seed=i + 1, color_bgr=(0.5, 0.55, 0.6), image="brick")
           for i, k in enumerate(synth.TEXTURE_KINDS)}
    return Scene(
        floor=Floor(Texture(kind="noise", scale_m=4.0, seed=3)),
        walls=(Wall.back(4.0, tex["photo"]), Wall.side(-1.6, tex["stripes"]), Wall.side(1.7, tex["weak"])),
        obstacles=(Box(-0.5, 1.3, (0.3, 0.5, 0.3), 25.0, tex["checker"]),
                   Cylinder(0.45, 1.6, 0.18, 0.7, tex["noise"]),
                   Pole(0.05, 2.2, 0.03, 1.8, tex["plain"]),
                   Table(0.2, 2.8, (0.9, 0.5), 0.7, 0.04, 0.05, -20.0, tex["noise"], tex["stripes"]),
                   Shelf(-0.6, 2.6, (0.6, 0.06, 0.3), 0.8, 10.0, tex["weak"])),
        lighting=Lighting(direction=(-0.3, 1.0, -0.5)))


@pytest.mark.parametrize("case", ["plain_pose", "turned", "night", "supersampled", "inside_a_box"])
def test_kernels_give_the_reference_pixels(monkeypatch, rig, case):
    scene = every_kind_scene()
    kw = {"seed": 4}
    if case == "turned":
        kw["T_world_rig"] = pose(0.3, 0.4, 0.5)
        kw["effects_left"], kw["effects_right"] = preset_effects("day", rng=np.random.default_rng(2))
    elif case == "night":
        kw["preset"] = "night"
        kw["T_world_rig"] = pose(-0.2, 0.8, -0.4)
    elif case == "supersampled":
        kw["supersample"] = 2
        kw["T_world_rig"] = pose(0.0, 1.0, 0.2)
    elif case == "inside_a_box":  # parts around and behind the camera: no screen culling
        kw["T_world_rig"] = pose(0.2, 2.8, 1.2)
    ref, new = render_both(monkeypatch, scene, rig, **kw)
    assert_same(ref, new)
    assert new.left.std() > 5


def test_kernels_match_on_random_scenes(monkeypatch, rig):
    for i in range(4):
        scene = random_scene(np.random.default_rng(300 + i), rig, n_obstacles=(2, 5))
        el, er = preset_effects("day", rng=np.random.default_rng(i))
        ref, new = render_both(monkeypatch, scene, rig, T_world_rig=pose(0.1 * i, 0.2, 0.1 - 0.1 * i),
                               effects_left=el, effects_right=er, seed=i)
        assert_same(ref, new)


def test_render_images_are_the_pairs_images(rig):
    scene = every_kind_scene()
    kw = {"T_world_rig": pose(0.1, 0.5, 0.3), "preset": "day", "seed": 9}
    pair = render_pair(scene, rig, **kw)
    left, right = render_images(scene, rig, **kw)
    np.testing.assert_array_equal(left, pair.left)
    np.testing.assert_array_equal(right, pair.right)
    # and a second call gives fresh arrays (the work arrays are internal)
    left2, _ = render_images(scene, rig, **kw)
    assert left2 is not left and np.array_equal(left2, left)
    with pytest.raises(ValueError, match="Scene"):
        render_images("room", rig)
    with pytest.raises(ValueError, match="supersample"):
        render_images(scene, rig, supersample=9)


def test_np_mod_for_powers_of_two():
    rng = np.random.default_rng(5)
    a = np.concatenate([rng.normal(0, 300, 5000), rng.normal(0, 1e-3, 500), [0.0, -0.0, -1e-300, 512.0, -512.0]])
    for b in (1.0, 2.0, 64.0, 512.0):
        got = np.array([synth._np_mod_pow2(x, b) for x in a])
        np.testing.assert_array_equal(got, np.mod(a, b))


def test_texture_levels_share_one_buffer():
    levels, mode = synth._texture_levels(Texture(kind="noise", seed=77))
    assert mode == "wrap" and levels[0].shape == (synth._TEX_N + 2, synth._TEX_N + 2, 3)
    assert levels[-1].shape == (3, 3, 3)
    base = levels[0].base
    assert base is not None and base.ndim == 1 and all(lv.base is base for lv in levels)
    assert base.size == sum(lv.size for lv in levels)
