"""Preprocessing: reading images, grey conversion, size checks and the image pyramid.

Images are what ``cv2.imread`` returns: ``(H, W)`` uint8 grey or ``(H, W, 3)`` uint8 BGR.

Grey is ITU-R BT.601 luma in 8-bit fixed point, ``(29 B + 150 G + 77 R + 128) >> 8``: within one
grey level of OpenCV's ``COLOR_BGR2GRAY`` (15-bit weights; 13 % of random colours differ by one)
and cheaper: the sum fits 16 bits, so the compiled loop works on 16 pixels at once (0.13 instead
of 0.22 ms an 800x600 image here, the same work OpenCV's conversion takes 0.21 ms for).
Each pyramid level is the 2x2 mean of the one below, rounded half up (``cv2.INTER_AREA`` at
exactly half size). :func:`grey_pyramid` computes both in one pass over a colour image (a
compiled kernel, :func:`_grey_pyramid_bgr`): the colour image is read once, from memory, and
each row of level 1 is made from the two grey rows just written. :func:`to_grey` gives the same
grey; a grey image goes in as it is, so the levels are then bit for bit OpenCV's ``resize``
(``test_grey_pyramid_matches_the_formula_and_opencv``); :func:`build_pyramid` is it on a grey image.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from numba import njit

from .rig import StereoRig

__all__ = ["ImageError", "read_image", "to_grey", "prepare_pair", "build_pyramid", "grey_pyramid",
           "checked_pair"]


class ImageError(ValueError):
    """An image that cannot be used: unreadable, empty, of the wrong type or size."""


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Read an image file as ``cv2.imread`` does (grey or BGR uint8), with a clear error.

    Raises
    ------
    ImageError
        If the file is missing or cannot be decoded.
    """
    p = Path(path)
    if not p.is_file():
        raise ImageError(f"image not found: {p}")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise ImageError(f"cannot decode image: {p}")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    return img


def to_grey(image: np.ndarray, *, name: str = "image") -> np.ndarray:
    """Convert an ``(H, W)`` grey or ``(H, W, 3)`` BGR uint8 image to contiguous ``(H, W)`` uint8
    grey (the module's weights; ``(H, W, 4)`` BGRA, 16-bit and float images too)."""
    a = np.asarray(image)
    if a.size == 0 or a.ndim not in (2, 3):
        raise ImageError(f"{name}: expected an (H, W) or (H, W, 3) image, got shape {a.shape}")
    if a.dtype != np.uint8:
        if a.dtype == np.uint16:
            a = (a >> 8).astype(np.uint8)
        elif np.issubdtype(a.dtype, np.floating):
            if not np.all(np.isfinite(a)):
                raise ImageError(f"{name}: image holds NaN or infinity")
            hi = 1.0 if a.max() <= 1.0 else 255.0
            a = np.clip(a * (255.0 / hi), 0, 255).astype(np.uint8)
        else:
            raise ImageError(f"{name}: unsupported image dtype {a.dtype}")
    if a.ndim == 3:
        if a.shape[2] == 1:
            a = a[:, :, 0]
        elif a.shape[2] in (3, 4):  # BGR, or BGRA whose alpha is dropped
            bgr = np.ascontiguousarray(a[:, :, :3])
            a = np.empty(bgr.shape[:2], np.uint8)
            _grey_image(bgr, a)
        else:
            raise ImageError(f"{name}: expected 1, 3 or 4 channels, got {a.shape[2]}")
    return np.ascontiguousarray(a)


def _pair_rig(left_shape, right_shape, rig: StereoRig, resize: bool) -> StereoRig:
    """The size checks of a pair of ``(H, W)`` shapes; the rig that fits them."""
    if left_shape != right_shape:
        raise ImageError(f"left and right images differ in size: {left_shape[1]}x{left_shape[0]} "
                         f"vs {right_shape[1]}x{right_shape[0]}")
    h, w = left_shape
    if (w, h) != (rig.width, rig.height):
        if not resize:
            raise ImageError(f"images are {w}x{h} but the calibration is for {rig.width}x{rig.height} "
                             "(pass resize=True / --resize to scale the intrinsics)")
        rig = rig.scaled(w, h)
    if min(h, w) < 16:
        raise ImageError(f"images are too small ({w}x{h})")
    return rig


