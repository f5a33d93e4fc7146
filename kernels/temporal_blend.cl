#include "common.h"
/* Stage 3: median-weighted Gaussian blend of each pixel's temporal samples, and the per-pixel,
 * per-channel statistics stage 4 needs. Float64 reference: host/reference/temporal_blend.py
 * (its module doc states the rules; this file follows it line for line).
 *
 * Build defines:
 *   NS         number of slots S (private arrays are sized by it)
 *   GODDARD  1: the author's C++ rules (exact zero = missing, 1/N variance, the mean defect),
 *              a scalar kernel of its own (NDRange (W, H, C)); 0: the normal mode's one body,
 *              built at every width
 *   VW         normal mode: lanes per work-item (kernels/lanes.h; 1 builds the body as a scalar
 *              kernel), NDRange (ceil(W / VW), H, C)
 *   WIDTH_RULE 0: 1.4826 MAD, 1: std, 2: MAD falling back to std where the MAD is 0
 *   NA, AMAP   normal mode, light AOVs (--light-aov): the last NA of the C channels are AOV
 *              channels co-denoised with the first C - NA (the weighting channels); AMAP is
 *              the comma list of the weighting channel each AOV channel follows. The NDRange's
 *              z then covers the weighting channels only: the work-item of channel c computes
 *              c's per-sample weights as without AOVs (bit for bit) and applies the same
 *              weights to every AOV channel mapped to c as sum(w a) / sum(w) over the samples
 *              c counts whose AOV value is finite (the plain mean of those where the weights
 *              underflow, 0 where none): linear in the AOV (reference:
 *              temporal_blend(..., aov_map=...)). An AOV channel's stats planes are not
 *              written: nothing reads them (stage 4 takes its noise from the weighting
 *              channels), and the stores would be most of an AOV's cost here; with
 *              AOV_STATS 1 (stage 4's joint distance, --aov-distance mean/max) its count and
 *              var planes are written: the samples it took, their population variance (the
 *              weighting channel's noise_var where fewer than MIN_COUNT)
 *   WEIGHTED   1 (normal mode): the acceptance of kernels/acceptance.cl (weights, repaired
 *              centre, noise variance; reference: temporal_blend_weighted): counted = weight >=
 *              ACCEPT, the blend weights times the acceptance weight, var = noise_var below
 *              MIN_COUNT samples; writes the accepted mask into valid and the repaired centre
 *              into samples (each work-item only its own pixels' slots, so no item reads
 *              another's)
 * Stats buffer: 5 planes (count, mean, var, min, max), each planar (C, H, W):
 *   stats[RING(f, c, y, x, C, H, W)].
 * Both kernels are named temporal_blend; get_global_id(0) indexes x (by VW in normal mode).
 */
#ifndef NS
#error "NS (number of temporal slots) must be defined"
#endif
#ifndef GODDARD
#define GODDARD 0
#endif
#ifndef WIDTH_RULE
#define WIDTH_RULE 1
#endif

#ifndef WEIGHTED
#define WEIGHTED 0
#endif
#define ACCEPT 0.5f
#define MIN_COUNT 3
#ifndef NA
#define NA 0
#endif
#ifndef AOV_STATS
#define AOV_STATS 0
#endif

#define MAD_TO_SIGMA 1.482602218505602f

/* Huge values: a pixel whose largest counted |v| is 2^112 or more is computed on v 2^-24 and
 * its results multiplied back (powers of two: exact), so that its offsets (< 2^106), their sums
 * over the slots and w (v - med) stay finite up to FLT_MAX; var saturates at FLT_MAX, the
 * largest float32 the plane holds. Other pixels take no scaled path (the same bits). */
#define TB_BIG 0x1p112f
#define TB_DOWN 0x1p-24f
#define TB_UP 0x1p24f
/* Tiny values: a pixel whose largest counted |v| is below 2^-62 is computed on v 2^64, so that
 * its offsets and sums are normal numbers on a device that flushes denormals (1e-38 - 1.2e-38
 * is one): the same answer there, within FLT_MIN; elsewhere one rounding, as before. */
#define TB_SMALL 0x1p-62f
#define TB_SMALL_UP 0x1p64f
#define TB_SMALL_DOWN 0x1p-64f

