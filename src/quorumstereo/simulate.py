"""Closed-loop simulation: a differential-drive robot driven through rendered rooms.

At each step (``dt = 1/15 s``) the stereo pair is rendered (:mod:`quorumstereo.synth`) from the
robot's true pose, the obstacles are located (the bacterial colony; for comparison OpenCV
StereoBM, or the rendered exact depth: what the policy does with perfect perception), the motion
policy (:mod:`quorumstereo.policy`) gives a command, and the robot moves by unicycle kinematics
with a little odometry noise; moving obstacles move. The run ends at the goal or after
``max_steps``.

Frames, stated once: the **world** frame has the rig frame's axes (``x`` right, ``y`` up,
``z`` forward at the start); the robot moves in the world's ``x-z`` plane, its **yaw** ``psi``
is its heading, positive to the left (counter-clockwise seen from above), so its forward
direction is ``(x, z) = (-sin psi, cos psi)``. The rig sits at the robot's centre, at its mount
height: ``T_world_rig = [[R_y(-psi), (x, 0, z)], [0, 1]]`` (:func:`robot_pose_matrix`) with
the floor at ``y = -mount_height_m``. Mind the sign: ``R_y`` is the matrix of
:class:`quorumstereo.synth.Box`'s ``yaw_deg`` and of :func:`quorumstereo.worldmap.pose_matrix`,
whose yaw turns to the right for positive angles; the simulator's heading ``psi`` is that yaw
negated.

Geometry of collisions is exact in 2D: the robot's footprint (a circle of diameter
``robot_width_m``, or a rectangle) against the footprint of every obstacle part whose height
overlaps the robot's (box parts with their yaw, cylinders, table legs and low table tops,
shelves below the robot's height) and against the walls (half-planes). The robot's belief of its
own pose (odometry: integrated commands) drifts from the truth; the renderer uses the truth, the
map and the goal bearing the belief.

Moving obstacles go back and forth on a straight segment across the room and, like polite
pedestrians, wait rather than come nearer the robot than ``mover_yield_m`` (0.4 m), nor step into
the strip it is about to drive through (``mover_ahead_s`` of its speed ahead, at least 0.5 m):
every contact is the robot's doing (the cameras look forward and cannot see what comes from the
side, nor, in stereo, what steps in just in front of the robot: the two views overlap only
+-0.12 m about the axis at 0.45 m).

Speed: rendering an 800x600 pair (:func:`quorumstereo.synth.render_images`) takes about 0.1 s on
one core, so the loop with rendering cannot run in real time; the result reports the frames per
second of the whole loop and, separately, of the perception and policy alone (images in,
command out), the part a robot runs. OpenCV runs on one thread meanwhile (one core).
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from . import synth
from .config import LocatorConfig
from .obstacles import group_obstacles
from .policy import Command, MotionPolicy, PolicyConfig, _rig_yaw, _wrap
from .result import LocateResult
from .rig import StereoRig, atomic_write_text

__all__ = ["Shape", "Mover", "Room", "RoomResult", "StereoBMDetector", "GroundTruthDetector", "ObstacleMemory",
           "make_room", "simulate_room", "simulate_rooms", "summarize", "command_simulate", "robot_footprint",
           "obstacle_shapes", "wall_shapes", "clearance", "min_clearance", "robot_pose_matrix",
           "room_is_solvable", "room_seed", "ENGINES", "DT_S"]

#: Obstacle detectors of the loop.
#: ``truth`` is :class:`GroundTruthDetector` (exact depth: what the policy does with perfect perception).
ENGINES = ("bacteria", "scan", "stereobm", "truth")
#: Control period: 15 frames per second.
DT_S = 1.0 / 15.0
_NS = 1_000_000_000


# ============================================================================ 2D geometry
@dataclass(frozen=True)
class Shape:
    """A footprint in the floor plane ``(x, z)`` (world frame, metres).

    ``kind`` is ``"circle"`` (``centre``, ``radius``), ``"polygon"`` (convex, ``vertices``
    ``(K, 2)``) or ``"halfplane"`` (the side of the line through ``centre`` that the unit
    ``normal`` points away from is solid: points ``p`` with ``(p - centre) . normal < 0``).
    ``label`` says what it is (``"obstacle 3"``, ``"wall 0"``).
    """

    kind: str
    centre: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0
    vertices: tuple[tuple[float, float], ...] = ()
    normal: tuple[float, float] = (0.0, 1.0)
    label: str = ""
    obstacle: int = -1

    def verts(self) -> np.ndarray:
        return np.asarray(self.vertices, dtype=np.float64).reshape(-1, 2)


def _rect(cx: float, cz: float, hx: float, hz: float, yaw_deg: float, **kw) -> Shape:
    """A rectangle with half-sizes ``hx, hz`` along its own axes, turned as synth's ``yaw_deg``."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    loc = np.array([[-hx, -hz], [hx, -hz], [hx, hz], [-hx, hz]])
    x = c * loc[:, 0] + s * loc[:, 1] + cx
    z = -s * loc[:, 0] + c * loc[:, 1] + cz
    return Shape("polygon", (cx, cz), vertices=tuple(map(tuple, np.c_[x, z])), **kw)


def robot_footprint(x: float, z: float, yaw: float, *, width_m: float, length_m: float | None = None,
                    shape: str = "circle") -> Shape:
    """The robot's footprint at pose ``(x, z, yaw)`` (yaw positive left).

    ``shape="circle"``: diameter ``width_m``; ``"rectangle"``: ``width_m`` across, ``length_m``
    (default ``width_m``) along the heading, centred on the pose.
    """
    if shape == "circle":
        return Shape("circle", (float(x), float(z)), radius=0.5 * float(width_m), label="robot")
    if shape == "rectangle":
        length = width_m if length_m is None else length_m
        return _rect(float(x), float(z), 0.5 * width_m, 0.5 * length, -math.degrees(yaw), label="robot")
    raise ValueError(f"shape must be one of circle, rectangle; got {shape!r}")


def _seg_nearest(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The point of the segment ``a``-``b`` nearest ``p``."""
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-300), 0.0, 1.0))
    return a + t * ab


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(p - _seg_nearest(p, a, b)))


def _point_polygon(p: np.ndarray, v: np.ndarray) -> float:
    """Signed distance from a point to a convex polygon (negative inside)."""
    n = v.shape[0]
    d = min(_seg_dist(p, v[i], v[(i + 1) % n]) for i in range(n))
    # inside test: same side of every edge
    e = np.roll(v, -1, axis=0) - v
    w = p - v
    cross = e[:, 0] * w[:, 1] - e[:, 1] * w[:, 0]
    inside = bool(np.all(cross >= 0) or np.all(cross <= 0))
    return -d if inside else d


def _sat_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    for poly in (a, b):
        e = np.roll(poly, -1, axis=0) - poly
        normals = np.c_[-e[:, 1], e[:, 0]]
        for nrm in normals:
            pa, pb = a @ nrm, b @ nrm
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def clearance(a: Shape, b: Shape) -> float:
    """Signed gap between two footprints, metres: positive apart, 0 touching, negative overlapping.

    Exact for circles, convex polygons and half-planes (the depth of an overlap between two
    polygons is reported as 0).
    """
    if a.kind == "halfplane" and b.kind == "halfplane":
        raise ValueError("clearance between two half-planes is not defined")
    if a.kind == "halfplane":
        a, b = b, a
    if b.kind == "halfplane":
        c, nrm = np.asarray(b.centre), np.asarray(b.normal)
        if a.kind == "circle":
            return float((np.asarray(a.centre) - c) @ nrm) - a.radius
        return float(((a.verts() - c) @ nrm).min())
    if a.kind == "circle" and b.kind == "circle":
        return float(np.hypot(a.centre[0] - b.centre[0], a.centre[1] - b.centre[1])) - a.radius - b.radius
    if a.kind == "polygon" and b.kind == "circle":
        a, b = b, a
    if a.kind == "circle":
        return _point_polygon(np.asarray(a.centre, float), b.verts()) - a.radius
    va, vb = a.verts(), b.verts()
    if _sat_overlap(va, vb):
        return 0.0 if _touching_only(va, vb) else -1e-9 - _overlap_depth(va, vb)
    d = math.inf
    for p in va:
        d = min(d, _point_polygon(p, vb))
    for p in vb:
        d = min(d, _point_polygon(p, va))
    return float(d)


def _touching_only(a: np.ndarray, b: np.ndarray) -> bool:
    for poly in (a, b):
        e = np.roll(poly, -1, axis=0) - poly
        for nrm in np.c_[-e[:, 1], e[:, 0]]:
            pa, pb = a @ nrm, b @ nrm
            if abs(pa.max() - pb.min()) < 1e-12 or abs(pb.max() - pa.min()) < 1e-12:
                return True
    return False


def _overlap_depth(a: np.ndarray, b: np.ndarray) -> float:
    depth = math.inf
    for poly in (a, b):
        e = np.roll(poly, -1, axis=0) - poly
        for nrm in np.c_[-e[:, 1], e[:, 0]]:
            nrm = nrm / max(np.linalg.norm(nrm), 1e-300)
            pa, pb = a @ nrm, b @ nrm
            depth = min(depth, min(pa.max() - pb.min(), pb.max() - pa.min()))
    return float(max(depth, 0.0))


def min_clearance(robot: Shape, shapes: Sequence[Shape]) -> tuple[float, str]:
    """Smallest :func:`clearance` from the robot to any of ``shapes``, and that shape's label."""
    best, lab = math.inf, ""
    for s in shapes:
        d = clearance(robot, s)
        if d < best:
            best, lab = d, s.label
    return best, lab


def nearest_point(shape: Shape, p) -> np.ndarray:
    """The point of ``shape``'s boundary nearest the point ``p`` ``(x, z)`` (world frame, m)."""
    p = np.asarray(p, dtype=np.float64)
    if shape.kind == "circle":
        c = np.asarray(shape.centre, float)
        d = p - c
        n = float(np.hypot(*d))
        return c + shape.radius * (d / n if n > 1e-12 else np.array([0.0, 1.0]))
    if shape.kind == "halfplane":
        c, nrm = np.asarray(shape.centre, float), np.asarray(shape.normal, float)
        return p - float((p - c) @ nrm) * nrm
    v = shape.verts()
    edges = [_seg_nearest(p, v[i], v[(i + 1) % v.shape[0]]) for i in range(v.shape[0])]
    return min(edges, key=lambda q: float(np.hypot(*(p - q))))


def contact_record(step: int, robot: Shape, shapes: Sequence[Shape], clearance_m: float, label: str, *,
                   T_true: np.ndarray, T_belief: np.ndarray, map_xz_in_rig: np.ndarray,
                   frame_xz_in_rig: np.ndarray, command) -> dict:
    """What the robot knew when it touched an obstacle (a row of ``RoomResult.contacts``).

    ``touched_in_rig_m``: the touched shape's point nearest the robot's centre, in the rig frame
    of the TRUE pose (``(x, z)``: right, forward); ``bearing_deg`` its bearing (positive left).
    ``map_gap_m``: from that point to the nearest point of the robot's map, the map taken in
    the rig frame of the BELIEVED pose (where the policy thought the map lay around it);
    ``frame_gap_m`` the same for the frame's own located points; ``None`` when there are none.
    A gap of a few centimetres says the map held the touched part; a large one that it did not
    (never located, or forgotten), whatever the odometry's drift (``odometry_drift_m``,
    ``heading_drift_deg``: belief minus truth) did to it.
    """
    c = np.asarray(robot.centre, float)
    touched_w = min((nearest_point(s, c) for s in shapes if s.label == label),
                    key=lambda q: float(np.hypot(*(q - c))))
    T = np.asarray(T_true, float)
    touched = ObstacleMemory._to_rig(touched_w[None, :], T)[0]

    def gap(xz):
        xz = np.asarray(xz, float).reshape(-1, 2)
        return float(np.hypot(xz[:, 0] - touched[0], xz[:, 1] - touched[1]).min()) if xz.shape[0] else None

    Tb = np.asarray(T_belief, float)
    yaw_t, yaw_b = _rig_yaw(T), _rig_yaw(Tb)
    return {"step": int(step), "with": label, "clearance_m": float(clearance_m),
            "touched_in_rig_m": [float(touched[0]), float(touched[1])],
            "bearing_deg": float(math.degrees(math.atan2(-touched[0], touched[1]))),
            "map_gap_m": gap(map_xz_in_rig), "frame_gap_m": gap(frame_xz_in_rig),
            "odometry_drift_m": float(np.hypot(Tb[0, 3] - T[0, 3], Tb[2, 3] - T[2, 3])),
            "heading_drift_deg": float(math.degrees(_wrap(yaw_b - yaw_t))),
            "linear_mps": float(command.linear_mps), "angular_rps": float(command.angular_rps),
            "reason": command.reason.kind}


def obstacle_shapes(obstacle, index: int, *, floor_y_m: float, height_m: float) -> list[Shape]:
    """Footprints of the parts of one synth obstacle that reach into ``[floor, floor + height_m]``.

    Uses the obstacle's own part geometry (the renderer's): box parts with their yaw (boxes,
    table tops and legs, shelves), cylinders and poles.
    """
    out = []
    for p in obstacle._parts(floor_y_m):
        if isinstance(p, synth._BoxPart):
            y0, y1 = p.c[1] - p.h[1], p.c[1] + p.h[1]
        else:
            y0, y1 = p.y0, p.y1
        if y1 < floor_y_m or y0 > floor_y_m + height_m:
            continue
        lab = f"obstacle {index} ({obstacle.kind})"
        if isinstance(p, synth._BoxPart):
            yaw = math.degrees(math.atan2(p.sin, p.cos))
            out.append(_rect(float(p.c[0]), float(p.c[2]), float(p.h[0]), float(p.h[2]), yaw, label=lab,
                             obstacle=index))
        else:
            out.append(Shape("circle", (p.cx, p.cz), radius=p.r, label=lab, obstacle=index))
    return out


def wall_shapes(scene: "synth.Scene") -> list[Shape]:
    """Half-planes of the scene's vertical walls (the solid side is behind each wall's face)."""
    out = []
    for k, w in enumerate(scene.walls):
        nx, ny, nz = w.normal
        h = math.hypot(nx, nz)
        if h < 1e-9:
            continue
        out.append(Shape("halfplane", (w.point_m[0], w.point_m[2]), normal=(nx / h, nz / h), label=f"wall {k}"))
    return out


def robot_pose_matrix(x: float, z: float, heading: float) -> np.ndarray:
    """``T_world_rig`` of the robot at ``(x, z)`` with ``heading`` positive to the LEFT (rad).

    The simulator's heading turns counter-clockwise seen from above, like the policy's angular
    velocity; :func:`quorumstereo.worldmap.pose_matrix` takes the yaw about ``+y`` (positive to
    the right), so this is ``worldmap.pose_matrix(x, z, -heading)``.
    """
    c, s = math.cos(heading), math.sin(heading)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]]
    T[0, 3], T[2, 3] = x, z
    return T


