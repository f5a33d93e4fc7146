"""Stage 2 (temporal gather): kernel vs float64 reference, adversarial inputs, rings, determinism.

Bounds used below:
- valid masks must be equal. The tests use dyadic vectors (multiples of 1/16, |v| < 2^9) so that
  every position, bilinear weight and interpolated vector is exact in float32 and both sides
  take the same taps; identifiers are kept far (>= 2x) from the thresholds so the float32
  distance cannot land on the other side. A separate test with arbitrary float vectors only
  asks for agreement on >= 99.5 % of samples (pixel-boundary ties may round differently).
- nearest samples are copies: bit-identical to the reference.
- bilinear samples: |device - reference| <= 5e-7 * sum_i w_i |v_i| (+ 1e-37): four float32
  products and three sums, each rounding by <= 2^-24 (6e-8) of the running magnitude, bound the
  error by ~4.2e-7 of the weighted magnitude, which the reference computes on |values|.
"""
import numpy as np
import pytest

from quieten.reference.temporal_gather import temporal_gather as reference
from quieten.stages.temporal_gather import TemporalGather


def _dyadic(rng, scale, shape):
    return (np.round(rng.normal(0, scale, shape) * 16) / 16).astype(np.float32)


def _inputs(rng, S=5, C=3, H=13, W=17, motion=1.5, ident="distance"):
    values = rng.random((S, C, H, W)).astype(np.float32)
    fw = _dyadic(rng, motion, (S, 2, H, W))
    bw = _dyadic(rng, motion, (S, 2, H, W))
    if ident == "exact":
        idn = rng.integers(0, 3, (S, 1, H, W)).astype(np.float32)
    elif ident == "distance":  # three objects 10 units apart, threshold 0.5: never near it
        idn = np.zeros((S, 3, H, W), np.float32)
        idn[:, 0] = 10.0 * rng.integers(0, 3, (S, H, W))
    else:
        idn = None
    return values, fw, bw, idn


def _compare(device, args, *, bilinear, mode="distance", thr=0.5, rel=0.0, score=False, hidden=0,
             hidden_threshold=None):
    g = TemporalGather(device, dict(bilinear=bilinear, ident_mode=mode, ident_threshold=thr,
                                    ident_relative=rel, hidden=hidden,
                                    hidden_threshold=hidden_threshold))
    out = g.run(*args, return_score=score)
    ref = reference(*args, return_score=score, **g.reference_kwargs())
    np.testing.assert_array_equal(out[1], ref[1])
    if bilinear:
        mag = reference(np.abs(args[0]), *args[1:], **g.reference_kwargs())[0]
        err = np.abs(out[0] - ref[0])
        bad = ~(err <= 5e-7 * mag + 1e-37) & ~(np.isnan(out[0]) & np.isnan(ref[0]))
        assert not bad.any(), (err[bad][:5], mag[bad][:5])
    else:
        np.testing.assert_array_equal(out[0], ref[0].astype(np.float32))
    S = args[0].shape[0]
    r = (S - 1) // 2
    assert out[1][r].all()  # the centre is always valid and is the pixel itself
    np.testing.assert_array_equal(out[0][r], args[0][r])
    assert np.all(out[0].transpose(1, 0, 2, 3)[:, out[1] == 0] == 0)  # rejected samples are a defined 0
    if score:
        np.testing.assert_allclose(out[2], ref[2], rtol=1e-5, atol=1e-6)
    return out


@pytest.mark.parametrize("hidden", [0, 1, 3])
@pytest.mark.parametrize("bilinear", [False, True])
@pytest.mark.parametrize("mode", ["distance", "exact", None])
def test_random_vs_reference(device, bilinear, mode, hidden):
    rng = np.random.default_rng(1 + bilinear + 2 * ["distance", "exact", None].index(mode))
    values, fw, bw, idn = _inputs(rng, S=9, ident=mode or "none")
    S = values.shape[0]
    fv = (rng.random((S,) + values.shape[2:]) > 0.05).astype(np.uint8)
    bv = (rng.random((S,) + values.shape[2:]) > 0.05).astype(np.uint8)
    out = _compare(device, (values, np.ones(S, bool), fw, fv, bw, bv, idn), bilinear=bilinear,
                   mode=mode or "distance", score=True, hidden=hidden)
    assert 0.05 < out[1].mean() < 0.95  # the case exercises both acceptance and rejection


