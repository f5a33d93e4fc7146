/* Lanes: the one body of each normal-mode kernel (stages 2b, 3 and 4), written once for every
 * width. A work-item takes VW x-adjacent pixels of a row, x = VW * get_global_id(0) .. + VW - 1,
 * as floatN / intN values: VW = 16 (or 2, 4, 8) gives floatVW / intVW, because PoCL's CPU device
 * leaves per-work-item loops scalar and packs explicit vector types (docs/benchmarks.md, "Stage
 * speed against peak"); VW = 1 gives float / int, the same body as a scalar kernel (one pixel per
 * work-item). Include after defining VW. The last work-item of a row has lanes past its end:
 * loads give them the clamped pixel or 0 (as named), stores skip them.
 *
 * Masks are intN, true lanes nonzero: -1 (all bits) for vectors, as OpenCL's vector comparisons
 * give, and 1 for VW = 1, as its scalar comparisons give. So that one body serves both, masks
 * are combined only with & and |, negated with (m == 0), tested with lanes_any(m) and
 * lanes_all(m) and counted with lanes_one(m) (1 where true); LANES_TRUE is the true mask;
 * select(a, b, m) picks b where m is true for either. */
#ifndef QUIETEN_LANES_H
#define QUIETEN_LANES_H
#ifndef VW
#error "VW (lanes per work-item) must be defined before lanes.h"
#endif

#if VW == 1
#define floatN float
#define intN int
#define convert_floatN convert_float
#define convert_intN convert_int
#define as_floatN as_float
#define as_intN as_int

inline float lanes_clamped(__global const float *p, int x, int W) { return p[clamp_index(x, W)]; }
inline float lanes_or_zero(__global const float *p, int x, int W)
{
    return (x >= 0 && x < W) ? p[x] : 0.0f;
}
inline int lanes_mask_clamped(__global const uchar *p, int x, int W)
{
    return p[clamp_index(x, W)] != 0;
}
inline int lanes_mask_or_zero(__global const uchar *p, int x, int W)
{
    return x >= 0 && x < W && p[x] != 0;
}
inline void lanes_store(__global float *p, int x, int W, float v) { if (x < W) p[x] = v; }
inline void lanes_store_mask(__global uchar *p, int x, int W, int m)
{
    if (x < W) p[x] = (uchar)(m != 0);
}
inline float lanes_from_array(const float *a) { return a[0]; }
/* Pixels x .. x + VW - 1 of row p where all of them lie on the row: a plain load. */
#define lanes_load(p, x) ((p)[x])
#define lanes_mask_load(p, x) ((p)[x] != 0)
/* lane l holds l */
inline int lanes_iota(void) { return 0; }
#define LANES_TRUE 1
#define lanes_any(m) ((m) != 0)
#define lanes_all(m) ((m) != 0)
#define lanes_one(m) (m)
#define lanes_finite(v) finite_f(v)

#else /* VW > 1 */
#define LANES_CAT_(a, b) a##b
#define LANES_CAT(a, b) LANES_CAT_(a, b)
#define floatN LANES_CAT(float, VW)
#define intN LANES_CAT(int, VW)
#define ucharN LANES_CAT(uchar, VW)
#define vloadN LANES_CAT(vload, VW)
#define vstoreN LANES_CAT(vstore, VW)
#define convert_intN LANES_CAT(convert_int, VW)
#define convert_floatN LANES_CAT(convert_float, VW)
#define convert_ucharN LANES_CAT(convert_uchar, VW)
#define as_floatN LANES_CAT(as_float, VW)
#define as_intN LANES_CAT(as_int, VW)

/* Pixels x .. x + VW - 1 of row p; lanes off the row read the nearest pixel of the row. */
inline floatN lanes_clamped(__global const float *p, int x, int W)
{
    if (x >= 0 && x + VW - 1 < W) return vloadN(0, p + x);
    float v[VW];
    for (int l = 0; l < VW; ++l) v[l] = p[clamp_index(x + l, W)];
    return vloadN(0, v);
}

/* The same, lanes off the row read 0. */
inline floatN lanes_or_zero(__global const float *p, int x, int W)
{
    if (x >= 0 && x + VW - 1 < W) return vloadN(0, p + x);
    float v[VW];
    for (int l = 0; l < VW; ++l) v[l] = (x + l >= 0 && x + l < W) ? p[x + l] : 0.0f;
    return vloadN(0, v);
}

/* Byte masks as lanes: -1 where non-zero; off the row: the nearest byte / false. */
inline intN lanes_mask_clamped(__global const uchar *p, int x, int W)
{
    if (x >= 0 && x + VW - 1 < W) return convert_intN(vloadN(0, p + x)) != 0;
    int v[VW];
    for (int l = 0; l < VW; ++l) v[l] = p[clamp_index(x + l, W)] != 0 ? -1 : 0;
    return vloadN(0, v);
}

