"""Grid path search on the obstacle map: a route to the goal around what the robot has seen.

The reactive policy (:mod:`quorumstereo.policy`) weighs the headings from where the robot
stands; behind a U-shaped arrangement of obstacles, or a wall with a gap off to the side, the
straight bearing to the goal leads it into a trap. :class:`GridPlanner` gives it a better
bearing: the direction of a feasible path to the goal on an occupancy grid of the known
obstacle points.

How it works, stated once
-------------------------
All coordinates are ``(x, z)`` in the floor plane of one frame (the world frame in the
simulator; any frame will do as long as the points, the start and the goal share it), metres.

1. **Grid.** Cells of ``cell_m`` cover the box around the start, the goal and the obstacle
   points near them (``max_range_m``), padded by ``pad_m``. A cell holding a point is
   occupied; every other cell is free, *unknown included* (what the cameras have not seen yet
   is assumed passable: the reactive layer looks before the robot drives there).
2. **Inflation.** The distance from each cell to the nearest occupied one
   (:func:`cv2.distanceTransform`, exact Euclidean) says where the robot's centre may go: a
   cell nearer than ``clearance_m`` (the robot's half-width plus a small margin) is lethal;
   between ``clearance_m`` and ``comfort_m`` a cell costs up to ``1 + comfort_weight`` times
   its length, so that paths keep to the middle of gaps when they can. Given the ground seen
   so far (``plan(..., seen=, unseen_cost=)``), a cell not seen costs ``unseen_cost`` times as
   much: routes keep to ground the cameras have looked at when they can (behind a wall is
   never seen).
3. **Search.** Dijkstra from the goal (every free cell within ``goal_tolerance_m`` of it is a
   source) over the 8-connected free cells gives each cell its cost to go (compiled with numba;
   a few milliseconds for a room). From the start, the path descends that field. A start inside
   the lethal zone (the robot stands near something) leaves through the nearest free cell
   within ``escape_m``.
4. **Carrot.** :meth:`Plan.carrot` gives the point the robot should steer at: among the points
   within ``lookahead_m`` that a straight segment from the robot reaches without entering the
   lethal zone, the one of least segment length plus cost to go (an any-angle first step: the
   grid's own path would start along one of its 8 directions).

No path (the goal walled off by known points, or the start boxed in): :attr:`Plan.found` is
``False`` and :attr:`Plan.reason` says why.

The kernels are compiled (or loaded from numba's cache) when the first :class:`GridPlanner` is
made (:func:`warm_up`), not at its first plan: a control loop that meets its first obstacle
would otherwise stall there, for about 2.5 s on a cold cache (a fresh install) and a few
milliseconds from the cache.

Examples
--------
>>> import numpy as np
>>> x = np.r_[np.arange(-4.0, -0.3, 0.04), np.arange(0.35, 4.0, 0.04)]  # a wall, a gap at x = 0
>>> wall = np.c_[x, np.full_like(x, 1.5)]
>>> plan = GridPlanner().plan(wall, start_xz=(1.0, 0.0), goal_xz=(1.0, 3.0))
>>> bool(plan.found and abs(plan.path_xz[np.argmin(abs(plan.path_xz[:, 1] - 1.5)), 0]) < 0.1)
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

__all__ = ["GridPlanner", "Plan", "warm_up"]

_SQRT2 = math.sqrt(2.0)


# ------------------------------------------------------------------ compiled search
@njit(cache=True, nogil=True)
def _heap_push(hk, hv, n, key, val):
    i = n
    hk[i] = key
    hv[i] = val
    while i > 0:
        p = (i - 1) >> 1
        if hk[p] <= hk[i]:
            break
        hk[p], hk[i] = hk[i], hk[p]
        hv[p], hv[i] = hv[i], hv[p]
        i = p
    return n + 1


@njit(cache=True, nogil=True)
def _heap_pop(hk, hv, n):
    key, val = hk[0], hv[0]
    n -= 1
    hk[0] = hk[n]
    hv[0] = hv[n]
    i = 0
    while True:
        a = 2 * i + 1
        if a >= n:
            break
        b = a + 1
        c = b if (b < n and hk[b] < hk[a]) else a
        if hk[i] <= hk[c]:
            break
        hk[c], hk[i] = hk[i], hk[c]
        hv[c], hv[i] = hv[i], hv[c]
        i = c
    return key, val, n


@njit(cache=True, nogil=True)
def _dijkstra(step_cost, sources):
    """Cost to go from every cell to the nearest source, over cells of finite ``step_cost``.

    ``step_cost[i, j]`` is the cost per cell length of entering cell ``(i, j)`` (``inf``:
    lethal). 8-connected; a diagonal move costs ``sqrt 2`` times the mean of the two cells'
    costs, a straight one the mean; diagonal moves may not cut a lethal corner.
    """
    nx, nz = step_cost.shape
    field = np.full((nx, nz), np.inf)
    cap = 8 * nx * nz + sources.shape[0] + 8
    hk = np.empty(cap)
    hv = np.empty(cap, np.int64)
    n = 0
    for s in range(sources.shape[0]):
        i, j = sources[s, 0], sources[s, 1]
        if np.isfinite(step_cost[i, j]) and field[i, j] > 0.0:
            field[i, j] = 0.0
            n = _heap_push(hk, hv, n, 0.0, i * nz + j)
    di = np.array([1, -1, 0, 0, 1, 1, -1, -1])
    dj = np.array([0, 0, 1, -1, 1, -1, 1, -1])
    while n > 0:
        key, v, n = _heap_pop(hk, hv, n)
        i, j = v // nz, v % nz
        if key > field[i, j]:
            continue
        c0 = step_cost[i, j]
        for k in range(8):
            a, b = i + di[k], j + dj[k]
            if a < 0 or b < 0 or a >= nx or b >= nz:
                continue
            c1 = step_cost[a, b]
            if not np.isfinite(c1):
                continue
            if k >= 4:
                if not (np.isfinite(step_cost[a, j]) and np.isfinite(step_cost[i, b])):
                    continue
                d = key + 1.4142135623730951 * 0.5 * (c0 + c1)
            else:
                d = key + 0.5 * (c0 + c1)
            if d < field[a, b]:
                field[a, b] = d
                n = _heap_push(hk, hv, n, d, a * nz + b)
    return field


@njit(cache=True, nogil=True)
def _descend(field, i, j, max_len):
    """Cells from ``(i, j)`` down the cost-to-go field to a source (field 0)."""
    nx, nz = field.shape
    out = np.empty((max_len, 2), np.int64)
    out[0, 0], out[0, 1] = i, j
    m = 1
    while m < max_len and field[i, j] > 0.0:
        best, bi, bj = field[i, j], -1, -1
        for a in range(max(i - 1, 0), min(i + 2, nx)):
            for b in range(max(j - 1, 0), min(j + 2, nz)):
                if field[a, b] < best:
                    best, bi, bj = field[a, b], a, b
        if bi < 0:
            break
        i, j = bi, bj
        out[m, 0], out[m, 1] = i, j
        m += 1
    return out[:m]


@njit(cache=True, nogil=True)
def _flood(passable, si, sj, r):
    """Cells within ``r`` cells (Chebyshev) of ``(si, sj)`` reached 4-connected over ``passable``
    (a 4-connected walk cannot cross an 8-connected line of points)."""
    nx, nz = passable.shape
    out = np.zeros((nx, nz), np.bool_)
    q = np.empty((nx * nz, 2), np.int64)
    q[0, 0], q[0, 1] = si, sj
    out[si, sj] = True
    head, tail = 0, 1
    di = np.array([1, -1, 0, 0])
    dj = np.array([0, 0, 1, -1])
    while head < tail:
        i, j = q[head, 0], q[head, 1]
        head += 1
        for k in range(4):
            a, b = i + di[k], j + dj[k]
            if a < 0 or b < 0 or a >= nx or b >= nz or abs(a - si) > r or abs(b - sj) > r:
                continue
            if out[a, b] or not passable[a, b]:
                continue
            out[a, b] = True
            q[tail, 0], q[tail, 1] = a, b
            tail += 1
    return out


# ------------------------------------------------------------------ the planner
@dataclass(frozen=True)
class Plan:
    """The result of :meth:`GridPlanner.plan`.

    Attributes
    ----------
    found : bool
        A path to the goal exists on the grid.
    path_xz : (K, 2) float ndarray
        The path from the start to the goal (empty without one), cell centres, the start first.
    length_m : float
        Its length (``inf`` without one); 8-connected moves make it up to 8 % longer than the
        shortest path in the plane.
    straight_m : float
        The straight distance from the start to the goal.
    reason : str
        A short sentence: the route, or why there is none.
    nearest_xz : (2,) float ndarray or None
        The obstacle point the path passes nearest (what shapes the route).
    nearest_m : float or None
        Its distance from the path.
    clearance_m : float
        The lethal distance used (the robot's centre keeps at least this far from every point).
    ms : float
        Time the search took.
    """

    found: bool
    path_xz: np.ndarray
    length_m: float
    straight_m: float
    reason: str
    nearest_xz: np.ndarray | None
    nearest_m: float | None
    clearance_m: float
    ms: float
    _lethal: np.ndarray | None = None
    _field: np.ndarray | None = None
    _origin: tuple[float, float] = (0.0, 0.0)
    _cell: float = 0.05
    _points: np.ndarray | None = None

    @property
    def detour(self) -> bool:
        """Whether the path is markedly longer than the straight line (more than 10 % and 0.2 m)."""
        return self.found and self.length_m > max(1.1 * self.straight_m, self.straight_m + 0.2)

    def carrot(self, xz, lookahead_m: float = 1.2, n_rays: int = 120) -> np.ndarray | None:
        """The point to steer at from ``xz``, or ``None`` without a path.

        Any-angle, one step: among the points a straight segment from ``xz`` reaches within
        ``lookahead_m`` without entering the lethal zone (rays every ``360 / n_rays`` degrees;
        leaving the lethal zone the robot stands in is allowed), the one of least ``segment
        length + cost to go``. In open space it lies on the straight line to the goal (the
        grid's 8-connected path would start along a diagonal); round a corner, on the way
        round it. The grid's distances are between cell centres, a few centimetres off the
        points' own: the chosen segment is checked against the points themselves, and the
        best candidate whose segment keeps ``clearance_m`` from every point (or does not come
        nearer one the robot is nearer already) is taken.
        """
        if not self.found or self.path_xz.shape[0] == 0:
            return None
        q = np.asarray(xz, float).reshape(2)
        field, lethal, c = self._field, self._lethal, self._cell
        if field is None:
            return self.path_xz[min(1, self.path_xz.shape[0] - 1)].copy()
        nx, nz = field.shape
        a = np.arange(n_rays) * (2 * math.pi / n_rays)
        s = np.arange(1, int(math.ceil(lookahead_m / (0.5 * c))) + 1) * (0.5 * c)
        X = q[0] + np.cos(a)[:, None] * s[None, :]
        Z = q[1] + np.sin(a)[:, None] * s[None, :]
        i = np.floor((X - self._origin[0]) / c).astype(np.int64)
        j = np.floor((Z - self._origin[1]) / c).astype(np.int64)
        inside = (i >= 0) & (j >= 0) & (i < nx) & (j < nz)
        i, j = np.clip(i, 0, nx - 1), np.clip(j, 0, nz - 1)
        hit = lethal[i, j] & inside
        # a ray may start in the lethal zone (the robot is near something) but not re-enter it
        free_seen = np.cumsum(~hit, axis=1) > 0
        bad = np.cumsum(hit & free_seen, axis=1) > 0
        cost = np.where(inside & ~hit & ~bad, s[None, :] + field[i, j], np.inf)
        flat = cost.ravel()
        n_ok = int(np.isfinite(flat).sum())
        if n_ok == 0:
            return self.path_xz[min(1, self.path_xz.shape[0] - 1)].copy()
        order = np.argsort(flat, kind="stable")[:min(n_ok, 64)]
        k = self._exact_clear(q, X.ravel()[order], Z.ravel()[order])
        k = int(order[0] if k < 0 else order[k])
        r, m = divmod(k, s.size)
        return np.array([X[r, m], Z[r, m]])

    def _exact_clear(self, q: np.ndarray, X: np.ndarray, Z: np.ndarray) -> int:
        """Index of the first end point whose segment from ``q`` keeps the clearance from the
        points themselves (0 when no point is near enough to matter, -1 when none does)."""
        P = self._points
        if P is None or P.shape[0] == 0:
            return 0
        reach = float(np.max(np.hypot(X - q[0], Z - q[1]))) + self.clearance_m
        d_now = np.hypot(P[:, 0] - q[0], P[:, 1] - q[1])
        near = d_now < reach
        if not near.any():
            return 0
        P, allowed = P[near], np.minimum(d_now[near], self.clearance_m) - 1e-6
        for k in range(X.size):
            e = np.array([X[k] - q[0], Z[k] - q[1]])
            L2 = float(e @ e)
            t = np.clip(((P[:, 0] - q[0]) * e[0] + (P[:, 1] - q[1]) * e[1]) / max(L2, 1e-12), 0.0, 1.0)
            d = np.hypot(P[:, 0] - q[0] - t * e[0], P[:, 1] - q[1] - t * e[1])
            if np.all(d >= allowed):
                return k
        return -1


_WARM = False


def warm_up() -> None:
    """Compile, or load from numba's cache, every search kernel now (once per process).

    :class:`GridPlanner` calls it when it is made, so that no plan in a control loop pays for
    it; one kernel (the escape from a lethal start) may otherwise first run many minutes in.
    """
    global _WARM
    if _WARM:
        return
    free = np.ones((3, 3), bool)
    field = _dijkstra(np.ones((3, 3)), np.zeros((1, 2), np.int64))
    _descend(field, 2, 2, 8)
    _flood(free, 1, 1, 1)
    _WARM = True


class GridPlanner:
    """Shortest paths on an inflated occupancy grid of obstacle points (see the module).

    Parameters
    ----------
    cell_m : float
        Grid cell size.
    clearance_m : float
        The robot's centre never comes nearer a point than this (half the robot's width plus a
        margin for the points' and the pose's error).
    comfort_m, comfort_weight : float
        Between ``clearance_m`` and ``comfort_m`` from a point, a cell costs up to ``1 +
        comfort_weight`` times its length (linearly less further out).
    pad_m : float
        Free border around the start, the goal and the points.
    max_range_m : float
        Points farther than this from both the start and the goal are ignored (a bound on the
        grid).
    escape_m : float
        A start in the lethal zone leaves through a free cell within this distance.
    goal_tolerance_m : float
        Every free cell within this of the goal is a goal.
    stick, stick_m : float
        Hysteresis of replanning (see :meth:`plan`'s ``previous``).
    """

    def __init__(self, *, cell_m: float = 0.05, clearance_m: float = 0.25, comfort_m: float = 0.45,
                 comfort_weight: float = 3.0, pad_m: float = 1.0, max_range_m: float = 8.0,
                 escape_m: float = 0.4, goal_tolerance_m: float = 0.15, stick: float = 0.25,
                 stick_m: float = 0.15):
        for name, v in (("cell_m", cell_m), ("clearance_m", clearance_m), ("comfort_m", comfort_m),
                        ("pad_m", pad_m), ("max_range_m", max_range_m), ("escape_m", escape_m),
                        ("goal_tolerance_m", goal_tolerance_m), ("comfort_weight", comfort_weight)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0; got {v!r}")
        if cell_m <= 0:
            raise ValueError(f"cell_m must be positive; got {cell_m!r}")
        if comfort_m < clearance_m:
            raise ValueError(f"comfort_m ({comfort_m}) must not be smaller than clearance_m ({clearance_m})")
        self.cell = float(cell_m)
        self.clearance = float(clearance_m)
        self.comfort = float(comfort_m)
        self.comfort_weight = float(comfort_weight)
        self.pad = float(pad_m)
        self.max_range = float(max_range_m)
        self.escape = float(escape_m)
        self.goal_tolerance = float(goal_tolerance_m)
        if not 0.0 <= stick < 1.0:
            raise ValueError(f"stick must be in [0, 1); got {stick!r}")
        self.stick = float(stick)
        self.stick_m = float(stick_m)
        warm_up()

    def plan(self, points_xz, start_xz, goal_xz, previous: Plan | None = None, *, seen=None,
             unseen_cost: float = 1.0) -> Plan:
        """A path from ``start_xz`` to ``goal_xz`` around ``points_xz`` ((N, 2), same frame).

        ``previous``: the last plan; cells within ``stick_m`` of its path cost ``1 - stick``
        times as much, so that a replan keeps to the way already taken unless another is
        clearly shorter (without it, two ways of nearly equal length round an obstacle make
        the route, and the robot, swing from one to the other as the map changes).

        ``seen``: the ground looked at so far, anything with a ``seen_at((N, 2) xz) -> (N,)
        bool`` method in the same frame (:class:`quorumstereo.policy.SeenGround`); a cell whose
        centre is not seen costs ``unseen_cost`` (>= 1) times as much.
        """
        import time

        t0 = time.perf_counter()
        s = np.asarray(start_xz, float).reshape(2)
        g = np.asarray(goal_xz, float).reshape(2)
        straight = float(math.hypot(*(g - s)))
        pts = np.asarray(points_xz, float).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if pts.shape[0]:
            near = ((np.hypot(pts[:, 0] - s[0], pts[:, 1] - s[1]) < self.max_range)
                    | (np.hypot(pts[:, 0] - g[0], pts[:, 1] - g[1]) < self.max_range))
            pts = pts[near]
        allp = np.vstack([pts, s[None], g[None]])
        lo = allp.min(axis=0) - self.pad
        hi = allp.max(axis=0) + self.pad
        c = self.cell
        lo = np.floor(lo / c) * c
        nx, nz = (int(v) for v in np.ceil((hi - lo) / c).astype(np.int64) + 1)
        occ_free = np.full((nx, nz), 255, np.uint8)
        if pts.shape[0]:
            ij = np.floor((pts - lo) / c).astype(np.int64)
            occ_free[ij[:, 0], ij[:, 1]] = 0
        if pts.shape[0]:
            dist = cv2.distanceTransform(occ_free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).astype(np.float64) * c
        else:
            dist = np.full((nx, nz), np.inf)
        lethal = dist < self.clearance
        span = max(self.comfort - self.clearance, 1e-9)
        step = 1.0 + self.comfort_weight * np.clip((self.comfort - dist) / span, 0.0, 1.0)
        if previous is not None and previous.found and previous.path_xz.shape[0] > 1 and self.stick > 0:
            seg = previous.path_xz
            n = np.maximum(2, np.ceil(np.hypot(*np.diff(seg, axis=0).T) / (0.5 * c)).astype(np.int64) + 1)
            dense = np.vstack([seg[k] + np.linspace(0, 1, n[k])[:, None] * (seg[k + 1] - seg[k])
                               for k in range(seg.shape[0] - 1)])
            ij = np.floor((dense - lo) / c).astype(np.int64)
            ok_ij = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < nx) & (ij[:, 1] < nz)
            mark = np.zeros((nx, nz), np.uint8)
            mark[ij[ok_ij, 0], ij[ok_ij, 1]] = 1
            r = max(1, int(round(self.stick_m / c)))
            mark = cv2.dilate(mark, np.ones((2 * r + 1, 2 * r + 1), np.uint8))
            step = np.where(mark > 0, step * (1.0 - self.stick), step)
        if seen is not None and unseen_cost != 1.0:
            if not (math.isfinite(unseen_cost) and unseen_cost >= 1.0):
                raise ValueError(f"unseen_cost must be a finite number >= 1; got {unseen_cost!r}")
            centres = lo + (np.stack(np.mgrid[0:nx, 0:nz], axis=-1).reshape(-1, 2) + 0.5) * c
            is_seen = np.asarray(seen.seen_at(centres), bool).reshape(nx, nz)
            step = np.where(is_seen, step, step * float(unseen_cost))
        step = np.where(lethal, np.inf, step)

        def cell_of(p):
            return (int(np.clip(math.floor((p[0] - lo[0]) / c), 0, nx - 1)),
                    int(np.clip(math.floor((p[1] - lo[1]) / c), 0, nz - 1)))

        def centre(ij):
            return lo + (np.asarray(ij, float) + 0.5) * c

        # goal sources: free cells within the tolerance
        gi, gj = cell_of(g)
        r = int(math.ceil(self.goal_tolerance / c)) + 1
        ii, jj = np.mgrid[max(gi - r, 0):min(gi + r + 1, nx), max(gj - r, 0):min(gj + r + 1, nz)]
        ii, jj = ii.ravel(), jj.ravel()
        cen = lo + (np.c_[ii, jj] + 0.5) * c
        ok = (np.hypot(cen[:, 0] - g[0], cen[:, 1] - g[1]) <= max(self.goal_tolerance, 0.75 * c)) & ~lethal[ii, jj]
        base = dict(straight_m=straight, clearance_m=self.clearance, _lethal=lethal, _origin=(float(lo[0]), float(lo[1])),
                    _cell=c)

        def none(why):
            return Plan(False, np.zeros((0, 2)), math.inf, reason=why, nearest_xz=None, nearest_m=None,
                        ms=1e3 * (time.perf_counter() - t0), **base)

        if not ok.any():
            return none("no path: the goal lies within the clearance of known obstacles")
        field = _dijkstra(step, np.c_[ii[ok], jj[ok]].astype(np.int64))
        si, sj = cell_of(s)
        head = []
        if not np.isfinite(field[si, sj]):
            # the start is lethal (near something) or cut off: leave through the nearest reachable free cell
            r = int(math.ceil(self.escape / c))
            reach = _flood(dist > 0.0, si, sj, r)  # cells the robot gets to without crossing a point
            ii, jj = np.nonzero(reach)
            d = np.hypot(ii - si, jj - sj) * c
            f = field[ii, jj]
            cand = np.flatnonzero(np.isfinite(f) & (d <= self.escape))
            if cand.size == 0:
                why = ("no path: the robot stands within the clearance of known obstacles"
                       if lethal[si, sj] else "no path: known obstacles close the way to the goal")
                return none(why)
            k = cand[np.argmin(f[cand] + 4.0 * d[cand])]
            head = [s]
            si, sj = int(ii[k]), int(jj[k])
        cells = _descend(field, si, sj, 4 * (nx + nz) + nx * nz // 4 + 16)
        path = np.vstack(head + [centre(cells)]) if head else centre(cells)
        if not head:
            path[0] = s
        path = np.vstack([path, g[None]])
        length = float(np.sum(np.hypot(*np.diff(path, axis=0).T)))
        near_xz, near_m = None, None
        if pts.shape[0]:
            # the point the path passes nearest (sampled along the path, on the grid)
            ij = np.clip(np.floor((path - lo) / c).astype(np.int64), 0, [nx - 1, nz - 1])
            k = int(np.argmin(dist[ij[:, 0], ij[:, 1]]))
            dd = np.hypot(pts[:, 0] - path[k, 0], pts[:, 1] - path[k, 1])
            near_xz, near_m = pts[int(np.argmin(dd))].copy(), float(dd.min())
        if length > max(1.1 * straight, straight + 0.2):
            why = f"route around known obstacles: {length:.1f} m (straight {straight:.1f} m)"
        else:
            why = f"straight route: {length:.1f} m"
        base["_field"] = field
        base["_points"] = pts
        return Plan(True, path, length, reason=why, nearest_xz=near_xz, nearest_m=near_m,
                    ms=1e3 * (time.perf_counter() - t0), **base)
