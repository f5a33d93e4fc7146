"""Stage 4's NLM filter (kernels/nlm_filter.cl) against its float64 reference
(quieten.reference.nlm_filter), the reference against the per-pixel statement of its formulas,
and the filter's properties.

Bound per pixel (eps = 2^-23), for the kernel against the reference on the same float32 inputs:
    |F_kernel - F_ref| <= spread * eps * O * 64 (1 + 2 / k^2 + df_max) + (O/2 + 8) eps |F| + FLT_MIN
  * spread = max |u_q - u_p| over the search window (a weighted mean cannot move further);
  * each per-pixel term t = num / den is formed on values scaled into [1, 2) (exact), and its
    rounding error is <= ~8 eps (|t| + 2 / k^2): the variance part of num is at most 2 / k^2 of
    den; the patch mean keeps that bound, and a weight exp(-P) then errs by <= w 8 eps (P + 2 /
    k^2) <= 8 eps (1/e + 2 / k^2) absolutely (w P <= 1/e), plus the feature distance's relative
    rounding (w df eps);
  * O taps: the weights' errors add up in both sums.
The firefly guard's compare (u0 > cap) can fall either side where u0 is within rounding of cap,
which moves u by that rounding: covered by the same bound (it is a relative eps of u).
"""
import numpy as np
import pytest

from quieten.reference.nlm_filter import (guide_gradient2, inverse_bandwidth, nlm_filter,
                                          nlm_filter_direct, prepare, window_offsets)
from quieten.stages import row_strips
from quieten.stages.nlm_filter import NLMFilter, halo

EPS = float(np.finfo(np.float32).eps)
TINY = float(np.finfo(np.float32).tiny)


def _stats(blend, count, var):
    b = np.asarray(blend, np.float32)
    return np.stack([np.asarray(count, np.float32), b, np.asarray(var, np.float32), b, b])


def _random(rng, C, H, W, scale=1.0, nvar=0.05):
    b = (rng.random((C, H, W)) * scale).astype(np.float32)
    cnt = rng.integers(0, 6, (C, H, W)).astype(np.float32)
    var = (rng.random((C, H, W)) * nvar * scale * scale).astype(np.float32)
    return b, cnt, var


