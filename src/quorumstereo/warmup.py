"""Compile, or load from numba's cache, the kernels of a control loop before the loop runs.

numba compiles a kernel the first time it runs with given argument types. Most of a stream's
kernels run on its first frame, which is slow anyway; but the tracker's and the map's run only
once an obstacle is seen, some only at its second sighting or when it is missed, and the
planner's when the robot first needs a route. On a fresh install (numba's cache empty) that
was a stall of several seconds at the worst moment: on a 400x300 stream whose first obstacle
appeared after two empty frames, the tracker took 4.8 s on that frame and 1.5 s on the next,
the map 1.6 s; from the cache it still took 18, 23 and 8 ms, more than a 30 fps frame.

:func:`warm_up` runs an :class:`~quorumstereo.tracking.ObstacleTracker` (with and without
poses) and a :class:`~quorumstereo.worldmap.LocalObstacleMap` over a few made-up frames that
take every path whose kernels are compiled separately: two obstacles coming nearer, one cut by
the view's side border, one in two fragments, one vanishing. Both classes call it when they are
made (once per process), so a loop built from them pays before it starts; it also readies the
locator's carry-over of points to the next frame (first run at the first frame after one with
points: late, in a stream that starts on a blank view). The planner warms its
own kernels (:func:`quorumstereo.planner.warm_up`).

The colony itself is compiled once for every rig (its pyramids are padded to
:data:`~quorumstereo.colony.MAX_LEVELS`), but a stream's first frames take paths that a single
pair does not (the carry-over, the entry immigrants), so :func:`warm_up_locator` runs a
throw-away :class:`~quorumstereo.Locator` of the stream's rig and config over two made-up
colour frames; :class:`~quorumstereo.stream.StreamProcessor` (``quorumstereo run``) calls it
when it is made. Without it a live run's first frame took about 40 s on a fresh install (0.2 s
from the cache, and 26 ms the next), while the camera's buffer filled with stale frames.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .result import LocateResult

__all__ = ["warm_up", "warm_up_locator"]

_STATE = {"done": False, "running": False}

_NS_PER_FRAME = 33_333_333


def _face(x0: float, x1: float, z: float, y0: float = -0.4, y1: float = -0.1, n: int = 6) -> np.ndarray:
    """Points on a fronto-parallel face (rig frame, metres; the floor is 0.5 m below the rig)."""
    xs, ys = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    return np.c_[xs.ravel(), ys.ravel(), np.full(n * n, z)]


def _frame(rig, volume, faces) -> LocateResult:
    """A :class:`~quorumstereo.result.LocateResult` of the points of ``faces``, grouped for real."""
    from .obstacles import group_obstacles
    from .result import LocateResult

    pts = np.ascontiguousarray(np.vstack(faces), dtype=np.float64)
    uv, d = rig.project(pts)
    uv, d = np.ascontiguousarray(uv), np.ascontiguousarray(d)
    fit = np.full(pts.shape[0], 0.9)
    ids, obstacles, on_floor = group_obstacles(pts, uv, fit, mount_height_m=rig.mount_height_m)
    return LocateResult(points=pts, uv=uv, disparity=d, fitness=fit, obstacle=ids, obstacles=obstacles, rig=rig,
                        volume=volume, config={}, timing_ms={}, stats={}, on_floor=on_floor)


def _frames():
    """``(result, T_world_rig, t_ns)`` of the made-up frames (the paper's rig, moving forward)."""
    from .config import LocatorConfig
    from .locator import search_volume
    from .rig import StereoRig

    rig = StereoRig.seed()
    volume = search_volume(rig, LocatorConfig())

    def x_at(u_right: float, z: float) -> float:  # where the right image sees column u_right at depth z
        return (u_right - rig.cx1) * z / rig.fx + 0.5 * rig.baseline_m

    x0, x1 = x_at(4.0, 1.6), x_at(60.0, 1.6)
    out = []
    for k in range(6):
        T = np.eye(4)
        T[2, 3] = 0.02 * k
        faces = [_face(-0.3, 0.0, 1.2 - 0.02 * k)]
        if k < 5:  # a second obstacle, gone in the last frame (a miss)
            faces.append(_face(0.4, 0.8, 2.0 - 0.02 * k))
        if k == 2:  # a third at the right image's left border (cut by the side of the stereo view)
            faces.append(_face(x0, x1, 1.6, -0.4, 0.1))
        if k == 3:  # the same in two fragments, one above the other (apart in 3D, one footprint)
            faces += [_face(x0, x1, 1.6, -0.4, -0.3), _face(x0, x1, 1.6, 0.0, 0.1)]
        out.append((_frame(rig, volume, faces), T, k * _NS_PER_FRAME))
    return out


def warm_up() -> None:
    """Run the tracker and the map over made-up frames, and the locator's carry-over once, once
    per process (see the module)."""
    if _STATE["done"] or _STATE["running"]:
        return
    _STATE["running"] = True  # the tracker and the map made below must not warm up again
    try:
        from .colony import carry_over_seeds
        from .tracking import ObstacleTracker
        from .worldmap import LocalObstacleMap

        frames = _frames()
        for with_pose in (True, False):
            trk = ObstacleTracker()
            for res, T, t_ns in frames:
                trk.update(res, t_ns, T_world_rig=T if with_pose else None)
        omap = LocalObstacleMap()
        for res, T, t_ns in frames:
            omap.update(res, T, t_ns)
        # the locator's carry-over, first run at the first frame after one with points
        res = frames[0][0]
        carry_over_seeds(res.points, res.fitness, res.obstacle, np.zeros(len(res)), res.rig, 10)
        _STATE["done"] = True
    finally:
        _STATE["running"] = False


def warm_up_locator(rig, config=None) -> None:
    """Run a throw-away :class:`~quorumstereo.Locator` of ``rig`` and ``config`` over two made-up
    colour frames (a textured plane 1.5 m ahead, the right image its copy shifted by that
    disparity), so that its kernels are compiled, or loaded from numba's cache, before a
    stream starts.

    About 20 ms once they are (800x600); the stream's own locator is not touched.
    """
    import cv2

    from .locator import Locator

    rng = np.random.default_rng(0)
    h, w = rig.height, rig.width
    tex = cv2.GaussianBlur(rng.integers(0, 256, (h, w), dtype=np.uint8), (0, 0), 1.5)
    tex = cv2.normalize(tex, None, 0, 255, cv2.NORM_MINMAX)
    d = int(round(min(max(float(rig.disparity_from_depth(1.5)), 1.0), w / 4)))
    left = cv2.cvtColor(tex, cv2.COLOR_GRAY2BGR)
    right = np.ascontiguousarray(np.roll(left, -d, axis=1))
    loc = Locator(rig, config)
    for k in range(2):  # the first frame, then one that carries its points over
        loc.update(left, right, k * _NS_PER_FRAME)
