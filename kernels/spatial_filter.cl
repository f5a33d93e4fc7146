#include "common.h"
/* Stage 4: the temporally informed spatial filter (docs/algorithm.md eq. 1-4). Float64
 * reference and the full statement of the rules: host/reference/spatial_filter.py.
 *
 * Build defines:
 *   NS          number of slots S
 *   GODDARD   1: the author's C++ rules (zero samples replaced by the mean of the non-zero
 *               ones, all NS slots are taps, limit weight by NS, float64 exp underflow emulated;
 *               mu = mean, clamped edges, no guides, no texture), a scalar kernel of its own
 *               (NDRange (W, H, C)); 0: the normal mode's one body, built at every width
 *   VW          normal mode: lanes per work-item (kernels/lanes.h; 1 builds the body as a scalar
 *               kernel), NDRange (ceil(W / VW), H, C)
 *   AGGRESSIVE  1: B = ((mu_j - mu_i)(C_j - C_i))^2, 0: B = (mu_j - mu_i)^2
 *   MU_BLEND    1: mu = stage 3 blend, 0: mu = stats mean
 *   EDGE_SKIP   1: taps off the image add nothing, 0: clamped coordinates
 *               otherwise the kernel argument R is used
 *   NG          number of guide channels (0: no guides, the unguided filter unchanged). With
 *               NG > 0 each tap's exponent also gets -D(i,j), D = sum_g ((g_j - g_i) gscale_g)^2
 *               over the centre frame's guide planes guides[gslot]; gscale = 1 / (sqrt(2) h_f)
 *               from the host (quieten.guides). A non-finite g_j - g_i adds 0 (unknown guide).
 *   TEXTURE     1: the texture term (normal mode): each tap's exponent also gets -T(i,j),
 *               T = q^2 / 2, q = u^2, u = (mu_j - mu_i) inv_kappa / se,
 *               se^2 = var_i / n_i + var_j / n_j (kernel argument inv_kappa = 1 / kappa)
 * Stats buffer: 5 planes (count, mean, var, min, max) as written by temporal_blend.cl.
 * G: (2R+1)^2 distance weights, row-major by (dy, dx), computed on the host in float64.
 * Both kernels are named spatial_filter; get_global_id(0) indexes x (by VW in normal mode).
 * No float depends on absolute coordinates, so results do not depend on band position.
 */
#ifndef NS
#error "NS (number of temporal slots) must be defined"
#endif
#ifndef GODDARD
#define GODDARD 0
#endif
#ifndef AGGRESSIVE
#define AGGRESSIVE 1
#endif
#ifndef MU_BLEND
#define MU_BLEND 0
#endif
#ifndef EDGE_SKIP
#define EDGE_SKIP 0
#endif
#define RAD R

#ifndef NG
#define NG 0
#endif
#ifndef TEXTURE
#define TEXTURE 0
#endif

/* The arguments of both kernels (the host sets them the same way for either). */
#define SF_ARGS \
    __global const float *samples, __global const uchar *valid, \
    __global const float *stats, __global const float *blend, \
    __constant float *G, __global float *out, \
    const int C, const int H, const int W, const int R, \
    const float alpha, const float beta, \
    __global const float *guides, __constant float *gscale, \
    const int gslot, const float inv_kappa

#if GODDARD
/* ---- The author's rules: one pixel of one channel per work-item. */
#define EXP_UNDERFLOW_F64 (-745.1332191019412f)

/* The limit weight: 1 inside [lo, hi] away from the ends, x^2-shaped over the outer 10 %
 * (x = 0.05 + 0.95 * position in the band), 0 outside; the C++'s order of operations. */
inline float soft_step(float x, float lo, float hi)
{
    if (x < lo || x > hi) return 0.0f;
    float band = (hi - lo) * 0.1f;
    float lower = lo + band, upper = hi - band, t;
    if (x < lower) t = (x - lo) / (lower - lo);
    else if (x > upper) t = 1.0f - (x - upper) / (hi - upper);
    else return 1.0f;
    t = 0.05f + t * 0.95f;
    return t * t;
}

