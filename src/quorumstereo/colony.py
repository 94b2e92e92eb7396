"""The search engines: the bacterial colony, and the sparse exhaustive scan.

The state of a bacterium lives in the left image: ``(u, v, d)`` (pixel and disparity), which
for a rectified rig is the same thing as its 3D position ``(x, y, z)`` in the rig frame
(:meth:`StereoRig.triangulate`); distances between bacteria are measured in metres.

One colony run (:func:`run_colony`) does, on an image pyramid:

1. **Initialisation.** ``m`` bacteria start at random in the search volume: a random pixel,
   and the part of its viewing ray that lies in the volume (the paper's box, 3 m wide, from
   the floor to 2 m above it, between the near and far depth), so none starts outside the view.
2. **Chemotaxis** at the coarsest level: each bacterium senses its ray (a scan of the fitness
   along it) and climbs to the best disparity. Its fitness is equation (4): the similarity of
   the two windows times the Sobel texture weight at its projection; a bacterium outside
   either view gets the lowest value.
3. **Quorum sensing.** Bacteria that have settled (fit, unique along their ray, consistent
   from the right image) count their neighbours within ``h / 2`` (metres); one with more than
   ``T`` forms a quorum, and the region within ``h`` of it becomes more attractive: its
   fitness bonus keeps marginal bacteria there, and slow bacteria (those that have not
   settled) move to the large groups, trying the group's depth at a new pixel nearby (the
   way PatchMatch propagates good depths to neighbours). The others tumble: they immigrate to
   a fresh random place. The colony stops when almost every bacterium has settled, or after
   ``iterations`` rounds.
4. **Coarse to fine.** Settled bacteria climb again at each finer level with a short scan
   around their depth, then a parabola gives sub-pixel disparity, the full-resolution window
   gives the final similarity, and a left-right check from the right image confirms it.
   In a stream, a bacterium carried over from the last frame onto the same surface, or a
   fresh one that settles beside such a point at its depth, takes the local tests only (the
   whole-ray ones were passed where that surface was first found).
5. **Side faces** (:func:`_side_faces`): from the reported points, probes beside them match
   windows stretched along the slant of a vertical plane seen obliquely (the side of a box the
   robot is about to pass), which no upright window matches; a face that matches grows.

The scan engine (:func:`run_scan`) is the honest yardstick on the same kernels: random
textured pixels, each scanned over the whole disparity range at full resolution, with the
same uniqueness, left-right and similarity tests.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from .kernels import (LOWEST, _best_peak, _best_two_peaks, _plane_score, _ray_scores, _slant_score, _sobel_gradient,
                      _sobel_texture, _subpixel)
from .obstacles import _group_points, grouping_args, obstacles_from_rows

__all__ = ["EngineParams", "run_colony", "run_scan", "STATE_REPORTED"]

#: ``state`` codes of a bacterium at the end of a run.
STATE_REPORTED = 1
STATE_UNSETTLED = 0
STATE_REJECTED_FINE = 2
STATE_SEEDED = 3  # during a run: carried over from the last frame, already at full resolution

#: Cells (rows, columns) of the grid over the left image where bacteria that sensed a surface
#: beyond the volume leave a repellent.
BARREN_GRID = (24, 32)


#: Coherence of the structure tensor above which a recruiting pioneer calls along its edge.
EDGE_COHERENCE = 0.5

#: Least cost ``1 - similarity`` in the uniqueness test.
COST_FLOOR = 0.02

#: Pyramid level on which an entry immigrant next to a side border senses its ray: the top
#: level's window reaches ``r_coarse * 2**levels`` px into the image, too far for an obstacle
#: that has just entered (on the rendered crossing sequences level 1 found the entering box
#: sooner than level 2, whose window straddles the box's inner edge while it is that narrow).
ENTRY_LEVEL = 1

#: Share of the entry immigrants drawn next to the border, closer to it than the colony's
#: margin (there an obstacle that has just entered is all there is to see of it).
NEAR_SHARE = 0.5

EngineParams = namedtuple("EngineParams", [
    "agents", "levels", "r_fine", "r_coarse", "mode", "dv",
    "d_min", "d_max", "fxb", "doffs", "fx", "fy", "cx0", "cy0",
    "use_box", "x_lo", "x_hi", "y_lo", "y_hi", "z_lo", "z_hi",
    "iterations", "settle", "h", "T", "p_quorum", "quorum_bonus",
    "refine_r", "uniqueness", "lr_tol", "min_similarity", "texture_min", "texture_scale",
    "stop_fraction", "seed", "consistency_px", "tumble_tries", "check_level", "receptor_half", "receptor_tol", "track_tol", "track_local", "track_near",
    "d_guard", "use_floor", "floor_y", "floor_tol", "p_recruit", "unique_half", "floor_skip", "floor_slope", "repel", "flat_std", "edge_recruit",
    "p_entry", "entry_strip", "receptor_half_u", "base_max", "side_probes", "side_similarity",
    "faint_min", "faint_similarity", "repeats", "own_edges",
])

#: Faint surfaces (``faint_min``) are sensed only when the top level is this coarse: its
#: pixels average 8x8 of the image, enough to lift a faint texture out of the noise. On
#: Middlebury (2 levels) the top level's 4x4 means were not: with faint surfaces sensed there,
#: acc5 fell from 0.974 to 0.969 in the mean and from 0.942 to 0.924 on the worst scene, bad2
#: rose from 0.038 to 0.048 (session 19, ``quorumstereo bench``).
FAINT_LEVEL = 3

# Indices into the stats vector.
(ST_ITER, ST_EVALS, ST_QUORUM, ST_TO_GROUP, ST_TUMBLE, ST_SETTLED, ST_REPORTED, ST_SEEDED, ST_TRACKED, ST_SIDE,
 ST_REPEAT, ST_RESOLVED) = range(12)
N_STATS = 12

#: Slants (disparity change per image column) a side-face probe tries: up to this much either
#: way (beyond, one camera sees the face nearly edge on), on a grid this fine; a face grows on
#: at its slant give or take :data:`SIDE_SLANT_STEP`, on a grid half as fine.
SIDE_SLANT_MAX = 0.9
SIDE_SLANT_GRID = 0.15
SIDE_SLANT_STEP = 0.1
#: An upright source's probe is skipped when the upright windows there see a clear surface
#: further in disparity than any plane through the source reaches, give or take this (px).
SIDE_BACKGROUND_PX = 6.0
#: Bins of disparity by which the side-face sources are ordered, nearest first.
SIDE_BINS = 16
#: Least slant of a side-face point: a flatter face is the fronto-parallel windows' business.
SIDE_SLANT_MIN = 0.2
#: A side-face point's slanted window must match this much better than an upright one.
SIDE_GAIN = 0.05


@njit(cache=True, nogil=True, _nrt=False)
def _ray_d_range(u, v, p):
    """Disparities of left pixel ``(u, v)`` whose 3D point lies in the search volume.

    Returns ``(d_lo, d_hi)`` in full-resolution pixels; ``d_lo > d_hi`` when the ray misses it.
    """
    d_lo = p.d_min
    d_hi = p.d_max
    if p.use_box:
        # z limits of the ray inside the box: x = (u - cx0) z / fx - b/2, y = (cy0 - v) z / fy
        z_lo = p.z_lo
        z_hi = p.z_hi
        b = p.fxb / p.fx
        ax = (u - p.cx0) / p.fx  # x = ax z - b/2
        ay = (p.cy0 - v) / p.fy  # y = ay z
        # x_lo <= ax z - b/2 <= x_hi
        if ax > 1e-12:
            z_hi = min(z_hi, (p.x_hi + 0.5 * b) / ax)
            z_lo = max(z_lo, (p.x_lo + 0.5 * b) / ax)
        elif ax < -1e-12:
            z_hi = min(z_hi, (p.x_lo + 0.5 * b) / ax)
            z_lo = max(z_lo, (p.x_hi + 0.5 * b) / ax)
        if ay > 1e-12:
            z_hi = min(z_hi, p.y_hi / ay)
            z_lo = max(z_lo, p.y_lo / ay)
        elif ay < -1e-12:
            z_hi = min(z_hi, p.y_lo / ay)
            z_lo = max(z_lo, p.y_hi / ay)
        if z_lo >= z_hi:
            return 1.0, 0.0
        d_lo = max(d_lo, p.fxb / z_hi - p.doffs)
        d_hi = min(d_hi, p.fxb / z_lo - p.doffs)
    return d_lo, d_hi


@njit(cache=True, nogil=True, inline="always")
def _to_level(x, s):
    """Full-resolution pixel coordinate to pyramid level of scale ``s`` (pixel centres)."""
    return (x + 0.5) / s - 0.5


@njit(cache=True, nogil=True, inline="always")
def _weight(g, g0):
    return g / (g + g0)


@njit(cache=True, nogil=True, inline="always")
def _faint_on(p):
    """Whether faint surfaces are sensed on the top level: ``faint_min`` set, and the top
    level :data:`FAINT_LEVEL` (coarser than any base level)."""
    return p.faint_min > 0.0 and p.levels >= FAINT_LEVEL and p.levels > p.base_max


@njit(cache=True, nogil=True, inline="always")
def _is_faint(b, p):
    """Whether base level ``b`` is a faint surface's (the top level, :func:`_base_level`)."""
    return b == p.levels and _faint_on(p)


@njit(cache=True, nogil=True, inline="always")
def _faint_texture(g_top, p):
    """A top-level Sobel texture in the units of the gate: ``faint_min`` there counts as
    ``texture_min`` (for the gate and the Sobel weight of equation 4)."""
    return g_top * (p.texture_min / p.faint_min)


@njit(cache=True, nogil=True, inline="always")
def _base_level(P, u, v, p):
    """``(level, texture)``: the finest pyramid level, up to ``p.base_max``, whose Sobel texture
    at full-resolution pixel ``(u, v)`` of the left pyramid ``P`` passes the gate, and that
    texture; ``(0, level-0 texture)`` when none does.

    A surface whose texture is coarse for the pixel grid (a wall or a box face near the
    cameras, where one texture blob covers tens of pixels; a weakly textured one, whose
    detail drowns in the sensor noise) shows little gradient at full resolution but a clear
    one a level or two coarser: a bacterium there senses, climbs and is tested on that level.
    Where no level up to ``base_max`` passes and faint surfaces are on (:func:`_faint_on`),
    the top level decides, with its own gate ``faint_min``; the level is then ``p.levels``.
    """
    g0 = _sobel_texture(P[0], int(round(u)), int(round(v)))
    if g0 >= p.texture_min or p.base_max <= 0:
        return 0, g0
    for lev in range(1, p.base_max + 1):
        s = 1 << lev
        g = _sobel_texture(P[lev], int(round(_to_level(u, s))), int(round(_to_level(v, s))))
        if g >= p.texture_min:
            return lev, g
    if _faint_on(p):
        # a faint texture (its detail at the noise's level on every finer level): the top level
        # averages the noise away; its texture there, in units of the gate (:func:`_faint_texture`)
        s = 1 << p.levels
        g = _sobel_texture(P[p.levels], int(round(_to_level(u, s))), int(round(_to_level(v, s))))
        if p.faint_min <= g < p.texture_min:
            return p.levels, _faint_texture(g, p)
    return 0, g0


@njit(cache=True, nogil=True, inline="always")
def _unique(s1, s2, ratio):
    """Ratio test on the costs ``1 - s`` of the best and second-best peak along a ray.

    Costs are floored at :data:`COST_FLOOR` (the noise level of a near-perfect match), so two
    near-perfect peaks, as a repeated texture gives, fail the test instead of passing on noise.
    """
    if s2 <= LOWEST:
        return True
    return max(1.0 - s1, COST_FLOOR) <= ratio * max(1.0 - s2, COST_FLOOR)


@njit(cache=True, nogil=True, inline="always")
def _lvl_scores(Lp, Rp, lev, swap, u, v, dv, d_lo, d_hi, r, mode, out, acc):
    """:func:`_ray_scores` on pyramid level ``lev`` (``swap``: from the right image to the left)."""
    if swap:
        return _ray_scores(Rp[lev], Lp[lev], u, v, dv, d_lo, d_hi, r, mode, out, acc)
    return _ray_scores(Lp[lev], Rp[lev], u, v, dv, d_lo, d_hi, r, mode, out, acc)


@njit(cache=True, nogil=True, inline="always")
def _scan_coarse(Lp, Rp, lev, u0, v0, dlo0, dhi0, p, scratch, acc, stats):
    """Sense a whole ray at pyramid level ``lev`` and climb to its best disparity.

    Returns ``(d0, s1, unique, n)``: the best disparity in full-resolution pixels (sub-pixel
    at this level), its similarity, whether it passed the uniqueness test along the ray, and
    how many scores along the ray it left in ``scratch``.
    """
    s = 1 << lev
    r = p.r_coarse if lev > 0 else p.r_fine
    uk = int(round(_to_level(u0, s)))
    vk = int(round(_to_level(v0, s)))
    dvk = int(round(p.dv / s))
    klo = int(math.floor(dlo0 / s))
    khi = int(math.ceil(dhi0 / s))
    if khi - klo + 1 > scratch.shape[0]:
        khi = klo + scratch.shape[0] - 1
    n = _lvl_scores(Lp, Rp, lev, False, uk, vk, dvk, klo, khi, r, p.mode, scratch, acc)
    stats[ST_EVALS] += n
    if n <= 0:
        return 0.0, LOWEST, False, 0
    best, s1, s2 = _best_two_peaks(scratch, n, 1)
    if s1 <= LOWEST:
        return 0.0, LOWEST, False, n
    off = 0.0
    if 0 < best < n - 1:
        off = _subpixel(scratch[best - 1], s1, scratch[best + 1])
    dk = klo + best + off
    return dk * s, s1, _unique(s1, s2, p.uniqueness), n


@njit(cache=True, nogil=True, inline="always")
def _looks_periodic(scratch, n, p):
    """Whether the scores of a whole-ray scan ``scratch[:n]`` have three peaks or more that
    match, on a grid (:func:`_periodic`) of 3 pixels or more: worth a repeat's resolution."""
    base = _repeat_base(scratch)
    if n > base:
        return False
    best, _ = _best_peak(scratch, n)
    nc, gap = _candidates(scratch, n, best, p.min_similarity, base)
    return nc >= 3 and gap >= 3 and _periodic(scratch, nc, base, gap)


