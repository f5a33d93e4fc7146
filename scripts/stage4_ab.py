#!/usr/bin/env python3
"""Stage 4 (the NLM filter) built from two kernel sources, timed interleaved in one process on
scripts/speed.py's bench frame: the ratio of two variants that the shared machine's drift
(often 25 % between minutes) would hide across runs.

    git show HEAD~1:kernels/nlm_filter.cl > /tmp/old.cl
    python scripts/stage4_ab.py /tmp/old.cl kernels/nlm_filter.cl --rounds 7
    python scripts/stage4_ab.py kernels/nlm_filter.cl kernels/nlm_filter.cl --patch-b 1
    python scripts/stage4_ab.py kernels/nlm_filter.cl kernels/nlm_filter.cl --vw-a 8 --vw-b 16

The bench (1920x1080 by default, r = 2, albedo and normal guides) runs stages 1-3 once; what they
hand stage 4 is captured, and each variant reruns stage 4 on it (quieten.stages.nlm_filter with
the variant's source in place of kernels/nlm_filter.cl; both must take the host's arguments).
Prints the largest output difference between the two and each variant's median and minimum
wall seconds (enqueue to finish) over --rounds, alternating A and B.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import speed  # noqa: E402


def capture(device, h: int, w: int) -> dict:
    """What stage 4 receives for one bench frame: blend, stats, guides and their constants."""
    bench = speed.Bench(device, h, w, 2, 7, "nearest")
    bench.frame(2)
    got = bench.win.stage4_inputs(bench.plan.passes[0].name)
    return {"st": got["stats"], "b": got["blend"], "g": got["guides"],
            "scale": got["guide_scale"], "feats": got["guide_features"]}


def variant(device, source: str, **knobs):
    """An NLMFilter whose programs are built from ``source`` (includes resolved as for the
    shipped file), on a view of ``device`` with its own program table (Device.with_sources)."""
    from quieten.stages import nlm_filter as nf
    return nf.NLMFilter(device.with_sources({"nlm_filter.cl": source}), **knobs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("a", type=Path, help="kernel source of variant A")
    ap.add_argument("b", type=Path, help="kernel source of variant B")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--patch-b", type=int, help="variant B's patch radius (default: A's)")
    ap.add_argument("--search-b", type=int, help="variant B's search radius (default: A's)")
    ap.add_argument("--vw-a", type=int, help="variant A's lanes per work-item (default: the device's)")
    ap.add_argument("--vw-b", type=int, help="variant B's lanes per work-item (default: A's)")
    a = ap.parse_args(argv)
    from quieten.device import Device
    device = Device(profiling=True)
    cap = capture(device, a.height, a.width)
    C, H, W = cap["b"].shape
    bufs = (device.to_device(cap["st"]), device.to_device(cap["b"]), device.empty(4 * C * H * W))
    guides = device.to_device(cap["g"])
    vw_a = a.vw_a or device.shape.vector_width
    kb = {k: v for k, v in (("patch", a.patch_b), ("search", a.search_b)) if v is not None}
    filters = [variant(device, a.a.read_text(), vector_width=vw_a),
               variant(device, a.b.read_text(), vector_width=a.vw_b or vw_a, **kb)]

    def run(f):
        ev = f.enqueue(*bufs, (C, H, W), guides=guides, guide_scale=cap["scale"],
                       guide_features=cap["feats"])
        ev.wait()
        device.queue.finish()

    outs = []
    for f in filters:            # builds, first touch; the outputs to compare
        run(f)
        outs.append(device.read(bufs[2], (C, H, W)))
    diff = float(np.nanmax(np.abs(outs[0] - outs[1]))) if outs[0].size else 0.0
    print(f"{W}x{H}: largest |A - B| {diff:.3g} (largest |A| {float(np.nanmax(np.abs(outs[0]))):.3g})")
    times = [[], []]
    for _ in range(a.rounds):
        for i, f in enumerate(filters):
            t0 = time.perf_counter()
            run(f)
            times[i].append(time.perf_counter() - t0)
    for name, ts in zip((a.a, a.b), times):
        print(f"{name}: median {statistics.median(ts):.3f} s, min {min(ts):.3f} s, "
              f"runs {' '.join(f'{t:.3f}' for t in ts)}")
    print(f"B / A (medians): {statistics.median(times[1]) / statistics.median(times[0]):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
