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

:func:`score_tracking` scores tracks against the ground truth of a rendered sequence
(:mod:`quorumstereo.sequences`): nearest-distance error, id persistence, detection latency,
velocity error.
"""

from __future__ import annotations

import collections
import copy
import math
from dataclasses import dataclass, field, fields, replace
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
@dataclass
class _Measurement:
    points: np.ndarray          # (n, 3) rig frame
    front_rig: np.ndarray       # (3,)
    centroid_rig: np.ndarray
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    nearest: float
    front_f: np.ndarray         # (3,) in the filter's frame
    centroid_f: np.ndarray
    foot_lo: np.ndarray         # (2,) ground-plane footprint (x, z) in the filter's frame
    foot_hi: np.ndarray
    source_ids: list = field(default_factory=list)
    uv: np.ndarray | None = None    # (n, 2) left pixels
    disp: np.ndarray | None = None  # (n,) disparities
    truncated: bool = False         # cut by the image border or the far end of the volume
    points_f: np.ndarray | None = None  # (n, 3) the points in the filter's frame
    cut: int = 0                    # cut by the side border of the stereo view: -1 on the left
                                    # (the right image's left edge), +1 on the right, 2 both
    x_q: tuple = (0.0, 0.0)         # 10th and 90th percentiles of the points' rig-frame x
    anchored: bool = False          # its lateral position is taken from its edge away from the cut

    @property
    def at_side(self) -> bool:
        return self.cut != 0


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


@njit(cache=True, nogil=True)
def _measure_groups(ids, points, uv, disp, group_ids, T, has_T):
    """Each group's points (:func:`_group_stats`) and, with a pose (``has_T``), where they are in
    the filter's frame: ``(points, uv, disp, points_f, start, count, stats, geo)``, allocated
    here. ``points_f`` rows follow ``points``; ``geo[g]``: the front point and the centroid in
    the filter's frame (3 each) and the footprint's least and largest ``(x, z)`` (2 each).
    Without a pose ``points_f`` and ``geo`` are left empty."""
    n = ids.shape[0]
    k = group_ids.shape[0]
    p_g = np.empty((n, 3))
    uv_g = np.empty((n, 2))
    d_g = np.empty(n)
    start = np.empty(k, np.int64)
    count = np.empty(k, np.int64)
    stats = np.empty((k, _N_STATS))
    _group_stats(ids, points, uv, disp, group_ids, np.empty(n, np.int64), p_g, uv_g, d_g, start, count, np.empty(n),
                 stats)
    pf = np.empty((n if has_T else 0, 3))
    geo = np.empty((k if has_T else 0, 10))
    if has_T:
        c = np.empty(3)
        for g in range(k):
            if count[g] == 0:
                continue
            st = stats[g]
            _to_frame(T, st[0], st[1], st[2], geo[g, 0:3])
            _to_frame(T, st[3], st[4], st[5], geo[g, 3:6])
            lo0, lo2, hi0, hi2 = st[6], st[8], st[9], st[11]
            for q in range(4):  # the footprint's corners
                _to_frame(T, lo0 if q < 2 else hi0, 0.0, lo2 if q % 2 == 0 else hi2, c)
                if q == 0:
                    geo[g, 6], geo[g, 7], geo[g, 8], geo[g, 9] = c[0], c[2], c[0], c[2]
                else:
                    geo[g, 6] = min(geo[g, 6], c[0])
                    geo[g, 7] = min(geo[g, 7], c[2])
                    geo[g, 8] = max(geo[g, 8], c[0])
                    geo[g, 9] = max(geo[g, 9], c[2])
            for j in range(start[g], start[g] + count[g]):
                _to_frame(T, p_g[j, 0], p_g[j, 1], p_g[j, 2], pf[j])
    return p_g, uv_g, d_g, pf, start, count, stats, geo


_EYE4 = np.eye(4)


def _measure(points: np.ndarray, T: np.ndarray | None, ids: list, uv=None, disp=None, width=None,
             z_far=None, margin_px: float = 0.0, margin_m: float = 0.0) -> _Measurement:
    """The measurement of an obstacle's finite points (n >= 1, 3), rig frame, seen from pose
    ``T`` (the filter's frame; ``None``: the rig's)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    with_px = uv is not None and disp is not None
    if with_px:
        uv_a, d_a = np.ascontiguousarray(uv, dtype=np.float64), np.ascontiguousarray(disp, dtype=np.float64)
    else:  # the statistics take the pixels row by row with the points
        uv_a, d_a = np.zeros((points.shape[0], 2)), np.zeros(points.shape[0])
    _, _, _, pf, _, _, stats, geo = _measure_groups(
        np.zeros(points.shape[0], np.int64), points, uv_a, d_a, np.zeros(1, np.int64),
        _EYE4 if T is None else T, T is not None)
    if not with_px:
        stats[0, _S_U_RIGHT_MIN] = stats[0, _S_U_MAX] = np.nan  # as without pixels
    return _measurement(points, uv if with_px else None, disp if with_px else None, pf if T is not None else None,
                        stats[0], geo[0] if T is not None else None, ids, width, z_far, margin_px, margin_m)