@njit(cache=True, nogil=True, inline="always")
def _climb(Lp, Rp, lev, u0, v0, d0, p, scratch, acc, stats, r=-1):
    """Chemotaxis along the ray at level ``lev``: a short scan of ``+-refine_r`` around ``d0``.

    Climbs on when the best lies at the border of the scan (at most twice). Returns
    ``(d0_new, similarity, converged)``, ``d0_new`` in full-resolution pixels, sub-pixel.
    ``r``: the window's radius (default: ``r_fine`` at full resolution, else the larger of
    ``r_coarse`` and ``r_fine`` scaled to the level).
    """
    s = 1 << lev
    if r < 0:
        r = p.r_fine if lev == 0 else max(p.r_coarse, p.r_fine >> lev)
    uk = int(round(_to_level(u0, s)))
    vk = int(round(_to_level(v0, s)))
    dvk = int(round(p.dv / s))
    rr = p.refine_r
    centre = int(round(d0 / s))
    s1 = LOWEST
    for attempt in range(3):
        n = _lvl_scores(Lp, Rp, lev, False, uk, vk, dvk, centre - rr, centre + rr, r, p.mode,
                        scratch, acc)
        stats[ST_EVALS] += n
        best, s1 = _best_peak(scratch, n)
        if s1 <= LOWEST:
            return d0, LOWEST, False
        if 0 < best < n - 1:
            off = _subpixel(scratch[best - 1], s1, scratch[best + 1])
            return (centre - rr + best + off) * s, s1, True
        centre = centre - rr + best  # at the border of the scan: climb further
    return centre * s, s1, False


@njit(cache=True, nogil=True, inline="always")
def _peak_near(Lp, Rp, lev, swap, u, v, dv, dc, half, r, p, scratch, acc, stats):
    """Best integer disparity in ``dc +- half`` at level ``lev`` and its score."""
    n = _lvl_scores(Lp, Rp, lev, swap, u, v, dv, dc - half, dc + half, r, p.mode, scratch, acc)
    stats[ST_EVALS] += n
    best, s1 = _best_peak(scratch, n)
    return dc - half + best, s1


@njit(cache=True, nogil=True, inline="always")
def _peak_sub(Lp, Rp, lev, u, v, dv, dc, half, r, floor_s, p, scratch, acc, stats):
    """Sub-pixel peak in ``dc +- half`` at level ``lev``; ``ok`` if it is interior and at least ``floor_s``."""
    n = _lvl_scores(Lp, Rp, lev, False, u, v, dv, dc - half, dc + half, r, p.mode, scratch, acc)
    stats[ST_EVALS] += n
    best, s1 = _best_peak(scratch, n)
    if s1 < floor_s or best <= 0 or best >= n - 1:
        return 0.0, False
    return dc - half + best + _subpixel(scratch[best - 1], s1, scratch[best + 1]), True


@njit(cache=True, nogil=True, inline="always")
def _right_ray_best(Lp, Rp, lev, u_right, v, d_lo, r, p, scratch, acc, stats):
    """The best match of right pixel ``(u_right, v)`` (full resolution) along its ray at level
    ``lev``, over disparities ``d_lo .. p.d_max``: ``(disparity in level-``lev`` pixels, score,
    best score further than one pixel from it)``, the scores :data:`LOWEST` when no window fits."""
    s = 1 << lev
    dvt = int(round(p.dv / s))
    lo = int(math.floor(d_lo / s))
    hi = min(int(math.ceil(p.d_max / s)), lo + scratch.shape[0] - 1)
    n = _lvl_scores(Lp, Rp, lev, True, int(round(_to_level(u_right, s))), int(round(_to_level(v, s))) + dvt,
                    -dvt, -hi, -lo, r, p.mode, scratch, acc)
    stats[ST_EVALS] += n
    if n <= 0:
        return 0.0, LOWEST, LOWEST
    best, s1, s2 = _best_two_peaks(scratch, n, 1)
    return float(hi - best), s1, s2


#: Candidate peaks a repeated texture's resolution (:func:`_resolve_repeat`) keeps track of;
#: a ray with more is left unresolved.
REPEAT_CANDIDATES = 24
#: Coarsest pyramid level on which a repeated texture is resolved: a walk across a box face
#: is short there. A finer one is taken while the repeats lie closer than :data:`REPEAT_GAP`
#: pixels of the level (a fine stripe is a blur on level 2).
REPEAT_LEVEL = 2
REPEAT_GAP = 5
#: Finest level a resolution goes down to: repeats closer than :data:`REPEAT_GAP` pixels there
#: (10 px of the image) are left unresolved; a whole-ray scan at full resolution would cost
#: more than the bacterium's sensing.
REPEAT_FINEST = 1
#: Most steps a walk along the row takes each way (on the resolution's level).
REPEAT_WALK = 24
#: A walk ends where its window is flatter than this (grey levels, standard deviation): a
#: plain face's smooth shading matches at any disparity.
REPEAT_FLAT_STD = 4.0


@njit(cache=True, nogil=True, inline="always")
def _repeat_base(scratch):
    """Where a repeat's candidates live: the last ``4 REPEAT_CANDIDATES`` values of ``scratch``
    (offsets, walk states, a step's matches, the left walk's result; see
    :class:`EngineBuffers`), beyond any ray scan's scores."""
    return scratch.shape[0] - 4 * REPEAT_CANDIDATES


@njit(cache=True, nogil=True, inline="always")
def _candidates(scratch, n, best, thr, base):
    """The peaks of ``scratch[:n]`` that reach ``thr``, the best one (index ``best``) first,
    as offsets from it in ``scratch[base:]``; their number (-1: more than
    :data:`REPEAT_CANDIDATES`) and the least distance of one from the best.

    Every peak that matches counts, not only those that fail the uniqueness test against the
    best: a repeat seen through more blur or slant than the true one matches less well."""
    scratch[base] = 0.0
    nc = 1
    gap = n
    for k in range(1, n - 1):
        if abs(k - best) <= 1 or scratch[k] < scratch[k - 1] or scratch[k] < scratch[k + 1]:
            continue
        if scratch[k] >= thr:
            if nc == REPEAT_CANDIDATES:
                return -1, gap
            scratch[base + nc] = k - best
            nc += 1
            gap = min(gap, abs(k - best))
    return nc, gap


@njit(cache=True, nogil=True, inline="always")
def _periodic(scratch, nc, base, gap):
    """Whether the candidates' offsets ``scratch[base:base + nc]`` (the best one's, 0, first;
    the others in increasing order) lie on a grid of step ``gap``, give or take a pixel and a
    sixth of the distance: a repeated texture's repeats do (a missing one leaves a double
    step), the peaks of a texture that merely resembles itself here and there do not."""
    for q in range(1, nc):
        off = abs(scratch[base + q])
        m = max(round(off / gap), 1.0)
        if abs(off - m * gap) > 1.0 + off / 6.0:
            return False
    return True


@njit(cache=True, nogil=True, inline="always")
def _fits_right(u, d, r, W):
    """Whether the right window of left column ``u`` at disparity ``d +- 1`` lies in an image
    ``W`` wide (level pixels)."""
    return u - d - 1 - r >= 0 and u - d + 1 + r <= W - 1


@njit(cache=True, nogil=True, inline="always")
def _matches_near(Lp, Rp, lev, swap, u, v, dv, e, r, thr, p, scratch, acc, stats):
    """Whether the window at ``(u, v)`` of level ``lev`` matches at ``e``, or else at ``e +- 1``,
    with similarity ``>= thr`` (``swap``, ``e``: as :func:`_lvl_scores` takes them)."""
    n = _lvl_scores(Lp, Rp, lev, swap, u, v, dv, e, e, r, p.mode, scratch, acc)
    stats[ST_EVALS] += n
    if n == 1 and scratch[0] >= thr:
        return True
    n = _lvl_scores(Lp, Rp, lev, swap, u, v, dv, e - 1, e + 1, r, p.mode, scratch, acc)
    stats[ST_EVALS] += n
    return n == 3 and (scratch[0] >= thr or scratch[2] >= thr)


@njit(cache=True, nogil=True, inline="always")
def _centre_peak(Lp, Rp, lev, swap, u, v, dv, e, r, thr, p, scratch, acc, stats):
    """The sub-pixel peak at ``e`` (``swap``, ``e``: as :func:`_lvl_scores` takes them) on
    level ``lev``: ``(e + offset, similarity at e, ok)``, ``ok`` when the score at ``e`` reaches
    ``thr`` and is no lower than at ``e +- 1``."""
    n = _lvl_scores(Lp, Rp, lev, swap, u, v, dv, e - 1, e + 1, r, p.mode, scratch, acc)
    stats[ST_EVALS] += n
    if n < 3 or scratch[1] < thr or scratch[1] < scratch[0] or scratch[1] < scratch[2]:
        return float(e), LOWEST, False
    return e + _subpixel(scratch[0], scratch[1], scratch[2]), scratch[1], True


@njit(cache=True, nogil=True, _nrt=False)
def _longest_run(Lp, Rp, lev, swap, uk, vk, dvk, dc, nc, dirn, r, thr, p, scratch, acc, stats, base):
    """Walk the row from level-``lev`` column ``uk`` in direction ``dirn`` with every candidate
    disparity ``dc + scratch[base + q]`` at once (``nc`` of them), each alive while its window
    matches (``+- 1``) with similarity ``>= thr``, all of them ending where the walked window is
    flat (:data:`REPEAT_FLAT_STD`); a step is a window's width, then a pixel where the last
    candidates end together. A candidate whose window in the other image reaches that image's
    border is kept but no longer walked: how far it goes is unknown.

    ``swap``: the row of the right image, walked with its windows' matches in the left one
    (``dc`` and the offsets are then negated disparities, as :func:`_lvl_scores` takes them).

    Leaves in ``scratch[base + C + q]`` (``C``: :data:`REPEAT_CANDIDATES`) non-zero for the
    candidates that may match furthest (several when they end on the same pixel, or within a
    step of the last one, or the walk reaches the border of its image, or one was kept
    unwalked), 0 for the others. Returns the last column it reached.
    """
    alive = scratch[base + REPEAT_CANDIDATES:base + 2 * REPEAT_CANDIDATES]  # 1 walked, 2 kept unwalked
    ok = scratch[base + 2 * REPEAT_CANDIDATES:base + 3 * REPEAT_CANDIDATES]
    W = Lp[lev].shape[1]
    A = Rp[lev] if swap else Lp[lev]
    for q in range(nc):
        alive[q] = 1.0
    n_kept = 0
    u = uk
    step = 2 * r + 1
    flat_var = REPEAT_FLAT_STD * REPEAT_FLAT_STD
    for _ in range(REPEAT_WALK + step):
        un = u + dirn * step
        if un < r or un > W - 1 - r:
            return u
        for q in range(nc):
            if alive[q] == 1.0 and not _fits_right(un, dc + int(scratch[base + q]), r, W):
                alive[q] = 2.0
                n_kept += 1
        flat = _window_var(A, un, vk, r) < flat_var
        n_ok = 0
        n_walk = 0
        last = -1
        for q in range(nc):
            ok[q] = 0.0
            if alive[q] == 1.0:
                n_walk += 1
                if not flat and _matches_near(Lp, Rp, lev, swap, un, vk, dvk, dc + int(scratch[base + q]), r, thr, p,
                                              scratch, acc, stats):
                    ok[q] = 1.0
                    n_ok += 1
                    last = q
        if n_walk == 0:
            return u  # every one kept unwalked
        if n_ok == 0:
            if step > 1:
                step = 1  # the last ones end within this step: find where, pixel by pixel
                continue
            return u  # the last ones end on this pixel together
        if n_ok == 1 and n_kept == 0:
            # one goes further than every other, if it matches a step beyond too (not by the
            # chance of one window); else they end together
            uc = un + dirn * (r + 1)
            eq = dc + int(scratch[base + last])
            if r <= uc <= W - 1 - r and _fits_right(uc, eq, r, W) and not _matches_near(
                    Lp, Rp, lev, swap, uc, vk, dvk, eq, r, thr, p, scratch, acc, stats):
                return un
            for q in range(nc):
                alive[q] = ok[q]
            return un
        for q in range(nc):
            if alive[q] == 1.0:
                alive[q] = ok[q]
        u = un
    return u


@njit(cache=True, nogil=True, _nrt=False)
def _resolve_repeat(Lp, Rp, u0, v0, dlo, dhi, p, scratch, acc, stats, swap=False):
    """Which of the similar peaks along a ray is the surface's, on a repeated texture.

    A periodic texture (stripes, a checkerboard) matches at its true disparity ``d`` and at
    every repeat ``d + k P`` (``P`` its period in pixels), and a window alone cannot tell them
    apart. A face of finite width can: along the row, its windows match at ``d`` over the
    whole face, at ``d + k P`` over the face less ``|k| P`` pixels at one end. From
    ``(u0, v0)`` the row is walked both ways with every peak that matches at once
    (:func:`_longest_run`); the surface's peak is the one that matches furthest on both sides
    (a repeat ``d + k P`` as far as it on one side, shorter by ``|k| P`` on the other), and
    each side must tell some peaks apart.
    On pyramid level :data:`REPEAT_LEVEL`, or finer (down to :data:`REPEAT_FINEST`) while the
    repeats lie closer than :data:`REPEAT_GAP` pixels there. ``swap``: ``(u0, v0)`` is a
    pixel of the right image, and its ray is sensed in the left one (the left-right check of
    a resolved point).

    Returns ``(d, level, ok, u_lo, u_hi)``: the disparity (full-resolution px, sub-pixel) at
    ``(u0, v0)``, the level it was resolved on, and whether the ray was resolved: not when no
    peak or two go furthest on both sides, when there are more than
    :data:`REPEAT_CANDIDATES` peaks, or when nothing along the ray matches. When the walks
    ran and chose nothing, ``u_lo .. u_hi`` (full-resolution columns) is the stretch of the
    row they covered, a repeated texture that nothing here resolves; else both are -1.
    """
    base = _repeat_base(scratch)
    lev = min(REPEAT_LEVEL, p.levels)
    sg = -1 if swap else 1  # the sign of the disparity as the kernels take it
    while True:
        s = 1 << lev
        r = p.r_fine if lev == 0 else max(p.r_coarse, p.r_fine >> lev)
        uk = int(round(_to_level(u0, s)))
        dvk = int(round(p.dv / s))
        vk = int(round(_to_level(v0, s))) + (dvk if swap else 0)
        dva = -dvk if swap else dvk
        klo = int(math.floor(min(dlo, p.d_guard) / s))
        khi = min(int(math.ceil(dhi / s)), klo + base - 1)
        elo = -khi if swap else klo
        n = _lvl_scores(Lp, Rp, lev, swap, uk, vk, dva, elo, elo + khi - klo, r, p.mode, scratch, acc)
        stats[ST_EVALS] += n
        if n <= 2:
            return 0.0, lev, False, -1.0, -1.0
        best, s1 = _best_peak(scratch, n)
        if s1 < p.min_similarity:
            return 0.0, lev, False, -1.0, -1.0
        nc, gap = _candidates(scratch, n, best, p.min_similarity, base)
        if nc < 0:
            return 0.0, lev, False, -1.0, -1.0
        if nc == 1 or gap >= REPEAT_GAP or lev <= REPEAT_FINEST:
            break
        lev -= 1
    if nc > 1 and (gap < REPEAT_GAP or not _periodic(scratch, nc, base, gap)):
        return 0.0, lev, False, -1.0, -1.0  # similar peaks, but not a texture's repeats (or too fine ones)
    ec = elo + best  # the walk's peak at ``uk`` (a negated disparity when swapped)
    if nc > 1:
        # a repeat ends short of the face on one side; the surface's peak goes furthest on both
        thr = p.min_similarity - 0.1
        alive = scratch[base + REPEAT_CANDIDATES:base + 2 * REPEAT_CANDIDATES]
        left = scratch[base + 3 * REPEAT_CANDIDATES:base + 4 * REPEAT_CANDIDATES]
        ul = _longest_run(Lp, Rp, lev, swap, uk, vk, dva, ec, nc, -1, r, thr, p, scratch, acc, stats, base)
        for q in range(nc):
            left[q] = alive[q]
        ur = _longest_run(Lp, Rp, lev, swap, uk, vk, dva, ec, nc, 1, r, thr, p, scratch, acc, stats, base)
        qb = -1
        n_l = 0
        n_r = 0
        for q in range(nc):
            n_l += 1 if left[q] != 0.0 else 0
            n_r += 1 if alive[q] != 0.0 else 0
            if left[q] != 0.0 and alive[q] != 0.0:
                if qb >= 0 or left[q] != 1.0 or alive[q] != 1.0:
                    # two go as far on both sides (a tie), or one may, unwalked where its
                    # window left the other image
                    qb = -2
                    break
                qb = q
        if n_l == nc or n_r == nc:
            # one side told none apart (a border reached, or the true peak cut short beside a
            # nearer obstacle that hides the surface from one camera): one side alone may err
            qb = -2
        if qb < 0:
            return 0.0, lev, False, float(ul * s), float(ur * s)
        ec += int(scratch[base + qb])
    e, _, ok = _centre_peak(Lp, Rp, lev, swap, uk, vk, dva, ec, r, p.min_similarity, p, scratch, acc, stats)
    if not ok:
        return 0.0, lev, False, -1.0, -1.0
    return sg * e * s, lev, True, -1.0, -1.0


