#include "common.h"
/* Stage 4: the temporally informed spatial filter (docs/algorithm.md eq. 1-4). Float64
 * reference and the full statement of the rules: host/reference/spatial_filter.py.
 *
 * Build defines:
 *   NS          number of slots S
 *   REFERENCE   1: the author's C++ rules (zero samples replaced by the mean of the non-zero
 *               ones, all NS slots are taps, limit weight by NS, float64 exp underflow emulated)
 *   AGGRESSIVE  1: B = ((mu_j - mu_i)(C_j - C_i))^2, 0: B = (mu_j - mu_i)^2
 *   MU_BLEND    1: mu = stage 3 blend, 0: mu = stats mean
 *   EDGE_SKIP   1: taps off the image add nothing, 0: clamped coordinates
 *   FIXED_R     when defined, the window radius is this constant (loops can unroll);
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
 * NDRange (W, H, C): get_global_id(0) = x.
 */
#ifndef NS
#error "NS (number of temporal slots) must be defined"
#endif
#ifndef REFERENCE
#define REFERENCE 0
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
#ifdef FIXED_R
#define RAD FIXED_R
#else
#define RAD R
#endif

#ifndef NG
#define NG 0
#endif
#ifndef TEXTURE
#define TEXTURE 0
#endif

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

__kernel void spatial_filter(__global const float *samples, __global const uchar *valid,
                             __global const float *stats, __global const float *blend,
                             __constant float *G, __global float *out,
                             const int C, const int H, const int W, const int R,
                             const float alpha, const float beta,
                             __global const float *guides, __constant float *gscale,
                             const int gslot, const float inv_kappa)
{
    const int x = get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= W || y >= H || c >= C) return;
    const int K = 2 * RAD + 1;

#if MU_BLEND
#define MU_AT(yy, xx) blend[PIX(c, yy, xx, H, W)]
#else
#define MU_AT(yy, xx) stats[RING(1, c, yy, xx, C, H, W)]
#endif
    const float mu_i = MU_AT(y, x);
    const float var_i = stats[RING(2, c, y, x, C, H, W)];
    const float rng_i = stats[RING(4, c, y, x, C, H, W)] - stats[RING(3, c, y, x, C, H, W)];
#if TEXTURE
    const float se2_i = var_i / fmax(stats[RING(0, c, y, x, C, H, W)], 1.0f);
