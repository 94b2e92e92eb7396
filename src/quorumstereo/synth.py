"""Synthetic indoor scenes rendered as rectified stereo pairs, with exact ground truth.

A scene is described by frozen dataclasses in a **world frame** with the rig frame's axes
(metres, ``x`` right, ``y`` up, ``z`` forward): an infinite :class:`Floor`, :class:`Wall`
planes and obstacles standing on the floor (:class:`Box`, :class:`Cylinder`, :class:`Pole`,
:class:`Table`) or hanging above it (:class:`Shelf`). The rig sits at ``T_world_rig``
(4x4, identity by default, so that by default the world frame *is* the rig frame and the
floor is the plane ``y = -rig.mount_height_m``).

:func:`render_pair` casts one ray per pixel centre (or ``supersample**2`` rays per pixel)
from each optical centre, vectorised with numpy: rays are processed in bands of rows, each
obstacle part is only tested against the rays inside its projected bounding rectangle.
Textures are anchored on the surfaces (surface coordinates in metres), sampled bilinearly
with trilinear mip-mapping, so that the two views see the same texture at the same 3D point.
Shading is Lambertian (a directional light, an ambient term and an optional headlight at the
rig, the "LED" of the ``night`` preset). Per-camera :class:`CameraEffects` (gain, offset,
white balance, blur, Gaussian noise, vignetting) are applied afterwards, seeded.

Ground truth is exact and given for the left view: depth (rig-frame ``z``), disparity
``fx b / z - doffs``, a label image (0 nothing, 1 floor, 2 wall, ``3 + k`` obstacle ``k``),
the occlusion mask (a ray is cast from the right optical centre to every left 3D point) and,
per obstacle, its analytic nearest forward distance and rig-frame bounding box.

:func:`write_scene` writes a Middlebury-style folder (``im0.png``, ``im1.png``,
``calib.txt``, ``disp0GT.pfm``, ``mask0nocc.png``) plus ``depth0GT.pfm``, ``labels0.png``
and ``scene.json``; :func:`command_render` writes many random scenes.
"""

from __future__ import annotations

import functools
import json
import math
import os
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import ClassVar, Mapping, NamedTuple, Sequence, Union

import cv2
import numpy as np
from numba import njit

from .pfm import read_pfm, write_pfm
from .rig import StereoRig, atomic_write_bytes, atomic_write_text

__all__ = [
    "Texture", "Lighting", "CameraEffects", "Floor", "Wall", "Box", "Cylinder", "Pole", "Table",
    "Shelf", "Scene", "ObstacleTruth", "RenderedPair", "SceneExtras",
    "render_pair", "render_images", "random_scene", "box_scene", "write_scene", "read_scene_extras",
    "preset_effects", "preset_lighting", "scene_seed", "command_render",
    "ObstacleSpec", "TEXTURE_KINDS", "PHOTO_TEXTURES", "OBSTACLE_KINDS", "PRESETS", "DEFAULT_TEXTURE_WEIGHTS",
    "LABEL_NOTHING", "LABEL_FLOOR", "LABEL_WALL", "LABEL_FIRST_OBSTACLE",
]

TEXTURE_KINDS = ("noise", "photo", "plain", "weak", "stripes", "checker")
#: ``skimage.data`` images usable as ``Texture(kind="photo", image=...)`` (BSD licensed).
PHOTO_TEXTURES = ("brick", "grass", "gravel", "camera", "moon", "astronaut", "coffee", "chelsea", "rocket")
OBSTACLE_KINDS = ("box", "cylinder", "pole", "table", "shelf")
PRESETS = ("day", "night")

LABEL_NOTHING, LABEL_FLOOR, LABEL_WALL, LABEL_FIRST_OBSTACLE = 0, 1, 2, 3

SCENE_FORMAT = "quorumstereo-synth-scene"
SCENE_FORMAT_VERSION = 1

#: Texture tiles are ``_TEX_N x _TEX_N`` texels (a power of two, for the mip pyramid).
_TEX_N = 512
#: Rays per band: bounds the memory of a render and keeps arrays cache friendly.
_BAND_RAYS = 1 << 16
_EPS_T = 1e-9

DEFAULT_TEXTURE_WEIGHTS = {"noise": 0.35, "photo": 0.30, "plain": 0.08, "weak": 0.09,
                           "stripes": 0.09, "checker": 0.09}


# ---------------------------------------------------------------------- validation helpers
def _finite(name: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def _positive(name: str, v) -> float:
    v = _finite(name, v)
    if v <= 0:
        raise ValueError(f"{name} must be positive, got {v!r}")
    return v


def _nonneg(name: str, v) -> float:
    v = _finite(name, v)
    if v < 0:
        raise ValueError(f"{name} must be >= 0, got {v!r}")
    return v


def _vec(name: str, v, n: int = 3) -> tuple[float, ...]:
    try:
        t = tuple(v)
    except TypeError:
        raise ValueError(f"{name} must be a sequence of {n} numbers, got {v!r}") from None
    if len(t) != n:
        raise ValueError(f"{name} must have {n} numbers, got {len(t)}")
    return tuple(_finite(name, x) for x in t)


def _int(name: str, v, *, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {v!r}")
    v = int(v)
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f"[{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
        raise ValueError(f"{name} must be in {rng}, got {v}")
    return v


def _choice(name: str, v, choices: Sequence[str]) -> str:
    if v not in choices:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, choices))}; got {v!r}")
    return v


def _set(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)


