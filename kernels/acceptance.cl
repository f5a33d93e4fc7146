#include "common.h"
/* Stage 2b: which temporal samples belong. Float64 reference and the statement of every rule:
 * host/reference/acceptance.py (this file follows it line for line).
 *
 * Inputs: samples (S,C,H,W) and valid (S,H,W) from the gather (window order), score (S,H,W)
 * (identifier distance of each sample) and ident (the ring, centre slot s0) for the footprint.
 * Outputs: weights (S,H,W), centre (C,H,W) the repaired centre, noise_var (C,H,W),
 * conf (H,W) the effective number of samples.
 * Defines: NS (slots), NC (channels), BOX (box radius), HAS_REG (score/ident given), VW (lanes
 * per work-item, kernels/lanes.h: 1 builds the one body below as a scalar kernel), NCW (the
 * weighting channels, default NC: with light AOVs, --light-aov, the first NCW channels are the
 * main pass's and only they decide usability, luminance and the noise variance; the centre of
 * every channel is repaired; noise_var is written for the first NCW channels only).
 * Two kernels, launched in order: acceptance_luma (NDRange (W, H, NS)) writes each sample's
 * luminance and usability once, so that the box loops of acceptance (NDRange
 * (ceil(W / VW), H)) read one float and one byte per tap instead of the mask and every channel
 * (the same values, bit for bit: the box statistics read ~50 taps per sample, each of which was
 * re-derived every time).
 */
#ifndef NS
#error "NS must be defined"
#endif
#ifndef NC
#error "NC must be defined"
#endif
#ifndef BOX
#define BOX 3
#endif
#ifndef HAS_REG
#define HAS_REG 0
#endif
#ifndef VW
#define VW 16
#endif
#ifndef NCW
#define NCW NC
#endif
#include "lanes.h"

/* Usable: mask 1 and every weighting channel finite; *y = their mean. */
inline int sw_usable(__global const float *samples, __global const uchar *valid, int s, int y,
                     int x, int H, int W, float *yv)
{
    if (!valid[PIX(s, y, x, H, W)]) return 0;
    float acc = 0.0f;
    for (int c = 0; c < NCW; ++c) {
        float a = samples[RING(s, c, y, x, NC, H, W)];
        if (!finite_f(a)) return 0;
        acc += a;
    }
    *yv = acc / (float)NCW;
    return 1;
}

/* Pre-pass: luma[s, y, x] = Y of the sample, luma_ok = whether it is usable (luma 0 if not). */
__kernel void acceptance_luma(__global const float *samples, __global const uchar *valid,
                          __global float *luma, __global uchar *luma_ok, const int H, const int W)
{
    const int x = get_global_id(0), y = get_global_id(1), s = get_global_id(2);
    if (x >= W || y >= H || s >= NS) return;
    float t = 0.0f;
    const int u = sw_usable(samples, valid, s, y, x, H, W, &t);
    luma[PIX(s, y, x, H, W)] = u ? t : 0.0f;
    luma_ok[PIX(s, y, x, H, W)] = (uchar)u;
}

/* ---- acceptance: VW x-adjacent pixels per work-item as lanes. Per lane: box taps in
 * (dy, dx) order, each lane's box clipped to the image by a mask instead of by loop bounds,
 * branches written as select(). */

inline floatN sw_step(floatN q2) { return exp(-0.5f * q2 * q2); }

/* Power of two just above |a| (a = f 2^e, 0.5 <= f < 1: returns e), 0 where a is 0 or not
 * finite, so that a / 2^e lies in [0.5, 1) and its square cannot underflow or overflow. */
inline intN sw_exp2_above(floatN a)
{
    const intN ok = (a > 0.0f) & lanes_finite(a);
    /* frexp's exponent as ilogb + 1 (exact; no pointer argument, docs/gpu.md), 1 on other lanes */
    return select((intN)(0), ilogb(select((floatN)(1.0f), a, ok)) + 1, ok);
}

/* Neighbour pairs over each lane's box (pairs counted at their left / upper pixel,
 * both pixels usable by the masks m; v, m point at row 0 of their planes). want_max: the largest
 * |difference|; else half the smaller of the mean squared horizontal and vertical differences,
 * each divided by sn first (0 where the box has no pair or the result is not finite). */