/* The arguments of both kernels (the host sets them the same way for either). */
#define TB_ARGS \
    __global float *samples, __global uchar *valid, \
    __global float *blend, __global float *stats, \
    const int C, const int H, const int W, \
    const float width_scale, const float time_sigma, \
    __global const float *weights, __global const float *centre, \
    __global const float *noise_var

#if GODDARD
/* ---- The author's rules: one pixel of one channel per work-item. */

/* Median of the first n sorted slots: the mean of the two middle values for an even count. */
inline float median_sorted(const float *a, int n)
{
    float lo = 0.0f, hi = 0.0f;
    for (int i = 0; i < NS; ++i) {
        if (i == (n - 1) / 2) lo = a[i];
        if (i == n / 2) hi = a[i];
    }
    return 0.5f * (lo + hi);
}

/* The mean (with the C++'s defect), the std, the 1/N variance and the counted range of the n
 * counted slots (mean and std as the normal mode's: shifted two-pass, scaled squares). */
static inline float gd_moments(const float *v, const int *use, int n, float shift,
                               float *std_dev, float *var, float *vmin, float *vmax)
{
    float dsum = 0.0f;
    for (int s = 0; s < NS; ++s) if (use[s]) dsum += v[s] - shift;
    const float dmean = dsum / (float)n;
    float mean = shift + dmean;
    float amax = 0.0f;
    for (int s = 0; s < NS; ++s) if (use[s]) amax = fmax(amax, fabs(v[s] - shift));
    const int amax_ok = amax > 0.0f && finite_f(amax);
    const int sexp = amax_ok ? ilogb(amax) + 1 : 0; /* amax = m 2^sexp, 0.5 <= m < 1 (frexp's) */
    const float sc = amax_ok ? ldexp(1.0f, sexp) : 1.0f;
    float dev2 = 0.0f;
    *vmin = INFINITY; *vmax = -INFINITY;
    for (int s = 0; s < NS; ++s) {
        if (!use[s]) continue;
        float d = ((v[s] - shift) - dmean) / sc;
        dev2 += d * d;
        *vmin = fmin(*vmin, v[s]);
        *vmax = fmax(*vmax, v[s]);
    }
    *std_dev = sc * sqrt(dev2 / (float)n);
    const float norm = 1.0f / (float)NS;
    *var = 0.0f;
    for (int s = 0; s < NS; ++s)
        if (use[s]) { float d = (v[s] - shift) - dmean; *var += d * d * norm; }
    *vmax = fmax(*vmax, FLT_MIN);              /* the C++ starts its max at the smallest normal */
    if (n < NS) {                              /* the C++'s mean defect: (zeros / N) * mean */
        float defect = 0.0f;
        for (int s = 0; s < NS; ++s) if (!use[s]) defect += mean * norm;
        mean = defect;
    }
    return mean;
}

/* The blend of the n counted slots: Gaussian weights of the rule's width around their median. */
static inline float gd_blend(const float *v, const int *use, int n, float std_dev,
                             float width_scale, float time_sigma)
{
    float srt[NS];
    for (int s = 0; s < NS; ++s) srt[s] = use[s] ? v[s] : INFINITY;
    SORT_NETWORK(float, srt, NS);
    const float med = median_sorted(srt, n);
#if WIDTH_RULE == 1
    float h = width_scale * std_dev;
#else
    for (int s = 0; s < NS; ++s) srt[s] = use[s] ? fabs(v[s] - med) : INFINITY;
    SORT_NETWORK(float, srt, NS);
    float h = MAD_TO_SIGMA * median_sorted(srt, n);
#if WIDTH_RULE == 2
    h = h > 0.0f ? h : std_dev;
#endif
    h *= width_scale;
#endif
    const int r = (NS - 1) / 2;
    float wsum = 0.0f, wdev = 0.0f;
    for (int s = 0; s < NS; ++s) {
        if (!use[s]) continue;
        float w;
        if (h > 0.0f) { float z = (v[s] - med) / h; w = exp(-0.5f * z * z); }
        else w = v[s] == med ? 1.0f : 0.0f;
        if (time_sigma > 0.0f) { float q = (float)(s - r) / time_sigma; w *= exp(-0.5f * q * q); }
        wsum += w;
        wdev += w * (v[s] - med);
    }
    return wsum > 0.0f ? med + wdev / wsum : med;
}

