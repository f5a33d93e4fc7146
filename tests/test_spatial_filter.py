"""Stage 4 kernel vs its float64 reference on the same float32 inputs (samples, mask, and the
stage 3 stats / blend made by the float64 reference and rounded to float32, so both sides see
identical statistics).

Bound per pixel (eps = 2^-23):
    |F_kernel - F_ref| <= spread * eps * (32 (|m| + 30) + 4 S K^2) + 4 eps |F| + FLT_MIN
  * spread = max |tap - mu_i| over the window (the weighted mean of offsets cannot move further);
  * each exponent e = -t^2 / (G c L) is ~10 float32 operations, relative error <= ~16 eps, so a
    weight's relative error is <= 16 eps |e|; taps that matter have e >= m - 30 (the rest weigh
    < e^-30 relative), i.e. |e| <= |m| + 30 with m the largest exponent of the pixel: the
    condition factor of the float32 weights, which the reference reports;
  * 4 S K^2 eps covers the running sums over (K^2 - 1) S taps.
"""
import numpy as np
import pytest

from quieten.reference.spatial_filter import spatial_filter
from quieten.reference.temporal_blend import temporal_blend
from quieten.stages.spatial_filter import SpatialFilter
from quieten.stages.temporal_blend import TemporalBlend

EPS = float(np.finfo(np.float32).eps)


def _window(a, K, reduce):
    """Per-pixel max/min over the K x K window with clamped edges (scipy is not a dependency)."""
    R = (K - 1) // 2
    p = np.pad(a, ((0, 0), (R, R), (R, R)), mode="edge")
    return reduce(np.lib.stride_tricks.sliding_window_view(p, (K, K), axis=(1, 2)), axis=(-2, -1))
TINY = float(np.finfo(np.float32).tiny)


def _inputs(x, valid, rules):
    b, st = temporal_blend(x.astype(np.float64), valid, rules=rules)
    return b.astype(np.float32), type(st)(*(f.astype(np.float32) for f in st))


def _assert_within_bound(got, want, m, st, mu, S, K):
    """The module doc's bound; m: the reference's largest exponent per pixel."""
    hi = _window(st.max.astype(np.float64), K, np.max)
    lo = _window(st.min.astype(np.float64), K, np.min)
    spread = np.maximum(np.abs(hi - mu), np.abs(mu - lo))
    mm = np.where(np.isfinite(m), np.abs(m), 0.0)
    bound = spread * EPS * (32 * (mm + 30) + 4 * S * K * K) + 4 * EPS * np.abs(want) + TINY
    assert np.all(np.isfinite(got))
    err = np.abs(got - want)
    bad = err > bound
    assert not bad.any(), (f"{bad.sum()} over bound; worst err {err[bad].max()} "
                           f"bound {bound[bad][err[bad].argmax()]} at {np.argwhere(bad)[0]}")


def _check(device, x, valid, **kw):
    x = np.asarray(x, np.float32)
    valid = np.asarray(valid, np.uint8)
    S = x.shape[0]
    K = kw.get("K", 7)
    rules = kw.get("rules", "normal")
    blend, st = _inputs(x, valid, rules)
    got = SpatialFilter(device, **kw).run(x, valid, st, blend)
    kw.pop("vector_width", None)                      # a kernel option, not a rule
    want, m = spatial_filter(x, valid, st, blend, return_max_exponent=True, **kw)
    _assert_within_bound(got, want, m, st, blend if kw.get("mu") == "blend" else st.mean, S, K)
    return got, want, st


