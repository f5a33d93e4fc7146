/* Device peak microbenchmarks: FMA throughput, exp throughput, memory bandwidth.
 * Used by scripts/peak.py; each stage's benchmark reports its rate against these.
 *
 * Build options:
 *   VW      vector width of each chain (1, 2, 4, 8, 16): float, float4, float8 ...
 *   CHAINS  independent dependency chains per work-item (1..16): enough of them hide the
 *           FMA/exp latency so that the units, not the dependency, set the rate
 *   EXPF    exp, native_exp or half_exp, for exp_peak
 */
#ifndef VW
#define VW 8
#endif
#ifndef CHAINS
#define CHAINS 8
#endif
#ifndef EXPF
#define EXPF exp
#endif
#ifndef WG_BARRIER
#define WG_BARRIER 0
#endif

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#if VW == 1
typedef float vt;
#else
typedef CAT(float, VW) vt;
#endif

/* Horizontal sum of a vt (for the one store that keeps the work alive). */
inline float hsum(vt v)
{
#if VW == 1
    return v;
#elif VW == 2
    return v.s0 + v.s1;
#elif VW == 4
    return v.s0 + v.s1 + v.s2 + v.s3;
#elif VW == 8
    return v.s0 + v.s1 + v.s2 + v.s3 + v.s4 + v.s5 + v.s6 + v.s7;
#else
    return v.s0 + v.s1 + v.s2 + v.s3 + v.s4 + v.s5 + v.s6 + v.s7 +
           v.s8 + v.s9 + v.sa + v.sb + v.sc + v.sd + v.se + v.sf;
#endif
}

/* 2 * VW * CHAINS * iters flops per work-item. The chains live in a small array whose loops
 * have constant trip counts, so the compiler unrolls them into CHAINS independent registers.
 * a, b are kernel arguments so the recurrence cannot be evaluated at compile time; with a ~ 1
 * the values stay bounded (no denormals, no inf). */
__kernel void fma_peak(__global float *out, const float a, const float b, const int iters)
{
    const float seed = (float)get_global_id(0) * 1e-7f;
    vt x[CHAINS];
#pragma unroll
    for (int k = 0; k < CHAINS; ++k) x[k] = (vt)(seed + (float)k * 1e-3f);
    for (int i = 0; i < iters; ++i) {
#pragma unroll
        for (int k = 0; k < CHAINS; ++k) x[k] = fma(x[k], (vt)(a), (vt)(b));
#if WG_BARRIER
        /* PoCL runs the work-items of a group in a loop around each barrier-free region; a
         * barrier here puts that loop inside this one, where LLVM can vectorise it across
         * work-items (the implicit vectorisation that plain scalar code relies on) */
        barrier(CLK_LOCAL_MEM_FENCE);
#endif
    }
    vt acc = x[0];
#pragma unroll
    for (int k = 1; k < CHAINS; ++k) acc += x[k];
    out[get_global_id(0)] = hsum(acc);
}

/* VW * CHAINS * iters exponentials per work-item: x <- EXPF(-x) converges to 0.567 (the omega
 * constant), so every argument stays in the normal range; the negation is a sign flip. */
__kernel void exp_peak(__global float *out, const int iters)
{
    const float seed = (float)get_global_id(0) * 1e-7f;
    vt x[CHAINS];
#pragma unroll
    for (int k = 0; k < CHAINS; ++k) x[k] = (vt)(seed + (float)k * 1e-2f);
    for (int i = 0; i < iters; ++i) {
#pragma unroll
        for (int k = 0; k < CHAINS; ++k) x[k] = EXPF(-x[k]);
    }
    vt acc = x[0];
#pragma unroll
    for (int k = 1; k < CHAINS; ++k) acc += x[k];
    out[get_global_id(0)] = hsum(acc);
}

/* Accuracy probe: the three exp flavours on the same arguments, compared on the host. */
__kernel void exp_values(__global const float *x, __global float *e, __global float *ne,
                         __global float *he)
{
    size_t i = get_global_id(0);
    e[i] = exp(x[i]);
    ne[i] = native_exp(x[i]);
    he[i] = half_exp(x[i]);
}

/* Bandwidth kernels move vectors of MW floats (4 or 16; 16 floats = one 64-byte cache line). */
#ifndef MW
#define MW 16
#endif
typedef CAT(float, MW) mt;

/* STREAM-style copy: each work-item moves one mt (4 * MW bytes read, as many written). */
__kernel void copy_mem(__global const mt *src, __global mt *dst)
{
    size_t i = get_global_id(0);
    dst[i] = src[i];
}

/* Read-only bandwidth: each work-item sums PER consecutive mt vectors. Contiguous runs per
 * work-item suit a CPU (PoCL runs a work-item's loop to the end before the next work-item, so a
 * strided pattern touches PER distant lines per work-item: 3-6x slower on PoCL);
 * STRIDED=1 selects the GPU-friendly pattern (neighbouring work-items on neighbouring
 * addresses at every step). A wide accumulator keeps the add latency off the critical path. */
#ifndef STRIDED
#define STRIDED 0
#endif
__kernel void read_mem(__global const mt *src, __global float *out, const int per)
{
    size_t g = get_global_id(0), n = get_global_size(0);
    mt acc = (mt)(0.0f);
    for (int k = 0; k < per; ++k)
        acc += STRIDED ? src[g + (size_t)k * n] : src[g * (size_t)per + k];
#if MW == 16
    float4 s = (acc.s0123 + acc.s4567) + (acc.s89ab + acc.scdef);
#else
    float4 s = acc;
#endif
    out[g] = s.x + s.y + s.z + s.w;
}