# ============================================================================ rooms
@dataclass(frozen=True)
class Mover:
    """An obstacle of the scene that goes back and forth between ``a_xz`` and ``b_xz``."""

    obstacle: int
    a_xz: tuple[float, float]
    b_xz: tuple[float, float]
    speed_mps: float
    phase_m: float = 0.0

    @property
    def length_m(self) -> float:
        return math.hypot(self.b_xz[0] - self.a_xz[0], self.b_xz[1] - self.a_xz[1])

    def position(self, progress_m: float) -> tuple[float, float]:
        L = max(self.length_m, 1e-9)
        s = progress_m % (2 * L)
        f = s / L if s <= L else 2.0 - s / L
        return (self.a_xz[0] + f * (self.b_xz[0] - self.a_xz[0]), self.a_xz[1] + f * (self.b_xz[1] - self.a_xz[1]))


@dataclass(frozen=True)
class Room:
    """A room to drive through: the scene at time 0, start pose, goal, moving obstacles."""

    index: int
    seed: int
    scene: "synth.Scene"
    start: tuple[float, float, float]
    goal_xz: tuple[float, float]
    movers: tuple[Mover, ...]
    bounds: tuple[float, float, float, float]  # x_lo, x_hi, z_lo, z_hi (walls)
    effects: tuple = ()

    @property
    def n_static(self) -> int:
        return len(self.scene.obstacles) - len(self.movers)

    def scene_at(self, progress: Sequence[float]) -> "synth.Scene":
        """The scene with each mover at its progress along its segment."""
        if not self.movers:
            return self.scene
        obs = list(self.scene.obstacles)
        for m, pr in zip(self.movers, progress):
            x, z = m.position(pr)
            obs[m.obstacle] = replace(obs[m.obstacle], x_m=float(x), z_m=float(z))
        return replace(self.scene, obstacles=tuple(obs))


def _shapes_of(scene, *, floor_y: float, height: float, skip=()) -> list[Shape]:
    out = []
    for k, o in enumerate(scene.obstacles):
        if k in skip:
            continue
        out.extend(obstacle_shapes(o, k, floor_y_m=floor_y, height_m=height))
    return out


