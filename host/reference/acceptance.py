"""Stage 2b reference: which temporal samples belong (numpy float64, clarity first).

Between the gather (stage 2) and the blend (stage 3). Input: the gathered ``samples``
(S, C, H, W) and ``valid`` (S, H, W) of one centre frame (slot r = centre), optionally the gather's
identifier ``score`` (S, H, W) (Pref distance of each sample) and the source pixel footprint
``foot`` (H, W). Output: per-sample weights w (S, H, W) in [0, 1], the accepted mask
``accept = w >= 1/2`` (what stages 3-4 count as valid), the samples with a non-finite centre
repaired, and the per-channel spatial noise variance ``noise_var`` (C, H, W) of the centre frame.

Every tolerance is a multiple KAPPA (=3, the usual 3-sigma quantile of a normal statistic) of a
noise level measured on the data itself; nothing is in image units.

Rules (kernels/acceptance.cl follows them line for line):
- NaN policy: a sample is usable when its mask is 1 and all its channels are finite. A centre
  pixel that is not finite is replaced, per channel, by the mean of the usable temporal samples
  (then counts as usable); with none it becomes 0 and is marked unusable (weight 0).
- Luminance Y = mean of the channels. For each slot s != r, over the box of radius BOX around p
  (pixels where both slot s and the centre are usable): d = Y_s - Y_r, n pixels,
  m = mean(d), v = sum((d - m)^2) / (n - 1). Under "same light, same surface" d is zero-mean
  noise with variance v, so z^2 = n m^2 / v is a squared t statistic (~1 under the null).
  Light weight: w_light = exp(-(z^2 / KAPPA^2)^2 / 2): ~1 below 2 sigma, 0.61 at KAPPA,
  < 0.01 at 1.5 KAPPA. n < 2, or v = 0 with m != 0, gives w_light = 0 (nothing says it belongs);
  v = 0 with m = 0 gives 1 (identical frames).
- Consistency: e = Y_s(p) - median of the pixel's usable Y (centre included), compared with the spread of such differences around p:
  c = e^2 / (KAPPA^2 v); w_cons = exp(-c^2 / 2) (the same smooth step). v = 0: 1 if e = 0 else 0.
- Structure: nvY (H, W) = the spatial noise variance of the centre's luminance Y_r, computed as
  noise_var below but on Y instead of one channel (the gathered centre, usable pixels). Under
  "same light, same surface" d is the difference of two independent noisy values, so v ~ 2 nvY.
  A structured change (a highlight moving across a glossy floor, a shadow edge, a misregistered
  texture) leaves m ~ 0, hence z^2 small, but inflates v. q = v / (2 nvY) (~1 under the null);
  w_struct = exp(-(q / KAPPA)^2 / 2): 0.95 at q = 1, 0.61 at q = KAPPA, 0.32 at 1.5 KAPPA,
  0.14 at 2 KAPPA. nvY = 0: q = 0 if v = 0 else +inf (a flat centre admits only an identical
  sample).
- Registration (only with score and foot, foot > 0): u = score / foot is the sample's
  misregistration in pixels of the source surface; w_reg = exp(-u^2 / 2) (one pixel = one sigma:
  a read one pixel off samples the neighbour's texture, half a pixel off still mostly the pixel).
- Seen through (only with ``seen``, --seen-through): t (H, W) = the share of the centre pixel
  seen through glass, in [0, 1] (quieten.shot.inputs.seen_through_share); w_seen = 1 - t. The
  vectors follow the glass's surface, not what is seen through it, so a temporal sample there
  shows another point of the scene; 1 - t keeps the share that is the surface's own.
- w_s = w_light * w_cons * w_struct * w_reg * w_seen for usable samples with n >= 2, 0
  otherwise; centre w_r = 1 when usable.
- noise_var (C, H, W): per channel, the spatial noise variance of the centre frame: over the box,
  the mean of the squared differences of horizontal and of vertical neighbours (both usable), half
  of the smaller of the two (a textured axis inflates only its own estimate). 0 where the box has
  no such pair.

Light match (--light-match gain; :func:`light_match`, after the above): per non-centre slot s
and channel c, over the (2 LEVEL_BOX + 1)^2 box around p (zero outside the image; pixels where
slot s and the centre are both usable), A = the sum of the centre's values, B = the sum of the
sample's; its level gain g_c = A / B where A, B and g are all >= FLT_MIN and g finite in float32
(a sum below FLT_MIN: no level; the same on a device that flushes denormals), else the slot has
no matched sample at p. The matched window: slot s's sample times its gains (every channel) where
all its gains exist (else unusable), the centre slot as gathered. The rules above weigh it at
tolerance MATCH_KAPPA (registration and seen-through factors as the sample's own), and a
non-centre sample whose matched weight is larger than its own takes the matched sample and
weight; the confidence again. Why: where the light changes smoothly over the box (a sweeping
spot's falloff, a flickering lamp), a sample the light test rejects still shows the same detail
at another level; the stricter tolerance keeps out what a level cannot explain (moving shadow
edges, disocclusions).

Range of the squares: z^2 and c are ratios of squares, so any common scale of d, m and e cancels.
The float64 squares here cannot underflow or overflow for float32 inputs, so the reference uses
them as they are; the float32 kernel divides d - m and e by sc, the power of two just above the
box's largest |d|, before squaring (denormal-sized samples squared to var = 0 and every non-centre
sample was rejected), which gives the unscaled bits wherever those stayed in float32 range.
q is a ratio of squares as well: the kernel computes nvY once per pixel on the Y neighbour
differences divided by their own power of two sn = 2^nexp (just above the box's largest |Y
neighbour difference|; 1 when that is 0 or not finite), and with sc = 2^sexp forms
q = (var / (2 nvY)) 2^(2 (sexp - nexp)) (its var and nvY being the scaled ones) by ldexp, an exact
power of two; an overflow to +inf gives w_struct = 0, as the true ratio would.
noise_var is a variance stored in float32 and is not scaled: below FLT_MIN it is a denormal or 0.
"""
from __future__ import annotations

