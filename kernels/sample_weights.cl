#include "common.h"
/* Stage 2b: which temporal samples belong. Float64 reference and the statement of every rule:
 * host/reference/sample_weights.py (this file follows it line for line).
 *
 * Inputs: samples (S,C,H,W) and valid (S,H,W) from the gather (window order), score (S,H,W)
 * (identifier distance of each sample) and ident (the ring, centre slot s0) for the footprint.
 * Outputs: weights (S,H,W), centre (C,H,W) the repaired centre, noise_var (C,H,W),
 * conf (H,W) the effective number of samples.
 * Defines: NS (slots), NC (channels), BOX (box radius), HAS_REG (score/ident given).
 * Two kernels, launched in order: sample_luma (NDRange (W, H, NS)) writes each sample's
 * luminance and usability once, so that the box loops of sample_weights (NDRange (W, H)) read
 * one float and one byte per tap instead of the mask and every channel (the same values, bit for
 * bit: the box statistics read ~50 taps per sample, each of which was re-derived every time).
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

/* Usable: mask 1 and every channel finite; *y = the channel mean. */
inline int sw_usable(__global const float *samples, __global const uchar *valid, int s, int y,
                     int x, int H, int W, float *yv)
{
    if (!valid[PIX(s, y, x, H, W)]) return 0;
    float acc = 0.0f;
    for (int c = 0; c < NC; ++c) {
        float a = samples[RING(s, c, y, x, NC, H, W)];
        if (!finite_f(a)) return 0;
        acc += a;
    }
    *yv = acc / (float)NC;
    return 1;
}

/* Pre-pass: luma[s, y, x] = Y of the sample, luma_ok = whether it is usable (luma 0 if not). */
__kernel void sample_luma(__global const float *samples, __global const uchar *valid,
                          __global float *luma, __global uchar *luma_ok, const int H, const int W)
{
    const int x = get_global_id(0), y = get_global_id(1), s = get_global_id(2);
    if (x >= W || y >= H || s >= NS) return;
    float t = 0.0f;
    const int u = sw_usable(samples, valid, s, y, x, H, W, &t);
    luma[PIX(s, y, x, H, W)] = u ? t : 0.0f;
    luma_ok[PIX(s, y, x, H, W)] = (uchar)u;
}

/* sw_usable from the pre-pass's buffers. */
inline int sw_luma(__global const float *luma, __global const uchar *luma_ok, int s, int y, int x,
                   int H, int W, float *yv)
{
    const size_t i = PIX(s, y, x, H, W);
    if (!luma_ok[i]) return 0;
    *yv = luma[i];
    return 1;
}

inline float sw_step(float q2) { return exp(-0.5f * q2 * q2); }

/* Power of two just above |a| (a = f 2^e, 0.5 <= f < 1: returns e), 0 when a is 0 or not finite,
 * so that a / 2^e lies in [0.5, 1) and its square cannot underflow or overflow. */
inline int sw_exp2_above(float a)
{
    if (!(a > 0.0f && finite_f(a))) return 0;
    return ilogb(a) + 1;  /* = frexp's exponent (exact); no pointer argument (docs/gpu.md) */
}

/* Spatial noise variance of the centre's luminance Y_r over the box (as noise_var below, on Y):
 * half the smaller of the mean squared horizontal and vertical neighbour differences, pairs
 * counted at their left / upper pixel, both usable as gathered. Returned divided by 2^(2 *nexp),
 * nexp = sw_exp2_above(the box's largest |Y neighbour difference|), 0 where the box has no pair. */
/* The centre's Y and usability over the box plus one row and column (the noise pairs' second
 * pixels), row stride SW_K: read once per pixel, used by every box loop below. */
#define SW_K (2 * BOX + 2)
inline void sw_centre_box(__global const float *luma, __global const uchar *luma_ok, int r, int y0,
                          int x0, int ny, int nx, int H, int W, float *yb, uchar *ub)
{
    for (int j = 0; j < ny; ++j)
        for (int i = 0; i < nx; ++i) {
            float t = 0.0f;
            ub[j * SW_K + i] = (uchar)sw_luma(luma, luma_ok, r, y0 + j, x0 + i, H, W, &t);
            yb[j * SW_K + i] = t;
        }
}

