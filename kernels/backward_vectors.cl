#include "common.h"
/* Stage 1: backward vectors from forward vectors (docs/algorithm.md, stage 1).
 *
 * Every pixel q of frame t-1 becomes a point s = q + F_{t-1}(q) in frame t carrying -F_{t-1}(q).
 * Points are binned by their nearest pixel on a grid that extends the image by a margin
 * M = floor(R + 0.5) bins on every side (a point within R of any image pixel lands in it).
 * Deterministic counting sort: count (int atomics) -> prefix sum -> fill (int atomics) -> sort
 * every bin by source index, so the gather below sums in an order fixed by the data alone.
 * Pixel p of frame t then takes the Franke-Nielson weighted mean w = ((R-d)+ / (R d))^2 of the
 * points within R whose identifier matches p's; none gives an invalid (hole) pixel.
 *
 * Defines: IDENT_MODE (IDENT_NONE/DISTANCE/EXACT).
 */
#ifndef IDENT_MODE
#define IDENT_MODE IDENT_NONE
#endif

/* Distances below this count as this, so the weight stays finite in float32 (<= 1e8): points
 * that close to a pixel centre are, for the average, at the centre. Mirrored in the reference. */
#define BV_DMIN 1e-4f

/* Translation invariance: positions are never formed in absolute float coordinates. A point is
 * its source pixel (qx, qy) (exact ints) plus its vector; its bin is (qx, qy) + round(F) and its
 * offset to a pixel (x, y) is (float)(qx - x) + F. Rounding then depends on the vector and the
 * integer offset only, so a frame processed in bands (other y origin) or on a crop gives the
 * same bits as the whole frame ((qy + fy) - y rounds differently at qy = 14 than at qy = 7). */

/* The vector of source pixel q, or 0 when it is unusable (masked, NaN/Inf, absurd). */
inline int bv_point(__global const float *fwd, __global const uchar *fvalid, int has_fvalid,
                    int q, int H, int W, float max_motion, float *fx, float *fy)
{
    size_t n = (size_t)H * (size_t)W;
    float vx = fwd[q], vy = fwd[n + (size_t)q];
    if (has_fvalid && !fvalid[q]) return 0;
    if (!finite_f(vx) || !finite_f(vy) || fabs(vx) > max_motion || fabs(vy) > max_motion) return 0;
    *fx = vx;
    *fy = vy;
    return 1;
}

/* Bin of the point of pixel q moved by (fx, fy) (grid coordinates, margin included), or 0 when it
 * is outside the grid. The bound test is done in float so that far-off points never overflow. */
inline int bv_bin(int q, float fx, float fy, int H, int W, int M, int *bx, int *by)
{
    int qy = q / W, qx = q - qy * W;  /* not q % W beside q / W: see bv_gather */
    float gx = (float)qx + floor(fx + 0.5f), gy = (float)qy + floor(fy + 0.5f);
    if (!(gx >= (float)(-M) && gx <= (float)(W - 1 + M) && gy >= (float)(-M) && gy <= (float)(H - 1 + M)))
        return 0;
    *bx = (int)gx + M;
    *by = (int)gy + M;
    return 1;
}

__kernel void bv_count(__global const float *fwd, __global const uchar *fvalid, const int has_fvalid,
                       const int H, const int W, const int M, const float max_motion,
                       __global int *counts, __global int *pt_bin)
{
    int q = get_global_id(0);
    if (q >= H * W) return;
    float fx, fy;
    int bx, by, bin = -1;
    if (bv_point(fwd, fvalid, has_fvalid, q, H, W, max_motion, &fx, &fy) && bv_bin(q, fx, fy, H, W, M, &bx, &by)) {
        bin = by * (W + 2 * M) + bx;
        atomic_inc(&counts[bin]);
    }
    pt_bin[q] = bin;
}

/* Exclusive prefix sum, first level: one work-item per grid row. */
__kernel void bv_scan_rows(__global const int *counts, __global int *offsets, __global int *row_total,
                           const int GW, const int GH)
{
    int row = get_global_id(0);
    if (row >= GH) return;
    int acc = 0;
    for (int i = 0; i < GW; ++i) {
        offsets[row * GW + i] = acc;
        acc += counts[row * GW + i];
    }
    row_total[row] = acc;
}

/* Second level: a single work-item scans the row totals (GH is small). */
__kernel void bv_scan_total(__global const int *row_total, __global int *row_base, const int GH)
{
    if (get_global_id(0) != 0) return;
    int acc = 0;
    for (int i = 0; i < GH; ++i) {
        row_base[i] = acc;
        acc += row_total[i];
    }
}

__kernel void bv_fill(__global const int *pt_bin, __global const int *offsets, __global const int *row_base,
                      __global int *cursor, __global int *entries, const int GW, const int N)
{
    int q = get_global_id(0);
    if (q >= N) return;
    int bin = pt_bin[q];
    if (bin < 0) return;
    int slot = atomic_inc(&cursor[bin]);  /* arbitrary order here; bv_sort makes it canonical */
    entries[row_base[bin / GW] + offsets[bin] + slot] = q;
}