@njit(cache=True, nogil=True, inline="always")
def _fits(u_left, u_right, lev, r, W):
    """Whether windows of half-size ``r`` at level ``lev`` around full-resolution columns
    ``u_left`` (left image) and ``u_right`` (right image) lie inside images ``W`` wide."""
    s = 1 << lev
    wk = (W + s - 1) // s
    a = int(round(_to_level(u_left, s)))
    b = int(round(_to_level(u_right, s)))
    return a - r >= 0 and a + r <= wk - 1 and b - r >= 0 and b + r <= wk - 1


@njit(cache=True, nogil=True, inline="always")
def _fit_level(x, p, W):
    """The top level if a coarse window around full-resolution column ``x`` lies inside an
    image ``W`` wide there, else :data:`ENTRY_LEVEL`."""
    lev = p.levels
    if lev > ENTRY_LEVEL and not _fits(x, x, lev, p.r_coarse, W):
        return ENTRY_LEVEL
    return lev


@njit(cache=True, nogil=True, inline="always")
def _edge_margin(p):
    """Least distance (px) from a side border at which :data:`ENTRY_LEVEL` windows fit."""
    le = min(p.levels, ENTRY_LEVEL)
    r = p.r_coarse if le > 0 else p.r_fine
    return float(max(p.r_fine + 2, (r + 1) << le))


@njit(cache=True, nogil=True, inline="always")
def _confidence(Lp, Rp, u0, v0, d0, s1, p, b=0):
    """Confidence of a point, equation (4): its similarity ``s1`` times the Sobel weights of
    both projections on its base level ``b``; returns ``(confidence, texture of the left
    projection)``."""
    s = 1 << b
    vk = int(round(_to_level(v0, s)))
    gl = _sobel_texture(Lp[b], int(round(_to_level(u0, s))), vk)
    gr = _sobel_texture(Rp[b], int(round(_to_level(u0 - d0, s))), vk + int(round(p.dv / s)))
    if _is_faint(b, p):
        gl = _faint_texture(gl, p)
        gr = _faint_texture(gr, p)
    return max(s1, 0.0) * math.sqrt(_weight(gl, p.texture_scale) * _weight(gr, p.texture_scale)), gl


@njit(cache=True, nogil=True, _nrt=False)
def _accept(Lp, Rp, u0, v0, d0, s1, p, scratch, acc, stats, local=False, b=0, rep=False, rep_lr=False):
    """Final tests of a point; returns ``(accepted, confidence)``.

    ``b``: the point's base level (:func:`_base_level`): ``s1`` is its similarity there, the
    texture gate and the confidence are taken there, and no test runs on a finer level.

    ``local``: only the tests near ``d0`` (similarity, texture, the fine left-right test, the
    receptors), for a bacterium carried over from a frame where its surface passed the
    whole-ray tests too (uniqueness, coarse left-right) within a few pixels of ``d0``.

    ``rep``: a repeated texture whose peak the face's extent chose (:func:`_resolve_repeat`,
    from the left pixel and from the right one), or a bacterium recruited by such a one: the
    whole-ray tests, which its repeats fail by nature, are replaced by that choice; and its
    receptors are taken on its base level. ``rep_lr``: one recruited by such a one, whose
    right pixel's ray must be resolved back to ``d0`` here.

    * similarity at full resolution at least ``min_similarity``, texture above the gate;
    * left-right near ``d0``: from the right pixel, the best match near ``d0`` comes back;
    * receptors: windows ``consistency_px`` to the left, right, above and below find their
      own sub-pixel peaks, and each opposite pair averages to the centre's disparity within
      ``receptor_tol`` (pixels of the check level): a locally planar surface, slanted or not,
      passes; a bacterium astride a depth edge, whose window mixes two surfaces, fails;
    * uniqueness along the whole ray again, on a finer level than the coarse sensing;
    * left-right over the whole range on the coarsest level: the right pixel's best match
      comes back to ``d0`` and is unique along its ray;
    * confidence: similarity times the Sobel weights of both projections (equation 4).

    A point must pass every test, so their order changes no answer, only the cost: the short
    scans near ``d0`` come first, the whole-ray scans (on Motorcycle about 55 of an accepted
    point's 80 window evaluations) last, so a point that fails near ``d0`` costs them nothing
    (Motorcycle: 31077 -> 28089 window evaluations a frame, same points).
    The fine left-right and receptor tests run on pyramid level ``p.check_level``.
    """
    conf, gl = _confidence(Lp, Rp, u0, v0, d0, s1, p, b)
    if s1 < p.min_similarity or gl < p.texture_min:
        return False, conf
    if _is_faint(b, p):
        # a faint surface: the full-resolution window sees mostly noise; the window one level
        # finer than the top one must still match at this disparity (a top-level window beside
        # a silhouette, matched at the nearer surface's disparity by it, mostly does not)
        sf = 1 << (b - 1)
        _, s0 = _peak_near(Lp, Rp, b - 1, False, int(round(_to_level(u0, sf))), int(round(_to_level(v0, sf))),
                           int(round(p.dv / sf)), int(round(d0 / sf)), 1, p.r_coarse, p, scratch, acc, stats)
        if s0 < p.faint_similarity:
            return False, conf
    elif b > 0:
        # the full-resolution window, faint as its texture is, must match at this disparity too:
        # one beside a silhouette on a flat or faint surface matched at the nearer surface's
        # disparity by the silhouette in its coarse window does not
        _, s0 = _peak_near(Lp, Rp, 0, False, int(round(u0)), int(round(v0)), p.dv, int(round(d0)), 1, p.r_fine,
                           p, scratch, acc, stats)
        if s0 < p.min_similarity:
            return False, conf
    # a repeated texture's point is checked on its base level: it had no whole-ray test to
    # catch a window beside a silhouette, and a coarser one sees more of the silhouette
    lev = b if rep else max(p.check_level, b)
    sc = 1 << lev
    r = p.r_fine if lev == 0 else max(p.r_coarse, p.r_fine >> lev)
    uk = int(round(_to_level(u0, sc)))
    vk = int(round(_to_level(v0, sc)))
    dvk = int(round(p.dv / sc))
    dk = d0 / sc
    dc = int(round(dk))
    urk = int(round(uk - dk))
    tol = (p.lr_tol + 0.5) / sc
    W = Lp[0].shape[1]
    lu = max(min(p.levels - 1, 2), b)  # never finer than ``b``
    if p.p_entry > 0.0:
        # a stream: next to a side border the coarse windows of the left or right pixel do not
        # fit in the image (an obstacle that has just entered); those tests go down a level
        while lu > 1 and not _fits(u0, u0 - d0, lu, p.r_coarse, W):
            lu -= 1
    db, sb = _peak_near(Lp, Rp, lev, True, urk, vk + dvk, -dvk, -dc, 2, r, p, scratch, acc, stats)
    if sb <= LOWEST or abs(-db - dk) > max(tol, 0.75):
        return False, conf
    off = int(round(p.consistency_px / sc))
    if b > 0 and off > 0:
        # on a coarse base level the receptors' windows must not overlap the centre's: a
        # window beside a silhouette holds the silhouette, and so would its receptors
        off = max(off, r + 1)
    if off > 0:
        # receptors: the disparity must vary like a locally planar surface (a slanted floor
        # passes, a window astride a depth edge does not): opposite receptors' disparities
        # average to the centre's. A pair whose two windows are both flat says nothing (a
        # crease between two plain faces of a box, a thin pole): it is skipped, but one pair
        # at least must speak; a single flat receptor (the plain side of a silhouette) fails
        floor_s = p.min_similarity - 0.2
        if b > 0:
            # a coarse window mixes more of what lies beside it (the floor next to a box's
            # silhouette, matched at the box's disparity by the silhouette in its window): on a
            # coarse base level every receptor must match as well as a point must
            floor_s = p.min_similarity
        wk = Lp[lev].shape[1]
        flat_var = p.flat_std * p.flat_std
        n_pairs = 0
        for pair in range(2):
            du = off if pair == 0 else 0
            dvv = off if pair == 1 else 0
            if p.flat_std > 0.0 and (_window_var(Lp[lev], uk + du, vk + dvv, r) < flat_var
                                     and _window_var(Lp[lev], uk - du, vk - dvv, r) < flat_var):
                # flat here; a side textured one level coarser (a weakly textured wall behind
                # the silhouette of a plain box) must lie at the centre's depth
                if pair == 0 and not _flat_sides_agree(Lp, Rp, lev + 1, u0, v0, d0, p, scratch, acc, stats):
                    return False, conf
                continue
            # the left and right receptors search further: a face seen obliquely (the side of
            # a box) changes its disparity fast along the row, more than the floor along a column
            half = p.receptor_half_u if pair == 0 else p.receptor_half
            if pair == 0 and p.p_entry > 0.0 and not (uk - off - dc - half - r >= 0 and uk + off + r <= wk - 1):
                # a stream, next to a side border: a receptor's window reaches out of an image
                # (an obstacle that has just entered); the pair says nothing, the other one must
                continue
            d1, ok = _peak_sub(Lp, Rp, lev, uk + du, vk + dvv, dvk, dc, half, r, floor_s, p,
                               scratch, acc, stats)
            if not ok:
                return False, conf
            d2, ok = _peak_sub(Lp, Rp, lev, uk - du, vk - dvv, dvk, dc, half, r, floor_s, p,
                               scratch, acc, stats)
            if not ok or abs(d1 + d2 - 2.0 * dk) > 2.0 * p.receptor_tol:
                return False, conf
            n_pairs += 1
        if n_pairs == 0:
            return False, conf
    if p.unique_half > 0 and lu >= 0 and not local and not rep:
        # uniqueness again, on a finer level than the coarse sensing: a repeated texture that
        # the coarsest level aliased into one clear peak shows its repeats here
        su = 1 << lu
        ru = p.r_fine if lu == 0 else max(p.r_coarse, p.r_fine >> lu)
        cu = int(round(d0 / su))
        half = max(2, int(round(p.unique_half / su)))
        lo = max(cu - half, int(math.floor(p.d_guard / su)))
        hi = min(cu + half, int(math.ceil(p.d_max / su)), lo + scratch.shape[0] - 1)
        n = _lvl_scores(Lp, Rp, lu, False, int(round(_to_level(u0, su))), int(round(_to_level(v0, su))),
                        int(round(p.dv / su)), lo, hi, ru, p.mode, scratch, acc)
        stats[ST_EVALS] += n
        best, t1, t2 = _best_two_peaks(scratch, n, 1)
        if t1 <= LOWEST or abs(lo + best - d0 / su) > 1.0 or not _unique(t1, t2, p.uniqueness):
            return False, conf
    if rep_lr and not local:
        # recruited onto a repeated texture: the right pixel's own ray, resolved, must come back
        # (a periodic surface beside the group's, with a repeat at the group's disparity,
        # matches there as well as the group's does)
        dr, lr_, okr, _, _ = _resolve_repeat(Lp, Rp, u0 - d0, v0, p.d_guard, p.d_max, p, scratch, acc, stats, True)
        if not okr or abs(dr - d0) > max(p.lr_tol + 0.5, 0.75 * (1 << lr_)):
            return False, conf
    if p.levels > 0 and not local and not rep:
        # left-right over the whole range on the coarsest level: the right pixel's own best
        # match must come back (an occluded left pixel, or one whose match lies outside the
        # right image, borrows a right pixel that belongs to another, nearer surface), and be
        # unique along its ray (a repeated edge whose true match lies outside the right image
        # finds one repeat from the left pixel and several from the right one)
        lt = p.levels
        if p.p_entry > 0.0:
            while lt > 1 and not _fits(u0, u0 - d0, lt, p.r_coarse, W):
                lt -= 1
        dt, t1, t2 = _right_ray_best(Lp, Rp, lt, u0 - d0, v0, p.d_guard, p.r_coarse, p, scratch, acc, stats)
        if t1 <= LOWEST or abs(dt - d0 / (1 << lt)) > 1.5 or (lt == p.levels and not _unique(t1, t2, p.uniqueness)):
            return False, conf
    return True, conf


@njit(cache=True, nogil=True, _nrt=False)
def _flat_sides_agree(Lp, Rp, lev, u0, v0, d0, p, scratch, acc, stats):
    """Whether the windows left and right of ``(u0, v0)`` on level ``lev`` agree with ``d0``.

    Used where both horizontal receptors were flat one level finer: a side that is textured
    on ``lev`` must find its own peak within 1.5 px (of ``lev``) of the centre's disparity. A
    window astride the silhouette of a plain box before a weakly textured wall takes the box's
    disparity up to a window beyond the edge; the wall's side, textured here, tells it. Two flat
    sides (a crease between plain faces) pass.
    """
    if lev > p.levels or lev < 1:
        return True
    sc = 1 << lev
    r = max(p.r_coarse, p.r_fine >> lev)
    uk = int(round(_to_level(u0, sc)))
    vk = int(round(_to_level(v0, sc)))
    dvk = int(round(p.dv / sc))
    dk = d0 / sc
    dc = int(round(dk))
    off = r + 1  # clear of the edge under the centre
    flat_var = p.flat_std * p.flat_std
    floor_s = p.min_similarity - 0.2
    for side in range(2):
        du = off if side == 0 else -off
        if _window_var(Lp[lev], uk + du, vk, r) < flat_var:
            continue
        d1, ok = _peak_sub(Lp, Rp, lev, uk + du, vk, dvk, dc, p.receptor_half_u, r, floor_s, p,
                           scratch, acc, stats)
        if not ok or abs(d1 - dk) > 1.5:
            return False
    return True


