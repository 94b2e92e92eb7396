import cv2
import numpy as np
import pytest

from quorumstereo.kernels import LOWEST, plane_score, sobel_texture, zncc_ray


def slow_zncc(L, R, u, v, d_lo, d_hi, r, dv=0):
    """The obvious numpy version."""
    out = []
    H, W = L.shape
    a = L[v - r:v + r + 1, u - r:u + r + 1].astype(np.float64)
    for d in range(d_lo, d_hi + 1):
        ur = u - d
        if ur - r < 0 or ur + r >= W:
            out.append(LOWEST)
            continue
        b = R[v + dv - r:v + dv + r + 1, ur - r:ur + r + 1].astype(np.float64)
        a0, b0 = a - a.mean(), b - b.mean()
        den = np.sqrt((a0 ** 2).sum() * (b0 ** 2).sum())
        out.append(0.0 if den < 1e-9 else float((a0 * b0).sum() / den))
    return np.array(out)


def slow_ssd(L, R, u, v, d_lo, d_hi, r):
    out = []
    a = L[v - r:v + r + 1, u - r:u + r + 1].astype(np.float64)
    for d in range(d_lo, d_hi + 1):
        b = R[v - r:v + r + 1, u - d - r:u - d + r + 1].astype(np.float64)
        out.append(1.0 / (1.0 + ((a - b) ** 2).mean() / 16.0 ** 2))
    return np.array(out)


@pytest.fixture
def pair():
    rng = np.random.default_rng(1)
    R = rng.integers(0, 256, (60, 120), dtype=np.uint8)
    L = rng.integers(0, 256, (60, 120), dtype=np.uint8)
    return L, R


@pytest.mark.parametrize("r", [1, 2, 4, 7])
@pytest.mark.parametrize("d_lo, d_hi", [(0, 40), (10, 14), (3, 3), (-5, 60)])
def test_zncc_kernel_matches_numpy(pair, r, d_lo, d_hi):
    L, R = pair
    for u, v in [(60, 30), (r + 1, r), (119 - r, 59 - r), (45, 20)]:
        got = zncc_ray(L, R, u, v, d_lo, d_hi, radius=r)
        want = slow_zncc(L, R, u, v, d_lo, d_hi, r)
        np.testing.assert_allclose(got, want, atol=1e-6)


def test_ssd_kernel_matches_numpy(pair):
    L, R = pair
    got = zncc_ray(L, R, 60, 30, 5, 30, radius=3, similarity="ssd")
    np.testing.assert_allclose(got, slow_ssd(L, R, 60, 30, 5, 30, 3), rtol=1e-12)


def test_vertical_offset_and_outside_view(pair):
    L, R = pair
    got = zncc_ray(L, R, 60, 30, 0, 10, radius=2, dv=3)
    np.testing.assert_allclose(got, slow_zncc(L, R, 60, 30, 0, 10, 2, dv=3), atol=1e-9)
    # a window that leaves the left image: the lowest value everywhere
    assert np.all(zncc_ray(L, R, 1, 30, 0, 5, radius=2) == LOWEST)
    assert np.all(zncc_ray(L, R, 60, 58, 0, 5, radius=2, dv=1) == LOWEST)


def test_zncc_finds_shift_and_ignores_gain_offset():
    rng = np.random.default_rng(2)
    R = cv2.GaussianBlur(rng.integers(0, 256, (80, 200), dtype=np.uint8), (3, 3), 0)
    L = np.roll(R, 17, axis=1)
    R2 = np.clip(0.6 * R.astype(float) + 40, 0, 255).astype(np.uint8)
    for img in (R, R2):
        s = zncc_ray(L, img, 100, 40, 0, 40, radius=4)
        assert int(np.argmax(s)) == 17
        assert s.max() > 0.99


def test_flat_window_scores_zero():
    L = np.full((30, 60), 100, np.uint8)
    R = np.random.default_rng(3).integers(0, 256, (30, 60), dtype=np.uint8)
    assert np.all(zncc_ray(L, R, 30, 15, 0, 5, radius=3) == 0.0)


def test_similarity_option_is_checked(pair):
    L, R = pair
    with pytest.raises(ValueError, match="similarity must be one of"):
        zncc_ray(L, R, 60, 30, 0, 5, similarity="sad")