inline floatN sw_pairs(__global const float *v, __global const uchar *m, int y, int x, int H,
                       int W, floatN sn, int want_max)
{
    floatN dmax = (floatN)(0.0f);
    floatN sh = (floatN)(0.0f), nh = (floatN)(0.0f), sv = (floatN)(0.0f), nv = (floatN)(0.0f);
    for (int dy = -BOX; dy <= BOX; ++dy) {
        const int yy = y + dy;
        if (yy < 0 || yy >= H) continue;
        __global const float *row = v + (size_t)yy * W;
        __global const uchar *mrow = m + (size_t)yy * W;
        for (int dx = -BOX; dx <= BOX; ++dx) {
            const int xx = x + dx;
            const intN u0 = lanes_mask_or_zero(mrow, xx, W);
            const floatN v0 = lanes_or_zero(row, xx, W);
            const intN uh = u0 & lanes_mask_or_zero(mrow, xx + 1, W);
            const floatN dh = lanes_or_zero(row, xx + 1, W) - v0;
            intN uv = (intN)(0);
            floatN dv = (floatN)(0.0f);
            if (yy + 1 < H) {
                uv = u0 & lanes_mask_or_zero(mrow + W, xx, W);
                dv = lanes_or_zero(row + W, xx, W) - v0;
            }
            if (want_max) {
                dmax = select(dmax, fmax(dmax, fabs(dh)), uh);
                dmax = select(dmax, fmax(dmax, fabs(dv)), uv);
            } else {
                const floatN eh = dh / sn, ev = dv / sn;
                sh += select((floatN)(0.0f), eh * eh, uh);
                nh += select((floatN)(0.0f), (floatN)(1.0f), uh);
                sv += select((floatN)(0.0f), ev * ev, uv);
                nv += select((floatN)(0.0f), (floatN)(1.0f), uv);
            }
        }
    }
    if (want_max) return dmax;
    const floatN eh = select((floatN)(INFINITY), sh / nh, nh > 0.0f);
    const floatN ev = select((floatN)(INFINITY), sv / nv, nv > 0.0f);
    const floatN r = 0.5f * fmin(eh, ev);
    return select((floatN)(0.0f), r, lanes_finite(r));
}

/* d = Y_s - Y_r at tap xx of row yy and whether both are usable (*m). */
inline floatN sw_diff(__global const float *luma, __global const uchar *luma_ok, int s, int r,
                      int yy, int xx, int H, int W, intN *m)
{
    *m = lanes_mask_or_zero(luma_ok + PIX(r, yy, 0, H, W), xx, W) &
         lanes_mask_or_zero(luma_ok + PIX(s, yy, 0, H, W), xx, W);
    return lanes_or_zero(luma + PIX(s, yy, 0, H, W), xx, W) - lanes_or_zero(luma + PIX(r, yy, 0, H, W), xx, W);
}

__kernel void acceptance(__global const float *samples, __global const uchar *valid,
                             __global const float *score, __global const float *ident,
                             __global float *weights, __global float *centre,
                             __global float *noise_var, __global float *conf,
                             __global const float *luma, __global const uchar *luma_ok,
                             const int H, const int W, const int CI, const int s0,
                             const float kappa)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    const int r = (NS - 1) / 2;
    const float k2 = kappa * kappa;
#define SW_ROW(s, yy) (luma + PIX(s, yy, 0, H, W))
#define SW_UROW(s, yy) (luma_ok + PIX(s, yy, 0, H, W))
#define SW_CROW(s, c, yy) (samples + RING(s, c, yy, 0, NC, H, W))

    /* centre and its repair */
    const intN ok_r = lanes_mask_or_zero(SW_UROW(r, y), x, W);
    floatN cen[NC];
    floatN fill[NC];
    intN nrep = (intN)(0);
    for (int c = 0; c < NC; ++c) fill[c] = (floatN)(0.0f);
    for (int s = 0; s < NS; ++s) {
        if (s == r) continue;
        const intN u = lanes_mask_or_zero(SW_UROW(s, y), x, W);
        for (int c = 0; c < NCW; ++c)
            fill[c] += select((floatN)(0.0f), lanes_or_zero(SW_CROW(s, c, y), x, W), u);
        nrep += lanes_one(u);
    }