@pytest.mark.parametrize("shape", [(1, 1), (1, 9), (9, 1), (7, 5)])
def test_small_and_odd_sizes(device, shape):
    rng = np.random.default_rng(sum(shape))
    values, fw, bw, idn = _inputs(rng, S=5, C=2, H=shape[0], W=shape[1], motion=0.6)
    for bil in (False, True):
        for hidden in (0, 1):
            _compare(device, (values, np.ones(5, bool), fw, None, bw, None, idn), bilinear=bil,
                     hidden=hidden)


def test_adversarial(device):
    # off-image and huge motion, NaN/Inf vectors, HDR values 1e-30..1e6, half-rounded values
    rng = np.random.default_rng(9)
    S, C, H, W = 5, 3, 15, 21
    values, fw, bw, idn = _inputs(rng, S=S, C=C, H=H, W=W)
    values = (10.0 ** rng.uniform(-30, 6, values.shape)).astype(np.float32)
    values[:, :, 2:] = np.minimum(values[:, :, 2:], 6e4).astype(np.float16)  # half-rounded rows
    fw[:, :, 0:2] = _dyadic(rng, 300, (S, 2, 2, W))   # hundreds of pixels, mostly off-image
    bw[:, :, 3] = np.nan
    fw[:, 0, 4] = np.inf
    fw[:, 1, 5] = -3e38
    bw[:, 0, 6] = 1e30
    for bil in (False, True):
        for mode, ident in (("distance", idn), ("distance", None)):
            for hidden in (0, 2):
                out = _compare(device, (values, np.ones(S, bool), fw, None, bw, None, ident),
                               bilinear=bil, mode=mode, hidden=hidden)
                assert np.isfinite(out[0]).all()


def test_absent_frames_and_missing_directions(device):
    rng = np.random.default_rng(4)
    values, fw, bw, idn = _inputs(rng, S=7, motion=0.5)
    present = np.array([0, 0, 1, 1, 1, 1, 0], bool)  # start of the shot, and t+3 missing
    out = _compare(device, (values, present, fw, None, bw, None, idn), bilinear=False)
    assert not out[1][[0, 1, 6]].any()
    out = _compare(device, (values, np.ones(7, bool), None, None, bw, None, idn), bilinear=True)
    assert not out[1][4:].any()  # no forward vectors: no forward samples


def test_identifiers_never_match(device):
    rng = np.random.default_rng(2)
    values, fw, bw, _ = _inputs(rng, motion=0.0)
    idn = np.arange(5, dtype=np.float32)[:, None, None, None] * np.ones((1, 1, 13, 17), np.float32)
    for mode in ("distance", "exact"):
        for bil in (False, True):
            out = _compare(device, (values, np.ones(5, bool), fw, None, bw, None, idn), bilinear=bil,
                           mode=mode, thr=0.1)
            assert out[1].sum() == 13 * 17  # only the centre survives
    # NaN identifiers never match either
    out = _compare(device, (values, np.ones(5, bool), fw, None, bw, None, np.full_like(idn, np.nan)),
                   bilinear=False)
    assert out[1].sum() == 13 * 17


def test_no_identifier_skips_rejection(device):
    rng = np.random.default_rng(6)
    values = rng.random((5, 1, 6, 8)).astype(np.float32)
    zero = np.zeros((5, 2, 6, 8), np.float32)
    g = TemporalGather(device, {})
    samples, valid = g.run(values, np.ones(5, bool), zero, None, zero, None, None)
    assert valid.all()  # static scene, no identifier: every sample kept, each the pixel itself
    np.testing.assert_array_equal(samples, values)
    samples_b, valid_b = TemporalGather(device, {"bilinear": True}).run(
        values, np.ones(5, bool), zero, None, zero, None, None)
    np.testing.assert_array_equal(samples_b, values)  # on pixel centres bilinear reads are exact