def _clearance_grid(shapes: Sequence[Shape], bounds, cell: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance from each cell centre of a grid of ``cell`` over the room inside ``bounds``
    (walls) to the nearest wall or footprint (negative inside one, as :func:`_point_polygon`),
    and the cells' centres along ``x`` and ``z``: a disc of radius ``r`` fits where it is ``>= r``."""
    x_lo, x_hi, z_lo, z_hi = bounds
    xs = np.arange(x_lo + cell / 2, x_hi, cell)
    zs = np.arange(z_lo + cell / 2, z_hi, cell)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    c = np.minimum(np.minimum(X - x_lo, x_hi - X), np.minimum(Z - z_lo, z_hi - Z))
    for s in shapes:
        if s.kind == "circle":
            c = np.minimum(c, np.hypot(X - s.centre[0], Z - s.centre[1]) - s.radius)
            continue
        v = s.verts()
        d = np.full(X.shape, np.inf)
        inside_pos = np.ones(X.shape, bool)
        inside_neg = np.ones(X.shape, bool)
        for i in range(v.shape[0]):  # as _point_polygon, for every cell at once
            a, e = v[i], v[(i + 1) % v.shape[0]] - v[i]
            wx, wz = X - a[0], Z - a[1]
            t = np.clip((wx * e[0] + wz * e[1]) / max(float(e @ e), 1e-18), 0.0, 1.0)
            d = np.minimum(d, np.hypot(wx - t * e[0], wz - t * e[1]))
            cross = e[0] * wz - e[1] * wx
            inside_pos &= cross >= 0
            inside_neg &= cross <= 0
        c = np.minimum(c, np.where(inside_pos | inside_neg, -d, d))
    return c, xs, zs


def _free_grid(shapes, bounds, start_xz, goal_xz, cell_m):
    """:func:`_clearance_grid` and the cells of the start and the goal."""
    c, xs, zs = _clearance_grid(shapes, bounds, cell_m)

    def cell_of(p):
        return (int(np.clip(np.searchsorted(xs, p[0]), 0, xs.size - 1)),
                int(np.clip(np.searchsorted(zs, p[1]), 0, zs.size - 1)))

    return c, cell_of(start_xz), cell_of(goal_xz)


def _fits_through(c: np.ndarray, s, g, radius: float) -> bool:
    """Whether cells ``s`` and ``g`` are joined by 4-connected cells of clearance ``>= radius``."""
    import cv2

    if c[s] < radius or c[g] < radius:
        return False
    _, lab = cv2.connectedComponents((c >= radius).astype(np.uint8), connectivity=4)
    return bool(lab[s] == lab[g])


def room_is_solvable(shapes: Sequence[Shape], bounds, start_xz, goal_xz, *, gap_m: float,
                     cell_m: float = 0.05) -> bool:
    """Whether a disc of diameter ``gap_m`` can go from start to goal between the footprints.

    On a grid of ``cell_m`` over the room inside ``bounds`` (walls): the start's and the goal's
    cells are joined by 4-connected cells at least ``gap_m / 2`` from every footprint and wall.
    """
    c, s, g = _free_grid(shapes, bounds, start_xz, goal_xz, cell_m)
    return _fits_through(c, s, g, 0.5 * gap_m)


def widest_free_path_m(shapes: Sequence[Shape], bounds, start_xz, goal_xz, *, cell_m: float = 0.05) -> float:
    """Diameter of the widest disc that can go from start to goal between the footprints: how
    tight a room is for a robot.

    Exact on :func:`room_is_solvable`'s grid: a disc of this diameter gets through, and any
    wider one does not (the bottleneck of the cells' clearance along the best 4-connected path,
    found by bisection over the clearance values). 0 if the start or the goal is blocked.
    """
    c, s, g = _free_grid(shapes, bounds, start_xz, goal_xz, cell_m)
    values = np.unique(c[c <= min(c[s], c[g])])
    values = values[values >= 0]
    if values.size == 0 or not _fits_through(c, s, g, values[0]):
        return 0.0
    lo, hi = 0, values.size - 1  # it fits at values[lo]; the answer lies in values[lo:hi + 1]
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if _fits_through(c, s, g, values[mid]):
            lo = mid
        else:
            hi = mid - 1
    return float(2.0 * values[lo])


#: Textures of the rooms: aperiodic noise only. The renderer's photographs are tiles that repeat,
#: and a repeat inside the disparity range is a second, equally good match: a ghost obstacle at a
#: third of the distance, for StereoBM and the colony alike.
_ROOM_TEXTURES = {"noise": 1.0}
#: Texture tile sizes (m) of walls and obstacles. The renderer's textures have a fixed number of
#: texels per tile, so large tiles are blurred when seen from near (a real wall is not); small
#: tiles keep detail at 0.3 m (noise textures do not repeat, whatever the tile).
_SURFACE_SCALE_M = (0.45, 0.8)


def make_room(seed: int, *, index: int = 0, n_static=(3, 8), n_moving=(0, 2), rig: StereoRig | None = None,
              robot_width_m: float = 0.40, safety_margin_m: float = 0.10, robot_height_m: float = 0.60,
              preset: str = "day", max_tries: int = 50) -> Room:
    """A random, solvable room (seeded: the same ``seed`` gives the same room).

    The robot starts at the origin facing ``+z``; the goal lies 4 to 6 m ahead, up to 1 m aside.
    Walls enclose a room 3 to 4.5 m wide. Static obstacles (boxes, some turned, cylinders, poles,
    tables high enough to pass under or too low to) stand at least 0.7 m from the start and the
    goal, and a free path at least ``robot_width_m + safety_margin_m`` wide joins them
    (checked on a grid; a room that fails is drawn again). Moving obstacles (boxes and
    cylinders) cross the room sideways at 0.15 to 0.35 m/s on a segment clear of the static
    ones. Textures are aperiodic noise (a surface without texture is invisible to any stereo
    matcher, and a repeating one shows ghosts); a thin part (a pole, a table's legs) has one
    texture tile round it, a wall or a box face tiles of 0.45 to 0.8 m.

    Parameters
    ----------
    seed : int
    index : int
        Kept in the room (reports).
    n_static, n_moving : int or (int, int)
        How many obstacles (inclusive ranges).
    rig : StereoRig, optional
        For the floor height (default the paper's rig, 0.5 m up).
    """
    rig = rig or StereoRig.seed()
    if rig.mount_height_m is None:
        raise ValueError("the rig needs a mount height (mount_height_m) to place the floor")
    rng = np.random.default_rng(int(seed))

    def rng_int(spec):
        if isinstance(spec, (int, np.integer)):
            return int(spec)
        lo, hi = (int(v) for v in spec)
        if lo > hi or lo < 0:
            raise ValueError(f"a count range must be (low, high) with 0 <= low <= high; got {spec!r}")
        return int(rng.integers(lo, hi + 1))

    floor_y = -rig.mount_height_m
    kinds, weights = list(_ROOM_TEXTURES), np.array(list(_ROOM_TEXTURES.values()))
    weights = weights / weights.sum()
    gap = robot_width_m + safety_margin_m
    for _try in range(max_tries):
        half_w = float(rng.uniform(1.5, 2.25))
        goal = (float(rng.uniform(-min(1.0, half_w - 0.6), min(1.0, half_w - 0.6))), float(rng.uniform(4.0, 6.0)))
        z_back = goal[1] + float(rng.uniform(1.0, 2.0))
        z_rear = -0.8
        bounds = (-half_w, half_w, z_rear, z_back)
        tex = [synth._random_texture(rng, kinds, weights, _SURFACE_SCALE_M) for _ in range(4)]
        tex.append(synth._random_texture(rng, kinds, weights, synth._ROOM_TEXTURE_SCALE_M))
        walls = (synth.Wall.side(-half_w, tex[0]), synth.Wall.side(half_w, tex[1]), synth.Wall.back(z_back, tex[2]),
                 synth.Wall(point_m=(0.0, 0.0, z_rear), normal=(0.0, 0.0, 1.0), texture=tex[3]))
        floor = synth.Floor(tex[4])
        lighting = synth.Lighting(direction=(float(rng.uniform(-0.6, 0.6)), 1.0, float(rng.uniform(-0.8, -0.1))),
                                  ambient=float(rng.uniform(0.35, 0.55)))
        lighting = replace(lighting, diffuse=1.0 - lighting.ambient)
        placed: list = []
        shapes: list[Shape] = []
        n_s = rng_int(n_static)
        for _ in range(n_s):
            for _attempt in range(40):
                o = _random_obstacle(rng, kinds, weights, robot_height_m)
                o = replace(o, x_m=float(rng.uniform(-half_w + 0.25, half_w - 0.25)),
                            z_m=float(rng.uniform(0.9, goal[1] - 0.3)))
                sh = obstacle_shapes(o, len(placed), floor_y_m=floor_y, height_m=10.0)
                if not _fits(sh, shapes, bounds, [(0.0, 0.0), goal], keep_away=0.7, spacing=0.05):
                    continue
                placed.append(o)
                shapes.extend(sh)
                break
        low = _shapes_of(synth.Scene(obstacles=tuple(placed), floor_y_m=floor_y), floor_y=floor_y,
                         height=robot_height_m)
        if not room_is_solvable(low, bounds, (0.0, 0.0), goal, gap_m=gap):
            continue
        movers = []
        for _ in range(rng_int(n_moving)):
            for _attempt in range(40):
                if rng.random() < 0.5:
                    o = synth.Box(0.0, 0.0, (float(rng.uniform(0.25, 0.5)), float(rng.uniform(0.6, 1.2)),
                                             float(rng.uniform(0.25, 0.5))), 0.0,
                                  synth._random_texture(rng, kinds, weights, _SURFACE_SCALE_M))
                else:
                    o = synth.Cylinder(0.0, 0.0, float(rng.uniform(0.12, 0.25)), float(rng.uniform(0.6, 1.4)),
                                       synth._random_texture(rng, kinds, weights, _SURFACE_SCALE_M))
                r = o.footprint_radius_m
                z = float(rng.uniform(1.6, goal[1] - 0.8))
                xa, xb = -half_w + r + 0.1, half_w - r - 0.1
                if xb - xa < 1.0:
                    continue
                # the swept strip must be clear of the static obstacles and other movers
                strip = _rect(0.5 * (xa + xb), z, (xb - xa) / 2 + r, r, 0.0)
                if any(clearance(strip, s) < 0.1 for s in shapes):
                    continue
                speed = float(rng.uniform(0.15, 0.35))
                k = len(placed)
                placed.append(replace(o, x_m=xa, z_m=z))
                shapes.append(strip)
                movers.append(Mover(k, (xa, z), (xb, z), speed, float(rng.uniform(0.0, 2 * (xb - xa)))))
                break
        scene = synth.Scene(floor=floor, walls=walls, obstacles=tuple(placed), lighting=lighting, floor_y_m=floor_y,
                            name=f"room {index}")
        el, er = synth.preset_effects(preset, rng=rng)
        return Room(index=index, seed=int(seed), scene=scene, start=(0.0, 0.0, 0.0), goal_xz=goal,
                    movers=tuple(movers), bounds=bounds, effects=(el, er))
    raise ValueError(f"no solvable room after {max_tries} tries (seed {seed}); ask for fewer obstacles")


def _random_obstacle(rng, kinds, weights, robot_height_m: float):
    tex = synth._random_texture(rng, kinds, weights, _SURFACE_SCALE_M)
    kind = str(rng.choice(["box", "box", "cylinder", "pole", "table"]))
    yaw = float(rng.uniform(-60, 60)) if rng.random() < 0.5 else 0.0
    if kind == "box":
        return synth.Box(0.0, 0.0, (float(rng.uniform(0.2, 0.7)), float(rng.uniform(0.3, 1.0)),
                                    float(rng.uniform(0.2, 0.7))), yaw, tex)
    if kind == "cylinder":
        return synth.Cylinder(0.0, 0.0, float(rng.uniform(0.08, 0.3)), float(rng.uniform(0.3, 1.2)), tex)
    if kind == "pole":
        r = float(rng.uniform(0.015, 0.04))
        return synth.Pole(0.0, 0.0, r, float(rng.uniform(1.2, 2.2)), _thin_texture(tex, 2 * math.pi * r))
    # tables: high enough to drive under (between the legs), or too low to
    high = rng.random() < 0.5
    h = float(rng.uniform(robot_height_m + 0.12, robot_height_m + 0.3)) if high else float(rng.uniform(0.4, 0.5))
    size = (float(rng.uniform(0.6, 1.2)), float(rng.uniform(0.45, 0.8)))
    top, leg = float(rng.uniform(0.03, 0.05)), float(rng.uniform(0.04, 0.07))
    return synth.Table(0.0, 0.0, size, h, top, leg, yaw, tex,
                       _thin_texture(synth._random_texture(rng, kinds, weights, _SURFACE_SCALE_M), 4 * leg))


def _thin_texture(tex, perimeter_m: float):
    """The texture of a thin part (a pole, a table's legs): one tile round it.

    With the tiles of walls and boxes (``_SURFACE_SCALE_M``, 10 to 50 times a pole's width),
    the coarse octaves of the noise span the whole visible width of a pole and the fine ones
    are faint: it rendered nearly plain, against the rooms' stated design (every surface
    textured; a plain pole is invisible to a matcher but for its two silhouette edges). Drawn
    from the same numbers, so the rest of the room is unchanged.
    """
    return replace(tex, scale_m=float(perimeter_m))


def _fits(new: Sequence[Shape], shapes: Sequence[Shape], bounds, keep_clear, *, keep_away: float,
          spacing: float) -> bool:
    x_lo, x_hi, z_lo, z_hi = bounds
    for s in new:
        v = s.verts() if s.kind == "polygon" else None
        if v is not None:
            lo, hi = v.min(axis=0), v.max(axis=0)
        else:
            lo = np.array(s.centre) - s.radius
            hi = np.array(s.centre) + s.radius
        if lo[0] < x_lo + 0.05 or hi[0] > x_hi - 0.05 or lo[1] < z_lo + 0.05 or hi[1] > z_hi - 0.05:
            return False
        for p in keep_clear:
            if clearance(Shape("circle", p, radius=0.0), s) < keep_away:
                return False
        for o in shapes:
            if clearance(s, o) < spacing:
                return False
    return True


# ============================================================================ detectors
class StereoBMDetector:
    """OpenCV StereoBM as the obstacle detector, for comparison with the colony.

    The disparity map (``num_disparities`` disparities, ``block_size`` block) is sampled on a
    grid of ``stride_px``; valid pixels are triangulated, kept inside the locator's search volume
    and grouped into obstacles by :func:`quorumstereo.obstacles.group_obstacles` with the
    configuration's floor tolerance, link radius and least points. With 256 disparities on the
    paper's rig (``fx b = 194 px m``), nothing nearer than 0.76 m is seen, and the left 263
    columns of the image hold no disparity.
    """

    def __init__(self, rig: StereoRig, config: LocatorConfig | None = None, *, num_disparities: int = 256,
                 block_size: int = 15, stride_px: int = 12):
        from .locator import search_volume

        self.rig = rig
        self.config = config or LocatorConfig()
        if num_disparities % 16 or num_disparities <= 0:
            raise ValueError(f"num_disparities must be a positive multiple of 16; got {num_disparities}")
        self.num_disparities = int(num_disparities)
        self.bm = cv2.StereoBM_create(numDisparities=self.num_disparities, blockSize=int(block_size))
        self.stride = int(stride_px)
        self.volume = search_volume(rig, self.config)
        vs, us = np.mgrid[0:rig.height:self.stride, 0:rig.width:self.stride]
        self._grid = (vs.ravel(), us.ravel())

    def locate(self, left: np.ndarray, right: np.ndarray) -> LocateResult:
        t0 = time.perf_counter()
        gl = left if left.ndim == 2 else cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
        gr = right if right.ndim == 2 else cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        disp16 = self.bm.compute(gl, gr)
        t1 = time.perf_counter()
        vs, us = self._grid
        d = disp16[vs, us].astype(np.float64) / 16.0
        ok = d > 0
        return _grid_result(self.rig, self.config, self.volume, np.c_[us[ok], vs[ok]].astype(np.float64), d[ok],
                            t0, t1, engine="stereobm", config={"num_disparities": self.num_disparities,
                                                               "stride_px": self.stride})


class GroundTruthDetector:
    """The rendered left view's exact depth as the obstacle detector: what the policy does
    with perfect perception.

    An upper bound for the loop, not a sensor: it separates what the motion policy misses
    from what perception misses. The depth of each frame is handed over by the simulator
    (:meth:`set_depth`, from :func:`quorumstereo.synth.render_pair`); it is sampled on the grid
    of :class:`StereoBMDetector` (``stride_px``), every pixel with a surface at its centre
    (whether the right camera sees it or not), triangulated, kept inside the locator's search
    volume and grouped the same way.
    """

    def __init__(self, rig: StereoRig, config: LocatorConfig | None = None, *, stride_px: int = 12):
        from .locator import search_volume

        self.rig = rig
        self.config = config or LocatorConfig()
        self.stride = int(stride_px)
        if self.stride <= 0:
            raise ValueError(f"stride_px must be positive; got {stride_px}")
        self.volume = search_volume(rig, self.config)
        vs, us = np.mgrid[0:rig.height:self.stride, 0:rig.width:self.stride]
        self._grid = (vs.ravel(), us.ravel())
        self._depth = None

    def set_depth(self, depth_m: np.ndarray) -> None:
        """The next frame's ``(H, W)`` depth of the left view (m, ``inf`` where nothing is hit)."""
        depth_m = np.asarray(depth_m, dtype=np.float64)
        if depth_m.shape != (self.rig.height, self.rig.width):
            raise ValueError(f"depth must be {self.rig.height}x{self.rig.width}; got {depth_m.shape}")
        self._depth = depth_m

    def locate(self, left: np.ndarray, right: np.ndarray) -> LocateResult:
        if self._depth is None:
            raise ValueError("GroundTruthDetector needs the frame's depth first (set_depth)")
        t0 = time.perf_counter()
        vs, us = self._grid
        z = self._depth[vs, us]
        ok = np.isfinite(z) & (z > 0)
        d = self.rig.focal_baseline / z[ok] - self.rig.doffs
        self._depth = None  # one depth, one frame
        return _grid_result(self.rig, self.config, self.volume, np.c_[us[ok], vs[ok]].astype(np.float64), d,
                            t0, time.perf_counter(), engine="truth", config={"stride_px": self.stride})


def _grid_result(rig: StereoRig, cfg: LocatorConfig, vol, uv: np.ndarray, d: np.ndarray, t0: float, t1: float, *,
                 engine: str, config: dict) -> LocateResult:
    """Points of a grid detector: triangulated, inside the search volume, grouped into obstacles."""
    pts = rig.triangulate(uv, d)
    inside = (pts[:, 2] >= vol.z_m[0]) & (pts[:, 2] <= vol.z_m[1])
    if vol.x_m is not None:
        inside &= (pts[:, 0] >= vol.x_m[0]) & (pts[:, 0] <= vol.x_m[1])
        inside &= (pts[:, 1] >= vol.y_m[0]) & (pts[:, 1] <= vol.y_m[1])
    pts, uv, d = pts[inside], uv[inside], d[inside]
    fit = np.ones(d.size)
    ids, obstacles, on_floor = group_obstacles(pts, uv, fit, mount_height_m=rig.mount_height_m,
                                               floor_tolerance_m=cfg.floor_tolerance_m,
                                               link_radius_m=cfg.link_radius_m, min_points=cfg.min_obstacle_points)
    t2 = time.perf_counter()
    return LocateResult(points=pts, uv=uv, disparity=d, fitness=fit, obstacle=ids, obstacles=obstacles, rig=rig,
                        volume=vol, config=config, timing_ms={"disparity": 1e3 * (t1 - t0), "obstacles": 1e3 * (t2 - t1),
                                                              "total": 1e3 * (t2 - t0)}, engine=engine,
                        stats={"points": int(pts.shape[0])}, on_floor=on_floor)


_KEY_MUL = 1 << 21  # cell keys: x * _KEY_MUL + z (cells of 5 cm: +-50 km)


class ObstacleMemory:
    """A short-lived map of obstacle points in the world's floor plane.

    Points are kept on a grid of ``cell_m`` (one per cell). A cell inside the cameras' view
    (``view`` = (half-angle rad, near m, far m[, half-baseline m]): seen by both cameras, the
    left one at ``x = -half-baseline``, the right one at ``+half-baseline``, within the half-angle
    and the range), not hidden behind a point seen now (one nearer by ``occlusion_m`` at the
    same bearing, within a degree or two), and looked at from within ``facing_deg`` of the
    direction it was seen from (a face seen from behind is not expected to be seen), that no
    new point has come within ``confirm_m`` of (counted in whole cells along each axis) while it
    was in view for ``view_timeout_s`` (the frames it was in view since it was last seen, each
    counting the time since the frame before) is dropped (what moved away is forgotten quickly).
    The time out of view does not count: a cell last seen 6 s ago, out of view since, is not
    dropped in the first frame it comes back into view, before the locator has had a frame to
    find it again (dev room 103 #19: the robot, turning at 1.5 rad/s, swept a mapped pole 1.5 m
    away into view; the pole was dropped at once, and driven into 7 s later). Elsewhere, a cell lives
    ``duration_s`` after it was last seen (what is beside, behind or hidden is remembered), and
    for as long as it lies within ``keep_near_m`` of the robot: the cameras cannot see what is
    beside the robot, so not seeing it again says nothing (evaluation rooms 4 and 20, followed in
    session 18: a robot that had worked for 20 s beside a cylinder forgot it, turned and drove into it).

    With ``pending_s`` > 0 a point enters the map only once it is confirmed: a point of a later
    frame, within ``pending_s``, comes within ``confirm_m`` of it, or it lands within
    ``confirm_m`` of a cell the map holds. Until then it is pending (not in :meth:`in_rig`). The
    frame's own points still reach the policy directly; what a single frame shows alone (a
    false match: a thin pole matched to an edge 600 px away, taken at 0.32 m) does not hold the
    robot up for ``duration_s``.
    """

    occlusion_m = 0.15
    facing_deg = 60.0

    def __init__(self, *, cell_m: float = 0.05, duration_s: float = 6.0, view_timeout_s: float = 1.0,
                 confirm_m: float = 0.12, pending_s: float = 0.0, keep_near_m: float = 0.0):
        self.cell = float(cell_m)
        self.duration = float(duration_s)
        self.keep_near = float(keep_near_m)
        self.view_timeout = float(view_timeout_s)
        self.confirm = float(confirm_m)
        self.pending = float(pending_s)
        self.xz = np.zeros((0, 2))
        self.t = np.zeros(0)
        self.seen_from = np.zeros((0, 2))  # unit direction (world x, z) from the robot, when last seen
        self.viewed = np.zeros(0)  # seconds in view (see the class) since last seen
        self._t_prev = None  # the time of the last add
        self._pend_xz = np.zeros((0, 2))
        self._pend_t = np.zeros(0)

    def _near(self, keys: np.ndarray, of: np.ndarray) -> np.ndarray:
        """Which ``keys`` have a cell of ``of`` within ``confirm_m`` (in whole cells along each axis)."""
        if keys.size == 0 or of.size == 0:
            return np.zeros(keys.size, bool)
        r = max(0, int(math.ceil(self.confirm / self.cell)))
        off = (np.arange(-r, r + 1)[:, None] * _KEY_MUL + np.arange(-r, r + 1)[None, :]).ravel()
        return np.isin(keys[:, None] + off[None, :], of).any(axis=1)

    def _confirmed(self, xz: np.ndarray, t_s: float) -> np.ndarray:
        """The new points that enter the map now (with the pending ones they confirm); the others
        wait, for ``pending_s``, for a later frame to confirm them."""
        live = (float(t_s) - self._pend_t) <= self.pending
        pend_x = self._pend_xz[live]
        k_new, k_pend = self._keys(xz), self._keys(pend_x)
        ok = self._near(k_new, k_pend) | self._near(k_new, self._keys(self.xz))
        back = self._near(k_pend, k_new)  # pending points a new one confirms
        self._pend_xz = np.vstack([xz[~ok], pend_x[~back]])
        self._pend_t = np.concatenate([np.full(int((~ok).sum()), float(t_s)), self._pend_t[live][~back]])
        return np.vstack([xz[ok], pend_x[back]])

    def add(self, xz_world: np.ndarray, t_s: float, *, T_world_rig=None, view=None) -> None:
        xz = np.asarray(xz_world, float).reshape(-1, 2)
        xz = xz[np.all(np.isfinite(xz), axis=1)]
        if self.pending > 0:
            xz = self._confirmed(xz, t_s)
        old_x, old_t, old_d, old_v = self.xz, self.t.copy(), self.seen_from, self.viewed.copy()
        gap = 0.0 if self._t_prev is None else max(0.0, float(t_s) - self._t_prev)  # since the frame before
        self._t_prev = float(t_s)
        new_d = np.zeros_like(xz)
        if T_world_rig is not None:
            rel = xz - np.asarray(T_world_rig, float)[[0, 2], 3]
            new_d = rel / np.maximum(np.hypot(rel[:, 0], rel[:, 1]), 1e-9)[:, None]
        if old_x.shape[0] and xz.shape[0]:
            # refresh the old cells the new points confirm: those within ``confirm_m`` (in cells)
            again = self._near(self._keys(old_x), np.unique(self._keys(xz)))
            old_t[again] = float(t_s)
            old_v[again] = 0.0
        age = float(t_s) - old_t
        keep = age < self.duration
        if T_world_rig is not None and old_x.shape[0]:
            rel_old = old_x - np.asarray(T_world_rig, float)[[0, 2], 3]  # from the robot (world x, z)
            dist_old = np.hypot(rel_old[:, 0], rel_old[:, 1])
            if self.keep_near > 0:
                keep |= dist_old < self.keep_near
        if view is not None and T_world_rig is not None and old_x.shape[0]:
            q = self._to_rig(old_x, T_world_rig)
            half, near, far = view[:3]
            hb = float(view[3]) if len(view) > 3 else 0.0
            rng = np.hypot(q[:, 0], q[:, 1])
            in_view = ((q[:, 1] > 0) & (np.abs(np.arctan2(q[:, 0] + hb, q[:, 1])) < half)
                       & (np.abs(np.arctan2(q[:, 0] - hb, q[:, 1])) < half) & (rng > near) & (rng < far))
            if in_view.any() and xz.shape[0]:
                in_view &= ~self._hidden(q, rng, self._to_rig(xz, T_world_rig))
            if in_view.any():  # faces seen from behind are not expected to be seen
                now = rel_old / np.maximum(dist_old, 1e-9)[:, None]
                facing = np.sum(now * old_d, axis=1) >= math.cos(math.radians(self.facing_deg))
                in_view &= facing | ~np.any(old_d != 0, axis=1)
            old_v[in_view & (age > 0)] += gap
            keep &= ~(in_view & (old_v > self.view_timeout))
        allx = np.vstack([xz, old_x[keep]])
        allt = np.concatenate([np.full(xz.shape[0], float(t_s)), old_t[keep]])
        alld = np.vstack([new_d, old_d[keep]])
        allv = np.concatenate([np.zeros(xz.shape[0]), old_v[keep]])
        if allx.shape[0]:
            _, first = np.unique(self._keys(allx), return_index=True)  # newest first
            allx, allt, alld, allv = allx[first], allt[first], alld[first], allv[first]
        self.xz, self.t, self.seen_from, self.viewed = allx, allt, alld, allv

    def _hidden(self, q: np.ndarray, rng: np.ndarray, seen: np.ndarray, step_deg: float = 1.0) -> np.ndarray:
        """Which rig-frame cells ``q`` lie behind a point ``seen`` now (nearer by ``occlusion_m``
        within two bearing bins of ``step_deg``)."""
        ahead = seen[:, 1] > 0
        if not ahead.any():
            return np.zeros(q.shape[0], bool)
        step = math.radians(step_deg)
        n = int(math.ceil(2 * math.pi / step)) + 1
        b = np.floor((np.arctan2(seen[ahead, 0], seen[ahead, 1]) + math.pi) / step).astype(np.int64)
        nearest = np.full(n, np.inf)
        np.minimum.at(nearest, np.clip(b, 0, n - 1), np.hypot(seen[ahead, 0], seen[ahead, 1]))
        wide = nearest.copy()
        for k in (1, 2):
            wide[k:] = np.minimum(wide[k:], nearest[:-k])
            wide[:-k] = np.minimum(wide[:-k], nearest[k:])
        bq = np.clip(np.floor((np.arctan2(q[:, 0], q[:, 1]) + math.pi) / step).astype(np.int64), 0, n - 1)
        return wide[bq] < rng - self.occlusion_m

    def _keys(self, xz: np.ndarray) -> np.ndarray:
        k = np.floor(xz / self.cell).astype(np.int64)
        return k[:, 0] * _KEY_MUL + k[:, 1]

    @staticmethod
    def _to_rig(xz: np.ndarray, T_world_rig) -> np.ndarray:
        T = np.asarray(T_world_rig, float)
        p = np.c_[xz[:, 0], np.full(xz.shape[0], T[1, 3]), xz[:, 1]]
        q = (p - T[:3, 3]) @ T[:3, :3]
        return q[:, [0, 2]]

    def in_rig(self, T_world_rig: np.ndarray) -> np.ndarray:
        """The map as ``(x, z)`` in the rig frame of the pose."""
        if self.xz.shape[0] == 0:
            return np.zeros((0, 2))
        return self._to_rig(self.xz, T_world_rig)


# ============================================================================ one room
@dataclass(frozen=True)
class RoomResult:
    """The outcome of driving one room.

    Times are simulated seconds (``steps * dt``) unless named ``wall``; ``loop_fps`` counts the
    whole loop (rendering included), ``perception_fps`` only the perception and policy
    (images in, command out; mean rate over the frames after the first, which may load or
    compile the kernels).

    ``reached`` is judged on the robot's TRUE pose (its centre within the goal radius);
    ``believed_reached`` says the policy stopped at the goal by its odometry while the true
    pose was not there (a failure: ``reached`` is then false). ``plan_ms_max`` is the longest
    route search (after the first frame). ``mover_wait_steps`` counts the steps a moving
    obstacle stood still to yield to the robot (summed over the movers): a robot and a mover
    waiting for each other show here. ``widest_path_m`` is how tight the room is: the widest
    disc that gets from start to goal between the static obstacles' true footprints
    (:func:`widest_free_path_m`; the robot is ``robot_width_m`` wide). ``contacts`` has one
    dict per contact (:func:`contact_record`): where on the robot it touched, and how near the
    robot's map and the frame's points came to the touched part, to tell an obstacle part never
    located from a map moved by the odometry's drift.
    """

    index: int
    seed: int
    engine: str
    reached: bool
    collisions: int
    min_clearance_m: float
    min_clearance_to: str
    path_length_m: float
    time_s: float
    steps: int
    final_distance_m: float
    n_static: int
    n_moving: int
    loop_fps: float
    perception_fps: float
    perception_ms_median: float
    perception_ms_p95: float
    render_ms_median: float
    actions: dict = field(default_factory=dict)
    reasons: dict = field(default_factory=dict)
    mean_points: float = 0.0
    pose_drift_m: float = 0.0
    collision_steps: tuple = ()
    collision_with: tuple = ()
    believed_reached: bool = False
    plan_ms_max: float = 0.0
    mover_wait_steps: int = 0
    widest_path_m: float | None = None
    contacts: tuple = ()

    def to_dict(self) -> dict:
        from .result import _clean

        return _clean({k: getattr(self, k) for k in self.__dataclass_fields__})


def _with_shadow(points_in_rig: np.ndarray, shadow_m: float, step_m: float = 0.05) -> np.ndarray:
    """Points, and copies of them pushed up to ``shadow_m`` further along their rays (rig frame)."""
    if shadow_m <= 0 or points_in_rig.shape[0] == 0:
        return points_in_rig
    r = np.hypot(points_in_rig[:, 0], points_in_rig[:, 2])[:, None]
    out = [points_in_rig]
    for k in range(1, int(round(shadow_m / step_m)) + 1):
        f = (r + k * step_m) / np.maximum(r, 1e-9)
        q = points_in_rig.copy()
        q[:, [0, 2]] *= f
        out.append(q)
    return np.vstack(out)


def _make_detector(engine: str, rig: StereoRig, config: LocatorConfig):
    if engine == "stereobm":
        return StereoBMDetector(rig, config)
    if engine == "truth":
        return GroundTruthDetector(rig, config)
    from .locator import Locator

    return Locator(rig, config.replace(engine=engine))


def _detect(det, left, right, t_ns: int, T_belief: np.ndarray, stream: bool = True) -> LocateResult:
    if stream and hasattr(det, "update"):
        return det.update(left, right, t_ns, T_world_rig=T_belief)
    return det.locate(left, right)


def simulate_room(room: Room, *, rig: StereoRig | None = None, engine: str = "bacteria",
                  locator_config: LocatorConfig | None = None, policy_config: PolicyConfig | None = None,
                  max_steps: int = 600, dt_s: float = DT_S, goal_radius_m: float = 0.3,
                  odometry_noise: float = 0.02, memory_s: float = 20.0, memory_confirm_s: float = 0.2,
                  memory_keep_near_m: float = 1.0,
                  footprint: str = "circle",
                  mover_yield_m: float = 0.4, mover_ahead_s: float = 1.5, stream: bool = True,
                  shadow_m: float = 0.3,
                  video: str | os.PathLike | None = None, video_size_px: int = 640,
                  on_step: Callable | None = None, single_thread: bool = True) -> RoomResult:
    """Drive one room: render, locate, decide, move, until the goal or ``max_steps``.

    Parameters
    ----------
    room : Room
    rig : StereoRig, optional
        Camera rig (default the paper's, 800x600); its mount height must be the room's.
    engine : {'bacteria', 'scan', 'stereobm', 'truth'}
        ``truth``: the exact depth of the rendered left view (:class:`GroundTruthDetector`).
    locator_config : LocatorConfig, optional
    policy_config : PolicyConfig, optional
        The goal, the mount height and the view (``view_half_angle_deg``, ``view_baseline_m``)
        are set from the room and the rig.
    max_steps : int
    dt_s : float
        Control period (1/15 s).
    goal_radius_m : float
        The goal is reached when the robot's true centre is this near it.
    odometry_noise : float
        Relative standard deviation of the executed speeds (per step, plus a fixed bias per
        room of a quarter of it); the odometry integrates the commands.
    memory_s : float
        How long located obstacle points stay in the robot's map out of view (in view, a
        point not seen again for a second is forgotten; see :class:`ObstacleMemory`).
    memory_confirm_s : float
        A located point enters the map only when a frame within this time confirms it
        (``ObstacleMemory(pending_s=...)``; 0: at once). The default, 0.2 s, is three frames:
        a false match seen once (a thin pole matched 600 px away, at 0.32 m) held the robot up
        for 3 s in a dev room; every frame's own points still reach the policy.
    memory_keep_near_m : float
        A mapped point this near the robot is not forgotten for its age (``ObstacleMemory(keep_near_m=...)``;
        0: off): beside the robot the cameras cannot see it again.
    footprint : {'circle', 'rectangle'}
        The robot's footprint for collisions (the policy assumes a circle).
    mover_yield_m : float
        A moving obstacle waits rather than come nearer the robot than this (a pedestrian's
        personal distance): the cameras look forward only, and could not see one coming from
        the side.
    mover_ahead_s : float
        Nor does it step within ``mover_yield_m`` of the robot's footprint moved ahead along its
        heading by up to ``max(0.5 m, mover_ahead_s * speed)`` (the way it is about to drive).
    shadow_m : float
        The cameras see the front faces only: each mapped point also stands for the
        ``shadow_m`` behind it along its viewing ray (so that a box seen from the front is not
        taken as a thin wall when the robot comes round its side).
    stream : bool
        Use the locator's streaming :meth:`~quorumstereo.Locator.update` (the colony lives on
        between frames) when it has one; else each frame is located afresh.
    video : path, optional
        A top-down animation (``.mp4``, ``.avi`` or ``.gif``).
    on_step : callable, optional
        ``on_step(step, command, result)`` after each step.
    single_thread : bool
        Run OpenCV on one thread during the room (its setting is restored afterwards), so that
        the frame rates are those of one core.

    Returns
    -------
    RoomResult
    """
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}; got {engine!r}")
    rig = rig or StereoRig.seed()
    floor_y = room.scene.resolved_floor_y(rig)
    if rig.mount_height_m is None or abs(floor_y + rig.mount_height_m) > 1e-9:
        raise ValueError("the rig's mount height must put the camera at the room's floor height + mount height")
    lcfg = locator_config or LocatorConfig()
    half_fov = math.atan(min(rig.cx0, rig.width - 1 - rig.cx0) / rig.fx)  # the left view's narrower side
    # the goal, and what the rig is: its height, and (for look_first) its view, 2 degrees in from the edges
    pcfg = (policy_config or PolicyConfig()).replace(goal_xz_m=room.goal_xz, mount_height_m=rig.mount_height_m,
                                                     view_half_angle_deg=math.degrees(half_fov) - 2.0,
                                                     view_baseline_m=rig.baseline_m)
    height = pcfg.robot_height_m
    width = pcfg.robot_width_m
    det = _make_detector(engine, rig, lcfg)
    policy = MotionPolicy(pcfg)
    memory = ObstacleMemory(duration_s=memory_s, pending_s=memory_confirm_s, keep_near_m=memory_keep_near_m)
    # what the memory may forget for not being seen again: seen by both cameras, from 1 m (nearer, the
    # views overlap too little and a surface may be too near to be matched) to 2.5 m
    view = (half_fov - math.radians(4.0), 1.0, 2.5, 0.5 * rig.baseline_m)
    rng = np.random.default_rng(np.random.SeedSequence([room.seed, 7]))
    bias_v, bias_w = 1.0 + rng.normal(0, odometry_noise / 4), 1.0 + rng.normal(0, odometry_noise / 4)
    walls = wall_shapes(room.scene)
    mover_ids = {m.obstacle for m in room.movers}
    static_shapes = _shapes_of(room.scene, floor_y=floor_y, height=height, skip=mover_ids)
    progress = [m.phase_m for m in room.movers]

    x, z, yaw = room.start
    bx, bz, byaw = room.start  # belief (odometry)
    path = [(x, z)]
    length = 0.0
    collisions = 0
    coll_steps, coll_with = [], []
    contacts: list[dict] = []
    in_contact = False
    min_clear, min_to = math.inf, ""
    t_perc, t_render = [], []
    actions: dict[str, int] = {}
    reasons: dict[str, int] = {}
    n_points = []
    reached = False
    believed = 0  # consecutive steps the policy has stopped at the goal by its odometry
    plan_ms = []
    mover_waits = 0
    writer = _Animation(video, room, rig, pcfg, size_px=video_size_px) if video else None
    t_start = time.perf_counter()
    step = 0
    el, er = room.effects if room.effects else (None, None)
    cv_threads = cv2.getNumThreads()
    if single_thread:
        cv2.setNumThreads(1)  # the figures are for one core (StereoBM and the renderer use OpenCV)
    try:
        for step in range(max_steps):
            t_ns = int(round(step * dt_s * _NS))
            scene = room.scene_at(progress)
            mover_shapes = [s for m in room.movers
                            for s in obstacle_shapes(scene.obstacles[m.obstacle], m.obstacle, floor_y_m=floor_y,
                                                     height_m=height)]
            shapes = static_shapes + mover_shapes + walls
            robot = robot_footprint(x, z, yaw, width_m=width, shape=footprint)
            d_goal = math.hypot(x - room.goal_xz[0], z - room.goal_xz[1])
            if d_goal <= goal_radius_m:
                reached = True
                break
            T_true = robot_pose_matrix(x, z, yaw)
            T_bel = robot_pose_matrix(bx, bz, byaw)
            t0 = time.perf_counter()
            if engine == "truth":
                pair = synth.render_pair(scene, rig, T_world_rig=T_true, effects_left=el, effects_right=er,
                                         seed=(room.seed + step) % (2**31))
                left, right = pair.left, pair.right
                det.set_depth(pair.depth_m)
            else:
                left, right = synth.render_images(scene, rig, T_world_rig=T_true, effects_left=el, effects_right=er,
                                                  seed=(room.seed + step) % (2**31))
            t1 = time.perf_counter()
            res = _detect(det, left, right, t_ns, T_bel, stream)
            pts = res.points
            keep = np.all(np.isfinite(pts), axis=1)
            if res.on_floor is not None:
                keep &= ~np.asarray(res.on_floor, bool)
            hgt = pts[:, 1] + rig.mount_height_m
            # obstacle points inside the height band (isolated points are mostly false matches)
            band = keep & (hgt > pcfg.floor_tolerance_m) & (hgt < pcfg.band_top_m) & (res.obstacle >= 0)
            pts_b, ids_b = pts[band], res.obstacle[band]
            mapped = _with_shadow(pts_b, shadow_m)
            world = mapped @ T_bel[:3, :3].T + T_bel[:3, 3]
            memory.add(world[:, [0, 2]], step * dt_s, T_world_rig=T_bel, view=view)
            plan_before = policy.plan
            cmd = policy.command(res.obstacles, points=pts_b, point_obstacle=ids_b, map_xz=memory.in_rig(T_bel),
                                 T_world_rig=T_bel, t_ns=t_ns)
            t2 = time.perf_counter()
            if policy.plan is not None and policy.plan is not plan_before and step > 0:
                plan_ms.append(policy.plan.ms)
            # the policy believes it is at the goal (odometry), the true pose is not (checked above):
            # it would wait there for ever; a second of that ends the room, NOT reached
            believed = believed + 1 if cmd.reason.kind == "goal_reached" else 0
            t_render.append(t1 - t0)
            t_perc.append(t2 - t1)
            n_points.append(int(pts_b.shape[0]))
            actions[cmd.action] = actions.get(cmd.action, 0) + 1
            reasons[cmd.reason.kind] = reasons.get(cmd.reason.kind, 0) + 1
            clear_now, clear_to = min_clearance(robot, shapes)
            if clear_now < min_clear:
                min_clear, min_to = clear_now, clear_to
            if writer is not None:
                writer.frame(step, x, z, yaw, bx, bz, byaw, scene, shapes, res, memory, cmd, path, collisions,
                             clear_now, plan=policy.plan, seen=policy.seen)
            if on_step is not None:
                on_step(step, cmd, res)
            # move the robot: unicycle, executed speeds with noise; odometry integrates the command
            v_c, w_c = cmd.linear_mps, cmd.angular_rps
            v_t = v_c * bias_v * (1.0 + rng.normal(0, odometry_noise))
            w_t = w_c * bias_w * (1.0 + rng.normal(0, odometry_noise)) + rng.normal(0, odometry_noise * 0.05)
            ny = yaw + w_t * dt_s
            ym = 0.5 * (yaw + ny)
            nx, nz = x - v_t * dt_s * math.sin(ym), z + v_t * dt_s * math.cos(ym)
            bym = byaw + 0.5 * w_c * dt_s
            bx, bz, byaw = bx - v_c * dt_s * math.sin(bym), bz + v_c * dt_s * math.cos(bym), byaw + w_c * dt_s
            # movers advance unless they would come near the robot or step into its way (they yield)
            ahead = max(0.5, mover_ahead_s * max(v_t, 0.0))
            way = [robot_footprint(nx - f * ahead * math.sin(ny), nz + f * ahead * math.cos(ny), ny, width_m=width,
                                   shape=footprint) for f in (0.0, 0.25, 0.5, 0.75, 1.0)] + [robot]
            for k, m in enumerate(room.movers):
                p_new = progress[k] + m.speed_mps * dt_s
                mx, mz = m.position(p_new)
                o = replace(scene.obstacles[m.obstacle], x_m=float(mx), z_m=float(mz))
                sh = obstacle_shapes(o, m.obstacle, floor_y_m=floor_y, height_m=height)
                if all(clearance(r, s) > mover_yield_m for r in way for s in sh):
                    progress[k] = p_new
                else:
                    mover_waits += 1
            moved_scene = room.scene_at(progress)
            moved = static_shapes + [s for m in room.movers
                                     for s in obstacle_shapes(moved_scene.obstacles[m.obstacle], m.obstacle,
                                                              floor_y_m=floor_y, height_m=height)] + walls
            new_robot = robot_footprint(nx, nz, ny, width_m=width, shape=footprint)
            c_new, c_lab = min_clearance(new_robot, moved)
            if c_new <= 0.0:
                if not in_contact:
                    collisions += 1
                    coll_steps.append(step)
                    coll_with.append(c_lab)
                    contacts.append(contact_record(step, new_robot, moved, c_new, c_lab,
                                                   T_true=T_true, T_belief=T_bel,
                                                   map_xz_in_rig=memory.in_rig(T_bel),
                                                   frame_xz_in_rig=pts_b[:, [0, 2]], command=cmd))
                in_contact = True
                min_clear, min_to = min(min_clear, c_new), (c_lab if c_new < min_clear else min_to)
                # the bump: the robot stays where it was (its odometry believes it moved)
            else:
                in_contact = False
                length += math.hypot(nx - x, nz - z)
                x, z, yaw = nx, nz, ny
                path.append((x, z))
            if believed >= int(round(1.0 / dt_s)):
                step += 1
                break
        else:
            step = max_steps
        if not reached and math.hypot(x - room.goal_xz[0], z - room.goal_xz[1]) <= goal_radius_m:
            reached = True
    finally:
        cv2.setNumThreads(cv_threads)
        if writer is not None:
            writer.close()
    wall = time.perf_counter() - t_start
    perc = np.array(t_perc) if t_perc else np.array([0.0])
    warm = perc[1:] if perc.size > 1 else perc  # the first frame may load or compile the kernels
    return RoomResult(
        index=room.index, seed=room.seed, engine=engine, reached=reached, collisions=collisions,
        min_clearance_m=float(min_clear), min_clearance_to=min_to, path_length_m=float(length),
        time_s=float(step * dt_s), steps=int(step),
        final_distance_m=float(math.hypot(x - room.goal_xz[0], z - room.goal_xz[1])),
        n_static=room.n_static, n_moving=len(room.movers), loop_fps=float(len(t_perc) / wall) if wall > 0 else 0.0,
        perception_fps=float(warm.size / warm.sum()) if warm.sum() > 0 else 0.0,
        perception_ms_median=float(1e3 * np.median(perc)), perception_ms_p95=float(1e3 * np.percentile(perc, 95)),
        render_ms_median=float(1e3 * np.median(t_render)) if t_render else 0.0, actions=actions, reasons=reasons,
        mean_points=float(np.mean(n_points)) if n_points else 0.0,
        pose_drift_m=float(math.hypot(x - bx, z - bz)), collision_steps=tuple(coll_steps),
        collision_with=tuple(coll_with), believed_reached=bool(believed > 0 and not reached),
        plan_ms_max=float(max(plan_ms)) if plan_ms else 0.0, mover_wait_steps=int(mover_waits),
        widest_path_m=widest_free_path_m(static_shapes, room.bounds, room.start[:2], room.goal_xz),
        contacts=tuple(contacts))