def test_sobel_texture_matches_opencv():
    img = np.random.default_rng(4).integers(0, 256, (40, 50), dtype=np.uint8)
    gx = cv2.Sobel(img.astype(np.float64), cv2.CV_64F, 1, 0, ksize=3)
    gy = cv2.Sobel(img.astype(np.float64), cv2.CV_64F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    for u, v in [(10, 10), (25, 30), (2, 2), (47, 37)]:
        want = mag[v - 1:v + 2, u - 1:u + 2].mean()
        assert sobel_texture(img, u, v) == pytest.approx(want)
    assert sobel_texture(img, 1, 10) == 0.0  # too close to the border
    assert sobel_texture(np.full((20, 20), 7, np.uint8), 10, 10) == 0.0


def slow_plane(L, R, u, v, d_c, slope, r, dv=0):
    """Row by row: row ``v + j`` of the right window shifted by the plane's disparity there."""
    H, W = L.shape
    a = L[v - r:v + r + 1, u - r:u + r + 1].astype(np.float64)
    rows = []
    for j in range(-r, r + 1):
        c = u - int(round(d_c + slope * j))
        if c - r < 0 or c + r >= W:
            return LOWEST
        rows.append(R[v + dv + j, c - r:c + r + 1].astype(np.float64))
    b = np.array(rows)
    a0, b0 = a - a.mean(), b - b.mean()
    den = np.sqrt((a0 ** 2).sum() * (b0 ** 2).sum())
    return 0.0 if den < 1e-9 else float((a0 * b0).sum() / den)


@pytest.mark.parametrize("d_c, slope", [(10.0, 0.0), (12.3, 0.56), (20.0, -1.3), (115.0, 0.0)])
def test_plane_kernel_matches_numpy(pair, d_c, slope):
    L, R = pair
    for u, v, r in [(60, 30, 4), (50, 20, 2), (100, 40, 3)]:
        assert plane_score(L, R, u, v, d_c, slope, radius=r) == pytest.approx(slow_plane(L, R, u, v, d_c, slope, r), abs=1e-9)


def test_plane_kernel_recovers_a_sheared_plane():
    # a right image whose rows are shifted by a disparity growing 0.5 px per row (like a floor)
    rng = np.random.default_rng(3)
    R = rng.integers(0, 256, (80, 200), dtype=np.uint8)
    L = np.empty_like(R)
    for v in range(80):
        L[v] = np.roll(R[v], int(round(20 + 0.5 * (v - 40))))
    assert plane_score(L, R, 100, 40, 20.0, 0.5, radius=4) == pytest.approx(1.0)
    # the best single disparity is a poorer match
    assert zncc_ray(L, R, 100, 40, 20, 20, radius=4)[0] < 0.8
    with pytest.raises(ValueError, match="similarity must be one of"):
        plane_score(L, R, 100, 40, 20.0, 0.5, similarity="census")


def test_widest_window_fits_the_engine_scratch():
    """A 31x31 window (the largest the config allows) over a long ray: the column sums need
    ``n + 2 r`` entries of scratch, and the engine's buffers must hold them."""
    from quorumstereo.colony import EngineBuffers
    from quorumstereo.kernels import _ray_scores

    rng = np.random.default_rng(3)
    R = rng.integers(0, 256, (80, 200), dtype=np.uint8)
    L = np.roll(R, 12, axis=1)
    r, d_lo, d_hi = 15, 0, 120
    buf = EngineBuffers(10, d_hi - d_lo + 1)
    n = _ray_scores(L, R, 150, 40, 0, d_lo, d_hi, r, 0, buf.scratch, buf.acc)
    want = slow_zncc(L, R, 150, 40, d_lo, d_hi, r)
    np.testing.assert_allclose(buf.scratch[:n], want, atol=1e-7)
    assert int(np.argmax(buf.scratch[:n])) == 12


def exact_zncc(L, R, u, v, d_lo, d_hi, r):
    """ZNCC from exact integer window sums, in the kernel's float64 formula."""
    out = []
    a = L[v - r:v + r + 1, u - r:u + r + 1].astype(np.int64)
    n = float(a.size)
    sl, sl2 = float(a.sum()), float((a * a).sum())
    var_l = n * sl2 - sl * sl
    for d in range(d_lo, d_hi + 1):
        b = R[v - r:v + r + 1, u - d - r:u - d + r + 1].astype(np.int64)
        r1, r2, lr = float(b.sum()), float((b * b).sum()), float((a * b).sum())
        var_r = n * r2 - r1 * r1
        out.append(0.0 if var_l <= 0.5 or var_r <= 0.5 else (n * lr - sl * r1) / np.sqrt(var_l * var_r))
    return np.array(out)


@pytest.mark.parametrize("r", [1, 2, 4, 7, 12])
@pytest.mark.parametrize("d_lo, d_hi", [(0, 40), (10, 14), (3, 12), (20, 20)])
def test_zncc_kernel_is_exact(pair, r, d_lo, d_hi):
    """The window sums are integers, exact however the compiler fuses or orders them (the
    kernels may use fused multiply-adds): the scores equal those of exact sums to the bit, on
    each of the kernel's paths (5 candidates, fewer than 16, more; windows up to 15x15 and
    wider)."""
    rng = np.random.default_rng(5)
    L = rng.integers(0, 256, (80, 160), dtype=np.uint8)
    R = rng.integers(0, 256, (80, 160), dtype=np.uint8)
    for u, v in [(100, 40), (80, 30)]:
        got = zncc_ray(L, R, u, v, d_lo, d_hi, radius=r)
        np.testing.assert_array_equal(got, exact_zncc(L, R, u, v, d_lo, d_hi, r))


def test_best_two_peaks_matches_the_obvious_version():
    from quorumstereo.kernels import _best_two_peaks

    def slow(scores, n, excl):
        s = np.asarray(scores[:n])
        if n == 0:
            return -1, -1e300, -1e300
        best = int(np.argmax(s))  # the first of equals
        far = [s[k] for k in range(n) if abs(k - best) > excl]
        return best, float(s[best]), float(max(far)) if far else -1e300

    rng = np.random.default_rng(3)
    for trial in range(3000):
        n = int(rng.integers(0, 30)) if trial % 2 else int(rng.integers(0, 400))  # short scans, whole rays
        excl = int(rng.integers(0, 3))
        scores = np.round(rng.normal(size=400), 1)  # rounded: ties happen
        if trial % 7 == 0:
            scores[:] = -1.0  # all alike (LOWEST along a ray outside the image)
        assert _best_two_peaks(scores, n, excl) == slow(scores, n, excl)
