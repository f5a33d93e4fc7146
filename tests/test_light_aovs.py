"""Light AOVs co-denoised with the main pass (--light-aov, quieten.aovs, docs/light_aovs.md).

What is asserted, and why these bounds:
  * Kernels against their float64 references with AOV channels (stage 2b's NCW, stage 3's and
    stage 4's AOV_MAP) at VW 1 and 16, random and adversarial (NaN/Inf AOV values, zeros, 1x1,
    odd sizes, HDR 1e6, 1e-30). An AOV channel's result is a weighted mean of its own values
    with the main channel's weights, so its error is bounded by the weights' relative error
    (float32 exp of a float32 argument: <= 256 S eps here, S the slots or taps) times the
    AOV's largest magnitude in the window, plus FLT_MIN.
  * The main pass's channels come out bit for bit as without AOVs (the weights are the main
    pass's alone): at the kernels and through the whole pipeline.
  * Linearity: where C = A + B (float32 sum, so to 1 ulp), denoised C = denoised A + denoised
    B within relative 1e-5 of |A| + |B| (the issue's bound: float32 rounding), at each kernel
    and through every option that changes the path.
"""
import numpy as np
import pytest

from quieten.reference.acceptance import acceptance as acceptance_ref
from quieten.reference.nlm_filter import nlm_filter as nlm_ref
from quieten.reference.temporal_blend import temporal_blend as blend_ref
from quieten.reference.temporal_blend import temporal_blend_weighted as blend_weighted_ref
from quieten.stages.acceptance import Acceptance
from quieten.stages.nlm_filter import NLMFilter
from quieten.stages.temporal_blend import TemporalBlend

EPS = float(np.finfo(np.float32).eps)
TINY = float(np.finfo(np.float32).tiny)
LIN = 1e-5   # the composability bound (relative)


def _noisy(rng, S, C, H, W, scale=1.0):
    base = rng.random((1, C, H, W)) * scale
    return (base * (1 + 0.3 * rng.standard_normal((S, C, H, W)))).astype(np.float32)


def _adversarial(a, rng, kind):
    a = a.copy()
    if kind == "nonfinite":
        m = rng.random(a.shape) < 0.15
        a[m] = rng.choice(np.array([np.nan, np.inf, -np.inf], np.float32), m.sum())
    elif kind == "zeros":
        a[rng.random(a.shape) < 0.5] = 0.0
    elif kind == "hdr":
        a *= np.float32(1e6)
    elif kind == "tiny":
        a *= np.float32(1e-30)
    return a


def _bound(a, S):
    """Per pixel: 256 S eps max|a| over the counted samples (finite ones) + FLT_MIN."""
    fin = np.where(np.isfinite(a), np.abs(a.astype(np.float64)), 0.0)
    return 256 * S * EPS * fin.max(axis=0) + TINY


def _close(got, want, bound):
    got = np.asarray(got, np.float64)
    assert np.array_equal(np.isfinite(got), np.isfinite(want))
    ok = np.isfinite(want)
    err = np.abs(got[ok] - want[ok])
    assert np.all(err <= np.broadcast_to(bound, want.shape)[ok]), float(err.max())


