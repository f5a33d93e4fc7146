"""Stage 4 reference (numpy float64), the default spatial filter: variance-normalised patch
non-local means on stage 3's blend (Rousselle, Knaus, Zwicker 2012, "Adaptive rendering with
non-local means filtering"), with feature weights from the guide layers (Rousselle, Manzi,
Zwicker 2013, "Robust denoising using feature and color information": the smaller of the colour
and feature weights) and a firefly guard. kernels/nlm_filter.cl computes the same in float32.

Inputs: ``blend`` u0 (C, H, W) (stage 3's T), the stage 3 ``count`` and ``var`` planes (C, H, W)
(var: the variance of one accepted sample, or stage 2b's spatial noise variance where fewer than
MIN_COUNT = 3 were accepted: quieten.reference.temporal_blend), optional ``guides`` (NG, H, W)
of the centre frame with ``guide_scale`` (NG,) = 1 / (sqrt(2) h_g) (quieten.guides).

1. Variance of the blend: vr = var / (n - 1) where n >= 3 (var is the population variance of
   the n accepted samples; the unbiased one over n), var / max(n, 1) below (the spatial estimate
   of one sample, over the samples there are). vs = the mean of vr over the 3x3 box (pixels in
   the image): a variance from 3-5 samples is itself very noisy.
2. Firefly guard (``firefly`` = g > 0; 0 = off): per channel, m = the largest finite u0 of the 8
   neighbours (in the image), s^2 = their largest vr; u = m + g s where u0 > m + g s and the
   pixel's own vr > s^2 (a neighbour existing). An isolated bright value whose own noise is
   larger than any neighbour's (one bright sample among the accepted ones) is cut to what the
   neighbours allow; a consistent highlight (its samples agree: small vr) and noise-free frames
   are left alone, and so is a value that is not finite. u is what is filtered.
3. The taps: the offsets o = (dy, dx) of the search window, the disc dx^2 + dy^2 <= R^2 + R
   (radius R + 1/2, R = ``search``; :func:`window_offsets`): 69 taps at R = 4 where the square
   has 81, the corners' 12 being the farthest (5dd71a4:docs/benchmarks.md: the same error, 15 % less
   time). Per-pixel distance of x to its neighbour at offset o (q = x + o, clamped to the
   image), per channel c, then the mean over the channels:
       t_c = ((u_x - u_q)^2 - (vs_x + min(vs_x, vs_q))) / (k^2 (vs_x + vs_q) + EPS (u_x^2 + u_q^2))
   (0 when the denominator is 0, i.e. all four are 0). The numerator subtracts the expected
   squared difference of two noisy values (the min() keeps a noisy neighbour from making itself
   look close); the denominator normalises by the noise, so d ~ 0 means "equal within the noise".
   EPS (relative, 1e-4) is the floor where both variances are 0: noise-free values differing by
   more than ~1 % are apart. t is homogeneous of degree 0 in (u, sqrt(vs)): the distance does not
   depend on the image's scale. D_o(x) = mean_c t_c; +inf where it is not finite (NaN or Inf
   in u or vs: such taps count 0).
4. Patch distance: P_o(p) = the mean of D_o over the (2f+1)^2 box around p, box pixels clamped
   to the image (replicated edges). dc = max(0, P_o(p)).
5. Feature distance (guides; Rousselle, Manzi, Zwicker 2013): per guide channel g, a floor
   tau_g = feature_floor / scale_g^2 (= feature_floor x 2 h_g^2, the window's bandwidth; a
   feature with scale 0 is off: tau infinite) and the squared gradient of the centre frame's
   guide G_g(p) = ((g(x+1) - g(x-1)) / 2)^2 + ((g(y+1) - g(y-1)) / 2)^2 (indices clamped to the
   image); the channel's inverse bandwidth b_g(p) = min(1 / (feature_k^2 n_f max(tau_g, G_g(p))),
   FLT_MAX) (n_f the channel count of its feature, ``guide_features``; a NaN gradient counts as
   0, an infinite one turns the channel off). df = sum_g (g_q - g_p)^2 b_g(p) at the tap
   q = p + o itself (a non-finite difference, or a channel with b = 0, adds 0: unknown guide): the sum over the features
   of their channels' mean. The gradient term is why: where a guide changes fast (an edge, or a
   guide that is itself noisy, as normals and albedo seen through rough glossy bounces are) its
   differences count less, so a noisy guide cannot forbid the averaging its own noise calls for.
   The tap's weight is w = exp(-max(dc, df)) (the smaller of the colour and feature weights: a
   tap must be close in colour and in features), 0 where max(dc, df) >= E_CUT = 40 (exp(-40)
   ~ 4e-18 next to the centre's weight 1 changes nothing, and float32 weights and products far
   below it are denormal numbers, which CPUs compute up to 100x slower); taps off the image
   count 0; the centre tap has weight 1.
6. Output: F_c(p) = sum_o w_o u_c(p + o) / sum_o w_o, the same weights for every channel. A tap
   of weight 0 adds nothing (an Inf value there does not make NaN); a centre that is not finite
   stays as it is, and so does a pixel without noise (vs = 0 in every channel: nothing to
   remove; noise-free frames come out unchanged, as in the paper's filter).

Light AOVs (``aov_map``, --light-aov): the last len(aov_map) channels are AOV channels, AOV
channel j following weighting channel aov_map[j] (one of the first CW). Steps 1, 3 and 6's
"no noise" test use the weighting channels only (the distance is their mean); step 2 cuts AOV
channel j by the factor cap / u0 of its weighting channel where that channel is cut and u0 > 0
(uncut elsewhere), never by a guard of its own; step 6 applies the same weights to it. For
fixed main-pass inputs the output is therefore linear in each AOV.

Joint distance (``joint``, --aov-distance; AOV channels then have their own count and var,
quieten.reference.temporal_blend apply_to_aovs aov_stats): step 1 gives each AOV channel its
own vs, and step 3's D_o reads every pass, each channel's t_c normalised by its own noise:
``'beauty'`` the mean over the weighting channels (the above), ``'mean'`` the mean over all C
channels, ``'max'`` the largest of the passes' own means (the beauty's CW channels, then each
AOV's CW channels in order; +inf where one is not finite). The weights stay one set for every
channel: the same operator is applied to every pass, so passes that add up still do (not
linear in an AOV any more: its values shape the weights). Step 6's "no noise" test still reads
the weighting channels.
"""
from __future__ import annotations