@njit(cache=True, nogil=True, _nrt=False)
def _edge_direction(L0, u, v, out):
    """Direction along the edge at ``(u, v)`` and its coherence, from the 5x5 structure tensor.

    Writes ``(e_u, e_v, coherence)`` into ``out[0:3]``: the unit vector perpendicular to the
    dominant gradient, and ``((l1 - l2) / (l1 + l2))^2`` of the tensor's eigenvalues (1 on a
    straight edge, 0 where gradients point every way or there are none).
    """
    H, W = L0.shape
    out[0] = 1.0
    out[1] = 0.0
    out[2] = 0.0
    if u < 3 or v < 3 or u > W - 4 or v > H - 4:
        return
    jxx = 0.0
    jyy = 0.0
    jxy = 0.0
    for j in range(-2, 3):
        for i in range(-2, 3):
            gx, gy = _sobel_gradient(L0, u + i, v + j)
            jxx += gx * gx
            jyy += gy * gy
            jxy += gx * gy
    tr = jxx + jyy
    if tr <= 1e-9:
        return
    diff = math.sqrt((jxx - jyy) ** 2 + 4.0 * jxy * jxy)
    out[2] = (diff / tr) ** 2
    # dominant gradient direction: angle 0.5 atan2(2 jxy, jxx - jyy); the edge runs across it
    th = 0.5 * math.atan2(2.0 * jxy, jxx - jyy)
    out[0] = -math.sin(th)
    out[1] = math.cos(th)


@njit(cache=True, nogil=True, _nrt=False)
def _lone_edge(L0, u, v, p, out):
    """Whether ``(u, v)`` lies on a straight edge with flat image on both sides of it.

    The edge direction goes to ``out[0:2]`` (see :func:`_edge_direction`); the two windows
    ``consistency_px`` across the edge must be flat (standard deviation below ``flat_std``).
    """
    if not p.edge_recruit or p.flat_std <= 0.0:
        return False
    ui = int(round(u))
    vi = int(round(v))
    _edge_direction(L0, ui, vi, out)
    if out[2] < EDGE_COHERENCE:
        return False
    nu = -out[1]  # across the edge
    nv = out[0]
    off = float(p.consistency_px)
    fv = p.flat_std * p.flat_std
    r = p.r_coarse
    return (_window_var(L0, int(round(ui + off * nu)), int(round(vi + off * nv)), r) < fv
            and _window_var(L0, int(round(ui - off * nu)), int(round(vi - off * nv)), r) < fv)


@njit(cache=True, nogil=True, inline="always")
def _window_var(L, u, v, r):
    """Variance of the ``(2r+1)^2`` window of ``L`` at ``(u, v)`` (grey levels squared; 0 outside)."""
    H, W = L.shape
    if u - r < 0 or v - r < 0 or u + r >= W or v + r >= H:
        return 0.0
    s = 0.0
    s2 = 0.0
    for j in range(-r, r + 1):
        for i in range(-r, r + 1):
            a = float(L[v + j, u + i])
            s += a
            s2 += a * a
    n = float((2 * r + 1) * (2 * r + 1))
    return max(s2 / n - (s / n) ** 2, 0.0)


@njit(cache=True, nogil=True, _nrt=False)
def _looks_like_floor(L0, R0, u, v, p):
    """Whether pixel ``(u, v)`` sees the floor: its window matches at the floor's disparity.

    In robot mode the floor plane is known, so is its disparity at every row below the
    horizon; one window sheared along that plane (the floor's disparity grows row by row)
    tells a floor pixel at the cost of a single match instead of a scan of the whole ray.
    """
    if not p.use_floor or p.floor_skip > 1.0:
        return False
    ui = int(round(u))
    vi = int(round(v))
    d_f = (vi - p.cy0) * p.floor_slope - p.doffs
    if d_f < p.d_guard or d_f > p.d_max or vi - p.cy0 < 2 * p.r_fine:
        return False
    return _plane_score(L0, R0, ui, vi, p.dv, d_f, p.floor_slope, p.r_fine, p.mode) >= p.floor_skip


@njit(cache=True, nogil=True, inline="always")
def _cell(barren, u, v, W, H):
    """Cell of the barren-territory grid ``barren`` ``(GY, GX)`` holding pixel ``(u, v)``."""
    gy, gx = barren.shape
    return min(int(v * gy / H), gy - 1), min(int(u * gx / W), gx - 1)


@njit(cache=True, nogil=True, _nrt=False)
def _random_textured_pixel(Lp, Rp, margin, p, out4, tries, barren):
    """A random pixel whose ray crosses the volume and whose texture passes the gate.

    A bacterium landing on a uniform region senses its low value at once (the Sobel weight
    of equation 4) and tumbles again, up to ``tries`` times; in robot mode so does one that
    lands on the floor (:func:`_looks_like_floor`), which is no obstacle, and, with probability
    ``a k / (1 + a k)`` (``a = p.repel``), one that lands in a cell of ``barren`` where ``k`` bacteria have already
    sensed a surface beyond the volume (a repellent left by those that found nothing there).
    Writes ``(u, v, d_lo, d_hi)``.
    """
    L0 = Lp[0]
    R0 = Rp[0]
    H, W = L0.shape
    got = False
    for attempt in range(tries):
        u = margin + np.random.random() * (W - 1 - 2 * margin)
        v = margin + np.random.random() * (H - 1 - 2 * margin)
        dlo, dhi = _ray_d_range(u, v, p)
        if dhi < dlo:
            continue
        cy, cx = _cell(barren, u, v, W, H)
        k = barren[cy, cx]
        if k > 0.0 and p.repel > 0.0 and np.random.random() * (1.0 + p.repel * k) < p.repel * k:
            continue
        out4[0] = u
        out4[1] = v
        out4[2] = dlo
        out4[3] = dhi
        got = True
        if _base_level(Lp, u, v, p)[1] >= p.texture_min and not _looks_like_floor(L0, R0, u, v, p):
            return True
    return got


@njit(cache=True, nogil=True, _nrt=False)
def _entry_pixel(Lp, Rp, margin, p, out4, scratch, acc, stats):
    """A random pixel in a strip where obstacles enter the stereo view; writes ``(u, v, d_lo, d_hi, level)``.

    Half the time the right image's left strip, ``m_e <= u_right < margin + entry_strip``
    (a share :data:`NEAR_SHARE` of the draws closer to the border than ``margin``):
    an obstacle coming in from the left is matchable there first (the left image sees it
    earlier, where the right image cannot match it, and where it first becomes matchable in
    the left image depends on its depth). The right pixel senses its own ray (from the right
    image to the left, over the volume's disparities) and the bacterium starts at the left
    pixel that matches it best. Otherwise the left image's right strip,
    ``m_e <= W - 1 - u < margin + entry_strip`` (likewise), where an obstacle coming in from the right
    is matchable first. ``m_e`` (:func:`_edge_margin`) is smaller than the colony's
    ``margin``: a pixel closer to the border than ``margin`` senses on level
    :data:`ENTRY_LEVEL`, whose windows fit there, instead of the top level (``level``, the
    level of its first sensing, says which). Textured pixels only, not the floor; the barren
    grid is not consulted (what enters is new).
    """
    L0 = Lp[0]
    R0 = Rp[0]
    H, W = L0.shape
    top = p.levels
    me = min(_edge_margin(p), margin)
    span = p.entry_strip + margin - me
    for attempt in range(p.tumble_tries):
        v = margin + np.random.random() * (H - 1 - 2 * margin)
        if np.random.random() < 0.5:
            near = np.random.random() < NEAR_SHARE
            ur = me + np.random.random() * ((margin - me) if near else span)
            if _sobel_texture(R0, int(round(ur)), int(round(v)) + p.dv) < p.texture_min:
                continue
            lev = top if ur >= margin else _fit_level(ur, p, W)
            r = p.r_coarse if lev > 0 else p.r_fine
            dt, s1, _ = _right_ray_best(Lp, Rp, lev, ur, v, p.d_min, r, p, scratch, acc, stats)
            if s1 <= LOWEST:
                continue
            u = ur + dt * (1 << lev)
            if not (margin <= u <= W - 1 - margin):
                continue
        else:
            near = np.random.random() < NEAR_SHARE
            u = W - 1 - me - np.random.random() * ((margin - me) if near else span)
            lev = top if u <= W - 1 - margin else _fit_level(u, p, W)
            if not (margin <= u <= W - 1 - me):
                continue
        dlo, dhi = _ray_d_range(u, v, p)
        if dhi < dlo:
            continue
        # full-resolution texture: what has just entered is narrow, and a coarse window
        # would straddle it
        if _sobel_texture(L0, int(round(u)), int(round(v))) < p.texture_min or _looks_like_floor(L0, R0, u, v, p):
            continue
        out4[0] = u
        out4[1] = v
        out4[2] = dlo
        out4[3] = dhi
        out4[4] = lev
        return True
    return False


@njit(cache=True, nogil=True, _nrt=False)
def _immigrant_pixel(Lp, Rp, margin, p, out4, scratch, acc, stats, barren):
    """Where a fresh bacterium starts: a share ``p_entry`` in the entry strips
    (:func:`_entry_pixel`), the others anywhere (:func:`_random_textured_pixel`). Writes
    ``(u, v, d_lo, d_hi, level)`` into ``out4[0:5]``, ``level`` the pyramid level of its first sensing."""
    out4[4] = p.levels
    if p.p_entry > 0.0 and np.random.random() < p.p_entry:
        if _entry_pixel(Lp, Rp, margin, p, out4, scratch, acc, stats):
            return True
    out4[4] = p.levels
    return _random_textured_pixel(Lp, Rp, margin, p, out4, p.tumble_tries, barren)


@njit(cache=True, nogil=True, inline="always")
def _xyz(u, v, d, p, out3):
    """``out3`` = the rig-frame point of left pixel ``(u, v)`` at disparity ``d`` (:func:`_xyz_cam`)."""
    out3[0], out3[1], out3[2] = _xyz_cam(u, v, d, p.fxb, p.doffs, p.fx, p.fy, p.cx0, p.cy0)


@njit(cache=True, nogil=True, inline="always")
def _xyz_cam(u, v, d, fxb, doffs, fx, fy, cx0, cy0):
    """``(x, y, z)`` of left pixel ``(u, v)`` at disparity ``d``, from the camera's numbers."""
    z = fxb / max(d + doffs, 1e-9)
    return (u - cx0) * z / fx - 0.5 * fxb / fx, (cy0 - v) * z / fy, z


@njit(cache=True, nogil=True, _nrt=False)
def _sense(Lp, Rp, i, u, v, dlo, dhi, p, bu, bv, bd, bsim, bfit, work, scratch, acc, stats, barren, periodic, lev):
    """Place bacterium ``i`` at pixel ``(u, v)`` and let it sense its whole ray at level ``lev``
    (the top level, or a finer one next to a side border: :func:`_entry_pixel`)."""
    bu[i] = u
    bv[i] = v
    work[i, 6] = dlo
    work[i, 7] = dhi
    work[i, 9] = lev
    # the ray is sensed beyond the volume's far end too: a surface behind it (a far wall)
    # must be seen there, not mistaken for the best match inside the volume
    d, s1, uniq, n_ray = _scan_coarse(Lp, Rp, lev, u, v, min(dlo, p.d_guard), dhi, p, scratch, acc, stats)
    g = _base_level(Lp, u, v, p)[1]
    work[i, 10] = 0.0
    if (p.repeats > 0 and p.levels > 0 and not uniq and s1 >= p.min_similarity and g >= p.texture_min
            and d >= dlo - 0.5 * (1 << lev) and stats[ST_REPEAT] < p.repeats
            and periodic[_cell(periodic, u, v, Lp[0].shape[1], Lp[0].shape[0])] == 0.0
            and _looks_periodic(scratch, n_ray, p)):
        # similar peaks along the ray: a repeated texture, which the face's extent may resolve
        dr, rl, ok, u_lo, u_hi = _resolve_repeat(Lp, Rp, u, v, dlo, dhi, p, scratch, acc, stats)
        stats[ST_REPEAT] += 1
        if u_lo >= 0.0:
            # the walks chose nothing over this stretch of the row: no ray there is tried again
            H, W = Lp[0].shape
            cy, cx0 = _cell(periodic, min(u_lo, u_hi), v, W, H)
            _, cx1 = _cell(periodic, max(u_lo, u_hi), v, W, H)
            for cx in range(cx0, cx1 + 1):
                periodic[cy, cx] = 1.0
        if ok:
            # left-right: the right pixel's own ray, resolved the same way, must come back (a
            # left pixel hidden from the right camera beside a nearer obstacle borrows a repeat
            # that the right pixel's ray, bounded by that obstacle there, cannot tell apart)
            dr2, rl2, ok2, _, _ = _resolve_repeat(Lp, Rp, u - dr, v, p.d_guard, p.d_max, p, scratch, acc, stats, True)
            ok = ok2 and abs(dr2 - dr) <= max(p.lr_tol + 0.5, 0.75 * (1 << max(rl, rl2)))
        if ok:
            d = dr
            uniq = True
            work[i, 9] = rl  # its coarse-to-fine climb starts below the level it was resolved on
            work[i, 10] = 1.0
            stats[ST_RESOLVED] += 1
    bd[i] = d
    bsim[i] = s1
    bfit[i] = max(s1, 0.0) * _weight(g, p.texture_scale) if s1 > LOWEST else LOWEST
    inside = d >= dlo - 0.5 * (1 << lev)
    work[i, 3] = 1.0 if (uniq and inside and g >= p.texture_min and s1 > LOWEST) else 0.0
    if uniq and not inside and s1 >= p.min_similarity:
        # a clear surface beyond the volume (a far wall): nothing to find here
        H, W = Lp[0].shape
        cy, cx = _cell(barren, u, v, W, H)
        barren[cy, cx] += 1.0


@njit(cache=True, nogil=True, _nrt=False)
def _adopt_repeat(Lp, Rp, i, u, v, d, lev, dlo, dhi, p, bu, bv, bd, bsim, bfit, work, scratch, acc, stats):
    """Place bacterium ``i`` at ``(u, v)`` with the resolved disparity ``d`` of the repeated
    texture of the bacterium that recruited it, if its window matches there on level ``lev``
    (the peak within a pixel of the level); returns whether it settled."""
    s = 1 << lev
    r = p.r_fine if lev == 0 else max(p.r_coarse, p.r_fine >> lev)
    dk, sim, ok = _centre_peak(Lp, Rp, lev, False, int(round(_to_level(u, s))), int(round(_to_level(v, s))),
                               int(round(p.dv / s)), int(round(d / s)), r, p.min_similarity, p, scratch, acc, stats)
    if not ok or not (dlo - 0.5 * s <= dk * s <= dhi + 0.5 * s):
        return False
    g = _base_level(Lp, u, v, p)[1]
    bu[i] = u
    bv[i] = v
    bd[i] = dk * s
    bsim[i] = sim
    bfit[i] = max(sim, 0.0) * _weight(g, p.texture_scale)
    work[i, 3] = 1.0
    work[i, 6] = dlo
    work[i, 7] = dhi
    work[i, 9] = lev
    work[i, 10] = 2.0
    return True