inline float sw_noise_y(const float *yb, const uchar *ub, int y0, int y1, int x0, int x1, int ny,
                        int nx, int *nexp)
{
    const int K = SW_K;
    const int by = y1 - y0 + 1, bx = x1 - x0 + 1;
    /* pass 1: the largest |difference|, for the scale */
    float dmax = 0.0f;
    for (int j = 0; j < by; ++j)
        for (int i = 0; i < bx; ++i) {
            if (!ub[j * K + i]) continue;
            const float v0 = yb[j * K + i];
            if (i + 1 < nx && ub[j * K + i + 1]) dmax = fmax(dmax, fabs(yb[j * K + i + 1] - v0));
            if (j + 1 < ny && ub[(j + 1) * K + i]) dmax = fmax(dmax, fabs(yb[(j + 1) * K + i] - v0));
        }
    *nexp = sw_exp2_above(dmax);
    const float sn = ldexp(1.0f, *nexp);
    /* pass 2: the scaled squares */
    float sh = 0.0f, nh = 0.0f, sv = 0.0f, nv = 0.0f;
    for (int j = 0; j < by; ++j)
        for (int i = 0; i < bx; ++i) {
            if (!ub[j * K + i]) continue;
            const float v0 = yb[j * K + i];
            if (i + 1 < nx && ub[j * K + i + 1]) {
                float d = (yb[j * K + i + 1] - v0) / sn;
                sh += d * d; nh += 1.0f;
            }
            if (j + 1 < ny && ub[(j + 1) * K + i]) {
                float d = (yb[(j + 1) * K + i] - v0) / sn;
                sv += d * d; nv += 1.0f;
            }
        }
    float eh = nh > 0.0f ? sh / nh : INFINITY, ev = nv > 0.0f ? sv / nv : INFINITY;
    float nvar = 0.5f * fmin(eh, ev);
    return finite_f(nvar) ? nvar : 0.0f;
}

__kernel void sample_weights(__global const float *samples, __global const uchar *valid,
                             __global const float *score, __global const float *ident,
                             __global float *weights, __global float *centre,
                             __global float *noise_var, __global float *conf,
                             __global const float *luma, __global const uchar *luma_ok,
                             const int H, const int W, const int CI, const int s0,
                             const float kappa)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    const int r = (NS - 1) / 2;
    const float k2 = kappa * kappa;

    /* centre and its repair: the mean of the usable temporal samples, slot order */
    float yr;
    int ok_r = sw_luma(luma, luma_ok, r, y, x, H, W, &yr);
    float cen[NC];
    float yc = 0.0f;
    int centre_ok = ok_r;
    if (ok_r) {
        for (int c = 0; c < NC; ++c) cen[c] = samples[RING(r, c, y, x, NC, H, W)];
    } else {
        int n = 0;
        for (int c = 0; c < NC; ++c) cen[c] = 0.0f;
        for (int s = 0; s < NS; ++s) {
            float t;
            if (s == r || !sw_luma(luma, luma_ok, s, y, x, H, W, &t)) continue;
            for (int c = 0; c < NC; ++c) cen[c] += samples[RING(s, c, y, x, NC, H, W)];
            ++n;
        }
        for (int c = 0; c < NC; ++c) cen[c] = n > 0 ? cen[c] / (float)n : 0.0f;
        centre_ok = n > 0;
    }
    for (int c = 0; c < NC; ++c) { yc += cen[c]; centre[PIX(c, y, x, H, W)] = cen[c]; }
    yc /= (float)NC;

    /* robust centre: median of the usable Y (fixed-index network; unused slots sort last) */
    float srt[NS];
    int nu = 0;
    for (int s = 0; s < NS; ++s) {
        float t;
        int u = s == r ? centre_ok : sw_luma(luma, luma_ok, s, y, x, H, W, &t);
        if (s == r) t = yc;
        srt[s] = u ? t : INFINITY;
        nu += u;
    }
    SORT_NETWORK(float, srt, NS);
    float mlo = 0.0f, mhi = 0.0f;
    for (int i = 0; i < NS; ++i) {
        if (i == (nu - 1) / 2) mlo = srt[i];
        if (i == nu / 2) mhi = srt[i];
    }
    const float ym = nu > 0 ? 0.5f * (mlo + mhi) : 0.0f;
