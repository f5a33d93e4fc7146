"""Stage 4 reference (numpy float64): the temporally informed spatial filter, eq. 1-4 of
docs/algorithm.md, with the author's C++ (goddardl/temporalDenoise) as the rule book.

    F(i) = mu_i + sum_{j != i, k} (v_j(k) - mu_i) w_ijk / sum w_ijk
    w_ijk = exp(-B(i,j) / (sigma_j^2 G(i,j) ((1 - alpha) S_ijk + alpha) L_jk))

How it is computed (the device kernel does the same, in float32):
  * ratio = t^2 / G / (c L) with t = (mu_j - mu_i) / sigma_j * (C_j - C_i) (aggressive) or
    (mu_j - mu_i) / sigma_j (gentle): algebraically B / (sigma_j^2 G c L), but no value^4 term
    that overflows or underflows in float32; t = 0 when mu_j == mu_i or C_j == C_i.
  * The weights are normalised with a running maximum of the exponents (log-sum-exp), so a
    window whose weights are all below the float range still gives its weighted mean instead
    of falling back to mu_i. A tap whose exponent is NaN or -inf counts 0.
  * ``rules='goddard'`` also drops taps whose exponent is below float64's exp underflow
    (-745.13), where the C++'s pow(e, x) returns 0, so the two agree even there.

Rules (both modes): a neighbour with variance 0 (this covers the C++'s skip of empty
background, and its NaN weights from a zero deviation) or no counted sample adds nothing; the
centre tap is skipped; if pixel i's variance is 0 or no weight is left the output is mu_i.
Limit weight L: 1 when the neighbour has <= 2 samples (N = S slots under the Goddard rules, the
counted samples in normal mode), else the soft step of the C++.

Guides (normal mode only): ``guides`` (NG, H, W), the centre frame's guide planes (albedo,
normal, Pref, depth: quieten.guides) and ``guide_scale`` (NG,) = 1 / (sqrt(2) h_f) per channel.
Each tap's exponent gets -D(i,j), D = sum_g ((g_j - g_i) scale_g)^2, i.e. the weight is
multiplied by exp(-sum_f |g_f(j) - g_f(i)|^2 / (2 h_f^2)); a non-finite g_j - g_i adds 0 (the
guide is unknown there). D and the exponent overflow to inf as in float32 (the kernel's
arithmetic), so such taps count 0 on both sides.

Texture term (normal mode only): ``texture`` = kappa > 0 (0 = off). The aggressive term weighs a
neighbour by the difference of the sample ranges, so two texels of a fine texture whose ranges
agree get full weight however far apart their means are, and the texture is blurred. With the
term, each tap's exponent also gets -T(i,j), T = q^2 / 2, q = u^2, u = (mu_j - mu_i) / (kappa se),
se^2 = var_i / n_i + var_j / n_j: the difference of the two temporal means against its own
standard error (n = the counted samples). The weight is exp(-q^2 / 2), the smooth step of stage 2b
(flat below ~2 standard errors, 0.61 at kappa, < 0.01 at 1.5 kappa), with the same kappa = 3: a
neighbour whose mean lies outside the noise of the two means is different surface, not noise.
Float32 range, as the kernel: T above FLT_MAX is +inf (the tap counts 0); mu_j == mu_i gives 0.

Modes: ``rules='goddard'`` = the C++ exactly: stats from stage 3 under the Goddard rules,
samples zero-as-missing and replaced by the mean of the pixel's non-zero samples, all S slots
are taps, clamped edges, mu = the (defective) mean. ``'normal'``: only the counted (valid,
finite) samples are taps; ``edge`` 'clamp' or 'skip' (taps off the image add nothing);
``mu`` 'mean' or 'blend' (stage 3's T for mu_i and mu_j).
"""
from __future__ import annotations


import numpy as np

from quieten.guides import check_stack
from quieten.method import G_SIGMA, distance_weights  # noqa: F401 (G_SIGMA: re-exported)
from quieten.reference.temporal_blend import Stats, counted_mask, reference_fill

