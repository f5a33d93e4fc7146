#include "common.h"
/* Stage 2b: which temporal samples belong. Float64 reference and the statement of every rule:
 * host/reference/acceptance.py (this file follows its rules; the box sums are taken row by row).
 *
 * Inputs: samples (S,C,H,W) and valid (S,H,W) from the gather (window order), score (S,H,W)
 * (identifier distance of each sample) and ident (the ring, centre slot s0) for the footprint.
 * Outputs: weights (S,H,W), centre (C,H,W) the repaired centre, noise_var (C,H,W),
 * conf (H,W) the effective number of samples.
 * Defines: NS (slots), NC (channels), BOX (box radius), HAS_REG (score/ident given), HAS_SEEN
 * (seen: the ring of seen-through shares (H,W) per slot, centre slot s0; --seen-through), VW (lanes
 * per work-item, kernels/lanes.h: 1 builds the one body below as a scalar kernel), NCW (the
 * weighting channels, default NC: with light AOVs, --light-aov, the first NCW channels are the
 * main pass's and only they decide usability, luminance and the noise variance; the centre of
 * every channel is repaired; noise_var is written for the first NCW channels only),
 * LUMA_SCALE (1 on devices that flush denormals: acceptance_luma_scale, below).
 * Four kernels, launched in order: acceptance_luma (NDRange (ceil(W / VW), H, NS)) writes each
 * sample's luminance and usability once; acceptance_prep (NDRange (ceil(W / VW), H)) writes per pixel
 * the terms the box loops sum (the prep planes, below); acceptance_rows (the same NDRange) their
 * sums and maxima along each pixel's box row (the row planes, below); acceptance (NDRange
 * (ceil(W / VW), H)) adds the 2 BOX + 1 row sums of each pixel's box. A tap of a box loop reads
 * one or two floats computed once per pixel instead of the masks and values of both pixels of a
 * difference, and every box sum is separable: a row's sum serves the 2 BOX + 1 boxes above and
 * below it (49 taps a sum became 7 + 7). Sums of squares carry their row's power of two, put
 * over the box's by exact powers of two (the row planes, below), and a sample's squared
 * deviations from its box mean are its sum of squares less n mean^2. The statistics are the
 * reference's, rounded in another order: tests/test_acceptance.py bounds the difference.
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
#ifndef HAS_SEEN
#define HAS_SEEN 0
#endif
#ifndef VW
#define VW 16
#endif
#ifndef NCW
#define NCW NC
#endif
#ifndef LUMA_SCALE
#define LUMA_SCALE 0
#endif
#include "lanes.h"

/* Pre-pass, VW pixels a work-item: luma[s, y, x] = Y of the sample (the mean of its weighting
 * channels, summed in channel order), luma_ok = whether it is usable (mask 1 and every
 * weighting channel finite; luma 0 if not). */
#if LUMA_SCALE
/* The largest |Y| of the usable lanes, as float bits (a non-negative float's bits order as
 * its value), into *luma_max, capped at 2^-62 (all acceptance_luma_scale asks): a plain read
 * first, so that once the window's largest is in, no work-item contends for the atomic. */
inline void sw_note_largest(floatN yv, intN u, volatile __global int *luma_max)
{
    const intN b = select((intN)(0), min(as_intN(fabs(yv)), (intN)(as_int(0x1p-62f))), u);
#if VW == 1
    const int m = b;
#else
    int a[VW];
    vstoreN(b, 0, a);
    int m = 0;
    for (int i = 0; i < VW; ++i) m = max(m, a[i]);
#endif
    if (m > *luma_max) atomic_max(luma_max, m);
}
#endif

__kernel void acceptance_luma(__global const float *samples, __global const uchar *valid,
                          __global float *luma, __global uchar *luma_ok,
                          __global int *luma_max, const int H, const int W)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1), s = get_global_id(2);
    if (x >= W || y >= H || s >= NS) return;
    intN u = lanes_mask_or_zero(valid + PIX(s, y, 0, H, W), x, W);
    floatN acc = (floatN)(0.0f);
    for (int c = 0; c < NCW; ++c) {
        const floatN a = lanes_or_zero(samples + RING(s, c, y, 0, NC, H, W), x, W);
        u &= lanes_finite(a);
        acc += a;
    }
    const floatN yv = select((floatN)(0.0f), acc / (float)NCW, u);
    lanes_store(luma + PIX(s, y, 0, H, W), x, W, yv);
    lanes_store_mask(luma_ok + PIX(s, y, 0, H, W), x, W, u);
#if LUMA_SCALE
    sw_note_largest(yv, u, luma_max);
#endif
}

/* LUMA_SCALE 1 (devices that flush denormals): a window whose largest |Y| is below 2^-62 has
 * its luminance multiplied by 2^64 (exact), so that its differences are not denormals flushed
 * to 0; every weight is a ratio of them (scale-free, as test_weights_scale_free_under_powers_
 * of_two checks). Launched after acceptance_luma, only with LUMA_SCALE 1. */
__kernel void acceptance_luma_scale(__global float *luma, __global const int *luma_max,
                                    const int H, const int W)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1), s = get_global_id(2);
    if (x >= W || y >= H || s >= NS || as_float(luma_max[0]) >= 0x1p-62f) return;
    __global float *row = luma + PIX(s, y, 0, H, W);
    lanes_store(row, x, W, lanes_or_zero(row, x, W) * 0x1p64f);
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

