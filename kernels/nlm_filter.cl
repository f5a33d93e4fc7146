#include "common.h"
/* Stage 4, the default spatial filter: variance-normalised patch non-local means with feature
 * weights and a firefly guard. The rules, step by step, and the float64 reference:
 * host/reference/nlm_filter.py. One body per kernel for every width (kernels/lanes.h): VW = 1
 * for GPUs, 16 on PoCL's CPU device; NDRange (ceil(W / VW), H, z).
 *
 * Launches per pass, all with no float depending on absolute coordinates, the search window
 * (the disc of radius R + 1/2) taken one row of offsets (dy) at a time so that the work buffers
 * hold 2 (2 R + 1) planes, not 2 (2 R + 1)^2:
 *   nlm_prepare     (z = channel)  u (firefly-guarded blend), sd = sqrt(vs) (the 3x3-smoothed
 *                                  variance of the blend), and the sums Z = 1, V = u of the
 *                                  centre tap, (NC, H, W) each (Z: one plane)
 *   nlm_guides      (z = guide)    with guides: each guide channel's inverse bandwidth b at
 *                                  the pixel (its floor or squared gradient), (NG, H, W)
 *   for each strip of rows (CPU devices: quieten.stages.CPU_STRIP_ROWS; GPUs: the frame),
 *   launched over its rows with a global offset (its distances over its rows +- F):
 *   for each dy in -R .. R:
 *     nlm_distance  (z = 1)        D_o(x) = channel mean of the normalised squared difference of
 *                                  x and x + o (clamped), o = (dy, dx): once per pixel and offset
 *     nlm_box_y     (z = 1)        Dv_o: D_o summed over the patch's 2 F + 1 rows (clamped)
 *     nlm_accumulate (z = 1)       per pixel and tap of the row: Dv summed over the patch's
 *                                  2 F + 1 columns (the patch distance), the feature distance,
 *                                  one exp; Z and V updated
 *   nlm_finish      (z = 1)        out = V / Z (a centre that is not finite or has vs = 0 in
 *                                  every channel: u)
 * On CPU devices nlm_tile (below) replaces the strips' three passes with one launch over the
 * whole window and the same bits.
 * So a patch distance costs two box sums, never a loop over the patch of the channels' terms;
 * the taps are summed in (dy, dx) order, centre first.
 *
 * Build defines: VW (lanes), PATCH (the patch radius), NC (channels), NG (guide channels,
 * 0: none), NA and AMAP (light AOVs, --light-aov: the last NA of the NC channels are AOV
 * channels; AMAP the comma list of the weighting channel, one of the first NCW = NC - NA, that
 * each follows). With AOVs the distances and the "no noise" test read the weighting channels
 * only, the weights are applied to every channel, and nlm_prepare (z = the weighting
 * channels) cuts an AOV channel by the same factor cap / u0 as its weighting channel where that
 * is cut and positive (left uncut elsewhere): so the filter stays linear in each AOV. NA = 0
 * builds today's kernels. NLM_JOINT (below) 1 or 2: the distance also reads each AOV channel,
 * normalised by its own noise; the weights stay one set for every channel (one operator).
 */
#ifndef VW
#define VW 16
#endif
#ifndef NC
#error "NC (channels) must be defined"
#endif
#ifndef NG
#define NG 0
#endif
#ifndef NA
#define NA 0
#endif
#define NCW (NC - NA)
/* NLM_JOINT (--aov-distance, light AOVs only): 0 the distance of the weighting channels alone
 * (beauty); 1 the mean of every channel's term, each AOV channel normalised by its own noise
 * (stage 3's AOV_STATS planes) (mean); 2 the largest of the passes' own channel means (the
 * beauty's and each AOV's, NCW channels each, in order) (max). NDC: the channels whose terms
 * the distance reads. */
#ifndef NLM_JOINT
#define NLM_JOINT 0
#endif
#if NLM_JOINT == 0
#define NDC NCW
#else
#define NDC NC
#endif
#if NLM_JOINT == 2 && NA % NCW != 0
#error "NLM_JOINT 2 needs each AOV to have the NCW channels of its pass"
#endif
#ifndef PATCH
#error "PATCH (the patch radius) must be defined"
#endif
#include "lanes.h"
/* The patch radius is built in, so that the patch and channel loops unroll (F in the formulas);
 * the search radius R is an argument (one program serves every search radius). */
#define F PATCH
/* s += SHIFT(a, b, 1); ... s += SHIFT(a, b, 2 F); in that order, each shift a constant (the row
 * sums' shuffles below: __builtin_shufflevector takes constant indices, hence a macro);
 * F <= quieten.stages.nlm_filter.MAX_PATCH = 4. */
#if F == 0
#define NLM_ADD_SHIFTS(s, SHIFT, a, b)
#elif F == 1
#define NLM_ADD_SHIFTS(s, SHIFT, a, b) s += SHIFT(a, b, 1); s += SHIFT(a, b, 2)
#elif F == 2
#define NLM_ADD_SHIFTS(s, SHIFT, a, b) s += SHIFT(a, b, 1); s += SHIFT(a, b, 2); \
    s += SHIFT(a, b, 3); s += SHIFT(a, b, 4)
#elif F == 3
#define NLM_ADD_SHIFTS(s, SHIFT, a, b) s += SHIFT(a, b, 1); s += SHIFT(a, b, 2); \
    s += SHIFT(a, b, 3); s += SHIFT(a, b, 4); s += SHIFT(a, b, 5); s += SHIFT(a, b, 6)
#elif F == 4
#define NLM_ADD_SHIFTS(s, SHIFT, a, b) s += SHIFT(a, b, 1); s += SHIFT(a, b, 2); \
    s += SHIFT(a, b, 3); s += SHIFT(a, b, 4); s += SHIFT(a, b, 5); s += SHIFT(a, b, 6); \
    s += SHIFT(a, b, 7); s += SHIFT(a, b, 8)