#if HAS_REG
    const float foot = ident_footprint(ident + RING(s0, 0, 0, 0, CI, H, W), x, y, H, W, CI);
#endif
    const int y0 = max(y - BOX, 0), y1 = min(y + BOX, H - 1);
    const int x0 = max(x - BOX, 0), x1 = min(x + BOX, W - 1);
    /* noise level of the centre's luminance, for the structure test (scaled by 2^(-2 nexp)) */
    const int ny = min(y1 + 1, H - 1) - y0 + 1, nx = min(x1 + 1, W - 1) - x0 + 1;
    float yb[SW_K * SW_K];
    uchar ub[SW_K * SW_K];
    sw_centre_box(luma, luma_ok, r, y0, x0, ny, nx, H, W, yb, ub);
    int nexp = 0;
    const float nvy = sw_noise_y(yb, ub, y0, y1, x0, x1, ny, nx, &nexp);
    float s1w = 0.0f, s2w = 0.0f;
    for (int s = 0; s < NS; ++s) {
        float w = 0.0f, ys;
        if (s == r) {
            w = centre_ok ? 1.0f : 0.0f;
        } else if (sw_luma(luma, luma_ok, s, y, x, H, W, &ys)) {
            /* pass 1: count and mean of d = Y_s - Y_r over the box */
            float n = 0.0f, sd = 0.0f, dmax = 0.0f;
            for (int yy = y0; yy <= y1; ++yy)
                for (int xx = x0; xx <= x1; ++xx) {
                    const int bi = (yy - y0) * SW_K + (xx - x0);
                    float a, b = yb[bi];
                    if (ub[bi] && sw_luma(luma, luma_ok, s, yy, xx, H, W, &a)) {
                        n += 1.0f; sd += a - b; dmax = fmax(dmax, fabs(a - b));
                    }
                }
            if (n >= 2.0f) {
                /* Scaled squares: d = a - b, its box mean m and e are divided by sc, the power of
                 * two just above the box's largest |d|, before squaring, so that denormal-sized
                 * differences do not underflow to var = 0 (z2 = INFINITY: every sample rejected)
                 * and huge ones do not overflow. z2 and cq are ratios of squares, so the scale
                 * cancels; a power of two makes every rescaling exact, so wherever the unscaled
                 * squares stayed in range the weights have the same bits as without it. */
                const int sexp = sw_exp2_above(dmax);   /* dmax = f 2^sexp, 0.5 <= f < 1 */
                const float sc = ldexp(1.0f, sexp);
                const float mu = sd / n;
                const float m = mu / sc;
                /* pass 2: deviations from this box mean */
                float dev2 = 0.0f;
                for (int yy = y0; yy <= y1; ++yy)
                    for (int xx = x0; xx <= x1; ++xx) {
                        const int bi = (yy - y0) * SW_K + (xx - x0);
                        float a, b = yb[bi];
                        if (ub[bi] && sw_luma(luma, luma_ok, s, yy, xx, H, W, &a)) {
                            float e = ((a - b) - mu) / sc;
                            dev2 += e * e;
                        }
                    }
                const float var = dev2 / (n - 1.0f);   /* the box variance / sc^2 */
                const float e = (ys - ym) / sc;
                float z2, cq;
                if (var > 0.0f) { z2 = n * m * m / var; cq = e * e / (k2 * var); }
                else { z2 = m == 0.0f ? 0.0f : INFINITY; cq = e == 0.0f ? 0.0f : INFINITY; }
                /* structure: q = var_true / (2 nvY_true); var and nvy carry the scales
                 * 2^(-2 sexp) and 2^(-2 nexp), put back exactly by ldexp (overflow: +inf) */
                float q;
                if (nvy > 0.0f) q = ldexp(var / (2.0f * nvy), 2 * (sexp - nexp));
                else q = var == 0.0f ? 0.0f : INFINITY;
                w = sw_step(z2 / k2) * sw_step(cq) * sw_step(q / kappa);
#if HAS_REG
                if (foot > 0.0f) {
                    float u = score[PIX(s, y, x, H, W)] / foot;
                    w *= exp(-0.5f * u * u);
                }
#endif
                if (!finite_f(w)) w = 0.0f;
            }
        }
        weights[PIX(s, y, x, H, W)] = w;
        s1w += w;
        s2w += w * w;
    }
    conf[PIX(0, y, x, H, W)] = s2w > 0.0f ? s1w * s1w / s2w : 0.0f;

    /* spatial noise variance of the centre frame, per channel: half the smaller of the mean
     * squared horizontal and vertical neighbour differences over the box (pairs counted at
     * their left / upper pixel, both usable as gathered) */
    for (int c = 0; c < NC; ++c) {
        float sh = 0.0f, nh = 0.0f, sv = 0.0f, nv = 0.0f;
        for (int yy = y0; yy <= y1; ++yy)
            for (int xx = x0; xx <= x1; ++xx) {
                const int bi = (yy - y0) * SW_K + (xx - x0);
                if (!ub[bi]) continue;
                float v0 = samples[RING(r, c, yy, xx, NC, H, W)];
                if (xx + 1 < W && ub[bi + 1]) {
                    float d = samples[RING(r, c, yy, xx + 1, NC, H, W)] - v0;
                    sh += d * d; nh += 1.0f;
                }
                if (yy + 1 < H && ub[bi + SW_K]) {
                    float d = samples[RING(r, c, yy + 1, xx, NC, H, W)] - v0;
                    sv += d * d; nv += 1.0f;
                }
            }
        float eh = nh > 0.0f ? sh / nh : INFINITY, ev = nv > 0.0f ? sv / nv : INFINITY;
        float nvar = 0.5f * fmin(eh, ev);
        noise_var[PIX(c, y, x, H, W)] = finite_f(nvar) ? nvar : 0.0f;
    }
}

