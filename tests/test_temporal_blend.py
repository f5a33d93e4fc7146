"""Stage 3 kernel vs its float64 reference on the same float32 inputs.

Bounds (eps = float32 machine epsilon 2^-23, S = slots):
  * count, min, max: exact (selection and counting only; the inputs are float32).
  * mean: |d| <= 4 S eps max|v| + FLT_MIN: S float32 additions of offsets from the first sample,
    each rounding by <= eps of a partial sum bounded by S max|v|.
  * var: |d| <= 16 S eps (var + range^2) + FLT_MIN: the offsets v - v0 round by <= eps * range
    (exact for nearby values), so the error scales with the spread, not with |v| (1e6 + noise
    keeps its variance); FLT_MIN covers variances that underflow float32.
  * blend: |d| <= 64 S^2 eps range + 4 eps |T| + FLT_MIN: each weight exp(-z^2/2) has absolute
    error <= ~S eps (z^2 e^{-z^2/2} <= 2/e times the relative error of z), the median's weight
    is ~1, so the weighted mean of offsets (each <= range) moves by <= n S eps range.
"""
import numpy as np
import pytest

from quieten.reference.temporal_blend import temporal_blend
from quieten.stages.temporal_blend import TemporalBlend

EPS = float(np.finfo(np.float32).eps)
TINY = float(np.finfo(np.float32).tiny)


def _same_as_scalar(vec, scalar):
    """VW=16 vs VW=1 build of the one kernel body: the same operations per lane, so count,
    mean, var, min and max are bit-identical; the blend may differ by the vector exp's rounding
    (a weight's last bit: 8 eps of the blend's size)."""
    (vb, vs), (sb, ss) = vec, scalar
    for a, b in zip(vs, ss):
        np.testing.assert_array_equal(a.view(np.uint32), b.view(np.uint32))
    np.testing.assert_allclose(vb, sb, rtol=8 * EPS, atol=TINY)


def _check(device, x, valid, rules="normal", **kw):
    x = np.asarray(x, np.float32)
    valid = np.asarray(valid, np.uint8)
    S = x.shape[0]
    kb, ks = TemporalBlend(device, rules=rules, **kw).run(x, valid)
    if rules == "normal":   # the default vector kernel against the scalar one
        _same_as_scalar((kb, ks), TemporalBlend(device, vector_width=1, **kw).run(x, valid))
    rb, rs = temporal_blend(x.astype(np.float64), valid, rules=rules, **kw)
    m = (valid != 0)[:, None] & np.isfinite(x)
    if rules == "goddard":
        m &= x != 0
    xa = np.where(m, np.abs(x.astype(np.float64)), 0.0)
    vmax = xa.max(axis=0)
    rng = rs.max - rs.min
    assert np.array_equal(ks.count, rs.count)
    # a device that flushes reads a denormal sample as 0: min and max are then within FLT_MIN
    exact = 0.0 if device.keeps_denormals else TINY
    assert np.all(np.abs(ks.min - rs.min.astype(np.float32)) <= exact)
    assert np.all(np.abs(ks.max - rs.max.astype(np.float32)) <= exact)
    # a flushing device reads samples below FLT_MIN as 0 and writes results below it as 0
    floor = TINY if device.keeps_denormals else 2 * TINY
    for name, got, want, bound in (
            ("mean", ks.mean, rs.mean, 4 * S * EPS * vmax + floor),
            ("var", ks.var, rs.var, 16 * S * EPS * (rs.var + rng ** 2) + floor),
            ("blend", kb, rb, 64 * S * S * EPS * rng + 4 * EPS * np.abs(rb) + floor)):
        assert np.all(np.isfinite(got)), name
        err = np.abs(got - want)
        bad = err > bound
        assert not bad.any(), f"{name}: {bad.sum()} over bound, worst {err[bad].max()} at {np.argwhere(bad)[0]}"
    return kb, ks, rb, rs