inline intN lanes_mask_or_zero(__global const uchar *p, int x, int W)
{
    if (x >= 0 && x + VW - 1 < W) return convert_intN(vloadN(0, p + x)) != 0;
    int v[VW];
    for (int l = 0; l < VW; ++l) v[l] = (x + l >= 0 && x + l < W && p[x + l]) ? -1 : 0;
    return vloadN(0, v);
}

/* Store the lanes that lie on the row (x >= 0). */
inline void lanes_store(__global float *p, int x, int W, floatN v)
{
    if (x + VW - 1 < W) { vstoreN(v, 0, p + x); return; }
    float t[VW];
    vstoreN(v, 0, t);
    for (int l = 0; l < VW && x + l < W; ++l) p[x + l] = t[l];
}

/* Store a mask as bytes 1 / 0. */
inline void lanes_store_mask(__global uchar *p, int x, int W, intN m)
{
    const ucharN b = convert_ucharN(m & 1);
    if (x + VW - 1 < W) { vstoreN(b, 0, p + x); return; }
    uchar t[VW];
    vstoreN(b, 0, t);
    for (int l = 0; l < VW && x + l < W; ++l) p[x + l] = t[l];
}

/* Pixels x .. x + VW - 1 of row p where all of them lie on the row: a plain load (a kernel
 * that tests once per work-item whether its reads stay on the row and then loads with this:
 * a test in every load, as in lanes_clamped, had LLVM assemble loads from 2-float pieces). */
#define lanes_load(p, x) vloadN(0, (p) + (x))
#define lanes_mask_load(p, x) (convert_intN(vloadN(0, (p) + (x))) != 0)

/* VW floats of a private array as lanes. */
inline floatN lanes_from_array(const float *a) { return vloadN(0, a); }

/* lane l holds l */
inline intN lanes_iota(void)
{
    int v[VW];
    for (int l = 0; l < VW; ++l) v[l] = l;
    return vloadN(0, v);
}

#define LANES_TRUE (-1)
/* any lane true: the lanes OR-ed without a branch, then a sign test (PoCL's any() tested the
 * lanes one by one with a branch each) */
inline int lanes_any(intN m)
{
    int v[VW], r = 0;
    vstoreN(m, 0, v);
    for (int l = 0; l < VW; ++l) r |= v[l];
    return r < 0;
}
/* every lane true: the lanes AND-ed without a branch (as lanes_any; PoCL's all() tested them
 * pair by pair with a branch each) */
inline int lanes_all(intN m)
{
    int v[VW], r = -1;
    vstoreN(m, 0, v);
    for (int l = 0; l < VW; ++l) r &= v[l];
    return r < 0;
}
#define lanes_one(m) (-(m))
/* finite_f on lanes (written without isfinite() for the reason given there). */
inline intN lanes_finite(floatN v) { return (v == v) & (fabs(v) <= FLT_MAX); }
#endif

/* ident_footprint (common.h) of the lanes' pixels: the same operations per lane (so the same
 * bits: minima and maximum of the squared distances, one square root), the neighbours read as
 * lanes. Lanes past the row's end get a value they never use. */
inline floatN lanes_ident_distance2(const floatN *a, const floatN *b, int n)
{
    floatN s = (floatN)(0.0f);
    for (int c = 0; c < n; ++c) {
        const floatN d = a[c] - b[c];
        s += d * d;
    }
    return select((floatN)(NAN), s, lanes_finite(s));
}

inline floatN lanes_ident_footprint(__global const float *img, int x, int y, int H, int W, int ci)
{
    const size_t stride = (size_t)H * (size_t)W;
    const int n = ci < 3 ? ci : 3;
    floatN c0[3], nb[3];
    __global const float *row = img + (size_t)y * W;
    for (int c = 0; c < n; ++c) c0[c] = lanes_clamped(row + c * stride, x, W);
    const intN xl = x + lanes_iota();
    floatN fx = (floatN)(INFINITY), fy = (floatN)(INFINITY);
    for (int c = 0; c < n; ++c) nb[c] = lanes_clamped(row + c * stride, x - 1, W);
    fx = select(fx, fmin(fx, lanes_ident_distance2(c0, nb, n)), xl > 0);
    for (int c = 0; c < n; ++c) nb[c] = lanes_clamped(row + c * stride, x + 1, W);
    fx = select(fx, fmin(fx, lanes_ident_distance2(c0, nb, n)), xl < W - 1);
    if (y > 0) {
        for (int c = 0; c < n; ++c) nb[c] = lanes_clamped(row - W + c * stride, x, W);
        fy = fmin(fy, lanes_ident_distance2(c0, nb, n));
    }
    if (y < H - 1) {
        for (int c = 0; c < n; ++c) nb[c] = lanes_clamped(row + W + c * stride, x, W);
        fy = fmin(fy, lanes_ident_distance2(c0, nb, n));
    }
    fx = select(fx, (floatN)(0.0f), fx == INFINITY);
    fy = select(fy, (floatN)(0.0f), fy == INFINITY);
    return sqrt(fmax(fx, fy));
}

#endif