def test_zero_images(device):
    z = np.zeros((3, 2, 4, 6), np.float32)
    zm = np.zeros((3, 2, 4, 6), np.float32)
    for bil in (False, True):
        for hidden in (0, 1):
            out = _compare(device, (z, np.ones(3, bool), zm, None, zm, None,
                                    np.zeros((3, 3, 4, 6), np.float32)),
                           bilinear=bil, thr=0.0, hidden=hidden)
            assert out[1].all() and not out[0].any()
    # one sample (radius 0): the centre alone, with or without carrying
    one = _compare(device, (z[:1], np.ones(1, bool), zm[:1], None, zm[:1], None,
                            np.zeros((1, 3, 4, 6), np.float32)), bilinear=False, hidden=2)
    assert one[1].all()


def test_chain_stops_after_rejection_reference():
    # hand case: the t+1 sample is rejected, t+2 would match again but the chain has stopped
    S, H, W = 5, 1, 4
    values = np.arange(S * H * W, dtype=np.float32).reshape(S, 1, H, W)
    fw = np.zeros((S, 2, H, W), np.float32)
    idn = np.zeros((S, 1, H, W), np.float32)
    idn[3] = 1.0
    _, valid = reference(values, np.ones(S, bool), fw, None, fw, None, idn, ident_mode="exact")
    assert valid[:, 0, 0].tolist() == [1, 1, 1, 0, 0]


def test_bilinear_straddle_rejects_reference():
    # a sample half-way between two objects is rejected in exact mode even though one tap matches
    values = np.ones((3, 1, 1, 2), np.float32)
    fw = np.zeros((3, 2, 1, 2), np.float32)
    fw[1, 0, 0, 0] = 0.5
    idn = np.array([0.0, 1.0], np.float32).reshape(1, 1, 1, 2).repeat(3, 0)
    _, v = reference(values, np.ones(3, bool), fw, None, None, None, idn, bilinear=True,
                     ident_mode="exact")
    assert v[2, 0, 0] == 0
    _, v = reference(values, np.ones(3, bool), fw, None, None, None, idn, bilinear=False,
                     ident_mode="exact")
    assert v[2, 0, 0] == 0  # nearest: 0.5 rounds up to pixel 1, another object: rejected too
    fw[1, 0, 0, 0] = 0.25
    _, v = reference(values, np.ones(3, bool), fw, None, None, None, idn, bilinear=False,
                     ident_mode="exact")
    assert v[2, 0, 0] == 1


def test_arbitrary_float_vectors_mostly_agree(device):
    rng = np.random.default_rng(12)
    S, C, H, W = 5, 1, 24, 24
    values = rng.random((S, C, H, W)).astype(np.float32)
    fw = rng.normal(0, 1.3, (S, 2, H, W)).astype(np.float32)
    bw = rng.normal(0, 1.3, (S, 2, H, W)).astype(np.float32)
    for bil in (False, True):
        g = TemporalGather(device, {"bilinear": bil})
        s, v = g.run(values, np.ones(S, bool), fw, None, bw, None, None)
        rs, rv = reference(values, np.ones(S, bool), fw, None, bw, None, None, **g.reference_kwargs())
        same = (v == rv) & (np.abs(s - rs) <= 1e-5).all(axis=1)
        assert same.mean() >= 0.995


def test_determinism_prefill_and_ring(device):
    rng = np.random.default_rng(8)
    S, C, H, W = 5, 2, 11, 14
    values, fw, bw, idn = _inputs(rng, S=S, C=C, H=H, W=W)
    present = np.ones(S, bool)
    for bil in (False, True):
        g = TemporalGather(device, {"bilinear": bil, "ident_threshold": 0.5})
        a = g.run(values, present, fw, None, bw, None, idn, prefill=np.nan, return_score=True)
        b = g.run(values, present, fw, None, bw, None, idn, prefill=0.0, return_score=True)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x.view(np.uint8), y.view(np.uint8))
        # the same window stored in a permuted ring of 7 slots, located through `slots`
        NR = 7
        order = np.array([3, 6, 0, 5, 1])  # ring slot of window offset index s
        def ring(a):
            out = np.full((NR,) + a.shape[1:], np.nan, a.dtype)
            out[order] = a
            return out
        dev = device
        bufs = [dev.to_device(ring(x)) for x in (values, fw, bw, idn)]
        samples, valid, score = dev.empty(S * C * H * W * 4), dev.empty(S * H * W), dev.empty(S * H * W * 4)
        g.enqueue(bufs[0], dev.to_device(order.astype(np.int32)), bufs[1], None, bufs[2], None, bufs[3],
                  samples, valid, S=S, C=C, H=H, W=W, CI=3, score=score).wait()
        np.testing.assert_array_equal(dev.read(samples, (S, C, H, W)), a[0])
        np.testing.assert_array_equal(dev.read(valid, (S, H, W), np.uint8), a[1])


