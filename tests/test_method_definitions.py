"""Each stage against an independent definition of its method.

The float64 references in quieten.reference follow their kernels step for step (the same
scaling, the same log-sum-exp, the same float32 offsets), so they check the translation. The
definitions here are written from the formulas of ../shared/docs/algorithm.md and the rules
stated in docs/ and the reference module docs, as plain per-pixel loops in float64 on tiny
images, with none of the kernels' numerical devices: they check the method. The inputs avoid the
points where a rule is a choice of numerics (exact ties at a threshold, denormals, NaN), which
the reference tests cover.
"""
import math

import numpy as np
import pytest

from quieten.stages.backward_vectors import BackwardVectors
from quieten.stages.acceptance import Acceptance
from quieten.stages.spatial_filter import SpatialFilter
from quieten.stages.temporal_blend import TemporalBlend
from quieten.stages.temporal_gather import TemporalGather

KAPPA, BOX = 3.0, 3          # stage 2b's tolerance multiple and box radius (docs/acceptance.md)


def _shot(rng, S=5, C=3, H=9, W=11, spread=0.3):
    """Samples of a smooth surface plus noise, all positive, with a few invalid ones."""
    yy, xx = np.mgrid[0:H, 0:W]
    clean = 0.6 + 0.3 * np.sin(0.7 * xx + 0.4 * yy)
    x = clean[None, None] * (1 + spread * rng.standard_normal((S, C, H, W)))
    x = np.abs(x).astype(np.float32) + np.float32(0.05)
    valid = (rng.random((S, H, W)) > 0.2).astype(np.uint8)
    valid[(S - 1) // 2] = 1
    return x, valid


# ---------------------------------------------------------------- stage 1: backward vectors
def backward_by_definition(F, R):
    """algorithm.md stage 1: every pixel q of frame t-1 is a point at q + F(q) carrying -F(q);
    pixel p gets the mean of the points within R weighted w = ((R - d)+ / (R d))^2, d = |s - p|;
    none within R: no vector (invalid)."""
    _, H, W = F.shape
    B = np.zeros((2, H, W))
    valid = np.zeros((H, W), np.uint8)
    for py in range(H):
        for px in range(W):
            sw = sx = sy = 0.0
            for qy in range(H):
                for qx in range(W):
                    fx, fy = float(F[0, qy, qx]), float(F[1, qy, qx])
                    d = math.hypot(qx + fx - px, qy + fy - py)
                    if d >= R:
                        continue
                    w = ((R - d) / (R * d)) ** 2
                    sw, sx, sy = sw + w, sx - w * fx, sy - w * fy
            if sw > 0:
                B[:, py, px] = sx / sw, sy / sw
                valid[py, px] = 1
    return B, valid


def test_stage1_backward_vectors_by_definition(device):
    rng = np.random.default_rng(1)
    H, W = 9, 12
    # vectors on a 1/8 px grid, so that every point's distance to a pixel is exact in float32,
    # kept off the pixel centres (d >= 1/8: the definition's 1/d stays finite)
    F = (np.round(rng.uniform(-2, 2, (2, H, W)) * 8) / 8).astype(np.float32)
    F[0] += np.float32(0.125) * (np.round(F[0] * 8) % 8 == 0)
    holes = []
    for R in (0.75, 1.0, 1.5):
        got, gv = BackwardVectors(device, {"radius": R}).run(F)
        want, wv = backward_by_definition(F, R)
        np.testing.assert_array_equal(gv, wv)
        np.testing.assert_allclose(got[:, wv == 1], want[:, wv == 1], rtol=1e-5, atol=1e-5)
        holes.append(wv.size - int(wv.sum()))
    assert holes[0] > 0 and holes[-1] < holes[0]          # holes occur, and shrink with R


# ---------------------------------------------------------------- stage 2: temporal gather
def gather_by_definition(values, forward, backward, ident, thr):
    """algorithm.md stage 2, nearest reads: from pixel p of the centre frame follow F to t+1..t+r
    (the position in t+k+1 is the position in t+k plus F_{t+k} read there) and B to t-1..t-r;
    at each step read the value and the identifier at the nearest pixel; stop the chain when
    the position leaves the image (-0.5 <= x < W - 0.5), or the identifier is farther than thr
    (Euclidean, Pref) from the source pixel's. The centre sample is always valid."""
    S, C, H, W = values.shape
    r = (S - 1) // 2
    samples = np.zeros((S, C, H, W))
    valid = np.zeros((S, H, W), np.uint8)
    for y in range(H):
        for x in range(W):
            samples[r, :, y, x], valid[r, y, x] = values[r, :, y, x], 1
            src = ident[r, :, y, x].astype(np.float64)
            for step, vec in ((1, forward), (-1, backward)):
                px, py = float(x), float(y)
                for k in range(1, r + 1):
                    s_from = r + step * (k - 1)
                    nx, ny = math.floor(px + 0.5), math.floor(py + 0.5)
                    px += float(vec[s_from, 0, ny, nx])
                    py += float(vec[s_from, 1, ny, nx])
                    if not (-0.5 <= px < W - 0.5 and -0.5 <= py < H - 0.5):
                        break
                    s = r + step * k
                    nx, ny = math.floor(px + 0.5), math.floor(py + 0.5)
                    if np.linalg.norm(ident[s, :, ny, nx] - src) > thr:
                        break
                    samples[s, :, y, x], valid[s, y, x] = values[s, :, ny, nx], 1
    return samples, valid


def test_stage2_gather_by_definition(device):
    rng = np.random.default_rng(2)
    S, C, H, W = 5, 2, 10, 13
    values = rng.random((S, C, H, W)).astype(np.float32)
    # vectors on a 1/4 px grid: every position is exact in float32 and float64, so both take
    # the same nearest pixel, ties (x.5) included
    forward = (np.round(rng.uniform(-2.5, 2.5, (S, 2, H, W)) * 4) / 4).astype(np.float32)
    backward = -forward[:, ::-1].copy()          # unrelated to forward: each direction on its own
    ident = np.zeros((S, 3, H, W), np.float32)
    ident[:, 0] = rng.choice([0.0, 0.003, 1.0], (S, H, W))   # three surfaces: 0 ~ 0.003, 1 apart
    opts = {"ident_threshold": 0.01, "ident_relative": 0.0}
    got, gv = TemporalGather(device, opts).run(values, np.ones(S, bool), forward, None,
                                               backward, None, ident)
    want, wv = gather_by_definition(values, forward, backward, ident, 0.01)
    np.testing.assert_array_equal(gv, wv)
    assert 0 < wv[0].sum() < H * W and 0 < wv[4].sum() < H * W   # rejections and samples both
    np.testing.assert_array_equal(got[np.broadcast_to(wv[:, None] == 1, got.shape)],
                                  want[np.broadcast_to(wv[:, None] == 1, want.shape)])


# ---------------------------------------------------------------- stage 2b: acceptance
def _noise_box(img, ok, y, x):
    """Half the smaller of the mean squared horizontal and vertical neighbour differences over
    the box (pairs counted at their left / upper pixel, both usable); 0 without a pair."""
    H, W = img.shape
    sums = {"h": [0.0, 0], "v": [0.0, 0]}
    for yy in range(max(y - BOX, 0), min(y + BOX, H - 1) + 1):
        for xx in range(max(x - BOX, 0), min(x + BOX, W - 1) + 1):
            for key, (ny, nx) in (("h", (yy, xx + 1)), ("v", (yy + 1, xx))):
                if ny < H and nx < W and ok[yy, xx] and ok[ny, nx]:
                    sums[key][0] += (img[ny, nx] - img[yy, xx]) ** 2
                    sums[key][1] += 1
    means = [s / n for s, n in sums.values() if n]
    return 0.5 * min(means) if means else 0.0


def acceptance_by_definition(samples, valid):
    """docs/acceptance.md / reference module doc, without registration: per sample s != r,
    d = Y_s - Y_r over the box (both usable), z^2 = n m^2 / v (v = sample variance of d),
    w_light = exp(-(z^2 / k^2)^2 / 2); e = Y_s(p) - median of the pixel's usable Y,
    w_cons = exp(-(e^2 / (k^2 v))^2 / 2); q = v / (2 nvY), w_struct = exp(-(q / k)^2 / 2);
    w = product for n >= 2; centre 1. conf = (sum w)^2 / sum w^2; noise_var per channel."""
    x = samples.astype(np.float64)
    S, C, H, W = x.shape
    r = (S - 1) // 2
    Y = x.mean(axis=1)
    ok = valid.astype(bool) & np.isfinite(x).all(axis=1)
    w = np.zeros((S, H, W))
    conf = np.zeros((H, W))
    nv = np.zeros((C, H, W))
    for y in range(H):
        for xx in range(W):
            ys = slice(max(y - BOX, 0), y + BOX + 1), slice(max(xx - BOX, 0), xx + BOX + 1)
            med = np.median(Y[ok[:, y, xx], y, xx])
            nvy = _noise_box(Y[r], ok[r], y, xx)
            w[r, y, xx] = 1.0
            for s in range(S):
                if s == r or not ok[s, y, xx]:
                    continue
                both = ok[s][ys] & ok[r][ys]
                d = (Y[s][ys] - Y[r][ys])[both]
                n = d.size
                if n < 2:
                    continue
                m, v = d.mean(), d.var(ddof=1)
                z2 = n * m * m / v
                c = (Y[s, y, xx] - med) ** 2 / (KAPPA ** 2 * v)
                q = v / (2 * nvy)
                w[s, y, xx] = (math.exp(-0.5 * (z2 / KAPPA ** 2) ** 2) * math.exp(-0.5 * c * c)
                               * math.exp(-0.5 * (q / KAPPA) ** 2))
            conf[y, xx] = w[:, y, xx].sum() ** 2 / (w[:, y, xx] ** 2).sum()
            for ch in range(C):
                nv[ch, y, xx] = _noise_box(x[r, ch], ok[r], y, xx)
    return w, nv, conf


@pytest.mark.parametrize("vw", [1, 16])
def test_stage2b_acceptance_by_definition(device, vw):
    rng = np.random.default_rng(3)
    S, C, H, W = 5, 3, 12, 14
    yy, xx = np.mgrid[0:H, 0:W]
    base = 0.5 + 0.2 * np.sin(0.5 * xx) * np.cos(0.3 * yy)
    x = np.stack([base + 0.05 * rng.standard_normal((C, H, W)) for _ in range(S)])
    x[0, :, 3:9, 2:8] += 0.3          # slot 0: a light change on a patch (rejected there)
    x[4] *= 1.0 + 0.5 * (xx % 2)      # slot 4: a texture the centre does not have (structure)
    x = x.astype(np.float32)
    valid = (rng.random((S, H, W)) > 0.1).astype(np.uint8)
    valid[2] = 1
    w, centre, nv, conf = Acceptance(device, vector_width=vw).run(x, valid)
    ww, wnv, wconf = acceptance_by_definition(x, valid)
    np.testing.assert_allclose(w, ww, atol=2e-5)
    np.testing.assert_allclose(nv, wnv, rtol=2e-5, atol=1e-9)
    np.testing.assert_allclose(conf, wconf, rtol=2e-5)
    np.testing.assert_array_equal(centre, x[2])
    acc = ww >= 0.5
    assert acc[0, 4:8, 3:7].sum() == 0 and acc[0, :, 12:].mean() > 0.5   # the rules bite
    assert acc[4].mean() < 0.5 and acc[1].mean() > 0.5


# ---------------------------------------------------------------- stage 3: blend
def blend_by_definition(samples, valid, scale=2.0):
    """algorithm.md stage 3 and the reference module doc (normal mode, width 'std'): over the
    counted samples (mask 1, finite) T = sum w v / sum w, w = exp(-((v - med) / h)^2 / 2),
    h = scale * population std; statistics count, mean, population variance, min, max."""
    x = samples.astype(np.float64)
    S, C, H, W = x.shape
    T = np.zeros((C, H, W))
    stats = np.zeros((5, C, H, W))
    for c in range(C):
        for y in range(H):
            for xx in range(W):
                v = x[:, c, y, xx][valid[:, y, xx].astype(bool) & np.isfinite(x[:, c, y, xx])]
                if v.size == 0:
                    continue
                med, h = np.median(v), scale * v.std()
                w = np.exp(-0.5 * ((v - med) / h) ** 2) if h > 0 else (v == med).astype(float)
                T[c, y, xx] = (w * v).sum() / w.sum()
                stats[:, c, y, xx] = v.size, v.mean(), v.var(), v.min(), v.max()
    return T, stats


@pytest.mark.parametrize("vw", [1, 16])
def test_stage3_blend_by_definition(device, vw):
    rng = np.random.default_rng(4)
    x, valid = _shot(rng, S=7, C=2, H=6, W=19)
    x[3, 0, 2, 5] = np.nan                         # a non-finite sample does not count
    x[:, 1, 4, 7] = 0.25                           # equal samples: h = 0
    blend, st = TemporalBlend(device, vector_width=vw).run(x, valid)
    want, wst = blend_by_definition(x, valid)
    np.testing.assert_allclose(blend, want, rtol=1e-5)
    for i in range(5):
        np.testing.assert_allclose(st[i], wst[i], rtol=2e-5, atol=1e-7)


# ---------------------------------------------------------------- stage 4: spatial filter
def _soft_step(v, lo, hi):
    """algorithm.md L: 1 inside [lo, hi] away from the ends; over the outer 10 % towards each
    end x^2, x = 0.05 + 0.95 * (position within that band, 0 at the end); 0 outside."""
    if v < lo or v > hi:
        return 0.0
    band = 0.1 * (hi - lo)
    if v < lo + band:
        pos = (v - lo) / band
    elif v > hi - band:
        pos = (hi - v) / band
    else:
        return 1.0
    return (0.05 + 0.95 * pos) ** 2


def spatial_by_definition(samples, valid, stats, K, alpha, beta, aggressive):
    """algorithm.md eq. 1-4 (normal mode: counted samples only, taps off the image skipped,
    mu = the mean): F(i) = mu_i + sum_{j != i, k} (v_j(k) - mu_i) w_ijk / sum w_ijk,
    w = exp(-B / (sigma_j^2 G ((1 - alpha) S + alpha) L)); a neighbour with variance 0 adds
    nothing; pixel i with variance 0, or no weight, gives mu_i."""
    x = samples.astype(np.float64)
    n, mu, var, lo, hi = (np.asarray(a, np.float64) for a in stats)
    S, C, H, W = x.shape
    R = (K - 1) // 2
    corner = math.sqrt(2) * R
    out = mu.copy()
    for c in range(C):
        for y in range(H):
            for xx in range(W):
                if not (var[c, y, xx] > 0 and n[c, y, xx] > 0):
                    continue
                mi, si = mu[c, y, xx], math.sqrt(var[c, y, xx]) * (1 + beta)
                num = den = 0.0
                for dy in range(-R, R + 1):
                    for dx in range(-R, R + 1):
                        yj, xj = y + dy, xx + dx
                        if (dy, dx) == (0, 0) or not (0 <= yj < H and 0 <= xj < W):
                            continue
                        vj = var[c, yj, xj]
                        if not (vj > 0 and n[c, yj, xj] > 0):
                            continue
                        mj = mu[c, yj, xj]
                        B = (mj - mi) ** 2
                        if aggressive:
                            B *= ((hi[c, yj, xj] - lo[c, yj, xj]) - (hi[c, y, xx] - lo[c, y, xx])) ** 2
                        d = math.hypot(dx, dy) / corner
                        G = 0.7 * math.sqrt(2 * math.pi) * math.exp(-d * d / (2 * 0.7 ** 2))
                        for s in range(S):
                            a = x[s, c, yj, xj]
                            if not (valid[s, yj, xj] and np.isfinite(a)):
                                continue
                            Sk = math.exp(-(a - mi) ** 2 / (2 * si * si)) * \
                                math.exp(-(a - mj) ** 2 / (2 * vj))
                            L = _soft_step(a, lo[c, yj, xj], hi[c, yj, xj]) if n[c, yj, xj] > 2 else 1.0
                            w = math.exp(-B / (vj * G * ((1 - alpha) * Sk + alpha) * L)) if B else 1.0
                            num, den = num + (a - mi) * w, den + w
                if den > 0:
                    out[c, y, xx] = mi + num / den
    return out


@pytest.mark.parametrize("vw", [1, 16])
@pytest.mark.parametrize("mode", ["aggressive", "gentle"])
def test_stage4_spatial_filter_by_definition(device, vw, mode):
    rng = np.random.default_rng(5)
    x, valid = _shot(rng, S=5, C=2, H=8, W=18, spread=0.4)
    x[:, :, :, 9:] *= 3.0                          # an edge: neighbours across it count little
    counted = valid[:, None].astype(bool) & np.isfinite(x)
    v = np.where(counted, x.astype(np.float64), np.nan)
    stats = np.stack([counted.sum(0), np.nanmean(v, 0), np.nanvar(v, 0), np.nanmin(v, 0),
                      np.nanmax(v, 0)]).astype(np.float32)
    stats[2, 0, 3, 4] = 0.0                        # a zero-variance pixel: passed through, skipped
    for K, alpha, beta in ((5, 0.005, 5.0), (3, 0.3, 1.0)):
        got = SpatialFilter(device, K=K, alpha=alpha, beta=beta, blur_mode=mode,
                            vector_width=vw).run(x, valid, stats)
        want = spatial_by_definition(x, valid, stats, K, alpha, beta, mode == "aggressive")
        np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-6)
        assert got[0, 3, 4] == stats[1, 0, 3, 4]
        assert np.abs(want - stats[1]).max() > 1e-3          # the filter did something
