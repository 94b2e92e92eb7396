"""Obstacles: floor removal and grouping of located points into obstacles."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = ["Obstacle", "floor_mask", "group_obstacles", "robust_nearest"]


@dataclass(frozen=True)
class Obstacle:
    """One obstacle: a group of located points, in the rig frame (metres).

    Attributes
    ----------
    id : int
        Index of the obstacle in this result (0, 1, ...), nearest first.
    nearest_distance : float
        Robust nearest forward distance ``z`` (m), along the robot's heading.
    centroid : (3,) float64 ndarray
    bbox_min, bbox_max : (3,) float64 ndarray
        Axis-aligned bounds of the points, rig frame.
    n_points : int
    confidence : float
        Mean confidence of its points, in [0, 1].
    uv_min, uv_max : (2,) float64 ndarray
        Bounds of its points in the left image, ``(u, v)`` pixels.
    """

    id: int
    nearest_distance: float
    centroid: np.ndarray
    bbox_min: np.ndarray
    bbox_max: np.ndarray
    n_points: int
    confidence: float = 0.0
    uv_min: np.ndarray | None = None
    uv_max: np.ndarray | None = None

    def to_dict(self) -> dict:
        d = {
            "id": int(self.id),
            "nearest_distance": float(self.nearest_distance),
            "centroid": [float(x) for x in self.centroid],
            "bbox_min": [float(x) for x in self.bbox_min],
            "bbox_max": [float(x) for x in self.bbox_max],
            "n_points": int(self.n_points),
            "confidence": float(self.confidence),
        }
        if self.uv_min is not None and self.uv_max is not None:
            d["uv_min"] = [float(x) for x in self.uv_min]
            d["uv_max"] = [float(x) for x in self.uv_max]
        return d


def floor_mask(points_in_rig: np.ndarray, mount_height_m: float | None, *,
               tolerance_m: float = 0.06) -> np.ndarray:
    """Points on (or below) the floor plane ``y = -mount_height_m``.

    Parameters
    ----------
    points_in_rig : (N, 3) float64 ndarray
    mount_height_m : float or None
        Without a mount height no point is floor.
    tolerance_m : float, keyword-only

    Returns
    -------
    (N,) bool ndarray
    """
    p = np.asarray(points_in_rig, dtype=np.float64).reshape(-1, 3)
    if mount_height_m is None:
        return np.zeros(p.shape[0], bool)
    return p[:, 1] < -float(mount_height_m) + tolerance_m


@njit(cache=True, nogil=True, _nrt=False)
def _find(parent, i):
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@njit(cache=True, nogil=True)
def _link_components(pts, keep, link_m, ref_depth_m, parent):
    """Connected components of the kept points; writes ``parent`` (each point's component
    root: the least index in it).

    Points ``i`` and ``j`` are linked when closer than ``max(radius_i, radius_j)``, the radius
    ``link_m * max(1, z / ref_depth_m)`` growing with depth. The points are binned in cubes of
    side ``link_m / sqrt(3)``, so two points in one cube are always linked; then only pairs of
    cubes near enough to hold a link are examined, each until its first link. A dense obstacle
    (hundreds of points within one radius) costs about one pass, not every pair.
    """
    n = pts.shape[0]
    for i in range(n):
        parent[i] = i
    nk = 0
    for i in range(n):
        if keep[i]:
            nk += 1
    if nk == 0:
        return
    side = link_m / math.sqrt(3.0)
    idx = np.empty(nk, np.int64)
    key = np.empty(nk, np.int64)
    cell = np.empty((nk, 3), np.int64)
    radius = np.empty(nk)
    k = 0
    for i in range(n):
        if keep[i]:
            idx[k] = i
            k += 1
    B = 1 << 20  # cube coordinates within +-2**19 cubes (over 50 km at 0.14 m)
    for k in range(nk):
        i = idx[k]
        for c in range(3):
            cell[k, c] = int(math.floor(pts[i, c] / side))
        key[k] = ((cell[k, 0] + B // 2) * B + (cell[k, 1] + B // 2)) * B + (cell[k, 2] + B // 2)
        radius[k] = link_m * max(1.0, pts[i, 2] / ref_depth_m)
    order = np.argsort(key, kind="mergesort")
    # runs of one key are cubes
    start = np.empty(nk + 1, np.int64)
    nc = 0
    for a in range(nk):
        if a == 0 or key[order[a]] != key[order[a - 1]]:
            start[nc] = a
            nc += 1
    start[nc] = nk
    croot = np.empty(nc, np.int64)
    rmax = np.zeros(nc)
    for c in range(nc):
        croot[c] = c
        for a in range(start[c], start[c + 1]):
            rmax[c] = max(rmax[c], radius[order[a]])
    r_all = 0.0
    for c in range(nc):
        r_all = max(r_all, rmax[c])
    for c in range(nc):
        ka = order[start[c]]
        for e in range(c + 1, nc):
            kb = order[start[e]]
            if (cell[kb, 0] - cell[ka, 0] - 1) * side >= r_all:
                break  # cubes are in order of x: none further on can hold a link
            # least distance between the two cubes
            g2 = 0.0
            for q in range(3):
                gap = max(abs(cell[ka, q] - cell[kb, q]) - 1, 0) * side
                g2 += gap * gap
            rr = max(rmax[c], rmax[e])
            if g2 >= rr * rr:
                continue
            ra = _find(croot, c)
            rb = _find(croot, e)
            if ra == rb:
                continue
            linked = False
            for a in range(start[c], start[c + 1]):
                i = idx[order[a]]
                for b in range(start[e], start[e + 1]):
                    j = idx[order[b]]
                    r = max(radius[order[a]], radius[order[b]])
                    dx = pts[i, 0] - pts[j, 0]
                    dy = pts[i, 1] - pts[j, 1]
                    dz = pts[i, 2] - pts[j, 2]
                    if dx * dx + dy * dy + dz * dz < r * r:
                        linked = True
                        break
                if linked:
                    break
            if linked:
                croot[max(ra, rb)] = min(ra, rb)
    # each point's root: the least point index of its component
    least = np.full(nc, n, np.int64)
    for c in range(nc):
        rc = _find(croot, c)
        for a in range(start[c], start[c + 1]):
            least[rc] = min(least[rc], idx[order[a]])
    for c in range(nc):
        rc = _find(croot, c)
        for a in range(start[c], start[c + 1]):
            parent[idx[order[a]]] = least[rc]


def robust_nearest(z: np.ndarray) -> float:
    """Robust nearest forward distance of a group: the median of its nearest tenth (at least 3)."""
    z = np.sort(np.asarray(z, dtype=np.float64))
    k = min(z.size, max(3, z.size // 10))
    return float(np.median(z[:k]))


@njit(cache=True, nogil=True)
def _group_stats(pts, uv, conf, keep, parent, min_points, label, stats):
    """Compact labels for groups of at least ``min_points`` and their statistics.

    ``stats[g]`` holds: count, nearest (robust), sum x y z, min x y z, max x y z, sum conf,
    min u v, max u v (18 values). Returns the number of groups; ``label`` gets -1 elsewhere.
    """
    n = pts.shape[0]
    count = np.zeros(n, np.int64)
    for i in range(n):
        if keep[i]:
            count[parent[i]] += 1
    gid = np.full(n, -1, np.int64)
    ng = 0
    for i in range(n):
        if keep[i] and parent[i] == i and count[i] >= min_points:
            gid[i] = ng
            ng += 1
    for g in range(ng):
        stats[g, 0] = 0.0
        for c in range(3):
            stats[g, 2 + c] = 0.0
            stats[g, 5 + c] = np.inf
            stats[g, 8 + c] = -np.inf
        stats[g, 11] = 0.0
        for c in range(2):
            stats[g, 12 + c] = np.inf
            stats[g, 14 + c] = -np.inf
    for i in range(n):
        label[i] = -1
        if not keep[i]:
            continue
        g = gid[parent[i]]
        if g < 0:
            continue
        label[i] = g
        stats[g, 0] += 1.0
        for c in range(3):
            x = pts[i, c]
            stats[g, 2 + c] += x
            stats[g, 5 + c] = min(stats[g, 5 + c], x)
            stats[g, 8 + c] = max(stats[g, 8 + c], x)
        stats[g, 11] += conf[i]
        for c in range(2):
            stats[g, 12 + c] = min(stats[g, 12 + c], uv[i, c])
            stats[g, 14 + c] = max(stats[g, 14 + c], uv[i, c])
    zs = np.empty(n)
    for g in range(ng):
        k = 0
        for i in range(n):
            if label[i] == g:
                zs[k] = pts[i, 2]
                k += 1
        zz = np.sort(zs[:k])
        q = min(k, max(3, k // 10))
        stats[g, 1] = np.median(zz[:q])
    return ng


@njit(cache=True, nogil=True)
def _group_all(pts, uv, conf, on_floor, link_m, ref_depth_m, min_points, ids, parent, label, st):
    """Linking, group statistics and ids ordered nearest first, in one pass.

    ``on_floor`` (:func:`floor_mask`) marks the points that are no obstacle. Writes ``ids``
    (``-1`` none) and the first ``ng`` rows of ``st`` in id order; returns ``ng``.
    """
    n = pts.shape[0]
    keep = np.empty(n, np.bool_)
    any_kept = False
    for i in range(n):
        keep[i] = (not on_floor[i]) and np.isfinite(pts[i, 0]) and np.isfinite(pts[i, 1]) and np.isfinite(pts[i, 2])
        any_kept = any_kept or keep[i]
        ids[i] = -1
    if not any_kept:
        return 0
    _link_components(pts, keep, link_m, ref_depth_m, parent)
    ng = _group_stats(pts, uv, conf, keep, parent, min_points, label, st)
    if ng == 0:
        return 0
    order = np.argsort(st[:ng, 1], kind="mergesort")  # nearest first (stable)
    rank = np.empty(ng, np.int64)
    for k in range(ng):
        rank[order[k]] = k
    for i in range(n):
        if label[i] >= 0:
            ids[i] = rank[label[i]]
    tmp = st[:ng].copy()
    for k in range(ng):
        st[k] = tmp[order[k]]
    return ng


def group_obstacles(points_in_rig: np.ndarray, uv: np.ndarray, confidence: np.ndarray, *,
                    mount_height_m: float | None = None, floor_tolerance_m: float = 0.06,
                    link_radius_m: float = 0.25, link_reference_depth_m: float = 1.5,
                    min_points: int = 3) -> tuple[np.ndarray, list[Obstacle], np.ndarray]:
    """Drop floor points and group the rest into obstacles by 3D connectivity.

    Two points are connected when closer than ``link_radius_m``, a radius that grows in
    proportion to depth beyond ``link_reference_depth_m`` (sparse points spread out with depth).
    Groups with fewer than ``min_points`` points are not obstacles.

    Parameters
    ----------
    points_in_rig : (N, 3) float64 ndarray
    uv : (N, 2) float64 ndarray
    confidence : (N,) float64 ndarray
    mount_height_m : float or None, keyword-only
        Height of the rig above the floor; ``None`` keeps every point.

    Returns
    -------
    obstacle_id : (N,) int64 ndarray
        Obstacle of each point, ``-1`` for none; ids are ordered by nearest distance.
    obstacles : list of Obstacle
    on_floor : (N,) bool ndarray
    """
    args = grouping_args(mount_height_m, floor_tolerance_m, link_radius_m, link_reference_depth_m, min_points)
    pts = np.ascontiguousarray(points_in_rig, dtype=np.float64).reshape(-1, 3)
    uv = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2)
    conf = np.ascontiguousarray(confidence, dtype=np.float64).reshape(-1)
    ids, on_floor, rows = _group_points(pts, uv, conf, *args)
    return ids, obstacles_from_rows(rows), on_floor


def grouping_args(mount_height_m: float | None, floor_tolerance_m: float, link_radius_m: float,
                  link_reference_depth_m: float, min_points: int) -> tuple:
    """:func:`group_obstacles`'s options, checked, as :func:`_group_points` takes them after the
    points: ``(has_floor, floor_below_y, link_m, ref_depth_m, min_points)``."""
    if min_points < 1:
        raise ValueError(f"min_points must be >= 1, got {min_points}")
    if link_radius_m <= 0:
        raise ValueError(f"link_radius_m must be positive, got {link_radius_m}")
    has_floor = mount_height_m is not None
    return (has_floor, -float(mount_height_m) + floor_tolerance_m if has_floor else 0.0, float(link_radius_m),
            float(link_reference_depth_m), int(min_points))


@njit(cache=True, nogil=True)
def _group_points(pts, uv, conf, has_floor, floor_below_y, link_m, ref_depth_m, min_points):
    """:func:`group_obstacles` on checked arrays: ``(ids, on_floor, rows)``, ``on_floor`` the
    points below ``y = floor_below_y`` when ``has_floor`` (:func:`floor_mask`), ``rows`` one
    ``(16,)`` row per obstacle in id order (:func:`obstacles_from_rows`)."""
    n = pts.shape[0]
    ids = np.empty(n, np.int64)
    on_floor = np.zeros(n, np.bool_)
    st = np.empty((n, 16))
    if has_floor:
        for i in range(n):
            on_floor[i] = pts[i, 1] < floor_below_y
    ng = 0
    if n:
        ng = _group_all(pts, uv, conf, on_floor, link_m, ref_depth_m, min_points, ids,
                        np.empty(n, np.int64), np.empty(n, np.int64), st)
    for k in range(ng):
        c = st[k, 0]
        for j in range(2, 5):
            st[k, j] /= c  # the centroid
        st[k, 11] = min(max(st[k, 11] / c, 0.0), 1.0)  # the mean confidence
    return ids, on_floor, st[:ng]


def obstacles_from_rows(rows: np.ndarray) -> list[Obstacle]:
    """The obstacles of :func:`_group_points`'s ``(G, 16)`` rows: point count, nearest
    distance, centroid, bounds (3D, then image), mean confidence; their arrays are views of
    ``rows``."""
    return [Obstacle(id=k, nearest_distance=float(r[1]), centroid=r[2:5], bbox_min=r[5:8], bbox_max=r[8:11],
                     n_points=int(r[0]), confidence=float(r[11]), uv_min=r[12:14], uv_max=r[14:16])
            for k, r in enumerate(rows)]