#else
#error "PATCH above 4 (MAX_PATCH): add its shifts to NLM_ADD_SHIFTS"
#endif

/* The helpers below are called with constant mode arguments, so that inlining leaves one
 * specialised copy per call (what the macros they replace expanded to). */
#if defined(__clang__)
#define NLM_INLINE inline __attribute__((always_inline))
#else
#define NLM_INLINE inline
#endif

/* The search window: the taps within the disc of radius R + 1/2 (quieten.method.in_search_window,
 * the one statement of it), 69 of the square's 81 at R = 4. */
NLM_INLINE int nlm_in_window(int dy, int dx, int R) { return dx * dx + dy * dy <= R * R + R; }

#define NLM_EPS 1e-4f      /* quieten.reference.nlm_filter.EPS */
#define NLM_MIN_COUNT 3.0f /* quieten.reference.nlm_filter.MIN_COUNT */
#define NLM_E_CUT 40.0f    /* quieten.reference.nlm_filter.E_CUT: no denormal weights (slow on CPUs) */
/* Guide arrays' length (1 without guides: declared, never read). */
#define NLM_NGA (NG > 0 ? NG : 1)

/* How a work-item reads the pixels x + dx of a row: NLM_PLAIN where every lane's pixel lies on
 * the row (plain vector loads), NLM_CLAMPED per lane clamped, NLM_CLAMPED_TWICE the offset pixel
 * of a clamped pixel, clamp(clamp(x + l) + dx) (nlm_tile's ring: the D plane's values past a
 * row's ends are its end pixels'). One test per work-item, not per load: a test in every load
 * had left LLVM assembling the loads from 2-float pieces. */
#define NLM_PLAIN 0
#define NLM_CLAMPED 1
#define NLM_CLAMPED_TWICE 2
/* Lanes on the row read clamp(xs + l + dx), lanes_clamped's (a plain load where those lie on
 * the row); lanes off it the end pixel's offset, one value each end. */
NLM_INLINE floatN nlm_offset_clamped(__global const float *p, int xs, int dx, int W)
{
#if VW == 1
    return p[clamp_index(clamp_index(xs, W) + dx, W)];
#else
    floatN v = lanes_clamped(p, xs + dx, W);
    const intN lane = lanes_iota();
    if (xs < 0) v = select(v, (floatN)(p[clamp_index(dx, W)]), xs + lane < 0);
    if (xs + VW - 1 >= W) v = select(v, (floatN)(p[clamp_index(W - 1 + dx, W)]), xs + lane >= W);
    return v;
#endif
}
NLM_INLINE floatN nlm_load(__global const float *p, int x, int dx, int mode, int W)
{
    if (mode == NLM_PLAIN) return lanes_load(p, x + dx);
    if (mode == NLM_CLAMPED) return lanes_clamped(p, x + dx, W);
    return nlm_offset_clamped(p, x, dx, W);
}
/* The lanes of pixels x .. x + VW - 1 that lie on the row (all of them for NLM_PLAIN). */
NLM_INLINE intN nlm_on_row(int x, int mode, int W)
{
    const intN lane = lanes_iota();
    return mode == NLM_PLAIN ? (intN)(LANES_TRUE) : ((x + lane) >= 0) & ((x + lane) < W);
}

/* The patch's row sum, sum of p[x + t] for t = -F .. F in that order, per lane: clamped, and
 * where the span lies inside the row. Inside (VW = 16) from two loads and a shuffle per t: LLVM
 * had turned the 2 F + 1 overlapping vector loads into loads of 2 floats and reassembled them
 * (seen in PoCL's compiled code: ~70 instructions a tap). The same additions: the same bits. */
inline floatN nlm_row_sum_clamped(__global const float *p, int x, int W)
{
    floatN s = lanes_clamped(p, x - F, W);
    _Pragma("unroll") for (int t = 1 - F; t <= F; ++t) s += lanes_clamped(p, x + t, W);
    return s;
}
#if (VW == 16 || (VW == 8 && F <= 4)) && defined(__clang__)
/* lane l of shift t (1 .. 2 F): x + l - F + t, a's lane l + t, else b's lane l + t - 2 F */
#define NLM_I(l, t) ((l) + (t) < VW ? (l) + (t) : VW + (l) + (t) - 2 * F)
#if VW == 16
#define NLM_SHIFT(a, b, t) __builtin_shufflevector(a, b, NLM_I(0, t), NLM_I(1, t), NLM_I(2, t), \
    NLM_I(3, t), NLM_I(4, t), NLM_I(5, t), NLM_I(6, t), NLM_I(7, t), NLM_I(8, t), NLM_I(9, t),  \
    NLM_I(10, t), NLM_I(11, t), NLM_I(12, t), NLM_I(13, t), NLM_I(14, t), NLM_I(15, t))
#else
#define NLM_SHIFT(a, b, t) __builtin_shufflevector(a, b, NLM_I(0, t), NLM_I(1, t), NLM_I(2, t), \
    NLM_I(3, t), NLM_I(4, t), NLM_I(5, t), NLM_I(6, t), NLM_I(7, t))
#endif
inline floatN nlm_row_sum_inside(__global const float *p, int x)
{
    const floatN a = lanes_load(p, x - F), b = lanes_load(p, x + F);   /* 2 F <= VW */
    floatN s = a;
    NLM_ADD_SHIFTS(s, NLM_SHIFT, a, b);
    return s;
}
#else   /* other widths, and VW = 1 (GPUs): plain loads */
inline floatN nlm_row_sum_inside(__global const float *p, int x)
{
    floatN s = lanes_load(p, x - F);
    _Pragma("unroll") for (int t = 1 - F; t <= F; ++t) s += lanes_load(p, x + t);
    return s;
}
#endif
/* mode NLM_PLAIN or NLM_CLAMPED */
NLM_INLINE floatN nlm_row_sum(__global const float *p, int x, int mode, int W)
{
    return mode == NLM_PLAIN ? nlm_row_sum_inside(p, x) : nlm_row_sum_clamped(p, x, W);
}