import numpy as np

from quieten.method import BOX, KAPPA, LEVEL_BOX, MATCH_KAPPA  # noqa: F401 (re-exported)
from quieten.reference.temporal_blend import nanmedian


def _boxsum(a: np.ndarray, R: int) -> np.ndarray:
    """Sum over the (2R+1)^2 box around each pixel of the last two axes, zero outside: the
    (2R+1)^2 shifted copies added directly (a summed-area table's differences cancel
    catastrophically next to a huge value elsewhere in its rows and columns: a 1e38 sample put
    errors of ~1e22 into boxes that do not hold it)."""
    H, W = a.shape[-2:]
    p = np.pad(a, [(0, 0)] * (a.ndim - 2) + [(R, R), (R, R)])
    out = np.zeros(p.shape[:-2] + (H, W), np.result_type(a.dtype, np.float64))
    for dy in range(2 * R + 1):
        for dx in range(2 * R + 1):
            out = out + p[..., dy:dy + H, dx:dx + W]
    return out


def smooth_step(q2):
    """exp(-q2^2 / 2) for q2 = (statistic / tolerance)^2: flat near 0, smooth fall past 1."""
    with np.errstate(over="ignore", invalid="ignore"):
        return np.exp(-0.5 * np.square(q2))


def usable(samples, valid):
    v = np.asarray(samples, np.float64)
    return (np.asarray(valid) != 0) & np.all(np.isfinite(v), axis=1)


def repair_centre(samples, ok):
    """(C, H, W) centre of samples with non-finite pixels repaired, and whether it is usable."""
    v = np.asarray(samples, np.float64)
    S = v.shape[0]
    r = (S - 1) // 2
    others = ok.copy()
    others[r] = False
    n = others.sum(0)
    with np.errstate(invalid="ignore", over="ignore"):
        tot = np.zeros(v.shape[1:])
        for s in range(S):                       # slot order, as the kernel sums
            tot = tot + np.where(others[s][None], v[s], 0.0)
        fill = np.where(n > 0, tot / np.maximum(n, 1), 0.0)
    centre = np.where(ok[r][None], v[r], fill)
    return centre, ok[r] | (n > 0)


def noise_variance(centre, ok, R: int = BOX):
    """(C, H, W) spatial noise variance of the centre frame (see module doc)."""
    C, H, W = centre.shape
    est = []
    for axis in (2, 1):
        s2 = np.zeros((C, H, W))
        n = np.zeros((H, W))
        if centre.shape[axis] >= 2:
            a = [slice(None)] * 3
            b = [slice(None)] * 3
            a[axis], b[axis] = slice(1, None), slice(None, -1)
            pair = ok[tuple(a)[1:]] & ok[tuple(b)[1:]]
            with np.errstate(invalid="ignore", over="ignore"):
                d2 = np.where(pair[None], (centre[tuple(a)] - centre[tuple(b)]) ** 2, 0.0)
            s2[tuple(b)] = d2           # a pair counts at its first (left / upper) pixel
            n[tuple(b)[1:]] = pair
        est.append((_boxsum(s2, R), _boxsum(n, R)))
    out = []
    for s2, n in est:
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            out.append(np.where(n > 0, s2 / np.maximum(n, 1), np.inf))
    v = 0.5 * np.minimum(out[0], out[1])
    return np.where(np.isfinite(v), v, 0.0)


