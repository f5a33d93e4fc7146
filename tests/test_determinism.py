"""Same input, same bits: reruns, output-buffer prefill, work-group size, crops/bands, pipeline.

The tools (forced local sizes, prefilled allocations, the stage cases) live in
tests/determinism_cases.py; run this file under CPU load to stress them.
"""

import numpy as np
import pytest

import determinism_cases as ds

H = 37
STAGES = ["backward_vectors", "temporal_gather", "acceptance", "temporal_blend", "spatial_filter"]


@pytest.fixture(scope="module", params=[False, True], ids=["nearest", "bilinear"])
def cases(request, device):
    return request.param, ds.stage_cases(device, bilinear=request.param)


def _assert_same(a, b, what):
    why = ds._same(a, b)
    assert why is None, f"{what}: {why}"


@pytest.mark.parametrize("stage", STAGES)
def test_rerun_is_bit_identical(cases, stage):
    fn, _ = cases[1][stage]
    _assert_same(fn(0, H), fn(0, H), f"{stage} rerun")


@pytest.mark.parametrize("stage", ["backward_vectors", "temporal_gather"])
def test_wrapper_prefill_nan_equals_zero(cases, stage):
    # stages 1-2 offer run(prefill=): every output element must be written
    fn, _ = cases[1][stage]
    _assert_same(fn(0, H, prefill=np.nan), fn(0, H, prefill=0.0), f"{stage} prefill")


@pytest.mark.parametrize("stage", STAGES)
def test_device_buffers_prefilled_nan_equal_zeros(cases, device, stage):
    # every buffer the wrapper allocates (outputs and scratch) starts as 0xFF bytes (NaN) or 0
    fn, _ = cases[1][stage]
    with ds.prefilled_allocations(device, 0xFF):
        nan = fn(0, H)
    with ds.prefilled_allocations(device, 0x00):
        zero = fn(0, H)
    _assert_same(nan, zero, f"{stage} NaN vs zero prefill")


@pytest.mark.parametrize("stage", STAGES)
def test_independent_of_work_group_size(cases, stage):
    fn, _ = cases[1][stage]
    base = fn(0, H)
    for loc in ds.LOCAL_SIZES:
        with ds.forced_local_size(loc):
            _assert_same(base, fn(0, H), f"{stage} local size {loc}")


@pytest.mark.parametrize("stage", STAGES)
def test_crop_rows_equal_whole_frame_rows(cases, stage):
    # what banding relies on: the rows of a crop away from its cut edges equal the whole frame's
    bilinear, table = cases
    fn, halo = table[stage]
    y0, y1 = 9, 30
    whole, part = fn(0, H), fn(y0, y1)
    inner = slice(halo, (y1 - y0) - halo)
    _assert_same([np.asarray(w)[..., y0:y1, :][..., inner, :] for w in whole],
                 [np.asarray(p)[..., inner, :] for p in part], f"{stage} crop")


def test_forced_local_size_really_changes_the_launch(device):
    # guards the harness: a kernel reporting get_local_size(0) sees the forced size
    import pyopencl as cl
    prog = cl.Program(device.context, """
        __kernel void ls(__global int *o) { o[get_global_id(0)] = (int)get_local_size(0); }""").build()
    out = np.zeros(8, np.int32)
    buf = device.to_device(out)
    with ds.forced_local_size((2, 1, 1)):
        k = cl.Kernel(prog, "ls")
        k.set_args(buf)
        cl.enqueue_nd_range_kernel(device.queue, k, (8,), None)
    cl.enqueue_copy(device.queue, out, buf)
    assert (out == 2).all()


@pytest.mark.parametrize("read", ["nearest", "bilinear"])
def test_pipeline_two_runs_and_bands_are_bit_identical(device, read):
    # bilinear too since stage 2 traces offsets from the start pixel (band-independent rounding)
    fails = ds.check_pipeline(device, width=384, height=120, read=read)
    assert not fails, "\n".join(fails)