/* x / 2^e for every float x as ((x * *a) * *b), a and b powers of two: the same bits as the
 * division (an IEEE division by a power of two and a multiplication by its reciprocal round the
 * same real number once), at the cost of two multiplications instead of a division per tap.
 * The reciprocal 2^-e is a float for e >= -127 (a = 1); for e < -127 (e >= -148 here: the
 * exponent of a float's power of two just above it) x is first scaled up by a = 2^(-e - 127),
 * which is exact (|x| < 2^(e + 1) stays below FLT_MIN), then by b = 2^127, rounding once. */
inline void sw_inv_pow2(intN e, floatN *a, floatN *b)
{
    const intN k = -e;
    /* e = 127, 128 (|x| from 2^126 to FLT_MAX): 2^-127, 2^-128 are denormals, 0 on a device that
     * flushes, so a = 2^(k + 126) (x a stays normal, exact) and b = 2^-126 */
    *a = ldexp((floatN)(1.0f), max(k - 127, (intN)(0)) + min(k + 126, (intN)(0)));
    *b = ldexp((floatN)(1.0f), clamp(k, (intN)(-126), (intN)(127)));
}

/* Half the smaller of the mean squared horizontal and vertical neighbour differences, from their
 * sums and counts (0 where the box has no pair or the result is not finite). */
inline floatN sw_half_min(floatN sh, floatN nh, floatN sv, floatN nv)
{
    const floatN eh = select((floatN)(INFINITY), sh / nh, nh > 0.0f);
    const floatN ev = select((floatN)(INFINITY), sv / nv, nv > 0.0f);
    const floatN r = 0.5f * fmin(eh, ev);
    return select((floatN)(0.0f), r, lanes_finite(r));
}

/* The prep and row planes' element (p, yy, 0): planes PS floats apart (PS >= H W, the host's
 * quieten.stages.acceptance.scratch_stride), so that a pixel's planes do not share one L2 set
 * where H W is near a multiple of 64 KiB (512 x 512). */
#define SPIX(p, yy, PS, W) ((size_t)(p) * (size_t)(PS) + (size_t)(yy) * (size_t)(W))

/* ---- the prep planes, (NPREP, PS) float32 (rows W floats apart). Their order and counts are
 * the host's (quieten.stages.acceptance.PREP_PLANES), which passes each name's first plane
 * as the build define P_<name>; plane P_DZ + j is DZ's for non-centre sample j:
 * for each slot s != r, j = s - (s > r):
 *   DZ  d = Y_s - Y_r where both are usable, else 0
 *   MF  1 where both are usable, else 0
 * for the centre's neighbour pairs (counted at their left / upper pixel, both pixels usable):
 *   UH, UV   1 where the horizontal / vertical pair is usable, else 0
 *   MAX      the larger of its usable |Y differences| (0 if neither)
 *   DH, DV   the Y difference of the usable pair, else 0
 * for each weighting channel c:
 *   HZ, VZ   the squared difference of channel c of the usable pair, else 0 */
#if !defined(P_DZ) || !defined(P_VZ) || !defined(NPREP)
#error "the prep planes' indices (P_<name>, NPREP) are build defines: quieten.stages.acceptance"
#endif
typedef char nprep_ends_with_the_vz_planes[(NPREP == P_VZ + NCW) ? 1 : -1];

__kernel void acceptance_prep(__global const float *samples, __global const float *luma,
                              __global const uchar *luma_ok, __global float *prep, const int H,
                              const int W, const int PS)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    const int r = (NS - 1) / 2;
#define SW_PLANE(p, yy) (prep + SPIX(p, yy, PS, W))
    const intN ur = lanes_mask_or_zero(luma_ok + PIX(r, y, 0, H, W), x, W);
    const floatN yr = lanes_or_zero(luma + PIX(r, y, 0, H, W), x, W);
    for (int s = 0; s < NS; ++s) {
        if (s == r) continue;
        const int j = s - (s > r);
        const intN m2 = ur & lanes_mask_or_zero(luma_ok + PIX(s, y, 0, H, W), x, W);
        const floatN d = lanes_or_zero(luma + PIX(s, y, 0, H, W), x, W) - yr;
        lanes_store(SW_PLANE(P_DZ + j, y), x, W, select((floatN)(0.0f), d, m2));
        lanes_store(SW_PLANE(P_MF + j, y), x, W, select((floatN)(0.0f), (floatN)(1.0f), m2));
    }
    const intN uh = ur & lanes_mask_or_zero(luma_ok + PIX(r, y, 0, H, W), x + 1, W);
    const floatN dh = lanes_or_zero(luma + PIX(r, y, 0, H, W), x + 1, W) - yr;
    intN uv = (intN)(0);
    floatN dv = (floatN)(0.0f);
    if (y + 1 < H) {
        uv = ur & lanes_mask_or_zero(luma_ok + PIX(r, y + 1, 0, H, W), x, W);
        dv = lanes_or_zero(luma + PIX(r, y + 1, 0, H, W), x, W) - yr;
    }
    lanes_store(SW_PLANE(P_UH, y), x, W, select((floatN)(0.0f), (floatN)(1.0f), uh));
    lanes_store(SW_PLANE(P_UV, y), x, W, select((floatN)(0.0f), (floatN)(1.0f), uv));
    lanes_store(SW_PLANE(P_MAX, y), x, W, fmax(select((floatN)(0.0f), fabs(dh), uh),
                                               select((floatN)(0.0f), fabs(dv), uv)));
    lanes_store(SW_PLANE(P_DH, y), x, W, select((floatN)(0.0f), dh, uh));
    lanes_store(SW_PLANE(P_DV, y), x, W, select((floatN)(0.0f), dv, uv));
    /* the noise loop's per-pixel terms: channel c's squared neighbour differences */
    for (int c = 0; c < NCW; ++c) {
        __global const float *row = samples + RING(r, c, y, 0, NC, H, W);
        const floatN v0 = lanes_or_zero(row, x, W);
        const floatN eh = lanes_or_zero(row, x + 1, W) - v0;
        floatN ev = (floatN)(0.0f);
        if (y + 1 < H) ev = lanes_or_zero(row + W, x, W) - v0;
        lanes_store(SW_PLANE(P_HZ + c, y), x, W, select((floatN)(0.0f), eh * eh, uh));
        lanes_store(SW_PLANE(P_VZ + c, y), x, W, select((floatN)(0.0f), ev * ev, uv));
    }