/* Step 1: the variance of the blend from stage 3's count and var. */
inline floatN nlm_blend_var(floatN n, floatN var)
{
    return select(var / fmax(n, 1.0f), var / fmax(n - 1.0f, 1.0f), n >= NLM_MIN_COUNT);
}

/* The power of two that brings m into [1, 2) (m clamped to [FLT_MIN, 2^126]; NaN: FLT_MIN's):
 * prepare stores it per pixel and channel for max(|u|, sd), and a pair's scale is the smaller
 * of its two pixels' (the scale of the larger magnitude), so nlm_distance pays one fmin. */
inline floatN nlm_scale(floatN m)
{
    const floatN mm = clamp(m, FLT_MIN, 0x1p126f);
    return as_floatN((intN)(254 << 23) - (as_intN(mm) & 0x7f800000));
}

/* Steps 1-2 for channel z: u = the firefly-guarded blend (firefly = 0: the blend; cut where the
 * value lies more than firefly neighbour deviations above the 8 neighbours' largest and its own
 * variance exceeds theirs), sd = the square root of the 3x3 box mean of the blend's variance. */
__kernel void nlm_prepare(__global const float *blend, __global const float *stats,
                          __global float *u_out, __global float *sd_out, __global float *sc_out,
                          __global float *Z, __global float *V,
                          const int H, const int W, const float firefly)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= W || y >= H || c >= NCW) return;
    const size_t plane = (size_t)NC * H * W;
    const intN lane = lanes_iota();
    floatN s = (floatN)(0.0f), n = (floatN)(0.0f);
    floatN m = (floatN)(-INFINITY), s2 = (floatN)(0.0f), vr_p = (floatN)(0.0f);
    for (int dy = -1; dy <= 1; ++dy) {
        const int yj = y + dy;
        if (yj < 0 || yj >= H) continue;
        const size_t rj = PIX(c, yj, 0, H, W);
        for (int dx = -1; dx <= 1; ++dx) {
            const int xj = x + dx;
            const intN inx = ((xj + lane) >= 0) & ((xj + lane) < W);
            const floatN vr = nlm_blend_var(lanes_clamped(stats + rj, xj, W),
                                            lanes_clamped(stats + 2 * plane + rj, xj, W));
            s += select((floatN)(0.0f), vr, inx);
            n += select((floatN)(0.0f), (floatN)(1.0f), inx);
            if (dx == 0 && dy == 0) { vr_p = vr; continue; }
            const floatN uj = lanes_clamped(blend + rj, xj, W);
            m = select(m, fmax(m, uj), inx & lanes_finite(uj));
            s2 = select(s2, fmax(s2, vr), inx);
        }
    }
    const size_t row = PIX(c, y, 0, H, W);
    const floatN u0 = lanes_clamped(blend + row, x, W);
    const floatN cap = m + firefly * sqrt(s2);
    intN cut = (m > -INFINITY) & (u0 > cap) & (vr_p > s2) & lanes_finite(u0);
    if (!(firefly > 0.0f)) cut = (intN)(0);
    const floatN u = select(u0, cap, cut);
    const floatN sd = sqrt(s / n);
    lanes_store(u_out + row, x, W, u);
    lanes_store(sd_out + row, x, W, sd);
    lanes_store(sc_out + row, x, W, nlm_scale(fmax(fabs(u), sd)));
    lanes_store(V + row, x, W, u);                      /* the centre tap, weight 1 */
    if (c == 0) lanes_store(Z + PIX(0, y, 0, H, W), x, W, (floatN)(1.0f));
#if NA > 0
    /* light AOVs mapped to c: the same cut as a factor, so that it stays linear */
    const int amap[NA] = {AMAP};
    const intN scale = cut & (u0 > 0.0f);
    const floatN f = select((floatN)(1.0f), cap / u0, scale);
    for (int j = 0; j < NA; ++j) {
        if (amap[j] != c) continue;
        const size_t ra = PIX(NCW + j, y, 0, H, W);
        const floatN a0 = lanes_clamped(blend + ra, x, W);
        const floatN ua = select(a0, a0 * f, scale);
        lanes_store(u_out + ra, x, W, ua);
#if NLM_JOINT
        /* the AOV's own noise (its stats planes, AOV_STATS): step 1 as for c */
        floatN sa = (floatN)(0.0f);
        for (int dy = -1; dy <= 1; ++dy) {
            const int yj = y + dy;
            if (yj < 0 || yj >= H) continue;
            const size_t rj = PIX(NCW + j, yj, 0, H, W);
            for (int dx = -1; dx <= 1; ++dx) {
                const int xj = x + dx;
                const intN inx = ((xj + lane) >= 0) & ((xj + lane) < W);
                const floatN vr = nlm_blend_var(lanes_clamped(stats + rj, xj, W),
                                                lanes_clamped(stats + 2 * plane + rj, xj, W));
                sa += select((floatN)(0.0f), vr, inx);
            }
        }
        const floatN sda = sqrt(sa / n);
        lanes_store(sd_out + ra, x, W, sda);
        lanes_store(sc_out + ra, x, W, nlm_scale(fmax(fabs(ua), sda)));
#else
        lanes_store(sd_out + ra, x, W, (floatN)(0.0f));   /* not read: the noise is c's */
#endif
        lanes_store(V + ra, x, W, ua);
    }
#endif
}

/* Step 5's per-pixel part for guide channel z: b = min(w / max(floor, G), FLT_MAX), G the
 * squared central-difference gradient of the centre frame's guide (clamped indices; fmax: a
 * NaN gradient leaves the floor, an infinite one gives b = 0). gpar: NG floors, then NG
 * weights 1 / (feature_k^2 n_f) (quieten.stages.nlm_filter). */