def _subpixel_case(rng, S=5, C=2, H=29, W=23):
    """Full-mantissa sub-pixel motion (no dyadic shortcut: 14 - 0.61 and 7 - 0.61 round apart)."""
    values = rng.random((S, C, H, W)).astype(np.float32)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    fw = np.stack([0.61 + 0.3 * np.sin(yy / 5) + rng.normal(0, 0.05, (S, H, W)),
                   -0.6912 + 0.2 * np.cos(xx / 7) + rng.normal(0, 0.05, (S, H, W))], 1)
    fw = fw.astype(np.float32)
    bw = (-fw + rng.normal(0, 0.02, fw.shape)).astype(np.float32)
    ident = np.stack([xx * 0.01, yy * 0.01, np.zeros_like(xx)])[None].repeat(S, 0)
    ident = (ident + rng.normal(0, 1e-3, ident.shape)).astype(np.float32)
    return values, fw, bw, ident


@pytest.mark.parametrize("hidden", [0, 1])
@pytest.mark.parametrize("bilinear", [False, True])
def test_crop_rows_bit_identical_to_whole_frame(device, bilinear, hidden):
    """What banding needs: rows y0..y1 (y0 > 0) of a frame, gathered as a crop, give the whole
    frame's samples bit for bit away from the crop edges (the chain carries its offset from the
    start pixel, never an absolute float position), on the device and in the reference."""
    rng = np.random.default_rng(41)
    values, fw, bw, ident = _subpixel_case(rng)
    S = values.shape[0]
    present = np.ones(S, bool)
    y0, y1, halo = 7, 24, 4             # chains move < 1 px a frame, r = 2: 4 rows is ample
    cut = lambda a: np.ascontiguousarray(a[..., y0:y1, :])
    g = TemporalGather(device, dict(bilinear=bilinear, ident_threshold=0.05, hidden=hidden))
    whole = g.run(values, present, fw, None, bw, None, ident, return_score=True)
    part = g.run(cut(values), present, cut(fw), None, cut(bw), None, cut(ident), return_score=True)
    inner = slice(halo, (y1 - y0) - halo)
    assert 0.3 < whole[1].mean() < 1.0
    for w, p in zip(whole, part):
        w = np.asarray(w)[..., y0:y1, :][..., inner, :]
        p = np.asarray(p)[..., inner, :]
        np.testing.assert_array_equal(w.view(np.uint8), p.view(np.uint8))
    kw = g.reference_kwargs()
    rw = reference(values, present, fw, None, bw, None, ident, **kw)
    rp = reference(cut(values), present, cut(fw), None, cut(bw), None, cut(ident), **kw)
    for w, p in zip(rw, rp):
        np.testing.assert_array_equal(w[..., y0:y1, :][..., inner, :], p[..., inner, :])


@pytest.mark.parametrize("bilinear", [False, True])
def test_float_vectors_same_chain_as_reference(device, bilinear):
    """With full-mantissa vectors the reference carries the chain's offsets in float32 as the
    kernel does, so both take the same taps: equal masks, nearest samples bit-identical, bilinear
    within the module's bound (up to a chain of 8 steps on S = 17)."""
    rng = np.random.default_rng(42)
    values, fw, bw, ident = _subpixel_case(rng, S=17, H=21, W=19)
    fw[:, :, 3] = rng.normal(0, 1.3, fw[:, :, 3].shape).astype(np.float32)
    # no identifier: a float32 vs float64 identifier distance near the threshold is not the point
    _compare(device, (values, np.ones(17, bool), fw, None, bw, None, None), bilinear=bilinear)


