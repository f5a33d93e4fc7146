"""Stage 2b (kernels/acceptance.cl) and stage 3's weighted mode vs their float64 references.

Bounds (eps = float32 epsilon 2^-23):
  * weights: |d| <= 2e-4 on O(1) data. The box statistics are sums of <= 49 float32 terms,
    taken as 7 row sums of 7 (relative error <= 49 eps ~ 6e-6 of each sum), a box's squared
    deviations as its sum of squares less n mean^2 (relative error ~ eps (n + n m^2 / var): a
    few 1e-6 where a weight is not ~0, which needs n m^2 / var below ~3 kappa^2); z^2 and the consistency ratio carry that
    relative error, and exp(-q^4/2) has |d/dq^2| <= 1.1, so a weight moves by <= ~1e-5 q^2,
    and weights are ~0 once q^2 exceeds ~3. The structure ratio q = v / (2 nvY) carries the
    error of two such sums, and exp(-(q/3)^2/2) has |d/dq| <= 0.21: <= ~3e-6 q, ~0 past q ~ 10.
    2e-4 leaves room for the cancellation in d = Ys - Yr.
  * centre: |d| <= S eps max|v| (a mean of <= S-1 samples, each addition rounding once).
  * noise_var: relative 1e-5 + FLT_MIN (means of <= 49 squared differences).
  * confidence: |d| <= 1e-5 S (sums of S weights that agree to the above).
  * accept masks may differ only where the reference weight is within the weight bound of 1/2.
Adversarial inputs (HDR 1e-30..1e6, zeros, NaN/Inf, half-rounded, constant) assert the NaN
policy exactly (a non-finite sample gets weight 0, outputs finite, weights in [0, 1]).
"""
import numpy as np
import pytest

from quieten.reference import acceptance as ref
from quieten.reference.temporal_blend import temporal_blend_weighted
from quieten.reference.temporal_gather import ident_footprint
from quieten.stages.acceptance import Acceptance
from quieten.stages.temporal_blend import TemporalBlend

EPS = float(np.finfo(np.float32).eps)
TINY = float(np.finfo(np.float32).tiny)


def _run(device, x, valid, score=None, ident=None):
    """Both widths against the reference: returns the default (VW=16) build's outputs after
    checking them against the VW=1 build of the same body: the same operations per lane,
    so the same bits except the vector exp (weights within 4 float32 eps, confidence within
    16 eps x S of their size)."""
    x = np.asarray(x, np.float32)
    valid = np.asarray(valid, np.uint8)
    k = Acceptance(device).run(x, valid, score, ident)
    s1 = Acceptance(device, vector_width=1).run(x, valid, score, ident)
    np.testing.assert_allclose(k[0], s1[0], rtol=0, atol=4 * EPS)
    np.testing.assert_array_equal(k[1].view(np.uint32), s1[1].view(np.uint32))   # centre
    np.testing.assert_array_equal(k[2].view(np.uint32), s1[2].view(np.uint32))   # noise_var
    np.testing.assert_allclose(k[3], s1[3], rtol=16 * EPS * x.shape[0], atol=16 * EPS)
    foot = None if ident is None else ident_footprint(ident.astype(np.float64))
    r = ref.acceptance(x.astype(np.float64), valid,
                           None if score is None else score.astype(np.float64), foot)
    return k, r


def _close(device, x, valid, score=None, ident=None, wbound=2e-4):
    (kw, kc, kn, kf), (rw, rc, rn, rf) = _run(device, x, valid, score, ident)
    S = x.shape[0]
    assert np.all(np.abs(kw - rw) <= wbound), np.abs(kw - rw).max()
    vmax = np.nanmax(np.where(np.isfinite(x), np.abs(x), 0.0), axis=0)
    assert np.all(np.abs(kc - rc) <= S * EPS * vmax + TINY)
    assert np.all(np.abs(kn - rn) <= 1e-5 * np.abs(rn) + TINY)
    assert np.all(np.abs(kf - rf) <= 1e-5 * S)
    return kw, rw


@pytest.mark.parametrize("shape", [(5, 3, 13, 17), (5, 3, 1, 1), (3, 1, 1, 9), (7, 3, 6, 1),
                                   (5, 2, 11, 8), (1, 3, 13, 17), (1, 1, 1, 1)])