__kernel void spatial_filter(SF_ARGS)
{
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= W || y >= H || c >= C) return;
    const int K = 2 * RAD + 1;
    const float mu_i = stats[RING(1, c, y, x, C, H, W)];
    const float var_i = stats[RING(2, c, y, x, C, H, W)];
    const float rng_i = stats[RING(4, c, y, x, C, H, W)] - stats[RING(3, c, y, x, C, H, W)];
    float result = mu_i;

    if (var_i > 0.0f && stats[RING(0, c, y, x, C, H, W)] > 0.0f) {
        const float s_i = sqrt(var_i) * (1.0f + beta);
        const float keep = 1.0f - alpha;
        float m = -INFINITY, Z = 0.0f, V = 0.0f;   /* running log-sum-exp, as the normal mode */
        for (int dy = -RAD; dy <= RAD; ++dy) {
            const int yj = clamp_index(y + dy, H);
            for (int dx = -RAD; dx <= RAD; ++dx) {
                if (dx == 0 && dy == 0) continue;     /* centre skipped: it would bias the deviations */
                const int xj = clamp_index(x + dx, W);
                const float var_j = stats[RING(2, c, yj, xj, C, H, W)];
                const float cnt_j = stats[RING(0, c, yj, xj, C, H, W)];
                if (!(var_j > 0.0f && cnt_j > 0.0f)) continue;   /* zero variance: NaN weights in the C++ */
                const float mu_j = stats[RING(1, c, yj, xj, C, H, W)];
                const float lo_j = stats[RING(3, c, yj, xj, C, H, W)];
                const float hi_j = stats[RING(4, c, yj, xj, C, H, W)];
                const float sig_j = sqrt(var_j);
                const float rng_j = hi_j - lo_j;
                const float dmu = mu_j - mu_i;
#if AGGRESSIVE
                const float t = (dmu == 0.0f || rng_j == rng_i) ? 0.0f : dmu / sig_j * (rng_j - rng_i);
#else
                const float t = dmu == 0.0f ? 0.0f : dmu / sig_j;
#endif
                const float A = t * t / G[(dy + RAD) * K + (dx + RAD)];
                /* The C++ replaced each zero sample by the mean of the pixel's non-zero ones. */
                float fill = 0.0f;
                int nnz = 0;
                for (int s = 0; s < NS; ++s) {
                    float a = samples[RING(s, c, yj, xj, C, H, W)];
                    if (valid[PIX(s, yj, xj, H, W)] != 0 && finite_f(a) && a != 0.0f) { fill += a; ++nnz; }
                }
                fill = nnz > 0 ? fill / (float)nnz : 0.0f;
                for (int s = 0; s < NS; ++s) {
                    float a = samples[RING(s, c, yj, xj, C, H, W)];
                    if (!(valid[PIX(s, yj, xj, H, W)] != 0 && finite_f(a)) || a == 0.0f) a = fill;
                    const float zi = (a - mu_i) / s_i;
                    const float zj = (a - mu_j) / sig_j;
                    const float S = exp(-0.5f * (zi * zi + zj * zj));
                    const float contrib = fma(S, keep, alpha);
                    const float L = NS > 2 ? soft_step(a, lo_j, hi_j) : 1.0f;
                    const float e = A == 0.0f ? 0.0f : -(A / (contrib * L));
                    if (!(e >= EXP_UNDERFLOW_F64)) continue;   /* where the C++'s pow(e, x) is 0; NaN too */
                    const float d = e - m;
                    const float q = exp(-fabs(d));
                    const float dev = a - mu_i;
                    if (d > 0.0f) { Z = fma(Z, q, 1.0f); V = fma(V, q, dev); m = e; }
                    else { Z += q; V = fma(dev, q, V); }
                }
            }
        }
        if (Z > 0.0f) {
            float f = mu_i + V / Z;
            if (finite_f(f)) result = f;
        }
    }
    out[PIX(c, y, x, H, W)] = result;
}

#else
/* ---- Normal mode: VW x-adjacent pixels per work-item as lanes. Rows are loaded as lanes; only
 * windows that cross the image's left or right edge take per-lane clamped loads (lanes off the
 * image are then masked for EDGE_SKIP 1, and are exactly the clamped coordinates for EDGE_SKIP
 * 0). Branches are select(); taps in (dy, dx, s) order. Lanes past W (the last work-item of a
 * row) are computed on clamped data and never stored. */
#ifndef VW
#define VW 16
#endif
#include "lanes.h"

/* Called once each per tap: inlined, as the one body they were written in. */
#if defined(__clang__)
#define SF_INLINE inline __attribute__((always_inline))
#else
#define SF_INLINE inline
#endif

/* The limit weight: 1 inside [lo, hi] away from the ends, x^2-shaped over the outer 10 %
 * (x = 0.05 + 0.95 * position in the band), 0 outside (a NaN bound gives 1). */
inline floatN sf_soft_step(floatN x, floatN lo, floatN hi)
{
    const floatN band = (hi - lo) * 0.1f;
    const floatN lower = lo + band, upper = hi - band;
    const floatN tl = (x - lo) / (lower - lo);
    const floatN tu = 1.0f - (x - upper) / (hi - upper);
    const intN below = x < lower, above = x > upper;
    floatN t = select(tu, tl, below);
    t = 0.05f + t * 0.95f;
    const floatN r = select((floatN)(1.0f), t * t, below | above);
    return select(r, (floatN)(0.0f), (x < lo) | (x > hi));
}