def _noisy(rng, shape, zeros=0.0):
    S, C, H, W = shape
    clean = rng.uniform(0.05, 1.0, (1, C, H, W))
    clean[:, :, :, : W // 2] *= 3.0                               # an edge
    x = clean * rng.gamma(2.0, 0.5, shape)
    if zeros:
        x[rng.random(shape) < zeros] = 0.0
    return x.astype(np.float32)


@pytest.mark.parametrize("shape,K", [((5, 3, 12, 13), 7), ((5, 1, 1, 1), 7), ((3, 2, 1, 9), 3),
                                     ((5, 1, 10, 1), 5), ((4, 1, 7, 5), 7)])
@pytest.mark.parametrize("kw", [dict(), dict(blur_mode="gentle"), dict(mu="blend", edge="clamp"),
                                dict(alpha=0.0, beta=1.0), dict(alpha=1.0), dict(texture=3.0),
                                dict(texture=0.5, blur_mode="gentle", vector_width=1)])
def test_normal_mode_random(device, shape, K, kw):
    rng = np.random.default_rng(shape[2] * 31 + shape[3])
    x = _noisy(rng, shape)
    valid = (rng.random((shape[0],) + shape[2:]) < 0.8).astype(np.uint8)
    valid[(shape[0] - 1) // 2] = 1
    _check(device, x, valid, K=K, **kw)


@pytest.mark.parametrize("shape,K", [((5, 3, 11, 12), 7), ((5, 1, 1, 6), 3), ((10, 1, 6, 5), 5)])
def test_reference_mode_random(device, shape, K):
    rng = np.random.default_rng(7 + K)
    x = _noisy(rng, shape, zeros=0.25)                # zero samples: the reference's "missing"
    x[:, :, :2, :2] = 0.0                             # all-zero background pixels
    valid = np.ones((shape[0],) + shape[2:], np.uint8)
    _check(device, x, valid, K=K, rules="goddard")


def test_reference_mode_matches_8bit_quantised_data(device):
    """Synthetic stand-in for the Goddard inputs: 8-bit gamma-2.2 values, many repeated."""
    rng = np.random.default_rng(11)
    x = _noisy(rng, (5, 3, 16, 16), zeros=0.05)
    x = ((np.round(255 * np.clip(x, 0, 1) ** (1 / 2.2)) / 255) ** 2.2).astype(np.float32)
    _check(device, x, np.ones((5, 16, 16), np.uint8), rules="goddard")


def test_hdr_range_nan_inf_half(device):
    rng = np.random.default_rng(13)
    S, H, W = 5, 9, 10
    x = (10.0 ** rng.uniform(-30, 6, (1, 1, H, W)) * rng.gamma(3, 1 / 3, (S, 1, H, W)))
    half = (rng.gamma(2, 0.5, (S, 1, H, W)) * 100).astype(np.float16).astype(np.float32)
    x = np.concatenate([x.astype(np.float32), half], axis=1)
    x[1, 0, 2, 3] = np.nan
    x[3, 1, 4, 4] = np.inf
    x[0, 1, 5, 5] = -np.inf
    valid = np.ones((S, H, W), np.uint8)
    for kw in (dict(), dict(blur_mode="gentle"), dict(mu="blend"), dict(rules="goddard"),
               dict(texture=3.0), dict(texture=3.0, vector_width=1), dict(texture=1e-30)):
        _check(device, x, valid, **kw)


@pytest.mark.parametrize("texture", [0.0, 3.0])
def test_degenerate_images(device, texture):
    S, H, W = 5, 6, 7
    one = np.ones((S, H, W), np.uint8)
    zero = np.zeros((S, 2, H, W), np.float32)
    for mode in ("normal", "goddard"):
        got, _, _ = _check(device, zero, one, rules=mode,
                           **({"texture": texture} if mode == "normal" else {}))
        assert np.all(got == 0)                      # all-zero image stays 0
    const = np.full((S, 1, H, W), 0.25, np.float32)
    got, _, _ = _check(device, const, one, texture=texture)
    assert np.all(got == 0.25)                       # zero variance: output mu
    rng = np.random.default_rng(2)
    x = _noisy(rng, (S, 1, H, W))
    single = np.zeros((S, H, W), np.uint8)
    single[2] = 1                                    # one valid sample: variance 0 everywhere
    got, _, st = _check(device, x, single, texture=texture)
    assert np.array_equal(got, st.mean)


def test_gentle_mode_is_scale_invariant(device):
    """Gentle weights depend on (mu_j - mu_i) / sigma_j only: 1e-20 and 1e6 scalings agree."""
    rng = np.random.default_rng(4)
    x = _noisy(rng, (5, 1, 8, 8)).astype(np.float64)
    one = np.ones((5, 8, 8), np.uint8)
    outs = []
    for scale in (1e-20, 1.0, 1e6):
        got, _, _ = _check(device, (x * scale).astype(np.float32), one, blur_mode="gentle")
        outs.append(got / scale)
    # rtol 1e-3: each scaling rounds the inputs to float32 differently (6e-8 relative), and the
    # weights amplify input changes by their exponents (|m| up to ~1e2 here).
    assert np.allclose(outs[0], outs[1], rtol=1e-3) and np.allclose(outs[2], outs[1], rtol=1e-3)


def test_filter_reduces_noise(device):
    rng = np.random.default_rng(8)
    S, C, H, W = 5, 1, 24, 24
    clean = np.full((1, C, H, W), 0.5)
    x = (clean * rng.gamma(4.0, 0.25, (S, C, H, W))).astype(np.float32)
    one = np.ones((S, H, W), np.uint8)
    blend, st = _inputs(x, one, "normal")
    got = SpatialFilter(device).run(x, one, st, blend)
    inner = (slice(None), slice(3, -3), slice(3, -3))
    assert np.mean((got - 0.5)[inner] ** 2) < 0.5 * np.mean((st.mean - 0.5)[inner] ** 2)


# ------------------------------------------------------------------ feature-guided stage 4
# Same bound as _check: the guide distance D adds <= (NG + 3) eps |D| to an exponent's error,
# inside the 32 eps |e| of the bound for NG <= 16 (D <= |e|, both are parts of the exponent).
def _check_guided(device, x, valid, g, scale, **kw):
    x = np.asarray(x, np.float32)
    valid = np.asarray(valid, np.uint8)
    g = np.asarray(g, np.float32)
    scale = np.asarray(scale, np.float32)
    S, K = x.shape[0], kw.get("K", 7)
    blend, st = _inputs(x, valid, "normal")
    got = SpatialFilter(device, **kw).run(x, valid, st, blend, guides=g, guide_scale=scale)
    kw.pop("vector_width", None)
    want, m = spatial_filter(x, valid, st, blend, guides=g, guide_scale=scale,
                             return_max_exponent=True, **kw)
    _assert_within_bound(got, want, m, st, blend if kw.get("mu") == "blend" else st.mean, S, K)
    return got, want, st, blend


def _guides(rng, H, W, NG=4):
    g = rng.uniform(0, 1, (NG, H, W))
    g[:, :, W // 3:] += 1.0                                      # a guide edge
    return g.astype(np.float32)


@pytest.mark.parametrize("shape,K", [((5, 3, 12, 13), 7), ((5, 1, 1, 1), 7), ((3, 2, 1, 9), 3),
                                     ((4, 1, 7, 5), 5)])
@pytest.mark.parametrize("kw", [dict(), dict(blur_mode="gentle"), dict(mu="blend", edge="clamp"),
                                dict(texture=3.0)])
def test_guided_random(device, shape, K, kw):
    rng = np.random.default_rng(shape[2] * 17 + shape[3])
    x = _noisy(rng, shape)
    valid = (rng.random((shape[0],) + shape[2:]) < 0.8).astype(np.uint8)
    valid[(shape[0] - 1) // 2] = 1
    g = _guides(rng, *shape[2:])
    _check_guided(device, x, valid, g, [3.0, 3.0, 0.5, 10.0], K=K, **kw)


def test_guided_adversarial(device):
    rng = np.random.default_rng(21)
    S, H, W = 5, 9, 11
    x = (10.0 ** rng.uniform(-20, 5, (1, 2, H, W)) * rng.gamma(3, 1 / 3, (S, 2, H, W)))
    x = x.astype(np.float32)
    x[1, 0, 2, 3] = np.nan
    one = np.ones((S, H, W), np.uint8)
    g = _guides(rng, H, W, 5) * np.float32(1e3)
    g[0, 4, 4] = np.nan                                           # unknown guide values
    g[1, 3, :] = np.inf
    g[2, :, 6] = -np.inf
    g[3, 0, 0] = 3e38                                             # differences that overflow
    g[4] = 0.0                                                    # a constant guide
    for scale in ([1.0, 0.01, 100.0, 1e19, 5.0], [0.0] * 5, [1e-30] * 5):
        _check_guided(device, x, one, g, scale)
        _check_guided(device, x, one, g, scale, texture=3.0)
    zero = np.zeros((S, 1, H, W), np.float32)
    got, _, _, _ = _check_guided(device, zero, one, g, [1.0] * 5)
    assert np.all(got == 0)


def test_constant_guides_are_bit_exact_unguided(device):
    """A guide that never differs multiplies every weight by exp(-0) = 1: the exact old output."""
    rng = np.random.default_rng(5)
    x = _noisy(rng, (5, 3, 10, 12))
    valid = (rng.random((5, 10, 12)) < 0.8).astype(np.uint8)
    valid[2] = 1
    blend, st = _inputs(x, valid, "normal")
    for kw in (dict(), dict(blur_mode="gentle"), dict(mu="blend")):
        plain = SpatialFilter(device, **kw).run(x, valid, st, blend)
        g = np.full((3, 10, 12), 0.7, np.float32)
        guided = SpatialFilter(device, **kw).run(x, valid, st, blend, guides=g,
                                                 guide_scale=[5.0, 5.0, 5.0])
        zero_scale = SpatialFilter(device, **kw).run(x, valid, st, blend, guides=_guides(
            rng, 10, 12, 2), guide_scale=[0.0, 0.0])
        assert np.array_equal(plain.view(np.uint32), guided.view(np.uint32))
        assert np.array_equal(plain.view(np.uint32), zero_scale.view(np.uint32))
        ref_plain = spatial_filter(x, valid, st, blend, **kw)
        ref_const = spatial_filter(x, valid, st, blend, guides=g, guide_scale=[5.0] * 3, **kw)
        assert np.array_equal(ref_plain, ref_const)


def test_guides_keep_an_albedo_edge(device):
    """Noise-free guide edge, same noise level on both sides: the guided filter keeps the edge
    (the unguided one blurs across it where the means look alike to the noise)."""
    rng = np.random.default_rng(9)
    S, H, W = 5, 16, 16
    clean = np.full((1, 1, H, W), 0.4)
    clean[..., W // 2:] = 0.6
    x = (clean * rng.gamma(4.0, 0.25, (S, 1, H, W))).astype(np.float32)
    one = np.ones((S, H, W), np.uint8)
    g = np.broadcast_to(clean[0], (1, H, W)).astype(np.float32)
    blend, st = _inputs(x, one, "normal")
    plain = SpatialFilter(device).run(x, one, st, blend)
    guided = SpatialFilter(device).run(x, one, st, blend, guides=g, guide_scale=[50.0])
    near = (slice(None), slice(3, -3), slice(W // 2 - 2, W // 2 + 2))
    err = lambda a: np.mean((a - clean[0])[near] ** 2)
    assert err(guided) < 0.7 * err(plain)


def test_reference_mode_refuses_guides(device):
    x = np.ones((5, 1, 3, 3), np.float32)
    one = np.ones((5, 3, 3), np.uint8)
    blend, st = _inputs(x, one, "goddard")
    with pytest.raises(ValueError):
        SpatialFilter(device, rules="goddard").run(x, one, st, blend,
                                                          guides=np.ones((1, 3, 3), np.float32),
                                                          guide_scale=[1.0])
    with pytest.raises(ValueError):
        spatial_filter(x, one, st, blend, rules="goddard",
                       guides=np.ones((1, 3, 3)), guide_scale=[1.0])


# ------------------------------------------------------------------ the vectorised kernel
# Normal mode runs the kernel body built for VW pixels per work-item (16 by default);
# vector_width=1 builds the same body as a scalar kernel. Both are held to the same float64
# bound as above; the tail of a row (W % VW)
# and 1-pixel images go through the masked last work-item.
@pytest.mark.parametrize("W", [1, 7, 9, 17])
@pytest.mark.parametrize("vw", [1, 4, 8, 16])
@pytest.mark.parametrize("kw", [dict(), dict(blur_mode="gentle"), dict(mu="blend", edge="clamp"),
                                dict(texture=3.0)])
def test_vector_widths_odd_widths(device, W, vw, kw):
    rng = np.random.default_rng(100 + W)
    H = 1 if W == 1 else 6
    shape = (5, 2, H, W)
    x = _noisy(rng, shape)
    valid = (rng.random((5, H, W)) < 0.8).astype(np.uint8)
    valid[2] = 1
    _check(device, x, valid, K=5, vector_width=vw, **kw)
    _check_guided(device, x, valid, _guides(rng, H, W, 3), [3.0, 0.5, 10.0], K=5,
                  vector_width=vw, **kw)


def test_vector_adversarial(device):
    """HDR range, NaN/Inf samples and guides, invalid samples, zero-variance pixels, W = 19."""
    rng = np.random.default_rng(31)
    S, H, W = 5, 7, 19
    x = (10.0 ** rng.uniform(-25, 6, (1, 2, H, W)) * rng.gamma(3, 1 / 3, (S, 2, H, W)))
    x = x.astype(np.float32)
    x[1, 0, 2, 3] = np.nan
    x[3, 1, 4, 17] = np.inf
    x[0, 1, 5, 0] = -np.inf
    x[:, 0, 3, 8:12] = 0.5                                        # zero variance
    valid = (rng.random((S, H, W)) < 0.7).astype(np.uint8)
    valid[2] = 1
    valid[:, 6, 18] = 0                                           # a pixel with no samples
    g = _guides(rng, H, W, 3) * np.float32(1e3)
    g[0, 4, 4] = np.nan
    g[1, 3, :] = np.inf
    g[2, 0, 0] = 3e38
    for vw in (1, 8, 16):
        for kw in (dict(), dict(blur_mode="gentle"), dict(mu="blend"), dict(edge="clamp"),
                   dict(texture=3.0)):
            _check(device, x, valid, vector_width=vw, **kw)
            _check_guided(device, x, valid, g, [1.0, 1e19, 5.0], vector_width=vw, **kw)


def test_vector_matches_scalar_and_is_deterministic(device):
    rng = np.random.default_rng(12)
    S, C, H, W = 5, 3, 11, 37
    x = _noisy(rng, (S, C, H, W))
    valid = (rng.random((S, H, W)) < 0.8).astype(np.uint8)
    valid[2] = 1
    blend, st = _inputs(x, valid, "normal")
    g = _guides(rng, H, W, 2)
    for kw in (dict(), dict(blur_mode="gentle"), dict(mu="blend", edge="clamp")):
        for gk in (dict(), dict(guides=g, guide_scale=[3.0, 0.5])):
            scalar = SpatialFilter(device, vector_width=1, **kw).run(x, valid, st, blend, **gk)
            for vw in (8, 16):
                f = SpatialFilter(device, vector_width=vw, **kw)
                a = f.run(x, valid, st, blend, **gk)
                b = f.run(x, valid, st, blend, **gk)
                assert np.array_equal(a.view(np.uint32), b.view(np.uint32))   # run to run
                # the two kernels differ only by rounding (vector vs scalar exp, sqrt, divide)
                assert np.allclose(a, scalar, rtol=64 * EPS, atol=TINY)


def test_vector_does_not_depend_on_band_position(device):
    """The pipeline filters bands of rows: moving the image down (only the y-origin changes)
    gives bit-identical rows wherever the window sees the same data."""
    rng = np.random.default_rng(14)
    S, C, H, W, P = 5, 2, 9, 21, 5
    x = _noisy(rng, (S, C, H, W))
    valid = (rng.random((S, H, W)) < 0.8).astype(np.uint8)
    valid[2] = 1
    blend, st = _inputs(x, valid, "normal")
    g = _guides(rng, H, W, 2)
    f = SpatialFilter(device, K=5)
    pad = lambda a, ax: np.concatenate([np.take(a, np.arange(P) % a.shape[ax], axis=ax), a], ax)
    st2 = type(st)(*(pad(p, 1) for p in st))
    for gk, gk2 in ((dict(), dict()),
                    (dict(guides=g, guide_scale=[3.0, 0.5]),
                     dict(guides=pad(g, 1), guide_scale=[3.0, 0.5]))):
        a = f.run(x, valid, st, blend, **gk)
        b = f.run(pad(x, 2), pad(valid, 1), st2, pad(blend, 1), **gk2)
        assert np.array_equal(a[:, 2:].view(np.uint32), b[:, P + 2:].view(np.uint32))


def test_vector_width_is_checked_and_reference_mode_stays_scalar(device):
    with pytest.raises(ValueError):
        SpatialFilter(device, vector_width=3)
    assert SpatialFilter(device, rules="goddard").vector_width == 1
    assert SpatialFilter(device).vector_width == 16


# ------------------------------------------------------------------ the texture term
def test_texture_term_keeps_fine_texture(device):
    """A fine checker texture (1-pixel texels, contrast 4x the per-sample noise, equal ranges on
    both texel kinds) under the aggressive filter: the range term alone sees no difference and
    blurs the checker; with the texture term (kappa 3) the texels keep their means, and flat
    noise is still smoothed."""
    rng = np.random.default_rng(41)
    S, H, W = 5, 20, 20
    yy, xx = np.mgrid[0:H, 0:W]
    clean = np.where((yy + xx) % 2 == 0, 0.5, 0.6)[None, None]
    x = (clean + 0.025 * rng.standard_normal((S, 1, H, W))).astype(np.float32)
    one = np.ones((S, H, W), np.uint8)
    inner = (slice(None), slice(3, -3), slice(3, -3))
    off, _, st = _check(device, x, one)
    on, _, _ = _check(device, x, one, texture=3.0)
    err = lambda a: float(np.mean((a - clean[0])[inner] ** 2))
    assert err(off) > 4 * err(st.mean)          # the paper's aggressive filter blurs the texture
    assert err(on) < err(st.mean)               # the texture term keeps it and still denoises
    flat = (0.5 + 0.025 * rng.standard_normal((S, 1, H, W))).astype(np.float32)
    got, _, stf = _check(device, flat, one, texture=3.0)
    assert np.mean((got - 0.5)[inner] ** 2) < 0.5 * np.mean((stf.mean - 0.5)[inner] ** 2)


def test_texture_term_is_checked(device):
    with pytest.raises(ValueError):
        SpatialFilter(device, texture=-1.0)
    with pytest.raises(ValueError):
        SpatialFilter(device, rules="goddard", texture=3.0)
    rng = np.random.default_rng(3)
    x = _noisy(rng, (5, 1, 4, 4)).astype(np.float64)
    b, st = temporal_blend(x, np.ones((5, 4, 4), np.uint8), rules="goddard")
    with pytest.raises(ValueError):
        spatial_filter(x, np.ones((5, 4, 4), np.uint8), st, b, rules="goddard",
                       texture=3.0)
    with pytest.raises(ValueError):
        spatial_filter(x, np.ones((5, 4, 4), np.uint8), st, b, texture=float("nan"))


def test_values_up_to_flt_max_stay_finite(any_device):
    """2^127, 3e38 and FLT_MAX samples (issue 28) fed through the device's own stage 3 (var
    saturated at FLT_MAX): every output finite. Where the weighted deviations summed past
    FLT_MAX the filter leaves the pixel at its mean (its non-finite guard); outputs lie within
    the samples' range."""
    rng = np.random.default_rng(41)
    S, C, H, W = 5, 2, 9, 20
    huge = np.array([2.0 ** 127, 3e38, np.finfo(np.float32).max], np.float32)
    x = huge[rng.integers(0, 3, (S, C, H, W))]
    x[:, 1, ::2] = rng.gamma(2, 0.5, (S, (H + 1) // 2, W))
    valid = np.ones((S, H, W), np.uint8)
    blend, stats = TemporalBlend(any_device).run(x, valid)
    for kw in (dict(), dict(texture=3.0), dict(rules="goddard")):
        out = SpatialFilter(any_device, K=5, **kw).run(x, valid, stats, blend)
        assert np.isfinite(out).all(), kw
        assert np.all((out >= x.min() * (1 - 1e-6)) & (out <= x.max())), kw