def _measurement(points, uv, disp, points_f, stats, geo, ids: list, width, z_far, margin_px: float,
                 margin_m: float) -> _Measurement:
    """A :class:`_Measurement` from an obstacle's points (and pixels), their statistics (a row
    of :func:`_measure_groups`) and, with a pose, their ``points_f`` and ``geo`` row (``None``:
    the filter runs in the rig frame)."""
    front, cen, lo, hi = stats[_S_FRONT], stats[_S_CENTROID], stats[_S_LO], stats[_S_HI]
    if geo is None:
        front_f, cen_f = front, cen
        foot_lo, foot_hi = np.array([lo[0], lo[2]]), np.array([hi[0], hi[2]])
        points_f = points
    else:
        front_f, cen_f, foot_lo, foot_hi = geo[0:3], geo[3:6], geo[6:8], geo[8:10]
    # cut by a side border of the stereo view: -1 the right image's left edge (the left of the
    # view), +1 the left image's right edge, 2 both, 0 neither
    cut = 0
    if uv is not None and width is not None and uv.shape[0]:
        left = float(stats[_S_U_RIGHT_MIN]) < margin_px
        right = float(stats[_S_U_MAX]) > width - 1 - margin_px
        cut = 2 if (left and right) else (-1 if left else (1 if right else 0))
    # truncated: cut by a side border, or reaching the far end of the search
    truncated = bool(cut) or (z_far is not None and float(hi[2]) > z_far - margin_m)
    return _Measurement(points=points, front_rig=front, centroid_rig=cen, bbox_min=lo, bbox_max=hi,
                        nearest=float(front[2]), front_f=front_f, centroid_f=cen_f,
                        foot_lo=foot_lo, foot_hi=foot_hi, source_ids=list(ids),
                        uv=uv, disp=disp, truncated=truncated, points_f=points_f, cut=cut,
                        x_q=(float(stats[_S_XQ10]), float(stats[_S_XQ90])))


def _anchored(m: _Measurement, edge: tuple[float, float], T: np.ndarray | None) -> _Measurement:
    """A measurement cut by a side border, its lateral position taken from its other edge.

    The part of an obstacle that a side border leaves in view is a sliver that shrinks (or
    grows) as the obstacle slides out (or in); its median ``x`` slides with it, but its edge
    away from the border is the obstacle's own. ``edge`` holds the offsets of the obstacle's
    10th and 90th ``x`` percentiles from its median, from the last uncut measurement (or, for
    an obstacle first seen cut, from its first: a fixed reference on it all the same).
    """
    if m.cut == -1:
        x = m.x_q[1] - edge[1]
    elif m.cut == 1:
        x = m.x_q[0] + edge[0]
    else:
        return m
    front = m.front_rig.copy()
    front[0] = x
    front_f = front if T is None else T[:3, :3] @ front + T[:3, 3]
    m = copy.copy(m)  # dataclasses.replace, faster
    m.front_rig, m.front_f, m.anchored = front, front_f, True
    return m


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


def _footprint_gap(a_lo, a_hi, b_lo, b_hi) -> float:
    d = np.maximum(0.0, np.maximum(a_lo - b_hi, b_lo - a_hi))
    return float(math.hypot(d[0], d[1]))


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


