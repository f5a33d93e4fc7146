#include "common.h"
/* Stage 2: temporal gather with identifier rejection (docs/algorithm.md, stage 2).
 *
 * For each pixel p of the centre frame, chain the forward vectors to t+1..t+r and the backward
 * vectors to t-1..t-r, reading value and identifier at every landing point. A chain stops (this
 * and later samples invalid) at a missing frame (slots[] = -1), an invalid or non-finite vector,
 * a position outside the image (-0.5 <= x < W - 0.5) or a rejected identifier, except that with
 * hidden = h > 0 it may cross up to h frames in a row where its landing is rejected (the point is
 * hidden there) or its vector invalid, carrying the vector read at its last accepted landing.
 * Every choice is mirrored by host/reference/temporal_gather.py, whose docstring explains them.
 *
 * Inputs are rings of NR frames (planar, RING layout); slots[k + r] is the ring slot of time
 * offset k or -1. Outputs are in window order: samples (S,C,H,W), valid (S,H,W), score (S,H,W).
 * Defines: BILINEAR (0/1), IDENT_MODE (IDENT_NONE/DISTANCE/EXACT), VW (lanes per work-item,
 * kernels/lanes.h: a work-item takes VW x-adjacent pixels, NDRange (ceil(W / VW), H); 1 builds
 * the same body as a scalar kernel). Each lane follows its own chain: its reads are per-lane
 * gathers, its branches masks (a lane whose chain has stopped reads a pixel of its own row and
 * adds nothing). Channel-agnostic: C is an argument, every channel is gathered the same way.
 */
#ifndef BILINEAR
#define BILINEAR 0
#endif
#ifndef IDENT_MODE
#define IDENT_MODE IDENT_NONE
#endif
#define TG_TAPS (BILINEAR ? 4 : 1)
#ifndef VW
#define VW 16
#endif
#include "lanes.h"

/* Translation invariance: the traced position is never formed in absolute float coordinates.
 * A chain carries its offset (ox, oy) from the start pixel (x, y) (exact ints), starting at 0 and
 * summing the vectors, so its rounding depends on the vectors alone: a frame processed in bands
 * (another row origin) or cropped gives the whole frame's bits ((float)y + vy rounds differently
 * at y = 14 than at y = 7). Taps are x + floor(ox) with weight ox - floor(ox); the inside test
 * -0.5 <= x + ox < W - 0.5 is done on the offset against exact integer bounds. */
inline intN tg_inside(intN x, int y, floatN ox, floatN oy, int H, int W)
{
    /* written so that NaN is outside */
    return (ox >= -0.5f - convert_floatN(x)) & (ox < convert_floatN(W - x) - 0.5f) &
           (oy >= -0.5f - (float)y) & (oy < (float)(H - y) - 0.5f);
}

/* p[i] on every lane (i in range on every lane: lanes whose chain has stopped read a pixel of
 * their own row). Where the lanes' pixels are adjacent (i = i0, i0 + 1, ...: the common case of
 * smooth motion) one vector load reads the same values. */
#if VW == 1
inline int tg_adjacent(int i) { return 1; }
inline float tg_gather_at(__global const float *p, int i, int adjacent) { return p[i]; }
inline float tg_gather(__global const float *p, int i) { return p[i]; }
inline int tg_gather_mask(__global const uchar *p, int i) { return p[i] != 0; }
#else
/* Whether the lanes' pixels are adjacent (decided once per tap, for every channel). */
inline int tg_adjacent(intN i) { return lanes_all(i == i.s0 + lanes_iota()); }
/* tg_gather with the adjacency already known. */
inline floatN tg_gather_at(__global const float *p, intN i, int adjacent)
{
    if (adjacent) return vloadN(0, p + i.s0);
    int ii[VW];
    float v[VW];
    vstoreN(i, 0, ii);
    for (int l = 0; l < VW; ++l) v[l] = p[ii[l]];
    return vloadN(0, v);
}
inline floatN tg_gather(__global const float *p, intN i)
{
    return tg_gather_at(p, i, tg_adjacent(i));
}
inline intN tg_gather_mask(__global const uchar *p, intN i)
{
    const int i0 = i.s0;
    if (tg_adjacent(i)) return convert_intN(vloadN(0, p + i0)) != 0;
    int ii[VW], v[VW];
    vstoreN(i, 0, ii);
    for (int l = 0; l < VW; ++l) v[l] = p[ii[l]] ? -1 : 0;
    return vloadN(0, v);
}
#endif