#if NCW < NC
    /* light AOV channels: the same mean of the same samples, summed only where a lane needs
     * it (their centre is repaired where the weighting channels' is) */
    if (lanes_any(ok_r == 0))
        for (int s = 0; s < NS; ++s) {
            if (s == r) continue;
            const intN u = lanes_mask_or_zero(SW_UROW(s, y), x, W);
            for (int c = NCW; c < NC; ++c)
                fill[c] += select((floatN)(0.0f), lanes_or_zero(SW_CROW(s, c, y), x, W), u);
        }
#endif
    const floatN nf = convert_floatN(nrep);
    floatN yc = (floatN)(0.0f);
    for (int c = 0; c < NC; ++c) {
        const floatN rep = select((floatN)(0.0f), fill[c] / nf, nrep > 0);
        cen[c] = select(rep, lanes_or_zero(SW_CROW(r, c, y), x, W), ok_r);
        if (c < NCW) yc += cen[c];
    }
    yc /= (float)NCW;
    const intN centre_ok = ok_r | (nrep > 0);

    /* robust centre: the median network on lanes */
    floatN srt[NS];
    intN nu = (intN)(0);
    for (int s = 0; s < NS; ++s) {
        const intN u = s == r ? centre_ok : lanes_mask_or_zero(SW_UROW(s, y), x, W);
        const floatN t = s == r ? yc : lanes_or_zero(SW_ROW(s, y), x, W);
        srt[s] = select((floatN)(INFINITY), t, u);
        nu += lanes_one(u);
    }
    SORT_NETWORK(floatN, srt, NS);
    floatN mlo = (floatN)(0.0f), mhi = (floatN)(0.0f);
    const intN ilo = (nu - 1) / 2, ihi = nu / 2;
    for (int i = 0; i < NS; ++i) {
        mlo = select(mlo, srt[i], ilo == i);
        mhi = select(mhi, srt[i], ihi == i);
    }
    const floatN ym = select((floatN)(0.0f), 0.5f * (mlo + mhi), nu > 0);
#if HAS_REG
    float footv[VW];
    for (int l = 0; l < VW; ++l)
        footv[l] = x + l < W ? ident_footprint(ident + RING(s0, 0, 0, 0, CI, H, W), x + l, y, H, W, CI)
                             : 0.0f;
    const floatN foot = lanes_from_array(footv);
