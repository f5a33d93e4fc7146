/* Shared helpers for every quieten stage. OpenCL C 1.2, no extensions required.
 *
 * Buffer layout convention (one source of truth, mirrored in host/layout.py):
 *   an image of C channels is planar float32: value(c, y, x) = buf[(c * H + y) * W + x];
 *   a ring of S frames stacks S such images: buf[((s * C + c) * H + y) * W + x];
 *   masks are uchar, one per pixel (per slot for rings): 1 = valid, 0 = invalid.
 * Work-items: get_global_id(0) = x, get_global_id(1) = y, so neighbouring work-items read
 * neighbouring addresses (what lets PoCL vectorise across a work-group).
 */
#ifndef QUIETEN_COMMON_H
#define QUIETEN_COMMON_H

/* No a*b+c -> fma contraction: whether a compiler contracts depends on how it vectorises a
 * work-group, so results would change with work-group size, band height and device. */
#pragma OPENCL FP_CONTRACT OFF

#define PIX(c, y, x, H, W) ((((size_t)(c)) * (size_t)(H) + (size_t)(y)) * (size_t)(W) + (size_t)(x))
#define RING(s, c, y, x, C, H, W) (((((size_t)(s)) * (size_t)(C) + (size_t)(c)) * (size_t)(H) + (size_t)(y)) * (size_t)(W) + (size_t)(x))

inline int clamp_index(int v, int n) { return v < 0 ? 0 : (v >= n ? n - 1 : v); }

/* Sorting network on the n entries of array a of type T (float or floatVW, lane-wise): fixed
 * indices only (PoCL 3.1 miscompiled data-indexed sorts for work-groups of 1-2 items); entries
 * to leave out hold +INF so that they sort last. One statement, for stage 2b and for both
 * kernels of stage 3 (T = float, or floatN of kernels/lanes.h). */
#define SORT_NETWORK(T, a, n)                                                    \
    for (int i_ = 0; i_ < (n) - 1; ++i_)                                         \
        for (int j_ = 0; j_ < (n) - 1 - i_; ++j_) {                              \
            const T lo_ = fmin((a)[j_], (a)[j_ + 1]), hi_ = fmax((a)[j_], (a)[j_ + 1]); \
            (a)[j_] = lo_; (a)[j_ + 1] = hi_;                                    \
        }

/* A float is usable when it is neither NaN nor +-Inf (written without isfinite() so that
 * -cl-fast-relaxed-math, should a user enable it, cannot fold the test away). */
inline int finite_f(float v) { return (v == v) && (fabs(v) <= FLT_MAX); }

/* ---- stages 1-2 (backward_vectors, temporal_gather): identifier matching ----
 * Identifier images are planar (CI, H, W). Mode IDENT_DISTANCE uses the Euclidean distance of the
 * first min(CI, 3) channels (Pref/P), IDENT_EXACT compares channel 0 (integer ids stored as float).
 * A non-finite identifier yields a NaN distance, so every "d <= threshold" test rejects it. */
#define IDENT_NONE 0
#define IDENT_DISTANCE 1
#define IDENT_EXACT 2

/* Squared identifier distance of a to b (IDENT_DISTANCE's channels), NaN where not finite; both
 * point at channel 0 of their pixel, planes `stride` apart. A correctly rounded square root is
 * monotonic, so tests and minima can be taken on the squares and one root taken last (the same
 * bits as on the distances). */
inline float ident_distance2(__global const float *a, __global const float *b, size_t stride,
                             int ci)
{
    int n = ci < 3 ? ci : 3;
    float s = 0.0f;
    for (int c = 0; c < n; ++c) {
        float d = a[c * stride] - b[c * stride];
        s += d * d;
    }
    return finite_f(s) ? s : NAN;
}

/* Distance of identifier a to b in either mode (IDENT_EXACT: 0 where channel 0 matches). */
inline float ident_distance(__global const float *a, __global const float *b, size_t stride,
                            int ci, int mode)
{
    if (mode == IDENT_EXACT) {
        float va = a[0], vb = b[0];
        return (finite_f(va) && va == vb) ? 0.0f : NAN;
    }
    return sqrt(ident_distance2(a, b, stride, ci));
}

/* Pixel footprint of a Pref-like identifier at (x, y): per axis the smaller one-sided difference
 * (so an object edge on one side does not inflate it), then the larger of the two axes.
 * Neighbours outside the image or with a NaN distance are skipped; none left gives 0. Minima and
 * maximum on the squared distances, one square root (see ident_distance2). */
inline float ident_footprint(__global const float *img, int x, int y, int H, int W, int ci)
{
    size_t stride = (size_t)H * (size_t)W;
    __global const float *c0 = img + PIX(0, y, x, H, W);
    float fx = INFINITY, fy = INFINITY;
    if (x > 0)     fx = fmin(fx, ident_distance2(c0, c0 - 1, stride, ci));
    if (x < W - 1) fx = fmin(fx, ident_distance2(c0, c0 + 1, stride, ci));
    if (y > 0)     fy = fmin(fy, ident_distance2(c0, c0 - W, stride, ci));
    if (y < H - 1) fy = fmin(fy, ident_distance2(c0, c0 + W, stride, ci));
    fx = (fx == INFINITY) ? 0.0f : fx;
    fy = (fy == INFINITY) ? 0.0f : fy;
    return sqrt(fmax(fx, fy));
}

/* Whether sqrt(s) (correctly rounded) <= t, deciding on s against t^2 (lo = t^2 (1 - 2^-20),
 * hi = t^2 (1 + 2^-20), square_bounds) and taking the root only between them: below lo the
 * root is at least 2^-21 t under t (beyond any rounding), above hi as far over. NaN s: false. */
inline void square_bounds(float t, float *lo, float *hi)
{
    const float t2 = t * t;
    const int ok = t > 0.0f && t2 >= FLT_MIN && t2 <= FLT_MAX;   /* a normal square */
    *lo = ok ? t2 * (1.0f - 0x1p-20f) : -1.0f;
    *hi = ok ? t2 * (1.0f + 0x1p-20f) : INFINITY;
}
inline int root_le(float s, float t, float lo, float hi)
{
    if (s < lo) return 1;
    if (!(s <= hi)) return 0;
    return sqrt(s) <= t;
}
/* ---- end of stages 1-2 section ---- */

#endif
