"""The world frame: robot poses from odometry, equation (1), and a local obstacle map.

Frames
------
The **world frame** has the rig frame's axes (``x`` right, ``y`` up, ``z`` forward at the
start, metres; the renderer of :mod:`quorumstereo.synth` uses the same): the ground plane is
``x``-``z`` and a robot's heading is its yaw about ``+y``, ``T_world_rig = [[R_y(yaw), r], [0,
1]]`` with ``R_y(yaw) = [[c, 0, s], [0, 1, 0], [-s, 0, c]]``, so heading 0 faces world ``+z``
and the forward axis is ``(sin yaw, 0, cos yaw)``. A 2D pose puts the rig at world height 0:
the floor is then ``y = -mount_height``. Every point and obstacle of a frame is put in the world
by the paper's equation (1), ``x_i(t) = r(t) + R(t) p_i(t)`` (:func:`points_to_world`).

Odometry files and streams
--------------------------
:func:`read_poses` and :func:`open_poses` read CSV (comma, semicolon, tab or space separated,
``#`` comments) or JSON lines. A CSV header names the columns:

* time: ``t_ns`` (integer nanoseconds) or ``t``/``time``/``timestamp``/``t_s`` (seconds);
* a 2D pose in the world frame: ``x, z, yaw`` (radians; ``yaw_deg`` for degrees);
* a 2D pose in the usual planar odometry convention (ROS REP 103: ``x`` forward, ``y`` to the
  left, ``heading`` counter-clockwise seen from above, radians; ``heading_deg``): ``x, y,
  heading``. It becomes world ``x = -y``, ``z = x``, ``yaw = -heading``;
* a full 3D pose in the world frame: ``x, y, z, qx, qy, qz, qw`` (unit quaternion of
  ``R_world_rig``).

Without a header, 4 columns are ``time, x, y, heading`` (planar odometry) and 8 are ``time, x,
y, z, qx, qy, qz, qw``; a time with a ``.`` or an exponent is in seconds, an integer in
nanoseconds. A JSON line is an object with ``t_ns`` (or ``t`` in seconds) and the same keys,
or ``T_world_rig`` (a 4x4 nested list), or ``position`` and ``orientation`` (``[qx, qy, qz,
qw]``). Poses are interpolated at a frame's time (linearly in position, spherically in
rotation); a frame at a pose's exact time gets that pose's matrix bit for bit.

The local obstacle map
----------------------
:class:`LocalObstacleMap` is a 2D grid on the ground plane around the robot. The points of
every frame's obstacles add evidence to their cells; evidence fades with time (a half-life) and
is cleared along the viewing rays of the frame's points (a ray that passed over a cell lower
than what the cell held proves it empty) and in cells that are in view, not hidden behind
something seen this frame, yet got no point, so an obstacle that moved leaves no ghost.
"""

from __future__ import annotations

import bisect
import json
import math
import os
import re
import stat
import sys
import threading
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Iterable, TextIO

import numpy as np
from numba import njit

from .result import LocateResult

__all__ = [
    "pose_matrix", "odom_pose_matrix", "points_to_world", "quaternion_to_matrix", "matrix_to_quaternion",
    "PoseTrack", "PoseStream", "read_poses", "parse_poses", "open_poses", "PoseError",
    "MapConfig", "LocalObstacleMap",
]


class PoseError(ValueError):
    """An odometry file or line that cannot be read."""