/* clamp_index (common.h) on lanes. Bounds as vectors: Oclgrind 21.10's clamp(intN, int, int)
 * returned 0 on lanes other than the first (seen as reads outside the buffers). */
inline intN tg_clamp(intN v, int n) { return min(max(v, (intN)(0)), (intN)(n - 1)); }

/* Reads at pixel (x, y) + offset (ox, oy), which must be inside the image (lanes that are not
 * pass offset 0): per tap the pixel's index in its plane, ty * W + tx, and its weight;
 * w = 0 = unused. */
inline void tg_taps(intN x, int y, floatN ox, floatN oy, int H, int W, intN *ti, floatN *tw)
{
#if BILINEAR
    const floatN fx = floor(ox), fy = floor(oy);
    const floatN ax = ox - fx, ay = oy - fy;
    const intN ix = x + convert_intN(fx), iy = y + convert_intN(fy);
    const intN x0 = tg_clamp(ix, W), x1 = tg_clamp(ix + 1, W);
    const intN y0 = tg_clamp(iy, H), y1 = tg_clamp(iy + 1, H);
    ti[0] = y0 * W + x0; tw[0] = (1.0f - ax) * (1.0f - ay);
    ti[1] = y1 * W + x0; tw[1] = (1.0f - ax) * ay;
    ti[2] = y0 * W + x1; tw[2] = ax * (1.0f - ay);
    ti[3] = y1 * W + x1; tw[3] = ax * ay;
#else
    const intN tx = tg_clamp(x + convert_intN(floor(ox + 0.5f)), W);
    const intN ty = tg_clamp(y + convert_intN(floor(oy + 0.5f)), H);
    ti[0] = ty * W + tx;
    tw[0] = (floatN)(1.0f);
#endif
}

/* ---- the kernel's steps, each inlined into it. */
#define TG_INLINE static inline __attribute__((always_inline))

/* Slot R of the outputs: the centre frame's pixels, valid, score 0. */
TG_INLINE void tg_write_centre(__global const float *values, __global float *samples,
                               __global uchar *valid, __global float *score, int H, int W,
                               int C, int R, int s0, int write_score, int x, int y)
{
    for (int c = 0; c < C; ++c)
        lanes_store(samples + RING(R, c, y, 0, C, H, W), x, W,
                    lanes_or_zero(values + RING(s0, c, y, 0, C, H, W), x, W));
    lanes_store_mask(valid + PIX(R, y, 0, H, W), x, W, (intN)(LANES_TRUE));
    if (write_score) lanes_store(score + PIX(R, y, 0, H, W), x, W, (floatN)(0.0f));
}

/* One link of a chain: the vector of ring slot sf (mask vmask where has_mask) read at the chain's
 * position on the lanes whose landing there was accepted (ok), or else the carried vector
 * (*cvx, *cvy: the one read at the last accepted landing) while the lane has taken fewer than
 * hide carried steps in a row (*carried); added to the offset (*ox, *oy). *chain drops lanes
 * that can do neither or whose new position leaves the image. */
TG_INLINE void tg_follow_vector(__global const float *vec, __global const uchar *vmask,
                                int has_mask, int sf, intN xl, int y, int H, int W, intN hide,
                                intN ok, intN *chain, intN *carried, floatN *cvx, floatN *cvy,
                                floatN *ox, floatN *oy)
{
    const size_t plane = (size_t)H * (size_t)W;
    intN ti[TG_TAPS];
    floatN tw[TG_TAPS];
    /* the vector at the chain's position, weights > 0 only (a lane adds +0 for the others: the
     * sums start at +0 and never become -0, so the bits are those of skipping them) */
    floatN vx = (floatN)(0.0f), vy = (floatN)(0.0f);
    intN read = ok;
    tg_taps(xl, y, select((floatN)(0.0f), *ox, ok), select((floatN)(0.0f), *oy, ok),
            H, W, ti, tw);
    __global const float *vb = vec + RING(sf, 0, 0, 0, 2, H, W);
    for (int i = 0; i < TG_TAPS; ++i) {
        const intN use = tw[i] > 0.0f;
        if (has_mask)
            read = read & ((use == 0) | tg_gather_mask(vmask + PIX(sf, 0, 0, H, W), ti[i]));
        vx += select((floatN)(0.0f), tw[i] * tg_gather(vb, ti[i]), use);
        vy += select((floatN)(0.0f), tw[i] * tg_gather(vb + plane, ti[i]), use);
    }
    read = read & lanes_finite(vx) & lanes_finite(vy);
    *cvx = select(*cvx, vx, read);
    *cvy = select(*cvy, vy, read);
    *chain = *chain & (read | (*carried < hide));   /* a miss: carry the vector, if allowed */
    *carried = select(*carried + 1, (intN)(0), read);
    *ox += *cvx;
    *oy += *cvy;
    *chain = *chain & tg_inside(xl, y, *ox, *oy, H, W);
}