__kernel void temporal_blend(TB_ARGS)
{
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= W || y >= H || c >= C) return;

    float v[NS];
    int use[NS];
    int n = 0;
    float shift = 0.0f;
    for (int s = 0; s < NS; ++s) {
        const float a = samples[RING(s, c, y, x, C, H, W)];
        const int ok = valid[PIX(s, y, x, H, W)] != 0 && finite_f(a) && a != 0.0f;
        if (ok && n == 0) shift = a;
        v[s] = a; use[s] = ok; n += ok;
    }

    float mean = 0.0f, var = 0.0f, vmin = 0.0f, vmax = 0.0f, t = 0.0f, cnt = (float)n;
    float vabs = 0.0f;
    for (int s = 0; s < NS; ++s) if (use[s]) vabs = fmax(vabs, fabs(v[s]));
    const int big = vabs >= TB_BIG;           /* the pixel on v 2^-24, as the normal mode's */
    if (big) { for (int s = 0; s < NS; ++s) v[s] *= TB_DOWN; shift *= TB_DOWN; }
    if (n > 0) {
        float std_dev;
        mean = gd_moments(v, use, n, shift, &std_dev, &var, &vmin, &vmax);
        t = gd_blend(v, use, n, std_dev, width_scale, time_sigma);
        if (big) {   /* back to the values' scale; a rounding past FLT_MAX saturates */
            t = clamp(t * TB_UP, -FLT_MAX, FLT_MAX);
            mean = clamp(mean * TB_UP, -FLT_MAX, FLT_MAX);
            var = (var * TB_UP) * TB_UP;
            vmin *= TB_UP; vmax *= TB_UP;
        }
    }
    var = fmin(var, FLT_MAX);                  /* the float32 plane saturates */
    blend[PIX(c, y, x, H, W)] = t;
    stats[RING(0, c, y, x, C, H, W)] = cnt;
    stats[RING(1, c, y, x, C, H, W)] = mean;
    stats[RING(2, c, y, x, C, H, W)] = var;
    stats[RING(3, c, y, x, C, H, W)] = vmin;
    stats[RING(4, c, y, x, C, H, W)] = vmax;
}

#else
/* ---- Normal mode: VW x-adjacent pixels of one channel per work-item as lanes. A skipped slot
 * is a select() that adds 0; lanes past W (the last work-item of a row) read clamped pixels and
 * are not stored. */
#ifndef VW
#define VW 16
#endif
#include "lanes.h"

inline void tb_sort(floatN *a)
{
    SORT_NETWORK(floatN, a, NS);
}

inline floatN tb_median(const floatN *a, intN n)
{
    floatN lo = (floatN)(0.0f), hi = (floatN)(0.0f);
    const intN ilo = (n - 1) / 2, ihi = n / 2;
    for (int i = 0; i < NS; ++i) {
        lo = select(lo, a[i], ilo == i);
        hi = select(hi, a[i], ihi == i);
    }
    return 0.5f * (lo + hi);
}

/* ---- the normal-mode kernel's steps, each inlined into it. */
#define TB_INLINE static inline __attribute__((always_inline))

/* Slot s's value of channel c, its acceptance weight *aw (1 without WEIGHTED) and whether it is
 * counted; WEIGHTED: the repaired centre replaces the centre's sample (and is stored there), and
 * channel 0's item writes the accepted mask. */
TB_INLINE floatN tb_read_sample(__global float *samples, __global uchar *valid,
                                __global const float *weights, __global const float *centre,
                                int C, int H, int W, int x, int y, int c, int s, floatN *aw,
                                intN *ok)
{
#if WEIGHTED
    const int rc = (NS - 1) / 2;
    const floatN a = s == rc ? lanes_clamped(centre + PIX(c, y, 0, H, W), x, W)
                             : lanes_clamped(samples + RING(s, c, y, 0, C, H, W), x, W);
    *aw = lanes_clamped(weights + PIX(s, y, 0, H, W), x, W);
    const intN acc = *aw >= ACCEPT;
    *ok = acc & lanes_finite(a);
    if (s == rc) lanes_store(samples + RING(s, c, y, 0, C, H, W), x, W, a);
    if (c == 0) lanes_store_mask(valid + PIX(s, y, 0, H, W), x, W, acc);
#else
    const floatN a = lanes_clamped(samples + RING(s, c, y, 0, C, H, W), x, W);
    *ok = lanes_mask_clamped(valid + PIX(s, y, 0, H, W), x, W) & lanes_finite(a);
    *aw = (floatN)(1.0f);
#endif
    return a;
}