@njit(cache=True, nogil=True, inline="always")
def _on_floor(work, i, p):
    """Whether bacterium ``i`` (position in ``work[i, 0:3]``) rests on the floor (robot mode)."""
    return p.use_floor and work[i, 1] < p.floor_y + p.floor_tol


@njit(cache=True, nogil=True, _nrt=False)
def _pick(cum, m, x):
    """Index of the first cumulative weight above ``x`` (binary search)."""
    lo = 0
    hi = m - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if cum[mid] > x:
            hi = mid
        else:
            lo = mid + 1
    return lo


@njit(cache=True, nogil=True, _nrt=False)
def _sort_by_depth(order, work, m, tmp):
    """Stable sort of ``order[:m]`` by ``work[:, 2]`` (depth): a bottom-up merge sort through
    ``tmp`` (``>= m``), after runs of 8 sorted by insertion. Each frame starts from the index
    order, which an insertion sort alone took quadratic time to sort (0.03 ms a stream frame)."""
    run = 8
    for a0 in range(0, m, run):
        a1 = min(a0 + run, m)
        for a in range(a0 + 1, a1):
            k = order[a]
            z = work[k, 2]
            b = a - 1
            while b >= a0 and work[order[b], 2] > z:
                order[b + 1] = order[b]
                b -= 1
            order[b + 1] = k
    width = run
    in_tmp = False  # where the sorted runs are
    while width < m:
        if in_tmp:
            _merge_runs(tmp, order, work, m, width)
        else:
            _merge_runs(order, tmp, work, m, width)
        in_tmp = not in_tmp
        width *= 2
    if in_tmp:
        for k in range(m):
            order[k] = tmp[k]


@njit(cache=True, nogil=True, _nrt=False, inline="always")
def _merge_runs(src, dst, work, m, width):
    """One pass of :func:`_sort_by_depth`: the sorted runs of ``width`` in ``src[:m]``, merged
    in pairs into ``dst`` (on a tie, the left run's first: stable)."""
    for lo in range(0, m, 2 * width):
        mid = min(lo + width, m)
        hi = min(lo + 2 * width, m)
        i = lo
        j = mid
        for k in range(lo, hi):
            if i < mid and (j >= hi or not work[src[j], 2] < work[src[i], 2]):
                dst[k] = src[i]
                i += 1
            else:
                dst[k] = src[j]
                j += 1


@njit(cache=True, nogil=True, _nrt=False)
def _near_tracked(bu, bv, bd, bstate, n, u, v, d, px):
    """Whether one of the first ``n`` bacteria (the carried-over share of a stream frame:
    those that started from the last frame's points, or immigrated in place of one that lost
    its match) is already reported within ``px`` pixels of ``(u, v)`` in both directions, at
    disparity ``d`` within 1 px."""
    for j in range(n):
        if bstate[j] == STATE_REPORTED and abs(bu[j] - u) <= px and abs(bv[j] - v) <= px and abs(bd[j] - d) <= 1.0:
            return True
    return False


@njit(cache=True, nogil=True, _nrt=False)
def _seeded(Lp, Rp, i, u, v, d, applied, margin, margin_u, p, bu, bv, bd, bsim, bfit, work, scratch, acc, stats):
    """Place bacterium ``i`` where the last frame left it and climb its ray from there
    (``margin_u``: its least distance from a side border, ``margin`` from the top and bottom).

    Climbs from level ``min(1, levels)`` to full resolution around the predicted disparity;
    returns whether it settled there (converged, fit, inside the volume, textured).
    """
    H, W = Lp[0].shape
    if not (margin_u <= u <= W - 1 - margin_u and margin <= v <= H - 1 - margin):
        return False
    dlo, dhi = _ray_d_range(u, v, p)
    if not (dlo - 2.0 <= d <= dhi + 2.0):
        return False
    b, g = _base_level(Lp, u, v, p)
    if g < p.texture_min:
        return False
    conv = True
    s1 = LOWEST
    d_pred = d
    for lev in range(max(min(1, p.levels), b), b - 1, -1):
        d, s1, c = _climb(Lp, Rp, lev, u, v, d, p, scratch, acc, stats)
        conv = conv and c
    fit = max(s1, 0.0) * _weight(g, p.texture_scale)
    work[i, 8] = d - d_pred
    if not conv or fit < p.settle or not (dlo - 0.5 <= d <= dhi + 0.5):
        return False  # it immigrates instead: no known motion (column 11 stays 0)
    # its disparity's change since the last frame: the climb, and the change the prediction
    # already held (the next frame's prediction moves it on as much again)
    work[i, 11] = work[i, 8] + applied
    bu[i] = u
    bv[i] = v
    bd[i] = d
    bsim[i] = s1
    bfit[i] = fit
    work[i, 3] = 1.0
    work[i, 6] = dlo
    work[i, 7] = dhi
    return True


@njit(cache=True, nogil=True, inline="always")
def _slant_peak(L0, R0, u, v, dv, lo, hi, sl, r, mode):
    """The windows at slant ``sl`` and the integer disparities ``lo .. hi`` at ``(u, v)``:
    ``(score, disparity, score at disparity - 1, at + 1)`` of the first best interior peak
    (score :data:`LOWEST` when there is none), and the best score of all."""
    sm = _slant_score(L0, R0, u, v, dv, float(lo), sl, r, mode)
    s0 = _slant_score(L0, R0, u, v, dv, float(lo + 1), sl, r, mode)
    top = max(sm, s0)
    bs = LOWEST
    bd = 0
    bm = LOWEST
    bp = LOWEST
    for c in range(lo + 1, hi):
        sp = _slant_score(L0, R0, u, v, dv, float(c + 1), sl, r, mode)
        top = max(top, sp)
        if s0 > bs and sm > LOWEST and sp > LOWEST and s0 >= sm and s0 >= sp:
            bs = s0
            bd = c
            bm = sm
            bp = sp
        sm = s0
        s0 = sp
    return bs, bd, bm, bp, top


@njit(cache=True, nogil=True, inline="always")
def _side_best(L0, R0, u, v, dv, d_src, du, s_lo, s_hi, s_step, through, half, r, mode, best):
    """Best slanted match at ``(u, v)`` over slants ``s_lo .. s_hi`` (step ``s_step``, within
    ``+-SIDE_SLANT_MAX``) and the integer disparities within ``half`` px of ``d_src + s * du``, the
    plane through a source point ``du`` columns away (``through``), or else of any disparity
    between that and ``d_src`` (a plane that meets the source's upright surface somewhere
    between the two, as a box's side meets its front at the crease). Fills ``best``: score, disparity,
    slant, the scores at disparity - 1 and + 1 of an interior peak, and the best upright
    score; returns the number of windows compared."""
    best[0] = LOWEST
    best[5] = LOWEST
    n = 0
    ns = int(round((s_hi - s_lo) / s_step)) + 1
    for k in range(ns):
        sl = s_lo + k * s_step
        if abs(sl) > SIDE_SLANT_MAX + 1e-9:
            continue
        d_far = d_src + sl * du
        lo = int(round(d_far)) - half
        hi = int(round(d_far)) + half
        if not through:
            lo = min(lo, int(round(d_src)) - half)
            hi = max(hi, int(round(d_src)) + half)
        sc, d, sm, sp, top = _slant_peak(L0, R0, u, v, dv, lo, hi, sl, r, mode)
        n += hi - lo + 1
        if abs(sl) < 1e-9:
            best[5] = max(best[5], top)
        if sc > best[0]:
            best[0] = sc
            best[1] = d
            best[2] = sl
            best[3] = sm
            best[4] = sp
    return n


@njit(cache=True, nogil=True, inline="always")
def _side_receptor(L0, R0, u, v, dv, d_pred, sl, r, mode, floor_s):
    """Sub-pixel disparity of the slanted plane's best match within 2 px of ``d_pred`` at
    ``(u, v)``, and whether it is an interior peak of at least ``floor_s``."""
    dc = int(round(d_pred))
    sc, d, sm, sp, _ = _slant_peak(L0, R0, u, v, dv, dc - 2, dc + 2, sl, r, mode)
    if sc <= LOWEST:
        return 0.0, False
    return d + _subpixel(sm, sc, sp), sc >= floor_s