#if IDENT_MODE != IDENT_NONE
/* The identifier test at the taps (ti, tw) of ring slot st against the centre's src: drops from
 * *alive the lanes it rejects; returns the identifier distance d (IDENT_DISTANCE: of the
 * interpolated identifier, thr its bound, slack the per-tap one of bilinear reads; 0 for
 * IDENT_EXACT). */
TG_INLINE floatN tg_ident_test(__global const float *ident, int st, const intN *ti,
                               const floatN *tw, const floatN *src, int nci, floatN thr,
                               floatN slack, int H, int W, int CI, intN *alive)
{
    floatN d = (floatN)(0.0f);
#if IDENT_MODE == IDENT_EXACT
    for (int i = 0; i < TG_TAPS; ++i) {
        const floatN va = tg_gather(ident + RING(st, 0, 0, 0, CI, H, W), ti[i]);
        *alive = *alive & (((tw[i] > 0.0f) == 0) | (lanes_finite(va) & (va == src[0])));
    }
#elif IDENT_MODE == IDENT_DISTANCE
    const size_t plane = (size_t)H * (size_t)W;
    floatN acc[3] = {(floatN)(0.0f), (floatN)(0.0f), (floatN)(0.0f)};
    for (int i = 0; i < TG_TAPS; ++i) {
        const intN use = tw[i] > 0.0f;
        __global const float *tap = ident + RING(st, 0, 0, 0, CI, H, W);
#if BILINEAR
        floatN s = (floatN)(0.0f);
#endif
        for (int c = 0; c < nci; ++c) {
            const floatN t = tg_gather(tap + c * plane, ti[i]);
            acc[c] += select((floatN)(0.0f), tw[i] * t, use);
#if BILINEAR
            const floatN e = t - src[c];
            s += e * e;
#endif
        }
#if BILINEAR
        const floatN dt = select((floatN)(NAN), sqrt(s), lanes_finite(s));
        *alive = *alive & ((use == 0) | (dt <= slack));
#endif
    }
    floatN s2 = (floatN)(0.0f);
    for (int c = 0; c < nci; ++c) {
        const floatN e = acc[c] - src[c];
        s2 += e * e;
    }
    d = select((floatN)(NAN), sqrt(s2), lanes_finite(s2));
    *alive = *alive & (d <= thr);
#endif
    return d;
}
#endif

/* Window slot jt's outputs: every channel of ring slot st read at the taps (ti, tw) where alive
 * (0 elsewhere), its mask and score (the identifier distance d). */
TG_INLINE void tg_write_sample(__global const float *values, __global float *samples,
                               __global uchar *valid, __global float *score, int H, int W,
                               int C, int st, int jt, int write_score, int x, int y,
                               const intN *ti, const floatN *tw, intN alive, floatN d)
{
    const int live = lanes_any(alive);
    /* the taps' adjacency and masks are the same for every channel (light AOVs make C large):
     * decided once */
    int adj[TG_TAPS];
    intN use[TG_TAPS];
    for (int i = 0; i < TG_TAPS; ++i) {
        adj[i] = tg_adjacent(ti[i]);
        use[i] = alive & (tw[i] > 0.0f);
    }
    for (int c = 0; c < C; ++c) {
        floatN v = (floatN)(0.0f);
        if (live) {
            __global const float *vc = values + RING(st, c, 0, 0, C, H, W);
            for (int i = 0; i < TG_TAPS; ++i)
                v += select((floatN)(0.0f), tw[i] * tg_gather_at(vc, ti[i], adj[i]), use[i]);
        }
        lanes_store(samples + RING(jt, c, y, 0, C, H, W), x, W, v);
    }
    lanes_store_mask(valid + PIX(jt, y, 0, H, W), x, W, alive);
    if (write_score)
        lanes_store(score + PIX(jt, y, 0, H, W), x, W, select((floatN)(0.0f), d, alive));
}