def _window_spread(u, R):
    C, H, W = u.shape
    p = np.pad(np.where(np.isfinite(u), u, np.nan), ((0, 0), (R, R), (R, R)), constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(p, (2 * R + 1, 2 * R + 1), axis=(1, 2))
    with np.errstate(invalid="ignore"):
        hi = np.nanmax(win, axis=(-2, -1))
        lo = np.nanmin(win, axis=(-2, -1))
    return np.nan_to_num(np.maximum(np.abs(hi - u), np.abs(u - lo)), nan=0.0, posinf=0.0)


def _check(device, b, cnt, var, guides=None, scale=None, vector_width=16, features=None, **kw):
    st = _stats(b, cnt, var)
    f = NLMFilter(device, vector_width=vector_width, **kw)
    got = f.run(b, st, guides=guides, guide_scale=scale, guide_features=features)
    R, k, fk = f.search, f.k, f.feature_k
    p = dict(search=R, patch=f.patch, k=k, firefly=f.firefly, feature_k=fk,
             feature_floor=f.feature_floor)
    want = nlm_filter(st[1], st[0], st[2], guides=guides, guide_scale=scale,
                      guide_features=features, **p)
    u, _ = prepare(st[1], st[0], st[2], f.firefly)
    df = 0.0
    if guides is not None:   # the largest feature distance any tap can have
        g = np.where(np.isfinite(guides), guides, 0.0).astype(np.float64)
        bw = inverse_bandwidth(guides, scale, features, fk, f.feature_floor)
        # the kernel forms each term as g_q s - g_p s (s = sqrt(b)): its rounding is relative
        # to |g| s, not to the difference
        big = np.ptp(g, axis=(1, 2)) + 2 * np.abs(g).max(axis=(1, 2))
        df = float(np.sum(big ** 2 * bw.max(axis=(1, 2))))
    O = (2 * R + 1) ** 2
    spread = _window_spread(u, R)
    fin = np.isfinite(want)
    assert np.array_equal(fin, np.isfinite(got)), "finite where the reference is"
    assert np.array_equal(np.isnan(want), np.isnan(got))
    w = np.where(fin, want, 0.0)
    # + the sums' own rounding: O products and additions, then the division (worst case)
    bound = spread * EPS * O * 64 * (1 + 2 / k ** 2 + df) + (O / 2 + 8) * EPS * np.abs(w) + TINY
    err = np.abs(np.where(fin, got, 0.0) - w)
    bad = err > bound
    assert not bad.any(), (f"{bad.sum()} over bound; worst {err[bad].max()} bound "
                           f"{bound[bad][err[bad].argmax()]} at {np.argwhere(bad)[0]}")
    return got, want


@pytest.mark.parametrize("vw", [1, 16])
@pytest.mark.parametrize("kw", [dict(), dict(firefly=2.0), dict(search=3, patch=2, k=1.0),
                                dict(search=1, patch=0, k=0.3),
                                dict(search=2, k=0.45, firefly=0.0), dict(search=0)])
def test_kernel_matches_reference_random(device, vw, kw):
    rng = np.random.default_rng(7)
    b, cnt, var = _random(rng, 3, 13, 37)
    _check(device, b, cnt, var, vector_width=vw, **kw)


@pytest.mark.parametrize("vw", [8, 16])
@pytest.mark.parametrize("patch", [1, 2, 3, 4])
def test_every_patch_radius_matches_the_reference(device, patch, vw):
    # the 8- and 16-lane row sums' shuffle indices depend on the patch radius: each one against
    # the reference, on a frame wide enough for work-items whose taps all lie inside the row
    rng = np.random.default_rng(20 + patch)
    b, cnt, var = _random(rng, 3, 11, 53)
    _check(device, b, cnt, var, vector_width=vw, search=2, patch=patch)


# 4 lanes: the row sums' plain-load form (8 and 16 lanes shuffle two loads)
@pytest.mark.parametrize("vw", [1, 4, 8, 16])
def test_kernel_matches_reference_with_guides(device, vw):
    rng = np.random.default_rng(3)
    b, cnt, var = _random(rng, 3, 11, 21)
    g = rng.random((6, 11, 21)).astype(np.float32)
    g[2, 3, 4] = np.nan          # an unknown guide difference adds 0
    g[5, 7, 1] = np.inf
    s = np.array([1.0, 2.0, 0.5, 3.0, 1.0, 1.5], np.float32)
    _check(device, b, cnt, var, guides=g, scale=s, vector_width=vw, feature_k=1.3, firefly=3.0)
    for features, floor in (((3, 3), 0.5), ((1, 2, 3), 0.05), ((6,), 20.0)):
        _check(device, b, cnt, var, guides=g, scale=s, vector_width=vw, features=features,
               feature_floor=floor)


@pytest.mark.parametrize("vw", [1, 16])
@pytest.mark.parametrize("case", ["off", "huge", "tiny", "flat", "inf_gradient", "nan_gradient"])
def test_kernel_matches_reference_extreme_guides(device, vw, case):
    rng = np.random.default_rng(13)
    b, cnt, var = _random(rng, 3, 9, 19)
    g = rng.random((4, 9, 19)).astype(np.float32)
    s = np.array([1.0, 2.0, 0.5, 3.0], np.float32)
    if case == "off":              # a feature with scale 0 (constant over the window) is off
        s[1:] = 0
    elif case == "huge":           # squares overflow float32; b underflows or the floor dominates
        g = (g * 3e30).astype(np.float32)
    elif case == "tiny":           # b capped at FLT_MAX
        g = (g * 1e-30).astype(np.float32)
        s[:] = 1e25
    elif case == "flat":           # no gradient: the floor alone
        g[:] = 0.25
        g[:, 4, 9] = 0.75
    elif case == "inf_gradient":   # an infinite neighbour turns the channel off around it
        g[0, 4, 9] = np.inf
    elif case == "nan_gradient":   # a NaN gradient leaves the floor
        g[2, 4, 9] = np.nan
    _check(device, b, cnt, var, guides=g, scale=s, vector_width=vw, features=(1, 3))


def test_inverse_bandwidth_from_the_formula():
    """Step 5's b, written out for single pixels: w / max(floor, gradient^2), floor = A / scale^2,
    w = 1 / (feature_k^2 n_f)."""
    g = np.zeros((2, 3, 4))
    g[0] = [[0, 1, 2, 3], [0, 1, 2, 3], [0, 1, 2, 3]]   # gradient 1 per pixel along x
    g[1, 1, 1] = 8.0
    b = inverse_bandwidth(g, [2.0, 0.5], (1, 1), 0.8, 0.5)
    # channel 0: interior G = 1 (x), floor 0.5 / 4 = 0.125; at x = 0: (1 - 0) / 2 -> G = 0.25
    np.testing.assert_allclose(b[0, 1, 1], 1 / (0.64 * 1.0))
    np.testing.assert_allclose(b[0, 1, 0], 1 / (0.64 * 0.25))
    # channel 1: floor 0.5 / 0.25 = 2; at (1, 2) G = (0 - 8)^2 / 4 = 16; far away the floor
    np.testing.assert_allclose(b[1, 1, 2], 1 / (0.64 * 16.0))
    np.testing.assert_allclose(b[1, 0, 3], 1 / (0.64 * 2.0))
    np.testing.assert_allclose(guide_gradient2(g)[1, 1, 1], 0.0)   # a spike's own gradient is 0
    # a feature of 3 channels counts each at a third; scale 0 is off
    b3 = inverse_bandwidth(np.zeros((3, 2, 2)), [1.0, 1.0, 0.0], (3,), 1.0, 1.0)
    np.testing.assert_allclose(b3[:2], 1 / 3)
    assert (b3[2] == 0).all()


def test_guide_scale_invariance_exact(device):
    """Scaling a guide by 2^k and its bandwidth by 2^-k changes nothing, bit for bit (floor,
    gradient and differences all scale by 4^k)."""
    rng = np.random.default_rng(21)
    b, cnt, var = _random(rng, 3, 10, 20)
    g = rng.random((3, 10, 20)).astype(np.float32)
    s = np.array([3.0, 3.0, 3.0], np.float32)
    f = NLMFilter(device)
    st = _stats(b, cnt, var)
    a = f.run(b, st, guides=g, guide_scale=s, guide_features=(3,))
    for lam in (2.0 ** 10, 2.0 ** -10):
        c = f.run(b, st, guides=(g * lam).astype(np.float32), guide_scale=(s / lam).astype(np.float32),
                  guide_features=(3,))
        assert np.array_equal(a, c)


def test_a_noisy_guide_does_not_forbid_averaging(device, monkeypatch):
    """A flat noisy image with a guide that is pure noise, its bandwidth tighter than its
    noise: with the gradient term the guide's own noise widens its bandwidth, so the filter
    removes clearly more noise than the same floor without the gradient term would."""
    from quieten.reference import nlm_filter as ref
    rng = np.random.default_rng(8)
    C, H, W = 3, 40, 48
    clean = np.full((C, H, W), 0.5, np.float32)
    noisy = (clean + rng.normal(0, 0.05, clean.shape)).astype(np.float32)
    var = np.full(clean.shape, 0.05 ** 2 * 5, np.float32)
    st = _stats(noisy, np.full(clean.shape, 5.0), var)
    g = rng.normal(0.5, 0.1, (3, H, W)).astype(np.float32)     # noise, no structure
    s = np.full(3, 1 / (np.sqrt(2) * 0.05), np.float32)
    with_gradient = NLMFilter(device, feature_floor=0.5).run(noisy, st, guides=g, guide_scale=s,
                                                             guide_features=(3,))
    monkeypatch.setattr(ref, "guide_gradient2", lambda a: np.zeros(np.shape(a)))
    floor_only = nlm_filter(noisy, st[0], st[2], guides=g, guide_scale=s, guide_features=(3,),
                            feature_floor=0.5)
    err_grad = float(np.mean((with_gradient - clean) ** 2))
    err_floor = float(np.mean((floor_only - clean) ** 2))
    assert err_grad < 0.7 * err_floor, (err_grad, err_floor)


@pytest.mark.parametrize("shape", [(1, 1, 1), (3, 1, 1), (3, 1, 19), (3, 17, 1), (2, 5, 33),
                                   (1, 16, 16), (4, 3, 17)])
def test_odd_sizes(device, shape):
    rng = np.random.default_rng(11)
    b, cnt, var = _random(rng, *shape)
    for vw in (1, 16):
        _check(device, b, cnt, var, vector_width=vw, firefly=1.0)


@pytest.mark.parametrize("case", ["hdr", "tiny", "zeros", "zero_var", "one_sample", "nonfinite",
                                  "inf_var", "denormal", "huge", "huge_isolated"])
def test_adversarial(any_device, case):
    rng = np.random.default_rng(5)
    C, H, W = 3, 12, 29
    b, cnt, var = _random(rng, C, H, W)
    if case == "hdr":          # log-uniform 1e-3 .. 1e6, noise relative to the value
        b = (10.0 ** rng.uniform(-3, 6, (C, H, W))).astype(np.float32)
        var = (b.astype(np.float64) ** 2 * rng.random((C, H, W)) * 0.3).astype(np.float32)
    elif case == "tiny":
        b = (b * 1e-30).astype(np.float32)
        var = (var.astype(np.float64) * 1e-60).astype(np.float32)   # 0 or denormal in float32
    elif case == "zeros":
        b[:] = 0
        var[:] = 0
        b[:, 4:7, 10:20] = rng.random((C, 3, 10))
    elif case == "zero_var":
        var[:] = 0
        b[:, :, ::3] = 0.5
    elif case == "one_sample":
        cnt[:] = 1
    elif case == "nonfinite":
        b[0, 3, 4] = np.nan
        b[1, 8, 20] = np.inf
        b[2, 0, 0] = -np.inf
        b[:, 11, 28] = np.nan
    elif case == "inf_var":
        var[1, 5, 5] = np.inf
        var[0, 0, 28] = np.float32(3e38)
    elif case == "denormal":
        b = (b * 1e-39).astype(np.float32)
        var[:] = 0
    elif case.startswith("huge"):   # 2^127, 3e38, FLT_MAX (issue 28): weighted sums overflow
        huge = np.array([2.0 ** 127, 3e38, np.finfo(np.float32).max], np.float32)
        if case == "huge":
            b = huge[rng.integers(0, 3, (C, H, W))]
            var = np.full((C, H, W), np.finfo(np.float32).max, np.float32)   # stage 3 saturated
        else:
            b[1, 6, ::3] = huge[np.arange(10) % 3]
    for vw in (1, 16):
        got, want = _check(any_device, b, cnt, var, vector_width=vw, firefly=2.0)
        if case.startswith("huge"):
            assert np.isfinite(got).all()
    if case == "nonfinite":   # a centre that is not finite is left as it is, the rest is finite
        assert np.isnan(got[0, 3, 4]) and got[1, 8, 20] == np.inf and got[2, 0, 0] == -np.inf
        assert np.isfinite(got).sum() == got.size - 3 - 3


def test_reference_matches_its_per_pixel_statement():
    rng = np.random.default_rng(2)
    b, cnt, var = _random(rng, 2, 6, 9)
    b[0, 2, 3] = 40.0                       # a firefly for the guard
    b[1, 4, 4] = np.nan
    g = rng.random((4, 6, 9))
    g[1, 1, 1] = np.nan
    s = np.array([1.0, 2.0, 0.7, 1.5])
    s[3] = 0.0                              # a feature that is off
    g[3, 4, 5] = np.inf                     # an infinite gradient around it
    for kw in (dict(), dict(search=1, patch=2, k=0.8, firefly=2.0, feature_k=0.7),
               dict(search=3, patch=0, feature_floor=0.05, guide_features=(1, 3)),
               dict(search=2, feature_floor=3.0, guide_features=(2, 2))):
        for gd in (None, g):
            a = nlm_filter(b, cnt, var, guides=gd, guide_scale=s, **kw)
            d = nlm_filter_direct(b, cnt, var, guides=gd, guide_scale=s, **kw)
            np.testing.assert_allclose(a, d, rtol=1e-12, atol=1e-15, equal_nan=True)


# ------------------------------------------------------------------------------- properties
def test_constant_image_unchanged(device):
    b = np.full((3, 9, 23), 0.37, np.float32)
    rng = np.random.default_rng(0)
    var = (rng.random(b.shape) * 0.1).astype(np.float32)
    f = NLMFilter(device, firefly=2.0)
    got = f.run(b, _stats(b, np.full(b.shape, 5.0), var))
    # sum w u / sum w of a constant: each of the O products and sums rounds (worst case)
    O = (2 * f.search + 1) ** 2
    np.testing.assert_allclose(got, 0.37, rtol=(O / 2 + 1) * EPS)


def test_output_within_window_range(device):
    rng = np.random.default_rng(4)
    b, cnt, var = _random(rng, 3, 14, 30)
    got = NLMFilter(device, search=2).run(b, _stats(b, cnt, var))
    p = np.pad(b, ((0, 0), (2, 2), (2, 2)), mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(p, (5, 5), axis=(1, 2))
    assert np.all(got >= win.min(axis=(-2, -1)) * (1 - 4 * EPS))
    assert np.all(got <= win.max(axis=(-2, -1)) * (1 + 4 * EPS))


@pytest.mark.parametrize("lam", [2.0 ** 20, 2.0 ** -20])
def test_scale_equivariance_exact(device, lam):
    """u -> lam u, var -> lam^2 var (lam a power of two) scales the output by lam bit for bit:
    the distance's terms are formed on power-of-two-scaled values."""
    rng = np.random.default_rng(9)
    b, cnt, var = _random(rng, 3, 10, 27)
    g = rng.random((3, 10, 27)).astype(np.float32)
    f = NLMFilter(device, firefly=2.0)
    s = np.ones(3, np.float32)
    one = f.run(b, _stats(b, cnt, var), guides=g, guide_scale=s)
    big = f.run(b * np.float32(lam), _stats(b * np.float32(lam), cnt, var * np.float32(lam * lam)),
                guides=g, guide_scale=s)
    assert np.array_equal(big, one * np.float32(lam))


def test_channel_permutation(device):
    rng = np.random.default_rng(8)
    b, cnt, var = _random(rng, 3, 9, 20)
    f = NLMFilter(device)
    a = f.run(b, _stats(b, cnt, var))
    perm = [2, 0, 1]
    p = f.run(b[perm], _stats(b[perm], cnt[perm], var[perm]))
    np.testing.assert_allclose(p, a[perm], rtol=1e-5, atol=1e-7)


def test_search_zero_is_identity_without_guard(device):
    rng = np.random.default_rng(1)
    b, cnt, var = _random(rng, 3, 7, 18)
    got = NLMFilter(device, search=0, firefly=0.0).run(b, _stats(b, cnt, var))
    assert np.array_equal(got, b)


def test_output_depends_only_on_the_halo(device):
    """A pixel's output depends on the rows and columns within halo(search, patch) of it (what
    quieten.shot.ring.band_halo reserves for stage 4): a crop keeps its interior bit for bit."""
    rng = np.random.default_rng(6)
    b, cnt, var = _random(rng, 3, 30, 40)
    g = rng.random((3, 30, 40)).astype(np.float32)
    s = np.ones(3, np.float32)
    for R, F in ((2, 1), (3, 2)):
        f = NLMFilter(device, search=R, patch=F, firefly=2.0)
        full = f.run(b, _stats(b, cnt, var), guides=g, guide_scale=s)
        m = halo(R, F)
        y0, y1, x0, x1 = 5, 24, 3, 37
        crop = f.run(b[:, y0:y1, x0:x1], _stats(b, cnt, var)[:, :, y0:y1, x0:x1],
                     guides=g[:, y0:y1, x0:x1], guide_scale=s)
        inner = (slice(None), slice(m, y1 - y0 - m), slice(m, x1 - x0 - m))
        assert np.array_equal(crop[inner], full[:, y0:y1, x0:x1][inner])


@pytest.mark.parametrize("r", range(0, 9))
def test_window_is_the_disc_of_radius_r_plus_half(r):
    """The taps: offsets within Euclidean distance r + 1/2 of the centre (by hypot, not by the
    integer rule the code uses), symmetric under sign changes and transposition; the square's
    corners are left out from r = 2 on (69 of 81 taps at the default 4)."""
    offs = window_offsets(r)
    want = [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)
            if np.hypot(dy, dx) <= r + 0.5]
    assert offs == want and (0, 0) in offs
    assert set(offs) == {(-dy, dx) for dy, dx in offs} == {(dx, dy) for dy, dx in offs}
    assert len(offs) == {0: 1, 1: 9, 2: 21, 3: 37, 4: 69}.get(r, len(offs))
    if r >= 2:
        assert (r, r) not in offs and (0, r) in offs


def test_kernel_leaves_out_the_corner_taps(device):
    """A tap outside the disc never counts in the kernel either: an image whose only pixels
    with the centre's patch lie at the square's corner offsets (+-2, +-2), the rest far off in
    colour, filters to the centre alone at search 2 (the square window would average them)."""
    b = np.zeros((1, 9, 9), np.float32)
    b[0, 4, 4] = 1.0
    for dy, dx in ((-2, -2), (-2, 2), (2, -2), (2, 2)):
        b[0, 4 + dy, 4 + dx] = 1.02               # within the noise of the centre
    var = np.full(b.shape, 0.04, np.float32)      # the zeros: ~49 noise units away
    st = _stats(b, np.full(b.shape, 5.0, np.float32), var)
    got = NLMFilter(device, search=2, patch=0, firefly=0).run(b, st)
    ref = nlm_filter(b, np.full(b.shape, 5.0), var, search=2, patch=0, firefly=0)
    assert got[0, 4, 4] == pytest.approx(ref[0, 4, 4], abs=1e-6)
    assert got[0, 4, 4] == pytest.approx(1.0, abs=1e-6)
    square = NLMFilter(device, search=3, patch=0, firefly=0).run(b, st)   # (2, 2) in the disc of 3
    assert square[0, 4, 4] > 1.01


def test_identical_patches_get_full_weight():
    """d(p, q) <= 0 for identical patches, so their weight is 1 (a period-2 stripe: the taps two
    columns away see the same patch)."""
    b = np.zeros((1, 7, 12))
    b[:, :, ::2] = 1.0
    var = np.full(b.shape, 0.01)
    _, w = nlm_filter(b, np.full(b.shape, 5.0), var, search=2, patch=1, return_weights=True)
    o = window_offsets(2).index((0, 2))
    assert np.all(w[o][:, :9] == 1.0)           # x + 1 + 2 still inside the image
    assert np.all(w <= 1.0)


def test_reduces_noise_on_flat_noisy_image(device):
    """Pure noise of the stated variance around a constant: the output's variance is several
    times smaller (a filter that only kept the centre would pass this at 1x)."""
    rng = np.random.default_rng(12)
    v = 0.01
    b = (0.5 + rng.normal(0, np.sqrt(v / 4), (3, 48, 64))).astype(np.float32)   # mean of 5
    st = _stats(b, np.full(b.shape, 5.0), np.full(b.shape, v, np.float32))
    got = NLMFilter(device, search=3, k=1.0).run(b, st)
    assert got.var() < b.var() / 4


def test_firefly_guard_cuts_an_isolated_value(device):
    b = np.full((3, 9, 9), 0.2, np.float32)
    b[:, 4, 4] = 50.0
    var = np.full(b.shape, 1e-4, np.float32)
    var[:, 4, 4] = 100.0
    st = _stats(b, np.full(b.shape, 5.0), var)
    u, _ = prepare(st[1], st[0], st[2], 2.0)
    assert np.allclose(u[:, 4, 4], 0.2 + 2.0 * np.sqrt(1e-4 / 4))
    off = NLMFilter(device, firefly=0.0).run(b, st)
    on = NLMFilter(device, firefly=2.0).run(b, st)
    assert on[:, 4, 4].max() < 1.0 < off[:, 4, 4].min()


@pytest.mark.parametrize("vw", [1, 16])
def test_launch_strips_give_the_same_bits(device, vw):
    # the offset loop in strips of rows (CPU devices): every strip height, down to strips
    # thinner than the patch's reach and a last one shorter than the rest, gives the whole
    # frame's bits,
    # with guides (one non-finite: the exact rule's rerun) and light AOVs
    rng = np.random.default_rng(17)
    H, W = 23, 29
    b, cnt, var = _random(rng, 5, H, W)
    cnt[3:] = cnt[:2]
    st = _stats(b, cnt, var)
    g = rng.random((6, H, W)).astype(np.float32)
    g[4, 11, 7] = np.nan
    scale = np.array([1.0, 2.0, 0.5, 3.0, 1.0, 1.5], np.float32)
    runs = {}
    # 1 lane: the driver picks the groups per grid, so each strip height is a build of its own;
    # there the whole frame, the thinnest strips and one height past the patch's reach with a
    # shorter last strip (16 lanes, one build for every height, take all of them)
    heights = (None, H, 1, 2, 3, 5, 8, 22) if vw > 1 else (None, H, 1, 8)
    for rows in heights:
        f = NLMFilter(device, search=3, patch=2, vector_width=vw, strip_rows=rows)
        runs[rows] = (f.run(b, st, guides=g, guide_scale=scale, guide_features=(3, 3),
                            aov_map=(0, 1)),
                      f.run(b[:3], st[:, :3]))
    for rows, (with_guides, colour) in runs.items():
        assert np.array_equal(with_guides.view(np.uint32), runs[H][0].view(np.uint32)), rows
        assert np.array_equal(colour.view(np.uint32), runs[H][1].view(np.uint32)), rows
    assert row_strips(device, H, 5) == [(0, 5), (5, 10), (10, 15), (15, 20), (20, 23)]
    assert row_strips(device, 300) == [(0, 128), (128, 256), (256, 300)]


@pytest.mark.parametrize("vw", [1, 4, 8, 16])
@pytest.mark.parametrize("H, W", [(37, 300), (9, 151), (1, 1), (2, 17)])
def test_tiles_give_the_passes_bits(device, vw, H, W):
    # nlm_tile (one pass over the window per tile, CPU devices) against the three passes: the
    # same bits, at every width, patch and search radius (the largest ring: patch 4, search 8),
    # on frames wide enough for vectors whose taps all lie on the row, with a last work-item
    # partly past the row, and on 1 x 1; with guides (one not finite: the exact rule's rerun),
    # light AOVs, without noise in a region, and at the extremes below
    rng = np.random.default_rng(H * W + vw)
    b, cnt, var = _random(rng, 5, H, W)
    cnt[3:] = cnt[:2]
    var[:, : H // 2, : W // 3] = 0.0
    # the extremes: HDR values to 1e6 and 1e-30 (the distances' power-of-two scaling), a NaN
    # and an infinite pixel and variance, a zero patch
    b[:, H // 2:, W // 2:] *= 1e6
    b[:, : H // 2, W // 2:] *= 1e-30
    var[:, H // 2:, W // 2:] *= 1e12
    b[0, H // 3, W // 4] = np.nan
    b[1, H // 2, W - 1] = np.inf
    var[2, H - 1, W // 5] = np.nan
    var[0, 0, W - 1] = np.inf
    b[2, : min(H, 3), : min(W, 3)] = 0.0
    st = _stats(b, cnt, var)
    g = rng.random((6, H, W)).astype(np.float32)
    g[4, H // 2, W // 2] = np.nan
    scale = np.array([1.0, 2.0, 0.5, 3.0, 1.0, 1.5], np.float32)
    # colour alone (NG = 0: no feature code) at the default patch only: the patch radius's code
    # (ring, row sums) is the guided run's, and each further patch is two builds (the cost).
    # 4 and 8 lanes: the default and the largest ring only; every patch's shuffles at 8 lanes
    # are checked against the reference by test_every_patch_radius_matches_the_reference
    rings = ((2, 4), (0, 2), (1, 1), (3, 3), (4, 8), (2, 0)) if vw in (1, 16) else \
        ((2, 4), (4, 8), (2, 0))
    for patch, search in rings:
        runs = []
        for tiles in (False, True):
            f = NLMFilter(device, search=search, patch=patch, vector_width=vw, tiles=tiles)
            assert f.tiles is tiles
            outs = [f.run(b, st, guides=g, guide_scale=scale, guide_features=(3, 3),
                          aov_map=(0, 1))]
            if patch == 2:
                outs.append(f.run(b[:3], st[:, :3]))
            runs.append(outs)
        for passes, tiled in zip(*runs):
            assert np.array_equal(passes.view(np.uint32), tiled.view(np.uint32)), (patch, search)


def test_tiles_by_device():
    # CPU devices tile unless strips are asked for; GPU-type devices run the passes, and so do
    # devices that bound a work-item's loops (llvmpipe: a tile runs ~10^5 iterations)
    class Dev:
        def __init__(self, group, loop_limit=None):
            self.shape = type("Shape", (), {"group": group})()
            self.loop_limit = loop_limit
    assert NLMFilter(Dev(None)).tiles and not NLMFilter(Dev((32, 8))).tiles
    assert not NLMFilter(Dev(None, loop_limit=65535)).tiles
    assert not NLMFilter(Dev(None), strip_rows=16).tiles
    assert NLMFilter(Dev((32, 8)), tiles=True).tiles
    with pytest.raises(ValueError, match="strip_rows"):
        NLMFilter(Dev(None), strip_rows=16, tiles=True)
    with pytest.raises(ValueError, match="tiles"):
        NLMFilter(Dev(None), tiles=1)


def test_launch_strips_need_a_cpu_device():
    # a GPU-type device pads its grids to whole groups of rows: one strip, the frame
    class GPU:
        shape = type("Shape", (), {"group": (32, 8)})()
    assert row_strips(GPU(), 40) == [(0, 40)]
    with pytest.raises(ValueError, match="CPU device"):
        row_strips(GPU(), 40, 8)


def test_bad_parameters():
    with pytest.raises(ValueError):
        NLMFilter(None, search=-1)
    with pytest.raises(ValueError):
        NLMFilter(None, patch=9)
    with pytest.raises(ValueError):
        NLMFilter(None, k=0.0)
    with pytest.raises(ValueError):
        NLMFilter(None, firefly=float("nan"))
    for rows in (0, -3, 2.5, "64", True):
        with pytest.raises(ValueError, match="strip_rows"):
            NLMFilter(None, strip_rows=rows)


# ------------------------------------------------------------------------------- wiring
@pytest.fixture(scope="module")
def tiny_shot(tmp_path_factory):
    from quieten import synthetic
    d = tmp_path_factory.mktemp("nlm_wiring")
    shot = synthetic.make_shot(24, 16, 5, camera="pan", spp=8, seed=2)
    return shot, shot.write(d, "t.####.exr", layout="simple", reference=False, truth=False)["noisy"]


def _run(tiny_shot, tmp_path, device, name, **kw):
    from quieten import exr
    from quieten.frames import FramePattern
    from quieten.shot.run import denoise
    from quieten.settings import Settings
    out = tmp_path / name / "o.####.exr"
    res = denoise(Settings(input=str(tiny_shot[1]), output=str(out), ident="Pref",
                           motion="motion", frames="3", **kw), device=device)
    path = FramePattern(str(out)).path(3)
    rec = exr.recorded_attribute(path)["settings"]
    return exr.read_exr(path).get_pass("")[:3], res, rec


def test_default_stage4_is_nlm_and_goddard_is_a_mode(tiny_shot, tmp_path, device):
    nlm, res, rec = _run(tiny_shot, tmp_path, device, "nlm")
    assert res.launches["spatial_filter"] == 1
    god, _, rec_g = _run(tiny_shot, tmp_path, device, "god", spatial_filter="goddard")
    off, _, _ = _run(tiny_shot, tmp_path, device, "off", spatial=False)
    assert not np.array_equal(nlm, god) and not np.array_equal(nlm, off)
    # the header's settings record names the filter and its knobs
    assert rec["spatial_filter"] == "auto" and rec["search"] == 4 and rec["nlm_k"] == 1.0
    assert rec_g["spatial_filter"] == "goddard"
    named, _, _ = _run(tiny_shot, tmp_path, device, "named", spatial_filter="nlm")
    assert np.array_equal(named, nlm)   # auto without a finisher = nlm


def test_auto_stage4_is_off_before_the_oidn_finisher(tiny_shot, tmp_path, device):
    from quieten import oidn
    if not oidn.available():
        pytest.skip("pyoidn is not installed (pip install quieten[oidn])")
    auto, res, _ = _run(tiny_shot, tmp_path, device, "auto", finish="oidn")
    assert res.launches["spatial_filter"] == 0
    off, _, _ = _run(tiny_shot, tmp_path, device, "off", finish="oidn", spatial=False)
    assert np.array_equal(auto, off)
    both, res_b, _ = _run(tiny_shot, tmp_path, device, "both", finish="oidn", spatial_filter="nlm")
    assert res_b.launches["spatial_filter"] == 1 and not np.array_equal(both, auto)


def test_goddard_rules_always_run_the_papers_filter(tiny_shot, tmp_path, device):
    a, _, _ = _run(tiny_shot, tmp_path, device, "ga", rules="goddard")
    b, _, _ = _run(tiny_shot, tmp_path, device, "gb", rules="goddard", spatial_filter="goddard")
    assert np.array_equal(a, b)


def test_pass_argument_table_is_the_kernels_parameter_list():
    # PASS_ARGS (quieten.stages.nlm_filter) is the one statement of the per-strip kernels'
    # argument order, dy's position included: it must read as the kernel file declares them
    import re
    from quieten.device import load_source
    from quieten.stages.nlm_filter import DY_ARG, PASS_ARGS
    src = load_source("nlm_filter.cl")
    for name, args in PASS_ARGS.items():
        params = re.search(rf"__kernel void {name}\(([^)]*)\)", src).group(1)
        names = tuple(re.findall(r"(\w+)\s*(?:,|$)", params.strip()))
        assert names == args, name
        assert args[DY_ARG[name]] == "dy"


def test_search_range_and_window_are_stated_once():
    from quieten.method import in_search_window
    from quieten.reference.nlm_filter import window_offsets
    from quieten.settings import knob_of
    from quieten.stages import nlm_filter as nf
    assert nf.MAX_SEARCH == knob_of("search").high
    assert len(window_offsets(4)) == 69 and all(in_search_window(dy, dx, 4)
                                                for dy, dx in window_offsets(4))
    assert not in_search_window(4, 3, 4) and in_search_window(4, 2, 4)
