"""The determinism checks' inputs and tools, shared by tests/test_determinism.py.

Forced local sizes, prefilled allocations (an output element a kernel forgets to write shows up
as a difference between 0xFF and 0x00 prefills), every stage as a function of a row range, and
a whole-versus-banded pipeline run. To stress them, run that test file under CPU load.
"""
from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path

import numpy as np
import pyopencl as cl


# Local sizes tried: 1-2 item groups (where PoCL 3.1 once miscompiled stage 3), odd shapes and
# the vector-width multiples PoCL's work-group vectoriser prefers.
LOCAL_SIZES = [(1, 1, 1), (2, 1, 1), (3, 5, 1), (16, 1, 1), (8, 4, 1), (64, 2, 1)]


@contextlib.contextmanager
def forced_local_size(local):
    """Every kernel launched with local size None inside the block gets ``local`` instead, the
    global size rounded up to a multiple (every quieten kernel returns for ids past its image)."""
    orig = cl.enqueue_nd_range_kernel

    def launch(queue, kernel, global_size, local_size, *args, **kw):
        if local_size is None and local is not None:
            n = len(global_size)
            loc = tuple(local[:n]) + (1,) * max(0, n - len(local))
            global_size = tuple(-(-g // l) * l for g, l in zip(global_size, loc))
            local_size = loc
        return orig(queue, kernel, global_size, local_size, *args, **kw)

    cl.enqueue_nd_range_kernel = launch
    try:
        yield
    finally:
        cl.enqueue_nd_range_kernel = orig


@contextlib.contextmanager
def prefilled_allocations(device, byte: int):
    """Inside the block ``device.empty`` buffers come filled with ``byte`` (0xFF: every float is
    NaN and every mask 255, an impossible value), so an output element a kernel forgets to
    write shows up as a difference between byte=0xFF and byte=0x00 runs."""
    orig = device.empty

    def empty(nbytes):
        buf = orig(nbytes)
        cl.enqueue_fill_buffer(device.queue, buf, np.uint8(byte), 0, buf.size)
        return buf

    device.empty = empty
    try:
        yield
    finally:
        del device.empty


def _inputs(seed=3, S=5, C=3, H=37, W=45):
    """Adversarial but finite-dominated stage inputs, shared by every stage case."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    values = (10.0 ** rng.uniform(-3, 4, (S, C, H, W))).astype(np.float32)
    values[:, :, 5, 7] *= 1e4                                  # a firefly column in time
    values[2, 1, 9, 11] = np.nan
    values[1, 0, 20, 30] = np.inf
    fwd = np.stack([np.full((S, H, W), 0.61, np.float32) + 0.3 * np.sin(yy / 5),
                    np.full((S, H, W), -0.6912, np.float32) + 0.2 * np.cos(xx / 7)], 1)
    fwd = fwd.astype(np.float32)
    bwd = -fwd
    ident = np.stack([xx * 0.01, yy * 0.01, np.zeros_like(xx)])[None].repeat(S, 0)
    ident = (ident + rng.normal(0, 1e-3, ident.shape)).astype(np.float32)
    present = np.ones(S, bool)
    present[0] = False
    return dict(values=values, fwd=fwd, bwd=bwd, ident=ident, present=present,
                fvalid=np.ones((S, H, W), np.uint8), bvalid=np.ones((S, H, W), np.uint8))


def stage_cases(device, bilinear=True):
    """name -> (function of a row range (y0, y1) returning a tuple of numpy outputs for those
    input rows, rows a crop loses at each cut edge). Every output is per pixel: (..., H, W)."""
    from quieten.stages.backward_vectors import BackwardVectors
    from quieten.stages.acceptance import Acceptance
    from quieten.stages.spatial_filter import SpatialFilter
    from quieten.stages.temporal_blend import TemporalBlend
    from quieten.stages.temporal_gather import GatherOptions, TemporalGather
    d = _inputs()
    cut = lambda a, y0, y1: np.ascontiguousarray(a[..., y0:y1, :])
    bv = BackwardVectors(device, {"ident_mode": "distance", "ident_threshold": 0.05})
    tg = TemporalGather(device, GatherOptions(bilinear=bilinear, ident_threshold=0.05))
    tb = TemporalBlend(device)
    sf = SpatialFilter(device, K=7)
    # stage 3/4 inputs: the gather's output on the whole frame, fixed once
    samples, valid = tg.run(d["values"], d["present"], d["fwd"], d["fvalid"], d["bwd"],
                            d["bvalid"], d["ident"])
    blend, stats = tb.run(samples, valid)
    st = np.stack([np.asarray(f) for f in stats])

    def s1(y0, y1, prefill=None):
        return bv.run(cut(d["fwd"][1], y0, y1), cut(d["ident"][1], y0, y1),
                      cut(d["ident"][2], y0, y1), prefill=prefill)

    def s2(y0, y1, prefill=None):
        return tg.run(cut(d["values"], y0, y1), d["present"], cut(d["fwd"], y0, y1),
                      cut(d["fvalid"], y0, y1), cut(d["bwd"], y0, y1), cut(d["bvalid"], y0, y1),
                      cut(d["ident"], y0, y1), prefill=prefill)

    def s3(y0, y1):
        b, stt = tb.run(cut(samples, y0, y1), cut(valid, y0, y1))
        return (b,) + tuple(np.asarray(f) for f in stt)

    sw = Acceptance(device)

    def s2b(y0, y1):
        return sw.run(cut(samples, y0, y1), cut(valid, y0, y1), ident=cut(d["ident"][2], y0, y1))

    def s4(y0, y1):
        return (sf.run(cut(samples, y0, y1), cut(valid, y0, y1), cut(st, y0, y1),
                       cut(blend, y0, y1)),)

    # halos: stage 1 scatter reach (|F| + R + footprint), stage 2 the chained path, 2b its box
    # (BOX 3) plus the neighbour pair, stage 4 K/2
    return {"backward_vectors": (s1, 4), "temporal_gather": (s2, 6),
            "acceptance": (s2b, 5), "temporal_blend": (s3, 0),
            "spatial_filter": (s4, 3)}


def _same(a, b) -> str | None:
    for i, (x, y) in enumerate(zip(a, b)):
        x, y = np.asarray(x), np.asarray(y)
        bx = x.view(np.uint32) if x.dtype == np.float32 else x
        by = y.view(np.uint32) if y.dtype == np.float32 else y
        if bx.shape != by.shape:
            return f"output {i}: shape {bx.shape} vs {by.shape}"
        diff = np.argwhere(bx != by)
        if len(diff):
            idx = tuple(diff[0])
            return f"output {i}: {len(diff)} element(s) differ, first {idx}: {x[idx]!r} vs {y[idx]!r}"
    return None


def check_pipeline(device, width=512, height=80, read="bilinear") -> list[str]:
    """A pan shot denoised twice whole and once in bands: bit-identical EXRs."""
    from quieten import exr, synthetic
    from quieten.frames import FramePattern
    from quieten.shot.ring import band_halo, device_bytes
    from quieten.shot.run import denoise
    from quieten.settings import Settings
    fails = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        shot = synthetic.make_shot(width, height, 3, camera="pan", spp=8, seed=9,
                                   speed=0.012 * 8192 / width)
        paths = shot.write(tmp, "w.####.exr", reference=False, truth=False)
        common = dict(input=str(paths["noisy"]), ident="Pref", motion="motion", radius=1, read=read)
        outs = {}
        r = None
        for name in ("whole", "whole2", "band"):
            kw = {}
            if name == "band":
                # the smallest bands the halo allows (motion under 2 px): the most cut edges
                rows = 2 * band_halo(r.plan, 2.0) + 9
                if rows >= height:
                    raise ValueError(f"shot of {height} rows too short for bands of {rows}")
                kw["max_device_memory"] = str(max(device_bytes(r.plan, rows), 2 ** 20))
            r = denoise(Settings(output=str(tmp / name / "o.####.exr"), **common, **kw),
                        device=device)
            outs[name] = [exr.read_exr(FramePattern(tmp / name / "o.####.exr").path(f)).get_pass("")
                          for f in (1, 2, 3)]
        for name in ("whole2", "band"):
            for f in range(3):
                why = _same([outs["whole"][f]], [outs[name][f]])
                if why:
                    fails.append(f"pipeline {read} {width}x{height}: {name} vs whole, frame {f + 1}: {why}")
    return fails
