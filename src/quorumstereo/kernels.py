"""Fitness kernels: the matching cost of a bacterium, compiled with numba.

Every kernel is a plain loop over a few windows of the image, never over the whole image.
Images are ``(H, W)`` uint8 grey arrays indexed ``[v, u]``. A left pixel ``(u, v)`` at
disparity ``d`` is matched with the right pixel ``(u - d, v + dv)``; ``dv`` is a vertical
offset between the rectified images (zero for a perfect rig).

Similarity measures (the ``mode`` argument):

``SIM_ZNCC`` (0)
    Zero-mean normalised cross-correlation of the two windows, in [-1, 1]. Invariant to a
    gain and an offset between the cameras, so an exposure or white-balance difference does
    not change it. A flat window scores 0.
``SIM_SSD`` (1)
    The paper's form, ``1 / (1 + mean((L - R)^2) / sigma^2)`` in (0, 1] with
    ``sigma = 16`` grey levels: high when the two windows look alike. Not invariant to gain
    or offset; kept for the faithful reproduction and the studies.

The kernels, and the colony that calls them (:mod:`quorumstereo.colony`), take their arrays
from the caller and allocate nothing, so they are compiled without numba's reference counting
(``_nrt=False``): with it, every array argument, tuple item and view took and dropped a
reference, two atomic operations that are each a full memory barrier, and on Motorcycle those
were 30% of the run time of ``locate`` (perf, 2026-12-13). A kernel compiled so cannot allocate
an array; one that must (the gathering of results) keeps the default. In the similarity
kernels (:func:`_ray_scores`, :func:`_ray5`) the window sums may be fused into multiply-adds
(``fastmath={"contract"}``, 15-30% faster): every product and partial sum there is an integer,
exact in float32 below 2**24 and in float64, so a fused and an unfused sum are the same number
and the scores do not change (``test_zncc_kernel_is_exact``).

Scores outside either view are :data:`LOWEST` (the paper: "a bacterium that does not appear
in any of the projections obtains the lowest position value").

The texture weight of equation (4) is :func:`_sobel_texture`: the mean Sobel gradient norm
over the 3x3 pixels around a projection, mapped to ``g / (g + g0)`` so that uniform regions
score low.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["SIM_ZNCC", "SIM_SSD", "SIMILARITIES", "LOWEST", "zncc_ray", "plane_score", "slant_score", "sobel_texture", "ssd_sigma"]

SIM_ZNCC = 0
SIM_SSD = 1
SIMILARITIES = {"zncc": SIM_ZNCC, "ssd": SIM_SSD}
LOWEST = -1.0
ssd_sigma = 16.0


@njit(cache=True, nogil=True, inline="always")
def _window_inside(H, W, u, v, r):
    return u - r >= 0 and u + r < W and v - r >= 0 and v + r < H


#: Candidates from which :func:`_ray_scores` scores in a loop of its own (:func:`_finish_scores`).
_SPLIT_FINISH = 16


@njit(cache=True, nogil=True, _nrt=False, fastmath={"contract"})
def _ray_scores(L, R, u, v, dv, d_lo, d_hi, r, mode, out, acc):
    """Similarity of the left window at ``(u, v)`` with right windows along the ray.

    Writes ``out[k]`` for the integer disparity ``d_lo + k``, ``k = 0 .. d_hi - d_lo``;
    returns the number of values written. Scores outside either image are ``LOWEST``.
    ``acc`` is a ``(3, n + 2 r)`` float32 scratch. Five candidates (the short scans of
    chemotaxis and the tests) take a register path (:func:`_ray5`). Longer scans share the
    right image's column sums: the sums of ``R`` and ``R**2`` over the window's rows are taken
    once per column (``n + 2 r`` columns), and each candidate's window sums slide along them,
    so only the cross term ``sum L R`` costs a multiply per pixel and candidate. The loop over
    candidates is innermost and contiguous in the right image's row, which the compiler
    vectorises (a 5x5 window's row in one pass, :func:`_cross_row5`). From
    :data:`_SPLIT_FINISH` candidates on, the scores are taken in a vectorised loop of their own
    (:func:`_finish_scores`). Every sum is an integer, exact in float32 below 2**24; the cross
    term of windows wider than 15x15 is summed row by row in float64, and their window sums
    slide in float64.
    """
    H, W = L.shape
    n = d_hi - d_lo + 1
    if n <= 0:
        return 0
    for k in range(n):
        out[k] = LOWEST
    vr = v + dv
    if not (_window_inside(H, W, u, v, r) and vr - r >= 0 and vr + r < H):
        return n
    # candidates whose right window lies inside the image: r <= u - d_lo - k <= W - 1 - r
    k0 = max(0, u - d_lo + r - W + 1)
    k1 = min(n - 1, u - d_lo - r)
    if k0 > k1:
        return n
    m = k1 - k0 + 1
    if m == 5 and n == 5:
        _ray5(L, R, u, v, vr, u - d_lo - 4, r, mode, out, acc)
        return n
    w = 2 * r + 1
    nc = m + 2 * r  # right columns under the candidates' windows
    colR = acc[0]
    colR2 = acc[1]
    sLR = acc[2]
    for c in range(nc):
        colR[c] = 0.0
        colR2[c] = 0.0
    # windows wider than 15x15 could take the cross term past 2**24: each row's part (exact
    # in float32) is then added to a float64 sum kept in ``out``
    wide = w > 15
    for t in range(m):
        sLR[t] = 0.0
        if wide:
            out[k1 - t] = 0.0
    sL = 0.0
    sL2 = 0.0
    cmin = u - d_lo - k1  # right column of the window centre for candidate k1
    # plain 2-D indexing, no row or segment views; the indices are unsigned (all are >= 0,
    # checked above), so they take no negative-index wraparound and the compiler vectorises
    # the loops over columns and candidates
    c0 = np.uint64(cmin - r)
    ul = np.uint64(u - r)
    for j in range(-r, r + 1):
        yl = np.uint64(v + j)
        yr = np.uint64(vr + j)
        for c in range(nc):
            b = np.float32(R[yr, c0 + np.uint64(c)])
            colR[c] += b
            colR2[c] += b * b
        if w == 5:
            # the coarse levels' window: the row's five left pixels in registers, one pass
            # over the candidates (the general loop's pass per pixel loads and stores every
            # candidate's sum five times; 81 candidates: 244 -> 169 ns a window)
            a0 = np.float32(L[yl, ul])
            a1 = np.float32(L[yl, ul + np.uint64(1)])
            a2 = np.float32(L[yl, ul + np.uint64(2)])
            a3 = np.float32(L[yl, ul + np.uint64(3)])
            a4 = np.float32(L[yl, ul + np.uint64(4)])
            sL += a0 + a1 + a2 + a3 + a4
            sL2 += a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3 + a4 * a4
            _cross_row5(R, yr, c0, m, a0, a1, a2, a3, a4, sLR)
            continue
        for i in range(w):
            a = np.float32(L[yl, ul + np.uint64(i)])
            sL += a
            sL2 += a * a
            ci = c0 + np.uint64(i)
            for t in range(m):
                sLR[t] += a * np.float32(R[yr, ci + np.uint64(t)])
        if wide:
            for t in range(m):
                out[k1 - t] += float(sLR[t])
                sLR[t] = 0.0
    N = float(w * w)
    sL = float(sL)
    sL2 = float(sL2)
    varL = N * sL2 - sL * sL
    if wide or m < _SPLIT_FINISH:
        # slid in float64 and scored on the way: window sums up to w * w * 255**2, past
        # float32's exact integers, or too few candidates to pay for a second loop
        _slide_and_score(colR, colR2, sLR, wide, w, m, k1, mode, N, sL, sL2, varL, out)
        return n
    # the right windows' sums, sliding along the column sums, in place over them (exact in
    # float32, below 15 * 15 * 255**2); then the scores (:func:`_finish_scores`)
    r1 = np.float32(0.0)
    r2 = np.float32(0.0)
    for c in range(w):
        r1 += colR[c]
        r2 += colR2[c]
    for t in range(m):
        c1 = colR[t]
        c2 = colR2[t]
        colR[t] = r1
        colR2[t] = r2
        if t + 1 < m:  # slide the window one column right
            r1 += colR[t + w] - c1
            r2 += colR2[t + w] - c2
    _finish_scores(colR, colR2, sLR, out, m, k1, mode, N, sL, sL2, varL)
    return n


@njit(cache=True, nogil=True, inline="always")
def _slide_and_score(colR, colR2, sLR, lr_in_out, w, m, k1, mode, N, sL, sL2, varL, out):
    """``out[k1 - t]``, ``t < m``: the scores, the right windows' sums sliding in float64 along
    the column sums ``colR``, ``colR2``; the cross sum of candidate ``t`` is ``out[k1 - t]``
    when ``lr_in_out``, else ``sLR[t]``."""
    r1 = 0.0
    r2 = 0.0
    for c in range(w):
        r1 += float(colR[c])
        r2 += float(colR2[c])
    for t in range(m):
        if t > 0:  # slide the window one column right
            r1 += float(colR[t + w - 1]) - float(colR[t - 1])
            r2 += float(colR2[t + w - 1]) - float(colR2[t - 1])
        lr = out[k1 - t] if lr_in_out else float(sLR[t])
        out[k1 - t] = _finish_score(mode, N, sL, sL2, varL, r1, r2, lr)


@njit(cache=True, nogil=True, _nrt=False, fastmath={"contract"})
def _cross_row5(R, yr, c0, m, a0, a1, a2, a3, a4, sLR):
    """``sLR[t] += sum_i a_i R[yr, c0 + t + i]``, ``t < m``: one row of a 5x5 window's cross
    sums (float32, exact: integers below 2**24). A function of its own, so that its loop over
    the candidates is vectorised."""
    for t in range(m):
        c = c0 + np.uint64(t)
        sLR[t] += (a0 * np.float32(R[yr, c]) + a1 * np.float32(R[yr, c + np.uint64(1)])
                   + a2 * np.float32(R[yr, c + np.uint64(2)]) + a3 * np.float32(R[yr, c + np.uint64(3)])
                   + a4 * np.float32(R[yr, c + np.uint64(4)]))


@njit(cache=True, nogil=True, _nrt=False, fastmath={"contract"}, error_model="numpy")
def _finish_scores(r1, r2, lr, out, m, k1, mode, N, sL, sL2, varL):
    """``out[k1 - t]``: the score of candidate ``t < m`` from its right window's sums
    ``r1[t]``, ``r2[t]`` and cross sum ``lr[t]`` (float32, exact) and the left window's.

    A function of its own, not inlined, with numpy's error model (no test for a division by
    zero, which the score's guard rules out): its loop is vectorised, where the same loop
    inside :func:`_ray_scores` is not (a square root and a division a candidate, scalar, were
    half of a long scan's cost).
    """
    for t in range(m):
        out[k1 - t] = _finish_score(mode, N, sL, sL2, varL, np.float64(r1[t]), np.float64(r2[t]), np.float64(lr[t]))


@njit(cache=True, nogil=True, _nrt=False, fastmath={"contract"})
def _col_sums(R, v0, c0, h, nc, col, col2):
    """``col[c]``, ``col2[c]``: the sums of ``R`` and ``R**2`` over rows ``v0 .. v0 + h - 1``
    of column ``c0 + c``, ``c = 0 .. nc - 1`` (float32, exact: integers below 2**24).

    A function of its own, not inlined: the compiler vectorises its loop over the columns
    here, where the same loop inside a larger kernel stays scalar.
    """
    for c in range(nc):
        col[c] = 0.0
        col2[c] = 0.0
    for j in range(h):
        y = np.uint64(v0 + j)
        for c in range(nc):
            b = np.float32(R[y, np.uint64(c0) + np.uint64(c)])
            col[c] += b
            col2[c] += b * b


@njit(cache=True, nogil=True, _nrt=False, fastmath={"contract"})
def _cross5(L, R, u, v, vr, cmin, r):
    """The left window's sums and its cross sums with the five right windows centred on
    right columns ``cmin .. cmin + 4``, in registers: ``(sL, sL2, x0, .., x4)``, ``x0`` for
    ``cmin``."""
    sL = 0.0
    sL2 = 0.0
    x0 = 0.0
    x1 = 0.0
    x2 = 0.0
    x3 = 0.0
    x4 = 0.0
    c = cmin - r
    for j in range(-r, r + 1):
        yl = v + j
        yr = vr + j
        # the five right pixels under the window column slide along the row: one new load
        b0 = float(R[yr, c])
        b1 = float(R[yr, c + 1])
        b2 = float(R[yr, c + 2])
        b3 = float(R[yr, c + 3])
        for i in range(-r, r + 1):
            a = float(L[yl, u + i])
            b4 = float(R[yr, cmin + i + 4])
            sL += a
            sL2 += a * a
            x0 += a * b0
            x1 += a * b1
            x2 += a * b2
            x3 += a * b3
            x4 += a * b4
            b0 = b1
            b1 = b2
            b2 = b3
            b3 = b4
    return sL, sL2, x0, x1, x2, x3, x4


@njit(cache=True, nogil=True, _nrt=False, fastmath={"contract"})
def _ray5(L, R, u, v, vr, cmin, r, mode, out, acc):
    """Five adjacent candidates (the short scans of chemotaxis and the tests).

    ``cmin`` is the right column of the window centre for the last candidate; ``out[4 - t]``
    gets the candidate whose right centre is ``cmin + t``. The cross sums are taken in
    registers (:func:`_cross5`); the right windows' own sums slide along the column sums of the
    ``w + 4`` right columns under them (:func:`_col_sums`, into ``acc[0]`` and ``acc[1]``) as a
    longer scan's do (:func:`_slide_and_score`): 9x9 windows 390 -> 280 ns a call, the same
    scores to the bit.
    """
    w = 2 * r + 1
    col = acc[0]
    col2 = acc[1]
    _col_sums(R, vr - r, cmin - r, w, w + 4, col, col2)
    sL, sL2, out[4], out[3], out[2], out[1], out[0] = _cross5(L, R, u, v, vr, cmin, r)
    N = float(w * w)
    varL = N * sL2 - sL * sL
    # the cross sums wait in ``out`` (float64: exact for every window size), as a wide scan's do
    _slide_and_score(col, col2, acc[2], True, w, 5, 4, mode, N, sL, sL2, varL, out)


@njit(cache=True, nogil=True, inline="always")
def _finish_score(mode, N, sL, sL2, varL, r1, r2, lr):
    if mode == SIM_ZNCC:
        varR = N * r2 - r1 * r1
        if varL <= 0.5 or varR <= 0.5:
            return 0.0
        return (N * lr - sL * r1) / math.sqrt(varL * varR)
    ssd = (sL2 + r2 - 2.0 * lr) / N
    return 1.0 / (1.0 + ssd / (ssd_sigma * ssd_sigma))


@njit(cache=True, nogil=True, inline="always")
def _best_peak(scores, n):
    """Index of the best of ``scores[:n]`` (the first of equals) and its score."""
    best = -1
    bs = -1e300
    for k in range(n):
        if scores[k] > bs:
            bs = scores[k]
            best = k
    return best, bs


@njit(cache=True, nogil=True, inline="always")
def _max_of(scores, lo, hi, m):
    """The largest of ``m`` and ``scores[lo:hi]`` (a NaN is never taken), on four running
    maxima: with one, each step's compare and select waits for the last (a whole ray's scan
    holds a few hundred scores; 320: 410 -> 140 ns for :func:`_best_two_peaks`)."""
    m0 = m
    m1 = m
    m2 = m
    m3 = m
    k = lo
    while k + 4 <= hi:
        a0 = scores[k]
        a1 = scores[k + 1]
        a2 = scores[k + 2]
        a3 = scores[k + 3]
        m0 = a0 if a0 > m0 else m0
        m1 = a1 if a1 > m1 else m1
        m2 = a2 if a2 > m2 else m2
        m3 = a3 if a3 > m3 else m3
        k += 4
    while k < hi:
        a0 = scores[k]
        m0 = a0 if a0 > m0 else m0
        k += 1
    m0 = m1 if m1 > m0 else m0
    m2 = m3 if m3 > m2 else m2
    return m2 if m2 > m0 else m0


@njit(cache=True, nogil=True, _nrt=False)
def _best_two_peaks(scores, n, excl):
    """Index of the best score (the first of equals), the score, and the best score further
    than ``excl`` from it: the maximum (:func:`_max_of`), its first index, and the maximum of
    the two plain ranges beside it; the same as :func:`_best_peak` and a loop of ``max``."""
    best = -1
    bs = _max_of(scores, 0, n, -1e300)
    if bs > -1e300:
        for k in range(n):
            if scores[k] == bs:
                best = k
                bs = scores[k]  # a tie of 0.0 and -0.0: the first one's sign, as _best_peak's
                break
    second = _max_of(scores, 0, min(best - excl, n), -1e300)
    second = _max_of(scores, max(best + excl + 1, 0), n, second)
    return best, bs, second


@njit(cache=True, nogil=True, _nrt=False)
def _subpixel(sm, s0, sp):
    """Parabola vertex offset in (-0.5, 0.5) from three scores around a maximum."""
    den = sm - 2.0 * s0 + sp
    if den >= 0.0:
        return 0.0
    off = 0.5 * (sm - sp) / den
    if off > 0.5:
        off = 0.5
    elif off < -0.5:
        off = -0.5
    return off


@njit(cache=True, nogil=True, inline="always")
def _sobel_gradient(img, u, v):
    """Sobel gradient ``(gx, gy)`` at pixel ``(u, v)`` (needs a 1-pixel border)."""
    a = np.float64(img[v - 1, u - 1])
    b = np.float64(img[v - 1, u])
    c = np.float64(img[v - 1, u + 1])
    d = np.float64(img[v, u - 1])
    f = np.float64(img[v, u + 1])
    g = np.float64(img[v + 1, u - 1])
    h = np.float64(img[v + 1, u])
    k = np.float64(img[v + 1, u + 1])
    return (c + 2.0 * f + k) - (a + 2.0 * d + g), (g + 2.0 * h + k) - (a + 2.0 * b + c)


@njit(cache=True, nogil=True, inline="always")
def _sobel_norm(img, u, v):
    """Sobel gradient norm at pixel ``(u, v)`` (needs a 1-pixel border)."""
    gx, gy = _sobel_gradient(img, u, v)
    return math.sqrt(gx * gx + gy * gy)


@njit(cache=True, nogil=True, inline="always")
def _sobel_texture(img, u, v):
    """Mean Sobel norm over the 3x3 pixels around ``(u, v)``; 0 too close to the border."""
    H, W = img.shape
    if u < 2 or v < 2 or u > W - 3 or v > H - 3:
        return 0.0
    s = 0.0
    for j in range(-1, 2):
        for i in range(-1, 2):
            s += _sobel_norm(img, u + i, v + j)
    return s / 9.0


@njit(cache=True, nogil=True, _nrt=False)
def _plane_score(L, R, u, v, dv, d_c, slope, r, mode):
    """Similarity of the left window at ``(u, v)`` with a right window sheared along a plane.

    Row ``v + j`` of the window is compared at disparity ``d_c + slope * j`` (rounded): the
    disparity of a plane whose disparity grows by ``slope`` per image row, as the floor's
    does. Returns ``LOWEST`` when a window leaves either image.
    """
    H, W = L.shape
    vr = v + dv
    if not (_window_inside(H, W, u, v, r) and vr - r >= 0 and vr + r < H):
        return LOWEST
    sL = 0.0
    sL2 = 0.0
    sR = 0.0
    sR2 = 0.0
    sLR = 0.0
    for j in range(-r, r + 1):
        c = u - int(round(d_c + slope * j))
        if c - r < 0 or c + r >= W:
            return LOWEST
        for i in range(-r, r + 1):
            a = float(L[v + j, u + i])
            b = float(R[vr + j, c + i])
            sL += a
            sL2 += a * a
            sR += b
            sR2 += b * b
            sLR += a * b
    N = float((2 * r + 1) * (2 * r + 1))
    return _finish_score(mode, N, sL, sL2, N * sL2 - sL * sL, sR, sR2, sLR)


@njit(cache=True, nogil=True, _nrt=False, fastmath={"contract"})
def _slant_score(L, R, u, v, dv, d_c, slant, r, mode):
    """Similarity of the left window at ``(u, v)`` with a right window stretched along a plane.

    Column ``u + i`` of the window is compared at disparity ``d_c + slant * i``, the right row
    sampled between pixels by linear interpolation: the disparity of a vertical surface whose
    disparity changes by ``slant`` per image column (the side of a box seen obliquely, where
    a square right window mixes the face with what lies beside it). ``slant`` must be below
    1 (at 1 the right camera sees the surface edge on). Returns ``LOWEST`` when a window
    leaves either image.
    """
    H, W = L.shape
    vr = v + dv
    if not (_window_inside(H, W, u, v, r) and vr - r >= 0 and vr + r < H):
        return LOWEST
    step = 1.0 - slant
    x_lo = u - d_c - r * step
    x_hi = u - d_c + r * step
    if step <= 0.0 or x_lo < 0.0 or x_hi > W - 2.0:
        return LOWEST
    sL = 0.0
    sL2 = 0.0
    sR = 0.0
    sR2 = 0.0
    sLR = 0.0
    # row by row (contiguous in both images); the right row's sample positions are the same
    # in every row
    ul = np.uint64(u - r)
    for j in range(-r, r + 1):
        yl = np.uint64(v + j)
        yr = np.uint64(vr + j)
        for i in range(2 * r + 1):
            x = x_lo + i * step
            c = np.uint64(int(x))
            f = x - float(c)
            a = float(L[yl, ul + np.uint64(i)])
            b = float(R[yr, c]) + f * (float(R[yr, c + np.uint64(1)]) - float(R[yr, c]))
            sL += a
            sL2 += a * a
            sR += b
            sR2 += b * b
            sLR += a * b
    N = float((2 * r + 1) * (2 * r + 1))
    return _finish_score(mode, N, sL, sL2, N * sL2 - sL * sL, sR, sR2, sLR)


def _mode(similarity: str) -> int:
    if similarity not in SIMILARITIES:
        raise ValueError(f"similarity must be one of {sorted(SIMILARITIES)}, got {similarity!r}")
    return SIMILARITIES[similarity]


def _grey(image) -> np.ndarray:
    return np.ascontiguousarray(image, dtype=np.uint8)


def zncc_ray(left, right, u, v, d_lo, d_hi, *, radius=4, dv=0, similarity="zncc"):
    """Similarity of the left window at ``(u, v)`` with the right image along its ray.

    Parameters
    ----------
    left, right : (H, W) uint8 ndarray
        Grey rectified images.
    u, v : int
        Left pixel (column, row).
    d_lo, d_hi : int
        Integer disparity range, inclusive.
    radius : int, keyword-only
        The window is ``(2 radius + 1)`` pixels square.
    dv : int, keyword-only
        Vertical offset of the right image, pixels.
    similarity : {'zncc', 'ssd'}, keyword-only

    Returns
    -------
    (d_hi - d_lo + 1,) float64 ndarray
        Score per disparity, ``LOWEST`` where a window leaves either image.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> right = rng.integers(0, 256, (40, 80), dtype=np.uint8)
    >>> left = np.roll(right, 5, axis=1)
    >>> int(np.argmax(zncc_ray(left, right, 40, 20, 0, 10)))
    5
    """
    mode = _mode(similarity)
    left, right = _grey(left), _grey(right)
    n = int(d_hi) - int(d_lo) + 1
    out = np.empty(max(n, 0), np.float64)
    acc = np.empty((3, max(n, 1) + 2 * int(radius)), np.float32)
    _ray_scores(left, right, int(u), int(v), int(dv), int(d_lo), int(d_hi), int(radius),
                mode, out, acc)
    return out


def plane_score(left, right, u, v, disparity_px, slope_px_per_row, *, radius=4, dv=0, similarity="zncc"):
    """Similarity of the left window at ``(u, v)`` with the right window of a plane.

    Row ``v + j`` of the window is matched at disparity ``disparity_px + slope_px_per_row * j``
    (rounded to whole pixels), the disparity of a plane such as the floor.

    Parameters
    ----------
    left, right : (H, W) uint8 ndarray
    u, v : int
        Left pixel (column, row).
    disparity_px : float
        Disparity of the plane at row ``v``.
    slope_px_per_row : float
        Growth of the plane's disparity per image row.
    radius, dv, similarity
        As in :func:`zncc_ray`.

    Returns
    -------
    float
        The similarity, ``LOWEST`` where a window leaves either image.
    """
    return float(_plane_score(_grey(left), _grey(right), int(u), int(v), int(dv), float(disparity_px),
                              float(slope_px_per_row), int(radius), _mode(similarity)))


def slant_score(left, right, u, v, disparity_px, slant_px_per_col, *, radius=4, dv=0, similarity="zncc"):
    """Similarity of the left window at ``(u, v)`` with the right window of a vertical plane.

    Column ``u + i`` of the window is matched at disparity ``disparity_px + slant_px_per_col
    * i``, the right image interpolated linearly between pixels: the disparity of a vertical
    surface seen obliquely (a rectified, level rig sees a vertical plane's disparity change
    along the rows only, by ``baseline * n_x / distance`` per column for a plane of unit normal
    ``n`` at ``distance`` from the left camera).

    Parameters
    ----------
    left, right : (H, W) uint8 ndarray
    u, v : int
        Left pixel (column, row).
    disparity_px : float
        Disparity of the plane at column ``u``.
    slant_px_per_col : float
        Change of the plane's disparity per image column, below 1.
    radius, dv, similarity
        As in :func:`zncc_ray`.

    Returns
    -------
    float
        The similarity, ``LOWEST`` where a window leaves either image.

    Examples
    --------
    >>> rng = np.random.default_rng(0)
    >>> right = rng.integers(0, 256, (40, 200), dtype=np.uint8)
    >>> cols = np.arange(200) - 10 - 0.5 * (np.arange(200) - 100)  # disparity 10 + 0.5 (u - 100)
    >>> left = np.stack([np.interp(cols, np.arange(200), row) for row in right.astype(float)]).astype(np.uint8)
    >>> round(slant_score(left, right, 100, 20, 10.0, 0.5), 2) > round(slant_score(left, right, 100, 20, 10.0, 0.0), 2)
    True
    """
    mode = _mode(similarity)
    if not slant_px_per_col < 1.0:
        raise ValueError(f"slant_px_per_col must be below 1 (edge on to the right camera), got {slant_px_per_col!r}")
    return float(_slant_score(_grey(left), _grey(right), int(u), int(v), int(dv), float(disparity_px),
                              float(slant_px_per_col), int(radius), mode))


def sobel_texture(image, u, v):
    """Mean Sobel gradient norm over the 3x3 pixels around ``(u, v)`` of an ``(H, W)`` uint8 image."""
    return float(_sobel_texture(np.ascontiguousarray(image, dtype=np.uint8), int(u), int(v)))