# ---------------------------------------------------------------------- transforms
def pose_matrix(x_m: float, z_m: float, yaw_rad: float, y_m: float = 0.0) -> np.ndarray:
    """``T_world_rig`` (4x4) of a rig at ground-plane ``(x, z)`` (world frame) with heading ``yaw``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    T = np.eye(4)
    T[:3, :3] = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]
    T[:3, 3] = (x_m, y_m, z_m)
    return T


def odom_pose_matrix(x_m: float, y_m: float, heading_rad: float) -> np.ndarray:
    """``T_world_rig`` of a planar odometry pose (``x`` forward, ``y`` left, heading CCW)."""
    return pose_matrix(-y_m, x_m, -heading_rad)


def points_to_world(points_in_rig: np.ndarray, T_world_rig: np.ndarray) -> np.ndarray:
    """The paper's equation (1): ``x_i = r + R p_i``.

    Parameters
    ----------
    points_in_rig : (N, 3) float ndarray
    T_world_rig : (4, 4) float ndarray

    Returns
    -------
    (N, 3) float64 ndarray
        The points in the world frame.
    """
    p = np.asarray(points_in_rig, dtype=np.float64).reshape(-1, 3)
    T = np.asarray(T_world_rig, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"T_world_rig must be (4, 4), got {T.shape}")
    # x R[i, 0] + y R[i, 1] + z R[i, 2] + r[i], in this order (the map's kernel sums alike)
    return p[:, 0:1] * T[:3, 0] + p[:, 1:2] * T[:3, 1] + p[:, 2:3] * T[:3, 2] + T[:3, 3]


def quaternion_to_matrix(q_xyzw) -> np.ndarray:
    """(3, 3) rotation of a quaternion ``(qx, qy, qz, qw)`` (normalised first)."""
    x, y, z, w = (float(v) for v in q_xyzw)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not math.isfinite(n) or n < 1e-9:
        raise PoseError(f"not a rotation quaternion: {q_xyzw!r}")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """``(qx, qy, qz, qw)`` of a (3, 3) rotation, ``qw >= 0``."""
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(min(1.0, d))
    s = math.sin(th)
    return (math.sin((1 - a) * th) / s) * q0 + (math.sin(a * th) / s) * q1


# ---------------------------------------------------------------------- parsing
_TIME_NS = ("t_ns", "time_ns", "timestamp_ns", "stamp_ns")
_TIME_S = ("t", "time", "timestamp", "t_s", "time_s", "stamp")


def _rigid(T: np.ndarray, where: str) -> np.ndarray:
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise PoseError(f"{where}: T_world_rig must be a finite 4x4 matrix")
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9) or not np.allclose(R.T @ R, np.eye(3), atol=1e-5) \
            or np.linalg.det(R) < 0:
        raise PoseError(f"{where}: T_world_rig is not a rigid transform")
    return T


def _time_value(text_or_num, *, seconds: bool | None, where: str) -> int:
    if isinstance(text_or_num, str):
        t = text_or_num.strip()
        if seconds is None:
            seconds = any(c in t for c in ".eE")
        try:
            v = float(t) if seconds else int(t)
        except ValueError:
            raise PoseError(f"{where}: bad time {text_or_num!r}") from None
    else:
        v = text_or_num
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise PoseError(f"{where}: bad time {text_or_num!r}")
        if seconds is None:
            seconds = isinstance(v, float)
    if seconds:
        if not math.isfinite(float(v)):
            raise PoseError(f"{where}: time is not finite")
        return int(round(float(v) * 1e9))
    return int(v)


def _pose_from_fields(d: dict, where: str) -> np.ndarray:
    """``T_world_rig`` from named numbers (lower-case keys)."""
    def num(k):
        try:
            v = float(d[k])
        except (TypeError, ValueError):
            raise PoseError(f"{where}: {k} is not a number: {d[k]!r}") from None
        if not math.isfinite(v):
            raise PoseError(f"{where}: {k} is not finite")
        return v
    keys = set(d)
    if {"qx", "qy", "qz", "qw"} <= keys and {"x", "y", "z"} <= keys:
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix([num("qx"), num("qy"), num("qz"), num("qw")])
        T[:3, 3] = (num("x"), num("y"), num("z"))
        return T
    if "z" in keys and "x" in keys and ({"yaw", "yaw_deg"} & keys):
        yaw = num("yaw") if "yaw" in keys else math.radians(num("yaw_deg"))
        return pose_matrix(num("x"), num("z"), yaw, num("y") if "y" in keys else 0.0)
    if {"x", "y"} <= keys and ({"heading", "heading_deg", "theta", "yaw", "yaw_deg"} & keys):
        for k, deg in (("heading", False), ("heading_deg", True), ("theta", False), ("yaw", False),
                       ("yaw_deg", True)):
            if k in keys:
                h = math.radians(num(k)) if deg else num(k)
                break
        return odom_pose_matrix(num("x"), num("y"), h)
    raise PoseError(f"{where}: no pose: expected x,z,yaw (world), x,y,heading (odometry), "
                    f"x,y,z,qx,qy,qz,qw or T_world_rig; got keys {', '.join(sorted(keys))}")


def _parse_json_line(obj, where: str) -> tuple[int, np.ndarray]:
    if not isinstance(obj, dict):
        raise PoseError(f"{where}: expected a JSON object")
    d = {str(k).lower(): v for k, v in obj.items()}
    t_key = next((k for k in _TIME_NS if k in d), None)
    if t_key is not None:
        t_ns = _time_value(d[t_key], seconds=False, where=where)
    else:
        t_key = next((k for k in _TIME_S if k in d), None)
        if t_key is None:
            raise PoseError(f"{where}: no time (t_ns or t in seconds)")
        t_ns = _time_value(d[t_key], seconds=True, where=where)
    if "t_world_rig" in d:
        try:
            T = np.asarray(d["t_world_rig"], dtype=np.float64)
        except (TypeError, ValueError):
            raise PoseError(f"{where}: T_world_rig is not a 4x4 matrix") from None
        return t_ns, _rigid(T, where)
    if "position" in d and "orientation" in d:
        try:
            p = [float(v) for v in d["position"]]
            q = [float(v) for v in d["orientation"]]
        except (TypeError, ValueError):
            raise PoseError(f"{where}: position/orientation must be lists of numbers") from None
        if len(p) != 3 or len(q) != 4:
            raise PoseError(f"{where}: position needs 3 numbers and orientation 4 (qx, qy, qz, qw)")
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix(q)
        T[:3, 3] = p
        return t_ns, T
    return t_ns, _pose_from_fields(d, where)


_SPLIT = re.compile(r"[,;\t ]+")


class _LineParser:
    """Parses pose lines one at a time (CSV with or without a header, or JSON lines)."""

    def __init__(self, name: str = "poses"):
        self.name = name
        self.header: list[str] | None = None
        self.lineno = 0
        self.seen_data = False

    def feed(self, raw: str) -> tuple[int, np.ndarray] | None:
        self.lineno += 1
        where = f"{self.name}:{self.lineno}"
        line = raw.strip()
        if line.startswith("{"):
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as exc:
                raise PoseError(f"{where}: bad JSON: {exc.msg}") from None
            self.seen_data = True
            return _parse_json_line(obj, where)
        line = line.split("#", 1)[0].strip()
        if not line:
            return None
        cells = [c for c in _SPLIT.split(line) if c]
        if self.header is None and not self.seen_data and not _looks_numeric(cells[0]):
            self.header = [c.strip().lower() for c in cells]
            t_cols = [c for c in self.header if c in _TIME_NS + _TIME_S]
            if not t_cols:
                raise PoseError(f"{where}: the header names no time column (t_ns, or t in seconds)")
            return None
        self.seen_data = True
        if self.header is not None:
            if len(cells) != len(self.header):
                raise PoseError(f"{where}: {len(cells)} fields but the header has {len(self.header)}")
            d = dict(zip(self.header, cells))
            t_key = next((k for k in self.header if k in _TIME_NS), None)
            if t_key is not None:
                t_ns = _time_value(d.pop(t_key), seconds=False, where=where)
            else:
                t_key = next(k for k in self.header if k in _TIME_S)
                t_ns = _time_value(d.pop(t_key), seconds=True, where=where)
            return t_ns, _pose_from_fields(d, where)
        if len(cells) == 4:
            t_ns = _time_value(cells[0], seconds=None, where=where)
            return t_ns, _pose_from_fields(dict(zip(("x", "y", "heading"), cells[1:])), where)
        if len(cells) == 8:
            t_ns = _time_value(cells[0], seconds=None, where=where)
            return t_ns, _pose_from_fields(dict(zip(("x", "y", "z", "qx", "qy", "qz", "qw"), cells[1:])), where)
        raise PoseError(f"{where}: expected 4 fields (time, x, y, heading) or 8 (time, x, y, z, qx, qy, qz, qw) "
                        f"without a header, got {len(cells)}")


def _looks_numeric(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


# ---------------------------------------------------------------------- pose tracks
class PoseTrack:
    """Timestamped poses, interpolated at any time.

    Parameters
    ----------
    max_extrapolation_ns : int
        A time up to this far before the first or after the last pose gets the end pose;
        farther, :meth:`pose_at` returns ``None``.
    """

    def __init__(self, *, max_extrapolation_ns: int = 100_000_000):
        self.max_extrapolation_ns = int(max_extrapolation_ns)
        self._t: list[int] = []
        self._T: list[np.ndarray] = []
        self._q: list[np.ndarray] = []
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._t)

    @property
    def times_ns(self) -> np.ndarray:
        return np.asarray(self._t, dtype=np.int64)

    @property
    def last_time_ns(self) -> int | None:
        return self._t[-1] if self._t else None

    def add(self, t_ns: int, T_world_rig: np.ndarray) -> None:
        """Append a pose; times must increase (an equal time replaces the pose)."""
        T = np.array(T_world_rig, dtype=np.float64)
        t_ns = int(t_ns)
        with self._lock:
            if self._t and t_ns < self._t[-1]:
                raise PoseError(f"pose times must increase: {t_ns} after {self._t[-1]}")
            q = matrix_to_quaternion(T[:3, :3])
            if self._t and t_ns == self._t[-1]:
                self._T[-1], self._q[-1] = T, q
            else:
                self._t.append(t_ns)
                self._T.append(T)
                self._q.append(q)

    def pose_at(self, t_ns: int) -> np.ndarray | None:
        """``T_world_rig`` at ``t_ns`` (a copy), or ``None`` out of range."""
        t_ns = int(t_ns)
        with self._lock:
            n = len(self._t)
            if n == 0:
                return None
            if t_ns <= self._t[0]:
                return self._T[0].copy() if self._t[0] - t_ns <= self.max_extrapolation_ns else None
            if t_ns >= self._t[-1]:
                return self._T[-1].copy() if t_ns - self._t[-1] <= self.max_extrapolation_ns else None
            k = bisect.bisect_right(self._t, t_ns)
            t0, t1 = self._t[k - 1], self._t[k]
            if t_ns == t0:
                return self._T[k - 1].copy()
            a = (t_ns - t0) / (t1 - t0)
            T = np.eye(4)
            T[:3, :3] = quaternion_to_matrix(_slerp(self._q[k - 1], self._q[k], a))
            T[:3, 3] = (1 - a) * self._T[k - 1][:3, 3] + a * self._T[k][:3, 3]
            return T


def parse_poses(lines: Iterable[str], *, name: str = "poses", track: PoseTrack | None = None) -> PoseTrack:
    """Parse pose lines (see the module docstring) into a :class:`PoseTrack`."""
    parser = _LineParser(name)
    track = track if track is not None else PoseTrack()
    for raw in lines:
        got = parser.feed(raw)
        if got is not None:
            try:
                track.add(*got)
            except PoseError as exc:
                raise PoseError(f"{name}:{parser.lineno}: {exc}") from None
    return track


def read_poses(path: str | os.PathLike, **options) -> PoseTrack:
    """Read an odometry file (CSV or JSON lines) into a :class:`PoseTrack`."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PoseError(f"cannot read the pose file {p}: {exc}") from None
    track = parse_poses(text.splitlines(), name=str(p), track=PoseTrack(**options))
    if not len(track):
        raise PoseError(f"{p}: no poses")
    return track