#endif

    /* noise level of the centre's luminance, for the structure test: the scale 2^nexp (nexp from
     * the box's largest |Y neighbour difference|), then the sums of the scaled squares */
    const intN nexp = sw_exp2_above(sw_pairs(SW_ROW(r, 0), SW_UROW(r, 0), y, x, H, W,
                                             (floatN)(1.0f), 1));
    const floatN sn = ldexp((floatN)(1.0f), nexp);
    const floatN nvy = sw_pairs(SW_ROW(r, 0), SW_UROW(r, 0), y, x, H, W, sn, 0);

    floatN s1w = (floatN)(0.0f), s2w = (floatN)(0.0f);
    for (int s = 0; s < NS; ++s) {
        floatN w;
        if (s == r) {
            w = select((floatN)(0.0f), (floatN)(1.0f), centre_ok);
        } else {
            const intN us = lanes_mask_or_zero(SW_UROW(s, y), x, W);
            const floatN ys = lanes_or_zero(SW_ROW(s, y), x, W);
            /* pass 1: count and mean of d = Y_s - Y_r over each lane's box */
            floatN n = (floatN)(0.0f), sd = (floatN)(0.0f), dmax = (floatN)(0.0f);
            for (int dy = -BOX; dy <= BOX; ++dy) {
                const int yy = y + dy;
                if (yy < 0 || yy >= H) continue;
                for (int dx = -BOX; dx <= BOX; ++dx) {
                    const int xx = x + dx;
                    intN m2;
                    const floatN d = sw_diff(luma, luma_ok, s, r, yy, xx, H, W, &m2);
                    n += select((floatN)(0.0f), (floatN)(1.0f), m2);
                    sd += select((floatN)(0.0f), d, m2);
                    dmax = select(dmax, fmax(dmax, fabs(d)), m2);
                }
            }
            /* Scaled squares: d = a - b, its box mean m and e are divided by sc, the power of
             * two just above the box's largest |d|, before squaring, so that denormal-sized
             * differences do not underflow to var = 0 (z2 = INFINITY: every sample rejected)
             * and huge ones do not overflow. z2 and cq are ratios of squares, so the scale
             * cancels; a power of two makes every rescaling exact, so wherever the unscaled
             * squares stayed in range the weights have the same bits as without it. */
            const intN sexp = sw_exp2_above(dmax);   /* dmax = f 2^sexp, 0.5 <= f < 1 */
            const floatN sc = ldexp((floatN)(1.0f), sexp);
            const floatN mu = sd / n;
            const floatN m = mu / sc;
            /* pass 2: deviations from each lane's box mean */
            floatN dev2 = (floatN)(0.0f);
            for (int dy = -BOX; dy <= BOX; ++dy) {
                const int yy = y + dy;
                if (yy < 0 || yy >= H) continue;
                for (int dx = -BOX; dx <= BOX; ++dx) {
                    const int xx = x + dx;
                    intN m2;
                    const floatN d = sw_diff(luma, luma_ok, s, r, yy, xx, H, W, &m2);
                    const floatN e = (d - mu) / sc;
                    dev2 += select((floatN)(0.0f), e * e, m2);
                }
            }
            const floatN var = dev2 / (n - 1.0f);
            const floatN e = (ys - ym) / sc;
            const intN vpos = var > 0.0f;
            const floatN z2 = select(select((floatN)(INFINITY), (floatN)(0.0f), m == 0.0f),
                                     n * m * m / var, vpos);
            const floatN cq = select(select((floatN)(INFINITY), (floatN)(0.0f), e == 0.0f),
                                     e * e / (k2 * var), vpos);
            /* structure: q = var_true / (2 nvY_true); var and nvy carry the scales
             * 2^(-2 sexp) and 2^(-2 nexp), put back exactly by ldexp (overflow: +inf) */
            const floatN q = select(select((floatN)(INFINITY), (floatN)(0.0f), var == 0.0f),
                                    ldexp(var / (2.0f * nvy), 2 * (sexp - nexp)), nvy > 0.0f);
            w = sw_step(z2 / k2) * sw_step(cq) * sw_step(q / kappa);
#if HAS_REG
            const floatN u = lanes_or_zero(score + PIX(s, y, 0, H, W), x, W) / foot;
            w = select(w, w * exp(-0.5f * u * u), foot > 0.0f);
#endif
            w = select((floatN)(0.0f), w, lanes_finite(w) & us & (n >= 2.0f));
        }
        lanes_store(weights + PIX(s, y, 0, H, W), x, W, w);
        s1w += w;
        s2w += w * w;
    }
    const floatN cf = select((floatN)(0.0f), s1w * s1w / s2w, s2w > 0.0f);

    /* spatial noise variance of the centre frame, per channel: half the smaller of the mean
     * squared horizontal and vertical neighbour differences over the box (pairs counted at
     * their left / upper pixel, both usable as gathered; / 1 is exact) */
    floatN nvar_c[NCW];
    for (int c = 0; c < NCW; ++c)
        nvar_c[c] = sw_pairs(SW_CROW(r, c, 0), SW_UROW(r, 0), y, x, H, W, (floatN)(1.0f), 0);

    for (int c = 0; c < NC; ++c) {
        lanes_store(centre + PIX(c, y, 0, H, W), x, W, cen[c]);
        if (c < NCW) lanes_store(noise_var + PIX(c, y, 0, H, W), x, W, nvar_c[c]);
    }
    lanes_store(conf + PIX(0, y, 0, H, W), x, W, cf);
#undef SW_ROW
#undef SW_UROW
#undef SW_CROW
}