@pytest.mark.parametrize("W", [1, 5, 16, 17, 33])
@pytest.mark.parametrize("vw", [2, 8, 16])
def test_vector_widths_and_row_tails(device, W, vw):
    """Every vector width against the scalar build (VW=1) bit for bit, on widths that leave a
    partial last work-item: constant motion (the lanes' reads are adjacent: one vector load) and
    per-pixel motion with NaN/Inf vectors and invalid vector masks (per-lane reads), both read
    modes, both identifier modes; the scalar build against the reference (equal masks)."""
    rng = np.random.default_rng(11 * W + vw)
    S, C, H = 5, 3, 7
    values = rng.random((S, C, H, W)).astype(np.float32)
    values[rng.random(values.shape) < 0.02] = np.nan
    const = np.broadcast_to(np.array([1.25, -0.5], np.float32)[None, :, None, None],
                            (S, 2, H, W)).copy()
    wavy = _dyadic(rng, 1.2, (S, 2, H, W))
    wavy[rng.random(wavy.shape) < 0.03] = np.nan
    wavy[rng.random(wavy.shape) < 0.01] = np.inf
    fv = (rng.random((S, H, W)) < 0.9).astype(np.uint8)
    idd = np.zeros((S, 3, H, W), np.float32)
    idd[:, 0] = 10.0 * rng.integers(0, 3, (S, H, W))
    ide = rng.integers(0, 2, (S, 1, H, W)).astype(np.float32)
    present = np.ones(S, bool)
    for vec, mask in ((const, None), (wavy, fv)):
        for bil in (False, True):
            for idn, mode in ((idd, "distance"), (ide, "exact"), (None, "distance")):
                opts = dict(bilinear=bil, ident_mode=mode, ident_threshold=0.5,
                            hidden=int(vec is wavy))
                args = (values, present, vec, mask, -vec, mask, idn)
                a = TemporalGather(device, opts, vector_width=1).run(*args, return_score=True)
                b = TemporalGather(device, opts, vector_width=vw).run(*args, return_score=True)
                for x, y in zip(a, b):
                    np.testing.assert_array_equal(x.view(np.uint8), y.view(np.uint8))
                ref = reference(*args, **TemporalGather(device, opts).reference_kwargs())
                np.testing.assert_array_equal(a[1], ref[1])
    with pytest.raises(ValueError):
        TemporalGather(device, vector_width=3)


def test_values_up_to_flt_max(any_device):
    """2^127, 3e38 and FLT_MAX values (issue 28) traced along a sub-pixel pan: the bilinear
    weights are a convex combination, so the float32 interpolation stays finite and within the
    reference's bound, with and without denormals."""
    rng = np.random.default_rng(19)
    S, C, H, W = 5, 3, 9, 17
    values, fw, bw, idn = _inputs(rng, S=S, C=C, H=H, W=W)
    huge = np.array([2.0 ** 127, 3e38, np.finfo(np.float32).max], np.float32)
    values = huge[rng.integers(0, 3, values.shape)]
    values[:, 1, 3] = 1.0                      # ordinary values beside them
    for bil in (False, True):
        out = _compare(any_device, (values, np.ones(S, bool), fw, None, bw, None, idn),
                       bilinear=bil, mode="distance")
        assert np.isfinite(out[0]).all()


# ------------------------------------------------- hidden frames (--hidden-frames, GatherOptions.hidden)
def _fence_shot(S=9, H=5, W=80, scale=1.0):
    """A textured wall panning 1 px/frame behind 2 px bars every 10 px moving 5 px/frame (faster
    than their width relative to the wall), integer motion: every read is one exact pixel.
    Returns the gather's arguments and, per slot and pixel, whether the centre pixel's wall
    point is visible in that frame (None on bar pixels of the centre)."""
    r = (S - 1) // 2
    x = np.arange(W)
    values = np.zeros((S, 1, H, W), np.float32)
    ident = np.zeros((S, 3, H, W), np.float32)
    fw = np.zeros((S, 2, H, W), np.float32)
    bar = lambda k, xs: (xs - 5 * k - 3) % 10 < 2          # bar pixels of frame offset k
    tex = lambda u: 0.2 + 0.5 * (1 + np.sin(0.9 * u))      # the wall's texture at wall point u
    for s in range(S):
        k = s - r
        on = bar(k, x)
        u = x - k                                           # the wall point at pixel x
        values[s, 0] = scale * np.where(on, 50.0, tex(u))[None]
        ident[s, 0] = np.where(on, 1000.0 + x - 5 * k, u)[None]
        ident[s, 2] = np.where(on, 7.0, 0.0)[None]
        fw[s, 0] = np.where(on, 5.0, 1.0)[None]
    visible = np.stack([~bar(s - r, x + (s - r)) for s in range(S)])   # wall point x of the centre
    visible = np.where(bar(0, x)[None], False, visible)
    return (values, np.ones(S, bool), fw, None, -fw, None, ident), visible, bar(0, x)


