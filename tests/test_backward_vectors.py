"""Stage 1 (backward vectors): kernel vs float64 reference, analytic cases, determinism.

Bounds used below:
- valid masks must be equal: both sides place each point at the same float32 position q + F, so
  they agree on which points fall within R (a tie at exactly d = R would be a measure-zero event).
- vectors: |device - reference| <= 4e-6 * (1 + max|F|): the device sums weights and products in
  float32 over at most a few dozen points, each step rounding by <= 2^-24 of the running sum, so
  the mean is off by a few 1e-7 relative to the largest carried |F|; 4e-6 leaves 10x margin.
"""
import numpy as np
import pytest

from quieten.reference.backward_vectors import backward_vectors as reference
from quieten.stages.backward_vectors import BackwardVectors


def _check(device, F, ip=None, ic=None, tol_scale=4e-6, **opts):
    st = BackwardVectors(device, opts)
    b, v = st.run(F, ip, ic)
    rb, rv = reference(F, ip, ic, **st.reference_kwargs())
    np.testing.assert_array_equal(v, rv)
    fin = np.isfinite(F).all(axis=0) & (np.abs(F) <= st.options.max_motion).all(axis=0)
    scale = 1.0 + (np.abs(F[:, fin]).max() if fin.any() else 0.0)
    err = np.abs(b - rb)
    assert err.max(initial=0.0) <= tol_scale * scale, (err.max(), scale)
    assert np.all(b[:, v == 0] == 0)  # holes carry a defined 0, never garbage
    return b, v


def test_analytic_translation_exact_interior(device):
    # every point carries the same -F, so the weighted mean is -F up to float32 division rounding
    H, W = 20, 24
    F = np.empty((2, H, W), np.float32)
    F[0], F[1] = 2.25, -1.5
    b, v = BackwardVectors(device, {"radius": 1.0}).run(F)
    interior = (slice(2, H - 3), slice(4, W - 2))
    assert v[interior].all()
    np.testing.assert_allclose(b[0][interior], -2.25, rtol=2 ** -22, atol=0)
    np.testing.assert_allclose(b[1][interior], 1.5, rtol=2 ** -22, atol=0)
    # columns 0..1 received no point within R (nearest lands at x = 2.25): disoccluded, invalid
    assert not v[:, :2].any()
    _check(device, F, radius=1.0)


def test_integer_translation_bit_exact(device):
    # integer motion puts a point exactly on each covered pixel centre (d = 0 -> DMIN weight)
    F = np.zeros((2, 9, 11), np.float32)
    F[0] = 3
    b, v = BackwardVectors(device, {"radius": 1.0}).run(F)
    assert v[:, 3:].all() and not v[:, :3].any()
    assert np.all(b[0][:, 3:] == -3) and np.all(b[1] == 0)


def test_zero_motion_and_zero_image(device):
    F = np.zeros((2, 7, 5), np.float32)
    for R in (0.5, 1.0, 2.0):
        b, v = _check(device, F, radius=R)
        assert v.all() and np.all(b == 0)


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (9, 1), (13, 17)])
@pytest.mark.parametrize("R", [0.5, 1.0, 1.7])
def test_random_vs_reference(device, shape, R):
    rng = np.random.default_rng(hash((shape, R)) % 2 ** 32)
    F = rng.normal(0, 2.0, (2,) + shape).astype(np.float32)
    _check(device, F, radius=R)


@pytest.mark.parametrize("mode", ["distance", "exact"])
def test_identifiers_vs_reference(device, mode):
    rng = np.random.default_rng(7)
    H, W = 15, 19
    F = rng.normal(0, 1.5, (2, H, W)).astype(np.float32)
    if mode == "exact":
        ip = rng.integers(0, 3, (1, H, W)).astype(np.float32)
        ic = rng.integers(0, 3, (1, H, W)).astype(np.float32)
    else:  # a smooth Pref on 3 "objects" offset by 10 units: distances far from any threshold
        yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
        ip = np.stack([xx * 0.05, yy * 0.05, 10.0 * rng.integers(0, 3, (H, W))]).astype(np.float32)
        ic = ip.copy()
        ic[2] = 10.0 * rng.integers(0, 3, (H, W))
    b, v = _check(device, F, ip, ic, radius=1.5, ident_mode=mode, ident_threshold=0.5,
                  ident_relative=1.0)
    b0, v0 = BackwardVectors(device, {"radius": 1.5}).run(F)
    assert v.sum() < v0.sum()  # the identifier test did drop points


def test_identifiers_never_match(device):
    F = np.zeros((2, 6, 7), np.float32)
    ip = np.zeros((1, 6, 7), np.float32)
    ic = np.ones((1, 6, 7), np.float32)
    for mode in ("distance", "exact"):
        b, v = _check(device, F, ip, ic, radius=2.0, ident_mode=mode, ident_threshold=0.1,
                      ident_relative=0.0)
        assert not v.any() and np.all(b == 0)
    nan_ident = np.full((3, 6, 7), np.nan, np.float32)  # NaN identifiers never match either
    _, v = _check(device, F, nan_ident, nan_ident, radius=1.0)
    assert not v.any()