/* ---- The vectorised variant: the same rules, VW x-adjacent pixels per work-item as floatVW
 * lanes (x = VW * get_global_id(0) .. + VW - 1), because PoCL leaves the box loops of the scalar
 * kernel above scalar (docs/benchmarks.md, "Stage speed against peak"), as it did stage 4's.
 * Per lane the operations and their order are the scalar kernel's: box taps in (dy, dx) order,
 * each lane's box clipped to the image by a mask instead of by loop bounds, branches become
 * select(). Lanes past W (the last work-item of a row) read 0 and are not stored.
 * NDRange (ceil(W / VW), H). */
#ifndef VW
#define VW 16
#endif
#include "lanes.h"

inline floatN sw_step_v(floatN q2) { return exp(-0.5f * q2 * q2); }

/* sw_exp2_above on lanes: e with a = f 2^e, 0.5 <= f < 1; 0 where a is 0 or not finite. */
inline intN sw_exp2_above_v(floatN a)
{
    const intN ok = (a > 0.0f) & lanes_finite(a);
    /* ilogb + 1 = frexp's exponent (exact), on 1 where the lane is 0 or not finite */
    return select((intN)(0), ilogb(select((floatN)(1.0f), a, ok)) + 1, ok);
}

/* Neighbour pairs over each lane's box (as sw_noise_y: pairs counted at their left / upper pixel,
 * both pixels usable by the masks m; v, m point at row 0 of their planes). want_max: the largest
 * |difference|; else half the smaller of the mean squared horizontal and vertical differences,
 * each divided by sn first (0 where the box has no pair or the result is not finite). */