/* Pixel i's values, read once per work-item (se2: TEXTURE's var / n). */
typedef struct {
    floatN mu, var, rng, cnt, s, se2;
    intN live;
} sf_centre;

/* The running log-sum-exp: weights stay relative to the largest exponent seen, so a window whose
 * weights all lie below the float32 range still normalises correctly. */
typedef struct {
    floatN m, Z, V;
} sf_sums;

SF_INLINE sf_centre sf_load_centre(__global const float *stats, __global const float *blend,
                                       size_t plane, size_t row, int x, int W, float beta)
{
    sf_centre p;
#if MU_BLEND
    p.mu = lanes_clamped(blend + row, x, W);
#else
    p.mu = lanes_clamped(stats + plane + row, x, W);
#endif
    p.var = lanes_clamped(stats + 2 * plane + row, x, W);
    p.rng = lanes_clamped(stats + 4 * plane + row, x, W) - lanes_clamped(stats + 3 * plane + row, x, W);
    p.cnt = lanes_clamped(stats + row, x, W);
    p.live = (p.var > 0.0f) & (p.cnt > 0.0f);
#if TEXTURE
    p.se2 = p.var / fmax(p.cnt, 1.0f);
#else
    p.se2 = (floatN)(0.0f);
#endif
    p.s = sqrt(p.var) * (1.0f + beta);   /* pixel i's widened deviation */
    return p;
}

/* The exponent's penalty of neighbour j (pixels xj .. of row yj): with guides the guide
 * distance (features that differ make every sample of j count less), with TEXTURE the texture
 * term (means apart by more than their own noise are different surface); 0 without either. */
SF_INLINE floatN sf_penalty(__global const float *guides, __constant float *gscale,
                                int gslot, int yj, int xj, int H, int W, const floatN *g_i,
                                floatN dmu, float inv_kappa, floatN se2_i, floatN var_j,
                                floatN cnt_j)
{
    floatN Dg = (floatN)(0.0f);
#if NG > 0
    for (int g = 0; g < NG; ++g) {
        floatN d = lanes_clamped(guides + RING(gslot, g, yj, 0, NG, H, W), xj, W) - g_i[g];
        d = select((floatN)(0.0f), d * gscale[g], lanes_finite(d));   /* unknown: adds 0 */
        Dg += d * d;
    }
#endif
#if TEXTURE
    const floatN u = dmu * inv_kappa / sqrt(se2_i + var_j / fmax(cnt_j, 1.0f));
    const floatN q = u * u;
    Dg += select(0.5f * q * q, (floatN)(0.0f), dmu == 0.0f);
#endif
    return Dg;
}

/* Neighbour j's NS samples (row rj of the planes, pixels xj ..) added to the sums, in slot
 * order, for the lanes ok_j; A: its range term, Dg its penalty, mu_j .. hi_j its stats. */
SF_INLINE void sf_add_samples(__global const float *samples, __global const uchar *valid,
                                  size_t plane, size_t rj, int yj, int xj, int H, int W,
                                  intN ok_j, const sf_centre *ci, floatN mu_j, floatN sig_j,
                                  floatN lo_j, floatN hi_j, intN use_limit, floatN A, floatN Dg,
                                  float alpha, sf_sums *acc)
{
    const float keep = 1.0f - alpha;
    const intN A0 = A == 0.0f;
    for (int s = 0; s < NS; ++s) {
        const floatN a = lanes_clamped(samples + (size_t)s * plane + rj, xj, W);
        const intN ok = ok_j & lanes_mask_clamped(valid + PIX(s, yj, 0, H, W), xj, W) & lanes_finite(a);
        const floatN zi = (a - ci->mu) / ci->s;
        const floatN zj = (a - mu_j) / sig_j;
        const floatN S = exp(-0.5f * (zi * zi + zj * zj));
        const floatN contrib = fma(S, (floatN)(keep), (floatN)(alpha));
        const floatN L = select((floatN)(1.0f), sf_soft_step(a, lo_j, hi_j), use_limit);
#if NG > 0 || TEXTURE
        const floatN e = select(-(A / (contrib * L)), (floatN)(0.0f), A0) - Dg;
#else
        const floatN e = select(-(A / (contrib * L)), (floatN)(0.0f), A0);
#endif
        const intN use = ok & (e > -INFINITY);   /* weight 0, or NaN counted as 0 */
        const floatN d = e - acc->m;
        const floatN q = exp(-fabs(d));
        const floatN dev = a - ci->mu;
        const intN up = d > 0.0f;
        const floatN Zn = select(acc->Z + q, fma(acc->Z, q, (floatN)(1.0f)), up);
        const floatN Vn = select(fma(dev, q, acc->V), fma(acc->V, q, dev), up);
        acc->Z = select(acc->Z, Zn, use);
        acc->V = select(acc->V, Vn, use);
        acc->m = select(acc->m, e, use & up);
    }
}