class PoseStream(PoseTrack):
    """Poses read from a stream (a pipe, a socket, stdin) by a background thread as they come.

    :meth:`pose_at` can wait up to ``wait_s`` seconds for a pose at or after the frame's time.
    A line that cannot be parsed ends the stream and is kept in :attr:`error`.
    """

    def __init__(self, stream: TextIO, *, name: str = "poses", wait_s: float = 0.05, **options):
        super().__init__(**options)
        self.name = name
        self.wait_s = float(wait_s)
        self.error: PoseError | None = None
        self._cond = threading.Condition()
        self._done = False
        self._parser = _LineParser(name)
        self._thread = threading.Thread(target=self._read, args=(stream,), name="quorumstereo-poses", daemon=True)
        self._thread.start()

    def _read(self, stream: TextIO) -> None:
        try:
            for raw in stream:
                got = self._parser.feed(raw)
                if got is not None:
                    self.add(*got)
                    with self._cond:
                        self._cond.notify_all()
        except PoseError as exc:
            self.error = exc
        except (OSError, ValueError) as exc:  # closed stream
            self.error = PoseError(f"{self.name}: {exc}")
        finally:
            with self._cond:
                self._done = True
                self._cond.notify_all()

    @property
    def finished(self) -> bool:
        return self._done

    def pose_at(self, t_ns: int) -> np.ndarray | None:
        if self.wait_s > 0:
            with self._cond:
                self._cond.wait_for(lambda: self._done or (self.last_time_ns is not None
                                                           and self.last_time_ns >= t_ns), timeout=self.wait_s)
        return super().pose_at(t_ns)


def open_poses(spec: str | os.PathLike, *, follow: bool | None = None, **options) -> PoseTrack:
    """Open odometry: ``-`` (stdin), a FIFO or, with ``follow``, any file, as a :class:`PoseStream`;
    otherwise a regular file read at once (:func:`read_poses`)."""
    if str(spec) == "-":
        return PoseStream(sys.stdin, name="stdin", **options)
    p = Path(spec)
    if not p.exists():
        raise PoseError(f"pose file not found: {p}")
    is_fifo = stat.S_ISFIFO(p.stat().st_mode)
    if follow or is_fifo:
        return PoseStream(open(p, encoding="utf-8"), name=str(p), **options)
    return read_poses(p, **{k: v for k, v in options.items() if k == "max_extrapolation_ns"})