# ============================================================================ animation
class _Animation:
    """Top-down frames of a run, written as a video (cv2.VideoWriter) or a GIF (Pillow)."""

    def __init__(self, path, room: Room, rig: StereoRig, pcfg: PolicyConfig, *, size_px: int = 640,
                 fps: float = 15.0):
        self.path = Path(path)
        ext = self.path.suffix.lower()
        if ext not in (".mp4", ".avi", ".gif"):
            raise ValueError(f"{self.path}: the animation must be .mp4, .avi or .gif")
        self.ext = ext
        self.room, self.rig, self.pcfg = room, rig, pcfg
        x_lo, x_hi, z_lo, z_hi = room.bounds
        self.panel = 150
        span = max(x_hi - x_lo, z_hi - z_lo) + 0.4
        self.scale = (size_px - 20) / span
        self.w = int(size_px)
        self.h = int(size_px) + self.panel
        self.ox = 10 + (size_px - 20 - (x_hi - x_lo) * self.scale) / 2 - x_lo * self.scale
        self.oz = 10 + (size_px - 20 - (z_hi - z_lo) * self.scale) / 2 + z_hi * self.scale
        self.frames_gif = []
        self.writer = None
        self.tmp = None
        if ext != ".gif":
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=self.path.stem + ".", suffix=ext, dir=str(self.path.parent))
            os.close(fd)
            self.tmp = tmp
            fourcc = cv2.VideoWriter_fourcc(*("mp4v" if ext == ".mp4" else "MJPG"))
            self.writer = cv2.VideoWriter(tmp, fourcc, fps, (self.w, self.h))
            if not self.writer.isOpened():
                os.unlink(tmp)
                raise ValueError(f"{self.path}: OpenCV cannot write {ext} videos here")
        self.fps = fps
        self.n = 0

    def px(self, x, z):
        return (int(round(self.ox + x * self.scale)), int(round(self.oz - z * self.scale)))

    def _shape(self, img, s: Shape, color, thickness=-1):
        if s.kind == "circle":
            cv2.circle(img, self.px(*s.centre), max(1, int(round(s.radius * self.scale))), color, thickness,
                       cv2.LINE_AA)
        elif s.kind == "polygon":
            pts = np.array([self.px(*p) for p in s.verts()], np.int32)
            if thickness < 0:
                cv2.fillPoly(img, [pts], color, cv2.LINE_AA)
            else:
                cv2.polylines(img, [pts], True, color, thickness, cv2.LINE_AA)

    def frame(self, step, x, z, yaw, bx, bz, byaw, scene, shapes, res: LocateResult, memory: ObstacleMemory,
              cmd: Command, path, collisions, clear_now, plan=None, seen=None):
        img = np.full((self.h, self.w, 3), 255, np.uint8)
        x_lo, x_hi, z_lo, z_hi = self.room.bounds
        if seen is not None:  # the ground the cameras have looked at (look_first, plan_unseen_cost), faintly green
            v, u = np.mgrid[0:self.h - self.panel, 0:self.w]
            wx, wz = (u - self.ox) / self.scale, (self.oz - v) / self.scale
            mask = seen.seen_at(np.c_[wx.ravel(), wz.ravel()]).reshape(u.shape)
            img[:self.h - self.panel][mask] = (225, 245, 225)
        for gx in range(int(math.ceil(x_lo)), int(math.floor(x_hi)) + 1):
            cv2.line(img, self.px(gx, z_lo), self.px(gx, z_hi), (235, 235, 235), 1)
        for gz in range(int(math.ceil(z_lo)), int(math.floor(z_hi)) + 1):
            cv2.line(img, self.px(x_lo, gz), self.px(x_hi, gz), (235, 235, 235), 1)
        cv2.rectangle(img, self.px(x_lo, z_hi), self.px(x_hi, z_lo), (60, 60, 60), 3)
        movers = {m.obstacle for m in self.room.movers}
        floor_y = -self.rig.mount_height_m
        for k, o in enumerate(scene.obstacles):  # the whole geometry, light; what the robot can hit, dark
            for s in obstacle_shapes(o, k, floor_y_m=floor_y, height_m=10.0):
                self._shape(img, s, (215, 215, 215), -1)
        for s in shapes:
            if s.kind != "halfplane":
                self._shape(img, s, (60, 140, 230) if s.obstacle in movers else (120, 120, 120), -1)
        T = robot_pose_matrix(bx, bz, byaw)
        for q in memory.xz:
            cv2.circle(img, self.px(*q), 1, (230, 170, 90), -1)
        pts = res.points
        if pts.shape[0]:
            w = pts @ T[:3, :3].T + T[:3, 3]
            floor = res.on_floor if res.on_floor is not None else np.zeros(pts.shape[0], bool)
            for p, oid, fl in zip(w, res.obstacle, floor):
                if not np.all(np.isfinite(p)):
                    continue
                col = (200, 200, 200) if fl else ((0, 0, 220) if oid >= 0 else (180, 0, 180))
                cv2.circle(img, self.px(p[0], p[2]), 2, col, -1, cv2.LINE_AA)
        for ob in res.obstacles:  # detected boxes, as seen from the believed pose
            lo, hi = ob.bbox_min, ob.bbox_max
            corners = np.array([[lo[0], 0, lo[2]], [hi[0], 0, lo[2]], [hi[0], 0, hi[2]], [lo[0], 0, hi[2]]])
            wc = corners @ T[:3, :3].T + T[:3, 3]
            cv2.polylines(img, [np.array([self.px(p[0], p[2]) for p in wc], np.int32)], True, (0, 0, 200), 1,
                          cv2.LINE_AA)
        if len(path) > 1:
            cv2.polylines(img, [np.array([self.px(*p) for p in path], np.int32)], False, (200, 120, 0), 2,
                          cv2.LINE_AA)
        if plan is not None and plan.found and plan.path_xz.shape[0] > 1:  # the planned route (believed frame)
            cv2.polylines(img, [np.array([self.px(*p) for p in plan.path_xz], np.int32)], False, (0, 200, 230), 1,
                          cv2.LINE_AA)
        g = self.room.goal_xz
        cv2.circle(img, self.px(*g), int(0.3 * self.scale), (0, 170, 0), 2, cv2.LINE_AA)
        cv2.drawMarker(img, self.px(*g), (0, 170, 0), cv2.MARKER_CROSS, 12, 2)
        # field of view
        half = math.atan((self.rig.width / 2) / self.rig.fx)
        for a in (-half, half):
            e = (x - 3.0 * math.sin(yaw + a), z + 3.0 * math.cos(yaw + a))
            cv2.line(img, self.px(x, z), self.px(*e), (170, 170, 170), 1, cv2.LINE_AA)
        r = self.pcfg.robot_width_m / 2
        hit = clear_now <= 0
        cv2.circle(img, self.px(x, z), int(round(r * self.scale)), (0, 0, 255) if hit else (140, 60, 0), 2,
                   cv2.LINE_AA)
        f = (x - r * math.sin(yaw), z + r * math.cos(yaw))
        cv2.line(img, self.px(x, z), self.px(*f), (140, 60, 0), 2, cv2.LINE_AA)
        th = yaw + cmd.heading_rad
        e = (x - 0.8 * math.sin(th), z + 0.8 * math.cos(th))
        cv2.arrowedLine(img, self.px(x, z), self.px(*e), (0, 150, 0), 2, cv2.LINE_AA, tipLength=0.2)
        # the panel
        y0 = self.h - self.panel
        cv2.rectangle(img, (0, y0), (self.w, self.h), (245, 245, 245), -1)
        lines = [f"room {self.room.index}  step {step}  t={step / self.fps:5.2f} s  engine {res.engine}  "
                 f"collisions {collisions}",
                 f"v={cmd.linear_mps:+.2f} m/s  w={cmd.angular_rps:+.2f} rad/s  action {cmd.action}  "
                 f"{'GO' if cmd.safety.go else 'DANGER'}  clearance {clear_now:.2f} m",
                 f"{len(res.points)} points, {len(res.obstacles)} obstacles, map {memory.xz.shape[0]} cells"]
        text = cmd.reason.text
        while text:
            lines.append(text[:78])
            text = text[78:]
        for i, t in enumerate(lines[:6]):
            cv2.putText(img, t, (8, y0 + 20 + 22 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (20, 20, 20), 1, cv2.LINE_AA)
        self._write(img)

    def _write(self, img):
        self.n += 1
        if self.writer is not None:
            self.writer.write(img)
        else:
            if self.n % 2:  # GIFs at half the rate and half the size
                small = cv2.resize(img, (self.w // 2, self.h // 2), interpolation=cv2.INTER_AREA)
                self.frames_gif.append(small[:, :, ::-1].copy())

    def close(self):
        if self.writer is not None:
            self.writer.release()
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(self.tmp, 0o666 & ~umask)  # mkstemp made it private
            os.replace(self.tmp, self.path)
            self.writer = None
        elif self.ext == ".gif" and self.frames_gif:
            try:
                from PIL import Image
            except ImportError:  # pragma: no cover - Pillow comes with the dev extra
                raise ValueError("writing a GIF needs Pillow (pip install pillow); use .mp4 or .avi") from None
            import io

            ims = [Image.fromarray(f) for f in self.frames_gif]
            buf = io.BytesIO()
            ims[0].save(buf, format="GIF", save_all=True, append_images=ims[1:],
                        duration=int(round(2000 / self.fps)), loop=0)
            from .rig import atomic_write_bytes

            atomic_write_bytes(self.path, buf.getvalue())
            self.frames_gif = []


# ============================================================================ many rooms
def room_seed(seed: int, index: int) -> int:
    """Seed of room ``index`` of a run seeded ``seed`` (independent of the workers)."""
    return synth.scene_seed(seed, index)


def _run_one(job: dict) -> dict:
    rig = job["rig"]
    room = make_room(room_seed(job["seed"], job["index"]), index=job["index"], n_static=job["n_static"],
                     n_moving=(0, job["moving"]), rig=rig, robot_width_m=job["policy"].robot_width_m,
                     safety_margin_m=job["policy"].safety_margin_m, robot_height_m=job["policy"].robot_height_m)
    out = {}
    for engine in job["engines"]:
        video = job["videos"].get(engine)
        res = simulate_room(room, rig=rig, engine=engine, locator_config=job["locator"],
                            policy_config=job["policy"], max_steps=job["max_steps"], video=video)
        out[engine] = res.to_dict()
    return out


def simulate_rooms(*, rooms: int = 50, seed: int = 0, moving: int = 2, n_static=(3, 8),
                   engines: Sequence[str] = ("bacteria",), rig: StereoRig | None = None,
                   locator_config: LocatorConfig | None = None, policy_config: PolicyConfig | None = None,
                   max_steps: int = 600, workers: int = 1, video: str | None = None, video_rooms: int = 1,
                   progress: Callable[[str], None] | None = None,
                   on_room: Callable[[dict[str, list]], None] | None = None) -> dict[str, list[dict]]:
    """Drive ``rooms`` random rooms with each engine; results per engine, in room order.

    Room ``i`` is ``make_room(room_seed(seed, i))``: the same whatever ``workers``. Videos:
    room 0 goes to ``video``, room ``i < video_rooms`` to ``STEM-room{i}.EXT``; with several
    engines, the engine's name is added to the stem for all but the first. ``on_room(results)``
    is called after each room (rooms not driven yet are ``None``).
    """
    for e in engines:
        if e not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}; got {e!r}")
    rig = rig or StereoRig.seed()
    pcfg = policy_config or PolicyConfig()
    lcfg = locator_config or LocatorConfig()
    jobs = []
    for i in range(rooms):
        videos = {}
        if video and i < video_rooms:
            p = Path(video)
            for k, e in enumerate(engines):
                stem = p.stem + ("" if k == 0 else f"-{e}") + ("" if i == 0 else f"-room{i}")
                videos[e] = str(p.with_name(stem + p.suffix))
        jobs.append({"index": i, "seed": seed, "moving": moving, "n_static": n_static, "engines": tuple(engines),
                     "rig": rig, "locator": lcfg, "policy": pcfg, "max_steps": max_steps, "videos": videos})
    results = {e: [None] * rooms for e in engines}

    def report(i, out):
        for e, r in out.items():
            results[e][i] = r
            if progress:
                progress(f"[{i + 1}/{rooms}] {e}: room {i} {'reached' if r['reached'] else 'NOT reached'}, "
                         f"{r['collisions']} collisions, clearance {r['min_clearance_m']:.2f} m, "
                         f"{r['time_s']:.1f} s, {r['perception_fps']:.0f} fps perception")
        if on_room is not None:
            on_room(results)

    if workers <= 1:
        for i, j in enumerate(jobs):
            report(i, _run_one(j))
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=workers) as ex:
            futs = {ex.submit(_run_one, j): i for i, j in enumerate(jobs)}
            for f in as_completed(futs):
                report(futs[f], f.result())
    return results


def summarize(results: Sequence[dict], *, fps_target: float = 15.0) -> dict:
    """Totals over rooms of one engine, and the issue's targets (JSON-ready)."""
    n = len(results)
    if n == 0:
        return {"rooms": 0}
    reached = sum(bool(r["reached"]) for r in results)
    coll_rooms = sum(r["collisions"] > 0 for r in results)
    clear = [r["min_clearance_m"] for r in results if r["min_clearance_m"] is not None]
    pf = np.array([r["perception_fps"] for r in results], float)
    p95 = np.array([r["perception_ms_p95"] for r in results], float)
    loop = np.array([r["loop_fps"] for r in results], float)
    reached_t = [r["time_s"] for r in results if r["reached"]]
    out = {
        "rooms": n, "reached": reached, "reached_share": reached / n, "rooms_with_collisions": coll_rooms,
        "collisions": int(sum(r["collisions"] for r in results)),
        "min_clearance_m": float(min(clear)) if clear else None,
        "median_min_clearance_m": float(np.median(clear)) if clear else None,
        "median_time_to_goal_s": float(np.median(reached_t)) if reached_t else None,
        "median_path_length_m": float(np.median([r["path_length_m"] for r in results])),
        "perception_fps_median": float(np.median(pf)), "perception_fps_min": float(pf.min()),
        "perception_ms_p95_max": float(p95.max()),
        "loop_fps_median": float(np.median(loop)),
        "mean_points": float(np.mean([r["mean_points"] for r in results])),
        "believed_reached_not_reached": int(sum(bool(r.get("believed_reached", False)) for r in results)),
        "plan_ms_max": float(max(r.get("plan_ms_max", 0.0) for r in results)),
        "reached_by_widest_path": _by_widest_path(results),
        "contacts_not_in_map": int(sum(c.get("map_gap_m") is None or c["map_gap_m"] > CONTACT_MAPPED_M
                                       for r in results for c in r.get("contacts", ()))),
        "targets": {"no_collision": coll_rooms == 0, "reached_90pct": reached >= 0.9 * n,
                    "perception_real_time_15fps": bool(np.median(pf) >= fps_target),
                    "whole_loop_real_time_15fps": bool(np.median(loop) >= fps_target)},
    }
    return out


#: A contact whose touched point had no point of the robot's map within this distance (m) was
#: with a part of an obstacle the map did not hold (``summarize``'s ``contacts_not_in_map``).
CONTACT_MAPPED_M = 0.1

#: Bins of :func:`summarize`'s goals by how tight the rooms are (widest free path, m).
WIDEST_PATH_BINS = (0.0, 0.6, 0.8, 1.0, math.inf)


def _by_widest_path(results: Sequence[dict]) -> dict:
    """``{"0.6-0.8": [reached, rooms], ...}`` over the rooms whose widest path is known."""
    out = {}
    for lo, hi in zip(WIDEST_PATH_BINS[:-1], WIDEST_PATH_BINS[1:]):
        rs = [r for r in results if r.get("widest_path_m") is not None and lo <= r["widest_path_m"] < hi]
        if rs:
            key = f"<{hi:g}" if lo == 0 else (f">={lo:g}" if math.isinf(hi) else f"{lo:g}-{hi:g}")
            out[key] = [sum(bool(r["reached"]) for r in rs), len(rs)]
    return out


def _parse_size(size) -> tuple[int, int] | None:
    if size is None:
        return None
    if isinstance(size, str):
        try:
            w, h = (int(v) for v in size.lower().split("x"))
        except ValueError:
            raise ValueError(f"size must be WIDTHxHEIGHT, e.g. 320x240; got {size!r}") from None
    else:
        w, h = (int(v) for v in size)
    if w < 32 or h < 24:
        raise ValueError(f"size must be at least 32x24; got {w}x{h}")
    return w, h


def command_simulate(*, rooms: int = 50, seed: int = 0, moving: int = 2, video: str | None = None,
                     engine: str = "bacteria", rig: str | None = None, max_steps: int = 600,
                     size=None, workers: int = 1, compare_stereobm: bool = False, static=(3, 8),
                     agents: int | None = None, side_probes: int | None = None, video_rooms: int = 1,
                     controller: str = "headings", look_first: bool = False, unseen_cost: float = 1.0,
                     json_out: str | None = None, quiet: bool = False) -> int:
    """``quorumstereo simulate``: drive random rooms and print (and write) the results.

    Parameters
    ----------
    rooms : int
        Number of rooms (>= 1).
    seed : int
        Run seed: room ``i`` is the same whatever the other options.
    moving : int
        Most moving obstacles per room (each room draws 0 to ``moving``).
    video : str, optional
        Top-down animation of room 0 (``.mp4``, ``.avi`` or ``.gif``); see ``video_rooms``.
    engine : {'bacteria', 'scan', 'stereobm', 'truth'}
    rig : str, optional
        Rig file (with a mount height); default the paper's rig.
    max_steps : int
        Steps (1/15 s each) before a room is given up.
    size : str or (int, int), optional
        Render and process at ``WIDTHxHEIGHT`` (the rig is scaled).
    workers : int
        Processes; results do not depend on it.
    compare_stereobm : bool
        Also drive the same rooms with OpenCV StereoBM (256 disparities) as the detector.
    static : (int, int)
        Range of static obstacles per room.
    agents : int, optional
        Population of the colony.
    side_probes : int, optional
        The colony's side-face searches a frame (``LocatorConfig.side_probes``; default 0).
    controller : {'headings', 'arcs'}
        The policy's controller (``PolicyConfig.controller``).
    look_first : bool
        ``PolicyConfig.look_first`` (with the arcs): drive only over ground seen.
    unseen_cost : float
        ``PolicyConfig.plan_unseen_cost``: the route's cost of ground not seen (>= 1; 1: as seen).
    json_out : str, optional
        Per-room results and the summaries, as JSON (``-``: stdout).
    quiet : bool
        No progress lines on stderr.

    Returns
    -------
    int
        0.
    """
    for name, v, lo in (("rooms", rooms, 1), ("max_steps", max_steps, 1), ("workers", workers, 1),
                        ("moving", moving, 0), ("seed", seed, 0), ("video_rooms", video_rooms, 0)):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}; got {v!r}")
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {', '.join(ENGINES)}; got {engine!r}")
    the_rig = StereoRig.seed() if rig is None else StereoRig.from_file(rig)
    if the_rig.mount_height_m is None:
        raise ValueError(f"{rig}: the rig gives no mount height (needed to place the floor)")
    wh = _parse_size(size)
    if wh is not None:
        the_rig = the_rig.scaled(*wh)
    if video is not None and Path(video).suffix.lower() not in (".mp4", ".avi", ".gif"):
        raise ValueError(f"{video}: the animation must be .mp4, .avi or .gif")
    lcfg = LocatorConfig(**{k: v for k, v in (("agents", agents), ("side_probes", side_probes)) if v is not None})
    if look_first and controller != "arcs":
        raise ValueError("look_first needs the arc controller (controller='arcs')")
    pcfg = PolicyConfig(controller=controller, look_first=look_first, plan_unseen_cost=unseen_cost)
    engines = [engine] + (["stereobm"] if compare_stereobm and engine != "stereobm" else [])
    prog = None if quiet else (lambda s: print(s, file=sys.stderr, flush=True))
    t0 = time.perf_counter()
    from .result import _clean

    def document(results: dict, partial: bool) -> dict:
        done = [i for i in range(rooms) if all(results[e][i] is not None for e in engines)]
        res = {e: [results[e][i] for i in done] for e in engines}
        return _clean({
            "format": "quorumstereo-simulate", "version": 1, "rooms": rooms, "seed": seed, "moving": moving,
            "static": list(static), "max_steps": max_steps, "dt_s": DT_S, "rig": the_rig.to_dict(),
            "locator": lcfg.to_dict(), "policy": pcfg.to_dict(), "partial": partial,
            "rooms_done": len(done), "summary": {e: summarize(res[e]) for e in engines}, "results": res,
            "wall_time_s": time.perf_counter() - t0,
            "note": "loop_fps includes rendering (about 0.1 s per 800x600 pair on one core), so it cannot be "
                    "real time; perception_fps is the perception and policy alone (images in, command out); "
                    "OpenCV runs on one thread."})

    def write(doc: dict) -> None:
        atomic_write_text(json_out, json.dumps(doc, indent=1, allow_nan=False) + "\n")

    on_room = (lambda res: write(document(res, True))) if json_out and json_out != "-" else None
    results = simulate_rooms(rooms=rooms, seed=seed, moving=moving, n_static=tuple(static), engines=engines,
                             rig=the_rig, locator_config=lcfg, policy_config=pcfg, max_steps=max_steps,
                             workers=workers, video=video,
                             video_rooms=video_rooms, progress=prog, on_room=on_room)
    doc = document(results, False)
    summaries = doc["summary"]
    if json_out == "-":
        sys.stdout.write(json.dumps(doc, indent=1, allow_nan=False) + "\n")
        sys.stdout.flush()
    elif json_out:
        write(doc)
    if json_out != "-":
        for e in engines:
            s = summaries[e]
            print(f"{e}: {s['reached']}/{s['rooms']} goals reached, {s['rooms_with_collisions']} rooms with "
                  f"collisions ({s['collisions']} in all), min clearance {s['min_clearance_m']:.2f} m, "
                  f"perception+policy {s['perception_fps_median']:.0f} fps "
                  f"(median; min {s['perception_fps_min']:.0f}), "
                  f"whole loop with rendering {s['loop_fps_median']:.1f} fps")
            if s.get("reached_by_widest_path"):
                print("  goals by the room's widest free path (m): " + ", ".join(
                    f"{k}: {v[0]}/{v[1]}" for k, v in s["reached_by_widest_path"].items()))
            if s["collisions"]:
                print(f"  contacts with a part the robot's map did not hold (no point within "
                      f"{CONTACT_MAPPED_M:g} m): {s['contacts_not_in_map']} of {s['collisions']}")
    return 0