def acceptance(samples, valid, score=None, foot=None, *, kappa: float = KAPPA,
                   box: int = BOX, use_light=True, use_cons=True, use_struct=True,
                   use_reg=True, cw: int | None = None, seen=None):
    """-> (weights (S,H,W), centre (C,H,W) repaired, noise_var (C,H,W), confidence (H,W)).

    The box statistics and the noise variance use the samples as gathered (usable ones only); the
    repaired centre serves only its own pixel's tests and output.

    ``cw`` (light AOVs, --light-aov): only the first cw channels (the main pass's) decide which
    samples are usable and give the luminance and the noise variance (then (cw,H,W)); every
    channel's centre is repaired from the same usable samples, which is linear in an AOV.
    """
    v_all = np.asarray(samples, np.float64)
    cw = v_all.shape[1] if cw is None else int(cw)
    v = v_all[:, :cw]
    ok = usable(v, valid)
    S, C, H, W = v.shape
    r = (S - 1) // 2
    centre_all, centre_ok = repair_centre(v_all, ok)
    centre = centre_all[:cw]
    with np.errstate(invalid="ignore", over="ignore"):
        Y = np.where(ok[:, None], v, 0.0).mean(1)
        Yc = centre.mean(0)
    # robust centre: the median of the pixel's usable Y (repaired centre included), so a
    # firefly at the centre does not reject every temporal sample
    okc = ok.copy()
    okc[r] = centre_ok
    Yall = Y.copy()
    Yall[r] = Yc
    Ym = nanmedian(np.where(okc, Yall, np.nan))
    # noise level of the centre's luminance (gathered values, zeros where unusable)
    nvY = noise_variance(Y[r][None], ok[r], box)[0]
    w = np.zeros((S, H, W))
    w[r] = centre_ok
    k2 = kappa * kappa
    for s in range(S):
        if s == r:
            continue
        both = ok[s] & ok[r]
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            d = np.where(both, Y[s] - Y[r], 0.0)
            n = _boxsum(both.astype(np.float64), box)
            m = _boxsum(d, box) / n
            # two-pass: squared deviations from this pixel's own box mean
            dev2 = np.zeros((H, W))
            for dy in range(-box, box + 1):
                for dx in range(-box, box + 1):
                    sd = _shift(d, dy, dx)
                    sb = _shift(both, dy, dx)
                    dev2 = dev2 + np.where(sb, (sd - m) ** 2, 0.0)
            var = dev2 / (n - 1)
            z2 = np.where(var > 0, n * m * m / var, np.where(m == 0, 0.0, np.inf))
            e = Y[s] - Ym
            c = np.where(var > 0, e * e / (k2 * var), np.where(e == 0, 0.0, np.inf))
            q = np.where(nvY > 0, var / (2.0 * nvY), np.where(var == 0, 0.0, np.inf))
        ws = np.where(n >= 2, 1.0, 0.0)
        if use_light:
            ws = ws * smooth_step(z2 / k2)
        if use_cons:
            ws = ws * smooth_step(c)
        if use_struct:
            ws = ws * smooth_step(q / kappa)
        if use_reg and score is not None and foot is not None:
            with np.errstate(invalid="ignore", divide="ignore"):
                u = np.where(foot > 0, np.asarray(score, np.float64)[s] / foot, 0.0)
            ws = ws * np.exp(-0.5 * u * u)
        if seen is not None:
            ws = ws * (1.0 - np.asarray(seen, np.float64))
        w[s] = np.where(ok[s] & np.isfinite(ws), ws, 0.0)
    conf = confidence(w)
    nv = noise_variance(np.where(ok[r][None], v[r], 0.0), ok[r], box)
    return w, centre_all, nv, conf