inline void bv_sift_down(__global int *a, int root, int n)
{
    for (;;) {
        int child = 2 * root + 1;
        if (child >= n) return;
        if (child + 1 < n && a[child + 1] > a[child]) child++;
        if (a[root] >= a[child]) return;
        int t = a[root]; a[root] = a[child]; a[child] = t;
        root = child;
    }
}

/* Sort one bin's source indices ascending: insertion sort for the usual handful, heapsort when
 * many points converge on one pixel (a zoom-out), so the worst case stays n log n. */
__kernel void bv_sort(__global const int *counts, __global const int *offsets, __global const int *row_base,
                      __global int *entries, const int GW, const int GH)
{
    int bx = get_global_id(0), by = get_global_id(1);
    if (bx >= GW || by >= GH) return;
    int bin = by * GW + bx;
    int n = counts[bin];
    if (n < 2) return;
    __global int *a = entries + row_base[by] + offsets[bin];
    if (n <= 32) {
        for (int i = 1; i < n; ++i) {
            int v = a[i], j = i - 1;
            while (j >= 0 && a[j] > v) { a[j + 1] = a[j]; --j; }
            a[j + 1] = v;
        }
        return;
    }
    for (int i = n / 2 - 1; i >= 0; --i) bv_sift_down(a, i, n);
    for (int end = n - 1; end > 0; --end) {
        int t = a[0]; a[0] = a[end]; a[end] = t;
        bv_sift_down(a, 0, end);
    }
}

__kernel void bv_gather(__global const float *fwd, __global const float *ident_prev,
                        __global const float *ident_cur,
                        __global const int *counts, __global const int *offsets,
                        __global const int *row_base, __global const int *entries,
                        __global float *backward, __global uchar *valid,
                        const int H, const int W, const int M, const int CI, const float R,
                        const float thr_abs, const float thr_rel)
{
    int x = get_global_id(0), y = get_global_id(1);
    if (x >= W || y >= H) return;
    size_t n = (size_t)H * (size_t)W;
    int GW = W + 2 * M;
    float thr = 0.0f;
#if IDENT_MODE == IDENT_DISTANCE
    thr = thr_abs + (thr_rel != 0.0f ? thr_rel * ident_footprint(ident_cur, x, y, H, W, CI) : 0.0f);
    float thr_lo, thr_hi;
    square_bounds(thr, &thr_lo, &thr_hi);
#endif
    /* square roots only where a decision needs them (within 2^-20 of the bound: common.h
     * root_le); the weight takes d itself */
    float r_lo, r_hi;
    square_bounds(R, &r_lo, &r_hi);
    float sw = 0.0f, swx = 0.0f, swy = 0.0f;
    for (int dy = -M; dy <= M; ++dy) {
        int by = y + M + dy;  /* always inside the grid: the margin is M */
        for (int dx = -M; dx <= M; ++dx) {
            int bx = x + M + dx;
            int bin = by * GW + bx;
            int cnt = counts[bin];
            __global const int *e = entries + row_base[by] + offsets[bin];
            for (int i = 0; i < cnt; ++i) {
                int q = e[i];
                float fx = fwd[q], fy = fwd[n + (size_t)q];
                /* q's row and column as q / W and q - row W: a '%' beside the '/' is fused by
                 * clang into a form with LLVM's 'freeze', which Oclgrind cannot run (docs/gpu.md) */
                int qy = q / W, qx = q - qy * W;
                float ex = (float)(qx - x) + fx;  /* exact int offset first: see bv_point */
                float ey = (float)(qy - y) + fy;
                float d2 = ex * ex + ey * ey;
                if (!(d2 <= r_hi)) continue;   /* sqrt(d2) > R */
                float d = sqrt(d2);
                if (!(d < R)) continue;
#if IDENT_MODE == IDENT_DISTANCE
                float di2 = ident_distance2(ident_prev + q, ident_cur + (size_t)y * W + x, n, CI);
                if (!root_le(di2, thr, thr_lo, thr_hi)) continue;
#elif IDENT_MODE == IDENT_EXACT
                float di = ident_distance(ident_prev + q, ident_cur + (size_t)y * W + x, n, CI, IDENT_MODE);
                if (!(di <= thr)) continue;
#endif
                float t = (R - d) / (R * fmax(d, BV_DMIN));
                float w = t * t;
                sw += w;
                swx += w * fx;
                swy += w * fy;
            }
        }
    }
    size_t p = (size_t)y * W + x;
    if (sw > 0.0f) {
        backward[p] = -swx / sw;
        backward[n + p] = -swy / sw;
        valid[p] = 1;
    } else {
        backward[p] = 0.0f;
        backward[n + p] = 0.0f;
        valid[p] = 0;
    }
}
