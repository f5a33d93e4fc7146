"""Stage 3 reference (numpy float64): median-weighted Gaussian blend and per-pixel statistics.

Inputs follow docs/architecture.md: ``samples`` (S, C, H, W), ``valid`` (S, H, W) uint8, slot
``s = k + r`` for time offset k. Output: ``blend`` (C, H, W) and :class:`Stats`, each field
(C, H, W) float64.

Which samples count
  * ``rules='normal'``: a sample counts when its mask is 1 and its value is finite.
  * ``rules='goddard'``: the author's C++ rules (goddardl/temporalDenoise): a sample that
    is exactly 0 is missing (a rejected sample arrives as black); invalid and non-finite samples
    are treated as such zeros too (the C++ reads 8-bit files and never sees NaN). min, max and
    the mean are over the non-zero samples; each zero is replaced by that mean and the variance
    is summed with 1/N over all N = S slots; the stored mean then has the C++'s defect,
    (zeros / N) * mean_of_nonzeros when some samples are zero; an all-zero pixel gets all
    statistics 0. max starts from the smallest positive normal number, as in the C++.

Blend
  T = sum_k w_k v_k / sum_k w_k over counted samples, w_k = exp(-((v_k - med) / h)^2 / 2)
  * exp(-(k / time_sigma)^2 / 2) (time factor only when time_sigma is given). The width h is
  ``width_scale`` times a spread of the pixel's counted samples:
  * ``'mad'``: 1.4826 * median(|v - med|) (the normal-consistent MAD);
  * ``'std'``: the population standard deviation;
  * ``'mad_std'``: MAD, falling back to the std where the MAD is 0 (quantised data).
  h == 0 leaves weight 1 on samples equal to the median and 0 on the others (the limit h -> 0).
  DEFAULT_WIDTH / DEFAULT_SCALE were chosen on the Goddard data (scripts/goddard_match.py
  --blend-study, 5 samples, PSNR dB vs ground truth, seq0/1/2): clean samples: mean
  27.03/39.11/35.67, std*2 26.61/38.85/35.48, mad*2 25.75/38.12/34.51, mad*3 26.21/38.46/34.82
  (std beats MAD at every scale 0.5..3; no median-centred rule beats the mean on unbiased
  noise); with 10 % of pixels given one mistracked sample: mean 26.93/37.24/33.82, std*2
  26.56/38.01/34.64, mad*3 26.17/38.33/34.71. std*2 is best or tied in both.

Range of the squares
  The float64 squares here cannot leave the float64 range for float32 inputs (the smallest
  nonzero square is (2^-149)^2 ~ 2e-90, the largest ~1e77), so this reference needs no scaling.
  The float32 kernel divides the deviations by sc, the power of two just above the largest
  |v - shift|, before squaring and takes std = sc * sqrt(sum (d / sc)^2 / n): otherwise values
  below ~1e-19 square to 0 (std 0, the blend collapses to the median) and above ~1e19 to Inf.
  Wherever the unscaled float32 squares stay in range this gives the same bits as without sc.
  The float32 var plane still cannot hold a variance below FLT_MIN (std < ~1.1e-19): the device
  stores its float32 rounding, a denormal or 0 (std < ~2.6e-23), and stage 4 passes a pixel with
  var 0 through unfiltered and skips it as a neighbour; the blend keeps the true std.
  At the other end the var plane saturates at FLT_MAX (:func:`stored`), and a pixel whose
  largest counted |v| is 2^112 or more is computed by the kernel on v 2^-24 (exact) and scaled
  back, so that offsets and sums stay finite up to FLT_MAX: no Inf for finite input.
"""
from __future__ import annotations

import numpy as np

from quieten.method import (ACCEPT, DEFAULT_SCALE, DEFAULT_WIDTH, MAD_TO_SIGMA,  # noqa: F401
                            MIN_COUNT, STAT_FIELDS, WIDTH_RULES, Stats)
FLT_MAX = float(np.finfo(np.float32).max)
# The C++ starts its running max at std::numeric_limits<double>::min().
REF_MAX_START = np.finfo(np.float64).tiny


