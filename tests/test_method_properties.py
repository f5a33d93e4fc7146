"""Properties the method has by its formulas, per stage and for the whole pipeline.

What each test asserts, precisely:
- static: a shot whose frames are identical and noiseless (zero motion) comes back unchanged,
  bit for bit: every stage's samples agree, so the blend is the value, the variance is 0 and
  stage 4 passes the pixel through.
- scale: multiplying the input by 2^k multiplies the output by 2^k (relative error <= 1e-6,
  a few float32 ulp), where the formulas are scale-free: stage 2b's weights (ratios of
  squares: bit-identical), stage 3, stage 4 in gentle mode and the whole pipeline in gentle
  mode. The aggressive blur B = ((mu_j - mu_i)(C_j - C_i))^2 / sigma_j^2 carries value^2 and
  is not scale-free, so it is not asserted.
- translate: a shot translated by whole pixels gives the translated output, bit for bit, on the
  pixels farther from the borders than the stages' reach.
- identifier: a sample whose identifier differs from the source pixel's never contributes:
  whatever value it holds, the output is the same bits (and it does change when the identifier
  is made to match, so the test is not vacuous). Per stage: the gather's samples at a rejected
  position; stages 2b, 3 and 4: samples whose mask is 0.
- variance: stage 3's variance is the population variance V of the counted samples; adding a
  counted sample x to n samples of mean m gives n/(n+1) (V + (x - m)^2 / (n+1)), which is <= V
  exactly when (x - m)^2 <= (n+1)/n V. Asserted both ways (with a 1 % margin around the
  boundary). So adding samples never raises the variance when they lie within that band, e.g.
  at the mean, and can when they lie outside it. Stage 2b's spatial noise variance depends on
  the centre frame only: adding accepted temporal samples leaves it unchanged, bit for bit;
  with every weight 1 its effective sample count is the number of accepted samples.
"""
import dataclasses

import numpy as np
import pytest

from quieten import exr, synthetic
from quieten.frames import FramePattern
from quieten.shot.run import denoise
from quieten.settings import Settings
from quieten.stages.backward_vectors import BackwardVectors
from quieten.stages.acceptance import Acceptance
from quieten.stages.spatial_filter import SpatialFilter
from quieten.stages.temporal_blend import TemporalBlend
from quieten.stages.temporal_gather import TemporalGather

S, C, H, W = 5, 3, 20, 27


def _frames(rng, noise=0.1):
    yy, xx = np.mgrid[0:H, 0:W]
    clean = 0.5 + 0.3 * np.sin(0.45 * xx + 0.2 * yy) * np.cos(0.3 * yy)
    x = clean[None, None] * (1 + noise * rng.standard_normal((S, C, H, W)))
    return np.abs(x).astype(np.float32) + np.float32(0.01)


def _stats_array(st):
    return np.stack(list(st))


def _stages(device, x, valid, *, mode="gentle"):
    """Stages 2b, 3 (weighted) and 4 on gathered samples: -> dict of outputs."""
    w, centre, nv, conf = Acceptance(device).run(x, valid)
    blend, st, acc, xs = TemporalBlend(device).run_weighted(x, w, centre, nv)
    out = SpatialFilter(device, blur_mode=mode, texture=3.0).run(xs, acc, st, blend)
    return {"weights": w, "noise_var": nv, "conf": conf, "blend": blend,
            "stats": _stats_array(st), "out": out}


# ---------------------------------------------------------------- static, noiseless
def test_static_noiseless_per_stage(device):
    x = np.repeat(_frames(np.random.default_rng(0), noise=0.0)[:1], S, axis=0)
    ones = np.ones((S, H, W), np.uint8)
    fwd = np.zeros((2, H, W), np.float32)
    b, bv = BackwardVectors(device).run(fwd)
    assert (b == 0).all() and bv.all()
    vec = np.zeros((S, 2, H, W), np.float32)
    pref = np.zeros((S, 3, H, W), np.float32)
    g, gv = TemporalGather(device).run(x, np.ones(S, bool), vec, None, vec, None, pref)
    assert gv.all() and (g == x).all()
    r = _stages(device, x, ones)
    assert (r["weights"] == 1).all() and (r["conf"] == S).all()
    assert (r["blend"] == x[0]).all() and (r["stats"][2] == 0).all()
    assert (r["out"] == x[0]).all()
    blend, st = TemporalBlend(device).run(x, ones)                    # unweighted blend too
    assert (blend == x[0]).all() and (st.mean == x[0]).all()
    assert (SpatialFilter(device).run(x, ones, st) == x[0]).all()     # aggressive as well