/* Shifted two-pass over the counted slots (n of them, nf as a float): offsets from the first
 * counted sample (shift) are exact for nearby values, so the mean of the offsets and the
 * deviations from it keep full precision on 1e6 + noise. Returns the mean; *std_dev and *var
 * the standard deviation and population variance, *vmin, *vmax the counted range. */
TB_INLINE floatN tb_moments(const floatN *v, const intN *use, floatN nf, floatN shift,
                            floatN *std_dev, floatN *var, floatN *vmin, floatN *vmax)
{
    const floatN zero = (floatN)(0.0f);
    floatN dsum = zero;
    for (int s = 0; s < NS; ++s) dsum += select(zero, v[s] - shift, use[s]);
    const floatN dmean = dsum / nf;
    /* Scaled squares: the deviations are divided by sc, the power of two just above the largest
     * |v - shift|, before squaring, so that d * d neither underflows (values below ~1e-19: the
     * std became 0 and the blend collapsed to the median) nor overflows (above ~1e19). sc is a
     * power of two, so d / sc, the sum, dev2 / n, sqrt and the products with sc are exact
     * rescalings: wherever the unscaled squares did not underflow or overflow, std_dev and var
     * have the same bits as without the scale. */
    floatN amax = zero;
    for (int s = 0; s < NS; ++s) amax = select(amax, fmax(amax, fabs(v[s] - shift)), use[s]);
    const intN amax_ok = (amax > 0.0f) & lanes_finite(amax);
    /* frexp's exponent as ilogb + 1 (exact; no pointer argument, docs/gpu.md), 1 on other lanes */
    const intN sexp = ilogb(select((floatN)(1.0f), amax, amax_ok)) + 1;
    const floatN sc = select((floatN)(1.0f), ldexp((floatN)(1.0f), sexp), amax_ok);
    floatN dev2 = zero;
    *vmin = (floatN)(INFINITY);
    *vmax = (floatN)(-INFINITY);
    for (int s = 0; s < NS; ++s) {
        const floatN d = ((v[s] - shift) - dmean) / sc;
        dev2 += select(zero, d * d, use[s]);
        *vmin = select(*vmin, fmin(*vmin, v[s]), use[s]);
        *vmax = select(*vmax, fmax(*vmax, v[s]), use[s]);
    }
    *std_dev = sc * sqrt(dev2 / nf);
    /* The var plane is float32 and cannot hold every variance std_dev has: below FLT_MIN (std
     * below ~1.1e-19) it is stored as a denormal with fewer bits, and below ~7e-46 (std below
     * ~2.6e-23) as 0, although std_dev (and so the blend width) keeps it. Stage 4
     * (kernels/spatial_filter.cl) passes a pixel with var 0 through as its mu_i unfiltered and
     * skips it as a neighbour, as for a zero-variance window. */
    *var = ((dev2 / nf) * sc) * sc;
    return shift + dmean;
}

/* The blend's width from the rule chosen at build time (med: the counted slots' median). */
TB_INLINE floatN tb_width(const floatN *v, const intN *use, intN n, floatN med, floatN std_dev,
                          float width_scale)
{
#if WIDTH_RULE == 1
    return width_scale * std_dev;
#else
    floatN srt[NS];
    for (int s = 0; s < NS; ++s) srt[s] = select((floatN)(INFINITY), fabs(v[s] - med), use[s]);
    tb_sort(srt);
    floatN h = MAD_TO_SIGMA * tb_median(srt, n);
#if WIDTH_RULE == 2
    h = select(std_dev, h, h > 0.0f);
#endif
    h *= width_scale;
    return h;
#endif
}

