"""Preprocessing: the one-pass grey pyramid against OpenCV's conversion and resizing."""

import cv2
import numpy as np
import pytest

from quorumstereo.preprocess import ImageError, build_pyramid, checked_pair, grey_pyramid, grey_pyramid_pair, to_grey
from quorumstereo.rig import StereoRig


def _numpy_grey(bgr):
    """The slow, obvious version of the grey: BT.601 in 8-bit fixed point."""
    b, g, r = (bgr[..., c].astype(np.int64) for c in range(3))
    return ((29 * b + 150 * g + 77 * r + 128) >> 8).astype(np.uint8)


def _opencv_pyramid(bgr, levels):
    """The slow, obvious version: the grey above, then OpenCV's INTER_AREA halving of the even part."""
    g = _numpy_grey(bgr) if bgr.ndim == 3 else bgr
    out = [g]
    for _ in range(levels):
        h, w = out[-1].shape[0] // 2, out[-1].shape[1] // 2
        out.append(cv2.resize(out[-1][: 2 * h, : 2 * w], (w, h), interpolation=cv2.INTER_AREA))
    return out


@pytest.mark.parametrize("shape", [(600, 800), (61, 83), (130, 97)])
@pytest.mark.parametrize("levels", [0, 1, 3])
def test_grey_pyramid_matches_the_formula_and_opencv(shape, levels):
    rng = np.random.default_rng(shape[0] * 10 + levels)
    bgr = rng.integers(0, 256, (*shape, 3), dtype=np.uint8)
    if levels == 3 and min(shape) < 64:
        with pytest.raises(ImageError, match="too small for 3 pyramid levels"):
            grey_pyramid(bgr, levels)
        return
    want = _opencv_pyramid(bgr, levels)
    got = grey_pyramid(bgr, levels)
    assert [g.shape for g in got] == [w.shape for w in want]
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    # within one grey level of OpenCV's own conversion
    diff = np.abs(got[0].astype(int) - cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(int))
    assert diff.max() == 1 and 0.05 < np.mean(diff) < 0.25
    # the grey path
    for pyr in (grey_pyramid(want[0], levels), build_pyramid(want[0], levels)):
        assert all(np.array_equal(a, b) for a, b in zip(pyr, want))


def test_grey_pyramid_pair_is_each_images_pyramid():
    rng = np.random.default_rng(7)
    out = ([], [])
    frames = [[rng.integers(0, 256, (97, 130, 3), dtype=np.uint8) for _ in range(2)] for _ in range(2)]
    frames.append([to_grey(frames[0][0]), frames[0][1]])  # a grey left image: each on its own
    frames.append([rng.integers(0, 256, (64, 96, 3), dtype=np.uint8) for _ in range(2)])  # another size
    for left, right in frames:  # the first call makes the arrays, the second writes into them
        pl, pr = grey_pyramid_pair(left, right, 2, out=out)
        for got, img in ((pl, left), (pr, right)):
            want = _opencv_pyramid(img, 2)
            assert [g.shape for g in got] == [w.shape for w in want]
            for g, w in zip(got, want):
                np.testing.assert_array_equal(g, w)
    assert out[1][0].shape == (64, 96)
    with pytest.raises(ImageError, match="too small for 4 pyramid levels"):
        grey_pyramid_pair(*frames[-1], 4, out=out)


def test_grey_pyramid_every_colour_and_views():
    # all 2**24 colours would be slow; every value of each channel against the others' extremes
    v = np.arange(256, dtype=np.uint8)
    cols = [np.stack([v, np.full(256, a, np.uint8), np.full(256, b, np.uint8)], axis=1)[:, perm]
            for a in (0, 127, 255) for b in (0, 128, 255) for perm in ([0, 1, 2], [1, 0, 2], [2, 1, 0])]
    img = np.concatenate(cols).reshape(-1, 64, 3)
    np.testing.assert_array_equal(grey_pyramid(img, 0)[0], _numpy_grey(img))
    # to_grey gives the same grey, BGRA too (its alpha dropped)
    np.testing.assert_array_equal(to_grey(img), _numpy_grey(img))
    bgra = np.concatenate([img, np.full(img.shape[:2] + (1,), 7, np.uint8)], axis=2)
    np.testing.assert_array_equal(to_grey(bgra), _numpy_grey(img))
    # a non-contiguous view (the left half of a side-by-side frame) and a read-only grey image
    rng = np.random.default_rng(3)
    sbs = rng.integers(0, 256, (120, 320, 3), dtype=np.uint8)
    left = sbs[:, :160]
    for g, w in zip(grey_pyramid(left, 2), _opencv_pyramid(np.ascontiguousarray(left), 2)):
        np.testing.assert_array_equal(g, w)
    grey = to_grey(sbs)
    grey.flags.writeable = False
    for g, w in zip(grey_pyramid(grey, 2), _opencv_pyramid(grey, 2)):
        np.testing.assert_array_equal(g, w)


def test_grey_pyramid_reuses_arrays_and_never_writes_a_callers_image():
    rng = np.random.default_rng(4)
    out: list = []
    a = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    pa = grey_pyramid(a, 2, out=out)
    assert len(out) == 3 and all(p is o for p, o in zip(pa, out))
    grey = rng.integers(0, 256, (96, 128), dtype=np.uint8)
    keep = grey.copy()
    pg = grey_pyramid(grey, 2, out=out)
    assert pg[0] is grey and pg[1] is out[1]
    # the next colour frame goes into the arrays kept in ``out``, not into the grey image
    pb = grey_pyramid(rng.integers(0, 256, (96, 128, 3), dtype=np.uint8), 2, out=out)
    np.testing.assert_array_equal(grey, keep)
    assert pb[0] is out[0] and pb[0] is not grey
    # another size: refilled in place
    grey_pyramid(rng.integers(0, 256, (64, 64, 3), dtype=np.uint8), 1, out=out)
    assert [o.shape for o in out] == [(64, 64), (32, 32)]


def test_checked_pair_errors():
    rig = StereoRig.seed().scaled(160, 120)
    a = np.zeros((120, 160, 3), np.uint8)
    with pytest.raises(ImageError, match="differ in size"):
        checked_pair(a, np.zeros((120, 161, 3), np.uint8), rig)
    with pytest.raises(ImageError, match="calibration is for 160x120"):
        checked_pair(np.zeros((60, 80, 3), np.uint8), np.zeros((60, 80, 3), np.uint8), rig)
    with pytest.raises(ImageError, match="right image: expected 1, 3 or 4 channels"):
        checked_pair(a, np.zeros((120, 160, 2), np.uint8), rig)
    l, r, rig2 = checked_pair(a, np.zeros((120, 160), np.uint8), rig)
    assert l is a and r.ndim == 2 and rig2 == rig