def _write(tmp_path, name, shot):
    return shot.write(tmp_path / name, f"{name}.####.exr", layout="simple", reference=False,
                      truth=False)["noisy"]


def _denoise(tmp_path, name, shot, device, **kw):
    src = _write(tmp_path, name, shot)
    out = tmp_path / name / "out.####.exr"
    res = denoise(Settings(input=str(src), output=str(out), ident="Pref", motion="motion", **kw),
                  device=device)
    assert res.complete
    return np.stack([exr.read_exr(FramePattern(out).path(f)).get_pass("")[:3]
                     for f in res.written])


@pytest.fixture(scope="module")
def pan():
    return synthetic.make_shot(52, 34, 5, camera="pan", spp=8, seed=7)


def test_static_noiseless_whole_pipeline(tmp_path, device, pan):
    n = pan.frames
    still = dataclasses.replace(
        pan, clean=np.repeat(pan.clean[:1], n, 0), noisy=np.repeat(pan.clean[:1], n, 0),
        forward=np.zeros_like(pan.forward), pref=np.repeat(pan.pref[:1], n, 0),
        object_id=np.repeat(pan.object_id[:1], n, 0))
    got = _denoise(tmp_path, "still", still, device)
    assert (got == pan.clean[:1]).all()


# ---------------------------------------------------------------- scaling by 2^k
@pytest.mark.parametrize("k", [-3, 5])
def test_scale_per_stage(device, k):
    rng = np.random.default_rng(1)
    x = _frames(rng)
    valid = (rng.random((S, H, W)) > 0.15).astype(np.uint8)
    valid[2] = 1
    a, b = _stages(device, x, valid), _stages(device, np.ldexp(x, k), valid)
    assert (a["weights"] == b["weights"]).all() and (a["conf"] == b["conf"]).all()
    np.testing.assert_allclose(b["noise_var"], np.ldexp(a["noise_var"], 2 * k), rtol=1e-6)
    np.testing.assert_allclose(b["blend"], np.ldexp(a["blend"], k), rtol=1e-6)
    np.testing.assert_allclose(b["stats"][[1, 3, 4]], np.ldexp(a["stats"][[1, 3, 4]], k), rtol=1e-6)
    np.testing.assert_allclose(b["stats"][2], np.ldexp(a["stats"][2], 2 * k), rtol=1e-6)
    np.testing.assert_allclose(b["out"], np.ldexp(a["out"], k), rtol=1e-6)
    assert np.abs(a["out"] - a["blend"]).max() > 1e-4        # stage 4 acted


def test_scale_whole_pipeline(tmp_path, device, pan):
    a = _denoise(tmp_path, "one", pan, device, blur_mode="gentle")
    b = _denoise(tmp_path, "eight", dataclasses.replace(pan, noisy=np.ldexp(pan.noisy, 3)),
                 device, blur_mode="gentle")
    np.testing.assert_allclose(b, np.ldexp(a, 3), rtol=1e-6)