@pytest.mark.parametrize("scale", [1.0, 1e6, 1e-30])
def test_occluder_more_wall_samples_none_from_the_bar(device, scale):
    """The thin-occluder case: a chain carried across the frames where a bar hides its wall point
    accepts the point wherever it is visible (not only up to the first bar), every accepted
    sample is the centre's own wall point (its colour exactly, never the bar's), and bar pixels
    keep following the bar; the device matches the reference."""
    args, visible, on_bar = _fence_shot(scale=scale)
    S, W = args[0].shape[0], args[0].shape[3]
    r = (S - 1) // 2
    x = np.arange(W)
    wall = (x >= r) & (x < W - r) & ~on_bar          # chains that stay on the image
    bar = (x >= 5 * r) & (x < W - 5 * r) & on_bar
    counts = {}
    for bil in (False, True):
        for hidden in (0, 1):
            out = _compare(device, args, bilinear=bil, mode="distance", thr=0.25, hidden=hidden)
            samples, valid = out[0][:, 0], out[1].astype(bool)
            # every accepted sample is the pixel's own point: its colour, never the bar's 50
            same = samples == args[0][r, 0][None]
            assert np.all(same[valid])
            assert valid[:, :, bar].all()                          # the bar follows itself
            counts[hidden] = valid[:, :, wall].sum()
            if hidden == 1:   # hidden at most one frame in a row here: valid where visible
                np.testing.assert_array_equal(valid[:, 0, wall], visible[:, wall])
            else:             # a plain chain stops at the first frame its point is hidden
                seen = visible.copy()
                for k in range(1, r + 1):
                    seen[r + k] &= seen[r + k - 1]
                    seen[r - k] &= seen[r - k + 1]
                np.testing.assert_array_equal(valid[:, 0, wall], seen[:, wall])
    assert counts[1] > counts[0]


def test_hidden_chain_crosses_at_most_h_frames_reference():
    # static line, exact ids: t+1 and t+2 show another object, t+3 and t+4 the pixel's own again
    S, H, W = 9, 1, 4
    values = np.arange(S * H * W, dtype=np.float32).reshape(S, 1, H, W)
    fw = np.zeros((S, 2, H, W), np.float32)
    idn = np.zeros((S, 1, H, W), np.float32)
    idn[5:7] = 1.0
    got = {h: reference(values, np.ones(S, bool), fw, None, fw, None, idn, ident_mode="exact",
                        hidden=h)[1][:, 0, 0].tolist() for h in (0, 1, 2, 3)}
    assert got[0] == [1, 1, 1, 1, 1, 0, 0, 0, 0]
    assert got[1] == [1, 1, 1, 1, 1, 0, 0, 0, 0]   # two hidden frames in a row: one is the most
    assert got[2] == [1, 1, 1, 1, 1, 0, 0, 1, 1]
    assert got[3] == got[2]
    # a single sample (radius 0) and a window with only the centre present: the centre alone
    one = reference(values[:1], np.ones(1, bool), fw[:1], None, fw[:1], None, idn[:1],
                    ident_mode="exact", hidden=2)[1]
    assert one.all() and one.shape == (1, 1, 4)
    alone = reference(values, np.arange(S) == 4, fw, None, fw, None, np.zeros_like(idn),
                      ident_mode="exact", hidden=2)[1]
    assert alone[4].all() and alone.sum() == W