__kernel void nlm_guides(__global const float *guides, __constant float *gpar,
                         __global float *B, const int H, const int W, const int gslot)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1), g = get_global_id(2);
    if (x >= W || y >= H || g >= NG) return;
    __global const float *plane = guides + RING(gslot, g, 0, 0, NG, H, W);
    const floatN gx = 0.5f * (lanes_clamped(plane + (size_t)y * W, x + 1, W)
                              - lanes_clamped(plane + (size_t)y * W, x - 1, W));
    const floatN gy = 0.5f * (lanes_clamped(plane + (size_t)clamp_index(y + 1, H) * W, x, W)
                              - lanes_clamped(plane + (size_t)clamp_index(y - 1, H) * W, x, W));
    const floatN m = fmax((floatN)(gpar[g]), gx * gx + gy * gy);
    lanes_store(B + PIX(g, y, 0, H, W), x, W, fmin(gpar[NG + g] / m, FLT_MAX));
}

/* Step 3's term t_c of one channel for the pixels p (centre values up, sp and scale cp) and
 * their offset pixels q (uq, sq, scq); nlm_distance and nlm_tile both call it (the same bits). */
/* min(a, b) as x86's minps takes it (b unless a < b): one instruction where fmin's NaN rule
 * costs three. In nlm_term the same D as fmin: scales are never NaN (nlm_scale), a NaN vp
 * gives vq as fmin does, and a NaN vq makes the term NaN (D = +inf) either way. */
inline floatN nlm_min(floatN a, floatN b) { return select(b, a, a < b); }
/* max(a, b) as maxps takes it (b unless a > b): fmax where neither is NaN; the taps' patch
 * distances never are, and a NaN feature distance marks its row for the exact rule anyway. */
inline floatN nlm_max(floatN a, floatN b) { return select(b, a, a > b); }

inline floatN nlm_term(floatN upc, floatN spc, floatN cpc, floatN uq, floatN sq, floatN scq,
                       float k2)
{
    const floatN sc = nlm_min(cpc, scq);
    const floatN a = upc * sc, b = uq * sc, ap = spc * sc, aq = sq * sc;
    const floatN vp = ap * ap, vq = aq * aq;
    const floatN d = a - b;
    const floatN num = d * d - (vp + nlm_min(vp, vq));
    const floatN den = k2 * (vp + vq) + NLM_EPS * (a * a + b * b);
    /* 0 / 0 (both pixels 0 without noise) as 0 in one maxps, where a select took four: a den
     * of 0 has num 0, a NaN den a NaN num, and a den > 0 is >= FLT_MIN for k >= 1e-12 (the
     * pair's larger magnitude scaled to >= 2^-23); below, finite as in the reference */
    return num / nlm_max(den, (floatN)(FLT_MIN));
}

/* The channel mean of the terms, +inf where not finite (what the D plane holds). */
inline floatN nlm_mean(floatN acc)
{
    const floatN Dm = acc * (1.0f / (float)(NLM_JOINT == 1 ? NC : NCW));
    return select((floatN)(INFINITY), Dm, fabs(Dm) <= FLT_MAX);   /* false for NaN too */
}
/* D of offset (dy, dx) for the pixels x .. x + VW - 1 (centre values up, sp, cp of channels
 * 0 .. NDC - 1), the offset pixels in row yq read by mode: the terms of the channels added in
 * order, their mean. Max (NLM_JOINT 2): per pass its mean (+inf where not finite), the largest. */
NLM_INLINE floatN nlm_offset_distance(const floatN *up, const floatN *sp, const floatN *cp,
                                      __global const float *u, __global const float *sd,
                                      __global const float *scale, int yq, int x, int dx,
                                      int mode, float k2, int H, int W)
{
#if NLM_JOINT == 2
    floatN acc = (floatN)(-INFINITY), accp = (floatN)(0.0f);
#else
    floatN acc = (floatN)(0.0f);
#endif
    _Pragma("unroll") for (int c = 0; c < NDC; ++c) {
        const size_t rq = PIX(c, yq, 0, H, W);
        const floatN t = nlm_term(up[c], sp[c], cp[c], nlm_load(u + rq, x, dx, mode, W),
                                  nlm_load(sd + rq, x, dx, mode, W),
                                  nlm_load(scale + rq, x, dx, mode, W), k2);
#if NLM_JOINT == 2
        accp += t;
        if (c % NCW == NCW - 1) { acc = fmax(acc, nlm_mean(accp)); accp = (floatN)(0.0f); }
#else
        acc += t;
#endif
    }
#if NLM_JOINT == 2
    return acc;
#else
    return nlm_mean(acc);
#endif
}

/* The centre values of the distance's channels at pixels x .. of row y (mode NLM_PLAIN or
 * NLM_CLAMPED). */
NLM_INLINE void nlm_load_centre(__global const float *u, __global const float *sd,
                                __global const float *scale, int y, int x, int mode, int H, int W,
                                floatN *up, floatN *sp, floatN *cp)
{
    for (int c = 0; c < NDC; ++c) {
        const size_t rp = PIX(c, y, 0, H, W);
        up[c] = nlm_load(u + rp, x, 0, mode, W);
        sp[c] = nlm_load(sd + rp, x, 0, mode, W);
        cp[c] = nlm_load(scale + rp, x, 0, mode, W);
    }
}

/* The distances of one work-item's pixels to the offsets (dy, dx) of the row into D. */
NLM_INLINE void nlm_distance_row(const floatN *up, const floatN *sp, const floatN *cp,
                                 __global const float *u, __global const float *sd,
                                 __global const float *scale, __global float *D, int y, int yq,
                                 int x, int dy, int R, int mode, float k2, int H, int W)
{
    for (int dx = -R; dx <= R; ++dx) {
        if (!nlm_in_window(dy, dx, R) || (dx == 0 && dy == 0)) continue;  /* the centre: weight 1 */
        lanes_store(D + PIX(dx + R, y, 0, H, W), x, W,
                    nlm_offset_distance(up, sp, cp, u, sd, scale, yq, x, dx, mode, k2, H, W));
    }
}