import numpy as np

from quieten.guides import check_stack, feature_sizes
from quieten.method import in_search_window

MIN_COUNT = 3        # as quieten.reference.temporal_blend.MIN_COUNT (var: temporal at or above)
EPS = 1e-4           # relative floor of the distance's denominator (step 3)
FLT_MAX = float(np.finfo(np.float32).max)   # the largest inverse bandwidth (step 5)
E_CUT = 40.0         # a tap whose distance reaches this counts 0 (step 5)


def blend_variance(count, var) -> np.ndarray:
    """Step 1 before smoothing: the variance of the blend, (C, H, W) float64."""
    n = np.asarray(count, np.float64)
    v = np.asarray(var, np.float64)
    return np.where(n >= MIN_COUNT, v / np.maximum(n - 1.0, 1.0), v / np.maximum(n, 1.0))


def _box_mean3(a: np.ndarray) -> np.ndarray:
    """Mean over the 3x3 box of the pixels in the image (last two axes)."""
    H, W = a.shape[-2:]
    pa = np.pad(a, [(0, 0)] * (a.ndim - 2) + [(1, 1), (1, 1)])
    pn = np.pad(np.ones((H, W)), 1)
    s = np.zeros(a.shape)
    n = np.zeros((H, W))
    with np.errstate(invalid="ignore", over="ignore"):
        for dy in range(3):
            for dx in range(3):
                s = s + pa[..., dy:dy + H, dx:dx + W]
                n = n + pn[dy:dy + H, dx:dx + W]
    return s / n