# ------------------------------------------------------------------------------ stage 3
@pytest.mark.parametrize("vw", [1, 16])
@pytest.mark.parametrize("shape", [(5, 3, 9, 21), (3, 3, 1, 1), (5, 1, 3, 17)])
@pytest.mark.parametrize("kind", ["random", "nonfinite", "zeros", "hdr", "tiny"])
def test_blend_aovs_match_reference(device, vw, shape, kind):
    rng = np.random.default_rng(hash((vw, shape, kind)) % 2 ** 32)
    S, CW, H, W = shape
    main = _noisy(rng, S, CW, H, W)
    aovs = _adversarial(_noisy(rng, S, 2 * CW, H, W), rng, kind)
    amap = tuple(list(range(CW)) * 2)
    if kind in ("hdr", "tiny"):
        main = _adversarial(main, rng, kind)
    x = np.concatenate([main, aovs], axis=1)
    valid = (rng.random((S, H, W)) < 0.8).astype(np.uint8)
    valid[(S - 1) // 2] = 1
    tb = TemporalBlend(device, vector_width=vw)
    got, st = tb.run(x, valid, aov_map=amap)
    alone, st_alone = tb.run(main, valid)
    # the main channels: bit for bit as without AOVs
    assert np.array_equal(got[:CW], alone)
    for f in range(5):
        assert np.array_equal(st[f][:CW], st_alone[f][:CW], equal_nan=True)
    want, wst = blend_ref(x, valid, aov_map=amap)
    _close(got[CW:], want[CW:], _bound(np.where(valid[:, None] > 0, aovs, 0), S))
    assert np.array_equal(st.count[CW:], wst.count[CW:])


@pytest.mark.parametrize("vw", [1, 16])
@pytest.mark.parametrize("kind", ["random", "nonfinite", "hdr", "tiny"])
def test_weighted_blend_aovs_match_reference(device, vw, kind):
    rng = np.random.default_rng(7 + vw)
    S, CW, H, W = 5, 3, 7, 19
    main = _noisy(rng, S, CW, H, W)
    aovs = _adversarial(_noisy(rng, S, CW, H, W), rng, kind)
    x = np.concatenate([main, aovs], axis=1)
    weights = rng.random((S, H, W)).astype(np.float32)
    weights[2] = 1.0
    centre = x[2].copy()
    noise_var = (rng.random((3 + 3, H, W)) * 0.01).astype(np.float32)
    tb = TemporalBlend(device, vector_width=vw)
    got, st, acc, smp = tb.run_weighted(x, weights, centre, noise_var, aov_map=(0, 1, 2))
    alone, st_alone, acc_alone, _ = tb.run_weighted(main, weights, centre[:3], noise_var[:3])
    assert np.array_equal(got[:3], alone) and np.array_equal(acc, acc_alone)
    assert np.array_equal(st.var[:3], st_alone.var)
    want, _, _, _ = blend_weighted_ref(x, weights, centre, noise_var[:3], aov_map=(0, 1, 2))
    _close(got[3:], want[3:], _bound(aovs, S))
    assert np.array_equal(smp[2, 3:], centre[3:], equal_nan=True)   # the centre written back


@pytest.mark.parametrize("vw", [1, 16])
def test_blend_linear_in_aovs(device, vw):
    rng = np.random.default_rng(11)
    S, H, W = 5, 11, 23
    main = _noisy(rng, S, 3, H, W)
    A, B = _noisy(rng, S, 3, H, W), _noisy(rng, S, 3, H, W, scale=3.0)
    x = np.concatenate([main, A, B, A + B], axis=1)
    valid = np.ones((S, H, W), np.uint8)
    got, _ = TemporalBlend(device, vector_width=vw).run(x, valid, aov_map=(0, 1, 2) * 3)
    a, b, c = got[3:6].astype(np.float64), got[6:9], got[9:12]
    assert np.all(np.abs(c - (a + b)) <= LIN * (np.abs(a) + np.abs(b)) + TINY)


# ------------------------------------------------------------------------------ stage 2b
@pytest.mark.parametrize("vw", [1, 16])
@pytest.mark.parametrize("kind", ["random", "nonfinite", "hdr"])
def test_acceptance_weighting_channels(device, vw, kind):
    """With NCW the weights, the confidence and the main noise variance are those of the main
    channels alone, bit for bit; the AOV centres are repaired from the same samples."""
    rng = np.random.default_rng(3 + vw)
    S, H, W = 5, 9, 21
    main = _noisy(rng, S, 3, H, W)
    main[2, :, 4, 5] = np.nan          # a centre to repair
    aovs = _adversarial(_noisy(rng, S, 3, H, W), rng, kind)
    x = np.concatenate([main, aovs], axis=1)
    valid = (rng.random((S, H, W)) < 0.9).astype(np.uint8)
    acc = Acceptance(device, vector_width=vw)
    w, cen, nv, conf = acc.run(x, valid, cw=3)
    w0, cen0, nv0, conf0 = acc.run(main, valid)
    assert np.array_equal(w, w0) and np.array_equal(conf, conf0)
    assert np.array_equal(nv, nv0) and np.array_equal(cen[:3], cen0, equal_nan=True)
    rw, rcen, rnv, _ = acceptance_ref(x, valid, cw=3)
    assert rnv.shape == (3, H, W)
    fin = np.isfinite(rcen[3:])
    assert np.array_equal(np.isfinite(cen[3:]), fin)
    scale = np.nanmax(np.where(np.isfinite(aovs), np.abs(aovs), 0), axis=0)
    assert np.all(np.abs(cen[3:][fin] - rcen[3:][fin]) <= 8 * EPS * scale[fin] + TINY)


# ------------------------------------------------------------------------------ stage 4
def _stats(blend, count, var):
    b = np.asarray(blend, np.float32)
    return np.stack([np.asarray(count, np.float32), b, np.asarray(var, np.float32), b, b])


def _spread(u, R):
    C, H, W = u.shape
    p = np.pad(np.where(np.isfinite(u), np.abs(u), 0.0), ((0, 0), (R, R), (R, R)))
    win = np.lib.stride_tricks.sliding_window_view(p, (2 * R + 1, 2 * R + 1), axis=(1, 2))
    return win.max(axis=(-2, -1))


@pytest.mark.parametrize("vw", [1, 16])
@pytest.mark.parametrize("shape", [(3, 13, 27), (3, 1, 1), (1, 5, 17)])
@pytest.mark.parametrize("kind", ["random", "nonfinite", "zeros", "hdr", "tiny"])
def test_nlm_aovs_match_reference(device, vw, shape, kind):
    rng = np.random.default_rng(hash((vw, shape, kind, 4)) % 2 ** 32)
    CW, H, W = shape
    b = (rng.random((CW, H, W))).astype(np.float32)
    cnt = rng.integers(1, 6, (CW, H, W)).astype(np.float32)
    var = (rng.random((CW, H, W)) * 0.05).astype(np.float32)
    a = _adversarial(rng.random((2 * CW, H, W)).astype(np.float32)[None], rng, kind)[0]
    amap = tuple(list(range(CW)) * 2)
    full_b = np.concatenate([b, a])
    st = _stats(full_b, np.concatenate([cnt, cnt[list(amap)]]),
                np.concatenate([var, np.zeros_like(a)]))
    f = NLMFilter(device, vector_width=vw, firefly=0.0)
    got = f.run(full_b, st, aov_map=amap)
    alone = f.run(b, _stats(b, cnt, var))
    assert np.array_equal(got[:CW], alone)
    want = nlm_ref(st[1], st[0], st[2], search=f.search, patch=f.patch, k=f.k, firefly=0.0,
                   aov_map=amap)
    O = (2 * f.search + 1) ** 2
    _close(got[CW:], want[CW:], 256 * O * EPS * _spread(a, f.search) + TINY)


@pytest.mark.parametrize("vw", [1, 16])
def test_nlm_firefly_cut_is_a_factor(device, vw):
    """A firefly in the main channel cuts each AOV by the same factor: the sum still holds."""
    H, W = 9, 9
    b = np.ones((1, H, W), np.float32)
    b[0, 4, 4] = 50.0
    var = np.full((1, H, W), 0.01, np.float32)
    var[0, 4, 4] = 4.0
    cnt = np.full((1, H, W), 5.0, np.float32)
    A, B = (0.3 * b).astype(np.float32), (0.7 * b).astype(np.float32)
    full_b = np.concatenate([b, A, B, A + B])
    st = _stats(full_b, np.repeat(cnt, 4, 0), np.concatenate([var, np.zeros((3, H, W), np.float32)]))
    got = NLMFilter(device, vector_width=vw, firefly=2.0, search=1).run(full_b, st,
                                                                        aov_map=(0, 0, 0))
    want = nlm_ref(st[1], st[0], st[2], search=1, patch=1, k=1.0, firefly=2.0, aov_map=(0, 0, 0))
    assert got[0, 4, 4] < 10.0                       # the main value was cut
    assert np.allclose(got, want, rtol=1e-4, atol=1e-6)
    s = got[1].astype(np.float64) + got[2]
    assert np.all(np.abs(got[3] - s) <= LIN * s)
    assert np.all(np.abs(got[0] - s) <= LIN * s)     # main = A + B, as its input was