# ---------------------------------------------------------------------- the map
@dataclass(frozen=True)
class MapConfig:
    """Configuration of :class:`LocalObstacleMap`.

    Parameters
    ----------
    resolution_m : float
        Side of a cell.
    size_m : float
        Side of the square map, centred on the robot (it scrolls as the robot moves).
    half_life_s : float
        Evidence halves in this time when nothing confirms it.
    decay_per_frame : float
        Extra factor applied every frame (1: none).
    hit_weight : float
        Evidence added to a cell per obstacle point.
    max_evidence : float
        Cap of a cell's evidence.
    occupied_threshold : float
        Evidence that makes a cell occupied.
    free_factor : float
        Factor applied to a cell a viewing ray passed through, lower than what it held.
    miss_factor : float
        Factor applied to an occupied cell that is in view, not hidden behind anything seen
        this frame, yet got no point.
    clear_margin_m : float
        Rays clear cells up to this far short of their point.
    border_margin_px : float
        A cell counts as in view when it projects at least this far inside the image.
    """

    resolution_m: float = 0.1
    size_m: float = 12.0
    half_life_s: float = 1.0
    decay_per_frame: float = 1.0
    hit_weight: float = 1.0
    max_evidence: float = 6.0
    occupied_threshold: float = 1.5
    free_factor: float = 0.5
    miss_factor: float = 0.75
    clear_margin_m: float = 0.15
    border_margin_px: float = 28.0

    def __post_init__(self) -> None:
        for n in ("resolution_m", "size_m", "half_life_s", "hit_weight", "max_evidence", "occupied_threshold"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{n} must be a positive number; got {v!r}")
        for n in ("decay_per_frame", "free_factor", "miss_factor"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and 0 <= v <= 1):
                raise ValueError(f"{n} must be in [0, 1]; got {v!r}")
        for n in ("clear_margin_m", "border_margin_px"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{n} must be a non-negative number; got {v!r}")
        if self.size_m / self.resolution_m > 4096:
            raise ValueError("size_m / resolution_m must be at most 4096 cells")

    def replace(self, **changes) -> "MapConfig":
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ValueError(f"unknown MapConfig fields: {', '.join(sorted(unknown))}")
        return replace(self, **changes)


def _shift_grid(grid: np.ndarray, sx: int, sz: int) -> None:
    """Move a ``[iz, ix]`` grid's contents in place for an origin moved by ``(sx, sz)`` cells:
    ``grid[iz, ix]`` becomes what ``grid[iz + sz, ix + sx]`` held, zero where that is off the grid."""
    n_z, n_x = grid.shape
    moved = np.zeros_like(grid)
    src = grid[max(0, sz):n_z + min(0, sz), max(0, sx):n_x + min(0, sx)]
    moved[max(0, -sz):max(0, -sz) + src.shape[0], max(0, -sx):max(0, -sx) + src.shape[1]] = src
    grid[...] = moved


#: Samples of a viewing ray that :func:`_clear_rays` computes at a time (the columns of its scratch).
_RAY_CHUNK = 64


@njit(cache=True, nogil=True)
def _clear_rays(xz, height, cam_x, cam_z, h_cam, ox, oz, res, margin, top_m, cleared, scratch):
    """Mark in ``cleared`` ``(n, n)`` the cells a viewing ray passes under the top of.

    Each ray runs from the camera ``(cam_x, cam_z)`` at height ``h_cam`` above the floor to a
    point ``xz[k]`` (world ``x``, ``z``) at ``height[k]``, sampled every half cell up to
    ``margin`` before the point; a sample clears its cell when it passes below the cell's top
    ``top_m`` plus 5 cm (a ray over a low obstacle does not clear it). ``(ox, oz)``: the world
    corner of cell ``(0, 0)``, ``res`` the cell size. ``scratch`` is a ``(3, C)`` float64
    work array: the samples of a ray are taken ``C`` at a time, their cells and heights first
    (a loop the compiler vectorises), then the test against ``top_m``.

    Sample ``s`` of ray ``k`` is at the fraction ``f = s * step / max(length, 1e-9)`` of
    the ray (``step = res / 2``, ``length`` its ground length), for ``s = 1, 2, ...`` up to
    the longest ray's ``ceil(length / step)`` while ``f * length <= length - margin``;
    ``f * length`` grows with ``s``, so the last sample is found first and the loop over the
    samples has no exit test.
    """
    n = cleared.shape[0]
    chunk = scratch.shape[1]
    step = 0.5 * res
    longest = step
    for k in range(xz.shape[0]):
        longest = max(longest, math.hypot(xz[k, 0] - cam_x, xz[k, 1] - cam_z))
    n_s = int(math.ceil(longest / step))
    slack = np.float32(0.05)
    for k in range(xz.shape[0]):
        dx = xz[k, 0] - cam_x
        dz = xz[k, 1] - cam_z
        dh = height[k] - h_cam
        length = math.hypot(dx, dz)
        den = max(length, 1e-9)
        lim = length - margin
        # the last sample: a guess, then exactly (the samples up to it are the ones with f * length <= lim)
        last = int(min(float(n_s), max(0.0, math.floor(lim / step))))
        while last < n_s and not ((last + 1) * step) / den * length > lim:
            last += 1
        while last > 0 and ((last * step) / den) * length > lim:
            last -= 1
        for s0 in range(1, last + 1, chunk):
            cnt = min(chunk, last + 1 - s0)
            for i in range(cnt):
                f = ((s0 + i) * step) / den
                scratch[0, i] = math.floor((cam_x + f * dx - ox) / res)
                scratch[1, i] = math.floor((cam_z + f * dz - oz) / res)
                scratch[2, i] = h_cam + f * dh
            for i in range(cnt):
                cx = scratch[0, i]
                cz = scratch[1, i]
                if 0 <= cx < n and 0 <= cz < n:
                    ix = int(cx)
                    iz = int(cz)
                    if scratch[2, i] <= np.float32(top_m[iz, ix] + slack):
                        cleared[iz, ix] = True


@njit(cache=True, nogil=True)
def _world_rows(pts, obstacle, T, finite, pw, ob):
    """The finite rows of ``pts`` (rig frame), into the world by ``T`` (the paper's equation
    (1), :func:`points_to_world`'s arithmetic), in order: ``pw[:count]`` and their obstacle
    ids ``ob[:count]``. ``finite[k]``: whether row ``k`` is all finite. Returns ``count``."""
    count = 0
    for k in range(pts.shape[0]):
        x, y, z = pts[k, 0], pts[k, 1], pts[k, 2]
        ok = math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
        finite[k] = ok
        if ok:
            for i in range(3):
                pw[count, i] = x * T[i, 0] + y * T[i, 1] + z * T[i, 2] + T[i, 3]
            ob[count] = obstacle[k]
            count += 1
    return count


@njit(cache=True, nogil=True)
def _put_candidate(k, iz, ix, floor_y, ox, oz, res, top_m, cand, cw):
    """Row ``k`` of the miss candidates: cell ``iz * n + ix`` and the world point at its centre,
    half way up what it held (world ``x``, ``y``, ``z``)."""
    cand[k] = iz * top_m.shape[1] + ix
    cw[k, 0] = ox + (ix + 0.5) * res
    cw[k, 1] = floor_y + np.float32(0.5) * top_m[iz, ix]
    cw[k, 2] = oz + (iz + 0.5) * res


@njit(cache=True, nogil=True)
def _add_points(pw, obstacle, floor_y, cam_x, cam_z, h_cam, ox, oz, res, margin, fade, hit_weight, max_evidence,
                free_factor, miss_threshold, keep_top, evidence, top_m, hit, cleared, xz, height, ray_scratch,
                cand, cw):
    """A frame's points into the grid: fading, hits, cap, ray clearing, and the miss candidates.

    In order: ``evidence *= fade``; each obstacle point adds ``hit_weight`` to its cell and
    raises the cell's ``top_m`` to its height; evidence is capped at ``max_evidence``; the
    cells a ray clears (:func:`_clear_rays`) that got no point are multiplied by
    ``free_factor``. A cell neither hit nor cleared whose evidence reaches ``miss_threshold``
    is a miss candidate: its flat index and world centre (:func:`_put_candidate`) go into
    ``cand`` and ``cw`` while they have room, in row-major order. Every other cell's ``top_m``
    is reset to 0 where its evidence is below ``keep_top`` (the candidates' is, after their
    misses, by :func:`_apply_misses`). The float32 arithmetic is numpy's: ``fade`` to
    ``keep_top`` are float32 (the comparisons too).

    Parameters
    ----------
    pw : (N, 3) float64 ndarray
        The frame's points in the world frame.
    obstacle : (N,) int ndarray
        The points' obstacle ids (an obstacle point has one ``>= 0``).
    floor_y, cam_x, cam_z, h_cam : float
        World height of the floor, world ``(x, z)`` of the camera, its height above the floor.
    ox, oz, res : float
        World corner of cell ``(0, 0)`` and cell side.
    margin : float
        ``clear_margin_m``.
    fade, hit_weight, max_evidence, free_factor, miss_threshold, keep_top : float32
    evidence, top_m : (n, n) float32 ndarray
        The map, updated in place.
    hit, cleared : (n, n) bool ndarray
        Out: the cells that got a point, and those a ray passed under the top of.
    xz : (M >= N, 2) float64 ndarray, height : (M,) float64 ndarray
        Out: the points' world ``(x, z)`` and heights above the floor.
    ray_scratch : (3, C) float64 ndarray
        Scratch of :func:`_clear_rays`.
    cand : (K,) int64 ndarray, cw : (K, 3) float64 ndarray
        Out: the first ``K`` miss candidates.

    Returns
    -------
    int
        The number of miss candidates (more than ``K``: list them with :func:`_list_candidates`).
    """
    n = evidence.shape[0]
    for iz in range(n):
        for ix in range(n):
            evidence[iz, ix] *= fade
            hit[iz, ix] = False
            cleared[iz, ix] = False
    m = pw.shape[0]
    for k in range(m):
        xz[k, 0] = pw[k, 0]
        xz[k, 1] = pw[k, 2]
        height[k] = pw[k, 1] - floor_y
        if obstacle[k] >= 0:
            cx = math.floor((pw[k, 0] - ox) / res)
            cz = math.floor((pw[k, 2] - oz) / res)
            if 0 <= cx < n and 0 <= cz < n:
                ix, iz = int(cx), int(cz)
                evidence[iz, ix] += hit_weight
                h = np.float32(height[k])
                t = top_m[iz, ix]
                if t == t and not t > h:  # as np.maximum: NaN stays, a tie takes the new value
                    top_m[iz, ix] = h
                hit[iz, ix] = True
    if m:
        _clear_rays(xz[:m], height[:m], cam_x, cam_z, h_cam, ox, oz, res, margin, top_m, cleared, ray_scratch)
    count = 0
    for iz in range(n):
        row = 0
        for ix in range(n):  # no branches: vectorised
            e = evidence[iz, ix]
            e = max_evidence if e > max_evidence else e
            free = cleared[iz, ix] and not hit[iz, ix]
            is_cand = not hit[iz, ix] and not cleared[iz, ix] and e >= miss_threshold
            e = e * free_factor if free else e
            evidence[iz, ix] = e
            top_m[iz, ix] = np.float32(0.0) if e < keep_top and not is_cand else top_m[iz, ix]
            row += is_cand
        if row:
            for ix in range(n):
                if not hit[iz, ix] and not cleared[iz, ix] and evidence[iz, ix] >= miss_threshold:
                    if count < cand.shape[0]:
                        _put_candidate(count, iz, ix, floor_y, ox, oz, res, top_m, cand, cw)
                    count += 1
    return count


@njit(cache=True, nogil=True)
def _list_candidates(evidence, hit, cleared, miss_threshold, floor_y, ox, oz, res, top_m, cand, cw):
    """All the miss candidates :func:`_add_points` counted, after it (``cand`` and ``cw`` have room)."""
    n = evidence.shape[0]
    count = 0
    for iz in range(n):
        for ix in range(n):
            if not hit[iz, ix] and not cleared[iz, ix] and evidence[iz, ix] >= miss_threshold:
                _put_candidate(count, iz, ix, floor_y, ox, oz, res, top_m, cand, cw)
                count += 1
    return count


@njit(cache=True, nogil=True)
def _apply_misses(cand, cr, pts, puv, finite, z_lo, z_hi, use_x, x_lo, x_hi, fx, fy, cx0, cy0, cx1, cy1, half_b,
                  u_max, v_max, border, half, hide_dz, miss_factor, keep_top, evidence, top_m):
    """Fade the miss candidates in view and not hidden; then reset their ``top_m`` if faint.

    Candidate ``k`` is cell ``cand[k]`` (flat index), ``cr[k]`` its :func:`_put_candidate`
    point in the rig frame. It is in view when ``z_lo < z < z_hi``, ``x_lo < x < x_hi`` (if
    ``use_x``) and it projects (:meth:`~quorumstereo.rig.StereoRig.project` and
    :meth:`~quorumstereo.rig.StereoRig.project_right`; ``half_b`` is half the baseline) at
    least ``border`` px inside both images (``u <= u_max``, ``v <= v_max``). It is hidden when
    a finite point ``pts[j]`` (rig frame, left pixel ``puv[j]``) nearer than ``z - hide_dz``
    falls, with 2 px to spare, in the cell's picture: ``x +- half`` wide, and from the floor to
    the top of what the cell held (``top_m``) high. One in view and not hidden gets
    ``evidence *= miss_factor``; then ``top_m = 0`` where evidence is below ``keep_top``.
    """
    n = evidence.shape[1]
    for k in range(cand.shape[0]):
        iz = cand[k] // n
        ix = cand[k] - iz * n
        x, y, z = cr[k, 0], cr[k, 1], cr[k, 2]
        # z == 0 passes only if z_lo < 0: the projections are then infinite or NaN, out of view
        seen = z > z_lo and z < z_hi and z != 0.0
        if seen:
            u = fx * (x + half_b) / z + cx0
            v = cy0 - fy * y / z
            ur = fx * (x - half_b) / z + cx1
            vr = cy1 - fy * y / z
            seen = (border <= u <= u_max and border <= v <= v_max
                    and border <= ur <= u_max and border <= vr <= v_max)
        if seen and use_x:
            seen = x_lo < x < x_hi
        if seen:
            zc = z if z >= 1e-3 else 1e-3
            u0 = fx * (x - half + half_b) / zc + cx0 - 2
            u1 = fx * (x + half + half_b) / zc + cx0 + 2
            ht = np.float32(0.5) * top_m[iz, ix]
            v0 = cy0 - fy * (y + ht) / zc - 2
            v1 = cy0 - fy * (y - ht) / zc + 2
            z_near = zc - hide_dz
            for j in range(pts.shape[0]):
                if (finite[j] and u0 <= puv[j, 0] <= u1 and v0 <= puv[j, 1] <= v1
                        and pts[j, 2] < z_near):
                    seen = False
                    break
        if seen:
            evidence[iz, ix] *= miss_factor
        if evidence[iz, ix] < keep_top:
            top_m[iz, ix] = 0.0


@njit(cache=True, nogil=True)
def _misses(n_cand, cand, cw, cr, T, pts, puv, finite, res, miss_factor, keep_top, z_lo, z_hi, use_x, x_lo, x_hi,
            fx, fy, cx0, cy0, cx1, cy1, half_b, u_max, v_max, border, evidence, top_m):
    """The first ``n_cand`` miss candidates (``cand``, their world points ``cw``) into the rig
    frame of ``T`` (``cr``, scratch: ``(cw - r) @ R`` summed in that order), then
    :func:`_apply_misses` on them: cells of ``res`` (half of it either side), hidden behind
    points nearer by ``1.5 res`` (the other arguments are its own)."""
    for k in range(n_cand):
        for j in range(3):
            cr[k, j] = (cw[k, 0] - T[0, 3]) * T[0, j] + (cw[k, 1] - T[1, 3]) * T[1, j] + (cw[k, 2] - T[2, 3]) * T[2, j]
    _apply_misses(cand[:n_cand], cr[:n_cand], pts, puv, finite, z_lo, z_hi, use_x, x_lo, x_hi, fx, fy, cx0, cy0, cx1,
                  cy1, half_b, u_max, v_max, border, 0.5 * res, 1.5 * res, miss_factor, keep_top, evidence, top_m)


@njit(cache=True, nogil=True)
def _map_frame(pts, obstacle, puv, T, floor_y, h_cam, ox, oz, fade, res, margin, hit_weight, max_evidence,
               free_factor, miss_threshold, keep_top, miss_factor, z_lo, z_hi, use_x, x_lo, x_hi, fx, fy, cx0, cy0,
               cx1, cy1, half_b, u_max, v_max, border, evidence, top_m, hit, cleared, finite, pw, ob, xz, height,
               ray_scratch, cand, cw, cr):
    """A frame into the map in one call (each call costs tens of microseconds on the cold
    caches a stream's frame starts with): :func:`_world_rows` of the frame's rig-frame points
    ``pts`` by the pose ``T``, :func:`_add_points` of them, and, when the miss candidates fit in
    ``cand``, :func:`_misses`. ``res`` to ``miss_factor``: :func:`_config_args`; ``z_lo`` to
    ``border``: :func:`_view_args`. Returns the number of candidates: more than ``cand`` holds,
    and the caller lists them (:func:`_list_candidates`) and applies their misses (:func:`_misses`)."""
    m = _world_rows(pts, obstacle, T, finite, pw, ob)
    n_cand = _add_points(pw[:m], ob[:m], floor_y, T[0, 3], T[2, 3], h_cam, ox, oz, res, margin, fade, hit_weight,
                         max_evidence, free_factor, miss_threshold, keep_top, evidence, top_m, hit, cleared, xz,
                         height, ray_scratch, cand, cw)
    if 0 < n_cand <= cand.shape[0]:
        _misses(n_cand, cand, cw, cr, T, pts, puv, finite, res, miss_factor, keep_top, z_lo, z_hi, use_x, x_lo, x_hi,
                fx, fy, cx0, cy0, cx1, cy1, half_b, u_max, v_max, border, evidence, top_m)
    return n_cand


def _config_args(cfg: MapConfig) -> tuple:
    """What :func:`_map_frame` takes of the configuration: ``(res, clear_margin, hit_weight,
    max_evidence, free_factor, miss_threshold, keep_top, miss_factor)``, the last six float32
    (numpy's float32 arithmetic and comparisons on the float32 grid)."""
    f32 = np.float32
    return (float(cfg.resolution_m), float(cfg.clear_margin_m), f32(cfg.hit_weight), f32(cfg.max_evidence),
            f32(cfg.free_factor), f32(0.5 * cfg.occupied_threshold), f32(0.05), f32(cfg.miss_factor))


def _view_args(rig, volume, cfg: MapConfig) -> tuple:
    """What :func:`_misses` needs of the view: the volume's depth (and side) limits, the rig's
    intrinsics, half its baseline, and the in-view box of the images."""
    z_lo, z_hi = volume.z_m
    x_m = volume.x_m
    m = float(cfg.border_margin_px)
    return (float(z_lo), float(z_hi - cfg.resolution_m), x_m is not None,
            float(x_m[0]) if x_m is not None else 0.0, float(x_m[1]) if x_m is not None else 0.0,
            rig.fx, rig.fy, rig.cx0, rig.cy0, rig.cx1, rig.cy1, 0.5 * rig.baseline_m,
            float(rig.width - 1 - m), float(rig.height - 1 - m), m)


class LocalObstacleMap:
    """A 2D evidence grid on the world's ground plane (``x``, ``z``) around the robot.

    Cells are indexed ``[iz, ix]``; cell ``(ix, iz)`` covers ``x`` in ``origin_x + res * [ix, ix
    + 1)`` and likewise ``z``. Each cell holds its evidence and the height above the floor of
    the highest point it received (what a ray must pass under to prove the cell empty).

    Parameters
    ----------
    config : MapConfig, optional
    mount_height_m : float, optional
        Height of the rig above the floor; default the result's rig's (needed to know the
        floor: the floor is at the rig's world height minus it).
    """

    def __init__(self, config: MapConfig | None = None, *, mount_height_m: float | None = None):
        self.config = config or MapConfig()
        if not isinstance(self.config, MapConfig):
            raise TypeError(f"config must be a MapConfig, got {type(self.config).__name__}")
        self.mount_height_m = mount_height_m
        n = int(round(self.config.size_m / self.config.resolution_m))
        self.n = n
        self.evidence = np.zeros((n, n), np.float32)
        self.top_m = np.zeros((n, n), np.float32)
        self.origin = None  # world (x, z) of the corner of cell (0, 0)
        self._last_t: int | None = None
        self.frames = 0
        # scratch of update(), kept between frames
        self._hit = np.zeros((n, n), bool)
        self._cleared = np.zeros((n, n), bool)
        self._finite, self._pw, self._ob = np.empty(256, bool), np.empty((256, 3)), np.empty(256, np.int64)
        self._xz, self._height = np.empty((256, 2)), np.empty(256)
        self._ray_scratch = np.empty((3, _RAY_CHUNK))
        self._cand = np.empty(4 * n, np.int64)
        self._cw, self._cr = np.empty((4 * n, 3)), np.empty((4 * n, 3))
        self._view_of = self._view = None  # (rig, volume) and what _view_args made of them
        self._consts = _config_args(self.config)
        from .warmup import warm_up

        warm_up()  # the kernels now, not when the first obstacle appears (quorumstereo.warmup)

    # -- geometry
    def _cells(self, xz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        res = self.config.resolution_m
        ix = np.floor((xz[:, 0] - self.origin[0]) / res).astype(np.int64)
        iz = np.floor((xz[:, 1] - self.origin[1]) / res).astype(np.int64)
        ok = (ix >= 0) & (ix < self.n) & (iz >= 0) & (iz < self.n)
        return ix, iz, ok

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World ``x`` (n,) and ``z`` (n,) of the cell centres along each axis."""
        res = self.config.resolution_m
        c = (np.arange(self.n) + 0.5) * res
        return self.origin[0] + c, self.origin[1] + c

    def _recentre(self, x: float, z: float) -> None:
        res = self.config.resolution_m
        half = 0.5 * self.n * res
        if self.origin is None:
            self.origin = np.array([math.floor((x - half) / res) * res, math.floor((z - half) / res) * res])
            return
        cx, cz = self.origin[0] + half, self.origin[1] + half
        if abs(x - cx) < 0.25 * self.n * res and abs(z - cz) < 0.25 * self.n * res:
            return
        sx = int(round((x - cx) / res))
        sz = int(round((z - cz) / res))
        for arr in (self.evidence, self.top_m):
            _shift_grid(arr, sx, sz)
        self.origin = self.origin + np.array([sx * res, sz * res])

    # -- update
    def update(self, result: LocateResult, T_world_rig: np.ndarray, t_ns: int | None = None) -> None:
        """Add one frame: its obstacle points, rays and misses.

        Parameters
        ----------
        result : LocateResult
        T_world_rig : (4, 4) float ndarray
            Pose of the rig at the frame.
        t_ns : int, optional
            Frame time; the half-life decay needs it (without it only ``decay_per_frame`` applies).
        """
        cfg = self.config
        T = np.ascontiguousarray(T_world_rig, dtype=np.float64)
        # (np.isfinite(T).all() costs tens of microseconds on the cold caches of a stream's frame)
        if T.shape != (4, 4) or not all(map(math.isfinite, T.ravel().tolist())):
            raise ValueError("T_world_rig must be a finite (4, 4) matrix")
        h_cam = self.mount_height_m if self.mount_height_m is not None else result.rig.mount_height_m
        if h_cam is None:
            raise ValueError("the map needs the rig's mount height (to know where the floor is)")
        floor_y = T[1, 3] - h_cam
        cam = T[:3, 3]
        self._recentre(cam[0], cam[2])
        # fading
        factor = cfg.decay_per_frame
        if t_ns is not None and self._last_t is not None and t_ns > self._last_t:
            factor *= 0.5 ** ((t_ns - self._last_t) * 1e-9 / cfg.half_life_s)
        if t_ns is not None:
            self._last_t = int(t_ns)
        self.frames += 1

        pts = np.ascontiguousarray(result.points, dtype=np.float64).reshape(-1, 3)
        n_rows = pts.shape[0]
        if self._finite.shape[0] < n_rows:
            k = 2 * n_rows
            self._finite, self._pw, self._ob = np.empty(k, bool), np.empty((k, 3)), np.empty(k, np.int64)
            self._xz, self._height = np.empty((k, 2)), np.empty(k)
        obstacle = np.ascontiguousarray(result.obstacle, dtype=np.int64)
        puv = np.ascontiguousarray(result.uv, dtype=np.float64)
        ox, oz = float(self.origin[0]), float(self.origin[1])
        if self._view_of != (result.rig, result.volume):  # the view's numbers, kept while it stays
            self._view_of, self._view = (result.rig, result.volume), _view_args(result.rig, result.volume, cfg)
        consts = self._consts
        finite = self._finite[:n_rows]
        n_cand = _map_frame(pts, obstacle, puv, T, float(floor_y), float(h_cam), ox, oz, np.float32(factor), *consts,
                            *self._view, self.evidence, self.top_m, self._hit, self._cleared, finite, self._pw,
                            self._ob, self._xz, self._height, self._ray_scratch, self._cand, self._cw, self._cr)
        if n_cand > self._cand.shape[0]:  # more miss candidates than the lists held: list them all
            k = 2 * n_cand
            self._cand, self._cw, self._cr = np.empty(k, np.int64), np.empty((k, 3)), np.empty((k, 3))
            res, miss_threshold, keep_top, miss_factor = consts[0], consts[5], consts[6], consts[7]
            _list_candidates(self.evidence, self._hit, self._cleared, miss_threshold, float(floor_y), ox, oz, res,
                             self.top_m, self._cand, self._cw)
            _misses(n_cand, self._cand, self._cw, self._cr, T, pts, puv, finite, res, miss_factor, keep_top,
                    *self._view, self.evidence, self.top_m)

    # -- queries
    def occupied_mask(self) -> np.ndarray:
        """(n, n) bool: cells whose evidence reaches the threshold."""
        return self.evidence >= self.config.occupied_threshold

    def occupied(self) -> np.ndarray:
        """(K, 2) world ``(x, z)`` of the occupied cells' centres."""
        if self.origin is None:
            return np.zeros((0, 2))
        iz, ix = np.nonzero(self.occupied_mask())
        xs, zs = self.cell_centres()
        return np.stack([xs[ix], zs[iz]], axis=1)

    def value_at(self, x_m: float, z_m: float) -> float:
        """Evidence of the cell holding world ``(x, z)`` (0 outside the map)."""
        if self.origin is None:
            return 0.0
        ix, iz, ok = self._cells(np.array([[x_m, z_m]]))
        return float(self.evidence[iz[0], ix[0]]) if ok[0] else 0.0

    def occupied_near(self, x_m: float, z_m: float, radius_m: float) -> bool:
        """Whether any occupied cell centre lies within ``radius_m`` of world ``(x, z)``."""
        occ = self.occupied()
        return bool(occ.size and np.any(np.hypot(occ[:, 0] - x_m, occ[:, 1] - z_m) <= radius_m))

    def to_dict(self, *, max_cells: int = 2000) -> dict:
        """JSON-ready summary: the occupied cells (world ``x``, ``z``, evidence), nearest... first."""
        occ = self.occupied_mask()
        out = {"resolution_m": self.config.resolution_m, "occupied": int(occ.sum()), "cells": []}
        if self.origin is None or not occ.any():
            return out
        iz, ix = np.nonzero(occ)
        xs, zs = self.cell_centres()
        ev = self.evidence[iz, ix]
        order = np.argsort(-ev, kind="stable")[:max_cells]
        out["cells"] = [[round(float(xs[ix[k]]), 3), round(float(zs[iz[k]]), 3), round(float(ev[k]), 2)]
                        for k in order]
        return out

    def to_image(self, *, scale_px: int = 4, T_world_rig: np.ndarray | None = None) -> np.ndarray:
        """Top view of the map, ``(n * scale, n * scale, 3)`` uint8 BGR: ``x`` right, ``z`` up,
        evidence dark, the robot (if its pose is given) as a red dot with its heading."""
        import cv2

        v = np.clip(self.evidence / self.config.max_evidence, 0, 1)
        img = (255 * (1.0 - v))[::-1].astype(np.uint8)
        img = cv2.resize(img, (self.n * scale_px, self.n * scale_px), interpolation=cv2.INTER_NEAREST)
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if T_world_rig is not None and self.origin is not None:
            T = np.asarray(T_world_rig, dtype=np.float64)
            res = self.config.resolution_m

            def px(x, z):
                return (int(round((x - self.origin[0]) / res * scale_px)),
                        int(round((self.n - (z - self.origin[1]) / res) * scale_px)))
            p0 = px(T[0, 3], T[2, 3])
            p1 = px(T[0, 3] + 0.5 * T[0, 2], T[2, 3] + 0.5 * T[2, 2])
            cv2.line(img, p0, p1, (0, 0, 220), max(1, scale_px // 2))
            cv2.circle(img, p0, max(2, scale_px), (0, 0, 220), -1)
        return img