@pytest.mark.parametrize("bad", ["mask", "nan", "inf"])
def test_invalid_vector_at_an_accepted_landing_is_carried(device, bad):
    """t+1's landing is accepted but its vector is masked or not finite: with hidden = 1 the
    chain goes on with the centre's own vector (constant velocity), without it stops."""
    S, H, W = 5, 1, 8
    values = np.arange(S * W, dtype=np.float32).reshape(S, 1, H, W)
    fw = np.ones((S, 2, H, W), np.float32)
    fw[:, 1] = 0.0
    fv = np.ones((S, H, W), np.uint8)
    if bad == "mask":
        fv[3, 0, 3] = 0
        fw[3, 0, 0, 3] = 3.0           # the masked vector is never read
    else:
        fw[3, 0, 0, 3] = np.nan if bad == "nan" else np.inf
    idn = np.zeros((S, 1, H, W), np.float32)
    args = (values, np.ones(S, bool), fw, fv, None, None, idn)
    plain = _compare(device, args, bilinear=False, mode="exact", hidden=0)
    carried = _compare(device, args, bilinear=True, mode="exact", hidden=1)
    assert plain[1][3, 0, 2] == 1 and plain[1][4, 0, 2] == 0
    assert carried[1][4, 0, 2] == 1 and carried[0][4, 0, 0, 2] == values[4, 0, 0, 4]


def test_chain_off_the_image_stops_and_no_identifier_changes_nothing(device):
    rng = np.random.default_rng(23)
    values, fw, bw, idn = _inputs(rng, S=7, H=6, W=9, motion=2.0)
    fv = (rng.random((7, 6, 9)) > 0.3).astype(np.uint8)
    fw[3, 0, :, 0] = -1.0                     # pixel 0 leaves the image at t+1
    for bil in (False, True):
        out = _compare(device, (values, np.ones(7, bool), fw, fv, bw, None, idn), bilinear=bil,
                       hidden=3)
        assert not out[1][4:, :, 0].any()
        # without an identifier nothing is rejected: hidden changes no bit (vectors masked too)
        args = (values, np.ones(7, bool), fw, fv, bw, None, None)
        a = _compare(device, args, bilinear=bil, hidden=0)
        b = _compare(device, args, bilinear=bil, hidden=3)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x.view(np.uint8), y.view(np.uint8))


@pytest.mark.parametrize("bilinear", [False, True])
def test_a_carried_landing_takes_the_tighter_bound(device, bilinear):
    """A landing reached by a carried step passes at hidden_threshold (default HIDDEN_ID_SHARE x
    the absolute threshold, no footprint part), an ordinary landing at the usual bound: t+2's
    identifier is 0.3 off (thr 0.5 + 0.5 footprints), reached after a hidden t+1; no carrying
    from a pixel whose footprint part passes the absolute part."""
    from quieten.method import HIDDEN_ID_SHARE
    S, H, W = 5, 3, 6
    values = np.arange(S * H * W, dtype=np.float32).reshape(S, 1, H, W)
    fw = np.zeros((S, 2, H, W), np.float32)
    idn = np.zeros((S, 3, H, W), np.float32)
    idn[:, 1] = 0.25 * np.arange(W, dtype=np.float32)      # a footprint of 0.25 everywhere
    idn[3, 0] = 10.0                                       # t+1: another object
    idn[4, 2] = 0.3                                        # t+2: the point, 0.3 off
    args = (values, np.ones(S, bool), fw, None, fw, None, idn)
    assert HIDDEN_ID_SHARE * 0.5 < 0.3
    tight = _compare(device, args, bilinear=bilinear, rel=0.5, hidden=1)
    assert not tight[1][4].any() and tight[1][1].all()      # the ordinary t-1 landing passes
    loose = _compare(device, args, bilinear=bilinear, rel=0.5, hidden=1, hidden_threshold=0.4)
    assert loose[1][4].all()
    # a pixel whose footprint part of the bound (3 x 0.25) passes the absolute one (0.5)
    # straddles two surfaces: its chain carries nothing, however loose the carried bound
    edge = _compare(device, args, bilinear=bilinear, rel=3.0, hidden=1, hidden_threshold=0.4)
    assert not edge[1][4].any() and edge[1][1].all()
    idn[3, 0] = 0.0                                        # t+1 visible: t+2 an ordinary landing
    assert _compare(device, args, bilinear=bilinear, rel=0.5, hidden=1)[1][4].all()


def test_hidden_option_checked(device):
    for bad in (-1, 1.5, "1"):
        with pytest.raises(ValueError):
            TemporalGather(device, {"hidden": bad})
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError):
            TemporalGather(device, {"hidden": 1, "hidden_threshold": bad})
    with pytest.raises(ValueError):
        reference(np.zeros((3, 1, 1, 1), np.float32), np.ones(3, bool), None, None, None, None,
                  None, hidden=-1)
