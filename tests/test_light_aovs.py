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
from quieten.reference.acceptance import joint_acceptance as joint_acceptance_ref
from quieten.reference.nlm_filter import nlm_filter as nlm_ref
from quieten.reference.temporal_blend import temporal_blend as blend_ref
from quieten.reference.temporal_blend import temporal_blend_weighted as blend_weighted_ref
from quieten.stages.acceptance import Acceptance
from quieten.stages.nlm_filter import NLMFilter
from quieten.stages.temporal_blend import TemporalBlend

EPS = float(np.finfo(np.float32).eps)
TINY = float(np.finfo(np.float32).tiny)
LIN = 1e-5   # the issue's composability bound (relative)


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
    assert np.all(np.isnan(wst.count[CW:]))   # AOV stats: not defined (the kernel writes none)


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


# Joint acceptance (--aov-accept joint): the bounds of tests/test_acceptance.py (weights 2e-4 on
# O(1) data, confidence 1e-5 S); the minimum of two weights within them is within them too.
@pytest.mark.parametrize("vw", [1, 16])
# S = 5 (the default radius) or 1 (one sample): each S is a build per vector width
@pytest.mark.parametrize("shape", [(5, 9, 21), (5, 1, 1), (1, 7, 5), (5, 6, 1)])
@pytest.mark.parametrize("kind", ["random", "nonfinite", "zeros", "hdr", "tiny"])
def test_joint_acceptance_matches_reference(device, vw, shape, kind):
    """Every weight against the float64 reference; the centre, the main noise variance and
    the centre slot's weight are the beauty mode's bit for bit, and no weight rises."""
    rng = np.random.default_rng(31 + vw)
    S, H, W = shape
    main = _noisy(rng, S, 3, H, W)
    aovs = _noisy(rng, S, 6, H, W)
    if H * W > 1:
        aovs[max(S - 2, 0), 0:3, : H // 2 + 1, : W // 2 + 1] *= 4   # an AOV alone changes
    main, aovs = _adversarial(main, rng, kind), _adversarial(aovs, rng, kind)
    x = np.concatenate([main, aovs], axis=1)
    valid = (rng.random((S, H, W)) < 0.9).astype(np.uint8)
    acc = Acceptance(device, vector_width=vw)
    w0, cen0, nv0, _ = acc.run(x, valid, cw=3)
    w, cen, nv, conf = acc.run(x, valid, cw=3, joint=True)
    rw, _, _, rconf = joint_acceptance_ref(x.astype(np.float64), valid, cw=3)
    assert np.all(np.isfinite(w)) and np.all((w >= 0) & (w <= 1))
    assert np.all(np.abs(w - rw) <= 2e-4), float(np.abs(w - rw).max())
    assert np.all(np.abs(conf - rconf) <= 1e-5 * S)
    r = (S - 1) // 2
    assert np.array_equal(w[r], w0[r]) and np.all(w <= w0)
    assert np.array_equal(cen, cen0, equal_nan=True) and np.array_equal(nv, nv0)


def test_joint_acceptance_rejects_what_only_an_aov_shows(device):
    """A sample whose AOV jumps (a reflection that moved) while the beauty stays: the beauty's
    tests keep it, the joint acceptance (the beauty's and the AOV's channels tested together)
    drops it; a sample that agrees in every pass keeps its weight (noise-free data, so the
    weights are exact)."""
    S, H, W = 5, 15, 17
    x = np.ones((S, 6, H, W), np.float32)
    x[3, 3:6, 4:11, 4:11] = 3.0          # the AOV alone differs in slot 3
    valid = np.ones((S, H, W), np.uint8)
    w0 = Acceptance(device).run(x, valid, cw=3)[0]
    w = Acceptance(device).run(x, valid, cw=3, joint=True)[0]
    assert np.all(w0 == 1.0)
    assert np.all(w[3, 4:11, 4:11] == 0.0)
    assert np.all(w[[0, 1, 2, 4]] == 1.0)


def test_joint_acceptance_ignores_a_change_below_the_beauty_s_noise(device):
    """An AOV that is black in the centre frame and faintly lit (1e-4 of the beauty's noise)
    in the others: tested alone its flat centre would admit no change at all; tested with the
    beauty it vetoes nothing, and every weight stays the beauty mode's within 1e-3."""
    rng = np.random.default_rng(35)
    S, H, W = 5, 15, 17
    main = _noisy(rng, S, 3, H, W)
    aov = np.full((S, 3, H, W), 1e-5, np.float32)
    aov[2] = 0.0
    x = np.concatenate([main, aov], axis=1)
    valid = np.ones((S, H, W), np.uint8)
    w0 = Acceptance(device).run(x, valid, cw=3)[0]
    w = Acceptance(device).run(x, valid, cw=3, joint=True)[0]
    assert np.all(np.abs(w - w0) <= 1e-3), float(np.abs(w - w0).max())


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


# --------------------------------------------------- the joint distance (--aov-distance)
FLT_MAX = float(np.finfo(np.float32).max)


def _joint_inputs(rng, kind, CW=3, NAOV=2, H=11, W=23):
    """Blend, count and var of a pass and NAOV AOVs, each with its own noise; ``kind`` makes
    the AOVs adversarial (and the main pass too for the scales)."""
    C = CW * (1 + NAOV)
    b = rng.random((C, H, W)).astype(np.float32)
    cnt = rng.integers(1, 6, (C, H, W)).astype(np.float32)
    var = (rng.random((C, H, W)) * 0.05 * b * b).astype(np.float32)
    if kind == "flt_max":   # values and variances near FLT_MAX (var saturated there)
        b[CW:] *= np.float32(3e38)
        var[CW:] = np.minimum(var[CW:].astype(np.float64) * 9e76, FLT_MAX).astype(np.float32)
    elif kind in ("hdr", "tiny"):
        s = np.float32(1e6 if kind == "hdr" else 1e-30)
        b *= s
        var = (var.astype(np.float64) * float(s) ** 2).astype(np.float32)
    else:
        b[CW:] = _adversarial(b[CW:][None], rng, kind)[0]
    return b, cnt, var, tuple(list(range(CW)) * NAOV)


@pytest.mark.parametrize("joint", ["mean", "max"])
@pytest.mark.parametrize("vw,tiles", [(1, False), (16, False), (16, True)])
@pytest.mark.parametrize("kind", ["random", "nonfinite", "zeros", "hdr", "tiny", "flt_max"])
def test_nlm_joint_distance_matches_reference(device, joint, vw, tiles, kind):
    """Every channel (the beauty's too: the weights now see the AOVs) against the float64
    reference's joint distance, within the weights' error times the window's largest value."""
    rng = np.random.default_rng(hash((joint, vw, tiles, kind)) % 2 ** 32)
    b, cnt, var, amap = _joint_inputs(rng, kind)
    st = _stats(b, cnt, var)
    f = NLMFilter(device, vector_width=vw, tiles=tiles, search=3, joint=joint)
    got = f.run(b, st, aov_map=amap)
    want = nlm_ref(st[1], st[0], st[2], search=3, patch=f.patch, k=f.k, firefly=f.firefly,
                   aov_map=amap, joint=joint)
    O = (2 * 3 + 1) ** 2
    _close(got, want, 256 * O * EPS * _spread(b, 3) + TINY)
    assert np.all(np.isfinite(got) | ~np.isfinite(b))   # finite in, finite out (up to FLT_MAX)


def test_nlm_joint_distance_sees_the_aovs(device):
    """A sharp spot only an AOV shows: 'beauty' averages it away, 'max' and 'mean' keep it
    (what the joint distance is for); in every mode the beauty still equals the sum of its
    AOVs (one operator)."""
    H, W = 15, 15
    base = np.ones((3, H, W), np.float32)
    A = 0.5 * base.copy()
    A[:, 7, 7] += 20.0                            # the AOV's spot
    B = base - A                                  # B = beauty - A: the beauty is flat
    full = np.concatenate([A + B, A, B]).astype(np.float32)
    var = np.full(full.shape, 0.01, np.float32)
    st = _stats(full, np.full(full.shape, 5.0, np.float32), var)
    amap = (0, 1, 2) * 2
    peak = {}
    for joint in ("beauty", "mean", "max"):
        got = NLMFilter(device, joint=joint, firefly=0.0).run(full, st, aov_map=amap)
        peak[joint] = got[3, 7, 7] - 0.5
        s = got[3:6].astype(np.float64) + got[6:9]
        assert np.all(np.abs(got[:3] - s) <= LIN * np.abs(s) + LIN * 20), joint
    assert peak["beauty"] < 10.0
    assert peak["max"] > 18.0 and peak["mean"] > 18.0, peak


@pytest.mark.parametrize("vw", [1, 16])
@pytest.mark.parametrize("kind", ["random", "nonfinite", "hdr", "tiny", "flt_max"])
def test_blend_aov_stats_match_reference(device, vw, kind):
    """AOV_STATS: each AOV channel's count and population variance of the samples it took,
    the pass's noise_var below MIN_COUNT; blend and the main channels unchanged by it."""
    rng = np.random.default_rng(hash((vw, kind, 33)) % 2 ** 32)
    S, CW, H, W = 5, 3, 7, 19
    main = _noisy(rng, S, CW, H, W)
    aovs = _noisy(rng, S, 2 * CW, H, W)
    if kind == "flt_max":
        aovs = (aovs.astype(np.float64) * 1.1e38).astype(np.float32)
    else:
        aovs = _adversarial(aovs, rng, kind)
    x = np.concatenate([main, aovs], axis=1)
    weights = rng.random((S, H, W)).astype(np.float32)
    weights[2] = 1.0
    centre = x[2].copy()
    noise_var = (rng.random((3 * CW, H, W)) * 0.01).astype(np.float32)
    amap = tuple(list(range(CW)) * 2)
    tb = TemporalBlend(device, vector_width=vw)
    got, st, _, _ = tb.run_weighted(x, weights, centre, noise_var, aov_map=amap, aov_stats=True)
    plain, st0, _, _ = tb.run_weighted(x, weights, centre, noise_var, aov_map=amap)
    assert np.array_equal(got, plain, equal_nan=True)
    assert np.array_equal(st.var[:CW], st0.var[:CW])
    want, wst, _, _ = blend_weighted_ref(x, weights, centre, noise_var[:CW], aov_map=amap,
                                         aov_stats=True)
    assert np.array_equal(st.count[CW:], wst.count[CW:])
    fin = np.where(np.isfinite(aovs), np.abs(aovs.astype(np.float64)), 0.0).max(axis=0)
    bound = np.minimum(64 * S * EPS * fin * fin, FLT_MAX) + TINY
    assert np.all(np.isfinite(st.var[CW:]))
    assert np.all(np.abs(st.var[CW:] - wst.var[CW:]) <= bound), \
        float(np.max(np.abs(st.var[CW:] - wst.var[CW:]) / bound))


# ------------------------------------------------------------------------------ the pipeline
import dataclasses  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402

import OpenEXR  # noqa: E402

from quieten import exr, synthetic  # noqa: E402
from quieten.frames import FramePattern  # noqa: E402
from quieten.shot.plan import make_plan  # noqa: E402
from quieten.shot.ring import device_bytes  # noqa: E402
from quieten.shot.run import denoise  # noqa: E402
from quieten.presets import apply_preset  # noqa: E402
from quieten.settings import Settings  # noqa: E402

from cycles_crops import crop_shot  # noqa: E402

L = "ViewLayer."
FOUR = [L + n for n in synthetic.LIGHT_AOVS]
SUM = L + "Diffuse"           # constructed: Diffuse Direct + Diffuse Indirect, float32
FRAMES = 5


def _add_sum_layer(pattern, frames, name=SUM, parts=(L + "Diffuse Direct", L + "Diffuse Indirect")):
    """Append a part ``name`` (RGB) = the float32 sum of the ``parts`` layers to each frame."""
    for f in frames:
        path = FramePattern(pattern).path(f)
        src = OpenEXR.File(str(path), separate_channels=True)
        layers = {p.name(): p for p in src.parts}
        tot = {c: sum(layers[n].channels[f"{n}.{c}"].pixels.astype(np.float32) for n in parts)
               for c in "RGB"}
        new = [OpenEXR.Part(p.header, {k: c.pixels for k, c in p.channels.items()}, p.name())
               for p in src.parts]
        hdr = dict(src.parts[0].header)
        new.append(OpenEXR.Part(hdr, {f"{name}.{c}": np.ascontiguousarray(tot[c], np.float32)
                                      for c in "RGB"}, name))
        OpenEXR.File(new).write(str(path))


@pytest.fixture(scope="module")
def aov_shot(tmp_path_factory):
    """32x64, 5 frames, pan, every Cycles layer the scene defines plus the four light passes
    (summing to Combined) and a constructed sum of the two diffuse ones."""
    d = tmp_path_factory.mktemp("aov")
    s = synthetic.make_shot(32, 64, FRAMES, camera="pan", spp=8, seed=16)
    p = s.write(d, "a.####.exr", layout="cycles", guides=True, light_aovs=True,
                reference=False, truth=False)["noisy"]
    _add_sum_layer(p, range(1, FRAMES + 1))
    return p


def _base(shot, out, **kw):
    base = dict(input=str(shot), output=str(out), passes=[L + "Combined"], motion=L + "Vector",
                motion_convention="cycles", ident=L + "Pref",
                light_aovs=FOUR + [SUM])
    return Settings(**{**base, **kw})


def _read(pattern, f, layer):
    return exr.read_exr(FramePattern(pattern).path(f)).get_pass(layer).astype(np.float64)


def _check_linear(out, frames=range(1, FRAMES + 1)):
    for f in frames:
        a, b, c = (_read(out, f, n) for n in (L + "Diffuse Direct", L + "Diffuse Indirect", SUM))
        assert np.all(np.abs(c - (a + b)) <= LIN * (np.abs(a) + np.abs(b)) + TINY), \
            (f, float(np.max(np.abs(c - (a + b)))))
        parts = [_read(out, f, n) for n in FOUR]
        beauty = _read(out, f, L + "Combined")[:3]
        tot = sum(parts)
        scale = sum(np.abs(p) for p in parts)
        assert np.all(np.abs(beauty - tot) <= LIN * scale + TINY), \
            (f, float(np.max(np.abs(beauty - tot))))


def _options():
    return {
        "defaults": {},
        "accept off": {"accept": "off"},
        "bilinear": {"read": "bilinear"},
        "id exact": {"ident": L + "Object Index", "id_mode": "exact"},
        "id distance": {"id_mode": "distance"},
        "no guides": {"guides": []},
        "no spatial": {"spatial": False},
        "demodulate": {"demodulate": L + "Denoising Albedo"},
        "radius 0": {"radius": 0},
        "aov distance mean": {"aov_distance": "mean"},
        "aov distance max": {"aov_distance": "max"},
        "aov distance mean, accept off": {"aov_distance": "mean", "accept": "off"},
        "aov accept joint": {"aov_accept": "joint"},
        "aov accept joint, id exact": {"aov_accept": "joint", "ident": L + "Object Index",
                                       "id_mode": "exact"},
        **{f"preset {n}": {"preset": n} for n in ("fast", "balanced", "quality")},
    }


@pytest.mark.parametrize("option", list(_options()))
def test_denoised_aovs_add_up(option, aov_shot, tmp_path, device):
    kw = _options()[option]
    preset = kw.pop("preset", None) if "preset" in kw else None
    s = apply_preset(_base(aov_shot, tmp_path / "o.####.exr", **kw), preset)
    assert denoise(s, device=device).complete
    _check_linear(tmp_path / "o.####.exr")


@pytest.mark.parametrize("dist", ["beauty", "max"])
def test_main_pass_and_other_layers_are_unchanged_by_aovs(dist, aov_shot, tmp_path, device):
    """With --aov-distance beauty the beauty's bits do not depend on the AOVs (its weights are
    its own); with a joint distance they do (the weights see every pass), within the noise.
    Every layer not denoised keeps its bits."""
    with_, without = tmp_path / "w.####.exr", tmp_path / "n.####.exr"
    denoise(_base(aov_shot, with_, aov_distance=dist), device=device)
    denoise(_base(aov_shot, without, light_aovs=[]), device=device)
    for f in range(1, FRAMES + 1):
        a = OpenEXR.File(str(FramePattern(with_).path(f)), separate_channels=True)
        b = OpenEXR.File(str(FramePattern(without).path(f)), separate_channels=True)
        i = OpenEXR.File(str(FramePattern(aov_shot).path(f)), separate_channels=True)
        for pa, pb, pi in zip(a.parts, b.parts, i.parts):
            for n, ch in pa.channels.items():
                if n.startswith(L + "Combined") and dist == "beauty":
                    assert np.array_equal(ch.pixels, pb.channels[n].pixels), n
                elif n.startswith(L + "Combined"):
                    x, y = ch.pixels.astype(np.float64), pb.channels[n].pixels
                    assert np.all(np.isfinite(x)) and np.mean(np.abs(x - y)) < 0.05 * np.mean(np.abs(y)), n
                elif any(n.startswith(x + ".") for x in FOUR + [SUM]):
                    assert np.array_equal(pb.channels[n].pixels, pi.channels[n].pixels), n
                    assert not np.array_equal(ch.pixels, pi.channels[n].pixels), n
                else:
                    assert np.array_equal(ch.pixels, pi.channels[n].pixels), n


@pytest.mark.parametrize("accept", ["beauty", "joint"])
def test_bands_and_chunks_write_the_whole_runs_bytes(accept, aov_shot, tmp_path, device,
                                                     caplog):
    """The farm contract with light AOVs: bands under --max-memory (which counts every
    co-denoised layer) and chunks write the whole run's bytes, under each --aov-accept."""
    whole, banded, chunks = (tmp_path / f"{n}.####.exr" for n in ("w", "b", "c"))
    s = _base(aov_shot, whole, aov_accept=accept)
    pattern = FramePattern(s.input)
    first = exr.read_exr(pattern.path(1))
    plan, plan0 = make_plan(s, first, pattern.path(1)), make_plan(
        dataclasses.replace(s, light_aovs=[]), first, pattern.path(1))
    ring_slots = 2 * plan.radius + 1
    extra = device_bytes(plan) - device_bytes(plan0)
    # the ring holds each AOV channel in every slot, the stages' buffers at least once more
    assert extra >= 5 * 3 * 4 * plan.height * plan.width * (ring_slots + 1)
    denoise(s, device=device)
    cap = f"{device_bytes(plan) * 0.75 / 2 ** 20:.3f}M"
    with caplog.at_level("INFO", logger="quieten"):
        denoise(dataclasses.replace(s, output=str(banded), max_device_memory=cap), device=device)
    assert "processed in bands" in caplog.text
    for c in ("1-2", "3-5"):
        denoise(dataclasses.replace(s, output=str(chunks), frames=c), device=device)
    for f in range(1, FRAMES + 1):
        w = FramePattern(whole).path(f).read_bytes()
        assert FramePattern(banded).path(f).read_bytes() == w, f
        assert FramePattern(chunks).path(f).read_bytes() == w, f
    _check_linear(banded)


@pytest.mark.parametrize("accept", ["beauty", "joint"])
def test_memory_plan_bounds_what_a_window_with_aovs_allocates(accept, aov_shot, device):
    from memory_plan import allocated_and_planned
    s = _base(aov_shot, "unused.####.exr", aov_accept=accept)
    pattern = FramePattern(s.input)
    plan = make_plan(s, exr.read_exr(pattern.path(1)), pattern.path(1))
    allocated, planned = allocated_and_planned(device, plan, s, pattern, range(1, 5))
    assert allocated <= planned <= 1.05 * allocated + 64 * plan.height * plan.width


def test_toml_and_config_init(aov_shot, tmp_path):
    from quieten.config import apply_config, init_config, load_config
    text = init_config(str(aov_shot))
    assert "light_aovs" in text
    for n in FOUR:
        assert f'"{n}"' in text
    line = next(ln for ln in text.splitlines() if ln.startswith("# light_aovs = ["))
    cfg = tmp_path / "s.toml"
    cfg.write_text(f'[input]\npattern = "{aov_shot}"\n[defaults]\n' + line[2:] + "\n")
    s = apply_config(load_config(cfg), cfg)
    assert s.light_aovs[:4] == FOUR and s.light_aovs[4:] == [SUM]   # in file order


# ------------------------------------------------------------------------------ bad input
def _cli(args, tmp_path):
    out = tmp_path / "bad" / "o.####.exr"
    r = subprocess.run([sys.executable, "-m", "quieten.cli", "denoise", *map(str, args), "-o",
                        str(out)], capture_output=True, text=True, timeout=300)
    written = sorted((tmp_path / "bad").glob("*")) if (tmp_path / "bad").is_dir() else []
    return r, written


@pytest.mark.parametrize("layer,why", [
    (L + "Normal", "normal"), (L + "Vector", "vector"), (L + "Pref", "pref"),
    (L + "Denoising Albedo", "albedo"), (L + "Object Index", "index"),
    (L + "Position", "position")])
def test_non_additive_layer_is_refused(layer, why, aov_shot, tmp_path):
    r, written = _cli([aov_shot, "--light-aov", layer], tmp_path)
    assert r.returncode == 2 and not written
    err = [ln for ln in r.stderr.splitlines() if "error" in ln]
    assert len(err) == 1 and "not a light pass" in err[0] and why in err[0], r.stderr


def test_depth_is_refused(tmp_path):
    from quieten.aovs import non_additive
    for n in ("ViewLayer.Depth", "Z", "depth", "ViewLayer.Mist", "crypto_object00", "N", "P",
              "ViewLayer.AO", "ViewLayer.UV", "ViewLayer.Diffuse Color"):
        assert non_additive(n) is not None, n
    for n in (L + "Diffuse Direct", L + "Glossy Indirect", "diffuse_direct", "specular_indirect",
              "sss_direct", "transmission_indirect", "combineddiffuse", "directdiffuse",
              "C_key_light", "volume_direct", L + "Transmission Direct"):
        assert non_additive(n) is None, n


def _rewrite(pattern, frames, edit):
    for f in frames:
        path = FramePattern(pattern).path(f)
        src = OpenEXR.File(str(path), separate_channels=True)
        parts = []
        for p in src.parts:
            got = edit(p.name(), {k: c.pixels for k, c in p.channels.items()}, dict(p.header))
            if got is not None:
                parts.append(OpenEXR.Part(got[1], got[0], p.name()))
        OpenEXR.File(parts).write(str(path))


@pytest.fixture()
def bad_shot(tmp_path):
    s = synthetic.make_shot(24, 16, 3, camera="pan", spp=8, seed=2)
    return s.write(tmp_path / "in", "b.####.exr", layout="cycles", light_aovs=True,
                   reference=False, truth=False)["noisy"]


DD = L + "Diffuse Direct"


def test_aov_missing_in_a_frame_is_refused_before_anything_is_written(bad_shot, tmp_path):
    _rewrite(bad_shot, [3], lambda n, ch, h: None if n == DD else (ch, h))
    r, written = _cli([bad_shot, "--light-aov", DD], tmp_path)
    assert r.returncode == 2 and not written, r.stderr
    assert "b.0003.exr" in r.stderr and "missing" in r.stderr


def test_aov_of_another_size_is_refused(bad_shot, tmp_path):
    def smaller(n, ch, h):
        if n != DD:
            return ch, h
        (x0, y0), (x1, y1) = h["dataWindow"]
        h["dataWindow"] = (np.array([x0, y0]), np.array([x1 - 2, y1]))
        return {k: np.ascontiguousarray(v[:, :-2]) for k, v in ch.items()}, h
    _rewrite(bad_shot, [1, 2, 3], smaller)
    r, written = _cli([bad_shot, "--light-aov", DD], tmp_path)
    assert r.returncode == 2 and not written, r.stderr
    assert "data window" in r.stderr


def test_aov_in_some_frames_of_another_size_is_refused(bad_shot, tmp_path):
    def smaller(n, ch, h):
        if n != DD:
            return ch, h
        (x0, y0), (x1, y1) = h["dataWindow"]
        h["dataWindow"] = (np.array([x0, y0]), np.array([x1, y1 - 1]))
        return {k: np.ascontiguousarray(v[:-1]) for k, v in ch.items()}, h
    _rewrite(bad_shot, [2], smaller)
    r, written = _cli([bad_shot, "--light-aov", DD], tmp_path)
    assert r.returncode == 2 and not written, r.stderr
    assert "b.0002.exr" in r.stderr and "data window" in r.stderr


@pytest.mark.parametrize("keep", ["RG", "RGBW"])
def test_aov_of_another_channel_count_is_refused(keep, bad_shot, tmp_path):
    def chans(n, ch, h):
        if n != DD:
            return ch, h
        out = {k: v for k, v in ch.items() if k[-1] in keep}
        if "W" in keep:
            out[DD + ".W"] = ch[DD + ".R"]
        return out, h
    _rewrite(bad_shot, [1, 2, 3], chans)
    r, written = _cli([bad_shot, "--light-aov", DD], tmp_path)
    assert r.returncode == 2 and not written, r.stderr
    assert "channels" in r.stderr


@pytest.mark.parametrize("args,words", [
    (["--light-aov", L + "* Nothing"], "matches no layer"),
    (["--light-aov", L + "No Such"], "No Such"),
    (["--light-aov", DD, "--rules", "goddard"], "goddard"),
    (["--light-aov", DD, "--spatial", "goddard"], "goddard"),
    (["--light-aov", DD, "--pass", L + "Combined", "--pass", DD], "also a --pass"),
    (["--light-aov", DD, "--light-aov", DD], "twice"),
])
def test_other_refusals(args, words, bad_shot, tmp_path):
    r, written = _cli([bad_shot, *args], tmp_path)
    assert r.returncode == 2 and not written, r.stderr
    assert words in r.stderr, r.stderr


def test_independent_passes_do_not_add_up(aov_shot, tmp_path, device):
    """The bound above is not met by chance: denoising the same layers as passes of their own
    (--pass, each with its own statistics, today's behaviour, unchanged) breaks it by orders of
    magnitude."""
    out = tmp_path / "p.####.exr"
    s = _base(aov_shot, out, light_aovs=[],
              passes=[L + "Diffuse Direct", L + "Diffuse Indirect", SUM], frames="3")
    assert denoise(s, device=device).complete
    a, b, c = (_read(out, 3, n) for n in (L + "Diffuse Direct", L + "Diffuse Indirect", SUM))
    rel = np.abs(c - (a + b)) / (np.abs(a) + np.abs(b) + TINY)
    assert rel.max() > 1000 * LIN, rel.max()


# ------------------------------------------------------------------------------ real renders
@pytest.mark.parametrize("name", ["fast_object", "dynamic_light"])
def test_cycles_crop_constructed_sum_of_the_four_light_passes(name, shared_data, tmp_path,
                                                             device):
    """On real renders (their Combined is the light passes times the colour passes, which were
    dropped, so the beauty cannot be rebuilt: the linearity is tested on a constructed layer,
    the float32 sum of the four light passes, co-denoised with them)."""
    src = shared_data / "cycles" / name / "noisy_016spp" / f"{name}.####.exr"
    if not FramePattern(src).existing_frames():
        pytest.skip(f"{src} not found")
    shot = tmp_path / "crop" / "c.####.exr"
    frames = range(3, 8)
    # half channels widened to float (exact): half would round the denoised AOVs by 2^-11, far
    # above the operator's float32 rounding that this test bounds
    crop_shot(src, shot, frames, 140, 70, 48, 40, widen_half=True)
    total = L + "Light Sum"
    _add_sum_layer(shot, frames, total, FOUR)
    out = tmp_path / "o.####.exr"
    s = Settings(input=str(shot), output=str(out), passes=[L + "Combined"], motion=L + "Vector",
                 motion_convention="cycles", ident=L + "Pref", shot_range="3-7",
                 light_aovs=[L + "* Direct", L + "* Indirect", total])
    assert denoise(s, device=device).complete
    for f in frames:
        parts = [_read(out, f, n) for n in FOUR]
        got = _read(out, f, total)
        tot, scale = sum(parts), sum(np.abs(p) for p in parts)
        assert np.all(np.abs(got - tot) <= LIN * scale + TINY), float(np.max(np.abs(got - tot)))
        assert not np.array_equal(parts[0], _read(shot, f, FOUR[0]))   # really denoised


@pytest.mark.parametrize("renderer,attrs,layers,light", [
    ("Arnold", {"arnold/version": "7.2"},
     {"": "RGBA", "diffuse_direct": "RGB", "diffuse_indirect": "RGB", "specular_direct": "RGB",
      "specular_indirect": "RGB", "sss_direct": "RGB", "transmission_indirect": "RGB",
      "diffuse_albedo": "RGB", "N": "XYZ", "P": "XYZ", "Z": "Z", "emission": "RGB"},
     ["diffuse_direct", "diffuse_indirect", "specular_direct", "specular_indirect",
      "sss_direct", "transmission_indirect"]),
    ("Karma", {"karma:version": "20.5"},
     {"C": "RGBA", "directdiffuse": "RGB", "indirectdiffuse": "RGB",
      "combinedglossyreflection": "RGB", "albedo": "RGB", "N": "XYZ", "P": "XYZ"},
     ["directdiffuse", "indirectdiffuse", "combinedglossyreflection"]),
])
def test_config_init_proposes_arnold_and_karma_light_passes(renderer, attrs, layers, light,
                                                            tmp_path):
    from quieten.config import init_config
    H, W = 4, 6
    ch = {}
    for layer, comps in layers.items():
        for c in comps:
            ch[f"{layer}.{c}" if layer else c] = np.full((H, W), 0.5, np.float32)
    path = tmp_path / "r.0001.exr"
    synthetic._write_exr(path, [("", ch)], attrs)
    text = init_config(str(path))
    # (quieten.recognition names the renderer from header keys and channel hints; Karma's
    # directdiffuse is also a RenderMan hint, so only the proposal is asserted here)
    line = next(ln for ln in text.splitlines() if ln.startswith("# light_aovs = ["))
    import tomllib
    assert sorted(tomllib.loads(line[2:])["light_aovs"]) == sorted(light)   # file order


def test_oidn_finisher_bypasses_the_aovs(aov_shot, tmp_path, device, caplog):
    """--finish oidn is not linear: the AOVs keep the stages' result (bit for bit as without the
    finisher, so still composable among themselves), the beauty is finished, and the log says
    so. Under --spatial auto stage 4 is off before OIDN, so the AOVs are the temporal blend;
    with --spatial nlm they are stage 4's."""
    pytest.importorskip("pyoidn")
    fin, plain = tmp_path / "f.####.exr", tmp_path / "p.####.exr"
    with caplog.at_level("WARNING", logger="quieten"):
        denoise(_base(aov_shot, fin, finish="oidn", frames="3"), device=device)
    assert "bypass" in caplog.text
    denoise(_base(aov_shot, plain, frames="3", spatial=False), device=device)
    for n in FOUR + [SUM]:
        assert np.array_equal(_read(fin, 3, n), _read(plain, 3, n)), n
    assert not np.array_equal(_read(fin, 3, L + "Combined"), _read(plain, 3, L + "Combined"))
    fin4, plain4 = tmp_path / "f4.####.exr", tmp_path / "p4.####.exr"
    denoise(_base(aov_shot, fin4, finish="oidn", frames="3", spatial_filter="nlm"), device=device)
    denoise(_base(aov_shot, plain4, frames="3"), device=device)
    for n in FOUR + [SUM]:
        assert np.array_equal(_read(fin4, 3, n), _read(plain4, 3, n)), n


def _highlight_shot(d, frames=5, H=40, W=48):
    """A static shot whose beauty (Combined) is a smooth ramp and whose light pass Glossy Direct
    carries a small sharp highlight (3x3, peak HL over 0.05) the beauty does not show (as in
    Cycles, where Combined is not the plain sum of the light passes); Diffuse Direct is the
    ramp's share. Independent noise per frame, layer and pixel, ~10 % of each value."""
    rng = np.random.default_rng(33)
    yy, xx = np.mgrid[0:H, 0:W]
    ramp = 0.3 + 0.4 * xx / W
    spec = np.full((H, W), 0.05)
    spec[18:21, 22:25] += HL
    clean = {"Combined": ramp, "Diffuse Direct": 0.6 * ramp, "Glossy Direct": spec}
    for f in range(1, frames + 1):
        ch = {}
        for layer, v in clean.items():
            for c in "RGB":
                n = v * (1 + 0.1 * rng.standard_normal((H, W)))
                ch[f"{L}{layer}.{c}"] = n.astype(np.float32)
        synthetic._write_exr(d / f"h.{f:04d}.exr", [("", ch)], {})
    return d / "h.####.exr", clean


HL = 2.0   # the highlight's height over its pass's background


@pytest.mark.parametrize("dist", ["max", "beauty"])
def test_a_highlight_only_one_pass_shows_is_kept(dist, tmp_path, device):
    """Co-denoised with --aov-distance max, the highlight of Glossy Direct keeps its peak
    within 10 % (the weights see that pass, normalised by its own noise); with the beauty's
    distance alone (the default) it is averaged away, which is what max is for."""
    shot, clean = _highlight_shot(tmp_path)
    out = tmp_path / "o.####.exr"
    assert denoise(Settings(input=str(shot), output=str(out), passes=[L + "Combined"],
                            light_aovs=[L + "Diffuse Direct", L + "Glossy Direct"],
                            aov_distance=dist), device=device).complete
    for f in (2, 3, 4):
        g = _read(out, f, L + "Glossy Direct")
        peak = g[:, 18:21, 22:25].mean() - 0.05
        if dist == "beauty":
            assert peak < 0.9 * HL, peak
        else:
            assert abs(peak - HL) <= 0.1 * HL, peak
        parts = _read(out, f, L + "Diffuse Direct") + g
        assert np.all(np.isfinite(parts))


def _pass_light_change_shot(d, frames=5, H=24, W=32):
    """A static shot whose beauty stays a smooth ramp while Glossy Direct doubles from frame
    3 on (a light that only that pass shows: Combined is not the plain sum of the light
    passes in Cycles); Diffuse Direct is the ramp's share. Noise ~10 % of each value."""
    rng = np.random.default_rng(34)
    xx = np.mgrid[0:H, 0:W][1]
    ramp = 0.3 + 0.4 * xx / W
    for f in range(1, frames + 1):
        clean = {"Combined": ramp, "Diffuse Direct": 0.6 * ramp,
                 "Glossy Direct": np.full((H, W), GLOSS * (2.0 if f >= 3 else 1.0))}
        ch = {f"{L}{layer}.{c}": (v * (1 + 0.1 * rng.standard_normal((H, W)))).astype(np.float32)
              for layer, v in clean.items() for c in "RGB"}
        synthetic._write_exr(d / f"c.{f:04d}.exr", [("", ch)], {})
    return d / "c.####.exr"


GLOSS = 0.2   # Glossy Direct before its light change (twice that from frame 3)


@pytest.mark.parametrize("accept", ["joint", "beauty"])
def test_a_light_change_only_one_pass_shows_is_not_blended_in(accept, tmp_path, device):
    """Frame 3 (window 1-5, its light on from frame 3) without stage 4: under --aov-accept
    joint, the tests on the beauty with Glossy Direct drop frames 1-2 and Glossy Direct keeps
    its level within 5 %; under
    the beauty's acceptance (which sees no change) their dimmer samples pull it down by
    more than 10 %. The sum of the two passes stays that of their denoised values."""
    shot = _pass_light_change_shot(tmp_path)
    out = tmp_path / "o.####.exr"
    assert denoise(Settings(input=str(shot), output=str(out), passes=[L + "Combined"],
                            light_aovs=[L + "Diffuse Direct", L + "Glossy Direct"],
                            aov_accept=accept, spatial=False, frames="3"),
                   device=device).complete
    level = _read(out, 3, L + "Glossy Direct").mean() / (2 * GLOSS)
    if accept == "joint":
        assert abs(level - 1) <= 0.05, level
    else:
        assert level < 0.9, level