/* Step 3 for the window's offsets (dy, dx) of one row: D_o(x) = mean over the channels of t_c (+inf
 * where not finite). Each channel's four values are first scaled by the power of two that
 * brings their largest magnitude into [1, 2) (t is homogeneous of degree 0, so exact in value;
 * the squares then neither overflow nor underflow whatever the image's scale). One work-item
 * takes every offset of the row for its pixels: their own values are read once, and the rows
 * it reads stay in cache across the offsets (an offset per work-item streamed the planes from
 * memory once per offset). */
__kernel void nlm_distance(__global const float *u, __global const float *sd,
                           __global const float *scale, __global float *D, const int H,
                           const int W, const int R, const int dy, const float k2)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    const int yq = clamp_index(y + dy, H);
    floatN up[NDC], sp[NDC], cp[NDC];
    nlm_load_centre(u, sd, scale, y, x, NLM_CLAMPED, H, W, up, sp, cp);
    /* a work-item whose taps all lie inside the row reads them with plain vector loads, the
     * first and last of a row clamp per lane (the same values) */
    if (x - R >= 0 && x + VW - 1 + R < W)
        nlm_distance_row(up, sp, cp, u, sd, scale, D, y, yq, x, dy, R, NLM_PLAIN, k2, H, W);
    else
        nlm_distance_row(up, sp, cp, u, sd, scale, D, y, yq, x, dy, R, NLM_CLAMPED, k2, H, W);
}

/* Step 4, first half: sums of D_o over rows y - F .. y + F (clamped), every window offset of
 * row dy in one work-item (as nlm_distance, so that the rows it reads stay in cache); the
 * horizontal half is nlm_accumulate's, along a row. */
__kernel void nlm_box_y(__global const float *D, __global float *Dv, const int H, const int W,
                        const int R, const int dy)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    size_t rows[2 * F + 1];
    for (int t = 0; t < 2 * F + 1; ++t) rows[t] = (size_t)clamp_index(y + t - F, H) * W;
    for (int o = 0; o < 2 * R + 1; ++o) {
        if (!nlm_in_window(dy, o - R, R) || (o == R && dy == 0)) continue;
        __global const float *Do = D + PIX(o, 0, 0, H, W);
        floatN s = lanes_clamped(Do + rows[0], x, W);
        _Pragma("unroll") for (int t = 1; t < 2 * F + 1; ++t)
            s += lanes_clamped(Do + rows[t], x, W);
        lanes_store(Dv + PIX(o, y, 0, H, W), x, W, s);
    }
}

#if NG > 0
/* The feature distance as sum_g (g_q s_g - g_p s_g)^2 with s = sqrt(b) (sb; gs = g_p s): two
 * FMAs per guide channel; a lane where that is not finite marks the row's taps for the exact
 * rule (bad). */
NLM_INLINE floatN nlm_feature_fast(__global const float *guides, const floatN *sb,
                                   const floatN *gs, intN *bad, int gslot, int yq, int xq,
                                   int mode, int H, int W)
{
    floatN df = (floatN)(0.0f);
    _Pragma("unroll") for (int g = 0; g < NG; ++g) {
        const floatN t = fma(nlm_load(guides + RING(gslot, g, yq, 0, NG, H, W), xq, 0, mode, W),
                             sb[g], -gs[g]);
        df = fma(t, t, df);
    }
    *bad |= !(df <= FLT_MAX);
    return df;
}
/* The rule as stated: (g_q - g_p)^2 b, non-finite differences and b = 0 adding 0 (xp: the
 * work-item's first pixel; clamped loads, the rare path's). */
NLM_INLINE floatN nlm_feature_exact(__global const float *guides, __global const float *B,
                                    int gslot, int y, int yq, int xp, int xq, int H, int W)
{
    floatN df = (floatN)(0.0f);
    for (int g = 0; g < NG; ++g) {
        const floatN bg = lanes_clamped(B + PIX(g, y, 0, H, W), xp, W);
        const floatN d = lanes_clamped(guides + RING(gslot, g, yq, 0, NG, H, W), xq, W)
                         - lanes_clamped(guides + RING(gslot, g, y, 0, NG, H, W), xp, W);
        df += select((floatN)(0.0f), d * d * bg, lanes_finite(d) & (bg > 0.0f));
    }
    return df;
}
#endif

/* Steps 4 (second half) and 5 for one tap of the pixels xp .. xp + VW - 1 of row y, its pixels
 * xq .. of row yq read by mode (NLM_PLAIN or NLM_CLAMPED): from the patch sum P the exponent
 * (with guides the feature distance, fast or exact), one exp, the weight added to Zs and the
 * weighted values to Vc (the one statement of the weight-and-sum for nlm_accumulate and
 * nlm_tile). */
NLM_INLINE void nlm_add_tap(floatN P, int exact, int mode, __global const float *u,
                            __global const float *guides, __global const float *B,
                            const floatN *sb, const floatN *gs, intN *bad, int gslot, int y,
                            int yq, int xp, int xq, int H, int W, floatN *Zs, floatN *Vc)
{
    const float inv_area = 1.0f / (float)((2 * F + 1) * (2 * F + 1));
    const intN inx = nlm_on_row(xq, mode, W);
    floatN e = nlm_max(P * inv_area, (floatN)(0.0f));
#if NG > 0
    e = nlm_max(e, exact ? nlm_feature_exact(guides, B, gslot, y, yq, xp, xq, H, W)
                         : nlm_feature_fast(guides, sb, gs, bad, gslot, yq, xq, mode, H, W));
#endif
    /* nlm_min: fmin's bits here (a NaN e gives the cut, as fmin does) in one instruction */
    const floatN w = select((floatN)(0.0f), exp(-nlm_min(e, (floatN)(NLM_E_CUT))),
                            inx & (e < NLM_E_CUT));
    const intN pos = w > 0.0f;
    *Zs += w;
    _Pragma("unroll") for (int c = 0; c < NC; ++c) {
        const floatN uq = nlm_load(u + PIX(c, yq, 0, H, W), xq, 0, mode, W);
        Vc[c] += select((floatN)(0.0f), w * uq, pos);
    }
}