#endif
    float result = mu_i;

    if (var_i > 0.0f && stats[RING(0, c, y, x, C, H, W)] > 0.0f) {
        const float s_i = sqrt(var_i) * (1.0f + beta);   /* pixel i's widened deviation */
        const float keep = 1.0f - alpha;
        /* Running log-sum-exp: weights stay relative to the largest exponent seen, so a window
         * whose weights all lie below the float32 range still normalises correctly. */
        float m = -INFINITY, Z = 0.0f, V = 0.0f;
        for (int dy = -RAD; dy <= RAD; ++dy) {
            int yj = y + dy;
#if EDGE_SKIP
            if (yj < 0 || yj >= H) continue;
#else
            yj = clamp_index(yj, H);
#endif
            for (int dx = -RAD; dx <= RAD; ++dx) {
                if (dx == 0 && dy == 0) continue;     /* centre skipped: it would bias the deviations */
                int xj = x + dx;
#if EDGE_SKIP
                if (xj < 0 || xj >= W) continue;
#else
                xj = clamp_index(xj, W);
#endif
                const float var_j = stats[RING(2, c, yj, xj, C, H, W)];
                const float cnt_j = stats[RING(0, c, yj, xj, C, H, W)];
                if (!(var_j > 0.0f && cnt_j > 0.0f)) continue;   /* zero variance: NaN weights in the C++ */
                const float mu_j = MU_AT(yj, xj);
                const float lo_j = stats[RING(3, c, yj, xj, C, H, W)];
                const float hi_j = stats[RING(4, c, yj, xj, C, H, W)];
                const float sig_j = sqrt(var_j);
                const float rng_j = hi_j - lo_j;
                const float dmu = mu_j - mu_i;
                /* t^2 = B / sigma_j^2 without forming a value^4 product that leaves float range. */
#if AGGRESSIVE
                const float t = (dmu == 0.0f || rng_j == rng_i) ? 0.0f : dmu / sig_j * (rng_j - rng_i);
#else
                const float t = dmu == 0.0f ? 0.0f : dmu / sig_j;
#endif
                const float A = t * t / G[(dy + RAD) * K + (dx + RAD)];
                float Dg = 0.0f;
#if NG > 0
                /* Guide distance, once per neighbour: features that differ make every sample of j count less. */
                for (int g = 0; g < NG; ++g) {
                    float d = guides[RING(gslot, g, yj, xj, NG, H, W)] - guides[RING(gslot, g, y, x, NG, H, W)];
                    if (!finite_f(d)) continue;
                    d = d * gscale[g];
                    Dg += d * d;
                }
#endif
#if TEXTURE
                /* Texture: means apart by more than their own noise are different surface. */
                if (dmu != 0.0f) {
                    const float u = dmu * inv_kappa / sqrt(se2_i + var_j / fmax(cnt_j, 1.0f));
                    const float q = u * u;
                    Dg += 0.5f * q * q;
                }
#endif
#if REFERENCE
                /* The C++ replaced each zero sample by the mean of the pixel's non-zero ones. */
                float fill = 0.0f;
                int nnz = 0;
                for (int s = 0; s < NS; ++s) {
                    float a = samples[RING(s, c, yj, xj, C, H, W)];
                    if (valid[PIX(s, yj, xj, H, W)] != 0 && finite_f(a) && a != 0.0f) { fill += a; ++nnz; }
                }
                fill = nnz > 0 ? fill / (float)nnz : 0.0f;
                const int use_limit = NS > 2;
#else
                const int use_limit = cnt_j > 2.0f;
#endif
                for (int s = 0; s < NS; ++s) {
                    float a = samples[RING(s, c, yj, xj, C, H, W)];
                    int ok = valid[PIX(s, yj, xj, H, W)] != 0 && finite_f(a);
#if REFERENCE
                    if (!ok || a == 0.0f) a = fill;
#else
                    if (!ok) continue;
#endif
                    const float zi = (a - mu_i) / s_i;
                    const float zj = (a - mu_j) / sig_j;
                    const float S = exp(-0.5f * (zi * zi + zj * zj));
                    const float contrib = fma(S, keep, alpha);
                    const float L = use_limit ? soft_step(a, lo_j, hi_j) : 1.0f;
#if NG > 0 || TEXTURE
                    const float e = (A == 0.0f ? 0.0f : -(A / (contrib * L))) - Dg;
#else
                    const float e = A == 0.0f ? 0.0f : -(A / (contrib * L));
#endif
#if REFERENCE
                    if (!(e >= EXP_UNDERFLOW_F64)) continue;   /* where the C++'s pow(e, x) is 0; NaN too */
#else
                    if (!(e > -INFINITY)) continue;            /* weight 0, or NaN counted as 0 */
#endif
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

/* ---- The vectorised variant (normal mode only; REFERENCE 1 builds just the scalar kernel).
 * Same rules as spatial_filter above, written on floatVW lanes: each work-item filters VW
 * x-adjacent pixels (x = VW * get_global_id(0) .. + VW - 1), because PoCL leaves the scalar
 * kernel's per-work-item tap and sample loops scalar (docs/benchmarks.md, "Stage speed against
 * peak"). Rows are vloadVW'd; only windows that cross the image's left or right edge take
 * per-lane clamped scalar loads (lanes off the image are then masked for EDGE_SKIP 1, and are
 * exactly the clamped coordinates for EDGE_SKIP 0). Branches become select(); the tap order
 * (dy, dx, s) and the running log-sum-exp are the scalar kernel's, lane by lane, so results
 * differ from it only by rounding (vector vs scalar exp/sqrt/divide). Lanes past W (the last
 * work-item of a row when W % VW != 0) are computed on clamped data and never stored. No float
 * depends on absolute coordinates, so results do not depend on band position.
 * NDRange (ceil(W / VW), H, C). */
#if !REFERENCE
#ifndef VW
#define VW 8
#endif
#include "lanes.h"

/* soft_step on lanes: same formulas and comparisons (a NaN bound gives 1, as in soft_step). */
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

__kernel void spatial_filter_vec(__global const float *samples, __global const uchar *valid,
                                 __global const float *stats, __global const float *blend,
                                 __constant float *G, __global float *out,
                                 const int C, const int H, const int W, const int R,
                                 const float alpha, const float beta,
                                 __global const float *guides, __constant float *gscale,
                                 const int gslot, const float inv_kappa)
{
    const int x = VW * (int)get_global_id(0), y = get_global_id(1), c = get_global_id(2);
    if (x >= W || y >= H || c >= C) return;
    const int K = 2 * RAD + 1;
    const size_t plane = (size_t)C * H * W;
    const size_t row = PIX(c, y, 0, H, W);
#if MU_BLEND
    const floatN mu_i = lanes_clamped(blend + row, x, W);
#else
    const floatN mu_i = lanes_clamped(stats + plane + row, x, W);
#endif
    const floatN var_i = lanes_clamped(stats + 2 * plane + row, x, W);
    const floatN rng_i = lanes_clamped(stats + 4 * plane + row, x, W) - lanes_clamped(stats + 3 * plane + row, x, W);
    const floatN cnt_i = lanes_clamped(stats + row, x, W);
    const intN live = (var_i > 0.0f) & (cnt_i > 0.0f);
#if TEXTURE
    const floatN se2_i = var_i / fmax(cnt_i, 1.0f);
#endif
    const floatN s_i = sqrt(var_i) * (1.0f + beta);
    const float keep = 1.0f - alpha;
#if NG > 0
    floatN g_i[NG];
    for (int g = 0; g < NG; ++g)
        g_i[g] = lanes_clamped(guides + RING(gslot, g, y, 0, NG, H, W), x, W);
#endif
#if EDGE_SKIP
    int lanes[VW];
    for (int l = 0; l < VW; ++l) lanes[l] = l;
    const intN lane = vloadN(0, lanes);
#endif
    floatN m = (floatN)(-INFINITY), Z = (floatN)(0.0f), V = (floatN)(0.0f);
    if (any(live)) {
        for (int dy = -RAD; dy <= RAD; ++dy) {
            int yj = y + dy;
#if EDGE_SKIP
            if (yj < 0 || yj >= H) continue;
#else
            yj = clamp_index(yj, H);
#endif
            const size_t rj = PIX(c, yj, 0, H, W);
            for (int dx = -RAD; dx <= RAD; ++dx) {
                if (dx == 0 && dy == 0) continue;
                const int xj = x + dx;
#if EDGE_SKIP
                const intN inx = ((xj + lane) >= 0) & ((xj + lane) < W);
#else
                const intN inx = (intN)(-1);   /* sf_ldv's clamped reads are the clamped taps */
#endif
                const floatN var_j = lanes_clamped(stats + 2 * plane + rj, xj, W);
                const floatN cnt_j = lanes_clamped(stats + rj, xj, W);
                const intN ok_j = inx & live & (var_j > 0.0f) & (cnt_j > 0.0f);
                if (!any(ok_j)) continue;
#if MU_BLEND
                const floatN mu_j = lanes_clamped(blend + rj, xj, W);
#else
                const floatN mu_j = lanes_clamped(stats + plane + rj, xj, W);
#endif
                const floatN lo_j = lanes_clamped(stats + 3 * plane + rj, xj, W);
                const floatN hi_j = lanes_clamped(stats + 4 * plane + rj, xj, W);
                const floatN sig_j = sqrt(var_j);
                const floatN rng_j = hi_j - lo_j;
                const floatN dmu = mu_j - mu_i;
#if AGGRESSIVE
                const floatN t = select(dmu / sig_j * (rng_j - rng_i), (floatN)(0.0f),
                                        (dmu == 0.0f) | (rng_j == rng_i));
#else
                const floatN t = select(dmu / sig_j, (floatN)(0.0f), dmu == 0.0f);
#endif
                const floatN A = t * t / G[(dy + RAD) * K + (dx + RAD)];
                const intN A0 = A == 0.0f;
                floatN Dg = (floatN)(0.0f);
#if NG > 0
                for (int g = 0; g < NG; ++g) {
                    floatN d = lanes_clamped(guides + RING(gslot, g, yj, 0, NG, H, W), xj, W) - g_i[g];
                    d = select((floatN)(0.0f), d * gscale[g], lanes_finite(d));   /* unknown: adds 0 */
                    Dg += d * d;
                }
#endif
#if TEXTURE
                {
                    const floatN u = dmu * inv_kappa / sqrt(se2_i + var_j / fmax(cnt_j, 1.0f));
                    const floatN q = u * u;
                    Dg += select(0.5f * q * q, (floatN)(0.0f), dmu == 0.0f);
                }
#endif
                const intN use_limit = cnt_j > 2.0f;
                for (int s = 0; s < NS; ++s) {
                    const floatN a = lanes_clamped(samples + (size_t)s * plane + rj, xj, W);
                    const intN ok = ok_j & lanes_mask_clamped(valid + PIX(s, yj, 0, H, W), xj, W) & lanes_finite(a);
                    const floatN zi = (a - mu_i) / s_i;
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
                    const floatN d = e - m;
                    const floatN q = exp(-fabs(d));
                    const floatN dev = a - mu_i;
                    const intN up = d > 0.0f;
                    const floatN Zn = select(Z + q, fma(Z, q, (floatN)(1.0f)), up);
                    const floatN Vn = select(fma(dev, q, V), fma(V, q, dev), up);
                    Z = select(Z, Zn, use);
                    V = select(V, Vn, use);
                    m = select(m, e, use & up);
                }
            }
        }
    }
    const floatN f = mu_i + V / Z;
    const floatN res = select(mu_i, f, live & (Z > 0.0f) & lanes_finite(f));
    lanes_store(out + row, x, W, res);
}
#endif