def prepare(blend, count, var, firefly: float = 0.0, aov_map=(), aov_noise: bool = False):
    """Steps 1-2: (u, vs), each (C, H, W) float64 (with ``aov_map``: u of every channel, vs of
    the weighting channels; with ``aov_noise`` too vs of the AOV channels from their own count
    and var)."""
    if len(aov_map):
        b = np.asarray(blend, np.float64)
        cw = b.shape[0] - len(aov_map)
        n, v = np.asarray(count)[:cw], np.asarray(var)[:cw]
        u, vs = prepare(b[:cw], n, v, firefly)
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            f = np.where((u != b[:cw]) & (b[:cw] > 0), u / b[:cw], 1.0)  # the cut as a factor
        idx = np.asarray(aov_map, int)
        a = b[cw:]
        with np.errstate(invalid="ignore", over="ignore"):
            ua = np.where(f[idx] != 1.0, a * f[idx], a)
        if aov_noise:
            vs = np.concatenate([vs, _box_mean3(blend_variance(np.asarray(count)[cw:],
                                                               np.asarray(var)[cw:]))])
        return np.concatenate([u, ua]), vs
    u0 = np.asarray(blend, np.float64)
    vr = blend_variance(count, var)
    vs = _box_mean3(vr)
    if not firefly:
        return u0.copy(), vs
    C, H, W = u0.shape
    m = np.full((C, H, W), -np.inf)
    s2 = np.zeros((C, H, W))
    pu = np.pad(u0, ((0, 0), (1, 1), (1, 1)), constant_values=np.nan)
    pv = np.pad(vr, ((0, 0), (1, 1), (1, 1)), constant_values=0.0)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            nu = pu[:, 1 + dy:1 + dy + H, 1 + dx:1 + dx + W]
            nu = np.where(np.isfinite(nu), nu, np.nan)
            m = np.fmax(m, nu)
            s2 = np.maximum(s2, pv[:, 1 + dy:1 + dy + H, 1 + dx:1 + dx + W])
    with np.errstate(invalid="ignore", over="ignore"):
        cap = m + firefly * np.sqrt(s2)
        u = np.where((m > -np.inf) & np.isfinite(u0) & (u0 > cap) & (vr > s2), cap, u0)
    return u, vs


def pixel_distance(ux, uq, vx, vq, k: float) -> np.ndarray:
    """Step 3's t_c for arrays of the same shape (NaN where not finite)."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        num = (ux - uq) ** 2 - (vx + np.minimum(vx, vq))
        den = k * k * (vx + vq) + EPS * (ux * ux + uq * uq)
        t = np.where(den == 0, np.where(num == 0, 0.0, np.nan), num / den)
    return t


def guide_gradient2(g) -> np.ndarray:
    """Step 5's G: the squared central-difference gradient of each plane of (NG, H, W), indices
    clamped to the image."""
    g = np.asarray(g, np.float64)
    H, W = g.shape[-2:]
    xm, xp = np.clip(np.arange(W) - 1, 0, W - 1), np.clip(np.arange(W) + 1, 0, W - 1)
    ym, yp = np.clip(np.arange(H) - 1, 0, H - 1), np.clip(np.arange(H) + 1, 0, H - 1)
    with np.errstate(invalid="ignore", over="ignore"):
        gx = 0.5 * (g[..., xp] - g[..., xm])
        gy = 0.5 * (g[..., yp, :] - g[..., ym, :])
        return gx * gx + gy * gy


def inverse_bandwidth(g, guide_scale, guide_features, feature_k: float,
                      feature_floor: float) -> np.ndarray:
    """Step 5's b_g(p), (NG, H, W) float64."""
    g = np.asarray(g, np.float64)
    sizes = feature_sizes(guide_features, g.shape[0])
    n_f = np.repeat(np.asarray(sizes, np.float64), sizes)[:, None, None]
    sc = np.asarray(guide_scale, np.float64).reshape(-1)[:, None, None]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        tau = np.where(sc != 0, feature_floor / (sc * sc), np.inf)
        m = np.fmax(tau, guide_gradient2(g))
        return np.minimum(1.0 / (feature_k * feature_k * n_f * m), FLT_MAX)