/* g_p s and s = sqrt(b) of the guide channels at pixels x .. of row y (nlm_feature_fast's). */
NLM_INLINE void nlm_load_guides(__global const float *guides, __global const float *B, int gslot,
                                int y, int x, int H, int W, floatN *sb, floatN *gs)
{
    for (int g = 0; g < NG; ++g) {
        sb[g] = sqrt(lanes_clamped(B + PIX(g, y, 0, H, W), x, W));
        gs[g] = lanes_clamped(guides + RING(gslot, g, y, 0, NG, H, W), x, W) * sb[g];
    }
}

/* The taps of row dy for one work-item: the patch distance the sum of 2 F + 1 vertical sums
 * along the row, read by mode (NLM_PLAIN: every lane's taps on the row, so no lane mask). */
NLM_INLINE void nlm_taps_row(int exact, int mode, __global const float *u,
                             __global const float *Dv, __global const float *guides,
                             __global const float *B, const floatN *sb, const floatN *gs,
                             intN *bad, int gslot, int y, int yq, int x, int dy, int R, int H,
                             int W, floatN *Zs, floatN *Vc)
{
    for (int dx = -R; dx <= R; ++dx) {
        if (dx == 0 && dy == 0) continue;
        if (!nlm_in_window(dy, dx, R)) continue;
        const floatN P = nlm_row_sum(Dv + PIX(dx + R, y, 0, H, W), x, mode, W);
        nlm_add_tap(P, exact, mode, u, guides, B, sb, gs, bad, gslot, y, yq, x, x + dx, H, W,
                    Zs, Vc);
    }
}

/* Steps 4 (second half) and 5 for the taps of row dy: per tap the patch distance, the feature
 * distance, one exp; the weighted sums of every channel added to Z and V. */
__kernel void nlm_accumulate(__global const float *u, __global const float *Dv,
                             __global const float *guides, __global const float *B,
                             __global float *Z, __global float *V, const int H, const int W,
                             const int R, const int dy, const int gslot)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    const int yq = y + dy;
    if (yq < 0 || yq >= H) return;
    floatN Vc[NC], V0[NC];
    for (int c = 0; c < NC; ++c) V0[c] = Vc[c] = lanes_clamped(V + PIX(c, y, 0, H, W), x, W);
    const floatN Z0 = lanes_clamped(Z + PIX(0, y, 0, H, W), x, W);
    floatN Zs = Z0;
    intN bad = (intN)(0);
    floatN sb[NLM_NGA], gs[NLM_NGA];
#if NG > 0
    nlm_load_guides(guides, B, gslot, y, x, H, W, sb, gs);
#endif
    /* A work-item whose taps all lie inside the row reads them with plain vector loads; the
     * others (the first and last of a row) clamp per lane: the same values. */
    const int reach = max(R, F);
    if (x - reach >= 0 && x + VW - 1 + reach < W)
        nlm_taps_row(0, NLM_PLAIN, u, Dv, guides, B, sb, gs, &bad, gslot, y, yq, x, dy, R, H, W,
                     &Zs, Vc);
    else
        nlm_taps_row(0, NLM_CLAMPED, u, Dv, guides, B, sb, gs, &bad, gslot, y, yq, x, dy, R, H,
                     W, &Zs, Vc);
    /* Rare (a non-finite guide, an overflow): the row again by the exact rule, from the start
     * (one test per row, not per tap; g_p and b read again there; clamped loads everywhere,
     * the same values as the plain ones inside the row). */
    if (lanes_any(bad)) {
        Zs = Z0;
        for (int c = 0; c < NC; ++c) Vc[c] = V0[c];
        nlm_taps_row(1, NLM_CLAMPED, u, Dv, guides, B, sb, gs, &bad, gslot, y, yq, x, dy, R, H,
                     W, &Zs, Vc);
    }
    lanes_store(Z + PIX(0, y, 0, H, W), x, W, Zs);
    for (int c = 0; c < NC; ++c) lanes_store(V + PIX(c, y, 0, H, W), x, W, Vc[c]);
}

/* ---- CPU devices: every tap of the window in one pass (nlm_tile), in place of the per-strip
 * nlm_distance, nlm_box_y and nlm_accumulate. A work-item takes NLM_M vectors of VW pixels
 * (x .. x + NLM_M VW - 1) of NLM_TH rows; for each row of offsets dy it walks its rows and keeps
 * the distances of the last 2 F + 1 rows, for every offset of the row, in a private ring: the
 * vertical patch sums and the row sums come from the ring in the order the passes take them from
 * the D and Dv planes, so the same bits, and no plane is written but Z and V. A ring row holds
 * NLM_NV vectors, the pixels x - F .. x + NLM_M VW + F - 1 of the row sums (the vectors past the
 * first NLM_M are the neighbour's distances again: the price of not sharing them). Build
 * defines NLM_M, NLM_TH and MAX_SEARCH (the ring's size: quieten.stages.nlm_filter). */
#ifdef NLM_TH
#ifndef NLM_M
#error "NLM_M (vectors per work-item) must be defined with NLM_TH"
#endif
#ifndef MAX_SEARCH
#error "MAX_SEARCH must be defined with NLM_TH"
#endif
#define NLM_NV (NLM_M + (2 * F + VW - 1) / VW)
#define NLM_RING_SIZE ((2 * MAX_SEARCH + 1) * (2 * F + 1) * NLM_NV)
/* The ring's entry of offset o (dx + R), ring row t, vector j. */
NLM_INLINE int nlm_ring(int o, int t, int j) { return (o * (2 * F + 1) + t) * NLM_NV + j; }

/* The patch's row sum for vector k from the vertical sums dv of the ring row (pixel x - F + l
 * of the row at lane l of dv[0], the vectors contiguous): per lane l the sum over t = 0 .. 2 F
 * of pixel k VW + l + t in that order, as nlm_row_sum_* add them. */