/* Tap (dy, dx), neighbour j at pixels xj .. of row yj (lanes inx), added to the sums; Gd its
 * distance weight. */
SF_INLINE void sf_add_neighbour(__global const float *samples, __global const uchar *valid,
                                    __global const float *stats, __global const float *blend,
                                    __global const float *guides, __constant float *gscale,
                                    int gslot, float inv_kappa, float alpha, float Gd, int c,
                                    int yj, int xj, intN inx, int H, int W, size_t plane,
                                    const sf_centre *ci, const floatN *g_i, sf_sums *acc)
{
    const size_t rj = PIX(c, yj, 0, H, W);
    const floatN var_j = lanes_clamped(stats + 2 * plane + rj, xj, W);
    const floatN cnt_j = lanes_clamped(stats + rj, xj, W);
    /* zero variance: no weights (NaN in the C++) */
    const intN ok_j = inx & ci->live & (var_j > 0.0f) & (cnt_j > 0.0f);
    if (!lanes_any(ok_j)) return;
#if MU_BLEND
    const floatN mu_j = lanes_clamped(blend + rj, xj, W);
#else
    const floatN mu_j = lanes_clamped(stats + plane + rj, xj, W);
#endif
    const floatN lo_j = lanes_clamped(stats + 3 * plane + rj, xj, W);
    const floatN hi_j = lanes_clamped(stats + 4 * plane + rj, xj, W);
    const floatN sig_j = sqrt(var_j);
    const floatN rng_j = hi_j - lo_j;
    const floatN dmu = mu_j - ci->mu;
    /* t^2 = B / sigma_j^2 without forming a value^4 product that leaves float range. */
#if AGGRESSIVE
    const floatN t = select(dmu / sig_j * (rng_j - ci->rng), (floatN)(0.0f),
                            (dmu == 0.0f) | (rng_j == ci->rng));
#else
    const floatN t = select(dmu / sig_j, (floatN)(0.0f), dmu == 0.0f);
#endif
    const floatN A = t * t / Gd;
    const floatN Dg = sf_penalty(guides, gscale, gslot, yj, xj, H, W, g_i, dmu, inv_kappa,
                                 ci->se2, var_j, cnt_j);
    sf_add_samples(samples, valid, plane, rj, yj, xj, H, W, ok_j, ci, mu_j, sig_j, lo_j, hi_j,
                   cnt_j > 2.0f, A, Dg, alpha, acc);
}

__kernel void spatial_filter(SF_ARGS)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= W || y >= H || c >= C) return;
    const int K = 2 * RAD + 1;
    const size_t plane = (size_t)C * H * W;
    const size_t row = PIX(c, y, 0, H, W);
    const sf_centre ci = sf_load_centre(stats, blend, plane, row, x, W, beta);
    floatN g_i[NG > 0 ? NG : 1];   /* without guides: declared, never read */
#if NG > 0
    for (int g = 0; g < NG; ++g)
        g_i[g] = lanes_clamped(guides + RING(gslot, g, y, 0, NG, H, W), x, W);
#endif
#if EDGE_SKIP
    const intN lane = lanes_iota();
#endif
    sf_sums acc = {(floatN)(-INFINITY), (floatN)(0.0f), (floatN)(0.0f)};
    if (lanes_any(ci.live)) {
        for (int dy = -RAD; dy <= RAD; ++dy) {
            int yj = y + dy;
#if EDGE_SKIP
            if (yj < 0 || yj >= H) continue;
#else
            yj = clamp_index(yj, H);
#endif
            for (int dx = -RAD; dx <= RAD; ++dx) {
                if (dx == 0 && dy == 0) continue;     /* centre skipped: it would bias the deviations */
                const int xj = x + dx;
#if EDGE_SKIP
                const intN inx = ((xj + lane) >= 0) & ((xj + lane) < W);
#else
                const intN inx = (intN)(LANES_TRUE);   /* the clamped loads are the clamped taps */
#endif
                sf_add_neighbour(samples, valid, stats, blend, guides, gscale, gslot, inv_kappa,
                                 alpha, G[(dy + RAD) * K + (dx + RAD)], c, yj, xj, inx, H, W,
                                 plane, &ci, g_i, &acc);
            }
        }
    }
    const floatN f = ci.mu + acc.V / acc.Z;
    const floatN res = select(ci.mu, f, ci.live & (acc.Z > 0.0f) & lanes_finite(f));
    lanes_store(out + row, x, W, res);
}
#endif