def prepare_pair(left: np.ndarray, right: np.ndarray, rig: StereoRig, *,
                 resize: bool = False) -> tuple[np.ndarray, np.ndarray, StereoRig]:
    """Grey, size-checked images and the rig that fits them.

    Parameters
    ----------
    left, right : (H, W) or (H, W, 3) uint8 ndarray
        The rectified pair, as ``cv2.imread`` returns it.
    rig : StereoRig
        Calibration of the pair.
    resize : bool, keyword-only
        If the images' size differs from the rig's, scale the rig's intrinsics to the images
        (``True``) or raise (``False``, the default).

    Returns
    -------
    grey_left, grey_right : (H, W) uint8 ndarray
    rig : StereoRig
        ``rig`` itself, or scaled to the images' size.
    """
    gl = to_grey(left, name="left image")
    gr = to_grey(right, name="right image")
    return gl, gr, _pair_rig(gl.shape, gr.shape, rig, resize)


def build_pyramid(grey: np.ndarray, levels: int) -> list[np.ndarray]:
    """``levels + 1`` images, each half the size of the one before (2x2 area averaging).

    All are ``(H, W)`` uint8, the first ``grey`` itself (:func:`grey_pyramid` of a grey image:
    made contiguous, and copied if read-only).
    """
    return grey_pyramid(grey, levels)


@njit(cache=True, nogil=True, boundscheck=False, _nrt=False)
def _grey_row(src, dst, n):
    """``dst[:n]`` = grey of the ``n`` BGR pixels of the flat row ``src``: ``(29 B + 150 G + 77 R
    + 128) >> 8`` (the sum fits 16 bits, so the loop works on 16 lanes at once)."""
    for i in range(n):
        dst[i] = np.uint8((np.int32(src[3 * i]) * 29 + np.int32(src[3 * i + 1]) * 150
                           + np.int32(src[3 * i + 2]) * 77 + 128) >> 8)


@njit(cache=True, nogil=True, boundscheck=False, _nrt=False)
def _grey_image(bgr, out):
    """``out`` ``(H, W)`` = grey of the C-contiguous ``(H, W, 3)`` uint8 ``bgr`` (:func:`_grey_row`)."""
    flat = bgr.reshape(bgr.shape[0], -1)
    for y in range(out.shape[0]):
        _grey_row(flat[y], out[y], out.shape[1])


@njit(cache=True, nogil=True, boundscheck=False, _nrt=False)
def _half_row(a, b, out, n):
    """``out[:n]``: 2x2 means, rounded half up, of the rows ``a`` and ``b`` (length >= 2 n)."""
    for x in range(n):  # 16-bit sums: the loop vectorises
        out[x] = np.uint8((np.uint16(a[2 * x]) + np.uint16(a[2 * x + 1]) + np.uint16(b[2 * x])
                           + np.uint16(b[2 * x + 1]) + np.uint16(2)) >> np.uint16(2))


@njit(cache=True, nogil=True, boundscheck=False, _nrt=False)
def _upper_levels(levels, first):
    """Each ``levels[k]`` for ``k > first``: the 2x2 means of ``levels[k - 1]``."""
    for k in range(first + 1, len(levels)):
        lo = levels[k - 1]
        up = levels[k]
        for y in range(up.shape[0]):
            _half_row(lo[2 * y], lo[2 * y + 1], up[y], up.shape[1])


@njit(cache=True, nogil=True, boundscheck=False, _nrt=False)
def _grey_pyramid_bgr(bgr, levels):
    """Grey of the C-contiguous ``(H, W, 3)`` uint8 ``bgr`` into ``levels[0]`` ``(H, W)``, and
    each ``levels[k]`` ``(H >> k, W >> k)`` the 2x2 means of ``levels[k - 1]``, in one pass:
    each row of level 1 is made from the two grey rows just written (still in the cache).

    Without the runtime's reference counts (``_nrt=False``: nothing here allocates), so the
    row views cost no atomic increment and decrement each (about 11k a pair, 5-7 % of a
    stream frame's time before), and the image is flattened to ``(H, 3 W)`` once, not each row."""
    g0 = levels[0]
    H, W = g0.shape
    flat = bgr.reshape(H, -1)
    y = 0
    if len(levels) > 1:
        l1 = levels[1]
        for y1 in range(l1.shape[0]):
            _grey_row(flat[y], g0[y], W)
            _grey_row(flat[y + 1], g0[y + 1], W)
            _half_row(g0[y], g0[y + 1], l1[y1], l1.shape[1])
            y += 2
    for yy in range(y, H):  # the rows no level-1 row takes (the last of an odd height)
        _grey_row(flat[yy], g0[yy], W)
    _upper_levels(levels, 1)


@njit(cache=True, nogil=True, boundscheck=False, _nrt=False)
def _grey_pyramid_bgr_pair(bgr_left, levels_left, bgr_right, levels_right):
    """:func:`_grey_pyramid_bgr` of both images of a pair, in one call."""
    _grey_pyramid_bgr(bgr_left, levels_left)
    _grey_pyramid_bgr(bgr_right, levels_right)