#undef SW_PLANE
}

/* ---- the row planes, (NROW, PS) float32 as the prep planes (order, counts and the R_<name>
 * defines: the host's ROW_PLANES, as the prep planes): per pixel, over its box row
 * x - BOX .. x + BOX (taps in dx order, taps off the image 0), for each non-centre sample j:
 *   N, S     the sums of its MF and of its DZ prep planes
 *   E        the row's exponent: the power of two just above its largest |DZ| (sw_exp2_above)
 *            as a float, -inf where that is 0, +inf where not finite
 *   Q        the sum of the squares of DZ / 2^E (each in [0, 1))
 * single:
 *   UH, UV   the sums of the UH and of the UV prep planes
 *   EY       the exponent of the row's largest MAX (as E)
 *   QH, QV   the sums of the squares of DH and of DV over 2^EY
 * for each weighting channel c:
 *   HZ, VZ   the sums of its HZ and of its VZ prep planes
 * A box's sum of squares over its largest scale 2^e is then the sum over its rows of Q times
 * 2^(2 (E - e)), powers of two (exact), so the box loops take 2 BOX + 1 row taps. */
#if !defined(R_N) || !defined(R_VZ) || !defined(NROW)
#error "the row planes' indices (R_<name>, NROW) are build defines: quieten.stages.acceptance"
#endif
typedef char nrow_ends_with_the_vz_planes[(NROW == R_VZ + NCW) ? 1 : -1];

/* The exponent of a row or box maximum m >= 0 as a float: -inf for 0, +inf if not finite. */
inline floatN sw_exponent(floatN m)
{
    const floatN e = convert_floatN(sw_exp2_above(m));
    return select(select((floatN)(INFINITY), e, lanes_finite(m)), (floatN)(-INFINITY), m == 0.0f);
}

/* 2^k for k = 2 (e - emax) <= 0 (floats, emax finite): 0 where k < -126 (a row 2^63 below the
 * box's largest contributes below float resolution) or e = -inf (a row of zeros). */
inline floatN sw_pow2_between(floatN e, floatN emax)
{
    const floatN k = 2.0f * (e - emax);
    const intN ok = k >= -126.0f;
    const intN ki = convert_intN(select((floatN)(0.0f), k, ok));
    return select((floatN)(0.0f), as_floatN((ki + 127) << 23), ok);
}

#define SW_ROW_SUM(LOAD, p, out)                                                               \
    {                                                                                          \
        floatN acc = (floatN)(0.0f);                                                           \
        for (int dx = -BOX; dx <= BOX; ++dx) acc += LOAD(prep + SPIX(p, y, PS, W), x + dx);    \
        lanes_store(rows + SPIX(out, y, PS, W), x, W, acc);                                    \
    }
/* the exponent of plane pm's row maximum (of F(value)) into eout, and the sums of the squares of
 * the planes pa (and pb) over 2^exponent into qa (and qb) */
#define SW_ROW_SQUARES(LOAD, pm, F, eout, pa, qa, pb, qb, TWO)                                 \
    {                                                                                          \
        floatN m = (floatN)(0.0f);                                                             \
        for (int dx = -BOX; dx <= BOX; ++dx)                                                   \
            m = fmax(m, F(LOAD(prep + SPIX(pm, y, PS, W), x + dx)));                           \
        floatN sa, sb, qsa = (floatN)(0.0f), qsb = (floatN)(0.0f);                             \
        sw_inv_pow2(sw_exp2_above(m), &sa, &sb);                                               \
        for (int dx = -BOX; dx <= BOX; ++dx) {                                                 \
            const floatN ea = (LOAD(prep + SPIX(pa, y, PS, W), x + dx) * sa) * sb;             \
            qsa += ea * ea;                                                                    \
            if (TWO) {                                                                         \
                const floatN eb = (LOAD(prep + SPIX(pb, y, PS, W), x + dx) * sa) * sb;         \
                qsb += eb * eb;                                                                \
            }                                                                                  \
        }                                                                                      \
        lanes_store(rows + SPIX(eout, y, PS, W), x, W, sw_exponent(m));                        \
        lanes_store(rows + SPIX(qa, y, PS, W), x, W, qsa);                                     \
        if (TWO) lanes_store(rows + SPIX(qb, y, PS, W), x, W, qsb);                            \
    }
