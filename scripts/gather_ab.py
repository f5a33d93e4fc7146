#!/usr/bin/env python3
"""Stage 2's kernel against another revision's, in one process: --hidden-frames 0 and 1 of this
tree against BASE's kernels/temporal_gather.cl (default main), interleaved rounds, medians.

    python scripts/gather_ab.py --rounds 21            # 1920x1080, r = 2, RGB, nearest reads

The case: a 1.3, 0.4 px/frame pan with a Pref ramp that follows it and a 1 px "fence" every 10 px
(an identifier 5 units off), so that chains are rejected and carried. BASE's kernel is launched
with the arguments it had before --hidden-frames (the two last ones dropped). Prints each
median and its ratio to BASE's, with the load average.
"""
from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time

import numpy as np
import pyopencl as cl

from quieten.device import Device
from quieten.stages.temporal_gather import TemporalGather

H, W, S, C = 1080, 1920, 5, 3


def inputs(dev):
    """Device buffers of the case (module doc)."""
    rng = np.random.default_rng(1)
    fw = np.empty((S, 2, H, W), np.float32)
    fw[:, 0], fw[:, 1] = 1.3, 0.4
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    ident = np.stack([xx * 0.01, yy * 0.01, np.zeros_like(xx)])[None].repeat(S, 0)
    ident -= (np.arange(S, dtype=np.float32)[:, None, None, None]
              * np.array([0.013, 0.004, 0.0], np.float32)[None, :, None, None])
    ident[:, 0, :, ::10] += 5.0
    up = lambda a: dev.to_device(np.ascontiguousarray(a))
    return dict(values=up(rng.random((S, C, H, W)).astype(np.float32)),
                slots=up(np.arange(S, dtype=np.int32)), fw=up(fw), bw=up(-fw), ident=up(ident),
                samples=dev.empty(S * C * H * W * 4), valid=dev.empty(S * H * W),
                score=dev.empty(S * H * W * 4))


def base_launcher(dev, source: str, b: dict, vw: int):
    """A launch of the base revision's kernel (its argument list before --hidden-frames)."""
    base = dev.with_sources({"temporal_gather.cl": source})
    k = base.kernel(base.program("temporal_gather.cl", {"BILINEAR": 0, "IDENT_MODE": "IDENT_DISTANCE",
                                                        "VW": vw}), "temporal_gather")
    d = dev.empty(4)
    i32 = np.int32
    args = (b["values"], b["slots"], b["fw"], d, b["bw"], d, b["ident"], b["samples"], b["valid"],
            b["score"], i32(H), i32(W), i32(C), i32(3), i32((S - 1) // 2), i32(1), i32(0), i32(1),
            i32(0), i32(1), np.float32(0.05), np.float32(0.5))
    glob, local = dev.lanes_ndrange(W, vw, H)

    def launch():
        k.set_args(*args)
        return cl.enqueue_nd_range_kernel(base.queue, k, glob, local)
    return launch


def launcher(dev, b: dict, hidden: int):
    g = TemporalGather(dev, {"hidden": hidden})
    return lambda: g.enqueue(b["values"], b["slots"], b["fw"], None, b["bw"], None, b["ident"],
                             b["samples"], b["valid"], S=S, C=C, H=H, W=W, CI=3, score=b["score"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=11, help="rounds (the first is dropped)")
    ap.add_argument("--base", default="main", help="git revision of the base kernel")
    a = ap.parse_args(argv)
    source = subprocess.run(["git", "show", f"{a.base}:kernels/temporal_gather.cl"],
                            capture_output=True, text=True, check=True).stdout
    dev = Device()
    b = inputs(dev)
    runs = {a.base: base_launcher(dev, source, b, dev.shape.vector_width),
            "hidden 0": launcher(dev, b, 0), "hidden 1": launcher(dev, b, 1)}
    times = {k: [] for k in runs}
    for _ in range(a.rounds):
        for name, launch in runs.items():
            dev.queue.finish()
            t0 = time.perf_counter()
            launch().wait()
            times[name].append(time.perf_counter() - t0)
    print("load average", " ".join(open("/proc/loadavg").read().split()[:3]))
    med = {k: statistics.median(v[1:]) for k, v in times.items()}
    for k, v in med.items():
        print(f"{k}: median {v * 1e3:.1f} ms over {a.rounds - 1} rounds, x{v / med[a.base]:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
