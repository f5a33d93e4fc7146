#!/usr/bin/env python3
"""Stage 2b (the acceptance weights) at a git revision against the working tree, timed
interleaved in one process on a 1080p window: the ratio of two versions that the shared
machine's drift (often 25 % between minutes) would hide across runs.

    python scripts/acceptance_ab.py --base 921e02c --rounds 9
    python scripts/acceptance_ab.py --base HEAD~1 --width 960 --height 540

The window is S = 5 lognormal RGB samples around a common image, with a region slot 1 shows 5x
brighter (rejected), a NaN, 10 % of the samples masked, registration scores and a Pref-like
identifier. The base's host module (host/stages/acceptance.py) and kernel
(kernels/acceptance.cl) are read with `git show`, the kernel's includes from the working tree.
Prints, per output, the share of equal bits and the largest difference, then each version's
median wall seconds (enqueue to finish) over --rounds, alternating the two.
"""
from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def git_show(rev: str, path: str) -> str:
    return subprocess.run(["git", "show", f"{rev}:{path}"], cwd=ROOT, check=True,
                          capture_output=True, text=True).stdout


def base_class(device, rev: str):
    """The base revision's Acceptance, its kernels built from the base's acceptance.cl."""
    with tempfile.NamedTemporaryFile("w", suffix=".py", delete=False) as f:
        f.write(git_show(rev, "host/stages/acceptance.py"))
    spec = importlib.util.spec_from_file_location("acceptance_base", f.name)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    source = git_show(rev, "kernels/acceptance.cl")
    base_device = device.with_sources({"acceptance.cl": source})  # the working tree's includes
    return lambda dev, **kw: mod.Acceptance(base_device, **kw)


def window(H: int, W: int, S: int = 5, C: int = 3):
    rng = np.random.default_rng(1)
    base = rng.lognormal(0, 1, (1, C, H, W)).astype(np.float32)
    x = (base * rng.lognormal(0, 0.3, (S, C, H, W))).astype(np.float32)
    x[1, :, H // 10:H // 5, W // 6:W // 5] *= 5.0          # a region slot 1 gets wrong
    x[0, 0, 5, 7] = np.nan
    valid = (rng.random((S, H, W)) > 0.1).astype(np.uint8)
    valid[S // 2] = 1
    score = rng.random((S, H, W)).astype(np.float32) * 0.01
    ident = rng.random((3, H, W)).astype(np.float32)
    return x, valid, score, ident


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", required=True, help="git revision to compare against")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    a = ap.parse_args(argv)
    from quieten.device import Device
    from quieten.stages.acceptance import Acceptance
    dev = Device(profiling=True)
    x, valid, score, ident = window(a.height, a.width)
    S, C, H, W = x.shape
    vw = dev.shape.vector_width
    stages = [base_class(dev, a.base)(dev, vector_width=vw), Acceptance(dev, vector_width=vw)]
    bufs = [dev.to_device(v) for v in (x, valid, score, ident)]
    shapes = ((S, H, W), (C, H, W), (C, H, W), (H, W))
    outs = [[dev.empty(4 * int(np.prod(s))) for s in shapes] for _ in stages]

    def run(i):
        stages[i].enqueue(bufs[0], bufs[1], *outs[i], S=S, C=C, H=H, W=W, score=bufs[2],
                          ident=bufs[3], ident_slot=0, CI=3)
        dev.queue.finish()

    run(0)
    run(1)
    print(f"{a.base} against the working tree, {W}x{H}, S={S}, C={C}, {vw} lanes")
    for name, s, o0, o1 in zip(("weights", "centre", "noise_var", "conf"), shapes, *outs):
        p, q = dev.read(o0, s), dev.read(o1, s)
        fin = np.isfinite(p) & np.isfinite(q)
        rel = np.abs(p[fin] - q[fin]) / np.maximum(np.abs(p[fin]), np.finfo(np.float32).tiny)
        print(f"  {name:9s} equal bits {np.mean(p.view(np.uint32) == q.view(np.uint32)):.4f}, "
              f"largest |d| {np.abs(p[fin] - q[fin]).max(initial=0):.3g}, "
              f"relative {rel.max(initial=0):.3g}")
    times = [[], []]
    for r in range(a.rounds):
        for i in ((0, 1) if r % 2 == 0 else (1, 0)):
            t0 = time.perf_counter()
            run(i)
            times[i].append(time.perf_counter() - t0)
    for label, t in zip((a.base, "working tree"), times):
        print(f"  {label:12s} median {statistics.median(t):.4f} s  "
              + " ".join(f"{v:.3f}" for v in t))
    print(f"  working tree / {a.base}: {statistics.median(times[1]) / statistics.median(times[0]):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