#define SW_SAME(v) (v)
#define SW_ROWS(LOAD)                                                                          \
    for (int j = 0; j < NS - 1; ++j) {                                                         \
        SW_ROW_SUM(LOAD, P_MF + j, R_N + j)                                                    \
        SW_ROW_SUM(LOAD, P_DZ + j, R_S + j)                                                    \
        SW_ROW_SQUARES(LOAD, P_DZ + j, fabs, R_E + j, P_DZ + j, R_Q + j, P_DZ + j, R_Q + j, 0) \
    }                                                                                          \
    SW_ROW_SUM(LOAD, P_UH, R_UH)                                                               \
    SW_ROW_SUM(LOAD, P_UV, R_UV)                                                               \
    SW_ROW_SQUARES(LOAD, P_MAX, SW_SAME, R_EY, P_DH, R_QH, P_DV, R_QV, 1)                      \
    for (int c = 0; c < NCW; ++c) {                                                            \
        SW_ROW_SUM(LOAD, P_HZ + c, R_HZ + c)                                                   \
        SW_ROW_SUM(LOAD, P_VZ + c, R_VZ + c)                                                   \
    }
#define SW_LOAD_INSIDE(p, xx) lanes_load(p, xx)
#define SW_LOAD_OR_ZERO(p, xx) lanes_or_zero(p, xx, W)

__kernel void acceptance_rows(__global const float *prep, __global float *rows, const int H,
                              const int W, const int PS)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    if (x - BOX >= 0 && x + VW - 1 + BOX < W) {   /* plain loads: the box row lies on the row */
        SW_ROWS(SW_LOAD_INSIDE)
    } else {
        SW_ROWS(SW_LOAD_OR_ZERO)
    }
}

/* ---- acceptance's body, in steps. inside: every lane's box lies on the row (plain loads), a
 * constant at each of the kernel's two calls, so that each copy's box loops are compiled for their
 * case (one test per work-item, not one per load); every step is inlined into its copy. */
#define SW_INLINE static inline __attribute__((always_inline))

/* A row's VW floats (masks) at xx: plain loads inside, else 0 off the row. */
SW_INLINE floatN sw_load(__global const float *p, int xx, int W, int inside)
{
    return inside ? lanes_load(p, xx) : lanes_or_zero(p, xx, W);
}
SW_INLINE intN sw_mask(__global const uchar *p, int xx, int W, int inside)
{
    return inside ? lanes_mask_load(p, xx) : lanes_mask_or_zero(p, xx, W);
}

/* Channels c0 .. c1 - 1 of the usable non-centre samples summed into fill[c] (slot order);
 * returns how many are usable. */
SW_INLINE intN sw_add_samples(__global const float *samples, __global const uchar *luma_ok,
                              int H, int W, int x, int y, int inside, int c0, int c1, floatN *fill)
{
    const int r = (NS - 1) / 2;
    intN n = (intN)(0);
    for (int s = 0; s < NS; ++s) {
        if (s == r) continue;
        const intN u = sw_mask(luma_ok + PIX(s, y, 0, H, W), x, W, inside);
        for (int c = c0; c < c1; ++c)
            fill[c] += select((floatN)(0.0f),
                              sw_load(samples + RING(s, c, y, 0, NC, H, W), x, W, inside), u);
        n += lanes_one(u);
    }
    return n;
}

/* The repair of channel c, the mean of the usable non-centre samples (fill[c] / nf), where its
 * sum overflowed (issue 28): again on v 2^-6 (NS <= 64 slots), exact, and back, saturating at
 * FLT_MAX; an Inf or NaN among the samples (light AOVs) stays what the plain mean gives. */
SW_INLINE floatN sw_repair_overflow(__global const float *samples, __global const uchar *luma_ok,
                                    int H, int W, int x, int y, int inside, int c, floatN rep,
                                    intN over, floatN nf)
{
    const int r = (NS - 1) / 2;
    floatN fs = (floatN)(0.0f);
    for (int s = 0; s < NS; ++s) {
        if (s == r) continue;
        const intN u = sw_mask(luma_ok + PIX(s, y, 0, H, W), x, W, inside);
        fs += select((floatN)(0.0f),
                     sw_load(samples + RING(s, c, y, 0, NC, H, W), x, W, inside) * 0x1p-6f, u);
    }
    return select(rep, clamp((fs / nf) * 0x1p6f, -FLT_MAX, FLT_MAX), over & lanes_finite(fs));
}

/* The centre, repaired where unusable, into cen[NC]; returns its luminance (the mean of the
 * weighting channels) and sets *centre_ok (usable or repaired). */
SW_INLINE floatN sw_centre(__global const float *samples, __global const uchar *luma_ok, int H,
                           int W, int x, int y, int inside, floatN *cen, intN *centre_ok)
{
    const int r = (NS - 1) / 2;
    const intN ok_r = sw_mask(luma_ok + PIX(r, y, 0, H, W), x, W, inside);
    floatN fill[NC];
    for (int c = 0; c < NC; ++c) fill[c] = (floatN)(0.0f);
    const intN nrep = sw_add_samples(samples, luma_ok, H, W, x, y, inside, 0, NCW, fill);
#if NCW < NC
    /* light AOV channels: the same mean of the same samples, summed only where a lane needs
     * it (their centre is repaired where the weighting channels' is) */
    if (lanes_any(ok_r == 0)) sw_add_samples(samples, luma_ok, H, W, x, y, inside, NCW, NC, fill);
#endif
    const floatN nf = convert_floatN(nrep);
    floatN yc = (floatN)(0.0f);
    for (int c = 0; c < NC; ++c) {
        floatN rep = select((floatN)(0.0f), fill[c] / nf, nrep > 0);
        const intN over = (ok_r == 0) & !lanes_finite(rep);
        if (lanes_any(over))   /* rare */
            rep = sw_repair_overflow(samples, luma_ok, H, W, x, y, inside, c, rep, over, nf);
        cen[c] = select(rep, sw_load(samples + RING(r, c, y, 0, NC, H, W), x, W, inside), ok_r);
        if (c < NCW) yc += cen[c];
    }
    *centre_ok = ok_r | (nrep > 0);
    return yc / (float)NCW;
}