# ---------------------------------------------------------------- translation
def test_translate_per_stage(device):
    rng = np.random.default_rng(2)
    big = _frames(rng)
    valid = (rng.random((S, H, W)) > 0.15).astype(np.uint8)
    valid[2] = 1
    dy, dx, M = 2, 5, 7            # M: stage 2b's box (3, + 1 for its noise pairs) + stage 4's R 3
    h, w = H - dy, W - dx
    a = _stages(device, big[..., :h, :w], valid[..., :h, :w], mode="aggressive")
    b = _stages(device, big[..., dy:, dx:], valid[..., dy:, dx:], mode="aggressive")
    for key in a:
        inner_a = a[key][..., dy + M:h - M, dx + M:w - M]
        inner_b = b[key][..., M:h - dy - M, M:w - dx - M]
        assert inner_a.size and (inner_a == inner_b).all(), key
    # stage 1 and 2 on a moving field
    F = (np.round(rng.uniform(-1.5, 1.5, (2, H, W)) * 8) / 8).astype(np.float32)
    m = 3
    ba, va = BackwardVectors(device).run(F[:, :h, :w])
    bb, vb = BackwardVectors(device).run(F[:, dy:, dx:])
    sa, sb = (slice(None), slice(dy + m, h - m), slice(dx + m, w - m)), \
        (slice(None), slice(m, h - dy - m), slice(m, w - dx - m))
    assert (ba[sa] == bb[sb]).all() and (va[sa[1:]] == vb[sb[1:]]).all()
    vec = np.repeat(F[None], S, 0)
    pref = np.zeros((S, 3, H, W), np.float32)
    pref[:, 0] = rng.choice([0.0, 1.0], (S, H, W))
    ga, gva = TemporalGather(device).run(big[..., :h, :w], np.ones(S, bool), vec[..., :h, :w],
                                         None, -vec[..., :h, :w], None, pref[..., :h, :w])
    gb, gvb = TemporalGather(device).run(big[..., dy:, dx:], np.ones(S, bool), vec[..., dy:, dx:],
                                         None, -vec[..., dy:, dx:], None, pref[..., dy:, dx:])
    m = 2 * 2 + 1                  # two steps of at most 1.5 px, rounded
    assert (ga[..., dy + m:h - m, dx + m:w - m] == gb[..., m:h - dy - m, m:w - dx - m]).all()
    assert (gva[..., dy + m:h - m, dx + m:w - m] == gvb[..., m:h - dy - m, m:w - dx - m]).all()


def test_translate_whole_pipeline(tmp_path, device):
    dy, dx, M = 3, 6, 14    # M: gather reach (2 frames x ~1.5 px) + stage 2b box + stage 4 window
    big = synthetic.make_shot(52 + dx, 34 + dy, 5, camera="pan", spp=8, seed=8)
    h, w = 34, 52

    def crop(y0, x0):
        c = lambda a: np.ascontiguousarray(a[..., y0:y0 + h, x0:x0 + w])
        return dataclasses.replace(big, clean=c(big.clean), noisy=c(big.noisy),
                                   forward=c(big.forward), backward=c(big.backward),
                                   forward_valid=c(big.forward_valid),
                                   backward_valid=c(big.backward_valid), pref=c(big.pref),
                                   object_id=c(big.object_id))
    a = _denoise(tmp_path, "a", crop(0, 0), device)
    b = _denoise(tmp_path, "b", crop(dy, dx), device)
    inner_a = a[..., dy + M:h - M, dx + M:w - M]
    assert inner_a.size and (inner_a == b[..., M:h - dy - M, M:w - dx - M]).all()


# ---------------------------------------------------------------- identifiers
def test_other_identifier_never_contributes_gather(device):
    rng = np.random.default_rng(3)
    x = _frames(rng)
    vec = np.full((S, 2, H, W), 0.75, np.float32)
    pref = np.zeros((S, 3, H, W), np.float32)
    pref[1:4, 0, 6:12, 8:16] = 1.0                 # another surface in frames t-1..t+1
    pref[2] = 0.0                                  # ... but not in the centre frame
    outs = []
    for fill in (np.float32(-1e30), np.float32(np.nan), np.float32(7.0)):
        y = x.copy()
        y[np.broadcast_to(pref[:, :1] == 1.0, y.shape)] = fill
        outs.append(TemporalGather(device).run(y, np.ones(S, bool), vec, None, -vec, None, pref))
    for g, gv in outs[1:]:
        assert (gv == outs[0][1]).all() and np.array_equal(g, outs[0][0], equal_nan=False)
    assert 0 < outs[0][1][3].mean() < 1          # some chains were cut, some were not