#if (VW == 16 || VW == 8) && defined(__clang__) && NLM_NV == NLM_M + 1
#define NLM_PAIR(a, b, t) __builtin_shufflevector(a, b, NLM_P8(t) NLM_P16(t))
#define NLM_P8(t) (t), 1 + (t), 2 + (t), 3 + (t), 4 + (t), 5 + (t), 6 + (t), 7 + (t)
#if VW == 16
#define NLM_P16(t) , 8 + (t), 9 + (t), 10 + (t), 11 + (t), 12 + (t), 13 + (t), 14 + (t), 15 + (t)
#else
#define NLM_P16(t)
#endif
inline floatN nlm_tile_row_sum(const floatN *dv, int k)
{
    const floatN a = dv[k], b = dv[k + 1];
    floatN s = a;
    NLM_ADD_SHIFTS(s, NLM_PAIR, a, b);
    return s;
}
#else   /* other widths: through a private array */
inline floatN nlm_tile_row_sum(const floatN *dv, int k)
{
#if VW == 1
    floatN s = dv[k];
    for (int t = 1; t <= 2 * F; ++t) s += dv[k + t];
#else
    float f[NLM_NV * VW];
    for (int j = 0; j < NLM_NV; ++j) vstoreN(dv[j], 0, f + j * VW);
    floatN s = vloadN(0, f + k * VW);
    for (int t = 1; t <= 2 * F; ++t) s += vloadN(0, f + k * VW + t);
#endif
    return s;
}
#endif

/* The vertical patch sums dv of offset o for the output row whose rows y - F .. y + F lie at
 * ring rows r0, r0 + 1, .. (mod 2 F + 1), added in that order (nlm_box_y's). */
NLM_INLINE void nlm_tile_dv(const floatN *ring, int o, int r0, floatN *dv)
{
    for (int j = 0; j < NLM_NV; ++j) {
        floatN s = ring[nlm_ring(o, r0, j)];
        _Pragma("unroll") for (int t = 1; t < 2 * F + 1; ++t) {
            const int rt = r0 + t;
            s += ring[nlm_ring(o, rt >= 2 * F + 1 ? rt - (2 * F + 1) : rt, j)];
        }
        dv[j] = s;
    }
}

/* The distances of row y (clamp(v), as the D plane holds them) to its offsets in row yq for
 * ring vector j (pixels xs ..), into ring row r; cmode / qmode: how the centre / offset pixels
 * are read. */
NLM_INLINE void nlm_tile_distances(floatN *ring, __global const float *u,
                                   __global const float *sd, __global const float *scale, int y,
                                   int yq, int xs, int j, int r, int dy, int R, int cmode,
                                   int qmode, float k2, int H, int W)
{
    floatN up[NDC], sp[NDC], cp[NDC];
    nlm_load_centre(u, sd, scale, y, xs, cmode, H, W, up, sp, cp);
    for (int dx = -R; dx <= R; ++dx) {
        if (!nlm_in_window(dy, dx, R) || (dx == 0 && dy == 0)) continue;
        ring[nlm_ring(dx + R, r, j)] =
            nlm_offset_distance(up, sp, cp, u, sd, scale, yq, xs, dx, qmode, k2, H, W);
    }
}

/* A work-item's ring row r for row v of offsets dy: each vector j < nj (the others: 0). */
NLM_INLINE void nlm_tile_ring_row(floatN *ring, __global const float *u,
                                  __global const float *sd, __global const float *scale, int v,
                                  int x, int r, int nj, int dy, int R, float k2, int H, int W)
{
    const int y = clamp_index(v, H), yq = clamp_index(y + dy, H);
    for (int j = 0; j < NLM_NV; ++j) {
        if (j >= nj) break;
        const int xs = x - F + j * VW;
        if (xs - R >= 0 && xs + VW - 1 + R < W)
            nlm_tile_distances(ring, u, sd, scale, y, yq, xs, j, r, dy, R, NLM_PLAIN, NLM_PLAIN,
                               k2, H, W);
        else   /* a row's first and last vectors: per-lane clamped pixels */
            nlm_tile_distances(ring, u, sd, scale, y, yq, xs, j, r, dy, R, NLM_CLAMPED,
                               NLM_CLAMPED_TWICE, k2, H, W);
    }
}

/* The fast taps of row dy for output row y (offset row yq, rows y - F .. at ring row r0) of the
 * work-item's nk vectors, added to Zs and Vc; badv: the vectors' lanes for the exact rule. */
NLM_INLINE void nlm_tile_taps(const floatN *ring, __global const float *u,
                              __global const float *guides, __global const float *B,
                              floatN (*sbk)[NLM_NGA], floatN (*gsk)[NLM_NGA],
                              intN *badv, int gslot, int y, int yq, int x, int r0, int nk, int dy,
                              int R, int H, int W, floatN *Zs, floatN (*Vc)[NC])
{
    for (int dx = -R; dx <= R; ++dx) {
        if (dx == 0 && dy == 0) continue;
        if (!nlm_in_window(dy, dx, R)) continue;
        floatN dv[NLM_NV];
        nlm_tile_dv(ring, dx + R, r0, dv);
        for (int k = 0; k < NLM_M; ++k) {
            if (k >= nk) break;
            const int x0 = x + k * VW;
            intN bad = badv[k];
            if (x0 - R >= 0 && x0 + VW - 1 + R < W)
                nlm_add_tap(nlm_tile_row_sum(dv, k), 0, NLM_PLAIN, u, guides, B, sbk[k], gsk[k],
                            &bad, gslot, y, yq, x0, x0 + dx, H, W, &Zs[k], Vc[k]);
            else
                nlm_add_tap(nlm_tile_row_sum(dv, k), 0, NLM_CLAMPED, u, guides, B, sbk[k],
                            gsk[k], &bad, gslot, y, yq, x0, x0 + dx, H, W, &Zs[k], Vc[k]);
            badv[k] = bad;
        }
    }
}