/* The robust centre: the median of the usable luminances (the centre's yc where centre_ok), by
 * the median network on lanes; 0 where none is usable. */
SW_INLINE floatN sw_median(__global const float *luma, __global const uchar *luma_ok, int H,
                           int W, int x, int y, int inside, floatN yc, intN centre_ok)
{
    const int r = (NS - 1) / 2;
    floatN srt[NS];
    intN nu = (intN)(0);
    for (int s = 0; s < NS; ++s) {
        const intN u = s == r ? centre_ok : sw_mask(luma_ok + PIX(s, y, 0, H, W), x, W, inside);
        const floatN t = s == r ? yc : sw_load(luma + PIX(s, y, 0, H, W), x, W, inside);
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
    return select((floatN)(0.0f), 0.5f * (mlo + mhi), nu > 0);
}

/* Row plane p at (x, yy). */
SW_INLINE floatN sw_row_tap(__global const float *rows, int p, int yy, int PS, int W, int x,
                            int inside)
{
    return sw_load(rows + SPIX(p, yy, PS, W), x, W, inside);
}

/* The box sums of the squares of the centre's neighbour Y differences tap by tap, as the rule
 * states (scale 1): for lanes whose largest difference is not finite (rare). */
SW_INLINE void sw_pair_squares_by_tap(__global const float *prep, int H, int W, int PS, int x,
                                      int y, int inside, floatN *th, floatN *tv)
{
    *th = *tv = (floatN)(0.0f);
    for (int dy = -BOX; dy <= BOX; ++dy) {
        const int yy = y + dy;
        if (yy < 0 || yy >= H) continue;
        for (int dx = -BOX; dx <= BOX; ++dx) {
            const int xx = x + dx;
            const floatN eh = sw_load(prep + SPIX(P_DH, yy, PS, W), xx, W, inside);
            const floatN ev = sw_load(prep + SPIX(P_DV, yy, PS, W), xx, W, inside);
            *th += eh * eh;
            *tv += ev * ev;
        }
    }
}

/* The box sums of the centre's neighbour pairs (row sums in dy order): the pair counts *nh, *nv
 * and, per weighting channel, the squared differences shc[c], svc[c] (the spatial noise
 * variance of the centre frame); then the Y differences' squares divided by 2^*nexp, the power
 * of two just above their largest |difference|, from the rows' sums of squares over their own
 * powers of two. Returns the noise level of the centre's luminance (for the structure test),
 * scaled by 2^(-2 *nexp). */
SW_INLINE floatN sw_pair_sums(__global const float *prep, __global const float *rows, int H,
                              int W, int PS, int x, int y, int inside, floatN *nh, floatN *nv,
                              floatN *shc, floatN *svc, intN *nexp)
{
    floatN eymax = (floatN)(-INFINITY);
    *nh = *nv = (floatN)(0.0f);
#pragma unroll
    for (int c = 0; c < NCW; ++c) shc[c] = svc[c] = (floatN)(0.0f);
    for (int dy = -BOX; dy <= BOX; ++dy) {
        const int yy = y + dy;
        if (yy < 0 || yy >= H) continue;
        *nh += sw_row_tap(rows, R_UH, yy, PS, W, x, inside);
        *nv += sw_row_tap(rows, R_UV, yy, PS, W, x, inside);
        eymax = fmax(eymax, sw_row_tap(rows, R_EY, yy, PS, W, x, inside));
#pragma unroll
        for (int c = 0; c < NCW; ++c) {
            shc[c] += sw_row_tap(rows, R_HZ + c, yy, PS, W, x, inside);
            svc[c] += sw_row_tap(rows, R_VZ + c, yy, PS, W, x, inside);
        }
    }
    const intN ey_finite = eymax < INFINITY;
    *nexp = convert_intN(select((floatN)(0.0f), eymax, ey_finite & (eymax > -INFINITY)));
    floatN shy = (floatN)(0.0f), svy = (floatN)(0.0f);
    for (int dy = -BOX; dy <= BOX; ++dy) {
        const int yy = y + dy;
        if (yy < 0 || yy >= H) continue;
        const floatN f = sw_pow2_between(sw_row_tap(rows, R_EY, yy, PS, W, x, inside), eymax);
        shy += sw_row_tap(rows, R_QH, yy, PS, W, x, inside) * f;
        svy += sw_row_tap(rows, R_QV, yy, PS, W, x, inside) * f;
    }
    if (lanes_any(ey_finite == 0)) {
        floatN th, tv;
        sw_pair_squares_by_tap(prep, H, W, PS, x, y, inside, &th, &tv);
        shy = select(th, shy, ey_finite);
        svy = select(tv, svy, ey_finite);
    }
    return sw_half_min(shy, *nh, svy, *nv);
}

/* Count *n, sum *sd and largest row exponent *emax of d = Y_s - Y_r (non-centre sample j) over
 * each lane's box, from the row sums (d = 0 where not both usable: adds nothing). */
SW_INLINE void sw_box_of_sample(__global const float *rows, int H, int W, int PS, int x,
                                int y, int inside, int j, floatN *n, floatN *sd, floatN *emax)
{
    *n = *sd = (floatN)(0.0f);
    *emax = (floatN)(-INFINITY);
    for (int dy = -BOX; dy <= BOX; ++dy) {
        const int yy = y + dy;
        if (yy < 0 || yy >= H) continue;
        *n += sw_row_tap(rows, R_N + j, yy, PS, W, x, inside);
        *sd += sw_row_tap(rows, R_S + j, yy, PS, W, x, inside);
        *emax = fmax(*emax, sw_row_tap(rows, R_E + j, yy, PS, W, x, inside));
    }
}

/* The weight of non-centre slot s: its box's difference test (z2), the centre test (cq) and the
 * structure test (q) against the centre's luminance noise nvy (scaled by 2^(-2 nexp)), times the
 * registration weight where HAS_REG (foot: the footprint); 0 where not usable. */
SW_INLINE floatN sw_sample_weight(__global const float *luma, __global const uchar *luma_ok,
                                  __global const float *score, __global const float *rows,
                                  int H, int W, int PS, int x, int y, int inside, int s,
                                  floatN ym, floatN nvy, intN nexp, float kappa, floatN foot)
{
    const int r = (NS - 1) / 2, j = s - (s > r);
    const float k2 = kappa * kappa;
    const intN us = sw_mask(luma_ok + PIX(s, y, 0, H, W), x, W, inside);
    const floatN ys = sw_load(luma + PIX(s, y, 0, H, W), x, W, inside);
    floatN n, sd, emax;
    sw_box_of_sample(rows, H, W, PS, x, y, inside, j, &n, &sd, &emax);
    /* Scaled squares: d, its box mean m and e are divided by 2^sexp, the power of two just
     * above the box's largest |d|, before squaring, so that denormal-sized differences do not
     * underflow to var = 0 (z2 = INFINITY: every sample rejected) and huge ones do not
     * overflow. z2 and cq are ratios of squares, so the scale cancels, and powers of two
     * rescale exactly. The box's largest |d| is not finite (emax = +inf) only where a
     * luminance overflowed: its weight is 0. */
    const intN e_finite = emax < INFINITY;
    const intN sexp = convert_intN(select((floatN)(0.0f), emax, e_finite & (emax > -INFINITY)));
    floatN sa, sb;                           /* x / 2^sexp = (x * sa) * sb */
    sw_inv_pow2(sexp, &sa, &sb);
    const floatN mu = sd / n;
    const floatN m = (mu * sa) * sb;
    floatN q2 = (floatN)(0.0f);
    for (int dy = -BOX; dy <= BOX; ++dy) {
        const int yy = y + dy;
        if (yy < 0 || yy >= H) continue;
        q2 += sw_row_tap(rows, R_Q + j, yy, PS, W, x, inside) *
              sw_pow2_between(sw_row_tap(rows, R_E + j, yy, PS, W, x, inside), emax);
    }
    /* the squared deviations from the box mean: sum of d^2 less n m^2 (its cancellation costs
     * relative eps (n + n m^2 / var), small where a weight is not ~0) */
    const floatN dq = q2 - n * m * m;
    const floatN dev2 = select(dq, (floatN)(0.0f), dq < 0.0f);   /* NaN stays NaN */
    const floatN var = dev2 / (n - 1.0f);
    const floatN e = ((ys - ym) * sa) * sb;
    const intN vpos = var > 0.0f;
    const floatN z2 = select(select((floatN)(INFINITY), (floatN)(0.0f), m == 0.0f),
                             n * m * m / var, vpos);
    const floatN cq = select(select((floatN)(INFINITY), (floatN)(0.0f), e == 0.0f),
                             e * e / (k2 * var), vpos);
    /* structure: q = var_true / (2 nvY_true); var and nvy carry the scales 2^(-2 sexp) and
     * 2^(-2 nexp), put back exactly by ldexp (overflow: +inf) */
    const floatN q = select(select((floatN)(INFINITY), (floatN)(0.0f), var == 0.0f),
                            ldexp(var / (2.0f * nvy), 2 * (sexp - nexp)), nvy > 0.0f);
    floatN w = sw_step(z2 / k2) * sw_step(cq) * sw_step(q / kappa);
#if HAS_REG
    const floatN u = sw_load(score + PIX(s, y, 0, H, W), x, W, inside) / foot;
    w = select(w, w * exp(-0.5f * u * u), foot > 0.0f);
#endif
    return select((floatN)(0.0f), w, lanes_finite(w) & us & (n >= 2.0f) & e_finite);
}

SW_INLINE void acceptance_item(__global const float *samples, __global const float *score,
                               __global const float *ident, __global const float *seen,
                               __global float *weights,
                               __global float *centre, __global float *noise_var,
                               __global float *conf, __global const float *luma,
                               __global const uchar *luma_ok, __global const float *prep,
                               __global const float *rows, const int H, const int W,
                               const int PS, const int CI, const int s0, const float kappa,
                               const float luma_scale, const int x, const int y,
                               const int inside)
{
    const int r = (NS - 1) / 2;
    floatN cen[NC];
    intN centre_ok;
    const floatN yc = sw_centre(samples, luma_ok, H, W, x, y, inside, cen, &centre_ok);
    const floatN ym = sw_median(luma, luma_ok, H, W, x, y, inside, yc * luma_scale, centre_ok);
    floatN foot = (floatN)(0.0f);
#if HAS_REG
    foot = lanes_ident_footprint(ident + RING(s0, 0, 0, 0, CI, H, W), x, y, H, W, CI);
#endif
    floatN nh, nv, shc[NCW], svc[NCW];
    intN nexp;
    const floatN nvy = sw_pair_sums(prep, rows, H, W, PS, x, y, inside, &nh, &nv, shc, svc,
                                    &nexp);
    floatN keep = (floatN)(1.0f);
#if HAS_SEEN
    /* the vectors follow the glass's surface, not what is seen through it: a share t seen
     * through keeps 1 - t of each temporal sample's weight (the host clamps t to [0, 1]) */
    keep = (floatN)(1.0f) - sw_load(seen + PIX(s0, y, 0, H, W), x, W, inside);
#endif

    floatN s1w = (floatN)(0.0f), s2w = (floatN)(0.0f);
    for (int s = 0; s < NS; ++s) {
        const floatN w = s == r ? select((floatN)(0.0f), (floatN)(1.0f), centre_ok)
            : keep * sw_sample_weight(luma, luma_ok, score, rows, H, W, PS, x, y, inside, s, ym,
                                      nvy, nexp, kappa, foot);
        lanes_store(weights + PIX(s, y, 0, H, W), x, W, w);
        s1w += w;
        s2w += w * w;
    }
    const floatN cf = select((floatN)(0.0f), s1w * s1w / s2w, s2w > 0.0f);

    /* spatial noise variance of the centre frame, per channel: half the smaller of the mean
     * squared horizontal and vertical neighbour differences over the box (pairs counted at
     * their left / upper pixel, both usable as gathered), from the box sums above */
    for (int c = 0; c < NC; ++c) {
        lanes_store(centre + PIX(c, y, 0, H, W), x, W, cen[c]);
        if (c < NCW)
            lanes_store(noise_var + PIX(c, y, 0, H, W), x, W, sw_half_min(shc[c], nh, svc[c], nv));
    }
    lanes_store(conf + PIX(0, y, 0, H, W), x, W, cf);
}

__kernel void acceptance(__global const float *samples, __global const uchar *valid,
                         __global const float *score, __global const float *ident,
                         __global const float *seen, __global float *weights, __global float *centre,
                         __global float *noise_var, __global float *conf,
                         __global const float *luma, __global const uchar *luma_ok,
                         __global const float *prep, __global const float *rows,
                         const int H, const int W, const int PS, const int CI, const int s0,
                         const float kappa, __global const int *luma_max)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    /* the centre's luminance from its channels on the luma buffer's scale (LUMA_SCALE) */
    const float ls = LUMA_SCALE && as_float(luma_max[0]) < 0x1p-62f ? 0x1p64f : 1.0f;
    /* plain loads where the lanes' boxes stay on the row (all but a row's first and last
     * work-items), else 0 off the row */
    if (x - BOX >= 0 && x + VW - 1 + BOX < W)
        acceptance_item(samples, score, ident, seen, weights, centre, noise_var, conf, luma,
                        luma_ok, prep, rows, H, W, PS, CI, s0, kappa, ls, x, y, 1);
    else
        acceptance_item(samples, score, ident, seen, weights, centre, noise_var, conf, luma,
                        luma_ok, prep, rows, H, W, PS, CI, s0, kappa, ls, x, y, 0);
}