@pytest.mark.parametrize("fill", [np.nan, 1e30, -5.0])
def test_masked_sample_never_contributes_stages(device, fill):
    rng = np.random.default_rng(4)
    x = _frames(rng)
    valid = (rng.random((S, H, W)) > 0.3).astype(np.uint8)
    valid[2] = 1
    y = x.copy()
    y[np.broadcast_to(valid[:, None] == 0, y.shape)] = fill
    a, b = _stages(device, x, valid, mode="aggressive"), _stages(device, y, valid, mode="aggressive")
    for key in a:
        assert (a[key] == b[key]).all(), key
    ba, sa = TemporalBlend(device).run(x, valid)
    bb, sb = TemporalBlend(device).run(y, valid)
    assert (ba == bb).all() and (_stats_array(sa) == _stats_array(sb)).all()


def test_other_identifier_never_contributes_whole_pipeline(tmp_path, device, pan):
    n = pan.frames
    still = dataclasses.replace(pan, forward=np.zeros_like(pan.forward),
                                pref=np.repeat(pan.pref[:1], n, 0))
    patch = (slice(None), slice(8, 20), slice(14, 34))
    outs = []
    for name, moved, value in (("g1", True, 40.0), ("g2", True, 0.001), ("g3", False, 40.0)):
        pref, noisy = still.pref.copy(), still.noisy.copy()
        for f in (1, 3):                            # frames 2 and 4 around frame 3
            if moved:
                pref[f][patch] += 10.0              # another surface (threshold 0.05)
            noisy[f][patch] = value
        outs.append(_denoise(tmp_path, name, dataclasses.replace(still, pref=pref, noisy=noisy),
                             device, frames="3"))
    assert (outs[0] == outs[1]).all()
    assert not (outs[0] == outs[2]).all()           # with the same identifier it does count


# ---------------------------------------------------------------- variance
def test_variance_when_a_sample_is_added(device):
    rng = np.random.default_rng(5)
    x = _frames(rng, noise=0.3)
    valid = np.ones((S, H, W), np.uint8)
    valid[0] = 0                                   # slot 0 is the sample added
    _, before = TemporalBlend(device).run(x, valid)
    _, after = TemporalBlend(device).run(x, np.ones_like(valid))
    n = before.count.astype(np.float64)
    d2 = (x[0].astype(np.float64) - before.mean) ** 2
    bound = (n + 1) / n * before.var
    inside, outside = d2 < 0.99 * bound, d2 > 1.01 * bound
    assert inside.any() and outside.any()
    assert (after.var[inside] <= before.var[inside]).all()
    assert (after.var[outside] > before.var[outside]).all()
    # at the mean exactly (the bound's easiest case): never raised
    y = x.copy()
    y[0] = before.mean
    _, at_mean = TemporalBlend(device).run(y, np.ones_like(valid))
    assert (at_mean.var <= before.var * (1 + 1e-6)).all()


def test_acceptance_noise_and_count_when_samples_are_added(device):
    x = np.repeat(_frames(np.random.default_rng(6))[:1], S, axis=0)
    prev = None
    for k in range(1, S + 1):
        valid = np.zeros((S, H, W), np.uint8)
        valid[2] = 1
        valid[[s for s in range(S) if s != 2][:k - 1]] = 1
        w, _, nv, conf = Acceptance(device).run(x, valid)
        assert (conf == k).all() and (w[valid == 1] == 1).all()
        if prev is not None:
            assert (nv == prev).all()
        prev = nv


def test_other_identifier_never_contributes_backward_vectors(device):
    rng = np.random.default_rng(7)
    F = rng.uniform(-1.5, 1.5, (2, H, W)).astype(np.float32)
    ident_cur = np.zeros((3, H, W), np.float32)
    ident_prev = ident_cur.copy()
    patch = (slice(None), slice(5, 12), slice(6, 17))
    ident_prev[0][patch[1:]] = 1.0                 # a surface frame t does not have
    outs = []
    for seed in (8, 9):
        G = F.copy()
        G[patch] = np.random.default_rng(seed).uniform(-3, 3, G[patch].shape)
        outs.append((BackwardVectors(device).run(G, ident_prev, ident_cur),
                     BackwardVectors(device).run(G, ident_cur, ident_cur)))
    (a, va), (b, vb) = outs[0][0], outs[1][0]
    assert (a == b).all() and (va == vb).all()
    (c, _), (d, _) = outs[0][1], outs[1][1]
    assert not (c == d).all()                      # with the identifier matching they count