class _KF:
    """Constant-velocity Kalman filter on the ground plane, state ``(x, z, vx, vz)``."""

    def __init__(self, xz: np.ndarray, R: np.ndarray, v_sigma: float):
        self.x = np.array([xz[0], xz[1], 0.0, 0.0])
        self.P = np.zeros((4, 4))
        self.P[:2, :2] = R
        self.P[2, 2] = self.P[3, 3] = v_sigma ** 2

    def predicted(self, dt: float, q: float) -> tuple[np.ndarray, np.ndarray]:
        x, P = np.empty(4), np.empty((4, 4))
        _kf_predict(self.x, self.P, float(dt), float(q), x, P)
        return x, P

    def update(self, x: np.ndarray, P: np.ndarray, z: np.ndarray, R: np.ndarray) -> None:
        self.x, self.P = np.empty(4), np.empty((4, 4))
        _kf_update(x, P, z, R, self.x, self.P)


class _TrackState:
    def __init__(self, uid: int, m: _Measurement, R: np.ndarray, t_ns: int, cfg: TrackerConfig):
        self.uid = uid
        self.id = -1
        self.kf = _KF(m.front_f[[0, 2]], R, cfg.init_velocity_sigma_mps)
        self.t_ns = t_ns
        self.y = float(m.front_f[1])
        self.hits = 1
        self.misses = 0
        self.misses_in_view = 0
        self.in_view = True
        self.age = 1
        self.first_ns = t_ns
        self.last_ns = t_ns
        self.confirmed = False
        self.seen_at: collections.deque = collections.deque(maxlen=cfg.view_memory_hits)
        self.n_typical = float(m.points.shape[0])  # running mean of its measurements' point counts
        # offsets of its 10th and 90th x percentiles from its median x: from its first
        # measurement, then from the last uncut one (see _anchored)
        self.edge = (float(m.front_rig[0]) - m.x_q[0], m.x_q[1] - float(m.front_rig[0]))
        self._store(m)
        self.pred = None

    def _store(self, m: _Measurement) -> None:
        self.last = m
        # where it was seen over its last few hits (the filter's frame, at most _VIEW_POINTS
        # points each), with the filter's position then (called after the update): what "in
        # view" is judged on. The filter's, not the measured front point: the front of a
        # sliver cut by the border lies off the obstacle's, and the points do not move with it
        pts = m.points_f if m.points_f is not None else np.zeros((0, 3))
        if pts.shape[0] > _VIEW_POINTS:
            pts = pts[::-(-pts.shape[0] // _VIEW_POINTS)]
        self.seen_at.append((pts, self.kf.x[:2].copy()))
        self.centroid_offset = m.centroid_f - m.front_f
        xz = m.front_f[::2]
        self.foot_lo = m.foot_lo - xz
        self.foot_hi = m.foot_hi - xz


# ---------------------------------------------------------------------- tracker
class ObstacleTracker:
    """Keeps ids, velocities and hysteresis for the obstacles of a stream.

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
        self.reset()
        from .warmup import warm_up

        warm_up()  # the kernels now, not when the first obstacle appears (quorumstereo.warmup)

    def reset(self) -> None:
        """Forget every track (ids start again at 0)."""
        self._tracks: list[_TrackState] = []
        self._next_uid = 0
        self._next_id = 0
        self._frame: str | None = None
        self._last_T: np.ndarray | None = None
        self._last_t: int | None = None
        self.frames = 0
        self._all: list[Track] = []

    @property
    def frame(self) -> str | None:
        """``"world"`` or ``"rig"`` once the first frame is in (the frame the filter runs in)."""
        return self._frame

    @property
    def ids_issued(self) -> int:
        """How many tracks have been confirmed (and given an id) since the last reset."""
        return self._next_id

    def all_tracks(self) -> list[Track]:
        """Every live track of the last frame, tentative ones included."""
        return list(self._all)

    @staticmethod
    def _strong(m: _Measurement, cfg: TrackerConfig) -> bool:
        """Whether measurement ``m`` alone confirms a track (``confirm_points``)."""
        return cfg.confirm_points is not None and m.points.shape[0] >= cfg.confirm_points

    def _meas_cov(self, m: _Measurement, G: tuple | None) -> np.ndarray:
        """Measurement noise of ``m``'s front point (x, z), in the filter's frame; ``G``
        (``g00, g01, g10, g11``) rotates the rig's ground plane into it (``None``: the rig frame)."""
        z = max(float(m.front_rig[2]), 0.2)
        s_z = self.config.meas_sigma_m * z * z + 0.01
        s_x = self.config.meas_sigma_m * z + 0.02
        if m.anchored:  # cut by a side border, placed by its other edge
            s_x = 2.0 * s_x
        elif m.truncated:  # the visible part slides along the border: its lateral position says little
            s_x = max(s_x, self.config.truncated_sigma_m)
        vx, vz = s_x ** 2, s_z ** 2
        if G is None:
            return np.array([[vx, 0.0], [0.0, vz]])
        g00, g01, g10, g11 = G  # G diag(vx, vz) G^T
        a0, a1, b0, b1 = g00 * vx, g01 * vz, g10 * vx, g11 * vz
        return np.array([[a0 * g00 + a1 * g01, a0 * g10 + a1 * g11], [b0 * g00 + b1 * g01, b0 * g10 + b1 * g11]])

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
        cfg = self.config
        if isinstance(t_ns, bool) or not isinstance(t_ns, (int, np.integer)):
            raise TypeError(f"t_ns must be an integer number of nanoseconds, got {t_ns!r}")
        t_ns = int(t_ns)
        if self._last_t is not None and t_ns < self._last_t:
            raise ValueError(f"timestamps must not go back: {t_ns} after {self._last_t}")
        T = None
        if T_world_rig is not None:
            T = np.asarray(T_world_rig, dtype=np.float64)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise ValueError(f"T_world_rig must be a finite (4, 4) matrix, got shape {T.shape}")
        if self._frame is None:
            self._frame = "world" if T is not None else "rig"
        if self._frame == "world":
            if T is None:
                T = self._last_T
            self._last_T = T
        T_f = T if self._frame == "world" else None  # transform into the filter's frame
        # rig (x, z) -> the filter's (x, z)
        G_f = None if T_f is None else (float(T_f[0, 0]), float(T_f[0, 2]), float(T_f[2, 0]), float(T_f[2, 2]))
        T_out = T  # for world coordinates in the output (may exist in rig mode too)
        self._last_t = t_ns
        self.frames += 1

        # measurements
        meas: list[_Measurement] = []
        ids = np.asarray(result.obstacle)
        pts_all = np.asarray(result.points, dtype=np.float64)
        uv_all = np.asarray(result.uv, dtype=np.float64)
        d_all = np.asarray(result.disparity, dtype=np.float64)
        width = int(result.rig.width)
        z_far = float(result.volume.z_m[1])
        edge = dict(width=width, z_far=z_far, margin_px=cfg.border_margin_px, margin_m=cfg.far_margin_m)
        if result.obstacles:
            # the finite points of each obstacle (in their order), their statistics and their
            # place in the filter's frame, at once
            group_of: dict = {}
            for ob in result.obstacles:
                group_of.setdefault(ob.id, len(group_of))
            p_g, uv_g, d_g, pf_g, start, count, stats, geo = _measure_groups(
                ids, pts_all, uv_all, d_all, np.array(list(group_of), dtype=np.int64),
                _EYE4 if T_f is None else T_f, T_f is not None)
            start_l, count_l = start.tolist(), count.tolist()
            for ob in result.obstacles:
                g = group_of[ob.id]
                if count_l[g] < cfg.min_points:
                    continue
                a, b = start_l[g], start_l[g] + count_l[g]
                meas.append(_measurement(p_g[a:b], uv_g[a:b], d_g[a:b], None if T_f is None else pf_g[a:b], stats[g],
                                         None if T_f is None else geo[g], [ob.id], **edge))
        self._edge = edge

        # predict
        q = cfg.accel_sigma_mps2 ** 2
        for tr in self._tracks:
            dt = (t_ns - tr.t_ns) * 1e-9
            if dt <= 0:
                dt = cfg.default_dt_s if tr.t_ns != t_ns else 0.0
            tr.pred = tr.kf.predicted(dt, q)
            tr.dt = dt

        # associate, nearest first, confirmed tracks preferred
        pairs = []
        for i, tr in enumerate(self._tracks):
            xp, Pp = tr.pred
            s = math.sqrt(max(Pp[0, 0], Pp[1, 1]))
            gate = min(max(cfg.gate_m, cfg.gate_sigma * s), max(cfg.gate_m, cfg.gate_max_m))
            for j, m in enumerate(meas):
                d = float(math.hypot(m.front_f[0] - xp[0], m.front_f[2] - xp[1]))
                if d <= gate:
                    pairs.append((d + (0.0 if tr.confirmed else 0.05), i, j))
        pairs.sort()
        t_of: dict[int, int] = {}
        m_of: dict[int, int] = {}
        for _, i, j in pairs:
            if i in t_of or j in m_of:
                continue
            t_of[i] = j
            m_of[j] = i
        # fold fragments into the measurement their track took
        absorbed: set[int] = set()
        if cfg.merge_gap_m > 0 and t_of:
            for j, m in enumerate(meas):
                if j in m_of:
                    continue
                best = None
                for i, jj in t_of.items():
                    mm = meas[jj]
                    tr = self._tracks[i]
                    xp = tr.pred[0]
                    # the track's predicted footprint, and the footprint of what it took
                    g1 = _footprint_gap(m.foot_lo, m.foot_hi, mm.foot_lo, mm.foot_hi)
                    g2 = _footprint_gap(m.foot_lo, m.foot_hi, xp[:2] + tr.foot_lo, xp[:2] + tr.foot_hi)
                    g = min(g1, g2)
                    if g <= cfg.merge_gap_m and (best is None or g < best[0]):
                        best = (g, i)
                if best is not None:
                    absorbed.add(j)
                    i = best[1]
                    jj = t_of[i]
                    mm = meas[jj]
                    meas[jj] = _measure(np.vstack([mm.points, m.points]), T_f, mm.source_ids + m.source_ids,
                                        np.vstack([mm.uv, m.uv]), np.concatenate([mm.disp, m.disp]),
                                        **self._edge)

        # update
        survivors = []
        for i, tr in enumerate(self._tracks):
            xp, Pp = tr.pred
            if i in t_of:
                m = meas[t_of[i]]
                if m.at_side and tr.edge is not None:
                    m = _anchored(m, tr.edge, T_f)
                elif not m.at_side:
                    if tr.last.anchored and tr.last.cut in (-1, 1):
                        # seen whole again after being placed by its edge: the filter followed
                        # that edge's reference, which moves to the median now (no motion)
                        ref = m.x_q[1] - tr.edge[1] if tr.last.cut == -1 else m.x_q[0] + tr.edge[0]
                        dx = float(m.front_rig[0]) - ref
                        if T_f is None:
                            xp = xp + np.array([dx, 0.0, 0.0, 0.0])
                        else:
                            xp = xp + np.array([dx * T_f[0, 0], dx * T_f[2, 0], 0.0, 0.0])
                    if m.points.shape[0] >= _EDGE_MIN_POINTS:
                        tr.edge = (float(m.front_rig[0]) - m.x_q[0], m.x_q[1] - float(m.front_rig[0]))
                Rm = self._meas_cov(m, G_f)
                n = m.points.shape[0]
                partial = n < _PARTIAL_SHARE * tr.n_typical
                if partial:
                    # a few of its usual points: a part of it (what is left of it at a border,
                    # another face), which says little about where the whole of it is
                    Rm = Rm * (tr.n_typical / n)
                tr.n_typical += (_N_TYPICAL_RATE_PARTIAL if partial else _N_TYPICAL_RATE) * (n - tr.n_typical)
                if m.at_side:
                    # while a side border cuts it, what is seen of it changes as it slides (its
                    # nearest point goes from one face to another): the step into this frame
                    # gets the process noise of a less steady motion, so that the filter
                    # neither trusts nor keeps long a velocity learnt from such measurements
                    xp, Pp = tr.kf.predicted(tr.dt, q * cfg.cut_accel_factor ** 2)
                if tr.confirmed:
                    # what the colony finds of an obstacle can be another face of it (the side
                    # of a box, deeper than its front, when the front slides out of the view):
                    # a measurement far from the prediction is trusted less, the further the less
                    nis = _kf_nis(xp, Pp, m.front_f[::2], Rm)
                    if nis > _NIS_MAX:
                        Rm = Rm * (nis / _NIS_MAX)
                tr.kf.update(xp, Pp, m.front_f[::2], Rm)
                strong_hit = self._strong(m, cfg)
                tr.y = 0.7 * tr.y + 0.3 * float(m.front_f[1])
                tr._store(m)
                tr.hits += 1
                tr.misses = 0
                tr.last_ns = t_ns
                tr.seen = True
                tr.misses_in_view = 0
                tr.in_view = True
            else:
                tr.kf.x, tr.kf.P = xp, Pp
                strong_hit = False
                tr.misses += 1
                tr.seen = False
                tr.in_view = self._predicted_in_view(tr, xp, T_f, result)
                tr.misses_in_view += tr.in_view
            tr.t_ns = t_ns
            tr.age += 1
            if not tr.confirmed and (tr.hits >= cfg.confirm_hits or strong_hit):
                tr.confirmed = True
                tr.id = self._next_id
                self._next_id += 1
            if tr.confirmed:
                keep = tr.misses_in_view <= cfg.max_misses and tr.misses <= max(cfg.max_misses,
                                                                                 cfg.max_misses_out_of_view)
            else:
                keep = tr.misses <= cfg.tentative_max_misses
            if keep:
                survivors.append(tr)
        for j, m in enumerate(meas):
            if j in m_of or j in absorbed:
                continue
            tr = _TrackState(self._next_uid, m, self._meas_cov(m, G_f), t_ns, cfg)
            self._next_uid += 1
            tr.seen = True
            if cfg.confirm_hits <= 1 or self._strong(m, cfg):
                tr.confirmed = True
                tr.id = self._next_id
                self._next_id += 1
            survivors.append(tr)
        self._tracks = survivors
        self._all = [self._record(tr, T_f, T_out) for tr in self._tracks]
        reported = [r for r in self._all if r.state != "tentative"]
        reported.sort(key=lambda r: (r.nearest_distance if math.isfinite(r.nearest_distance) else math.inf, r.id))
        return reported

    def _predicted_in_view(self, tr: _TrackState, xp: np.ndarray, T_f, result: LocateResult) -> bool:
        """Whether the points a track was seen at over its last hits, moved with its
        prediction, would be in the stereo view now (so that not seeing it is a miss)."""
        if tr.last.at_side:
            # last seen cut by the side border, and now not at all: it slid out of the view
            # (the points seen on a sliver at the border are no guide: the filter follows the
            # sliver as it slides, and would predict them back into the view)
            return False
        parts = [pts + np.array([xp[0] - f[0], 0.0, xp[1] - f[1]]) for pts, f in tr.seen_at if pts.shape[0]]
        if not parts:
            return True
        p = np.vstack(parts)
        if T_f is not None:
            R, r = T_f[:3, :3], T_f[:3, 3]
            p = (p - r) @ R  # world -> the current rig frame
        share = share_in_view(p, result.rig, result.volume, margin_px=self.config.border_margin_px)
        return share >= self.config.in_view_share

    def _record(self, tr: _TrackState, T_f, T_out) -> Track:
        x = tr.kf.x
        front_f = np.array([x[0], tr.y, x[1]])
        cen_f = front_f + tr.centroid_offset
        if T_f is not None:
            R, r = T_f[:3, :3], T_f[:3, 3]
            front_rig = R.T @ (front_f - r)
            cen_rig = R.T @ (cen_f - r)
            front_w, cen_w = front_f, cen_f
        else:
            front_rig, cen_rig = front_f, cen_f
            if T_out is not None:
                R, r = T_out[:3, :3], T_out[:3, 3]
                front_w, cen_w = R @ front_f + r, R @ cen_f + r
            else:
                front_w = cen_w = None
        state = "tentative" if not tr.confirmed else ("confirmed" if tr.seen else "lost")
        P = tr.kf.P
        m = tr.last
        return Track(id=tr.id, state=state, nearest_distance=float(front_rig[2]),
                     nearest_distance_measured=float(m.nearest) if tr.seen else None,
                     front_rig=front_rig, front_world=front_w, centroid_rig=cen_rig, centroid_world=cen_w,
                     velocity_world=np.array([x[2], 0.0, x[3]]),
                     velocity_sigma=float(math.sqrt(max(0.0, 0.5 * (P[2, 2] + P[3, 3])))),
                     frame=self._frame or "rig", bbox_min=m.bbox_min.copy(), bbox_max=m.bbox_max.copy(),
                     n_points=int(m.points.shape[0]), age=tr.age, hits=tr.hits, misses=tr.misses,
                     first_seen_ns=tr.first_ns, last_seen_ns=tr.last_ns,
                     obstacles=tuple(map(int, m.source_ids)) if tr.seen else (), truncated=bool(m.truncated),
                     in_view=bool(tr.seen or tr.in_view))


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
