/* Device-side copies and fills of byte ranges (quieten.device.Device.write / copy / fill).
 *
 * Used instead of clEnqueueWriteBuffer/CopyBuffer/FillBuffer where the OpenCL implementation's
 * own bookkeeping needs kernel stores: Oclgrind's --uninitialized plugin re-creates the shadow
 * of a whole buffer on every host write and fill (docs/gpu.md), so a ring slot uploaded at an
 * offset would look unwritten. Here every byte is stored by a kernel, which it tracks exactly.
 * Offsets and counts are in elements of the kernel's type (4-byte words or bytes).
 */
__kernel void copy_words(__global uint *dst, const ulong dst_off,
                         __global const uint *src, const ulong src_off, const ulong n)
{
    size_t i = get_global_id(0);
    if (i < n) dst[dst_off + i] = src[src_off + i];
}

__kernel void copy_bytes(__global uchar *dst, const ulong dst_off,
                         __global const uchar *src, const ulong src_off, const ulong n)
{
    size_t i = get_global_id(0);
    if (i < n) dst[dst_off + i] = src[src_off + i];
}

/* pattern: the pattern's bytes in host order packed little-endian into a uint; psize its length */
__kernel void fill_bytes(__global uchar *dst, const ulong off, const ulong n,
                         const uint pattern, const uint psize)
{
    size_t i = get_global_id(0);
    if (i < n) dst[off + i] = (uchar)(pattern >> (8u * (uint)(i % psize)));
}

__kernel void fill_words(__global uint *dst, const ulong off, const ulong n, const uint pattern)
{
    size_t i = get_global_id(0);
    if (i < n) dst[off + i] = pattern;
}