def test_adversarial_vectors(device):
    # NaN/Inf, absurd values, hundreds of pixels in and off the image, half-rounded input
    rng = np.random.default_rng(3)
    H, W = 31, 37
    F = rng.normal(0, 1.0, (2, H, W)).astype(np.float16).astype(np.float32)  # half-rounded input
    F[0, 0, :5] = np.nan
    F[1, 1, :5] = np.inf
    F[0, 2, :5] = -np.inf
    F[0, 3, :5] = 1e30
    F[:, 4:8] = rng.uniform(-400, 400, (2, 4, W))
    F[:, 8:10] = rng.uniform(-3e9, 3e9, (2, 2, W))  # far beyond int range once added
    b, v = _check(device, F, radius=1.0)
    assert np.isfinite(b).all()
    # masked forward vectors are not scattered
    st = BackwardVectors(device, {"radius": 1.0})
    mask = (rng.random((H, W)) > 0.3).astype(np.uint8)
    b, v = st.run(F, forward_valid_prev=mask)
    rb, rv = reference(F, forward_valid_prev=mask, **st.reference_kwargs())
    np.testing.assert_array_equal(v, rv)
    assert np.abs(b - rb).max() <= 4e-6 * 401


def test_hdr_magnitudes(device):
    # sub-pixel and huge-but-valid components mixed: tiny values must not vanish in the mean
    rng = np.random.default_rng(11)
    F = (rng.choice([-1, 1], (2, 12, 14)) * 10.0 ** rng.uniform(-30, 0.3, (2, 12, 14))).astype(np.float32)
    _check(device, F, radius=1.0)


def test_convergence_to_one_pixel_and_determinism(device):
    # a zoom-out onto one pixel: every point lands in the same bin (the heapsort path, n = H*W)
    H, W = 24, 30
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    rng = np.random.default_rng(5)
    F = np.stack([10.3 - xx, 7.6 - yy]) + rng.uniform(-0.4, 0.4, (2, H, W)).astype(np.float32)
    F = F.astype(np.float32)
    st = BackwardVectors(device, {"radius": 2.0})
    runs = [st.run(F, prefill=p) for p in (np.nan, 0.0, np.nan)]
    for b, v in runs[1:]:
        np.testing.assert_array_equal(b.view(np.uint32), runs[0][0].view(np.uint32))
        np.testing.assert_array_equal(v, runs[0][1])
    _check(device, F, radius=2.0)


@pytest.mark.parametrize("thr", [0.01, 1.0, 3e-19, 1e-25, 2e19, 0.0])
def test_identifier_threshold_ties(device, thr):
    """The identifier test decides sqrt(s) <= thr on s against thr^2 and takes the root only
    near it (common.h root_le): at distances a few float32 ulps either side of the threshold,
    for thresholds whose square is normal, denormal (3e-19, 1e-25), overflows (2e19) or 0, the
    mask is float32's sqrt(s) <= thr, pixel by pixel. Zero motion: each pixel gathers its own
    point only (its neighbours' lie at d = 1 = R, not < R)."""
    k = np.arange(-40, 41)
    base = np.float32(thr) if thr > 0 else np.float32(1e-30)
    a = (base * (1.0 + k * 2.0 ** -24)).astype(np.float32)
    a = np.concatenate([a, np.float32([0.0, np.inf, np.nan, 1e-45, 3e38])]).astype(np.float32)
    W = a.size
    F = np.zeros((2, 1, W), np.float32)
    ip = np.zeros((3, 1, W), np.float32)
    ip[0, 0] = a
    ic = np.zeros((3, 1, W), np.float32)
    st = BackwardVectors(device, {"radius": 1.0, "ident_mode": "distance",
                                  "ident_threshold": thr, "ident_relative": 0.0})
    _, v = st.run(F, ip, ic)
    with np.errstate(over="ignore", invalid="ignore"):
        s = (a * a).astype(np.float32)
        want = np.isfinite(s) & (np.sqrt(s) <= np.float32(thr))
    np.testing.assert_array_equal(v[0].astype(bool), want)
    assert want.any() and not want.all()


@pytest.mark.parametrize("delta", [-3, -1, 0, 1, 3])
def test_radius_ties(device, delta):
    """Points at d = R +- a few ulps (F = 1 + delta 2^-23: pixel x + 2 sees its neighbour's point
    at 1 - delta 2^-23, pixel x at 1 + delta 2^-23): the square-root pretest (d^2 against R^2)
    keeps the float64 reference's decisions, ties included."""
    F = np.zeros((2, 3, 12), np.float32)
    F[0] = np.float32(1.0 + delta * 2.0 ** -23)
    _check(device, F, radius=1.0)


def test_identifiers_and_vectors_up_to_flt_max(any_device):
    """Pref at 2^127, 3e38 and FLT_MAX (issue 28): squared distances of such identifiers
    overflow float32, which rejects (NaN distance), as the reference's threshold does; vectors
    that large are beyond max_motion and dropped. Finite output, the reference's mask."""
    rng = np.random.default_rng(12)
    H, W = 10, 13
    F = rng.normal(0, 1.0, (2, H, W)).astype(np.float32)
    F[:, 2, :4] = np.array([2.0 ** 127, 3e38, np.finfo(np.float32).max, -3e38], np.float32)
    b, v = _check(any_device, F, radius=1.0)
    assert np.isfinite(b).all()
    idp = rng.normal(0, 1, (3, H, W)).astype(np.float32)
    idp[:, 5:8] = np.float32(3e38)
    idp[0, 6, ::2] = np.finfo(np.float32).max
    st = BackwardVectors(any_device, {"radius": 1.0, "ident_mode": "distance",
                                      "ident_threshold": 0.5, "ident_relative": 1.0})
    b, v = st.run(F, idp, idp)
    rb, rv = reference(F, idp, idp, **st.reference_kwargs())
    assert np.isfinite(b).all()
    # where a squared identifier distance overflows float32 the kernel rejects (NaN distance)
    # though the reference's footprint-relative threshold, ~1e38 there, accepts: only rejects
    # more, and only on the rows holding the huge identifiers (a known limit, docs/robustness.md)
    assert np.all(v <= rv)
    assert not (v != rv)[np.r_[0:4, 9:H]].any()