/* Light AOVs under --aov-accept joint (host/reference/acceptance.py joint_acceptance). First
 * acceptance_joint_luma writes AOV a's test channel: per slot the mean of the main pass's NCW
 * channels and AOV a's (channels NCW (a + 1) on), each term divided first so that values near
 * FLT_MAX cannot overflow the sum (NaN and Inf stay not finite). Its luminance is what the
 * tests read, so the same rules on this one channel give the weights of the 2 NCW channels.
 * NDRange (ceil(W / VW), H, NS). */
__kernel void acceptance_joint_luma(__global const float *samples, __global float *joint_in,
                                    const int aov, const int H, const int W)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1), s = get_global_id(2);
    if (x >= W || y >= H || s >= NS) return;
    const float n = (float)(2 * NCW);
    floatN acc = (floatN)(0.0f);
    for (int c = 0; c < NCW; ++c)
        acc += lanes_or_zero(samples + RING(s, c, y, 0, NC, H, W), x, W) / n;
    for (int c = 0; c < NCW; ++c)
        acc += lanes_or_zero(samples + RING(s, NCW * (aov + 1) + c, y, 0, NC, H, W), x, W) / n;
    lanes_store(joint_in + PIX(s, y, 0, H, W), x, W, acc);
}

/* Then, with aux the weights of the same rules on that channel (its own build, one channel),
 * a temporal sample is kept only as far as every test keeps it: weights[s] = min(weights[s],
 * aux[s]) for every s but the centre's, then conf again from the joint weights. NDRange
 * (ceil(W / VW), H). */