def window_offsets(search: int) -> list[tuple[int, int]]:
    """The search window's taps (dy, dx), row-major: the disc dx^2 + dy^2 <= search^2 + search
    (step 3), the centre among them."""
    r = int(search)
    return [(dy, dx) for dy in range(-r, r + 1) for dx in range(-r, r + 1)
            if in_search_window(dy, dx, r)]


def nlm_filter(blend, count, var, *, search: int = 4, patch: int = 2, k: float = 1.0,
               firefly: float = 2.0, guides=None, guide_scale=None, guide_features=None,
               feature_k: float = 0.85, feature_floor: float = 0.25,
               return_weights: bool = False, aov_map=(), joint: str = "beauty"):
    """-> filtered (C, H, W) float64 (and with return_weights the (O, H, W) tap weights, in the
    order of :func:`window_offsets`). ``aov_map``: light AOVs, ``joint`` their distance
    ('beauty', 'mean', 'max': module doc)."""
    if search < 0 or patch < 0:
        raise ValueError("search and patch radii must be >= 0")
    if not k > 0 or not feature_k > 0 or not feature_floor > 0:
        raise ValueError("k, feature_k and feature_floor must be > 0")
    if joint not in ("beauty", "mean", "max"):
        raise ValueError(f"joint must be 'beauty', 'mean' or 'max', not {joint!r}")
    joint = joint if len(aov_map) else "beauty"
    u_all, vs_all = prepare(blend, count, var, firefly, aov_map, joint != "beauty")
    cw = u_all.shape[0] - len(aov_map)
    if joint == "max" and len(aov_map) % cw:
        raise ValueError("joint 'max' needs whole passes of the weighting channels")
    u, vs = u_all[:cw], vs_all[:cw]
    ud, vd = (u, vs) if joint == "beauty" else (u_all, vs_all)   # what the distance reads
    C, H, W = u.shape
    NG = 0
    if guides is not None:
        g, gs = check_stack(guides, guide_scale, H, W)
        NG = g.shape[0]
        b = inverse_bandwidth(g, gs, guide_features, feature_k, feature_floor)
    ys, xs = np.arange(H), np.arange(W)
    Z = np.zeros((H, W))
    V = np.zeros(u_all.shape)
    weights = []
    for dy, dx in window_offsets(search):
        yq, xq = np.clip(ys + dy, 0, H - 1), np.clip(xs + dx, 0, W - 1)
        inside = ((ys + dy >= 0) & (ys + dy < H))[:, None] & \
                 ((xs + dx >= 0) & (xs + dx < W))[None, :]
        if dy == 0 and dx == 0:
            w = np.ones((H, W))
        else:
            uq, vq = ud[:, yq[:, None], xq[None, :]], vd[:, yq[:, None], xq[None, :]]
            t = pixel_distance(ud, uq, vd, vq, k)
            if joint == "max":   # each pass's mean, +inf where not finite; the largest
                Dp = t.reshape(-1, cw, H, W).mean(axis=1)
                D = np.where(np.isfinite(Dp), Dp, np.inf).max(axis=0)
            else:
                D = t.mean(axis=0)
                D = np.where(np.isfinite(D), D, np.inf)
            pd = np.pad(D, patch, mode="edge")
            P = np.zeros((H, W))
            for ty in range(2 * patch + 1):
                for tx in range(2 * patch + 1):
                    P = P + pd[ty:ty + H, tx:tx + W]
            P = P / (2 * patch + 1) ** 2
            e = np.maximum(P, 0.0)
            if NG:
                with np.errstate(invalid="ignore", over="ignore"):
                    d = g[:, yq[:, None], xq[None, :]] - g
                    df = np.sum(np.where(np.isfinite(d) & (b > 0), d * d * b, 0.0), axis=0)
                e = np.maximum(e, df)
            w = np.where(inside & (e < E_CUT), np.exp(-np.minimum(e, E_CUT)), 0.0)
        weights.append(w)
        uq = u_all[:, yq[:, None], xq[None, :]]
        Z = Z + w
        with np.errstate(invalid="ignore", over="ignore"):
            V = V + np.where(w[None] > 0, w[None] * uq, 0.0)
    out = V / Z[None]
    noisy = np.any(np.sqrt(vs) != 0, axis=0)[None]   # as the kernel tests its sd plane
    # a weighted sum past FLT_MAX (values near it) cannot be held by the float32 kernel: the
    # centre passes through unfiltered there, finite (issue 28)
    out = np.where(np.isfinite(u_all) & noisy & (np.abs(V) <= FLT_MAX), out, u_all)
    return (out, np.stack(weights)) if return_weights else out