/* Vector k's taps of row dy again by the exact rule, from the sums Zs = Z0, Vc = V0 (rare). */
NLM_INLINE void nlm_tile_exact(const floatN *ring, __global const float *u,
                               __global const float *guides, __global const float *B, int gslot,
                               int y, int yq, int x0, int k, int r0, int dy, int R, int H, int W,
                               floatN *Zs, floatN *Vc)
{
    intN bad = (intN)(0);   /* not read: the exact rule marks nothing */
    for (int dx = -R; dx <= R; ++dx) {
        if (dx == 0 && dy == 0) continue;
        if (!nlm_in_window(dy, dx, R)) continue;
        floatN dv[NLM_NV];
        nlm_tile_dv(ring, dx + R, r0, dv);
        nlm_add_tap(nlm_tile_row_sum(dv, k), 1, NLM_CLAMPED, u, guides, B, 0, 0, &bad, gslot, y,
                    yq, x0, x0 + dx, H, W, Zs, Vc);
    }
}

/* Output row y of the work-item for the taps of row dy, once the ring holds its rows y - F ..
 * y + F (from ring row r0): the sums Z and V read, the taps added, the sums stored. */
NLM_INLINE void nlm_tile_row(const floatN *ring, __global const float *u,
                             __global const float *guides, __global const float *B,
                             __global float *Z, __global float *V, int gslot, int y, int x,
                             int r0, int nk, int dy, int R, int H, int W)
{
    const int yq = y + dy;
    floatN Zs[NLM_M], Z0[NLM_M], Vc[NLM_M][NC], V0[NLM_M][NC];
    floatN sbk[NLM_M][NLM_NGA], gsk[NLM_M][NLM_NGA];
    intN badv[NLM_M];
    for (int k = 0; k < NLM_M; ++k) {
        const int x0 = min(x + k * VW, W - 1);   /* a vector past the row: unused */
        Z0[k] = Zs[k] = lanes_clamped(Z + PIX(0, y, 0, H, W), x0, W);
        for (int c = 0; c < NC; ++c)
            V0[k][c] = Vc[k][c] = lanes_clamped(V + PIX(c, y, 0, H, W), x0, W);
        badv[k] = (intN)(0);
#if NG > 0
        nlm_load_guides(guides, B, gslot, y, x0, H, W, sbk[k], gsk[k]);
#endif
    }
    nlm_tile_taps(ring, u, guides, B, sbk, gsk, badv, gslot, y, yq, x, r0, nk, dy, R, H, W, Zs,
                  Vc);
    for (int k = 0; k < nk; ++k) {
        const int x0 = x + k * VW;
        if (lanes_any(badv[k])) {   /* rare: this vector's row of taps by the exact rule */
            Zs[k] = Z0[k];
            for (int c = 0; c < NC; ++c) Vc[k][c] = V0[k][c];
            nlm_tile_exact(ring, u, guides, B, gslot, y, yq, x0, k, r0, dy, R, H, W, &Zs[k],
                           Vc[k]);
        }
        lanes_store(Z + PIX(0, y, 0, H, W), x0, W, Zs[k]);
        for (int c = 0; c < NC; ++c) lanes_store(V + PIX(c, y, 0, H, W), x0, W, Vc[k][c]);
    }
}

__kernel void nlm_tile(__global const float *u, __global const float *sd,
                       __global const float *scale, __global const float *guides,
                       __global const float *B, __global float *Z, __global float *V,
                       const int H, const int W, const int R, const float k2, const int gslot)
{
    const int x = NLM_M * VW * (int)get_global_id(0), ty0 = NLM_TH * (int)get_global_id(1);
    if (x >= W || ty0 >= H) return;
    const int ty1 = min(H, ty0 + NLM_TH);
    /* the vectors with pixels on the row, and the ring vectors their row sums read */
    const int nk = min(NLM_M, (W - x + VW - 1) / VW), nj = nk + (NLM_NV - NLM_M);
    floatN ring[NLM_RING_SIZE];
    /* a row's last work-item: its vectors past the row are neither computed nor used (0) */
    for (int o = 0; o < 2 * R + 1; ++o)
        for (int t = 0; t < 2 * F + 1; ++t)
            for (int j = nj; j < NLM_NV; ++j) ring[nlm_ring(o, t, j)] = (floatN)(0.0f);
    for (int dy = -R; dy <= R; ++dy) {
        for (int v = ty0 - F; v < ty1 + F; ++v) {
            nlm_tile_ring_row(ring, u, sd, scale, v, x, (v - (ty0 - F)) % (2 * F + 1), nj, dy, R,
                              k2, H, W);
            /* output row v - F once its rows up to v are in the ring (ring row of v - 2 F: r0) */
            const int yo = v - F;
            if (yo < ty0 || yo + dy < 0 || yo + dy >= H) continue;
            nlm_tile_row(ring, u, guides, B, Z, V, gslot, yo, x, (yo - ty0) % (2 * F + 1), nk, dy,
                         R, H, W);
        }
    }
}
#endif

/* Step 6: the weighted mean; a centre that is not finite, or without noise (vs 0 in every
 * channel), stays as it is. */
__kernel void nlm_finish(__global const float *u, __global const float *sd,
                         __global const float *Z, __global const float *V, __global float *out,
                         const int H, const int W)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    const floatN Zs = lanes_clamped(Z + PIX(0, y, 0, H, W), x, W);
    intN noisy = (intN)(0);
    for (int c = 0; c < NCW; ++c)
        noisy |= lanes_clamped(sd + PIX(c, y, 0, H, W), x, W) != 0.0f;
    for (int c = 0; c < NC; ++c) {
        const size_t row = PIX(c, y, 0, H, W);
        const floatN up = lanes_clamped(u + row, x, W);
        const floatN f = lanes_clamped(V + row, x, W) / Zs;
        /* a weighted sum past FLT_MAX (values near it, issue 28): the centre, unfiltered */
        lanes_store(out + row, x, W, select(up, f, lanes_finite(up) & noisy & lanes_finite(f)));
    }
}