__kernel void acceptance_joint(__global float *weights, __global const float *aux,
                               __global float *conf, const int H, const int W)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    const int r = (NS - 1) / 2;
    floatN s1w = (floatN)(0.0f), s2w = (floatN)(0.0f);
    for (int s = 0; s < NS; ++s) {
        floatN w = lanes_or_zero(weights + PIX(s, y, 0, H, W), x, W);
        if (s != r) {
            w = fmin(w, lanes_or_zero(aux + PIX(s, y, 0, H, W), x, W));
            lanes_store(weights + PIX(s, y, 0, H, W), x, W, w);
        }
        s1w += w;
        s2w += w * w;
    }
    lanes_store(conf + PIX(0, y, 0, H, W), x, W,
                select((floatN)(0.0f), s1w * s1w / s2w, s2w > 0.0f));
}

/* Light match (--light-match gain; host/reference/acceptance.py light_match), after acceptance
 * on the main pass (its luma_ok: which samples are usable) and without light AOVs (NCW = NC).
 * First acceptance_level_rows, NDRange (W, H, NS), one pixel an item: for each non-centre slot
 * s (plane group j = s, or s - 1 past the centre) and channel c, the sums along the row
 * x - LB .. x + LB (in the image), where slot s and the centre are both usable, of the centre's
 * values (plane 2 NC j + c) and the sample's (plane 2 NC j + NC + c). */