@pytest.mark.parametrize("shape", [(5, 3, 9, 13), (3, 1, 1, 1), (5, 2, 1, 17), (7, 1, 11, 1)])
@pytest.mark.parametrize("rules", ["normal", "goddard"])
def test_random_shapes(device, shape, rules):
    rng = np.random.default_rng(sum(shape))
    x = rng.gamma(1.5, 1.0, shape).astype(np.float32)
    valid = (rng.random((shape[0],) + shape[2:]) < 0.7).astype(np.uint8)
    valid[(shape[0] - 1) // 2] = 1
    if rules == "goddard":
        x[rng.random(shape) < 0.3] = 0.0     # zero samples are the Goddard rules' "missing"
    _check(device, x, valid, rules)


@pytest.mark.parametrize("width", ["mad", "std", "mad_std"])
def test_width_rules_and_time_falloff(device, width):
    rng = np.random.default_rng(3)
    x = rng.lognormal(0, 1, (7, 2, 8, 9)).astype(np.float32)
    x = np.round(x * 4) / 4                 # quantised: many MAD = 0 pixels
    valid = np.ones((7, 8, 9), np.uint8)
    _check(device, x, valid, width=width, width_scale=1.5, time_sigma=1.5)


def test_hdr_dynamic_range_and_no_cancellation(any_device):
    rng = np.random.default_rng(5)
    S, H, W = 5, 6, 7
    x = (10.0 ** rng.uniform(-30, 6, (S, 1, H, W))).astype(np.float32)   # 1e-30 .. 1e6 mixed
    big = (1e6 + rng.normal(0, 1, (S, 1, H, W))).astype(np.float32)      # var ~1 at 1e6
    x = np.concatenate([x, big], axis=1)
    _, ks, _, rs = _check(any_device, x, np.ones((S, H, W), np.uint8))
    # The naive E[x^2] - E[x]^2 in float32 would be off by ~eps * 1e12 ~ 1e5 here.
    assert np.allclose(ks.var[1], rs.var[1], rtol=1e-3, atol=1e-3)


def test_degenerate_pixels(any_device):
    S, H, W = 5, 2, 3
    x = np.zeros((S, 2, H, W), np.float32)
    valid = np.ones((S, H, W), np.uint8)
    x[:, 0, 0, 0] = 3.0                       # zero variance
    x[:, 0, 0, 1] = [np.nan, 1.0, np.inf, 2.0, -np.inf]   # non-finite samples are not counted
    valid[:, 1, 0] = 0
    valid[2, 1, 0] = 1                        # a single valid sample
    x[:, :, 1, 0] = 7.0
    valid[:, 1, 1] = 0                        # no valid sample at all -> zeros
    x[:, 1] = np.float16(np.random.default_rng(1).random((S, H, W)) * 100)  # half-rounded
    for mode in ("normal", "goddard"):
        kb, ks, rb, rs = _check(any_device, x, valid, mode)
    kb, ks, _, _ = _check(any_device, x, valid, "normal")
    assert ks.count[0, 0, 1] == 2 and ks.mean[0, 0, 1] == 1.5
    assert ks.var[0, 0, 0] == 0 and kb[0, 0, 0] == 3.0
    assert ks.count[0, 1, 0] == 1 and ks.var[0, 1, 0] == 0 and kb[0, 1, 0] == 7.0
    assert all(getattr(ks, f)[0, 1, 1] == 0 for f in ks._fields) and kb[0, 1, 1] == 0


def test_reference_rules_by_hand(device):
    """The author's rules on one pixel: zeros missing, 1/N variance, the mean defect."""
    x = np.array([0.0, 2.0, 0.0, 4.0, 6.0], np.float32).reshape(5, 1, 1, 1)
    valid = np.ones((5, 1, 1), np.uint8)
    _, ks = TemporalBlend(device, rules="goddard").run(x, valid)
    # non-zero mean 4; zeros replaced by 4 add nothing; var = (4 + 0 + 4) / 5; mean = 2/5 * 4
    assert ks.count[0, 0, 0] == 3 and ks.min[0, 0, 0] == 2 and ks.max[0, 0, 0] == 6
    assert ks.var[0, 0, 0] == pytest.approx(8 / 5, rel=1e-6)
    assert ks.mean[0, 0, 0] == pytest.approx(1.6, rel=1e-6)
    zero = np.zeros((5, 1, 1, 1), np.float32)
    _, kz = TemporalBlend(device, rules="goddard").run(zero, valid)
    assert all(getattr(kz, f)[0, 0, 0] == 0 for f in kz._fields)


def test_blend_resists_an_outlier(device):
    x = np.array([1.0, 1.1, 0.9, 1.05, 50.0], np.float32).reshape(5, 1, 1, 1)
    one = np.ones((5, 1, 1), np.uint8)
    kb, _ = TemporalBlend(device).run(x, one)                 # default: 2 std (the firefly inflates it)
    assert abs(kb[0, 0, 0] - 1.0) < 0.6 * abs(x.mean() - 1.0)
    kb, _ = TemporalBlend(device, width="mad_std", width_scale=2.0).run(x, one)   # robust width
    assert abs(kb[0, 0, 0] - 1.0) < 0.05


def test_tiny_values_do_not_collapse_to_the_median(any_device):
    """Values all below ~1e-19: the squared deviations used to underflow float32 (std 0, blend =
    the median; seen 2.6e-27 vs the reference's 5.3e-25). The deviations are now scaled before
    squaring, so the blend's bound holds relative to the pixel's own range, without the FLT_MIN
    floor that would hide the failure."""
    rng = np.random.default_rng(21)
    S, H, W = 5, 4, 6
    x = (10.0 ** rng.uniform(-30, -23.3, (S, 1, H, W))).astype(np.float32)      # 1e-30 .. 5e-24
    x = np.concatenate([x, rng.uniform(1e-45, 2e-38, (S, 1, H, W)).astype(np.float32)], axis=1)
    valid = np.ones((S, H, W), np.uint8)
    kb, ks, rb, rs = _check(any_device, x, valid)
    rng_ = rs.max - rs.min
    err = np.abs(kb - rb)
    # float32 denormals (channel 1) hold only ~|v| / 2^-149 bits: allow a few of their ulps; a
    # device that flushes reads them as 0 (within FLT_MIN)
    floor = 8 * 2.0 ** -149 if any_device.keeps_denormals else 2 * TINY
    assert np.all(err <= 64 * S * S * EPS * rng_ + 4 * EPS * np.abs(rb) + floor), err.max()
    # channel 0 is normal numbers: relative 1e-5 on either device (the scaled squares)
    assert np.all(np.abs(kb[0] - rb[0]) <= 1e-5 * np.abs(rb[0])), np.abs(kb[0] / rb[0] - 1).max()
    # the float32 var plane cannot hold these variances (below FLT_MIN): it stores their float32
    # rounding, a denormal or 0 (a flushing device: 0), which is what stage 4 reads
    # normal numbers just above FLT_MIN whose offsets are denormals (1.3e-38 - 1.2e-38): on a
    # device that flushes they are computed on v 2^64, so the blend holds relative to the range
    y = rng.uniform(1.2e-38, 1.5e-38, (S, 1, H, W)).astype(np.float32)
    yb, _ = TemporalBlend(any_device).run(y, valid)
    rb_y, rs_y = temporal_blend(y.astype(np.float64), valid)
    assert np.all(np.abs(yb - rb_y) <= 64 * S * S * EPS * (rs_y.max - rs_y.min) + 4 * EPS * np.abs(rb_y))
    if any_device.keeps_denormals:
        np.testing.assert_array_equal(ks.var[0], rs.var[0].astype(np.float32))
    else:
        assert np.all(ks.var[0] == np.where(np.abs(rs.var[0]) < TINY, 0, rs.var[0].astype(np.float32)))


HUGE = np.array([2.0 ** 127, 3e38, np.finfo(np.float32).max], np.float32)


@pytest.mark.parametrize("rules", ["normal", "goddard"])
def test_values_up_to_flt_max_stay_finite(any_device, rules):
    """2^127, 3e38 and FLT_MAX samples, alone, mixed with each other and with ordinary values:
    the blend's scale 2^(ilogb + 1) was 2^128 = +Inf there (issue 28). Pixels whose largest
    |v| is 2^112 or more are computed on v 2^-24 and scaled back; var saturates at FLT_MAX (the
    reference's float32 store, reference.temporal_blend.stored). All outputs finite and within
    the bounds of _check; a window of one repeated huge value comes back as that value."""
    rng = np.random.default_rng(23)
    S, C, H, W = 5, 3, 4, 18
    x = HUGE[rng.integers(0, 3, (S, C, H, W))] * rng.uniform(0.5, 1.0, (S, C, H, W))
    x[:, :, 0] = HUGE[rng.integers(0, 3, (S, C, W))]                    # exactly the three
    x[:, 1, 1] = rng.normal(1.0, 0.1, (S, W))                           # with ordinary values
    x[:, 1, 1, ::3] = HUGE[2]
    x[:, 2, 2] = HUGE[np.arange(W) % 3][None] * np.ones((S, 1))           # repeated values
    x = x.astype(np.float32)
    valid = (rng.random((S, H, W)) < 0.85).astype(np.uint8)
    valid[(S - 1) // 2] = 1
    kb, ks, rb, rs = _check(any_device, x, valid, rules)
    for a in (kb, *ks):
        assert np.all(np.isfinite(a))
    if rules == "normal":
        np.testing.assert_array_equal(kb[2, 2], x[0, 2, 2])
        assert ks.var.max() == np.finfo(np.float32).max


@pytest.mark.parametrize("k", [-100, -60, 60, 100])
def test_blend_scales_exactly_by_powers_of_two(any_device, k):
    """Scaling every sample by 2^k scales the blend and mean by 2^k bit for bit (the square-free
    deviations and the power-of-two scale of the kernel): 2^-100 made d * d underflow and 2^100
    overflow before."""
    rng = np.random.default_rng(22)
    S, C, H, W = 7, 2, 5, 6
    x = rng.gamma(1.5, 1.0, (S, C, H, W)).astype(np.float32)
    valid = (rng.random((S, H, W)) < 0.8).astype(np.uint8)
    valid[(S - 1) // 2] = 1
    f = np.float32(2.0 ** k)
    tb = TemporalBlend(any_device)
    b1, s1 = tb.run(x, valid)
    b2, s2 = tb.run(x * f, valid)
    np.testing.assert_array_equal(b2, b1 * f)
    np.testing.assert_array_equal(s2.mean, s1.mean * f)
    if abs(k) <= 60:           # var * 2^2k still in float32 range
        np.testing.assert_array_equal(s2.var, s1.var * f * f)


@pytest.mark.parametrize("W", [1, 7, 16, 17, 40])
@pytest.mark.parametrize("vw", [2, 8, 16])
@pytest.mark.parametrize("width", ["std", "mad", "mad_std"])
def test_vector_widths_and_row_tails(device, W, vw, width):
    """Every vector width on widths that leave a partial last work-item, NaN and invalid
    samples, each width rule, with and without time falloff: vector == scalar kernel."""
    rng = np.random.default_rng(3 * W + vw)
    S, C, H = 5, 2, 5
    x = rng.gamma(2.0, 0.5, (S, C, H, W)).astype(np.float32)
    x[rng.random(x.shape) < 0.05] = np.nan
    valid = (rng.random((S, H, W)) < 0.7).astype(np.uint8)
    for ts in (None, 1.5):
        kw = dict(width=width, time_sigma=ts)
        _same_as_scalar(TemporalBlend(device, vector_width=vw, **kw).run(x, valid),
                        TemporalBlend(device, vector_width=1, **kw).run(x, valid))
    with pytest.raises(ValueError):
        TemporalBlend(device, vector_width=5)
    assert TemporalBlend(device, rules="goddard").vector_width == 1