@njit(cache=True, nogil=True, _nrt=False)
def _side_faces(Lp, Rp, p, bu, bv, bd, bsim, bfit, bstate, work, stats, iwork, fwork, cover, small, scratch, acc):
    """5. Side faces: points on vertical surfaces seen obliquely, grown sideways from the
    reported points.

    An upright square window assumes one disparity across it; the side of a box seen
    obliquely, a wall the robot drives along, changes its disparity by up to a pixel per
    column (``baseline * n_x / distance`` for a vertical plane of normal ``n`` at that
    distance from the camera), and its right view is squeezed or stretched to match no upright
    window: the colony finds nothing there, just where the robot passes closest. A rectified
    level rig sees a vertical plane's disparity constant down each column, so the plane has
    one unknown more, its slant along the row.

    The sources are the reported points, nearest first. From each, a probe ``step = 2 r_fine +
    2`` px to the left and to the right (and, if that one lands across a crease, twice as far)
    is skipped where an upright window still matches near the source's disparity (its face
    goes on facing the cameras), or where the upright windows of the top level see a clear
    surface further in disparity than any plane through the source reaches (the background
    beside a silhouette). Else it searches the slants of a face that recedes from the source
    (the side of a convex obstacle: disparity falling away from it), up to
    :data:`SIDE_SLANT_MAX`, on pyramid level 2 between the source's disparity and that of the
    plane through it, then the best slant and its neighbours at full resolution. It is
    reported when its best slanted window matches at least ``side_similarity``, better than
    any upright window there by :data:`SIDE_GAIN`, with a slant of at least
    :data:`SIDE_SLANT_MIN`, an interior peak in disparity, Sobel texture above the gate,
    inside the volume and off the floor, and when four receptors (``consistency_px`` away) find
    their own peaks on the same vertical plane: above and below at its disparity, left and
    right on one line with it, their slope within :data:`SIDE_SLANT_STEP` of its slant (that
    slope becomes the point's slant). A side-face point probes on ``2 step`` further in its
    own direction and up and down its column, through its own plane, so a face grows across.

    At most ``side_probes`` searches from the sources and ``4 side_probes`` from side-face
    points run a frame; the points take the places of bacteria that reported nothing, and
    the cells of ``cover`` (one per ``step``) that hold a point are not probed again.
    """
    if p.side_probes <= 0:
        return
    m = p.agents
    L0 = Lp[0]
    R0 = Rp[0]
    H, W = L0.shape
    r = p.r_fine
    step = 2 * r + 2
    GY, GX = cover.shape
    cover[:, :] = 0
    qi = iwork[0]
    qdir = iwork[1]
    free = iwork[2]
    qs = fwork[1]
    nq = 0
    nf = 0
    for i in range(m):
        if bstate[i] == STATE_REPORTED:
            cover[min(int(bv[i]) // step, GY - 1), min(int(bu[i]) // step, GX - 1)] = 1
        else:
            free[nf] = i
            nf += 1
    # the sources, nearest first (the robot passes closest to the sides of the nearest
    # obstacles, and their sides are the most oblique): by bins of disparity, largest first
    span = max(p.d_max - p.d_min, 1.0)
    for bin_ in range(SIDE_BINS - 1, -1, -1):
        for i in range(m):
            if bstate[i] == STATE_REPORTED:
                b = min(max(int((bd[i] - p.d_min) / span * SIDE_BINS), 0), SIDE_BINS - 1)
                if b == bin_:
                    qi[nq] = i
                    qdir[nq] = 0
                    qs[nq] = 0.0
                    nq += 1
    best = small[8:14]
    xyz = small[5:8]
    off = max(p.consistency_px, 2)
    margin = r + off + 2
    tol = 2.0 * p.receptor_tol  # the colony's receptors' tolerance is in pixels of level 1
    top = p.levels
    lw = min(2, p.levels)  # the level of an upright source's first, wide slanted search
    r_w = p.r_coarse if lw > 0 else r
    sc_w = 1
    used = 0
    head = 0
    found_near = False
    wide = 0
    grown = 0
    while head < nq and grown < 4 * p.side_probes and used < nf:
        i = qi[head]
        dirs = qdir[head]
        s_src = qs[head]
        head += 1
        # an upright source probes left and right, up to twice (the first probe may lie across
        # the crease between its face and the side face); a side-face point probes on in its
        # own direction, and up and down its column (a vertical plane: the same disparity)
        n_probe = 4 if dirs == 0 else 3
        for w in range(n_probe):
            if dirs == 0:
                pu = -1 if w < 2 else 1
                pv = 0
                k = 1 + (w & 1)
            else:
                pu = dirs if w == 0 else 0
                pv = 0 if w == 0 else (-1 if w == 1 else 1)
                k = 1
            if dirs == 0 and k == 1:
                found_near = False
            if used >= nf or grown >= 4 * p.side_probes or (dirs == 0 and wide >= p.side_probes):
                break
            # a face grows on a grid of ``2 step``
            u1 = int(round(bu[i])) + pu * (k * step if dirs == 0 else 2 * step)
            v1 = int(round(bv[i])) + pv * 2 * step
            if u1 < margin or u1 > W - 1 - margin or v1 < margin or v1 > H - 1 - margin:
                continue
            cy = min(v1 // step, GY - 1)
            cx = min(u1 // step, GX - 1)
            if cover[cy, cx] != 0:
                continue
            lev_b, g = _base_level(Lp, u1, v1, p)
            if g < p.texture_min:
                continue
            du = float(u1) - bu[i]
            s_lo = s_src - 0.5 * SIDE_SLANT_STEP
            s_hi = s_src + 0.5 * SIDE_SLANT_STEP
            d_c = bd[i]
            if dirs == 0:
                if k == 2 and found_near:
                    continue
                # the upright window matches here already: the source's surface goes on
                # facing the cameras, and that is the colony's business
                dc = int(round(bd[i]))
                n = _ray_scores(L0, R0, u1, v1, p.dv, dc - 2, dc + 2, r, p.mode, scratch, acc)
                stats[ST_EVALS] += n
                up = _best_peak(scratch, n)[1]
                found_near = up >= p.side_similarity
                if found_near:
                    continue
                dlo, dhi = _ray_d_range(float(u1), float(v1), p)
                reach_px = SIDE_SLANT_MAX * abs(du) + SIDE_BACKGROUND_PX
                if top > 0:
                    # a clear upright surface far from any plane through the source (the
                    # background beside a silhouette): no side face here
                    d0, s0, uniq, _ = _scan_coarse(Lp, Rp, top, float(u1), float(v1), min(dlo, p.d_guard), dhi, p,
                                                scratch, acc, stats)
                    if uniq and s0 >= p.side_similarity and abs(d0 - bd[i]) > reach_px:
                        continue
                # every slant through the source's disparity on a coarser level, then the best
                # on full resolution
                sc_w = 1 << lw
                # the side of a convex obstacle recedes from the crease: its disparity falls away
                # from the source (a slant of the sign opposite to the probe's direction)
                n = _side_best(Lp[lw], Rp[lw], int(round(_to_level(u1, sc_w))), int(round(_to_level(v1, sc_w))),
                               int(round(p.dv / sc_w)), bd[i] / sc_w, du / sc_w,
                               -SIDE_SLANT_MAX if pu > 0 else 0.0, SIDE_SLANT_MAX if pu < 0 else 0.0,
                               SIDE_SLANT_GRID, False, 2, r_w, p.mode, best)
                wide += 1
                stats[ST_EVALS] += n
                if best[0] < p.min_similarity:
                    continue
                s_lo = best[2] - 0.5 * SIDE_SLANT_GRID
                s_hi = best[2] + 0.5 * SIDE_SLANT_GRID
                d_c = best[1] * sc_w
            n = _side_best(L0, R0, u1, v1, p.dv, d_c, 0.0 if dirs == 0 else du, s_lo, s_hi, 0.5 * (s_hi - s_lo),
                           True, 2 if dirs != 0 else max(1, sc_w - 1), r, p.mode, best)
            if dirs != 0:
                grown += 1
            stats[ST_EVALS] += n
            sc = best[0]
            sl = best[2]
            if sc < p.side_similarity or abs(sl) < SIDE_SLANT_MIN:
                continue
            if dirs == 0:
                # a new face: better than any upright window at this disparity
                up = LOWEST
                for t in range(-1, 2):
                    up = max(up, _slant_score(L0, R0, u1, v1, p.dv, best[1] + t, 0.0, r, p.mode))
                stats[ST_EVALS] += 3
                if sc < up + SIDE_GAIN:
                    continue
            d = best[1] + _subpixel(best[3], sc, best[4])
            dlo, dhi = _ray_d_range(float(u1), float(v1), p)
            if not (dlo - 0.5 <= d <= dhi + 0.5):
                continue
            # receptors on the same plane: above and below at the same disparity (a vertical
            # surface); left and right where the slant puts them, on one line with the centre,
            # and their slope (the slant measured over 2 ``off``) near the window's
            ok = True
            d_l = 0.0
            for q in range(4):
                qu = u1 + (off if q == 0 else -off if q == 1 else 0)
                qv = v1 + (off if q == 2 else -off if q == 3 else 0)
                d_q = d + sl * (qu - u1)
                dq, good = _side_receptor(L0, R0, qu, qv, p.dv, d_q, sl, r, p.mode, p.min_similarity)
                stats[ST_EVALS] += 5
                if not good:
                    ok = False
                    break
                if q == 0:
                    d_l = dq
                elif q == 1:
                    if abs(d_l + dq - 2.0 * d) > 2.0 * tol or abs((d_l - dq) / (2.0 * off) - sl) > SIDE_SLANT_STEP:
                        ok = False
                        break
                    sl = (d_l - dq) / (2.0 * off)
                elif abs(dq - d) > tol:
                    ok = False
                    break
            if not ok or abs(sl) < SIDE_SLANT_MIN:
                continue
            _xyz(float(u1), float(v1), d, p, xyz)
            if p.use_floor and xyz[1] < p.floor_y + p.floor_tol:
                continue
            conf, _ = _confidence(Lp, Rp, float(u1), float(v1), d, sc, p, lev_b)
            j = free[used]
            used += 1
            bu[j] = u1
            bv[j] = v1
            bd[j] = d
            bsim[j] = sc
            bfit[j] = conf
            bstate[j] = STATE_REPORTED
            work[j, 8] = 0.0
            cover[cy, cx] = 1
            qi[nq] = j
            qdir[nq] = dirs if dirs != 0 else pu
            qs[nq] = sl
            nq += 1
            if dirs == 0:
                found_near = True  # no second probe on this side
    stats[ST_SIDE] = used


@njit(cache=True, nogil=True, _nrt=False)
def _near_pairs(x, y, z, count, a, e, xa, ya, za, h2):
    """Of the points ``a + 1 .. e - 1`` (rows ``x``, ``y``, ``z``), how many lie within
    ``sqrt(h2)`` of ``(xa, ya, za)``; each such point's ``count`` goes up by 1. A function of
    its own, with unsigned indices, so that its loop is vectorised (a group of 240 bacteria on
    one box: 45 -> 14 us a round; the counts are exact either way)."""
    n = 0
    b0 = np.uint64(a + 1)
    for t in range(e - a - 1):
        b = b0 + np.uint64(t)
        dx = xa - x[b]
        dy = ya - y[b]
        dz = z[b] - za
        c = dx * dx + dy * dy + dz * dz < h2
        n += np.int64(c)
        count[b] += 1.0 if c else 0.0
    return float(n)


@njit(cache=True, nogil=True, _nrt=False)
def _colony(Lp, Rp, p, seeds, bu, bv, bd, bsim, bfit, bstate, stats, scratch, acc, work, barren, periodic, iwork, fwork,
            small, cover):
    """The colony, in place on preallocated arrays of length ``p.agents``.

    ``work`` is an ``(agents, 12)`` float64 scratch: columns 0-2 position (m), 3 settled flag,
    4 neighbour count, 5 near-quorum flag (from the final tests on, the base level), 6-7 the
    ray's disparity range in the volume, 8 how far (px, signed) a carried-over bacterium climbed
    from its predicted disparity (0 for others), 9 the pyramid level of its last whole-ray
    sensing (or of its repeat's resolution), 10 whether its peak was chosen among a repeated
    texture's (:func:`_resolve_repeat`), 11 how far (px, signed) a carried-over bacterium's
    disparity moved since the last frame (0 for others).
    ``barren`` is a ``(GY, GX)`` grid over the left image counting the bacteria that sensed a
    surface beyond the volume in each cell (reset here); immigrants avoid those cells.
    ``periodic``, a grid like it, marks the cells where a repeated texture's resolution walked
    and chose nothing (reset here); no ray in them is tried again.
    ``iwork`` ``(3, agents)`` int64, ``fwork`` ``(5, agents)`` float64 and ``small`` ``(16,)``
    float64 are scratch (see :class:`EngineBuffers`): the colony allocates nothing.
    """
    np.random.seed(p.seed)
    barren[:, :] = 0.0
    periodic[:, :] = 0.0
    m = p.agents
    H, W = Lp[0].shape
    top = p.levels
    s_top = 1 << top
    margin = float(max(p.r_fine + p.consistency_px, p.r_coarse * s_top) + 2)
    # in a stream, bacteria carried over may stay closer to a side border (where the entry
    # immigrants sense on a finer level)
    seed_margin = min(margin, _edge_margin(p)) if p.p_entry > 0.0 else margin
    tmp4 = small[0:5]
    xyz = small[5:8]
    for i in range(N_STATS):
        stats[i] = 0.0
    # 1. initialisation: bacteria carried over from the last frame first (each checks and
    # refines its depth with a short climb along its ray), then fresh ones at random in the
    # volume, each with a first chemotaxis along its whole ray
    n_seeds = min(seeds.shape[0], m)
    for i in range(m):
        bstate[i] = STATE_UNSETTLED
        work[i, 8] = 0.0
        work[i, 11] = 0.0
        work[i, 9] = top
        work[i, 10] = 0.0
        if i < n_seeds and _seeded(Lp, Rp, i, seeds[i, 0], seeds[i, 1], seeds[i, 2],
                                   seeds[i, 3] if seeds.shape[1] > 3 else 0.0, margin, seed_margin, p,
                                   bu, bv, bd, bsim, bfit, work, scratch, acc, stats):
            bstate[i] = STATE_SEEDED
            stats[ST_SEEDED] += 1
            continue
        if _immigrant_pixel(Lp, Rp, margin, p, tmp4, scratch, acc, stats, barren):
            _sense(Lp, Rp, i, tmp4[0], tmp4[1], tmp4[2], tmp4[3], p, bu, bv, bd, bsim, bfit, work,
                   scratch, acc, stats, barren, periodic, int(tmp4[4]))
        else:
            bu[i] = 0.5 * W
            bv[i] = 0.5 * H
            bd[i] = p.d_min
            bsim[i] = LOWEST
            bfit[i] = LOWEST
            work[i, 3] = 0.0
    # 2-3. quorum sensing, attraction of slow bacteria to large groups, tumbling
    n_iter = 0
    h2 = (0.5 * p.h) ** 2
    hh = p.h * p.h
    order = iwork[0]
    sweep_idx = iwork[1]
    quorum_idx = iwork[2]
    for i in range(m):
        order[i] = i
    cum = fwork[0]
    sweep = fwork[1:5]
    n_before = 0
    for i in range(m):
        if work[i, 3] != 0.0:
            n_before += 1
    for it in range(p.iterations):
        n_iter += 1
        for i in range(m):
            _xyz(bu[i], bv[i], bd[i], p, xyz)
            work[i, 0] = xyz[0]
            work[i, 1] = xyz[1]
            work[i, 2] = xyz[2]
            work[i, 4] = 0.0
            work[i, 5] = 0.0
        # neighbours within h/2, among settled bacteria; pairs are swept in order of depth
        # (a stable merge sort, from the last round's order), over a
        # contiguous copy of the settled ones' positions (a group on one obstacle makes the
        # sweep quadratic: it must not chase indices through ``work``)
        _sort_by_depth(order, work, m, quorum_idx)
        ns = 0
        for a in range(m):
            i = order[a]
            if work[i, 3] != 0.0:
                sweep[0, ns] = work[i, 0]
                sweep[1, ns] = work[i, 1]
                sweep[2, ns] = work[i, 2]
                sweep[3, ns] = 0.0
                sweep_idx[ns] = i
                ns += 1
        half_h = 0.5 * p.h
        e = 0
        for a in range(ns):
            za = sweep[2, a]
            # the pairs (a, b > a) nearer in depth than h/2: b up to e, which only grows
            e = max(e, a + 1)
            while e < ns and not sweep[2, e] - za >= half_h:
                e += 1
            sweep[3, a] += _near_pairs(sweep[0], sweep[1], sweep[2], sweep[3], a, e, sweep[0, a], sweep[1, a], za, h2)
        for a in range(ns):
            work[sweep_idx[a], 4] = sweep[3, a]
        n_quorum = 0  # the quorum bacteria, in index order
        for k in range(m):
            if work[k, 4] > p.T:
                quorum_idx[n_quorum] = k
                n_quorum += 1
        stats[ST_QUORUM] = max(stats[ST_QUORUM], n_quorum)
        # the region within h of a quorum bacterium becomes more attractive; the rise decides
        # only for a settled bacterium whose value lies just below the settling level (the others
        # stay or move whatever it is), so only those look for a quorum bacterium within h
        if n_quorum > 0:
            for i in range(m):
                if work[i, 3] == 0.0 or bfit[i] >= p.settle or bfit[i] * (1.0 + p.quorum_bonus) < p.settle:
                    continue
                if work[i, 4] > p.T:
                    work[i, 5] = 1.0
                    continue
                for q in range(n_quorum):
                    j = quorum_idx[q]
                    dx = work[i, 0] - work[j, 0]
                    dy = work[i, 1] - work[j, 1]
                    dz = work[i, 2] - work[j, 2]
                    if dx * dx + dy * dy + dz * dz < hh:
                        work[i, 5] = 1.0
                        break
        # recruitment weights: settled bacteria off the floor, the lonelier the stronger
        # (a pioneer on a small obstacle calls others to it)
        total = 0.0
        for k in range(m):
            if work[k, 3] != 0.0 and not _on_floor(work, k, p):
                total += 1.0 / (1.0 + work[k, 4])
            cum[k] = total
        n_slow = 0
        for i in range(m):
            value = bfit[i] * (1.0 + p.quorum_bonus * work[i, 5])
            if work[i, 3] != 0.0 and value >= p.settle and not _on_floor(work, i, p):
                continue
            # a slow bacterium (or one resting on the floor, which is no obstacle)
            n_slow += 1
            bstate[i] = STATE_UNSETTLED
            work[i, 11] = 0.0  # no longer the point the last frame left: no known motion
            moved = False
            x = np.random.random()
            kk = -1
            rad_px = 0.0
            along = False
            if x < p.p_quorum:
                if n_quorum > 0:
                    # towards a large group (the paper's quorum attraction)
                    kk = quorum_idx[int(np.random.random() * n_quorum)]
                    rad_px = p.h * p.fx / work[kk, 2]
            elif x < p.p_quorum + p.p_recruit and total > 0.0:
                kk = _pick(cum, m, np.random.random() * total)
                rad_px = max(2.0 * p.r_fine, 0.25 * p.h * p.fx / work[kk, 2])
                # a pioneer on a lone edge between flat regions (a crease between plain faces,
                # a pole before a plain wall) calls along it: there is no texture around it
                along = _lone_edge(Lp[0], bu[kk], bv[kk], p, tmp4)
            if kk >= 0 and kk != i:
                if along:
                    t = (2.0 * np.random.random() - 1.0) * rad_px
                    nu = bu[kk] + t * tmp4[0] + (2.0 * np.random.random() - 1.0)
                    nv = bv[kk] + t * tmp4[1] + (2.0 * np.random.random() - 1.0)
                else:
                    nu = bu[kk] + (2.0 * np.random.random() - 1.0) * rad_px
                    nv = bv[kk] + (2.0 * np.random.random() - 1.0) * rad_px
                if margin <= nu <= W - 1 - margin and margin <= nv <= H - 1 - margin:
                    g = _base_level(Lp, nu, nv, p)[1]
                    dlo, dhi = _ray_d_range(nu, nv, p)
                    # next to a side border (a stream only) the top level's windows do not fit:
                    # the group's depth is tried, and the ray sensed, on a finer level
                    lr = top
                    if p.p_entry > 0.0:
                        lr = min(_fit_level(nu, p, W), _fit_level(nu - bd[kk], p, W))
                    if g >= p.texture_min and dlo <= bd[kk] <= dhi and work[kk, 10] != 0.0:
                        # recruited by a bacterium whose repeated texture was resolved: the group's
                        # peak, on the level it was resolved on (a coarser one blurs its repeats)
                        if _adopt_repeat(Lp, Rp, i, nu, nv, bd[kk], int(work[kk, 9]), dlo, dhi, p, bu, bv, bd,
                                         bsim, bfit, work, scratch, acc, stats):
                            moved = True
                            stats[ST_TO_GROUP] += 1
                    elif g >= p.texture_min and dlo <= bd[kk] <= dhi:
                        d, s1, conv = _climb(Lp, Rp, lr, nu, nv, bd[kk], p, scratch, acc, stats)
                        if conv and s1 >= p.settle and dlo <= d <= dhi:
                            # the group's depth fits here: the bacterium moves there and senses
                            # its whole ray (the group's depth must be this ray's unique best)
                            _sense(Lp, Rp, i, nu, nv, dlo, dhi, p, bu, bv, bd, bsim, bfit, work,
                                   scratch, acc, stats, barren, periodic, lr)
                            moved = True
                            stats[ST_TO_GROUP] += 1
            if not moved:
                # tumble: immigrate to a fresh random place
                if _immigrant_pixel(Lp, Rp, margin, p, tmp4, scratch, acc, stats, barren):
                    _sense(Lp, Rp, i, tmp4[0], tmp4[1], tmp4[2], tmp4[3], p, bu, bv, bd, bsim, bfit,
                           work, scratch, acc, stats, barren, periodic, int(tmp4[4]))
                    stats[ST_TUMBLE] += 1
        n_now = 0
        for i in range(m):
            if work[i, 3] != 0.0:
                n_now += 1
        # stopping rule: almost all settled, or the colony no longer grows
        if n_slow <= p.stop_fraction * m or n_now - n_before < p.stop_fraction * m:
            break
        n_before = n_now
    stats[ST_ITER] = n_iter
    # 4. coarse to fine for the settled bacteria, then the final tests
    n_settled = 0
    n_rep = 0
    for i in range(m):
        work[i, 5] = 0.0  # from here on: the base level (for the silhouettes' pass)
        if work[i, 3] == 0.0:
            bstate[i] = STATE_UNSETTLED
            continue
        n_settled += 1
        d = bd[i]
        conv = True
        s1 = bsim[i]
        # the finest level with texture here (not finer than the level it sensed its ray on)
        b = min(_base_level(Lp, bu[i], bv[i], p)[0], int(work[i, 9]))
        work[i, 5] = b
        if bstate[i] != STATE_SEEDED:  # seeded bacteria already climbed to their base level
            for lev in range(int(work[i, 9]) - 1, b - 1, -1):
                d, s1, c = _climb(Lp, Rp, lev, bu[i], bv[i], d, p, scratch, acc, stats)
                conv = conv and c
                if not conv or s1 < p.settle:
                    break  # lost its match on the way down: no need to go on
        if conv and _is_faint(b, p):
            # a faint surface is tested on the top level; its disparity comes from the level
            # below, with the full-resolution window's size there (a wider view of the faint
            # texture than the coarse window), unless the match is lost on the way
            d2, s2, c2 = _climb(Lp, Rp, b - 1, bu[i], bv[i], d, p, scratch, acc, stats, p.r_fine)
            if c2 and s2 >= p.faint_similarity and abs(d2 - d) <= (1 << b):
                d = d2
        bd[i] = d
        bsim[i] = s1
        ok = conv and work[i, 6] - 0.5 <= d <= work[i, 7] + 0.5
        if bstate[i] == STATE_SEEDED and abs(work[i, 8]) <= p.track_tol and s1 >= p.min_similarity:
            # carried over, and its surface is where the last frame saw it: a point that
            # passed every test then and still matches needs no new left-right and receptor tests
            acc_ok = True
            conf, _ = _confidence(Lp, Rp, bu[i], bv[i], d, s1, p, b)
            stats[ST_TRACKED] += 1
        elif not ok:
            # lost its match on the way down, or left the volume: no test can save it
            acc_ok = False
            conf, _ = _confidence(Lp, Rp, bu[i], bv[i], d, s1, p, b)
        else:
            # a carried-over bacterium that climbed a little (its surface moved) needs the
            # local tests only: the whole ray was tested where it came from
            local = bstate[i] == STATE_SEEDED and abs(work[i, 8]) <= p.track_local
            if not local and bstate[i] != STATE_SEEDED and p.track_near > 0.0:
                local = _near_tracked(bu, bv, bd, bstate, n_seeds, bu[i], bv[i], d, p.track_near)
            acc_ok, conf = _accept(Lp, Rp, bu[i], bv[i], d, s1, p, scratch, acc, stats, local, b,
                                     work[i, 10] != 0.0, work[i, 10] == 2.0)
        bfit[i] = conf
        if ok and acc_ok:
            bstate[i] = STATE_REPORTED
            n_rep += 1
        else:
            bstate[i] = STATE_REJECTED_FINE
    stats[ST_SETTLED] = n_settled
    stats[ST_REPORTED] = n_rep
    # 5. side faces
    _side_faces(Lp, Rp, p, bu, bv, bd, bsim, bfit, bstate, work, stats, iwork, fwork, cover, small, scratch, acc)
    stats[ST_REPORTED] += stats[ST_SIDE]
    if p.own_edges:
        _own_silhouettes(Lp, p, bu, bv, bd, bstate, work, fwork, m)


#: Least grey step (mean over its three rows) that :func:`_own_silhouettes` takes for a
#: silhouette, and the standard deviation (grey levels) below which a side of it is flat
#: (``flat_receptor_std`` when set).
EDGE_STEP = 8.0
SILHOUETTE_FLAT_STD = 3.0


@njit(cache=True, nogil=True, _nrt=False)
def _own_silhouettes(Lp, p, bu, bv, bd, bstate, work, fwork, m):
    """Put each reported point beside a silhouette on the side of the surface it belongs to.

    A vertical grey step with a flat side (a box's silhouette before a plain floor or wall, or
    a plain box's before anything) matches at the disparity of the surface it bounds, but
    nothing local says on which side that surface lies: a point whose window holds the step
    may sit a pixel or a few on the farther side, a point of the box in 3D but a pixel of the
    floor in the image. The side is the one where the nearest other point at its disparity
    (within 1.5 px, and 0.5 m across, 0.3 m up or down) lies, beyond the step: the rest of
    the surface, or across a plain box its other silhouette and its creases. A point on the
    other side moves to the column next to the step on that side (the step: the largest
    along its row and the two beside it, within the reach of its window on the level its
    receptors were tested on). A point with no such neighbour stays (a lone crease between
    two plain faces has the surface on both sides).
    """
    L0 = Lp[0]
    H, W = L0.shape
    new_u = fwork[0]
    fs = p.flat_std if p.flat_std > 0.0 else SILHOUETTE_FLAT_STD
    fv = fs * fs
    for i in range(m):
        new_u[i] = bu[i]
        if bstate[i] != STATE_REPORTED:
            continue
        lev = max(p.check_level, int(work[i, 5]))  # its base level (step 4 of the colony)
        r = p.r_fine if lev == 0 else max(p.r_coarse, p.r_fine >> lev)
        reach = (r + 1) << lev
        u = int(round(bu[i]))
        v = int(round(bv[i]))
        if u - reach - 8 < 0 or u + reach + 8 > W - 1 or v < 3 or v > H - 4:
            continue
        best = -1.0
        c = u
        for k in range(u - reach, u + reach):
            g = 0.0
            for j in range(-1, 2):
                g += abs(float(L0[v + j, k + 1]) - float(L0[v + j, k]))
            if g > best:
                best = g
                c = k
        if best < 3.0 * EDGE_STEP:
            continue
        # the two sides of the step, 7x7 windows just beyond it
        if not (_window_var(L0, c - 3, v, 3) < fv or _window_var(L0, c + 4, v, 3) < fv):
            continue
        z = p.fxb / max(bd[i] + p.doffs, 1e-9)
        ru = 0.5 * p.fx / z
        rv = 0.3 * p.fy / z
        left = 1e30
        right = 1e30
        for j in range(m):
            if j == i or bstate[j] != STATE_REPORTED or abs(bd[j] - bd[i]) > 1.5 or abs(bv[j] - bv[i]) > rv:
                continue
            du = bu[j] - (c + 0.5)
            if 3.0 < du <= ru:
                right = min(right, du)
            elif -ru <= du < -3.0:
                left = min(left, -du)
        if left >= 1e30 and right >= 1e30:
            continue  # nothing says (a lone crease, or a lone silhouette)
        if right < left:
            if u <= c:
                new_u[i] = c + 1.0
        elif u > c:
            new_u[i] = float(c)
    for i in range(m):
        bu[i] = new_u[i]


@njit(cache=True, nogil=True, _nrt=False)
def _scan(L, R, p, bu, bv, bd, bsim, bfit, bstate, stats, scratch, acc, barren, small):
    """The sparse exhaustive scan: ``p.agents`` random textured pixels, whole range, full resolution."""
    np.random.seed(p.seed)
    barren[:, :] = 0.0  # the scan draws its pixels once: no territory to avoid
    margin = float(p.r_fine + p.consistency_px + 2)
    tmp4 = small[0:4]
    for i in range(N_STATS):
        stats[i] = 0.0
    n_rep = 0
    for i in range(p.agents):
        bstate[i] = STATE_UNSETTLED
        bsim[i] = LOWEST
        bfit[i] = LOWEST
        bu[i] = 0.0
        bv[i] = 0.0
        bd[i] = 0.0
        if not _random_textured_pixel((L,), (R,), margin, p, tmp4, p.tumble_tries, barren):
            continue
        u = tmp4[0]
        v = tmp4[1]
        bu[i] = u
        bv[i] = v
        if _sobel_texture(L, int(round(u)), int(round(v))) < p.texture_min:
            continue
        klo = int(math.floor(tmp4[2]))
        khi = int(math.ceil(tmp4[3]))
        if khi - klo + 1 > scratch.shape[0]:
            khi = klo + scratch.shape[0] - 1
        n = _ray_scores(L, R, int(round(u)), int(round(v)), p.dv, klo, khi, p.r_fine, p.mode, scratch, acc)
        stats[ST_EVALS] += n
        if n <= 0:
            continue
        best, s1, s2 = _best_two_peaks(scratch, n, 1)
        if s1 <= LOWEST:
            continue
        off = 0.0
        if 0 < best < n - 1:
            off = _subpixel(scratch[best - 1], s1, scratch[best + 1])
        d = klo + best + off
        bd[i] = d
        bsim[i] = s1
        unique = _unique(s1, s2, p.uniqueness)
        acc_ok, conf = _accept((L,), (R,), u, v, d, s1, p, scratch, acc, stats)
        bfit[i] = conf
        if unique and acc_ok and 0 < best < n - 1:
            bstate[i] = STATE_REPORTED
            n_rep += 1
        else:
            bstate[i] = STATE_REJECTED_FINE
    stats[ST_SETTLED] = n_rep
    stats[ST_REPORTED] = n_rep
    stats[ST_ITER] = 1


@njit(cache=True, nogil=True)
def _reported(bu, bv, bfit, bstate, width, out):
    """Indices of reported bacteria, the fittest one per pixel, in index order; returns the count."""
    n = 0
    for i in range(bstate.shape[0]):
        if bstate[i] == STATE_REPORTED:
            out[n] = i
            n += 1
    if n < 2:
        return n
    key = np.empty(n, np.int64)
    for k in range(n):
        i = out[k]
        key[k] = int(round(bv[i])) * (width + 1) + int(round(bu[i]))
    order = np.argsort(key)
    keep = np.zeros(n, np.bool_)
    a = 0
    while a < n:
        b = a
        best = a
        while b + 1 < n and key[order[b + 1]] == key[order[a]]:
            b += 1
            if bfit[out[order[b]]] > bfit[out[order[best]]]:
                best = b
        keep[order[best]] = True
        a = b + 1
    m = 0
    for k in range(n):
        if keep[k]:
            out[m] = out[k]
            m += 1
    return m


@njit(cache=True, nogil=True, _nrt=False)
def _fill_reported(idx, n, bu, bv, bd, bfit, work, fxb, doffs, fx, fy, cx0, cy0, uv, disp, fit, pts, climb):
    """The reported bacteria ``idx[:n]`` as the first ``n`` rows of arrays: pixel, disparity,
    confidence in [0, 1], rig-frame point (:func:`_xyz_cam`, from the camera's ``fxb`` to
    ``cy0``) and how far a carried-over bacterium's disparity moved since the last frame (0 for
    others)."""
    for k in range(n):
        i = idx[k]
        u, v, d = bu[i], bv[i], bd[i]
        uv[k, 0] = u
        uv[k, 1] = v
        disp[k] = d
        fit[k] = min(max(bfit[i], 0.0), 1.0)
        pts[k, 0], pts[k, 1], pts[k, 2] = _xyz_cam(u, v, d, fxb, doffs, fx, fy, cx0, cy0)
        climb[k] = work[i, 11]


@njit(cache=True, nogil=True)
def _gather_group(bu, bv, bd, bfit, bstate, work, width, fxb, doffs, fx, fy, cx0, cy0, has_floor, floor_below_y,
                  link_m, ref_depth_m, min_points):
    """The reported bacteria (one per pixel, :func:`_reported`) as arrays of their size
    (:func:`_fill_reported`), then :func:`quorumstereo.obstacles._group_points` on them."""
    idx = np.empty(bu.shape[0], np.int64)
    n = _reported(bu, bv, bfit, bstate, width, idx)
    uv = np.empty((n, 2))
    disp = np.empty(n)
    fit = np.empty(n)
    pts = np.empty((n, 3))
    climb = np.empty(n)
    _fill_reported(idx, n, bu, bv, bd, bfit, work, fxb, doffs, fx, fy, cx0, cy0, uv, disp, fit, pts, climb)
    ids, on_floor, rows = _group_points(pts, uv, fit, has_floor, floor_below_y, link_m, ref_depth_m, min_points)
    return uv, disp, fit, pts, climb, ids, on_floor, rows


@njit(cache=True, nogil=True, _nrt=False)
def _carry_over(pts, fitness, obstacle, climb, T_new, T_prev, moved, fx, fy, cx0, cy0, half_b, fxb, doffs, width,
                height, n_max, iw, fw, out):
    """Where the last frame's points start the next frame: ``(u, v, d, step)`` rows into
    ``out[:m]``, returns ``m`` (see :func:`carry_over_seeds`); ``moved``: the points are in the
    rig frame of pose ``T_prev`` and are moved into that of ``T_new`` (both rigid).

    Allocates nothing (``_nrt=False``: no reference counts either; a stream frame's first
    kernel runs on the cold caches StereoBM leaves, where each allocation and numba's argsort
    cost microseconds): ``iw`` ``(5, N + 2)`` int64 and ``fw`` ``(N, 4)`` float64 are
    scratch, ``out`` is ``(N, 4)``. The fittest-first order is the colony's stable sort
    (:func:`_sort_by_depth`, on ``-fitness`` in ``fw[:, 2]``): ``np.argsort(...,
    kind="mergesort")``'s order, fitness being finite."""
    n = pts.shape[0]
    kept = iw[0]
    by_fit = iw[1]
    tmp = iw[2]
    rank = iw[3]
    cnt = iw[4]  # per obstacle, then per rank: counts (at most n + 2 of either)
    nk = 0
    g_max = -1
    for i in range(n):
        x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
        if moved:
            # into the world by the last pose, out of it by the new one: R_new^T (R_prev p + t_prev - t_new)
            wx = T_prev[0, 0] * x + T_prev[0, 1] * y + T_prev[0, 2] * z + T_prev[0, 3] - T_new[0, 3]
            wy = T_prev[1, 0] * x + T_prev[1, 1] * y + T_prev[1, 2] * z + T_prev[1, 3] - T_new[1, 3]
            wz = T_prev[2, 0] * x + T_prev[2, 1] * y + T_prev[2, 2] * z + T_prev[2, 3] - T_new[2, 3]
            x = T_new[0, 0] * wx + T_new[1, 0] * wy + T_new[2, 0] * wz
            y = T_new[0, 1] * wx + T_new[1, 1] * wy + T_new[2, 1] * wz
            z = T_new[0, 2] * wx + T_new[1, 2] * wy + T_new[2, 2] * wz
        if not z > 1e-6:
            continue
        ui = fx * (x + half_b) / z + cx0
        vi = cy0 - fy * y / z
        # constant velocity along the ray: a point that moved in disparity last frame is
        # expected to move as much again
        di = (fxb / z - doffs) + climb[i]
        if not (ui >= 0.0 and ui <= width - 1 and vi >= 0.0 and vi <= height - 1 and np.isfinite(di)):
            continue
        kept[nk] = i
        fw[nk, 0] = ui
        fw[nk, 1] = vi
        fw[nk, 2] = -fitness[i]
        fw[nk, 3] = di
        g_max = max(g_max, obstacle[i])
        nk += 1
    # fittest first, stable
    for a in range(nk):
        by_fit[a] = a
    _sort_by_depth(by_fit, fw, nk, tmp)
    # each point's rank among the points of its obstacle, fittest first (-1: no obstacle)
    for g in range(g_max + 2):
        cnt[g] = 0
    r_max = -1
    for a in range(nk):
        g = obstacle[kept[by_fit[a]]] + 1
        rank[a] = cnt[g]
        cnt[g] += 1
        r_max = max(r_max, rank[a])
    # round robin: every obstacle's fittest, then every obstacle's second, ... (stable: a
    # counting sort by rank, in order of fitness within a rank)
    m = min(n_max, nk)
    for r in range(r_max + 2):
        cnt[r] = 0
    for a in range(nk):
        cnt[rank[a] + 1] += 1
    for r in range(r_max + 1):
        cnt[r + 1] += cnt[r]
    for a in range(nk):
        k = cnt[rank[a]]
        cnt[rank[a]] = k + 1
        if k < m:
            j = by_fit[a]
            out[k, 0] = fw[j, 0]
            out[k, 1] = fw[j, 1]
            out[k, 2] = fw[j, 3]
            out[k, 3] = climb[kept[j]]
    return m


_EYE4 = np.eye(4)


def carry_over_seeds(points_in_rig, fitness, obstacle, climb_px, rig, n_max: int, *,
                     T_world_rig=None, T_world_rig_prev=None) -> np.ndarray:
    """Where the bacteria of the last frame start the next one: ``(K, 4)`` ``(u, v, d, step)``.

    The last frame's reported points (``(N, 3)`` in the rig frame of the new frame, or of the
    last frame when both poses are given: they are then moved by the rig's motion, the
    ``(4, 4)`` rigid poses ``T_world_rig_prev`` of the last frame and ``T_world_rig`` of the
    new one), projected into the left image, their disparity moved on by the last frame's
    change ``climb_px`` (constant velocity along the ray: ``step``, the change each carries);
    those in view are shared out among the obstacles (``obstacle`` ids, ``-1`` none), fittest
    first within each, round robin, so a large obstacle cannot crowd out the few points just
    found on a new one; at most ``n_max``.
    """
    pts = np.ascontiguousarray(points_in_rig, dtype=np.float64).reshape(-1, 3)
    moved = T_world_rig is not None and T_world_rig_prev is not None
    T_new = np.ascontiguousarray(T_world_rig, dtype=np.float64) if moved else _EYE4
    T_prev = np.ascontiguousarray(T_world_rig_prev, dtype=np.float64) if moved else _EYE4
    if T_new.shape != (4, 4) or T_prev.shape != (4, 4):
        raise ValueError(f"poses must be (4, 4) matrices, got {T_new.shape} and {T_prev.shape}")
    return carry_over_prepared(pts, np.ascontiguousarray(fitness, dtype=np.float64),
                               np.ascontiguousarray(obstacle, dtype=np.int64),
                               np.ascontiguousarray(climb_px, dtype=np.float64), carry_camera(rig), int(n_max),
                               T_new if moved else None, T_prev if moved else None)


def carry_camera(rig) -> tuple[float, ...]:
    """The rig's numbers :func:`carry_over_prepared` takes (a stream keeps them)."""
    return (float(rig.fx), float(rig.fy), float(rig.cx0), float(rig.cy0), float(0.5 * rig.baseline_m),
            float(rig.focal_baseline), float(rig.doffs), float(rig.width), float(rig.height))


def carry_work(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scratch and output of :func:`_carry_over` for up to ``n`` points (a stream keeps them)."""
    return np.empty((5, n + 2), np.int64), np.empty((n, 4)), np.empty((n, 4))


def carry_over_prepared(points_in_rig, fitness, obstacle, climb_px, camera: tuple, n_max: int,
                        T_world_rig=None, T_world_rig_prev=None, *, work=None) -> np.ndarray:
    """:func:`carry_over_seeds` on arrays already of the kernel's types (C-contiguous float64,
    ``obstacle`` int64, poses ``(4, 4)`` float64 or ``None``) and ``camera`` from
    :func:`carry_camera`, without checks or conversions: what a stream calls every frame.
    ``work``: :func:`carry_work` for at least as many points (the result is a view of its
    output), or ``None`` to make it here."""
    moved = T_world_rig is not None and T_world_rig_prev is not None
    n = points_in_rig.shape[0]
    if work is None or work[2].shape[0] < n:
        work = carry_work(n)
    m = _carry_over(points_in_rig, fitness, obstacle, climb_px, T_world_rig if moved else _EYE4,
                    T_world_rig_prev if moved else _EYE4, moved, *camera, n_max, *work)
    return work[2][:m]


def gather_obstacles(buffers: "EngineBuffers", width: int, params: EngineParams, *, mount_height_m: float | None,
                     floor_tolerance_m: float, link_radius_m: float, link_reference_depth_m: float = 1.5,
                     min_points: int):
    """The reported bacteria of the last run (the fittest one per pixel), and
    :func:`quorumstereo.obstacles.group_obstacles` on their points, in one compiled call (each
    call costs tens of microseconds on the cold caches a stream's frame starts with):
    ``(uv, disparity, fitness, points_in_rig, climb, obstacle_id, obstacles, on_floor)``."""
    uv, disp, fit, pts, climb, ids, on_floor, rows = _gather_group(
        buffers.bu, buffers.bv, buffers.bd, buffers.bfit, buffers.bstate, buffers.work, int(width), params.fxb,
        params.doffs, params.fx, params.fy, params.cx0, params.cy0,
        *grouping_args(mount_height_m, floor_tolerance_m, link_radius_m, link_reference_depth_m, min_points))
    return uv, disp, fit, pts, climb, ids, obstacles_from_rows(rows), on_floor


def reported_indices(buffers: "EngineBuffers", width: int) -> np.ndarray:
    """Indices of the reported bacteria of the last run, one per pixel (the fittest)."""
    out = np.empty(buffers.agents, np.int64)
    n = _reported(buffers.bu, buffers.bv, buffers.bfit, buffers.bstate, int(width), out)
    return out[:n]


class EngineBuffers:
    """Preallocated arrays for engine runs, reused across frames."""

    def __init__(self, agents: int, max_disp_span: int):
        self.resize(agents, max_disp_span)

    def resize(self, agents: int, max_disp_span: int) -> None:
        self.agents = agents
        self.bu = np.zeros(agents)
        self.bv = np.zeros(agents)
        self.bd = np.zeros(agents)
        self.bsim = np.zeros(agents)
        self.bfit = np.zeros(agents)
        self.bstate = np.zeros(agents, np.int64)
        self.stats = np.zeros(N_STATS)
        n = max(int(max_disp_span) + 8, 64) + 4 * REPEAT_CANDIDATES  # the end: a repeat's peaks
        self.scratch = np.zeros(n)
        self.acc = np.zeros((3, n + 32), np.float32)  # room for the column sums of windows up to 31 px
        self.work = np.zeros((agents, 12))
        self.barren = np.zeros(BARREN_GRID)
        self.periodic = np.zeros(BARREN_GRID)  # cells of a repeated texture nothing resolves
        # the colony's own scratch: depth order, sweep and quorum indices; recruitment weights
        # and the sweep's positions; a few values
        self.iwork = np.zeros((3, agents), np.int64)
        self.fwork = np.zeros((5, agents))
        self.small = np.zeros(16)
        self.cover = np.zeros((1, 1), np.uint8)

    def cover_grid(self, shape, params: EngineParams) -> np.ndarray:
        """The side-face probes' ``(GY, GX)`` uint8 grid over an image of ``shape`` (see
        :func:`_side_faces`), kept from run to run."""
        step = 2 * params.r_fine + 2
        need = (shape[0] // step + 1, shape[1] // step + 1)
        if self.cover.shape != need:
            self.cover = np.zeros(need, np.uint8)
        return self.cover

    def ensure(self, agents: int, max_disp_span: int) -> None:
        if agents != self.agents or self.scratch.shape[0] < max_disp_span + 8:
            self.resize(agents, max_disp_span)


def stats_dict(stats: np.ndarray) -> dict:
    """The engine's counters as a JSON-ready dict."""
    s = stats.tolist()  # Python floats: int() of each is cheaper than of a numpy scalar
    return {"iterations": int(s[ST_ITER]), "window_evaluations": int(s[ST_EVALS]),
            "max_quorum_bacteria": int(s[ST_QUORUM]), "moved_to_group": int(s[ST_TO_GROUP]),
            "tumbles": int(s[ST_TUMBLE]), "settled": int(s[ST_SETTLED]),
            "reported": int(s[ST_REPORTED]), "carried_over": int(s[ST_SEEDED]),
            "tracked": int(s[ST_TRACKED]), "side_faces": int(s[ST_SIDE]),
            "repeat_rays": int(s[ST_REPEAT]), "repeats_resolved": int(s[ST_RESOLVED])}


_NO_SEEDS = np.zeros((0, 3))


#: Most pyramid levels above full resolution (:class:`~quorumstereo.config.LocatorConfig`'s
#: ``levels``). :func:`run_colony` pads each pyramid to ``MAX_LEVELS + 1`` arrays with
#: ``_NO_LEVEL``, which the colony never reads (it reads no level above ``params.levels``), so
#: that it is compiled once for every rig: numba compiles it in about 100 s per tuple length.
MAX_LEVELS = 3
_NO_LEVEL = np.zeros((1, 1), np.uint8)


def colony_fixed_args(pyr_left, pyr_right, params: EngineParams, buffers: EngineBuffers) -> tuple[tuple, tuple]:
    """The arguments of :func:`_colony` before ``params`` (the padded pyramids) and after the
    seeds (the buffers): what stays the same from frame to frame of a stream while the
    pyramids and the buffers are the same arrays (a stream keeps them)."""
    pad = (_NO_LEVEL,) * (MAX_LEVELS + 1 - len(pyr_left))
    return ((tuple(pyr_left) + pad, tuple(pyr_right) + pad),
            (buffers.bu, buffers.bv, buffers.bd, buffers.bsim, buffers.bfit, buffers.bstate, buffers.stats,
             buffers.scratch, buffers.acc, buffers.work, buffers.barren, buffers.periodic, buffers.iwork,
             buffers.fwork, buffers.small, buffers.cover_grid(pyr_left[0].shape, params)))


def colony_seeds_arg(seeds) -> np.ndarray:
    """``seeds`` as :func:`_colony` takes them: ``(K, 4)`` or ``(K, 3)`` C-contiguous float64
    (``None``: none); :func:`carry_over_seeds`'s rows pass as they are."""
    if seeds is None:
        return _NO_SEEDS
    if (isinstance(seeds, np.ndarray) and seeds.dtype == np.float64 and seeds.ndim == 2 and seeds.shape[1] == 4
            and seeds.flags.c_contiguous):
        return seeds
    seeds = np.ascontiguousarray(seeds, dtype=np.float64)
    return seeds if seeds.ndim == 2 and seeds.shape[1] == 4 else seeds.reshape(-1, 3)


def _colony_args(pyr_left, pyr_right, params: EngineParams, buffers: EngineBuffers, seeds) -> tuple:
    """The arguments of :func:`_colony` for :func:`run_colony`."""
    head, tail = colony_fixed_args(pyr_left, pyr_right, params, buffers)
    return head + (params, colony_seeds_arg(seeds)) + tail


def run_colony(pyr_left, pyr_right, params: EngineParams, buffers: EngineBuffers, seeds=None, *,
               kernel=None) -> None:
    """Run the bacterial colony on image pyramids.

    ``pyr_left[0]`` is the ``(H, W)`` uint8 grey image, ``pyr_left[1:]`` its coarser levels
    (see :func:`quorumstereo.preprocess.build_pyramid`); likewise on the right. ``seeds`` is
    an optional ``(K, 3)`` float64 array of ``(u, v, d)`` where bacteria carried over from the
    last frame start, or ``(K, 4)`` with the change of disparity ``d`` holds since the last
    frame (:func:`carry_over_seeds`). ``kernel``: what :func:`colony_kernel` returned for
    arguments of the same types (``None``: numba's dispatcher types them on every call).
    """
    (_colony if kernel is None else kernel)(*_colony_args(pyr_left, pyr_right, params, buffers, seeds))


def colony_kernel(pyr_left, pyr_right, params: EngineParams, buffers: EngineBuffers, seeds=None):
    """The colony compiled for the types of these arguments (compiled, or loaded from numba's
    cache, if need be), for :func:`run_colony`'s ``kernel``.

    It skips numba's dispatch, which types every argument on every call: the 64 fields of
    ``params`` cost about 50 us on the cold caches a stream's frame starts with, next to a
    millisecond for the whole frame. Valid only for arguments of exactly these types (the
    same ``params`` but for values of the same type, the same ``buffers``, aligned C-contiguous
    uint8 pyramids): it converts without checking. Without numba (``NUMBA_DISABLE_JIT``) the
    plain function.
    """
    if not hasattr(_colony, "compile"):
        return _colony
    args = _colony_args(pyr_left, pyr_right, params, buffers, seeds)
    return _colony.compile(tuple(_colony.typeof_pyval(a) for a in args))


def run_scan(left, right, params: EngineParams, buffers: EngineBuffers) -> None:
    """Run the sparse exhaustive scan on full-resolution ``(H, W)`` uint8 images."""
    _scan(left, right, params, buffers.bu, buffers.bv, buffers.bd, buffers.bsim, buffers.bfit,
          buffers.bstate, buffers.stats, buffers.scratch, buffers.acc, buffers.barren, buffers.small)
