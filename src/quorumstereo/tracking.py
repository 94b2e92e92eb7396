"""Obstacles tracked over time: ids that persist, velocities, hysteresis.

:class:`ObstacleTracker` takes the obstacles of each frame's
:class:`~quorumstereo.result.LocateResult` (from :meth:`quorumstereo.Locator.update`) and
keeps a track per physical obstacle:

* **position**: each obstacle is measured at its *front point*, rig frame ``(median x, median y,
  nearest forward distance)`` of its points, and, when the rig's pose ``T_world_rig`` is given,
  put in the world frame by the paper's equation (1), ``x = r + R p``. A constant-velocity
  Kalman filter on the ground plane (``x``, ``z``; white-noise acceleration) smooths it and
  estimates the velocity (world frame with poses, else the rig frame: relative velocity);
* **association**: tracks are predicted to the frame's time and matched to the measurements
  nearest first within a gate (``gate_m``, widened by the prediction's uncertainty); a
  measurement whose footprint touches the one a track took (a fragment of the same obstacle)
  is folded into it;
* **hysteresis**: a new measurement starts a *tentative* track (``id = -1``), *confirmed* (and
  given the next id) after ``confirm_hits`` hits, or at once by a hit of ``confirm_points``
  points or more (16: an obstacle seen large at first sight; the largest phantom obstacle on
  the dev scene sets, seeds 97-99, had 9 points); a confirmed track that misses a frame is
  *lost* (still reported, coasting on its prediction) and is deleted after more than
  ``max_misses`` consecutive misses; a tentative one after ``tentative_max_misses``;
* **cut by a side border**: what a side border of the stereo view leaves of an obstacle is a
  sliver that shrinks as it slides out (or grows as it comes in), so its median ``x`` slides
  too and its nearest point can jump from one face to another. A cut measurement is placed
  laterally by its edge away from the border (its 10th or 90th ``x`` percentile, at the offset
  the obstacle showed when last seen uncut, or first seen); and the step into it gets
  ``cut_accel_factor`` times the acceleration noise, so the velocity learnt meanwhile is
  neither trusted nor kept long;
* **partial measurements**: a measurement with fewer than a quarter of the points a track
  usually has (a running mean) is a part of the obstacle, and its noise is scaled by how
  few: a sliver left at a border, another face;
* **robust update**: a measurement of a confirmed track whose normalised innovation exceeds 9
  (3 sigma) has its noise scaled up by the excess: the colony may find another face of an
  obstacle (the side of a box, deeper than its front, once the front has left the view), and
  that must not be taken for motion;
* **out of view**: a miss only counts as one when the track could have been seen. The points
  it was seen at over its last hits, moved with its prediction (and the rig's pose), are
  projected into both images; when fewer than ``in_view_share`` of them land where the colony
  can match (inside both images by ``border_margin_px``, inside the search volume), or when
  it was last seen cut by the side border of the stereo view, the track has left the stereo
  view (an obstacle the robot drives past, whose measured face slides out at the side while
  the rest of it may still be in one camera's view) and coasts, still ``lost`` and marked
  ``in_view = False``, for up to ``max_misses_out_of_view`` frames. An obstacle taken away in
  the middle of the view is still dropped after ``max_misses``.

The tracks live in arrays, a row each, and a frame is one compiled call that does all of the
above (:func:`_track_frame`): a stream frame's tracking costs about 0.1 ms (0.2-0.3 ms as Python
objects and small numpy products, session 24), and a robot's loop pays it every frame.

:func:`score_tracking` scores tracks against the ground truth of a rendered sequence
(:mod:`quorumstereo.sequences`): nearest-distance error, id persistence, detection latency,
velocity error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Iterable, Sequence

import numpy as np
from numba import njit

from .result import LocateResult

__all__ = ["TrackerConfig", "Track", "ObstacleTracker", "TRACK_STATES", "TrackingScore", "score_tracking",
           "match_tracks_to_truth", "share_in_view"]

TRACK_STATES = ("tentative", "confirmed", "lost")
_VIEW_POINTS = 64  # points kept per hit for the in-view test
_EDGE_MIN_POINTS = 10  # an uncut measurement with this many points gives a track its edge offsets
_NIS_MAX = 9.0  # normalised innovation beyond which a measurement's noise is scaled up
_PARTIAL_SHARE = 0.25  # a measurement with fewer than this share of a track's usual points is partial
_N_TYPICAL_RATE = 0.3  # rate of the running mean of a track's point counts...
_N_TYPICAL_RATE_PARTIAL = 0.05  # ... and after a partial measurement (an obstacle seen in part for
#                                 long, a second or so, is taken as it is now seen)


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _vec(a) -> list | None:
    if a is None:
        return None
    return [_num(x) for x in np.asarray(a, dtype=np.float64).reshape(-1)]


@dataclass(frozen=True)
class TrackerConfig:
    """Configuration of :class:`ObstacleTracker`.

    Parameters
    ----------
    confirm_hits : int
        Hits that confirm a tentative track.
    confirm_points : int or None
        A hit with at least this many points confirms a tentative track at once: strong
        evidence needs no second frame (``None``: only ``confirm_hits`` confirm).
    max_misses : int
        A confirmed track is deleted after more than this many consecutive missed frames
        in which it was predicted in the stereo view (reported as ``lost`` meanwhile).
    max_misses_out_of_view : int
        ... and after more than this many consecutive missed frames in all (frames where it
        was predicted outside the stereo view included).
    in_view_share : float
        Share of the points a track was seen at over its last ``view_memory_hits`` hits, moved
        with its prediction, that must project inside the matchable part of both images for a
        missed frame to count against ``max_misses``.
    view_memory_hits : int
        See ``in_view_share`` (more than one: the last glimpse of an obstacle leaving the view
        is often a few points on a sliver of it that the colony then no longer finds).
    tentative_max_misses : int
        A tentative track is deleted after more than this many consecutive misses.
    gate_m : float
        Least association gate: distance on the ground plane from a track's predicted front
        point to a measurement, metres.
    gate_sigma : float
        The gate also reaches this many standard deviations of the prediction...
    gate_max_m : float
        ... but never further than this, metres (a track that coasted long, out of view, has
        a wide prediction; it must not take a new obstacle that comes into view elsewhere).
    merge_gap_m : float
        A second measurement whose ground-plane footprint lies within this gap of the one a
        track took is a fragment of the same obstacle and is folded into it.
    accel_sigma_mps2 : float
        Acceleration noise of the constant-velocity model, m/s^2.
    cut_accel_factor : float
        ... times this for a step to a measurement cut by a side border of the view (what the
        border leaves of an obstacle changes as it slides: its velocity is uncertain).
    meas_sigma_m : float
        Measurement noise of the front point at 1 m, metres (grows with the square of depth).
    init_velocity_sigma_mps : float
        Velocity uncertainty of a new track, m/s.
    min_points : int
        Obstacles with fewer points are ignored.
    border_margin_px : float
        An obstacle with points within this many pixels of the border of the stereo view (the
        left image's right edge, the right image's left edge) is *truncated* (and *cut*: see
        the module docstring), and a predicted point this near a border counts as
        out of view... (the default is about how near the border the colony finds points: its
        coarsest level's window, ``2**3 * (5 // 2 + 1)`` pixels, plus the fine window's half)
    far_margin_m : float
        ... and so is one whose points reach within this distance of the far end of the search.
    truncated_sigma_m : float
        Lateral measurement noise of a truncated obstacle, metres: its visible part slides
        along the border, so its lateral position is barely trusted.
    default_dt_s : float
        Time step assumed when two frames carry the same timestamp.
    """

    confirm_hits: int = 2
    confirm_points: int | None = 16
    max_misses: int = 6
    max_misses_out_of_view: int = 30
    in_view_share: float = 0.5
    view_memory_hits: int = 5
    tentative_max_misses: int = 1
    gate_m: float = 0.45
    gate_sigma: float = 4.0
    gate_max_m: float = 1.0
    merge_gap_m: float = 0.25
    accel_sigma_mps2: float = 1.0
    cut_accel_factor: float = 2.0
    meas_sigma_m: float = 0.01
    init_velocity_sigma_mps: float = 1.0
    min_points: int = 3
    border_margin_px: float = 28.0
    far_margin_m: float = 0.3
    truncated_sigma_m: float = 0.5
    default_dt_s: float = 1.0 / 30.0

    def __post_init__(self) -> None:
        for n in ("confirm_hits", "min_points", "view_memory_hits"):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{n} must be a positive integer; got {v!r}")
        if self.confirm_points is not None and (isinstance(self.confirm_points, bool)
                                                or not isinstance(self.confirm_points, int) or self.confirm_points < 1):
            raise ValueError(f"confirm_points must be a positive integer or None; got {self.confirm_points!r}")
        for n in ("max_misses", "max_misses_out_of_view", "tentative_max_misses"):
            v = getattr(self, n)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{n} must be a non-negative integer; got {v!r}")
        for n in ("gate_m", "gate_sigma", "gate_max_m", "accel_sigma_mps2", "cut_accel_factor", "meas_sigma_m",
                  "init_velocity_sigma_mps", "default_dt_s", "truncated_sigma_m"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{n} must be a positive number; got {v!r}")
        for n in ("merge_gap_m", "border_margin_px", "far_margin_m"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{n} must be a non-negative number; got {v!r}")
        v = self.in_view_share
        if isinstance(v, bool) or not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
            raise ValueError(f"in_view_share must be in [0, 1]; got {v!r}")

    def replace(self, **changes) -> "TrackerConfig":
        unknown = set(changes) - {f.name for f in fields(self)}
        if unknown:
            raise ValueError(f"unknown TrackerConfig fields: {', '.join(sorted(unknown))}")
        return replace(self, **changes)


@dataclass(frozen=True, eq=False)
class Track:
    """One tracked obstacle at one frame.

    Attributes
    ----------
    id : int
        Stable id of the obstacle (0, 1, ... in order of confirmation); ``-1`` while tentative.
    state : {"tentative", "confirmed", "lost"}
        ``lost``: confirmed, but not seen this frame (its position is predicted).
    nearest_distance : float
        Nearest forward distance ``z`` in the current rig frame, metres (filtered).
    nearest_distance_measured : float or None
        This frame's robust nearest distance of its points (``None`` when not seen).
    front_rig, front_world : (3,) float64 ndarray
        Filtered front point (median x, median y, nearest z of its points), rig and world
        frames (``front_world`` is ``None`` without a pose).
    centroid_rig, centroid_world : (3,) float64 ndarray
        Centroid of its points (moved with the filter while lost), rig and world frames.
    velocity_world : (3,) float64 ndarray
        Estimated velocity, m/s, in :attr:`frame` (``y`` is 0: the filter runs on the ground
        plane).
    velocity_sigma : float
        Standard deviation of the velocity estimate (mean of the two axes), m/s.
    frame : {"world", "rig"}
        Frame of the filter: ``world`` when poses are given, else ``rig`` (relative velocity).
    bbox_min, bbox_max : (3,) float64 ndarray
        Bounds of its points at the last hit, rig frame of that frame.
    n_points : int
        Points at the last hit.
    age : int
        Frames since the track started.
    hits, misses : int
        Frames it was seen in; consecutive frames it has been missed (0 when seen).
    first_seen_ns, last_seen_ns : int
    obstacles : tuple of int
        Ids of this frame's :class:`~quorumstereo.obstacles.Obstacle` records (in the result)
        that made the track's measurement; empty when not seen.
    truncated : bool
        Its last measurement was cut by the border of the view or the far end of the search
        (its lateral position, and so its velocity, is uncertain).
    in_view : bool
        Seen this frame, or (``lost``) predicted inside the stereo view; ``False`` for a
        lost track coasting outside it (see the module docstring).
    """

    id: int
    state: str
    nearest_distance: float
    nearest_distance_measured: float | None
    front_rig: np.ndarray
    front_world: np.ndarray | None
    centroid_rig: np.ndarray
    centroid_world: np.ndarray | None
    velocity_world: np.ndarray
    velocity_sigma: float
    frame: str
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    n_points: int
    age: int
    hits: int
    misses: int
    first_seen_ns: int
    last_seen_ns: int
    obstacles: tuple = ()
    truncated: bool = False
    in_view: bool = True

    @property
    def speed(self) -> float:
        """Ground-plane speed, m/s."""
        return float(math.hypot(self.velocity_world[0], self.velocity_world[2]))

    def to_dict(self) -> dict:
        """JSON-ready (no NaN or infinity: non-finite numbers become ``None``)."""
        return {"id": int(self.id), "state": self.state, "nearest_distance": _num(self.nearest_distance),
                "nearest_distance_measured": None if self.nearest_distance_measured is None
                else _num(self.nearest_distance_measured),
                "front_rig": _vec(self.front_rig), "front_world": _vec(self.front_world),
                "centroid_rig": _vec(self.centroid_rig), "centroid_world": _vec(self.centroid_world),
                "velocity": _vec(self.velocity_world), "speed": _num(self.speed),
                "velocity_sigma": _num(self.velocity_sigma), "frame": self.frame,
                "bbox_min": _vec(self.bbox_min), "bbox_max": _vec(self.bbox_max), "n_points": int(self.n_points),
                "age": int(self.age), "hits": int(self.hits), "misses": int(self.misses),
                "first_seen_ns": int(self.first_seen_ns), "last_seen_ns": int(self.last_seen_ns),
                "obstacles": [int(i) for i in self.obstacles], "truncated": bool(self.truncated),
                "in_view": bool(self.in_view)}


# ---------------------------------------------------------------------- measurements
# layout of the statistics of one obstacle's points (see _stats_into)
_S_FRONT = slice(0, 3)    # median x, median y, robust nearest z
_S_CENTROID = slice(3, 6)  # mean
_S_LO = slice(6, 9)        # bounds
_S_HI = slice(9, 12)
_S_XQ10, _S_XQ90 = 12, 13  # 10th and 90th percentiles of x
_S_U_RIGHT_MIN, _S_U_MAX = 14, 15  # least u - d (right image), largest u (left image); NaN without pixels
_N_STATS = 16


@njit(cache=True, nogil=True)
def _select(a, lo, k):
    """Reorder ``a[lo:]`` so that ``a[k]`` holds its ``(k - lo)``-th smallest value, with none
    larger before it and none smaller after it (``lo <= k < a.size``; finite values).
    Returns ``k + 1``: the start of what is left unordered."""
    hi = a.size
    if k == lo:  # the least: one scan
        m = lo
        for i in range(lo + 1, hi):
            if a[i] < a[m]:
                m = i
        a[lo], a[m] = a[m], a[lo]
        return k + 1
    rounds = 8
    n = hi - lo
    while n > 1:
        rounds += 2
        n >>= 1
    while hi - lo > 16 and rounds > 0:  # quickselect, median-of-three pivot
        rounds -= 1
        mid = (lo + hi - 1) // 2
        x, y, z = a[lo], a[mid], a[hi - 1]
        pivot = max(min(x, y), min(max(x, y), z))
        i, j = lo, hi - 1
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        # a[lo:j + 1] <= pivot, a[j + 1:i] == pivot, a[i:hi] >= pivot
        if k <= j:
            hi = j + 1
        elif k >= i:
            lo = i
        else:
            return k + 1
    a[lo:hi].sort()  # a short range, or too many rounds
    return k + 1


@njit(cache=True, nogil=True)
def _quantile_selected(a, n, q):
    """``np.quantile(a[:n], q)`` (linear interpolation) once the two order statistics it needs,
    those at ``int((n - 1) q)`` and the next (:func:`_quantile_positions`), are in place."""
    h = (n - 1) * q
    i = int(h)
    j = min(i + 1, n - 1)
    return a[i] + (h - i) * (a[j] - a[i])


@njit(cache=True, nogil=True)
def _quantile_positions(n, q):
    i = int((n - 1) * q)
    return i, min(i + 1, n - 1)


@njit(cache=True, nogil=True)
def _stats_into(points, uv, disp, buf, out):
    """Statistics of one obstacle's finite points into ``out`` (``_N_STATS``; layout ``_S_*``).

    ``points`` (n >= 1, 3), ``uv`` (n or 0, 2) left pixels, ``disp`` (n or 0,) disparities,
    ``buf`` (>= n,) scratch. Medians and percentiles interpolate linearly (``np.quantile``;
    the order statistics they need are selected, not sorted); the robust nearest ``z`` is the
    median of the ``max(3, n // 10)`` smallest (at most ``n``); the mean sums in order (as
    ``np.mean(axis=0)``); the pixel bounds are NaN when a pixel is (as ``np.min``, ``np.max``).
    """
    n = points.shape[0]
    s = buf[:n]
    # x: its 10th, 50th and 90th percentiles. Each position below is either past the ones
    # before it or one of them (already in place), so each selection starts where the last ended
    for i in range(n):
        s[i] = points[i, 0]
    lo = 0
    for q in (0.1, 0.5, 0.9):
        i, j = _quantile_positions(n, q)
        if i >= lo:
            lo = _select(s, lo, i)
        if j >= lo:
            lo = _select(s, lo, j)
    out[0] = _quantile_selected(s, n, 0.5)
    out[_S_XQ10] = _quantile_selected(s, n, 0.1)
    out[_S_XQ90] = _quantile_selected(s, n, 0.9)
    # y: its median
    for i in range(n):
        s[i] = points[i, 1]
    i, j = _quantile_positions(n, 0.5)
    lo = _select(s, 0, i)
    if j >= lo:
        _select(s, lo, j)
    out[1] = _quantile_selected(s, n, 0.5)
    # z: the median of its k smallest (the first k of it sorted)
    for i in range(n):
        s[i] = points[i, 2]
    k = min(n, max(3, n // 10))
    i, j = _quantile_positions(k, 0.5)
    lo = _select(s, 0, i)
    if j >= lo:
        _select(s, lo, j)
    out[2] = _quantile_selected(s, k, 0.5)
    for c in range(3):
        a = points[0, c]
        lo = a
        hi = a
        for i in range(1, n):
            v = points[i, c]
            a += v
            if v < lo:
                lo = v
            if v > hi:
                hi = v
        out[3 + c] = a / n
        out[6 + c] = lo
        out[9 + c] = hi
    ur, ul = np.inf, -np.inf
    nan_r = nan_l = False
    for i in range(uv.shape[0]):
        v = uv[i, 0] - disp[i]
        w = uv[i, 0]
        if v < ur:
            ur = v
        if w > ul:
            ul = w
        nan_r |= v != v
        nan_l |= w != w
    out[_S_U_RIGHT_MIN] = np.nan if nan_r or not uv.shape[0] else ur
    out[_S_U_MAX] = np.nan if nan_l or not uv.shape[0] else ul


@njit(cache=True, nogil=True)
def _group_stats(ids, points, uv, disp, group_ids, which, points_out, uv_out, disp_out, start, count, buf,
                 stats):
    """Group the finite points by obstacle id and take each group's statistics.

    Point ``i`` (``ids[i]``, ``points[i]``, ``uv[i]``, ``disp[i]``) goes to group ``g`` when
    ``ids[i] == group_ids[g]`` (unique ids) and its point is finite; ``which[i]`` is ``g`` or -1.
    Group ``g`` fills rows ``start[g]:start[g] + count[g]`` of ``points_out``, ``uv_out`` and
    ``disp_out`` in the order of the input; ``stats[g]`` are its statistics
    (:func:`_stats_into`; left as they are for an empty group). ``buf`` (>= len(ids),) scratch.
    """
    k = group_ids.shape[0]
    for g in range(k):
        count[g] = 0
    for i in range(ids.shape[0]):
        w = -1
        if math.isfinite(points[i, 0]) and math.isfinite(points[i, 1]) and math.isfinite(points[i, 2]):
            for g in range(k):
                if ids[i] == group_ids[g]:
                    w = g
                    break
        which[i] = w
        if w >= 0:
            count[w] += 1
    a = 0
    for g in range(k):
        start[g] = a
        a += count[g]
        count[g] = 0
    for i in range(ids.shape[0]):
        g = which[i]
        if g < 0:
            continue
        j = start[g] + count[g]
        count[g] += 1
        for c in range(3):
            points_out[j, c] = points[i, c]
        uv_out[j, 0] = uv[i, 0]
        uv_out[j, 1] = uv[i, 1]
        disp_out[j] = disp[i]
    for g in range(k):
        if count[g]:
            a, b = start[g], start[g] + count[g]
            _stats_into(points_out[a:b], uv_out[a:b], disp_out[a:b], buf, stats[g])


@njit(cache=True, nogil=True)
def _to_frame(T, x, y, z, out):
    """``out`` (3,) = ``R p + r``: the point ``p = (x, y, z)`` moved by the rigid ``(4, 4)`` ``T``
    (``R = T[:3, :3]``, ``r = T[:3, 3]``)."""
    for i in range(3):
        out[i] = (T[i, 0] * x + T[i, 1] * y + T[i, 2] * z) + T[i, 3]


_EYE4 = np.eye(4)


def _measure(points: np.ndarray, T: np.ndarray | None = None, uv=None, disp=None, *, width: float = 0.0,
             z_far: float = math.inf, margin_px: float = 0.0, margin_m: float = 0.0) -> dict:
    """The tracker's measurement (:func:`_measurements`) of one obstacle's points ``(n, 3)``,
    rig frame, with at least one finite, seen from pose ``T`` (the filter's frame; ``None``: the
    rig's), as a dict of its fields and ``stats`` (:func:`_stats_into`); ``uv`` and ``disp`` are
    its pixels (without them no border cuts it)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    n = points.shape[0]
    with_px = uv is not None and disp is not None
    uv_a = np.ascontiguousarray(uv, dtype=np.float64) if with_px else np.zeros((n, 2))
    d_a = np.ascontiguousarray(disp, dtype=np.float64) if with_px else np.zeros(n)
    pf, stats = np.empty((n, 3)), np.empty((1, _N_STATS))
    mf, mi = np.empty((1, _NMF)), np.zeros((1, _NMI), np.int64)
    _measurements(np.zeros(n, np.int64), points, uv_a, d_a, np.zeros(1, np.int64),
                  _EYE4 if T is None else np.ascontiguousarray(T, dtype=np.float64), T is not None, with_px,
                  float(width), float(z_far), float(margin_px), float(margin_m), 1.0, np.empty((n, 3)),
                  np.empty((n, 2)), np.empty(n), pf, np.empty(n, np.int64), np.empty(n), np.empty(1, np.int64),
                  np.empty(1, np.int64), stats, mf, mi, np.empty((1, 1), np.int64))
    mf, mi = mf[0], mi[0]
    return {"front_rig": mf[_M_FRONT:_M_FRONT + 3], "centroid_rig": mf[_M_CEN:_M_CEN + 3],
            "bbox_min": mf[_M_LO:_M_LO + 3], "bbox_max": mf[_M_HI:_M_HI + 3], "nearest": float(mf[_M_NEAR]),
            "front_f": mf[_M_FF:_M_FF + 3], "centroid_f": mf[_M_CF:_M_CF + 3], "foot_lo": mf[_M_FLO:_M_FLO + 2],
            "foot_hi": mf[_M_FHI:_M_FHI + 2], "x_q": tuple(mf[_M_XQ:_M_XQ + 2].tolist()), "cut": int(mi[_M_CUT]),
            "truncated": bool(mi[_M_TRUNC]), "points_f": pf[:int(mi[_M_N])], "stats": stats[0]}


def share_in_view(points_in_rig: np.ndarray, rig, volume=None, *, margin_px: float = 0.0) -> float:
    """Share of rig-frame points that the colony could match: in front of the rig, inside
    both images by ``margin_px`` (rows too) and inside the search ``volume`` (when given).

    Parameters
    ----------
    points_in_rig : (N, 3) float64 ndarray
    rig : StereoRig
    volume : SearchVolume, optional
    margin_px : float, keyword-only

    Returns
    -------
    float
        In [0, 1]; 0 for no points.
    """
    p = np.asarray(points_in_rig, dtype=np.float64).reshape(-1, 3)
    if p.shape[0] == 0:
        return 0.0
    ok = p[:, 2] > 1e-6
    if volume is not None:
        z0, z1 = volume.z_m
        ok &= (p[:, 2] >= z0) & (p[:, 2] <= z1)
        if volume.x_m is not None:
            ok &= (p[:, 0] >= volume.x_m[0]) & (p[:, 0] <= volume.x_m[1])
        if volume.y_m is not None:
            ok &= (p[:, 1] >= volume.y_m[0]) & (p[:, 1] <= volume.y_m[1])
    with np.errstate(invalid="ignore", divide="ignore"):
        uv, d = rig.project(np.where(ok[:, None], p, [0.0, 0.0, 1.0]))
    u_r = uv[:, 0] - d
    ok &= rig.in_view(uv, margin_px) & (u_r >= margin_px) & (u_r <= rig.width - 1 - margin_px)
    return float(ok.mean())



# ---------------------------------------------------------------------- filter
@njit(cache=True, nogil=True)
def _kf_predict(x, P, dt, q, x_out, P_out):
    """The constant-velocity step of ``dt`` seconds with white-noise acceleration ``q``
    (m^2/s^4), in closed form: ``x_out = F x``, ``P_out = F P F^T + Q``, where ``F`` adds ``dt``
    times the velocity to the position."""
    for i in range(2):
        x_out[i] = x[i] + dt * x[i + 2]
        x_out[i + 2] = x[i + 2]
    for j in range(4):  # F P
        for i in range(2):
            P_out[i, j] = P[i, j] + dt * P[i + 2, j]
            P_out[i + 2, j] = P[i + 2, j]
    for i in range(4):  # (F P) F^T
        for j in range(2):
            P_out[i, j] = P_out[i, j] + dt * P_out[i, j + 2]
    q11, q12, q22 = q * (dt ** 4 / 4), q * (dt ** 3 / 2), q * dt ** 2
    for i in range(2):
        P_out[i, i] += q11
        P_out[i, i + 2] += q12
        P_out[i + 2, i] += q12
        P_out[i + 2, i + 2] += q22


@njit(cache=True, nogil=True)
def _kf_update(x, P, z, R, x_out, P_out):
    """The update with a measurement ``z`` (2,) of the position, noise ``R`` (2, 2), in closed
    form: gain ``K = P H^T S^-1`` (``S = H P H^T + R``), ``x_out = x + K (z - H x)``,
    ``P_out = (I - K H) P (I - K H)^T + K R K^T`` (Joseph form)."""
    s00, s01, s10, s11 = P[0, 0] + R[0, 0], P[0, 1] + R[0, 1], P[1, 0] + R[1, 0], P[1, 1] + R[1, 1]
    det = s00 * s11 - s01 * s10
    i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
    K = np.empty((4, 2))
    for r in range(4):
        K[r, 0] = P[r, 0] * i00 + P[r, 1] * i10
        K[r, 1] = P[r, 0] * i01 + P[r, 1] * i11
    y0, y1 = z[0] - x[0], z[1] - x[1]
    for r in range(4):
        x_out[r] = x[r] + (K[r, 0] * y0 + K[r, 1] * y1)
    A = np.empty((4, 4))  # (I - K H) P
    for r in range(4):
        for c in range(4):
            A[r, c] = P[r, c] - K[r, 0] * P[0, c] - K[r, 1] * P[1, c]
    for r in range(4):
        kr0 = K[r, 0] * R[0, 0] + K[r, 1] * R[1, 0]  # K R
        kr1 = K[r, 0] * R[0, 1] + K[r, 1] * R[1, 1]
        for c in range(4):
            P_out[r, c] = (A[r, c] - A[r, 0] * K[c, 0] - A[r, 1] * K[c, 1]) + (kr0 * K[c, 0] + kr1 * K[c, 1])


@njit(cache=True, nogil=True)
def _kf_nis(x, P, z, R):
    """Normalised innovation squared ``nu^T S^-1 nu`` of a measurement ``z`` (2,) of the
    position with noise ``R`` (2, 2): ``nu = z - H x``, ``S = H P H^T + R``."""
    n0, n1 = z[0] - x[0], z[1] - x[1]
    s00, s01, s10, s11 = P[0, 0] + R[0, 0], P[0, 1] + R[0, 1], P[1, 0] + R[1, 0], P[1, 1] + R[1, 1]
    return (n0 * (s11 * n0 - s01 * n1) + n1 * (s00 * n1 - s10 * n0)) / (s00 * s11 - s01 * s10)


# ---------------------------------------------------------------------- the tracker's kernel
# The tracker's state lives in arrays, one row per track (rows 0 .. n - 1 in the order of the
# tracks), updated in place by one compiled call a frame (:func:`_track_frame`):
#   TX (C, 4) the filter's state (x, z, vx, vz) in its frame; TP (C, 4, 4) its covariance;
#   TXp, TPp the same predicted to this frame;
#   TF (C, _NTF) float64 and TI (C, _NTI) int64, the columns below;
#   SP (C, view_memory_hits, _VIEW_POINTS, 3), SN (C, view_memory_hits), SF (C, view_memory_hits, 2):
#   where it was seen over its last hits (at most _VIEW_POINTS points each, the filter's
#   frame) and the filter's position then, oldest first from slot TI[_I_SHEAD] on;
#   TS (C, S) the obstacle ids of its last measurement.
# TF: the front point's filtered height; the running mean of its point counts; the offsets of its
# 10th and 90th x percentiles from its median (its edges, for a cut measurement); the centroid's
# offset from the front point (3); the footprint's corners from it (2 + 2); the last
# measurement's nearest distance and bounds (3 + 3); the time step of this frame's prediction.
# TI: uid, id (-1 tentative), time of its state, hits, consecutive misses, misses predicted in
# view, in view, age, first and last seen (ns), confirmed, seen this frame; the last
# measurement's cut (-1, 0, 1, 2), anchoring, truncation and points; the memory's first slot and
# count; how many obstacle ids in TS.
(_F_Y, _F_NTYP, _F_EDGE0, _F_EDGE1, _F_COFF, _F_FLO, _F_FHI, _F_NEAR, _F_LO, _F_HI, _F_DT) = (
    0, 1, 2, 3, 4, 7, 9, 11, 12, 15, 18)
_NTF = 19
(_I_UID, _I_ID, _I_TNS, _I_HITS, _I_MISS, _I_MIV, _I_INV, _I_AGE, _I_FIRST, _I_LAST, _I_CONF, _I_SEEN,
 _I_CUT, _I_ANCH, _I_TRUNC, _I_N, _I_SHEAD, _I_SCOUNT, _I_NSRC) = range(19)
_NTI = 19
# a measurement: MF (K, _NMF) float64 and MI (K, _NMI) int64; MG (K, K) the groups it is made of
# (in order: a fragment folded into it comes after), MI[_M_NG] of them
(_M_FRONT, _M_CEN, _M_LO, _M_HI, _M_NEAR, _M_FF, _M_CF, _M_FLO, _M_FHI, _M_XQ) = (0, 3, 6, 9, 12, 13, 16, 19, 21, 23)
_NMF = 25
_M_N, _M_CUT, _M_TRUNC, _M_ANCH, _M_NG = range(5)
_NMI = 5
# the configuration, as one float64 vector (see ObstacleTracker._config_vector)
(_C_GATE, _C_GATE_SIGMA, _C_GATE_MAX, _C_MERGE, _C_Q, _C_CUT_ACCEL, _C_MEAS_SIGMA, _C_V_SIGMA, _C_TRUNC_SIGMA,
 _C_DEFAULT_DT, _C_IN_VIEW, _C_MARGIN_PX, _C_MARGIN_M, _C_CONFIRM_POINTS, _C_CONFIRM_HITS, _C_MAX_MISSES,
 _C_MAX_MISSES_OOV, _C_TENT_MISSES, _C_MIN_POINTS) = range(19)
_NCF = 19
# the frame's camera and volume (see ObstacleTracker._view_vector)
(_V_FX, _V_FY, _V_CX0, _V_CY0, _V_HALF_B, _V_FB, _V_DOFFS, _V_W, _V_H, _V_Z0, _V_Z1, _V_HAS_X, _V_X0, _V_X1,
 _V_HAS_Y, _V_Y0, _V_Y1) = range(17)
_NVF = 17
# the tracks' records, written by _track_frame (see ObstacleTracker._records)
_R_FRONT, _R_FRONT_W, _R_CEN, _R_CEN_W, _R_VEL, _R_LO, _R_HI, _R_VSIG, _R_NEAR = 0, 3, 6, 9, 12, 15, 18, 21, 22
_NRF = 23


@njit(cache=True, nogil=True)
def _geo_into(T, st, out):
    """The front point and the centroid of statistics ``st`` (:func:`_stats_into`) moved by
    ``T`` into the filter's frame (``out[0:3]``, ``out[3:6]``), and the least and largest
    ``(x, z)`` of the four corners of its ground-plane footprint (``out[6:8]``, ``out[8:10]``)."""
    _to_frame(T, st[0], st[1], st[2], out[0:3])
    _to_frame(T, st[3], st[4], st[5], out[3:6])
    c = np.empty(3)
    lo0, lo2, hi0, hi2 = st[6], st[8], st[9], st[11]
    for q in range(4):  # the footprint's corners
        _to_frame(T, lo0 if q < 2 else hi0, 0.0, lo2 if q % 2 == 0 else hi2, c)
        if q == 0:
            out[6], out[7], out[8], out[9] = c[0], c[2], c[0], c[2]
        else:
            out[6] = min(out[6], c[0])
            out[7] = min(out[7], c[2])
            out[8] = max(out[8], c[0])
            out[9] = max(out[9], c[2])


@njit(cache=True, nogil=True)
def _meas_into(st, T, has_T, with_px, width, z_far, margin_px, margin_m, mf, mi, geo):
    """A measurement (``mf``, ``mi``: :data:`_NMF`, :data:`_NMI`) from the statistics ``st`` of
    its points and, with a pose (``has_T``), its place in the filter's frame (``geo``: scratch
    of 10). ``with_px``: the statistics hold its pixels' bounds (a side border may cut it)."""
    for c in range(3):
        mf[_M_FRONT + c] = st[c]
        mf[_M_CEN + c] = st[3 + c]
        mf[_M_LO + c] = st[6 + c]
        mf[_M_HI + c] = st[9 + c]
    mf[_M_NEAR] = st[2]
    if has_T:
        _geo_into(T, st, geo)
        for c in range(3):
            mf[_M_FF + c] = geo[c]
            mf[_M_CF + c] = geo[3 + c]
        mf[_M_FLO], mf[_M_FLO + 1], mf[_M_FHI], mf[_M_FHI + 1] = geo[6], geo[7], geo[8], geo[9]
    else:
        for c in range(3):
            mf[_M_FF + c] = st[c]
            mf[_M_CF + c] = st[3 + c]
        mf[_M_FLO], mf[_M_FLO + 1], mf[_M_FHI], mf[_M_FHI + 1] = st[6], st[8], st[9], st[11]
    mf[_M_XQ], mf[_M_XQ + 1] = st[_S_XQ10], st[_S_XQ90]
    # cut by a side border of the stereo view: -1 the right image's left edge (the left of the
    # view), +1 the left image's right edge, 2 both, 0 neither
    cut = 0
    if with_px:
        left = st[_S_U_RIGHT_MIN] < margin_px
        right = st[_S_U_MAX] > width - 1 - margin_px
        cut = 2 if (left and right) else (-1 if left else (1 if right else 0))
    mi[_M_CUT] = cut
    # truncated: cut by a side border, or reaching the far end of the search
    mi[_M_TRUNC] = 1 if (cut != 0 or st[11] > z_far - margin_m) else 0
    mi[_M_ANCH] = 0


@njit(cache=True, nogil=True)
def _measurements(ids, points, uv, disp, group_ids, T, has_T, with_px, width, z_far, margin_px, margin_m, min_points,
                  p_g, uv_g, d_g, pf, which, buf, start, count, stats, MF, MI, MG):
    """The measurements of a frame's obstacles (``group_ids``, in order) with ``min_points``
    finite points or more, into ``MF``, ``MI`` and ``MG`` (one group each); returns how many.
    Each group's points go to ``p_g``, ``uv_g``, ``d_g`` (:func:`_group_stats`, statistics in
    ``stats``) and, in the filter's frame (moved by ``T`` when ``has_T``), to ``pf``."""
    k = group_ids.shape[0]
    geo = np.empty(10)
    _group_stats(ids, points, uv, disp, group_ids, which, p_g, uv_g, d_g, start, count, buf, stats)
    for g in range(k):
        for r in range(start[g], start[g] + count[g]):
            if has_T:
                _to_frame(T, p_g[r, 0], p_g[r, 1], p_g[r, 2], pf[r])
            else:
                for c in range(3):
                    pf[r, c] = p_g[r, c]
    nm = 0
    for g in range(k):
        if count[g] < min_points:
            continue
        _meas_into(stats[g], T, has_T, with_px, width, z_far, margin_px, margin_m, MF[nm], MI[nm], geo)
        MI[nm, _M_N] = count[g]
        MG[nm, 0] = g
        MI[nm, _M_NG] = 1
        nm += 1
    return nm


@njit(cache=True, nogil=True)
def _meas_cov(mf, mi, T, has_T, cf, R):
    """Measurement noise ``R`` (2, 2) of a measurement's front point ``(x, z)``, in the filter's
    frame (``T`` rotates the rig's ground plane into it when ``has_T``)."""
    z = max(mf[_M_FRONT + 2], 0.2)
    s_z = cf[_C_MEAS_SIGMA] * z * z + 0.01
    s_x = cf[_C_MEAS_SIGMA] * z + 0.02
    if mi[_M_ANCH]:  # cut by a side border, placed by its other edge
        s_x = 2.0 * s_x
    elif mi[_M_TRUNC]:  # the visible part slides along the border: its lateral position says little
        s_x = max(s_x, cf[_C_TRUNC_SIGMA])
    vx, vz = s_x * s_x, s_z * s_z
    if not has_T:
        R[0, 0], R[0, 1], R[1, 0], R[1, 1] = vx, 0.0, 0.0, vz
        return
    g00, g01, g10, g11 = T[0, 0], T[0, 2], T[2, 0], T[2, 2]  # G diag(vx, vz) G^T
    a0, a1, b0, b1 = g00 * vx, g01 * vz, g10 * vx, g11 * vz
    R[0, 0], R[0, 1] = a0 * g00 + a1 * g01, a0 * g10 + a1 * g11
    R[1, 0], R[1, 1] = b0 * g00 + b1 * g01, b0 * g10 + b1 * g11


@njit(cache=True, nogil=True)
def _gap(a_lo0, a_lo1, a_hi0, a_hi1, b_lo0, b_lo1, b_hi0, b_hi1):
    """Ground-plane gap between two footprints (0 when they overlap)."""
    d0 = max(0.0, max(a_lo0 - b_hi0, b_lo0 - a_hi0))
    d1 = max(0.0, max(a_lo1 - b_hi1, b_lo1 - a_hi1))
    return math.hypot(d0, d1)


@njit(cache=True, nogil=True)
def _gather_groups(groups, ng, start, count, p_g, uv_g, d_g, pts, uv, disp):
    """The rows of groups ``groups[:ng]`` of the grouped points, one after the other, into
    ``pts``, ``uv`` and ``disp``; returns how many."""
    n = 0
    for a in range(ng):
        g = groups[a]
        for r in range(start[g], start[g] + count[g]):
            for c in range(3):
                pts[n, c] = p_g[r, c]
            uv[n, 0] = uv_g[r, 0]
            uv[n, 1] = uv_g[r, 1]
            disp[n] = d_g[r]
            n += 1
    return n


@njit(cache=True, nogil=True)
def _in_view(px, py, pz, vw, margin):
    """Whether a rig-frame point lies where the colony can match it (:func:`share_in_view`)."""
    if not (pz > 1e-6 and pz >= vw[_V_Z0] and pz <= vw[_V_Z1]):
        return False
    if vw[_V_HAS_X] != 0.0 and not (px >= vw[_V_X0] and px <= vw[_V_X1]):
        return False
    if vw[_V_HAS_Y] != 0.0 and not (py >= vw[_V_Y0] and py <= vw[_V_Y1]):
        return False
    u = vw[_V_FX] * (px + vw[_V_HALF_B]) / pz + vw[_V_CX0]
    v = vw[_V_CY0] - vw[_V_FY] * py / pz
    d = vw[_V_FB] / pz - vw[_V_DOFFS]
    u_r = u - d
    w1 = vw[_V_W] - 1 - margin
    return (u >= margin and u <= w1 and v >= margin and v <= vw[_V_H] - 1 - margin
            and u_r >= margin and u_r <= w1)


@njit(cache=True, nogil=True)
def _predicted_in_view(i, TXp, TI, SP, SN, SF, T, has_T, vw, cf):
    """Whether the points track ``i`` was seen at over its last hits, moved with its
    prediction (and into this frame's rig frame), would be in the stereo view now (so that
    not seeing it is a miss)."""
    if TI[i, _I_CUT] != 0:
        # last seen cut by the side border, and now not at all: it slid out of the view
        # (the points seen on a sliver at the border are no guide: the filter follows the
        # sliver as it slides, and would predict them back into the view)
        return False
    hm = SN.shape[1]
    total = 0
    inside = 0
    for a in range(TI[i, _I_SCOUNT]):
        s = (TI[i, _I_SHEAD] + a) % hm
        o0 = TXp[i, 0] - SF[i, s, 0]
        o2 = TXp[i, 1] - SF[i, s, 1]
        for k in range(SN[i, s]):
            p0 = SP[i, s, k, 0] + o0
            p1 = SP[i, s, k, 1] + 0.0
            p2 = SP[i, s, k, 2] + o2
            if has_T:  # world -> the current rig frame: R^T (p - r)
                a0, a1, a2 = p0 - T[0, 3], p1 - T[1, 3], p2 - T[2, 3]
                p0, p1, p2 = (a0 * T[0, 0] + a1 * T[1, 0] + a2 * T[2, 0], a0 * T[0, 1] + a1 * T[1, 1] + a2 * T[2, 1],
                              a0 * T[0, 2] + a1 * T[1, 2] + a2 * T[2, 2])
            total += 1
            if _in_view(p0, p1, p2, vw, cf[_C_MARGIN_PX]):
                inside += 1
    if total == 0:
        return True
    return inside / total >= cf[_C_IN_VIEW]


@njit(cache=True, nogil=True)
def _store(i, mf, mi, src, nsrc, pf, n, TX, TF, TI, SP, SN, SF, TS):
    """Track ``i`` takes measurement ``mf``/``mi`` (obstacle ids ``src[:nsrc]``, its ``n`` points
    in the filter's frame ``pf``) as its last, after the filter's update."""
    TF[i, _F_NEAR] = mf[_M_NEAR]
    for c in range(3):
        TF[i, _F_LO + c] = mf[_M_LO + c]
        TF[i, _F_HI + c] = mf[_M_HI + c]
        TF[i, _F_COFF + c] = mf[_M_CF + c] - mf[_M_FF + c]
    TF[i, _F_FLO] = mf[_M_FLO] - mf[_M_FF]
    TF[i, _F_FLO + 1] = mf[_M_FLO + 1] - mf[_M_FF + 2]
    TF[i, _F_FHI] = mf[_M_FHI] - mf[_M_FF]
    TF[i, _F_FHI + 1] = mf[_M_FHI + 1] - mf[_M_FF + 2]
    TI[i, _I_N] = n
    TI[i, _I_CUT] = mi[_M_CUT]
    TI[i, _I_ANCH] = mi[_M_ANCH]
    TI[i, _I_TRUNC] = mi[_M_TRUNC]
    TI[i, _I_NSRC] = nsrc
    for a in range(nsrc):
        TS[i, a] = src[a]
    # where it was seen: at most _VIEW_POINTS of its points (every step-th), and the filter's
    # position now; the oldest of a full memory makes room
    hm = SN.shape[1]
    if TI[i, _I_SCOUNT] == hm:
        s = TI[i, _I_SHEAD]
        TI[i, _I_SHEAD] = (s + 1) % hm
    else:
        s = (TI[i, _I_SHEAD] + TI[i, _I_SCOUNT]) % hm
        TI[i, _I_SCOUNT] += 1
    step = 1 if n <= _VIEW_POINTS else -(-n // _VIEW_POINTS)
    k = 0
    for r in range(0, n, step):
        for c in range(3):
            SP[i, s, k, c] = pf[r, c]
        k += 1
    SN[i, s] = k
    SF[i, s, 0] = TX[i, 0]
    SF[i, s, 1] = TX[i, 1]


@njit(cache=True, nogil=True)
def _move_track(a, b, TX, TP, TF, TI, SP, SN, SF, TS):
    """Row ``a`` of every track array into row ``b``."""
    TX[b] = TX[a]
    TP[b] = TP[a]
    TF[b] = TF[a]
    TI[b] = TI[a]
    for s in range(TI[a, _I_SCOUNT]):
        q = (TI[a, _I_SHEAD] + s) % SN.shape[1]
        SN[b, q] = SN[a, q]
        SF[b, q] = SF[a, q]
        for k in range(SN[a, q]):
            SP[b, q, k] = SP[a, q, k]
    for s in range(TI[a, _I_NSRC]):
        TS[b, s] = TS[a, s]


@njit(cache=True, nogil=True)
def _track_frame(ids, points, uv, disp, group_ids, T, has_pose, has_T, t_ns, cf, vw, n, counters,
                 TX, TP, TXp, TPp, TF, TI, SP, SN, SF, TS, p_g, uv_g, d_g, pf, which, buf, start, count, stats,
                 MF, MI, MG, src, pairs, acc_i, acc_j, t_of, m_of, absorbed, RF):
    """One frame of :class:`ObstacleTracker`: measure, predict, associate, fold fragments,
    update, start and end tracks, in place on the track arrays (rows ``0 .. n - 1``; the
    capacity must hold ``n + len(group_ids)``). Returns the new number of tracks; their
    records (the points in the rig frame and the world, the velocity's deviation) in ``RF``.

    ``ids``, ``points``, ``uv``, ``disp``: the frame's points and their obstacle ids;
    ``group_ids``: the frame's obstacles, in order; ``T``: the rig's pose (``has_pose``: one is
    given, and -1 is returned, nothing changed, unless it is finite; ``has_T``: the filter runs
    in the world frame, which ``T`` moves the rig into); ``cf``, ``vw``: the configuration and the frame's view
    (:meth:`ObstacleTracker._config_vector`, :meth:`ObstacleTracker._view_vector`);
    ``counters``: the next track uid and id (updated). The rest is scratch, sized by the caller.
    """
    if has_pose:
        for a in range(4):
            for b in range(4):
                if not math.isfinite(T[a, b]):
                    return -1  # before anything changes
    k = group_ids.shape[0]
    width = vw[_V_W]
    z_far = vw[_V_Z1]
    geo = np.empty(10)
    Rm = np.empty((2, 2))
    z2 = np.empty(2)
    # measurements: each obstacle's finite points, their statistics and their place in the
    # filter's frame
    nm = _measurements(ids, points, uv, disp, group_ids, T, has_T, True, width, z_far, cf[_C_MARGIN_PX],
                       cf[_C_MARGIN_M], cf[_C_MIN_POINTS], p_g, uv_g, d_g, pf, which, buf, start, count, stats, MF,
                       MI, MG)
    # predict
    q = cf[_C_Q]
    for i in range(n):
        dt = (t_ns - TI[i, _I_TNS]) * 1e-9
        if dt <= 0:
            dt = cf[_C_DEFAULT_DT] if TI[i, _I_TNS] != t_ns else 0.0
        _kf_predict(TX[i], TP[i], dt, q, TXp[i], TPp[i])
        TF[i, _F_DT] = dt
    # associate, nearest first, confirmed tracks preferred
    npair = 0
    for i in range(n):
        s = math.sqrt(max(TPp[i, 0, 0], TPp[i, 1, 1]))
        gate = min(max(cf[_C_GATE], cf[_C_GATE_SIGMA] * s), max(cf[_C_GATE], cf[_C_GATE_MAX]))
        for j in range(nm):
            d = math.hypot(MF[j, _M_FF] - TXp[i, 0], MF[j, _M_FF + 2] - TXp[i, 1])
            if d <= gate:
                pairs[npair, 0] = d + (0.0 if TI[i, _I_CONF] else 0.05)
                pairs[npair, 1] = i
                pairs[npair, 2] = j
                npair += 1
    for a in range(1, npair):  # insertion sort on (key, track, measurement)
        b = a
        while b > 0 and (pairs[b, 0] < pairs[b - 1, 0] or (pairs[b, 0] == pairs[b - 1, 0] and (
                pairs[b, 1] < pairs[b - 1, 1] or (pairs[b, 1] == pairs[b - 1, 1] and pairs[b, 2] < pairs[b - 1, 2])))):
            for c in range(3):
                pairs[b, c], pairs[b - 1, c] = pairs[b - 1, c], pairs[b, c]
            b -= 1
    for i in range(n):
        t_of[i] = -1
    for j in range(nm):
        m_of[j] = -1
        absorbed[j] = False
    nacc = 0
    for a in range(npair):
        i, j = int(pairs[a, 1]), int(pairs[a, 2])
        if t_of[i] >= 0 or m_of[j] >= 0:
            continue
        t_of[i] = j
        m_of[j] = i
        acc_i[nacc] = i
        acc_j[nacc] = j
        nacc += 1
    # fold fragments into the measurement their track took
    if cf[_C_MERGE] > 0 and nacc > 0:
        for j in range(nm):
            if m_of[j] >= 0:
                continue
            best_g = 0.0
            best_i = -1
            for a in range(nacc):  # in the order they were taken
                i, jj = acc_i[a], acc_j[a]
                # the track's predicted footprint, and the footprint of what it took
                g1 = _gap(MF[j, _M_FLO], MF[j, _M_FLO + 1], MF[j, _M_FHI], MF[j, _M_FHI + 1],
                          MF[jj, _M_FLO], MF[jj, _M_FLO + 1], MF[jj, _M_FHI], MF[jj, _M_FHI + 1])
                g2 = _gap(MF[j, _M_FLO], MF[j, _M_FLO + 1], MF[j, _M_FHI], MF[j, _M_FHI + 1],
                          TXp[i, 0] + TF[i, _F_FLO], TXp[i, 1] + TF[i, _F_FLO + 1],
                          TXp[i, 0] + TF[i, _F_FHI], TXp[i, 1] + TF[i, _F_FHI + 1])
                gp = min(g1, g2)
                if gp <= cf[_C_MERGE] and (best_i < 0 or gp < best_g):
                    best_g = gp
                    best_i = i
            if best_i >= 0:
                absorbed[j] = True
                jj = t_of[best_i]
                ng = MI[jj, _M_NG]
                for a in range(MI[j, _M_NG]):
                    MG[jj, ng + a] = MG[j, a]
                ng += MI[j, _M_NG]
                MI[jj, _M_NG] = ng
                # the merged points (scratch after the grouped ones: rows n_pts ..) and their
                # statistics
                n_pts = ids.shape[0]
                nn = _gather_groups(MG[jj], ng, start, count, p_g, uv_g, d_g, p_g[n_pts:], uv_g[n_pts:], d_g[n_pts:])
                _stats_into(p_g[n_pts:n_pts + nn], uv_g[n_pts:n_pts + nn], d_g[n_pts:n_pts + nn], buf,
                            stats[k])
                _meas_into(stats[k], T, has_T, True, width, z_far, cf[_C_MARGIN_PX], cf[_C_MARGIN_M], MF[jj],
                           MI[jj], geo)
                MI[jj, _M_N] = nn
    # update
    w = 0
    n_pts = ids.shape[0]
    for i in range(n):
        j = t_of[i]
        strong_hit = False
        if j >= 0:
            mf = MF[j]
            mi = MI[j]
            cut = mi[_M_CUT]
            if cut != 0:
                if cut == -1 or cut == 1:  # placed laterally by its edge away from the cut
                    x = mf[_M_XQ + 1] - TF[i, _F_EDGE1] if cut == -1 else mf[_M_XQ] + TF[i, _F_EDGE0]
                    mf[_M_FRONT] = x
                    if has_T:
                        _to_frame(T, mf[_M_FRONT], mf[_M_FRONT + 1], mf[_M_FRONT + 2], mf[_M_FF:_M_FF + 3])
                    else:
                        mf[_M_FF] = x
                    mi[_M_ANCH] = 1
            else:
                if TI[i, _I_ANCH] and (TI[i, _I_CUT] == -1 or TI[i, _I_CUT] == 1):
                    # seen whole again after being placed by its edge: the filter followed
                    # that edge's reference, which moves to the median now (no motion)
                    if TI[i, _I_CUT] == -1:
                        ref = mf[_M_XQ + 1] - TF[i, _F_EDGE1]
                    else:
                        ref = mf[_M_XQ] + TF[i, _F_EDGE0]
                    dx = mf[_M_FRONT] - ref
                    if has_T:
                        TXp[i, 0] += dx * T[0, 0]
                        TXp[i, 1] += dx * T[2, 0]
                    else:
                        TXp[i, 0] += dx
                if mi[_M_N] >= _EDGE_MIN_POINTS:
                    TF[i, _F_EDGE0] = mf[_M_FRONT] - mf[_M_XQ]
                    TF[i, _F_EDGE1] = mf[_M_XQ + 1] - mf[_M_FRONT]
            _meas_cov(mf, mi, T, has_T, cf, Rm)
            nj = mi[_M_N]
            ntyp = TF[i, _F_NTYP]
            partial = nj < _PARTIAL_SHARE * ntyp
            if partial:
                # a few of its usual points: a part of it (what is left of it at a border,
                # another face), which says little about where the whole of it is
                f = ntyp / nj
                for a in range(2):
                    for b in range(2):
                        Rm[a, b] = Rm[a, b] * f
            TF[i, _F_NTYP] = ntyp + (_N_TYPICAL_RATE_PARTIAL if partial else _N_TYPICAL_RATE) * (nj - ntyp)
            if cut != 0:
                # while a side border cuts it, what is seen of it changes as it slides: the
                # step into this frame gets the process noise of a less steady motion
                _kf_predict(TX[i], TP[i], TF[i, _F_DT], q * cf[_C_CUT_ACCEL] ** 2, TXp[i], TPp[i])
            z2[0] = mf[_M_FF]
            z2[1] = mf[_M_FF + 2]
            if TI[i, _I_CONF]:
                # a measurement far from the prediction (another face of it) is trusted less
                nis = _kf_nis(TXp[i], TPp[i], z2, Rm)
                if nis > _NIS_MAX:
                    f = nis / _NIS_MAX
                    for a in range(2):
                        for b in range(2):
                            Rm[a, b] = Rm[a, b] * f
            _kf_update(TXp[i], TPp[i], z2, Rm, TX[i], TP[i])
            strong_hit = cf[_C_CONFIRM_POINTS] >= 0 and nj >= cf[_C_CONFIRM_POINTS]
            TF[i, _F_Y] = 0.7 * TF[i, _F_Y] + 0.3 * mf[_M_FF + 1]
            ns = 0
            for a in range(mi[_M_NG]):
                src[ns] = group_ids[MG[j, a]]
                ns += 1
            if mi[_M_NG] == 1:
                g = MG[j, 0]
                _store(i, mf, mi, src, ns, pf[start[g]:start[g] + count[g]], count[g], TX, TF, TI, SP, SN, SF, TS)
            else:  # a merged measurement: its points in the filter's frame, in its groups' order
                nn = _gather_groups(MG[j], mi[_M_NG], start, count, pf, uv_g, d_g, pf[n_pts:], uv_g[n_pts:],
                                    d_g[n_pts:])
                _store(i, mf, mi, src, ns, pf[n_pts:n_pts + nn], nn, TX, TF, TI, SP, SN, SF, TS)
            TI[i, _I_HITS] += 1
            TI[i, _I_MISS] = 0
            TI[i, _I_LAST] = t_ns
            TI[i, _I_SEEN] = 1
            TI[i, _I_MIV] = 0
            TI[i, _I_INV] = 1
        else:
            TX[i] = TXp[i]
            TP[i] = TPp[i]
            TI[i, _I_MISS] += 1
            TI[i, _I_SEEN] = 0
            inv = _predicted_in_view(i, TXp, TI, SP, SN, SF, T, has_T, vw, cf)
            TI[i, _I_INV] = 1 if inv else 0
            TI[i, _I_MIV] += TI[i, _I_INV]
        TI[i, _I_TNS] = t_ns
        TI[i, _I_AGE] += 1
        if not TI[i, _I_CONF] and (TI[i, _I_HITS] >= cf[_C_CONFIRM_HITS] or strong_hit):
            TI[i, _I_CONF] = 1
            TI[i, _I_ID] = counters[1]
            counters[1] += 1
        if TI[i, _I_CONF]:
            keep = (TI[i, _I_MIV] <= cf[_C_MAX_MISSES]
                    and TI[i, _I_MISS] <= max(cf[_C_MAX_MISSES], cf[_C_MAX_MISSES_OOV]))
        else:
            keep = TI[i, _I_MISS] <= cf[_C_TENT_MISSES]
        if keep:
            if w != i:
                _move_track(i, w, TX, TP, TF, TI, SP, SN, SF, TS)
            w += 1
    # new tracks
    for j in range(nm):
        if m_of[j] >= 0 or absorbed[j]:
            continue
        i = w
        w += 1
        mf = MF[j]
        mi = MI[j]
        _meas_cov(mf, mi, T, has_T, cf, Rm)
        TX[i, 0], TX[i, 1], TX[i, 2], TX[i, 3] = mf[_M_FF], mf[_M_FF + 2], 0.0, 0.0
        for a in range(4):
            for b in range(4):
                TP[i, a, b] = 0.0
        TP[i, 0, 0], TP[i, 0, 1], TP[i, 1, 0], TP[i, 1, 1] = Rm[0, 0], Rm[0, 1], Rm[1, 0], Rm[1, 1]
        TP[i, 2, 2] = TP[i, 3, 3] = cf[_C_V_SIGMA] ** 2
        TI[i, _I_UID] = counters[0]
        counters[0] += 1
        TI[i, _I_ID] = -1
        TI[i, _I_TNS] = t_ns
        TF[i, _F_Y] = mf[_M_FF + 1]
        TI[i, _I_HITS] = 1
        TI[i, _I_MISS] = 0
        TI[i, _I_MIV] = 0
        TI[i, _I_INV] = 1
        TI[i, _I_AGE] = 1
        TI[i, _I_FIRST] = t_ns
        TI[i, _I_LAST] = t_ns
        TI[i, _I_CONF] = 0
        TI[i, _I_SEEN] = 1
        TI[i, _I_SHEAD] = 0
        TI[i, _I_SCOUNT] = 0
        nj = mi[_M_N]
        TF[i, _F_NTYP] = float(nj)  # running mean of its measurements' point counts
        # offsets of its 10th and 90th x percentiles from its median x: from its first
        # measurement, then from the last uncut one
        TF[i, _F_EDGE0] = mf[_M_FRONT] - mf[_M_XQ]
        TF[i, _F_EDGE1] = mf[_M_XQ + 1] - mf[_M_FRONT]
        g = MG[j, 0]
        src[0] = group_ids[g]
        _store(i, mf, mi, src, 1, pf[start[g]:start[g] + count[g]], count[g], TX, TF, TI, SP, SN, SF, TS)
        if cf[_C_CONFIRM_HITS] <= 1 or (cf[_C_CONFIRM_POINTS] >= 0 and nj >= cf[_C_CONFIRM_POINTS]):
            TI[i, _I_CONF] = 1
            TI[i, _I_ID] = counters[1]
            counters[1] += 1
    # records: the filtered front point and centroid in the rig frame and the world
    for i in range(w):
        f0, f1, f2 = TX[i, 0], TF[i, _F_Y], TX[i, 1]
        c0, c1, c2 = f0 + TF[i, _F_COFF], f1 + TF[i, _F_COFF + 1], f2 + TF[i, _F_COFF + 2]
        if has_T:
            a0, a1, a2 = f0 - T[0, 3], f1 - T[1, 3], f2 - T[2, 3]
            b0, b1, b2 = c0 - T[0, 3], c1 - T[1, 3], c2 - T[2, 3]
            for r in range(3):
                RF[i, _R_FRONT + r] = a0 * T[0, r] + a1 * T[1, r] + a2 * T[2, r]
                RF[i, _R_CEN + r] = b0 * T[0, r] + b1 * T[1, r] + b2 * T[2, r]
            RF[i, _R_FRONT_W], RF[i, _R_FRONT_W + 1], RF[i, _R_FRONT_W + 2] = f0, f1, f2
            RF[i, _R_CEN_W], RF[i, _R_CEN_W + 1], RF[i, _R_CEN_W + 2] = c0, c1, c2
        else:
            RF[i, _R_FRONT], RF[i, _R_FRONT + 1], RF[i, _R_FRONT + 2] = f0, f1, f2
            RF[i, _R_CEN], RF[i, _R_CEN + 1], RF[i, _R_CEN + 2] = c0, c1, c2
        RF[i, _R_VEL], RF[i, _R_VEL + 1], RF[i, _R_VEL + 2] = TX[i, 2], 0.0, TX[i, 3]
        for c in range(3):
            RF[i, _R_LO + c] = TF[i, _F_LO + c]
            RF[i, _R_HI + c] = TF[i, _F_HI + c]
        RF[i, _R_VSIG] = math.sqrt(max(0.0, 0.5 * (TP[i, 2, 2] + TP[i, 3, 3])))
        RF[i, _R_NEAR] = TF[i, _F_NEAR]
    return w


# ---------------------------------------------------------------------- tracker
class ObstacleTracker:
    """Keeps ids, velocities and hysteresis for the obstacles of a stream.

    The tracks live in arrays, one row each, and a frame is one compiled call
    (:func:`_track_frame`); the :class:`Track` records are made from them.

    Parameters
    ----------
    config : TrackerConfig, optional

    Examples
    --------
    >>> loc, tracker = qs.Locator(rig), ObstacleTracker()          # doctest: +SKIP
    >>> for f in source:                                             # doctest: +SKIP
    ...     res = loc.update(f.left, f.right, f.t_ns, T_world_rig=T)
    ...     for tr in tracker.update(res, f.t_ns, T_world_rig=T):
    ...         print(tr.id, tr.nearest_distance, tr.velocity_world)
    """

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()
        if not isinstance(self.config, TrackerConfig):
            raise TypeError(f"config must be a TrackerConfig, got {type(self.config).__name__}")
        self._cf = self._config_vector(self.config)
        self._view_key = None
        self.reset()
        from .warmup import warm_up

        warm_up()  # the kernels now, not when the first obstacle appears (quorumstereo.warmup)

    def reset(self) -> None:
        """Forget every track (ids start again at 0)."""
        self._n = 0
        self._counters = np.zeros(2, np.int64)  # the next track's uid, the next confirmed track's id
        self._frame: str | None = None
        self._last_T: np.ndarray | None = None
        self._last_t: int | None = None
        self.frames = 0
        self._all: list[Track] = []
        self._tracks_cap = 0
        self._groups_cap = 0
        self._points_cap = 0
        self._pairs = np.zeros((0, 3))
        self._grow(8, 4, 256)

    @property
    def frame(self) -> str | None:
        """``"world"`` or ``"rig"`` once the first frame is in (the frame the filter runs in)."""
        return self._frame

    @property
    def ids_issued(self) -> int:
        """How many tracks have been confirmed (and given an id) since the last reset."""
        return int(self._counters[1])

    def all_tracks(self) -> list[Track]:
        """Every live track of the last frame, tentative ones included."""
        return list(self._all)

    @staticmethod
    def _config_vector(cfg: TrackerConfig) -> np.ndarray:
        v = np.empty(_NCF)
        v[_C_GATE], v[_C_GATE_SIGMA], v[_C_GATE_MAX] = cfg.gate_m, cfg.gate_sigma, cfg.gate_max_m
        v[_C_MERGE], v[_C_Q], v[_C_CUT_ACCEL] = cfg.merge_gap_m, cfg.accel_sigma_mps2 ** 2, cfg.cut_accel_factor
        v[_C_MEAS_SIGMA], v[_C_V_SIGMA] = cfg.meas_sigma_m, cfg.init_velocity_sigma_mps
        v[_C_TRUNC_SIGMA], v[_C_DEFAULT_DT], v[_C_IN_VIEW] = cfg.truncated_sigma_m, cfg.default_dt_s, cfg.in_view_share
        v[_C_MARGIN_PX], v[_C_MARGIN_M] = cfg.border_margin_px, cfg.far_margin_m
        v[_C_CONFIRM_POINTS] = -1.0 if cfg.confirm_points is None else cfg.confirm_points
        v[_C_CONFIRM_HITS], v[_C_MAX_MISSES] = cfg.confirm_hits, cfg.max_misses
        v[_C_MAX_MISSES_OOV], v[_C_TENT_MISSES] = cfg.max_misses_out_of_view, cfg.tentative_max_misses
        v[_C_MIN_POINTS] = cfg.min_points
        return v

    def _view_vector(self, rig, volume) -> np.ndarray:
        """The frame's camera and search volume as one vector (kept while they stay the same)."""
        key = self._view_key
        if key is not None and (key[0] is rig or key[0] == rig) and (key[1] is volume or key[1] == volume):
            return self._view
        v = np.zeros(_NVF)
        v[_V_FX], v[_V_FY], v[_V_CX0], v[_V_CY0] = rig.fx, rig.fy, rig.cx0, rig.cy0
        v[_V_HALF_B], v[_V_FB], v[_V_DOFFS] = 0.5 * rig.baseline_m, rig.focal_baseline, rig.doffs
        v[_V_W], v[_V_H] = rig.width, rig.height
        v[_V_Z0], v[_V_Z1] = volume.z_m
        if volume.x_m is not None:
            v[_V_HAS_X], v[_V_X0], v[_V_X1] = 1.0, volume.x_m[0], volume.x_m[1]
        if volume.y_m is not None:
            v[_V_HAS_Y], v[_V_Y0], v[_V_Y1] = 1.0, volume.y_m[0], volume.y_m[1]
        self._view_key, self._view = (rig, volume), v
        return v

    def _grow(self, tracks: int, groups: int, points: int) -> None:
        """Room for ``tracks`` tracks, ``groups`` obstacles and ``points`` points a frame (the
        arrays double when they grow; the tracks' rows are kept)."""
        if tracks > self._tracks_cap:
            c = max(tracks, 2 * self._tracks_cap)
            hm = self.config.view_memory_hits
            s = max(self._groups_cap, groups, 1)
            new = dict(TX=np.zeros((c, 4)), TP=np.zeros((c, 4, 4)), TXp=np.zeros((c, 4)), TPp=np.zeros((c, 4, 4)),
                       TF=np.zeros((c, _NTF)), TI=np.zeros((c, _NTI), np.int64),
                       SP=np.zeros((c, hm, _VIEW_POINTS, 3)), SN=np.zeros((c, hm), np.int64),
                       SF=np.zeros((c, hm, 2)), TS=np.zeros((c, s), np.int64), RF=np.zeros((c, _NRF)),
                       t_of=np.zeros(c, np.int64))
            for name, a in new.items():
                old = getattr(self, "_" + name, None)
                if old is not None and self._n and name in ("TX", "TP", "TF", "TI", "SP", "SN", "SF", "TS"):
                    a[:self._n, :old.shape[1]] = old[:self._n]  # the tracks' state (the rest is scratch)
                setattr(self, "_" + name, a)
            self._tracks_cap = c
        if groups > self._groups_cap:
            k = max(groups, 2 * self._groups_cap)
            self._MF, self._MI = np.zeros((k, _NMF)), np.zeros((k, _NMI), np.int64)
            self._MG = np.zeros((k, k), np.int64)
            self._src = np.zeros(k, np.int64)
            self._m_of, self._absorbed = np.zeros(k, np.int64), np.zeros(k, np.bool_)
            self._start, self._count = np.zeros(k, np.int64), np.zeros(k, np.int64)
            self._stats = np.zeros((k + 1, _N_STATS))
            if self._TS.shape[1] < k:
                ts = np.zeros((self._tracks_cap, k), np.int64)
                ts[:self._n, :self._TS.shape[1]] = self._TS[:self._n]
                self._TS = ts
            self._groups_cap = k
        if self._pairs.shape[0] < self._tracks_cap * self._groups_cap:  # (track, measurement) pairs
            self._pairs = np.zeros((self._tracks_cap * self._groups_cap, 3))
            self._acc_i = np.zeros(max(self._tracks_cap, self._groups_cap), np.int64)
            self._acc_j = np.zeros(max(self._tracks_cap, self._groups_cap), np.int64)
        if points > self._points_cap:
            p = max(points, 2 * self._points_cap)
            # the grouped points, then room for a merged measurement's
            self._p_g, self._uv_g, self._d_g = np.zeros((2 * p, 3)), np.zeros((2 * p, 2)), np.zeros(2 * p)
            self._pf = np.zeros((2 * p, 3))
            self._which, self._buf = np.zeros(p, np.int64), np.zeros(p)
            self._points_cap = p

    def update(self, result: LocateResult, t_ns: int, T_world_rig: np.ndarray | None = None) -> list[Track]:
        """Take the next frame's obstacles; returns the reported tracks (confirmed and lost).

        Parameters
        ----------
        result : LocateResult
            The frame's result (its points and their obstacle ids are used).
        t_ns : int
            Timestamp of the frame, integer nanoseconds (non-decreasing).
        T_world_rig : (4, 4) float ndarray, optional
            Pose of the rig. With poses, the filter runs in the world frame; a frame without a
            pose in a stream that had them uses the last pose.

        Returns
        -------
        list of Track
            Confirmed and lost tracks, nearest first.
        """
        if isinstance(t_ns, bool) or not isinstance(t_ns, (int, np.integer)):
            raise TypeError(f"t_ns must be an integer number of nanoseconds, got {t_ns!r}")
        t_ns = int(t_ns)
        if self._last_t is not None and t_ns < self._last_t:
            raise ValueError(f"timestamps must not go back: {t_ns} after {self._last_t}")
        T = None
        if T_world_rig is not None:
            T = np.ascontiguousarray(T_world_rig, dtype=np.float64)
            if T.shape != (4, 4):
                raise ValueError(f"T_world_rig must be a finite (4, 4) matrix, got shape {T.shape}")
        frame = self._frame or ("world" if T is not None else "rig")
        given = T is not None  # checked for finiteness by the kernel, before it changes anything
        if frame == "world" and T is None:
            T = self._last_T
        world = frame == "world"  # the filter runs in the world frame (T moves the rig into it)

        # the frame's obstacles, in their order
        ids = np.ascontiguousarray(result.obstacle, dtype=np.int64)
        pts = np.ascontiguousarray(result.points, dtype=np.float64)
        uv = np.ascontiguousarray(result.uv, dtype=np.float64)
        disp = np.ascontiguousarray(result.disparity, dtype=np.float64)
        group_of: dict = {}
        for ob in result.obstacles:
            group_of.setdefault(ob.id, len(group_of))
        groups = np.array(list(group_of), dtype=np.int64)
        k = groups.size
        self._grow(self._n + k, k, ids.size)
        n = _track_frame(ids, pts, uv, disp, groups, T if T is not None else _EYE4, given, world, t_ns, self._cf,
                         self._view_vector(result.rig, result.volume), self._n, self._counters,
                         self._TX, self._TP, self._TXp, self._TPp, self._TF, self._TI, self._SP, self._SN, self._SF,
                         self._TS, self._p_g, self._uv_g, self._d_g, self._pf, self._which, self._buf, self._start,
                         self._count, self._stats, self._MF, self._MI, self._MG, self._src, self._pairs, self._acc_i,
                         self._acc_j, self._t_of, self._m_of, self._absorbed, self._RF)
        if n < 0:
            raise ValueError("T_world_rig must be a finite (4, 4) matrix, got non-finite values")
        self._frame = frame
        if world:
            self._last_T = T
        self._last_t = t_ns
        self.frames += 1
        self._n = n
        self._all = self._records(n, T, world)
        reported = [r for r in self._all if r.state != "tentative"]
        reported.sort(key=lambda r: (r.nearest_distance if math.isfinite(r.nearest_distance) else math.inf, r.id))
        return reported

    def _records(self, n: int, T, world: bool) -> list[Track]:
        """The :class:`Track` of each of the ``n`` tracks (``T``: the frame's pose, if any); their
        vectors are views of one array made for this frame."""
        out = []
        if not n:
            return out
        rec = self._RF[:n].copy()
        ti, rf = self._TI[:n].tolist(), rec[:, _R_VSIG:].tolist()
        frame = self._frame or "rig"
        for i in range(n):
            a, r, row = ti[i], rf[i], rec[i]
            seen = bool(a[_I_SEEN])
            front_rig, cen_rig = row[_R_FRONT:_R_FRONT + 3], row[_R_CEN:_R_CEN + 3]
            if world:
                front_w, cen_w = row[_R_FRONT_W:_R_FRONT_W + 3], row[_R_CEN_W:_R_CEN_W + 3]
            elif T is not None:  # a pose in a stream tracked in the rig frame: world points in the output
                R, t = T[:3, :3], T[:3, 3]
                front_w, cen_w = R @ front_rig + t, R @ cen_rig + t
            else:
                front_w = cen_w = None
            state = "tentative" if not a[_I_CONF] else ("confirmed" if seen else "lost")
            out.append(Track(id=a[_I_ID], state=state, nearest_distance=float(row[_R_FRONT + 2]),
                             nearest_distance_measured=r[_R_NEAR - _R_VSIG] if seen else None,
                             front_rig=front_rig, front_world=front_w, centroid_rig=cen_rig, centroid_world=cen_w,
                             velocity_world=row[_R_VEL:_R_VEL + 3], velocity_sigma=r[0], frame=frame,
                             bbox_min=row[_R_LO:_R_LO + 3], bbox_max=row[_R_HI:_R_HI + 3],
                             n_points=a[_I_N], age=a[_I_AGE], hits=a[_I_HITS], misses=a[_I_MISS],
                             first_seen_ns=a[_I_FIRST], last_seen_ns=a[_I_LAST],
                             obstacles=tuple(self._TS[i, :a[_I_NSRC]].tolist()) if seen else (),
                             truncated=bool(a[_I_TRUNC]), in_view=bool(seen or a[_I_INV])))
        return out


# ---------------------------------------------------------------------- scoring
@dataclass(frozen=True)
class TrackingScore:
    """How well tracks follow the truth of a rendered sequence (see :func:`score_tracking`).

    Attributes
    ----------
    frames : int
    visible : int
        (frame, obstacle) pairs where an obstacle was visible.
    matched : int
        Of those, the pairs a reported track matched.
    distance_error_median, distance_error_p90 : float or None
        Relative error of the nearest distance, ``|d - d_true| / d_true``, over matched pairs.
    id_persistence : float or None
        Over every obstacle's visible frames from the first frame it was matched on, the share
        matched by its most frequent track id.
    id_switches : int
        Changes of the matched id of an obstacle between matched frames.
    latency_frames : dict
        Obstacle id -> frames from the first frame it was visible to the first frame a track
        matched it, counting both (1 = found at once); ``None`` if never found.
    latency_near_max : int or None
        Largest latency of the obstacles first visible within ``near_m`` (``None`` if there is
        none, or if one of them was never found; censored obstacles do not count).
    latency_censored : list of int
        Obstacles never found that first became visible in the last ``censor_frames`` frames
        of the sequence: the sequence ended before their latency could be judged.
    never_found : int
        Obstacles visible at some frame that no track ever matched (censored ones included).
    matched_lost : int
        Of the matched pairs, those whose track was ``lost`` (coasting on its prediction, not
        seen that frame): how much of ``id_persistence`` rests on prediction.
    lost_unmatched : int
        Lost track-frames that matched no visible obstacle (coasting out of view, or a ghost
        of an obstacle that went away).
    false_tracks : int
        Track-frames (confirmed tracks seen in a frame) that matched no visible obstacle: a
        second fragment of an obstacle, a ghost, noise.
    false_track_share : float or None
        ``false_tracks`` over all confirmed track-frames.
    velocity_scored_share : float or None
        Share of the matched pairs whose velocity was scored (settled and confident tracks).
    velocity_error_median, velocity_error_p90, velocity_error_max : float or None
        Ground-plane velocity error, m/s, over matched pairs whose track has at least
        ``settle_hits`` hits and a velocity uncertainty of at most ``velocity_sigma_max``.
    per_obstacle : dict
        Obstacle id -> its own figures.
    """

    frames: int
    visible: int
    matched: int
    distance_error_median: float | None
    distance_error_p90: float | None
    id_persistence: float | None
    id_switches: int
    latency_frames: dict
    latency_near_max: int | None
    latency_censored: list
    never_found: int
    matched_lost: int
    lost_unmatched: int
    false_tracks: int
    false_track_share: float | None
    velocity_scored_share: float | None
    velocity_error_median: float | None
    velocity_error_p90: float | None
    velocity_error_max: float | None
    per_obstacle: dict

    def to_dict(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["latency_frames"] = {str(k): v for k, v in self.latency_frames.items()}
        d["per_obstacle"] = {str(k): v for k, v in self.per_obstacle.items()}
        return d


def _visible(o, *, min_pixels: int, depth_range: tuple[float, float]) -> bool:
    z = o.nearest_visible_z_m
    return o.n_pixels_both >= min_pixels and math.isfinite(z) and depth_range[0] <= z <= depth_range[1]


def match_tracks_to_truth(tracks: Sequence[Track], truth, *, margin_m: float = 0.2,
                          min_pixels: int = 1, depth_range=(0.3, 3.0)) -> dict[int, Track]:
    """Match one frame's reported tracks to its visible truth obstacles.

    A track matches an obstacle when its centroid (rig frame) lies within the obstacle's
    rig-frame box widened by ``margin_m`` on the ground plane (``x``, ``z``); each obstacle
    takes the matching track with the most points, each track at most one obstacle (the
    nearest box centre).

    Returns
    -------
    dict
        Obstacle id -> Track.
    """
    cands: list[tuple[float, int, int, Track]] = []
    for o in truth.obstacles:
        if not _visible(o, min_pixels=min_pixels, depth_range=depth_range):
            continue
        lo, hi = np.asarray(o.bbox_min_rig), np.asarray(o.bbox_max_rig)
        c = 0.5 * (lo + hi)
        for k, tr in enumerate(tracks):
            if tr.state == "tentative":
                continue
            p = np.asarray(tr.centroid_rig)
            if (lo[0] - margin_m <= p[0] <= hi[0] + margin_m) and (lo[2] - margin_m <= p[2] <= hi[2] + margin_m):
                cands.append((float(math.hypot(p[0] - c[0], p[2] - c[2])), o.id, k, tr))
    cands.sort(key=lambda t: t[0])
    used_tracks: set[int] = set()
    out: dict[int, Track] = {}
    # each track goes to its nearest obstacle; each obstacle keeps its largest track
    by_obstacle: dict[int, list[Track]] = {}
    for _, oid, k, tr in cands:
        if k in used_tracks:
            continue
        used_tracks.add(k)
        by_obstacle.setdefault(oid, []).append(tr)
    for oid, trs in by_obstacle.items():
        out[oid] = max(trs, key=lambda t: (t.n_points, -t.id))
    return out


def _pct(a: list[float], q: float) -> float | None:
    return float(np.percentile(a, q)) if a else None


def score_tracking(frames: Iterable[tuple[Sequence[Track], object]], *, near_m: float = 2.0,
                   min_pixels: int | None = None, image_size: tuple[int, int] | None = None,
                   min_pixel_share: float = 0.003, depth_range=(0.3, 3.0), margin_m: float = 0.2,
                   settle_hits: int = 10, velocity_sigma_max: float | None = 0.15,
                   velocity_frame: str | None = None, censor_frames: int = 3) -> TrackingScore:
    """Score the tracks of a rendered sequence against its ground truth.

    Parameters
    ----------
    frames : iterable of (list of Track, FrameTruth)
        Each frame's reported tracks (:meth:`ObstacleTracker.update`) and its truth
        (:class:`quorumstereo.sequences.FrameTruth`).
    near_m : float, keyword-only
        Obstacles first visible within this distance make ``latency_near_max``.
    min_pixels : int, keyword-only
        Pixels (seen by both cameras) that make an obstacle visible; default
        ``min_pixel_share`` of ``image_size`` (or 200).
    depth_range : (float, float), keyword-only
        Only obstacles whose nearest visible point lies in this range count (the search's).
    margin_m : float, keyword-only
        See :func:`match_tracks_to_truth`.
    settle_hits : int, keyword-only
        Velocities are scored once a track has this many hits...
    velocity_sigma_max : float or None, keyword-only
        ... and its own velocity uncertainty (:attr:`Track.velocity_sigma`) is at most this,
        m/s (``None``: always). An obstacle cut by the border of the view has an uncertain
        lateral position and so an uncertain velocity, which the track says.
    velocity_frame : {"world", "rig"}, optional, keyword-only
        Truth velocity to compare with; default the tracks' own frame.
    censor_frames : int, keyword-only
        An obstacle never found that first became visible in the last this many frames is
        *censored* (:attr:`TrackingScore.latency_censored`): it does not make
        ``latency_near_max`` ``None``.

    Returns
    -------
    TrackingScore
    """
    if min_pixels is None:
        min_pixels = int(min_pixel_share * image_size[0] * image_size[1]) if image_size else 200
    dist_err: list[float] = []
    vel_err: list[float] = []
    seen: dict[int, list[tuple[int, int | None]]] = {}  # obstacle -> [(frame, matched id or None)]
    first_visible: dict[int, tuple[int, float]] = {}
    n_frames = visible = matched = vel_total = false_tracks = track_frames = matched_lost = lost_unmatched = 0
    per_obs_dist: dict[int, list[float]] = {}
    per_obs_vel: dict[int, list[float]] = {}
    per_obs_lost: dict[int, int] = {}
    for k, (tracks, truth) in enumerate(frames):
        n_frames += 1
        m = match_tracks_to_truth(tracks, truth, margin_m=margin_m, min_pixels=min_pixels, depth_range=depth_range)
        taken = {id(t) for t in m.values()}
        for t in tracks:
            if t.state == "confirmed":
                track_frames += 1
                false_tracks += id(t) not in taken
            elif t.state == "lost":
                lost_unmatched += id(t) not in taken
        for o in truth.obstacles:
            if not _visible(o, min_pixels=min_pixels, depth_range=depth_range):
                continue
            visible += 1
            first_visible.setdefault(o.id, (k, float(o.nearest_visible_z_m)))
            tr = m.get(o.id)
            seen.setdefault(o.id, []).append((k, None if tr is None else tr.id))
            if tr is None:
                continue
            matched += 1
            matched_lost += tr.state == "lost"
            per_obs_lost[o.id] = per_obs_lost.get(o.id, 0) + (tr.state == "lost")
            e = abs(tr.nearest_distance - o.nearest_visible_z_m) / o.nearest_visible_z_m
            dist_err.append(e)
            per_obs_dist.setdefault(o.id, []).append(e)
            vel_total += 1
            if tr.hits >= settle_hits and (velocity_sigma_max is None or tr.velocity_sigma <= velocity_sigma_max):
                frame = velocity_frame or tr.frame
                v_true = np.asarray(o.velocity_world if frame == "world" else o.velocity_rig)
                ev = float(math.hypot(tr.velocity_world[0] - v_true[0], tr.velocity_world[2] - v_true[2]))
                vel_err.append(ev)
                per_obs_vel.setdefault(o.id, []).append(ev)
    kept_total = counted_total = switches = 0
    latency: dict[int, int | None] = {}
    per_obstacle: dict[int, dict] = {}
    near_lat: list[int | None] = []
    censored: list[int] = []
    for oid, rows in seen.items():
        k0 = first_visible[oid][0]
        found = next((k for k, i in rows if i is not None), None)
        latency[oid] = None if found is None else found - k0 + 1
        if found is None and k0 >= n_frames - censor_frames:
            censored.append(oid)
        elif first_visible[oid][1] <= near_m:
            near_lat.append(latency[oid])
        ids_after = [i for k, i in rows if found is not None and k >= found]
        got = [i for i in ids_after if i is not None]
        mode = max(set(got), key=got.count) if got else None
        kept = sum(1 for i in ids_after if i is not None and i == mode)
        sw = sum(1 for a, b in zip(got, got[1:]) if a != b)
        kept_total += kept
        counted_total += len(ids_after)
        switches += sw
        per_obstacle[oid] = {
            "visible_frames": len(rows), "first_visible_frame": k0,
            "first_visible_distance_m": first_visible[oid][1], "latency_frames": latency[oid],
            "id": mode, "id_persistence": kept / len(ids_after) if ids_after else None, "id_switches": sw,
            "matched_frames": len(got), "matched_lost": per_obs_lost.get(oid, 0),
            "distance_error_median": _pct(per_obs_dist.get(oid, []), 50),
            "velocity_error_median": _pct(per_obs_vel.get(oid, []), 50),
            "velocity_error_max": max(per_obs_vel[oid]) if per_obs_vel.get(oid) else None,
        }
    if near_lat:
        near_max = None if any(x is None for x in near_lat) else max(near_lat)
    else:
        near_max = None
    return TrackingScore(
        frames=n_frames, visible=visible, matched=matched, distance_error_median=_pct(dist_err, 50),
        distance_error_p90=_pct(dist_err, 90),
        id_persistence=kept_total / counted_total if counted_total else None, id_switches=switches,
        latency_frames=latency, latency_near_max=near_max, latency_censored=sorted(censored),
        never_found=sum(1 for v in latency.values() if v is None), matched_lost=matched_lost,
        lost_unmatched=lost_unmatched, false_tracks=false_tracks,
        false_track_share=false_tracks / track_frames if track_frames else None,
        velocity_scored_share=len(vel_err) / vel_total if vel_total else None, velocity_error_median=_pct(vel_err, 50),
        velocity_error_p90=_pct(vel_err, 90), velocity_error_max=max(vel_err) if vel_err else None,
        per_obstacle=per_obstacle)