__kernel void acceptance_level_rows(__global const float *samples, __global const uchar *luma_ok,
                                    __global float *lrows, const int H, const int W, const int LB)
{
    const int x = get_global_id(0), y = get_global_id(1), s = get_global_id(2);
    const int r = (NS - 1) / 2;
    if (x >= W || y >= H || s >= NS || s == r) return;
    const int j = s < r ? s : s - 1;
    for (int c = 0; c < NC; ++c) {
        float a = 0.0f, b = 0.0f;
        for (int xx = max(x - LB, 0); xx <= min(x + LB, W - 1); ++xx) {
            if (luma_ok[PIX(s, y, xx, H, W)] && luma_ok[PIX(r, y, xx, H, W)]) {
                a += samples[RING(r, c, y, xx, NC, H, W)];
                b += samples[RING(s, c, y, xx, NC, H, W)];
            }
        }
        lrows[PIX(2 * NC * j + c, y, x, H, W)] = a;
        lrows[PIX(2 * NC * j + NC + c, y, x, H, W)] = b;
    }
}

/* Then acceptance_level, NDRange (W, H, NS): the box sums A (the centre's) and B (the
 * sample's) as the column y - LB .. y + LB of the row sums, the gains g_c = A / B where A, B and
 * g are all in FLT_MIN .. FLT_MAX (a sum of denormals is no level, flushed or not), and the
 * matched window: slot s's sample times its gains where every channel has one (its mask
 * kept), else 0 and unusable; the centre slot as gathered. */
__kernel void acceptance_level(__global const float *samples, __global const uchar *valid,
                               __global const float *lrows, __global float *matched,
                               __global uchar *mvalid, const int H, const int W, const int LB)
{
    const int x = get_global_id(0), y = get_global_id(1), s = get_global_id(2);
    if (x >= W || y >= H || s >= NS) return;
    const int r = (NS - 1) / 2;
    if (s == r) {
        for (int c = 0; c < NC; ++c)
            matched[RING(r, c, y, x, NC, H, W)] = samples[RING(r, c, y, x, NC, H, W)];
        mvalid[PIX(r, y, x, H, W)] = valid[PIX(r, y, x, H, W)];
        return;
    }
    const int j = s < r ? s : s - 1;
    float g[NC];
    int has = 1;
    for (int c = 0; c < NC; ++c) {
        float a = 0.0f, b = 0.0f;
        for (int yy = max(y - LB, 0); yy <= min(y + LB, H - 1); ++yy) {
            a += lrows[PIX(2 * NC * j + c, yy, x, H, W)];
            b += lrows[PIX(2 * NC * j + NC + c, yy, x, H, W)];
        }
        g[c] = a / b;
        has = has && a >= FLT_MIN && a <= FLT_MAX && b >= FLT_MIN && b <= FLT_MAX
            && g[c] >= FLT_MIN && g[c] <= FLT_MAX;
    }
    for (int c = 0; c < NC; ++c)
        matched[RING(s, c, y, x, NC, H, W)] = has ? samples[RING(s, c, y, x, NC, H, W)] * g[c]
                                                  : 0.0f;
    mvalid[PIX(s, y, x, H, W)] = has ? valid[PIX(s, y, x, H, W)] : (uchar)0;
}

/* Last, after acceptance at MATCH_KAPPA on the matched window (mweights), acceptance_level_pick,
 * NDRange (W, H): a non-centre sample whose matched weight is larger than its own takes the
 * matched sample (every channel) and that weight; then conf again from the weights. */
__kernel void acceptance_level_pick(__global float *samples, __global float *weights,
                                    __global const float *matched,
                                    __global const float *mweights, __global float *conf,
                                    const int H, const int W)
{
    const int x = get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    const int r = (NS - 1) / 2;
    float s1w = 0.0f, s2w = 0.0f;
    for (int s = 0; s < NS; ++s) {
        float w = weights[PIX(s, y, x, H, W)];
        const float wm = mweights[PIX(s, y, x, H, W)];
        if (s != r && wm > w) {
            w = wm;
            weights[PIX(s, y, x, H, W)] = w;
            for (int c = 0; c < NC; ++c)
                samples[RING(s, c, y, x, NC, H, W)] = matched[RING(s, c, y, x, NC, H, W)];
        }
        s1w += w;
        s2w += w * w;
    }
    conf[PIX(0, y, x, H, W)] = s2w > 0.0f ? s1w * s1w / s2w : 0.0f;
}