def joint_acceptance(samples, valid, score=None, foot=None, *, cw: int, kappa: float = KAPPA,
                     box: int = BOX, seen=None):
    """Light AOVs under --aov-accept joint: :func:`acceptance` of the main pass (its first cw
    channels weigh, ``cw``), each non-centre weight then lowered to the smallest of it and
    each AOV's weight: the same rules on one channel, the mean of the main pass's cw channels
    and that AOV's (the luminance of both together, so an AOV vetoes a sample only where its
    change shows above the beauty's noise too: a pass that is black or noise-free somewhere
    would otherwise reject any change there, however small; the kernel divides each term
    before adding, so that values near FLT_MAX do not overflow); its registration and
    seen-through factors are the main pass's, counted once. One weight per sample for every channel: stage
    3 stays one linear operator for all passes. The AOVs are the channels after the first cw,
    cw at a time. An AOV sample that is not finite is unusable to that test, so the sample
    gets weight 0. The centre keeps the main pass's weight, and the confidence is that of the
    joint weights.
    -> (weights (S,H,W), centre (C,H,W), noise_var (cw,H,W), confidence (H,W))."""
    v = np.asarray(samples, np.float64)
    if (v.shape[1] - cw) % cw:
        raise ValueError("joint acceptance needs whole passes of the main pass's channels")
    w, centre, nv, _ = acceptance(v, valid, score, foot, kappa=kappa, box=box, cw=cw, seen=seen)
    others = np.arange(v.shape[0]) != (v.shape[0] - 1) // 2
    for k in range((v.shape[1] - cw) // cw):
        both = np.concatenate([v[:, :cw], v[:, cw * (k + 1):cw * (k + 2)]], axis=1)
        with np.errstate(invalid="ignore", over="ignore"):
            test = (both / (2 * cw)).sum(axis=1, keepdims=True)
        wk = acceptance(test, valid, kappa=kappa, box=box)[0]
        w[others] = np.minimum(w[others], wk[others])
    return w, centre, nv, confidence(w)


FLT_MIN = float(np.finfo(np.float32).tiny)
FLT_MAX = float(np.finfo(np.float32).max)


def level_gains(samples, valid, level_box: int = LEVEL_BOX):
    """(S, C, H, W) per-channel level gains of each slot to the centre (module doc, light match),
    NaN where a slot has none; the centre slot's are 1."""
    v = np.asarray(samples, np.float64)
    S, C = v.shape[:2]
    r = (S - 1) // 2
    ok = usable(v, valid)
    g = np.ones(v.shape)
    for s in range(S):
        if s == r:
            continue
        both = (ok[s] & ok[r])[None]
        with np.errstate(invalid="ignore", over="ignore"):
            a = _boxsum(np.where(both, v[r], 0.0), level_box)
            b = _boxsum(np.where(both, v[s], 0.0), level_box)
            gs = a / np.where(b >= FLT_MIN, b, np.nan)
        fine = (a >= FLT_MIN) & (b >= FLT_MIN) & (a <= FLT_MAX) & (b <= FLT_MAX) \
            & (gs >= FLT_MIN) & (gs <= FLT_MAX)
        g[s] = np.where(fine, gs, np.nan)
    return g


def matched_window(samples, valid, level_box: int = LEVEL_BOX):
    """(samples (S,C,H,W), mask (S,H,W)) of the light match's matched window: each non-centre
    sample times its level gains where every channel has one (else 0, unusable), the centre
    slot as gathered."""
    v = np.asarray(samples, np.float64)
    r = (v.shape[0] - 1) // 2
    g = level_gains(v, valid, level_box)
    has = np.all(np.isfinite(g), axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        mv = np.where(has[:, None], v * np.where(np.isfinite(g), g, 0.0), 0.0)
    mv[r] = v[r]
    mvalid = (np.asarray(valid) != 0) & has
    mvalid[r] = np.asarray(valid)[r] != 0
    return mv, mvalid


def light_match(samples, valid, weights, score=None, foot=None, *, seen=None,
                kappa: float = MATCH_KAPPA, box: int = BOX, level_box: int = LEVEL_BOX):
    """--light-match gain after :func:`acceptance`'s ``weights`` (module doc, light match).
    -> (samples (S,C,H,W) with the matched samples taken, weights (S,H,W), confidence (H,W))."""
    v = np.asarray(samples, np.float64)
    w = np.array(weights, np.float64)
    r = (v.shape[0] - 1) // 2
    mv, mvalid = matched_window(v, valid, level_box)
    wm = acceptance(mv, mvalid, score, foot, kappa=kappa, box=box, seen=seen)[0]
    take = wm > w
    take[r] = False
    out = np.where(take[:, None], mv, v)
    w = np.where(take, wm, w)
    return out, w, confidence(w)


def confidence(w):
    """Effective number of samples (sum w)^2 / sum w^2 (Kish); 0 where every weight is 0."""
    s1 = w.sum(0)
    s2 = (w * w).sum(0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(s2 > 0, s1 * s1 / s2, 0.0)


def _shift(a, dy, dx):
    """a[y + dy, x + dx] with zeros (False) outside."""
    H, W = a.shape
    out = np.zeros_like(a)
    ys, yd = (slice(dy, H), slice(0, H - dy)) if dy >= 0 else (slice(0, H + dy), slice(-dy, H))
    xs, xd = (slice(dx, W), slice(0, W - dx)) if dx >= 0 else (slice(0, W + dx), slice(-dx, W))
    out[yd, xd] = a[ys, xs]
    return out