@njit(cache=True, nogil=True, boundscheck=False, _nrt=False)
def _pyramid_grey(levels):
    """Levels ``1..`` of ``levels`` from ``levels[0]`` (grey), as :func:`_grey_pyramid_bgr`."""
    _upper_levels(levels, 0)


def _fast_bgr(a: np.ndarray) -> bool:
    return a.dtype == np.uint8 and a.ndim == 3 and a.shape[2] == 3 and a.size > 0


def checked_pair(left: np.ndarray, right: np.ndarray, rig: StereoRig, *,
                 resize: bool = False) -> tuple[np.ndarray, np.ndarray, StereoRig]:
    """The checks of :func:`prepare_pair` without converting a colour pair yet.

    Returns the two images ready for :func:`grey_pyramid` (a ``(H, W, 3)`` uint8 BGR image as
    it is, anything else converted by :func:`to_grey`) and the rig that fits them.
    """
    a, b = np.asarray(left), np.asarray(right)
    a = a if _fast_bgr(a) else to_grey(a, name="left image")
    b = b if _fast_bgr(b) else to_grey(b, name="right image")
    return a, b, _pair_rig(a.shape[:2], b.shape[:2], rig, resize)


def grey_pyramid(image: np.ndarray, levels: int, *, name: str = "image",
                 out: list[np.ndarray] | None = None) -> list[np.ndarray]:
    """Grey conversion and pyramid of one image (:func:`to_grey`, then 2x2 means), in one pass
    over a colour image.

    Parameters
    ----------
    image : (H, W) or (H, W, 3) uint8 ndarray
        As ``cv2.imread`` returns it (other types go through :func:`to_grey`).
    levels : int
        Levels above full resolution.
    name : str, keyword-only
        What the image is called in an error message.
    out : list, optional
        The caller's arrays to write into, kept from call to call (start with an empty list):
        a stream reuses them frame after frame. Refilled in place with new arrays when their
        shapes do not fit. The returned list holds them, except that for a grey ``image`` its
        first item is ``image`` itself (``out[0]`` is then left alone).

    Returns
    -------
    list of ``levels + 1`` uint8 ndarray
        ``(H >> k, W >> k)`` each; for a grey ``image`` the first is ``image`` itself (made
        contiguous, and copied if read-only).

    Examples
    --------
    >>> import numpy as np
    >>> bgr = np.random.default_rng(0).integers(0, 256, (64, 80, 3), dtype=np.uint8)
    >>> [level.shape for level in grey_pyramid(bgr, 2)]
    [(64, 80), (32, 40), (16, 20)]
    """
    a = np.asarray(image)
    fast = _fast_bgr(a)
    if not fast:
        a = to_grey(a, name=name)
    shapes = [a.shape[:2]]
    for _ in range(int(levels)):
        h, w = shapes[-1][0] // 2, shapes[-1][1] // 2
        if h < 8 or w < 8:
            raise ImageError(f"image too small for {levels} pyramid levels ({a.shape[1]}x{a.shape[0]})")
        shapes.append((h, w))
    if out is None:
        out = []
    if len(out) != len(shapes) or any(o.shape != sh for o, sh in zip(out, shapes)):
        out[:] = [np.empty(sh, np.uint8) for sh in shapes]
    if fast:
        _grey_pyramid_bgr(np.ascontiguousarray(a), tuple(out))
        return list(out)
    if not a.flags.writeable:  # the kernel takes the levels as one tuple of one array type
        a = a.copy()
    pyr = [a] + out[1:]
    _pyramid_grey(tuple(pyr))
    return pyr


def grey_pyramid_pair(left: np.ndarray, right: np.ndarray, levels: int, *,
                      out: tuple[list, list]) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """:func:`grey_pyramid` of both images of a pair (``out``: the two lists of arrays to write
    into, kept from call to call), in one compiled call when both are colour images of one
    size whose arrays are already there: what a stream's frames are.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> a, b = (rng.integers(0, 256, (64, 80, 3), dtype=np.uint8) for _ in range(2))
    >>> pl, pr = grey_pyramid_pair(a, b, 2, out=([], []))
    >>> [level.shape for level in pr]
    [(64, 80), (32, 40), (16, 20)]
    """
    ol, orr = out
    if (_fast_bgr(left) and _fast_bgr(right) and left.shape == right.shape and len(ol) == levels + 1
            and len(orr) == levels + 1 and left.flags.c_contiguous and right.flags.c_contiguous
            and ol[0].shape == left.shape[:2] and orr[0].shape == left.shape[:2]):
        # the levels above the first follow from its shape (grey_pyramid made them)
        _grey_pyramid_bgr_pair(left, tuple(ol), right, tuple(orr))
        return list(ol), list(orr)
    return (grey_pyramid(left, levels, name="left image", out=ol),
            grey_pyramid(right, levels, name="right image", out=orr))