/* Blend: Gaussian weights of width h around the median med, times the time weight and the
 * acceptance weight aw; wk[s] each counted slot's weight (0 where not counted). */
TB_INLINE floatN tb_blend(const floatN *v, const intN *use, const floatN *aw, floatN med,
                          floatN h, float time_sigma, floatN *wk)
{
    const floatN zero = (floatN)(0.0f);
    const int r = (NS - 1) / 2;
    floatN wsum = zero, wdev = zero;
    for (int s = 0; s < NS; ++s) {
        const floatN z = (v[s] - med) / h;
        floatN w = select(select(zero, (floatN)(1.0f), v[s] == med), exp(-0.5f * z * z),
                          h > 0.0f);                       /* h -> 0: the limit */
        if (time_sigma > 0.0f) { float q = (float)(s - r) / time_sigma; w *= exp(-0.5f * q * q); }
        w *= aw[s];
        wk[s] = select(zero, w, use[s]);
        wsum += select(zero, w, use[s]);
        wdev += select(zero, w * (v[s] - med), use[s]);   /* offsets from the median */
    }
    return select(med, med + wdev / wsum, wsum > 0.0f);
}

#if NA > 0
/* Light AOV channel ca, mapped to weighting channel c: c's weights wk, normalised, applied to
 * its samples (use: the slots c counts); AOV_STATS: its count and population variance. */
TB_INLINE void tb_blend_aov(__global float *samples, __global float *blend, __global float *stats,
                            __global const float *centre, __global const float *noise_var,
                            int C, int H, int W, int x, int y, int c, int ca, const intN *use,
                            const floatN *wk)
{
    const floatN zero = (floatN)(0.0f);
    floatN sw = zero, swa = zero, sa = zero, na = zero;
    floatN av[NS], amx = zero;
    for (int s = 0; s < NS; ++s) {
#if WEIGHTED
        av[s] = s == (NS - 1) / 2
            ? lanes_clamped(centre + PIX(ca, y, 0, H, W), x, W)
            : lanes_clamped(samples + RING(s, ca, y, 0, C, H, W), x, W);
        if (s == (NS - 1) / 2) lanes_store(samples + RING(s, ca, y, 0, C, H, W), x, W, av[s]);
#else
        av[s] = lanes_clamped(samples + RING(s, ca, y, 0, C, H, W), x, W);
#endif
        amx = select(amx, fmax(amx, fabs(av[s])), use[s] & lanes_finite(av[s]));
    }
    const intN abig = amx >= TB_BIG;   /* the AOV's own huge values, as the pixel's */
    const floatN adown = select((floatN)(1.0f), (floatN)(TB_DOWN), abig);
    for (int s = 0; s < NS; ++s) {
        const floatN a = av[s] * adown;
        const intN ok = use[s] & lanes_finite(a);
        sw += select(zero, wk[s], ok);
        swa += select(zero, wk[s] * a, ok);
        sa += select(zero, a, ok);
        na += select(zero, (floatN)(1.0f), ok);
    }
    const floatN am = select(zero, sa / na, na > 0.0f);
    const floatN ab = select(am, swa / sw, sw > 0.0f);
    lanes_store(blend + PIX(ca, y, 0, H, W), x, W,
                select(ab, clamp(ab * (floatN)(TB_UP), -FLT_MAX, FLT_MAX), abig));
#if AOV_STATS
    /* the AOV's own noise for stage 4's joint distance: count, and the population variance of
     * the samples it took (c's below MIN_COUNT: the spatial estimate of its pass) */
    floatN d2 = zero;
    for (int s = 0; s < NS; ++s) {
        const floatN dv = av[s] * adown - am;
        d2 += select(zero, dv * dv, use[s] & lanes_finite(av[s] * adown));
    }
    floatN avar = select(zero, d2 / na, na > 0.0f);
    avar = select(avar, (avar * (floatN)(TB_UP)) * (floatN)(TB_UP), abig);
    avar = fmin(avar, FLT_MAX);
#if WEIGHTED
    avar = select(avar, lanes_clamped(noise_var + PIX(c, y, 0, H, W), x, W),
                  (na < (float)MIN_COUNT) & (na > 0.0f));
#endif
    lanes_store(stats + RING(0, ca, y, 0, C, H, W), x, W, na);
    lanes_store(stats + RING(2, ca, y, 0, C, H, W), x, W, avar);
#endif
}
#endif