EXP_UNDERFLOW_F64 = -745.1332191019412  # below this, exp() in float64 returns 0
FLT_MAX = float(np.finfo(np.float32).max)
def texture_term(dmu, var_i, n_i, var_j, n_j, kappa: float):
    """T(i,j) of the texture term (module doc): q^2 / 2, q = (dmu / (kappa se))^2; float32
    overflow emulated (T > FLT_MAX -> inf); 0 where dmu == 0."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        se = np.sqrt(var_i / np.maximum(n_i, 1.0) + var_j / np.maximum(n_j, 1.0))
        u = np.asarray(dmu, np.float64) / (kappa * se)
        q = u * u
        T = 0.5 * q * q
    T = np.where((np.abs(u) > FLT_MAX) | (q > FLT_MAX) | (T > FLT_MAX) | np.isnan(T), np.inf, T)
    return np.where(dmu == 0, 0.0, T)


def soft_step(x, lo, hi):
    """The limit weight: 1 inside [lo, hi] away from the ends, x^2-shaped over the outer 10 %
    (x = 0.05 + 0.95 * position in the band), 0 outside. Same operation order as the C++."""
    x, lo, hi = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (x, lo, hi)))
    band = (hi - lo) * 0.1
    lower = lo + band
    upper = hi - band
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(x < lower, (x - lo) / (lower - lo),
                     np.where(x > upper, 1.0 - (x - upper) / (hi - upper), np.nan))
    t = 0.05 + t * 0.95
    out = np.where(np.isnan(t), 1.0, t * t)
    return np.where((x < lo) | (x > hi), 0.0, out)


def spatial_filter(samples: np.ndarray, valid: np.ndarray, stats: Stats,
                   blend: np.ndarray | None = None, *, K: int = 7, alpha: float = 0.005,
                   beta: float = 5.0, blur_mode: str = "aggressive", mu: str = "mean",
                   rules: str = "normal", edge: str | None = None,
                   guides: np.ndarray | None = None, guide_scale=None,
                   return_max_exponent: bool = False, texture: float = 0.0):
    """-> filtered (C, H, W) float64 (and, with return_max_exponent, the largest weight exponent
    per pixel, -inf where no tap counted: the condition factor of the float32 weights).
    ``stats`` as made by stage 3 in the same ``rules``."""
    if K < 1 or K % 2 == 0:
        raise ValueError(f"window K must be odd and >= 1, not {K}")
    if blur_mode not in ("aggressive", "gentle"):
        raise ValueError(f"blur_mode must be 'aggressive' or 'gentle', not {blur_mode!r}")
    if mu not in ("mean", "blend"):
        raise ValueError(f"mu must be 'mean' or 'blend', not {mu!r}")
    ref = rules == "goddard"
    if ref and mu != "mean":
        raise ValueError("the Goddard rules use the plain (defective) mean: mu='mean'")
    edge = edge or ("clamp" if ref else "skip")
    if ref and edge != "clamp":
        raise ValueError("the Goddard rules read clamped edges")
    v = np.asarray(samples, np.float64)
    S, C, H, W = v.shape
    if guides is not None:
        if ref:
            raise ValueError("the Goddard rules take no guides (the C++ had none)")
        g, gs = check_stack(guides, guide_scale, H, W)
    texture = float(texture)
    if not texture >= 0.0:
        raise ValueError(f"texture (kappa) must be >= 0, not {texture}")
    if texture and ref:
        raise ValueError("the Goddard rules have no texture term (the author's C++ had none)")
    R = (K - 1) // 2
    st = Stats(*(np.asarray(a, np.float64) for a in stats))
    if ref:
        taps = reference_fill(v, valid)
        tap_ok = np.ones(v.shape, bool)             # all N slots are taps
        n_limit = np.full((C, H, W), float(S))
    else:
        tap_ok = counted_mask(v, valid, "normal")
        taps = np.where(tap_ok, v, 0.0)
        n_limit = st.count
    centre = np.asarray(blend, np.float64) if mu == "blend" else st.mean
    if mu == "blend" and blend is None:
        raise ValueError("mu='blend' needs the stage 3 blend")
    sig = np.sqrt(st.var)
    rng = st.max - st.min
    G = distance_weights(K)

    mu_i, sig_i, rng_i = centre, sig, rng
    m = np.full((C, H, W), -np.inf)   # running max exponent
    Z = np.zeros((C, H, W))           # sum of exp(e - m)
    V = np.zeros((C, H, W))           # sum of (v - mu_i) exp(e - m)
    ys, xs = np.arange(H), np.arange(W)
    for dy in range(-R, R + 1):
        for dx in range(-R, R + 1):
            if dy == 0 and dx == 0:
                continue                            # centre skipped: it would bias the deviations
            yj, xj = ys + dy, xs + dx
            inside = ((yj >= 0) & (yj < H))[:, None] & ((xj >= 0) & (xj < W))[None, :]
            yj, xj = np.clip(yj, 0, H - 1), np.clip(xj, 0, W - 1)
            def nb(a):
                return a[..., yj[:, None], xj[None, :]]
            mu_j, var_j, sig_j, rng_j = nb(centre), nb(st.var), nb(sig), nb(rng)
            lo_j, hi_j, cnt_j, nl_j = nb(st.min), nb(st.max), nb(st.count), nb(n_limit)
            use_j = (var_j > 0) & (cnt_j > 0)
            if edge == "skip":
                use_j &= inside[None]
            dmu = mu_j - mu_i
            with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                t = dmu / sig_j
                if blur_mode == "aggressive":
                    t = t * (rng_j - rng_i)
                    t = np.where((dmu == 0) | (rng_j == rng_i), 0.0, t)
                else:
                    t = np.where(dmu == 0, 0.0, t)
                A = t * t / G[dy + R, dx + R]
            Dg = 0.0
            if guides is not None and g.shape[0]:
                with np.errstate(invalid="ignore", over="ignore"):
                    d = g[:, yj[:, None], xj[None, :]] - g
                    d = np.where(np.isfinite(d), d, 0.0) * gs[:, None, None]
                    Dg = np.sum(d * d, axis=0)
                    Dg = np.where(Dg > FLT_MAX, np.inf, Dg)[None]   # float32 overflow
            if texture:
                Dg = Dg + texture_term(dmu, st.var, st.count, var_j, cnt_j, texture)
            for k in range(S):
                x = nb(taps[k])
                ok = use_j & nb(tap_ok[k])
                with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
                    zi = (x - mu_i) / (sig_i * (1.0 + beta))
                    zj = (x - mu_j) / sig_j
                    S_ijk = np.exp(-0.5 * zi * zi) * np.exp(-0.5 * zj * zj)
                    c = S_ijk * (1.0 - alpha) + alpha
                    L = np.where(nl_j <= 2, 1.0, soft_step(x, lo_j, hi_j))
                    ratio = np.where(A == 0, 0.0, A / (c * L))
                    e = -ratio - Dg
                    if guides is not None or texture:
                        e = np.where(e < -FLT_MAX, -np.inf, e)   # float32 overflow of the sum
                ok &= ~np.isnan(e) & (e > -np.inf)
                if ref:
                    ok &= e >= EXP_UNDERFLOW_F64
                e = np.where(ok, e, -np.inf)
                m_new = np.maximum(m, e)
                with np.errstate(invalid="ignore"):
                    scale = np.where(np.isfinite(m), np.exp(m - m_new), 0.0)
                    w = np.where(ok, np.exp(e - m_new), 0.0)
                Z = Z * scale + w
                V = V * scale + np.where(ok, (x - mu_i) * w, 0.0)
                m = np.where(ok, m_new, m)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = mu_i + V / Z
    keep = (Z > 0) & (st.var > 0) & np.isfinite(out)
    out = np.where(keep, out, mu_i)
    return (out, m) if return_max_exponent else out