# ---------------------------------------------------------------------- scene description
@dataclass(frozen=True)
class Texture:
    """How a surface looks: an albedo pattern anchored on the surface.

    Parameters
    ----------
    kind : str
        ``"noise"`` (seeded multi-octave value noise, good for matching), ``"photo"``
        (a ``skimage.data`` image, see :data:`PHOTO_TEXTURES`; procedural noise if
        scikit-image is missing), ``"plain"`` (uniform colour), ``"weak"`` (noise of very
        low contrast), ``"stripes"`` (vertical stripes) or ``"checker"``.
    scale_m : float
        Side of one texture tile on the surface, metres (tiles repeat; photos are mirrored).
    color_bgr : (3,) float
        Mean albedo per channel, in [0, 1], BGR order.
    contrast : float
        Amplitude of the pattern relative to the mean (1 = the kind's natural contrast).
    seed : int
        Seed of the noise patterns.
    image : str
        Name of the ``skimage.data`` image for ``kind="photo"``.
    grey : bool
        Convert a colour photo to grey (then tinted by ``color_bgr``).
    frequency : int
        Stripes or checks per tile.
    """

    kind: str = "noise"
    scale_m: float = 0.5
    color_bgr: tuple[float, float, float] = (0.6, 0.6, 0.6)
    contrast: float = 1.0
    seed: int = 0
    image: str = "brick"
    grey: bool = False
    frequency: int = 8

    def __post_init__(self) -> None:
        _choice("Texture.kind", self.kind, TEXTURE_KINDS)
        _set(self, "scale_m", _positive("Texture.scale_m", self.scale_m))
        c = _vec("Texture.color_bgr", self.color_bgr)
        if not all(0.0 <= x <= 1.0 for x in c):
            raise ValueError(f"Texture.color_bgr must lie in [0, 1], got {c}")
        _set(self, "color_bgr", c)
        _set(self, "contrast", _nonneg("Texture.contrast", self.contrast))
        _set(self, "seed", _int("Texture.seed", self.seed, lo=0))
        if self.kind == "photo":
            _choice("Texture.image", self.image, PHOTO_TEXTURES)
        _set(self, "grey", bool(self.grey))
        _set(self, "frequency", _int("Texture.frequency", self.frequency, lo=1, hi=_TEX_N // 4))


@dataclass(frozen=True)
class Lighting:
    """Scene lighting: ambient + Lambertian directional light + optional headlight.

    Parameters
    ----------
    direction : (3,) float
        Direction *towards* the light, world frame (normalised on construction).
    ambient, diffuse : float
        Weights of the ambient term and of the directional light.
    headlight : float
        Strength of a point light at the rig centre (0 = off), falling off as
        ``1 / (1 + (r / headlight_range_m)**2)`` with the distance ``r``.
    headlight_range_m : float
    color_bgr : (3,) float
        Colour of the light (multiplies the albedo).
    """

    direction: tuple[float, float, float] = (-0.3, 1.0, -0.6)
    ambient: float = 0.45
    diffuse: float = 0.55
    headlight: float = 0.0
    headlight_range_m: float = 2.0
    color_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        d = np.array(_vec("Lighting.direction", self.direction))
        nrm = float(np.linalg.norm(d))
        if nrm == 0:
            raise ValueError("Lighting.direction must not be zero")
        _set(self, "direction", tuple(float(x) for x in d / nrm))
        for n in ("ambient", "diffuse", "headlight"):
            _set(self, n, _nonneg(f"Lighting.{n}", getattr(self, n)))
        _set(self, "headlight_range_m", _positive("Lighting.headlight_range_m", self.headlight_range_m))
        c = _vec("Lighting.color_bgr", self.color_bgr)
        if not all(x >= 0 for x in c):
            raise ValueError(f"Lighting.color_bgr must be >= 0, got {c}")
        _set(self, "color_bgr", c)


@dataclass(frozen=True)
class CameraEffects:
    """Per-camera image effects, applied after rendering (defaults: none).

    ``image = clip(blur(255 * radiance * gain * white_balance * vignette) + offset + noise)``

    Parameters
    ----------
    gain : float
        Multiplies the image.
    offset : float
        Added, in grey levels (0..255 scale).
    white_balance_bgr : (3,) float
        Per-channel gains, BGR.
    noise_sigma : float
        Standard deviation of additive Gaussian noise, grey levels.
    blur_sigma_px : float
        Gaussian blur, pixels (0 = none).
    vignetting : float
        Relative darkening at the image corners, ``1 - vignetting * (r / r_corner)**2``, in [0, 1).
    """

    gain: float = 1.0
    offset: float = 0.0
    white_balance_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)
    noise_sigma: float = 0.0
    blur_sigma_px: float = 0.0
    vignetting: float = 0.0

    def __post_init__(self) -> None:
        _set(self, "gain", _nonneg("CameraEffects.gain", self.gain))
        _set(self, "offset", _finite("CameraEffects.offset", self.offset))
        wb = _vec("CameraEffects.white_balance_bgr", self.white_balance_bgr)
        if not all(x >= 0 for x in wb):
            raise ValueError(f"CameraEffects.white_balance_bgr must be >= 0, got {wb}")
        _set(self, "white_balance_bgr", wb)
        _set(self, "noise_sigma", _nonneg("CameraEffects.noise_sigma", self.noise_sigma))
        _set(self, "blur_sigma_px", _nonneg("CameraEffects.blur_sigma_px", self.blur_sigma_px))
        v = _nonneg("CameraEffects.vignetting", self.vignetting)
        if v >= 1:
            raise ValueError(f"CameraEffects.vignetting must be in [0, 1), got {v}")
        _set(self, "vignetting", v)


@dataclass(frozen=True)
class Floor:
    """The infinite floor plane ``y = floor_y`` (see :attr:`Scene.floor_y_m`); label 1.

    Surface coordinates are the world ``(x, z)``.
    """

    texture: Texture = Texture(kind="noise", scale_m=5.0, color_bgr=(0.45, 0.5, 0.55), seed=11)


@dataclass(frozen=True)
class Wall:
    """An infinite plane through ``point_m`` with normal ``normal`` (world frame); label 2.

    Use :meth:`back` and :meth:`side` for the usual vertical walls. Surface coordinates are
    metres along a horizontal and a vertical direction in the plane.
    """

    point_m: tuple[float, float, float] = (0.0, 0.0, 4.0)
    normal: tuple[float, float, float] = (0.0, 0.0, -1.0)
    texture: Texture = Texture(kind="noise", scale_m=5.0, color_bgr=(0.65, 0.62, 0.58), seed=12)

    def __post_init__(self) -> None:
        _set(self, "point_m", _vec("Wall.point_m", self.point_m))
        n = np.array(_vec("Wall.normal", self.normal))
        nrm = float(np.linalg.norm(n))
        if nrm == 0:
            raise ValueError("Wall.normal must not be zero")
        _set(self, "normal", tuple(float(x) for x in n / nrm))

    @classmethod
    def back(cls, z_m: float, texture: Texture | None = None) -> "Wall":
        """The vertical wall ``z = z_m`` facing the rig."""
        kw = {} if texture is None else {"texture": texture}
        return cls(point_m=(0.0, 0.0, _finite("z_m", z_m)), normal=(0.0, 0.0, -1.0), **kw)

    @classmethod
    def side(cls, x_m: float, texture: Texture | None = None) -> "Wall":
        """The vertical wall ``x = x_m`` (left if negative, right if positive), facing ``x = 0``."""
        x = _finite("x_m", x_m)
        if x == 0:
            raise ValueError("a side wall needs x_m != 0")
        kw = {} if texture is None else {"texture": texture}
        return cls(point_m=(x, 0.0, 0.0), normal=(-math.copysign(1.0, x), 0.0, 0.0), **kw)


_OBSTACLE_TEXTURE = Texture(kind="noise", scale_m=0.6, color_bgr=(0.35, 0.5, 0.7), seed=21)


@dataclass(frozen=True)
class Box:
    """A box standing on the floor, rotated by ``yaw_deg`` about the vertical axis.

    Parameters
    ----------
    x_m, z_m : float
        World position of the centre of its footprint.
    size_m : (3,) float
        Width (along its own ``x``), height, depth (along its own ``z``), metres.
    yaw_deg : float
        Rotation about ``+y``: its own axes are ``R_y(yaw) = [[c, 0, s], [0, 1, 0], [-s, 0, c]]``.
    texture : Texture
    """

    kind: ClassVar[str] = "box"
    x_m: float = 0.0
    z_m: float = 1.5
    size_m: tuple[float, float, float] = (0.4, 0.4, 0.4)
    yaw_deg: float = 0.0
    texture: Texture = _OBSTACLE_TEXTURE

    def __post_init__(self) -> None:
        _set(self, "x_m", _finite("Box.x_m", self.x_m))
        _set(self, "z_m", _finite("Box.z_m", self.z_m))
        s = _vec("Box.size_m", self.size_m)
        for x in s:
            _positive("Box.size_m", x)
        _set(self, "size_m", s)
        _set(self, "yaw_deg", _finite("Box.yaw_deg", self.yaw_deg))

    def _parts(self, floor_y: float) -> list:
        w, h, d = self.size_m
        return [_BoxPart((self.x_m, floor_y + h / 2, self.z_m), (w / 2, h / 2, d / 2), self.yaw_deg, self.texture)]

    @property
    def footprint_radius_m(self) -> float:
        return math.hypot(self.size_m[0], self.size_m[2]) / 2


@dataclass(frozen=True)
class Cylinder:
    """A vertical cylinder standing on the floor (footprint centre ``x_m, z_m``)."""

    kind: ClassVar[str] = "cylinder"
    x_m: float = 0.0
    z_m: float = 1.5
    radius_m: float = 0.2
    height_m: float = 0.6
    texture: Texture = _OBSTACLE_TEXTURE

    def __post_init__(self) -> None:
        _set(self, "x_m", _finite(f"{type(self).__name__}.x_m", self.x_m))
        _set(self, "z_m", _finite(f"{type(self).__name__}.z_m", self.z_m))
        _set(self, "radius_m", _positive(f"{type(self).__name__}.radius_m", self.radius_m))
        _set(self, "height_m", _positive(f"{type(self).__name__}.height_m", self.height_m))

    def _parts(self, floor_y: float) -> list:
        return [_CylPart(self.x_m, self.z_m, floor_y, floor_y + self.height_m, self.radius_m, self.texture)]

    @property
    def footprint_radius_m(self) -> float:
        return self.radius_m


@dataclass(frozen=True)
class Pole(Cylinder):
    """A thin vertical pole (a cylinder of small radius, at most 0.1 m)."""

    kind: ClassVar[str] = "pole"
    radius_m: float = 0.02
    height_m: float = 2.0
    texture: Texture = Texture(kind="noise", scale_m=0.3, color_bgr=(0.7, 0.7, 0.72), seed=22)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.radius_m > 0.1:
            raise ValueError(f"Pole.radius_m must be <= 0.1 m (use Cylinder), got {self.radius_m}")


@dataclass(frozen=True)
class Table:
    """A table: a top slab on four square legs, standing on the floor.

    Parameters
    ----------
    x_m, z_m : float
        World position of the centre of the top.
    top_size_m : (2,) float
        Width (own ``x``) and depth (own ``z``) of the top.
    height_m : float
        Height of the top's upper face above the floor.
    top_thickness_m, leg_width_m : float
    yaw_deg : float
        Rotation about ``+y`` (as :class:`Box`).
    texture, leg_texture : Texture
        Top and legs (``leg_texture=None``: same as the top).
    """

    kind: ClassVar[str] = "table"
    x_m: float = 0.0
    z_m: float = 1.5
    top_size_m: tuple[float, float] = (1.0, 0.6)
    height_m: float = 0.75
    top_thickness_m: float = 0.04
    leg_width_m: float = 0.05
    yaw_deg: float = 0.0
    texture: Texture = Texture(kind="noise", scale_m=0.8, color_bgr=(0.3, 0.45, 0.6), seed=23)
    leg_texture: Texture | None = None

    def __post_init__(self) -> None:
        _set(self, "x_m", _finite("Table.x_m", self.x_m))
        _set(self, "z_m", _finite("Table.z_m", self.z_m))
        ts = _vec("Table.top_size_m", self.top_size_m, 2)
        for x in ts:
            _positive("Table.top_size_m", x)
        _set(self, "top_size_m", ts)
        for n in ("height_m", "top_thickness_m", "leg_width_m"):
            _set(self, n, _positive(f"Table.{n}", getattr(self, n)))
        _set(self, "yaw_deg", _finite("Table.yaw_deg", self.yaw_deg))
        if self.top_thickness_m >= self.height_m:
            raise ValueError("Table.top_thickness_m must be smaller than Table.height_m")
        if 2 * self.leg_width_m > min(ts):
            raise ValueError("Table.leg_width_m is too wide for the top")

    def _parts(self, floor_y: float) -> list:
        w, d = self.top_size_m
        th, lw, h = self.top_thickness_m, self.leg_width_m, self.height_m
        parts = [_BoxPart((self.x_m, floor_y + h - th / 2, self.z_m), (w / 2, th / 2, d / 2), self.yaw_deg,
                          self.texture)]
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        inset = 0.5 * lw + 0.02 * min(w, d)
        leg_h = h - th
        tex = self.leg_texture or self.texture
        for sx in (-1, 1):
            for sz in (-1, 1):
                lx, lz = sx * (w / 2 - inset), sz * (d / 2 - inset)
                # world = R_y(yaw) local
                wx, wz = c * lx + s * lz, -s * lx + c * lz
                parts.append(_BoxPart((self.x_m + wx, floor_y + leg_h / 2, self.z_m + wz),
                                      (lw / 2, leg_h / 2, lw / 2), self.yaw_deg, tex))
        return parts

    @property
    def footprint_radius_m(self) -> float:
        return math.hypot(*self.top_size_m) / 2


@dataclass(frozen=True)
class Shelf:
    """An overhanging shelf: a box whose bottom is ``elevation_m`` above the floor (no supports)."""

    kind: ClassVar[str] = "shelf"
    x_m: float = 0.0
    z_m: float = 1.5
    size_m: tuple[float, float, float] = (0.8, 0.05, 0.3)
    elevation_m: float = 0.6
    yaw_deg: float = 0.0
    texture: Texture = Texture(kind="noise", scale_m=0.5, color_bgr=(0.5, 0.55, 0.4), seed=24)

    def __post_init__(self) -> None:
        _set(self, "x_m", _finite("Shelf.x_m", self.x_m))
        _set(self, "z_m", _finite("Shelf.z_m", self.z_m))
        s = _vec("Shelf.size_m", self.size_m)
        for x in s:
            _positive("Shelf.size_m", x)
        _set(self, "size_m", s)
        _set(self, "elevation_m", _positive("Shelf.elevation_m", self.elevation_m))
        _set(self, "yaw_deg", _finite("Shelf.yaw_deg", self.yaw_deg))

    def _parts(self, floor_y: float) -> list:
        w, h, d = self.size_m
        return [_BoxPart((self.x_m, floor_y + self.elevation_m + h / 2, self.z_m), (w / 2, h / 2, d / 2),
                         self.yaw_deg, self.texture)]

    @property
    def footprint_radius_m(self) -> float:
        return math.hypot(self.size_m[0], self.size_m[2]) / 2


ObstacleSpec = Union[Box, Cylinder, Pole, Table, Shelf]
_OBSTACLE_TYPES = (Box, Cylinder, Pole, Table, Shelf)


@dataclass(frozen=True)
class Scene:
    """A room: floor, walls, obstacles and lighting, in the world frame.

    Parameters
    ----------
    floor : Floor or None
    walls : tuple of Wall
    obstacles : tuple of Box, Cylinder, Pole, Table or Shelf
        Obstacle ``k`` gets label ``3 + k``.
    lighting : Lighting
    floor_y_m : float or None
        World height of the floor; ``None``: ``-rig.mount_height_m`` (the rig at the world
        origin stands at its mount height). Obstacles stand on this plane.
    background_bgr : (3,) float
        Radiance of rays that hit nothing.
    name : str
    """

    floor: Floor | None = Floor()
    walls: tuple[Wall, ...] = ()
    obstacles: tuple[ObstacleSpec, ...] = ()
    lighting: Lighting = Lighting()
    floor_y_m: float | None = None
    background_bgr: tuple[float, float, float] = (0.05, 0.05, 0.05)
    name: str = ""

    def __post_init__(self) -> None:
        if self.floor is not None and not isinstance(self.floor, Floor):
            raise ValueError(f"Scene.floor must be a Floor or None, got {type(self.floor).__name__}")
        walls = tuple(self.walls)
        for w in walls:
            if not isinstance(w, Wall):
                raise ValueError(f"Scene.walls must hold Wall objects, got {type(w).__name__}")
        _set(self, "walls", walls)
        obs = tuple(self.obstacles)
        for o in obs:
            if not isinstance(o, _OBSTACLE_TYPES):
                raise ValueError(f"Scene.obstacles must hold Box, Cylinder, Pole, Table or Shelf, "
                                 f"got {type(o).__name__}")
        _set(self, "obstacles", obs)
        if not isinstance(self.lighting, Lighting):
            raise ValueError("Scene.lighting must be a Lighting")
        if self.floor_y_m is not None:
            _set(self, "floor_y_m", _finite("Scene.floor_y_m", self.floor_y_m))
        _set(self, "background_bgr", _vec("Scene.background_bgr", self.background_bgr))

    def resolved_floor_y(self, rig: StereoRig) -> float:
        """World height of the floor for this rig (``floor_y_m`` or ``-rig.mount_height_m``)."""
        if self.floor_y_m is not None:
            return self.floor_y_m
        if rig.mount_height_m is None:
            raise ValueError("the rig has no mount_height_m and the scene no floor_y_m: "
                             "cannot place the floor")
        return -rig.mount_height_m

    def to_dict(self) -> dict:
        """JSON-ready description (obstacles tagged with their ``kind``)."""
        d = asdict(self)
        d["obstacles"] = [{"kind": o.kind, **asdict(o)} for o in self.obstacles]
        return d


# ---------------------------------------------------------------------- outputs
@dataclass(frozen=True)
class ObstacleTruth:
    """Ground truth for one obstacle of a rendered pair (rig frame, metres).

    Attributes
    ----------
    id : int
        Index ``k`` in ``scene.obstacles``.
    label : int
        ``3 + k``, its value in the label image.
    kind : str
    nearest_z_m : float
        Analytic minimum rig-frame ``z`` over the obstacle's whole geometry (visible or not,
        inside the field of view or not). Negative if part of it is behind the rig plane.
    nearest_visible_z_m : float
        Minimum ``z`` over its pixels in the left image (``inf`` if it is not visible).
    n_pixels : int
        Its pixel count in the left image.
    n_pixels_both : int
        Of those, the pixels also visible from the right camera.
    bbox_min_m, bbox_max_m : (3,) float
        Analytic axis-aligned bounds of its geometry in the rig frame.
    """

    id: int
    label: int
    kind: str
    nearest_z_m: float
    nearest_visible_z_m: float
    n_pixels: int
    n_pixels_both: int
    bbox_min_m: tuple[float, float, float]
    bbox_max_m: tuple[float, float, float]

    def to_dict(self) -> dict:
        """JSON-ready (``inf`` becomes ``None``)."""
        return _json_safe({
            "id": self.id, "label": self.label, "kind": self.kind, "nearest_z_m": self.nearest_z_m,
            "nearest_visible_z_m": self.nearest_visible_z_m, "n_pixels": self.n_pixels,
            "n_pixels_both": self.n_pixels_both, "bbox_min_m": list(self.bbox_min_m),
            "bbox_max_m": list(self.bbox_max_m)})


@dataclass(frozen=True, eq=False)
class RenderedPair:
    """A rendered stereo pair and the left view's exact ground truth.

    Attributes
    ----------
    left, right : (H, W, 3) uint8 ndarray
        BGR images (what ``cv2.imread`` returns).
    depth_m : (H, W) float64 ndarray
        Rig-frame ``z`` of the surface seen at each left pixel centre, ``inf`` where none.
    disparity_px : (H, W) float64 ndarray
        ``fx b / z - doffs``, ``inf`` where no surface.
    label : (H, W) int32 ndarray
        0 nothing, 1 floor, 2 wall, ``3 + k`` obstacle ``k``.
    occluded : (H, W) bool ndarray
        Left pixels with a surface whose 3D point is hidden from, or outside, the right camera.
    obstacles : tuple of ObstacleTruth
    rig : StereoRig
    T_world_rig : (4, 4) float64 ndarray
    scene : Scene
    preset : str or None
    seed : int
    supersample : int
    effects_left, effects_right : CameraEffects
    lighting : Lighting
        The lighting actually used (the scene's, modified by the preset).
    """

    left: np.ndarray
    right: np.ndarray
    depth_m: np.ndarray
    disparity_px: np.ndarray
    label: np.ndarray
    occluded: np.ndarray
    obstacles: tuple[ObstacleTruth, ...]
    rig: StereoRig
    T_world_rig: np.ndarray
    scene: Scene
    preset: str | None = None
    seed: int = 0
    supersample: int = 1
    effects_left: CameraEffects = field(default_factory=CameraEffects)
    effects_right: CameraEffects = field(default_factory=CameraEffects)
    lighting: Lighting = field(default_factory=Lighting)

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: left pixels that see a surface."""
        return np.isfinite(self.depth_m)

    @property
    def mask_nocc(self) -> np.ndarray:
        """(H, W) uint8: 255 visible in both views, 128 occluded, 0 no surface (Middlebury)."""
        m = np.zeros(self.label.shape, np.uint8)
        v = self.valid
        m[v & ~self.occluded] = 255
        m[v & self.occluded] = 128
        return m

    @property
    def floor_y_m(self) -> float:
        """World height of the floor."""
        return self.scene.resolved_floor_y(self.rig)

    @property
    def mount_height_m(self) -> float:
        """Height of the rig origin above the floor (along the world vertical)."""
        return float(self.T_world_rig[1, 3]) - self.floor_y_m


# ---------------------------------------------------------------------- primitive parts
class _Part:
    """A ray-castable piece of geometry in the world frame."""

    label = 0
    obstacle = -1
    texture: Texture
    corners: np.ndarray | None = None  # (8, 3) world points whose hull contains the part

    def intersect(self, O, dx, dy, dz):  # pragma: no cover - interface
        raise NotImplementedError

    def surface(self, px, py, pz):  # pragma: no cover - interface
        """Surface coordinates (m) and outward unit normal at hit points."""
        raise NotImplementedError


class _PlanePart(_Part):
    def __init__(self, point, normal, texture, label, uv_mode="wall"):
        self.p0 = np.asarray(point, float)
        self.n = np.asarray(normal, float) / np.linalg.norm(normal)
        self.texture = texture
        self.label = label
        up = np.array([0.0, 1.0, 0.0])
        if uv_mode == "floor":
            self.e1, self.e2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
        else:
            e1 = np.cross(up, self.n)
            if np.linalg.norm(e1) < 1e-9:  # horizontal plane
                e1 = np.array([1.0, 0.0, 0.0])
            e1 /= np.linalg.norm(e1)
            e2 = np.cross(self.n, e1)  # upwards for a vertical plane
            self.e1, self.e2 = e1, -e2  # texture rows go down
        self.offset = float(self.p0 @ self.n)

    def intersect(self, O, dx, dy, dz):
        n = self.n
        denom = n[0] * dx + n[1] * dy + n[2] * dz
        num = self.offset - float(O @ n)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / denom
        t[~(t > _EPS_T)] = np.inf
        return t

    def surface(self, px, py, pz):
        qx, qy, qz = px - self.p0[0], py - self.p0[1], pz - self.p0[2]
        su = qx * self.e1[0] + qy * self.e1[1] + qz * self.e1[2]
        sv = qx * self.e2[0] + qy * self.e2[1] + qz * self.e2[2]
        return su, sv, self.n[0], self.n[1], self.n[2]

    def rig_bounds(self, R_rw, t_rw):  # pragma: no cover - planes are not obstacles
        raise NotImplementedError


class _BoxPart(_Part):
    def __init__(self, centre, half, yaw_deg, texture):
        self.c = np.asarray(centre, float)
        self.h = np.asarray(half, float)
        self.cos, self.sin = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
        self.rotated = abs(self.sin) > 1e-15
        self.texture = texture
        sg = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
        local = sg * self.h
        self.corners = self._to_world(local)

    def _to_world(self, local):
        c, s = self.cos, self.sin
        x = c * local[:, 0] + s * local[:, 2]
        z = -s * local[:, 0] + c * local[:, 2]
        return np.stack([x, local[:, 1], z], axis=1) + self.c

    def _local_dirs(self, dx, dz):
        if not self.rotated:
            return dx, dz
        c, s = self.cos, self.sin
        return c * dx - s * dz, s * dx + c * dz

    def intersect(self, O, dx, dy, dz):
        o = O - self.c
        c, s = self.cos, self.sin
        ox, oy, oz = c * o[0] - s * o[2], o[1], s * o[0] + c * o[2]
        lx, lz = self._local_dirs(dx, dz)
        hx, hy, hz = self.h
        with np.errstate(divide="ignore", invalid="ignore"):
            ix, iy, iz = 1.0 / lx, 1.0 / dy, 1.0 / lz
            ax, bx = (-hx - ox) * ix, (hx - ox) * ix
            ay, by = (-hy - oy) * iy, (hy - oy) * iy
            az, bz = (-hz - oz) * iz, (hz - oz) * iz
            tnear = np.fmax(np.fmax(np.fmin(ax, bx), np.fmin(ay, by)), np.fmin(az, bz))
            tfar = np.fmin(np.fmin(np.fmax(ax, bx), np.fmax(ay, by)), np.fmax(az, bz))
        hit = (tnear <= tfar) & (tnear > _EPS_T)
        tnear[~hit] = np.inf
        return tnear

    def surface(self, px, py, pz):
        c, s = self.cos, self.sin
        qx, qy, qz = px - self.c[0], py - self.c[1], pz - self.c[2]
        lx, ly, lz = c * qx - s * qz, qy, s * qx + c * qz
        hx, hy, hz = self.h
        rx, ry, rz = np.abs(lx) / hx, np.abs(ly) / hy, np.abs(lz) / hz
        ax = np.where((rx >= ry) & (rx >= rz), 0, np.where(ry >= rz, 1, 2))
        # texture coordinates anchored at the box's min corner; rows go down on vertical faces
        su = np.where(ax == 0, lz + hz, lx + hx)
        sv = np.where(ax == 1, lz + hz, hy - ly)
        nlx = np.where(ax == 0, np.sign(lx), 0.0)
        nly = np.where(ax == 1, np.sign(ly), 0.0)
        nlz = np.where(ax == 2, np.sign(lz), 0.0)
        nx = c * nlx + s * nlz
        nz = -s * nlx + c * nlz
        return su, sv, nx, nly, nz

    def rig_bounds(self, R_rw, t_rw):
        p = self.corners @ R_rw.T + t_rw
        return p.min(axis=0), p.max(axis=0)


class _CylPart(_Part):
    def __init__(self, cx, cz, y0, y1, radius, texture):
        self.cx, self.cz, self.y0, self.y1, self.r = float(cx), float(cz), float(y0), float(y1), float(radius)
        self.texture = texture
        r = self.r
        self.corners = np.array([[cx + sx * r, y, cz + sz * r] for sx in (-1, 1) for y in (y0, y1)
                                 for sz in (-1, 1)], float)

    def intersect(self, O, dx, dy, dz):
        ox, oy, oz = O[0] - self.cx, O[1], O[2] - self.cz
        r2 = self.r * self.r
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            a = dx * dx + dz * dz
            b = ox * dx + oz * dz
            cc = ox * ox + oz * oz - r2
            disc = b * b - a * cc
            ts = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
            ys = oy + ts * dy
            t = np.where((disc >= 0) & (ts > _EPS_T) & (ys >= self.y0) & (ys <= self.y1), ts, np.inf)
            idy = 1.0 / dy
            for yc in (self.y1, self.y0):
                tc = (yc - oy) * idy
                xc, zc = ox + tc * dx, oz + tc * dz
                ok = (tc > _EPS_T) & (xc * xc + zc * zc <= r2) & (tc < t)
                t = np.where(ok, tc, t)
        return t

    def surface(self, px, py, pz):
        qx, qz = px - self.cx, pz - self.cz
        rad = np.sqrt(qx * qx + qz * qz)
        d_side = np.abs(rad - self.r)
        d_top, d_bot = np.abs(py - self.y1), np.abs(py - self.y0)
        side = (d_side <= d_top) & (d_side <= d_bot)
        top = ~side & (d_top <= d_bot)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(rad > 0, 1.0 / rad, 0.0)
        su = np.where(side, np.arctan2(qz, qx) * self.r, qx + self.r)
        sv = np.where(side, self.y1 - py, qz + self.r)
        nx = np.where(side, qx * inv, 0.0)
        nz = np.where(side, qz * inv, 0.0)
        ny = np.where(side, 0.0, np.where(top, 1.0, -1.0))
        return su, sv, nx, ny, nz

    def rig_bounds(self, R_rw, t_rw):
        lo, hi = np.empty(3), np.empty(3)
        for i in range(3):
            r = R_rw[i]
            base = r[0] * self.cx + r[2] * self.cz + t_rw[i]
            ys = (r[1] * self.y0, r[1] * self.y1)
            ext = self.r * math.hypot(r[0], r[2])
            lo[i] = base + min(ys) - ext
            hi[i] = base + max(ys) + ext
        return lo, hi


def _compile(scene: Scene, floor_y: float) -> list[_Part]:
    parts: list[_Part] = []
    if scene.floor is not None:
        p = _PlanePart((0.0, floor_y, 0.0), (0.0, 1.0, 0.0), scene.floor.texture, LABEL_FLOOR, uv_mode="floor")
        parts.append(p)
    for w in scene.walls:
        parts.append(_PlanePart(w.point_m, w.normal, w.texture, LABEL_WALL))
    for k, o in enumerate(scene.obstacles):
        for p in o._parts(floor_y):
            p.label = LABEL_FIRST_OBSTACLE + k
            p.obstacle = k
            parts.append(p)
    return parts


# ---------------------------------------------------------------------- textures
def _periodic_upsample(g: np.ndarray, n: int) -> np.ndarray:
    """Bicubic upsampling of a periodic ``(f, f[, c])`` grid to ``(n, n[, c])``, still periodic."""
    f = g.shape[0]
    s, pad = n // f, 2
    widths = ((pad, pad), (pad, pad)) + (((0, 0),) if g.ndim == 3 else ())
    gp = np.pad(g, widths, mode="wrap")
    up = cv2.resize(gp, ((f + 2 * pad) * s, (f + 2 * pad) * s), interpolation=cv2.INTER_CUBIC)
    return up[pad * s:pad * s + n, pad * s:pad * s + n]


def _value_noise(rng: np.random.Generator, n: int, freqs: Sequence[int], persistence: float,
                 channels: int = 1) -> np.ndarray:
    """Tileable multi-octave value noise, ``(n, n)`` or ``(n, n, channels)`` float32, zero mean, unit std.

    Octave ``f`` has ``f x f`` random values per tile, bicubically interpolated.
    """
    shape = (n, n) if channels == 1 else (n, n, channels)
    out = np.zeros(shape, np.float32)
    amp = 1.0
    for f in freqs:
        g = rng.standard_normal((f, f) if channels == 1 else (f, f, channels)).astype(np.float32)
        out += np.float32(amp) * _periodic_upsample(g, n)
        amp *= persistence
    out -= out.mean()
    out /= max(float(out.std()), 1e-12)
    return out


def _noise_albedo(tex: Texture, contrast: float) -> np.ndarray:
    rng = np.random.default_rng(np.random.SeedSequence([tex.seed, 7]))
    lum = _value_noise(rng, _TEX_N, (4, 8, 16, 32, 64, 128, 256), 0.8)
    # slow colour variations, made at a quarter of the resolution
    chroma = _periodic_upsample(_value_noise(rng, _TEX_N // 4, (4, 8, 16), 0.6, channels=3), _TEX_N)
    col = np.asarray(tex.color_bgr, np.float32)
    a = chroma
    a *= np.float32(0.06 * contrast)
    a += (np.float32(0.3 * contrast) * lum)[..., None]
    a += np.float32(1.0)
    a *= col
    return a


@functools.lru_cache(maxsize=len(PHOTO_TEXTURES))
def _photo_image(name: str) -> np.ndarray | None:
    try:
        import skimage.data as skdata  # optional extra: imported lazily
        img = np.asarray(getattr(skdata, name)())
    except Exception:  # scikit-image missing, or the image unavailable: caller falls back
        return None
    img.setflags(write=False)
    return img


def _photo_albedo(tex: Texture) -> np.ndarray | None:
    img = _photo_image(tex.image)
    if img is None:
        return None
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    img = img.astype(np.float32)
    if img.max() > 1.5:
        img /= 255.0
    if img.ndim == 3:
        img = img[..., :3][..., ::-1]  # RGB(A) -> BGR
        if tex.grey:
            img = img @ np.array([0.114, 0.587, 0.299], np.float32)
    h, w = img.shape[:2]
    m = min(h, w)
    img = img[(h - m) // 2:(h - m) // 2 + m, (w - m) // 2:(w - m) // 2 + m]
    img = cv2.resize(np.ascontiguousarray(img), (_TEX_N, _TEX_N), interpolation=cv2.INTER_AREA)
    if img.ndim == 2:
        img = img[..., None]
    mean = max(float(img.mean()), 1e-3)
    col = np.asarray(tex.color_bgr, np.float32)
    return col * (1.0 + tex.contrast * (img / mean - 1.0))


def _pattern_albedo(tex: Texture) -> np.ndarray:
    x = (np.arange(_TEX_N, dtype=np.float32) + 0.5) / _TEX_N
    sx = np.clip(4.0 * np.sin(2 * np.pi * tex.frequency * x), -1.0, 1.0)
    if tex.kind == "stripes":
        p = np.broadcast_to(sx[None, :], (_TEX_N, _TEX_N))
    else:
        p = sx[:, None] * sx[None, :]
    col = np.asarray(tex.color_bgr, np.float32)
    return col * (1.0 + 0.45 * tex.contrast * p[..., None])


@functools.lru_cache(maxsize=32)
def _texture_levels(tex: Texture) -> tuple[tuple[np.ndarray, ...], str] | None:
    """Mip pyramid of a texture: padded float32 ``(n+2, n+2, 3)`` levels and the wrap mode.

    ``None`` for a plain texture (constant albedo).
    """
    if tex.kind == "plain":
        return None
    mode = "wrap"
    if tex.kind == "photo":
        a = _photo_albedo(tex)
        if a is None:
            a = _noise_albedo(tex, tex.contrast)
        else:
            mode = "reflect"
    elif tex.kind == "noise":
        a = _noise_albedo(tex, tex.contrast)
    elif tex.kind == "weak":
        a = _noise_albedo(tex, 0.06 * tex.contrast)
    else:
        a = _pattern_albedo(tex)
    a = np.clip(np.broadcast_to(a, (_TEX_N, _TEX_N, 3)), 0.0, 1.0).astype(np.float32)
    padded = []
    cur = a
    pad_mode = "wrap" if mode == "wrap" else "symmetric"
    while True:
        padded.append(np.pad(cur, ((1, 1), (1, 1), (0, 0)), mode=pad_mode))
        n = cur.shape[0]
        if n == 1:
            break
        cur = cv2.resize(cur, (n // 2, n // 2), interpolation=cv2.INTER_AREA)  # exact 2x2 means
    # the levels are views of one flat buffer (what the compiled renderer reads, see _TexturePack)
    flat = np.empty(sum(q.size for q in padded), np.float32)
    levels, o = [], 0
    for q in padded:
        v = flat[o:o + q.size].reshape(q.shape)
        v[...] = q
        levels.append(v)
        o += q.size
    return tuple(levels), mode


def _remap(level: np.ndarray, mode: str, su, sv) -> np.ndarray:
    """Bilinear lookup of ``(m,)`` tile coordinates in one padded level; ``(m, 3)`` float32."""
    nk = level.shape[0] - 2
    if mode == "wrap":
        x = np.mod(su * nk - 0.5, nk)
        y = np.mod(sv * nk - 0.5, nk)
    else:  # mirror-repeat
        x = np.mod(su, 2.0)
        y = np.mod(sv, 2.0)
        x = np.where(x > 1.0, 2.0 - x, x) * nk - 0.5
        y = np.where(y > 1.0, 2.0 - y, y) * nk - 0.5
    m = x.shape[0]
    cols = 1024
    rows = -(-m // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:m] = x + 1.0
    my[:m] = y + 1.0
    out = cv2.remap(level, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:m]


_APERIODIC_KINDS = ("noise", "weak")
_APERIODIC_SCALE = 0.5 * (math.sqrt(5.0) - 1.0)  # 1 / golden ratio
_APERIODIC_ROT = (math.cos(0.7), math.sin(0.7))


def _sample_texture(tex: Texture, su, sv, footprint_m) -> np.ndarray:
    """Albedo ``(m, 3)`` float32 at surface coordinates (m), trilinear mip-mapped."""
    m = su.shape[0]
    pyr = _texture_levels(tex)
    if pyr is None:
        return np.broadcast_to(np.asarray(tex.color_bgr, np.float32), (m, 3))
    levels, mode = pyr
    su = su / tex.scale_m
    sv = sv / tex.scale_m
    if tex.kind in _APERIODIC_KINDS:
        # A tile repeats with its period, and a matcher that searches far enough finds the
        # repeat as well as the true match. Real surfaces do not repeat: blend the tile with
        # a second lookup of itself, rotated and scaled by an irrational ratio, so the sum has
        # no period; the contrast of the blend is restored about the tile's mean.
        c, s_ = _APERIODIC_ROT
        su2 = (c * su - s_ * sv) * _APERIODIC_SCALE + 0.371
        sv2 = (s_ * su + c * sv) * _APERIODIC_SCALE + 0.613
        a1 = _sample_levels(levels, mode, su, sv, footprint_m, texel=tex.scale_m / _TEX_N)
        a2 = _sample_levels(levels, mode, su2, sv2, footprint_m, texel=tex.scale_m / _TEX_N / _APERIODIC_SCALE)
        mean = levels[-1][1, 1]
        out = (a1 + a2 - 2.0 * mean) * np.float32(1.0 / math.sqrt(2.0)) + mean
        return np.clip(out, 0.0, 1.0, out=out)
    return _sample_levels(levels, mode, su, sv, footprint_m, texel=tex.scale_m / _TEX_N)


def _sample_levels(levels, mode, su, sv, footprint_m, *, texel):
    """Trilinear mip-mapped lookup of tile coordinates ``su, sv`` (tiles); ``(m, 3)`` float32."""
    m = su.shape[0]
    with np.errstate(divide="ignore"):
        lam = np.log2(np.maximum(footprint_m, 1e-12) / texel)
    lam = np.clip(lam, 0.0, len(levels) - 1.0)
    k0 = lam.astype(np.int64)
    frac = (lam - k0).astype(np.float32)
    out = np.empty((m, 3), np.float32)
    counts = np.bincount(k0, minlength=len(levels))
    for k in np.flatnonzero(counts):
        sel = slice(None) if counts[k] == m else np.flatnonzero(k0 == k)
        a = _remap(levels[k], mode, su[sel], sv[sel])
        if k + 1 < len(levels):
            b = _remap(levels[k + 1], mode, su[sel], sv[sel])
            a += (b - a) * frac[sel][:, None]
        out[sel] = a
    return out


# ---------------------------------------------------------------------- ray casting
class _Camera:
    def __init__(self, centre, R, fx, fy, cx, cy):
        self.C = np.asarray(centre, float)
        self.R = np.asarray(R, float)  # world_from_camera rotation
        self.fx, self.fy, self.cx, self.cy = fx, fy, cx, cy
        self.identity = bool(np.allclose(self.R, np.eye(3), atol=0, rtol=0))

    def dirs(self, a, b):
        """World directions of camera rays ``(a, b, 1)`` (broadcast shapes)."""
        if self.identity:
            dx, dy = np.broadcast_arrays(a, b)
            return dx.copy(), dy.copy(), np.ones(dx.shape)
        R = self.R
        dx = R[0, 0] * a + R[0, 1] * b + R[0, 2]
        dy = R[1, 0] * a + R[1, 1] * b + R[1, 2]
        dz = R[2, 0] * a + R[2, 1] * b + R[2, 2]
        return np.broadcast_arrays(dx, dy, dz)

    def screen_bounds(self, part: _Part):
        """``(umin, umax, vmin, vmax)`` of the part's projection; ``None``: no culling; ``False``: behind."""
        if part.corners is None:
            return None
        pc = (part.corners - self.C) @ self.R
        z = pc[:, 2]
        if np.all(z <= 1e-9):
            return False
        if np.any(z <= 1e-6):
            return None
        u = self.cx + self.fx * pc[:, 0] / z
        v = self.cy - self.fy * pc[:, 1] / z
        return u.min() - 0.5, u.max() + 0.5, v.min() - 0.5, v.max() + 0.5


def _cast_grid(parts, cam: _Camera, us, vs, bounds):
    """Nearest hits of the rays through the grid ``us x vs``: ``t (h, w)``, part index ``(h, w)``."""
    a = ((us - cam.cx) / cam.fx)[None, :]
    b = (-(vs - cam.cy) / cam.fy)[:, None]
    dx, dy, dz = cam.dirs(a, b)
    h, w = len(vs), len(us)
    t = np.full((h, w), np.inf)
    pid = np.full((h, w), -1, np.int32)
    for i, part in enumerate(parts):
        bd = bounds[i]
        if bd is False:
            continue
        if bd is None:
            sel = (slice(None), slice(None))
        else:
            c0, c1 = np.searchsorted(us, bd[0], "left"), np.searchsorted(us, bd[1], "right")
            r0, r1 = np.searchsorted(vs, bd[2], "left"), np.searchsorted(vs, bd[3], "right")
            if c0 >= c1 or r0 >= r1:
                continue
            sel = (slice(r0, r1), slice(c0, c1))
        ti = part.intersect(cam.C, dx[sel], dy[sel], dz[sel])
        tv = t[sel]
        better = ti < tv
        if better.any():
            np.copyto(tv, ti, where=better)  # views: write in place
            pv = pid[sel]
            pv[better] = i
    return t, pid, (dx, dy, dz)


def _cast_points(parts, cam: _Camera, u, v, bounds):
    """Nearest hits of the rays through arbitrary image points ``(m,)``."""
    a = (u - cam.cx) / cam.fx
    b = -(v - cam.cy) / cam.fy
    dx, dy, dz = cam.dirs(a, b)
    t = np.full(u.shape, np.inf)
    for i, part in enumerate(parts):
        bd = bounds[i]
        if bd is False:
            continue
        if bd is None:
            ti = part.intersect(cam.C, dx, dy, dz)
            np.minimum(t, ti, out=t)
            continue
        idx = np.flatnonzero((u >= bd[0]) & (u <= bd[1]) & (v >= bd[2]) & (v <= bd[3]))
        if idx.size == 0:
            continue
        ti = part.intersect(cam.C, dx[idx], dy[idx], dz[idx])
        t[idx] = np.minimum(t[idx], ti)
    return t


def _shade_band(parts, cam: _Camera, t, pid, dirs, lighting: Lighting, light_pos, f_eff, background):
    """Radiance ``(h, w, 3)`` float32 of one band of rays."""
    h, w = t.shape
    t1, pid1 = t.ravel(), pid.ravel()
    dx, dy, dz = (np.ascontiguousarray(d).ravel() for d in dirs)
    out = np.empty((h * w, 3), np.float32)
    out[:] = np.asarray(background, np.float32)
    L = np.asarray(lighting.direction)
    lcol = np.asarray(lighting.color_bgr, np.float32)
    counts = np.bincount(pid1 + 1, minlength=len(parts) + 1)[1:]
    for i in np.flatnonzero(counts):
        part = parts[i]
        idx = np.flatnonzero(pid1 == i)
        tt, ex, ey, ez = t1[idx], dx[idx], dy[idx], dz[idx]
        px, py, pz = cam.C[0] + tt * ex, cam.C[1] + tt * ey, cam.C[2] + tt * ez
        su, sv, nx, ny, nz = part.surface(px, py, pz)
        nx, ny, nz = (np.broadcast_to(np.asarray(q, float), tt.shape) for q in (nx, ny, nz))
        ndd = nx * ex + ny * ey + nz * ez
        flip = np.where(ndd > 0, -1.0, 1.0)  # face the camera
        nx, ny, nz = nx * flip, ny * flip, nz * flip
        cos_rel = np.abs(ndd)
        footprint = tt / (f_eff * np.sqrt(np.maximum(cos_rel, 1e-4)))
        su = np.broadcast_to(su, tt.shape)
        sv = np.broadcast_to(sv, tt.shape)
        albedo = _sample_texture(part.texture, su, sv, footprint)
        shade = lighting.ambient + lighting.diffuse * np.maximum(0.0, nx * L[0] + ny * L[1] + nz * L[2])
        if lighting.headlight > 0:
            lx, ly, lz = light_pos[0] - px, light_pos[1] - py, light_pos[2] - pz
            r = np.sqrt(lx * lx + ly * ly + lz * lz)
            cos_h = np.maximum(0.0, (nx * lx + ny * ly + nz * lz) / np.maximum(r, 1e-9))
            shade = shade + lighting.headlight * cos_h / (1.0 + (r / lighting.headlight_range_m) ** 2)
        out[idx] = albedo * (shade.astype(np.float32)[:, None] * lcol)
    return out.reshape(h, w, 3)


def _render_view(parts, cam: _Camera, width, height, s, *, shade, lighting=None, light_pos=None,
                 background=(0, 0, 0)):
    """Cast (and optionally shade) a full view at ``s x s`` samples per pixel.

    Returns ``t (H s, W s)``, ``pid (H s, W s)`` and radiance ``(H s, W s, 3)`` float32 or None.
    """
    us = (np.arange(width * s) + 0.5) / s - 0.5
    vs_all = (np.arange(height * s) + 0.5) / s - 0.5
    bounds = [cam.screen_bounds(p) for p in parts]
    W, H = width * s, height * s
    t = np.empty((H, W))
    pid = np.empty((H, W), np.int32)
    rad = np.empty((H, W, 3), np.float32) if shade else None
    band = max(1, _BAND_RAYS // W)
    for r0 in range(0, H, band):
        vs = vs_all[r0:r0 + band]
        tb, pb, dirs = _cast_grid(parts, cam, us, vs, bounds)
        t[r0:r0 + band], pid[r0:r0 + band] = tb, pb
        if shade:
            rad[r0:r0 + band] = _shade_band(parts, cam, tb, pb, dirs, lighting, light_pos, cam.fx * s, background)
    return t, pid, rad


def _occlusion(parts, cam_right: _Camera, t_left, a_left, b_left, baseline_m, width, height) -> np.ndarray:
    """Left pixels (with finite ``t_left``) whose 3D point the right camera does not see.

    ``a_left (W,)`` and ``b_left (H,)`` are the left rays' camera-frame slopes; the cameras
    share their orientation, so the left point ``t (a, b, 1)`` is ``(t a - B, t b, t)`` in
    the right camera frame. A ray is cast from the right centre towards it: the point is
    hidden if anything is hit first (or if it falls outside the right image).
    """
    tf = t_left.ravel()
    flat = np.flatnonzero(np.isfinite(tf))
    occ = np.zeros(tf.shape, bool)
    if flat.size == 0:
        return occ.reshape(t_left.shape)
    z = tf[flat]
    a = a_left[flat % width]
    b = b_left[flat // width]
    ur = cam_right.cx + cam_right.fx * (a - baseline_m / z)
    vr = cam_right.cy - cam_right.fy * b
    inside = (ur >= -0.5) & (ur <= width - 0.5) & (vr >= -0.5) & (vr <= height - 0.5)
    hidden = ~inside
    ii = np.flatnonzero(inside)
    bounds = [cam_right.screen_bounds(p) for p in parts]
    step = 4 * _BAND_RAYS
    for c0 in range(0, ii.size, step):
        j = ii[c0:c0 + step]
        th = _cast_points(parts, cam_right, ur[j], vr[j], bounds)
        hidden[j] = th < z[j] * (1.0 - 1e-7) - 1e-9
    occ[flat] = hidden
    return occ.reshape(t_left.shape)


def _apply_effects(radiance: np.ndarray, eff: CameraEffects, cx: float, cy: float,
                   rng: np.random.Generator) -> np.ndarray:
    """Camera effects on a ``(H, W, 3)`` radiance image; ``(H, W, 3)`` uint8 BGR."""
    img = radiance * np.asarray([255.0 * eff.gain * w for w in eff.white_balance_bgr], np.float32)
    h, w = img.shape[:2]
    if eff.vignetting > 0:
        du = (np.arange(w, dtype=np.float32) - cx) ** 2
        dv = (np.arange(h, dtype=np.float32) - cy) ** 2
        rmax2 = max(cx ** 2, (w - 1 - cx) ** 2) + max(cy ** 2, (h - 1 - cy) ** 2)
        fac = 1.0 - eff.vignetting * (dv[:, None] + du[None, :]) / np.float32(rmax2)
        img *= fac[:, :, None]
    if eff.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), eff.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    if eff.offset:
        img += np.float32(eff.offset)
    if eff.noise_sigma > 0:
        img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(eff.noise_sigma)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------- compiled renderer
# The functions above are the reference: numpy over bands of rays. The kernels below do the
# same arithmetic, operation for operation and in the same order, as loops over pixels, so the
# images are bit-identical (tests/test_synth.py compares the two paths). What numpy computes
# with its own SIMD code and libm would not reproduce (log2, arctan2) is still computed by
# numpy, between the kernels; cv2.remap's bilinear lookup (on float32, a fused multiply-add
# lerp per axis) is reproduced in :func:`_bilinear3`.

_PLANE, _BOX, _CYL = 0, 1, 2
#: Which renderer :func:`render_pair` uses: ``"numba"`` (the kernels) or ``"numpy"`` (the reference).
_RENDERER = "numba"


@njit(cache=True, nogil=True, inline="always")
def _np_mod_pow2(a, b):
    """numpy's float remainder ``np.mod(a, b)`` for ``b`` a positive power of two.

    Then ``a / b``, its floor and ``floor(a / b) * b`` are exact, and so is the difference
    whenever ``np.mod`` is (it rounds the same real number otherwise: ``fmod(a, b) + b``).
    """
    return a - np.floor(a * (1.0 / b)) * b  # 1 / b and the product are exact too


@njit(cache=True, nogil=True, inline="always")
def _np_fmin(a, b):
    if a != a:
        return b
    if b != b:
        return a
    return a if a < b else b


@njit(cache=True, nogil=True, inline="always")
def _np_fmax(a, b):
    if a != a:
        return b
    if b != b:
        return a
    return a if a > b else b


@njit(cache=True, nogil=True, inline="always")
def _np_maximum(a, b):
    """``np.maximum`` (NaN propagates)."""
    if a != a or b != b:
        return a + b
    return a if a >= b else b


@njit(cache=True, nogil=True, inline="always")
def _ray_dir(a, b, R, ident):
    if ident:
        return a, b, 1.0
    return (R[0, 0] * a + R[0, 1] * b + R[0, 2], R[1, 0] * a + R[1, 1] * b + R[1, 2],
            R[2, 0] * a + R[2, 1] * b + R[2, 2])


@njit(cache=True, nogil=True, inline="always")
def _intersect1(kind, P, dx, dy, dz, idx, idy, idz):
    """Ray parameter of the hit of one part (``inf``: none); ``P`` its per-camera parameters,
    ``idx, idy, idz`` the ray's ``1 / dx, 1 / dy, 1 / dz`` (shared by all parts)."""
    inf = np.inf
    if kind == _PLANE:
        t = P[3] / (P[0] * dx + P[1] * dy + P[2] * dz)
        return t if t > _EPS_T else inf
    if kind == _BOX:
        c, s = P[0], P[1]
        if P[2] != 0.0:
            ix, iy, iz = 1.0 / (c * dx - s * dz), idy, 1.0 / (s * dx + c * dz)
        else:
            ix, iy, iz = idx, idy, idz
        ax, bx = P[3] * ix, P[4] * ix
        ay, by = P[5] * iy, P[6] * iy
        az, bz = P[7] * iz, P[8] * iz
        tnear = _np_fmax(_np_fmax(_np_fmin(ax, bx), _np_fmin(ay, by)), _np_fmin(az, bz))
        tfar = _np_fmin(_np_fmin(_np_fmax(ax, bx), _np_fmax(ay, by)), _np_fmax(az, bz))
        if tnear <= tfar and tnear > _EPS_T:
            return tnear
        return inf
    # cylinder: P = ox, oy, oz, r2, cc, y0, y1, y1 - oy, y0 - oy
    ox, oy, oz, r2, cc = P[0], P[1], P[2], P[3], P[4]
    a = dx * dx + dz * dz
    b = ox * dx + oz * dz
    disc = b * b - a * cc
    ts = (-b - math.sqrt(_np_maximum(disc, 0.0))) / a
    ys = oy + ts * dy
    t = ts if (disc >= 0 and ts > _EPS_T and ys >= P[5] and ys <= P[6]) else inf
    for q in range(2):
        tc = (P[7] if q == 0 else P[8]) * idy
        xc, zc = ox + tc * dx, oz + tc * dz
        if tc > _EPS_T and xc * xc + zc * zc <= r2 and tc < t:
            t = tc
    return t


@njit(cache=True, nogil=True, error_model="numpy")
def _cast_view_kernel(us, vs, cx, cy, fx, fy, R, ident, kinds, P, box, t_out, pid_out):
    """Nearest hit of the ray through every ``(us[j], vs[i])``; part ``k`` is only tested in the
    rows ``box[k, 0] <= i < box[k, 1]`` and columns ``box[k, 2] <= j < box[k, 3]``."""
    n = kinds.shape[0]
    active = np.empty(n, np.int64)
    for i in range(vs.shape[0]):
        b = -(vs[i] - cy) / fy
        m = 0  # the parts whose rows cover row i, in order
        for k in range(n):
            if box[k, 0] <= i < box[k, 1] and box[k, 2] < box[k, 3]:
                active[m] = k
                m += 1
        for j in range(us.shape[0]):
            a = (us[j] - cx) / fx
            dx, dy, dz = _ray_dir(a, b, R, ident)
            idx, idy, idz = 1.0 / dx, 1.0 / dy, 1.0 / dz
            best = np.inf
            bp = -1
            for q in range(m):
                k = active[q]
                if j < box[k, 2] or j >= box[k, 3]:
                    continue
                tk = _intersect1(kinds[k], P[k], dx, dy, dz, idx, idy, idz)
                if tk < best:
                    best = tk
                    bp = k
            t_out[i, j] = best
            pid_out[i, j] = bp


@njit(cache=True, nogil=True, error_model="numpy")
def _surface_kernel(us, vs, cx, cy, fx, fy, R, ident, C, t, pid, kinds, S, tex_of, tex_plain, texel1, texel2,
                    L, ambient, diffuse, headlight, head_range, light_pos, f_eff,
                    su_out, sv_out, shade_out, q1_out, q2_out, side_idx, side_qx, side_qz, side_r):
    """Surface coordinates, the shading factor and the mip-level arguments of every hit pixel.

    ``q1, q2`` are ``max(footprint, 1e-12) / texel`` of the texture's two lookups (their log2
    is numpy's); cylinder sides get ``su`` afterwards from ``arctan2`` (numpy's), from the
    ``(index, qx, qz, r)`` written to ``side_*``. Returns the number of those.
    """
    W = us.shape[0]
    ns = 0
    for i in range(vs.shape[0]):
        b = -(vs[i] - cy) / fy
        for j in range(W):
            k = pid[i, j]
            if k < 0:
                q1_out[i, j] = 1.0
                q2_out[i, j] = 1.0
                continue
            a = (us[j] - cx) / fx
            ex, ey, ez = _ray_dir(a, b, R, ident)
            tt = t[i, j]
            px, py, pz = C[0] + tt * ex, C[1] + tt * ey, C[2] + tt * ez
            Q = S[k]
            kind = kinds[k]
            su = 0.0
            sv = 0.0
            if kind == _PLANE:
                qx, qy, qz = px - Q[0], py - Q[1], pz - Q[2]
                su = qx * Q[3] + qy * Q[4] + qz * Q[5]
                sv = qx * Q[6] + qy * Q[7] + qz * Q[8]
                nx, ny, nz = Q[9], Q[10], Q[11]
            elif kind == _BOX:
                c, s = Q[3], Q[4]
                hx, hy, hz = Q[5], Q[6], Q[7]
                qx, qy, qz = px - Q[0], py - Q[1], pz - Q[2]
                lx, ly, lz = c * qx - s * qz, qy, s * qx + c * qz
                rx, ry, rz = abs(lx) / hx, abs(ly) / hy, abs(lz) / hz
                if rx >= ry and rx >= rz:
                    ax = 0
                elif ry >= rz:
                    ax = 1
                else:
                    ax = 2
                su = lz + hz if ax == 0 else lx + hx
                sv = lz + hz if ax == 1 else hy - ly
                nlx = np.sign(lx) if ax == 0 else 0.0
                nly = np.sign(ly) if ax == 1 else 0.0
                nlz = np.sign(lz) if ax == 2 else 0.0
                nx = c * nlx + s * nlz
                ny = nly
                nz = -s * nlx + c * nlz
            else:  # cylinder: Q = cx, cz, y0, y1, r
                r = Q[4]
                qx, qz = px - Q[0], pz - Q[1]
                rad = math.sqrt(qx * qx + qz * qz)
                d_side = abs(rad - r)
                d_top, d_bot = abs(py - Q[3]), abs(py - Q[2])
                side = d_side <= d_top and d_side <= d_bot
                top = (not side) and d_top <= d_bot
                inv = 1.0 / rad if rad > 0 else 0.0
                if side:
                    side_idx[ns] = i * W + j
                    side_qx[ns] = qx
                    side_qz[ns] = qz
                    side_r[ns] = r
                    ns += 1
                    sv = Q[3] - py
                    nx, ny, nz = qx * inv, 0.0, qz * inv
                else:
                    su = qx + r
                    sv = qz + r
                    nx, nz = 0.0, 0.0
                    ny = 1.0 if top else -1.0
            ndd = nx * ex + ny * ey + nz * ez
            flip = -1.0 if ndd > 0 else 1.0
            nx, ny, nz = nx * flip, ny * flip, nz * flip
            cos_rel = abs(ndd)
            footprint = tt / (f_eff * math.sqrt(_np_maximum(cos_rel, 1e-4)))
            shade = ambient + diffuse * _np_maximum(0.0, nx * L[0] + ny * L[1] + nz * L[2])
            if headlight > 0:
                hx_, hy_, hz_ = light_pos[0] - px, light_pos[1] - py, light_pos[2] - pz
                rr = math.sqrt(hx_ * hx_ + hy_ * hy_ + hz_ * hz_)
                cos_h = _np_maximum(0.0, (nx * hx_ + ny * hy_ + nz * hz_) / _np_maximum(rr, 1e-9))
                rq = rr / head_range
                shade = shade + headlight * cos_h / (1.0 + rq * rq)
            su_out[i, j] = su
            sv_out[i, j] = sv
            shade_out[i, j] = np.float32(shade)
            ti = tex_of[k]
            if tex_plain[ti]:
                q1_out[i, j] = 1.0
                q2_out[i, j] = 1.0
            else:
                f = _np_maximum(footprint, 1e-12)
                q1_out[i, j] = f / texel1[ti]
                q2_out[i, j] = f / texel2[ti]
    return ns


#: Lookups of one texture level are one cv2.remap call, on maps of this many columns.
_REMAP_COLS = 1024
#: Group of the lookups of level ``k`` of texture ``t``: ``t * _MAX_LEVELS + k``.
_MAX_LEVELS = 16


@njit(cache=True, nogil=True, inline="always")
def _remap_coord(su, sv, nk, wrap):
    """:func:`_remap`'s float32 map coordinates of one point in a level of ``nk`` texels."""
    if wrap:
        x = _np_mod_pow2(su * nk - 0.5, nk)
        y = _np_mod_pow2(sv * nk - 0.5, nk)
    else:
        x = _np_mod_pow2(su, 2.0)
        y = _np_mod_pow2(sv, 2.0)
        x = (2.0 - x if x > 1.0 else x) * nk - 0.5
        y = (2.0 - y if y > 1.0 else y) * nk - 0.5
    return np.float32(x + 1.0), np.float32(y + 1.0)


@njit(cache=True, nogil=True, error_model="numpy")
def _lookup_plan_kernel(pid, su_in, sv_in, lam1, lam2, tex_of, tex_plain, tex_aperiodic, tex_wrap, tex_scale, nlev,
                        sizes, rot_c, rot_s, ap_scale, count, start, frac, k0s, pos, mx, my):
    """Every texel lookup of a view, grouped by (texture, level) for one cv2.remap call each.

    A pixel makes one lookup (two for an aperiodic texture, ``q = 0, 1``) at level ``k0`` and,
    unless its blend weight ``frac`` is 0, at ``k0 + 1`` (``which = 0, 1``), exactly as
    :func:`_sample_levels`. Writes the map coordinates ``mx, my`` (float32, group ``g`` at
    ``start[g] .. start[g] + count[g]``, groups padded to whole rows of ``_REMAP_COLS``),
    ``start`` (``n_groups + 1``), ``count``, ``pos`` ``(H W, 2, 2)`` (where each lookup's
    sample is, -1 none) and ``frac`` ``(H W, 2)`` float32; all preallocated (``count``
    ``n_groups``, ``start`` ``n_groups + 1``, ``k0s`` ``(H W, 2)`` int8 scratch, ``mx, my`` at
    least ``4 H W + n_groups * _REMAP_COLS``). Returns the number of map entries used.
    """
    H, W = pid.shape
    n_groups = count.shape[0]
    count[:] = 0
    for i in range(H):
        for j in range(W):
            k = pid[i, j]
            if k < 0:
                continue
            ti = tex_of[k]
            if tex_plain[ti]:
                continue
            p = i * W + j
            nq = 2 if tex_aperiodic[ti] else 1
            for q in range(nq):
                lam = lam1[i, j] if q == 0 else lam2[i, j]
                lam = min(max(lam, 0.0), nlev[ti] - 1.0)
                k0 = int(lam)
                f = np.float32(lam - k0)
                k0s[p, q] = k0
                frac[p, q] = f
                g = ti * _MAX_LEVELS + k0
                count[g] += 1
                if k0 + 1 < nlev[ti] and f != 0:  # frac 0 adds (b - a) * 0: a is exact alone
                    count[g + 1] += 1
    start[0] = 0
    for g in range(n_groups):
        start[g + 1] = start[g] + (count[g] + _REMAP_COLS - 1) // _REMAP_COLS * _REMAP_COLS
    total = start[n_groups]
    for g in range(n_groups):  # padding of the last row of each group
        for e in range(start[g] + count[g], start[g + 1]):
            mx[e] = 1.0
            my[e] = 1.0
    fill = start[:n_groups].copy()
    for i in range(H):
        for j in range(W):
            k = pid[i, j]
            if k < 0:
                continue
            ti = tex_of[k]
            if tex_plain[ti]:
                continue
            p = i * W + j
            su = su_in[i, j] / tex_scale[ti]
            sv = sv_in[i, j] / tex_scale[ti]
            wrap = tex_wrap[ti]
            nq = 2 if tex_aperiodic[ti] else 1
            for q in range(nq):
                if q == 1:
                    su, sv = ((rot_c * su - rot_s * sv) * ap_scale + 0.371,
                              (rot_s * su + rot_c * sv) * ap_scale + 0.613)
                k0 = np.int64(k0s[p, q])
                pos[p, q, 1] = -1
                nw = 2 if (k0 + 1 < nlev[ti] and frac[p, q] != 0) else 1
                for w in range(nw):
                    g = ti * _MAX_LEVELS + k0 + w
                    e = fill[g]
                    fill[g] += 1
                    x, y = _remap_coord(su, sv, float(sizes[ti, k0 + w] - 2), wrap)
                    mx[e] = x
                    my[e] = y
                    pos[p, q, w] = e
    return total


@njit(cache=True, nogil=True)
def _compose_kernel(pid, samples, pos, frac, shade, tex_of, tex_plain, tex_aperiodic, tex_color, tex_mean, ap_norm,
                    lcol, background, rad):
    """Radiance of every pixel: the trilinear blend of its samples (and the aperiodic blend of
    its two lookups, as :func:`_sample_texture`) times the shading."""
    H, W = pid.shape
    one = np.float32(1.0)
    zero = np.float32(0.0)
    two = np.float32(2.0)
    for i in range(H):
        for j in range(W):
            k = pid[i, j]
            if k < 0:
                for c in range(3):
                    rad[i, j, c] = background[c]
                continue
            ti = tex_of[k]
            p = i * W + j
            g = shade[i, j]
            if tex_plain[ti]:
                for c in range(3):
                    rad[i, j, c] = tex_color[ti, c] * (g * lcol[c])
                continue
            e0, e1 = pos[p, 0, 0], pos[p, 0, 1]
            f = frac[p, 0]
            ap = tex_aperiodic[ti]
            for c in range(3):
                a = samples[e0, c]
                if e1 >= 0:
                    a = a + (samples[e1, c] - a) * f
                if ap:
                    b = samples[pos[p, 1, 0], c]
                    e3 = pos[p, 1, 1]
                    if e3 >= 0:
                        b = b + (samples[e3, c] - b) * frac[p, 1]
                    m = tex_mean[ti, c]
                    a = min(max((a + b - two * m) * ap_norm + m, zero), one)
                rad[i, j, c] = a * (g * lcol[c])


@njit(cache=True, nogil=True, error_model="numpy")
def _occlusion_kernel(t_left, a_left, b_left, baseline_m, cx, cy, fx, fy, R, ident, kinds, P, bounds, occ):
    """:func:`_occlusion`: each left point seen from the right centre; ``bounds[k]`` is
    ``(active, culled, umin, umax, vmin, vmax)`` of part ``k`` in the right image."""
    H, W = t_left.shape
    n = kinds.shape[0]
    for i in range(H):
        for j in range(W):
            z = t_left[i, j]
            if not math.isfinite(z):
                occ[i, j] = False
                continue
            ur = cx + fx * (a_left[j] - baseline_m / z)
            vr = cy - fy * b_left[i]
            if not (ur >= -0.5 and ur <= W - 0.5 and vr >= -0.5 and vr <= H - 0.5):
                occ[i, j] = True
                continue
            a = (ur - cx) / fx
            b = -(vr - cy) / fy
            dx, dy, dz = _ray_dir(a, b, R, ident)
            idx, idy, idz = 1.0 / dx, 1.0 / dy, 1.0 / dz
            th = np.inf
            for k in range(n):
                if bounds[k, 0] == 0.0:
                    continue
                if bounds[k, 1] != 0.0 and not (ur >= bounds[k, 2] and ur <= bounds[k, 3]
                                                and vr >= bounds[k, 4] and vr <= bounds[k, 5]):
                    continue
                tk = _intersect1(kinds[k], P[k], dx, dy, dz, idx, idy, idz)
                if tk < th:
                    th = tk
            occ[i, j] = th < z * (1.0 - 1e-7) - 1e-9


@njit(cache=True, nogil=True)
def _effects_pre_kernel(rad, gains, fac, img):
    """``img = radiance * gains`` then ``*= vignetting factor`` (``fac`` ``(H, W)`` or empty), float32."""
    H, W = rad.shape[0], rad.shape[1]
    vig = fac.shape[0] > 0
    for i in range(H):
        for j in range(W):
            for c in range(3):
                v = rad[i, j, c] * gains[c]
                if vig:
                    v = v * fac[i, j]
                img[i, j, c] = v


@njit(cache=True, nogil=True)
def _effects_post_kernel(img, offset, noise, sigma, out):
    """``clip(rint(img + offset + noise * sigma), 0, 255)`` as uint8 (``noise`` may be empty)."""
    H, W = img.shape[0], img.shape[1]
    add_off = offset != 0.0
    add_noise = noise.shape[0] > 0
    for i in range(H):
        for j in range(W):
            for c in range(3):
                v = img[i, j, c]
                if add_off:
                    v = v + offset
                if add_noise:
                    v = v + noise[i, j, c] * sigma
                v = np.rint(v)
                if v < 0:
                    v = np.float32(0.0)
                elif v > 255:
                    v = np.float32(255.0)
                out[i, j, c] = np.uint8(v)


class _TexturePack:
    """The scene's textures as the kernels read them (flags and parameters per texture)."""

    def __init__(self, textures: Sequence[Texture]):
        n = len(textures)
        self.textures = tuple(textures)
        self.plain = np.zeros(n, np.bool_)
        self.aperiodic = np.zeros(n, np.bool_)
        self.wrap = np.ones(n, np.bool_)
        self.scale = np.ones(n)
        self.texel1 = np.ones(n)
        self.texel2 = np.ones(n)
        self.color = np.zeros((n, 3), np.float32)
        self.mean = np.zeros((n, 3), np.float32)
        self.nlev = np.ones(n, np.int64)
        self.sizes = np.full((n, _MAX_LEVELS), 3, np.int64)
        self.levels: list = []
        for i, tex in enumerate(textures):
            self.color[i] = np.asarray(tex.color_bgr, np.float32)
            self.scale[i] = tex.scale_m
            self.texel1[i] = tex.scale_m / _TEX_N
            self.texel2[i] = tex.scale_m / _TEX_N / _APERIODIC_SCALE
            pyr = _texture_levels(tex)
            if pyr is None:
                self.plain[i] = True
                self.levels.append(())
                continue
            levels, mode = pyr
            if len(levels) > _MAX_LEVELS:  # pragma: no cover - _TEX_N = 512 makes 10
                raise ValueError("too many mip levels")
            self.aperiodic[i] = tex.kind in _APERIODIC_KINDS
            self.wrap[i] = mode == "wrap"
            self.mean[i] = levels[-1][1, 1]
            self.nlev[i] = len(levels)
            for k, lv in enumerate(levels):
                self.sizes[i, k] = lv.shape[0]
            self.levels.append(levels)


def _part_tables(parts) -> tuple[np.ndarray, np.ndarray, list[Texture], np.ndarray]:
    """Kinds, surface parameters, textures and texture index of the parts (camera-free)."""
    n = len(parts)
    kinds = np.zeros(n, np.int64)
    S = np.zeros((n, 12))
    textures: list[Texture] = []
    index: dict[Texture, int] = {}
    tex_of = np.zeros(n, np.int64)
    for k, p in enumerate(parts):
        if isinstance(p, _PlanePart):
            kinds[k] = _PLANE
            S[k] = np.r_[p.p0, p.e1, p.e2, p.n]
        elif isinstance(p, _BoxPart):
            kinds[k] = _BOX
            S[k, :8] = (p.c[0], p.c[1], p.c[2], p.cos, p.sin, p.h[0], p.h[1], p.h[2])
        elif isinstance(p, _CylPart):
            kinds[k] = _CYL
            S[k, :5] = (p.cx, p.cz, p.y0, p.y1, p.r)
        else:  # pragma: no cover - all parts are one of the three
            raise TypeError(f"unknown part {type(p).__name__}")
        if p.texture not in index:
            index[p.texture] = len(textures)
            textures.append(p.texture)
        tex_of[k] = index[p.texture]
    return kinds, S, textures, tex_of


def _cast_params(parts, O: np.ndarray) -> np.ndarray:
    """Per-part intersection parameters for rays from ``O`` (the scalars of the ``intersect`` methods)."""
    P = np.zeros((len(parts), 9))
    for k, p in enumerate(parts):
        if isinstance(p, _PlanePart):
            P[k, :4] = (p.n[0], p.n[1], p.n[2], p.offset - float(O @ p.n))
        elif isinstance(p, _BoxPart):
            o = O - p.c
            c, s = p.cos, p.sin
            ox, oy, oz = c * o[0] - s * o[2], o[1], s * o[0] + c * o[2]
            hx, hy, hz = p.h
            P[k] = (c, s, 1.0 if p.rotated else 0.0, -hx - ox, hx - ox, -hy - oy, hy - oy, -hz - oz, hz - oz)
        else:
            ox, oy, oz = O[0] - p.cx, O[1], O[2] - p.cz
            r2 = p.r * p.r
            P[k] = (ox, oy, oz, r2, ox * ox + oz * oz - r2, p.y0, p.y1, p.y1 - oy, p.y0 - oy)
    return P


class _Compiled:
    """A scene's parts and textures, ready for the kernels."""

    def __init__(self, parts):
        self.parts = parts
        self.kinds, self.S, textures, self.tex_of = _part_tables(parts)
        self.tex = _TexturePack(textures)


def _grid_boxes(parts, cam: _Camera, us, vs) -> np.ndarray:
    """Per part, the rows and columns of the grid its projected bounds cover (as :func:`_cast_grid`)."""
    box = np.zeros((len(parts), 4), np.int64)
    for k, p in enumerate(parts):
        bd = cam.screen_bounds(p)
        if bd is False:
            continue
        if bd is None:
            box[k] = (0, len(vs), 0, len(us))
            continue
        box[k] = (np.searchsorted(vs, bd[2], "left"), np.searchsorted(vs, bd[3], "right"),
                  np.searchsorted(us, bd[0], "left"), np.searchsorted(us, bd[1], "right"))
    return box


_SCRATCH = threading.local()


def _scratch(name: str, shape, dtype) -> np.ndarray:
    """A per-thread work array, reused from call to call (fresh large arrays cost page faults)."""
    store = getattr(_SCRATCH, "arrays", None)
    if store is None:
        store = _SCRATCH.arrays = {}
    shape = tuple(int(x) for x in np.atleast_1d(shape))
    a = store.get(name)
    if a is None or a.shape != shape or a.dtype != np.dtype(dtype):
        a = store[name] = np.empty(shape, dtype)
    return a


def _render_view_nb(comp: _Compiled, cam: _Camera, width, height, s, *, shade, lighting=None, light_pos=None,
                    background=(0, 0, 0), slot: int = 0, keep: bool = True):
    """:func:`_render_view` with the kernels (bit-identical).

    ``slot`` names the work arrays the radiance lives in (views rendered one after the other
    and used together need different slots); ``keep=False`` returns ``t`` and ``pid`` in work
    arrays too (valid until the next call with the same slot).
    """
    parts = comp.parts
    us = (np.arange(width * s) + 0.5) / s - 0.5
    vs = (np.arange(height * s) + 0.5) / s - 0.5
    W, H = width * s, height * s
    R = np.ascontiguousarray(cam.R, dtype=np.float64)
    P = _cast_params(parts, cam.C)
    box = _grid_boxes(parts, cam, us, vs)
    if keep:
        t, pid = np.empty((H, W)), np.empty((H, W), np.int32)
    else:
        t, pid = _scratch(f"t{slot}", (H, W), np.float64), _scratch(f"pid{slot}", (H, W), np.int32)
    _cast_view_kernel(us, vs, float(cam.cx), float(cam.cy), float(cam.fx), float(cam.fy), R, cam.identity,
                      comp.kinds, P, box, t, pid)
    if not shade:
        return t, pid, None
    tx = comp.tex
    n = H * W
    su, sv = _scratch("su", (H, W), np.float64), _scratch("sv", (H, W), np.float64)
    shade32 = _scratch("shade", (H, W), np.float32)
    q1, q2 = _scratch("q1", (H, W), np.float64), _scratch("q2", (H, W), np.float64)
    side_idx = _scratch("side_idx", n, np.int64)
    side_qx, side_qz, side_r = (_scratch(f"side_{x}", n, np.float64) for x in ("qx", "qz", "r"))
    L = np.asarray(lighting.direction, dtype=np.float64)
    lp = np.asarray(light_pos, dtype=np.float64)
    ns = _surface_kernel(us, vs, float(cam.cx), float(cam.cy), float(cam.fx), float(cam.fy), R, cam.identity,
                         np.asarray(cam.C, np.float64), t, pid, comp.kinds, comp.S, comp.tex_of, tx.plain,
                         tx.texel1, tx.texel2, L, float(lighting.ambient), float(lighting.diffuse),
                         float(lighting.headlight), float(lighting.headlight_range_m), lp, float(cam.fx * s),
                         su, sv, shade32, q1, q2, side_idx, side_qx, side_qz, side_r)
    if ns:
        su.ravel()[side_idx[:ns]] = np.arctan2(side_qz[:ns], side_qx[:ns]) * side_r[:ns]
    lam1 = np.log2(q1, out=q1)
    lam2 = np.log2(q2, out=q2) if tx.aperiodic.any() else q2
    c, s_ = _APERIODIC_ROT
    n_groups = len(tx.textures) * _MAX_LEVELS
    cap = 4 * n + n_groups * _REMAP_COLS
    count, start = np.empty(n_groups, np.int64), np.empty(n_groups + 1, np.int64)
    frac, k0s = _scratch("frac", (n, 2), np.float32), _scratch("k0s", (n, 2), np.int8)
    pos = _scratch("pos", (n, 2, 2), np.int32)
    mx, my = _scratch("mx", cap, np.float32), _scratch("my", cap, np.float32)
    _lookup_plan_kernel(pid, su, sv, lam1, lam2, comp.tex_of, tx.plain, tx.aperiodic, tx.wrap, tx.scale, tx.nlev,
                        tx.sizes, c, s_, _APERIODIC_SCALE, count, start, frac, k0s, pos, mx, my)
    samples = _scratch("samples", (cap, 3), np.float32)
    for g in np.flatnonzero(count):
        ti, k = divmod(int(g), _MAX_LEVELS)
        a, b = int(start[g]), int(start[g + 1])
        shp = (-1, _REMAP_COLS)
        out = samples[a:b].reshape(-1, _REMAP_COLS, 3)
        res = cv2.remap(tx.levels[ti][k], mx[a:b].reshape(shp), my[a:b].reshape(shp), cv2.INTER_LINEAR, dst=out,
                        borderMode=cv2.BORDER_REPLICATE)
        if not np.shares_memory(res, out):  # pragma: no cover - cv2 wrote elsewhere
            out[...] = res
    rad = _scratch(f"rad{slot}", (H, W, 3), np.float32)
    _compose_kernel(pid, samples, pos, frac, shade32, comp.tex_of, tx.plain, tx.aperiodic, tx.color, tx.mean,
                    np.float32(1.0 / math.sqrt(2.0)), np.asarray(lighting.color_bgr, np.float32),
                    np.asarray(background, np.float32), rad)
    return t, pid, rad


def _occlusion_nb(comp: _Compiled, cam_right: _Camera, t_left, a_left, b_left, baseline_m, width,
                  height) -> np.ndarray:
    """:func:`_occlusion` with the kernel (identical)."""
    parts = comp.parts
    bounds = np.zeros((len(parts), 6))
    for k, p in enumerate(parts):
        bd = cam_right.screen_bounds(p)
        if bd is False:
            continue
        if bd is None:
            bounds[k, 0] = 1.0
        else:
            bounds[k] = (1.0, 1.0, bd[0], bd[1], bd[2], bd[3])
    occ = np.empty(t_left.shape, np.bool_)
    _occlusion_kernel(np.ascontiguousarray(t_left, dtype=np.float64), np.asarray(a_left, np.float64),
                      np.asarray(b_left, np.float64), float(baseline_m), float(cam_right.cx), float(cam_right.cy),
                      float(cam_right.fx), float(cam_right.fy), np.ascontiguousarray(cam_right.R, dtype=np.float64),
                      cam_right.identity, comp.kinds, _cast_params(parts, cam_right.C), bounds, occ)
    return occ


@functools.lru_cache(maxsize=8)
def _vignette_factor(h: int, w: int, cx: float, cy: float, vignetting: float) -> np.ndarray:
    """The ``(H, W)`` float32 factor of :func:`_apply_effects` (read-only, cached)."""
    du = (np.arange(w, dtype=np.float32) - cx) ** 2
    dv = (np.arange(h, dtype=np.float32) - cy) ** 2
    rmax2 = max(cx ** 2, (w - 1 - cx) ** 2) + max(cy ** 2, (h - 1 - cy) ** 2)
    fac = np.ascontiguousarray(1.0 - vignetting * (dv[:, None] + du[None, :]) / np.float32(rmax2))
    fac.setflags(write=False)
    return fac


def _apply_effects_nb(radiance: np.ndarray, eff: CameraEffects, cx: float, cy: float,
                      rng: np.random.Generator) -> np.ndarray:
    """:func:`_apply_effects` with the kernels (identical; the same draws of ``rng``)."""
    h, w = radiance.shape[:2]
    gains = np.asarray([255.0 * eff.gain * x for x in eff.white_balance_bgr], np.float32)
    fac = (_vignette_factor(h, w, float(cx), float(cy), float(eff.vignetting)) if eff.vignetting > 0
           else np.zeros((0, 0), np.float32))
    img = _scratch("fx_img", (h, w, 3), np.float32)
    _effects_pre_kernel(np.ascontiguousarray(radiance, dtype=np.float32), gains, fac, img)
    if eff.blur_sigma_px > 0:
        blurred = _scratch("fx_blur", (h, w, 3), np.float32)
        res = cv2.GaussianBlur(img, (0, 0), eff.blur_sigma_px, dst=blurred, borderType=cv2.BORDER_REFLECT)
        img = blurred if np.shares_memory(res, blurred) else res
    noise = np.zeros((0, 0, 0), np.float32)
    if eff.noise_sigma > 0:  # the draws of rng.standard_normal(img.shape, dtype=np.float32)
        noise = rng.standard_normal(dtype=np.float32, out=_scratch("fx_noise", (h, w, 3), np.float32))
    out = np.empty((h, w, 3), np.uint8)
    _effects_post_kernel(img, np.float32(eff.offset), noise, np.float32(eff.noise_sigma), out)
    return out


# ---------------------------------------------------------------------- presets
_PRESET_EFFECTS = {
    "day": (CameraEffects(gain=1.0, offset=0.0, white_balance_bgr=(1.0, 1.0, 1.0), noise_sigma=1.0,
                          blur_sigma_px=0.4, vignetting=0.15),
            CameraEffects(gain=0.96, offset=2.0, white_balance_bgr=(1.02, 1.0, 0.98), noise_sigma=1.1,
                          blur_sigma_px=0.5, vignetting=0.18)),
    "night": (CameraEffects(gain=1.1, offset=3.0, white_balance_bgr=(0.8, 1.0, 1.2), noise_sigma=4.0,
                            blur_sigma_px=0.7, vignetting=0.35),
              CameraEffects(gain=1.04, offset=5.0, white_balance_bgr=(0.77, 1.0, 1.23), noise_sigma=4.5,
                            blur_sigma_px=0.8, vignetting=0.4)),
}


def preset_effects(preset: str, *, rng: np.random.Generator | None = None) -> tuple[CameraEffects, CameraEffects]:
    """Left and right camera effects of a lighting preset.

    Parameters
    ----------
    preset : {"day", "night"}
        ``day``: bright, low noise; ``night``: under the robot's LED light, dimmer, warmer
        white balance, noisier.
    rng : numpy.random.Generator, optional
        If given, each camera's parameters are jittered a little (gain +-8 %, offset +-3,
        white balance +-3 %, noise and blur +-20 %).

    Returns
    -------
    (CameraEffects, CameraEffects)
    """
    _choice("preset", preset, PRESETS)
    left, right = _PRESET_EFFECTS[preset]
    if rng is None:
        return left, right

    def jitter(e: CameraEffects) -> CameraEffects:
        return replace(e, gain=e.gain * rng.uniform(0.92, 1.08), offset=e.offset + rng.uniform(-3, 3),
                       white_balance_bgr=tuple(x * rng.uniform(0.97, 1.03) for x in e.white_balance_bgr),
                       noise_sigma=e.noise_sigma * rng.uniform(0.8, 1.2),
                       blur_sigma_px=e.blur_sigma_px * rng.uniform(0.8, 1.2))

    return jitter(left), jitter(right)


def preset_lighting(preset: str | None, lighting: Lighting) -> Lighting:
    """The scene's lighting under a preset (``None`` or ``"day"``: unchanged; ``"night"``:
    dim ambient and room light, a warm LED headlight at the rig)."""
    if preset is None or _choice("preset", preset, PRESETS) == "day":
        return lighting
    return replace(lighting, ambient=0.4 * lighting.ambient, diffuse=0.15 * lighting.diffuse,
                   headlight=0.9, headlight_range_m=2.0, color_bgr=(0.8, 0.95, 1.0))


# ---------------------------------------------------------------------- rendering
def _check_pose(T_world_rig) -> np.ndarray:
    if T_world_rig is None:
        return np.eye(4)
    T = np.array(T_world_rig, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_world_rig must be a finite (4, 4) matrix, got shape {T.shape}")
    R = T[:3, :3]
    if (not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6)
            or np.linalg.det(R) < 0):
        raise ValueError("T_world_rig must be a rigid transform (rotation, translation, last row 0 0 0 1)")
    return T


class _Views(NamedTuple):
    left: np.ndarray
    right: np.ndarray
    t_left: np.ndarray
    pid_left: np.ndarray
    parts: list
    occlusion: object
    cam_right: "_Camera"
    T: np.ndarray
    effects_left: CameraEffects
    effects_right: CameraEffects
    lighting: Lighting
    supersample: int
    seed: int


def _render_views(scene, rig, T_world_rig, effects_left, effects_right, preset, seed, supersample) -> _Views:
    """Check the arguments and render both images (and the left view's hits at pixel centres)."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene must be a Scene, got {type(scene).__name__}")
    if not isinstance(rig, StereoRig):
        raise ValueError(f"rig must be a StereoRig, got {type(rig).__name__}")
    if preset is not None:
        _choice("preset", preset, PRESETS)
    seed = _int("seed", seed, lo=0)
    s = _int("supersample", supersample, lo=1, hi=4)
    for n, e in (("effects_left", effects_left), ("effects_right", effects_right)):
        if e is not None and not isinstance(e, CameraEffects):
            raise ValueError(f"{n} must be a CameraEffects, got {type(e).__name__}")
    T = _check_pose(T_world_rig)
    floor_y = scene.resolved_floor_y(rig)
    if preset is not None:
        pl, pr = preset_effects(preset)
        effects_left = effects_left or pl
        effects_right = effects_right or pr
    effects_left = effects_left or CameraEffects()
    effects_right = effects_right or CameraEffects()
    lighting = preset_lighting(preset, scene.lighting)

    parts = _compile(scene, floor_y)
    if _RENDERER == "numba":
        comp = _Compiled(parts)
        view = functools.partial(_render_view_nb, comp)
        occlusion = functools.partial(_occlusion_nb, comp)
        effects = _apply_effects_nb
    else:
        view = functools.partial(_render_view, parts)
        occlusion = functools.partial(_occlusion, parts)
        effects = _apply_effects
    R, tw = T[:3, :3], T[:3, 3]
    half_b = 0.5 * rig.baseline_m
    cam_l = _Camera(tw + R @ np.array([-half_b, 0.0, 0.0]), R, rig.fx, rig.fy, rig.cx0, rig.cy0)
    cam_r = _Camera(tw + R @ np.array([half_b, 0.0, 0.0]), R, rig.fx, rig.fy, rig.cx1, rig.cy1)
    W, H = rig.width, rig.height
    kw = dict(shade=True, lighting=lighting, light_pos=tw, background=scene.background_bgr)

    nb = {"slot": 0, "keep": s == 1} if _RENDERER == "numba" else {}
    t_l, pid_l, rad_l = view(cam_l, W, H, s, **kw, **nb)
    nb = {"slot": 1, "keep": False} if _RENDERER == "numba" else {}
    _, _, rad_r = view(cam_r, W, H, s, **kw, **nb)
    if s > 1:
        rad_l = rad_l.reshape(H, s, W, s, 3).mean(axis=(1, 3))
        rad_r = rad_r.reshape(H, s, W, s, 3).mean(axis=(1, 3))
        t_l, pid_l, _ = view(cam_l, W, H, 1, shade=False)

    ss = np.random.SeedSequence(seed)
    rng_l, rng_r = (np.random.default_rng(x) for x in ss.spawn(2))
    left = effects(rad_l, effects_left, rig.cx0, rig.cy0, rng_l)
    right = effects(rad_r, effects_right, rig.cx1, rig.cy1, rng_r)
    return _Views(left, right, t_l, pid_l, parts, occlusion, cam_r, T, effects_left, effects_right, lighting, s,
                  seed)


def render_images(scene: Scene, rig: StereoRig, *, T_world_rig=None, effects_left: CameraEffects | None = None,
                  effects_right: CameraEffects | None = None, preset: str | None = None, seed: int = 0,
                  supersample: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The images of :func:`render_pair` alone (the same pixels), without the ground truth.

    Skips the occlusion mask and the per-obstacle truth, for loops that only need the images
    (the closed-loop simulator). Parameters as :func:`render_pair`.

    Returns
    -------
    left, right : (H, W, 3) uint8 ndarray
        BGR images.
    """
    v = _render_views(scene, rig, T_world_rig, effects_left, effects_right, preset, seed, supersample)
    return v.left, v.right


def render_pair(scene: Scene, rig: StereoRig, *, T_world_rig=None, effects_left: CameraEffects | None = None,
                effects_right: CameraEffects | None = None, preset: str | None = None, seed: int = 0,
                supersample: int = 1) -> RenderedPair:
    """Render a scene as a rectified stereo pair with the left view's exact ground truth.

    Parameters
    ----------
    scene : Scene
    rig : StereoRig
        Intrinsics and baseline; its ``mount_height_m`` places the floor unless
        ``scene.floor_y_m`` is set.
    T_world_rig : (4, 4) array_like, optional
        Pose of the rig in the world (rigid); default identity.
    effects_left, effects_right : CameraEffects, optional
        Per-camera effects. Default: the preset's, or none at all without a preset.
    preset : {"day", "night"} or None
        Lighting preset: sets the default effects and modifies the lighting
        (see :func:`preset_effects`, :func:`preset_lighting`).
    seed : int
        Seed of the camera noise (non-negative).
    supersample : int
        Rays per pixel along each axis (1 = one ray through each pixel centre; 2 = 2x2
        anti-aliasing). Ground truth is always at pixel centres.

    Returns
    -------
    RenderedPair
    """
    v = _render_views(scene, rig, T_world_rig, effects_left, effects_right, preset, seed, supersample)
    left, right, t_l, pid_l, parts, T = v.left, v.right, v.t_left, v.pid_left, v.parts, v.T
    W, H = rig.width, rig.height

    depth = t_l  # cameras share the rig's orientation: camera depth == rig-frame z
    labels_of = np.array([p.label for p in parts] + [LABEL_NOTHING], np.int32)
    label = labels_of[pid_l]  # pid -1 -> last entry
    valid = np.isfinite(depth)
    with np.errstate(divide="ignore"):
        disp = np.where(valid, rig.focal_baseline / np.where(valid, depth, 1.0) - rig.doffs, np.inf)
    a_left = (np.arange(W) - rig.cx0) / rig.fx
    b_left = -(np.arange(H) - rig.cy0) / rig.fy
    occluded = v.occlusion(v.cam_right, depth, a_left, b_left, rig.baseline_m, W, H)

    # per-obstacle truth
    Ti = np.linalg.inv(T)
    R_rw, t_rw = Ti[:3, :3], Ti[:3, 3]
    obstacles = []
    by_obstacle: dict[int, list] = {}
    for p in parts:
        if p.obstacle >= 0:
            by_obstacle.setdefault(p.obstacle, []).append(p)
    for k, o in enumerate(scene.obstacles):
        bs = [p.rig_bounds(R_rw, t_rw) for p in by_obstacle[k]]
        lo = np.min([b[0] for b in bs], axis=0)
        hi = np.max([b[1] for b in bs], axis=0)
        m = label == LABEL_FIRST_OBSTACLE + k
        n_pix = int(m.sum())
        obstacles.append(ObstacleTruth(
            id=k, label=LABEL_FIRST_OBSTACLE + k, kind=o.kind, nearest_z_m=float(lo[2]),
            nearest_visible_z_m=float(depth[m].min()) if n_pix else math.inf, n_pixels=n_pix,
            n_pixels_both=int((m & ~occluded).sum()), bbox_min_m=tuple(float(x) for x in lo),
            bbox_max_m=tuple(float(x) for x in hi)))

    return RenderedPair(left=left, right=right, depth_m=depth, disparity_px=disp, label=label,
                        occluded=occluded, obstacles=tuple(obstacles), rig=rig, T_world_rig=T, scene=scene,
                        preset=preset, seed=v.seed, supersample=v.supersample, effects_left=v.effects_left,
                        effects_right=v.effects_right, lighting=v.lighting)


# ---------------------------------------------------------------------- scene generators
def _texture_weights(textures) -> tuple[list[str], np.ndarray]:
    if isinstance(textures, str):
        textures = (textures,)
    if isinstance(textures, Mapping):
        kinds, w = list(textures.keys()), [float(textures[k]) for k in textures]
    else:
        kinds = list(textures)
        w = [1.0] * len(kinds)
    if not kinds:
        raise ValueError(f"textures must name at least one of {', '.join(TEXTURE_KINDS)}")
    for k in kinds:
        _choice("texture kind", k, TEXTURE_KINDS)
    w = np.asarray(w, float)
    if np.any(~np.isfinite(w)) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("texture weights must be non-negative with a positive sum")
    return kinds, w / w.sum()


#: Tile sizes (m) of random textures: large enough that a tile's repeat lies beyond the
#: disparity range a matcher searches (a repeat is a second, equally good match).
_ROOM_TEXTURE_SCALE_M = (4.0, 6.0)
_OBSTACLE_TEXTURE_SCALE_M = (0.8, 1.6)


def _random_texture(rng: np.random.Generator, kinds, weights, scale_range) -> Texture:
    kind = str(rng.choice(kinds, p=weights))
    base = rng.uniform(0.3, 0.8)
    col = tuple(float(x) for x in np.clip(base + rng.normal(0.0, 0.08, 3), 0.08, 0.95))
    return Texture(kind=kind, scale_m=float(rng.uniform(*scale_range)), color_bgr=col,
                   contrast=float(rng.uniform(0.7, 1.3)), seed=int(rng.integers(0, 2**31 - 1)),
                   image=str(rng.choice(PHOTO_TEXTURES)), grey=bool(rng.random() < 0.3),
                   frequency=int(rng.integers(4, 17)))


def _world_bounds(o: ObstacleSpec, floor_y: float) -> tuple[np.ndarray, np.ndarray]:
    bs = [p.rig_bounds(np.eye(3), np.zeros(3)) for p in o._parts(floor_y)]
    return np.min([b[0] for b in bs], axis=0), np.max([b[1] for b in bs], axis=0)


def random_scene(rng_or_seed, rig: StereoRig, *, n_obstacles=(1, 4), z_range_m=(0.3, 3.0),
                 kinds: Sequence[str] = OBSTACLE_KINDS, textures=DEFAULT_TEXTURE_WEIGHTS) -> Scene:
    """A random room: textured floor, back wall, maybe side walls, obstacles in view.

    Obstacles stand on the floor (shelves hang above it), have their footprint centre inside
    the field of view of both cameras at their nearest distance (for the rig at the world
    origin), do not intersect each other or the walls, and are tall enough to be seen at
    their distance. One may still be hidden behind a nearer one (its ``n_pixels`` is then 0).
    The back wall is at least 1.5 m behind the farthest ``z_range_m``; each side wall is
    present with probability 1/2.

    Parameters
    ----------
    rng_or_seed : numpy.random.Generator or int
    rig : StereoRig
        Needs ``mount_height_m``.
    n_obstacles : int or (int, int)
        Number of obstacles, or an inclusive range to draw it from. Fewer are placed if
        there is no room after 60 attempts each.
    z_range_m : (float, float)
        Range of each obstacle's nearest forward distance (rig-frame ``z``), metres.
    kinds : sequence of str
        Obstacle kinds to draw from, among :data:`OBSTACLE_KINDS`.
    textures : sequence of str or mapping str -> float
        Texture kinds to draw from (uniformly, or with the given weights), among
        :data:`TEXTURE_KINDS`.

    Returns
    -------
    Scene
    """
    rng = rng_or_seed if isinstance(rng_or_seed, np.random.Generator) else \
        np.random.default_rng(_int("seed", rng_or_seed, lo=0))
    if not isinstance(rig, StereoRig):
        raise ValueError(f"rig must be a StereoRig, got {type(rig).__name__}")
    if rig.mount_height_m is None:
        raise ValueError("random_scene needs a rig with mount_height_m")
    if isinstance(n_obstacles, (int, np.integer)) and not isinstance(n_obstacles, bool):
        n_lo = n_hi = _int("n_obstacles", n_obstacles, lo=0)
    else:
        try:
            pair = tuple(n_obstacles)
        except TypeError:
            raise ValueError(f"n_obstacles must be an int or (low, high), got {n_obstacles!r}") from None
        if len(pair) != 2:
            raise ValueError(f"n_obstacles must be an int or (low, high), got {n_obstacles!r}")
        n_lo, n_hi = (_int("n_obstacles", x, lo=0) for x in pair)
        if n_hi < n_lo:
            raise ValueError(f"n_obstacles must be (low, high) with low <= high, got {n_obstacles!r}")
    z_lo, z_hi = _vec("z_range_m", z_range_m, 2)
    if not (0 < z_lo <= z_hi):
        raise ValueError(f"z_range_m must be (near, far) with 0 < near <= far, got {z_range_m!r}")
    kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
    if not kinds:
        raise ValueError(f"kinds must name at least one of {', '.join(OBSTACLE_KINDS)}")
    for k in kinds:
        _choice("obstacle kind", k, OBSTACLE_KINDS)
    tkinds, tw = _texture_weights(textures)

    h = rig.mount_height_m
    floor_y = -h
    tan_h = min(rig.cx0, rig.width - 1 - rig.cx0, rig.cx1, rig.width - 1 - rig.cx1) / rig.fx
    tan_v = min(rig.cy0, rig.height - 1 - rig.cy0) / rig.fy
    half_b = rig.baseline_m / 2

    back_lo = max(z_hi + 1.5, 3.5)
    back_z = float(rng.uniform(back_lo, back_lo + 5.0))
    walls = [Wall.back(back_z, _random_texture(rng, tkinds, tw, _ROOM_TEXTURE_SCALE_M))]
    x_left, x_right = -math.inf, math.inf
    if rng.random() < 0.5:
        x_left = -float(rng.uniform(1.2, 4.0))
        walls.append(Wall.side(x_left, _random_texture(rng, tkinds, tw, _ROOM_TEXTURE_SCALE_M)))
    if rng.random() < 0.5:
        x_right = float(rng.uniform(1.2, 4.0))
        walls.append(Wall.side(x_right, _random_texture(rng, tkinds, tw, _ROOM_TEXTURE_SCALE_M)))
    floor = Floor(_random_texture(rng, tkinds, tw, _ROOM_TEXTURE_SCALE_M))
    lighting = Lighting(direction=(float(rng.uniform(-0.6, 0.6)), 1.0, float(rng.uniform(-0.8, -0.1))),
                        ambient=float(rng.uniform(0.35, 0.55)))
    lighting = replace(lighting, diffuse=1.0 - lighting.ambient)

    n = int(rng.integers(n_lo, n_hi + 1))
    placed: list[ObstacleSpec] = []
    circles: list[tuple[float, float, float]] = []
    for _ in range(n):
        for _attempt in range(60):
            kind = str(rng.choice(kinds))
            z_near = float(rng.uniform(z_lo, z_hi))
            need_h = h - 0.85 * z_near * tan_v  # lowest top still seen at z_near
            tex = _random_texture(rng, tkinds, tw, _OBSTACLE_TEXTURE_SCALE_M)
            yaw = float(rng.uniform(-60, 60)) if rng.random() < 0.5 else 0.0
            if kind == "box":
                hb = max(0.12, need_h)
                o = Box(0.0, 0.0, (float(rng.uniform(0.15, 0.8)), float(rng.uniform(hb, hb + 0.6)),
                                   float(rng.uniform(0.15, 0.8))), yaw, tex)
            elif kind == "cylinder":
                hb = max(0.15, need_h)
                o = Cylinder(0.0, 0.0, float(rng.uniform(0.06, 0.35)), float(rng.uniform(hb, hb + 0.9)), tex)
            elif kind == "pole":
                hb = max(1.0, need_h)
                o = Pole(0.0, 0.0, float(rng.uniform(0.012, 0.035)), float(rng.uniform(hb, hb + 1.4)), tex)
            elif kind == "table":
                hb = max(0.45, need_h)
                o = Table(0.0, 0.0, (float(rng.uniform(0.5, 1.4)), float(rng.uniform(0.4, 0.9))),
                          float(rng.uniform(hb, hb + 0.35)), float(rng.uniform(0.025, 0.06)),
                          float(rng.uniform(0.03, 0.07)), yaw, tex,
                          _random_texture(rng, tkinds, tw, _OBSTACLE_TEXTURE_SCALE_M) if rng.random() < 0.5 else None)
            else:  # shelf
                th = float(rng.uniform(0.03, 0.25))
                e_lo = max(0.15, h - 0.85 * z_near * tan_v - th + 0.02)
                e_hi = min(1.5, h + 0.85 * z_near * tan_v - 0.02)
                if e_lo > e_hi:
                    continue
                o = Shelf(0.0, 0.0, (float(rng.uniform(0.4, 1.2)), th, float(rng.uniform(0.2, 0.5))),
                          float(rng.uniform(e_lo, e_hi)), yaw, tex)
            lo, hi = _world_bounds(o, floor_y)
            xmax = max(0.0, z_near * tan_h - half_b) * 0.9
            x_c = float(rng.uniform(-xmax, xmax))
            o = replace(o, x_m=x_c, z_m=z_near - float(lo[2]))
            lo, hi = _world_bounds(o, floor_y)
            if hi[2] > back_z - 0.1 or lo[0] < x_left + 0.05 or hi[0] > x_right - 0.05:
                continue
            r = o.footprint_radius_m
            if any(math.hypot(o.x_m - cx, o.z_m - cz) < r + cr + 0.05 for cx, cz, cr in circles):
                continue
            placed.append(o)
            circles.append((o.x_m, o.z_m, r))
            break
    return Scene(floor=floor, walls=tuple(walls), obstacles=tuple(placed), lighting=lighting)


def box_scene(rig: StereoRig, *, box_z_m: float, box_size_m=(0.4, 0.4, 0.4), box_x_m: float = 0.0,
              wall_z_m: float = 4.0, texture: Texture | None = None, wall_texture: Texture | None = None,
              floor_texture: Texture | None = None) -> Scene:
    """A box on a textured floor in front of a textured back wall.

    Parameters
    ----------
    rig : StereoRig
        Only checked (the floor is placed by the rig's mount height at render time).
    box_z_m : float
        Rig-frame ``z`` of the box's front face (its nearest forward distance, rig at origin).
    box_size_m : (3,) float
        Width, height, depth.
    box_x_m : float
        ``x`` of the box's centre.
    wall_z_m : float
        ``z`` of the back wall; must lie behind the box.
    texture, wall_texture, floor_texture : Texture, optional
        Defaults: seeded noise of different scales and colours.

    Returns
    -------
    Scene
    """
    if not isinstance(rig, StereoRig):
        raise ValueError(f"rig must be a StereoRig, got {type(rig).__name__}")
    z = _positive("box_z_m", box_z_m)
    size = _vec("box_size_m", box_size_m)
    for x in size:
        _positive("box_size_m", x)
    wall_z = _finite("wall_z_m", wall_z_m)
    if wall_z <= z + size[2]:
        raise ValueError(f"wall_z_m ({wall_z}) must lie behind the box, beyond box_z_m + depth = {z + size[2]}")
    texture = texture or Texture(kind="noise", scale_m=0.5, color_bgr=(0.3, 0.5, 0.75), seed=101)
    wall_texture = wall_texture or Texture(kind="noise", scale_m=5.0, color_bgr=(0.7, 0.65, 0.6), seed=102)
    floor_texture = floor_texture or Texture(kind="noise", scale_m=5.0, color_bgr=(0.45, 0.5, 0.5), seed=103)
    box = Box(_finite("box_x_m", box_x_m), z + size[2] / 2, size, 0.0, texture)
    return Scene(floor=Floor(floor_texture), walls=(Wall.back(wall_z, wall_texture),), obstacles=(box,),
                 name=f"box at z={z:g} m")


# ---------------------------------------------------------------------- files
def _json_safe(x):
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return _json_safe(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    return x


def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise ValueError(f"cannot encode an image of shape {img.shape} and dtype {img.dtype} as PNG")
    return buf.tobytes()


def _ndisp(vmax: float) -> int:
    """Disparity levels covering ``[0, vmax]`` with a margin, a multiple of 16."""
    return int(16 * math.ceil((math.ceil(vmax) + 8) / 16))


def write_scene(dirpath: str | os.PathLike, pair: RenderedPair, *, name: str | None = None) -> Path:
    """Write a rendered pair as a Middlebury-style folder (all files written atomically).

    Files: ``im0.png``, ``im1.png`` (BGR), ``calib.txt`` (``rig.to_middlebury()`` with
    ``ndisp`` covering the ground truth plus a margin and ``vmin``/``vmax`` its true range),
    ``disp0GT.pfm`` (float32, ``inf`` where unknown), ``mask0nocc.png`` (255 visible in
    both views, 128 occluded, 0 no surface), ``depth0GT.pfm`` (rig-frame ``z``, m, ``inf``
    where none), ``labels0.png`` (uint16 labels) and ``scene.json``.

    Parameters
    ----------
    dirpath : path
        Folder, created if needed.
    pair : RenderedPair
    name : str, optional
        Stored in ``scene.json`` (default: the folder's name).

    Returns
    -------
    pathlib.Path
        The folder.
    """
    if not isinstance(pair, RenderedPair):
        raise ValueError(f"pair must be a RenderedPair, got {type(pair).__name__}")
    d = Path(dirpath)
    d.mkdir(parents=True, exist_ok=True)
    name = d.name if name is None else str(name)
    rig = pair.rig
    valid = pair.valid
    if valid.any():
        vmin, vmax = float(pair.disparity_px[valid].min()), float(pair.disparity_px[valid].max())
        ndisp = _ndisp(max(vmax, 0.0))
        tail = f"ndisp={ndisp}\nvmin={vmin:.9g}\nvmax={vmax:.9g}\n"
    else:
        vmin = vmax = None
        ndisp = 16
        tail = f"ndisp={ndisp}\n"
    calib = replace(rig, disparity_range_px=None).to_middlebury() + tail
    if int(pair.label.max(initial=0)) > 65535:
        raise ValueError("too many obstacles for a uint16 label image")

    atomic_write_bytes(d / "im0.png", _png(pair.left))
    atomic_write_bytes(d / "im1.png", _png(pair.right))
    atomic_write_text(d / "calib.txt", calib)
    write_pfm(d / "disp0GT.pfm", pair.disparity_px.astype(np.float32))
    write_pfm(d / "depth0GT.pfm", pair.depth_m.astype(np.float32))
    atomic_write_bytes(d / "mask0nocc.png", _png(pair.mask_nocc))
    atomic_write_bytes(d / "labels0.png", _png(pair.label.astype(np.uint16)))

    T = pair.T_world_rig
    R_rw = T[:3, :3].T
    n_rig = R_rw @ np.array([0.0, 1.0, 0.0])  # floor normal (up) in the rig frame
    floor_y = pair.floor_y_m
    # floor: n_world . p_world = floor_y  ->  n_rig . p_rig + (t_y - floor_y) = 0
    meta = {
        "format": SCENE_FORMAT, "version": SCENE_FORMAT_VERSION, "name": name,
        "seed": pair.seed, "preset": pair.preset, "supersample": pair.supersample,
        "image_size": [rig.width, rig.height],
        "mount_height_m": pair.mount_height_m,
        "rig_mount_height_m": rig.mount_height_m,
        "floor_y_world_m": floor_y,
        "floor_plane_rig": {"normal": n_rig.tolist(), "offset_m": float(T[1, 3] - floor_y)},
        "T_world_rig": T.tolist(),
        "rig": rig.to_dict(),
        "disparity_min_px": vmin, "disparity_max_px": vmax, "ndisp": ndisp,
        "labels": {"0": "nothing", "1": "floor", "2": "wall", "3+k": "obstacle k"},
        "n_valid_pixels": int(valid.sum()), "n_occluded_pixels": int((valid & pair.occluded).sum()),
        "obstacles": [o.to_dict() for o in pair.obstacles],
        "lighting": asdict(pair.lighting),
        "effects_left": asdict(pair.effects_left), "effects_right": asdict(pair.effects_right),
        "scene": pair.scene.to_dict(),
    }
    atomic_write_text(d / "scene.json", json.dumps(_json_safe(meta), indent=1, allow_nan=False) + "\n")
    return d


class SceneExtras(NamedTuple):
    """What :func:`read_scene_extras` returns."""

    meta: dict
    """The content of ``scene.json``."""
    label: np.ndarray
    """(H, W) int32 labels."""
    depth_m: np.ndarray
    """(H, W) float32 depth, ``inf`` where none."""


def read_scene_extras(dirpath: str | os.PathLike) -> SceneExtras:
    """Read ``scene.json``, ``labels0.png`` and ``depth0GT.pfm`` of a folder written by :func:`write_scene`."""
    d = Path(dirpath)
    try:
        meta = json.loads((d / "scene.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{d}: cannot read scene.json: {exc}") from None
    if meta.get("format") != SCENE_FORMAT:
        raise ValueError(f"{d}/scene.json: format must be {SCENE_FORMAT!r}")
    lab = cv2.imread(str(d / "labels0.png"), cv2.IMREAD_UNCHANGED)
    if lab is None:
        raise ValueError(f"{d}: cannot read labels0.png")
    return SceneExtras(meta=meta, label=lab.astype(np.int32), depth_m=read_pfm(d / "depth0GT.pfm"))


# ---------------------------------------------------------------------- command
def scene_seed(seed: int, index: int) -> int:
    """Seed of scene ``index`` of a run seeded ``seed`` (independent of how the work is split)."""
    ss = np.random.SeedSequence([_int("seed", seed, lo=0), _int("index", index, lo=0)])
    return int(ss.generate_state(1, dtype=np.uint32)[0])


def _render_one(outdir: str, index: int, seed: int, preset: str, rig: StereoRig) -> tuple[str, int, float]:
    t0 = time.perf_counter()
    s = scene_seed(seed, index)
    rng = np.random.default_rng(s)
    scene = random_scene(rng, rig)
    scene = replace(scene, name=f"scene_{index:04d}")
    el, er = preset_effects(preset, rng=rng)
    pair = render_pair(scene, rig, effects_left=el, effects_right=er, preset=preset, seed=s)
    name = f"scene_{index:04d}"
    write_scene(Path(outdir) / name, pair, name=name)
    return name, len(scene.obstacles), time.perf_counter() - t0


def command_render(outdir: str, *, n: int = 60, seed: int = 1, preset: str = "day", rig_path: str | None = None,
                   progress: bool = True, workers: int = 1) -> int:
    """Write ``n`` random scenes as ``OUTDIR/scene_0000/`` ... (see :func:`write_scene`).

    Parameters
    ----------
    outdir : str
    n : int
        Number of scenes (>= 1).
    seed : int
        Run seed (>= 0); scene ``i`` uses ``scene_seed(seed, i)``.
    preset : {"day", "night"}
    rig_path : str, optional
        Rig file (quorumstereo TOML or Middlebury ``calib.txt``); must give a mount
        height. Default: ``StereoRig.seed()``.
    progress : bool
        One line per scene on stderr.
    workers : int
        Processes (1 = in this process). Results do not depend on it.

    Returns
    -------
    int
        0.
    """
    n = _int("n", n, lo=1)
    seed = _int("seed", seed, lo=0)
    _choice("preset", preset, PRESETS)
    workers = _int("workers", workers, lo=1)
    rig = StereoRig.seed() if rig_path is None else StereoRig.from_file(rig_path)
    if rig.mount_height_m is None:
        raise ValueError(f"{rig_path}: the rig gives no mount height (needed to place the floor); "
                         "use a quorumstereo rig file with mount_height_m")
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    names = []

    def report(i, res):
        names.append(res[0])
        if progress:
            print(f"[{i + 1}/{n}] {res[0]}: {res[1]} obstacles, {res[2]:.2f} s", file=sys.stderr, flush=True)

    if workers == 1:
        for i in range(n):
            report(i, _render_one(str(out), i, seed, preset, rig))
    else:
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(max_workers=workers) as ex:
            futs = [ex.submit(_render_one, str(out), i, seed, preset, rig) for i in range(n)]
            for i, f in enumerate(futs):
                report(i, f.result())
    manifest = {"format": "quorumstereo-synth-set", "version": 1, "n": n, "seed": seed, "preset": preset,
                "rig": rig.to_dict(), "scenes": sorted(names)}
    atomic_write_text(out / "render.json", json.dumps(_json_safe(manifest), indent=1, allow_nan=False) + "\n")
    if progress:
        print(f"wrote {n} scenes to {out} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return 0