def test_random_matches_reference(device, shape):
    rng = np.random.default_rng(sum(shape))
    S, C, H, W = shape
    x = rng.normal(1.0, 0.3, shape)
    x[0] += 1.5                       # a light change in the first slot
    valid = (rng.random((S, H, W)) > 0.25).astype(np.uint8)
    valid[(S - 1) // 2] = 1
    score = (rng.random((S, H, W)) * 0.02).astype(np.float32)
    ident = rng.random((3, H, W)).astype(np.float32)
    _close(device, x, valid, score, ident)
    if (S, C) in ((5, 3), (1, 3)):    # no identifier: no registration weight (HAS_REG 0); its
        _close(device, x, valid)      # other (S, C) would be two more builds each, the cost


def test_light_change_rejected_steady_kept(device):
    """Slot 0 is 10 sigma brighter (a light jump), slot 1 darker by 10 sigma, slots 3-4 steady."""
    rng = np.random.default_rng(7)
    S, C, H, W = 5, 3, 24, 24
    clean = rng.random((C, H, W)) * 0.5 + 0.5
    x = clean[None] + rng.normal(0, 0.05, (S, C, H, W))
    x[0] += 0.5
    x[1] -= 0.5
    valid = np.ones((S, H, W), np.uint8)
    kw, rw = _close(device, x, valid)
    assert kw[0].max() < 0.01 and kw[1].max() < 0.01
    assert (kw[3] >= 0.5).mean() > 0.9 and (kw[4] >= 0.5).mean() > 0.9
    assert np.all(kw[2] == 1.0)


def test_nan_policy(device):
    rng = np.random.default_rng(3)
    S, C, H, W = 5, 3, 9, 10
    x = rng.normal(1.0, 0.1, (S, C, H, W)).astype(np.float32)
    x[0, 1, 2, 3] = np.nan
    x[4, 0, 5, 5] = np.inf
    x[2, 2, 4, 4] = np.nan            # centre non-finite: repaired from slots 0, 1, 3, 4
    x[:, 0, 7, 7] = np.nan            # every sample non-finite: centre 0, weight 0
    valid = np.ones((S, H, W), np.uint8)
    (kw, kc, kn, kf), (rw, rc, rn, rf) = _run(device, x, valid)
    for w in (kw, rw):
        assert w[0, 2, 3] == 0 and w[4, 5, 5] == 0 and w[2, 7, 7] == 0
        assert w[2, 4, 4] == 1
    want = x[[0, 1, 3, 4], :, 4, 4].astype(np.float64).mean(0)
    assert np.allclose(kc[:, 4, 4], want, rtol=4 * EPS) and np.allclose(rc[:, 4, 4], want)
    assert np.all(kc[:, 7, 7] == 0)
    for a in (kw, kc, kn, kf):
        assert np.all(np.isfinite(a))


def test_adversarial_finite_and_bounded(any_device):
    rng = np.random.default_rng(11)
    S, C, H, W = 5, 3, 12, 15
    mags = 10.0 ** rng.uniform(-30, 6, (S, C, H, W))
    x = (mags * rng.random((S, C, H, W))).astype(np.float32)
    x[:, :, :3] = 0.0                             # all-zero rows
    x[:, :, 3:5, :4] = 2.5                        # zero variance
    x[1, 0, 6, 6] = -np.inf
    x = np.where(rng.random(x.shape) < 0.5, np.minimum(x, 6e4).astype(np.float16).astype(np.float32), x)
    valid = (rng.random((S, H, W)) > 0.3).astype(np.uint8)
    valid[2] = 1
    (kw, kc, kn, kf), (rw, rc, rn, rf) = _run(any_device, x, valid)
    for w in (kw, rw):
        assert np.all((w >= 0) & (w <= 1))
    for a in (kw, kc, kn, kf):
        assert np.all(np.isfinite(a))
    assert kw[1, 6, 6] == 0 and rw[1, 6, 6] == 0
    agree = np.abs(kw - rw) <= 2e-4               # HDR cancellation may move a few steep weights
    assert agree.mean() > 0.95, agree.mean()
    assert np.all(np.abs(kc - rc) <= S * EPS * np.abs(rc) + TINY)


def test_luminance_overflow_stays_local(any_device):
    """Channels near FLT_MAX whose mean overflows float32 (luminance +inf, usable: every channel
    is finite): in the centre frame (the noise estimate's rare tap-by-tap path, row exponent
    +inf) and in slot 0 (its box's largest |d| not finite: weight 0). Outputs stay finite and
    in range, and weights whose boxes (radius 3; the noise pairs reach one pixel further) miss
    those pixels are the bits of the same frames without them."""
    rng = np.random.default_rng(12)
    S, C, H, W = 5, 3, 16, 21
    x = rng.normal(1.0, 0.2, (S, C, H, W)).astype(np.float32)
    valid = np.ones((S, H, W), np.uint8)
    sw = Acceptance(any_device)
    w0, c0, n0, f0 = sw.run(x, valid)
    big = x.copy()
    big[2, :, 4, 5] = 3e38            # the centre frame
    big[0, :, 11, 15] = 3e38          # slot 0
    w1, c1, n1, f1 = sw.run(big, valid)
    for a in (w1, c1, n1, f1):
        assert np.all(np.isfinite(a))
    assert np.all((w1 >= 0) & (w1 <= 1))
    assert np.all(w1[0, 8:15, 12:19] == 0)          # slot 0's boxes holding the overflow
    far = np.ones((H, W), bool)
    far[4 - 4:4 + 5, max(5 - 4, 0):5 + 5] = False
    far[11 - 4:11 + 5, 15 - 4:15 + 5] = False
    np.testing.assert_array_equal(w1[:, far].view(np.uint32), w0[:, far].view(np.uint32))
    np.testing.assert_array_equal(f1[far].view(np.uint32), f0[far].view(np.uint32))


def test_registration_weight(device):
    """A sample whose identifier is one footprint away has weight e^-1/2 of an exact one."""
    S, C, H, W = 3, 1, 8, 8
    x = np.ones((S, C, H, W), np.float32)
    ident = np.stack(np.mgrid[0:H, 0:W].astype(np.float32) * 0.01).astype(np.float32)
    ident = np.concatenate([ident, np.zeros((1, H, W), np.float32)])
    score = np.zeros((S, H, W), np.float32)
    score[0] = 0.01
    (kw, *_), (rw, *_) = _run(device, x, np.ones((S, H, W), np.uint8), score, ident)
    assert np.allclose(rw[0], np.exp(-0.5)) and np.allclose(kw[0], np.exp(-0.5), atol=1e-6)
    assert np.all(kw[2] == 1)


@pytest.mark.parametrize("time_sigma", [None, 1.5, 1e-3])
@pytest.mark.parametrize("shape", [(5, 3, 7, 9), (3, 1, 1, 1), (5, 2, 1, 6), (5, 3, 4, 37),
                                   (1, 3, 7, 9), (1, 1, 1, 1)])
def test_weighted_blend_matches_reference(device, shape, time_sigma):
    rng = np.random.default_rng(sum(shape) + 1)
    S, C, H, W = shape
    x = rng.normal(1.0, 0.3, shape).astype(np.float32)
    x[0, 0, 0, 0] = np.nan
    w = rng.random((S, H, W)).astype(np.float32)
    w[(S - 1) // 2] = 1.0
    w[0, 0, 0] = 0.0
    centre = rng.normal(1.0, 0.3, (C, H, W)).astype(np.float32)
    nv = (rng.random((C, H, W)) * 0.1).astype(np.float32)
    kb, ks, ka, kx = TemporalBlend(device, time_sigma=time_sigma).run_weighted(x, w, centre, nv)
    # the vector kernel (default) against the scalar one: same bits but the blend's exp
    sb, ss, sa, sx = TemporalBlend(device, vector_width=1,
                                   time_sigma=time_sigma).run_weighted(x, w, centre, nv)
    for a, b in zip(ks, ss):
        np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))
    np.testing.assert_array_equal(ka, sa)
    np.testing.assert_array_equal(kx.view(np.uint32), sx.view(np.uint32))
    np.testing.assert_allclose(kb, sb, rtol=8 * EPS, atol=TINY)
    rb, rs, ra, rx = temporal_blend_weighted(x, w, centre, nv, time_sigma=time_sigma)
    assert np.array_equal(ka, ra)
    assert np.array_equal(ks.count, rs.count)
    assert np.array_equal(kx[(S - 1) // 2], centre)
    rng_ = rs.max - rs.min
    # the bounds of tests/test_temporal_blend.py (same sums, same weights times w)
    assert np.all(np.abs(ks.mean - rs.mean) <= 4 * S * EPS * np.nanmax(np.abs(rx)) + TINY)
    assert np.all(np.abs(ks.var - rs.var) <= 16 * S * EPS * (rs.var + rng_ ** 2) + TINY)
    assert np.all(np.abs(kb - rb) <= 64 * S * S * EPS * rng_ + 4 * EPS * np.abs(rb) + TINY)
    few = rs.count < 3
    assert np.all(rs.var[few & (rs.count > 0)] == nv.astype(np.float64)[few & (rs.count > 0)])


def test_denormal_samples_keep_their_weights(device):
    """Denormal-sized samples: the box variance of frame differences used to underflow float32
    to 0, so every non-centre sample was rejected (confidence 1 instead of 5). d and e are now
    scaled by the box's largest |d| before squaring. Not run with denormals flushed: such a
    device reads these samples as 0, and their luminance differences are denormal (a known
    limit, docs/robustness.md)."""
    rng = np.random.default_rng(31)
    S, C, H, W = 5, 3, 14, 18
    x = rng.uniform(1e-45, 2e-38, (S, C, H, W)).astype(np.float32)
    valid = np.ones((S, H, W), np.uint8)
    kw, rw = _close(device, x, valid)
    (_, _, _, kf), (_, _, _, rf) = _run(device, x, valid)
    assert rf.min() > 4.0              # the reference keeps (nearly) all 5 samples
    assert np.all(np.abs(kf - rf) <= 1e-5 * S)


@pytest.mark.parametrize("lo, hi", [(1e-35, 1e-31), (2e-38, 1e-35), (2e-38, 1e-37)])
def test_tiny_normal_samples_keep_their_weights(any_device, lo, hi):
    """Samples down to FLT_MIN keep the reference's weights with denormals flushed too: a
    window whose largest luminance is below 2^-62 has it scaled by 2^64 (LUMA_SCALE), else its
    differences are denormals, flushed to 0 (weights off by up to 0.74 at 2e-38..1e-37)."""
    rng = np.random.default_rng(33)
    x = rng.uniform(lo, hi, (5, 3, 14, 18)).astype(np.float32)
    kw, rw = _close(any_device, x, np.ones((5, 14, 18), np.uint8))
    assert rw[[0, 1, 3, 4]].mean() > 0.5   # not a trivial all-rejected case


@pytest.mark.parametrize("k", [-100, 100])
def test_weights_scale_free_under_powers_of_two(any_device, k):
    """z^2 and the consistency ratio are ratios of squares: 2^k times the samples gives the same
    weights and confidence bit for bit (2^-100 underflowed the squares before, 2^100 overflowed)."""
    rng = np.random.default_rng(32)
    S, C, H, W = 5, 3, 11, 13
    x = rng.normal(1.0, 0.3, (S, C, H, W)).astype(np.float32)
    x[0] += 0.5                        # a light change: weights spread over (0, 1)
    valid = (rng.random((S, H, W)) > 0.2).astype(np.uint8)
    valid[(S - 1) // 2] = 1
    sw = Acceptance(any_device)
    w1, c1, _, f1 = sw.run(x, valid)
    w2, c2, _, f2 = sw.run(x * np.float32(2.0 ** k), valid)
    assert np.mean((w1 > 0.01) & (w1 < 0.99)) > 0.02 and np.mean(w1 < 0.5) > 0.05  # not all 0/1
    np.testing.assert_array_equal(w2, w1)
    np.testing.assert_array_equal(f2, f1)


def test_largest_differences_keep_their_weights(any_device):
    """|d| in [2^127, FLT_MAX]: the scale 2^sexp is 2^128, which is not a float; the kernel
    divides by it as two exact multiplications (via 2^-128, which is one), so the weights follow
    the reference. Spikes of 1.4 2^127 in slot 0 (one per 8 x 8 block: at most one per box):
    each box holding one has a huge variance, so the reference rejects slot 0 there; dividing by
    ldexp(1, 128) = inf made that box's variance and mean 0, which accepted it (weight 1)."""
    rng = np.random.default_rng(33)
    S, C, H, W = 5, 1, 16, 24
    x = rng.normal(1.0, 0.1, (S, C, H, W)).astype(np.float32)
    x[0, 0, 4::8, 4::8] = np.float32(1.4 * 2.0 ** 127)
    valid = np.ones((S, H, W), np.uint8)
    kw, rw = _close(any_device, x, valid)
    near = np.zeros((H, W), bool)                             # boxes that hold a spike
    for y in range(4, H, 8):
        for xx in range(4, W, 8):
            near[max(y - 3, 0):y + 4, max(xx - 3, 0):xx + 4] = True
    assert rw[0][near].max() < 1e-3 and kw[0][near].max() < 1e-3
    assert np.median(kw[0][~near]) > 0.8 and np.all(kw[2] == 1.0)   # the rest: noise only


def _stripes(S, C, H, W, shifts, sigma, seed):
    """Vertical stripes of period 7 (= the box width, so a box mean of any shift of them is 0
    away from the image edges), slot s shifted by shifts[s] pixels, plus independent noise."""
    rng = np.random.default_rng(seed)
    X = np.arange(W)[None, None, :]
    x = np.stack([np.broadcast_to(1.0 + 0.4 * np.sin(2 * np.pi * (X + sh) / 7.0), (C, H, W))
                  for sh in shifts])
    return x + rng.normal(0.0, sigma, (S, C, H, W))


def test_structured_change_rejected_noise_kept(device):
    """Slot 0 shows the centre's texture 3 pixels off (a misregistered texture / a highlight that
    moved): the box mean of d is ~0, so the light and consistency tests accept it, but its box
    variance is ~1000x the centre's noise variance (times 2). Slots 1, 3, 4 are the same image
    with independent noise of the same level: q ~ 1, weights kept."""
    S, C, H, W = 5, 3, 32, 32
    x = _stripes(S, C, H, W, [3, 0, 0, 0, 0], 0.02, seed=41).astype(np.float32)
    valid = np.ones((S, H, W), np.uint8)
    kw, rw = _close(device, x, valid)
    old = ref.acceptance(x.astype(np.float64), valid, use_struct=False)[0]
    inner = (slice(ref.BOX, -ref.BOX), slice(ref.BOX, -ref.BOX))   # full boxes: mean of d ~ 0
    assert old[0][inner].min() > 0.9                   # the old rules accepted the ghost
    assert kw[0].max() < 0.1 and rw[0].max() < 0.1     # the structure test rejects it
    for s in (1, 3, 4):
        struct = rw[s] / old[s]                        # w_struct alone (old[s] > 0 here)
        assert struct.min() > 0.5, (s, struct.min())
        assert np.median(struct) > 0.85
        assert (kw[s] >= 0.5).mean() > 0.97 and kw[s].mean() > 0.85
    assert np.all(kw[2] == 1.0)


def test_structure_null_on_noise_only(device):
    """A flat noise-only image (64 x 64, 4 samples): q = v / (2 nvY) ~ 1 (median w_struct ~0.93:
    nvY is the smaller of two estimates), so the structure factor stays above 1/2 wherever the box
    is whole; at the image edges (a 4 x 4 box in a corner) both estimates are noisier and it may
    dip lower at a few pixels. The kernel accepts (nearly) every sample, as the old rules did."""
    rng = np.random.default_rng(43)
    S, C, H, W = 5, 3, 64, 64
    x = (1.0 + rng.normal(0.0, 0.02, (S, C, H, W))).astype(np.float32)
    valid = np.ones((S, H, W), np.uint8)
    kw, rw = _close(device, x, valid)
    old = ref.acceptance(x.astype(np.float64), valid, use_struct=False)[0]
    struct = np.delete(rw / old, 2, axis=0)
    B = ref.BOX
    assert struct[:, B:-B, B:-B].min() > 0.5 and (struct < 0.5).mean() < 0.002
    assert np.quantile(struct, 0.01) > 0.7 and np.median(struct) > 0.85
    acc_new = (np.delete(kw, 2, axis=0) >= 0.5).mean()
    acc_old = (np.delete(old, 2, axis=0) >= 0.5).mean()
    assert acc_new > 0.99 and acc_new >= acc_old - 0.003, (acc_new, acc_old)


def test_structure_flat_centre(device):
    """nvY = 0 (a constant centre): q = 0 when the box variance is 0 too (identical frames keep
    weight 1), +inf otherwise (a zero-mean checkerboard in slot 0: weight 0, though the old rules
    gave it ~1)."""
    S, C, H, W = 5, 3, 10, 12
    x = np.full((S, C, H, W), 0.75, np.float32)
    valid = np.ones((S, H, W), np.uint8)
    kw, rw = _close(device, x, valid, wbound=0.0)
    assert np.all(kw == 1.0) and np.all(rw == 1.0)
    chk = np.where((np.add.outer(np.arange(H), np.arange(W)) % 2) == 0, 0.2, -0.2)
    x[0] += chk[None].astype(np.float32)
    kw, rw = _close(device, x, valid, wbound=0.0)
    old = ref.acceptance(x.astype(np.float64), valid, use_struct=False)[0]
    assert old[0].min() > 0.9
    assert np.all(kw[0] == 0.0) and np.all(rw[0] == 0.0)
    assert np.all(kw[1:] == 1.0) and np.all(rw[1:] == 1.0)


@pytest.mark.parametrize("W", [1, 5, 15, 16, 17, 33])
@pytest.mark.parametrize("vw", [2, 8, 16])
def test_vector_widths_and_row_tails(device, W, vw):
    """Every vector width on widths that leave a partial last work-item: the vector kernel
    against the scalar one, with NaN samples, invalid masks and the registration weight."""
    rng = np.random.default_rng(7 * W + vw)
    S, C, H = 5, 3, 6
    x = rng.gamma(2.0, 0.5, (S, C, H, W)).astype(np.float32)
    x[rng.random(x.shape) < 0.03] = np.nan
    valid = (rng.random((S, H, W)) < 0.8).astype(np.uint8)
    score = rng.uniform(0.0, 0.02, (S, H, W)).astype(np.float32)
    ident = rng.uniform(0.0, 1.0, (3, H, W)).astype(np.float32)
    for sc, idt in ((None, None), (score, ident)):
        a = Acceptance(device, vector_width=1).run(x, valid, sc, idt)
        b = Acceptance(device, vector_width=vw).run(x, valid, sc, idt)
        np.testing.assert_allclose(b[0], a[0], rtol=0, atol=4 * EPS)
        np.testing.assert_array_equal(b[1].view(np.uint32), a[1].view(np.uint32))
        np.testing.assert_array_equal(b[2].view(np.uint32), a[2].view(np.uint32))
        np.testing.assert_allclose(b[3], a[3], rtol=16 * EPS * S, atol=16 * EPS)
    with pytest.raises(ValueError):
        Acceptance(device, vector_width=3)


def test_plane_layout_reaches_the_kernel_which_checks_it(device):
    # the planes' order and counts live in one Python table (PREP_PLANES, ROW_PLANES), which
    # plane_defines turns into the kernel's P_<name>/R_<name> indices and NPREP/NROW counts; the
    # kernel refuses to build without them or when a count does not end at its last plane
    from quieten.errors import DeviceError
    from quieten.stages import acceptance as qa
    defines = {"NS": 5, "NC": 3, "BOX": 3, "HAS_REG": 0, "VW": 1}
    planes = qa.plane_defines(5, 3)
    assert planes["NPREP"] == qa.Acceptance.prep_planes(5, 3) == 2 * 4 + 5 + 2 * 3
    assert planes["NROW"] == qa.Acceptance.row_planes(5, 3) == 4 * 4 + 5 + 2 * 3
    assert (planes["P_DZ"], planes["P_MF"], planes["P_UH"], planes["P_VZ"]) == (0, 4, 8, 16)
    assert (planes["R_Q"], planes["R_UH"], planes["R_HZ"], planes["R_VZ"]) == (12, 16, 21, 24)
    device.program("acceptance.cl", dict(defines, **planes))
    with pytest.raises(DeviceError):
        device.program("acceptance.cl", {**defines, **planes, "NPREP": planes["NPREP"] + 1})
    with pytest.raises(DeviceError):
        device.program("acceptance.cl", defines)


def test_argument_table_is_the_kernels_parameter_lists():
    # ARGS (quieten.stages.acceptance) is the one statement of the four kernels' argument order,
    # by which enqueue sets them: it must read as kernels/acceptance.cl declares them
    import re
    from quieten.device import load_source
    from quieten.stages.acceptance import ARGS
    src = load_source("acceptance.cl")
    declared = re.findall(r"__kernel void (\w+)\(([^)]*)\)", src)
    assert sorted(name for name, _ in declared) == sorted(ARGS)
    for name, params in declared:
        assert tuple(re.findall(r"(\w+)\s*(?:,|$)", params.strip())) == ARGS[name], name


def test_values_up_to_flt_max_finite_and_bounded(any_device):
    """2^127, 3e38 and FLT_MAX samples (issue 28): every output finite, weights in [0, 1]; a
    repaired centre is a mean of finite samples, so within their range. (A box whose luminance
    or sum of differences overflows float32 gives its sample weight 0: rejected, finite.)"""
    rng = np.random.default_rng(13)
    S, C, H, W = 5, 3, 10, 19
    huge = np.array([2.0 ** 127, 3e38, np.finfo(np.float32).max], np.float32)
    x = huge[rng.integers(0, 3, (S, C, H, W))]
    x[:, :, 6:] = rng.normal(1.0, 0.1, (S, C, H - 6, W))
    x[2, :, 3, 4] = np.nan                         # a centre repaired from huge samples
    valid = np.ones((S, H, W), np.uint8)
    (kw, kc, kn, kf), _ = _run(any_device, x.astype(np.float32), valid)
    for a in (kw, kc, kn, kf):
        assert np.all(np.isfinite(a))
    assert np.all((kw >= 0) & (kw <= 1))
    assert huge[0] <= kc[0, 3, 4] <= huge[2]


def test_scratch_stride_moves_only_planes_that_would_alias():
    """scratch_stride: at least H W; H W itself where the planes do not nearly alias (1080p,
    4K, odd and small sizes: the layout and allocation as before), else far from a multiple of
    the period (512 x 512); needs counts the padding (the run's budget is per pixel)."""
    from quieten.stages import acceptance as qa
    P, G, M = qa.STRIDE_PERIOD, qa.STRIDE_GUARD, qa.STRIDE_MIN
    for H, W in ((1080, 1920), (509, 509), (180, 320), (1, 1), (128, 128), (2160, 3840),
                 (1, M - 1)):
        assert qa.scratch_stride(H, W) == H * W, (H, W)
    for H, W in ((512, 512), (1, M), (1, M + G - 1), (1, 2 * M - G + 1), (1024, 1024)):
        n = qa.scratch_stride(H, W)
        assert n > H * W and min(n % P, P - n % P) >= G, (H, W, n)
        assert n % 16 == (H * W) % 16   # rows keep their alignment to a cache line
    planes = qa.Acceptance.prep_planes(5, 3) + qa.Acceptance.row_planes(5, 3)
    for H, W in ((512, 512), (1, M), (256, 1025)):
        padding = 4 * planes * (qa.scratch_stride(H, W) - H * W)
        assert 0 < padding <= qa.padding_bytes_per_pixel(planes) * H * W, (H, W)


@pytest.mark.parametrize("H, W", [(256, 1024), (256, 1025)])
def test_scratch_stride_changes_no_bit(device, monkeypatch, H, W):
    """The padded stride (both sizes lie near a multiple of the period) and another one give the
    same bits, only addresses move: H W itself at 256 x 1024, an odd stride at 256 x 1025."""
    from quieten.stages import acceptance as qa
    assert qa.scratch_stride(H, W) > H * W
    rng = np.random.default_rng(5)
    x = rng.lognormal(0.0, 1.0, (5, 3, H, W)).astype(np.float32)
    x[:, :, ::7, ::5] = 0.0                                  # zeros read as missing
    valid = (rng.random((5, H, W)) > 0.1).astype(np.uint8)
    padded = Acceptance(device).run(x, valid)
    monkeypatch.setattr(qa, "scratch_stride", lambda h, w: h * w + 3 * (w % 2))
    plain = Acceptance(device).run(x, valid)
    for a, b in zip(padded, plain):
        np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))