def nlm_filter_direct(blend, count, var, *, search: int = 4, patch: int = 2, k: float = 1.0,
                      firefly: float = 2.0, guides=None, guide_scale=None,
                      guide_features=None, feature_k: float = 0.85,
                      feature_floor: float = 0.25) -> np.ndarray:
    """The same filter written pixel by pixel from the formulas of the module doc (steps 3-6
    per pixel and tap, the patch summed term by term): slow, for tiny images, a check on
    :func:`nlm_filter`'s whole-image arrangement."""
    u, vs = prepare(blend, count, var, firefly)
    C, H, W = u.shape
    g = None if guides is None else np.asarray(guides, np.float64)
    gs = None if guides is None else np.asarray(guide_scale, np.float64).reshape(-1)

    def cl(y, x):
        return min(max(y, 0), H - 1), min(max(x, 0), W - 1)

    sizes = None if g is None else ([g.shape[0]] if guide_features is None else list(guide_features))
    n_of = None if g is None else [n for n in sizes for _ in range(n)]

    def bandwidth(i, y, x):
        """b_i at (y, x): step 5 for one channel and pixel."""
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            gx = 0.5 * (g[i, y, min(x + 1, W - 1)] - g[i, y, max(x - 1, 0)])
            gy = 0.5 * (g[i, min(y + 1, H - 1), x] - g[i, max(y - 1, 0), x])
            G = gx * gx + gy * gy
            tau = feature_floor / (gs[i] * gs[i]) if gs[i] != 0 else np.inf
            m = tau if np.isnan(G) else max(tau, G)
            return min(1.0 / (feature_k * feature_k * n_of[i] * m), FLT_MAX)

    def D(y, x, dy, dx):
        qy, qx = cl(y + dy, x + dx)
        ts = []
        for c in range(C):
            ts.append(pixel_distance(np.float64(u[c, y, x]), np.float64(u[c, qy, qx]),
                                     np.float64(vs[c, y, x]), np.float64(vs[c, qy, qx]), k))
        m = float(np.mean(ts))
        return m if np.isfinite(m) else np.inf

    out = np.array(u)
    noisy = np.any(np.sqrt(vs) != 0, axis=0)
    for y in range(H):
        for x in range(W):
            num = np.zeros(C)
            den = 0.0
            for dy in range(-search, search + 1):
                for dx in range(-search, search + 1):
                    if not in_search_window(dy, dx, search):
                        continue   # outside the disc (step 3)
                    qy, qx = y + dy, x + dx
                    if not (0 <= qy < H and 0 <= qx < W):
                        continue
                    if dy == 0 and dx == 0:
                        w = 1.0
                    else:
                        tot = 0.0
                        for ty in range(-patch, patch + 1):
                            for tx in range(-patch, patch + 1):
                                py, px = cl(y + ty, x + tx)
                                tot += D(py, px, dy, dx)
                        e = max(tot / (2 * patch + 1) ** 2, 0.0)
                        if g is not None:
                            df = 0.0
                            for i in range(g.shape[0]):
                                d = g[i, qy, qx] - g[i, y, x]
                                bi = bandwidth(i, y, x)
                                if np.isfinite(d) and bi > 0:
                                    df += d * d * bi
                            e = max(e, df)
                        w = float(np.exp(-e)) if e < E_CUT else 0.0
                    den += w
                    if w > 0:
                        num += w * u[:, qy, qx]
            for c in range(C):
                out[c, y, x] = num[c] / den if np.isfinite(u[c, y, x]) and noisy[y, x] \
                    else u[c, y, x]
    return out