__kernel void temporal_blend(TB_ARGS)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= W || y >= H || c >= C - NA) return;
    const floatN zero = (floatN)(0.0f);
    floatN v[NS], aw[NS], shift = zero;
    intN use[NS], n = (intN)(0);
    for (int s = 0; s < NS; ++s) {
        intN ok;
        const floatN a = tb_read_sample(samples, valid, weights, centre, C, H, W, x, y, c, s,
                                        &aw[s], &ok);
        shift = select(shift, a, ok & (n == 0));
        v[s] = a; use[s] = ok; n += lanes_one(ok);
    }
    const floatN nf = convert_floatN(n);
    floatN vabs = zero;
    for (int s = 0; s < NS; ++s) vabs = select(vabs, fmax(vabs, fabs(v[s])), use[s]);
    const intN big = vabs >= TB_BIG, small = vabs < TB_SMALL;
    const int any_big = lanes_any(big), any_small = lanes_any(small);
    if (any_big | any_small) {
        const floatN down = select(select((floatN)(1.0f), (floatN)(TB_DOWN), big),
                                   (floatN)(TB_SMALL_UP), small);
        for (int s = 0; s < NS; ++s) v[s] *= down;
        shift *= down;
    }
    floatN std_dev, var, vmin, vmax;
    floatN mean = tb_moments(v, use, nf, shift, &std_dev, &var, &vmin, &vmax);
#if WEIGHTED
    var = select(var, lanes_clamped(noise_var + PIX(c, y, 0, H, W), x, W), n < MIN_COUNT);
#endif
    floatN srt[NS];
    for (int s = 0; s < NS; ++s) srt[s] = select((floatN)(INFINITY), v[s], use[s]);
    tb_sort(srt);
    const floatN med = tb_median(srt, n);
    floatN wk[NS];   /* each slot's weight (0 where not counted), for the AOV channels */
    floatN t = tb_blend(v, use, aw, med, tb_width(v, use, n, med, std_dev, width_scale),
                        time_sigma, wk);
    if (any_big) {   /* back to the values' scale; a rounding past FLT_MAX saturates */
        const floatN up = select((floatN)(1.0f), (floatN)(TB_UP), big);
        t = clamp(t * up, -FLT_MAX, FLT_MAX);
        mean = clamp(mean * up, -FLT_MAX, FLT_MAX);
        var = (var * up) * up;
        vmin *= up; vmax *= up;
    }
    if (any_small) { /* back down: one rounding each (var: 2^-128 as 2^-2, exact, then 2^-126) */
        const floatN dn = select((floatN)(1.0f), (floatN)(TB_SMALL_DOWN), small);
        t *= dn; mean *= dn; vmin *= dn; vmax *= dn;
        var = select(var, (var * 0x1p-2f) * 0x1p-126f, small);
    }
    var = fmin(var, FLT_MAX);                  /* the float32 plane saturates */
    const intN live = n > 0;
    lanes_store(blend + PIX(c, y, 0, H, W), x, W, select(zero, t, live));
    lanes_store(stats + RING(0, c, y, 0, C, H, W), x, W, nf);
    lanes_store(stats + RING(1, c, y, 0, C, H, W), x, W, select(zero, mean, live));
    lanes_store(stats + RING(2, c, y, 0, C, H, W), x, W, select(zero, var, live));
    lanes_store(stats + RING(3, c, y, 0, C, H, W), x, W, select(zero, vmin, live));
    lanes_store(stats + RING(4, c, y, 0, C, H, W), x, W, select(zero, vmax, live));
#if NA > 0
    /* light AOVs: channel c's weights, normalised, applied to each AOV channel mapped to c */
    const int amap[NA] = {AMAP};
    for (int j = 0; j < NA; ++j)
        if (amap[j] == c)
            tb_blend_aov(samples, blend, stats, centre, noise_var, C, H, W, x, y, c, C - NA + j,
                         use, wk);
#endif
}
#endif