def counted_mask(samples: np.ndarray, valid: np.ndarray, rules: str = "normal") -> np.ndarray:
    """(S, C, H, W) bool: which samples the statistics use (see module doc)."""
    if rules not in ("normal", "goddard"):
        raise ValueError(f"rules must be 'normal' or 'goddard', not {rules!r}")
    v = np.asarray(samples, np.float64)
    m = (np.asarray(valid) != 0)[:, None, :, :] & np.isfinite(v)
    if rules == "goddard":
        m &= v != 0.0
    return m


def sample_stats(samples: np.ndarray, valid: np.ndarray, rules: str = "normal") -> Stats:
    v = np.asarray(samples, np.float64)
    S = v.shape[0]
    m = counted_mask(v, valid, rules)
    n = m.sum(axis=0).astype(np.float64)
    total = np.zeros(v.shape[1:])
    for s in range(S):                                  # slot order, as the C++ sums
        total = total + np.where(m[s], v[s], 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / n                                # mean of the counted samples
    mean = np.where(n > 0, mean, 0.0)
    dev2 = np.where(m, (v - mean) ** 2, 0.0)            # two-pass: deviations from the mean
    vmin = np.where(m, v, np.inf).min(axis=0)
    vmax = np.where(m, v, -np.inf).max(axis=0)
    if rules == "normal":
        with np.errstate(invalid="ignore", divide="ignore"):
            var = dev2.sum(axis=0) / n
    else:
        # Sums in slot order, term by term as the C++ does, so float64 results agree bit for bit.
        norm = 1.0 / S
        var = np.zeros_like(mean)
        defect = np.zeros_like(mean)
        for s in range(S):
            var = var + dev2[s] * norm          # a zero, replaced by the mean, adds 0
            defect = defect + np.where(m[s], 0.0, mean * norm)
        vmax = np.maximum(vmax, REF_MAX_START)
        mean = np.where(n < S, defect, mean)     # the C++'s mean defect: (zeros / N) * mean
    empty = n == 0
    return Stats(n, np.where(empty, 0.0, mean), np.where(empty, 0.0, var),
                 np.where(empty, 0.0, vmin), np.where(empty, 0.0, vmax))


def reference_fill(samples: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(S, C, H, W) samples as the C++'s stage 4 sees them: each missing sample replaced by the
    mean of the pixel's non-zero samples (all-zero pixels stay 0)."""
    v = np.asarray(samples, np.float64)
    m = counted_mask(v, valid, "goddard")
    n = m.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mnz = np.where(m, v, 0.0).sum(axis=0) / n
    mnz = np.where(n > 0, mnz, 0.0)
    return np.where(m, v, mnz[None])


def nanmedian(a: np.ndarray) -> np.ndarray:
    """Median over axis 0 ignoring NaN (mean of the two middle values for an even count)."""
    s = np.sort(a, axis=0)                        # NaN sort last
    n = np.sum(~np.isnan(a), axis=0)
    lo = np.clip((n - 1) // 2, 0, a.shape[0] - 1)
    hi = np.clip(n // 2, 0, a.shape[0] - 1)
    med = 0.5 * (np.take_along_axis(s, lo[None], 0)[0] + np.take_along_axis(s, hi[None], 0)[0])
    return np.where(n > 0, med, 0.0)


def blend_width(v: np.ndarray, m: np.ndarray, med: np.ndarray, width: str, scale: float,
                std: np.ndarray) -> np.ndarray:
    if width not in WIDTH_RULES:
        raise ValueError(f"width must be one of {WIDTH_RULES}, not {width!r}")
    if width == "std":
        return scale * std
    mad = MAD_TO_SIGMA * nanmedian(np.where(m, np.abs(v - med), np.nan))
    if width == "mad_std":
        mad = np.where(mad > 0, mad, std)
    return scale * mad


def temporal_blend(samples: np.ndarray, valid: np.ndarray, *, rules: str = "normal",
                   width: str = DEFAULT_WIDTH, width_scale: float = DEFAULT_SCALE,
                   time_sigma: float | None = None, aov_map=(),
                   aov_stats: bool = False) -> tuple[np.ndarray, Stats]:
    """-> (blend (C, H, W) float64, Stats). ``aov_map``: light AOVs (:func:`apply_to_aovs`,
    ``aov_stats`` too), the last len(aov_map) channels."""
    v_all = np.asarray(samples, np.float64)
    cw = v_all.shape[1] - len(aov_map)
    v = v_all[:, :cw]
    stats = sample_stats(v, valid, rules)
    m = counted_mask(v, valid, rules)
    med = nanmedian(np.where(m, v, np.nan))
    n = m.sum(axis=0)
    mean = np.where(n > 0, np.where(m, v, 0.0).sum(axis=0) / np.maximum(n, 1), 0.0)
    std = np.sqrt(np.where(n > 0, np.where(m, (v - mean) ** 2, 0.0).sum(axis=0) / np.maximum(n, 1), 0.0))
    h = blend_width(v, m, med, width, width_scale, std)
    t, w = _gaussian_blend(v, m, n, med, h, time_sigma, return_weights=True)
    stats = stored(stats)
    if not len(aov_map):
        return t, stats
    ta, sa = apply_to_aovs(v_all[:, cw:], w, m, aov_map, aov_stats)
    return np.concatenate([t, ta]), Stats(*(np.concatenate([a, b]) for a, b in zip(stats, sa)))


def stored(stats: Stats) -> Stats:
    """The statistics as the float32 stats buffer holds them: a variance above FLT_MAX (values
    past ~1.8e19 apart) saturates at FLT_MAX, the largest float32 (no Inf for finite input)."""
    return stats._replace(var=np.minimum(stats.var, FLT_MAX))


def apply_to_aovs(a, w, m, aov_map, aov_stats: bool = False, noise_var=None,
                  min_count: int = MIN_COUNT):
    """Light AOVs (--light-aov): stage 3 of each AOV channel j with the weights of its
    weighting channel aov_map[j], never statistics of its own (those are not linear).

    a (S, NA, H, W) the AOV channels' samples; w (S, CW, H, W) each weighting channel's
    per-sample weights (0 where not counted), m (S, CW, H, W) which samples it counts.
    T_j = sum_s w a / sum_s w over the counted samples whose AOV value is finite; where those
    weights are all 0 (underflow) the plain mean of those samples, 0 where there is none. For a
    fixed set of weights this is linear in a: if AOV C = A + B, T_C = T_A + T_B up to rounding.
    Stats of an AOV channel are not defined (NaN here; the kernel does not write them):
    nothing reads them, stage 4 takes its noise from the weighting channels. With
    ``aov_stats`` (stage 4's joint distance, --aov-distance mean/max) count and var are the
    AOV's own: the samples it took and their population variance (not linear, but they only
    shape the weights every channel shares), var = ``noise_var`` of its weighting channel (the
    pass's spatial noise: an AOV's noise is at most about its beauty's) where 0 < count <
    ``min_count`` and ``noise_var`` is given; the other fields stay NaN.
    -> (blend (NA, H, W), Stats of (NA, H, W))."""
    a = np.asarray(a, np.float64)
    idx = np.asarray(aov_map, int)
    wj, mj = w[:, idx], m[:, idx] & np.isfinite(a)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        sw = np.where(mj, wj, 0.0).sum(0)
        swa = np.where(mj, wj * a, 0.0).sum(0)
        na = mj.sum(0).astype(np.float64)
        mean = np.where(na > 0, np.where(mj, a, 0.0).sum(0) / np.maximum(na, 1), 0.0)
        t = np.where(sw > 0, swa / sw, mean)
        undefined = np.full_like(t, np.nan)
        if not aov_stats:
            return t, Stats(*([undefined] * len(STAT_FIELDS)))
        var = np.where(na > 0, np.where(mj, (a - mean) ** 2, 0.0).sum(0) / np.maximum(na, 1), 0.0)
    if noise_var is not None:
        nv = np.asarray(noise_var, np.float64)[idx]
        var = np.where((na > 0) & (na < min_count), nv, var)
    return t, stored(Stats(na, undefined, var, undefined, undefined))


def _gaussian_blend(v, m, n, med, h, time_sigma, sample_weight=None, return_weights=False):
    """The blend of the counted samples m (n of them per pixel): Gaussian weights of width h
    around the median (the h -> 0 limit: 1 at the median), times the time falloff and the
    samples' own weights (S, H, W) if given; 0 where nothing is counted. With
    ``return_weights`` also the weights (S, C, H, W), 0 where not counted."""
    S = v.shape[0]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        z = (v - med) / h
        w = np.where(h > 0, np.exp(-0.5 * z * z), (v == med).astype(np.float64))
    if time_sigma is not None and time_sigma > 0:
        k = np.arange(S, dtype=np.float64) - (S - 1) // 2
        w = w * np.exp(-0.5 * (k / time_sigma) ** 2)[:, None, None, None]
    if sample_weight is not None:
        w = w * sample_weight[:, None]
    w = np.where(m, w, 0.0)
    wsum = w.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(m, w * (v - med), 0.0).sum(axis=0) / wsum + med   # offsets from med: no cancellation
    # The time factor can underflow every weight only for absurd time_sigma; fall back to the median.
    t = np.where((n > 0) & (wsum > 0), t, np.where(n > 0, med, 0.0))
    return (t, w) if return_weights else t




def temporal_blend_weighted(samples, weights, centre, noise_var, *, width: str = DEFAULT_WIDTH,
                            width_scale: float = DEFAULT_SCALE, time_sigma: float | None = None,
                            min_count: int = MIN_COUNT, aov_map=(), aov_stats: bool = False):
    """Stage 3 on the acceptance of quieten.reference.acceptance (normal mode only).

    samples (S,C,H,W) as gathered, weights (S,H,W) (slot r: 1 if the centre is usable), centre
    (C,H,W) the repaired centre, noise_var (C,H,W). The centre slot is replaced by ``centre``;
    accepted = weight >= ACCEPT (and finite). Statistics are those of the accepted samples
    (sample_stats), except var: where fewer than ``min_count`` samples are accepted, a temporal
    variance of 0 or 1 difference says nothing, so var holds the spatial noise variance instead
    (stage 4 then filters those pixels spatially rather than leaving them at their mean).
    Blend: the median-weighted Gaussian of temporal_blend over the accepted samples, each weight
    also multiplied by the sample's acceptance weight.
    -> (blend (C,H,W), Stats, accept (S,H,W) uint8, samples (S,C,H,W) with the centre repaired).
    ``aov_map``: the last len(aov_map) channels are light AOVs (:func:`apply_to_aovs`, with
    these weights); ``noise_var`` then needs only the weighting channels.
    """
    v_all = np.array(samples, np.float64)
    S = v_all.shape[0]
    r = (S - 1) // 2
    v_all[r] = centre
    cw = v_all.shape[1] - len(aov_map)
    v = v_all[:, :cw]
    w = np.asarray(weights, np.float64)
    accept = (w >= ACCEPT).astype(np.uint8)
    m = counted_mask(v, accept, "normal")
    st = sample_stats(v, accept, "normal")
    med = nanmedian(np.where(m, v, np.nan))
    std = np.sqrt(st.var)
    h = blend_width(v, m, med, width, width_scale, std)
    t, wt = _gaussian_blend(v, m, st.count, med, h, time_sigma, sample_weight=w,
                            return_weights=True)
    var = np.where(st.count < min_count, np.asarray(noise_var, np.float64)[:cw], st.var)
    var = np.where(st.count > 0, var, 0.0)
    stats = stored(Stats(st.count, st.mean, var, st.min, st.max))
    if len(aov_map):
        ta, sa = apply_to_aovs(v_all[:, cw:], wt, m, aov_map, aov_stats, noise_var, min_count)
        t = np.concatenate([t, ta])
        stats = Stats(*(np.concatenate([a, b]) for a, b in zip(stats, sa)))
    return t, stats, accept, v_all