inline floatN sw_pairs_v(__global const float *v, __global const uchar *m, int y, int x, int H,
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
inline floatN sw_diff_v(__global const float *luma, __global const uchar *luma_ok, int s, int r,
                        int yy, int xx, int H, int W, intN *m)
{
    *m = lanes_mask_or_zero(luma_ok + PIX(r, yy, 0, H, W), xx, W) &
         lanes_mask_or_zero(luma_ok + PIX(s, yy, 0, H, W), xx, W);
    return lanes_or_zero(luma + PIX(s, yy, 0, H, W), xx, W) - lanes_or_zero(luma + PIX(r, yy, 0, H, W), xx, W);
}

__kernel void sample_weights_vec(__global const float *samples, __global const uchar *valid,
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
        for (int c = 0; c < NC; ++c)
            fill[c] += select((floatN)(0.0f), lanes_or_zero(SW_CROW(s, c, y), x, W), u);
        nrep -= u;                                        /* u is -1 where usable */
    }
    const floatN nf = convert_floatN(nrep);
    floatN yc = (floatN)(0.0f);
    for (int c = 0; c < NC; ++c) {
        const floatN rep = select((floatN)(0.0f), fill[c] / nf, nrep > 0);
        cen[c] = select(rep, lanes_or_zero(SW_CROW(r, c, y), x, W), ok_r);
        yc += cen[c];
    }
    yc /= (float)NC;
    const intN centre_ok = ok_r | (nrep > 0);

    /* robust centre: the median network on lanes */
    floatN srt[NS];
    intN nu = (intN)(0);
    for (int s = 0; s < NS; ++s) {
        const intN u = s == r ? centre_ok : lanes_mask_or_zero(SW_UROW(s, y), x, W);
        const floatN t = s == r ? yc : lanes_or_zero(SW_ROW(s, y), x, W);
        srt[s] = select((floatN)(INFINITY), t, u);
        nu -= u;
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
    const floatN foot = vloadN(0, footv);
#endif

    /* noise level of the centre's luminance (sw_noise_y on lanes): the scale, then the sums */
    const intN nexp = sw_exp2_above_v(sw_pairs_v(SW_ROW(r, 0), SW_UROW(r, 0), y, x, H, W,
                                                 (floatN)(1.0f), 1));
    const floatN sn = ldexp((floatN)(1.0f), nexp);
    const floatN nvy = sw_pairs_v(SW_ROW(r, 0), SW_UROW(r, 0), y, x, H, W, sn, 0);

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
                    const floatN d = sw_diff_v(luma, luma_ok, s, r, yy, xx, H, W, &m2);
                    n += select((floatN)(0.0f), (floatN)(1.0f), m2);
                    sd += select((floatN)(0.0f), d, m2);
                    dmax = select(dmax, fmax(dmax, fabs(d)), m2);
                }
            }
            const intN sexp = sw_exp2_above_v(dmax);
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
                    const floatN d = sw_diff_v(luma, luma_ok, s, r, yy, xx, H, W, &m2);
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
            const floatN q = select(select((floatN)(INFINITY), (floatN)(0.0f), var == 0.0f),
                                      ldexp(var / (2.0f * nvy), 2 * (sexp - nexp)), nvy > 0.0f);
            w = sw_step_v(z2 / k2) * sw_step_v(cq) * sw_step_v(q / kappa);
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

    /* spatial noise variance of the centre frame, per channel (as the scalar kernel; / 1 is exact) */
    floatN nvar_c[NC];
    for (int c = 0; c < NC; ++c)
        nvar_c[c] = sw_pairs_v(SW_CROW(r, c, 0), SW_UROW(r, 0), y, x, H, W, (floatN)(1.0f), 0);

    for (int c = 0; c < NC; ++c) {
        lanes_store(centre + PIX(c, y, 0, H, W), x, W, cen[c]);
        lanes_store(noise_var + PIX(c, y, 0, H, W), x, W, nvar_c[c]);
    }
    lanes_store(conf + PIX(0, y, 0, H, W), x, W, cf);
#undef SW_ROW
#undef SW_UROW
#undef SW_CROW
}