__kernel void temporal_gather(
    __global const float *values, __global const int *slots,
    __global const float *fwd, __global const uchar *fwd_valid,
    __global const float *bwd, __global const uchar *bwd_valid,
    __global const float *ident,
    __global float *samples, __global uchar *valid, __global float *score,
    const int H, const int W, const int C, const int CI, const int R,
    const int has_fwd, const int has_fwd_valid, const int has_bwd, const int has_bwd_valid,
    const int write_score, const float thr_abs, const float thr_rel, const int hidden,
    const float thr_hidden)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    const intN xl = x + lanes_iota();          /* each lane's pixel */
    const intN inb = xl < W;                   /* lanes on the row */
    const int s0 = slots[R];
    tg_write_centre(values, samples, valid, score, H, W, C, R, s0, write_score, x, y);

#if IDENT_MODE != IDENT_NONE
    const int nci = IDENT_MODE == IDENT_DISTANCE ? (CI < 3 ? CI : 3) : 1;
    floatN src[3];                             /* the centre's identifier */
    for (int c = 0; c < 3; ++c)
        src[c] = c < nci ? lanes_clamped(ident + RING(s0, c, y, 0, CI, H, W), x, W)
                         : (floatN)(0.0f);
    floatN thr = (floatN)(0.0f), slack = (floatN)(0.0f);
#if IDENT_MODE == IDENT_DISTANCE
    const floatN foot = lanes_ident_footprint(ident + RING(s0, 0, 0, 0, CI, H, W), x, y, H, W, CI);
    thr = thr_abs + thr_rel * foot;
    slack = thr + 2.0f * foot;
    /* carried steps in a row a chain may take: none from a pixel whose footprint part of the
     * bound passes the absolute one (it straddles two surfaces, its vector a mix of theirs) */
    const intN hide = select((intN)(0), (intN)(hidden), thr_rel * foot <= thr_abs);
#else
    const intN hide = (intN)(hidden);
#endif
#else
    const intN hide = (intN)(0);               /* nothing is rejected: no point is hidden */
#endif

    for (int dir = 0; dir < 2; ++dir) {
        const int step = dir == 0 ? 1 : -1;
        __global const float *vec = dir == 0 ? fwd : bwd;
        __global const uchar *vmask = dir == 0 ? fwd_valid : bwd_valid;
        const int has_mask = dir == 0 ? has_fwd_valid : has_bwd_valid;
        intN chain = (dir == 0 ? has_fwd : has_bwd) ? inb : (intN)(0);  /* traced on */
        intN ok = chain;                       /* its last landing accepted (k = 1: the centre) */
        intN carried = hide;                   /* carried steps in a row: none before a read */
        floatN cvx = (floatN)(0.0f), cvy = (floatN)(0.0f);  /* the carried vector */
        floatN ox = (floatN)(0.0f), oy = (floatN)(0.0f);  /* offset from (x, y): see tg_inside */
        for (int k = 1; k <= R; ++k) {
            const int jt = R + step * k;
            floatN d = (floatN)(0.0f);
            intN ti[TG_TAPS];
            floatN tw[TG_TAPS];
            for (int i = 0; i < TG_TAPS; ++i) { ti[i] = (intN)(0); tw[i] = (floatN)(0.0f); }
            const int sf = slots[R + step * (k - 1)], st = slots[jt];
            if (!(sf >= 0 && st >= 0)) chain = (intN)(0);
            if (lanes_any(chain))
                tg_follow_vector(vec, vmask, has_mask, sf, xl, y, H, W, hide, ok, &chain,
                                 &carried, &cvx, &cvy, &ox, &oy);
            ok = chain;
            if (lanes_any(ok)) {
                tg_taps(xl, y, select((floatN)(0.0f), ox, ok), select((floatN)(0.0f), oy, ok),
                        H, W, ti, tw);
#if IDENT_MODE != IDENT_NONE
                /* a landing reached by a carried step: the bound without the footprint part */
                const floatN thr_k = select(thr, (floatN)(thr_hidden), carried > 0);
                d = tg_ident_test(ident, st, ti, tw, src, nci, thr_k, slack, H, W, CI, &ok);
#endif
            }
            /* a rejected landing that may not be carried past ends its chain now (the next
             * link would drop it): lanes_any above skips what the plain chain skipped */
            chain = chain & (ok | (carried < hide));
            tg_write_sample(values, samples, valid, score, H, W, C, st, jt, write_score, x, y, ti,
                            tw, ok, d);
        }
    }
}
